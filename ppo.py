"""ppo.py -- Proximal Policy Optimization in NumPy, backward pass by hand.

A CleanRL-style single file (Schulman et al. 2017; Huang et al. 2022, "The 37
implementation details of PPO"). Top to bottom:

  PPOConfig       every hyperparameter with its default, checked on construction
  features        the pluggable, frozen feature extractor (its protocol, and the env's, there)
  ActorCritic     two tanh MLPs from smawm's kit: actor f -> logits, critic f -> V(f)
  ppo_loss        clipped surrogate + value_loss - entropy bonus, forward AND backward
  compute_gae     generalized advantage estimation over a (T, B) rollout
  rollout         T steps of B worlds at once, features computed batched
  train           rollout -> GAE -> epochs of minibatch Adam steps, logged per update
  evaluate        mean return and 95% CI over held-out, separately seeded episodes
  save_curve      the learning curve as JSON and PNG

The idea of PPO: collect a batch with the current policy pi_old, then take several
gradient steps on it, but keep the new policy close to the old one by clipping the
probability ratio r = pi(a|f) / pi_old(a|f) to [1 - clip, 1 + clip] in the objective
    L_clip = E[ min(r A, clip(r, 1 - eps, 1 + eps) A) ],
so that once a step has moved r out of the trust region for a sample, that sample
stops pulling. A is the advantage (GAE), normalized per minibatch.

Choices and their measurements: README (one line each) and docs/choices.md.
"""
import functools
import json
import math
import os
import time
from dataclasses import asdict, dataclass

import numpy as np

from smawm import (MLP, Adam, Params, check_finite, clip_grad_norm, load_params, log_softmax, merge_shapes,
                   save_params)

# Reference returns on the benchmark: the scripted follow(goal) policy and SB3's PPO,
# both measured on this exact benchmark.
REFERENCES = {"follow(goal) scripted 41.6": 41.6, "SB3 PPO @300k 50": 50.0, "SB3 PPO @1M 54": 54.0}
ACTOR_OUT_GAIN = 0.01      # near-uniform initial policy (CleanRL / "37 details")
CRITIC_OUT_GAIN = 1.0
HIDDEN_GAIN = math.sqrt(2.0)
ADV_EPS = 1e-8             # advantage normalization: std + ADV_EPS
CI_Z = 1.96                # normal 95% confidence interval of a mean
EVAL_SEED_BASE = 1_000_000  # held-out evaluation episodes of training seed s: reset(EVAL_SEED_BASE + s)


