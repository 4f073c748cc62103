"""Model-predictive control for the benchmark's learner (the planning the paper left out).

The idea: at every benchmark step, imagine many short futures and act on the best.
A controller proposes C sequences of the learner's actions over a horizon of H steps,
a MODEL rolls each one forward and scores it with the benchmark reward, and the first
action of the best sequence is taken. Then the world moves, and the controller
re-plans from the new observation (receding horizon). Random shooting draws the C
sequences uniformly; the cross-entropy method (CEM) repeats the draw `iterations`
times from a per-step categorical refitted to the best `elite_frac` of the last draw.

Two models plug into the same controller (and, for comparison, the WM baseline: WMModel):
  SimulatorModel   the true simple_adversary (copied state through envs set_state, the
                   other agents' actions sampled from the experts' policies, the same
                   physics world as the Benchmark it plans in): the upper bound for
                   planning at this horizon.
  SMAWMModel       the learned world model alone: encode o_t, step the latent state with
                   the learner's candidate action and the opponent model's prediction of
                   the others' (or "none"), decode, score the decoded observation with
                   obs_reward.

Everything is batched over worlds W and candidates C: a model rolls W*C futures in one
array; the only Python loop is over the H steps of the horizon.

Why a module of its own: the controller is neither a world model (smawm.py), a baseline
(baselines.py) nor an RL learner (ppo.py): it is a policy that USES a model, any model
with `returns(context, seqs)`. The SMAWM-specific pieces (the opponent model and the
latent rollouts it needs) live in smawm.py beside SMAWM.
"""
from dataclasses import dataclass

import numpy as np

import baselines
import envs
import smawm

LEARNER_INDEX = envs.SimpleAdversary.agents.index(envs.LEARNER)     # 1: agent_0 in world order


# ----------------------------------------------------------------------------------
# The benchmark reward as a function of the learner's observation
# ----------------------------------------------------------------------------------
# The good agents' reward is  -min(|goal - p_0|, |goal - p_1|) + |goal - p_adv|.
# agent_0's 10 values are [goal, lm0, lm1, adversary, agent_1] - self, so
#   goal - self = o[0:2], adversary - self = o[6:8], other - self = o[8:10], and
#   goal - other = (goal - self) - (other - self), goal - adversary = (goal - self) - (adversary - self).

def obs_reward(obs):
    """The benchmark reward of the learner from its observation: (..., 10) -> (...)"""
    obs = np.asarray(obs)
    if obs.shape[-1] != 10:
        raise ValueError(f"obs: expected the learner's 10-value observation (..., 10), got {obs.shape}")
    goal_self = obs[..., 0:2]
    goal_other = goal_self - obs[..., 8:10]
    goal_adv = goal_self - obs[..., 6:8]
    norm = lambda v: np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2)
    return -np.minimum(norm(goal_self), norm(goal_other)) + norm(goal_adv)


# ----------------------------------------------------------------------------------
# The controller
# ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class MPCConfig:
    """horizon H, candidates C per world, iterations (1 = random shooting, > 1 = CEM),
    elite_frac of the candidates refitted on, smoothing: the refitted per-step categorical
    is mixed with this much of the uniform one, so no action becomes impossible."""
    # Measured with the simulator, 100 episodes, in the paper's world (MPE2's in brackets):
    # random shooting with 64 candidates at H 4 / 8 / 12 returns 50 / 62 / 65 (17 / 37 / 51);
    # CEM with 32 x 3 at H 12, in about the same time, 66 (56); follow(goal) 26 (33). Short
    # horizons do far better in the paper's world: there an action already pays next step.
    horizon: int = 12
    candidates: int = 32
    iterations: int = 3
    elite_frac: float = 0.125
    smoothing: float = 0.1
    seed: int = 0

    def __post_init__(self):
        for name in ("horizon", "candidates", "iterations"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 1):
                raise ValueError(f"MPCConfig.{name} must be a positive int, got {v!r}")
        if not 0 < self.elite_frac <= 1:
            raise ValueError(f"MPCConfig.elite_frac must be in (0, 1], got {self.elite_frac}")
        if not 0 <= self.smoothing <= 1:
            raise ValueError(f"MPCConfig.smoothing must be in [0, 1], got {self.smoothing}")


def sample_sequences(probs, n, rng):
    """probs (W, H, 5) per-step categoricals -> n action sequences per world (W, n, H),
    by inverse-CDF draws."""
    W, H, A = probs.shape
    u = rng.random((W, n, H, 1))
    cdf = np.cumsum(probs, -1)[:, None]                              # (W, 1, H, A)
    return np.minimum((cdf < u).sum(-1), A - 1)                      # (W, n, H)


class MPC:
    """A receding-horizon controller. act(obs, bench) -> the learner's actions (W,).

    model.returns(context, seqs (W, C, H)) -> predicted returns (W, C); the context is
    what the model needs to start from (SimulatorModel: the Benchmark; SMAWMModel: the
    observation), given by model.context(obs, bench).
    """

    def __init__(self, model, cfg=MPCConfig()):
        if not isinstance(cfg, MPCConfig):
            raise ValueError(f"cfg: expected an MPCConfig, got {type(cfg).__name__}")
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


