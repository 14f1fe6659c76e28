# A record section: the path is a template, keys mix Zenoh keys and <operator>/<output> references.
flow: recorded
seed: 11
operators:
  - id: source
    use: operators.demo:DemoSource
    inputs: {frame_tick: timer/hz/30, sample_tick: timer/ms/4}
  - id: filter
    use: operators.butterworth:ButterworthFilter
    inputs: {signal: source/signal}
    outputs: {filtered: ext/filtered}
record:
  path: "recordings/{flow}-{seed}.mcap"
  keys: [recorded/source/signal, filter/filtered, source/image]
  chunk_size: 1048576
