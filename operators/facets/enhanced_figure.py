"""The enhanced-facet figure of docs/facets.md: one rig frame over a facet joint, the operator's inputs
and its output, with the true joint beside the localiser's.

    python -m operators.facets.enhanced_figure [--seed 3] [--joint L4-L5] [--side left] \
        [--out docs/figures/facets_enhanced.png]

The frame is the guidance flow's sagittal view (the emulator's trapezoidal probe, 128 lines x 256
samples, 20 degrees, 70 mm) with the probe's central beam over the joint at the subject's own facet
distance from the midline, rendered with a fixed noise seed; it goes through
:class:`operators.facets.enhanced_op.FacetEnhancer` by the harness (``use_facet: false``: every
frame localised), as the flow runs it. Panels: the beam-space frame, its bone probability map (the
localiser's channel, 64 x 64), the scan-converted B-mode, the enhanced image (a cross marks the
true joint centre in these two) and what the enhancement added (scaled to its peak).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from simrig.ops.common import PROBE_FRAME, pose_msg


@dataclass(frozen=True)
class Example:
    frame: np.ndarray  # beam space, uint8
    info: Any  # UsImageInfo
    pose_msg: Any  # PoseStamped
    world_from_probe: np.ndarray
    joint_m: np.ndarray  # the true joint centre, patient frame
    stamp_ns: int


def rig_example(seed: int = 3, joint: str = "L4-L5", side: str = "left", *, along_offset_m: float = 0.0,
                stamp_ns: int = 1_000_000_000, n_lines: int = 128, n_samples: int = 256) -> Example:
    """A trapezoidal rig frame whose central beam passes ``along_offset_m`` from ``joint``."""
    from operators.facets.dataset import joint_centres
    from simrig.controller import Pose
    from simrig.patient import Patient
    from simrig.ultrasound import ProbeGeometry, probe_pose, render_frame
    from sonoflow.messages import UsImageInfo, header

    patient = Patient.from_seed(seed)
    target = next(j for j in joint_centres(patient) if j.name == joint and j.side == side)
    world_from_probe = probe_pose(patient, float(target.position_m[1]) + along_offset_m, "paramedian_sagittal",
                                  lateral_offset_m=float(target.position_m[0]))
    probe = ProbeGeometry.trapezoidal(half_angle_deg=20.0, n_lines=n_lines, n_samples=n_samples, depth_m=0.07)
    frame = render_frame(patient, world_from_probe, probe, force_n=2.0, noise_rng=np.random.default_rng(seed))
    axial_m, lateral_m = frame.pixel_spacing_m
    info = UsImageInfo(header=header(stamp_ns, PROBE_FRAME), geometry="trapezoidal", axial_spacing_m=float(axial_m),
                       lateral_spacing_m=float(lateral_m), depth_m=probe.depth_m, aperture_m=probe.aperture_m,
                       centre_frequency_hz=probe.center_frequency_hz,
                       steer_half_angle_deg=math.degrees(math.atan(probe.aperture_m / 2 / probe.apex_distance_m)))
    pose = pose_msg(Pose(world_from_probe[:3, 3].copy(), world_from_probe[:3, :3].copy()), stamp_ns=stamp_ns)
    return Example(np.asarray(frame.bmode, dtype=np.uint8), info, pose, np.asarray(world_from_probe),
                   np.asarray(target.position_m, dtype=np.float64), stamp_ns)


def run_enhancer(example: Example, **config: Any) -> dict[str, Any]:
    """The FacetEnhancer's outputs on one example frame, by port (the last message of each)."""
    from operators.facets.enhanced_op import FacetEnhancer
    from sonoflow.harness import run_operator
    from sonoflow.messages import image_from_array

    image = image_from_array(example.frame, stamp_ns=example.stamp_ns, frame_id=PROBE_FRAME)
    outs = run_operator(FacetEnhancer, [("probe_pose", example.pose_msg), ("image_info", example.info),
                                        ("image", image)], config={"use_facet": False, **config})
    return {port: msg for port, msg in outs}


