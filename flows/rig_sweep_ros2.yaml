# rig_sweep.yaml with a ROS 2 robot in the simulated robot's place: the bridge meets the ROS 2 graph
# through its Zenoh router (rmw_zenohd, nodes with RMW_IMPLEMENTATION=rmw_zenoh_cpp), no bridge
# process. Topics and the run procedure: docs/ros2.md. Only the robot operator differs.
flow: rig-sweep-ros2
namespace: rig
seed: 3
operators:
  - id: planner
    use: simrig.ops.sweep_planner:SweepPlanner
    config: {speed_mm_s: 20}   # the sweep follows the subject: from near S1 to past L1
    inputs:
      tick: timer/hz/100
  - id: robot
    use: operators.bridges.ros2:Ros2Robot
    config: {connect: "tcp/127.0.0.1:7447", domain_id: 0}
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
