flow: timers
operators:
  - id: filter
    use: operators.butterworth:ButterworthFilter
    inputs:
      signal: timer/hz/250
