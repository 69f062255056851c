"""Wire format: exact round trips, and one distinct refusal per kind of bad message.

No test here creates a node or touches DDS: serialization needs only the type support.
"""
import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from isps_ros import wire
from isps_ros.policies import LinearGaussianPolicy
from isps_ros.trial import Trial, TrialMemory
from isps_ros.wire import WireError

STATE_NAMES = ("x", "x_dot")
ACTION_NAMES = ("u",)
POLICY = LinearGaussianPolicy(state_dim=2)
THETA = np.array([0.3, -0.7, np.log(0.4)])


def make_trial(k=0, T=6, L=9, pid="p0", theta=THETA, seed=11, sender="sim_lqr"):
    rng = np.random.default_rng(k)
    states = rng.normal(size=(T, 2))
    actions, log_probs = POLICY.sample(theta, states, rng)
    rewards = -rng.random(L)
    rewards[T:] = -2.0
    return Trial(f"{sender}/{pid}/{k}", pid, theta, "lqr", states, actions, rewards, log_probs, seed=seed)


def encode(trial, sender="sim_lqr"):
    return wire.trial_to_wire(trial, sender, STATE_NAMES, ACTION_NAMES, POLICY.param_names)


def validator(**kw):
    args = dict(testbed="lqr", state_names=STATE_NAMES, action_names=ACTION_NAMES,
                known_policies={"p0": THETA}, policy=POLICY)
    args.update(kw)
    return wire.TrialValidator(**args)


