flow: fields
operators:
  - id: source
    use: operators.demo:DemoSource
    inptus: {frame_tick: timer/hz/30}
    restart: {policy: always, max_restarts: 2}
