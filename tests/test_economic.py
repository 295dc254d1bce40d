"""Tests of jaxgrasp.models.economic (EconomicGrasp heads, targets, losses, decoding)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from jaxgrasp.data import econ_targets
from jaxgrasp.data.derived import EconomicLabels
from jaxgrasp.grasp import generate_views
from jaxgrasp.models import economic as E

_ATOL = 1e-5
_V = 300


def _np_rot(a, theta):
    a = a / np.linalg.norm(a)
    y = np.array([-a[1], a[0], 0.0])
    y = np.array([0.0, 1.0, 0.0]) if np.linalg.norm(y) == 0 else y / np.linalg.norm(y)
    z = np.cross(a, y)
    c, s = np.cos(theta), np.sin(theta)
    rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return np.stack([a, y, z], axis=1) @ rx


def _smooth_l1(x, y):
    d = np.abs(x - y)
    return np.where(d < 1, 0.5 * d * d, d - 0.5)


def _ce(logits, lab):
    m = logits.max(-1, keepdims=True)
    lse = np.log(np.exp(logits - m).sum(-1)) + m[..., 0]
    return lse - np.take_along_axis(logits, lab[..., None], -1)[..., 0]


def test_seeds_only_graspable_and_short_frames_masked():
    rng = np.random.default_rng(0)
    b, n, m = 2, 200, 16
    pts = rng.uniform(-0.1, 0.1, (b, n, 3)).astype(np.float32)
    obj = rng.normal(size=(b, n, 2)).astype(np.float32)
    gr = rng.uniform(0, 0.3, (b, n)).astype(np.float32)
    pm = np.ones((b, n), bool)
    pm[0, :50] = False
    gr[1] = 0.0
    gr[1, [3, 7, 11, 40, 90]] = 0.2  # frame 1: 5 candidates by graspness
    obj[1, [3, 7, 11, 40, 90]] = [0.0, 1.0]
    mask = np.asarray(E.graspable_mask(jnp.asarray(obj), jnp.asarray(gr), jnp.asarray(pm)))
    ref = (obj[..., 1] > obj[..., 0]) & (gr > 0.1) & pm
    np.testing.assert_array_equal(mask, ref)
    idx, smask, count = (np.asarray(x) for x in E.sample_seeds(jnp.asarray(pts), jnp.asarray(mask), m))
    assert idx.shape == (b, m) and smask.shape == (b, m)
    assert count[0] == min(m, ref[0].sum()) and count[1] == 5
    for i in range(b):
        assert ref[i][idx[i][smask[i]]].all()  # real seeds are graspable
        assert len(set(idx[i][smask[i]].tolist())) == count[i]
    np.testing.assert_array_equal(smask[1], np.arange(m) < 5)
    assert set(idx[1][:5].tolist()) == {3, 7, 11, 40, 90}
    np.testing.assert_array_equal(idx[1][5:], idx[1][0])  # padding repeats the first pick


def _model(c=16, m=16, seed=0):
    return E.EconomicHeads(c, num_seeds=m, rngs=nnx.Rngs(seed))


@nnx.jit
def _forward(model, f, p, pm):
    return model(f, p, pm)


def test_head_shapes_and_masks():
    rng = np.random.default_rng(1)
    b, n, c, m = 2, 128, 16, 16
    model = _model(c, m)
    model.eval()
    f = jnp.asarray(rng.normal(size=(b, n, c)).astype(np.float32))
    p = jnp.asarray(rng.uniform(-0.05, 0.05, (b, n, 3)).astype(np.float32) + np.float32([0, 0, 0.4]))
    pm = jnp.ones((b, n), bool).at[1].set(False)  # frame 1: no valid point
    out = _forward(model, f, p, pm)
    shapes = {"objectness_logits": (b, n, 2), "graspness": (b, n), "seed_xyz": (b, m, 3), "view_score": (b, m, _V),
              "view_index": (b, m), "rotation": (b, m, 3, 3), "angle_logits": (b, m, 13), "depth_logits": (b, m, 5),
              "score_logits": (b, m, 6), "width": (b, m), "group_index": (b, m, 16)}
    for k, s in shapes.items():
        assert out[k].shape == s, k
    g = np.asarray(out["graspable"])
    assert not g[1].any() and int(out["seed_count"][1]) == 0 and not np.asarray(out["seed_mask"][1]).any()
    assert int(out["seed_count"][0]) == min(m, g[0].sum())
    np.testing.assert_array_equal(np.asarray(out["view_index"]), np.argmax(np.asarray(out["view_score"]), -1))
    tmpl = E.template_rotations(_V)
    np.testing.assert_allclose(np.asarray(out["rotation"]), tmpl[np.asarray(out["view_index"])], atol=_ATOL)
    for k in ("angle_logits", "score_logits", "width"):
        assert np.isfinite(np.asarray(out[k])).all()
    # training-time view sampling: explicit key, reproducible, differs from argmax somewhere
    vs = jnp.asarray(rng.normal(size=(b, m, _V)).astype(np.float32))
    k1 = E.select_views(vs, jax.random.key(3))
    np.testing.assert_array_equal(np.asarray(k1), np.asarray(E.select_views(vs, jax.random.key(3))))
    assert (np.asarray(k1) != np.argmax(np.asarray(vs), -1)).any()
    assert (np.asarray(E.select_views(vs.at[..., 0].set(-1e9), jax.random.key(4))) != 0).all()  # min has p = 0


def test_decode_matches_numpy():
    b, m = 1, 4
    views = generate_views(_V)
    vi = np.array([[0, 57, 150, 299]], np.int32)
    ka, kd = np.array([[0, 3, 11, 12]]), np.array([[0, 1, 3, 4]])
    ang = np.full((b, m, 13), -5.0, np.float32)
    np.put_along_axis(ang, ka[..., None], 5.0, -1)
    dep = np.full((b, m, 5), -5.0, np.float32)
    np.put_along_axis(dep, kd[..., None], 5.0, -1)
    sc = np.random.default_rng(2).normal(size=(b, m, 6)).astype(np.float32)
    w = np.array([[-1.0, 0.5, 0.8, 2.0]], np.float32)
    xyz = np.random.default_rng(3).normal(size=(b, m, 3)).astype(np.float32)
    out = {"view_score": jnp.zeros((b, m, _V)), "view_index": jnp.asarray(vi), "angle_logits": jnp.asarray(ang),
           "depth_logits": jnp.asarray(dep), "score_logits": jnp.asarray(sc), "width": jnp.asarray(w),
           "seed_xyz": jnp.asarray(xyz), "seed_mask": jnp.asarray([[True, True, True, False]])}
    g = E.decode(out)
    rec = np.asarray(g.to_array())[0]
    p = np.exp(sc[0] - sc[0].max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    np.testing.assert_allclose(rec[:, 0], p @ np.array(E.SCORE_BINS), atol=_ATOL)
    np.testing.assert_allclose(rec[:, 1], np.clip(1.2 * w[0] / 10, 0, 0.1), atol=_ATOL)
    np.testing.assert_allclose(rec[:, 1], [0.0, 0.06, 0.096, 0.1], atol=_ATOL)
    np.testing.assert_allclose(rec[:, 2], 0.02)
    np.testing.assert_allclose(rec[:, 3], [0.01, 0.02, 0.04, 0.05], atol=_ATOL)
    for i in range(m):
        r = _np_rot(-views[vi[0, i]].astype(np.float64), ka[0, i] * np.pi / 12)
        np.testing.assert_allclose(rec[i, 4:13].reshape(3, 3), r, atol=1e-5)
        np.testing.assert_allclose(r[:, 0], -views[vi[0, i]], atol=1e-5)
    np.testing.assert_allclose(rec[:, 13:16], xyz[0])
    np.testing.assert_array_equal(rec[:, 16], -1)
    np.testing.assert_array_equal(np.asarray(g.valid[0]), [True, True, True, False])
    raw = np.asarray(E.decode(out, raw_score_logits=True).score[0])  # the reference's pred_decode
    np.testing.assert_allclose(raw, sc[0] @ np.array(E.SCORE_BINS), atol=_ATOL)


def _tiny_targets(rng, b, l, k_obj=2):
    pts = rng.uniform(-0.05, 0.05, (b, l, 3)).astype(np.float32) + np.float32([0, 0, 0.4])
    ang = rng.integers(0, 12, (b, l, _V)).astype(np.int8)
    ang[rng.uniform(size=ang.shape) < 0.3] = -1
    dep = np.where(ang >= 0, rng.integers(0, 4, (b, l, _V)), -1).astype(np.int8)
    sco = np.where(ang >= 0, rng.integers(1, 11, (b, l, _V)) / 10.0, 0).astype(np.float32)
    nog = (ang >= 0) & (rng.uniform(size=ang.shape) < 0.3)  # "no grasp" entries, stored as angle 0, depth 0, score 0
    ang[nog], dep[nog], sco[nog] = 0, 0, 0
    wid = np.where(ang >= 0, rng.uniform(0.01, 0.1, (b, l, _V)), 0).astype(np.float32)
    rots = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(b * k_obj * _V)])
    return {"label_points": pts, "label_mask": np.ones((b, l), bool), "label_object": rng.integers(0, k_obj, (b, l)).astype(np.int32),
            "label_vgraspness": rng.uniform(0, 1, (b, l, _V)).astype(np.float32), "label_angle": ang,
            "label_depth": dep, "label_score": sco, "label_width": wid,
            "object_view_rot": rots.reshape(b, k_obj, _V, 3, 3).astype(np.float32)}


def test_assign_targets_matches_numpy():
    rng = np.random.default_rng(4)
    b, m, l = 2, 24, 40
    t = _tiny_targets(rng, b, l)
    t["label_mask"][1, 20:] = False
    seeds = t["label_points"][:, rng.integers(0, 20, m)] + rng.normal(0, 0.004, (b, m, 3)).astype(np.float32)
    smask = np.ones((b, m), bool)
    smask[0, -3:] = False
    vi = rng.integers(0, _V, (b, m)).astype(np.int32)
    a = {k: np.asarray(v) for k, v in E.assign_targets(jnp.asarray(seeds), jnp.asarray(smask), jnp.asarray(vi),
                                                        {k: jnp.asarray(v) for k, v in t.items()}).items()}
    tmpl = E.template_rotations(_V)
    for i in range(b):
        for j in range(m):
            d2 = ((t["label_points"][i] - seeds[i, j]) ** 2).sum(-1)
            d2[~t["label_mask"][i]] = np.inf
            nn = int(np.argmin(d2))
            has = smask[i, j]
            assert a["has_label"][i, j] == has
            if not has:
                assert not a["valid"][i, j]
                np.testing.assert_allclose(a["rotation"][i, j], tmpl[vi[i, j]])
                continue
            assert a["nearest"][i, j] == nn
            ang = int(t["label_angle"][i, nn, vi[i, j]])
            assert a["point_valid"][i, j] == (np.sqrt(d2[nn]) < 0.005)
            assert a["valid"][i, j] == ((np.sqrt(d2[nn]) < 0.005) and ang >= 0)
            assert a["angle"][i, j] == (ang if ang >= 0 else 12)
            assert a["depth"][i, j] == (t["label_depth"][i, nn, vi[i, j]] if ang >= 0 else 4)
            np.testing.assert_allclose(a["width"][i, j], t["label_width"][i, nn, vi[i, j]] if ang >= 0 else 0.1)
            np.testing.assert_allclose(a["vgraspness"][i, j], t["label_vgraspness"][i, nn])
            np.testing.assert_allclose(a["rotation"][i, j], t["object_view_rot"][i, t["label_object"][i, nn], vi[i, j]])
    assert a["valid"].any() and not a["valid"].all()


def _np_template_class(label_rot, tmpl_rot, k, a=12):
    """numpy reference: the template-frame class whose rotation is nearest the label grasp's (brute force over
    the A classes and the jaw's pi symmetry, by the angle between the closing axes)."""
    th = k * np.pi / a
    y_g = np.cos(th) * label_rot[:, 1] + np.sin(th) * label_rot[:, 2]
    best, err = -1, np.inf
    for c in range(a):
        y_c = np.cos(c * np.pi / a) * tmpl_rot[:, 1] + np.sin(c * np.pi / a) * tmpl_rot[:, 2]
        e = np.degrees(np.arccos(min(1.0, abs(float(y_c @ y_g)) / np.linalg.norm(y_g))))
        if e < err - 1e-9:
            best, err = c, e
    return best, err


