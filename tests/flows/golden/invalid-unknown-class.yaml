flow: classes
operators:
  - id: source
    use: operators.demo:DemoSorce
  - id: helper
    use: operators.demo:demo_frame
  - id: context
    use: sonoflow.operator:Context
