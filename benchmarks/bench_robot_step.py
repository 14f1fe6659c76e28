"""CPU time of one 1 kHz step of the simulated robot as RobotRig runs it, per stage (issue 9).

The rig's robot operator defaults: a realistic back (``RigConfig.realistic("ati_gamma")``) on a
gridded Patient (seed 7, BMI 21), a sweep command every 10 steps (the planner's 100 Hz).  Two
identical rigs step the same commands side by side, one with the contact model's compiled
kernels (``simrig.contact_kernels``) and one on its numpy path (``SIMRIG_CONTACT_KERNELS=numpy``),
alternating every 50 steps so a machine whose load changes slows both alike; CPU time
(``time.process_time``) per stage, and a hash of every step's wrench, joint state, probe pose
and contact force for each, which must agree.  The controller's LAPACK calls (np.linalg.solve and
inv vs their gufuncs) are timed on their own below, on the rig's own mass matrix and Jacobian.

    python benchmarks/bench_robot_step.py [--steps 3000]

``--before COMMIT`` instead runs the whole step of the same rig in child processes on this tree and
on ``git archive COMMIT`` of ``simrig`` (the code before the speed-up), alternating ``--rounds``
times, and prints CPU us per step and the output hash of each (the hashes must agree).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np
import pybullet as pb
from procfs import cpu_model

from simrig.patient import Patient
from simrig.robot import RigConfig, RobotSim
from simrig.sweep import SweepConfig, sweep_command
from simrig.tissue_contact import GriddedTissue

MODES = ("numpy", "numba")
STAGES = ("contact", "control tick", "kinematics", "sensor", "stepSimulation")


class StageClock:
    """CPU seconds per stage, charged to the mode that is stepping now."""

    def __init__(self) -> None:
        self.mode = MODES[0]
        self.spent: dict[tuple[str, str], float] = defaultdict(float)

    def wrap(self, stage: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.spent[(self.mode, stage)] += time.process_time() - start

        return timed


def instrument(sim: RobotSim, clock: StageClock) -> None:
    sim._apply_contact = clock.wrap("contact", sim._apply_contact)  # type: ignore[method-assign]
    sim._control_tick = clock.wrap("control tick", sim._control_tick)  # type: ignore[method-assign]
    sim._kinematics = clock.wrap("kinematics", sim._kinematics)  # type: ignore[method-assign]
    sim._read_sensor = clock.wrap("sensor", sim._read_sensor)  # type: ignore[method-assign]


def outputs_digest(sim: RobotSim, digest: Any) -> None:
    wrench, joints, pose = sim.probe_wrench(), sim.joint_state(), sim.patient_from_probe()
    for array in (wrench.force_n, wrench.torque_nm, joints.positions_rad, joints.velocities_rad_s,
                  joints.torques_nm, pose.position_m, pose.rotation, sim.contact().force_patient_n):
        digest.update(np.ascontiguousarray(array).tobytes())


def linalg_rows(sim: RobotSim, repeats: int) -> dict[str, float]:
    """us per control tick of H^-1 J^T and the task inertia, the old calls and the new."""
    from numpy.linalg import _umath_linalg
    from numpy.linalg._linalg import _raise_linalgerror_singular  # type: ignore[attr-defined]

    q = sim._kin.q_rad.tolist()
    mass = np.asarray(pb.calculateMassMatrix(sim._robot, q, physicsClientId=sim._client))
    jac = sim._kin.jacobian

    def old() -> np.ndarray:
        h_inv_jt = np.linalg.solve(mass, jac.T)
        return np.asarray(np.linalg.inv(jac @ h_inv_jt))

    def new() -> np.ndarray:
        with np.errstate(call=_raise_linalgerror_singular, invalid="call", over="ignore", divide="ignore",
                         under="ignore"):
            h_inv_jt = _umath_linalg.solve(mass, jac.T, signature="dd->d")
            return np.asarray(_umath_linalg.inv(jac @ h_inv_jt, signature="d->d"))

    if old().tobytes() != new().tobytes():
        raise AssertionError("gufunc path differs from np.linalg")
    spent = {"np.linalg.solve + inv (before)": 0.0, "LAPACK gufuncs (after)": 0.0}
    for _ in range(5):
        for name, fn in zip(spent, (old, new), strict=True):
            start = time.process_time()
            for _ in range(repeats):
                fn()
            spent[name] += time.process_time() - start
    return {name: s / (5 * repeats) * 1e6 for name, s in spent.items()}


def child(steps: int) -> None:
    """One rig, whole steps only: prints ``us_per_step hash`` (run with the tree under test first on sys.path)."""
    grid = GriddedTissue.from_surface(Patient.from_seed(7, bmi=21.0))
    sweep = SweepConfig(length_m=0.2)
    digest = hashlib.sha256()
    with RobotSim(RigConfig.realistic("ati_gamma"), grid) as sim:
        sim.step(1)  # numba and the cached kernels load outside the timing
        start = time.process_time()
        for _ in range(steps):
            if sim.step_count % 10 == 0:
                sim.submit_command(sweep_command(sim.sim_time_ns, 0, sweep, grid))
            sim.step(1)
            outputs_digest(sim, digest)
        spent = time.process_time() - start
    print(f"{spent / steps * 1e6:.1f} {digest.hexdigest()[:16]}")


def before_after(commit: str, steps: int, rounds: int) -> None:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    results: dict[str, list[tuple[float, str]]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(["git", "archive", commit, "simrig"], cwd=root, check=True, capture_output=True)
        subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
        trees = {"before": tmp, "after": root}
        for _ in range(rounds):
            for name, tree in trees.items():
                env = {**os.environ, "PYTHONPATH": os.pathsep.join([tree, root, os.path.join(root, "benchmarks")])}
                out = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", "--steps", str(steps)],
                                     cwd=root, env=env, check=True, capture_output=True, text=True).stdout.split()
                results[name].append((float(out[-2]), out[-1]))
    print(f"CPU: {cpu_model()}")
    print(f"RobotSim(RigConfig.realistic('ati_gamma'), Patient seed 7 grid), {steps} steps per child, "
          f"{rounds} rounds alternating; CPU us per 1 kHz step (median, min), output sha256")
    for name, rows in results.items():
        us = sorted(r[0] for r in rows)
        print(f"  {name + (' (' + commit + ')' if name == 'before' else ' (this tree)'):26s} "
              f"{us[len(us) // 2]:8.1f} {us[0]:8.1f}   {sorted({r[1] for r in rows})}")
    b, a = (sorted(r[0] for r in rows)[rounds // 2] for rows in results.values())
    print(f"  speed-up {b / a:.2f}x; x real time on one core: before {1e3 / b:.2f}, after {1e3 / a:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--chunk", type=int, default=50)
    parser.add_argument("--before", metavar="COMMIT", help="compare whole steps with simrig at COMMIT")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.steps)
        return
    if args.before:
        before_after(args.before, args.steps, args.rounds)
        return

    grid = GriddedTissue.from_surface(Patient.from_seed(7, bmi=21.0))
    sweep = SweepConfig(length_m=0.2)
    clock = StageClock()
    sims = {mode: RobotSim(RigConfig.realistic("ati_gamma"), grid) for mode in MODES}
    step_sim = pb.stepSimulation
    pb.stepSimulation = clock.wrap("stepSimulation", step_sim)  # robot.py looks it up per call
    digests = {mode: hashlib.sha256() for mode in MODES}
    total = dict.fromkeys(MODES, 0.0)
    try:
        for sim in sims.values():
            instrument(sim, clock)
        os.environ["SIMRIG_CONTACT_KERNELS"] = "numba"
        sims["numba"].step(1)  # load numba and the cached kernels outside the timing
        sims["numpy"].step(1)
        clock.spent.clear()
        for _ in range(0, args.steps, args.chunk):
            for mode, sim in sims.items():
                os.environ["SIMRIG_CONTACT_KERNELS"] = mode
                clock.mode = mode
                start = time.process_time()
                for _ in range(args.chunk):
                    if sim.step_count % 10 == 0:
                        sim.submit_command(sweep_command(sim.sim_time_ns, 0, sweep, grid))
                    sim.step(1)
                    outputs_digest(sim, digests[mode])
                total[mode] += time.process_time() - start
        linalg = linalg_rows(sims["numba"], 2000)
    finally:
        pb.stepSimulation = step_sim
        for sim in sims.values():
            sim.close()
    steps = (args.steps + args.chunk - 1) // args.chunk * args.chunk
    print(f"CPU: {cpu_model()}")
    print(f"{steps} steps of RobotSim(RigConfig.realistic('ati_gamma'), Patient seed 7 grid), CPU us per 1 kHz "
          f"step, the two rigs alternating every {args.chunk} steps")
    print(f"{'stage':28s} {'numpy path':>11s} {'kernels':>9s}")
    for stage in STAGES:
        a, b = (clock.spent[(m, stage)] / steps * 1e6 for m in MODES)
        print(f"{stage:28s} {a:11.1f} {b:9.1f}")
    rest = [(total[m] - sum(clock.spent[(m, s)] for s in STAGES)) / steps * 1e6 for m in MODES]
    print(f"{'rest (commands, digest)':28s} {rest[0]:11.1f} {rest[1]:9.1f}")
    a, b = (total[m] / steps * 1e6 for m in MODES)
    print(f"{'whole step':28s} {a:11.1f} {b:9.1f}")
    print(f"{'x real time (one core)':28s} {1e6 / a / 1e3:11.2f} {1e6 / b / 1e3:9.2f}")
    print("output sha256: " + ", ".join(f"{m} {digests[m].hexdigest()[:16]}" for m in MODES)
          + ("  (same)" if digests["numpy"].digest() == digests["numba"].digest() else "  DIFFER"))
    print("controller, per control tick:")
    for name, us in linalg.items():
        print(f"  {name:34s} {us:7.1f} us")


if __name__ == "__main__":
    main()
