"""Sections 7-8 reproduction pipeline: run CSVs, the resumable grid, summary, tables and figures."""
import csv
import json
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from isps_ros import experiment as ex
from isps_ros.cli import main
from isps_ros.learners import make_config, make_learner
from isps_ros.testbeds import make as make_testbed
from isps_ros.trial import TrialMemory
from isps_ros.runner import run_in_process
from isps_ros.testbeds.lqr import lqr_expected_return

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _rows(path):
    with open(path) as f:
        assert f.readline().startswith("# {")
        return list(csv.DictReader(f))


def test_csv_rows_equal_the_runners_reports(tmp_path):
    path = tmp_path / "run.csv"
    assert main(["experiment", "--testbed", "lqr", "--algorithm", "ours", "--initial-policy", "3", "--seed", "2",
                 "--iterations", "4", "--trials-per-iteration", "5", "--csv", str(path)]) == 0
    reports = run_in_process("lqr", "ours", iterations=4, trials_per_iteration=5, seed=2,
                             sim_seed=ex.sim_seed_of(2, 3), per_trial=False, initial_policy=3)
    rows = _rows(path)
    assert list(rows[0]) == ["iteration", "trials", "mean_return", "return_se", "theta_0", "theta_1", "u_hat", "ess",
                             "predicted", "true_return", "n_policies"]
    assert len(rows) == 4
    for k, (row, rep) in enumerate(zip(rows, reports)):
        assert int(row["iteration"]) == rep.iteration == k + 1
        assert int(row["trials"]) == 5 * (k + 1)
        assert float(row["mean_return"]) == rep.mean_return
        R = [t.discounted_return() for t in rep.trials]
        assert float(row["return_se"]) == pytest.approx(np.std(R, ddof=1) / np.sqrt(5), rel=1e-12)
        assert [float(row["theta_0"]), float(row["theta_1"])] == list(rep.theta)
        assert float(row["true_return"]) == pytest.approx(lqr_expected_return(rep.theta))
        if k == 0:
            assert math.isnan(float(row["u_hat"])) and math.isnan(float(row["ess"]))
        else:
            assert float(row["u_hat"]) == reports[k - 1].next_diagnostics["u_hat"]
            assert float(row["ess"]) == reports[k - 1].next_diagnostics["ess"]
            assert float(row["predicted"]) == reports[k - 1].next_diagnostics["u_hat"] == rep.predicted  # ours predicts U_hat
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["seed"] == 2 and meta["sim_seed"] == ex.sim_seed_of(2, 3) and meta["initial_policy"] == 3
    assert meta["config"]["trials_per_iteration"] == 5 and "wall_time_s" in meta
    # the policy the run hands over: recommend() on the whole memory, not the last policy run
    memory = TrialMemory("lqr", 2)
    for rep in reports:
        memory.extend(rep.trials)
    learner = make_learner("ours", make_testbed("lqr").policy, np.random.default_rng(2),
                           make_config("ours", trials_per_iteration=5))
    assert meta["final_theta"] == list(reports[-1].next_theta)
    # (a memory built in one go rounds its mixture cache differently from the run's incremental one: ~1e-13)
    np.testing.assert_allclose(meta["final_theta"], learner.recommend(memory).theta, rtol=1e-9)
    assert meta["final_theta"] != list(reports[-1].theta)
    assert "final_theta" not in path.read_text() and ex.is_complete(path, meta)  # measured, not a run's identity


def test_cmaes_rows_are_one_generation_of_M_trials(tmp_path):
    rows, meta = ex.run_experiment("lqr", "cmaes", 0, 0, iterations=3, trials_per_iteration=10)
    assert [r["trials"] for r in rows] == [10, 20, 30]
    assert [r["n_policies"] for r in rows] == [1, 10, 10]
    assert "u_hat" not in rows[0]


def test_config_flag_reaches_the_learner_and_is_recorded(tmp_path):
    path = tmp_path / "r.csv"
    assert main(["experiment", "--testbed", "lqr", "--algorithm", "ours", "--iterations", "2",
                 "--ess-threshold", "3", "--csv", str(path)]) == 0
    _, meta = ex.read_run(path)
    assert meta["config"]["ess_threshold"] == 3.0


def test_same_seed_same_csv(tmp_path):
    for name in ("a", "b"):
        rows, meta = ex.run_experiment("cartpole", "isgp", 1, 4, iterations=3, trials_per_iteration=10)
        ex.write_run(tmp_path / f"{name}.csv", rows, meta)
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()


def test_grid_resumes_and_reports_progress(tmp_path):
    cfg = ex.ExperimentConfig(testbeds=["lqr"], algorithms=["ours", "gp"], initial_policies=[0, 1],
                              iterations=3, workers=1, out=str(tmp_path))
    lines = []
    info = ex.run_grid(cfg, log=lines.append)
    assert len(info["ran"]) == 4 and not info["skipped"]
    assert any("ETA" in line and "[4/4]" in line for line in lines)
    csvs = sorted(p.name for p in tmp_path.glob("*.csv"))
    assert csvs == ["lqr__gp__p0__s0.csv", "lqr__gp__p1__s0.csv", "lqr__ours__p0__s0.csv", "lqr__ours__p1__s0.csv"]
    assert not list(tmp_path.glob(".*tmp*"))
    stamp = (tmp_path / "lqr__gp__p0__s0.csv").stat().st_mtime_ns
    # a cut-off CSV and a missing one are rerun; complete ones are not
    (tmp_path / "lqr__ours__p1__s0.csv").write_text((tmp_path / "lqr__ours__p1__s0.csv").read_text().rsplit("\n", 2)[0])
    (tmp_path / "lqr__gp__p1__s0.csv").unlink()
    info = ex.run_grid(cfg, log=lines.append)
    assert sorted(info["ran"]) == ["lqr__gp__p1__s0", "lqr__ours__p1__s0"]
    assert len(info["skipped"]) == 2
    assert (tmp_path / "lqr__gp__p0__s0.csv").stat().st_mtime_ns == stamp
    # a changed config is not "complete"
    cfg.overrides = {"ess_threshold": 3.0}
    info = ex.run_grid(cfg, log=lines.append)
    assert sorted(info["ran"]) == ["lqr__ours__p0__s0", "lqr__ours__p1__s0"]


def test_format_progress():
    line = ex.format_progress(3, 10, 65.0, 3725.0, "lqr__ours__p0__s0")
    assert line.startswith("[3/10]") and "30.0%" in line and "elapsed 0:01:05" in line and "ETA 1:02:05" in line


def test_summary_tables_and_figures(tmp_path):
    cfg = ex.ExperimentConfig(testbeds=["lqr", "cartpole"], algorithms=["ours", "ps", "gp"], initial_policies=[0, 1],
                              iterations=3, workers=2, out=str(tmp_path))
    info = ex.reproduce(cfg, figures=str(tmp_path / "fig"), log=lambda s: None)
    summary = ex.read_summary(tmp_path / "fig" / "summary.csv")
    assert len(summary) == 2 * 3 * 3 and {r["n_runs"] for r in summary} == {2}
    r = next(s for s in summary if s["testbed"] == "lqr" and s["algorithm"] == "gp" and s["iteration"] == 3)
    finals = [ex.read_run(tmp_path / f"lqr__gp__p{k}__s0.csv")[0][-1]["mean_return"] for k in (0, 1)]
    assert r["mean"] == pytest.approx(np.mean(finals), rel=1e-5)
    assert r["stderr"] == pytest.approx(np.std(finals, ddof=1) / np.sqrt(2), rel=1e-5)
    text = (tmp_path / "results.md").read_text()
    assert "### lqr" in text and "### cartpole" in text and "| ours |" in text and "gap" in text
    pngs = {os.path.basename(p) for p in info["figures"]}
    assert {"fig2b_lqr.png", "fig2c_cartpole.png", "fig3a_cartpole_memory.png"} <= pngs
    for p in info["figures"]:
        assert os.path.getsize(p) > 5000


