"""Every speed figure of the project, one section per module: python -m extensions bench [envs|smawm|...|mpc].

Each section returns rows {"what", "value", "unit", "note"}; timings take the best of a few repeats, the least
noisy estimate on a shared machine. The MPE2 and PyTorch anchors were recorded on a 2-core machine.
"""
import ast
import ctypes
import glob
import os
import subprocess
import sys
import time

import numpy as np

import baselines
import envs
import ppo
import smawm
from extensions import mpc, planner


def _timings(fn, repeats):
    """The seconds of each of `repeats` calls of fn(), (repeats,)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return np.array(times)


def best_time(fn, repeats=5, warmup=0.2):
    """The shortest of `repeats` timings of fn() in seconds, after at least `warmup` seconds of untimed
    runs (a process's first large steps run slower while the memory allocator settles)."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < warmup:
        fn()
    return float(_timings(fn, repeats).min())


def _each(step, inputs):
    def run():
        for x in inputs:
            step(x)
    return run


def _row(what, value, unit, note=""):
    return {"what": what, "value": value, "unit": unit, "note": note}


# --- envs: the raw environments, the Benchmark, the datasets ---

MPE2_STEPS_PER_S = {"simple_adversary": 5_000, "simple_tag": 2_500}   # MPE2's parallel_env, one world
TARGET_SPEEDUP = {1: 2, 1024: 500}                                      # ours / MPE2's, by number of worlds


def env_steps_per_second(scenario, num_envs, interface="joint", repeats=5, episode=None):
    """Worlds x steps per second of the raw environment with uniform random actions: a short burst without
    resets, or (episode=T) two episodes of T steps, each begun by a reset."""
    n_steps = 2 * episode if episode else 400 if num_envs == 1 else 40
    env = envs.make(scenario, num_envs=num_envs, max_steps=10 ** 9)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, env.n_actions, (n_steps, num_envs, env.n_agents))
    step, reset = (env.step_joint, env.reset_joint) if interface == "joint" else (env.step, env.reset)
    if interface != "joint":
        actions = [{name: a[:, i] for i, name in enumerate(env.agents)} for a in actions]

    def run():
        for t, a in enumerate(actions):
            if episode and t % episode == 0:
                reset(seed=t)
            step(a)
    return num_envs * n_steps / best_time(run, repeats)


def bench_envs():
    rows = []
    for scenario in ("simple_adversary", "simple_tag"):
        for num_envs, speedup in TARGET_SPEEDUP.items():
            target = speedup * MPE2_STEPS_PER_S[scenario]
            for interface in ("joint", "dict"):
                sps = env_steps_per_second(scenario, num_envs, interface)
                ratio = sps / MPE2_STEPS_PER_S[scenario]
                shown = f"{ratio:.1f}" if ratio < 10 else f"{ratio:,.0f}"
                rows.append(_row(f"{scenario} B={num_envs} {interface}", sps, "env-steps/s",
                                 f"{shown}x MPE2 (target {speedup}x = {target:,}): "
                                 f"{'ok' if sps >= target else 'BELOW TARGET'}"))
    for num_envs in (1, 1024):                                          # experts included, auto-reset
        bench = envs.Benchmark(num_envs=num_envs)
        bench.reset(seed=0)
        actions = np.random.default_rng(0).integers(0, 5, (100 if num_envs > 1 else 300, num_envs))
        rows.append(_row(f"Benchmark B={num_envs} (experts + learner)",
                         actions.size / best_time(_each(bench.step, actions), 3), "steps/s"))
    datasets = [("simple_adversary", s) for s in envs.DATASET_SETTINGS] + [("simple_tag", "random")]
    for scenario, setting in datasets:
        seconds = best_time(lambda: envs.make_dataset(setting, 1000, 100, seed=0, scenario=scenario), 1)
        rows.append(_row(f"dataset {scenario}/{setting} 1000x100", seconds, "s",
                         "ok" if seconds < 2.0 else "BELOW TARGET (< 2 s)"))
    return rows


# --- smawm: training throughput, in a fresh Python per BLAS thread count ---

BENCH_BATCH = 1024
TORCH_EAGER_SAMPLES_PER_S = 140_000    # the same model in PyTorch 2.13 eager, CPU, 2 threads


def train_step_rate(batch=BENCH_BATCH, steps=50, repeats=7, seed=0):
    """SMAWM training throughput, forward + backward + Adam on one float32 batch.
    -> (best, median) samples per second over `repeats` timings of `steps` steps."""
    smawm.keep_freed_memory()               # as train_smawm does
    cfg = smawm.SMAWMConfig()
    model = smawm.SMAWM(cfg, seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, cfg.n_actions, (batch, cfg.n_agents))
    data = smawm.Batches(rng.uniform(-2, 2, (cfg.obs_dim, batch)), model._action_columns(actions),
                         rng.uniform(-2, 2, (cfg.obs_dim, batch)), np.float32)
    obs, a, next_obs = data.get(np.arange(batch))
    opt = smawm.Adam(model.P, lr=1e-3)

    def run():
        for _ in range(steps):
            model._loss(obs, a, next_obs)
            opt.step()
    times = _timings(run, repeats + 1)[1:] / steps                   # the first round warms up
    return batch / times.min(), batch / np.median(times)


