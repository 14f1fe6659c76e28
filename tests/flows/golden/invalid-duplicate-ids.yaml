flow: ids
operators:
  - id: filter
    use: operators.butterworth:ButterworthFilter
  - id: source
    use: operators.demo:DemoSource
  - id: filter
    use: operators.butterworth:ButterworthFilter
  - id: timer
    use: operators.demo:DemoSource
