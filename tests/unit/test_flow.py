"""Flow schema: golden files (valid ones load, invalid ones give exactly the expected text) and the API."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from sonoflow.errors import FlowError
from sonoflow.flow import DEFAULT_QUEUE_SIZE, Flow, load_flow, parse_flow, parse_timer, to_mermaid
from sonoflow.messages import Image, Sample, Summary, Tick, msgtype_of
from tests.conftest import demo_flow_text_without_record

REPO = Path(__file__).resolve().parents[2]
GOLDEN = REPO / "tests" / "flows" / "golden"
VALID = sorted(GOLDEN.glob("valid-*.yaml"))
INVALID = sorted(GOLDEN.glob("invalid-*.yaml"))

IMAGE, SAMPLE, SUMMARY, TICK = (msgtype_of(t) for t in (Image, Sample, Summary, Tick))


@pytest.fixture
def at_repo_root(monkeypatch: pytest.MonkeyPatch) -> None:
    """Golden messages name files relative to the repository root, so load them from there."""
    monkeypatch.chdir(REPO)


def golden(name: str, **kwargs: object) -> Flow:
    return load_flow(GOLDEN / name, **kwargs)  # type: ignore[arg-type]


def flow_error(text: str, **kwargs: object) -> str:
    with pytest.raises(FlowError) as info:
        parse_flow(text, **kwargs)  # type: ignore[arg-type]
    return str(info.value)


# ------------------------------------------------------------------------------------------------
# Golden files


def test_golden_files_are_paired() -> None:
    expected = {p.with_suffix(".yaml") for p in GOLDEN.glob("invalid-*.expected")}
    assert expected == set(INVALID)
    assert len(VALID) >= 5 and len(INVALID) >= 12


@pytest.mark.parametrize("path", VALID, ids=lambda p: p.stem)
@pytest.mark.usefixtures("at_repo_root")
def test_valid_golden_loads(path: Path) -> None:
    rel = path.relative_to(REPO)
    flow = load_flow(rel)
    assert flow.path == rel
    assert flow.text == path.read_text()
    assert sorted(flow.topological_order()) == sorted(flow.operators)
    assert to_mermaid(flow).startswith("flowchart LR\n")
    # parse_flow on the same text gives the same graph (replay re-reads the YAML a recording carries)
    again = parse_flow(flow.text)
    assert again.output_types() == flow.output_types()
    assert {k: op.inputs for k, op in again.operators.items()} == {k: op.inputs for k, op in flow.operators.items()}


@pytest.mark.parametrize("path", INVALID, ids=lambda p: p.stem)
@pytest.mark.usefixtures("at_repo_root")
def test_invalid_golden_reports_exactly(path: Path) -> None:
    expected = path.with_suffix(".expected").read_text().rstrip("\n")
    with pytest.raises(FlowError) as info:
        load_flow(path.relative_to(REPO))
    assert str(info.value) == expected


# ------------------------------------------------------------------------------------------------
# What a loaded flow says


def test_demo_flow_records() -> None:
    flow = golden("valid-demo.yaml")
    assert (flow.name, flow.seed, flow.namespace, flow.duration_s) == ("demo", 7, "demo", 10.0)
    assert list(flow.operators) == ["source", "filter", "sink"]
    source, filt, sink = flow.operators.values()
    assert source.line == 7 and filt.line == 13
    frame = source.inputs["frame_tick"]
    assert (frame.kind, frame.key, frame.period_ns, frame.msgtype) == ("timer", None, 33_333_333, TICK)
    assert (frame.line, frame.col) == (11, 7)
    assert source.inputs["sample_tick"].period_ns == 4_000_000
    assert source.raw_config == {"duration_s": 5}
    assert isinstance(source.config, source.cls.Config)
    assert source.config.duration_s == 5.0  # type: ignore[attr-defined]
    assert filt.restart.policy == "on-failure" and filt.restart.max_restarts == 3
    assert filt.start_timeout_s == 10.0 and source.start_timeout_s == 30.0
    assert source.restart == dataclasses.replace(filt.restart, policy="never")
    assert [filt.restart.delay_s(n) for n in (0, 1, 2)] == [filt.restart.backoff_s * 2**n for n in (0, 1, 2)]
    assert filt.restart.delay_s(19) == filt.restart.max_backoff_s == 30.0  # not 0.5 * 2**19 s (3 days)
    signal = filt.inputs["signal"]
    assert (signal.kind, signal.operator, signal.output, signal.key) == (
        "operator",
        "source",
        "signal",
        "demo/source/signal",
    )
    assert (signal.queue_size, signal.ordered) == (DEFAULT_QUEUE_SIZE, True)
    assert sink.outputs["summary"].key == "demo/sink/summary"
    assert flow.record is None


def test_flow_is_frozen() -> None:
    flow = golden("valid-minimal.yaml")
    with pytest.raises(dataclasses.FrozenInstanceError):
        flow.seed = 3  # type: ignore[misc]


def test_keys_default_to_flow_name_namespace() -> None:
    flow = golden("valid-minimal.yaml")
    assert flow.namespace == "minimal"
    assert flow.output_types() == {"minimal/source/image": IMAGE, "minimal/source/signal": SAMPLE}
    assert flow.operators["source"].inputs == {}  # unwired inputs are allowed and absent


def test_inputs_follow_declared_port_order() -> None:
    flow = parse_flow(
        """
