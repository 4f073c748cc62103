"""run_all.py -- the paper's whole experiment in one command, and the speed report.

    python run_all.py                  # datasets -> world models -> PPO -> evaluation -> table, figures
    python run_all.py --quick          # the same pipeline, tiny: a smoke run of every stage
    python run_all.py bench [NAME]     # every throughput figure of the project
    python run_all.py params           # every model's parameter breakdown
    python run_all.py aggregate --out DIR   # the table and figures from the result files in DIR

The sweep is a list of independent *runs*. A run is one (model, setting, seed):
train the world model on that setting's dataset, train PPO on its frozen features in
the benchmark, evaluate the policy on held-out benchmark episodes, and measure the
world model's open-loop prediction error on held-out expert episodes. Reference runs
(scripted learners, PPO on raw observations) go through the same evaluation.

Each run writes one JSON file the moment it finishes (temp file + rename), so a rerun
skips what is done and `--shard i/n` lets several machines split the sweep:

    #SBATCH --array=0-7
    python run_all.py --shard $SLURM_ARRAY_TASK_ID/8 --out results   # then: run_all.py aggregate

Nothing imports this file; it imports everything else.
"""
import os

# One BLAS thread: at these matrix sizes threads cost more than they give, and a busy
# second core can make them collapse. Set before NumPy is imported (workers inherit it).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import itertools
import json
import math
import resource
import sys
import tempfile
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, replace
import multiprocessing

import numpy as np

import baselines
import envs
import ppo
import smawm

RESULT_VERSION = 1
SETTINGS = ("random", "spurious", "expert")
SETTING_TITLES = {"random": "Random Actions", "spurious": "Spurious Correlations",
                  "expert": "Expert Demonstrations"}
# The paper's Table 1: (WM, SMAWM). Its first improvement is printed as 16.525, but
# 48.504 - 31.529 = 16.975; we print the difference.
PAPER_TABLE1 = {"random": (31.529, 48.504), "spurious": (30.963, 45.128), "expert": (18.717, 20.699)}
DATA_SEEDS = {"random": 0, "spurious": 1, "expert": 2}   # one fixed dataset per setting
HELDOUT_SEED = 99          # the held-out expert episodes of the prediction-error study
EVAL_SEED_BASE = 1_000_000  # evaluation episodes of seed s: EVAL_SEED_BASE + s, never trained on
SCRIPTED = {"random": 0.0, "still": 0.0, "follow_goal": 0.0, "follow_goal_eps0.5": 0.5}
# model name -> SMAWM config (the parameter-count study) or the kind of features
SMAWM_VARIANTS = {"smawm": smawm.PAPER_CONFIGS[1590], "smawm_1850": smawm.PAPER_CONFIGS[1850],
                  "smawm_2110": smawm.PAPER_CONFIGS[2110]}


# ----------------------------------------------------------------------------------
# Budgets: how big each stage is (the full protocol, and --quick)
# ----------------------------------------------------------------------------------

FULL = dict(n_episodes=1000, heldout_episodes=100, horizon=5, eval_episodes=200,
            ppo=dict(total_steps=500_000), smawm_train={}, vae_train={}, mdrnn_train={})
QUICK = dict(n_episodes=100, heldout_episodes=20, horizon=5, eval_episodes=100,
             ppo=dict(total_steps=32_768, num_envs=32, rollout_len=128),
             smawm_train=dict(epochs=2), vae_train=dict(epochs=2), mdrnn_train=dict(epochs=2))


def jsonable(x):
    """The value as it comes back from a JSON file (tuples become lists)."""
    return json.loads(json.dumps(x))


def plan_runs(settings, seeds, budget):
    """Every run of the sweep as a spec: {"id", "config"}; the config is all a run needs
    and is what a result file must match to be reused."""
    ppo_cfg = asdict(replace(ppo.PPOConfig(), **budget["ppo"]))
    common = dict(eval_episodes=budget["eval_episodes"], ppo=ppo_cfg)
    data = lambda s: dict(setting=s, n_episodes=budget["n_episodes"], seed=DATA_SEEDS[s])
    heldout = dict(n_episodes=budget["heldout_episodes"], seed=HELDOUT_SEED, horizon=budget["horizon"])
    runs = []
    for seed in seeds:
        for name, eps in SCRIPTED.items():
            runs.append(dict(model="scripted_" + name, setting="-", seed=seed, eps=eps,
                             eval_episodes=budget["eval_episodes"]))
        runs.append(dict(model="ppo_raw", setting="-", seed=seed, **common))
        for setting in settings:
            variants = list(SMAWM_VARIANTS) if setting == "random" else ["smawm"]
            for name in variants:
                runs.append(dict(model=name, setting=setting, seed=seed, data=data(setting),
                                 heldout=heldout, smawm=asdict(SMAWM_VARIANTS[name]),
                                 train=asdict(replace(smawm.TrainConfig(), seed=seed,
                                                      **budget["smawm_train"])), **common))
            runs.append(dict(model="wm", setting=setting, seed=seed, data=data(setting), heldout=heldout,
                             vae=asdict(baselines.VAEConfig()), mdrnn=asdict(baselines.MDRNNConfig()),
                             vae_train=asdict(replace(baselines.VAE_TRAIN, seed=seed, **budget["vae_train"])),
                             mdrnn_train=asdict(replace(baselines.MDRNN_TRAIN, seed=seed,
                                                        **budget["mdrnn_train"])), **common))
    return [{"id": run_id(c), "config": jsonable(c)} for c in runs]


