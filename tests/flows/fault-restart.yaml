# A pass-through that fails on its 11th message of every instance, restarted twice.
flow: faults
seed: 1
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {duration_s: 3.0, width: 32, height: 24}
    inputs: {frame_tick: timer/hz/30, sample_tick: timer/ms/10}
  - id: faulty
    use: tests.operators.faults:FaultyPassThrough
    config: {fail_in: message, after_messages: 10}
    inputs: {signal: source/signal}
    restart: {policy: on-failure, max: 2, backoff_s: 0.1}