# ----------------------------------------------------------------------------------
# Models
# ----------------------------------------------------------------------------------

class SimulatorModel:
    """The true simple_adversary as the planner's model: each world's state is copied
    into C worlds of a scratch environment (set_state), the candidate sequence is the
    learner's, the adversary and agent_1 act by their experts (eps-greedy, own generator),
    and the return is the sum of the benchmark rewards. The scratch environment is made
    in the Benchmark's own physics world (bench.physics): planning in the other world
    would be planning with a subtly wrong model."""

    def __init__(self, eps=envs.EPS, seed=0):
        self.eps = eps
        self.rng = np.random.default_rng([seed, 11])
        self.env = None

    def context(self, obs, bench):
        if not isinstance(bench, envs.Benchmark):
            raise ValueError(f"bench: the simulator model needs the envs.Benchmark, got {type(bench).__name__}")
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
        for t in range(H):                                               # a loop over time steps
            adv = envs.adversarial_expert(env.p_pos, self.rng, self.eps)
            other = envs.cooperative_expert(env.p_pos, 2, 1 - env.goal, self.rng, self.eps)
            _, rew, _ = env.step_joint(np.stack([adv, learner[:, t], other], 1))
            total += rew[:, LEARNER_INDEX]
        return total.reshape(W, C)


class SMAWMModel:
    """A trained SMAWM as the planner's model: s = enc(o_t), then H latent steps with the
    learner's candidate actions; the others' actions come from the opponent model
    (others="expected" or "sample", an SMAWMOpponent) or are held at "none" (any SMAWM);
    each step's decoded observation is scored with obs_reward."""

    def __init__(self, model, others="expected", seed=0):
        if not isinstance(model, smawm.SMAWM):
            raise ValueError(f"model: expected a trained smawm.SMAWM, got {type(model).__name__}")
        if others not in smawm.OTHERS_MODES:
            raise ValueError(f"others: expected one of {smawm.OTHERS_MODES}, got {others!r}")
        if others != "none" and not isinstance(model, smawm.SMAWMOpponent):
            raise ValueError(f"others={others!r} needs an SMAWMOpponent (a model with an opponent head)")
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
        for t in range(H):                                               # a loop over time steps
            s = self._step(s, learner[:, t])
            total += obs_reward(self.model.decode(s).astype(np.float64))
        return total.reshape(W, C)


class WMModel:
    """The WM baseline (baselines.WorldModel) as the planner's model, for comparison:
    z = mu(o_t) and h = c = 0, as in WorldModel.predict (nothing seen before o_t); then
    H LSTM steps with the learner's candidate action and the others' actions at "none"
    (WM has no opponent model), each mixture mean decoded and scored with obs_reward."""

    def __init__(self, model):
        if not isinstance(model, baselines.WorldModel):
            raise ValueError(f"model: expected a trained baselines.WorldModel, got {type(model).__name__}")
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
        for t in range(H):                                               # a loop over time steps
            joint[:, LEARNER_INDEX] = learner[:, t]
            h, c = mdrnn.step(z, joint, h, c)
            z = mdrnn.predict_mean(h, z)
            total += obs_reward(self.model.vae.decode(z).astype(np.float64))
        return total.reshape(W, C)


# ----------------------------------------------------------------------------------
# Why a model plans well or badly: does its predicted return respond to the actions?
# ----------------------------------------------------------------------------------
# A planner can only choose among sequences its model tells apart. From benchmark
# states, score the same random action sequences with the model and with the true
# simulator (the experts' greedy actions): the spread over sequences says how much the
# model's return responds to the learner's actions at all, the per-state correlation
# whether it responds the right way.

def action_sensitivity(model, n_worlds=50, n_seqs=64, horizon=12, warmup=5, seed=0,
                       physics=envs.DEFAULT_PHYSICS):
    """-> {"spread_model", "spread_sim": mean over states of the std over sequences of
    the predicted / true return; "corr": mean over states of their correlation}.
    The states: n_worlds benchmark worlds (of the given physics) after `warmup`
    follow-goal steps."""
    for name, value, least in (("n_worlds", n_worlds, 1), ("n_seqs", n_seqs, 2), ("horizon", horizon, 1),
                               ("warmup", warmup, 0)):
        if not (isinstance(value, (int, np.integer)) and value >= least):
            raise ValueError(f"{name}: expected an int >= {least}, got {value!r}")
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


# ----------------------------------------------------------------------------------
# Evaluation, as every other learner: held-out benchmark episodes
# ----------------------------------------------------------------------------------

def evaluate(controller, n_episodes=100, seed=0, max_steps=envs.BENCH_STEPS, eps=envs.EPS,
             physics=envs.DEFAULT_PHYSICS):
    """Per-episode returns (n_episodes,) of an MPC controller: envs.evaluate's episodes and
    expert draws for the same seed (the controller's own draws come from its own generators)."""
    return envs.evaluate(controller.act, n_episodes, seed, max_steps, eps, physics, pass_bench=True)