def make_figure(out: Path, seed: int, joint: str, side: str) -> dict[str, float]:
    import cv2

    from operators.facets.bone import params_from_dict
    from operators.facets.enhanced import Fan, Grid
    from operators.facets.heatmap import input_channels, load_heatmap_model
    from operators.levels.dataset import resize_frame
    from sonoflow.messages import array_from_image

    ex = rig_example(seed, joint, side)
    got = run_enhancer(ex)
    enhanced = array_from_image(got["image"])
    spacing_m = float(got["image_info"].axial_spacing_m)
    grid = Grid(enhanced.shape[0], enhanced.shape[1], spacing_m)
    fan = Fan.from_half_angle(ex.info.aperture_m, ex.info.steer_half_angle_deg, ex.info.depth_m, ex.frame.shape[0])
    plain = array_from_image(run_enhancer(ex, min_facet_probability=1.0, use_facet=True)["image"])
    _, meta = load_heatmap_model(Path(__file__).resolve().parent / "weights" / "facets-heatmap.pt")
    bone = input_channels(resize_frame(ex.frame, 64), fan.depth_m / 64, params_from_dict(meta["bone_map"]))[1]
    truth_probe = ex.world_from_probe[:3, :3].T @ (ex.joint_m - ex.world_from_probe[:3, 3])
    t = ex.world_from_probe
    p = got["target"].pose.position
    est_probe = t[:3, :3].T @ (np.array([p.x, p.y, p.z]) - t[:3, 3])
    truth_px = grid.pixel(float(truth_probe[0]), float(truth_probe[2]))
    h = enhanced.shape[0]

    def panel(img: np.ndarray, title: str, cross: bool) -> np.ndarray:
        a = np.asarray(img, dtype=np.float64)
        if img.dtype != np.uint8:  # a map in [0, 1]: shown scaled to its peak
            a = 255.0 * a / max(float(a.max()), 1e-12)
        how = cv2.INTER_NEAREST if img.shape[0] < 100 else cv2.INTER_LINEAR
        a = np.asarray(cv2.resize(a, (round(img.shape[1] * h / img.shape[0]), h), interpolation=how), dtype=np.float64)
        rgb = cv2.cvtColor(a.astype(np.uint8), cv2.COLOR_GRAY2BGR)
        if cross:
            r, c = round(truth_px[0]), round(truth_px[1])
            cv2.drawMarker(rgb, (c, r), (0, 200, 255), markerType=cv2.MARKER_CROSS, markerSize=14, thickness=1)
        band = np.full((22, rgb.shape[1], 3), 255, np.uint8)
        cv2.putText(band, title, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        return np.vstack([band, rgb])

    panels = [panel(ex.frame, "beam space", False), panel(bone, "bone probability", False),
              panel(plain, "scan-converted B-mode", True), panel(enhanced, "enhanced (ring: localiser)", True),
              panel(enhanced.astype(np.float64) - plain, "enhanced - B-mode", False)]
    gap = np.full((panels[0].shape[0], 6, 3), 255, np.uint8)
    row = np.hstack([x for pnl in panels for x in (pnl, gap)][:-1])
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), row, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    err_mm = 1000 * math.hypot(float(est_probe[0] - truth_probe[0]), float(est_probe[2] - truth_probe[2]))
    return {"in_plane_error_mm": err_mm, "out_of_plane_mm": 1000 * abs(float(truth_probe[1])),
            "truth_x_mm": 1000 * float(truth_probe[0]), "truth_z_mm": 1000 * float(truth_probe[2]),
            "est_x_mm": 1000 * float(est_probe[0]), "est_z_mm": 1000 * float(est_probe[2]),
            "bytes": out.stat().st_size}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--joint", default="L4-L5")
    parser.add_argument("--side", default="left", choices=["left", "right"])
    parser.add_argument("--out", type=Path, default=Path("docs/figures/facets_enhanced.png"))
    args = parser.parse_args()
    result = make_figure(args.out, args.seed, args.joint, args.side)
    print(f"{args.out}: {result['bytes']} bytes; joint in the probe frame: true (x {result['truth_x_mm']:.1f}, "
          f"z {result['truth_z_mm']:.1f}) mm, localiser (x {result['est_x_mm']:.1f}, z {result['est_z_mm']:.1f}) mm, "
          f"in-plane error {result['in_plane_error_mm']:.2f} mm; joint {result['out_of_plane_mm']:.1f} mm off "
          "the plane")


if __name__ == "__main__":
    main()
