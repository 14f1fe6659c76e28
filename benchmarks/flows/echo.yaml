# benchmarks/bench_hop_latency.py: one echo operator between the benchmark driver's key and its
# own output. The driver publishes images on bench_echo/driver/image and ends the stream when done,
# which ends the echo and with it the flow.
flow: bench_echo
seed: 0
operators:
  - id: echo
    use: operators.bench:Echo
    inputs:
      image: {key: bench_echo/driver/image}
