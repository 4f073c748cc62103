"""followups.py -- three follow-up studies of the paper's models, on run_all's runs:

    markov           one frame against two ([o_t, o_t - o_{t-1}]): the 1..10-step error, no agent
    small_sample     the first 1000 / 300 / 100 / 30 episodes of a dataset, equal gradient steps
    four_agents      simple_tag: SMAWM with K = 4 slots against the WM, the 1..5-step error
"""
import os
from dataclasses import asdict, replace
from itertools import product

import numpy as np

import baselines
import envs
import ppo
import smawm
from extensions.common import groups, heldout, pred_errors, returns, specs, stat
from run_all import (COLORS, DATA_SEEDS, MODEL_TITLES, SETTING_TITLES, SETTINGS, _plt, permutation_test,
                     plot_kstep, save_figure, world_model_run)

TAG_SCENARIO, TAG_DATA_SEED = "simple_tag", 0
STYLES = {1: ("o-", 1.0), 2: ("s--", 0.6)}                     # a variant's line and shade in a figure


def with_agent(budget, ppo_budget=None):
    """eval_episodes and the PPO config of a study run that trains an agent."""
    return dict(eval_episodes=budget["eval_episodes"],
                ppo=asdict(replace(ppo.PPOConfig(), **(ppo_budget or budget["ppo"]))))


def plan_markov(budget):
    """SMAWM and WM on one frame (10 values) or two ([o_t, o_t - o_{t-1}], 20), each setting. No agent."""
    runs, held = [], heldout(budget, budget["markov_horizon"])
    for seed, setting, frames in product(range(budget["markov_seeds"]), SETTINGS, (1, 2)):
        data = dict(setting=setting, n_episodes=budget["n_episodes"], seed=DATA_SEEDS[setting])
        if frames == 2:
            data["frames"] = 2
        obs_dim, variant = frames * baselines.OBS_DIM, f"frames{frames}"
        runs.append(world_model_run("smawm", setting, seed, data, held, budget, variant=variant,
                                    smawm_cfg=smawm.SMAWMConfig(obs_dim=obs_dim)))
        runs.append(world_model_run("wm", setting, seed, data, held, budget, variant=variant,
                                    vae_cfg=baselines.VAEConfig(obs_dim=obs_dim)))
    return specs(runs)


def plan_small_sample(budget):
    """SMAWM and WM on the first N episodes of spurious / random, epochs scaled by 1000 / N (equal steps)."""
    runs, held, largest = [], heldout(budget, 5), budget["small_sizes"][0]
    cells = product(range(budget["small_seeds"]), ("spurious", "random"), budget["small_sizes"])
    for seed, setting, n in cells:
        data = dict(setting=setting, n_episodes=largest, seed=DATA_SEEDS[setting], first=n)
        runs += [world_model_run(model, setting, seed, data, held, budget, variant=f"n{n}",
                                 epochs_scale=largest / n, **with_agent(budget, budget["small_ppo"]))
                 for model in ("smawm", "wm")]
    return specs(runs)


def plan_four_agents(budget):
    """simple_tag, random data: SMAWM with K = 4 slots vs WM on the good agent's 14 observation values."""
    d = envs.obs_slices(TAG_SCENARIO)[envs.LEARNER]
    obs_dim, K = d.stop - d.start, len(envs.SCENARIOS[TAG_SCENARIO].agents)
    data = dict(setting="random", n_episodes=budget["n_episodes"], seed=TAG_DATA_SEED, scenario=TAG_SCENARIO)
    held = heldout(budget, budget["tag_horizon"], setting="random")
    runs = []
    for seed in range(budget["seeds"]):
        runs.append(world_model_run("smawm", "random", seed, data, held, budget, variant="tag",
                                    smawm_cfg=smawm.SMAWMConfig(n_agents=K, obs_dim=obs_dim)))
        runs.append(world_model_run("wm", "random", seed, data, held, budget, variant="tag",
                                    vae_cfg=baselines.VAEConfig(obs_dim=obs_dim),
                                    mdrnn_cfg=baselines.MDRNNConfig(n_agents=K)))
    return specs(runs)


def error_rows(g):
    """Each group's parameters and open-loop error per step; keys of g: (setting, model, variant)."""
    rows = []
    for (setting, model, variant), grp in g.items():
        e, keys = pred_errors(grp), dict(model=model, setting=setting, variant=variant)
        rows.append(stat("parameters", [r["n_params"] for r in grp], **keys))
        rows += [stat("mse", e[:, k], what=f"step {k + 1}", **keys) for k in range(e.shape[1])]
    return rows


