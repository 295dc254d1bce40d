"""jaxgrasp.kernels.anchors (HGGD anchor shifting) against a plain numpy Lloyd loop."""

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxgrasp.kernels.anchors import AnchorShift, shift_anchors, uniform_anchors

_ANCHOR_ATOL = 1e-4  # rad: float32 means of up to 2e4 angles vs float64 (a near-tie angle may flip)
_ERROR_RTOL = 1e-3  # relative, mean squared residual
_MONO_SLACK = 1e-7  # rad^2: float32 noise allowed in "error never increases"


def np_shift(anchors, angles, iterations=100, mask=None, tol=1e-6, period=None, momentum=0.0):
    """Reference: eq. 3-4 of HGGD as a Python loop, float64."""
    a = np.asarray(anchors, np.float64).copy()
    x = np.asarray(angles, np.float64)
    keep = np.isfinite(x) if mask is None else (np.asarray(mask) & np.isfinite(x))
    x = x[keep]

    def resid(a):
        r = x[:, None] - a[None, :]
        if period is not None:
            r = r - period * np.floor(r / period + 0.5)
        return r

    it, done, prev = 0, len(x) == 0, None
    while not done and it < iterations:
        r = resid(a)
        idx = np.argmin(np.abs(r), axis=1)
        new = a.copy()
        for j in range(len(a)):
            sel = idx == j
            if sel.any():
                new[j] = a[j] + (1 - momentum) * r[sel, j].mean()
        delta = np.abs(new - a).max()
        same = prev is not None and np.array_equal(idx, prev)
        done = delta <= tol if momentum > 0 else (same or delta <= tol)
        a, prev, it = new, idx, it + 1
    if period is not None:
        a = a - period * np.floor(a / period + 0.5)
    a = np.sort(a)
    r = resid(a)
    idx = np.argmin(np.abs(r), axis=1)
    counts = np.bincount(idx, minlength=len(a))
    err = float(np.mean(r[np.arange(len(x)), idx] ** 2)) if len(x) else 0.0
    return a, err, it, done, counts


