"""planning.py -- the planning studies: MPC with the true simulator, with the planner (a SMAWM built to plan,
extensions/planner.py) and with the paper's models.

    planning           the planner against the simulator references, test runs
    planning_ablation  the planner with one ingredient changed per row, validation runs: its design
    planning_paper     the paper's SMAWM (with an opponent head) and WM in MPC, and why they fail
"""
import itertools
import os
import time
from dataclasses import asdict

import numpy as np

import envs
import ppo
import run_all
import smawm
from extensions import mpc, planner
from extensions.common import (groups, heldout, on_seeds, paired, ratio, returns, specs, stat,
                               validation_seeds, write_csv)
from run_all import (DATA_SEEDS, SETTINGS, _plt, eval_result, finish_run, get_dataset, jsonable, model_data,
                     new_result, prediction_error, sweep_world, train_smawm_run, train_wm, world_model_run)

PLANNING_HORIZON = 10        # steps of the k-step prediction error
WM_KEYS = ("vae", "mdrnn", "vae_train", "mdrnn_train")
# The simulator references: MPC with the true simple_adversary, the experts eps-greedy as the benchmark plays
# them (one draw per candidate) or greedy (the planner's own assumption: the opponent head's most likely
# actions), at the same CEM budget. A planner is reported against the best of them.
SIMULATORS = {"mpc_sim": envs.EPS, "mpc_sim_greedy": 0.0}       # the experts' eps inside the simulator
PAPER_MODELS = ("mpc_smawm", "mpc_smawm_none", "mpc_wm")       # the paper's models in MPC
CONDITIONS = ("given", "predicted", "none")                    # the others' actions in a k-step prediction

# The planner: the Markov input with one-hot actions, width 32, 12 latent units per agent slot and the
# 10-step loss, trained on the Random dataset together with the "explore" one (the learner follows its goal
# with eps 0.5, the others act as in the benchmark); an opponent head fitted on the explore data; the known
# reward function (obs_reward) of each decoded step. Each ablation row changes one ingredient.
PLANNER_DATA_SEED = 3        # the "explore" dataset (the protocol's three settings use 0, 1, 2)
PLANNER = dict(data=("random", "explore"), width=32, latent=12, rollout_steps=10, state_input="markov",
               actions="onehot", opponent=True, reward="obs", opponent_hidden=(64, 64), epochs=12)
PLANNER_VARIANTS = {"mpc_plan": {}, "mpc_plan_frame": dict(state_input="frame"),
                    "mpc_plan_index": dict(actions="index"), "mpc_plan_narrow": dict(width=10),
                    "mpc_plan_latent5": dict(latent=5), "mpc_plan_k1": dict(rollout_steps=1),
                    "mpc_plan_no_opponent": dict(opponent=False), "mpc_plan_reward_head": dict(reward="head"),
                    "mpc_plan_random_data": dict(data=("random",)),
                    "mpc_plan_explore_data": dict(data=("explore",)), "mpc_plan_epochs8": dict(epochs=8),
                    "mpc_plan_head128": dict(opponent_hidden=(128, 128))}


def planning_settings(budget):
    """The MPCConfig every planning study plans with, and its action-sensitivity measurement."""
    mpc_cfg = asdict(mpc.MPCConfig(**budget.get("planning_mpc", {})))
    sensitivity = dict(budget.get("planning_sensitivity", dict(n_worlds=50, n_seqs=64)),
                       horizon=mpc_cfg["horizon"])
    return mpc_cfg, sensitivity


def simulator_runs(budget, mpc_cfg, seeds):
    """MPC with the true simulator, every reference, on `seeds`."""
    return [dict(model=name, setting="-", seed=seed, mpc=mpc_cfg, eval_episodes=budget["eval_episodes"],
                 budget=budget["name"], physics=budget["physics"]) for name in SIMULATORS for seed in seeds]


def planner_data(setting, budget):
    seed = PLANNER_DATA_SEED if setting == "explore" else DATA_SEEDS[setting]
    return dict(setting=setting, n_episodes=budget["n_episodes"], seed=seed)


