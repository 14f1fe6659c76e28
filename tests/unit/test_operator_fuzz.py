"""Bad input, by property: every operator a flow can name, on messages of its declared input types
whose fields are arbitrary (NaN, inf, huge, empty arrays, images of any size and encoding, zero and
out-of-order stamps, text that is not the JSON it should be).

Each example is a short sequence of such messages, encoded to CDR and decoded again (what a node
hands an operator), pushed one at a time through a fresh ``OperatorHost`` (the engine under
``sonoflow.harness.run_operator``; all inputs unordered, so each message reaches ``on_input`` on
arrival instead of waiting in the stamp merge for the other inputs), then ``on_stop``. Each call
must either return (outputs of the declared types) or raise our own error with a message (a
``SonoflowError``, or the error class of one of our cores, e.g. ``AugmentError``; the node reports
either with the operator's name), never IndexError/ValueError/ZeroDivisionError and the like,
and never hang (a SIGALRM deadline per call). After an error the same instance gets the next
message: the operator keeps running. Derandomized, so CI sees the same examples every run.

Operators are discovered as the flow loader finds them: every ``Operator`` subclass defined in a
module of the ``operators`` and ``simrig.ops`` packages (the packages the flows' ``use:`` names
point into; a test checks every flow's ``use:`` is among them).

Timer ports (``Tick``) get ticks as the runtime makes them (``sonoflow.timers.tick``: stamp = index
x period, rising), not arbitrary stamps: the runtime, not a producer, stamps them, and a robot told
it is a year later would rightly step a year of physics.

Not fuzzed, and why:
- ``RobotRig``: its setup builds the tissue grid of a lumbar patient (~10 s); its ``on_input`` is
  the code ``PhantomRobotRig`` inherits, fuzzed here on a flat phantom (one host for all examples).
- ``VertebraClassifier``: loads trained weights (~7 s); one host serves all its examples, and only
  a few of them.
- ``Ros2Robot``: its setup connects to a ROS 2 Zenoh router (none on a test machine).
- Sources without inputs (``IgtlIn``, ``VideoCapture``, ``PlusSequencePlayer``): no ``on_input``;
  what they read from outside is fuzzed by their readers' own tests.
- Private base classes (a leading underscore) and the test fixtures under ``tests/operators``.

numpy's RuntimeWarnings (overflow, invalid value) are ignored here: a live node does not raise them.
Seen on huge or infinite fields: IgtlOut (a pose cast to float32), CompoundingOperator,
SummarySink; their outputs are then inf or NaN, not an error.
"""

from __future__ import annotations

import importlib
import math
import pkgutil
import re
import socket
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sonoflow.errors import SonoflowError
from sonoflow.host import OperatorHost
from sonoflow.messages import TYPESTORE, decode, encode, message_class, msgtype_of
from sonoflow.operator import Operator, Source
from sonoflow.timers import tick
from tests.unit.test_properties import deadline

# numpy's overflow/invalid-value RuntimeWarnings on huge and infinite values are not errors in a
# live node (warnings are not raised there); pytest raises them, which would make every float
# operation on a fuzzed field a failure. What does raise live (IndexError, ValueError, ...) fails.
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("operators", "simrig.ops")
CALL_DEADLINE_S = 10.0

SKIPPED = {
    "simrig.ops.robot_rig:RobotRig": "tissue grid setup ~10 s; its on_input is fuzzed through PhantomRobotRig",
    "operators.bridges.ros2:Ros2Robot": "setup needs a ROS 2 Zenoh router",
}
SHARED = {"operators.levels.classifier:VertebraClassifier": 8, "operators.planning.rig:PhantomRobotRig": 30}
"""Operators with a costly setup: one host serves all examples (this many)."""
EXAMPLES = 40


def _name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


