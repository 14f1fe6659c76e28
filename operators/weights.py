"""Weights files with their training metadata: ``WEIGHTS.pt`` beside ``WEIGHTS.json``, read as a checked pair.

Every model we ship is a torch state_dict plus the JSON of how it was made (seed, data, metrics). All
loaders read the pair through here, so a missing, unreadable or replaced file fails the same clear way
everywhere; each loader then checks only its own model's fields.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any


def metadata_path(weights: Path | str) -> Path:
    """Where the JSON of a weights file lives: beside it, ``.json`` for its suffix."""
    return Path(weights).with_suffix(".json")


def file_sha256(path: Path | str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_metadata(weights: Path | str, error: type[Exception], *, train_hint: str,
                  require_sha256: bool = False) -> dict[str, Any]:
    """The JSON object beside ``weights``, after checking that both files exist and, where the JSON
    records ``weights_sha256`` (or ``require_sha256``), that the weights are the ones it describes.

    ``error`` is the loader's own error type; ``train_hint`` the command that makes such weights."""
    weights = Path(weights)
    meta_file = metadata_path(weights)
    if not weights.is_file():
        raise error(f"no such weights file {weights} (train one with `{train_hint}`)")
    if not meta_file.is_file():
        raise error(f"weights {weights} have no metadata {meta_file} (it says how they were made and for which "
                    "network)")
    try:
        meta = json.loads(meta_file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"{meta_file}: not readable JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise error(f"{meta_file}: a JSON object was expected, not {type(meta).__name__}")
    digest = meta.get("weights_sha256")
    if (digest is not None or require_sha256) and digest != file_sha256(weights):
        raise error(f"{weights}: sha256 differs from {meta_file} (the weights were replaced after training)")
    return meta


def load_state(weights: Path | str, error: type[Exception]) -> dict[str, Any]:
    """The state_dict in ``weights`` (tensors only: ``weights_only``), any torch failure as ``error``."""
    import torch

    try:
        state = torch.load(Path(weights), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a corrupt or foreign file: report them as one
        raise error(f"{weights}: not a torch state_dict ({type(exc).__name__}: {exc})") from exc
    if not isinstance(state, dict):
        raise error(f"{weights}: not a torch state_dict (a {type(state).__name__})")
    return state
