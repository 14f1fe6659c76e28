# late_ticks is catch_up or skip, and only for an operator with timer inputs.
flow: late
operators:
  - id: source
    use: operators.demo:DemoSource
    inputs: {frame_tick: timer/hz/30, sample_tick: timer/ms/4}
    late_ticks: drop
  - id: filter
    use: operators.butterworth:ButterworthFilter
    inputs: {signal: source/signal}
    late_ticks: skip
