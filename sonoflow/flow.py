"""Flow files: load a YAML flow, check it as a typed graph, and point every problem at its line.

A flow is checked completely before anything starts: a misspelt port found after the robot is moving
costs a run, so every problem is collected and reported at once as ``FILE:LINE:COL: PATH: what``.
The YAML is read with ruamel.yaml's round-trip loader, which keeps line and column of every key and
value; pydantic models check the structure, and their error locations are mapped back to the YAML.
"""

from __future__ import annotations

import copy
import difflib
import importlib
import pkgutil
import re
import string
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar, Union, get_args, get_origin

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    model_validator,
)
from ruamel.yaml import YAML
from ruamel.yaml.comments import CommentedMap, CommentedSeq
from ruamel.yaml.error import MarkedYAMLError, YAMLError
from ruamel.yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from sonoflow.errors import FlowError, MessageError
from sonoflow.messages import Tick, msgtype_of
from sonoflow.operator import NoConfig, Operator, Source
from sonoflow.shm import ShmSettings, default_shm_settings
from sonoflow.timers import Clock, LateTicks

__all__ = [
    "Flow",
    "InputSpec",
    "OperatorSpec",
    "OutputSpec",
    "RecordSpec",
    "RestartPolicy",
    "load_flow",
    "parse_flow",
    "parse_timer",
    "to_mermaid",
]

TICK_TYPE = msgtype_of(Tick)
DEFAULT_QUEUE_SIZE = 256
RESTART_POLICIES = ("never", "on-failure", "always")

_FLOW_NAME = re.compile(r"[a-z0-9][a-z0-9_-]*")
_OPERATOR_ID = re.compile(r"[a-z][a-z0-9_]*")
_TIMER = re.compile(r"timer/(hz|ms)/(\d+(?:\.\d+)?)")
_KEY_FORBIDDEN = set("*$?#")
_RESERVED_IDS = ("timer",)


# --------------------------------------------------------------------------------------------------
# What the rest of sonoflow gets: small frozen records.


@dataclass(frozen=True)
class RestartPolicy:
    policy: Literal["never", "on-failure", "always"]
    max_restarts: int
    backoff_s: float
    max_backoff_s: float = 30.0

    def delay_s(self, restarts: int) -> float:
        """Wait before restart number ``restarts + 1``: doubling from ``backoff_s``, capped, so a
        policy of many restarts does not end up waiting days (20 doublings of 0.5 s: 6 days)."""
        return min(self.backoff_s * 2.0 ** min(restarts, 64), self.max_backoff_s)


@dataclass(frozen=True)
class InputSpec:
    """One wired input. ``key`` is the Zenoh key subscribed (None for timers, which are local)."""

    port: str
    kind: Literal["operator", "timer", "key"]
    source: str
    key: str | None
    operator: str | None
    output: str | None
    period_ns: int | None
    msgtype: str
    queue_size: int = DEFAULT_QUEUE_SIZE
    ordered: bool = True
    lag_ns: int | None = None
    """A feedback input: its messages take their place in the stamp order this much later, so a
    loop through the robot stays in stamp order (deterministic) instead of waiting on itself."""
    line: int = 0
    col: int = 0


@dataclass(frozen=True)
class OutputSpec:
    port: str
    key: str
    msgtype: str


@dataclass(frozen=True)
class OperatorSpec:
    id: str
    use: str
    cls: type[Operator]
    config: BaseModel
    raw_config: dict[str, Any]
    inputs: dict[str, InputSpec]
    outputs: dict[str, OutputSpec]
    restart: RestartPolicy
    start_timeout_s: float
    line: int
    health_timeout_s: float | None = None
    """Kill (then restart per policy) a running instance whose status heartbeats (every 0.5 s)
    stopped for this long: a frozen process keeps its liveliness token. None: no such check."""
    late_ticks: LateTicks = "catch_up"
    """Wall time: what its timers do with ticks that came due while it could not run (frozen,
    descheduled): ``catch_up`` fires them all with their own stamps, ``skip`` only the newest
    (sonoflow.timers). No effect in sim time, where ticks are never late."""

    @property
    def reads_device(self) -> bool:
        """A ``Source``: fed from outside the flow, so replay starts downstream of it."""
        return issubclass(self.cls, Source)

    @property
    def is_origin(self) -> bool:
        """Fed by no data input (a device source or a timer-driven generator): where streams start,
        and what a stop asks first."""
        return all(i.kind == "timer" for i in self.inputs.values())


@dataclass(frozen=True)
class RecordSpec:
    path: str
    keys: tuple[str, ...] | None
    chunk_size: int | None


@dataclass(frozen=True)
class Flow:
    name: str
    seed: int
    namespace: str
    duration_s: float | None
    operators: dict[str, OperatorSpec]
    record: RecordSpec | None
    path: Path | None
    text: str
    clock: Clock = "sim"
    """``sim`` (virtual time, lossless, the default without a device source) or ``wall``."""
    overrides: tuple[str, ...] = ()
    """The ``--set`` overrides applied, as given (recorded beside the flow text)."""
    shm: ShmSettings = field(default_factory=default_shm_settings)
    """How large payloads travel between the flow's processes (``shm:`` block, sonoflow/shm.py)."""

    def records(self, key: str) -> bool:
        """Whether the flow's recorder, when it has one (a ``record`` section or ``--record``),
        writes ``key``: every key unless the section lists some."""
        return self.record is None or not self.record.keys or key in self.record.keys

    def consumers_of(self, key: str) -> dict[str, int]:
        """Operator id -> queue size of every input of the flow wired to ``key``."""
        return {op.id: i.queue_size for op in self.operators.values() for i in op.inputs.values() if i.key == key}

    def output_types(self) -> dict[str, str]:
        """Zenoh key -> message type of every output in the flow (what the recorder subscribes)."""
        return {out.key: out.msgtype for op in self.operators.values() for out in op.outputs.values()}

    def producers(self) -> dict[str, str]:
        """Zenoh key -> id of the operator that publishes it."""
        return {out.key: op.id for op in self.operators.values() for out in op.outputs.values()}

    def topological_order(self) -> list[str]:
        """Operator ids, producers before consumers, ties in file order.

        Feedback loops are legal (a planner closes the loop through the robot), so a cycle does not
        fail: each loop (strongly connected component) is placed as one unit where all of its
        outside inputs are ready, its members in file order.
        """
        ids = list(self.operators)
        position = {op_id: i for i, op_id in enumerate(ids)}
        producers = self.producers()
        preds: dict[str, set[str]] = {op_id: set() for op_id in ids}
        for op in self.operators.values():
            for spec in op.inputs.values():
                producer = producers.get(spec.key) if spec.key is not None else None
                if producer is not None and producer != op.id:
                    preds[op.id].add(producer)
        components = _strongly_connected(ids, preds)
        component_of = {m: c for c, members in enumerate(components) for m in members}
        needs = [{component_of[p] for m in members for p in preds[m]} - {c} for c, members in enumerate(components)]
        remaining = sorted(range(len(components)), key=lambda c: min(position[m] for m in components[c]))
        order: list[str] = []
        done: set[int] = set()
        while remaining:
            pick = next(c for c in remaining if needs[c] <= done)  # the condensation is acyclic
            remaining.remove(pick)
            done.add(pick)
            order.extend(sorted(components[pick], key=position.__getitem__))
        return order


