"""An operator's own status fields through real processes: node -> launcher board -> recording."""

from __future__ import annotations

import json
from pathlib import Path

from sonoflow.mcapio import read_recording
from sonoflow.recorder import OPERATOR_FIELDS_METADATA
from tests.conftest import run_cli


def test_an_operators_fields_reach_the_board_and_the_recording(tmp_path: Path) -> None:
    rec = tmp_path / "fields.mcap"
    done = run_cli("run", "tests/flows/status-fields.yaml", "--record", str(rec))
    assert done.returncode == 0, done.stderr
    recording = read_recording(rec)
    signal = [m for m in recording.messages(keys=["status-fields/source/signal"])]
    fields = recording.metadata[OPERATOR_FIELDS_METADATA]
    counts = json.loads(fields["counter:samples"])
    assert sum(counts.values()) == len(signal) == 100  # the final counts, not a twice-a-second snapshot
    assert counts["positive"] > 0 and counts["negative"] > 0
    last = [line for line in done.stderr.splitlines() if line.split()[:1] == ["counter"]][-1]
    assert f"samples {len(signal)} (negative {counts['negative']}, positive {counts['positive']})" in last
    assert "last " in last
