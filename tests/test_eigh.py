"""jaxgrasp.kernels.eigh.eigh3 against numpy float64 LAPACK (and jnp.linalg.eigh)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxgrasp.kernels.eigh import eigh3

METHODS = ("closed", "jacobi")
# jitted once per method (eager op-by-op dispatch is slow to compile per shape)
E = {m: jax.jit(lambda a, m=m: eigh3(a, method=m)) for m in METHODS}

# float32 accuracy, relative to ||A||_2 = max |eigenvalue| (measured: <= 5e-7).
_EIG_TOL = 2e-6  # |w - w_ref| / ||A||
_RES_TOL = 3e-6  # ||A v - w v|| / ||A||
_ORTH_TOL = 2e-6  # max |V^T V - I|
_DET_TOL = 2e-6  # |det V - 1|
_GRAD_RTOL = 2e-3
# jit vs eager / vmap vs loop: XLA fuses (and contracts to FMA) differently, so
# eigenvectors agree to their float32 conditioning, not bitwise.
_SAME_ATOL = 2e-5  # float32 JVP vs float64 analytic derivative, relative to its norm


# --------------------------------------------------------------------------
# inputs and reference


def rand_rot(rng, n):
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[:, :, 0] *= np.sign(np.linalg.det(q))[:, None]
    return q


def from_eigs(rng, lam):
    q = rand_rot(rng, len(lam))
    return np.einsum("nij,nj,nkj->nik", q, lam, q)


def families(rng, n):
    """Named (n, 3, 3) float64 symmetric matrices covering the hard cases."""
    x = rng.normal(size=(n, 3, 3))
    s = rng.normal(size=(n, 3, 3))
    one, u = np.ones(n), rng.uniform(-3, 3, n)
    pts = rng.normal(size=(n, 16, 3)) * np.array([1e-2, 2e-2, 1e-4])  # plane patch, metres
    pts -= pts.mean(1, keepdims=True)
    fam = {
        "spd": x @ x.transpose(0, 2, 1),
        "indefinite": s + s.transpose(0, 2, 1),
        "double_low": from_eigs(rng, np.stack([one, one, 1 + np.abs(u)], 1)),
        "double_high": from_eigs(rng, np.stack([-np.abs(u), one, one], 1)),
        "near_double": from_eigs(rng, np.stack([one, one + 1e-5 * rng.normal(size=n), u], 1)),
        "triple": from_eigs(rng, np.stack([u, u, u], 1)),
        "near_triple": from_eigs(rng, 1 + 1e-4 * rng.normal(size=(n, 3))),
        "rank1": from_eigs(rng, np.stack([0 * one, 0 * one, rng.uniform(0.1, 3, n)], 1)),
        "rank2": from_eigs(rng, np.stack([0 * one, rng.uniform(0.1, 3, n), rng.uniform(0.1, 3, n)], 1)),
        "diagonal": np.einsum("ni,ij->nij", rng.normal(size=(n, 3)), np.eye(3)),
        "zero": np.zeros((n, 3, 3)),
        "covariance_m2": np.einsum("nki,nkj->nij", pts, pts) / 16 + 1e-8 * np.eye(3),
        "scaled_1e-8_1e4": (x @ x.transpose(0, 2, 1)) * 10.0 ** rng.uniform(-8, 4, n)[:, None, None],
    }
    return fam


def check_decomposition(a64, w, v):
    """Asserts the accuracy contract against float64 LAPACK on the float32-rounded input."""
    w, v = np.asarray(w, np.float64), np.asarray(v, np.float64)
    ref = np.linalg.eigvalsh(a64)
    norm = np.abs(ref).max(-1)
    norm = np.where(norm > 0, norm, 1.0)
    assert np.all(np.isfinite(w)) and np.all(np.isfinite(v))
    assert np.all(np.diff(w, axis=-1) >= 0), "eigenvalues not ascending"
    err = np.abs(w - ref).max(-1) / norm
    assert err.max() <= _EIG_TOL, err.max()
    res = np.linalg.norm(a64 @ v - v * w[..., None, :], axis=-2).max(-1) / norm
    assert res.max() <= _RES_TOL, res.max()
    orth = np.abs(np.swapaxes(v, -1, -2) @ v - np.eye(3)).max()
    assert orth <= _ORTH_TOL, orth
    det = np.abs(np.linalg.det(v) - 1).max()
    assert det <= _DET_TOL, det


# --------------------------------------------------------------------------
# accuracy


@pytest.mark.parametrize("method", METHODS)
def test_accuracy_on_all_families(method):
    rng = np.random.default_rng(0)
    f = jax.jit(lambda a: E[method](a))
    for name, a in families(rng, 3000).items():
        a32 = a.astype(np.float32)
        w, v = f(a32)
        try:
            check_decomposition(a32.astype(np.float64), w, v)
        except AssertionError as e:
            raise AssertionError(f"{method} {name}: {e}") from e


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("shape", [(), (7,), (2, 3, 5)])
def test_leading_dims_and_matches_jnp_linalg_eigh(method, shape):
    rng = np.random.default_rng(sum(shape) + 1)
    x = rng.normal(size=shape + (3, 3))
    a = (x @ np.swapaxes(x, -1, -2)).astype(np.float32)
    w, v = E[method](a)
    assert w.shape == shape + (3,) and v.shape == shape + (3, 3)
    assert w.dtype == jnp.float32 and v.dtype == jnp.float32
    check_decomposition(a.astype(np.float64), w, v)
    wj, vj = jnp.linalg.eigh(a)
    np.testing.assert_allclose(np.asarray(w), np.asarray(wj), atol=_EIG_TOL * np.abs(np.asarray(wj)).max())
    # eigenvectors equal up to sign (random matrices: well separated)
    dots = np.abs(np.sum(np.asarray(v) * np.asarray(vj), axis=-2))
    np.testing.assert_allclose(dots, 1.0, atol=1e-3)


def test_empty_batch():
    w, v = eigh3(np.zeros((0, 3, 3), np.float32))
    assert w.shape == (0, 3) and v.shape == (0, 3, 3)
    w, v = jax.jit(eigh3)(np.zeros((2, 0, 3, 3), np.float32))
    assert w.shape == (2, 0, 3) and v.shape == (2, 0, 3, 3)


def test_exact_degenerate_cases():
    for method in METHODS:
        # zero matrix and multiples of the identity: eigenvalues to rounding, V orthonormal
        for c in (0.0, 1.0, -3e-5, 2e4):
            w, v = E[method](np.float32(c) * np.eye(3, dtype=np.float32))
            np.testing.assert_allclose(np.asarray(w), np.full(3, c), rtol=_EIG_TOL)
            np.testing.assert_allclose(np.asarray(v).T @ np.asarray(v), np.eye(3), atol=_ORTH_TOL)
        # rank one x x^T: eigenvalues (0, 0, |x|^2), top vector +-x/|x|
        x = np.array([1.0, -2.0, 0.5])
        w, v = E[method](np.outer(x, x).astype(np.float32))
        np.testing.assert_allclose(np.asarray(w), [0, 0, x @ x], atol=_EIG_TOL * (x @ x))
        np.testing.assert_allclose(abs(np.asarray(v)[:, 2] @ x) / np.linalg.norm(x), 1.0, atol=1e-6)


@pytest.mark.parametrize("method", METHODS)
def test_symmetrises_the_input(method):
    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 3, 3)).astype(np.float32)
    sym = 0.5 * (a + np.swapaxes(a, -1, -2))
    w, v = E[method](a)
    ws, vs = E[method](sym)
    np.testing.assert_allclose(np.asarray(w), np.asarray(ws), atol=1e-6)
    np.testing.assert_allclose(np.asarray(v), np.asarray(vs), atol=1e-6)
    check_decomposition(sym.astype(np.float64), w, v)


def test_methods_agree_and_more_newton_steps_do_not_hurt():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(500, 3, 3))
    a = (x + np.swapaxes(x, -1, -2)).astype(np.float32)
    wc, _ = E["closed"](a)
    wj, _ = E["jacobi"](a)
    np.testing.assert_allclose(np.asarray(wc), np.asarray(wj), atol=1e-5)
    check_decomposition(a.astype(np.float64), *jax.jit(lambda m: eigh3(m, method="closed", iterations=3))(a))


def test_low_precision_dtypes_round_trip():
    a = np.diag([1.0, 2.0, 3.0]).astype(np.float16)
    w, v = eigh3(a)
    assert w.dtype == jnp.float16 and v.dtype == jnp.float16
    np.testing.assert_allclose(np.asarray(w, np.float32), [1, 2, 3])


def test_nan_under_jit_stays_in_its_matrix():
    a = np.stack([np.eye(3), np.full((3, 3), np.nan), np.diag([1.0, 2, 3])]).astype(np.float32)
    w, v = jax.jit(eigh3)(a)
    w, v = np.asarray(w), np.asarray(v)
    np.testing.assert_allclose(w[0], 1)
    np.testing.assert_allclose(w[2], [1, 2, 3], atol=1e-6)
    assert np.all(np.isfinite(v[[0, 2]]))


# --------------------------------------------------------------------------
# jit / vmap / recompiles


@pytest.mark.parametrize("method", METHODS)
def test_jit_equals_eager_and_vmap_equals_loop(method):
    rng = np.random.default_rng(5)
    x = rng.normal(size=(4, 6, 3, 3))
    a = (x @ np.swapaxes(x, -1, -2)).astype(np.float32)
    eager = eigh3(a, method=method)
    jitted = jax.jit(lambda m: eigh3(m, method=method))(a)
    for e, j in zip(eager, jitted):
        np.testing.assert_allclose(np.asarray(e), np.asarray(j), atol=_SAME_ATOL)
    vm = jax.vmap(lambda m: eigh3(m, method=method))(a)
    one = jax.jit(lambda m: eigh3(m, method=method))
    for i in range(a.shape[0]):
        wi, vi = one(a[i])
        np.testing.assert_allclose(np.asarray(vm[0][i]), np.asarray(wi), atol=_SAME_ATOL)
        np.testing.assert_allclose(np.asarray(vm[1][i]), np.asarray(vi), atol=_SAME_ATOL)


def test_no_recompile_on_second_call():
    traces = []

    def f(a):
        traces.append(1)
        return eigh3(a)

    jf = jax.jit(f)
    rng = np.random.default_rng(6)
    for _ in range(3):
        jax.block_until_ready(jf(rng.normal(size=(10, 3, 3)).astype(np.float32)))
    assert len(traces) == 1
    if hasattr(jf, "_cache_size"):
        assert jf._cache_size() == 1


# --------------------------------------------------------------------------
# gradients


def np_eig_jvp(a, da):
    """float64 analytic derivative of eigh (numpy), with numpy's eigenvectors."""
    w, v = np.linalg.eigh(a)
    da = 0.5 * (da + np.swapaxes(da, -1, -2))
    p = np.swapaxes(v, -1, -2) @ da @ v
    gap = w[..., None, :] - w[..., :, None]
    off = ~np.eye(3, dtype=bool)
    f = np.divide(1.0, gap, out=np.zeros_like(gap), where=off & (gap != 0))
    return w, v, np.diagonal(p, axis1=-2, axis2=-1), v @ (f * p)