def _strongly_connected(ids: Sequence[str], preds: Mapping[str, set[str]]) -> list[list[str]]:
    """Kosaraju's algorithm, iterative (a long chain of operators must not hit the recursion limit)."""
    succ: dict[str, list[str]] = {op_id: [] for op_id in ids}
    for op_id in ids:
        for p in sorted(preds[op_id]):
            succ[p].append(op_id)
    finished: list[str] = []
    seen: set[str] = set()
    for start in ids:
        if start in seen:
            continue
        seen.add(start)
        stack = [(start, iter(succ[start]))]
        while stack:
            node, children = stack[-1]
            child = next((c for c in children if c not in seen), None)
            if child is None:
                stack.pop()
                finished.append(node)
            else:
                seen.add(child)
                stack.append((child, iter(succ[child])))
    components: list[list[str]] = []
    assigned: set[str] = set()
    for root in reversed(finished):
        if root in assigned:
            continue
        members, todo = [], [root]
        assigned.add(root)
        while todo:
            node = todo.pop()
            members.append(node)
            for p in preds[node]:
                if p not in assigned:
                    assigned.add(p)
                    todo.append(p)
        components.append(members)
    return components


# --------------------------------------------------------------------------------------------------
# The structure, as pydantic models. Strict types: a YAML file says `seed: 7`, not `seed: "7"`.


def _check_flow_name(value: str) -> str:
    if not _FLOW_NAME.fullmatch(value):
        raise ValueError(f"flow name {value!r} must match [a-z0-9][a-z0-9_-]*")
    return value


def _check_operator_id(value: str) -> str:
    if not _OPERATOR_ID.fullmatch(value):
        raise ValueError(f"operator id {value!r} must match [a-z][a-z0-9_]*")
    if value in _RESERVED_IDS:
        raise ValueError(f"operator id {value!r} is reserved for timer sources")
    return value


def _check_key(value: str) -> str:
    problem = _key_problem(value)
    if problem:
        raise ValueError(problem)
    return value


def _key_problem(key: str) -> str | None:
    """Why ``key`` is not a concrete Zenoh key (a flow names exact keys, never patterns)."""
    if not key:
        return "key must not be empty"
    if key.startswith("/") or key.endswith("/") or "//" in key:
        return f"key {key!r} must not start or end with '/' or contain '//'"
    bad = sorted(_KEY_FORBIDDEN.intersection(key))
    if bad:
        return f"key {key!r} must not contain {', '.join(map(repr, bad))}: a flow names exact keys"
    if any(c.isspace() for c in key):
        return f"key {key!r} must not contain whitespace"
    return None


def _none_as_empty(value: Any) -> Any:
    """``inputs:`` with nothing after it is an empty mapping, not an error."""
    return {} if value is None else value


def _input_short_form(value: Any) -> Any:
    if isinstance(value, str):
        return {"source": value}
    if isinstance(value, dict):
        return value
    raise ValueError(
        "expected '<operator>/<output>', 'timer/hz/<N>', 'timer/ms/<N>' or a mapping with 'source' or 'key'"
    )


_MODEL = ConfigDict(extra="forbid", frozen=True)
FlowName = Annotated[StrictStr, AfterValidator(_check_flow_name)]
OperatorId = Annotated[StrictStr, AfterValidator(_check_operator_id)]
Key = Annotated[StrictStr, AfterValidator(_check_key)]


class _RestartModel(BaseModel):
    model_config = _MODEL
    policy: Literal["never", "on-failure", "always"] = "never"
    max: StrictInt = Field(3, ge=0)
    backoff_s: StrictFloat = Field(0.5, ge=0)
    max_backoff_s: StrictFloat = Field(30.0, ge=0)


class _InputModel(BaseModel):
    model_config = _MODEL
    source: StrictStr | None = None
    key: Key | None = None
    queue_size: StrictInt = Field(DEFAULT_QUEUE_SIZE, ge=1)
    ordered: StrictBool = True
    lag_ms: StrictFloat | StrictInt | None = Field(None, gt=0)

    @model_validator(mode="after")
    def _one_origin(self) -> _InputModel:
        if (self.source is None) == (self.key is None):
            raise ValueError("give exactly one of 'source' and 'key'")
        if self.lag_ms is not None and not self.ordered:
            raise ValueError("'lag_ms' keeps a feedback input in stamp order; it cannot be 'ordered: false' too")
        if self.lag_ms is not None and (self.source or "").startswith("timer/"):
            raise ValueError("a timer input cannot lag ('lag_ms' is for feedback from another operator)")
        return self

    @property
    def lag_ns(self) -> int | None:
        return None if self.lag_ms is None else round(self.lag_ms * 1e6)


