"""The swap contract between a flow and its variant with one operator replaced."""

from __future__ import annotations

from pathlib import Path

import pytest

from sonoflow.flow import load_flow, parse_flow
from sonoflow.swap import format_report, swap_report
from tests.conftest import REPO

BASE = """
flow: base
namespace: t
operators:
  - id: source
    use: operators.demo:DemoSource
    inputs: {frame_tick: timer/hz/30, sample_tick: timer/hz/100}
  - id: sink
    use: operators.demo:SummarySink
    inputs: {image: source/image, signal: source/signal}
"""


def variant(source_block: str, sink_inputs: str = "{image: source/image}") -> str:
    return f"""
flow: variant
namespace: t
operators:
{source_block}
  - id: sink
    use: operators.demo:SummarySink
    inputs: {sink_inputs}
"""


def test_a_bridge_that_provides_the_consumed_image_keeps_the_contract() -> None:
    base = parse_flow(BASE.replace("signal: source/signal", "").replace(", }", "}"))
    new = parse_flow(variant("  - id: source\n    use: operators.bridges.openigtlink:IgtlIn"))
    report = swap_report(base, new)
    assert report.ok
    [swap] = report.swaps
    assert (swap.operator, swap.new_use) == ("source", "operators.bridges.openigtlink:IgtlIn")
    image = next(p for p in swap.ports if p.port == "image")
    assert image.consumers == ("sink.image",) and image.provided_type == "sensor_msgs/msg/Image"
    assert "image          provided (sensor_msgs/msg/Image), consumed by sink.image" in format_report(report, "b")


def test_a_replacement_missing_a_consumed_port_breaks_the_contract_and_says_which() -> None:
    base = parse_flow(BASE)
    # The variant's sink no longer reads the signal the bridge lacks, but the base's sink did.
    new = parse_flow(variant("  - id: source\n    use: operators.bridges.openigtlink:IgtlIn"))
    report = swap_report(base, new)
    assert not report.ok
    text = format_report(report, "base.yaml")
    assert "signal         MISSING: sink.signal consume t/source/signal (sonoflow_msgs/msg/Sample)" in text
    assert text.endswith("contract: BROKEN")
    assert report.rewired == ["sink"]


def test_a_removed_operator_is_not_a_swap() -> None:
    base = parse_flow(BASE)
    new = parse_flow(BASE.replace("id: source", "id: camera").replace("source/", "camera/"))
    report = swap_report(base, new)
    assert report.removed == ["source"] and report.added == ["camera"] and not report.ok


def variants() -> list[tuple[Path, Path]]:
    """(base, variant) pairs: flows/<base>_<what>.yaml is a variant of flows/<base>.yaml."""
    pairs = []
    for path in sorted((REPO / "flows").glob("*_*.yaml")):
        parts = path.stem.split("_")
        bases = [REPO / "flows" / f"{'_'.join(parts[:n])}.yaml" for n in range(len(parts) - 1, 0, -1)]
        base = next((b for b in bases if b.exists()), None)
        if base is not None:
            pairs.append((base, path))
    return pairs


def test_the_plus_flow_is_a_variant() -> None:
    assert (REPO / "flows/rig_sweep.yaml", REPO / "flows/rig_sweep_plus.yaml") in variants()


@pytest.mark.parametrize(("base_path", "variant_path"), variants(), ids=lambda p: p.name)
def test_every_variant_flow_replaces_one_operator_and_keeps_the_contract(base_path: Path, variant_path: Path) -> None:
    report = swap_report(load_flow(base_path), load_flow(variant_path))
    assert report.ok, format_report(report, base_path.name)
    assert len(report.swaps) == 1 and not report.added and not report.rewired
