"""Tests for rgl_min. Run: python -m pytest -q

The paper first, in its order: config and poses, the §3.1 PointNet, then one group per equation as
the paper prints them (EQUATIONS below: Eq. 1 to Eq. 18), with §4.2's matching and training step and
§4.3's SCD where the paper describes them. Each equation's group opens with one case worked by hand,
numbers small enough to check on paper and the arithmetic in a comment (which form a number follows
where the code and the paper differ); then the function against a plain version (a loop over parts or
points, reference_forward below, scipy), a property (symmetry, padding changes nothing) and a gradient
check. A last group checks that the README and the docstrings number the equations as the paper does.

Then what is not in the paper, each section titled by its subject: data (files, validation, part
orders, batches), training and checkpoints, the command line, nothing crashes or is lost, the
baselines and Table 2 variants, the release reading, the experiments, speed-ups and the bench, explain
and the relation weights."""
import copy
import dataclasses
import inspect
import json
import io
import pathlib
import pickle
import re
import shlex
import zipfile

import rgl_min as R      # first: it sets one BLAS thread before numpy loads (unless the environment sets one)

import numpy as onp
import pytest
from autograd.test_util import check_grads
from scipy.spatial.transform import Rotation

HERE = pathlib.Path(__file__).parent
MICRO = R.Config.tiny(n_points=16, pointnet_widths=(8,), feat_dim=6, hidden_dim=7,
                      edge_widths=(5,), feat_widths=(5, 4), rel_widths=(3,), pose_width=6,
                      noise_dim=3, max_parts=5, dtype="float64")

# The equations as the compiled paper numbers them, transcribed once from the paper (align
# environments number every line). number -> (what it is, a regex that a docstring or a
# README row naming that number must contain).
EQUATIONS = {
    1: ("e_ij = f_edge([v_i; v_j])", r"f_edge|e_ij|edge"),
    2: ("m_i = sum_j w_ij e_ij / sum_j w_ij, the attention-weighted message", r"m_i|message"),
    3: ("w_ij = f_rel(f_feat(T_i), f_feat(T_j)); w(0) = 1 at the first iteration",
        r"w_ij|f_rel|f_feat|relation|pose feature"),
    4: ("h_1 = g_N = [z; 0]", r"\[z; 0\]|h_1|initial hidden"),
    5: ("forward update h_{i+1} = f_hidden(r_i, h_i)", r"forward|h_\{?i ?\+ ?1"),
    6: ("backward update g_{i-1} = f_hidden(r_i, g_i)", r"backward|g_\{?i ?- ?1"),
    7: ("a_i = f_out(r_i, h_i)", r"a_i|forward"),
    8: ("b_i = f_out(r_i, g_i)", r"b_i|backward"),
    9: ("v(t+1) = f_concat(a_i, b_i)", r"f_concat"),
    10: ("T(t+1) = f_pose(v(t+1), v(0), T(t))", r"f_pose|pose decoder"),
    11: ("L_mon, the minimum of the loss over N noise samples", r"\bmin\b|min-of-N|MoN|minimum|L_mon"),
    12: ("L_t, the translation loss", r"L_t\b|translation loss|translation error"),
    13: ("L_r, the rotation loss", r"L_r\b|rotation loss"),
    14: ("d_c, the Chamfer distance", r"Chamfer|d_c"),
    15: ("L_s, the shape loss", r"L_s\b|shape loss"),
    16: ("PA, part accuracy", r"part accuracy|\bPA\b"),
    17: ("CA, connectivity accuracy", r"connectivity|\bCA\b"),
    18: ("V_E, max minus min of the loss over E samples", r"V_E|variab"),
}


def rev_check(f, *args):
    """check_grads in reverse mode, first order, against every argument."""
    onp.random.seed(0)          # check_grads draws its random directions from numpy's global rng
    check_grads(f, modes=["rev"], order=1, argnum=tuple(range(len(args))))(*args)


def random_quat(rng, shape=()):
    return R.quat_normalize(rng.normal(size=shape + (4,)))


NET_KEYS = ("part_pcs", "part_valids", "instance_onehot", "geo_part_ids")


def random_batch(rng, config, n_parts, P=None):
    """A hand-built batch: shape b has n_parts[b] valid parts, then padding up to P (noise
    points, geo id -1, zero one-hot, identity pose). Parts 1 and 2 (when valid) are
    equivalent: the same points and geo id, instance labels 0 and 1."""
    P = P or max(n_parts)
    B, N = len(n_parts), config.n_points
    valid = (onp.arange(P)[None, :] < onp.array(n_parts)[:, None]).astype(float)   # [B, P]
    geo = onp.where(valid > 0, [0, 1] + list(range(1, P - 1)), -1)[:, :P]
    instance = onp.array([0, 0, 1] + [0] * P)[:P]
    pcs = 0.3 * rng.normal(size=(B, P, N, 3))
    pcs[:, 2 % P] = pcs[:, 1 % P]
    poses = onp.concatenate([0.3 * rng.normal(size=(B, P, 3)), random_quat(rng, (B, P))], -1)
    poses = onp.where(valid[..., None] > 0, poses, R.identity_pose((B, P)))
    return {"part_pcs": pcs, "part_valids": valid, "geo_part_ids": geo,
            "instance_onehot": onp.eye(config.max_parts)[instance] * valid[..., None],
            "part_poses": poses, "contact_points": onp.zeros((B, P, P, 4)),
            "groups": [(b, onp.array([1, 2])) for b in range(B) if n_parts[b] >= 3]}


def part_of(batch, rows, parts):
    """The network inputs of shapes `rows`, parts `parts` (a sub-batch)."""
    return {k: batch[k][rows][:, parts] for k in NET_KEYS}


# -- The paper's operations written plainly, one vector at a time, for the reference tests
def sig(a):
    return 1 / (1 + onp.exp(-a))


def relu(a):
    return onp.maximum(a, 0)


def dense(p, x):
    return x @ p["W"] + p["b"]


def layers(ps, x, last_relu=True):
    for k, p in enumerate(ps):
        x = dense(p, x)
        x = relu(x) if last_relu or k < len(ps) - 1 else x
    return x


def gru(p, x, h):
    """PyTorch's nn.GRU step on vectors, gate rows r, z, n (f_hidden = f_out of Eqs. 5-8)."""
    Wi, Wh, bi, bh = [onp.split(p[k], 3) for k in ("W_ih", "W_hh", "b_ih", "b_hh")]
    r = sig(Wi[0] @ x + bi[0] + Wh[0] @ h + bh[0])
    z = sig(Wi[1] @ x + bi[1] + Wh[1] @ h + bh[1])
    n = onp.tanh(Wi[2] @ x + bi[2] + r * (Wh[2] @ h + bh[2]))
    return (1 - z) * n + z * h


def f_pose(p, x):
    """Eq. 10's f_pose: hidden = relu(linear), translation = tanh(linear), quaternion =
    linear + (1, 0, 0, 0), normalised."""
    hidden = relu(dense(p["hidden"], x))
    q = dense(p["quat"], hidden) + [1, 0, 0, 0]
    return onp.concatenate([onp.tanh(dense(p["trans"], hidden)), q / onp.linalg.norm(q)])


def pointnet_part(net, points):
    """v_i(0) of one part: per-point MLP, max over the points, linear, ReLU. [N, 3] -> [F]."""
    return relu(dense(net[-1], layers(net[:-1], points).max(axis=0)))


def reference_forward(params, batch, config, z):
    """RGL-NET's Eqs. 1-10 as written, a shape at a time, loops over i and j: for each
    shape, the list over iterations of its valid parts' poses [n, 7]."""
    out = []
    for s, pcs in enumerate(batch["part_pcs"]):
        n = int(batch["part_valids"][s].sum())                   # valid parts come first
        parts = range(n)
        v0 = [pointnet_part(params["pointnet"], pcs[i]) for i in parts]
        h1 = onp.concatenate([z[s], onp.zeros(config.hidden_dim - len(z[s]))])    # Eq. 4
        v, T, poses = v0, [onp.array([0, 0, 0, 1, 0, 0, 0.])] * n, []            # T(0) = identity
        for t in range(config.n_iters):
            it = params["iters"][t]
            e = [[layers(it["f_edge"], onp.concatenate([v[i], v[j]])) for j in parts] for i in parts]  # Eq. 1
            if t == 0:
                w = [[1.0] * n for i in parts]                                    # w(0) = 1
            else:                                                                 # Eq. 3
                f = [layers(it["f_feat"], T[i]) for i in parts]
                w = [[sig(layers(it["f_rel"], onp.concatenate([f[i], f[j]]), last_relu=False)[0])
                      for j in parts] for i in parts]
            m = [sum(w[i][j] * e[i][j] for j in parts) / (sum(w[i]) + 1e-6) for i in parts]   # Eq. 2
            r = [onp.concatenate([v[i], m[i]]) for i in parts]
            a, b, h, g = [None] * n, [None] * n, h1, h1
            for i in parts:                                                       # Eqs. 5, 7
                h = gru(it["gru_fwd"], r[i], h)
                a[i] = h
            for i in reversed(parts):                                             # Eqs. 6, 8
                g = gru(it["gru_bwd"], r[i], g)
                b[i] = g
            v = [dense(it["f_concat"], onp.concatenate([a[i], b[i]])) for i in parts]            # Eq. 9
            T = [f_pose(it["f_pose"], onp.concatenate([v[i], v0[i], T[i], batch["instance_onehot"][s, i]]))
                 for i in parts]                                                  # Eq. 10
            poses.append(onp.stack(T))
        out.append(poses)
    return out


def differs(a, b, by=1e-6):
    return onp.max(onp.abs(onp.asarray(a) - onp.asarray(b))) > by


# ---------------------------------------------------------------- Part 1: config and parameters
def test_config_rejects_noise_wider_than_the_hidden_state():
    with pytest.raises(ValueError, match="noise_dim 128 must be between 0 and hidden_dim 64"):
        R.Config.tiny(noise_dim=128)
    with pytest.raises(ValueError, match="variants of RGL-NET, not of model 'dgl'"):
        R.model_of(R.Config.tiny(model="dgl", variant=("no_graph",)))
    for bad, what in ((dict(model="rnn"), "model 'rnn' is not one of"), (dict(variant=("sideways",)), "variant "
                      "switches \\['sideways'\\]"), (dict(release=("fast",)), "release switches \\['fast'\\]")):
        with pytest.raises(ValueError, match=what):
            R.init_params(R.Config.tiny(**bad))


def test_params_are_one_nested_dict_of_float_arrays():
    params = R.init_params(R.Config.tiny(), 0)
    assert len(params["iters"]) == 3 and "f_rel" not in params["iters"][0]
    leaves = []
    walk = lambda t: [walk(v) for v in (t.values() if isinstance(t, dict) else t)] \
        if isinstance(t, (dict, list)) else leaves.append(t)
    walk(params)
    assert leaves and all(isinstance(a, onp.ndarray) and a.dtype == onp.float32 for a in leaves)


# ---------------------------------------------------------------- Part 1: quaternions and poses
def test_quat_matches_scipy_rotation():
    rng = onp.random.default_rng(0)
    q, p = random_quat(rng, (5,)), rng.normal(size=(5, 7, 3))
    scipy_R = Rotation.from_quat(q[:, [1, 2, 3, 0]])               # scipy is scalar-last
    onp.testing.assert_allclose(R.quat_to_matrix(q), scipy_R.as_matrix(), atol=1e-12)
    want = onp.stack([scipy_R[k].apply(p[k]) for k in range(5)])
    onp.testing.assert_allclose(R.quat_rotate(q, p), want, atol=1e-12)


def test_quat_sign_length_and_composition():
    rng = onp.random.default_rng(1)
    q, r, p = random_quat(rng, (4,)), random_quat(rng, (4,)), rng.normal(size=(4, 9, 3))
    onp.testing.assert_allclose(R.quat_rotate(-q, p), R.quat_rotate(q, p), atol=1e-12)
    onp.testing.assert_allclose(onp.linalg.norm(R.quat_rotate(q, p), axis=-1),
                                onp.linalg.norm(p, axis=-1), atol=1e-12)
    onp.testing.assert_allclose(R.quat_to_matrix(R.quat_mul(q, r)),
                                R.quat_to_matrix(q) @ R.quat_to_matrix(r), atol=1e-12)


def test_quat_mul_by_hand_and_against_scipy():
    # i j = k: (0, 1, 0, 0) (0, 0, 1, 0) = (0, 0, 0, 1), and j i = -k (the product does not commute)
    i, j = onp.array([0.0, 1, 0, 0]), onp.array([0.0, 0, 1, 0])
    onp.testing.assert_array_equal(R.quat_mul(i, j), [0, 0, 0, 1])
    onp.testing.assert_array_equal(R.quat_mul(j, i), [0, 0, 0, -1])
    # two quarter turns about z make a half turn: (c, 0, 0, s)^2 = (c^2 - s^2, 0, 0, 2 c s) = (0, 0, 0, 1)
    quarter = onp.array([onp.cos(onp.pi / 4), 0, 0, onp.sin(onp.pi / 4)])
    onp.testing.assert_allclose(R.quat_mul(quarter, quarter), [0, 0, 0, 1], atol=1e-15)
    rng = onp.random.default_rng(4)
    q, r = random_quat(rng, (6,)), random_quat(rng, (6,))
    scipy = lambda q: Rotation.from_quat(q[..., [1, 2, 3, 0]])          # scalar-last
    want = (scipy(q) * scipy(r)).as_quat()[:, [3, 0, 1, 2]]             # first r, then q
    got = R.quat_mul(q, r)
    onp.testing.assert_allclose(got * onp.sign(got[:, :1]), want * onp.sign(want[:, :1]), atol=1e-12)
    rev_check(R.quat_mul, q, r)


def test_compose_poses_is_one_pose_after_the_other():
    rng = onp.random.default_rng(5)
    pose = lambda: onp.concatenate([rng.normal(size=(3, 3)), random_quat(rng, (3,))], -1)
    a, b, p = pose(), pose(), rng.normal(size=(3, 5, 3))
    onp.testing.assert_allclose(R.transform(R.compose_poses(a, b), p), R.transform(a, R.transform(b, p)), atol=1e-12)
    ra, rb = (Rotation.from_quat(x[:, [4, 5, 6, 3]]) for x in (a, b))    # the same with scipy's Rotation
    for k in range(3):
        want = ra[k].apply(rb[k].apply(p[k]) + b[k, :3]) + a[k, :3]
        onp.testing.assert_allclose(R.transform(R.compose_poses(a, b)[k], p[k]), want, atol=1e-12)
    onp.testing.assert_allclose(R.compose_poses(R.identity_pose((3,)), b), b, atol=1e-15)
    rev_check(R.compose_poses, a, b)


def test_transform_and_identity_pose():
    rng = onp.random.default_rng(2)
    p = rng.normal(size=(2, 3, 5, 3))
    onp.testing.assert_allclose(R.transform(R.identity_pose((2, 3)), p), p)
    pose = onp.concatenate([rng.normal(size=(2, 3, 3)), random_quat(rng, (2, 3))], -1)
    want = onp.einsum("bpij,bpnj->bpni", R.quat_to_matrix(pose[..., 3:]), p) + pose[..., None, :3]
    onp.testing.assert_allclose(R.transform(pose, p), want, atol=1e-12)
    onp.testing.assert_allclose(onp.linalg.norm(R.quat_normalize(rng.normal(size=(6, 4))), axis=-1), 1)


def test_pose_gradients():
    rng = onp.random.default_rng(3)
    pose = onp.concatenate([rng.normal(size=(2, 3)), rng.normal(size=(2, 4))], -1)
    rev_check(R.quat_rotate, R.quat_normalize(pose[:, 3:]), rng.normal(size=(2, 4, 3)))
    rev_check(R.transform, pose, rng.normal(size=(2, 4, 3)))


# ---------------------------------------------------------------- §3.1 PointNet: v_i(0)
def test_pointnet_is_a_shared_per_point_mlp_and_a_max():
    rng = onp.random.default_rng(7)
    net = R.init_params(MICRO, 0)["pointnet"]
    pcs = rng.normal(size=(2, 3, MICRO.n_points, 3))
    v0 = R.pointnet(net, pcs)
    assert v0.shape == (2, 3, MICRO.feat_dim)
    for b in range(2):
        for i in range(3):
            onp.testing.assert_allclose(v0[b, i], pointnet_part(net, pcs[b, i]), atol=1e-12)
    shuffled = pcs[:, :, rng.permutation(MICRO.n_points)]         # the order of points is lost
    onp.testing.assert_allclose(R.pointnet(net, shuffled), v0, atol=1e-12)
    rev_check(R.pointnet, net, pcs)


# ---------------------------------------------------------------- Eq. 1: edge messages
def test_edge_messages_by_hand():
    f_edge = [{"W": onp.array([[1.0], [-1.0]]), "b": onp.array([0.5])}]   # F = 1: e_ij = relu(v_i - v_j + 0.5)
    v = onp.array([[[3.0], [1.0]]])                                     # [B, P, F] = [1, 2, 1]
    # e_00 = relu(3 - 3 + 0.5) = 0.5    e_01 = relu(3 - 1 + 0.5) = 2.5
    # e_10 = relu(1 - 3 + 0.5) = 0      e_11 = relu(1 - 1 + 0.5) = 0.5   ([v_i; v_j] is ordered)
    onp.testing.assert_allclose(R.edge_messages(f_edge, v)[0, :, :, 0], [[0.5, 2.5], [0, 0.5]], atol=1e-12)


def test_edge_message_is_f_edge_of_the_pair():
    rng = onp.random.default_rng(8)
    f_edge = R.init_params(MICRO, 1)["iters"][0]["f_edge"]
    v = rng.normal(size=(2, 3, MICRO.feat_dim))
    e = R.edge_messages(f_edge, v)
    assert e.shape == (2, 3, 3, MICRO.feat_dim)
    for i, j in [(2, 1), (1, 2), (0, 0)]:
        onp.testing.assert_allclose(e[1, i, j], layers(f_edge, onp.concatenate([v[1, i], v[1, j]])),
                                    atol=1e-12)
    assert differs(e[1, 2, 1], e[1, 1, 2])                          # [v_i; v_j] is ordered
    rev_check(R.edge_messages, f_edge, v)


# ---------------------------------------------------------------- Eq. 2: attention-weighted message
def test_message_on_three_parts_one_padded_by_hand():
    e = onp.zeros((1, 3, 3, 1))                                         # F = 1, part 2 is padding
    e[0, 0, :, 0], e[0, 1, :, 0] = [2, 4, 9], [6, 0, 9]
    w = onp.array([[[1, 0.5, 0.7], [0.5, 0.5, 1], [1, 1, 1]]])          # w_ij
    valid = onp.array([[1, 1, 0.]])
    m = R.aggregate_messages(e, w, valid)[0, :2, 0]
    # m_0 = (1*2 + 0.5*4) / (1 + 0.5) = 4 / 1.5 = 2.667   (j = 2 is padding: its 0.7*9 is left out)
    # m_1 = (0.5*6 + 0.5*0) / (0.5 + 0.5) = 3 / 1 = 3
    # The code follows the release's denominator sum_j w_ij + 1e-6: it moves m_0 by 2e-6.
    onp.testing.assert_allclose(m, [4 / 1.5, 3], atol=1e-5)
    onp.testing.assert_allclose(m, [4 / (1.5 + 1e-6), 3 / (1 + 1e-6)], atol=1e-12)
    # With every weight 0 the + 1e-6 gives m = 0 / 1e-6 = 0, where 0 / 0 would be NaN.
    onp.testing.assert_array_equal(R.aggregate_messages(e, 0 * w, valid), 0)


def test_message_is_the_weighted_mean_over_valid_parts():
    rng = onp.random.default_rng(9)
    e, valid = rng.normal(size=(2, 4, 4, 5)), onp.array([[1, 1, 1, 1], [1, 1, 0, 0.]])
    m = R.aggregate_messages(e, onp.ones((2, 4, 4)), valid)
    onp.testing.assert_allclose(m[0], e[0].mean(axis=1), rtol=1e-5)      # j runs over i too
    onp.testing.assert_allclose(m[1], e[1, :, :2].mean(axis=1), rtol=1e-5)
    w = rng.uniform(size=(2, 4, 4))
    m = R.aggregate_messages(e, w, valid)
    for b in range(2):
        for i in range(4):
            js = [j for j in range(4) if valid[b, j]]
            want = sum(w[b, i, j] * e[b, i, j] for j in js) / (sum(w[b, i, j] for j in js) + 1e-6)
            onp.testing.assert_allclose(m[b, i], want, atol=1e-12)
    rev_check(lambda e, w: R.aggregate_messages(e, w, valid), e, w)


# ---------------------------------------------------------------- Eq. 3: relation weights
def test_relation_weight_at_one_pair_by_hand():
    f_feat = [{"W": onp.eye(7)[:, :2], "b": onp.zeros(2)}]              # f_i = relu(x_i, y_i) of T_i, C = 2
    f_rel = [{"W": onp.array([[1.0], [0], [-1], [0]]), "b": onp.zeros(1)},   # h = relu(f_i[0] - f_j[0])
             {"W": onp.array([[-2.0]]), "b": onp.array([1.0])}]               # -2 h + 1, then the sigmoid
    pose = onp.array([[[1, 0, 0, 1, 0, 0, 0], [0, 5, 0, 1, 0, 0, 0.]]])      # T_0 at x = 1, T_1 at y = 5
    feats = R.mlp(f_feat, pose)
    onp.testing.assert_allclose(feats, [[[1, 0], [0, 5]]], atol=1e-12)     # f_0 = (1, 0), f_1 = (0, 5)
    w = R.relation_weights(f_rel, feats)[0]
    # w_01 = sigmoid(-2 relu(1 - 0) + 1) = sigmoid(-1) = 0.2689
    # w_10 = sigmoid(-2 relu(0 - 1) + 1) = sigmoid(1)  = 0.7311   ([f_i; f_j] is ordered: w_01 != w_10)
    # w_00 = w_11 = sigmoid(-2 relu(0) + 1) = sigmoid(1)
    s1 = 1 / (1 + onp.exp(-1))
    onp.testing.assert_allclose(w, [[s1, 1 - s1], [s1, s1]], atol=1e-12)


def test_relation_weights_are_the_mlp_of_each_pair_of_pose_features():
    rng = onp.random.default_rng(20)
    it = R.init_params(MICRO, 1)["iters"][1]
    pose = onp.concatenate([rng.normal(size=(1, 3, 3)), random_quat(rng, (1, 3))], -1)
    feats = R.mlp(it["f_feat"], pose)
    f2, f0 = layers(it["f_feat"], pose[0, 2]), layers(it["f_feat"], pose[0, 0])
    onp.testing.assert_allclose(feats[0, 2], f2, atol=1e-12)
    w = R.relation_weights(it["f_rel"], feats)
    want = sig(layers(it["f_rel"], onp.concatenate([f2, f0]), last_relu=False)[0])  # w_20
    assert w.shape == (1, 3, 3) and abs(w[0, 2, 0] - want) < 1e-12
    assert onp.all((w > 0) & (w < 1)) and differs(w[0, 2, 0], w[0, 0, 2])
    rev_check(R.relation_weights, it["f_rel"], feats)
    rev_check(R.mlp, it["f_feat"], pose)


def test_graph_message_weights_are_one_at_the_first_iteration():
    rng = onp.random.default_rng(21)
    params = R.init_params(MICRO, 2)["iters"]
    v, valid = rng.normal(size=(2, 4, MICRO.feat_dim)), onp.array([[1, 1, 1, 1], [1, 1, 1, 0.]])
    pose = onp.concatenate([rng.normal(size=(2, 4, 3)), random_quat(rng, (2, 4))], -1)
    e0 = R.edge_messages(params[0]["f_edge"], v)
    m0 = R.graph_message(params[0], v, pose, valid, 0)[0]
    onp.testing.assert_allclose(m0, R.aggregate_messages(e0, onp.ones((2, 4, 4)), valid), atol=1e-12)
    onp.testing.assert_allclose(R.graph_message(params[0], v, 0 * pose, valid, 0)[0], m0, atol=1e-12)
    w1 = R.relation_weights(params[1]["f_rel"], R.mlp(params[1]["f_feat"], pose))
    e1 = R.edge_messages(params[1]["f_edge"], v)
    m1 = R.graph_message(params[1], v, pose, valid, 1)[0]               # t > 0: Eq. 3's weights
    onp.testing.assert_allclose(m1, R.aggregate_messages(e1, w1, valid), atol=1e-12)
    assert differs(m1, R.aggregate_messages(e1, onp.ones((2, 4, 4)), valid))


# ---------------------------------------------------------------- Eq. 4: initial hidden state
def test_initial_hidden_is_noise_then_zeros():
    z = onp.arange(6.0).reshape(2, 3)
    h = R.initial_hidden(z, 5)
    # h_1 = [z; 0]: Z = 3 noise values first, then H - Z = 2 zeros (the release puts the zeros first)
    onp.testing.assert_array_equal(h, [[0, 1, 2, 0, 0], [3, 4, 5, 0, 0]])


# ---------------------------------------------------------------- Eqs. 5-8: f_hidden = f_out, one GRU cell
def test_one_gru_step_by_hand():
    p = {"W_ih": onp.array([[1.0], [0], [1]]), "W_hh": onp.array([[-2.0], [0], [2]]),   # D = H = 1,
         "b_ih": onp.array([0, onp.log(3), 0]), "b_hh": onp.array([0, 0, 1.0])}          # rows r, z, n
    x, h = onp.array([[1.0]]), onp.array([[0.5]])
    # r  = sigmoid(1*1 + 0 + (-2)*0.5 + 0) = sigmoid(0) = 0.5
    # z  = sigmoid(0*1 + ln 3 + 0*0.5 + 0) = 1 / (1 + 1/3) = 0.75
    # n  = tanh(1*1 + 0 + r * (2*0.5 + 1)) = tanh(1 + 0.5 * 2) = tanh(2) = 0.9640
    # h' = (1 - z) n + z h = 0.25 * 0.9640 + 0.75 * 0.5 = 0.2410 + 0.375 = 0.6160
    onp.testing.assert_allclose(R.gru_cell(p, x, h), [[0.25 * onp.tanh(2) + 0.375]], atol=1e-12)


def test_gru_cell_matches_the_four_equations():
    rng = onp.random.default_rng(10)
    p = R.init_gru(rng, 5, 4, "float64")
    x, h = rng.normal(size=(3, 5)), rng.normal(size=(3, 4))
    got = R.gru_cell(p, x, h)
    assert got.shape == (3, 4)
    for k in range(3):
        onp.testing.assert_allclose(got[k], gru(p, x[k], h[k]), atol=1e-12)
    rev_check(R.gru_cell, p, x, h)


def encoder_inputs(seed):
    """Iteration weights, r [2, 4, 2F] (noise at padding), valid (4 and 2 parts), h_1, g_N."""
    rng = onp.random.default_rng(seed)
    it = R.init_params(MICRO, seed)["iters"][0]
    r = rng.normal(size=(2, 4, 2 * MICRO.feat_dim))
    valid = onp.array([[1, 1, 1, 1], [1, 1, 0, 0.]])
    return it, r, valid, rng.normal(size=(2, MICRO.hidden_dim)), rng.normal(size=(2, MICRO.hidden_dim))


def sign_gru():
    """A GRU with H = D = 1 whose step is h' = (sign(x) + h) / 2 for x = +-1: gates r and z at
    sigmoid(0) = 0.5, n = tanh(20 x) = +-1 (to 1e-17), h' = (1 - z) n + z h = (n + h) / 2.
    -> params of both directions, r [1, 3, 1] = parts (1, -1, padding), valid, h_1 = g_N = 0.5."""
    gru = {"W_ih": onp.array([[0.0], [0], [20]]), "W_hh": onp.zeros((3, 1)), "b_ih": onp.zeros(3), "b_hh": onp.zeros(3)}
    r, valid, h1 = onp.array([[[1.0], [-1], [1]]]), onp.array([[1, 1, 0.]]), onp.array([[0.5]])
    return {"gru_fwd": gru, "gru_bwd": gru}, r, valid, h1


def assert_walk(out, gru, r, valid, start, order):
    """out[s, i] is the state after one GRU step per part of shape s, taken in order(n) from start over its
    n valid parts; out is zero at padding."""
    for s, n in enumerate(valid.sum(1).astype(int)):
        h = start[s:s + 1]
        for i in order(n):
            h = R.gru_cell(gru, r[s:s + 1, i], h)
            onp.testing.assert_allclose(out[s, i], h[0], atol=1e-12)
        onp.testing.assert_array_equal(out[s, n:], 0)


# ---------------------------------------------------------------- Eqs. 5, 7: the forward recursion
def test_forward_recursion_by_hand():
    params, r, valid, h1 = sign_gru()
    a, _ = R.progressive_encoder(params, r, valid, h1, h1)
    # a_1 = h_2 = (sign(r_1) + h_1) / 2 = (1 + 0.5) / 2 = 0.75
    # a_2 = h_3 = (sign(r_2) + h_2) / 2 = (-1 + 0.75) / 2 = -0.125
    # a_3 = 0: part 3 is padding
    onp.testing.assert_allclose(a[0, :, 0], [0.75, -0.125, 0], atol=1e-12)


def test_forward_recursion_gives_every_a_i():
    it, r, valid, h1, _ = encoder_inputs(11)
    a, b = R.progressive_encoder(it, r, valid, h1, h1)
    assert a.shape == b.shape == (2, 4, MICRO.hidden_dim)
    assert_walk(a, it["gru_fwd"], r, valid, h1, range)     # a_i = h_{i+1} = GRU_fwd(r_i, h_i)


# ---------------------------------------------------------------- Eqs. 6, 8: the backward recursion
def test_backward_recursion_by_hand():
    params, r, valid, h1 = sign_gru()
    _, b = R.progressive_encoder(params, r, valid, h1, h1)
    # The backward walk starts at the last valid part, 2 (the padded part 3 is skipped), from g_N = 0.5:
    # b_2 = g_1 = (sign(r_2) + g_N) / 2 = (-1 + 0.5) / 2 = -0.25
    # b_1 = g_0 = (sign(r_1) + g_1) / 2 = (1 - 0.25) / 2 = 0.375
    # (started at the padded part it would give b_2 = (-1 + 0.75) / 2 = -0.125)
    onp.testing.assert_allclose(b[0, :, 0], [0.375, -0.25, 0], atol=1e-12)


def test_backward_recursion_gives_every_b_i():
    it, r, valid, h1, gN = encoder_inputs(12)
    for g_n in (h1, gN):                                    # g_N = h_1 (Eq. 4), or one of its own
        a, b = R.progressive_encoder(it, r, valid, h1, g_n)
        # b_i = g_{i-1} = GRU_bwd(r_i, g_i), from the last valid part down
        assert_walk(b, it["gru_bwd"], r, valid, g_n, lambda n: reversed(range(n)))
    a1, _ = R.progressive_encoder(it, r, valid, h1, h1)
    onp.testing.assert_allclose(a, a1, atol=1e-12)          # g_N leaves a_i alone
    assert differs(b, R.progressive_encoder(it, r, valid, h1, h1)[1])


def test_progressive_encoder_padding_and_gradient():
    it, r, valid, h1, _ = encoder_inputs(13)
    a, b = R.progressive_encoder(it, r, valid, h1, h1)
    wider = onp.concatenate([r, onp.random.default_rng(0).normal(size=(2, 2, r.shape[2]))], axis=1)
    a2, b2 = R.progressive_encoder(it, wider, onp.concatenate([valid, onp.zeros((2, 2))], 1), h1, h1)
    onp.testing.assert_allclose(a2[:, :4], a, atol=1e-12)
    onp.testing.assert_allclose(b2[:, :4], b, atol=1e-12)
    both = lambda it, r, h1: R.np.concatenate(R.progressive_encoder(it, r, valid, h1, h1))
    rev_check(both, it, r, h1)   # one array out: autograd does not trace a tuple of outputs


# ---------------------------------------------------------------- Eq. 9: f_concat
def test_f_concat_by_hand():
    p = {"W": onp.array([[1.0, -1], [3, 1]]), "b": onp.array([0, -2.0])}    # H = 1, F = 2: W [2H, F]
    a, b = onp.array([[[1.0]]]), onp.array([[[2.0]]])
    # v = [a; b] W + bias = [1*1 + 2*3 + 0, 1*(-1) + 2*1 - 2] = [7, -1]
    # (one linear layer, no activation: the -1 stays; [b; a] would give [5, -3])
    onp.testing.assert_allclose(R.f_concat(p, a, b), [[[7, -1]]], atol=1e-12)


