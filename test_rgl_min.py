"""Tests for rgl_min, one group per paper equation. Run: python -m pytest -q"""
import dataclasses
import json
import io
import pathlib
import pickle
import re

import numpy as onp
import pytest
from autograd.test_util import check_grads
from scipy.spatial.transform import Rotation

import rgl_min as R

HERE = pathlib.Path(__file__).parent
MICRO = R.Config.tiny(n_points=16, pointnet_widths=(8,), feat_dim=6, hidden_dim=7,
                      edge_widths=(5,), feat_widths=(5, 4), rel_widths=(3,), pose_width=6,
                      noise_dim=3, max_parts=5, dtype="float64")


def rev_check(f, *args):
    """check_grads in reverse mode, first order, against every argument."""
    onp.random.seed(0)          # check_grads draws its random directions from numpy's global rng
    check_grads(f, modes=["rev"], order=1, argnum=tuple(range(len(args))))(*args)


def random_quat(rng, shape=()):
    return R.quat_normalize(rng.normal(size=shape + (4,)))


def random_batch(rng, config, n_parts, P=None):
    """A hand-built forward() batch: shapes with n_parts[b] valid parts, padded to P."""
    P = P or max(n_parts)
    valid = (onp.arange(P)[None, :] < onp.array(n_parts)[:, None]).astype(float)
    onehot = onp.zeros((len(n_parts), P, config.max_parts))
    onehot[:, :, 0] = valid
    pcs = rng.normal(size=(len(n_parts), P, config.n_points, 3)) * valid[:, :, None, None]
    return {"part_pcs": pcs, "part_valids": valid, "instance_onehot": onehot}


# ---------------------------------------------------------------- quaternions and poses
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
    rev_check(R.quat_mul, pose[:, 3:], rng.normal(size=(2, 4)))


# ---------------------------------------------------------------- Eq. 14: Chamfer
def chamfer_loop(x, y):
    dx = [min(((a - b) ** 2).sum() for b in y) for a in x]
    dy = [min(((a - b) ** 2).sum() for a in x) for b in y]
    return onp.mean(dx) + onp.mean(dy)


def test_chamfer_matches_double_loop():
    rng = onp.random.default_rng(4)
    x, y = rng.normal(size=(3, 2, 17, 3)), rng.normal(size=(3, 2, 11, 3))
    got = R.chamfer(x, y)
    assert got.shape == (3, 2)
    for i in range(3):
        for j in range(2):
            assert abs(got[i, j] - chamfer_loop(x[i, j], y[i, j])) < 1e-10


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


# ---------------------------------------------------------------- §3.1 PointNet, Eqs. 1-3
def test_backbone_shapes_and_gradients():
    rng = onp.random.default_rng(7)
    params = R.init_params(MICRO, 0)
    pcs = rng.normal(size=(2, 3, MICRO.n_points, 3))
    assert R.pointnet(params["pointnet"], pcs).shape == (2, 3, MICRO.feat_dim)
    rev_check(R.pointnet, params["pointnet"], pcs)
    it = params["iters"][1]
    v = rng.normal(size=(2, 3, MICRO.feat_dim))
    e = R.edge_messages(it["f_edge"], v)
    assert e.shape == (2, 3, 3, MICRO.feat_dim)
    rev_check(R.edge_messages, it["f_edge"], v)
    feats = R.pose_features(it["f_feat"], rng.normal(size=(2, 3, 7)))
    w = R.relation_weights(it["f_rel"], feats)
    assert w.shape == (2, 3, 3) and onp.all((w > 0) & (w < 1))
    rev_check(R.relation_weights, it["f_rel"], feats)
    rev_check(R.pose_features, it["f_feat"], rng.normal(size=(2, 3, 7)))