def report_markov(results, out):
    """The error per step of each model and input; two frames against one (ratio of means, its p)."""
    g = groups(results, lambda c: (c["setting"], c["model"], f"frames{c['data'].get('frames', 1)}"))
    rows, rng = error_rows(g), np.random.default_rng(0)
    for (setting, model, variant), two in g.items():
        one = g.get((setting, model, "frames1"))
        if variant == "frames2" and one:
            e1, e2 = pred_errors(one), pred_errors(two)
            for k in (0, e1.shape[1] - 1):
                rows.append(dict(stat("two frames / one", [e2[:, k].mean() / e1[:, k].mean()],
                                      permutation_test(e2[:, k], e1[:, k], rng)), model=model,
                                 setting=setting, what=f"step {k + 1}", n_seeds=len(e1), ci_lo="", ci_hi=""))
    kstep_figure(g, out, "markov", [s for s in SETTINGS if any(k[0] == s for k in g)])
    return rows


def report_small_sample(results, out):
    """Return and 1-step error per training size and model; SMAWM - WM per size (permutation p)."""
    g = groups(results, lambda c: (c["setting"], c["model"], c["data"]["first"]))
    rows, rng = [], np.random.default_rng(0)
    for (setting, model, n), grp in sorted(g.items(), key=lambda kv: (kv[0][0], -kv[0][2], kv[0][1])):
        rows += [stat("return", returns(grp), model=model, setting=setting, variant=f"{n} episodes"),
                 stat("1-step mse", pred_errors(grp)[:, 0], model=model, setting=setting,
                      variant=f"{n} episodes")]
        if model == "smawm" and (setting, "wm", n) in g:
            m, w = returns(grp), returns(g[(setting, "wm", n)])
            rows.append(dict(stat("smawm - wm", m - w, permutation_test(m, w, rng)), setting=setting,
                             variant=f"{n} episodes", what="return"))
    sizes_figure(g, out)
    return rows


def report_four_agents(results, out):
    """The error per step of SMAWM (K = 4) and WM on simple_tag; SMAWM / WM per step (permutation p)."""
    g = groups(results, lambda c: ("random", c["model"], "simple_tag"))
    rows, rng = error_rows(g), np.random.default_rng(0)
    if ("random", "smawm", "simple_tag") in g and ("random", "wm", "simple_tag") in g:
        em, ew = (pred_errors(g[("random", m, "simple_tag")]) for m in ("smawm", "wm"))
        rows += [dict(stat("smawm / wm", [em[:, k].mean() / ew[:, k].mean()],
                           permutation_test(em[:, k], ew[:, k], rng)), what=f"step {k + 1}", n_seeds=len(em),
                      ci_lo="", ci_hi="")
                 for k in range(em.shape[1])]
    kstep_figure(g, out, "four_agents", ["random"])
    return rows


def kstep_figure(g, out, name, settings):
    """The open-loop error per step of every (setting, model, variant), one panel per setting."""
    fig, axes = _plt().subplots(1, len(settings), figsize=(4.4 * len(settings), 3.6), sharey=True,
                                squeeze=False)
    variants = sorted({k[2] for k in g})
    for ax, setting in zip(axes[0], settings):
        for (s, model, variant), grp in sorted(g.items()):
            if s == setting:
                style, _ = STYLES[1 + variants.index(variant) % 2]
                label = f"{MODEL_TITLES[model]}, {variant}"
                plot_kstep(ax, pred_errors(grp), COLORS.get(model, "k"), label, style)
        ax.set_title(f"trained on {SETTING_TITLES.get(setting, setting)}", fontsize=9)
        ax.legend(fontsize=6)
    axes[0][0].set_ylabel("MSE, held-out episodes")
    save_figure(fig, os.path.join(out, f"study_{name}.png"))


def sizes_figure(g, out):
    """Return and 1-step error against the number of training episodes."""
    fig, axes = _plt().subplots(1, 2, figsize=(9.0, 3.6))
    for (setting, model) in sorted({(k[0], k[1]) for k in g}):
        ns = sorted(n for s, m, n in g if (s, m) == (setting, model))
        style = "o-" if setting == "spurious" else "s:"
        for ax, vals in ((axes[0], [returns(g[(setting, model, n)]) for n in ns]),
                         (axes[1], [pred_errors(g[(setting, model, n)])[:, 0] for n in ns])):
            ax.plot(ns, [np.mean(v) for v in vals], style, color=COLORS[model],
                    label=f"{MODEL_TITLES[model]}, {SETTING_TITLES[setting]}")
    for ax, ylabel in zip(axes, ("mean benchmark return", "1-step MSE (held-out expert)")):
        ax.set(xscale="log", xlabel="training episodes", ylabel=ylabel)
        ax.legend(fontsize=6)
    save_figure(fig, os.path.join(out, "study_small_sample.png"))


FOLLOWUPS = {"markov": (plan_markov, report_markov, "one frame or two"),
             "small_sample": (plan_small_sample, report_small_sample, "fewer training episodes"),
             "four_agents": (plan_four_agents, report_four_agents, "simple_tag, four agents")}
