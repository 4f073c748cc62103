"""ppo.py -- Proximal Policy Optimization in NumPy, backward pass by hand.

CleanRL-style (Schulman et al. 2017; Huang et al. 2022, "The 37 implementation details of PPO"). PPO
collects a batch with the current policy pi_old, then takes several gradient steps on it, clipping the
ratio r = pi(a|f) / pi_old(a|f) in the objective L_clip = E[ min(r A, clip(r, 1 - eps, 1 + eps) A) ], so
that a sample whose r has left the trust region stops pulling. A is the advantage (GAE), normalized per
minibatch. Choices and their measurements: README (one line each) and docs/choices.md.
"""
import functools
import json
import math
import os
import time
from dataclasses import asdict, dataclass

import numpy as np

from envs import _check, mean_ci     # _check: a ValueError "arg: msg" unless ok
from smawm import (MLP, Adam, Params, StatelessFeatures, check_finite, clip_grad_norm, linear_schedule,
                   load_params, log_softmax, merge_shapes, save_params)

REFERENCES = {"follow(goal) scripted 41.6": 41.6, "SB3 PPO @300k 50": 50.0, "SB3 PPO @1M 54": 54.0}
HIDDEN_GAIN, ACTOR_OUT_GAIN, CRITIC_OUT_GAIN = math.sqrt(2.0), 0.01, 1.0   # 0.01: a near-uniform first policy
ADV_EPS = 1e-8             # advantage normalization: std + ADV_EPS
# Held-out episodes: run s plays its final ones reset(eval_seed(s)). Test runs (s < VALIDATION_SEED) give
# every final number; validation runs make every choice (a design, a loop setting, a grid's winner), with
# training seeds and episodes of their own; a test checks that no two uses of episode seeds meet.
TEST_SEED_BASE = 1_000_000         # test run s plays reset(1_000_000 + s)
VALIDATION_SEED_BASE = 3_000_000   # validation run s plays reset(3_000_000 + s)
VALIDATION_SEED = 100              # test runs are seeds 0 .. 99, validation runs 100 .. 199
MAX_RUN_SEED = 199
CURVE_SEED_BASE = 2_000_000  # held-out episodes of a learning curve of seed s: never trained on, nor final


def eval_seed(seed):
    """The seed of run `seed`'s final held-out episodes: a test run's or a validation run's."""
    _check(_is_int(seed) and 0 <= seed <= MAX_RUN_SEED, "seed",
           f"expected a run seed 0 .. {MAX_RUN_SEED}, got {seed!r}")
    return (VALIDATION_SEED_BASE if seed >= VALIDATION_SEED else TEST_SEED_BASE) + int(seed)


def _is_int(v):
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_num(v):
    return (_is_int(v) or isinstance(v, (float, np.floating))) and math.isfinite(v)


@dataclass(frozen=True)
class PPOConfig:
    num_envs: int = 128             # parallel worlds stepped together
    rollout_len: int = 64           # steps per world per update; batch = num_envs * rollout_len
    total_steps: int = 1_000_000    # environment steps (summed over worlds)
    gamma: float = 0.99             # discount
    gae_lambda: float = 0.95        # GAE lambda
    reward_scale: float = 0.1       # rewards are multiplied by this for learning (not for logging)
    clip_coef: float = 0.2          # ratio clip epsilon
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

    def _need(self, ok, field, expected):
        _check(ok, f"PPOConfig.{field}", f"expected {expected}, got {getattr(self, field)!r}")

    def __post_init__(self):
        if isinstance(self.hidden, list):                     # as it comes back from JSON
            object.__setattr__(self, "hidden", tuple(self.hidden))
        for f in ("num_envs", "rollout_len", "total_steps", "epochs", "minibatches"):
            self._need(_is_int(getattr(self, f)) and getattr(self, f) >= 1, f, "an integer >= 1")
        self._need(_is_int(self.n_actions) and self.n_actions >= 2, "n_actions", "an integer >= 2")
        self._need(_is_num(self.gamma) and 0 < self.gamma <= 1, "gamma", "a number in (0, 1]")
        self._need(_is_num(self.gae_lambda) and 0 <= self.gae_lambda <= 1, "gae_lambda", "a number in [0, 1]")
        for f in ("clip_coef", "lr", "adam_eps", "max_grad_norm", "reward_scale"):
            self._need(_is_num(getattr(self, f)) and getattr(self, f) > 0, f, "a finite number > 0")
        for f in ("ent_coef", "vf_coef"):
            self._need(_is_num(getattr(self, f)) and getattr(self, f) >= 0, f, "a finite number >= 0")
        self._need(isinstance(self.hidden, tuple) and len(self.hidden) >= 1
                   and all(_is_int(h) and h >= 1 for h in self.hidden), "hidden", "a tuple of integers >= 1")
        self._need(self.batch_size % self.minibatches == 0, "minibatches",
                   f"a divisor of the batch num_envs * rollout_len = {self.batch_size}")
        self._need(self.total_steps >= self.batch_size, "total_steps",
                   f"at least one batch (num_envs * rollout_len = {self.batch_size})")

    @property
    def batch_size(self):
        return self.num_envs * self.rollout_len

    @property
    def num_updates(self):
        return self.total_steps // self.batch_size


