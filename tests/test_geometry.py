"""jaxgrasp.kernels.geometry (MSGeoGrasp eq. 4-10) against a numpy float64 reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxgrasp.kernels.geometry import local_geometry, masked_covariance, multi_scale_geometry

RADII = (0.0125, 0.025, 0.0375, 0.05)  # MSGeoGrasp scales, metres
KS = (16, 24, 24, 32)
EPS = 1e-8

_COV_ATOL = 1e-9  # m^2; float32 covariance of points within ~5 cm
_NORMAL_ATOL = 1e-4  # unit normal components, neighbourhoods with a clear gap l2 - l1
_CURV_ATOL = 1e-5
_DENS_RTOL = 1e-5
_SAME_ATOL = 1e-6  # jit vs eager, vmap vs loop, reordered sums

lg = jax.jit(lambda p, m, r: local_geometry(p, m, r, EPS))
ms = jax.jit(lambda p, m: multi_scale_geometry(p, m, RADII, EPS))


# --------------------------------------------------------------------------
# numpy float64 reference (plain loops over neighbourhoods)


def np_local_geometry(p, mask, radius, eps=EPS):
    """Returns (normal, curvature, density, count) for one neighbourhood."""
    q = np.asarray(p, np.float64)[np.asarray(mask)]
    n = len(q)
    if n < 2:
        return np.array([-1.0, 0, 0]), 0.0, 0.0, n
    mean = q.sum(0) / n  # eq. 4
    d = q - mean  # eq. 5
    cov = d.T @ d / n + eps * np.eye(3)  # eq. 6 (1/N_k)
    w, v = np.linalg.eigh(cov)  # eq. 7, ascending
    normal = v[:, 0]
    for c in normal:  # sign rule: first non-zero of (x, y, z) negative
        if c != 0:
            normal = -normal if c > 0 else normal
            break
    curvature = max(w[0], 0) / w.sum() if w.sum() > 0 else 0.0  # eq. 8
    density = np.log(1 + w.sum() / radius**2)  # eq. 9
    return normal, curvature, density, n


def np_batch(points, masks, radius):
    lead = points.shape[:-2]
    flat_p = points.reshape(-1, *points.shape[-2:])
    flat_m = masks.reshape(-1, masks.shape[-1])
    out = [np_local_geometry(p, m, radius) for p, m in zip(flat_p, flat_m)]
    nrm = np.array([o[0] for o in out]).reshape(lead + (3,))
    cur = np.array([o[1] for o in out]).reshape(lead)
    den = np.array([o[2] for o in out]).reshape(lead)
    cnt = np.array([o[3] for o in out]).reshape(lead)
    return nrm, cur, den, cnt


def patches(rng, n, k, radius, noise=0.05, min_valid=3, pad="first"):
    """Noisy tilted surface patches in the view-aligned frame (x = approach),
    with a random number of valid points and padding as cylinder_query does."""
    yz = rng.uniform(-radius, radius, size=(n, k, 2))
    tilt = rng.normal(scale=0.4, size=(n, 1, 2))
    x = np.sum(yz * tilt, -1, keepdims=True) + rng.normal(scale=noise * radius, size=(n, k, 1))
    p = np.concatenate([x, yz], -1)
    count = rng.integers(min_valid, k + 1, size=n)
    mask = np.arange(k)[None, :] < count[:, None]
    if pad == "first":
        p = np.where(mask[..., None], p, p[:, :1])
    elif pad == "garbage":
        p = np.where(mask[..., None], p, rng.uniform(-1e3, 1e3, size=p.shape))
    return p.astype(np.float32), mask


def normals_close(a, b, atol):
    """Equal up to the sign rule's tie zone: compare n n^T (sign-free) and, where
    |n_x| is clearly non-zero, the signed vectors too."""
    np.testing.assert_allclose(a[..., :, None] * a[..., None, :], b[..., :, None] * b[..., None, :], atol=2 * atol)
    clear = np.abs(b[..., 0]) > 1e-3
    np.testing.assert_allclose(a[clear], b[clear], atol=atol)


def gap_ok(points, masks, rel=0.05):
    """Neighbourhoods whose normal is well defined ((l2 - l1) > rel * l3)."""
    ok = []
    for p, m in zip(points, masks):
        q = p[m].astype(np.float64)
        w = np.linalg.eigvalsh(np.cov(q.T, bias=True)) if len(q) >= 2 else np.zeros(3)
        ok.append(w[1] - w[0] > rel * max(w[2], 1e-30))
    return np.array(ok)


# --------------------------------------------------------------------------
# against the reference


def test_masked_covariance_matches_numpy():
    rng = np.random.default_rng(0)
    for k in (1, 5, 32):
        p, m = patches(rng, 200, k, 0.05, min_valid=0, pad="garbage")
        cov = np.asarray(jax.jit(masked_covariance)(p, m, EPS), np.float64)
        for i in range(len(p)):
            q = p[i][m[i]].astype(np.float64)
            ref = EPS * np.eye(3)
            if len(q):
                d = q - q.mean(0)
                ref = ref + d.T @ d / len(q)  # 1/N_k, as eq. 6
            np.testing.assert_allclose(cov[i], ref, atol=_COV_ATOL)


@pytest.mark.parametrize("k,radius", list(zip(KS, RADII)) + [(3, 0.01), (64, 0.05)])
def test_local_geometry_matches_numpy(k, radius):
    rng = np.random.default_rng(k)
    p, m = patches(rng, 300, k, radius, min_valid=0)
    g = lg(p, m, radius)
    nrm, cur, den, cnt = np_batch(p, m, radius)
    np.testing.assert_array_equal(np.asarray(g.count), cnt)
    np.testing.assert_allclose(np.asarray(g.curvature), cur, atol=_CURV_ATOL)
    np.testing.assert_allclose(np.asarray(g.density), den, rtol=_DENS_RTOL, atol=1e-7)
    ok = gap_ok(p, m)
    assert ok.sum() >= 30  # (counts 0-2 have no defined normal)
    normals_close(np.asarray(g.normal)[ok], nrm[ok], _NORMAL_ATOL)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(g.normal), axis=-1), 1.0, atol=1e-6)
    assert np.all(np.asarray(g.normal)[..., 0] <= 0)
    feats = np.asarray(g.features)
    np.testing.assert_array_equal(feats[..., :3], np.asarray(g.normal))
    np.testing.assert_array_equal(feats[..., 3], np.asarray(g.curvature))
    np.testing.assert_array_equal(feats[..., 4], np.asarray(g.density))


def test_multi_scale_geometry_is_the_mean_of_the_scales():
    rng = np.random.default_rng(1)
    n = 300  # same shapes as test_local_geometry_matches_numpy: compiled once
    pts, masks = [], []
    for k, r in zip(KS, RADII):
        p, m = patches(rng, n, k, r, min_valid=0)
        pts.append(p)
        masks.append(m)
    g = np.asarray(ms(pts, masks))
    assert g.shape == (n, 5)
    per = np.mean([np.asarray(lg(p, m, r).features) for p, m, r in zip(pts, masks, RADII)], axis=0)
    # against the numpy reference and the per-scale calls: curvature and density
    # everywhere; normals where every scale's normal is well defined (the stacked
    # and per-scale eigh3 calls round differently)
    refs = []
    ok = np.ones(n, bool)
    for p, m, r in zip(pts, masks, RADII):
        nrm, cur, den, _ = np_batch(p, m, r)
        refs.append(np.concatenate([nrm, cur[:, None], den[:, None]], -1))
        ok &= gap_ok(p, m) & (np.abs(nrm[:, 0]) > 1e-3)
    ref = np.mean(refs, axis=0)
    assert ok.sum() >= 30
    np.testing.assert_allclose(g[:, 3:], ref[:, 3:], atol=_CURV_ATOL)
    np.testing.assert_allclose(g[:, 3:], per[:, 3:], atol=_SAME_ATOL)
    np.testing.assert_allclose(g[ok], ref[ok], atol=_NORMAL_ATOL)
    np.testing.assert_allclose(g[ok], per[ok], atol=_NORMAL_ATOL)


# --------------------------------------------------------------------------
# analytic cases


def test_plane_gives_its_normal_zero_curvature_and_the_density_formula():
    rng = np.random.default_rng(2)
    for _ in range(5):
        nrm = rng.normal(size=3)
        nrm /= np.linalg.norm(nrm)
        b1 = np.cross(nrm, rng.normal(size=3))
        b1 /= np.linalg.norm(b1)
        b2 = np.cross(nrm, b1)
        uv = rng.uniform(-0.02, 0.02, size=(32, 2))
        off = rng.normal(scale=0.01, size=3)
        p = (off + uv[:, :1] * b1 + uv[:, 1:] * b2).astype(np.float32)
        m = np.ones(32, bool)
        g = lg(p, m, 0.025)
        expected = nrm if nrm[0] < 0 else -nrm
        np.testing.assert_allclose(np.asarray(g.normal), expected, atol=1e-4)
        # curvature: only eps and float32 rounding in l1
        w = np.linalg.eigvalsh(np.cov(p.astype(np.float64).T, bias=True) + EPS * np.eye(3))
        assert float(g.curvature) < 1e-4
        np.testing.assert_allclose(float(g.curvature), w[0] / w.sum(), atol=1e-5)
        np.testing.assert_allclose(float(g.density), np.log1p(w.sum() / 0.025**2), rtol=_DENS_RTOL)


def test_sphere_cap_gives_the_radial_normal():
    rng = np.random.default_rng(3)
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        radius, centre = 0.05, rng.normal(scale=0.02, size=3)
        # rings of a symmetric cap around the axis (exactly symmetric sampling)
        e1 = np.cross(axis, [0.3, -0.5, 0.8])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axis, e1)
        pts = [centre + radius * axis]
        for polar in (0.1, 0.2, 0.3):
            for az in np.arange(8) * np.pi / 4:
                d = np.cos(polar) * axis + np.sin(polar) * (np.cos(az) * e1 + np.sin(az) * e2)
                pts.append(centre + radius * d)
        p = np.array(pts, np.float32)
        g = lg(p, np.ones(len(p), bool), 0.05)
        expected = axis if axis[0] < 0 else -axis
        np.testing.assert_allclose(np.asarray(g.normal), expected, atol=1e-4)
        assert 0 < float(g.curvature) < 0.1


def test_degenerate_neighbourhoods_are_defined():
    rng = np.random.default_rng(4)
    k = 8
    p = rng.normal(scale=0.01, size=(6, k, 3)).astype(np.float32)
    m = np.zeros((6, k), bool)
    m[1, 3] = True  # one point
    m[2, :2] = True  # two points (a line)
    m[3, :] = True
    p[3] = [0.25, -0.5, 0.125]  # coincident points (exact mean, so sum(l) == 0 exactly)
    m[4, :] = True
    p[4] = np.linspace(0, 1, k)[:, None] * np.array([0.01, 0.02, -0.01], np.float32)  # collinear
    m[5, :] = True
    p[5, :, 0] = 0.0  # the plane x = 0: normal exactly -x
    p[5, 0] = np.nan  # masked below
    m[5, 0] = False
    for eps in (EPS, 0.0):
        g = jax.jit(lambda a, b: local_geometry(a, b, 0.02, eps))(p, m)
        f = np.asarray(g.features)
        assert np.all(np.isfinite(f))
        np.testing.assert_array_equal(np.asarray(g.count), [0, 1, 2, k, k, k - 1])
        for i in (0, 1):  # defaults
            np.testing.assert_array_equal(f[i], [-1, 0, 0, 0, 0])
        np.testing.assert_allclose(np.linalg.norm(f[:, :3], axis=-1), 1.0, atol=1e-6)
        assert np.all(f[:, 0] <= 0)
        line = p[4, -1] / np.linalg.norm(p[4, -1])
        assert abs(f[4, :3] @ line) < 1e-3  # perpendicular to the line
        line2 = (p[2, 1] - p[2, 0]) / np.linalg.norm(p[2, 1] - p[2, 0])
        assert abs(f[2, :3] @ line2) < 1e-3
        np.testing.assert_allclose(f[5, :3], [-1, 0, 0], atol=1e-6)
        if eps == 0.0:
            np.testing.assert_array_equal(f[3, 3:], [0, 0])  # sum(l) == 0: curvature 0, density 0
        else:
            np.testing.assert_allclose(f[3, 3], 1 / 3, rtol=1e-5)  # eps I only
    # sign tie rule when n_x == 0: first non-zero of (n_x, n_y, n_z) negative
    q = rng.uniform(-0.01, 0.01, size=(16, 3)).astype(np.float32)
    q[:, 1] = 0.0  # the plane y = 0: normal (0, -1, 0)
    np.testing.assert_allclose(np.asarray(lg(q, np.ones(16, bool), 0.02).normal), [0, -1, 0], atol=1e-6)


def test_empty_capacity_and_batch():
    g = lg(np.zeros((3, 0, 3), np.float32), np.zeros((3, 0), bool), 0.01)
    np.testing.assert_array_equal(np.asarray(g.features), np.tile([-1.0, 0, 0, 0, 0], (3, 1)))
    cov = masked_covariance(np.zeros((3, 0, 3), np.float32), np.zeros((3, 0), bool), 0.5)
    np.testing.assert_array_equal(np.asarray(cov), np.tile(0.5 * np.eye(3), (3, 1, 1)))
    g = lg(np.zeros((0, 5, 3), np.float32), np.zeros((0, 5), bool), 0.01)
    assert g.features.shape == (0, 5)


# --------------------------------------------------------------------------
# invariances


def test_padding_does_not_change_anything():
    rng = np.random.default_rng(5)
    p, m = patches(rng, 200, 24, 0.025, min_valid=0, pad="first")
    g0 = lg(p, m, 0.025)
    for fill in ("garbage", "zero", "nan"):
        q = p.copy()
        q[~m] = {"garbage": rng.uniform(-1e3, 1e3, size=q[~m].shape), "zero": 0.0, "nan": np.nan}[fill]
        g1 = lg(q, m, 0.025)
        for a, b in zip(g0, g1):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # more capacity (extra masked columns) changes nothing either
    q = np.concatenate([p, np.repeat(p[:, :1], 8, axis=1)], axis=1)
    mm = np.concatenate([m, np.zeros((len(m), 8), bool)], axis=1)
    for a, b in zip(g0, lg(q, mm, 0.025)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=_SAME_ATOL)


def test_permutation_and_rotation():
    rng = np.random.default_rng(6)
    p, m = patches(rng, 200, 32, 0.05, min_valid=4)
    g0 = lg(p, m, 0.05)
    perm = np.stack([rng.permutation(32) for _ in range(len(p))])
    gp = lg(np.take_along_axis(p, perm[..., None], 1), np.take_along_axis(m, perm, 1), 0.05)
    ok = gap_ok(p, m) & (np.abs(np.asarray(g0.normal)[:, 0]) > 1e-3)
    np.testing.assert_allclose(np.asarray(gp.normal)[ok], np.asarray(g0.normal)[ok], atol=_NORMAL_ATOL)
    np.testing.assert_allclose(np.asarray(gp.curvature), np.asarray(g0.curvature), atol=_CURV_ATOL)
    np.testing.assert_allclose(np.asarray(gp.density), np.asarray(g0.density), rtol=_DENS_RTOL)
    # rotation: normal rotates (up to the sign rule), curvature and density unchanged
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    gr = lg((p.astype(np.float64) @ q.T).astype(np.float32), m, 0.05)
    n_rot = np.asarray(g0.normal)[ok] @ q.T
    n_got = np.asarray(gr.normal)[ok]
    np.testing.assert_allclose(np.abs(np.sum(n_rot * n_got, -1)), 1.0, atol=1e-4)
    np.testing.assert_allclose(np.asarray(gr.curvature), np.asarray(g0.curvature), atol=_CURV_ATOL)
    np.testing.assert_allclose(np.asarray(gr.density), np.asarray(g0.density), rtol=_DENS_RTOL)


@st.composite
def neighbourhoods(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    k = draw(st.sampled_from(KS))
    radius = draw(st.sampled_from(RADII))
    rng = np.random.default_rng(seed)
    p, m = patches(rng, 1, k, radius, min_valid=draw(st.integers(0, 6)))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return p[0], m[0], radius, q, rng.permutation(k)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(neighbourhoods())
def test_property_rigid_motion_and_permutation(case):
    p, m, r, q, perm = case
    g0 = lg(p, m, r)
    # rotation of the neighbourhood rotates the normal (up to sign) and keeps c, d
    gr = lg((p.astype(np.float64) @ q.T).astype(np.float32), m, r)
    gp = lg(p[perm], m[perm], r)
    for g in (gr, gp):
        np.testing.assert_allclose(float(g.curvature), float(g0.curvature), atol=_CURV_ATOL)
        np.testing.assert_allclose(float(g.density), float(g0.density), rtol=_DENS_RTOL, atol=1e-7)
        assert np.all(np.isfinite(np.asarray(g.features)))
    if m.sum() >= 3 and gap_ok(p[None], m[None])[0]:
        n_rot = q @ np.asarray(g0.normal, np.float64)
        assert abs(abs(n_rot @ np.asarray(gr.normal)) - 1) < 1e-4
        assert abs(abs(np.asarray(g0.normal) @ np.asarray(gp.normal)) - 1) < 1e-4


# --------------------------------------------------------------------------
# jit / vmap / recompiles / gradients


def test_jit_equals_eager_and_vmap_equals_loop():
    rng = np.random.default_rng(7)
    p, m = patches(rng, 12, 16, 0.0125, min_valid=0)
    p, m = p.reshape(3, 4, 16, 3), m.reshape(3, 4, 16)
    eager = local_geometry(p, m, 0.0125, EPS)
    jitted = lg(p, m, 0.0125)
    for a, b in zip(eager, jitted):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=_SAME_ATOL)
    vm = jax.jit(jax.vmap(lambda a, b: local_geometry(a, b, 0.0125, EPS)))(p, m)
    for i in range(3):
        gi = lg(p[i], m[i], 0.0125)
        for a, b in zip(vm, gi):
            np.testing.assert_allclose(np.asarray(a)[i], np.asarray(b), atol=_SAME_ATOL)
    # per-seed radii as an array
    r = np.full((3, 4), 0.0125, np.float32)
    np.testing.assert_allclose(np.asarray(lg(p, m, r).features), np.asarray(jitted.features), atol=_SAME_ATOL)


def test_no_recompile_on_second_call():
    traces = []

    def f(p, m):
        traces.append(1)
        return multi_scale_geometry(p, m, RADII, EPS)

    jf = jax.jit(f)
    rng = np.random.default_rng(8)
    for _ in range(2):
        pts, masks = zip(*(patches(rng, 10, k, r) for k, r in zip(KS, RADII)))
        jax.block_until_ready(jf(list(pts), list(masks)))
    assert len(traces) == 1


def test_gradients_finite_and_match_finite_differences():
    rng = np.random.default_rng(9)
    p, m = patches(rng, 16, 24, 0.025, noise=0.1, min_valid=10)
    ok = gap_ok(p, m, rel=0.2)
    p, m = p[ok], m[ok]
    wts = rng.normal(size=(len(p), 5)).astype(np.float32)

    def loss(x):
        return jnp.sum(wts * local_geometry(x, m, 0.025, EPS).features)

    g = np.asarray(jax.jit(jax.grad(loss))(p))
    assert np.all(np.isfinite(g))
    assert np.all(g[~m] == 0)  # padding gets no gradient
    # central differences along random directions (float32: h = 1e-4 m on 2.5 cm patches)
    jl = jax.jit(loss)
    for _ in range(3):
        d = rng.normal(size=p.shape).astype(np.float32) * m[..., None]
        h = 1e-4
        fd = (float(jl(p + h * d)) - float(jl(p - h * d))) / (2 * h)
        np.testing.assert_allclose(np.sum(g * d), fd, rtol=2e-2, atol=1e-3 * np.sum(np.abs(g * d)))
    # finite at degenerate inputs: no valid point, one, coincident, collinear
    q = np.zeros((4, 8, 3), np.float32)
    mm = np.zeros((4, 8), bool)
    mm[1, 0] = True
    mm[2] = True
    mm[3] = True
    q[3] = np.linspace(0, 0.01, 8)[:, None]
    gd = jax.jit(jax.grad(lambda x: jnp.sum(local_geometry(x, mm, 0.02, EPS).features)))(q)
    assert np.all(np.isfinite(np.asarray(gd)))
    gm = jax.jit(jax.grad(lambda x: jnp.sum(multi_scale_geometry([x] * 4, [mm] * 4, RADII, EPS))))(q)
    assert np.all(np.isfinite(np.asarray(gm)))


# --------------------------------------------------------------------------
# bad input


def test_bad_input():
    p = np.zeros((4, 8, 3), np.float32)
    m = np.ones((4, 8), bool)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        local_geometry(np.zeros((4, 8, 2), np.float32), m, 0.01)
    with pytest.raises(ValueError, match=r"\(\.\.\., K, 3\)"):
        local_geometry(np.zeros((3,), np.float32), np.ones((), bool), 0.01)
    with pytest.raises(ValueError, match="mask"):
        local_geometry(p, np.ones((4, 7), bool), 0.01)
    with pytest.raises(TypeError, match="bool"):
        local_geometry(p, np.ones((4, 8), np.int32), 0.01)
    with pytest.raises(TypeError, match="floating"):
        local_geometry(p.astype(np.int32), m, 0.01)
    with pytest.raises(ValueError, match="radius"):
        local_geometry(p, m, 0.0)
    with pytest.raises(ValueError, match="eps"):
        masked_covariance(p, m, -1.0)
    bad = p.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        local_geometry(bad, m, 0.01)
    m2 = m.copy()
    m2[1, 2] = False
    assert np.all(np.isfinite(np.asarray(masked_covariance(bad, m2))))  # a masked NaN is fine
    with pytest.raises(ValueError, match="scales"):
        multi_scale_geometry([p, p], [m], (0.01, 0.02))
    with pytest.raises(ValueError, match="scales"):
        multi_scale_geometry([], [], [])
    with pytest.raises(ValueError, match="leading dims"):
        multi_scale_geometry([p, p[:2]], [m, m[:2]], (0.01, 0.02))
    with pytest.raises(ValueError, match="mask"):
        jax.jit(lambda a: local_geometry(a, np.ones((4, 7), bool), 0.01))(p)
