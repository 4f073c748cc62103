"""Tests of the World Model baseline (baselines.py): gradients, stability, training,
online features, save/load, input checks. Gradient checks in float64, seeded throughout."""
import numpy as np
import pytest

import baselines as bl
import smawm
from smawm import Params, grad_check, merge_shapes

TOL = 1e-6                      # relative error of every gradient check
SUBSET = 60                     # entries checked per large array (a random subset, seeded)


def rng(seed=0):
    return np.random.default_rng(seed)


def assert_grads(errors):
    worst = max(errors, key=errors.get)
    assert errors[worst] <= TOL, f"gradient of {worst}: relative error {errors[worst]:.2e}"


# ----------------------------------------------------------------------------------
# Gradient checks (float64)
# ----------------------------------------------------------------------------------

@pytest.mark.parametrize("beta", [bl.VAE_BETA, 1.0])
def test_vae_loss_gradients(beta):
    cfg = bl.VAEConfig(beta=beta)
    r = rng(1)
    P = bl.init_vae(cfg, r, np.float64)
    obs = r.standard_normal((9, cfg.obs_dim))
    eps = r.standard_normal((9, cfg.latent_dim))           # the noise held fixed
    assert_grads(grad_check(lambda P: bl.vae_loss(P, obs, eps, cfg), P))


def lstm_io_params(B, I, H, T=None, seed=2):
    """LSTM weights plus the inputs and the incoming state as 'parameters', so grad_check
    also checks dx, dh_prev and dc_prev."""
    r = rng(seed)
    x_shape = (I, B) if T is None else (I, T, B)        # columns: one per sequence
    P = Params(merge_shapes(bl.lstm_shapes(I, H), {"x": x_shape, "h0": (H, B), "c0": (H, B)}), np.float64)
    bl.torch_init(P, r, bl.LSTM, H)
    P["x"], P["h0"], P["c0"] = r.standard_normal(x_shape), r.uniform(-1, 1, (H, B)), r.standard_normal((H, B))
    return P, r


def test_lstm_step_gradients():
    B, I, H = 4, 8, 10
    P, r = lstm_io_params(B, I, H)
    wh, wc = r.standard_normal((H, B)), r.standard_normal((H, B))   # loss = <wh, h'> + <wc, c'>

    def f(P):
        h, c, cache = bl.lstm_step_forward(P["x"], P["h0"], P["c0"], P)
        P.zero_grad()
        dx, dh, dc = bl.lstm_step_backward(wh, wc, cache, P)
        P.grad["x"][...], P.grad["h0"][...], P.grad["c0"][...] = dx, dh, dc
        return float((wh * h).sum() + (wc * c).sum()), P.grad

    assert_grads(grad_check(f, P, max_per_array=2 * SUBSET))


def test_bptt_gradients_through_the_carried_cell():
    # 7 steps from a non-zero carried (h0, c0); the loss reads some of the h outputs
    # and the final cell, so gradients must travel back through c across every step.
    B, I, H, T = 3, 8, 10, 7
    P, r = lstm_io_params(B, I, H, T, seed=3)
    wh = r.standard_normal((H, T, B)) * (r.random((1, T, 1)) < 0.6)   # only some time steps
    wh[:, 0] = 0                                                      # not the first: depth > 1
    wc = r.standard_normal((H, B))

    def f(P):
        hs, (_, c_T), caches = bl.lstm_sequence_forward(P["x"], P["h0"], P["c0"], P)
        P.zero_grad()
        dxs, dh0, dc0 = bl.lstm_sequence_backward(wh, caches, P, dc_T=wc)
        P.grad["x"][...], P.grad["h0"][...], P.grad["c0"][...] = dxs, dh0, dc0
        return float((wh * hs).sum() + (wc * c_T).sum()), P.grad

    assert_grads(grad_check(f, P, max_per_array=SUBSET))
    # the carried state matters: its gradient is not zero
    _, grads = f(P)
    assert np.abs(grads["c0"]).max() > 1e-4 and np.abs(grads["h0"]).max() > 1e-4


