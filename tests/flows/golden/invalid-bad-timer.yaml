flow: badtimers
operators:
  - id: a
    use: operators.demo:DemoSource
    inputs:
      frame_tick: timer/hz/0
      sample_tick: timer/us/5
  - id: b
    use: operators.demo:DemoSource
    inputs:
      frame_tick: timer/ms/0.0000001
      sample_tick: {source: timer/hz/2000000000}
  - id: c
    use: operators.demo:DemoSource
    inputs:
      frame_tick: timer/hz/-30
      sample_tick: timer/ms
