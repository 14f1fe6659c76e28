# One sweep of the simulated rig along the lumbar spine: planner -> robot (iiwa, FT sensor, skin)
# -> ultrasound emulator, everything recorded. Ends by itself when the sweep is done.
flow: rig-sweep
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
    use: simrig.ops.us_emulator:UsEmulator
    inputs:
      probe_pose: robot/probe_pose
      wrench: robot/wrench
      frame_tick: timer/hz/30
    start_timeout_s: 60
record:
  path: recordings/{flow}-{seed}.mcap
