flow: broken
operators:
  - id: source
    use: operators.demo:DemoSource
    inputs: {frame_tick: timer/hz/30
  - id: sink
    use: operators.demo:SummarySink
