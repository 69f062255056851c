"""Issue 13: acknowledged delivery end to end, over DDS with real node processes.

The learner is killed with ``kill -9`` at several points while simulators keep
running episodes; each restart resumes from the previous learner's bag.  The
simulators keep every trial until the learner's ``/isps/ack`` says it is durable,
and send it again to the restarted learner.  Nothing may be lost or doubled:
every trial id any simulator sent is in the final bag exactly once, and the
learner's memory equals its bag's trials at every restart.

Isolation as in test_reliability.py (own ROS_DOMAIN_ID, localhost discovery, every
process bounded and killed in ``finally``).
"""
import itertools
import json
import os
import re
import time

import numpy as np
import pytest

from isps_ros import bag as bagmod
from isps_ros import launch, wire
from isps_ros.episodes import Outbox, SilenceWatch, read_ledger
from test_reliability import Node, Probe, _set_label, n_bag_trials, recorded_trial_ids, same_trial, wait_for

pytestmark = pytest.mark.ros
_counter = itertools.count()


@pytest.fixture
def env():
    domain = (os.getpid() * 13 + next(_counter) * 19 + 7) % 100 + 101
    return launch.ros_env(domain)


def test_outbox_keeps_until_acknowledged_and_is_bounded():
    """Pure: due at once, again after ack_timeout (and at once after resend_all), gone on a verdict whose
    digest matches; full at capacity; a verdict about other bytes under the same id is ignored."""
    now = [0.0]
    ob = Outbox(capacity=2, ack_timeout=1.0, clock=lambda: now[0])
    ob.add("s/p0/0", "m0", "d0")
    assert ob.due() == [("s/p0/0", "m0", True)] and ob.due() == []
    now[0] = 0.3
    ob.add("s/p0/1", "m1", "d1")
    assert ob.full and len(ob) == 2
    with pytest.raises(ValueError):
        ob.add("s/p0/1", "m1", "d1")
    assert ob.due() == [("s/p0/1", "m1", True)]
    now[0] = 0.5
    assert ob.due() == [] and ob.next_due_in() == pytest.approx(0.5)
    now[0] = 1.0
    assert [e[0] for e in ob.due()] == ["s/p0/0"] and ob.resends == 1
    ob.resend_all()
    assert [e[0] for e in ob.due()] == ["s/p0/0", "s/p0/1"] and ob.resends == 3
    now[0] = 2.9  # s/p0/0 was sent 3 times: next wait 4 x ack_timeout; s/p0/1 twice: 2 x
    assert ob.due() == [] and ob.next_due_in() == pytest.approx(0.1)
    now[0] = 3.0
    assert [e[0] for e in ob.due()] == ["s/p0/1"]
    assert not ob.ack("s/p0/0", wire.ACK_ACCEPTED, "other")  # forged/misdirected: ignored
    assert ob.ack("s/p0/0", wire.ACK_RECORDED, "d0") and not ob.full
    assert ob.ack("s/p0/1", "refused:logp_mismatch", "")
    assert len(ob) == 0 and ob.acked == 1 and ob.refused == 1 and ob.next_due_in() is None
    assert not ob.ack("s/p0/1", wire.ACK_ACCEPTED)
    with pytest.raises(ValueError):
        Outbox(capacity=0)


def test_silence_watch_warns_once_when_only_others_are_acknowledged():
    """Pure: verdicts for other senders only, with trials of ours pending, for `window` seconds -> one warning
    (the seconds); none without pending trials; a verdict about one of ours resets it."""
    now = [0.0]
    w = SilenceWatch(5.0, clock=lambda: now[0])
    assert w.foreign(3) is None  # the window starts
    now[0] = 4.9
    assert w.foreign(3) is None
    now[0] = 5.0
    assert w.foreign(3) == pytest.approx(5.0)
    now[0] = 9.0
    assert w.foreign(3) is None  # once
    w.own()  # heard again
    now[0] = 10.0
    assert w.foreign(2) is None
    now[0] = 30.0
    assert w.foreign(0) is None  # nothing pending: no window
    now[0] = 31.0
    assert w.foreign(1) is None
    now[0] = 36.5
    assert w.foreign(1) == pytest.approx(5.5)
    with pytest.raises(ValueError):
        SilenceWatch(0)


def _sim(k, env, tmp_path, **extra):
    params = {"name": f"sim{k}", "seed": k, "episode_delay": 0.03, "ack_timeout": 0.5,
              "ledger": str(tmp_path / f"sim{k}.ledger"), **extra}
    return Node("lqr_sim", params, env, tmp_path / f"sim{k}.log", node_name=f"sim{k}")