def test_f_concat_is_one_linear_layer_of_both_directions():
    rng = onp.random.default_rng(22)
    p = R.init_params(MICRO, 3)["iters"][0]["f_concat"]
    a, b = rng.normal(size=(2, 3, MICRO.hidden_dim)), rng.normal(size=(2, 3, MICRO.hidden_dim))
    H = MICRO.hidden_dim
    want = a @ p["W"][:H] + b @ p["W"][H:] + p["b"]
    onp.testing.assert_allclose(R.f_concat(p, a, b), want, atol=1e-12)
    rev_check(R.f_concat, p, a, b)


# ---------------------------------------------------------------- Eq. 10: f_pose
def test_pose_head_by_hand():
    # hidden: the identity (x >= 0, so the ReLU keeps it); trans: (x_0, x_1, -x_2); quat: (x_4, x_5, x_6) - (1, 0, 0, 0)
    eye = onp.eye(7)
    p = {"hidden": {"W": eye, "b": onp.zeros(7)}, "trans": {"W": eye[:, :3] * [1, 1, -1], "b": onp.zeros(3)},
         "quat": {"W": onp.concatenate([onp.zeros((7, 1)), eye[:, 4:]], 1), "b": onp.array([-1.0, 0, 0, 0])}}
    x = onp.array([[0, onp.log(3) / 2, 20, 0, 3, 0, 4]])
    # translation: tanh(0) = 0, tanh(ln(3) / 2) = (3 - 1) / (3 + 1) = 0.5, tanh(-20) = -1 (to 1e-17)
    # quaternion: (-1, 3, 0, 4) + (1, 0, 0, 0) = (0, 3, 0, 4), |.| = 5 -> (0, 0.6, 0, 0.8)
    onp.testing.assert_allclose(R.pose_head(p, x), [[0, 0.5, -1, 0, 0.6, 0, 0.8]], atol=1e-12)
    # zero layers give the identity pose: tanh(0) = 0 and (0, 0, 0, 0) + (1, 0, 0, 0)
    zero = {k: {"W": 0 * v["W"], "b": 0 * v["b"]} for k, v in p.items()}
    onp.testing.assert_array_equal(R.pose_head(zero, x), R.identity_pose((1,)))


def test_the_release_normalises_the_quaternion_its_own_way():
    # q = (-1 + 1e-13, 0, 0, 0) + (1, 0, 0, 0) = (1e-13, 0, 0, 0): quat_normalize gives q / max(|q|, 1e-12) = 0.1,
    # the release's MLP5 q / sqrt(1e-12 + |q|^2) = 1e-13 / 1e-6 = 1e-7; at |q| = 5 they differ by 1e-12 / 50 = 2e-14
    eye, x = onp.eye(7), onp.array([[0, 0, 0, 0, 3, 0, 4.0]])
    p = {"hidden": {"W": eye, "b": onp.zeros(7)}, "trans": {"W": eye[:, :3], "b": onp.zeros(3)},
         "quat": {"W": 0 * eye[:, :4], "b": onp.array([-1 + 1e-13, 0, 0, 0])}}
    onp.testing.assert_allclose(R.pose_head(p, x)[0, 3:], [0.1, 0, 0, 0], rtol=1e-3)
    onp.testing.assert_allclose(R.release_pose_head(p, x)[0, 3:], [1e-7, 0, 0, 0], rtol=1e-3)
    p["quat"] = {"W": onp.concatenate([onp.zeros((7, 1)), eye[:, 4:]], 1), "b": onp.array([-1.0, 0, 0, 0])}
    paper, release = R.pose_head(p, x)[0, 3:], R.release_pose_head(p, x)[0, 3:]      # q = (0, 3, 0, 4)
    onp.testing.assert_allclose(paper - release, paper * 1e-12 / 50, atol=5e-16)      # (0.6 rounds to 1e-16)
    it, rng = R.init_params(MICRO, 3)["iters"][0], onp.random.default_rng(3)
    rev_check(R.release_pose_head, it["f_pose"], rng.normal(size=(2, 3, it["f_pose"]["hidden"]["W"].shape[0])))


def decoder_inputs(seed):
    rng = onp.random.default_rng(seed)
    it = R.init_params(MICRO, seed)["iters"][0]
    v, v0 = rng.normal(size=(2, 3, MICRO.feat_dim)), rng.normal(size=(2, 3, MICRO.feat_dim))
    prev = onp.concatenate([0.3 * rng.normal(size=(2, 3, 3)), random_quat(rng, (2, 3))], -1)
    onehot = onp.eye(MICRO.max_parts)[[[0, 1, 0], [0, 0, 2]]]
    return it, v, v0, prev, onehot


def test_pose_decoder_is_f_pose_of_the_concatenation():
    it, v, v0, prev, onehot = decoder_inputs(12)
    pose = R.pose_decoder(it["f_pose"], v, v0, prev, onehot)
    x = onp.concatenate([v, v0, prev, onehot], -1)                # [v(t+1); v(0); T(t); one-hot]
    onp.testing.assert_allclose(pose, R.pose_head(it["f_pose"], x), atol=1e-12)
    for b, i in [(0, 0), (1, 2)]:
        onp.testing.assert_allclose(pose[b, i], f_pose(it["f_pose"], x[b, i]), atol=1e-12)
    swapped = onp.concatenate([v0, v, prev, onehot], -1)          # v(0) and v(t+1) in each other's place
    assert differs(pose, R.pose_head(it["f_pose"], swapped))
    assert pose.shape == (2, 3, 7) and onp.all(onp.abs(pose[..., :3]) < 1)
    onp.testing.assert_allclose(onp.linalg.norm(pose[..., 3:], axis=-1), 1)
    rev_check(lambda p, v, v0, prev: R.pose_decoder(p, v, v0, prev, onehot), it["f_pose"], v, v0, prev)


# ---------------------------------------------------------------- Eqs. 1-10: the whole forward pass
def test_forward_equals_the_equations_written_as_loops():
    rng = onp.random.default_rng(23)
    params = R.init_params(MICRO, 8)
    batch = random_batch(rng, MICRO, [4, 2, 3], P=5)               # every shape padded
    z = rng.normal(size=(3, MICRO.noise_dim))
    poses = R.forward(params, batch, MICRO, z)
    want = reference_forward(params, batch, MICRO, z)
    assert len(poses) == MICRO.n_iters == 3
    for s, n in enumerate([4, 2, 3]):
        for t in range(3):
            onp.testing.assert_allclose(poses[t][s, :n], want[s][t], atol=1e-10, rtol=0)


def test_iteration_is_message_encoder_concat_decoder():
    rng = onp.random.default_rng(24)
    params = R.init_params(MICRO, 9)
    batch = random_batch(rng, MICRO, [3, 2])
    it, valid = params["iters"][1], batch["part_valids"]
    v0, v = rng.normal(size=(2, 3, MICRO.feat_dim)), rng.normal(size=(2, 3, MICRO.feat_dim))
    pose, h1 = batch["part_poses"], rng.normal(size=(2, MICRO.hidden_dim))
    m = R.graph_message(it, v, pose, valid, 1)[0]
    a, b = R.progressive_encoder(it, onp.concatenate([v, m], -1), valid, h1, h1)   # r_i = [v_i; m_i]
    v_new = R.f_concat(it["f_concat"], a, b)
    want = R.pose_decoder(it["f_pose"], v_new, v0, pose, batch["instance_onehot"])
    got_v, got_pose, made = R.iteration(it, v, v0, pose, h1, batch, 1)
    onp.testing.assert_allclose(made["m"], m, atol=1e-12)
    onp.testing.assert_allclose(made["a"], a, atol=1e-12)
    onp.testing.assert_allclose(got_v, v_new, atol=1e-12)
    onp.testing.assert_allclose(got_pose, want, atol=1e-12)


def test_z_is_drawn_once_and_reused_by_every_iteration():
    rng = onp.random.default_rng(25)
    params = R.init_params(MICRO, 10)
    batch = random_batch(rng, MICRO, [3, 2])
    z, other = rng.normal(size=(2, 2, MICRO.noise_dim))
    v0 = R.pointnet(params["pointnet"], batch["part_pcs"])

    def loop(zs):
        v, pose, out = v0, R.identity_pose((2, 3)), []
        for t in range(MICRO.n_iters):
            h1 = R.initial_hidden(zs[t], MICRO.hidden_dim)
            v, pose, _ = R.iteration(params["iters"][t], v, v0, pose, h1, batch, t)
            out.append(pose)
        return out
    got = R.forward(params, batch, MICRO, z)
    for t, pose in enumerate(loop([z, z, z])):
        onp.testing.assert_allclose(got[t], pose, atol=1e-12)
    assert differs(got[-1], loop([z, other, other])[-1])         # fresh noise would change them


def test_forward_gradient():
    rng = onp.random.default_rng(13)
    params, batch = R.init_params(MICRO, 4), random_batch(rng, MICRO, [3, 2])
    z = rng.normal(size=(2, MICRO.noise_dim))
    poses = R.forward(params, batch, MICRO, z)
    assert len(poses) == MICRO.n_iters and all(p.shape == (2, 3, 7) for p in poses)
    rev_check(lambda params, z: R.forward(params, batch, MICRO, z)[-1], params, z)


def test_padding_and_batch_independence():
    rng = onp.random.default_rng(14)
    config = dataclasses.replace(MICRO, max_parts=6)
    params = R.init_params(config, 5)
    keys = ("part_pcs", "part_valids", "instance_onehot")
    big = random_batch(rng, config, [5, 6])
    small = random_batch(rng, config, [3])
    z = rng.normal(size=(3, config.noise_dim))
    alone = R.forward(params, small, config, z[:1])[-1][0, :3]
    pad = {k: onp.concatenate([small[k], onp.zeros((1, 3) + small[k].shape[2:])], axis=1) for k in keys}
    padded = R.forward(params, pad, config, z[:1])[-1][0, :3]
    mixed = {k: onp.concatenate([pad[k], big[k]]) for k in keys}
    batched = R.forward(params, mixed, config, z)[-1][0, :3]
    other = {k: onp.concatenate([pad[k], random_batch(rng, config, [6, 2], 6)[k]]) for k in keys}
    onp.testing.assert_allclose(padded, alone, atol=1e-10)
    onp.testing.assert_allclose(batched, alone, atol=1e-10)
    onp.testing.assert_allclose(R.forward(params, other, config, z)[-1][0, :3], alone, atol=1e-10)


# ---------------------------------------------------------------- Eq. 11: min-of-N loss
def test_min_of_n_by_hand():
    # A stand-in network that puts both parts of a shape at the translation z, unrotated: sample s of
    # shape b is then off by exactly c = z[s, b] from the ground truth (both parts at 0), and
    # L_t = c^2, L_r = 0, L_s = 2 c^2 (one point per part: each point is c from its nearest, both ways),
    # so w_t L_t + w_r L_r + w_s L_s = 1 c^2 + 10 * 0 + 1 * 2 c^2 = 3 c^2.
    at_z = lambda params, batch, config, z: [onp.concatenate([onp.repeat(z[:, None], 2, 1), onp.zeros((len(z), 2, 4))
                                                              + [1, 0, 0, 0]], -1)]
    batch = {"part_pcs": onp.zeros((2, 2, 1, 3)), "part_valids": onp.ones((2, 2)),
             "part_poses": R.identity_pose((2, 2)), "groups": []}
    c = onp.array([[0.3, 0.3], [0.1, 0.5], [0.5, 0.1]])                  # [S, B]: x offset of sample s, shape b
    z = onp.stack([c, 0 * c, 0 * c], -1)                                  # [S, B, Z = 3]
    config = dataclasses.replace(MICRO, w_trans=1.0, w_rot=10.0, w_shape=1.0)
    # 3 c^2:      shape 0   shape 1   batch mean
    #   sample 0   0.27      0.27      0.27
    #   sample 1   0.03      0.75      0.39
    #   sample 2   0.75      0.03      0.39
    # Per shape the closest sample wins: sample 1 for shape 0, sample 2 for shape 1, L_mon = (0.03 + 0.03) / 2
    # = 0.03. (The release's minimum of the batch means would pick sample 0 for both: 0.27.)
    log = {}
    assert abs(R.mon_loss(None, batch, config, z, log, R.Model(network=at_z)) - 0.03) < 1e-12
    assert abs(log["L_t"] - 0.01) < 1e-12 and abs(log["L_s"] - 0.02) < 1e-12   # the winners' c = 0.1: c^2, 2 c^2


def test_mon_loss_takes_the_per_shape_minimum():
    config = dataclasses.replace(MICRO, w_trans=2.0, w_rot=3.0, w_shape=0.5)
    rng = onp.random.default_rng(16)
    b = random_batch(rng, config, [3, 2, 3, 2])
    params = R.init_params(config, 6)
    z = rng.normal(size=(3, 4, config.noise_dim))
    per_sample = []
    for s in range(3):
        lt, lr, ls = R.assembly_losses(R.forward(params, b, config, z[s]), b, config)
        per_sample.append(2 * lt + 3 * lr + 0.5 * ls)
    want = onp.min(per_sample, axis=0).mean()
    assert abs(R.mon_loss(params, b, config, z) - want) < 1e-10
    assert want < onp.mean(per_sample, axis=1).min() - 1e-9        # not the release's min of batch means


# ---------------------------------------------------------------- Eq. 12: translation loss
def test_translation_loss_by_hand():
    gt = R.identity_pose((2, 3))
    pred = gt.copy()
    pred[0, :, :3] = [[0.1, 0, 0], [0, 0.2, 0], [5, 5, 5]]        # the third part is padding
    pred[1, :, :3] = [[0.1, 0.1, 0.1], [0, 0, 0], [0, 0, 0]]
    valid = onp.array([[1, 1, 0], [1, 1, 1.]])
    # |c - c*|^2: shape 0: 0.1^2 = 0.01 and 0.2^2 = 0.04; shape 1: 3 x 0.1^2 = 0.03, then 0 and 0.
    # The mean over valid parts, as released (the paper's sum would give 0.05 and 0.03):
    onp.testing.assert_allclose(R.translation_loss(pred, gt, valid), [(0.01 + 0.04) / 2, 0.03 / 3])
    rev_check(lambda p: R.translation_loss(p, gt, valid), pred)


# ---------------------------------------------------------------- Eq. 13: rotation loss
def test_rotation_loss_is_the_chamfer_of_the_rotated_parts():
    line = onp.array([[-1.0, 0, 0], [0, 0, 0], [1, 0, 0]])             # a part: three points on x
    pcs = onp.stack([line, line])[None]                                # [1, 2, 3, 3]
    gt = R.identity_pose((1, 2))
    pred = gt.copy()
    pred[0, 0, 3:] = [0, 0, 0, 1]                # 180 degrees about z: the same points, L_r = 0
    pred[0, 1, 3:] = [onp.cos(onp.pi / 4), 0, 0, onp.sin(onp.pi / 4)]  # 90 degrees: onto the y axis
    pred[0, :, :3] = 0.5                                               # L_r ignores translation
    # one way: (-1,0,0) -> 1, (0,0,0) -> 0, (1,0,0) -> 1: mean 2/3, both ways 4/3; the mean of the
    # parts, as released (the paper's sum over parts would give 0 + 4/3)
    onp.testing.assert_allclose(R.rotation_loss(pred, gt, pcs, onp.ones((1, 2))), [(0 + 4 / 3) / 2], atol=1e-12)
    onp.testing.assert_allclose(R.rotation_loss(pred, gt, pcs, onp.array([[1, 0.]])), [0], atol=1e-12)
    flipped = onp.concatenate([pred[..., :3], -pred[..., 3:]], -1)     # q and -q: one rotation
    onp.testing.assert_allclose(R.rotation_loss(flipped, gt, pcs, onp.ones((1, 2))), [2 / 3], atol=1e-12)


def test_rotation_loss_matches_the_dense_chamfer_and_its_gradient():
    rng = onp.random.default_rng(15)
    b = random_batch(rng, MICRO, [3, 2])
    gt, pcs, valid = b["part_poses"], b["part_pcs"], b["part_valids"]
    pred = onp.concatenate([gt[..., :3], R.quat_normalize(gt[..., 3:] + 0.3 * rng.normal(size=(2, 3, 4)))], -1)
    d = R.chamfer_reference(R.quat_rotate(pred[..., 3:], pcs), R.quat_rotate(gt[..., 3:], pcs))   # [B, P]
    onp.testing.assert_allclose(R.rotation_loss(pred, gt, pcs, valid), [d[0].mean(), d[1, :2].mean()], atol=1e-12)
    rev_check(lambda p: R.rotation_loss(p, gt, pcs, valid), pred)


# ---------------------------------------------------------------- Eq. 14: Chamfer distance
def chamfer_loop(x, y):
    dx = [min(((a - b) ** 2).sum() for b in y) for a in x]
    dy = [min(((a - b) ** 2).sum() for a in x) for b in y]
    return onp.mean(dx) + onp.mean(dy)


def test_chamfer_is_the_mean_form_by_hand():
    x, y = onp.array([[0.0, 0, 0]]), onp.array([[1.0, 0, 0], [3, 0, 0]])
    # mean_x min_y = 1; mean_y min_x = (1 + 9) / 2 = 5 (the sums of Eq. 14 would give 1 + 10)
    assert R.chamfer(x, y) == 6 and R.chamfer_reference(x, y) == 6


def test_chamfer_matches_double_loop():
    rng = onp.random.default_rng(4)
    x, y = rng.normal(size=(3, 2, 17, 3)), rng.normal(size=(3, 2, 11, 3))
    got = R.chamfer(x, y)
    assert got.shape == (3, 2)
    for i in range(3):
        for j in range(2):
            assert abs(got[i, j] - chamfer_loop(x[i, j], y[i, j])) < 1e-10


def test_chamfer_reference_equals_the_tree_chamfer_with_masks():
    rng = onp.random.default_rng(26)
    x, y = rng.normal(size=(2, 3, 13, 3)), rng.normal(size=(2, 3, 9, 3))
    xv = (rng.uniform(size=(2, 3, 13)) < 0.7) * 1.0
    yv = (rng.uniform(size=(2, 3, 9)) < 0.7) * 1.0
    xv[..., 0] = yv[..., 0] = 1                                       # a valid point on each side
    onp.testing.assert_allclose(R.chamfer_reference(x, y), R.chamfer(x, y), atol=1e-12, rtol=0)
    onp.testing.assert_allclose(R.chamfer_reference(x, y, xv, yv), R.chamfer(x, y, xv, yv), atol=1e-12, rtol=0)
    onp.testing.assert_allclose(R.chamfer_reference(x, y, xv, yv)[1, 2],
                                chamfer_loop(x[1, 2][xv[1, 2] > 0], y[1, 2][yv[1, 2] > 0]), atol=1e-12)
    assert differs(R.chamfer_reference(x, y, xv, yv), R.chamfer_reference(x, y))
    rev_check(lambda x, y: R.chamfer_reference(x, y, xv, yv), x, y)
    yv[1, 2] = 0                                                      # no valid y in one pair
    for f in (R.chamfer, R.chamfer_reference):
        with pytest.raises(ValueError, match="valid points on one side only"):
            f(x, y, xv, yv)


def test_nearest_valid_in_one_tree_equals_one_tree_per_pair():
    rng = onp.random.default_rng(27)
    x, y = rng.normal(size=(5, 11, 3)) * 40, rng.normal(size=(5, 7, 3))   # far-apart scales: the regions must hold
    xv, yv = (rng.uniform(size=(5, 11)) < 0.7) * 1.0, (rng.uniform(size=(5, 7)) < 0.7) * 1.0
    xv[:, 0] = yv[:, 0] = 1
    xv[3] = yv[3] = 0                                                 # a pair with no valid point at all
    for fast, plain in zip(R.nearest_valid(x, y, xv, yv), R.nearest_valid_loop(x, y, xv, yv)):
        onp.testing.assert_array_equal(fast, plain)


def test_chamfer_zero_symmetric_and_masked():
    rng = onp.random.default_rng(5)
    x, y = rng.normal(size=(4, 20, 3)), rng.normal(size=(4, 15, 3))
    assert onp.all(R.chamfer(x, x) == 0)
    onp.testing.assert_allclose(R.chamfer(x, y), R.chamfer(y, x), atol=1e-12)
    far = onp.concatenate([y, onp.full((4, 5, 3), 100.0)], axis=1)    # 5 padded points
    mask = onp.concatenate([onp.ones((4, 15)), onp.zeros((4, 5))], axis=1)
    onp.testing.assert_allclose(R.chamfer(x, far, y_valid=mask), R.chamfer(x, y), atol=1e-12)
    onp.testing.assert_allclose(R.chamfer(far, x, x_valid=mask), R.chamfer(y, x), atol=1e-12)
    assert onp.all(R.chamfer(x, far) > 100)                 # unmasked, the far points count
    with pytest.raises(ValueError):
        R.chamfer(x, y, y_valid=onp.zeros((4, 15)))


def test_chamfer_keeps_pairs_apart_at_large_coordinates():
    x = onp.array([[[3.0, 3, 3]], [[0, 0, 0]]])
    y = onp.array([[[-3.0, -3, -3]], [[-3, 3, 3]]])
    onp.testing.assert_allclose(R.chamfer(x, y), [2 * 108.0, 2 * 27.0])


def test_chamfer_gradient():
    rng = onp.random.default_rng(6)
    rev_check(R.chamfer, rng.normal(size=(2, 9, 3)), rng.normal(size=(2, 7, 3)))


# ---------------------------------------------------------------- Eq. 15: shape loss
def test_shape_loss_by_hand():
    pcs = onp.zeros((1, 3, 1, 3))                     # one point per part, at its origin; part 2 is padding
    valid = onp.array([[1, 1, 0.]])
    gt, pred = R.identity_pose((1, 3)), R.identity_pose((1, 3))
    gt[0, 1, 0] = 1                                   # ground truth: points at x = 0 and x = 1
    pred[0, 1, 0], pred[0, 2, 0] = 2, 50              # prediction: x = 0 and x = 2 (and the padded part far away)
    # pred -> gt: 0 -> 0: 0, 2 -> 1: 1, mean 0.5;  gt -> pred: 0 -> 0: 0, 1 -> 0 or 2: 1, mean 0.5
    # L_s = 0.5 + 0.5 = 1 in the mean form (Eq. 14's sums would give 1 + 1 = 2); the padded part is left out
    onp.testing.assert_allclose(R.shape_loss(pred, gt, pcs, valid), [1.0], atol=1e-12)
    # L_s sees the whole shape, not which part is where: parts 0 and 1 exchanged cost nothing here,
    # where L_t = (1^2 + 1^2) / 2 = 1
    swapped = gt[:, [1, 0, 2]]
    onp.testing.assert_allclose(R.shape_loss(swapped, gt, pcs, valid), [0], atol=1e-12)
    onp.testing.assert_allclose(R.translation_loss(swapped, gt, valid), [1], atol=1e-12)


def test_shape_loss_is_the_chamfer_of_the_assembled_valid_parts():
    rng = onp.random.default_rng(27)
    b = random_batch(rng, MICRO, [3, 2])
    gt, pcs, valid = b["part_poses"], b["part_pcs"], b["part_valids"]
    pred = gt + onp.concatenate([0.1 * rng.normal(size=(2, 3, 3)), onp.zeros((2, 3, 4))], -1)
    pred[1, 2, :3] = 50.0                                              # a padded part, far away
    got = R.shape_loss(pred, gt, pcs, valid)
    for s, n in enumerate([3, 2]):
        whole = lambda pose: R.transform(pose[s, :n], pcs[s, :n]).reshape(-1, 3)
        onp.testing.assert_allclose(got[s], chamfer_loop(whole(pred), whole(gt)), atol=1e-12)
    assert onp.all(R.shape_loss(gt, gt, pcs, valid) == 0)
    rev_check(lambda p: R.shape_loss(p, gt, pcs, valid), pred)


# ---------------------------------------------------------------- §4.2 matching and the training step
def test_matching_makes_swapped_equivalent_parts_free():
    rng = onp.random.default_rng(28)
    b = random_batch(rng, MICRO, [3, 3])
    gt, pcs, valid = b["part_poses"], b["part_pcs"], b["part_valids"]
    swapped = gt.copy()
    swapped[0, [1, 2]] = gt[0, [2, 1]]                                 # parts 1 and 2 share points
    assert R.translation_loss(swapped, gt, valid)[0] > 1e-3
    matched = R.match_equivalent_parts(swapped, gt, b, 16)
    onp.testing.assert_array_equal(matched[1], gt[1])
    assert R.translation_loss(swapped, matched, valid)[0] < 1e-12
    assert R.rotation_loss(swapped, matched, pcs, valid)[0] < 1e-12
    unequal = {**b, "groups": []}                                     # not equivalent: no matching
    assert R.translation_loss(swapped, R.match_equivalent_parts(swapped, gt, unequal, 16), valid)[0] > 1e-3


def test_assembly_losses_sum_the_iterations_after_matching():
    rng = onp.random.default_rng(29)
    b = random_batch(rng, MICRO, [3, 2])
    gt, pcs, valid = b["part_poses"], b["part_pcs"], b["part_valids"]
    first = gt.copy()
    first[0, [1, 2]] = gt[0, [2, 1]]
    second = gt + onp.array([0.1, 0, 0, 0, 0, 0, 0])
    lt, lr, ls = R.assembly_losses([first, second], b, MICRO)
    onp.testing.assert_allclose(lt, R.translation_loss(second, gt, valid), atol=1e-12)   # first is free
    onp.testing.assert_allclose(lr, 0, atol=1e-12)
    onp.testing.assert_allclose(ls, R.shape_loss(second, gt, pcs, valid), atol=1e-12)


def test_one_adam_step_by_hand():
    config = dataclasses.replace(MICRO, lr=0.1, weight_decay=0.01, clip_norm=1.0)
    x, g = onp.array([1.0, 2, 3]), onp.array([3.0, -4, 0])
    new, state = R.adam_step(x, g, R.adam_init(x), config)
    # clip: |g| = 5 > clip_norm 1, so g = (3, -4, 0) / 5 = (0.6, -0.8, 0)
    # then L2: g + 0.01 x = (0.61, -0.78, 0.03)
    # step 1 from zero moments: m = 0.1 g, v = 0.001 g^2, unbiased m / 0.1 = g and v / 0.001 = g^2, so
    # the update is lr g / (|g| + 1e-8) = lr sign(g) up to the epsilon: x - 0.1 (1, -1, 1) = (0.9, 2.1, 2.9)
    # (the third weight has no loss gradient: the L2 term alone moves it a whole lr towards 0)
    onp.testing.assert_allclose(new, [0.9, 2.1, 2.9], atol=1e-6)
    onp.testing.assert_allclose(state["m"], [0.061, -0.078, 0.003], atol=1e-12)     # 0.1 g: clipped, then L2
    onp.testing.assert_allclose(state["v"], [0.001 * 0.61 ** 2, 0.001 * 0.78 ** 2, 0.001 * 0.03 ** 2], atol=1e-15)
    assert state["step"] == 1


@pytest.mark.filterwarnings("error")                    # no overflow, no gradient of a constant
def test_train_step_is_one_adam_step_on_the_min_of_n_loss():
    rng = onp.random.default_rng(30)
    config = dataclasses.replace(MICRO, mon=2)
    b = random_batch(rng, config, [3, 2])
    flat, unflatten = R.flatten(R.init_params(config, 11))
    z = rng.normal(size=(2, 2, config.noise_dim))
    loss, g = R.value_and_grad(lambda x: R.mon_loss(unflatten(x), b, config, z))(flat)
    new, opt, got, log = R.train_step(flat, unflatten, R.adam_init(flat), b, z, config, R.adam_step)
    want, want_opt = R.adam_step(flat, g, R.adam_init(flat), config)
    assert abs(got - loss) < 1e-12 and opt["step"] == 1 and set(log) >= {"L_t", "L_r", "L_s"}
    onp.testing.assert_allclose(new, want, atol=1e-12)
    onp.testing.assert_allclose(opt["m"], want_opt["m"], atol=1e-12)
    with pytest.raises(FloatingPointError):                           # NaN poses: no step
        R.train_step(flat, unflatten, R.adam_init(flat), {**b, "part_poses": b["part_poses"] * onp.nan}, z, config,
                     R.adam_step)


# ---------------------------------------------------------------- Eq. 16: part accuracy
def two_parts():
    """Two shapes of two parts (4 points on the x axis, from -0.5 to 0.5): part 0 at the
    origin, part 1 at x = 1, with a contact at their meeting point x = 0.5. The second
    shape's part 1 is padding."""
    pcs = onp.zeros((2, 2, 4, 3))
    pcs[..., 0] = [-0.5, -0.25, 0.25, 0.5]
    gt = onp.array([[[0, 0, 0, 1, 0, 0, 0], [1, 0, 0, 1, 0, 0, 0.]]] * 2)
    contacts = onp.zeros((2, 2, 2, 4))
    contacts[:, 0, 1] = [1, 0.5, 0, 0]       # in part 0's frame
    contacts[:, 1, 0] = [1, -0.5, 0, 0]      # in part 1's frame
    return pcs, gt, contacts, onp.array([[1, 1], [1, 0.]])


def test_part_accuracy_is_the_fraction_of_parts_placed_within_tau():
    pcs, gt, contacts, valid = two_parts()
    pred = gt.copy()
    pred[:, 1, 0] += 0.2                     # part 1 moved by 0.2: in its frame, points at -0.3, -0.05, 0.45, 0.7
    # nearest of -0.5, -0.25, 0.25, 0.5: (0.05^2 + 0.2^2 + 0.05^2 + 0.2^2) / 4 = 0.02125 each way, 0.0425 > 0.01
    onp.testing.assert_array_equal(R.part_correct(pred, gt, pcs, valid), [[1, 0], [1, 0]])
    # per shape: 1 of 2 parts, 1 of 1 (the second shape's part 1 is padding); pooled it would be 2 of 3
    pa = lambda tau=0.01: R.part_accuracy(R.part_correct(pred, gt, pcs, valid, tau).sum(1), valid.sum(1))
    onp.testing.assert_allclose(pa(), [0.5, 1.0])
    pred[:, 1, 0] = 1.05                     # moved by 0.05: Chamfer 2 x 0.0025 = 0.005 < 0.01
    onp.testing.assert_allclose(pa(), [1.0, 1.0])
    onp.testing.assert_allclose(pa(tau=0.004), [0.5, 1.0])


def test_part_correct_matches_the_dense_chamfer():
    rng = onp.random.default_rng(31)
    b = random_batch(rng, MICRO, [3, 2])
    gt, pcs, valid = b["part_poses"], b["part_pcs"], b["part_valids"]
    pred = gt + onp.concatenate([0.05 * rng.normal(size=(2, 3, 3)), onp.zeros((2, 3, 4))], -1)
    d = R.chamfer_reference(R.transform(pred, pcs), R.transform(gt, pcs))
    tau = onp.median(d[valid > 0])
    want = (d < tau) * valid
    onp.testing.assert_array_equal(R.part_correct(pred, gt, pcs, valid, tau), want)
    assert 0 < want.sum() < valid.sum()
    right = R.part_correct(pred, gt, pcs, valid, tau).sum(1)
    onp.testing.assert_allclose(R.part_accuracy(right, valid.sum(1)), want.sum(1) / [3, 2])


# ---------------------------------------------------------------- Eq. 17: connectivity accuracy
def test_connectivity_accuracy_by_hand():
    pcs, gt, contacts, valid = two_parts()
    pred = gt.copy()
    pred[:, 1, 0] += 0.2                     # T_0(c_01) = 0 + 0.5 = 0.5, T_1(c_10) = 1.2 - 0.5 = 0.7:
    # |0.5 - 0.7|^2 = 0.04 > 0.01, in both orders (0, 1) and (1, 0)
    kept, pairs = R.contact_counts(pred, contacts, valid)
    onp.testing.assert_array_equal(kept, [0, 0])
    onp.testing.assert_array_equal(pairs, [2, 0])                      # padding has no contacts
    # CA = 0 / 2 for shape 0; shape 1 has no contact pair, so no CA (NaN), and the means leave it out
    onp.testing.assert_allclose(R.connectivity_accuracy(kept, pairs), [0, onp.nan])
    pred[:, 1, 0] = 1.05                     # 0.05^2 = 0.0025 < 0.01: kept
    onp.testing.assert_array_equal(R.contact_counts(pred, contacts, valid)[0], [2, 0])
    onp.testing.assert_allclose(R.connectivity_accuracy(*R.contact_counts(pred, contacts, valid)), [1, onp.nan])


# The sign flips the release's CA code really tries for a contact point (x, y, z).
RELEASE_CANDIDATES = onp.array([[1, 1, 1], [-1, 1, 1], [-1, -1, 1], [-1, -1, -1], [1, 1, -1.]])


