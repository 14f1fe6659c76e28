"""The planner operator through sonoflow.harness: commands, occlusion from scripted frames, skips."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from operators.planning.geometry import PlanningError, image_points_m, world_from_probe
from operators.planning.ops import ShadowAwarePlanner, _matrix_from_pose_msg, pose_of
from simrig.controller import Pose
from simrig.ops.common import pose_msg
from sonoflow.harness import run_host, run_operator
from sonoflow.host import OperatorHost
from sonoflow.messages import RigStatus, UsImageInfo, header, image_from_array

TICK_NS = 10_000_000
CONFIG = {"first_poses": 4, "max_second_poses": 3, "tilt_step_deg": 10.0, "settle_s": 0.05, "pose_timeout_s": 0.5,
          "max_iter": 50}


def _pose(m: np.ndarray, stamp_ns: int) -> Any:
    return pose_msg(Pose(m[:3, 3], m[:3, :3]), stamp_ns=stamp_ns)


def _info(stamp_ns: int) -> Any:
    return UsImageInfo(header=header(stamp_ns, "probe"), geometry="linear", axial_spacing_m=0.001,
                       lateral_spacing_m=0.001, depth_m=0.1, aperture_m=0.032, centre_frequency_hz=2e6,
                       steer_half_angle_deg=0.0)


def _confidence(m: np.ndarray, stamp_ns: int) -> Any:
    """A 100 x 32 map (1 mm pixels): 0.1 below 30 mm where the line started over |y| < 6 mm, else 1."""
    pts = image_points_m(m, 100, 32, 0.001, 0.001)
    top_y = m[1, 3] + 0.030 * np.tan(np.radians(pose_of(m)[2]))
    shadow = (np.abs(pts[:, 1]) < 0.006) & (pts[:, 2] < -0.030) & (abs(top_y) < 0.006)
    return image_from_array(np.where(shadow, 0.1, 1.0).reshape(100, 32).astype(np.float32), stamp_ns=stamp_ns)


def _script(targets: list[tuple[float, float, float]], dwell_ns: int = 300_000_000) -> list[tuple[str, Any]]:
    """The robot at each target for ``dwell_ns`` (poses every tick, a frame every 50 ms), then stuck at
    the last one for 3 s."""
    msgs: list[tuple[str, Any]] = [("image_info", _info(0))]
    t = 0
    for i, target in enumerate(targets):
        m = world_from_probe(*target)
        for k in range((dwell_ns if i < len(targets) - 1 else dwell_ns + 3_000_000_000) // TICK_NS):
            msgs.append(("probe_pose", _pose(m, t)))
            if k % 5 == 2:
                msgs.append(("confidence", _confidence(m, t)))
            t += TICK_NS
    return msgs


def _commands(out: list[tuple[str, Any]]) -> list[tuple[float, float, float]]:
    seen: list[tuple[float, float, float]] = []
    for port, msg in out:
        assert port == "command"
        assert msg.force_n == pytest.approx(5.0)
        p = tuple(round(v, 6) for v in pose_of(_matrix_from_pose_msg(msg.target)))
        if not seen or seen[-1] != p:
            seen.append(p)  # type: ignore[arg-type]
    return seen


def _host(config: dict[str, Any]) -> OperatorHost:
    return OperatorHost(ShadowAwarePlanner, operator_id="planner", config=config,
                        wired_inputs=["tick", "probe_pose", "image_info", "confidence", "status"],
                        timer_inputs=["tick"])


def test_the_planner_sweeps_then_plans_a_shadow_pass_that_looks_from_the_side() -> None:
    host = _host(CONFIG)
    host.setup()
    first = [tuple(map(float, p)) for p in host.operator.plans[0].poses.as_array()]
    assert len(first) == 4 and all(t == 0.0 for *_, t in first)
    out = run_host(host, _script(first), timers={"tick": TICK_NS}, until_ns=8_000_000_000)  # type: ignore[arg-type]
    op = host.operator
    cmds = _commands(out)
    assert cmds[:4] == [tuple(round(v, 6) for v in p) for p in first]  # the first sweep, in order
    assert [v for plan, v in op.visited if plan == 1] == first
    assert op.voxels.occluded().any()  # the scripted shadow is found from the frames
    second = [tuple(map(float, p)) for p in op.plans[1].poses.as_array()]
    assert 0 < len(second) <= 3 and all(t != 0.0 for *_, t in second)  # tilted: looking from the side
    assert cmds[4:4 + len(second)] == [tuple(round(v, 6) for v in p) for p in second]
    # the robot never got there in the script: each second-pass pose is skipped with its reason
    assert [(plan, reason) for plan, _, reason in op.skipped_poses] == [(2, "not reached within 0.5 s")] * len(second)
    assert host.finished


def test_same_seed_same_plan_and_commands() -> None:
    runs = []
    for _ in range(2):
        host = _host(CONFIG)
        host.setup()
        first = [tuple(map(float, p)) for p in host.operator.plans[0].poses.as_array()]
        out = run_host(host, _script(first), timers={"tick": TICK_NS}, until_ns=8_000_000_000)  # type: ignore[arg-type]
        runs.append([bytes(m.target.position.x.hex(), "ascii") + bytes(str(m.header.stamp.nanosec), "ascii")
                     for _, m in out])
    assert runs[0] == runs[1]


def test_a_refusal_skips_the_pose_and_frames_without_a_pose_are_counted() -> None:
    host = _host(CONFIG)
    host.setup()
    first = [tuple(map(float, p)) for p in host.operator.plans[0].poses.as_array()]
    msgs = [(port, msg) for port, msg in _script(first)  # no pose for the first 100 ms: its frames are not used
            if not (port == "probe_pose" and msg.header.stamp.sec == 0 and msg.header.stamp.nanosec < 100_000_000)]
    early = [("confidence", _confidence(world_from_probe(*first[0]), 0))]
    refusal = ("status", RigStatus(header=header(20_000_000, "probe"), mode="hold", in_contact=True,
                                   event="refused", reason="target outside the workspace"))
    ordered = sorted([*early, *msgs, refusal], key=lambda pm: (pm[1].header.stamp.sec * 10**9
                                                              + pm[1].header.stamp.nanosec))
    run_host(host, ordered, timers={"tick": TICK_NS}, until_ns=8_000_000_000)
    op = host.operator
    assert op.skipped_poses[0] == (1, first[0], "robot refused: target outside the workspace")
    assert op.skipped_frames.get("no pose", 0) >= 1


def test_a_degenerate_volume_of_interest_fails_the_start() -> None:
    with pytest.raises(PlanningError, match="axis y"):
        run_operator(ShadowAwarePlanner, [], config={**CONFIG, "voi_lo_mm": (-16.0, 5.0, -60.0),
                                                     "voi_hi_mm": (16.0, 5.0, 0.0)},
                     timers={"tick": TICK_NS}, until_ns=TICK_NS)