# ----------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class PPOConfig:
    num_envs: int = 128             # parallel worlds stepped together
    rollout_len: int = 64           # steps per world per update; batch = num_envs * rollout_len
    total_steps: int = 1_000_000    # environment steps (summed over worlds)
    gamma: float = 0.99             # discount
    gae_lambda: float = 0.95        # GAE lambda
    reward_scale: float = 0.1       # rewards are multiplied by this for learning (not for logging)
    clip_coef: float = 0.2          # ratio clip epsilon (also the value clip range)
    clip_vloss: bool = False        # clip the value loss around the old values (CleanRL)
    epochs: int = 3                 # passes over each batch
    minibatches: int = 4            # minibatches per pass
    lr: float = 2.5e-3              # Adam learning rate at the start
    anneal_lr: bool = True          # linearly to 0 over the run
    adam_eps: float = 1e-5
    ent_coef: float = 0.01          # entropy bonus
    vf_coef: float = 0.5            # value-loss weight
    max_grad_norm: float = 0.5      # global gradient-norm clip
    norm_adv: bool = True           # normalize advantages per minibatch
    hidden: tuple = (32, 32)        # hidden sizes of both the actor and the critic
    n_actions: int = 5
    truncation: str = "bootstrap"   # "bootstrap" or "terminal" (see the module docstring)

    def __post_init__(self):
        def need(ok, field, expected):
            if not ok:
                raise ValueError(f"PPOConfig.{field}: expected {expected}, got {getattr(self, field)!r}")

        def is_int(v):
            return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

        def is_num(v):
            return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) \
                and math.isfinite(v)

        for f in ("num_envs", "rollout_len", "total_steps", "epochs", "minibatches"):
            need(is_int(getattr(self, f)) and getattr(self, f) >= 1, f, "an integer >= 1")
        need(is_int(self.n_actions) and self.n_actions >= 2, "n_actions", "an integer >= 2")
        need(is_num(self.gamma) and 0 < self.gamma <= 1, "gamma", "a number in (0, 1]")
        need(is_num(self.gae_lambda) and 0 <= self.gae_lambda <= 1, "gae_lambda", "a number in [0, 1]")
        for f in ("clip_coef", "lr", "adam_eps", "max_grad_norm", "reward_scale"):
            need(is_num(getattr(self, f)) and getattr(self, f) > 0, f, "a finite number > 0")
        for f in ("ent_coef", "vf_coef"):
            need(is_num(getattr(self, f)) and getattr(self, f) >= 0, f, "a finite number >= 0")
        if isinstance(self.hidden, list):                     # as it comes back from JSON
            object.__setattr__(self, "hidden", tuple(self.hidden))
        need(isinstance(self.hidden, tuple) and len(self.hidden) >= 1
             and all(is_int(h) and h >= 1 for h in self.hidden), "hidden", "a tuple of integers >= 1")
        need(self.truncation in ("bootstrap", "terminal"), "truncation", "'bootstrap' or 'terminal'")
        if self.batch_size % self.minibatches:
            raise ValueError(f"PPOConfig.minibatches: {self.minibatches} does not divide the batch "
                             f"num_envs * rollout_len = {self.batch_size}")
        if self.total_steps < self.batch_size:
            raise ValueError(f"PPOConfig.total_steps: {self.total_steps} is less than one batch "
                             f"(num_envs * rollout_len = {self.batch_size})")

    @property
    def batch_size(self):
        return self.num_envs * self.rollout_len

    @property
    def minibatch_size(self):
        return self.batch_size // self.minibatches

    @property
    def num_updates(self):
        return self.total_steps // self.batch_size


# ----------------------------------------------------------------------------------
# Feature extractors
# ----------------------------------------------------------------------------------
#
# Environment interface (envs.Benchmark has it; training needs nothing else of envs.py):
#     obs = env.reset(seed)                       # (B, obs_dim) float32
#     obs, reward, done, info = env.step(action)  # action (B,) int; reward, done (B,)
#     info["joint_action"]  (B, n_agents) ints, the joint action that was applied
#     info["final_obs"]     (B, obs_dim), present on steps where some world is done:
#                           the last observation of the ended episodes (the returned
#                           obs is then already the next episode's first: auto-reset)
#     info["terminated"]    optional (B,) bool: done because the task ended, not the
#                           clock. Absent: every done is a time-limit truncation.
#
# Feature-extractor protocol (RawFeatures and StatelessFeatures here; the SMAWM and
# WM extractors live with their models). An extractor is an object with
#     dim                       int, the feature size
#     num_envs                  optional int: an extractor whose state is sized for a
#                               fixed number of worlds says so (evaluate() then runs
#                               that many worlds); without it any B is accepted.
#     reset(mask)               mask (B,) bool: worlds whose episode (re)starts.
#                               Called with all True at the start of every run.
#     __call__(obs) -> (B, dim) float32 features of the current observation. It must
#                               not advance any state: it may be called twice between
#                               two steps (once on info["final_obs"] for bootstrapping,
#                               then on the new obs); a stateful extractor may cache
#                               what it computed from the LAST call for observe().
#     observe(joint_action)     called after every env step with info["joint_action"],
#                               before reset(done) and the next __call__; a recurrent
#                               extractor (the WM's LSTM) advances its state here.
# One step of every loop in this file is
#     a ~ pi(f); obs, r, done, info = env.step(a); fx.observe(info["joint_action"])
#     [f_final = fx(info["final_obs"]) if any done]; fx.reset(done); f = fx(obs)
# and features are always computed for all B worlds at once, never per world. The
# extractor is frozen, so the PPO batch stores features, not observations.