@pytest.mark.parametrize("residual", [True, False])
def test_mixture_head_gradients(residual):
    cfg = bl.MDRNNConfig(residual=residual)
    r = rng(4)
    B, T = 3, 4
    P = Params(merge_shapes(bl.mdn_shapes(cfg), {"h": (cfg.hidden, B * T)}), np.float64)   # columns
    P[f"{bl.HEAD}.W"] = r.standard_normal(P[f"{bl.HEAD}.W"].shape) * 0.5
    P[f"{bl.HEAD}.b"] = r.standard_normal(P[f"{bl.HEAD}.b"].shape) * 0.5
    P["h"] = r.uniform(-1, 1, (cfg.hidden, B * T))
    base = r.standard_normal((cfg.latent_dim, B * T)) if residual else None
    target = r.standard_normal((cfg.latent_dim, B * T))

    def f(P):
        logits, mu, cache = bl.mdn_head_forward(P["h"], P, cfg, base)
        loss, (dl, dm) = bl.mdn_loss(logits, mu, target)
        P.zero_grad()
        P.grad["h"][...] = bl.mdn_head_backward(dl, dm, cache, P)
        return loss, P.grad

    assert_grads(grad_check(f, P))


def test_whole_mdrnn_window_gradients():
    cfg = bl.MDRNNConfig()
    r = rng(5)
    B, T = 3, 6
    P = bl.init_mdrnn(cfg, r, np.float64)
    z = r.standard_normal((B, T, cfg.latent_dim))
    z_next = z + 0.3 * r.standard_normal(z.shape)
    actions = r.integers(0, bl.N_ACTIONS, (B, T, bl.N_AGENTS))
    state = (r.uniform(-0.5, 0.5, (B, cfg.hidden)), r.standard_normal((B, cfg.hidden)))   # carried in
    assert_grads(grad_check(lambda P: bl.mdrnn_loss(P, z, actions, z_next, cfg, state)[:2], P,
                            max_per_array=SUBSET))


# ----------------------------------------------------------------------------------
# Numerical stability and the losses' values
# ----------------------------------------------------------------------------------

def test_mse_loss_uses_the_mixture_mean():
    logits = np.array([[0.0], [np.log(3.0)]])                           # pi = (1/4, 3/4), one column
    mu = np.array([[[1.0], [0.0]], [[5.0], [4.0]]])                     # (K, D, N)
    loss, _ = bl.mdn_loss(logits, mu, np.array([[4.0], [3.0]]))
    assert loss == pytest.approx(0.0)                                   # mean = (4, 3)


# ----------------------------------------------------------------------------------
# Training beats the trivial predictors; determinism; NaN stops the run
# ----------------------------------------------------------------------------------

FAST_VAE = bl.TrainConfig(epochs=10, batch_size=256, lr=1e-2, lr_final=1e-3, keep_best=False)
FAST_MDRNN = bl.TrainConfig(epochs=25, batch_size=16, lr=2e-2, lr_final=2e-3, max_grad_norm=1.0,
                            keep_best=False)


@pytest.fixture(scope="module")
def small_data():
    envs = pytest.importorskip("envs")
    return envs.make_dataset("random", n_episodes=100, n_steps=100, seed=0)


@pytest.fixture(scope="module")
def trained(small_data):
    return bl.train_world_model(small_data, vae_train=FAST_VAE, mdrnn_train=FAST_MDRNN,
                                seed=0, verbose=False, run_name="test")


def test_training_beats_the_trivial_predictors(trained):
    _, hist = trained
    v, m = hist["vae"], hist["mdrnn"]
    assert v["val_recon_mu"][-1] < 0.5 * v["trivial_recon"], v
    assert v["val_active_dims"][-1] >= 2                     # the latent is not collapsed
    assert m["val_loss"][-1] < 0.5 * m["trivial_mse"], m
    assert m["val_loss"][-1] < m["val_loss"][0]


def test_beta_one_collapses_the_latent(small_data):
    # why VAE_BETA is not 1: with KL summed over dims and a per-element MSE, the latent dies
    vae, hist = bl.train_vae(small_data, bl.VAEConfig(beta=1.0), FAST_VAE, verbose=False)
    assert hist["val_active_dims"][-1] == 0
    assert hist["val_recon_mu"][-1] > 0.95 * hist["trivial_recon"]


def tiny_data(seed=0, E=12, T=20):
    r = rng(seed)
    obs = r.standard_normal((E, T + 1, bl.OBS_DIM)).cumsum(axis=1).astype(np.float32) * 0.1
    return {"obs": obs[:, :-1], "next_obs": obs[:, 1:], "actions": r.integers(0, 5, (E, T, 3)).astype(np.int8)}