def assert_bitwise_equal(a: Trial, b: Trial):
    for name in ("theta", "states", "actions", "rewards", "log_probs"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name
    assert (a.trial_id, a.policy_id, a.testbed, a.seed) == (b.trial_id, b.policy_id, b.testbed, b.seed)


# ----------------------------------------------------------------------------- round trips


def test_layout_is_as_documented():
    tr = make_trial(T=6, L=9)
    wa = encode(tr)
    assert wa.dims[0] == ("step", 9, 9 * 5)
    assert wa.dims[1] == ("s:x,s:x_dot,a:u,r,logp", 5, 5)
    assert wa.dims[2:] == [
        ("format=isps_trial/1", 0, 0), ("trial_id=sim_lqr/p0/0", 0, 0), ("policy_id=p0", 0, 0),
        ("testbed=lqr", 0, 0), ("sender=sim_lqr", 0, 0), ("seed=11", 0, 0), ("T=6", 0, 0), ("L=9", 0, 0),
        ("theta_names=k1,k2,log_sigma", 0, 0),
    ]
    assert wa.data_offset == 3 and wa.data.size == 3 + 9 * 5
    table = wa.data[3:].reshape(9, 5)
    assert np.array_equal(table[:6, 4], tr.log_probs) and np.all(table[6:, [0, 1, 2, 4]] == 0.0)


def test_round_trip_exact_with_awkward_floats():
    tr = make_trial()
    states = tr.states.copy()
    states[0] = [np.pi, -0.0]
    states[1] = [5e-324, 1.7976931348623157e308]
    tr = dataclasses.replace(tr, states=states, seed=None)
    back = wire.decode_trial(encode(tr))
    assert_bitwise_equal(tr, back)
    assert back.seed is None and np.signbit(back.states[0, 1])


def test_round_trip_through_cdr_serialization():
    tr = make_trial(T=9, L=9)
    msg = wire.trial_to_msg(tr, "sim_lqr", STATE_NAMES, ACTION_NAMES, POLICY.param_names)
    raw = wire.serialize(msg)
    assert isinstance(raw, bytes) and raw[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation
    back = validator()(raw)  # raw bytes, as from a raw subscription
    assert_bitwise_equal(tr, back)
    back2 = wire.decode_trial(wire.deserialize(raw, "std_msgs/msg/Float64MultiArray"))
    assert_bitwise_equal(tr, back2)


def test_columns_may_arrive_in_any_order():
    tr = make_trial()
    wa = encode(tr)
    C = 5
    perm = [3, 4, 2, 1, 0]
    names = wa.dims[1][0].split(",")
    table = wa.data[3:].reshape(-1, C)[:, perm]
    wa.dims[1] = (",".join(names[i] for i in perm), C, C)
    wa.data = np.concatenate([wa.data[:3], table.ravel()])
    assert_bitwise_equal(tr, validator().validate(wire.parse_trial(wa)))


def test_parsing_does_not_import_rclpy():
    code = (
        "import sys, numpy as np\n"
        "from isps_ros import wire\n"
        "from isps_ros.trial import Trial\n"
        "t = Trial('s/p/0', 'p', np.ones(2), 'lqr', np.zeros((2, 1)), np.zeros((2, 1)), np.zeros(3), np.zeros(2))\n"
        "wire.parse_trial(wire.trial_to_wire(t, 's'))\n"
        "assert 'rclpy' not in sys.modules, 'rclpy imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# ----------------------------------------------------------------------------- refusals


def _mutate(mutation):
    """A trial WireArray with one defect, and the kwargs of the validator that sees it."""
    wa = encode(make_trial())
    vkw = {}
    meta_index = {lab.split("=", 1)[0]: i for i, (lab, _, _) in enumerate(wa.dims) if "=" in lab}

    def set_meta(key, value):
        wa.dims[meta_index[key]] = (f"{key}={value}", 0, 0)

    if mutation == "short_data":
        wa.data = wa.data[:-1]
    elif mutation == "bad_stride":
        wa.dims[0] = ("step", 9, 44)
    elif mutation == "L_disagrees":
        set_meta("L", 8)
    elif mutation == "nan":
        wa.data = wa.data.copy()
        wa.data[10] = np.nan
    elif mutation == "inf_theta":
        wa.data = wa.data.copy()
        wa.data[0] = np.inf
    elif mutation == "too_many_steps":
        vkw["limits"] = wire.WireLimits(max_steps=5)
    elif mutation == "too_many_dims":
        wa.dims += [(f"x{i}=1", 0, 0) for i in range(100)]
    elif mutation == "unknown_policy":
        vkw["known_policies"] = {"p1": THETA}
    elif mutation == "wrong_testbed":
        vkw["testbed"] = "cartpole"
    elif mutation == "logp":
        wa.data = wa.data.copy()
        wa.data[3 + 2 * 5 + 4] += 1e-3  # step 2, logp column
    elif mutation == "theta":
        vkw["known_policies"] = {"p0": THETA + [0.0, 0.0, 1e-12]}
    elif mutation == "unknown_column":
        vkw["state_names"] = ("x", "theta")
    elif mutation == "trial_id":
        set_meta("trial_id", "other_sim/p0/0")
    elif mutation == "padding":
        wa.data = wa.data.copy()
        wa.data[3 + 7 * 5 + 0] = 0.5  # step 7 >= T=6, state column
    elif mutation == "format":
        set_meta("format", "isps_trial/2")
    elif mutation == "missing_key":
        del wa.dims[meta_index["policy_id"]]
    return wa, vkw


REFUSALS = [
    ("short_data", "layout", "data has 47 values"),
    ("bad_stride", "layout", "strides"),
    ("L_disagrees", "layout", "L=8 in metadata"),
    ("nan", "non_finite", "the table has a non-finite value"),
    ("inf_theta", "non_finite", "theta has a non-finite value"),
    ("too_many_steps", "too_large", "9 steps, limit 5"),
    ("too_many_dims", "too_large", "layout dimensions, limit"),
    ("unknown_policy", "unknown_policy", "policy id 'p0' was never published"),
    ("wrong_testbed", "testbed", "testbed 'lqr', this learner runs 'cartpole'"),
    ("logp", "logp_mismatch", "step 2 sender log pi"),
    ("theta", "theta_mismatch", "differs from published"),
    ("unknown_column", "columns", "unknown columns ['s:x_dot']"),
    ("trial_id", "bad_trial_id", "trial id must be 'sim_lqr/p0/<k>'"),
    ("padding", "padding", "step 7 >= T=6 has s:x=0.5"),
    ("format", "format", "format 'isps_trial/2'"),
    ("missing_key", "metadata", "'policy_id' is missing"),
]


@pytest.mark.parametrize("mutation, kind, text", REFUSALS, ids=[r[0] for r in REFUSALS])
def test_each_defect_is_refused_with_its_reason(mutation, kind, text):
    wa, vkw = _mutate(mutation)
    v = validator(**vkw)
    with pytest.raises(WireError) as exc:
        wire.decode_trial(wa, v)
    assert exc.value.kind == kind
    assert text in str(exc.value)
    assert "\n" not in str(exc.value)


def test_unmutated_message_passes_every_check():
    wa, vkw = _mutate("none")
    wire.decode_trial(wa, validator(**vkw))


def test_refusal_messages_are_distinct():
    texts = []
    for mutation, _, _ in REFUSALS:
        wa, vkw = _mutate(mutation)
        with pytest.raises(WireError) as exc:
            wire.decode_trial(wa, validator(**vkw))
        texts.append(str(exc.value))
    assert len(set(texts)) == len(texts)


def test_logp_tolerance_is_respected():
    wa, _ = _mutate("none")
    wa.data = wa.data.copy()
    wa.data[3 + 2 * 5 + 4] += 1e-9
    wire.decode_trial(wa, validator(logp_atol=1e-6))
    with pytest.raises(WireError, match="logp_mismatch"):
        wire.decode_trial(wa, validator(logp_atol=1e-12, logp_rtol=0.0))


def test_garbage_bytes_are_a_decode_refusal():
    with pytest.raises(WireError) as exc:
        wire.decode_trial(b"\x00\x01\x00\x00\xff\xff\xff\xff")
    assert exc.value.kind == "decode"


def test_duplicates_and_memory_refusals():
    mem = TrialMemory(testbed="lqr")
    tr = make_trial()
    wire.add_trial(mem, tr)
    with pytest.raises(WireError) as exc:
        wire.add_trial(mem, tr)
    assert exc.value.kind == "duplicate" and "already in memory" in str(exc.value)
    assert len(mem) == 1
    other = dataclasses.replace(make_trial(k=1), states=np.zeros((6, 3)))
    with pytest.raises(WireError) as exc:
        wire.add_trial(mem, other)
    assert exc.value.kind == "memory"


def test_old_policy_trials_are_still_accepted():
    theta1 = THETA + 0.1
    v = validator(known_policies={"p0": THETA, "p1": theta1})
    old = make_trial(k=3, pid="p0")
    assert v(wire.trial_to_msg(old, "sim_lqr", STATE_NAMES, ACTION_NAMES, POLICY.param_names)).policy_id == "p0"


def test_make_trial_id():
    assert wire.make_trial_id("sim_lqr", "p3", 7) == "sim_lqr/p3/7"
    with pytest.raises(ValueError):
        wire.make_trial_id("bad/sender", "p3", 7)


# ----------------------------------------------------------------------------- policy, progress, refused


def make_announcement(**kw):
    args = dict(policy_id="p4", theta=THETA, param_names=list(POLICY.param_names), testbed="lqr",
                iteration=4, trials_wanted=5, trials_received=2, request_seq=9)
    args.update(kw)
    return wire.PolicyAnnouncement(**args)


def test_policy_round_trip_through_cdr():
    p = make_announcement()
    msg = wire.policy_to_msg(p)
    assert msg.layout.dim[0].label == "k1,k2,log_sigma" and msg.layout.dim[0].size == 3
    assert [d.label for d in msg.layout.dim[1:]] == [
        "format=isps_policy/1", "policy_id=p4", "testbed=lqr", "iteration=4", "trials_wanted=5",
        "trials_received=2", "request_seq=9"]
    back = wire.decode_policy(wire.serialize(msg), testbed="lqr", n_params=3)
    assert back.theta.tobytes() == THETA.tobytes()
    assert dataclasses.replace(back, theta=None) == dataclasses.replace(p, theta=None)
    assert back.trials_missing == 3 and not back.enough
    assert make_announcement(trials_received=5).enough


def test_policy_refusals():
    wa = wire.policy_to_wire(make_announcement())
    with pytest.raises(WireError, match="testbed: policy 'p4': testbed 'lqr', this simulator runs 'acrobot'"):
        wire.decode_policy(wa, testbed="acrobot")
    with pytest.raises(WireError, match="layout"):
        wire.decode_policy(wa, n_params=4)
    bad = wire.WireArray(list(wa.dims), 0, np.array([1.0, np.nan, 2.0]))
    with pytest.raises(WireError, match="non_finite"):
        wire.decode_policy(bad)
    short = wire.WireArray(list(wa.dims), 0, wa.data[:2])
    with pytest.raises(WireError, match="layout"):
        wire.decode_policy(short)


def test_progress_round_trip_exact():
    values = {"iteration": 3, "trials": 17, "policy_id": "p3", "mean_return": -12.345678901234567,
              "u_hat": -11.0, "ess": 4.2e-3}
    msg = wire.encode_progress(values, "lqr", "iteration 3: moved", stamp=(12, 34))
    back = wire.decode_progress(wire.serialize(msg))
    for k, v in values.items():
        assert back[k] == v and type(back[k]) is type(v)
    assert back["testbed"] == "lqr" and back["message"] == "iteration 3: moved" and back["level"] == 0


def test_refused_round_trip_keeps_raw_bytes():
    raw = wire.serialize(wire.trial_to_msg(make_trial(), "sim_lqr", STATE_NAMES, ACTION_NAMES, POLICY.param_names))
    err = WireError("unknown_policy", "trial 'x': policy id 'p9' was never published")
    r = wire.refused_from_error(raw, err, sender=wire.sender_of(raw))
    back = wire.decode_refused(wire.serialize(wire.refused_to_msg(r)))
    assert back.raw == raw and back.kind == "unknown_policy" and back.sender == "sim_lqr"
    assert back.reason == str(err) and back.type_name == "std_msgs/msg/Float64MultiArray"
    assert_bitwise_equal(wire.decode_trial(back.message()), make_trial())


def test_qos_profiles():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    q = wire.qos_profile(wire.POLICY_TOPIC)
    assert (q.depth, q.reliability, q.durability) == (1, ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)
    q = wire.qos_profile(wire.TRIAL_TOPIC)
    assert q.reliability == ReliabilityPolicy.RELIABLE and q.depth >= 100


def test_message_digest_is_of_the_content_not_the_cdr_padding():
    # rclpy leaves the alignment padding of a serialized message uninitialised: a cartpole trial
    # kept by the simulator and the copy it published differed only there, every acknowledgement
    # was ignored and the outbox filled (demo stalled at 100 trials)
    from isps_ros.episodes import EpisodeSource
    from isps_ros.testbeds.pool import initial_policy_pool

    src = EpisodeSource("cartpole", "sim_cartpole", 1)
    theta = initial_policy_pool("cartpole", n=1)[0]
    src.on_policy(wire.PolicyAnnouncement("p0000", theta, list(src.testbed.policy.param_names), "cartpole", 1, 1, 0, 1))
    msg = src.to_msg(src.run_episodes(1)[0])
    raw = bytearray(wire.serialize(msg))
    label = msg.layout.dim[0].label.encode()
    at = bytes(raw).index(label + b"\0") + len(label) + 1  # first byte after the label's terminator
    pad = (-at) % 4
    assert pad, "the label needs padding for this test"
    raw[at:at + pad] = b"\xaa" * pad
    assert wire.message_digest(bytes(raw)) == wire.message_digest(msg) == wire.message_digest(wire.serialize(msg))
    raw[-1] ^= 0x01  # a data byte: another trial
    assert wire.message_digest(bytes(raw)) != wire.message_digest(msg)