class StatelessFeatures:
    """Features that depend on the current observation only: f = fn(obs).
    fn (B, obs_dim) -> (B, dim), batched; reset() and observe() do nothing."""

    def __init__(self, fn, dim):
        self.fn, self.dim = fn, int(dim)

    def reset(self, mask):
        pass

    def observe(self, joint_action):
        pass

    def __call__(self, obs):
        f = np.asarray(self.fn(obs), dtype=np.float32)
        if f.shape != (len(obs), self.dim):
            raise ValueError(f"feature extractor: expected features of shape ({len(obs)}, {self.dim}), "
                             f"got {f.shape}")
        return f


class RawFeatures(StatelessFeatures):
    """The raw observation itself."""

    def __init__(self, obs_dim):
        super().__init__(lambda obs: obs, obs_dim)


# ----------------------------------------------------------------------------------
# Actor-critic
# ----------------------------------------------------------------------------------

def sample_categorical(p, rng):
    """One draw per column of p (A, N) by inverting the CDF with a single uniform per column."""
    u = rng.random(p.shape[1], dtype=p.dtype)                 # p is float32 or float64
    a = (np.cumsum(p, axis=0) < u).sum(axis=0)
    return np.minimum(a, len(p) - 1)                          # rounding: cumsum may end below u


class ActorCritic:
    """Separate actor and critic MLPs over the features (no shared trunk, as CleanRL):
        actor:  F (dim, N) -> tanh h -> tanh h -> logits (n_actions, N)
        critic: F (dim, N) -> tanh h -> tanh h -> V (N,)
    forward / backward work on columns, as smawm's kit; value and act take (B, dim)
    batch-first features, as the rollout stores them.
    Orthogonal init with gain sqrt(2) in hidden layers, 0.01 on the policy head (an
    almost uniform initial policy) and 1 on the value head. The arrays live in
    self.P (one flat vector); forward/backward take P explicitly so that a float64
    copy can be gradient-checked."""

    KIND = "ppo_actor_critic"

    def __init__(self, obs_dim, hidden=PPOConfig.hidden, n_actions=5, dtype=np.float32, rng=None):
        self.obs_dim, self.hidden, self.n_actions = int(obs_dim), tuple(int(h) for h in hidden), int(n_actions)
        self.actor = MLP("actor", (self.obs_dim, *self.hidden, self.n_actions), norm=False, act="tanh")
        self.critic = MLP("critic", (self.obs_dim, *self.hidden, 1), norm=False, act="tanh")
        self.P = Params(merge_shapes(self.actor.shapes(), self.critic.shapes()), dtype)
        if rng is not None:
            self.init(rng)

    def init(self, rng):
        self.actor.init(self.P, rng, init="orthogonal", gains=HIDDEN_GAIN, out_gain=ACTOR_OUT_GAIN)
        self.critic.init(self.P, rng, init="orthogonal", gains=HIDDEN_GAIN, out_gain=CRITIC_OUT_GAIN)

    def config(self):
        return {"obs_dim": self.obs_dim, "hidden": list(self.hidden), "n_actions": self.n_actions}

    def forward(self, P, F):
        """F (dim, N), one column per sample -> logits (A, N), value (N,), cache"""
        logits, c_actor = self.actor.forward(P, F)
        value, c_critic = self.critic.forward(P, F)              # (1, N)
        return logits, value[0], {"actor": c_actor, "critic": c_critic}

    def backward(self, P, dlogits, dvalue, cache):
        """dlogits (A, N), dvalue (N,); adds the parameter gradients into P.grad."""
        self.actor.backward(P, dlogits, cache["actor"])
        self.critic.backward(P, dvalue[None], cache["critic"])

    def value(self, f):
        """f (B, dim) -> V(f) (B,)"""
        return self.critic.forward(self.P, f.T)[0][0]

    def act(self, f, rng=None, deterministic=False):
        """f (B, dim) -> action (B,) int, log pi(action) (B,), V(f) (B,).
        deterministic: the most probable action (argmax); else a sample drawn with rng."""
        logits, value, _ = self.forward(self.P, f.T)              # (A, B), (B,)
        logp = log_softmax(logits)
        p = np.exp(logp)
        if deterministic:
            a = logits.argmax(axis=0)
        else:
            if rng is None:
                raise ValueError("act: a stochastic policy needs rng (an np.random.Generator)")
            a = sample_categorical(p, rng)
        return a, logp[a, np.arange(len(a))], value

    def save(self, path):
        save_params(path, self.P, self.KIND, self.config())

    @classmethod
    def load(cls, path, obs_dim, hidden=PPOConfig.hidden, n_actions=5):
        """Load a policy saved by save(); raises ValueError if it was made with another shape."""
        net = cls(obs_dim, hidden, n_actions)
        P = load_params(path, cls.KIND, net.config())
        net.P = P
        return net


