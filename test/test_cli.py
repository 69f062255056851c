"""The isps command line: evaluate, its JSON output and its errors."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from isps_ros.cli import main
from isps_ros.testbeds.lqr import lqr_expected_return

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_evaluate_json_matches_a_direct_rollout(capsys):
    assert main(["evaluate", "--testbed", "cartpole", "--theta", "1", "2", "25", "4", "0.5",
                 "--trials", "7", "--seed", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"mean_return", "stderr", "trials"} and out["trials"] == 7
    from isps_ros.testbeds import make
    R = make("cartpole").rollout(np.array([1, 2, 25, 4, 0.5], float), 7, np.random.default_rng(3)).returns
    assert out["mean_return"] == pytest.approx(R.mean()) and out["stderr"] == pytest.approx(R.std(ddof=1) / np.sqrt(7))


def test_evaluate_lqr_agrees_with_the_closed_form(capsys):
    main(["evaluate", "--testbed", "lqr", "--theta", "-1.4", "3", "--trials", "2000", "--seed", "0", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert abs(out["mean_return"] - lqr_expected_return(np.array([-1.4, 3.0]))) < 3 * out["stderr"]


def test_evaluate_plain_text(capsys):
    assert main(["evaluate", "--testbed", "mountain_car", "--theta", "50", "0.2", "0.1", "--trials", "3"]) == 0
    out = capsys.readouterr().out
    assert "mean return" in out and "standard error" in out and "3 trials" in out


def test_wrong_theta_length_names_the_parameters(capsys):
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--testbed", "acrobot", "--theta", "1", "2"])
    assert e.value.code != 0
    err = capsys.readouterr().err
    assert "needs 9 values" in err and "K1 K2 K3 K4 K5 K6 K7 K8 sigma" in err


def test_unknown_testbed_and_bad_trials(capsys):
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--testbed", "pendulum", "--theta", "1"])
    assert e.value.code != 0 and "testbed 'pendulum' is unknown" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--testbed", "lqr", "--theta", "1", "1", "--trials", "0"])
    assert e.value.code != 0


def test_python_dash_m_subprocess_json():
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "isps_ros.cli", "evaluate", "--testbed", "lqr", "--theta", "0", "0",
           "--trials", "5", "--seed", "1", "--json"]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["trials"] == 5 and np.isfinite(out["mean_return"]) and out["stderr"] > 0
    bad_cmd = [sys.executable, "-m", "isps_ros.cli", "evaluate", "--testbed", "lqr", "--theta", "1"]
    bad = subprocess.run(bad_cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "needs 2 values (K1 K2)" in bad.stderr


def test_reproduce_without_matplotlib_is_one_error_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    assert main(["reproduce", "--quick", "--out", str(tmp_path / "q")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("isps reproduce: error: the figures need matplotlib"), err
    assert not (tmp_path / "q").exists()  # nothing ran


def test_reproduce_no_run_summarises_the_csvs_there_and_runs_nothing(tmp_path, capsys):
    out = tmp_path / "g"
    grid = ["reproduce", "--testbed", "lqr", "--algorithm", "gp", "--initial-policy", "0", "--iterations", "2",
            "--out", str(out)]
    assert main(grid) == 0
    csv_path = out / "lqr__gp__p0__s0.csv"
    lines = csv_path.read_text().splitlines()
    header = json.loads(lines[0][2:])
    header["config"].pop(sorted(header["config"])[0])  # as if recorded before an option was added: stale
    stale = "# " + json.dumps(header) + "\n" + "\n".join(lines[1:]) + "\n"
    csv_path.write_text(stale)
    (out / "results.md").unlink()
    capsys.readouterr()
    assert main(grid + ["--no-run"]) == 0
    assert "0 runs ran, 0 skipped" in capsys.readouterr().out
    assert csv_path.read_text() == stale  # not rerun
    assert "lqr" in (out / "results.md").read_text() and (out / "summary.csv").exists()
    assert main(grid) == 0 and "1 runs ran" in capsys.readouterr().out  # it was stale: without --no-run, rerun
    assert main(["reproduce", "--no-run", "--out", str(tmp_path / "empty")]) == 2
    assert "no run CSVs" in capsys.readouterr().err
    only_summary = tmp_path / "figs"
    only_summary.mkdir()
    (only_summary / "summary.csv").write_text((out / "summary.csv").read_text())  # a CSV, but not a run's
    assert main(["reproduce", "--no-run", "--out", str(only_summary)]) == 2
    assert "no run CSVs" in capsys.readouterr().err


def test_demo_uses_the_users_ros_domain_id():
    from isps_ros.demo import demo_domain

    assert demo_domain({"ROS_DOMAIN_ID": "42"}, 7) == (42, "yours")
    assert demo_domain({"ROS_DOMAIN_ID": "42", "ISPS_DEMO_DOMAIN_ID": "9"}, 7)[0] == 9
    assert demo_domain({}, 7) == (8, "private: ROS_DOMAIN_ID is not set")
    assert demo_domain({"ROS_DOMAIN_ID": ""}, 99)[0] == 100
