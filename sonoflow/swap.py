"""The swap contract: does a replacement operator provide everything its consumers take?

Swapping the emulator for a scanner bridge (or the simulated robot for a ROS 2 driver) is an edit of
one operator in a flow. It is sound when, for every port any other operator consumes from the
replaced one, the replacement publishes the same key with the same message type. Outputs nobody
consumes may go; inputs the replacement no longer takes are fine.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from sonoflow.flow import Flow, OperatorSpec


@dataclass(frozen=True)
class PortCheck:
    port: str
    key: str
    msgtype: str
    consumers: tuple[str, ...]  # "operator.input" of the base flow
    provided_type: str | None  # the replacement's type on that key, None if it lacks the key

    @property
    def ok(self) -> bool:
        return not self.consumers or self.provided_type == self.msgtype


@dataclass(frozen=True)
class Swap:
    operator: str
    base_use: str
    new_use: str
    ports: tuple[PortCheck, ...]

    @property
    def ok(self) -> bool:
        return all(p.ok for p in self.ports)


@dataclass
class SwapReport:
    swaps: list[Swap] = field(default_factory=list)
    added: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)
    rewired: list[str] = field(default_factory=list)  # operators whose use is the same but wiring or config differs

    @property
    def ok(self) -> bool:
        return all(s.ok for s in self.swaps) and not self.removed


def _consumers(flow: Flow) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for op in flow.operators.values():
        for port, inp in op.inputs.items():
            if inp.key is not None:
                out.setdefault(inp.key, []).append(f"{op.id}.{port}")
    return out


def _same_wiring(a: OperatorSpec, b: OperatorSpec) -> bool:
    return (a.raw_config == b.raw_config and {p: i.source for p, i in a.inputs.items()}
            == {p: i.source for p, i in b.inputs.items()} and
            {p: o.key for p, o in a.outputs.items()} == {p: o.key for p, o in b.outputs.items()})


def swap_report(base: Flow, new: Flow) -> SwapReport:
    """Compare ``new`` with ``base``: which operators were replaced and whether each keeps the contract."""
    report = SwapReport(added=[i for i in new.operators if i not in base.operators],
                        removed=[i for i in base.operators if i not in new.operators])
    consumers = _consumers(base)
    for op_id, old in base.operators.items():
        replacement = new.operators.get(op_id)
        if replacement is None:
            continue
        if replacement.use == old.use:
            if not _same_wiring(old, replacement):
                report.rewired.append(op_id)
            continue
        provided = {out.key: out.msgtype for out in replacement.outputs.values()}
        ports = tuple(
            PortCheck(port=port, key=out.key, msgtype=out.msgtype,
                      consumers=tuple(c for c in consumers.get(out.key, []) if not c.startswith(f"{op_id}.")),
                      provided_type=provided.get(out.key))
            for port, out in old.outputs.items()
        )
        report.swaps.append(Swap(operator=op_id, base_use=old.use, new_use=replacement.use, ports=ports))
    return report


def format_report(report: SwapReport, base_name: str) -> str:
    lines = [f"against {base_name}:"]
    if not report.swaps:
        lines.append("  no operator replaced")
    for swap in report.swaps:
        lines.append(f"  {swap.operator}: {swap.base_use} -> {swap.new_use}")
        for p in swap.ports:
            if not p.consumers:
                status = "provided" if p.provided_type == p.msgtype else "not provided"
                lines.append(f"    {p.port:<14} {status}, consumed by no operator")
            elif p.ok:
                lines.append(f"    {p.port:<14} provided ({p.msgtype}), consumed by {', '.join(p.consumers)}")
            elif p.provided_type is None:
                lines.append(f"    {p.port:<14} MISSING: {', '.join(p.consumers)} consume {p.key} ({p.msgtype})")
            else:
                lines.append(f"    {p.port:<14} WRONG TYPE: {p.key} is {p.provided_type}, "
                             f"{', '.join(p.consumers)} consume {p.msgtype}")
    for op_id in report.added:
        lines.append(f"  added: {op_id}")
    for op_id in report.removed:
        lines.append(f"  REMOVED: {op_id} (a swap replaces an operator under the same id)")
    for op_id in report.rewired:
        lines.append(f"  also changed: {op_id} (same operator, other config or wiring)")
    lines.append("  contract: ok" if report.ok else "  contract: BROKEN")
    return "\n".join(lines)
