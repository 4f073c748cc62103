"""Tests of smawm.py: the layer kit (every layer's hand-written backward against finite
differences, the checker catching a broken backward, Adam, clipping, initialization,
the checked save/load format) and the SMAWM world model (the gradient of the full
loss, the parameter counts, training, rollouts, save/load, input checks)."""
import json
import zipfile
from dataclasses import asdict

import numpy as np
import pytest

import envs
import smawm
from smawm import (MLP, Adam, Params, SMAWM, SMAWMConfig, TrainConfig, clip_grad_norm, grad_check,
                   layernorm_backward, layernorm_forward, linear_backward, linear_forward, load_params,
                   mse_loss, relu_backward, relu_forward, save_params, tanh_backward, tanh_forward)

GRAD_TOL = 1e-6


# ----------------------------------------------------------------------------------
# The kit: gradient checks of every layer (float64)
# ----------------------------------------------------------------------------------

def layer_check(forward, backward, x, params, rng):
    """grad_check of loss = sum(forward(x, *params) * R) for a fixed random R, with the
    input x itself as one of the checked arrays. -> {name: relative error}"""
    names = ["x"] + [f"p{i}" for i in range(len(params))]
    P = Params({n: a.shape for n, a in zip(names, [x, *params])}, np.float64)
    for n, a in zip(names, [x, *params]):
        P[n] = a
    out, _ = forward(P["x"], *[P[n] for n in names[1:]])
    R = rng.standard_normal(out.shape)

    def f(P):
        out, cache = forward(P["x"], *[P[n] for n in names[1:]])
        grads = backward(R, cache)
        grads = grads if isinstance(grads, tuple) else (grads,)
        return float((out * R).sum()), dict(zip(names, grads))
    return grad_check(f, P)


def test_linear_grad_check():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((6, 12))                      # (I, N): one column per example
    errors = layer_check(linear_forward, linear_backward, x,
                         [rng.standard_normal((5, 6)), rng.standard_normal((5, 1))], rng)
    assert max(errors.values()) < GRAD_TOL, errors


@pytest.mark.parametrize("shape", [(10, 7), (10, 12)])
def test_layernorm_grad_check(shape):
    rng = np.random.default_rng(1)
    errors = layer_check(layernorm_forward, layernorm_backward, rng.standard_normal(shape),
                         [rng.uniform(0.5, 1.5, (10, 1)), rng.standard_normal((10, 1))], rng)
    assert max(errors.values()) < GRAD_TOL, errors


def test_relu_and_tanh_grad_check():
    rng = np.random.default_rng(2)
    # away from relu's kink at 0, where finite differences straddle two slopes
    x = rng.uniform(0.05, 2.0, (6, 5)) * rng.choice([-1.0, 1.0], (6, 5))
    for fwd, bwd in [(relu_forward, relu_backward), (tanh_forward, tanh_backward)]:
        errors = layer_check(fwd, bwd, x, [], rng)
        assert errors["x"] < GRAD_TOL, (fwd.__name__, errors)


def test_relu_values():
    x = np.array([[-2.0, -0.0, 0.0, 0.5, 3.0]])
    out, mask = relu_forward(x)
    np.testing.assert_array_equal(out, [[0, 0, 0, 0.5, 3.0]])
    np.testing.assert_array_equal(relu_backward(np.ones_like(x), mask), [[0, 0, 0, 1, 1]])


@pytest.mark.parametrize("norm,act", [(True, "relu"), (False, "relu"), (False, "tanh")])
def test_mlp_grad_check(norm, act):
    rng = np.random.default_rng(3)
    net = MLP("net", (6, 8, 7, 4), norm=norm, act=act)
    shapes = dict(net.shapes(), x=(6, 10))
    P = Params(shapes, np.float64)
    net.init(P, rng)
    P["x"] = rng.standard_normal((6, 10))                 # (in, N)
    R = rng.standard_normal((4, 10))

    def f(P):
        P.zero_grad()
        out, cache = net.forward(P, P["x"])
        P.grad["x"] += net.backward(P, R, cache)
        return float((out * R).sum()), P.grad
    errors = grad_check(f, P)
    assert max(errors.values()) < GRAD_TOL, errors


def test_mse_loss_grad_check_and_value():
    rng = np.random.default_rng(4)
    pred, target = rng.standard_normal((6, 3)), rng.standard_normal((6, 3))
    loss, _ = mse_loss(pred, target)
    assert loss == pytest.approx(float(((pred - target) ** 2).mean()), rel=1e-12)
    P = Params({"pred": pred.shape}, np.float64)
    P["pred"] = pred
    errors = grad_check(lambda P: (lambda l, d: (l, {"pred": d}))(*mse_loss(P["pred"], target)), P)
    assert errors["pred"] < GRAD_TOL


