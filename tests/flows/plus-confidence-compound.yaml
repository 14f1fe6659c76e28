# A real PLUS sweep (shared/data/real_us) streamed with its file stamps, binned 4x4, through the
# confidence map into confidence-weighted compounding, which writes the NRRD at the end.
flow: plus-compound
namespace: pluscc
# Sim time, so every frame reaches the confidence map whatever the load (a device source would
# default to wall time, where a slow consumer drops frames by design).
clock: sim
operators:
  - id: plus
    use: operators.plus.player:PlusSequencePlayer
    config:
      sequence: ../shared/data/real_us/SpinePhantomFreehand.igs.mha
      config: ../shared/data/real_us/PlusDeviceSet_SpinePhantomFreehandReconstructionOnly.xml
      bin_px: 4
  - id: confidence
    use: operators.confidence:ConfidenceMapOperator
    inputs: {image: plus/image}
  - id: compound
    use: operators.compounding:CompoundingOperator
    config: {origin_mm: [-75.0, 165.0, 29.0], spacing_mm: 1.0, shape: [76, 55, 54], mode: confidence,
             nrrd_path: out/plus-compound.nrrd}
    inputs: {probe_pose: plus/probe_pose, image_info: plus/image_info, confidence: confidence/confidence,
             image: plus/image}
record: {path: "recordings/{flow}.mcap"}
