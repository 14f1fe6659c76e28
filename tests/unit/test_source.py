"""Sources: a device thread beside the operator, run by the harness without Zenoh."""

from __future__ import annotations

import pytest

from sonoflow.harness import run_source
from sonoflow.host import OperatorHost, SourceRunner
from sonoflow.messages import Sample, header, stamp_ns_of
from sonoflow.operator import Source
from tests.operators.faults import CountingSource, InjectedFault


def test_source_emits_in_order_with_rising_receive_stamps() -> None:
    out = run_source(CountingSource, config={"count": 15, "period_s": 0.001})
    assert [port for port, _ in out] == ["signal"] * 15
    assert [msg.value for _, msg in out] == [float(i) for i in range(15)]
    stamps = [stamp_ns_of(msg) for _, msg in out]
    assert stamps == sorted(stamps) and stamps[0] > 1_600_000_000 * 10**9  # wall clock, not sim time


def test_source_failure_is_raised_to_the_owner() -> None:
    with pytest.raises(InjectedFault, match="fails after 3 samples"):
        run_source(CountingSource, config={"count": 3, "period_s": 0, "then": "fail"})


def test_waiting_source_returns_when_stopped() -> None:
    out = run_source(CountingSource, config={"count": 2, "period_s": 0, "then": "wait"}, timeout_s=0.3)
    assert len(out) == 2


def test_source_emitting_on_an_undeclared_port_fails() -> None:
    class Wrong(Source):
        outputs = {"signal": Sample}

        def run_source(self, ctx, io):  # type: ignore[no-untyped-def]
            io.emit("signals", Sample(header=header(0, ""), value=0.0))

    with pytest.raises(Exception, match="unknown output port 'signals'"):
        run_source(Wrong)


def test_runner_refuses_a_plain_operator() -> None:
    from tests.operators.faults import FaultyPassThrough

    host = OperatorHost(FaultyPassThrough, operator_id="x")
    with pytest.raises(Exception, match="is not a Source"):
        SourceRunner(host, lambda outputs: None)
