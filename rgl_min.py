"""rgl_min: RGL-NET in one NumPy + autograd file, to be read beside the paper.

"RGL-NET: A Recurrent Graph Learning Framework for Progressive Part Assembly"
(Harish, Nagar, Raman; WACV 2022). Given the point clouds of a shape's parts, each in
its own canonical frame, predict every part's pose so that the parts assemble.

Pipeline. A shared PointNet encodes each part into v_i(0). Three iterations then refine every part's
pose T_i: a graph over all part pairs exchanges edge messages e_ij (Eq. 1) weighted by relation weights
w_ij computed from the current poses (Eqs. 2-3); a bidirectional GRU walks the parts in order, seeded
with noise (Eqs. 4-8), so each placement knows the parts before and after it; its outputs become the new
part features (Eq. 9) from which a decoder regresses each pose (Eq. 10). Training minimises Chamfer-based
losses (Eqs. 11-15); evaluation counts placed parts and kept contacts (Eqs. 16-17) and the spread over
noise samples (Eq. 18).

Contents (search for the banner text; Parts 1-3 are the whole paper method):
    PART 1  THE MODEL (§3)          config | quaternions and poses | Chamfer (Eq. 14) |
                                    PointNet v(0) | Eq. 1 | Eqs. 2-3 | Eqs. 4-8 | Eqs. 9-10 | forward
    PART 2  TRAINING (§4.2)         losses (Eqs. 11-15) | matching | train_step | training loop
    PART 3  EVALUATION (§4.3)       Eq. 16 | Eq. 17 | SCD | best of E | rotation error | Eq. 18 (§4.7)
    APPENDIX A  parameters (init_params, adam_init), data files, checkpoints, torch checkpoints (not in the paper)
    APPENDIX B  the synthetic data generator (not in the paper)
    APPENDIX C  Table 1 baselines, the Table 2 variants, the release's reading (model_of)
    APPENDIX D  experiments (Tables 1-4, §4.4-4.8 in miniature)
    APPENDIX E  bench (not in the paper)
    APPENDIX F  speed-ups: primitives with hand-written gradients (not in the paper)
    APPENDIX G  figures, explain (one shape through the equations) and the command line

Sizes (docstrings give shapes with them):
    B  shapes in a batch          P  parts per shape (padded to the batch's max)
    N  points per part            F  part feature width (paper 256)
    H  GRU hidden width (256)     Z  noise width (noise_dim)      S  noise samples
Paper symbol -> code:
    P_i -> part_pcs[:, i]   v_i(0) -> v0   v_i(t) -> v   e_ij -> e   w_ij -> w   m_i -> m
    r_i = [v_i; m_i] -> r   h_i / g_i (forward / backward GRU states; h_1 = g_N = [z; 0]) -> h / g, h1
    a_i / b_i (their outputs) -> a / b   T_i(t) -> pose [.., 7] = [c (3), q (4)], q scalar first
    f_edge, f_feat, f_rel, f_concat, f_pose -> params["iters"][t]["f_edge"] ...;
    f_hidden = f_out = one GRU cell -> params["iters"][t]["gru_fwd"] / ["gru_bwd"]
    iteration t = 0, 1, 2 takes T(t) to T(t+1), with w(0) = 1 at t = 0: the code's t is the paper's t.
`np` is autograd's traced numpy (differentiable), `onp` plain numpy (never traced),
`getval(x)` the plain value inside a traced array.

Commands:
    python rgl_min.py train --tiny        # train on data_sample/ Chair in under a minute
    python rgl_min.py explain             # one shape through Eqs. 1-18 (--ckpt for trained weights)
    python -m pytest -q                   # the tests
"""
import signal
import sys
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
STOPPED = []                                # SIGINT or SIGTERM while the modules below load: main() then exits 130
MISSING = "error: the package {} is not installed; pip install -r requirements.txt installs what rgl_min needs"
if __name__ == "__main__":                  # (an exception raised here could be lost inside the import machinery)
    for stop in STOP_SIGNALS:
        signal.signal(stop, lambda signum, frame: STOPPED.append(signum))

import argparse
import collections
import contextlib
import dataclasses
import functools
import hashlib
import io
import json
import math
import multiprocessing.connection
import multiprocessing.resource_tracker
import os
import pathlib
import pickle
import typing
import resource
import shutil
import time
import timeit
import zipfile

# Before numpy loads: one BLAS thread unless OPENBLAS_NUM_THREADS or OMP_NUM_THREADS is set (faster here, README);
# numpy loaded before this file keeps its own count, which blas_threads() then reports.
if "numpy" not in sys.modules:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "1"))

try:
    import autograd.numpy as np
    import numpy as onp
    from autograd import grad, value_and_grad
    from autograd.extend import SparseObject, defvjp, defvjp_argnums, primitive, vspace
    from autograd.scipy.special import expit
    from autograd.tracer import getval
    import scipy.sparse
    import scipy.stats
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial import ConvexHull, cKDTree
    from scipy.spatial.transform import Rotation
except ModuleNotFoundError as err:           # run as a script without its packages: one line, how to install them
    if __name__ != "__main__":
        raise
    print(MISSING.format(err.name), file=sys.stderr)
    sys.exit(2)


# ======================================================================================
# PART 1  THE MODEL (§3)
# ======================================================================================

# ---- Config --------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Config:
    """Every setting of a run; the defaults are the paper's sizes, Config.tiny() the CPU preset. The last group is
    appendix C's (Table 1 baselines, Table 2 variants, the release's reading): with all of it at its default, as
    here, a run trains the paper's model, the functions of PAPER_MODEL (Part 2)."""
    n_points: int = 1000                      # N points per part, as in the prepared PartNet data
    # NOTE: paper: points counted per shape (§4.1); here: N per part, as the prepared data and both releases.
    pointnet_widths: tuple = (64, 64, 64, 128, 1024)  # per-point MLP of the PointNet encoder
    feat_dim: int = 256                       # F: part feature v_i
    hidden_dim: int = 256                     # H: GRU hidden state (each direction)
    edge_widths: tuple = (512, 512)           # f_edge hidden layers (Eq. 1), output F
    feat_widths: tuple = (256, 128)           # f_feat: pose -> 128-d pose feature (Eq. 3)
    rel_widths: tuple = (256, 512)            # f_rel hidden layers, output a scalar (Eq. 3)
    pose_width: int = 512                     # f_pose hidden layer (Eq. 10)
    n_iters: int = 3                          # graph-learning iterations, each with its own weights
    noise_dim: int = 32                       # Z: paper's chair/lamp setting (table 128); release train.py: 0
    max_parts: int = 20                       # loaders skip larger shapes; width of the instance one-hot
    dtype: str = "float32"                    # "float64" for gradient checks
    w_trans: float = 1.0                      # weight of L_t (Eq. 12), as released
    w_rot: float = 10.0                       # weight of L_r (Eq. 13), as released
    w_shape: float = 1.0                      # weight of L_s (Eq. 15), as released
    mon: int = 5                              # N noise samples of the min-of-N loss (Eq. 11)
    # NOTE: paper: N not given; here: 5, as B-DGL's training (the RGL-NET release's train.py: 1).
    batch_size: int = 16                      # shapes per step, as released
    steps: int = 100000                       # training steps (the release: 1000 epochs)
    lr: float = 1e-3                          # Adam learning rate, as released
    lr_decay: float = 0.9                     # learning rate x lr_decay ...
    decay_every: int = 5000                   # ... every decay_every steps, as released
    weight_decay: float = 1e-5                # added to the gradient (L2), as torch's Adam in the release ...
    decoupled_decay: bool = False             # ... or, True, decoupled from Adam's scaling, as AdamW's
    clip_norm: float = 1.0                    # gradient-norm clipping (not in the release)
    match_points: int = 100                   # points per part for matching equivalent parts, as released; 0: none
    # Appendix C's, which model_of(config) reads to choose a baseline's, a variant's or the release's functions:
    model: str = "rgl"                        # rgl, or a baseline of Table 1: dgl, global, lstm
    variant: tuple = ()                       # Table 2's switches and "no_attention" (VARIANTS' names); () = paper
    release: tuple = ()                       # the release's reading (RELEASE_SWITCHES' names); () = paper
    part_noise_dim: int = 16                  # the baselines' noise width (B-DGL per part), as released

    def __post_init__(self):
        if not 0 <= self.noise_dim <= self.hidden_dim:
            raise ValueError(f"Config: noise_dim {self.noise_dim} must be between 0 and hidden_dim "
                             f"{self.hidden_dim} (h_1 = [z; 0], Eq. 4)")

    @classmethod
    def tiny(cls, **changes):
        """A small CPU preset: narrower layers, 64 points per part, 120 steps of 8 shapes (train --tiny: 50 s here),
        lr 3e-3 halved every 200 steps, no weight decay: of the recipes tried, the smallest spread over seeds (README).
        NOTE: paper: min-of-N (Eq. 11); here (tiny): mon = 1, min-of-N would double the time (--mon turns it on).
        NOTE: paper: weight decay not stated; release: L2 1e-5 inside Adam; here (tiny): none (seed SD 3.7, not 9.3)."""
        small = dict(n_points=64, pointnet_widths=(32, 64, 128), feat_dim=64, hidden_dim=64,
                     edge_widths=(128,), feat_widths=(64, 32), rel_widths=(64,), pose_width=128, match_points=32,
                     batch_size=8, mon=1, steps=120, lr=3e-3, lr_decay=0.5, decay_every=200, weight_decay=0.0)
        return cls(**{**small, **changes})


# ---- Quaternions and poses (scalar first, like the PartNet poses) --------------------
def quat_normalize(q, eps=1e-12):
    """q / max(|q|, eps), as torch's F.normalize (the release's own: RELEASE_SWITCHES' "quat_eps"). [..., 4]."""
    return q / np.maximum(np.sqrt(np.sum(q * q, axis=-1, keepdims=True)), eps)


def quat_mul(q, r):
    """The Hamilton product q r of quaternions [..., 4] = (w, u): (w1 w2 - u1 . u2, w1 u2 + w2 u1 + u1 x u2), so
    that R(q r) = R(q) R(r): turning by r, then by q."""
    w1, u1, w2, u2 = q[..., :1], q[..., 1:], r[..., :1], r[..., 1:]
    return np.concatenate([w1 * w2 - np.sum(u1 * u2, axis=-1, keepdims=True), w1 * u2 + w2 * u1 + np.cross(u1, u2)],
                          axis=-1)


def rotation_tensor():
    """C [3, 3, 4, 4] with R(q)_ij = sum_kl C_ijkl q_k q_l, read off the formula
    R = (w^2 - |u|^2) I + 2 u u^T + 2 w [u]_x for q = (w, u), [u]_x the cross-product matrix."""
    I, C = onp.eye(3), onp.zeros((3, 3, 4, 4))
    C[:, :, 0, 0] = I                                                                      # w^2 I
    C[:, :, 1:, 1:] = 2 * onp.einsum("ik,jl->ijkl", I, I) - onp.einsum("ij,kl->ijkl", I, I)  # 2 u u^T - |u|^2 I
    C[:, :, 0, 1:] = 2 * onp.cross(I[None, :], I[:, None])           # 2 w [u]_x: ([u]_x)_ij = (e_j x e_i) . u
    return C


QUAT_TO_MATRIX = rotation_tensor()


def quat_to_matrix(q):
    """Rotation matrix of a unit quaternion: [..., 4] -> [..., 3, 3], R_ij = sum_kl C_ijkl q_k q_l
    with C = rotation_tensor() (one einsum: faster to trace than the nine entries written out)."""
    return np.einsum("...k,...l,ijkl->...ij", q, q, QUAT_TO_MATRIX.astype(getval(q).dtype))


def quat_rotate(q, points):
    """Rotate points [..., N, 3] by unit quaternions [..., 4] (broadcast over N)."""
    R = quat_to_matrix(q)                                     # [..., 3, 3]
    return np.matmul(points, np.swapaxes(R, -1, -2))          # [..., N, 3]


def identity_pose(shape, dtype="float64"):
    """T(0) [*shape, 7]: translation 0 and quaternion (1, 0, 0, 0), as the paper's T_k(0)(P_k) = P_k."""
    return onp.broadcast_to(onp.array([0, 0, 0, 1, 0, 0, 0], dtype), tuple(shape) + (7,)).copy()


def transform(pose, points):
    """T_i(P_i) = quat_rotate(q_i, p) + c_i. pose [..., 7], points [..., N, 3] -> [..., N, 3]."""
    return quat_rotate(pose[..., 3:], points) + pose[..., None, :3]


def compose_poses(a, b):
    """The pose T_a T_b, b then a: p -> R(q_a) (R(q_b) p + c_b) + c_a = [R(q_a) c_b + c_a; q_a q_b].
    a, b [..., 7] -> [..., 7], so that transform(compose_poses(a, b), p) = transform(a, transform(b, p))."""
    centre = transform(a, b[..., None, :3])[..., 0, :]         # [..., 3]
    return np.concatenate([centre, quat_mul(a[..., 3:], b[..., 3:])], axis=-1)


# ---- Chamfer distance (Eq. 14): the plain one, and neighbours from a k-d tree --------
def valid_mean(values, mask, axis=-1):
    """Mean of values over `axis` where mask is 1 (0 if none); every loss's mean over valid parts: [B, P] x 2 -> [B]."""
    return np.sum(values * mask, axis=axis) / np.maximum(np.sum(mask, axis=axis), 1)


def chamfer_reference(x, y, x_valid=None, y_valid=None):
    """Eq. 14: d_c(S, S*) = sum_x min_y |x - y|^2 + sum_y min_x |x - y|^2, from all pairwise distances.
    x [..., N, 3], y [..., M, 3], masks x_valid [..., N], y_valid [..., M] (1 = real point) -> [...].
    NOTE: paper: sums over points; here: means, as the release (PA's threshold tau_p = 0.01 assumes them).
    Its fast twin `chamfer` below finds the same neighbours with a k-d tree (tested equal)."""
    xv = onp.ones(x.shape[:-1]) if x_valid is None else x_valid
    yv = onp.ones(y.shape[:-1]) if y_valid is None else y_valid
    if onp.any((xv.sum(-1) > 0) != (yv.sum(-1) > 0)):
        raise ValueError("chamfer: a pair has valid points on one side only")
    d = np.sum((x[..., :, None, :] - y[..., None, :, :]) ** 2, axis=-1)    # [..., N, M]
    x_to_y = np.min(d + 1e30 * (1 - yv[..., None, :]), axis=-1)           # [..., N]: padded y never nearest
    y_to_x = np.min(d + 1e30 * (1 - xv[..., :, None]), axis=-2)           # [..., M]
    return valid_mean(x_to_y, xv) + valid_mean(y_to_x, yv)


def chamfer(x, y, x_valid=None, y_valid=None):
    """Eq. 14 as used everywhere: chamfer_reference's values, shapes and masks, the nearest valid neighbours found
    by a k-d tree and only |x - y_nn|^2 traced. Fast path: nearest_valid (appendix F) puts every pair in one tree;
    its plain twin nearest_valid_loop builds one per pair (tested equal)."""
    lead, N, M = x.shape[:-2], x.shape[-2], y.shape[-2]
    xf, yf = np.reshape(x, (-1, N, 3)), np.reshape(y, (-1, M, 3))   # [K, N, 3], [K, M, 3]
    xv = onp.ones(xf.shape[:2]) if x_valid is None else onp.reshape(x_valid, (-1, N))
    yv = onp.ones(yf.shape[:2]) if y_valid is None else onp.reshape(y_valid, (-1, M))
    if onp.any((xv.sum(1) > 0) != (yv.sum(1) > 0)):
        raise ValueError("chamfer: a pair has valid points on one side only")
    xv, yv = xv.astype(getval(x).dtype), yv.astype(getval(y).dtype)
    to_y, to_x = nearest_valid(getval(xf).astype("float64"), getval(yf).astype("float64"), xv, yv)
    d = one_way_chamfer(xf, yf, xv, to_y) + one_way_chamfer(yf, xf, yv, to_x)
    return np.reshape(d, lead)


def one_way_chamfer(x, y, x_valid, idx):
    """mean over valid x of |x - y_nn|^2, idx [K, N] the rows of y.reshape(-1, 3) nearest
    to x [K, N, 3] (nearest_valid); y [K, M, 3] -> [K]."""
    near = take_rows(np.reshape(y, (-1, 3)), idx)              # [K, N, 3] nearest points (appendix F)
    return valid_mean(np.sum((x - near) ** 2, axis=-1), x_valid)


# ---- §3.1 PointNet encoder: v_i(0) ---------------------------------------------------
def relu(x):
    """max(x, 0), written x * (x > 0) so that its gradient is g times that fixed mask."""
    return x * (getval(x) > 0)


def tanh(x):
    """tanh written 2 sigmoid(2 x) - 1: autograd's np.tanh gradient overflows in cosh."""
    return 2 * expit(2 * x) - 1


def linear(p, x):
    """x [..., n_in] @ W [n_in, n_out] + b -> [..., n_out]."""
    return np.matmul(x, p["W"]) + p["b"]


def mlp(layers, x, last_relu=True):
    """Dense layers with ReLU between them (and after the last one when last_relu)."""
    for k, p in enumerate(layers):
        x = linear(p, x)
        if last_relu or k < len(layers) - 1:
            x = relu(x)
    return x


def pointnet(params, part_pcs):
    """v_i(0) (§3.1): shared per-point MLP, max over the points, linear. [B, P, N, 3] -> [B, P, F].
    NOTE: paper: not stated; release: BatchNorm after every layer, here and in f_edge; here: none.
    So a shape's prediction never depends on its batch-mates or on padding.
    Fast path: dense_max (appendix F) = max_pool(relu(linear(params[-2], .))) without the [B, P, N, 1024]
    activations (tested equal)."""
    per_point = mlp(params[:-2], part_pcs)                     # [B, P, N, 128]
    pooled = dense_max(params[-2], per_point)                  # [B, P, 1024]
    return relu(linear(params[-1], pooled))                    # [B, P, F]


# ---- Eq. 1: edge messages e_ij -------------------------------------------------------
def pair_mlp(layers, v, last_relu=True):
    """An MLP on every concatenated pair [v_i; v_j]: [B, P, D] -> [B, P, P, out]. The first layer
    is split, W [v_i; v_j] = W_a v_i + W_b v_j, so the [B, P, P, 2D] concatenation is never built."""
    D, first = v.shape[-1], layers[0]
    a = np.matmul(v, first["W"][:D])                           # [B, P, h]  (v_i part)
    b = np.matmul(v, first["W"][D:])                           # [B, P, h]  (v_j part)
    h = a[:, :, None, :] + b[:, None, :, :] + first["b"]       # [B, P, P, h]
    for p in layers[1:]:
        h = linear(p, relu(h))
    return relu(h) if last_relu else h


def edge_messages(params, v):
    """Eq. 1: e_ij = f_edge([v_i; v_j]) for all pairs at once. [B, P, F] -> [B, P, P, F] (no BatchNorm: pointnet)."""
    return pair_mlp(params, v)


# ---- Eqs. 2-3: relation weights w_ij and the attention-weighted message m_i ----------
def relation_weights(params, feats):
    """Eq. 3: w_ij = sigmoid(f_rel([f_i; f_j])), f_i = f_feat(T_i) [B, P, C] (graph_message) -> [B, P, P].
    NOTE: paper: f_rel([f_i; f_j]), no squashing named; here: a sigmoid, as the release (which feeds [f_j; f_i]).
    At the first iteration there are no poses yet: w(0) = 1 (graph_message)."""
    return expit(pair_mlp(params, feats, last_relu=False)[..., 0])                  # expit = sigmoid


def aggregate_messages(e, w, valid):
    """Eq. 2: m_i = sum_j w_ij e_ij / sum_j w_ij over valid parts j, i included.
    e [B, P, P, F], w [B, P, P], valid [B, P] -> m [B, P, F].
    NOTE: paper: sum_j w_ij e_ij / sum_j w_ij; here: + 1e-6 in the denominator, as the release."""
    wv = w * valid[:, None, :]                                 # [B, P, P]
    return np.einsum("bij,bijf->bif", wv, e) / (np.sum(wv, axis=2)[..., None] + 1e-6)


def graph_message(params, v, pose, valid, t):
    """Eqs. 1-3: the attention-weighted message m_i over all part pairs, with e_ij and w_ij. params: one iteration's
    {"f_edge", "f_feat", "f_rel"}; v [B, P, F], pose [B, P, 7] -> m [B, P, F], e [B, P, P, F], w [B, P, P]."""
    e = edge_messages(params["f_edge"], v)                     # [B, P, P, F]   Eq. 1
    if t == 0:
        w = onp.ones(e.shape[:3], getval(v).dtype)             # w(0) = 1
    else:                                                      # Eq. 3
        w = relation_weights(params["f_rel"], mlp(params["f_feat"], pose))   # f_i = f_feat(T_i)
    return aggregate_messages(e, w, valid), e, w               # Eq. 2


# ---- §3.2 Eqs. 4-8: progressive encoding, a bidirectional GRU over the parts ---------
def initial_hidden(z, hidden_size):
    """Eq. 4: h_1 = g_N = [z; 0], the same for both directions. z [B, Z] -> [B, H]."""
    pad = onp.zeros((z.shape[0], hidden_size - z.shape[1]), getval(z).dtype)
    return np.concatenate([z, pad], axis=1)


def gru_cell(p, x, h):
    """Eqs. 5-8: f_hidden = f_out, one step of a GRU cell (PyTorch's nn.GRU, its layout).
    p = {"W_ih": [3H, D], "W_hh": [3H, H], "b_ih": [3H], "b_hh": [3H]}, gate rows r, z, n:
        r  = sigmoid(W_ir x + b_ir + W_hr h + b_hr)
        z  = sigmoid(W_iz x + b_iz + W_hz h + b_hz)
        n  = tanh(W_in x + b_in + r * (W_hn h + b_hn))
        h' = (1 - z) * n + z * h
    x [B, D], h [B, H] -> h' [B, H]: the new state is also the output.
    Run as gru_step (appendix F, a hand-written gradient), whose forward gru_gates is these lines (tested equal)."""
    return gru_step(p["W_ih"], p["b_ih"], p["W_hh"], p["b_hh"], x, h)


def progressive_encoder(params, r, valid, h_1, g_n):
    """Eqs. 5-8: a bidirectional GRU over the parts in order, r_i = [v_i; m_i].
    NOTE: paper: one f_hidden (= f_out) in both directions; here: two GRUs, gru_fwd and gru_bwd, as the release.
        forward,  i = 1 .. n:  a_i = h_{i+1} = GRU_fwd(r_i, h_i)     (Eq. 5, Eq. 7)
        backward, i = n .. 1:  b_i = g_{i-1} = GRU_bwd(r_i, g_i)     (Eq. 6, Eq. 8)
    started from h_1 and g_n (Eq. 4 makes both [z; 0]); GRU = gru_cell (f_hidden and f_out are one cell). A padded
    part leaves the state alone, as PyTorch's packed sequences do: each backward walk starts at its last part n.
    params: one iteration's {"gru_fwd", "gru_bwd"}; r [B, P, D], valid [B, P], h_1, g_n [B, H]
    -> a [B, P, H], b [B, P, H] (0 at padding)."""
    h, g = h_1, g_n
    fwd, bwd = ({k: v for k, v in params[d].items()} for d in ("gru_fwd", "gru_bwd"))  # (untraced lookups)
    keep = valid[..., None] > 0                                # [B, P, 1]
    B, P, D = r.shape
    ri = np.split(np.reshape(r, (B, P * D)), P, axis=1)        # r_i [B, D] (split: a cheap gradient)
    a, b = [], []
    for i in range(P):                                         # forward: parts 1 .. n
        h = np.where(keep[:, i], gru_cell(fwd, ri[i], h), h)
        a.append(h)
    for i in reversed(range(P)):                               # backward: parts n .. 1
        g = np.where(keep[:, i], gru_cell(bwd, ri[i], g), g)
        b.insert(0, g)
    stack = lambda hs: np.reshape(np.concatenate(hs, axis=1), (B, P, -1)) * keep   # [B, P, H]
    return stack(a), stack(b)                  # (np.stack(hs, axis=1) would trace 2P operations)


# ---- Eqs. 9-10: the new part features and the pose decoder ---------------------------
def f_concat(params, a, b):
    """Eq. 9: v_i(t+1) = f_concat([a_i; b_i]). [B, P, H] x 2 -> [B, P, F].
    NOTE: paper: f_concat an MLP; here: one linear layer, as the release."""
    return linear(params, np.concatenate([a, b], axis=-1))     # [B, P, 2H] -> [B, P, F]


def pose_decoder(params, v_new, v0, prev_pose, instance_onehot):
    """Eq. 10: T_i(t+1) = f_pose(v_i(t+1), v_i(0), T_i(t)). Returns poses [B, P, 7].
    v_new, v0 [B, P, F], prev_pose [B, P, 7], instance_onehot [B, P, max_parts].
    NOTE: paper: f_pose(v(t+1), v(0), T(t)); here: also the instance one-hot, as the release."""
    return pose_head(params, np.concatenate([v_new, v0, prev_pose, instance_onehot], axis=-1))   # [B, P, 2F+7+20]


def pose_head(params, x):
    """f_pose's layers, the release's: x [B, P, D] -> the pose [tanh(trans); normalise(quat + (1, 0, 0, 0))] [B, P, 7].
    NOTE: paper: not stated; release: the quaternion bias starts at zero; here: initialised like every bias."""
    h = relu(linear(params["hidden"], x))                     # [B, P, pose_width]
    quat = linear(params["quat"], h) + onp.array([1.0, 0.0, 0.0, 0.0], getval(h).dtype)
    return np.concatenate([tanh(linear(params["trans"], h)), quat_normalize(quat)], axis=-1)


# ---- The forward pass: three iterations of Eqs. 1-10 ---------------------------------
def iteration(params, v, v0, pose, h1, batch, t):
    """One iteration t of §3 (Eqs. 1-10): part features v(t) and poses T(t) -> v(t+1), T(t+1) and what
    the equations made on the way, {"e", "w", "m", "r", "a", "b"} (forward ignores it; explain and the
    relation-weight figures read it). params: this iteration's weights; v, v0 [B, P, F]; pose [B, P, 7]; h1 [B, H]."""
    m, e, w = graph_message(params, v, pose, batch["part_valids"], t)      # Eqs. 1-3
    r = np.concatenate([v, m], axis=-1)                                    # r_i = [v_i; m_i]  [B, P, 2F]
    a, b = progressive_encoder(params, r, batch["part_valids"], h1, h1)    # Eqs. 5-8 from h_1 = g_n (Eq. 4)
    v_new = f_concat(params["f_concat"], a, b)                             # Eq. 9
    pose_new = pose_decoder(params["f_pose"], v_new, v0, pose, batch["instance_onehot"])   # Eq. 10
    return v_new, pose_new, {"e": e, "w": w, "m": m, "r": r, "a": a, "b": b}


def forward(params, batch, config, z, trace=None):
    """RGL-NET: part points -> the poses T(1), T(2), T(3), a list of n_iters arrays [B, P, 7]. batch: "part_pcs"
    [B, P, N, 3], "part_valids" [B, P], "instance_onehot" [B, P, max_parts]; z [B, Z] noise. A list `trace` receives
    each iteration's v, T, what iteration made, "v_new" and "T_new"."""
    v0 = pointnet(params["pointnet"], batch["part_pcs"])                  # v(0) [B, P, F]
    h1 = initial_hidden(z, config.hidden_dim)                              # Eq. 4
    # z is drawn once per shape and reused by every iteration, as the release (the paper does not say).
    v, pose, poses = v0, identity_pose(v0.shape[:2], config.dtype), []    # T(0) = identity
    for t, p in enumerate(params["iters"]):                               # each iteration's own weights
        v_new, pose_new, made = iteration(p, v, v0, pose, h1, batch, t)
        if trace is not None:
            trace.append({"v": v, "T": pose, **made, "v_new": v_new, "T_new": pose_new})
        v, pose = v_new, pose_new
        poses.append(pose)
    return poses


# ======================================================================================
# PART 2  TRAINING (§4.2)
# ======================================================================================

# ---- Losses (Eqs. 12, 13, 15): each returns [B]; matching of equivalent parts --------
def translation_loss(pred, gt, valid):
    """Eq. 12: L_t = |c_i - c*_i|^2 over valid parts. [B, P, 7] x 2, [B, P] -> [B].
    NOTE: paper: a sum over parts; here: the mean over valid parts, as the release."""
    return valid_mean(np.sum((pred[..., :3] - gt[..., :3]) ** 2, axis=-1), valid)


def rotation_loss(pred, gt, part_pcs, valid):
    """Eq. 13: L_r = d_c(q_i(P_i), q*_i(P_i)) over valid parts. -> [B].
    NOTE: paper: a sum over parts; here: the mean over valid parts, as the release."""
    d = chamfer(quat_rotate(pred[..., 3:], part_pcs), quat_rotate(gt[..., 3:], part_pcs))
    return valid_mean(d, valid)


def shape_loss(pred, gt, part_pcs, valid):
    """Eq. 15: L_s = d_c of the whole assembled prediction and ground truth, padded parts left out.
    pred, gt [B, P, 7], part_pcs [B, P, N, 3], valid [B, P] -> [B] (the release's: switch "shape_loss")."""
    B, P, N, _ = part_pcs.shape
    mask = onp.repeat(valid, N, axis=1)                        # [B, P*N]
    whole = lambda pose: np.reshape(transform(pose, part_pcs), (B, P * N, 3))
    return chamfer(whole(pred), whole(gt), mask, mask)


def match_equivalent_parts(pred, gt, batch, n_points):
    """Within each group of equivalent parts, pair predictions with ground truths by the Hungarian algorithm on the
    placed parts' Chamfer (n_points points each, no gradient) -> gt reordered [B, P, 7]; n_points = 0: none (B-LSTM).
    NOTE: paper: not stated; release: the same matching on 100 random points; here: on the first n_points."""
    groups = batch["groups"]
    if not groups or not n_points:
        return gt
    pred, pcs = getval(pred), batch["part_pcs"][:, :, :n_points]
    pairs = onp.array([(b, i, j) for b, idx in groups for i in idx for j in idx])   # [K, 3]
    b, i, j = pairs.T
    cost = chamfer(transform(pred[b, i], pcs[b, i]), transform(gt[b, j], pcs[b, j]))  # [K]
    matched, k = gt.copy(), 0
    for b, idx in groups:
        rows, cols = linear_sum_assignment(cost[k:k + len(idx) ** 2].reshape(len(idx), -1))
        matched[b, idx[rows]] = gt[b, idx[cols]]
        k += len(idx) ** 2
    return matched


def assembly_losses(poses, batch, config, S=1):
    """L_t, L_r, L_s of each iteration after matching, summed over the iterations (as the release; the paper does
    not say) -> 3 x [B]. poses: forward's list [B, P, 7]; S: the noise samples in B (unused: each shape's own)."""
    gt, pcs, valid = batch["part_poses"], batch["part_pcs"], batch["part_valids"]
    total = [0.0, 0.0, 0.0]
    for pred in poses:
        target = match_equivalent_parts(pred, gt, batch, config.match_points)
        terms = (translation_loss(pred, target, valid), rotation_loss(pred, target, pcs, valid),
                 shape_loss(pred, target, pcs, valid))
        total = [a + b for a, b in zip(total, terms)]
    return total


# ---- Batches: padding, the instance one-hot of Eq. 10, the groups of equivalent parts ----
def make_batch(shapes, max_parts=20, dtype="float64"):
    """Pad shapes (parts in the order given) to the batch's largest P -> the dict forward() takes plus ground
    truth. Network inputs: part_pcs [B, P, N, 3], part_valids [B, P], instance_onehot [B, P, max_parts]. Ground
    truth: part_poses [B, P, 7] (identity when padded), part_ids, geo_part_ids [B, P] (-1 when padded),
    contact_points [B, P, P, 4]. groups: (shape index, part indices) of each class of 2+ equivalent parts."""
    P = max(len(s["part_pcs"]) for s in shapes)
    pad = lambda a, fill: onp.concatenate([a, onp.full((P - len(a),) + a.shape[1:], fill, a.dtype)])  # [P, ...]
    pad_stack = lambda arrays, fill: onp.stack([pad(a, fill) for a in arrays])                            # [B, P, ...]
    field = lambda k, fill: pad_stack([s[k] for s in shapes], fill)
    contacts = [onp.pad(s["contact_points"], ((0, P - len(s["part_pcs"])),) * 2 + ((0, 0),)) for s in shapes]
    before = [onp.tril(s["geo_part_ids"][:, None] == s["geo_part_ids"], -1) for s in shapes]  # [k, j]: j < k, k's class
    instance = pad_stack([m.sum(1) for m in before], max_parts)      # each part's index in its geo class
    batch = {"part_pcs": field("part_pcs", 0.0).astype(dtype),
             "part_valids": pad_stack([onp.ones(len(s["part_pcs"]), dtype) for s in shapes], 0),
             "instance_onehot": onp.eye(max_parts + 1, max_parts, dtype=dtype)[instance],  # pad: 0
             "part_poses": field("part_poses", 0.0).astype(dtype),
             "part_ids": field("part_ids", -1), "geo_part_ids": field("geo_part_ids", -1),
             "contact_points": onp.stack(contacts).astype(dtype),
             "shape_id": onp.array([s["shape_id"] for s in shapes])}
    batch["part_poses"][..., 3] += 1 - batch["part_valids"]      # identity quaternion at padding
    batch["groups"] = [(b, onp.flatnonzero(s["geo_part_ids"] == g)) for b, s in enumerate(shapes)
                       for g in onp.unique(s["geo_part_ids"]) if (s["geo_part_ids"] == g).sum() > 1]
    return batch


def tile_batch(batch, n):
    """The batch repeated n times along B (for n noise samples at once); what is not an array passes as it is."""
    tiled = {k: onp.concatenate([v] * n) if isinstance(v, onp.ndarray) else v for k, v in batch.items()}
    B = len(batch["part_pcs"])
    tiled["groups"] = [(b + s * B, idx) for s in range(n) for b, idx in batch["groups"]]
    return tiled


# ---- What a run calls: the paper's functions -----------------------------------------
class Model(typing.NamedTuple):
    """The functions a run calls, the paper's by default (PAPER_MODEL). Appendix C's model_of(config) chooses a
    baseline's, a Table 2 variant's or the release's once for a run, and the run passes them in."""
    network: typing.Callable = forward              # (params, batch, config, z) -> [T(1), ..., T(n_iters)]
    noise_shape: typing.Callable = lambda config, B, P: (B, config.noise_dim)   # z [B, Z]: one per shape (Eq. 4)
    losses: typing.Callable = assembly_losses       # (poses, batch, config, S) -> L_t, L_r, L_s, each [S B]
    training_batch: typing.Callable = lambda rng, config, batch: batch   # a step's batch: as drawn (release: + dropout)


PAPER_MODEL = Model()