def test_same_seed_same_model_and_other_seed_differs():
    tiny = bl.TrainConfig(epochs=1, batch_size=64, lr=1e-2, val_fraction=0.25)
    cfgs = dict(mdrnn_cfg=bl.MDRNNConfig(window=5), vae_train=tiny, mdrnn_train=tiny, verbose=False)
    a, ha = bl.train_world_model(tiny_data(), seed=3, **cfgs)
    b, hb = bl.train_world_model(tiny_data(), seed=3, **cfgs)
    c, _ = bl.train_world_model(tiny_data(), seed=4, **cfgs)
    assert np.array_equal(a.vae.P.flat, b.vae.P.flat) and np.array_equal(a.mdrnn.P.flat, b.mdrnn.P.flat)
    assert ha == hb
    assert not np.array_equal(a.vae.P.flat, c.vae.P.flat)
    assert a.vae.P.dtype == np.float32 and a.mdrnn.P.dtype == np.float32


def test_non_finite_training_stops_naming_run_and_step():
    data = tiny_data()
    data["obs"] = data["obs"] * np.float32(1e30)          # finite input, the loss overflows
    with np.errstate(all="ignore"), pytest.raises(FloatingPointError, match=r"blowup: VAE loss.*step 0"):
        bl.train_vae(data, train=bl.TrainConfig(epochs=1, batch_size=64, lr=1e-3, val_fraction=0.25),
                     verbose=False, run_name="blowup")


def test_every_model_of_a_seed_holds_out_the_same_episodes(monkeypatch):
    """One split seeding: the VAE, the MDRNN and SMAWM of seed 3 validate on the same episodes."""
    held = []
    def record(split):
        def recorded(*args):
            held.append(split(*args))
            return held[-1]
        return recorded
    monkeypatch.setattr(bl, "split_episodes", record(bl.split_episodes))
    monkeypatch.setattr(smawm, "split_episodes", record(smawm.split_episodes))
    data, tc = tiny_data(E=20), bl.TrainConfig(epochs=1, batch_size=64, val_fraction=0.25, seed=3)
    bl.train_world_model(data, bl.VAEConfig(), bl.MDRNNConfig(), tc, tc, verbose=False)
    smawm.train_smawm(data, smawm.SMAWMConfig(), smawm.TrainConfig(epochs=1, val_fraction=0.25, seed=3),
                      verbose=False)
    assert len(held) == 3 and all(np.array_equal(held[0][1], v[1]) for v in held[1:])


def test_split_is_by_episode():
    tr, va = bl.split_episodes(50, 0.2, np.random.default_rng(1))
    assert len(va) == 10 and len(np.intersect1d(tr, va)) == 0 and len(tr) + len(va) == 50
    assert np.array_equal(va, bl.split_episodes(50, 0.2, np.random.default_rng(1))[1])


def test_keep_best_restores_the_best_validation_epoch():
    """lr grows 1e-2 -> 10 over the run, so later epochs get worse: keep_best must return
    the best epoch's VAE, keep_best=False the last one's."""
    data = tiny_data()
    x = bl._learner_obs(data, "obs")
    _, va = bl.split_episodes(len(x), 0.25, np.random.default_rng(0))
    eps = np.random.default_rng([0, bl.STREAM_VAL]).standard_normal((len(va) * x.shape[1], 5)).astype(np.float32)
    val = lambda vae: bl.vae_evaluate(vae, x[va].reshape(-1, 10), eps)["loss"]
    for keep in (True, False):
        tc = bl.TrainConfig(epochs=5, batch_size=64, lr=1e-2, lr_final=10.0, val_fraction=0.25, keep_best=keep)
        vae, hist = bl.train_vae(data, train=tc, verbose=False)
        want = min(hist["val_loss"]) if keep else hist["val_loss"][-1]
        assert np.isclose(val(vae), want, rtol=1e-6)
    assert hist["val_loss"][-1] > min(hist["val_loss"])          # the run did get worse


# ----------------------------------------------------------------------------------
# Online features, prediction
# ----------------------------------------------------------------------------------

def random_wm(seed=0, dtype=np.float32, **mdrnn_kw):
    r = rng(seed)
    vcfg, mcfg = bl.VAEConfig(), bl.MDRNNConfig(**mdrnn_kw)
    return bl.WorldModel(bl.VAE(vcfg, bl.init_vae(vcfg, r, dtype)), bl.MDRNN(mcfg, bl.init_mdrnn(mcfg, r, dtype)))