def test_edge_message_is_f_edge_of_the_pair():
    rng = onp.random.default_rng(8)
    f_edge = R.init_params(MICRO, 1)["iters"][0]["f_edge"]
    v = rng.normal(size=(1, 3, MICRO.feat_dim))
    e = R.edge_messages(f_edge, v)
    onp.testing.assert_allclose(e[0, 2, 1], R.mlp(f_edge, onp.concatenate([v[0, 2], v[0, 1]])),
                                atol=1e-12)


def test_message_is_mean_over_valid_parts_when_weights_are_one():
    rng = onp.random.default_rng(9)
    e, valid = rng.normal(size=(2, 4, 4, 5)), onp.array([[1, 1, 1, 1], [1, 1, 0, 0.]])
    m = R.aggregate_messages(e, onp.ones((2, 4, 4)), valid)
    onp.testing.assert_allclose(m[0], e[0].mean(axis=1), rtol=1e-5)
    onp.testing.assert_allclose(m[1], e[1, :, :2].mean(axis=1), rtol=1e-5)
    w = rng.uniform(size=(2, 4, 4))
    want = (w[1, :, :2, None] * e[1, :, :2]).sum(1) / (w[1, :, :2].sum(1)[:, None] + 1e-6)
    onp.testing.assert_allclose(R.aggregate_messages(e, w, valid)[1], want, atol=1e-12)
    rev_check(lambda e, w: R.aggregate_messages(e, w, valid), e, w)


# ---------------------------------------------------------------- §3.2 Eqs. 4-8: the GRU
def test_gru_cell_matches_the_four_equations():
    rng = onp.random.default_rng(10)
    p = R.init_gru(rng, 5, 4, "float64")
    x, h = rng.normal(size=(3, 5)), rng.normal(size=(3, 4))
    s = lambda a: 1 / (1 + onp.exp(-a))
    Wi, Wh, bi, bh = [onp.split(p[k], 3) for k in ("W_ih", "W_hh", "b_ih", "b_hh")]
    r = s(x @ Wi[0].T + bi[0] + h @ Wh[0].T + bh[0])
    z = s(x @ Wi[1].T + bi[1] + h @ Wh[1].T + bh[1])
    n = onp.tanh(x @ Wi[2].T + bi[2] + r * (h @ Wh[2].T + bh[2]))
    onp.testing.assert_allclose(R.gru_cell(p, x, h), (1 - z) * n + z * h, atol=1e-12)
    rev_check(R.gru_cell, p, x, h)


def test_initial_hidden_is_noise_then_zeros():
    z = onp.arange(6.0).reshape(2, 3)
    h = R.initial_hidden(z, 5)
    onp.testing.assert_array_equal(h, [[0, 1, 2, 0, 0], [3, 4, 5, 0, 0]])


def test_progressive_encoder_runs_both_ways_and_skips_padding():
    rng = onp.random.default_rng(11)
    it = R.init_params(MICRO, 2)["iters"][0]
    r, h0 = rng.normal(size=(1, 3, 2 * MICRO.feat_dim)), rng.normal(size=(1, MICRO.hidden_dim))
    a, b = R.progressive_encoder(it, r, onp.ones((1, 3)), h0)
    h = h0
    for t in range(3):                                       # forward: a_t after reading r_t
        h = R.gru_cell(it["gru_fwd"], r[:, t], h)
        onp.testing.assert_allclose(a[:, t], h, atol=1e-12)
    onp.testing.assert_allclose(b[:, 2], R.gru_cell(it["gru_bwd"], r[:, 2], h0), atol=1e-12)
    padded = onp.concatenate([r, rng.normal(size=(1, 2, r.shape[2]))], axis=1)
    a2, b2 = R.progressive_encoder(it, padded, onp.array([[1, 1, 1, 0, 0.]]), h0)
    onp.testing.assert_allclose(a2[:, :3], a, atol=1e-12)
    onp.testing.assert_allclose(b2[:, :3], b, atol=1e-12)
    both = lambda it, r, h0: R.np.concatenate(R.progressive_encoder(it, r, onp.ones((1, 3)), h0))
    rev_check(both, it, r, h0)   # one array out: autograd does not trace a tuple of outputs


