# Images and poses from an OpenIGTLink server (PLUS or a stand-in) into a downstream operator.
flow: igtl-in
namespace: plus
operators:
  - id: us
    use: operators.bridges.openigtlink:IgtlIn
    config: {port: 18944, max_images: 20, give_up_after_s: 5.0}
  - id: sink
    use: operators.demo:SummarySink
    inputs: {image: us/image}
record: {path: "recordings/{flow}.mcap"}
