"""Tests of the planner's SMAWM (extensions/planner.py): the Markov input, one-hot actions and the k-step
loss, each against central finite differences in float64 (through time), their values by their formulas,
the windows, training, save/load and bad input. Seeded, small."""
import json

import numpy as np
import pytest

import envs
import run_all
import smawm
from extensions import planner
from extensions.planner import PlannerConfig, PlannerSMAWM
from smawm import TrainConfig, grad_check
from test_smawm import GRAD_TOL, MOVES, action_driven_dataset, random_batch, validation_transitions


def cfg_(**kw):
    """A PlannerConfig at the paper's sizes with the given options (default: the paper's, frame, index, k 1)."""
    return PlannerConfig(**{**dict(action_encoding="index", state_input="frame", rollout_steps=1), **kw})


def random_windows(rng, B=5, k=3, K=3, obs_dim=10):
    """o_t (B, obs_dim), a_t .. a_{t+k-1} (B, k, K), o_{t+1} .. o_{t+k} (B, k, obs_dim)"""
    return (rng.uniform(-2, 2, (B, obs_dim)), rng.integers(0, 5, (B, k, K)),
            rng.uniform(-2, 2, (B, k, obs_dim)))


def random_history(rng, B=5, K=3, obs_dim=10):
    """o_{t-1} (B, obs_dim) and a_{t-1} (B, K)"""
    return rng.uniform(-2, 2, (B, obs_dim)), rng.integers(0, 5, (B, K))


def assert_loss_gradients(model, obs, act, nxt, *history):
    """model.loss's analytic gradient against central finite differences of the same forward."""
    model.loss(obs, act, nxt, *history)
    grads = {name: g.copy() for name, g in model.P.grad.items()}
    x = model._encoder_input(obs, "obs", *history)
    columns = model._window_columns(x, act, np.asarray(nxt, np.float64))

    def f(P):
        recon, pred, _ = model._forward(*columns)
        return recon + pred, grads
    errors = grad_check(f, model.P)
    assert len(errors) == len(model.P.names())
    assert max(errors.values()) < GRAD_TOL, sorted(errors.items(), key=lambda kv: -kv[1])[:3]


@pytest.mark.parametrize("k,encoding,state_input", [(1, "onehot", "frame"), (3, "index", "frame"),
                                                     (3, "onehot", "frame"), (5, "index", "frame"),
                                                     (1, "index", "markov"), (3, "onehot", "markov")])
def test_loss_grad_check_through_time_with_every_option(k, encoding, state_input):
    model = PlannerSMAWM(cfg_(action_encoding=encoding, state_input=state_input, rollout_steps=k), seed=13,
                         dtype=np.float64)
    rng = np.random.default_rng(k)
    obs, act, nxt = random_windows(rng, k=k)
    history = random_history(rng) if state_input == "markov" else ()
    assert_loss_gradients(model, obs, act, nxt, *history)


def test_kstep_loss_value_is_recon_plus_the_mean_open_loop_mse_of_predict():
    """loss = MSE(o_t, dec(s_t)) + (1/k) sum_j MSE(o_{t+j}, dec(s_{t+j})), s_{t+j} predict()'s rollout."""
    for state_input in ("frame", "markov"):
        model = PlannerSMAWM(cfg_(state_input=state_input, rollout_steps=4), seed=3, dtype=np.float64)
        rng = np.random.default_rng(4)
        obs, act, nxt = random_windows(rng, B=9, k=4)
        history = random_history(rng, B=9) if state_input == "markov" else ()
        total, _ = model.loss(obs, act, nxt, *history)
        recon = ((model.decode(model.encode(obs, *history)) - obs) ** 2).mean()
        per_step = ((model.predict(obs, act, *history) - nxt) ** 2).mean(axis=(0, 2))           # (k,)
        assert model.terms["recon"] == pytest.approx(recon, rel=1e-12)
        assert total == pytest.approx(recon + per_step.mean(), rel=1e-12)
    first, _ = model.loss(obs, act, nxt)                          # None: the first step of an episode
    assert first == pytest.approx(model.loss(obs, act, nxt, obs, np.zeros((9, 3), int))[0], rel=1e-12)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_one_step_frame_index_is_the_papers_loss_and_training_bit_for_bit(dtype):
    """k = 1, one frame, index actions: the paper's model. The same loss and gradient to the last bit as
    smawm.SMAWM, and a fixed-seed training run gives the same parameters."""
    paper, ours = smawm.SMAWM(seed=6, dtype=dtype), PlannerSMAWM(cfg_(), seed=6, dtype=dtype)
    obs, act, nxt = random_batch(np.random.default_rng(6), B=33)
    want, _ = paper.loss(obs, act, nxt)
    total, _ = ours.loss(obs, act[:, None], nxt[:, None])            # a window of one step
    assert total == want and np.array_equal(ours.P.grad_flat, paper.P.grad_flat)
    data, tcfg = action_driven_dataset(20, 20, seed=3), TrainConfig(epochs=2, batch_size=64)
    a_model = smawm.train_smawm(data, tcfg=tcfg, verbose=False)[0]
    b_model = planner.train(data, cfg_(), tcfg)[0]
    np.testing.assert_array_equal(a_model.P.flat, b_model.P.flat)