def test_template_angle_class_matches_numpy():
    """Label grasps re-expressed in the template frame: a label frame that is the template turned in plane by
    phi (or that, mirrored, or with its approach tilted up to 3 deg, as the view re-indexing leaves it) gives
    the class of the nearest template-frame grasp, off by at most 7.5 deg (+ the tilt)."""
    rng = np.random.default_rng(11)
    tmpl = E.template_rotations(_V)
    n = 400
    v, k = rng.integers(0, _V, n), rng.integers(0, 12, n)
    phi = rng.uniform(-np.pi, np.pi, n)
    lab = np.stack([tmpl[v[i]] @ _np_rot(np.array([1.0, 0, 0]), phi[i]) for i in range(n)])
    tilt = rng.normal(size=(n, 3)) * np.radians(3.0) / np.sqrt(3)
    for i in range(n):  # small rotation about a random axis (Rodrigues), then every 4th mirrored (z flipped)
        w = tilt[i]; t = np.linalg.norm(w); kx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / t
        lab[i] = (np.eye(3) + np.sin(t) * kx + (1 - np.cos(t)) * kx @ kx) @ lab[i]
        if i % 4 == 0:
            lab[i] = lab[i] @ np.diag([1.0, 1.0, -1.0])
    got = np.asarray(E.template_angle_class(jnp.asarray(lab, jnp.float32), jnp.asarray(tmpl[v]), jnp.asarray(k)))
    assert got.dtype == np.int32 and got.min() >= 0 and got.max() < 12
    errs = []
    for i in range(n):
        ref, err = _np_template_class(lab[i], tmpl[v[i]], k[i])
        errs.append(err)
        if err < 7.0:  # away from a tie between two classes
            assert got[i] == ref, (i, got[i], ref, err)
    assert max(errs) <= 7.5 + 3.5
    # an exact in-plane turn by a multiple of the class step shifts the class by as many
    lab0 = np.stack([tmpl[v[i]] @ _np_rot(np.array([1.0, 0, 0]), 3 * np.pi / 12) for i in range(n)])
    got0 = np.asarray(E.template_angle_class(jnp.asarray(lab0, jnp.float32), jnp.asarray(tmpl[v]), jnp.asarray(k)))
    np.testing.assert_array_equal(got0, (k + 3) % 12)