def planner_config(p):
    """The PlannerConfig of a planner row p (PLANNER with one variant's change)."""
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
            held = heldout(budget, PLANNING_HORIZON)
            c = world_model_run("smawm", "+".join(p["data"]), seed, data[0], held, budget, cfg)
            c["train"].update(train)
            wm = world_model_run("wm", c["setting"], seed, data[0], held, budget)   # the same data
            c.update({key: wm[key] for key in WM_KEYS})
            runs.append(dict(c, model=name, mpc=mpc_cfg, eval_episodes=budget["eval_episodes"],
                             planner=dict(p, data=data, opponent_data=planner_data("explore", budget),
                                          head_epochs=budget["head_epochs"], compare_history=compare_history),
                             sensitivity=sensitivity))
    return runs


def plan_planning(budget):
    """The planner against the simulator references on every test seed."""
    seeds = range(budget["planner_seeds"])
    runs = simulator_runs(budget, planning_settings(budget)[0], seeds)
    return specs(runs + planner_runs(budget, ["mpc_plan"], seeds, compare_history=True))


def plan_planning_ablation(budget):
    """Every ingredient's row, each changing one from the planner's, on a few validation seeds: the planner's
    design is chosen on this table."""
    seeds = validation_seeds(budget["ablation_seeds"])
    runs = simulator_runs(budget, planning_settings(budget)[0], seeds)
    return specs(runs + planner_runs(budget, PLANNER_VARIANTS, seeds))


def plan_planning_paper(budget):
    """Per seed and setting: the paper's SMAWM in MPC with and without an opponent head, the WM, and a run
    measuring why (k-step errors with the others' actions given / predicted / none, action sensitivity)."""
    mpc_cfg, sensitivity = planning_settings(budget)
    runs = simulator_runs(budget, mpc_cfg, range(budget["seeds"]))
    opponent = dict(hidden=PLANNER["opponent_hidden"], epochs=budget["head_epochs"])
    for seed in range(budget["seeds"]):
        for setting in SETTINGS:
            data = dict(setting=setting, n_episodes=budget["n_episodes"], seed=DATA_SEEDS[setting])
            held = heldout(budget, PLANNING_HORIZON, setting=setting)
            smawm_run = world_model_run("smawm", setting, seed, data, held, budget)
            wm = world_model_run("wm", setting, seed, data, held, budget)
            for model in PAPER_MODELS:
                base = wm if model == "mpc_wm" else dict(smawm_run, opponent=opponent)
                runs.append(dict(base, model=model, mpc=mpc_cfg, eval_episodes=budget["eval_episodes"]))
            runs.append(dict(smawm_run, model="others_kstep", sensitivity=sensitivity, opponent=opponent,
                             **{k: wm[k] for k in WM_KEYS}))
    return specs(runs)


# --- The runs ---

def plan_with(model, c, physics, eval_seed):
    """MPC with a model on the run's held-out episodes -> (eval result, seconds)"""
    t = time.perf_counter()
    controller = mpc.MPC(model, mpc.MPCConfig(**{**c["mpc"], "seed": c["seed"]}))
    returns_ = mpc.evaluate(controller, c["eval_episodes"], seed=eval_seed, physics=physics)
    return eval_result(returns_, c["eval_episodes"], eval_seed, physics), time.perf_counter() - t


def execute_planner_run(run, out):
    """Train the planner's SMAWM and heads, measure prediction and action sensitivity, then plan."""
    c, rid, t0 = run["config"], run["id"], time.perf_counter()
    result, eval_seed, p, seed = new_result(run), ppo.eval_seed(c["seed"]), c["planner"], c["seed"]
    get = lambda d: get_dataset(out, d["setting"], d["n_episodes"], d["seed"], c["physics"])
    raws = [get(d) for d in p["data"]]
    data = {k: np.concatenate([model_data(raw)[k] for raw in raws]) for k in ("obs", "actions", "next_obs")}
    model, hist = planner.train_run(c, data, rid)
    result["wm_history"], result["n_params"] = jsonable(hist), int(model.param_breakdown()["total"])
    head_train = smawm.TrainConfig(epochs=p["head_epochs"], seed=seed)
    held = get(dict(c["heldout"], setting=c["heldout"].get("setting", "expert")))
    others, reward = None, None
    if p["opponent"]:
        others = mpc.fit_opponent(get(p["opponent_data"]), head_train, p["opponent_hidden"], seed)
        result["opponent_accuracy"] = mpc.opponent_accuracy(others, held).tolist()
    if p["reward"] == "head":
        reward = mpc.fit_reward(model, {**data, "rewards": np.concatenate([r["rewards"] for r in raws])},
                                head_train, seed=seed)
    result["times"]["planner_training"] = time.perf_counter() - t0          # SMAWM and its heads
    result["n_params_heads"] = sum(int(h.P.size()) for h in (others, reward) if isinstance(h, mpc.Head))
    h = c["heldout"]["horizon"]
    result["kstep"] = prediction_error(model.predict, held, h, history=model.reads_history)
    result["kstep_persistence"] = prediction_error(lambda o, a: np.repeat(o[:, None], h, 1), held, h)
    result["kstep_wm"] = prediction_error(train_wm(c, data, rid)[0].predict, held, h)
    plan = mpc.SMAWMModel(model, others, reward=reward)
    sensitivity = lambda m: mpc.action_sensitivity(m, seed=seed, physics=c["physics"], **c["sensitivity"])
    result["sensitivity"] = sensitivity(plan)
    if p["opponent"] and p["reward"] == "obs":          # which half loses the correlation: swap in the truth
        experts = mpc.SMAWMModel(model, mpc.ExpertOpponent())
        result["sensitivity_parts"] = {"physics_head": sensitivity(mpc.SimulatorModel(others=others)),
                                       "model_experts": sensitivity(experts)}
    result["eval"], result["times"]["planning"] = plan_with(plan, c, c["physics"], eval_seed)
    if p["compare_history"]:                     # the same model and episodes with the others' true a_{t-1}
        peek = mpc.SMAWMModel(model, others, reward=reward, true_history=True)
        result["eval_true_history"] = plan_with(peek, c, c["physics"], eval_seed)[0]
    return finish_run(out, result, t0)


def paper_opponent(c, raw):
    """The opponent head of a planning_paper run: fitted on the run's own dataset."""
    train = smawm.TrainConfig(epochs=c["opponent"]["epochs"], seed=c["seed"])
    return mpc.fit_opponent(raw, train, tuple(c["opponent"]["hidden"]), c["seed"])


def execute_mpc_run(run, out):
    """MPC with a simulator, or with the paper's SMAWM or WM trained on the run's data; or the measuring
    run others_kstep."""
    c, rid, t0 = run["config"], run["id"], time.perf_counter()
    result, eval_seed = new_result(run), ppo.eval_seed(c["seed"])
    result["n_params"] = 0
    if c["model"] in SIMULATORS:                                       # plans in the benchmark's own world
        model_for_mpc = mpc.SimulatorModel(eps=SIMULATORS[c["model"]], seed=c["seed"])
    else:
        raw = get_dataset(out, c["data"]["setting"], c["data"]["n_episodes"], c["data"]["seed"], c["physics"])
        model, hist = (train_wm if c["model"] == "mpc_wm" else train_smawm_run)(c, model_data(raw), rid)
        if c["model"] != "mpc_wm":
            run_all.save_owned(out, result, model, ".model.npz")
        result["wm_history"], result["n_params"] = jsonable(hist), int(model.param_breakdown()["total"])
        if c["model"] == "others_kstep":
            return measure_others(c, out, result, model, raw, t0)
        others = paper_opponent(c, raw) if c["model"] == "mpc_smawm" else None
        model_for_mpc = mpc.WMModel(model) if c["model"] == "mpc_wm" else mpc.SMAWMModel(model, others)
    result["eval"], result["times"]["planning"] = plan_with(model_for_mpc, c, c["physics"], eval_seed)
    return finish_run(out, result, t0)


def measure_others(c, out, result, model, raw, t0):
    """The others_kstep run: the head's held-out accuracy (and the training majority class's), SMAWM's and
    the WM's k-step errors with the others' actions given, predicted (the head's most likely action on each
    of the model's own predicted steps) or "none", and each model's action sensitivity."""
    wm, _ = train_wm(c, model_data(raw), result["id"])
    head = paper_opponent(c, raw)
    h = c["heldout"]
    held = get_dataset(out, h.get("setting", "expert"), h["n_episodes"], h["seed"], c["physics"])
    target = smawm.transitions(model_data(held))[1][:, head.others]                  # (N, K-1)
    majority = [np.bincount(raw["actions"][..., k].ravel(), minlength=smawm.N_ACTIONS).argmax()
                for k in head.others]
    result["opponent"] = {"accuracy": mpc.opponent_accuracy(head, model_data(held)).tolist(),
                          "majority": [float((target[:, i] == m).mean()) for i, m in enumerate(majority)]}
    steppers = {"smawm": mpc.SMAWMModel(model, head), "wm": mpc.WMModel(wm, head)}

    def predictors(m, stepper):
        def none(a):
            a = a.copy()
            a[..., head.others] = 0
            return a
        return {"given": m.predict, "none": lambda o, a: m.predict(o, none(a)),
                "predicted": lambda o, a: mpc.rollout_obs(stepper, o, a[..., mpc.LEARNER_INDEX])}
    result["kstep"] = {name: {cond: prediction_error(fn, held, h["horizon"])
                              for cond, fn in predictors(m, steppers[name]).items()}
                       for name, m in (("smawm", model), ("wm", wm))}
    result["sensitivity"] = {name: mpc.action_sensitivity(m, seed=c["seed"], physics=c["physics"],
                                                          **c["sensitivity"])
                             for name, m in (("smawm", steppers["smawm"]), ("wm", mpc.WMModel(wm)))}
    result["eval"] = None
    return finish_run(out, result, t0)