def test_action_codes_and_parameter_counts():
    actions = np.array([[0, 2, 4], [1, 3, 0]])                      # (B=2, K=3)
    index = PlannerSMAWM(cfg_())._action_columns(actions)
    assert index.shape == (1, 3, 2) and index.dtype == np.float32     # (A, K, B)
    np.testing.assert_array_equal(index[0], [[-1, -0.5], [0, 0.5], [1, -1]])
    onehot = PlannerSMAWM(cfg_(action_encoding="onehot"))._action_columns(actions)
    assert onehot.shape == (5, 3, 2)
    np.testing.assert_array_equal(onehot.argmax(0), actions.T)
    np.testing.assert_array_equal(onehot.sum(0), 1)
    for total, breakdown, kw in ((1630, (425, 370, 415, 420), dict(action_encoding="onehot")),
                                 (1720, (555, 370, 375, 420), dict(state_input="markov"))):   # 10 + 10 + 3
        counts = PlannerSMAWM(cfg_(**kw)).param_breakdown()
        assert counts == dict(zip(("encoder", "edge", "node", "decoder"), breakdown), total=total)


@pytest.mark.parametrize("encoding", ["index", "onehot"])
def test_markov_inputs_are_the_frame_its_difference_and_the_last_joint_action(encoding):
    cfg = cfg_(obs_dim=2, action_encoding=encoding, state_input="markov")
    E, T, d, K = 2, 4, 2, 3
    obs = (np.arange(E * T * d) ** 2 * 0.01).reshape(E, T, d)                 # distinct differences
    actions = np.random.default_rng(0).integers(0, 5, (E, T, K))
    x = planner.markov_inputs(obs, actions, cfg, np.float64)
    code = lambda a: planner.action_code(a, cfg, np.float64).reshape(*a.shape[:-1], -1)
    assert x.shape == (E, T, 2 * d + K * cfg.action_dim) == (E, T, cfg.input_dim)
    np.testing.assert_array_equal(x[..., :d], obs)                                       # o_t
    np.testing.assert_array_equal(x[:, 1:, d:2 * d], obs[:, 1:] - obs[:, :-1])           # o_t - o_{t-1}
    np.testing.assert_array_equal(x[:, 1:, 2 * d:], code(actions[:, :-1]))               # a_{t-1}
    np.testing.assert_array_equal(x[:, 0, d:2 * d], 0.0)                                 # o_{-1} = o_0
    none = -1.0 if encoding == "index" else np.tile([1.0, 0, 0, 0, 0], K)                # a_{-1} = none
    np.testing.assert_array_equal(x[0, 0, 2 * d:], none)


def test_markov_history_reaches_the_encoder_in_the_api_and_the_training_windows():
    """encode(o_t, o_{t-1}, a_{t-1}) and encode(o_0) (a first step) read the x_t of markov_inputs, and
    so do the training windows, at each window's start."""
    cfg = cfg_(state_input="markov", rollout_steps=4)
    model = PlannerSMAWM(cfg, seed=4, dtype=np.float64)
    data = action_driven_dataset(6, 8, seed=1)
    obs, act = data["obs"].astype(np.float64), data["actions"]
    x = planner.markov_inputs(obs, act, cfg, np.float64)                    # (6, 8, 23)
    enc = lambda x: model.enc.forward(model.P, x.T)[0].T
    np.testing.assert_array_equal(model.encode(obs[:, 5], obs[:, 4], act[:, 4]), enc(x[:, 5]))
    np.testing.assert_array_equal(model.encode(obs[:, 0]), enc(x[:, 0]))
    assert not np.allclose(model.encode(obs[:, 5]), enc(x[:, 5]))             # the history matters
    train, val = model.batches(data, 0.0, np.random.default_rng(0))
    assert val is None and train.obs.shape == (23, 6 * 2)
    np.testing.assert_allclose(train.obs.T, x[:, ::4].reshape(12, 23), rtol=1e-6, atol=1e-7)
    targets = data["next_obs"].reshape(12, 4, 10).transpose(1, 2, 0)          # o_{t+1} .. o_{t+4}
    np.testing.assert_array_equal(train.next_obs, targets)                    # (4, obs_dim, 12)