# --- Feature extractors ---
# The env (envs.Benchmark): reset(seed) -> obs (B, obs_dim); step(action (B,)) -> obs, reward, done, info,
# auto-reset; info: "joint_action" (B, n_agents), "final_obs" when some world is done, optional "terminated"
# (B,) bool (else a done is a time-limit truncation). An extractor (SMAWM's and WM's live with their models):
# dim; optional num_envs (the worlds it is sized for); reset(mask (B,) bool), all True at a run's start;
# __call__(obs) -> (B, dim) float32, advancing no state; observe(joint_action). One step of every loop below:
#     a ~ pi(f); obs, r, done, info = env.step(a); fx.observe(info["joint_action"])
#     [f_final = fx(info["final_obs"]) if any done]; fx.reset(done); f = fx(obs)

class RawFeatures(StatelessFeatures):
    """The raw observation itself as the features: obs (B, obs_dim) -> (B, obs_dim) float32."""

    def __init__(self, obs_dim):
        super().__init__(lambda obs: obs, obs_dim)


def sample_categorical(p, rng):
    """One draw per column of p (A, N) by inverting the CDF with a single uniform per column."""
    u = rng.random(p.shape[1], dtype=p.dtype)                 # p is float32 or float64
    a = (np.cumsum(p, axis=0) < u).sum(axis=0)
    return np.minimum(a, len(p) - 1)                          # rounding: cumsum may end below u


class ActorCritic:
    """Separate tanh MLPs (as CleanRL), orthogonal init: on columns F (dim, N), actor F -> logits (A, N),
    critic F -> V (N,). P is passed explicitly, so that a float64 copy can be gradient-checked."""
    KIND = "ppo_actor_critic"

    def __init__(self, obs_dim, hidden=PPOConfig.hidden, n_actions=5, dtype=np.float32, rng=None):
        self.obs_dim, self.n_actions = int(obs_dim), int(n_actions)
        self.hidden = tuple(int(h) for h in hidden)
        self.actor = MLP("actor", (self.obs_dim, *self.hidden, self.n_actions), norm=False, act="tanh")
        self.critic = MLP("critic", (self.obs_dim, *self.hidden, 1), norm=False, act="tanh")
        self.P = Params(merge_shapes(self.actor.shapes(), self.critic.shapes()), dtype)
        if rng is not None:
            self.actor.init(self.P, rng, init="orthogonal", gains=HIDDEN_GAIN, out_gain=ACTOR_OUT_GAIN)
            self.critic.init(self.P, rng, init="orthogonal", gains=HIDDEN_GAIN, out_gain=CRITIC_OUT_GAIN)

    def config(self):
        return {"obs_dim": self.obs_dim, "hidden": list(self.hidden), "n_actions": self.n_actions}

    def forward(self, P, F):
        """F (dim, N) -> logits (A, N), value (N,), cache"""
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
        """f (B, dim) -> action (B,), log pi(action) (B,), V(f) (B,); the argmax or a sample."""
        _check(deterministic or rng is not None, "rng",
               "a stochastic policy (act) needs an np.random.Generator")
        logits, value, _ = self.forward(self.P, f.T)              # (A, B), (B,)
        logp = log_softmax(logits)
        a = logits.argmax(axis=0) if deterministic else sample_categorical(np.exp(logp), rng)
        return a, logp[a, np.arange(len(a))], value

    def save(self, path):
        save_params(path, self.P, self.KIND, self.config())

    @classmethod
    def load(cls, path, obs_dim, hidden=PPOConfig.hidden, n_actions=5):
        """Load a policy saved by save(); raises ValueError if it was made with another shape."""
        net = cls(obs_dim, hidden, n_actions)
        net.P = load_params(path, cls.KIND, net.config())
        return net