def _delivery_report(k, led, sim_text, learner_logs, shm) -> str:
    """What a post-mortem of simulator ``k``'s unacknowledged trials needs (the CI log keeps only the
    assertion): its ledger's counts, which learner heard its trials (DEBUG ``accepted trial`` lines
    and resends acknowledged again), the Fast DDS shared-memory segments it had mapped after the last
    learner's exit (a ``deleted`` port segment: it was writing into a port nobody reads), and its log tail."""
    heard = [(t.count(f"accepted trial sim{k}/"), t.count(f"trial sim{k}/")) for t in learner_logs]
    first = led["unacknowledged"][:8]
    return (f"sim{k}: {len(led['unacknowledged'])} unacknowledged (first {first}); ledger sent {len(led['sent'])}, "
            f"resent {len(led['resent'])}, ack {len(led['ack'])}\n"
            f"per learner (accepted sim{k} trials, lines naming sim{k} trials): {heard}\n"
            f"sim{k} shared-memory segments after the last learner's exit: {shm}\n"
            f"sim{k} log tail:\n{sim_text[-2500:]}")


@pytest.mark.parametrize("commit_interval,kill_after", [(0.0, [4, 9, 8]), (0.05, [7])],
                         ids=["fsync-per-trial", "group-commit"])
def test_learner_kill_9_at_several_points_loses_and_doubles_nothing(tmp_path, env, commit_interval, kill_after):
    """Three kill -9s of the learner with two simulators running (one with group commit); each restart
    replays the previous bag (the first one repaired in place, repair_replay:=true).  Every trial id
    any simulator sent is in the final bag exactly once; each restarted learner's memory == the
    previous bag's trials; trials in flight at a kill reached the next learner by a resend."""
    iterations, M = 8, 6
    common = {"testbed": "lqr", "iterations": iterations, "trials_per_iteration": M, "seed": 0,
              "request_timeout": 5.0, "drain_timeout": 2.0, "commit_interval": commit_interval}
    # kill_after: trials recorded by each learner before its kill -9
    sims = [_sim(k, env, tmp_path) for k in (1, 2)]
    bags, logs, learners = [], [], []
    try:
        for i in range(len(kill_after) + 1):
            b = tmp_path / f"run{i}.mcap"
            params = {**common, "bag": str(b)}
            if bags:
                params["replay"] = [str(bags[-1])]
                params["repair_replay"] = i == 1
            node = Node("learner", params, env, tmp_path / f"learner{i}.log")
            learners.append(node)
            bags.append(b)
            if i < len(kill_after):
                n0 = len(bagmod.read_bag(bags[-2]).trials) if i else 0  # copied from the replay bag
                try:
                    wait_for(lambda: n_bag_trials(b) >= n0 + kill_after[i], 60, f"learner {i} recording trials")
                except AssertionError as exc:  # a learner that hears no simulator: what the post-mortem needs
                    shm = [launch.shm_segments(s.proc.pid) for s in sims]
                    raise AssertionError(f"{exc}; simulators' shared-memory segments: {shm}\n"
                                         f"learner {i} log tail:\n{node.text()[-1500:]}") from None
                assert node.proc.poll() is None, node.text()[-2000:]
                node.kill9()
                logs.append(node.text())
        status = learners[-1].wait(90)
        logs.append(learners[-1].text())
        # the simulators finish their resends, then stop (SIGINT: exit lines, ledgers closed)
        shm = [launch.shm_segments(s.proc.pid) for s in sims]
        for s in sims:
            s.stop()
        sim_out = [s.text() for s in sims]
    finally:
        for n in learners + sims:
            n.stop()
    assert status == 0, logs[-1][-3000:]

    final = bagmod.read_bag(bags[-1])
    assert final.complete and not final.refused
    ids = recorded_trial_ids(bags[-1])
    assert len(ids) == len(set(ids)), "a trial recorded twice"
    result = json.loads(bags[-1].with_suffix(".final.json").read_text())
    assert result["trials"] == len(ids) >= iterations * M

    # every restart: memory == the previous bag's trials (ids and arrays, in order), first in its own bag
    for i in range(1, len(bags)):
        prev = bagmod.read_bag(bags[i - 1])
        assert prev.complete == (i == 1)  # run0 was repaired in place by learner 1; the others are cut
        assert f"{len(prev.trials)} trials added to memory" in logs[i], logs[i][:2000]
        cur = bagmod.read_bag(bags[i]).trials
        assert all(same_trial(a, b) for a, b in zip(prev.trials, cur[: len(prev.trials)]))
    assert (tmp_path / "run0.mcap.cut").exists() and "replay bag repaired" in logs[1]

    # the simulators' ledgers: every trial sent is in the final bag exactly once, each acknowledged
    sent, resent, acked = [], [], {}
    for k in (1, 2):
        led = read_ledger(tmp_path / f"sim{k}.ledger")
        sent += led["sent"]
        resent += led["resent"]
        assert not led["unacknowledged"], _delivery_report(k, led, sim_out[k - 1], logs, shm[k - 1])
        for line in (tmp_path / f"sim{k}.ledger").read_text().splitlines():
            if line.startswith("ack "):
                _, tid, verdict = line.split()
                acked[tid] = verdict
    assert len(sent) == len(set(sent))
    assert sorted(sent) == sorted(ids), (set(sent) ^ set(ids))
    assert set(acked) == set(sent) and all(wire.ack_verdict_ok(v) for v in acked.values())
    # trials in flight at the kills were delivered by a resend, and none of those was doubled
    assert resent and set(resent) <= set(ids)
    for out in sim_out:
        m = re.search(r"sent (\d+) trials", out)
        a = re.search(r"outbox: (\d+) acknowledged, 0 refused, 0 unacknowledged, (\d+) resends", out)
        assert m and a and m.group(1) == a.group(1), out[-1500:]


