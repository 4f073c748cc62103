"""Tests of ppo.py: the hand-written gradient of the PPO loss, GAE, the rollout's
extractor protocol and truncation bootstrap, learning on the benchmark,
determinism, config checks, save/load, evaluation and the curve files."""
import json
import os

import numpy as np
import pytest

import envs
import ppo
from smawm import grad_check

GRAD_TOL = 1e-6


# ----------------------------------------------------------------------------------
# A toy batched env with the benchmark's interface, and a recording extractor
# ----------------------------------------------------------------------------------

class ToyLine:
    """B points on a line, each moving towards its own target; 1 learner + 1 idle agent.
    obs = [target - pos, pos]; action 1 left, 2 right, else stay; reward -|target - pos|.
    Fixed-length episodes, auto-reset, info["joint_action"] and info["final_obs"]."""
    obs_dim = 2

    def __init__(self, num_envs, max_steps=3, nan_reward_at=None):
        self.num_envs, self.max_steps, self.nan_reward_at = num_envs, max_steps, nan_reward_at
        self.rng, self.steps, self.final_obs = np.random.default_rng(), 0, []

    def _new_episode(self):
        self.pos = self.rng.uniform(-1, 1, self.num_envs)
        self.target = self.rng.uniform(-1, 1, self.num_envs)
        self.t = 0

    def _obs(self):
        return np.stack([self.target - self.pos, self.pos], axis=1).astype(np.float32)

    def reset(self, seed=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._new_episode()
        return self._obs()

    def step(self, action):
        action = np.asarray(action)
        self.pos = self.pos + 0.2 * ((action == 2).astype(float) - (action == 1))
        self.t += 1
        self.steps += 1
        reward = -np.abs(self.target - self.pos)
        if self.steps == self.nan_reward_at:
            reward[0] = np.nan
        done = np.full(self.num_envs, self.t >= self.max_steps)
        info = {"joint_action": np.stack([action, np.zeros_like(action)], axis=1)}
        obs = self._obs()
        if done[0]:
            info["final_obs"] = obs
            self.final_obs.append(obs)
            self._new_episode()
            obs = self._obs()
        return obs, reward, done, info


class Recorder(ppo.RawFeatures):
    """Raw features that log every protocol call."""

    def __init__(self, obs_dim):
        super().__init__(obs_dim)
        self.log = []

    def reset(self, mask):
        self.log.append(("reset", bool(np.all(mask)), len(mask)))

    def observe(self, joint_action):
        self.log.append(("observe", joint_action.shape))

    def __call__(self, obs):
        self.log.append(("call", len(obs)))
        return super().__call__(obs)


def small_cfg(**kw):
    base = dict(num_envs=4, rollout_len=4, total_steps=16, epochs=2, minibatches=2)
    base.update(kw)
    return ppo.PPOConfig(**base)


# ----------------------------------------------------------------------------------
# The loss and its gradient
# ----------------------------------------------------------------------------------

def make_batch(net, P, rng, N=64):
    """A float64 batch whose old policy / old values are offset from the current ones,
    so that both sides of every clip are visited."""
    f = rng.standard_normal((N, net.obs_dim))
    logits, v, _ = net.forward(P, f.T)                         # (A, N), (N,)
    logp = ppo.log_softmax(logits)
    a = rng.integers(0, net.n_actions, N)
    return {"feat": f, "action": a, "logp": logp[a, np.arange(N)] + rng.normal(0, 0.4, N),
            "value": v + rng.normal(0, 0.4, N), "adv": rng.standard_normal(N) + 0.3,
            "ret": v + rng.standard_normal(N)}


def test_ppo_loss_grad_check():
    rng = np.random.default_rng(1)
    cfg = small_cfg(ent_coef=0.05, vf_coef=0.7)
    net = ppo.ActorCritic(6, (7, 5), 5, rng=rng)
    P = net.P.astype(np.float64)
    P.flat[...] += rng.normal(0, 0.3, P.flat.size)     # away from the near-uniform init
    batch = make_batch(net, P, rng)
    _, _, stats = ppo.ppo_loss(net, P, batch, cfg)
    assert 0.15 < stats["clipfrac"] < 0.85                # both sides of the ratio clip
    errors = grad_check(lambda Q: ppo.ppo_loss(net, Q, batch, cfg)[:2], P)
    assert set(errors) == set(P.names())
    assert max(errors.values()) <= GRAD_TOL, errors


def test_ppo_loss_forward_matches_the_textbook_formula():
    rng = np.random.default_rng(2)
    cfg = small_cfg(ent_coef=0.03, norm_adv=False)
    net = ppo.ActorCritic(4, (8,), 5, rng=rng)
    P = net.P.astype(np.float64)
    P.flat[...] += rng.normal(0, 0.5, P.flat.size)
    batch = make_batch(net, P, rng, N=32)
    loss, _, stats = ppo.ppo_loss(net, P, batch, cfg)
    # One sample at a time, as the paper writes it: L = -min(r A, clip(r) A) ...
    logits, v, _ = net.forward(P, batch["feat"].T)
    total, c = 0.0, cfg.clip_coef
    for i in range(32):
        p = np.exp(logits[:, i] - logits[:, i].max())
        p /= p.sum()
        r = p[batch["action"][i]] / np.exp(batch["logp"][i])
        A = batch["adv"][i]
        surrogate = min(r * A, min(max(r, 1 - c), 1 + c) * A)
        v_loss = 0.5 * (v[i] - batch["ret"][i]) ** 2
        entropy = -np.sum(p * np.log(p))
        total += -surrogate + cfg.vf_coef * v_loss - cfg.ent_coef * entropy
    assert loss == pytest.approx(total / 32, rel=1e-12)
    assert stats["entropy"] <= np.log(5)


def test_advantages_are_normalized_per_minibatch_by_the_exact_formula():
    """norm_adv: the loss of a minibatch with advantages A is the loss, unnormalized, of
    (A - mean(A)) / (std(A) + ADV_EPS), std over the minibatch (ddof 0): the same value,
    stats and gradient. So the update is blind to the scale and offset of A."""
    rng = np.random.default_rng(30)
    net = ppo.ActorCritic(6, (7, 5), 5, rng=rng)
    P = net.P.astype(np.float64)
    P.flat[...] += rng.normal(0, 0.3, P.flat.size)
    batch = make_batch(net, P, rng)
    A = 3.0 * batch["adv"] + 2.0                         # mean and std far from 0 and 1
    assert ppo.PPOConfig().norm_adv is True

    def run(adv, norm_adv):
        loss, _, stats = ppo.ppo_loss(net, P, dict(batch, adv=adv), small_cfg(norm_adv=norm_adv))
        return loss, P.grad_flat.copy(), stats              # a copy: the next call overwrites P.grad

    loss, grad, stats = run(A, True)
    loss_hand, grad_hand, stats_hand = run((A - A.mean()) / (A.std() + ppo.ADV_EPS), False)
    assert loss == pytest.approx(loss_hand, rel=1e-12) and stats == pytest.approx(stats_hand, rel=1e-12)
    np.testing.assert_allclose(grad, grad_hand, rtol=1e-12, atol=1e-15)
    _, grad_scaled, _ = run(100.0 * A - 7.0, True)
    np.testing.assert_allclose(grad_scaled, grad, rtol=1e-7, atol=1e-12)
    _, grad_raw, _ = run(A, False)                        # the formula is not a no-op here
    assert not np.allclose(grad_raw, grad, rtol=1e-3)


def test_sample_categorical_frequencies():
    rng = np.random.default_rng(3)
    p = np.tile(np.array([[0.1], [0.2], [0.3], [0.4], [0.0]], np.float32), (1, 200_000))   # (A, N)
    a = ppo.sample_categorical(p, rng)
    freq = np.bincount(a, minlength=5) / len(a)
    assert np.abs(freq - p[:, 0]).max() < 0.004           # ~4 standard errors
    assert freq[4] == 0


# ----------------------------------------------------------------------------------
# GAE
# ----------------------------------------------------------------------------------

def test_gae_hand_computed_with_episode_boundaries():
    gamma, lam = 0.9, 0.5                                   # gamma * lam = 0.45
    rewards = np.array([[1, 0], [2, 0], [3, 0], [4, 1]], dtype=np.float64)       # (T=4, B=2)
    values = np.array([[0.5, 0], [1.0, 0], [1.5, 0], [2.0, 0]])
    dones = np.array([[0, 0], [1, 0], [0, 0], [0, 1]], dtype=bool)  # world 0 ends at t=1, world 1 at t=3
    last_value = np.array([3.0, 10.0])                      # world 1's must be ignored: it just ended
    adv, ret = ppo.compute_gae(rewards, values, dones, last_value, gamma, lam)
    # world 0, backwards:
    #   t=3: delta = 4 + 0.9*3.0 - 2.0 = 4.7                     A = 4.7
    #   t=2: delta = 3 + 0.9*2.0 - 1.5 = 3.3                     A = 3.3 + 0.45*4.7 = 5.415
    #   t=1: done -> delta = 2 - 1.0 = 1.0, chain cut            A = 1.0
    #   t=0: delta = 1 + 0.9*1.0 - 0.5 = 1.4                     A = 1.4 + 0.45*1.0 = 1.85
    # world 1: t=3 done -> A = 1; then A = 0.45, 0.2025, 0.091125
    expected = np.array([[1.85, 0.091125], [1.0, 0.2025], [5.415, 0.45], [4.7, 1.0]])
    np.testing.assert_allclose(adv, expected, rtol=1e-12)
    np.testing.assert_allclose(ret, expected + values, rtol=1e-12)


def test_gae_lambda_one_is_the_discounted_return():
    rng = np.random.default_rng(4)
    r, v = rng.standard_normal((6, 3)), rng.standard_normal((6, 3))
    last = rng.standard_normal(3)
    _, ret = ppo.compute_gae(r, v, np.zeros((6, 3), bool), last, 0.8, 1.0)
    mc = last.copy()
    for t in reversed(range(6)):
        mc = r[t] + 0.8 * mc
        np.testing.assert_allclose(ret[t], mc, rtol=1e-12)


def test_gae_rejects_bad_shapes():
    with pytest.raises(ValueError, match="last_value"):
        ppo.compute_gae(np.zeros((4, 2)), np.zeros((4, 2)), np.zeros((4, 2), bool), np.zeros(3), 0.9, 0.9)
    with pytest.raises(ValueError, match="rewards, values and dones"):
        ppo.compute_gae(np.zeros((4, 2)), np.zeros((4, 3)), np.zeros((4, 2), bool), np.zeros(2), 0.9, 0.9)


# ----------------------------------------------------------------------------------
# Rollout: the extractor protocol and truncation
# ----------------------------------------------------------------------------------

def test_rollout_follows_the_extractor_protocol():
    cfg = small_cfg(num_envs=3, rollout_len=4, total_steps=12, minibatches=3)
    env, fx = ToyLine(3, max_steps=3), Recorder(2)
    rng = np.random.default_rng(5)
    roll = ppo.Rollout(env, fx, ppo.ActorCritic(2, (4,), 5, rng=rng), cfg, seed=0, rng=rng)
    batch = roll.run()
    step = [("observe", (3, 2)), ("reset", False, 3), ("call", 3)]
    end = [("observe", (3, 2)), ("call", 3), ("reset", True, 3), ("call", 3)]  # final obs, reset, new obs
    assert fx.log == [("reset", True, 3), ("call", 3)] + step + step + end + step
    assert roll.done[:, 0].tolist() == [False, False, True, False]
    assert batch["feat"].shape == (12, 2) and batch["feat"].dtype == np.float32
    assert roll.finished and len(roll.finished) == 3


def test_truncation_bootstraps_from_the_final_observation():
    rollouts = {}
    for mode in ("bootstrap", "no value at the cut"):
        cfg = small_cfg(num_envs=3, rollout_len=4, total_steps=12, minibatches=3)
        rng = np.random.default_rng(6)
        net = ppo.ActorCritic(2, (4,), 5, rng=rng)
        env = ToyLine(3, max_steps=3)
        roll = ppo.Rollout(env, ppo.RawFeatures(2), net, cfg, seed=0, rng=rng)
        if mode != "bootstrap":          # V(final_obs) = 0: the reward a terminal step would get
            roll.net = type("NoFinalValue", (), {"act": net.act, "value": lambda self, f: np.zeros(len(f))})()
        roll.run()
        rollouts[mode] = (roll, net, env)
    (rb, net, env), (rt, _, _) = rollouts["bootstrap"], rollouts["no value at the cut"]
    assert np.array_equal(rb.action, rt.action)          # the bootstrap draws nothing
    diff = rb.reward - rt.reward
    assert np.all(diff[[0, 1, 3]] == 0)
    np.testing.assert_allclose(diff[2], 0.99 * net.value(env.final_obs[0]), rtol=1e-5, atol=1e-6)
    assert np.abs(diff[2]).min() > 0


def test_non_finite_reward_stops_the_run_naming_it():
    env = ToyLine(4, max_steps=3, nan_reward_at=2)
    with pytest.raises(FloatingPointError, match="toy-nan"):
        ppo.train(env, ppo.RawFeatures(2), small_cfg(), seed=0, verbose=False, run_name="toy-nan")


# ----------------------------------------------------------------------------------
# Learning, determinism
# ----------------------------------------------------------------------------------

def test_short_training_beats_the_untrained_policy_on_the_benchmark():
    cfg = ppo.PPOConfig(total_steps=65_536)                  # 8 updates of the default config
    fx = ppo.RawFeatures(envs.Benchmark.obs_dim)
    untrained = ppo.ActorCritic(fx.dim, cfg.hidden, rng=np.random.default_rng(0))  # train()'s init
    policy, history = ppo.train(envs.Benchmark(cfg.num_envs), fx, cfg, seed=0, verbose=False)
    before = ppo.evaluate(untrained, envs.Benchmark, fx, 400, seed=777, deterministic=False)
    after = ppo.evaluate(policy, envs.Benchmark, fx, 400, seed=777, deterministic=False)
    noise = np.hypot(before["ci95"], after["ci95"])
    assert after["mean"] - before["mean"] > max(15.0, 4 * noise), (before["mean"], after["mean"], noise)
    assert len(history["env_steps"]) == 8 and history["env_steps"][-1] == 65_536
    for k in ("mean_return", "approx_kl", "clipfrac", "entropy", "explained_variance"):
        assert len(history[k]) == 8


def test_training_is_deterministic_for_a_seed():
    cfg = ppo.PPOConfig(num_envs=16, rollout_len=64, total_steps=2048, minibatches=2, epochs=2)
    fx = ppo.RawFeatures(envs.Benchmark.obs_dim)
    runs = [ppo.train(envs.Benchmark(16), fx, cfg, seed=s, verbose=False) for s in (3, 3, 4)]
    (p1, h1), (p2, h2), (p3, _) = runs
    assert np.array_equal(p1.P.flat, p2.P.flat)
    for k in ("approx_kl", "mean_return", "entropy", "explained_variance"):
        np.testing.assert_array_equal(h1[k], h2[k])          # NaN (no episode ended yet) equals NaN
    assert h1["episodes"] == [0, 16]                         # an episode ended: its return is compared too
    assert not np.array_equal(p1.P.flat, p3.P.flat)


# ----------------------------------------------------------------------------------
# Config, save/load, evaluation, curves
# ----------------------------------------------------------------------------------

@pytest.mark.parametrize("kw, field", [
    (dict(num_envs=0), "num_envs"), (dict(num_envs=True), "num_envs"), (dict(lr=-1e-3), "lr"),
    (dict(num_envs=10, rollout_len=10, minibatches=3), "minibatches"), (dict(gamma=0.0), "gamma"),
    (dict(gae_lambda=1.5), "gae_lambda"), (dict(clip_coef=0.0), "clip_coef"), (dict(hidden=(32, 0)), "hidden"),
    (dict(ent_coef=-0.1), "ent_coef"),
    (dict(total_steps=100), "total_steps"), (dict(lr=float("nan")), "lr")])
def test_bad_config_raises_naming_the_field(kw, field):
    with pytest.raises(ValueError, match=rf"PPOConfig\.{field}"):
        ppo.PPOConfig(**kw)


def test_config_accepts_hidden_as_a_list():
    assert ppo.PPOConfig(hidden=[16, 16]).hidden == (16, 16)


def test_policy_save_load_roundtrip(tmp_path):
    net = ppo.ActorCritic(10, (8, 8), rng=np.random.default_rng(7))
    path = tmp_path / "policy.npz"
    net.save(path)
    back = ppo.ActorCritic.load(path, 10, (8, 8))
    f = np.random.default_rng(8).standard_normal((5, 10)).astype(np.float32)
    assert np.array_equal(net.act(f, deterministic=True)[0], back.act(f, deterministic=True)[0])
    assert np.array_equal(net.P.flat, back.P.flat)
    with pytest.raises(ValueError, match="config"):
        ppo.ActorCritic.load(path, 10, (16, 16))
    with pytest.raises(ValueError, match="rng"):
        net.act(f, deterministic=False)


def test_evaluate_is_reproducible_and_held_out():
    net = ppo.ActorCritic(2, (4,), rng=np.random.default_rng(9))
    made = []

    def factory(n):
        made.append(n)
        return ToyLine(n, max_steps=3)

    r1 = ppo.evaluate(net, factory, ppo.RawFeatures(2), 50, seed=11, deterministic=False)
    r2 = ppo.evaluate(net, factory, ppo.RawFeatures(2), 50, seed=11, deterministic=False)
    r3 = ppo.evaluate(net, factory, ppo.RawFeatures(2), 50, seed=12, deterministic=False)
    assert made == [50, 50, 50]                              # one world per episode
    assert np.array_equal(r1["returns"], r2["returns"]) and not np.array_equal(r1["returns"], r3["returns"])
    assert r1["mean"] == pytest.approx(r1["returns"].mean())
    assert r1["ci95"] == pytest.approx(1.96 * r1["returns"].std(ddof=1) / np.sqrt(50))
    fixed = ppo.RawFeatures(2)
    fixed.num_envs = 8                                       # an extractor sized for 8 worlds
    r4 = ppo.evaluate(net, factory, fixed, 50, seed=11)
    assert made[-1] == 8 and len(r4["returns"]) == 50
    with pytest.raises(ValueError, match="n_episodes"):
        ppo.evaluate(net, factory, ppo.RawFeatures(2), 1, seed=0)


class ActionLog(ToyLine):
    """ToyLine that keeps every action it is given."""

    def __init__(self, num_envs, **kw):
        super().__init__(num_envs, **kw)
        self.actions = []

    def step(self, action):
        self.actions.append(np.array(action))
        return super().step(action)


def test_evaluate_acts_greedily_by_default():
    """Logits [1, .9, .9, .9, .9] whatever the features: argmax is always action 0,
    a sample is action 0 only ~22% of the time. evaluate (called as run_all calls it)
    must play the argmax."""
    net = ppo.ActorCritic(2, (4,), 5, rng=np.random.default_rng(31))
    out = f"actor.{net.actor.n_layers - 1}"
    net.P[out + ".W"], net.P[out + ".b"] = 0.0, [[1.0], [0.9], [0.9], [0.9], [0.9]]   # b: a column
    made = []

    def factory(n):
        made.append(ActionLog(n, max_steps=3))
        return made[-1]

    res = ppo.evaluate(net, factory, ppo.RawFeatures(2), 40, seed=32)
    played = np.concatenate(made[-1].actions)
    assert len(played) == 40 * 3                          # 40 worlds, 3 steps each
    assert np.all(played == 0), np.bincount(played, minlength=5)
    again = ppo.evaluate(net, factory, ppo.RawFeatures(2), 40, seed=32)
    assert np.array_equal(res["returns"], again["returns"])
    ppo.evaluate(net, factory, ppo.RawFeatures(2), 40, seed=32, deterministic=False)
    assert np.mean(np.concatenate(made[-1].actions) == 0) < 0.5        # what sampling would have played


def test_save_curve_json_and_png(tmp_path):
    _, hist = ppo.train(ToyLine(4), ppo.RawFeatures(2), small_cfg(total_steps=48), seed=0, verbose=False)
    paths = ppo.save_curve(hist, tmp_path / "curve")
    assert [os.path.splitext(p)[1] for p in paths] == [".json", ".png"]
    with open(paths[0]) as fh:
        back = json.load(fh)
    assert back["env_steps"] == [16, 32, 48] and back["config"]["num_envs"] == 4
    with open(paths[1], "rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