def ppo_loss(net, P, batch, cfg):
    """The PPO loss of a minibatch, its gradient into P.grad (zeroed first) -> (loss, P.grad, stats). batch:
    "feat" (N, dim), "action" (N,), "logp" (N,) log pi_old(a), "adv" (N,) advantages, "ret" (N,) returns."""
    F, a = batch["feat"].T, batch["action"]                   # F (dim, N): columns
    N, c, cols = len(a), cfg.clip_coef, np.arange(len(a))
    logits, v, cache = net.forward(P, F)                       # (A, N), (N,)
    logp_all = log_softmax(logits)                             # (A, N)
    p = np.exp(logp_all)
    logratio = logp_all[a, cols] - batch["logp"]               # (N,)
    ratio = np.exp(logratio)                                   # r = pi / pi_old
    adv = batch["adv"]
    if cfg.norm_adv:
        adv = (adv - adv.mean()) / (adv.std() + ADV_EPS)
    pg1 = -adv * ratio
    pg2 = -adv * np.clip(ratio, 1 - c, 1 + c)
    pg_loss = np.maximum(pg1, pg2).mean()                      # -L_clip
    entropy_i = -(p * logp_all).sum(axis=0)                    # (N,)
    entropy = entropy_i.mean()
    err = v - batch["ret"]                                     # (N,) V - R
    v_loss = 0.5 * (err * err).mean()
    loss = pg_loss - cfg.ent_coef * entropy + cfg.vf_coef * v_loss
    # backward: where the clipped term is larger, r is outside [1-c, 1+c] and has no gradient; else d/dr = -A
    dratio = np.where(pg1 >= pg2, -adv, 0.0) / N               # (N,)
    dlogp_a = dratio * ratio                                   # d r / d logp = r
    dlogits = -dlogp_a * p                                     # d logp_a / d z = onehot(a) - p
    dlogits[a, cols] += dlogp_a
    dlogits += (cfg.ent_coef / N) * p * (logp_all + entropy_i)  # dH/dz = -p (log p + H)
    dv = (cfg.vf_coef / N) * err                               # d v_loss / d V = (V - R) / N
    P.zero_grad()
    net.backward(P, dlogits.astype(P.dtype, copy=False), dv.astype(P.dtype, copy=False), cache)
    stats = dict(loss=float(loss), pg_loss=float(pg_loss), v_loss=float(v_loss), entropy=float(entropy),
                 approx_kl=float(((ratio - 1) - logratio).mean()),   # k3 estimator (Schulman)
                 clipfrac=float((np.abs(ratio - 1) > c).mean()))
    return float(loss), P.grad, stats


def compute_gae(rewards, values, dones, last_value, gamma, lam):
    """GAE: rewards, values, dones (T, B), last_value (B,) -> advantages (T, B), returns = adv + values.
      delta_t = r_t + gamma * V_{t+1} * (1 - done_t) - V_t
      A_t     = delta_t + gamma * lam * (1 - done_t) * A_{t+1}
    done_t cuts the chain; a truncated step's bootstrap value is already folded into r_t."""
    rewards, values = np.asarray(rewards), np.asarray(values)
    shapes = (rewards.shape, values.shape, np.shape(dones))
    _check(rewards.ndim == 2 and len(set(shapes)) == 1, "rewards, values and dones", f"not (T, B): {shapes}")
    _check(np.shape(last_value) == rewards.shape[1:], "last_value",
           f"expected (B,) = {rewards.shape[1:]}, got {np.shape(last_value)}")
    not_done = 1.0 - np.asarray(dones, dtype=rewards.dtype)
    adv = np.zeros_like(rewards)
    next_value, next_adv = np.asarray(last_value, dtype=rewards.dtype), np.zeros_like(rewards[0])
    for t in reversed(range(len(rewards))):
        delta = rewards[t] + gamma * next_value * not_done[t] - values[t]
        next_adv = delta + (gamma * lam) * not_done[t] * next_adv
        adv[t] = next_adv
        next_value = values[t]
    return adv, adv + values


