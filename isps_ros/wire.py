"""The wire format: the one module that turns arrays into ROS messages and back.

Every message between the learner and the simulators is a *standard* ROS 2
message (an ament_python package cannot generate interfaces), made
self-describing by labels, and every message received is validated here before
anything else looks at it.  The exact layouts are specified in
``docs/protocol.md``; in short:

=================  =======================================  ===============================
topic              type                                     content
=================  =======================================  ===============================
``/isps/trial``    ``std_msgs/msg/Float64MultiArray``       one trial: theta + (L, C) table
``/isps/policy``   ``std_msgs/msg/Float64MultiArray``       the current policy (latched)
``/isps/progress`` ``diagnostic_msgs/msg/DiagnosticArray``  learner diagnostics
``/isps/refused``  ``std_msgs/msg/UInt8MultiArray``         raw refused message + reason
``/isps/ack``      ``diagnostic_msgs/msg/DiagnosticArray``  verdict per trial id (delivery)
=================  =======================================  ===============================

The module has three layers, so that the validation logic is testable without
message objects:

1. :class:`WireArray` -- a plain (dims, data_offset, data) triple, the content of
   any ``*MultiArray``.  :func:`to_float64_multi_array`, :func:`from_multi_array`
   convert to and from message objects (rclpy's, or rosbags'/mcap_ros2's decoded
   objects, which have the same attribute names).
2. Pure encoders/parsers: :func:`trial_to_wire`, :func:`parse_trial`,
   :func:`policy_to_wire`, :func:`parse_policy`, ...
3. :class:`TrialValidator` -- the semantic checks against what the learner knows
   (testbed, columns, known policies, its own recomputation of log pi).

Every refusal raises :class:`WireError` whose ``kind`` is one of
:data:`REFUSAL_KINDS` and whose text is one readable line.

The message classes come from the ``std_msgs`` / ``diagnostic_msgs`` Python
packages and are imported lazily; ``rclpy`` itself is only needed for
:func:`serialize` / :func:`deserialize` and :func:`qos_profile`.
"""
from __future__ import annotations

import array
import re
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from isps_ros.policies import Policy
from isps_ros.trial import Trial, TrialMemory

# --------------------------------------------------------------------------------------
# Topics, types, QoS
# --------------------------------------------------------------------------------------

#: topic of trials, simulator -> learner
TRIAL_TOPIC = "/isps/trial"
#: topic of the current policy, learner -> simulators (latched)
POLICY_TOPIC = "/isps/policy"
#: topic of the learner's progress diagnostics
PROGRESS_TOPIC = "/isps/progress"
#: topic of refused messages (raw bytes + reason), recorded for post-mortems
REFUSED_TOPIC = "/isps/refused"
#: topic of acknowledgements, learner -> simulators: the verdict on each trial id received
ACK_TOPIC = "/isps/ack"

#: ROS type name of each topic (``pkg/msg/Type``)
TOPIC_TYPES: dict[str, str] = {
    TRIAL_TOPIC: "std_msgs/msg/Float64MultiArray",
    POLICY_TOPIC: "std_msgs/msg/Float64MultiArray",
    PROGRESS_TOPIC: "diagnostic_msgs/msg/DiagnosticArray",
    REFUSED_TOPIC: "std_msgs/msg/UInt8MultiArray",
    ACK_TOPIC: "diagnostic_msgs/msg/DiagnosticArray",
}

#: topics the learner records in its bag (acknowledgements are not: the bag's trials are the truth)
RECORDED_TOPICS = (TRIAL_TOPIC, POLICY_TOPIC, PROGRESS_TOPIC, REFUSED_TOPIC)

#: QoS of each topic as plain values (history is always KEEP_LAST).
#: The policy is state ("latched"): RELIABLE + TRANSIENT_LOCAL, depth 1, on both ends.
#: Trials must not be lost: RELIABLE with a history deep enough for bursts.
TOPIC_QOS: dict[str, dict[str, Any]] = {
    TRIAL_TOPIC: {"reliability": "reliable", "durability": "volatile", "depth": 1000},
    POLICY_TOPIC: {"reliability": "reliable", "durability": "transient_local", "depth": 1},
    PROGRESS_TOPIC: {"reliability": "reliable", "durability": "volatile", "depth": 10},
    REFUSED_TOPIC: {"reliability": "reliable", "durability": "volatile", "depth": 100},
    ACK_TOPIC: {"reliability": "reliable", "durability": "volatile", "depth": 1000},
}

#: format tags carried in every message (bump the number on any layout change)
TRIAL_FORMAT = "isps_trial/1"
POLICY_FORMAT = "isps_policy/1"
PROGRESS_FORMAT = "isps_progress/1"
REFUSED_FORMAT = "isps_refused/1"
ACK_FORMAT = "isps_ack/1"

#: label of the step dimension of a trial message
STEP_LABEL = "step"
#: reward and log-probability column names; state/action columns are ``s:<name>``/``a:<name>``
REWARD_COLUMN = "r"
LOGP_COLUMN = "logp"

#: every refusal kind, each with its own message
REFUSAL_KINDS = (
    "too_large",  # beyond the configured limits
    "layout",  # dims/sizes/strides/offset disagree with len(data) or the format
    "metadata",  # a key=value entry missing, duplicated or malformed
    "format",  # unknown format tag (another protocol version)
    "non_finite",  # NaN or inf anywhere in the numbers
    "padding",  # a non-zero value in a state/action/logp cell after the last action
    "columns",  # unknown, missing or duplicated column names
    "testbed",  # a trial for another testbed
    "unknown_policy",  # a policy id the learner never published
    "theta_mismatch",  # the trial's theta differs from the published theta of its policy
    "bad_trial_id",  # the trial id is not <sender>/<policy_id>/<k>
    "logp_mismatch",  # sender's log pi differs from the learner's recomputation
    "duplicate",  # a trial id already in memory
    "memory",  # the trial memory refused it (dimensions, parameters)
    "decode",  # the bytes are not a message of the expected type
)

_NAME_RE = re.compile(r"^[A-Za-z0-9_.:\-]{1,128}$")
_TRIAL_ID_RE = re.compile(r"^([A-Za-z0-9_.:\-]{1,128})/([A-Za-z0-9_.:\-]{1,128})/(0|[1-9][0-9]{0,8})$")
_COLUMN_RE = re.compile(r"^[A-Za-z0-9_.:\-]{1,128}$")


class WireError(ValueError):
    """A received message was refused.

    Parameters
    ----------
    kind : str
        One of :data:`REFUSAL_KINDS`.
    detail : str
        One readable line saying what was wrong.

    Attributes
    ----------
    kind, detail : str
    """

    def __init__(self, kind: str, detail: str):
        if kind not in REFUSAL_KINDS:
            raise ValueError(f"unknown refusal kind {kind!r}")
        self.kind = kind
        self.detail = " ".join(str(detail).split())
        super().__init__(f"{kind}: {self.detail}")


