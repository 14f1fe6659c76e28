# Several problems at once: all are reported, in file order.
flow: many
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {duration_s: soon}
    inputs: {frame_tick: timer/hz/30, sample_tick: timer/mss/4}
  - id: filter
    use: operators.butterworth:ButterworthFilter
    inputs: {signl: source/signal}
  - id: sink
    use: operators.demo:SummarySink
    inputs: {image: source/imagee, signal: filtr/filtered}
record: {path: "recordings/{flow}.mcap", keys: [filter/filtred]}