flow: order
operators:
  - id: source
    use: operators.demo:DemoSource
  - id: sink
    use: operators.demo:SummarySink
    inputs: {signal: source/signal, image: source/image}
"""
    )
    assert list(flow.operators["sink"].inputs) == ["image", "signal"]


def test_pinned_keys_replace_default_keys_for_consumers() -> None:
    flow = golden("valid-pinned-keys.yaml")
    assert flow.output_types() == {
        "lab/rig1/source/image": IMAGE,
        "rig1/raw_signal": SAMPLE,
        "rig1/filtered_signal": SAMPLE,
        "lab/rig1/sink/summary": SUMMARY,
    }
    assert flow.operators["filter"].inputs["signal"].key == "rig1/raw_signal"
    assert flow.operators["sink"].inputs["signal"].key == "rig1/filtered_signal"
    assert flow.operators["sink"].inputs["image"].key == "lab/rig1/source/image"
    assert flow.producers()["rig1/filtered_signal"] == "filter"


def test_external_key_input_takes_the_port_type() -> None:
    flow = golden("valid-external-key.yaml")
    spec = flow.operators["filter"].inputs["signal"]
    assert (spec.kind, spec.source, spec.key, spec.operator, spec.msgtype, spec.queue_size) == (
        "key",
        "iiwa/force_signal",
        "iiwa/force_signal",
        None,
        SAMPLE,
        16,
    )
    assert "iiwa/force_signal" not in flow.output_types()  # produced outside the flow
    assert flow.record is not None
    assert flow.record.keys == ("iiwa/force_signal", "external/filter/filtered")


def test_long_form_inputs() -> None:
    flow = golden("valid-long-form-inputs.yaml")
    tick = flow.operators["source"].inputs["sample_tick"]
    assert (tick.period_ns, tick.queue_size, tick.ordered) == (500_000, 256, False)
    assert flow.operators["sink"].inputs["image"].queue_size == 2


def test_a_recorder_takes_every_key_unless_the_record_section_lists_some() -> None:
    listed = golden("valid-record.yaml")
    assert listed.records("ext/filtered") and not listed.records("recorded/filter/filtered")
    unlisted = parse_flow(demo_flow_text_without_record())
    assert unlisted.record is None
    assert all(unlisted.records(key) for key in unlisted.output_types())


def test_record_section_substitutes_and_resolves() -> None:
    flow = golden("valid-record.yaml")
    assert flow.record is not None
    assert flow.record.path == "recordings/recorded-11.mcap"
    assert flow.record.keys == ("recorded/source/signal", "ext/filtered", "recorded/source/image")
    assert flow.record.chunk_size == 1_048_576
    reseeded = golden("valid-record.yaml", seed=99)
    assert reseeded.seed == 99
    assert reseeded.record is not None and reseeded.record.path == "recordings/recorded-99.mcap"


def test_bad_seed_argument() -> None:
    assert "--seed -1: the seed must be an integer >= 0" in flow_error(
        "flow: x\noperators: [{id: a, use: 'operators.demo:DemoSource'}]\n", seed=-1
    )


# ------------------------------------------------------------------------------------------------
# --set overrides


def test_override_replaces_yaml_value_with_yaml_scalar() -> None:
    flow = golden("valid-demo.yaml", overrides=["filter.cutoff_hz=3", "filter.btype=highpass"])
    filt = flow.operators["filter"]
    assert filt.raw_config["cutoff_hz"] == 3 and type(filt.raw_config["cutoff_hz"]) is int
    assert filt.config.cutoff_hz == 3.0  # type: ignore[attr-defined]
    assert filt.config.btype == "highpass"  # type: ignore[attr-defined]
    assert filt.raw_config["order"] == 4
    source = golden("valid-demo.yaml", overrides=["source.noise_std=0.5"]).operators["source"]
    assert source.raw_config == {"duration_s": 5, "noise_std": 0.5}
    # the file's own values are untouched by an override of another load
    assert golden("valid-demo.yaml").operators["filter"].raw_config["cutoff_hz"] == 5


def test_later_override_wins() -> None:
    flow = golden("valid-demo.yaml", overrides=["filter.order=2", "filter.order=6"])
    assert flow.operators["filter"].config.order == 6  # type: ignore[attr-defined]


@pytest.mark.usefixtures("at_repo_root")
def test_override_invalid_value_names_the_set_and_the_yaml_line() -> None:
    with pytest.raises(FlowError) as info:
        load_flow("tests/flows/golden/valid-demo.yaml", overrides=["filter.cutoff_hz=fast"])
    assert str(info.value) == (
        "tests/flows/golden/valid-demo.yaml:15:25: operators[1].config.cutoff_hz: Input should be a "
        "valid number, unable to parse string as a number (from --set filter.cutoff_hz=fast)"
    )


def test_override_errors() -> None:
    text = (GOLDEN / "valid-demo.yaml").read_text()
    assert flow_error(text, overrides=["fliter.cutoff_hz=3"]) == (
        "--set fliter.cutoff_hz=3: no operator 'fliter' in flow 'demo' (did you mean 'filter'?)"
    )
    assert flow_error(text, overrides=["filter.cutoff_hz", "=3", "filter=3"]).splitlines() == [
        f"--set {s}: expected OPERATOR.KEY=VALUE (KEY may be a.b.c)" for s in ("filter.cutoff_hz", "=3", "filter=3")
    ]
    assert flow_error(text, overrides=["filter.order.x=1"]).startswith(
        "--set filter.order.x=1: config.order is not a mapping"
    )
    # nested: sink.a.b builds {"a": {"b": 1}}; SummarySink takes no config, so 'a' is refused
    assert flow_error(text, overrides=["sink.a.b=1"]) == (
        "<string>:20:5: operators[2].config.a: unknown field (no fields are accepted here) (from --set sink.a.b=1)"
    )


# ------------------------------------------------------------------------------------------------
# Graph order and diagram


def test_topological_order_puts_producers_first() -> None:
    reversed_demo = """
