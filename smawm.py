"""smawm.py -- a hand-written NumPy layer kit, and the SMAWM world model built on it.

Inside a model an activation is (features, batch), one column per example (here, baselines.py, ppo.py): a
Linear layer is Z = W @ X + b, W (out, in), b (out, 1); public methods take batch-first arrays, (B, obs_dim),
and transpose at the door. SMAWM encodes o_t into K agent slots s_t and predicts delta_s_t = T(s_t, a_t) with
a one-round GNN over all ordered agent pairs; the Autoencoder is the control without T."""
import hashlib
import json
import math
import os
import time
from collections import namedtuple
from dataclasses import asdict, dataclass

import numpy as np

from envs import N_ACTIONS, _check, learner_obs, write_atomic     # _check: a ValueError "arg: msg" unless ok

LN_EPS = 1e-5          # LayerNorm's epsilon, as in PyTorch
FORMAT_VERSION = 3     # of the parameter files written by save_params (3: W stored as (out, in))


def _ints(values, least=1):
    return all(isinstance(v, (int, np.integer)) and v >= least for v in values)


# --- Layers: forward -> (out, cache), backward(dout, cache); arrays (features, N): loops run N long ---
LinearCache = namedtuple("LinearCache", "X W")
LayerNormCache = namedtuple("LayerNormCache", "Zhat rstd g")


def linear_forward(X, W, b):
    """Z = W X + b.   X (I, N), W (O, I), b (O, 1) -> Z (O, N)"""
    return W @ X + b, LinearCache(X, W)


def linear_backward(dZ, cache):
    """dZ (O, N) -> dX (I, N), dW (O, I), db (O, 1)"""
    X, W = cache
    dW = dZ @ X.T
    db = dZ.sum(axis=1, keepdims=True)
    dX = W.T @ dZ
    return dX, dW, db


def layernorm_forward(Z, g, b, eps=LN_EPS):
    """out = g * (Z - mean) / std + b, over each column's features.   Z (F, N), g, b (F, 1) -> out (F, N)"""
    mu = Z.mean(axis=0)                            # (N,)
    Zhat = Z - mu                                  # (F, N) centred
    var = np.einsum("fn,fn->n", Zhat, Zhat) / len(Z)     # (N,) mean of squares, with no (F, N) temporary
    rstd = 1.0 / np.sqrt(var + eps)                # (N,) 1 / std
    Zhat *= rstd                                   # (F, N) normalized, in place (a fresh array)
    return Zhat * g + b, LayerNormCache(Zhat, rstd, g)


def layernorm_backward(dout, cache):
    """dZ = rstd * (dZhat - mean(dZhat) - Zhat * mean(dZhat * Zhat)), dZhat = g * dout, means over features.
    dout (F, N) -> dZ (F, N), dg (F, 1), db (F, 1)"""
    Zhat, rstd, g = cache
    dg = (dout * Zhat).sum(axis=1, keepdims=True)
    db = dout.sum(axis=1, keepdims=True)
    dZhat = g * dout
    dZ = rstd * (dZhat - dZhat.mean(axis=0) - Zhat * (dZhat * Zhat).mean(axis=0))
    return dZ, dg, db


def relu_forward(Z):
    """The cache is the mask Z > 0."""
    mask = Z > 0
    return Z * mask, mask                          # as np.maximum(Z, 0), twice as fast here


def relu_backward(dout, mask):
    return dout * mask


def tanh_forward(Z):
    """The cache is the output A = tanh(Z)."""
    A = np.tanh(Z)
    return A, A


def tanh_backward(dout, A):
    return dout * (1.0 - A * A)                    # tanh' = 1 - tanh^2


ACTIVATIONS = {"relu": (relu_forward, relu_backward), "tanh": (tanh_forward, tanh_backward)}


def mse_loss(pred, target):
    """Mean over every element (batch and dims), as torch.nn.MSELoss. -> loss, dpred"""
    diff = pred - target
    return float(np.mean(diff * diff)), (2.0 / diff.size) * diff


def log_softmax(logits):
    """logits (C, ...) -> log-probabilities over axis 0; the shift by the max makes exp safe."""
    z = logits - logits.max(axis=0)
    return z - np.log(np.exp(z).sum(axis=0))


class Params:
    """Named arrays back to back in one flat vector: P["enc.0.W"] views P.flat, P.grad["enc.0.W"] views
    P.grad_flat. Backward passes ADD into P.grad (a network used twice gets the sum): zero_grad() first."""

    def __init__(self, shapes, dtype=np.float32):
        self.shapes = {name: tuple(int(d) for d in s) for name, s in shapes.items()}
        self.dtype = np.dtype(dtype)
        sizes = [int(np.prod(s)) for s in self.shapes.values()]
        self.flat = np.zeros(sum(sizes), dtype=self.dtype)
        self.grad_flat = np.zeros_like(self.flat)
        self._views, self.grad, start = {}, {}, 0
        for (name, shape), n in zip(self.shapes.items(), sizes):
            self._views[name] = self.flat[start:start + n].reshape(shape)
            self.grad[name] = self.grad_flat[start:start + n].reshape(shape)
            start += n

    def __getitem__(self, name):
        return self._views[name]

    def __setitem__(self, name, value):
        self._views[name][...] = value       # in place: the view must stay a view

    def __contains__(self, name):
        return name in self._views

    def names(self):
        return list(self.shapes)

    def size(self, prefix=""):             # scalars in the arrays whose names start with prefix
        return sum(int(np.prod(s)) for n, s in self.shapes.items() if n.startswith(prefix))

    def zero_grad(self):
        self.grad_flat[...] = 0

    def astype(self, dtype):               # a copy in another dtype (float64 for gradient checks)
        other = Params(self.shapes, dtype)
        other.flat[...] = self.flat
        return other


