"""Tests of learning in imagination: the Dream environment and the Dyna loop."""
import numpy as np
import pytest

import envs
import ppo
import smawm
from extensions import dream, mpc, planner


def _random_data(n_episodes=6, seed=0, physics="paper"):
    policy = ppo.ActorCritic(10, (8,), rng=np.random.default_rng(seed))
    return dream.collect(policy, n_episodes, seed, physics)[0]


@pytest.mark.parametrize("physics", envs.PHYSICS)
def test_dream_of_the_simulator_is_the_benchmark(physics):
    bench = envs.Benchmark(num_envs=4, eps=0.0, physics=physics)
    obs = bench.reset(3)
    e = bench.env
    starts = {"p_pos": e.p_pos.copy(), "p_vel": e.p_vel.copy(), "goal": e.goal.copy()}
    world = dream.Dream(mpc.SimulatorModel(eps=0.0, physics=physics), starts, 4, horizon=7, shuffle=False)
    np.testing.assert_array_equal(world.reset(0), obs)
    rng = np.random.default_rng(0)
    for t in range(7):
        a = rng.integers(0, 5, 4)
        want, reward, _, info = bench.step(a)
        got, r, done, got_info = world.step(a)
        np.testing.assert_array_equal(got_info["joint_action"], info["joint_action"])
        np.testing.assert_allclose(r, reward, rtol=0, atol=1e-12)
        assert done.all() == (t == 6)
        np.testing.assert_array_equal(got_info["final_obs"] if t == 6 else got, want)
    np.testing.assert_array_equal(got, obs)                    # cut: the same start rows again


def _planner(seed=0):
    model = planner.PlannerSMAWM(planner.PlannerConfig(rollout_steps=1), seed=seed)
    return mpc.SMAWMModel(model, mpc.Head(10, "ce", n_groups=2, others=[0, 2], seed=seed))


def test_dream_reward_is_obs_reward_of_its_observation_and_starts_are_real():
    data = _random_data()
    np.testing.assert_array_equal(data["next_obs"][:, :-1], data["obs"][:, 1:])       # one episode per row
    np.testing.assert_allclose(mpc.obs_reward(data["next_obs"].astype(np.float64)), data["rewards"], atol=1e-5)
    starts = dream.starts_from(data)
    assert len(starts["obs"]) == 6 * envs.BENCH_STEPS
    np.testing.assert_array_equal(starts["prev_obs"][1], data["obs"][0, 0])
    np.testing.assert_array_equal(starts["prev_actions"][1], data["actions"][0, 0])
    first = np.arange(6) * envs.BENCH_STEPS                  # every episode's first step: o_{-1} = o_0, "none"
    np.testing.assert_array_equal(starts["prev_obs"][first], data["obs"][:, 0])
    np.testing.assert_array_equal(starts["prev_actions"][first], 0)
    np.testing.assert_array_equal(starts["prev_obs"][first + 5], data["obs"][:, 4])
    world = dream.Dream(_planner(), starts, 5, horizon=3, seed=1)
    obs = world.reset(1)
    assert any(np.array_equal(o, row) for o in obs for row in starts["obs"][:600])   # a real observation
    for t in range(3):
        obs, r, done, info = world.step(np.arange(5) % 5)
        seen = info["final_obs"] if done[0] else obs
        np.testing.assert_allclose(r, mpc.obs_reward(seen.astype(np.float64)), rtol=1e-6)
    assert done.all()


def test_ppo_trains_in_the_dream_and_bad_input_is_refused():
    world = dream.Dream(_planner(), dream.starts_from(_random_data(2)), 16, horizon=5)
    cfg = ppo.PPOConfig(num_envs=16, rollout_len=8, total_steps=256, minibatches=2)
    net, hist = ppo.train(world, ppo.RawFeatures(10), cfg, verbose=False)
    again, _ = ppo.train(world, ppo.RawFeatures(10), cfg, verbose=False, policy=net)
    assert again is net and hist["episodes"][-1] > 0
    with pytest.raises(ValueError, match="shuffle"):
        dream.Dream(_planner(), dream.starts_from(_random_data(2)), 16, shuffle=False)
    with pytest.raises(ValueError, match="DynaConfig.reward"):
        dream.DynaConfig(model="wm", reward="learned")
    with pytest.raises(ValueError, match="first_episodes"):
        dream.DynaConfig(real_steps=500, first_episodes=10)
    with pytest.raises(ValueError, match="policy"):
        ppo.train(world, ppo.RawFeatures(10), cfg, verbose=False, policy=ppo.ActorCritic(3, (4,)))


TINY = dream.DynaConfig(real_steps=1000, first_episodes=4, episodes=3, dream_steps=512, first_epochs=1,
                        epochs=1, head_epochs=1, gap_episodes=4,
                        ppo_cfg=ppo.PPOConfig(num_envs=16, rollout_len=16, minibatches=2))