class Rollout:
    """Runs the worlds T steps at a time; keeps the state between rollouts (features, episode returns)."""

    def __init__(self, env, extractor, net, cfg, seed, rng):
        self.env, self.fx, self.net, self.cfg, self.rng = env, extractor, net, cfg, rng
        obs = env.reset(seed)
        T, B = cfg.rollout_len, len(obs)
        _check(B == cfg.num_envs, "env", f"has {B} worlds but cfg.num_envs is {cfg.num_envs}")
        extractor.reset(np.ones(B, dtype=bool))
        self.f = extractor(obs)                                   # (B, dim)
        self.feat = np.zeros((T, B, extractor.dim), np.float32)
        self.action = np.zeros((T, B), np.int64)
        self.logp, self.value, self.reward = (np.zeros((T, B), np.float32) for _ in range(3))
        self.done = np.zeros((T, B), bool)
        self.ep_return, self.finished = np.zeros(B), []          # finished: episodes ended in this rollout

    def run(self):
        """Collect T steps; returns the flat batch dict for the update (advantages included)."""
        cfg, fx, net = self.cfg, self.fx, self.net
        self.finished = []
        for t in range(cfg.rollout_len):
            a, logp, v = net.act(self.f, self.rng)
            self.feat[t], self.action[t], self.logp[t], self.value[t] = self.f, a, logp, v
            obs, r, done, info = self.env.step(a)
            fx.observe(info["joint_action"])
            self.ep_return += r
            r = (cfg.reward_scale * r).astype(np.float32)
            if done.any():
                # A time limit is no property of the state: a truncated step's TD target is r + gamma V(final)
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