def run_id(c):
    """'smawm-random-s3'; the reference runs have no setting: 'ppo_raw-s3'."""
    setting = "" if c["setting"] == "-" else c["setting"] + "-"
    return f"{c['model']}-{setting}s{c['seed']}"


# ----------------------------------------------------------------------------------
# One run
# ----------------------------------------------------------------------------------

def dataset_path(out, setting, n_episodes, seed):
    return os.path.join(out, "data", f"{setting}_{n_episodes}x{envs.BENCH_STEPS}_seed{seed}.npz")


def get_dataset(out, setting, n_episodes, seed):
    return envs.load_or_make_dataset(dataset_path(out, setting, n_episodes, seed), setting,
                                     n_episodes, envs.BENCH_STEPS, seed)


def prediction_error(predict, heldout, horizon):
    """Open-loop MSE per step: from o_t and the joint actions a_t..a_{t+h-1} of held-out
    episodes, predict o_{t+1}..o_{t+h} and compare. Windows start every `horizon` steps.
    predict(obs0 (N, 10), actions (N, h, 3)) -> (N, h, 10).  Returns (h,) MSEs."""
    T = heldout["obs"].shape[1]
    starts = np.arange(0, T - horizon + 1, horizon)
    obs = envs.learner_obs(heldout["obs"])                     # (E, T, 10)
    nxt = envs.learner_obs(heldout["next_obs"])
    o0 = obs[:, starts].reshape(-1, obs.shape[-1])             # (E*S, 10)
    steps = starts[:, None] + np.arange(horizon)               # (S, h)
    acts = heldout["actions"][:, steps].reshape(-1, horizon, heldout["actions"].shape[-1])
    target = nxt[:, steps].reshape(-1, horizon, nxt.shape[-1])  # (E*S, h, 10)
    pred = predict(o0, acts.astype(np.int64))
    return ((pred - target) ** 2).mean(axis=(0, 2)).tolist()


def scripted_fn(name, eps, rng):
    base = name[len("scripted_"):].replace("_eps0.5", "")
    return envs.scripted_policy(base, rng, eps)


def execute_run(run, out):
    """Run one spec and write its result file. Runs in a worker process."""
    c, rid = run["config"], run["id"]
    t0 = time.perf_counter()
    result = {"version": RESULT_VERSION, "id": rid, "config": c, "times": {}}
    eval_seed = EVAL_SEED_BASE + c["seed"]
    if c["model"].startswith("scripted_"):
        policy = scripted_fn(c["model"], c["eps"], np.random.default_rng([eval_seed, 7]))
        returns = envs.evaluate(policy, c["eval_episodes"], seed=eval_seed)
        mean, ci = envs.mean_ci(returns)
        result["eval"] = {"mean": mean, "ci95": ci, "returns": returns.tolist()}
    else:
        fx, predict, n_params = ppo.RawFeatures(envs.Benchmark.obs_dim), None, 0
        if c["model"] != "ppo_raw":
            d = c["data"]
            data = get_dataset(out, d["setting"], d["n_episodes"], d["seed"])
            model_path = os.path.join(out, "models", rid + ".model.npz")
            if c["model"] == "wm":
                vae_cfg, mdrnn_cfg = baselines.VAEConfig(**c["vae"]), baselines.MDRNNConfig(**c["mdrnn"])
                model, hist = baselines.train_world_model(
                    data, vae_cfg, mdrnn_cfg, baselines.TrainConfig(**c["vae_train"]),
                    baselines.TrainConfig(**c["mdrnn_train"]), verbose=False, run_name=rid)
                fx = model.feature_extractor(c["ppo"]["num_envs"])
            else:
                cfg = smawm.SMAWMConfig(**c["smawm"])
                model, hist = smawm.train_smawm(data, cfg, smawm.TrainConfig(**c["train"]),
                                                verbose=False, run_name=rid)
                fx = model.feature_extractor()
            model.save(model_path)
            result["wm_history"] = jsonable(hist)
            n_params = int(model.param_breakdown()["total"])
            result["times"]["world_model"] = time.perf_counter() - t0
            h = c["heldout"]
            heldout = get_dataset(out, "expert", h["n_episodes"], h["seed"])
            result["pred_error"] = prediction_error(model.predict, heldout, h["horizon"])
        result["n_params"] = n_params
        t1 = time.perf_counter()
        cfg = ppo.PPOConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in c["ppo"].items()})
        env = envs.Benchmark(num_envs=cfg.num_envs)
        policy, curve = ppo.train(env, fx, cfg, seed=c["seed"], verbose=False, run_name=rid)
        policy.save(os.path.join(out, "models", rid + ".policy.npz"))
        result["times"]["ppo"] = time.perf_counter() - t1
        result["curve"] = {k: curve[k] for k in ("env_steps", "mean_return", "entropy", "approx_kl")}
        ev = ppo.evaluate(policy, envs.Benchmark, fx, n_episodes=c["eval_episodes"], seed=eval_seed)
        result["eval"] = {"mean": ev["mean"], "ci95": ev["ci95"], "returns": np.asarray(ev["returns"]).tolist()}
    result["times"]["total"] = time.perf_counter() - t0
    write_json_atomic(os.path.join(out, "runs", rid + ".json"), result)
    return result


