"""Tests of run_all.py: the statistics, the CLI, and --quick end to end (with a resume)."""
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest

import run_all

HERE = Path(__file__).parent
QUICK_PAPER = run_all.in_world(run_all.QUICK, "paper")


# ---------------------------------------------------------------- statistics

def test_permutation_test_exact_known_answers():
    rng = np.random.default_rng(0)
    # fully separated groups of 5: only the observed split and its mirror are as extreme
    assert run_all.permutation_test([1, 2, 3, 4, 5], [6, 7, 8, 9, 10], rng) == pytest.approx(2 / 252)
    # identical groups: every split is at least as extreme
    assert run_all.permutation_test([1, 2, 3], [1, 2, 3], rng) == 1.0


def test_permutation_test_is_exact_at_ten_seeds_against_ten():
    rng = np.random.default_rng(4)
    # 10 vs 10 fully separated: 2 of the C(20, 10) = 184,756 splits, exactly (Monte Carlo
    # with 100,000 permutations could only give a multiple of 1/100,001)
    assert run_all.permutation_is_exact(10, 10) and not run_all.permutation_is_exact(20, 20)
    p = run_all.permutation_test(np.arange(10.0), np.arange(10.0) + 100, rng)
    assert p == pytest.approx(2 / 184_756, rel=1e-12)


def test_permutation_test_monte_carlo_agrees_with_exact():
    rng = np.random.default_rng(1)
    a, b = rng.normal(0, 1, 8), rng.normal(1, 1, 8)              # C(16, 8) = 12870 splits
    exact = run_all.permutation_test(a, b, rng)
    mc = run_all.permutation_test(a, b, rng, n_perm=5000)
    assert abs(exact - mc) < 0.02
    assert 0 < exact < 0.2
    a, b = rng.normal(0, 1, 20), rng.normal(0.5, 1, 20)          # C(40, 20): Monte Carlo only
    p = run_all.permutation_test(a, b, rng)
    assert 1 / 100_001 <= p <= 1


def test_permutation_tests_on_unequal_groups_and_their_monte_carlo_branches():
    rng = np.random.default_rng(5)
    # 2 against 3: of the C(5, 2) = 10 splits, {1, 2} and {4, 5} are as extreme as the observed one
    assert run_all.permutation_test([1, 2], [3, 4, 5], rng) == pytest.approx(2 / 10)
    # 12 against 9 has C(21, 9) = 293,930 splits: sampled; the test enumerates them all itself
    a, b = rng.normal(0, 1, 12), rng.normal(0.8, 1, 9)
    assert not run_all.permutation_is_exact(12, 9)
    pooled = np.concatenate([a, b])
    idx = np.array(list(combinations(range(21), 12)))
    diffs = np.abs(pooled[idx].mean(1) - (pooled.sum() - pooled[idx].sum(1)) / 9)
    exact = np.mean(diffs >= abs(a.mean() - b.mean()) - 1e-9)
    assert 0.01 < exact < 0.9 and run_all.permutation_test(a, b, rng) == pytest.approx(exact, abs=0.004)
    # 18 paired differences have 2^18 = 262,144 sign patterns: sampled; enumerated here
    d = rng.normal(0.5, 1, 18)
    signs = 1 - 2 * ((np.arange(2 ** 18)[:, None] >> np.arange(18)) & 1)
    exact = np.mean(np.abs(signs @ d / 18) >= abs(d.mean()) - 1e-9)
    assert 0.01 < exact < 0.9 and run_all.paired_permutation_test(d, rng) == pytest.approx(exact, abs=0.004)


def test_t_quantile_known_answers():
    for df, t in ((1, 12.7062047), (2, 4.3026527), (9, 2.2621572), (19, 2.0930241), (1000, 1.9623391)):
        assert run_all.t_quantile(0.975, df) == pytest.approx(t, abs=1e-6)


def percentile_bootstrap(x, rng, n_boot=2000, level=0.95):
    means = x[rng.integers(0, x.size, size=(n_boot, x.size))].mean(axis=1)
    return np.quantile(means, [(1 - level) / 2, (1 + level) / 2])


