"""jaxgrasp.kernels.grouping against plain numpy references (loops per centre)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxgrasp.kernels import grouping as G

_RTOL_SQ = 1e-6  # knn squared distances vs the same float32 formula in numpy
_MARGIN = 1e-4  # rigid-motion test: points kept this far (m, m^2) from every boundary

MS_RADII = (0.0125, 0.025, 0.0375, 0.05)  # MSGeoGrasp scales
MS_K = (16, 24, 24, 32)


# ------------------------------------------------------------------ references


def _pad_list(h, k):
    out = np.zeros(k, np.int64)
    if len(h):
        out[:] = h[0]
        out[: min(k, len(h))] = h[:k]
    return out


def _finish_ref(inside, d2, k, order):
    idx, cnt, hits = [], [], []
    for m in range(inside.shape[0]):
        h = np.flatnonzero(inside[m])
        if order == "nearest":
            h = h[np.lexsort((h, d2[m, h]))]
        idx.append(_pad_list(h, k))
        cnt.append(min(k, len(h)))
        hits.append(len(h))
    return np.array(idx).reshape(-1, k), np.array(cnt), np.array(hits)


def _sq32(p, c):
    d = (p - c).astype(np.float32)
    return d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]


def ref_ball(points, centers, r, k, mask=None, order="index"):
    p, c = np.asarray(points, np.float32), np.asarray(centers, np.float32)
    r2 = np.float32(r) * np.float32(r)
    d2 = np.array([_sq32(p, cm) for cm in c]).reshape(len(c), len(p))
    inside = d2 < r2
    if mask is not None:
        inside &= mask[None]
    return _finish_ref(inside, d2, k, order)


def ref_cyl(points, centers, rots, r, hmin, hmax, k, mask=None, order="index"):
    p, c, rr = (np.asarray(a, np.float32) for a in (points, centers, rots))
    r2 = np.float32(r) * np.float32(r)
    inside = np.zeros((len(c), len(p)), bool)
    d2 = np.zeros((len(c), len(p)), np.float32)
    for m in range(len(c)):
        d = p - c[m]
        loc = [d[:, 0] * rr[m, 0, j] + d[:, 1] * rr[m, 1, j] + d[:, 2] * rr[m, 2, j] for j in range(3)]
        inside[m] = (loc[1] * loc[1] + loc[2] * loc[2] < r2) & (loc[0] > np.float32(hmin)) & (loc[0] < np.float32(hmax))
        d2[m] = _sq32(p, c[m])
    if mask is not None:
        inside &= mask[None]
    return _finish_ref(inside, d2, k, order)


def ref_knn(queries, points, k, mask=None):
    p, q = np.asarray(points, np.float32), np.asarray(queries, np.float32)
    n = len(p)
    sq = np.full((len(q), k), np.inf, np.float32)
    idx = np.full((len(q), k), n, np.int64)
    for m in range(len(q)):
        d2 = _sq32(p, q[m])
        cand = np.arange(n) if mask is None else np.flatnonzero(mask)
        cand = cand[np.lexsort((cand, d2[cand]))][:k]
        sq[m, : len(cand)] = d2[cand]
        idx[m, : len(cand)] = cand
    return sq, idx


def random_rotations(rng, m):
    q, r = np.linalg.qr(rng.normal(size=(m, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 2] *= -1
    return q.astype(np.float32)


def cloud(rng, n, m, scale=0.1):
    pts = rng.uniform(-scale, scale, (n, 3)).astype(np.float32)
    ctr = pts[rng.choice(n, m)] + rng.normal(0, 0.002, (m, 3)).astype(np.float32)
    return pts, ctr


def assert_grouped(res, ref):
    idx, cnt, hits = ref
    np.testing.assert_array_equal(np.asarray(res.indices), idx)
    np.testing.assert_array_equal(np.asarray(res.counts), cnt)
    np.testing.assert_array_equal(np.asarray(res.hits), hits)
    assert res.indices.dtype == jnp.int32 and res.counts.dtype == jnp.int32 and res.hits.dtype == jnp.int32


# Tests call the ops through jit (static capacities/orders): eager dispatch of
# the many small ops is slow on CPU; jit == eager is checked separately below.
@functools.lru_cache(maxsize=None)
def _jitted(name, **static):
    op = getattr(G, name)
    return jax.jit(lambda *a, mask=None, **kw: op(*a, mask=mask, **kw, **static))


def ball(p, c, r, k, mask=None, order="index"):
    return _jitted("ball_query", max_samples=k, order=order)(p, c, np.float32(r), mask=mask)


def cyl(p, c, rot, r, lo, hi, k, mask=None, order="index"):
    return _jitted("cylinder_query", max_samples=k, order=order)(p, c, rot, np.float32(r), np.float32(lo), np.float32(hi), mask=mask)


def mscyl(p, c, rot, radii, ks, lo, hi, mask=None, order="index"):
    return _jitted("multi_scale_cylinder_query", radii=radii, max_samples=ks, order=order)(p, c, rot, hmin=np.float32(lo), hmax=np.float32(hi), mask=mask)


def knn(q, p, k, mask=None):
    return _jitted("knn", k=k)(q, p, mask=mask)


SIZES = [(1, 1, 1), (37, 5, 4), (300, 33, 16), (2000, 64, 64)]


# ------------------------------------------------------------------ ball query


@pytest.mark.parametrize("order", ["index", "nearest"])
@pytest.mark.parametrize("n,m,k", SIZES)
def test_ball_query_matches_numpy(n, m, k, order):
    rng = np.random.default_rng(n * 7 + k)
    pts, ctr = cloud(rng, n, m)
    for r in (0.01, 0.04):
        res = ball(pts, ctr, r, k, order=order)
        assert_grouped(res, ref_ball(pts, ctr, r, k, order=order))
    if n >= 300:
        assert np.any(np.asarray(res.hits) > k)  # overflow exercised at the big radius


def test_ball_query_strict_boundary_and_padding():
    # exactly representable distances: 0.25 (in), 0.5 (= radius, out), 0.75 (out)
    pts = np.array([[0.75, 0, 0], [0.5, 0, 0], [0, 0.25, 0], [0, 0, -0.25], [0.0, 0.0, 0.0]], np.float32)
    ctr = np.array([[0, 0, 0], [5, 5, 5]], np.float32)
    res = ball(pts, ctr, 0.5, 5)
    np.testing.assert_array_equal(res.indices, [[2, 3, 4, 2, 2], [0, 0, 0, 0, 0]])
    np.testing.assert_array_equal(res.counts, [3, 0])
    np.testing.assert_array_equal(res.hits, [3, 0])
    near = ball(pts, ctr, 0.5, 5, order="nearest")
    np.testing.assert_array_equal(near.indices, [[4, 2, 3, 4, 4], [0, 0, 0, 0, 0]])
    np.testing.assert_array_equal(near.counts, [3, 0])


def test_ball_query_nearest_ties_by_index_across_blocks():
    # a grid with spacing 1/64 (exact in float32): many points at exactly equal
    # distances, spread over many 32-point blocks and shuffled in index order
    rng = np.random.default_rng(3)
    g = np.stack(np.meshgrid(*[np.arange(-6, 7)] * 3, indexing="ij"), -1).reshape(-1, 3) / 64.0
    pts = g[rng.permutation(len(g))].astype(np.float32)
    ctr = (np.array([[0, 0, 0], [1, 2, -1], [3, 3, 3]]) / 64.0).astype(np.float32)
    for k in (1, 7, 27, 40):
        res = ball(pts, ctr, 2.5 / 64, k, order="nearest")
        assert_grouped(res, ref_ball(pts, ctr, 2.5 / 64, k, order="nearest"))


def test_ball_query_mask_and_empty():
    rng = np.random.default_rng(4)
    pts, ctr = cloud(rng, 400, 20)
    mask = rng.uniform(size=400) < 0.6
    for order in ("index", "nearest"):
        res = ball(pts, ctr, 0.03, 12, mask=mask, order=order)
        assert_grouped(res, ref_ball(pts, ctr, 0.03, 12, mask=mask, order=order))
        assert np.all(mask[np.asarray(res.indices)[np.arange(12)[None] < np.asarray(res.counts)[:, None]]])
        # all masked: nothing inside
        none = ball(pts, ctr, 0.03, 12, mask=np.zeros(400, bool), order=order)
        assert np.all(np.asarray(none.counts) == 0) and np.all(np.asarray(none.indices) == 0)
        # no points at all, and no centres at all
        e = ball(np.zeros((0, 3), np.float32), ctr, 0.03, 12, order=order)
        assert e.indices.shape == (20, 12) and np.all(np.asarray(e.counts) == 0) and np.all(np.asarray(e.indices) == 0)
        z = ball(pts, np.zeros((0, 3), np.float32), 0.03, 12, order=order)
        assert z.indices.shape == (0, 12) and z.counts.shape == (0,)


@settings(max_examples=12, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), radius=st.floats(0.005, 0.08))
def test_ball_query_nearest_permutation_equivariant(seed, radius):
    rng = np.random.default_rng(seed)
    pts, ctr = cloud(rng, 257, 9)
    perm = rng.permutation(257)
    a = np.asarray(ball(pts, ctr, radius, 10, order="nearest").indices)
    b = ball(pts[perm], ctr, radius, 10, order="nearest")
    cnt = np.asarray(b.counts)
    real = np.arange(10)[None] < cnt[:, None]
    # b indexes the permuted cloud: map back through perm
    np.testing.assert_array_equal(np.where(real, perm[np.asarray(b.indices)], 0), np.where(real, a, 0))
    assert_grouped(b, ref_ball(pts[perm], ctr, radius, 10, order="nearest"))


# ------------------------------------------------------------------ cylinder


@pytest.mark.parametrize("order", ["index", "nearest"])
@pytest.mark.parametrize("n,m,k", SIZES)
def test_cylinder_query_matches_numpy(n, m, k, order):
    rng = np.random.default_rng(n + 11 * k)
    pts, ctr = cloud(rng, n, m)
    rot = random_rotations(rng, m)
    mask = rng.uniform(size=n) < 0.8
    for r, lo, hi in ((0.02, -0.02, 0.04), (0.05, 0.0, 0.1)):
        res = cyl(pts, ctr, rot, r, lo, hi, k, order=order)
        assert_grouped(res, ref_cyl(pts, ctr, rot, r, lo, hi, k, order=order))
    res = cyl(pts, ctr, rot, 0.04, -0.02, 0.04, k, mask=mask, order=order)
    assert_grouped(res, ref_cyl(pts, ctr, rot, 0.04, -0.02, 0.04, k, mask=mask, order=order))


def test_cylinder_query_frame_and_strict_bounds():
    # rotation whose local x (first column) is the world z axis
    rot = np.array([[[0, 1, 0], [0, 0, 1], [1, 0, 0]]], np.float32)
    assert np.isclose(np.linalg.det(rot[0]), 1)
    ctr = np.array([[1, 1, 1]], np.float32)
    off = np.array(
        [
            [0, 0, -0.25],  # local x = -0.25 = hmin: out
            [0, 0, -0.125],  # in
            [0, 0, 0.5],  # local x = hmax: out
            [0.25, 0, 0.25],  # in (radial 0.25)
            [0.5, 0, 0.25],  # radial = radius: out
            [0, 0.375, 0.25],  # in
            [0, 0, 0.75],  # out along the axis
        ],
        np.float32,
    )
    res = cyl(off + ctr, ctr, rot, 0.5, -0.25, 0.5, 6)
    np.testing.assert_array_equal(res.indices, [[1, 3, 5, 1, 1, 1]])
    np.testing.assert_array_equal(res.counts, [3])
    near = cyl(off + ctr, ctr, rot, 0.5, -0.25, 0.5, 6, order="nearest")
    np.testing.assert_array_equal(near.indices, [[1, 3, 5, 1, 1, 1]])  # |d|^2 = 1/64, 1/8, 0.203
    # the identity frame: the cylinder axis is world x
    res = cyl(off[:, ::-1] + ctr, ctr, np.eye(3, dtype=np.float32)[None], 0.5, -0.25, 0.5, 6)
    np.testing.assert_array_equal(res.indices, [[1, 3, 5, 1, 1, 1]])


def _safe_cylinder_cloud(rng, n, m, r, lo, hi):
    """Random cloud, centres, rotations and a mask dropping every point within
    _MARGIN of a cylinder boundary of any centre (so rounding cannot flip it)."""
    pts, ctr = cloud(rng, n, m)
    rot = random_rotations(rng, m)
    loc = np.einsum("mji,mnj->mni", rot.astype(np.float64), pts[None].astype(np.float64) - ctr[:, None].astype(np.float64))
    rho = np.sqrt(loc[..., 1] ** 2 + loc[..., 2] ** 2)
    near = (np.abs(rho - r) < _MARGIN) | (np.abs(loc[..., 0] - lo) < _MARGIN) | (np.abs(loc[..., 0] - hi) < _MARGIN)
    return pts, ctr, rot, ~near.any(0)


@settings(max_examples=10, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), angle=st.floats(-np.pi, np.pi), t=st.tuples(*[st.floats(-1, 1)] * 3))
def test_cylinder_query_rigid_motion_invariant(seed, angle, t):
    rng = np.random.default_rng(seed)
    r, lo, hi = 0.03, -0.02, 0.04
    pts, ctr, rot, mask = _safe_cylinder_cloud(rng, 300, 12, r, lo, hi)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    q = np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx
    t = np.asarray(t)
    a = cyl(pts, ctr, rot, r, lo, hi, 12, mask=mask)
    b = cyl(
        (pts @ q.T + t).astype(np.float32),
        (ctr @ q.T + t).astype(np.float32),
        np.einsum("ij,mjk->mik", q, rot).astype(np.float32),
        r,
        lo,
        hi,
        12,
        mask=mask,
    )
    np.testing.assert_array_equal(np.asarray(a.indices), np.asarray(b.indices))
    np.testing.assert_array_equal(np.asarray(a.hits), np.asarray(b.hits))
    assert_grouped(a, ref_cyl(pts, ctr, rot, r, lo, hi, 12, mask=mask))


# ------------------------------------------------------------------ multi-scale


@pytest.mark.parametrize("order", ["index", "nearest"])
def test_multi_scale_equals_single_scale_and_numpy(order):
    rng = np.random.default_rng(5)
    pts, ctr = cloud(rng, 2000, 40)
    rot = random_rotations(rng, 40)
    mask = rng.uniform(size=2000) < 0.9
    ms = mscyl(pts, ctr, rot, MS_RADII, MS_K, -0.02, 0.04, mask=mask, order=order)
    assert len(ms) == 4
    for res, r, k in zip(ms, MS_RADII, MS_K):
        one = cyl(pts, ctr, rot, r, -0.02, 0.04, k, mask=mask, order=order)
        for a, b in zip(res, one):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert_grouped(res, ref_cyl(pts, ctr, rot, r, -0.02, 0.04, k, mask=mask, order=order))
    assert np.asarray(ms[-1].hits).max() > 32  # the big scale overflows
    # unsorted radii, repeated radius
    ms2 = mscyl(pts, ctr, rot, (0.05, 0.0125, 0.05), (8, 4, 32), -0.02, 0.04, order=order)
    for res, r, k in zip(ms2, (0.05, 0.0125, 0.05), (8, 4, 32)):
        assert_grouped(res, ref_cyl(pts, ctr, rot, r, -0.02, 0.04, k, order=order))


# ------------------------------------------------------------------ knn


@pytest.mark.parametrize("n,m,k", [(1, 3, 1), (50, 7, 5), (700, 40, 16), (3000, 30, 64), (20, 4, 40)])
def test_knn_matches_numpy(n, m, k):
    rng = np.random.default_rng(n + k)
    pts, q = cloud(rng, n, m)
    res = knn(q, pts, k)
    sq, idx = ref_knn(q, pts, k)
    np.testing.assert_array_equal(np.asarray(res.indices), idx)
    np.testing.assert_allclose(np.asarray(res.sq_dists), sq, rtol=_RTOL_SQ, atol=0)
    assert res.sq_dists.dtype == jnp.float32 and res.indices.dtype == jnp.int32
    mask = rng.uniform(size=n) < 0.5
    res = knn(q, pts, k, mask=mask)
    sq, idx = ref_knn(q, pts, k, mask=mask)
    np.testing.assert_array_equal(np.asarray(res.indices), idx)
    np.testing.assert_allclose(np.asarray(res.sq_dists), sq, rtol=_RTOL_SQ, atol=0)
    assert not np.any(np.isnan(np.asarray(res.sq_dists)))


def test_knn_ties_padding_and_empty():
    rng = np.random.default_rng(6)
    g = np.stack(np.meshgrid(*[np.arange(-4, 5)] * 3, indexing="ij"), -1).reshape(-1, 3) / 32.0
    pts = np.concatenate([g, g])[rng.permutation(2 * len(g))].astype(np.float32)  # every point twice
    q = (np.array([[0, 0, 0], [1, 1, 0], [4, 4, 4]]) / 32.0).astype(np.float32)
    for k in (1, 6, 33, 100):
        res = knn(q, pts, k)
        sq, idx = ref_knn(q, pts, k)
        np.testing.assert_array_equal(np.asarray(res.indices), idx)
        np.testing.assert_array_equal(np.asarray(res.sq_dists), sq)
    # fewer valid points than k: +inf and index N, never NaN
    mask = np.zeros(len(pts), bool)
    mask[[5, 900, 17]] = True
    res = knn(q, pts, 5, mask=mask)
    assert np.all(np.isinf(np.asarray(res.sq_dists)[:, 3:])) and np.all(np.asarray(res.indices)[:, 3:] == len(pts))
    np.testing.assert_array_equal(np.sort(np.asarray(res.indices)[:, :3], axis=1), np.tile([5, 17, 900], (3, 1)))
    e = knn(q, np.zeros((0, 3), np.float32), 4)
    assert np.all(np.isinf(np.asarray(e.sq_dists))) and np.all(np.asarray(e.indices) == 0)


def test_knn_gradient_finite_and_correct():
    rng = np.random.default_rng(7)
    pts, q = cloud(rng, 200, 6)
    f = lambda qq: jnp.sum(knn(qq, pts, 4).sq_dists)  # noqa: E731
    grad = np.asarray(jax.grad(f)(q))
    idx = np.asarray(knn(q, pts, 4).indices)
    expect = 2 * (4 * q - pts[idx].sum(1))
    assert np.all(np.isfinite(grad))
    np.testing.assert_allclose(grad, expect, rtol=1e-4, atol=1e-6)


# ------------------------------------------------------------------ jit / vmap / recompile


def test_vmap_equals_loop_and_jit_equals_eager():
    rng = np.random.default_rng(8)
    b = 3
    clouds = [cloud(rng, 500, 24) for _ in range(b)]
    pts = np.stack([c[0] for c in clouds])
    ctr = np.stack([c[1] for c in clouds])
    rot = np.stack([random_rotations(rng, 24) for _ in range(b)])
    mask = rng.uniform(size=(b, 500)) < 0.7
    fns = {
        "ball": lambda p, c, r, m: G.ball_query(p, c, 0.03, 16, mask=m),
        "ball_near": lambda p, c, r, m: G.ball_query(p, c, 0.03, 16, mask=m, order="nearest"),
        "cyl": lambda p, c, r, m: G.cylinder_query(p, c, r, 0.03, -0.02, 0.04, 16, mask=m),
        "ms": lambda p, c, r, m: G.multi_scale_cylinder_query(p, c, r, (0.01, 0.03), (8, 16), -0.02, 0.04, mask=m, order="nearest"),
        "knn": lambda p, c, r, m: G.knn(c, p, 8, mask=m),
    }
    for name, fn in fns.items():
        batched = jax.jit(jax.vmap(fn))(pts, ctr, rot, mask)
        jitted = jax.jit(fn)
        for i in range(b):
            one = jitted(pts[i], ctr[i], rot[i], mask[i])
            eager = i == 0 and name in ("ball", "cyl", "knn")  # eager dispatch is slow: once per op
            ref = fn(pts[i], ctr[i], rot[i], mask[i]) if eager else one
            for x, y, z in zip(jax.tree.leaves(batched), jax.tree.leaves(one), jax.tree.leaves(ref)):
                x, y, z = np.asarray(x)[i], np.asarray(y), np.asarray(z)
                if x.dtype == np.float32:  # fusion may differ by an ulp (FMA contraction)
                    np.testing.assert_allclose(x, y, rtol=_RTOL_SQ, err_msg=name)
                    np.testing.assert_allclose(z, y, rtol=_RTOL_SQ, err_msg=name)
                else:
                    np.testing.assert_array_equal(x, y, err_msg=name)
                    np.testing.assert_array_equal(z, y, err_msg=name)


def test_no_recompile_on_second_call():
    traces = []

    def fn(p, c, rot, r):
        traces.append(1)
        return (G.ball_query(p, c, r, 8), G.cylinder_query(p, c, rot, r, -0.01, 0.02, 8, order="nearest"), G.knn(c, p, 4))

    f = jax.jit(fn)
    rng = np.random.default_rng(9)
    for r in (0.02, 0.03):
        pts, ctr = cloud(rng, 300, 10)
        jax.block_until_ready(f(pts, ctr, random_rotations(rng, 10), np.float32(r)))
    assert len(traces) == 1
    if hasattr(f, "_cache_size"):
        assert f._cache_size() == 1


def test_traced_bad_radius_gives_no_hits():
    pts, ctr = cloud(np.random.default_rng(10), 100, 5)
    f = jax.jit(lambda r: G.ball_query(pts, ctr, r, 4))
    res = f(-0.5)
    assert np.all(np.asarray(res.counts) == 0) and np.all(np.asarray(res.indices) == 0)
    g = jax.jit(lambda lo, hi: G.cylinder_query(pts, ctr, np.tile(np.eye(3, dtype=np.float32), (5, 1, 1)), 0.1, lo, hi, 4))
    assert np.all(np.asarray(g(0.05, -0.05).counts) == 0)


# ------------------------------------------------------------------ bad input


def test_bad_inputs():
    p = np.zeros((10, 3), np.float32)
    c = np.zeros((4, 3), np.float32)
    rot = np.tile(np.eye(3, dtype=np.float32), (4, 1, 1))
    with pytest.raises(ValueError, match=r"points in ball_query: expected shape \(N, 3\)"):
        G.ball_query(np.zeros((10, 2), np.float32), c, 0.1, 4)
    with pytest.raises(ValueError, match=r"centers in ball_query: expected shape \(M, 3\)"):
        G.ball_query(p, np.zeros((2, 4, 3), np.float32), 0.1, 4)
    with pytest.raises(TypeError, match="floating-point"):
        G.ball_query(p.astype(np.int32), c, 0.1, 4)
    with pytest.raises(ValueError, match=r"radius in ball_query: expected a value > 0, got 0.0"):
        G.ball_query(p, c, 0.0, 4)
    with pytest.raises(ValueError, match=r"radius in ball_query: expected a value > 0"):
        G.ball_query(p, c, -1.0, 4)
    with pytest.raises(ValueError, match=r"max_samples in ball_query: expected an int >= 1, got 0"):
        G.ball_query(p, c, 0.1, 0)
    with pytest.raises(TypeError, match=r"max_samples in ball_query: expected a static Python int"):
        G.ball_query(p, c, 0.1, 4.0)
    with pytest.raises(ValueError, match=r"order in ball_query"):
        G.ball_query(p, c, 0.1, 4, order="random")
    with pytest.raises(ValueError, match=r"mask in ball_query: expected shape \(10,\)"):
        G.ball_query(p, c, 0.1, 4, mask=np.ones(9, bool))
    with pytest.raises(TypeError, match=r"mask in ball_query: expected a bool array"):
        G.ball_query(p, c, 0.1, 4, mask=np.ones(10, np.int32))
    with pytest.raises(ValueError, match=r"points in ball_query: expected finite values"):
        G.ball_query(np.full((10, 3), np.nan, np.float32), c, 0.1, 4)
    with pytest.raises(ValueError, match=r"rotations in cylinder_query: expected shape \(4, 3, 3\)"):
        G.cylinder_query(p, c, rot[:3], 0.1, -0.1, 0.1, 4)
    with pytest.raises(ValueError, match=r"rotations in cylinder_query: expected shape \(4, 3, 3\)"):
        G.cylinder_query(p, c, np.zeros((4, 9), np.float32), 0.1, -0.1, 0.1, 4)
    with pytest.raises(ValueError, match=r"expected hmin < hmax, got hmin=0.1, hmax=0.1"):
        G.cylinder_query(p, c, rot, 0.1, 0.1, 0.1, 4)
    with pytest.raises(ValueError, match=r"radius in cylinder_query: expected a value > 0"):
        G.cylinder_query(p, c, rot, -0.1, -0.1, 0.1, 4)
    with pytest.raises(ValueError, match=r"max_samples\[1\] in multi_scale_cylinder_query: expected an int >= 1"):
        G.multi_scale_cylinder_query(p, c, rot, (0.1, 0.2), (4, 0), -0.1, 0.1)
    with pytest.raises(ValueError, match=r"same length|one length"):
        G.multi_scale_cylinder_query(p, c, rot, (0.1, 0.2), (4,), -0.1, 0.1)
    with pytest.raises(ValueError, match=r"radii\[0\] in multi_scale_cylinder_query: expected a value > 0"):
        G.multi_scale_cylinder_query(p, c, rot, (0.0, 0.2), (4, 4), -0.1, 0.1)
    with pytest.raises(ValueError, match=r"expected hmin < hmax"):
        G.multi_scale_cylinder_query(p, c, rot, (0.1,), (4,), 0.2, 0.1)
    with pytest.raises(ValueError, match=r"k in knn: expected an int >= 1, got 0"):
        G.knn(c, p, 0)
    with pytest.raises(ValueError, match=r"queries in knn: expected shape \(M, 3\)"):
        G.knn(np.zeros(3, np.float32), p, 2)
    # shape checks are static: they raise under jit too
    with pytest.raises(ValueError, match=r"rotations in cylinder_query"):
        jax.jit(lambda a, b, r: G.cylinder_query(a, b, r, 0.1, -0.1, 0.1, 4))(p, c, rot[:, :2])


# ------------------------------------------------------------------ per-backend forms


@pytest.mark.parametrize("s", [2, 3, 4, 6])
def test_backend_specific_reductions_agree(s):
    # The ops pick a reduction form per backend (lax.platform_dependent); the CPU
    # test run only takes the CPU branch, so check every form against each other.
    rng = np.random.default_rng(20 + s)
    w = 7
    hits = tuple(jnp.asarray(rng.uniform(size=(5, 32 * w)) < p) for p in np.linspace(0.05, 0.9, s))
    d2 = jnp.asarray(rng.uniform(0, 1, (5, 32 * w)).astype(np.float32))
    single = [np.asarray(G._pack(h, w)) for h in hits]
    bits = np.asarray(hits).reshape(s, 5, w, 32)
    expect = (bits.astype(np.uint64) << np.arange(32, dtype=np.uint64)).sum(-1)
    np.testing.assert_array_equal(np.array(single, np.uint64), expect)
    forms = [G._pack_variadic(hits, w), G._pack_many(hits, w)]
    if s <= 4:
        forms.append(G._pack_interleaved(hits, w))
    for form in forms:
        np.testing.assert_array_equal(np.array([np.asarray(x) for x in form], np.uint64), expect)
    ref_min = np.where(bits, np.asarray(d2).reshape(5, w, 32)[None], np.inf).min(-1)
    for form in (G._block_mins_bits(hits, d2, w), G._block_mins_float(hits, d2, w), G._block_mins(hits, d2, w)):
        np.testing.assert_array_equal(np.array([np.asarray(x) for x in form]), ref_min)


# ------------------------------------------------------------------ CPU pruned search
# On the CPU, knn and order="nearest" ball queries over large enough clouds take a
# pruned route (Morton-sorted blocks, box bounds, capped candidates, brute-force
# fallback for the queries where a capacity overflows). It must give the brute-force
# form's results (the GPU branch) bit for bit, ties included.


@functools.lru_cache(maxsize=None)
def _brute_knn_fn(k):
    def f(q, p, mask):
        coords, valid, w = G._pad_points(p, mask, k)
        sq, idx = G._knn_brute(q, coords, valid, w, k)
        real = sq < jnp.inf
        return jnp.where(real, sq, jnp.inf), jnp.where(real, idx, p.shape[0])

    return jax.jit(f)


@functools.lru_cache(maxsize=None)
def _brute_ball_fn(k):
    def f(p, c, r, mask):
        coords, valid, w = G._pad_points(p, mask, k)
        return G._finish(*G._ball_nearest_brute(coords, valid, w, c, r * r, k), k)

    return jax.jit(f)


@functools.lru_cache(maxsize=None)
def _pruned_exact_fn(k):
    blocks, survivors, near = G._knn_params(k)

    def f(q, p, mask):
        coords, valid, w = G._pad_points(p, mask, k)
        assert G._pruning_pays(w)
        return G._knn_pruned(q, coords, valid, w, k, p.shape[0], blocks, survivors, near)[2]

    return jax.jit(f)


def _all(n):
    return np.ones(n, bool)


def _assert_same(a, b):
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("k", [1, 16, 32])
def test_knn_cpu_pruned_equals_brute_and_numpy(k):
    rng = np.random.default_rng(100 + k)
    pts, q = cloud(rng, 4200, 48)
    q[:4] = pts[:4]  # queries on cloud points (distance 0)
    q[4] += 0.5  # far outside the cloud
    mask = rng.uniform(size=4200) < 0.6
    res = knn(q, pts, k, mask=mask)
    _assert_same(res, _brute_knn_fn(k)(q, pts, mask))
    sq, idx = ref_knn(q, pts, k, mask=mask)
    np.testing.assert_array_equal(np.asarray(res.indices), idx)
    np.testing.assert_allclose(np.asarray(res.sq_dists), sq, rtol=_RTOL_SQ, atol=0)
    if k == 16:
        assert np.asarray(_pruned_exact_fn(k)(q, pts, mask)).mean() > 0.9  # the pruned pass did most


def test_knn_cpu_pruned_ties_across_blocks():
    # a shuffled grid with every point twice: exact ties in distance and duplicates,
    # spread over many Morton blocks
    rng = np.random.default_rng(101)
    g = np.stack(np.meshgrid(*[np.arange(-6, 7)] * 3, indexing="ij"), -1).reshape(-1, 3) / 64.0
    pts = np.concatenate([g, g])[rng.permutation(2 * len(g))[:4200]].astype(np.float32)
    q = (np.concatenate([rng.integers(-6, 7, (38, 3)), rng.integers(-12, 13, (10, 3)) / 2]) / 64.0).astype(np.float32)
    for k in (16, 32):  # both on the pruned route (L = 32 and 64 blocks)
        res = knn(q, pts, k, mask=_all(len(pts)))
        _assert_same(res, _brute_knn_fn(k)(q, pts, _all(len(pts))))
        sq, idx = ref_knn(q, pts, k)
        np.testing.assert_array_equal(np.asarray(res.indices), idx)
        np.testing.assert_array_equal(np.asarray(res.sq_dists), sq)


def test_knn_cpu_pruned_fallback_and_few_valid():
    rng = np.random.default_rng(102)
    # a tight cluster of 2000 points plus a sparse spread (4200 in all): near the
    # cluster far more than L blocks lie within theta, so the fallback answers
    pts = np.concatenate([rng.normal(0, 1e-5, (2000, 3)), rng.uniform(-1, 1, (2200, 3))]).astype(np.float32)
    q = np.concatenate([pts[:24], pts[rng.choice(4200, 24)]]).astype(np.float32)
    everything = _all(4200)
    assert not np.asarray(_pruned_exact_fn(16)(q, pts, everything))[:24].all()  # the fallback ran
    res = knn(q, pts, 16, mask=everything)
    _assert_same(res, _brute_knn_fn(16)(q, pts, everything))
    np.testing.assert_array_equal(np.asarray(res.indices), ref_knn(q, pts, 16)[1])
    # fewer valid points than k on the pruned route: +inf and index N past them
    mask = np.zeros(4200, bool)
    mask[[3, 2100, 4100]] = True
    res = knn(q, pts, 16, mask=mask)
    _assert_same(res, _brute_knn_fn(16)(q, pts, mask))
    assert np.all(np.isinf(np.asarray(res.sq_dists)[:, 3:])) and np.all(np.asarray(res.indices)[:, 3:] == 4200)
    none = knn(q, pts, 16, mask=np.zeros(4200, bool))
    assert np.all(np.isinf(np.asarray(none.sq_dists))) and np.all(np.asarray(none.indices) == 4200)


def test_knn_cpu_forced_fallback(monkeypatch):
    # capacities of 2 blocks / 32 survivors: nearly every query overflows and is
    # answered by the fallback chunks (more than one chunk per cloud)
    monkeypatch.setattr(G, "_knn_params", lambda k: (2, 32, 3))
    rng = np.random.default_rng(103)
    pts, q = cloud(rng, 3100, 70)
    mask = rng.uniform(size=3100) < 0.8
    res = jax.jit(lambda q, p, m: G.knn(q, p, 8, mask=m))(q, pts, mask)
    _assert_same(res, _brute_knn_fn(8)(q, pts, mask))


def test_knn_cpu_pruned_vmap_grad_and_nonfinite():
    rng = np.random.default_rng(104)
    clouds = [cloud(rng, 4200, 48) for _ in range(3)]
    pts = np.stack([c[0] for c in clouds])
    q = np.stack([c[1] for c in clouds])
    pts[1, :2000] = rng.normal(0, 1e-5, (2000, 3))  # cloud 1 needs the fallback, the others hardly
    q[1, :5] = pts[1, :5]
    mask = np.ones((3, 4200), bool)
    batched = jax.jit(jax.vmap(lambda q, p, m: G.knn(q, p, 16, mask=m)))(q, pts, mask)
    for i in range(3):
        one = knn(q[i], pts[i], 16, mask=mask[i])
        _assert_same([x[i] for x in batched], one)
        _assert_same(one, _brute_knn_fn(16)(q[i], pts[i], mask[i]))
    # gradient of the distances: d/dq sum |q - p_j|^2 over the chosen j
    f = jax.jit(jax.grad(lambda qq: jnp.sum(G.knn(qq, pts[0], 16, mask=mask[0]).sq_dists)))
    idx = np.asarray(knn(q[0], pts[0], 16, mask=mask[0]).indices)
    np.testing.assert_allclose(np.asarray(f(q[0])), 2 * (16 * q[0] - pts[0][idx].sum(1)), rtol=1e-4, atol=1e-5)
    # non-finite points under jit count as masked
    bad = pts[0].copy()
    bad[::7, 1] = np.nan
    bad[3::7, 2] = np.inf
    res = knn(q[0], bad, 16, mask=mask[0])
    keep = np.all(np.isfinite(bad), axis=1)
    np.testing.assert_array_equal(np.asarray(res.indices), ref_knn(q[0], np.where(keep[:, None], bad, 0), 16, mask=keep)[1])
    assert np.all(np.isfinite(np.asarray(res.sq_dists)))


@pytest.mark.parametrize("k,r", [(1, 0.03), (16, 0.02), (64, 0.05)])
def test_ball_nearest_cpu_pruned_equals_brute_and_numpy(k, r):
    rng = np.random.default_rng(110 + k)
    pts, ctr = cloud(rng, 5000, 40)
    ctr[0] += 0.5  # no hit
    ctr[1] = 0.115  # near a corner of the cloud: a few hits
    mask = rng.uniform(size=5000) < 0.7
    res = ball(pts, ctr, r, k, mask=mask, order="nearest")
    _assert_same(res, _brute_ball_fn(k)(pts, ctr, np.float32(r), mask))
    assert_grouped(res, ref_ball(pts, ctr, r, k, mask=mask, order="nearest"))
    if k == 64:
        assert np.any(np.asarray(res.hits) > k) and np.any((np.asarray(res.hits) < k) & (np.asarray(res.hits) > 0))


def test_ball_nearest_cpu_pruned_ties_and_fallback(monkeypatch):
    rng = np.random.default_rng(111)
    g = np.stack(np.meshgrid(*[np.arange(-8, 9)] * 3, indexing="ij"), -1).reshape(-1, 3) / 64.0
    pts = g[rng.permutation(len(g))].astype(np.float32)[:5000]  # 4913 points, equal distances galore
    ctr = (rng.integers(-8, 9, (40, 3)) / 64.0).astype(np.float32)
    everything = _all(len(pts))
    for k in (64,):
        res = ball(pts, ctr, 3.5 / 64, k, mask=everything, order="nearest")
        _assert_same(res, _brute_ball_fn(k)(pts, ctr, np.float32(3.5 / 64), everything))
        assert_grouped(res, ref_ball(pts, ctr, 3.5 / 64, k, order="nearest"))
    # capacities of 2 blocks: every centre overflows, the fallback answers
    monkeypatch.setattr(G, "_ball_params", lambda k: (2, 96))
    res = jax.jit(lambda p, c, m: G.ball_query(p, c, 3.5 / 64, 64, mask=m, order="nearest"))(pts, ctr, everything)
    _assert_same(res, _brute_ball_fn(64)(pts, ctr, np.float32(3.5 / 64), everything))


@settings(max_examples=30, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([1e-3, 1.0, 1e3]))
def test_box_bound_never_exceeds_a_distance(seed, scale):
    # the pruning is exact only if a box's bound is <= the distance computed for each
    # of its points, rounding included
    rng = np.random.default_rng(seed)
    pts = (rng.normal(size=(64 * 32, 3)) * scale).astype(np.float32)
    q = (rng.normal(size=(50, 3)) * scale * rng.uniform(0, 2, (50, 1))).astype(np.float32)
    bound, d, orig = _bound_and_dists(pts, q)
    w = d.shape[1]
    q5 = np.asarray(_sorted_first_x(pts))
    assert np.all(bound[:, :w, None] <= d)
    # the sort is a permutation of the cloud
    np.testing.assert_array_equal(np.sort(orig.ravel()), np.arange(64 * 32))
    # queries on box faces: equality cases
    bound, d, _ = _bound_and_dists(pts, np.repeat(q5[:, None], 3, axis=1))
    assert np.all(bound[:, :w, None] <= d)


@jax.jit
def _bound_and_dists_jit(pts, q):
    coords, valid, w = G._pad_points(pts, None, 1)
    c = G._sort_cloud(coords, valid, w)
    blk = jnp.broadcast_to(jnp.arange(w), (q.shape[0], w))
    return G._box_bound(c, q), G._block_sq_dist(c, blk, q)[0].reshape(q.shape[0], w, 32), c.orig[:w]


def _bound_and_dists(pts, q):
    return tuple(np.asarray(x) for x in _bound_and_dists_jit(jnp.asarray(pts), jnp.asarray(q)))


@jax.jit
def _sorted_first_x(pts):
    coords, valid, w = G._pad_points(pts, None, 1)
    c = G._sort_cloud(coords, valid, w)
    return jnp.concatenate([c.lo[0][:25], c.hi[0][:25]])