@cache
def discovered() -> tuple[type[Operator], ...]:
    found: dict[str, type[Operator]] = {}
    for package_name in PACKAGES:
        package = importlib.import_module(package_name)
        for info in pkgutil.walk_packages(package.__path__, package_name + "."):
            module = importlib.import_module(info.name)
            for attr, value in vars(module).items():
                if (isinstance(value, type) and issubclass(value, Operator) and value.__module__ == module.__name__
                        and not attr.startswith("_") and value not in (Operator, Source)):
                    found[_name(value)] = value
    return tuple(found[name] for name in sorted(found))


def fuzzed() -> list[type[Operator]]:
    return [cls for cls in discovered() if cls.inputs and _name(cls) not in SKIPPED]


def test_every_operator_the_flows_name_is_discovered() -> None:
    names = {_name(cls) for cls in discovered()}
    uses = set()
    for flow in sorted((REPO / "flows").glob("*.yaml")):
        uses |= set(re.findall(r"^\s*(?:-\s*)?use:\s*([\w.]+:\w+)", flow.read_text(), re.MULTILINE))
    assert uses and uses <= names, sorted(uses - names)
    assert len(fuzzed()) >= 15  # the registry did not shrink to nothing


# --------------------------------------------------------------------------- messages

_INT_BOUNDS = {
    "int8": (-(2**7), 2**7 - 1), "uint8": (0, 2**8 - 1), "int16": (-(2**15), 2**15 - 1), "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1), "uint32": (0, 2**32 - 1), "int64": (-(2**63), 2**63 - 1),
    "uint64": (0, 2**64 - 1), "byte": (0, 255), "char": (0, 255),
}
_TEXT = st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=12)


def _floats(width: Literal[32, 64]) -> st.SearchStrategy[float]:
    edge = st.sampled_from([0.0, -0.0, 1e-300, -1e300, 1e300, math.nan, math.inf, -math.inf, 3.4e38])
    return st.one_of(edge, st.floats(width=width, allow_nan=True, allow_infinity=True))


def _ints(name: str) -> st.SearchStrategy[int]:
    low, high = _INT_BOUNDS[name]
    return st.one_of(st.sampled_from([low, high, 0, 1]), st.integers(low, high))


def _base(name: str) -> st.SearchStrategy[Any]:
    if name == "string":
        return _TEXT
    if name == "bool":
        return st.booleans()
    if name.startswith("float"):
        return _floats(32 if name == "float32" else 64)
    return _ints(name)


_NUMPY = {"float64": np.float64, "float32": np.float32, "byte": np.uint8, "char": np.uint8}


def _field(kind: Any, spec: Any) -> st.SearchStrategy[Any]:
    """A strategy for one field of the typestore's field definitions (sequences as the decoder
    gives them: numpy arrays of base types, lists otherwise)."""
    kind = int(kind)
    if kind == 1:
        return _base(spec[0])
    if kind == 2:
        return messages(spec)
    (subkind, subspec), length = spec
    sizes = {"min_size": length, "max_size": length} if kind == 3 and length else {"min_size": 0, "max_size": 6}
    if int(subkind) == 1 and subspec[0] not in ("string", "bool"):
        dtype = _NUMPY.get(subspec[0], subspec[0])
        if subspec[0] in ("uint8", "byte", "char"):
            return st.binary(**sizes).map(lambda b: np.frombuffer(b, dtype=np.uint8).copy())
        return st.lists(_base(subspec[0]), **sizes).map(lambda values: np.array(values, dtype=dtype))
    return st.lists(_field(subkind, subspec), **sizes)


def _stamp() -> st.SearchStrategy[Any]:
    time_cls = message_class("builtin_interfaces/msg/Time")
    small = st.integers(0, 3_000)  # near the flow's start: zero, equal and out-of-order stamps are likely
    return st.builds(time_cls, sec=st.one_of(st.just(0), small, _ints("int32")),
                     nanosec=st.one_of(st.just(0), st.integers(0, 999_999_999), _ints("uint32")))