def test_windows_are_non_overlapping_runs_of_k_steps_of_one_episode():
    E, T, k = 3, 10, 4                                              # 2 windows per episode, t = 0 and 4
    code = np.arange(E * T, dtype=np.float32).reshape(E, T, 1)      # 10 * episode + step
    obs, nxt, act = code + 0.0, code + 1.0, code.astype(np.int64) % 5
    w_obs, w_act, w_nxt = planner.episode_windows(obs, act, nxt, k)
    assert w_obs.shape == (E * 2, 1) and w_act.shape == (E * 2, k, 1) and w_nxt.shape == (E * 2, k, 1)
    np.testing.assert_array_equal(w_obs[:, 0], [0, 4, 10, 14, 20, 24])
    np.testing.assert_array_equal(w_nxt[:, :, 0], w_obs + 1 + np.arange(k))        # o_{t+1} .. o_{t+k}
    np.testing.assert_array_equal(w_act[:, :, 0], (w_obs + np.arange(k)) % 5)      # a_t .. a_{t+k-1}


def test_kstep_training_keeps_the_best_epoch_by_the_kstep_validation_loss():
    data = action_driven_dataset(20, 12, seed=3)
    tcfg = TrainConfig(epochs=4, batch_size=8, lr=3e-3, lr_final=100.0, seed=0)
    model, h = planner.train(data, cfg_(rollout_steps=3), tcfg)
    assert h["n_train"] == 18 * 4 and h["n_val"] == 2 * 4           # 12 // 3 windows per episode
    assert h["best_epoch"] < tcfg.epochs and h["val_loss"][-1] > 2 * min(h["val_loss"])
    _, val = smawm.split_episodes(20, tcfg.val_fraction, np.random.default_rng(tcfg.seed))
    windows = planner.episode_windows(data["obs"][val], data["actions"][val], data["next_obs"][val], 3)
    total, _ = model.loss(*windows)
    assert total == pytest.approx(min(h["val_loss"]), rel=1e-5)


def momentum_dataset(n_episodes, n_steps, seed, K=2, step=0.2, damping=0.5):
    """K agents on a plane whose action pushes their velocity; the positions move with the OLD
    velocity, as in MPE2, so a_t first shows in o_{t+2}. The observation is the K positions
    (2K values), no velocity: a one-step loss cannot see what the actions do."""
    rng = np.random.default_rng(seed)
    pos, vel = rng.uniform(-1, 1, (n_episodes, K, 2)), np.zeros((n_episodes, K, 2))
    actions = rng.integers(0, 5, (n_episodes, n_steps, K))
    obs, nxt = [], []
    for t in range(n_steps):
        obs.append(pos.reshape(n_episodes, 2 * K))
        pos = pos + vel
        vel = damping * vel + step * MOVES[actions[:, t]]
        nxt.append(pos.reshape(n_episodes, 2 * K))
    return {"obs": np.stack(obs, 1).astype(np.float32), "next_obs": np.stack(nxt, 1).astype(np.float32),
            "actions": actions}


def test_ten_step_training_beats_one_step_training_when_actions_act_later():
    """Trained alike (but k; k = 1 takes 10x the Adam steps), the k = 10 model's 10-step open-loop
    rollouts are far better: it has learnt what the actions do."""
    data, heldout = momentum_dataset(200, 10, seed=0), momentum_dataset(100, 10, seed=99)
    errors = {}
    for k in (1, 10):
        cfg = cfg_(n_agents=2, obs_dim=4, action_encoding="onehot", rollout_steps=k)
        model, _ = planner.train(data, cfg, TrainConfig(epochs=60, batch_size=16, lr=1e-2, seed=0))
        pred = model.predict(heldout["obs"][:, 0], heldout["actions"])                 # (100, 10, 4)
        errors[k] = ((pred - heldout["next_obs"]) ** 2).mean()
    persistence = ((heldout["next_obs"] - heldout["obs"][:, :1]) ** 2).mean()
    assert errors[10] < 0.5 * errors[1] and errors[10] < 0.5 * persistence, (errors, persistence)  # 0.15x


def test_markov_one_step_prediction_sees_the_velocity_a_frame_model_cannot():
    """In momentum_dataset o_{t+1} = o_t + 0.9 (o_t - o_{t-1}) + 0.2 move(a_{t-1}): x_t determines it, o_t
    does not. Trained alike on the one-step loss, the markov model predicts o_{t+1} far better."""
    data = momentum_dataset(200, 10, seed=0, damping=0.9)
    errors = {}
    for state_input in ("frame", "markov"):
        cfg = cfg_(n_agents=2, obs_dim=4, action_encoding="onehot", state_input=state_input)
        _, h = planner.train(data, cfg, TrainConfig(epochs=20, batch_size=32, lr=1e-2))
        errors[state_input] = min(h["val_pred"])
    assert errors["markov"] < 0.5 * errors["frame"], errors          # 0.3x; 0.7x without o_t - o_{t-1}


