"""imagination.py -- learning in imagination against PPO tuned for the same real steps.

    ppo_tuning     PPO on raw observations: a grid per real-step budget, validation runs (PPO_TUNED: the winners)
    dyna_settings  the Dyna loop's settings, validation runs
    imagination    the Dyna loops and the planner (known or learned reward) at each budget, the WM loop and PPO, test
                   runs; sample_efficiency.csv pairs every agent with PPO tuned for its budget
    budgets        the planner trained on each real-step budget alone, and PPO tuned for it, validation runs
"""
import os
import time
from dataclasses import asdict, replace
from functools import partial
from itertools import product

import numpy as np

import baselines
import envs
import ppo
import smawm
from extensions import dream, planner
from extensions.common import groups, returns, specs, stat, validation_seeds, write_csv
from extensions.planning import PLANNER, WM_KEYS, planner_config, planner_rows, planner_runs, return_rows
from run_all import _plt, eval_result, finish_run, new_result, paired_permutation_test, save_figure, world_model_run


# --- PPO tuned per real-step budget: every config of the grid (worlds x rollout length, making `updates` updates;
# epochs; learning rate, annealed to 0 or constant) trains on validation seeds, and the best mean return is the
# budget's winner. PPO_TUNED: each world's (a test checks them against docs/data/ppo_tuning_winners_WORLD.csv).
GRID_KEYS = ("num_envs", "rollout_len", "epochs", "lr", "anneal_lr")
PPO_TUNED = {world: {steps: dict(zip(GRID_KEYS, v)) for steps, v in winners.items()} for world, winners in {
    "paper": {2_500: (8, 16, 10, 1e-3, False), 5_000: (4, 16, 3, 1e-3, False), 10_000: (32, 16, 3, 2.5e-3, False),
              20_000: (16, 16, 3, 1e-3, False), 50_000: (32, 64, 3, 2.5e-3, True), 500_000: (256, 32, 10, 5e-3, True)},
    "mpe2": {2_500: (4, 16, 3, 1e-3, False), 5_000: (4, 16, 3, 1e-3, False), 10_000: (32, 16, 3, 2.5e-3, False),
             20_000: (16, 16, 3, 1e-3, True), 50_000: (64, 32, 3, 1e-3, False), 500_000: (256, 32, 10, 5e-3, False)}
}.items()}


