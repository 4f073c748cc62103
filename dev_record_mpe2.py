"""dev_record_mpe2.py -- record the simple_tag parity fixture from the MPE2 package itself.

A dev-only script (the project does not depend on mpe2): in a throwaway venv,
`pip install mpe2`, then `python dev_record_mpe2.py` writes fixtures/mpe2_simple_tag.npz:
8 episodes x 100 steps of uniformly random actions, with every agent's observation and
reward after each step. test_envs.py replays them through envs.py. (The
simple_adversary fixture came with the project, recorded the same way.)
"""
import sys
from pathlib import Path

import numpy as np

try:
    from mpe2 import simple_tag_v3
except ImportError:
    print("mpe2 is not installed; nothing to record (pip install mpe2 in a scratch venv)")
    sys.exit(0)

EPISODES, STEPS = 8, 100


def record(seed=7):
    rng = np.random.default_rng(seed)
    pos0, obs0, actions, obs, rewards = [], [], [], [], []
    for ep in range(EPISODES):
        env = simple_tag_v3.parallel_env(max_cycles=STEPS, continuous_actions=False)
        o, _ = env.reset(seed=100 + ep)
        names = list(env.agents)
        pos0.append([e.state.p_pos.copy() for e in env.unwrapped.world.entities])
        obs0.append(np.concatenate([o[n] for n in names]))
        A, O, R = [], [], []
        for _ in range(STEPS):
            a = rng.integers(0, 5, len(names))
            o, r, _, _, _ = env.step({n: int(x) for n, x in zip(names, a)})
            A.append(a)
            O.append(np.concatenate([o[n] for n in names]))
            R.append([r[n] for n in names])
        actions.append(A), obs.append(O), rewards.append(R)
    return dict(pos0=np.array(pos0), obs0=np.array(obs0), actions=np.array(actions), obs=np.array(obs),
                rewards=np.array(rewards), agents=np.array(names))


if __name__ == "__main__":
    data = record()
    path = Path(__file__).parent / "fixtures" / "mpe2_simple_tag.npz"
    np.savez(path, **data)
    touches = int((data["rewards"][:, :, 0] > 0).sum())
    print(f"wrote {path}: {data['obs'].shape}, {touches} steps with an adversary touching the good agent")
