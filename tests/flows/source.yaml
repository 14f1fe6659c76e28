# A source operator (a device stand-in on its own thread) feeding a filter: the node runs both.
flow: source
namespace: source
operators:
  - id: device
    use: tests.operators.faults:CountingSource
    config: {count: 40, period_s: 0.002}
  - id: filter
    use: operators.butterworth:ButterworthFilter
    config: {cutoff_hz: 5.0, sample_rate_hz: 100}
    inputs:
      signal: device/signal
record: {path: "recordings/{flow}.mcap"}
