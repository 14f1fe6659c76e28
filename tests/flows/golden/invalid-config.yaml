flow: config
operators:
  - id: filter
    use: operators.butterworth:ButterworthFilter
    config:
      cutoff_hz: fast
      order: 2.5
      cuttoff: 3
  - id: source
    use: operators.demo:DemoSource
    config: {width: 0}
  - id: sink
    use: operators.demo:SummarySink
    config: {verbose: true}
  - id: nyquist
    use: operators.butterworth:ButterworthFilter
    config: {cutoff_hz: 200, sample_rate_hz: 250}
