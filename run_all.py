"""run_all.py -- the paper's whole experiment in one command.

    python run_all.py                  # datasets -> world models -> PPO -> evaluation -> Table 1, Figs 3-5
    python run_all.py --physics mpe2   # the same in MPE2's world (default: the paper's, PettingZoo <= 1.22)
    python run_all.py --quick          # the same pipeline, tiny: a smoke run of every stage
    python run_all.py params           # every model's parameter breakdown
    python run_all.py aggregate --out DIR   # the table and figures from the result files in DIR

A run is one (model, setting, seed): dataset -> world model -> PPO on its frozen features -> evaluation on
held-out episodes -> one result JSON, written atomically, so a rerun skips what is done. `--shard i/n` splits
the sweep between machines (then `aggregate`). A folder holds one sweep, named in OUT/sweep.json.
"""
import os

_BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
# One BLAS thread: at these matrix sizes threads cost more than they give. Set before NumPy is imported.
for _var in _BLAS_VARS:
    os.environ.setdefault(_var, "1")

import argparse
import functools
import hashlib
import itertools
import json
import math
import multiprocessing
import resource
import shutil
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, replace

import numpy as np

import baselines
import envs
import ppo
import smawm
from envs import _check     # a ValueError "arg: msg" unless ok

RESULT_VERSION, RESULTS = 2, "results"
SETTINGS = ("random", "spurious", "expert")
SETTING_TITLES = {"random": "Random Actions", "spurious": "Spurious Correlations", "expert": "Expert Demonstrations"}
# The paper's Table 1, (WM, SMAWM). Its first improvement is printed as 16.525, but 48.504 - 31.529 = 16.975.
PAPER_TABLE1 = {"random": (31.529, 48.504), "spurious": (30.963, 45.128), "expert": (18.717, 20.699)}
DATA_SEEDS = {"random": 0, "spurious": 1, "expert": 2}   # one fixed dataset per setting
HELDOUT_SEED = 99          # the held-out expert episodes of the prediction error
SCRIPTED = {"random": 0.0, "still": 0.0, "follow_goal": 0.0, "follow_goal_eps0.5": 0.5}
SMAWM_VARIANTS = {"smawm": smawm.PAPER_CONFIGS[1590], "smawm_1850": smawm.PAPER_CONFIGS[1850],
                  "smawm_2110": smawm.PAPER_CONFIGS[2110]}        # the parameter-count study
# Table 1's controls, structure or size? "ae": SMAWM's encoder and decoder trained on reconstruction
# alone; "wm_z15": the WM baseline with 15 latents, as many values as SMAWM's state.
WM_LATENTS = {"wm": 5, "wm_z15": 15}
TABLE1_MODELS = ("wm", "wm_z15", "ae", "smawm")
# The two integration orders of envs.integrate, and the packages each one reproduces.
PHYSICS_SOURCES = {"paper": "PettingZoo <= 1.22 (simple_adversary_v2; checked against pettingzoo==1.22.3)",
                   "mpe2": "PettingZoo >= 1.23 and MPE2 (simple_adversary_v3; checked against mpe2)"}
MODEL_TITLES = {"wm": "WM", "wm_z15": "WM-z15", "ae": "AE", "smawm": "SMAWM", "smawm_1850": "SMAWM-1850",
                "smawm_2110": "SMAWM-2110", "persistence": "persistence (o_{t+k} = o_t)",
                "ppo_raw": "PPO on raw observations", "scripted_random": "scripted: random",
                "scripted_still": "scripted: still", "scripted_follow_goal": "scripted: follow(goal)",
                "scripted_follow_goal_eps0.5": "scripted: follow(goal), eps 0.5"}
COLORS = {"wm": "tab:orange", "wm_z15": "tab:red", "ae": "tab:green", "smawm": "tab:blue",
          "smawm_1850": "tab:cyan", "smawm_2110": "tab:purple", "ppo_raw": "tab:gray"}
MAX_EXACT = 200_000    # enumerate every split / sign pattern up to this many (C(20, 10) = 184,756)
N_MONTE_CARLO = 100_000
TABLE_COLS = ["physics", "model", "setting", "n_params", "n_seeds", "mean", "ci_lo", "ci_hi", "improvement",
              "p_value", "p_paired", "paper"]

# --- Budgets (the full protocol, and --quick) and the plan ---
FULL = dict(name="full", n_episodes=1000, heldout_episodes=100, horizon=5, eval_episodes=200,
            ppo=dict(total_steps=500_000), smawm_train={}, vae_train={}, mdrnn_train={})
QUICK = dict(name="quick", n_episodes=100, heldout_episodes=20, horizon=5, eval_episodes=100,
             ppo=dict(total_steps=32_768, num_envs=32, rollout_len=128),
             smawm_train=dict(epochs=2), vae_train=dict(epochs=2), mdrnn_train=dict(epochs=2))
BUDGETS = {"full": FULL, "quick": QUICK}


def in_world(budget, physics):
    """A budget for one world: every run it plans carries `physics` (and the budget's name)."""
    return dict(budget, physics=envs.check_physics(physics))


def jsonable(x):
    """The value as it comes back from a JSON file (tuples become lists)."""
    return json.loads(json.dumps(x))


# A run's config is a dict, as its result file holds it. Every run has model, setting ("-" for a reference
# learner), seed, budget, physics and eval_episodes; a scripted learner adds eps; an agent adds ppo (a
# PPOConfig); a world-model run adds data {setting, n_episodes, seed}, heldout {n_episodes, seed, horizon;
# a study's setting} and its model's configs: smawm and train, or vae, mdrnn, vae_train and mdrnn_train.
# A study's run adds its variant and its own keys (extensions/).
def plan_runs(settings, seeds, budget):
    """Every run of the sweep as {"id", "config"}: the config is all a run needs, and what a result file
    must match to be reused. budget: from in_world()."""
    where = dict(budget=budget["name"], physics=budget["physics"])
    common = dict(eval_episodes=budget["eval_episodes"], ppo=asdict(replace(ppo.PPOConfig(), **budget["ppo"])))
    heldout = dict(n_episodes=budget["heldout_episodes"], seed=HELDOUT_SEED, horizon=budget["horizon"])
    runs = []
    for seed in seeds:
        runs += [dict(model="scripted_" + name, setting="-", seed=seed, eps=eps,
                      eval_episodes=budget["eval_episodes"], **where) for name, eps in SCRIPTED.items()]
        runs.append(dict(model="ppo_raw", setting="-", seed=seed, **common, **where))
        for s in settings:
            data = dict(setting=s, n_episodes=budget["n_episodes"], seed=DATA_SEEDS[s])
            for name in (list(SMAWM_VARIANTS) if s == "random" else ["smawm"]) + ["ae", *WM_LATENTS]:
                runs.append(world_model_run(name, s, seed, data, heldout, budget, **common))
    return [{"id": run_id(c), "config": jsonable(c)} for c in runs]


