"""Tests of envs.py: MPE2 parity, physics and rewards by hand, experts, the benchmark,
datasets, bad input and rendering. Runs in a few seconds."""
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

import envs

FIXTURE = Path(__file__).parent / "fixtures" / "mpe2_simple_adversary.npz"
TAG_FIXTURE = Path(__file__).parent / "fixtures" / "mpe2_simple_tag.npz"     # dev_record_mpe2.py
FAR = 50.0  # a coordinate far from everything else (no contact)


@pytest.fixture(scope="module")
def fixture():
    with np.load(FIXTURE) as z:
        return {k: z[k] for k in z.files}


def replay(env, pos0, goal, actions):
    """obs0, obs (B, T, D), rewards (B, T, N) from an initial state and recorded actions."""
    env.set_state(pos0, goal=goal)
    obs0 = env.observe_joint()
    obs, rew = [], []
    for t in range(actions.shape[1]):
        o, r, trunc = env.step_joint(actions[:, t])
        obs.append(o)
        rew.append(r)
    return obs0, np.stack(obs, 1), np.stack(rew, 1), trunc


# --------------------------------------------------------------------------- parity
def test_parity_with_mpe2_fixture(fixture):
    assert list(fixture["agents"]) == ["adversary_0", "agent_0", "agent_1"]
    env = envs.make("simple_adversary", num_envs=8, max_steps=100)
    assert [env.observation_dims[a] for a in env.agents] == list(fixture["obs_dims"])
    obs0, obs, rew, trunc = replay(env, fixture["pos0"], fixture["goal"], fixture["actions"])
    assert obs.dtype == np.float32 and rew.dtype == np.float64
    assert np.abs(obs0 - fixture["obs0"]).max() <= 1e-5
    assert np.abs(obs - fixture["obs"]).max() <= 1e-5
    assert np.abs(rew - fixture["rewards"]).max() <= 1e-5
    assert trunc.all()


def test_parity_with_mpe2_simple_tag_fixture():
    with np.load(TAG_FIXTURE) as z:
        f = {k: z[k] for k in z.files}
    assert list(f["agents"]) == ["adversary_0", "adversary_1", "adversary_2", "agent_0"]
    assert (f["rewards"][:, :, 0] > 0).any()          # the recording has touches (contact forces)
    env = envs.make("simple_tag", num_envs=8, max_steps=100)
    obs0, obs, rew, trunc = replay(env, f["pos0"], None, f["actions"])
    assert np.abs(obs0 - f["obs0"]).max() <= 1e-5
    assert np.abs(obs - f["obs"]).max() <= 1e-5
    assert np.abs(rew - f["rewards"]).max() <= 1e-5


def test_batched_and_single_world_runs_agree_exactly(fixture):
    batched = replay(envs.make("simple_adversary", 8, 100), fixture["pos0"], fixture["goal"], fixture["actions"])
    for i in range(8):
        single = replay(envs.make("simple_adversary", 1, 100), fixture["pos0"][i:i + 1],
                        fixture["goal"][i:i + 1], fixture["actions"][i:i + 1])
        for b, s in zip(batched[:3], single[:3]):
            assert np.array_equal(b[i:i + 1], s)


def test_dict_interface_matches_joint(fixture):
    env = envs.make("simple_adversary", 8, 100)
    joint = envs.make("simple_adversary", 8, 100)
    obs = env.set_state(fixture["pos0"], goal=fixture["goal"])
    joint.set_state(fixture["pos0"], goal=fixture["goal"])
    assert {a: o.shape for a, o in obs.items()} == {"adversary_0": (8, 8), "agent_0": (8, 10), "agent_1": (8, 10)}
    for t in range(100):
        acts = {a: fixture["actions"][:, t, i] for i, a in enumerate(env.agents)}
        obs, rew, term, trunc, infos = env.step(acts)
        o, r, tr = joint.step_joint(fixture["actions"][:, t])
        for i, a in enumerate(env.agents):
            assert np.array_equal(obs[a], o[:, env.obs_slices[a]])
            assert np.array_equal(rew[a], r[:, i])
            assert not term[a].any() and np.array_equal(trunc[a], tr)
    assert all(trunc[a].all() for a in env.agents)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(acts)


