"""dream.py -- learning in imagination: PPO inside a trained world model, and the Dyna loop around it.

    Dream      envs.Benchmark's interface inside a model (mpc's SMAWMModel, WMModel or SimulatorModel): reset
               starts from real observations, step runs the model on the learner's action and the opponent head's
    collect    real benchmark episodes with the current policy: the only real steps the loop takes
    train      the Dyna loop: collect -> update the model on all real data so far -> PPO in the Dream -> repeat

The policy reads observations (RawFeatures): decoded ones in the Dream, real ones in the benchmark.
"""
import time
from dataclasses import dataclass, replace

import numpy as np

import baselines
import envs
import ppo
import smawm
from extensions import mpc, planner
from smawm import _check

OBS_DIM = envs.Benchmark.obs_dim


# --- The environment inside a model ---
class Dream:
    """A batched environment with envs.Benchmark's interface (reset(seed) -> obs (B, 10); step(action (B,)) -> obs,
    reward, done, info with "joint_action" and, at the cut, "final_obs"), so ppo.train runs on it unchanged. Every
    `horizon` steps all worlds are cut, a time limit PPO bootstraps through, and start again from rows of `starts`
    (a dict of arrays (N, ...): model.start's arguments), at random, or in order if not `shuffle` (a row a world)."""
    obs_dim, n_actions = OBS_DIM, envs.N_ACTIONS

    def __init__(self, model, starts, num_envs, horizon=15, seed=0, shuffle=True):
        _check(isinstance(starts, dict) and starts, "starts", "expected a dict of arrays (N, ...)")
        n = {len(v) for v in starts.values()}
        _check(len(n) == 1, "starts", f"the arrays have different lengths {sorted(n)}")
        _check(isinstance(horizon, int) and horizon >= 1, "horizon", f"expected an int >= 1, got {horizon!r}")
        self.n_starts = n.pop()
        _check(shuffle or self.n_starts == num_envs, "shuffle",
               f"starting in order needs one row per world: {self.n_starts} rows, {num_envs} worlds")
        self.model, self.starts, self.num_envs, self.horizon = model, starts, num_envs, horizon
        self.shuffle, self.rng = shuffle, np.random.default_rng([seed, 29])

    def reset(self, seed=None):
        if seed is not None:
            self.rng = np.random.default_rng([seed, 29])
        rows = self.rng.integers(0, self.n_starts, self.num_envs) if self.shuffle else slice(None)
        self.state, obs = self.model.start(**{k: v[rows] for k, v in self.starts.items()})
        self.t = 0
        return np.asarray(obs, np.float32)

    def step(self, action):
        action = envs._check_actions(action, (self.num_envs,), "action")
        self.state, obs, joint, reward = self.model.step(self.state, action)
        self.t += 1
        obs, info = np.asarray(obs, np.float32), {"joint_action": joint}
        done = np.full(self.num_envs, self.t >= self.horizon)
        if done[0]:
            info["final_obs"] = obs
            obs = self.reset()
        return obs, np.asarray(reward, np.float64), done, info


def starts_from(data):
    """Episode-major real data (obs, actions (E, T, .)) -> Dream starts for a learned model: every o_t
    with its o_{t-1} and joint a_{t-1} (a first step: o_{-1} = o_0 and "none", as the encoder defines)."""
    obs, actions, _ = smawm.dataset_arrays(data)
    prev_obs, prev_actions = planner.previous_step(obs, actions)
    flat = lambda x: x.reshape(-1, x.shape[-1])
    return {"obs": flat(obs).astype(np.float32), "prev_obs": flat(prev_obs).astype(np.float32),
            "prev_actions": flat(prev_actions).astype(np.int64)}


# --- Real episodes ---
def collect(policy, n_episodes, seed, physics, eps=0.0, counter=None):
    """n_episodes real benchmark episodes (one world each) with the policy's sampled actions, each replaced
    by a uniform one with probability eps. -> the data {obs, actions, next_obs (E, T, .), rewards (E, T)}
    and the episode returns (E,); counter["real_steps"] grows by every step taken."""
    bench = envs.Benchmark(num_envs=n_episodes, physics=physics)
    rng = np.random.default_rng([seed, 31])
    obs = bench.reset(seed)
    E, T, K = n_episodes, bench.max_steps, bench.env.n_agents
    data = {"obs": np.zeros((E, T, OBS_DIM), np.float32), "actions": np.zeros((E, T, K), np.int64),
            "next_obs": np.zeros((E, T, OBS_DIM), np.float32), "rewards": np.zeros((E, T))}
    for t in range(T):
        a = envs.epsilon_random(policy.act(obs, rng)[0], rng, eps)
        data["obs"][:, t] = obs
        obs, data["rewards"][:, t], _, info = bench.step(a)
        if counter is not None:
            counter["real_steps"] += E
        data["actions"][:, t] = info["joint_action"]
        data["next_obs"][:, t] = info.get("final_obs", obs)          # the last step's, before the reset
    return data, data["rewards"].sum(1)


