"""Shadowing-aware scan planning (seed ch. 8): volume coverage and shadow reduction optimisers.

Pure cores: ``geometry`` (volume of interest, candidate poses, coverage d(t, v) of eq. 8.1),
``objectives`` (eq. 8.2-8.6), ``optimise`` (the optimisers, baselines, visiting order, scan time),
``occlusion`` (which voxels a sweep saw, from its confidence maps), ``evaluate`` (the experiment of
Tables 8.2-8.3).  Operators: ``ops.ShadowAwarePlanner`` (drives the robot), ``rig`` (the robot and
emulator on a ch. 8 phantom), ``volume_png.SlicesPng`` (the compounded volume's slices as a PNG).
"""

from operators.planning.geometry import PlanningError, Poses, ProbeModel, Voi, coverage_matrix, default_candidates
from operators.planning.objectives import Coefficients, shadow_reduction_energy, volume_coverage_energy
from operators.planning.occlusion import VoxelConfidence
from operators.planning.optimise import (
    Plan,
    perpendicular_plan,
    random_plan,
    shadow_reduction_plan,
    volume_coverage_plan,
)

__all__ = ["Coefficients", "Plan", "PlanningError", "Poses", "ProbeModel", "Voi", "VoxelConfidence",
           "coverage_matrix", "default_candidates", "perpendicular_plan", "random_plan", "shadow_reduction_energy",
           "shadow_reduction_plan", "volume_coverage_energy", "volume_coverage_plan"]