# ---------------------------------------------------------------- Eqs. 9-10 and forward
def test_pose_decoder_outputs_unit_quaternions_and_gradients():
    rng = onp.random.default_rng(12)
    it = R.init_params(MICRO, 3)["iters"][0]
    v, v0 = rng.normal(size=(2, 3, MICRO.feat_dim)), rng.normal(size=(2, 3, MICRO.feat_dim))
    prev, onehot = R.identity_pose((2, 3)), onp.eye(MICRO.max_parts)[[[0, 1, 0], [0, 0, 0]]]
    pose = R.pose_decoder(it["f_pose"], v, v0, prev, onehot)
    assert pose.shape == (2, 3, 7) and onp.all(onp.abs(pose[..., :3]) < 1)
    onp.testing.assert_allclose(onp.linalg.norm(pose[..., 3:], axis=-1), 1)
    rev_check(lambda p, v, v0, prev: R.pose_decoder(p, v, v0, prev, onehot), it["f_pose"], v, v0, prev)
    rev_check(R.f_concat, it["f_concat"], rng.normal(size=(2, 3, 7)), rng.normal(size=(2, 3, 7)))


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
    big = random_batch(rng, config, [5, 6])
    small = random_batch(rng, config, [3])
    z = rng.normal(size=(3, config.noise_dim))
    alone = R.forward(params, small, config, z[:1])[-1][0, :3]
    pad = {k: onp.concatenate([v, onp.zeros((1, 3) + v.shape[2:])], axis=1) for k, v in small.items()}
    padded = R.forward(params, pad, config, z[:1])[-1][0, :3]
    mixed = {k: onp.concatenate([pad[k], big[k]]) for k in small}
    batched = R.forward(params, mixed, config, z)[-1][0, :3]
    other = {k: onp.concatenate([pad[k], random_batch(rng, config, [6, 2], 6)[k]]) for k in small}
    onp.testing.assert_allclose(padded, alone, atol=1e-10)
    onp.testing.assert_allclose(batched, alone, atol=1e-10)
    onp.testing.assert_allclose(R.forward(params, other, config, z)[-1][0, :3], alone, atol=1e-10)


def test_config_rejects_noise_wider_than_the_hidden_state():
    with pytest.raises(ValueError, match="noise_dim 128 must be between 0 and hidden_dim 64"):
        R.Config.tiny(noise_dim=128)


def test_params_are_one_nested_dict_of_float_arrays():
    params = R.init_params(R.Config.tiny(), 0)
    assert len(params["iters"]) == 3 and "f_rel" not in params["iters"][0]
    leaves = []
    walk = lambda t: [walk(v) for v in (t.values() if isinstance(t, dict) else t)] \
        if isinstance(t, (dict, list)) else leaves.append(t)
    walk(params)
    assert leaves and all(isinstance(a, onp.ndarray) and a.dtype == onp.float32 for a in leaves)


# ---------------------------------------------------------------- README equation table
PRINTED = {1: "edge", 2: "message", 3: "relation", 4: "hidden", 5: "forward", 6: "backward", 7: "a_i",
           8: "b_i", 9: "f_concat", 10: "pose decoder", 11: "min-of-N", 12: "translation", 13: "rotation",
           14: "Chamfer", 15: "shape", 16: "part accuracy", 17: "connectivity", 18: "variability"}


