"""jaxgrasp.kernels.heatmap (HGGD heatmap + grid encoding) against plain numpy loops."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxgrasp.kernels import heatmap as hm
from jaxgrasp.kernels.anchors import shift_anchors, uniform_anchors

_ATOL = 1e-6  # heatmap values (float32 exp of the same squared distances)
_GRID_ATOL = 1e-5  # per-cell means (float32 sums of a few values)
_ROUNDTRIP_ATOL = 1e-5  # decode(encode(x)) for angle (rad), width, depth
_SUBPIXEL_ATOL = 1e-3  # px, log-parabola refinement of an exact Gaussian


# ----------------------------------------------------------------------------
# numpy references (loops, float64)
# ----------------------------------------------------------------------------


def np_heatmap(c, widths, shape, mask=None, sigma_scale=0.0, min_sigma=3.5, radius=10, round_centers=True):
    h, w = shape
    out = np.zeros(shape, np.float64)
    for g in range(len(c)):
        if mask is not None and not mask[g]:
            continue
        u, v = float(c[g, 0]), float(c[g, 1])
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        sigma = min_sigma if sigma_scale == 0 else max(min_sigma, sigma_scale * float(widths[g]))
        if not np.isfinite(sigma):
            continue
        pu, pv = math.floor(u + 0.5), math.floor(v + 0.5)
        if not (0 <= pu < w and 0 <= pv < h):
            continue
        if round_centers:
            u, v = pu, pv
        for i in range(max(0, pv - radius), min(h, pv + radius + 1)):
            for j in range(max(0, pu - radius), min(w, pu + radius + 1)):
                out[i, j] = max(out[i, j], math.exp(-((j - u) ** 2 + (i - v) ** 2) / (2 * sigma * sigma)))
    return out


def hggd_draw_gaussian(centers_int, shape, radius=10):
    """HGGD's draw_umich_gaussian (integer centres, fixed kernel), rewritten for (H, W) arrays."""
    d = 2 * radius + 1
    sigma = d / 6
    y, x = np.ogrid[-radius : radius + 1, -radius : radius + 1]
    ker = np.exp(-(x * x + y * y) / (2 * sigma * sigma))
    ker[ker < np.finfo(ker.dtype).eps * ker.max()] = 0
    out = np.zeros(shape)
    h, w = shape
    for u, v in centers_int:
        left, right = min(u, radius), min(w - u, radius + 1)
        top, bottom = min(v, radius), min(h - v, radius + 1)
        sl = out[v - top : v + bottom, u - left : u + right]
        np.maximum(sl, ker[radius - top : radius + bottom, radius - left : radius + right], out=sl)
    return out