def merge_shapes(*dicts):
    """Join several {name: shape} dicts, refusing a name that appears twice."""
    out = {}
    for d in dicts:
        for k, v in d.items():
            _check(k not in out, "shapes", f"parameter name {k!r} is used twice")
            out[k] = v
    return out


def torch_uniform(rng, fan_in, shape, dtype):
    """PyTorch's nn.Linear default for both weight and bias: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / np.sqrt(fan_in)
    return rng.uniform(-bound, bound, size=shape).astype(dtype)


def orthogonal(rng, shape, gain, dtype):
    """A (rows, cols) matrix with orthonormal rows or columns, times `gain` (Saxe et al.)."""
    rows, cols = shape
    q, r = np.linalg.qr(rng.standard_normal((max(rows, cols), min(rows, cols))))
    q = q * np.sign(np.diag(r))              # make the decomposition unique
    q = q.T if rows < cols else q
    return (gain * q[:rows, :cols]).astype(dtype)


LayerCache = namedtuple("LayerCache", "linear norm act")     # norm / act: None where the layer has none


@dataclass(frozen=True)
class MLP:
    """Linear -> [LayerNorm] -> act per hidden layer, then a linear output; sizes = (in, h1, ..., out).
    It holds no arrays: they live in a Params as f"{name}.{i}.W" (out, in), ".b", ".g", ".beta" (out, 1)."""
    name: str
    sizes: tuple
    norm: bool = True
    act: str = "relu"

    def __post_init__(self):
        _check(len(self.sizes) >= 2 and all(int(n) >= 1 for n in self.sizes), f"MLP {self.name!r}",
               f"sizes must be at least two positive ints, got {self.sizes}")
        _check(self.act in ACTIVATIONS, f"MLP {self.name!r}",
               f"act must be one of {list(ACTIVATIONS)}, got {self.act!r}")
        object.__setattr__(self, "n_layers", len(self.sizes) - 1)
        # layer i's parameter names (W, b, g, beta), spelled once: forward and backward run often
        names = tuple(tuple(f"{self.name}.{i}.{p}" for p in ("W", "b", "g", "beta"))
                      for i in range(self.n_layers))
        object.__setattr__(self, "param_names", names)

    def shapes(self):
        s = {}
        for i, (fan_in, fan_out) in enumerate(zip(self.sizes[:-1], self.sizes[1:])):
            W, b, g, beta = self.param_names[i]
            s[W], s[b] = (fan_out, fan_in), (fan_out, 1)
            if self.norm and i < self.n_layers - 1:
                s[g], s[beta] = (fan_out, 1), (fan_out, 1)
        return s

    def n_params(self):
        return sum(int(np.prod(v)) for v in self.shapes().values())

    def init(self, P, rng, init="torch", gains=None, out_gain=None):
        """Fill its arrays in P: "torch" (PyTorch default) or "orthogonal" (gains: sqrt(2), out_gain: 1)."""
        _check(init in ("torch", "orthogonal"), "init", f"must be 'torch' or 'orthogonal', got {init!r}")
        hidden_gain = np.sqrt(2.0) if gains is None else gains
        out_gain = 1.0 if out_gain is None else out_gain
        for i, (fan_in, fan_out) in enumerate(zip(self.sizes[:-1], self.sizes[1:])):
            W, b, g, beta = self.param_names[i]
            if init == "torch":
                P[W] = torch_uniform(rng, fan_in, (fan_in, fan_out), P.dtype).T
                P[b] = torch_uniform(rng, fan_in, (fan_out,), P.dtype)[:, None]
            else:
                gain = out_gain if i == self.n_layers - 1 else hidden_gain
                P[W] = orthogonal(rng, (fan_in, fan_out), gain, P.dtype).T
                P[b] = 0.0
            if g in P:
                P[g], P[beta] = 1.0, 0.0

    def forward(self, P, X):
        """X (in, N) -> out (out, N), caches (one LayerCache per layer)"""
        act_forward = ACTIVATIONS[self.act][0]
        caches = []
        for i, (W, b, g, beta) in enumerate(self.param_names):
            X, c_lin = linear_forward(X, P[W], P[b])
            c_norm = c_act = None
            if i < self.n_layers - 1:
                if self.norm:
                    X, c_norm = layernorm_forward(X, P[g], P[beta])
                X, c_act = act_forward(X)
            caches.append(LayerCache(c_lin, c_norm, c_act))
        return X, caches

    def backward(self, P, dout, caches):
        """dout (out, N) -> dX (in, N); parameter gradients are ADDED into P.grad."""
        act_backward = ACTIVATIONS[self.act][1]
        for (W, b, g, beta), c in zip(reversed(self.param_names), reversed(caches)):
            if c.act is not None:
                dout = act_backward(dout, c.act)
            if c.norm is not None:
                dout, dg, dbeta = layernorm_backward(dout, c.norm)
                P.grad[g] += dg
                P.grad[beta] += dbeta
            dout, dW, db = linear_backward(dout, c.linear)
            P.grad[W] += dW
            P.grad[b] += db
        return dout


class Adam:
    """Adam (Kingma & Ba) with bias correction on the whole flat vector; `lr` may change between steps."""

    def __init__(self, P, lr=1e-3, betas=(0.9, 0.999), eps=1e-8):
        _check(lr > 0, "lr", f"must be > 0, got {lr}")
        self.P, self.lr, self.eps = P, lr, eps
        self.b1, self.b2 = betas
        self.m, self.v, self.t = np.zeros_like(P.flat), np.zeros_like(P.flat), 0   # moments, step count

    def step(self):
        g = self.P.grad_flat
        self.t += 1
        self.m = self.b1 * self.m + (1 - self.b1) * g
        self.v = self.b2 * self.v + (1 - self.b2) * (g * g)
        m_hat_scale = 1.0 / (1 - self.b1 ** self.t)
        v_hat_scale = 1.0 / (1 - self.b2 ** self.t)
        self.P.flat -= (self.lr * m_hat_scale) * self.m / (np.sqrt(self.v * v_hat_scale) + self.eps)


def linear_schedule(lr, lr_final, progress):
    """The one learning-rate schedule of every model: linear, from lr at progress 0 to lr_final at 1."""
    return lr * (1.0 - progress) + lr_final * progress


def clip_grad_norm(P, max_norm):
    """Scale all gradients together to a global L2 norm <= max_norm. -> the norm before (as PyTorch)"""
    norm = float(np.sqrt(np.dot(P.grad_flat, P.grad_flat)))
    if norm > max_norm:
        P.grad_flat *= max_norm / (norm + 1e-6)
    return norm


def check_finite(value, what, step=None):
    """Stop a training run that has produced NaN or inf, saying which run and which step."""
    if not (math.isfinite(value) if isinstance(value, float) else np.all(np.isfinite(value))):
        at = f" at step {step}" if step is not None else ""
        raise FloatingPointError(f"{what}: non-finite value{at}")


def fit_loop(P, train, what, run_name, verbose, steps, evaluate, hist):
    """The one epoch loop of every model: an Adam step per (progress, loss, n) that steps(epoch) yields;
    after each epoch evaluate()'s figures go to hist["val_" + name], the rate to hist["lr"] if present."""
    opt = Adam(P, lr=train.lr)
    step, best, t0 = 0, (np.inf, None, None), time.perf_counter()
    for epoch in range(train.epochs):
        total, count = 0.0, 0
        for progress, loss, n in steps(epoch):
            check_finite(loss, f"{run_name}: {what} loss", step)
            if train.max_grad_norm > 0:
                clip_grad_norm(P, train.max_grad_norm)
            opt.lr = train.lr_at(progress)
            opt.step()
            total, count, step = total + loss * n, count + n, step + 1
        val = evaluate()
        check_finite(val["loss"], f"{run_name}: {what} validation loss", step)
        best = min(best, (val["loss"], P.flat.copy(), epoch + 1), key=lambda b: b[0])
        hist["train_loss"].append(total / count)
        for key in [k for k in hist if k.startswith("val_")]:
            hist[key].append(val[key[len("val_"):]])
        if "lr" in hist:
            hist["lr"].append(opt.lr)
        if verbose:
            trivial = {k: v for k, v in hist.items() if k.startswith("trivial")}
            figs = {"train": total / count, **val, **trivial}
            eta = (time.perf_counter() - t0) / (epoch + 1) * (train.epochs - epoch - 1)
            print(f"[{run_name}] {what} epoch {epoch + 1}/{train.epochs}  "
                  + "  ".join(f"{k} {v:.4g}" for k, v in figs.items()) + f"  (ETA {eta:.1f}s)", flush=True)
    hist["best_epoch"] = best[2]
    if train.keep_best:
        P.flat[...] = best[1]


