"""The bone probability map on real in-vivo frames (shared/data/real_us, PLUS's test data; no labels).

What can be checked without labels is what the map claims: that what it lights is an echo with a
shadow beneath.  On the C5-2 lumbar frames (paramedian, laminar humps) the map's top 0.5 % pixels
must be much brighter than the image at their depth and have a darker band 3-10 mm below them than
the image at those depths, where brightness alone picks the skin and fascia with no shadow below;
on the L9-4 bone frame its top pixels must lie on one bone surface, wide and deep, not on the skin."""

from __future__ import annotations

from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # confidence maps of real frames (a few seconds each on a loaded core)

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "real_us"
needs_data = pytest.mark.skipif(not DATA.exists(), reason=f"shared data not present at {DATA}")


@needs_data
def test_lumbar_map_lights_echoes_with_shadows_below() -> None:
    from operators.facets.real import real_bone_maps, report_rows

    rows = report_rows([m for m in real_bone_maps(DATA, frames=(0, 4)) if "lumbar" in m.name])
    assert len(rows) == 4
    for frame in (0, 4):
        ours = next(r for r in rows if r["frame"] == frame and r["method"] == "bone probability")
        base = next(r for r in rows if r["frame"] == frame and r["method"] != "bone probability")
        assert ours["shadow_ratio"] < 0.7, ours  # measured 0.30 / 0.30
        assert ours["echo_ratio"] > 2.0, ours
        assert base["shadow_ratio"] > 0.9, base  # brightness picks layers sound passes (1.03 / 1.12)
        assert ours["top_depth_mm"] > base["top_depth_mm"] + 5.0


@needs_data
def test_bone_frame_map_lies_on_one_wide_surface() -> None:
    from operators.facets.real import real_bone_maps, report_rows

    rows = report_rows([m for m in real_bone_maps(DATA, frames=(0,)) if "bone" in m.name])
    ours = next(r for r in rows if r["method"] == "bone probability")
    base = next(r for r in rows if r["method"] != "bone probability")
    assert ours["largest_share"] > 0.6, ours
    assert ours["largest_width_mm"] > 10.0, ours
    assert ours["top_depth_mm"] > base["top_depth_mm"] + 10.0  # the surface (~23 mm), not the skin (~4 mm)


def test_missing_data_is_named(tmp_path: Path) -> None:
    from operators.facets.real import real_bone_maps

    with pytest.raises(FileNotFoundError, match="SpineUltrasound"):
        real_bone_maps(tmp_path)


@needs_data
def test_a_frame_past_the_recording_is_named() -> None:
    from operators.facets.real import real_bone_maps

    with pytest.raises(IndexError, match="frame 9"):
        real_bone_maps(DATA, frames=(9,))