@pytest.mark.parametrize("method", METHODS)
def test_jvp_matches_analytic_and_finite_differences(method):
    rng = np.random.default_rng(7)
    x = rng.normal(size=(200, 3, 3))
    a = x + np.swapaxes(x, -1, -2)
    w_ref = np.linalg.eigvalsh(a)
    keep = np.min(np.diff(w_ref, axis=-1), axis=-1) > 0.1  # away from degeneracy
    a = a[keep].astype(np.float32).astype(np.float64)
    da = rng.normal(size=a.shape)
    da = da + np.swapaxes(da, -1, -2)  # numpy's eigh reads one triangle: perturb symmetrically
    jvp = jax.jit(lambda m, t: jax.jvp(lambda x: eigh3(x, method=method), (m,), (t,)))
    (w, v), (dw, dv) = jvp(a.astype(np.float32), da.astype(np.float32))
    _, v_np, dw_np, dv_np = np_eig_jvp(a, da)
    sign = np.sign(np.sum(np.asarray(v) * v_np, axis=-2))[..., None, :]  # align column signs
    np.testing.assert_allclose(np.asarray(dw), dw_np, atol=_GRAD_RTOL * np.abs(dw_np).max())
    np.testing.assert_allclose(np.asarray(dv) * sign, dv_np, atol=_GRAD_RTOL * np.abs(dv_np).max())
    # the analytic formula itself against central differences of float64 LAPACK
    h = 1e-6
    wp, vp = np.linalg.eigh(a + h * da)
    wm, vm = np.linalg.eigh(a - h * da)
    sp = np.sign(np.sum(vp * v_np, axis=-2))[..., None, :]
    sm = np.sign(np.sum(vm * v_np, axis=-2))[..., None, :]
    np.testing.assert_allclose((wp - wm) / (2 * h), dw_np, atol=1e-5)
    np.testing.assert_allclose((vp * sp - vm * sm) / (2 * h), dv_np, atol=1e-4)