def train(env, extractor, cfg=PPOConfig(), seed=0, verbose=True, run_name="ppo", curve_path=None, policy=None):
    """Train a fresh actor-critic (or go on training `policy`, as the Dyna loop does) on the features
    `extractor` makes of env (cfg.num_envs worlds); `seed` resets env and drives init, sampling, shuffling.
    -> (policy, history: per-update columns, run, seed, config)"""
    _check(isinstance(cfg, PPOConfig), "cfg", f"expected a PPOConfig, got {type(cfg).__name__}")
    _check(policy is None or (isinstance(policy, ActorCritic) and policy.obs_dim == extractor.dim), "policy",
           f"expected None or an ActorCritic on {extractor.dim} features, got {policy!r}")
    rng = np.random.default_rng(seed)
    net = ActorCritic(extractor.dim, cfg.hidden, cfg.n_actions, rng=rng) if policy is None else policy
    opt = Adam(net.P, lr=cfg.lr, eps=cfg.adam_eps)
    roll = Rollout(env, extractor, net, cfg, seed, rng)
    cols = ("env_steps", "mean_return", "episodes", "approx_kl", "clipfrac", "entropy",
            "explained_variance", "pg_loss", "v_loss", "grad_norm", "lr", "time")
    history = {"run": run_name, "seed": seed, "config": asdict(cfg), **{k: [] for k in cols}}
    t0, n_up, mb = time.perf_counter(), cfg.num_updates, cfg.batch_size // cfg.minibatches
    for u in range(n_up):
        if cfg.anneal_lr:
            opt.lr = linear_schedule(cfg.lr, 0.0, u / n_up)
        batch = roll.run()
        check_finite(batch["ret"], f"{run_name}: value targets", u)
        sums = {}
        for _ in range(cfg.epochs):                         # epochs of minibatch Adam steps
            order = rng.permutation(cfg.batch_size)
            for k in range(cfg.minibatches):
                idx = order[k * mb:(k + 1) * mb]
                loss, _, stats = ppo_loss(net, net.P, {key: x[idx] for key, x in batch.items()}, cfg)
                check_finite(loss, f"{run_name}: PPO loss", u)
                stats["grad_norm"] = clip_grad_norm(net.P, cfg.max_grad_norm)
                check_finite(stats["grad_norm"], f"{run_name}: PPO gradient norm", u)
                opt.step()
                sums = {key: sums.get(key, 0.0) + val for key, val in stats.items()}
        ret = batch["ret"]                   # explained variance: 1 is a perfect critic, 0 a constant
        ev = float("nan") if ret.var() == 0 else float(1 - (ret - batch["value"]).var() / ret.var())
        row = {"env_steps": (u + 1) * cfg.batch_size, "episodes": len(roll.finished),
               "mean_return": float(np.mean(roll.finished)) if roll.finished else float("nan"),
               "explained_variance": ev, "lr": opt.lr, "time": time.perf_counter() - t0,
               **{key: val / (cfg.epochs * cfg.minibatches) for key, val in sums.items()}}
        for k in cols:
            history[k].append(row[k])
        if verbose and (u % max(1, n_up // 20) == 0 or u == n_up - 1):
            eta = row["time"] / (u + 1) * (n_up - u - 1)
            print(f"[{run_name}] update {u + 1}/{n_up} steps {row['env_steps']:,} "
                  f"return {row['mean_return']:6.2f} kl {row['approx_kl']:.4f} clip {row['clipfrac']:.3f} "
                  f"ent {row['entropy']:.3f} ev {row['explained_variance']:.3f} loss {row['loss']:.4f} "
                  f"| {row['env_steps'] / row['time']:,.0f} steps/s, ETA {eta:.0f}s", flush=True)
    if curve_path is not None:
        save_curve(history, curve_path)
    return net, history


def evaluate(policy, env, extractor, n_episodes=200, seed=12345, deterministic=True):
    """n_episodes held-out returns (env reset with `seed`, in the order they end), argmax or sampled actions.
    env: a batched env or a factory num_envs -> env (one world per episode, or extractor.num_envs).
    -> {"mean", "ci95" (normal half-width), "returns" (n,)}"""
    _check(_is_int(n_episodes) and n_episodes >= 2, "n_episodes", f"expected an integer >= 2: {n_episodes!r}")
    if isinstance(env, type) or not hasattr(env, "step"):     # a class or a factory
        env = env(int(getattr(extractor, "num_envs", n_episodes)))
    rng = np.random.default_rng([seed, 1])
    obs = env.reset(seed)
    extractor.reset(np.ones(len(obs), dtype=bool))
    f, ep_return, returns = extractor(obs), np.zeros(len(obs)), []
    while len(returns) < n_episodes:
        obs, r, done, info = env.step(policy.act(f, rng, deterministic)[0])
        extractor.observe(info["joint_action"])
        ep_return += r
        returns.extend(ep_return[done].tolist())              # the episodes that ended (maybe none)
        ep_return[done] = 0.0
        extractor.reset(done)
        f = extractor(obs)
    returns = np.array(returns[:n_episodes])
    mean, ci95 = mean_ci(returns)
    return {"mean": mean, "ci95": ci95, "returns": returns}


def held_out_return(policy, n_episodes, seed, physics):
    """The mean return of a policy on raw observations in n_episodes benchmark episodes reset(seed)."""
    import envs
    bench = functools.partial(envs.Benchmark, physics=physics)
    return evaluate(policy, bench, RawFeatures(envs.Benchmark.obs_dim), n_episodes, seed)["mean"]


def save_curve(history, path, references=REFERENCES):
    """Write train()'s history (or a list) to path .json, .png (with the reference lines), or both (any other
    ending: path + ".json" and path + ".png"). Returns the paths written."""
    path = os.fspath(path)
    paths = [path] if os.path.splitext(path)[1] in (".json", ".png") else [path + ".json", path + ".png"]
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if paths[0].endswith(".json"):
        with open(paths[0], "w") as fh:
            json.dump(history, fh, indent=1, default=float)
    if paths[-1].endswith(".png"):
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(7, 4.2))
        for h in [history] if isinstance(history, dict) else history:
            x, y = np.array(h["env_steps"], float), np.array(h["mean_return"], float)
            ok = np.isfinite(y)                  # updates in which no episode ended have no return
            ax.plot(x[ok], y[ok], lw=1.0, alpha=0.85, label=f"{h['run']} (seed {h['seed']})")
        for (name, y), style in zip(references.items(), (":", "--", "-.", "-")):
            ax.axhline(y, color="k", ls=style, lw=1, label=name)
        ax.set(xlabel="environment steps", ylabel="mean return of the episodes ending in the update")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
        fig.tight_layout()
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths

