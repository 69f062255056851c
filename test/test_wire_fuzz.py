"""Issue 13.5: property-based fuzzing of every decoder in isps_ros/wire.py (hypothesis).

Each generated message must be either accepted or refused with a ``WireError`` whose
``kind`` is one of ``wire.REFUSAL_KINDS``; no other exception may escape.  Where a
mutation has a known answer (a NaN anywhere in an otherwise valid trial, a wrong
length), the kind is checked too.  The generators start from valid messages and
mutate them (structure, metadata, numbers, CDR bytes), plus raw random bytes.

Derandomised (same examples every run, as the project's seeding rule asks) and without a
hypothesis database; ``FUZZ_EXAMPLES`` examples in total (>= 10,000).
"""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from isps_ros import wire
from isps_ros.episodes import EpisodeSource

#: examples per test; the total is asserted >= 10,000 by test_fuzz_total
EXAMPLES = {"trial_struct": 3000, "trial_values": 1500, "trial_bytes": 1500, "policy": 1500,
            "policy_bytes": 700, "progress": 700, "ack": 700, "refused": 700}
RAN: dict[str, int] = {}


def fuzz_settings(name):
    return settings(max_examples=EXAMPLES[name], deadline=None, derandomize=True, database=None,
                    suppress_health_check=list(HealthCheck), print_blob=False)


# ------------------------------------------------------------------ valid starting points
SRC = EpisodeSource("lqr", "sim_lqr", 3)
POLICY = wire.PolicyAnnouncement("p0003", np.array([0.5, -0.25]), ["K1", "K2"], "lqr", 2, 5, 1, 7)
SRC.on_policy(POLICY)
TRIALS = SRC.run_episodes(3)
VALID_WA = [wire.trial_to_wire(t, "sim_lqr", SRC.testbed.state_names, SRC.testbed.action_names,
                               SRC.testbed.policy.param_names) for t in TRIALS]
VALID_RAW = [wire.serialize(wire.to_float64_multi_array(w)) for w in VALID_WA]
POLICY_WA = wire.policy_to_wire(POLICY)


def make_validator():
    return wire.TrialValidator("lqr", SRC.testbed.state_names, SRC.testbed.action_names,
                               known_policies={"p0003": POLICY.theta}, policy=SRC.testbed.policy)


VALIDATOR = make_validator()


def outcome(fn, *args, **kw):
    """'ok' or the refusal kind; anything else than a WireError fails the test."""
    try:
        fn(*args, **kw)
    except wire.WireError as err:
        assert err.kind in wire.REFUSAL_KINDS
        assert str(err).startswith(err.kind + ": ") and "\n" not in str(err)
        return err.kind
    return "ok"


def count(name):
    RAN[name] = RAN.get(name, 0) + 1


def copy_wa(wa):
    return wire.WireArray(list(wa.dims), wa.data_offset, wa.data.copy())


# ------------------------------------------------------------------ strategies
NAMES = st.text(alphabet=st.sampled_from("abcKp0123456789_.:-/=, \x00é"), min_size=0, max_size=12)
INTS = st.one_of(st.integers(0, 40), st.sampled_from([2**31 - 1, 2**32 - 1, 10**9, 4097, 257, 100001]))
KEYS = ["format", "trial_id", "policy_id", "testbed", "sender", "seed", "T", "L", "theta_names"]
VALUES = st.one_of(NAMES, st.integers(-5, 10**12).map(str), st.sampled_from(
    ["isps_trial/1", "isps_trial/2", "lqr", "cartpole", "p0003", "p9999", "sim_lqr/p0003/0",
     "sim_lqr/p0003/01", "evil/p0003/0", "K1,K2", "K1,K1", "", "nan", "-1", "999999999999"]))

dim_edit = st.one_of(
    st.tuples(st.just("label"), st.integers(0, 12), NAMES),
    st.tuples(st.just("size"), st.integers(0, 12), INTS),
    st.tuples(st.just("stride"), st.integers(0, 12), INTS),
    st.tuples(st.just("meta"), st.sampled_from(KEYS), VALUES),
    st.tuples(st.just("drop"), st.integers(0, 12), st.none()),
    st.tuples(st.just("dup"), st.integers(0, 12), st.none()),
    st.tuples(st.just("swap"), st.integers(0, 12), st.integers(0, 12)),
    st.tuples(st.just("offset"), st.none(), INTS),
    st.tuples(st.just("truncate"), st.none(), st.integers(1, 60)),
    st.tuples(st.just("extend"), st.none(), st.integers(1, 60)),
    st.tuples(st.just("columns"), st.none(), st.lists(st.sampled_from(["s:x", "a:u", "r", "logp", "s:y", "x", "r"]),
                                                      max_size=6)),
)