def world_model_run(model, setting, seed, data, heldout, budget, smawm_cfg=None, **common):
    """The config of one WM, SMAWM or "ae" run, its model's config by name (SMAWM_VARIANTS, WM_LATENTS) unless
    smawm_cfg is given; with `common` (eval_episodes, ppo) also a PPO agent on its features."""
    c = dict(model=model, setting=setting, seed=seed, data=data, heldout=heldout, **common,
             budget=budget["name"], physics=budget["physics"])
    train = lambda tc, key: asdict(replace(tc, seed=seed, **budget[key]))
    if model in WM_LATENTS:
        vae, mdrnn = baselines.wm_configs(WM_LATENTS[model])
        c.update(vae=asdict(vae), mdrnn=asdict(mdrnn), vae_train=train(baselines.VAE_TRAIN, "vae_train"),
                 mdrnn_train=train(baselines.MDRNN_TRAIN, "mdrnn_train"))
    else:
        c.update(smawm=asdict(smawm_cfg or SMAWM_VARIANTS.get(model, smawm.SMAWMConfig())),
                 train=train(smawm.TrainConfig(), "smawm_train"))
    return c


def run_id(c):
    """'smawm-random-s3'; reference runs have no setting ('ppo_raw-s3'); a study's name their variant."""
    setting = "" if c["setting"] == "-" else c["setting"] + "-"
    variant = c["variant"] + "-" if c.get("variant") else ""
    return f"{c['model']}-{setting}{variant}s{c['seed']}"


# --- One run: dataset -> world model -> PPO agent -> evaluation -> result file ---

def default_out(physics, quick=False):
    """results/PHYSICS, or results/quick/PHYSICS: a quick run never shares a folder with a full one."""
    return os.path.join(RESULTS, "quick", physics) if quick else os.path.join(RESULTS, physics)


def get_dataset(out, setting, n_episodes, seed, physics):
    """One dataset, cached under everything that makes it: OUT/data/paper_random_1000x100_seed0.npz"""
    name = f"{physics}_{setting}_{n_episodes}x{envs.BENCH_STEPS}_seed{seed}.npz"
    return envs.load_or_make_dataset(os.path.join(out, "data", name), setting, n_episodes, envs.BENCH_STEPS,
                                     seed, physics=physics)


def model_data(data):
    """What a world model trains on: the learner's columns (envs.obs_slices) -> {"obs", "actions",
    "next_obs"}, episode-major (E, T, .)"""
    return {"obs": envs.learner_obs(data["obs"]), "actions": data["actions"],
            "next_obs": envs.learner_obs(data["next_obs"])}


def prediction_error(predict, heldout, horizon, history=None):
    """Open-loop MSE per step (h,): from o_t and a_t..a_{t+h-1}, predict o_{t+1}..o_{t+h}, windows every
    `horizon` steps. predict(obs0 (N, d), actions (N, h, K), *extra) -> (N, h, d); extra: the arrays
    history(obs, actions) gives at every step (E, T, .), at each window's start (a Markov model's input)."""
    view = model_data(heldout)
    obs, nxt, a = view["obs"], view["next_obs"], heldout["actions"].astype(np.int64)   # (E, T, .)
    starts = np.arange(0, obs.shape[1] - horizon + 1, horizon)
    steps = starts[:, None] + np.arange(horizon)               # (S, h)
    at_start = lambda x: x[:, starts].reshape(-1, x.shape[-1])
    extra = [at_start(x) for x in history(obs, a)] if history else []
    target = nxt[:, steps].reshape(-1, horizon, nxt.shape[-1])  # (E*S, h, d)
    predicted = predict(at_start(obs), a[:, steps].reshape(-1, horizon, a.shape[-1]), *extra)
    return ((predicted - target) ** 2).mean(axis=(0, 2)).tolist()


def eval_result(returns, n_worlds, eval_seed, physics):
    """result["eval"]: mean, normal 95% CI over episodes, the returns, and which episodes: a hash of the
    starts and goals n_worlds worlds reset with eval_seed play."""
    mean, ci = envs.mean_ci(returns)
    bench = envs.Benchmark(num_envs=n_worlds, physics=physics)
    bench.reset(eval_seed)
    episodes = hashlib.sha256(bench.env.p_pos.tobytes() + bench.env.goal.tobytes()).hexdigest()[:16]
    return {"mean": mean, "ci95": ci, "returns": np.asarray(returns).tolist(), "seed": eval_seed,
            "episodes": episodes}


def new_result(run):
    return {"version": RESULT_VERSION, "id": run["id"], "config": run["config"], "times": {}}