def test_readme_equation_table_follows_the_printed_numbers():
    rows = re.findall(r"^\|\s*Eqs?\. ([\d\-]+)\s*\|([^|]*)\|\s*`(\w+)`", (HERE / "README.md").read_text(), re.M)
    covered = set()
    for eq, what, name in rows:
        lo, hi = (int(k) for k in (eq.split("-") * 2)[:2])
        covered |= set(range(lo, hi + 1))
        assert re.match(rf"Eqs?\. {eq}\b", getattr(R, name).__doc__), (name, eq)
        if lo == hi:
            assert PRINTED[lo].lower() in what.lower(), (eq, what)
    assert covered == set(PRINTED)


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
        for k in ("part_pcs", "part_poses", "sym"):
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
    kept, pairs = R.contact_counts(gt, b["contact_points"], valid)
    assert onp.all(R.part_accuracy(gt, gt, pcs, valid) == 1) and onp.all(kept == pairs) and pairs.min() > 0
    assert onp.all(R.connectivity_accuracy(gt, b["contact_points"], valid) == 1)
    assert onp.all(R.shape_chamfer(gt, gt, pcs, valid) == 0)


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
    """A .npy object-array file whose pickle is exactly `payload` (never unpickled here)."""
    head = io.BytesIO()
    onp.lib.format.write_array_header_1_0(head, {"descr": "|O", "fortran_order": False, "shape": ()})
    path.write_bytes(head.getvalue() + pickle.dumps(payload, protocol=4))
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
    (setter("sym", lambda a: a * 7), r"'sym': expected flags in \{0, 1\}"),
    (setter("part_ids", lambda a: [[1, 2]] + a[1:]), "'part_ids': expected an array"),
    (lambda raw, con: {k: v for k, v in raw.items() if k != "sym"} and raw.pop("sym") is not None and con,
     "'sym': expected the field to be present"),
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


# ---------------------------------------------------------------- part orders and missing parts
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
            "part_ids": onp.zeros(P, int), "geo_part_ids": onp.array(geo), "sym": onp.zeros((P, 3)),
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


# ---------------------------------------------------------------- §4.2 losses, Eqs. 11-13, 15
@pytest.fixture(scope="session")
def small_batch(data_dir):
    shapes = R.load_split(data_dir, "Chair", "train", n_points=64)[:3]
    return R.make_batch(shapes)


def test_losses_are_zero_at_the_ground_truth_and_positive_away(small_batch):
    b = small_batch
    gt, pcs, valid = b["part_poses"], b["part_pcs"], b["part_valids"]
    moved = gt + onp.array([0.05, 0, 0, 0, 0, 0, 0])
    turned = onp.concatenate([gt[..., :3], R.quat_mul(gt[..., 3:], R.quat_normalize(onp.array([1, 0.3, 0, 0])))], -1)
    for loss in (lambda p: R.translation_loss(p, gt, valid), lambda p: R.rotation_loss(p, gt, pcs, valid),
                 lambda p: R.shape_loss(p, gt, pcs, valid)):
        assert loss(gt).shape == (3,) and onp.allclose(loss(gt), 0)
    onp.testing.assert_allclose(R.translation_loss(moved, gt, valid), 0.05 ** 2)
    assert onp.all(R.rotation_loss(turned, gt, pcs, valid) > 1e-4)
    assert onp.all(R.shape_loss(moved, gt, pcs, valid) > 1e-4)
    assert onp.allclose(R.rotation_loss(moved, gt, pcs, valid), 0)    # L_r ignores translation


def test_loss_gradients(small_batch):
    b = small_batch
    gt, pcs, valid = b["part_poses"], b["part_pcs"], b["part_valids"]
    rng = onp.random.default_rng(15)
    pred = onp.concatenate([gt[..., :3] + 0.02 * rng.normal(size=gt[..., :3].shape),
                            R.quat_normalize(gt[..., 3:] + 0.1 * rng.normal(size=gt[..., 3:].shape))], -1)
    rev_check(lambda p: R.translation_loss(p, gt, valid), pred)
    rev_check(lambda p: R.rotation_loss(p, gt, pcs, valid), pred)
    rev_check(lambda p: R.shape_loss(p, gt, pcs, valid), pred)


