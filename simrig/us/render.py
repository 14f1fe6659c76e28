"""Frames: the vectorised renderer that runs the four stages, and what a frame carries."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from simrig.us._util import _G, BoolArray, Float32Array, FloatArray, LabelArray, _as_matrix, _line_blocks, _read_only
from simrig.us.beam import _psf, apply_psf
from simrig.us.display import NOISE_LEVEL, _add_electronic_noise, _log_compress_in_place, _time_gain_cached, envelope
from simrig.us.echo import echo_amplitudes
from simrig.us.geometry import ProbeGeometry
from simrig.us.phantoms import Medium
from simrig.us.properties import ScanlineProperties, scanline_properties


@dataclass(frozen=True, eq=False)
class Frame:
    """One B-mode frame before scan conversion: rows are samples (depth), columns scanlines.

    ``bone_mask`` marks the visible bone: the first ``bone_label_thickness_m`` of bone along
    each coupled line (what the seed's annotators outline).  ``labels`` is the tissue at every
    sample.  ``vertebra_present`` and ``level`` are the ground truth under the probe centre.
    """

    bmode: NDArray[np.uint8]
    pixel_spacing_m: tuple[float, float]
    bone_mask: BoolArray
    labels: LabelArray
    vertebra_present: bool
    level: str | None
    coupled: BoolArray
    indentation_m: FloatArray
    in_contact: bool



def _assemble(
    medium: Medium,
    world_from_probe: object,
    probe: ProbeGeometry,
    props: ScanlineProperties,
    bmode_lines: NDArray[np.uint8],
) -> Frame:
    first = props.first_bone
    band = round(probe.bone_label_thickness_m / probe.sample_spacing_m)
    # The mask is at most ``band`` samples per line: set those, in display layout, directly.
    mask = np.zeros((probe.n_samples, probe.n_lines), dtype=bool)
    lines = np.flatnonzero((first >= 0) & props.coupled)
    if lines.size and band > 0:
        rows = first[lines, None] + np.arange(band)[None, :]
        cols = np.broadcast_to(lines[:, None], rows.shape)
        keep = rows < probe.n_samples
        rows, cols = rows[keep], cols[keep]
        is_bone = np.array([t.is_bone for t in medium.tissues])
        mask[rows, cols] = is_bone[props.labels[cols, rows]]
    centre = _as_matrix(world_from_probe)[:3, 3]
    present, level = medium.vertebra_at(float(centre[0]), float(centre[1]))
    return Frame(
        bmode=_transposed(bmode_lines),
        pixel_spacing_m=(probe.sample_spacing_m, probe.line_pitch_m),
        bone_mask=mask,
        labels=_transposed(props.labels),
        vertebra_present=present,
        level=level,
        coupled=props.coupled,
        indentation_m=props.indentation_m,
        in_contact=props.in_contact and bool(props.coupled.any()),
    )



def _transposed(lines: NDArray[_G]) -> NDArray[_G]:
    """``lines.T`` as a C-ordered array, copied a block of lines at a time: the block stays in
    cache, which makes byte-sized images about twice as fast to transpose."""
    out: NDArray[_G] = np.empty(lines.shape[::-1], dtype=lines.dtype)
    for sl in _line_blocks(lines.shape[0]):
        out[:, sl] = lines[sl].T
    return out



@lru_cache(maxsize=16)
def noise_before_psf(probe: ProbeGeometry) -> Float32Array:
    """Per-sample noise level before the PSF that is ``NOISE_LEVEL`` after it (the PSF's
    diffuse normalisation, as for scatter)."""
    return _read_only(np.asarray(NOISE_LEVEL * _psf(probe)[3], dtype=np.float32))


def render_frame(
    medium: Medium,
    world_from_probe: object,
    probe: ProbeGeometry,
    *,
    force_n: float,
    noise_rng: np.random.Generator | None = None,
) -> Frame:
    """A B-mode frame of ``medium`` seen from ``world_from_probe`` (4x4, patient frame).

    Deterministic: the speckle comes from the medium's seed, so the same pose and force give
    the same bytes.  ``noise_rng`` adds receiver noise (one draw per frame) when given.  The
    scanner settings (gain, TGC, dynamic range) and the gel are fields of ``probe``: draw them
    per session with :func:`simrig.us.display.draw_session_settings`.
    """
    props = scanline_properties(medium, world_from_probe, probe, force_n=force_n)
    echo = echo_amplitudes(props, medium.tissues, probe)
    # Receiver noise passes the receive filters like the echo (band-limited, shared channels
    # between neighbouring lines): added before the PSF, scaled to NOISE_LEVEL after it.
    _add_electronic_noise(echo, noise_rng, noise_before_psf(probe), props.coupled)
    iq = apply_psf(echo, probe)
    env = envelope(iq)
    env *= _time_gain_cached(probe)[None, :]
    return _assemble(medium, world_from_probe, probe, props, _log_compress_in_place(env, probe))
