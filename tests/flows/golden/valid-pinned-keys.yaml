# Outputs pinned to known keys, so programs outside the flow meet them by name.
flow: pinned
namespace: lab/rig1
operators:
  - id: source
    use: operators.demo:DemoSource
    inputs: {frame_tick: timer/hz/10, sample_tick: timer/hz/250}
    outputs: {signal: rig1/raw_signal}
  - id: filter
    use: operators.butterworth:ButterworthFilter
    inputs: {signal: source/signal}
    outputs: {filtered: rig1/filtered_signal}
  - id: sink
    use: operators.demo:SummarySink
    inputs: {image: source/image, signal: filter/filtered}