def test_matching_makes_swapped_identical_legs_free(small_batch):
    b = small_batch
    gt, pcs, valid = b["part_poses"], b["part_pcs"], b["part_valids"]
    shape, legs = b["groups"][0]
    swapped = gt.copy()
    swapped[shape, legs[[0, 1]]] = gt[shape, legs[[1, 0]]]
    assert R.translation_loss(swapped, gt, valid)[shape] > 1e-3
    matched = R.match_equivalent_parts(swapped, gt, b, 32)
    assert R.translation_loss(swapped, matched, valid)[shape] < 1e-12
    assert R.rotation_loss(swapped, matched, pcs, valid)[shape] < 1e-4


def test_mon_loss_takes_the_per_shape_minimum(small_batch):
    config = dataclasses.replace(MICRO, max_parts=20)
    b = {**small_batch, "part_pcs": small_batch["part_pcs"][:, :, :config.n_points]}
    params = R.init_params(config, 6)
    z = onp.random.default_rng(16).normal(size=(3, 3, config.noise_dim))
    per_sample = []
    for s in range(3):
        lt, lr, ls = R.assembly_losses(R.forward(params, b, config, z[s]), b, config)
        per_sample.append(lt + 10 * lr + ls)
    want = onp.min(per_sample, axis=0).mean()
    assert abs(R.mon_loss(params, b, config, z) - want) < 1e-10
    assert want < onp.mean(per_sample[0]) or want < onp.mean(per_sample[1])   # not one sample


# ---------------------------------------------------------------- §4.3 metrics, Eqs. 16-17
def two_parts():
    """Part 0 at the origin, part 1 at x = 1; a contact at their meeting point x = 0.5."""
    pcs = onp.zeros((1, 2, 4, 3))
    pcs[0, :, :, 0] = [[-0.5, -0.25, 0.25, 0.5]] * 2
    gt = onp.array([[[0, 0, 0, 1, 0, 0, 0], [1, 0, 0, 1, 0, 0, 0.]]])
    contacts = onp.zeros((1, 2, 2, 4))
    contacts[0, 0, 1] = [1, 0.5, 0, 0]       # in part 0's frame
    contacts[0, 1, 0] = [1, -0.5, 0, 0]      # in part 1's frame
    return pcs, gt, contacts, onp.ones((1, 2))


def test_metrics_on_a_hand_built_two_part_shape():
    pcs, gt, contacts, valid = two_parts()
    pred = gt.copy()
    pred[0, 1, 0] += 0.2                     # part 1 moved by 0.2: Chamfer 2 x 0.04 = 0.08 > 0.01
    assert list(R.part_correct(pred, gt, pcs, valid)[0]) == [1, 0]
    assert R.part_accuracy(pred, gt, pcs, valid)[0] == 0.5
    kept, pairs = R.contact_counts(pred, contacts, valid)
    assert (kept[0], pairs[0]) == (0, 2)     # |0.2|^2 = 0.04 > 0.01, both orders
    assert R.connectivity_accuracy(pred, contacts, valid)[0] == 0
    pred[0, 1, 0] = 1.05                     # 0.05^2 = 0.0025 < 0.01: kept
    assert R.contact_counts(pred, contacts, valid)[0][0] == 2
    assert R.connectivity_accuracy(pred, contacts, valid)[0] == 1
    scd = R.shape_chamfer(pred, gt, pcs, valid)
    want = chamfer_loop(R.transform(pred, pcs).reshape(-1, 3), R.transform(gt, pcs).reshape(-1, 3))
    onp.testing.assert_allclose(scd, [want], atol=1e-12)


