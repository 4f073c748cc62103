"""Tests of run_all.py: the statistics, the CLI, and --quick end to end (with a resume)."""
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import run_all

HERE = Path(__file__).parent


# ---------------------------------------------------------------- statistics

def test_permutation_test_exact_known_answers():
    rng = np.random.default_rng(0)
    # fully separated groups of 5: only the observed split and its mirror are as extreme
    assert run_all.permutation_test([1, 2, 3, 4, 5], [6, 7, 8, 9, 10], rng) == pytest.approx(2 / 252)
    # identical groups: every split is at least as extreme
    assert run_all.permutation_test([1, 2, 3], [1, 2, 3], rng) == 1.0


def test_permutation_test_monte_carlo_agrees_with_exact():
    rng = np.random.default_rng(1)
    a, b = rng.normal(0, 1, 8), rng.normal(1, 1, 8)              # C(16, 8) = 12870 splits
    exact = run_all.permutation_test(a, b, rng)
    mc = run_all.permutation_test(a, b, rng, n_perm=5000)        # forces the Monte Carlo branch
    assert abs(exact - mc) < 0.02
    assert 0 < exact < 0.2


def test_bootstrap_ci_known_answers():
    rng = np.random.default_rng(2)
    assert run_all.bootstrap_ci(np.full(10, 3.0), rng) == (3.0, 3.0)
    # coverage of the true mean of N(0, 1) samples of 30: close to 95%
    hits = 0
    for _ in range(300):
        lo, hi = run_all.bootstrap_ci(rng.normal(0, 1, 30), rng, n_boot=2000)
        hits += lo <= 0 <= hi
    assert 0.88 <= hits / 300 <= 0.99
    # the width of the CI of a mean shrinks like 1/sqrt(n)
    lo1, hi1 = run_all.bootstrap_ci(rng.normal(0, 1, 100), rng)
    lo2, hi2 = run_all.bootstrap_ci(rng.normal(0, 1, 1600), rng)
    assert 2.5 < (hi1 - lo1) / (hi2 - lo2) < 6.0


def test_paired_permutation_test_exact_known_answers():
    rng = np.random.default_rng(3)
    # 5 positive differences: only all-plus and all-minus of the 32 sign patterns are as extreme
    assert run_all.paired_permutation_test([1, 2, 3, 4, 5], rng) == pytest.approx(2 / 32)
    assert run_all.paired_permutation_test([0, 0, 0], rng) == 1.0
    d = rng.normal(0.5, 1, 12)                                   # 4096 patterns: exact
    assert abs(run_all.paired_permutation_test(d, rng) - run_all.paired_permutation_test(d, rng, n_perm=3000)) < 0.03
    # pairing matters: a shared per-seed offset hides the difference from the unpaired test
    base = rng.normal(0, 10, 8)
    a, b = base + 1.0 + rng.normal(0, 0.1, 8), base
    assert run_all.paired_permutation_test(a - b, rng) < 0.01 < run_all.permutation_test(a, b, rng)


def test_prediction_error_of_a_perfect_and_a_still_predictor():
    import envs
    held = envs.make_dataset("expert", 4, 20, seed=5)
    obs, nxt = envs.learner_obs(held["obs"]), envs.learner_obs(held["next_obs"])
    # windows are episode-major, one every 5 steps: built here the slow way
    windows = [(e, t0) for e in range(4) for t0 in range(0, 16, 5)]

    def perfect(o0, acts):
        assert np.array_equal(o0, np.array([obs[e, t0] for e, t0 in windows]))
        assert np.array_equal(acts, np.array([held["actions"][e, t0:t0 + 5] for e, t0 in windows]))
        return np.array([nxt[e, t0:t0 + 5] for e, t0 in windows])

    assert np.allclose(run_all.prediction_error(perfect, held, 5), 0)
    still = run_all.prediction_error(lambda o0, a: np.repeat(o0[:, None], a.shape[1], 1), held, 5)
    assert np.all(np.diff(still) > 0)          # things move: the error of "nothing moves" grows