def test_rerequest_before_any_simulator_is_matched_is_harmless(tmp_path, env):
    """Issue 13.6, the early re-request of test_simulator_killed_mid_episode: the learner's request_timeout
    runs out while DDS discovery has not matched any simulator yet (there, Fast DDS matched the sims
    only after ~3 s: its participant announcements come in a burst at start-up, then every 3 s, and the
    test's timeout is 1.5 s).  Reproduced on purpose: the learner re-requests with 0 trial publishers
    matched, a simulator that appears later gets the latched policy, and nothing is lost or doubled."""
    bag = tmp_path / "early.mcap"
    M = 4
    learner = Node("learner", {"testbed": "lqr", "iterations": 2, "trials_per_iteration": M, "seed": 0,
                               "bag": str(bag), "request_timeout": 1.0, "drain_timeout": 0.5},
                   env, tmp_path / "learner.log")
    sim = None
    try:
        def early():
            try:  # the learner may have created the file and not yet written MCAP's magic bytes
                return [p for p in bagmod.read_bag(bag).progress if p.get("rerequest")]
            except (bagmod.BagError, OSError):  # as n_bag_trials: MissingBagError included
                return []
        first = wait_for(early, 30, "a re-request with no simulator running")
        sim = _sim(1, env, tmp_path, episode_delay=0.02)
        status = learner.wait(60)
        out = learner.text()
        sim.stop()
    finally:
        for n in (sim, learner):
            if n is not None:
                n.stop()
    assert status == 0, out[-3000:]
    assert first[0]["matched_publishers"] == 0 and first[0]["policy_id"] == "p0000"
    assert "0 trial publishers matched" in out
    c = bagmod.read_bag(bag)
    ids = recorded_trial_ids(bag)
    assert c.complete and not c.refused and len(ids) == len(set(ids))
    led = read_ledger(tmp_path / "sim1.ledger")
    assert sorted(led["sent"]) == sorted(ids) and not led["unacknowledged"]
    counts = {}
    for t in c.trials:
        counts[t.policy_id] = counts.get(t.policy_id, 0) + 1
    assert counts["p0000"] >= M and sum(counts.values()) >= 2 * M


