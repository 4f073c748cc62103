"""smawm.py -- a hand-written NumPy layer kit, and the SMAWM world model built on it.

Array convention (here, baselines.py, ppo.py): inside a model an activation is (features, batch), one
column per example; a Linear layer is Z = W @ X + b, W (out, in), b (out, 1). Public methods take and
return batch-first arrays, (B, obs_dim) and so on, and transpose at the door.

The kit: layers as `*_forward(X, ...) -> (out, cache)` and `*_backward(dout, cache)`; Params (named views
into ONE flat vector), MLP, Adam, clip_grad_norm, check_finite, grad_check, save_params / load_params.
SMAWM: o_t (10) is encoded into K = 3 agent slots of D = 5, s_t (K*D, B); a one-round GNN over all ordered
agent pairs predicts delta_s_t = T(s_t, a_t); all of it trains on MSE(o_t, dec(s_t)) + MSE(o_{t+1},
dec(s_t + delta_s_t)), or on k-step open-loop rollouts (TrainConfig.rollout_steps). With
SMAWMConfig.state_input "markov" the encoder reads x_t = [o_t, o_t - o_{t-1}, code(a_{t-1})]
(markov_inputs), which holds the velocity o_t lacks; its public methods then take prev_obs, prev_actions.
Autoencoder: the control without T. Training: TrainConfig (lr_at: the one schedule), split_episodes, fit,
train_smawm.
"""
import hashlib
import json
import math
import os
import time
from collections import namedtuple
from dataclasses import asdict, dataclass

import numpy as np

from envs import write_atomic

LN_EPS = 1e-5          # LayerNorm's epsilon, as in PyTorch
FORMAT_VERSION = 3     # of the parameter files written by save_params (3: W stored as (out, in))


def _check(ok, arg, msg):
    """Every input check of this module: a ValueError that names the argument."""
    if not ok:
        raise ValueError(f"{arg}: {msg}")


def _ints(values, least=1):
    return all(isinstance(v, (int, np.integer)) and v >= least for v in values)


# --- Layers: forward -> (out, cache), backward(dout, cache); every array is 2-D, (features, N) ---
# Columns suit NumPy here: the layers are narrow and the batches long, so each feature's N values
# sit side by side and the elementwise loops and LayerNorm's means over axis 0 run N long.

LinearCache = namedtuple("LinearCache", "X W")
LayerNormCache = namedtuple("LayerNormCache", "Zhat rstd g")


def linear_forward(X, W, b):
    """Z = W X + b.   X (I, N), W (O, I), b (O, 1) -> Z (O, N)"""
    Z = W @ X
    Z += b                                         # in place: one (O, N) temporary fewer
    return Z, LinearCache(X, W)


def linear_backward(dZ, cache):
    """dZ (O, N) -> dX (I, N), dW (O, I), db (O, 1)"""
    X, W = cache
    dW = dZ @ X.T
    db = dZ.sum(axis=1, keepdims=True)
    dX = W.T @ dZ
    return dX, dW, db


def layernorm_forward(Z, g, b, eps=LN_EPS):
    """out = g * (Z - mean) / std + b, mean and std over each column's features.
    Z (F, N), g (F, 1), b (F, 1) -> out (F, N)"""
    mu = Z.mean(axis=0)                            # (N,)
    Zhat = Z - mu                                  # (F, N) centred
    var = np.einsum("fn,fn->n", Zhat, Zhat) / len(Z)     # (N,) mean of squares, with no (F, N) temporary
    rstd = 1.0 / np.sqrt(var + eps)                # (N,) 1 / std
    Zhat *= rstd                                   # (F, N) normalized, in place (a fresh array)
    out = Zhat * g
    out += b
    return out, LayerNormCache(Zhat, rstd, g)


def layernorm_backward(dout, cache):
    """dZ = rstd * (dZhat - mean(dZhat) - Zhat * mean(dZhat * Zhat)), dZhat = g * dout, means over features.
    dout (F, N) -> dZ (F, N), dg (F, 1), db (F, 1)"""
    Zhat, rstd, g = cache
    dg = (dout * Zhat).sum(axis=1, keepdims=True)
    db = dout.sum(axis=1, keepdims=True)
    dZhat = g * dout
    dZ = rstd * (dZhat - dZhat.mean(axis=0) - Zhat * (dZhat * Zhat).mean(axis=0))
    return dZ, dg, db


def relu_forward(Z, out=None):
    """out= may be Z itself (the MLP owns its intermediate arrays). The cache is the mask Z > 0."""
    mask = Z > 0
    return np.multiply(Z, mask, out=out), mask    # as np.maximum(Z, 0), twice as fast here


def relu_backward(dout, mask, out=None):
    return np.multiply(dout, mask, out=out)


def tanh_forward(Z, out=None):
    """The cache is the output A = tanh(Z)."""
    A = np.tanh(Z, out=out)
    return A, A


def tanh_backward(dout, A, out=None):
    return np.multiply(dout, 1.0 - A * A, out=out)   # tanh' = 1 - tanh^2


ACTIVATIONS = {"relu": (relu_forward, relu_backward), "tanh": (tanh_forward, tanh_backward)}


def mse_loss(pred, target):
    """Mean over every element (batch and dims), as torch.nn.MSELoss. -> loss, dpred"""
    diff = pred - target
    return float(np.mean(diff * diff)), (2.0 / diff.size) * diff


# --- Params: named views into one flat vector ---

class Params:
    """Named arrays back to back in one flat vector: P["enc.0.W"] views P.flat, P.grad["enc.0.W"] views
    P.grad_flat. Backward passes ADD into P.grad (a network used twice gets the sum): zero_grad() first."""

    def __init__(self, shapes, dtype=np.float32):
        self.shapes = {name: tuple(int(d) for d in s) for name, s in shapes.items()}
        self.dtype = np.dtype(dtype)
        sizes = [int(np.prod(s)) for s in self.shapes.values()]
        self.flat = np.zeros(sum(sizes), dtype=self.dtype)
        self.grad_flat = np.zeros_like(self.flat)
        self._views, self.grad = {}, {}
        start = 0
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

    def size(self, prefix=""):
        """Number of scalars in the arrays whose names start with `prefix`."""
        return sum(int(np.prod(s)) for n, s in self.shapes.items() if n.startswith(prefix))

    def zero_grad(self):
        self.grad_flat[...] = 0

    def astype(self, dtype):
        """A copy in another dtype (float64 for gradient checks)."""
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


# --- Initialization ---