def test_assign_targets_template_frame():
    """frame="template": the grouping rotation is the template of the seed's view, the angle targets are the
    label angles re-expressed in it, everything else is as in the label frame; a bad frame name raises."""
    rng = np.random.default_rng(4)
    b, m, l = 2, 24, 40
    t = _tiny_targets(rng, b, l)
    seeds = t["label_points"][:, rng.integers(0, 20, m)] + rng.normal(0, 0.004, (b, m, 3)).astype(np.float32)
    smask = np.ones((b, m), bool)
    smask[0, -3:] = False
    vi = rng.integers(0, _V, (b, m)).astype(np.int32)
    args = (jnp.asarray(seeds), jnp.asarray(smask), jnp.asarray(vi), {k: jnp.asarray(v) for k, v in t.items()})
    a_l = {k: np.asarray(v) for k, v in E.assign_targets(*args).items()}
    a_t = {k: np.asarray(v) for k, v in E.assign_targets(*args, frame="template").items()}
    tmpl = E.template_rotations(_V)
    np.testing.assert_allclose(a_t["rotation"], tmpl[vi], atol=1e-6)
    for key in ("valid", "view_valid", "point_valid", "has_label", "depth", "score", "width", "nearest"):
        np.testing.assert_array_equal(a_t[key], a_l[key])
    vv = a_l["view_valid"]
    assert vv.any() and not vv.all()
    np.testing.assert_array_equal(a_t["angle"][~vv], 12)
    # a "no grasp" entry (score 0; the economic labels store angle 0) keeps its class in the template frame
    nog = vv & (a_l["score"] == 0)
    assert nog.any() and (vv & ~nog).any()
    np.testing.assert_array_equal(a_t["angle"][nog], a_l["angle"][nog])
    for i, j in zip(*np.nonzero(vv & ~nog)):
        ref, err = _np_template_class(a_l["rotation"][i, j], tmpl[vi[i, j]], int(a_l["angle"][i, j]))
        if err < 7.0:
            assert a_t["angle"][i, j] == ref
    # the heads: grouped in the template of each seed's view in training too
    n, c = 64, 16
    f = jnp.asarray(rng.normal(size=(b, n, c)).astype(np.float32))
    p = t["label_points"][:, rng.integers(0, l, n)] + rng.normal(0, 0.004, (b, n, 3)).astype(np.float32)
    for frame in ("label", "template"):
        heads = E.EconomicHeads(c, num_seeds=16, grouping_frame=frame, rngs=nnx.Rngs(0))
        heads.eval()
        out = heads(f, jnp.asarray(p), targets=args[3])
        r, vi2 = np.asarray(out["rotation"]), np.asarray(out["view_index"])
        sup = np.asarray(out["assigned"]["has_label"])
        assert sup.any()
        if frame == "template":
            np.testing.assert_allclose(r, tmpl[vi2], atol=1e-6)
        else:
            assert not np.allclose(r[sup], tmpl[vi2][sup], atol=1e-3)
    with pytest.raises(ValueError, match="frame must be one of"):
        E.assign_targets(*args, frame="camera")
    with pytest.raises(ValueError, match="grouping_frame must be one of"):
        E.EconomicHeads(16, num_seeds=8, grouping_frame="object", rngs=nnx.Rngs(0))