def test_hostile_flood_during_a_run(tmp_path, env):
    """Issue 13.5, live: 330 malformed and hostile trial messages and 60 hostile policy messages during
    a run with a real simulator.  The run completes with every valid trial (the simulator's and the
    attacker's own valid ones) and every refusal recorded, each with its kind."""
    from array import array

    from std_msgs.msg import Float64MultiArray

    from isps_ros.episodes import EpisodeSource

    bag = tmp_path / "hostile.mcap"
    # the simulator needs ~8 s for the run (30 trials x 0.25 s), the flood takes ~2 s: it ends mid-run
    learner = Node("learner", {"testbed": "lqr", "iterations": 5, "trials_per_iteration": 6, "seed": 0,
                               "bag": str(bag), "request_timeout": 5.0, "drain_timeout": 1.5,
                               "max_trial_bytes": 200_000}, env, tmp_path / "learner.log")
    sim = _sim(1, env, tmp_path, episode_delay=0.25)
    probe = None
    expected = []
    try:
        probe = Probe(env, "attacker")
        pub, got = probe.trial_pub, probe.policies
        ppub = probe.node.create_publisher(Float64MultiArray, wire.POLICY_TOPIC, wire.qos_profile(wire.POLICY_TOPIC))
        probe.spin_until_learner()
        wait_for(lambda: n_bag_trials(bag) >= 2, 30, "the simulator's first trials")
        src = EpisodeSource("lqr", "attacker", 5)
        src.on_policy(got[0])
        own = src.run_episodes(40)  # 3 valid ones are sent; the rest are the material of the bad ones
        n = len(got[0].theta)

        def m(i):
            return src.to_msg(own[3 + i % 37])

        def bad(i, kind):
            msg = m(i)
            if kind == "testbed":
                _set_label(msg, "testbed", "cartpole")
            elif kind == "too_large":  # a huge L claimed in the layout
                msg.layout.dim[0].size = 10**9
                _set_label(msg, "L", 10**9)
            elif kind == "non_finite":
                msg.data[n + i % 20] = float("nan") if i % 2 else float("inf")
            elif kind == "bad_trial_id":  # a forged sender: claims to be sim1
                _set_label(msg, "sender", "sim1")
            elif kind == "duplicate":  # another trial under an id already accepted (one of the 3 valid ones)
                _set_label(msg, "trial_id", own[i % 3].trial_id)
            elif kind == "layout":
                msg = Float64MultiArray(data=array("d", [float(i), 2.0, 3.0]))
            elif kind == "unknown_policy":
                fake = EpisodeSource("lqr", "attacker", 9)
                fake.on_policy(wire.PolicyAnnouncement(f"p{9000 + i}", got[0].theta, got[0].param_names, "lqr",
                                                       1, 3, 0, 1))
                msg = fake.to_msg(fake.run_episodes(1)[0])
            elif kind == "logp_mismatch":
                msg.data[-1] += 0.25
            elif kind == "metadata":
                _set_label(msg, "T", "minus one")
            return msg

        kinds = ["testbed", "too_large", "non_finite", "bad_trial_id", "duplicate", "layout", "unknown_policy",
                 "logp_mismatch", "metadata"]
        for v in own[:3]:
            pub.publish(src.to_msg(v))
        for v in own[:3]:
            pub.publish(src.to_msg(v))  # identical resends: acknowledged again, not refused
        time.sleep(0.2)
        for i in range(320):
            kind = kinds[i % len(kinds)]
            pub.publish(bad(i, kind))
            expected.append(kind)
            if i % 32 == 0:
                big = Float64MultiArray(data=array("d", bytes(8 * 30_000)))  # 240 kB > max_trial_bytes
                pub.publish(big)
                expected.append("too_large")
                # hostile policies: other testbed, NaN, wrong size, another format, garbage
                for edit in ("testbed", "nan", "size", "format", "garbage", "nan"):
                    p = wire.policy_to_msg(got[0])
                    if edit == "testbed":
                        _set_label(p, "testbed", "acrobot")
                    elif edit == "nan":
                        p.data[0] = float("nan")
                    elif edit == "size":
                        p.data = array("d", [0.1, 0.2, 0.3])
                        p.layout.dim[0].size = p.layout.dim[0].stride = 3
                        p.layout.dim[0].label = "a,b,c"
                    elif edit == "format":
                        _set_label(p, "format", "isps_policy/9")
                    else:
                        p = Float64MultiArray(data=array("d", [1.0]))
                    ppub.publish(p)
            time.sleep(0.004)
        assert learner.proc.poll() is None, "the run ended before the flood did: not a test of a flood mid-run"
        status = learner.wait(90)
        out = learner.text()
        sim.stop()
        sim_out = sim.text()
    finally:
        if probe is not None:
            probe.close()
        sim.stop()
        learner.stop()
    assert status == 0, out[-3000:]
    c = bagmod.read_bag(bag)
    assert c.complete
    # every refusal recorded, with its kind, in the order sent
    assert [r.kind for r in c.refused] == expected
    assert len([ln for ln in out.splitlines() if "refused trial" in ln]) == len(expected) == 330
    # every valid trial: all the simulator sent, and the attacker's 3 valid ones, once each
    ids = recorded_trial_ids(bag)
    assert len(ids) == len(set(ids))
    led = read_ledger(tmp_path / "sim1.ledger")
    assert set(led["sent"]) <= set(ids) and not led["unacknowledged"]
    assert set(ids) == set(led["sent"]) | {t.trial_id for t in own[:3]}
    assert json.loads(bag.with_suffix(".final.json").read_text())["trials"] == len(ids)
    for t in own[:3]:  # the attacker's identical resends: acknowledged again, not refused (the simulator
        # may resend too, when its verdicts lag behind under the flood)
        assert out.count(f"trial {t.trial_id} resent: already recorded; acknowledged again") == 1
    # the simulator ignored every hostile policy it received, and followed the learner's
    assert "ignored policy message" in sim_out
    assert any(t.startswith("sim1/") and not t.startswith("sim1/p0000/") for t in ids)


def test_full_outbox_stops_new_episodes_until_acknowledged(tmp_path, env):
    """A simulator with outbox_size 3 facing a 'learner' (this test's probe) that does not answer: it
    sends 3 trials, starts no fourth episode, resends the 3; when the 'learner' acknowledges only another
    sender's trials it warns once that it is not heard; a verdict with a wrong digest changes nothing;
    verdicts with the right digests make room and it goes on."""
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import Float64MultiArray

    probe = Probe(env, "fake_learner")
    sim = None
    got = []
    try:
        probe.node.create_subscription(Float64MultiArray, wire.TRIAL_TOPIC, got.append,
                                       wire.qos_profile(wire.TRIAL_TOPIC), raw=True)
        ppub = probe.node.create_publisher(Float64MultiArray, wire.POLICY_TOPIC, wire.qos_profile(wire.POLICY_TOPIC))
        apub = probe.node.create_publisher(DiagnosticArray, wire.ACK_TOPIC, wire.qos_profile(wire.ACK_TOPIC))
        probe.spin()
        ppub.publish(wire.policy_to_msg(wire.PolicyAnnouncement("p0000", np.array([-0.5, 0.1]), ["K1", "K2"], "lqr", 1, 10, 0, 1)))
        sim = _sim(1, env, tmp_path, episode_delay=0.0, outbox_size=3, ack_timeout=0.4)

        def ids():
            return [wire.decode_trial(r).trial_id for r in list(got)]
        wait_for(lambda: "outbox full" in sim.text(), 30, "the outbox to fill")
        wait_for(lambda: len(ids()) >= 6, 10, "resends of the 3 pending trials")
        assert sorted(set(ids())) == [f"sim1/p0000/{k}" for k in range(3)]  # no fourth episode
        first = {wire.decode_trial(r).trial_id: r for r in list(got)}
        # the 'learner' answers another sender's trials only: after SILENCE_WINDOW x ack_timeout (8 s) of that,
        # one warning says this simulator is not heard (the known limit of docs/reliability.md)

        def answer_others():
            apub.publish(wire.encode_ack([("other/p0000/0", wire.ACK_ACCEPTED, "0" * 16)], "lqr"))
            time.sleep(0.25)
            return "trials unacknowledged although the learner has acknowledged only other senders'" in sim.text()
        wait_for(answer_others, 30, "the not-heard warning")
        assert sim.text().count("acknowledged only other senders'") == 1
        assert "Fast DDS port segments mapped here but unlinked: none" in sim.text()
        apub.publish(wire.encode_ack([("sim1/p0000/0", wire.ACK_ACCEPTED, "0" * 16)], "lqr"))  # wrong digest
        time.sleep(1.0)
        assert sorted(set(ids())) == [f"sim1/p0000/{k}" for k in range(3)]
        apub.publish(wire.encode_ack([(t, wire.ACK_ACCEPTED, wire.message_digest(r)) for t, r in first.items()], "lqr"))
        wait_for(lambda: len(set(ids())) >= 6, 10, "new episodes once the outbox has room")
        assert sorted(set(ids()))[:6] == sorted(f"sim1/p0000/{k}" for k in range(6))
        sim.stop()
        out = sim.text()
    finally:
        if sim is not None:
            sim.stop()
        probe.close()
    m = re.search(r"sent (\d+) trials", out)
    a = re.search(r"outbox: (\d+) acknowledged, 0 refused, (\d+) unacknowledged, (\d+) resends", out)
    assert m and a and int(a.group(1)) == 3 and int(m.group(1)) == 3 + int(a.group(2)) and int(a.group(3)) >= 3, \
        out[-1500:]
