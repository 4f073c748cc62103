"""planning.py -- the planning studies: MPC with the true simulator, the planner (a SMAWM built to plan,
extensions/planner.py) and the paper's models.

    planning           the planner against the simulator references, test runs
    planning_ablation  the planner with one ingredient changed per row, validation runs: its design
    planning_paper     the paper's SMAWM (with an opponent head) and WM in MPC, and why they fail
"""
import itertools
import os
import time
from dataclasses import asdict
from functools import partial

import numpy as np

import envs
import ppo
import run_all
import smawm
from extensions import mpc, planner
from extensions.common import groups, returns, specs, stat, validation_seeds, write_csv
from run_all import (DATA_SEEDS, HELDOUT_SEED, SETTINGS, _plt, eval_result, finish_run, get_dataset, jsonable,
                     model_data, new_result, prediction_error, train_smawm_run, train_wm, world_model_run)

PLANNING_HORIZON = 10        # steps of the k-step prediction error
WM_KEYS = ("vae", "mdrnn", "vae_train", "mdrnn_train")
# The simulator references: MPC with the true simple_adversary, the experts eps-greedy as the benchmark plays them
# (a draw per candidate) or greedy (the planner's own assumption), at the same CEM budget; a planner meets the best.
SIMULATORS = {"mpc_sim": envs.EPS, "mpc_sim_greedy": 0.0}       # the experts' eps inside the simulator
PAPER_MODELS = ("mpc_smawm", "mpc_smawm_none", "mpc_wm")       # the paper's models in MPC
# The planner: the Markov input with one-hot actions, width 32, 12 latent units per agent slot and the 10-step
# loss, trained on the Random dataset together with the "explore" one (the learner follows its goal with eps 0.5,
# the others act as in the benchmark); an opponent head fitted on the explore data; the known reward function
# (obs_reward) of each decoded step. Each ablation row changes one ingredient.
PLANNER_DATA_SEEDS = {**DATA_SEEDS, "explore": 3}     # the protocol's three settings, and the planner's own data
PLANNER = dict(data=("random", "explore"), width=32, latent=12, rollout_steps=10, state_input="markov",
               actions="onehot", opponent=True, reward="obs", opponent_hidden=(64, 64), epochs=12)
PLANNER_VARIANTS = {
    "mpc_plan": {}, "mpc_plan_frame": dict(state_input="frame"), "mpc_plan_index": dict(actions="index"),
    "mpc_plan_narrow": dict(width=10), "mpc_plan_latent5": dict(latent=5), "mpc_plan_k1": dict(rollout_steps=1),
    "mpc_plan_no_opponent": dict(opponent=False), "mpc_plan_learned_reward": dict(reward="learned"),
    "mpc_plan_random_data": dict(data=("random",)), "mpc_plan_explore_data": dict(data=("explore",)),
    "mpc_plan_epochs8": dict(epochs=8), "mpc_plan_head128": dict(opponent_hidden=(128, 128))}


def mpc_settings(budget, seeds=()):
    """Every planning study's MPCConfig and action-sensitivity measurement; the simulator references on `seeds`."""
    mpc_cfg = asdict(mpc.MPCConfig(**budget["planning_mpc"]))
    simulators = [dict(model=name, setting="-", seed=seed, mpc=mpc_cfg, eval_episodes=budget["eval_episodes"],
                       budget=budget["name"], physics=budget["physics"]) for name in SIMULATORS for seed in seeds]
    return mpc_cfg, dict(budget["planning_sensitivity"], horizon=mpc_cfg["horizon"]), simulators


def planner_data(setting, budget):
    return dict(setting=setting, n_episodes=budget["n_episodes"], seed=PLANNER_DATA_SEEDS[setting])


def planner_config(p):
    """The PlannerConfig of a planner row p (PLANNER with one variant's change)."""
    w = p["width"]
    return planner.PlannerConfig(latent_dim=p["latent"], hidden=(w, w), gnn_hidden=(w, w), message_dim=w,
                                 state_input=p["state_input"], action_encoding=p["actions"],
                                 rollout_steps=p["rollout_steps"])