def execute_run(run, out):
    """Run one planned run top-down and write its result file, in a worker process."""
    c, rid = run["config"], run["id"]
    t0, result = time.perf_counter(), new_result(run)
    eval_seed, physics = ppo.eval_seed(c["seed"]), c["physics"]
    if c["model"].startswith("scripted_"):
        policy = envs.scripted_policy(c["model"][len("scripted_"):].replace("_eps0.5", ""),
                                      np.random.default_rng([eval_seed, 7]), c["eps"])
        returns = envs.evaluate(policy, c["eval_episodes"], seed=eval_seed, physics=physics)
        result["eval"] = eval_result(returns, c["eval_episodes"], eval_seed, physics)
        return finish_run(out, result, t0)
    model, features = None, lambda n_worlds: ppo.RawFeatures(envs.Benchmark.obs_dim)
    if "data" in c:                      # a world model on its dataset; else PPO on raw observations
        d, h = c["data"], c["heldout"]
        data = model_data(get_dataset(out, d["setting"], d["n_episodes"], d["seed"], physics))
        model, hist = (train_wm if c["model"] in WM_LATENTS else train_smawm_run)(c, data, rid)
        # the WM's features carry an LSTM state per world: one extractor per number of worlds
        features = model.feature_extractor if c["model"] in WM_LATENTS else lambda n: model.feature_extractor()
        save_owned(out, result, model, ".model.npz")
        result["wm_history"] = jsonable(hist)
        result["times"]["world_model"] = time.perf_counter() - t0
        heldout = get_dataset(out, h.get("setting", "expert"), h["n_episodes"], h["seed"], physics)
        result["pred_error"] = prediction_error(model.predict, heldout, h["horizon"])
    result["n_params"] = 0 if model is None else int(model.param_breakdown()["total"])
    if "ppo" not in c:           # a prediction-only study run: no agent
        result["eval"] = None
        return finish_run(out, result, t0)
    t1 = time.perf_counter()
    cfg = ppo.PPOConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in c["ppo"].items()})
    env = envs.Benchmark(num_envs=cfg.num_envs, physics=physics)
    policy, curve = ppo.train(env, features(cfg.num_envs), cfg, seed=c["seed"], verbose=False, run_name=rid)
    save_owned(out, result, policy, ".policy.npz")
    result["times"]["ppo"] = time.perf_counter() - t1
    result["curve"] = {k: curve[k] for k in ("env_steps", "mean_return", "entropy", "approx_kl")}
    fx = features(c["eval_episodes"])                # one world per held-out episode, all at once
    ev = ppo.evaluate(policy, functools.partial(envs.Benchmark, physics=physics), fx,
                      n_episodes=c["eval_episodes"], seed=eval_seed)
    result["eval"] = eval_result(ev["returns"], getattr(fx, "num_envs", c["eval_episodes"]), eval_seed, physics)
    return finish_run(out, result, t0)


def train_wm(c, data, rid):
    """The WM baseline of a run config -> (model, history)"""
    vae, mdrnn = baselines.VAEConfig(**c["vae"]), baselines.MDRNNConfig(**c["mdrnn"])
    return baselines.train_world_model(data, vae, mdrnn, baselines.TrainConfig(**c["vae_train"]),
                                       baselines.TrainConfig(**c["mdrnn_train"]), verbose=False, run_name=rid)


def train_smawm_run(c, data, rid):
    """The SMAWM of a run config, or the "ae" control -> (model, history)"""
    train = smawm.train_autoencoder if c["model"] == "ae" else smawm.train_smawm
    return train(data, smawm.SMAWMConfig(**c["smawm"]), smawm.TrainConfig(**c["train"]), verbose=False, run_name=rid)


def finish_run(out, result, t0):
    """Stamp the total time and write the result file: the end of every run."""
    result["times"]["total"] = time.perf_counter() - t0
    write_text(os.path.join(out, "runs", result["id"] + ".json"), json.dumps(result))
    return result


# --- Files: atomic writes, result files, the folder's one sweep ---

def write_text(path, text):
    """A text file, written atomically (envs.write_atomic)."""
    envs.write_atomic(path, lambda f: f.write(text))


def read_json(path):
    """The parsed file, or None if it is missing or not JSON."""
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def read_sweep(out):
    """OUT/sweep.json ({"kind", "budget", "physics", seeds, settings}), or {} if there is none."""
    held = read_json(os.path.join(out, "sweep.json"))
    return held if isinstance(held, dict) else {}


def sweep_world(out):
    """The physics of the sweep a folder holds, or None."""
    return read_sweep(out).get("physics")


def load_result(path, config=None):
    """The result at path if it is a result file of this version (and of `config`, if given); else None."""
    r = read_json(path)
    ok = isinstance(r, dict) and r.get("version") == RESULT_VERSION and isinstance(r.get("config"), dict) \
        and "eval" in r and isinstance(r.get("id"), str)
    return r if ok and (config is None or r["config"] == config) else None


def result_names(out):
    """The names of the .json files in OUT/runs."""
    folder = os.path.join(out, "runs")
    return sorted(f for f in os.listdir(folder) if f.endswith(".json")) if os.path.isdir(folder) else []


def load_results(out):
    """Every result file in OUT/runs that loads."""
    return [r for r in (load_result(os.path.join(out, "runs", f)) for f in result_names(out)) if r is not None]


class SweepMismatch(ValueError):
    """A folder already holds another sweep (budget or world): refused, nothing touched."""


def claim_folder(out, sweep):
    """Write OUT/sweep.json; refuse another kind, budget or world. Seeds and settings are the latest plan,
    which `aggregate` re-plans from."""
    held, name = read_sweep(out), lambda s: f"{s.get('budget')} {s.get('kind')} in the {s.get('physics')} world"
    if held and any(held.get(k) != sweep[k] for k in ("kind", "budget", "physics")):
        raise SweepMismatch(f"{out} holds the {name(held)}, not the {name(sweep)}: "
                            f"give another --out, or --fresh to replace it")
    write_text(os.path.join(out, "sweep.json"), json.dumps(sweep))


def save_owned(out, result, model, suffix):
    """Save a run's model as OUT/models/ID+suffix; the result lists it, so a resume checks it reads."""
    name = os.path.join("models", result["id"] + suffix)
    model.save(os.path.join(out, name))
    result.setdefault("files", []).append(name)


def unreadable_file(out, result):
    """The first file a result owns that does not read back (missing, truncated, corrupted), with why; or None."""
    for name in result.get("files", []):
        try:
            smawm.read_params(os.path.join(out, name))
        except ValueError as e:
            return f"{name} ({str(e).split(': ', 1)[-1][:80]})"
    return None


def split_done(runs, out):
    """(finished results by id, runs to do): a result is reused only if it holds exactly the run's config
    and every file it owns reads back; a run whose model file is broken is redone, and says so."""
    done, todo = {}, []
    for run in runs:
        r = load_result(os.path.join(out, "runs", run["id"] + ".json"), run["config"])
        broken = None if r is None else unreadable_file(out, r)
        if broken:
            print(f"[runs] {run['id']}: its file {broken} does not read back; the run is redone", flush=True)
        if r is None or broken:
            todo.append(run)
        else:
            done[run["id"]] = r
    return done, todo


