"""tools/record_fixtures.py -- dev only: record the parity fixtures from the real packages.

    pip install mpe2                        # in a scratch venv: MPE2's world
    python tools/record_fixtures.py mpe2    # -> fixtures/mpe2_simple_adversary.npz, mpe2_simple_tag.npz
    pip install "pettingzoo[mpe]==1.22.3"   # in another: the paper's world
    python tools/record_fixtures.py pettingzoo   # -> fixtures/pz122_*.npz

Each file holds 8 episodes x 100 steps of uniformly random actions: the initial positions
(pos0, world order), the goal landmark (-1 where the scenario has none), the joint actions,
every agent's observation before the first step and after each step (concatenated in world
order), the rewards, the agent names and observation sizes, and the package it came from.
test_envs.py replays them through envs.py in the matching physics. Prints a note and exits
0 when the package is not installed: the project never needs it.
"""
import importlib
import pkgutil
import re
import sys
from pathlib import Path

import numpy as np

EPISODES, STEPS = 8, 100
PACKAGES = {"mpe2": ("mpe2", "mpe2"), "pettingzoo": ("pettingzoo.mpe", "pz122")}  # source -> (module, file prefix)


def newest(package, scenario):
    """The newest version of a scenario the package holds: simple_tag_v4 over simple_tag_v3."""
    names = [m.name for m in pkgutil.iter_modules(package.__path__) if re.fullmatch(rf"{scenario}_v\d+", m.name)]
    return max(names, key=lambda n: int(n.rsplit("_v", 1)[1]))


def reset(env, seed):
    """PettingZoo 1.22 returns the observations alone; later versions (obs, infos)."""
    out = env.reset(seed=seed)
    return out[0] if isinstance(out, tuple) else out


def record(scenario_module, seed=7):
    """EPISODES episodes of uniformly random joint actions -> the fixture's arrays."""
    rng = np.random.default_rng(seed)
    arrays = {k: [] for k in ("pos0", "goal", "obs0", "actions", "obs", "rewards")}
    for ep in range(EPISODES):
        env = scenario_module.parallel_env(max_cycles=STEPS, continuous_actions=False)
        o = reset(env, 100 + ep)
        names = list(env.agents)
        world = env.unwrapped.world
        goal = getattr(world.agents[-1], "goal_a", None)          # simple_adversary's goal landmark
        arrays["pos0"].append([e.state.p_pos.copy() for e in world.entities])
        arrays["goal"].append(world.landmarks.index(goal) if goal is not None else -1)
        arrays["obs0"].append(np.concatenate([o[n] for n in names]))
        A, O, R = [], [], []
        for _ in range(STEPS):
            a = rng.integers(0, 5, len(names))
            o, r, *_ = env.step({n: int(x) for n, x in zip(names, a)})
            A.append(a)
            O.append(np.concatenate([o[n] for n in names]))
            R.append([r[n] for n in names])
        arrays["actions"].append(A), arrays["obs"].append(O), arrays["rewards"].append(R)
    data = {k: np.array(v) for k, v in arrays.items()}
    data["agents"] = np.array(names)
    data["obs_dims"] = np.array([len(o[n]) for n in names])
    return data


def main(source):
    module, prefix = PACKAGES[source]
    try:
        package = importlib.import_module(module)
        version = importlib.import_module(module.split(".")[0]).__version__
    except ImportError:
        print(f"record_fixtures: {module} is not installed; nothing to record (skipped)")
        return 0
    for scenario in ("simple_adversary", "simple_tag"):
        name = newest(package, scenario)
        data = record(importlib.import_module(f"{module}.{name}"))
        data["source"] = np.array(f"{module.split('.')[0]}=={version} {name}")
        path = Path(__file__).resolve().parent.parent / "fixtures" / f"{prefix}_{scenario}.npz"
        np.savez(path, **data)
        print(f"wrote {path}: obs {data['obs'].shape}, from {data['source']}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1] not in PACKAGES:
        sys.exit(f"usage: python tools/record_fixtures.py {'|'.join(PACKAGES)}")
    sys.exit(main(sys.argv[1]))
