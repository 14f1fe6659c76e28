# The main job until the spine flow lands: a noisy tone and 800x600 mono8 frames at 30 Hz,
# a Butterworth low-pass on the tone, and a sink that prints a summary. Ends by itself.
flow: demo
seed: 7
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {duration_s: 5.0}
    inputs:
      frame_tick: timer/hz/30
      sample_tick: timer/ms/4
  - id: filter
    use: operators.butterworth:ButterworthFilter
    config: {cutoff_hz: 5.0, sample_rate_hz: 250.0, order: 4}
    inputs:
      signal: source/signal
    restart: {policy: on-failure, max: 3, backoff_s: 0.5}
  - id: sink
    use: operators.demo:SummarySink
    inputs:
      image: source/image
      signal: filter/filtered
record:
  path: recordings/{flow}-{seed}.mcap
