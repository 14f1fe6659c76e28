# Access-control tests: a planner whose output is the robot's command input, the robot, and an
# emulator that may read the robot but not command it (stand-ins: no physics needed).
flow: secure-rig
namespace: secure
operators:
  - id: planner
    use: operators.demo:DemoSource
    config: {duration_s: 1.0}
    inputs:
      frame_tick: timer/hz/5
      sample_tick: timer/ms/20
  - id: robot
    use: operators.butterworth:ButterworthFilter
    config: {cutoff_hz: 5.0, sample_rate_hz: 50.0}
    inputs:
      signal: planner/signal
  - id: us
    use: operators.butterworth:ButterworthFilter
    config: {cutoff_hz: 5.0, sample_rate_hz: 50.0}
    inputs:
      signal: robot/filtered
record: {path: "recordings/{flow}.mcap"}
