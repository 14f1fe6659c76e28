"""The coarse-to-fine tissue lookup gives what looking up every sample gives."""

from __future__ import annotations

import numpy as np

from simrig.patient import Patient
from simrig.ultrasound import ProbeGeometry, probe_pose
from simrig.us.geometry import _points, _undeformed_samples, _world_lines
from simrig.us.properties import grid_labels


def test_grid_labels_match_the_direct_lookup_but_for_corner_samples() -> None:
    patient = Patient.from_seed(12)
    truth = patient.ground_truth()
    for orientation, probe in (("transverse", ProbeGeometry.linear()),
                               ("paramedian_sagittal", ProbeGeometry.trapezoidal())):
        for y in (truth["spinous_y_m"]["L4"], truth["gaps"][2]["y_m"]):
            origins, dirs, cosz = _world_lines(probe_pose(patient, y, orientation), probe)
            gap = (origins[:, 2] - patient.skin_z_m(origins[:, 0], origins[:, 1])) / cosz
            centres = (np.arange(_undeformed_samples(probe)) + 0.5) * probe.sample_spacing_m
            direct = patient.tissue_labels_xyz(*_points(origins, dirs, gap[:, None] + centres[None, :]))
            coarse, _ = grid_labels(patient, origins, dirs, gap, centres)
            assert coarse.shape == direct.shape
            assert np.mean(coarse != direct) < 1e-4  # a corner sample of a bone, now and then
            assert len(np.unique(direct)) >= 5  # the frame holds several tissues