def test_heads_match_radius_sets_which_seeds_are_supervised():
    """``EconomicHeads(match_radius=r)``: a seed is point-matched when its nearest label point is
    closer than r (the reference's 5 mm by default; larger for a coarse label grid)."""
    rng = np.random.default_rng(7)
    b, n, c, m, l = 1, 96, 16, 32, 48
    t = {k: jnp.asarray(v) for k, v in _tiny_targets(rng, b, l).items()}
    f = jnp.asarray(rng.normal(size=(b, n, c)).astype(np.float32))
    p = np.asarray(t["label_points"])[:, rng.integers(0, l, n)] + rng.normal(0, 0.01, (b, n, 3)).astype(np.float32)
    got = {}
    for r in (E.POINT_MATCH_RADIUS, 0.02):
        model = E.EconomicHeads(c, num_seeds=m, match_radius=r, rngs=nnx.Rngs(0))
        model.eval()
        out = nnx.jit(lambda mo, f, p: mo(f, p, targets=t))(model, f, jnp.asarray(p))
        seeds = np.asarray(out["seed_xyz"])[0][np.asarray(out["seed_mask"])[0]]
        d = np.sqrt(((seeds[:, None] - np.asarray(t["label_points"])[0][None]) ** 2).sum(-1)).min(-1)
        pv = np.asarray(out["assigned"]["point_valid"])[0][np.asarray(out["seed_mask"])[0]]
        np.testing.assert_array_equal(pv, d < r)
        got[r] = int(pv.sum())
    assert got[0.02] > got[E.POINT_MATCH_RADIUS]


