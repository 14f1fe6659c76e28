# Inputs in long form: queue size and ordering per input; short and long forms mix freely.
flow: long-form
seed: 3
operators:
  - id: source
    use: operators.demo:DemoSource
    inputs:
      frame_tick: {source: timer/hz/13}
      sample_tick: {source: timer/ms/0.5, queue_size: 256, ordered: false}
  - id: sink
    use: operators.demo:SummarySink
    inputs:
      image:
        source: source/image
        queue_size: 2
      signal: source/signal