class _OperatorModel(BaseModel):
    model_config = _MODEL
    id: OperatorId
    use: StrictStr
    config: Annotated[dict[str, Any], BeforeValidator(_none_as_empty)] = {}
    inputs: Annotated[
        dict[str, Annotated[_InputModel, BeforeValidator(_input_short_form)]],
        BeforeValidator(_none_as_empty),
    ] = {}
    outputs: Annotated[dict[str, Key], BeforeValidator(_none_as_empty)] = {}
    restart: _RestartModel = _RestartModel.model_validate({})
    start_timeout_s: StrictFloat = Field(30.0, gt=0)
    health_timeout_s: StrictFloat | StrictInt | None = Field(None, gt=0)
    late_ticks: Literal["catch_up", "skip"] = "catch_up"


class _RecordModel(BaseModel):
    model_config = _MODEL
    path: StrictStr
    keys: list[StrictStr] | None = None
    chunk_size: StrictInt | None = Field(None, ge=1)


class _FlowModel(BaseModel):
    model_config = _MODEL
    flow: FlowName
    seed: StrictInt = Field(0, ge=0)
    namespace: Key | None = None
    duration_s: StrictFloat | None = Field(None, gt=0)
    clock: Literal["sim", "wall"] | None = None
    operators: list[Any] = Field(min_length=1)
    record: _RecordModel | None = None
    shm: ShmSettings = default_shm_settings()


# --------------------------------------------------------------------------------------------------
# Problems, positions and suggestions.

Loc = tuple[str | int, ...]
_M = TypeVar("_M", bound=BaseModel)


def _suggest(word: str, choices: Sequence[str], *, cutoff: float = 0.6) -> str:
    match = difflib.get_close_matches(word, list(choices), n=1, cutoff=cutoff)
    return f" (did you mean {match[0]!r}?)" if match else ""


