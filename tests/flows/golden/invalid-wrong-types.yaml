flow: Types
seed: seven
duration_s: -1
operators:
  - id: 3source
    use: operators.demo:DemoSource
  - id: sink
    use: [operators.demo, SummarySink]
    inputs:
      image: {source: source/image, queue_size: "8", ordered: maybe}
      signal: 12
    restart: {policy: sometimes, backoff_s: fast}
    start_timeout_s: 0
