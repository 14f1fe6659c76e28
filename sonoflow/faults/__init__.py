"""Fault injection and load scenarios: what the fault suite (tests/faults/) and `sonoflow doctor` run.

Each scenario is a function ``run(profile: str) -> ScenarioResult`` (``profile`` is "quick" for the
tests and CI, "full" for the counts the issue names), so the tests and the command measure the same
thing and the doctor's table is the tests' evidence.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class ScenarioResult:
    """One row of the doctor's table: what was injected, how the rig reacted, and the measured figures."""

    scenario: str
    injected: str
    reaction: str
    figures: dict[str, float | int | str] = field(default_factory=dict)
    ok: bool = True
    problems: list[str] = field(default_factory=list)