def remove_stale_temps(out, runs):
    """Delete the temp files killed runs of these runs left; only theirs: another shard may share OUT."""
    prefixes = tuple(run["id"] + "." for run in runs)
    for folder in (os.path.join(out, "runs"), os.path.join(out, "models")):
        for name in os.listdir(folder) if os.path.isdir(folder) else []:
            if name.endswith(".tmp") and name.startswith(prefixes):
                os.remove(os.path.join(folder, name))


def sweep_plan(out):
    """The runs of the sweep OUT holds, re-planned from OUT/sweep.json (every shard writes it)."""
    m = read_sweep(out)
    if not (m.get("kind") == "sweep" and m.get("budget") in BUDGETS):
        raise SweepMismatch(f"{out} has no sweep.json of a sweep: copy it in beside the runs/ gathered from "
                            "the shards")
    return plan_runs(m["settings"], m["seeds"], in_world(BUDGETS[m["budget"]], m["physics"]))


# --- The sweep: worker processes, resume ---

def _worker(run, out, execute):
    """Pool entry point: never raises, so one failed run cannot take the others down."""
    try:
        return run["id"], execute(run, out), None
    except Exception as e:
        return run["id"], None, f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=6)}"


def run_cost(run):
    """Rough relative cost of a run, for the ETA: training a world model dominates."""
    model = run["config"]["model"]
    return 0.02 if model.startswith("scripted_") else 0.35 if model == "ppo_raw" else \
        1.0 if "ppo" in run["config"] else 0.5


def report_failures(failures):
    """Print the failed runs with their errors; the exit code of the command."""
    if failures:
        print(f"\n{len(failures)} run(s) FAILED (the others' results are kept; rerun to retry):", file=sys.stderr)
        for rid, err in failures.items():
            print(f"--- {rid}\n{err}", file=sys.stderr)
    return int(bool(failures))


def fmt_time(s):
    return f"{s:.0f}s" if s < 90 else f"{s / 60:.1f}min"


def run_sweep(runs, out, workers, execute=None, cost=None):
    """Run the unfinished runs with execute(run, out) (default execute_run), `workers` processes at a time,
    one BLAS thread each; cost(run): its relative cost for the ETA (default run_cost).
    -> (results by id, failures {id: message})"""
    execute, cost = execute or execute_run, cost or run_cost
    done, todo = split_done(runs, out)
    remove_stale_temps(out, todo)
    print(f"[runs] {len(runs)} in the sweep: {len(done)} already finished, {len(todo)} to run "
          f"on {workers} worker(s)", flush=True)
    failures, t0 = {}, time.perf_counter()
    for var in _BLAS_VARS:
        os.environ[var] = "1"     # inherited by the spawned workers before they import numpy
    costs = {r["id"]: cost(r) for r in todo}
    total = left = sum(costs.values())
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_worker, run, out, execute) for run in todo]
        for n, fut in enumerate(as_completed(futures), 1):
            rid, result, err = fut.result()
            el, left = time.perf_counter() - t0, left - costs[rid]
            if err is None:
                done[rid], ret = result, (result["eval"] or {}).get("mean")
                what = "measured" if ret is None else f"return {ret:.1f}"
                what += f" in {fmt_time(result['times']['total'])}"
            else:
                failures[rid], what = err, "FAILED: " + err.splitlines()[0]
            print(f"[runs] {n}/{len(todo)} {rid}: {what} | elapsed {fmt_time(el)}, "
                  f"ETA {fmt_time(el / (total - left) * left)}", flush=True)
    return done, failures


# --- Statistics: the t-interval, exact permutation tests ---

@functools.lru_cache(maxsize=None)     # a pure function of (p, df): every interval of n seeds asks for one
def t_quantile(p, df):
    """The p-quantile of Student's t: bisection on its CDF, the density integrated by Simpson's rule."""
    log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)

    def cdf(x):                                          # P(T <= x) for x >= 0
        u = np.linspace(0.0, x, 4001)
        f = np.exp(log_c - (df + 1) / 2 * np.log1p(u ** 2 / df))
        return 0.5 + (u[1] - u[0]) / 3 * (f[0] + 4 * f[1:-1:2].sum() + 2 * f[2:-1:2].sum() + f[-1])
    lo, hi = 0.0, 1.0
    while cdf(hi) < p:
        hi *= 2
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
    return (lo + hi) / 2


def t_interval(x, level=0.95):
    """(lo, hi) = mean +- t_{(1+level)/2, n-1} * s / sqrt(n); NaN for fewer than two values."""
    x = np.asarray(x, dtype=np.float64)
    if x.size < 2:
        return float("nan"), float("nan")
    half = t_quantile((1 + level) / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size)
    return float(x.mean() - half), float(x.mean() + half)


def permutation_is_exact(n_a, n_b):
    return math.comb(n_a + n_b, n_a) <= MAX_EXACT


