"""The whole simulated rig as a multiple of real time: planner, robot (1 kHz physics, controller,
skin contact) and ultrasound emulator (30 Hz), each timed on the same sweep.

Each operator runs in-process through the runtime's harness (the same OperatorHost a node uses),
so the figure is compute only, without Zenoh. In a flow the robot and the emulator are separate
processes, so on 2 cores the rig keeps up while the slower of the two does; on one core, while
their sum does. Baseline in the same run: bare PyBullet stepping of the same robot (no controller,
no contact), the 2.5-6x the facts quote for physics plus a Python controller.

    python benchmarks/bench_rig_realtime.py [--length-mm 60] [--speed-mm-s 20]
"""

from __future__ import annotations

import argparse
import os
import time

from simrig.ops.robot_rig import RobotRig
from simrig.ops.sweep_planner import SweepPlanner
from simrig.ops.us_emulator import UsEmulator
from sonoflow.harness import run_operator
from sonoflow.host import OperatorHost
from sonoflow.messages import stamp_ns_of

TICK_NS = 10_000_000
FRAME_NS = 1_000_000_000 // 30


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--length-mm", type=float, default=60.0)
    parser.add_argument("--speed-mm-s", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()
    sweep = {"length_mm": args.length_mm, "speed_mm_s": args.speed_mm_s}

    t0 = time.perf_counter()
    commands = run_operator(SweepPlanner, config=sweep, timers={"tick": TICK_NS}, seed=args.seed)
    planner_s = time.perf_counter() - t0
    sim_s = (stamp_ns_of(commands[-1][1]) or 0) / 1e9

    t0 = time.perf_counter()
    robot_out = run_operator(RobotRig, [("command", m) for _, m in commands], timers={"tick": TICK_NS},
                             seed=args.seed)
    robot_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    frames = run_operator(UsEmulator, [(p, m) for p, m in robot_out if p in ("probe_pose", "wrench")],
                          timers={"frame_tick": FRAME_NS}, seed=args.seed)
    emulator_s = time.perf_counter() - t0

    import pybullet as pb  # prints its build line on import

    from simrig.robot import RobotSim

    with RobotSim() as bare:  # free air, motors off: what stepping alone costs
        steps = round(sim_s * bare.config.physics_hz)
        client = bare._client
        t0 = time.perf_counter()
        for _ in range(steps):
            pb.stepSimulation(physicsClientId=client)
        bare_s = time.perf_counter() - t0

    setup_s = {}
    for cls in (RobotRig, UsEmulator):  # one-off costs (patient, tissue grid) apart from stepping
        host = OperatorHost(cls, operator_id="setup", seed=args.seed)
        t0 = time.perf_counter()
        host.setup()
        setup_s[cls] = time.perf_counter() - t0
        host.stop()
    robot_s -= setup_s[RobotRig]
    emulator_s -= setup_s[UsEmulator]

    n_frames = sum(1 for p, _ in frames if p == "image")
    load = os.getloadavg()
    print(f"rig sweep of {args.length_mm:.0f} mm at {args.speed_mm_s:.0f} mm/s, seed {args.seed}: {sim_s:.2f} s "
          f"of sim time, {len(commands)} commands, {n_frames} frames; load average {load[0]:.2f}")
    print(f"setup, not counted below: robot {setup_s[RobotRig]:.2f} s, emulator {setup_s[UsEmulator]:.2f} s")
    print(f"{'stage':<50} {'wall s':>8} {'x real time':>12}")
    rows = [
        ("planner (100 Hz commands)", planner_s),
        ("robot: 1 kHz physics + controller + skin contact", robot_s),
        ("ultrasound emulator (30 Hz, 256 x 512)", emulator_s),
        ("baseline: bare PyBullet stepSimulation", bare_s),
    ]
    for name, wall in rows:
        print(f"{name:<50} {wall:8.2f} {sim_s / wall:12.2f}")
    print(f"{'whole rig, 2 cores (slowest process)':<50} {max(robot_s, emulator_s):8.2f} "
          f"{sim_s / max(robot_s, emulator_s):12.2f}")
    print(f"{'whole rig, 1 core (sum)':<50} {planner_s + robot_s + emulator_s:8.2f} "
          f"{sim_s / (planner_s + robot_s + emulator_s):12.2f}")


if __name__ == "__main__":
    main()
