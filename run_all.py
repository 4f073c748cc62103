"""The SMAWM experiment from end to end, and its speed benchmarks.

    python run_all.py              # the full experiment (placeholder: not built yet)
    python run_all.py bench        # every registered speed benchmark
    python run_all.py bench envs   # only the named ones

A benchmark is a function returning rows (label, value, unit) or
(label, value, unit, note); register it in BENCHES under a short name.
"""
import argparse
import sys
import time

import numpy as np

import envs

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


BENCHES = {"envs": bench_envs}


def print_rows(name, rows):
    print(f"== {name}")
    for row in rows:
        label, value, unit = row[:3]
        note = row[3] if len(row) > 3 else ""
        number = f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3f}"
        print(f"  {label:44s} {number:>14s} {unit:12s} {note}")


def warm_up_allocator():
    """Free one large array, as any real run (datasets, training buffers) soon does.

    glibc serves blocks above a threshold (128 KiB at first) with fresh mmap'ed pages,
    paying page faults on every use; freeing a large mmap'ed block raises the threshold
    to its size. Until then, batched steps (B=1024) whose temporaries are a few hundred
    KiB each run about 2x slower. We measure the steady state.
    """
    block = np.ones(2_000_000)   # 16 MB, below glibc's 32 MB cap for the dynamic threshold
    del block


def cmd_bench(args):
    names = args.names or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        print(f"unknown benchmark(s) {unknown}; registered: {list(BENCHES)}", file=sys.stderr)
        return 2
    warm_up_allocator()
    for name in names:
        print_rows(name, BENCHES[name]())
    return 0


def run_experiment(args):
    """Placeholder for the full experiment (datasets -> world models -> PPO -> evaluation)."""
    print("The full experiment is not built yet; `python run_all.py bench` runs the benchmarks.")
    return 0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command")
    bench = sub.add_parser("bench", help="speed benchmarks")
    bench.add_argument("names", nargs="*", help=f"benchmarks to run (default: all of {list(BENCHES)})")
    bench.set_defaults(func=cmd_bench)
    args = parser.parse_args(argv)
    if args.command is None:
        return run_experiment(args)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