# ----------------------------------------------------------------------------------
# The PPO loss and its backward
# ----------------------------------------------------------------------------------

def value_loss(v, ret, v_old, c, clip):
    """The critic's loss and its gradient, v, ret, v_old (N,):
      0.5 mean((V - R)^2), or with clip 0.5 mean(max((V - R)^2, (V_clip - R)^2)),
      V_clip = V_old + clip(V - V_old, -c, c).
    -> (loss, N * d loss / d V): 0.5 d(err^2)/dV = err; the clipped branch passes the
    gradient only while V - V_old is inside the clip range."""
    err = v - ret
    if not clip:
        return 0.5 * (err * err).mean(), err
    dv_old = v - v_old
    v_clip = v_old + np.clip(dv_old, -c, c)
    err_clip = v_clip - ret
    use_clip = err_clip * err_clip > err * err                 # the clipped term is the max
    loss = 0.5 * np.maximum(err * err, err_clip * err_clip).mean()
    return loss, np.where(use_clip, err_clip * (np.abs(dv_old) < c), err)


def ppo_loss(net, P, batch, cfg):
    """The combined PPO loss of a minibatch and its gradient, by hand.

    batch: "feat" (N, dim), "action" (N,) int, "logp" (N,) log pi_old(action),
           "value" (N,) V_old, "adv" (N,) GAE advantages, "ret" (N,) returns = adv + V_old.
    loss = pg_loss - ent_coef * entropy + vf_coef * v_loss, with
      pg_loss = mean(max(-A r, -A clip(r, 1-c, 1+c))),  r = exp(logp_new - logp_old)
      v_loss  = 0.5 mean(max((V - R)^2, (V_clip - R)^2)),  V_clip = V_old + clip(V - V_old, -c, c)
      entropy = mean(-sum_a p log p)
    Returns (loss, P.grad, stats); the gradients are written into P.grad (zeroed first).
    """
    F, a = batch["feat"].T, batch["action"]                   # F (dim, N): columns
    N, c = len(a), cfg.clip_coef
    cols = np.arange(N)
    logits, v, cache = net.forward(P, F)                       # (A, N), (N,)

    # --- forward
    logp_all = log_softmax(logits)                             # (A, N)
    p = np.exp(logp_all)
    logratio = logp_all[a, cols] - batch["logp"]               # (N,)
    ratio = np.exp(logratio)
    adv = batch["adv"]
    if cfg.norm_adv:
        adv = (adv - adv.mean()) / (adv.std() + ADV_EPS)
    pg1 = -adv * ratio
    pg2 = -adv * np.clip(ratio, 1 - c, 1 + c)
    pg_loss = np.maximum(pg1, pg2).mean()

    entropy_i = -(p * logp_all).sum(axis=0)                    # (N,)
    entropy = entropy_i.mean()

    v_loss, dv = value_loss(v, batch["ret"], batch["value"], c, cfg.clip_vloss)

    loss = pg_loss - cfg.ent_coef * entropy + cfg.vf_coef * v_loss

    # --- backward
    # Surrogate: where the unclipped term is the max, d/dr = -A; where the clipped
    # one is strictly larger, r lies outside [1-c, 1+c] and the sample has no gradient.
    dratio = np.where(pg1 >= pg2, -adv, 0.0) / N               # (N,)
    dlogp_a = dratio * ratio                                   # d r / d logp = r
    dlogits = -dlogp_a * p                                     # d logp_a / d z = onehot(a) - p
    dlogits[a, cols] += dlogp_a
    # Entropy: dH/dz = -p (log p + H), and the loss has -ent_coef * mean(H).
    dlogits += (cfg.ent_coef / N) * p * (logp_all + entropy_i)
    dv = (cfg.vf_coef / N) * dv                                # value_loss gave N * d v_loss / d v

    P.zero_grad()
    net.backward(P, dlogits.astype(P.dtype, copy=False), dv.astype(P.dtype, copy=False), cache)

    stats = {"loss": float(loss), "pg_loss": float(pg_loss), "v_loss": float(v_loss),
             "entropy": float(entropy),
             "approx_kl": float(((ratio - 1) - logratio).mean()),   # k3 estimator (Schulman)
             "clipfrac": float((np.abs(ratio - 1) > c).mean())}
    return float(loss), P.grad, stats


