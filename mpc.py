"""Model-predictive control for the benchmark's learner (the planning the paper left out).

Each step a model rolls C sequences of the learner's actions H steps ahead, scored with the benchmark
reward; the best one's first action is taken, then it re-plans (receding horizon). Random shooting draws
uniformly; CEM redraws from per-step categoricals refitted to the elite. All batched over worlds x candidates.
The controller USES any model with `returns(context, seqs)`; SMAWM's opponent model lives in smawm.py.
"""
from dataclasses import dataclass

import numpy as np

import baselines
import envs
import smawm

LEARNER_INDEX = envs.SimpleAdversary.agents.index(envs.LEARNER)     # 1: agent_0 in world order


def _check(ok, arg, msg):
    if not ok:
        raise ValueError(f"{arg}: {msg}")


def _check_int(value, arg, least):
    ok = isinstance(value, (int, np.integer)) and value >= least
    _check(ok, arg, f"expected an int >= {least}, got {value!r}")


# --- The benchmark reward from the learner's observation ---
# The good agents' reward is -min(|goal - p_0|, |goal - p_1|) + |goal - p_adv|; agent_0 sees
# [goal, lm0, lm1, adversary, agent_1] - self, so goal - self = o[0:2], goal - adversary = o[0:2] - o[6:8],
# goal - other = o[0:2] - o[8:10].

def obs_reward(obs):
    """The benchmark reward of the learner from its observation: (..., 10) -> (...)"""
    obs = np.asarray(obs)
    _check(obs.shape[-1] == 10, "obs", f"expected the learner's 10 values (..., 10), got {obs.shape}")
    goal_self = obs[..., 0:2]
    goal_other = goal_self - obs[..., 8:10]
    goal_adv = goal_self - obs[..., 6:8]
    norm = lambda v: np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2)
    return -np.minimum(norm(goal_self), norm(goal_other)) + norm(goal_adv)


# --- The controller ---

@dataclass(frozen=True)
class MPCConfig:
    """horizon H, candidates C per world, iterations (1 = random shooting, > 1 = CEM), elite_frac refitted on;
    smoothing: the uniform share mixed into the refitted categorical, so no action becomes impossible."""
    horizon: int = 12
    candidates: int = 32
    iterations: int = 3
    elite_frac: float = 0.125
    smoothing: float = 0.1
    seed: int = 0

    def __post_init__(self):
        for name in ("horizon", "candidates", "iterations"):
            _check_int(getattr(self, name), f"MPCConfig.{name}", 1)
        _check(0 < self.elite_frac <= 1, "MPCConfig.elite_frac", f"must be in (0, 1], got {self.elite_frac}")
        _check(0 <= self.smoothing <= 1, "MPCConfig.smoothing", f"must be in [0, 1], got {self.smoothing}")


def sample_sequences(probs, n, rng):
    """probs (W, H, 5) per-step categoricals -> n action sequences per world (W, n, H), inverse-CDF."""
    W, H, A = probs.shape
    u = rng.random((W, n, H, 1))
    cdf = np.cumsum(probs, -1)[:, None]                              # (W, 1, H, A)
    return np.minimum((cdf < u).sum(-1), A - 1)                      # (W, n, H)