def contact_loop(pred, contacts, valid, tau, candidates):
    """Eq. 17's counts pair by pair: min over the candidates' pairs of |T_i(c_ij) - T_j(c_ji)|^2."""
    kept, pairs = onp.zeros(len(pred)), onp.zeros(len(pred))
    for b in range(len(pred)):
        for i in range(len(pred[b])):
            for j in range(len(pred[b])):
                if contacts[b, i, j, 0] > 0 and valid[b, i] and valid[b, j]:
                    d = min(((R.transform(pred[b, i], (s * contacts[b, i, j, 1:])[None])
                              - R.transform(pred[b, j], (u * contacts[b, j, i, 1:])[None])) ** 2).sum()
                            for s in candidates for u in candidates)
                    kept[b] += d < tau
                    pairs[b] += 1
    return kept, pairs


def test_contact_counts_match_the_pairwise_loop():
    rng = onp.random.default_rng(32)
    b = random_batch(rng, MICRO, [4, 3])
    flags = onp.triu(rng.uniform(size=(2, 4, 4)) < 0.7, 1)
    contacts = onp.concatenate([(flags | flags.transpose(0, 2, 1))[..., None], 0.3 * rng.normal(size=(2, 4, 4, 3))], -1)
    pred, valid = b["part_poses"], b["part_valids"]
    for tau in (0.05, 0.2, 0.5):
        got = R.contact_counts(pred, contacts, valid, tau)
        want = contact_loop(pred, contacts, valid, tau, onp.ones((1, 3)))
        onp.testing.assert_array_equal(got[0], want[0])
        onp.testing.assert_array_equal(got[1], want[1])
        onp.testing.assert_allclose(R.connectivity_accuracy(*got), want[0] / want[1])
        release = R.release_contact_counts(pred, contacts, valid, tau)
        onp.testing.assert_array_equal(release, contact_loop(pred, contacts, valid, tau, RELEASE_CANDIDATES))


def test_release_contact_counts_try_the_mirror_candidates():
    pcs, gt, contacts, valid = two_parts()
    flipped = gt.copy()                       # part 1 turned 180 degrees about z: its contact
    flipped[:, 1, 3:] = [0, 0, 0, 1]          # point lands at x = 1.5; a mirror candidate fixes it
    onp.testing.assert_array_equal(R.contact_counts(flipped, contacts, valid)[0], [0, 0])
    kept, pairs = R.release_contact_counts(flipped, contacts, valid)
    onp.testing.assert_array_equal(kept, [2, 0])
    onp.testing.assert_array_equal(pairs, [2, 0])


# ---------------------------------------------------------------- §4.3 SCD and best of E samples
def test_shape_chamfer_and_the_release_scaling():
    pcs, gt, contacts, valid = two_parts()
    pred = gt + [0.1, 0, 0, 0, 0, 0, 0]
    scd = R.shape_loss(pred, gt, pcs, valid)
    want = chamfer_loop(R.transform(pred[0], pcs[0]).reshape(-1, 3), R.transform(gt[0], pcs[0]).reshape(-1, 3))
    onp.testing.assert_allclose(scd[0], want, atol=1e-12)
    scd_r = R.release_shape_chamfer(pred, gt, pcs, valid, max_parts=20)
    onp.testing.assert_allclose(scd_r, scd * valid.sum(1) / 20)


def test_rotation_error_by_hand_and_against_scipy():
    # a quarter turn about z against the identity: q = (cos 45, 0, 0, sin 45), angle 2 atan2(sin 45, cos 45) = 90;
    # -q is the same rotation (0); a half turn about x is 180, though a box-like part would sit right
    gt = R.identity_pose((1, 3))
    pred = gt.copy()
    pred[0, 0, 3:] = [onp.cos(onp.pi / 4), 0, 0, onp.sin(onp.pi / 4)]
    pred[0, 1, 3:] = [-1, 0, 0, 0]
    pred[0, 2, 3:] = [0, 1, 0, 0]
    onp.testing.assert_allclose(R.rotation_error(pred, gt), [[90, 0, 180]], atol=1e-12)
    rng = onp.random.default_rng(6)
    a, b = random_quat(rng, (2, 5)), random_quat(rng, (2, 5))
    pose = lambda q: onp.concatenate([onp.zeros(q.shape[:-1] + (3,)), q], -1)
    scipy = lambda q: Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]])
    want = onp.degrees((scipy(b).inv() * scipy(a)).magnitude()).reshape(2, 5)
    onp.testing.assert_allclose(R.rotation_error(pose(a), pose(b)), want, atol=1e-9)


def test_best_of_e_is_the_closest_sample_by_hand():
    # Two samples of two shapes. Shape 0: sample 0 is closest (SCD 1 < 3), though sample 1 places more
    # parts (PA 2/2 against 0/2): §4.3 scores the closest shape, so shape 0 gets PA 0/2 and CA 2/4.
    # Shape 1: sample 1 is closest (0.5 < 2) and places 1 of 2 parts, CA 1/2.
    m = {"scd": onp.array([[1.0, 2.0], [3.0, 0.5]]), "right": onp.array([[0, 0], [2, 1]]),
         "parts": onp.full((2, 2), 2), "kept": onp.array([[2, 0], [4, 1]]), "pairs": onp.array([[4, 2], [4, 2]])}
    m["rot"] = onp.array([[90.0, 20.0], [0.0, 40.0]])          # rotation errors summed over the parts
    best = R.closest_sample(m)
    assert list(best["scd"]) == [1.0, 0.5] and list(best["right"]) == [0, 1] and list(best["kept"]) == [2, 1]
    got = R.summarise(best)
    assert got["SCD"] == 0.75                                    # (1 + 0.5) / 2
    assert got["PA"] == 25.0                                     # Eq. 16 per shape: (0/2 + 1/2) / 2
    assert got["CA"] == 50.0                                     # Eq. 17 per shape: (2/4 + 1/2) / 2
    assert got["rotation_error"] == 32.5                         # per part, then shape: (90 / 2 + 40 / 2) / 2
    # The release's test keeps each metric's own best (PA 2/2 for shape 0 from sample 1) and CA's per batch:
    # batch {0, 1}: sample 1 keeps 4 + 1 = 5 contacts, sample 0 only 2 + 0.
    rel = R.release_best(m, 16)
    assert list(rel["right"]) == [2, 1] and list(rel["kept"]) == [4, 1] and list(rel["scd"]) == [1.0, 0.5]


def test_connectivity_accuracy_per_shape_against_pooled():
    # Shape 0 keeps 1 of 1 contact pair, shape 1 keeps 1 of 9, shape 2 has none (left out of Eq. 17's mean):
    # per shape (1/1 + 1/9) / 2 = 55.6 %; pooled over the split's pairs 2 / 10 = 20 %.
    m = {"scd": onp.zeros(3), "right": onp.ones(3), "parts": onp.ones(3), "kept": onp.array([1, 1, 0]),
         "pairs": onp.array([1, 9, 0])}
    m["rot"] = onp.zeros(3)
    got = R.summarise(m)
    assert got["CA"] == pytest.approx(100 * (1 + 1 / 9) / 2)
    assert R.release_summarise(m)["CA"] == pytest.approx(20.0)                # the release pools
    assert R.figure(m, "CA", "paper") == pytest.approx(got["CA"])


def test_evaluate_scores_with_eqs_16_and_17s_functions_and_reports_the_rotation_error(micro_data, monkeypatch):
    params, shapes = R.init_params(MICRO_TRAIN, 0), micro_data[:5]
    calls = {}
    for name in ("part_accuracy", "connectivity_accuracy", "rotation_error"):
        real = getattr(R, name)
        monkeypatch.setattr(R, name, lambda *a, real=real, name=name: calls.setdefault(name, []).append(a) or real(*a))
    r = R.evaluate(params, shapes, MICRO_TRAIN, 3, seed=2)
    assert set(calls) == {"part_accuracy", "connectivity_accuracy", "rotation_error"}   # what evaluate runs
    right, parts = calls["part_accuracy"][0]                                            # the closest samples' counts
    assert r["best"]["PA"] == pytest.approx(100 * onp.mean(right / parts))
    kept, pairs = calls["connectivity_accuracy"][0]
    assert r["best"]["CA"] == pytest.approx(100 * onp.mean((kept / pairs)[pairs > 0]))   # no contacts: left out
    assert 0 < r["best"]["rotation_error"] <= 180 and set(r["best"]) >= {"SCD", "PA", "CA", "rotation_error"}
    assert "rotation error (degrees)" in R.results_table([("x", r)]).splitlines()[0]     # eval's and train's table


# ---------------------------------------------------------------- Eq. 18: variability V_E
def test_variability_is_best_minus_worst_per_shape():
    values = onp.array([[1.0, 0.5, 0.2], [0.5, 0.5, 0.6], [0.0, 0.5, 0.4]])   # [E, B]
    # per shape (column): 1.0 - 0.0 = 1.0, 0.5 - 0.5 = 0, 0.6 - 0.2 = 0.4
    onp.testing.assert_allclose(R.variability(values), [1.0, 0.0, 0.4], atol=1e-12)


# ---------------------------------------------------------------- the paper's numbers in README and docstrings
def numbers(text):
    """The equation numbers an "Eq. 3" / "Eqs. 5-8" / "Eqs. 2, 3" mention covers."""
    out = set()
    for a, b in re.findall(r"(\d+)(?:\s*[-–]\s*(\d+))?", text):
        out |= set(range(int(a), int(b or a) + 1))
    return out


def mentioned(text):
    """Every equation number that text mentions."""
    return set().union(*[numbers(m) for m in re.findall(r"Eqs?\.\s*([\d\s,\-–]*\d)", text)])


def first_line_equations(doc):
    """The numbers named at the start of a docstring's first line ("Eq. 12: ..."), or none."""
    match = re.match(r"\s*Eqs?\.\s*([\d\s,\-–]+)", doc or "")
    return numbers(match.group(1)) if match else set()


def documented():
    """(name, docstring) of every function, class and method defined in rgl_min."""
    for name, obj in vars(R).items():
        if getattr(obj, "__module__", None) != "rgl_min" or not callable(obj):
            continue
        yield name, obj.__doc__ or ""
        if inspect.isclass(obj):
            for k, m in vars(obj).items():
                m = getattr(m, "__func__", m)
                if inspect.isfunction(m):
                    yield f"{name}.{k}", m.__doc__ or ""


def test_readme_equation_table_follows_the_paper():
    rows = re.findall(r"^\|\s*Eqs?\.\s*([\d\s,\-–]+?)\s*\|([^|]*)\|\s*`([\w.]+)`",
                      (HERE / "README.md").read_text(), re.M)
    covered = set()
    for eq, what, name in rows:
        obj = R
        for part in name.split("."):
            assert hasattr(obj, part), f"README row Eq. {eq} names {name}, which rgl_min does not have"
            obj = getattr(obj, part)
        ns = numbers(eq)
        first = ((obj.__doc__ or "").strip().splitlines() or [""])[0]
        assert ns <= mentioned(first), f"README row Eq. {eq}: {name}'s first docstring line is {first!r}"
        if len(ns) == 1:
            (n,) = ns
            assert re.search(EQUATIONS[n][1], what, re.I), f"README: Eq. {n} is {EQUATIONS[n][0]}, not {what!r}"
        covered |= ns
    assert covered == set(EQUATIONS), f"README table misses Eqs. {sorted(set(EQUATIONS) - covered)}"


def test_docstrings_name_the_equations_as_the_paper_numbers_them():
    seen = set()
    for name, doc in documented():
        assert mentioned(doc) <= set(EQUATIONS), (name, sorted(mentioned(doc)))
        ns = first_line_equations(doc)
        if len(ns) == 1:                                  # "Eq. N: ..." must be about equation N
            (n,) = ns
            assert re.search(EQUATIONS[n][1], doc, re.I), f"{name} says Eq. {n} ({EQUATIONS[n][0]}): {doc!r}"
            seen.add(n)
    assert seen >= {1, 2, 3, 4, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18}, sorted(seen)


# A symbol written just before an equation number, anywhere in the code or the README
# ("weight of L_t (Eq. 12)", "the min-of-N loss (Eq. 11)"), must carry its paper number.
SYMBOLS = {r"L_t\b": 12, r"L_r\b": 13, r"L_s\b": 15, r"L_mon\b": 11, r"min-of-N": 11, r"\bMoN\b": 11,
           r"translation loss": 12, r"rotation loss": 13, r"shape loss": 15, r"part accuracy": 16,
           r"connectivity accuracy": 17, r"\bV_E\b": 18, r"\bd_c\b": 14, r"f_concat": 9, r"f_pose": 10,
           r"f_edge": 1}


def test_symbols_beside_equation_numbers_carry_the_paper_numbers():
    texts = {"rgl_min.py": (HERE / "rgl_min.py").read_text(), "README.md": (HERE / "README.md").read_text()}
    bad = []
    for where, text in texts.items():
        for symbol, n in SYMBOLS.items():
            for m in re.finditer(symbol + r"[\w \-]{0,12}\(Eqs?\.\s*([\d\s,\-–]*\d)", text):
                if n not in numbers(m.group(1)):
                    bad.append(f"{where}: {m.group(0)!r} (the paper's {EQUATIONS[n][0]} is Eq. {n})")
    assert not bad, "\n".join(bad)


# The paper's sections as the compiled paper numbers them, transcribed once (REFERENCE.md), and the subjects a
# "§" beside them must be about: a subject's nearest "§" (within 60 characters, on its line) must cover its section.
PAPER_SECTIONS = {"3": "the method", "3.1": "graph learning backbone", "3.2": "progressive message encoding",
                  "4": "experiments", "4.1": "dataset", "4.2": "loss functions", "4.3": "evaluation metrics",
                  "4.4": "results and comparisons", "4.5": "performance with missing parts",
                  "4.6": "shape recovery from latent space", "4.7": "bounds of performance", "4.8": "ablation studies"}
SECTION_SUBJECTS = {r"missing": "4.5", r"recover": "4.6", r"Eq\. 18|bounds of": "4.7",
                    r"ablation|Tables? [234]\b": "4.8",
                    r"Table 1\b": "4.4", r"PointNet|v_i\(0\)": "3.1", r"Eqs\. 4-8|progressive encod": "3.2",
                    r"Eqs\. 1[1-5]-1[1-5]|Eqs\. 11-15": "4.2", r"Eqs\. 16-17|Eq\. 1[67]\b": "4.3"}


def section_mentions(line):
    """(position, the sections covered) of each "§3.1" / "§4.4-4.8" on a line."""
    out = []
    for m in re.finditer(r"§ ?(\d(?:\.\d)?)(?:\s*-\s*(\d\.\d))?", line):
        a, b = m.group(1), m.group(2)
        covered = {a} if not b else {f"4.{k}" for k in range(int(a[-1]), int(b[-1]) + 1)}
        covered |= {s for s in PAPER_SECTIONS if "." not in a and s.startswith(a + ".")}   # §3 holds §3.1 and §3.2
        out.append((m.start(), covered))
    return out


def test_every_section_reference_is_the_papers():
    bad = []
    for name in ("rgl_min.py", "README.md"):
        for k, line in enumerate((HERE / name).read_text().splitlines(), 1):
            mentions = section_mentions(line)
            bad += [f"{name}:{k}: § of {sorted(c)}, not a printed section" for _, c in mentions
                    if not c <= set(PAPER_SECTIONS)]
            for subject, section in SECTION_SUBJECTS.items():
                for m in re.finditer(subject, line, re.I):
                    near = min(mentions, key=lambda p: abs(p[0] - m.start()), default=None)
                    if near and abs(near[0] - m.start()) <= 60 and section not in near[1]:
                        bad.append(f"{name}:{k}: {m.group(0)!r} is §{section} ({PAPER_SECTIONS[section]}): {line}")
    assert not bad, "\n".join(bad)
    assert section_mentions("missing parts (§4.6)")[0][1] == {"4.6"}                # the check sees a wrong one


# ---------------------------------------------------------------- Parts 1-3 read alone
def part_names():
    """(names defined at the top of Parts 1-3, names defined at the top elsewhere, the Parts' syntax trees)."""
    import ast
    text = (HERE / "rgl_min.py").read_text()
    lines = text.splitlines()
    start = next(k for k, s in enumerate(lines, 1) if s.startswith("# PART 1"))
    end = next(k for k, s in enumerate(lines, 1) if s.startswith("# APPENDIX A"))
    inside, outside, trees = set(), {}, []
    for node in ast.parse(text).body:
        names = ([node.name] if isinstance(node, (ast.FunctionDef, ast.ClassDef)) else
                 [t.id for t in getattr(node, "targets", [getattr(node, "target", None)]) if isinstance(t, ast.Name)])
        if start <= node.lineno < end:
            inside |= set(names)
            trees.append(node)
        else:
            outside.update({n: node.lineno for n in names})
    return inside, outside, trees, (start, end)


def test_parts_1_to_3_reach_no_appendix_but_the_speed_ups_and_nothing_rebinds_them():
    import ast
    inside, outside, trees, (start, end) = part_names()
    reached = set()
    for tree in trees:                                   # a name bound inside a function is its own (a local)
        local = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)}
        local |= {a.arg for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.Lambda)) for a in n.args.args}
        reached |= {n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load)
                    and n.id in outside and n.id not in inside and n.id not in local}
    assert reached <= {"dense_max", "nearest_valid", "take_rows", "gru_step"}, sorted(reached)
    assert {"dense_max", "nearest_valid", "take_rows", "gru_step"} <= reached      # the check sees them
    rebound = {n: k for n, k in outside.items() if n in inside and not start <= k < end}
    assert not rebound, f"appendix lines rebind Part 1-3 names: {rebound}"
    text = (HERE / "rgl_min.py").read_text()
    for name in inside:                                  # no attribute or item written into a Part 1-3 name later
        assert not re.search(rf"^{name}(\.\w+|\[[^]]+\])\s*=", text, re.M), name
    assert end - start <= 640, f"Parts 1-3 run {end - start} lines (at most 640)"


# ---------------------------------------------------------------- data: layout, safety, validation
@pytest.fixture(scope="session")
def data_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("data")
    R.write_dataset(out, seed=3, counts={"Chair": 10, "Table": 3, "Lamp": 3})
    return out


def generated(sid, cat="Chair", seed=3):
    return R.shape_record(*R.MAKERS[cat](onp.random.default_rng([seed, sid])))


def test_round_trip_gives_back_every_field(data_dir):
    shapes = R.load_split(data_dir, "Chair", "train") + R.load_split(data_dir, "Chair", "test")
    assert len(shapes) >= 8
    for s in shapes[:3]:
        rec, contacts = generated(s["shape_id"])
        for k in ("part_pcs", "part_poses"):
            onp.testing.assert_array_equal(s[k], rec[k])
        assert list(s["part_ids"]) == rec["part_ids"] and list(s["geo_part_ids"]) == rec["geo_part_ids"]
        onp.testing.assert_array_equal(s["contact_points"], contacts)
    raw = onp.load(data_dir / "shape_data" / "0_level3.npy", allow_pickle=True).item()  # trusted: ours
    assert isinstance(raw["part_ids"], list) and raw["part_pcs"].shape[1:] == (1000, 3)


def test_same_seed_same_bytes(tmp_path, data_dir):
    R.write_dataset(tmp_path, seed=3, counts={"Chair": 10, "Table": 3, "Lamp": 3})
    for f in data_dir.rglob("*.npy"):
        assert (tmp_path / f.relative_to(data_dir)).read_bytes() == f.read_bytes()


def test_canonical_parts_placed_by_their_poses_give_back_the_world_points():
    rng = onp.random.default_rng(0)
    world, _ = R.make_chair(rng)
    for pts in world:
        canon, pose = R.canonicalize_part(pts)
        onp.testing.assert_allclose(R.transform(pose, canon), pts, atol=1e-5)
        assert abs(onp.linalg.norm(pose[3:]) - 1) < 1e-9
        assert onp.linalg.det(R.quat_to_matrix(pose[3:])) > 0.999          # right-handed
        onp.testing.assert_allclose(canon.max(0) + canon.min(0), 0, atol=1e-9)  # box-centred


def test_ground_truth_scores_full_marks(data_dir):
    shapes = R.load_split(data_dir, "Chair", "train")
    b = R.make_batch(shapes)
    gt, pcs, valid = b["part_poses"], b["part_pcs"], b["part_valids"]
    onp.testing.assert_array_equal(R.part_accuracy(R.part_correct(gt, gt, pcs, valid).sum(1), valid.sum(1)), 1)
    kept, pairs = R.contact_counts(gt, b["contact_points"], valid)
    assert onp.all(kept == pairs) and pairs.min() > 0
    onp.testing.assert_array_equal(R.connectivity_accuracy(kept, pairs), 1)
    onp.testing.assert_allclose(R.rotation_error(gt, gt), 0, atol=1e-5)
    assert onp.all(R.shape_loss(gt, gt, pcs, valid) == 0)


def test_synthetic_shapes_vary_and_the_mean_pose_predictor_fails():
    shapes = R.load_split(R.DATA_SAMPLE, "Chair", "train")
    test = R.load_split(R.DATA_SAMPLE, "Chair", "test")
    counts = [len(s["part_pcs"]) for s in shapes + test]
    assert min(counts) <= 7 and max(counts) >= 12
    mean = R.evaluate(None, test, R.Config.tiny(), predict=lambda b: R.mean_pose_baseline(shapes, b))
    assert mean["single"]["PA"] < 30


def test_data_sample_is_small_and_complete():
    files = [f for f in R.DATA_SAMPLE.rglob("*") if f.is_file()]
    assert sum(f.stat().st_size for f in files) < 12 * 2 ** 20
    for cat in ("Chair", "Table", "Lamp"):
        for split in ("train", "val", "test"):
            assert (R.DATA_SAMPLE / f"{cat}.{split}.npy").is_file()


