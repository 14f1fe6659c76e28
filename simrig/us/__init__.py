"""Ultrasound emulator core: B-mode frames of a medium from a probe pose (seed ch. 5).

The model, stage by stage (each stage is a public function so tests can check it alone):

1. :func:`scanline_properties` -- where each scanline goes and what tissue it meets.  The
   probe face is pressed into the skin (eq. 7.1): tissue between the skin and the first bone
   is compressed linearly (displacement 0 at the bone, the full indentation at the skin) and
   the bone and everything below move rigidly.  The indentation is the pose's penetration,
   plus whatever extra push makes the soft-tissue columns (a Winkler foundation with the
   contact model's exponential stress law, at the medium's modulus) carry the measured force;
   a face lifted off the skin is not pushed, whatever the force reads.  Echo time is the
   integral of the slowness
   along the beam, shown at depth ``c0 t / 2`` (``c0`` = 1540 m/s), so tissue faster than
   ``c0`` pulls deeper structures up (Fig. 5.16).  Scatterers are fixed in the tissue: a hash
   of the undeformed tissue coordinate and the subject's seed.
2. :func:`echo_amplitudes` -- the complex (baseband) echo before the point-spread function:
   specular reflection at each impedance step, amplitude ``(Z2 - Z1) / (Z2 + Z1)`` (intensity
   ``R`` = its square), weighted by the incidence angle on bone; every interface passed costs
   ``1 - R`` (down and back), attenuation costs ``2 alpha f`` dB per unit depth; diffuse
   scatter from the tissue field; reverberation between the face and the strongest reflector
   at multiples of its depth.
3. :func:`apply_psf` -- axial Gaussian pulse (a Gaussian-modulated cosine at the centre
   frequency, here as its complex envelope: the 10 MHz carrier needs 0.04 mm samples and a
   display sample is 0.14 mm) and a lateral beam profile set by the transmit focus, the
   aperture and dynamic receive focusing.
4. :func:`envelope` -- magnitude of the analytic signal (what a Hilbert transform of the RF
   line gives, see :func:`envelope_from_rf`), then :func:`time_gain` and :func:`log_compress`.

Uncoupled lines (face off the skin by more than the gel bridges) and a probe pressing with less
than ``contact_force_n`` give no signal: black.

:func:`render_frame` runs the stages vectorised over all scanlines;
:func:`render_frame_reference` is a plain per-scanline loop of the same model, written
independently, for benchmarks and for checking the fast path.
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