def permutation_test(a, b, rng, n_perm=N_MONTE_CARLO):
    """Two-sided p of mean(a) != mean(b), labels exchangeable: exact up to MAX_EXACT splits, else sampled."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.size < 1 or b.size < 1:
        return float("nan")
    pooled, na = np.concatenate([a, b]), a.size
    observed = abs(a.mean() - b.mean()) - 1e-9 * (1 + abs(a.mean()))   # ties count as extreme
    if permutation_is_exact(a.size, b.size):
        idx = np.array(list(itertools.combinations(range(pooled.size), na)))   # (S, na) who is in a
        sum_a = pooled[idx].sum(1)                                               # (S,)
        diffs = np.abs(sum_a / na - (pooled.sum() - sum_a) / b.size)
        return float(np.mean(diffs >= observed))
    perms = rng.permuted(np.broadcast_to(pooled, (n_perm, pooled.size)), axis=1)
    diffs = np.abs(perms[:, :na].mean(1) - perms[:, na:].mean(1))
    return float((1 + np.sum(diffs >= observed)) / (n_perm + 1))


def paired_permutation_test(d, rng, n_perm=N_MONTE_CARLO):
    """Two-sided p of mean(d) != 0, paired differences d with exchangeable signs: every sign pattern
    up to MAX_EXACT, else Monte Carlo."""
    d = np.asarray(d, np.float64)
    if d.size < 1:
        return float("nan")
    observed = abs(d.mean()) - 1e-9 * (1 + abs(d.mean()))               # ties count as extreme
    if 2 ** d.size <= MAX_EXACT:
        signs = 1 - 2 * ((np.arange(2 ** d.size)[:, None] >> np.arange(d.size)) & 1)   # (2^n, n)
        return float(np.mean(np.abs(signs @ d / d.size) >= observed))
    signs = rng.choice([-1.0, 1.0], size=(n_perm, d.size))
    return float((1 + np.sum(np.abs(signs @ d / d.size) >= observed)) / (n_perm + 1))


# --- Summaries: one row per (model, setting), the prediction errors ---

def by_model(results):
    """{(model, setting): [results sorted by seed]}"""
    groups = {}
    for r in sorted(results, key=lambda r: r["config"]["seed"]):
        groups.setdefault((r["config"]["model"], r["config"]["setting"]), []).append(r)
    return dict(sorted(groups.items()))


def seed_means(group):
    return np.array([r["eval"]["mean"] for r in group])


def check_same_episodes(results):
    """ValueError naming the runs unless every policy of a seed played the same held-out episodes."""
    seen = {}
    for r in results:
        if r.get("eval") and "episodes" in r["eval"]:
            seen.setdefault(r["config"]["seed"], {}).setdefault(r["eval"]["episodes"], []).append(r["id"])
    for seed, prints in seen.items():
        _check(len(prints) == 1, f"seed {seed}", "the runs played different held-out episodes ("
               + "; ".join(", ".join(ids[:3]) for ids in prints.values()) + ")")


def summarize(results):
    """Table rows, one per (model, setting); on WM's and the controls', SMAWM's improvement (mean over seeds),
    its permutation p, and the paired p over the seeds both have."""
    rng = np.random.default_rng(0)
    check_same_episodes(results)
    groups, rows = by_model(results), []
    for (model, setting), group in groups.items():
        x = seed_means(group)
        lo, hi = t_interval(x)
        row = dict(physics=group[0]["config"].get("physics", ""), model=model, setting=setting, n_seeds=len(x),
                   mean=float(x.mean()), ci_lo=lo, ci_hi=hi, n_params=int(group[0].get("n_params", 0)),
                   improvement="", p_value="", p_paired="", paper="")
        if setting in PAPER_TABLE1 and model in ("wm", "smawm"):
            row["paper"] = PAPER_TABLE1[setting][model == "smawm"]
        if model in TABLE1_MODELS and model != "smawm" and ("smawm", setting) in groups:
            ours = {r["config"]["seed"]: r["eval"]["mean"] for r in groups[("smawm", setting)]}
            d = [ours[r["config"]["seed"]] - r["eval"]["mean"] for r in group if r["config"]["seed"] in ours]
            row.update(improvement=float(np.mean(list(ours.values())) - x.mean()),
                       p_value=permutation_test(list(ours.values()), x, rng), p_paired=paired_permutation_test(d, rng))
        rows.append(row)
    return rows


def persistence_error(heldout, horizon):
    """The trivial predictor's open-loop error: o_{t+k} = o_t."""
    return prediction_error(lambda o0, a: np.repeat(o0[:, None], a.shape[1], 1), heldout, horizon)


def prediction_summary(results, out):
    """{(model, setting): errors (seeds, steps)}, persistence's (same episodes) as ("persistence", "-")"""
    pred, heldout = {}, None
    for (model, setting), group in by_model(results).items():
        errs = np.array([r["pred_error"] for r in group if r.get("pred_error") is not None])
        if errs.size:
            pred[(model, setting)] = errs
            heldout = group[0]["config"]["heldout"], group[0]["config"]["physics"]
    if heldout is not None:
        h, physics = heldout
        held = get_dataset(out, "expert", h["n_episodes"], h["seed"], physics)
        pred[("persistence", "-")] = np.array([persistence_error(held, h["horizon"])])
    return pred


# --- Table 1: table.md (tables only) and table.csv ---

def fmt(x, nd=2):
    if x == "" or x is None:
        return ""
    return "nan" if isinstance(x, float) and math.isnan(x) else f"{x:.{nd}f}"


def md_table(header, rows):
    """A markdown table: the header's cells, the rule, one line of cells per row."""
    return [f"| {' | '.join(header)} |", "|" + "---|" * len(header)] + \
        [f"| {' | '.join(map(str, cells))} |" for cells in rows]


def md_section(title, header, rows):
    """A '## title' and its table; nothing if there are no rows."""
    return ["", f"## {title}", ""] + md_table(header, rows) if rows else []


SMOKE = "**Smoke test** (`--quick`: tiny data and budgets): its numbers test the pipeline, not the models."


def smoke_line(out):
    """A quick folder's tables open with SMOKE: ([SMOKE, ""] or [])."""
    return [SMOKE, ""] if read_sweep(out).get("budget") == "quick" else []


