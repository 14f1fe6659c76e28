"""Scanner settings and coupling that vary per session and do not follow the anatomy."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from simrig.controller import Pose
from simrig.ops.common import SubjectConfig, pose_msg
from simrig.ops.us_emulator import UsEmulator
from simrig.patient import Patient
from simrig.ultrasound import (
    SESSION_RANGES,
    Phantom,
    ProbeGeometry,
    coupling_amplitude,
    draw_session_settings,
    homogeneous_tissue,
    probe_pose,
    render_frame,
    scanline_properties,
    time_gain,
)
from simrig.us.geometry import _world_lines
from simrig.us.properties import line_coupling
from sonoflow.harness import run_operator
from sonoflow.messages import Vector3, Wrench, WrenchStamped, header

LINEAR = ProbeGeometry.linear()


def test_sessions_draw_different_settings_within_their_ranges_and_repeat_with_the_seed() -> None:
    a = draw_session_settings(LINEAR, np.random.default_rng(1))
    b = draw_session_settings(LINEAR, np.random.default_rng(2))
    assert a == draw_session_settings(LINEAR, np.random.default_rng(1))
    assert abs(a.gain_db - b.gain_db) > 0.1 and a.tgc_sliders_db != b.tgc_sliders_db
    for probe in (a, b):
        for name in ("gain_db", "dynamic_range_db", "tgc_db_cm_mhz", "gel_dryness"):
            lo, hi = SESSION_RANGES[name]
            assert lo <= getattr(probe, name) <= hi
    # The sliders shape the TGC curve: not a straight line in dB any more.
    db = 20.0 * np.log10(time_gain(a))
    straight = np.polyval(np.polyfit(np.arange(db.size), db, 1), np.arange(db.size))
    assert np.max(np.abs(db - straight)) > 1.0


def _frame_means(session: int) -> list[float]:
    patient = SubjectConfig().build(5)
    m = probe_pose(patient, patient.ground_truth()["spinous_y_m"]["L3"])
    pose = Pose(m[:3, 3], m[:3, :3])
    tick = 33_333_333
    wrench = WrenchStamped(header=header(0, "probe"), wrench=Wrench(force=Vector3(x=0.0, y=0.0, z=5.0),
                                                                  torque=Vector3(x=0.0, y=0.0, z=0.0)))
    out = run_operator(
        UsEmulator, [("probe_pose", pose_msg(pose, stamp_ns=0)), ("wrench", wrench)],
        config={"session": session, "n_lines": 64, "n_samples": 256, "receiver_noise": False},
        seed=5, timers={"frame_tick": tick}, until_ns=3 * tick,
    )
    return [float(np.frombuffer(bytes(m.data), np.uint8).mean()) for port, m in out if port == "image"]


def test_two_sessions_of_one_subject_differ_in_gain_and_one_session_repeats() -> None:
    first, second = _frame_means(0), _frame_means(1)
    assert first and second
    assert first == _frame_means(0)  # deterministic
    assert abs(first[0] - second[0]) > 2.0  # grey levels moved with the settings


def test_coupling_loss_is_independent_of_the_anatomy_below() -> None:
    patient = Patient.from_seed(9, bmi=30.0)
    truth = patient.ground_truth()
    ys = np.linspace(truth["spinous_y_m"]["L5"], truth["spinous_y_m"]["L1"], 150)
    probe = replace(LINEAR, gel_dryness=0.8, gel_seed=3)
    loss, over_bone = [], []
    for y in ys:
        origins, dirs, _ = _world_lines(probe_pose(patient, float(y)), probe)
        amp = line_coupling(patient, origins, dirs, np.zeros(probe.n_lines), 5.0, probe)
        loss.append(float(np.mean(20.0 * np.log10(amp))))
        over_bone.append(patient.vertebra_at(0.0, float(y))[0])
    loss_a = np.array(loss)
    assert loss_a.min() < -3.0  # dry patches cost signal somewhere along the sweep ...
    assert abs(np.corrcoef(loss_a, np.array(over_bone, float))[0, 1]) < 0.4  # ... not where the bones are
    # The frame's lines carry it; fresh gel costs (almost) nothing.
    pose = probe_pose(patient, float(ys[int(np.argmin(loss_a))]))
    dry = scanline_properties(patient, pose, probe, force_n=5.0)
    fresh = scanline_properties(patient, pose, LINEAR, force_n=5.0)
    assert dry.coupling is not None and fresh.coupling is not None
    assert np.mean(20.0 * np.log10(dry.coupling)) < -3.0 < -1.0 < np.mean(20.0 * np.log10(fresh.coupling))


def test_a_gel_film_fades_the_signal_smoothly_and_a_tilt_costs_transmission() -> None:
    origins = np.zeros((5, 3))
    down = np.tile([0.0, 0.0, -1.0], (5, 1))
    normal = np.tile([0.0, 0.0, 1.0], (5, 1))
    tol = LINEAR.coupling_gap_m + LINEAR.coupling_gap_per_n_m * 2.0
    gel = np.array([0.0, 0.25, 0.5, 0.75, 1.0]) * tol
    amp = coupling_amplitude(origins, down, normal, gel, 2.0, LINEAR)
    assert amp[0] == 1.0 and np.all(np.diff(amp) < 0) and amp[-1] > 0.45  # no step to black
    tilted = np.tile([np.sin(0.5), 0.0, -np.cos(0.5)], (5, 1))
    assert (coupling_amplitude(origins, tilted, normal, gel, 2.0, LINEAR) < amp).all()
    # Frames: a phantom under dry gel is darker than under fresh gel, same bytes per seed.
    phantom = Phantom(tissues=homogeneous_tissue())
    pose = np.diag([-1.0, 1.0, -1.0, 1.0])
    wet = render_frame(phantom, pose, LINEAR, force_n=2.0)
    dry = render_frame(phantom, pose, replace(LINEAR, gel_dryness=1.0, gel_seed=8), force_n=2.0)
    assert dry.bmode.mean() < wet.bmode.mean()