# ---- Eq. 11 and one training step ----------------------------------------------------
def sample_noise(rng, config, n_samples, batch, model=PAPER_MODEL):
    """z [S, B, Z] ~ N(0, 1) in the config's dtype (model.noise_shape: a baseline's or variant's own)."""
    return rng.normal(size=(n_samples,) + model.noise_shape(config, *batch["part_pcs"].shape[:2])).astype(config.dtype)


def mon_loss(params, batch, config, z, log=None, model=PAPER_MODEL):
    """Eq. 11: min-of-N loss. z [S, B, Z] holds S noise samples (run as one batch of S x B); per shape,
    the minimum over samples of w_t L_t + w_r L_r + w_s L_s (summed over iterations); mean over B. The loss weights
    are the release's 1, 10, 1 (the paper gives none); its minimum is of batch means (here: switch "mon_batch").
    A dict `log` receives the three terms of the chosen samples (batch means, no gradient)."""
    S, B = z.shape[:2]
    tiled = tile_batch(batch, S)
    poses = model.network(params, tiled, config, np.reshape(z, (S * B,) + z.shape[2:]))   # [S B, P, 7] each
    lt, lr, ls = model.losses(poses, tiled, config, S)                                     # [S B] each
    total = np.reshape(config.w_trans * lt + config.w_rot * lr + config.w_shape * ls, (S, B))
    if log is not None:
        best = onp.argmin(getval(total), axis=0) * B + onp.arange(B)
        log.update({k: float(onp.mean(getval(v)[best])) for k, v in zip(("L_t", "L_r", "L_s"), (lt, lr, ls))})
    return np.mean(np.min(total, axis=0))


def train_step(flat, unflatten, opt, batch, z, config, optimiser_step, model=PAPER_MODEL):
    """One step of §4.2: the min-of-N loss (Eq. 11) for the noise z [S, B, Z], its gradient on flat [D] (through
    flatten's unflatten, appendix F), optimiser_step(flat, gradient, opt, config) -> (flat, opt) (appendix A's
    adam_step) -> (flat, opt, loss, log of L_t / L_r / L_s). A non-finite loss or gradient raises
    FloatingPointError naming which, with flat and opt left as they were."""
    log = {}
    try:
        loss, g = value_and_grad(lambda x: mon_loss(unflatten(x), batch, config, z, log, model))(flat)
    except FloatingPointError:                                 # NaN poses reach the k-d tree
        loss, g = onp.nan, flat
    if not (onp.isfinite(loss) and onp.isfinite(g).all()):
        what = "gradient" if onp.isfinite(loss) else "loss"
        raise FloatingPointError(f"the {what} went non-finite (loss {loss:.4g})")
    flat, opt = optimiser_step(flat, g, opt, config)
    return flat, opt, float(loss), log


# ---- The training loop ---------------------------------------------------------------
def train(config, train_shapes, state, optimiser_step, seed=0, order=None, after_step=None, model=PAPER_MODEL):
    """The training loop of §4.2 up to config.steps, from state {"flat", "unflatten", "opt", "history"} (updated in
    place). Step s: a batch of train_shapes and noise from default_rng([seed, s]), one train_step, after_step(state)
    (run_training, appendix A, which calls this: validation, progress lines, checkpoints, resume, signals, rollback).
    NOTE: paper: the GRU walks the parts top-down; here: in the order given, order(shapes, seed) (None: as stored)."""
    history = state["history"]
    while state["opt"]["step"] < config.steps:
        step = state["opt"]["step"]
        rng = onp.random.default_rng([seed, step])
        pick = rng.choice(len(train_shapes), min(config.batch_size, len(train_shapes)), replace=False)
        shapes = [train_shapes[k] for k in pick]
        batch = make_batch(order(shapes, seed + step) if order else shapes, config.max_parts, config.dtype)
        z = sample_noise(rng, config, config.mon, batch, model)
        batch = model.training_batch(rng, config, batch)
        state["flat"], state["opt"], loss, log = train_step(state["flat"], state["unflatten"], state["opt"], batch,
                                                            z, config, optimiser_step, model)
        history["train"].append([step + 1, loss, log["L_t"], log["L_r"], log["L_s"]])
        if after_step:
            after_step(state)
    return state


# ======================================================================================
# PART 3  EVALUATION (§4.3, and §4.7's Eq. 18)
# Never differentiated. Per-shape values; appendix C's RELEASE_PROTOCOL scores as B-DGL's test code.
# ======================================================================================

# ---- Eq. 16 part accuracy, Eq. 17 connectivity accuracy, rotation error, Eq. 18 -------
def part_correct(pred, gt, part_pcs, valid, tau=0.01):
    """Which parts Eq. 16 counts: 1 where d_c(T_i(P_i), T*_i(P_i)) < tau, at valid parts. -> [B, P]."""
    return (chamfer(transform(pred, part_pcs), transform(gt, part_pcs)) < tau) * valid


def part_accuracy(right, parts):
    """Eq. 16: PA = (1/N) sum_i 1[d_c(T_i(P_i), T*_i(P_i)) < tau_p] of each shape, from its right [...] parts
    (part_correct, summed) of parts [...] -> [...]."""
    return right / parts


def contact_counts(pred, contact_points, valid, tau=0.01):
    """The contacts of Eq. 17: (kept [B], pairs [B]). A flagged pair (i, j) is kept when |T_i(c_ij) - T_j(c_ji)|^2
    < tau; contact_points [B, P, P, 4] = (flag, c_ij in part i's frame); both orders count."""
    placed = transform(pred, contact_points[..., 1:])          # [B, P(i), P(j), 3]: T_i(c_ij), j as the points
    gap = ((placed - onp.swapaxes(placed, 1, 2)) ** 2).sum(-1)  # [b, i, j]: |T_i(c_ij) - T_j(c_ji)|^2
    pairs = (contact_points[..., 0] > 0) * valid[:, :, None] * valid[:, None, :]
    return ((gap < tau) * pairs).sum((1, 2)), pairs.sum((1, 2))


def connectivity_accuracy(kept, pairs):
    """Eq. 17: CA = (1/|C|) sum_(i,j) 1[|T_i(c_ij) - T_j(c_ji)|^2 < tau_c] of each shape, from its kept [...] contact
    pairs (contact_counts) of pairs [...] -> [...]; NaN for a shape without contact pairs.
    NOTE: paper: 1/|C| undefined for |C| = 0; here: such a shape has no CA and is left out of CA's mean."""
    return onp.where(pairs > 0, kept / onp.maximum(pairs, 1), onp.nan)


def rotation_error(pred, gt):
    """Each part's rotation error in degrees, the angle of the rotation (w, u) = q*_i^-1 q_i from the ground truth to
    the prediction, 2 atan2(|u|, |w|) (= 2 arccos |w| for unit q, exact near 0; q and -q turn alike): [B, P, 7] x 2
    -> [B, P]. (A symmetric part turned half a turn counts 180 degrees here, though its points sit right.)"""
    turn = quat_mul(gt[..., 3:] * onp.array([1, -1, -1, -1]), pred[..., 3:])       # q*^-1 = the conjugate of q*
    return onp.degrees(2 * onp.arctan2(onp.linalg.norm(turn[..., 1:], axis=-1), onp.abs(turn[..., 0])))


def variability(values):
    """Eq. 18: V_E = max minus min over the E samples, per shape: values [E, B] -> [B].
    The paper applies it to the loss, and so does the noise experiment (appendix D)."""
    return values.max(0) - values.min(0)


# ---- The best of E samples per shape, and the evaluation of a split ------------------
def predict_samples(params, batch, config, z, model=PAPER_MODEL):
    """Final poses for S noise samples at once: z [S, B, Z] -> [S, B, P, 7]."""
    S, B = z.shape[:2]
    poses = model.network(params, tile_batch(batch, S), config, z.reshape((S * B,) + z.shape[2:]))[-1]
    return poses.reshape((S, B) + poses.shape[1:])


def matched_truth(poses, batch, config):
    """The ground truth with equivalent parts matched to each sample's prediction: [S, B, P, 7] -> [S B, P, 7].
    NOTE: paper: PA and SCD of the prediction as it is; here: equivalent parts matched first, as the release's test."""
    tiled = tile_batch(batch, len(poses))
    return match_equivalent_parts(poses.reshape((-1,) + poses.shape[2:]), tiled["part_poses"], tiled,
                                  config.match_points)


def closest_sample(m, batch_size=None):
    """§4.3's best of E: per shape, the one sample closest to the ground truth (the smallest SCD), with that
    sample's counts for PA and CA. m: sample_metrics' [S, B] arrays -> [B] arrays."""
    k = onp.argmin(m["scd"], axis=0)[None]                     # [1, B]
    return {key: onp.take_along_axis(v, k, axis=0)[0] for key, v in m.items()}


def summarise(m):
    """The figures of per-shape arrays [B]: SCD, PA (Eq. 16) and CA (Eq. 17) as means over the shapes (CA's over those
    with contact pairs), and the rotation error, the mean over the parts of a shape, then over the shapes."""
    return {"SCD": float(onp.mean(m["scd"])), "PA": 100 * float(onp.mean(part_accuracy(m["right"], m["parts"]))),
            "CA": 100 * float(onp.nanmean(connectivity_accuracy(m["kept"], m["pairs"]))) if m["pairs"].any()
            else onp.nan, "rotation_error": float(onp.mean(m["rot"] / m["parts"])), "shapes": len(m["scd"])}


def in_batches(shapes, batch_size):
    """The shapes' positions in consecutive batches of batch_size, and no per-shape field."""
    return [onp.arange(len(shapes))[k:k + batch_size] for k in range(0, len(shapes), batch_size)], {}


class Protocol(typing.NamedTuple):
    """How evaluate scores a split; §4.3's by default (PAPER_PROTOCOL), appendix C's RELEASE_PROTOCOL the release's."""
    name: str = "paper"
    batch_size: int = 16
    batches: typing.Callable = in_batches         # (shapes, batch_size) -> (positions per batch, per-shape fields)
    truth: typing.Callable = matched_truth        # (poses [S, B, P, 7], batch, config) -> ground truth [S B, P, 7]
    scd: typing.Callable = shape_loss             # SCD = d_c(S, S*) as L_s (Eq. 15): (pred, gt, pcs, valid) -> [B]
    contacts: typing.Callable = contact_counts    # (pred, contact_points, valid) -> (kept [B], pairs [B])
    best: typing.Callable = closest_sample        # (sample_metrics' [S, B] arrays, batch_size) -> [B] arrays
    summarise: typing.Callable = summarise        # ([B] arrays) -> the figures


PAPER_PROTOCOL = Protocol()


def sample_metrics(poses, batch, config, protocol=PAPER_PROTOCOL):
    """Per-sample, per-shape metric parts of poses [S, B, P, 7] -> dict of [S, B] arrays: scd; right and parts
    (Eq. 16); kept and pairs (Eq. 17); rot, the rotation errors summed over the parts."""
    tiled = tile_batch(batch, len(poses))
    flat, pcs, valid = poses.reshape((-1,) + poses.shape[2:]), tiled["part_pcs"], tiled["part_valids"]
    gt = protocol.truth(poses, batch, config)
    kept, pairs = protocol.contacts(flat, tiled["contact_points"], valid)
    m = {"scd": protocol.scd(flat, gt, pcs, valid), "right": part_correct(flat, gt, pcs, valid).sum(1),
         "parts": valid.sum(1), "kept": kept, "pairs": pairs, "rot": (rotation_error(flat, gt) * valid).sum(1)}
    return {k: v.reshape(len(poses), -1) for k, v in m.items()}


def evaluate(params, shapes, config, samples=10, protocol=PAPER_PROTOCOL, seed=0, batch_size=None, predict=None,
             model=PAPER_MODEL):
    """SCD, PA, CA and the rotation error of `shapes`: "best" of E = `samples` noise samples per shape, as
    protocol.best chooses, and "single" (the first sample). predict(batch) -> [B, P, 7] replaces the network (one
    sample). Batches of batch_size (default: the protocol's), as protocol.batches groups the shapes.
    NOTE: paper: E not given; here: E = 10, as B-DGL's test code."""
    batch_size = batch_size or protocol.batch_size
    groups, per_shape = protocol.batches(shapes, batch_size)
    rng, parts = onp.random.default_rng(seed), []
    for g in filter(len, groups):
        batch = make_batch([shapes[k] for k in g], max_parts=config.max_parts, dtype=config.dtype)
        poses = (predict_samples(params, batch, config, sample_noise(rng, config, samples, batch, model), model)
                 if predict is None else predict(batch)[None])
        parts.append(sample_metrics(poses, batch, config, protocol))
    m = {k: onp.concatenate([p[k] for p in parts], axis=1) for k in parts[0]}
    m.update({k: onp.tile(v, (len(m["scd"]), 1)) for k, v in per_shape.items()})   # [S, B], as every field
    return {"best": protocol.summarise(protocol.best(m, batch_size)), "single": protocol.summarise(
            {k: v[0] for k, v in m.items()}), "samples": len(m["scd"]), "shapes": m["scd"].shape[1],
            "of_shapes": len(shapes), "batch_size": batch_size, "protocol": protocol.name}


# ======================================================================================
# APPENDIX A  PARAMETERS, DATA FILES AND CHECKPOINTS (not in the paper)
# The prepared PartNet layout, read safely and validated:
#   <data_dir>/<Category>.<split>.npy, shape_data/<id>_level<L>.npy (a pickled dict),
#   contact_points/pairs_with_contact_points_<id>_level<L>.npy (P, P, 4)
# ======================================================================================

# ---- Parameters (PyTorch's default init) and Adam's state ----------------------------
def init_linear(rng, n_in, n_out, dtype):
    """One dense layer {"W": [n_in, n_out], "b": [n_out]}, PyTorch's default uniform init."""
    bound = 1.0 / onp.sqrt(n_in)
    return {"W": rng.uniform(-bound, bound, (n_in, n_out)).astype(dtype),
            "b": rng.uniform(-bound, bound, n_out).astype(dtype)}


def init_mlp(rng, widths, dtype):
    """A list of dense layers through `widths` = (in, hidden..., out)."""
    return [init_linear(rng, a, b, dtype) for a, b in zip(widths[:-1], widths[1:])]


def init_gru(rng, n_in, hidden, dtype):
    """PyTorch nn.GRU layout: rows of W_ih [3H, D], W_hh [3H, H] in gate order r, z, n."""
    bound = 1.0 / onp.sqrt(hidden)
    u = lambda *s: rng.uniform(-bound, bound, s).astype(dtype)
    return {"W_ih": u(3 * hidden, n_in), "W_hh": u(3 * hidden, hidden), "b_ih": u(3 * hidden), "b_hh": u(3 * hidden)}


def init_iteration(rng, c, t, extra_inputs=0):
    """The weights of graph-learning iteration t (f_feat and f_rel are unused at t = 0); extra_inputs
    widens f_pose's input (a variant's noise, appendix C).
    NOTE: paper: f_feat and f_concat written without t; release: one of each, shared; here: each iteration's own."""
    F, H, dt = c.feat_dim, c.hidden_dim, c.dtype
    it = {"f_edge": init_mlp(rng, (2 * F,) + c.edge_widths + (F,), dt),
          "gru_fwd": init_gru(rng, 2 * F, H, dt), "gru_bwd": init_gru(rng, 2 * F, H, dt),
          "f_concat": init_linear(rng, 2 * H, F, dt),
          "f_pose": init_pose_head(rng, 2 * F + 7 + c.max_parts + extra_inputs, c)}
    if t > 0:
        it["f_feat"] = init_mlp(rng, (7,) + c.feat_widths, dt)
        it["f_rel"] = init_mlp(rng, (2 * c.feat_widths[-1],) + c.rel_widths + (1,), dt)
    return it


def init_pose_head(rng, n_in, c):
    """f_pose: a hidden layer, then the translation and quaternion heads."""
    return {"hidden": init_linear(rng, n_in, c.pose_width, c.dtype),
            "trans": init_linear(rng, c.pose_width, 3, c.dtype),
            "quat": init_linear(rng, c.pose_width, 4, c.dtype)}


def init_params(config, seed=0):
    """All weights in one nested dict: {"pointnet": [...], "iters": [iteration 0, 1, 2]} for RGL-NET
    (init_network, appendix C: the weights after the PointNet's, a baseline's or the release's own)."""
    rng, c = onp.random.default_rng(seed), config
    params = {"pointnet": init_mlp(rng, (3,) + c.pointnet_widths + (c.feat_dim,), c.dtype)}
    return {**params, **init_network(config, rng)}


def adam_init(flat):
    """Adam's state for the flat parameter vector: zero moments, step 0."""
    return {"m": onp.zeros_like(flat), "v": onp.zeros_like(flat), "step": 0}


def adam_step(x, g, state, config):
    """One Adam step, train's optimiser_step: weight decay (L2 added to the gradient as torch's Adam, as released, or
    decoupled as AdamW's), gradient-norm clipping, lr x lr_decay every decay_every steps. x, g flat [D]; state: m, v,
    step.
    NOTE: paper: not stated; release: no clipping; here: the gradient's norm clipped to clip_norm."""
    g = g * min(1.0, config.clip_norm / (onp.linalg.norm(g) + 1e-12))   # clip the loss gradient,
    g = g + config.weight_decay * x * (not config.decoupled_decay)      # then L2, as torch's Adam adds it
    t = state["step"] + 1
    m = 0.9 * state["m"] + 0.1 * g
    v = 0.999 * state["v"] + 0.001 * g * g
    lr = config.lr * config.lr_decay ** (state["step"] // config.decay_every)
    decay = lr * config.weight_decay * x * config.decoupled_decay              # AdamW: x -= lr wd x
    x = x - lr * (m / (1 - 0.9 ** t)) / (onp.sqrt(v / (1 - 0.999 ** t)) + 1e-8) - decay
    return x, {"m": m, "v": v, "step": t}


# ---- Data files ----------------------------------------------------------------------
class DataError(ValueError):
    """Bad input (a file, a flag); the message names it, what was expected and what was found."""


NUMERIC = "biuf"        # the dtype kinds a shape file's arrays may have


@contextlib.contextmanager
def reading(path, what):
    """Yields pathlib.Path(path), a DataError if it is missing or a directory; inside the block,
    a failure to read it as `what` is one DataError naming it."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: {'expected a file, found a directory' if path.is_dir() else 'file not found'}")
    try:
        yield path
    except DataError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, OverflowError, KeyError,
            AttributeError, IndexError, OSError, MemoryError, zipfile.BadZipFile) as err:
        first = str(err).split(". ")[0]                        # not numpy's "load it unsafely" advice
        raise DataError(f"{path}: not a readable {what} ({type(err).__name__}: {first})") from None


class SafeUnpickler(pickle._Unpickler):
    """Admits only what np.save of a dict of arrays, lists, numbers and strings contains; the
    rest is refused before it runs: no global but numpy's array, dtype and scalar reconstruction
    (each wrapped to build only plain numeric arrays), no dtype or array state with fields,
    sub-arrays or object data (numpy's known pickle exploits; the pure-Python unpickler, so its
    BUILD step is checked too). What it builds is bounded: dict keys are strings (hashing a deep
    tuple overflows the C stack), no sets, and load() refuses deep nesting and shared-reference bombs."""
    dispatch = dict(pickle._Unpickler.dispatch)
    NDARRAY = ("numpy.ndarray",)                               # a token, not callable
    MAX_DEPTH = 32                                             # a shape file nests 5 deep at most
    WHAT = "numeric numpy arrays, dtypes and builtin containers in a shape file"

    def __init__(self, file, path):
        super().__init__(file)
        self.path, self.budget = path, path.stat().st_size

    def load(self):
        """The object, refused if it nests deeper than MAX_DEPTH or holds more elements than the
        file has bytes (each costs a pickle a byte or more), shared references counted in full."""
        obj = super().load()
        todo, budget = [(obj, 0)], self.budget
        while todo:
            x, depth = todo.pop()
            budget -= 1 + (x.size if isinstance(x, onp.ndarray) else 0)
            if depth > self.MAX_DEPTH or budget < 0:
                self.refuse(f"containers nested deeper than {self.MAX_DEPTH}" if depth > self.MAX_DEPTH else
                            f"more elements than the file's {self.budget} bytes (shared references)")
            items = (x.values() if isinstance(x, dict) else x if isinstance(x, (list, tuple))
                     else x.ravel() if isinstance(x, onp.ndarray) and x.dtype.hasobject else ())
            todo.extend((y, depth + 1) for y in items)
        return obj

    def refuse(self, what):
        raise DataError(f"{self.path}: refused to unpickle {what}: only {self.WHAT} are allowed")

    def find_class(self, module, name):
        module = module.replace("numpy.core.", "numpy._core.")  # files written by numpy < 2
        allowed = {("numpy._core.multiarray", "_reconstruct"): self.reconstruct,
                   ("numpy._core.multiarray", "scalar"): self.scalar,
                   ("numpy", "ndarray"): self.NDARRAY, ("numpy", "dtype"): self.dtype}
        if (module, name) not in allowed:
            self.refuse(f"{module}.{name}")
        return allowed[module, name]

    def reconstruct(self, cls, shape, typecode):
        if cls is not self.NDARRAY or shape != (0,):                # as ndarray.__reduce__ writes it
            self.refuse(f"an array of class {cls!r} and shape {shape!r}")
        return onp._core.multiarray._reconstruct(onp.ndarray, shape, typecode)

    def dtype(self, spec, align=False, copy=False):
        if not (isinstance(spec, str) and spec[:1] in tuple(NUMERIC + "O") and spec[1:].isdigit()):
            self.refuse(f"dtype {spec!r}")
        return onp.dtype(spec, align, copy)

    def scalar(self, dtype, data):
        if not (isinstance(dtype, onp.dtype) and dtype.kind in NUMERIC and isinstance(data, bytes)):
            self.refuse(f"a scalar of dtype {dtype!r}")
        return onp._core.multiarray.scalar(dtype, data)

    def load_build(self):
        obj, state = self.stack[-2], self.stack[-1]
        if isinstance(obj, onp.dtype) and not (isinstance(state, tuple) and len(state) == 8
                                               and state[2] is None and state[3] is None and state[4] is None):
            self.refuse("a dtype with fields or sub-arrays")
        if isinstance(obj, onp.ndarray) and not (
                isinstance(state, tuple) and len(state) == 5 and isinstance(state[2], onp.dtype)
                and (state[2].kind in NUMERIC and isinstance(state[4], bytes)
                     or state[2].kind == "O" and state[1] == () and isinstance(state[4], list)
                     and len(state[4]) == 1)):
            self.refuse("an array state other than numeric data (or one object at the top)")
        super().load_build()
    dispatch[pickle.BUILD[0]] = load_build

    def string_keys(op, keys):
        """The opcode op, once the dict keys it is about to hash (keys(stack)) are strings."""
        def load(self):
            if not all(isinstance(k, str) for k in keys(self.stack)):
                self.refuse("a dict key that is not a string")
            op(self)
        return load
    dispatch[pickle.SETITEM[0]] = string_keys(dispatch[pickle.SETITEM[0]], lambda stack: stack[-2:-1])
    dispatch[pickle.SETITEMS[0]] = string_keys(dispatch[pickle.SETITEMS[0]], lambda stack: stack[::2])
    dispatch[pickle.DICT[0]] = string_keys(dispatch[pickle.DICT[0]], lambda stack: stack[::2])
    for op in (pickle.EMPTY_SET, pickle.FROZENSET, pickle.ADDITEMS):
        dispatch[op[0]] = lambda self: self.refuse("a set")
    del string_keys, op


def read_npy(path):
    """np.load without allow_pickle: plain arrays as they are, object arrays (the pickled shape
    dicts) through SafeUnpickler, a 0-d object array as its item. An unreadable file is a DataError."""
    with reading(path, ".npy file") as path, open(path, "rb") as f:
        version = onp.lib.format.read_magic(f)
        shape, _, dtype = (onp.lib.format.read_array_header_1_0 if version == (1, 0)
                           else onp.lib.format.read_array_header_2_0)(f)
        if not dtype.hasobject:
            data = path.stat().st_size - f.tell()
            expect(math.prod(shape) * dtype.itemsize <= data, path, "<header>",
                   f"an array of at most the file's {data} bytes", f"shape {shape} of {dtype}")
            f.seek(0)
            return onp.load(f, allow_pickle=False)
        obj = SafeUnpickler(f, path).load()
    return obj.item() if isinstance(obj, onp.ndarray) and obj.shape == () else obj


def expect(ok, path, field, expected, found):
    """Raise one DataError naming the file, the field, what was expected and what was found."""
    if not ok:
        raise DataError(f"{path}: field '{field}': expected {expected}, found {found}")


def as_array(raw, path, field, trailing):
    """raw field -> finite float64 array [P, *trailing] (None = any size, at least 1)."""
    try:
        a = onp.asarray(raw)
    except (ValueError, TypeError) as err:
        raise DataError(f"{path}: field '{field}': expected an array, found {type(raw).__name__} ({err})") from None
    fits = a.ndim == 1 + len(trailing) and all(t == s if t else s > 0 for t, s in zip(trailing, a.shape[1:]))
    expect(fits, path, field, f"shape (P, {', '.join('N' if t is None else str(t) for t in trailing)})",
           f"shape {a.shape}")
    expect(a.dtype.kind in NUMERIC, path, field, "numbers", f"dtype {a.dtype}")
    expect(onp.all(onp.abs(a) <= onp.finfo(onp.float32).max), path, field, "finite values (in float32 too)",
           "NaN or inf (as float32)")
    return a.astype("float64")


SHAPE_FIELDS = {"part_pcs": (None, 3), "part_poses": (7,), "part_ids": (), "geo_part_ids": ()}  # sym: not read


def index_path(data_dir, category, split):
    """<data_dir>/<Category>.<split>.npy, or an error listing what data_dir holds."""
    path = pathlib.Path(data_dir) / f"{category}.{split}.npy"
    if not path.parent.is_dir():
        raise DataError(f"--data-dir {data_dir}: no such directory")
    if not path.is_file():
        found = sorted(p.name[:-4] for p in pathlib.Path(data_dir).glob("*.*.npy"))
        raise DataError(f"{path}: no such category/split; {data_dir} holds: {', '.join(found) or 'none'}")
    return path


def load_split(data_dir, category, split, level=3, max_parts=20, n_points=None, seed=0, skip_bad=False):
    """One split of the prepared PartNet data -> list of shape records (load_shape). Shapes over
    max_parts are skipped and counted, as the release does; n_points subsamples each part's points
    (seeded). A bad shape stops the load with a DataError, or with skip_bad is reported and left out.
    Each record's "index" = (its position in the index, the index length, the skipped positions): release_batches."""
    path = index_path(data_dir, category, split)
    ids = onp.asarray(read_npy(path))
    expect(ids.ndim == 1 and ids.dtype.kind in "iu", path, "<index>", "a 1-D array of shape ids",
           f"shape {ids.shape}, dtype {ids.dtype}")
    shapes, too_big, bad, renormed = [], [], 0, 0
    for k, sid in enumerate(ids):
        try:
            rec, fixed = load_shape(data_dir, sid, level)
            rec["index"], rec["split"] = (k, len(ids), too_big), split     # too_big: filled by the loop's end
            if len(rec["part_pcs"]) > max_parts:
                too_big.append(k)
                continue
            if n_points:
                rec["part_pcs"] = subsample_points(rec["part_pcs"], n_points, seed + int(sid), f"shape {sid}")
            renormed += fixed
            shapes.append(rec)
        except DataError as err:
            if not skip_bad:
                raise
            print(f"skipping bad shape: {err}")
            bad += 1
    print(f"{category}.{split}: {len(shapes)} shapes loaded, {len(too_big)} skipped with more than "
          f"{max_parts} parts, {bad} bad" + (f", {renormed} with quaternions renormalised "
                                            "(|norm - 1| <= 1e-3)" if renormed else ""))
    return shapes


def load_shape(data_dir, shape_id, level=3):
    """One shape's record, validated, and whether its quaternions were renormalised. The record:
    part_pcs [P, N, 3], part_poses [P, 7], part_ids [P], geo_part_ids [P], contact_points [P, P, 4], shape_id."""
    root = pathlib.Path(data_dir)
    path = root / "shape_data" / f"{shape_id}_level{level}.npy"
    contact_path = root / "contact_points" / f"pairs_with_contact_points_{shape_id}_level{level}.npy"
    raw, contacts = read_npy(path), read_npy(contact_path)
    expect(isinstance(raw, dict), path, "<file>", "a dict of fields", type(raw).__name__)
    for k in SHAPE_FIELDS:
        expect(k in raw, path, k, "the field to be present", f"keys {sorted(raw)}")
    rec = {k: as_array(raw[k], path, k, t) for k, t in SHAPE_FIELDS.items()}
    big = onp.finfo(onp.float32).max ** 0.25 / 1000     # training's gradient grows as x^2, clipping squares it:
    for k, x in (("part_pcs", rec["part_pcs"]), ("part_poses", rec["part_poses"][:, :3])):   # 1e9 overflowed
        expect(abs(x).max() <= big, path, k, f"|coordinates| <= {big:.2g} (training within float32)",
               f"{abs(x).max():.3g}")
    P = len(rec["part_pcs"])
    expect(P >= 2, path, "part_pcs", "at least 2 parts", f"{P}")
    for k in SHAPE_FIELDS:
        expect(len(rec[k]) == P, path, k, f"{P} parts (as part_pcs)", f"{len(rec[k])}")
    rec["contact_points"] = as_array(contacts, contact_path, "contact_points", (P, 4))
    expect(len(rec["contact_points"]) == P, contact_path, "contact_points", f"shape ({P}, {P}, 4)",
           f"shape {rec['contact_points'].shape}")
    flags = rec["contact_points"][..., 0]
    expect(onp.all((flags == 0) | (flags == 1)), contact_path, "contact_points[..., 0]",
           "flags in {0, 1}", f"values {onp.unique(flags)[:5]}")
    norm = onp.linalg.norm(rec["part_poses"][:, 3:], axis=1)
    off = onp.abs(norm - 1)
    expect(off.max() <= 1e-3, path, "part_poses", "unit quaternions (|norm - 1| <= 1e-3)",
           f"a norm of {norm[off.argmax()]:.6f}")
    fixed = off.max() > 1e-6                                   # beyond float32 rounding
    if fixed:
        rec["part_poses"][:, 3:] /= norm[:, None]
    for k in ("part_ids", "geo_part_ids"):
        expect(onp.all(rec[k] == onp.round(rec[k])), path, k, "integer ids", f"{rec[k][:5]}")
        rec[k] = rec[k].astype(int)
    rec["shape_id"] = int(shape_id)
    return rec, fixed


def subsample_points(part_pcs, n_points, seed, who):
    """n_points of each part's points without replacement: [P, N, 3] -> [P, n_points, 3]; fewer than
    n_points points are a DataError naming `who` (the shape, or the flag that chose it)."""
    expect(n_points <= part_pcs.shape[1], who, "part_pcs", f"at least n_points = {n_points} points per part",
           part_pcs.shape[1])
    rng = onp.random.default_rng(seed)
    idx = onp.stack([rng.choice(part_pcs.shape[1], n_points, replace=False) for _ in part_pcs])
    return onp.take_along_axis(part_pcs, idx[:, :, None], axis=1)


# ---- Missing parts (§4.5), part orders (Table 4 of §4.8) ---------------------------
def part_volumes(shape):
    """Axis-aligned box volume of each part's canonical points: [P]."""
    pcs = shape["part_pcs"]
    return onp.prod(pcs.max(1) - pcs.min(1), axis=1)


def breadth_first(adjacent, start):
    """Breadth-first order over a boolean adjacency [n, n] from `start`, then on from the first
    unvisited node in stored order while any is left."""
    order, seen = [start], onp.zeros(len(adjacent), bool)
    seen[start] = True
    for node in order:                                         # order grows while it is read: it is the queue
        nxt = onp.flatnonzero(adjacent[node] & ~seen)
        if len(nxt) == 0 and node == order[-1] and not seen.all():
            nxt = onp.flatnonzero(~seen)[:1]                   # the queue is empty: the first unvisited node
        seen[nxt] = True
        order.extend(int(n) for n in nxt)
    return onp.array(order)


def group_connectivity(shape, touch, rng):
    """Breadth first over the groups of equivalent parts (linked where members touch), from a
    random group; each group's parts in stored order."""
    groups = onp.unique(shape["geo_part_ids"])
    member = shape["geo_part_ids"][None, :] == groups[:, None]       # [G, P]
    linked = (member.astype(int) @ touch @ member.T.astype(int)) > 0   # [G, G]
    group_order = breadth_first(linked, int(rng.integers(len(groups))))
    return onp.concatenate([onp.flatnonzero(member[g]) for g in group_order])


# Table 4's orders: f(shape, touch [P, P] bool, rng) -> [P] ints. They read the ground truth
# (poses or contacts), as the paper's ablation does; "stored" is the file's order. The data is y-up.
ORDERS = {"stored": lambda shape, touch, rng: onp.arange(len(shape["part_pcs"])),
          "top-down": lambda shape, touch, rng: onp.argsort(-shape["part_poses"][:, 1], kind="stable"),
          "bottom-up": lambda shape, touch, rng: onp.argsort(shape["part_poses"][:, 1], kind="stable"),
          "volume": lambda shape, touch, rng: onp.argsort(part_volumes(shape), kind="stable"),
          "group-connectivity": group_connectivity,
          "part-connectivity":
              lambda shape, touch, rng: breadth_first(touch, int(rng.integers(len(shape["part_pcs"])))),
          "central-connectivity": lambda shape, touch, rng: breadth_first(touch, int(onp.argmax(touch.sum(1)))),
          "random": lambda shape, touch, rng: rng.permutation(len(shape["part_pcs"]))}


def order_parts(shape, method="stored", seed=0):
    """A permutation of the shape's parts for the GRU to walk (ORDERS[method]). [P] ints."""
    if method not in ORDERS:
        raise ValueError(f"unknown order {method!r}; choose one of {tuple(ORDERS)}")
    return ORDERS[method](shape, shape["contact_points"][..., 0] > 0, onp.random.default_rng(seed))


def in_order(shapes, order, seed):
    """The shapes with each one's parts put in `order` (ORDERS) for the GRU to walk, shape k drawn with seed + k."""
    return [select_parts(s, order_parts(s, order, seed + k)) for k, s in enumerate(shapes)]


def select_parts(shape, keep):
    """The shape record restricted (and reordered) to the part indices `keep` (shape_id, index and split kept)."""
    per_part = {k: v[keep] for k, v in shape.items() if k not in ("shape_id", "index", "split", "contact_points")}
    return {**shape, **per_part, "contact_points": shape["contact_points"][keep][:, keep]}


def drop_smallest_parts(shape, fraction):
    """§4.5's missing parts: whole groups of equivalent parts are deleted, smallest first (a
    group's volume is its smallest part's box volume), while fewer than fraction x P are gone;
    a group that would leave fewer than 2 parts is kept instead."""
    P, vol, geo = len(shape["part_pcs"]), part_volumes(shape), shape["geo_part_ids"]
    groups = sorted(onp.unique(geo), key=lambda g: vol[geo == g].min())
    gone = onp.zeros(P, bool)
    for g in groups:
        if gone.sum() >= fraction * P or P - gone.sum() - (geo == g).sum() < 2:
            break
        gone |= geo == g
    return select_parts(shape, onp.flatnonzero(~gone))


# ---- Checkpoints: atomic writes, resume checks, SIGINT / SIGTERM ---------------------
def atomic_write(path, write):
    """Call write(file) on a temporary file beside `path`, then rename it into place. On any
    failure the temporary file is removed; an OSError becomes a DataError naming `path`."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except OSError as err:
        raise DataError(f"{path}: cannot write it ({err.strerror or err})") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def write_json(path, obj):
    atomic_write(path, lambda f: f.write(json.dumps(obj, indent=1).encode()))


def config_to_json(config):
    return json.dumps(dataclasses.asdict(config))


def save_checkpoint(path, flat, opt, run, config, history):
    """checkpoint.npz: parameters, Adam state, step, the run's seed and order (with the step they fix every random
    draw), BLAS thread count, config, history up to the step; atomic, SIGINT / SIGTERM wait for it."""
    upto = {k: [row for row in rows if row[0] <= opt["step"]] for k, rows in history.items()}
    arrays = {"params": flat, "adam_m": opt["m"], "adam_v": opt["v"], "step": onp.array(opt["step"]),
              "run": onp.array(json.dumps({**run, "blas_threads": blas_threads()})),
              "config": onp.array(config_to_json(config)), "history": onp.array(json.dumps(upto))}
    with stop_signals_held():
        atomic_write(path, lambda f: onp.savez(f, **arrays))


def load_checkpoint(path):
    """-> (params, opt, run, config, history). A config field the code does not know, or a
    parameter count that differs from init_params(config)'s, is an error naming it."""
    with reading(path, "checkpoint") as path, onp.load(npz_file(path), allow_pickle=False) as z:
        fields, known = json_field(z, "config", path), {f.name for f in dataclasses.fields(Config)}
        for k in fields:
            expect(k in known, path, k, f"a Config field ({', '.join(sorted(known))})", "an unknown field")
        config = Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})
        flat, unflatten = flatten(init_params(config))
        expect(z["params"].shape == flat.shape, path, "params",
               f"{flat.size} numbers for this config and code", f"{z['params'].size}")
        expect(onp.isfinite(z["params"]).all(), path, "params", "finite numbers", "NaN or inf")
        opt = {"m": z["adam_m"], "v": z["adam_v"], "step": int(z["step"])}
        return unflatten(z["params"]), opt, json_field(z, "run", path), config, json_field(z, "history", path)