def keep_freed_memory():
    """Make glibc keep freed memory for reuse: freeing a large mmap'ed block raises its mmap threshold (and
    the heap's trim threshold), so a training step's few-MB arrays come from the heap, not fresh pages."""
    np.ones(3_900_000)             # 31 MB, freed at once: below glibc's 32 MB cap for the threshold


# --- Saving and loading, refusing anything that does not match ---
def _checksum(P):
    return hashlib.sha256(np.ascontiguousarray(P.flat).tobytes()).hexdigest()


def save_params(path, P, kind, config):
    """Write P to an .npz with a header (format version, kind, config, shapes, checksum); atomic."""
    meta = {"format_version": FORMAT_VERSION, "kind": kind, "config": config, "dtype": P.dtype.str,
            "shapes": [[k, list(v)] for k, v in P.shapes.items()], "sha256": _checksum(P)}   # list: ordered
    header = np.array(json.dumps(meta, sort_keys=True))
    write_atomic(path, lambda f: np.savez(f, __meta__=header, flat=P.flat), binary=True)


def load_params(path, kind, config):
    """A file of save_params; ValueError if unreadable, corrupted, or of another version, kind or config."""
    meta, P = read_params(path)
    _check(meta.get("kind") == kind, path, f"holds a {meta.get('kind')!r} model, expected {kind!r}")
    want, got = json.loads(json.dumps(config, sort_keys=True)), meta.get("config")
    _check(got == want, path, f"config {got} does not match the expected {want}")
    return P


def read_params(path):
    """(header, Params) of any save_params file; ValueError if unreadable, of another version, corrupted."""
    try:
        with np.load(os.fspath(path), allow_pickle=False) as f:
            meta, flat = json.loads(str(f["__meta__"])), f["flat"]
    except Exception as e:      # a truncated zip, a missing key, bad JSON ...
        raise ValueError(f"{path}: not a readable parameter file ({type(e).__name__}: {e})") from None
    version = meta.get("format_version")
    older = isinstance(version, int) and version < FORMAT_VERSION
    hint = " (an older file, whose weights are stored (in, out): train the model again)" if older else ""
    _check(version == FORMAT_VERSION, path, f"format version {version!r}, expected {FORMAT_VERSION}{hint}")
    try:      # [[name, shape], ...] in the order of the flat vector (a JSON dict would get sorted)
        P = Params({str(k): tuple(int(d) for d in v) for k, v in meta["shapes"]}, np.dtype(meta["dtype"]))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: malformed header, no usable shapes/dtype ({type(e).__name__}: {e})") \
            from None
    _check(flat.shape == P.flat.shape and flat.dtype == P.dtype, path,
           f"parameter vector of shape {flat.shape} {flat.dtype}, expected {P.flat.shape} {P.dtype}")
    P.flat[...] = flat
    _check(_checksum(P) == meta.get("sha256"), path, "checksum mismatch, the file is corrupted")
    return meta, P