def planner_runs(budget, names, seeds, compare_history=False):
    """The planner rows `names` on `seeds`; compare_history: also plan with the others' true a_{t-1} (a peek)."""
    mpc_cfg, sensitivity, _ = mpc_settings(budget)
    runs, held = [], dict(n_episodes=budget["heldout_episodes"], seed=HELDOUT_SEED, horizon=PLANNING_HORIZON)
    for name, seed in itertools.product(names, seeds):
        p = dict(PLANNER, **PLANNER_VARIANTS[name])
        data = [planner_data(setting, budget) for setting in p["data"]]
        c = world_model_run("smawm", "+".join(p["data"]), seed, data[0], held, budget, planner_config(p))
        c["train"].update(epochs=min(p["epochs"], budget["planner_epochs"]),
                          batch_size=26 if p["rollout_steps"] > 1 else 256)
        wm = world_model_run("wm", c["setting"], seed, data[0], held, budget)   # the same data
        runs.append(dict(c, **{key: wm[key] for key in WM_KEYS}, model=name, mpc=mpc_cfg,
                         eval_episodes=budget["eval_episodes"],
                         planner=dict(p, data=data, opponent_data=planner_data("explore", budget),
                                      head_epochs=budget["head_epochs"], compare_history=compare_history),
                         sensitivity=sensitivity))
    return runs


def plan_planning(budget, ablation=False):
    """The planner and the simulator references on every test seed; ablation: the budget's ablation rows (each
    changes one of the planner's ingredients) on a few validation seeds, the table its design is chosen on."""
    seeds = validation_seeds(budget["ablation_seeds"]) if ablation else range(budget["planner_seeds"])
    names = budget["ablation_rows"] if ablation else ["mpc_plan"]
    return specs(mpc_settings(budget, seeds)[2] + planner_runs(budget, names, seeds, not ablation))


plan_planning_ablation = partial(plan_planning, ablation=True)


def plan_planning_paper(budget):
    """Per seed and setting: the paper's SMAWM in MPC with and without an opponent head, the WM, and others_kstep."""
    mpc_cfg, sensitivity, runs = mpc_settings(budget, range(budget["seeds"]))
    opponent = dict(hidden=PLANNER["opponent_hidden"], epochs=budget["head_epochs"])
    for seed, setting in itertools.product(range(budget["seeds"]), SETTINGS):
        held = dict(n_episodes=budget["heldout_episodes"], seed=HELDOUT_SEED, horizon=PLANNING_HORIZON)
        data, held = planner_data(setting, budget), held if setting == "expert" else dict(held, setting=setting)
        smawm_run = world_model_run("smawm", setting, seed, data, held, budget)
        wm = world_model_run("wm", setting, seed, data, held, budget)
        for model in PAPER_MODELS:
            base = wm if model == "mpc_wm" else dict(smawm_run, opponent=opponent)
            runs.append(dict(base, model=model, mpc=mpc_cfg, eval_episodes=budget["eval_episodes"]))
        runs.append(dict(smawm_run, model="others_kstep", sensitivity=sensitivity, opponent=opponent,
                         **{k: wm[k] for k in WM_KEYS}))
    return specs(runs)


def plan_with(model, c):
    """MPC with a model on the run's held-out episodes -> (eval result, seconds)"""
    t, eval_seed = time.perf_counter(), ppo.eval_seed(c["seed"])
    controller = mpc.MPC(model, mpc.MPCConfig(**{**c["mpc"], "seed": c["seed"]}))
    returns_ = mpc.evaluate(controller, c["eval_episodes"], seed=eval_seed, physics=c["physics"])
    return eval_result(returns_, c["eval_episodes"], eval_seed, c["physics"]), time.perf_counter() - t