def train_time(n_episodes=1000, n_steps=100, seed=0):
    """Wall seconds to train one SMAWM with the default TrainConfig on n_episodes x n_steps
    transitions (a synthetic random walk: the timing does not depend on the values)."""
    rng = np.random.default_rng(seed)
    obs = np.cumsum(rng.normal(0, 0.05, (n_episodes, n_steps + 1, 10)), axis=1).astype(np.float32)
    data = {"obs": obs[:, :-1], "next_obs": obs[:, 1:],
            "actions": rng.integers(0, smawm.N_ACTIONS, (n_episodes, n_steps, 3))}
    t0 = time.perf_counter()
    smawm.train_smawm(data, verbose=False)
    return time.perf_counter() - t0


def _in_fresh_python(expr, blas_threads):
    """`expr` (with this module imported as bench) evaluated in a fresh Python whose BLAS uses
    `blas_threads` threads: the thread count is fixed when NumPy loads."""
    n = str(blas_threads)
    env = dict(os.environ, OPENBLAS_NUM_THREADS=n, OMP_NUM_THREADS=n, MKL_NUM_THREADS=n)
    code = f"from extensions import bench; print(repr({expr}))"
    out = subprocess.run([sys.executable, "-c", code], env=env,
                         capture_output=True, text=True, check=True,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))), timeout=600)
    return ast.literal_eval(out.stdout.strip().splitlines()[-1])


def bench_smawm():
    target = 2 * TORCH_EAGER_SAMPLES_PER_S
    rows = []
    for threads in sorted({os.cpu_count() or 1, 1}, reverse=True):
        best, median = _in_fresh_python("tuple(float(x) for x in bench.train_step_rate())", threads)
        rows.append(_row(f"SMAWM training samples/s, batch {BENCH_BATCH}, {threads} BLAS thread(s)",
                         best, "samples/s",
                         f"float32, forward+backward+Adam, best of 7 (median {median:,.0f}); target >= "
                         f"{target:,} = 2x PyTorch eager CPU ({TORCH_EAGER_SAMPLES_PER_S:,}/s, 2 threads)"))
    tcfg = smawm.TrainConfig()
    rows.append(_row("SMAWM default training, 1000 x 100 transitions, 1 core",
                     _in_fresh_python("bench.train_time()", 1), "s",
                     f"{tcfg.epochs} epochs, batch {tcfg.batch_size}, with per-epoch validation; "
                     "target ~5 s"))
    return rows


# --- baselines: the VAE, the MDRNN and the online features ---

def _rate(step, per_call, seconds):
    """Calls of step(n) for `seconds` (n: the items so far), as items per second (per_call items a call)."""
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step(n)
        n += per_call
    return n / (time.perf_counter() - t0)