def test_release_protocol_differs_where_it_should():
    pcs, gt, contacts, valid = two_parts()
    scd_p = R.shape_chamfer(gt + [0.1, 0, 0, 0, 0, 0, 0], gt, pcs, valid, "paper")
    scd_r = R.shape_chamfer(gt + [0.1, 0, 0, 0, 0, 0, 0], gt, pcs, valid, "release", max_parts=20)
    onp.testing.assert_allclose(scd_r, scd_p * 2 / 20)
    flipped = gt.copy()                       # part 1 turned 180 degrees about z: its contact
    flipped[0, 1, 3:] = [0, 0, 0, 1]          # point lands at x = 1.5; a mirror candidate fixes it
    assert R.contact_counts(flipped, contacts, valid)[0][0] == 0
    assert R.release_contact_counts(flipped, contacts, valid)[0][0] == 2
    m = {"scd": onp.array([[1.0, 2], [3, 0.5]]), "right": onp.array([[1, 0], [0, 1]]),
         "parts": onp.ones((2, 2)), "kept": onp.array([[2, 0], [0, 1]]), "pairs": onp.full((2, 2), 2)}
    assert list(R.best_of(m, "paper", 16)["kept"]) == [2, 1]       # per shape
    assert list(R.best_of(m, "release", 16)["kept"]) == [2, 0]     # per batch (a quirk)
    both = R.summarise(R.best_of(m, "paper", 16), "paper")
    assert both["PA"] == 100 and both["SCD"] == 0.75


# ---------------------------------------------------------------- training, checkpoints, resume
@pytest.fixture(scope="session")
def micro_data(data_dir):
    return R.load_split(data_dir, "Chair", "train", n_points=MICRO.n_points)


MICRO_TRAIN = dataclasses.replace(MICRO, max_parts=20, batch_size=4, mon=2, steps=30, lr=3e-3)


def test_thirty_steps_lower_the_loss(micro_data, tmp_path):
    _, history = R.train(MICRO_TRAIN, micro_data, [], tmp_path, seed=0, log_every=100)
    losses = onp.array(history["train"])[:, 1]
    assert len(losses) == 30 and losses[-10:].mean() < 0.8 * losses[:10].mean()


def test_checkpoint_round_trip_and_interrupted_resume(micro_data, tmp_path):
    config = dataclasses.replace(MICRO_TRAIN, steps=8)
    whole, _ = R.train(config, micro_data, [], tmp_path / "a", seed=1, log_every=100)

    def stop(step):
        if step == 5:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        R.train(config, micro_data, [], tmp_path / "b", seed=1, on_step=stop, log_every=100)
    params, opt, _, saved, history = R.load_checkpoint(tmp_path / "b" / "checkpoint.npz")
    assert opt["step"] == 5 and saved == config and len(history["train"]) == 5
    resumed, _ = R.train(config, micro_data, [], tmp_path / "b", seed=1, resume=True, log_every=100)
    for a, b in zip(R.flatten(whole)[0], R.flatten(resumed)[0]):
        assert a == b
    with pytest.raises(R.DataError, match="hidden_dim"):
        R.train(dataclasses.replace(config, hidden_dim=9), micro_data, [], tmp_path / "b", resume=True)


def test_ctrl_c_in_the_middle_of_a_step_resumes_exactly(micro_data, tmp_path, monkeypatch):
    config = dataclasses.replace(MICRO_TRAIN, steps=6)
    whole, _ = R.train(config, micro_data, [], tmp_path / "a", seed=2, log_every=100)
    calls, real = [], R.mon_loss

    def interrupted(*args, **kw):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(*args, **kw)
    monkeypatch.setattr(R, "mon_loss", interrupted)
    with pytest.raises(KeyboardInterrupt):
        R.train(config, micro_data, [], tmp_path / "b", seed=2, log_every=100)
    monkeypatch.setattr(R, "mon_loss", real)
    assert R.load_checkpoint(tmp_path / "b" / "checkpoint.npz")[1]["step"] == 3
    resumed, _ = R.train(config, micro_data, [], tmp_path / "b", seed=2, resume=True, log_every=100)
    onp.testing.assert_array_equal(R.flatten(whole)[0], R.flatten(resumed)[0])
    with pytest.raises(R.DataError, match="seed"):
        R.train(config, micro_data, [], tmp_path / "b", seed=3, resume=True, log_every=100)