def test_save_load_round_trip_and_bad_input(tmp_path):
    markov = PlannerSMAWM(PlannerConfig(), seed=8)
    path = tmp_path / "markov.npz"
    markov.save(path)
    with np.load(path) as f:
        assert json.loads(str(f["__meta__"]))["config"]["state_input"] == "markov"
    loaded = PlannerSMAWM.load(path, markov.cfg)
    rng = np.random.default_rng(2)
    obs, act = rng.uniform(-2, 2, (6, 10)), rng.integers(0, 5, (6, 3, 3))
    prev_obs, prev_act = random_history(rng, B=6)
    np.testing.assert_array_equal(loaded.predict(obs, act, prev_obs, prev_act),
                                  markov.predict(obs, act, prev_obs, prev_act))
    with pytest.raises(ValueError, match="config"):
        PlannerSMAWM.load(path, PlannerConfig(action_encoding="index"))
    with pytest.raises(ValueError, match="holds a 'planner_smawm' model"):
        smawm.SMAWM.load(path)
    for bad, field in ((dict(state_input="velocity"), "state_input"), (dict(action_encoding="binary"),
                       "action_encoding"), (dict(rollout_steps=0), "rollout_steps")):
        with pytest.raises(ValueError, match=f"PlannerConfig.{field}"):
            PlannerConfig(**bad)
    obs, (prev_obs, prev_act) = np.zeros((5, 10)), random_history(np.random.default_rng(0))
    with pytest.raises(ValueError, match="prev_obs, prev_actions: a 'frame' model reads o_t alone"):
        PlannerSMAWM(cfg_()).encode(obs, prev_obs, prev_act)
    with pytest.raises(ValueError, match="give both, or neither"):
        markov.encode(obs, prev_obs)
    with pytest.raises(ValueError, match=r"prev_obs: expected shape \(5, 10\)"):
        markov.encode(obs, prev_obs[:4], prev_act)
    with pytest.raises(ValueError, match=r"prev_actions: action ids must be in 0\.\.4"):
        markov.predict(obs, np.zeros((5, 2, 3), int), prev_obs, prev_act + 5)
    data = action_driven_dataset(10, 6, seed=0)
    with pytest.raises(ValueError, match=r"PlannerConfig\.rollout_steps: 7 steps are longer than an episode"):
        planner.train(data, cfg_(rollout_steps=7), TrainConfig(epochs=1))
    obs, act, nxt = random_windows(np.random.default_rng(0), k=3)
    with pytest.raises(ValueError, match=r"next_obs: expected shape \(5, 3, 10\)"):
        markov.loss(obs, act, nxt[:, :2])


def test_one_hot_one_step_prediction_beats_nothing_moves_when_actions_move_things():
    data = action_driven_dataset(200, 50, seed=0)
    tcfg = TrainConfig(epochs=6, batch_size=128, seed=0)
    model, h = planner.train(data, cfg_(action_encoding="onehot"), tcfg)
    obs, act, nxt = validation_transitions(data, tcfg)
    s = model.encode(obs)
    o_t, o_next = model.decode(s), model.decode(model.transition(s, act))
    true_change = nxt - obs
    nothing_moves = (true_change ** 2).mean()                       # = MSE(o_{t+1}, o_t)
    # the predicted change (which cancels the autoencoder's own reconstruction error)
    assert (((o_next - o_t) - true_change) ** 2).mean() < 0.75 * nothing_moves   # measured 0.50x
    assert ((o_next - nxt) ** 2).mean() < ((o_t - nxt) ** 2).mean()


def test_prediction_error_feeds_a_markov_model_the_history_at_each_window():
    held = envs.make_dataset("expert", 4, 20, seed=5)
    obs, nxt = envs.learner_obs(held["obs"]), envs.learner_obs(held["next_obs"])
    windows = [(e, t0) for e in range(4) for t0 in range(0, 16, 5)]       # built here the slow way

    def markov(o0, acts, prev_obs, prev_actions):     # the history: o_{t-1}, a_{t-1}; o_0 and "none" at t = 0
        prev = [(obs[e, t0 - 1], held["actions"][e, t0 - 1]) if t0 else (obs[e, 0], 0 * held["actions"][e, 0])
                for e, t0 in windows]
        assert np.array_equal(o0, np.array([obs[e, t0] for e, t0 in windows]))
        assert np.array_equal(prev_obs, np.array([p for p, _ in prev]))
        assert np.array_equal(prev_actions, np.array([a for _, a in prev]))
        return np.array([nxt[e, t0:t0 + 5] for e, t0 in windows])

    assert np.allclose(run_all.prediction_error(markov, held, 5, planner.previous_step), 0)
