# An operator whose setup outlasts its start deadline.
flow: slowstart
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {duration_s: 1.0, width: 32, height: 24}
    inputs: {frame_tick: timer/hz/30, sample_tick: timer/ms/10}
  - id: slow
    use: tests.operators.faults:FaultyPassThrough
    config: {fail_in: never, setup_delay_s: 30}
    inputs: {signal: source/signal}
    start_timeout_s: 3
