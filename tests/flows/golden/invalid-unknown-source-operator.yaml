flow: sources
operators:
  - id: source
    use: operators.demo:DemoSource
  - id: sink
    use: operators.demo:SummarySink
    inputs:
      image: sorce/image
      signal: {source: signal}