class StatelessFeatures:
    """PPO's feature-extractor protocol (ppo.py) for f = fn(obs) (B, obs_dim) -> (B, dim) of this obs only."""

    def __init__(self, fn, dim):
        self.fn, self.dim = fn, int(dim)

    def reset(self, mask):
        pass

    def observe(self, joint_action):
        pass

    def __call__(self, obs):
        f = np.asarray(self.fn(obs), dtype=np.float32)
        _check(f.shape == (len(obs), self.dim), "obs",
               f"expected features ({len(obs)}, {self.dim}), got {f.shape}")
        return f


def grad_check(f, P, h=1e-6, max_per_array=None, rng=None):
    """Gradients of f(P) -> (loss, {name: grad}) vs central differences (float64) -> {name: rel. error}"""
    _check(P.dtype == np.float64, "P", f"grad_check needs float64 parameters, got {P.dtype}")
    rng = np.random.default_rng(0) if rng is None else rng
    analytic = {k: np.array(v, dtype=np.float64, copy=True) for k, v in f(P)[1].items()}
    errors = {}
    for name in P.names():
        x = P[name].reshape(-1)                       # a view: writing it perturbs P
        idx = np.arange(x.size)
        if max_per_array is not None and x.size > max_per_array:
            idx = rng.choice(x.size, max_per_array, replace=False)
        num = np.empty(idx.size)
        for n, i in enumerate(idx):
            old = x[i]
            x[i] = old + h
            lp, _ = f(P)
            x[i] = old - h
            lm, _ = f(P)
            x[i] = old
            num[n] = (lp - lm) / (2 * h)
        ana = analytic[name].reshape(-1)[idx]
        denom = np.linalg.norm(ana) + np.linalg.norm(num)
        errors[name] = 0.0 if denom == 0 else float(np.linalg.norm(ana - num) / denom)
    return errors


# === SMAWM, the structured multi-agent world model: the paper's three equations and its loss ===
#   s_t       = enc(o_t)                            (K*D, B): one D-vector per agent slot
#   e_ij      = f_edge([s_i, s_j])                  every ordered pair i != j
#   delta_s_j = f_node([s_j, a_j, sum_{i != j} e_ij])
#   s_{t+1}   = s_t + delta_s_t
#   loss      = MSE(o_t, dec(s_t)) + MSE(o_{t+1}, dec(s_{t+1}))
# Inside, s is seen as nodes (D, K, B) and the edges as (., P, B), P = K(K-1) ordered pairs.


@dataclass(frozen=True)
class SMAWMConfig:
    """SMAWM's architecture, by default the paper's 1590-parameter model; actions enter f_node as (a-2)/2."""
    latent_dim: int = 5            # D, per agent slot
    hidden: tuple = (10, 10)       # encoder and decoder
    gnn_hidden: tuple = (10, 10)   # f_edge and f_node
    message_dim: int = 10          # size of an edge message e_ij
    n_agents: int = 3              # K: adversary_0, agent_0, agent_1 (world order)
    obs_dim: int = 10              # the learner's observation
    n_actions: int = N_ACTIONS

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(self.hidden))          # also when read back from JSON
        object.__setattr__(self, "gnn_hidden", tuple(self.gnn_hidden))
        for name in ("latent_dim", "message_dim", "obs_dim", "n_actions", "n_agents"):
            least = 2 if name == "n_agents" else 1
            _check(_ints([getattr(self, name)], least), f"SMAWMConfig.{name}",
                   f"must be an int >= {least}, got {getattr(self, name)!r}")
        for name in ("hidden", "gnn_hidden"):
            _check(_ints(getattr(self, name)), f"SMAWMConfig.{name}",
                   f"must be a tuple of positive ints, got {getattr(self, name)!r}")

    action_dim = 1                 # what one agent's action takes in f_node's input

    @property
    def input_dim(self):
        return self.obs_dim        # the encoder reads o_t


# The paper's three sizes (Fig. 4), by parameter count; our reading of 1850: a third layer in enc and dec.
PAPER_CONFIGS = {1590: SMAWMConfig(), 1850: SMAWMConfig(hidden=(10, 10, 10)),
                 2110: SMAWMConfig(latent_dim=10)}


def action_code(a, n_actions=N_ACTIONS, dtype=np.float32):
    """Action ids (...) -> (..., 1): the id scaled from 0..n_actions-1 to -1..1. The WM's too."""
    centre = (n_actions - 1) / 2
    return ((a.astype(dtype) - centre) / centre)[..., None]


def _check_obs(x, name, obs_dim, dtype, batch=None):
    x = np.asarray(x)
    _check(x.ndim == 2 and x.shape[1] == obs_dim and batch in (None, x.shape[0]), name,
           f"expected shape ({'B' if batch is None else batch}, {obs_dim}), got {x.shape}")
    _check(x.dtype.kind in "iuf", name, f"expected real numbers, got dtype {x.dtype}")
    _check(np.all(np.isfinite(x)), name, "contains NaN or inf")
    return x.astype(dtype, copy=False)


