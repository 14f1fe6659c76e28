# The least a flow needs: a name and one operator. Unwired inputs are allowed (it just never ticks).
flow: minimal
operators:
  - id: source
    use: operators.demo:DemoSource