def ppo_grid(steps, grid, updates):
    """{name ('5k-8x16-e3-lr0.0025-anneal'): PPO config (GRID_KEYS)} of the grid at a budget of `steps`."""
    configs = [dict(zip(GRID_KEYS, v)) for v in product(*(grid[k] for k in GRID_KEYS))]
    return {f"{steps / 1000:g}k-{v['num_envs']}x{v['rollout_len']}-e{v['epochs']}-lr{v['lr']:g}-"
            f"{'anneal' if v['anneal_lr'] else 'constant'}": v
            for v in configs if updates[0] <= steps // (v["num_envs"] * v["rollout_len"]) <= updates[1]}


def ppo_raw_run(model, steps, cfg, seed, budget, variant=None, **extra):
    """PPO on raw observations with `cfg` (PPOConfig fields) for a real-step budget of `steps`."""
    return dict(model=model, variant=variant or f"{steps / 1000:g}k", seed=seed, real_steps=steps, setting="-",
                ppo=asdict(replace(ppo.PPOConfig(), **cfg, total_steps=steps)),
                eval_episodes=budget["eval_episodes"], budget=budget["name"], physics=budget["physics"], **extra)


def plan_ppo_tuning(budget):
    b = budget["ppo_tuning"]
    return specs([ppo_raw_run("ppo_raw", steps, v, seed, budget, name)
                  for steps, seed in product(b["budgets"], validation_seeds(b["seeds"]))
                  for name, v in ppo_grid(steps, b["grid"], b["updates"]).items()])


def report_ppo_tuning(results, out):
    """Every config's validation return; ppo_tuning_winners.csv: each budget's best."""
    rows = []
    for (steps, variant), grp in groups(results, lambda c: (c["real_steps"], c["variant"])).items():
        cfg = grp[0]["config"]["ppo"]                            # as the result file holds it
        rows.append(dict(stat("return", returns(grp), variant=variant), real_steps=steps,
                         updates=cfg["total_steps"] // (cfg["num_envs"] * cfg["rollout_len"]),
                         **{k: cfg[k] for k in GRID_KEYS}))
    rows.sort(key=lambda r: (r["real_steps"], -r["mean"]))
    winners = [r for i, r in enumerate(rows) if i == 0 or rows[i - 1]["real_steps"] != r["real_steps"]]
    cols = ("physics", "real_steps", *GRID_KEYS, "updates", "n_seeds", "mean", "ci_lo", "ci_hi")
    write_csv(os.path.join(out, "ppo_tuning_winners.csv"), cols, winners)
    fig, ax = _plt().subplots(figsize=(6.4, 4.0))
    ax.plot([r["real_steps"] for r in rows], [r["mean"] for r in rows], ".", color="0.6", ms=3, label="a config")
    ax.plot([w["real_steps"] for w in winners], [w["mean"] for w in winners], "D-", color="k", ms=4, label="the winner")
    ax.set(xscale="log", xlabel="real environment steps", ylabel="validation return (mean over seeds)",
           title="PPO on raw observations, tuned per budget")
    ax.legend(fontsize=7)
    save_figure(fig, os.path.join(out, "study_ppo_tuning.png"))
    return [{k: v for k, v in r.items() if k not in (*GRID_KEYS, "real_steps", "updates")} for r in rows]


# --- The Dyna loop's agents, and its settings: each row changes DynaConfig's defaults (the first) ---
DYNA_AGENTS = {"dyna_smawm": dict(model="smawm"), "dyna_wm": dict(model="wm"),
               "dyna_smawm_learned_reward": dict(model="smawm", reward="learned")}
DYNA_SETTINGS = {"defaults": {}, "9 x 50 episodes, 100k imagined, 6 epochs":
                 dict(episodes=50, dream_steps=100_000, epochs=6),
                 "100k imagined steps": dict(dream_steps=100_000), "horizon 30": dict(horizon=30),
                 "explore eps 0.3": dict(explore_eps=0.3)}


def dyna_run(name, dyna, seed, budget, variant=None):
    """A Dyna loop's run config: DynaConfig `dyna` (a dict) with the planner's SMAWM or the WM baseline."""
    cfg = asdict(dream.DynaConfig(**dyna))
    c = dict(model=name, seed=seed, dyna=cfg, real_steps=cfg["real_steps"], setting="-",
             eval_episodes=budget["eval_episodes"], budget=budget["name"], physics=budget["physics"],
             **({"variant": variant} if variant else {}))
    if c["dyna"]["model"] == "smawm":                               # its epochs: the loop's
        return dict(c, smawm=asdict(planner_config(PLANNER)), train=asdict(smawm.TrainConfig(batch_size=52, seed=seed)))
    return dict(c, **{k: v for k, v in world_model_run("wm", "-", seed, {}, {}, budget).items() if k in WM_KEYS})


def plan_dyna_settings(budget):
    b = budget["imagination"]
    return specs([dyna_run("dyna_smawm", {**b["dyna"], **change}, seed, budget, variant=f"v{i}")
                  for i, (name, change) in enumerate(DYNA_SETTINGS.items()) if name in b["settings"]
                  for seed in validation_seeds(b["settings_seeds"])])


def report_dyna_settings(results, out):
    """Each row's validation return and its paired difference from the first."""
    g, name = groups(results, lambda c: c["variant"]), lambda variant: list(DYNA_SETTINGS)[int(variant[1:])]
    rows, (fig, ax) = [], _plt().subplots(figsize=(6.4, 4.0))
    for variant, grp in g.items():
        rows.append(stat("return", returns(grp), variant=name(variant)))
        if variant != "v0" and "v0" in g:
            rows.append(stat("- defaults", returns(grp), minus=returns(g["v0"], grp), variant=name(variant)))
        mean = lambda key: np.mean([r["dyna"][key] for r in grp], 0)
        ax.plot(mean("real_steps"), mean("real_return"), "o-", ms=3, label=name(variant))
    ax.set(xlabel="real environment steps learned from", ylabel="real return (curve episodes)",
           title="Dyna-SMAWM: the loop's settings")
    ax.legend(fontsize=6)
    save_figure(fig, os.path.join(out, "study_dyna_settings.png"))
    return rows


# --- The imagination study: every agent at every budget, test runs ---
def plan_imagination(budget):
    """Every test seed: the Dyna loops, PPO with the main table's settings at two budgets, and PPO_TUNED's; at
    each smaller budget the SMAWM loops cut short and the planner trained on those real steps alone."""
    runs, b = [], budget["imagination"]
    for seed in range(b["seeds"]):
        runs += [dyna_run(name, {**b["dyna"], **change}, seed, budget) for name, change in DYNA_AGENTS.items()]
        runs += [dyna_run(name, cut_short({**b["dyna"], **change}, steps, budget["budgets"]["max_epochs"]), seed,
                          budget, variant=f"{steps / 1000:g}k") for name, change in DYNA_AGENTS.items()
                 if change["model"] == "smawm" for steps in b["dyna_budgets"]]
        runs += [ppo_raw_run("ppo_raw", steps, b["ppo"], seed, budget) for steps in b["ppo_steps"]]
        runs += [ppo_raw_run("ppo_tuned", steps, PPO_TUNED[budget["physics"]][steps], seed, budget)
                 for steps in b["tuned_steps"]]
    return specs(runs + planners_on_budgets(budget, range(b["seeds"])))


def cut_short(dyna, steps, max_epochs):
    """The loop's settings (a dict) at a budget of `steps`: its first collection at most that, the first fit's and
    the heads' epochs scaled to keep their gradient steps (capped at max_epochs)."""
    cfg = dream.DynaConfig(**dyna)
    first = min(cfg.first_episodes, steps // envs.BENCH_STEPS)
    scaled = lambda epochs: min(max_epochs, round(epochs * cfg.first_episodes / first))
    return dict(dyna, real_steps=steps, first_episodes=first, first_epochs=scaled(cfg.first_epochs),
                head_epochs=scaled(cfg.head_epochs))


def execute_dyna_run(run, out):
    """A Dyna loop's run: train it, then evaluate its policy on the held-out episodes."""
    c, t0 = run["config"], time.perf_counter()
    result, eval_seed, cfg = new_result(run), ppo.eval_seed(c["seed"]), dream.DynaConfig(**c["dyna"])
    if cfg.model == "smawm":
        models = dream.Models(planner.PlannerConfig(**c["smawm"]), smawm.TrainConfig(**c["train"]))
    else:
        models = dream.Models(vae_cfg=baselines.VAEConfig(**c["vae"]), mdrnn_cfg=baselines.MDRNNConfig(**c["mdrnn"]),
                              vae_train=baselines.TrainConfig(**c["vae_train"]),
                              mdrnn_train=baselines.TrainConfig(**c["mdrnn_train"]))
    policy, result["dyna"] = dream.train(cfg, models, c["seed"], c["physics"], run_name=run["id"])
    result["times"].update({k: float(np.sum(result["dyna"]["time_" + k])) for k in ("collect", "model", "dream")})
    bench = partial(envs.Benchmark, physics=c["physics"])
    ev = ppo.evaluate(policy, bench, ppo.RawFeatures(envs.Benchmark.obs_dim), c["eval_episodes"], eval_seed)
    result["eval"] = eval_result(ev["returns"], c["eval_episodes"], eval_seed, c["physics"])
    result["n_params"] = int((planner.PlannerSMAWM(models.smawm_cfg).param_breakdown() if cfg.model == "smawm" else
                              baselines.param_breakdown(models.vae_cfg, models.mdrnn_cfg))["total"])
    return finish_run(out, result, t0)


SAMPLE_COLS = ("agent", "physics", "real_steps", "n_seeds", "mean", "ci_lo", "ci_hi", "p_vs_ppo_tuned")
COLORS = {"ppo_tuned": "k", "ppo_raw": "0.6", "mpc_plan": "tab:green", "mpc_plan_learned_reward": "tab:olive",
          "dyna_smawm": "tab:blue", "dyna_smawm_learned_reward": "tab:cyan", "dyna_wm": "tab:orange"}   # one per agent


def sample_efficiency_rows(g, rng):
    """Every agent's return per real-step budget it was given (PPO may use less: whole updates only); a model-based
    agent's p: the sign-flip test against PPO tuned for that budget."""
    steps_of = lambda grp: grp[0]["config"]["real_steps"]
    tuned, rows = {steps_of(grp): grp for (m, _), grp in g.items() if m == "ppo_tuned"}, []
    for (m, _), grp in sorted(g.items(), key=lambda kv: (steps_of(kv[1]), kv[0])):
        x, steps = returns(grp), steps_of(grp)
        p = "" if m.startswith("ppo") or steps not in tuned else \
            paired_permutation_test(x - returns(tuned[steps], grp), rng)
        rows.append(dict(stat("return", x, model=m), agent=m, real_steps=steps, p_vs_ppo_tuned=p))
    return rows


def learned_reward_rows(g):
    """Each learned-reward agent against itself with the known reward: the paired difference, the ratio of means."""
    rows = []
    for (m, v), grp in sorted(g.items(), key=lambda kv: (kv[0][0], kv[1][0]["config"]["real_steps"])):
        known, steps = g.get((m.replace("_learned_reward", ""), v)), grp[0]["config"]["real_steps"]
        if m.endswith("_learned_reward") and known:
            x, y, keys = returns(grp), returns(known, grp), dict(model=m, variant=f"{steps:,} steps")
            ratio = dict(stat("/ known reward", [x.mean() / y.mean()], **keys), n_seeds=len(x), ci_lo="", ci_hi="")
            rows += [stat("- known reward", x, minus=y, **keys), ratio]
    return rows


def report_imagination(results, out):
    """Returns by budget (sample_efficiency.csv and the figure's left), each loop's real and imagined return per
    iteration at its full budget (its right), and where the time goes."""
    g = groups(results, lambda c: (c["model"], c.get("variant", "")))
    summary = sample_efficiency_rows(g, np.random.default_rng(0))
    write_csv(os.path.join(out, "sample_efficiency.csv"), SAMPLE_COLS, summary)
    rows = [dict(r, variant=f"{r['real_steps']:,} steps") for r in summary] + learned_reward_rows(g)
    fig, (ax1, ax2) = _plt().subplots(1, 2, figsize=(11.4, 4.4))
    plot_by_budget(ax1, summary, "held-out return", "return against real steps")
    for (m, v), grp in g.items():
        if m not in DYNA_AGENTS or v:                           # each loop at its full budget
            continue
        h = {k: np.array([r["dyna"][k] for r in grp]) for k in ("real_steps", "real_return", "imagined_return")}
        rows += [stat(f"{key.split('_')[0]} return", h[key][:, i], model=m, variant=f"{int(steps):,} steps")
                 for i, steps in enumerate(h["real_steps"][0]) for key in ("real_return", "imagined_return")]
        for key, style in (("real_return", "o-"), ("imagined_return", "s--")):
            ax2.plot(h["real_steps"].mean(0), h[key].mean(0), style, color=COLORS[m], ms=3,
                     label=f"{m}, {key.split('_')[0]}")
        rows += [stat("seconds", [r["times"][part] for r in grp], model=m, what=part)
                 for part in ("collect", "model", "dream", "total")]
    ax2.set(xlabel="real environment steps learned from", ylabel="return of the same policy",
            title="the model-exploitation gap: imagined (dashed) and real")
    ax2.legend(fontsize=6)
    save_figure(fig, os.path.join(out, "study_imagination.png"))
    return rows


# --- The planner trained on each real-step budget alone, beside PPO tuned for it, validation runs ---
def planners_on_budgets(budget, seeds, peek=False):
    """Per budget: the planner rows on half Random, half explore episodes (the opponent head on the explore half),
    epochs scaled to keep the full planner's gradient steps (capped at max_epochs); peek: also with the others'
    true a_{t-1}."""
    b, runs = budget["budgets"], []
    for steps in b["steps"]:
        n = steps // (2 * envs.BENCH_STEPS)                                  # episodes per setting
        scaled = lambda epochs: min(b["max_epochs"], round(epochs * budget["n_episodes"] / n))
        for r in planner_runs(dict(budget, n_episodes=n, head_epochs=scaled(budget["head_epochs"])), b["rows"],
                              seeds, compare_history=peek):
            r["train"]["epochs"] = scaled(r["train"]["epochs"])
            runs.append(dict(r, variant=f"{steps / 1000:g}k", real_steps=steps))
    return runs


def plan_budgets(budget):
    """The planner rows on each budget with a peek, and PPO_TUNED's config, on validation seeds."""
    seeds, world = validation_seeds(budget["ablation_seeds"]), PPO_TUNED[budget["physics"]]
    return specs(planners_on_budgets(budget, seeds, peek=True) + [ppo_raw_run("ppo_tuned", steps, world[steps], seed,
                 budget) for steps in budget["budgets"]["steps"] for seed in seeds])


def plot_by_budget(ax, rows, ylabel, title):
    """Each agent's mean return (95% t-interval over seeds) against its real-step budget (SAMPLE_COLS rows)."""
    for agent in dict.fromkeys(r["agent"] for r in rows):
        rs = [r for r in rows if r["agent"] == agent]
        x, y, lo, hi = (np.array([r[k] for r in rs], float) for k in ("real_steps", "mean", "ci_lo", "ci_hi"))
        ax.errorbar(x, y, np.nan_to_num([y - lo, hi - y]), capsize=2, fmt="o-", ms=3, label=agent, color=COLORS[agent])
    ax.set(xscale="log", xlabel="real environment steps learned from", ylabel=ylabel, title=title)
    steps = sorted({r["real_steps"] for r in rows})
    ax.set_xticks(steps, [f"{s / 1000:g}k" for s in steps], minor=False)
    ax.minorticks_off()
    ax.legend(fontsize=6)


def report_budgets(results, out):
    """Each agent's validation return per budget (p: the planner's against PPO tuned for it), the planner's rows and
    its return with the others' true a_{t-1}."""
    g = groups(results, lambda c: (c["model"], c["variant"]))
    rows = sample_efficiency_rows(g, np.random.default_rng(0))
    write_csv(os.path.join(out, "budgets_summary.csv"), SAMPLE_COLS, rows)
    fig, ax = _plt().subplots(figsize=(6.4, 4.0))
    plot_by_budget(ax, rows, "validation return", "the planner trained on a budget, and PPO tuned for it")
    save_figure(fig, os.path.join(out, "study_budgets.png"))
    peek = [r for r in return_rows(g) if r["kind"] != "return"]          # true a_{t-1} - the learner's view
    return [dict(r, variant=f"{r['real_steps']:,} steps", p=r["p_vs_ppo_tuned"]) for r in rows] + peek + \
        learned_reward_rows(g) + planner_rows(g)


IMAGINATION = {"ppo_tuning": (plan_ppo_tuning, report_ppo_tuning, "PPO tuned per budget, validation runs"),
               "dyna_settings": (plan_dyna_settings, report_dyna_settings, "the loop's settings, validation"),
               "imagination": (plan_imagination, report_imagination, "every agent against PPO tuned per budget"),
               "budgets": (plan_budgets, report_budgets, "the planner trained on a budget, validation runs")}
