"""The one switch for the rig's compiled (numba) kernels, which the contact model
(:mod:`simrig.contact_kernels`) and the emulator (:mod:`simrig.us.kernels`) each read under their
own environment variable: ``numpy`` there keeps the numpy path (for benchmarks and for checking
one against the other), and so does an install without numba."""

from __future__ import annotations

import importlib.util
import os
from functools import cache


@cache
def numba_installed() -> bool:
    return importlib.util.find_spec("numba") is not None


def switched_on(env_var: str) -> bool:
    """Whether compiled kernels run: numba installed and ``env_var`` not set to ``numpy``."""
    return os.environ.get(env_var, "numba").lower() != "numpy" and numba_installed()
