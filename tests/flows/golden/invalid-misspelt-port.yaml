flow: ports
operators:
  - id: source
    use: operators.demo:DemoSource
    inputs:
      frame_tik: timer/hz/30
      sample_tick: timer/ms/4
  - id: sink
    use: operators.demo:SummarySink
    inputs:
      image: source/image
      signals: source/signal
      wrench: source/signal