def write_tables(rows, pred, out, physics):
    """table.csv and table.md of one world's sweep: mean return over seeds [95% t-interval over seed means];
    p: two-sided permutation test over seeds, p paired: sign-flip test over seeds. -> the markdown"""
    lines = [",".join(TABLE_COLS)] + [",".join(fmt(r[c], 4) if isinstance(r[c], float) else str(r[c])
                                               for c in TABLE_COLS) for r in rows]
    write_text(os.path.join(out, "table.csv"), "\n".join(lines) + "\n")
    fmt_p = lambda p: "nan" if math.isnan(p) else "< 0.001" if p < 0.001 else f"{p:.3f}"
    ci = lambda r: f"{r['mean']:.1f} [{fmt(r['ci_lo'], 1)}, {fmt(r['ci_hi'], 1)}]"
    vs = lambda r: [f"{r['improvement']:+.1f}", fmt_p(r["p_value"]), fmt_p(r["p_paired"])]   # SMAWM - r, p, p paired
    get = {(r["model"], r["setting"]): r for r in rows}
    has = lambda *models: [s for s in SETTINGS if all((m, s) in get and get[(m, s)]["improvement"] != ""
                                                      for m in models)]
    n = max((r["n_seeds"] for r in rows if r["model"] == "smawm"), default=0)
    p = "p exact" if permutation_is_exact(n, n) else f"p, {N_MONTE_CARLO:,} permutations"
    table1 = [[SETTING_TITLES[s], ci(get[("wm", s)]), ci(get[("smawm", s)]), *vs(get[("wm", s)]),
               get[("smawm", s)]["n_seeds"], f"{PAPER_TABLE1[s][0]:.3f}", f"{PAPER_TABLE1[s][1]:.3f}",
               f"{PAPER_TABLE1[s][1] - PAPER_TABLE1[s][0]:+.3f}"] for s in has("wm")]
    controls = [[SETTING_TITLES[s], ci(get[("ae", s)]), ci(get[("wm_z15", s)]), *vs(get[("ae", s)]),
                 *vs(get[("wm_z15", s)])] for s in has("ae", "wm_z15")]
    refs = [get[(m, "-")] for m in ["scripted_" + name for name in SCRIPTED] + ["ppo_raw"] if (m, "-") in get]
    sizes = [get[(m, "random")] for m in ("smawm", "smawm_1850", "smawm_2110", "ae", "wm", "wm_z15")
             if (m, "random") in get]
    md = [*smoke_line(out), f"# Results in the {physics} world: {PHYSICS_SOURCES[physics]}"]
    md += md_section("Table 1", ["setting", "WM", "SMAWM", "SMAWM - WM", p, "p paired", "seeds", "paper WM",
                                 "paper SMAWM", "paper SMAWM - WM"], table1)
    md += md_section("Controls: structure or size?", ["setting", "AE", "WM-z15", "SMAWM - AE", p, "p paired",
                                                      "SMAWM - WM-z15", p, "p paired"], controls)
    md += md_section("Reference learners (same evaluation)", ["learner", "return", "seeds"],
                     [[MODEL_TITLES[r["model"]], ci(r), r["n_seeds"]] for r in refs])
    md += md_section("Parameter count (Random Actions)", ["model", "parameters", "return", "seeds"],
                     [[MODEL_TITLES[r["model"]], r["n_params"], ci(r), r["n_seeds"]] for r in sizes])
    text = "\n".join(md + prediction_table(pred))
    write_text(os.path.join(out, "table.md"), text + "\n")
    return text


def prediction_table(pred):
    """The open-loop errors, persistence's among them, and the steps at which each model beats it."""
    if not pred:
        return []
    horizon = next(iter(pred.values())).shape[1]
    persistence = pred[("persistence", "-")].mean(0) if ("persistence", "-") in pred else None
    rows = []
    for (model, setting), errs in pred.items():
        mean = errs.mean(0)
        beats = [k + 1 for k in range(len(mean)) if persistence is not None and mean[k] < persistence[k]]
        rows.append([MODEL_TITLES[model], SETTING_TITLES.get(setting, "-"), *(f"{v:.4f}" for v in mean),
                     "" if persistence is None or model == "persistence" else ", ".join(map(str, beats)) or "none"])
    header = ["model", "trained on", *(f"step {k + 1}" for k in range(horizon)), "beats persistence at steps"]
    return md_section("Open-loop prediction error on held-out expert episodes (MSE per step)", header, rows)


# --- Figures 3-5, the PPO curves, one episode as a GIF ---