def test_quick_variant_end_to_end(tmp_path):
    """``isps reproduce --quick`` (the CI smoke test): every output, in well under 3 minutes."""
    out = tmp_path / "quick"
    proc = subprocess.run([sys.executable, "-m", "isps_ros.cli", "reproduce", "--quick", "--out", str(out)],
                          cwd=ROOT, env={**os.environ, "PYTHONPATH": ROOT}, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    assert "ETA" in proc.stderr and "wall time" in proc.stdout
    runs = sorted(out.glob("*__*__p*__s0.csv"))
    assert len(runs) == 2 * 3 * 2
    for p in runs:
        rows = _rows(p)
        assert len(rows) == 10 and [int(r["trials"]) for r in rows] == list(range(10, 101, 10))
        assert {"iteration", "trials", "mean_return", "theta_0"} <= set(rows[0])
        assert ("true_return" in rows[0]) == p.name.startswith("lqr")
        assert ("u_hat" in rows[0]) == ("__gp__" not in p.name)
    assert (out / "summary.csv").exists() and "100 trials" in (out / "results.md").read_text()
    for name in ("fig2b_lqr.png", "fig2c_cartpole.png"):
        assert (out / name).stat().st_size > 5000


def test_one_run_of_every_testbed_and_algorithm_goes_first():
    tasks = [("lqr", "ours", 0), ("lqr", "ours", 1), ("lqr", "gp", 0), ("lqr", "gp", 1), ("acrobot", "ours", 0),
             ("acrobot", "ours", 1)]
    assert ex.scouts_first(tasks) == [("lqr", "ours", 0), ("lqr", "gp", 0), ("acrobot", "ours", 0),
                                      ("lqr", "ours", 1), ("lqr", "gp", 1), ("acrobot", "ours", 1)]


def test_one_worker_is_also_a_spawned_process_with_one_blas_thread(monkeypatch, tmp_path):
    # a run's CSV must not depend on --workers: in process, a threaded BLAS sums in another order
    used = []
    real = ex.worker_pool

    def spy(workers):
        used.append(workers)
        return real(workers)

    monkeypatch.setattr(ex, "worker_pool", spy)
    cfg = ex.ExperimentConfig(testbeds=["lqr"], algorithms=["gp"], initial_policies=[0], iterations=2, workers=1,
                              out=str(tmp_path))
    assert ex.run_grid(cfg, log=lambda s: None)["ran"] == ["lqr__gp__p0__s0"]
    assert used == [1]


def test_grid_workers_get_one_blas_thread_and_the_parent_keeps_its_environment(monkeypatch):
    for k in ex.BLAS_THREAD_VARIABLES:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")  # set by the user: left alone
    with ex.worker_pool(2) as pool:
        seen = {k: pool.submit(os.getenv, k).result() for k in ex.BLAS_THREAD_VARIABLES}
    assert seen == {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "3"}
    assert "OPENBLAS_NUM_THREADS" not in os.environ and os.environ["MKL_NUM_THREADS"] == "3"


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return any(line.startswith("State:") and "Z" in line.split()[1] for line in f)  # exited, not reaped
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_grid_workers_end_when_the_parent_is_killed(tmp_path):
    # a parent stopped by SIGTERM runs no clean-up; its workers must not go on with the queued runs
    script = tmp_path / "parent.py"
    script.write_text(
        "import os, sys, time\n"
        "from isps_ros import experiment as ex\n\n"
        "def nap(seconds):\n"
        "    print(os.getpid(), flush=True)\n"
        "    time.sleep(seconds)\n\n"
        "if __name__ == '__main__':\n"
        "    with ex.worker_pool(2) as pool:\n"
        "        futures = [pool.submit(nap, 120) for _ in range(4)]\n"
        "        time.sleep(300)\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ex.Path(ex.__file__).resolve().parent.parent),
                                                        os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=env,
                            cwd=str(tmp_path))
    workers = []
    try:
        workers += [int(proc.stdout.readline()) for _ in range(2)]
        assert len(set(workers)) == 2 and proc.pid not in workers
        proc.terminate()
        proc.wait(timeout=30)
        deadline = time.monotonic() + 15
        while not all(_gone(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert all(_gone(p) for p in workers), "a worker outlived its parent"
    finally:
        proc.kill()
        for p in workers:
            if not _gone(p):
                os.kill(p, 9)
