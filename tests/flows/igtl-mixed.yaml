# A wall-time flow that mixes a device with simulated operators: images from an OpenIGTLink server
# (stamped on receipt) and a timer-driven tone (stamped by the wall-clock timers) merged by one sink.
flow: igtl-mixed
namespace: mixed
operators:
  - id: us
    use: operators.bridges.openigtlink:IgtlIn
    config: {port: 18944, max_images: 12, give_up_after_s: 5.0}
  - id: tone
    use: operators.demo:DemoSource
    config: {duration_s: 1.5, width: 8, height: 8}
    inputs: {frame_tick: timer/hz/2, sample_tick: timer/ms/10}
  - id: sink
    use: operators.demo:SummarySink
    inputs: {image: us/image, signal: tone/signal}