def execute_planner_run(run, out):
    """Train the planner's SMAWM and heads, measure prediction and action sensitivity, then plan."""
    c, rid, t0 = run["config"], run["id"], time.perf_counter()
    result, p, seed = new_result(run), c["planner"], c["seed"]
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
    if p["reward"] == "learned":
        reward = mpc.fit_reward({**data, "rewards": np.concatenate([r["rewards"] for r in raws])},
                                head_train, seed=seed)
    result["times"]["planner_training"] = time.perf_counter() - t0          # SMAWM and its heads
    result["n_params_heads"] = sum(int(h.P.size()) for h in (others, reward) if isinstance(h, mpc.Head))
    h = c["heldout"]["horizon"]
    history = planner.previous_step if model.reads_history else None     # a Markov model reads o_{t-1}, a_{t-1}
    result["kstep"] = prediction_error(model.predict, held, h, history)
    result["kstep_persistence"] = run_all.persistence_error(held, h)
    result["kstep_wm"] = prediction_error(train_wm(c, data, rid)[0].predict, held, h)
    plan = mpc.SMAWMModel(model, others, reward=reward)
    sensitivity = lambda m: mpc.action_sensitivity(m, seed=seed, physics=c["physics"], **c["sensitivity"])
    result["sensitivity"] = sensitivity(plan)
    if p["opponent"] and p["reward"] == "obs":          # which half loses the correlation: swap in the truth
        result["sensitivity_parts"] = {"physics_head": sensitivity(mpc.SimulatorModel(others=others)),
                                       "model_experts": sensitivity(mpc.SMAWMModel(model, mpc.ExpertOpponent()))}
    result["eval"], result["times"]["planning"] = plan_with(plan, c)
    if p["compare_history"]:                     # the same model and episodes with the others' true a_{t-1}
        peek = mpc.SMAWMModel(model, others, reward=reward, true_history=True)
        result["eval_true_history"] = plan_with(peek, c)[0]
    return finish_run(out, result, t0)


def execute_mpc_run(run, out):
    """MPC with a simulator, or with the paper's SMAWM or WM trained on the run's data; or others_kstep."""
    c, rid, t0 = run["config"], run["id"], time.perf_counter()
    result = dict(new_result(run), n_params=0)
    if c["model"] in SIMULATORS:                                       # plans in the benchmark's own world
        model_for_mpc = mpc.SimulatorModel(eps=SIMULATORS[c["model"]], seed=c["seed"])
    else:
        raw = get_dataset(out, c["data"]["setting"], c["data"]["n_episodes"], c["data"]["seed"], c["physics"])
        model, hist = (train_wm if c["model"] == "mpc_wm" else train_smawm_run)(c, model_data(raw), rid)
        if c["model"] != "mpc_wm":
            run_all.save_owned(out, result, model, ".model.npz")
        result["wm_history"], result["n_params"] = jsonable(hist), int(model.param_breakdown()["total"])
        head = None
        if c["model"] in ("mpc_smawm", "others_kstep"):           # the opponent head, fitted on the run's own data
            train = smawm.TrainConfig(epochs=c["opponent"]["epochs"], seed=c["seed"])
            head = mpc.fit_opponent(raw, train, tuple(c["opponent"]["hidden"]), c["seed"])
        if c["model"] == "others_kstep":
            return measure_others(c, out, result, model, raw, head, t0)
        model_for_mpc = mpc.WMModel(model) if c["model"] == "mpc_wm" else mpc.SMAWMModel(model, head)
    result["eval"], result["times"]["planning"] = plan_with(model_for_mpc, c)
    return finish_run(out, result, t0)


def measure_others(c, out, result, model, raw, head, t0):
    """Why the paper's models fail: the head's held-out accuracy (and the majority class's), each model's k-step
    errors with the others' actions given, predicted (by the head, step by step) or "none", its sensitivity."""
    wm, h = train_wm(c, model_data(raw), result["id"])[0], c["heldout"]
    held = get_dataset(out, h.get("setting", "expert"), h["n_episodes"], h["seed"], c["physics"])
    target = smawm.transitions(model_data(held))[1][:, head.others]                  # (N, K-1)
    majority = [np.bincount(raw["actions"][..., k].ravel(), minlength=smawm.N_ACTIONS).argmax() for k in head.others]
    result["opponent"] = {"accuracy": mpc.opponent_accuracy(head, model_data(held)).tolist(),
                          "majority": [float((target[:, i] == m).mean()) for i, m in enumerate(majority)]}
    none = lambda a: np.where(np.isin(np.arange(a.shape[-1]), head.others), 0, a)     # the others' action 0
    models = {"smawm": (model, mpc.SMAWMModel(model, head)), "wm": (wm, mpc.WMModel(wm, head))}
    conditions = lambda m, stepper: {"given": m.predict, "none": lambda o, a: m.predict(o, none(a)),
                                     "predicted": lambda o, a: mpc.rollout_obs(stepper, o, a[..., mpc.LEARNER_INDEX])}
    result["kstep"] = {name: {cond: prediction_error(f, held, h["horizon"]) for cond, f in conditions(*ms).items()}
                       for name, ms in models.items()}
    result["sensitivity"] = {name: mpc.action_sensitivity(m, seed=c["seed"], physics=c["physics"], **c["sensitivity"])
                             for name, m in (("smawm", models["smawm"][1]), ("wm", mpc.WMModel(wm)))}
    result["eval"] = None
    return finish_run(out, result, t0)