def test_t_interval_covers_95_percent_at_ten_seeds():
    rng = np.random.default_rng(2)
    assert run_all.t_interval(np.full(10, 3.0)) == (3.0, 3.0)
    assert all(np.isnan(run_all.t_interval([1.0])))
    n_trials, t_hits, boot_hits = 4000, 0, 0
    for _ in range(n_trials):
        x = rng.normal(0, 1, 10)
        lo, hi = run_all.t_interval(x)
        t_hits += lo <= 0 <= hi
        if _ < 1000:
            blo, bhi = percentile_bootstrap(x, rng)
            boot_hits += blo <= 0 <= bhi
    # binomial standard error at 4000 trials: 0.0034; a 90% interval would cover ~0.90
    assert 0.94 <= t_hits / n_trials <= 0.96
    assert boot_hits / 1000 < 0.93          # why not the percentile bootstrap: it runs narrow at n = 10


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


def fake_result(model, setting, seed, mean, physics="paper", episodes="e"):
    rid = f"{model}-{setting}-s{seed}" if setting != "-" else f"{model}-s{seed}"
    return {"version": run_all.RESULT_VERSION, "id": rid, "times": {},
            "config": {"model": model, "setting": setting, "seed": seed, "physics": physics},
            "eval": {"mean": mean, "episodes": f"{episodes}{seed}"}, "n_params": 0}


