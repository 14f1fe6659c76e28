# A source restarted after it ends well, once: policy "always".
flow: always
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {duration_s: 0.5, width: 32, height: 24}
    inputs: {frame_tick: timer/hz/30, sample_tick: timer/ms/10}
    restart: {policy: always, max: 1, backoff_s: 0.1}