def write_json_atomic(path, obj):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, allow_nan=True)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def load_result(path, config=None):
    """The result at path if it parses and (when given) matches config; else None."""
    try:
        with open(path) as f:
            r = json.load(f)
        ok = r.get("version") == RESULT_VERSION and "eval" in r
        return r if ok and (config is None or r.get("config") == config) else None
    except (OSError, ValueError):
        return None


def _worker(run, out):
    """Pool entry point: never raises, so one failed run cannot take the others down."""
    try:
        return run["id"], execute_run(run, out), None
    except Exception as e:
        return run["id"], None, f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=6)}"


def run_cost(run):
    """Rough relative cost of a run, for the ETA: training a world model dominates."""
    model = run["config"]["model"]
    return 0.02 if model.startswith("scripted_") else 0.35 if model == "ppo_raw" else 1.0


def fmt_time(s):
    return f"{s:.0f}s" if s < 90 else f"{s / 60:.1f}min"


def run_sweep(runs, out, workers):
    """Run the specs not finished yet, `workers` processes at a time (BLAS pinned to one
    thread in each). Returns (results by id, failures {id: message})."""
    done, todo = {}, []
    for run in runs:
        r = load_result(os.path.join(out, "runs", run["id"] + ".json"), run["config"])
        if r is None:
            todo.append(run)
        else:
            done[run["id"]] = r
    print(f"[runs] {len(runs)} in the sweep: {len(done)} already finished, {len(todo)} to run "
          f"on {workers} worker(s)", flush=True)
    failures, t0 = {}, time.perf_counter()
    if not todo:
        return done, failures
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"     # inherited by the spawned workers before they import numpy
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [pool.submit(_worker, run, out) for run in todo]
        left = sum(run_cost(r) for r in todo)
        cost = {r["id"]: run_cost(r) for r in todo}
        for n, fut in enumerate(as_completed(futures), 1):
            rid, result, err = fut.result()
            el = time.perf_counter() - t0
            left -= cost[rid]
            eta = el / (sum(cost.values()) - left) * left
            if err is None:
                done[rid] = result
                what = f"return {result['eval']['mean']:.1f} in {fmt_time(result['times']['total'])}"
            else:
                failures[rid] = err
                what = "FAILED: " + err.splitlines()[0]
            print(f"[runs] {n}/{len(todo)} {rid}: {what} | elapsed {fmt_time(el)}, ETA {fmt_time(eta)}",
                  flush=True)
    return done, failures


# ----------------------------------------------------------------------------------
# Aggregation: table and figures from whatever result files a folder holds
# ----------------------------------------------------------------------------------