# ----------------------------------------------------------------------------------
# Generalized advantage estimation
# ----------------------------------------------------------------------------------

def compute_gae(rewards, values, dones, last_value, gamma, lam):
    """GAE over a rollout of T steps of B worlds.

    rewards, values, dones (T, B); last_value (B,) = V of the observation after the
    last step. dones[t] means step t ended its episode: values[t+1] then belongs to
    the next episode, so the chain is cut (a truncated step's bootstrap value is
    folded into rewards[t] by the caller).
      delta_t = r_t + gamma * V_{t+1} * (1 - done_t) - V_t
      A_t     = delta_t + gamma * lam * (1 - done_t) * A_{t+1}
    Returns advantages (T, B) and returns = advantages + values (the value targets).
    """
    rewards, values = np.asarray(rewards), np.asarray(values)
    if rewards.ndim != 2 or values.shape != rewards.shape or np.shape(dones) != rewards.shape:
        raise ValueError(f"compute_gae: rewards, values and dones must all be (T, B); got "
                         f"{rewards.shape}, {values.shape}, {np.shape(dones)}")
    if np.shape(last_value) != rewards.shape[1:]:
        raise ValueError(f"compute_gae: last_value must be (B,) = {rewards.shape[1:]}, got {np.shape(last_value)}")
    T = len(rewards)
    not_done = 1.0 - np.asarray(dones, dtype=rewards.dtype)
    adv = np.zeros_like(rewards)
    next_value, next_adv = np.asarray(last_value, dtype=rewards.dtype), np.zeros_like(rewards[0])
    for t in reversed(range(T)):
        delta = rewards[t] + gamma * next_value * not_done[t] - values[t]
        next_adv = delta + (gamma * lam) * not_done[t] * next_adv
        adv[t] = next_adv
        next_value = values[t]
    return adv, adv + values


# ----------------------------------------------------------------------------------
# Rollout
# ----------------------------------------------------------------------------------