def _loss_inputs(rng, b=2, n=30, m=8):
    out = {"objectness_logits": rng.normal(size=(b, n, 2)).astype(np.float32),
           "graspness": rng.normal(0, 1.5, (b, n)).astype(np.float32),
           "view_score": rng.normal(size=(b, m, _V)).astype(np.float32),
           "angle_logits": rng.normal(size=(b, m, 13)).astype(np.float32),
           "depth_logits": rng.normal(size=(b, m, 5)).astype(np.float32),
           "score_logits": rng.normal(size=(b, m, 6)).astype(np.float32),
           "width": rng.normal(0, 1, (b, m)).astype(np.float32)}
    valid = rng.uniform(size=(b, m)) < 0.6
    has = valid | (rng.uniform(size=(b, m)) < 0.5)
    assigned = {"vgraspness": rng.uniform(size=(b, m, _V)).astype(np.float32),
                "angle": rng.integers(0, 12, (b, m)), "depth": rng.integers(0, 4, (b, m)),
                "score": rng.integers(0, 11, (b, m)) / np.float32(10), "width": rng.uniform(0, 0.1, (b, m)).astype(np.float32),
                "valid": valid, "has_label": has}
    tg = {"objectness": rng.integers(0, 2, (b, n)), "graspness": rng.uniform(size=(b, n)).astype(np.float32),
          "point_mask": rng.uniform(size=(b, n)) < 0.8}
    return out, assigned, tg