# --- The reports: rows of numbers, a summary CSV and a figure ---
SUMMARY_COLS = ("controller", "setting", "physics", "n_seeds", "mean", "ci_lo", "ci_hi")
PARTS = ("physics_head", "model_experts")      # each half of the planner swapped for the truth


def return_rows(g):
    """Every controller's return; a planner's against the best simulator, the base planner, and with a peek."""
    best = max((g[(m, "-")] for m in SIMULATORS if (m, "-") in g), key=lambda grp: returns(grp).mean(), default=None)
    base, rows = g.get(("mpc_plan", "+".join(PLANNER["data"]))), []
    for (model, setting), grp in g.items():
        if model == "others_kstep":                             # a measuring run: it plans nothing
            continue
        x, keys = returns(grp), dict(model=model, setting=setting)
        rows.append(stat("return", x, **keys))
        if model in SIMULATORS:
            continue
        if best is not None:
            sim = returns(best, grp)
            rows += [stat("/ best simulator", x / sim, **keys), stat("- best simulator", x, minus=sim, **keys)]
        if base is not None and model in PLANNER_VARIANTS and model != "mpc_plan":
            rows.append(stat("- the planner", x, minus=returns(base, grp), **keys))
        if all("eval_true_history" in r for r in grp):          # the same model, a peek at the others
            y = np.array([r["eval_true_history"]["mean"] for r in grp])
            rows += [stat("return", y, model=model + "_true_history", setting=setting),
                     stat("true a_{t-1} - the learner's view", y, minus=x, **keys)]
    return rows


def planner_rows(g):
    """Each planner row's measurements, one number per seed each."""
    rows = []
    for (model, setting), grp in g.items():
        if model not in PLANNER_VARIANTS:
            continue
        keys, each = dict(model=model, setting=setting), lambda f: [f(r) for r in grp]
        rows.append(stat("parameters (with heads)", each(lambda r: r["n_params"] + r.get("n_params_heads", 0)), **keys))
        if all("opponent_accuracy" in r for r in grp):
            rows += [stat("opponent accuracy", each(lambda r: r["opponent_accuracy"][i]), what=who, **keys)
                     for i, who in enumerate(("adversary_0", "agent_1"))]
        for part in ("planner", *PARTS) if all("sensitivity_parts" in r for r in grp) else ("planner",):
            s = each(lambda r: r["sensitivity"] if part == "planner" else r["sensitivity_parts"][part])
            rows += [stat("correlation", [v["corr"] for v in s], what=part, **keys),
                     stat("first action", [v["first_agree"] for v in s], what=part, **keys),
                     stat("spread / simulator's", [v["spread_model"] / v["spread_sim"] for v in s], what=part, **keys)]
        rows += [stat("step-10 mse", each(lambda r: r[k][-1]), what=k, **keys)
                 for k in ("kstep", "kstep_persistence", "kstep_wm")]
        steps = lambda r: envs.BENCH_STEPS * r["config"]["eval_episodes"] / 100      # in units of 100 worlds
        rows += [stat("train s", each(lambda r: r["times"]["planner_training"]), **keys),
                 stat("ms per MPC step (100 worlds)", each(lambda r: 1000 * r["times"]["planning"] / steps(r)), **keys)]
    return rows


