"""tools/compare_mpe2.py -- dev only: envs.py's speed against MPE2's own, in one run.

    pip install mpe2                   # in a scratch venv with numpy
    python tools/compare_mpe2.py       # env-steps per second of both, and the ratio

MPE2 steps one world per environment object through its dict API; envs.py steps B
worlds at once. Both take uniformly random actions. Prints a note and exits 0 when mpe2
is not installed: the project never needs it.
"""
import importlib
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))   # the project's root
from extensions import bench  # noqa: E402  (after the path: the project's root)

SCENARIOS = {"simple_adversary": "simple_adversary_v3", "simple_tag": "simple_tag_v4"}


EPISODE = 100      # the benchmark's episode: both sides reset every 100 steps


def mpe2_steps_per_second(module, n_steps=2000, seed=0):
    """One MPE2 world, dict API, random actions, a reset every EPISODE steps."""
    env = module.parallel_env(max_cycles=10 ** 9, continuous_actions=False)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = [{a: int(x) for a, x in zip(env.agents, rng.integers(0, 5, len(env.agents)))}
               for _ in range(n_steps)]

    def run():
        for t, a in enumerate(actions):
            if t % EPISODE == 0:
                env.reset(seed=seed + t)
            env.step(a)
    return n_steps / bench.best_time(run, repeats=3)


def main():
    try:
        import mpe2  # noqa: F401
    except ImportError:
        print("compare_mpe2: mpe2 is not installed; nothing to compare (skipped)")
        return 0
    for scenario, name in SCENARIOS.items():
        theirs = mpe2_steps_per_second(importlib.import_module(f"mpe2.{name}"))
        for num_envs, episode, how in ((1, EPISODE, "resets every 100 steps"),
                                       (1024, EPISODE, "resets every 100 steps"),
                                       (1024, None, "a burst of 40 steps, no reset")):
            ours = bench.env_steps_per_second(scenario, num_envs, "dict", episode=episode)
            print(f"{scenario:17s} B={num_envs:<5d} dict API, {how:29s}: ours {ours:12,.0f} env-steps/s, "
                  f"MPE2 {theirs:8,.0f} (one world, resets every 100 steps): {ours / theirs:7,.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
