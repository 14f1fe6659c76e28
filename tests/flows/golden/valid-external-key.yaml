# An input fed from a key published outside the flow (a bridge, a real sensor): its type is the
# port's declared type.
flow: external
operators:
  - id: filter
    use: operators.butterworth:ButterworthFilter
    config: {cutoff_hz: 0.3, sample_rate_hz: 100}
    inputs:
      signal: {key: iiwa/force_signal, queue_size: 16}
record: {path: "recordings/{flow}.mcap", keys: [iiwa/force_signal, filter/filtered]}