def paper_rows(g):
    """The paper's models: the opponent head's worth and accuracy, the k-step errors, the action sensitivity."""
    rows = []
    for setting in SETTINGS:
        a, b = g.get(("mpc_smawm", setting)), g.get(("mpc_smawm_none", setting))
        if a and b:
            rows.append(stat("opponent head - none", returns(a), minus=returns(b, a), model="mpc_smawm",
                             setting=setting))
        grp = g.get(("others_kstep", setting), [])
        for i, who in enumerate(("adversary_0", "agent_1") if grp else ()):
            rows += [stat(kind, [r["opponent"][key][i] for r in grp], what=who, setting=setting)
                     for kind, key in (("opponent accuracy", "accuracy"), ("majority class", "majority"))]
        for name in ("smawm", "wm") if grp else ():
            for cond in ("given", "predicted", "none"):             # the others' actions in the prediction
                e = np.array([r["kstep"][name][cond] for r in grp])
                rows += [stat(f"mse (others {cond})", e[:, k], model=name, setting=setting,
                              what=f"step {k + 1}") for k in (0, e.shape[1] - 1)]
            rows += [stat(key, [r["sensitivity"][name][key] for r in grp], model=name, setting=setting)
                     for key in ("spread_model", "spread_sim", "corr")]
    return rows


def report(name, results, out):
    """A planning study's rows; NAME_summary.csv: the returns per controller and setting (a simulator's is "-");
    its figure: the returns, and the open-loop errors (of the planners, or of the paper's models per condition)."""
    g = groups(results, lambda c: (c["model"], c["setting"]))
    rows = return_rows(g) + (paper_rows(g) if name == "planning_paper" else planner_rows(g))
    write_csv(os.path.join(out, f"{name}_summary.csv"), SUMMARY_COLS,
              [dict(r, controller=r["model"]) for r in rows if r["kind"] == "return"])
    fig, (ax1, ax2) = _plt().subplots(1, 2, figsize=(10.4, 4.2))
    shown = sorted((r for r in rows if r["kind"] == "return"), key=lambda r: (r["model"], r["setting"]))
    means = np.array([r["mean"] for r in shown])
    err = np.nan_to_num([means - [r["ci_lo"] for r in shown], [r["ci_hi"] for r in shown] - means])   # 1 seed: none
    ax1.barh(range(len(shown)), means, xerr=err, capsize=2,
             color=["tab:green" if r["model"] in SIMULATORS else "tab:purple" for r in shown])
    ax1.set_yticks(range(len(shown)), [r["model"] if r["setting"] == "-" else f"{r['model']} {r['setting']}"
                                       for r in shown], fontsize=6)
    ax1.invert_yaxis()
    ax1.set(xlabel="benchmark return (mean over seeds, 95% t-interval)", title="MPC returns")
    planners = [(model, grp) for (model, _), grp in sorted(g.items()) if model in PLANNER_VARIANTS]
    curves = [([r["kstep"] for r in grp], model) for model, grp in planners]
    curves += [([r["kstep"][m][cond] for r in grp], f"{m} {cond}, {setting}") for (model, setting), grp in
               sorted(g.items()) if model == "others_kstep" for cond in ("given", "predicted") for m in ("smawm", "wm")]
    for (errors, label), color in zip(curves, itertools.cycle(_plt().cm.tab10.colors)):
        run_all.plot_kstep(ax2, np.array(errors), color, label)
    if planners:               # the same held-out episodes for every planner row
        persistence = np.array([r["kstep_persistence"] for r in planners[0][1]])
        run_all.plot_kstep(ax2, persistence, "k", "copy the last frame", "--")
    ax2.set(ylabel="MSE, the learner's observation (held-out episodes)", title="open-loop prediction error")
    ax2.legend(fontsize=5)
    run_all.save_figure(fig, os.path.join(out, f"study_{name}.png"))
    return rows


PLANNING = {name: (plan, partial(report, name), title) for name, plan, title in (
    ("planning", plan_planning, "the planner against the simulator"),
    ("planning_ablation", plan_planning_ablation, "the planner's ablation, validation runs"),
    ("planning_paper", plan_planning_paper, "the paper's SMAWM and WM in MPC"))}
