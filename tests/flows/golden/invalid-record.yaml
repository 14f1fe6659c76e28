flow: rec
operators:
  - id: source
    use: operators.demo:DemoSource
    inputs: {frame_tick: timer/hz/30, sample_tick: timer/ms/4}
record:
  path: "recordings/{flow}-{date}.mcap"
  keys: [rec/source/image, source/signl, rec/sink/summary]
  chunk_size: 0
