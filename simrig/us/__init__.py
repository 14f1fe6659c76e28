"""Ultrasound emulator core: B-mode frames of a medium from a probe pose (seed ch. 5).

One module per stage; ``simrig.ultrasound`` re-exports the public names.  Stage by stage (each a
public function so tests can check it alone; sources and ranges in each module's docstring):

1. :func:`scanline_properties` (``properties.py``) -- where each scanline goes and what tissue
   it meets.  The tissue is looked up coarse-to-fine (:func:`grid_labels`).  The probe face is
   pressed into the skin (eq. 7.1): tissue between the skin and its support is compressed
   linearly (displacement 0 at the support, the full indentation at the skin), the support
   being the lower envelope of the bones along a 45-degree cone (:func:`support_envelope_m`),
   so the field is continuous across lines and bone moves rigidly.  The indentation is the
   pose's penetration plus whatever extra push makes the soft-tissue columns (a Winkler
   foundation with the contact model's exponential stress law) carry the measured force; a
   face lifted off the skin is not pushed.  Echo time is the integral of the slowness along
   the beam, shown at depth ``c0 t / 2``, so tissue faster than ``c0`` pulls deeper structures
   up (Fig. 5.16).  Scatterers are fixed in the tissue (``speckle.py``).  The elevation side
   slices' first bones (``elevation.py``) and each line's coupling (``coupling.py``: dry gel,
   thin film, oblique incidence, independent of the anatomy) are found here too.
2. :func:`echo_amplitudes` (``echo.py``) -- the complex (baseband) echo before the PSF:
   reflection ``(Z2 - Z1) / (Z2 + Z1)`` at each impedance step, weighted by the incidence
   angle on bone; ``1 - R`` per interface passed (down and back); attenuation ``2 alpha f`` dB
   per unit depth; diffuse scatter; the elevation partial volume; reverberation between the
   face and the strongest reflector at multiples of its depth; the coupling factor.
3. Receiver noise, then :func:`apply_psf` (``beam.py``) -- axial Gaussian pulse and envelope
   filter (as a complex envelope: the 10 MHz carrier needs 0.04 mm samples, a display sample
   is 0.14 mm), lateral beam from the transmit focus, dynamic receive focus and apodization,
   plus a side-lobe and clutter pedestal.
4. :func:`envelope` (``display.py``) -- magnitude of the analytic signal (what a Hilbert
   transform of the RF gives, see :func:`envelope_from_rf`), then :func:`time_gain` (slope and
   sliders) and :func:`log_compress`; :func:`draw_session_settings` varies gain, TGC, dynamic
   range and gel per session.

Uncoupled lines (face off the skin by more than the gel bridges) and a probe pressing with less
than ``contact_force_n`` give no signal: black.

:func:`render_frame` (``render.py``) runs the stages vectorised over all scanlines, the
per-sample loops (display grid and speckle, echo chain, side slices, reverberation, noise) in
numba kernels when numba is installed (``kernels.py``: the same bytes as the numpy path, which
``SIMRIG_US_KERNELS=numpy`` selects);
:func:`render_frame_reference` (``reference.py``) is a plain per-scanline loop of the same
model, written separately, for benchmarks and for checking the fast path.  Phantoms, including
the planning chapter's (seed Fig. 8.1, Table 8.1), are in ``phantoms.py``; image statistics for
the comparison with real frames in ``realism.py``.
"""

from simrig.us.beam import apply_psf, axial_sigma_m, elevation_sigma_m, lateral_beam_sigma_m
from simrig.us.coupling import coupling_amplitude, dry_patch_field
from simrig.us.display import (
    NOISE_LEVEL,
    SESSION_RANGES,
    draw_session_settings,
    envelope,
    envelope_from_rf,
    log_compress,
    scan_convert,
    time_gain,
)
from simrig.us.echo import SCATTER_AMPLITUDE, echo_amplitudes, incidence_weights
from simrig.us.geometry import ProbeGeometry, probe_pose, scanline_geometry
from simrig.us.phantoms import (
    CH8_PHANTOMS,
    TABLE_8_1,
    Medium,
    Phantom,
    PhantomBox,
    PhantomPrimitive,
    ch8_phantom,
    ch8_tissues,
    homogeneous_tissue,
)
from simrig.us.properties import (
    ScanlineProperties,
    displacement_m,
    extra_push_m,
    first_bone_index,
    grid_labels,
    scanline_properties,
    support_envelope_m,
)
from simrig.us.reference import render_frame_reference
from simrig.us.render import Frame, render_frame
from simrig.us.speckle import speckle_field
from simrig.us.tables import SLICE_THICKNESS_M

__all__ = [
    "CH8_PHANTOMS",
    "NOISE_LEVEL",
    "SCATTER_AMPLITUDE",
    "SESSION_RANGES",
    "SLICE_THICKNESS_M",
    "TABLE_8_1",
    "Frame",
    "Medium",
    "Phantom",
    "PhantomBox",
    "PhantomPrimitive",
    "ProbeGeometry",
    "ScanlineProperties",
    "apply_psf",
    "axial_sigma_m",
    "ch8_phantom",
    "ch8_tissues",
    "coupling_amplitude",
    "displacement_m",
    "draw_session_settings",
    "dry_patch_field",
    "echo_amplitudes",
    "elevation_sigma_m",
    "envelope",
    "envelope_from_rf",
    "extra_push_m",
    "first_bone_index",
    "grid_labels",
    "homogeneous_tissue",
    "incidence_weights",
    "lateral_beam_sigma_m",
    "log_compress",
    "probe_pose",
    "render_frame",
    "render_frame_reference",
    "scan_convert",
    "scanline_geometry",
    "scanline_properties",
    "speckle_field",
    "support_envelope_m",
    "time_gain",
]