# --- The Dyna loop ---
COLLECT_SEED_BASE = 500_000   # iteration i of seed s collects the episodes reset(500_000 + 1000 s + i)


@dataclass(frozen=True)
class DynaConfig:
    """The Dyna loop: real_steps counts every real step, the first episodes included; each iteration collects
    `episodes` (the first `first_episodes`), updates the model on all real data so far (SMAWM warm-started,
    `epochs`; the first fit `first_epochs`; the WM retrained from scratch), fits the opponent head (and a reward
    head if reward == "learned"), trains the policy for dream_steps imagined steps of horizon-step episodes, and
    measures it on gap_episodes real and imagined episodes."""
    model: str = "smawm"                # "smawm" or "wm"
    real_steps: int = 50_000
    first_episodes: int = 100
    episodes: int = 100
    explore_eps: float = 0.1            # uniform actions mixed into the collecting policy
    horizon: int = 15
    dream_steps: int = 50_000
    reward: str = "obs"                 # "obs": obs_reward of the decoded step; "learned": fit_reward's
    first_epochs: int = 15
    epochs: int = 3
    head_epochs: int = 10
    gap_episodes: int = 100
    ppo_cfg: ppo.PPOConfig = ppo.PPOConfig(num_envs=256, rollout_len=30, total_steps=50_000)

    def __post_init__(self):
        if isinstance(self.ppo_cfg, dict):                                 # as it comes back from JSON
            object.__setattr__(self, "ppo_cfg", ppo.PPOConfig(**self.ppo_cfg))
        _check(self.model in ("smawm", "wm"), "DynaConfig.model", f"'smawm' or 'wm', got {self.model!r}")
        _check(self.reward in ("obs", "learned") and (self.reward == "obs" or self.model == "smawm"),
               "DynaConfig.reward", f"'obs', or 'learned' with SMAWM; got {self.reward!r} with {self.model!r}")
        for name in ("real_steps", "first_episodes", "episodes", "horizon", "dream_steps", "first_epochs",
                     "epochs", "head_epochs", "gap_episodes"):
            v = getattr(self, name)
            _check(isinstance(v, int) and v >= 1, f"DynaConfig.{name}", f"expected an int >= 1, got {v!r}")
        _check(self.first_episodes * envs.BENCH_STEPS <= self.real_steps, "DynaConfig.first_episodes",
               f"{self.first_episodes} episodes are more than real_steps = {self.real_steps}")
        _check(0 <= self.explore_eps <= 1, "DynaConfig.explore_eps", f"must be in [0, 1]: {self.explore_eps}")

    @property
    def n_iterations(self):
        left = self.real_steps // envs.BENCH_STEPS - self.first_episodes
        return 1 + -(-left // self.episodes)


@dataclass(frozen=True)
class Models:
    """What the loop's world model is built from: SMAWM's config and training, or the WM's four."""
    smawm_cfg: planner.PlannerConfig = planner.PlannerConfig()
    smawm_train: smawm.TrainConfig = smawm.TrainConfig()
    vae_cfg: baselines.VAEConfig = baselines.VAEConfig()
    mdrnn_cfg: baselines.MDRNNConfig = baselines.MDRNNConfig()
    vae_train: smawm.TrainConfig = baselines.VAE_TRAIN
    mdrnn_train: smawm.TrainConfig = baselines.MDRNN_TRAIN


def update_model(model, data, cfg, models, seed, first):
    """The world model on all real data so far -> (model, its validation loss)."""
    if cfg.model == "wm":
        wm, hist = baselines.train_world_model(data, models.vae_cfg, models.mdrnn_cfg, models.vae_train,
                                               models.mdrnn_train, seed=seed, verbose=False)
        return wm, min(hist["mdrnn"]["val_loss"])
    tcfg = replace(models.smawm_train, epochs=cfg.first_epochs if first else cfg.epochs, seed=seed)
    model = planner.PlannerSMAWM(models.smawm_cfg, seed=seed) if first else model
    model, hist = smawm.fit(model, data, tcfg, verbose=False)
    return model, min(hist["val_loss"])


def dream_model(model, data, cfg, seed):
    """The model as mpc's stepper, with an opponent head (and a reward head) fitted on the real data."""
    head_train = replace(mpc.HEAD_TRAIN, epochs=cfg.head_epochs, seed=seed)
    others = mpc.fit_opponent(data, head_train, seed=seed)
    if cfg.model == "wm":
        return mpc.WMModel(model, others)
    reward = mpc.fit_reward(data, head_train, seed=seed) if cfg.reward == "learned" else None
    return mpc.SMAWMModel(model, others, reward=reward)


def real_and_imagined(policy, stepper, n, seed, physics):
    """The policy's mean return in n held-out real episodes and in the model from their first observations,
    the same length: the gap shows a policy that exploits the model's errors."""
    first = envs.Benchmark(n, physics=physics).reset(seed)
    starts = {"obs": first, "prev_obs": first, "prev_actions": np.zeros((n, 3), np.int64)}
    world = Dream(stepper, starts, n, horizon=envs.BENCH_STEPS, shuffle=False)
    imagined = ppo.evaluate(policy, world, ppo.RawFeatures(OBS_DIM), n, seed)["mean"]
    return ppo.held_out_return(policy, n, seed, physics), imagined


HISTORY_COLS = ("real_steps", "collected_return", "val_loss", "real_return", "imagined_return",
                "time_collect", "time_model", "time_dream", "time")


def train(cfg=DynaConfig(), models=Models(), seed=0, physics=envs.DEFAULT_PHYSICS, verbose=True, run_name="dyna"):
    """The Dyna loop (see DynaConfig) -> (policy, history: HISTORY_COLS, one entry per iteration)"""
    _check(isinstance(cfg, DynaConfig), "cfg", f"expected a DynaConfig, got {type(cfg).__name__}")
    policy = ppo.ActorCritic(OBS_DIM, cfg.ppo_cfg.hidden, rng=np.random.default_rng([seed, 37]))
    counter, data, model, history = {"real_steps": 0}, None, None, {k: [] for k in HISTORY_COLS}
    t0, n_it = time.perf_counter(), cfg.n_iterations
    for it in range(n_it):
        t = time.perf_counter()
        n_ep = min(cfg.first_episodes if it == 0 else cfg.episodes,
                   (cfg.real_steps - counter["real_steps"]) // envs.BENCH_STEPS)
        new, returns = collect(policy, n_ep, COLLECT_SEED_BASE + 1000 * seed + it, physics, cfg.explore_eps, counter)
        data = new if data is None else {k: np.concatenate([data[k], new[k]]) for k in new}    # all real data so far
        t_collect, t = time.perf_counter() - t, time.perf_counter()
        model, val_loss = update_model(model, data, cfg, models, seed, first=it == 0)
        stepper = dream_model(model, data, cfg, seed)
        t_model, t = time.perf_counter() - t, time.perf_counter()
        world = Dream(stepper, starts_from(data), cfg.ppo_cfg.num_envs, cfg.horizon, seed=1000 * seed + it)
        agent = replace(cfg.ppo_cfg, total_steps=cfg.dream_steps)
        policy, _ = ppo.train(world, ppo.RawFeatures(OBS_DIM), agent, 1000 * seed + it, False, policy=policy)
        t_dream = time.perf_counter() - t
        real, imagined = real_and_imagined(policy, stepper, cfg.gap_episodes, ppo.CURVE_SEED_BASE + seed, physics)
        row = dict(real_steps=counter["real_steps"], collected_return=returns.mean(), val_loss=val_loss,
                   real_return=real, imagined_return=imagined, time_collect=t_collect, time_model=t_model,
                   time_dream=t_dream, time=time.perf_counter() - t0)
        for k in HISTORY_COLS:
            history[k].append(float(row[k]))
        if verbose:
            eta = row["time"] / (it + 1) * (n_it - it - 1)
            print(f"[{run_name}] iteration {it + 1}/{n_it}: real steps {row['real_steps']:,} | model val "
                  f"{val_loss:.5f} | real return {real:6.2f}, imagined {imagined:6.2f} | collected "
                  f"{row['collected_return']:6.2f} | {row['time']:.0f}s, ETA {eta:.0f}s", flush=True)
    return policy, history
