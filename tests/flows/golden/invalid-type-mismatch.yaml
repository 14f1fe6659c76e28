flow: mismatch
operators:
  - id: source
    use: operators.demo:DemoSource
    inputs: {frame_tick: timer/hz/30, sample_tick: timer/ms/4}
  - id: filter
    use: operators.butterworth:ButterworthFilter
    inputs: {signal: source/image}
  - id: sink
    use: operators.demo:SummarySink
    inputs:
      image: filter/filtered
      signal: source/signal
  - id: again
    use: operators.demo:DemoSource
    inputs: {frame_tick: source/signal}