@cache
def messages(msgtype: str) -> st.SearchStrategy[Any]:
    if msgtype == "builtin_interfaces/msg/Time":
        return _stamp()
    if msgtype == "sensor_msgs/msg/Image":
        consistent = _consistent_image()
        return st.one_of(consistent, consistent, _generic(msgtype))  # two in three reach the core
    if msgtype == "sonoflow_msgs/msg/GroundTruth":
        return _generic(msgtype, json=st.one_of(_TEXT, _json_text(), _ground_truth_text()))
    return _generic(msgtype)


def _generic(msgtype: str, **override: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    fields = TYPESTORE.fielddefs[msgtype][1]
    return st.builds(message_class(msgtype), **{name: override[name] if name in override else _field(kind, spec)
                                                 for name, (kind, spec) in fields})


_LAYOUTS = {"mono8": (1, 1), "mono16": (2, 1), "8UC1": (1, 1), "16UC1": (2, 1), "rgb8": (1, 3), "bgr8": (1, 3),
            "rgba8": (1, 4), "16SC1": (2, 1), "32FC1": (4, 1), "64FC1": (8, 1), "yuv422": (2, 1)}


@st.composite
def _consistent_image(draw: Callable[..., Any]) -> Any:
    """An image whose size, step and data agree: it passes decoding and reaches the operator's core."""
    encoding = draw(st.sampled_from(sorted(_LAYOUTS)))
    size, channels = _LAYOUTS[encoding]
    height = draw(st.sampled_from([0, 1, 2, 7, 33, 64]))
    width = draw(st.sampled_from([0, 1, 3, 16, 48]))
    count = height * width * channels
    # Pixels: speckle-like noise from a drawn seed (edges, so the cores do real work), with a few
    # drawn values (NaN, inf, huge, extremes) written over it.
    noise = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if encoding == "32FC1":
        pixels = noise.gamma(2.0, 0.25, count).astype("<f4")
        specials = np.array(draw(st.lists(_floats(32), max_size=3)), dtype="<f4")
    else:
        pixels = noise.integers(0, 256, count * size, dtype=np.uint8)
        specials = np.frombuffer(draw(st.binary(max_size=3)), dtype=np.uint8)
    if pixels.size:
        pixels[noise.integers(0, pixels.size, specials.size)] = specials
    data = pixels.view(np.uint8)
    image_cls = message_class("sensor_msgs/msg/Image")
    header = draw(messages("std_msgs/msg/Header"))
    return image_cls(header=header, height=height, width=width, encoding=encoding, is_bigendian=0,
                     step=width * channels * size, data=data.copy())


def _json_text() -> st.SearchStrategy[str]:
    import json

    scalars = st.one_of(st.none(), st.booleans(), st.integers(-10, 10), st.floats(allow_nan=False), _TEXT)
    values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(_TEXT, inner,
                                                                                                 max_size=3),
                          max_leaves=8)
    return values.map(json.dumps)


@cache
def _ground_truth() -> dict[str, Any]:
    from simrig.patient import Patient

    return dict(Patient.from_seed(3).ground_truth())


@st.composite
def _ground_truth_text(draw: Callable[..., Any]) -> str:
    """The rig's ground truth with one entry dropped or replaced: right shape, wrong contents."""
    import json

    truth = dict(_ground_truth())
    key = draw(st.sampled_from(sorted(truth)))
    if draw(st.booleans()):
        del truth[key]
    else:
        truth[key] = draw(st.one_of(st.none(), _TEXT, st.integers(-5, 5), st.floats(), st.lists(_TEXT, max_size=2),
                                    st.dictionaries(_TEXT, st.floats(), max_size=2)))
    return json.dumps(truth)


def _as_received(msg: Any) -> Any:
    """What a node would hand the operator: the message through CDR and back."""
    return decode(encode(msg), msg.__msgtype__)


# --------------------------------------------------------------------------- running



def _is_tick(cls: type[Operator], port: str) -> bool:
    return msgtype_of(cls.inputs[port]) == "sonoflow_msgs/msg/Tick"


