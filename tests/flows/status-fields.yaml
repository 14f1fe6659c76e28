# An operator's own status fields (Operator.status_fields) on the board and in the recording.
flow: status-fields
seed: 2
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {duration_s: 1.0, width: 8, height: 6}
    inputs: {frame_tick: timer/hz/10, sample_tick: timer/ms/10}
  - id: counter
    use: tests.operators.status_counter:SignCounter
    inputs: {signal: source/signal}
