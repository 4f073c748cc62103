"""Tests of envs.py: parity with recordings of both physics worlds (pettingzoo 1.22.3 and
MPE2), physics and rewards by hand in both integration orders, experts, the benchmark,
datasets, bad input and rendering. Runs in a few seconds."""
import time
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

import envs

FIXTURES = Path(__file__).parent / "fixtures"
FIXTURE = FIXTURES / "mpe2_simple_adversary.npz"
FAR = 50.0  # a coordinate far from everything else (no contact)

# Each recording and the physics world it was recorded in (tools/record_fixtures.py):
# mpe2==1.2.0's (mpe2_*) and pettingzoo==1.22.3's, the paper's (pz122_*).
RECORDINGS = [("mpe2", "mpe2_simple_adversary.npz"), ("mpe2", "mpe2_simple_tag.npz"),
              ("paper", "pz122_simple_adversary.npz"), ("paper", "pz122_simple_tag.npz")]
OTHER_WORLD = {"paper": "mpe2", "mpe2": "paper"}


def evaluate_scripted(name, n_episodes=300, seed=0, eps=0.0, physics=envs.DEFAULT_PHYSICS):
    """envs.evaluate of a scripted learner; the learner's random draws use their own generator."""
    return envs.evaluate(envs.scripted_policy(name, np.random.default_rng([seed, 1]), eps), n_episodes, seed,
                         physics=physics)


def load_fixture(name):
    with np.load(FIXTURES / name) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def fixture():
    return load_fixture(FIXTURE.name)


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
def scenario_of(name):
    return "simple_tag" if "simple_tag" in name else "simple_adversary"


def replay_recording(name, physics):
    """Replay a recording in a world of the given physics -> (recording, obs0, obs, rewards)."""
    f = load_fixture(name)
    scenario = scenario_of(name)
    assert list(f["agents"]) == list(envs.SCENARIOS[scenario].agents)
    # pz122_simple_tag.npz has a goal field of -1s: simple_tag has no goal, it is not replayed
    goal = f["goal"] if scenario == "simple_adversary" else None
    if scenario == "simple_tag" and "goal" in f:
        assert np.all(f["goal"] == -1)
    env = envs.make(scenario, num_envs=8, max_steps=100, physics=physics)
    obs0, obs, rew, trunc = replay(env, f["pos0"], goal, f["actions"])
    assert obs.dtype == np.float32 and rew.dtype == np.float64 and trunc.all()
    return f, obs0, obs, rew


@pytest.mark.parametrize("physics, name", RECORDINGS)
def test_parity_with_recorded_episodes(physics, name):
    f, obs0, obs, rew = replay_recording(name, physics)
    if name.startswith("pz122"):                      # these recordings say where they come from
        assert str(f["source"]).startswith("pettingzoo==1.22.3")
    if "obs_dims" in f:
        env = envs.make(scenario_of(name), physics=physics)
        assert [env.observation_dims[a] for a in env.agents] == list(f["obs_dims"])
    if scenario_of(name) == "simple_tag":
        assert (f["rewards"][:, :, 0] > 0).any()      # the recording has touches (contact forces)
    assert np.abs(obs0 - f["obs0"]).max() <= 1e-5
    assert np.abs(obs - f["obs"]).max() <= 1e-5
    assert np.abs(rew - f["rewards"]).max() <= 1e-5


@pytest.mark.parametrize("physics, name", RECORDINGS)
def test_each_world_misses_the_other_worlds_recordings(physics, name):
    # The flag really selects the order: the other world drifts away within 100 steps
    # (measured: 0.23 - 1.4 in the observations).
    f, _, obs, rew = replay_recording(name, OTHER_WORLD[physics])
    assert np.abs(obs - f["obs"]).max() > 1e-2
    assert np.abs(rew - f["rewards"]).max() > 1e-2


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
def adversary_world(p_pos, p_vel=None, goal=0, physics=envs.DEFAULT_PHYSICS):
    env = envs.make("simple_adversary", num_envs=1, physics=physics)
    env.set_state(np.asarray(p_pos, float)[None],
                  None if p_vel is None else np.asarray(p_vel, float)[None], np.array([goal]))
    return env


