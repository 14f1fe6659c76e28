"""The ultrasound emulator's public names, kept here so existing imports keep working.

The emulator lives in :mod:`simrig.us`, one module per stage; see its docstring for the model.
"""

from simrig.us import *  # noqa: F403
from simrig.us import __all__  # noqa: F401
