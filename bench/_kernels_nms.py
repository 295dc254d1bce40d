"""Benchmarks of jaxgrasp.kernels.nms and jaxgrasp.kernels.collision.

Groups (full size; ``small`` shrinks them):
  grasp_nms G=1024 / G=4096 clustered   numpy greedy loop (first) vs jitted grasp_nms
  gripper_collision P=20000 G=1024      numpy vectorised box test (first) vs jitted gripper_collision

Checks, printed while the cases are built: NMS keep masks are identical (the
grasp sets hold no pair within 1e-6 of a threshold, so float32 and float64
agree); collision outputs are identical for every grasp with no point within
1e-6 m of a box face, and bracketed for the rest.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from _harness import Case
from jaxgrasp.grasp import approach_to_rotation
from jaxgrasp.kernels import collision, nms

T_THRESH, R_THRESH_DEG = 0.03, 30.0
COS_C = 1.0 + 2.0 * np.cos(np.deg2rad(R_THRESH_DEG))


# ---------------------------------------------------------------- data


def _rot_about(axis, angle):
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    k = np.zeros(axis.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def clustered_grasps(rng, g):
    """g grasps in g // 40 clusters (2 cm spread, up to ~30 deg apart) with
    random scores; grasps in a pair within 1e-6 of a threshold are marked
    invalid so the float32 result must equal the float64 one exactly."""
    n_c = max(1, g // 40)
    ct = rng.uniform(-0.3, 0.3, (n_c, 3)) + [0, 0, 0.6]
    ca = rng.normal(size=(n_c, 3))
    cr = np.asarray(approach_to_rotation(ca, rng.uniform(0, np.pi, n_c)), np.float64)
    lab = rng.integers(0, n_c, g)
    t = (ct[lab] + rng.normal(scale=0.02, size=(g, 3))).astype(np.float32)
    r = (cr[lab] @ _rot_about(rng.normal(size=(g, 3)), rng.uniform(0, 0.5, g))).astype(np.float32)
    s = rng.uniform(0, 1, g).astype(np.float32)
    valid = np.ones(g, bool)
    t64, r64 = t.astype(np.float64), r.reshape(g, 9).astype(np.float64)
    for i0 in range(0, g, 512):  # pairwise margins, chunked
        d = np.sqrt(((t64[i0:i0 + 512, None] - t64[None]) ** 2).sum(-1))
        tr = r64[i0:i0 + 512] @ r64.T
        amb = (np.abs(d - T_THRESH) < 1e-6) & (tr > COS_C - 1e-5) | (np.abs(tr - COS_C) < 1e-5) & (d < T_THRESH + 1e-6)
        valid[i0 + np.flatnonzero(amb.any(1))] = False
    return t, r, s, valid


def scene(rng, p, g):
    """A table (plane z = 0.75 in the camera frame) with 12 spheres on it,
    p points (a voxel-downsampled cloud's worth), g grasps on the spheres'
    surfaces approaching along the inward normal."""
    n_s = 12
    rad = rng.uniform(0.025, 0.06, n_s)
    ctr = np.stack([rng.uniform(-0.25, 0.25, n_s), rng.uniform(-0.2, 0.2, n_s), 0.75 - rad], 1)
    n_table = p // 2
    table = np.stack([rng.uniform(-0.35, 0.35, n_table), rng.uniform(-0.3, 0.3, n_table), np.full(n_table, 0.75)], 1)
    lab = rng.integers(0, n_s, p - n_table)
    nrm = rng.normal(size=(p - n_table, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    spheres = ctr[lab] + rad[lab, None] * nrm
    pts = np.concatenate([table, spheres]).astype(np.float32)
    gl = rng.integers(0, n_s, g)
    gn = rng.normal(size=(g, 3))
    gn[:, 2] = -np.abs(gn[:, 2])  # visible side (towards the camera)
    gn /= np.linalg.norm(gn, axis=1, keepdims=True)
    t = (ctr[gl] + rad[gl, None] * gn).astype(np.float32)
    r = np.asarray(approach_to_rotation(-gn, rng.choice(np.arange(12) * np.pi / 12, g)), np.float32)
    w = np.clip(2 * rad[gl] + rng.uniform(-0.02, 0.03, g), 0, 0.1).astype(np.float32)
    d = rng.choice([0.01, 0.02, 0.03, 0.04], g).astype(np.float32)
    return pts, t, r, w, d


# ---------------------------------------------------------------- baselines


def np_nms(t, r, s, valid):
    """The numpy greedy loop: visit by descending score, each kept grasp
    suppresses every near one at once (vectorised per kept grasp)."""
    g = len(s)
    t = t.astype(np.float64)
    rf = r.reshape(g, 9).astype(np.float64)
    order = np.argsort(-s, kind="stable")
    keep = np.zeros(g, bool)
    dropped = ~valid
    for i in order:
        if dropped[i]:
            continue
        keep[i] = True
        dropped |= (((t - t[i]) ** 2).sum(1) < T_THRESH**2) & (rf @ rf[i] > COS_C)
    return keep


def np_collision(points, t, r, w, d, eps=0.0, chunk=32):
    """graspnetAPI collision_detection's masks, vectorised over (grasp chunk,
    points); eps grows (> 0) or shrinks (< 0) every box. Returns
    (collision, empty, inner, finger, palm) as an (5, G) int array."""
    out = []
    p = points.astype(np.float64)
    for i0 in range(0, len(t), chunk):
        sl = slice(i0, i0 + chunk)
        q = np.matmul(p[None] - t[sl, None].astype(np.float64), r[sl].astype(np.float64))
        x, y, z = q[..., 0], q[..., 1], q[..., 2]
        hw, dd, e = w[sl, None] / 2.0, d[sl, None], eps
        m1 = (z > -0.01 - e) & (z < 0.01 + e)
        m2 = (x > -0.02 - e) & (x < dd + e)
        m3, m4 = y > -(hw + 0.01) - e, y < -hw + e
        m5, m6 = y < hw + 0.01 + e, y > hw - e
        m7 = (x > -0.03 - e) & (x < -0.02 + e)
        fingers = (m1 & m2 & m3 & m4) | (m1 & m2 & m5 & m6)
        palm = m1 & m3 & m5 & m7
        inner = m1 & m2 & (y >= -hw - e) & (y <= hw + e)
        nf, npalm, ni = fingers.sum(1), palm.sum(1), inner.sum(1)
        out.append(np.stack([nf + npalm > 0, ni < 10, ni, nf, npalm]))
    return np.concatenate(out, 1).astype(np.int64)


# ---------------------------------------------------------------- cases


def cases(small: bool = False) -> list[Case]:
    rng = np.random.default_rng(0)
    out: list[Case] = []

    for g in ((256, 512) if small else (1024, 4096)):
        t, r, s, valid = clustered_grasps(rng, g)
        group = f"grasp_nms G={g} clustered"
        jt, jr, js, jv = (jnp.asarray(a) for a in (t, r, s, valid))
        ref = np_nms(t, r, s, valid)
        got = np.asarray(nms.grasp_nms(jt, jr, js, jv))
        n_diff = int((got != ref).sum())
        print(f"check {group}: kept {int(ref.sum())} of {int(valid.sum())} valid; keep masks differ at {n_diff}")
        assert n_diff == 0, f"{group}: jaxgrasp keep mask differs from the numpy greedy loop at {n_diff} grasps"
        out.append(Case(group, "numpy greedy loop", lambda t=t, r=r, s=s, v=valid: np_nms(t, r, s, v), g))
        out.append(Case(group, "jaxgrasp jit", lambda a=(jt, jr, js, jv): nms.grasp_nms(*a), g))

    p, g = (2000, 256) if small else (20000, 1024)
    pts, t, r, w, d = scene(rng, p, g)
    group = f"gripper_collision P={p} G={g}"
    args = tuple(jnp.asarray(a) for a in (pts, t, r, w, d))
    ref = np_collision(pts, t, r, w, d)
    lo, hi = np_collision(pts, t, r, w, d, -1e-6), np_collision(pts, t, r, w, d, 1e-6)
    got = np.stack([np.asarray(a).astype(np.int64) for a in collision.gripper_collision(*args)])
    amb = (lo[2:] != hi[2:]).any(0)
    n_diff = int((got[:, ~amb] != ref[:, ~amb]).any(0).sum())
    bracket = bool(np.all(got[2:] >= lo[2:]) and np.all(got[2:] <= hi[2:]))
    print(f"check {group}: {int(ref[0].sum())} collide, {int(ref[1].sum())} empty; "
          f"{int(amb.sum())} grasps with a point within 1e-6 m of a face; "
          f"exact elsewhere: differ at {n_diff}; bracketed: {bracket}")
    assert n_diff == 0 and bracket, f"{group}: jaxgrasp differs from the numpy box test"
    out.append(Case(group, "numpy vectorised", lambda a=(pts, t, r, w, d): np_collision(*a), g))
    out.append(Case(group, "jaxgrasp jit", lambda a=args: collision.gripper_collision(*a), g))
    return out