# --- The reports: rows of numbers, a summary CSV and a figure ---

SUMMARY_COLS = ("controller", "setting", "physics", "n_seeds", "mean", "ci_lo", "ci_hi")
PARTS = ("physics_head", "model_experts")      # each half of the planner swapped for the truth


def best_simulator(g):
    """The strongest simulator reference among the study's groups g: its runs, or None."""
    sims = [g[(m, "-")] for m in SIMULATORS if (m, "-") in g]
    return max(sims, key=lambda grp: returns(grp).mean()) if sims else None


def return_rows(g):
    """Every controller's return; each planner's against the best simulator (ratio and paired difference),
    against the base planner, and with the others' true a_{t-1}."""
    best, rows = best_simulator(g), []
    base = g.get(("mpc_plan", "+".join(PLANNER["data"])))
    for (model, setting), grp in g.items():
        if model == "others_kstep":                             # a measuring run: it plans nothing
            continue
        x, keys = returns(grp), dict(model=model, setting=setting)
        rows.append(stat("return", x, **keys))
        if model in SIMULATORS:
            continue
        if best is not None:
            sim = on_seeds(best, grp)
            rows += [ratio("/ best simulator", x, sim, **keys), paired("- best simulator", x, sim, **keys)]
        if base is not None and model in PLANNER_VARIANTS and model != "mpc_plan":
            rows.append(paired("- the planner", x, on_seeds(base, grp), **keys))
        if all("eval_true_history" in r for r in grp):          # the same model, a peek at the others
            y = np.array([r["eval_true_history"]["mean"] for r in grp])
            rows += [stat("return", y, model=model + "_true_history", setting=setting),
                     paired("true a_{t-1} - the learner's view", y, x, **keys)]
    return rows


def planner_rows(g):
    """Each planner row's measurements, one number per seed each."""
    rows = []
    for (model, setting), grp in g.items():
        if model not in PLANNER_VARIANTS:
            continue
        keys, each = dict(model=model, setting=setting), lambda f: [f(r) for r in grp]
        params = each(lambda r: r["n_params"] + r.get("n_params_heads", 0))
        rows.append(stat("parameters (with heads)", params, **keys))
        if all("opponent_accuracy" in r for r in grp):
            rows += [stat("opponent accuracy", each(lambda r: r["opponent_accuracy"][i]), what=who, **keys)
                     for i, who in enumerate(("adversary_0", "agent_1"))]
        sens = lambda part: [r["sensitivity"] if part == "planner" else r["sensitivity_parts"][part]
                             for r in grp]
        for part in ("planner", *PARTS) if all("sensitivity_parts" in r for r in grp) else ("planner",):
            s = sens(part)
            rows += [stat("correlation", [v["corr"] for v in s], what=part, **keys),
                     stat("first action", [v["first_agree"] for v in s], what=part, **keys),
                     stat("spread / simulator's", [v["spread_model"] / v["spread_sim"] for v in s], what=part,
                          **keys)]
        rows += [stat("step-10 mse", each(lambda r: r[k][-1]), what=k, **keys)
                 for k in ("kstep", "kstep_persistence", "kstep_wm")]
        steps = lambda r: envs.BENCH_STEPS * r["config"]["eval_episodes"] / 100      # in units of 100 worlds
        rows += [stat("train s", each(lambda r: r["times"]["planner_training"]), **keys),
                 stat("ms per MPC step (100 worlds)",
                      each(lambda r: 1000 * r["times"]["planning"] / steps(r)), **keys)]
    return rows


