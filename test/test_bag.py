"""MCAP bags: read back by rosbags and by the mcap library, durable under kill -9, recoverable when cut.

No test here creates a node or touches DDS.
"""
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from isps_ros import bag, wire
from isps_ros.policies import LinearGaussianPolicy
from isps_ros.trial import Trial

STATE_NAMES = ("x", "x_dot")
ACTION_NAMES = ("u",)
POLICY = LinearGaussianPolicy(state_dim=2)
THETA = np.array([0.3, -0.7, np.log(0.4)])
REPO = Path(__file__).resolve().parents[1]


def make_trial(k, T=20, L=25):
    rng = np.random.default_rng(k)
    states = rng.normal(size=(T, 2))
    actions, log_probs = POLICY.sample(THETA, states, rng)
    return Trial(f"sim_lqr/p0/{k}", "p0", THETA, "lqr", states, actions, -rng.random(L), log_probs, seed=k)


def announcement(seq=1, received=0):
    return wire.PolicyAnnouncement("p0", THETA, list(POLICY.param_names), "lqr", 0, 8, received, seq)


def write_bag(path, n_trials=8):
    trials = [make_trial(k) for k in range(n_trials)]
    with bag.BagWriter(path, testbed="lqr") as b:
        b.write_policy(announcement())
        for tr in trials:
            b.write_trial(tr, "sim_lqr", STATE_NAMES, ACTION_NAMES, POLICY.param_names)
        b.write_progress({"iteration": 1, "trials": n_trials, "u_hat": -3.25, "ess": 7.5})
        raw = wire.serialize(wire.trial_to_msg(make_trial(99), "sim_x", STATE_NAMES, ACTION_NAMES, POLICY.param_names))
        b.write_refused(wire.refused_from_error(raw, wire.WireError("unknown_policy", "never published"), sender="sim_x"))
    return trials


def same_trial(a, b):
    return all(getattr(a, n).tobytes() == getattr(b, n).tobytes()
               for n in ("theta", "states", "actions", "rewards", "log_probs")) and a.trial_id == b.trial_id


def test_own_reader_reads_everything_back(tmp_path):
    path = tmp_path / "run.mcap"
    trials = write_bag(path)
    res = bag.read_bag(path)
    assert res.complete and res.n_recovered == len(trials) and not res.errors
    assert all(same_trial(a, b) for a, b in zip(trials, res.trials))
    assert res.testbed == "lqr" and len(res.policies) == 1 and res.policies[0].request_seq == 1
    assert res.progress[0]["u_hat"] == -3.25
    assert res.refused[0].kind == "unknown_policy" and wire.decode_trial(res.refused[0].raw).trial_id == "sim_lqr/p0/99"
    assert "complete bag, 8 trials" in res.message