class Boom:
    """A pickle payload that would create a marker file when unpickled."""
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_crafted_pickle_is_refused_before_it_runs(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.npy"
    evil = onp.empty((), dtype=object)
    evil[()] = {"part_pcs": Boom(marker)}
    onp.save(path, evil, allow_pickle=True)        # writing it is how an attacker would
    assert not marker.exists()
    with pytest.raises(R.DataError, match="refused to unpickle"):
        R.read_npy(path)
    assert not marker.exists()


class Reduce:
    """Pickles as the call fn(*args): how a crafted file smuggles in a constructor call."""
    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return (self.fn, self.args)


def crafted_npy(path, payload):
    """A .npy object-array file whose pickle is exactly `payload` (never unpickled here),
    or the bytes `payload`."""
    head = io.BytesIO()
    onp.lib.format.write_array_header_1_0(head, {"descr": "|O", "fortran_order": False, "shape": ()})
    path.write_bytes(head.getvalue() + (payload if isinstance(payload, bytes) else pickle.dumps(payload, protocol=4)))
    return path


@pytest.mark.parametrize("payload, what", [
    (Reduce(onp.ndarray, (3,), onp.dtype("O"), b"A" * 24), "numpy.ndarray"),   # fake object pointers
    (Reduce(onp.dtype, "V8"), "dtype 'V8'"),                                     # raw memory fields
    ({"part_ids": Reduce(onp.dtype, "f8", False, True)}, None),                  # harmless: allowed
])
def test_numpy_pickle_exploits_are_refused(tmp_path, payload, what):
    path = crafted_npy(tmp_path / "x.npy", payload)
    if what is None:
        assert R.read_npy(path)["part_ids"] == onp.dtype("f8")
    else:
        with pytest.raises(R.DataError, match="refused|not callable"):
            R.read_npy(path)


def broken_copy(data_dir, tmp_path, change):
    """A one-shape copy of the data (shape 0) with change(dict, contacts) applied."""
    for sub in ("shape_data", "contact_points"):
        (tmp_path / sub).mkdir()
    raw = onp.load(data_dir / "shape_data" / "0_level3.npy", allow_pickle=True).item()
    con = onp.load(data_dir / "contact_points" / "pairs_with_contact_points_0_level3.npy")
    con = change(raw, con)
    onp.save(tmp_path / "shape_data" / "0_level3.npy", raw)
    onp.save(tmp_path / "contact_points" / "pairs_with_contact_points_0_level3.npy", con)
    onp.save(tmp_path / "Chair.train.npy", onp.array([0]))
    return tmp_path


def setter(key, fn):
    def change(raw, con):
        raw[key] = fn(raw[key])
        return con
    return change


@pytest.mark.parametrize("change, message", [
    (setter("part_poses", lambda a: a[:-1]), "'part_poses': expected .* parts"),
    (setter("part_pcs", lambda a: a[..., :2]), r"'part_pcs': expected shape \(P, N, 3\)"),
    (setter("part_pcs", lambda a: onp.where(onp.arange(a.size).reshape(a.shape) == 5, onp.nan, a)), "NaN or inf"),
    (setter("part_poses", lambda a: onp.concatenate([a[:, :3], a[:, 3:] * 1.1], 1)), "unit quaternions"),
    (setter("part_pcs", lambda a: a[:1]), "at least 2 parts"),
    (lambda raw, con: onp.where(con == 1, 2.0, con), r"flags in \{0, 1\}"),
    (lambda raw, con: con[:-1], r"'contact_points': expected shape"),
    (setter("part_pcs", lambda a: a[:, :0]), r"'part_pcs': expected shape \(P, N, 3\)"),
    (setter("geo_part_ids", lambda a: [g + 0.5 for g in a]), "'geo_part_ids': expected integer ids"),
    (setter("part_ids", lambda a: [[1, 2]] + a[1:]), "'part_ids': expected an array"),
    (lambda raw, con: raw.pop("part_ids") is not None and con, "'part_ids': expected the field to be present"),
])
def test_each_validation_error_names_file_and_field(data_dir, tmp_path, change, message):
    bad = broken_copy(data_dir, tmp_path, change)
    with pytest.raises(R.DataError, match=message) as err:
        R.load_split(bad, "Chair", "train")
    assert "0_level3.npy" in str(err.value)
    assert R.load_split(bad, "Chair", "train", skip_bad=True) == []


def test_near_unit_quaternions_are_renormalised_and_reported(data_dir, tmp_path, capsys):
    bad = broken_copy(data_dir, tmp_path, setter(
        "part_poses", lambda a: onp.concatenate([a[:, :3], a[:, 3:] * 1.0005], 1)))
    (shape,) = R.load_split(bad, "Chair", "train")
    onp.testing.assert_allclose(onp.linalg.norm(shape["part_poses"][:, 3:], axis=1), 1, atol=1e-12)
    assert "renormalised" in capsys.readouterr().out


def test_missing_files_and_unknown_split_are_clear(data_dir, tmp_path):
    with pytest.raises(R.DataError, match="Chair.train, Chair.val"):
        R.load_split(data_dir, "Chair", "training")
    with pytest.raises(R.DataError, match="Sofa.test"):
        R.load_split(data_dir, "Sofa", "test")
    bad = broken_copy(data_dir, tmp_path, lambda raw, con: con)
    (bad / "shape_data" / "0_level3.npy").unlink()
    with pytest.raises(R.DataError, match="0_level3.npy: file not found"):
        R.load_split(bad, "Chair", "train")


def test_too_many_parts_are_skipped_and_counted(data_dir, capsys):
    shapes = R.load_split(data_dir, "Chair", "train", max_parts=8)
    assert all(len(s["part_pcs"]) <= 8 for s in shapes)
    assert "skipped with more than 8 parts" in capsys.readouterr().out


# ---------------------------------------------------------------- data: part orders, missing parts, batches
def test_orders_are_permutations(data_dir):
    shape = R.load_split(data_dir, "Chair", "train")[0]
    P = len(shape["part_pcs"])
    for method in R.ORDERS:
        perm = R.order_parts(shape, method, seed=1)
        assert sorted(perm) == list(range(P)), method
    onp.testing.assert_array_equal(R.order_parts(shape, "stored"), onp.arange(P))
    heights = shape["part_poses"][R.order_parts(shape, "top-down"), 1]
    assert onp.all(onp.diff(heights) <= 0)
    with pytest.raises(ValueError):
        R.order_parts(shape, "alphabetical")


def hand_shape(sizes, geo):
    """Parts that are boxes of the given sizes (one corner each at 0 and one at `size`)."""
    pcs = onp.stack([onp.array([[0, 0, 0], [s, s, s], [0, s, 0]]) for s in sizes], 0).astype(float)
    P = len(sizes)
    return {"part_pcs": pcs, "part_poses": onp.tile([0, 0, 0, 1, 0, 0, 0.], (P, 1)),
            "part_ids": onp.zeros(P, int), "geo_part_ids": onp.array(geo),
            "contact_points": onp.zeros((P, P, 4)), "shape_id": 7}


def test_drop_smallest_parts_removes_whole_groups_smallest_first():
    shape = hand_shape([1.0, 0.2, 0.2, 0.3, 0.5, 0.25], [0, 1, 1, 2, 3, 1])   # group 1 min 0.2
    kept = R.drop_smallest_parts(shape, 0.3)        # 1.8 parts: group 1 (3 parts) goes whole
    onp.testing.assert_array_equal(kept["part_pcs"][:, 1, 0], [1.0, 0.3, 0.5])
    kept = R.drop_smallest_parts(shape, 0.6)        # 3.6 parts: then group 2 as well
    onp.testing.assert_array_equal(kept["part_pcs"][:, 1, 0], [1.0, 0.5])
    kept = R.drop_smallest_parts(shape, 0.9)        # never fewer than 2 parts
    assert len(kept["part_pcs"]) == 2
    assert len(R.drop_smallest_parts(shape, 0.0)["part_pcs"]) == 6


def test_make_batch_pads_and_builds_instance_labels(data_dir):
    shapes = R.load_split(data_dir, "Chair", "train")[:3]
    b = R.make_batch(shapes)
    P = max(len(s["part_pcs"]) for s in shapes)
    assert b["part_pcs"].shape[:2] == (3, P) and b["instance_onehot"].shape == (3, P, 20)
    for k, s in enumerate(shapes):
        n = len(s["part_pcs"])
        assert b["part_valids"][k].sum() == n and b["instance_onehot"][k, n:].sum() == 0
        legs = onp.flatnonzero(s["geo_part_ids"] == s["geo_part_ids"][s["part_ids"] == 2][0])
        onp.testing.assert_array_equal(b["instance_onehot"][k, legs].argmax(1), onp.arange(len(legs)))
        assert any(bb == k and list(idx) == list(legs) for bb, idx in b["groups"])


# ---------------------------------------------------------------- training, checkpoints, resume
@pytest.fixture(scope="session")
def small_batch(data_dir):
    shapes = R.load_split(data_dir, "Chair", "train", n_points=64)[:3]
    return R.make_batch(shapes)


@pytest.fixture(scope="session")
def micro_data(data_dir):
    return R.load_split(data_dir, "Chair", "train", n_points=MICRO.n_points)


MICRO_TRAIN = dataclasses.replace(MICRO, max_parts=20, batch_size=4, mon=2, steps=30, lr=3e-3)


def test_thirty_steps_lower_the_loss(micro_data, tmp_path):
    _, history = R.run_training(MICRO_TRAIN, micro_data, [], tmp_path, seed=0, log_every=100)
    losses = onp.array(history["train"])[:, 1]
    assert len(losses) == 30 and losses[-10:].mean() < 0.8 * losses[:10].mean()


def test_checkpoint_round_trip_and_interrupted_resume(micro_data, tmp_path):
    config = dataclasses.replace(MICRO_TRAIN, steps=8)
    whole, _ = R.run_training(config, micro_data, [], tmp_path / "a", seed=1, log_every=100)

    def stop(step, state):
        if step == 5:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        R.run_training(config, micro_data, [], tmp_path / "b", seed=1, on_step=stop, log_every=100)
    params, opt, _, saved, history = R.load_checkpoint(tmp_path / "b" / "checkpoint.npz")
    assert opt["step"] == 5 and saved == config and len(history["train"]) == 5
    resumed, _ = R.run_training(config, micro_data, [], tmp_path / "b", seed=1, resume=True, log_every=100)
    for a, b in zip(R.flatten(whole)[0], R.flatten(resumed)[0]):
        assert a == b
    with pytest.raises(R.DataError, match="hidden_dim"):
        R.run_training(dataclasses.replace(config, hidden_dim=9), micro_data, [], tmp_path / "b", resume=True)


def test_ctrl_c_in_the_middle_of_a_step_resumes_exactly(micro_data, tmp_path, monkeypatch):
    config = dataclasses.replace(MICRO_TRAIN, steps=6)
    whole, _ = R.run_training(config, micro_data, [], tmp_path / "a", seed=2, log_every=100)
    calls, real = [], R.mon_loss

    def interrupted(*args, **kw):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(*args, **kw)
    monkeypatch.setattr(R, "mon_loss", interrupted)
    with pytest.raises(KeyboardInterrupt):
        R.run_training(config, micro_data, [], tmp_path / "b", seed=2, log_every=100)
    monkeypatch.setattr(R, "mon_loss", real)
    assert R.load_checkpoint(tmp_path / "b" / "checkpoint.npz")[1]["step"] == 3
    resumed, _ = R.run_training(config, micro_data, [], tmp_path / "b", seed=2, resume=True, log_every=100)
    onp.testing.assert_array_equal(R.flatten(whole)[0], R.flatten(resumed)[0])
    with pytest.raises(R.DataError, match="seed"):
        R.run_training(config, micro_data, [], tmp_path / "b", seed=3, resume=True, log_every=100)


def test_metrics_match_equivalent_parts_first(small_batch):
    b = small_batch
    shape, legs = b["groups"][0]
    swapped = b["part_poses"].copy()
    swapped[shape, legs] = b["part_poses"][shape, onp.roll(legs, 1)]
    m = R.sample_metrics(swapped[None], b, R.Config.tiny())
    assert onp.all(m["right"] == m["parts"]) and onp.allclose(m["scd"], 0)


@pytest.mark.filterwarnings("error")                    # no overflow, no gradient of a constant
def test_nan_loss_stops_with_the_step_and_keeps_a_checkpoint(micro_data, tmp_path):
    bad = [{**s, "part_poses": s["part_poses"] * onp.nan} for s in micro_data]
    with pytest.raises(FloatingPointError, match="step 1: the loss went non-finite"):
        R.run_training(MICRO_TRAIN, bad, [], tmp_path, log_every=100)
    assert R.load_checkpoint(tmp_path / "checkpoint.npz")[1]["step"] == 0


# ---------------------------------------------------------------- the command line
def test_command_line_train_eval_plot_export(data_dir, tmp_path, capsys):
    out = tmp_path / "run"
    common = ["--data-dir", str(data_dir)]
    assert R.main(["train", "--tiny", "--steps", "3", "--batch-size", "2", "--out", str(out)] + common) == 0
    printed = capsys.readouterr().out
    assert "| RGL-NET (trained) |" in printed and "mean pose per position" in printed
    for name in ("config.json", "checkpoint.npz", "metrics.json", "loss.png", "assembly.png"):
        assert (out / name).stat().st_size > 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["results"]["RGL-NET (trained)"]["shapes"] == len(R.load_split(data_dir, "Chair", "test"))
    ckpt = str(out / "checkpoint.npz")
    assert R.main(["eval", "--ckpt", ckpt, "--samples", "2", "--protocol", "release"] + common) == 2
    assert "fewer than one batch of 4 (drop_last)" in capsys.readouterr().err     # 2 test shapes
    release = ["--protocol", "release", "--eval-batch", "2"]
    assert R.main(["eval", "--ckpt", ckpt, "--samples", "2"] + release + common) == 0
    printed = capsys.readouterr().out
    assert "| best of 2 |" in printed and "2 of 2 shapes scored in batches of 2 (drop_last" in printed
    assert json.loads((out / "eval_Chair_test_release.json").read_text())["protocol"] == "release"
    for image, start in (("p.png", b"\x89PNG"), ("p.jpg", b"\xff\xd8\xff")):        # the format the suffix names
        assert R.main(["plot", "--ckpt", ckpt, "--shape", "0", "--out", str(tmp_path / image)] + common) == 0
        assert (tmp_path / image).read_bytes().startswith(start)
    assert R.main(["export", "--shape", "0", "--out", str(tmp_path / "s.ply")] + common) == 0
    assert (tmp_path / "s.ply").read_text().startswith("ply\nformat ascii 1.0")
    assert R.main(["eval", "--ckpt", ckpt, "--split", "nope"] + common) == 2
    assert "no such category/split" in capsys.readouterr().err


def test_figures_and_tables_say_what_they_show(data_dir, micro_data, tmp_path, monkeypatch, capsys):
    figs, real = {}, R.save_figure
    keep = lambda fig, path: figs.update({pathlib.Path(path).name: fig}) or real(fig, path)
    monkeypatch.setattr(R, "save_figure", keep)
    out, common = tmp_path / "run", ["--data-dir", str(data_dir)]
    assert R.main(["train", "--tiny", "--model", "dgl", "--steps", "3", "--batch-size", "2", "--out", str(out)]
                  + common) == 0
    printed = capsys.readouterr().out
    pa = json.loads((out / "metrics.json").read_text())["results"]["B-DGL (trained)"]["best"]["PA"]
    assert "| model | SCD (shape Chamfer distance) |" in printed and "| B-DGL (untrained) |" in printed
    test = R.load_split(data_dir, "Chair", "test")
    assert figs["assembly.png"]._suptitle.get_text() == (
        f"B-DGL after 3 training steps, Chair: test PA {pa:.1f}% over {len(test)} shapes (Eq. 16, each shape's best "
        f"of 10 samples)\nbelow: {len(test)} of them, one sample each, with its own PA")        # what is drawn, scored
    first = [ax.get_title() for ax in figs["assembly.png"].axes[::3]]         # each row: input, one sample, truth
    assert first == [f"test shape {k + 1} of {len(test)} (id {s['shape_id']})\ninput parts" for k, s in enumerate(test)]
    assert re.fullmatch(r"one sample: PA \d+%", figs["assembly.png"].axes[1].get_title())
    assert figs["loss.png"].axes[0].get_ylabel() == "loss of one noise sample (N = 1)"
    assert figs["loss.png"].axes[0].get_legend_handles_labels()[1] == ["train (per step)", "validation"]  # no mean of 1
    losses = {"train": [[k, 1.0 / k] for k in range(1, 41)], "val": []}
    R.plot_losses(tmp_path / "l.png", losses, MICRO_TRAIN, "t")
    assert figs["l.png"].axes[0].get_ylabel() == "min-of-N loss (Eq. 11), N = 2"
    assert figs["l.png"].axes[0].get_legend_handles_labels()[1] == ["train (per step)", "train (mean of 2 steps)"]
    train_ids, sid = list(onp.load(data_dir / "Chair.train.npy")), micro_data[1]["shape_id"]
    assert R.main(["plot", "--ckpt", str(out / "checkpoint.npz"), "--shape", str(sid)] + common) == 0
    label = f"train shape {train_ids.index(sid) + 1} of {len(train_ids)} (id {sid})"
    assert capsys.readouterr().out.endswith(f"progress_{sid}.png: Chair {label}\n")
    assert figs[f"progress_{sid}.png"]._suptitle.get_text() == "B-DGL after 3 training steps, Chair: one noise sample"
    assert figs[f"progress_{sid}.png"].axes[0].get_title() == f"{label}\nT(0) = identity"
    assert re.fullmatch(r"T\(5\): PA \d+%", figs[f"progress_{sid}.png"].axes[5].get_title())
    params = R.init_params(MICRO_TRAIN)
    for flat, scale in ((False, 10.0), (True, 0.0)):          # 0: f_rel's output layer gives sigmoid(b) to all
        for it in params["iters"][1:]:
            it["f_rel"][-1]["W"] = scale * it["f_rel"][-1]["W"]
        R.plot_weights(tmp_path / "w.png", params, micro_data[0], MICRO_TRAIN, "Chair")
        titles = [ax.get_title() for ax in figs["w.png"].axes[:2]]
        assert all(t.endswith("\nflat: f_rel gives every pair the same weight") == flat for t in titles), titles
        assert titles[0].startswith(f"train shape 1 of 7 (id {micro_data[0]['shape_id']}), t = 1 (at t = 0 every "
                                    "w_ij = 1)\nrelation weights w_ij (Eq. 3) from ")
        assert figs["w.png"].axes[-1].get_ylabel() == "share of part i's attention, relative to uniform"  # colour bar
        shown = [onp.asarray(ax.get_images()[0].get_array()) for ax in figs["w.png"].axes[:2]]
        n = len(micro_data[0]["part_ids"])
        assert all(a.shape == (n, n) and onp.allclose(a.mean(-1), 1) for a in shown)      # each row as Eq. 2 weighs it
        assert all(onp.allclose(a, 1) == flat for a in shown)


def test_plot_refuses_what_it_cannot_draw(tmp_path, data_dir, micro_data, capsys):
    sid = micro_data[0]["shape_id"]
    for name, config in (("variant", dataclasses.replace(MICRO_TRAIN, variant=("no_graph",))),
                         ("points", dataclasses.replace(MICRO_TRAIN, n_points=5000))):   # parts have 1,000 points
        flat = R.flatten(R.init_params(config))[0]
        ckpt = tmp_path / f"{name}.npz"
        R.save_checkpoint(ckpt, flat, R.adam_init(flat), {"seed": 0}, config, {"train": [], "val": []})
        common = ["plot", "--ckpt", ckpt, "--data-dir", data_dir, "--shape", sid, "--out", tmp_path / "p.png"]
        code, err = cli(common + (["--weights"] if name == "variant" else []), capsys)     # points: any plot
        want = ("RGL-NET, the paper's or the release's" if name == "variant"
                else "at least n_points = 5000 points per part")
        assert code == 2 and want in err and "found" in err, err
    ckpt = tmp_path / "variant.npz"
    assert R.main(["plot", "--ckpt", str(ckpt), "--data-dir", str(data_dir), "--shape", str(sid),
                   "--out", str(tmp_path / "v.png")]) == 0                   # a variant's progress is drawn
    assert (tmp_path / "v.png").read_bytes()[:4] == b"\x89PNG"


README_SKIPS = {"pip install": "installs the packages, which this interpreter has", "python -m pytest": "these tests",
                "/path/to/": "needs the prepared PartNet data", "sbatch": "needs a SLURM cluster",
                "--full": "every section: the experiments tests run each", "bench --spread": "85 train --tiny runs: "
                "its tests run shortened ones"}
SHORTER = {"train": ["--steps", "2"], "make-data": ["--counts", "Chair=3"],   # appended to the README's flags, and
           "experiments": ["--seeds", "1", "--steps", "1", "--workers", "1"]}   # --data-dir: one train shape each


def test_the_readme_commands_run_in_order(tmp_path, monkeypatch, capsys):
    """Every command of the README's bash blocks, in the README's order, in a fresh folder (runs/ made there),
    shortened where a flag allows (SHORTER); those README_SKIPS names are skipped, for the reason it gives."""
    data_dir = tmp_path / "data"
    R.write_dataset(data_dir, seed=0, counts={"Chair": 3, "Table": 3, "Lamp": 3})    # 1 train, val, test shape each
    monkeypatch.chdir(tmp_path)
    blocks = re.findall(r"^```bash\n(.*?)^```", (HERE / "README.md").read_text(), re.M | re.S)
    lines = [line.split("#")[0].strip() for block in blocks for line in block.splitlines()]
    ran = []
    for line in filter(None, lines):
        if any(k in line for k in README_SKIPS):
            continue
        assert line.startswith("python rgl_min.py "), line
        argv = shlex.split(line)[2:]
        argv += SHORTER.get(argv[0], []) + ["--data-dir", str(data_dir)] * (argv[0] in ("train", "experiments"))
        try:
            code = R.main(argv)
        except SystemExit as stop:                            # --help
            code = stop.code
        err = capsys.readouterr().err
        assert code == 0 and "Traceback" not in err, (line, err)
        ran.append(argv[0])
    assert {"train", "explain", "eval", "plot", "make-data", "export", "experiments"} <= set(ran) and len(ran) >= 12
    assert all((tmp_path / "runs" / run / "checkpoint.npz").is_file() for run in ("chair_tiny",
                                                                                  "chair_tiny_recipe-release"))


def test_each_run_has_its_own_default_folder(tmp_path, monkeypatch):
    folder = lambda argv: R.run_folder(R.parser().parse_args(["train"] + argv))
    assert folder(["--tiny"]) == pathlib.Path("runs/chair_tiny") and folder([]) == pathlib.Path("runs/chair")
    assert folder(["--tiny", "--recipe", "release", "--steps", "5", "--out", "x"]) == pathlib.Path(
        "runs/chair_tiny_recipe-release")                   # --out given: not used; --steps: never named
    assert folder(["--tiny", "--category", "Lamp", "--no-graph", "--lr", "0.01", "--no-rot-loss", "--seed", "0",
                   "--lr-decay", "0.5", "--decoupled-decay", "--directions", "forward", "--seed", "2"]) == pathlib.Path(
        "runs/lamp_tiny_seed-2_lr-0.01_lr-decay-0.5_directions-forward_no-graph_decoupled-decay_no-rot-loss")


def test_the_paper_size_network_on_the_sample_data_is_refused_unless_insisted(tmp_path, monkeypatch, capsys):
    code, err = cli(["train", "--out", tmp_path / "run"], capsys)
    assert code == 2 and err == (f"error: --data-dir {R.DATA_SAMPLE}: data_sample/ is for --tiny; the paper-size "
                                 "network trains on the prepared PartNet data (--data-dir /path/to/partnet_prepared, "
                                 "README) or, insisting, here with --paper-size-on-sample")
    assert not (tmp_path / "run").exists()
    fields = [(f.name, object, dataclasses.field(default=getattr(MICRO_TRAIN, f.name)))   # Config() is MICRO_TRAIN
              for f in dataclasses.fields(R.Config)]
    monkeypatch.setattr(R, "Config", dataclasses.make_dataclass("Config", fields, bases=(R.Config,), frozen=True))
    def load_splits(args, config, splits):                   # past the refusal: the data would load now
        raise R.DataError(f"loading {args.data_dir}")
    monkeypatch.setattr(R, "load_splits", load_splits)
    assert cli(["train", "--paper-size-on-sample", "--out", tmp_path / "run"], capsys) == (
        2, f"error: loading {R.DATA_SAMPLE}")


def test_part_sym_flags_mirror_planes_of_the_canonical_frame():
    rng = onp.random.default_rng(9)
    box = rng.uniform(-1, 1, size=(4000, 3)) * [0.5, 0.2, 0.1]                  # symmetric across x, y and z = 0
    onp.testing.assert_array_equal(R.part_sym(box), [1, 1, 1])
    u = rng.uniform(0, 1, size=(4000, 3))
    wedge = onp.stack([u[:, 0], u[:, 0] * u[:, 1], (u[:, 2] - 0.5) * 0.1], 1)   # 0 <= y <= x: no x or y mirror
    onp.testing.assert_array_equal(R.part_sym(wedge - (wedge.max(0) + wedge.min(0)) / 2), [0, 0, 1])


# ---------------------------------------------------------------- nothing crashes, nothing is lost
import resource
import subprocess
import sys

ROOT = pathlib.Path(R.__file__).resolve().parent


class Built:
    """Pickles as fn(*args), then BUILD with state: how a crafted file sets an array's state."""
    def __init__(self, fn, args, state):
        self.reduced = (fn, args, state)

    def __reduce__(self):
        return self.reduced


def python(code, timeout=60, **kw):
    """Run code in a fresh interpreter (1 BLAS thread, at most 3 GB): a crash or a memory
    blow-up fails the test instead of killing pytest."""
    limit = lambda: resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))
    env = {**R.os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, preexec_fn=limit, env=env, **kw)


NESTED = b"\x85" * 200000                          # TUPLE1 200,000 times: a tuple 200,000 deep
LEVELS = b"".join(b"](" + bytes([104, k]) * 30 + b"e\x940" for k in range(5))   # [L_k] * 30, memoised
CRASH_FILES = [          # (the pickle after the .npy header, the refusal it must get)
    (Built(onp._core.multiarray._reconstruct, (onp.ndarray, (0,), b"b"), (1, (), onp.dtype("O"), False, [])),
     "an array state other than numeric data"),                        # numpy reads item 0 unchecked
    (b"\x80\x04})" + NESTED + b"K\x01s.", "a dict key that is not a string"),   # recursive hashing
    (b"\x80\x04}\x8c\x01a)" + NESTED + b"s.", "containers nested deeper than 32"),
    (b"\x80\x04}\x8c\x08part_pcs](" + b"K\x00" * 30 + b"e\x940" + LEVELS + b"h\x05s.",
     "more elements than the file's"),                        # 30^6 ints once copied
    (b"\x80\x04}\x8c\x01a]\x94h\x00as.", "containers nested deeper than 32"),     # a list holding itself
    (b"\x80\x04}\x8c\x01aK\x01K\x02K\x03s.", "a dict key that is not a string"),   # mixed key types
]


def test_crash_and_bomb_files_are_refused_quickly_and_skipped(data_dir, tmp_path):
    bad = broken_copy(data_dir, tmp_path, lambda raw, con: con)         # shape 0 is good
    for sid, (payload, _) in enumerate(CRASH_FILES, 1):
        crafted_npy(bad / "shape_data" / f"{sid}_level3.npy", payload)
    onp.save(bad / "Chair.train.npy", onp.arange(len(CRASH_FILES) + 1))
    run = python(f"import rgl_min as R, time; t = time.time(); "
                 f"print(len(R.load_split({str(bad)!r}, 'Chair', 'train', skip_bad=True)), time.time() - t)")
    assert run.returncode == 0, run.stderr[-2000:]
    *skipped, last = run.stdout.splitlines()
    assert last.split()[0] == "1" and float(last.split()[1]) < 10
    for sid, (_, message) in enumerate(CRASH_FILES, 1):
        assert any(f"{sid}_level3.npy: refused to unpickle {message}" in line for line in skipped), sid


@pytest.fixture(scope="session")
def micro_run(tmp_path_factory, micro_data):
    """A finished 2-step MICRO run: its folder (checkpoint.npz, config.json)."""
    out = tmp_path_factory.mktemp("micro_run")
    R.run_training(dataclasses.replace(MICRO_TRAIN, steps=2), micro_data, [], out, log_every=100)
    return out


def cli(argv, capsys):
    """Exit code and the last line on stderr of the command line (argparse exits)."""
    try:
        code = R.main([str(a) for a in argv])
    except SystemExit as stop:
        code = stop.code
    except KeyboardInterrupt:                                  # would stop pytest itself
        code = "KeyboardInterrupt escaped main"
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err.strip().splitlines()[-1]


def test_a_folder_holding_a_run_is_refused_and_a_refused_resume_writes_nothing(micro_run, data_dir, capsys):
    before = {f.name: f.read_bytes() for f in micro_run.iterdir()}
    assert cli(["train", "--tiny", "--out", micro_run, "--data-dir", data_dir], capsys) == (
        2, f"error: --out {micro_run}: holds a run (checkpoint.npz); --resume continues it, --overwrite replaces it, "
           "--out another folder keeps it")
    code, err = cli(["train", "--tiny", "--resume", "--out", micro_run, "--data-dir", data_dir], capsys)
    assert code == 2 and "checkpoint.npz: field 'config': expected the same config as this run" in err
    assert {f.name: f.read_bytes() for f in micro_run.iterdir()} == before


def test_a_missing_package_is_one_line_naming_the_install_command(tmp_path):
    """Run as a script without numpy (autograd, scipy: the same imports), or without matplotlib (imported for the
    figures, before training starts): one line naming the package and `pip install -r requirements.txt`, exit 2;
    `import rgl_min` still raises ModuleNotFoundError, for a program to handle."""
    for package, argv in (("numpy", ["train", "--tiny"]), ("matplotlib", ["train", "--tiny", "--out", str(tmp_path)])):
        run = python(f"import sys, runpy; sys.modules[{package!r}] = None; sys.argv = ['rgl_min.py'] + {argv!r}; "
                     "runpy.run_path('rgl_min.py', run_name='__main__')")
        assert (run.returncode, run.stdout, run.stderr) == (2, "", R.MISSING.format(package) + "\n")
        assert "pip install -r requirements.txt" in R.MISSING and not list(tmp_path.iterdir())
    run = python("import sys; sys.modules['scipy'] = None; import rgl_min")
    assert run.returncode == 1 and run.stderr.splitlines()[-1].startswith("ModuleNotFoundError")


def test_a_signal_while_a_checkpoint_is_written_waits_for_the_write(data_dir, tmp_path):
    """SIGTERM then SIGINT arrive inside the periodic save of step 3: the save completes, then
    the run stops as on Ctrl-C with a consistent checkpoint (a subprocess: a lost signal
    would kill it, not pytest)."""
    run = python(f"""
import os, signal, dataclasses, rgl_min as R
config = R.Config.tiny(n_points=16, pointnet_widths=(8,), feat_dim=6, hidden_dim=7, edge_widths=(5,),
                       feat_widths=(5, 4), rel_widths=(3,), pose_width=6, noise_dim=3, steps=9)
shapes = R.load_split({str(data_dir)!r}, "Chair", "train", n_points=16)
real = R.atomic_write
def write(path, fn):
    if path.name == "checkpoint.npz":
        os.kill(os.getpid(), signal.SIGTERM); os.kill(os.getpid(), signal.SIGINT)
    real(path, fn)
R.atomic_write = write
try:
    R.run_training(config, shapes, [], {str(tmp_path)!r}, save_every=3, log_every=100)
except KeyboardInterrupt:
    _, opt, _, _, history = R.load_checkpoint({str(tmp_path / "checkpoint.npz")!r})
    print("stopped", opt["step"], len(history["train"]))
""")
    assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr[-2000:]
    assert run.stdout.splitlines()[-2:] == [
        f"interrupted at step 3: checkpoint written to {tmp_path / 'checkpoint.npz'}; continue with --resume",
        "stopped 3 3"]
    assert sorted(f.name for f in tmp_path.iterdir()) == ["checkpoint.npz", "config.json"]


def test_a_signal_during_a_threaded_k_d_tree_query_waits_for_its_threads():
    """A KeyboardInterrupt raised while scipy joins its query threads left them running, and at exit
    they read the freed tree (a segfault); the signal now waits for the query to finish."""
    run = python("""
import os, signal, threading, numpy as onp, rgl_min as R
x = onp.random.default_rng(0).normal(size=(4, 100000, 3))        # 800,000 points: threaded queries of 1 s
for wait in (0.3, 0.8):                             # without the hold: threads left running, a segfault
    threading.Timer(wait, os.kill, (os.getpid(), signal.SIGINT)).start()
    try:
        while True:
            R.chamfer(x, x + 0.01)
    except KeyboardInterrupt:
        print([t.name for t in threading.enumerate() if "_thread_func" in t.name])
""")
    assert run.returncode == 0 and run.stdout == "[]\n" * 2, (run.returncode, run.stdout, run.stderr[-2000:])


