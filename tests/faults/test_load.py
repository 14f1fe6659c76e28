"""Load with a slow latest-only consumer and a stalled recorder (sonoflow/faults/load.py, quick
profile: 10 s of load, the recorder SIGSTOPped 3 s). Asserts what must hold on any machine, the
accounting, bounded memory and that the classifier took only the latest frames, and prints the
timing figures (which depend on the machine and are judged by the doctor and the benchmark)."""

from __future__ import annotations

import pytest

from sonoflow.faults import load
from sonoflow.faults.load_ops import frames_skipped

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def quick_run() -> load.LoadRun:
    seconds = load.PROFILES["quick"]
    result = load.run_load(seconds, stall_at_s=load.stall_at_s(seconds))
    print_figures(result)
    return result


def print_figures(run: load.LoadRun) -> None:
    print(f"\nload {run.seconds:g} s, recorder stalled {run.stall_s:g} s, load average {run.load_average[0]:.2f}")
    print(f"{'key':<34} {'published':>9} {'probe rx':>8} {'missed':>6} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7}"
          f" {'p99 stall':>9} {'recorded':>8} {'rec missed':>10}")
    for k in run.keys:
        print(f"{k.key:<34} {k.published:>9} {k.probe_received:>8} {k.probe_missed:>6} {k.steady_latency_ms[0]:>7.2f}"
              f" {k.steady_latency_ms[1]:>7.2f} {k.latency_ms[2]:>7.2f} {k.stall_latency_ms[1]:>9.2f}"
              f" {k.recorded:>8} {k.recorder_missed_meta!s:>10}")
    c = run.classifier
    print(f"classifier: in {c.get('in_by_port')}, dropped {c.get('dropped_by_key')}, missed {c.get('missed')},"
          f" fields {c.get('fields')}; label age in frames p50/p99/max {run.label_lag_frames}")
    for name, first, last, peak in run.processes:
        print(f"RSS {name:<28} first third {first:7.1f} MB, last third {last:7.1f} MB, max {peak:7.1f} MB")


def test_every_message_is_received_dropped_or_missed_exactly(quick_run: load.LoadRun) -> None:
    assert quick_run.exit_code == 0, quick_run.log_tail
    assert quick_run.stall_window_s is not None, "the recorder was never stopped"
    assert load.accounting_problems(quick_run) == []
    # the identity is not empty: every key was published in full at its rate, and recorded
    wrench = quick_run.key("/rig/wrench")
    assert wrench.published >= 0.9 * load.PROFILES["quick"] * 1000
    assert all(k.recorded > 0 for k in quick_run.keys)


def test_the_recorder_reports_what_its_stall_cost_per_key(quick_run: load.LoadRun) -> None:
    for k in quick_run.keys:
        assert k.recorder_missed_meta is not None, f"{k.key}: no sonoflow.missed entry"
        assert k.recorder_missed_meta == k.published - k.recorded == k.recorder_gaps


def test_memory_stays_flat_in_every_process(quick_run: load.LoadRun) -> None:
    assert {name.split(" (")[0] for name, *_ in quick_run.processes} >= {"rig", "camera", "classifier", "recorder"}
    assert load.memory_problems(quick_run) == []


def test_the_slow_classifier_only_saw_latest_frames(quick_run: load.LoadRun) -> None:
    assert load.latest_only_problems(quick_run) == []
    fields = quick_run.classifier["fields"]
    frames = quick_run.key("/camera/image").published
    handled = fields["handled"]
    dropped = sum(quick_run.classifier["dropped_by_key"].values())
    # what it skipped between the frames it handled is what its queue of one dropped (or the transport missed)
    assert fields["skipped"] <= dropped + quick_run.classifier["missed"]
    assert handled + fields["skipped"] <= frames
    assert handled < frames / 2  # 10 Hz out of 30 Hz in


def test_frames_skipped_counts_from_stamps() -> None:
    period = 1_000_000_000 // 30
    assert frames_skipped(None, 5 * period, period) == 0
    assert frames_skipped(4 * period, 5 * period, period) == 0
    assert frames_skipped(4 * period, 8 * period, period) == 3


def test_the_memory_and_latest_only_checks_catch_what_they_are_for(quick_run: load.LoadRun) -> None:
    limit = load.MEMORY_GROWTH_LIMIT_MB
    grown = [(name, first, first + 2 * limit, peak) for name, first, _, peak in quick_run.processes
             if first == first]  # a short-lived fork has no samples in the window (NaN)
    assert len(load.memory_problems(load.LoadRun(**{**quick_run.__dict__, "processes": grown}))) == len(grown)
    fifo = {**quick_run.classifier, "dropped_by_key": {}, "fields": {"handled": 100, "back_to_back": 99}}
    problems = load.latest_only_problems(load.LoadRun(**{**quick_run.__dict__, "classifier": fifo}))
    assert len(problems) == 2


def test_the_scenario_row_carries_the_figures(quick_run: load.LoadRun) -> None:
    row = load.scenario_result(quick_run)
    print(f"doctor row: ok={row.ok} {row.reaction}; targets: "
          f"{ {k: v for k, v in row.figures.items() if k.startswith('target ')} }")
    assert row.ok, row.problems  # the behaviour; latency is a target of the machine, printed
    assert row.figures["force_published"] == quick_run.key("/rig/wrench").published
    assert sum(k.startswith("target ") for k in row.figures) == 2