def fake_result(model, setting, seed, mean):
    return {"version": run_all.RESULT_VERSION, "id": f"{model}-{setting}-s{seed}", "times": {},
            "config": {"model": model, "setting": setting, "seed": seed}, "eval": {"mean": mean}, "n_params": 0}


def test_planning_rows_join_the_main_table(tmp_path):
    main = [fake_result(m, s, k, base + k) for m, base in (("wm", 30.0), ("smawm", 40.0))
            for s in run_all.SETTINGS for k in range(3)]
    md = run_all.write_tables(run_all.summarize(main), {}, str(tmp_path))
    assert "No planning runs beside this sweep" in md and "mpc_" not in (tmp_path / "table.csv").read_text()
    planning = [fake_result(m, s, k, base + k) for m, base in (("mpc_smawm", 5.0), ("mpc_smawm_none", 6.0),
                                                                 ("mpc_wm", 8.0))
                for s in run_all.SETTINGS for k in range(3)] + [fake_result("mpc_sim", "-", k, 60.0 + k) for k in range(3)]
    for r in planning:                           # where `study planning` keeps its runs, beside the sweep's
        run_all.write_json_atomic(os.path.join(run_all.study_folder(str(tmp_path), "planning"), "runs",
                                               r["id"] + ".json"), r)
    got = run_all.planning_results(str(tmp_path))
    assert sorted(r["id"] for r in got) == sorted(r["id"] for r in planning)
    md = run_all.write_tables(run_all.summarize(main + got), {}, str(tmp_path))
    section = md[md.index("## Planning"):]
    for s in run_all.SETTINGS:      # PPO-WM, PPO-SMAWM, MPC-SMAWM, MPC-SMAWM-none, MPC-WM: seed means
        cells = next(l for l in section.splitlines() if l.startswith(f"| {run_all.SETTING_TITLES[s]} |")).split(" | ")
        assert [c.split(" [")[0] for c in cells[1:6]] == ["31.0", "41.0", "6.0", "7.0", "9.0"] and cells[6] == "3 |"
    assert "MPC-simulator (no world model to learn): 61.0" in md
    rows = list(csv.DictReader(open(tmp_path / "table.csv")))
    assert {(r["model"], r["setting"]) for r in rows if r["model"].startswith("mpc_")} == \
        {(m, s) for m in ("mpc_smawm", "mpc_smawm_none", "mpc_wm") for s in run_all.SETTINGS} | {("mpc_sim", "-")}


def test_fresh_clears_the_sweep_but_keeps_the_studies(tmp_path):
    for rel in ("runs/a.json", "models/a.npz", "table.md", "studies/planning/runs/b.json"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("x")
    run_all.clear_sweep(str(tmp_path))
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file()) == \
        ["studies/planning/runs/b.json"]
    run_all.clear_sweep(str(tmp_path / "missing"))            # nothing there: nothing to do


# ---------------------------------------------------------------- CLI

@pytest.mark.parametrize("flags", [["--seeds", "x"], ["--settings", "nope"], ["--workers", "0"],
                                   ["--shard", "3/2"], ["--shard", "a"]])
def test_bad_flags_are_argparse_errors(flags):
    p = subprocess.run([sys.executable, "run_all.py", *flags], cwd=HERE, capture_output=True, text=True)
    assert p.returncode == 2
    assert "error:" in p.stderr and "Traceback" not in p.stderr


def test_plan_shards_partition_the_sweep():
    runs = run_all.plan_runs(run_all.SETTINGS, [0, 1], run_all.QUICK)
    ids = [r["id"] for r in runs]
    assert len(ids) == len(set(ids))
    shards = [run_all.plan_runs(run_all.SETTINGS, [0, 1], run_all.QUICK)[i::3] for i in range(3)]
    assert sorted(r["id"] for s in shards for r in s) == sorted(ids)
    # every model of the protocol is there, for every seed
    models = {r["config"]["model"] for r in runs}
    assert {"wm", "smawm", "smawm_1850", "smawm_2110", "ppo_raw", "scripted_follow_goal"} <= models