class MPC:
    """act(obs, bench) -> the learner's actions (W,), from model.context(obs, bench) (what the model starts
    from) and model.returns(context, seqs (W, C, H)) -> predicted returns (W, C)."""

    def __init__(self, model, cfg=MPCConfig()):
        _check(isinstance(cfg, MPCConfig), "cfg", f"expected an MPCConfig, got {type(cfg).__name__}")
        self.model, self.cfg = model, cfg
        self.rng = np.random.default_rng([cfg.seed, 7])

    def plan(self, context, W):
        """-> (first actions (W,), best predicted returns (W,))"""
        cfg = self.cfg
        probs = np.full((W, cfg.horizon, envs.N_ACTIONS), 1.0 / envs.N_ACTIONS)
        n_elite = max(1, int(round(cfg.elite_frac * cfg.candidates)))
        best_ret = np.full(W, -np.inf)
        best_first = np.zeros(W, dtype=np.int64)
        rows = np.arange(W)
        for _ in range(cfg.iterations):
            seqs = sample_sequences(probs, cfg.candidates, self.rng)         # (W, C, H)
            ret = self.model.returns(context, seqs)                          # (W, C)
            top = ret.argmax(1)
            better = ret[rows, top] > best_ret
            best_ret = np.where(better, ret[rows, top], best_ret)
            best_first = np.where(better, seqs[rows, top, 0], best_first)
            if cfg.iterations > 1:                                            # CEM refit
                elite = np.argsort(-ret, axis=1)[:, :n_elite]                # (W, n_elite)
                e = seqs[rows[:, None], elite]                               # (W, n_elite, H)
                counts = (e[..., None] == np.arange(envs.N_ACTIONS)).mean(1)       # (W, H, 5)
                probs = (1 - cfg.smoothing) * counts + cfg.smoothing / envs.N_ACTIONS
        return best_first, best_ret

    def act(self, obs, bench):
        return self.plan(self.model.context(obs, bench), len(obs))[0]


# --- Models ---

class SimulatorModel:
    """The true simple_adversary (the upper bound): each world's state copied into C scratch worlds of the
    Benchmark's own physics (another would be a subtly wrong model); the others play eps-greedy experts."""

    def __init__(self, eps=envs.EPS, seed=0):
        self.eps = eps
        self.rng = np.random.default_rng([seed, 11])
        self.env = None

    def context(self, obs, bench):
        _check(isinstance(bench, envs.Benchmark), "bench",
               f"the simulator model needs the envs.Benchmark, got {type(bench).__name__}")
        return bench

    def returns(self, bench, seqs):
        W, C, H = seqs.shape
        if (self.env is None or self.env.num_envs != W * C or self.env.max_steps < H
                or self.env.physics != bench.physics):
            self.env = envs.make("simple_adversary", num_envs=W * C, max_steps=H, physics=bench.physics)
        env, src = self.env, bench.env
        env.set_state(np.repeat(src.p_pos, C, 0), np.repeat(src.p_vel, C, 0), np.repeat(src.goal, C))
        learner = seqs.reshape(W * C, H)
        total = np.zeros(W * C)
        for t in range(H):
            adv = envs.adversarial_expert(env.p_pos, self.rng, self.eps)
            other = envs.cooperative_expert(env.p_pos, 2, 1 - env.goal, self.rng, self.eps)
            _, rew, _ = env.step_joint(np.stack([adv, learner[:, t], other], 1))
            total += rew[:, LEARNER_INDEX]
        return total.reshape(W, C)


class SMAWMModel:
    """A trained SMAWM: s = enc(o_t), H latent steps with the candidate, the others' actions from the opponent
    model ("expected", "sample": an SMAWMOpponent) or "none"; obs_reward of each decoded step, summed."""

    def __init__(self, model, others="expected", seed=0):
        _check(isinstance(model, smawm.SMAWM), "model", f"expected an SMAWM, got {type(model).__name__}")
        _check(others in smawm.OTHERS_MODES, "others", f"expected one of {smawm.OTHERS_MODES}: {others!r}")
        _check(others == "none" or isinstance(model, smawm.SMAWMOpponent), f"others={others!r}",
               "needs an SMAWMOpponent (a model with an opponent head)")
        self.model, self.others = model, others
        self.rng = np.random.default_rng([seed, 13])

    def context(self, obs, bench=None):
        return self.model.encode(obs)                                   # (W, K*D)

    def _step(self, s, a):
        m = self.model
        if isinstance(m, smawm.SMAWMOpponent):
            return m.transition_learner(s, a, self.others, self.rng)
        joint = np.zeros((len(a), m.cfg.n_agents), np.int64)             # others: "none"
        joint[:, LEARNER_INDEX] = a
        return m.transition(s, joint)

    def returns(self, s0, seqs):
        W, C, H = seqs.shape
        s = np.repeat(s0, C, 0)                                          # (W*C, K*D)
        learner = seqs.reshape(W * C, H)
        total = np.zeros(W * C)
        for t in range(H):
            s = self._step(s, learner[:, t])
            total += obs_reward(self.model.decode(s).astype(np.float64))
        return total.reshape(W, C)