def apply_edit(wa, edit):
    kind, where, value = edit
    dims = wa.dims
    if kind in ("label", "size", "stride", "drop", "dup", "swap") and not dims:
        return
    if kind in ("label", "size", "stride", "drop", "dup", "swap"):
        i = where % len(dims)
    if kind == "label":
        dims[i] = (value, dims[i][1], dims[i][2])
    elif kind == "size":
        dims[i] = (dims[i][0], value, dims[i][2])
    elif kind == "stride":
        dims[i] = (dims[i][0], dims[i][1], value)
    elif kind == "meta":
        for j, (label, s, t) in enumerate(dims):
            if label.startswith(where + "="):
                dims[j] = (f"{where}={value}", s, t)
    elif kind == "drop":
        del dims[i]
    elif kind == "dup":
        dims.insert(i, dims[i])
    elif kind == "swap":
        j = value % len(dims)
        dims[i], dims[j] = dims[j], dims[i]
    elif kind == "offset":
        wa.data_offset = value
    elif kind == "truncate":
        wa.data = wa.data[: max(0, wa.data.size - value)]
    elif kind == "extend":
        wa.data = np.concatenate([wa.data, np.zeros(value)])
    elif kind == "columns" and len(dims) > 1:
        dims[1] = (",".join(value), dims[1][1], dims[1][2])


FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                   st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324, float("nan"), float("inf")]))


# ------------------------------------------------------------------ trials
@fuzz_settings("trial_struct")
@given(which=st.integers(0, 2), edits=st.lists(dim_edit, min_size=1, max_size=4))
def test_trial_structure_mutations_are_accepted_or_refused_by_kind(which, edits):
    wa = copy_wa(VALID_WA[which])
    for e in edits:
        apply_edit(wa, e)
    count("trial_struct")
    k1 = outcome(wire.decode_trial, wa)  # structure only (bag replay)
    k2 = outcome(wire.decode_trial, wa, VALIDATOR)  # the learner's full check
    if k1 != "ok":
        assert k2 == k1  # the semantic checks come after the structural ones
    if k2 == "ok":  # accepted: then it is a faithful trial of the known policy
        t = wire.decode_trial(wa, VALIDATOR)
        assert np.array_equal(t.theta, POLICY.theta) and t.testbed == "lqr"


@fuzz_settings("trial_values")
@given(which=st.integers(0, 2), pos=st.integers(0, 10**6), value=FLOATS)
def test_trial_number_mutations_have_the_known_kind(which, pos, value):
    wa = copy_wa(VALID_WA[which])
    i = pos % wa.data.size
    old = wa.data[i]
    wa.data[i] = value
    count("trial_values")
    kind = outcome(wire.decode_trial, wa, VALIDATOR)
    if not math.isfinite(value):
        assert kind == "non_finite"
    elif np.float64(value).tobytes() == np.float64(old).tobytes():
        assert kind == "ok"
    elif i < wa.data_offset:
        assert kind == "theta_mismatch"
    else:  # a table cell: state/action/logp change log pi, padding must stay 0, rewards are free
        assert kind in ("ok", "logp_mismatch", "padding")


@fuzz_settings("trial_bytes")
@given(which=st.integers(0, 2), flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(1, 255)), max_size=4),
       cut=st.one_of(st.none(), st.integers(0, 10**6)), junk=st.binary(max_size=64))
def test_trial_cdr_byte_mutations_are_accepted_or_refused_by_kind(which, flips, cut, junk):
    raw = bytearray(VALID_RAW[which])
    for pos, x in flips:
        raw[pos % len(raw)] ^= x
    if cut is not None:
        raw = raw[: cut % (len(raw) + 1)]
    raw = bytes(raw) + junk if cut is not None else bytes(raw)
    count("trial_bytes")
    kind = outcome(wire.decode_trial, raw, VALIDATOR)
    if not flips and cut is None:
        assert kind == "ok"
    outcome(wire.decode_trial, raw, None, wire.WireLimits(max_message_bytes=len(VALID_RAW[which]) - 1))
    assert wire.sender_of(raw) is not None and wire.trial_id_of(raw) is not None  # helpers never raise


# ------------------------------------------------------------------ policies
policy_edit = st.one_of(
    dim_edit,
    st.tuples(st.just("meta"), st.sampled_from(["format", "policy_id", "testbed", "iteration", "trials_wanted",
                                                 "trials_received", "request_seq"]), VALUES),
)


@fuzz_settings("policy")
@given(edits=st.lists(policy_edit, max_size=4), values=st.lists(FLOATS, max_size=3))
def test_policy_mutations_are_accepted_or_refused_by_kind(edits, values):
    wa = copy_wa(POLICY_WA)
    for e in edits:
        apply_edit(wa, e)
    for i, v in enumerate(values):
        if wa.data.size:
            wa.data[i % wa.data.size] = v
    count("policy")
    kind = outcome(wire.decode_policy, wa, "lqr", 2)
    outcome(wire.decode_policy, wa)
    if not edits and not np.all(np.isfinite(wa.data)):
        assert kind == "non_finite"
    if kind == "ok":
        p = wire.decode_policy(wa, "lqr", 2)
        assert p.theta.shape == (2,) and np.all(np.isfinite(p.theta))


