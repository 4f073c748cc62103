"""studies.py -- the studies beyond the paper: small sweeps of the protocol's own runs.

    python -m extensions markov            # one frame vs two ([o_t, o_t - o_{t-1}]): 1-10-step error
    python -m extensions small_sample      # 1000 / 300 / 100 / 30 episodes: return and 1-step error
    python -m extensions action_encoding   # the action id as one number ("index") or five ("onehot")
    python -m extensions four_agents       # simple_tag (K = 4): SMAWM vs WM, 1-5-step error
    python -m extensions planning          # MPC with the planner (a SMAWM built to plan) vs the simulator
    python -m extensions planning_ablation # the planner with one ingredient changed per row (validation)
    python -m extensions planning_paper    # MPC with the paper's SMAWM (opponent model) and WM
    python -m extensions imagination       # PPO inside SMAWM (the Dyna loop) vs PPO on raw observations
    python -m extensions ppo_tuning        # PPO's grid per real-step budget (validation)
    python -m extensions dyna_settings     # the Dyna loop's settings (validation)
    add --quick (tiny), --physics mpe2, --out DIR, --workers N, --fresh

Each study plans runs with run_all.world_model_run, runs them with run_all.run_sweep
(resumable, one JSON file per run), then writes OUT/study_NAME.{md,csv,png}: a table, a
per-seed CSV, a figure and a one-line finding; the planning studies also NAME_summary.csv.
"""
import os
import shutil
import time
from dataclasses import asdict, replace
from functools import partial
from itertools import product

import numpy as np

import baselines
import envs
import ppo
import run_all
import smawm
from run_all import (COLORS, DATA_SEEDS, DEFAULT_SCENARIO, HELDOUT_SEED, MODEL_TITLES,
                     PHYSICS_SOURCES, QUICK, SETTING_TITLES, SETTINGS, _plt,
                     default_out, eval_result, finish_run, fmt, fmt_p, fmt_time, get_dataset, in_world,
                     jsonable, model_data, new_result, paired_permutation_test, permutation_test, plot_kstep,
                     prediction_error, prepare_folder, report_failures, run_id, run_sweep, save_figure,
                     seed_means, study_folder, sweep_world, t_interval, train_smawm_run, train_wm,
                     world_model_run, write_text)
from extensions import dream, mpc, planner

# The Dyna loop's settings of study dyna_settings: each row changes DynaConfig's defaults (the first).
DYNA_SETTINGS = {"defaults": {}, "9 x 50 episodes, 100k imagined, 6 epochs":
                 dict(episodes=50, dream_steps=100_000, epochs=6),
                 "100k imagined steps": dict(dream_steps=100_000), "horizon 30": dict(horizon=30),
                 "explore eps 0.3": dict(explore_eps=0.3)}

STUDY_FULL = dict(name="full", seeds=10, n_episodes=1000, heldout_episodes=100, eval_episodes=200,
                  ppo=dict(total_steps=500_000), smawm_train={}, vae_train={}, mdrnn_train={},
                  markov_seeds=10, markov_horizon=10, small_seeds=5, small_ppo=dict(total_steps=300_000),
                  small_sizes=(1000, 300, 100, 30), tag_horizon=5, planning_mpc={},
                  planner_seeds=10, ablation_seeds=3, planner_epochs=12, head_epochs=20,
                  imagination=dict(seeds=10, reward_head_seeds=3, dyna={}, ppo={},
                                   ppo_steps=(50_000, 500_000), curve_every=8192,
                                   tuned_steps=(2_500, 5_000, 10_000, 20_000, 50_000, 500_000),
                                   settings_seeds=3, settings=tuple(DYNA_SETTINGS)),
                  ppo_tuning=dict(seeds=5, budgets=(2_500, 5_000, 10_000, 20_000, 50_000, 500_000),
                                  grid=dict(num_envs=(4, 8, 16, 32, 64, 128, 256), rollout_len=(16, 32, 64),
                                            epochs=(3, 10), lr=(1e-3, 2.5e-3, 5e-3), anneal_lr=(True, False)),
                                  updates=(8, 80)))
STUDY_QUICK = dict(name="quick", seeds=2, n_episodes=40, heldout_episodes=10, eval_episodes=20,
                   ppo=QUICK["ppo"], smawm_train=dict(epochs=1), vae_train=dict(epochs=1),
                   mdrnn_train=dict(epochs=1), markov_seeds=2, markov_horizon=10, small_seeds=2,
                   small_ppo=dict(QUICK["ppo"], total_steps=16_384), small_sizes=(40, 10), tag_horizon=5,
                   planning_mpc=dict(horizon=6, candidates=16, iterations=2),
                   planning_sensitivity=dict(n_worlds=8, n_seqs=16), planner_seeds=2, ablation_seeds=2,
                   planner_epochs=1, head_epochs=1,
                   imagination=dict(seeds=2, reward_head_seeds=2, ppo=dict(num_envs=32, rollout_len=128),
                                    ppo_steps=(4096, 8192), curve_every=4096, tuned_steps=(2_500,),
                                    settings_seeds=2, settings=("defaults", "horizon 30"),
                                    dyna=dict(real_steps=1000, first_episodes=4, episodes=3, dream_steps=512,
                                              first_epochs=1, epochs=1, head_epochs=1, gap_episodes=4,
                                              ppo_cfg=dict(num_envs=16, rollout_len=16, minibatches=2))),
                   ppo_tuning=dict(seeds=2, budgets=(2_500, 5_000),
                                   grid=dict(num_envs=(4, 8), rollout_len=(16,), epochs=(3,), lr=(2.5e-3,),
                                             anneal_lr=(True, False)), updates=(8, 80)))
TAG_SCENARIO, TAG_DATA_SEED = "simple_tag", 0
STUDY_COLORS = {("smawm", 1): "tab:blue", ("smawm", 2): "tab:cyan", ("wm", 1): "tab:orange",
                ("wm", 2): "tab:red"}


def _study_common(budget, ppo_budget=None):
    """eval_episodes and the PPO config of a study run that trains an agent."""
    return dict(eval_episodes=budget["eval_episodes"],
                ppo=asdict(replace(ppo.PPOConfig(), **(ppo_budget or budget["ppo"]))))


def _heldout(budget, horizon, setting="expert"):
    h = dict(n_episodes=budget["heldout_episodes"], seed=HELDOUT_SEED, horizon=horizon)
    return h if setting == "expert" else dict(h, setting=setting)


def _specs(configs):
    return [{"id": run_id(c), "config": jsonable(c)} for c in configs]


def plan_markov(budget):
    """SMAWM and WM on one frame (10 values) or two ([o_t, o_t - o_{t-1}], 20), each setting. No agent."""
    runs, heldout = [], _heldout(budget, budget["markov_horizon"])
    for seed, setting, frames in product(range(budget["markov_seeds"]), SETTINGS, (1, 2)):
        data = dict(setting=setting, n_episodes=budget["n_episodes"], seed=DATA_SEEDS[setting])
        if frames == 2:
            data["frames"] = 2
        obs_dim, variant = frames * baselines.OBS_DIM, f"frames{frames}"
        runs.append(world_model_run("smawm", setting, seed, data, heldout, budget, variant=variant,
                                    smawm_cfg=smawm.SMAWMConfig(obs_dim=obs_dim)))
        runs.append(world_model_run("wm", setting, seed, data, heldout, budget, variant=variant,
                                    vae_cfg=baselines.VAEConfig(obs_dim=obs_dim)))
    return _specs(runs)


def plan_small_sample(budget):
    """SMAWM and WM on the first N episodes of spurious / random, epochs scaled by 1000 / N (equal steps)."""
    runs, heldout, largest = [], _heldout(budget, 5), budget["small_sizes"][0]
    settings = ("spurious", "random")
    for seed, setting, n in product(range(budget["small_seeds"]), settings, budget["small_sizes"]):
        data = dict(setting=setting, n_episodes=largest, seed=DATA_SEEDS[setting], first=n)
        runs += [world_model_run(model, setting, seed, data, heldout, budget, variant=f"n{n}",
                                 epochs_scale=largest / n, **_study_common(budget, budget["small_ppo"]))
                 for model in ("smawm", "wm")]
    return _specs(runs)


def plan_action_encoding(budget):
    """SMAWM with the action id as one number (the paper's) or one-hot, Random Actions."""
    runs, heldout = [], _heldout(budget, 5)
    data = dict(setting="random", n_episodes=budget["n_episodes"], seed=DATA_SEEDS["random"])
    for seed, enc in product(range(budget["seeds"]), planner.ACTION_ENCODINGS):
        cfg = planner.PlannerConfig(action_encoding=enc, state_input="frame", rollout_steps=1)
        runs.append(world_model_run("smawm", "random", seed, data, heldout, budget, variant=enc, smawm_cfg=cfg,
                                    **_study_common(budget)))
    return _specs(runs)


def train_planner_run(c, data, rid):
    """The PlannerSMAWM of a run config (a study's model with the planner's options) -> (model, history)"""
    return planner.train(data, planner.PlannerConfig(**c["smawm"]), smawm.TrainConfig(**c["train"]))


def plan_four_agents(budget):
    """simple_tag, random data: SMAWM with K = 4 slots vs WM on the good agent's 14 observation values."""
    d = envs.obs_slices(TAG_SCENARIO)[envs.LEARNER]
    obs_dim, K = d.stop - d.start, len(envs.SCENARIOS[TAG_SCENARIO].agents)
    data = dict(setting="random", n_episodes=budget["n_episodes"], seed=TAG_DATA_SEED, scenario=TAG_SCENARIO)
    heldout = _heldout(budget, budget["tag_horizon"], setting="random")
    runs = []
    for seed in range(budget["seeds"]):
        runs.append(world_model_run("smawm", "random", seed, data, heldout, budget, variant="tag",
                                    smawm_cfg=smawm.SMAWMConfig(n_agents=K, obs_dim=obs_dim)))
        runs.append(world_model_run("wm", "random", seed, data, heldout, budget, variant="tag",
                                    vae_cfg=baselines.VAEConfig(obs_dim=obs_dim),
                                    mdrnn_cfg=baselines.MDRNNConfig(n_agents=K)))
    return _specs(runs)


def study_datasets(runs):
    """Every (setting, n_episodes, seed, scenario) the runs read, each once."""
    need = []
    for c in (r["config"] for r in runs if "data" in r["config"]):     # (mpc_sim reads no dataset)
        scenario = c["data"].get("scenario", DEFAULT_SCENARIO)
        planner = [*c["planner"]["data"], c["planner"]["opponent_data"]] if "planner" in c else []
        for d in (c["data"], dict(c["heldout"], setting=c["heldout"].get("setting", "expert")), *planner):
            key = (d["setting"], d["n_episodes"], d["seed"], scenario)
            if key not in need:
                need.append(key)
    return need


# --- the reports: a table, a CSV, a figure and a one-line finding per study ---

def ci_text(x, nd=2):
    """'mean [lo, hi]' with the 95% t-interval over seeds."""
    x = np.asarray(x, np.float64)
    lo, hi = t_interval(x)
    return f"{x.mean():.{nd}f} [{fmt(lo, nd)}, {fmt(hi, nd)}]"


def p_text(p):
    return "p < 0.001" if p < 0.001 else f"p = {fmt_p(p)}"


def ci_row(x, name="mean", **keys):
    """A CSV row: `keys`, the mean of x under `name` and its 95% t-interval (ci_lo, ci_hi)."""
    lo, hi = t_interval(x)
    return dict(keys, **{name: float(np.mean(x)), "ci_lo": lo, "ci_hi": hi})


def md_row(*cells):
    return "| " + " | ".join(map(str, cells)) + " |"


def md_head(*cells):
    """A markdown table's header row and its separator."""
    return [md_row(*cells), "|" + "---|" * len(cells)]


