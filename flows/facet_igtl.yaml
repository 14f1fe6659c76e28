# The enhanced facet image and the facet target streamed to 3D Slicer over OpenIGTLink (seed ch. 6.2.3,
# Fig. 6.12; issue 14 step 6), on one paramedian-sagittal sweep over the L5-S1 joint (right side):
#   sonoflow run flows/facet_igtl.yaml [--seed N] [--set planner.lateral_offset_mm=20]
# The emulator renders the trapezoidal (steered) view of Dataset III; the facet classifier rates each
# frame; the enhancer localises the joint on facet frames (the heat-map U-Net), enhances the frame
# (operators/facets/enhanced.py) and publishes it scan-converted with the pose it was taken at, and the
# joint in the patient frame. One OpenIGTLink server (operators/bridges/igtl_out.py), port 18944:
#   IMAGE FacetImage placed in the patient frame (+ TRANSFORM ProbeToReference, the frame's pose);
#   TRANSFORM FacetToReference, the joint's position (orientation: the probe's).
# Slicer: one OpenIGTLinkIF connector, type client, port 18944, started before this flow (the server
# waits up to 60 s for it). The same three operators (facets is already there) appended to
# flows/injection_guidance.yaml stream the guidance's sagittal sweeps.
flow: facet-igtl
namespace: facet
seed: 3
operators:
  - id: planner
    use: simrig.ops.sweep_planner:SweepPlanner
    config: {orientation: paramedian_sagittal, lateral_offset_mm: 21, start_offset_mm: 12, length_mm: 20,
             speed_mm_s: 5, force_n: 2}   # Dataset III: 2 N, 5 mm/s
    inputs:
      tick: timer/hz/100
  - id: robot
    use: simrig.ops.robot_rig:RobotRig
    inputs:
      command: planner/command
      tick: timer/hz/100
    start_timeout_s: 180
  - id: us
    use: simrig.ops.us_emulator:UsEmulator
    config: {probe: trapezoidal, n_lines: 128, n_samples: 256}   # the guidance's sagittal probe
    inputs:
      probe_pose: robot/probe_pose
      wrench: robot/wrench
      frame_tick: timer/hz/13
    start_timeout_s: 180
  - id: facets
    use: operators.guidance.facet_ops:FacetFrameClassifier
    inputs:
      image_info: us/image_info
      image: us/image
    start_timeout_s: 180
  - id: enhancer
    use: operators.facets.enhanced_op:FacetEnhancer
    inputs:
      probe_pose: robot/probe_pose
      image_info: us/image_info
      facet: facets/probability
      image: us/image
    start_timeout_s: 180
  - id: slicer
    use: operators.bridges.igtl_out:IgtlOut
    config: {mode: server, port: 18944, image_device: FacetImage, target_device: FacetToReference,
             wait_for_peer_s: 60, queue_size: 1024}
    inputs:
      probe_pose: enhancer/frame_pose
      image_info: enhancer/image_info
      image: enhancer/image
      target: enhancer/target
    start_timeout_s: 180
record:
  path: recordings/{flow}-{seed}.mcap
