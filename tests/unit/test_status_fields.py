"""An operator's own status fields (Operator.status_fields): the robot's refusals per reason reach
the node's status block, the launcher board's line and the recording's metadata."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest

from simrig.controller import Pose, quat_to_matrix
from simrig.ops.common import pose_msg
from simrig.ops.robot_rig import RobotRig
from simrig.tissue_contact import TRANSVERSE_QUAT_XYZW
from sonoflow.harness import run_host
from sonoflow.host import OperatorHost
from sonoflow.messages import ProbeCommand, Sample, header
from sonoflow.operator import Context, Operator
from sonoflow.protocol import Status
from sonoflow.recorder import operator_fields_metadata

TICK_NS = 10_000_000


def command(stamp_ns: int, force_n: float, y_m: float = 0.0) -> Any:
    target = pose_msg(Pose(np.array([0.0, y_m, 0.0]), quat_to_matrix(TRANSVERSE_QUAT_XYZW)), stamp_ns=stamp_ns)
    return ProbeCommand(header=target.header, target=target.pose, force_n=force_n)


@pytest.mark.slow  # the robot's physics and tissue grid take ~8 s to set up
def test_the_robot_counts_its_refusals_per_reason_in_its_status_fields() -> None:
    nan = command(3 * TICK_NS, 5.0, y_m=math.nan)
    over = command(4 * TICK_NS, 35.0)
    inf = command(5 * TICK_NS, 5.0, y_m=math.inf)
    commands = [command(i * TICK_NS, 2.0) for i in range(3)] + [nan, over, inf, command(6 * TICK_NS, 2.0)]
    host = OperatorHost(RobotRig, operator_id="robot", config={"max_force_n": 20.0}, seed=3,
                        wired_inputs=["command", "tick"], timer_inputs=["tick"])
    assert host.status_fields() == {}  # nothing to report before setup
    out = run_host(host, [("command", c) for c in commands], timers={"tick": TICK_NS})
    fields = host.status_fields()
    assert fields["refused"] == {"force_over_limit": 1, "not_finite": 2}
    assert fields["last_refusal"] == "not_finite: non-finite value in command: position_patient_m[1] is inf"
    # The same refusals went out as events on the status key, one each.
    refused = [m.reason for port, m in out if port == "status" and m.event == "refused"]
    assert [r.split(":")[0] for r in refused] == ["not_finite", "force_over_limit", "not_finite"]
    assert refused[0].endswith("position_patient_m[1] is nan")  # the coordinate sent, not a blanked pose
    # Through the node's status record (JSON) to the launcher board's line and the recording.
    status = Status.decode(Status(id="robot", state="running", fields=fields).encode())
    assert status is not None and status.fields == fields
    board = status.fields_text()
    assert board[0] == "refused 3 (force_over_limit 1, not_finite 2)"
    assert board[1].startswith("last_refusal not_finite: ") and len(board[1]) <= len("last_refusal ") + 60
    meta = operator_fields_metadata({"robot": fields})
    assert json.loads(meta["robot:refused"]) == {"force_over_limit": 1, "not_finite": 2}


def test_empty_fields_show_nothing_on_the_board() -> None:
    assert Status(id="robot", state="done", fields={"refused": {}, "last_refusal": ""}).fields_text() == []


class _BrokenStatus(Operator):
    inputs = {"signal": Sample}

    def status_fields(self) -> dict[str, Any]:
        raise KeyError("counter")

    def on_input(self, port: str, msg: Any, ctx: Context) -> None:
        return None


def test_a_status_hook_that_raises_is_reported_in_the_fields_not_raised() -> None:
    host = OperatorHost(_BrokenStatus, operator_id="broken")
    run_host(host, [("signal", Sample(header=header(0, "x"), value=1.0))])
    assert host.status_fields() == {"status_fields_error": "KeyError: 'counter'"}


def test_a_status_record_with_fields_that_are_not_an_object_does_not_decode() -> None:
    assert Status.decode(json.dumps({"id": "x", "state": "running", "fields": [1, 2]}).encode()) is None