def test_loss_terms_match_numpy_and_masks():
    rng = np.random.default_rng(5)
    out, asg, tg = _loss_inputs(rng)
    j = lambda d: {k: jnp.asarray(v) for k, v in d.items()}
    total, terms = E.economic_loss({**j(out), "assigned": j(asg)}, j(tg))
    pm, obj, v = tg["point_mask"], tg["objectness"], asg["valid"]
    ref = {
        "objectness": _ce(out["objectness_logits"], obj)[pm].mean(),
        "graspness": _smooth_l1(out["graspness"], tg["graspness"])[pm & (obj > 0)].mean(),
        "view": _smooth_l1(out["view_score"], asg["vgraspness"])[asg["has_label"]].mean(),
        "angle": _ce(out["angle_logits"], asg["angle"])[v].mean(),
        "depth": _ce(out["depth_logits"], asg["depth"])[v].mean(),
        "score": _ce(out["score_logits"], np.floor(np.round(asg["score"] * 10) / 2).astype(int))[v].mean(),
        "width": _smooth_l1(out["width"], asg["width"] * 10)[v].mean(),
    }
    for k, r in ref.items():
        np.testing.assert_allclose(float(terms[k]), r, rtol=1e-5, err_msg=k)
    np.testing.assert_allclose(float(total), sum(E.LOSS_WEIGHTS[k] * r for k, r in ref.items()), rtol=1e-5)
    # regression terms vanish when predictions equal targets
    eq = {**out, "graspness": tg["graspness"], "view_score": asg["vgraspness"], "width": asg["width"] * 10}
    _, t2 = E.economic_loss({**j(eq), "assigned": j(asg)}, j(tg))
    for k in ("graspness", "view", "width"):
        assert abs(float(t2[k])) < 1e-7, k
    # masks: changing masked-out predictions changes nothing; no supervised seed -> 0
    poke = {**out, "width": np.where(v, out["width"], 1e3).astype(np.float32),
            "angle_logits": np.where(v[..., None], out["angle_logits"], 1e3).astype(np.float32)}
    _, t3 = E.economic_loss({**j(poke), "assigned": j(asg)}, j(tg))
    for k in ("angle", "width"):
        np.testing.assert_allclose(float(t3[k]), float(terms[k]), rtol=1e-6)
    _, t4 = E.economic_loss({**j(out), "assigned": j({**asg, "valid": np.zeros_like(v), "has_label": np.zeros_like(v)})}, j(tg))
    for k in ("view", "angle", "depth", "score", "width"):
        assert float(t4[k]) == 0.0


