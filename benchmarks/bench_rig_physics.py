"""How fast the simulated rig runs: physics at 1 kHz plus controller (plus contact) vs real time.

Prints one table; every row is measured in this run, on this machine, side by side with bare
``stepSimulation`` of the same KUKA iiwa model, so a loaded machine slows all rows alike.
Each row is the median of ``--repeats`` runs of ``--steps`` physics steps, the rows interleaved.

    python benchmarks/bench_rig_physics.py [--steps 2000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import pybullet as pb
import pybullet_data

from simrig.controller import Pose, quat_to_matrix
from simrig.robot import RigConfig, RobotSim, command_at
from simrig.sweep import SweepConfig, sweep_command
from simrig.tissue_contact import (
    TRANSVERSE_QUAT_XYZW,
    BumpTissue,
    ContactConfig,
    FlatTissue,
    GriddedTissue,
    TissueSurface,
    face_samples_probe_m,
    tissue_contact,
)
from sonoflow.procfs import cpu_model

Timed = Callable[[], float]  # runs the case once, returns the wall seconds of its stepping


def bare_physics(steps: int) -> Timed:
    cid = pb.connect(pb.DIRECT)
    pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
    robot = pb.loadURDF("kuka_iiwa/model.urdf", useFixedBase=True, physicsClientId=cid)
    pb.setGravity(0, 0, -9.81, physicsClientId=cid)
    pb.setTimeStep(1e-3, physicsClientId=cid)
    joints = list(range(7))
    pb.setJointMotorControlArray(robot, joints, pb.VELOCITY_CONTROL, forces=[0.0] * 7, physicsClientId=cid)

    def run() -> float:
        start = time.perf_counter()
        for _ in range(steps):
            pb.stepSimulation(physicsClientId=cid)
        return time.perf_counter() - start

    return run


def rig(steps: int, surface: TissueSurface | None, force_n: float, sweep: SweepConfig | None,
        config: RigConfig | None = None) -> Timed:
    """A fresh rig per run (construction not timed), one command and one step per ms."""

    def run() -> float:
        with RobotSim(config or RigConfig(), surface) as sim:
            start = time.perf_counter()
            for _ in range(steps):
                t = sim.sim_time_ns
                if sweep is not None:
                    sim.submit_command(sweep_command(t, 0, sweep, surface))
                else:
                    sim.submit_command(command_at(t, (0.0, 0.0, 0.0), min(force_n, force_n * t / 0.5e9)))
                sim.step(1)
            return time.perf_counter() - start

    return run


def paired(steps: int, surface: TissueSurface, configs: dict[str, RigConfig], chunk: int = 50) -> dict[str, float]:
    """us/step of several rigs on the same sweep, stepped alternately ``chunk`` steps at a time, so
    that a machine whose load changes by the second (a shared VM) slows them alike."""
    sweep = SweepConfig(length_m=0.2)
    sims = {name: RobotSim(cfg, surface) for name, cfg in configs.items()}
    spent = dict.fromkeys(configs, 0.0)
    try:
        for _ in range(0, steps, chunk):
            for name, sim in sims.items():
                start = time.perf_counter()
                for _ in range(chunk):
                    sim.submit_command(sweep_command(sim.sim_time_ns, 0, sweep, surface))
                    sim.step(1)
                spent[name] += time.perf_counter() - start
    finally:
        for sim in sims.values():
            sim.close()
    done = (steps + chunk - 1) // chunk * chunk
    return {name: wall / done * 1e6 for name, wall in spent.items()}


def contact_only(steps: int, surface: TissueSurface) -> Timed:
    cfg = ContactConfig()
    face = face_samples_probe_m(cfg)
    pose = Pose(np.array([0.0, 0.03, -0.004]), quat_to_matrix(TRANSVERSE_QUAT_XYZW))
    vel = np.array([0.0, 0.02, 0.0])

    def run() -> float:
        start = time.perf_counter()
        for _ in range(steps):
            tissue_contact(surface, pose, vel, np.zeros(3), cfg, face)
        return time.perf_counter() - start

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-patient", action="store_true", help="skip the row with the real Patient")
    args = parser.parse_args()
    steps, repeats = args.steps, args.repeats

    rows: list[tuple[str, Timed]] = [
        ("bare stepSimulation (iiwa, no control)", bare_physics(steps)),
        ("rig: physics + controller, free air", rig(steps, None, 0.0, None)),
        ("rig: + contact, flat 20 mm at 10 N", rig(steps, FlatTissue(0.02), 10.0, None)),
        ("rig: + contact, bump phantom sweep 20 mm/s", rig(steps, BumpTissue(), 10.0, SweepConfig(length_m=0.2))),
        ("rig: bump sweep, realistic ATI Gamma + back", rig(steps, BumpTissue(), 10.0, SweepConfig(length_m=0.2),
                                                              RigConfig.realistic("ati_gamma"))),
        ("rig: bump sweep, realistic iiwa estimate + back", rig(steps, BumpTissue(), 10.0, SweepConfig(length_m=0.2),
                                                                  RigConfig.realistic("iiwa_torque"))),
        ("contact model alone (Python, per call)", contact_only(steps, BumpTissue())),
    ]
    if not args.no_patient:
        try:
            from simrig.patient import Patient
        except ImportError:
            pass
        else:
            start = time.perf_counter()
            grid = GriddedTissue.from_surface(Patient.from_seed(7, bmi=21.0), step_x_m=0.002)
            grid_s = time.perf_counter() - start
            name = f"rig: + contact, Patient sweep (grid built in {grid_s:.1f} s)"
            rows.append((name, rig(steps, grid, 10.0, SweepConfig(length_m=0.2))))
            rows.append(("rig: Patient sweep, realistic ATI Gamma + back",
                         rig(steps, grid, 10.0, SweepConfig(length_m=0.2), RigConfig.realistic("ati_gamma"))))

    sim_s = steps / 1000.0
    print(f"CPU: {cpu_model()}")
    print(f"{steps} physics steps at 1 kHz ({sim_s:.1f} s simulated), median of {repeats} rounds; each round "
          "runs every row once, so a machine whose load changes slows all rows alike")
    walls: list[list[float]] = [[] for _ in rows]
    for _ in range(repeats):
        for k, (_, run) in enumerate(rows):
            walls[k].append(run())
    print(f"{'case':58s} {'us/step':>9s} {'x real time':>12s} {'vs bare':>8s}")
    bare_us = None
    for (name, _), samples in zip(rows, walls, strict=True):
        wall = statistics.median(samples)
        us = wall / steps * 1e6
        bare_us = us if bare_us is None else bare_us
        print(f"{name:58s} {us:9.1f} {sim_s / wall:12.2f} {us / bare_us:8.1f}")

    # Before/after of issue 9's realism on the same sweep, interleaved every 50 steps.
    configs = {
        "ideal sensor, elastic layer (before)": RigConfig(),
        "ATI Gamma + realistic back (RobotRig default)": RigConfig.realistic("ati_gamma"),
        "iiwa torque estimate + realistic back": RigConfig.realistic("iiwa_torque"),
    }
    pair_steps = max(steps, 1000) * repeats
    print(f"\npaired, bump phantom sweep at 10 N, {pair_steps} steps each, alternating every 50 steps:")
    result = paired(pair_steps, BumpTissue(), configs)
    base = next(iter(result.values()))
    for name, us in result.items():
        print(f"  {name:52s} {us:9.1f} us/step  {us / base:5.2f}x")


if __name__ == "__main__":
    main()
