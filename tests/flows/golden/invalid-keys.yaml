flow: keys
namespace: lab/*
operators:
  - id: source
    use: operators.demo:DemoSource
    outputs: {imag: ext/image, signal: "ext//signal"}
  - id: filter
    use: operators.butterworth:ButterworthFilter
    inputs:
      signal: {source: source/signal, key: ext/signal}
    outputs: {filtered: ext/shared}
  - id: other
    use: operators.butterworth:ButterworthFilter
    outputs: {filtered: ext/shared}
  - id: sink
    use: operators.demo:SummarySink
    inputs:
      image: {key: ext/shared}
      signal: {key: "wild/**"}