def test_reset_is_seeded_and_draws_the_right_distributions():
    env = envs.make("simple_adversary", num_envs=4000)
    o1, _ = env.reset(seed=5)
    pos, goal = env.p_pos.copy(), env.goal.copy()
    o2, _ = env.reset(seed=5)
    assert all(np.array_equal(o1[a], o2[a]) for a in env.agents)
    assert np.abs(pos).max() <= 1.0 and np.abs(pos).max() > 0.99
    assert abs(goal.mean() - 0.5) < 0.05 and set(np.unique(goal)) == {0, 1}
    assert not env.p_vel.any() and env.t == 0
    tag = envs.make("simple_tag", num_envs=4000)
    tag.reset(seed=1)
    assert np.abs(tag.p_pos[:, 4:]).max() <= 0.9 and np.abs(tag.p_pos[:, :4]).max() > 0.95


def test_state_views_are_read_only():
    env = envs.make("simple_adversary", num_envs=2)
    env.reset(seed=0)
    assert env.p_pos.shape == (2, 5, 2) and env.p_vel.shape == (2, 5, 2) and env.goal.shape == (2,)
    with pytest.raises(ValueError):
        env.p_pos[0, 0, 0] = 1.0


# --------------------------------------------------------------------------- physics
def adversary_world(p_pos, p_vel=None, goal=0):
    env = envs.make("simple_adversary", num_envs=1)
    env.set_state(np.asarray(p_pos, float)[None],
                  None if p_vel is None else np.asarray(p_vel, float)[None], np.array([goal]))
    return env


def tag_world(p_pos, p_vel=None):
    env = envs.make("simple_tag", num_envs=1)
    env.set_state(np.asarray(p_pos, float)[None], None if p_vel is None else np.asarray(p_vel, float)[None])
    return env


