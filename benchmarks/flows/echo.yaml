# benchmarks/bench_hop_latency.py: one echo operator between the benchmark driver's key and its
# own output. The driver publishes images on bench_echo/driver/image and ends the stream when done,
# which ends the echo and with it the flow.
flow: bench_echo
seed: 0
clock: wall   # fed by the driver's wall clock; bench_hop_latency.py also runs it with --clock sim
operators:
  - id: echo
    use: tests.operators.bench:Echo
    inputs:
      image: {key: bench_echo/driver/image}