def bootstrap_ci(x, rng, n_boot=10_000, level=0.95):
    """Percentile bootstrap CI of the mean of x (NaN for fewer than two values)."""
    x = np.asarray(x, dtype=np.float64)
    if x.size < 2:
        return float("nan"), float("nan")
    means = x[rng.integers(0, x.size, size=(n_boot, x.size))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def permutation_test(a, b, rng, n_perm=100_000):
    """Two-sided p-value of mean(a) != mean(b) when the labels are exchangeable.
    Exact (every split) when there are at most n_perm splits, else Monte Carlo."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.size < 1 or b.size < 1:
        return float("nan")
    pooled, na = np.concatenate([a, b]), a.size
    observed = abs(a.mean() - b.mean()) - 1e-9 * (1 + abs(a.mean()))   # ties count as extreme
    if math.comb(pooled.size, na) <= n_perm:
        idx = np.array(list(itertools.combinations(range(pooled.size), na)))   # (S, na)
        in_a = np.zeros((len(idx), pooled.size), bool)
        np.put_along_axis(in_a, idx, True, axis=1)
        sum_a = in_a @ pooled
        diffs = np.abs(sum_a / na - (pooled.sum() - sum_a) / b.size)
        return float(np.mean(diffs >= observed))
    perms = rng.permuted(np.broadcast_to(pooled, (n_perm, pooled.size)), axis=1)
    diffs = np.abs(perms[:, :na].mean(1) - perms[:, na:].mean(1))
    return float((1 + np.sum(diffs >= observed)) / (n_perm + 1))


def load_results(out):
    folder = os.path.join(out, "runs")
    names = sorted(f for f in os.listdir(folder) if f.endswith(".json")) if os.path.isdir(folder) else []
    results = [load_result(os.path.join(folder, f)) for f in names]
    return [r for r in results if r is not None]


def by_model(results):
    """{(model, setting): [results sorted by seed]}"""
    groups = {}
    for r in results:
        c = r["config"]
        groups.setdefault((c["model"], c["setting"]), []).append(r)
    return {k: sorted(v, key=lambda r: r["config"]["seed"]) for k, v in sorted(groups.items())}


def seed_means(group):
    return np.array([r["eval"]["mean"] for r in group])


MODEL_TITLES = {"wm": "WM", "smawm": "SMAWM", "smawm_1850": "SMAWM-1850", "smawm_2110": "SMAWM-2110",
                "ppo_raw": "PPO on raw observations", "scripted_random": "scripted: random",
                "scripted_still": "scripted: still", "scripted_follow_goal": "scripted: follow(goal)",
                "scripted_follow_goal_eps0.5": "scripted: follow(goal), eps 0.5"}


def summarize(results):
    """Rows for the table: one per (model, setting), with the Table 1 comparison."""
    rng = np.random.default_rng(0)
    groups = by_model(results)
    rows = []
    for (model, setting), group in groups.items():
        x = seed_means(group)
        lo, hi = bootstrap_ci(x, rng)
        row = dict(model=model, setting=setting, n_seeds=len(x), mean=float(x.mean()), ci_lo=lo, ci_hi=hi,
                   n_params=int(group[0].get("n_params", 0)), improvement="", p_value="", paper="")
        if setting in PAPER_TABLE1 and model in ("wm", "smawm"):
            row["paper"] = PAPER_TABLE1[setting][model == "smawm"]
            if model == "smawm" and ("wm", setting) in groups:
                w = seed_means(groups[("wm", setting)])
                row["improvement"] = float(x.mean() - w.mean())
                row["p_value"] = permutation_test(x, w, rng)
        rows.append(row)
    return rows


def prediction_summary(results):
    """{(model, setting): (mean per step, ci_lo, ci_hi)} over seeds."""
    rng = np.random.default_rng(1)
    out = {}
    for (model, setting), group in by_model(results).items():
        errs = np.array([r["pred_error"] for r in group if r.get("pred_error") is not None])
        if errs.size:
            cis = np.array([bootstrap_ci(e, rng, 2000) for e in errs.T])
            out[(model, setting)] = (errs.mean(0), cis[:, 0], cis[:, 1])
    return out


def fmt(x, nd=2):
    return "" if x == "" or x is None else ("nan" if isinstance(x, float) and math.isnan(x) else f"{x:.{nd}f}")


def write_tables(rows, pred, out):
    cols = ["model", "setting", "n_params", "n_seeds", "mean", "ci_lo", "ci_hi", "improvement", "p_value", "paper"]
    with open(os.path.join(out, "table.csv.tmp"), "w") as f:
        f.write(",".join(cols) + "\n")
        for r in rows:
            f.write(",".join(fmt(r[c], 4) if isinstance(r[c], float) else str(r[c]) for c in cols) + "\n")
    os.replace(os.path.join(out, "table.csv.tmp"), os.path.join(out, "table.csv"))
    get = {(r["model"], r["setting"]): r for r in rows}
    ci = lambda r: f"{r['mean']:.1f} [{fmt(r['ci_lo'], 1)}, {fmt(r['ci_hi'], 1)}]"
    md = ["# Results", "",
          "Mean benchmark return over seeds, 95% bootstrap CI over seeds in brackets; p: two-sided",
          "permutation test of SMAWM vs WM over seeds. The paper's Table 1 beside (its first",
          "improvement is printed as 16.525; 48.504 - 31.529 = 16.975).", "",
          "## Table 1", "",
          "| setting | WM | SMAWM | improvement | p | seeds | paper WM | paper SMAWM | paper improvement |",
          "|---|---|---|---|---|---|---|---|---|"]
    for s in SETTINGS:
        w, m = get.get(("wm", s)), get.get(("smawm", s))
        if w is None or m is None:
            continue
        pw, pm = PAPER_TABLE1[s]
        md.append(f"| {SETTING_TITLES[s]} | {ci(w)} | {ci(m)} | {m['improvement']:+.1f} | {fmt(m['p_value'], 3)} "
                  f"| {m['n_seeds']} | {pw:.3f} | {pm:.3f} | {pm - pw:+.3f} |")
    md += ["", "## Reference learners (same evaluation)", "", "| learner | return | seeds |", "|---|---|---|"]
    for model in ["scripted_random", "scripted_still", "scripted_follow_goal", "scripted_follow_goal_eps0.5",
                  "ppo_raw"]:
        if (model, "-") in get:
            r = get[(model, "-")]
            md.append(f"| {MODEL_TITLES[model]} | {ci(r)} | {r['n_seeds']} |")
    study = [get[(m, "random")] for m in ("smawm", "smawm_1850", "smawm_2110", "wm") if (m, "random") in get]
    if study:
        md += ["", "## Parameter count (Random Actions)", "", "| model | parameters | return | seeds |",
               "|---|---|---|---|"]
        md += [f"| {MODEL_TITLES[r['model']]} | {r['n_params']} | {ci(r)} | {r['n_seeds']} |" for r in study]
    if pred:
        horizon = len(next(iter(pred.values()))[0])
        md += ["", "## Open-loop prediction error on held-out expert episodes (MSE per step)", "",
               "| model | trained on | " + " | ".join(f"step {k + 1}" for k in range(horizon)) + " |",
               "|---|---|" + "---|" * horizon]
        for (model, setting), (mean, lo, hi) in pred.items():
            md.append(f"| {MODEL_TITLES[model]} | {SETTING_TITLES[setting]} | "
                      + " | ".join(f"{v:.4f}" for v in mean) + " |")
    with open(os.path.join(out, "table.md.tmp"), "w") as f:
        f.write("\n".join(md) + "\n")
    os.replace(os.path.join(out, "table.md.tmp"), os.path.join(out, "table.md"))
    return "\n".join(md)


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


COLORS = {"wm": "tab:orange", "smawm": "tab:blue", "smawm_1850": "tab:cyan", "smawm_2110": "tab:purple",
          "ppo_raw": "tab:gray"}


def fig3_returns(results, path):
    """Per setting: every seed's mean return with its 95% CI over episodes, WM beside SMAWM."""
    plt = _plt()
    groups = by_model(results)
    settings = [s for s in SETTINGS if ("smawm", s) in groups or ("wm", s) in groups]
    fig, axes = plt.subplots(1, max(1, len(settings)), figsize=(4.2 * max(1, len(settings)), 3.6),
                             sharey=True, squeeze=False)
    follow = groups.get(("scripted_follow_goal", "-"))
    for ax, s in zip(axes[0], settings):
        for k, model in enumerate(("wm", "smawm")):
            g = groups.get((model, s), [])
            seeds = np.array([r["config"]["seed"] for r in g])
            means = seed_means(g)
            cis = np.array([r["eval"]["ci95"] for r in g])
            ax.errorbar(seeds + (k - 0.5) * 0.3, means, yerr=cis, fmt="o", ms=4, capsize=2,
                        color=COLORS[model], label=MODEL_TITLES[model])
            if len(means):
                ax.axhline(means.mean(), color=COLORS[model], lw=1, ls="--")
        if follow:
            ax.axhline(seed_means(follow).mean(), color="green", lw=1, ls=":", label="scripted follow(goal)")
        ax.set_title(SETTING_TITLES[s])
        ax.set_xlabel("seed")
        ax.set_xticks(sorted({r["config"]["seed"] for m in ("wm", "smawm") for r in groups.get((m, s), [])}))
    axes[0][0].set_ylabel("mean benchmark return (95% CI)")
    axes[0][0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig4_params(results, path):
    """Return against parameter count on Random Actions: SMAWM 1590/1850/2110 and WM."""
    plt = _plt()
    rng = np.random.default_rng(2)
    groups = by_model(results)
    fig, ax = plt.subplots(figsize=(4.8, 3.6))
    pts = []
    for model in ("smawm", "smawm_1850", "smawm_2110", "wm"):
        g = groups.get((model, "random"))
        if not g:
            continue
        x, m = g[0]["n_params"], seed_means(g)
        lo, hi = bootstrap_ci(m, rng)
        ax.errorbar([x], [m.mean()], yerr=[[m.mean() - lo], [hi - m.mean()]] if len(m) > 1 else None,
                    fmt="o", capsize=3, color=COLORS[model], label=MODEL_TITLES[model])
        ax.scatter(np.full(len(m), x), m, s=8, alpha=0.35, color=COLORS[model])
        if model.startswith("smawm"):
            pts.append((x, m.mean()))
    if pts:
        ax.plot(*zip(*sorted(pts)), color=COLORS["smawm"], lw=1, alpha=0.6)
    ax.set_xlabel("world-model parameters")
    ax.set_ylabel("mean return (95% bootstrap CI over seeds)")
    ax.set_title("Parameter count (Random Actions)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig5_prediction_error(pred, path):
    """Open-loop MSE against rollout step, per training setting, SMAWM vs WM."""
    plt = _plt()
    settings = [s for s in SETTINGS if any(k[1] == s for k in pred)]
    fig, axes = plt.subplots(1, max(1, len(settings)), figsize=(4.2 * max(1, len(settings)), 3.6),
                             sharey=True, squeeze=False)
    for ax, s in zip(axes[0], settings):
        for model in ("wm", "smawm"):
            if (model, s) not in pred:
                continue
            mean, lo, hi = pred[(model, s)]
            k = np.arange(1, len(mean) + 1)
            ax.plot(k, mean, "o-", color=COLORS[model], label=MODEL_TITLES[model])
            ax.fill_between(k, lo, hi, color=COLORS[model], alpha=0.25)
        ax.set_yscale("log")
        ax.set_title(f"trained on {SETTING_TITLES[s]}")
        ax.set_xlabel("prediction step")
    axes[0][0].set_ylabel("MSE on held-out expert episodes")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_curves(results, path):
    """PPO learning curves: mean over seeds of the mean return of finished episodes."""
    plt = _plt()
    groups = by_model(results)
    panels = [("-", "reference")] + [(s, SETTING_TITLES[s]) for s in SETTINGS]
    panels = [(s, t) for s, t in panels if any(k[1] == s and "curve" in g[0] for k, g in groups.items())]
    fig, axes = plt.subplots(1, max(1, len(panels)), figsize=(4.2 * max(1, len(panels)), 3.4),
                             sharey=True, squeeze=False)
    for ax, (s, title) in zip(axes[0], panels):
        for (model, setting), g in groups.items():
            if setting != s or "curve" not in g[0]:
                continue
            x = np.array(g[0]["curve"]["env_steps"])
            ys = np.array([r["curve"]["mean_return"] for r in g], dtype=float)     # (seeds, updates)
            ok = np.isfinite(ys).all(0)     # updates in which episodes ended (all worlds end together)
            x, ys = x[ok], ys[:, ok]
            ax.plot(x, ys.mean(0), color=COLORS.get(model), label=MODEL_TITLES[model])
            ax.fill_between(x, ys.min(0), ys.max(0), color=COLORS.get(model), alpha=0.15)
        ax.axhline(41.6, color="green", ls=":", lw=1)
        ax.set_title(title)
        ax.set_xlabel("environment steps")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("episode return\n(mean; band: min-max over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def best_smawm_gif(results, out, path):
    """One benchmark episode of the best SMAWM agent (highest mean return), as a GIF."""
    best = max((r for r in results if r["config"]["model"] == "smawm"), key=lambda r: r["eval"]["mean"],
               default=None)
    if best is None:
        return None
    c = best["config"]
    model = smawm.SMAWM.load(os.path.join(out, "models", best["id"] + ".model.npz"),
                             smawm.SMAWMConfig(**c["smawm"]))
    policy = ppo.ActorCritic.load(os.path.join(out, "models", best["id"] + ".policy.npz"),
                                  model.feature_extractor().dim, tuple(c["ppo"]["hidden"]))
    # one step more than an episode, so the benchmark does not auto-reset at its end
    fx, bench = model.feature_extractor(), envs.Benchmark(num_envs=1, max_steps=envs.BENCH_STEPS + 1)
    obs = bench.reset(seed=EVAL_SEED_BASE + c["seed"])
    positions, total = [bench.env.p_pos[0].copy()], 0.0
    for t in range(envs.BENCH_STEPS):
        a, _, _ = policy.act(fx(obs), None, True)
        obs, r, done, info = bench.step(a)
        total += float(r[0])
        positions.append(bench.env.p_pos[0].copy())
    envs.save_episode_gif(path, np.array(positions), goal=int(bench.env.goal[0]))
    return best["id"], total


def aggregate(out, gif=True):
    """Table and figures from every result file in out/runs. Returns the markdown table."""
    results = load_results(out)
    if not results:
        raise SystemExit(f"no result files in {os.path.join(out, 'runs')}")
    t0 = time.perf_counter()
    rows, pred = summarize(results), prediction_summary(results)
    md = write_tables(rows, pred, out)
    steps = [("fig3_returns.png", lambda p: fig3_returns(results, p)),
             ("fig4_params.png", lambda p: fig4_params(results, p)),
             ("fig5_prediction_error.png", lambda p: fig5_prediction_error(pred, p)),
             ("ppo_curves.png", lambda p: fig_curves(results, p))]
    if gif:
        steps.append(("best_smawm_episode.gif", lambda p: best_smawm_gif(results, out, p)))
    for n, (name, draw) in enumerate(steps, 1):
        draw(os.path.join(out, name))
        print(f"[aggregate] {n}/{len(steps)} {name} ({fmt_time(time.perf_counter() - t0)})", flush=True)
    return md


# ----------------------------------------------------------------------------------
# Benchmarks (python run_all.py bench)
# ----------------------------------------------------------------------------------

# MPE2's own parallel_env on this machine, env-steps per second (one world per env).
MPE2_STEPS_PER_S = {"simple_adversary": 5_000, "simple_tag": 2_500}
# Our targets, as multiples of MPE2's speed, by number of worlds B.
TARGET_SPEEDUP = {1: 2, 1024: 500}


def best_time(fn, repeats=5, warmup=0.2):
    """The shortest of `repeats` timings of fn() in seconds (the machine is shared: the
    minimum is the least noisy estimate of what the code costs), after at least `warmup`
    seconds of untimed runs (a process's first few hundred large steps run ~2x slower
    while the memory allocator settles)."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < warmup:
        fn()
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def env_steps_per_second(scenario, num_envs, interface="joint", repeats=5):
    """Worlds x steps per second of the raw environment with uniform random actions."""
    n_steps = 400 if num_envs == 1 else 40
    env = envs.make(scenario, num_envs=num_envs, max_steps=10 ** 9)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, env.n_actions, (n_steps, num_envs, env.n_agents))
    if interface == "joint":
        def run():
            for a in actions:
                env.step_joint(a)
    else:
        dicts = [{name: a[:, i] for i, name in enumerate(env.agents)} for a in actions]

        def run():
            for a in dicts:
                env.step(a)
    return num_envs * n_steps / best_time(run, repeats)


def benchmark_steps_per_second(num_envs, repeats=3):
    """Learner steps per second of the Benchmark (experts included, auto-reset)."""
    bench = envs.Benchmark(num_envs=num_envs)
    bench.reset(seed=0)
    n_steps = 100 if num_envs > 1 else 300
    actions = np.random.default_rng(0).integers(0, 5, (n_steps, num_envs))

    def run():
        for a in actions:
            bench.step(a)
    return num_envs * n_steps / best_time(run, repeats)


def bench_envs():
    rows = []
    for scenario in ("simple_adversary", "simple_tag"):
        for num_envs, speedup in TARGET_SPEEDUP.items():
            target = speedup * MPE2_STEPS_PER_S[scenario]
            for interface in ("joint", "dict"):
                sps = env_steps_per_second(scenario, num_envs, interface)
                ratio = sps / MPE2_STEPS_PER_S[scenario]
                verdict = "ok" if sps >= target else "BELOW TARGET"
                shown = f"{ratio:.1f}" if ratio < 10 else f"{ratio:,.0f}"
                rows.append((f"{scenario} B={num_envs} {interface}", sps, "env-steps/s",
                             f"{shown}x MPE2 (target {speedup}x = {target:,}): {verdict}"))
    for num_envs in (1, 1024):
        rows.append((f"Benchmark B={num_envs} (experts + learner)", benchmark_steps_per_second(num_envs),
                     "steps/s", ""))
    for scenario, setting in [("simple_adversary", s) for s in envs.DATASET_SETTINGS] + [("simple_tag", "random")]:
        seconds = best_time(lambda: envs.make_dataset(setting, 1000, 100, seed=0, scenario=scenario), repeats=1)
        rows.append((f"dataset {scenario}/{setting} 1000x100", seconds, "s",
                     "ok" if seconds < 2.0 else "BELOW TARGET (< 2 s)"))
    return rows


def module_bench(module):
    """A module's own benchmark(): a list of {"what", "value", "unit", "note"} dicts."""
    return lambda: [(r["what"], r["value"], r["unit"], r.get("note", "")) for r in module.benchmark()]


BENCHES = {"envs": bench_envs, "smawm": module_bench(smawm), "baselines": module_bench(baselines),
           "ppo": module_bench(ppo)}


def print_rows(name, rows):
    print(f"== {name}")
    for row in rows:
        label, value, unit = row[:3]
        note = row[3] if len(row) > 3 else ""
        number = f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3f}"
        print(f"  {label:44s} {number:>14s} {unit:12s} {note}")


def cmd_bench(args):
    names = args.names or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        print(f"unknown benchmark(s) {unknown}; registered: {list(BENCHES)}", file=sys.stderr)
        return 2
    smawm.keep_freed_memory()      # measure the steady state (see its docstring)
    for name in names:
        print_rows(name, BENCHES[name]())
    return 0


def cmd_params(args):
    """Every model's parameter breakdown."""
    print("SMAWM (paper: 1590; the parameter-count study: 1850, 2110)")
    for name, cfg in SMAWM_VARIANTS.items():
        print("  " + smawm.SMAWM(cfg).describe())
    print("  " + smawm.SMAWM(replace(smawm.SMAWMConfig(), action_encoding="onehot")).describe())
    print()
    print(baselines.param_table())
    print(baselines.readings_table())
    print()
    net = ppo.ActorCritic(15, ppo.PPOConfig().hidden)
    print(f"PPO actor-critic on 15 features, hidden {ppo.PPOConfig().hidden}: {net.P.flat.size} parameters "
          f"(actor {net.P.size('actor')}, critic {net.P.size('critic')})")
    return 0


def parse_shard(text):
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected i/n such as 0/4, got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise argparse.ArgumentTypeError(f"need 0 <= i < n, got {text!r}")
    return i, n


def parse_settings(text):
    names = [s for s in text.split(",") if s]
    bad = [s for s in names if s not in SETTINGS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"expected a comma-separated subset of {','.join(SETTINGS)}, "
                                         f"got {text!r}")
    return tuple(s for s in SETTINGS if s in names)


def parse_seeds(text):
    """'10' -> seeds 0..9; '3,5,8' -> those seeds."""
    try:
        seeds = [int(v) for v in text.split(",")] if "," in text else list(range(int(text)))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a count (10) or a list (0,3,7), got {text!r}") from None
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"need at least one seed, all >= 0, got {text!r}")
    return seeds


def positive_int(text):
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def run_experiment(args):
    out = args.out
    if args.fresh and os.path.isdir(out):
        import shutil
        shutil.rmtree(out)
    os.makedirs(os.path.join(out, "models"), exist_ok=True)
    budget = QUICK if args.quick else FULL
    seeds = args.seeds if args.seeds is not None else ([0, 1] if args.quick else list(range(10)))
    t_start = time.perf_counter()
    # stage 1: datasets, generated once and verified on every later load
    needed = [(s, budget["n_episodes"], DATA_SEEDS[s]) for s in args.settings]
    needed.append(("expert", budget["heldout_episodes"], HELDOUT_SEED))
    for n, (setting, n_ep, seed) in enumerate(needed, 1):
        t0 = time.perf_counter()
        get_dataset(out, setting, n_ep, seed)
        print(f"[datasets] {n}/{len(needed)} {setting} {n_ep}x{envs.BENCH_STEPS} (seed {seed}) "
              f"ready in {fmt_time(time.perf_counter() - t0)}", flush=True)
    # stage 2: the runs (this shard's share of them)
    runs = plan_runs(args.settings, seeds, budget)
    i, n = args.shard
    runs = runs[i::n]
    done, failures = run_sweep(runs, out, args.workers)
    t_runs = time.perf_counter() - t_start
    # stage 3: the table and figures from every result in the folder
    md = aggregate(out)
    print(md)
    peak_mb = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024
    print(f"\nwall time {fmt_time(time.perf_counter() - t_start)} (runs {fmt_time(t_runs)}); "
          f"peak memory of one process {peak_mb:.0f} MB; results in {out}/")
    if failures:
        print(f"\n{len(failures)} run(s) FAILED (the others' results are kept; rerun to retry):", file=sys.stderr)
        for rid, err in failures.items():
            print(f"--- {rid}\n{err}", file=sys.stderr)
        return 1
    return 0


def cmd_aggregate(args):
    print(aggregate(args.out))
    return 0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true",
                        help="a small end-to-end smoke run of every stage (2 seeds, small data and budgets)")
    parser.add_argument("--seeds", type=parse_seeds, default=None,
                        help="how many seeds (10 -> 0..9) or which (0,3,7); default 10, or 2 with --quick")
    parser.add_argument("--settings", type=parse_settings, default=SETTINGS,
                        help="comma-separated dataset settings to run (default: random,spurious,expert)")
    parser.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1,
                        help="worker processes, each with one BLAS thread (default: all cores)")
    parser.add_argument("--out", default="results", help="results folder (default: results)")
    parser.add_argument("--fresh", action="store_true", help="delete the results folder first")
    parser.add_argument("--shard", type=parse_shard, default=(0, 1),
                        help="i/n: run only every n-th run of the sweep, starting at i (SLURM arrays)")
    sub = parser.add_subparsers(dest="command")
    bench = sub.add_parser("bench", help="every throughput figure of the project, in one report")
    bench.add_argument("names", nargs="*", help=f"benchmarks to run (default: all of {list(BENCHES)})")
    bench.set_defaults(func=cmd_bench)
    params = sub.add_parser("params", help="every model's parameter breakdown")
    params.set_defaults(func=cmd_params)
    agg = sub.add_parser("aggregate", help="build the table and figures from the result files in --out")
    agg.add_argument("--out", default=argparse.SUPPRESS, help="the folder holding runs/*.json (default: results)")
    agg.set_defaults(func=cmd_aggregate)
    args = parser.parse_args(argv)
    if args.command is None:
        return run_experiment(args)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