def test_one_force_step_by_hand():
    pos = [[0.0, 0.0], [0.5, -0.5], [-0.5, 0.5], [0.9, 0.9], [-0.9, -0.9]]
    vel = [[0.0, 0.0], [0.2, 0.4], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
    env = adversary_world(pos, vel)
    env.step_joint(np.array([[0, envs.RIGHT, envs.DOWN]]))
    # p += v dt (old velocity), v = 0.75 v + a * 5 * dt
    assert np.allclose(env.p_pos[0, 1], [0.5 + 0.02, -0.5 + 0.04], atol=1e-15)
    assert np.allclose(env.p_vel[0, 1], [0.75 * 0.2 + 0.5, 0.75 * 0.4], atol=1e-15)
    assert np.allclose(env.p_vel[0, 2], [0.0, -0.5], atol=1e-15)
    assert np.allclose(env.p_pos[0, 2], pos[2], atol=0)     # moved with the old velocity, 0
    assert np.array_equal(env.p_pos[0, 0], [0.0, 0.0]) and not env.p_vel[0, 0].any()


def test_damping_without_force():
    vel = [[1.0, -2.0], [0.0, 0.0], [0.0, 0.0], [0, 0], [0, 0]]
    env = adversary_world(np.zeros((5, 2)) + [[0, 0], [1, 1], [-1, 1], [1, -1], [-1, -1]], vel)
    for k in range(1, 4):
        env.step_joint(np.zeros((1, 3), int))
        assert np.allclose(env.p_vel[0, 0], np.array([1.0, -2.0]) * 0.75 ** k, atol=1e-15)
    expected_x = 0.1 * (1 + 0.75 + 0.75 ** 2)                 # positions integrate the old velocities
    assert np.isclose(env.p_pos[0, 0, 0], expected_x, atol=1e-15)


def test_max_speed_clamp_in_simple_tag():
    pos = [[-FAR, 0], [0, FAR], [FAR, 0], [0, -FAR], [3 * FAR, 0], [-3 * FAR, 0]]
    vel = [[3.0, 4.0], [0.1, 0.0], [0, 0], [6.0, -8.0], [0, 0], [0, 0]]
    env = tag_world(pos, vel)
    env.step_joint(np.array([[0, 0, envs.RIGHT, 0]]))
    v = env.p_vel[0]
    assert np.allclose(v[0], [0.6, 0.8], atol=1e-12)           # adversary: speed 3.75 -> 1.0, same direction
    assert np.allclose(v[1], [0.075, 0.0], atol=1e-15)         # below the limit: untouched
    assert np.allclose(v[2], [0.3, 0.0], atol=1e-15)           # accel 3.0 for adversaries
    assert np.allclose(v[3], [0.78, -1.04], atol=1e-12)        # good agent: max speed 1.3
    assert np.allclose(np.linalg.norm(v[[0, 3]], axis=1), [1.0, 1.3])


def test_head_on_contact_pushes_apart_symmetrically():
    pos = [[-0.05, 0.0], [0.05, 0.0], [FAR, FAR], [-FAR, FAR], [FAR, -FAR], [-FAR, -FAR]]
    env = tag_world(pos)
    env.step_joint(np.zeros((1, 4), int))
    v = env.p_vel[0]
    pen = 1e-3 * np.logaddexp(0, -(0.1 - 0.15) / 1e-3)         # dist 0.1, dmin 0.075 + 0.075
    assert np.allclose(v[0], [-100 * pen * 0.1, 0.0], atol=1e-12)  # F dt / m, F = 100 * pen along -x
    assert np.array_equal(v[0], -v[1])                           # equal and opposite
    assert not v[2:].any()


def test_contact_with_a_landmark_moves_only_the_agent():
    pos = [[0.0, 0.2], [FAR, FAR], [-FAR, FAR], [FAR, -FAR], [0.0, 0.0], [-FAR, -FAR]]
    env = tag_world(pos)
    env.step_joint(np.zeros((1, 4), int))
    assert env.p_vel[0, 0, 1] > 0 and env.p_vel[0, 0, 0] == 0   # pushed straight up, away from the obstacle
    assert not env.p_vel[0, 4].any()


def test_coincident_entities_do_not_produce_nan():
    pos = [[0.0, 0.0], [0.0, 0.0], [FAR, FAR], [-FAR, FAR], [FAR, -FAR], [-FAR, -FAR]]
    env = tag_world(pos)
    obs, rew, _ = env.step_joint(np.zeros((1, 4), int))
    assert np.isfinite(obs).all() and np.isfinite(rew).all()


@pytest.mark.parametrize("name", ["simple_adversary", "simple_tag"])
def test_landmarks_never_move(name):
    env = envs.make(name, num_envs=64, max_steps=60)
    env.reset(seed=3)
    landmarks = env.p_pos[:, env.n_agents:].copy()
    rng = np.random.default_rng(0)
    for _ in range(60):
        env.step_joint(rng.integers(0, 5, (64, env.n_agents)))
    assert np.array_equal(env.p_pos[:, env.n_agents:], landmarks)
    assert not env.p_vel[:, env.n_agents:].any()
    assert env.p_vel[:, :env.n_agents].any()


# --------------------------------------------------------------------------- rewards
@pytest.mark.parametrize("goal", [0, 1])
def test_simple_adversary_rewards_by_hand(goal):
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [0.5, 0.0], [-1.0, -1.0]])
    env = adversary_world(pos, goal=goal)
    _, rew, _ = env.step_joint(np.zeros((1, 3), int))   # zero velocity: nothing moves in this step
    g = pos[3 + goal]
    d = np.linalg.norm(pos[:3] - g, axis=1)
    good = -min(d[1], d[2]) + d[0]
    assert np.allclose(rew[0], [-d[0], good, good], atol=1e-12)
    if goal == 0:
        assert np.allclose(rew[0], [-0.5, 0.0, 0.0], atol=1e-12)
    else:
        assert np.allclose(rew[0], [-np.sqrt(2), -np.sqrt(5) + np.sqrt(2), -np.sqrt(5) + np.sqrt(2)], atol=1e-12)