def _format_path(loc: Sequence[str | int]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part != "[key]":
            out += f".{part}" if out else str(part)
    return out


def _locate(root: Any, loc: Sequence[str | int], *, at_key: bool = False) -> tuple[int, int]:
    """1-based line and column of the deepest node of ``loc`` that exists in the YAML tree.

    Pointing at the value is the default; ``at_key`` points at the last key instead (for unknown
    fields and ports, where the key itself is what is wrong).
    """
    line, col = 0, 0
    if isinstance(root, CommentedMap | CommentedSeq):
        line, col = root.lc.line, root.lc.col
    node = root
    for index, part in enumerate(loc):
        last = index == len(loc) - 1
        if isinstance(node, CommentedMap) and not isinstance(part, int) and part in node:
            owner = _key_owner(node, part)
            if owner is None:
                break
            value = owner[part]
            use_key = (last and at_key) or value is None  # an empty value has no position of its own
            line, col = owner.lc.key(part) if use_key else owner.lc.value(part)
            node = value
        elif isinstance(node, CommentedSeq) and isinstance(part, int) and 0 <= part < len(node):
            line, col = node.lc.item(part)
            node = node[part]
        else:
            break
    return line + 1, col + 1


def _key_owner(node: CommentedMap, key: Any) -> CommentedMap | None:
    """The mapping that spells ``key`` in the file: ``node`` itself or one merged in with ``<<``."""
    if key in node.lc.data:
        return node
    for merged in getattr(node, "merge", ()):
        if isinstance(merged, CommentedMap) and key in merged:
            return _key_owner(merged, key)
    return None


def _unwrap(tp: Any) -> Any:
    while True:
        origin = get_origin(tp)
        if origin is Annotated:
            tp = get_args(tp)[0]
        elif origin is Union or origin is types.UnionType:
            args = [a for a in get_args(tp) if a is not type(None)]
            models = [a for a in args if isinstance(a, type) and issubclass(a, BaseModel)]
            tp = models[0] if models else args[0]
        else:
            return tp


def _fields_at(model: type[BaseModel], loc: Sequence[str | int]) -> list[str] | None:
    """Field names of the (nested) model at ``loc`` (None if unknown), for 'did you mean'."""
    tp: Any = model
    for part in loc:
        tp = _unwrap(tp)
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            field = tp.model_fields.get(part) if isinstance(part, str) else None
            if field is None:
                return None
            tp = field.annotation
        elif get_origin(tp) in (list, tuple, Sequence) and get_args(tp):
            tp = get_args(tp)[0]
        elif get_origin(tp) in (dict, Mapping) and len(get_args(tp)) == 2:
            tp = get_args(tp)[1]
        else:
            return None
    tp = _unwrap(tp)
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return [f.alias or name for name, f in tp.model_fields.items()]
    return None


class _Problems:
    """Collects every problem, then raises one FlowError listing them in file order."""

    def __init__(self, source: str, root: Any = None) -> None:
        self.source = source
        self.root = root
        self._items: list[tuple[int, int, int, str]] = []

    def __bool__(self) -> bool:
        return bool(self._items)

    def add(self, line: int, col: int, path: str, message: str) -> None:
        where = f"{self.source}:{line}:{col}"
        text = f"{where}: {path}: {message}" if path else f"{where}: {message}"
        self._items.append((line, col, len(self._items), text))

    def add_unplaced(self, message: str) -> None:
        """A problem outside the file (a bad ``--set``): listed first, without a position."""
        self._items.append((0, 0, len(self._items), message))

    def at(
        self,
        loc: Loc,
        message: str,
        *,
        at_key: bool = False,
        point: Loc | None = None,
    ) -> None:
        """Record a problem at ``loc`` (``point`` locates it more precisely when it differs)."""
        line, col = _locate(self.root, loc if point is None else point, at_key=at_key)
        self.add(line, col, _format_path(loc), message)

    def validation(
        self,
        exc: ValidationError,
        model: type[BaseModel],
        prefix: Loc = (),
        note: Any = None,
    ) -> None:
        """Map pydantic's errors to YAML positions. ``note(loc)`` may add a suffix (the --set)."""
        for err in exc.errors(include_url=False):
            loc: Loc = tuple(p for p in err["loc"] if p != "[key]")
            kind = err["type"]
            msg = err["msg"]
            at_key = False
            if kind == "extra_forbidden" and loc and isinstance(loc[-1], str):
                fields = _fields_at(model, loc[:-1])
                msg = "unknown field"
                if fields is not None:
                    msg += _suggest(loc[-1], fields) or _expected_fields(fields)
                at_key = True
            elif kind == "missing":
                msg = "required field is missing"
            elif kind in ("model_type", "dict_type"):
                msg = f"expected a mapping, got {_yaml_type(err.get('input'))}"
            elif kind == "list_type":
                msg = f"expected a list, got {_yaml_type(err.get('input'))}"
            elif kind.endswith("_type") and "input" in err:
                msg += f", got {_yaml_type(err['input'])}"
            elif kind == "value_error":
                msg = msg.removeprefix("Value error, ")
            if note is not None:
                msg += note(loc)
            self.at(prefix + loc, msg, at_key=at_key)

    def raise_if_any(self) -> None:
        if self._items:
            raise FlowError("\n".join(text for *_, text in sorted(self._items)))


def _validate(
    model_cls: type[_M],
    raw: Any,
    problems: _Problems | None,
    prefix: Loc,
    *,
    dict_fields: tuple[str, ...] = (),
) -> _M | None:
    """Validate ``raw``; on errors report them and return a model of what was valid, if any.

    The partial model (bad fields dropped, bad entries of ``dict_fields`` dropped) lets the graph
    check go on and find the remaining problems in one pass; it is never part of a built Flow,
    because a reported problem always fails the load.
    """
    try:
        return model_cls.model_validate(raw)
    except ValidationError as exc:
        if problems is not None:
            problems.validation(exc, model_cls, prefix)
        if not isinstance(raw, dict):
            return None
        pruned = {k: dict(v) if k in dict_fields and isinstance(v, dict) else v for k, v in raw.items()}
        for err in exc.errors(include_url=False):
            loc = err["loc"]
            if not loc:
                return None
            head = loc[0]
            entries = pruned.get(head)
            if head in dict_fields and len(loc) >= 2 and isinstance(entries, dict):
                entries.pop(loc[1], None)
            else:
                pruned.pop(head, None)
    try:
        return model_cls.model_validate(pruned)
    except ValidationError:
        return None


def _expected_fields(fields: Sequence[str]) -> str:
    if not fields:
        return " (no fields are accepted here)"
    if len(fields) > 10:
        return ""
    return f" (expected one of: {', '.join(fields)})"


def _yaml_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return type(value).__name__


def _plain(value: Any) -> Any:
    """ruamel's round-trip containers and scalar subclasses as plain Python values."""
    if isinstance(value, dict):
        return {_plain(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if isinstance(value, bool):
        return bool(value)
    if type(value).__name__ == "ScalarBoolean":
        return bool(value)
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value)
    if isinstance(value, str):
        return str(value)
    return value


# --------------------------------------------------------------------------------------------------
# YAML reading: parser errors and duplicate keys, each with its position.


def _read_yaml(text: str, problems: _Problems) -> Any:
    yaml = YAML(typ="rt")
    try:
        node = yaml.compose(text)
    except MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line, col = (mark.line + 1, mark.column + 1) if mark is not None else (1, 1)
        problem = exc.problem or exc.context or "cannot parse"
        if exc.context and exc.problem and problem.startswith("but "):
            problem = f"{exc.context}, {problem}"
        elif exc.context and exc.problem and exc.context_mark is not None:
            problem += f" ({exc.context} at line {exc.context_mark.line + 1})"
        problems.add(line, col, "", f"invalid YAML: {problem}")
        return None
    except YAMLError as exc:
        problems.add(1, 1, "", f"invalid YAML: {exc}")
        return None
    if node is not None:
        _find_duplicate_keys(node, (), problems)
    if problems:
        return None
    return YAML(typ="rt").load(text)


def _find_duplicate_keys(node: Node, loc: Loc, problems: _Problems) -> None:
    """Report every repeated key (ruamel stops at the first; a user wants them all)."""
    if isinstance(node, MappingNode):
        seen: dict[str, int] = {}
        for key_node, value_node in node.value:
            key = key_node.value if isinstance(key_node, ScalarNode) else None
            if key is not None and key_node.tag != "tag:yaml.org,2002:merge":
                mark = key_node.start_mark
                if key in seen:
                    problems.add(
                        mark.line + 1,
                        mark.column + 1,
                        _format_path((*loc, key)),
                        f"duplicate key {key!r} (first at line {seen[key]})",
                    )
                else:
                    seen[key] = mark.line + 1
            _find_duplicate_keys(value_node, (*loc, key if key is not None else "?"), problems)
    elif isinstance(node, SequenceNode):
        for index, item in enumerate(node.value):
            _find_duplicate_keys(item, (*loc, index), problems)


# --------------------------------------------------------------------------------------------------
# Pieces of the graph check.


def parse_timer(spec: str) -> int:
    """Period in ns of ``timer/hz/<N>`` (10**9 // N) or ``timer/ms/<N>`` (N * 10**6).

    N may be a decimal (``timer/hz/0.5``); the period must come out as a positive integer number of
    nanoseconds, computed exactly (no float rounding), so two hosts agree on every tick stamp.
    Raises ValueError saying what is wrong.
    """
    match = _TIMER.fullmatch(spec)
    if not match:
        raise ValueError(f"bad timer {spec!r}: expected 'timer/hz/<N>' or 'timer/ms/<N>' with N a positive number")
    unit, number = match.groups()
    value = Fraction(number)
    if value <= 0:
        raise ValueError(f"bad timer {spec!r}: {'rate' if unit == 'hz' else 'period'} must be > 0")
    if unit == "hz":
        period_ns = 10**9 // value
        if period_ns <= 0:
            raise ValueError(f"bad timer {spec!r}: a rate above 1 GHz gives a period of 0 ns")
        return int(period_ns)
    period = value * 10**6
    if period.denominator != 1:
        raise ValueError(f"bad timer {spec!r}: period is not a whole number of nanoseconds")
    return int(period)


def _load_class(target: str) -> tuple[type[Operator] | None, str]:
    """The Operator class named by ``target``, or None and a message saying which part failed."""
    module_name, sep, attr = target.partition(":")
    names_ok = all(p.isidentifier() for p in module_name.split(".")) and attr.isidentifier()
    if not sep or not names_ok:
        return None, f"operator target {target!r} must look like 'package.module:ClassName'"
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = exc.name or module_name
        hint = ""
        if missing == module_name and "." in module_name:
            parent_name, _, leaf = module_name.rpartition(".")
            try:
                parent = importlib.import_module(parent_name)
                siblings = [m.name for m in pkgutil.iter_modules(getattr(parent, "__path__", []))]
                match = difflib.get_close_matches(leaf, siblings, n=1, cutoff=0.6)
                hint = f" (did you mean '{parent_name}.{match[0]}'?)" if match else ""
            except Exception:  # a hint is best effort; the missing module is the error
                hint = ""
        return None, f"cannot import module {module_name!r}: no module named {missing!r}{hint}"
    except Exception as exc:  # the module itself failed: report it, do not crash
        return None, f"cannot import module {module_name!r}: {type(exc).__name__}: {exc}"
    cls = getattr(module, attr, None)
    if cls is None:
        operators = [
            name
            for name, value in vars(module).items()
            if isinstance(value, type) and issubclass(value, Operator) and value is not Operator
        ]
        return None, f"module {module_name!r} has no class {attr!r}" + _suggest(attr, operators)
    if not (isinstance(cls, type) and issubclass(cls, Operator)):
        what = f"a {type(cls).__name__}" if not isinstance(cls, type) else "a class"
        return None, f"{target!r} is {what} but not a sonoflow Operator subclass"
    return cls, ""


def _port_types(cls: type[Operator], ports: Mapping[str, type]) -> tuple[dict[str, str], str]:
    out: dict[str, str] = {}
    for port, msg_cls in ports.items():
        try:
            out[port] = msgtype_of(msg_cls)
        except MessageError:
            return {}, f"{cls.__name__} declares port {port!r} with {msg_cls!r}, not a message type"
    return out, ""


@dataclass(frozen=True)
class _Override:
    text: str
    operator: str
    path: tuple[str, ...]
    value: Any


def _parse_overrides(overrides: Sequence[str], problems: _Problems) -> list[_Override]:
    parsed: list[_Override] = []
    scalar = YAML(typ="safe", pure=True)
    for text in overrides:
        target, sep, raw = text.partition("=")
        parts = tuple(target.strip().split("."))
        if not sep or len(parts) < 2 or not all(parts):
            problems.add_unplaced(f"--set {text}: expected OPERATOR.KEY=VALUE (KEY may be a.b.c)")
            continue
        try:
            value = scalar.load(raw)
        except YAMLError as exc:
            problems.add_unplaced(f"--set {text}: value is not valid YAML: {exc}")
            continue
        parsed.append(_Override(text, parts[0], parts[1:], value))
    return parsed


def _apply_override(config: dict[str, Any], override: _Override) -> str:
    node = config
    for depth, part in enumerate(override.path[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            where = ".".join(override.path[: depth + 1])
            return f"--set {override.text}: config.{where} is not a mapping"
        node = child
    node[override.path[-1]] = override.value
    return ""


# --------------------------------------------------------------------------------------------------
# The loader.


def load_flow(
    path: str | Path,
    *,
    seed: int | None = None,
    overrides: Sequence[str] = (),
    clock: Clock | None = None,
    only: str | None = None,
) -> Flow:
    """Read and check a flow file; messages name ``path`` as given (relative stays relative).

    ``clock`` overrides the flow's ``clock:`` (which defaults to ``wall`` when an operator reads a
    device, else ``sim``). ``only`` (with ``clock``) imports and checks that one operator alone: a
    node's view, so a process loads its own operator's dependencies and no one else's. The others
    keep their wiring (keys, queue sizes, restart policy) but not their classes, configs or outputs."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise FlowError(f"{path}: cannot read flow file: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise FlowError(f"{path}: flow file is not UTF-8: {exc}") from exc
    return _build(text, source=str(path), path=path, seed=seed, overrides=overrides, clock=clock,
                  only=only if clock is not None else None)


def parse_flow(
    text: str,
    *,
    source: str = "<string>",
    seed: int | None = None,
    overrides: Sequence[str] = (),
    clock: Clock | None = None,
) -> Flow:
    """Check a flow given as text (tests, recordings that carry their flow)."""
    return _build(text, source=source, path=None, seed=seed, overrides=overrides, clock=clock)


@dataclass
class _Draft:
    """What the steps of ``_build`` learn about a flow, one rule each, reporting into ``problems``."""

    problems: _Problems
    root: Any = None
    data: dict[str, Any] = field(default_factory=dict)
    top: _FlowModel | None = None
    record_model: _RecordModel | None = None
    models: dict[int, _OperatorModel] = field(default_factory=dict)
    known_ids: list[str] = field(default_factory=list)
    name: str = "flow"
    namespace: str = "flow"
    seed: int = 0
    by_op: dict[str, list[_Override]] = field(default_factory=dict)
    unloaded: dict[str, _OperatorModel] = field(default_factory=dict)
    classes: dict[str, type[Operator]] = field(default_factory=dict)
    in_types: dict[str, dict[str, str]] = field(default_factory=dict)
    out_types: dict[str, dict[str, str]] = field(default_factory=dict)
    configs: dict[str, tuple[BaseModel, dict[str, Any]]] = field(default_factory=dict)
    output_keys: dict[str, dict[str, str]] = field(default_factory=dict)
    key_owner: dict[str, tuple[str, str]] = field(default_factory=dict)
    input_specs: dict[str, dict[str, InputSpec]] = field(default_factory=dict)
    external_keys: list[str] = field(default_factory=list)


def _build(
    text: str,
    *,
    source: str,
    path: Path | None,
    seed: int | None,
    overrides: Sequence[str],
    clock: Clock | None = None,
    only: str | None = None,
) -> Flow:
    """Check a flow rule by rule; every problem found is raised at once, located."""
    d = _Draft(_Problems(source))
    _read_document(d, text)
    _check_top(d, seed)
    _check_operators(d)
    _check_overrides(d, overrides)
    _import_operators(d, only)
    _assign_output_keys(d)
    _wire_inputs(d)
    record = _resolve_record(d.record_model, name=d.name, seed=d.seed, output_keys=d.output_keys,
                             external_keys=d.external_keys, problems=d.problems, lenient=only is not None)
    d.problems.raise_if_any()
    return _assemble(d, record, path=path, text=text, clock=clock, overrides=overrides)


def _read_document(d: _Draft, text: str) -> None:
    """YAML with positions; it must be a mapping."""
    d.root = _read_yaml(text, d.problems)
    d.problems.raise_if_any()
    d.problems.root = d.root
    if not isinstance(d.root, CommentedMap):
        what = "an empty file" if d.root is None else _yaml_type(_plain(d.root))
        d.problems.add(1, 1, "", f"a flow must be a mapping with 'flow' and 'operators', got {what}")
        d.problems.raise_if_any()
    d.data = _plain(d.root)


def _check_top(d: _Draft, seed: int | None) -> None:
    """The top-level fields, the seed, name and namespace."""
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        d.problems.add_unplaced(f"--seed {seed!r}: the seed must be an integer >= 0")
    d.top = _validate(_FlowModel, d.data, d.problems, (), dict_fields=("record",))
    d.record_model = d.top.record if d.top else None
    if d.top is None and isinstance(d.data.get("record"), dict):
        d.record_model = _validate(_RecordModel, d.data["record"], None, ())
    d.name = d.top.flow if d.top else str(d.data.get("flow", "flow"))
    d.namespace = (d.top.namespace or d.top.flow) if d.top else d.name
    d.seed = seed if seed is not None else (d.top.seed if d.top else 0)


def _check_operators(d: _Draft) -> None:
    """Each operator entry on its own, so a broken one does not hide the others' problems."""
    raw_ops = d.data.get("operators")
    first_index: dict[str, int] = {}
    for index, raw in enumerate(raw_ops if isinstance(raw_ops, list) else []):
        op_id = raw.get("id") if isinstance(raw, dict) else None
        if isinstance(op_id, str) and op_id in first_index:
            first_line = _locate(d.root, ("operators", first_index[op_id], "id"))[0]
            d.problems.at(("operators", index, "id"), f"duplicate operator id {op_id!r} (first at line {first_line})")
            continue
        if isinstance(op_id, str):
            first_index[op_id] = index
            d.known_ids.append(op_id)
        model = _validate(
            _OperatorModel, raw, d.problems, ("operators", index), dict_fields=("inputs", "outputs", "restart")
        )
        if model is not None:
            if model.late_ticks != "catch_up" and not any(
                    (i.source or "").startswith("timer/") for i in model.inputs.values()):
                d.problems.at(("operators", index, "late_ticks"),
                              f"late_ticks {model.late_ticks!r} applies to timer inputs; {model.id} has none")
            d.models[index] = model


def _check_overrides(d: _Draft, overrides: Sequence[str]) -> None:
    """``--set OP.KEY=VALUE``: parsed, and grouped by an operator that exists."""
    for override in _parse_overrides(overrides, d.problems):
        if override.operator not in d.known_ids:
            d.problems.add_unplaced(
                f"--set {override.text}: no operator {override.operator!r} in flow {d.name!r}"
                + _suggest(override.operator, d.known_ids)
            )
        d.by_op.setdefault(override.operator, []).append(override)


def _import_operators(d: _Draft, only: str | None) -> None:
    """Each operator's class, port types and config (overrides applied); with ``only``, that one."""
    for index, model in d.models.items():
        op_loc: Loc = ("operators", index)
        if only is not None and model.id != only:
            d.unloaded[model.id] = model
            continue
        cls, why = _load_class(model.use)
        if cls is None:
            d.problems.at((*op_loc, "use"), why)
            continue
        ins, why_in = _port_types(cls, cls.inputs)
        outs, why_out = _port_types(cls, cls.outputs)
        if why_in or why_out:
            d.problems.at((*op_loc, "use"), why_in or why_out)
            continue
        d.classes[model.id], d.in_types[model.id], d.out_types[model.id] = cls, ins, outs
        raw_config = copy.deepcopy(model.config)
        op_overrides = d.by_op.get(model.id, [])
        for override in op_overrides:
            why = _apply_override(raw_config, override)
            if why:
                d.problems.add_unplaced(why)

        def note(loc: Loc, _ovs: list[_Override] = op_overrides) -> str:
            hits = [o.text for o in _ovs if o.path[: len(loc)] == loc[: len(o.path)]]  # same field, or nested
            return f" (from --set {hits[-1]})" if hits else ""

        try:
            d.configs[model.id] = (cls.Config.model_validate(raw_config), raw_config)
        except ValidationError as exc:
            d.problems.validation(exc, cls.Config, (*op_loc, "config"), note)


def _assign_output_keys(d: _Draft) -> None:
    """Every output a key: pinned in ``outputs:`` or ``<namespace>/<operator>/<port>``, each key once."""
    for index, model in d.models.items():
        if model.id not in d.classes:
            continue
        outs = d.out_types[model.id]
        for port in model.outputs:
            if port not in outs:
                d.problems.at(
                    ("operators", index, "outputs", port),
                    f"no output port {port!r} on {d.classes[model.id].__name__}"
                    + (_suggest(port, list(outs)) or _listing("outputs", outs)),
                    at_key=True,
                )
        keys: dict[str, str] = {}
        for port in outs:
            key = model.outputs.get(port) or f"{d.namespace}/{model.id}/{port}"
            if key in d.key_owner:
                other = "/".join(d.key_owner[key])
                loc: Loc = ("operators", index, "outputs", port)
                if port not in model.outputs:
                    loc = ("operators", index, "id")
                d.problems.at(loc, f"key {key!r} of {model.id}/{port} is already published by {other}")
                continue
            d.key_owner[key] = (model.id, port)
            keys[port] = key
        d.output_keys[model.id] = keys


def _wire_inputs(d: _Draft) -> None:
    """Every wired port resolves to a timer, an output of the flow or an external key, of its type."""
    produced_types = {key: d.out_types[op][port] for key, (op, port) in d.key_owner.items() if op in d.out_types}
    unloaded = {op: (m.outputs, d.namespace) for op, m in d.unloaded.items()}
    for index, model in d.models.items():
        if model.id not in d.classes:
            continue
        cls = d.classes[model.id]
        ins = d.in_types[model.id]
        specs: dict[str, InputSpec] = {}
        for port, wiring in model.inputs.items():
            loc = ("operators", index, "inputs", port)
            long_form = isinstance(d.data["operators"][index]["inputs"][port], dict)
            where: Loc = (*loc, "key" if wiring.key is not None else "source") if long_form else loc
            line, col = _locate(d.root, loc, at_key=True)
            if port not in ins:
                d.problems.at(
                    loc,
                    f"no input port {port!r} on {cls.__name__}"
                    + (_suggest(port, list(ins)) or _listing("inputs", ins)),
                    at_key=True,
                )
                continue
            spec = _resolve_input(
                port=port,
                wiring=wiring,
                expected=ins[port],
                consumer=cls.__name__,
                classes=d.classes,
                output_keys=d.output_keys,
                out_types=d.out_types,
                produced_types=produced_types,
                known_ids=d.known_ids,
                line=line,
                col=col,
                report=lambda msg, _loc=loc, _where=where: d.problems.at(_loc, msg, point=_where),
                unloaded=unloaded,
            )
            if spec is not None:
                specs[port] = spec
                if spec.kind == "key" and spec.key is not None:
                    d.external_keys.append(spec.key)
        d.input_specs[model.id] = {p: specs[p] for p in ins if p in specs}
    for op_id, model in d.unloaded.items():
        d.input_specs[op_id] = {port: _wiring_only(port, wiring, d.namespace, d.output_keys, d.unloaded)
                                for port, wiring in model.inputs.items()}


def _assemble(d: _Draft, record: RecordSpec | None, *, path: Path | None, text: str, clock: Clock | None,
              overrides: Sequence[str]) -> Flow:
    """The checked flow as frozen records."""
    assert d.top is not None  # no problems means the top level validated
    operators: dict[str, OperatorSpec] = {}
    for index, model in d.models.items():
        line = _locate(d.root, ("operators", index))[0]
        if model.id in d.unloaded:
            operators[model.id] = _unloaded_spec(model, d.input_specs[model.id], line=line)
            continue
        config, raw_config = d.configs[model.id]
        outs = d.out_types[model.id]
        operators[model.id] = OperatorSpec(
            id=model.id,
            use=model.use,
            cls=d.classes[model.id],
            config=config,
            raw_config=raw_config,
            inputs=d.input_specs[model.id],
            outputs={p: OutputSpec(p, d.output_keys[model.id][p], outs[p]) for p in outs},
            restart=RestartPolicy(policy=model.restart.policy, max_restarts=model.restart.max,
                                  backoff_s=float(model.restart.backoff_s),
                                  max_backoff_s=float(model.restart.max_backoff_s)),
            start_timeout_s=float(model.start_timeout_s),
            line=line,
            health_timeout_s=None if model.health_timeout_s is None else float(model.health_timeout_s),
            late_ticks=model.late_ticks,
        )
    device = any(spec.reads_device for spec in operators.values())
    clock = clock or d.top.clock or ("wall" if device else "sim")
    return Flow(
        name=d.top.flow,
        seed=d.seed,
        namespace=d.namespace,
        duration_s=None if d.top.duration_s is None else float(d.top.duration_s),
        operators=operators,
        record=record,
        path=path,
        text=text,
        clock=clock,
        overrides=tuple(overrides),
        shm=d.top.shm.for_clock(clock),
    )


def _listing(what: str, ports: Mapping[str, str]) -> str:
    return f" (its {what}: {', '.join(ports)})" if ports else f" (it has no {what})"


def _resolve_input(
    *,
    port: str,
    wiring: _InputModel,
    expected: str,
    consumer: str,
    classes: Mapping[str, type[Operator]],
    output_keys: Mapping[str, Mapping[str, str]],
    out_types: Mapping[str, Mapping[str, str]],
    produced_types: Mapping[str, str],
    known_ids: Sequence[str],
    line: int,
    col: int,
    report: Any,
    unloaded: Mapping[str, tuple[Mapping[str, str], str]] | None = None,
) -> InputSpec | None:
    """One input's spec, or None after reporting why it cannot be wired. ``unloaded`` names the
    producers whose classes were not imported (pinned outputs, namespace): trusted as wired."""

    def spec(
        kind: Literal["operator", "timer", "key"],
        source: str,
        *,
        key: str | None = None,
        operator: str | None = None,
        output: str | None = None,
        period_ns: int | None = None,
    ) -> InputSpec:
        return InputSpec(
            port=port,
            kind=kind,
            source=source,
            key=key,
            operator=operator,
            output=output,
            period_ns=period_ns,
            msgtype=expected,
            queue_size=wiring.queue_size,
            ordered=wiring.ordered,
            lag_ns=wiring.lag_ns,
            line=line,
            col=col,
        )

    feeds = f"input {port!r} of {consumer} expects {expected}"
    if wiring.key is not None:
        key = wiring.key
        have = produced_types.get(key)
        if have is not None and have != expected:
            report(f"key {key!r} carries {have} but {feeds}")
            return None
        return spec("key", key, key=key)
    source = wiring.source or ""
    if source.startswith("timer/"):
        try:
            period_ns = parse_timer(source)
        except ValueError as exc:
            report(str(exc))
            return None
        if expected != TICK_TYPE:
            report(f"timer {source!r} produces {TICK_TYPE} but {feeds}")
            return None
        return spec("timer", source, period_ns=period_ns)
    op_id, sep, output = source.partition("/")
    if not sep or not op_id or not output:
        report(
            f"source {source!r} must be '<operator>/<output>', 'timer/hz/<N>' or 'timer/ms/<N>'"
            " (use {key: ...} for a key published outside the flow)"
        )
        return None
    if op_id not in known_ids:
        report(f"no operator {op_id!r} for source {source!r}" + _suggest(op_id, known_ids))
        return None
    if unloaded and op_id in unloaded:
        pinned, namespace = unloaded[op_id]
        key = pinned.get(output) or f"{namespace}/{op_id}/{output}"
        return spec("operator", source, key=key, operator=op_id, output=output)
    if op_id not in classes or op_id not in output_keys:
        return None  # that operator is already reported broken; do not pile on
    outs = out_types[op_id]
    if output not in outs:
        hint = _suggest(output, list(outs)).replace("mean '", f"mean '{op_id}/")
        report(f"no output {source!r}" + (hint or _listing("outputs", outs)))
        return None
    if output not in output_keys[op_id]:
        return None  # its key collided; reported there
    have = outs[output]
    if have != expected:
        report(f"{source!r} is {have} but {feeds}")
        return None
    return spec("operator", source, key=output_keys[op_id][output], operator=op_id, output=output)


def _wiring_only(
    port: str,
    wiring: _InputModel,
    namespace: str,
    output_keys: Mapping[str, Mapping[str, str]],
    unloaded: Mapping[str, _OperatorModel],
) -> InputSpec:
    """An input of an operator whose class was not imported: its key and queue, no type."""
    source = wiring.source or ""
    kind: Literal["operator", "timer", "key"] = "key" if wiring.key is not None else (
        "timer" if source.startswith("timer/") else "operator")
    op_id, _, output = source.partition("/")
    key: str | None = wiring.key
    if kind == "operator":
        pinned = unloaded[op_id].outputs if op_id in unloaded else {}
        key = output_keys.get(op_id, {}).get(output) or pinned.get(output) or f"{namespace}/{op_id}/{output}"
    return InputSpec(port=port, kind=kind, source=source or (wiring.key or ""), key=key,
                     operator=op_id if kind == "operator" else None, output=output if kind == "operator" else None,
                     period_ns=parse_timer(source) if kind == "timer" else None, msgtype="",
                     queue_size=wiring.queue_size, ordered=wiring.ordered, lag_ns=wiring.lag_ns)


def _unloaded_spec(model: _OperatorModel, inputs: dict[str, InputSpec], *, line: int) -> OperatorSpec:
    return OperatorSpec(
        id=model.id, use=model.use, cls=Operator, config=NoConfig(), raw_config=dict(model.config),
        inputs=inputs, outputs={},
        restart=RestartPolicy(policy=model.restart.policy, max_restarts=model.restart.max,
                              backoff_s=float(model.restart.backoff_s),
                              max_backoff_s=float(model.restart.max_backoff_s)),
        start_timeout_s=float(model.start_timeout_s), line=line,
        health_timeout_s=None if model.health_timeout_s is None else float(model.health_timeout_s),
        late_ticks=model.late_ticks,
    )


def _resolve_record(
    model: _RecordModel | None,
    *,
    name: str,
    seed: int,
    output_keys: Mapping[str, Mapping[str, str]],
    external_keys: Sequence[str],
    problems: _Problems,
    lenient: bool = False,
) -> RecordSpec | None:
    """``lenient``: skip keys that cannot be resolved (a node's view, which knows only its own outputs)."""
    if model is None:
        return None
    path = model.path
    try:
        fields = {f for _, f, _, _ in string.Formatter().parse(model.path) if f is not None}
        unknown = sorted(fields - {"flow", "seed"})
        if unknown:
            problems.at(
                ("record", "path"),
                f"unknown placeholder {{{unknown[0]}}} (only {{flow}} and {{seed}} are substituted)",
            )
        else:
            path = model.path.format(flow=name, seed=seed)
    except ValueError as exc:
        problems.at(("record", "path"), f"bad path template: {exc}")
    keys: tuple[str, ...] | None = None
    if model.keys is not None:
        all_keys = [k for outs in output_keys.values() for k in outs.values()]
        all_keys += [k for k in external_keys if k not in all_keys]
        refs = {f"{op}/{port}": key for op, outs in output_keys.items() for port, key in outs.items()}
        resolved: list[str] = []
        for index, item in enumerate(model.keys):
            key = item if item in all_keys else refs.get(item)
            if key is None and lenient:
                continue
            if key is None:
                problems.at(
                    ("record", "keys", index),
                    f"{item!r} is neither a key of this flow nor an <operator>/<output>"
                    + _suggest(item, [*all_keys, *refs], cutoff=0.8),
                )
            elif key not in resolved:
                resolved.append(key)
        keys = tuple(resolved)
    return RecordSpec(path=path, keys=keys, chunk_size=model.chunk_size)


# --------------------------------------------------------------------------------------------------
# Diagram.


def to_mermaid(flow: Flow) -> str:
    """A ``flowchart LR`` of the flow: operators, timers, pinned and external keys, labelled edges.

    Edges between operators read ``output → input``; a key pinned outside the namespace, or one
    published outside the flow, is drawn as its own node so the name outsiders use is visible.
    """
    lines = ["flowchart LR"]
    edges: list[str] = []
    key_nodes: dict[str, str] = {}
    timer_nodes: dict[str, str] = {}

    def key_node(key: str) -> str:
        if key not in key_nodes:
            key_nodes[key] = f"key{len(key_nodes) + 1}"
            lines.append(f'    {key_nodes[key]}[/"{_mermaid_text(key)}"/]')
        return key_nodes[key]

    for op in flow.operators.values():
        lines.append(f'    op_{op.id}["{op.id}<br/>{_mermaid_text(op.cls.__name__)}"]')
    default_prefix = f"{flow.namespace}/"
    pinned = {
        out.key
        for op in flow.operators.values()
        for out in op.outputs.values()
        if out.key != f"{default_prefix}{op.id}/{out.port}"
    }
    for op in flow.operators.values():
        for out in op.outputs.values():
            if out.key in pinned:
                edges.append(f'    op_{op.id} -->|"{out.port}"| {key_node(out.key)}')
    for op in flow.operators.values():
        for spec in op.inputs.values():
            if spec.kind == "timer":
                node = timer_nodes.get(spec.source)
                if node is None:
                    node = "timer_" + re.sub(r"[^a-z0-9]", "_", spec.source.removeprefix("timer/"))
                    timer_nodes[spec.source] = node
                    lines.append(f'    {node}(["{spec.source}"])')
                edges.append(f'    {node} -->|"{spec.port}"| op_{op.id}')
            elif spec.kind == "operator" and spec.key not in pinned:
                edges.append(f'    op_{spec.operator} -->|"{spec.output} → {spec.port}"| op_{op.id}')
            elif spec.key is not None:
                edges.append(f'    {key_node(spec.key)} -->|"{spec.port}"| op_{op.id}')
    return "\n".join(lines + edges) + "\n"


def _mermaid_text(text: str) -> str:
    return text.replace('"', "#quot;")
