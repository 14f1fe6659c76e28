# flows/rig_sweep.yaml with an emulator that sleeps 50 ms per frame (tests/operators/slow.py):
# in sim time its recording must be byte-identical to the plain flow's, only slower.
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
    use: tests.operators.slow:SlowUsEmulator
    inputs:
      probe_pose: robot/probe_pose
      wrench: robot/wrench
      frame_tick: timer/hz/30
    start_timeout_s: 60