@dataclass(frozen=True)
class WireLimits:
    """Upper bounds on a received message, checked before anything is allocated.

    Attributes
    ----------
    max_steps : int
        Largest reward length L (rows of a trial table).
    max_columns : int
        Largest number C of columns of a trial table.
    max_params : int
        Largest number n of policy parameters.
    max_dims : int
        Largest number of layout dimensions (columns + metadata entries).
    max_label : int
        Longest label, in characters.
    max_bytes : int
        Largest refused-message payload recorded, in bytes.
    max_message_bytes : int
        Largest serialized trial message accepted, in bytes; a longer one is refused
        (``too_large``) from its length alone, before it is deserialized.
    max_refused_too_large : int
        Bytes of a ``too_large`` message kept in its refusal record (its head, where the
        CDR layout and metadata labels are), so an absurd message does not fill the bag.
    """

    max_steps: int = 100_000
    max_columns: int = 256
    max_params: int = 4096
    max_dims: int = 64
    max_label: int = 8192
    max_bytes: int = 64 * 1024 * 1024
    max_message_bytes: int = 64 * 1024 * 1024
    max_refused_too_large: int = 64 * 1024


DEFAULT_LIMITS = WireLimits()


# --------------------------------------------------------------------------------------
# Layer 1: WireArray <-> *MultiArray message objects
# --------------------------------------------------------------------------------------


@dataclass
class WireArray:
    """Content of a ``*MultiArray`` message without the message object.

    Attributes
    ----------
    dims : list of (label, size, stride)
        ``layout.dim`` in order.
    data_offset : int
        ``layout.data_offset``.
    data : ndarray, shape (len(data),)
        ``data`` (float64 for Float64MultiArray, uint8 for UInt8MultiArray).
    """

    dims: list[tuple[str, int, int]]
    data_offset: int
    data: np.ndarray


def _as_array(values, dtype) -> np.ndarray:
    if isinstance(values, (array.array, bytes, bytearray, memoryview)):
        return np.frombuffer(values, dtype=dtype)
    return np.asarray(values, dtype=dtype)


def from_multi_array(msg, dtype=np.float64) -> WireArray:
    """Read any ``*MultiArray`` message object (rclpy, rosbags or mcap_ros2) as a WireArray.

    Parameters
    ----------
    msg : object
        Has ``layout.dim[i].label/size/stride``, ``layout.data_offset`` and ``data``.
    dtype : numpy dtype
        Element type of ``data``.

    Raises
    ------
    WireError
        ``decode`` if the object does not have that shape.
    """
    try:
        dims = [(str(d.label), int(d.size), int(d.stride)) for d in msg.layout.dim]
        return WireArray(dims, int(msg.layout.data_offset), _as_array(msg.data, dtype))
    except (AttributeError, TypeError, ValueError) as exc:
        raise WireError("decode", f"not a MultiArray message ({exc})") from None


def _layout_msg(wa: WireArray):
    from std_msgs.msg import MultiArrayDimension, MultiArrayLayout

    return MultiArrayLayout(
        dim=[MultiArrayDimension(label=lab, size=int(s), stride=int(st)) for lab, s, st in wa.dims],
        data_offset=int(wa.data_offset),
    )


def to_float64_multi_array(wa: WireArray):
    """Build a ``std_msgs/msg/Float64MultiArray`` (data assigned as ``array('d')``, fast path)."""
    from std_msgs.msg import Float64MultiArray

    data = array.array("d")
    data.frombytes(np.ascontiguousarray(wa.data, dtype="<f8").tobytes())
    return Float64MultiArray(layout=_layout_msg(wa), data=data)


def to_uint8_multi_array(wa: WireArray):
    """Build a ``std_msgs/msg/UInt8MultiArray`` (data assigned as ``array('B')``)."""
    from std_msgs.msg import UInt8MultiArray

    data = array.array("B")
    data.frombytes(np.ascontiguousarray(wa.data, dtype=np.uint8).tobytes())
    return UInt8MultiArray(layout=_layout_msg(wa), data=data)


def message_class(type_name: str):
    """The Python class of a ROS type name such as ``std_msgs/msg/Float64MultiArray``."""
    import importlib

    pkg, ns, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{ns}"), name)


def serialize(msg) -> bytes:
    """CDR bytes of a message, exactly as rmw publishes and rosbag2 records them."""
    from rclpy.serialization import serialize_message

    return serialize_message(msg)


def deserialize(raw: bytes, type_name_or_class):
    """Message object from CDR bytes.

    Raises
    ------
    WireError
        ``decode`` if the bytes are not a message of that type.
    """
    from rclpy.serialization import deserialize_message

    cls = message_class(type_name_or_class) if isinstance(type_name_or_class, str) else type_name_or_class
    try:
        return deserialize_message(bytes(raw), cls)
    except Exception as exc:  # rclpy raises a bare RuntimeError/TypeError on bad CDR
        raise WireError("decode", f"{len(raw)} bytes are not a valid {cls.__name__} ({exc})") from None


