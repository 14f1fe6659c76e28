flow: modules
operators:
  - id: filter
    use: operators.butterwort:ButterworthFilter
  - id: nowhere
    use: no_such_package.ops:Thing
  - id: bare
    use: operators.demo.DemoSource
