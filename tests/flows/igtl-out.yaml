# The rig sweep streamed to 3D Slicer over OpenIGTLink: IgtlOut listens (server mode) and waits for
# the peer before the flow starts, so it gets every frame, pose and label. Slicer: add an
# OpenIGTLinkIF connector, type client, port 18944, and start it before this flow.
flow: igtl-out
namespace: igtl
seed: 3
operators:
  - id: planner
    use: simrig.ops.sweep_planner:SweepPlanner
    config: {speed_mm_s: 40, length_mm: 30}
    inputs:
      tick: timer/hz/100
  - id: robot
    use: simrig.ops.robot_rig:RobotRig
    inputs:
      command: planner/command
      tick: timer/hz/100
    start_timeout_s: 60
  - id: us
    use: simrig.ops.us_emulator:UsEmulator
    inputs:
      probe_pose: robot/probe_pose
      wrench: robot/wrench
      frame_tick: timer/hz/30
    start_timeout_s: 60
  - id: slicer
    use: operators.bridges.igtl_out:IgtlOut
    config: {mode: server, port: 18944, wait_for_peer_s: 50, queue_size: 1024, label_points_device: VertebraLevels}
    inputs:
      probe_pose: robot/probe_pose
      image_info: us/image_info
      image: us/image
      mask: us/bone_mask
      label: us/label
    start_timeout_s: 60
record:
  path: recordings/{flow}-{seed}.mcap
