"""tools/compare_sb3.py -- dev only: Stable-Baselines3's PPO and ppo.py's on the same benchmark,
timed in one run (env-steps per second of training, raw observations, the paper's world).

    python tools/compare_sb3.py [steps]          # default 16384 steps for SB3

SB3 runs with its defaults (MlpPolicy 64x64, n_steps 2048, batch 64, 10 epochs) on one world
wrapped as a gymnasium env, as the paper's PPO does; ppo.py runs with its own defaults (128
worlds x 64 steps). Prints a note and exits 0 when stable-baselines3 is not installed:
the project never needs it and nothing imports this file.
"""
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir))


def gym_benchmark(gym, envs):
    """envs.Benchmark with one world as a gymnasium env (auto-reset inside: done ends the episode)."""
    class Bench(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (envs.Benchmark.obs_dim,), np.float32)
        action_space = gym.spaces.Discrete(envs.N_ACTIONS)

        def __init__(self):
            self.bench = envs.Benchmark(num_envs=1)

        def reset(self, seed=None, options=None):
            return self.bench.reset(0 if seed is None else seed)[0].astype(np.float32), {}

        def step(self, action):
            obs, r, done, info = self.bench.step(np.array([action]))
            final = info["final_obs"][0] if done[0] else obs[0]
            return final.astype(np.float32), float(r[0]), False, bool(done[0]), {}
    return Bench()


def main():
    try:
        import gymnasium as gym
        import torch
        import stable_baselines3
        from stable_baselines3 import PPO
    except ImportError:
        print("compare_sb3: stable-baselines3 is not installed; nothing to compare (skipped)")
        return 0
    import envs
    import ppo
    steps = int(sys.argv[1]) if len(sys.argv) > 1 else 16_384
    torch.set_num_threads(1)
    model = PPO("MlpPolicy", gym_benchmark(gym, envs), seed=0, verbose=0, device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    sb3 = steps / (time.perf_counter() - t0)
    cfg = ppo.PPOConfig(total_steps=131_072)
    t0 = time.perf_counter()
    ppo.train(envs.Benchmark(num_envs=cfg.num_envs), ppo.RawFeatures(envs.Benchmark.obs_dim), cfg, seed=0,
              verbose=False, run_name="sb3-anchor")
    ours = cfg.num_updates * cfg.batch_size / (time.perf_counter() - t0)
    print(f"SB3 {stable_baselines3.__version__} PPO (torch {torch.__version__}, 1 thread): {sb3:,.0f} env-steps/s")
    print(f"ppo.py: {ours:,.0f} env-steps/s = {ours / sb3:.1f}x SB3, in the same run")
    return 0


if __name__ == "__main__":
    sys.exit(main())
