"""Speed figures, one section per module: python -m extensions bench [envs|smawm|mpc]. Each section returns rows
{"what", "value", "unit", "note"}; timings take the best of a few repeats, the least noisy estimate on a shared
machine. Ratios to MPE2, PyTorch and SB3 come from tools/compare_*.py, each anchor timed in the same run."""
import sys
import time

import numpy as np

import baselines
import envs
import smawm
from extensions import mpc, planner


def _timings(fn, repeats, warmup=0.2):
    """The seconds of each of `repeats` calls of fn() (repeats,), after at least `warmup` seconds of untimed runs
    (a process's first large steps run slower while the memory allocator settles)."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < warmup:
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return np.array(times)


def best_time(fn, repeats=5, warmup=0.2):
    """The shortest of `repeats` timings of fn() in seconds (see _timings)."""
    return float(_timings(fn, repeats, warmup).min())


def _row(what, value, unit, note=""):
    return {"what": what, "value": value, "unit": unit, "note": note}


# --- envs: the raw environments, the Benchmark, the datasets ---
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
        for num_envs in (1, 1024):
            for interface in ("joint", "dict"):
                rows.append(_row(f"{scenario} B={num_envs} {interface}", env_steps_per_second(scenario, num_envs,
                                 interface), "env-steps/s", "a short burst without resets"))
    for num_envs in (1, 1024):                                          # experts included, auto-reset
        bench = envs.Benchmark(num_envs=num_envs)
        bench.reset(seed=0)
        actions = np.random.default_rng(0).integers(0, 5, (100 if num_envs > 1 else 300, num_envs))
        seconds = best_time(lambda: [bench.step(a) for a in actions], 3)
        rows.append(_row(f"Benchmark B={num_envs} (experts + learner)", actions.size / seconds, "steps/s"))
    datasets = [("simple_adversary", s) for s in envs.DATASET_SETTINGS] + [("simple_tag", "random")]
    for scenario, setting in datasets:
        seconds = best_time(lambda: envs.make_dataset(setting, 1000, 100, seed=0, scenario=scenario), 1)
        rows.append(_row(f"dataset {scenario}/{setting} 1000x100", seconds, "s",
                         "ok" if seconds < 2.0 else "BELOW TARGET (< 2 s)"))
    return rows


# --- smawm: training throughput (BLAS threads as this process has them) ---
BENCH_BATCH = 1024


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
    times = _timings(run, repeats + 1, warmup=0)[1:] / steps        # the first round warms up
    return batch / times.min(), batch / np.median(times)


def bench_smawm():
    best, median = train_step_rate()
    return [_row(f"SMAWM training samples/s, batch {BENCH_BATCH}", best, "samples/s",
                 f"float32, forward+backward+Adam, best of 7 (median {median:,.0f})")]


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


def bench_mpc():
    """Every model untrained: the cost is the same for any weights."""
    from extensions.planning import PLANNER, planner_config
    rng, vcfg, mcfg = np.random.default_rng(0), baselines.VAEConfig(), baselines.MDRNNConfig()
    wm = baselines.WorldModel(baselines.VAE(vcfg, baselines.init_vae(vcfg, rng)),
                              baselines.MDRNN(mcfg, baselines.init_mdrnn(mcfg, rng)))
    head = lambda hidden=(64, 64): mpc.Head(10, "ce", n_groups=2, hidden=hidden, others=[0, 2])
    models = {"MPC-simulator": mpc.SimulatorModel(),
              "MPC-planner": mpc.SMAWMModel(planner.PlannerSMAWM(planner_config(PLANNER), seed=0),
                                            head(PLANNER["opponent_hidden"])),
              "MPC-SMAWM (opponent head)": mpc.SMAWMModel(smawm.SMAWM(seed=0), head()),
              "MPC-SMAWM (others none)": mpc.SMAWMModel(smawm.SMAWM(seed=0)), "MPC-WM (others none)": mpc.WMModel(wm)}
    cfg, rows = mpc.MPCConfig(), []
    for what, model in models.items():
        ms = planning_time(model, cfg)
        rows.append(_row(f"{what}: planning time per benchmark step", ms, "ms",
                         f"100 worlds, horizon {cfg.horizon}, {cfg.candidates} candidates, "
                         f"{cfg.iterations} iteration(s); a 100-step episode = {ms / 10:.1f} s"))
    return rows + [_row("MPC-planner / MPC-simulator, time per step", rows[1]["value"] / rows[0]["value"], "x")]


BENCHES = {"envs": bench_envs, "smawm": bench_smawm, "mpc": bench_mpc}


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