def test_online_features_equal_the_sequence_forward():
    wm = random_wm(7)
    r = rng(8)
    B, T1, T2 = 5, 9, 6
    obs = r.standard_normal((B, T1 + T2, bl.OBS_DIM)).astype(np.float32)
    acts = r.integers(0, 5, (B, T1 + T2, 3))
    ends = np.array([True, False, True, False, True])   # these worlds start a new episode at T1

    fx = wm.feature_extractor(B)
    assert fx.dim == 15
    online = []
    for t in range(T1 + T2):
        if t == T1:
            fx.reset(ends)
        feats = fx(obs[:, t])
        assert feats.dtype == np.float32 and feats.shape == (B, 15)
        online.append(feats)
        fx.observe(acts[:, t])
    online = np.stack(online, axis=1)                                  # (B, T, 15)

    def batched(o, a):
        z = wm.encode(o)                                               # (b, T, 5)
        zeros = np.zeros((len(o), 10), np.float32)
        xs = bl.mdrnn_inputs(z, a, wm.mdrnn.cfg).transpose(2, 1, 0)   # the LSTM's columns (I, T, b)
        hs, _, _ = bl.lstm_sequence_forward(xs, zeros.T, zeros.T, wm.mdrnn.P)
        hs = hs.transpose(2, 1, 0)                                     # (b, T, 10)
        h_before = np.concatenate([zeros[:, None], hs[:, :-1]], axis=1)   # h_t: before reading (z_t, a_t)
        return np.concatenate([z, h_before], axis=-1)

    expect = batched(obs, acts)
    expect[ends, T1:] = batched(obs[ends, T1:], acts[ends, T1:])      # restarted worlds
    np.testing.assert_allclose(online, expect, atol=1e-6, rtol=0)
    assert not np.allclose(expect[~ends, T1, 5:], 0)                   # continuing worlds carry h


def test_predict_open_loop():
    wm = random_wm(9)
    r = rng(10)
    obs0 = r.standard_normal((4, 10)).astype(np.float32)
    acts = r.integers(0, 5, (4, 5, 3))
    pred = wm.predict(obs0, acts)
    assert pred.shape == (4, 5, 10)
    # by hand: z from the encoder mean, next z = mixture mean, decoded
    z = wm.encode(obs0)
    h = c = np.zeros((4, 10), np.float32)
    for t in range(5):
        h, c = wm.mdrnn.step(z, acts[:, t], h, c)
        logits, mu, _ = bl.mdn_head_forward(h.T, wm.mdrnn.P, wm.mdrnn.cfg, z.T)   # columns
        pi = np.exp(logits - logits.max(0))
        z = ((pi / pi.sum(0))[:, None] * mu).sum(0).T
        np.testing.assert_allclose(pred[:, t], wm.vae.decode(z), atol=1e-5)
    np.testing.assert_allclose(wm.predict(obs0, acts[:, :2]), pred[:, :2], atol=1e-6)   # prefix-consistent


# ----------------------------------------------------------------------------------
# Parameter count
# ----------------------------------------------------------------------------------