def test_boundary_penalty_branches():
    x = np.array([0.0, 0.89, 0.95, 0.999, 1.2, 2.0, 2.5, 1e6])
    expected = [0.0, 0.0, 0.5, 0.99, np.exp(0.4), np.exp(2.0), 10.0, 10.0]
    assert np.allclose(envs.boundary_penalty(x), expected)


@pytest.mark.parametrize("good_pos, penalty", [
    ((0.5, -0.3), 0.0),                               # inside: no penalty
    ((0.95, 0.0), 0.5),                               # (x - 0.9) * 10
    ((0.95, -1.2), 0.5 + np.exp(0.4)),                # both axes: linear + exponential branch
    ((-3.0, 0.0), 10.0),                              # capped at 10
])
def test_simple_tag_boundary_rewards(good_pos, penalty):
    pos = [[-FAR, 0], [0, FAR], [FAR, 0], good_pos, [3 * FAR, 0], [-3 * FAR, 0]]
    _, rew, _ = tag_world(pos).step_joint(np.zeros((1, 4), int))
    assert np.allclose(rew[0], [0, 0, 0, -penalty], atol=1e-12)


def test_simple_tag_collision_rewards():
    # adversaries 0 and 1 touch the good agent (dist 0.1, 0.12 < 0.125); adversary 2 is near but not touching
    pos = [[0.1, 0.0], [0.0, 0.12], [-0.13, 0.0], [0.0, 0.0], [FAR, FAR], [-FAR, FAR]]
    _, rew, _ = tag_world(pos).step_joint(np.zeros((1, 4), int))
    assert np.allclose(rew[0], [20.0, 20.0, 20.0, -20.0], atol=1e-12)
    pos[0] = [0.3, 0.0]
    _, rew, _ = tag_world(pos).step_joint(np.zeros((1, 4), int))
    assert np.allclose(rew[0], [10.0, 10.0, 10.0, -10.0], atol=1e-12)


def test_simple_tag_observation_by_hand():
    pos = np.array([[0.1, 0.2], [0.3, -0.4], [-0.5, 0.6], [0.7, 0.8], [-0.2, -0.3], [0.4, 0.5]])
    vel = np.array([[0.01, 0.02], [0.03, 0.04], [0.05, 0.06], [0.07, 0.08], [0, 0], [0, 0]])
    env = envs.make("simple_tag", num_envs=1)
    obs = env.set_state(pos[None], vel[None])
    rel = lambda i, js: np.concatenate([pos[j] - pos[i] for j in js])
    adv0 = np.concatenate([vel[0], pos[0], rel(0, [4, 5]), rel(0, [1, 2, 3]), vel[3]])
    good = np.concatenate([vel[3], pos[3], rel(3, [4, 5]), rel(3, [0, 1, 2])])
    assert np.allclose(obs["adversary_0"][0], adv0) and np.allclose(obs["agent_0"][0], good)
    assert env.observation_dims == {"adversary_0": 16, "adversary_1": 16, "adversary_2": 16, "agent_0": 14}


# --------------------------------------------------------------------------- experts
def test_follow():
    d = np.array([[1.0, 0.5], [-1.0, 0.5], [0.2, 0.5], [0.2, -0.5], [0.5, 0.5], [-0.5, 0.5], [0.0, 0.0]])
    assert list(envs.follow(d)) == [envs.RIGHT, envs.LEFT, envs.UP, envs.DOWN, envs.RIGHT, envs.LEFT, envs.NONE]
    assert envs.follow(np.zeros((3, 4, 2))).shape == (3, 4)


def test_epsilon_random_rate():
    rng = np.random.default_rng(0)
    out = envs.epsilon_random(np.full(100_000, envs.UP), rng, 0.2)
    assert abs((out != envs.UP).mean() - 0.2 * 0.8) < 0.005
    assert np.array_equal(envs.epsilon_random(np.full(10, 2), rng, 0.0), np.full(10, 2))