def inputs_for(cls: type[Operator]) -> st.SearchStrategy[list[tuple[str, Any]]]:
    """One to four messages on the operator's ports, in any order; ticks as the runtime makes them."""
    data_ports = [p for p in cls.inputs if not _is_tick(cls, p)]
    tick_ports = [p for p in cls.inputs if _is_tick(cls, p)]
    options = [st.tuples(st.just(p), messages(msgtype_of(cls.inputs[p]))) for p in data_ports]
    options += [st.tuples(st.just(p), st.integers(0, 50).map(lambda i: tick(i, 10_000_000))) for p in tick_ports]
    return st.lists(st.one_of(options), min_size=1, max_size=4)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def configs(tmp_dir: Path) -> dict[str, dict[str, Any]]:
    """Where an operator writes or listens: a temporary file, a free loopback port."""
    return {"operators.planning.volume_png:SlicesPng": {"path": str(tmp_dir / "slices.png")},
            "operators.bridges.igtl_out:IgtlOut": {"port": free_port(), "flush_timeout_s": 0.0},
            # a small volume: hole filling over the default 200^3 grid takes seconds per example
            "operators.compounding:CompoundingOperator": {"shape": (24, 24, 24), "spacing_mm": 4.0}}


def new_host(cls: type[Operator], config: dict[str, Any]) -> OperatorHost:
    host = OperatorHost(cls, operator_id="fuzzed", config=config, seed=0, wired_inputs=list(cls.inputs),
                        unordered_inputs=list(cls.inputs))
    with deadline(60.0, f"{_name(cls)} setup"):
        host.setup()
    return host


OUR_PACKAGES = ("sonoflow", "operators", "simrig")


def is_ours(exc: BaseException) -> bool:
    """Raised on purpose: a SonoflowError, or an error class a core of ours defines for its bad input
    (AugmentError, ConfidenceInputError, VolumeError, ... subclass ValueError), with a message."""
    module = type(exc).__module__.split(".")[0]
    return (isinstance(exc, SonoflowError) or module in OUR_PACKAGES) and bool(str(exc))


def push_all(host: OperatorHost, pairs: list[tuple[str, Any]]) -> list[str]:
    """Push each message; return the errors ours raised. Anything else fails the test."""
    errors = []
    for port, msg in pairs:
        received = msg if _is_tick(host.cls, port) else _as_received(msg)
        try:
            with deadline(CALL_DEADLINE_S, f"{host.operator_id} on {port!r}"):
                host.push(port, received)
        except Exception as exc:
            if not is_ours(exc):
                raise
            errors.append(f"{port}: {exc}")
    return errors


def stop(host: OperatorHost) -> None:
    try:
        with deadline(CALL_DEADLINE_S, f"{host.operator_id} on_stop"):
            host.stop()
    except Exception as exc:
        if not is_ours(exc):
            raise


@pytest.fixture(scope="module")
def tmp_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@pytest.mark.parametrize("cls", [pytest.param(c, marks=pytest.mark.slow) if _name(c) in SHARED else c
                                 for c in fuzzed()], ids=_name)