def write_csv(path, cols, rows):
    """A CSV of the dicts `rows` in the columns `cols` (floats to 5 decimals), written atomically."""
    cell = lambda v: fmt(v, 5) if isinstance(v, float) else str(v)
    lines = [",".join(cols)] + [",".join(cell(r[c]) for c in cols) for r in rows]
    write_text(path, "\n".join(lines) + "\n")


def write_study_files(out, name, cols, rows, md):
    """study_NAME.csv (rows: dicts with cols) and .md, the world named under the md's title."""
    world = sweep_world(out)
    if world:
        md = md[:1] + ["", f"In the {world} world (physics \"{world}\": {PHYSICS_SOURCES[world]})."] + md[1:]
        cols, rows = ["physics", *cols], [dict(r, physics=world) for r in rows]
    md = run_all.smoke_line(out) + md
    write_csv(os.path.join(out, f"study_{name}.csv"), cols, rows)
    write_text(os.path.join(out, f"study_{name}.md"), "\n".join(md) + "\n")
    return "\n".join(md)


def study_groups(results, key):
    """{key(config): [results sorted by seed]}"""
    groups = {}
    for r in results:
        groups.setdefault(key(r["config"]), []).append(r)
    return {k: sorted(v, key=lambda r: r["config"]["seed"]) for k, v in groups.items()}


def pred_errors(group):
    return np.array([r["pred_error"] for r in group], np.float64)     # (seeds, horizon)


def frames_text(frames):
    return f"{frames} frame{'s' * (frames > 1)}"


def report_markov(results, out):
    rng = np.random.default_rng(0)
    g = study_groups(results, lambda c: (c["setting"], c["model"], c["data"].get("frames", 1)))
    settings = [s for s in SETTINGS if any(k[0] == s for k in g)]
    H = len(results[0]["pred_error"])
    show = sorted({k for k in (1, 2, 3, 5, H) if k <= H})
    rows, finding = [], []
    md = ["# Study: the Markov assumption (one frame vs two)", "",
          f"Open-loop MSE on the 10 observation values of held-out expert episodes, mean over "
          f"{len(next(iter(g.values())))} seeds [95% t-interval]; 'growth' = error at step {H} / "
          f"error at step 3. Two frames: the input [o_t, o_t - o_(t-1)].", "",
          *md_head("trained on", "model", "input", *(f"step {k}" for k in show), "growth")]
    for s, model, frames in product(settings, ("smawm", "wm"), (1, 2)):
        e = pred_errors(g.get((s, model, frames), []))
        if not e.size:
            continue
        growth = e[:, H - 1] / e[:, min(3, H) - 1]
        rows += [ci_row(e[:, k], "mse", setting=s, model=model, frames=frames, step=k + 1, n_seeds=len(e))
                 for k in range(H)]
        md.append(md_row(SETTING_TITLES[s], MODEL_TITLES[model], frames_text(frames),
                         *(ci_text(e[:, k - 1], 3) for k in show), ci_text(growth, 1)))
    md += ["", f"Two frames against one, per model: step-1 and step-{H} error ratio (two / one), "
           "p: permutation test over seeds.", "",
           *md_head("trained on", "model", "step 1 ratio", "p", f"step {H} ratio", "p")]
    for s, model in product(settings, ("smawm", "wm")):
        one, two = (pred_errors(g.get((s, model, frames), [])) for frames in (1, 2))
        if not (one.size and two.size):
            continue
        p = [permutation_test(two[:, k], one[:, k], rng) for k in (0, H - 1)]
        md.append(md_row(SETTING_TITLES[s], MODEL_TITLES[model], f"{two[:, 0].mean() / one[:, 0].mean():.2f}",
                         fmt_p(p[0]), f"{two[:, -1].mean() / one[:, -1].mean():.2f}", fmt_p(p[1])))
        if model == "smawm":
            finding.append(f"{SETTING_TITLES[s]} {ci_text(two[:, -1])} against {ci_text(one[:, -1])} "
                           f"({p_text(p[1])})")
    md += ["", "## Finding", "", f"SMAWM's step-{H} MSE with two frames against one: {'; '.join(finding)}."]
    markov_figure(g, settings, out)
    cols = ["setting", "model", "frames", "step", "mse", "ci_lo", "ci_hi", "n_seeds"]
    return write_study_files(out, "markov", cols, rows, md)


def markov_figure(g, settings, out):
    fig, axes = _plt().subplots(1, max(1, len(settings)), figsize=(4.2 * max(1, len(settings)), 3.6),
                                sharey=True, squeeze=False)
    for ax, s in zip(axes[0], settings):
        for model, frames in product(("wm", "smawm"), (1, 2)):
            e = pred_errors(g.get((s, model, frames), []))
            if e.size:
                label = f"{MODEL_TITLES[model]}, {frames_text(frames)}"
                plot_kstep(ax, e, STUDY_COLORS[(model, frames)], label, "o-" if frames == 1 else "s--")
        ax.set_title(f"trained on {SETTING_TITLES[s]}")
    axes[0][0].set_ylabel("MSE on held-out expert episodes")
    axes[0][0].legend(fontsize=7)
    save_figure(fig, os.path.join(out, "study_markov.png"))


def report_small_sample(results, out):
    rng = np.random.default_rng(0)
    g = study_groups(results, lambda c: (c["setting"], c["data"]["first"], c["model"]))
    sizes = sorted({k[1] for k in g}, reverse=True)
    rows, finding = [], []
    md = ["# Study: small-sample spurious correlations", "",
          "The first N episodes of the setting's 1000-episode dataset; every N gets the same number of "
          "gradient steps. Benchmark return and 1-step prediction error (held-out expert episodes), "
          f"mean over {len(next(iter(g.values())))} seeds [95% t-interval]; p: permutation test SMAWM vs WM "
          "over seeds.",
          "", *md_head("setting", "episodes", "WM return", "SMAWM return", "SMAWM - WM", "p", "WM 1-step MSE",
                       "SMAWM 1-step MSE", "p")]
    for s, n in product(("spurious", "random"), sizes):
        w, m = g.get((s, n, "wm")), g.get((s, n, "smawm"))
        if not (w and m):
            continue
        wr, mr = seed_means(w), seed_means(m)
        we, me = pred_errors(w)[:, 0], pred_errors(m)[:, 0]
        for model, ret, err in (("wm", wr, we), ("smawm", mr, me)):
            (lo, hi), (elo, ehi) = t_interval(ret), t_interval(err)
            rows.append(dict(setting=s, n_episodes=n, model=model, n_seeds=len(ret),
                             return_mean=float(ret.mean()), return_lo=lo, return_hi=hi,
                             pred1=float(err.mean()), pred1_lo=elo, pred1_hi=ehi,
                             seeds_returns=" ".join(f"{v:.2f}" for v in ret)))
        p = permutation_test(mr, wr, rng)
        diff = mr.mean() - wr.mean()
        md.append(md_row(SETTING_TITLES[s], n, ci_text(wr, 1), ci_text(mr, 1), f"{diff:+.1f}", fmt_p(p),
                         ci_text(we, 3), ci_text(me, 3), fmt_p(permutation_test(me, we, rng))))
        lo, hi = t_interval(mr - wr)     # seed s of both models: the same evaluation episodes
        finding.append(f"{SETTING_TITLES[s]} {n}: {diff:+.1f} [{lo:+.1f}, {hi:+.1f}] ({p_text(p)})")
    md += ["", "## Finding", "", "SMAWM - WM return [95% CI of the per-seed difference] by training "
           f"episodes: {'; '.join(finding)}."]
    small_sample_figure(g, sizes, out)
    cols = ["setting", "n_episodes", "model", "n_seeds", "return_mean", "return_lo", "return_hi", "pred1",
            "pred1_lo", "pred1_hi", "seeds_returns"]
    return write_study_files(out, "small_sample", cols, rows, md)


def small_sample_figure(g, sizes, out):
    fig, axes = _plt().subplots(1, 2, figsize=(9.0, 3.6), squeeze=False)
    for (s, ls), model in product((("spurious", "-"), ("random", ":")), ("wm", "smawm")):
        ns = [n for n in sizes if (s, n, model) in g]
        for ax, vals in ((axes[0][0], [seed_means(g[(s, n, model)]) for n in ns]),
                         (axes[0][1], [pred_errors(g[(s, n, model)])[:, 0] for n in ns])):
            if not ns:
                continue
            cis = np.array([t_interval(v) for v in vals])
            ax.plot(ns, [v.mean() for v in vals], "o" + ls, color=COLORS[model],
                    label=f"{MODEL_TITLES[model]}, {SETTING_TITLES[s]}")
            ax.fill_between(ns, cis[:, 0], cis[:, 1], color=COLORS[model], alpha=0.15)
    for ax, ylabel in ((axes[0][0], "mean benchmark return"), (axes[0][1], "1-step MSE (held-out expert)")):
        ax.set_xscale("log")
        ax.set_xlabel("training episodes")
        ax.set_ylabel(ylabel + "\n(95% CI over seeds)")
    axes[0][1].set_yscale("log")
    axes[0][0].legend(fontsize=7)
    save_figure(fig, os.path.join(out, "study_small_sample.png"))


def report_action_encoding(results, out):
    rng = np.random.default_rng(0)
    g = study_groups(results, lambda c: (c["model"], c["variant"]))
    H = len(results[0]["pred_error"])
    rows, finding = [], []
    md = ["# Study: action encoding (index vs one-hot), Random Actions", "",
          "Mean over seeds [95% t-interval]; return on the benchmark, open-loop MSE on held-out expert "
          "episodes; p: permutation test one-hot vs index over seeds.", "",
          *md_head("model", "actions", "parameters", "return", "step 1 MSE", f"step {H} MSE")]
    for model, enc in product(("smawm",), planner.ACTION_ENCODINGS):
        grp = g.get((model, enc))
        if not grp:
            continue
        ret, e = seed_means(grp), pred_errors(grp)
        lo, hi = t_interval(ret)
        rows.append(dict(model=model, encoding=enc, n_params=int(grp[0]["n_params"]), n_seeds=len(ret),
                         return_mean=float(ret.mean()), return_lo=lo, return_hi=hi,
                         **{f"mse_step{k + 1}": float(e[:, k].mean()) for k in range(H)}))
        md.append(md_row(MODEL_TITLES[model], enc, grp[0]["n_params"], ci_text(ret, 1), ci_text(e[:, 0], 3),
                         ci_text(e[:, -1], 3)))
    md += ["", *md_head("model", "return, one-hot - index", "p", "step 1 MSE ratio (one-hot / index)", "p",
                        f"step {H} ratio", "p")]
    for model in ("smawm",):
        i, o = g.get((model, "index")), g.get((model, "onehot"))
        if not (i and o):
            continue
        ri, ro, ei, eo = seed_means(i), seed_means(o), pred_errors(i), pred_errors(o)
        p = [permutation_test(ro, ri, rng), permutation_test(eo[:, 0], ei[:, 0], rng),
             permutation_test(eo[:, -1], ei[:, -1], rng)]
        md.append(md_row(MODEL_TITLES[model], f"{ro.mean() - ri.mean():+.1f}", fmt_p(p[0]),
                         f"{eo[:, 0].mean() / ei[:, 0].mean():.2f}", fmt_p(p[1]),
                         f"{eo[:, -1].mean() / ei[:, -1].mean():.2f}", fmt_p(p[2])))
        finding.append(f"{MODEL_TITLES[model]} return {ci_text(ro, 1)} one-hot against {ci_text(ri, 1)} "
                       f"index ({p_text(p[0])}), 1-step MSE {eo[:, 0].mean():.3f} against "
                       f"{ei[:, 0].mean():.3f} ({p_text(p[1])})")
    md += ["", "## Finding", "", "; ".join(finding) + "."]
    action_encoding_figure(g, out)
    cols = ["model", "encoding", "n_params", "n_seeds", "return_mean", "return_lo", "return_hi",
            *(f"mse_step{k + 1}" for k in range(H))]
    return write_study_files(out, "action_encoding", cols, rows, md)