def test_adversarial_expert_targets_landmark_nearest_to_any_good_agent():
    rng = np.random.default_rng(0)
    # agent_1 (not agent_0) is closest to landmark 1, which lies to the adversary's right
    p = np.array([[[0.0, 0.0], [-0.5, 0.0], [2.0, 0.1], [-0.1, 0.9], [2.0, 0.0]]])
    assert envs.adversarial_expert(p, rng, eps=0.0)[0] == envs.RIGHT
    p[0, 1] = [-0.1, 0.95]                  # now agent_0 sits almost on landmark 0 (above the adversary)
    assert envs.adversarial_expert(p, rng, eps=0.0)[0] == envs.UP
    assert envs.cooperative_expert(p, 2, np.array([0]), rng, eps=0.0)[0] == envs.LEFT


# --------------------------------------------------------------------------- benchmark
def same_mean(mean, ci, ref_mean, ref_ci):
    """Two independent estimates agree at the 5% level: |difference| within 1.96 standard
    errors of the difference (each 95% half-width is 1.96 of its standard error)."""
    return abs(mean - ref_mean) <= np.hypot(ci, ref_ci)


def test_scripted_learners_reproduce_reference_returns():
    # random and still reproduce MPE2's figures (300 episodes each, as measured there)
    for name in ("random", "still"):
        ref_mean, ref_ci = envs.REFERENCE_RETURNS[name]
        mean, ci = envs.mean_ci(envs.evaluate_scripted(name, n_episodes=300, seed=0))
        assert same_mean(mean, ci, ref_mean, ref_ci), (name, mean, ci, ref_mean, ref_ci)
    # the reference follow(goal) figure is reproduced by the paper's code's follow(),
    # which takes a random action with probability 0.5 (its default eps)
    ref_mean, ref_ci = envs.REFERENCE_RETURNS["follow_goal"]
    mean, ci = envs.mean_ci(envs.evaluate_scripted("follow_goal", n_episodes=300, seed=0, eps=0.5))
    assert same_mean(mean, ci, ref_mean, ref_ci), (mean, ci)


def test_noiseless_follow_goal_is_below_the_reference():
    # A finding, pinned: always following the goal exactly earns less than the reference
    # 41.6 +- 3.6 (the adversary reads the straight path); 36.6 +- 0.4 over 20,000 episodes.
    mean, ci = envs.mean_ci(envs.evaluate_scripted("follow_goal", n_episodes=2000, seed=0))
    ref_mean, ref_ci = envs.REFERENCE_RETURNS["follow_goal"]
    assert not same_mean(mean, ci, ref_mean, ref_ci)
    assert 35.0 < mean < 38.5
    means = [envs.evaluate_scripted(n, 300, seed=1).mean() for n in ("random", "still", "follow_goal")]
    assert means[0] < means[1] < means[2]


def test_benchmark_auto_reset_and_joint_action():
    B = 6
    bench = envs.Benchmark(num_envs=B)
    assert bench.obs_dim == 10 and bench.n_actions == 5
    obs = bench.reset(seed=0)
    assert obs.shape == (B, 10) and obs.dtype == np.float32
    rng = np.random.default_rng(0)
    for t in range(1, 101):
        action = rng.integers(0, 5, B)
        obs, reward, done, info = bench.step(action)
        assert np.array_equal(info["joint_action"][:, 1], action)
        assert info["joint_action"].shape == (B, 3) and reward.shape == (B,) and done.shape == (B,)
        assert done.all() == (t == 100) and done.any() == (t == 100)
        assert ("final_obs" in info) == (t == 100)
    assert bench.env.t == 0
    # the returned observation is the new episode's first, not the final one
    assert np.array_equal(obs, bench.env.observe_joint()[:, 8:18])
    assert not np.array_equal(obs, info["final_obs"])
    bench.step(np.zeros(B, int))          # and the next episode runs on


def test_benchmark_experts_follow_their_targets():
    B = 500
    bench = envs.Benchmark(num_envs=B)
    bench.reset(seed=1)
    agree1 = agree_adv = 0
    for _ in range(50):
        p, goal = bench.env.p_pos.copy(), bench.env.goal.copy()
        _, _, _, info = bench.step(np.zeros(B, int))
        joint = info["joint_action"]
        other = p[np.arange(B), 3 + (1 - goal)]
        agree1 += (joint[:, 2] == envs.follow(other - p[:, 2])).mean()
        agree_adv += (joint[:, 0] == envs.adversarial_expert(p, np.random.default_rng(0), eps=0.0)).mean()
    # non-random actions (prob 0.8) follow the target; random ones agree by chance with prob 0.2
    assert abs(agree1 / 50 - 0.84) < 0.02 and abs(agree_adv / 50 - 0.84) < 0.02