flow: rev
operators:
  - id: sink
    use: operators.demo:SummarySink
    inputs: {image: source/image, signal: filter/filtered}
  - id: filter
    use: operators.butterworth:ButterworthFilter
    inputs: {signal: source/signal}
  - id: source
    use: operators.demo:DemoSource
"""
    assert parse_flow(reversed_demo).topological_order() == ["source", "filter", "sink"]


def test_topological_order_with_a_cycle() -> None:
    flow = golden("valid-feedback-loop.yaml")
    # the loop {second, first} is one unit (file order inside); source and the loop are both ready,
    # the loop comes first in the file; sink needs both
    assert flow.topological_order() == ["second", "first", "source", "sink"]
    lagged = flow.operators["first"].inputs["signal"]
    assert (lagged.lag_ns, lagged.ordered, lagged.operator) == (2_500_000, True, "second")
    assert flow.operators["second"].inputs["signal"].lag_ns is None
    loop_with_self = parse_flow(
        """
flow: self
operators:
  - id: echo
    use: operators.butterworth:ButterworthFilter
    inputs: {signal: echo/filtered}
"""
    )
    assert loop_with_self.topological_order() == ["echo"]


def test_mermaid_edges() -> None:
    text = to_mermaid(golden("valid-demo.yaml"))
    lines = set(text.splitlines())
    assert text.splitlines()[0] == "flowchart LR"
    for expected in (
        '    op_source["source<br/>DemoSource"]',
        '    op_filter["filter<br/>ButterworthFilter"]',
        '    timer_hz_30(["timer/hz/30"])',
        '    timer_hz_30 -->|"frame_tick"| op_source',
        '    timer_ms_4 -->|"sample_tick"| op_source',
        '    op_source -->|"signal → signal"| op_filter',
        '    op_source -->|"image → image"| op_sink',
        '    op_filter -->|"filtered → signal"| op_sink',
    ):
        assert expected in lines


def test_mermaid_shows_pinned_and_external_keys() -> None:
    lines = to_mermaid(golden("valid-pinned-keys.yaml")).splitlines()
    raw = next(ln.split("[")[0].strip() for ln in lines if '"rig1/raw_signal"' in ln)
    filtered = next(ln.split("[")[0].strip() for ln in lines if '"rig1/filtered_signal"' in ln)
    assert f'    op_source -->|"signal"| {raw}' in lines
    assert f'    {raw} -->|"signal"| op_filter' in lines
    assert f'    op_filter -->|"filtered"| {filtered}' in lines
    assert f'    {filtered} -->|"signal"| op_sink' in lines
    assert '    op_source -->|"image → image"| op_sink' in lines
    ext = to_mermaid(golden("valid-external-key.yaml")).splitlines()
    assert '    key1[/"iiwa/force_signal"/]' in ext
    assert '    key1 -->|"signal"| op_filter' in ext


# ------------------------------------------------------------------------------------------------
# Timers and odd inputs


@pytest.mark.parametrize(
    ("spec", "period_ns"),
    [
        ("timer/hz/30", 10**9 // 30),
        ("timer/hz/1", 10**9),
        ("timer/hz/0.5", 2 * 10**9),
        ("timer/hz/1000000000", 1),
        ("timer/hz/3.0", 333_333_333),
        ("timer/ms/4", 4_000_000),
        ("timer/ms/0.5", 500_000),
        ("timer/ms/0.000001", 1),
    ],
)
def test_timer_period(spec: str, period_ns: int) -> None:
    assert parse_timer(spec) == period_ns


@pytest.mark.parametrize(
    ("spec", "why"),
    [
        ("timer/hz/0", "rate must be > 0"),
        ("timer/ms/0.0", "period must be > 0"),
        ("timer/hz/2000000000", "period of 0 ns"),
        ("timer/ms/0.0000001", "not a whole number of nanoseconds"),
        ("timer/us/5", "expected 'timer/hz/<N>'"),
        ("timer/hz/1e3", "expected 'timer/hz/<N>'"),
        ("timer/hz/-1", "expected 'timer/hz/<N>'"),
        ("timer/hz/", "expected 'timer/hz/<N>'"),
    ],
)
def test_bad_timer(spec: str, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        parse_timer(spec)


def test_missing_file_and_parse_flow_source_name(tmp_path: Path) -> None:
    with pytest.raises(FlowError, match="cannot read flow file"):
        load_flow(tmp_path / "nope.yaml")
    assert flow_error("flow: [\n", source="x.yaml").startswith("x.yaml:2:1: invalid YAML: ")
    assert flow_error("flow: x\n", source="x.yaml") == "x.yaml:1:1: operators: required field is missing"