def table_cells(md, section, first):
    """The cells of the row starting with `first` in a markdown section of table.md."""
    part = md[md.index(section):]
    line = next(l for l in part.splitlines() if l.startswith(f"| {first} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_table1_from_known_numbers(tmp_path):
    # SMAWM 40, 41, 42 and WM 30, 31, 32 over seeds 0-2; AE and WM-z15 in between
    base = {"wm": 30.0, "wm_z15": 33.0, "ae": 35.0, "smawm": 40.0}
    results = [fake_result(m, s, k, b + k) for m, b in base.items() for s in run_all.SETTINGS for k in range(3)]
    rows = run_all.summarize(results)
    md = run_all.write_tables(rows, {}, str(tmp_path), "paper")
    half = 4.302652729749468 / np.sqrt(3)           # the t-interval of (40, 41, 42): 41 +- t(0.975, 2) / sqrt(3)
    cells = table_cells(md, "## Table 1", "Random Actions")
    assert cells[1].startswith("31.0 [") and cells[2] == f"41.0 [{41 - half:.1f}, {41 + half:.1f}]"
    lo, hi = run_all.t_interval([40.0, 41.0, 42.0])
    assert (lo, hi) == pytest.approx((41 - half, 41 + half))
    assert cells[3] == "+10.0"                       # SMAWM - WM, not WM - SMAWM
    assert cells[4] == f"{2 / 20:.3f}"               # separated 3 vs 3: 2 of C(6, 3) = 20 splits
    assert cells[5] == f"{2 / 8:.3f}"                # every paired difference +10: 2 of 2^3 sign patterns
    controls = table_cells(md, "## Controls", "Random Actions")
    assert controls[3] == "+5.0" and controls[6] == "+7.0"      # SMAWM - AE, SMAWM - WM-z15
    csv_rows = {(r["model"], r["setting"]): r for r in csv.DictReader(open(tmp_path / "table.csv"))}
    wm = csv_rows[("wm", "random")]
    assert wm["physics"] == "paper" and float(wm["improvement"]) == 10.0 and float(wm["p_value"]) == 0.1
    assert md.startswith("# Results in the paper world")          # a full sweep's table: no smoke line


def test_policies_of_a_seed_must_play_the_same_episodes():
    same = [fake_result(m, "random", k, 1.0) for m in ("wm", "smawm") for k in range(2)]
    run_all.check_same_episodes(same)
    other = same + [fake_result("ae", "random", 1, 1.0, episodes="x")]
    with pytest.raises(ValueError, match="seed 1: the runs played different held-out episodes"):
        run_all.summarize(other)


def test_prediction_table_has_persistence_and_says_where_each_model_beats_it():
    pred = {("smawm", "random"): np.array([[0.1, 0.5]]), ("wm", "random"): np.array([[0.2, 0.1], [0.4, 0.1]]),
            ("persistence", "-"): np.array([[0.2, 0.4]])}
    md = "\n".join(run_all.prediction_table(pred))
    assert table_cells(md, "## Open-loop", "SMAWM")[-1] == "1"
    assert table_cells(md, "## Open-loop", "WM")[-1] == "2"
    assert table_cells(md, "## Open-loop", "persistence (o_{t+k} = o_t)")[2:4] == ["0.2000", "0.4000"]


def test_persistence_error_is_copying_the_last_frame():
    import envs
    held = envs.make_dataset("expert", 3, 10, seed=1)
    o, nxt = envs.learner_obs(held["obs"]), envs.learner_obs(held["next_obs"])
    by_hand = [np.mean([(nxt[e, t0 + k] - o[e, t0]) ** 2 for e in range(3) for t0 in (0, 5)]) for k in range(5)]
    assert run_all.persistence_error(held, 5) == pytest.approx(by_hand, rel=1e-6)


def write_results(out, results):
    for r in results:
        run_all.write_text(os.path.join(out, "runs", r["id"] + ".json"), json.dumps(r))


def planned(runs, mean_of):
    """Result files for planned runs, with known means and the same episodes per seed."""
    return [{"version": run_all.RESULT_VERSION, "id": r["id"], "config": r["config"], "times": {}, "n_params": 0,
             "eval": {"mean": mean_of(r["config"]), "ci95": 0.0, "episodes": f"e{r['config']['seed']}"}} for r in runs]


def test_the_table_holds_only_the_planned_runs(tmp_path, capsys):
    out = str(tmp_path)
    runs = run_all.plan_runs(["random"], [0, 1], run_all.in_world(run_all.QUICK, "paper"))
    write_results(out, planned(runs, lambda c: 10.0 + c["seed"]))
    stray = dict(planned(runs, lambda c: -153.0)[0], id="scripted_still-s2")     # another budget's file
    stray["config"] = dict(stray["config"], seed=2, budget="full")
    write_results(out, [stray])
    with open(os.path.join(out, "runs", "junk.json"), "w") as f:
        f.write("[1, 2, 3]")
    done, todo = run_all.split_done(runs, out)
    assert sorted(done) == sorted(r["id"] for r in runs) and not todo
    rows = {(r["model"], r["setting"]): r for r in run_all.summarize(list(done.values()))}
    assert rows[("scripted_still", "-")]["n_seeds"] == 2 and rows[("scripted_still", "-")]["mean"] == 10.5
    # aggregate re-plans from sweep.json, names the strays in one line, and leaves them out
    run_all.claim_folder(out, dict(kind="sweep", budget="quick", physics="paper", seeds=[0, 1], settings=["random"]))
    md = run_all.aggregate(out, gif=False)
    said = capsys.readouterr().out
    assert "left out 2 file(s)" in said and "junk.json, scripted_still-s2.json" in said
    assert table_cells(md, "## Reference learners", "scripted: still")[1].startswith("10.5 [")


@pytest.mark.parametrize("content", ["null", "[1, 2, 3]", "\"text\"", "{}", '{"version": 1}',
                                     '{"version": 1, "config": null, "eval": {}, "id": "x"}', "{not json"])
def test_load_result_survives_any_content(tmp_path, content):
    path = tmp_path / "r.json"
    path.write_text(content)
    assert run_all.load_result(str(path)) is None


def test_resume_reuses_only_results_of_the_same_config(tmp_path):
    out = str(tmp_path)
    runs = run_all.plan_runs(["random"], [0], run_all.in_world(run_all.QUICK, "paper"))
    results = planned(runs, lambda c: 1.0)
    results[0]["config"] = dict(results[0]["config"], eval_episodes=7)     # made with another config
    write_results(out, results)
    done, todo = run_all.split_done(runs, out)
    assert [r["id"] for r in todo] == [runs[0]["id"]] and len(done) == len(runs) - 1


def test_a_folder_holds_one_sweep(tmp_path):
    out = str(tmp_path)
    full = dict(kind="sweep", budget="full", physics="paper", seeds=[0], settings=["random"])
    run_all.claim_folder(out, full)
    run_all.claim_folder(out, dict(full, seeds=[0, 1, 2]))             # more seeds: the same sweep
    for other in (dict(full, budget="quick"), dict(full, physics="mpe2")):
        with pytest.raises(run_all.SweepMismatch, match="holds the full sweep in the paper world"):
            run_all.claim_folder(out, other)
    assert run_all.default_out("paper", quick=True) != run_all.default_out("paper")


def test_aggregate_refuses_a_folder_without_its_sweep_and_leaves_out_another_sweeps_files(tmp_path, capsys):
    out = str(tmp_path)
    runs = run_all.plan_runs(["random"], [0], run_all.in_world(run_all.QUICK, "paper"))
    write_results(out, planned(runs, lambda c: 1.0))
    other = planned(run_all.plan_runs(["random"], [1], run_all.in_world(run_all.FULL, "paper")), lambda c: 2.0)
    write_results(out, other)                        # copied in from another machine
    with pytest.raises(run_all.SweepMismatch, match="has no sweep.json of a sweep"):
        run_all.aggregate(out, gif=False)
    run_all.claim_folder(out, dict(kind="sweep", budget="quick", physics="paper", seeds=[0], settings=["random"]))
    run_all.aggregate(out, gif=False)
    assert f"left out {len(other)} file(s)" in capsys.readouterr().out


def test_stale_temps_of_the_runs_to_redo_are_removed(tmp_path):
    out = tmp_path
    for rel in ("models/smawm-random-s0.model.npz.ab12.tmp", "runs/smawm-random-s0.json.cd34.tmp",
                "models/wm-random-s0.model.npz.ef56.tmp", "models/smawm-random-s0.model.npz"):
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_text("x")
    run_all.remove_stale_temps(str(out), [{"id": "smawm-random-s0"}])
    left = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert left == ["models/smawm-random-s0.model.npz", "models/wm-random-s0.model.npz.ef56.tmp"]


def test_a_failing_aggregate_does_not_hide_the_failed_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(run_all, "run_sweep", lambda runs, out, workers: ({}, {"smawm-random-s0": "boom"}))
    monkeypatch.setattr(run_all, "get_dataset", lambda *a, **k: None)

    def broken(*a, **k):
        raise RuntimeError("no table")
    monkeypatch.setattr(run_all, "aggregate", broken)
    code = run_all.main(["--quick", "--out", str(tmp_path), "--seeds", "1"])
    err = capsys.readouterr().err
    assert code == 1
    assert "aggregate failed: RuntimeError: no table" in err and "1 run(s) FAILED" in err and "boom" in err


def test_fresh_clears_the_sweep_but_keeps_the_studies(tmp_path):
    for rel in ("runs/a.json", "models/a.npz", "table.md", "studies/planning/runs/b.json"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("x")
    run_all.clear_sweep(str(tmp_path))
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file()) == \
        ["studies/planning/runs/b.json"]
    run_all.clear_sweep(str(tmp_path / "missing"))            # nothing there: nothing to do


# ---------------------------------------------------------------- CLI

@pytest.mark.parametrize("flags", [["--seeds", "x"], ["--seeds", "0"], ["--seeds", "101"], ["--workers", "0"],
                                   ["--shard", "3/2"], ["--shard", "a"], ["--physics", "mpe1"]])
def test_bad_flags_are_argparse_errors(flags):
    p = subprocess.run([sys.executable, "run_all.py", *flags], cwd=HERE, capture_output=True, text=True)
    assert p.returncode == 2
    assert "error:" in p.stderr and "Traceback" not in p.stderr


def test_an_unusable_out_is_one_clear_line(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    p = subprocess.run([sys.executable, "run_all.py", "--quick", "--out", str(blocker / "results")], cwd=HERE,
                       capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().startswith("error: --out: cannot use") and len(p.stderr.strip().splitlines()) == 1


def test_plan_shards_partition_the_sweep():
    runs = run_all.plan_runs(run_all.SETTINGS, [0, 1], QUICK_PAPER)
    ids = [r["id"] for r in runs]
    assert len(ids) == len(set(ids))
    shards = [run_all.plan_runs(run_all.SETTINGS, [0, 1], QUICK_PAPER)[i::3] for i in range(3)]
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
    runs = run_all.plan_runs(run_all.SETTINGS, [0, 1], QUICK_PAPER)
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
    assert md.splitlines()[0] == run_all.SMOKE                  # a quick table says what it is, first
    for title in run_all.SETTING_TITLES.values():
        assert title in md
    for name in ("fig3_returns.png", "fig4_params.png", "fig5_prediction_error.png", "ppo_curves.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    assert (out / "best_smawm_episode.gif").read_bytes()[:4] == b"GIF8"
    for stage in ("[datasets]", "[runs]", "[aggregate]", "ETA"):
        assert stage in log
    assert {r["physics"] for r in rows} == {"paper"} and "paper physics" in log


def test_quick_policies_play_the_same_unseen_episodes(quick_run):
    import envs
    out, _ = quick_run
    results = [json.loads(p.read_text()) for p in (out / "runs").glob("*.json")]
    for seed in (0, 1):
        mine = [r for r in results if r["config"]["seed"] == seed]
        assert len({r["eval"]["episodes"] for r in mine}) == 1          # WM's included
        # the held-out episodes are none of the ones PPO trained on (seeded with the run's seed)
        ev = mine[0]["eval"]
        fresh = run_all.eval_result(ev["returns"], run_all.QUICK["eval_episodes"], ev["seed"], "paper")
        assert ev["episodes"] == fresh["episodes"]
        train = envs.Benchmark(num_envs=run_all.QUICK["ppo"]["num_envs"], physics="paper")
        train.reset(seed)
        held = envs.Benchmark(num_envs=run_all.QUICK["eval_episodes"], physics="paper")
        held.reset(ev["seed"])
        assert not np.isin(held.env.p_pos[:, 0, 0], train.env.p_pos[:, 0, 0]).any()


def copy_of_sweep(quick_run, tmp_path, name):
    """A copy of the finished quick sweep without its table, so a rerun must write the table anew."""
    out = tmp_path / name
    shutil.copytree(quick_run[0], out)
    for f in ("table.csv", "table.md"):
        (out / f).unlink()
    return out


def test_interrupted_run_resumes_to_the_same_table(quick_run, tmp_path):
    """Killed mid-sweep (the parent and its workers), the sweep resumes where it stopped and ends in the
    uninterrupted table. It starts from the finished sweep less seed 1's Random Actions world models."""
    out = copy_of_sweep(quick_run, tmp_path, "resumed")
    todo = [r["id"] for r in run_all.plan_runs(run_all.SETTINGS, [0, 1], QUICK_PAPER)
            if r["config"]["seed"] == 1 and r["config"]["setting"] == "random"]
    for rid in todo:
        for f in [out / "runs" / (rid + ".json"), *(out / "models").glob(rid + ".*")]:
            f.unlink()
    n_kept = len(list((out / "runs").glob("*.json")))
    p = quick(out, start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and len(list((out / "runs").glob("*.json"))) == n_kept:
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)
    p.communicate()
    n_before = len(list((out / "runs").glob("*.json")))
    assert n_kept < n_before < n_kept + len(todo)
    p = quick(out)
    log, _ = p.communicate(timeout=600)
    assert p.returncode == 0, log
    assert f"{n_before} already finished" in log
    assert (out / "table.csv").read_text() == (quick_run[0] / "table.csv").read_text()


def test_a_corrupted_result_and_a_truncated_model_file_redo_the_runs_that_own_them(quick_run, tmp_path):
    out = copy_of_sweep(quick_run, tmp_path, "copy")
    result = sorted((out / "runs").glob("scripted_*.json"))[0]
    result.write_text(result.read_text()[:50])                            # truncated: does not parse
    model = out / "models" / "smawm-random-s0.model.npz"                 # the GIF's SMAWM may be any seed's
    model.write_bytes(model.read_bytes()[:200])
    p = quick(out)
    log, _ = p.communicate(timeout=600)
    assert p.returncode == 0, log
    assert "smawm-random-s0: its file models/smawm-random-s0.model.npz" in log and "the run is redone" in log
    assert "2 to run" in log and "aggregate failed" not in log
    assert (out / "table.csv").read_text() == (quick_run[0] / "table.csv").read_text()
    for f in (out / "runs" / "smawm-random-s0.json", model, out / "table.md"):
        assert oct(f.stat().st_mode & 0o777) == "0o644", f            # readable by the group and others


def test_a_failing_run_is_reported_and_the_others_kept(tmp_path, monkeypatch, capsys):
    out = tmp_path / "failing"
    victim = "smawm-random-s0"
    (out / "models" / (victim + ".model.npz")).mkdir(parents=True)   # saving the model will fail
    plan = run_all.plan_runs                                          # seed 0 on Random Actions only
    monkeypatch.setattr(run_all, "plan_runs", lambda settings, seeds, budget: plan(("random",), seeds, budget))
    code = run_all.main(["--quick", "--out", str(out), "--seeds", "1"])
    log = "".join(capsys.readouterr())
    assert code == 1, log
    assert f"{victim}: FAILED" in log and "run(s) FAILED" in log
    assert "IsADirectoryError" in log or "Errno" in log                # and why
    runs = run_all.plan_runs(("random",), [0], QUICK_PAPER)
    finished = {f.stem for f in (out / "runs").glob("*.json")}
    assert finished == {r["id"] for r in runs} - {victim}
    assert (out / "table.md").exists()


@pytest.mark.parametrize("tool, args, package", [("compare_mpe2.py", [], "mpe2"), ("compare_torch.py", [], "torch"),
                                                 ("compare_sb3.py", [], "stable_baselines3"),
                                                 ("record_fixtures.py", ["mpe2"], "mpe2")])
def test_dev_tools_skip_cleanly_without_their_package(tool, args, package):
    import importlib.util
    if importlib.util.find_spec(package) is not None:
        pytest.skip(f"{package} is installed here: the tool would run for real")
    root = os.path.dirname(os.path.abspath(run_all.__file__))
    done = subprocess.run([sys.executable, os.path.join(root, "tools", tool), *args], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "not installed" in done.stdout and "skipped" in done.stdout


def test_the_core_imports_no_extension_and_no_module_imports_in_a_circle():
    """The five core files are the paper: they import none of extensions/; nothing imports in a circle."""
    import ast
    root = Path(__file__).parent
    core = ("envs", "smawm", "baselines", "ppo", "run_all")
    files = {p.stem: p for p in root.glob("*.py") if not p.stem.startswith("test_")}
    files.update({f"extensions.{p.stem}": p for p in (root / "extensions").glob("*.py")
                  if not p.stem.startswith("test_")})
    assert set(core) <= set(files) and "extensions.__main__" in files
    assert not set(files) - set(core) - {m for m in files if m.startswith("extensions.")}, "a module outside both"
    imports = {}
    for name, path in files.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                found |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        imports[name] = {m for m in found if m in files}
    for name in core:
        assert not any(m.startswith("extensions") for m in imports[name]), (name, imports[name])

    def reaches(start, target, seen=()):
        return any(m == target or (m not in seen and reaches(m, target, seen + (m,))) for m in imports[start])
    circles = [name for name in files if reaches(name, name)]
    assert not circles, f"modules that import themselves through others: {circles}"


@pytest.mark.parametrize("argv, flag", [(["--quick", "params"], "--quick"), (["--seeds", "3", "aggregate"], "--seeds"),
                                        (["--fresh", "aggregate"], "--fresh")])
def test_a_sweep_option_before_a_command_that_ignores_it_is_refused(argv, flag, capsys):
    with pytest.raises(SystemExit) as e:
        run_all.main(argv)
    assert e.value.code == 2 and f"{flag} has no effect on '{argv[-1]}'" in capsys.readouterr().err


def test_every_relative_link_in_the_readme_and_docs_resolves():
    import re
    root = Path(__file__).parent
    broken = []
    for md in [root / "README.md", *sorted((root / "docs").rglob("*.md"))]:
        for target in re.findall(r"\]\(([^)\s]+)\)", md.read_text()):
            path = target.split("#")[0]
            if path and not re.match(r"[a-z]+://|mailto:", path) and not (md.parent / path).exists():
                broken.append(f"{md.relative_to(root)} -> {target}")
    assert not broken, broken


def test_the_readmes_python_api_runs_and_its_gradient_check_passes(capsys, monkeypatch, tmp_path):
    import re
    code = re.search(r"```python\n(.*?)```", (Path(__file__).parent / "README.md").read_text(), re.S).group(1)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {})
    assert float(capsys.readouterr().out.strip().splitlines()[-1]) < 1e-6


def test_the_readme_is_at_most_300_lines_and_no_function_is_over_60():
    import ast
    root = Path(__file__).parent
    assert len((root / "README.md").read_text().splitlines()) <= 300
    long = [f"{path.name}:{node.name} ({node.end_lineno - node.lineno + 1})"
            for path in [*root.glob("*.py"), *(root / "extensions").glob("*.py")] if not path.name.startswith("test_")
            for node in ast.walk(ast.parse(path.read_text())) if isinstance(node, ast.FunctionDef)
            and node.end_lineno - node.lineno + 1 > 60]
    assert not long, long