def random_angles(rng, n):
    """A skewed mixture on [-pi/2, pi/2], like grasp gamma / beta labels."""
    x = np.concatenate([rng.normal(0.0, 0.35, n - n // 3), rng.uniform(-np.pi / 2, np.pi / 2, n // 3)])
    return np.clip(x, -np.pi / 2, np.pi / 2).astype(np.float32)


@pytest.mark.parametrize("n,k", [(1, 7), (50, 3), (1000, 7), (20000, 7), (3000, 1), (500, 12)])
def test_matches_numpy(n, k):
    rng = np.random.default_rng(n + k)
    x = random_angles(rng, n)
    mask = rng.random(n) < 0.9
    out = shift_anchors(uniform_anchors(k), x, 200, mask)
    a, err, it, done, counts = np_shift(uniform_anchors(k), x, 200, mask)
    np.testing.assert_allclose(np.asarray(out.anchors), a, atol=_ANCHOR_ATOL)
    np.testing.assert_allclose(float(out.error), err, rtol=_ERROR_RTOL, atol=1e-9)
    assert bool(out.converged) and done
    assert int(np.asarray(out.counts).sum()) == int(mask.sum())
    assert np.abs(np.asarray(out.counts) - counts).max() <= 2  # near-tie angles may flip
    assert out.anchors.dtype == np.float32 and out.num_iterations.dtype == np.int32
    # the result is a fixed point: one more step moves nothing
    again = shift_anchors(out.anchors, x, 1, mask)
    np.testing.assert_allclose(np.asarray(again.anchors), np.asarray(out.anchors), atol=1e-5)


def test_periodic_matches_numpy_and_wraps():
    rng = np.random.default_rng(1)
    # a cluster straddling the +-pi/2 seam of a period-pi angle, one at 0.4
    x = np.concatenate([rng.normal(np.pi / 2, 0.05, 400), rng.normal(0.4, 0.05, 300)])
    x = (x + np.pi / 2) % np.pi - np.pi / 2
    init = np.array([-1.2, 0.2], np.float32)
    out = shift_anchors(init, x.astype(np.float32), 100, period=np.pi)
    a, err, it, done, counts = np_shift(init, x, 100, period=np.pi)
    np.testing.assert_allclose(np.asarray(out.anchors), a, atol=_ANCHOR_ATOL)
    np.testing.assert_allclose(float(out.error), err, rtol=_ERROR_RTOL)
    np.testing.assert_array_equal(np.asarray(out.counts), counts)
    assert int(out.num_iterations) == it
    # the seam cluster's anchor is its circular mean (near +-pi/2), not the linear mean (~0)
    seam, inner = np.asarray(out.anchors)[np.argsort(-np.abs(np.asarray(out.anchors)))]
    assert abs(abs(seam) - np.pi / 2) < 0.02 and abs(inner - 0.4) < 0.02
    assert (np.asarray(out.anchors) >= -np.pi / 2).all() and (np.asarray(out.anchors) < np.pi / 2).all()


def test_clusters_converge_to_cluster_means():
    rng = np.random.default_rng(2)
    centres = np.array([-1.2, -0.5, 0.1, 0.9])
    xs = [rng.normal(m, 0.03, 250) for m in centres]
    x = np.concatenate(xs).astype(np.float32)
    init = (centres + rng.uniform(-0.1, 0.1, 4)).astype(np.float32)
    out = shift_anchors(init, x)
    means = np.array([np.mean(v.astype(np.float32).astype(np.float64)) for v in xs])
    np.testing.assert_allclose(np.asarray(out.anchors), means, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(out.counts), [250] * 4)
    # step 1 moves each anchor to its cluster mean, step 2 sees the same assignment
    assert int(out.num_iterations) == 2 and bool(out.converged)
    np.testing.assert_allclose(float(out.error), np.mean([np.var(v) for v in xs]), rtol=1e-3)


def test_error_never_increases():
    rng = np.random.default_rng(3)
    x = random_angles(rng, 5000)
    init = np.sort(rng.uniform(-1.5, -1.0, 7)).astype(np.float32)  # a bad start: many steps
    for momentum in (0.0, 0.5):
        errs = [float(shift_anchors(init, x, t, momentum=momentum).error) for t in range(0, 25)]
        assert all(b <= a + _MONO_SLACK for a, b in zip(errs, errs[1:])), errs
        assert errs[-1] < 0.5 * errs[0]


def test_empty_anchor_stays_and_hggd_update():
    x = np.array([-0.5, -0.4, 0.3, 0.35], np.float32)
    init = np.array([-0.45, 0.3, 1.4], np.float32)  # 1.4 is nobody's nearest anchor
    out = shift_anchors(init, x)
    np.testing.assert_allclose(np.asarray(out.anchors), [-0.45, 0.325, 1.4], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(out.counts), [2, 2, 0])
    # HGGD's training step: T = 1 iteration, then the (new + old) / 2 moving average
    init7 = uniform_anchors(7)
    xs = random_angles(np.random.default_rng(4), 3000)
    lloyd = np.asarray(shift_anchors(init7, xs, 1).anchors)
    hggd = np.asarray(shift_anchors(init7, xs, 1, momentum=0.5).anchors)
    np.testing.assert_allclose(hggd, (lloyd + init7) / 2, atol=1e-6)
    assert int(shift_anchors(init7, xs, 1).num_iterations) == 1


def test_mask_nonfinite_and_empty():
    rng = np.random.default_rng(5)
    x = random_angles(rng, 800)
    m = rng.random(800) < 0.5
    a = shift_anchors(uniform_anchors(5), x, 50, m)
    b = shift_anchors(uniform_anchors(5), x[m], 50)
    for name in AnchorShift._fields:
        np.testing.assert_allclose(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), atol=1e-6, err_msg=name)
    y = x.copy()
    y[~m] = np.nan
    c = shift_anchors(uniform_anchors(5), y, 50)
    np.testing.assert_allclose(np.asarray(c.anchors), np.asarray(b.anchors), atol=1e-6)
    for empty in (shift_anchors(uniform_anchors(5)[::-1].copy(), np.zeros(0, np.float32)), shift_anchors(uniform_anchors(5), x, 50, np.zeros(800, bool))):
        np.testing.assert_array_equal(np.asarray(empty.anchors), uniform_anchors(5))
        assert float(empty.error) == 0.0 and int(empty.num_iterations) == 0 and bool(empty.converged)
        assert not np.asarray(empty.counts).any()
    out = shift_anchors(uniform_anchors(5), x, 0)  # no step: the error of the initial anchors
    assert int(out.num_iterations) == 0 and not bool(out.converged)
    np.testing.assert_allclose(float(out.error), np_shift(uniform_anchors(5), x, 0)[1], rtol=_ERROR_RTOL)


def test_jit_vmap_and_no_recompile():
    rng = np.random.default_rng(6)
    xs = np.stack([random_angles(rng, 600) for _ in range(4)])
    init = uniform_anchors(7)
    loop = [shift_anchors(init, x) for x in xs]
    batched = jax.vmap(shift_anchors, in_axes=(None, 0))(init, xs)
    jitted = jax.jit(shift_anchors)(init, xs[0])
    for name in AnchorShift._fields:
        ref = np.stack([np.asarray(getattr(r, name)) for r in loop])
        np.testing.assert_allclose(np.asarray(getattr(batched, name)), ref, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(np.asarray(getattr(jitted, name)), ref[0], atol=1e-6, err_msg=name)
    assert len(set(np.asarray(batched.num_iterations).tolist())) > 1  # members stop at different steps
    from jaxgrasp.kernels import anchors as mod

    if hasattr(mod._shift_impl, "_cache_size"):
        shift_anchors(init, xs[1])
        n = mod._shift_impl._cache_size()
        shift_anchors(init + 0.01, xs[2])
        assert mod._shift_impl._cache_size() == n


def test_bad_input():
    x = np.zeros(5, np.float32)
    with pytest.raises(ValueError, match=r"anchors.*\(k,\)"):
        shift_anchors(np.zeros((2, 3), np.float32), x)
    with pytest.raises(ValueError, match="k >= 1"):
        shift_anchors(np.zeros(0, np.float32), x)
    with pytest.raises(ValueError, match="finite"):
        shift_anchors(np.array([0.0, np.nan], np.float32), x)
    with pytest.raises(ValueError, match=r"angles.*\(K,\)"):
        shift_anchors(uniform_anchors(3), np.zeros((5, 2), np.float32))
    with pytest.raises(TypeError, match="floating"):
        shift_anchors(uniform_anchors(3), np.zeros(5, np.int32))
    with pytest.raises(ValueError, match=r"mask.*\(5,\)"):
        shift_anchors(uniform_anchors(3), x, mask=np.ones(4, bool))
    with pytest.raises(TypeError, match="bool"):
        shift_anchors(uniform_anchors(3), x, mask=np.ones(5, np.int32))
    with pytest.raises(ValueError, match="iterations"):
        shift_anchors(uniform_anchors(3), x, -1)
    with pytest.raises(ValueError, match="momentum"):
        shift_anchors(uniform_anchors(3), x, momentum=1.0)
    with pytest.raises(ValueError, match="period"):
        shift_anchors(uniform_anchors(3), x, period=0.0)
    with pytest.raises(ValueError, match="num"):
        uniform_anchors(0)


@settings(max_examples=30, deadline=None, derandomize=True)
@given(st.integers(min_value=0, max_value=200), st.integers(min_value=0, max_value=2**31 - 1))
def test_property_fixed_point_and_counts(n_valid, seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-np.pi / 2, np.pi / 2, 200).astype(np.float32)  # fixed capacity: one compile
    m = np.arange(200) < n_valid
    init = np.sort(rng.uniform(-np.pi / 2, np.pi / 2, 5)).astype(np.float32)
    out = shift_anchors(init, x, 100, m)
    assert int(np.asarray(out.counts).sum()) == n_valid
    assert np.all(np.diff(np.asarray(out.anchors)) >= 0)
    assert float(out.error) <= float(shift_anchors(init, x, 0, m).error) + _MONO_SLACK
    a, err, it, done, counts = np_shift(init, x, 100, m)
    np.testing.assert_allclose(np.asarray(out.anchors), a, atol=_ANCHOR_ATOL)
    assert bool(out.converged) == done
