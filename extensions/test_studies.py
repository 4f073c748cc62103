"""Tests of the studies (python -m extensions NAME): their plans, every study's --quick form end to end
(table, CSV, figure), and the reports' numbers on made-up results."""
import csv
import json
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

import envs
import ppo
import run_all
from extensions import common, imagination, planning, studies


# ---------------------------------------------------------------- the plans

def test_study_plans_have_unique_ids():
    for budget in (studies.STUDY_FULL, studies.STUDY_QUICK):
        for name, (plan, _, _) in studies.STUDIES.items():
            runs = plan(run_all.in_world(budget, "paper"))
            assert runs and len({r["id"] for r in runs}) == len(runs), name


# ---------------------------------------------------------------- every study's --quick form, end to end

@pytest.mark.parametrize("name", list(studies.STUDIES))
def test_study_quick_end_to_end(name, tmp_path, capsys):
    out = tmp_path / name
    assert studies.run_study(name, quick=True, out=str(out), workers=2) == 0
    for ext in ("md", "csv", "png"):
        assert (out / f"study_{name}.{ext}").stat().st_size > 0, ext
    assert (out / f"study_{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / f"study_{name}.md").read_text()
    assert md.startswith(run_all.SMOKE + "\n\n# Study") and "|---|" in md and "nan" not in md   # a smoke test
    prose = [l for l in md.splitlines()[3:] if l and not l.startswith(("|", "#", "physics: "))]
    assert not prose, prose                                    # tables only, no generated sentences
    rows = _csv(out / f"study_{name}.csv")
    assert rows and list(rows[0]) == ["physics", *common.ROW_COLS] and {r["physics"] for r in rows} == {"paper"}
    kinds = {r["kind"] for r in rows}
    assert all(f"## {k}" in md for k in kinds)
    if name.startswith("planning"):     # the machine-readable returns: one row per controller and setting
        summary = _csv(out / f"{name}_summary.csv")
        assert list(summary[0]) == ["controller", "setting", "physics", "n_seeds", "mean", "ci_lo", "ci_hi"]
        planners = ["mpc_plan"] if name == "planning" else studies.STUDY_QUICK["ablation_rows"]
        want = {(v, "+".join(dict(planning.PLANNER, **planning.PLANNER_VARIANTS[v])["data"])) for v in planners}
        if name == "planning_paper":
            want = {(c, s) for c in planning.PAPER_MODELS for s in run_all.SETTINGS}
            assert {"opponent head - none", "opponent accuracy", "mse (others predicted)", "corr"} <= kinds
        if name == "planning":           # the same planner with the others' true a_{t-1}, a peek
            want |= {(v + "_true_history", setting) for v, setting in want}
            assert {"true a_{t-1} - the learner's view", "/ best simulator", "- best simulator", "correlation",
                    "step-10 mse", "ms per MPC step (100 worlds)"} <= kinds
            assert {r["what"] for r in rows if r["kind"] == "correlation"} == {"planner", *planning.PARTS}
        if name == "planning_ablation":     # the quick form: the rows whose runs and report take their own paths
            assert {r["model"] for r in rows if r["kind"] == "- the planner"} == set(planners) - {"mpc_plan"}
        assert {(r["controller"], r["setting"]) for r in summary} == want | {(m, "-") for m in planning.SIMULATORS}
        assert all(r["physics"] == "paper" and float(r["ci_lo"]) <= float(r["mean"]) <= float(r["ci_hi"])
                   for r in summary)
    if name == "imagination":       # every agent and budget, p only against PPO tuned for it
        sample = _csv(out / "sample_efficiency.csv")
        assert list(sample[0]) == list(imagination.SAMPLE_COLS)
        cut_short = [a for a in imagination.DYNA_AGENTS if a != "dyna_wm"]       # the SMAWM loops at 500 steps
        assert sorted((r["agent"], int(r["real_steps"])) for r in sample) == sorted(
            [(a, 1000) for a in imagination.DYNA_AGENTS] + [(a, 500) for a in cut_short] + [
                ("ppo_raw", 4096), ("ppo_raw", 8192), ("ppo_tuned", 2500), ("mpc_plan", 2500)])
        assert [r["agent"] for r in sample if r["p_vs_ppo_tuned"] != ""] == ["mpc_plan"]   # the one at 2,500
        assert {"real return", "imagined return", "seconds"} <= kinds
    if name == "ppo_tuning":
        assert len(_csv(out / "ppo_tuning_winners.csv")) == 2                  # one per budget
    if name == "dyna_settings":     # resumable: a rerun finds every run finished
        capsys.readouterr()
        assert studies.run_study(name, quick=True, out=str(out), workers=1) == 0
        assert "0 to run" in capsys.readouterr().out


def test_the_command_runs_a_study_with_its_options_and_bench_by_name(monkeypatch, capsys):
    from extensions import __main__ as cli, bench
    seen = []
    monkeypatch.setattr(studies, "run_study", lambda *a: seen.append(a) or 0)
    assert cli.main(["imagination", "--quick", "--physics", "mpe2"]) == 0
    assert seen == [("imagination", True, "mpe2", None, None, False, False)]
    assert cli.main(["planning", "--aggregate", "--out", "somewhere"]) == 0
    assert seen[1] == ("planning", False, "paper", "somewhere", None, False, True)
    assert set(bench.BENCHES) == {"envs", "smawm", "mpc"}
    assert cli.main(["bench", "nope"]) == 2
    assert "unknown benchmark(s) ['nope']" in capsys.readouterr().err


# ---------------------------------------------------------------- reports: numbers on made-up results

def _fake(model, seed, mean, **config):
    """A finished run as a report reads it: its config, its evaluation's mean, its times."""
    return {"config": dict(dict(model=model, seed=seed, setting="-"), **config), "eval": {"mean": float(mean)},
            "times": {"total": 1.0, "planning": 1.0}}


def _csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def _row(rows, kind, **keys):
    """The one row of `kind` whose fields match keys."""
    found = [r for r in rows if r["kind"] == kind and all(r[k] == v for k, v in keys.items())]
    assert len(found) == 1, (kind, keys, found)
    return found[0]


def test_the_report_rows_are_each_statistic_of_its_seeds(tmp_path):
    x, y = np.array([1.0, 2.0, 4.0]), np.array([2.0, 2.0, 2.0])
    r = common.stat("return", x, model="m")
    assert (r["mean"], r["n_seeds"]) == (pytest.approx(7 / 3), 3) and r["ci_lo"] < 7 / 3 < r["ci_hi"]
    assert (r["ci_lo"], r["ci_hi"]) == pytest.approx(run_all.t_interval(x))         # not swapped
    assert r["p"] == ""                                                          # no pair, no test
    d = common.stat("- ref", x, minus=y)
    assert d["mean"] == pytest.approx(1 / 3) and d["p"] == pytest.approx(1.0)      # x - y, not y - x
    assert common.stat("- ref", x + 10, minus=y)["p"] == pytest.approx(2 / 8)      # 3 positive differences
    assert (d["ci_lo"], d["ci_hi"]) == pytest.approx(run_all.t_interval(x - y))    # the differences' interval
    md = common.write_report(str(tmp_path), "t", "a test", [r, d])
    assert "## return" in md and "## - ref" in md and "| m | 3 | 2.3333 |" in md
    assert _csv(tmp_path / "study_t.csv")[1]["kind"] == "- ref"


def test_sample_efficiency_pairs_each_agent_with_ppo_tuned_at_its_budget(tmp_path):
    ppo_cfg = lambda steps: dict(ppo=dict(total_steps=steps, num_envs=4, rollout_len=16), real_steps=steps)
    results = []
    for s in range(6):
        results += [_fake("ppo_tuned", s, 40 + s, variant="5k", **ppo_cfg(5000)),
                    _fake("ppo_tuned", s, 60 + 2 * s, variant="50k", **ppo_cfg(50_000)),
                    _fake("ppo_raw", s, 50, variant="50k", **ppo_cfg(50_000)),
                    _fake("dyna_smawm", s, 60 + 2 * s + (3 if s < 5 else -1), dyna={}, real_steps=50_000)]
    g = common.groups(results, lambda c: (c["model"], c.get("variant", "")))
    rows = {(r["agent"], r["real_steps"]): r for r in imagination.sample_efficiency_rows(g, np.random.default_rng(0))}
    assert set(rows) == {("ppo_tuned", 5000), ("ppo_tuned", 50_000), ("ppo_raw", 50_000), ("dyna_smawm", 50_000)}
    dyna = rows[("dyna_smawm", 50_000)]
    # paired on seeds with PPO tuned at 50k (differences +3 x 5, -1): 4 of 64 sign patterns are as extreme
    assert dyna["p_vs_ppo_tuned"] == pytest.approx(4 / 64)
    assert dyna["mean"] == pytest.approx(np.mean([60 + 2 * s + (3 if s < 5 else -1) for s in range(6)]))
    assert dyna["ci_lo"] < dyna["mean"] < dyna["ci_hi"]
    assert all(rows[k]["p_vs_ppo_tuned"] == "" for k in rows if k[0].startswith("ppo"))
    assert rows[("ppo_tuned", 5000)]["mean"] == pytest.approx(42.5) and rows[("ppo_tuned", 5000)]["n_seeds"] == 6


def test_ppo_tuning_keeps_each_budgets_best_config(tmp_path):
    grid = dict(num_envs=(4, 8), rollout_len=(16,), epochs=(3,), lr=(1e-3,), anneal_lr=(True,))
    results = []
    for steps in (2500, 5000):
        for name, v in imagination.ppo_grid(steps, grid, (8, 80)).items():
            for s in (100, 101):                   # the 8-world config wins at 5k, the 4-world one at 2.5k
                mean = 30 + s - 100 + (5 if (v["num_envs"] == 8) == (steps == 5000) else 0)
                cfg = {**asdict(ppo.PPOConfig()), **v, "total_steps": steps}
                results.append(_fake("ppo_raw", s, mean, variant=name, ppo=cfg, real_steps=steps))
    assert list(imagination.ppo_grid(5000, grid, (8, 80))) == ["5k-4x16-e3-lr0.001-anneal", "5k-8x16-e3-lr0.001-anneal"]
    assert list(imagination.ppo_grid(10_000, grid, (8, 80))) == ["10k-8x16-e3-lr0.001-anneal"]   # 4x16: 156 updates
    imagination.report_ppo_tuning(results, str(tmp_path))
    winners = _csv(tmp_path / "ppo_tuning_winners.csv")
    assert [(int(w["real_steps"]), int(w["num_envs"])) for w in winners] == [(2500, 4), (5000, 8)]
    assert [float(w["mean"]) for w in winners] == [35.5, 35.5]
    assert all(float(w["ci_lo"]) < float(w["mean"]) < float(w["ci_hi"]) for w in winners)
    assert [int(w["updates"]) for w in winners] == [2500 // 64, 5000 // 128]


def test_dyna_settings_differences_are_each_row_minus_the_defaults(tmp_path):
    results = [_fake("dyna_smawm", s, m + s - 100, variant=v) for v, m in (("v0", 50), ("v3", 47))
               for s in (100, 101, 102)]
    for r in results:                                    # the loop's history, which the figure draws
        r["dyna"] = {"real_steps": [1000], "real_return": [r["eval"]["mean"]]}
    rows = imagination.report_dyna_settings(results, str(tmp_path))
    name = list(imagination.DYNA_SETTINGS)[3]
    assert _row(rows, "- defaults", variant=name)["mean"] == pytest.approx(-3.0)
    assert _row(rows, "return", variant=name)["mean"] == pytest.approx(48.0)


def test_planner_rows_use_the_strongest_simulator_and_the_summary_its_returns(tmp_path):
    sims = [_fake("mpc_sim", s, 70 + s) for s in (0, 1, 2)] + [_fake("mpc_sim_greedy", s, 80) for s in (0, 1, 2)]
    planners = []
    for s in (0, 1, 2):
        r = _fake("mpc_plan", s, 60 + s, setting="random+explore", eval_episodes=200)
        r.update(n_params=100, n_params_heads=20, eval_true_history={"mean": 64.0 + s},
                 sensitivity=dict(spread_model=1.0, spread_sim=2.0, corr=0.5, first_agree=0.5),
                 kstep=[0.1], kstep_persistence=[0.2], kstep_wm=[0.3])
        r["times"]["planner_training"] = 1.0
        planners.append(r)
    g = common.groups(sims + planners, lambda c: (c["model"], c["setting"]))
    rows = planning.return_rows(g) + planning.planner_rows(g)
    keys = dict(model="mpc_plan", setting="random+explore")
    assert _row(rows, "/ best simulator", **keys)["mean"] == pytest.approx(np.mean([60 / 80, 61 / 80, 62 / 80]))
    assert _row(rows, "- best simulator", **keys)["mean"] == pytest.approx(-19.0)
    assert _row(rows, "true a_{t-1} - the learner's view", **keys)["mean"] == pytest.approx(4.0)
    assert _row(rows, "parameters (with heads)", **keys)["mean"] == 120
    assert _row(rows, "spread / simulator's", what="planner", **keys)["mean"] == pytest.approx(0.5)
    assert _row(rows, "ms per MPC step (100 worlds)", **keys)["mean"] == pytest.approx(1000 / 200)
    assert planning.report("planning", sims + planners, str(tmp_path)) == rows       # and writes its summary:
    summary = {r["controller"]: r for r in _csv(tmp_path / "planning_summary.csv")}
    assert float(summary["mpc_plan_true_history"]["mean"]) == pytest.approx(65.0)
    assert float(summary["mpc_plan"]["ci_lo"]) < 61 < float(summary["mpc_plan"]["ci_hi"])


def test_ppo_tuned_holds_the_winners_of_each_worlds_grid():
    """PPO_TUNED is copied from the committed winners of `study ppo_tuning`, chosen on validation runs."""
    for world in envs.PHYSICS:
        winners = _csv(f"docs/data/ppo_tuning_winners_{world}.csv")
        assert {w["physics"] for w in winners} == {world}
        table = {int(w["real_steps"]): dict(num_envs=int(w["num_envs"]), rollout_len=int(w["rollout_len"]),
                                             epochs=int(w["epochs"]), lr=float(w["lr"]),
                                             anneal_lr=w["anneal_lr"] == "True") for w in winners}
        assert imagination.PPO_TUNED[world] == table, world
        assert sorted(table) == list(studies.STUDY_FULL["ppo_tuning"]["budgets"])
        assert sorted(table) == list(studies.STUDY_FULL["imagination"]["tuned_steps"])
    full = run_all.in_world(studies.STUDY_FULL, "mpe2")
    tuned = [r["config"] for r in imagination.plan_imagination(full) if r["config"]["model"] == "ppo_tuned"]
    assert {c["seed"] for c in tuned} == set(range(10))                      # final numbers: test runs
    for c in tuned:
        assert {k: c["ppo"][k] for k in imagination.GRID_KEYS} == imagination.PPO_TUNED["mpe2"][c["real_steps"]]
        assert c["ppo"]["total_steps"] == c["real_steps"]
    for plan in (imagination.plan_ppo_tuning, imagination.plan_dyna_settings, planning.plan_planning_ablation):
        assert min(r["config"]["seed"] for r in plan(full)) >= ppo.VALIDATION_SEED     # choices: validation


def test_budgets_trains_the_planner_on_its_real_steps_only_on_validation_seeds():
    full = run_all.in_world(studies.STUDY_FULL, "paper")
    runs = [r["config"] for r in imagination.plan_budgets(full)]
    assert min(c["seed"] for c in runs) >= ppo.VALIDATION_SEED
    for c in (c for c in runs if c["model"] == "mpc_plan"):
        assert c["planner"]["compare_history"]                       # also plans with the others' true a_{t-1}
        episodes = [d["n_episodes"] for d in c["planner"]["data"]]
        assert sum(episodes) * envs.BENCH_STEPS <= c["real_steps"] < (sum(episodes) + 2) * envs.BENCH_STEPS
        assert c["planner"]["opponent_data"] in c["planner"]["data"]          # its head: on the same episodes
        gradient_steps = c["train"]["epochs"] * sum(episodes)          # the full planner's 12 x 2000, or capped
        assert gradient_steps == 12 * 2000 or c["train"]["epochs"] == studies.STUDY_FULL["budgets"]["max_epochs"]
    tuned = {(c["real_steps"], c["seed"]) for c in runs if c["model"] == "ppo_tuned"}
    assert tuned == {(c["real_steps"], c["seed"]) for c in runs if c["model"] == "mpc_plan"}


def test_imagination_plans_every_agent_at_every_budget_on_the_test_seeds():
    full = run_all.in_world(studies.STUDY_FULL, "paper")
    runs = [r["config"] for r in imagination.plan_imagination(full)]
    assert {c["seed"] for c in runs} == set(range(10))                        # final numbers: test runs
    dyna = {(c["model"], c["real_steps"]): c["dyna"] for c in runs if "dyna" in c and c["seed"] == 0}
    assert set(dyna) == {(m, s) for m in ("dyna_smawm", "dyna_smawm_learned_reward") for s in
                         (2_500, 5_000, 10_000, 20_000, 50_000)} | {("dyna_wm", 50_000)}
    for (model, steps), d in dyna.items():
        assert d["real_steps"] == steps and (d["reward"] == "learned") == model.endswith("_learned_reward")
        assert d["first_episodes"] * envs.BENCH_STEPS <= steps
        # the first fit's and the heads' gradient steps kept: 15 and 10 epochs of 100 episodes (cap 120)
        assert d["first_epochs"] * d["first_episodes"] == 1500 and d["head_epochs"] * d["first_episodes"] == 1000
    plans = {(c["model"], c["real_steps"]) for c in runs if "planner" in c}
    assert plans == {(m, s) for m in ("mpc_plan", "mpc_plan_learned_reward") for s in studies.TUNED_STEPS[:-1]}
    assert not any(c["planner"]["compare_history"] for c in runs if "planner" in c)       # no peek on test runs
    tuned = {c["real_steps"] for c in runs if c["model"] == "ppo_tuned"}
    assert {s for _, s in plans} | {s for _, s in dyna} <= tuned                   # every budget has its PPO


def test_budgets_pairs_the_planner_with_ppo_tuned_at_its_budget(tmp_path):
    results = []
    for s in range(100, 105):              # at 5k the planner is 2 above PPO on every seed, at 50k 1 below on four
        results += [_fake("ppo_tuned", s, 40 + s - 100, variant="5k", real_steps=5000),
                    _fake("mpc_plan", s, 42 + s - 100, variant="5k", real_steps=5000, eval_episodes=200),
                    _fake("ppo_tuned", s, 70.0, variant="50k", real_steps=50_000),
                    _fake("mpc_plan", s, 69.0 if s < 104 else 75.0, variant="50k", real_steps=50_000,
                          eval_episodes=200)]
    learned = [_fake("mpc_plan_learned_reward", s, m, variant="5k", real_steps=5000, eval_episodes=200)
               for s, m in zip(range(100, 105), (22, 21, 22, 23, 22))]   # 22 against 44: half, in the mean
    results += learned
    for r in results[1:-5:2] + learned:                      # the planner's measurements, which its rows read
        r.update(n_params=100, opponent_accuracy=[0.5, 0.25], kstep=[0.1], kstep_persistence=[0.2], kstep_wm=[0.3],
                 eval_true_history={"mean": r["eval"]["mean"] + 3.0},
                 sensitivity=dict(spread_model=1.0, spread_sim=2.0, corr=0.1 * (r["config"]["variant"] == "5k"),
                                  first_agree=0.5))
        r["times"]["planner_training"] = 1.0
    rows = imagination.report_budgets(results, str(tmp_path))
    assert _row(rows, "correlation", model="mpc_plan", setting="5k", what="planner")["mean"] == pytest.approx(0.1)
    assert _row(rows, "opponent accuracy", model="mpc_plan", setting="50k", what="agent_1")["mean"] == 0.25
    peek = _row(rows, "true a_{t-1} - the learner's view", model="mpc_plan", setting="5k")
    assert peek["mean"] == pytest.approx(3.0) and peek["p"] == pytest.approx(2 / 32)
    plan5, plan50 = (_row(rows, "return", model="mpc_plan", variant=v) for v in ("5,000 steps", "50,000 steps"))
    assert plan5["mean"] == pytest.approx(44.0) and plan5["p"] == pytest.approx(2 / 32)    # all 5 signs positive
    assert plan50["p"] == pytest.approx(1.0)                     # -1 x 4, +5: mean 0.2, as extreme as any pattern
    assert _row(rows, "return", model="ppo_tuned", variant="5,000 steps")["p"] == ""
    ratio = _row(rows, "/ known reward", model="mpc_plan_learned_reward", variant="5,000 steps")
    minus = _row(rows, "- known reward", model="mpc_plan_learned_reward", variant="5,000 steps")
    assert ratio["mean"] == pytest.approx(0.5) and minus["mean"] == pytest.approx(-22.0)      # learned - known
    assert ratio["n_seeds"] == 5 and ratio["ci_lo"] == ""            # of the means, not a mean of ratios (0.5003)
    assert minus["p"] == pytest.approx(2 / 32) and not [r for r in rows if r["kind"] == "/ known reward"
                                                        and r["variant"] == "50,000 steps"]   # no pair at 50k
    summary = {(r["agent"], r["real_steps"]): r for r in _csv(tmp_path / "budgets_summary.csv")}
    assert float(summary[("mpc_plan", "5000")]["p_vs_ppo_tuned"]) == pytest.approx(2 / 32)
    assert float(summary[("mpc_plan", "5000")]["ci_lo"]) < 44 < float(summary[("mpc_plan", "5000")]["ci_hi"])


def test_study_times_adds_up_each_models_runs(tmp_path):
    """tools/study_times.py: runs and seconds by model, and the sum over every run, from made-up result files."""
    (tmp_path / "runs").mkdir()
    for i, (model, total) in enumerate((("mpc_plan", 120.0), ("mpc_plan", 60.0), ("ppo_tuned", 6.0))):
        (tmp_path / "runs" / f"r{i}.json").write_text(json.dumps(
            {"config": {"model": model}, "times": {"total": total, "planning": total / 2}}))
    tool = Path(__file__).parent.parent / "tools" / "study_times.py"
    done = subprocess.run([sys.executable, str(tool), str(tmp_path)], capture_output=True, text=True, timeout=60)
    lines = {line.split()[0]: line.split() for line in done.stdout.splitlines()[1:]}
    assert done.returncode == 0, done.stderr
    assert lines["mpc_plan"][1:4] == ["2", "90.0", "3.0"] and lines["ppo_tuned"][1:4] == ["1", "6.0", "0.1"]
    assert lines["all"][2:4] == ["3", "3.1"] and "planning 45.0" in " ".join(lines["mpc_plan"])