def test_parameter_breakdown():
    d = bl.param_breakdown()
    assert d == {"vae encoder": 370, "vae decoder": 320, "mdrnn lstm": 760, "mdrnn head": 363, "total": 1813}
    assert random_wm().n_params() == 1813
    import importlib.util
    spec = importlib.util.spec_from_file_location("param_readings", "tools/param_readings.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    readings = dict(tool.readings())           # one-hot counted, not built: it must equal the built model
    assert readings["index actions, 1 LSTM bias"] == random_wm().n_params() == 1813
    assert readings["onehot actions, 1 LSTM bias"] == 2293           # the LSTM reads 3 x 4 more inputs
    assert readings["onehot actions, 2 LSTM biases, head + reward & done"] == 2355
    table = bl.param_table()
    assert "1813" in table and "2434" in table and "1590" in table


# ----------------------------------------------------------------------------------
# Save / load, input checks
# ----------------------------------------------------------------------------------

def test_save_load_round_trip_and_wrong_config(tmp_path):
    wm = random_wm(11)
    path = tmp_path / "wm.npz"
    wm.save(path)
    back = bl.WorldModel.load(path, bl.VAEConfig(), bl.MDRNNConfig())
    assert np.array_equal(back.vae.P.flat, wm.vae.P.flat) and np.array_equal(back.mdrnn.P.flat, wm.mdrnn.P.flat)
    assert back.vae.P.shapes == wm.vae.P.shapes and back.mdrnn.P.dtype == np.float32
    # identical outputs (up to BLAS rounding, which may depend on memory alignment)
    r = rng(12)
    obs0, acts = r.standard_normal((3, 10)).astype(np.float32), r.integers(0, 5, (3, 4, 3))
    np.testing.assert_allclose(back.predict(obs0, acts), wm.predict(obs0, acts), rtol=1e-6, atol=1e-7)
    fa, fb = wm.feature_extractor(3), back.feature_extractor(3)
    np.testing.assert_allclose(fa(obs0), fb(obs0), rtol=1e-6, atol=1e-7)
    fa.observe(acts[:, 0]), fb.observe(acts[:, 0])
    np.testing.assert_allclose(fa(obs0), fb(obs0), rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="config"):
        bl.WorldModel.load(path, bl.VAEConfig(), bl.MDRNNConfig(window=5))
    with pytest.raises(ValueError, match="config"):
        bl.WorldModel.load(path, bl.VAEConfig(beta=1.0), bl.MDRNNConfig())


def test_bad_inputs_raise_value_error():
    wm = random_wm(13)
    fx = wm.feature_extractor(4)
    with pytest.raises(ValueError, match="observe"):
        fx.observe(np.zeros((4, 3), int))                   # before any observation
    with pytest.raises(ValueError, match=r"obs: expected a 2-d array \(4 rows, last axis 10\), got shape \(4, 9\)"):
        fx(np.zeros((4, 9), np.float32))             # the messages are built only on failure: check their text
    with pytest.raises(ValueError, match="obs: expected real numbers, got dtype complex64"):
        fx(np.zeros((4, 10), np.complex64))
    with pytest.raises(ValueError, match="obs"):
        fx(np.zeros((3, 10), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        fx(np.full((4, 10), np.nan, np.float32))
    fx(np.zeros((4, 10), np.float32))
    with pytest.raises(ValueError, match="joint_action"):
        fx.observe(np.zeros((4, 2), int))
    with pytest.raises(ValueError, match="joint_action"):
        fx.observe(np.full((4, 3), 5))
    with pytest.raises(ValueError, match="joint_action: expected integer action ids, got dtype float32"):
        fx.observe(np.zeros((4, 3), np.float32))
    with pytest.raises(ValueError, match=r"mask: expected a \(4,\) bool array, got \(3,\) bool"):
        fx.reset(np.ones(3, bool))
    with pytest.raises(ValueError, match="mask"):
        fx.reset(np.ones(4, int))
    with pytest.raises(ValueError, match="obs0"):
        wm.predict(np.zeros((2, 10, 1)), np.zeros((2, 3, 3), int))
    with pytest.raises(ValueError, match="actions"):
        wm.predict(np.zeros((2, 10)), np.zeros((3, 3, 3), int))
    with pytest.raises(ValueError, match="actions"):
        wm.predict(np.zeros((2, 10)), np.zeros((2, 3), int))
    with pytest.raises(ValueError, match="data"):
        bl.train_vae({"next_obs": np.zeros((4, 5, 28))}, verbose=False)
    with pytest.raises(ValueError, match="data\\['obs'\\]"):
        bl.train_vae({"obs": np.zeros((4, 5, 7))}, verbose=False)
    bad = tiny_data()
    bad["actions"] = bad["actions"][:, :, :2]
    vae = random_wm().vae
    with pytest.raises(ValueError, match="actions"):
        bl.train_mdrnn(bad, vae, verbose=False)


# ----------------------------------------------------------------------------------
# The wm_z15 control: the same WM with a 15-value latent
# ----------------------------------------------------------------------------------

def test_wm_z15_configs_and_parameter_breakdown():
    vcfg, mcfg = bl.wm_configs(15)
    assert (vcfg, mcfg) == (bl.VAEConfig(latent_dim=15), bl.MDRNNConfig(latent_dim=15))
    assert bl.wm_configs() == (bl.VAEConfig(), bl.MDRNNConfig())
    # encoder 10-10-10-30 (mu, logvar): 130 + 130 + 330; decoder 15-10-10-10: 180 + 130 + 110;
    # LSTM over [z (15), a (3)]: (18 + 10) * 40 + 40; head: 10 -> 3 * (1 + 2 * 15) = 93 values
    d = bl.param_breakdown(vcfg, mcfg)
    assert d == {"vae encoder": 590, "vae decoder": 420, "mdrnn lstm": 1160, "mdrnn head": 1023, "total": 3193}
    r = rng(20)
    wm = bl.WorldModel(bl.VAE(vcfg, bl.init_vae(vcfg, r)), bl.MDRNN(mcfg, bl.init_mdrnn(mcfg, r)))
    assert wm.n_params() == wm.param_breakdown()["total"] == 3193
    assert wm.feature_dim == 25
    assert "3193" in bl.param_table(vcfg, mcfg)


def test_wm_z15_loss_gradients():
    vcfg, mcfg = bl.wm_configs(15)
    r = rng(21)
    P = bl.init_vae(vcfg, r, np.float64)
    obs, eps = r.standard_normal((9, vcfg.obs_dim)), r.standard_normal((9, 15))
    assert_grads(grad_check(lambda P: bl.vae_loss(P, obs, eps, vcfg), P))
    B, T = 3, 6
    z = r.standard_normal((B, T, 15))
    z_next = z + 0.3 * r.standard_normal(z.shape)
    actions = r.integers(0, bl.N_ACTIONS, (B, T, bl.N_AGENTS))
    P = bl.init_mdrnn(mcfg, r, np.float64)
    assert_grads(grad_check(lambda P: bl.mdrnn_loss(P, z, actions, z_next, mcfg)[:2], P, max_per_array=SUBSET))


def test_wm_z15_trains_gives_25_features_predicts_and_round_trips(tmp_path):
    vcfg, mcfg = bl.wm_configs(15)
    data = tiny_data(seed=22)
    wm, hist = bl.train_world_model(data, vcfg, mcfg, bl.VAE_TRAIN, bl.MDRNN_TRAIN, verbose=False)
    assert len(hist["vae"]["val_loss"]) == bl.VAE_TRAIN.epochs and np.isfinite(hist["mdrnn"]["val_loss"][-1])
    obs = data["obs"][:4, 0]
    fx = wm.feature_extractor(4)
    feats = fx(obs)
    assert fx.dim == 25 and feats.shape == (4, 25) and feats.dtype == np.float32
    np.testing.assert_array_equal(feats[:, :15], wm.encode(obs))          # z, then h = 0
    assert np.all(feats[:, 15:] == 0)
    fx.observe(data["actions"][:4, 0].astype(np.int64))
    assert np.any(fx(obs)[:, 15:] != 0)                                   # h has moved
    assert wm.predict(obs, data["actions"][:4, :3].astype(np.int64)).shape == (4, 3, 10)
    path = tmp_path / "wm_z15.npz"
    wm.save(path)
    back = bl.WorldModel.load(path, vcfg, mcfg)
    assert np.array_equal(back.vae.P.flat, wm.vae.P.flat) and np.array_equal(back.mdrnn.P.flat, wm.mdrnn.P.flat)
    with pytest.raises(ValueError, match="config"):
        bl.WorldModel.load(path, *bl.wm_configs(5))


def test_disagreeing_latent_dims_raise_value_error_naming_both_configs():
    vcfg, mcfg = bl.VAEConfig(latent_dim=15), bl.MDRNNConfig()          # 15 against 5
    match = r"mdrnn_cfg.latent_dim = 5 differs from vae_cfg.latent_dim = 15"
    with pytest.raises(ValueError, match=match):
        bl.param_breakdown(vcfg, mcfg)
    with pytest.raises(ValueError, match=match):      # checked first, not by train_mdrnn after the VAE
        bl.train_world_model(tiny_data(), vcfg, mcfg, verbose=False)
    r = rng(23)
    with pytest.raises(ValueError, match=match):
        bl.WorldModel(bl.VAE(vcfg, bl.init_vae(vcfg, r)), bl.MDRNN(mcfg, bl.init_mdrnn(mcfg, r)))
    with pytest.raises(ValueError, match=match):
        bl.WorldModel.load("never-read.npz", vcfg, mcfg)
    with pytest.raises(ValueError, match="vae_cfg, mdrnn_cfg: expected"):
        bl.param_breakdown({"latent_dim": 15}, mcfg)
