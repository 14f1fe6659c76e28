# Autonomous spinal-injection guidance (seed ch. 6.2.3, Fig. 4.4; issue 14), one simulated subject:
#   sonoflow run flows/injection_guidance.yaml --set planner.target=L3-L4 [--seed N] [--summary PATH]
# The planner sweeps transversely from the sacrum past L1 and counts the levels (the force and
# probability processors and the CPD fusion of spine_scan.yaml, run inside it: docs/guidance.md
# says why), returns to the target, servos on the image (the spinous process centred across,
# the classifier's probability centred along the spine), turns paramedian-sagittal and sweeps over
# the target's facet joint at 2 N, 5 mm/s, left side then right side, and lifts off.
# The emulator switches to its trapezoidal probe when the probe is sagittal; the facet classifier
# rates those frames and the summary finds each side's facet plane and scores everything against
# the subject's ground truth. Ends by itself; a bad target or a failed stage ends it with a reason.
flow: injection-guidance
namespace: guidance
seed: 3
clock: sim
operators:
  - id: planner
    use: operators.guidance.planner:GuidancePlanner
    config: {target: L3-L4}
    inputs:
      # Feedback, lagged (README "Flows"): the robot's by two of its 10 ms periods, the frames'
      # by one 77 ms frame period and a tick (the planner's tick t waits only for frames before t - 100 ms).
      probe_pose: {source: robot/probe_pose, lag_ms: 20}
      wrench: {source: robot/wrench, lag_ms: 20}
      rig_status: {source: robot/status, lag_ms: 20}   # events only: the pose's watermark carries it
      probability: {source: classifier/probability, lag_ms: 100}
      classifier_status: {source: classifier/status, lag_ms: 100}
      image_info: {source: us/image_info, lag_ms: 100}
      image: {source: us/image, lag_ms: 100}
      tick: timer/hz/100
    start_timeout_s: 180
  - id: robot
    use: simrig.ops.robot_rig:RobotRig
    inputs:
      command: planner/command
      tick: timer/hz/100
    start_timeout_s: 180
  - id: us
    use: operators.guidance.emulator:GuidanceUsEmulator
    inputs:
      probe_pose: robot/probe_pose
      wrench: robot/wrench
      frame_tick: timer/hz/13      # the seed's frame rate
    start_timeout_s: 180
  - id: classifier
    use: operators.guidance.classifier:TransverseVertebraClassifier
    config: {precision: int8}   # as spine_scan.yaml; sagittal frames passed over (operators/guidance/classifier.py)
    inputs:
      image_info: us/image_info
      image: us/image
    start_timeout_s: 180
  - id: facets
    use: operators.guidance.facet_ops:FacetFrameClassifier
    inputs:
      image_info: us/image_info
      image: us/image
    start_timeout_s: 180
  - id: summary
    use: operators.guidance.summary:GuidanceSummary
    inputs:
      probe_pose: robot/probe_pose
      stage: planner/stage
      facet: facets/probability
    start_timeout_s: 180
record:
  path: recordings/{flow}-{seed}.mcap