def qos_profile(topic: str):
    """The rclpy ``QoSProfile`` of one of the protocol topics (see :data:`TOPIC_QOS`)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    q = TOPIC_QOS[topic]
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=q["depth"],
        reliability=ReliabilityPolicy.RELIABLE if q["reliability"] == "reliable" else ReliabilityPolicy.BEST_EFFORT,
        durability=(
            DurabilityPolicy.TRANSIENT_LOCAL if q["durability"] == "transient_local" else DurabilityPolicy.VOLATILE
        ),
    )


# --------------------------------------------------------------------------------------
# key=value metadata helpers
# --------------------------------------------------------------------------------------


def _meta_dims(meta: Sequence[tuple[str, Any]]) -> list[tuple[str, int, int]]:
    out = []
    for key, value in meta:
        text = "" if value is None else str(value)
        if "\n" in text or "\r" in text:
            text = " ".join(text.split())
        out.append((f"{key}={text}", 0, 0))
    return out


def _parse_meta(dims: Sequence[tuple[str, int, int]], what: str) -> dict[str, str]:
    meta: dict[str, str] = {}
    for label, size, stride in dims:
        if size != 0 or stride != 0:
            raise WireError("layout", f"{what}: metadata dimension {label[:60]!r} must have size 0 and stride 0, got {size}/{stride}")
        key, sep, value = label.partition("=")
        if not sep or not key:
            raise WireError("metadata", f"{what}: metadata label {label[:60]!r} is not key=value")
        if key in meta:
            raise WireError("metadata", f"{what}: metadata key {key!r} appears twice")
        meta[key] = value
    return meta


def _need(meta: Mapping[str, str], key: str, what: str) -> str:
    if key not in meta:
        raise WireError("metadata", f"{what}: metadata key {key!r} is missing")
    return meta[key]


def _need_int(meta: Mapping[str, str], key: str, what: str, lo: int = 0, hi: int = 2**63 - 1) -> int:
    text = _need(meta, key, what)
    try:
        value = int(text)
    except ValueError:
        raise WireError("metadata", f"{what}: {key}={text[:40]!r} is not an integer") from None
    if not lo <= value <= hi:
        raise WireError("metadata", f"{what}: {key}={value} is outside [{lo}, {hi}]")
    return value


def _need_name(meta: Mapping[str, str], key: str, what: str) -> str:
    value = _need(meta, key, what)
    if not _NAME_RE.match(value):
        raise WireError("metadata", f"{what}: {key}={value[:60]!r} is not a name ([A-Za-z0-9_.:-], 1-128 chars)")
    return value


def _check_format(meta: Mapping[str, str], expected: str, what: str) -> None:
    fmt = _need(meta, "format", what)
    if fmt != expected:
        raise WireError("format", f"{what}: format {fmt[:40]!r}, this learner speaks {expected!r}")


def _names(text: str, what: str, kind: str) -> list[str]:
    names = text.split(",") if text else []
    for n in names:
        if not _COLUMN_RE.match(n):
            raise WireError(kind, f"{what}: name {n[:60]!r} is not allowed ([A-Za-z0-9_.:-], 1-128 chars)")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise WireError(kind, f"{what}: duplicated names {dup}")
    return names


def _check_limits_dims(wa: WireArray, limits: WireLimits, what: str) -> None:
    if len(wa.dims) > limits.max_dims:
        raise WireError("too_large", f"{what}: {len(wa.dims)} layout dimensions, limit {limits.max_dims}")
    for label, _, _ in wa.dims:
        if len(label) > limits.max_label:
            raise WireError("too_large", f"{what}: a {len(label)}-character label, limit {limits.max_label}")


def _check_finite(values: np.ndarray, what: str, name: str) -> None:
    if values.size and not np.all(np.isfinite(values)):
        bad = int(np.flatnonzero(~np.isfinite(values.ravel()))[0])
        raise WireError("non_finite", f"{what}: {name} has a non-finite value ({float(values.ravel()[bad])!r} at flat index {bad})")


# --------------------------------------------------------------------------------------
# Trial message
# --------------------------------------------------------------------------------------


def trial_columns(state_names: Sequence[str], action_names: Sequence[str]) -> list[str]:
    """Column names of a trial table: ``s:<state>...``, ``a:<action>...``, ``r``, ``logp``."""
    return [f"s:{n}" for n in state_names] + [f"a:{n}" for n in action_names] + [REWARD_COLUMN, LOGP_COLUMN]


def make_trial_id(sender: str, policy_id: str, k: int) -> str:
    """The globally unique trial id ``<sender>/<policy_id>/<k>``."""
    tid = f"{sender}/{policy_id}/{int(k)}"
    if not _TRIAL_ID_RE.match(tid):
        raise ValueError(f"cannot build a trial id from sender {sender!r}, policy {policy_id!r}, k={k}")
    return tid


@dataclass
class TrialFields:
    """A structurally valid trial message, before the semantic checks.

    Attributes
    ----------
    trial_id, policy_id, testbed, sender : str
    seed : int or None
    theta : ndarray, shape (n,)
    theta_names : list of str
    columns : list of str
        Column names as sent (any order).
    table : ndarray, shape (L, C)
        Row t is task step t; rows t >= T have zeros in every column but ``r``.
    T : int
        Number of actions.
    """

    trial_id: str
    policy_id: str
    testbed: str
    sender: str
    seed: int | None
    theta: np.ndarray
    theta_names: list[str]
    columns: list[str]
    table: np.ndarray
    T: int

    def column(self, name: str) -> np.ndarray:
        """One column of the table, shape (L,)."""
        return self.table[:, self.columns.index(name)]

    def block(self, prefix: str, names: Sequence[str] | None = None) -> np.ndarray:
        """Columns ``prefix:<name>`` of the first T rows, shape (T, k), in ``names`` order if given."""
        if names is None:
            idx = [i for i, c in enumerate(self.columns) if c.startswith(prefix + ":")]
        else:
            idx = [self.columns.index(f"{prefix}:{n}") for n in names]
        return self.table[: self.T, idx]

    def to_trial(self, state_names: Sequence[str] | None = None, action_names: Sequence[str] | None = None) -> Trial:
        """The :class:`~isps_ros.trial.Trial` (state/action columns reordered to the given names)."""
        return Trial(
            trial_id=self.trial_id,
            policy_id=self.policy_id,
            theta=self.theta.copy(),
            testbed=self.testbed,
            states=self.block("s", state_names),
            actions=self.block("a", action_names),
            rewards=self.column(REWARD_COLUMN).copy(),
            log_probs=self.column(LOGP_COLUMN)[: self.T].copy(),
            seed=self.seed,
        )


def trial_to_wire(
    trial: Trial,
    sender: str,
    state_names: Sequence[str] | None = None,
    action_names: Sequence[str] | None = None,
    theta_names: Sequence[str] | None = None,
) -> WireArray:
    """Encode a trial (pure; see ``docs/protocol.md`` for the layout).

    Parameters
    ----------
    trial : Trial
    sender : str
        Name of the simulator (or robot driver) that ran it.
    state_names, action_names : sequence of str, optional
        Column names (the testbed's); default ``"0", "1", ...``.
    theta_names : sequence of str, optional
        Parameter names (the policy's ``param_names``); default ``"0", "1", ...``.

    Returns
    -------
    WireArray
        ``data = theta (n) ++ table (L x C, row-major)``, ``data_offset = n``.
    """
    T, L = trial.length, trial.horizon
    ds, du = trial.states.shape[1], trial.actions.shape[1]
    state_names = list(state_names) if state_names is not None else [str(i) for i in range(ds)]
    action_names = list(action_names) if action_names is not None else [str(i) for i in range(du)]
    theta_names = list(theta_names) if theta_names is not None else [str(i) for i in range(trial.theta.size)]
    if len(state_names) != ds or len(action_names) != du or len(theta_names) != trial.theta.size:
        raise ValueError("state/action/theta names do not match the trial's dimensions")
    columns = trial_columns(state_names, action_names)
    C = len(columns)
    table = np.zeros((L, C))
    table[:T, :ds] = trial.states
    table[:T, ds : ds + du] = trial.actions
    table[:, ds + du] = trial.rewards
    table[:T, ds + du + 1] = trial.log_probs
    data = np.concatenate([trial.theta, table.ravel()])
    meta = [
        ("format", TRIAL_FORMAT),
        ("trial_id", trial.trial_id),
        ("policy_id", trial.policy_id),
        ("testbed", trial.testbed),
        ("sender", sender),
        ("seed", "" if trial.seed is None else int(trial.seed)),
        ("T", T),
        ("L", L),
        ("theta_names", ",".join(theta_names)),
    ]
    dims = [(STEP_LABEL, L, L * C), (",".join(columns), C, C)] + _meta_dims(meta)
    return WireArray(dims, trial.theta.size, data)


def trial_to_msg(trial: Trial, sender: str, state_names=None, action_names=None, theta_names=None):
    """A ``std_msgs/msg/Float64MultiArray`` trial message (see :func:`trial_to_wire`)."""
    return to_float64_multi_array(trial_to_wire(trial, sender, state_names, action_names, theta_names))


def parse_trial(wa: WireArray, limits: WireLimits = DEFAULT_LIMITS) -> TrialFields:
    """Structural checks of a trial message (pure).

    Checks, in order: size limits, the layout (dims, sizes, strides, offset against
    ``len(data)``), the metadata, finiteness and zero padding.

    Raises
    ------
    WireError
        Kinds ``too_large``, ``layout``, ``metadata``, ``format``, ``non_finite``,
        ``padding``, ``columns``.
    """
    what = "trial"
    _check_limits_dims(wa, limits, what)
    if len(wa.dims) < 3:
        raise WireError("layout", f"{what}: {len(wa.dims)} layout dimensions, need step, columns and metadata")
    meta = _parse_meta(wa.dims[2:], what)
    tid = meta.get("trial_id", "?")
    what = f"trial {tid[:80]!r}"
    _check_format(meta, TRIAL_FORMAT, what)
    (step_label, L, step_stride), (col_label, C, col_stride) = wa.dims[0], wa.dims[1]
    if L > limits.max_steps:
        raise WireError("too_large", f"{what}: {L} steps, limit {limits.max_steps}")
    if C > limits.max_columns:
        raise WireError("too_large", f"{what}: {C} columns, limit {limits.max_columns}")
    n = wa.data_offset
    if n > limits.max_params:
        raise WireError("too_large", f"{what}: {n} parameters, limit {limits.max_params}")
    if wa.data.size > limits.max_params + limits.max_steps * limits.max_columns:
        raise WireError("too_large", f"{what}: {wa.data.size} values in data")
    if step_label != STEP_LABEL:
        raise WireError("layout", f"{what}: dim[0] label {step_label[:40]!r}, expected {STEP_LABEL!r}")
    columns = _names(col_label, what + " columns", "columns")
    if len(columns) != C:
        raise WireError("layout", f"{what}: dim[1] names {len(columns)} columns but has size {C}")
    if step_stride != L * C or col_stride != C:
        raise WireError("layout", f"{what}: strides {step_stride}/{col_stride}, expected {L * C}/{C} for a {L}x{C} table")
    if wa.data.size != n + L * C:
        raise WireError("layout", f"{what}: data has {wa.data.size} values, layout says {n} + {L}x{C} = {n + L * C}")
    theta_names = _names(_need(meta, "theta_names", what), what + " theta_names", "metadata")
    if len(theta_names) != n:
        raise WireError("layout", f"{what}: {len(theta_names)} theta names but data_offset {n}")
    if n < 1:
        raise WireError("layout", f"{what}: no policy parameters (data_offset 0)")
    trial_id = _need(meta, "trial_id", what)
    if not 1 <= len(trial_id) <= 400:
        raise WireError("metadata", f"{what}: trial_id must have 1-400 characters")
    policy_id = _need_name(meta, "policy_id", what)
    testbed = _need_name(meta, "testbed", what)
    sender = _need_name(meta, "sender", what)
    seed_text = _need(meta, "seed", what)
    seed = None if seed_text == "" else _need_int(meta, "seed", what, lo=-(2**63))
    T = _need_int(meta, "T", what, lo=1, hi=limits.max_steps)
    L_meta = _need_int(meta, "L", what, lo=1, hi=limits.max_steps)
    if L_meta != L:
        raise WireError("layout", f"{what}: L={L_meta} in metadata but dim[0] has size {L}")
    if T > L:
        raise WireError("layout", f"{what}: T={T} actions but only L={L} steps")
    for req in (REWARD_COLUMN, LOGP_COLUMN):
        if req not in columns:
            raise WireError("columns", f"{what}: column {req!r} is missing")
    for c in columns:
        if c not in (REWARD_COLUMN, LOGP_COLUMN) and not c.startswith(("s:", "a:")):
            raise WireError("columns", f"{what}: column {c!r} is neither s:<name>, a:<name>, r nor logp")
    theta = wa.data[:n].astype(float, copy=True)
    table = wa.data[n:].astype(float, copy=True).reshape(L, C)
    _check_finite(theta, what, "theta")
    _check_finite(table, what, "the table")
    if T < L:
        pad_cols = [i for i, c in enumerate(columns) if c != REWARD_COLUMN]
        pad = table[T:, pad_cols]
        if np.any(pad != 0.0):
            r, c = np.argwhere(pad != 0.0)[0]
            raise WireError("padding", f"{what}: step {T + r} >= T={T} has {columns[pad_cols[c]]}={float(pad[r, c])!r}, must be 0")
    return TrialFields(trial_id, policy_id, testbed, sender, seed, theta, theta_names, columns, table, T)


@dataclass
class TrialValidator:
    """The learner's semantic checks of a received trial.

    Parameters
    ----------
    testbed : str
        The learner's testbed; trials of any other are refused.
    state_names, action_names : sequence of str
        The testbed's columns; the message must carry exactly these (any order).
    known_policies : mapping of str to ndarray
        policy_id -> theta of every policy the learner published (kept by
        reference, so the node can add to it).
    policy : Policy or None
        If given, the sender's log-probabilities are checked against
        ``policy.log_prob(theta_published, states, actions)``.
    logp_atol, logp_rtol : float
        Tolerance of that check: ``|sent - recomputed| <= atol + rtol * |recomputed|``.
    theta_atol : float
        Tolerance of the comparison of the trial's theta with the published theta
        (0: bitwise equal, which float64 over CDR guarantees).
    check_trial_id : bool
        Require the trial id to be ``<sender>/<policy_id>/<k>``.
    limits : WireLimits
    """

    testbed: str
    state_names: Sequence[str]
    action_names: Sequence[str]
    known_policies: Mapping[str, np.ndarray] = field(default_factory=dict)
    policy: Policy | None = None
    logp_atol: float = 1e-6
    logp_rtol: float = 1e-6
    theta_atol: float = 0.0
    check_trial_id: bool = True
    limits: WireLimits = DEFAULT_LIMITS

    @property
    def columns(self) -> list[str]:
        """The expected column names."""
        return trial_columns(self.state_names, self.action_names)

    def validate(self, fields: TrialFields) -> Trial:
        """Semantic checks; returns the Trial (columns in the testbed's order).

        Raises
        ------
        WireError
            Kinds ``testbed``, ``columns``, ``bad_trial_id``, ``unknown_policy``,
            ``theta_mismatch``, ``logp_mismatch``.
        """
        what = f"trial {fields.trial_id[:80]!r} from {fields.sender!r}"
        if fields.testbed != self.testbed:
            raise WireError("testbed", f"{what}: testbed {fields.testbed!r}, this learner runs {self.testbed!r}")
        expected = self.columns
        unknown = [c for c in fields.columns if c not in expected]
        if unknown:
            raise WireError("columns", f"{what}: unknown columns {unknown} for testbed {self.testbed!r} (expected {expected})")
        missing = [c for c in expected if c not in fields.columns]
        if missing:
            raise WireError("columns", f"{what}: missing columns {missing} for testbed {self.testbed!r}")
        if self.check_trial_id:
            m = _TRIAL_ID_RE.match(fields.trial_id)
            if not m or m.group(1) != fields.sender or m.group(2) != fields.policy_id:
                raise WireError(
                    "bad_trial_id",
                    f"{what}: trial id must be '{fields.sender}/{fields.policy_id}/<k>' (<sender>/<policy_id>/<k>)",
                )
        if fields.policy_id not in self.known_policies:
            raise WireError("unknown_policy", f"{what}: policy id {fields.policy_id!r} was never published by this learner")
        theta = np.asarray(self.known_policies[fields.policy_id], dtype=float)
        if theta.shape != fields.theta.shape or not np.allclose(fields.theta, theta, rtol=0.0, atol=self.theta_atol):
            raise WireError(
                "theta_mismatch",
                f"{what}: theta {np.array2string(fields.theta, precision=6)} differs from published "
                f"{fields.policy_id!r} theta {np.array2string(theta, precision=6)}",
            )
        trial = fields.to_trial(self.state_names, self.action_names)
        if self.policy is not None:
            check_log_probs(trial, self.policy, theta, self.logp_atol, self.logp_rtol, what)
        return trial

    def __call__(self, msg_or_wire) -> Trial:
        """Parse and validate a trial message (object, WireArray or CDR bytes)."""
        return decode_trial(msg_or_wire, self)


def check_log_probs(trial: Trial, policy: Policy, theta: np.ndarray, atol: float, rtol: float, what: str = "") -> None:
    """Compare the sender's log pi_theta(u_t | s_t) with the learner's recomputation.

    Raises
    ------
    WireError
        ``logp_mismatch`` naming the worst step.
    """
    what = what or f"trial {trial.trial_id!r}"
    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            ours = np.asarray(policy.log_prob(theta, trial.states[None], trial.actions[None]))[0]
    except ValueError as exc:
        raise WireError("logp_mismatch", f"{what}: the learner cannot evaluate its policy on this trial ({exc})") from None
    bad = ~np.isfinite(ours)
    if np.any(bad):  # e.g. a huge (finite) state or action: log pi overflows to -inf, the tolerance to inf
        t = int(np.argmax(bad))
        raise WireError("logp_mismatch", f"{what}: step {t}: the learner's log pi is {ours[t]} (states/actions "
                        f"out of the policy's numeric range; {int(bad.sum())} of {trial.length} steps)")
    err = np.abs(trial.log_probs - ours)
    tol = atol + rtol * np.abs(ours)
    if not np.all(err <= tol):
        t = int(np.argmax(err - tol))
        raise WireError(
            "logp_mismatch",
            f"{what}: step {t} sender log pi {trial.log_probs[t]:.9g} vs learner {ours[t]:.9g} "
            f"(|diff| {err[t]:.3g} > tolerance {tol[t]:.3g}; {int(np.sum(err > tol))} of {trial.length} steps off)",
        )


def decode_trial(msg_or_wire, validator: TrialValidator | None = None, limits: WireLimits | None = None) -> Trial:
    """Decode and validate a trial message.

    Parameters
    ----------
    msg_or_wire : Float64MultiArray, WireArray or bytes
        A message object, its content, or its CDR bytes (raw subscription).
    validator : TrialValidator or None
        Semantic checks; without one only the structure is checked (bag replay).
    limits : WireLimits or None
        Defaults to ``validator.limits`` or :data:`DEFAULT_LIMITS`.

    Returns
    -------
    Trial

    Raises
    ------
    WireError
    """
    limits = limits or (validator.limits if validator is not None else DEFAULT_LIMITS)
    if isinstance(msg_or_wire, (bytes, bytearray, memoryview)):
        check_message_size(len(msg_or_wire), limits)
        msg_or_wire = deserialize(msg_or_wire, TOPIC_TYPES[TRIAL_TOPIC])
    wa = msg_or_wire if isinstance(msg_or_wire, WireArray) else from_multi_array(msg_or_wire)
    fields = parse_trial(wa, limits)
    if validator is None:
        try:
            return fields.to_trial()
        except ValueError as exc:
            raise WireError("layout", f"trial {fields.trial_id!r}: {exc}") from None
    return validator.validate(fields)


def check_message_size(n_bytes: int, limits: WireLimits = DEFAULT_LIMITS) -> None:
    """Refuse a serialized trial message longer than ``limits.max_message_bytes``.

    Raises
    ------
    WireError
        ``too_large``.
    """
    if n_bytes > limits.max_message_bytes:
        raise WireError("too_large", f"trial message of {n_bytes} bytes, limit {limits.max_message_bytes} bytes "
                        "(learner parameter max_trial_bytes)")


def check_new(memory: TrialMemory, trial: Trial) -> None:
    """Everything :func:`add_trial` checks, without changing the memory.

    The learner node calls it before recording a trial, so that a trial is in the
    bag before it is in memory and every trial recorded is then added.

    Raises
    ------
    WireError
        ``duplicate`` or ``memory``.
    """
    if trial.trial_id in memory:
        raise duplicate_error(trial.trial_id)
    try:
        memory.check(trial)
    except ValueError as exc:
        raise WireError("memory", f"trial {trial.trial_id!r}: {exc}") from None


def add_trial(memory: TrialMemory, trial: Trial) -> None:
    """Add a validated trial to the memory, turning its refusals into WireErrors.

    Trials of older policies are added too (importance sampling uses them).

    Raises
    ------
    WireError
        ``duplicate`` if the trial id is already in memory (nothing changes),
        ``memory`` if the memory refuses it.
    """
    if trial.trial_id in memory:
        raise duplicate_error(trial.trial_id)
    try:
        memory.add(trial)
    except ValueError as exc:
        raise WireError("memory", f"trial {trial.trial_id!r}: {exc}") from None


def duplicate_error(trial_id: str) -> WireError:
    """The WireError a node logs for a trial id already in memory."""
    return WireError("duplicate", f"trial {trial_id!r} is already in memory; ignored")


# --------------------------------------------------------------------------------------
# Policy message
# --------------------------------------------------------------------------------------


@dataclass
class PolicyAnnouncement:
    """The learner's current request: run ``trials_wanted`` trials at ``theta``.

    Attributes
    ----------
    policy_id : str
    theta : ndarray, shape (n,)
    param_names : list of str
    testbed : str
    iteration : int
        Learner iteration that proposed it.
    trials_wanted : int
        Trials the learner wants at this policy in total.
    trials_received : int
        Trials of this policy the learner has accepted so far.
    request_seq : int
        Increases with every publication (a re-request or an updated count is a
        new message on the latched topic).
    """

    policy_id: str
    theta: np.ndarray
    param_names: list[str]
    testbed: str
    iteration: int
    trials_wanted: int
    trials_received: int
    request_seq: int

    @property
    def trials_missing(self) -> int:
        """How many more trials the learner wants at this policy (>= 0)."""
        return max(0, self.trials_wanted - self.trials_received)

    @property
    def enough(self) -> bool:
        """True once the learner has received every trial it wanted."""
        return self.trials_missing == 0


def policy_to_wire(p: PolicyAnnouncement) -> WireArray:
    """Encode a policy announcement (pure): ``data = theta``, dim[0] names the parameters."""
    theta = np.asarray(p.theta, dtype=float)
    if theta.ndim != 1 or len(p.param_names) != theta.size:
        raise ValueError("theta must be 1-D with one name per parameter")
    meta = [
        ("format", POLICY_FORMAT),
        ("policy_id", p.policy_id),
        ("testbed", p.testbed),
        ("iteration", int(p.iteration)),
        ("trials_wanted", int(p.trials_wanted)),
        ("trials_received", int(p.trials_received)),
        ("request_seq", int(p.request_seq)),
    ]
    return WireArray([(",".join(p.param_names), theta.size, theta.size)] + _meta_dims(meta), 0, theta)


def policy_to_msg(p: PolicyAnnouncement):
    """A ``std_msgs/msg/Float64MultiArray`` policy message."""
    return to_float64_multi_array(policy_to_wire(p))


def parse_policy(wa: WireArray, limits: WireLimits = DEFAULT_LIMITS) -> PolicyAnnouncement:
    """Structural checks of a policy message (pure).

    Raises
    ------
    WireError
    """
    what = "policy"
    _check_limits_dims(wa, limits, what)
    if len(wa.dims) < 2:
        raise WireError("layout", f"{what}: {len(wa.dims)} layout dimensions, need parameters and metadata")
    meta = _parse_meta(wa.dims[1:], what)
    what = f"policy {meta.get('policy_id', '?')[:80]!r}"
    _check_format(meta, POLICY_FORMAT, what)
    label, n, stride = wa.dims[0]
    if n > limits.max_params:
        raise WireError("too_large", f"{what}: {n} parameters, limit {limits.max_params}")
    names = _names(label, what + " parameter names", "metadata")
    if len(names) != n or stride != n or wa.data_offset != 0 or wa.data.size != n or n < 1:
        raise WireError(
            "layout",
            f"{what}: {len(names)} names, size {n}, stride {stride}, offset {wa.data_offset}, {wa.data.size} values; "
            "need names = size = stride = len(data) >= 1 and offset 0",
        )
    theta = wa.data.astype(float, copy=True)
    _check_finite(theta, what, "theta")
    return PolicyAnnouncement(
        policy_id=_need_name(meta, "policy_id", what),
        theta=theta,
        param_names=names,
        testbed=_need_name(meta, "testbed", what),
        iteration=_need_int(meta, "iteration", what),
        trials_wanted=_need_int(meta, "trials_wanted", what, lo=0, hi=10**9),
        trials_received=_need_int(meta, "trials_received", what, lo=0, hi=10**9),
        request_seq=_need_int(meta, "request_seq", what),
    )


def decode_policy(msg_or_wire, testbed: str | None = None, n_params: int | None = None,
                  limits: WireLimits = DEFAULT_LIMITS) -> PolicyAnnouncement:
    """Decode a policy message and check it is for ``testbed`` with ``n_params`` parameters.

    Raises
    ------
    WireError
    """
    if isinstance(msg_or_wire, (bytes, bytearray, memoryview)):
        msg_or_wire = deserialize(msg_or_wire, TOPIC_TYPES[POLICY_TOPIC])
    wa = msg_or_wire if isinstance(msg_or_wire, WireArray) else from_multi_array(msg_or_wire)
    p = parse_policy(wa, limits)
    if testbed is not None and p.testbed != testbed:
        raise WireError("testbed", f"policy {p.policy_id!r}: testbed {p.testbed!r}, this simulator runs {testbed!r}")
    if n_params is not None and p.theta.size != n_params:
        raise WireError("layout", f"policy {p.policy_id!r}: {p.theta.size} parameters, the {testbed or ''} policy has {n_params}")
    return p


# --------------------------------------------------------------------------------------
# Progress message (diagnostic_msgs/DiagnosticArray)
# --------------------------------------------------------------------------------------

#: name of the learner's DiagnosticStatus
PROGRESS_NAME = "isps/learner"


def _format_value(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))  # shortest repr: round-trips exactly
    return str(v)


def _parse_value(text: str):
    if text in ("true", "false"):
        return text == "true"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def encode_progress(values: Mapping[str, Any], testbed: str, message: str = "", level: int = 0,
                    stamp: tuple[int, int] | None = None):
    """A ``diagnostic_msgs/msg/DiagnosticArray`` with the learner's progress.

    Parameters
    ----------
    values : mapping
        E.g. ``iteration``, ``trials``, ``policy_id``, ``mean_return``, ``u_hat``,
        ``ess``; numbers are written with ``repr`` (exact round trip).
    testbed : str
        Goes into ``hardware_id`` and the ``testbed`` key.
    message : str
        One human-readable line.
    level : int
        DiagnosticStatus level (0 OK, 1 WARN, 2 ERROR, 3 STALE).
    stamp : (sec, nanosec) or None
        Header stamp (the node passes its clock's time).
    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    arr = DiagnosticArray()
    if stamp is not None:
        arr.header.stamp.sec, arr.header.stamp.nanosec = int(stamp[0]), int(stamp[1])
    kv = [KeyValue(key="format", value=PROGRESS_FORMAT), KeyValue(key="testbed", value=testbed)]
    kv += [KeyValue(key=str(k), value=_format_value(v)) for k, v in values.items() if k not in ("format", "testbed")]
    status = DiagnosticStatus(level=bytes([int(level)]), name=PROGRESS_NAME, message=message,
                              hardware_id=testbed, values=kv)
    arr.status = [status]
    return arr


def decode_progress(msg) -> dict[str, Any]:
    """The key/values of a progress message (numbers parsed back), plus ``message`` and ``level``.

    Raises
    ------
    WireError
        ``format`` / ``metadata`` if it is not a progress message of this protocol.
    """
    if isinstance(msg, (bytes, bytearray, memoryview)):
        msg = deserialize(msg, TOPIC_TYPES[PROGRESS_TOPIC])
    for st in msg.status:
        if st.name != PROGRESS_NAME:
            continue
        out: dict[str, Any] = {}
        for kv in st.values:
            out[kv.key] = kv.value if kv.key in ("format", "testbed", "policy_id") else _parse_value(kv.value)
        if out.get("format") != PROGRESS_FORMAT:
            raise WireError("format", f"progress: format {out.get('format')!r}, expected {PROGRESS_FORMAT!r}")
        out["message"] = st.message
        lvl = st.level
        out["level"] = lvl[0] if isinstance(lvl, (bytes, bytearray)) else int(lvl)
        return out
    raise WireError("metadata", f"progress: no DiagnosticStatus named {PROGRESS_NAME!r}")


# --------------------------------------------------------------------------------------
# Refused message (std_msgs/UInt8MultiArray)
# --------------------------------------------------------------------------------------


@dataclass
class Refused:
    """A refused message: its raw CDR bytes and why.

    Attributes
    ----------
    raw : bytes
        The serialized message exactly as received.
    topic, type_name : str
        Where it came from and its ROS type.
    kind, reason : str
        The WireError kind and text.
    sender : str
        The sender's name when it could be read, else ``""``.
    raw_bytes : int
        Length of the message as received (``raw`` may be cut in a record).
    """

    raw: bytes
    topic: str
    type_name: str
    kind: str
    reason: str
    sender: str = ""
    raw_bytes: int | None = None

    def __post_init__(self):
        if self.raw_bytes is None:
            self.raw_bytes = len(self.raw)

    def message(self):
        """The refused message deserialized (may itself raise WireError ``decode``)."""
        return deserialize(self.raw, self.type_name)


def refused_to_wire(r: Refused, limits: WireLimits = DEFAULT_LIMITS) -> WireArray:
    """Encode a refusal: data = raw bytes, metadata in labels.

    The bytes are cut at ``limits.max_bytes``, and at ``limits.max_refused_too_large``
    for a ``too_large`` refusal (``raw_bytes`` keeps the original length).
    """
    cut = limits.max_refused_too_large if r.kind == "too_large" else limits.max_bytes
    raw = bytes(r.raw)[:cut]
    meta = [("format", REFUSED_FORMAT), ("topic", r.topic), ("type", r.type_name), ("kind", r.kind),
            ("sender", r.sender), ("raw_bytes", int(r.raw_bytes)), ("reason", r.reason[: limits.max_label - 8])]
    return WireArray([("raw", len(raw), len(raw))] + _meta_dims(meta), 0, np.frombuffer(raw, dtype=np.uint8))


def refused_to_msg(r: Refused, limits: WireLimits = DEFAULT_LIMITS):
    """A ``std_msgs/msg/UInt8MultiArray`` refusal record."""
    return to_uint8_multi_array(refused_to_wire(r, limits))


def refused_from_error(raw: bytes, err: WireError, topic: str = TRIAL_TOPIC, sender: str = "") -> Refused:
    """The refusal record of a message refused with ``err``."""
    return Refused(bytes(raw), topic, TOPIC_TYPES.get(topic, ""), err.kind, str(err), sender)


def decode_refused(msg) -> Refused:
    """Read a refusal record back.

    Raises
    ------
    WireError
    """
    if isinstance(msg, (bytes, bytearray, memoryview)):
        msg = deserialize(msg, TOPIC_TYPES[REFUSED_TOPIC])
    wa = msg if isinstance(msg, WireArray) else from_multi_array(msg, np.uint8)
    if not wa.dims:
        raise WireError("layout", "refused: no layout dimensions")
    meta = _parse_meta(wa.dims[1:], "refused")
    _check_format(meta, REFUSED_FORMAT, "refused")
    if wa.dims[0][1] != wa.data.size:
        raise WireError("layout", f"refused: dim[0] size {wa.dims[0][1]} but {wa.data.size} bytes")
    raw = wa.data.tobytes()
    n = meta.get("raw_bytes", "")
    return Refused(raw, meta.get("topic", ""), meta.get("type", ""), meta.get("kind", ""),
                   meta.get("reason", ""), meta.get("sender", ""), int(n) if n.isdigit() else len(raw))


# --------------------------------------------------------------------------------------
# Acknowledgement message (diagnostic_msgs/DiagnosticArray)
# --------------------------------------------------------------------------------------

#: name of the DiagnosticStatus of an acknowledgement
ACK_NAME = "isps/ack"
#: verdicts: durable in the bag now; already in the bag (a resend); refused (``refused:<kind>``)
ACK_ACCEPTED = "accepted"
ACK_RECORDED = "already_recorded"
ACK_REFUSED_PREFIX = "refused:"


def ack_verdict_ok(verdict: str) -> bool:
    """True for a verdict meaning "durable in the learner's bag" (accepted or already recorded)."""
    return verdict in (ACK_ACCEPTED, ACK_RECORDED)


def message_digest(raw_or_msg) -> str:
    """16 hex digits (BLAKE2b, 8 bytes) of a trial message's content: ties an acknowledgement to it.

    The content is the layout (every dimension's label, size and stride), ``data_offset``
    and the float64 data, not the CDR bytes: rclpy leaves the alignment padding of a
    serialized message uninitialised, so two serializations of one message -- the
    simulator's when it keeps a trial, the one published -- can differ in their padding.
    ``raw_or_msg`` is a ``Float64MultiArray`` or its CDR bytes; bytes that do not
    deserialize as one are hashed as they are (their verdict is a refusal anyway).
    """
    import hashlib

    msg = raw_or_msg
    if isinstance(raw_or_msg, (bytes, bytearray, memoryview)):
        try:
            msg = deserialize(bytes(raw_or_msg), TOPIC_TYPES[TRIAL_TOPIC])
        except Exception:  # noqa: BLE001 - not a trial message: its bytes are all there is
            return hashlib.blake2b(bytes(raw_or_msg), digest_size=8).hexdigest()
    h = hashlib.blake2b(digest_size=8)
    for d in msg.layout.dim:
        h.update(d.label.encode() + b"\0" + int(d.size).to_bytes(4, "little") + int(d.stride).to_bytes(4, "little"))
    h.update(int(msg.layout.data_offset).to_bytes(4, "little"))
    h.update(np.asarray(msg.data, dtype="<f8").tobytes())
    return h.hexdigest()


_DIGEST_RE = re.compile(r"^[0-9a-f]{16}$")


def encode_ack(verdicts: Sequence[tuple], testbed: str, stamp: tuple[int, int] | None = None):
    """A ``/isps/ack`` message: the learner's verdict on each listed trial id.

    Parameters
    ----------
    verdicts : sequence of (trial_id, verdict) or (trial_id, verdict, digest)
        ``verdict`` is :data:`ACK_ACCEPTED`, :data:`ACK_RECORDED` or ``"refused:<kind>"``
        (a kind of :data:`REFUSAL_KINDS`); ``digest`` is :func:`message_digest` of the
        bytes the learner received for that id (empty: unknown).
    testbed : str
    stamp : (sec, nanosec) or None
    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    arr = DiagnosticArray()
    if stamp is not None:
        arr.header.stamp.sec, arr.header.stamp.nanosec = int(stamp[0]), int(stamp[1])
    kv = [KeyValue(key="format", value=ACK_FORMAT), KeyValue(key="testbed", value=testbed)]
    for v in verdicts:
        tid, verdict = v[0], v[1]
        digest = v[2] if len(v) > 2 else ""
        kv.append(KeyValue(key=str(tid), value=f"{verdict} {digest}" if digest else str(verdict)))
    arr.status = [DiagnosticStatus(level=bytes([0]), name=ACK_NAME, message=f"{len(verdicts)} trials",
                                   hardware_id=testbed, values=kv)]
    return arr


def decode_ack(msg, limits: WireLimits = DEFAULT_LIMITS) -> list[tuple[str, str, str]]:
    """The (trial_id, verdict, digest) triples of a ``/isps/ack`` message (object or CDR bytes).

    ``digest`` is ``""`` when the learner sent none.

    Raises
    ------
    WireError
        ``decode`` (not a DiagnosticArray), ``too_large`` (more than
        ``limits.max_dims * 1024`` entries), ``metadata`` (no ``isps/ack`` status, a
        malformed trial id, verdict or digest), ``format`` (another protocol version).
    """
    if isinstance(msg, (bytes, bytearray, memoryview)):
        msg = deserialize(msg, TOPIC_TYPES[ACK_TOPIC])
    for st in msg.status:
        if st.name != ACK_NAME:
            continue
        values = list(st.values)
        if len(values) > limits.max_dims * 1024 + 2:
            raise WireError("too_large", f"ack: {len(values)} entries, limit {limits.max_dims * 1024 + 2}")
        if not values or values[0].key != "format" or values[0].value != ACK_FORMAT:
            got = values[0].value if values and values[0].key == "format" else None
            raise WireError("format", f"ack: format {str(got)[:60]!r}, expected {ACK_FORMAT!r}")
        out = []
        for kv in values[1:]:
            if kv.key == "testbed":
                continue
            if not _TRIAL_ID_RE.match(kv.key):
                raise WireError("metadata", f"ack: {kv.key[:60]!r} is not a trial id")
            verdict, _, digest = kv.value.partition(" ")
            if not (ack_verdict_ok(verdict) or (verdict.startswith(ACK_REFUSED_PREFIX)
                                                and verdict[len(ACK_REFUSED_PREFIX):] in REFUSAL_KINDS)):
                raise WireError("metadata", f"ack: verdict {verdict[:60]!r} for {kv.key} is unknown")
            if digest and not _DIGEST_RE.match(digest):
                raise WireError("metadata", f"ack: digest {digest[:60]!r} for {kv.key} is not 16 hex digits")
            out.append((kv.key, verdict, digest))
        return out
    raise WireError("metadata", f"ack: no DiagnosticStatus named {ACK_NAME!r}")


def trial_id_of(raw_or_msg) -> str:
    """Best-effort trial id of a (possibly invalid) trial message, ``""`` if none is readable.

    Used to tell a simulator its trial was refused; never raises.
    """
    try:
        if isinstance(raw_or_msg, (bytes, bytearray, memoryview)):
            raw_or_msg = deserialize(raw_or_msg, TOPIC_TYPES[TRIAL_TOPIC])
        for d in raw_or_msg.layout.dim:
            if d.label.startswith("trial_id="):
                t = d.label[len("trial_id="):]
                return t if _TRIAL_ID_RE.match(t) else ""
    except Exception:  # noqa: BLE001 - a helper for replies must never raise
        pass
    return ""


def sender_of(raw_or_msg) -> str:
    """Best-effort sender name of a (possibly invalid) trial message, for log lines; ``""`` if unknown."""
    try:
        if isinstance(raw_or_msg, (bytes, bytearray, memoryview)):
            raw_or_msg = deserialize(raw_or_msg, TOPIC_TYPES[TRIAL_TOPIC])
        for d in raw_or_msg.layout.dim:
            if d.label.startswith("sender="):
                return d.label[len("sender="):][:128]
    except Exception:  # noqa: BLE001 - a log helper must never raise
        pass
    return ""


__all__ = [
    "TRIAL_TOPIC", "POLICY_TOPIC", "PROGRESS_TOPIC", "REFUSED_TOPIC", "TOPIC_TYPES", "TOPIC_QOS",
    "TRIAL_FORMAT", "POLICY_FORMAT", "PROGRESS_FORMAT", "REFUSED_FORMAT", "REFUSAL_KINDS",
    "WireError", "WireLimits", "DEFAULT_LIMITS", "WireArray",
    "from_multi_array", "to_float64_multi_array", "to_uint8_multi_array", "message_class",
    "serialize", "deserialize", "qos_profile",
    "trial_columns", "make_trial_id", "TrialFields", "trial_to_wire", "trial_to_msg", "parse_trial",
    "TrialValidator", "check_log_probs", "decode_trial", "check_message_size", "check_new", "add_trial", "duplicate_error",
    "PolicyAnnouncement", "policy_to_wire", "policy_to_msg", "parse_policy", "decode_policy",
    "encode_progress", "decode_progress", "PROGRESS_NAME",
    "Refused", "refused_to_wire", "refused_to_msg", "refused_from_error", "decode_refused", "sender_of",
    "ACK_TOPIC", "ACK_FORMAT", "ACK_NAME", "ACK_ACCEPTED", "ACK_RECORDED", "ACK_REFUSED_PREFIX", "RECORDED_TOPICS",
    "ack_verdict_ok", "encode_ack", "decode_ack", "trial_id_of", "message_digest",
]
