# The demo pipeline: timers drive the source, a filter smooths its signal, a sink summarises.
flow: demo
seed: 7
namespace: demo
duration_s: 10
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {duration_s: 5}
    inputs:
      frame_tick: timer/hz/30
      sample_tick: timer/ms/4
  - id: filter
    use: operators.butterworth:ButterworthFilter
    config: {cutoff_hz: 5, order: 4, sample_rate_hz: 250}
    inputs:
      signal: source/signal
    restart: {policy: on-failure, max: 3, backoff_s: 0.5}
    start_timeout_s: 10
  - id: sink
    use: operators.demo:SummarySink
    inputs:
      image: source/image
      signal: filter/filtered