def torch_uniform(rng, fan_in, shape, dtype):
    """PyTorch's nn.Linear default for both weight and bias: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / np.sqrt(fan_in)
    return rng.uniform(-bound, bound, size=shape).astype(dtype)


def orthogonal(rng, shape, gain, dtype):
    """A (rows, cols) matrix with orthonormal rows or columns, times `gain` (Saxe et al.)."""
    rows, cols = shape
    a = rng.standard_normal((max(rows, cols), min(rows, cols)))
    q, r = np.linalg.qr(a)
    q = q * np.sign(np.diag(r))              # make the decomposition unique
    if rows < cols:
        q = q.T
    return (gain * q[:rows, :cols]).astype(dtype)


# --- MLP ---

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
        # layer i's parameter names (W, b, g, beta), spelled once: forward and backward run often
        names = tuple(tuple(f"{self.name}.{i}.{p}" for p in ("W", "b", "g", "beta"))
                      for i in range(self.n_layers))
        object.__setattr__(self, "param_names", names)

    @property
    def n_layers(self):
        return len(self.sizes) - 1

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
        """Fill this MLP's arrays in P: "torch" (PyTorch default) or "orthogonal" (hidden gain `gains`,
        default sqrt(2); output `out_gain`, default 1). W is drawn (in, out) and stored transposed, so the
        draws and their order are those of the earlier batch-first kit."""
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
        for i in range(self.n_layers):
            W, b, g, beta = self.param_names[i]
            X, c_lin = linear_forward(X, P[W], P[b])
            c_norm = c_act = None
            if i < self.n_layers - 1:
                if self.norm:
                    X, c_norm = layernorm_forward(X, P[g], P[beta])
                X, c_act = act_forward(X, out=X)     # in place: X is a fresh array no cache holds
            caches.append(LayerCache(c_lin, c_norm, c_act))
        return X, caches

    def backward(self, P, dout, caches):
        """dout (out, N) -> dX (in, N); parameter gradients are ADDED into P.grad."""
        act_backward = ACTIVATIONS[self.act][1]
        for i in reversed(range(self.n_layers)):
            W, b, g, beta = self.param_names[i]
            c = caches[i]
            if c.act is not None:             # dout came fresh from the Linear above: reuse it
                dout = act_backward(dout, c.act, out=dout)
            if c.norm is not None:
                dout, dg, dbeta = layernorm_backward(dout, c.norm)
                P.grad[g] += dg
                P.grad[beta] += dbeta
            dout, dW, db = linear_backward(dout, c.linear)
            P.grad[W] += dW
            P.grad[b] += db
        return dout


# --- Optimization ---

class Adam:
    """Adam (Kingma & Ba) with bias correction on the whole flat vector; `lr` may change between steps."""

    def __init__(self, P, lr=1e-3, betas=(0.9, 0.999), eps=1e-8):
        _check(lr > 0, "lr", f"must be > 0, got {lr}")
        self.P, self.lr, self.eps = P, lr, eps
        self.b1, self.b2 = betas
        self.m = np.zeros_like(P.flat)
        self.v = np.zeros_like(P.flat)
        self.t = 0

    def step(self):
        g = self.P.grad_flat
        self.t += 1
        self.m *= self.b1
        self.m += (1 - self.b1) * g
        self.v *= self.b2
        self.v += (1 - self.b2) * (g * g)
        m_hat_scale = 1.0 / (1 - self.b1 ** self.t)
        v_hat_scale = 1.0 / (1 - self.b2 ** self.t)
        self.P.flat -= (self.lr * m_hat_scale) * self.m / (np.sqrt(self.v * v_hat_scale) + self.eps)


def linear_schedule(lr, lr_final, progress):
    """The one learning-rate schedule of every model (world models and PPO): linear from lr
    at progress 0 to lr_final at progress 1."""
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
    """The epoch loop of the WM's two stages and the planning heads: one Adam step per (progress in the
    epoch, loss, samples) that steps(epoch) yields with P.grad filled; after each epoch, evaluate()'s
    figures go to hist["val_" + name]."""
    opt = Adam(P, lr=train.lr)
    step, best, t0 = 0, (np.inf, None), time.perf_counter()
    for epoch in range(train.epochs):
        total, count = 0.0, 0
        for progress, loss, n in steps(epoch):
            check_finite(loss, f"{run_name}: {what} loss", step)
            if train.max_grad_norm > 0:
                clip_grad_norm(P, train.max_grad_norm)
            opt.lr = train.lr_at((epoch + progress) / train.epochs)
            opt.step()
            total, count, step = total + loss * n, count + n, step + 1
        val = evaluate()
        check_finite(val["loss"], f"{run_name}: {what} validation loss", step)
        best = min(best, (val["loss"], P.flat.copy()), key=lambda b: b[0])
        hist["train_loss"].append(total / count)
        for key in hist:
            if key.startswith("val_"):
                hist[key].append(val[key[len("val_"):]])
        if verbose:
            trivial = {k: v for k, v in hist.items() if k.startswith("trivial")}
            figs = {"train": total / count, **val, **trivial}
            eta = (time.perf_counter() - t0) / (epoch + 1) * (train.epochs - epoch - 1)
            print(f"[{run_name}] {what} epoch {epoch + 1}/{train.epochs}  "
                  + "  ".join(f"{k} {v:.4g}" for k, v in figs.items()) + f"  (ETA {eta:.1f}s)", flush=True)
    if train.keep_best:
        P.flat[...] = best[1]


def keep_freed_memory():
    """Make glibc malloc keep freed memory for reuse: freeing one large mmap'ed block raises its dynamic
    mmap threshold (and the heap's trim threshold to twice that), so a training step's and a planning
    step's few-MB arrays come from the heap, not fresh pages."""
    block = np.ones(3_900_000)     # 31 MB: just below glibc's 32 MB cap for the dynamic threshold
    del block


# --- Saving and loading, refusing anything that does not match ---

def _checksum(P):
    return hashlib.sha256(np.ascontiguousarray(P.flat).tobytes()).hexdigest()


def save_params(path, P, kind, config):
    """Write P to an .npz with a header (format version, kind, config, shapes, checksum); atomic."""
    meta = {"format_version": FORMAT_VERSION, "kind": kind, "config": config,
            "dtype": P.dtype.str, "shapes": [[k, list(v)] for k, v in P.shapes.items()],  # a list keeps order
            "sha256": _checksum(P)}
    header = np.array(json.dumps(meta, sort_keys=True))
    write_atomic(path, lambda f: np.savez(f, __meta__=header, flat=P.flat), binary=True)


def load_params(path, kind, config):
    """Read a file of save_params; a ValueError if it is unreadable, corrupted, or of another format
    version, kind or config (an older file is refused with its reason, not migrated)."""
    meta, P = read_params(path)
    _check(meta.get("kind") == kind, path, f"holds a {meta.get('kind')!r} model, expected {kind!r}")
    want, got = json.loads(json.dumps(config, sort_keys=True)), meta.get("config")
    _check(got == want, path, f"config {got} does not match the expected {want}")
    return P


def read_params(path):
    """(header, Params) of a file of save_params, whatever model it holds; a ValueError if it is
    unreadable, of another format version, or corrupted (its checksum)."""
    try:
        with np.load(os.fspath(path), allow_pickle=False) as f:
            meta = json.loads(str(f["__meta__"]))
            flat = f["flat"]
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
    """PPO's feature-extractor protocol (see ppo.py) for features of the current observation
    only: f = fn(obs), fn (B, obs_dim) -> (B, dim), batched; reset() and observe() do nothing."""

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


# --- Gradient check ---

def grad_check(f, P, h=1e-6, max_per_array=None, rng=None):
    """Analytic gradients against central finite differences (float64); f(P) -> (loss, {name: grad}).
    Every entry is perturbed (or a random `max_per_array` per array). -> {name: relative error}, the
    error |g_analytic - g_numeric| / (|g_analytic| + |g_numeric|) over the entries checked (0 if both 0)."""
    _check(P.dtype == np.float64, "P", f"grad_check needs float64 parameters, got {P.dtype}")
    rng = np.random.default_rng(0) if rng is None else rng
    _, grads = f(P)
    analytic = {k: np.array(v, dtype=np.float64, copy=True) for k, v in grads.items()}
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


# === SMAWM, the structured multi-agent world model ===
#   o_t (10, B) --encoder--> s_t (K*D, B)          one D-vector per agent slot
#   ("markov": x_t = [o_t, o_t - o_{t-1}, code(a_{t-1})] (20 + K*A, B) --encoder--> s_t; dec still gives o_t)
#   e_ij      = f_edge([s_i, s_j])                  every ordered pair i != j
#   delta_s_j = f_node([s_j, a_j, sum_{i != j} e_ij])
#   s_{t+1}   = s_t + delta_s_t
#   loss      = MSE(o_t, dec(s_t)) + MSE(o_{t+1}, dec(s_{t+1}))
# or, trained on k steps (TrainConfig.rollout_steps), open loop from s_t with the recorded actions:
#   loss      = MSE(o_t, dec(s_t)) + (1/k) sum_{j=1..k} MSE(o_{t+j}, dec(s_{t+j}))
# The transition sees s as nodes (D, K, B) and the edges as (., P, B), P = K(K-1) ordered pairs sorted by
# receiver, so the K-1 edges into node j are adjacent and the message sum is a reshape + sum.

N_ACTIONS = 5                  # MPE's discrete actions: none, left, right, down, up
LEARNER_COLS = slice(8, 18)    # agent_0's 10 values in a dataset's 28-value joint observation
ACTION_ENCODINGS = ("index", "onehot")
STATE_INPUTS = ("frame", "markov")

# one step of the k-step loss: the transition that made s_{t+j}, its decoder pass and d loss / d dec(s_{t+j})
StepCache = namedtuple("StepCache", "tr dec_next d_o_next_hat")


@dataclass(frozen=True)
class SMAWMConfig:
    """SMAWM's architecture; the defaults are the paper's 1590-parameter model. hidden: encoder and
    decoder; gnn_hidden: f_edge and f_node. action_encoding "index" feeds each agent's action id as ONE
    number, (a - 2) / 2 in -1..1 like the observations; "onehot" feeds 5. state_input: what the encoder
    reads, "frame" o_t alone or "markov" x_t = [o_t, o_t - o_{t-1}, code(a_{t-1})] (see markov_inputs)."""
    latent_dim: int = 5            # D, per agent slot
    hidden: tuple = (10, 10)
    gnn_hidden: tuple = (10, 10)
    message_dim: int = 10          # size of an edge message e_ij
    action_encoding: str = "index"
    n_agents: int = 3              # K: adversary_0, agent_0, agent_1 (world order)
    obs_dim: int = 10              # the learner's observation
    n_actions: int = N_ACTIONS
    state_input: str = "frame"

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
        _check(self.action_encoding in ACTION_ENCODINGS, "SMAWMConfig.action_encoding",
               f"must be one of {ACTION_ENCODINGS}, got {self.action_encoding!r}")
        _check(self.state_input in STATE_INPUTS, "SMAWMConfig.state_input",
               f"must be one of {STATE_INPUTS}, got {self.state_input!r}")

    @property
    def action_dim(self):
        """A: what one agent's action takes in f_node's input."""
        return 1 if self.action_encoding == "index" else self.n_actions

    @property
    def input_dim(self):
        """The encoder's input: obs_dim ("frame"), or 2 obs_dim + K A ("markov")."""
        if self.state_input == "frame":
            return self.obs_dim
        return 2 * self.obs_dim + self.n_agents * self.action_dim


# The three sizes the paper studies (Fig. 4), by parameter count; our reading of 1850: the extra layer
# goes into encoder and decoder.
PAPER_CONFIGS = {1590: SMAWMConfig(), 1850: SMAWMConfig(hidden=(10, 10, 10)),
                 2110: SMAWMConfig(latent_dim=10)}


def action_code(a, encoding, n_actions, dtype):
    """Action ids (...) -> (..., A): "index", the id scaled from 0..4 to -1..1; "onehot". Also the WM's."""
    if encoding == "index":
        centre = (n_actions - 1) / 2
        return ((a.astype(dtype) - centre) / centre)[..., None]
    return np.eye(n_actions, dtype=dtype)[a]


def action_ids(code, encoding, n_actions):
    """The inverse of action_code: (..., A) -> action ids (...). Exact for both codes."""
    if encoding == "index":
        centre = (n_actions - 1) / 2
        return np.rint(code[..., 0] * centre + centre).astype(np.int64)
    return code.argmax(-1)


def encode_actions(actions, cfg, dtype):
    """Joint actions (B, K) ints -> (A, K, B): the transition's action input a_j per node."""
    code = action_code(actions, cfg.action_encoding, cfg.n_actions, dtype)     # (B, K, A)
    return code.transpose(2, 1, 0)


def markov_inputs(obs, actions, cfg, dtype):
    """Episode-major o_t (E, T, obs_dim) and joint a_t (E, T, K) ids -> the "markov" encoder input
    x_t = [o_t, o_t - o_{t-1}, code(a_{t-1})] (E, T, 2 obs_dim + K A); the first step has o_{-1} = o_0
    (difference 0) and a_{-1} = 0 ("none") for every agent."""
    obs = np.asarray(obs, dtype=dtype)
    E, T, K = actions.shape
    prev_obs = np.concatenate([obs[:, :1], obs[:, :-1]], axis=1)                     # o_{t-1} (E, T, d)
    prev_actions = np.concatenate([np.zeros((E, 1, K), np.int64), actions[:, :-1]], axis=1)   # a_{t-1}
    code = action_code(prev_actions, cfg.action_encoding, cfg.n_actions, dtype)      # (E, T, K, A)
    return np.concatenate([obs, obs - prev_obs, code.reshape(E, T, -1)], axis=-1)   # (E, T, 2d + K A)


def window_columns(obs, actions, next_obs, cfg, dtype):
    """Windows of k steps, batch-first -> the columns of the k-step loss. obs: the encoder's input at
    the window's start, (B, cfg.input_dim); actions (B, k, K) ints, next_obs (B, k, obs_dim)
    -> obs (input_dim, B), actions encoded (k, A, K, B), next_obs (k, obs_dim, B)"""
    code = action_code(actions, cfg.action_encoding, cfg.n_actions, dtype)     # (B, k, K, A)
    return (np.ascontiguousarray(obs.T, dtype=dtype), np.ascontiguousarray(code.transpose(1, 3, 2, 0)),
            np.ascontiguousarray(next_obs.transpose(1, 2, 0), dtype=dtype))


def _input_note(cfg):
    """What describe() adds for a model whose encoder reads more than o_t."""
    return "" if cfg.state_input == "frame" else f", input {cfg.state_input} ({cfg.input_dim})"


def _check_obs(x, name, obs_dim, dtype, batch=None):
    x = np.asarray(x)
    _check(x.ndim == 2 and x.shape[1] == obs_dim and batch in (None, x.shape[0]), name,
           f"expected shape ({'B' if batch is None else batch}, {obs_dim}), got {x.shape}")
    _check(np.issubdtype(x.dtype, np.number) and not np.issubdtype(x.dtype, np.complexfloating), name,
           f"expected real numbers, got dtype {x.dtype}")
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
    """SMAWM's encoder and decoder alone (an SMAWMConfig's transition fields unused), trained on
    s_t = enc(o_t) (K*D, B), loss = MSE(o_t, dec(s_t)): the control that shows what the transition and the
    prediction term add. SMAWM is this class plus the transition; the same seed gives the same encoder."""
    KIND = "smawm_ae"             # written into saved parameter files
    OBJECTIVE = "recon"           # recorded as history["objective"] by fit()
    MULTI_STEP = False            # no transition: fit() refuses TrainConfig.rollout_steps > 1

    def __init__(self, cfg=SMAWMConfig(), seed=0, dtype=np.float32):
        _check(isinstance(cfg, SMAWMConfig), "cfg", f"expected an SMAWMConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.nets = self._networks(cfg)
        self.enc, self.dec = self.nets["encoder"], self.nets["decoder"]
        self.P = Params(merge_shapes(*(net.shapes() for net in self.nets.values())), dtype)
        rng = np.random.default_rng(seed)
        for net in self.nets.values():              # in this order: the init is part of the model
            net.init(self.P, rng)

    @staticmethod
    def _networks(cfg):
        KD = cfg.n_agents * cfg.latent_dim
        return {"encoder": MLP("enc", (cfg.input_dim, *cfg.hidden, KD)),     # o_t (or x_t) -> s_t
                "decoder": MLP("dec", (KD, *cfg.hidden, cfg.obs_dim))}       # s -> o_hat

    def param_breakdown(self):
        """{network: parameters, ..., "total": their sum}; default encoder 425 + decoder 420 = 845"""
        counts = {name: net.n_params() for name, net in self.nets.items()}
        counts["total"] = sum(counts.values())
        assert counts["total"] == self.P.flat.size
        return counts

    def describe(self):
        return f"{self._describe_parts()} = {self.param_breakdown()['total']} parameters"

    def _describe_parts(self):
        c, cfg = self.param_breakdown(), self.cfg
        return (f"Autoencoder (K={cfg.n_agents}, latent {cfg.latent_dim}, hidden {cfg.hidden}"
                f"{_input_note(cfg)}; no transition): encoder {c['encoder']} + decoder {c['decoder']}")

    def _forward(self, obs, a=None, next_obs=None):
        """MSE(o_t, dec(enc(x_t))) on checked columns obs = x_t (input_dim, B), whose first obs_dim rows
        are o_t; a and next_obs are not used. -> (reconstruction term, prediction term = 0.0, cache)"""
        s, c_enc = self.enc.forward(self.P, obs)                     # (K*D, B)
        o_hat, c_dec = self.dec.forward(self.P, s)                   # (obs_dim, B)
        recon, d_o_hat = mse_loss(o_hat, obs[:self.cfg.obs_dim])
        return recon, 0.0, {"enc": c_enc, "dec": c_dec, "d_o_hat": d_o_hat}

    def _backward(self, cache):
        ds = self.dec.backward(self.P, cache["d_o_hat"], cache["dec"])   # (K*D, B)
        self.enc.backward(self.P, ds, cache["enc"])

    def _loss(self, obs, a=None, next_obs=None):
        """Forward and backward on checked columns; P.grad is overwritten. -> (loss, recon, pred)"""
        self.P.zero_grad()
        recon, pred, cache = self._forward(obs, a, next_obs)
        self._backward(cache)
        return recon + pred, recon, pred

    def loss(self, obs, prev_obs=None, prev_actions=None):
        """obs (B, obs_dim) -> (MSE(o_t, dec(enc(o_t))), P.grad). Forward AND backward."""
        total, recon, _ = self._loss(self._encoder_input(obs, prev_obs, prev_actions).T)
        self.terms = {"recon": recon}
        return total, self.P.grad

    def _encoder_input(self, obs, prev_obs=None, prev_actions=None, name="obs"):
        """The checked encoder input (B, input_dim): o_t itself ("frame"), or x_t of markov_inputs from
        o_t, o_{t-1} (B, obs_dim) and a_{t-1} (B, K), None meaning the first step of an episode."""
        cfg, dtype = self.cfg, self.P.dtype
        obs = _check_obs(obs, name, cfg.obs_dim, dtype)
        if cfg.state_input == "frame":
            _check(prev_obs is None and prev_actions is None, "prev_obs, prev_actions",
                   "a 'frame' model reads o_t alone (SMAWMConfig.state_input='markov' reads the history)")
            return obs
        _check((prev_obs is None) == (prev_actions is None), "prev_obs, prev_actions",
               "give both, or neither for the first step of an episode")
        if prev_obs is None:         # a one-step episode: o_{-1} = o_0, a_{-1} = "none"
            none = np.zeros((len(obs), 1, cfg.n_agents), np.int64)             # (B, 1, K)
            return markov_inputs(obs[:, None], none, cfg, dtype)[:, 0]
        prev_obs = _check_obs(prev_obs, "prev_obs", cfg.obs_dim, dtype, batch=len(obs))
        prev_actions = _check_actions(prev_actions, "prev_actions", (len(obs), cfg.n_agents), cfg.n_actions)
        pair = np.stack([prev_obs, obs], axis=1)                     # a two-step episode (B, 2, obs_dim)
        acts = np.stack([prev_actions, prev_actions], axis=1)        # (B, 2, K): its step 1 reads a_{t-1}
        return markov_inputs(pair, acts, cfg, dtype)[:, 1]

    def encode(self, obs, prev_obs=None, prev_actions=None):
        """obs (B, obs_dim) -> s (B, K*D): the agent-factored state, the agent's features. A "markov"
        model also reads prev_obs o_{t-1} (B, obs_dim) and prev_actions a_{t-1} (B, K); None: a first step."""
        obs = self._encoder_input(obs, prev_obs, prev_actions)
        return self.enc.forward(self.P, obs.T)[0].T

    def _check_state(self, s):
        s, KD = np.asarray(s), self.cfg.n_agents * self.cfg.latent_dim
        _check(s.ndim == 2 and s.shape[1] == KD, "s", f"expected shape (B, {KD}), got {s.shape}")
        return s.astype(self.P.dtype, copy=False)

    def decode(self, s):
        """s (B, K*D) -> predicted observation (B, obs_dim)"""
        return self.dec.forward(self.P, self._check_state(s).T)[0].T

    def _check_predict(self, obs0, actions):
        """obs0 (B, obs_dim), joint actions (B, k, K) ids."""
        obs0, K = _check_obs(obs0, "obs0", self.cfg.obs_dim, self.P.dtype), self.cfg.n_agents
        actions = np.asarray(actions)
        _check(actions.ndim == 3, "actions", f"expected shape (B, k, {K}), got {actions.shape}")
        return obs0, _check_actions(actions, "actions", (len(obs0), actions.shape[1], K), self.cfg.n_actions)

    def predict(self, obs0, actions, prev_obs=None, prev_actions=None):
        """Without a transition, every later observation is predicted as dec(enc(o_0)) ("nothing moves");
        the actions are checked, then ignored. obs0 (B, obs_dim), actions (B, k, K) -> (B, k, obs_dim)"""
        obs0, actions = self._check_predict(obs0, actions)
        o_hat = self.decode(self.encode(obs0, prev_obs, prev_actions))   # (B, obs_dim)
        return np.repeat(o_hat[:, None], actions.shape[1], axis=1)   # (B, k, obs_dim)

    def feature_extractor(self):
        """The frozen encoder as PPO's feature extractor: f = s_t."""
        _check(self.cfg.state_input == "frame", "state_input", "PPO's features read one frame (o_t alone)")
        return StatelessFeatures(self.encode, self.cfg.n_agents * self.cfg.latent_dim)

    def save(self, path):
        save_params(path, self.P, self.KIND, asdict(self.cfg))

    @classmethod
    def load(cls, path, cfg=SMAWMConfig()):
        """A model from a file written by save(); refuses another kind, config or shapes."""
        P = load_params(path, cls.KIND, asdict(cfg))
        model = cls(cfg, dtype=P.dtype)
        _check(list(P.shapes.items()) == list(model.P.shapes.items()), path,      # names, shapes AND order
               f"parameter shapes {P.shapes} do not match the model's {model.P.shapes}")
        model.P.flat[...] = P.flat
        return model


class SMAWM(Autoencoder):
    """The world model: the autoencoder plus the GNN transition, trained on both terms. Default
    param_breakdown(): encoder 425, edge 370, node 375, decoder 420, total 1590. float64 for grad checks."""
    KIND = "smawm"
    OBJECTIVE = "joint"
    MULTI_STEP = True             # trains with the k-step loss of TrainConfig.rollout_steps

    def __init__(self, cfg=SMAWMConfig(), seed=0, dtype=np.float32):
        super().__init__(cfg, seed, dtype)
        self.edge, self.node = self.nets["edge"], self.nets["node"]
        # pair p is the edge sender[p] -> receiver[p]: every ordered pair i != j once, sorted by receiver
        K = cfg.n_agents
        self.receiver = np.repeat(np.arange(K), K - 1)                          # (P,)
        self.sender = np.array([i for j in range(K) for i in range(K) if i != j])  # (P,)

    @staticmethod
    def _networks(cfg):
        D, M, ae = cfg.latent_dim, cfg.message_dim, Autoencoder._networks(cfg)
        return {"encoder": ae["encoder"], "edge": MLP("edge", (2 * D, *cfg.gnn_hidden, M)),
                "node": MLP("node", (D + cfg.action_dim + M, *cfg.gnn_hidden, D)), "decoder": ae["decoder"]}

    def _describe_parts(self):
        c, cfg = self.param_breakdown(), self.cfg
        return (f"SMAWM (K={cfg.n_agents}, latent {cfg.latent_dim}, hidden {cfg.hidden}, "
                f"gnn {cfg.gnn_hidden}, actions {cfg.action_encoding}{_input_note(cfg)}): "
                f"encoder {c['encoder']} + edge {c['edge']} + node {c['node']} + decoder {c['decoder']}")

    def _nodes(self, s):
        """(K*D, B) -> nodes (D, K, B), a view (when s is contiguous): nodes[:, k] is agent k's s_k."""
        return s.reshape(self.cfg.n_agents, self.cfg.latent_dim, -1).transpose(1, 0, 2)

    @staticmethod
    def _flat(nodes):
        """nodes (D, K, B) -> (K*D, B), the inverse of _nodes."""
        D, K, B = nodes.shape
        return nodes.transpose(1, 0, 2).reshape(K * D, B)

    def _transition_forward(self, s, a):
        """s (D, K, B), a (A, K, B) -> delta_s (D, K, B), cache"""
        D, K, B = s.shape
        x_edge = np.concatenate([s[:, self.sender], s[:, self.receiver]])    # (2D, P, B) [s_i; s_j]
        e, c_edge = self.edge.forward(self.P, x_edge.reshape(2 * D, -1))     # (M, P*B) e_ij
        messages = e.reshape(len(e), K, K - 1, B).sum(axis=2)                 # (M, K, B) sum_{i != j} e_ij
        x_node = np.concatenate([s, a, messages])                            # (D + A + M, K, B)
        delta_s, c_node = self.node.forward(self.P, x_node.reshape(len(x_node), -1))   # (D, K*B)
        return delta_s.reshape(D, K, B), {"edge": c_edge, "node": c_node}

    def _transition_backward(self, d_delta_s, cache):
        """d_delta_s (D, K, B) -> ds (D, K, B); parameter gradients added into P.grad."""
        D, K, B = d_delta_s.shape
        dx_node = self.node.backward(self.P, d_delta_s.reshape(D, -1), cache["node"]).reshape(-1, K, B)
        d_messages = dx_node[D + self.cfg.action_dim:]                       # (M, K, B)
        d_e = np.repeat(d_messages, K - 1, axis=1)                           # (M, P, B): every edge into j
        dx_edge = self.edge.backward(self.P, d_e.reshape(len(d_e), -1), cache["edge"]).reshape(2 * D, -1, B)
        ds = dx_node[:D] + dx_edge[D:].reshape(D, K, K - 1, B).sum(axis=2)    # as s_j, the receiver
        for p, i in enumerate(self.sender):                                  # as s_i, the sender
            ds[:, i] += dx_edge[:D, p]
        return ds

    def _step(self, s, a):
        """s_{t+1} = s_t + delta_s_t.   s (K*D, B), a (A, K, B) -> (K*D, B), transition cache"""
        delta_s, cache = self._transition_forward(self._nodes(s), a)
        return s + self._flat(delta_s), cache

    def _forward(self, obs, a, next_obs):
        """The joint loss on checked columns obs = x_t (input_dim, B), o_t its first obs_dim rows, and
        one step, a (A, K, B) and next_obs (obs_dim, B), or a window of k steps, a (k, A, K, B) and
        next_obs (k, obs_dim, B): encode once, s_{t+j} = s_{t+j-1} + T(s_{t+j-1}, a_{t+j-1}) open loop,
        loss = MSE(o_t, dec(s_t)) + (1/k) sum_j MSE(o_{t+j}, dec(s_{t+j})); one step is the window k = 1.
        -> recon, pred, cache"""
        if a.ndim == 3:
            a, next_obs = a[None], next_obs[None]                    # (1, A, K, B), (1, obs_dim, B)
        k = len(a)
        s, c_enc = self.enc.forward(self.P, obs)                     # s_t (K*D, B)
        o_hat, c_dec = self.dec.forward(self.P, s)                   # (obs_dim, B)
        recon, d_o_hat = mse_loss(o_hat, obs[:self.cfg.obs_dim])     # MSE(o_t, dec(s_t))
        cache = {"s": s, "enc": c_enc, "dec": c_dec, "d_o_hat": d_o_hat, "steps": []}
        pred, s_next = 0.0, s
        for j in range(k):                                           # open loop: the recorded a_{t+j}
            s_next, c_tr = self._step(s_next, a[j])                  # s_{t+j+1} (K*D, B)
            o_next_hat, c_dec_next = self.dec.forward(self.P, s_next)            # (obs_dim, B)
            mse, d_o_next_hat = mse_loss(o_next_hat, next_obs[j])    # MSE(o_{t+j+1}, dec(s_{t+j+1}))
            pred += mse / k
            cache["steps"].append(StepCache(c_tr, c_dec_next, d_o_next_hat / k))
        return recon, pred, cache

    def _backward(self, cache, extra_ds=None):
        """Back through time: add the loss's gradient into P.grad; extra_ds (K*D, B): one on s_t from a
        further head."""
        ds_later = None                  # d loss / d s_{t+j} through the later states (K*D, B)
        for c in reversed(cache["steps"]):                           # j = k, .., 1
            ds_next = self.dec.backward(self.P, c.d_o_next_hat, c.dec_next)      # via dec(s_{t+j})
            if ds_later is not None:
                ds_next += ds_later                                  # the whole d loss / d s_{t+j}
            # s_{t+j} = s_{t+j-1} + T(s_{t+j-1}, a_{t+j-1}): to s_{t+j-1} directly and through T
            ds_later = ds_next + self._flat(self._transition_backward(self._nodes(ds_next), c.tr))
        ds = self.dec.backward(self.P, cache["d_o_hat"], cache["dec"])           # (K*D, B)
        ds += ds_later                   # s_t reaches the loss decoded and through s_{t+1}
        if extra_ds is not None:
            ds += extra_ds
        self.enc.backward(self.P, ds, cache["enc"])

    def _check_batch(self, obs, actions, next_obs=None, prev_obs=None, prev_actions=None):
        cfg = self.cfg
        obs = self._encoder_input(obs, prev_obs, prev_actions)
        actions = _check_actions(actions, "actions", (len(obs), cfg.n_agents), cfg.n_actions)
        if next_obs is not None:
            next_obs = _check_obs(next_obs, "next_obs", cfg.obs_dim, self.P.dtype, batch=len(obs)).T
        return obs.T, encode_actions(actions, cfg, self.P.dtype), next_obs      # columns

    def loss(self, obs, actions, next_obs, prev_obs=None, prev_actions=None):
        """obs (B, obs_dim), actions (B, K) ints, next_obs (B, obs_dim) -> (loss, P.grad); prev_*: as encode.
        Forward AND backward: P.grad holds the gradient afterwards; `self.terms` the two parts."""
        total, recon, pred = self._loss(*self._check_batch(obs, actions, next_obs, prev_obs, prev_actions))
        self.terms = {"recon": recon, "pred": pred}
        return total, self.P.grad

    def rollout_loss(self, obs, actions, next_obs, prev_obs=None, prev_actions=None):
        """The k-step open-loop loss (see _forward): obs (B, obs_dim) o_t, actions (B, k, K) ints a_t ..
        a_{t+k-1}, next_obs (B, k, obs_dim) o_{t+1} .. o_{t+k} -> (loss, P.grad); `self.terms` the parts.
        prev_obs, prev_actions: o_{t-1}, a_{t-1} as in encode."""
        obs, actions = self._check_predict(obs, actions)
        obs = self._encoder_input(obs, prev_obs, prev_actions)      # x_t (B, input_dim)
        B, k, _ = actions.shape
        _check(k >= 1, "actions", f"expected at least one step, got shape {actions.shape}")
        next_obs = np.asarray(next_obs)
        _check(next_obs.shape == (B, k, self.cfg.obs_dim), "next_obs",
               f"expected shape ({B}, {k}, {self.cfg.obs_dim}), got {next_obs.shape}")
        next_obs = _check_obs(next_obs.reshape(B * k, -1), "next_obs", self.cfg.obs_dim, self.P.dtype)
        total, recon, pred = self._loss(*window_columns(obs, actions, next_obs.reshape(B, k, -1), self.cfg,
                                                        self.P.dtype))
        self.terms = {"recon": recon, "pred": pred}
        return total, self.P.grad

    def transition(self, s, actions):
        """s (B, K*D), actions (B, K) ints -> s_{t+1} = s + delta_s, (B, K*D)"""
        s = self._check_state(s)
        actions = _check_actions(actions, "actions", (len(s), self.cfg.n_agents), self.cfg.n_actions)
        return self._step(s.T, encode_actions(actions, self.cfg, self.P.dtype))[0].T

    def predict(self, obs0, actions, prev_obs=None, prev_actions=None):
        """Open-loop rollout: encode o_0 once, step with each joint action, decode every step.
        obs0 (B, obs_dim), actions (B, k, K) -> (B, k, obs_dim); prev_obs, prev_actions: as in encode."""
        obs0, actions = self._check_predict(obs0, actions)
        B, k = actions.shape[:2]
        x = self._encoder_input(obs0, prev_obs, prev_actions, "obs0")    # (B, input_dim)
        s = self.enc.forward(self.P, x.T)[0]                         # (K*D, B)
        o_hat = np.empty((B, k, self.cfg.obs_dim), self.P.dtype)
        for t in range(k):
            s, _ = self._step(s, encode_actions(actions[:, t], self.cfg, self.P.dtype))
            o_hat[:, t] = self.dec.forward(self.P, s)[0].T
        return o_hat


# --- Losses of categoricals ---

def log_softmax(logits):
    """logits (C, ...) -> log-probabilities over axis 0; the shift by the max makes exp safe."""
    z = logits - logits.max(axis=0)
    return z - np.log(np.exp(z).sum(axis=0))


# --- Training ---

@dataclass(frozen=True)
class TrainConfig:
    """How one SMAWM (or Autoencoder) is trained: minibatch Adam in float32 for a FIXED number of epochs,
    keeping the epoch of lowest validation loss; the validation split is by episode. rollout_steps k > 1
    trains SMAWM on windows of k transitions with the k-step open-loop loss (see SMAWM._forward)."""
    epochs: int = 7
    batch_size: int = 256
    lr: float = 3e-3
    lr_final: float = 3e-4         # lr falls linearly from lr to lr_final over training (lr_at)
    val_fraction: float = 0.1      # of the episodes
    seed: int = 0                  # the split, the batch order, the init (unless model_seed)
    max_grad_norm: float = 0.0     # global gradient-norm clipping; 0 = off
    keep_best: bool = True         # restore the best-validation epoch at the end
    rollout_steps: int = 1         # k: train on k-step open-loop rollouts (SMAWM only); 1 = one step

    def __post_init__(self):
        for name in ("epochs", "batch_size", "rollout_steps"):
            v = getattr(self, name)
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
    """A dataset dict of envs.make_dataset, or a tuple (obs, actions, next_obs) -> the learner's obs (a
    28-value joint observation cut to LEARNER_COLS), the joint actions and next obs, leading axes kept."""
    if isinstance(data, dict):
        missing = [k for k in ("obs", "actions", "next_obs") if k not in data]
        _check(not missing, "data", f"the dataset dict lacks {missing}")
        data = data["obs"], data["actions"], data["next_obs"]
    _check(isinstance(data, (tuple, list)) and len(data) == 3, "data", "expected a dataset dict (obs, "
           f"actions, next_obs) or a tuple (obs, actions, next_obs), got {type(data).__name__}")
    obs, actions, next_obs = (np.asarray(x) for x in data)
    if obs.shape[-1] == 28 and obs_dim == 10:
        obs, next_obs = obs[..., LEARNER_COLS], next_obs[..., LEARNER_COLS]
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
    """-> (train episode ids, validation episode ids), a random split of whole episodes."""
    n_val = int(round(val_fraction * n_episodes))
    if val_fraction > 0:
        n_val = max(n_val, 1)
        _check(n_val < n_episodes, "val_fraction",
               f"{val_fraction} leaves no training episodes out of {n_episodes}")
    perm = rng.permutation(n_episodes)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


class _Batches:
    """Transitions as the models take them: obs (obs_dim, N), the actions encoded (A, K, N), next_obs."""

    def __init__(self, obs, actions, next_obs, cfg, dtype):
        self.n = len(obs)
        self.obs_cols = np.ascontiguousarray(obs.T, dtype=dtype)                      # (obs_dim, N)
        self.next_cols = np.ascontiguousarray(next_obs.T, dtype=dtype)                # (obs_dim, N)
        self.a_cols = np.ascontiguousarray(encode_actions(actions, cfg, dtype))      # (A, K, N)

    def get(self, idx):
        """-> obs (obs_dim, b), a (A, K, b), next_obs (obs_dim, b)"""
        return self.obs_cols[:, idx], self.a_cols[:, :, idx], self.next_cols[:, idx]


class _Windows(_Batches):
    """Windows of k transitions of one episode, as the k-step loss takes them: obs o_t (obs_dim, N), the
    joint actions a_t .. a_{t+k-1} encoded (k, A, K, N), next_obs o_{t+1} .. o_{t+k} (k, obs_dim, N)."""

    def __init__(self, obs, actions, next_obs, cfg, dtype):
        """obs (N, obs_dim), actions (N, k, K), next_obs (N, k, obs_dim)"""
        self.n = len(obs)
        self.obs_cols, self.a_cols, self.next_cols = window_columns(obs, actions, next_obs, cfg, dtype)

    def get(self, idx):
        """-> obs (obs_dim, b), a (k, A, K, b), next_obs (k, obs_dim, b)"""
        return self.obs_cols[:, idx], self.a_cols[..., idx], self.next_cols[..., idx]


def evaluate(model, batches, chunk=8192):
    """Mean loss terms over a _Batches set (forward only). -> (total, recon, pred)"""
    recon = pred = 0.0
    for start in range(0, batches.n, chunk):
        obs, a, next_obs = batches.get(slice(start, start + chunk))
        r, p, _ = model._forward(obs, a, next_obs)
        recon += r * obs.shape[1]
        pred += p * obs.shape[1]
    recon, pred = recon / batches.n, pred / batches.n
    return recon + pred, recon, pred


def _model_seed(tcfg, model_seed):
    _check(isinstance(tcfg, TrainConfig), "tcfg", f"expected a TrainConfig, got {type(tcfg).__name__}")
    return tcfg.seed if model_seed is None else model_seed


def train_smawm(data, cfg=SMAWMConfig(), tcfg=TrainConfig(), verbose=True, run_name="smawm", model_seed=None):
    """Train one SMAWM (see fit), initialized with model_seed (default tcfg.seed). -> (model, history)"""
    return fit(SMAWM(cfg, seed=_model_seed(tcfg, model_seed)), data, tcfg, verbose, run_name)


def train_autoencoder(data, cfg=SMAWMConfig(), tcfg=TrainConfig(), verbose=True, run_name="ae",
                      model_seed=None):
    """Train the Autoencoder control exactly as train_smawm trains SMAWM; its train_pred and val_pred are
    0 and val_loss = val_recon. -> (model, history)"""
    return fit(Autoencoder(cfg, seed=_model_seed(tcfg, model_seed)), data, tcfg, verbose, run_name)


def episode_windows(obs, actions, next_obs, k):
    """Episode-major (E, T, .) arrays -> the windows of k steps that start at t = 0, k, 2k, .. (n = T // k
    per episode): obs o_t (E*n, d), actions (E*n, k, K), next_obs o_{t+1} .. o_{t+k} (E*n, k, d)"""
    E, T = obs.shape[:2]
    n = T // k
    # the windows do not overlap: an epoch steps through each transition once, as with k = 1
    return (obs[:, :n * k:k].reshape(E * n, -1), actions[:, :n * k].reshape(E * n, k, -1),
            next_obs[:, :n * k].reshape(E * n, k, -1))


def split_batches(cfg, data, val_fraction, rng, rollout_steps=1):
    """A dataset of episode-major (E, T, .) arrays, checked and split into training and validation
    EPISODES. -> (train, val or None): _Batches of transitions, or _Windows of rollout_steps > 1; their
    obs are the encoder's input, o_t or ("markov") x_t of markov_inputs."""
    obs, actions, next_obs = dataset_arrays(data, cfg.obs_dim)
    _check(obs.ndim == 3, "data", f"expected episode-major arrays (E, T, .) to split, got obs {obs.shape}")
    E, T = obs.shape[:2]
    _check_obs(obs.reshape(-1, cfg.obs_dim), "data obs", cfg.obs_dim, np.float32)
    _check_obs(next_obs.reshape(-1, cfg.obs_dim), "data next_obs", cfg.obs_dim, np.float32)
    _check_actions(actions, "data actions", (E, T, cfg.n_agents), cfg.n_actions)
    k = rollout_steps
    _check(k <= T, "TrainConfig.rollout_steps", f"{k} steps are longer than an episode ({T} steps)")
    train_ep, val_ep = split_episodes(E, val_fraction, rng)
    if cfg.state_input == "markov":
        obs = markov_inputs(obs, actions, cfg, np.float32)          # x_t (E, T, input_dim)
    flat = lambda x, ep: x[ep].reshape(len(ep) * T, -1)
    batches = lambda ep: _Batches(*(flat(x, ep) for x in (obs, actions, next_obs)), cfg, np.float32)
    if k > 1:
        windows = lambda ep: episode_windows(obs[ep], actions[ep], next_obs[ep], k)
        batches = lambda ep: _Windows(*windows(ep), cfg, np.float32)
    return batches(train_ep), (batches(val_ep) if len(val_ep) else None)


def train_epoch(model, train, opt, n_steps, tcfg, rng, step, run_name):
    """One pass over the shuffled training set, one Adam step per minibatch at the learning rate
    tcfg.lr_at(step / n_steps). -> (mean (loss, recon, pred) over the epoch, step)"""
    what = type(model).__name__
    sums = np.zeros(3)
    perm = rng.permutation(train.n)
    for start in range(0, train.n, tcfg.batch_size):
        o, a, o2 = train.get(perm[start:start + tcfg.batch_size])
        opt.lr = tcfg.lr_at(step / n_steps)
        total, recon, pred = model._loss(o, a, o2)
        check_finite(total, f"{run_name}: {what} loss", step)
        if tcfg.max_grad_norm > 0:
            clip_grad_norm(model.P, tcfg.max_grad_norm)
        opt.step()
        b = o.shape[1]
        sums += (b * total, b * recon, b * pred)
        step += 1
    check_finite(model.P.flat, f"{run_name}: {what} parameters", step)
    return sums / train.n, step


def fit(model, data, tcfg=TrainConfig(), verbose=True, run_name="smawm"):
    """Train a fresh SMAWM or Autoencoder in place on a dataset (see split_batches),
    keeping the best-validation epoch if tcfg.keep_best. -> (model, history): per epoch train_loss,
    train_recon, train_pred (minibatch means), val_loss, val_recon, val_pred, lr, time (s); and best_epoch
    (1-based), baselines (the no-learning predictors), n_train, n_val, param_breakdown, objective."""
    _check(isinstance(tcfg, TrainConfig), "tcfg", f"expected a TrainConfig, got {type(tcfg).__name__}")
    _check(tcfg.rollout_steps == 1 or model.MULTI_STEP, "TrainConfig.rollout_steps",
           f"{type(model).__name__} trains on one-step transitions only, got {tcfg.rollout_steps}")
    rng = np.random.default_rng(tcfg.seed)
    train, val = split_batches(model.cfg, data, tcfg.val_fraction, rng, tcfg.rollout_steps)
    keep_freed_memory()
    opt = Adam(model.P, lr=tcfg.lr)
    steps_per_epoch = -(-train.n // tcfg.batch_size)
    n_steps = tcfg.epochs * steps_per_epoch
    keys = ("train_loss", "train_recon", "train_pred", "val_loss", "val_recon", "val_pred", "lr", "time")
    history = {k: [] for k in keys}
    history.update(best_epoch=None, n_train=train.n, n_val=0 if val is None else val.n,
                   param_breakdown=model.param_breakdown(), objective=model.OBJECTIVE)
    if verbose:
        print(f"{run_name}: {model.describe()}")
        unit = "transitions" if tcfg.rollout_steps == 1 else f"windows of {tcfg.rollout_steps} steps"
        print(f"{run_name}: {train.n} training / {history['n_val']} validation {unit}, "
              f"{tcfg.epochs} epochs of {steps_per_epoch} steps (batch {tcfg.batch_size})")
    best_val, best_flat = np.inf, None
    t0, step = time.perf_counter(), 0
    for epoch in range(tcfg.epochs):
        tr, step = train_epoch(model, train, opt, n_steps, tcfg, rng, step, run_name)
        va = evaluate(model, val) if val is not None else (np.nan,) * 3
        elapsed = time.perf_counter() - t0
        for k, v in zip(keys, (*tr, *va, opt.lr, elapsed)):
            history[k].append(float(v))
        if val is not None and va[0] < best_val:
            best_val, best_flat, history["best_epoch"] = va[0], model.P.flat.copy(), epoch + 1
        if verbose:
            eta = elapsed / (epoch + 1) * (tcfg.epochs - epoch - 1)
            print(f"{run_name}: epoch {epoch + 1}/{tcfg.epochs}  train {tr[0]:.5f} (rec {tr[1]:.5f} "
                  f"pred {tr[2]:.5f})  val {va[0]:.5f} (rec {va[1]:.5f} pred {va[2]:.5f})  "
                  f"{elapsed:.1f}s  ETA {eta:.1f}s", flush=True)
    if tcfg.keep_best and best_flat is not None:
        model.P.flat[...] = best_flat
    return model, history