def test_metrics_match_equivalent_parts_first(small_batch):
    b = small_batch
    shape, legs = b["groups"][0]
    swapped = b["part_poses"].copy()
    swapped[shape, legs] = b["part_poses"][shape, onp.roll(legs, 1)]
    m = R.sample_metrics(swapped[None], b, "paper", R.Config.tiny())
    assert onp.all(m["right"] == m["parts"]) and onp.allclose(m["scd"], 0)


def test_nan_loss_stops_with_the_step_and_keeps_a_checkpoint(micro_data, tmp_path):
    bad = [{**s, "part_poses": s["part_poses"] * onp.nan} for s in micro_data]
    with pytest.raises(FloatingPointError, match="at step 0"):
        R.train(MICRO_TRAIN, bad, [], tmp_path, log_every=100)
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
    assert R.main(["eval", "--ckpt", ckpt, "--samples", "2", "--protocol", "release"] + common) == 0
    assert "| best of 2 |" in capsys.readouterr().out
    assert json.loads((out / "eval_Chair_test_release.json").read_text())["protocol"] == "release"
    assert R.main(["plot", "--ckpt", ckpt, "--shape", "0", "--out", str(tmp_path / "p.png")] + common) == 0
    assert R.main(["export", "--shape", "0", "--out", str(tmp_path / "s.ply")] + common) == 0
    assert (tmp_path / "s.ply").read_text().startswith("ply\nformat ascii 1.0")
    assert R.main(["eval", "--ckpt", ckpt, "--split", "nope"] + common) == 2
    assert "no such category/split" in capsys.readouterr().err


# ---------------------------------------------------------------- baselines and Table 2 variants
VARIANTS = {"dgl": dict(model="dgl"), "global": dict(model="global"), "lstm": dict(model="lstm"),
            "top-to-bottom": dict(directions="forward"), "bottom-to-top": dict(directions="backward"),
            "hidden-from-previous": dict(hidden_from_previous=True),
            "noise-in-decoder": dict(noise_in_decoder=True), "without-graph": dict(graph=False),
            "sequential-first": dict(sequential_first=True)}


@pytest.mark.parametrize("name", VARIANTS)
def test_variant_forward_shapes_gradients_and_padding(name):
    config = dataclasses.replace(MICRO, part_noise_dim=2, **VARIANTS[name])
    rng = onp.random.default_rng(17)
    params = R.init_params(config, 7)
    batch = random_batch(rng, config, [3, 2])
    batch["geo_part_ids"] = onp.array([[0, 1, 1], [0, 0, -1]])
    z = R.sample_noise(rng, config, 1, batch)[0]
    poses = R.forward(params, batch, config, z)
    assert len(poses) == {"dgl": 5, "global": 1, "lstm": 1}.get(name, 3)
    assert all(p.shape == (2, 3, 7) for p in poses)
    # B-DGL stops the gradient through its pooled part features (odd iterations) by design,
    # so finite differences and the gradient agree only on its first iteration's poses.
    last = 0 if name == "dgl" else -1
    rev_check(lambda params: R.forward(params, batch, config, z)[last][:, :2], params)
    alone = {k: v[1:, :2] for k, v in batch.items()}
    onp.testing.assert_allclose(R.forward(params, alone, config, z[1:, :2] if name == "dgl" else z[1:])[-1][0],
                                poses[-1][1, :2], atol=1e-10)


@pytest.mark.parametrize("name", VARIANTS)
def test_variant_twenty_steps_lower_the_loss(name, micro_data, tmp_path):
    config = dataclasses.replace(MICRO_TRAIN, steps=20, lr=1e-2, part_noise_dim=2, **VARIANTS[name])
    _, history = R.train(config, micro_data, [], tmp_path, seed=0, log_every=100)
    losses = onp.array(history["train"])[:, 1]
    assert losses[-5:].mean() < 0.85 * losses[:5].mean()