def bench_baselines(n_episodes=200, seconds=1.0):
    bl = baselines
    rng = np.random.default_rng(0)
    X = rng.standard_normal((n_episodes * 100, bl.OBS_DIM)).astype(np.float32)
    actions = rng.integers(0, bl.N_ACTIONS, (n_episodes, 100, bl.N_AGENTS))
    vae_cfg, m_cfg = bl.VAEConfig(), bl.MDRNNConfig()
    P, bs = bl.init_vae(vae_cfg, rng), bl.VAE_TRAIN.batch_size
    opt = smawm.Adam(P)

    def vae_step(n):
        batch = X[(n % (len(X) // bs)) * bs:][:bs]
        bl.vae_loss(P, batch, rng.standard_normal((bs, vae_cfg.latent_dim)).astype(np.float32), vae_cfg)
        opt.step()
    vae_rate = _rate(vae_step, bs, seconds)

    z = rng.standard_normal((n_episodes, 100, m_cfg.latent_dim)).astype(np.float32)
    Pm, mbs, W = bl.init_mdrnn(m_cfg, rng), bl.MDRNN_TRAIN.batch_size, m_cfg.window
    opt_m = smawm.Adam(Pm)

    def mdrnn_step(n):
        ep = rng.integers(0, n_episodes, mbs)
        bl.mdrnn_loss(Pm, z[ep, :W], actions[ep, :W], z[ep, 1:W + 1], m_cfg)
        smawm.clip_grad_norm(Pm, 1.0)
        opt_m.step()
    mdrnn_rate = _rate(mdrnn_step, mbs * W, seconds)

    B = 64
    fx = bl.WorldModel(bl.VAE(vae_cfg, P), bl.MDRNN(m_cfg, Pm)).feature_extractor(B)

    def feature_step(n):
        fx(X[:B])
        fx.observe(actions[:B, 0])
    return [_row("WM VAE training", vae_rate, "samples/s",
                 f"batch {bs} observations, float32, forward+backward+Adam"),
            _row("WM MDRNN training", mdrnn_rate, "samples/s",
                 f"batch {mbs} episodes x window {W} steps, MSE loss, float32, BPTT+Adam; "
                 f"a sample is one time step of one episode"),
            _row("WM online features", _rate(feature_step, B, seconds), "world-steps/s",
                 f"{B} worlds: encode + [z, h] + one LSTM step per call")]


# --- ppo: training throughput on raw observations and on SMAWM features ---

def _blas_threads():
    """How many threads NumPy's OpenBLAS uses, if it can be asked; else the env vars."""
    libs = os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "*openblas*")
    try:
        for lib in glob.glob(libs):
            lib = ctypes.CDLL(lib)
            for name in ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads64_",
                         "openblas_get_num_threads"):
                if hasattr(lib, name):
                    return f"OpenBLAS threads {getattr(lib, name)()}"
    except OSError:
        pass
    env = {k: os.environ[k] for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS") if k in os.environ}
    return f"BLAS threads {env or 'library default'}"


def bench_ppo(total_steps=131_072, repeats=2):
    cfg = ppo.PPOConfig(total_steps=total_steps)
    note = (f"best of {repeats} x {cfg.num_updates} updates of {cfg.num_envs} worlds x {cfg.rollout_len} "
            f"steps, {cfg.epochs} epochs x {cfg.minibatches} minibatches, hidden {cfg.hidden}; "
            f"{os.cpu_count()} cores, {_blas_threads()}")
    extractors = [(ppo.RawFeatures(envs.Benchmark.obs_dim), "raw observations (10)"),       # untrained:
                  (smawm.SMAWM(seed=0).feature_extractor(), "SMAWM encoder features (15)")]  # cost only
    rows = []
    for fx, label in extractors:
        seconds = best_time(lambda: ppo.train(envs.Benchmark(num_envs=cfg.num_envs), fx, cfg, seed=0,
                                              verbose=False, run_name="bench"), repeats, warmup=0)
        rows.append(_row(f"PPO training, {label}", cfg.num_updates * cfg.batch_size / seconds, "env-steps/s",
                         note))
    return rows


# --- mpc: planning time per benchmark step ---

def planning_time(model, cfg=mpc.MPCConfig(), n_worlds=100, n_steps=10, seed=0, physics=envs.DEFAULT_PHYSICS):
    """Milliseconds per benchmark step (all n_worlds planned) of MPC with a model."""
    bench = envs.Benchmark(num_envs=n_worlds, physics=physics)
    obs = bench.reset(seed)
    ctrl = mpc.MPC(model, cfg)
    ctrl.act(obs, bench)                                                 # warm-up: allocations
    t0 = time.perf_counter()
    for _ in range(n_steps):
        obs, _, _, _ = bench.step(ctrl.act(obs, bench))
    return 1000 * (time.perf_counter() - t0) / n_steps


def planner_model():
    """The planning study's planner, untrained: its SMAWM with the opponent head."""
    from extensions.planning import PLANNER, planner_config
    opponent = mpc.Head(10, "ce", n_groups=2, hidden=PLANNER["opponent_hidden"], others=[0, 2])
    return mpc.SMAWMModel(planner.PlannerSMAWM(planner_config(PLANNER), seed=0), opponent)


def bench_mpc():
    cfg = mpc.MPCConfig()
    rng, vcfg, mcfg = np.random.default_rng(0), baselines.VAEConfig(), baselines.MDRNNConfig()
    wm = baselines.WorldModel(baselines.VAE(vcfg, baselines.init_vae(vcfg, rng)),
                              baselines.MDRNN(mcfg, baselines.init_mdrnn(mcfg, rng)))
    paper_head = mpc.Head(10, "ce", n_groups=2, others=[0, 2])
    models = {"MPC-simulator": mpc.SimulatorModel(),         # untrained: the cost is the same for any weights
              "MPC-SMAWM (opponent head)": mpc.SMAWMModel(smawm.SMAWM(seed=0), paper_head),
              "MPC-SMAWM (others none)": mpc.SMAWMModel(smawm.SMAWM(seed=0)),
              "MPC-WM (others none)": mpc.WMModel(wm), "MPC-planner": planner_model()}
    rows = []
    for what, model in models.items():
        ms = planning_time(model, cfg)
        rows.append(_row(f"{what}: planning time per benchmark step", ms, "ms",
                         f"100 worlds, horizon {cfg.horizon}, {cfg.candidates} candidates, "
                         f"{cfg.iterations} iteration(s); a 100-step episode = {ms / 10:.1f} s"))
    return rows


BENCHES = {"envs": bench_envs, "smawm": bench_smawm, "baselines": bench_baselines, "ppo": bench_ppo,
           "mpc": bench_mpc}


def main(names=None):
    """Print the named sections (all by default); 2 for an unknown name."""
    names = names or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        print(f"unknown benchmark(s) {unknown}; registered: {list(BENCHES)}", file=sys.stderr)
        return 2
    smawm.keep_freed_memory()      # measure the steady state (see its docstring)
    for name in names:
        print(f"== {name}")
        for row in BENCHES[name]():
            value = row["value"]
            number = f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3f}"
            print(f"  {row['what']:44s} {number:>14s} {row['unit']:12s} {row['note']}")
    return 0


