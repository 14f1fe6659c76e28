# benchmarks/bench_igtl_in.py: the OpenIGTLink bridge alone; the benchmark subscribes to its image key.
# stamp: device keeps the server's send time in the header, so arrival minus stamp is the latency.
flow: bench_igtl
operators:
  - id: us
    use: operators.bridges.openigtlink:IgtlIn
    config: {port: 18944, stamp: device, give_up_after_s: 5.0}