def _check_actions(a, name, shape, n_actions):
    a = np.asarray(a)
    _check(a.shape == shape, name, f"expected shape {shape} (joint actions, world order), got {a.shape}")
    _check(np.issubdtype(a.dtype, np.integer), name, f"expected integer action ids, got dtype {a.dtype}")
    lo, hi = (a.min(), a.max()) if a.size else (0, 0)
    _check(lo >= 0 and hi < n_actions, name, f"action ids must be in 0..{n_actions - 1}, got {lo}..{hi}")
    return a


class Autoencoder:
    """SMAWM's encoder and decoder alone, on MSE(o_t, dec(enc(o_t))): the control that shows what T adds."""
    KIND = "smawm_ae"             # written into saved parameter files
    CONFIG = SMAWMConfig
    reads_history = False         # the encoder reads o_t alone (an extension's may read o_{t-1}, a_{t-1})

    def __init__(self, cfg=None, seed=0, dtype=np.float32):
        cfg = self.CONFIG() if cfg is None else cfg
        _check(isinstance(cfg, self.CONFIG), "cfg",
               f"expected an instance of {self.CONFIG.__name__}, got {type(cfg).__name__}")
        self.cfg, self.nets = cfg, self._networks(cfg)
        self.enc, self.dec = self.nets["encoder"], self.nets["decoder"]
        self.P = Params(merge_shapes(*(net.shapes() for net in self.nets.values())), dtype)
        rng = np.random.default_rng(seed)
        for net in self.nets.values():              # in this order: the init is part of the model
            net.init(self.P, rng)

    @staticmethod
    def _networks(cfg):
        KD = cfg.n_agents * cfg.latent_dim
        return {"encoder": MLP("enc", (cfg.input_dim, *cfg.hidden, KD)),     # o_t -> s_t
                "decoder": MLP("dec", (KD, *cfg.hidden, cfg.obs_dim))}       # s -> o_hat

    def param_breakdown(self):
        """{network: parameters, ..., "total": their sum}; default encoder 425 + decoder 420 = 845"""
        counts = {name: net.n_params() for name, net in self.nets.items()}
        return {**counts, "total": sum(counts.values())}

    def describe(self):
        c = self.param_breakdown()
        parts = " + ".join(f"{name} {n}" for name, n in c.items() if name != "total")
        return f"{type(self).__name__} ({self._summary()}): {parts} = {c['total']} parameters"

    def _summary(self):
        return f"K={self.cfg.n_agents}, latent {self.cfg.latent_dim}, hidden {self.cfg.hidden}; no transition"

    def _encoder_input(self, obs, name="obs"):
        """The checked encoder input (B, input_dim): o_t (public methods take batch-first arrays)."""
        return _check_obs(obs, name, self.cfg.obs_dim, self.P.dtype)

    def encode(self, obs):
        """obs (B, obs_dim) -> s (B, K*D): the agent-factored state, the agent's features."""
        return self.enc.forward(self.P, self._encoder_input(obs).T)[0].T

    def _check_state(self, s):
        s, KD = np.asarray(s), self.cfg.n_agents * self.cfg.latent_dim
        _check(s.ndim == 2 and s.shape[1] == KD, "s", f"expected shape (B, {KD}), got {s.shape}")
        return s.astype(self.P.dtype, copy=False)

    def decode(self, s):
        """s (B, K*D) -> predicted observation (B, obs_dim)"""
        return self.dec.forward(self.P, self._check_state(s).T)[0].T

    def _check_actions(self, actions, batch, rollout=False):
        """Joint actions (B, K), or with rollout a sequence of them (B, k, K), as integer ids."""
        K, actions = self.cfg.n_agents, np.asarray(actions)
        if rollout:
            _check(actions.ndim == 3, "actions", f"expected shape (B, k, {K}), got {actions.shape}")
        shape = (batch, actions.shape[1], K) if rollout else (batch, K)
        return _check_actions(actions, "actions", shape, self.cfg.n_actions)

    def predict(self, obs0, actions):
        """Nothing moves: every o_t predicted as dec(enc(o_0)); (B, obs_dim), (B, k, K) -> (B, k, obs_dim)"""
        o_hat = self.decode(self.encode(obs0))                       # (B, obs_dim)
        actions = self._check_actions(actions, len(o_hat), rollout=True)
        return np.repeat(o_hat[:, None], actions.shape[1], axis=1)   # (B, k, obs_dim)

    def feature_extractor(self):
        """The frozen encoder as PPO's feature extractor: f = s_t."""
        return StatelessFeatures(self.encode, self.cfg.n_agents * self.cfg.latent_dim)

    def save(self, path):
        save_params(path, self.P, self.KIND, asdict(self.cfg))

    @classmethod
    def load(cls, path, cfg=None):
        """A model from a file written by save(); refuses another kind, config or shapes."""
        cfg = cls.CONFIG() if cfg is None else cfg
        P = load_params(path, cls.KIND, asdict(cfg))
        model = cls(cfg, dtype=P.dtype)
        _check(list(P.shapes.items()) == list(model.P.shapes.items()), path,      # names, shapes AND order
               f"parameter shapes {P.shapes} do not match the model's {model.P.shapes}")
        model.P.flat[...] = P.flat
        return model

    def _forward(self, obs, a=None, next_obs=None):
        """MSE(o_t, dec(enc(o_t))) on columns obs (input_dim, B), o_t its first rows -> (recon, 0.0, cache)"""
        s, c_enc = self.enc.forward(self.P, obs)                     # (K*D, B)
        o_hat, c_dec = self.dec.forward(self.P, s)                   # (obs_dim, B)
        recon, d_o_hat = mse_loss(o_hat, obs[:self.cfg.obs_dim])
        return recon, 0.0, {"enc": c_enc, "dec": c_dec, "d_o_hat": d_o_hat}

    def _backward(self, cache):
        ds = self.dec.backward(self.P, cache["d_o_hat"], cache["dec"])   # (K*D, B)
        self.enc.backward(self.P, ds, cache["enc"])

    def _loss(self, obs, a=None, next_obs=None):
        """Forward and backward on columns; P.grad is overwritten. -> (loss, recon, pred)"""
        self.P.zero_grad()
        recon, pred, cache = self._forward(obs, a, next_obs)
        self._backward(cache)
        return recon + pred, recon, pred

    def loss(self, obs):
        """obs (B, obs_dim) -> (MSE(o_t, dec(enc(o_t))), P.grad). Forward AND backward."""
        total, recon, _ = self._loss(self._encoder_input(obs).T)
        self.terms = {"recon": recon}
        return total, self.P.grad

    def batches(self, data, val_fraction, rng):
        """A dataset split by EPISODE (split_episodes) into Batches of transitions: (train, val or None)."""
        obs, actions, next_obs = dataset_arrays(data, self.cfg.obs_dim)
        _check(obs.ndim == 3, "data", f"expected episode-major arrays (E, T, .), got obs {obs.shape}")
        E, T = obs.shape[:2]
        _check_obs(obs.reshape(-1, self.cfg.obs_dim), "data obs", self.cfg.obs_dim, np.float32)
        _check_obs(next_obs.reshape(-1, self.cfg.obs_dim), "data next_obs", self.cfg.obs_dim, np.float32)
        _check_actions(actions, "data actions", (E, T, self.cfg.n_agents), self.cfg.n_actions)
        train_ep, val_ep = split_episodes(E, val_fraction, rng)
        flat = lambda x, ep: x[ep].reshape(len(ep) * T, -1)
        make = lambda ep: Batches(flat(obs, ep).T, self._action_columns(flat(actions, ep)),
                                  flat(next_obs, ep).T, self.P.dtype)
        return make(train_ep), (make(val_ep) if len(val_ep) else None)

    def _action_columns(self, actions):
        """Joint actions (B, K) ints -> (A, K, B): the transition's action input a_j of each node."""
        return action_code(actions, self.cfg.n_actions, self.P.dtype).transpose(2, 1, 0)