def test_overfit_tiny_batch_loss_decreases():
    rng = np.random.default_rng(6)
    b, n, c, m, l = 1, 96, 16, 8, 48
    model = _model(c, m, seed=1)
    model.train()
    t = _tiny_targets(rng, b, l)
    pts = t["label_points"][:, rng.integers(0, l, n)] + rng.normal(0, 0.001, (b, n, 3)).astype(np.float32)
    feats = rng.normal(size=(b, n, c)).astype(np.float32)
    # bias the objectness/graspness so the first forward has graspable seeds
    model.graspable.bias[...] = jnp.asarray([0.0, 2.0, 1.0])
    tg = {"objectness": jnp.ones((b, n), jnp.int32), "graspness": jnp.full((b, n), 0.5)}
    targets = {k: jnp.asarray(v) for k, v in t.items()}
    opt = nnx.Optimizer(model, optax.adam(3e-3), wrt=nnx.Param)

    @nnx.jit
    def step(model, opt, key):
        def lf(model):
            out = model(jnp.asarray(feats), jnp.asarray(pts), targets=targets, key=key)
            return E.economic_loss(out, tg)[0]
        loss, grads = nnx.value_and_grad(lf)(model)
        opt.update(model, grads)
        return loss

    losses = [float(step(model, opt, jax.random.key(0))) for _ in range(30)]
    assert np.all(np.isfinite(losses))
    assert losses[-1] < 0.5 * losses[0], losses


@pytest.mark.parametrize("heads", ["economic", "msgeo"])
def test_batch_without_any_seed_gives_finite_gradients_and_keeps_running_stats(heads):
    """Early in training nothing may be graspable in a whole batch (0 seeds). The loss is then
    the per-point terms only, every gradient is finite (no 0 / 0 in the masked BatchNorm
    statistics of the grouped-feature MLPs) and their running statistics stay as they were."""
    from jaxgrasp.models import msgeo as MG

    rng = np.random.default_rng(8)
    b, n, c, m, l = 2, 64, 16, 8, 32
    cls = E.EconomicHeads if heads == "economic" else MG.MSGeoHeads
    model = cls(c, num_seeds=m, rngs=nnx.Rngs(2))
    model.train()
    model.graspable.bias[...] = jnp.asarray([2.0, -2.0, -5.0])  # background, graspness < 0.1: no seed
    t = {k: jnp.asarray(v) for k, v in _tiny_targets(rng, b, l).items()}
    pts = jnp.asarray(np.asarray(t["label_points"])[:, rng.integers(0, l, n)])
    feats = jnp.asarray(rng.normal(size=(b, n, c)).astype(np.float32))
    tg = {"objectness": jnp.ones((b, n), jnp.int32), "graspness": jnp.full((b, n), 0.5)}
    before = {jax.tree_util.keystr(p): np.asarray(v) for p, v in
              jax.tree_util.tree_leaves_with_path(nnx.state(model, nnx.BatchStat))}

    def lf(model):
        out = model(feats, pts, targets=t, key=jax.random.key(0))
        return E.economic_loss(out, tg)[0], out

    (loss, out), grads = nnx.jit(lambda mo: nnx.value_and_grad(lf, has_aux=True)(mo))(model)
    assert int(np.asarray(out["seed_count"]).sum()) == 0
    assert np.isfinite(float(loss))
    for p, g in jax.tree_util.tree_leaves_with_path(nnx.state(grads)):
        assert np.all(np.isfinite(np.asarray(g))), jax.tree_util.keystr(p)
    after = {jax.tree_util.keystr(p): np.asarray(v) for p, v in
             jax.tree_util.tree_leaves_with_path(nnx.state(model, nnx.BatchStat))}
    grouped = [k for k in before if "mlp" in k]
    assert grouped
    for k in grouped:
        np.testing.assert_array_equal(after[k], before[k], err_msg=k)