def test_a_signal_while_the_modules_load_exits_130_without_a_traceback():
    for stop in (R.signal.SIGINT, R.signal.SIGTERM):
        p = subprocess.Popen([sys.executable, "rgl_min.py", "train", "--tiny"], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        caught = lambda: int(re.search(r"SigCgt:\s*(\w+)", pathlib.Path(f"/proc/{p.pid}/status").read_text())[1], 16)
        while not caught() >> (R.signal.SIGTERM - 1) & 1:       # until the file's first lines ran (imports: ~1 s)
            R.time.sleep(0.01)
        p.send_signal(stop)
        out, err = p.communicate(timeout=60)
        assert p.returncode == 130 and "Traceback" not in err and out == "", (stop, p.returncode, out, err)


def test_a_signal_recorded_while_the_modules_loaded_stops_the_command(data_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(R, "STOPPED", [R.signal.SIGINT])
    assert cli(["train", "--tiny", "--data-dir", data_dir, "--out", tmp_path / "run"], capsys) == (
        130, "interrupted: no file is left half-written; train --resume continues a run")
    assert not (tmp_path / "run").exists()
    assert cli(["experiments", "--tiny", "--out", tmp_path / "ex"], capsys) == (      # not train's word
        130, "interrupted: no file is left half-written; run the same command again to go on")


def test_sigterm_twice_stops_the_command_line_with_a_checkpoint(data_dir, tmp_path):
    env = {**R.os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}   # each line as printed
    p = subprocess.Popen([sys.executable, "rgl_min.py", "train", "--tiny", "--steps", "500", "--batch-size", "2",
                          "--data-dir", str(data_dir), "--out", str(tmp_path)], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in p.stdout:
        if line.startswith("step    10"):
            break
    p.send_signal(R.signal.SIGTERM)
    p.send_signal(R.signal.SIGTERM)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130 and "Traceback" not in err, err
    _, opt, _, _, history = R.load_checkpoint(tmp_path / "checkpoint.npz")
    assert opt["step"] >= 10 and len(history["train"]) == opt["step"]
    assert f"interrupted at step {opt['step']}" in out


SMALL_EXPERIMENTS = """
import dataclasses, sys
sys.path.insert(0, {root!r})
import rgl_min as R         # a smaller Config.tiny() here and, as the workers import this file again, in them
SMALL = R.Config.tiny(n_points=16, pointnet_widths=(8,), feat_dim=8, edge_widths=(8,), feat_widths=(8, 4),
                      rel_widths=(4,), pose_width=8, batch_size=2, match_points=8)
R.Config.tiny = classmethod(lambda cls, **kw: dataclasses.replace(SMALL, **kw))
R.EXPERIMENT_COUNTS = {{"Chair": 10}}
if __name__ == "__main__":
    sys.exit(R.main(sys.argv[1:]))
"""


def test_ctrl_c_stops_the_experiments_workers_and_exits_130_keeping_the_finished_cells(tmp_path):
    """SIGINT to the process group (as Ctrl-C sends it) once the first of two workers' cells has ended."""
    (tmp_path / "small.py").write_text(SMALL_EXPERIMENTS.format(root=str(ROOT)))
    p = subprocess.Popen([sys.executable, str(tmp_path / "small.py"), "experiments", "--tiny", "--only", "table3",
                          "--seeds", "1", "--steps", "1", "--out", str(tmp_path / "run")], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    for line in p.stdout:
        if line.startswith("cell 1 of 4 ("):
            break
    t0 = R.time.time()
    R.os.killpg(p.pid, R.signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130 and R.time.time() - t0 < 10 and "Traceback" not in out + err, err
    assert err.endswith("interrupted: the finished cells are kept, a cell being trained keeps its checkpoint; run the "
                        "same command again to go on\n")
    while R.time.time() - t0 < 10 and subprocess.run(["pgrep", "-g", str(p.pid)]).returncode == 0:
        R.time.sleep(0.1)                                     # (the workers ended before; the resource tracker now)
    assert subprocess.run(["pgrep", "-g", str(p.pid)]).returncode == 1            # no process of the group is left
    finished = list((tmp_path / "run" / "cells").glob("*/result.json"))
    assert finished and all("release" in json.loads(f.read_text()) for f in finished)
    assert not list((tmp_path / "run").rglob("*claim*")) and not list((tmp_path / "run").rglob("*.tmp"))


def test_periodic_checkpoints_survive_a_kill(micro_data, tmp_path):
    def killed(step, state):
        if step == 5:
            raise SystemExit("killed")                        # no handler runs, as on kill -9
    with pytest.raises(SystemExit):
        R.run_training(dataclasses.replace(MICRO_TRAIN, steps=6), micro_data, [], tmp_path, save_every=2,
                on_step=killed, log_every=100)
    assert R.load_checkpoint(tmp_path / "checkpoint.npz")[1]["step"] == 4


def test_an_interrupted_validation_is_redone_on_resume(micro_data, tmp_path, monkeypatch):
    config, val = dataclasses.replace(MICRO_TRAIN, steps=4), micro_data[:2]
    whole, whole_history = R.run_training(config, micro_data, val, tmp_path / "a", val_every=2, log_every=100)
    real = R.validate

    def interrupted(*args):
        monkeypatch.setattr(R, "validate", real)
        raise KeyboardInterrupt
    monkeypatch.setattr(R, "validate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        R.run_training(config, micro_data, val, tmp_path / "b", val_every=2, log_every=100)
    _, opt, _, _, history = R.load_checkpoint(tmp_path / "b" / "checkpoint.npz")
    assert opt["step"] == 2 and history["val"] == [] and len(history["train"]) == 2
    resumed, resumed_history = R.run_training(config, micro_data, val, tmp_path / "b", resume=True, val_every=2,
                                       log_every=100)
    onp.testing.assert_array_equal(R.flatten(whole)[0], R.flatten(resumed)[0])
    assert resumed_history == whole_history and [row[0] for row in whole_history["val"]] == [2, 4]


def test_a_run_without_tiny_first_prints_its_size_and_time(data_dir, tmp_path, monkeypatch, capsys):
    """Config() is MICRO_TRAIN here: the paper-size path at a test's size."""
    fields = [(f.name, object, dataclasses.field(default=getattr(MICRO_TRAIN, f.name)))
              for f in dataclasses.fields(R.Config)]
    monkeypatch.setattr(R, "Config", dataclasses.make_dataclass("Config", fields, bases=(R.Config,), frozen=True))
    assert R.main(["train", "--steps", "2", "--data-dir", str(data_dir), "--out", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    k = next(k for k, line in enumerate(lines) if line.startswith("not the tiny preset"))
    size = R.flatten(R.init_params(MICRO_TRAIN))[0].size
    P = max(len(s["part_pcs"]) for s in R.load_split(data_dir, "Chair", "train"))
    m = re.fullmatch(rf"not the tiny preset: {size:,} parameters, B 4, P max {P}, N 16, min-of-N 2, 2 steps; about "
                     r"(\S+) s per step on this machine \(estimated\), (\S+) hours in all. --tiny is the CPU preset.",
                     lines[k])
    assert m and float(m[2]) == pytest.approx(float(m[1]) * 2 / 3600, rel=0.02), lines[k]
    assert not any(line.startswith("step ") for line in lines[:k]) and lines[k + 1].startswith("step     2")


def test_an_interrupted_final_evaluation_leaves_a_finished_checkpoint(data_dir, tmp_path, monkeypatch, capsys):
    def interrupted(*args):
        raise KeyboardInterrupt
    monkeypatch.setattr(R, "compare", interrupted)
    argv = ["train", "--tiny", "--steps", "2", "--batch-size", "2", "--data-dir", data_dir, "--out", tmp_path]
    assert cli(argv, capsys) == (130, "interrupted: no file is left half-written; train --resume continues a run")
    assert R.load_checkpoint(tmp_path / "checkpoint.npz")[1]["step"] == 2
    assert not (tmp_path / "metrics.json").exists()


def test_after_a_non_finite_gradient_the_checkpoint_holds_the_weights_before(micro_data, tmp_path, monkeypatch):
    config = dataclasses.replace(MICRO_TRAIN, steps=6)
    two, _ = R.run_training(dataclasses.replace(config, steps=2), micro_data, [], tmp_path / "a", log_every=100)
    calls, real = [], R.value_and_grad

    def overflowing(f):
        def both(*args):
            loss, g = real(f)(*args)
            calls.append(1)
            flat, unflatten = R.flatten(g)
            return (1.7e37, unflatten(onp.full_like(flat, onp.inf))) if len(calls) == 4 else (loss, g)
        return both
    monkeypatch.setattr(R, "value_and_grad", overflowing)
    with pytest.raises(FloatingPointError, match=r"step 4: the gradient went non-finite \(loss 1.7e\+37\); "
                                                 r".*checkpoint.npz holds the parameters after step 2,"):
        R.run_training(config, micro_data, [], tmp_path / "b", log_every=100)
    params, opt, _, _, history = R.load_checkpoint(tmp_path / "b" / "checkpoint.npz")
    assert opt["step"] == 2 and [row[0] for row in history["train"]] == [1, 2]
    onp.testing.assert_array_equal(R.flatten(params)[0], R.flatten(two)[0])


def test_a_resume_with_another_blas_thread_count_warns(micro_data, tmp_path, monkeypatch, capsys):
    config = dataclasses.replace(MICRO_TRAIN, steps=1)
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    R.run_training(config, micro_data, [], tmp_path, log_every=100)
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    R.run_training(dataclasses.replace(config, steps=2), micro_data, [], tmp_path, resume=True, log_every=100)
    assert ("was written with 1 BLAS threads (OPENBLAS_NUM_THREADS), this run has 2 (OPENBLAS_NUM_THREADS)"
            in capsys.readouterr().out)


def bad_checkpoints(good, tmp_path):
    """name -> (a broken checkpoint file or folder, the message it must get)."""
    with onp.load(good) as z:
        arrays = dict(z)
    write = lambda name, **change: onp.savez(tmp_path / name, **{**arrays, **change}) or tmp_path / name
    (tmp_path / "random.npz").write_bytes(onp.random.default_rng(0).bytes(5000))
    (tmp_path / "truncated.npz").write_bytes(good.read_bytes()[:3000])
    (tmp_path / "README.md").write_text("# rgl_min\n\nA minimal ...\n")
    (tmp_path / "a.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    onp.save(tmp_path / "a.npy", arrays["params"])
    (tmp_path / "legacy.pt").write_bytes(pickle.dumps(0x1950a86a20f9469cfc6c, protocol=2) + bytes(50))  # torch's magic
    with R.zipfile.ZipFile(tmp_path / "model.pt", "w") as z:                  # torch.save's zip: <name>/data.pkl first
        z.writestr("model/data.pkl", pickle.dumps({}))
    not_npz = lambda name, what: (tmp_path / name, f"{name}: not an rgl_min checkpoint (.npz, a zip archive){what}")
    return {"missing": (tmp_path / "none.npz", "none.npz: file not found"),
            "folder": (tmp_path, f"{tmp_path}: expected a file, found a directory"),
            "truncated": (tmp_path / "truncated.npz", "truncated.npz: not a readable checkpoint (BadZipFile"),
            "random": not_npz("random.npz", ""), "text": not_npz("README.md", ", but text"),
            "PNG": not_npz("a.png", ", but a PNG image"),
            "npy": not_npz("a.npy", ", but a .npy array"),
            "torch zip": not_npz("model.pt", ", but a PyTorch checkpoint (a zip archive holding data.pkl)"),
            "torch legacy": not_npz("legacy.pt", ", but a PyTorch checkpoint (its legacy format)"),
            "object array": (write("object.npz", params=onp.array([{}], dtype=object)),
                             "object.npz: not a readable checkpoint (ValueError: Object arrays cannot be loaded"),
            "not JSON": (write("json.npz", config=onp.array("{nope")),
                         "json.npz: field 'config': expected JSON, found"),
            "history not JSON": (write("history.npz", history=onp.array("[")),
                                 "history.npz: field 'history': expected JSON"),
            "NaN": (write("nan.npz", params=arrays["params"] * onp.nan),
                    "nan.npz: field 'params': expected finite numbers, found NaN or inf"),
            "inf": (write("inf.npz", params=onp.where(onp.arange(arrays["params"].size) == 3, onp.inf,
                                                      arrays["params"])),
                    "inf.npz: field 'params': expected finite numbers, found NaN or inf"),
            "unknown config": (write("unknown.npz", config=onp.array('{"colour": 1}')),
                               "unknown.npz: field 'colour': expected a Config field")}


@pytest.mark.parametrize("case", ["missing", "folder", "truncated", "random", "text", "PNG", "npy", "torch zip",
                                  "torch legacy", "object array", "not JSON", "history not JSON", "NaN", "inf",
                                  "unknown config"])
def test_bad_checkpoints_are_one_line_errors(micro_run, tmp_path, capsys, case):
    path, message = bad_checkpoints(micro_run / "checkpoint.npz", tmp_path)[case]
    code, err = cli(["eval", "--ckpt", path], capsys)
    assert code == 2 and err.startswith(f"error: {path}") and message in err


def test_the_category_is_stored_and_checked(micro_data, data_dir, tmp_path, capsys):
    out, sid = tmp_path / "run", micro_data[0]["shape_id"]
    R.run_training(dataclasses.replace(MICRO_TRAIN, steps=1), micro_data, [], out, category="Chair", log_every=100)
    assert json.loads((out / "config.json").read_text())["run"]["category"] == "Chair"
    ckpt = out / "checkpoint.npz"
    assert R.load_checkpoint(ckpt)[2]["category"] == "Chair"
    common = ["--ckpt", ckpt, "--data-dir", data_dir, "--category", "Table"]
    for argv in (["eval", "--samples", "1"], ["plot", "--shape", sid], ["explain"], ["export", "--shape", sid]):
        assert cli(argv + common, capsys) == (2, f"error: {ckpt}: field 'run': expected a model of --category Table "
                                                 "(--category-mismatch-ok: use it anyway), found one of Chair"), argv
    assert R.main(["eval", "--samples", "1", "--category-mismatch-ok"] + [str(a) for a in common]) == 0
    assert "Table test:" in capsys.readouterr().out
    with onp.load(ckpt) as z:                                 # as an older rgl_min wrote it: no category
        arrays = dict(z, run=onp.array(json.dumps({"seed": 0, "order": "stored"})))
    onp.savez(tmp_path / "old.npz", **arrays)
    assert R.main(["eval", "--samples", "1", "--ckpt", str(tmp_path / "old.npz"), "--data-dir", str(data_dir)]) == 0
    printed = capsys.readouterr()
    assert "Chair test:" in printed.out and "old.npz records no category; --category Chair is not checked" in (
        printed.err)


def test_resume_takes_the_runs_settings_from_its_checkpoint(data_dir, tmp_path, monkeypatch, capsys):
    fields = [(f.name, object, dataclasses.field(default=getattr(MICRO_TRAIN, f.name)))
              for f in dataclasses.fields(R.Config)]
    monkeypatch.setattr(R, "Config", dataclasses.make_dataclass("Config", fields, bases=(R.Config,), frozen=True))
    common = ["--data-dir", str(data_dir), "--out", str(tmp_path)]
    assert R.main(["train", "--steps", "2", "--mon", "1", "--seed", "3", "--order", "random", "--batch-size", "50"]
                  + common) == 0
    assert "note: --batch-size 50, 7 training shapes: each step takes all of them\n" in capsys.readouterr().out
    assert R.main(["train", "--resume", "--steps", "3"] + common) == 0
    ckpt = tmp_path / "checkpoint.npz"
    assert f"{ckpt}: at step 2; the run's total goes from 2 to 3 steps\n" in capsys.readouterr().out   # said, once
    _, opt, run, config, _ = R.load_checkpoint(ckpt)
    assert opt["step"] == 3 and config.mon == 1 and config.steps == 3
    assert cli(["train", "--resume", "--steps", "2"] + common, capsys) == (
        2, f"error: {ckpt}: field 'step': expected at most --steps = 2, found 3")
    assert {k: run[k] for k in ("seed", "order", "category")} == {"seed": 3, "order": "random", "category": "Chair"}
    code, err = cli(["train", "--resume", "--steps", "4", "--mon", "2"] + common, capsys)
    assert code == 2 and "field 'config': expected the same config as this run, found mon: 1 (this run: 2)" in err
    code, err = cli(["train", "--resume", "--steps", "4", "--seed", "4"] + common, capsys)
    assert code == 2 and "field 'run': expected" in err and '"seed": 4' in err


def test_export_writes_the_prediction_or_the_truth_and_outputs_default_under_runs(micro_run, micro_data, data_dir,
                                                                                   tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    sid, ckpt = micro_data[0]["shape_id"], micro_run / "checkpoint.npz"
    common = ["--shape", str(sid), "--data-dir", str(data_dir)]
    assert R.main(["export"] + common) == 0 and R.main(["export", "--ckpt", str(ckpt), "--out", "p.ply"] + common) == 0
    k, n = list(onp.load(data_dir / "Chair.train.npy")).index(sid) + 1, len(onp.load(data_dir / "Chair.train.npy"))
    assert capsys.readouterr().out.splitlines()[-1] == (f"wrote p.ply: Chair train shape {k} of {n} (id {sid}), "
                                                        f"{len(micro_data[0]['part_ids'])} parts placed by the "
                                                        f"prediction of {ckpt}")      # which split, which place in it
    points = lambda path: onp.loadtxt(path, skiprows=10)[:, :3]
    shape = R.load_shape(data_dir, sid)[0]
    onp.testing.assert_allclose(points(tmp_path / "runs" / f"shape_{sid}.ply"), R.transform(
        shape["part_poses"], shape["part_pcs"]).reshape(-1, 3), atol=1e-6)
    params, _, _, config, _ = R.load_checkpoint(ckpt)
    picked = dict(shape, part_pcs=R.subsample_points(shape["part_pcs"], config.n_points, sid, ""))
    predicted = R.assembly_rows(params, [picked], config, 0, drawn=[shape])[0][1][1]
    onp.testing.assert_allclose(points("p.ply"), predicted.reshape(-1, 3), atol=1e-6)
    assert R.main(["make-data", "--counts", "Chair=3"]) == 0
    assert (tmp_path / "runs" / "data" / "Chair.test.npy").is_file()
    assert "runs/" in (ROOT / ".gitignore").read_text().split()


@pytest.mark.parametrize("argv, message", [
    (["train", "--steps", "0"], "argument --steps: expected an integer >= 1, found '0'"),
    (["train", "--steps", "-3"], "argument --steps: expected an integer >= 1, found '-3'"),
    (["train", "--batch-size", "0"], "argument --batch-size: expected an integer >= 1, found '0'"),
    (["train", "--mon", "0"], "argument --mon: expected an integer >= 1, found '0'"),
    (["train", "--noise-dim", "-1"], "argument --noise-dim: expected an integer >= 0, found '-1'"),
    (["train", "--tiny", "--noise-dim", "65"], "--noise-dim: Config: noise_dim 65 must be between 0 and hidden_dim"),
    (["train", "--tiny", "--model", "dgl", "--no-graph"], "error: --model, --directions or a Table 2 flag: Config: "
                                                           "the Table 2 switches are variants of RGL-NET"),
    (["train", "--weight-decay", "-1"], "argument --weight-decay: expected a number >= 0, found '-1'"),
    (["train", "--weight-decay", "nan"], "argument --weight-decay: expected a number >= 0, found 'nan'"),
    (["train", "--lr", "-0.001"], "argument --lr: expected a number >= 0, found '-0.001'"),
    (["train", "--lr", "fast"], "argument --lr: expected a number >= 0, found 'fast'"),
    (["train", "--lr-decay", "-0.5"], "argument --lr-decay: expected a number >= 0, found '-0.5'"),
    (["train", "--decay-every", "1.5"], "argument --decay-every: expected an integer >= 1, found '1.5'"),
    (["train", "--tiny", "--no-lr"], "error: --no-lr is now --no-rot-loss (Table 3: without the rotation loss L_r)"),
    (["train", "--no-lt"], "error: --no-lt is now --no-trans-loss (Table 3: without the translation loss L_t)"),
    (["train", "--no-ls"], "error: --no-ls is now --no-shape-loss (Table 3: without the shape loss L_s)"),
    (["train", "--seed", "-1"], "argument --seed: expected an integer >= 0, found '-1'"),
    (["train", "--save-every", "0"], "argument --save-every: expected an integer >= 1, found '0'"),
    (["eval", "--ckpt", "c.npz", "--samples", "0"], "argument --samples: expected an integer >= 1, found '0'"),
    (["make-data", "--out", "d", "--counts", "Chair:3"], "argument --counts: expected Category=count,..."),
    (["make-data", "--out", "d", "--counts", "Sofa=5"], "argument --counts: expected Category=count,..."),
])
def test_bad_flags_are_one_line_errors(argv, message, capsys):
    code, err = cli(argv, capsys)
    assert code == 2 and message in err


def test_bad_paths_are_one_line_errors(micro_run, data_dir, tmp_path, capsys):
    (tmp_path / "file").write_text("")                       # refused before the data load (it has none here)
    code, err = cli(["train", "--tiny", "--data-dir", tmp_path / "no", "--out", tmp_path / "file"], capsys)
    assert code == 2 and err == f"error: --out {tmp_path / 'file'}: a file, expected a folder"
    code, err = cli(["train", "--tiny", "--resume", "--data-dir", data_dir, "--out", tmp_path / "new"], capsys)
    assert code == 2 and err == f"error: {tmp_path / 'new' / 'checkpoint.npz'}: file not found"
    assert not (tmp_path / "new").exists()
    code, err = cli(["train", "--tiny", "--data-dir", tmp_path / "nowhere", "--out", tmp_path / "x"], capsys)
    assert code == 2 and err == f"error: --data-dir {tmp_path / 'nowhere'}: no such directory"
    json_path = tmp_path / "missing" / "r.json"
    code, err = cli(["eval", "--ckpt", micro_run / "checkpoint.npz", "--samples", "1", "--data-dir", data_dir,
                     "--json", json_path], capsys)
    assert code == 2 and err == f"error: {json_path}: cannot write it (No such file or directory)"
    plot = ["plot", "--ckpt", micro_run / "checkpoint.npz", "--shape", "0", "--data-dir", data_dir, "--out"]
    for argv, out in ((["export", "--shape", "0", "--data-dir", data_dir, "--out"], "x.ply"), (plot, "x.png")):
        out = tmp_path / "missing" / out                          # refused as eval's --json is
        assert cli(argv + [out], capsys) == (2, f"error: {out}: cannot write it (No such file or directory)")
    assert not (tmp_path / "missing").exists()
    for suffix in ("xyz", ""):                                # an image's format is its suffix's: one it cannot write
        code, err = cli(plot + [tmp_path / f"x.{suffix}".rstrip(".")], capsys)
        assert code == 2 and err.startswith(f"error: --out {tmp_path / 'x'}") and ".jpg, .pdf, .png, " in err, err


@pytest.mark.parametrize("errno, text", [(28, "No space left on device"), (30, "Read-only file system")])
def test_a_failed_write_names_the_file_and_leaves_no_temporary(tmp_path, errno, text):
    def full(f):
        f.write(b"partial")
        raise OSError(errno, text)
    with pytest.raises(R.DataError, match=f"r.json: cannot write it \\({text}\\)"):
        R.atomic_write(tmp_path / "r.json", full)
    assert list(tmp_path.iterdir()) == []


def test_bad_data_are_one_line_errors(data_dir, tmp_path, capsys, micro_run):
    head = io.BytesIO()
    onp.lib.format.write_array_header_1_0(head, {"descr": "<f8", "fortran_order": False, "shape": (2 ** 40,)})
    (tmp_path / "huge.npy").write_bytes(head.getvalue() + bytes(64))
    with pytest.raises(R.DataError, match=r"huge.npy: field '<header>': expected an array of at most the "
                                          r"file's 64 bytes, found shape \(1099511627776,\) of float64"):
        R.read_npy(tmp_path / "huge.npy")
    far = "expected |coordinates| <= 4.3e+06 (training within float32), found "      # 1e9 overflowed a step's gradient
    cases = [(setter("part_pcs", lambda a: a[:, :10]), "n_points = 16 points per part", 16),
             (setter("part_pcs", lambda a: a.astype("float64") * 1e300),
              "'part_pcs': expected finite values (in float32 too), found NaN or inf (as float32)", None),
             (setter("part_pcs", lambda a: onp.where(onp.arange(a.size).reshape(a.shape) == 7, 1e19, a)),
              f"'part_pcs': {far}1e+19", None),
             (setter("part_pcs", lambda a: onp.where(onp.arange(a.size).reshape(a.shape) == 7, -1e8, a)),
              f"'part_pcs': {far}1e+08", None),
             (setter("part_poses", lambda a: onp.where(onp.arange(a.size).reshape(a.shape) == 7, 5e6, a)),
              f"'part_poses': {far}5e+06", None)]
    for k, (change, message, n_points) in enumerate(cases):
        (tmp_path / str(k)).mkdir()
        bad = broken_copy(data_dir, tmp_path / str(k), change)
        with pytest.raises(R.DataError, match=re.escape(message)):
            R.load_split(bad, "Chair", "train", n_points=n_points)
        assert R.load_split(bad, "Chair", "train", n_points=n_points, skip_bad=True) == []
    onp.save(bad / "Chair.train.npy", onp.array({"ids": 1}, dtype=object))
    with pytest.raises(R.DataError, match=r"Chair.train.npy: field '<index>': expected a 1-D array of shape ids"):
        R.load_split(bad, "Chair", "train")
    onp.save(bad / "Chair.train.npy", onp.arange(0))
    code, err = cli(["eval", "--ckpt", micro_run / "checkpoint.npz", "--split", "train", "--data-dir", bad], capsys)
    assert code == 2 and err == (f"error: {bad / 'Chair.train.npy'}: field '<index>': "
                                 "expected at least one usable shape, found none")


@pytest.mark.filterwarnings("error")                    # no overflow, no gradient of a constant
def test_a_diverging_run_is_flagged(micro_data, tmp_path):
    config = dataclasses.replace(MICRO_TRAIN, lr=1.0, steps=10)
    _, history = R.run_training(config, micro_data, [], tmp_path, log_every=100)
    assert re.fullmatch(r"warning: the loss rose \(mean 1\.\d+ over the first 1 steps, 2\d\.\d+ over the last 1\); "
                        r"PA 0\.0%: the run diverged", R.divergence(history, 0.0))
    assert R.divergence({"train": [[1, 2.0], [2, 3.0], [3, 1.5]]}, 50.0) == ""


# ---------------------------------------------------------------- baselines and Table 2 variants
VARIANTS = {"dgl": dict(model="dgl"), "global": dict(model="global"), "lstm": dict(model="lstm"),
            "top-to-bottom": dict(variant=("forward",)), "bottom-to-top": dict(variant=("backward",)),
            "hidden-from-previous": dict(variant=("hidden_from_previous",)),
            "noise-in-decoder": dict(variant=("noise_in_decoder",)), "without-graph": dict(variant=("no_graph",)),
            "sequential-first": dict(variant=("sequential_first",))}


@pytest.mark.parametrize("name", VARIANTS)
def test_variant_forward_shapes_gradients_and_padding(name):
    config = dataclasses.replace(MICRO, part_noise_dim=2, **VARIANTS[name])
    rng = onp.random.default_rng(17)
    params = R.init_params(config, 7)
    batch = random_batch(rng, config, [3, 2])
    batch["geo_part_ids"] = onp.array([[0, 1, 1], [0, 0, -1]])
    z = R.sample_noise(rng, config, 1, batch, R.model_of(config))[0]
    poses = network(params, batch, config, z)
    assert len(poses) == {"dgl": 5, "global": 1, "lstm": 1}.get(name, 3)
    assert all(p.shape == (2, 3, 7) for p in poses)
    # B-DGL stops the gradient through its pooled part features (odd iterations) by design,
    # so finite differences and the gradient agree only on its first iteration's poses;
    # B-LSTM through its teacher-forced decoder input, so only on the first part's pose.
    last, parts = {"dgl": (0, 2), "lstm": (-1, 1)}.get(name, (-1, 2))
    rev_check(lambda params: network(params, batch, config, z)[last][:, :parts], params)
    alone = part_of(batch, slice(1, None), slice(0, 2))
    onp.testing.assert_allclose(network(params, alone, config, z[1:, :2] if z.ndim == 3 else z[1:])[-1][0],
                                poses[-1][1, :2], atol=1e-10)


@pytest.mark.parametrize("name", VARIANTS)
def test_variant_twenty_steps_lower_the_loss(name, micro_data, tmp_path):
    config = dataclasses.replace(MICRO_TRAIN, steps=20, lr=1e-2, part_noise_dim=2, **VARIANTS[name])
    _, history = R.run_training(config, micro_data, [], tmp_path, seed=0, log_every=100)
    losses = onp.array(history["train"])[:, 1]
    assert losses[-5:].mean() < 0.85 * losses[:5].mean()


def variant(seed=40, **changes):
    """(config, params, batch of 4, 2 and 3 parts padded to 4, z) for MICRO with `changes`."""
    config = dataclasses.replace(MICRO, part_noise_dim=2, **changes)
    rng = onp.random.default_rng(seed)
    batch = random_batch(rng, config, [4, 2, 3])
    z = R.sample_noise(rng, config, 1, batch, R.model_of(config))[0]
    return config, R.init_params(config, seed), batch, z


def moved(params, *keys, edit=None):
    """A copy of params in which every array under params["iters"][t][key] is moved by
    noise (or by edit(array, rng) when given)."""
    rng, new = onp.random.default_rng(41), copy.deepcopy(params)
    edit = edit or (lambda a, rng: a + 0.5 * rng.normal(size=a.shape))
    walk = lambda t: {k: walk(v) for k, v in t.items()} if isinstance(t, dict) else \
        [walk(v) for v in t] if isinstance(t, list) else edit(t, rng)
    for it in new["iters"]:
        for key in keys:
            if key in it:
                it[key] = walk(it[key])
    return new


def network(params, batch, config, z):
    """The network a run of config calls (model_of: the paper's forward, a baseline's or a variant's)."""
    return R.model_of(config).network(params, batch, config, z)


def run(params, batch, config, z):
    return onp.stack(network(params, batch, config, z))            # [T, B, P, 7]


def last_states(a, b, valid):
    """The forward state after each shape's last part, the backward state after part 1."""
    n = valid.sum(1).astype(int)
    return a[onp.arange(len(a)), n - 1], b[:, 0]


@pytest.mark.parametrize("directions, unused, used", [("forward", "gru_bwd", "gru_fwd"),
                                                      ("backward", "gru_fwd", "gru_bwd")])
def test_one_direction_ignores_the_other_gru(directions, unused, used):
    config, params, batch, z = variant(variant=(directions,))
    base = run(params, batch, config, z)
    onp.testing.assert_allclose(run(moved(params, unused), batch, config, z), base, atol=1e-12)
    assert differs(run(moved(params, used), batch, config, z), base)


def test_without_graph_ignores_f_edge_f_rel_and_f_feat():
    config, params, batch, z = variant(variant=("no_graph",))
    base = run(params, batch, config, z)
    graph_weights = moved(params, "f_edge", "f_rel", "f_feat")
    onp.testing.assert_allclose(run(graph_weights, batch, config, z), base, atol=1e-12)
    complete = dataclasses.replace(config, variant=())
    assert differs(run(graph_weights, batch, complete, z), run(params, batch, complete, z))


def test_noise_in_decoder_starts_the_gru_from_zero_and_feeds_z_to_f_pose():
    config, params, batch, z = variant(variant=("noise_in_decoder",), n_iters=1)
    other = z + 1.0
    poses, h_last = R.table2_iterations(params, batch, config, z)
    poses2, h_last2 = R.table2_iterations(params, batch, config, other)
    assert differs(poses[-1], poses2[-1])                                # z reaches the poses
    onp.testing.assert_allclose(h_last, h_last2, atol=1e-12)             # but not the GRU
    it, valid = params["iters"][0], batch["part_valids"]
    v0 = R.pointnet(params["pointnet"], batch["part_pcs"])
    m = R.graph_message(it, v0, R.identity_pose((3, 4)), valid, 0)[0]
    zero = onp.zeros((3, MICRO.hidden_dim))
    a, b = R.progressive_encoder(it, onp.concatenate([v0, m], -1), valid, zero, zero)
    for got, want in zip(h_last, last_states(a, b, valid)):
        onp.testing.assert_allclose(got, want, atol=1e-12)              # h_1 = g_N = 0
    config, params, batch, z = variant(n_iters=1)
    assert differs(R.table2_iterations(params, batch, config, z)[1],
                   R.table2_iterations(params, batch, config, z + 1.0)[1])   # the complete model's do


def test_hidden_from_previous_starts_each_iteration_from_the_last_states():
    config, params, batch, z = variant(variant=("hidden_from_previous",))
    got = network(params, batch, config, z)
    complete = network(params, batch, MICRO, z)
    onp.testing.assert_allclose(got[0], complete[0], atol=1e-12)         # iteration 0 is the same
    assert differs(got[1], complete[1])
    it, valid = params["iters"][0], batch["part_valids"]
    v0, T0 = R.pointnet(params["pointnet"], batch["part_pcs"]), R.identity_pose((3, 4))
    h1 = R.initial_hidden(z, config.hidden_dim)
    m = R.graph_message(it, v0, T0, valid, 0)[0]
    a, b = R.progressive_encoder(it, onp.concatenate([v0, m], -1), valid, h1, h1)
    v1, T1, _ = R.iteration(it, v0, v0, T0, h1, batch, 0)
    it1 = params["iters"][1]                                   # iteration 1 from h_1, g_N = the last states
    m1 = R.graph_message(it1, v1, T1, valid, 1)[0]
    a1, b1 = R.progressive_encoder(it1, onp.concatenate([v1, m1], -1), valid, *last_states(a, b, valid))
    T2 = R.pose_decoder(it1["f_pose"], R.f_concat(it1["f_concat"], a1, b1), v0, T1, batch["instance_onehot"])
    onp.testing.assert_allclose(got[1], T2, atol=1e-12)


def test_sequential_first_runs_the_gru_on_v_alone_then_the_graph():
    config, params, batch, z = variant(variant=("sequential_first",))
    F = config.feat_dim

    def message_half(a, rng):                                    # the GRU weights that read m_i
        return onp.concatenate([a[:, :F], a[:, F:] + rng.normal(size=a[:, F:].shape)], 1) if a.ndim == 2 \
            and a.shape[1] == 2 * F else a
    base = run(params, batch, config, z)
    onp.testing.assert_allclose(run(moved(params, "gru_fwd", "gru_bwd", edit=message_half), batch, config, z),
                                base, atol=1e-12)               # r_i = [v_i; 0]
    assert differs(run(moved(params, "gru_fwd", "gru_bwd", edit=message_half), batch, MICRO, z),
                   run(params, batch, MICRO, z))
    assert differs(run(moved(params, "f_edge"), batch, config, z), base)   # the graph still acts
    it, valid = params["iters"][0], batch["part_valids"]
    v0, T0 = R.pointnet(params["pointnet"], batch["part_pcs"]), R.identity_pose((3, 4))
    h1 = R.initial_hidden(z, config.hidden_dim)
    a, b = R.progressive_encoder(it, onp.concatenate([v0, 0 * v0], -1), valid, h1, h1)
    v1 = R.graph_message(it, R.f_concat(it["f_concat"], a, b), T0, valid, 0)[0]   # our reading
    want = R.pose_decoder(it["f_pose"], v1, v0, T0, batch["instance_onehot"])
    onp.testing.assert_allclose(base[0], want, atol=1e-12)


def test_without_attention_ignores_f_feat_and_f_rel_and_weighs_every_pair_one():
    config, rng = dataclasses.replace(MICRO, variant=("no_attention",)), onp.random.default_rng(1)
    batch, params = random_batch(rng, config, [4, 3]), R.init_params(config, 0)
    z = rng.normal(size=(2, config.noise_dim))
    moved = copy.deepcopy(params)
    for it in moved["iters"][1:]:
        for layer in it["f_rel"] + it["f_feat"]:
            layer["W"] += 1.0
    off = [network(p, batch, config, z)[-1] for p in (params, moved)]
    onp.testing.assert_array_equal(off[0], off[1])                      # w_ij = 1 whatever f_rel says
    on = [network(p, batch, MICRO, z)[-1] for p in (params, moved)]
    assert differs(on[0], on[1], by=1e-12)                              # with attention, f_rel matters


def test_decoupled_weight_decay_shrinks_where_l2_takes_a_whole_step():
    # No loss gradient, weights 2: L2 adds wd x = 2e-5 to the gradient, and Adam's scaling turns it into a step
    # of lr = 0.1 towards 0; AdamW's decoupled decay takes lr wd x = 0.1 x 1e-5 x 2 = 2e-6 off.
    x, g = onp.full(3, 2.0), onp.zeros(3)
    config = R.Config.tiny(lr=0.1, weight_decay=1e-5)
    l2, _ = R.adam_step(x, g, R.adam_init(x), config)
    adamw, _ = R.adam_step(x, g, R.adam_init(x), dataclasses.replace(config, decoupled_decay=True))
    onp.testing.assert_allclose(l2, 2.0 - 0.1 * 2e-5 / (2e-5 + 1e-8), rtol=1e-9)   # (Adam's epsilon 1e-8)
    onp.testing.assert_allclose(adamw, 2.0 - 2e-6, rtol=1e-12)
    with pytest.raises(ValueError, match="weight_decay -1"):
        R.check_config(R.Config.tiny(weight_decay=-1.0))
    with pytest.raises(ValueError, match="without attention .* pooling"):       # not built together
        R.check_config(R.Config.tiny(variant=("no_attention",), release=("pooling",)))


def test_table2_iterations_without_a_switch_is_forward():
    config, params, batch, z = variant()
    poses, h_last = R.table2_iterations(params, batch, config, z)
    for a, b in zip(poses, network(params, batch, config, z)):
        onp.testing.assert_array_equal(a, b)
    assert onp.shape(h_last) == (2, 3, MICRO.hidden_dim)


def permuted(batch, z, model, seed=42):
    """The batch with each shape's valid parts in a random order, and that order [B, P]."""
    rng, valid = onp.random.default_rng(seed), batch["part_valids"]
    P = valid.shape[1]
    order = onp.stack([onp.concatenate([rng.permutation(int(n)), onp.arange(int(n), P)]) for n in valid.sum(1)])
    take = lambda x: onp.take_along_axis(x, order.reshape(order.shape + (1,) * (x.ndim - 2)), axis=1)
    return {k: take(batch[k]) for k in NET_KEYS}, (take(z) if model == "dgl" else z), order


@pytest.mark.parametrize("model", ["dgl", "rgl"])
def test_only_rgl_depends_on_the_order_of_the_parts(model):
    config, params, batch, z = variant(model=model)
    poses = network(params, batch, config, z)[-1]
    shuffled, z2, order = permuted(batch, z, model)
    got = network(params, shuffled, config, z2)[-1]
    want = onp.take_along_axis(poses, order[..., None], axis=1)         # the same poses, reordered
    if model == "rgl":
        assert differs(got, want)                                        # the GRU reads a sequence
    else:
        onp.testing.assert_allclose(got, want, atol=1e-10)


def test_b_dgl_as_released_shares_f_feat_and_f_rel_per_parity_and_reads_the_aliased_pool(monkeypatch):
    config, batch = dataclasses.replace(RELEASE, model="dgl"), release_batch()
    batch["part_pcs"][:, 1] += 0.1                      # parts 0 and 1: one geo class, not the same points
    params, F = R.init_params(config, 0), config.feat_dim
    z = R.sample_noise(onp.random.default_rng(0), config, 1, batch, R.model_of(config))[0]
    assert all(set(it) == {"f_edge", "node", "f_pose"} for it in params["iters"])   # f_feat, f_rel, f_rel2: shared
    base = run(params, batch, config, z)
    for key, first in (("f_feat", 1), ("f_rel2", 1), ("f_rel", 2)):      # the first iteration that reads each
        got = run({**params, key: [{k: a + 0.5 for k, a in la.items()} for la in params[key]]}, batch, config, z)
        onp.testing.assert_array_equal(got[:first], base[:first])
        assert differs(got[first], base[first], by=1e-13)                 # (the tiny net's w_ij matter little)
    node = recorded(monkeypatch, "mlp")
    network(params, batch, config, z)
    inputs = [[a[1] for a in node if a[0] is params["iters"][t]["node"]][0] for t in (0, 1)]   # [m; v] at t = 0, 1
    v1 = R.mlp(params["iters"][0]["node"], inputs[0])                                       # v after iteration 1
    assert differs(v1[:, 0], v1[:, 1])
    onp.testing.assert_allclose(inputs[1][:, :2, F:], onp.maximum(v1[:, 0], v1[:, 1])[:, None].repeat(2, 1))
    onp.testing.assert_allclose(inputs[1][:, 2, F:], v1[:, 2])            # a part alone in its class: itself
    assert pose_to_pose_gradient(config, params, batch, z, 1.0) == 0.0     # f_feat reads T(t) without its gradient


def test_match_points_0_trains_and_scores_without_matching_as_b_lstm_scripts_do():
    batch = release_batch()
    gt = batch["part_poses"]
    swapped = gt[:, [1, 0, 2]]                     # the equivalent parts exchanged: free only after matching
    for match_points, free in ((16, True), (0, False)):
        config = dataclasses.replace(RELEASE, model="lstm", match_points=match_points)
        lt = R.assembly_losses([swapped], batch, config)[0]
        assert (lt.max() < 1e-12) == free
        for protocol in R.PROTOCOLS.values():
            right = R.sample_metrics(swapped[None], batch, config, protocol)["right"]
            assert (right == 3).all() == free and (right >= 1).all()


def test_lstm_decoder_is_teacher_forced_and_starts_from_the_encoder():
    config, params, batch, z = variant(model="lstm")
    poses = network(params, batch, config, z)[0]
    later = {k: batch[k].copy() for k in NET_KEYS}
    later["part_pcs"][0, 3] += 0.5                               # the last part of shape 0 ...
    assert differs(network(params, later, config, z)[0][0, 0], poses[0, 0])   # ... moves part 0 (encoder)
    mute = copy.deepcopy(params)                                 # an encoder whose states stay 0
    for d in ("gru_fwd", "gru_bwd"):
        mute[d] = {k: 0 * v for k, v in mute[d].items()}
    second = {k: batch[k].copy() for k in NET_KEYS}
    second["part_pcs"][0, 1] += 0.5                              # part 1 is read by steps 2, 3 only
    a, b = (network(mute, x, config, z)[0][0] for x in (batch, second))
    onp.testing.assert_allclose(a[:2], b[:2], atol=1e-12)
    assert differs(a[2], b[2]) and differs(a[3], b[3])


# ---------------------------------------------------------------- the release reading
def test_noise_in_decoder_is_part_wise():
    config = dataclasses.replace(MICRO, variant=("noise_in_decoder",))
    batch = random_batch(onp.random.default_rng(30), config, [3, 2])
    z = R.sample_noise(onp.random.default_rng(31), config, 2, batch, R.model_of(config))
    assert z.shape == (2, 2, 3, config.noise_dim)                 # [S, B, P, Z]
    assert onp.abs(z[0, 0, 0] - z[0, 0, 1]).min() > 0             # two parts of one shape differ
    params = R.init_params(config, 0)
    swapped = z[0].copy()
    swapped[0, 1] = z[0, 0, 2]                                    # change only part 1's noise
    before, after = (network(params, batch, config, zz)[0] for zz in (z[0], swapped))
    assert onp.abs(before[0, 1] - after[0, 1]).max() > 1e-6       # part 1's first pose moves
    onp.testing.assert_allclose(before[0, [0, 2]], after[0, [0, 2]], atol=1e-12)  # the others do not


def test_b_global_as_released_sees_only_the_union_of_the_points():
    config = dataclasses.replace(MICRO, model="global", part_noise_dim=2)
    batch = random_batch(onp.random.default_rng(32), config, [3, 2])
    params, z = R.init_params(config, 0), onp.random.default_rng(33).normal(size=(2, 2))
    swapped = {**batch, "part_pcs": batch["part_pcs"][:, [1, 0, 2]]}   # the same points, parts reordered
    (poses,), (again,) = network(params, batch, config, z), network(params, swapped, config, z)
    onp.testing.assert_allclose(poses, again, atol=1e-12)              # slot k's pose: no per-part feature
    assert onp.abs(poses[0, 0] - poses[0, 1]).max() > 1e-6             # but each slot has its own pose


def test_release_matching_skips_geo_class_0_and_keeps_at_most_9_groups():
    geo = onp.array([[0, 0, 1, 1] + [-1] * 16, onp.arange(20) // 2 + 1])   # shape 1: ten pairs, ids 1..10
    groups = [(0, onp.array([0, 1])), (0, onp.array([2, 3]))] + [(1, onp.array([k, k + 1])) for k in range(0, 20, 2)]
    kept = R.release_groups({"groups": groups, "geo_part_ids": geo})
    assert [(b, list(i)) for b, i in kept] == [(0, [2, 3])] + [(1, [k, k + 1]) for k in range(0, 18, 2)]


def test_release_protocol_carries_the_permuted_ground_truth_to_the_next_sample():
    config, differs = dataclasses.replace(MICRO, max_parts=20, match_points=16), []
    for seed in range(5):
        rng = onp.random.default_rng(seed)
        shape = {"part_pcs": rng.normal(size=(4, 16, 3)) * 0.2, "geo_part_ids": onp.array([1, 1, 1, 2]),
                 "part_ids": onp.array([1, 1, 1, 2]), "contact_points": onp.zeros((4, 4, 4)),
                 "part_poses": onp.concatenate([0.02 * rng.normal(size=(4, 3)), random_quat(rng, (4,))], 1),
                 "shape_id": 0}
        batch = R.make_batch([shape])
        gt = batch["part_poses"]
        poses = onp.stack([gt[:, [1, 2, 0, 3]], gt + onp.r_[0.01 * rng.normal(size=3), [0] * 4]])   # [S, B, P, 7]
        for protocol in ("paper", "release"):
            both, alone = (R.sample_metrics(p, batch, config, R.PROTOCOLS[protocol]) for p in (poses, poses[1:]))
            same = all(onp.allclose(both[k][1], alone[k][0]) for k in ("scd", "right"))
            assert same or protocol == "release"          # the paper protocol scores each sample alone
            differs += [not same] if protocol == "release" else []
    assert any(differs)                                   # the release's second sample sees the first's


def test_release_protocol_scores_batches_of_4_and_drops_the_last(data_dir):
    shapes = R.load_split(data_dir, "Chair", "train", n_points=16)[:6]
    gt = lambda batch: batch["part_poses"]
    r = R.evaluate(None, shapes, MICRO, protocol=R.RELEASE_PROTOCOL, predict=gt)
    assert (r["shapes"], r["of_shapes"], r["batch_size"]) == (4, 6, 4)
    assert R.evaluate(None, shapes, MICRO, protocol=R.RELEASE_PROTOCOL, predict=gt, batch_size=3)["shapes"] == 6
    assert R.evaluate(None, shapes, MICRO, predict=gt)["shapes"] == 6                  # paper: every shape


def test_release_protocol_batches_the_raw_index_and_drops_big_shapes_inside_each_batch(data_dir, tmp_path):
    for sub in ("shape_data", "contact_points"):
        (tmp_path / sub).mkdir()
    contacts = lambda root, sid: root / f"contact_points/pairs_with_contact_points_{sid}_level3.npy"
    save = lambda sid, rec, con: (onp.save(tmp_path / f"shape_data/{sid}_level3.npy", rec),
                                  onp.save(contacts(tmp_path, sid), con))
    for sid in range(14):                          # data_dir's shapes, as they are (ours: trusted pickles)
        rec = onp.load(data_dir / f"shape_data/{sid}_level3.npy", allow_pickle=True).item()
        save(sid, rec, onp.load(contacts(data_dir, sid)))
        n = 21 // len(rec["part_pcs"]) + 1         # the same chair repeated to more than 20 parts
        save(100 + sid, {k: v * n if isinstance(v, list) else onp.concatenate([v] * n) for k, v in rec.items()},
             onp.zeros((n * len(rec["part_pcs"]),) * 2 + (4,), onp.float32))
    big = {1, 4, 5, 6, 7}                          # batches of 4: [0 _ 2 3], [_ _ _ _], [8 9 10 11], 12 13 dropped
    index = [100 + k if k in big else k for k in range(14)]
    onp.save(tmp_path / "Chair.test.npy", onp.array(index))
    shapes = R.load_split(tmp_path, "Chair", "test", n_points=16)
    assert [s["shape_id"] for s in shapes] == [k for k in index if k < 100]
    groups, per_shape = R.release_batches(shapes, 4)
    assert [list(g) for g in groups] == [[0, 1, 2], [], [3, 4, 5, 6]] and list(per_shape["batch"]) == [0] * 3 + [2] * 4
    onp.testing.assert_allclose(per_shape["scd_weight"], [1 / 9] * 3 + [1 / 12] * 4)   # 1 / (batch size x 3 batches)
    config = dataclasses.replace(MICRO, max_parts=20)
    off = lambda batch: batch["part_poses"] + onp.r_[0.05, 0, 0, 0, 0, 0, 0]
    r = R.evaluate(None, shapes, config, protocol=R.RELEASE_PROTOCOL, predict=off)
    assert (r["shapes"], r["of_shapes"]) == (7, 9)
    alone = [R.evaluate(None, [shapes[k] for k in g], config, protocol=R.RELEASE_PROTOCOL, predict=off,
                        batch_size=len(g))
             for g in groups if len(g)]
    want = sum(a["best"]["SCD"] for a in alone) / 3          # the empty batch counts in the divisor
    onp.testing.assert_allclose(r["best"]["SCD"], want, rtol=1e-12)
    stripped = [{k: v for k, v in s.items() if k != "index"} for s in shapes]     # filtered, then batched
    assert R.evaluate(None, stripped, config, protocol=R.RELEASE_PROTOCOL, predict=off)["shapes"] == 8
    m = {"scd": onp.zeros((2, 3)), "right": onp.ones((2, 3)), "parts": onp.ones((2, 3)), "pairs": onp.full((2, 3), 9),
         "kept": onp.array([[1, 0, 5], [0, 2, 0]]), "batch": onp.array([[0, 0, 2]] * 2)}
    assert R.release_best(m, 4)["kept"].tolist() == [0, 2, 5]                 # CA's best sample per batch
    assert R.release_best({k: v for k, v in m.items() if k != "batch"}, 4)["kept"].tolist() == [1, 0, 5]
    pooled = lambda key: sum(a["best"][key] * a["best"]["shapes"] for a in alone) / 7
    assert abs(r["best"]["PA_per_shape"] - pooled("PA_per_shape")) < 1e-9
    assert R.release_batches(shapes[:8], 4)[0][1].tolist() == [4, 5, 6, 7]   # not a whole split: as it stands
    for category in ("Chair", "Table", "Lamp"):    # data_sample/ has no shape over 20 parts: batches as before
        sample = R.load_split(R.DATA_SAMPLE, category, "test", n_points=16)
        assert all(s["index"][2] == [] for s in sample)
        groups, per_shape = R.release_batches(sample, 4)
        assert [g.tolist() for g in groups] == [[k, k + 1, k + 2, k + 3] for k in range(0, len(sample) - 3, 4)]
        assert "scd_weight" not in per_shape      # one batch size: SCD is the plain mean, as before


# The release recipe: each switch tested for what it means
RELEASE = dataclasses.replace(MICRO, max_parts=20, part_noise_dim=2)


def release_batch(seed=34):
    """A hand-built batch (parts 0 and 1 equivalent, geo class 1) with ground truth."""
    rng = onp.random.default_rng(seed)
    batch = random_batch(rng, RELEASE, [3, 3])
    batch["part_pcs"][:, 1] = batch["part_pcs"][:, 0]
    batch.update(geo_part_ids=onp.array([[1, 1, 0], [1, 1, 2]]),
                 groups=[(0, onp.array([0, 1])), (1, onp.array([0, 1]))],
                 part_poses=onp.concatenate([0.3 * rng.normal(size=(2, 3, 3)), random_quat(rng, (2, 3))], -1))
    return batch


def recorded(monkeypatch, name):
    """Record the arguments of every call of R.<name> (the function still runs)."""
    calls, original = [], getattr(R, name)
    monkeypatch.setattr(R, name, lambda *a: calls.append(a) or original(*a))
    return calls


def test_table2_iterations_with_every_switch_off_is_forward():
    batch, params = release_batch(), R.init_params(RELEASE, 0)
    z = R.sample_noise(onp.random.default_rng(0), RELEASE, 1, batch, R.model_of(RELEASE))[0]
    for a, b in zip(network(params, batch, RELEASE, z), R.table2_iterations(params, batch, RELEASE, z)[0]):
        onp.testing.assert_allclose(a, b, atol=1e-14)
    with pytest.raises(ValueError, match="release switches"):
        R.model_of(R.Config(release=("nope",)))


def test_release_shares_f_feat_and_f_concat():
    config = dataclasses.replace(RELEASE, release=("shared",))
    params, batch = R.init_params(config, 0), release_batch()
    assert all("f_feat" not in it and "f_concat" not in it for it in params["iters"])
    paper = R.init_params(RELEASE, 0)              # the same weights with the copies made equal
    for it in paper["iters"]:
        it["f_concat"] = params["f_concat"]
    paper["iters"][2]["f_feat"] = params["f_feat"]
    z = R.sample_noise(onp.random.default_rng(0), config, 1, batch, R.model_of(config))[0]
    for a, b in zip(network(params, batch, config, z), network(paper, batch, RELEASE, z)):
        onp.testing.assert_allclose(a, b, atol=1e-14)
    own = network(R.init_params(RELEASE, 0), batch, RELEASE, z)[-1]
    assert onp.abs(own - network(paper, batch, RELEASE, z)[-1]).max() > 1e-6


def test_release_start_pose_and_instance_label(monkeypatch):
    # (The release's [m_i; v_i] GRU input and [0; z] hidden start are not switches: they permute the rows of
    # weights drawn i.i.d., so they cannot change the distribution of any result.)
    config = dataclasses.replace(RELEASE, release=("T0_zero", "matching"))
    batch, params = release_batch(), R.init_params(config, 0)
    gru, decoder = recorded(monkeypatch, "progressive_encoder"), recorded(monkeypatch, "pose_head")
    z = R.sample_noise(onp.random.default_rng(0), config, 1, batch, R.model_of(config))[0]
    network(params, batch, config, z)
    _, r, _, h1, g1 = gru[0]
    F, H, Z = config.feat_dim, config.hidden_dim, config.noise_dim
    onp.testing.assert_allclose(r[..., :F], R.pointnet(params["pointnet"], batch["part_pcs"]))   # [v(0); m]
    onp.testing.assert_allclose(h1, onp.concatenate([z, onp.zeros((2, H - Z))], 1))              # [z; 0]
    onp.testing.assert_array_equal(h1, g1)
    x = decoder[0][1]                                             # f_pose's input [v(1); v(0); T(0); one-hot]
    start, onehot = x[..., 2 * F:2 * F + 7], x[..., 2 * F + 7:]
    assert onp.all(start == 0)                                                                    # T(0) = 0
    assert onp.all(onehot[0, 2] == 0) and onp.all(onehot[0, :2].sum(-1) == 1)                   # geo 0: zeros


def test_release_pooling_pools_equivalent_parts_at_odd_iterations():
    params, batch = R.init_params(RELEASE, 0)["iters"][1], release_batch()
    rng = onp.random.default_rng(35)
    v, pose = rng.normal(size=(2, 3, RELEASE.feat_dim)), batch["part_poses"]
    swapped = pose[:, [1, 0, 2]]                   # the poses of the two equivalent parts exchanged
    pooled = lambda p, t: R.pooled_graph_message(params, v, p, batch, t)[0]
    onp.testing.assert_allclose(pooled(pose, 1), pooled(swapped, 1), atol=1e-12)     # pooled: no difference
    plain = lambda p: R.graph_message(params, v, p, batch["part_valids"], 1)[0]
    assert onp.abs(plain(pose) - plain(swapped)).max() > 1e-6
    onp.testing.assert_allclose(pooled(pose, 0), R.graph_message(params, v, pose, batch["part_valids"], 0)[0])  # t = 0


def test_release_pooled_v_feeds_each_class_maximum_to_the_gru_with_v_own_gradient(monkeypatch):
    batch = release_batch()
    config = dataclasses.replace(RELEASE, release=("pooled_v",))
    params, F = R.init_params(config, 0), config.feat_dim
    z = R.sample_noise(onp.random.default_rng(0), config, 1, batch, R.model_of(config))[0]
    gru = recorded(monkeypatch, "progressive_encoder")
    network(params, batch, config, z)
    network(params, batch, RELEASE, z)
    (v0, v1, _), (w0, w1, _) = ([r[..., :F] for _, r, *_ in gru[k:k + 3]] for k in (0, 3))   # v_i halves of r_i
    onp.testing.assert_allclose(v0, w0)                                       # t = 0: as the paper
    onp.testing.assert_allclose(v1[:, 0], v1[:, 1])                           # t = 1: parts 0 and 1 (geo class 1)
    onp.testing.assert_allclose(v1[:, 0], onp.maximum(w1[:, 0], w1[:, 1]))    # read their maximum
    onp.testing.assert_allclose(v1[:, 2], w1[:, 2])                           # a part alone in its class: itself
    assert differs(w1[:, 0], w1[:, 1])
    v = onp.random.default_rng(1).normal(size=(2, 3, F))
    for t in (0, 1):                                                          # the gradient is v's own
        g = R.grad(lambda x: R.np.sum(R.aliased_pool(x, batch, t) * v))(v + 1.0)
        onp.testing.assert_allclose(g, v)


def pose_to_pose_gradient(config, params, batch, z, scale=3.0):
    """The gradient of T(2)'s sum w.r.t. iteration 1's f_pose, with T(1)'s own input to iteration 2's f_pose cut
    (its rows zeroed): what is left flows through the relation weights (f_feat of T(1)). -> largest |entry|.
    Iteration 2's f_edge, f_feat and f_rel (B-DGL's shared f_feat, f_rel2) are scaled by `scale`, so that the
    weights w_ij matter (RGL-NET's gradient ~1e-4; B-DGL's ~1e-9 at scale 1, its ReLUs die at 3)."""
    F, params = config.feat_dim, copy.deepcopy(params)
    params["iters"][1]["f_pose"]["hidden"]["W"][2 * F:2 * F + 7] = 0.0
    for k in ("f_edge", "f_feat", "f_rel", "f_rel2"):
        for layer in params["iters"][1].get(k, params.get(k, [])):
            layer["W"] *= scale
    g = R.grad(lambda p: R.np.sum(network(p, batch, config, z)[1]))(params)
    return onp.abs(R.flatten(g["iters"][0]["f_pose"])[0]).max()


def test_release_detach_pose_stops_the_relation_weights_gradient_into_earlier_poses():
    batch = release_batch()
    config = dataclasses.replace(RELEASE, release=("detach_pose",))
    params = R.init_params(config, 0)
    z = R.sample_noise(onp.random.default_rng(0), config, 1, batch, R.model_of(config))[0]
    for a, b in zip(network(params, batch, config, z), network(params, batch, RELEASE, z)):
        onp.testing.assert_allclose(a, b, atol=1e-14)                         # the same poses
    assert pose_to_pose_gradient(config, params, batch, z) == 0.0
    assert pose_to_pose_gradient(RELEASE, params, batch, z) > 1e-5          # the paper's: it flows


def test_release_dropout_masks_parts_not_shapes_and_is_off_at_evaluation(data_dir):
    config = dataclasses.replace(RELEASE, release=("dropout",), mon=2)
    batch = release_batch()
    mask = onp.stack(R.release_dropout(onp.random.default_rng(36), config, batch)["gru_dropout"])
    assert mask.shape == (2, 3, 3, 2 * config.feat_dim) and set(onp.unique(mask)) == {0, 1.25}
    assert 0.1 < (mask == 0).mean() < 0.3 and onp.any(mask[0, 0, 0] != mask[0, 0, 1])        # per part
    params = R.init_params(config, 0)
    z = R.sample_noise(onp.random.default_rng(0), config, 2, batch, R.model_of(config))
    model = R.model_of(config)
    on, off = (R.mon_loss(params, b, config, z, model=model) for b in ({**batch, "gru_dropout": list(mask)}, batch))
    ones = R.mon_loss(params, {**batch, "gru_dropout": list(onp.ones_like(mask))}, config, z, model=model)
    assert abs(on - off) > 1e-6 and abs(ones - off) < 1e-12
    same = {**batch, "part_pcs": batch["part_pcs"][[0, 0]], "part_valids": batch["part_valids"][[0, 0]],
            "instance_onehot": batch["instance_onehot"][[0, 0]], "geo_part_ids": batch["geo_part_ids"][[0, 0]]}
    zs = onp.repeat(z[:, :1], 2, axis=1)           # two copies of one shape with the same noise
    poses = network(params, {**R.tile_batch(same, 1), "gru_dropout": [mask[0]]}, config, zs[0])
    onp.testing.assert_allclose(poses[-1][0], poses[-1][1], atol=1e-12)   # one mask shared by the batch's shapes
    shapes = R.load_split(data_dir, "Chair", "test", n_points=config.n_points)
    a, b = (R.evaluate(params, shapes, c, 2, model=R.model_of(c))["best"]
            for c in (config, dataclasses.replace(config, release=())))
    assert a == b                                  # evaluation: no dropout


def test_release_losses_matching_shape_loss_and_min_of_batch_means():
    batch, rng = release_batch(), onp.random.default_rng(37)
    gt, pcs, valid = batch["part_poses"], batch["part_pcs"], batch["part_valids"]
    swapped = gt[:, [1, 0, 2]]                     # the equivalent parts exchanged: free after matching
    for geo, kept in (([1, 1, 0], 0), ([0, 0, 2], 1e-3)):   # geo class 0 is never matched by the release
        b = {**batch, "geo_part_ids": onp.array([geo, geo])}
        matching = dataclasses.replace(RELEASE, release=("matching",))
        lt = R.model_of(matching).losses([swapped], b, matching, 1)[0]
        assert (lt[0] < 1e-12) == (kept == 0) and lt[0] >= kept
    ls = lambda c: R.model_of(c).losses([gt + [0.3, 0, 0, 0, 0, 0, 0]], batch, c, 1)[2]
    want = R.release_shape_chamfer(gt + [0.3, 0, 0, 0, 0, 0, 0], gt, pcs, valid, 20, 3)
    onp.testing.assert_allclose(ls(dataclasses.replace(RELEASE, release=("shape_loss",))), want)
    assert onp.all(want < ls(RELEASE))             # n / 20 of d_c (and the origin can be nearest)
    rev_check(lambda p: R.release_shape_chamfer(p, gt, pcs, valid, 20, 3), gt + 0.05 * rng.normal(size=gt.shape))
    config = dataclasses.replace(RELEASE, release=("mon_batch",))
    params, z = R.init_params(config, 0), rng.normal(size=(3, 2, config.noise_dim))
    per_sample = [sum(w * l for w, l in
                      zip((1, 10, 1), R.assembly_losses(network(params, batch, config, z[s]), batch, config)))
                  for s in range(3)]
    onp.testing.assert_allclose(R.mon_loss(params, batch, config, z), min(onp.mean(per_sample, axis=1)))
    per = onp.array(per_sample)                                   # [S, B]
    onp.testing.assert_allclose(R.mon_loss(params, batch, RELEASE, z), per.min(0).mean())   # the paper: per shape
    assert per.min(0).mean() < per.mean(1).min() or len(set(per.argmin(0))) == 1


def test_release_adam_does_not_clip():
    x, g, config = onp.ones(3), onp.array([30.0, -40.0, 0.0]), dataclasses.replace(RELEASE, weight_decay=1.0)
    state = R.adam_init(x)
    unclipped = R.adam_step(x, g, state, dataclasses.replace(config, clip_norm=onp.inf))[0]
    no_clip = dataclasses.replace(config, release=("no_clip",))
    onp.testing.assert_allclose(R.optimiser_of(no_clip)(x, g, state, no_clip)[0], unclipped)
    assert onp.abs(R.adam_step(x, g, state, config)[0] - unclipped).max() > 1e-6


def test_release_recipe_trains_and_has_gradients(micro_data, tmp_path):
    config = dataclasses.replace(MICRO_TRAIN, steps=20, lr=1e-2, release=tuple(R.RELEASE_SWITCHES))
    assert R.run_config(R.parser().parse_args(["train", "--recipe", "release"])).release == tuple(R.RELEASE_SWITCHES)
    for flags, decay in (([], 1e-5), (["--weight-decay", "0"], 0.0)):    # the release's L2 (a flag given wins)
        tiny = R.run_config(R.parser().parse_args(["train", "--tiny", "--recipe", "release"] + flags))
        assert (tiny.weight_decay, tiny.decoupled_decay) == (decay, False) and R.Config.tiny().weight_decay == 0
    _, history = R.run_training(config, micro_data, [], tmp_path, seed=0, log_every=100)
    losses = onp.array(history["train"])[:, 1]
    assert losses[-5:].mean() < 0.85 * losses[:5].mean()
    batch, params = release_batch(), R.init_params(config, 0)
    batch = R.release_dropout(onp.random.default_rng(0), config, batch)
    z = R.sample_noise(onp.random.default_rng(0), config, 1, batch, R.model_of(config))[0]
    rev_check(lambda p: network(p, batch, config, z)[0], params)   # (pooling stops gradients at t = 1)


# ---------------------------------------------------------------- torch checkpoints
STORAGE_TYPES = {"float32": "FloatStorage", "float64": "DoubleStorage", "int64": "LongStorage"}
SYS_INFO = {"protocol_version": 1001, "little_endian": True, "type_sizes": {"short": 2, "int": 4, "long": 4}}


class Opcodes:
    """A pickle written opcode by opcode (protocol 2), each method returning the writer: memo indices are kept as
    Python's pickler (and torch.save's) keeps them, BINPUT n where an object is first written, BINGET n where the
    same object is met again."""
    def __init__(self):
        self.out, self.memo = [b"\x80\x02"], {}

    def op(self, *raw):
        self.out.extend(raw)
        return self

    def put(self, key=None):                                  # BINPUT (LONG_BINPUT past 255)
        n = self.memo[object() if key is None else key] = len(self.memo)
        return self.op(b"q" + bytes([n]) if n < 256 else b"r" + n.to_bytes(4, "little"))

    def once(self, key, raw):                                 # raw and BINPUT the first time, BINGET after
        n = self.memo.get(key)
        if n is None:
            return self.op(raw).put(key)
        return self.op(b"h" + bytes([n]) if n < 256 else b"j" + n.to_bytes(4, "little"))

    def text(self, s, key=None):                              # BINUNICODE; key: the same string object again
        return self.once(key or object(), b"X" + len(s.encode()).to_bytes(4, "little") + s.encode())

    def int(self, n):                                         # BININT1, BININT2 or BININT
        return self.op(b"K" + bytes([n]) if n < 256 else b"M" + n.to_bytes(2, "little") if n < 1 << 16
                       else b"J" + n.to_bytes(4, "little", signed=True))

    def ints(self, ns):                                       # a tuple of ints: () is not memoised
        self.op(b"(" * (len(ns) > 3))
        for n in ns:
            self.int(n)
        self.op(b"t" if len(ns) > 3 else b")\x85\x86\x87"[len(ns):len(ns) + 1])
        return self.put() if ns else self

    def glob(self, module, name):                             # GLOBAL
        return self.once((module, name), f"c{module}\n{name}\n".encode())


def torch_pickle(tensors, location="cpu", legacy=False, metadata=()):
    """The pickle torch.save writes for a state_dict, built here without torch's code. tensors: {name: (storage
    key, storage [n], offset, size, stride)}; a tensor is _rebuild_tensor_v2((persistent id), offset, size, stride,
    False, OrderedDict()), the legacy format's persistent id ending in None (no view); 'storage', a storage type
    and the location 'cpu' are one object each, met again (a CUDA location is a new string each time). metadata:
    two or more (module, version) pairs, the _metadata torch's state_dict carries (BUILD). torch 2.13's torch.save
    writes the same bytes (test_the_release_network_in_torch_computes_what_rgl_min_imports checks it)."""
    p = Opcodes().glob("collections", "OrderedDict").op(b")R").put().op(b"(")
    for name, (key, storage, offset, size, stride) in tensors.items():
        p.text(name).glob("torch._utils", "_rebuild_tensor_v2").op(b"((").text("storage", "storage")
        p.glob("torch", STORAGE_TYPES[storage.dtype.name]).text(key, ("key", key))
        p.text(location, "location" if location == "cpu" else None).int(storage.size)
        p.op(b"Nt" if legacy else b"t").put().op(b"Q").int(offset).ints(size).ints(stride).op(b"\x89")
        p.glob("collections", "OrderedDict").op(b")R").put().op(b"t").put().op(b"R").put()
    p.op(b"u")
    if metadata:
        p.op(b"}").put().text("_metadata").glob("collections", "OrderedDict").op(b")R").put().op(b"(")
        for module, version in metadata:
            p.text(module).op(b"}").put().text("version", "version").int(version).op(b"s")
        p.op(b"usb")
    return b"".join(p.out) + b"."


def contiguous(state):
    """{name: array} as torch.save stores a state_dict: each array its own storage, keys '0', '1' ..."""
    strides = lambda shape: tuple(int(onp.prod(shape[k + 1:])) for k in range(len(shape)))
    return {k: (str(n), onp.ascontiguousarray(x).ravel(), 0, x.shape, strides(x.shape)) for n, (k, x) in
            enumerate(state.items())}


def zip_with(path, pkl, records=()):
    """A zip of archive/data.pkl (the bytes pkl) and archive/<name> for each (name, bytes) of records."""
    with zipfile.ZipFile(path, "w") as z:
        for name, data in [("data.pkl", pkl)] + list(records):
            z.writestr(f"archive/{name}", data)
    return path


def torch_zip(path, tensors, metadata=()):
    """A zip-format torch.save file: data.pkl, the records torch 2.13 adds, data/<key> for each storage, version."""
    storages = {key: storage for key, storage, *_ in tensors.values()}
    records = [(".format_version", "1"), (".storage_alignment", "64"), ("byteorder", "little")]
    records += [(f"data/{key}", storage.tobytes()) for key, storage in storages.items()] + [("version", "3\n")]
    return zip_with(path, torch_pickle(tensors, metadata=metadata), records)


def torch_legacy(path, tensors, location="cuda:0", metadata=()):
    """A legacy torch.save file (torch < 1.6): magic number, protocol, sys_info, the object (persistent ids ending
    in None), its sorted storage keys, then each storage: its numel (8 bytes), its bytes."""
    storages = {key: storage for key, storage, *_ in tensors.values()}
    head = b"".join(pickle.dumps(x, protocol=2) for x in (0x1950a86a20f9469cfc6c, 1001, SYS_INFO))
    body = torch_pickle(tensors, location, True, metadata) + pickle.dumps(sorted(storages), protocol=2)
    path.write_bytes(head + body + b"".join(storages[k].size.to_bytes(8, "little") + storages[k].tobytes()
                                            for k in sorted(storages)))
    return path


def sample_tensors(rng):
    """A conv weight, a float64 vector, an int64 scalar and, as a CUDA GRU's flat weights are saved, two views of
    one storage (offset 6, a transposed stride)."""
    flat = rng.normal(size=20).astype("float32")
    tensors = contiguous({"conv.weight": rng.normal(size=(4, 3, 1)).astype("float32"),
                          "bias": rng.normal(size=5), "bn.num_batches_tracked": onp.array(7)})
    tensors.update({"gru.weight": ("9", flat, 0, (2, 3), (3, 1)), "gru.weight_t": ("9", flat, 6, (3, 2), (1, 3))})
    want = {name: onp.lib.stride_tricks.as_strided(s[offset:], size, [n * s.itemsize for n in stride])
            for name, (_, s, offset, size, stride) in tensors.items()}
    return tensors, want


def test_torch_checkpoints_of_both_formats_are_read_without_torch(tmp_path):
    tensors, want = sample_tensors(onp.random.default_rng(0))
    for path in (torch_zip(tmp_path / "zip.pth", tensors, [("", 1), ("bn", 2)]),
                 torch_legacy(tmp_path / "legacy.pth", tensors)):             # saved from a GPU: read as CPU
        got = R.read_torch(path)
        assert list(got) == list(want) and isinstance(got, dict)
        for k in want:
            assert got[k].dtype == want[k].dtype and onp.array_equal(got[k], want[k]), (path, k)
    assert got["gru.weight_t"][2, 1] == tensors["gru.weight"][1][6 + 2 * 1 + 1 * 3]         # offset + i s_0 + j s_1
    assert not got["bias"].flags.writeable
    assert not re.search(r"^\s*(import|from)\s+torch\b", (ROOT / "rgl_min.py").read_text(), re.M)
    run = python(f"import sys, rgl_min as R; R.read_torch({str(path)!r}); print('torch' in sys.modules)")
    assert run.stdout.split() == ["False"], run.stderr[-2000:]              # torch is never imported


def test_rgl_min_writes_data_pkl_byte_for_byte_as_torch(tmp_path):
    state = {"conv.weight": onp.arange(12.0, dtype="float32").reshape(4, 3, 1), "bias": onp.ones(3),
             "n": onp.array(0)}
    R.write_torch(tmp_path / "out.pth", state)
    with zipfile.ZipFile(tmp_path / "out.pth") as z:
        assert z.read("archive/data.pkl") == torch_pickle(contiguous(state))
        assert z.read("archive/byteorder") == b"little" and z.read("archive/version") == b"3\n"
        assert z.read("archive/data/0") == state["conv.weight"].tobytes()
    got = R.read_torch(tmp_path / "out.pth")
    assert all(onp.array_equal(got[k], state[k]) and got[k].dtype == state[k].dtype for k in state)


RELEASE_PAPER = R.Config(release=tuple(R.RELEASE_SWITCHES), noise_dim=32, dtype="float64")


@pytest.fixture(scope="module")
def release_state():
    """model_Ours.py's state_dict of random rgl_min weights (paper sizes), its BatchNorms' statistics randomised,
    with two of the modules its forward pass never runs."""
    params, rng = R.init_params(RELEASE_PAPER, 5), onp.random.default_rng(6)
    state = R.to_authors(params, RELEASE_PAPER)
    state.update({"mlp4_2.bn1.running_var": onp.ones(512), "seq2seqae_5.forward_decoder.gru.bias_hh_l0": onp.ones(768)})
    for key in [k for k in state if ".bn" in k and not k.endswith("tracked")]:
        state[key] = (rng.uniform(0.5, 1.5, state[key].shape) if key.endswith(("weight", "var"))
                      else 0.1 * rng.normal(size=state[key].shape))
    return params, state


def test_batchnorm_folding_by_hand(release_state):
    params, state = release_state
    state = dict(state, **{"mlp2.bn6.weight": onp.full(256, 3.0), "mlp2.bn6.bias": onp.full(256, 0.5),
                           "mlp2.bn6.running_mean": onp.ones(256), "mlp2.bn6.running_var": onp.full(256, 4 - 1e-5)})
    folded = R.from_authors(state, RELEASE_PAPER, "x.pth")["pointnet"][5]
    # BN(W x + b) = 3 (W x + b - 1) / sqrt(4 - 1e-5 + 1e-5) + 0.5 = 1.5 W x + 1.5 b - 1
    W, b = state["mlp2.mlp1.weight"].T, state["mlp2.mlp1.bias"]
    onp.testing.assert_allclose(folded["W"], 1.5 * W, rtol=1e-14)
    onp.testing.assert_allclose(folded["b"], 1.5 * b - 1, rtol=1e-14)
    onp.testing.assert_array_equal(W, params["pointnet"][5]["W"])


def test_folded_pointnet_is_the_releases_mlp2_with_batchnorm_in_eval_mode(release_state):
    _, state = release_state
    pcs = onp.random.default_rng(7).normal(size=(2, 3, 50, 3))
    bn = lambda k, x: ((x - state[f"mlp2.bn{k}.running_mean"]) / onp.sqrt(state[f"mlp2.bn{k}.running_var"] + 1e-5)
                       * state[f"mlp2.bn{k}.weight"] + state[f"mlp2.bn{k}.bias"])
    x = pcs
    for k in range(1, 6):                                       # relu(bn(conv1d(x))), conv1d with kernel size 1
        x = relu(bn(k, x @ state[f"mlp2.conv{k}.weight"][:, :, 0].T + state[f"mlp2.conv{k}.bias"]))
    want = relu(bn(6, x.max(axis=2) @ state["mlp2.mlp1.weight"].T + state["mlp2.mlp1.bias"]))
    got = R.pointnet(R.from_authors(state, RELEASE_PAPER, "x.pth")["pointnet"], pcs)
    onp.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


def test_the_releases_gru_f_rel_and_f_concat_read_the_imported_weights_in_their_own_orders(release_state):
    _, state = release_state
    params, rng = R.from_authors(state, RELEASE_PAPER, "x.pth"), onp.random.default_rng(8)
    F, H, Z = 256, 256, RELEASE_PAPER.noise_dim
    v, m, z, gru_in = rng.normal(size=F), rng.normal(size=F), rng.normal(size=Z), "seq2seqae_2.forward_decoder.gru."
    theirs = gru({k: state[gru_in + name + "_l0_reverse"] for k, name in (("W_ih", "weight_ih"), ("W_hh", "weight_hh"),
                                                                       ("b_ih", "bias_ih"), ("b_hh", "bias_hh"))},
                 onp.r_[m, v], onp.r_[onp.zeros(H - Z), z])              # the release: [m; v], from [0; z]
    ours = R.gru_cell(params["iters"][1]["gru_bwd"], onp.r_[v, m][None], onp.r_[z, onp.zeros(H - Z)][None])[0]
    onp.testing.assert_allclose(theirs, onp.roll(ours, -Z), rtol=1e-12)  # the same units, rolled by Z
    f = rng.normal(size=(1, 2, 128))
    theirs = sig(layers([{"W": state[f"relation_predictor_dense.mlp{k}.weight"].T,
                          "b": state[f"relation_predictor_dense.mlp{k}.bias"]} for k in (1, 2, 3)],
                        onp.r_[f[0, 1], f[0, 0]], last_relu=False))      # w_01 from [f_1; f_0]
    onp.testing.assert_allclose(theirs[0], R.relation_weights(params["iters"][2]["f_rel"], f)[0, 0, 1], rtol=1e-12)
    a, b = rng.normal(size=(2, 1, 1, H))
    theirs = dense({"W": state["feature_refiner.weight"].T, "b": state["feature_refiner.bias"]},
                   onp.r_[onp.roll(a[0, 0], -Z), onp.roll(b[0, 0], -Z)])
    onp.testing.assert_allclose(theirs, R.f_concat(params["f_concat"], a, b)[0, 0], rtol=1e-12)


def round_trip(path, paper, seed):
    """export --torch then import of init_params, in float32 and float64: the params back bit for bit, in their
    dtype. -> the last state_dict read."""
    for dtype in ("float32", "float64"):
        config = dataclasses.replace(paper, dtype=dtype)
        params = R.init_params(config, seed)
        R.write_torch(path, R.to_authors(params, config))
        state = R.read_torch(path)
        back = R.from_authors(state, config, path)
        assert onp.array_equal(R.flatten(back)[0], R.flatten(params)[0]) and R.flatten(back)[0].dtype == dtype
    return state


def test_export_and_import_give_back_the_params_bit_for_bit(tmp_path):
    state = round_trip(tmp_path / "net.pth", RELEASE_PAPER, 9)
    assert len([k for k in state if ".bn" not in k]) == 90 and not any(k.startswith(R.UNUSED) for k in state)
    identity = {"weight": 1, "bias": 0, "running_mean": 0, "num_batches_tracked": 0}     # each BatchNorm's
    for key in [k for k in state if ".bn" in k]:
        x, kind = state[key], key.rsplit(".", 1)[1]
        assert onp.all(onp.sqrt(x + R.BN_EPS) == 1 if kind == "running_var" else x == identity[kind]), key


def test_torch_file_refusals_name_the_file_and_the_key(tmp_path, release_state):
    tensors, _ = sample_tensors(onp.random.default_rng(0))
    good = torch_zip(tmp_path / "good.pth", tensors).read_bytes()
    legacy = torch_legacy(tmp_path / "legacy.pth", tensors).read_bytes()
    big = dict(tensors, bias=("1", onp.broadcast_to(0.0, 10 ** 7), 0, (5,), (1,)))   # 80 MB claimed, none stored
    outside = dict(tensors, bias=("1", onp.zeros(5), 3, (5,), (1,)))
    marker = tmp_path / "pwned"
    files = {"truncated.pth": (good[:len(good) // 2], "not a readable torch checkpoint (BadZipFile"),
             "cut.pth": (legacy[:-10], "field 'storage 9': expected 20 elements of float32, found 20, 70 bytes read"),
             "big.pth": (zip_with(tmp_path / "b", torch_pickle(big)).read_bytes(),
                         "refused to unpickle the persistent id ('storage', dtype('float64'), '1', 'cpu', 10000000)"),
             "outside.pth": (zip_with(tmp_path / "o", torch_pickle(outside), [("data/1", bytes(40))]).read_bytes(),
                             "refused to unpickle a tensor of size (5,), stride (1,) at 3 outside its storage"),
             "module.pth": (zip_with(tmp_path / "m", b"\x80\x02ctorch.nn.modules.linear\nLinear\n)\x81.").read_bytes(),
                            "refused to unpickle torch.nn.modules.linear.Linear: only tensors, OrderedDicts"),
             "open.pth": (pickle.dumps(Boom(marker), protocol=2), "refused to unpickle io.open")}
    for name, (data, message) in files.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(R.DataError) as err:
            R.read_torch(tmp_path / name)
        text = str(err.value)
        assert text.startswith(f"{tmp_path / name}: ") and message in text and "\n" not in text, (name, text)
    assert not marker.exists()                          # refused before it ran
    _, state = release_state
    for change, message in [(lambda s: s.pop("mlp5_2.quat.bias"), "'mlp5_2.quat.bias': expected a tensor of"),
                            (lambda s: s.update(extra=onp.ones(1)), "'extra': expected only the tensors of"),
                            (lambda s: s.update({"mlp2.mlp1.bias": onp.ones(64)}),
                             "'mlp2.mlp1.bias': expected shape (256,) (the paper's sizes), found (64,)")]:
        bad = dict(state)
        change(bad)
        with pytest.raises(R.DataError, match=re.escape(message)):
            R.from_authors(bad, RELEASE_PAPER, "x.pth")


def test_import_and_export_torch_on_the_command_line(tmp_path, release_state, capsys):
    _, state = release_state
    pth, out = tmp_path / "best_acc.pth", tmp_path / "authors"
    R.write_torch(pth, {"epoch": 812, "state_dict": state, "acc": 0.49})   # train.py's best_acc.pth
    argv = [str(a) for a in ["import", "--pth", pth, "--noise-dim", 32, "--category", "Chair", "--out", out]]
    assert R.main(argv) == 0
    imported, opt, run, config, _ = R.load_checkpoint(out / "checkpoint.npz")
    assert config == dataclasses.replace(RELEASE_PAPER, dtype="float32") and opt["step"] == 0
    assert run["category"] == "Chair" and run["imported"]["epoch"] == "812" and run["imported"]["acc"] == "0.49"
    assert run["imported"]["sha256"] == R.hashlib.sha256(pth.read_bytes()).hexdigest()
    assert run["imported"]["skipped"] == ["mlp4_2", "seq2seqae_5"]                 # named, not read
    want = R.from_authors(state, config, pth)
    assert onp.array_equal(R.flatten(imported)[0], R.flatten(want)[0])
    code, err = cli(argv, capsys)
    assert code == 2 and err.endswith("checkpoint.npz': expected no run there (--overwrite replaces it), found a run")
    code, err = cli(["import", "--pth", pth, "--noise-dim", 300, "--category", "Chair", "--out", out], capsys)
    assert code == 2 and err == "error: --noise-dim: field 'Z': expected at most 256, found 300"
    assert R.main(["export", "--torch", "--ckpt", str(out / "checkpoint.npz")]) == 0
    again = R.read_torch(out / "network.pth")
    assert onp.array_equal(R.flatten(R.from_authors(again, config, "n"))[0], R.flatten(imported)[0])
    flat = R.flatten(R.init_params(MICRO))[0]
    R.save_checkpoint(tmp_path / "tiny.npz", flat, R.adam_init(flat), {}, MICRO, {})
    code, err = cli(["export", "--torch", "--ckpt", tmp_path / "tiny.npz"], capsys)
    assert code == 2 and "expected RGL-NET --recipe release or B-DGL at the paper's sizes" in err


DGL_PAPER = R.Config(model="dgl", dtype="float64")          # B-DGL at train_dynamic.py's sizes (noise 16 per part)


def backup_names(state):
    """model_dynamic.py's state_dict with model_dynamic_backup.py's names (the released checkpoints'): mlp3s.0 as
    mlp3_1 ..."""
    name = lambda k: re.sub(r"^(mlp[345])s\.(\d)\.", lambda m: f"{m[1]}_{int(m[2]) + 1}.", k)
    return {name(k): x for k, x in state.items()}


@pytest.fixture(scope="module")
def dgl_state():
    """B-DGL's state_dict (model_dynamic.py's names) of random rgl_min dgl weights, its BatchNorms randomised."""
    params, rng = R.init_params(DGL_PAPER, 12), onp.random.default_rng(13)
    state = R.to_authors(params, DGL_PAPER)
    for key in [k for k in state if ".bn" in k and not k.endswith("tracked")]:
        state[key] = (rng.uniform(0.5, 1.5, state[key].shape) if key.endswith(("weight", "var"))
                      else 0.1 * rng.normal(size=state[key].shape))
    return params, state


def test_bdgl_export_and_import_give_back_the_params_bit_for_bit(tmp_path):
    state = round_trip(tmp_path / "net_network.pth", DGL_PAPER, 14)
    assert len(state) == 298 and len([k for k in state if ".bn" not in k]) == 118           # model_dynamic.py's
    assert {k.split(".")[0] for k in state} == {"mlp2", "mlp3s", "mlp4s", "mlp5s", "relation_predictor",
                                                "relation_predictor_dense", "pose_extractor"}
    assert state["mlp5s.4.mlp.weight"].shape == (512, 555) and state["mlp4s.0.conv1.weight"].shape == (512, 512, 1)
    assert all(onp.all(state[k] == 1) for k in state if k.endswith("bn2.weight"))           # BatchNorms: identity
    assert R.authors_config(state, "n") == dataclasses.replace(DGL_PAPER, dtype="float32")   # noise 16, from f_pose


def test_bdgl_batchnorm_folding_by_hand(dgl_state):
    params, state = dgl_state
    bn = {"weight": 2.0, "bias": -0.25, "running_mean": 0.5, "running_var": 16 - 1e-5}
    state = dict(state, **{f"mlp4s.2.bn3.{k}": onp.full(256, x) for k, x in bn.items()})
    folded = R.from_authors(state, DGL_PAPER, "x.pth")["iters"][2]["node"][2]
    # BN(W x + b) = 2 (W x + b - 0.5) / sqrt(16 - 1e-5 + 1e-5) - 0.25 = 0.5 W x + 0.5 b - 0.5
    W, b = state["mlp4s.2.conv3.weight"][:, :, 0].T, state["mlp4s.2.conv3.bias"]
    onp.testing.assert_allclose(folded["W"], 0.5 * W, rtol=1e-14)
    onp.testing.assert_allclose(folded["b"], 0.5 * b - 0.5, rtol=1e-14)
    onp.testing.assert_array_equal(W, params["iters"][2]["node"][2]["W"])


def test_bdgl_f_pose_and_relation_predictors_read_the_imported_weights_in_their_own_orders(dgl_state):
    _, state = dgl_state
    params, rng = R.from_authors(state, DGL_PAPER, "x.pth"), onp.random.default_rng(15)
    v0, v, onehot, pose, z = (rng.normal(size=n) for n in (256, 256, 20, 7, 16))
    mlp5 = lambda k: {"W": state[f"mlp5s.3.{k}.weight"].T, "b": state[f"mlp5s.3.{k}.bias"]}
    theirs = relu(dense(mlp5("mlp"), onp.r_[v0, v, onehot, pose, z]))           # md :274
    ours = R.relu(R.linear(params["iters"][3]["f_pose"]["hidden"], onp.r_[v, v0, pose, onehot, z]))  # forward_dgl
    onp.testing.assert_allclose(theirs, ours, rtol=1e-12)
    f = rng.normal(size=(1, 2, 128))
    for module, ours in (("relation_predictor", "f_rel2"), ("relation_predictor_dense", "f_rel")):   # odd, even t
        theirs = sig(layers([{"W": state[f"{module}.mlp{k}.weight"].T, "b": state[f"{module}.mlp{k}.bias"]}
                             for k in (1, 2, 3)], onp.r_[f[0, 1], f[0, 0]], last_relu=False))  # w_01 from [f_1; f_0]
        onp.testing.assert_allclose(theirs[0], R.relation_weights(params[ours], f)[0, 0, 1], rtol=1e-12)


def test_bdgl_either_names_load_and_refusals_name_the_file_and_the_key(dgl_state, tmp_path, capsys):
    params, state = dgl_state
    old = backup_names(state)                                  # model_dynamic_backup.py's
    assert "mlp3_1.conv1.weight" in old and "mlp5_5.quat.bias" in old and not any("s." in k[:5] for k in old)
    assert R.authors_config(old, "old.pth") == R.authors_config(state, "new.pth")
    assert onp.array_equal(R.flatten(R.from_authors(old, DGL_PAPER, "old.pth"))[0],
                           R.flatten(R.from_authors(state, DGL_PAPER, "new.pth"))[0])
    for names, change, message in [
            (state, lambda s: s.pop("mlp4s.3.conv2.bias"), "'mlp4s.3.conv2.bias': expected a tensor of B-DGL's"),
            (old, lambda s: s.pop("mlp4_4.conv2.bias"), "'mlp4_4.conv2.bias': expected a tensor of B-DGL's"),
            (state, lambda s: s.update({"mlp3_2.bn1.bias": onp.ones(512)}), "'mlp3_2.bn1.bias': expected only the "
                                                                            "tensors of B-DGL's Network")]:
        bad = dict(names)
        change(bad)
        with pytest.raises(R.DataError, match=re.escape(message)):
            R.from_authors(bad, DGL_PAPER, "x.pth")
    R.write_torch(tmp_path / "net_network.pth", old)
    out = tmp_path / "bdgl"
    assert R.main([str(a) for a in ["import", "--pth", tmp_path / "net_network.pth", "--category", "Lamp", "--out",
                                    out]]) == 0                # no --noise-dim: 16, read from f_pose
    imported, _, run, config, _ = R.load_checkpoint(out / "checkpoint.npz")
    assert config.model == "dgl" and config.part_noise_dim == 16 and run["imported"]["skipped"] == []
    assert run["imported"]["network"] == "B-DGL's Network (model_dynamic.py)" and run["category"] == "Lamp"
    assert R.main(["export", "--torch", "--ckpt", str(out / "checkpoint.npz")]) == 0
    again = R.read_torch(out / "network.pth")
    assert set(again) == set(state) and onp.array_equal(R.flatten(R.from_authors(again, config, "n"))[0],
                                                        R.flatten(imported)[0])
    R.write_torch(tmp_path / "other.pth", {"mlp2.conv1.weight": onp.ones((64, 3, 1))})
    new, other = tmp_path / "net_network.pth", tmp_path / "other.pth"
    for pth, flags, message in [(new, ["--noise-dim", 8], f"--noise-dim: field 'Z': expected 16, B-DGL's noise width "
                                 f"in {new} (or no --noise-dim), found 8"),
                                (other, [], f"{other}: field 'feature_refiner.weight': expected RGL-NET's network "
                                 "(model_Ours.py) or, with mlp4s.0 or mlp4_1, B-DGL's")]:
        code, err = cli(["import", "--pth", pth, "--category", "Lamp", "--out", tmp_path / "x", *flags], capsys)
        assert code == 2 and err.startswith("error: " + message) and "\n" not in err, err
    z8 = dataclasses.replace(DGL_PAPER, part_noise_dim=8)
    flat = R.flatten(R.init_params(z8))[0]
    R.save_checkpoint(tmp_path / "z8.npz", flat, R.adam_init(flat), {}, z8, {})
    code, err = cli(["export", "--torch", "--ckpt", tmp_path / "z8.npz"], capsys)
    assert code == 2 and err.endswith("found B-DGL, sizes part_noise_dim")         # model_dynamic.py's: 16


def release_poses(torch, mod, net, batch, z, dtype, dgl=False):
    """model_Ours.py's (or, dgl, B-DGL's model_dynamic.py's) Network.forward on an rgl_min batch (its inputs as
    train.py builds them), noise z as it draws it: [1, B, Z] (RGL-NET's), [B, P, 16] (B-DGL's); the instance one-hot
    [B, P, P] (model_Ours.py pads it to max_num_part) or [B, P, 20] (B-DGL's data holds 20 parts)."""
    valid, geo = batch["part_valids"], batch["geo_part_ids"]
    classes = [[list(onp.flatnonzero((geo[b] == g) & (valid[b] > 0))) for g in onp.unique(geo[b][valid[b] > 0])]
               for b in range(len(valid))]                          # utils.obtain_same_class_list
    onehot = batch["instance_onehot"] * (geo != 0)[..., None]      # class 0: zeros (utils.py)
    mod.np = type("numpy", (), {"float32": onp.float32, "random": type("r", (), {"normal": lambda size, **k: z})})
    t = lambda x: torch.tensor(x, dtype=dtype)
    with torch.no_grad():
        poses = net(mod.conf, t(valid[:, :, None] * valid[:, None, :]), t(valid), t(batch["part_pcs"]),
                    t(onehot[:, :, :20 if dgl else valid.shape[1]]), classes)
    return [p.numpy() for p in poses]


def release_module(monkeypatch, torch, path):
    """A release's model file (model_Ours.py, model_dynamic.py) as a module, the imports its forward pass never uses
    stubbed, .cuda() a no-op (on the CPU)."""
    import importlib.util
    for name in ("ipdb", "cd", "cd.chamfer", "quaternion"):
        monkeypatch.setitem(sys.modules, name, type(sys)(name))
    sys.modules["cd.chamfer"].chamfer_distance = sys.modules["quaternion"].qrot = None
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    monkeypatch.setattr(torch.Tensor, "cuda", lambda self, *args, **kwargs: self)
    return mod


def release_differences(torch, mod, net, config, rng, monkeypatch, tmp_path):
    """net (loaded with rgl_min's export) with its BatchNorm statistics randomised, saved by torch and imported by
    rgl_min, in eval mode, against that import: {category: [max |pose difference| over every iteration and valid
    part, the release in float64 (its .float() casts no-ops), in float32]}, a chair, table and lamp batch of 3 sizes
    (padding); z as rgl_min draws it, [B, Z] or (model dgl) [B, P, Z], and to the release as it draws it."""
    for bn in [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm1d)]:
        for x, low, high in ((bn.weight.data, 0.5, 1.5), (bn.bias.data, -0.2, 0.2), (bn.running_mean, -0.2, 0.2),
                             (bn.running_var, 0.5, 1.5)):
            x.copy_(torch.tensor(rng.uniform(low, high, x.shape)))
    torch.save(net.state_dict(), tmp_path / "randomised.pth")
    params = R.from_authors(R.read_torch(tmp_path / "randomised.pth"), config, "randomised.pth")
    net.eval()
    worst, dgl = {}, config.model == "dgl"
    for category in ("Chair", "Table", "Lamp"):
        shapes = R.load_split(R.DATA_SAMPLE, category, "test", n_points=200)[:3]      # 3 sizes: padding
        batch = R.make_batch(shapes, dtype="float64")
        shape = R.model_of(config).noise_shape(config, *batch["part_valids"].shape)
        z = rng.normal(size=shape).astype("float32")                                  # as the release draws it
        ours = R.model_of(config).network(params, batch, config, z.astype("float64"))
        z = z if dgl else z[None]
        with monkeypatch.context() as m:
            m.setattr(torch.Tensor, "float", lambda self, *args, **kwargs: self)
            torch.set_default_dtype(torch.float64)
            theirs64 = release_poses(torch, mod, net.double(), batch, z, torch.float64, dgl)
            torch.set_default_dtype(torch.float32)
        theirs32 = release_poses(torch, mod, net.float(), batch, z, torch.float32, dgl)
        valid = batch["part_valids"] > 0
        worst[category] = [max(float(onp.abs(a - b)[valid].max()) for a, b in zip(ours, theirs))
                           for theirs in (theirs64, theirs32)]
    return worst


@pytest.mark.skipif(not R.os.environ.get("RGL_NET_RELEASE"), reason="RGL_NET_RELEASE names no checkout of the release")
def test_the_release_network_in_torch_computes_what_rgl_min_imports(tmp_path, monkeypatch, capsys):
    """The measuring instrument (torch, outside rgl_min): RGL-NET's model_Ours.py (RGL_NET_RELEASE=<its files>),
    loaded with rgl_min's export, its BatchNorm statistics randomised, in eval mode, against rgl_min's import of
    the same file: the poses of every iteration, chair, table and lamp batches with padding; the release in float64
    (its .float() casts made no-ops) to 1e-12, in its own float32 to 1e-6. And torch_zip and torch_legacy above
    write what torch.save writes, byte for byte."""
    torch = pytest.importorskip("torch")
    mod = release_module(monkeypatch, torch, pathlib.Path(R.os.environ["RGL_NET_RELEASE"], "models", "model_Ours.py"))
    config, rng = RELEASE_PAPER, onp.random.default_rng(10)
    mod.conf = type("conf", (), dict(feat_len=256, max_num_part=20, hidden_size=256, noise_dim=config.noise_dim,
                                     iter=3, noise_scale=1.0, device="cpu"))
    R.write_torch(tmp_path / "export.pth", R.to_authors(R.init_params(config, 11), config))
    torch.manual_seed(0)
    net = mod.Network(mod.conf)
    left = net.load_state_dict(torch.load(tmp_path / "export.pth"), strict=False)
    assert not left.unexpected_keys and all(k.startswith(R.UNUSED) for k in left.missing_keys)
    worst = release_differences(torch, mod, net, config, rng, monkeypatch, tmp_path)
    with capsys.disabled():
        print("\nmodel_Ours.py (torch) vs rgl_min's import, max |pose difference| over 3 iterations, float64 / "
              "the release in float32:", {k: f"{a:.1e} / {b:.1e}" for k, (a, b) in worst.items()})
    assert all(a <= 1e-12 and b <= 1e-6 for a, b in worst.values())
    state = net.state_dict()                          # this file's writers: torch.save's bytes
    arrays = {k: v.numpy() for k, v in state.items()}
    metadata = [(k, v["version"]) for k, v in state._metadata.items()]
    torch.save(state, tmp_path / "torch.pth")
    with zipfile.ZipFile(tmp_path / "torch.pth") as z:
        assert z.read("torch/data.pkl") == torch_pickle(contiguous(arrays), metadata=metadata)
    torch.save(state, tmp_path / "legacy.pth", _use_new_zipfile_serialization=False)
    keys = {k: str(v.untyped_storage()._cdata) for k, v in state.items()}       # the legacy keys: addresses
    legacy = {k: (keys[k],) + t[1:] for k, t in contiguous(arrays).items()}
    assert (tmp_path / "legacy.pth").read_bytes() == torch_legacy(tmp_path / "ours.pth", legacy, "cpu",
                                                                  metadata).read_bytes()


@pytest.mark.skipif(not R.os.environ.get("BDGL_RELEASE"), reason="BDGL_RELEASE names no checkout of B-DGL's release")
def test_the_bdgl_network_in_torch_computes_what_rgl_min_imports(tmp_path, monkeypatch, capsys):
    """As the test above, for B-DGL's models/model_dynamic.py (BDGL_RELEASE=<exps/Our_Method-dynamic_graph_learning>,
    train_dynamic.py's defaults: feat_len 256, iter 5, max_num_part 20), strictly loaded with rgl_min's export of
    model dgl, against rgl_min's import (forward_dgl): the poses of all 5 iterations. Measured (torch 2.13): 6e-13 in
    float64, the size of MLP5's q / sqrt(1e-12 + |q|^2) against pose_head's (release_pose_head); 1.3e-7 in float32."""
    torch = pytest.importorskip("torch")
    mod = release_module(monkeypatch, torch, pathlib.Path(R.os.environ["BDGL_RELEASE"], "models", "model_dynamic.py"))
    mod.conf = type("conf", (), dict(feat_len=256, max_num_part=20, iter=5, device="cpu"))
    R.write_torch(tmp_path / "export.pth", R.to_authors(R.init_params(DGL_PAPER, 16), DGL_PAPER))
    torch.manual_seed(0)
    net = mod.Network(mod.conf)
    net.load_state_dict(torch.load(tmp_path / "export.pth"), strict=True)
    worst = release_differences(torch, mod, net, DGL_PAPER, onp.random.default_rng(17), monkeypatch, tmp_path)
    with capsys.disabled():
        print("\nmodel_dynamic.py (torch) vs rgl_min's import, max |pose difference| over 5 iterations, float64 / "
              "the release in float32:", {k: f"{a:.1e} / {b:.1e}" for k, (a, b) in worst.items()})
    assert all(a <= 1e-12 and b <= 1e-5 for a, b in worst.values())


# ---------------------------------------------------------------- experiments
def test_experiment_runner_writes_every_section(tmp_path, monkeypatch):
    monkeypatch.setattr(R, "CURVE_STEPS", (1,))
    monkeypatch.setattr(R, "EARLY", 1)                       # the claims again after 1 of the 2 steps
    monkeypatch.setattr(R, "cell_seconds", lambda ex, name, category: 1.0)       # (44 settings; timed elsewhere)
    base = R.Config.tiny(n_points=16, pointnet_widths=(8,), feat_dim=8, edge_widths=(8,), feat_widths=(8, 4),
                         rel_widths=(4,), pose_width=8, part_noise_dim=2, batch_size=2)
    counts = {"Chair": 10, "Table": 3, "Lamp": 3}
    report = R.run_experiments(R.EXPERIMENTS, (0,), 2, tmp_path, workers=1, base=base, counts=counts).read_text()
    assert report.startswith("# rgl_min") and report.index("## The paper's claims, tested") < report.index("## table1")
    for section in R.EXPERIMENTS:
        assert f"## {section}\n" in report
    assert "| RGL-NET | Lamp |" in report and "| random | Chair |" in report and "s of training and evaluation" in \
        report
    assert "| release, training as the paper | Chair |" in report and "| comparison | category |" in report
    assert "| recipes: paper recipe vs release recipe | Chair | PA | no claim |" in report
    assert "| B-DGL | CA, Eq. 17 |" in report and report.count("## The paper's claims, tested") == 1
    assert "| table1: RGL-NET vs B-DGL | Lamp | CA |" in report and "| noise: V_E at 64 vs 32 | Chair | V_E |" in report
    assert "| B-LSTM (as released) | Chair |" in report and "0.0131 / 21.77 / 6.8 |" in report   # the paper's B-LSTM
    assert "vs B-LSTM (as released)" not in report                    # the claims read the common-protocol rows
    study = R.Study(tmp_path, 2, (0,), "", base)
    noise = json.loads((R.cell_dir(study, "noise 16", "Chair", 0) / "result.json").read_text())
    assert len(noise["paper"]["kept"]) == len(noise["release"]["kept"]) == 2 and onp.shape(noise["loss"]) == (10, 2)
    assert R.experiment_data(tmp_path, counts)[1] == json.loads(next(tmp_path.glob("data_*/made.json")).read_text())
    assert "| table2: complete vs without attention | Chair | PA | not in the paper |" in report
    assert "| attention, no weight decay: own-class share vs uniform weights at t = 2 | Chair | attention |" in report
    assert "| at 1 steps |" in report and "verdicts changed with training length" in report
    rgl = json.loads((R.cell_dir(study, "RGL-NET", "Chair", 0) / "result.json").read_text())
    assert sorted(rgl["curve"]) == ["1", "2"] and rgl["curve"]["2"]["paper"] == rgl["paper"]
    assert rgl["curve"]["1"]["paper"] != rgl["paper"] and len(rgl["attention"]["1"]["share"]) == 2
    grid = (tmp_path / "GRIDS.md").read_text()                         # every claim, one line per comparison
    assert "## table1\n\n| comparison | SCD | PA | CA |\n" in grid and "| RGL-NET vs B-DGL (Lamp) | " in grid
    assert "| missing 20 %: RGL-NET vs B-DGL (Chair) | " in grid and "| V_E at 64 vs 32 (Chair) | " in grid
    assert "| attention, no weight decay: legs' share to legs (of legs and backs) vs uniform weights at t = 2 " in grid
    claims = report.split("## The paper's claims, tested")[1].split("\n## ")[0].count("\n| ") - 1   # (its head)
    entries = [c for line in grid.splitlines() if line.startswith("| ") and not line.startswith("| comparison")
               for c in line.split(" | ")[1:] if c.strip(" |")]
    assert len(entries) == claims and all(re.search(r"\] [✓✗?]$", c.split(";")[0].strip(" |")) for c in entries)
    for fig in ("noise.png", "missing.png", "missing_example.png", "recovery.png", "qualitative.png",
                "curves_table1.png", "curves_table4.png", "curves_weight_decay.png"):
        assert (tmp_path / fig).stat().st_size > 0


def test_baselines_as_released_train_as_their_scripts_and_stay_out_of_the_claims():
    ex = R.Study(pathlib.Path("/nowhere"), 10, (0,), "", R.Config.tiny())
    lstm, glob = (R.cell_config(ex, f"B-{n} (as released)") for n in ("LSTM", "Global"))
    assert (lstm.mon, glob.mon, lstm.feat_dim, glob.feat_dim) == (5, 5, 32, 32)     # MoN 5, half-width F
    assert lstm.match_points == 0 and glob.match_points > 0 and lstm.hidden_dim == R.Config.tiny().hidden_dim
    assert all(R.cell_config(ex, n).mon == 3 and R.cell_config(ex, n).match_points > 0 for n in ("B-LSTM", "B-Global"))
    assert R.TEST_BATCHES == {"B-LSTM (as released)": 2}
    names, pairs = R.TABLES["table1"][0], [b for _, b in R.CLAIMS["table1"][0]]
    assert {"B-LSTM (as released)", "B-Global (as released)"} <= set(names) and not any("released" in b for b in pairs)


def test_an_interrupted_experiment_keeps_its_finished_cells_and_a_rerun_continues(tmp_path, monkeypatch, capsys):
    base = R.Config.tiny(n_points=16, pointnet_widths=(8,), feat_dim=8, edge_widths=(8,), feat_widths=(8, 4),
                         rel_widths=(4,), pose_width=8, batch_size=2)
    calls, real = [], R.run_training

    def run_training(*args, **kw):                            # Ctrl-C after step 1 of the third cell
        calls.append(kw.get("resume", args[6] if len(args) > 6 else False))
        inner = kw.pop("on_step")

        def stop(step, state):
            inner(step, state)
            if step == 1 and len(calls) == 3:
                R.signal.raise_signal(R.signal.SIGINT)
        return real(*args, **kw, on_step=stop)
    monkeypatch.setattr(R, "run_training", run_training)
    run = lambda: R.run_experiments(["table4"], (0,), 2, tmp_path, workers=1, base=base, counts={"Chair": 10})
    with pytest.raises(KeyboardInterrupt):
        run()
    cells = sorted((tmp_path / "cells").iterdir())
    assert [(c / "result.json").is_file() for c in cells].count(True) == 2 and len(cells) == 3
    stopped = next(c for c in cells if not (c / "result.json").is_file())
    assert R.load_checkpoint(stopped / "checkpoint.npz")[1]["step"] == 1
    done = {c: (c / "result.json").read_bytes() for c in cells if c != stopped}
    capsys.readouterr()
    assert run().is_file() and "4 training runs to go (of 2 steps; 2 of its 6 cells finished before)" in \
        capsys.readouterr().out
    assert calls[3] is True and all(resume is False for resume in calls[4:])      # the stopped cell resumed
    assert all((c / "result.json").read_bytes() == b for c, b in done.items())


def test_paired_interval_removes_the_shape_spread():
    rng = onp.random.default_rng(11)
    b = [{"x": rng.normal(size=30)} for _ in range(3)]                  # 3 seeds x 30 shapes, widely spread
    a = [{"x": d["x"] + 1.0} for d in b]                                 # the same shapes, one better
    mean = lambda m: m["x"].mean(-1)
    ma, mb, lo, hi = R.paired(a, b, mean)
    assert abs(ma - mb - 1) < 1e-12 and abs(lo - 1) < 1e-12 and abs(hi - 1) < 1e-12
    _, _, lo, hi = R.paired(b, [{"x": rng.permutation(d["x"])} for d in b], mean)   # shapes unpaired: no lead
    assert lo < 0 < hi


def test_claim_verdicts_and_the_scd_direction():
    stat = lambda m: m["scd"].mean(-1)
    low = [{"scd": onp.full(5, 0.01 + 0.001 * k)} for k in range(3)]     # 3 seeds, each 0.01 below
    high = [{"scd": onp.full(5, 0.02 + 0.001 * k)} for k in range(3)]
    assert R.claim_row("x", "Chair", "SCD", (0.1, 0.2), low, high, stat)[0] == "agrees"
    assert R.claim_row("x", "Chair", "SCD", (0.1, 0.2), high, low, stat)[0] == "disagrees"
    assert R.claim_row("x", "Chair", "SCD", (0.1, 0.2), low[:1], high[:1], stat)[0] == "cannot tell"   # one seed
    assert R.claim_row("x", "Chair", "PA", (2, 1), [{"scd": onp.array([0.0, 1.0])}] * 3,
                       [{"scd": onp.array([1.0, 0.0])}] * 3, stat)[0] == "cannot tell"
    shares = R.claim_row("x", "Chair", "attention", "p", [{"scd": onp.full(5, 0.3125)}] * 2,
                         [{"scd": onp.full(5, 0.25)}] * 2, stat)[1]
    assert shares[4] == "0.312 vs 0.250"                                # attention shares keep three decimals


def test_replication_counts_agreeing_verdicts_and_intervals_holding_the_other_lead():
    row = lambda what: [what, "Chair", "PA"]
    first = [("agrees", row("a"), (1.0, 0.5, 1.5)), ("cannot tell", row("b"), (0.2, -0.3, 0.7))]
    second = [("agrees", row("a"), (1.2, 0.4, 2.0)), ("agrees", row("b"), (0.9, 0.1, 1.7))]
    text = R.replication(first, second, (0, 1), (2, 3))
    assert "1 of 2 verdicts agree with those of seeds [0, 1] (50 %: 1 agrees both times, 0 disagrees both times, " \
           "0 cannot tell both times)" in text
    assert "hold the second's lead for 1 of 2 claims, the second's hold the first's for 2." in text
    assert "b / Chair / PA: cannot tell then agrees" in text and "a / Chair" not in text


def test_experiments_replicate_trains_the_second_seed_set_and_compares(tmp_path, capsys):
    base = R.Config.tiny(batch_size=2, n_points=16, match_points=8)
    report = R.run_experiments(["table3"], (0,), 2, tmp_path, workers=1, base=base, counts={"Chair": 10},
                               again=(1,)).read_text()
    assert sorted(c.name[-5:] for c in (tmp_path / "cells").iterdir()) == ["_s0_2"] * 4 + ["_s1_2"] * 4
    assert "## Replication" in report and "from seeds [1]" in report and "of 6 verdicts agree" in report
    out = capsys.readouterr().out
    assert out.startswith("experiments: 8 training runs to go (of 2 steps; 0 of its 8 cells finished before), 1 at "
                          "a time: about 0 h 00 min (a training step and 8 scored test shapes timed per setting, on "
                          "idle cores)\n")
    lines = [line for line in out.splitlines() if line.startswith("cell ")]
    assert len(lines) == 8 and lines[-1].startswith("cell 8 of 8 (") and "; 0 left, about 0 h 00 min" in lines[-1]
    assert "; 6 left, about 0 h 0" in lines[1]


def test_experiments_refuse_a_finished_cell_whose_config_has_changed(tmp_path, monkeypatch):
    base = R.Config.tiny(batch_size=2, n_points=16, match_points=8)
    monkeypatch.setattr(R.Config, "tiny", classmethod(lambda cls, **kw: dataclasses.replace(base, **kw)))
    R.run_experiments(["table3"], (0,), 2, tmp_path, workers=1, counts={"Chair": 10})
    changed = dataclasses.replace(base, lr=1e-3)                        # the preset changed, the cells' names did not
    monkeypatch.setattr(R.Config, "tiny", classmethod(lambda cls, **kw: dataclasses.replace(changed, **kw)))
    with pytest.raises(R.DataError, match=rf"checkpoint.npz: field 'config': .*lr: {base.lr} \(this run: 0.001\)"):
        R.run_experiments(["table3"], (0,), 2, tmp_path, workers=1, counts={"Chair": 10})


def test_paired_interval_is_at_least_the_t_interval_over_seeds():
    # 5 seeds whose leads are 1, 3, -1, 2, 0 on identical shapes: the shapes add no spread, the seeds do.
    # t interval: mean 1, sd = sqrt(10 / 4) = 1.581, t(0.975, 4) = 2.776: 1 -+ 2.776 x 1.581 / sqrt(5) = [-0.963, 2.963]
    b = [{"x": onp.zeros(4)} for _ in range(5)]
    a = [{"x": onp.full(4, d)} for d in (1.0, 3.0, -1.0, 2.0, 0.0)]
    ma, mb, lo, hi = R.paired(a, b, lambda m: m["x"].mean(-1))
    assert (ma, mb) == (1.0, 0.0)
    assert lo == pytest.approx(-0.963, abs=1e-3) and hi == pytest.approx(2.963, abs=1e-3)


def test_figure_is_summarise_vectorised():
    rng = onp.random.default_rng(12)
    parts, pairs = rng.integers(2, 9, 7), rng.integers(0, 6, 7)
    m = {"scd": rng.random(7), "parts": parts, "right": rng.integers(0, 2, 7) * parts // 2,
         "pairs": pairs, "kept": pairs // 2, "rot": rng.random(7)}
    for protocol, scoring in R.PROTOCOLS.items():
        want = scoring.summarise(m)
        for metric in ("SCD", "PA", "CA"):
            assert abs(R.figure(m, metric, protocol) - want[metric]) < 1e-12


def test_every_claim_is_the_papers_direction():
    for key, (pairs, metrics) in [(k, v) for k, v in R.CLAIMS.items() if k in R.PAPER]:   # recipes: no claim
        for a, b, c, m in [(a, b, c, m) for a, b in pairs for c in R.TABLES[key][1] for m in metrics]:
            k, (pa, pb) = "SCD PA CA".split().index(m), [R.PAPER[key].get((n, c), R.PAPER[key].get(n)) for n in (a, b)]
            if pb is None:                                   # without attention: a row the paper does not have
                continue
            assert (pa[k] < pb[k]) if m == "SCD" else (pa[k] > pb[k]), (key, a, b, c, m)


def test_one_prediction_scored_as_evaluate_scores_it(micro_data):
    params, shapes = R.init_params(MICRO_TRAIN, 0), micro_data[:5]
    res = R.sample_results(params, shapes, MICRO_TRAIN, seed=4, loss=True, samples=3)
    for protocol, metrics in (("paper", ("SCD", "PA", "CA")), ("release", ("SCD", "PA"))):
        scoring = R.PROTOCOLS[protocol]
        want = R.evaluate(params, shapes, MICRO_TRAIN, 3, scoring, seed=4, batch_size=len(shapes))["best"]
        got = scoring.summarise(scoring.best(res[protocol], R.RELEASE_BATCH))
        assert all(abs(got[m] - want[m]) < 1e-9 for m in metrics)
    assert res["paper"]["loss"].shape == (3, 5) and (res["paper"]["loss"] > 0).all()


def test_experiments_refuses_zero_seeds_a_shard_past_the_last_and_full_with_only(tmp_path, capsys):
    code, err = cli(["experiments", "--tiny", "--seeds", "0", "--out", tmp_path], capsys)
    assert code == 2 and "--seeds: expected an integer >= 1, found '0'" in err and not list(tmp_path.iterdir())
    code, err = cli(["experiments", "--tiny", "--shard", "16/16", "--out", tmp_path], capsys)
    assert code == 2 and "--shard: expected K/N, the K-th of N slices (0 <= K < N), found '16/16'" in err
    code, err = cli(["experiments", "--tiny", "--full", "--only", "table3", "--out", tmp_path], capsys)
    assert code == 2 and "argument --only: not allowed with argument --full" in err and not list(tmp_path.iterdir())


MINI = dict(base=R.Config.tiny(n_points=16, pointnet_widths=(8,), feat_dim=8, edge_widths=(8,), feat_widths=(8, 4),
                               rel_widths=(4,), pose_width=8, batch_size=2, match_points=8), counts={"Chair": 10})


def test_the_default_experiments_are_the_headline_comparisons_and_report_trains_nothing(tmp_path, capsys):
    path = R.run_experiments(list(R.HEADLINE), (0, 1), 2, tmp_path, workers=1, rows=R.HEADLINE, train=False, **MINI)
    report = path.read_text()
    assert "Command: `python rgl_min.py experiments --tiny --seeds 2 --steps 2`" in report
    assert "**Not finished: 18 of 18 cells, so table1, table2, table3 wait** (`--report`" in report   # 9 per seed
    for name in ("B-Global", "B-LSTM", "B-DGL", "RGL-NET w/o MoN", "complete", "without attention", "without L_t"):
        assert f"{name} / Chair / 1" in report
    assert "(as released) /" not in report and "/ Lamp /" not in report and not (tmp_path / "cells").exists()
    out = capsys.readouterr().out                                 # no data made, no step timed, nothing trained
    assert not list(tmp_path.glob("data_*")) and "training runs to go" not in out and "0 of 18 cells finished" in out


def test_experiment_shards_train_disjoint_cells_and_merge_into_one_report(tmp_path, monkeypatch):
    monkeypatch.setattr(R, "CURVE_STEPS", (1,))
    monkeypatch.setattr(R, "EARLY", 1)
    real = R.train_cell

    def train_cell(job, claim):                               # which process trained which cell
        with open(tmp_path / "trained.txt", "a") as log:
            log.write(f"{R.os.getpid()} {claim.parent.name}\n")
        return real(job, claim)
    monkeypatch.setattr(R, "train_cell", train_cell)
    pair = {"table2": (["complete", "without attention"], ("Chair",))}            # two cells
    run = lambda root, **kw: R.run_experiments(["table2"], (0,), 2, tmp_path / root, workers=1, rows=pair, **MINI,
                                               **kw)
    fork = R.multiprocessing.get_context("fork")
    shards = [fork.Process(target=run, args=("shared",), kwargs={"shard": (k, 2)}) for k in (0, 1)]
    for p in shards:
        p.start()
    for p in shards:
        p.join(120)
    assert [p.exitcode for p in shards] == [0, 0]
    trained = [line.split() for line in (tmp_path / "trained.txt").read_text().splitlines()]
    by = {pid: {cell for p, cell in trained if p == pid} for pid, _ in trained}
    assert len(trained) == 2 and len({cell for _, cell in trained}) == 2 and [len(c) for c in by.values()] == [1, 1]
    merged, alone = run("shared", train=False), run("alone")
    same = lambda path: re.sub(r"\d+ s\b", "N s", path.read_text())                  # times differ, nothing else
    assert same(merged) == same(alone) and "**Not finished" not in same(merged)
    assert same(merged.with_name("GRIDS.md")) == same(alone.with_name("GRIDS.md"))
    grid = merged.with_name("GRIDS.md").read_text()
    number = r"-?(\d+\.\d|inf)"                                                  # (one seed: no interval)
    assert re.search(r"## table2\n\n\| comparison \| PA \| CA \|\n\|---\|---\|---\|\n\| complete vs without "
                     rf"attention \(Chair\) \| {number} \[{number}, {number}\] \?; {number} \[.*\] \? \|", grid)


def test_a_cell_claimed_by_a_live_process_is_left_to_it_and_a_crashed_ones_taken_over(tmp_path, capsys):
    ex, host = R.Study(tmp_path, 2, (0,), "", MINI["base"]), R.os.uname().nodename
    dead = subprocess.Popen(["true"])                                  # a process id that has ended
    dead.wait()
    for name, (who, pid, age) in {"all losses": (host, R.os.getppid(), 0), "without L_s": (host, dead.pid, 0),
                                  "without L_r": ("elsewhere", 1, R.CLAIM_TIMEOUT + 5)}.items():
        out = R.cell_dir(ex, name, "Chair", 0)
        out.mkdir(parents=True)
        R.write_json(out / "claim.json", {"host": who, "pid": pid, "start": 0.0})
        R.os.utime(out / "claim.json", (R.time.time() - age,) * 2)
    report = R.run_experiments(["table3"], (0,), 2, tmp_path, workers=1, **MINI).read_text()
    out = capsys.readouterr().out
    assert f"taking over the claim of {host} pid {dead.pid} (from {R.time.ctime(0)}): that process is gone" in out
    assert re.search(r"taking over the claim of elsewhere pid 1 \(from .*\): silent 90\d s", out)
    assert "(all losses, Chair, 0): left to the process that holds its claim.json; " in out
    assert "**Not finished: 1 of 4 cells, so table3 wait** (`--report` writes this file again): all losses / Chair " \
           "/ 0" in report
    assert [c.name for c in tmp_path.glob("cells/*/claim.json")] == ["claim.json"]     # the live one, kept
    assert all((R.cell_dir(ex, name, "Chair", 0) / "result.json").is_file() for name in ("without L_s", "without L_r"))


# ---------------------------------------------------------------- speed-ups and the bench
def test_float32_end_to_end():
    config = R.Config.tiny()
    batch = R.bench_batch(config, 2, 5, config.n_points)
    params = R.init_params(config, 0)
    z = R.sample_noise(onp.random.default_rng(0), config, 2, batch, R.model_of(config))
    assert all(p.dtype == onp.float32 for p in network(params, batch, config, z[0]))
    loss, g = R.value_and_grad(lambda p: R.mon_loss(p, batch, config, z))(params)
    assert loss.dtype == onp.float32 and R.flatten(g)[0].dtype == onp.float32


def test_flatten_equals_autograds_and_passes_gradients():
    from autograd.misc import flatten
    tree = R.init_params(MICRO, 5)
    (flat, unflatten), (want, want_unflatten) = R.flatten(tree), flatten(tree)
    onp.testing.assert_array_equal(flat, want)
    vector = onp.arange(flat.size, dtype=float)
    onp.testing.assert_array_equal(flatten(unflatten(vector))[0], flatten(want_unflatten(vector))[0])
    assert list(unflatten(vector)) == list(tree) and R.flatten({})[0].size == 0
    small = {"b": [onp.ones(2), onp.ones((2, 3))], "a": onp.ones(1)}
    rev_check(lambda v: R.flatten(small)[1](v)["b"][1] ** 2 * R.flatten(small)[1](v)["a"], onp.arange(9.0))


def test_train_step_gradient_on_the_flat_vector_equals_the_nested_one():
    from autograd.misc import flatten
    batch = R.bench_batch(MICRO, 2, 4, MICRO.n_points)
    params, z = R.init_params(MICRO, 2), R.sample_noise(onp.random.default_rng(2), MICRO, 2, batch, R.model_of(MICRO))
    loss, g = R.value_and_grad(R.mon_loss)(params, batch, MICRO, z)            # autograd's lookups, level by level
    flat, unflatten = R.flatten(params)
    new, _, got, _ = R.train_step(flat, unflatten, R.adam_init(flat), batch, z, MICRO, R.adam_step)
    want, _ = R.adam_step(flat, flatten(g)[0], R.adam_init(flat), MICRO)
    assert got == loss
    onp.testing.assert_array_equal(new, want)


def test_time_to_accuracy_stops_at_the_target_and_scores_the_test_split(tmp_path):
    config = dataclasses.replace(MICRO_TRAIN, dtype="float32")
    hit = R.time_to_accuracy(config, tmp_path, {"Chair": 12}, target=-1.0, every=2, runs=2, max_steps=6)
    assert hit["reached"] and hit["steps"] == 4 and len(hit["val_PA"]) == 2 and hit["seconds"] > 0
    assert 0 <= hit["test_PA"] <= 100 and 0 <= hit["test_CA"] <= 100
    miss = R.time_to_accuracy(config, tmp_path, {"Chair": 12}, target=101.0, every=2, runs=2, max_steps=6)
    assert not miss["reached"] and miss["steps"] == 6 and len(miss["val_PA"]) == 3
    assert miss["val_PA"][:2] == hit["val_PA"]             # the same run up to step 4, then on to 6


def test_a_spread_run_is_a_train_tiny_run_and_varies_one_source_at_a_time(tmp_path):
    config = R.Config.tiny(steps=2, n_points=16, match_points=8)
    got = R.spread_run(config, 1)
    train_s, test_s = (R.load_split(R.DATA_SAMPLE, "Chair", s, n_points=16, seed=1) for s in ("train", "test"))
    params, history = R.run_training(config, train_s, [], tmp_path, seed=1)               # what train --seed 1 runs
    release = R.evaluate(params, test_s, config, 10, R.RELEASE_PROTOCOL, seed=1, batch_size=4)["best"]
    assert (got["SCD"], got["CA"]) == (release["SCD"], release["CA"])                     # as train's summary line
    assert got["loss"] == [row[1] for row in history["train"]]
    changed = {s: R.spread_run(config, 1, s, 2) for s in ("evaluation", "batch order", "noise z")}   # (the others:
    assert changed["evaluation"]["loss"] == got["loss"] and changed["evaluation"]["SCD"] != got["SCD"]  # seeds)
    assert changed["batch order"]["loss"] != got["loss"] != changed["noise z"]["loss"]


def test_the_spread_report_reads_every_run_once_and_a_rerun_trains_nothing(tmp_path, monkeypatch):
    fake = lambda config, seed, source=None, k=0: {"PA": 50.0 + seed + 2 * k * (source == "noise z"), "CA": 40.0,
                                                   "SCD": 0.01, "share": [0.1 * seed, 0.0], "loss": [1.0, 0.5]}
    monkeypatch.setattr(R, "spread_run", fake)
    path = R.run_spread(tmp_path, seeds=3, workers=1, sources=("noise z", "points"))
    text = path.read_text()
    assert all(f"| {r} | 51.0 ± 0.8 | 50.0 | 40.0 ± 0.0 | 0.0100 ± 0.0000 | +0.100 [" in text for r in R.SPREAD_RECIPES)
    assert "| noise z | 1.6 | 50.0 to 54.0 |" in text and "| points | 0.0 | 50.0 to 50.0 |" in text
    assert len(R.json.loads((tmp_path / "spread.json").read_text())) == 3 * len(R.SPREAD_RECIPES) + 2 * 2
    assert (tmp_path / "spread.png").stat().st_size > 0
    monkeypatch.setattr(R, "spread_run", None)                                            # a rerun trains nothing
    assert R.run_spread(tmp_path, seeds=3, workers=1, sources=("noise z", "points")).read_text() == text


def test_bench_references_agree_with_the_tree_chamfer():
    rng = onp.random.default_rng(18)
    x, y = rng.normal(size=(3, 20, 3)), rng.normal(size=(3, 15, 3))
    onp.testing.assert_allclose(R.chamfer_reference(x, y), R.chamfer(x, y), atol=1e-12)
    R.bench_step(MICRO_TRAIN, 2, 4, MICRO.n_points, 1, 1)          # runs (its timings cannot be checked)


def test_fast_primitives_equal_the_plain_layers():
    rng = onp.random.default_rng(13)
    W, b, x = rng.normal(size=(5, 6)), rng.normal(size=6), rng.normal(size=(2, 3, 7, 5))
    plain = onp.max(onp.maximum(onp.matmul(x, W) + b, 0), axis=-2)          # [2, 3, 6]
    onp.testing.assert_allclose(R.dense_max({"W": W, "b": b}, x), plain, atol=1e-12)
    onp.testing.assert_allclose(R.take_rows(x.reshape(-1, 5), onp.array([[4, 0], [4, 41]])),
                                x.reshape(-1, 5)[[[4, 0], [4, 41]]], atol=0)
    rev_check(lambda W, b, x: R.dense_max({"W": W, "b": b}, x), W, b, x)
    rev_check(lambda a: R.take_rows(a, onp.array([[4, 0], [4, 41]])), x.reshape(-1, 5))
    xs = rng.normal(size=(5, 7, 5))
    onp.testing.assert_array_equal(R.argmax_points(xs, W, block=50), R.argmax_points(xs, W))   # 1 part per block


def test_recipe_settings_turn_back_the_named_switches():
    release = lambda n: R.cell_config(R.Study(None, 1, (0,), "", R.Config.tiny()), n).release
    assert release("paper recipe") == () and release("release recipe") == tuple(R.RELEASE_SWITCHES)
    assert set(R.RELEASE_SWITCHES) - set(release("release, shared as the paper")) == {"shared"}
    assert set(R.RELEASE_SWITCHES) - set(release("release, training as the paper")) == {"matching", "shape_loss",
                                                                                         "mon_batch", "no_clip"}


# ---------------------------------------------------------------- explain and the relation weights
def check_explained(out, data_dir, config):
    """explain names §3.1 and Eqs. 1-18 in order, and every shape it prints is the real one."""
    lines = out.splitlines()
    numbers = []
    for a, b in re.findall(r"^Eqs?\. (\d+)(?:-(\d+))?", out, re.M):
        numbers += range(int(a), int(b or a) + 1)
    assert numbers == list(range(1, 19)) and len(lines) <= 80
    blocks = re.findall(r"^(§3\.1|Eqs?\. [\d-]+)\s.*?(\w+(?:, \w+)*)$", out, re.M)
    assert len(blocks) == 16
    for eq, functions in blocks:
        for name in functions.split(", "):      # each block names the function whose docstring has its number
            assert eq in getattr(R, name).__doc__.split("\n")[0], (eq, name)
    shape, _ = R.load_shape(data_dir, int(re.search(r"\(id (\d+)\)", lines[0]).group(1)))
    want = {"B": 1, "P": len(shape["part_ids"]), "N": config.n_points, "F": config.feat_dim,
            "H": config.hidden_dim, "Z": config.noise_dim, "C": config.feat_widths[-1], "S": config.mon}
    assert {k: int(v) for k, v in re.findall(r"\b([A-Z])=(\d+)", lines[1])} == want
    turns = re.search(r"rotation error \(rotation_error, degrees; mean ([\d.]+)\): (.*)", out)
    assert turns and len(re.findall(r"\b\d+ \d+\b", turns.group(2))) >= 1      # part i, its error (wrapped on)
    shown = re.findall(r"\[([A-Z0-9*, ]+)\] = \[([\d, ]+)\]", out)
    assert len(shown) == 19
    for dims, real in shown:
        assert [eval(re.sub(r"(\d)([A-Z])", r"\1*\2", d), dict(want)) for d in dims.split(", ")] \
            == [int(n) for n in real.split(", ")], (dims, real)


def test_explain_walks_the_equations_untrained_and_trained(data_dir, micro_data, tmp_path, capsys):
    assert R.main(["explain", "--data-dir", str(data_dir)]) == 0
    out = capsys.readouterr().out
    assert "UNTRAINED" in out
    check_explained(out, data_dir, R.Config.tiny())
    config = dataclasses.replace(MICRO_TRAIN, steps=3)
    R.run_training(config, micro_data, [], tmp_path, log_every=100)
    capsys.readouterr()
    assert R.main(["explain", "--ckpt", str(tmp_path / "checkpoint.npz"), "--data-dir", str(data_dir),
                   "--shape", str(micro_data[0]["shape_id"])]) == 0
    out = capsys.readouterr().out
    assert "trained weights from" in out and f"Chair train shape 1 of 7 (id {micro_data[0]['shape_id']})" in out
    check_explained(out, data_dir, config)
    for flags in ([], ["--weights"]):
        assert R.main(["plot", "--ckpt", str(tmp_path / "checkpoint.npz"), "--data-dir", str(data_dir), "--shape",
                       str(micro_data[0]["shape_id"]), "--out", str(tmp_path / "p.png")] + flags) == 0
        assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"
    shape = R.load_shape(data_dir, micro_data[0]["shape_id"])[0]
    rows = R.assembly_rows(R.init_params(config), micro_data[:1], config, steps=True, drawn=[shape])
    assert [panel[0] for panel in rows[0]][:3] + [panel[0] for panel in rows[0]][4:] == [
        f"train shape 1 of 7 (id {shape['shape_id']})\nT(0) = identity", "T(1)", "T(2)", "ground truth"]
    assert re.fullmatch(r"T\(3\): PA \d+%", rows[0][3][0]) and rows[0][-1][1].shape == shape["part_pcs"].shape
    release = dataclasses.replace(config, release=tuple(R.RELEASE_SWITCHES))       # the authors' network, imported
    flat = R.flatten(R.init_params(release))[0]
    R.save_checkpoint(tmp_path / "release.npz", flat, R.adam_init(flat), {"seed": 0, "category": "Chair"}, release,
                      {"train": [], "val": []})
    capsys.readouterr()
    assert R.main(["explain", "--ckpt", str(tmp_path / "release.npz"), "--data-dir", str(data_dir)]) == 0
    out = capsys.readouterr().out
    assert "the release's reading" in out.splitlines()[0]
    check_explained(out, data_dir, release)
    assert R.main(["explain", "--shape", "999", "--data-dir", str(data_dir)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: --shape")
    assert "expected one of the" in err and "found 999" in err
    assert R.main(["explain", "--ckpt", str(tmp_path / "none.npz"), "--data-dir", str(data_dir)]) == 2
    assert capsys.readouterr().err == f"error: {tmp_path / 'none.npz'}: file not found\n"


def test_forward_trace_records_what_each_equation_made(small_batch):
    # explain, plot --weights and the attention statistic read forward's trace: each entry must be what the
    # paper's functions make from the entry's own inputs, and chain into the next iteration.
    config = R.Config.tiny()
    params, z = R.init_params(config, 1), onp.random.default_rng(0).normal(size=(3, config.noise_dim))
    batch = {**small_batch, "part_pcs": small_batch["part_pcs"][:, :, :config.n_points]}
    valid, (h1, its) = batch["part_valids"], R.traced(params, batch, config, z)
    for t, (s, p) in enumerate(zip(its, params["iters"])):
        onp.testing.assert_allclose(s["e"], R.edge_messages(p["f_edge"], s["v"]), atol=1e-12)            # Eq. 1
        if t == 0:
            w = onp.ones(s["e"].shape[:3])
        else:
            w = R.relation_weights(p["f_rel"], R.mlp(p["f_feat"], s["T"]))
        onp.testing.assert_allclose(s["w"], w, atol=1e-12)                                              # Eq. 3
        onp.testing.assert_allclose(s["m"], R.aggregate_messages(s["e"], s["w"], valid), atol=1e-12)    # Eq. 2
        onp.testing.assert_allclose(s["r"], onp.concatenate([s["v"], s["m"]], -1), atol=1e-12)
        a, b = R.progressive_encoder(p, s["r"], valid, h1, h1)                                         # Eqs. 5-8
        onp.testing.assert_allclose(s["a"], a, atol=1e-12)
        onp.testing.assert_allclose(s["b"], b, atol=1e-12)
        onp.testing.assert_allclose(s["v_new"], R.f_concat(p["f_concat"], a, b), atol=1e-12)           # Eq. 9
        if t:
            onp.testing.assert_array_equal(s["T"], its[t - 1]["T_new"])                            # chained
    for s, want in zip(its, network(params, batch, config, z)):
        onp.testing.assert_array_equal(s["T_new"], want)


def test_relation_attention_matches_a_loop_over_parts(data_dir):
    config = R.Config.tiny()
    shapes, params = R.load_split(data_dir, "Chair", "test", n_points=config.n_points), R.init_params(config, 2)
    got = R.relation_attention(params, shapes, config, "Chair", seed=5, batch_size=2)
    share, uniform, to, rng = {}, {}, {}, onp.random.default_rng(5)
    for k in range(0, len(shapes), 2):
        batch = R.make_batch(shapes[k:k + 2], dtype=config.dtype)
        its = R.traced(params, batch, config, R.sample_noise(rng, config, 1, batch, R.model_of(config))[0])[1]
        for b, s in enumerate(shapes[k:k + 2]):
            names = R.class_names("Chair", s["part_ids"])
            for t, it in enumerate(its[1:], 1):
                for i in range(len(names)):
                    js = [j for j in range(len(names)) if j != i]
                    w = {j: float(it["w"][b, i, j]) for j in js}
                    total, same = sum(w.values()), [j for j in js if names[j] == names[i]]
                    if same and len(same) < len(js):                     # both kinds of neighbour
                        share.setdefault(t, []).append(sum(w[j] for j in same) / total)
                        uniform.setdefault(t, []).append(len(same) / len(js))
                    legs, backs = ([w[j] / total for j in js if names[j] == k] for k in ("leg", "back"))
                    if names[i] == "leg" and legs and backs:                     # normalised weights, pooled
                        to.setdefault(t, {"legs": [], "backs": []})["legs"].extend(legs)
                        to[t]["backs"].extend(backs)
    assert set(got) == {1, 2}
    for t in (1, 2):
        assert got[t]["share"] == pytest.approx(onp.mean(share[t]), rel=1e-6)
        assert got[t]["uniform"] == pytest.approx(onp.mean(uniform[t]), rel=1e-9)
        legs, backs = sum(to[t]["legs"]), sum(to[t]["backs"])
        assert got[t]["leg share"] == pytest.approx(legs / (legs + backs), rel=1e-6)
        assert got[t]["range"][0] < got[t]["range"][1]                  # untrained: not flat
    assert "f_rel has collapsed" not in R.attention_line("untrained", got)             # range about 1e-3
    flat = {t: {**a, "range": [0.5, 0.5]} for t, a in got.items()}
    assert "f_rel has collapsed" in R.attention_line("trained", flat)
    none = {t: {"range": a["range"]} for t, a in got.items()}    # no part with partners of both kinds: no share
    assert "t = 1: own-class share: no part has partners of its own class and of another" in R.attention_line("x", none)

def test_attention_shares_by_hand():
    # One chair of 4 parts: legs 0, 1 (class 2), a back (class 1), a seat (class 0); part 4 is padding.
    # Leg 0's weights to parts 1, 2, 3 are 0.6, 0.2, 0.2 (self and padding left out): its own-class share
    # is 0.6 / (0.6 + 0.2 + 0.2) = 0.6, uniform weights would give 1 / 3. Leg 1's are 0.2, 0.2, 0.6 to
    # parts 0, 2, 3: share 0.2 / 1.0 = 0.2. Back and seat have no other part of their class: not counted.
    ids, valid = onp.array([[2, 2, 1, 0, 9]]), onp.array([[1, 1, 1, 1, 0.]])
    w = onp.full((1, 5, 5), 0.5)
    w[0, 0, 1:4], w[0, 1, [0, 2, 3]] = [0.6, 0.2, 0.2], [0.2, 0.2, 0.6]
    got = R.attention_shares(w, ids, valid, legs=2, backs=1)
    assert got["parts"][0] == 2
    assert got["share"][0] == pytest.approx(0.6 + 0.2) and got["uniform"][0] == pytest.approx(2 / 3)
    # normalised weights (each leg's sum to 1.0): to the other leg 0.6 + 0.2, to the back 0.2 + 0.2:
    # leg_share 0.8 / (0.8 + 0.4) = 2/3; uniform weights give 1/3 to each: (2/3) / (4/3) = 1/2
    assert got["to_legs"][0] == pytest.approx(0.8) and got["legs_pairs"][0] == 2
    assert got["to_backs"][0] == pytest.approx(0.4) and got["backs_pairs"][0] == 2
    assert R.leg_share(got) == pytest.approx(2 / 3) and R.leg_share(got, uniform=True) == pytest.approx(0.5)
    flat = R.attention_shares(onp.full((1, 5, 5), 0.3), ids, valid, legs=2, backs=1)     # any constant w
    assert flat["share"][0] == pytest.approx(flat["uniform"][0])                       # is uniform
    assert R.leg_share(flat) == pytest.approx(R.leg_share(flat, uniform=True))

def test_contact_pairs_are_eq17_pair_by_pair(small_batch):
    b = {k: v[:1] if isinstance(v, onp.ndarray) else v for k, v in small_batch.items()}
    moved = b["part_poses"] + onp.random.default_rng(0).normal(0, 0.05, b["part_poses"].shape) * [1, 1, 1, 0, 0, 0, 0]
    for pred in (b["part_poses"], moved):
        pairs, kept = R.contact_pairs(pred, b)
        assert [2 * kept.sum(), 2 * len(pairs)] == [int(x[0]) for x in R.contact_counts(pred, b["contact_points"],
                                                                                         b["part_valids"])]
    assert 0 < kept.sum() < len(kept)                      # the moved parts keep some contacts, not all
