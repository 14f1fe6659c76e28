"""``sonoflow doctor``: run the fault scenarios and print, per scenario, what was injected, how the rig
reacted and the measured figures, as one Markdown table under the CPU model.

Figures with a target (``target ...`` entries) go into their own pass/fail column: they are
measurements of this machine, not the behaviour the fault suite asserts (the ``ok`` column).
"""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Callable
from typing import IO

from sonoflow.faults import ScenarioResult

SCENARIOS = {
    "operator-kill": "sonoflow.faults.operator_kill",
    "recorder-kill": "sonoflow.faults.recorder_kill",
    "operator-stop": "sonoflow.faults.operator_stop",
    "commander-kill": "sonoflow.faults.commander_kill",
    "router-kill": "sonoflow.faults.router_kill",
    "load": "sonoflow.faults.load",
}
"""Scenario name -> module with ``run(profile) -> ScenarioResult``; a module not (yet) there is skipped."""


def available() -> dict[str, Callable[[str], ScenarioResult]]:
    """The scenarios whose module imports and has a ``run``, in table order."""
    found = {}
    for name, module_name in SCENARIOS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue
        run = getattr(module, "run", None)
        if callable(run):
            found[name] = run
    return found


def _cell(text: object) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def render(results: list[ScenarioResult], *, cpu: str, profile: str, seconds: dict[str, float]) -> str:
    """The Markdown table: one row per scenario."""
    lines = [
        f"CPU: {cpu}",
        f"profile: {profile}",
        "",
        "| scenario | injected | reaction | figures | targets | behaviour | run (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        figures = "; ".join(f"{k}: {v}" for k, v in r.figures.items() if not k.startswith("target "))
        targets = "; ".join(f"{k.removeprefix('target ')}: {v}" for k, v in r.figures.items()
                            if k.startswith("target ")) or "-"
        behaviour = "ok" if r.ok else "FAILED: " + "; ".join(r.problems)
        lines.append(f"| {_cell(r.scenario)} | {_cell(r.injected)} | {_cell(r.reaction)} | {_cell(figures)} | "
                     f"{_cell(targets)} | {_cell(behaviour)} | {seconds.get(r.scenario, 0.0):.1f} |")
    return "\n".join(lines)


def main(profile: str, only: str | None, out: IO[str] = sys.stdout) -> int:
    """Run the scenarios (or those named in ``only``, comma-separated); 0 when every scenario
    behaved, 1 when one did not, 2 for a bad name."""
    from sonoflow.errors import SonoflowError
    from sonoflow.procfs import cpu_model

    scenarios = available()
    names = [n.strip() for n in only.split(",") if n.strip()] if only is not None else list(scenarios)
    unknown = [n for n in names if n not in scenarios]
    if unknown or not names:
        known = ", ".join(scenarios) or "none"
        print(f"sonoflow doctor: no scenario {(unknown or [only or ''])[0]!r} (known: {known})", file=sys.stderr)
        return 2
    chosen = {n: scenarios[n] for n in names}
    results: list[ScenarioResult] = []
    seconds: dict[str, float] = {}
    for name, run in chosen.items():
        print(f"doctor: running {name} ({profile})...", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        try:
            result = run(profile)
        except (SonoflowError, OSError) as exc:
            result = ScenarioResult(scenario=name, injected="(not injected)", reaction=str(exc), ok=False,
                                    problems=[f"{type(exc).__name__}: {exc}"])
        seconds[result.scenario] = time.monotonic() - t0
        results.append(result)
    out.write(render(results, cpu=cpu_model(), profile=profile, seconds=seconds) + "\n")
    return 0 if all(r.ok for r in results) else 1
