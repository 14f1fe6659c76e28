# benchmarks/bench_sustained.py: flows/demo.yaml at the issue's rates, 30 Hz 800x600 mono8 frames plus
# 1 kHz samples through source -> filter -> sink. The benchmark sets the length with
# --set source.duration_s=... and records with --record.
flow: bench_sustained
seed: 7
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {duration_s: 20.0}
    inputs:
      frame_tick: timer/hz/30
      sample_tick: timer/ms/1
  - id: filter
    use: operators.butterworth:ButterworthFilter
    config: {cutoff_hz: 5.0, sample_rate_hz: 1000.0, order: 4}
    inputs:
      signal: source/signal
  - id: sink
    use: operators.demo:SummarySink
    inputs:
      image: source/image
      signal: filter/filtered