@pytest.mark.parametrize("method", METHODS)
def test_grad_matches_jnp_linalg_eigh(method):
    rng = np.random.default_rng(8)
    x = rng.normal(size=(64, 3, 3)).astype(np.float32)
    b = rng.normal(size=(64, 3, 3)).astype(np.float32)
    c = rng.normal(size=(64, 3)).astype(np.float32)

    def loss(fn):
        def f(m):
            w, v = fn(m)
            # sign-invariant in v: sum_j v_j^T B v_j, plus a linear term in w
            return jnp.sum(c * w) + jnp.sum(jnp.einsum("nij,nik,njk->nk", b, v, v))

        return f

    g = jax.jit(jax.grad(loss(lambda m: eigh3(m, method=method))))(x)
    g_ref = jax.jit(jax.grad(loss(jnp.linalg.eigh)))(x)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), atol=_GRAD_RTOL * np.abs(np.asarray(g_ref)).max())


@pytest.mark.parametrize("method", METHODS)
def test_gradients_finite_at_degenerate_matrices(method):
    rng = np.random.default_rng(9)
    mats = np.stack(
        [
            np.zeros((3, 3)),
            np.eye(3),
            np.outer([1.0, 2, 3], [1.0, 2, 3]),
            np.diag([1.0, 1, 2]),
            np.diag([5e-6, 1e-3, 1e-3]),  # plane-like covariance: l2 == l3
        ]
    ).astype(np.float32)
    wts = rng.normal(size=(5, 3, 3)).astype(np.float32)
    for fn in (lambda m: jnp.sum(eigh3(m, method=method)[0] ** 2), lambda m: jnp.sum(wts * eigh3(m, method=method)[1])):
        g = jax.jit(jax.grad(fn))(mats)
        assert np.all(np.isfinite(np.asarray(g)))
    # the smallest eigenvector of a plane-like covariance (l2 == l3) has a finite,
    # correct derivative: compare with central differences of the sign-fixed vector
    a = mats[4].astype(np.float64)
    da = rng.normal(size=(3, 3))
    da = da + da.T
    _, dv = jax.jit(lambda m, t: jax.jvp(lambda x: eigh3(x, method=method)[1][:, 0], (m,), (t,)))(
        mats[4], da.astype(np.float32)
    )
    _, v_np, _, dv_np = np_eig_jvp(a, da)
    v0 = np.asarray(jax.jit(lambda m: eigh3(m, method=method))(mats[4])[1][:, 0])
    s = np.sign(v0 @ v_np[:, 0])
    np.testing.assert_allclose(np.asarray(dv) * s, dv_np[:, 0], rtol=1e-3, atol=1e-3 * np.abs(dv_np[:, 0]).max())