def paper_rows(g):
    """The paper's models: with against without the opponent head, the head's accuracy, the k-step errors
    under each condition, the action sensitivity."""
    rows = []
    for setting in SETTINGS:
        a, b = g.get(("mpc_smawm", setting)), g.get(("mpc_smawm_none", setting))
        if a and b:
            rows.append(paired("opponent head - none", returns(a), on_seeds(b, a), model="mpc_smawm",
                               setting=setting))
        grp = g.get(("others_kstep", setting), [])
        for i, who in enumerate(("adversary_0", "agent_1") if grp else ()):
            rows += [stat(kind, [r["opponent"][key][i] for r in grp], what=who, setting=setting)
                     for kind, key in (("opponent accuracy", "accuracy"), ("majority class", "majority"))]
        for name in ("smawm", "wm") if grp else ():
            for cond in CONDITIONS:
                e = np.array([r["kstep"][name][cond] for r in grp])
                rows += [stat(f"mse (others {cond})", e[:, k], model=name, setting=setting,
                              what=f"step {k + 1}") for k in (0, e.shape[1] - 1)]
            rows += [stat(key, [r["sensitivity"][name][key] for r in grp], model=name, setting=setting)
                     for key in ("spread_model", "spread_sim", "corr")]
    return rows


def write_summary(out, name, rows):
    """NAME_summary.csv: the returns, one row per controller and setting (a simulator's setting is "-")."""
    world = sweep_world(out) or "-"
    write_csv(os.path.join(out, f"{name}_summary.csv"), SUMMARY_COLS,
              [dict(r, controller=r["model"], physics=world) for r in rows if r["kind"] == "return"])


def report(name, results, out):
    """The rows of a planning study, its summary CSV and its figure."""
    g = groups(results, lambda c: (c["model"], c["setting"]))
    rows = return_rows(g) + (paper_rows(g) if name == "planning_paper" else planner_rows(g))
    write_summary(out, name, rows)
    figure(g, out, name)
    return rows


def figure(g, out, name):
    """Left: each controller's return. Right: the open-loop error of every planner row (and of copying the
    last frame), or the paper's models' under each condition."""
    fig, (ax1, ax2) = _plt().subplots(1, 2, figsize=(10.4, 4.2))
    shown = [(k, grp) for k, grp in sorted(g.items()) if k[0] != "others_kstep"]
    for i, ((model, setting), grp) in enumerate(shown):
        x = returns(grp)
        lo, hi = run_all.t_interval(x)
        ax1.barh(i, x.mean(), color="tab:green" if model in SIMULATORS else "tab:purple")
        if np.isfinite(lo):
            ax1.errorbar(x.mean(), i, xerr=[[x.mean() - lo], [hi - x.mean()]], color="k", capsize=2)
    ax1.set_yticks(range(len(shown)), [f"{m} {s}" if s != "-" else m for (m, s), _ in shown], fontsize=6)
    ax1.invert_yaxis()
    ax1.set(xlabel="benchmark return (mean over seeds, 95% t-interval)", title="MPC returns")
    colors = itertools.cycle(_plt().cm.tab10.colors)
    for (model, setting), grp in sorted(g.items()):
        if model in PLANNER_VARIANTS:
            run_all.plot_kstep(ax2, np.array([r["kstep"] for r in grp]), next(colors), model)
        elif model == "others_kstep":
            for name_, cond in ((m, c) for c in ("given", "predicted") for m in ("smawm", "wm")):
                run_all.plot_kstep(ax2, np.array([r["kstep"][name_][cond] for r in grp]), next(colors),
                                   f"{name_} {cond}, {setting}")
    planners = [grp for (m, _), grp in g.items() if m in PLANNER_VARIANTS]
    if planners:
        run_all.plot_kstep(ax2, np.array([r["kstep_persistence"] for r in planners[0]]), "k",
                           "copy the last frame", "--")
    ax2.set(ylabel="MSE, the learner's observation (held-out episodes)", title="open-loop prediction error")
    ax2.legend(fontsize=5)
    run_all.save_figure(fig, os.path.join(out, f"study_{name}.png"))


PLANNING = {"planning": (plan_planning, lambda r, o: report("planning", r, o),
                         "the planner against the simulator"),
            "planning_ablation": (plan_planning_ablation, lambda r, o: report("planning_ablation", r, o),
                                  "the planner's ablation, validation runs"),
            "planning_paper": (plan_planning_paper, lambda r, o: report("planning_paper", r, o),
                               "the paper's SMAWM and WM in MPC")}