def test_rosbags_reads_the_bag(tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import QosDurability, QosReliability

    path = tmp_path / "run.mcap"
    trials = write_bag(path)
    with AnyReader([path]) as reader:
        topics = {c.topic: c for c in reader.connections}
        assert set(topics) == set(wire.RECORDED_TOPICS)
        assert {t: c.msgtype for t, c in topics.items()} == {t: wire.TOPIC_TYPES[t] for t in wire.RECORDED_TOPICS}
        assert reader.message_count == 8 + 3
        assert topics[wire.TRIAL_TOPIC].msgcount == 8
        qos = topics[wire.POLICY_TOPIC].ext.offered_qos_profiles[0]
        assert (qos.reliability, qos.durability, qos.depth) == (QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, 1)
        assert topics[wire.TRIAL_TOPIC].ext.offered_qos_profiles[0].reliability == QosReliability.RELIABLE
        got = []
        for con, _, raw in reader.messages(connections=[topics[wire.TRIAL_TOPIC]]):
            msg = reader.deserialize(raw, con.msgtype)
            assert msg.layout.dim[0].label == "step"
            got.append(np.asarray(msg.data))
            assert wire.decode_trial(wire.from_multi_array(msg)).trial_id == trials[len(got) - 1].trial_id
        for tr, data in zip(trials, got):
            assert data.tobytes() == wire.trial_to_wire(tr, "sim_lqr", STATE_NAMES, ACTION_NAMES,
                                                        POLICY.param_names).data.tobytes()
        # rosbags computes the RIHS01 hash from our schema text: it must match the installed type's hash
        for type_name in set(wire.TOPIC_TYPES.values()):
            expected = bag.type_hash(type_name)
            if expected:
                assert reader.typestore.hash_rihs01(type_name) == expected


def test_mcap_library_reads_summary_and_schemas(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = tmp_path / "run.mcap"
    write_bag(path)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 11
        chans = {c.topic: c for c in summary.channels.values()}
        assert summary.statistics.channel_message_counts[chans[wire.TRIAL_TOPIC].id] == 8
        for topic, ch in chans.items():
            assert ch.message_encoding == "cdr"
            assert "reliability: reliable" in ch.metadata["offered_qos_profiles"]
            sc = summary.schemas[ch.schema_id]
            assert sc.encoding == "ros2msg" and sc.name == wire.TOPIC_TYPES[topic]
        assert "durability: transient_local" in chans[wire.POLICY_TOPIC].metadata["offered_qos_profiles"]
        fma = summary.schemas[chans[wire.TRIAL_TOPIC].schema_id].data.decode()
        assert "\n" + "=" * 80 + "\nMSG: std_msgs/MultiArrayLayout\n" in fma
        assert "\n" + "=" * 80 + "\nMSG: std_msgs/MultiArrayDimension\n" in fma
        n = sum(1 for _, _, _, m in reader.iter_decoded_messages(topics=[wire.TRIAL_TOPIC]) if m.layout.dim[0].label == "step")
        assert n == 8
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["isps"]["testbed"] == "lqr" and "serialized_metadata" in meta["rosbag2"]


def test_rosbag2_metadata_record_is_valid_bag_metadata(tmp_path):
    """The serialized_metadata record, saved as metadata.yaml, opens as a rosbag2 bag directory."""
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    d = tmp_path / "bagdir"
    d.mkdir()
    write_bag(d / "run.mcap")
    with open(d / "run.mcap", "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    (d / "metadata.yaml").write_text(meta["rosbag2"]["serialized_metadata"])
    with Reader(d) as r:
        assert r.message_count == 11
        assert {c.topic: c.msgcount for c in r.connections}[wire.TRIAL_TOPIC] == 8


def test_raw_bytes_are_recorded_verbatim(tmp_path):
    path = tmp_path / "raw.mcap"
    raw = wire.serialize(wire.trial_to_msg(make_trial(0), "sim_lqr", STATE_NAMES, ACTION_NAMES, POLICY.param_names))
    with bag.BagWriter(path, testbed="lqr") as b:
        b.write_trial(raw)
    scan = bag.scan_mcap(path)
    assert [m.data for m in scan.messages] == [raw]


def test_schema_text_follows_rosbag2():
    text = bag.full_message_definition("diagnostic_msgs/msg/DiagnosticArray")
    heads = [ln for ln in text.splitlines() if ln.startswith("MSG: ")]
    assert heads == ["MSG: diagnostic_msgs/DiagnosticStatus", "MSG: diagnostic_msgs/KeyValue",
                     "MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]
    assert text.count("=" * 80 + "\n") == 4


def test_errors_for_missing_foreign_and_wrong_testbed(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        bag.read_trials(tmp_path / "nope.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(bag.BagError, match="not an MCAP file"):
        bag.read_trials(junk)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(bag.BagError, match="not an MCAP file"):
        bag.read_trials(empty)
    path = tmp_path / "run.mcap"
    write_bag(path, 2)
    assert bag.bag_testbed(path) == "lqr"
    bag.check_bag_testbed(path, "lqr")
    with pytest.raises(bag.BagError, match="is for testbed 'lqr', expected 'cartpole'"):
        bag.check_bag_testbed(path, "cartpole")
    with pytest.raises(FileExistsError):
        bag.BagWriter(path, testbed="lqr")


def _trial_chunk_ends(path):
    """End offsets of the chunks holding trial messages, from the mcap library's own index."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    trial_ch = next(c.id for c in summary.channels.values() if c.topic == wire.TRIAL_TOPIC)
    return sorted(ci.chunk_start_offset + ci.chunk_length for ci in summary.chunk_indexes
                  if trial_ch in ci.message_index_offsets)


def test_truncated_bag_recovers_up_to_last_complete_trial(tmp_path):
    full = tmp_path / "full.mcap"
    trials = write_bag(full, 8)
    data = full.read_bytes()
    ends = _trial_chunk_ends(full)
    assert len(ends) == 8
    cuts = sorted({9, 40, ends[0] - 1, ends[0], ends[0] + 1, ends[3] - 5, ends[3], ends[6] + 3, ends[7],
                   len(data) - 1, len(data) - 200, *np.linspace(50, len(data) - 2, 12).astype(int).tolist()})
    for cut in cuts:
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(data[:cut])
        res = bag.read_trials(path)
        expected = sum(e <= cut for e in ends)
        assert not res.complete, cut
        assert res.n_recovered == expected == len(res.trials), cut
        assert all(same_trial(a, b) for a, b in zip(trials, res.trials)), cut
        assert f"recovered {expected} trials" in res.message and "incomplete bag" in res.message


def test_corrupt_chunk_stops_recovery_there(tmp_path):
    full = tmp_path / "full.mcap"
    write_bag(full, 8)
    ends = _trial_chunk_ends(full)
    data = bytearray(full.read_bytes())
    data[ends[4] - 30] ^= 0xFF  # inside trial 4's chunk payload
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(data))
    res = bag.read_trials(path)
    assert res.n_recovered == 4 and not res.complete and "corrupt record" in res.message
    assert res.corrupt and "corrupt bag" in res.message


def test_damaged_last_record_is_a_torn_write_not_corruption(tmp_path):
    full = tmp_path / "full.mcap"
    write_bag(full, 8)
    ends = _trial_chunk_ends(full)
    data = bytearray(full.read_bytes()[: ends[5]])  # cut right after trial 5's chunk ...
    data[ends[5] - 30] ^= 0xFF  # ... whose payload the crash left damaged
    path = tmp_path / "torn.mcap"
    path.write_bytes(bytes(data))
    res = bag.read_trials(path)
    assert res.n_recovered == 5 and not res.corrupt and "torn last record" in res.message


WRITER_SCRIPT = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    sys.path.insert(0, {repo!r})
    from isps_ros import bag
    from isps_ros.policies import LinearGaussianPolicy
    from isps_ros.trial import Trial
    pol = LinearGaussianPolicy(2)
    theta = np.array([0.3, -0.7, np.log(0.4)])
    with bag.BagWriter(sys.argv[1], testbed="lqr") as b:
        for k in range(100000):
            rng = np.random.default_rng(k)
            s = rng.normal(size=(50, 2))
            a, lp = pol.sample(theta, s, rng)
            b.write_trial(Trial(f"sim_lqr/p0/{{k}}", "p0", theta, "lqr", s, a, -np.ones(60), lp),
                          "sim_lqr", ("x", "x_dot"), ("u",), pol.param_names)
            print(f"written sim_lqr/p0/{{k}}", flush=True)
            time.sleep(0.002)
    """
)


def test_kill_9_loses_no_written_trial(tmp_path):
    path = tmp_path / "killed.mcap"
    script = tmp_path / "writer.py"
    script.write_text(WRITER_SCRIPT.format(repo=str(REPO)))
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE, text=True)
    reported = []
    try:
        deadline = time.monotonic() + 60
        while len(reported) < 25 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            reported.append(line.split()[1])
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert len(reported) >= 25
    res = bag.read_trials(path)
    ids = [t.trial_id for t in res.trials]
    assert not res.complete
    assert ids[: len(reported)] == reported  # every trial reported written is there, in order
    assert res.n_recovered in (len(reported), len(reported) + 1)  # at most one written but not yet reported


# --------------------------------------------------------------------------------------
# repair (issue 13): a cut-off bag rewritten as a complete MCAP
# --------------------------------------------------------------------------------------


def _open_with_rosbags_and_mcap(path):
    """Trial ids read by rosbags and by the mcap library (summary required), in order."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:
        con = [c for c in reader.connections if c.topic == wire.TRIAL_TOPIC]
        by_rosbags = [wire.decode_trial(wire.from_multi_array(reader.deserialize(raw, c.msgtype))).trial_id
                      for c, _, raw in reader.messages(connections=con)]
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = r.get_summary()
        assert summary is not None and summary.statistics is not None
        by_mcap = [wire.decode_trial(wire.from_multi_array(m)).trial_id
                   for _, _, _, m in r.iter_decoded_messages(topics=[wire.TRIAL_TOPIC])]
        n_stat = summary.statistics.channel_message_counts.get(
            next(c.id for c in summary.channels.values() if c.topic == wire.TRIAL_TOPIC), 0)
    assert n_stat == len(by_mcap)
    return by_rosbags, by_mcap


def test_repaired_bag_opens_in_rosbags_and_mcap_with_every_complete_trial(tmp_path):
    from rosbags.highlevel import AnyReader

    full = tmp_path / "full.mcap"
    trials = write_bag(full, 8)
    data = full.read_bytes()
    ends = _trial_chunk_ends(full)
    cuts = sorted({ends[0] - 1, ends[0], ends[2] + 7, ends[5] - 3, ends[7], len(data) - 1,
                   *np.linspace(ends[0] + 10, len(data) - 2, 6).astype(int).tolist()})
    for cut in cuts:
        src = tmp_path / f"cut{cut}.mcap"
        src.write_bytes(data[:cut])
        with pytest.raises(Exception):  # what the issue saw: rosbags refuses a cut-off bag
            with AnyReader([src]) as reader:
                list(reader.messages())
        expected = sum(e <= cut for e in ends)
        out = tmp_path / f"fixed{cut}.mcap"
        r = bag.repair_bag(src, out)
        assert r.output == out and r.n_trials == expected and not r.was_complete and not r.corrupt, cut
        assert f"{expected} trial messages" in r.message and "cut off" in r.message
        c = bag.read_bag(out)
        assert c.complete and len(c.trials) == expected, cut
        assert all(same_trial(a, b) for a, b in zip(trials, c.trials))
        assert [p.request_seq for p in c.policies] == [p.request_seq for p in bag.read_bag(src).policies]
        ids = [t.trial_id for t in trials[:expected]]
        assert _open_with_rosbags_and_mcap(out) == (ids, ids), cut
        assert src.read_bytes() == data[:cut]  # the source is never modified
        with pytest.raises(bag.BagError, match="already exists"):
            bag.repair_bag(src, out)
    meta = bag.scan_mcap(out).metadata["isps"]
    assert meta["repaired_from"] == src.name and meta["testbed"] == "lqr"
    assert meta["created_ns"] == bag.scan_mcap(full).metadata["isps"]["created_ns"]


def test_repair_in_place_keeps_the_original_and_cli(tmp_path):
    full = tmp_path / "full.mcap"
    trials = write_bag(full, 6)
    ends = _trial_chunk_ends(full)
    cut = full.read_bytes()[: ends[3] + 11]
    src = tmp_path / "run.mcap"
    src.write_bytes(cut)
    r = subprocess.run([sys.executable, "-m", "isps_ros.cli", "bag", "repair", str(src)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "wrote" in r.stdout and "run.mcap.cut" in r.stdout
    assert (tmp_path / "run.mcap.cut").read_bytes() == cut
    c = bag.read_bag(src)
    assert c.complete and [t.trial_id for t in c.trials] == [t.trial_id for t in trials[:4]]
    # a complete bag: nothing to do, nothing touched
    r = subprocess.run([sys.executable, "-m", "isps_ros.cli", "bag", "repair", str(src)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "nothing to repair" in r.stdout
    assert not (tmp_path / "run.mcap.cut.1").exists()
    r = subprocess.run([sys.executable, "-m", "isps_ros.cli", "bag", "info", str(tmp_path / "run.mcap.cut")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "recovered 4 trials" in r.stdout
    # a corrupt bag: the readable part is written, exit status 1 says trials may be missing
    bad = bytearray(full.read_bytes())
    bad[ends[2] - 30] ^= 0xFF  # inside trial 2's chunk payload
    (tmp_path / "bad.mcap").write_bytes(bytes(bad))
    r = subprocess.run([sys.executable, "-m", "isps_ros.cli", "bag", "repair", str(tmp_path / "bad.mcap"),
                        str(tmp_path / "bad_fixed.mcap")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "corrupt" in r.stdout, r.stdout + r.stderr
    r = subprocess.run([sys.executable, "-m", "isps_ros.cli", "bag", "repair", str(tmp_path / "missing.mcap")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "does not exist" in r.stderr