def npz_file(path):
    """path if it starts as a zip archive other than PyTorch's; else a DataError saying what its first bytes show."""
    with open(path, "rb") as f:
        head = f.read(512)
    if head.startswith(b"PK\x03\x04"):
        with zipfile.ZipFile(path) as z:                       # a broken one: BadZipFile (numpy's load leaks the file)
            if not any(name.endswith("/data.pkl") for name in z.namelist()):          # torch.save's zip has one
                return path
    legacy = pickle.dumps(0x1950A86A20F9469CFC6C, protocol=2)[:-1]          # torch.save's legacy magic number
    kinds = {b"PK": "a PyTorch checkpoint (a zip archive holding data.pkl)", b"\x89PNG": "a PNG image",
             b"\x93NUMPY": "a .npy array", legacy: "a PyTorch checkpoint (its legacy format)", b"\x80": "a pickle"}
    text = head and not head.translate(None, bytes(range(32, 256)) + b"\t\n\r")            # no control bytes
    what = "text" if text else next((kind for start, kind in kinds.items() if head.startswith(start)), None)
    raise DataError(f"{path}: not an rgl_min checkpoint (.npz, a zip archive)" + (f", but {what}" if what else ""))


def json_field(z, name, path):
    """Field `name` of the checkpoint z, JSON text, parsed; text that is not JSON is a DataError naming it."""
    try:
        return json.loads(str(z[name]))
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: field '{name}': expected JSON, found {err.msg} (character {err.pos})") from None


def config_diff(saved, config):
    """Every Config field whose value differs, named: [f"{field}: {saved's} (this run: {config's})"]."""
    return [f"{f.name}: {getattr(saved, f.name)!r} (this run: {getattr(config, f.name)!r})"
            for f in dataclasses.fields(Config) if getattr(saved, f.name) != getattr(config, f.name)]


def start_run(out_dir, config, run, resume):
    """out_dir's state to train from: (checkpoint path, flat, unflatten, Adam state, history),
    its checkpoint's if resume (an error naming every Config field or run setting that differs
    from this run's), else fresh. Writes config.json once the checks have passed."""
    out = pathlib.Path(out_dir)
    ckpt = out / "checkpoint.npz"
    if resume:
        params, opt, saved_run, saved, history = load_checkpoint(ckpt)
        diff = config_diff(dataclasses.replace(saved, steps=config.steps), config)
        expect(not diff, ckpt, "config", "the same config as this run", "; ".join(diff))
        if saved.steps != config.steps:                       # --resume --steps N: the run goes on to N steps
            expect(config.steps >= opt["step"], ckpt, "step", f"at most --steps = {config.steps}", opt["step"])
            print(f"{ckpt}: at step {opt['step']}; the run's total goes from {saved.steps} to {config.steps} steps")
        threads, now = saved_run.pop("blas_threads", None), blas_threads()
        saved_run["category"] = saved_run.get("category") or run.get("category")   # written before it was stored
        expect(saved_run == run, ckpt, "run", json.dumps(run), json.dumps(saved_run))
        if threads and threads[0] != now[0]:
            print(f"warning: {ckpt} was written with {threads[0]} BLAS threads ({threads[1]}), this run has "
                  f"{now[0]} ({now[1]}): it will not end bit-identical to an uninterrupted run")
    else:
        params, opt, history = init_params(config, run["seed"]), None, {"train": [], "val": []}
        out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", {**dataclasses.asdict(config), "run": run})
    flat, unflatten = flatten(params)
    return ckpt, flat, unflatten, opt or adam_init(flat), history