# ---------------------------------------------------------------- experiments (Eq. 18 and the runner)
def test_variability_is_best_minus_worst_per_shape():
    pa = onp.array([[1.0, 0.5, 0.2], [0.5, 0.5, 0.6], [0.0, 0.5, 0.4]])   # [E, B]
    onp.testing.assert_allclose(R.variability(pa), [1.0, 0.0, 0.4], atol=1e-12)


def test_experiment_runner_writes_every_section(data_dir, tmp_path):
    base = R.Config.tiny(n_points=16, pointnet_widths=(8,), feat_dim=8, edge_widths=(8,), feat_widths=(8, 4),
                         rel_widths=(4,), pose_width=8, part_noise_dim=2, batch_size=2)
    report = R.run_experiments(R.EXPERIMENTS, (0,), 2, tmp_path, data_dir, workers=1, base=base).read_text()
    for section in R.EXPERIMENTS:
        assert f"## {section}\n" in report
    assert "| RGL-NET | Lamp |" in report and "| random | Chair |" in report and "Total wall time" in report
    for fig in ("noise.png", "missing.png", "missing_example.png", "subparts.png", "recovery.png", "qualitative.png"):
        assert (tmp_path / fig).stat().st_size > 0


# ---------------------------------------------------------------- performance: dtype and bench helpers
def test_float32_end_to_end():
    config = R.Config.tiny()
    batch = R.bench_batch(config, 2, 5, config.n_points)
    params, z = R.init_params(config, 0), R.sample_noise(onp.random.default_rng(0), config, 2, batch)
    assert all(p.dtype == onp.float32 for p in R.forward(params, batch, config, z[0]))
    loss, g = R.value_and_grad(lambda p: R.mon_loss(p, batch, config, z))(params)
    assert loss.dtype == onp.float32 and R.flatten(g)[0].dtype == onp.float32


def test_bench_references_agree_with_the_tree_chamfer():
    rng = onp.random.default_rng(18)
    x, y = rng.normal(size=(3, 20, 3)), rng.normal(size=(3, 15, 3))
    onp.testing.assert_allclose(R.chamfer_reference(x, y), R.chamfer(x, y), atol=1e-12)
    onp.testing.assert_allclose(R.loop_chamfer(x, y), R.chamfer(x, y), atol=1e-12)
    fwd, both = R.bench_step(MICRO_TRAIN, 2, 4, MICRO.n_points, 1, 1)
    assert 0 < fwd[0] and 0 < both[0] and fwd[1] <= fwd[0] <= fwd[2]


# ---------------------------------------------------------------- issue 13: performance
def test_dense_layer_primitives_equal_the_plain_layers():
    rng = onp.random.default_rng(13)
    W, b, x = rng.normal(size=(5, 6)), rng.normal(size=6), rng.normal(size=(2, 3, 7, 5))
    onp.testing.assert_allclose(R.dense(W, b, x), onp.matmul(x, W) + b, atol=1e-12)
    plain = onp.max(onp.maximum(onp.matmul(x, W) + b, 0), axis=-2)          # [2, 3, 6]
    onp.testing.assert_allclose(R.dense_max({"W": W, "b": b}, x), plain, atol=1e-12)
    onp.testing.assert_allclose(R.take_rows(x.reshape(-1, 5), onp.array([[4, 0], [4, 41]])),
                                x.reshape(-1, 5)[[[4, 0], [4, 41]]], atol=0)
    rev_check(R.dense, W, b, x)
    rev_check(lambda W, b, x: R.dense_max({"W": W, "b": b}, x), W, b, x)
    rev_check(lambda a: R.take_rows(a, onp.array([[4, 0], [4, 41]])), x.reshape(-1, 5))
    xs = rng.normal(size=(5, 7, 5))
    onp.testing.assert_array_equal(R.argmax_points(xs, W, block=50), R.argmax_points(xs, W))   # 1 part per block