class SMAWM(Autoencoder):
    """The world model: the autoencoder plus the GNN transition, trained on both terms (1590 parameters)."""
    KIND = "smawm"

    def __init__(self, cfg=None, seed=0, dtype=np.float32):
        super().__init__(cfg, seed, dtype)
        self.edge, self.node = self.nets["edge"], self.nets["node"]
        K = self.cfg.n_agents           # pair p is the edge sender[p] -> receiver[p]: every i != j once
        self.sender = np.array([i for j in range(K) for i in range(K) if i != j])     # (P,)
        self.receiver = np.array([j for j in range(K) for i in range(K) if i != j])   # (P,)
        self.into = [np.flatnonzero(self.receiver == j) for j in range(K)]          # the edges into node j

    @staticmethod
    def _networks(cfg):
        D, M, ae = cfg.latent_dim, cfg.message_dim, Autoencoder._networks(cfg)
        return {"encoder": ae["encoder"], "edge": MLP("edge", (2 * D, *cfg.gnn_hidden, M)),
                "node": MLP("node", (D + cfg.action_dim + M, *cfg.gnn_hidden, D)), "decoder": ae["decoder"]}

    def _summary(self):
        return super()._summary().replace("; no transition", f", gnn {self.cfg.gnn_hidden}")

    def _nodes(self, s):
        """(K*D, B) -> nodes (D, K, B), a view (when s is contiguous): nodes[:, k] is agent k's s_k."""
        return s.reshape(self.cfg.n_agents, self.cfg.latent_dim, -1).transpose(1, 0, 2)

    @staticmethod
    def _flat(nodes):
        """nodes (D, K, B) -> (K*D, B), the inverse of _nodes."""
        return nodes.transpose(1, 0, 2).reshape(-1, nodes.shape[2])

    def _transition_forward(self, s, a):
        """s (D, K, B), a (A, K, B) -> delta_s (D, K, B), cache"""
        D, K, B = s.shape
        x_edge = np.concatenate([s[:, self.sender], s[:, self.receiver]])    # (2D, P, B) [s_i; s_j]
        e, c_edge = self.edge.forward(self.P, x_edge.reshape(2 * D, -1))     # (M, P*B) e_ij
        e = e.reshape(len(e), -1, B)                                         # (M, P, B)
        messages = np.stack([e[:, p].sum(axis=1) for p in self.into], axis=1)   # (M, K, B) sum_{i != j} e_ij
        x_node = np.concatenate([s, a, messages])                            # (D + A + M, K, B)
        delta_s, c_node = self.node.forward(self.P, x_node.reshape(len(x_node), -1))   # (D, K*B)
        return delta_s.reshape(D, K, B), {"edge": c_edge, "node": c_node}

    def _transition_backward(self, d_delta_s, cache):
        """d_delta_s (D, K, B) -> ds (D, K, B); parameter gradients added into P.grad."""
        D, K, B = d_delta_s.shape
        dx_node = self.node.backward(self.P, d_delta_s.reshape(D, -1), cache["node"]).reshape(-1, K, B)
        d_e = dx_node[D + self.cfg.action_dim:][:, self.receiver]           # (M, P, B): its receiver's
        dx_edge = self.edge.backward(self.P, d_e.reshape(len(d_e), -1), cache["edge"]).reshape(2 * D, -1, B)
        as_receiver = np.stack([dx_edge[D:, p].sum(axis=1) for p in self.into], axis=1)   # (D, K, B)
        ds = dx_node[:D] + as_receiver                                       # s_j in f_node and in e_ij
        for p, i in enumerate(self.sender):                                  # s_i in e_ij
            ds[:, i] += dx_edge[:D, p]
        return ds

    def _step(self, s, a):
        """s_{t+1} = s_t + delta_s_t.   s (K*D, B), a (A, K, B) -> (K*D, B), transition cache"""
        delta_s, cache = self._transition_forward(self._nodes(s), a)
        return s + self._flat(delta_s), cache

    def _forward(self, obs, a, next_obs):
        """The paper's loss on columns obs (input_dim, B) (o_t its first obs_dim rows), a (A, K, B) and
        next_obs (obs_dim, B). -> (recon, pred, cache)"""
        s, c_enc = self.enc.forward(self.P, obs)                     # s_t = enc(o_t)            (K*D, B)
        o_hat, c_dec = self.dec.forward(self.P, s)                   # dec(s_t)                  (obs_dim, B)
        s_next, c_tr = self._step(s, a)                              # s_{t+1} = s_t + delta_s_t
        o_next_hat, c_dec_next = self.dec.forward(self.P, s_next)    # dec(s_{t+1})
        recon, d_o_hat = mse_loss(o_hat, obs[:self.cfg.obs_dim])     # MSE(o_t, dec(s_t))
        pred, d_o_next_hat = mse_loss(o_next_hat, next_obs)          # MSE(o_{t+1}, dec(s_{t+1}))
        return recon, pred, {"enc": c_enc, "dec": c_dec, "d_o_hat": d_o_hat, "tr": c_tr,
                             "dec_next": c_dec_next, "d_o_next_hat": d_o_next_hat}

    def _backward(self, cache):
        """Add the loss's gradient into P.grad: s_{t+1} reaches it decoded; s_t decoded, directly through
        s_{t+1} = s_t + delta_s_t, and through delta_s_t = T(s_t, a_t)."""
        ds_next = self.dec.backward(self.P, cache["d_o_next_hat"], cache["dec_next"])          # (K*D, B)
        ds = self.dec.backward(self.P, cache["d_o_hat"], cache["dec"])
        ds += ds_next + self._flat(self._transition_backward(self._nodes(ds_next), cache["tr"]))
        self.enc.backward(self.P, ds, cache["enc"])

    def loss(self, obs, actions, next_obs):
        """obs (B, obs_dim), actions (B, K) ints, next_obs (B, obs_dim) -> (loss, P.grad). Forward AND
        backward: P.grad holds the gradient afterwards; `self.terms` the two parts."""
        x = self._encoder_input(obs)
        a = self._action_columns(self._check_actions(actions, len(x)))
        next_obs = _check_obs(next_obs, "next_obs", self.cfg.obs_dim, self.P.dtype, batch=len(x)).T
        total, recon, pred = self._loss(x.T, a, next_obs)
        self.terms = {"recon": recon, "pred": pred}
        return total, self.P.grad

    def transition(self, s, actions):
        """s (B, K*D), actions (B, K) ints -> s_{t+1} = s + delta_s, (B, K*D)"""
        s = self._check_state(s)
        return self._step(s.T, self._action_columns(self._check_actions(actions, len(s))))[0].T

    def predict(self, obs0, actions):
        """Open loop: encode o_0 once, then step and decode.  (B, obs_dim), (B, k, K) -> (B, k, obs_dim)"""
        return self._rollout(self._encoder_input(obs0, "obs0"), actions)

    def _rollout(self, x0, actions):
        """From the checked encoder inputs x0 (B, input_dim): (B, k, obs_dim)."""
        actions = self._check_actions(actions, len(x0), rollout=True)
        B, k = actions.shape[:2]
        s = self.enc.forward(self.P, x0.T)[0]                        # (K*D, B)
        o_hat = np.empty((B, k, self.cfg.obs_dim), self.P.dtype)
        for t in range(k):
            s, _ = self._step(s, self._action_columns(actions[:, t]))
            o_hat[:, t] = self.dec.forward(self.P, s)[0].T
        return o_hat