# --------------------------------------------------------------------------- datasets
@pytest.fixture(scope="module")
def spurious():
    t0 = time.perf_counter()
    data = envs.make_dataset("spurious", n_episodes=1000, n_steps=100, seed=0)
    return data, time.perf_counter() - t0


def test_dataset_full_size_generation_is_fast(spurious):
    data, seconds = spurious
    assert seconds < 2.0
    assert data["obs"].shape == (1000, 100, 28)


def test_dataset_shapes_and_dtypes():
    data = envs.make_dataset("random", n_episodes=30, n_steps=20, seed=1)
    assert data["obs"].shape == data["next_obs"].shape == (30, 20, 28)
    assert data["actions"].shape == data["rewards"].shape == (30, 20, 3)
    assert data["positions"].shape == (30, 21, 5, 2) and data["episode"].shape == data["goal"].shape == (30,)
    assert data["obs"].dtype == np.float32 and data["rewards"].dtype == np.float32
    assert data["actions"].dtype == np.int8
    assert data["agents"] == ("adversary_0", "agent_0", "agent_1") and data["obs_dims"] == (8, 10, 10)
    assert data["format_version"] == envs.DATASET_FORMAT_VERSION
    assert np.array_equal(data["next_obs"][:, :-1], data["obs"][:, 1:])
    assert envs.obs_slices("simple_adversary")["agent_0"] == slice(8, 18)
    assert np.array_equal(envs.learner_obs(data["obs"]), data["obs"][..., 8:18])
    # rewards agree with a replay of the recorded actions
    env = envs.make("simple_adversary", 30, 20)
    env.set_state(data["positions"][:, 0].astype(np.float64), goal=data["goal"].astype(np.int64))
    _, r, _ = env.step_joint(data["actions"][:, 0].astype(np.int64))
    assert np.allclose(r, data["rewards"][:, 0], atol=1e-6)
    tag = envs.make_dataset("random", n_episodes=10, n_steps=5, seed=0, scenario="simple_tag")
    assert tag["obs"].shape == (10, 5, 62) and tag["actions"].shape == (10, 5, 4)
    assert envs.learner_obs(tag["obs"], "simple_tag").shape == (10, 5, 14)


def test_spurious_copy_rate(spurious):
    a = spurious[0]["actions"].reshape(-1, 3)
    # copied with prob 0.95, and an independent uniform action equals agent_0's with prob 0.2
    assert abs((a[:, 2] == a[:, 1]).mean() - (0.95 + 0.05 * 0.2)) < 0.003
    assert abs((a[:, 0] == a[:, 1]).mean() - 0.2) < 0.005            # adversary independent
    assert np.allclose(np.bincount(a[:, 1], minlength=5) / len(a), 0.2, atol=0.005)


def test_expert_dataset_agents_move_towards_their_targets():
    data = envs.make_dataset("expert", n_episodes=300, n_steps=100, seed=2)
    p, a, goal = data["positions"].astype(np.float64), data["actions"], data["goal"].astype(int)
    E = len(goal)
    goal_pos = p[np.arange(E), :, 3 + goal]                 # (E, T+1, 2)
    other_pos = p[np.arange(E), :, 4 - goal]
    follow0 = envs.follow(goal_pos[:, :-1] - p[:, :-1, 1])
    follow1 = envs.follow(other_pos[:, :-1] - p[:, :-1, 2])
    assert abs((a[..., 1] == follow0).mean() - 0.84) < 0.01
    assert abs((a[..., 2] == follow1).mean() - 0.84) < 0.01
    d0 = np.linalg.norm(goal_pos - p[:, :, 1], axis=-1)
    d1 = np.linalg.norm(other_pos - p[:, :, 2], axis=-1)
    assert d0[:, -20:].mean() < 0.3 * d0[:, 0].mean() and d1[:, -20:].mean() < 0.3 * d1[:, 0].mean()