def test_on_input_raises_only_our_errors_and_never_hangs(cls: type[Operator], tmp_dir: Path) -> None:
    config = configs(tmp_dir).get(_name(cls), {})
    shared = SHARED.get(_name(cls))
    host = new_host(cls, config) if shared else None

    @settings(max_examples=shared or EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(inputs_for(cls))
    def check(pairs: list[tuple[str, Any]]) -> None:
        if host is not None:
            push_all(host, pairs)
            return
        fresh = new_host(cls, config)
        try:
            push_all(fresh, pairs)
        finally:  # a failed example must still close what setup opened (a listening socket)
            stop(fresh)

    check()
    if host is not None:
        stop(host)


# --------------------------------------------------------------------------- what the fuzzing found
# Each crashed an operator with a bare numpy/Python error before its fix; the inputs are the
# shrunk examples Hypothesis reported.


def _message(msgtype: str, **fields: Any) -> Any:
    from tests.unit.test_properties import sample_message

    msg = sample_message(msgtype)
    for name, value in fields.items():
        setattr(msg, name, value)
    return msg


def test_level_summary_refuses_an_estimate_whose_arrays_disagree() -> None:
    from operators.levels.summary import LevelSummary

    estimate = _message("sonoflow_msgs/msg/LevelEstimate", levels=[""], start_m=np.array([]),
                        end_m=np.array([]), position_m=np.array([]))
    host = new_host(LevelSummary, {})
    with pytest.raises(SonoflowError, match=r"one entry per level.*levels \(1\), start_m \(0\)"):
        host.push("levels", estimate)  # before: zip() argument 2 is shorter than argument 1, in on_stop


def test_level_fusion_reports_a_final_signal_without_a_position_per_value() -> None:
    from operators.levels.ops import LevelFusion

    def final(values: list[float], x_m: list[float]) -> Any:
        return _message("sonoflow_msgs/msg/SpatialSignal", start_index=0, spacing_m=0.001,
                        values=np.array(values), x_m=np.array(x_m), z_m=np.array(x_m), raw=np.array(values))

    host = new_host(LevelFusion, {})
    host.push("probability_final", final([0.0, 0.5], [0.0, 0.0]))
    out = host.push("force_final", final([0.0, 1.0], []))  # before: ValueError from np.column_stack
    assert [(m.severity, m.code) for port, m in out if port == "status"] == [("error", "bad_final")]
    assert "2 values but x_m has 0, z_m has 0" in out[0][1].detail


def test_slices_png_skips_an_empty_last_slice_and_blanks_nan_pixels(tmp_path: Path) -> None:
    from operators.planning.volume_png import SlicesPng
    from sonoflow.messages import image_from_array

    empty = _message("sensor_msgs/msg/Image", height=0, width=0, encoding="16SC1", step=0,
                     data=np.array([], np.uint8))
    host = new_host(SlicesPng, {"path": str(tmp_path / "empty.png")})
    host.push("slice", empty)
    host.stop()  # before: ValueError, zero-size array to reduction operation maximum
    assert not (tmp_path / "empty.png").exists()
    nan = np.array([[math.nan, 1.0], [2.0, 4.0]], np.float32)
    host = new_host(SlicesPng, {"path": str(tmp_path / "nan.png"), "scale": 1})
    host.push("slice", image_from_array(nan, stamp_ns=0))
    host.stop()
    import cv2

    written = cv2.imread(str(tmp_path / "nan.png"), cv2.IMREAD_GRAYSCALE)
    assert written is not None and written.tolist() == [[0, 63], [127, 255]]


def test_summary_sink_refuses_an_image_without_pixels() -> None:
    from operators.demo import SummarySink

    empty = _message("sensor_msgs/msg/Image", height=0, width=0, encoding="mono8", step=0,
                     data=np.array([], np.uint8))
    with pytest.raises(SonoflowError, match="has no pixels"):  # before: mean of an empty slice, NaN
        new_host(SummarySink, {}).push("image", empty)


def test_compounding_takes_a_huge_but_finite_quaternion_as_its_rotation() -> None:
    from operators.compounding import world_from_pose

    pose = _message("geometry_msgs/msg/Pose")
    pose.position.x = pose.position.y = pose.position.z = 0.0
    pose.orientation.y = pose.orientation.z = 0.0
    pose.orientation.x = pose.orientation.w = 1.34e154  # 90 deg about x; before: the norm overflowed to inf,
    rotation = world_from_pose(pose)[:3, :3]             # the quaternion became 0 and the rotation identity
    assert np.allclose(rotation, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_igtl_out_refuses_a_bad_spacing_with_our_error() -> None:
    from operators.bridges.igtl_out import spacing_mm

    info = _message("sonoflow_msgs/msg/UsImageInfo", axial_spacing_m=0.0, lateral_spacing_m=0.0)
    with pytest.raises(SonoflowError, match=r"spacing axial 0\.0 m, lateral 0\.0 m: both must be positive"):
        spacing_mm(info)  # before: a bare ValueError (still one: IgtlInputError subclasses both)
