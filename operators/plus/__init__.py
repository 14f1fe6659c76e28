"""PLUS toolkit files: tracked sequences (.igs.mha) and device-set configs (the lab's recordings)."""

from operators.plus.sequence import PlusConfig, ReconstructionSettings, TrackedSequence, read_config, read_sequence

__all__ = ["PlusConfig", "ReconstructionSettings", "TrackedSequence", "read_config", "read_sequence"]