class Rollout:
    """Runs the worlds, T steps at a time, keeping the state between rollouts
    (current features, running episode returns) and the storage of one batch."""

    def __init__(self, env, extractor, net, cfg, seed, rng):
        self.env, self.fx, self.net, self.cfg, self.rng = env, extractor, net, cfg, rng
        obs = env.reset(seed)
        B = len(obs)
        if B != cfg.num_envs:
            raise ValueError(f"env: has {B} worlds but cfg.num_envs is {cfg.num_envs}")
        extractor.reset(np.ones(B, dtype=bool))
        self.f = extractor(obs)                                   # (B, dim)
        T, D = cfg.rollout_len, extractor.dim
        self.feat = np.zeros((T, B, D), np.float32)
        self.action = np.zeros((T, B), np.int64)
        self.logp, self.value, self.reward = (np.zeros((T, B), np.float32) for _ in range(3))
        self.done = np.zeros((T, B), bool)
        self.ep_return = np.zeros(B)
        self.finished = []                                        # returns of episodes ended in this rollout

    def run(self):
        """Collect T steps; returns the flat batch dict for the update (advantages included)."""
        cfg, fx, net = self.cfg, self.fx, self.net
        bootstrap = cfg.truncation == "bootstrap"
        self.finished = []
        for t in range(cfg.rollout_len):
            a, logp, v = net.act(self.f, self.rng)
            self.feat[t], self.action[t], self.logp[t], self.value[t] = self.f, a, logp, v
            obs, r, done, info = self.env.step(a)
            fx.observe(info["joint_action"])
            self.ep_return += r
            r = (cfg.reward_scale * r).astype(np.float32)
            if done.any():
                if bootstrap:
                    # A time limit is not a property of the state: the return goes on
                    # after it, so the TD target of a truncated step is r + gamma V(final).
                    trunc = done & ~np.asarray(info.get("terminated", np.zeros_like(done)), bool)
                    v_final = net.value(fx(info["final_obs"]))
                    r = r + cfg.gamma * np.where(trunc, v_final, 0.0).astype(np.float32)
                self.finished.extend(self.ep_return[done].tolist())
                self.ep_return[done] = 0.0
            self.reward[t], self.done[t] = r, done
            fx.reset(done)
            self.f = fx(obs)
        last_value = net.value(self.f)
        adv, ret = compute_gae(self.reward, self.value, self.done, last_value, cfg.gamma, cfg.gae_lambda)
        flat = lambda x: x.reshape(-1, *x.shape[2:])              # (T, B, ...) -> (T*B, ...)
        return {"feat": flat(self.feat), "action": flat(self.action), "logp": flat(self.logp),
                "value": flat(self.value), "adv": flat(adv), "ret": flat(ret)}


def explained_variance(pred, target):
    """1 - Var(target - pred) / Var(target): 1 is a perfect critic, 0 no better than a constant."""
    var = target.var()
    return float("nan") if var == 0 else float(1 - (target - pred).var() / var)


# ----------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------

def update(net, opt, batch, cfg, rng, run_name="ppo", step=None):
    """cfg.epochs passes of cfg.minibatches Adam steps over one batch; mean stats."""
    n, mb = cfg.batch_size, cfg.minibatch_size
    sums = {}
    for _ in range(cfg.epochs):
        order = rng.permutation(n)
        for k in range(cfg.minibatches):
            idx = order[k * mb:(k + 1) * mb]
            loss, _, stats = ppo_loss(net, net.P, {key: x[idx] for key, x in batch.items()}, cfg)
            check_finite(loss, f"{run_name}: PPO loss", step)
            stats["grad_norm"] = clip_grad_norm(net.P, cfg.max_grad_norm)
            check_finite(stats["grad_norm"], f"{run_name}: PPO gradient norm", step)
            opt.step()
            for key, val in stats.items():
                sums[key] = sums.get(key, 0.0) + val
    return {key: val / (cfg.epochs * cfg.minibatches) for key, val in sums.items()}