@fuzz_settings("policy_bytes")
@given(data=st.one_of(st.binary(max_size=300), st.builds(
    lambda flips: bytes(b ^ (x if i in flips else 0) for i, (b, x) in enumerate(
        zip(wire.serialize(wire.policy_to_msg(POLICY)), [flips.get(i, 0) for i in range(10**4)]))),
    st.dictionaries(st.integers(0, 200), st.integers(1, 255), max_size=3))))
def test_policy_bytes_are_accepted_or_refused_by_kind(data):
    count("policy_bytes")
    outcome(wire.decode_policy, data, "lqr", 2)


# ------------------------------------------------------------------ progress, ack, refused
kv_pairs = st.lists(st.tuples(st.one_of(NAMES, st.sampled_from(["format", "testbed", "sim_lqr/p0003/0", "iteration"])),
                              st.one_of(VALUES, st.sampled_from(["isps_progress/1", "isps_ack/1", "accepted",
                                                                 "already_recorded", "refused:duplicate",
                                                                 "refused:nope", "accepted 0123456789abcdef",
                                                                 "accepted xyz"]))), max_size=8)


def diag(name, pairs, level):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    arr = DiagnosticArray()
    arr.status = [DiagnosticStatus(level=bytes([level]), name=name, message="m", hardware_id="lqr",
                                   values=[KeyValue(key=k, value=v) for k, v in pairs])]
    return arr


@fuzz_settings("progress")
@given(name=st.sampled_from([wire.PROGRESS_NAME, wire.ACK_NAME, "other"]), pairs=kv_pairs,
       level=st.integers(0, 255), as_bytes=st.booleans())
def test_progress_messages_are_accepted_or_refused_by_kind(name, pairs, level, as_bytes):
    msg = diag(name, pairs, level)
    count("progress")
    kind = outcome(wire.decode_progress, wire.serialize(msg) if as_bytes else msg)
    if name != wire.PROGRESS_NAME:
        assert kind == "metadata"


@fuzz_settings("ack")
@given(name=st.sampled_from([wire.ACK_NAME, wire.PROGRESS_NAME]), head=st.booleans(), pairs=kv_pairs,
       junk=st.one_of(st.none(), st.binary(max_size=80)))
def test_ack_messages_are_accepted_or_refused_by_kind(name, head, pairs, junk):
    if head:
        pairs = [("format", wire.ACK_FORMAT)] + pairs
    msg = diag(name, pairs, 0)
    count("ack")
    kind = outcome(wire.decode_ack, msg if junk is None else junk)
    if kind == "ok":
        for tid, verdict, digest in wire.decode_ack(msg):
            assert wire.make_trial_id(*tid.split("/")[:2], int(tid.split("/")[2])) == tid
            assert wire.ack_verdict_ok(verdict) or verdict[len("refused:"):] in wire.REFUSAL_KINDS
    elif junk is None and not head:
        assert kind in ("metadata", "format")


@fuzz_settings("refused")
@given(edits=st.lists(dim_edit, max_size=3), raw=st.binary(max_size=200), as_bytes=st.booleans())
def test_refused_messages_are_accepted_or_refused_by_kind(edits, raw, as_bytes):
    err = wire.WireError("layout", "x")
    wa = wire.refused_to_wire(wire.refused_from_error(raw, err, sender="s"))
    for e in edits:
        apply_edit(wa, e)
    wa.data = wa.data.astype(np.uint8)
    count("refused")
    if as_bytes:
        try:
            data = wire.serialize(wire.to_uint8_multi_array(wa))
        except Exception:  # noqa: BLE001 - a mutation rclpy cannot even build (e.g. size >= 2**32)
            return
        outcome(wire.decode_refused, data)
    else:
        kind = outcome(wire.decode_refused, wa)
        if not edits:
            assert kind == "ok" and wire.decode_refused(wa).raw == raw


def test_fuzz_total():
    """Runs last in this module: at least 10,000 generated messages in all."""
    if set(RAN) != set(EXAMPLES):
        pytest.skip("only part of the fuzz tests ran")
    assert sum(RAN.values()) >= 10_000, RAN


def test_overflowing_log_pi_is_refused_not_accepted():
    """Found by the fuzzer: a huge but finite state made the learner's log pi -inf and the tolerance
    atol + rtol * |log pi| infinite, so the check passed and a trial of probability 0 was accepted."""
    wa = copy_wa(VALID_WA[0])
    wa.data[wa.data_offset] = 8.579495971893842e153  # s:x at step 0
    with pytest.raises(wire.WireError, match="log pi is -inf") as exc:
        wire.decode_trial(wa, VALIDATOR)
    assert exc.value.kind == "logp_mismatch"