def action_encoding_figure(g, out):
    fig, axes = _plt().subplots(1, 2, figsize=(9.0, 3.6), squeeze=False)
    cells = list(product(("smawm",), planner.ACTION_ENCODINGS))
    for k, (model, enc) in enumerate(cells):
        grp = g.get((model, enc))
        if not grp:
            continue
        color, label = STUDY_COLORS[(model, 1 if enc == "index" else 2)], f"{MODEL_TITLES[model]}, {enc}"
        ret = seed_means(grp)
        lo, hi = t_interval(ret)
        axes[0][0].scatter(np.full(len(ret), k), ret, s=10, alpha=0.5, color=color)
        yerr = [[ret.mean() - lo], [hi - ret.mean()]] if len(ret) > 1 else None
        axes[0][0].errorbar([k], [ret.mean()], yerr=yerr, fmt="o", capsize=3, color=color, label=label)
        plot_kstep(axes[0][1], pred_errors(grp), color, label, "o-" if enc == "index" else "s--")
    axes[0][0].set_xticks(range(len(cells)), [f"{MODEL_TITLES[m]}\n{e}" for m, e in cells])
    axes[0][0].set_ylabel("mean benchmark return\n(95% CI over seeds)")
    axes[0][1].set_ylabel("MSE on held-out expert episodes")
    axes[0][1].legend(fontsize=7)
    save_figure(fig, os.path.join(out, "study_action_encoding.png"))


def report_four_agents(results, out):
    rng = np.random.default_rng(0)
    g = study_groups(results, lambda c: c["model"])
    H = len(results[0]["pred_error"])
    rows = []
    md = ["# Study: four agents (simple_tag, random dataset)", "",
          "Open-loop MSE on the good agent's 14 observation values of held-out random simple_tag episodes, "
          "mean over seeds [95% t-interval]; SMAWM with K = 4 slots of 5.", "",
          *md_head("model", "parameters", "seeds", *(f"step {k + 1}" for k in range(H)))]
    for model in (m for m in ("smawm", "wm") if m in g):
        e, n_params = pred_errors(g[model]), g[model][0]["n_params"]
        rows += [ci_row(e[:, k], "mse", model=model, n_params=int(n_params), n_seeds=len(e), step=k + 1)
                 for k in range(H)]
        md.append(md_row(MODEL_TITLES[model], n_params, len(e), *(ci_text(e[:, k], 4) for k in range(H))))
    if "smawm" in g and "wm" in g:
        em, ew = pred_errors(g["smawm"]), pred_errors(g["wm"])
        p = [permutation_test(em[:, k], ew[:, k], rng) for k in range(H)]
        md += ["", *md_head("step", "SMAWM / WM", "p")]
        md += [md_row(k + 1, f"{em[:, k].mean() / ew[:, k].mean():.2f}", fmt_p(p[k])) for k in range(H)]
        md += ["", "## Finding", "",
               f"SMAWM (K = 4, {g['smawm'][0]['n_params']} parameters) against WM "
               f"({g['wm'][0]['n_params']}): "
               f"step-1 MSE {ci_text(em[:, 0], 3)} against {ci_text(ew[:, 0], 3)} ({p_text(p[0])}), "
               f"step {H} {ci_text(em[:, -1], 3)} against {ci_text(ew[:, -1], 3)} ({p_text(p[-1])})."]
    fig, ax = _plt().subplots(figsize=(4.8, 3.6))
    for model in (m for m in ("wm", "smawm") if m in g):
        plot_kstep(ax, pred_errors(g[model]), COLORS[model],
                   f"{MODEL_TITLES[model]} ({g[model][0]['n_params']} parameters)")
    ax.set_ylabel("MSE, good agent's observation")
    ax.set_title("simple_tag, 4 agents (random data)")
    ax.legend(fontsize=7)
    save_figure(fig, os.path.join(out, "study_four_agents.png"))
    cols = ["model", "n_params", "n_seeds", "step", "mse", "ci_lo", "ci_hi"]
    return write_study_files(out, "four_agents", cols, rows, md)


# --- planning: the opponent model and MPC with SMAWM or the simulator ---
# mpc_sim plans with the simulator (the upper bound), mpc_smawm with the paper's SMAWM and an opponent head
# (mpc.fit_opponent on the same data), mpc_smawm_none with the others at "none", mpc_wm with WM (others
# "none": SMAWM's failure or any model's?). others_kstep plans nothing: the head's held-out accuracy,
# SMAWM's and WM's k-step error with the others' actions given, predicted (the head's most likely action on
# each of the model's own predicted steps) or "none", and how each predicted return responds to the
# learner's actions.

PLANNING_HORIZON = 10        # steps of the k-step prediction error
OTHERS_CONDITIONS = {"smawm": ("given", "predicted", "none"), "wm": ("given", "predicted", "none")}
WM_KEYS = ("vae", "mdrnn", "vae_train", "mdrnn_train")
PLANNING_MODELS = ("mpc_smawm", "mpc_smawm_none", "mpc_wm")
PLANNING_TITLES = {"mpc_sim": "MPC-simulator", "mpc_sim_greedy": "MPC-simulator, greedy experts",
                   "mpc_smawm": "MPC-SMAWM (opponent model)", "mpc_smawm_none": "MPC-SMAWM, others 'none'",
                   "mpc_wm": "MPC-WM, others 'none'"}
CONDITION_TITLES = {"given": "given", "predicted": "predicted (opponent model's most likely)", "none": "none"}


def planning_settings(budget):
    """The MPCConfig every planning study plans with, and its action-sensitivity measurement."""
    mpc_cfg = asdict(mpc.MPCConfig(**budget.get("planning_mpc", {})))
    sensitivity = dict(budget.get("planning_sensitivity", dict(n_worlds=50, n_seqs=64)),
                       horizon=mpc_cfg["horizon"], models=["smawm", "wm"])
    return mpc_cfg, sensitivity


# The simulator references: MPC with the true simple_adversary, the experts eps-greedy as the benchmark plays
# them (one draw per candidate) or greedy (the planner's own assumption: the opponent head's most likely
# actions), at the same CEM budget. A planner is reported against the best of them.
SIMULATORS = {"mpc_sim": envs.EPS, "mpc_sim_greedy": 0.0}       # the experts' eps inside the simulator


def simulator_runs(budget, mpc_cfg, seeds):
    """MPC with the true simulator, every reference, on `seeds`."""
    return [dict(model=name, setting="-", seed=seed, mpc=mpc_cfg, eval_episodes=budget["eval_episodes"],
                 budget=budget["name"], physics=budget["physics"]) for name in SIMULATORS for seed in seeds]


def best_simulator(g):
    """The strongest simulator reference among the study's groups g: its runs, or None."""
    sims = [g[(m, "-")] for m in SIMULATORS if (m, "-") in g]
    return max(sims, key=lambda grp: seed_means(grp).mean()) if sims else None


def validation_seeds(n):
    """The first n validation runs' seeds: every choice is made on these, never on test runs."""
    return list(range(ppo.VALIDATION_SEED, ppo.VALIDATION_SEED + n))


def plan_planning_paper(budget):
    mpc_cfg, sensitivity = planning_settings(budget)
    runs = simulator_runs(budget, mpc_cfg, range(budget["seeds"]))
    for seed in range(budget["seeds"]):
        for setting in SETTINGS:
            data = dict(setting=setting, n_episodes=budget["n_episodes"], seed=DATA_SEEDS[setting])
            heldout = _heldout(budget, PLANNING_HORIZON, setting=setting)
            smawm_run = lambda: dict(world_model_run("smawm", setting, seed, data, heldout, budget),
                                     opponent=dict(hidden=PLANNER["opponent_hidden"], epochs=budget["head_epochs"]))
            wm = world_model_run("wm", setting, seed, data, heldout, budget)
            for model in PLANNING_MODELS:
                base = wm if model == "mpc_wm" else smawm_run()
                runs.append(dict(base, model=model, mpc=mpc_cfg, eval_episodes=budget["eval_episodes"]))
            runs.append(dict(smawm_run(), model="others_kstep", sensitivity=sensitivity,
                             **{k: wm[k] for k in WM_KEYS}))
    return _specs(runs)


# --- The planner: a SMAWM built to plan with, and one ablation row per ingredient ---
# mpc_plan: the Markov input x_t = [o_t, o_t - o_{t-1}, a_{t-1}] with one-hot actions, width 32, 12 latent
# units per agent slot and the 10-step open-loop loss, trained on the Random dataset together with the
# "explore" one (the learner follows its goal with eps 0.5, the others act as in the benchmark); the others'
# actions from an opponent head fitted on the explore data; obs_reward of each decoded step. Each other row
# changes one ingredient. `study planning` measures the planner on every seed against MPC-simulator;
# `study planning_ablation` every row on a few seeds.

PLANNER_DATA_SEED = 3        # the "explore" dataset (the protocol's three settings use 0, 1, 2)
PLANNER = dict(data=("random", "explore"), width=32, latent=12, rollout_steps=10, state_input="markov",
               actions="onehot", opponent=True, reward="obs", opponent_hidden=(64, 64), epochs=12)
PLANNER_VARIANTS = {"mpc_plan": {}, "mpc_plan_frame": dict(state_input="frame"),
                    "mpc_plan_index": dict(actions="index"),
                    "mpc_plan_narrow": dict(width=10), "mpc_plan_latent5": dict(latent=5),
                    "mpc_plan_k1": dict(rollout_steps=1),
                    "mpc_plan_no_opponent": dict(opponent=False),
                    "mpc_plan_reward_head": dict(reward="head"),
                    "mpc_plan_random_data": dict(data=("random",)),
                    "mpc_plan_explore_data": dict(data=("explore",)), "mpc_plan_epochs8": dict(epochs=8),
                    "mpc_plan_head128": dict(opponent_hidden=(128, 128))}
PLANNERS = ("mpc_plan",)      # `study planning`'s planner, on every seed
PLANNER_TITLES = {"mpc_plan": "MPC-planner",
                  "mpc_plan_frame": "one frame o_t (not the Markov input)",
                  "mpc_plan_index": "each action as one index number (not one-hot)",
                  "mpc_plan_narrow": "hidden width 10 (not 32)",
                  "mpc_plan_latent5": "5 latent units per slot (not 12)",
                  "mpc_plan_k1": "one-step loss (k = 1)",
                  "mpc_plan_no_opponent": "others at 'none' (no opponent head)",
                  "mpc_plan_reward_head": "learned reward head (not obs_reward)",
                  "mpc_plan_random_data": "Random data only", "mpc_plan_explore_data": "explore data only",
                  "mpc_plan_epochs8": "8 training epochs (not 12)",
                  "mpc_plan_head128": "opponent head 128 x 128 (not 64 x 64)"}


def planner_data(setting, budget):
    seed = PLANNER_DATA_SEED if setting == "explore" else DATA_SEEDS[setting]
    return dict(setting=setting, n_episodes=budget["n_episodes"], seed=seed)


def planner_config(p):
    """The SMAWMConfig of a planner row p (PLANNER with one variant's change)."""
    w = p["width"]
    return planner.PlannerConfig(latent_dim=p["latent"], hidden=(w, w), gnn_hidden=(w, w), message_dim=w,
                                 state_input=p["state_input"], action_encoding=p["actions"],
                                 rollout_steps=p["rollout_steps"])


