flow: typo
seeed: 3
opertors:
  - id: source
    use: operators.demo:DemoSource