def test_same_seed_same_bytes_and_roundtrip(tmp_path):
    a = envs.make_dataset("expert", n_episodes=20, n_steps=10, seed=7)
    b = envs.make_dataset("expert", n_episodes=20, n_steps=10, seed=7)
    c = envs.make_dataset("expert", n_episodes=20, n_steps=10, seed=8)
    envs.save_dataset(tmp_path / "a.npz", a)
    time.sleep(0.01)
    envs.save_dataset(tmp_path / "b.npz", b)
    envs.save_dataset(tmp_path / "c.npz", c)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    assert (tmp_path / "a.npz").read_bytes() != (tmp_path / "c.npz").read_bytes()
    with zipfile.ZipFile(tmp_path / "a.npz") as zf:      # no wall-clock time in the file
        assert {info.date_time for info in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}
    loaded = envs.load_dataset(tmp_path / "a.npz")
    assert loaded.keys() == a.keys()
    for k, v in a.items():
        if isinstance(v, np.ndarray):
            assert np.array_equal(loaded[k], v) and loaded[k].dtype == v.dtype, k
        else:
            assert loaded[k] == v, k
    assert not list(tmp_path.glob("*.tmp"))


def test_load_or_make_dataset(tmp_path):
    path = tmp_path / "d.npz"
    a = envs.load_or_make_dataset(path, "random", n_episodes=5, n_steps=4, seed=0)
    b = envs.load_or_make_dataset(path, "random", n_episodes=5, n_steps=4, seed=0)
    assert np.array_equal(a["obs"], b["obs"])
    with pytest.warns(UserWarning, match="regenerating"):
        c = envs.load_or_make_dataset(path, "random", n_episodes=5, n_steps=4, seed=1)
    assert c["seed"] == 1 and envs.load_dataset(path)["seed"] == 1


def test_load_refuses_bad_files(tmp_path):
    data = envs.make_dataset("random", n_episodes=4, n_steps=3, seed=0)
    good = tmp_path / "good.npz"
    envs.save_dataset(good, data)
    raw = good.read_bytes()

    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="not a readable dataset"):
        envs.load_dataset(corrupt)
    flipped = bytearray(raw)
    flipped[len(raw) // 3] ^= 0xFF
    corrupt.write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="readable|inconsistent|version"):
        envs.load_dataset(corrupt)
    with pytest.raises(ValueError, match="not a readable dataset"):
        envs.load_dataset(tmp_path / "missing.npz")

    arrays = {k: (np.asarray(v) if not isinstance(v, tuple) else np.array(v)) for k, v in data.items()}
    def write(name, **changes):
        path = tmp_path / name
        np.savez(path, **{**arrays, **changes})
        return path
    with pytest.raises(ValueError, match="format version 99"):
        envs.load_dataset(write("v99.npz", format_version=np.array(99)))
    no_version = {k: v for k, v in arrays.items() if k != "format_version"}
    np.savez(tmp_path / "nov.npz", **no_version)
    with pytest.raises(ValueError, match="no format_version"):
        envs.load_dataset(tmp_path / "nov.npz")
    with pytest.raises(ValueError, match="lacks keys.*rewards"):
        envs.load_dataset(_without(tmp_path, arrays, "rewards"))
    with pytest.raises(ValueError, match="next_obs has shape"):
        envs.load_dataset(write("shape.npz", next_obs=arrays["next_obs"][:, :2]))
    with pytest.raises(ValueError, match="actions has dtype"):
        envs.load_dataset(write("dtype.npz", actions=arrays["actions"].astype(np.float32)))


def _without(tmp_path, arrays, key):
    path = tmp_path / f"no_{key}.npz"
    np.savez(path, **{k: v for k, v in arrays.items() if k != key})
    return path


