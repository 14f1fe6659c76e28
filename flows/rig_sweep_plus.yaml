# flows/rig_sweep.yaml with the ultrasound emulator swapped for a real scanner behind a PLUS server:
# images (and the tracked probe pose) come over OpenIGTLink. Only the `us` operator differs;
# `sonoflow check flows/rig_sweep_plus.yaml --against flows/rig_sweep.yaml` checks the swap.
# The bridge streams until stopped (Ctrl-C) or until `max_images`; the planner and robot end with the sweep.
flow: rig-sweep-plus
namespace: rig
seed: 3
operators:
  - id: planner
    use: simrig.ops.sweep_planner:SweepPlanner
    config: {speed_mm_s: 20}   # the sweep follows the subject: from near S1 to past L1
    inputs:
      tick: timer/hz/100
  - id: robot
    use: simrig.ops.robot_rig:RobotRig
    config: {start_xy_mm: subject}   # the planner's start; with planner.length_mm set (S1): start_xy_mm=null
    inputs:
      command: planner/command
      tick: timer/hz/100
    start_timeout_s: 60
  - id: us
    use: operators.bridges.openigtlink:IgtlIn
    config:
      host: 127.0.0.1
      port: 18944
      image_device: Image_Reference
      pose_device: ProbeToReference
      centre_frequency_hz: 10.0e+6
    start_timeout_s: 60
record:
  path: recordings/{flow}-{seed}.mcap