def test_postprocess_at_most_k_valid():
    rng = np.random.default_rng(7)
    g_n, k = 40, 8
    views = generate_views(_V)
    vi = rng.integers(0, _V, g_n)
    rot = np.stack([_np_rot(-views[i].astype(np.float64), 0.0) for i in vi]).astype(np.float32)
    t = rng.uniform(-0.1, 0.1, (g_n, 3)).astype(np.float32) + np.float32([0, 0, 0.5])
    t[1] = t[0] + 0.001  # a near duplicate of grasp 0
    rot[1] = rot[0]
    score = rng.uniform(size=g_n).astype(np.float32)
    score[0], score[1] = 0.99, 0.98
    score[2] = 0.995
    cloud = (t[2] + rot[2] @ np.array([-0.025, 0, 0], np.float32))[None].repeat(5, 0)  # points in grasp 2's palm
    from jaxgrasp.grasp import Grasps
    g = Grasps(score=jnp.asarray(score), width=jnp.full(g_n, 0.05), height=jnp.full(g_n, 0.02),
               depth=jnp.full(g_n, 0.02), rotation=jnp.asarray(rot), translation=jnp.asarray(t),
               object_id=jnp.full(g_n, -1, jnp.int32), valid=jnp.asarray(np.arange(g_n) < 30))
    out = E.postprocess(g, jnp.asarray(cloud), top_k=k)
    val = np.asarray(out.valid)
    assert out.capacity == k and 0 < val.sum() <= k
    s = np.asarray(out.score)[val]
    assert np.all(np.diff(s) <= 0)
    kept_t = np.asarray(out.translation)[val]
    assert not np.any(np.all(np.isclose(kept_t, t[2]), -1))  # collided
    assert not np.any(np.all(np.isclose(kept_t, t[1]), -1))  # suppressed by grasp 0
    np.testing.assert_allclose(kept_t[0], t[0])
    assert np.all(s <= 0.99) and np.all(np.isin(s, score[:30]))
    out2 = E.postprocess(g, jnp.asarray(cloud), top_k=64, collision=False)
    assert out2.capacity == 64 and np.asarray(out2.valid).sum() <= 30


def test_frame_targets_dense_views():
    rng = np.random.default_rng(8)
    ns, kv = 6, _V
    top = np.stack([rng.permutation(_V) for _ in range(ns)])
    lab = EconomicLabels(points=rng.uniform(-0.02, 0.02, (ns, 3)).astype(np.float32),
                         pointid=np.array([0, 0, 0, 1, 1, 1]), point_index=np.arange(ns), topview=top,
                         rotations=rng.integers(0, 12, (ns, kv)), depth=rng.integers(0, 4, (ns, kv)),
                         scores=rng.integers(0, 11, (ns, kv)).astype(np.float32) / 10,
                         widths=rng.uniform(0, 0.1, (ns, kv)).astype(np.float32),
                         vgraspness=rng.uniform(size=(ns, _V)).astype(np.float32))
    poses = np.stack([np.eye(4), np.eye(4), np.eye(4)])
    poses[:, 2, 3] = 0.4
    out = econ_targets.frame_targets(lab, poses, np.array([True, True, False]), capacity=8)
    assert out["label_mask"].tolist() == [True] * 6 + [False] * 2
    np.testing.assert_allclose(out["label_points"][:6], lab.points + np.float32([0, 0, 0.4]), atol=1e-6)
    p, kk = 4, 17
    j = top[p, kk]  # identity pose: camera view = object view
    assert out["label_angle"][p, j] == lab.rotations[p, kk] and out["label_depth"][p, j] == lab.depth[p, kk]
    np.testing.assert_allclose(out["label_width"][p, j], lab.widths[p, kk])
    np.testing.assert_allclose(out["object_view_rot"][0], E.template_rotations(_V), atol=1e-6)
    small = econ_targets.frame_targets(lab, poses, capacity=3, points=lab.points[:2] + np.float32([0, 0, 0.4]), near=1e-3)
    assert small["label_mask"].sum() == 2
    with pytest.raises(ValueError, match="capacity"):
        econ_targets.frame_targets(lab, poses, capacity=0)
    # out=: the same arrays written into given (dirty) buffers, e.g. slices of a batch
    bufs = {k: np.full_like(v, 7) for k, v in out.items()}
    got = econ_targets.frame_targets(lab, poses, np.array([True, True, False]), capacity=8, out=bufs)
    assert got is bufs
    for k in out:
        np.testing.assert_array_equal(bufs[k], out[k], err_msg=k)
    with pytest.raises(ValueError, match="label_angle"):
        econ_targets.frame_targets(lab, poses, capacity=8, out={**bufs, "label_angle": bufs["label_angle"][:4]})
    with pytest.raises(ValueError, match="keys"):
        econ_targets.frame_targets(lab, poses, capacity=8, out={"label_points": bufs["label_points"]})
