# The main job: one transverse sweep of a simulated subject from the sacrum past L1 (seed ch. 6),
# the vertebral levels counted by force-ultrasound fusion, and the result against the ground truth.
#   sonoflow run flows/spine_scan.yaml [--seed N] [--summary PATH]
# planner -> robot (iiwa, F/T sensor, skin) -> ultrasound emulator -> classifier (ResNet18)
#   force along the spine + probability along the spine -> fusion (peak detector) -> summary.
# The seed picks the subject. Ends by itself when the sweep is done; everything is recorded.
flow: spine-scan
namespace: spine
seed: 3
clock: sim
operators:
  - id: planner
    use: simrig.ops.sweep_planner:SweepPlanner
    config: {speed_mm_s: 20}   # the seed's protocol: force from BMI, from near S1 to past L1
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
      frame_tick: timer/hz/13      # the seed's frame rate (L8-3, Datasets I-II)
    start_timeout_s: 60
  - id: classifier
    use: operators.levels.classifier:VertebraClassifier
    config: {precision: int8}   # 2.5x faster than float32 eager, same accuracy (docs/levels.md, Performance)
    inputs:
      image: us/image
    start_timeout_s: 60
  - id: force
    use: operators.levels.ops:ForceProcessor
    # 1 Hz, not the seed's 0.3 Hz: at its own 20 mm/s the vertebrae pass at about 0.57 Hz, which a
    # zero-phase 2nd-order 0.3 Hz low-pass keeps at 0.09 of its amplitude (docs/levels.md); the
    # evaluation reports both.
    config: {smooth_cutoff_hz: 1.0}
    inputs:
      wrench: robot/wrench
      probe_pose: robot/probe_pose
  - id: probability
    use: operators.levels.ops:ProbabilityProcessor
    config: {sample_rate_hz: 13, smooth_cutoff_hz: 1.0}
    inputs:
      # Lagged by two pose periods: in plain stamp order the pose after a frame waits for the next
      # frame (77 ms) to be released, and the frame is placed along the spine only then.
      probability: {source: classifier/probability, lag_ms: 20}
      probe_pose: robot/probe_pose
  - id: fusion
    use: operators.levels.ops:LevelFusion
    config: {method: cpd, signals: fusion}
    inputs:
      # Each processor speaks on `spatial` only when the probe passes a new grid point: at the sweep's
      # end one signal's last sample would wait for the other's stream to end (0.5 s). Its per-sample
      # `signal` (the clock, read for its stamps) is lagged with it as one producer's inputs, so it
      # vouches that nothing earlier is coming. The same 1 us lag on both keeps their order.
      force: {source: force/spatial, lag_ms: 0.001}
      probability: {source: probability/spatial, lag_ms: 0.001}
      force_clock: {source: force/signal, lag_ms: 0.001}
      probability_clock: {source: probability/signal, lag_ms: 0.001}
      # The zero-phase signals come once, at the end: in stamp order they would hold every live
      # update back until then. Lagged an hour, they are taken after the sweep's live samples and
      # hold nothing back (benchmarks/bench_level_latency.py).
      force_final: {source: force/final, lag_ms: 3600000}
      probability_final: {source: probability/final, lag_ms: 3600000}
  - id: summary
    use: operators.levels.summary:LevelSummary
    config: {plot: recordings/spine-scan-levels.png}
    inputs:
      levels: fusion/levels
      ground_truth: robot/ground_truth
      force_final: force/final
      probability_final: probability/final
record:
  path: recordings/{flow}-{seed}.mcap
