flow: dupkey
operators:
  - id: source
    use: operators.demo:DemoSource
    inputs:
      frame_tick: timer/hz/30
      frame_tick: timer/hz/10
    id: other
