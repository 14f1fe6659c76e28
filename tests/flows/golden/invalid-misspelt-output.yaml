flow: outputs
operators:
  - id: source
    use: operators.demo:DemoSource
    inputs: {frame_tick: timer/hz/30, sample_tick: timer/ms/4}
  - id: sink
    use: operators.demo:SummarySink
    inputs:
      image: source/imagee
      signal: source/wrench