@pytest.mark.parametrize("model", ["smawm", "wm"])
def test_the_loop_counts_every_real_step(model, monkeypatch):
    taken = []
    step = envs.Benchmark.step
    monkeypatch.setattr(envs.Benchmark, "step", lambda self, a: taken.append(self.num_envs) or step(self, a))
    monkeypatch.setattr(dream, "real_and_imagined", lambda *a: (0.0, 0.0))     # held-out episodes: none here
    cfg = dream.DynaConfig(**{**TINY.__dict__, "model": model})
    _, hist = dream.train(cfg, seed=0, verbose=False)
    assert cfg.n_iterations == 3 == len(hist["real_steps"])                  # 4 + 3 + 3 episodes
    assert hist["real_steps"][-1] == sum(taken) == 1000
    assert np.all(np.diff(hist["real_steps"]) == 300)


def test_a_policy_trained_in_imagination_beats_random():
    """30 real episodes, one model, 32k imagined steps (seeds 0, 1, 2 scored 44, 46, 41; random 14)."""
    cfg = dream.DynaConfig(real_steps=3000, first_episodes=30, dream_steps=32_768, first_epochs=20,
                           head_epochs=5, gap_episodes=20, horizon=10,
                           ppo_cfg=ppo.PPOConfig(num_envs=64, rollout_len=32))
    w = 32
    net = planner.PlannerConfig(hidden=(w, w), gnn_hidden=(w, w), message_dim=w, rollout_steps=1)
    models = dream.Models(net, smawm.TrainConfig(batch_size=32))
    policy, hist = dream.train(cfg, models, seed=0, verbose=False)
    ours = ppo.evaluate(policy, envs.Benchmark, ppo.RawFeatures(10), 100, seed=123)["mean"]
    random = envs.evaluate(envs.scripted_policy("random", np.random.default_rng(1)), 100, seed=123).mean()
    assert hist["real_steps"] == [3000]
    assert ours > random + 10, (ours, random)


def test_test_and_validation_episodes_never_meet_each_other_or_training_data():
    """Every episode seed a run may reset with, by its use: final numbers come from test episodes used for
    nothing else, choices from validation episodes, and neither is ever learned from."""
    import run_all
    from extensions import planning
    test_runs = range(ppo.VALIDATION_SEED)
    validation_runs = range(ppo.VALIDATION_SEED, ppo.MAX_RUN_SEED + 1)
    iterations = range(envs.BENCH_STEPS)          # a loop collects at most one episode batch per iteration

    def uses(seeds):
        return {"final": {ppo.eval_seed(s) for s in seeds},
                "curve": {ppo.CURVE_SEED_BASE + s for s in seeds},
                "collect": {dream.COLLECT_SEED_BASE + 1000 * s + i for s in seeds for i in iterations}}
    datasets = {*run_all.DATA_SEEDS.values(), planning.PLANNER_DATA_SEEDS["explore"], run_all.HELDOUT_SEED}
    test, validation = uses(test_runs), uses(validation_runs)
    named = {"datasets": datasets, **{f"test {k}": v for k, v in test.items()},
             **{f"validation {k}": v for k, v in validation.items()}}
    for (a, sa), (b, sb) in [(x, y) for i, x in enumerate(named.items()) for y in list(named.items())[i + 1:]]:
        assert not sa & sb, f"{a} and {b} share episode seeds {sorted(sa & sb)[:5]}"
    assert ppo.eval_seed(0) == ppo.TEST_SEED_BASE and ppo.eval_seed(100) == ppo.VALIDATION_SEED_BASE + 100
    for bad in (-1, ppo.MAX_RUN_SEED + 1, 1.5):
        with pytest.raises(ValueError, match="seed"):
            ppo.eval_seed(bad)


def test_the_loop_warm_starts_on_all_data_so_far_caps_the_budget_and_measures_on_curve_episodes(monkeypatch):
    """real_steps 950: 4 + 3 episodes, then only 2 fit the budget; SMAWM is built once and refitted on
    every episode so far; the gap is measured on the curve's episodes, never the final ones."""
    fits, gaps, built = [], [], []
    fit = smawm.fit
    monkeypatch.setattr(smawm, "fit", lambda model, data, *a, **k: fits.append((model, len(data["obs"])))
                        or fit(model, data, *a, **k))
    init = smawm.SMAWM.__init__
    monkeypatch.setattr(smawm.SMAWM, "__init__", lambda self, *a, **k: built.append(self) or init(self, *a, **k))
    monkeypatch.setattr(dream, "real_and_imagined", lambda policy, stepper, n, seed, physics:
                        gaps.append(seed) or (0.0, 0.0))
    cfg = dream.DynaConfig(**{**TINY.__dict__, "real_steps": 950})
    _, hist = dream.train(cfg, seed=3, verbose=False)
    assert hist["real_steps"] == [400, 700, 900]                      # the last collection capped
    assert [n for _, n in fits] == [4, 7, 9]                          # all the episodes so far
    assert len({id(m) for m, _ in fits}) == 1 and fits[0][0] in built   # one model, warm-started
    assert sum(isinstance(m, smawm.SMAWM) for m in built) == 1
    assert gaps == [ppo.CURVE_SEED_BASE + 3] * 3 and ppo.eval_seed(3) not in gaps
