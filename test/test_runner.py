"""Pure run layer: session bookkeeping, in-process runner determinism, resume, offline CLI, options."""
import json
from pathlib import Path

import numpy as np
import pytest

from isps_ros import bag as bagmod
from isps_ros.cli import main as cli_main
from isps_ros.episodes import EpisodeSource
from isps_ros.learners import ALGORITHMS, AlgorithmSpec, Learner, Proposal, register
from isps_ros.run_config import RunConfig, coerce, options_of, run_options
from isps_ros.runner import run_in_process
from isps_ros.search import SearchConfig

BAGS = Path(__file__).resolve().parent.parent / "bags"


def _thetas(reports):
    return [t for r in reports for t in r.thetas]


def test_runner_is_deterministic_and_counts_trials():
    a = run_in_process("lqr", "ours", iterations=3, trials_per_iteration=4, seed=0, sim_seed=5)
    b = run_in_process("lqr", "ours", iterations=3, trials_per_iteration=4, seed=0, sim_seed=5)
    assert [r.iteration for r in a] == [1, 2, 3]
    assert [r.total_trials for r in a] == [4, 8, 12]
    for x, y in zip(_thetas(a), _thetas(b)):
        np.testing.assert_array_equal(x, y)
    ids = [t.trial_id for r in a for t in r.trials]
    assert ids[:5] == ["sim/p0000/0", "sim/p0000/1", "sim/p0000/2", "sim/p0000/3", "sim/p0001/0"]
    assert a[0].mean_return == pytest.approx(np.mean([t.discounted_return() for t in a[0].trials]))
    c = run_in_process("lqr", "ours", iterations=2, trials_per_iteration=4, seed=0, sim_seed=5, per_trial=False)
    assert [r.total_trials for r in c] == [4, 8]


class _OneAtATime(Learner):
    """A CMA-ES-like learner: proposes one trial per call, a new theta each time."""

    def propose(self, memory):
        return Proposal(memory.policies[-1].theta + 0.01, 1, {"u_hat": float(memory.n_trials), "ess": 1.0})


def test_learner_proposing_fewer_trials_than_m():
    register(AlgorithmSpec("test-one-at-a-time", _OneAtATime, SearchConfig, {}, "test only"))
    try:
        reports = run_in_process("lqr", "test-one-at-a-time", iterations=3, trials_per_iteration=4, sim_seed=1)
    finally:
        ALGORITHMS.pop("test-one-at-a-time")
    assert [len(r.policy_ids) for r in reports] == [1, 4, 4]
    assert [r.total_trials for r in reports] == [4, 8, 12]
    assert all(len(r.trials) == 4 for r in reports)


def test_resume_from_a_bag_continues_the_iterations(tmp_path):
    sessions = []
    reports = run_in_process("lqr", "ours", iterations=5, trials_per_iteration=5, seed=0, sim_seed=1,
                             sim_name="sim_lqr", replay=[BAGS / "lqr.mcap"], session_out=sessions)
    assert [r.iteration for r in reports] == [4, 5]
    s = sessions[0]
    assert s.iterations_restored == 3 and s.memory.n_trials == 25
    assert s.final.policy_id == "p0006"  # p0000..p0003 in the bag, p0004, p0005 run, p0006 final


def test_restore_renames_colliding_runs():
    c = bagmod.read_bag(BAGS / "lqr.mcap")
    other = run_in_process("lqr", "ours", iterations=1, trials_per_iteration=3, sim_seed=9, sim_name="sim_lqr",
                           theta0=[-0.5, 0.5])
    from isps_ros.session import LearnerSession
    s = LearnerSession(RunConfig(testbed="lqr"))
    fake = bagmod.BagContents(Path("other.mcap"), other[0].trials, [], [], [], "lqr", True, 3, 0, [], "other")
    lines = s.restore([c, fake, c])
    assert s.memory.n_trials == 15 + 3, lines  # the second copy of the bag adds nothing
    assert "renamed" in lines[1]


def test_episode_source_runs_exactly_the_wanted_trials_and_reruns_after_a_rerequest():
    from isps_ros import wire
    src = EpisodeSource("lqr", "simA", 0)
    p = wire.PolicyAnnouncement("p0000", np.array([-1.0, 0.0]), ["K1", "K2"], "lqr", 1, 3, 0, 1)
    assert src.on_policy(p) == "new" and src.episodes_wanted() == 3
    src.run_episodes(3)
    assert src.episodes_wanted() == 0  # all in flight
    p1 = wire.PolicyAnnouncement(**{**p.__dict__, "trials_received": 1, "request_seq": 2})
    assert src.on_policy(p1) == "update" and src.episodes_wanted() == 0
    p2 = wire.PolicyAnnouncement(**{**p.__dict__, "trials_received": 1, "request_seq": 3})
    assert src.on_policy(p2) == "rerequest" and src.episodes_wanted() == 2  # two were lost
    t = src.run_episodes(1)[0]
    assert t.trial_id == "simA/p0000/3"  # k never restarts for a policy id


def test_run_config_validation():
    with pytest.raises(ValueError, match="iterations must be >= 1"):
        RunConfig(iterations=0)
    with pytest.raises(ValueError, match="unknown"):
        RunConfig(testbed="pendulum")
    with pytest.raises(ValueError, match="needs 2 values"):
        RunConfig(testbed="lqr", initial_theta=[1.0])
    with pytest.raises(ValueError, match="also a replay bag"):
        RunConfig(bag="a.mcap", replay=["a.mcap"])


def test_options_carry_every_config_field_with_its_doc():
    opts = {o.name: o for o in options_of(SearchConfig)}
    assert set(opts) == set(SearchConfig.__dataclass_fields__)
    assert "ESS" in opts["ess_threshold"].doc and opts["ess_threshold"].kind is float
    assert opts["weighting"].doc.startswith('"wis"')  # inherited from EstimatorConfig
    assert coerce(opts["ess_threshold"], 3) == 3.0
    with pytest.raises(ValueError):
        coerce(opts["n_starts"], 2.5)
    names = [o.name for o in run_options()]
    assert {"testbed", "algorithm", "iterations", "seed", "bag", "replay", "initial_policy",
            "initial_theta", "request_timeout"} <= set(names)


def test_offline_cli_learns_from_the_recorded_bags(capsys):
    for tb in ("lqr", "cartpole", "mountain_car", "acrobot"):
        final = json.loads((BAGS / f"{tb}.final.json").read_text())
        assert cli_main(["offline", "--bag", str(BAGS / f"{tb}.mcap"), "--algorithm", final["algorithm"], "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["testbed"] == tb and out["trials"] == 15 == final["trials"]
        # the bag's learner proposed this after its last iteration (incremental vs fresh cache).  The bags
        # were recorded on another machine, whose floating point differs from session 14's in the last
        # bits (cartpole: 5e-8 relative there); a different decision of the search would be >= 1e-3
        np.testing.assert_allclose(out["theta"], final["theta"], rtol=1e-6)
        assert out["ess"] == pytest.approx(final["ess"])
    assert cli_main(["offline", "--bag", str(BAGS / "lqr.mcap"), "--ess-threshold", "3"]) == 0
    text = capsys.readouterr().out
    assert "best theta" in text and "U_hat" in text and "ESS" in text


def test_offline_cli_errors(capsys, tmp_path):
    assert cli_main(["offline", "--bag", str(tmp_path / "missing.mcap")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli_main(["offline", "--bag", str(BAGS / "lqr.mcap"), "--bag", str(BAGS / "cartpole.mcap")]) == 2
    assert "one testbed" in capsys.readouterr().err
    cut = tmp_path / "cut.mcap"
    data = (BAGS / "lqr.mcap").read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 5])
    assert cli_main(["offline", "--bag", str(cut), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert 0 < out["trials"] < 15 and "incomplete bag" in out["bags"][0]


def test_recorded_bags_are_small_and_readable_with_rosbags():
    from rosbags.highlevel import AnyReader
    for tb in ("lqr", "cartpole", "mountain_car", "acrobot"):
        path = BAGS / f"{tb}.mcap"
        assert path.stat().st_size < 1_000_000
        c = bagmod.read_bag(path)
        assert c.complete and c.testbed == tb and len(c.trials) == 15
        assert [p["iteration"] for p in c.progress] == [1, 2, 3]
        with AnyReader([path]) as reader:
            n = sum(1 for conn, _, _ in reader.messages() if conn.topic == "/isps/trial")
        assert n == 15