# ---------------------------------------------------------------- --quick end to end

def quick(out, *extra, **kw):
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.Popen([sys.executable, "run_all.py", "--quick", "--out", str(out), *extra],
                            cwd=HERE, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, **kw)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    p = quick(out)
    log, _ = p.communicate(timeout=600)
    assert p.returncode == 0, log
    return out, log


def test_quick_writes_every_output(quick_run):
    out, log = quick_run
    runs = run_all.plan_runs(run_all.SETTINGS, [0, 1], run_all.QUICK)
    for r in runs:
        result = json.loads((out / "runs" / (r["id"] + ".json")).read_text())
        assert result["config"] == r["config"]
        assert np.isfinite(result["eval"]["mean"])
        assert len(result["eval"]["returns"]) == run_all.QUICK["eval_episodes"]
    rows = list(csv.DictReader(open(out / "table.csv")))
    got = {(r["model"], r["setting"]) for r in rows}
    want = {(r["config"]["model"], r["config"]["setting"]) for r in runs}
    assert got == want
    md = (out / "table.md").read_text()
    for title in run_all.SETTING_TITLES.values():
        assert title in md
    for name in ("fig3_returns.png", "fig4_params.png", "fig5_prediction_error.png", "ppo_curves.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    assert (out / "best_smawm_episode.gif").read_bytes()[:4] == b"GIF8"
    for stage in ("[datasets]", "[runs]", "[aggregate]", "ETA"):
        assert stage in log


def test_interrupted_run_resumes_to_the_same_table(quick_run, tmp_path):
    out_full, _ = quick_run
    out = tmp_path / "resumed"
    p = quick(out, start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and not list((out / "runs").glob("*.json")):
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)              # the parent and its workers, mid-sweep
    p.communicate()
    n_before = len(list((out / "runs").glob("*.json")))
    assert 1 <= n_before < len(run_all.plan_runs(run_all.SETTINGS, [0, 1], run_all.QUICK))
    p = quick(out)
    log, _ = p.communicate(timeout=600)
    assert p.returncode == 0, log
    assert f"{n_before} already finished" in log
    assert (out / "table.csv").read_text() == (out_full / "table.csv").read_text()


def test_a_corrupted_result_is_recomputed(quick_run, tmp_path):
    import shutil
    out_full, _ = quick_run
    out = tmp_path / "copy"
    shutil.copytree(out_full, out)
    victim = sorted((out / "runs").glob("scripted_*.json"))[0]
    victim.write_text(victim.read_text()[:50])          # truncated: does not parse
    p = quick(out)
    log, _ = p.communicate(timeout=600)
    assert p.returncode == 0, log
    assert "1 to run" in log
    assert (out / "table.csv").read_text() == (out_full / "table.csv").read_text()


def test_a_failing_run_is_reported_and_the_others_kept(tmp_path):
    out = tmp_path / "failing"
    victim = "smawm-random-s0"
    (out / "models" / (victim + ".model.npz")).mkdir(parents=True)   # saving the model will fail
    p = quick(out, "--seeds", "1", "--settings", "random")          # seed 0 only
    log, _ = p.communicate(timeout=600)
    assert p.returncode == 1, log
    assert f"{victim}: FAILED" in log and "run(s) FAILED" in log
    assert "IsADirectoryError" in log or "Errno" in log                # and why
    runs = run_all.plan_runs(("random",), [0], run_all.QUICK)
    finished = {f.stem for f in (out / "runs").glob("*.json")}
    assert finished == {r["id"] for r in runs} - {victim}
    assert (out / "table.md").exists()