# --------------------------------------------------------------------------
# properties


@st.composite
def sym_matrices(draw):
    # eigenvalues from a small pool so repeats (degeneracy) are common
    pool = draw(st.lists(st.floats(-1.0, 1.0, allow_nan=False, width=32), min_size=1, max_size=3))
    lam = np.array([draw(st.sampled_from(pool)) for _ in range(3)], np.float64)
    scale = 10.0 ** draw(st.integers(-8, 4))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    a = from_eigs(rng, (lam * scale)[None])[0]
    return a, rand_rot(rng, 1)[0]


@settings(max_examples=60, deadline=None, derandomize=True)
@given(sym_matrices(), st.sampled_from(METHODS))
def test_property_rotation_invariance_and_reconstruction(case, method):
    a, q = case
    a32 = a.astype(np.float32)
    b32 = (q @ a32.astype(np.float64) @ q.T).astype(np.float32)
    w, v = (np.asarray(x, np.float64) for x in E[method](np.stack([a32, b32])))
    norm = max(np.abs(np.linalg.eigvalsh(a)).max(), 1e-30)
    # eig(Q A Q^T) = eig(A)
    np.testing.assert_allclose(w[1], w[0], atol=3 * _EIG_TOL * norm)
    # V diag(w) V^T reconstructs A
    for i, m in enumerate((a32, b32)):
        rec = v[i] @ np.diag(w[i]) @ v[i].T
        np.testing.assert_allclose(rec, m.astype(np.float64), atol=3 * _RES_TOL * norm)
    check_decomposition(np.stack([a32, b32]).astype(np.float64), w, v)


# --------------------------------------------------------------------------
# bad input


def test_bad_input():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        eigh3(np.zeros((4, 3, 2), np.float32))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        eigh3(np.zeros((3,), np.float32))
    with pytest.raises(TypeError, match="floating"):
        eigh3(np.zeros((2, 3, 3), np.int32))
    with pytest.raises(ValueError, match="finite"):
        eigh3(np.full((2, 3, 3), np.inf, np.float32))
    with pytest.raises(ValueError, match="method"):
        eigh3(np.eye(3, dtype=np.float32), method="qr")
    with pytest.raises(ValueError, match="iterations"):
        eigh3(np.eye(3, dtype=np.float32), iterations=0)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        jax.jit(eigh3)(jnp.zeros((2, 2)))