def planner_runs(budget, names, seeds, compare_history=False):
    """The planner rows `names` on `seeds` (planner_epochs caps the epochs: the quick budget's 1);
    compare_history: also plan with the others' true a_{t-1}, a peek, to measure what it was worth."""
    mpc_cfg, sensitivity = planning_settings(budget)
    runs = []
    for name in names:
        p = dict(PLANNER, **PLANNER_VARIANTS[name])
        k, cfg = p["rollout_steps"], planner_config(p)
        train = dict(epochs=min(p["epochs"], budget["planner_epochs"]), batch_size=26 if k > 1 else 256)
        data = [planner_data(setting, budget) for setting in p["data"]]
        for seed in seeds:
            heldout = _heldout(budget, PLANNING_HORIZON)
            c = world_model_run("smawm", "+".join(p["data"]), seed, data[0], heldout, budget, cfg)
            c["train"].update(train)
            wm = world_model_run("wm", c["setting"], seed, data[0], heldout, budget)   # the same data
            c.update({key: wm[key] for key in WM_KEYS})
            runs.append(dict(c, model=name, mpc=mpc_cfg, eval_episodes=budget["eval_episodes"],
                             planner=dict(p, data=data, opponent_data=planner_data("explore", budget),
                                          head_epochs=budget["head_epochs"], compare_history=compare_history),
                             sensitivity={k: v for k, v in sensitivity.items() if k != "models"}))
    return runs


def plan_planning(budget):
    """The planner against the simulator references on every test seed."""
    seeds = range(budget["planner_seeds"])
    runs = simulator_runs(budget, planning_settings(budget)[0], seeds)
    return _specs(runs + planner_runs(budget, PLANNERS, seeds, compare_history=True))


def plan_planning_ablation(budget):
    """Every ingredient's row, each changing one from the planner's, on a few validation seeds: the planner's
    design is chosen on this table."""
    seeds = validation_seeds(budget["ablation_seeds"])
    runs = simulator_runs(budget, planning_settings(budget)[0], seeds)
    return _specs(runs + planner_runs(budget, PLANNER_VARIANTS, seeds))


def execute_planner_run(run, out):
    """Train the planner's SMAWM and heads, measure prediction and action sensitivity, then plan."""
    c, rid, t0 = run["config"], run["id"], time.perf_counter()
    result, eval_seed, p, seed = new_result(run), ppo.eval_seed(c["seed"]), c["planner"], c["seed"]
    get = lambda d: get_dataset(out, d["setting"], d["n_episodes"], d["seed"], c["physics"])
    raws = [get(d) for d in p["data"]]
    data = {k: np.concatenate([model_data(raw)[k] for raw in raws]) for k in ("obs", "actions", "next_obs")}
    model, hist = train_planner_run(c, data, rid)
    result["wm_history"], result["n_params"] = jsonable(hist), int(model.param_breakdown()["total"])
    result["times"]["smawm"] = time.perf_counter() - t0
    head_train = smawm.TrainConfig(epochs=p["head_epochs"], seed=seed)
    heldout = get(dict(c["heldout"], setting=c["heldout"].get("setting", "expert")))
    others, reward = None, None
    if p["opponent"]:
        others = mpc.fit_opponent(get(p["opponent_data"]), head_train, p["opponent_hidden"], seed)
        result["opponent_accuracy"] = mpc.opponent_accuracy(others, heldout).tolist()
    if p["reward"] == "head":
        reward = mpc.fit_reward(model, {**data, "rewards": np.concatenate([r["rewards"] for r in raws])},
                                head_train, seed=seed)
    result["times"]["planner_training"] = time.perf_counter() - t0          # SMAWM and its heads
    result["n_params_heads"] = sum(int(h.P.size()) for h in (others, reward) if isinstance(h, mpc.Head))
    h = c["heldout"]["horizon"]
    result["kstep"] = prediction_error(model.predict, heldout, h, history=model.reads_history)
    result["kstep_persistence"] = prediction_error(lambda o, a: np.repeat(o[:, None], h, 1), heldout, h)
    result["kstep_wm"] = prediction_error(train_wm(c, data, rid)[0].predict, heldout, h)
    result["times"]["world_model"] = time.perf_counter() - t0
    planner = mpc.SMAWMModel(model, others, reward=reward)
    sensitivity = lambda m: mpc.action_sensitivity(m, seed=seed, physics=c["physics"], **c["sensitivity"])
    result["sensitivity"] = sensitivity(planner)
    if p["opponent"] and p["reward"] == "obs":          # which half loses the correlation: swap in the truth
        experts = mpc.SMAWMModel(model, mpc.ExpertOpponent())
        result["sensitivity_parts"] = {"physics_head": sensitivity(mpc.SimulatorModel(others=others)),
                                       "model_experts": sensitivity(experts)}
    t1 = time.perf_counter()
    controller = mpc.MPC(planner, mpc.MPCConfig(**{**c["mpc"], "seed": seed}))
    returns = mpc.evaluate(controller, c["eval_episodes"], seed=eval_seed, physics=c["physics"])
    result["times"]["planning"] = time.perf_counter() - t1
    result["eval"] = eval_result(returns, c["eval_episodes"], eval_seed, c["physics"])
    if p["compare_history"]:                     # the same model and episodes with the others' true a_{t-1}
        peek = mpc.SMAWMModel(model, others, reward=reward, true_history=True)
        controller = mpc.MPC(peek, mpc.MPCConfig(**{**c["mpc"], "seed": seed}))
        returns = mpc.evaluate(controller, c["eval_episodes"], seed=eval_seed, physics=c["physics"])
        result["eval_true_history"] = eval_result(returns, c["eval_episodes"], eval_seed, c["physics"])
    return finish_run(out, result, t0)


def opponent_accuracy(head, train_actions, heldout):
    """Per other agent: held-out accuracy of the most likely action, and of the training majority class."""
    obs, actions, _ = smawm.transitions(model_data(heldout))
    target = actions[:, head.others]                                     # (N, K-1)
    majority = [np.bincount(train_actions[..., k].ravel(), minlength=smawm.N_ACTIONS).argmax()
                for k in head.others]
    base = [(target[:, i] == m).mean() for i, m in enumerate(majority)]
    return {"agents": [envs.SimpleAdversary.agents[k] for k in head.others],
            "accuracy": mpc.opponent_accuracy(head, model_data(heldout)).tolist(),
            "majority": np.asarray(base, np.float64).tolist()}


def others_predictors(head, model, stepper):
    """{condition: predict(obs0, joint actions)} for a SMAWM or WM `model`; stepper: the same model as mpc's
    stepper with the opponent head, for the "predicted" condition."""
    def none(a):
        a = a.copy()
        a[..., head.others] = 0
        return a
    return {"given": model.predict,
            "predicted": lambda o, a: mpc.rollout_obs(stepper, o, a[..., mpc.LEARNER_INDEX]),
            "none": lambda o, a: model.predict(o, none(a))}


def paper_opponent(c, raw):
    """The opponent head of a planning_paper run: fitted on the run's own dataset."""
    train = smawm.TrainConfig(epochs=c["opponent"]["epochs"], seed=c["seed"])
    return mpc.fit_opponent(raw, train, tuple(c["opponent"]["hidden"]), c["seed"])


def execute_study_run(run, out):
    """run_sweep's worker: MPC and others_kstep runs here, every other run by run_all.execute_run."""
    c, rid = run["config"], run["id"]
    if c["model"] in PLANNER_VARIANTS:
        return execute_planner_run(run, out)
    if c["model"] in DYNA_AGENTS:
        return execute_dyna_run(run, out)
    if not (c["model"].startswith("mpc_") or c["model"] == "others_kstep"):
        options = "state_input" in c.get("smawm", {})                  # a model with the planner's options
        return run_all.execute_run(run, out, train_planner_run if options else None)
    t0 = time.perf_counter()
    result, eval_seed = new_result(run), ppo.eval_seed(c["seed"])
    if c["model"] in SIMULATORS:                                       # plans in the benchmark's own world
        model_for_mpc = mpc.SimulatorModel(eps=SIMULATORS[c["model"]], seed=c["seed"])
    else:                          # train the run's world model (the WM or an SMAWM with its opponent head)
        raw = get_dataset(out, c["data"]["setting"], c["data"]["n_episodes"], c["data"]["seed"], c["physics"])
        model, hist = (train_wm if c["model"] == "mpc_wm" else train_smawm_run)(c, model_data(raw), rid)
        if c["model"] != "mpc_wm":
            run_all.save_owned(out, result, model, ".model.npz")
        result["wm_history"] = jsonable(hist)
        result["n_params"] = int(model.param_breakdown()["total"])
        result["times"]["world_model"] = time.perf_counter() - t0
        if c["model"] == "others_kstep":
            return measure_others(c, out, result, model, raw, t0)
        others = paper_opponent(c, raw) if c["model"] == "mpc_smawm" else None
        model_for_mpc = mpc.WMModel(model) if c["model"] == "mpc_wm" else mpc.SMAWMModel(model, others)
    t1 = time.perf_counter()
    controller = mpc.MPC(model_for_mpc, mpc.MPCConfig(**{**c["mpc"], "seed": c["seed"]}))
    returns = mpc.evaluate(controller, c["eval_episodes"], seed=eval_seed, physics=c["physics"])
    result["times"]["planning"] = time.perf_counter() - t1
    result["eval"] = eval_result(returns, c["eval_episodes"], eval_seed, c["physics"])
    result.setdefault("n_params", 0)
    return finish_run(out, result, t0)


def measure_others(c, out, result, model, raw, t0):
    """The others_kstep run: train the WM and the opponent head too, then measure (see the section comment)."""
    wm, wm_hist = train_wm(c, model_data(raw), result["id"])
    result["wm_baseline_history"] = jsonable(wm_hist)
    result["n_params_wm"] = int(wm.param_breakdown()["total"])
    head = paper_opponent(c, raw)
    h = c["heldout"]
    heldout = get_dataset(out, h.get("setting", "expert"), h["n_episodes"], h["seed"], c["physics"])
    result["opponent"] = opponent_accuracy(head, raw["actions"], heldout)
    steppers = {"smawm": mpc.SMAWMModel(model, head), "wm": mpc.WMModel(wm, head)}
    result["kstep"] = {name: {cond: prediction_error(fn, heldout, h["horizon"])
                              for cond, fn in others_predictors(head, m, steppers[name]).items()}
                       for name, m in (("smawm", model), ("wm", wm))}
    sens = {k: v for k, v in c["sensitivity"].items() if k != "models"}
    planners = {"smawm": steppers["smawm"], "wm": mpc.WMModel(wm)}
    result["sensitivity"] = {name: mpc.action_sensitivity(planners[name], seed=c["seed"],
                                                          physics=c["physics"], **sens)
                             for name in c["sensitivity"]["models"]}
    result["eval"] = None
    return finish_run(out, result, t0)


PLANNING_COLS = ["kind", "model", "setting", "n_seeds", "what", "mean", "ci_lo", "ci_hi"]


def report_planning_paper(results, out):
    """study_planning_paper.{md,csv,png}: the paper's SMAWM as a planner: returns, opponent model, k-step
    errors, action sensitivity, finding."""
    g = study_groups(results, lambda c: (c["model"], c["setting"]))
    measured = {s: g[("others_kstep", s)] for s in SETTINGS if ("others_kstep", s) in g}
    md, rows = ["# Study: planning with the paper's SMAWM (MPC)", ""], []
    for lines, new_rows in (planning_returns_md(g), opponent_md(measured), others_kstep_md(measured),
                            sensitivity_md(measured)):
        md += lines
        rows += new_rows
    md += ["", "## Finding", "", planning_finding(g, np.random.default_rng(0))]
    planning_figure(g, out)
    write_planning_summary(out, "planning_paper", rows)
    return write_study_files(out, "planning_paper", PLANNING_COLS, rows, md)


def report_planner(name, results, out):
    """study_NAME.{md,csv,png} for `planning` and `planning_ablation`: the planner's rows against
    MPC-simulator, with their prediction errors, action sensitivity and costs."""
    g = study_groups(results, lambda c: (c["model"], c["setting"]))
    title = ("the planner against MPC-simulator" if name == "planning" else
             "the planner's ablation, one ingredient changed per row")
    md, rows = [f"# Study: {title}", ""], []
    for lines, new_rows in (planning_returns_md(g), planner_md(g), sensitivity_parts_md(g)):
        md += lines
        rows += new_rows
    md += ["", "## Finding", "", planner_finding(g, np.random.default_rng(0))]
    planner_figure(g, out, name)
    write_planning_summary(out, name, rows)
    return write_study_files(out, name, PLANNING_COLS, rows, md)