def run_training(config, train_shapes, val_shapes, out_dir, seed=0, order="stored", resume=False,
                 on_step=None, log_every=10, val_every=100, save_every=None, category=None):
    """train (Part 2) with the functions model_of(config) and optimiser_of(config) choose, and its plumbing: a
    validation line every val_every steps (before the next step); a progress line every log_every steps;
    out_dir/checkpoint.npz (and history) every save_every steps (default a tenth of the run) and at the end, recording
    the run's seed, order and category; resume continues out_dir's checkpoint. Every draw of step s comes from its
    seed and s, so an interrupted (Ctrl-C, SIGTERM) and resumed run ends as one that was not; an interrupted
    validation is redone. A non-finite step leaves the checkpoint of the step before the update that led to it.
    on_step(step, state) after each step. -> (params, history)"""
    run, save_every = {"seed": seed, "order": order, "category": category}, save_every or max(1, config.steps // 10)
    ckpt, flat, unflatten, opt, history = start_run(out_dir, config, run, resume)
    state, model = {"flat": flat, "unflatten": unflatten, "opt": opt, "history": history}, model_of(config)
    kept, start, t0 = [(flat, opt)] * 2, opt["step"], time.time()   # the states before and after the last update
    save = lambda flat, opt: save_checkpoint(ckpt, flat, opt, run, config, history)

    def validation(step):
        if val_shapes and step and (step % val_every == 0 or step == config.steps) and all(
                row[0] != step for row in history["val"]):
            history["val"].append(validate(unflatten(state["flat"]), val_shapes, config, [seed, step], model))

    def after_step(state):
        step, (loss, lt, lr, ls) = state["opt"]["step"], history["train"][-1][1:]
        kept[:] = [kept[1], (state["flat"], state["opt"])]
        if step % save_every == 0:
            save(*kept[1])
        if on_step:
            on_step(step, state)
        if step % log_every == 0 or step == config.steps:
            rate = (step - start) / (time.time() - t0)
            print(f"step {step:5d}  loss {loss:.4f}  L_t {lt:.4f}  L_r {lr:.4f}  L_s {ls:.4f}  {rate:.3g} steps/s"
                  f"  {(config.steps - step) / rate:.0f} s left")
        validation(step)
    arrange = None if order == "stored" else lambda shapes, s: in_order(shapes, order, s)
    with on_stop_signals(stop_training):
        try:
            validation(opt["step"])                            # a resumed run's interrupted validation
            train(config, train_shapes, state, optimiser_of(config), seed, arrange, after_step, model)
        except FloatingPointError as err:                      # the update before this step led here: undo it
            save(*kept[0])
            raise FloatingPointError(f"step {kept[1][1]['step'] + 1}: {err}; {ckpt} holds the parameters after "
                                     f"step {kept[0][1]['step']}, before the update that led to it") from None
        except KeyboardInterrupt:
            save(*kept[1])
            print(f"interrupted at step {kept[1][1]['step']}: checkpoint written to {ckpt}; continue with --resume")
            raise
    save(*kept[1])
    return unflatten(kept[1][0]), history


def validate(params, shapes, config, seed, model=PAPER_MODEL):
    """A short validation line: the loss and PA / CA / SCD of one sample per val shape."""
    batch = make_batch(shapes, max_parts=config.max_parts, dtype=config.dtype)
    loss = mon_loss(params, batch, config, sample_noise(onp.random.default_rng(seed), config, 1, batch, model),
                    model=model)
    m = evaluate(params, shapes, config, samples=1, seed=seed, model=model)["single"]
    print(f"  val: loss {loss:.4f}  PA {m['PA']:.1f}%  CA {m['CA']:.1f}%  SCD (shape Chamfer distance) {m['SCD']:.4f}")
    return [seed[-1], float(loss), m["PA"], m["CA"], m["SCD"]]


def blas_threads():
    """[count, where from] of the BLAS threads: OPENBLAS_NUM_THREADS or OMP_NUM_THREADS if
    set, else os.cpu_count() (OpenBLAS's default). Results differ with the count."""
    name = next((n for n in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS") if os.environ.get(n, "").isdigit()), None)
    return [int(os.environ[name]), name] if name else [os.cpu_count(), "os.cpu_count()"]


@contextlib.contextmanager
def on_stop_signals(handler):
    """Inside the block SIGINT and SIGTERM call handler(signum, frame); then the old handlers."""
    old = [signal.signal(s, handler) for s in STOP_SIGNALS]
    try:
        yield
    finally:
        for s, h in zip(STOP_SIGNALS, old):
            signal.signal(s, h)


@contextlib.contextmanager
def one_blas_thread():
    """Inside the block, processes started get one BLAS thread (their environment's OPENBLAS/OMP/MKL_NUM_THREADS);
    after it, this process's environment as it was."""
    saved = dict(os.environ)
    os.environ.update(dict.fromkeys(("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"), "1"))
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


@contextlib.contextmanager
def stop_signals_held():
    """Inside the block SIGINT and SIGTERM wait; after it, the first one caught acts as it would have.
    Around a checkpoint's write, and around scipy's threaded k-d tree query (nearest_valid): a
    KeyboardInterrupt in the join of its threads left them running, and at exit they read the freed tree."""
    caught = []
    with on_stop_signals(lambda signum, frame: caught.append(signum)):
        yield
    for signum in caught[:1]:
        signal.raise_signal(signum)                            # now as it would have acted


def stop_training(signum, frame):
    """SIGINT or SIGTERM while training: stop as Ctrl-C does (KeyboardInterrupt), and ignore
    any further one, so that the checkpoint train then writes cannot be cut short."""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    raise KeyboardInterrupt


# ---- Torch checkpoints: read and write without torch ---------------------------------
class TorchUnpickler(SafeUnpickler):
    """SafeUnpickler for torch.save's pickles: also, by name, torch's tensor rebuild, its storage types and an empty
    OrderedDict (nothing of torch imported or run). A storage is a 1-D array that read_torch fills (its location,
    "cuda:0" too, is not read: CPU); a tensor, a read-only view of it."""
    WHAT = "tensors, OrderedDicts and builtin containers in a torch checkpoint"
    STORAGES = {"Float": "<f4", "Double": "<f8", "Half": "<f2", "Long": "<i8", "Int": "<i4", "Byte": "u1", "Bool": "?"}

    def __init__(self, file, path):
        super().__init__(file, path)
        self.storages = {}

    def find_class(self, module, name):
        if module == "torch" and name.endswith("Storage") and name[:-7] in self.STORAGES:
            return onp.dtype(self.STORAGES[name[:-7]])
        known = {("torch._utils", "_rebuild_tensor_v2"): self.tensor, ("collections", "OrderedDict"): self.ordered_dict}
        return known.get((module, name)) or super().find_class(module, name)

    def ordered_dict(self, *args):                             # empty: its items come by SETITEMS, their keys checked
        return self.refuse("an OrderedDict built from arguments") if args else collections.OrderedDict()

    def persistent_load(self, pid):
        """('storage', dtype, key, location, numel), in the legacy format with a sixth entry, None -> the storage."""
        ok = (type(pid) is tuple and len(pid) in (5, 6) and pid[0] == "storage" and isinstance(pid[1], onp.dtype)
              and type(pid[2]) is str and type(pid[4]) is int and pid[5:] in ((), (None,)))
        if not (ok and 0 <= pid[4] * pid[1].itemsize <= self.budget):
            self.refuse(f"the persistent id {str(pid)[:80]}: not a storage that fits in the file")
        storage = self.storages.setdefault(pid[2], onp.zeros(pid[4], pid[1]))
        if storage.shape != (pid[4],) or storage.dtype != pid[1]:
            self.refuse(f"storage {pid[2]} named twice, the second time as {pid[4]} of {pid[1]}")
        return storage

    def tensor(self, storage, offset, size, stride, requires_grad=False, hooks=None, metadata=None):
        """torch._utils._rebuild_tensor_v2: the view of `storage` at offset with size and stride (in elements)."""
        ok = (isinstance(storage, onp.ndarray) and type(size) is tuple and type(stride) is tuple
              and len(size) == len(stride) and all(type(k) is int and k >= 0 for k in (offset, *size, *stride)))
        if not (ok and (0 in size or offset + sum((n - 1) * s for n, s in zip(size, stride)) < storage.size)):
            self.refuse(f"a tensor of size {str(size)[:40]}, stride {str(stride)[:40]} at {str(offset)[:20]} "
                        "outside its storage")
        return onp.lib.stride_tricks.as_strided(storage[offset:], size, [s * storage.itemsize for s in stride],
                                                writeable=False)


def read_torch(path):
    """A file torch.save wrote -> its object, each tensor a numpy array; torch is never imported. Either format: the
    zip archive (torch >= 1.6: <name>/data.pkl, each storage in <name>/data/<key>), or the legacy file (pickles of
    torch's magic number, 1001, sys_info, the object and its storage keys; then each storage: 8-byte numel, bytes)."""
    with reading(path, "torch checkpoint") as path, open(path, "rb") as f:
        if f.read(4) == b"PK\x03\x04":
            archive = zipfile.ZipFile(f)
            pkl = [n for n in archive.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
            expect(len(pkl) == 1, path, "data.pkl", "one <name>/data.pkl (torch's zip format)", pkl[:3] or "none")
            prefix = pkl[0][:-len("data.pkl")]
            little = prefix + "byteorder" not in archive.namelist() or archive.read(prefix + "byteorder") == b"little"
            expect(little, path, "byteorder", "little (this machine's)", "big")
            unpickler = TorchUnpickler(archive.open(pkl[0]), path)
            obj, stored = unpickler.load(), {}
            for key, storage in unpickler.storages.items():   # the size first: a deflated record could be any size
                info = archive.getinfo(f"{prefix}data/{key}")
                data = archive.read(info) if info.file_size == storage.nbytes else b""
                stored[key] = info.file_size // storage.itemsize, data
        else:
            f.seek(0)
            unpickler = TorchUnpickler(f, path)
            head = [unpickler.load() for _ in range(3)]
            expect(head[:2] == [0x1950a86a20f9469cfc6c, 1001] and isinstance(head[2], dict), path, "<header>",
                   "torch's magic number and protocol 1001 (torch.save's legacy format)", str(head)[:80])
            expect(head[2].get("little_endian"), path, "sys_info", "little-endian (this machine's)", str(head[2])[:80])
            obj, keys = unpickler.load(), unpickler.load()
            expect(isinstance(keys, list) and sorted(keys) == sorted(unpickler.storages), path, "<storage keys>",
                   f"the keys of the object's {len(unpickler.storages)} storages", str(keys)[:80])
            stored = {k: (int.from_bytes(f.read(8), "little"), f.read(unpickler.storages[k].nbytes)) for k in keys}
    for key, storage in unpickler.storages.items():
        numel, data = stored[key]
        expect(numel == storage.size and len(data) == storage.nbytes, path, f"storage {key}",
               f"{storage.size} elements of {storage.dtype}", f"{numel}, {len(data)} bytes read (truncated?)")
        storage[:] = onp.frombuffer(data, storage.dtype)
    return obj


class TorchName(str):                   # a global of torch's, "module\nname\n", which TorchPickler writes by name
    pass


class TorchPickler(pickle._Pickler):
    """data.pkl as torch.save writes it (protocol 2; tested byte for byte): an array as torch._utils.
    _rebuild_tensor_v2 of a storage, its persistent id ('storage', torch.<Type>Storage, key, 'cpu', numel) and its
    bytes appended to self.storages; torch's names written as pickle's GLOBAL, nothing of torch imported."""
    dispatch = dict(pickle._Pickler.dispatch)
    NAMES = {**{onp.dtype(v): TorchName(f"torch\n{k}Storage\n") for k, v in TorchUnpickler.STORAGES.items()},
             "tensor": TorchName("torch._utils\n_rebuild_tensor_v2\n")}

    def __init__(self, file):
        super().__init__(file, protocol=2)
        self.storages = []

    def save_name(self, x):
        self.write(pickle.GLOBAL + x.encode())
        self.memoize(x)
    dispatch[TorchName] = save_name

    def save_tensor(self, x):                                  # REDUCE of the global and its arguments' tuple
        self.storages.append(x.astype(x.dtype.newbyteorder("<")).tobytes())          # C order
        stride = tuple(math.prod(x.shape[k + 1:]) for k in range(x.ndim))           # contiguous, in elements
        self.save(self.NAMES["tensor"])
        self.write(pickle.MARK)
        self.save_pers(("storage", self.NAMES[x.dtype], str(len(self.storages) - 1), "cpu", x.size))
        for arg in (0, x.shape, stride, False, collections.OrderedDict()):
            self.save(arg)
        self.write(pickle.TUPLE)
        self.memoize([])                                       # the tuple's place in the memo, as torch's has it
        self.write(pickle.REDUCE)
        self.memoize(x)
    dispatch[onp.ndarray] = save_tensor


def write_torch(path, state):
    """The dict of arrays `state` as torch.save writes it: a zip of data.pkl, byteorder, data/<key>, version 3."""
    buffer = io.BytesIO()
    pickler = TorchPickler(buffer)
    pickler.dump(collections.OrderedDict(state))
    records = {"data.pkl": buffer.getvalue(), "byteorder": "little",
               **{f"data/{k}": data for k, data in enumerate(pickler.storages)}, "version": "3\n"}

    def write(f):
        with zipfile.ZipFile(f, "w") as archive:
            for name, data in records.items():
                archive.writestr(f"archive/{name}", data)
    atomic_write(path, write)


# RGL-NET's network as released (model_Ours.py at 051f41e) in rgl_min's `--recipe release` params, and B-DGL's
# (hyperplane-lab/Generative-3D-Part-Assembly, exps/Our_Method-dynamic_graph_learning: models/model_dynamic.py, "md",
# and model_dynamic_backup.py, the released checkpoints' names) in rgl_min's model "dgl" (init_dgl, forward_dgl)
BN_EPS = 1e-5                     # nn.BatchNorm1d's default, both releases' (a state_dict does not hold eps)
UNUSED = ("mlp4_", "seq2seqae_4.", "seq2seqae_5.")    # model_Ours.py holds them; its forward pass never runs them
NETWORKS = {"rgl": "model_Ours.py's Network", "dgl": "B-DGL's Network (model_dynamic.py)"}
ALL = slice(None)


def authors_tensors(c, backup=False):
    """Where rgl_min keeps the release's tensors (c.model "rgl": model_Ours.py's; "dgl": B-DGL's, its per-iteration
    modules named mlp3s.{t} as md's, or, backup, mlp3_{t+1} as model_dynamic_backup.py's and model_Ours.py's):
    ([(key, path in params, rows, columns)], [(dense layer, its BatchNorm)]). rgl_min's array is the tensor (a dense
    layer's weight transposed, [in, out]) with its rows and columns in those orders: both read [f_j; f_i] in f_rel;
    RGL-NET reads [m; v] into the GRUs and starts them from [0; z] (rgl_min: [z; 0]), so the GRUs' hidden units, and
    f_concat's inputs, roll by Z in each block of H; B-DGL's f_pose reads [v0; v; onehot; pose; z] (md :274), rgl_min's
    [v; v0; pose; onehot; z] (forward_dgl)."""
    tensors, folds, F, H, P, dgl = [], [], c.feat_dim, c.hidden_dim, len(c.pointnet_widths), c.model == "dgl"
    swap = lambda n: onp.roll(onp.arange(2 * n), n)                                # [x; y] read as [y; x]
    units = lambda n: (onp.arange(n) - c.noise_dim) % H + onp.arange(n) // H * H   # [z; 0] read as [0; z]
    each = (lambda module, t: f"{module}s.{t}") if dgl and not backup else (lambda module, t: f"{module}_{t + 1}")
    M, spans = c.max_parts, lambda *s: onp.concatenate([onp.arange(start, start + n) for start, n in s])
    pose_in = spans((F, F), (0, F), (2 * F + M, 7), (2 * F, M), (2 * F + M + 7, c.part_noise_dim))   # B-DGL's rows

    def dense(module, at, bn=None, order=ALL):
        tensors.extend([(module + ".weight", at + ("W",), order, ALL), (module + ".bias", at + ("b",), ALL, ALL)])
        folds.extend([(at, bn)] * bool(bn))
    for k in range(P + 1):
        dense(f"mlp2.conv{k + 1}" if k < P else "mlp2.mlp1", ("pointnet", k), f"mlp2.bn{k + 1}")
    for k in range(len(c.feat_widths)):
        dense(f"pose_extractor.mlp{k + 1}", ("f_feat", k))                      # the shared f_feat
    if not dgl:
        dense("feature_refiner", ("f_concat",), order=units(2 * H))             # the shared f_concat
    rel = (("f_rel2",), ("f_rel",)) if dgl else (("iters", 1, "f_rel"), ("iters", 2, "f_rel"))   # md :242-245
    for at, module in zip(rel, ("relation_predictor", "relation_predictor_dense")):
        for k in range(len(c.rel_widths) + 1):
            dense(f"{module}.mlp{k + 1}", at + (k,), order=ALL if k else swap(c.feat_widths[-1]))
    for t in range(5 if dgl else c.n_iters):                                    # init_dgl's 5
        for mod, at in (("mlp3", "f_edge"), ("mlp4", "node"))[:1 + dgl]:
            for k in range(len(c.edge_widths) + 1):
                dense(f"{each(mod, t)}.conv{k + 1}", ("iters", t, at, k), f"{each(mod, t)}.bn{k + 1}")
        for module, p in (("mlp", "hidden"), ("trans", "trans"), ("quat", "quat")):
            order = pose_in if dgl and p == "hidden" else ALL
            dense(f"{each('mlp5', t)}.{module}", ("iters", t, "f_pose", p), order=order)
        for d, end in (("gru_fwd", ""), ("gru_bwd", "_reverse"))[:2 * (not dgl)]:
            gru, at = f"seq2seqae_{t + 1}.forward_decoder.gru.", ("iters", t, d)
            tensors += [(f"{gru}{name}_l0{end}", at + (k,), units(3 * H), cols) for k, name, cols in (
                ("W_ih", "weight_ih", swap(F)), ("W_hh", "weight_hh", units(H)), ("b_ih", "bias_ih", ALL),
                ("b_hh", "bias_hh", ALL))]
    return tensors, folds


def authors_config(state, path, noise_dim=None):
    """A release's state_dict -> the Config of the params from_authors maps it to: RGL-NET's `--recipe release` for
    model_Ours.py's (it alone holds feature_refiner, its f_concat) with noise_dim Z as given (its weights do not hold
    it); model "dgl" for B-DGL's (mlp4s.0, or its backup's mlp4_1, and no feature_refiner) with the per-part noise
    width f_pose's input holds beyond [v0; v; onehot; pose], 2F + M + 7 (noise_dim, if given, must agree)."""
    F, M = Config.feat_dim, Config.max_parts
    if "feature_refiner.weight" in state:
        expect(noise_dim is not None, "--noise-dim", "Z", "RGL-NET's noise width (its run's name: -noise-<Z>-)", "none")
        expect(noise_dim <= Config.hidden_dim, "--noise-dim", "Z", f"at most {Config.hidden_dim}", noise_dim)
        return Config(release=tuple(RELEASE_SWITCHES), noise_dim=noise_dim)
    node = next((m for m in ("mlp4s.0", "mlp4_1") if f"{m}.conv1.weight" in state), None)
    expect(node, path, "feature_refiner.weight", "RGL-NET's network (model_Ours.py) or, with mlp4s.0 or mlp4_1, "
           "B-DGL's (model_dynamic.py)", "neither")
    key = node.replace("mlp4", "mlp5") + ".mlp.weight"                       # f_pose's first layer, [512, 555]
    width = getattr(state.get(key), "shape", (0, 0))
    expect(len(width) == 2 and width[1] >= 2 * F + M + 7, path, key, f"[{Config.pose_width}, 2 x {F} + {M} + 7 + Z] "
           "(B-DGL's f_pose at the paper's sizes)", width)
    expect(noise_dim in (None, width[1] - 2 * F - M - 7), "--noise-dim", "Z",
           f"{width[1] - 2 * F - M - 7}, B-DGL's noise width in {path} (or no --noise-dim)", noise_dim)
    return Config(model="dgl", part_noise_dim=width[1] - 2 * F - M - 7)


def at_path(tree, path):
    return functools.reduce(lambda node, k: node[k], path, tree)


def from_authors(state, config, path):
    """model_Ours.py's state_dict -> rgl_min's params (config: `--recipe release`), or B-DGL's, either names, (config:
    model "dgl"), each eval-mode BatchNorm folded into the layer before it: gamma (W x + b - mean) / sqrt(var + eps)
    + beta = s W x + s (b - mean) + beta, s = gamma / sqrt(var + eps) per output. A key missing, of another shape, or
    not the Network's is refused by name."""
    dgl, network = config.model == "dgl", NETWORKS[config.model]
    params, left = init_params(config), {k: v for k, v in state.items() if dgl or not k.startswith(UNUSED)}
    tensors, folds = authors_tensors(config, backup="mlp3_1.conv1.weight" in state)

    def take(key, shape):
        expect(key in left, path, key, f"a tensor of {network}", "none")
        x = onp.asarray(left.pop(key), "float64")
        expect(x.shape == shape, path, key, f"shape {shape} (the paper's sizes)", x.shape)
        return x
    for key, at, rows, cols in tensors:
        shape = at_path(params, at).shape
        if at[-1] == "W":                                      # a dense layer's [out, in] (, 1 in a Conv1d), transposed
            x = take(key, shape[::-1] + (1,) * (".conv" in key)).reshape(shape[::-1]).T
        else:
            x = take(key, shape)
        at_path(params, at[:-1])[at[-1]] = x[rows][..., cols]
    for at, bn in folds:
        p = at_path(params, at)
        n = p["b"].shape
        s = take(bn + ".weight", n) / onp.sqrt(take(bn + ".running_var", n) + BN_EPS)
        p.update(W=p["W"] * s, b=s * (p["b"] - take(bn + ".running_mean", n)) + take(bn + ".bias", n))
        left.pop(bn + ".num_batches_tracked", None)
    expect(not left, path, ", ".join(sorted(left)[:3]), f"only the tensors of {network}", "others")
    return tree_map(lambda x: x.astype(config.dtype), params)


def to_authors(params, config):
    """rgl_min's params -> model_Ours.py's state_dict, which Network.load_state_dict takes (strict=False: the UNUSED
    modules keep their initialisation), or (config model "dgl") model_dynamic.py's (mlp3s.{t} ..., strict), each
    BatchNorm the identity in eval mode (weight 1, bias 0, running mean 0, running variance 1 - eps: sqrt(var + eps)
    = 1, so from_authors gives the params back bit for bit)."""
    state, undo = collections.OrderedDict(), lambda order: order if order is ALL else onp.argsort(order)
    tensors, folds = authors_tensors(config)
    for key, at, rows, cols in tensors:
        x = at_path(params, at)[undo(rows)][..., undo(cols)]
        state[key] = (x.T[..., None] if ".conv" in key else x.T) if at[-1] == "W" else x
    for at, bn in folds:
        one = onp.ones_like(at_path(params, at)["b"])
        state.update({bn + ".weight": one, bn + ".bias": 0 * one, bn + ".running_mean": 0 * one,
                      bn + ".running_var": one - BN_EPS, bn + ".num_batches_tracked": onp.array(0)})
    return state


# ======================================================================================
# APPENDIX B  THE SYNTHETIC DATA GENERATOR (make-data; not in the paper)
# Chairs, tables and lamps from primitives, written in the layout of appendix A. World frame y-up.
# ======================================================================================
N_PTS = 1000
CHAIR_IDS = {"seat": 0, "back": 1, "leg": 2, "arm": 3, "stretcher": 4}
TABLE_IDS = {"top": 0, "leg": 1, "pedestal/base": 2, "apron": 3, "stretcher": 4}
LAMP_IDS = {"base": 0, "pole": 1, "arm": 2, "shade": 3, "bulb": 4}


# -- primitives and their placement
def sample_box(rng, size, n=N_PTS):
    """Surface of an axis-aligned box of full extents size (3,), centred at 0 -> (n, 3)."""
    s = onp.asarray(size, float)
    areas = onp.array([s[1] * s[2], s[0] * s[2], s[0] * s[1]])      # faces normal to x, y, z
    face = rng.choice(3, n, p=areas / areas.sum())
    pts = (rng.random((n, 3)) - 0.5) * s
    pts[onp.arange(n), face] = rng.choice([-0.5, 0.5], n) * s[face]
    return pts


def sample_cylinder(rng, radius, height, n=N_PTS, r_top=None, caps=(True, True)):
    """Surface of a cylinder along y, y in [-h/2, h/2], centred at 0 -> (n, 3): the lateral surface
    and the (bottom, top) discs where caps says so; with r_top a frustum, radius at -h/2, r_top at h/2."""
    r0, r1, h = float(radius), float(radius if r_top is None else r_top), float(height)
    areas = onp.array([onp.pi * (r0 + r1) * onp.hypot(h, r0 - r1),
                      onp.pi * r0 ** 2 * caps[0], onp.pi * r1 ** 2 * caps[1]])
    comp = rng.choice(3, n, p=areas / areas.sum())
    u, phi, w = rng.random(n), rng.uniform(0, 2 * onp.pi, n), rng.random(n)
    # inverse CDF of a density proportional to r(t)
    t = u if abs(r1 - r0) < 1e-12 else (onp.sqrt(r0 ** 2 + u * (r1 ** 2 - r0 ** 2)) - r0) / (r1 - r0)
    rad = onp.where(comp == 0, r0 + (r1 - r0) * t, onp.sqrt(w) * onp.where(comp == 1, r0, r1))
    y = onp.where(comp == 0, t, onp.where(comp == 1, 0.0, 1.0)) * h - h / 2
    return onp.stack([rad * onp.cos(phi), y, rad * onp.sin(phi)], 1)


def place(pts, t, q=None):
    """World points R(q) p + t of local points (n, 3), q a unit quaternion (4,)."""
    return (pts if q is None else quat_rotate(q, pts)) + onp.asarray(t, float)


def rot(axis, angle):
    """The unit quaternion (4,) of a rotation by angle (rad) about an axis (3,)."""
    unit = onp.asarray(axis, float) / onp.linalg.norm(axis)
    return onp.concatenate([[onp.cos(angle / 2)], onp.sin(angle / 2) * unit])


def segment(rng, p0, p1, thick, kind):
    """Bar from p0 to p1 (end faces on them), +y turned onto p1 - p0 by the minimal rotation: kind
    'box' (thick x thick section) or 'cyl' (diameter thick) -> (N_PTS, 3) world points."""
    p0, p1 = onp.asarray(p0, float), onp.asarray(p1, float)
    L = onp.linalg.norm(p1 - p0)
    local = sample_box(rng, (thick, L, thick)) if kind == "box" else sample_cylinder(rng, thick / 2, L)
    d = (p1 - p0) / L
    axis = onp.cross([0.0, 1.0, 0.0], d)
    s, sy = onp.linalg.norm(axis), onp.sign(d[1])                 # along +-y (s = 0): the identity or a half-turn
    q = rot(axis, onp.arctan2(s, d[1])) if s >= 1e-12 else rot([1, 0, 0], onp.pi * (sy < 0))
    return place(local, (p0 + p1) / 2, q)


def vary(rng, x):
    """x times a uniform factor in [0.7, 1.3] (the +-30% proportion variation)."""
    return x * rng.uniform(0.7, 1.3)


def legs(rng, hx, hz, H, thick, kind, splay):
    """Four legs with tops at (+-hx, H, +-hz), feet at y = 0 pushed outward by splay.
    Returns ([(points, "leg")] * 4, [(top, foot)] * 4) in order (-,-), (-,+), (+,-), (+,+)."""
    ends = [(onp.array([sx * hx, H, sz * hz]), onp.array([sx * (hx + splay), 0.0, sz * (hz + splay)]))
            for sx in (-1, 1) for sz in (-1, 1)]
    return [(segment(rng, a, b, thick, kind), "leg") for a, b in ends], ends


def stretchers(rng, ends, fracs, leg_thick, kind, most=4):
    """2-4 (at most `most`) (points, "stretcher") bars between legs (sides, front, back), height fraction in fracs."""
    pairs = [(0, 1), (2, 3), (1, 3), (0, 2)][:min(int(rng.integers(2, 5)), most)]
    frac, thick = rng.uniform(*fracs), leg_thick * rng.uniform(0.4, 0.7)
    at = [a + (b - a) * (1 - frac) for a, b in ends]            # leg axis point at that height
    return [(segment(rng, at[i], at[j], thick, kind), "stretcher") for i, j in pairs]


# -- categories: a maker lists (world points (N_PTS, 3), part name), returns (points list, their *_IDS ids)
def make_chair(rng):
    """Chair: seat, back (solid, or 2-4 slats + rail), 4 legs, optional arms (+ supports), stretchers; 6-14 parts."""
    W, D, T, H = vary(rng, 0.5), vary(rng, 0.48), vary(rng, 0.05), vary(rng, 0.45)
    lt, kind = vary(rng, 0.045), ["box", "cyl"][rng.integers(2)]
    parts = [(place(sample_box(rng, (W, T, D)), (0, H + T / 2, 0)), "seat")]
    inset = lt / 2 + rng.uniform(0, 0.03)
    leg_parts, ends = legs(rng, W / 2 - inset, D / 2 - inset, H, lt, kind, rng.uniform(0, 0.06))
    parts += leg_parts
    BH, bt, tilt = vary(rng, 0.45), vary(rng, 0.04), rng.uniform(0, 0.3)
    pivot, Rb = onp.array([0, H + T, -D / 2 + bt / 2]), rot([1, 0, 0], -tilt)
    if rng.random() < 0.5:                                       # solid back
        back = [sample_box(rng, (W, BH, bt)) + [0, BH / 2, 0]]
    else:                                                        # slats + top rail
        ns, rh, sw = rng.integers(2, 5), vary(rng, 0.08), vary(rng, 0.04)
        xs = onp.linspace(-W / 2 + sw / 2, W / 2 - sw / 2, ns) * rng.uniform(0.6, 1.0)
        back = [sample_box(rng, (sw, BH - rh, bt)) + [x, (BH - rh) / 2, 0] for x in xs]
        back.append(sample_box(rng, (W, rh, bt)) + [0, BH - rh / 2, 0])
    parts += [(place(b, pivot, Rb), "back") for b in back]
    if rng.random() < 0.4:                                       # arms reach into the back
        ah, aw, at = min(vary(rng, 0.22), 0.75 * BH), vary(rng, 0.05), vary(rng, 0.035)
        z0 = -D / 2 - (ah + at / 2) * onp.tan(tilt)
        L = D * rng.uniform(0.7, 0.95) - z0 - D / 2
        support = rng.random() < 0.5
        for sx in (-1, 1):
            x = sx * (W / 2 - aw / 2)
            parts.append((place(sample_box(rng, (aw, at, L)), (x, H + T + ah + at / 2, z0 + L / 2)), "arm"))
            if support:
                parts.append((place(sample_box(rng, (aw, ah, aw)), (x, H + T + ah / 2, z0 + L - aw / 2)), "arm"))
    if rng.random() < 0.5:
        parts += stretchers(rng, ends, (0.15, 0.45), lt, kind, most=14 - len(parts))
    return [p for p, _ in parts], [CHAIR_IDS[name] for _, name in parts]


def make_table(rng):
    """Table: box or round top; 4 legs (optional aprons or stretchers) or pedestal + base."""
    H, T = vary(rng, 0.72), vary(rng, 0.04)
    if rng.random() < 0.35:                                      # round top
        R = vary(rng, 0.45)
        top, hx, hz = sample_cylinder(rng, R, T), R * 0.6, R * 0.6
    else:
        W, D = vary(rng, 1.0), vary(rng, 0.65)
        W, D = (D, W) if rng.random() < 0.5 else (W, D)          # long side along x or z
        top = sample_box(rng, (W, T, D))
        hx, hz = W / 2 - rng.uniform(0.03, 0.12), D / 2 - rng.uniform(0.03, 0.12)
    parts = [(place(top, (0, H + T / 2, 0)), "top")]
    if rng.random() < 0.3:                                       # pedestal + base
        bt, pr = vary(rng, 0.04), vary(rng, 0.05)
        base = (sample_cylinder(rng, vary(rng, 0.25), bt) if rng.random() < 0.5
                else sample_box(rng, (vary(rng, 0.5), bt, vary(rng, 0.5))))
        parts += [(place(base, (0, bt / 2, 0)), "pedestal/base"),
                  (segment(rng, (0, bt, 0), (0, H, 0), 2 * pr, "cyl"), "pedestal/base")]
    else:
        lt, kind, apron = vary(rng, 0.05), ["box", "cyl"][rng.integers(2)], rng.random() < 0.4
        leg_parts, ends = legs(rng, hx, hz, H, lt, kind, 0.0 if apron else rng.uniform(0, 0.05))
        parts += leg_parts
        if apron:
            ah, at = vary(rng, 0.08), 0.02
            for x, z, sx, sz in [(0, -hz, 2 * hx, at), (0, hz, 2 * hx, at), (-hx, 0, at, 2 * hz), (hx, 0, at, 2 * hz)]:
                parts.append((place(sample_box(rng, (sx, ah, sz)), (x, H - ah / 2, z)), "apron"))
        elif rng.random() < 0.5:
            parts += stretchers(rng, ends, (0.1, 0.4), lt, kind)
    return [p for p, _ in parts], [TABLE_IDS[name] for _, name in parts]


def make_lamp(rng):
    """Lamp: base, pole, 0-3 angled arm segments, shade (frustum closed at its narrow end) at the
    end, hanging down (or opening up, 30%) with a random tilt, optional bulb inside; 3-7 parts."""
    bt, pr, br = vary(rng, 0.03), vary(rng, 0.012), vary(rng, 0.12)
    base = (sample_cylinder(rng, br, bt) if rng.random() < 0.6 else sample_box(rng, (2 * br, bt, 2 * br)))
    off = rng.uniform(0, 0.6 * br) * onp.array([onp.cos(a := rng.uniform(0, 2 * onp.pi)), 0, onp.sin(a)])
    end = onp.array([0, bt + vary(rng, 0.45), 0])                  # the pole may sit off-centre
    parts = [(place(base, off + [0, bt / 2, 0]), "base"), (segment(rng, (0, bt, 0), end, 2 * pr, "cyl"), "pole")]
    for _ in range(rng.choice(4, p=[0.3, 0.35, 0.25, 0.1])):
        th, ph = rng.uniform(0.5, 1.8), rng.uniform(0, 2 * onp.pi)
        new = end + vary(rng, 0.25) * onp.array([onp.sin(th) * onp.cos(ph), onp.cos(th), onp.sin(th) * onp.sin(ph)])
        parts.append((segment(rng, end, new, 1.6 * pr, "cyl"), "arm"))
        end = new
    rb, sh = vary(rng, 0.12), vary(rng, 0.18)
    rt = rb * rng.uniform(0.2, 0.45)
    Rs = rot([onp.cos(a := rng.uniform(0, 2 * onp.pi)), 0, onp.sin(a)], rng.uniform(0, 0.4))
    Rs = quat_mul(Rs, rot([1, 0, 0], onp.pi)) if rng.random() < 0.3 else Rs   # uplighter: opening up (then Rs)
    shade = sample_cylinder(rng, rb, sh, r_top=rt, caps=(False, True))
    parts.append((place(shade - [0, sh / 2, 0], end, Rs), "shade"))
    if rng.random() < 0.5:                                       # bulb: a sphere's surface, normalised Gaussians
        r, g = rt * rng.uniform(0.7, 1.0), rng.normal(size=(N_PTS, 3))
        parts.append((place(r * g / onp.linalg.norm(g, axis=1, keepdims=True) - [0, r, 0], end, Rs), "bulb"))
    return [p for p, _ in parts], [LAMP_IDS[name] for _, name in parts]


MAKERS = {"Chair": make_chair, "Table": make_table, "Lamp": make_lamp}


# -- shape record
def min_area_angle(xy, centre, span, steps):
    """(angle in centre +- span minimising the bounding-rectangle area of 2-D points xy (n, 2),
    that area); only the convex hull of xy matters."""
    th = centre + onp.linspace(-span, span, steps)[:, None]
    u = onp.cos(th) * xy[:, 0] + onp.sin(th) * xy[:, 1]            # (steps, n)
    v = -onp.sin(th) * xy[:, 0] + onp.cos(th) * xy[:, 1]
    area = onp.ptp(u, 1) * onp.ptp(v, 1)
    return th[onp.argmin(area), 0], area.min()


def canonicalize_part(world_pts):
    """World points (n, 3) -> (canonical points (n, 3) float64, pose (7,) = centre, quat wxyz): world = R(q) canon + c.
    PCA axes by decreasing variance, then (deviation from plain PCA, so identical parts get equal box sizes) each
    axis pair rotated in its plane towards the minimum-area box (a coarse +-45 deg step only if it shrinks the area
    by > 10%, e.g. square sections; then +-1 deg fine); axes re-sorted by variance, the first two signed so that
    their largest |component| is positive, the third their cross product (right-handed); points centred on the box
    centre; the quaternion's sign chosen with w >= 0."""
    mean = world_pts.mean(0)
    ax = onp.linalg.eigh(onp.cov((world_pts - mean).T))[1][:, ::-1].copy()
    for _ in range(2):
        for a, b in ((0, 1), (0, 2), (1, 2)):
            xy = (world_pts - mean) @ ax[:, [a, b]]
            xy = xy[ConvexHull(xy).vertices]
            th, area = min_area_angle(xy, 0.0, onp.pi / 4, 91)          # coarse, kept only if it
            th = th if area < 0.9 * min_area_angle(xy, 0.0, 0.0, 1)[1] else 0.0  # is a real gain
            th = min_area_angle(xy, th, onp.pi / 180, 41)[0]
            ax[:, a], ax[:, b] = (onp.cos(th) * ax[:, a] + onp.sin(th) * ax[:, b],
                                  -onp.sin(th) * ax[:, a] + onp.cos(th) * ax[:, b])
    ax = ax[:, onp.argsort(-((world_pts - mean) @ ax).var(0), kind="stable")]
    ax[:, :2] *= onp.sign(ax[onp.argmax(onp.abs(ax[:, :2]), 0), [0, 1]])    # each one's largest |component| > 0
    ax[:, 2] = onp.cross(ax[:, 0], ax[:, 1])
    local = (world_pts - mean) @ ax
    mid = (local.min(0) + local.max(0)) / 2
    q = Rotation.from_matrix(ax).as_quat()[[3, 0, 1, 2]]
    q = q if q[0] >= 0 else -q
    return local - mid, onp.concatenate([mean + ax @ mid, q])


def part_sym(canon):
    """(3,) 0/1 mirror-symmetry flags across the canonical x / y / z planes. Scaling: the part is
    first divided by its LARGEST canonical box extent (scale-free; stricter than the diagonal, which
    let squat lamp shades pass), then chamfer_mean(part, mirror) < 0.025."""
    q = canon / (canon.max(0) - canon.min(0)).max()
    tree = cKDTree(q)               # a mirror is an isometry: both Chamfer terms are equal
    return onp.array([2 * onp.mean(tree.query(q * m)[0] ** 2) < 0.025 for m in 1 - 2 * onp.eye(3)], onp.float32)


def geo_ids(canons, part_ids):
    """Python list of P ints: parts of one semantic class whose canonical box sizes differ by
    < 10% per axis (relative to the mean) share an id (compared to each group's first member)."""
    sizes = [c.max(0) - c.min(0) for c in canons]
    reps, out = [], []
    for i, s in enumerate(sizes):
        g = next((k for k, r in enumerate(reps) if part_ids[r] == part_ids[i]       # the first group that fits,
                  and onp.all(onp.abs(s - sizes[r]) < 0.1 * (s + sizes[r]) / 2)), len(reps))  # else a new one
        if g == len(reps):
            reps.append(i)
        out.append(g)
    return out


def contacts(world, canons):
    """(P, P, 4) float32: [i, j] = (1, point of part i nearest part j, in i's canonical frame) when
    the squared distance < 1e-3, else all zeros (also the diagonal). One cKDTree per part."""
    P, trees = len(world), [cKDTree(w) for w in world]
    out = onp.zeros((P, P, 4), onp.float32)
    for i, j in onp.ndindex(P, P):
        if j != i:
            d, idx = trees[i].query(world[j], distance_upper_bound=onp.sqrt(1e-3))
            k = onp.argmin(d)
            if d[k] ** 2 < 1e-3:                                 # d is inf beyond the bound
                out[i, j] = (1.0, *canons[i][idx[k]])
    return out


def shape_record(world_parts, part_ids):
    """World parts (list of (n, 3)) + semantic ids -> (shape dict, contact (P, P, 4) float32).
    Scale rule: the assembled shape's bounding box is centred at the origin and scaled so its diagonal is 1. Parts
    are then canonicalised and sorted top-down by the y of their box centre (highest first, stable). Dict: part_pcs
    (P, n, 3) f32, part_poses (P, 7) f32, part_ids list, geo_part_ids list, sym (P, 3) f32."""
    allp = onp.concatenate(world_parts)
    lo, hi = allp.min(0), allp.max(0)
    world = [(onp.asarray(p, float) - (lo + hi) / 2) / onp.linalg.norm(hi - lo) for p in world_parts]
    can = [canonicalize_part(p) for p in world]
    order = onp.argsort([-pose[1] for _, pose in can], kind="stable")
    world = [world[i] for i in order]
    canons = [can[i][0].astype(onp.float32) for i in order]
    ids = [int(part_ids[i]) for i in order]
    return ({"part_pcs": onp.stack(canons), "part_poses": onp.stack([can[i][1] for i in order]).astype(onp.float32),
             "part_ids": ids, "geo_part_ids": geo_ids(canons, ids), "sym": onp.stack([part_sym(c) for c in canons])},
            contacts(world, canons))


# -- the dataset
DEFAULT_COUNTS = {"Chair": 64, "Table": 20, "Lamp": 20}   # about 10 MB on disk in all


def write_dataset(out_dir, seed=0, counts=None):
    """Write the prepared-PartNet layout for Chair / Table / Lamp under out_dir. Shape ids are unique ints across the
    dataset (0, 1, ... in category order); shape sid uses default_rng([seed, sid]); a category's ids are shuffled by
    default_rng([seed, 7919, category index]) and split 70/10/20 (at least one val and one test shape when there
    are >= 3). The same seed gives byte-identical files."""
    out = pathlib.Path(out_dir)
    for sub in ("shape_data", "contact_points"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    save = lambda name, obj: atomic_write(out / name, lambda f: onp.save(f, obj))   # a dict: a pickle, as released
    sid = 0
    for ci, (cat, n) in enumerate((counts or DEFAULT_COUNTS).items()):
        for _ in range(n):
            rec, con = shape_record(*MAKERS[cat](onp.random.default_rng([seed, sid])))
            save(f"shape_data/{sid}_level3.npy", rec)
            save(f"contact_points/pairs_with_contact_points_{sid}_level3.npy", con)
            sid += 1
        ids = onp.random.default_rng([seed, 7919, ci]).permutation(onp.arange(sid - n, sid, dtype=onp.int64))
        n_te, n_va = (max(1, int(round(f * n))) if n >= 3 else 0 for f in (0.2, 0.1))
        for name, split in zip(("train", "val", "test"), onp.split(ids, [n - n_te - n_va, n - n_te])):
            save(f"{cat}.{name}.npy", onp.sort(split))


# ======================================================================================
# APPENDIX C  TABLE 1 BASELINES AND THE TABLE 2 VARIANTS (not the paper's network)
# B-Complement is not here: it needs a retrieval database.
# ======================================================================================
RELEASE_SWITCHES = {  # Config.release: the RGL-NET release's reading, one switch per difference that changes
    # the computation (the README's table has the paper's side). The model's switches act in table2_iterations.
    "shared": "one f_feat for iterations 2-3, one f_concat for all, at the params' top (init_network)",
    "T0_zero": "T(0) = 0, the quaternion too",
    "dropout": "LockedDropout(0.2) on the GRU input in training, one mask for the batch's shapes (release_dropout)",
    "pooling": "equivalent parts' features max-pooled at odd iterations in Eqs. 1-3 (pooled_graph_message)",
    "pooled_v": "at odd iterations the GRU input reads the pooled v_i, with v's own gradient (aliased_pool)",
    "detach_pose": "f_feat reads T(t) without its gradient: the relation weights send none to earlier poses",
    "matching": "geo class 0 unmatched, its one-hot zero; at most 9 groups (release_groups); gt permuted in place",
    "shape_loss": "L_s = d_c x n / 20 with the batch's padded points as neighbours (release_shape_chamfer)",
    "mon_batch": "MoN: the minimum over samples of the batch-mean loss", "no_clip": "no gradient-norm clipping",
    "quat_eps": "the quaternion normalised as q / sqrt(1e-12 + |q|^2) (MLP5 :278; release_pose_head)",
}
RELEASE_RECIPE = dict(release=tuple(RELEASE_SWITCHES), weight_decay=1e-5, decoupled_decay=False)  # train.py's Adam
VARIANTS = {  # Config.variant: Table 2's architecture variants, and the attention switched off; () = the paper's
    "forward": "top-to-bottom: the forward GRU only (b_i = 0)", "backward": "bottom-to-top: the backward GRU only",
    "hidden_from_previous": "h_1 of iteration t > 0 = the last GRU states of t - 1",
    "noise_in_decoder": "z [B, P, Z] goes to f_pose, h_1 = 0", "no_graph": "without graph learning (m_i = 0)",
    "sequential_first": "the GRU before the graph message", "no_attention": "w_ij = 1 at every iteration (Eqs. 2-3)",
}


def check_config(config):
    """A ValueError unless the weight decay is >= 0 and the appendix-C fields name a model, variants and release
    switches that exist and go together."""
    if not config.weight_decay >= 0:
        raise ValueError(f"Config: weight_decay {config.weight_decay} must be a number >= 0")
    if config.model not in ("rgl", "dgl", "global", "lstm"):
        raise ValueError(f"Config: model {config.model!r} is not one of rgl, dgl, global, lstm")
    for field, known in (("variant", VARIANTS), ("release", RELEASE_SWITCHES)):
        if unknown := sorted(set(getattr(config, field)) - set(known)):
            raise ValueError(f"Config: {field} switches {unknown} are not among {', '.join(known)}")
    if {"forward", "backward"} <= set(config.variant):
        raise ValueError("Config: variants forward and backward together leave no GRU")
    if "no_attention" in config.variant and "pooling" in config.release:
        raise ValueError("Config: without attention (w = 1) and the release's pooling are not built together")
    if config.model != "rgl" and config.variant:
        raise ValueError(f"Config: the Table 2 switches are variants of RGL-NET, not of model {config.model!r}")


def is_paper_model(config):
    """RGL-NET as in the paper: no baseline, no Table 2 or release switch (PAPER_MODEL: forward runs Eqs. 1-10)."""
    return config.model == "rgl" and not (config.variant or config.release)


def model_of(config):
    """The functions a run of `config` calls (Part 2's Model), chosen here once: PAPER_MODEL for the paper's model,
    else a baseline's network and noise, a variant's (table2_iterations) or the release's losses and dropout."""
    check_config(config)
    if is_paper_model(config):
        return PAPER_MODEL
    per_part = config.model == "dgl" or "noise_in_decoder" in config.variant          # one z per part
    width = config.noise_dim if config.model == "rgl" else config.part_noise_dim
    network = (lambda *a: table2_iterations(*a)[0]) if config.model == "rgl" else BASELINES[config.model][1]
    return Model(network, lambda config, B, P: (B,) + (P,) * per_part + (width,),
                 release_losses if config.release else assembly_losses,
                 release_dropout if "dropout" in config.release else PAPER_MODEL.training_batch)


def optimiser_of(config):
    """The optimiser step of a run of `config`: adam_step, or without clipping for the release's "no_clip"."""
    if "no_clip" not in config.release:
        return adam_step
    return lambda x, g, state, c: adam_step(x, g, state, dataclasses.replace(c, clip_norm=onp.inf))


def init_network(config, rng):
    """The weights after the PointNet's (init_params): {"iters": [one dict per iteration]}, or a baseline's own."""
    check_config(config)
    if config.model != "rgl":
        return BASELINES[config.model][0](rng, config)
    extra = config.noise_dim * ("noise_in_decoder" in config.variant)            # f_pose's input widened by z
    its = [init_iteration(rng, config, t, extra) for t in range(config.n_iters)]
    if "shared" not in config.release:
        return {"iters": its}
    top = {"f_feat": its[1]["f_feat"], "f_concat": its[0]["f_concat"]}   # the release's: iteration 2's, 1's, for all
    return {"iters": [{k: v for k, v in it.items() if k not in top} for it in its], **top}


def release_losses(poses, batch, config, S):
    """assembly_losses as the release's train.py computes them, switch by switch. "matching": release_groups,
    the ground truth permuted in place from iteration to iteration; "shape_loss": release_shape_chamfer padded to
    the batch's P; "mon_batch": each of the S x B shapes' losses replaced by its sample's batch mean, so that
    Eq. 11's per-shape minimum picks one sample for the whole batch (the minimum of batch means) -> 3 x [S B]."""
    gt, pcs, valid, rel = batch["part_poses"], batch["part_pcs"], batch["part_valids"], config.release
    total, target = [0.0, 0.0, 0.0], gt
    seen = {**batch, "groups": release_groups(batch)} if "matching" in rel else batch
    for pred in poses:
        target = match_equivalent_parts(pred, target if "matching" in rel else gt, seen, config.match_points)
        ls = (release_shape_chamfer(pred, target, pcs, valid, config.max_parts, pcs.shape[1])
              if "shape_loss" in rel else shape_loss(pred, target, pcs, valid))
        total = [a + b for a, b in zip(total, (translation_loss(pred, target, valid),
                                                rotation_loss(pred, target, pcs, valid), ls))]
    per_sample = lambda x: np.reshape(x, (S, -1))                                   # [S, B]
    batch_mean = lambda x: np.reshape(np.mean(per_sample(x), axis=1, keepdims=True) + 0 * per_sample(x), (-1,))
    return [batch_mean(x) for x in total] if "mon_batch" in rel else total


def release_groups(batch):
    """The groups of equivalent parts the release's matching sees, in its protocol and its recipe (utils.py match_ids
    and its loop i = 1..9): geo class 0 is never matched, nor ids over 57, and at most a shape's first 9 groups are."""
    kept, count = [], {}
    for b, idx in batch["groups"]:
        if 0 < batch["geo_part_ids"][b, idx[0]] < 58 and count.get(b, 0) < 9:
            kept.append((b, idx))
            count[b] = count.get(b, 0) + 1
    return kept


def release_shape_chamfer(pred, gt, part_pcs, valid, max_parts=20, padded_to=None):
    """SCD and L_s as B-DGL's get_shape_cd_loss computes them: the mean over all max_parts x N points with
    only the query side masked, so a shape of n < max_parts parts has padded points at the origin
    among both sides' neighbours, and the value is n / max_parts of a Chamfer that can use them
    (padded_to: the slots padded; B-DGL's test pads to max_parts, the release's training to P). -> [B].
    NOTE: release: the padded predicted points sit at the slots' predicted translations; here: at 0."""
    B, P, N, _ = part_pcs.shape
    n, dt = valid.sum(1), part_pcs.dtype
    whole = lambda pose: np.concatenate([np.reshape(transform(pose, part_pcs) * valid[..., None, None], (B, P * N, 3)),
                                         onp.zeros((B, 1, 3), dt)], 1)           # [B, P*N + 1, 3]: the origin last
    query = onp.concatenate([onp.repeat(valid, N, 1), onp.zeros((B, 1), dt)], 1)
    near = onp.concatenate([onp.repeat(valid, N, 1), (n < (padded_to or max_parts))[:, None].astype(dt)], 1)
    x, y = whole(pred), whole(gt)
    to_y, to_x = nearest_valid(getval(x).astype("float64"), getval(y).astype("float64"), near, near)
    return (one_way_chamfer(x, y, query, to_y) + one_way_chamfer(y, x, query, to_x)) * n / max_parts


def release_contact_counts(pred, contact_points, valid, tau=0.01):
    """The release's CA counts (not Eq. 17): the minimum over 5 x 5 pairs of the five mirror candidates
    B-DGL's test code really tries (it means to mirror across each axis, but its helper flips one point
    in place call after call): (x,y,z), (-x,y,z), (-x,-y,z), (-x,-y,-z), (x,y,-z). -> (kept [B], pairs [B])."""
    mirrors = onp.array([[1, 1, 1], [-1, 1, 1], [-1, -1, 1], [-1, -1, -1], [1, 1, -1.]])
    pts = contact_points[..., None, 1:] * mirrors              # [B, P, P, M, 3]: each c_ij's candidates
    B, P, _, M, _ = pts.shape
    placed = transform(pred, pts.reshape(B, P, P * M, 3)).reshape(B, P, P, M, 3)  # T_i(c_ij)
    other = onp.swapaxes(placed, 1, 2)                          # [b, i, j] = T_j(c_ji)
    gap = ((placed[:, :, :, :, None] - other[:, :, :, None, :]) ** 2).sum(-1).min(axis=(3, 4))   # [B, P, P]
    pairs = (contact_points[..., 0] > 0) * valid[:, :, None] * valid[:, None, :]
    return ((gap < tau) * pairs).sum((1, 2)), pairs.sum((1, 2))


def release_truth(poses, batch, config):
    """The release test's matching (release_groups), which permutes the ground truth in place: sample s starts
    from sample s - 1's permuted one. poses [S, B, P, 7] -> [S B, P, 7]."""
    gts, seen = [batch["part_poses"]], {**batch, "groups": release_groups(batch)}
    for pose in poses:
        gts.append(match_equivalent_parts(pose, gts[-1], seen, config.match_points))
    return onp.concatenate(gts[1:])


def release_best(m, batch_size):
    """The release test's best of S: each metric's own best sample per shape (min SCD, max parts right), and CA's
    best sample chosen per batch (m["batch"], release_batches; else batch_size at a time), not per shape, a quirk.
    [S, B] arrays -> [B] arrays."""
    ids = m["batch"][0] if "batch" in m else onp.arange(m["kept"].shape[1]) // batch_size
    kept = [m["kept"][onp.argmax(m["kept"][:, ids == g].sum(1)), ids == g] for g in onp.unique(ids)]
    return {**{k: v[0] for k, v in m.items()}, "scd": m["scd"].min(0), "right": m["right"].max(0),
            "kept": onp.concatenate(kept)}


def release_dropout(rng, config, batch):
    """A training step's batch with the release's LockedDropout(0.2) masks on the GRU input, "gru_dropout": [S, T, P,
    2F] (0 or 1 / 0.8), one per sample and iteration. Made for [seq, batch, feature] and given [batch, seq, feature]
    by the release, its mask is shared by the batch's shapes and differs from part to part; so here."""
    shape = (config.mon, config.n_iters, batch["part_pcs"].shape[1], 2 * config.feat_dim)
    return {**batch, "gru_dropout": list(((rng.random(shape) >= 0.2) / 0.8).astype(config.dtype))}


def release_batches(shapes, batch_size):
    """B-DGL's test batches: the raw index (load_split's "index"; else `shapes` as they stand) in batches, drop_last
    (test_dynamic.py :37-41), its shapes over 20 parts dropped inside each (data_dynamic.py :99-100). -> (per batch,
    positions in `shapes`; per scored shape its batch and, where sizes differ, its weight in SCD's sum of batch means
    over every batch, empty ones included: test_dynamic.py :103-104, :136)."""
    at = [s.get("index") for s in shapes]
    whole = bool(at) and None not in at and len(at) + len(at[0][2]) == at[0][1]
    pos, n = (onp.array([a[0] for a in at]), at[0][1]) if whole else (onp.arange(len(at)), len(at))
    groups = [onp.flatnonzero(pos // batch_size == b) for b in range(n // batch_size)]
    sizes = onp.array([len(g) for g in groups], int)
    ids = onp.repeat(onp.arange(len(groups)), sizes)
    if not ids.size:
        raise DataError(f"evaluate: {len(shapes)} shapes are fewer than one batch of {batch_size} (drop_last)")
    return groups, {"batch": ids, **({"scd_weight": 1 / (sizes[ids] * len(groups))} if len(set(sizes)) > 1 else {})}


def release_summarise(m):
    """The release test's figures of per-shape arrays [B] (release_best's): SCD as the sum of batch means over
    every batch ("scd_weight"), PA and CA pooled over the split's parts and contact pairs; and summarise's per-shape
    PA and CA beside them."""
    per_shape = summarise(m)
    weight = m.get("scd_weight", onp.full(len(m["scd"]), 1 / len(m["scd"])))
    return {**per_shape, "SCD": float(onp.sum(m["scd"] * weight)), "PA_per_shape": per_shape["PA"],
            "CA_per_shape": per_shape["CA"], "PA": 100 * float(m["right"].sum() / m["parts"].sum()),
            "CA": 100 * float(m["kept"].sum() / max(m["pairs"].sum(), 1)), "pooled": True}


# NOTE: paper: one sample per shape, the closest; release protocol: B-DGL's test code (RGL-NET ships none).
# That is: the raw index in batches of 4, drop_last (release_batches), pooled PA and CA, each metric's own best
# of E, mirrored contacts.
RELEASE_PROTOCOL = Protocol("release", 4, release_batches, release_truth, release_shape_chamfer, release_contact_counts,
                            release_best, release_summarise)
PROTOCOLS = {"paper": PAPER_PROTOCOL, "release": RELEASE_PROTOCOL}


def class_max(x, batch):
    """Each part's maximum over its equivalent parts (same geo id, valid; a padded part: its own). [B, P, C] -> same."""
    geo, valid = batch["geo_part_ids"], batch["part_valids"]
    same = (geo[:, :, None] == geo[:, None, :]) & (valid[:, None, :] > 0) | onp.eye(len(geo[0]), dtype=bool)
    return max_pool(np.expand_dims(x, 1) + onp.where(same, 0.0, -1e9)[..., None])     # max over j of [B, P(i), P(j), C]


def pooled_graph_message(p, v, pose, batch, t, f_rel="f_rel"):
    """Eqs. 1-3 as B-DGL (and the RGL-NET release) compute them: at odd iterations the pose features
    and (without gradient) the edge messages' part features are max-pooled per class. -> m [B, P, F], e, w."""
    if t % 2 == 0:                                             # even iterations: graph_message itself
        return graph_message(p, v, pose, batch["part_valids"], t)
    e = edge_messages(p["f_edge"], class_max(getval(v), batch))                          # Eq. 1 on the pooled v_i
    w = relation_weights(p[f_rel], class_max(mlp(p["f_feat"], pose), batch))           # Eq. 3 on the pooled f_i
    return aggregate_messages(e, w, batch["part_valids"]), e, w                          # Eq. 2


def aliased_pool(v, batch, t):
    """v [B, P, F] as the releases' next reader sees it: at odd iterations the no-gradient pooled write into a
    copy.copy of v shares v's storage (model_Ours.py :395-397, B-DGL model_dynamic.py :235-237), so the GRU input
    (model_Ours.py :452; B-DGL's node update, :270) reads each class's maximum while the gradient goes to v itself."""
    return v + (class_max(getval(v), batch) - getval(v)) if t % 2 else v


def table2_iterations(params, batch, config, z, trace=None):
    """forward with the config's Table 2 switches (VARIANTS) and release switches (RELEASE_SWITCHES);
    all off, forward itself (tested). -> (poses after each iteration, the last GRU states [2, B, H]); `trace` as
    forward's (e and w None without the graph).
    NOTE: paper: "sequential before graph", one line of Table 2; here: the GRU first, the graph over its outputs."""
    pcs, valid, rel, var = batch["part_pcs"], batch["part_valids"], config.release, config.variant
    v0 = pointnet(params["pointnet"], pcs)                     # [B, P, F]
    noise = [z] if "noise_in_decoder" in var else []           # to f_pose: z [B, P, Z], "part-wise randomness"
    h1 = g1 = initial_hidden(0 * z[:, 0] if noise else z, config.hidden_dim)   # [B, H]
    onehot = batch["instance_onehot"] * ((batch["geo_part_ids"] != 0)[..., None] if "matching" in rel else 1)
    head = release_pose_head if "quat_eps" in rel else pose_head
    shared = {k: params[k] for k in ("f_feat", "f_concat") if k in params}
    if "gru_dropout" in batch:                # one mask [T, P, 2F] per noise sample, shared by its shapes
        dropout = onp.repeat(onp.stack(batch["gru_dropout"]), len(z) // len(batch["gru_dropout"]), axis=0)
    v, pose, poses = v0, identity_pose(pcs.shape[:2], config.dtype) * ("T0_zero" not in rel), []    # T(0)
    for t, p in enumerate(params["iters"]):
        p, graph_first = {**p, **shared}, not {"no_graph", "sequential_first"} & set(var)
        seen = getval(pose) if "detach_pose" in rel else pose           # release switches "detach_pose", "pooled_v"
        tw = 0 if "no_attention" in var else t                            # without attention: w = 1, as at t = 0
        if not graph_first:
            m, e, w = 0 * v, None, None
        else:
            m, e, w = (pooled_graph_message(p, v, seen, batch, t) if "pooling" in rel else
                       graph_message(p, v, seen, valid, tw))
        made, start = {"e": e, "w": w, "m": m}, {"v": v, "T": pose}
        vr = aliased_pool(v, batch, t) if "pooled_v" in rel else v
        r = np.concatenate([vr, m], axis=-1)                                        # [B, P, 2F]
        r = r * dropout[:, t] if "gru_dropout" in batch else r                      # training only
        a, b = progressive_encoder(p, r, valid, h1, g1)
        a = 0 * a if "backward" in var else a
        b = 0 * b if "forward" in var else b
        v = f_concat(p["f_concat"], a, b)
        if "sequential_first" in var:
            v = graph_message(p, v, seen, valid, tw)[0]
        pose = head(p["f_pose"], np.concatenate([v, v0, pose, onehot] + noise, axis=-1))   # Eq. 10 (+ z)
        h_last = last_hidden(a, b, valid)
        h1, g1 = (h_last[0], h_last[1]) if "hidden_from_previous" in var else (h1, g1)
        poses.append(pose)
        if trace is not None:
            trace.append({**start, **made, "r": r, "a": a, "b": b, "v_new": v, "T_new": pose})
    return poses, h_last


def release_pose_head(params, x):
    """pose_head as the release's MLP5 normalises the quaternion, q / sqrt(1e-12 + |q|^2) (:278), where quat_normalize
    takes q / max(|q|, 1e-12): smaller by a factor 1 - 1e-12 / (2 |q|^2), 5e-13 at |q| = 1 (all of the 6.2e-13 by
    which rgl_min's poses and model_Ours.py's differed), and far smaller below |q| = 1e-6. x [B, P, D] -> [B, P, 7]."""
    h = relu(linear(params["hidden"], x))
    quat = linear(params["quat"], h) + onp.array([1.0, 0.0, 0.0, 0.0], getval(h).dtype)
    unit = quat / np.sqrt(1e-12 + np.sum(quat * quat, axis=-1, keepdims=True))
    return np.concatenate([tanh(linear(params["trans"], h)), unit], axis=-1)


def last_hidden(a, b, valid):
    """The GRUs' final states, [2, B, H]: forward after each shape's last part, backward after part 1."""
    last = valid - onp.concatenate([valid[:, 1:], onp.zeros_like(valid[:, :1])], axis=1)  # [B, P]
    return np.stack([np.einsum("bp,bph->bh", last, a), b[:, 0]])


def init_dgl(rng, c):
    """B-DGL: per iteration f_edge, node MLP([m; v]), f_pose (noise per part); as released (model_dynamic.py
    :199-204), one f_feat (pose_extractor) for all, one f_rel for the even iterations, one f_rel2 for the odd ones."""
    F, dt, rel = c.feat_dim, c.dtype, (2 * c.feat_widths[-1],) + c.rel_widths + (1,)
    return {"iters": [{"f_edge": init_mlp(rng, (2 * F,) + c.edge_widths + (F,), dt),
                       "node": init_mlp(rng, (2 * F,) + c.edge_widths + (F,), dt),
                       "f_pose": init_pose_head(rng, 2 * F + 7 + c.max_parts + c.part_noise_dim, c)}
                      for _ in range(5)],
            "f_feat": init_mlp(rng, (7,) + c.feat_widths, dt),
            "f_rel": init_mlp(rng, rel, dt), "f_rel2": init_mlp(rng, rel, dt)}


def forward_dgl(params, batch, config, z):
    """B-DGL ("Generative 3D Part Assembly via Dynamic Graph Learning", NeurIPS 2020) as released:
    5 iterations of messages (Eqs. 1-3, pooled at odd ones with f_rel2: pooled_graph_message) and a
    node update v = MLP([m; v]) of the pooled v (aliased_pool), no GRU; f_feat reads T(t) without its gradient
    (copy.copy, model_dynamic.py :227). z [B, P, part_noise_dim]: per-part noise for the pose decoder. As released,
    T(0) = 0, the quaternion too (model_dynamic.py :215), and geo class 0's instance one-hot is zero (test_dynamic.py
    :180, train_dynamic.py :224).
    NOTE: release: its backward pass raises under current torch; here: the pooled v's gradient goes to v (aliased_pool).
    (The in-place pooled writes, model_dynamic.py :234 into f_feat's ReLU output and :237 into v's storage, are what
    current torch refuses; the gradient the release trained with, under the torch it pinned, is not known.)"""
    v0 = pointnet(params["pointnet"], batch["part_pcs"])
    onehot = batch["instance_onehot"] * (batch["geo_part_ids"] != 0)[..., None]
    v, pose, poses = v0, onp.zeros(v0.shape[:2] + (7,), config.dtype), []
    for t, it in enumerate(params["iters"]):
        p = {**it, **{k: params[k] for k in ("f_feat", "f_rel", "f_rel2")}}    # the shared modules
        m = pooled_graph_message(p, v, getval(pose), batch, t, "f_rel2")[0]     # odd t pooled, with f_rel2
        v = mlp(it["node"], np.concatenate([m, aliased_pool(v, batch, t)], axis=-1))  # [B, P, 2F] -> [B, P, F]
        pose = pose_head(it["f_pose"], np.concatenate([v, v0, pose, onehot, z], axis=-1))   # Eq. 10 + z
        poses.append(pose)
    return poses


def init_global(rng, c):
    """B-Global: a PointNet over all the shape's points, and an MLP to max_parts pose slots."""
    F, M, dt = c.feat_dim, c.max_parts, c.dtype
    return {"pointnet_global": init_mlp(rng, (3,) + c.pointnet_widths[:-1] + (F,), dt),
            "f_pose": {"hidden": init_mlp(rng, (F + c.part_noise_dim, 2 * F, F), dt),
                       "trans": init_linear(rng, F, 3 * M, dt), "quat": init_linear(rng, F, 4 * M, dt)}}


def forward_global(params, batch, config, z):
    """B-Global as B-DGL released it (hyperplane-lab/Generative-3D-Part-Assembly, exps/Baseline-Global): a PointNet
    (3-64-64-64-128-F) max-pooled over every point gives g; [g; z] (z [B, 16]) goes through 2F -> F ReLU layers to
    max_parts x 7 outputs, slot k being part k's pose (released: F = feat_len 128, so 256 -> 128). No per-part features.
    NOTE: release: the max also sees the padded slots' zeros, with BatchNorm; here: padded parts left out, none."""
    pcs, valid = batch["part_pcs"], batch["part_valids"]
    (B, P), M = pcs.shape[:2], config.max_parts
    per_part = max_pool(mlp(params["pointnet_global"], pcs))            # [B, P, F]: each part's maximum
    g = max_pool(np.where(valid[..., None] > 0, per_part, -1e9))        # [B, F]: over the valid points
    h = mlp(params["f_pose"]["hidden"], np.concatenate([g, z], -1))    # [B, F]
    slots = lambda p, k: np.reshape(linear(p, h), (B, M, k))[:, :P]   # [B, P, k]
    quat = slots(params["f_pose"]["quat"], 4) + onp.array([1.0, 0.0, 0.0, 0.0], getval(h).dtype)
    return [np.concatenate([tanh(slots(params["f_pose"]["trans"], 3)), quat_normalize(quat)], axis=-1)]


def init_lstm(rng, c):
    """B-LSTM (forward_lstm): GRU encoder and decoder, code layers 2H + 16 -> H -> F (as released: 256 = H), f_pose."""
    F, H, D, dt = c.feat_dim, c.hidden_dim, 2 * c.hidden_dim + c.part_noise_dim, c.dtype
    return {"gru_fwd": init_gru(rng, F, H, dt), "gru_bwd": init_gru(rng, F, H, dt), "decoder": init_gru(rng, F, D, dt),
            "code": init_mlp(rng, (D, H, F), dt), "f_pose": init_pose_head(rng, F, c)}


def forward_lstm(params, batch, config, z):
    """B-LSTM as B-DGL released it (hyperplane-lab/Generative-3D-Part-Assembly, exps/Baseline-LSTM), a
    PQ-NET-style sequence-to-sequence model: a bidirectional GRU reads the v_i; s = [h_fwd; h_bwd; z]
    (z [B, 16]) starts a GRU decoder that, teacher-forced, reads 0, v_1, ..., v_{n-1} (no gradient) and
    emits a code per part (two linear layers: the release's LeakyReLU(True) has slope 1) for f_pose.
    NOTE: release: two GRU layers, teacher forcing p = 0.5 (at test too), 20 % dropout; here: one, always, none.
    (Only the release's first layers reach its output; its coin picks teacher forcing or its own codes per pass, and
    the dropout is on the decoder input.) The encoder skips padding (packed)."""
    valid = batch["part_valids"]
    v = pointnet(params["pointnet"], batch["part_pcs"])                # [B, P, F]
    B, P, F = v.shape
    h_1 = onp.zeros((B, config.hidden_dim), getval(v).dtype)
    a, b = progressive_encoder(params, v, valid, h_1, h_1)
    s, states = np.concatenate([*last_hidden(a, b, valid), z], -1), []   # [B, 2H + 16]
    inputs = onp.concatenate([onp.zeros((B, 1, F), getval(v).dtype), getval(v)[:, :-1]], 1)  # [B, P, F]
    for k in range(P):
        s = gru_cell(params["decoder"], inputs[:, k], s)
        states.append(s)
    code = linear(params["code"][1], linear(params["code"][0], np.stack(states, 1)))   # [B, P, F]
    return [pose_head(params["f_pose"], code)]


def mean_pose_baseline(train_shapes, batch):
    """The trivial predictor: part k gets the mean training pose at stored position k (mean translation;
    mean quaternion, sign-aligned to (1, 0, 0, 0), renormalised; identity beyond). -> [B, P, 7]."""
    P = batch["part_pcs"].shape[1]
    poses = onp.full((len(train_shapes), P, 7), onp.nan)                          # [S, P, 7]: NaN beyond a shape
    for pose, s in zip(poses, train_shapes):
        pose[:len(s["part_poses"][:P])] = s["part_poses"][:P]
    poses[..., 3:] *= onp.where(poses[..., 3:4] < 0, -1, 1)
    seen = ~onp.isnan(poses[..., 0])
    mean = onp.nansum(poses, axis=0) / onp.maximum(seen.sum(0), 1)[:, None]      # nanmean, without its warning
    mean = onp.where(seen.any(0)[:, None], mean, identity_pose((P,)))                 # when no shape has part k
    mean[:, 3:] = quat_normalize(mean[:, 3:])
    return onp.broadcast_to(mean, (len(batch["part_pcs"]), P, 7))


BASELINES = {"dgl": (init_dgl, forward_dgl), "global": (init_global, forward_global), "lstm": (init_lstm, forward_lstm)}


# ======================================================================================
# APPENDIX D  EXPERIMENTS: Tables 1-4, noise (Eq. 18), missing parts, recovery
# Each cell = one (setting, category, seed) training run, evaluated once on every test shape
# of a generated data set; every comparison is a paired difference over those shapes and seeds.
# ======================================================================================
PAPER = {  # the paper's numbers, Tables 1-4: (SCD, PA, CA)
    "table1": {("B-Global", "Chair"): (0.0146, 15.70, 9.90), ("B-Global", "Table"): (0.0112, 15.37, 33.84),
               ("B-Global", "Lamp"): (0.0079, 22.61, 18.60), ("B-LSTM", "Chair"): (0.0131, 21.77, 6.80),
               ("B-LSTM", "Table"): (0.0125, 28.64, 22.56), ("B-LSTM", "Lamp"): (0.0077, 20.78, 14.05),
               ("B-DGL", "Chair"): (0.0091, 39.00, 23.87), ("B-DGL", "Table"): (0.0050, 49.51, 39.96),
               ("B-DGL", "Lamp"): (0.0093, 33.33, 41.70), ("RGL-NET w/o MoN", "Chair"): (0.0101, 42.84, 28.74),
               ("RGL-NET w/o MoN", "Table"): (0.0053, 49.15, 39.71),
               ("RGL-NET w/o MoN", "Lamp"): (0.0088, 31.66, 46.28),
               ("RGL-NET", "Chair"): (0.0087, 49.06, 32.26), ("RGL-NET", "Table"): (0.0048, 54.16, 42.15),
               ("RGL-NET", "Lamp"): (0.0072, 37.56, 57.34)},
    "table2": {"complete": (0.0087, 49.06, 32.26), "bottom-to-top": (0.0086, 46.42, 29.66),
               "top-to-bottom": (0.0101, 44.81, 28.85), "hidden from previous": (0.0095, 46.74, 29.60),
               "noise in decoder": (0.0098, 46.31, 31.19), "without graph": (0.0092, 45.36, 31.78),
               "sequential first": (0.0091, 48.13, 30.54)},
    "table3": {"all losses": (0.0087, 49.06, 32.26), "without L_s": (0.0098, 48.62, 30.85),
               "without L_t": (0.0091, 16.35, 14.21), "without L_r": (0.0078, 48.72, 29.85)},
    "table4": {"stored (top-to-bottom)": (0.0087, 49.06, 32.26), "volume": (0.0119, 36.13, 22.01),
               "group-connectivity": (0.0118, 36.62, 22.07), "part-connectivity": (0.0114, 37.46, 25.19),
               "central-connectivity": (0.0102, 43.04, 28.65), "random": (0.0158, 30.91, 19.04)},
}
MON = dict(noise_dim=32, mon=3)                                # "RGL-NET" with min-of-N in our tables
ABLATIONS = {  # Tables 2-4 vary the full RGL-NET (with min-of-N), as the paper's do: name -> (changes, order)
    "complete": ({}, "stored"), **{name: (dict(variant=(switch,)), "stored") for name, switch in (
        ("bottom-to-top", "backward"), ("top-to-bottom", "forward"), ("hidden from previous", "hidden_from_previous"),
        ("noise in decoder", "noise_in_decoder"), ("without graph", "no_graph"),
        ("sequential first", "sequential_first"), ("without attention", "no_attention"))},
    "all losses": ({}, "stored"), "L2 in Adam (as released)": (dict(weight_decay=1e-5, lr=6e-3), "stored"),
    "decoupled decay": (dict(weight_decay=1e-5, decoupled_decay=True, lr=6e-3), "stored"),
    "no weight decay": (dict(lr=6e-3), "stored"), "no weight decay, lr 3e-3 (Config.tiny())": ({}, "stored"),
    "without L_s": (dict(w_shape=0.0), "stored"), "without L_t": (dict(w_trans=0.0), "stored"),
    "without L_r": (dict(w_rot=0.0), "stored"), "stored (top-to-bottom)": ({}, "stored"),
    **{o: ({}, o) for o in ("volume", "group-connectivity", "part-connectivity", "central-connectivity", "random")}}
RECIPES = {  # name -> the release's switches turned back to the paper's (None: the paper recipe, no switch)
    "paper recipe": None, "release recipe": (), "release, shared as the paper": ("shared",),
    "release, training as the paper": ("matching", "shape_loss", "mon_batch", "no_clip")}
SETTINGS = {  # name -> (Config changes from Config.tiny(), part order)
    "B-Global": (dict(model="global", mon=3), "stored"), "B-LSTM": (dict(model="lstm", mon=3), "stored"),
    # As their scripts train them (exps/Baseline-*/train.py): MoN 5, F = feat_len 128 = F / 2, B-LSTM unmatched (:29)
    "B-Global (as released)": (dict(model="global", mon=5, feat_dim=32), "stored"),
    "B-LSTM (as released)": (dict(model="lstm", mon=5, feat_dim=32, match_points=0), "stored"),
    "B-DGL": (dict(model="dgl", mon=3), "stored"), "RGL-NET w/o MoN": (dict(noise_dim=0), "stored"),
    "RGL-NET": (MON, "stored"), **{n: ({**MON, **c}, o) for n, (c, o) in ABLATIONS.items()},
    **{f"noise {d}": (dict(noise_dim=d, mon=3), "stored") for d in (0, 16, 32, 64)},
    **{n: ({**MON, **({} if back is None else {"release": tuple(s for s in RELEASE_SWITCHES if s not in back)})},
           "stored") for n, back in RECIPES.items()}}
TEST_BATCHES = {"B-LSTM (as released)": 2}   # Baseline-LSTM/scripts/test.sh :13; every other test script: 4
TABLES = {"table1": (["B-Global", "B-Global (as released)", "B-LSTM", "B-LSTM (as released)", "B-DGL",
                      "RGL-NET w/o MoN", "RGL-NET"], ("Chair", "Table", "Lamp")),
          "table2": (list(PAPER["table2"]), ("Chair",)), "table3": (list(PAPER["table3"]), ("Chair",)),
          "table4": (list(PAPER["table4"]), ("Chair",)), "recipes": (list(RECIPES), ("Chair",)),
          "weight decay": (["L2 in Adam (as released)", "decoupled decay", "no weight decay",
                            "no weight decay, lr 3e-3 (Config.tiny())"], ("Chair",))}   # the first three at lr 6e-3
TABLES["table2"][0].append("without attention")                 # not in the paper's Table 2: do Eqs. 2-3 matter?
CLAIMS = {  # what the paper's §4 reads in each table: (better, worse) pairs, and the metrics claimed
    "table1": ([("RGL-NET", b) for b in TABLES["table1"][0][:-1] if "as released" not in b], ("SCD", "PA", "CA")),
    "table2": ([("complete", v) for v in TABLES["table2"][0][1:]], ("PA", "CA")),
    "table3": ([(b, "without L_t") for b in ("all losses", "without L_s", "without L_r")], ("PA", "CA")),
    "table4": ([(TABLES["table4"][0][0], o) for o in TABLES["table4"][0][1:]] +
               [(o, "random") for o in TABLES["table4"][0][1:-1]], ("PA", "CA")),
    "recipes": ([(n, "release recipe") for n in RECIPES if n != "release recipe"], ("PA", "CA")),  # not the paper's
    "weight decay": ([(n, TABLES["weight decay"][0][0]) for n in TABLES["weight decay"][0][1:]], ("PA", "CA"))}
CURVE_STEPS = (150, 300, 600, 1200, 2400)   # learning curves: the test split scored after these steps and the last
EARLY = 150                                 # the claims are also read at this budget, from the same runs' curves
EXPERIMENT_COUNTS = {"Chair": 430, "Table": 430, "Lamp": 430}   # 70/10/20: 301 train, 86 test shapes each
RELEASE_BATCH = 4       # the B-DGL test code's batch: its CA keeps the best sample per batch of 4
NOISE_DIMS, FRACTIONS = (0, 16, 32, 64), (0.0, 0.2, 0.4, 0.6)
VERDICTS = ("agrees", "disagrees", "cannot tell")
RECIPE_VERDICTS = ("first ahead", "second ahead", "cannot tell")   # the paper claims nothing about the recipes


# What every experiment shares: where, how long, which seeds and data, the base config.
Study = typing.NamedTuple("Study", [("root", pathlib.Path), ("steps", int), ("seeds", tuple), ("data_dir", str),
                                    ("base", Config)])


def cell_config(ex, name):
    return dataclasses.replace(ex.base, steps=ex.steps, **SETTINGS[name][0])


def cell_dir(ex, name, category, seed):
    """Cells are named by what they train, so settings that are the same run once."""
    changes, order = SETTINGS[name]
    what = json.dumps([sorted(changes.items()), order] + ([TEST_BATCHES[name]] if name in TEST_BATCHES else []))
    what += "" if ex.base == Config.tiny() else config_to_json(ex.base)
    return ex.root / "cells" / f"{category}_{hashlib.sha1(what.encode()).hexdigest()[:8]}_s{seed}_{ex.steps}"


@functools.lru_cache(maxsize=None)
def cached_split(data_dir, category, split, n_points, seed):
    return tuple(load_split(data_dir, category, split, n_points=n_points, seed=seed))


def experiment_data(root, counts, make=True):
    """make-data's generator (seed 0), once per run folder: -> (its folder, {"seconds", "MB"} it took, or None if not
    made). Written in a folder of this process's, then renamed into place: processes sharing root (--shard) never
    write one file together, and an interrupt leaves no partial data."""
    data = root / ("data_" + "_".join(f"{c}{n}" for c, n in counts.items()))
    if make and not (data / "made.json").is_file():
        t0, mine = time.time(), root / f".{data.name}.{os.uname().nodename}.{os.getpid()}"
        try:
            write_dataset(mine, 0, counts)
            size = sum(f.stat().st_size for f in mine.rglob("*") if f.is_file())
            write_json(mine / "made.json", {"seconds": time.time() - t0, "MB": size / 2 ** 20})
            with contextlib.suppress(OSError):                # another process's came first: the same bytes
                os.rename(mine, data)
        finally:
            shutil.rmtree(mine, ignore_errors=True)
    return data, json.loads((data / "made.json").read_text()) if (data / "made.json").is_file() else None


def sample_results(params, shapes, config, seed, order="stored", drop=0.0, loss=False, samples=10, batch_size=16):
    """Every noise sample of every shape (smallest parts dropped first), one batched pass per batch_size
    shapes in the cell's part order, both protocols scoring the same prediction: {"paper", "release":
    sample_metrics, arrays [E, B]}; with loss, "paper" also holds each sample's Eq. 11 term."""
    rng, out, model = onp.random.default_rng(seed), [], model_of(config)
    for k in range(0, len(shapes), batch_size):
        batch = make_batch(in_order([drop_smallest_parts(s, drop) for s in shapes[k:k + batch_size]], order, seed + k),
                           config.max_parts, config.dtype)
        z, tiled = sample_noise(rng, config, samples, batch, model), tile_batch(batch, samples)
        poses = model.network(params, tiled, config, z.reshape((len(tiled["part_pcs"]),) + z.shape[2:]))
        final = poses[-1].reshape((samples, -1) + poses[-1].shape[1:])     # [E, B, P, 7]
        out.append({p: sample_metrics(final, batch, config, protocol) for p, protocol in PROTOCOLS.items()})
        if loss:
            lt, lr, ls = model.losses(poses, tiled, config, samples)
            loss_e = config.w_trans * lt + config.w_rot * lr + config.w_shape * ls          # [E x B]
            out[-1]["paper"]["loss"] = loss_e.reshape(samples, -1)
    return {k: {m: onp.concatenate([o[k][m] for o in out], axis=1) for m in out[0][k]} for k in out[0]}


def cell_result(job):
    """A finished cell's result.json, or None. Cells are named by their changes from Config.tiny(), so one whose
    checkpoint's config is not this run's (the preset changed) is refused."""
    out = cell_dir(*job)
    if not (out / "result.json").is_file():
        return None
    diff = config_diff(load_checkpoint(out / "checkpoint.npz")[3], cell_config(*job[:2]))
    expect(not diff, out / "checkpoint.npz", "config", "this cell's config (has Config.tiny() changed? use another "
           "--out)", "; ".join(diff))
    return json.loads((out / "result.json").read_text())


def pid_alive(pid):
    """Whether a process of this id runs on this host (signal 0 sends nothing; another user's process refuses it)."""
    try:
        os.kill(pid, 0)
    except OSError as err:
        return isinstance(err, PermissionError)
    return True


def run_cell(job):
    """Train one cell under its claim, claim.json (host, pid, start time; its mtime the heartbeat, touched every step),
    made whole and atomically by os.link, which fails where one exists: two processes never train one cell. A claim of
    a process gone from this host, or one silent for CLAIM_TIMEOUT s, is taken over, saying so. -> the cell's result
    (or that of a process that finished it meanwhile), or None while another live process holds the claim."""
    out, me = cell_dir(*job), {"host": os.uname().nodename, "pid": os.getpid(), "start": time.time()}
    claim, mine = out / "claim.json", out / f".claim.{me['host']}.{me['pid']}"
    taken = mine.with_name(mine.name + ".taken")
    out.mkdir(parents=True, exist_ok=True)
    write_json(mine, me)
    try:
        while True:
            with contextlib.suppress(FileExistsError):
                os.link(mine, claim)
                break
            with contextlib.suppress(FileNotFoundError):           # (released meanwhile: claim it again)
                held, age = json.loads(claim.read_text()), time.time() - claim.stat().st_mtime
                gone = held["host"] == me["host"] and not pid_alive(held["pid"])
                if not gone and age < CLAIM_TIMEOUT:
                    return None
                os.rename(claim, taken)                            # of two takers at once, one moves it
                if json.loads(taken.read_text()) != held:          # a fresh claim came between: it stays
                    os.link(taken, claim)
                    return None
                print(f"{out.name}: taking over the claim of {held['host']} pid {held['pid']} (from "
                      f"{time.ctime(held['start'])}): " + ("that process is gone" if gone else f"silent {age:.0f} s"))
        try:
            return cell_result(job) or train_cell(job, claim)
        finally:
            claim.unlink()
    finally:
        mine.unlink()
        taken.unlink(missing_ok=True)


def train_cell(job, claim):
    """Train one cell, evaluate it once on every test shape: the best of 10 samples under both protocols, and
    where the noise / missing sections read it, each sample's loss / parts removed."""
    ex, name, category, seed = job
    out, config, order = cell_dir(ex, name, category, seed), cell_config(ex, name), SETTINGS[name][1]
    t0, test = time.time(), list(cached_split(ex.data_dir, category, "test", config.n_points, seed))
    size, kept = TEST_BATCHES.get(name, RELEASE_BATCH), out / "curve.json"       # the curve survives an interrupt
    best = lambda r: {p: {k: v.tolist() for k, v in protocol.best(r[p], size).items()} for p, protocol in
                      PROTOCOLS.items()}
    curve = json.loads(kept.read_text()) if (out / "checkpoint.npz").is_file() and kept.is_file() else {}

    def score(step, state):                                    # (the last step is scored below, once)
        os.utime(claim)                                        # the claim's heartbeat
        if step in CURVE_STEPS and step < config.steps:
            curve[str(step)] = best(sample_results(state["unflatten"](state["flat"]), test, config, seed, order))
            write_json(kept, curve)
    params, _ = run_training(config, list(cached_split(ex.data_dir, category, "train", config.n_points, seed)), [], out,
                             seed, order, (out / "checkpoint.npz").is_file(), on_step=score, log_every=10 ** 9)
    t1 = time.time()
    noise, missing = ({cell_dir(ex, n, c, seed) for n in SECTIONS[s][1] for c in SECTIONS[s][2]} >= {out}
                      for s in ("noise", "missing"))
    res = sample_results(params, test, config, seed, order, loss=noise)
    final = best(res)
    attention = shape_attention(params, test, config, category, seed) if is_paper_model(config) else {}
    result = {**final, "loss": res["paper"]["loss"].tolist() if noise else None,
              "curve": {**curve, str(config.steps): final},
              "attention": {str(t): {k: onp.asarray(v).tolist() for k, v in a.items()} for t, a in attention.items()}
              or None,
              "missing": {str(f): best(sample_results(params, test, config, seed, order, f)) for f in FRACTIONS[1:]}
              if missing else None, "train_seconds": t1 - t0, "seconds": time.time() - t0}
    write_json(out / "result.json", result)
    return result


def cell_seconds(ex, name, category):
    """A cell's wall time on an idle core, estimated from one timed training step and 8 scored test shapes."""
    config, reads = cell_config(ex, name), lambda s: {(n, c) for n in SECTIONS[s][1] for c in SECTIONS[s][2]}
    with contextlib.redirect_stdout(io.StringIO()):            # (the splits' load lines are the cells' to print)
        train_s, test = (list(cached_split(ex.data_dir, category, s, config.n_points, 0)) for s in ("train", "test"))
    flat, unflatten = flatten(init_params(config, 0))
    state, t0 = {"flat": flat, "unflatten": unflatten, "opt": adam_init(flat), "history": {"train": []}}, time.time()
    train(dataclasses.replace(config, steps=1), train_s, state, optimiser_of(config), model=model_of(config))
    t1 = time.time()
    sample_results(unflatten(flat), test[:8], config, 0, SETTINGS[name][1])
    scored = (1 + sum(step < config.steps for step in CURVE_STEPS) + is_paper_model(config)    # curve, last, w_ij
              + 3 * any(cell_dir(ex, *k, 0) == cell_dir(ex, name, category, 0) for k in reads("missing")))
    return config.steps * (t1 - t0) + scored * len(test) / 8 * (time.time() - t1)


def progress(jobs, workers, note):
    """The first line: the runs and their wall time, estimated per setting (cell_seconds); then a line as each cell
    ends, with the cells left and their time, at the pace of the cells ended: -> done(job, result) -> result."""
    timed = {k: cell_seconds(jobs[0][0], *k) for k in dict.fromkeys(j[1:3] for j in jobs)}
    ended, cost = [], lambda js: sum(timed[j[1:3]] for j in js) / max(min(workers, len(js)), 1)
    clock = lambda s: f"{s // 3600:.0f} h {s % 3600 // 60:02.0f} min"
    print(f"experiments: {len(jobs)} training runs to go ({note}), {workers} at a time: about {clock(cost(jobs))} "
          "(a training step and 8 scored test shapes timed per setting, on idle cores)", flush=True)

    def done(job, result):
        ended.append((job, result))
        rest = [j for j in jobs if j not in [e for e, _ in ended]]
        ran = [(r["seconds"], timed[j[1:3]]) for j, r in ended if r]                # (measured, estimated)
        pace = sum(a for a, _ in ran) / sum(b for _, b in ran) if ran else 1.0
        said = (f"{result['seconds']:.0f} s, test PA {figure(result['release'], 'PA'):.1f} % (release protocol)"
                if result else "left to the process that holds its claim.json")
        print(f"cell {len(ended)} of {len(jobs)} ({', '.join(map(str, job[1:]))}): {said}; {len(rest)} left, about "
              f"{clock(pace * cost(rest))}", flush=True)
        return result
    return done


def cell_process(job):
    """A worker's cell. It starts with SIGINT blocked (run_cells), and it stays so: Ctrl-C is the parent's. SIGTERM,
    the parent's stop, ends it at once while it starts, then stops it once as Ctrl-C does (stop_training): a cell
    being trained leaves its checkpoint."""
    try:
        signal.signal(signal.SIGTERM, stop_training)
        signal.pthread_sigmask(signal.SIG_SETMASK, [signal.SIGINT])
        run_cell(job)
    except (DataError, FloatingPointError) as err:
        sys.exit(f"error: {err}")                              # (exit code 1)
    except KeyboardInterrupt:
        sys.exit(130)


def run_cells(jobs, workers, note):
    """Train the cells, `workers` processes at a time, each with one BLAS thread (two processes of two threads on
    this 2-core machine ran a training step at half the speed), a line as each ends (progress). On Ctrl-C or SIGTERM
    the workers are stopped with SIGTERM (a cell being trained keeps its checkpoint), killed after STOP_WAIT s."""
    done, todo, running = progress(jobs, workers, note), list(jobs), {}
    if workers <= 1:
        return [done(j, run_cell(j)) for j in jobs]
    multiprocessing.resource_tracker.ensure_running()          # (its start unblocks this process's SIGINT)
    try:
        while todo or running:
            while todo and len(running) < workers:
                worker = multiprocessing.get_context("spawn").Process(target=cell_process, args=todo[:1], daemon=True)
                with stop_signals_held(), one_blas_thread():           # (this process's stop: after the start)
                    signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGINT])      # the worker inherits it blocked
                    worker.start()
                    running[worker] = todo.pop(0)
                    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
            multiprocessing.connection.wait([w.sentinel for w in running])
            for worker in [w for w in running if w.exitcode is not None]:
                job = running.pop(worker)
                if worker.exitcode in (130, -signal.SIGTERM):          # stopped as by Ctrl-C: the run stops too
                    raise KeyboardInterrupt
                if worker.exitcode:                                    # (its error line is above)
                    raise DataError(f"{cell_dir(*job)}: its worker process ended with exit code {worker.exitcode}")
                done(job, cell_result(job))
    finally:
        with stop_signals_held():                              # (a second Ctrl-C waits for the workers' end)
            for worker in running:
                worker.terminate()
            for worker in running:
                worker.join(STOP_WAIT)
                worker.kill()


def mean_std(values, digits=1):
    return f"{onp.mean(values):.{digits}f} ± {onp.std(values):.{digits}f}"


def figure(m, metric, protocol="release"):
    """A table figure from per-shape arrays [..., B], as summarise and release_summarise make it: SCD (the mean), PA
    and CA pooled under "release", per shape under "paper" (part_accuracy, connectivity_accuracy: CA over the shapes
    with contact pairs). -> [...]."""
    m = {k: onp.asarray(v, float) for k, v in m.items()}
    if metric == "SCD":
        return m["scd"].mean(-1)
    hit, total = (m["right"], m["parts"]) if metric == "PA" else (m["kept"], m["pairs"])
    if protocol == "release":
        return 100 * hit.sum(-1) / onp.maximum(total.sum(-1), 1)
    each = part_accuracy(hit, total) if metric == "PA" else connectivity_accuracy(hit, total)     # NaN: no pairs
    return 100 * onp.nansum(each, -1) / onp.maximum((total > 0).sum(-1), 1)


def stack(dicts):
    """Per-seed dicts of per-shape arrays [B] -> one dict of [S, B] arrays."""
    return {k: onp.array([d[k] for d in dicts], float) for k in dicts[0]}


def t_half(x):
    """The half-width of the 95 % t interval of the mean of x [S] (inf for one value)."""
    return scipy.stats.t.ppf(0.975, len(x) - 1) * onp.std(x, ddof=1) / onp.sqrt(len(x)) if len(x) > 1 else onp.inf


def paired(a, b, stat, n=2000, seed=0):
    """a ahead of b: a, b are per-seed lists of dicts of per-shape arrays [B] on the same shapes; stat maps
    [..., B] -> [...]. -> (mean of stat(a), of stat(b), 95 % interval of their difference). The seed is the
    unit of replication: a t interval over the seeds' paired differences (none from one seed), widened to a
    paired bootstrap's where that is wider (n resamples: seeds with replacement, then shapes within each)."""
    rng, A, B = onp.random.default_rng(seed), stack(a), stack(b)
    S, n_shapes = next(iter(A.values())).shape
    gap = stat(A) - stat(B)                                    # [S]: each seed's paired difference
    half = t_half(gap)
    s, i = rng.integers(S, size=(n, S, 1)), rng.integers(n_shapes, size=(n, S, n_shapes))
    gaps = (stat({k: v[s, i] for k, v in A.items()}) - stat({k: v[s, i] for k, v in B.items()})).mean(-1)
    lo, hi = onp.percentile(gaps, [2.5, 97.5])
    lo, hi = min(lo, gap.mean() - half), max(hi, gap.mean() + half)
    return float(stat(A).mean()), float(stat(B).mean()), float(lo), float(hi)


def claim_row(what, category, metric, paper, a, b, stat, words=VERDICTS):
    """(verdict, table row, (lead, lo, hi)) of one claim, a ahead of b on metric (paper: its two numbers, or a
    phrase); the verdict in words: a's paired 95 % interval above 0, below 0, or holding 0."""
    ma, mb, lo, hi = paired(a, b, stat)
    lead, lo, hi = (mb - ma, -hi, -lo) if metric == "SCD" else (ma - mb, lo, hi)   # SCD: lower is better
    verdict = words[0] if lo > 0 else words[1] if hi < 0 else words[2]
    f = ("{:.4f}" if metric in ("SCD", "V_E") else "{:.3f}" if metric == "attention" else "{:.1f}").format   # shares
    paper = paper if isinstance(paper, str) else f"{paper[0]} vs {paper[1]}"
    return (verdict, [what, category, metric, paper, f"{f(ma)} vs {f(mb)}", f"{f(lead)} [{f(lo)}, {f(hi)}]", verdict],
            (lead, lo, hi))


def claims_table(claims, title="The paper's claims, tested", first="claim (paper: first ahead)", words=VERDICTS,
                 lead="the paper's better setting is ahead here (positive: as in the paper", early=None):
    """A table of paired comparisons, with the count of each verdict (the report's first table: the claims);
    early: {(claim, category, metric): (lead, verdict)} of the same runs at EARLY steps, a column beside the verdict."""
    count = ", ".join(f"{sum(c[0] == v for c in claims)} {v}" for v in words)
    if early:
        then = [early.get(tuple(c[1][:3]), (None, "-"))[1] for c in claims]
        claims = [(v, row + [e]) for (v, row, _), e in zip(claims, then)]
        count += (f"; at {EARLY} steps of the same runs: " + ", ".join(f"{then.count(v)} {v}" for v in words) +
                  f"; {sum(e not in (v, '-') for (v, _), e in zip(claims, then))} verdicts changed with training "
                  "length")
    return (f"## {title}\n\n{count} (of {len(claims)}). Lead: how far {lead}; for SCD, lower is better), with its "
            f"95 % paired interval (a t interval over the seeds, widened to a bootstrap over seeds and test shapes "
            f"where that is wider). {words[0]}: the interval is above 0; "
            f"{words[1]}: below 0; {words[2]}: it holds 0.\n\n" +
            markdown([first, "category", "metric", "paper", "here", "lead [95 % interval]", "verdict"]
                     + ([f"at {EARLY} steps"] if early else []), [c[1] for c in claims]))


def replication(first, second, seeds, again):
    """How far two independent seed sets' claims (the same rows in the same order) agree: their verdicts, and
    each set's intervals holding the other's lead."""
    n, differ = len(first), [(a[1][:3], a[0], b[0]) for a, b in zip(first, second) if a[0] != b[0]]
    same = [a[0] for a, b in zip(first, second) if a[0] == b[0]]                  # the verdicts both give
    holds = lambda x, y: sum(lo <= lead <= hi for (_, _, (_, lo, hi)), (_, _, (lead, _, _)) in zip(x, y))
    return (f"## Replication\n\nThe claims again, from seeds {list(again)}, a second independent run of every cell: "
            f"{len(same)} of {n} verdicts agree with those of seeds {list(seeds)} "
            f"({100 * len(same) / max(n, 1):.0f} %: " + ", ".join(f"{same.count(v)} {v} both times" for v in VERDICTS)
            + f"). The first run's 95 % intervals hold the second's lead for {holds(first, second)} of {n} claims, "
            f"the second's hold the first's for {holds(second, first)}. "
            + ("Verdicts that differ: " + "; ".join(f"{' / '.join(w)}: {a} then {b}" for w, a, b in differ) + "."
               if differ else "No verdict differs."))


def per_seed(ex, res, name, category, protocol="release"):
    return [res[name, category, s][protocol] for s in ex.seeds]


def load_cell(ex, name, category, seed):
    """(params, config, test shapes) of a trained cell."""
    params, _, _, config, _ = load_checkpoint(cell_dir(ex, name, category, seed) / "checkpoint.npz")
    return params, config, list(cached_split(ex.data_dir, category, "test", config.n_points, seed))


def figure_lines(path, xs, series, xlabel, ylabel):
    """Mean ± std over seeds: series is {label: [per-seed lists over xs]}; lines with a band, or for
    categories (xs of strings) points with error bars side by side."""
    fig, ax = pyplot().subplots(figsize=(5, 3.2))
    named = isinstance(xs[0], str)
    for k, (label, runs) in enumerate(series.items()):
        runs = onp.array(runs)
        at = onp.arange(len(xs)) + 0.15 * k if named else xs
        ax.errorbar(at, runs.mean(0), runs.std(0) * named, marker="o", capsize=3, label=label, ls="" if named else "-")
        if not named:
            ax.fill_between(at, runs.mean(0) - runs.std(0), runs.mean(0) + runs.std(0), alpha=0.2)
    if named:
        ax.set_xticks(onp.arange(len(xs)) + 0.15 * (len(series) - 1) / 2, xs)
    ax.set(xlabel=xlabel, ylabel=ylabel)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path)


def markdown(head, rows):
    """A markdown table: head [columns], rows [[cells]]."""
    line = lambda r: "| " + " | ".join(map(str, r)) + " |"
    return "\n".join([line(head), "|" + "---|" * len(head)] + [line(r) for r in rows])


def tree_decoder(params, code):
    """A TreeGCN-style decoder: shape code [B, C] -> points [B, 4 x 8 x 16, 3]. Each level: children = branch(parent)
    plus a term from the root (TreeGCN's ancestor term, kept to the root), leaky ReLU."""
    nodes = code[:, None, :]                                   # [B, 1, C]
    for branch, root in zip(params["branch"], params["root"]):
        B, n, _ = nodes.shape
        kids = np.reshape(linear(branch, nodes), (B, -1, root["W"].shape[1]))   # [B, n x degree, D]
        x = kids + linear(root, code)[:, None, :]
        nodes = np.maximum(x, 0.2 * x)
    return linear(params["out"], nodes)


def shape_code(params, batch, config):
    """The frozen assembly network's last GRU states as a shape code: [B, 2H]."""
    z = sample_noise(onp.random.default_rng(0), config, 1, batch)[0]
    h = table2_iterations(params, batch, config, z)[1]         # [2, B, H]
    return onp.concatenate([h[0], h[1]], axis=1)


def train_recovery(params, config, train_s, steps, seed, points=512, degrees=(4, 8, 16), width=64):
    """Train the tree decoder (assembly network frozen) with the shape Chamfer loss."""
    rng, dims = onp.random.default_rng(seed), (2 * config.hidden_dim,) + (width,) * len(degrees)
    flat, unflatten = flatten({"branch": [init_linear(rng, a, b * d, config.dtype)
                                          for a, b, d in zip(dims[:-1], dims[1:], degrees)],
                               "root": [init_linear(rng, dims[0], b, config.dtype) for b in dims[1:]],
                               "out": init_linear(rng, width, 3, config.dtype)})
    opt, adam_config = adam_init(flat), dataclasses.replace(config, lr=1e-3)
    step_grad = grad(lambda x, code, target: np.mean(chamfer(tree_decoder(unflatten(x), code), target)))
    for step in range(steps):
        shapes = [train_s[k] for k in rng.choice(len(train_s), min(8, len(train_s)), replace=False)]
        batch = make_batch(shapes, max_parts=config.max_parts, dtype=config.dtype)
        g = step_grad(flat, shape_code(params, batch, config), whole_shape(batch, points, rng))
        flat, opt = adam_step(flat, g, opt, adam_config)
    return unflatten(flat)


def whole_shape(batch, points, rng):
    """`points` points sampled from each assembled ground-truth shape: [B, points, 3]."""
    B, P, N, _ = batch["part_pcs"].shape
    world = transform(batch["part_poses"], batch["part_pcs"]).reshape(B, P * N, 3)
    valid = onp.repeat(batch["part_valids"], N, axis=1) > 0
    return onp.stack([world[b][rng.choice(onp.flatnonzero(valid[b]), points)] for b in range(B)])


def exp_tables(key, ex, res, words=VERDICTS):
    """One of the paper's tables: our figures (mean ± std over seeds) beside the paper's, and its claims; of its rows
    and categories those the run trained (the default run trains a part)."""
    (names, cats), (pairs, metrics), ours = TABLES[key], CLAIMS[key], key not in PAPER   # ours: no paper numbers
    names = [n for n in names if (n, cats[0], ex.seeds[0]) in res]
    cats, pairs = [c for c in cats if (names[0], c, ex.seeds[0]) in res], [p for p in pairs if set(p) <= set(names)]
    paper = lambda n, c: PAPER[key].get((n.removesuffix(" (as released)"), c), PAPER[key].get(n))
    said = lambda n, c: "{} / {} / {}".format(*paper(n, c)) if paper(n, c) else "not in the paper"
    cell = lambda n, c, m, p: mean_std(figure(stack(per_seed(ex, res, n, c, p)), m), 4 if m == "SCD" else 1)
    cols = (("SCD", "release"), ("PA", "release"), ("CA", "release"), ("CA", "paper"))
    rows = [[n, c] + [cell(n, c, m, p) for m, p in cols] + ([] if ours else [said(n, c)]) for n in names for c in cats]
    claims = [claim_row(f"{key}: {a} vs {b}", c, m, "no claim" if ours else [paper(x, c)[("SCD", "PA", "CA").index(m)]
                        for x in (a, b)] if paper(a, c) and paper(b, c) else "not in the paper",
                        per_seed(ex, res, a, c), per_seed(ex, res, b, c), functools.partial(figure, metric=m), words)
              for a, b in pairs for c in cats for m in metrics]
    head = ["setting", "category", "SCD", "PA (%)", "CA (%)", "CA, Eq. 17 (%)"]
    steps = sorted(int(k) for k in res[names[0], cats[0], ex.seeds[0]].get("curve", {}))
    curve = lambda n, s: [float(figure(res[n, cats[0], s]["curve"][str(k)]["release"], "PA")) for k in steps]
    figure_lines(ex.root / f"curves_{key.replace(' ', '_')}.png", steps,
                 {n: [curve(n, s) for s in ex.seeds] for n in names}, "training steps",
                 f"PA (%), {cats[0]}, release protocol")
    return (markdown(head + ([] if ours else ["paper SCD / PA / CA"]), rows) +
            f"\n\n![learning curves](curves_{key.replace(' ', '_')}.png) (test PA along each run, mean ± std over "
            "seeds)"), claims


def exp_noise(ex, res):
    """Eq. 18: V_E of each test chair's loss over its 10 samples, against the noise width."""
    ve = {d: [{"ve": variability(onp.array(res[f"noise {d}", "Chair", s]["loss"]))} for s in ex.seeds]
          for d in NOISE_DIMS}
    fig = lambda d, m, p: mean_std(figure(stack(per_seed(ex, res, f"noise {d}", "Chair", p)), m))
    figure_lines(ex.root / "noise.png", NOISE_DIMS, {"V_E of the loss": [[onp.mean(v[k]["ve"]) for v in ve.values()]
                                                                        for k in range(len(ex.seeds))]},
                 "noise dimension", "V_E (best minus worst loss)")
    rows = [[d, fig(d, "PA", "release"), fig(d, "CA", "release"), fig(d, "CA", "paper"),
             mean_std([onp.mean(v["ve"]) for v in ve[d]], 4)] for d in NOISE_DIMS]
    claims = [claim_row(f"noise: V_E at {hi} vs {lo}", "Chair", "V_E", "more noise, larger V_E", ve[hi], ve[lo],
                        lambda m: m["ve"].mean(-1)) for lo, hi in zip(NOISE_DIMS, NOISE_DIMS[1:])]
    return (markdown(["noise dim", "PA (%)", "CA (%)", "CA, Eq. 17 (%)", "V_E of the loss"], rows) +
            "\n\n![noise](noise.png)\n\nV_E (Eq. 18, `variability`): per test chair, the largest minus the smallest "
            "training loss (Eq. 11's term) among its 10 samples, as the paper measures it; mean over chairs. Noise "
            "widths are scaled to the tiny hidden width H = 64 (the paper's 0 / 32 / 128 / 256 are for H = 256); "
            "every run uses min-of-3."), claims


def exp_missing(ex, res):
    """§4.5: PA and CA with the smallest parts removed, for models trained on complete chairs."""
    best = {(n, f, p): [(res[n, "Chair", s]["missing"][str(f)] if f else res[n, "Chair", s])[p] for s in ex.seeds]
            for n in ("RGL-NET", "B-DGL") for f in FRACTIONS for p in PROTOCOLS}
    fig = lambda n, f, m, p: figure(stack(best[n, f, p]), m)
    figure_lines(ex.root / "missing.png", [100 * f for f in FRACTIONS],
                 {n: onp.array([fig(n, f, "PA", "release") for f in FRACTIONS]).T for n in ("RGL-NET", "B-DGL")},
                 "parts removed (%)", "PA (%), best of 10")
    params, config, test = load_cell(ex, "RGL-NET", "Chair", ex.seeds[0])
    plot_grid(ex.root / "missing_example.png", assembly_rows(params, [drop_smallest_parts(test[0], 0.4)], config))
    rows = [[n, m + (", Eq. 17" if p == "paper" else "")] + [mean_std(fig(n, f, m, p)) for f in FRACTIONS]
            for n in ("RGL-NET", "B-DGL") for m, p in (("PA", "release"), ("CA", "release"), ("CA", "paper"))]
    claims = [claim_row(f"missing {100 * f:.0f} %: RGL-NET vs B-DGL", "Chair", "PA", "RGL-NET stays ahead",
                        best["RGL-NET", f, "release"], best["B-DGL", f, "release"],
                        functools.partial(figure, metric="PA"))
              for f in FRACTIONS[1:]]
    return (markdown(["model", "metric (%)"] + [f"{100 * f:.0f} % removed" for f in FRACTIONS], rows) +
            "\n\n![missing](missing.png) ![example](missing_example.png)\n\nThe smallest groups of equivalent parts "
            "removed (drop_smallest_parts); PA counts the remaining parts."), claims


def exp_recovery(ex, res):
    """§4.6: whole shapes recovered from the frozen network's last GRU states by a tree decoder."""
    scds = []
    for seed in ex.seeds:
        params, config, test_s = load_cell(ex, "RGL-NET", "Chair", seed)
        train_s = list(cached_split(ex.data_dir, "Chair", "train", config.n_points, seed))
        dec = train_recovery(params, config, train_s, ex.steps, seed)
        batch = make_batch(test_s, max_parts=config.max_parts, dtype=config.dtype)
        rec = tree_decoder(dec, shape_code(params, batch, config))
        target = whole_shape(batch, rec.shape[1], onp.random.default_rng(seed))
        scds.append(float(chamfer(rec, target).mean()))
        if seed == ex.seeds[0]:
            plot_grid(ex.root / "recovery.png", [[("recovered", rec[b][None]), ("ground truth", target[b][None])]
                                              for b in range(min(3, len(test_s)))])
    return (f"Shape Chamfer of recovered against ground-truth test chairs (512 points each): {mean_std(scds, 4)} "
            f"over {len(ex.seeds)} seeds.\n\n![recovery](recovery.png)\n\nSimplified decoder: a TreeGCN-style "
            "tree with branching 4 x 8 x 16 whose ancestor term is kept to the root, no discriminator, trained with "
            "the Chamfer loss on the frozen network's last GRU states ([a_n; b_1])."), []


def exp_qualitative(ex, res):
    rows = {n: [] for n in ("B-Global", "B-LSTM", "B-DGL", "RGL-NET", "ground truth")}
    for cat in ("Chair", "Table", "Lamp"):
        for name in ("B-Global", "B-LSTM", "B-DGL", "RGL-NET"):
            params, config, test = load_cell(ex, name, cat, ex.seeds[0])
            for r in assembly_rows(params, test[:2], config):
                rows[name].append((f"{name} {cat}", r[1][1]))
                if name == "RGL-NET":
                    rows["ground truth"].append((f"ground truth {cat}", r[2][1]))
    plot_grid(ex.root / "qualitative.png", list(rows.values()))
    return ("![qualitative](qualitative.png)\n\nRows: B-Global, B-LSTM, B-DGL, RGL-NET, ground truth; two test "
            "shapes per category."), []


def exp_recipes(ex, res):
    """Paper reading vs release reading. The paper claims nothing about the release's reading,
    so its paired comparisons stay in this section, out of the claims table."""
    table, rows = exp_tables("recipes", ex, res, RECIPE_VERDICTS)
    return (table + "\n\n#" + claims_table(rows, "Paired: each reading against the release recipe", "comparison",
                                           RECIPE_VERDICTS, "the first setting is ahead here (positive: ahead") +
            "\n\nThe release recipe is `train --recipe release` (RELEASE_SWITCHES, README); \"shared as the paper\" "
            "turns back f_feat and f_concat per iteration, \"training as the paper\" the switches of the loss and the "
            "optimiser (matching, shape_loss, mon_batch, no_clip; dropout counts as the network's). The paper recipe "
            "is the RGL-NET cell."), []


def exp_attention(ex, res):
    """Eqs. 2-3 measured (attention_shares, per test chair, one sample), and the weight decay that flattens them:
    L2 in Adam as released, AdamW's decoupled decay, none."""
    names = TABLES["weight decay"][0]
    table, rows = exp_tables("weight decay", ex, res, RECIPE_VERDICTS)
    at = lambda n, t: [{k: onp.asarray(v) for k, v in res[n, "Chair", s]["attention"][str(t)].items() if k != "range"}
                       for s in ex.seeds]
    uniform = lambda ms: [{**m, "share": m["uniform"], **{f"to_{k}": m[f"to_{k}_uniform"] for k in ("legs", "backs")}}
                          for m in ms]
    claims = [claim_row(f"attention, {n}: {what} at t = {t}", "Chair", "attention", phrase, at(n, t),
                        uniform(at(n, t)), stat)
              for n in names for t in (1, 2) for what, stat, phrase in (
                  ("own-class share vs uniform weights", own_class_share, "same class weighs more"),
                  ("legs' share to legs (of legs and backs) vs uniform weights", leg_share, "legs weigh legs more"))]
    return (table + "\n\n#" + claims_table(rows, "Paired: each weight decay against L2 in Adam", "comparison",
                                           RECIPE_VERDICTS, "the first setting is ahead here (positive: ahead") +
            "\n\nThe attention statistic (attention_shares): per test chair, each part's share of its weight w_ij "
            "(j != i) that goes to parts of its own class, against the share uniform weights give (only their ratios "
            "matter in Eq. 2); and of the legs' normalised weight to legs and backs, the share that goes to legs, "
            "against what uniform weights give (leg_share). Its claims are in the first table."), claims


SECTIONS = {  # name -> (section(ex, res) -> (markdown, claim rows), the settings it needs, their categories)
    **{k: (functools.partial(exp_tables, k), *TABLES[k]) for k in PAPER},
    "noise": (exp_noise, [f"noise {d}" for d in NOISE_DIMS], ("Chair",)),
    "missing": (exp_missing, ["RGL-NET", "B-DGL"], ("Chair",)),
    "recovery": (exp_recovery, ["RGL-NET"], ("Chair",)),
    "qualitative": (exp_qualitative, ["B-Global", "B-LSTM", "B-DGL", "RGL-NET"], ("Chair", "Table", "Lamp")),
    "recipes": (exp_recipes, *TABLES["recipes"]), "attention": (exp_attention, *TABLES["weight decay"])}
EXPERIMENTS = tuple(SECTIONS)
SEEDS, STEPS = 2, 800   # the default run's seeds per setting (as many as fit an hour) and steps (the recipe's plateau)
HEADLINE = {  # the default run (no --only, no --full): the comparisons the paper rests on, -> (settings, categories)
    "table1": (["B-Global", "B-LSTM", "B-DGL", "RGL-NET w/o MoN", "RGL-NET"], ("Chair",)),
    "table2": (["complete", "without attention"], ("Chair",)), "table3": TABLES["table3"]}
CLAIM_TIMEOUT, STOP_WAIT = 900, 10   # s: a claim without heartbeat is a crashed process's; workers' time to stop
MARKS = dict(zip(VERDICTS, ("✓", "✗", "?")))


def grids(sections, early, steps):
    """GRIDS.md: a grid per experiment, rows its comparisons, columns its metrics; each entry the lead, its 95 %
    interval and the verdict's mark, at `steps` and (early: {claim: (lead, verdict)}) at EARLY steps."""
    text = [f"# The verdicts at a glance\n\nEach entry: the lead [95 % interval] and the verdict after {steps} steps "
            f"({', '.join(f'{m} {v}' for v, m in MARKS.items())}); after the semicolon, the same at {EARLY} steps "
            "of the same runs. REPORT.md has the long form."]
    for e, claims in sections:
        metrics, entries = list(dict.fromkeys(row[2] for _, row, _ in claims)), {}
        for verdict, row, _ in claims:
            then = early.get(tuple(row[:3]))
            entries[tuple(row[:3])] = f"{row[5]} {MARKS[verdict]}" + (f"; {then[0]} {MARKS[then[1]]}" if then else "")
        pairs = dict.fromkeys(tuple(row[:2]) for _, row, _ in claims)
        text += [f"## {e}\n\n" + markdown(["comparison"] + metrics, [[f"{w.removeprefix(e + ': ')} ({c})"] + [
            entries.get((w, c, m), "") for m in metrics] for w, c in pairs])] if claims else []
    return "\n\n".join(text) + "\n"


def run_experiments(only, seeds, steps, root, data_dir=None, workers=2, base=None, counts=None, again=(), rows=None,
                    shard=(0, 1), train=True):
    """Train the cells the chosen experiments need (rows: {experiment: (settings, categories)} where not SECTIONS';
    none if not train), then write REPORT.md, GRIDS.md and the figures of the experiments whose cells are all
    finished, naming the cells missing -> its path; of shard (K, N) only train the K-th of N fixed slices -> None.
    Without data_dir, the data are generated once under root (EXPERIMENT_COUNTS, or counts).
    again: a second, independent set of seeds, whose claims are compared with seeds' (replication)."""
    flag = "" if rows else " --full" if tuple(only) == EXPERIMENTS else f" --only {','.join(only)}"
    rows = {e: (rows or {}).get(e, SECTIONS[e][1:]) for e in only}     # experiment -> (settings, categories)
    needs = {e: {(n, c, s) for n in names for c in cats for s in seeds + again} for e, (names, cats) in rows.items()}
    root, t0, counts = pathlib.Path(root), time.time(), counts or EXPERIMENT_COUNTS
    root.mkdir(parents=True, exist_ok=True)
    data_dir, made = (data_dir, None) if data_dir else experiment_data(root, counts, make=train)
    ex = Study(root, steps, tuple(seeds), str(data_dir), base or Config.tiny())
    jobs = sorted({(ex, *k) for ks in needs.values() for k in ks},
                  key=lambda j: (cell_config(ex, j[1]).model != "dgl", j[1:]))
    cells = list({cell_dir(*j): j for j in jobs}.values())     # rows with the same settings share a run
    if train:
        mine = cells[shard[0]::shard[1]]
        todo = [j for j in mine if not cell_result(j)]
        run_cells(todo, workers, f"of {steps} steps; {len(mine) - len(todo)} of its {len(mine)} cells finished "
                  "before" + (f"; shard {shard[0]}/{shard[1]} of {len(cells)} cells" if shard[1] > 1 else ""))
    if shard[1] > 1:                                           # (--report writes the report, once)
        return None
    done = {cell_dir(*j): r for j in cells if (r := cell_result(j))}
    res, sections, claims, early = {j[1:]: done[cell_dir(*j)] for j in jobs if cell_dir(*j) in done}, [], [], {}
    ready, missing = [e for e in only if needs[e] <= res.keys()], [j[1:] for j in cells if cell_dir(*j) not in done]
    at_early = {k: {**r, **r["curve"][str(EARLY)]} for k, r in res.items()} if EARLY < steps else None
    # the second seed set's claims; the figures these calls draw, the loop below redraws from `seeds`
    second = [c for e in ready for c in SECTIONS[e][0](ex._replace(seeds=again), res)[1]] if again else []
    for e in ready:
        t = time.time()
        body, found = SECTIONS[e][0](ex, res)
        claims.append((e, found))
        if at_early and e in TABLES and e not in ("recipes", "weight decay"):      # the claims of the paper's tables
            early.update({tuple(row[:3]): (row[5], v) for v, row, _ in SECTIONS[e][0](ex, at_early)[1]})
        sections.append(f"## {e}\n\n{body}\n\n(section time {time.time() - t:.0f} s)")
    tests = {c: len(r["release"]["scd"]) for (_, c, _), r in sorted(res.items())}
    data = (f"generated by make-data's write_dataset (seed 0, {dict(counts)} shapes) in {made['seconds']:.0f} s, "
            f"{made['MB']:.0f} MB on disk" if made else f"`{data_dir}`")
    head = (f"# rgl_min experiments in miniature\n\nCommand: `python rgl_min.py experiments --tiny{flag} "
            f"--seeds {len(seeds)} --steps {steps}{' --replicate' * bool(again)}`; written "
            f"{time.strftime('%Y-%m-%d')}. Data: {data}; test shapes {tests}. Config.tiny() trained {steps} steps per "
            f"run, seeds {list(seeds)}; every row trains with min-of-3 (noise 32 for RGL-NET) but RGL-NET w/o MoN (one "
            "sample) and the baselines \"as released\" (their scripts' MoN 5, widths and matching; the claims read the "
            "common-protocol rows). Each run is evaluated once, best of 10 samples per test shape, and scored under "
            "both protocols from the same predictions. The verdicts, and the SCD, PA and CA columns, follow the "
            "release's test protocol (B-DGL's test code: RGL-NET ships none), the one that made the paper's numbers: "
            "SCD over the padded point count, PA pooled over parts, CA with the five mirror candidates and the best "
            "sample per batch of 4. \"CA, Eq. 17\" is the paper's protocol (no mirrors, best sample per shape). The "
            "data differ from PartNet: compare orderings, not values.")
    waiting = (f"**Not finished: {len(missing)} of {len(cells)} cells, so "
               f"{', '.join(e for e in only if e not in ready)} wait** (`--report` writes this file again): " +
               "; ".join(" / ".join(map(str, k)) for k in missing))
    train_time = sum(r["seconds"] for r in done.values())
    tail = (f"{len(done)} training runs for {len(res)} table rows: {train_time:.0f} s of training and evaluation, "
            f"{train_time / max(len(done), 1):.0f} s per run.")
    flat = [c for _, found in claims for c in found]
    replicated = [replication(flat, second, seeds, again)] if again else []
    text = "\n\n".join([head] + [waiting] * bool(missing) + [claims_table(flat, early=early)] + replicated +
                       sections + [tail])
    atomic_write(root / "REPORT.md", lambda f: f.write(text.encode()))
    atomic_write(root / "GRIDS.md", lambda f: f.write(grids(claims, early, steps).encode()))
    print(f"experiments: {time.time() - t0:.0f} s; {len(done)} of {len(cells)} cells finished" +
          (f"; missing: {waiting.split(': ', 1)[1]}" if missing else ""))
    return root / "REPORT.md"


# ======================================================================================
# APPENDIX E  BENCH: where the time goes, measured on this machine (not in the paper)
# ======================================================================================
def bench_batch(config, B, P, N, seed=0):
    """A random batch of B shapes of P parts with N points (two parts equivalent)."""
    rng = onp.random.default_rng(seed)
    geo = onp.concatenate([[0, 0], onp.arange(1, P - 1)])
    shapes = [{"part_pcs": rng.normal(size=(P, N, 3)) * 0.1,
               "part_poses": onp.concatenate([rng.normal(size=(P, 3)) * 0.2,
                                              quat_normalize(rng.normal(size=(P, 4)))], 1),
               "part_ids": geo.copy(), "geo_part_ids": geo.copy(), "contact_points": onp.zeros((P, P, 4)),
               "shape_id": k} for k in range(B)]
    return make_batch(shapes, max_parts=config.max_parts, dtype=config.dtype)


def bench_step(config, B, P, N, mon, repeats):
    """(median, min, max) seconds of one training step's min-of-N loss and its gradient (forward + backward)
    over `repeats` runs, after one warm-up run."""
    batch, params = bench_batch(config, B, P, N), init_params(config, 0)
    z = sample_noise(onp.random.default_rng(0), config, mon, batch)
    step = lambda: value_and_grad(mon_loss)(params, batch, config, z)
    step()
    times = timeit.repeat(step, "gc.enable()", number=1, repeat=repeats)   # perf_counter, garbage collection on
    return float(onp.median(times)), min(times), max(times)


def run_bench(repeats=3):
    """The bench table: [(what, (median, min, max) seconds or a note)], training steps of Config.tiny() widths."""
    rows = []
    for B, P, N in [(4, 13, 64), (8, 13, 64), (16, 13, 64), (8, 8, 128)]:   # the generated chairs' P, N; the twin's mid
        both = bench_step(Config.tiny(n_points=N), B, P, N, 1, repeats)
        rows.append((f"tiny step B={B} P={P} N={N} forward+backward ({B / both[0]:.0f} shapes/s)", both))
    mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return rows + [("peak memory of this process (MB)", f"{mb:.0f}")]


def time_to_accuracy(config, root, counts, target=85.0, every=25, runs=3, max_steps=2000, seed=0):
    """bench --time-to-accuracy: wall seconds of run_training on make-data's shapes (seed 0, one category) until val PA,
    the mean of its last `runs` evaluations (one every `every` steps), first reaches target % (or max_steps); then test
    PA and CA (paper protocol, best of 10). Trains `every` steps at a time, each run resuming the last, bit for bit."""
    data, category = experiment_data(pathlib.Path(root), counts)[0], next(iter(counts))
    train_s, val_s, test_s = (load_split(data, category, s, n_points=config.n_points) for s in ("train", "val", "test"))
    t0, reached = time.time(), False
    for steps in range(every, max_steps + 1, every):
        params, history = run_training(dataclasses.replace(config, steps=steps), train_s, val_s,
                                       f"{root}/time_to_accuracy", seed, resume=steps > every, val_every=every,
                                       save_every=every)
        pa = [row[2] for row in history["val"]]
        if reached := len(pa) >= runs and onp.mean(pa[-runs:]) >= target:
            break
    seconds, test = time.time() - t0, evaluate(params, test_s, config, 10, seed=seed, model=model_of(config))["best"]
    return {"seconds": seconds, "steps": steps, "reached": bool(reached), "target": target, "val_PA": pa,
            "test_PA": test["PA"], "test_CA": test["CA"], "blas_threads": blas_threads()}


SPREAD_RECIPES = ("L2 in Adam (as released)", "decoupled decay", "no weight decay",   # ABLATIONS' rows, each at
                  "no weight decay, lr 3e-3 (Config.tiny())")                               # train --tiny's budget
SPREAD_SOURCES = ("initial weights", "batch order", "noise z", "points", "evaluation")   # bench --spread varies each


def spread_run(config, seed, source=None, k=0):
    """train --tiny --seed seed on data_sample/, and with source (of SPREAD_SOURCES) drawn from its own seed k:
    init_params', load_split's (points) or evaluate's seed k; "batch order" k > 0 permutes the training list, which
    changes the shapes each step picks and no draw; "noise z" k > 0 turns every z by a fixed random rotation (still
    N(0, I), the same batches). -> test PA (paper protocol), CA and SCD (release protocol), best of 10; the own-class
    share minus uniform at t = 1, 2 (relation_attention); the training loss per step."""
    seeds, model = {**dict.fromkeys(SPREAD_SOURCES, seed), **({source: k} if source else {})}, model_of(config)
    with contextlib.redirect_stdout(io.StringIO()):            # (the load lines: one per run, no news)
        train_s, test_s = (load_split(DATA_SAMPLE, "Chair", split, n_points=config.n_points, seed=seeds["points"])
                           for split in ("train", "test"))
    if source == "batch order" and k:
        train_s = [train_s[i] for i in onp.random.default_rng(k).permutation(len(train_s))]
    if source == "noise z" and k:
        turn = onp.linalg.qr(onp.random.default_rng(k).normal(size=(config.noise_dim,) * 2))[0]
        model = model._replace(network=lambda p, batch, c, z, net=model.network: net(p, batch, c, z @ turn))
    flat, unflatten = flatten(init_params(config, seeds["initial weights"]))
    state = {"flat": flat, "unflatten": unflatten, "opt": adam_init(flat), "history": {"train": []}}
    train(config, train_s, state, optimiser_of(config), seed, model=model)
    params, s = unflatten(state["flat"]), seeds["evaluation"]
    paper, release = (evaluate(params, test_s, config, 10, p, seed=s, batch_size=b)["best"]   # as train's summary
                      for p, b in ((PAPER_PROTOCOL, None), (RELEASE_PROTOCOL, min(4, len(test_s)))))
    att = relation_attention(params, test_s, config, "Chair", s)
    return {"PA": paper["PA"], "CA": release["CA"], "SCD": release["SCD"],
            "share": [att[t]["share"] - att[t]["uniform"] for t in (1, 2)],
            "loss": [row[1] for row in state["history"]["train"]]}


def spread_job(job):
    """A worker's spread_run: job = (recipe, seed, source, k) -> (job, result)."""
    recipe, *run = job
    return job, spread_run(dataclasses.replace(Config.tiny(), **ABLATIONS[recipe][0]), *run)


def run_spread(root, seeds=10, workers=2, sources=SPREAD_SOURCES):
    """bench --spread: train --tiny's outcome over `seeds` seeds for each of SPREAD_RECIPES, and for Config.tiny()'s
    recipe the spread of each of the sources varied alone (the rest at seed 0). Each run is kept in
    root/spread.json as it ends (a rerun goes on); -> the path of SPREAD.md, beside it spread.png."""
    root, chosen = pathlib.Path(root), SPREAD_RECIPES[-1]
    root.mkdir(parents=True, exist_ok=True)
    done = json.loads((root / "spread.json").read_text()) if (root / "spread.json").is_file() else {}
    job = lambda r, s, source=None, k=0: (r, s, source if k else None, k)   # source k = 0: the seed-0 run itself
    jobs = list(dict.fromkeys([job(r, s) for r in SPREAD_RECIPES for s in range(seeds)] +
                              [job(chosen, 0, source, k) for source in sources for k in range(seeds)]))
    todo, t0 = [j for j in jobs if json.dumps(j) not in done], time.time()
    print(f"bench --spread: {len(todo)} train --tiny runs to go (of {len(jobs)}), {workers} at a time")
    with one_blas_thread():                                    # (Ctrl-C is this process's: it terminates the pool)
        pool = multiprocessing.get_context("spawn").Pool(workers, signal.signal, (signal.SIGINT, signal.SIG_IGN)) if (
            workers > 1) else None
    try:
        results = pool.imap_unordered(spread_job, todo) if pool else map(spread_job, todo)
        for n, (ran, result) in enumerate(results, 1):
            done[json.dumps(ran)] = result
            write_json(root / "spread.json", done)
            print(f"run {n} of {len(todo)} ({', '.join(map(str, ran))}): test PA {result['PA']:.1f} %, "
                  f"{time.time() - t0:.0f} s", flush=True)
    finally:
        if pool:
            pool.terminate()
    runs = lambda r, source=None: [done[json.dumps(job(r, 0, source, k) if source else job(r, k))]
                                   for k in range(seeds)]
    interval = lambda x: f"{onp.mean(x):+.3f} [{onp.mean(x) - t_half(x):+.3f}, {onp.mean(x) + t_half(x):+.3f}]"
    rows = [[r, mean_std([x["PA"] for x in runs(r)]), f"{min(x['PA'] for x in runs(r)):.1f}",
             mean_std([x["CA"] for x in runs(r)]), mean_std([x["SCD"] for x in runs(r)], 4)]
            + [interval([x["share"][t] for x in runs(r)]) for t in (0, 1)] for r in SPREAD_RECIPES]
    parts = [[source, f"{onp.std([x['PA'] for x in runs(chosen, source)]):.1f}",
              f"{min(x['PA'] for x in runs(chosen, source)):.1f} to {max(x['PA'] for x in runs(chosen, source)):.1f}"]
             for source in sources]
    figure_lines(root / "spread.png", list(range(1, len(runs(chosen)[0]["loss"]) + 1)),
                 {r: [x["loss"] for x in runs(r)] for r in SPREAD_RECIPES}, "training step", "training loss (Eq. 11)")
    text = (f"# train --tiny over seeds 0-{seeds - 1}\n\nCommand: `python rgl_min.py bench --spread`. Each row: "
            f"{seeds} runs of train --tiny on data_sample/ (its seed for every draw); test PA (paper protocol), CA and "
            "SCD (release protocol), best of 10 samples: mean ± SD over seeds; attention: the own-class share of a "
            "part's weight minus what uniform weights give, mean [95 % t interval] over seeds (0: uniform). "
            "spread.png: the training loss, mean ± SD.\n\n" + markdown(
                ["recipe", "PA %", "PA min", "CA %", "SCD", "attention t = 1", "attention t = 2"], rows) +
            f"\n\n## Where {chosen}'s spread comes from\n\nOne source of randomness drawn from seeds 0-{seeds - 1}, "
            "the others at seed 0 (spread_run): the SD of test PA over those runs.\n\n" +
            markdown(["source varied alone", "PA SD", "PA range"], parts) + "\n")
    atomic_write(root / "SPREAD.md", lambda f: f.write(text.encode()))
    return root / "SPREAD.md"


def bench_table(rows):
    cells = lambda r: " | ".join(f"{t:.4f}" for t in r) if isinstance(r, tuple) else f"{r} | | "
    return "\n".join(["| what | median (s) | min | max |", "|---|---|---|---|"]
                     + [f"| {w} | {cells(r)} |" for w, r in rows])


# ======================================================================================
# APPENDIX F  SPEED-UPS: primitives with hand-written gradients (not in the paper)
# Each computes what the plain function that calls it reads as; the tests check the gradients (check_grads)
# and the equality. Each casts its incoming gradient to its value's dtype: autograd's VJPs of np.where,
# np.min and np.maximum turn float32 gradients into float64, which would run the whole backward pass in float64.
# ======================================================================================
def tree_map(f, tree):
    """The same nested dicts and lists with f(array) for each array, called in autograd.misc.flatten's order."""
    if isinstance(tree, dict):
        new = {k: tree_map(f, tree[k]) for k in sorted(tree)}
        return {k: new[k] for k in tree}
    return [tree_map(f, v) for v in tree] if isinstance(tree, list) else f(tree)


def flatten(tree):
    """autograd.misc.flatten in plain numpy: (flat [D], unflatten) for nested dicts and lists of arrays, tested equal.
    Autograd's traces the whole tree at each call; unflatten(vector) takes each array out as one piece, so that
    train_step's gradient on the flat vector costs one [D] vector in all (autograd's slices: one [D] vector each)."""
    leaves = []
    tree_map(leaves.append, tree)

    def unflatten(vector):
        starts = iter(onp.cumsum([0] + [onp.size(x) for x in leaves]))
        return tree_map(lambda x: piece(vector, int(next(starts)), onp.shape(x)), tree)
    return onp.concatenate([onp.ravel(x) for x in leaves] or [onp.zeros(0)]), unflatten


@primitive
def piece(vector, start, shape):
    """vector[start:start + n].reshape(shape), n = prod(shape); its gradient is added into the one [D] vector."""
    return vector[start:start + math.prod(shape)].reshape(shape)


def add_piece(total, start, g):
    total[start:start + g.size] += g.ravel()
    return total


defvjp(piece, lambda ans, vector, start, shape:
       lambda g: SparseObject(vspace(vector), lambda t: add_piece(t, start, g)))


@primitive
def take_rows(a, idx):
    """a[idx] for a [M, D] and integer idx of any shape -> [*idx.shape, D]."""
    return a[idx]


def take_rows_vjp(ans, a, idx):
    """Scatter-add the gradient back to the rows, as a sparse [len(a), idx.size] 0/1 matrix times the gradient's
    rows (faster than np.add.at or one bincount per column)."""
    n = idx.size
    S = scipy.sparse.csr_matrix((onp.ones(n, a.dtype), idx.reshape(-1), onp.arange(n + 1)), shape=(n, len(a))).T
    return lambda g: S @ g.reshape(n, -1).astype(a.dtype, copy=False)


defvjp(take_rows, take_rows_vjp)


@primitive
def max_pool(x):
    """np.max(x, axis=-2), the max over the points axis: [..., N, C] -> [..., C]."""
    return onp.max(x, axis=-2)


def max_pool_vjp(ans, x):
    """The gradient goes to the maximal point (the first of ties); autograd's np.max would build [..., N, C] masks."""
    def vjp(g):
        out = onp.zeros_like(x)
        onp.put_along_axis(out, onp.argmax(x, axis=-2)[..., None, :], g[..., None, :], axis=-2)
        return out
    return vjp


defvjp(max_pool, max_pool_vjp)


def dense_max(p, x):
    """max_pool(relu(linear(p, x))): x [..., N, D] -> [..., C], with the maximal point of each channel found
    untraced (argmax_points) and only those points' x W + b traced (dense_at): no [..., N, C] activations traced.
    It is what keeps the paper-size step under 5 GB: bench_step at paper size (B=16, P=20, N=1000) peaked at 1361 MB
    with it, 5059 MB with the plain max_pool(relu(linear(p, x))) (tested equal to it)."""
    N, D = x.shape[-2:]
    flat = np.reshape(x, (-1, D))                              # [K N, D]
    rows = argmax_points(getval(flat).reshape(-1, N, D), getval(p["W"]))   # [K, C]
    return np.reshape(relu(dense_at(p["W"], p["b"], flat, rows)), x.shape[:-2] + (-1,))


@primitive
def dense_at(W, b, x, rows):
    """Channel c of x W + b at row rows[k, c] only: x [M, D], rows [K, C] -> [K, C]."""
    return onp.einsum("kcd,dc->kc", x[rows], W) + b


def dense_at_vjp(argnums, ans, args, kwargs):
    """With S [M, C] the sparse matrix of g at (rows[k, c], c): dW = (S^T x)^T, db = sum_k g,
    dx = S W^T; no [K, C, D] array and no dense [M, C] one."""
    W, b, x, rows = args

    def vjp(g):
        g = g.astype(ans.dtype, copy=False)
        cols = onp.tile(onp.arange(g.shape[1]), len(g))       # c of each (k, c)
        S = scipy.sparse.csr_matrix((g.reshape(-1), (rows.reshape(-1), cols)), shape=(len(x), g.shape[1]))
        grads = (lambda: (S.T @ x).T, lambda: g.sum(0), lambda: S @ W.T)
        return tuple(grads[k]() for k in argnums)
    return vjp


defvjp_argnums(dense_at, dense_at_vjp)


def argmax_points(x, W, block=1 << 24):
    """Row k N + n of the point n maximising (x_k W)_c (the bias does not move it), per part
    k and channel c. x [K, N, D], W [D, C] -> [K, C]; blocks of ~block entries of x W."""
    K, N = x.shape[:2]
    step = max(1, block // (N * W.shape[1]))
    idx = [onp.argmax(onp.matmul(W.T, x[s:s + step].swapaxes(1, 2)), axis=-1) for s in range(0, K, step)]
    return onp.concatenate(idx) + N * onp.arange(K)[:, None]


def nearest_valid(x, y, x_valid, y_valid):
    """Both directions' nearest valid points in the same pair: raw x [K, N, 3], y [K, M, 3] and masks ->
    flat rows of y.reshape(-1, 3) nearest to each point of x [K, N], of x.reshape(-1, 3) to y [K, M] (0: padding).
    One cKDTree holds every valid point, in 2K regions along the x axis: y of pair k shifted by k * 8R,
    x of pair k by (K + k) * 8R, R bounding every coordinate; x's queries go to region k, y's to K + k.
    A pair spans at most 2 sqrt(3) R < 8R - 2R, so each nearest point is in the query's region."""
    if not (onp.isfinite(x).all() and onp.isfinite(y).all()):
        raise FloatingPointError("chamfer: points are NaN or inf")
    K, N = x.shape[:2]
    shift = onp.zeros((2 * K, 1, 3))
    shift[:, 0, 0] = onp.arange(2 * K) * 8.0 * (max(onp.abs(x).max(), onp.abs(y).max()) + 1.0)
    flat = lambda a, b: onp.concatenate([a.reshape(-1, 3), b.reshape(-1, 3)])   # [K N + K M, 3]
    keep = onp.flatnonzero(onp.concatenate([x_valid.reshape(-1), y_valid.reshape(-1)]))
    tree = cKDTree(flat(x + shift[K:], y + shift[:K])[keep], balanced_tree=False, compact_nodes=False)
    with stop_signals_held():                                  # a Ctrl-C must not leave the query's threads running
        _, j = tree.query(flat(x + shift[:K], y + shift[K:])[keep],  # threads pay off on big queries only
                          workers=-1 if len(keep) > 50000 else 1)
    rows = onp.zeros(len(x_valid.reshape(-1)) + len(y_valid.reshape(-1)), int)
    rows[keep] = keep[j]                                       # into [x rows; y rows]
    return onp.maximum(rows[:K * N] - K * N, 0).reshape(K, N), rows[K * N:].reshape(y.shape[:2])


def nearest_valid_loop(x, y, x_valid, y_valid):
    """nearest_valid written plainly: one cKDTree per pair and direction, in a Python loop (tested equal)."""
    K, N, M = x.shape[0], x.shape[1], y.shape[1]
    to_y, to_x = onp.zeros((K, N), int), onp.zeros((K, M), int)
    for k in range(K):
        xs, ys = onp.flatnonzero(x_valid[k]), onp.flatnonzero(y_valid[k])
        if len(xs):
            to_y[k, xs] = k * M + ys[cKDTree(y[k, ys]).query(x[k, xs])[1]]
            to_x[k, ys] = k * N + xs[cKDTree(x[k, xs]).query(y[k, ys])[1]]
    return to_y, to_x


def gru_gates(W_ih, b_ih, W_hh, b_hh, x, h):
    """gru_cell's four equations in plain numpy (its shapes, gate rows r, z, n) -> r, z, n, W_hn h + b_hn and h'."""
    x_r, x_z, x_n = onp.split(onp.matmul(x, W_ih.T) + b_ih, 3, axis=-1)
    h_r, h_z, h_n = onp.split(onp.matmul(h, W_hh.T) + b_hh, 3, axis=-1)
    r, z = expit(x_r + h_r), expit(x_z + h_z)
    n = onp.tanh(x_n + r * h_n)
    return r, z, n, h_n, n + z * (h - n)                       # n + z (h - n) = (1 - z) n + z h


@primitive
def gru_step(W_ih, b_ih, W_hh, b_hh, x, h):
    """gru_cell as one autograd primitive -> h' [B, H]. Its hand-written gradient (gru_step_vjp, checked by
    check_grads in the tests) replaces a step's ~20 traced operations (the recurrence was half of autograd's graph)."""
    return gru_gates(W_ih, b_ih, W_hh, b_hh, x, h)[-1]


def gru_step_vjp(argnums, ans, args, kwargs):
    """d(loss)/d(W_ih, b_ih, W_hh, b_hh, x, h) of gru_step from the gradient g of h'."""
    W_ih, b_ih, W_hh, b_hh, x, h = args
    r, z, n, h_n, _ = gru_gates(*args)

    def vjp(g):
        g = g.astype(ans.dtype, copy=False)
        d_an = g * (1 - z) * (1 - n ** 2)                      # through n = tanh(a_n)
        d_ar = d_an * h_n * r * (1 - r)                        # through r = s(a_r)
        d_az = g * (h - n) * z * (1 - z)                       # through z = s(a_z)
        d_gx = onp.concatenate([d_ar, d_az, d_an], axis=-1)    # d(W_ih x + b_ih)
        d_gh = onp.concatenate([d_ar, d_az, d_an * r], axis=-1)   # d(W_hh h + b_hh)
        grads = (onp.matmul(d_gx.T, x), d_gx.sum(0), onp.matmul(d_gh.T, h), d_gh.sum(0),
                 onp.matmul(d_gx, W_ih), g * z + onp.matmul(d_gh, W_hh))
        return tuple(grads[k] for k in argnums)
    return vjp


defvjp_argnums(gru_step, gru_step_vjp)


# ======================================================================================
# APPENDIX G  FIGURES, EXPLAIN AND THE COMMAND LINE (not in the paper)
# ======================================================================================
def pyplot():
    """matplotlib.pyplot on the file-only Agg backend, imported when a figure is made."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path):                                    # in the format its suffix names (cmd_plot checks it)
    atomic_write(path, lambda f: fig.savefig(f, format=pathlib.Path(path).suffix[1:], dpi=90, bbox_inches="tight"))
    pyplot().close(fig)


def scatter_parts(ax, title, parts, ids=None, frame=None):
    """3-D scatter of parts [P, N, 3], equal axes, y up, seen from the front (+z) and the right:
    one colour per semantic class id in ids [P] (per part without). Drawn (x, -z, y): a rotation.
    The axes also span the points `frame` (the ground truth: one scale for a row)."""
    for k, pts in enumerate(parts):
        ax.scatter(pts[:, 0], -pts[:, 2], pts[:, 1], s=0.4, color=f"C{(k if ids is None else ids[k]) % 10}")
    allp = onp.concatenate(list(parts) + ([] if frame is None else [onp.reshape(frame, (-1, 3))]))
    allp = allp[:, [0, 2, 1]] * [1, -1, 1]                             # drawn (x, -z, y)
    mid, half = (allp.max(0) + allp.min(0)) / 2, (allp.max(0) - allp.min(0)).max() / 2 + 1e-6
    ax.set(**{f"{a}lim": (m - half, m + half) for a, m in zip("xyz", mid)})
    ax.set_box_aspect((1, 1, 1), zoom=1.25)
    ax.view_init(elev=20, azim=-60)
    ax.set_axis_off()
    ax.set_title(title, fontsize=11)


def plot_grid(path, rows, category=None, title=None):
    """One row per shape, one panel per (title, parts [P, N, 3][, class ids [P]]) in it; with
    a category, a legend of its class names; title above all."""
    plt, ids = pyplot(), sorted({int(k) for row in rows for panel in row[:1] if len(panel) > 2 for k in panel[2]})
    head = 0.5 * bool(title) + 0.25 * (title or "").count("\n") + 0.2 * ("\n" in rows[0][0][0])   # titles' lines
    inches = 3.2 * len(rows) + 0.4 * bool(category) + head
    fig = plt.figure(figsize=(3.2 * len(rows[0]), inches))
    for r, row in enumerate(rows):
        for c, panel in enumerate(row):
            scatter_parts(fig.add_subplot(len(rows), len(row), r * len(row) + c + 1, projection="3d"), *panel)
    fig.subplots_adjust(0, 0.35 * bool(category) / inches, 1, 1 - (0.2 + head) / inches, 0, 0.12)
    if title:
        fig.suptitle(title, fontsize=12)
    if category and ids:
        fig.legend([plt.Line2D([], [], ls="", marker="o", color=f"C{k % 10}") for k in ids],
                   class_names(category, ids), loc="lower center", ncol=len(ids), frameon=False)
    save_figure(fig, path)


def assembly_rows(params, shapes, config, seed=0, steps=False, drawn=None):
    """Panels per shape, labelled by shape_label: input parts in their canonical frames on a grid (with steps: T(0)),
    one sample's prediction (with steps: T(t) after each iteration t), ground truth; drawn: the shapes' all points."""
    batch, model = make_batch(shapes, max_parts=config.max_parts, dtype=config.dtype), model_of(config)
    z = sample_noise(onp.random.default_rng(seed), config, 1, batch, model)[0]
    poses = model.network(params, batch, config, z)
    target = match_equivalent_parts(poses[-1], batch["part_poses"], batch, config.match_points)
    right = part_correct(poses[-1], target, batch["part_pcs"], batch["part_valids"]).sum(1)
    pa = part_accuracy(right, batch["part_valids"].sum(1))                             # Eq. 16 of what is drawn
    start = [("T(0) = identity", identity_pose(poses[0].shape[:2]))] if steps else []
    shown = start + ([(f"T({t + 1})", p) for t, p in enumerate(poses)] if steps else [("one sample", poses[-1])])
    rows = []
    for b, s in enumerate(drawn or shapes):
        P, pcs, ids = len(s["part_pcs"]), s["part_pcs"], s["part_ids"]
        truth = transform(batch["part_poses"][b, :P], pcs)
        cols, cell = int(onp.ceil(onp.sqrt(P))), (pcs.max(1) - pcs.min(1)).max() * 1.2
        grid = onp.stack([onp.arange(P) % cols, -(onp.arange(P) // cols), onp.zeros(P)], -1) * cell  # x across, y down
        panels = (([] if steps else [("input parts", pcs + grid[:, None, :], ids)])
                  + [(t, transform(p[b, :P], pcs), ids, truth) for t, p in shown[:-1]]
                  + [(f"{shown[-1][0]}: PA {pa[b]:.0%}", transform(shown[-1][1][b, :P], pcs), ids, truth)]
                  + [("ground truth", truth, ids)])
        rows.append([(f"{shape_label(shapes[b])}\n" * (k == 0) + p[0],) + p[1:] for k, p in enumerate(panels)])
    return rows


def shape_label(shape):
    """A shape's place in its split's index and its id: "test shape 3 of 13 (id 28)" (load_split's; else "id 28")."""
    if "index" not in shape:
        return f"id {shape['shape_id']}"
    return f"{shape['split']} shape {shape['index'][0] + 1} of {shape['index'][1]} (id {shape['shape_id']})"


def plot_losses(path, history, config, title):
    """loss.png: training loss (and its running mean) and validation loss against step."""
    fig, ax = pyplot().subplots(figsize=(6, 3.5))
    tr = onp.array(history["train"])
    ax.plot(tr[:, 0], tr[:, 1], lw=0.5, alpha=0.4, label="train (per step)")
    if (k := len(tr) // 20) > 1:
        ax.plot(tr[k - 1:, 0], onp.convolve(tr[:, 1], onp.ones(k) / k, "valid"), label=f"train (mean of {k} steps)")
    if history["val"]:
        va = onp.array(history["val"])
        ax.plot(va[:, 0], va[:, 1], "o-", label="validation")
    ax.set(xlabel="step", yscale="log", title=title, ylabel=f"min-of-N loss (Eq. 11), N = {config.mon}"
           if config.mon > 1 else "loss of one noise sample (N = 1)")
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path)


def model_name(config):
    """The model as the paper's Table 1 names it ("... variant" with a Table 2 or release switch)."""
    names = {"rgl": "RGL-NET", "dgl": "B-DGL", "global": "B-Global", "lstm": "B-LSTM"}
    return names[config.model] + " variant" * bool(config.variant or config.release)


def results_table(rows):
    """A markdown table like the paper's Table 1: one row per (name, evaluate() result)."""
    cells = lambda m: [f"{m['SCD']:.4f}", f"{m['PA']:.1f}", f"{m['CA']:.1f}", f"{m['rotation_error']:.1f}"]
    pooled = "pooled " if rows[0][1]["best"].get("pooled") else ""
    head = ["model", "SCD (shape Chamfer distance)", f"PA {pooled}(%)", f"CA {pooled}(%)", "rotation error (degrees)"]
    return markdown(head, [[name] + cells(r["best"]) for name, r in rows])


DATA_SAMPLE = pathlib.Path(__file__).resolve().parent / "data_sample"


# ---- explain: one shape through the equations; the relation weights of Eq. 3 ---------
def class_names(category, part_ids):
    """Each part's semantic class name as appendix B's generator names them ("class k" otherwise)."""
    ids = {"Chair": CHAIR_IDS, "Table": TABLE_IDS, "Lamp": LAMP_IDS}.get(category, {})
    names = {v: k for k, v in ids.items()}
    return [names.get(int(k), f"class {int(k)}") for k in part_ids]


def traced(params, batch, config, z):
    """forward's iterations with what each made (forward's trace; the release's reading: table2_iterations'), and
    h_1 (Eq. 4)."""
    its = []
    (forward if is_paper_model(config) else table2_iterations)(params, batch, config, z, its)
    return initial_hidden(z, config.hidden_dim), its


def contact_pairs(pred, batch):
    """Connectivity (Eq. 17) pair by pair on shape 0: the flagged contact pairs (i, j), i < j, and which are kept."""
    cp, valid = batch["contact_points"][:1], batch["part_valids"][:1]
    pairs = onp.argwhere(onp.triu(cp[0, ..., 0] > 0))
    only = onp.zeros((len(pairs),) + cp.shape[1:3])                        # [K, P, P]: one pair each
    only[onp.arange(len(pairs)), pairs[:, 0], pairs[:, 1]] = 1
    only = (only + onp.swapaxes(only, 1, 2))[..., None] * cp           # [K, P, P, 4]
    kept, _ = contact_counts(onp.repeat(pred[:1], len(pairs), 0), only, onp.repeat(valid, len(pairs), 0))
    return pairs, kept > 0


def explain_lines(params, batch, config, zs, names):
    """explain's lines after its header: the parts, then a block per §3.1 and Eqs. 1-18 on shape 0 in the
    paper's order: the equation and the function computing it, then, indented, what it makes (from the
    first noise sample zs[0], but Eqs. 11 and 18)."""
    import textwrap
    # 'v_i [B, P, F] = [1, 9, 64]': the paper's symbols, then the array's real shape
    sym = lambda name, dims, x: f"{name} [{dims}] = [{', '.join(str(k) for k in onp.shape(x))}]"

    def listing(label, items):                                             # label then the items, wrapped
        text = f"{label}{', '.join(i.replace(' ', '~') for i in items) or 'none'}"
        return [s.replace("~", " ") for s in textwrap.wrap(text, 96, subsequent_indent="  ")]
    h1, its = traced(params, batch, config, zs[0])
    first, last, n, v0 = its[0], its[-1], len(names), its[0]["v"]
    pcs, valid, poses = batch["part_pcs"], batch["part_valids"], [s["T_new"] for s in its]
    bump = onp.eye(first["r"].shape[1])[n - 1][:, None]                                # 1 on r_P's entries
    a2, b2 = progressive_encoder(params["iters"][0], first["r"] + bump, valid, h1, h1)
    moved = lambda x, y: " ".join(f"{d:.2f}".lstrip("0") for d in onp.abs(x - y).max(-1)[0])
    noise = onp.flatnonzero(h1[0])
    w1j = [f"{j + 1} {names[j]} " + "/".join(f"{s['w'][0, 0, j]:.2f}"[1:] for s in its[1:]) for j in range(n)]
    c = lambda pose: "(" + ",".join(f"{x:.2f}" for x in pose[0, 0, :3]) + ")"
    model = model_of(config)
    each = onp.array([[float(x[0]) for x in model.losses([T], batch, config, 1)] for T in poses])  # [iters, 3]
    weights = (config.w_trans, config.w_rot, config.w_shape)
    loss = lambda k: f"after iterations 1..{len(poses)}: " + " ".join(f"{x:.4f}" for x in each[:, k]) \
        + f"; summed {each[:, k].sum():.4f}, weight {weights[k]:g}"
    target = match_equivalent_parts(poses[-1], batch["part_poses"], batch, config.match_points)
    d = chamfer(transform(poses[-1], pcs), transform(target, pcs))[0]                 # Eq. 14 of each placed part
    ok = part_correct(poses[-1], target, pcs, valid)[0]
    parts, turn = [f"{i + 1} {names[i]} {d[i]:.3f}" for i in range(n)], rotation_error(poses[-1], target)[0, :n]
    pairs, kept = contact_pairs(poses[-1], batch)
    samples = [float(mon_loss(params, batch, config, z[None], model=model)) for z in
               sample_noise(onp.random.default_rng(1), config, 10, batch, model)]
    blocks = [
        ("§3.1", "v_i(0) = PointNet(P_i)", "pointnet",
         [sym("P_i", "B, P, N, 3", pcs) + " -> " + sym("v_i(0)", "B, P, F", v0)]),
        ("Eq. 1", "e_ij = f_edge([v_i; v_j])", "edge_messages",
         [sym("v_i(t)", "B, P, F", first["v"]) + " -> " + sym("e_ij", "B, P, P, F", first["e"])]),
        ("Eq. 2", "m_i = sum_j w_ij e_ij / (sum_j w_ij + 1e-6)", "aggregate_messages",
         [sym("w_ij", "B, P, P", first["w"]) + " -> " + sym("m_i", "B, P, F", first["m"]) + "; w(0) = 1"]),
        ("Eq. 3", "w_ij = sigmoid(f_rel([f_i; f_j])), f_i = f_feat(T_i(t))", "relation_weights",
         [sym("T_i(t)", "B, P, 7", last["T"]) + " -> " + sym("f_i", "B, P, C", last["T"][..., :1] * onp.ones(
             config.feat_widths[-1])) + " -> " + sym("w_ij", "B, P, P", last["w"])]
         + listing(f"w_1j at t = {'/'.join(str(t) for t in range(1, len(its)))}, part 1 to part j: ", w1j)),
        ("Eq. 4", "h_1 = g_N = [z; 0]", "initial_hidden",
         [sym("z", "B, Z", zs[0]) + " -> " + sym("h_1", "B, H", h1) + ": entries "
          + (f"1-{noise.max() + 1} are noise z, the rest 0" if len(noise) else "all 0 (no noise)")]),
        ("Eqs. 5-8", "a_i = h_{i+1} = GRU(r_i, h_i), b_i = g_{i-1} = GRU(r_i, g_i)", "progressive_encoder, gru_cell",
         [sym("r_i = [v_i; m_i]", "B, P, 2F", first["r"]) + " -> " + sym("a_i, b_i", "B, P, H", first["a"]),
          f"r_P changed (part {n} only): max |a_i change| = {moved(a2, first['a'])}",
          f"{'':21}max |b_i change| = {moved(b2, first['b'])}"]),
        ("Eq. 9", "v_i(t+1) = f_concat([a_i; b_i])", "f_concat",
         [sym("[a_i; b_i]", "B, P, 2H", np.concatenate([first["a"], first["b"]], -1)) + " -> "
          + sym("v_i(t+1)", "B, P, F", first["v_new"])]),
        ("Eq. 10", "T_i(t+1) = f_pose(v_i(t+1), v_i(0), T_i(t))", "pose_decoder",
         [sym("T_i(t+1) = [c_i; q_i]", "B, P, 7", first["T_new"])
          + f"; |q_i| = 1 to {onp.abs(onp.linalg.norm(last['T_new'][0, :n, 3:], axis=-1) - 1).max():.0e}",
          f"part 1 ({names[0]}): c_1 " + " -> ".join(c(T) for T in poses) + f"; truth c*_1 {c(batch['part_poses'])}"]),
        ("Eq. 11", "L_mon = min over the paper's N (our S) noise samples of the sum below", "mon_loss",
         [sym("z", "S, B, Z", zs) + f"; L_mon = {float(mon_loss(params, batch, config, zs, model=model)):.4f}"
          f"; this sample: {each.sum(0) @ weights:.4f}"]),
        ("Eq. 12", "L_t = mean_i |c_i - c*_i|^2 (equivalent parts matched first)", "translation_loss", [loss(0)]),
        ("Eq. 13", "L_r = mean_i d_c(q_i(P_i), q*_i(P_i))", "rotation_loss", [loss(1)]),
        ("Eq. 14", "d_c(X, Y) = mean_x min_y |x - y|^2 + mean_y min_x |x - y|^2", "chamfer",
         [sym("X = T_1(P_1), Y = T*_1(P_1)", "N, 3", pcs[0, 0]) + f": d_c = {d[0]:.4f} (part 1, {names[0]})"]),
        ("Eq. 15", "L_s = d_c(the whole prediction, the whole truth)", "shape_loss",
         [sym("S*", "B, P*N, 3", transform(target, pcs).reshape(1, -1, 3)) + "; " + loss(2)]),
        ("Eq. 16", "PA = share of parts with d_c(T_i(P_i), T*_i(P_i)) < 0.01", "part_accuracy",
         listing("counted: ", [p for p, k in zip(parts, ok) if k])
         + listing("not counted: ", [p for p, k in zip(parts, ok) if not k])
         + [f"PA = {float(part_accuracy(ok.sum(), n)):.1%}"]
         + listing(f"rotation error (rotation_error, degrees; mean {turn.mean():.1f}): ",
                   [f"{i + 1} {t:.0f}" for i, t in enumerate(turn)])),
        ("Eq. 17", "CA = share of contact pairs with |T_i(c_ij) - T_j(c_ji)|^2 < 0.01", "connectivity_accuracy",
         listing("kept: ", [f"{i + 1}-{j + 1} {names[i]}-{names[j]}" for (i, j), k in zip(pairs, kept) if k])
         + listing("lost: ", [f"{i + 1}-{j + 1}" for (i, j), k in zip(pairs, kept) if not k])
         + [f"CA = {float(connectivity_accuracy(2 * kept.sum(), 2 * len(pairs))):.1%} of {len(pairs)} pairs (each "
            "counted in both orders)" if len(pairs) else "CA: none, this shape has no contact pairs"]),
        ("Eq. 18", "V_E = max - min of the loss over E noise samples", "variability",
         [f"E = 10: loss from {min(samples):.4f} to {max(samples):.4f}, V_E = "
          f"{variability(onp.array(samples)[:, None])[0]:.4f}"])]
    legend = listing("parts i (appendix B's class names): ", [f"{i + 1} {c}" for i, c in enumerate(names)])
    return ["    " + s for s in legend] + [line for eq, formula, function, shown in blocks
                                         for line in [f"{eq:<9}{formula:<62} {function}"] + ["    " + s for s in shown]]


def plot_weights(path, params, shape, config, category, seed=0):
    """Eq. 3's w_ij at t = 1, 2 for one shape as heat maps (row i, column j), parts labelled by class, as Eq. 2
    uses them: each row's share, n w_ij / sum_j w_ij for n parts (1: uniform), on a log scale."""
    batch = make_batch([shape], max_parts=config.max_parts, dtype=config.dtype)
    z = sample_noise(onp.random.default_rng(seed), config, 1, batch)[0]
    labels, plt = [f"{c} {i + 1}" for i, c in enumerate(class_names(category, shape["part_ids"]))], pyplot()
    ws = [s["w"][0, :len(labels), :len(labels)] for s in traced(params, batch, config, z)[1][1:]]     # t = 1, 2
    fig, axes = plt.subplots(1, len(ws), figsize=(5 * len(ws) + 1, 5), squeeze=False, layout="constrained")
    for t, (ax, w) in enumerate(zip(axes[0], ws), 1):
        im = ax.imshow(len(w) * w / w.sum(-1, keepdims=True), cmap="RdBu_r",        # clip: a w_ij of 0 is dark, too
                       norm=plt.matplotlib.colors.LogNorm(0.1, 10, clip=True))
        ax.set_xticks(range(len(labels)), labels, rotation=90, fontsize=8)
        ax.set_yticks(range(len(labels)), labels, fontsize=8)
        ax.set(xlabel="part j", ylabel="part i")
        flat = "\nflat: f_rel gives every pair the same weight" * bool(w.max() - w.min() < 1e-3)
        ax.set_title(f"{shape_label(shape)}, t = {t} (at t = 0 every w_ij = 1)\n"
                     f"relation weights w_ij (Eq. 3) from {w.min():.3f} to {w.max():.3f}{flat}")
    fig.colorbar(im, ax=list(axes[0]), shrink=0.8, label="share of part i's attention, relative to uniform")
    save_figure(fig, path)


def attention_shares(w, ids, valid, legs=None, backs=None):
    """The paper's intuition for Eq. 3 as Eq. 2 uses the weights (only their ratios matter there): per shape,
    summed over its parts i that have other parts j of their own class and of another, the share of i's
    weight that goes to its own class, sum_j w_ij [same] / sum_j w_ij (j != i), and the share uniform weights
    would give; with class ids legs / backs, summed over the legs i with another leg and a back, their normalised
    weights w_ij / sum_k w_ik to the other legs and to the backs, the same for uniform weights, and the pair
    counts (leg_share turns them into one figure). w [B, P, P], ids, valid [B, P] -> dict of [B]."""
    other = valid[:, :, None] * valid[:, None, :] * (1 - onp.eye(ids.shape[1]))          # [B, P, P]: valid j != i
    same = (ids[:, :, None] == ids[:, None, :]) * other
    mixed = ((same.sum(-1) > 0) & ((other - same).sum(-1) > 0)) * valid                  # [B, P]: both kinds
    share = (w * same).sum(-1) / onp.maximum((w * other).sum(-1), 1e-30)                  # [B, P]
    out = {"share": (share * mixed).sum(-1), "parts": mixed.sum(-1),
           "uniform": (same.sum(-1) / onp.maximum(other.sum(-1), 1) * mixed).sum(-1)}
    if legs is not None:
        wn = w * other / onp.maximum((w * other).sum(-1, keepdims=True), 1e-30)          # [B, P, P]: sum_j = 1
        un = other / onp.maximum(other.sum(-1, keepdims=True), 1)                          # uniform, normalised
        cls = lambda k: (ids[:, None, :] == k) * other                                    # [B, P, P]: j of class k
        leg = ((ids == legs) * (cls(legs).sum(-1) > 0) * (cls(backs).sum(-1) > 0))[:, :, None]   # i: a leg with both
        for name, k in (("legs", legs), ("backs", backs)):
            out.update({f"to_{name}": (wn * cls(k) * leg).sum((1, 2)), f"{name}_pairs": (cls(k) * leg).sum((1, 2)),
                        f"to_{name}_uniform": (un * cls(k) * leg).sum((1, 2))})
    return out


def own_class_share(m, uniform=False):
    """The parts' own-class share of their weight, pooled over shapes: attention_shares' dict of [..., B] arrays
    -> [...]; uniform: what uniform weights give."""
    return m["uniform" if uniform else "share"].sum(-1) / onp.maximum(m["parts"].sum(-1), 1)


def leg_share(m, uniform=False):
    """leg->leg against leg->back: of the legs' normalised weight to legs and backs, pooled over shapes, the share
    that goes to the other legs (bounded, where the ratio of the two explodes as weights to backs near 0).
    attention_shares' dict of [..., B] arrays -> [...]; uniform: what uniform weights give."""
    u = "_uniform" * uniform
    legs, backs = m[f"to_legs{u}"].sum(-1), m[f"to_backs{u}"].sum(-1)
    return legs / onp.maximum(legs + backs, 1e-30)


def shape_attention(params, shapes, config, category, seed=0, batch_size=16):
    """attention_shares of every shape (one noise sample each) at t = 1, 2, and the range of w_ij (i != j):
    -> {t: {name: [len(shapes)] array, "range": [min, max]}}; for chairs also the legs' normalised weights."""
    out, rng = {}, onp.random.default_rng(seed)
    legs = (CHAIR_IDS["leg"], CHAIR_IDS["back"]) if category == "Chair" else (None, None)
    for k in range(0, len(shapes), batch_size):
        batch = make_batch(shapes[k:k + batch_size], max_parts=config.max_parts, dtype=config.dtype)
        its = traced(params, batch, config, sample_noise(rng, config, 1, batch)[0])[1]
        valid = batch["part_valids"]
        pairs = (valid[:, :, None] * valid[:, None, :] * (1 - onp.eye(valid.shape[1]))) > 0      # [B, P, P]
        for t, it in enumerate(its[1:], 1):
            w, o = getval(it["w"]), out.setdefault(t, {"range": []})
            for key, v in attention_shares(w, batch["part_ids"], valid, *legs).items():
                o[key] = onp.concatenate([o.get(key, []), v])
            o["range"] = [min(o["range"] + [w[pairs].min()]), max(o["range"] + [w[pairs].max()])]
    return out


def relation_attention(params, shapes, config, category, seed=0, batch_size=16):
    """The paper's intuition for Eq. 3 ("the four legs of a chair could be strongly dependent on each other
    and less influenced by the position of the chair back"), measured as Eq. 2 uses the weights, pooled over
    `shapes` (shape_attention) at each t = 1, 2: the own-class share of a part's weight and the share uniform
    weights would give; for chairs leg_share and what uniform weights give; and the range of w_ij.
    -> {t: {"share", "uniform", "leg share", "leg share uniform", "range"}}, a figure that counts nothing left out."""
    figures = {"share": (own_class_share, False, "parts"), "uniform": (own_class_share, True, "parts"),
               "leg share": (leg_share, False, "legs_pairs"), "leg share uniform": (leg_share, True, "legs_pairs")}
    return {t: {**{k: float(f(s, u)) for k, (f, u, n) in figures.items() if n in s and s[n].sum()},
                "range": [float(x) for x in s["range"]]}
            for t, s in shape_attention(params, shapes, config, category, seed, batch_size).items()}


def attention_line(name, att):
    """train's line on relation_attention's figures, saying what uniform weights would give and when w_ij is flat."""
    share = lambda a: (f"own-class share {a['share']:.3f} (uniform weights {a['uniform']:.3f})" if "share" in a
                       else "own-class share: no part has partners of its own class and of another")
    per_t = [f"t = {t}: {share(a)}"
             + (f", legs' share to legs, of legs and backs, {a['leg share']:.3f} (uniform {a['leg share uniform']:.3f})"
                if "leg share" in a else "")
             for t, a in att.items()]
    flat = all(a["range"][1] - a["range"][0] < 1e-4 for a in att.values())
    return (f"Attention (Eqs. 2-3), {name}: " + "; ".join(per_t)
            + ("; every w_ij within 1e-4 of the others, so Eq. 2 is a plain mean: f_rel has collapsed (under the "
               "release's L2 weight decay; --decoupled-decay keeps it, README)" if flat else ""))


def cmd_explain(args):
    if args.ckpt:
        params, _, config = checkpoint(args, "explain walks its equations")
        who = f"trained weights from {args.ckpt}" + ", the release's reading (--recipe release)" * bool(config.release)
    else:
        config = Config.tiny()
        params = init_params(config, args.seed)
        who = f"UNTRAINED weights init_params(Config.tiny(), seed {args.seed}), pass --ckpt for trained ones"
    shape, _ = chosen_shape(args, config)
    n, c = len(shape["part_ids"]), config
    batch = make_batch([shape], max_parts=c.max_parts, dtype=c.dtype)
    zs = sample_noise(onp.random.default_rng(args.seed), c, c.mon, batch, model_of(c))
    print("\n".join([f"explain: {args.category} {shape_label(shape)}, {n} parts; {who}",
                     f"sizes: B=1 P={n} N={c.n_points} F={c.feat_dim} H={c.hidden_dim} Z={c.noise_dim} "
                     f"C={c.feat_widths[-1]} S={c.mon}; iteration t = 0..{c.n_iters - 1} takes T(t) to T(t+1), "
                     "as the paper's t"]
                    + explain_lines(params, batch, config, zs, class_names(args.category, shape["part_ids"]))))


def run_config(args, saved=None):
    """Config.tiny(), or the checkpoint's config `saved` (--resume), or the paper's Config, with the command line's
    overrides (the parser stores SWITCHES under their Config fields' names, Table 2's as variants), named if refused."""
    base = Config.tiny() if args.tiny else saved or Config()
    given = {f.name: getattr(args, f.name, None) for f in dataclasses.fields(Config)}
    changes = {k: v for k, v in given.items() if v is not None}
    variant = set(args.variants or ()) | ({args.directions} - {None, "both"})
    if variant:
        changes["variant"] = tuple(sorted(variant))
    if args.recipe:                                            # the release's: its switches and its L2 (a flag wins)
        changes = {**(RELEASE_RECIPE if args.recipe == "release" else {"release": ()}), **changes}
    try:
        config = dataclasses.replace(base, **changes)
        check_config(config)
        return config
    except ValueError as err:                                  # e.g. --noise-dim wider than hidden_dim
        flags = [FLAG_OF.get(k, "--" + k.replace("_", "-")) for k in changes if k in str(err)] or ["command line"]
        raise DataError(f"{', '.join(flags)}: {err}") from None


def load_splits(args, config, splits):
    """The splits' shapes; a split with none left is an error naming its index file."""
    shapes = [load_split(args.data_dir, args.category, s, max_parts=config.max_parts,
                         n_points=config.n_points, seed=args.seed, skip_bad=args.skip_bad) for s in splits]
    for split, loaded in zip(splits, shapes):
        expect(loaded, index_path(args.data_dir, args.category, split), "<index>", "at least one usable shape", "none")
    return shapes


def compare(params, train_shapes, test_shapes, config, seed, samples=10):
    """The trained network beside the untrained one and the mean-pose predictor."""
    name, model = model_name(config), model_of(config)
    score = lambda params, **kw: evaluate(params, test_shapes, config, samples, seed=seed, model=model, **kw)
    return [(f"{name} (trained)", score(params)), (f"{name} (untrained)", score(init_params(config, seed))),
            ("mean pose per position", score(None, predict=lambda batch: mean_pose_baseline(train_shapes, batch)))]


def size_and_time(config, shapes, seed):
    """Print the config's size and how long its training will take here: one forward + backward of the
    largest shape with one noise sample, timed, x B x N samples estimates a step. -> seconds per step."""
    params, B, model = init_params(config, seed), min(config.batch_size, len(shapes)), model_of(config)
    batch = make_batch([max(shapes, key=lambda s: len(s["part_pcs"]))], max_parts=config.max_parts, dtype=config.dtype)
    t0 = time.perf_counter()
    value_and_grad(mon_loss)(params, batch, config, sample_noise(onp.random.default_rng(seed), config, 1, batch, model),
                             model=model)
    step = (time.perf_counter() - t0) * B * config.mon
    hours = step * config.steps / 3600
    print(f"not the tiny preset: {flatten(params)[0].size:,} parameters, B {B}, P max {batch['part_valids'].size}, "
          f"N {config.n_points}, min-of-N {config.mon}, {config.steps} steps; about {step:.3g} s per step on this "
          f"machine (estimated), {f'{hours / 24:.3g} days' if hours > 48 else f'{hours:.3g} hours'} in all. "
          "--tiny is the CPU preset.", flush=True)
    return step


def run_folder(args):
    """train's default --out: runs/<category>[_tiny], then each setting given but --steps (which --resume may extend),
    by its flag and value, so that two runs differ: runs/chair_tiny_recipe-release, runs/chair_tiny_no-graph_seed-1."""
    words = [(args.category or RUN_DEFAULTS["category"]).lower()] + ["tiny"] * args.tiny
    named = {f.name for f in dataclasses.fields(Config) if f.name != "steps"} | {"variants", "directions", "recipe",
                                                                                 "order", "seed"}     # the settings
    for k, v in vars(args).items():
        if v is not None and k in named and v != RUN_DEFAULTS.get(k):             # a switch by its flag alone
            flag = FLAG_OF.get(k, "--" + k.replace("_", "-"))[2:]
            words += [x.replace("_", "-") for x in v] if k == "variants" else [
                flag if v is True or k in FLAG_OF else f"{flag}-{v}"]
    return pathlib.Path("runs", "_".join(words))


def cmd_train(args):
    out = pathlib.Path(args.out or run_folder(args))
    if out.exists() and not out.is_dir():
        raise DataError(f"--out {out}: a file, expected a folder")
    if not (args.tiny or args.resume or args.paper_size_on_sample) and pathlib.Path(args.data_dir).resolve() == (
            DATA_SAMPLE):
        raise DataError(f"--data-dir {args.data_dir}: data_sample/ is for --tiny; the paper-size network trains on "
                        "the prepared PartNet data (--data-dir /path/to/partnet_prepared, README) or, insisting, here "
                        "with --paper-size-on-sample")
    saved = None
    if args.resume:                                            # its config, and its seed, order and category where
        _, _, run, saved, _ = load_checkpoint(out / "checkpoint.npz")            # no flag gives them (start_run
        vars(args).update({k: run.get(k) or v for k, v in RUN_DEFAULTS.items() if getattr(args, k) is None})  # checks)
    config, t0 = run_config(args, saved), time.time()
    if (out / "checkpoint.npz").exists() and not (args.resume or args.overwrite):
        raise DataError(f"--out {out}: holds a run (checkpoint.npz); --resume continues it, --overwrite replaces it, "
                        "--out another folder keeps it")
    pyplot()                                                   # a missing matplotlib said now, not after training
    train_s, val_s, test_s = load_splits(args, config, ("train", "val", "test"))
    if config.batch_size > len(train_s):
        print(f"note: --batch-size {config.batch_size}, {len(train_s)} training shapes: each step takes all of them")
    seconds = 0.0 if args.tiny else size_and_time(config, train_s, args.seed)
    params, history = run_training(config, train_s, val_s, out, args.seed, args.order, args.resume,
                                   log_every=max(1, min(10, int(10 / max(seconds, 1e-3)))),
                                   save_every=args.save_every, category=args.category)
    rows = compare(params, train_s, test_s, config, args.seed)
    wall, peak = time.time() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\n{args.category} test split, {rows[0][1]['shapes']} shapes, best of 10 samples "
          f"(protocol: paper; its CA is low: a Chamfer loss cannot tell a part from the part turned "
          f"180 degrees, see the README); wall time {wall:.0f} s, peak memory {peak:.0f} MB\n")
    print(results_table(rows))
    r = evaluate(params, test_s, config, 10, RELEASE_PROTOCOL, seed=args.seed, batch_size=min(4, len(test_s)),
                 model=model_of(config))
    release = r["best"]
    print(f"\nThe trained network under the release's test protocol (mirrored contact points; {scored(r)}): "
          f"SCD {release['SCD']:.4f}  PA pooled {release['PA']:.1f}%  CA pooled {release['CA']:.1f}%")
    weights = {n: relation_attention(p, test_s, config, args.category, args.seed) for n, p in   # Eq. 3's w_ij
               (("trained", params), ("untrained", init_params(config, args.seed))) if is_paper_model(config)}
    for n, att in weights.items():
        print(attention_line(n, att))
    write_json(out / "metrics.json", {"results": dict(rows), "release_protocol": release, "relation_weights":
                                      weights, "wall_seconds": wall, "peak_mb": peak})
    title = f"{model_name(config)} after {config.steps} training steps, {args.category}"
    plot_losses(out / "loss.png", history, config, title)
    drawn = [load_shape(args.data_dir, s["shape_id"])[0] for s in test_s[:4]]
    plot_grid(out / "assembly.png", assembly_rows(params, test_s[:4], config, args.seed, drawn=drawn), args.category,
              f"{title}: test PA {rows[0][1]['best']['PA']:.1f}% over {len(test_s)} shapes (Eq. 16, each shape's "
              f"best of 10 samples)\nbelow: {len(drawn)} of them, one sample each, with its own PA")
    print(f"wrote {out}/: config.json checkpoint.npz metrics.json loss.png assembly.png")
    if warning := divergence(history, rows[0][1]["best"]["PA"]):
        print(warning, file=sys.stderr)


def divergence(history, pa):
    """A warning if the mean training loss of the last tenth of the steps is above the first tenth's, else ''."""
    losses = [row[1] for row in history["train"]]
    n = max(1, len(losses) // 10)
    first, last = onp.mean(losses[:n]), onp.mean(losses[-n:])
    return (f"warning: the loss rose (mean {first:.3g} over the first {n} steps, {last:.3g} over the "
            f"last {n}); PA {pa:.1f}%: the run diverged" if last > first else "")


def cmd_eval(args):
    params, _, config = checkpoint(args)
    (shapes,) = load_splits(args, config, (args.split,))
    r = evaluate(params, shapes, config, args.samples, PROTOCOLS[args.protocol], args.seed, args.eval_batch,
                 model=model_of(config))
    print(f"{args.category} {args.split}: protocol {args.protocol}, {scored(r)}\n")
    print(results_table([(f"best of {args.samples}", r), ("single sample", {"best": r["single"]})]))
    path = args.json or pathlib.Path(args.ckpt).with_name(f"eval_{args.category}_{args.split}_{args.protocol}.json")
    write_json(path, r)
    print(f"wrote {path}")


def scored(r):
    """How many shapes an evaluate() result scored, of how many, in batches of how many."""
    return f"{r['shapes']} of {r['of_shapes']} shapes scored in batches of {r['batch_size']}" + (
        " (drop_last, as the release)" if r["protocol"] == "release" else "")


def checkpoint(args, plain=""):
    """--ckpt's (params, Adam state, config). --category, if not given, is the one it was trained on; given, it must
    be that one unless --category-mismatch-ok. A checkpoint that does not record it (older) is not checked. With
    `plain` (why), its model must be RGL-NET, the paper's or the release's reading: no baseline or Table 2 variant."""
    params, opt, run, config, _ = load_checkpoint(args.ckpt)
    trained = run.get("category")
    args.category = args.category or trained or RUN_DEFAULTS["category"]
    if trained is None:
        print(f"note: {args.ckpt} records no category; --category {args.category} is not checked", file=sys.stderr)
    expect(trained in (None, args.category) or args.category_mismatch_ok, args.ckpt, "run",
           f"a model of --category {args.category} (--category-mismatch-ok: use it anyway)", f"one of {trained}")
    expect(not plain or config.model == "rgl" and not config.variant, args.ckpt, "config",
           f"RGL-NET, the paper's or the release's reading ({plain})", f"model {config.model}, a variant")
    return params, opt, config


def chosen_shape(args, config):
    """--shape (default: the first test shape) of --category in --data-dir, checked against config; ->
    (shape with config.n_points points per part, subsampled as in training, shape with all points), as load_split's."""
    ids = {s: list(read_npy(index_path(args.data_dir, args.category, s))) for s in ("train", "val", "test")}
    sid = int(ids["test"][0]) if args.shape is None else args.shape          # default: the first test shape
    split, every = [s for s, v in ids.items() if sid in v], onp.concatenate(list(ids.values()))
    expect(split, "--shape", "shape id", f"one of the {len(every)} {args.category} shape ids in {args.data_dir} "
           f"({every.min()} to {every.max()})", sid)
    shape = dict(load_shape(args.data_dir, sid)[0], index=(ids[split[0]].index(sid), len(ids[split[0]]), []),
                 split=split[0])
    n = len(shape["part_ids"])
    expect(n <= config.max_parts, f"--shape {sid}", "part_pcs", f"at most max_parts = {config.max_parts} parts", n)
    pcs = subsample_points(shape["part_pcs"], config.n_points, args.seed + sid, f"--shape {sid}")   # as in training
    return dict(shape, part_pcs=pcs), shape


def cmd_plot(args):
    params, opt, config = checkpoint(args, "--weights walks its equations" * args.weights)
    out = pathlib.Path(args.out or pathlib.Path(args.ckpt).with_name(f"{'weights' if args.weights else 'progress'}_"
                                                                     f"{args.shape}.png"))
    formats = set(pyplot().matplotlib.backend_bases.FigureCanvasBase.get_supported_filetypes()) - {"pgf"}  # LaTeX
    if out.suffix[1:].lower() not in formats:                 # savefig writes the format the suffix names
        raise DataError(f"--out {out}: expected a suffix among .{', .'.join(sorted(formats))}, found {out.suffix!r}")
    shape, drawn = chosen_shape(args, config)
    if args.weights:
        plot_weights(out, params, shape, config, args.category, args.seed)
    else:
        plot_grid(out, assembly_rows(params, [shape], config, args.seed, True, [drawn]), args.category,
                  f"{model_name(config)} after {opt['step']} training steps, {args.category}: one noise sample")
    print(f"wrote {out}: {args.category} {shape_label(shape)}")


def cmd_make_data(args):
    t0 = time.time()
    write_dataset(args.out, args.seed, args.counts)
    config = Config.tiny(n_points=1000)
    for cat in (args.counts or DEFAULT_COUNTS):
        splits = {s: load_split(args.out, cat, s) for s in ("train", "val", "test")}
        n = [len(s["part_pcs"]) for v in splits.values() for s in v]
        pa = evaluate(None, splits["test"], config, predict=lambda b: mean_pose_baseline(splits["train"], b))
        print(f"{cat}: parts per shape min {min(n)} median {onp.median(n):g} max {max(n)}; "
              f"mean-pose predictor on test: PA {pa['single']['PA']:.1f}% (Eq. 16, per shape)")
    size = sum(f.stat().st_size for f in pathlib.Path(args.out).rglob("*") if f.is_file())
    print(f"wrote {args.out}: {size / 2 ** 20:.1f} MB in {time.time() - t0:.0f} s")


def cmd_import(args):
    """--pth, RGL-NET's network as released and trained (train.py's {"epoch", "state_dict", "acc"}, or a state_dict),
    or B-DGL's (net_network.pth, a state_dict; authors_config tells them apart), as an ordinary rgl_min run in --out:
    checkpoint.npz at step 0, its run record naming the file (and sha256) and the network."""
    obj, out = read_torch(args.pth), pathlib.Path(args.out)
    state = obj.get("state_dict", obj) if isinstance(obj, dict) else obj
    expect(isinstance(state, dict) and all(isinstance(v, onp.ndarray) for v in state.values()), args.pth,
           "state_dict", "a state_dict (names -> tensors)", type(state).__name__)
    config = authors_config(state, args.pth, args.noise_dim)
    expect(args.overwrite or not (out / "checkpoint.npz").exists(), out, "checkpoint.npz",
           "no run there (--overwrite replaces it)", "a run")
    flat, dgl = flatten(from_authors(state, config, args.pth))[0], config.model == "dgl"
    run = {"seed": 0, "order": "stored", "category": args.category, "imported": {
        "file": str(args.pth), "sha256": hashlib.sha256(pathlib.Path(args.pth).read_bytes()).hexdigest(),
        "network": NETWORKS[config.model],
        "skipped": [] if dgl else sorted({k.split(".")[0] for k in state if k.startswith(UNUSED)}),
        **({k: str(v)[:80] for k, v in obj.items() if k != "state_dict"} if state is not obj else {})}}
    ckpt, _, _, opt, history = start_run(out, config, run, resume=False)       # writes config.json
    save_checkpoint(ckpt, flat, opt, run, config, history)
    print(f"wrote {ckpt}: {('RGL-NET', 'B-DGL')[dgl]} as released ({('--recipe release', 'model dgl')[dgl]}), each "
          f"BatchNorm folded; eval --ckpt {ckpt} --protocol release scores it as the authors' test code")


def cmd_export(args):
    """--shape's parts as an ASCII PLY, coloured per part as the figures' C0-C9, placed by the ground truth poses
    or by --ckpt's prediction (T(3) of one noise sample, from the points it was trained with, as plot draws it);
    or, --torch, --ckpt's network as model_Ours.py's or (model dgl) model_dynamic.py's state_dict (to_authors), a
    .pth its Network takes."""
    if args.torch:
        expect(args.ckpt, "--torch", "--ckpt", "the checkpoint to write for model_Ours.py", "none")
        params, _, config = checkpoint(args)
        dgl = config.model == "dgl"                                 # model_dynamic.py's noise: 16, hard-coded
        sizes = [k for k in ("pointnet_widths", "feat_dim", "edge_widths", "feat_widths", "rel_widths", "pose_width",
                             "max_parts") + (("part_noise_dim",) if dgl else ("hidden_dim", "n_iters"))
                 if getattr(config, k) != getattr(Config(), k)]
        ours = (dgl or config.model == "rgl" and set(config.release) == set(RELEASE_SWITCHES)) and not config.variant
        expect(ours and not sizes, args.ckpt, "config", "RGL-NET --recipe release or B-DGL at the paper's sizes "
               "(model_Ours.py's, model_dynamic.py's)", f"{model_name(config)}{', sizes ' * bool(sizes)}"
               + ", ".join(sizes))
        out = pathlib.Path(args.out or pathlib.Path(args.ckpt).with_name("network.pth"))
        write_torch(out, to_authors(params, config))
        return print(f"wrote {out}: the state_dict of {NETWORKS[config.model]} (Network.load_state_dict(..."
                     f"{', strict=False' * (not dgl)}))")
    if args.shape is None:
        raise DataError("export: --shape is needed (or --torch with --ckpt)")
    params, config = None, Config.tiny()                      # the ground truth: config only checks the shape
    if args.ckpt:
        params, _, config = checkpoint(args)
    shape, drawn = chosen_shape(args, config)
    panels = assembly_rows(params, [shape], config, args.seed, drawn=[drawn])[0] if args.ckpt else None
    parts = panels[1][1] if args.ckpt else transform(drawn["part_poses"], drawn["part_pcs"])   # [P, N, 3]
    colours = [[round(255 * c) for c in pyplot().matplotlib.colors.to_rgb(f"C{k}")] for k in range(10)]
    rows = [f"{x:.6f} {y:.6f} {z:.6f} {r} {g} {b}" for k, pts in enumerate(parts)
            for r, g, b in [colours[k % 10]] for x, y, z in pts]
    header = (["ply", "format ascii 1.0", f"element vertex {len(rows)}"] + [f"property float {a}" for a in "xyz"]
              + [f"property uchar {c}" for c in ("red", "green", "blue")] + ["end_header"])
    out = pathlib.Path(args.out or (pathlib.Path(args.ckpt).with_name(f"prediction_{args.shape}.ply") if args.ckpt
                                    else f"runs/shape_{args.shape}.ply"))
    if not args.out:
        out.parent.mkdir(exist_ok=True)                        # runs/ (or the checkpoint's folder); an --out's: refused
    atomic_write(out, lambda f: f.write("\n".join(header + rows + [""]).encode()))
    print(f"wrote {out}: {args.category} {shape_label(shape)}, {len(parts)} parts placed by "
          f"{'the prediction of ' + args.ckpt if args.ckpt else 'the truth'}")


def cmd_bench(args):
    if args.spread:
        return print(f"wrote {run_spread(args.spread_out, args.seeds, args.workers)} and spread.png beside it")
    rows = time_to_accuracy(Config.tiny(), "runs", {"Chair": 430}) if args.time_to_accuracy else run_bench(args.repeats)
    print(json.dumps(rows) if args.time_to_accuracy else bench_table(rows))
    if args.json:
        write_json(args.json, dict(rows))


def cmd_experiments(args):
    only = args.only.split(",") if args.only else EXPERIMENTS if args.full else list(HEADLINE)
    if unknown := [e for e in only if e not in EXPERIMENTS]:
        raise DataError(f"--only: unknown experiment(s) {unknown}; choose from {', '.join(EXPERIMENTS)}")
    try:
        path = run_experiments(only, tuple(range(args.seeds)), args.steps, args.out, args.data_dir, args.workers,
                               again=tuple(range(args.seeds, 2 * args.seeds)) if args.replicate else (),
                               rows=None if args.only or args.full else HEADLINE, shard=args.shard,
                               train=not args.report)
    except KeyboardInterrupt:                                  # (main's line speaks of train)
        print("interrupted: the finished cells are kept, a cell being trained keeps its checkpoint; run the same "
              "command again to go on", file=sys.stderr)
        raise SystemExit(130) from None
    print(f"wrote {path} and GRIDS.md beside it" if path else "--report writes REPORT.md once every shard has ended")


def shard_of(text):
    """The argparse type of --shard: "K/N" -> (K, N), 0 <= K < N."""
    k, _, n = text.partition("/")
    if not (k.isdigit() and n.isdigit() and int(k) < int(n)):
        raise argparse.ArgumentTypeError(f"expected K/N, the K-th of N slices (0 <= K < N), found {text!r}")
    return int(k), int(n)


def at_least(low, kind=int):
    """An argparse type: an integer (kind float: a finite number) >= low, else argparse's error naming the flag."""
    def number(text):
        with contextlib.suppress(ValueError):
            if math.isfinite(value := kind(text)) and value >= low:
                return value
        raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'} >= {low}, "
                                         f"found {text!r}")
    return number


def category_counts(text):
    """The argparse type of --counts: "Chair=64,Table=20" -> {"Chair": 64, "Table": 20}."""
    pairs = [c.partition("=") for c in text.split(",")]
    if not all(k in MAKERS and n.isdigit() and int(n) >= 3 for k, _, n in pairs):
        raise argparse.ArgumentTypeError(f"expected Category=count,... (categories {', '.join(MAKERS)}, "
                                         f"counts >= 3 for a train, val and test shape), found {text!r}")
    return {k: int(n) for k, _, n in pairs}


SWITCHES = {  # train's flags that set a Config field to a value: flag -> (field, value, help)
    "--decoupled-decay": ("decoupled_decay", True, "weight decay as AdamW's, outside Adam (default: L2)"),
    "--no-trans-loss": ("w_trans", 0.0, "Table 3: without the translation loss L_t"),
    "--no-rot-loss": ("w_rot", 0.0, "Table 3: without the rotation loss L_r"),
    "--no-shape-loss": ("w_shape", 0.0, "Table 3: without the shape loss L_s")}
FLAG_OF = {"release": "--recipe", "variant": "--directions or a Table 2 flag",  # Config field -> the train flag,
           **{field: flag for flag, (field, _, _) in SWITCHES.items() if field.startswith("w_")}}  # not --<field>
RENAMED = {"--no-lt": "--no-trans-loss", "--no-lr": "--no-rot-loss", "--no-ls": "--no-shape-loss"}   # old -> new


def parser():
    p = argparse.ArgumentParser(prog="rgl_min.py", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    data = argparse.ArgumentParser(add_help=False)
    data.add_argument("--data-dir", default=str(DATA_SAMPLE), help="prepared PartNet layout (default: data_sample/)")
    data.add_argument("--category", help="Chair, Table, Lamp ... (default: a checkpoint's, or Chair)")
    data.add_argument("--seed", type=at_least(0), help="seed of weights, batches, noise, point subsampling (default 0)")
    data.add_argument("--skip-bad", action="store_true", help="report bad shapes and go on instead of stopping")
    t = sub.add_parser("train", parents=[data], help="train RGL-NET, then evaluate on the test split")
    t.add_argument("--tiny", action="store_true", help="the small CPU preset Config.tiny()")
    t.add_argument("--steps", type=at_least(1), help="training steps (tiny default %d)" % Config.tiny().steps)
    t.add_argument("--batch-size", type=at_least(1), help="shapes per step")
    t.add_argument("--noise-dim", type=at_least(0), help="width Z of the noise in h_1 = [z; 0] (Eq. 4); 0 = no noise")
    t.add_argument("--weight-decay", type=at_least(0, float), help="weight decay (default 1e-5, as released; 0 = none)")
    t.add_argument("--lr", type=at_least(0, float), help="learning rate (default 1e-3, as released; tiny 6e-3)")
    t.add_argument("--lr-decay", type=at_least(0, float), help="the learning rate's factor every --decay-every "
                   "steps (the release's lr_decay_by; default 0.9, tiny 0.5)")
    t.add_argument("--decay-every", type=at_least(1), help="release: lr_decay_every (default 5000, tiny 200)")
    t.add_argument("--mon", type=at_least(1), help="N noise samples of the min-of-N loss (Eq. 11); 1 = no MoN")
    t.add_argument("--order", choices=ORDERS, help="part order the GRU walks (default stored)")
    t.add_argument("--model", choices=("rgl", "dgl", "global", "lstm"), help="RGL-NET or a Table 1 baseline")
    t.add_argument("--directions", choices=("both", "forward", "backward"),
                   help="Table 2: bidirectional GRU, or top-to-bottom / bottom-to-top only")
    for switch in ("hidden_from_previous", "noise_in_decoder", "no_graph", "sequential_first", "no_attention"):
        t.add_argument("--" + switch.replace("_", "-"), dest="variants", action="append_const", const=switch,
                       help=("Table 2: " if switch != "no_attention" else "") + VARIANTS[switch])
    for flag, (field, value, text) in SWITCHES.items():
        t.add_argument(flag, dest=field, action="store_const", const=value, help=text)   # a Config field's value
    t.add_argument("--recipe", choices=("paper", "release"),
                   help="paper: the paper's reading; release: the RGL-NET release's, switch by switch (README)")
    t.add_argument("--out", help="run folder (default runs/<category>[_tiny], then the other flags given but "
                   "--steps: runs/chair_tiny_recipe-release)")
    t.add_argument("--paper-size-on-sample", action="store_true", help="train the paper-size network (no --tiny) "
                   "on data_sample/ anyway (else refused: data_sample/ is for --tiny)")
    again = t.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.npz, with its settings")
    again.add_argument("--overwrite", action="store_true", help="replace the run in <out> (else refused)")
    t.add_argument("--save-every", type=at_least(1), help="checkpoint every N steps (default a tenth of the run)")
    e = sub.add_parser("eval", parents=[data], help="SCD / PA / CA of a checkpoint")
    e.add_argument("--ckpt", required=True, help="runs/<name>/checkpoint.npz")
    e.add_argument("--split", default="test", help="train, val or test")
    e.add_argument("--samples", type=at_least(1), default=10, help="noise samples per shape (best of them is kept)")
    e.add_argument("--protocol", default="paper", choices=("paper", "release"),
                   help="paper: the equations; release: the B-DGL/RGL-NET test code's quirks")
    e.add_argument("--eval-batch", type=at_least(1), help="shapes per batch (default 16; release: 4 with drop_last)")
    e.add_argument("--json", help="where to write the results (default beside the checkpoint)")
    g = sub.add_parser("plot", parents=[data], help="one shape's assembly from T(0) to T(3) (or its w_ij), as a PNG")
    g.add_argument("--ckpt", required=True)
    g.add_argument("--shape", type=int, required=True, help="shape id")
    g.add_argument("--weights", action="store_true", help="the relation weights w_ij (Eq. 3) as heat maps")
    g.add_argument("--out", help="PNG path (default beside the checkpoint)")
    w = sub.add_parser("explain", parents=[data], help="one shape through Eqs. 1-18, printed in the paper's order")
    w.add_argument("--ckpt", help="a checkpoint (default: untrained Config.tiny() weights)")
    w.add_argument("--shape", type=int, help="shape id (default: the first test shape)")
    m = sub.add_parser("make-data", help="write the synthetic PartNet-style data set")
    m.add_argument("--out", default="runs/data", help="where to write it (default runs/data)")
    m.add_argument("--seed", type=at_least(0), default=0)
    m.add_argument("--counts", type=category_counts, help="shapes per category, e.g. Chair=64,Table=20,Lamp=20")
    r = sub.add_parser("experiments", help="the paper's tables and figures in miniature -> REPORT.md")
    r.add_argument("--tiny", action="store_true", help="Config.tiny() runs (the only size offered)")
    what = r.add_mutually_exclusive_group()
    what.add_argument("--only", help=f"comma-separated subset of {','.join(EXPERIMENTS)} (default: Table 1 on "
                      "chairs without the baselines as released, Table 3, and complete against without attention)")
    what.add_argument("--full", action="store_true", help="every table and section")
    r.add_argument("--seeds", type=at_least(1), default=SEEDS, help="seeds per setting (the unit of the intervals)")
    r.add_argument("--steps", type=at_least(1), default=STEPS, help="training steps per run, equal for every setting "
                   "(default: where RGL-NET's smoothed val PA comes within 2 points of its plateau, README)")
    r.add_argument("--shard", type=shard_of, default=(0, 1), help="K/N: train only the K-th of N fixed slices of the "
                   "cells (a job array or N machines sharing --out; a cell is trained by one process only)")
    r.add_argument("--report", action="store_true", help="train nothing: write REPORT.md and the figures from the "
                   "finished cells, naming the ones missing")
    r.add_argument("--replicate", action="store_true", help="also train seeds N..2N-1 (N = --seeds) and report how "
                   "far their verdicts agree with those of seeds 0..N-1")
    r.add_argument("--workers", type=at_least(1), default=2, help="training processes at once")
    r.add_argument("--data-dir", help="prepared data to use (default: generate %s shapes under --out, once)"
                   % ",".join(f"{c}={n}" for c, n in EXPERIMENT_COUNTS.items()))
    r.add_argument("--out", default="runs/experiments")
    bp = sub.add_parser("bench", help="time the Chamfer distance and training steps on this machine")
    bp.add_argument("--json", help="also write the table as JSON")
    bp.add_argument("--repeats", type=at_least(1), default=3, help="runs per figure (median, min and max are shown)")
    bp.add_argument("--time-to-accuracy", action="store_true", help="instead: seconds of train --tiny until val PA "
                    "reaches 85 %% on make-data's 430 chairs (made once in runs/), then test PA and CA")
    bp.add_argument("--spread", action="store_true", help="instead: train --tiny over --seeds seeds per weight-decay "
                    "recipe, and the spread of each source of randomness alone -> --spread-out/SPREAD.md")
    bp.add_argument("--seeds", type=at_least(2), default=10, help="--spread: seeds per recipe and per source")
    bp.add_argument("--workers", type=at_least(1), default=2, help="--spread: runs at once")
    bp.add_argument("--spread-out", default="runs/spread", help="--spread: its folder (a rerun goes on)")
    x = sub.add_parser("export", parents=[data], help="one shape's parts assembled, as a coloured PLY point cloud")
    x.add_argument("--ckpt", help="assembled by this checkpoint's prediction (default: by the ground truth)")
    x.add_argument("--shape", type=int, help="shape id")
    x.add_argument("--out", help="PLY path (default runs/shape_<id>.ply, with --ckpt beside it: prediction_<id>.ply)")
    x.add_argument("--torch", action="store_true", help="instead: --ckpt's network as model_Ours.py's state_dict (or "
                   "B-DGL's model_dynamic.py's), a .pth (default --out: network.pth beside the checkpoint)")
    i = sub.add_parser("import", help="RGL-NET's or B-DGL's trained network as released (a torch checkpoint) as an "
                       "rgl_min run")
    i.add_argument("--pth", required=True, help="model_Ours.py's weights: best_acc.pth, <epoch>_net_network.pth; or "
                   "B-DGL's (model_dynamic.py's): net_network.pth")
    i.add_argument("--noise-dim", type=at_least(0), help="RGL-NET's noise width (its run's name: -noise-<Z>-); "
                   "B-DGL's is read from its weights")
    i.add_argument("--category", required=True, help="the category it was trained on (Chair, Table, Lamp ...)")
    i.add_argument("--out", required=True, help="the run directory to write")
    i.add_argument("--overwrite", action="store_true", help="replace the run in --out (else refused)")
    for q in (e, g, w, x):
        q.add_argument("--category-mismatch-ok", action="store_true", help="use the checkpoint on another category")
    return p


RUN_DEFAULTS = {"seed": 0, "order": "stored", "category": "Chair"}   # or the checkpoint's (--resume; --ckpt: category)


def main(argv=None):
    p, argv = parser(), sys.argv[1:] if argv is None else argv
    if old := next((a for a in argv if a in RENAMED), None):
        p.error(f"{old} is now {RENAMED[old]} ({SWITCHES[RENAMED[old]][2]})")
    args = p.parse_args(argv)
    later = RUN_DEFAULTS if getattr(args, "resume", False) else ["category"] * bool(getattr(args, "ckpt", None))
    vars(args).update({k: v for k, v in RUN_DEFAULTS.items() if getattr(args, k, v) is None and k not in later})
    run = globals()["cmd_" + args.command.replace("-", "_")]     # cmd_train, cmd_eval ...
    try:
        with on_stop_signals(signal.default_int_handler):      # SIGTERM is Ctrl-C
            if STOPPED:                                        # one came while the modules loaded
                raise KeyboardInterrupt
            run(args)
        return 0
    except (DataError, FloatingPointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:                                     # a folder that cannot be made ...
        print(f"error: {err.filename}: {err.strerror}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as err:                         # matplotlib: imported when a figure is made
        print(MISSING.format(err.name), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        again = "run the same command again to go on" if args.command in ("experiments", "bench") else (
            "train --resume continues a run")
        print(f"interrupted: no file is left half-written; {again}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