def train(env, extractor, cfg=PPOConfig(), seed=0, verbose=True, run_name="ppo", curve_path=None):
    """Train a fresh actor-critic on env's features from `extractor`.

    env: a batched env with cfg.num_envs worlds (interface in the module docstring),
    reset with `seed`; the same seed drives the initialization, the action sampling
    and the minibatch shuffling. Returns (policy: ActorCritic, history), history a
    dict of per-update columns (env_steps, mean_return of the episodes finished in
    that rollout, approx_kl, clipfrac, entropy, explained_variance, losses, lr,
    time) plus run and config. curve_path: also save_curve(history, curve_path).
    """
    if not isinstance(cfg, PPOConfig):
        raise ValueError(f"cfg: expected a PPOConfig, got {type(cfg).__name__}")
    rng = np.random.default_rng(seed)
    net = ActorCritic(extractor.dim, cfg.hidden, cfg.n_actions, rng=rng)
    opt = Adam(net.P, lr=cfg.lr, eps=cfg.adam_eps)
    roll = Rollout(env, extractor, net, cfg, seed, rng)
    cols = ("env_steps", "mean_return", "episodes", "approx_kl", "clipfrac", "entropy",
            "explained_variance", "pg_loss", "v_loss", "grad_norm", "lr", "time")
    history = {"run": run_name, "seed": seed, "config": asdict(cfg), **{k: [] for k in cols}}
    t0 = time.perf_counter()
    n_up = cfg.num_updates
    for u in range(n_up):
        if cfg.anneal_lr:
            opt.lr = cfg.lr * (1.0 - u / n_up)
        batch = roll.run()
        check_finite(batch["ret"], f"{run_name}: value targets", u)
        stats = update(net, opt, batch, cfg, rng, run_name, u)
        row = {"env_steps": (u + 1) * cfg.batch_size,
               "mean_return": float(np.mean(roll.finished)) if roll.finished else float("nan"),
               "episodes": len(roll.finished),
               "explained_variance": explained_variance(batch["value"], batch["ret"]),
               "lr": opt.lr, "time": time.perf_counter() - t0, **stats}
        for k in cols:
            history[k].append(row[k])
        if verbose and (u % max(1, n_up // 20) == 0 or u == n_up - 1):
            el = row["time"]
            eta = el / (u + 1) * (n_up - u - 1)
            print(f"[{run_name}] update {u + 1}/{n_up} steps {row['env_steps']:,} "
                  f"return {row['mean_return']:6.2f} kl {row['approx_kl']:.4f} clip {row['clipfrac']:.3f} "
                  f"ent {row['entropy']:.3f} ev {row['explained_variance']:.3f} loss {row['loss']:.4f} "
                  f"| {row['env_steps'] / el:,.0f} steps/s, ETA {eta:.0f}s", flush=True)
    if curve_path is not None:
        save_curve(history, curve_path)
    return net, history


# ----------------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------------

def evaluate(policy, env, extractor, n_episodes=200, seed=12345, deterministic=True):
    """Mean return over n_episodes held-out episodes.

    env: a batched env, or a factory num_envs -> env such as envs.Benchmark (then one
    world per episode, all run at once -- or extractor.num_envs worlds if the
    extractor has a fixed size). Its reset(seed) gets `seed`: use seeds never used
    for training.
    deterministic: argmax actions (SB3's evaluate_policy default); else sampled with
    a generator seeded from `seed`. Episodes are collected in the order they end
    (ties by world index) until n_episodes are done.
    Returns {"mean", "ci95" (half-width, normal approximation), "returns" (n,)}.
    """
    if not isinstance(n_episodes, (int, np.integer)) or n_episodes < 2:
        raise ValueError(f"n_episodes: expected an integer >= 2, got {n_episodes!r}")
    if isinstance(env, type) or not hasattr(env, "step"):     # a class or a factory
        env = env(int(getattr(extractor, "num_envs", n_episodes)))
    rng = np.random.default_rng([seed, 1])
    obs = env.reset(seed)
    B = len(obs)
    extractor.reset(np.ones(B, dtype=bool))
    f = extractor(obs)
    ep_return, returns = np.zeros(B), []
    while len(returns) < n_episodes:
        a, _, _ = policy.act(f, rng, deterministic)
        obs, r, done, info = env.step(a)
        extractor.observe(info["joint_action"])
        ep_return += r
        if done.any():
            returns.extend(ep_return[done].tolist())
            ep_return[done] = 0.0
        extractor.reset(done)
        f = extractor(obs)
    returns = np.array(returns[:n_episodes])
    return {"mean": float(returns.mean()),
            "ci95": float(CI_Z * returns.std(ddof=1) / np.sqrt(n_episodes)),
            "returns": returns}


# ----------------------------------------------------------------------------------
# Learning curve
# ----------------------------------------------------------------------------------

def save_curve(history, path, references=REFERENCES):
    """Write learning curves (one history from train(), or a list of them): `path`
    ending in .json -> the history as JSON; .png -> the plot (x env steps, y mean
    episode return, reference lines); any other ending -> both, as path + ".json"
    and path + ".png". Returns the paths written."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1]
    paths = [path] if ext in (".json", ".png") else [path + ".json", path + ".png"]
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    for p in paths:
        if p.endswith(".json"):
            with open(p, "w") as fh:
                json.dump(history, fh, indent=1, default=float)
        else:
            _plot_curve(history, p, references)
    return paths


def _plot_curve(histories, path, references):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if isinstance(histories, dict):
        histories = [histories]
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for h in histories:
        x, y = np.array(h["env_steps"], float), np.array(h["mean_return"], float)
        ok = np.isfinite(y)                  # updates in which no episode ended have no return
        ax.plot(x[ok], y[ok], lw=1.0, alpha=0.85, label=f"{h['run']} (seed {h['seed']})")
    for (name, y), style in zip(references.items(), (":", "--", "-.", "-")):
        ax.axhline(y, color="k", ls=style, lw=1, label=name)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean return of the episodes ending in the update")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    """Train on raw observations at 300k and 1M steps, evaluate, save the curves."""
    import argparse
    import envs
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0", help="comma-separated training seeds")
    ap.add_argument("--steps", default="300000,1000000", help="comma-separated total_steps")
    ap.add_argument("--episodes", type=int, default=1000, help="held-out evaluation episodes")
    ap.add_argument("--physics", choices=envs.PHYSICS, default=envs.DEFAULT_PHYSICS,
                    help="the integration order: 'paper' (PettingZoo <= 1.22) or 'mpe2'")
    ap.add_argument("--curve", default="results/ppo_raw_curve", help="writes CURVE.json and CURVE.png")
    args = ap.parse_args(argv)
    bench = functools.partial(envs.Benchmark, physics=args.physics)
    histories = []
    for steps in (int(x) for x in args.steps.split(",")):
        for seed in (int(x) for x in args.seeds.split(",")):
            cfg = PPOConfig(total_steps=steps)
            name = f"ppo raw {steps // 1000}k ({args.physics} physics)"
            net, hist = train(bench(num_envs=cfg.num_envs), RawFeatures(envs.Benchmark.obs_dim),
                              cfg, seed=seed, run_name=name)
            histories.append(hist)
            for det in (True, False):
                res = evaluate(net, bench, RawFeatures(envs.Benchmark.obs_dim), args.episodes,
                               seed=EVAL_SEED_BASE + seed, deterministic=det)
                print(f"{name} seed {seed} {'deterministic' if det else 'stochastic   '}: "
                      f"{res['mean']:.2f} +- {res['ci95']:.2f} (95% CI, {args.episodes} held-out episodes)")
    paths = save_curve(histories, args.curve)
    print(f"learning curves -> {', '.join(paths)}")


if __name__ == "__main__":
    main()