def np_decode_heatmap(x, k, threshold, window):
    h, w = x.shape
    r = window // 2
    x = np.where(np.isnan(x), -np.inf, x)
    pad = np.full((h + 2 * r, w + 2 * r), -np.inf)
    pad[r : r + h, r : r + w] = x
    pooled = np.full(x.shape, -np.inf)
    for di in range(window):
        for dj in range(window):
            pooled = np.maximum(pooled, pad[di : di + h, dj : dj + w])
    cand = np.where((x >= pooled) & (x > threshold), x, -np.inf).ravel()
    order = np.argsort(-cand, kind="stable")[:k]
    valid = cand[order] > -np.inf
    uv = np.stack([order % w, order // w], -1).astype(np.float64)
    return uv * valid[:, None], np.where(valid, cand[order], 0.0), valid


def np_decode_cells(x, k, threshold, cell):
    h, w = x.shape
    best, where = [], []
    for ci in range(h // cell):
        for cj in range(w // cell):
            blk = x[ci * cell : (ci + 1) * cell, cj * cell : (cj + 1) * cell]
            j = int(np.argmax(blk))
            best.append(blk.ravel()[j])
            where.append((cj * cell + j % cell, ci * cell + j // cell))
    best = np.where(np.asarray(best) > threshold, best, -np.inf)
    order = np.argsort(-best, kind="stable")[:k]
    valid = best[order] > -np.inf
    return np.asarray(where, np.float64)[order] * valid[:, None], np.where(valid, best[order], 0.0), valid


def np_grid(c, angles, widths, depths, shape, cell, anchors, width_norm, depth_norm, mask=None, depth_mask=None):
    h, w = shape
    hc, wc, k = h // cell, w // cell, len(anchors)
    n = np.zeros((hc, wc, k))
    so, sw, sd, nd = (np.zeros((hc, wc, k)) for _ in range(4))
    for g in range(len(c)):
        if mask is not None and not mask[g]:
            continue
        u, v, th, wd, dp = float(c[g, 0]), float(c[g, 1]), float(angles[g]), float(widths[g]), float(depths[g])
        if not all(np.isfinite([u, v, th, wd])) or wd <= 0:
            continue
        ci, cj = math.floor((v + 0.5) / cell), math.floor((u + 0.5) / cell)
        if not (0 <= ci < hc and 0 <= cj < wc):
            continue
        res = [(th - a + np.pi / 2) % np.pi - np.pi / 2 for a in anchors]
        a = int(np.argmin(np.abs(res)))
        n[ci, cj, a] += 1
        so[ci, cj, a] += res[a] / (np.pi / k)
        sw[ci, cj, a] += math.log(wd / width_norm)
        if (depth_mask is None or depth_mask[g]) and np.isfinite(dp):
            nd[ci, cj, a] += 1
            sd[ci, cj, a] += min(max(dp / depth_norm, -0.5), 0.5)
    div = lambda s, m: np.where(m > 0, s / np.maximum(m, 1), 0.0)  # noqa: E731
    return dict(
        occupancy=2 / (1 + np.exp(-n)) - 1,
        count=n,
        angle_offset=div(so, n),
        width=div(sw, n),
        depth=div(sd, nd),
        depth_count=nd,
        cell_width=div(sw.sum(2), n.sum(2)),
        cell_depth=div(sd.sum(2), nd.sum(2)),
        mask=n.sum(2) > 0,
    )


def np_greedy_nms(c, min_distance, mask=None):
    keep = np.zeros(len(c), bool)
    kept = []
    for g in range(len(c)):
        if mask is not None and not mask[g]:
            continue
        p = np.floor(c[g].astype(np.float64) + 0.5)
        if all(np.hypot(*(p - q)) >= min_distance for q in kept):
            keep[g] = True
            kept.append(p)
    return keep


def random_centers(rng, g, shape, margin=15.0):
    h, w = shape
    return rng.uniform([-margin, -margin], [w - 1 + margin, h - 1 + margin], (g, 2)).astype(np.float32)


def separated_centers(rng, shape, spacing):
    """Centres on a jittered lattice, at least ~spacing - 2 px apart, away from the border."""
    h, w = shape
    us = np.arange(spacing, w - spacing, spacing)
    vs = np.arange(spacing, h - spacing, spacing)
    uu, vv = np.meshgrid(us, vs)
    c = np.stack([uu.ravel(), vv.ravel()], -1).astype(np.float64)
    return (c + rng.uniform(-1.0, 1.0, c.shape)).astype(np.float32)


# ----------------------------------------------------------------------------
# gaussian_heatmap
# ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "g,shape,kw",
    [
        (0, (36, 64), {}),
        (1, (36, 64), {}),
        (40, (36, 64), {}),
        (300, (90, 160), {}),
        (60, (45, 80), {"round_centers": False}),
        (60, (45, 80), {"sigma_scale": 0.1, "min_sigma": 1.0, "radius": 6}),
        (60, (45, 80), {"sigma_scale": 0.05, "min_sigma": 0.7, "radius": 4, "round_centers": False}),
        (25, (20, 33), {"radius": 0}),
    ],
)
def test_heatmap_matches_numpy(g, shape, kw):
    rng = np.random.default_rng(g + shape[0])
    c = random_centers(rng, g, shape)
    widths = rng.uniform(5, 80, g).astype(np.float32)
    mask = rng.random(g) < 0.8
    out = np.asarray(hm.gaussian_heatmap(c, widths, shape, mask, **kw))
    assert out.shape == shape and out.dtype == np.float32
    np.testing.assert_allclose(out, np_heatmap(c, widths, shape, mask, **kw), atol=_ATOL, rtol=0)


def test_heatmap_defaults_are_hggd_draw_gaussian():
    rng = np.random.default_rng(3)
    shape = (90, 160)
    ci = np.stack([rng.integers(0, 160, 200), rng.integers(0, 90, 200)], -1)
    out = np.asarray(hm.gaussian_heatmap(ci.astype(np.float32), None, shape))
    np.testing.assert_allclose(out, hggd_draw_gaussian(ci, shape), atol=_ATOL, rtol=0)
    assert hm.HGGD_SIGMA == 3.5


def test_heatmap_peak_one_max_merge_and_permutation():
    rng = np.random.default_rng(4)
    shape = (60, 100)
    c = random_centers(rng, 50, shape, margin=0.0)
    full = np.asarray(hm.gaussian_heatmap(c, None, shape))
    pix = np.floor(c + 0.5).astype(int)
    np.testing.assert_array_equal(full[pix[:, 1], pix[:, 0]], 1.0)
    a = np.asarray(hm.gaussian_heatmap(c[:20], None, shape))
    b = np.asarray(hm.gaussian_heatmap(c[20:], None, shape))
    np.testing.assert_array_equal(full, np.maximum(a, b))
    perm = rng.permutation(50)
    np.testing.assert_array_equal(full, np.asarray(hm.gaussian_heatmap(c[perm], None, shape)))
    assert 0.0 <= full.min() and full.max() == 1.0


def test_heatmap_masks_empty_and_nonfinite():
    shape = (30, 40)
    c = np.array([[10.0, 10.0], [np.nan, 3.0], [20.0, np.inf], [-3.0, 5.0], [39.4, 29.4]], np.float32)
    out = np.asarray(hm.gaussian_heatmap(c, None, shape))
    np.testing.assert_allclose(out, np_heatmap(c, None, shape), atol=_ATOL)
    assert np.isfinite(out).all() and out[10, 10] == 1.0 and out[29, 39] == 1.0
    assert out[5, 0] < 1.0  # the centre at u = -3 is outside: ignored
    none = np.zeros(5, bool)
    assert not np.asarray(hm.gaussian_heatmap(c, None, shape, none)).any()
    assert not np.asarray(hm.gaussian_heatmap(np.zeros((0, 2), np.float32), None, shape)).any()
    w = np.array([np.nan, 10, 10, 10, 10], np.float32)  # NaN width -> that grasp is ignored
    out = np.asarray(hm.gaussian_heatmap(c, w, shape, sigma_scale=0.2, min_sigma=1.0))
    assert out[10, 10] == 0.0 and np.isfinite(out).all()


def test_heatmap_jit_vmap_and_no_recompile():
    rng = np.random.default_rng(5)
    shape = (36, 64)
    cs = random_centers(rng, 4 * 30, shape).reshape(4, 30, 2)
    ws = rng.uniform(5, 60, (4, 30)).astype(np.float32)
    f = lambda c, w: hm.gaussian_heatmap(c, w, shape, sigma_scale=0.1, min_sigma=1.0, radius=7)  # noqa: E731
    eager = np.stack([np.asarray(f(c, w)) for c, w in zip(cs, ws)])
    np.testing.assert_array_equal(np.asarray(jax.jit(f)(cs[0], ws[0])), eager[0])
    np.testing.assert_allclose(np.asarray(jax.vmap(f)(cs, ws)), eager, atol=_ATOL)
    impl = hm._heatmap_impl
    if hasattr(impl, "_cache_size"):
        f(cs[1], ws[1])
        n = impl._cache_size()
        f(cs[2] + 1.0, ws[2])
        assert impl._cache_size() == n


def test_heatmap_gradient_finite():
    c = np.array([[10.3, 12.6], [30.2, 8.9]], np.float32)
    w = np.array([20.0, 30.0], np.float32)

    def loss(c, w):
        out = hm.gaussian_heatmap(c, w, (24, 40), sigma_scale=0.1, min_sigma=1.0, radius=8, round_centers=False)
        return jnp.sum(out**2)

    gc, gw = jax.grad(loss, argnums=(0, 1))(c, w)
    assert np.isfinite(np.asarray(gc)).all() and np.isfinite(np.asarray(gw)).all()
    assert np.abs(np.asarray(gc)).sum() > 0


def test_heatmap_bad_input():
    c = np.zeros((3, 2), np.float32)
    with pytest.raises(ValueError, match=r"\(G, 2\)"):
        hm.gaussian_heatmap(np.zeros((3, 3), np.float32), None, (10, 10))
    with pytest.raises(ValueError, match=r"\(G, 2\)"):
        hm.gaussian_heatmap(np.zeros((2,), np.float32), None, (10, 10))
    with pytest.raises(TypeError, match="floating"):
        hm.gaussian_heatmap(np.zeros((3, 2), np.int32), None, (10, 10))
    for bad in [(10,), (10, 0), (10.0, 5), [3, -1], "ab", (2, 3, 4)]:
        with pytest.raises(ValueError, match=r"\(H, W\)"):
            hm.gaussian_heatmap(c, None, bad)
    with pytest.raises(ValueError, match="widths.*required"):
        hm.gaussian_heatmap(c, None, (10, 10), sigma_scale=0.1)
    with pytest.raises(ValueError, match=r"widths.*\(3,\)"):
        hm.gaussian_heatmap(c, np.ones(4, np.float32), (10, 10), sigma_scale=0.1)
    with pytest.raises(ValueError, match=r"mask.*\(3,\)"):
        hm.gaussian_heatmap(c, None, (10, 10), np.ones(2, bool))
    with pytest.raises(TypeError, match="bool"):
        hm.gaussian_heatmap(c, None, (10, 10), np.ones(3, np.int32))
    with pytest.raises(ValueError, match="radius"):
        hm.gaussian_heatmap(c, None, (10, 10), radius=-1)
    with pytest.raises(ValueError, match="min_sigma"):
        hm.gaussian_heatmap(c, None, (10, 10), min_sigma=0.0)
    with pytest.raises(ValueError, match=r"\(G, 2\)"):  # static checks raise under jit too
        jax.jit(lambda x: hm.gaussian_heatmap(x, None, (10, 10)))(np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError, match="divisor"):
        jax.jit(lambda x: hm.grid_attributes(x, x[:, 0], x[:, 0], x[:, 0], (12, 16)))(c)


def test_greedy_center_nms_matches_hggd_loop():
    rng = np.random.default_rng(6)
    for g in [0, 1, 50, 400]:
        c = random_centers(rng, g, (90, 160), margin=0.0)
        mask = rng.random(g) < 0.9
        keep = np.asarray(hm.greedy_center_nms(c, 8.0, mask))
        np.testing.assert_array_equal(keep, np_greedy_nms(c, 8.0, mask))
    c = np.array([[0.0, 0.0], [3.0, 4.0], [np.nan, 0.0]], np.float32)
    np.testing.assert_array_equal(np.asarray(hm.greedy_center_nms(c, 5.0)), [True, True, False])  # 5 >= 5: kept
    np.testing.assert_array_equal(np.asarray(hm.greedy_center_nms(c, 5.01)), [True, False, False])
    np.testing.assert_array_equal(np.asarray(hm.greedy_center_nms(c, 0.0)), [True, True, False])


# ----------------------------------------------------------------------------
# decode_heatmap
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("window,k,thr", [(3, 20, 0.5), (5, 50, 0.2), (1, 10, 0.99), (7, 400, 0.0)])
def test_decode_heatmap_matches_numpy(window, k, thr):
    rng = np.random.default_rng(window * 100 + k)
    x = rng.random((40, 70)).astype(np.float32)
    x[3, 4] = np.nan
    p = hm.decode_heatmap(x, k, thr, window=window)
    uv, score, valid = np_decode_heatmap(x.astype(np.float64), k, thr, window)
    np.testing.assert_array_equal(np.asarray(p.valid), valid)
    np.testing.assert_array_equal(np.asarray(p.uv), uv)
    np.testing.assert_allclose(np.asarray(p.score), score, atol=0)
    assert int(p.count) == valid.sum()
    assert valid.sum() < k or k < 400  # the 400 case has fewer peaks than k


@pytest.mark.parametrize("shape,cell,k,thr", [((40, 64), 8, 10, 0.5), ((40, 80), 5, 56, 0.0), ((40, 64), 8, 40, 0.97)])
def test_decode_heatmap_cells_matches_numpy(shape, cell, k, thr):
    rng = np.random.default_rng(cell + k)
    x = rng.random(shape).astype(np.float32)
    p = hm.decode_heatmap(x, k, thr, cell=cell)
    uv, score, valid = np_decode_cells(x.astype(np.float64), k, thr, cell)
    np.testing.assert_array_equal(np.asarray(p.valid), valid)
    np.testing.assert_array_equal(np.asarray(p.uv), uv)
    np.testing.assert_allclose(np.asarray(p.score), score, atol=0)


def _match(decoded, truth):
    d = np.linalg.norm(decoded[:, None, :] - truth[None, :, :], axis=-1)
    return d.min(axis=1), d.argmin(axis=1)


def test_decode_inverts_encode():
    rng = np.random.default_rng(7)
    shape = (360, 640)
    c = separated_centers(rng, shape, 30)
    # cell mode: keep each centre pixel >= 3 px inside its 8 x 8 cell, so a
    # neighbour cell's maximum (the Gaussian's tail, <= exp(-9 / 24.5) = 0.69)
    # stays below the 0.8 threshold
    c_cell = (np.floor(c / 8) * 8 + 3.5 + rng.uniform(-0.45, 0.45, c.shape)).astype(np.float32)
    for kw, cc, thr in [({}, c, 0.5), ({"cell": 8}, c_cell, 0.8)]:
        g = len(cc)
        for round_centers, refine, tol in [(True, False, 0.5), (False, True, _SUBPIXEL_ATOL)]:
            heat = hm.gaussian_heatmap(cc, None, shape, round_centers=round_centers)
            p = hm.decode_heatmap(heat, g + 5, thr, refine=refine, **kw)
            assert int(p.count) == g and not np.asarray(p.valid)[g:].any()
            uv = np.asarray(p.uv)[:g]
            dist, j = _match(uv, cc.astype(np.float64))
            assert np.sort(j).tolist() == list(range(g))
            assert np.abs(uv - cc[j]).max() <= tol
            if round_centers:
                np.testing.assert_array_equal(np.asarray(p.score)[:g], 1.0)


def test_decode_heatmap_jit_vmap_empty_and_bad_input():
    rng = np.random.default_rng(8)
    xs = rng.random((3, 24, 32)).astype(np.float32)
    f = lambda x: hm.decode_heatmap(x, 12, 0.3, refine=True)  # noqa: E731
    loop = [f(x) for x in xs]
    batched = jax.vmap(f)(xs)
    jitted = jax.jit(f)(xs[0])
    for name in ("uv", "score", "valid", "count"):
        np.testing.assert_allclose(np.asarray(getattr(batched, name)), np.stack([np.asarray(getattr(r, name)) for r in loop]), atol=1e-6)
        np.testing.assert_allclose(np.asarray(getattr(jitted, name)), np.asarray(getattr(loop[0], name)), atol=1e-6)
    p = hm.decode_heatmap(np.zeros((24, 32), np.float32), 5)
    assert int(p.count) == 0 and not np.asarray(p.valid).any() and not np.asarray(p.uv).any()
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        hm.decode_heatmap(np.zeros((2, 24, 32), np.float32), 5)
    with pytest.raises(ValueError, match="k in"):
        hm.decode_heatmap(np.zeros((4, 4), np.float32), 17)
    with pytest.raises(ValueError, match="odd"):
        hm.decode_heatmap(np.zeros((4, 4), np.float32), 2, window=4)
    with pytest.raises(ValueError, match="divisor"):
        hm.decode_heatmap(np.zeros((20, 30), np.float32), 2, cell=8)
    with pytest.raises(TypeError, match="floating"):
        hm.decode_heatmap(np.zeros((4, 4), np.int32), 2)


# ----------------------------------------------------------------------------
# grid_attributes / decode_grid
# ----------------------------------------------------------------------------


def _random_grasps(rng, g, shape):
    c = random_centers(rng, g, shape, margin=6.0)
    angles = rng.uniform(-2 * np.pi, 2 * np.pi, g).astype(np.float32)
    widths = rng.uniform(5.0, 120.0, g).astype(np.float32)
    depths = rng.uniform(-0.03, 0.03, g).astype(np.float32)
    return c, angles, widths, depths


def _assert_grid(out, ref):
    for name, r in ref.items():
        a = np.asarray(getattr(out, name))
        if a.dtype == bool or np.issubdtype(a.dtype, np.integer):
            np.testing.assert_array_equal(a, r, err_msg=name)
        else:
            np.testing.assert_allclose(a, r, atol=_GRID_ATOL, rtol=0, err_msg=name)


@pytest.mark.parametrize(
    "g,shape,cell,anchors",
    [
        (0, (40, 64), 8, None),
        (1, (40, 64), 8, None),
        (200, (40, 64), 8, None),
        (2000, (360, 640), 8, None),
        (300, (36, 60), 4, np.array([-1.2, -0.3, 0.1, 0.5, 1.4], np.float32)),
        (300, (30, 45), 15, np.array([0.2], np.float32)),
    ],
)
def test_grid_attributes_matches_numpy(g, shape, cell, anchors):
    rng = np.random.default_rng(g + cell)
    c, angles, widths, depths = _random_grasps(rng, g, shape)
    mask = rng.random(g) < 0.85
    dmask = rng.random(g) < 0.8
    widths[: g // 10] *= -1  # non-positive widths are ignored
    depths[g // 10 : g // 5] = np.nan  # a NaN depth only leaves the depth mean
    anc = uniform_anchors(6) if anchors is None else anchors
    out = hm.grid_attributes(c, angles, widths, depths, shape, cell, anchors=anchors, width_norm=50.0, depth_norm=0.04, mask=mask, depth_mask=dmask)
    ref = np_grid(c, angles, widths, depths, shape, cell, anc.astype(np.float64), 50.0, 0.04, mask, dmask)
    assert out.occupancy.shape == (shape[0] // cell, shape[1] // cell, len(anc))
    _assert_grid(out, ref)
    assert all(np.isfinite(np.asarray(x)).all() for x in out)


def test_grid_theta_encoding_is_hggd_divmod():
    """Uniform anchors: our (anchor, offset) equals get_anchor_map's divmod encoding."""
    rng = np.random.default_rng(9)
    k = 6
    theta = rng.uniform(-np.pi / 2, np.pi / 2, 500)
    step = np.pi / k
    pos, delta = np.divmod(theta + np.pi / 2, step)
    hggd_offset = delta / step - 0.5
    c = np.tile(np.array([[3.0, 3.0]], np.float32), (1, 1))
    for th, p, off in zip(theta[:60], pos[:60], hggd_offset[:60]):
        out = hm.grid_attributes(c, np.array([th], np.float32), np.array([50.0], np.float32), np.zeros(1, np.float32), (8, 8))
        assert int(np.argmax(np.asarray(out.count)[0, 0])) == int(p)
        np.testing.assert_allclose(float(np.asarray(out.angle_offset)[0, 0, int(p)]), off, atol=1e-5)
    # occupancy is 2 sigmoid(n) - 1 of the per-anchor count
    cs = np.full((5, 2), 3.0, np.float32)
    out = hm.grid_attributes(cs, np.full(5, 0.1, np.float32), np.full(5, 50.0, np.float32), np.zeros(5, np.float32), (8, 8))
    np.testing.assert_allclose(float(np.asarray(out.occupancy).max()), 2 / (1 + math.exp(-5)) - 1, atol=1e-6)
    assert int(np.asarray(out.count).sum()) == 5 and bool(np.asarray(out.mask)[0, 0])


@pytest.mark.parametrize("anchors", [None, "shifted"])
def test_decode_grid_roundtrip(anchors):
    rng = np.random.default_rng(10)
    shape, cell = (360, 640), 8
    hc, wc = shape[0] // cell, shape[1] // cell
    cells = rng.choice(np.arange(2 * wc, hc * wc), 500, replace=False)  # rows 0-1 stay empty
    ci, cj = cells // wc, cells % wc
    c = np.stack([cj * cell + rng.uniform(-0.5, 7.49, 500), ci * cell + rng.uniform(-0.5, 7.49, 500)], -1).astype(np.float32)
    theta = rng.uniform(-np.pi / 2, np.pi / 2 - 1e-4, 500).astype(np.float32)
    widths = rng.uniform(10, 120, 500).astype(np.float32)
    depths = rng.uniform(-0.0199, 0.0199, 500).astype(np.float32)
    anc = None
    if anchors == "shifted":
        anc = shift_anchors(uniform_anchors(6), rng.normal(0.0, 0.6, 2000).astype(np.float32)).anchors
    attrs = hm.grid_attributes(c, theta, widths, depths, shape, cell, anchors=anc)
    assert int(np.asarray(attrs.mask).sum()) == 500
    out = hm.decode_grid(attrs, c, anchors=anc, cell=cell)
    assert np.asarray(out.valid).all()
    np.testing.assert_array_equal(np.asarray(out.uv)[:, 0], c)
    dtheta = (np.asarray(out.angle)[:, 0] - theta + np.pi / 2) % np.pi - np.pi / 2
    assert np.abs(dtheta).max() < _ROUNDTRIP_ATOL
    np.testing.assert_allclose(np.asarray(out.width)[:, 0], widths, rtol=_ROUNDTRIP_ATOL)
    np.testing.assert_allclose(np.asarray(out.depth)[:, 0], depths, atol=_ROUNDTRIP_ATOL)
    # the decoded angle lies in [-pi/2, pi/2); angles from any period come back modulo pi
    a = np.asarray(out.angle)
    assert (a >= -np.pi / 2).all() and (a < np.pi / 2).all()
    out2 = hm.decode_grid(hm.grid_attributes(c, theta + np.float32(np.pi), widths, depths, shape, cell, anchors=anc), c, anchors=anc)
    d2 = (np.asarray(out2.angle)[:, 0] - theta + np.pi / 2) % np.pi - np.pi / 2
    assert np.abs(d2).max() < 1e-4
    # an empty cell decodes to invalid; several rotations come best first
    empty = np.array([[3.0, 3.0], [cell + 3.0, cell + 3.0]], np.float32)
    out3 = hm.decode_grid(attrs, np.concatenate([c[:3], empty]), anchors=anc, num_rotations=3)
    v3 = np.asarray(out3.valid)
    assert v3[:3, 0].all() and not v3[:3, 1:].any()  # one grasp per cell -> one occupied anchor
    assert not v3[3:].any()
    assert (np.diff(np.asarray(out3.score), axis=1) <= 0).all()


def test_decode_grid_masks_and_outside():
    shape = (16, 16)
    c = np.array([[3.0, 3.0], [12.0, 3.0]], np.float32)
    attrs = hm.grid_attributes(c, np.array([0.3, -0.4], np.float32), np.array([20.0, 40.0], np.float32), np.array([0.01, -0.01], np.float32), shape)
    q = np.array([[3.0, 3.0], [12.0, 3.0], [-5.0, 3.0], [np.nan, 2.0], [3.0, 12.0], [12.0, 3.0]], np.float32)
    out = hm.decode_grid(attrs, q, np.array([True, True, True, True, True, False]))
    np.testing.assert_array_equal(np.asarray(out.valid)[:, 0], [True, True, False, False, False, False])
    assert np.isfinite(np.asarray(out.angle)).all() and not np.asarray(out.width)[2:].any()


def test_grid_jit_vmap_no_recompile_and_empty():
    rng = np.random.default_rng(11)
    shape = (40, 64)
    data = [_random_grasps(rng, 50, shape) for _ in range(3)]
    cs, an, ws, ds = (np.stack(x) for x in zip(*data))
    f = lambda c, a, w, d: hm.grid_attributes(c, a, w, d, shape)  # noqa: E731
    loop = [f(*x) for x in data]
    batched = jax.vmap(f)(cs, an, ws, ds)
    jitted = jax.jit(f)(*data[0])
    for name in hm.GridAttributes._fields:
        ref = np.stack([np.asarray(getattr(r, name)) for r in loop])
        np.testing.assert_allclose(np.asarray(getattr(batched, name)), ref, atol=_GRID_ATOL, err_msg=name)
        np.testing.assert_allclose(np.asarray(getattr(jitted, name)), ref[0], atol=_GRID_ATOL, err_msg=name)
    impl = hm._grid_impl
    if hasattr(impl, "_cache_size"):
        f(*data[1])
        n = impl._cache_size()
        f(*data[2])
        assert impl._cache_size() == n
    empty = hm.grid_attributes(np.zeros((0, 2), np.float32), *(np.zeros(0, np.float32),) * 3, shape)
    assert not np.asarray(empty.mask).any() and not np.asarray(empty.occupancy).any()
    allmasked = hm.grid_attributes(*data[0], shape, mask=np.zeros(50, bool))
    assert not np.asarray(allmasked.count).any()


def test_grid_bad_input():
    c = np.zeros((3, 2), np.float32)
    v = np.zeros(3, np.float32)
    with pytest.raises(ValueError, match="divisor"):
        hm.grid_attributes(c, v, v, v, (36, 60), 8)
    with pytest.raises(ValueError, match=r"\(G, 2\)"):
        hm.grid_attributes(np.zeros((3, 3), np.float32), v, v, v, (16, 16))
    with pytest.raises(ValueError, match=r"angles.*\(3,\)"):
        hm.grid_attributes(c, np.zeros(4, np.float32), v, v, (16, 16))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        hm.grid_attributes(c, v, v, v, (16,))
    with pytest.raises(ValueError, match="num_anchors"):
        hm.grid_attributes(c, v, v, v, (16, 16), num_anchors=4, anchors=np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="width_norm"):
        hm.grid_attributes(c, v, v, v, (16, 16), width_norm=0.0)
    with pytest.raises(TypeError, match="floating"):
        hm.grid_attributes(c, v.astype(np.int32), v, v, (16, 16))
    attrs = hm.grid_attributes(c, v, v + 1, v, (16, 16))
    with pytest.raises(ValueError, match="anchors"):
        hm.decode_grid(attrs, c, anchors=np.zeros(5, np.float32))
    with pytest.raises(ValueError, match="num_rotations"):
        hm.decode_grid(attrs, c, num_rotations=7)
    with pytest.raises(ValueError, match=r"\(Hc, Wc, k_a\)"):
        hm.decode_grid(attrs._replace(occupancy=np.zeros((2, 2), np.float32)), c)
    with pytest.raises(ValueError, match="as occupancy"):
        hm.decode_grid(attrs._replace(width=np.zeros((3, 2, 6), np.float32)), c)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(
    st.integers(min_value=0, max_value=40),
    st.sampled_from([1, 3]),
    st.sampled_from([4, 8]),
    st.integers(min_value=0, max_value=2**31 - 1),
)
def test_grid_property_counts_and_translation(g, k, cell, seed):
    """Counts sum to the in-image valid grasps; shifting by whole cells shifts the maps."""
    rng = np.random.default_rng(seed)
    shape = (8 * 4, 8 * 6)
    c, a, w, d = _random_grasps(rng, 40, shape)  # fixed capacity 40, g valid: one compile per (k, cell)
    m = np.arange(40) < g
    out = hm.grid_attributes(c, a, w, d, shape, cell, num_anchors=k, mask=m)
    pix = np.floor(c.astype(np.float64) + 0.5)
    inside = m & (pix[:, 0] >= 0) & (pix[:, 0] < shape[1]) & (pix[:, 1] >= 0) & (pix[:, 1] < shape[0])
    assert int(np.asarray(out.count).sum()) == int(inside.sum())
    shifted = hm.grid_attributes(c + np.float32(cell), a, w, d, (shape[0] + cell, shape[1] + cell), cell, num_anchors=k, mask=m)
    np.testing.assert_array_equal(np.asarray(shifted.count)[1:, 1:], np.asarray(out.count))
    np.testing.assert_allclose(np.asarray(shifted.width)[1:, 1:], np.asarray(out.width), atol=_GRID_ATOL)