def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path, world=None):
    """Name the world (default: that of the sweep in the figure's folder), lay out, write the PNG, close."""
    world = world or sweep_world(os.path.dirname(os.path.abspath(path)))
    if world:
        fig.suptitle(f"{world} physics", fontsize=9, x=0.99, ha="right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)


def _panels(n, height=3.6):
    """A row of max(1, n) panels sharing y -> (fig, axes)"""
    fig, axes = _plt().subplots(1, max(1, n), figsize=(4.2 * max(1, n), height), sharey=True, squeeze=False)
    return fig, axes[0]


def _follow_goal_line(ax, groups):
    """This world's scripted follow(goal), for scale."""
    if ("scripted_follow_goal", "-") in groups:
        ax.axhline(seed_means(groups[("scripted_follow_goal", "-")]).mean(), color="green", lw=1, ls=":",
                   label="scripted follow(goal)")


def fig3_returns(results, path, world=None):
    """Per setting: every seed's mean return with its 95% CI over episodes, WM beside SMAWM."""
    groups = by_model(results)
    settings = [s for s in SETTINGS if ("smawm", s) in groups or ("wm", s) in groups]
    fig, axes = _panels(len(settings))
    for ax, s in zip(axes, settings):
        for k, model in enumerate(("wm", "smawm")):
            g = groups.get((model, s), [])
            seeds, means = np.array([r["config"]["seed"] for r in g]), seed_means(g)
            ax.errorbar(seeds + (k - 0.5) * 0.3, means, yerr=np.array([r["eval"]["ci95"] for r in g]), fmt="o",
                        ms=4, capsize=2, color=COLORS[model], label=MODEL_TITLES[model])
            if len(means):
                ax.axhline(means.mean(), color=COLORS[model], lw=1, ls="--")
        _follow_goal_line(ax, groups)
        ax.set(title=SETTING_TITLES[s], xlabel="seed",
               xticks=sorted({r["config"]["seed"] for m in ("wm", "smawm") for r in groups.get((m, s), [])}))
    axes[0].set_ylabel("mean benchmark return (95% CI)")
    axes[0].legend(fontsize=7, loc="best", framealpha=0.6)
    save_figure(fig, path, world)


def fig4_params(results, path, world=None):
    """Return against parameter count on Random Actions: SMAWM 1590/1850/2110, the WMs and the AE."""
    groups = by_model(results)
    fig, ax = _plt().subplots(figsize=(4.8, 3.6))
    pts = []
    for model in [m for m in ("smawm", "smawm_1850", "smawm_2110", "ae", "wm", "wm_z15") if (m, "random") in groups]:
        g = groups[(model, "random")]
        x, m = g[0]["n_params"], seed_means(g)
        lo, hi = t_interval(m)
        ax.errorbar([x], [m.mean()], yerr=[[m.mean() - lo], [hi - m.mean()]] if len(m) > 1 else None,
                    fmt="o", capsize=3, color=COLORS[model], label=MODEL_TITLES[model])
        ax.scatter(np.full(len(m), x), m, s=8, alpha=0.35, color=COLORS[model])
        if model.startswith("smawm"):
            pts.append((x, m.mean()))
    if pts:
        ax.plot(*zip(*sorted(pts)), color=COLORS["smawm"], lw=1, alpha=0.6)
    ax.set(xlabel="world-model parameters", ylabel="mean return (95% t-interval over seeds)",
           title="Parameter count (Random Actions)")
    ax.legend(fontsize=7)
    save_figure(fig, path, world)


def plot_kstep(ax, errors, color, label, style="o-"):
    """errors (seeds, steps) against the prediction step, log axis: the mean, and a min-max band over
    seeds (the errors are heavy-tailed: a symmetric interval would cross zero)."""
    k = np.arange(1, errors.shape[1] + 1)
    ax.plot(k, errors.mean(0), style, ms=4, color=color, label=label)
    if len(errors) > 1:
        ax.fill_between(k, errors.min(0), errors.max(0), color=color, alpha=0.2)
    ax.set(yscale="log", xticks=k, xlabel="prediction step")


def fig5_prediction_error(pred, path, world=None):
    """Open-loop MSE against rollout step, per training setting: WM, WM-z15, SMAWM and persistence."""
    settings = [s for s in SETTINGS if any(k[1] == s for k in pred)]
    fig, axes = _panels(len(settings))
    for ax, s in zip(axes, settings):
        for model in [m for m in ("wm", "wm_z15", "smawm") if (m, s) in pred]:
            plot_kstep(ax, pred[(model, s)], COLORS[model], MODEL_TITLES[model])
        if ("persistence", "-") in pred:
            plot_kstep(ax, pred[("persistence", "-")], "k", "persistence (o_t+k = o_t)", style="--")
        ax.set_title(f"trained on {SETTING_TITLES[s]}")
    axes[0].set_ylabel("MSE on held-out expert episodes\n(mean; band: min-max over seeds)")
    if axes[0].get_legend_handles_labels()[0]:          # a partial sweep may have no line here yet
        axes[0].legend(fontsize=7)
    save_figure(fig, path, world)


def fig_curves(results, path, world=None):
    """PPO learning curves: mean over seeds of the mean return of finished episodes."""
    groups = {k: g for k, g in by_model(results).items() if "curve" in g[0]}
    panels = [(s, t) for s, t in [("-", "reference")] + list(SETTING_TITLES.items()) if any(k[1] == s for k in groups)]
    fig, axes = _panels(len(panels), height=3.4)
    for ax, (s, title) in zip(axes, panels):
        for (model, _), g in [(k, g) for k, g in groups.items() if k[1] == s]:
            x = np.array(g[0]["curve"]["env_steps"])
            ys = np.array([r["curve"]["mean_return"] for r in g], dtype=float)     # (seeds, updates)
            ok = np.isfinite(ys).all(0)     # updates in which episodes ended (all worlds end together)
            ax.plot(x[ok], ys[:, ok].mean(0), color=COLORS.get(model), label=MODEL_TITLES[model])
            ax.fill_between(x[ok], ys[:, ok].min(0), ys[:, ok].max(0), color=COLORS.get(model), alpha=0.15)
        _follow_goal_line(ax, by_model(results))
        ax.set(title=title, xlabel="environment steps")
        ax.legend(fontsize=7)
    axes[0].set_ylabel("episode return\n(mean; band: min-max over seeds)")
    save_figure(fig, path, world)


def best_smawm_gif(results, out, path):
    """One benchmark episode of the best SMAWM agent (highest mean return), as a GIF."""
    best = max((r for r in results if r["config"]["model"] == "smawm"), key=lambda r: r["eval"]["mean"],
               default=None)
    if best is None:
        return None
    c, model_file = best["config"], os.path.join(out, "models", best["id"])
    fx = smawm.SMAWM.load(model_file + ".model.npz", smawm.SMAWMConfig(**c["smawm"])).feature_extractor()
    policy = ppo.ActorCritic.load(model_file + ".policy.npz", fx.dim, tuple(c["ppo"]["hidden"]))
    # one step more than an episode, so the benchmark does not auto-reset at its end
    bench = envs.Benchmark(num_envs=1, max_steps=envs.BENCH_STEPS + 1, physics=c["physics"])
    obs, positions = bench.reset(seed=ppo.eval_seed(c["seed"])), [bench.env.p_pos[0].copy()]
    for t in range(envs.BENCH_STEPS):
        obs = bench.step(policy.act(fx(obs), None, True)[0])[0]
        positions.append(bench.env.p_pos[0].copy())
    envs.save_episode_gif(path, np.array(positions), goal=int(bench.env.goal[0]), physics=c["physics"])
    return best["id"]


def aggregate(out, runs=None, gif=True):
    """Table and figures from the result files of `runs` (default: the sweep OUT holds); files in OUT/runs
    it did not plan are named and left out. Returns the markdown table."""
    runs = sweep_plan(out) if runs is None else runs
    done = split_done(runs, out)[0]
    results = [done[r["id"]] for r in runs if r["id"] in done]
    strays = [f for f in result_names(out) if f[:-len(".json")] not in done]
    if strays:
        print(f"[aggregate] left out {len(strays)} file(s) in {os.path.join(out, 'runs')} that this sweep did "
              f"not plan or that do not match its config: {', '.join(strays[:6])}{' ...' * (len(strays) > 6)}")
    _check(results, "out", f"no result files of this sweep in {os.path.join(out, 'runs')}")
    t0, physics = time.perf_counter(), results[0]["config"]["physics"]
    pred = prediction_summary(results, out)
    md = write_tables(summarize(results), pred, out, physics)
    steps = [("fig3_returns.png", lambda p: fig3_returns(results, p, physics)),
             ("fig4_params.png", lambda p: fig4_params(results, p, physics)),
             ("fig5_prediction_error.png", lambda p: fig5_prediction_error(pred, p, physics)),
             ("ppo_curves.png", lambda p: fig_curves(results, p, physics))]
    steps += [("best_smawm_episode.gif", lambda p: best_smawm_gif(results, out, p))] if gif else []
    for n, (name, draw) in enumerate(steps, 1):
        draw(os.path.join(out, name))
        print(f"[aggregate] {n}/{len(steps)} {name} ({fmt_time(time.perf_counter() - t0)})", flush=True)
    return md


# --- The CLI ---

def prepare_folder(out, sweep, fresh, clear):
    """--fresh, create OUT, claim it for this sweep: 0, or 2 after one clear line on stderr."""
    try:
        if fresh and os.path.isdir(out):
            clear()
        os.makedirs(os.path.join(out, "models"), exist_ok=True)
        claim_folder(out, sweep)
    except SweepMismatch as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: --out: cannot use {out!r} as a results folder: {e.strerror or e}", file=sys.stderr)
        return 2
    return 0


def clear_sweep(out):
    """--fresh: delete the sweep's files in out, but keep out/studies (hours of other runs)."""
    for name in os.listdir(out) if os.path.isdir(out) else []:
        path = os.path.join(out, name)
        if name != "studies":
            shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)