SUMMARY_COLS = ("controller", "setting", "physics", "n_seeds", "mean", "ci_lo", "ci_hi")


def write_planning_summary(out, name, rows):
    """NAME_summary.csv: the returns, one row per controller and setting (MPC-simulator's setting is "-")."""
    world = sweep_world(out) or "-"
    write_csv(os.path.join(out, f"{name}_summary.csv"), SUMMARY_COLS,
              [dict(r, controller=r["model"], physics=world) for r in rows if r["kind"] == "return"])


def planning_returns_md(g):
    md, rows = [], []
    mpc_runs = [grp[0] for (model, _), grp in g.items() if model in PLANNING_TITLES]
    if mpc_runs:                   # (a report of a partly failed study shows what finished)
        cfg, n_eval = mpc_runs[0]["config"]["mpc"], mpc_runs[0]["config"]["eval_episodes"]
        md += [f"MPC: horizon {cfg['horizon']}, {cfg['candidates']} candidates, {cfg['iterations']} CEM "
               "iteration(s), re-planned every step. Mean benchmark return over seeds [95% t-interval], "
               f"each seed evaluated on {n_eval} held-out episodes (the sweep's evaluation seeds). Compare "
               "with Table 1 (PPO-SMAWM, PPO-WM) and the reference learners.", ""]
    md += md_head("controller", "setting", "seeds", "return", "planning s / run")
    for (model, setting), grp in sorted(g.items()):
        if model in PLANNING_TITLES:
            x, t = seed_means(grp), np.mean([r["times"]["planning"] for r in grp])
            rows.append(ci_row(x, kind="return", model=model, setting=setting, n_seeds=len(x), what="return"))
            md.append(md_row(PLANNING_TITLES[model], setting, len(x), ci_text(x, 1), f"{t:.1f}"))
    return md, rows


def planner_md(g):
    """The planner's rows with their measurements (kind "return" joins the summary CSV)."""
    best = best_simulator(g)
    ablation = sum(m in PLANNER_VARIANTS for m, _ in g) > 1
    md = ["", "## The planner and its ablation (one ingredient changed per row)" if ablation else
          "## The planner", "",
          *md_head("controller", "data", "parameters (with heads)", "seeds", "return", "/ best simulator",
                   "opponent accuracy",
                   "spread / simulator's", "correlation", "first action", "step-10 MSE: model / copy / WM",
                   "train s", "ms / MPC step")]
    rows = []
    for name in PLANNER_VARIANTS:
        grp = next((v for (m, _), v in g.items() if m == name), None)
        if grp:
            x, r = seed_means(grp), grp[0]
            ratio = "-" if best is None else f"{np.mean(x / on_seeds(best, grp)):.2f}"   # paired on seeds
            params = f"{r['n_params']:,} ({r['n_params'] + r.get('n_params_heads', 0):,})"
            md.append(md_row(PLANNER_TITLES[name], r["config"]["setting"], params, len(x), ci_text(x, 1),
                             ratio, *planner_cells(grp)))
            rows.append(ci_row(x, kind="return", model=name, setting=r["config"]["setting"],
                               n_seeds=len(x), what="return"))
            if all("eval_true_history" in r for r in grp):        # the same model, a peek at the others
                y = np.array([r["eval_true_history"]["mean"] for r in grp])
                md.append(md_row(PLANNER_TITLES[name] + ", the others' true a_{t-1}", r["config"]["setting"],
                                 params, len(y), ci_text(y, 1), "-" if best is None else
                                 f"{np.mean(y / on_seeds(best, grp)):.2f}", *["-"] * 7))
                rows.append(ci_row(y, kind="return", model=name + "_true_history",
                                   setting=r["config"]["setting"], n_seeds=len(y), what="return"))
    md += ["", "Parameters: SMAWM's (with its opponent and reward heads). / best simulator: the mean of the "
           "per-seed ratios to the strongest simulator reference. "
           "Opponent accuracy: the adversary / agent_1 on held-out expert episodes (the eps-greedy bound "
           "is about 0.84). Spread, correlation and first action: mpc.action_sensitivity (first action: how "
           "often the model's best first action is the simulator's; chance 20%). "
           "Step-10 MSE: open loop on held-out expert episodes, against copying the last "
           "frame and the WM trained on the same data. Train s: SMAWM and its heads, one core. "
           "ms / MPC step: per benchmark step, scaled to 100 worlds."]
    return md, rows


SENSITIVITY_PARTS = {"planner": "the planner: learned transition, opponent head",
                     "physics_head": "exact physics, the opponent head",
                     "model_experts": "the learned transition, the exact greedy experts"}


def sensitivity_parts_md(g):
    """Where a planner's correlation with the true return is lost: its transition and its opponent head, each
    swapped for the truth (exact physics; mpc.ExpertOpponent), on the same states and sequences."""
    md = ["", "## Where the correlation is lost: each half of the planner swapped for the truth", "",
          *md_head("planner", "seeds", "model", "correlation", "first action", "spread / simulator's")]
    rows = []
    for name in PLANNER_VARIANTS:
        grp = next((v for (m, _), v in g.items() if m == name), [])
        grp = [r for r in grp if "sensitivity_parts" in r]
        for part, title in SENSITIVITY_PARTS.items() if grp else ():
            sens = [r["sensitivity"] if part == "planner" else r["sensitivity_parts"][part] for r in grp]
            corr = np.array([s["corr"] for s in sens])
            first = np.nanmean([s["first_agree"] for s in sens])
            share = np.mean([s["spread_model"] / s["spread_sim"] for s in sens])
            md.append(md_row(PLANNER_TITLES[name], len(grp), title, ci_text(corr, 2), f"{first:.0%}",
                             f"{share:.0%}"))
            rows.append(ci_row(corr, kind="sensitivity", model=name, setting=part, n_seeds=len(grp),
                               what="correlation"))
    if not rows:
        return [], []
    return md + ["", "The truth is the simulator with greedy experts, as in the planner's table. A half that "
                 "costs little correlation when swapped for the truth is not what limits the planner."], rows


def planner_cells(grp):
    """opponent accuracy, spread share, correlation, first-action agreement, step-10 MSE, train s, ms per MPC
    step (100 worlds)"""
    mean = lambda key, f: np.mean([f(r) for r in grp]) if all(key in r for r in grp) else None
    acc = [r["opponent_accuracy"] for r in grp] if all("opponent_accuracy" in r for r in grp) else None
    share = mean("sensitivity", lambda r: r["sensitivity"]["spread_model"] / r["sensitivity"]["spread_sim"])
    corr = mean("sensitivity", lambda r: r["sensitivity"]["corr"])
    first = mean("sensitivity", lambda r: r["sensitivity"].get("first_agree", np.nan))   # nan: not measured
    step10 = [mean(key, lambda r: r[key][-1]) for key in ("kstep", "kstep_persistence", "kstep_wm")]
    train = mean("times", lambda r: r["times"]["planner_training"])
    steps = lambda r: envs.BENCH_STEPS * r["config"]["eval_episodes"] / 100      # in units of 100 worlds
    ms = mean("times", lambda r: 1000 * r["times"]["planning"] / steps(r))
    return (" / ".join(f"{a:.3f}" for a in np.mean(acc, 0)) if acc else "-", f"{share:.0%}", f"{corr:+.2f}",
            "-" if first is None or np.isnan(first) else f"{first:.0%}",
            " / ".join("-" if e is None else f"{e:.4f}" for e in step10), f"{train:.0f}", f"{ms:.0f}")


def opponent_md(measured):
    md = ["", "## The opponent model: held-out accuracy against the majority class", "",
          *md_head("setting", "agent", "accuracy", "majority class")]
    rows = []
    for setting, grp in measured.items():
        for i, agent in enumerate(grp[0]["opponent"]["agents"]):
            acc = np.array([r["opponent"]["accuracy"][i] for r in grp])
            base = np.array([r["opponent"]["majority"][i] for r in grp])
            rows.append(ci_row(acc, kind="opponent", model="smawm", setting=setting, n_seeds=len(acc),
                               what=f"accuracy {agent}"))
            md.append(md_row(setting, agent, ci_text(acc, 3), f"{base.mean():.3f}"))
    md += ["", "On the expert data the experts' eps-greedy policies bound the accuracy at about 0.84."]
    return md, rows


def others_kstep_md(measured):
    show = sorted({1, 2, min(5, PLANNING_HORIZON), PLANNING_HORIZON})
    md = ["", "## k-step prediction error: the others' actions given, predicted, or 'none' "
          "(SMAWM and WM)", "",
          "MSE of the learner's 10 observation values on held-out episodes of the model's own setting; "
          "'predicted' hands both models the same guesses (see run_all.py, the planning section).", "",
          *md_head("setting", "others' actions", "model", *(f"step {k}" for k in show))]
    rows = []
    for (setting, grp), cond, name in product(measured.items(), OTHERS_CONDITIONS["smawm"], ("smawm", "wm")):
        if cond in OTHERS_CONDITIONS[name]:
            e = kstep(grp, name, cond)
            md.append(md_row(setting, CONDITION_TITLES[cond], MODEL_TITLES[name],
                             *(ci_text(e[:, k - 1], 4) for k in show)))
            rows += [ci_row(e[:, k], kind=f"kstep_{cond}", model=name, setting=setting, n_seeds=len(e),
                            what=f"step {k + 1}") for k in range(e.shape[1])]
    return md, rows


def sensitivity_md(measured):
    if not measured:
        return [], []
    sens = next(iter(measured.values()))[0]["config"]["sensitivity"]
    md = ["", "## Does a model's predicted return respond to the learner's actions?", "",
          f"From {sens['n_worlds']} benchmark states (after 5 follow-goal steps), the same "
          f"{sens['n_seqs']} random sequences of {sens['horizon']} learner actions scored by the model "
          "(SMAWM: others from the opponent head; WM: others 'none') and by the simulator (experts greedy): std of the "
          "return over sequences, and their correlation per state (mpc.action_sensitivity).", "",
          *md_head("setting", "model", "spread, model", "spread, simulator", "correlation")]
    rows = []
    for (setting, grp), name in product(measured.items(), sens["models"]):
        vals = sensitivity_values(grp, name)
        md.append(md_row(setting, MODEL_TITLES[name], *(ci_text(v, 3) for v in vals.values())))
        rows += [ci_row(v, kind="sensitivity", model=name, setting=setting, n_seeds=len(v), what=k)
                 for k, v in vals.items()]
    return md, rows


def kstep(group, name, cond):
    return np.array([r["kstep"][name][cond] for r in group], np.float64)     # (seeds, horizon)


def sensitivity_values(group, name):
    """{"spread_model", "spread_sim", "corr"}: one value per seed each"""
    return {k: np.array([r["sensitivity"][name][k] for r in group])
            for k in ("spread_model", "spread_sim", "corr")}


def planning_finding(g, rng):
    """Per setting: MPC-SMAWM with against without the opponent model, and the predicted returns' spread."""
    cells = []
    for setting in SETTINGS:
        parts, a, b = [], g.get(("mpc_smawm", setting)), g.get(("mpc_smawm_none", setting))
        if a and b:
            d = seed_means(a) - seed_means(b)
            lo, hi = t_interval(d)
            p = paired_permutation_test(d, rng)
            parts.append(f"MPC-SMAWM's return with the opponent model minus with the others at 'none' "
                         f"{d.mean():+.1f} [{fmt(lo, 1)}, {fmt(hi, 1)}] ({p_text(p)})")
        if ("others_kstep", setting) in g:
            sm, wm = ({k: v.mean() for k, v in sensitivity_values(g[("others_kstep", setting)], m).items()}
                      for m in ("smawm", "wm"))
            parts.append(f"SMAWM's predicted return spreads {sm['spread_model']:.3f} (correlation "
                         f"{sm['corr']:+.2f} with the true return) against WM's {wm['spread_model']:.3f} "
                         f"({wm['corr']:+.2f}) and the simulator's {sm['spread_sim']:.3f}")
        if parts:
            cells.append(f"{setting}: {'; '.join(parts)}.")
    return " ".join(cells)