def test_layers_give_the_same_values_in_any_memory_order():
    """Inputs in C or Fortran memory order (a transposed batch-first array) give the same numbers."""
    rng = np.random.default_rng(5)
    net = MLP("m", (10, 10, 10, 7))
    P = Params(net.shapes(), np.float32)
    net.init(P, rng)
    x = rng.standard_normal((10, 300)).astype(np.float32)
    out_c, cache_c = net.forward(P, x)
    out_f, cache_f = net.forward(P, np.asfortranarray(x))
    np.testing.assert_allclose(out_c, out_f, rtol=1e-6, atol=1e-6)
    d = rng.standard_normal(out_c.shape).astype(np.float32)
    P.zero_grad()
    dx_c = net.backward(P, d, cache_c)
    g_c = P.grad_flat.copy()
    P.zero_grad()
    dx_f = net.backward(P, np.asfortranarray(d), cache_f)
    np.testing.assert_allclose(dx_c, dx_f, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(g_c, P.grad_flat, rtol=1e-5, atol=1e-5)


# ----------------------------------------------------------------------------------
# The checker itself must catch a wrong backward
# ----------------------------------------------------------------------------------

def test_grad_check_catches_a_broken_backward():
    def broken_linear_backward(dout, cache):           # forgets the factor W in dx
        dx, dW, db = linear_backward(dout, cache)
        return np.ones_like(cache.W).T @ dout, dW, db

    def half_bias_backward(dout, cache):                # db off by a factor 2
        dx, dW, db = linear_backward(dout, cache)
        return dx, dW, 0.5 * db

    rng = np.random.default_rng(6)
    x, W, b = rng.standard_normal((3, 4)), rng.standard_normal((3, 3)), rng.standard_normal((3, 1))
    good = layer_check(linear_forward, linear_backward, x, [W, b], rng)
    assert max(good.values()) < GRAD_TOL
    bad = layer_check(linear_forward, broken_linear_backward, x, [W, b], rng)
    assert bad["x"] > 1e-2 and bad["p0"] < GRAD_TOL            # exactly the broken array flagged
    bad = layer_check(linear_forward, half_bias_backward, x, [W, b], rng)
    assert bad["p1"] > 1e-2 and bad["x"] < GRAD_TOL


def test_grad_check_refuses_float32():
    P = Params({"w": (2,)}, np.float32)
    with pytest.raises(ValueError, match="float64"):
        grad_check(lambda P: (0.0, P.grad), P)


# ----------------------------------------------------------------------------------
# Optimization, initialization
# ----------------------------------------------------------------------------------

def test_adam_two_steps_by_hand():
    P = Params({"w": (3,)}, np.float64)
    P["w"] = [1.0, -2.0, 0.5]
    lr, b1, b2, eps = 0.1, 0.9, 0.999, 1e-8
    opt = Adam(P, lr=lr, betas=(b1, b2), eps=eps)
    g1, g2 = np.array([0.5, -1.0, 2.0]), np.array([-0.1, 0.3, 1.0])
    w, m, v = P["w"].copy(), np.zeros(3), np.zeros(3)
    for t, g in enumerate([g1, g2], start=1):
        P.grad["w"][...] = g
        opt.step()
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        w = w - lr * (m / (1 - b1 ** t)) / (np.sqrt(v / (1 - b2 ** t)) + eps)
        np.testing.assert_allclose(P["w"], w, rtol=1e-12)
    # with bias correction the first step moves every weight by lr, whatever |g|
    P2 = Params({"w": (3,)}, np.float64)
    opt2 = Adam(P2, lr=lr)
    P2.grad["w"][...] = g1
    opt2.step()
    np.testing.assert_allclose(P2["w"], -lr * np.sign(g1), rtol=1e-6)


def test_adam_minimizes_a_quadratic():
    target = np.array([3.0, -1.0, 0.25, 10.0])
    P = Params({"w": (4,)}, np.float64)
    opt = Adam(P, lr=0.05)
    for _ in range(3000):
        P.grad["w"][...] = 2 * (P["w"] - target)
        opt.step()
        opt.lr *= 0.999
    np.testing.assert_allclose(P["w"], target, atol=1e-3)


def test_clip_grad_norm():
    P = Params({"a": (2,), "b": (1,)}, np.float64)
    P.grad["a"][...], P.grad["b"][...] = [3.0, 0.0], [4.0]          # global norm 5
    assert clip_grad_norm(P, 10.0) == pytest.approx(5.0)
    np.testing.assert_allclose(P.grad_flat, [3.0, 0.0, 4.0])  # below the limit: untouched
    assert clip_grad_norm(P, 4.0) == pytest.approx(5.0)
    np.testing.assert_allclose(P.grad_flat, [2.4, 0.0, 3.2], rtol=1e-5)
    assert clip_grad_norm(P, 1.0) == pytest.approx(4.0, rel=1e-5)
    np.testing.assert_allclose(np.linalg.norm(P.grad_flat), 1.0, rtol=1e-5)
    np.testing.assert_allclose(P.grad_flat / np.linalg.norm(P.grad_flat), [0.6, 0.0, 0.8], rtol=1e-6)


def test_orthogonal_init_is_orthogonal():
    rng = np.random.default_rng(7)
    net = MLP("pi", (6, 12, 5), norm=False, act="tanh")
    P = Params(net.shapes(), np.float64)
    net.init(P, rng, init="orthogonal", gains=np.sqrt(2.0), out_gain=0.01)
    W0, W1 = P["pi.0.W"], P["pi.1.W"]                     # (12, 6): orthonormal columns; (5, 12): rows
    np.testing.assert_allclose(W0.T @ W0, 2.0 * np.eye(6), atol=1e-12)
    np.testing.assert_allclose(W1 @ W1.T, 1e-4 * np.eye(5), atol=1e-12)
    assert np.all(P["pi.0.b"] == 0) and np.all(P["pi.1.b"] == 0)


def test_torch_init_bounds_and_layernorm_identity():
    rng = np.random.default_rng(8)
    net = MLP("e", (10, 20, 3))
    P = Params(net.shapes(), np.float64)
    net.init(P, rng)
    assert np.abs(P["e.0.W"]).max() <= 1 / np.sqrt(10) and np.abs(P["e.1.W"]).max() <= 1 / np.sqrt(20)
    assert np.abs(P["e.0.W"]).max() > 0.9 / np.sqrt(10)          # the whole range is used
    assert np.all(P["e.0.g"] == 1) and np.all(P["e.0.beta"] == 0)


def test_params_are_views_of_one_flat_vector():
    P = Params({"a": (2, 3), "b": (4,)}, np.float32)
    P["a"] = np.arange(6).reshape(2, 3)
    P["b"] = 7
    np.testing.assert_array_equal(P.flat, [0, 1, 2, 3, 4, 5, 7, 7, 7, 7])
    P.grad["b"] += 1
    assert P.grad_flat[6:].sum() == 4
    assert P.size() == 10 and P.size("a") == 6


# ----------------------------------------------------------------------------------
# Saving and loading
# ----------------------------------------------------------------------------------

@pytest.fixture
def saved(tmp_path):
    P = Params({"w": (3, 2), "b": (2,)}, np.float32)
    P.flat[...] = np.arange(8, dtype=np.float32)
    path = tmp_path / "p.npz"
    save_params(path, P, "toy", {"size": 3})
    return path, P


def test_save_load_roundtrip(saved):
    path, P = saved
    Q = load_params(path, "toy", {"size": 3})
    np.testing.assert_array_equal(Q.flat, P.flat)
    assert Q.shapes == P.shapes and Q.dtype == P.dtype


def test_load_refuses_other_kind_and_config(saved):
    path, _ = saved
    with pytest.raises(ValueError, match="'toy' model, expected 'vae'"):
        load_params(path, "vae", {"size": 3})
    with pytest.raises(ValueError, match="config"):
        load_params(path, "toy", {"size": 4})


def rewrite_meta(path, **changes):
    with np.load(path) as f:
        meta, flat = json.loads(str(f["__meta__"])), f["flat"]
    meta.update(changes)
    np.savez(path, __meta__=np.array(json.dumps(meta)), flat=flat)


def test_load_refuses_other_version_and_shapes(saved):
    path, _ = saved
    rewrite_meta(path, format_version=smawm.FORMAT_VERSION + 1)
    with pytest.raises(ValueError, match="format version"):
        load_params(path, "toy", {"size": 3})
    rewrite_meta(path, format_version=2)                       # the batch-first kit's files: W (in, out)
    with pytest.raises(ValueError, match="format version 2, expected 3 .an older file"):
        load_params(path, "toy", {"size": 3})
    rewrite_meta(path, format_version=smawm.FORMAT_VERSION, shapes=[["w", [3, 3]], ["b", [2]]])
    with pytest.raises(ValueError, match="parameter vector of shape"):
        load_params(path, "toy", {"size": 3})
    rewrite_meta(path, shapes={"w": [3, 2], "b": [2]})         # version 1's header, relabelled 2
    with pytest.raises(ValueError, match="malformed header"):
        load_params(path, "toy", {"size": 3})


def test_load_keeps_the_order_of_the_arrays(tmp_path):
    """Names that sort differently from their order in the flat vector come back right."""
    P = Params({"z": (2,), "a": (3,), "m": (1,)}, np.float64)
    P["z"], P["a"], P["m"] = [1, 2], [3, 4, 5], [6]
    save_params(tmp_path / "o.npz", P, "toy", {})
    Q = load_params(tmp_path / "o.npz", "toy", {})
    assert Q.names() == ["z", "a", "m"]
    for name in "zam":
        np.testing.assert_array_equal(Q[name], P[name])


def test_load_refuses_corrupted_and_truncated_files(saved, tmp_path):
    path, _ = saved
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:          # flip one byte inside the stored parameter vector
        info = z.getinfo("flat.npy")
    data_start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    raw[data_start + info.file_size - 5] ^= 0xFF
    flipped = tmp_path / "flipped.npz"
    flipped.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="checksum mismatch|not a readable"):
        load_params(flipped, "toy", {"size": 3})
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[:len(raw) // 2])
    with pytest.raises(ValueError, match="not a readable parameter file"):
        load_params(truncated, "toy", {"size": 3})


# ----------------------------------------------------------------------------------
# SMAWM: the gradient of the full loss, parameter counts
# ----------------------------------------------------------------------------------

def random_batch(rng, B=6, K=3, obs_dim=10):
    return (rng.uniform(-2, 2, (B, obs_dim)), rng.integers(0, 5, (B, K)),
            rng.uniform(-2, 2, (B, obs_dim)))


def smawm_loss_check(cfg, seed, max_per_array=None):
    """grad_check of the whole SMAWM loss: analytic gradient from model.loss (forward +
    backward), numeric from the same forward."""
    model = SMAWM(cfg, seed=seed, dtype=np.float64)
    obs, act, nxt = random_batch(np.random.default_rng(seed), K=cfg.n_agents, obs_dim=cfg.obs_dim)
    model.loss(obs, act, nxt)
    grads = {k: v.copy() for k, v in model.P.grad.items()}
    checked = (model._encoder_input(obs).T, model._action_columns(act), nxt.T)     # the loss's columns

    def f(P):      # P is model.P, perturbed in place by grad_check
        recon, pred, _ = model._forward(*checked)
        return recon + pred, grads
    return grad_check(f, model.P, max_per_array=max_per_array)


def test_smawm_full_loss_grad_check():
    errors = smawm_loss_check(SMAWMConfig(), seed=11)
    assert len(errors) == len(SMAWM(SMAWMConfig()).P.names())
    assert max(errors.values()) < GRAD_TOL, sorted(errors.items(), key=lambda kv: -kv[1])[:3]


def test_smawm_grad_check_deeper_and_wider_variants():
    for cfg in (smawm.PAPER_CONFIGS[1850], smawm.PAPER_CONFIGS[2110]):
        errors = smawm_loss_check(cfg, seed=12, max_per_array=12)
        assert max(errors.values()) < GRAD_TOL, (cfg, max(errors.values()))


def test_smawm_loss_value_is_the_sum_of_the_two_mses():
    model = SMAWM(SMAWMConfig(), seed=3, dtype=np.float64)
    obs, act, nxt = random_batch(np.random.default_rng(3), B=9)
    total, _ = model.loss(obs, act, nxt)
    s = model.encode(obs)
    recon = ((model.decode(s) - obs) ** 2).mean()
    pred = ((model.decode(model.transition(s, act)) - nxt) ** 2).mean()
    assert total == pytest.approx(recon + pred, rel=1e-12)
    assert model.terms["recon"] == pytest.approx(recon, rel=1e-12)


@pytest.mark.parametrize("total,breakdown,cfg", [
    (1590, (425, 370, 375, 420), smawm.PAPER_CONFIGS[1590]),
    (1850, (555, 370, 375, 550), SMAWMConfig(hidden=(10, 10, 10))),
    (2110, (590, 470, 480, 570), SMAWMConfig(latent_dim=10)),
])
def test_parameter_counts(total, breakdown, cfg):
    model = SMAWM(cfg)
    counts = model.param_breakdown()
    assert counts == dict(zip(("encoder", "edge", "node", "decoder"), breakdown), total=total)
    assert model.P.flat.size == total
    assert f"encoder {breakdown[0]} + edge {breakdown[1]} + node {breakdown[2]} + decoder {breakdown[3]} " \
           f"= {total} parameters" in model.describe()


def test_transition_is_equivariant_to_relabelling_the_agents():
    """Shared f_edge / f_node over all ordered pairs: permuting the agent slots of s and a
    permutes delta_s the same way (a bug in the pair indexing breaks this)."""
    model = SMAWM(SMAWMConfig(), seed=5, dtype=np.float64)
    rng = np.random.default_rng(5)
    s, act = rng.standard_normal((8, 15)), rng.integers(0, 5, (8, 3))
    perm = np.array([2, 0, 1])
    out = model.transition(s, act).reshape(8, 3, 5)
    out_perm = model.transition(s.reshape(8, 3, 5)[:, perm].reshape(8, 15), act[:, perm]).reshape(8, 3, 5)
    np.testing.assert_allclose(out_perm, out[:, perm], rtol=1e-12, atol=1e-12)
    # and the pair list: every ordered pair once, no self-pairs
    pairs = set(zip(model.sender.tolist(), model.receiver.tolist()))
    assert len(pairs) == 6 == len(model.sender) and all(i != j for i, j in pairs)
    np.testing.assert_array_equal(model.receiver, np.repeat(np.arange(3), 2))     # sorted by receiver


# ----------------------------------------------------------------------------------
# SMAWM: training
# ----------------------------------------------------------------------------------

MOVES = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], float)   # MPE's action directions