def tag_world(p_pos, p_vel=None, physics=envs.DEFAULT_PHYSICS):
    env = envs.make("simple_tag", num_envs=1, physics=physics)
    env.set_state(np.asarray(p_pos, float)[None], None if p_vel is None else np.asarray(p_vel, float)[None])
    return env


def test_physics_names():
    assert envs.PHYSICS == ("paper", "mpe2") and envs.DEFAULT_PHYSICS == "paper"
    assert envs.check_physics("mpe2") == "mpe2"
    assert envs.make("simple_tag").physics == "paper" and envs.Benchmark().physics == "paper"
    assert envs.make("simple_tag", physics="mpe2").physics == "mpe2"
    assert envs.Benchmark(physics="mpe2").env.physics == "mpe2"


@pytest.mark.parametrize("physics", envs.PHYSICS)
def test_one_force_step_by_hand(physics):
    pos = [[0.0, 0.0], [0.5, -0.5], [-0.5, 0.5], [0.9, 0.9], [-0.9, -0.9]]
    vel = [[0.0, 0.0], [0.2, 0.4], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
    env = adversary_world(pos, vel, physics=physics)
    env.step_joint(np.array([[0, envs.RIGHT, envs.DOWN]]))
    # both worlds: v = 0.75 v + a * 5 * dt
    assert np.allclose(env.p_vel[0, 1], [0.75 * 0.2 + 0.5, 0.75 * 0.4], atol=1e-15)
    assert np.allclose(env.p_vel[0, 2], [0.0, -0.5], atol=1e-15)
    if physics == "paper":          # p += v dt with the new velocity: the action moves it at once
        assert np.allclose(env.p_pos[0, 1], [0.5 + 0.065, -0.5 + 0.03], atol=1e-15)
        assert np.allclose(env.p_pos[0, 2], [-0.5, 0.5 - 0.05], atol=1e-15)
    else:                           # p += v dt with the old velocity
        assert np.allclose(env.p_pos[0, 1], [0.5 + 0.02, -0.5 + 0.04], atol=1e-15)
        assert np.array_equal(env.p_pos[0, 2], pos[2])      # the old velocity was 0
    assert np.array_equal(env.p_pos[0, 0], [0.0, 0.0]) and not env.p_vel[0, 0].any()


@pytest.mark.parametrize("physics", envs.PHYSICS)
def test_damping_without_force(physics):
    vel = [[1.0, -2.0], [0.0, 0.0], [0.0, 0.0], [0, 0], [0, 0]]
    env = adversary_world(np.zeros((5, 2)) + [[0, 0], [1, 1], [-1, 1], [1, -1], [-1, -1]], vel, physics=physics)
    for k in range(1, 4):
        env.step_joint(np.zeros((1, 3), int))
        assert np.allclose(env.p_vel[0, 0], np.array([1.0, -2.0]) * 0.75 ** k, atol=1e-15)
    # paper: positions integrate the damped velocities 0.75, 0.75^2, 0.75^3; mpe2: the old ones 1, 0.75, 0.75^2
    powers = [1, 2, 3] if physics == "paper" else [0, 1, 2]
    assert np.isclose(env.p_pos[0, 0, 0], 0.1 * sum(0.75 ** k for k in powers), atol=1e-15)


@pytest.mark.parametrize("physics", envs.PHYSICS)
def test_max_speed_clamp_in_simple_tag(physics):
    pos = [[-FAR, 0], [0, FAR], [FAR, 0], [0, -FAR], [3 * FAR, 0], [-3 * FAR, 0]]
    vel = [[3.0, 4.0], [0.1, 0.0], [0, 0], [6.0, -8.0], [0, 0], [0, 0]]
    env = tag_world(pos, vel, physics)
    env.step_joint(np.array([[0, 0, envs.RIGHT, 0]]))
    v = env.p_vel[0]
    assert np.allclose(v[0], [0.6, 0.8], atol=1e-12)           # adversary: speed 3.75 -> 1.0, same direction
    assert np.allclose(v[1], [0.075, 0.0], atol=1e-15)         # below the limit: untouched
    assert np.allclose(v[2], [0.3, 0.0], atol=1e-15)           # accel 3.0 for adversaries
    assert np.allclose(v[3], [0.78, -1.04], atol=1e-12)        # good agent: max speed 1.3
    assert np.allclose(np.linalg.norm(v[[0, 3]], axis=1), [1.0, 1.3])
    # paper: the position moves with the clamped new velocity; mpe2: with the unclamped old one
    moved = v[:4] if physics == "paper" else np.array(vel[:4])
    assert np.allclose(env.p_pos[0, :4], np.array(pos[:4]) + 0.1 * moved, atol=1e-12)


@pytest.mark.parametrize("physics", envs.PHYSICS)
def test_head_on_contact_pushes_apart_symmetrically(physics):
    pos = [[-0.05, 0.0], [0.05, 0.0], [FAR, FAR], [-FAR, FAR], [FAR, -FAR], [-FAR, -FAR]]
    env = tag_world(pos, physics=physics)
    env.step_joint(np.zeros((1, 4), int))
    v = env.p_vel[0]
    pen = 1e-3 * np.logaddexp(0, -(0.1 - 0.15) / 1e-3)         # dist 0.1, dmin 0.075 + 0.075
    assert np.allclose(v[0], [-100 * pen * 0.1, 0.0], atol=1e-12)  # F dt / m, F = 100 * pen along -x
    assert np.array_equal(v[0], -v[1])                           # equal and opposite
    assert not v[2:].any()
    moved = v[:2] if physics == "paper" else 0.0                 # mpe2: the old velocity, 0
    assert np.allclose(env.p_pos[0, :2], np.array(pos[:2]) + 0.1 * moved, atol=1e-15)


def test_contact_with_a_landmark_moves_only_the_agent():
    pos = [[0.0, 0.2], [FAR, FAR], [-FAR, FAR], [FAR, -FAR], [0.0, 0.0], [-FAR, -FAR]]
    env = tag_world(pos)
    env.step_joint(np.zeros((1, 4), int))
    assert env.p_vel[0, 0, 1] > 0 and env.p_vel[0, 0, 0] == 0   # pushed straight up, away from the obstacle
    assert not env.p_vel[0, 4].any()


def test_the_learners_action_shows_in_the_next_observation_only_in_the_paper_world():
    # Two copies of one state, stepped with different learner actions (everything else equal).
    # paper: a_t moves o_{t+1}; mpe2: o_{t+1} is the same, the difference first shows in o_{t+2}.
    rng = np.random.default_rng(4)
    pos = rng.uniform(-1, 1, (1, 5, 2)).repeat(2, 0)
    vel = np.concatenate([rng.uniform(-0.5, 0.5, (1, 3, 2)), np.zeros((1, 2, 2))], 1).repeat(2, 0)
    actions = np.array([[envs.UP, envs.LEFT, envs.DOWN], [envs.UP, envs.RIGHT, envs.DOWN]])
    for physics in envs.PHYSICS:
        env = envs.make("simple_adversary", num_envs=2, physics=physics)
        env.set_state(pos, vel, goal=np.array([0, 0]))
        o1, r1, _ = env.step_joint(actions)
        o2, _, _ = env.step_joint(np.zeros((2, 3), int))
        learner1, learner2 = envs.learner_obs(o1), envs.learner_obs(o2)
        assert not np.array_equal(learner2[0], learner2[1]), physics
        if physics == "paper":
            assert not np.array_equal(learner1[0], learner1[1]) and r1[0, 1] != r1[1, 1]
        else:
            assert np.array_equal(learner1[0], learner1[1]) and r1[0, 1] == r1[1, 1]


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


def contact_push_by_hand(pos, size):
    """Positions after one paper-world step from rest with no actions: each entity moves by
    F dt^2 / m, F its summed contact forces (the contact formula, pair by pair; landmarks fixed)."""
    pos = np.asarray(pos, float)
    moved = pos.copy()
    for a in range(4):                                   # the movable entities: the four agents
        for b in range(len(pos)):
            if b != a:
                delta = pos[a] - pos[b]
                dist = np.linalg.norm(delta)
                pen = 1e-3 * np.logaddexp(0, -(dist - size[a] - size[b]) / 1e-3)
                moved[a] += 100 * delta / dist * pen * 0.1 * 0.1
    return moved


def touches_by_hand(pos, size):
    """(adversaries touching the good agent) of simple_tag positions (6, 2)."""
    return sum(np.linalg.norm(pos[a] - pos[3]) < size[a] + size[3] for a in range(3))


@pytest.mark.parametrize("physics, x0, touching", [("mpe2", 0.1, 2), ("paper", 0.1, 1),
                                                   ("mpe2", 0.3, 1), ("paper", 0.3, 0)])
def test_simple_tag_collision_rewards(physics, x0, touching):
    # At rest: adversary 1 touches the good agent (dist 0.12 < 0.125), adversary 0 too when
    # x0 = 0.1, adversary 2 is near but not touching (0.13). Rewards are those of the state
    # after the step: MPE2's world has not moved yet (positions move with the old velocity,
    # 0); the paper's has already pushed the touching pairs apart -- and the good agent
    # into adversary 2.
    size = envs.SimpleTag.size
    pos = [[x0, 0.0], [0.0, 0.12], [-0.13, 0.0], [0.0, 0.0], [FAR, FAR], [-FAR, FAR]]
    after = contact_push_by_hand(pos, size) if physics == "paper" else np.array(pos)
    n = touches_by_hand(after, size)
    assert n == touching
    env = tag_world(pos, physics=physics)
    _, rew, _ = env.step_joint(np.zeros((1, 4), int))
    assert np.allclose(env.p_pos[0], after, atol=1e-12)
    assert np.allclose(rew[0], [10.0 * n] * 3 + [-10.0 * n], atol=1e-12)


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
    # The reference figures were measured on MPE2: they are checked in MPE2's world.
    # random and still reproduce them (300 episodes each, as measured there)
    for name in ("random", "still"):
        ref_mean, ref_ci = envs.REFERENCE_RETURNS[name]
        mean, ci = envs.mean_ci(evaluate_scripted(name, n_episodes=300, seed=0, physics="mpe2"))
        assert same_mean(mean, ci, ref_mean, ref_ci), (name, mean, ci, ref_mean, ref_ci)
    # the reference follow(goal) figure is reproduced by the paper's code's follow(),
    # which takes a random action with probability 0.5 (its default eps)
    ref_mean, ref_ci = envs.REFERENCE_RETURNS["follow_goal"]
    mean, ci = envs.mean_ci(evaluate_scripted("follow_goal", n_episodes=300, seed=0, eps=0.5, physics="mpe2"))
    assert same_mean(mean, ci, ref_mean, ref_ci), (mean, ci)


def test_noiseless_follow_goal_is_below_the_reference():
    # A finding, pinned (in MPE2's world, where the reference was measured): always following
    # the goal exactly earns less than the reference 41.6 +- 3.6 (the adversary reads the
    # straight path); 36.6 +- 0.4 over 20,000 episodes.
    mean, ci = envs.mean_ci(evaluate_scripted("follow_goal", n_episodes=2000, seed=0, physics="mpe2"))
    ref_mean, ref_ci = envs.REFERENCE_RETURNS["follow_goal"]
    assert not same_mean(mean, ci, ref_mean, ref_ci)
    assert 35.0 < mean < 38.5
    means = [evaluate_scripted(n, 300, seed=1, physics="mpe2").mean() for n in ("random", "still", "follow_goal")]
    assert means[0] < means[1] < means[2]


@pytest.mark.parametrize("seed", [0, 1])
def test_scripted_learners_in_the_paper_world_are_ordered(seed):
    # No reference was measured in the paper's world; what holds there, 1000 episodes:
    # random < still < follow_goal, each gap well outside the confidence intervals
    # (measured, seeds 0-3: random 12.9-13.8 +- 1.5, still 21.0-22.2 +- 2.0, follow_goal
    # 29.6-32.5 +- 1.6; noiseless follow_goal earns ~6 less than in MPE2's world).
    stats = [envs.mean_ci(evaluate_scripted(n, 1000, seed=seed, physics="paper"))
             for n in ("random", "still", "follow_goal")]
    for (m0, ci0), (m1, ci1) in zip(stats, stats[1:]):
        assert m1 > m0 and not same_mean(m0, ci0, m1, ci1), stats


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
    return envs.make_dataset("spurious", n_episodes=1000, n_steps=100, seed=0)     # its speed: bench.py envs


def test_dataset_full_size_shape(spurious):
    assert spurious["obs"].shape == (1000, 100, 28)


def test_dataset_shapes_and_dtypes():
    data = envs.make_dataset("random", n_episodes=30, n_steps=20, seed=1)
    assert data["obs"].shape == data["next_obs"].shape == (30, 20, 28)
    assert data["actions"].shape == data["rewards"].shape == (30, 20, 3)
    assert data["positions"].shape == (30, 21, 5, 2) and data["episode"].shape == data["goal"].shape == (30,)
    assert data["obs"].dtype == np.float32 and data["rewards"].dtype == np.float32
    assert data["actions"].dtype == np.int8
    assert data["agents"] == ("adversary_0", "agent_0", "agent_1") and data["obs_dims"] == (8, 10, 10)
    assert data["format_version"] == envs.DATASET_FORMAT_VERSION == 2
    assert data["physics"] == "paper"
    assert np.array_equal(data["next_obs"][:, :-1], data["obs"][:, 1:])
    assert envs.obs_slices("simple_adversary")["agent_0"] == slice(8, 18)
    assert np.array_equal(envs.learner_obs(data["obs"]), data["obs"][..., 8:18])
    # rewards agree with a replay of the recorded actions (in the dataset's world)
    env = envs.make("simple_adversary", 30, 20, physics=data["physics"])
    env.set_state(data["positions"][:, 0].astype(np.float64), goal=data["goal"].astype(np.int64))
    _, r, _ = env.step_joint(data["actions"][:, 0].astype(np.int64))
    assert np.allclose(r, data["rewards"][:, 0], atol=1e-6)
    tag = envs.make_dataset("random", n_episodes=10, n_steps=5, seed=0, scenario="simple_tag")
    assert tag["obs"].shape == (10, 5, 62) and tag["actions"].shape == (10, 5, 4)
    assert envs.learner_obs(tag["obs"], "simple_tag").shape == (10, 5, 14)


def test_spurious_copy_rate(spurious):
    a = spurious["actions"].reshape(-1, 3)
    # copied with prob 0.95, and an independent uniform action equals agent_0's with prob 0.2
    assert abs((a[:, 2] == a[:, 1]).mean() - (0.95 + 0.05 * 0.2)) < 0.003
    assert abs((a[:, 0] == a[:, 1]).mean() - 0.2) < 0.005            # adversary independent
    assert np.allclose(np.bincount(a[:, 1], minlength=5) / len(a), 0.2, atol=0.005)


@pytest.mark.parametrize("setting, learner_share", [("expert", 0.84), ("explore", 0.6)])
def test_expert_dataset_agents_move_towards_their_targets(setting, learner_share):
    """expert: every agent eps-greedy (0.8 + 0.2/5 = 0.84 on target); explore: the learner at eps 0.5."""
    data = envs.make_dataset(setting, n_episodes=300, n_steps=100, seed=2)
    p, a, goal = data["positions"].astype(np.float64), data["actions"], data["goal"].astype(int)
    E = len(goal)
    goal_pos = p[np.arange(E), :, 3 + goal]                 # (E, T+1, 2)
    other_pos = p[np.arange(E), :, 4 - goal]
    follow0 = envs.follow(goal_pos[:, :-1] - p[:, :-1, 1])
    follow1 = envs.follow(other_pos[:, :-1] - p[:, :-1, 2])
    assert abs((a[..., 1] == follow0).mean() - learner_share) < 0.01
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


def test_load_or_make_dataset(tmp_path, capsys):
    path = tmp_path / "d.npz"
    a = envs.load_or_make_dataset(path, "random", n_episodes=5, n_steps=4, seed=0)
    b = envs.load_or_make_dataset(path, "random", n_episodes=5, n_steps=4, seed=0)
    assert np.array_equal(a["obs"], b["obs"]) and capsys.readouterr().out == ""
    with warnings.catch_warnings():
        warnings.simplefilter("error")                     # one line of its own, not a raw warning
        c = envs.load_or_make_dataset(path, "random", n_episodes=5, n_steps=4, seed=1)
    said = capsys.readouterr().out.splitlines()
    assert len(said) == 1 and said[0].startswith("[data] ") and "seed 0, not 1" in said[0] and "made again" in said[0]
    assert oct(path.stat().st_mode & 0o777) == "0o644"    # readable by the group and others
    assert c["seed"] == 1 and envs.load_dataset(path)["seed"] == 1


def test_dataset_records_its_physics(tmp_path):
    paper = envs.make_dataset("random", n_episodes=6, n_steps=8, seed=3)
    mpe2 = envs.make_dataset("random", n_episodes=6, n_steps=8, seed=3, physics="mpe2")
    assert (paper["physics"], mpe2["physics"]) == ("paper", "mpe2")
    # the same seed draws the same starts and actions; the worlds then move them differently
    assert np.array_equal(paper["actions"], mpe2["actions"]) and np.array_equal(paper["obs"][:, 0], mpe2["obs"][:, 0])
    assert not np.allclose(paper["next_obs"], mpe2["next_obs"], atol=1e-3)
    envs.save_dataset(tmp_path / "m.npz", mpe2)
    assert envs.load_dataset(tmp_path / "m.npz")["physics"] == "mpe2"
    with pytest.raises(ValueError, match="physics 'newton' is not one of"):
        envs.save_dataset(tmp_path / "bad.npz", {**mpe2, "physics": "newton"})


def test_load_or_make_dataset_regenerates_for_the_other_world(tmp_path, capsys):
    path = tmp_path / "d.npz"
    envs.load_or_make_dataset(path, "random", n_episodes=5, n_steps=4, seed=0, physics="mpe2")
    data = envs.load_or_make_dataset(path, "random", n_episodes=5, n_steps=4, seed=0, physics="paper")
    assert "physics 'mpe2', not 'paper'" in capsys.readouterr().out
    assert data["physics"] == "paper" and envs.load_dataset(path)["physics"] == "paper"
    again = envs.load_or_make_dataset(path, "random", n_episodes=5, n_steps=4, seed=0)   # default: paper
    assert np.array_equal(again["next_obs"], data["next_obs"])


def test_version_1_datasets_are_refused_and_regenerated(tmp_path, capsys):
    # A file as version 1 wrote it: no physics entry (it was made in MPE2's order).
    data = envs.make_dataset("random", n_episodes=4, n_steps=3, seed=0)
    old = {k: np.asarray(v) for k, v in data.items() if k != "physics"}
    old["format_version"] = np.array(1)
    path = tmp_path / "v1.npz"
    np.savez(path, **old)
    with pytest.raises(ValueError, match="format version 1 is not the supported version 2.*physics.*regenerate"):
        envs.load_dataset(path)
    new = envs.load_or_make_dataset(path, "random", n_episodes=4, n_steps=3, seed=0)
    said = capsys.readouterr().out
    assert said.count("\n") == 1 and "format version 1" in said and "made again" in said
    assert new["format_version"] == 2 and envs.load_dataset(path)["physics"] == "paper"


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
    with pytest.raises(ValueError, match="physics 'mpe3' is not one of"):
        envs.load_dataset(write("physics.npz", physics=np.array("mpe3")))
    with pytest.raises(ValueError, match="lacks keys.*physics"):
        envs.load_dataset(_without(tmp_path, arrays, "physics"))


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


@pytest.mark.parametrize("call", [
    lambda p: envs.make("simple_adversary", physics=p),
    lambda p: envs.make("simple_tag", physics=p),
    lambda p: envs.Benchmark(num_envs=2, physics=p),
    lambda p: envs.make_dataset("random", n_episodes=2, n_steps=2, physics=p),
    lambda p: envs.load_or_make_dataset("never_written.npz", "random", 2, 2, physics=p),
    lambda p: envs.evaluate(envs.scripted_policy("still"), n_episodes=2, physics=p),
    lambda p: envs.integrate(np.zeros((1, 2, 1)), np.zeros((1, 2, 1)), np.zeros((1, 2, 1)), physics=p),
], ids=["make", "make_tag", "Benchmark", "make_dataset", "load_or_make_dataset", "evaluate", "integrate"])
@pytest.mark.parametrize("bad", ["newton", "MPE2", None, 1])
def test_bad_physics_names_both_worlds(call, bad):
    with pytest.raises(ValueError, match=r"physics: expected one of 'paper', 'mpe2', got"):
        call(bad)


# --------------------------------------------------------------------------- rendering
def test_render_world_and_gif(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    data = envs.make_dataset("expert", n_episodes=1, n_steps=3, seed=0)
    fig = Figure()
    ax = fig.add_subplot()
    envs.render_world(ax, data["positions"][0, 0], goal=int(data["goal"][0]))
    assert len(ax.patches) == 6                                        # 5 entities and the learner's ring
    assert ax.patches[5].get_center() == tuple(data["positions"][0, 0][1]) and not ax.patches[5].get_fill()
    colors = [tuple(np.round(p.get_facecolor()[:3], 2)) for p in ax.patches[:5]]
    assert colors[0] == envs.ADVERSARY_COLOR and colors[3 + int(data["goal"][0])] == envs.GOAL_COLOR
    assert np.isclose(ax.patches[0].get_radius(), 0.15) and np.isclose(ax.patches[4].get_radius(), 0.08)
    path = tmp_path / "episode.gif"
    envs.save_episode_gif(path, data["positions"][0], goal=int(data["goal"][0]), fps=5, size=1.5)
    assert path.read_bytes()[:4] == b"GIF8" and path.stat().st_size > 100
    from PIL import Image
    gif = Image.open(path)
    assert gif.n_frames == 4 and gif.info["duration"] == 200
    pixels = []
    for t in (0, 3):
        gif.seek(t)
        pixels.append(np.asarray(gif.convert("RGB"), dtype=int))
    assert (pixels[0] != pixels[1]).any(axis=-1).mean() > 0.01            # the circles moved between frames


def test_the_gif_title_and_key_fit_in_the_frame(tmp_path, monkeypatch):
    """At the size the protocol writes it (3 inches), every text of a frame lies inside the figure."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    figures = []
    monkeypatch.setattr(Figure, "__init__", lambda self, *a, _init=Figure.__init__, **k:
                        (_init(self, *a, **k), figures.append(self))[0])
    positions = envs.make_dataset("random", n_episodes=1, n_steps=3, seed=0)["positions"][0]
    envs.save_episode_gif(tmp_path / "a.gif", positions, goal=0, size=3.0, physics="mpe2")
    fig = figures[-1]
    renderer = fig.canvas.get_renderer()
    texts = [fig.axes[0].title, *fig.texts]
    assert "mpe2 physics" in texts[0].get_text() and "learner (agent_0)" in texts[1].get_text()
    box = fig.bbox
    for text in texts:
        e = text.get_window_extent(renderer)
        assert box.x0 <= e.x0 and e.x1 <= box.x1 and box.y0 <= e.y0 and e.y1 <= box.y1, text.get_text()


def test_gif_titles_name_the_physics_world(tmp_path, monkeypatch):
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    titles, draw = [], Figure.draw

    def draw_and_note_the_title(fig, renderer):           # every frame's title, as it is drawn
        titles.append(fig.axes[0].get_title())
        draw(fig, renderer)
    monkeypatch.setattr(Figure, "draw", draw_and_note_the_title)
    positions = envs.make_dataset("random", n_episodes=1, n_steps=3, seed=0)["positions"][0]
    envs.save_episode_gif(tmp_path / "a.gif", positions, goal=0, size=1.0, physics="paper")
    assert titles == [f"simple_adversary, paper physics, t = {t}" for t in range(4)]
    titles.clear()
    envs.save_episode_gif(tmp_path / "b.gif", positions, goal=0, size=1.0)       # no physics: not named
    assert titles == [f"simple_adversary, t = {t}" for t in range(4)]
    with pytest.raises(ValueError, match="physics: expected one of"):
        envs.save_episode_gif(tmp_path / "c.gif", positions, physics="newton")