def paired_text(d, rng):
    """A paired difference over seeds: mean [95% t-interval] (permutation p)."""
    lo, hi = t_interval(d)
    return f"{d.mean():+.1f} [{fmt(lo, 1)}, {fmt(hi, 1)}] ({p_text(paired_permutation_test(d, rng))})"


def planner_finding(g, rng):
    """The planner against MPC-simulator, and the ablation row that loses most against the planner (both
    paired on seeds)."""
    runs, best = {m: v for (m, _), v in g.items() if m in PLANNER_VARIANTS}, best_simulator(g)
    if not runs or best is None:
        return ""
    sim, sim_name = seed_means(best), PLANNING_TITLES[best[0]["config"]["model"]]
    shown = [m for m in PLANNERS if m in runs]
    text = "; ".join(f"{PLANNER_TITLES[m]} scores {seed_means(runs[m]).mean():.1f} on {len(runs[m])} seeds, "
                     f"{seed_means(runs[m]).mean() / sim.mean():.2f} x {sim_name}'s {sim.mean():.1f}, "
                     "a paired difference of "
                     f"{paired_text(seed_means(runs[m]) - on_seeds(best, runs[m]), rng)}"
                     for m in shown)
    x = seed_means(runs["mpc_plan"]) if "mpc_plan" in runs else np.array([])
    drops = {m: x[:len(v)] - seed_means(v) for m, v in runs.items() if m != "mpc_plan" and len(v) <= len(x)}
    if drops:
        worst = max(drops, key=lambda m: drops[m].mean())
        d = drops[worst]
        text += (f"; against the planner, the costliest change is '{PLANNER_TITLES[worst]}': "
                 f"{paired_text(-d, rng)} on {len(d)} paired seeds")
    return text + "."


def planning_figure(g, out):
    fig, axes = _plt().subplots(2, 2, figsize=(9.6, 7.0))
    ax1, width = axes[0, 0], 0.8 / len(PLANNING_MODELS)
    colors = {"mpc_smawm": "tab:blue", "mpc_smawm_none": "tab:cyan", "mpc_wm": "tab:orange"}
    for (k, model), (i, setting) in product(enumerate(PLANNING_MODELS), enumerate(SETTINGS)):
        if (model, setting) in g:            # bars: the controllers, grouped by the data they learned from
            x = seed_means(g[(model, setting)])
            lo, hi = t_interval(x)
            pos = i + (k - (len(PLANNING_MODELS) - 1) / 2) * width
            ax1.bar(pos, x.mean(), width, color=colors[model], label=PLANNING_TITLES[model] if i == 0 else None)
            if np.isfinite(lo):
                ax1.errorbar(pos, x.mean(), [[x.mean() - lo], [hi - x.mean()]], color="k", capsize=2)
    for m, style in zip(SIMULATORS, ("--", ":")):
        if (m, "-") in g:
            ax1.axhline(seed_means(g[(m, "-")]).mean(), color="tab:green", ls=style, label=PLANNING_TITLES[m])
    ax1.set_xticks(range(len(SETTINGS)), [SETTING_TITLES[s] for s in SETTINGS], fontsize=7)
    ax1.set_ylabel("benchmark return")
    ax1.set_title("MPC returns (trained on)")
    if ax1.get_legend_handles_labels()[0]:
        ax1.legend(fontsize=6)
    for ax, setting in zip(axes.ravel()[1:], SETTINGS):
        grp = g.get(("others_kstep", setting))
        if not grp:
            ax.set_visible(False)
            continue
        styles = (("given", "-"), ("predicted", "--"), ("none", ":"))
        for name, (cond, style) in product(("smawm", "wm"), styles):
            plot_kstep(ax, kstep(grp, name, cond), COLORS[name], f"{MODEL_TITLES[name]}, {cond}", style)
        ax.set_ylabel("MSE, learner's observation")
        ax.set_title(f"{SETTING_TITLES[setting]}: others' actions given / predicted / none", fontsize=8)
        ax.legend(fontsize=6)
    save_figure(fig, os.path.join(out, "study_planning_paper.png"))


def planner_figure(g, out, name):
    """Left: each planner row's return beside MPC-simulator's. Right: the k-step error of each row that
    has one, with copying the last frame and the WM on the same data (of the first row)."""
    fig, (ax1, ax2) = _plt().subplots(1, 2, figsize=(10.4, 4.2))
    rows = [(m, grp) for m in (*SIMULATORS, *PLANNER_VARIANTS) for (k, _), grp in g.items() if k == m]
    for i, (m, grp) in enumerate(rows):
        x = seed_means(grp)
        lo, hi = t_interval(x)
        ax1.barh(i, x.mean(), color="tab:green" if m in SIMULATORS else "tab:purple")
        if np.isfinite(lo):
            ax1.errorbar(x.mean(), i, xerr=[[x.mean() - lo], [hi - x.mean()]], color="k", capsize=2)
    ax1.set_yticks(range(len(rows)), [PLANNING_TITLES.get(m) or PLANNER_TITLES[m] for m, _ in rows],
                   fontsize=7)
    ax1.invert_yaxis()
    ax1.set_xlabel("benchmark return (mean over seeds, 95% t-interval)")
    ax1.set_title("MPC returns")
    planners = [(m, grp) for m, grp in rows if m not in SIMULATORS and all("kstep" in r for r in grp)]
    colors = [c for i, c in enumerate(_plt().cm.tab10.colors) if i != 7]     # gray is the WM's
    for (m, grp), color in zip(planners, colors):
        plot_kstep(ax2, np.array([r["kstep"] for r in grp]), color, PLANNER_TITLES[m])
    if planners:
        grp = planners[0][1]
        for key, color, label in (("kstep_persistence", "k", "copy the last frame"),
                                  ("kstep_wm", "gray", "WM, the same data")):
            plot_kstep(ax2, np.array([r[key] for r in grp]), color, label, "--")
        ax2.legend(fontsize=6)
    ax2.set_ylabel("MSE, learner's observation (held-out expert episodes)")
    ax2.set_title("open-loop prediction error")
    save_figure(fig, os.path.join(out, f"study_{name}.png"))


# --- PPO on raw observations tuned per real-step budget: a grid on validation runs ---
# At each budget every config of the grid (worlds x rollout length, making `updates` updates of the budget;
# epochs; learning rate, annealed to 0 or constant) trains on validation seeds and plays validation episodes.
# The best mean return is that budget's winner, which PPO_TUNED holds and test runs measure.

GRID_KEYS = ("num_envs", "rollout_len", "epochs", "lr", "anneal_lr")


# Each world's winners of `study ppo_tuning` (validation runs), by real-step budget; a test checks them
# against docs/data/ppo_tuning_winners_WORLD.csv, the study's own file.
PPO_TUNED = {
    "paper": {
        2_500: dict(num_envs=8, rollout_len=16, epochs=10, lr=0.001, anneal_lr=False),
        5_000: dict(num_envs=4, rollout_len=16, epochs=3, lr=0.001, anneal_lr=False),
        10_000: dict(num_envs=32, rollout_len=16, epochs=3, lr=0.0025, anneal_lr=False),
        20_000: dict(num_envs=16, rollout_len=16, epochs=3, lr=0.001, anneal_lr=False),
        50_000: dict(num_envs=32, rollout_len=64, epochs=3, lr=0.0025, anneal_lr=True),
        500_000: dict(num_envs=256, rollout_len=32, epochs=10, lr=0.005, anneal_lr=True),
    },
    "mpe2": {
        2_500: dict(num_envs=4, rollout_len=16, epochs=3, lr=0.001, anneal_lr=False),
        5_000: dict(num_envs=4, rollout_len=16, epochs=3, lr=0.001, anneal_lr=False),
        10_000: dict(num_envs=32, rollout_len=16, epochs=3, lr=0.0025, anneal_lr=False),
        20_000: dict(num_envs=16, rollout_len=16, epochs=3, lr=0.001, anneal_lr=True),
        50_000: dict(num_envs=64, rollout_len=32, epochs=3, lr=0.001, anneal_lr=False),
        500_000: dict(num_envs=256, rollout_len=32, epochs=10, lr=0.005, anneal_lr=False),
    },
}