class WMModel:
    """The WM baseline: z = mu(o_t), h = c = 0 (as WorldModel.predict), H LSTM steps with the candidate and
    the others at "none" (no opponent model); obs_reward of each decoded mixture mean, summed."""

    def __init__(self, model):
        _check(isinstance(model, baselines.WorldModel), "model",
               f"expected a baselines.WorldModel, got {type(model).__name__}")
        self.model = model

    def context(self, obs, bench=None):
        return self.model.encode(obs)                                   # (W, L)

    def returns(self, z0, seqs):
        W, C, H = seqs.shape
        mdrnn = self.model.mdrnn
        z = np.repeat(z0, C, 0)                                          # (W*C, L)
        h = np.zeros((W * C, mdrnn.cfg.hidden), z.dtype)
        c = np.zeros_like(h)
        joint = np.zeros((W * C, mdrnn.cfg.n_agents), np.int64)         # others: "none"
        learner = seqs.reshape(W * C, H)
        total = np.zeros(W * C)
        for t in range(H):
            joint[:, LEARNER_INDEX] = learner[:, t]
            h, c = mdrnn.step(z, joint, h, c)
            z = mdrnn.predict_mean(h, z)
            total += obs_reward(self.model.vae.decode(z).astype(np.float64))
        return total.reshape(W, C)


# --- Why a model plans well or badly: a planner can only choose among sequences its model tells apart

def action_sensitivity(model, n_worlds=50, n_seqs=64, horizon=12, warmup=5, seed=0,
                       physics=envs.DEFAULT_PHYSICS):
    """Random sequences scored by the model and the simulator (greedy experts) from n_worlds states `warmup`
    follow-goal steps in -> {"spread_model", "spread_sim": mean over states of the std over sequences of the
    predicted / true return; "corr": mean over states of their correlation}."""
    for name, value, least in (("n_worlds", n_worlds, 1), ("n_seqs", n_seqs, 2), ("horizon", horizon, 1),
                               ("warmup", warmup, 0)):
        _check_int(value, name, least)
    bench = envs.Benchmark(num_envs=n_worlds, physics=physics)
    obs = bench.reset(seed)
    for _ in range(warmup):
        obs, *_ = bench.step(envs.follow(obs[:, :2]))
    seqs = np.random.default_rng([seed, 17]).integers(0, envs.N_ACTIONS, (n_worlds, n_seqs, horizon))
    true = SimulatorModel(eps=0.0).returns(bench, seqs)                   # (W, C)
    pred = model.returns(model.context(obs, bench), seqs)                 # (W, C)
    dt, dp = true - true.mean(1, keepdims=True), pred - pred.mean(1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):                  # a flat model: corr undefined
        corr = (dt * dp).sum(1) / np.sqrt((dt ** 2).sum(1) * (dp ** 2).sum(1))
    return {"spread_model": float(pred.std(1).mean()), "spread_sim": float(true.std(1).mean()),
            "corr": float(np.nanmean(corr)) if np.isfinite(corr).any() else float("nan")}


def evaluate(controller, n_episodes=100, seed=0, max_steps=envs.BENCH_STEPS, eps=envs.EPS,
             physics=envs.DEFAULT_PHYSICS):
    """Per-episode returns (n_episodes,) of an MPC controller: envs.evaluate's episodes and expert draws."""
    return envs.evaluate(controller.act, n_episodes, seed, max_steps, eps, physics, pass_bench=True)