def action_driven_dataset(n_episodes, n_steps, seed, step=0.2):
    """A stand-in world in simple_adversary's observation format where the joint action
    moves the agents at once (p += step * direction, no velocity), so o_{t+1} - o_t
    is a function of (o_t, a_t) and "nothing moves" is a baseline a model can beat."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-1, 1, (n_episodes, 5, 2))                # adversary, agent_0, agent_1, lm0, lm1
    actions = rng.integers(0, 5, (n_episodes, n_steps, 3))

    def observe(p):                                             # agent_0's view; the goal is lm0
        me = p[:, 1]
        return np.concatenate([p[:, 3] - me, p[:, 3] - me, p[:, 4] - me, p[:, 0] - me, p[:, 2] - me],
                              axis=1).astype(np.float32)
    obs, nxt = [], []
    for t in range(n_steps):
        obs.append(observe(pos))
        pos = pos.copy()
        pos[:, :3] += step * MOVES[actions[:, t]]
        nxt.append(observe(pos))
    return {"obs": np.stack(obs, 1), "next_obs": np.stack(nxt, 1), "actions": actions}


def validation_transitions(data, tcfg):
    _, val = smawm.split_episodes(len(data["obs"]), tcfg.val_fraction, np.random.default_rng(tcfg.seed))
    return smawm.transitions({k: data[k][val] for k in ("obs", "actions", "next_obs")})


def test_training_on_the_random_dataset_beats_the_mean_observation():
    data = envs.make_dataset("random", n_episodes=200, n_steps=100, seed=1)
    tcfg = TrainConfig(epochs=6, batch_size=128, seed=0)
    model, h = smawm.train_smawm(data, tcfg=tcfg, verbose=False)
    assert len(h["val_loss"]) == 6 and h["n_train"] == 18000 and h["n_val"] == 2000
    best = min(h["val_loss"])
    assert h["val_loss"][h["best_epoch"] - 1] == best
    obs, act, nxt = validation_transitions(data, tcfg)
    mean_obs = ((obs - obs.mean(0)) ** 2).mean() + ((nxt - obs.mean(0)) ** 2).mean()   # learns nothing
    assert best < mean_obs / 3                                        # measured: 0.46 vs 3.27
    assert h["val_loss"][-1] < h["val_loss"][0]
    # the returned (best-epoch) model reproduces the recorded validation loss
    total, _ = model.loss(obs, act, nxt)
    assert total == pytest.approx(best, rel=1e-4)
    # In MPE2 the position moves with the OLD velocity before the action acts, and the
    # observation has no velocity: a_t first shows in o_{t+2}, so no model beats
    # o_{t+1} = o_t here (see the README). The transition must still not be worse
    # than leaving the latent state where it is.
    s = model.encode(obs)
    assert ((model.decode(model.transition(s, act)) - nxt) ** 2).mean() < ((model.decode(s) - nxt) ** 2).mean()


def validation_loss(model, data, tcfg):
    """The model's validation loss recomputed from scratch on train_smawm's own split."""
    obs, act, nxt = validation_transitions(data, tcfg)
    return smawm.evaluate(model, smawm.Batches(obs.T, model._action_columns(act), nxt.T, np.float32))["loss"]


@pytest.mark.parametrize("train", [smawm.train_smawm, smawm.train_autoencoder])
def test_training_returns_the_best_validation_epoch_not_the_last(train):
    """lr grows from 3e-3 to 100 over the run (lr_final > lr), so the last epoch
    diverges and is far worse than an earlier one: the returned model must be that
    earlier epoch's (keep_best), and the last one's with keep_best=False."""
    data = action_driven_dataset(20, 20, seed=3)
    tcfg = TrainConfig(epochs=4, batch_size=32, lr=3e-3, lr_final=100.0, seed=0)
    model, h = train(data, tcfg=tcfg, verbose=False)
    best = min(h["val_loss"])
    assert h["best_epoch"] < tcfg.epochs and h["val_loss"][-1] > 2 * best     # the schedule did its job
    assert validation_loss(model, data, tcfg) == pytest.approx(best, rel=1e-6)
    last, h_last = train(data, tcfg=TrainConfig(**dict(asdict(tcfg), keep_best=False)), verbose=False)
    assert h_last["val_loss"] == h["val_loss"]
    assert validation_loss(last, data, tcfg) == pytest.approx(h["val_loss"][-1], rel=1e-6)


def test_training_is_deterministic_for_a_seed():
    data = action_driven_dataset(20, 20, seed=3)
    runs = [smawm.train_smawm(data, tcfg=TrainConfig(epochs=2, batch_size=64, seed=s), verbose=False)
            for s in (4, 4, 5)]
    (m1, h1), (m2, h2), (m3, h3) = runs
    np.testing.assert_array_equal(m1.P.flat, m2.P.flat)
    assert h1["val_loss"] == h2["val_loss"] and h1["train_loss"] == h2["train_loss"]
    assert not np.array_equal(m1.P.flat, m3.P.flat)


def test_training_prints_progress(capsys):
    smawm.train_smawm(action_driven_dataset(10, 10, seed=0), tcfg=TrainConfig(epochs=2, batch_size=32),
                      verbose=True, run_name="runX")
    out = capsys.readouterr().out
    assert "[runX] SMAWM epoch 2/2" in out and "ETA" in out and "= 1590 parameters" in out


@pytest.mark.filterwarnings("ignore:overflow encountered")
def test_non_finite_loss_stops_the_run_naming_run_and_step():
    data = action_driven_dataset(10, 10, seed=0)
    data["obs"] = data["obs"] * np.float32(1e30)          # finite inputs whose squares overflow
    with pytest.raises(FloatingPointError, match=r"runY: SMAWM loss: non-finite value at step 0"):
        smawm.train_smawm(data, tcfg=TrainConfig(epochs=1), verbose=False, run_name="runY")


def test_validation_split_is_by_episode():
    train, val = smawm.split_episodes(50, 0.1, np.random.default_rng(0))
    assert len(val) == 5 and len(train) == 45 and not set(train) & set(val)
    assert sorted(np.concatenate([train, val]).tolist()) == list(range(50))


# ----------------------------------------------------------------------------------
# SMAWM: rollouts, features, save/load, input checks
# ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def model():
    return SMAWM(SMAWMConfig(), seed=21)


def test_predict_shapes_and_one_step_equals_decode_transition_encode(model):
    rng = np.random.default_rng(0)
    obs, act = rng.uniform(-2, 2, (7, 10)).astype(np.float32), rng.integers(0, 5, (7, 4, 3))
    rollout = model.predict(obs, act)
    assert rollout.shape == (7, 4, 10) and rollout.dtype == np.float32
    one = model.decode(model.transition(model.encode(obs), act[:, 0]))
    np.testing.assert_allclose(model.predict(obs, act[:, :1])[:, 0], one, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(rollout[:, 0], one, rtol=1e-6, atol=1e-6)
    s = model.encode(obs)                                           # open loop: never re-encodes
    for t in range(4):
        s = model.transition(s, act[:, t])
    np.testing.assert_allclose(rollout[:, 3], model.decode(s), rtol=1e-5, atol=1e-6)


def test_feature_extractor_protocol(model):
    fx = model.feature_extractor()
    obs = np.random.default_rng(1).uniform(-2, 2, (5, 10))
    fx.reset(np.ones(5, bool))
    feats = fx(obs)
    fx.observe(np.zeros((5, 3), int))
    assert fx.dim == 15 and feats.shape == (5, 15) and feats.dtype == np.float32
    np.testing.assert_array_equal(feats, model.encode(obs))
    np.testing.assert_array_equal(fx(obs), feats)                  # no memory: reset/observe change nothing


def test_save_load_gives_identical_outputs(model, tmp_path):
    path = tmp_path / "smawm.npz"
    model.save(path)
    loaded = SMAWM.load(path, SMAWMConfig())
    rng = np.random.default_rng(2)
    obs, act = rng.uniform(-2, 2, (6, 10)), rng.integers(0, 5, (6, 3, 3))
    np.testing.assert_array_equal(loaded.encode(obs), model.encode(obs))
    np.testing.assert_array_equal(loaded.predict(obs, act), model.predict(obs, act))
    with pytest.raises(ValueError, match="config"):
        SMAWM.load(path, SMAWMConfig(latent_dim=10))
    save_params(tmp_path / "vae.npz", model.P, "vae", asdict(SMAWMConfig()))
    with pytest.raises(ValueError, match="expected 'smawm'"):
        SMAWM.load(tmp_path / "vae.npz", SMAWMConfig())


def test_load_refuses_a_file_whose_shapes_do_not_fit_the_config(model, tmp_path):
    other = SMAWM(SMAWMConfig(latent_dim=10))
    path = tmp_path / "liar.npz"
    save_params(path, other.P, "smawm", asdict(SMAWMConfig()))   # says 1590, holds 2110
    with pytest.raises(ValueError, match="shapes"):
        SMAWM.load(path, SMAWMConfig())


@pytest.mark.parametrize("call,match", [
    (lambda m: m.encode(np.zeros((4, 9))), r"obs: expected shape \(B, 10\)"),
    (lambda m: m.encode(np.zeros(10)), r"obs: expected shape"),
    (lambda m: m.encode(np.full((2, 10), np.nan)), "obs: contains NaN"),
    (lambda m: m.decode(np.zeros((4, 14))), r"s: expected shape \(B, 15\)"),
    (lambda m: m.transition(np.zeros((4, 15)), np.zeros((4, 2), int)), r"actions: expected shape \(4, 3\)"),
    (lambda m: m.transition(np.zeros((4, 15)), np.zeros((4, 3))), "actions: expected integer"),
    (lambda m: m.transition(np.zeros((4, 15)), np.full((4, 3), 5)), r"actions: action ids must be in 0\.\.4"),
    (lambda m: m.loss(np.zeros((4, 10)), np.zeros((4, 3), int), np.zeros((3, 10))),
     r"next_obs: expected shape \(4, 10\)"),
    (lambda m: m.predict(np.zeros((4, 10)), np.zeros((4, 3), int)), r"actions: expected shape \(B, k, 3\)"),
    (lambda m: m.predict(np.zeros((4, 10)), np.zeros((5, 2, 3), int)), r"actions: expected shape \(4, 2, 3\)"),
])
def test_bad_shapes_and_values_raise_value_error(model, call, match):
    with pytest.raises(ValueError, match=match):
        call(model)


def test_bad_configs_and_datasets_raise_value_error():
    with pytest.raises(ValueError, match="latent_dim"):
        SMAWMConfig(latent_dim=0)
    with pytest.raises(ValueError, match="hidden"):
        SMAWMConfig(hidden=(10, -1))
    with pytest.raises(ValueError, match="val_fraction"):
        TrainConfig(val_fraction=1.0)
    data = action_driven_dataset(4, 5, seed=0)
    with pytest.raises(ValueError, match="episode-major"):
        smawm.train_smawm(smawm.transitions(data), verbose=False)
    with pytest.raises(ValueError, match="lacks"):
        smawm.train_smawm({"obs": data["obs"]}, verbose=False)
    bad = dict(data, actions=data["actions"][..., :2])
    with pytest.raises(ValueError, match="actions"):
        smawm.train_smawm(bad, verbose=False)


def test_transitions_reads_the_learner_columns_of_an_envs_dataset():
    data = envs.make_dataset("random", n_episodes=3, n_steps=4, seed=0)
    obs, act, nxt = smawm.transitions(data)
    assert obs.shape == (12, 10) and act.shape == (12, 3) and nxt.shape == (12, 10)
    np.testing.assert_array_equal(obs, envs.learner_obs(data["obs"]).reshape(12, 10))
    np.testing.assert_array_equal(nxt[:3], obs[1:4])                 # next_obs is the next step's obs


# ----------------------------------------------------------------------------------
# The Autoencoder control: SMAWM's encoder and decoder on reconstruction alone
# ----------------------------------------------------------------------------------

def test_autoencoder_parameter_count_and_shared_networks():
    ae, full = smawm.Autoencoder(SMAWMConfig(), seed=4), SMAWM(SMAWMConfig(), seed=4)
    assert ae.param_breakdown() == {"encoder": 425, "decoder": 420, "total": 845}
    assert ae.P.flat.size == 845
    assert "encoder 425 + decoder 420 = 845 parameters" in ae.describe()
    # the very networks of SMAWM: same names and shapes, and the same initial encoder
    for name in ae.P.names():
        assert ae.P[name].shape == full.P[name].shape
        if name.startswith("enc."):
            np.testing.assert_array_equal(ae.P[name], full.P[name])
    assert smawm.Autoencoder(SMAWMConfig(hidden=(10, 10, 10))).param_breakdown()["total"] == 555 + 550


def test_autoencoder_loss_grad_check_and_value():
    ae = smawm.Autoencoder(SMAWMConfig(), seed=13, dtype=np.float64)
    obs = np.random.default_rng(13).uniform(-2, 2, (7, 10))
    total, _ = ae.loss(obs)
    assert total == pytest.approx(((ae.decode(ae.encode(obs)) - obs) ** 2).mean(), rel=1e-12)
    assert ae.terms == {"recon": total}
    grads = {k: v.copy() for k, v in ae.P.grad.items()}
    errors = grad_check(lambda P: (ae._forward(obs.T)[0], grads), ae.P)
    assert set(errors) == set(ae.P.names())
    assert max(errors.values()) < GRAD_TOL, sorted(errors.items(), key=lambda kv: -kv[1])[:3]


@pytest.fixture(scope="module")
def trained_ae():
    data = action_driven_dataset(200, 50, seed=0)
    return smawm.train_autoencoder(data, tcfg=TrainConfig(epochs=8, batch_size=64), verbose=False)


def test_trained_autoencoder_reconstructs_far_better_than_the_mean_observation(trained_ae):
    ae, h = trained_ae
    assert isinstance(ae, smawm.Autoencoder) and not isinstance(ae, SMAWM)
    best = h["val_recon"][h["best_epoch"] - 1]
    obs = validation_transitions(action_driven_dataset(200, 50, seed=0), TrainConfig(epochs=8, batch_size=64))[0]
    assert best < ((obs - obs.mean(0)) ** 2).mean() / 4              # the mean observation's: measured 0.23 vs 1.23
    # reconstruction only: the same history keys as SMAWM's, with no prediction term
    assert ae.param_breakdown()["total"] == 845 and h["val_pred"] == [0.0] * 8
    assert h["val_loss"] == h["val_recon"]


def test_autoencoder_features_are_exactly_the_encoder_output(trained_ae):
    ae, _ = trained_ae
    obs = np.random.default_rng(14).uniform(-2, 2, (6, 10)).astype(np.float32)
    fx = ae.feature_extractor()
    fx.reset(np.ones(6, bool))
    feats = fx(obs)
    fx.observe(np.zeros((6, 3), int))
    assert fx.dim == 15 and feats.shape == (6, 15) and feats.dtype == np.float32
    np.testing.assert_array_equal(feats, ae.enc.forward(ae.P, obs.T)[0].T)
    np.testing.assert_array_equal(fx(obs), feats)


def test_autoencoder_predicts_its_own_reconstruction_at_every_step(trained_ae):
    ae, _ = trained_ae
    rng = np.random.default_rng(15)
    obs, act = rng.uniform(-2, 2, (5, 10)), rng.integers(0, 5, (5, 4, 3))
    rollout = ae.predict(obs, act)
    assert rollout.shape == (5, 4, 10)
    for t in range(4):
        np.testing.assert_array_equal(rollout[:, t], ae.decode(ae.encode(obs)))
    assert ae.predict(obs, act[:, :0]).shape == (5, 0, 10)
    with pytest.raises(ValueError, match=r"actions: action ids must be in 0\.\.4"):
        ae.predict(obs, np.full((5, 2, 3), 5))
    with pytest.raises(ValueError, match=r"actions: expected shape \(B, k, 3\)"):
        ae.predict(obs, act[:, 0])


def test_autoencoder_save_load_round_trip_and_refuses_other_kinds(trained_ae, tmp_path):
    ae, _ = trained_ae
    path = tmp_path / "ae.npz"
    ae.save(path)
    back = smawm.Autoencoder.load(path, SMAWMConfig())
    assert type(back) is smawm.Autoencoder
    np.testing.assert_array_equal(back.P.flat, ae.P.flat)
    obs = np.random.default_rng(16).uniform(-2, 2, (4, 10))
    np.testing.assert_array_equal(back.encode(obs), ae.encode(obs))
    with pytest.raises(ValueError, match="holds a 'smawm_ae' model, expected 'smawm'"):
        SMAWM.load(path, SMAWMConfig())
    SMAWM(SMAWMConfig()).save(tmp_path / "smawm.npz")
    with pytest.raises(ValueError, match="holds a 'smawm' model, expected 'smawm_ae'"):
        smawm.Autoencoder.load(tmp_path / "smawm.npz", SMAWMConfig())
    with pytest.raises(ValueError, match="config"):
        smawm.Autoencoder.load(path, SMAWMConfig(latent_dim=10))


def test_autoencoder_rejects_bad_arguments():
    with pytest.raises(ValueError, match="cfg: expected an instance of SMAWMConfig"):
        smawm.Autoencoder({"latent_dim": 5})
    with pytest.raises(ValueError, match=r"obs: expected shape \(B, 10\)"):
        smawm.Autoencoder().loss(np.zeros((3, 9)))
    with pytest.raises(ValueError, match="tcfg: expected a TrainConfig"):
        smawm.train_autoencoder(action_driven_dataset(4, 5, seed=0), tcfg={"epochs": 1}, verbose=False)


def test_autoencoder_training_prints(capsys):
    _, h = smawm.train_autoencoder(action_driven_dataset(10, 10, seed=0), tcfg=TrainConfig(epochs=2, batch_size=32),
                                   verbose=True, run_name="aeX")
    out = capsys.readouterr().out
    assert "aeX: Autoencoder" in out and "= 845 parameters" in out and "[aeX] Autoencoder epoch 2/2" in out


def test_one_linear_schedule_for_every_trainer():
    """The learning rate falls on a straight line from lr to lr_final: at the end of each
    epoch SMAWM's history holds lr_at(step / n_steps) of that epoch's last step."""
    assert smawm.linear_schedule(3e-3, 3e-4, 0.0) == 3e-3 and smawm.linear_schedule(3e-3, 3e-4, 1.0) == 3e-4
    assert np.isclose(smawm.linear_schedule(3e-3, 3e-4, 0.5), 1.65e-3, rtol=1e-12)
    tcfg = TrainConfig(epochs=3, batch_size=50, lr=1e-2, lr_final=1e-3)
    data = action_driven_dataset(10, 10, seed=0)                  # 9 training episodes x 10 steps = 90
    _, h = smawm.train_smawm(data, tcfg=tcfg, verbose=False)
    n_steps, per_epoch = 3 * 2, 2
    want = [tcfg.lr_at(((e + 1) * per_epoch - 1) / n_steps) for e in range(3)]
    assert np.allclose(h["lr"], want, rtol=1e-12, atol=0)
