flow: setupfail
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {duration_s: 1.0, width: 32, height: 24}
    inputs: {frame_tick: timer/hz/30, sample_tick: timer/ms/10}
  - id: faulty
    use: tests.operators.faults:FaultyPassThrough
    config: {fail_in: setup}
    inputs: {signal: source/signal}
