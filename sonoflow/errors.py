"""One error hierarchy: every message says what was wrong and where."""

from __future__ import annotations


class SonoflowError(Exception):
    """Base of every error sonoflow raises on purpose."""


class FlowError(SonoflowError):
    """A flow file is malformed or its graph does not check."""


class RecordingError(SonoflowError):
    """A recording is missing, truncated, corrupt or hostile."""


class MessageError(SonoflowError):
    """A payload could not be encoded or decoded as its declared type."""


class OperatorError(SonoflowError):
    """An operator misbehaved: bad output port, wrong output type, bad config."""