def flag(convert, ok, expected):
    """An argparse type: convert(text) if ok() accepts it, else one line naming what was expected (exit 2)."""
    def parse(text):
        try:
            value = convert(text)
            if ok(value):
                return value
        except ValueError:
            pass
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return parse


positive_int = flag(int, lambda n: n >= 1, "a positive integer")
parse_seeds = flag(lambda t: list(range(int(t))), lambda s: 1 <= len(s) <= ppo.VALIDATION_SEED,
                   f"a number of seeds, 1 to {ppo.VALIDATION_SEED} (seeds 0 .. n - 1: test runs)")
parse_shard = flag(lambda t: tuple(int(v) for v in t.split("/")), lambda s: len(s) == 2 and 0 <= s[0] < s[1],
                   "i/n with 0 <= i < n, such as 0/4")


def cmd_params(args):
    """Every model's parameter breakdown."""
    print("SMAWM (paper: 1590; the parameter-count study: 1850, 2110)")
    for cfg in SMAWM_VARIANTS.values():
        print("  " + smawm.SMAWM(cfg).describe())
    print(f"\n{baselines.param_table()}  (the paper's 2434: tools/param_readings.py tries its readings)\n")
    hidden = ppo.PPOConfig().hidden
    net = ppo.ActorCritic(15, hidden)
    print(f"PPO actor-critic on 15 features, hidden {hidden}: {net.P.flat.size} parameters "
          f"(actor {net.P.size('actor')}, critic {net.P.size('critic')})")
    return 0


def cmd_aggregate(args):
    try:
        print(aggregate(args.out or default_out(args.physics, args.quick)))
    except ValueError as e:                 # SweepMismatch among them
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def run_experiment(args):
    """The sweep: datasets, then this shard's runs, then the table and figures of the finished ones."""
    out = args.out or default_out(args.physics, args.quick)
    budget = in_world(QUICK if args.quick else FULL, args.physics)
    seeds = args.seeds or ([0, 1] if args.quick else list(range(10)))
    sweep = dict(kind="sweep", budget=budget["name"], physics=args.physics, seeds=seeds, settings=list(SETTINGS))
    code = prepare_folder(out, sweep, args.fresh, lambda: clear_sweep(out))
    if code:
        return code
    t_start = time.perf_counter()
    print(f"[sweep] {budget['name']} budget, {args.physics} physics ({PHYSICS_SOURCES[args.physics]}); "
          f"results in {out}/", flush=True)
    needed = [(s, budget["n_episodes"], DATA_SEEDS[s]) for s in SETTINGS] + \
        [("expert", budget["heldout_episodes"], HELDOUT_SEED)]
    for n, (setting, n_ep, seed) in enumerate(needed, 1):      # generated once, verified on every load
        t0 = time.perf_counter()
        get_dataset(out, setting, n_ep, seed, args.physics)
        print(f"[datasets] {n}/{len(needed)} {setting} {n_ep}x{envs.BENCH_STEPS} (seed {seed}) "
              f"ready in {fmt_time(time.perf_counter() - t0)}", flush=True)
    runs = plan_runs(SETTINGS, seeds, budget)
    i, n = args.shard
    done, failures = run_sweep(runs[i::n], out, args.workers)
    t_runs, code = time.perf_counter() - t_start, 0
    try:
        print(aggregate(out, runs))
    except Exception as e:                  # reported, and the failed runs below are not hidden by it
        print(f"error: aggregate failed: {type(e).__name__}: {e}", file=sys.stderr)
        code = 1
    peak_mb = max(resource.getrusage(who).ru_maxrss for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    print(f"\nwall time {fmt_time(time.perf_counter() - t_start)} (runs {fmt_time(t_runs)}); "
          f"peak memory of one process {peak_mb / 1024:.0f} MB; results in {out}/")
    return max(code, report_failures(failures))


COMMANDS = {None: (run_experiment, ("quick", "seeds", "fresh", "shard", "out", "physics")),
            "params": (cmd_params, ()), "aggregate": (cmd_aggregate, ("quick", "out", "physics"))}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add = parser.add_argument
    add("command", nargs="?", choices=[c for c in COMMANDS if c], help="params: every model's parameter "
        "breakdown; aggregate: the table and figures from the result files in --out (default: run the sweep)")
    add("--quick", action="store_true", help="a small end-to-end smoke run of every stage (2 seeds, small budgets)")
    add("--seeds", type=parse_seeds, default=None,
        help="how many seeds (10 -> 0..9); default 10, or 2 with --quick")
    add("--workers", type=positive_int, default=os.cpu_count() or 1,
        help="worker processes, each with one BLAS thread (default: all cores)")
    add("--physics", choices=envs.PHYSICS, default=envs.DEFAULT_PHYSICS,
        help="'paper' (PettingZoo <= 1.22, the paper's world; default) or 'mpe2' (PettingZoo >= 1.23, MPE2)")
    add("--out", default=None, help="results folder (default: results/PHYSICS, or results/quick/PHYSICS)")
    add("--fresh", action="store_true", help="delete the sweep's results first (OUT/studies is kept)")
    add("--shard", type=parse_shard, default=(0, 1),
        help="i/n: run only every n-th run of the sweep, starting at i (SLURM arrays)")
    args = parser.parse_args(argv)
    func, uses = COMMANDS[args.command]
    ignored = [f"--{k}" for k in ("quick", "seeds", "fresh", "shard", "out", "physics")
               if k not in uses and getattr(args, k) != parser.get_default(k)]
    if ignored:          # a sweep's options before a command that does not use them: refused, not dropped
        parser.error(f"{' '.join(ignored)} has no effect on '{args.command}'; leave it out")
    return func(args)


if __name__ == "__main__":
    sys.exit(main())