@dataclass(frozen=True)
class TrainConfig:
    """Minibatch Adam in float32 for a FIXED number of epochs, keeping the lowest-validation-loss epoch."""
    epochs: int = 7
    batch_size: int = 256
    lr: float = 3e-3
    lr_final: float = 3e-4         # lr falls linearly from lr to lr_final over training (lr_at)
    val_fraction: float = 0.1      # of the episodes
    seed: int = 0                  # the split, the batch order, the init (unless model_seed)
    max_grad_norm: float = 0.0     # global gradient-norm clipping; 0 = off
    keep_best: bool = True         # restore the best-validation epoch at the end

    def __post_init__(self):
        for name, v in (("epochs", self.epochs), ("batch_size", self.batch_size)):
            _check(_ints([v]), f"TrainConfig.{name}", f"must be a positive int, got {v!r}")
        _check(self.lr > 0 and self.lr_final > 0, "TrainConfig.lr and lr_final",
               f"must be > 0, got {self.lr}, {self.lr_final}")
        _check(0 <= self.val_fraction < 1, "TrainConfig.val_fraction",
               f"must be in [0, 1), got {self.val_fraction}")
        _check(self.max_grad_norm >= 0, "TrainConfig.max_grad_norm",
               f"must be >= 0, got {self.max_grad_norm}")

    def lr_at(self, progress):
        return linear_schedule(self.lr, self.lr_final, progress)


