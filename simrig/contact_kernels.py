"""Compiled (numba) kernels for the skin contact model, which runs every physics step (1 kHz).

Why: on 45 face samples every numpy call costs about a microsecond whatever its size, and the
realistic contact made some forty of them per step.  The kernels fuse the elementwise part
(grid lookup, strain, layer law) into two calls with the same bytes (see
:mod:`simrig._contact_kernels_numba`).  The numpy path stays: it runs where numba is not
installed, for surfaces other than :class:`~simrig.tissue_contact.GriddedTissue`, and with
``SIMRIG_CONTACT_KERNELS=numpy`` in the environment (for benchmarks and for checking one
against the other).  Compiled code is cached on disk (``__pycache__``).
"""

from __future__ import annotations

from functools import cache
from types import ModuleType

from simrig.kernels import switched_on


def enabled() -> bool:
    """Whether the compiled kernels run (numba installed and not switched off by the environment)."""
    return switched_on("SIMRIG_CONTACT_KERNELS")


@cache
def impl() -> ModuleType:
    """The kernels, imported on first use so that importing the rig does not load numba where
    no contact is computed."""
    from simrig import _contact_kernels_numba

    return _contact_kernels_numba


def warm() -> None:
    """Load numba and the cached kernels now (about 0.7 s of CPU the first time in a process), so
    that the first contact step of a running flow does not pay it; pure calls on dummy inputs of
    the types the contact model passes, no state touched."""
    if not enabled():
        return
    import numpy as np

    kernels = impl()
    points = np.zeros((1, 3))
    corners = np.zeros((8, 1))
    skin, thick, _, s, gamma_s, _ = kernels.grid_strain(points, 5e-4, 0.0, corners, 1, 0.0, 0.0, 1e-3, 1e-3, 2, 2,
                                                        2e-3, 3.0)
    _, _, _, stiffness, skin_grad, _ = kernels.layer_terms(skin, thick, s, gamma_s, np.expm1(gamma_s), 8e4, 3.0,
                                                           5e-4)
    kernels.normal_per_sample(skin_grad, points, 0.0, 0.01, stiffness, thick[0], s, s > 0.0, 1e-5)
