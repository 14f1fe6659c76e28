# A filter fed from a key published outside the flow, as a hardware bridge would.
flow: external
operators:
  - id: filter
    use: operators.butterworth:ButterworthFilter
    config: {cutoff_hz: 5.0, sample_rate_hz: 250.0}
    inputs:
      signal: {key: ext/raw}
record: {path: "unused.mcap"}
