"""The enhanced facet image (operators/facets/enhanced.py): scan geometry, the region, the
enhancement, bad input; and the FacetEnhancer operator on a rig frame through the harness."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from operators.facets.enhanced import (
    EnhancedImageError,
    Fan,
    Grid,
    enhance_facet,
    enhanced_facet_frame,
    heat_region,
    scan_convert,
    scanline_pixel,
)
from operators.facets.heatmap import FrameGeometry, pixel_to_probe_m, probe_to_pixel

FAN = Fan.from_half_angle(0.038, 20.0, 0.07, 256)


pytestmark = pytest.mark.usefixtures("torch_one_thread")


# -- geometry ---------------------------------------------------------------------------------------


def test_scanline_pixels_agree_with_the_localisers_geometry() -> None:
    g = FrameGeometry(FAN.aperture_m, FAN.apex_distance_m, FAN.depth_m, FAN.n_samples, 64)
    rng = np.random.default_rng(0)
    x, z = rng.uniform(-0.03, 0.03, 50), rng.uniform(0.001, 0.069, 50)
    assert np.allclose(scanline_pixel(x, z, 64, 64, FAN), probe_to_pixel(x, z, g), atol=1e-9)
    # and back: the localiser's pixel_to_probe_m is the inverse at any (rows, cols) = (size, size)
    rows, cols = scanline_pixel(x, z, 64, 64, FAN)
    assert np.allclose(pixel_to_probe_m(rows, cols, g), (x, z), atol=1e-9)


def test_the_fan_half_angle_gives_the_trapezoids_apex() -> None:
    assert FAN.apex_distance_m == pytest.approx(0.019 / math.tan(math.radians(20)))
    assert math.isinf(Fan.from_half_angle(0.038, 0.0, 0.07, 256).apex_distance_m)
    grid = Grid.covering(FAN, 0.0005)
    assert grid.cols % 2 == 1 and grid.cols * 0.0005 >= 2 * FAN.half_width_m()
    assert grid.rows == 140


def test_scan_conversion_puts_each_line_where_it_points() -> None:
    rows, cols = 256, 128
    frame = np.tile(np.arange(cols, dtype=np.float64), (rows, 1))  # value = line index
    grid = Grid.covering(FAN, 0.0005)
    out, inside = scan_convert(frame, FAN, grid)
    # A point on line l at distance d: x = x0 + d sin(theta), z = d cos(theta)
    for line in (0, 40, 127):
        x0 = ((line + 0.5) / cols - 0.5) * FAN.aperture_m
        theta = math.atan(x0 / FAN.apex_distance_m)
        d = 0.05
        r, c = grid.pixel(x0 + d * math.sin(theta), d * math.cos(theta))
        assert out[round(r), round(c)] == pytest.approx(line, abs=1.5)
        assert inside[round(r), round(c)]
    assert not inside[0, 0] and not inside[-1, 0] and out[-1, 0] == 0  # the corners lie outside the fan
    assert inside[:, grid.cols // 2].mean() > 0.95


def test_a_linear_frame_converts_to_itself_resampled() -> None:
    linear = Fan(0.038, math.inf, 0.07, 140)
    grid = Grid(rows=140, cols=77, spacing_m=0.0005)  # 77 columns of 0.5 mm: 38.5 mm, the aperture and a bit
    frame = np.random.default_rng(1).integers(0, 256, (140, 76)).astype(np.float64)
    out, inside = scan_convert(frame, linear, grid)
    assert inside[:, 1:-1].all() and inside.all()
    assert np.corrcoef(out[:, 1:-1].ravel(), frame[:, 1:].ravel())[0, 1] > 0.5


# -- the region and the enhancement -----------------------------------------------------------------


def test_the_heat_region_peaks_where_the_heat_is() -> None:
    heat = np.zeros((80, 100))
    heat[30, 60] = 1.0
    region = heat_region(heat, 0.0005, sigma_m=0.002)
    assert region.max() == pytest.approx(1.0) and np.unravel_index(region.argmax(), region.shape) == (30, 60)
    assert region[30, 60 + 4] > region[30, 60 + 8] > 0  # falls off with distance (4 px of 0.5 mm = 2 mm)
    assert region[70, 10] == 0.0 and (region[:, :30] == 0).all()  # under the cutoff: exactly 0
    assert (heat_region(np.zeros((5, 5)), 0.001) == 0).all()


@pytest.mark.parametrize("heat, why", [(np.full((4, 4), -1.0), "non-negative"), (np.full((4, 4), np.nan), "finite"),
                                       (np.zeros(4), "2-D")])
def test_a_bad_heat_map_is_refused(heat: np.ndarray, why: str) -> None:
    with pytest.raises(EnhancedImageError, match=why):
        heat_region(heat, 0.001)


def _synthetic() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(2)
    bmode = rng.integers(10, 120, (60, 80)).astype(np.uint8)
    bone = np.zeros((60, 80))
    bone[20, :] = 1.0  # a bone line across the whole image
    bmode[20, :] = 150
    rr, cc = np.mgrid[0:60, 0:80]
    region = np.exp(-((rr - 22) ** 2 + (cc - 30) ** 2) / (2 * 5.0 ** 2))
    region[region < 0.05] = 0.0
    return bmode, bone, region


def test_the_facet_region_is_brighter_and_the_rest_is_the_bmode() -> None:
    bmode, bone, region = _synthetic()
    out = enhance_facet(bmode, bone, region)
    assert out.dtype == np.uint8 and out.shape == bmode.shape
    inside, outside = region > 0, region == 0
    assert np.array_equal(out[outside], bmode[outside])  # bone outside the region too: row 20 beyond it
    assert (out[inside].astype(int) >= bmode[inside]).all()
    core = region > 0.8
    assert out[core].mean() > bmode[core].mean() + 30  # lift 0.3 of the way to white, at least 0.8 of it
    # at the same region weight, bone gains more than tissue
    assert out[20, 30] > 240  # region 0.92 there: 0.92 of the way to white
    gain = (out.astype(float) - bmode) / (255.0 - bmode)
    assert gain[20, 30] > gain[22, 30] + 0.3
    # the grey order within the region is kept where bone is equal (a monotone map per pixel)
    r0 = out[24, 25:36].astype(int), bmode[24, 25:36].astype(int)
    assert all((np.sign(np.diff(r0[0])) * np.sign(np.diff(r0[1]))) >= 0)


def test_the_ring_marks_the_estimate() -> None:
    bmode, bone, region = _synthetic()
    out = enhance_facet(bmode, bone, np.zeros_like(region), marker_px=(40.0, 50.0), marker_radius_px=6)
    changed = np.argwhere(out != bmode)
    assert len(changed) > 20 and (out[out != bmode] == 255).all()
    radii = np.hypot(changed[:, 0] - 40, changed[:, 1] - 50)
    assert radii.min() > 5 and radii.max() < 7.1


@pytest.mark.parametrize("kwargs, why", [
    ({"bone": np.zeros((3, 3))}, "bone map has shape"),
    ({"region": np.full((60, 80), 1.5)}, r"region map must hold values in \[0, 1\]"),
    ({"bmode": np.zeros((60, 80, 3))}, "2-D"),
    ({"bmode": np.full((60, 80), 300.0)}, r"grey in \[0, 255\]"),
    ({"lift": 0.6, "boost": 0.6}, "lift and boost"),
    ({"marker_px": (math.nan, 1.0)}, "finite"),
])
def test_bad_enhancement_input_says_what(kwargs: dict[str, Any], why: str) -> None:
    bmode, bone, region = _synthetic()
    args: dict[str, Any] = {"bmode": bmode, "bone": bone, "region": region, **kwargs}
    with pytest.raises(EnhancedImageError, match=why):
        enhance_facet(args.pop("bmode"), args.pop("bone"), args.pop("region"), **args)


def test_a_bad_frame_or_fan_is_refused() -> None:
    with pytest.raises(EnhancedImageError, match="2-D"):
        scan_convert(np.zeros(10), FAN, Grid(4, 5, 0.001))
    with pytest.raises(EnhancedImageError, match="NaN"):
        scan_convert(np.full((4, 4), np.nan), FAN, Grid(4, 5, 0.001))
    with pytest.raises(EnhancedImageError, match="positive aperture"):
        Fan(0.0, 1.0, 0.07, 256)
    with pytest.raises(EnhancedImageError, match="steer_half_angle_deg"):
        Fan.from_half_angle(0.038, 95.0, 0.07, 256)
    with pytest.raises(EnhancedImageError, match="spacing_m"):
        Grid.covering(FAN, 0.0)


def test_the_whole_frame_is_enhanced_where_the_heat_map_says() -> None:
    rng = np.random.default_rng(3)
    frame = rng.integers(20, 100, (256, 128)).astype(np.uint8)
    bone = np.zeros((64, 64))
    heat = np.zeros((64, 64))
    heat[30, 40] = 1.0
    g = FrameGeometry(FAN.aperture_m, FAN.apex_distance_m, FAN.depth_m, 256, 64)
    x, z = (float(v) for v in pixel_to_probe_m(30.0, 40.0, g))
    out = enhanced_facet_frame(frame, bone, heat, (x, z), FAN, spacing_m=0.0005, region_sigma_m=0.002)
    plain = enhanced_facet_frame(frame, bone, None, None, FAN, spacing_m=0.0005).pixels
    gain = out.pixels.astype(float) - plain
    assert out.pixels.shape == plain.shape == (out.grid.rows, out.grid.cols)
    r, c = out.grid.pixel(x, z)
    assert out.joint_px == pytest.approx((r, c))
    centre = np.unravel_index(np.argmax(np.where(out.pixels == 255, 0, gain)), gain.shape)
    assert math.hypot(centre[0] - r, centre[1] - c) < 4  # within 2 mm of the localiser's pixel
    far = np.hypot(*np.mgrid[0:gain.shape[0], 0:gain.shape[1]] - np.array([r, c])[:, None, None]) > 30
    assert (gain[far] == 0).all()


# -- the operator -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def example() -> Any:
    from operators.facets.enhanced_figure import rig_example

    return rig_example(3, "L4-L5", "left")


def _run(example: Any, facet: float | None, **config: Any) -> list[tuple[str, Any]]:
    from operators.facets.enhanced_op import FacetEnhancer
    from sonoflow.harness import run_operator
    from sonoflow.messages import Sample, header, image_from_array

    image = image_from_array(example.frame, stamp_ns=example.stamp_ns, frame_id="probe")
    inputs: list[tuple[str, Any]] = [("probe_pose", example.pose_msg), ("image_info", example.info)]
    if facet is not None:
        inputs.append(("facet", Sample(header=header(example.stamp_ns, "probe"), value=facet)))
    else:
        config = {"use_facet": False, **config}
    return run_operator(FacetEnhancer, [*inputs, ("image", image)], config=config)


def test_the_operator_marks_the_joint_on_a_facet_frame(example: Any) -> None:
    from sonoflow.messages import array_from_image, stamp_ns_of

    outs = _run(example, 0.9)
    assert [p for p, _ in outs] == ["image_info", "frame_pose", "image", "target"]
    got = dict(outs)
    assert all(stamp_ns_of(m) == example.stamp_ns for m in got.values())
    pixels = array_from_image(got["image"])
    info = got["image_info"]
    assert info.geometry == "cartesian" and info.axial_spacing_m == info.lateral_spacing_m == pytest.approx(0.0003)
    assert pixels.dtype == np.uint8 and pixels.shape == (round(info.depth_m / 0.0003), round(info.aperture_m / 0.0003))
    assert got["frame_pose"].pose == example.pose_msg.pose
    p = got["target"].pose.position
    t = example.world_from_probe
    est = t[:3, :3].T @ (np.array([p.x, p.y, p.z]) - t[:3, 3])
    truth = t[:3, :3].T @ (example.joint_m - t[:3, 3])
    assert abs(est[1]) < 1e-9  # in the image plane
    assert math.hypot(est[0] - truth[0], est[2] - truth[2]) < 3.0e-3  # the shipped U-Net: 0.5 mm on this frame
    plain = array_from_image(dict(_run(example, 0.1))["image"])
    assert (pixels.astype(int) >= plain).all() and (pixels > plain).sum() > 500
    grid = Grid(pixels.shape[0], pixels.shape[1], 0.0003)
    r, c = grid.pixel(float(est[0]), float(est[2]))
    changed = np.argwhere(pixels != plain)
    assert np.hypot(*(changed.mean(0) - (r, c))) < 20  # the change is centred near the estimate (6 mm)


def test_a_frame_that_is_not_a_facet_frame_is_the_plain_bmode(example: Any) -> None:
    from sonoflow.messages import array_from_image

    outs = _run(example, 0.1)
    assert [p for p, _ in outs] == ["image_info", "frame_pose", "image"]
    pixels = array_from_image(dict(outs)["image"])
    bmode, inside = scan_convert(example.frame, FAN, Grid(*pixels.shape, 0.0003))
    assert np.array_equal(pixels, np.clip(np.rint(bmode), 0, 255).astype(np.uint8))
    assert (pixels[~inside] == 0).all()


def test_the_operator_is_deterministic_and_skips_the_other_probe_mode(example: Any) -> None:
    from dataclasses import replace

    from sonoflow.messages import encode

    a, b = _run(example, None), _run(example, None)
    assert [encode(m) for _, m in a] == [encode(m) for _, m in b] and len(a) == 4
    linear_info = type(example.info)(**{**{f: getattr(example.info, f) for f in example.info.__dataclass_fields__},
                                        "geometry": "linear"})
    assert _run(replace(example, info=linear_info), 0.9) == []


def test_bad_operator_config_is_refused(example: Any, tmp_path: Any) -> None:
    from operators.facets.heatmap import HeatmapModelError

    with pytest.raises(ValueError, match="lift \\+ boost"):
        _run(example, 0.9, lift=0.6, boost=0.6)
    with pytest.raises(HeatmapModelError):
        _run(example, 0.9, heatmap_weights=str(tmp_path / "none.pt"))