def ppo_grid(steps, grid, updates):
    """Every PPO config (a GRID_KEYS dict) of the grid at a budget of `steps` real steps, in grid order."""
    return [dict(zip(GRID_KEYS, v)) for v in product(*(grid[k] for k in GRID_KEYS))
            if updates[0] <= steps // (v[0] * v[1]) <= updates[1]]


def grid_variant(steps, v):
    """A grid run's name: '5k-8x16-e3-lr0.0025-anneal'."""
    return (f"{steps / 1000:g}k-{v['num_envs']}x{v['rollout_len']}-e{v['epochs']}-lr{v['lr']:g}-"
            f"{'anneal' if v['anneal_lr'] else 'constant'}")


def plan_ppo_tuning(budget):
    b, runs = budget["ppo_tuning"], []
    tag = dict(setting="-", eval_episodes=budget["eval_episodes"], budget=budget["name"],
               physics=budget["physics"])
    for steps, seed in product(b["budgets"], validation_seeds(b["seeds"])):
        for v in ppo_grid(steps, b["grid"], b["updates"]):
            cfg = asdict(replace(ppo.PPOConfig(), **v, total_steps=steps))
            runs.append(dict(model="ppo_raw", variant=grid_variant(steps, v), seed=seed, ppo=cfg,
                             real_steps=steps, **tag))
    return _specs(runs)


TUNING_COLS = ["real_steps", *GRID_KEYS, "updates", "n_seeds", "mean", "ci_lo", "ci_hi"]


def tuning_rows(results):
    """One row per (budget, config), seeds pooled; each budget's rows best first."""
    rows = []
    for (steps, _), grp in study_groups(results, lambda c: (c["real_steps"], c["variant"])).items():
        cfg = ppo.PPOConfig(**grp[0]["config"]["ppo"])
        rows.append(ci_row(seed_means(grp), real_steps=steps, **{k: getattr(cfg, k) for k in GRID_KEYS},
                           updates=cfg.num_updates, n_seeds=len(grp)))
    return sorted(rows, key=lambda r: (r["real_steps"], -r["mean"]))


def report_ppo_tuning(results, out):
    """study_ppo_tuning.csv (every config) and ppo_tuning_winners.csv (each budget's best), with a table."""
    rows = tuning_rows(results)
    winners = [r for i, r in enumerate(rows) if i == 0 or rows[i - 1]["real_steps"] != r["real_steps"]]
    world = sweep_world(out) or "-"
    write_csv(os.path.join(out, "ppo_tuning_winners.csv"), ["physics", *TUNING_COLS],
              [dict(w, physics=world) for w in winners])
    md = ["# Study: PPO on raw observations tuned per real-step budget (validation runs)", "",
          *md_head(*TUNING_COLS[:-3], "return [95% t-interval]", "configs tried")]
    for w in winners:
        tried = sum(r["real_steps"] == w["real_steps"] for r in rows)
        md.append(md_row(*(w[c] for c in TUNING_COLS[:-3]), f"{w['mean']:.1f} [{fmt(w['ci_lo'], 1)}, "
                         f"{fmt(w['ci_hi'], 1)}]", tried))
    tuning_figure(rows, winners, out)
    return write_study_files(out, "ppo_tuning", TUNING_COLS, rows, md)


def tuning_figure(rows, winners, out):
    """Every config's validation return at its budget (gray), each budget's winner (black)."""
    fig, ax = _plt().subplots(figsize=(6.4, 4.0))
    ax.plot([r["real_steps"] for r in rows], [r["mean"] for r in rows], ".", color="0.6", ms=3,
            label="a config of the grid")
    ax.plot([w["real_steps"] for w in winners], [w["mean"] for w in winners], "D-", color="k", ms=4,
            label="the budget's winner")
    ax.set(xscale="log", xlabel="real environment steps", ylabel="validation return (mean over seeds)",
           title="PPO on raw observations, tuned per budget")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    save_figure(fig, os.path.join(out, "study_ppo_tuning.png"))


# --- Learning in imagination: the Dyna loop against PPO on raw observations ---
# Dyna-SMAWM: the planner's SMAWM (Markov input, one-hot actions, width 32, the 10-step loss) in dream.train;
# Dyna-WM: the WM baseline in the same loop; both with the opponent head and obs_reward, one row also with a
# learned reward head. PPO on raw observations at the loop's real-step budget and at the full one.

DYNA_AGENTS = {"dyna_smawm": dict(model="smawm"), "dyna_wm": dict(model="wm"),
               "dyna_smawm_reward_head": dict(model="smawm", reward="head")}
AGENT_TITLES = {"dyna_smawm": "Dyna-SMAWM", "dyna_wm": "Dyna-WM",
                "dyna_smawm_reward_head": "Dyna-SMAWM, learned reward head",
                "ppo_raw": "PPO on raw observations",
                "ppo_tuned": "PPO on raw observations, tuned per budget"}
AGENT_COLORS = {"dyna_smawm": "tab:blue", "dyna_wm": "tab:orange", "dyna_smawm_reward_head": "tab:cyan",
                "ppo_raw": "k", "ppo_tuned": "tab:red"}


def dyna_run(name, dyna, seed, budget, variant=None):
    """A Dyna loop's run config: DynaConfig `dyna` (a dict) with the planner's SMAWM or the WM baseline."""
    c = dict(model=name, seed=seed, dyna=asdict(dream.DynaConfig(**dyna)), setting="-",
             eval_episodes=budget["eval_episodes"], budget=budget["name"], physics=budget["physics"])
    if variant:
        c["variant"] = variant
    if c["dyna"]["model"] == "smawm":
        train = smawm.TrainConfig(batch_size=52, seed=seed)                          # epochs: the loop's
        return dict(c, smawm=asdict(planner_config(PLANNER)), train=asdict(train))
    wm = world_model_run("wm", "-", seed, {}, {}, budget)
    return dict(c, **{k: wm[k] for k in WM_KEYS})


def ppo_raw_run(model, steps, cfg, seed, budget, **extra):
    """PPO on raw observations with `cfg` (PPOConfig fields) for a real-step budget of `steps`."""
    return dict(model=model, variant=f"{steps / 1000:g}k", seed=seed, real_steps=steps, setting="-",
                ppo=asdict(replace(ppo.PPOConfig(), **cfg, total_steps=steps)),
                eval_episodes=budget["eval_episodes"], budget=budget["name"], physics=budget["physics"],
                **extra)


def plan_imagination(budget):
    """Every agent on every test seed: the Dyna loops, PPO on raw observations with the main table's settings
    at two budgets, and PPO tuned for each budget (PPO_TUNED)."""
    runs, b = [], budget["imagination"]
    gap = dream.DynaConfig(**b["dyna"]).gap_episodes           # PPO's held-out curve: the loops' episodes
    tuned = PPO_TUNED[budget["physics"]]
    for seed in range(b["seeds"]):
        for name, change in DYNA_AGENTS.items():
            if change.get("reward") == "head" and seed >= b["reward_head_seeds"]:
                continue                                        # the reward head: a comparison on a few seeds
            runs.append(dyna_run(name, {**b["dyna"], **change}, seed, budget))
        for steps in b["ppo_steps"]:
            runs.append(ppo_raw_run("ppo_raw", steps, b["ppo"], seed, budget, curve_every=b["curve_every"],
                                    curve_episodes=gap))
        runs += [ppo_raw_run("ppo_tuned", steps, tuned[steps], seed, budget) for steps in b["tuned_steps"]]
    return _specs(runs)


def execute_dyna_run(run, out):
    """A Dyna loop's run: train it, then evaluate its policy on the held-out episodes."""
    c, rid, t0 = run["config"], run["id"], time.perf_counter()
    result, eval_seed = new_result(run), ppo.eval_seed(c["seed"])
    cfg = dream.DynaConfig(**c["dyna"])
    if cfg.model == "smawm":
        models = dream.Models(planner.PlannerConfig(**c["smawm"]), smawm.TrainConfig(**c["train"]))
    else:
        models = dream.Models(vae_cfg=baselines.VAEConfig(**c["vae"]),
                              mdrnn_cfg=baselines.MDRNNConfig(**c["mdrnn"]),
                              vae_train=baselines.TrainConfig(**c["vae_train"]),
                              mdrnn_train=baselines.TrainConfig(**c["mdrnn_train"]))
    policy, result["dyna"] = dream.train(cfg, models, c["seed"], c["physics"], run_name=rid)
    for part in ("collect", "model", "dream"):
        result["times"][part] = float(np.sum(result["dyna"]["time_" + part]))
    bench = partial(envs.Benchmark, physics=c["physics"])
    ev = ppo.evaluate(policy, bench, ppo.RawFeatures(envs.Benchmark.obs_dim), c["eval_episodes"], eval_seed)
    result["eval"] = eval_result(ev["returns"], c["eval_episodes"], eval_seed, c["physics"])
    result["n_params"] = int(planner.PlannerSMAWM(models.smawm_cfg).param_breakdown()["total"] if cfg.model == "smawm"
                             else baselines.param_breakdown(models.vae_cfg, models.mdrnn_cfg)["total"])
    return finish_run(out, result, t0)


def nominal_steps(r):
    """The real-step budget a run was given (PPO may use less of it: whole updates only)."""
    c = r["config"]
    return c["dyna"]["real_steps"] if "dyna" in c else c["real_steps"]


SAMPLE_COLS = ("agent", "physics", "real_steps", "n_seeds", "mean", "ci_lo", "ci_hi", "p_vs_ppo_tuned")


def sample_efficiency_rows(g, rng):
    """Every agent's return per real-step budget; a learned-model agent's p: the exact sign-flip test of its
    per-seed difference from PPO tuned for the same budget (empty for PPO, or with no such PPO)."""
    tuned = {nominal_steps(grp[0]): grp for (m, _), grp in g.items() if m == "ppo_tuned"}
    rows = []
    for (m, _), grp in sorted(g.items(), key=lambda kv: (nominal_steps(kv[1][0]), kv[0])):
        x, steps = seed_means(grp), nominal_steps(grp[0])
        p = "" if m.startswith("ppo") or steps not in tuned else \
            paired_permutation_test(x - on_seeds(tuned[steps], grp), rng)
        rows.append(dict(ci_row(x, agent=m, real_steps=steps, n_seeds=len(x)), p_vs_ppo_tuned=p))
    return rows


def agent_steps(r):
    """The real environment steps a run learned from."""
    if "dyna" in r:
        return int(r["dyna"]["real_steps"][-1])
    cfg = ppo.PPOConfig(**r["config"]["ppo"])
    return cfg.num_updates * cfg.batch_size


IMAGINATION_COLS = ["kind", "agent", "real_steps", "n_seeds", "mean", "ci_lo", "ci_hi"]


def on_seeds(grp, like):
    """grp's seed means on the seeds of the group `like` (sorted by seed), for paired comparisons."""
    means = {r["config"]["seed"]: r["eval"]["mean"] for r in grp}
    return np.array([means[r["config"]["seed"]] for r in like])


def ppo_groups(g):
    """The PPO runs on raw observations, by budget, smallest first."""
    return sorted((grp for (m, _), grp in g.items() if m == "ppo_raw"), key=lambda grp: agent_steps(grp[0]))


def imagination_rows(g):
    """The return table: every agent and budget, against PPO with the same steps and with the most."""
    ppo_runs = ppo_groups(g)
    full = ppo_runs[-1] if ppo_runs else None
    md = ["## Returns (held-out episodes, mean over seeds with the 95% t-interval)", "",
          *md_head("agent", "real steps", "return", "/ PPO at its full budget",
                   "paired - PPO at the same budget", "seeds")]
    rows, rng = [], np.random.default_rng(0)
    for (m, _), grp in sorted(g.items(), key=lambda kv: (kv[0][0] == "ppo_raw", agent_steps(kv[1][0]))):
        x, steps = seed_means(grp), agent_steps(grp[0])
        same = min(ppo_runs, key=lambda p: abs(agent_steps(p[0]) - steps)) if ppo_runs else None
        vs_full = vs_same = "-"
        if full is not None and grp is not full:
            ratio = x / on_seeds(full, grp)
            vs_full = f"{ratio.mean():.2f} [{fmt(t_interval(ratio)[0])}, {fmt(t_interval(ratio)[1])}]"
        if same is not None and same is not grp:
            d = x - on_seeds(same, grp)
            vs_same = f"{d.mean():+.1f} [{fmt(t_interval(d)[0], 1)}, {fmt(t_interval(d)[1], 1)}], " \
                      f"{p_text(paired_permutation_test(d, rng))}"
        md.append(md_row(AGENT_TITLES[m], f"{steps:,}", ci_text(x, 1), vs_full, vs_same, len(x)))
        rows.append(ci_row(x, kind="return", agent=m, real_steps=steps, n_seeds=len(x)))
    return md, rows


def gap_md(g):
    """Per iteration, over seeds: the real return and the imagined one of the same policy, same starts."""
    md = ["", "## The model-exploitation gap", "", "Each iteration's policy in held-out episodes, real and "
          "imagined from the same first observations, 100 steps.", "",
          *md_head("agent", "real steps", "real", "imagined", "imagined - real", "model validation loss")]
    rows = []
    for (m, _), grp in g.items():
        if m not in DYNA_AGENTS:
            continue
        keys = ("real_steps", "real_return", "imagined_return", "val_loss")
        h = {k: np.array([r["dyna"][k] for r in grp]) for k in keys}
        for i, steps in enumerate(h["real_steps"][0]):
            real, imagined = h["real_return"][:, i], h["imagined_return"][:, i]
            md.append(md_row(AGENT_TITLES[m], f"{int(steps):,}", ci_text(real, 1), ci_text(imagined, 1),
                             f"{(imagined - real).mean():+.1f}", f"{h['val_loss'][:, i].mean():.4f}"))
            rows += [ci_row(real, kind="real", agent=m, real_steps=int(steps), n_seeds=len(grp)),
                     ci_row(imagined, kind="imagined", agent=m, real_steps=int(steps), n_seeds=len(grp))]
    return md, rows


def curve_md(g):
    """Each Dyna loop's last real return against PPO's longest run after as many steps, on the same
    held-out curve episodes: PPO's own curve, with its learning rate not yet annealed."""
    ppo_runs = ppo_groups(g)
    if not ppo_runs or not all(r.get("curve_held_out", {}).get("env_steps") for r in ppo_runs[-1]):
        return []
    full, rng = ppo_runs[-1], np.random.default_rng(0)
    n = agent_steps(full[0])
    md = ["", "## Against PPO's own curve", "", f"Each Dyna loop's last policy against PPO's {n:,}"
          "-step run after as many steps (its last curve point not past them), on the same held-out curve "
          "episodes.", "", *md_head("agent", "real steps", "Dyna", "PPO at", "PPO", "Dyna - PPO (paired)")]
    for (m, _), grp in g.items():
        if m not in DYNA_AGENTS:
            continue
        steps, curve_steps = agent_steps(grp[0]), full[0]["curve_held_out"]["env_steps"]
        at = max([s for s in curve_steps if s <= steps] or curve_steps[:1])     # the first, if none is before
        i = curve_steps.index(at)
        ppo_at = {r["config"]["seed"]: r["curve_held_out"]["return"][i] for r in full}
        x = np.array([r["dyna"]["real_return"][-1] for r in grp])
        y = np.array([ppo_at[r["config"]["seed"]] for r in grp])
        lo, hi = t_interval(x - y)
        md.append(md_row(AGENT_TITLES[m], f"{steps:,}", ci_text(x, 1), f"{at:,}", ci_text(y, 1),
                         f"{(x - y).mean():+.1f} [{fmt(lo, 1)}, {fmt(hi, 1)}], "
                         f"{p_text(paired_permutation_test(x - y, rng))}"))
    return md


def imagination_times_md(g):
    md = ["", "## Where the time goes (seconds per run, mean over seeds)", "",
          *md_head("agent", "collect", "model and heads", "PPO in the model", "total")]
    for (m, v), grp in g.items():
        t = lambda k: np.mean([r["times"].get(k, 0.0) for r in grp])
        if m in DYNA_AGENTS:
            parts = ("collect", "model", "dream", "total")
            md.append(md_row(AGENT_TITLES[m], *(f"{t(k):.1f}" for k in parts)))
        else:
            md.append(md_row(f"{AGENT_TITLES[m]}, {v}", "-", "-", "-", f"{t('total'):.1f}"))
    return md


def imagination_finding(g, rng):
    """Dyna-SMAWM against PPO on raw observations at the same budget and at the full one, and its last gap."""
    ppo_runs = ppo_groups(g)
    dyna = next((grp for (m, _), grp in g.items() if m == "dyna_smawm"), None)
    if dyna is None or not ppo_runs:
        return "The study has no Dyna-SMAWM run or no PPO run yet."
    x, same, full = seed_means(dyna), on_seeds(ppo_runs[0], dyna), on_seeds(ppo_runs[-1], dyna)
    d, ratio = x - same, x / full
    lo, hi = t_interval(d)
    last = {k: np.array([r["dyna"][k][-1] for r in dyna]) for k in ("real_return", "imagined_return")}
    return (f"With {agent_steps(dyna[0]):,} real steps Dyna-SMAWM scores {ci_text(x, 1)}, "
            f"{ratio.mean():.2f} x PPO on raw observations at {agent_steps(ppo_runs[-1][0]):,} steps "
            f"({full.mean():.1f}) and {d.mean():+.1f} [{fmt(lo, 1)}, {fmt(hi, 1)}] against PPO at "
            f"{agent_steps(ppo_runs[0][0]):,} ({p_text(paired_permutation_test(d, rng))}, paired over "
            f"{len(x)} seeds). At its last iteration the policy's imagined return is "
            f"{last['imagined_return'].mean():.1f} against {last['real_return'].mean():.1f} real, from the "
            f"same first observations.")


def report_imagination(results, out):
    g = study_groups(results, lambda c: (c["model"], c.get("variant", "")))
    md = ["# Study: learning in imagination, the Dyna loop against PPO on raw observations", ""]
    lines, rows = imagination_rows(g)
    gap_lines, gap_rows = gap_md(g)
    md += lines + curve_md(g) + gap_lines + imagination_times_md(g)
    md += ["", "## Finding", "", imagination_finding(g, np.random.default_rng(0))]
    imagination_figure(g, out)
    world = sweep_world(out) or "-"
    write_csv(os.path.join(out, "imagination_summary.csv"),
              ("agent", "physics", "real_steps", "n_seeds", "mean", "ci_lo", "ci_hi"),
              [dict(r, physics=world) for r in rows])
    write_csv(os.path.join(out, "sample_efficiency.csv"), SAMPLE_COLS,
              [dict(r, physics=world) for r in sample_efficiency_rows(g, np.random.default_rng(0))])
    return write_study_files(out, "imagination", IMAGINATION_COLS, rows + gap_rows, md)


def imagination_figure(g, out):
    """Left: the held-out return against the real steps learned from. Right: each Dyna loop's real and
    imagined return of the same policy, per iteration."""
    fig, (ax1, ax2) = _plt().subplots(1, 2, figsize=(10.4, 4.2))
    ppo_runs = ppo_groups(g)
    for (m, v), grp in sorted(g.items()):
        color, smallest = AGENT_COLORS[m], ppo_runs and grp is ppo_runs[0]
        if m in DYNA_AGENTS:
            x = np.mean([r["dyna"]["real_steps"] for r in grp], 0)
            for ax, key, style in ((ax1, "real_return", "o-"), (ax2, "real_return", "o-"),
                                   (ax2, "imagined_return", "s--")):
                y = np.array([r["dyna"][key] for r in grp])
                label = AGENT_TITLES[m] + ("" if ax is ax1 else ", " + key.split("_")[0])
                ax.plot(x, y.mean(0), style, color=color, ms=3, label=label)
                if ax is ax1:
                    ax.fill_between(x, *np.array([t_interval(col) for col in y.T]).T, color=color, alpha=0.15)
        elif all("curve_held_out" in r for r in grp) and grp[0]["curve_held_out"]["env_steps"]:
            x = np.array(grp[0]["curve_held_out"]["env_steps"])
            y = np.array([r["curve_held_out"]["return"] for r in grp])
            ax1.plot(x, y.mean(0), ":" if smallest else "-", color=color, lw=1,
                     label=f"{AGENT_TITLES[m]}, {v}: held-out curve")
        if m == "ppo_raw":
            ax1.plot(agent_steps(grp[0]), seed_means(grp).mean(), "D" if smallest else "s", color=color, ms=5,
                     label=f"{AGENT_TITLES[m]}, {v} (final, 200 episodes)")
    tuned = sorted((grp for (m, _), grp in g.items() if m == "ppo_tuned"),
                   key=lambda grp: nominal_steps(grp[0]))
    if tuned:                                       # one run per budget: the budgets' returns as a line
        x, y = [nominal_steps(grp[0]) for grp in tuned], [seed_means(grp) for grp in tuned]
        ax1.plot(x, [v.mean() for v in y], "^-", color=AGENT_COLORS["ppo_tuned"], ms=4,
                 label=AGENT_TITLES["ppo_tuned"])
        ax1.fill_between(x, *np.array([t_interval(v) for v in y]).T, color=AGENT_COLORS["ppo_tuned"],
                         alpha=0.15)
    ax1.set(xscale="log", xlabel="real environment steps learned from", title="return against real steps",
            ylabel="held-out return (mean over seeds)")
    ax2.set(xlabel="real environment steps learned from", ylabel="return of the same policy",
            title="the model-exploitation gap: imagined (dashed) and real")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    save_figure(fig, os.path.join(out, "study_imagination.png"))


# --- The Dyna loop's settings, chosen on validation runs ---
# Each row changes the loop's settings from DynaConfig's defaults (the first row); Dyna-SMAWM on validation
# seeds, scored on validation episodes.

SETTINGS_COLS = ["settings", "n_seeds", "mean", "ci_lo", "ci_hi", "diff", "diff_lo", "diff_hi", "p", "time"]


def plan_dyna_settings(budget):
    b = budget["imagination"]
    return _specs([dyna_run("dyna_smawm", {**b["dyna"], **change}, seed, budget, variant=f"v{i}")
                   for i, (name, change) in enumerate(DYNA_SETTINGS.items()) if name in b["settings"]
                   for seed in validation_seeds(b["settings_seeds"])])


def report_dyna_settings(results, out):
    """study_dyna_settings.{md,csv}: each row's validation return and its paired difference from the first."""
    g = study_groups(results, lambda c: c["variant"])
    names, rng = list(DYNA_SETTINGS), np.random.default_rng(0)
    base = g.get("v0")
    md = ["# Study: the Dyna loop's settings (Dyna-SMAWM, validation runs)", "",
          *md_head("settings", "seeds", "return", "- defaults (paired)", "s / run")]
    rows = []
    for i, name in enumerate(names):
        grp = g.get(f"v{i}")
        if not grp:
            continue
        x = seed_means(grp)
        d = x - on_seeds(base, grp) if base else np.full(len(x), np.nan)
        t = float(np.mean([r["times"]["total"] for r in grp]))
        row = ci_row(x, settings=name, n_seeds=len(x), time=t)
        lo, hi = t_interval(d)
        row.update(diff=float(d.mean()), diff_lo=lo, diff_hi=hi, p=paired_permutation_test(d, rng))
        rows.append(row)
        md.append(md_row(name, len(x), ci_text(x, 1), "-" if i == 0 else
                         f"{d.mean():+.1f} [{fmt(lo, 1)}, {fmt(hi, 1)}], {p_text(row['p'])}", f"{t:.0f}"))
    settings_figure(g, names, out)
    return write_study_files(out, "dyna_settings", SETTINGS_COLS, rows, md)


def settings_figure(g, names, out):
    """Each row's real return per iteration, mean over its seeds."""
    fig, ax = _plt().subplots(figsize=(6.4, 4.0))
    for i, name in enumerate(names):
        grp = g.get(f"v{i}")
        if grp:
            x = np.mean([r["dyna"]["real_steps"] for r in grp], 0)
            ax.plot(x, np.mean([r["dyna"]["real_return"] for r in grp], 0), "o-", ms=3, label=name)
    ax.set(xlabel="real environment steps learned from", ylabel="real return (curve episodes)",
           title="Dyna-SMAWM: the loop's settings")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    save_figure(fig, os.path.join(out, "study_dyna_settings.png"))


STUDIES = {"markov": (plan_markov, report_markov), "small_sample": (plan_small_sample, report_small_sample),
           "action_encoding": (plan_action_encoding, report_action_encoding),
           "four_agents": (plan_four_agents, report_four_agents),
           "planning": (plan_planning, partial(report_planner, "planning")),
           "planning_ablation": (plan_planning_ablation, partial(report_planner, "planning_ablation")),
           "planning_paper": (plan_planning_paper, report_planning_paper),
           "imagination": (plan_imagination, report_imagination),
           "ppo_tuning": (plan_ppo_tuning, report_ppo_tuning),
           "dyna_settings": (plan_dyna_settings, report_dyna_settings)}


def run_study(name, quick=False, physics=envs.DEFAULT_PHYSICS, out=None, workers=None, fresh=False):
    """Plan a study's runs, run what is not finished, write its table, CSV and figure."""
    plan, report = STUDIES[name]
    main_out = default_out(physics, quick)
    out = out or study_folder(main_out, name)
    budget = in_world(STUDY_QUICK if quick else STUDY_FULL, physics)
    t_start = time.perf_counter()
    runs = plan(budget)
    code = prepare_folder(out, dict(kind=f"study {name}", budget=budget["name"], physics=physics), fresh,
                          lambda: shutil.rmtree(out))
    if code:
        return code
    need = study_datasets(runs)
    for setting, n_ep, seed, scenario in need:          # made once, before the workers read them
        get_dataset(out, setting, n_ep, seed, physics, scenario)
    print(f"[study {name}] {len(need)} datasets ready ({physics} physics)", flush=True)
    done, failures = run_sweep(runs, out, workers or os.cpu_count() or 1, execute_study_run, study_run_cost)
    results = [done[r["id"]] for r in runs if r["id"] in done]
    if results:
        print(report(results, out))
    print(f"\n[study {name}] wall time {fmt_time(time.perf_counter() - t_start)}; "
          f"study_{name}.md / .csv / .png in {out}/")
    return report_failures(failures)


def study_run_cost(run):
    """Rough relative cost of a study's run, for the ETA."""
    model = run["config"]["model"]
    if model.startswith("dyna_"):         # the Dyna loop: SMAWM's ~25 s, the WM's ~10 s
        return 2.5 if model == "dyna_wm" else 6.0
    if model.startswith("mpc_"):         # simulator ~15 s, planner ~4 min (training and 200 episodes)
        return 1.0 if model in SIMULATORS else 17.0 if model.startswith("mpc_plan") else 4.0
    return run_all.run_cost(run)