def dataset_arrays(data, obs_dim=10):
    """A dataset (make_dataset's dict, or a tuple) -> the learner's obs, joint actions, next obs (E, T, .)."""
    if isinstance(data, dict):
        missing = [k for k in ("obs", "actions", "next_obs") if k not in data]
        _check(not missing, "data", f"the dataset dict lacks {missing}")
        data = data["obs"], data["actions"], data["next_obs"]
    _check(isinstance(data, (tuple, list)) and len(data) == 3, "data", "expected a dataset dict (obs, "
           f"actions, next_obs) or a tuple (obs, actions, next_obs), got {type(data).__name__}")
    obs, actions, next_obs = (np.asarray(x) for x in data)
    if obs.shape[-1] == 28 and obs_dim == 10:
        obs, next_obs = learner_obs(obs), learner_obs(next_obs)
    _check(obs.shape == next_obs.shape and obs.shape[-1] == obs_dim and obs.shape[:-1] == actions.shape[:-1],
           "data", f"expected obs and next_obs (..., {obs_dim}) (or the 28-value joint observation) and "
           f"actions (..., K) with the same leading axes; got obs {obs.shape}, actions {actions.shape}, "
           f"next_obs {next_obs.shape}")
    return obs, actions, next_obs


def transitions(data, obs_dim=10):
    """A dataset -> transitions: obs (N, obs_dim) float32, actions (N, K) int64, next_obs (N, obs_dim)"""
    obs, actions, next_obs = dataset_arrays(data, obs_dim)
    return (obs.reshape(-1, obs_dim).astype(np.float32),
            actions.reshape(-1, actions.shape[-1]).astype(np.int64),
            next_obs.reshape(-1, obs_dim).astype(np.float32))


def split_episodes(n_episodes, val_fraction, rng):
    """-> (train ids, validation ids), whole episodes; rng: a fresh default_rng(train seed), its first draw,
    so the WM and SMAWM of a seed hold out the same episodes."""
    n_val = int(round(val_fraction * n_episodes))
    if val_fraction > 0:
        n_val = max(n_val, 1)
        _check(n_val < n_episodes, "val_fraction",
               f"{val_fraction} leaves no training episodes out of {n_episodes}")
    perm = rng.permutation(n_episodes)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


class Batches:
    """A training or validation set in columns: obs (input_dim, N), the actions encoded (..., N), next_obs."""

    def __init__(self, obs, actions, next_obs, dtype):
        self.n = obs.shape[-1]
        self.obs, self.actions, self.next_obs = (np.ascontiguousarray(x, dtype=dtype)
                                                 for x in (obs, actions, next_obs))

    def get(self, idx):
        return self.obs[..., idx], self.actions[..., idx], self.next_obs[..., idx]


def evaluate(model, batches, chunk=8192):
    """Mean loss terms over Batches (forward only). -> {"loss", "recon", "pred"}"""
    recon = pred = 0.0
    for start in range(0, batches.n, chunk):
        obs, a, next_obs = batches.get(slice(start, start + chunk))
        r, p, _ = model._forward(obs, a, next_obs)
        recon += r * obs.shape[1]
        pred += p * obs.shape[1]
    recon, pred = recon / batches.n, pred / batches.n
    return {"loss": recon + pred, "recon": recon, "pred": pred}


def _model_seed(tcfg, model_seed):
    _check(isinstance(tcfg, TrainConfig), "tcfg", f"expected a TrainConfig, got {type(tcfg).__name__}")
    return tcfg.seed if model_seed is None else model_seed


def train_smawm(data, cfg=SMAWMConfig(), tcfg=TrainConfig(), verbose=True, run_name="smawm", model_seed=None):
    """Train one SMAWM (see fit), initialized with model_seed (default tcfg.seed). -> (model, history)"""
    return fit(SMAWM(cfg, seed=_model_seed(tcfg, model_seed)), data, tcfg, verbose, run_name)


def train_autoencoder(data, cfg=SMAWMConfig(), tcfg=TrainConfig(), verbose=True, run_name="ae",
                      model_seed=None):
    """Train the Autoencoder control exactly as train_smawm trains SMAWM (val_pred 0). -> (model, history)"""
    return fit(Autoencoder(cfg, seed=_model_seed(tcfg, model_seed)), data, tcfg, verbose, run_name)


def fit(model, data, tcfg=TrainConfig(), verbose=True, run_name="smawm"):
    """Train a fresh SMAWM, Autoencoder or subclass in place on model.batches(data), through fit_loop. ->
    (model, history): per epoch train_loss, val_loss, val_recon, val_pred, lr; best_epoch, n_train, n_val."""
    _check(isinstance(tcfg, TrainConfig), "tcfg", f"expected a TrainConfig, got {type(tcfg).__name__}")
    rng = np.random.default_rng(tcfg.seed)
    train, val = model.batches(data, tcfg.val_fraction, rng)
    keep_freed_memory()
    steps_per_epoch = -(-train.n // tcfg.batch_size)
    n_steps, what = tcfg.epochs * steps_per_epoch, type(model).__name__
    if verbose:
        n_val = 0 if val is None else val.n
        print(f"{run_name}: {model.describe()}\n{run_name}: {train.n} training / {n_val} validation samples, "
              f"{tcfg.epochs} epochs of {steps_per_epoch} steps (batch {tcfg.batch_size})")

    def steps(epoch):
        perm = rng.permutation(train.n)
        for i, start in enumerate(range(0, train.n, tcfg.batch_size)):
            o, a, o2 = train.get(perm[start:start + tcfg.batch_size])
            yield (epoch * steps_per_epoch + i) / n_steps, model._loss(o, a, o2)[0], o.shape[1]
        check_finite(model.P.flat, f"{run_name}: {what} parameters", (epoch + 1) * steps_per_epoch)
    history = {"train_loss": [], "val_loss": [], "val_recon": [], "val_pred": [], "lr": []}
    fit_loop(model.P, tcfg, what, run_name, verbose, steps, lambda: evaluate(model, val or train), history)
    history.update(n_train=train.n, n_val=0 if val is None else val.n)
    return model, history