# --------------------------------------------------------------------------- bad input
def test_bad_input_raises_clear_errors():
    with pytest.raises(ValueError, match="name: unknown environment 'simple_spread'"):
        envs.make("simple_spread")
    with pytest.raises(ValueError, match="num_envs"):
        envs.make("simple_tag", num_envs=0)
    env = envs.make("simple_adversary", num_envs=2)
    env.reset(seed=0)
    ok = {a: np.zeros(2, int) for a in env.agents}
    with pytest.raises(ValueError, match=r"missing \['agent_1'\]"):
        env.step({k: v for k, v in ok.items() if k != "agent_1"})
    with pytest.raises(ValueError, match=r"unknown \['agent_7'\]"):
        env.step({**ok, "agent_7": np.zeros(2, int)})
    with pytest.raises(ValueError, match=r"actions\['agent_0'\]: expected shape \(2,\)"):
        env.step({**ok, "agent_0": np.zeros(3, int)})
    with pytest.raises(ValueError, match="integer action ids, got dtype float64"):
        env.step({**ok, "agent_0": np.zeros(2)})
    with pytest.raises(ValueError, match=r"must be in 0..4"):
        env.step({**ok, "agent_0": np.array([0, 5])})
    with pytest.raises(ValueError, match=r"must be in 0..4"):
        env.step({**ok, "adversary_0": np.array([-1, 0])})
    with pytest.raises(ValueError, match="expected a dict"):
        env.step(np.zeros((2, 3), int))
    with pytest.raises(ValueError, match=r"actions: expected shape \(2, 3\)"):
        env.step_joint(np.zeros((2, 2), int))
    pos = np.zeros((2, 5, 2))
    with pytest.raises(ValueError, match="p_pos: contains NaN"):
        env.set_state(np.where(np.arange(2)[:, None, None] == 1, np.nan, pos))
    with pytest.raises(ValueError, match="p_vel: contains NaN or inf"):
        env.set_state(pos, np.full((2, 5, 2), np.inf))
    with pytest.raises(ValueError, match=r"p_pos: expected shape \(2, 5, 2\)"):
        env.set_state(np.zeros((2, 4, 2)))
    with pytest.raises(ValueError, match="landmarks are fixed"):
        env.set_state(pos, np.ones((2, 5, 2)))
    with pytest.raises(ValueError, match=r"goal: landmark indices must be in \{0, 1\}"):
        env.set_state(pos, goal=np.array([0, 2]))
    with pytest.raises(ValueError, match="goal: expected integer"):
        env.set_state(pos, goal=np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="simple_tag has no goal"):
        envs.make("simple_tag", 2).set_state(np.zeros((2, 6, 2)), goal=np.array([0, 1]))
    bench = envs.Benchmark(num_envs=2)
    bench.reset(seed=0)
    with pytest.raises(ValueError, match="action: expected integer action ids"):
        bench.step(np.zeros(2))
    with pytest.raises(ValueError, match=r"action: expected shape \(2,\)"):
        bench.step(np.zeros(3, int))
    with pytest.raises(ValueError, match="setting: unknown dataset setting 'greedy'"):
        envs.make_dataset("greedy", n_episodes=2, n_steps=2)
    with pytest.raises(ValueError, match="simple_adversary only"):
        envs.make_dataset("expert", n_episodes=2, n_steps=2, scenario="simple_tag")


# --------------------------------------------------------------------------- rendering
def test_render_world_and_gif(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    data = envs.make_dataset("expert", n_episodes=1, n_steps=3, seed=0)
    fig = Figure()
    ax = fig.add_subplot()
    envs.render_world(ax, data["positions"][0, 0], goal=int(data["goal"][0]))
    assert len(ax.patches) == 5
    colors = [tuple(np.round(p.get_facecolor()[:3], 2)) for p in ax.patches]
    assert colors[0] == envs.ADVERSARY_COLOR and colors[3 + int(data["goal"][0])] == envs.GOAL_COLOR
    assert np.isclose(ax.patches[0].get_radius(), 0.15) and np.isclose(ax.patches[4].get_radius(), 0.08)
    path = tmp_path / "episode.gif"
    envs.save_episode_gif(path, data["positions"][0], goal=int(data["goal"][0]), fps=5, size=1.5)
    assert path.read_bytes()[:4] == b"GIF8" and path.stat().st_size > 100
