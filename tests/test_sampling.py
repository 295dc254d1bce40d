"""jaxgrasp.kernels.sampling.farthest_point_sample against a plain numpy loop.

The op must equal the reference exactly (same float32 arithmetic, same
tie-breaking), on both of its lowerings: the CPU one (what the public
function runs here) and the GPU / default one, which is called directly.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxgrasp.kernels import sampling
from jaxgrasp.kernels.sampling import farthest_point_sample

# Index results are compared exactly; distances bit for bit.
_EXACT = 0


def fps_reference(points, m, mask=None):
    """Plain numpy FPS, float32, ((dx*dx + dy*dy) + dz*dz), np.argmax ties.

    Returns (indices (m,), count, min_d (N,)) where min_d is the running min
    squared distance to picks 0..m-2 (the op never measures from the last
    pick), -1 at those picks and at invalid points (what the op's core
    returns; when count < m every valid point is picked and all are -1).
    """
    p = np.asarray(points, np.float32)
    n = len(p)
    valid = np.ones(n, bool) if mask is None else np.asarray(mask, bool).copy()
    if n:
        valid &= np.isfinite(p).all(axis=1)
    nv = int(valid.sum())
    count = min(m, nv)
    idx = np.zeros(m, np.int32)
    if nv == 0:
        return idx, 0, np.full(n, -1, np.float32) if n else np.zeros(0, np.float32)
    picked = np.zeros(n, bool)
    first = int(np.argmax(valid))
    idx[0] = first
    picked[first] = True
    mind = np.full(n, np.inf, np.float32)
    last = first
    for i in range(1, count):
        d = p - p[last]
        dd = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
        mind = np.minimum(mind, dd)
        cand = np.where(valid & ~picked, mind, np.float32(-1))
        last = int(np.argmax(cand))
        idx[i] = last
        picked[last] = True
    idx[count:] = first
    mind = mind.copy()
    mind[~valid] = -1
    mind[idx[: count - 1 if count == m else count]] = -1
    return idx, count, mind


def _core_flat(points, mask, m):
    """The GPU / default lowering, forced (it runs on the CPU too)."""
    return jax.jit(lambda p, k: sampling._fps_core(p, k, m, sampling._loop_flat))(points, mask)


def _core_cpu(points, mask, m):
    return jax.jit(lambda p, k: sampling._fps_core(p, k, m, sampling._loop_cpu))(points, mask)


def _cloud(rng, n, kind="normal"):
    if kind == "normal":
        return (rng.normal(size=(n, 3)) * [0.3, 0.2, 0.1] + [0, 0, 0.6]).astype(np.float32)
    if kind == "grid":  # many duplicates and equal distances (ties)
        return (rng.integers(0, 4, size=(n, 3)) * 0.25).astype(np.float32)
    raise ValueError(kind)


_jfps = jax.jit(farthest_point_sample, static_argnums=1)


@pytest.mark.parametrize("n,m", [(1, 1), (2, 5), (7, 3), (100, 10), (1000, 128), (4000, 300)])
def test_matches_numpy_reference(n, m):
    rng = np.random.default_rng(n * 31 + m)
    p = _cloud(rng, n)
    ri, rc, _ = fps_reference(p, m)
    idx, count = _jfps(p, m)
    np.testing.assert_array_equal(np.asarray(idx), ri)
    assert int(count) == rc
    assert idx.dtype == jnp.int32 and count.dtype == jnp.int32 and idx.shape == (m,)


@pytest.mark.parametrize("lowering", [_core_cpu, _core_flat], ids=["cpu", "default"])
@pytest.mark.parametrize("kind,n,m,p_valid", [
    ("normal", 3000, 256, 1.0),
    ("normal", 2500, 200, 0.5),
    ("grid", 1500, 100, 1.0),   # 64 distinct positions: ties and duplicates
    ("grid", 600, 80, 0.7),
    ("normal", 50, 80, 0.6),    # fewer valid than M
])
def test_both_lowerings_bit_exact(lowering, kind, n, m, p_valid):
    rng = np.random.default_rng(n + m)
    p = _cloud(rng, n, kind)
    mask = rng.random(n) < p_valid
    mask[0] = p_valid == 1.0  # start is not always index 0
    ri, rc, rmind = fps_reference(p, m, mask)
    idx, count, mind = lowering(p, mask, m)
    np.testing.assert_array_equal(np.asarray(idx), ri)
    assert int(count) == rc
    # distances bit for bit: catches fused multiply-adds or reassociation
    np.testing.assert_array_equal(np.asarray(mind).view(np.int32), rmind.view(np.int32))


def test_ties_and_duplicates_give_distinct_picks():
    rng = np.random.default_rng(3)
    p = _cloud(rng, 800, "grid")
    n_unique = len(np.unique(p, axis=0))
    m = n_unique + 20  # more picks than distinct positions
    idx, count = _jfps(p, m)
    idx = np.asarray(idx)
    assert int(count) == m
    assert len(np.unique(idx)) == m
    # the first n_unique picks cover every distinct position once
    assert len(np.unique(p[idx[:n_unique]], axis=0)) == n_unique
    np.testing.assert_array_equal(idx, fps_reference(p, m)[0])


def test_fewer_valid_than_m_pads_with_first_pick():
    rng = np.random.default_rng(4)
    p = _cloud(rng, 200)
    mask = np.zeros(200, bool)
    sel = rng.choice(200, 13, replace=False)
    mask[sel] = True
    idx, count = _jfps(p, 32, mask)
    idx = np.asarray(idx)
    assert int(count) == 13
    assert set(idx[:13].tolist()) == set(sel.tolist())
    assert idx[0] == sel.min()
    np.testing.assert_array_equal(idx[13:], np.full(19, sel.min()))


def test_empty_and_all_masked_and_non_finite():
    idx, count = _jfps(np.zeros((0, 3), np.float32), 5)
    np.testing.assert_array_equal(np.asarray(idx), np.zeros(5))
    assert int(count) == 0
    idx, count = _jfps(np.ones((10, 3), np.float32), 4, np.zeros(10, bool))
    np.testing.assert_array_equal(np.asarray(idx), np.zeros(4))
    assert int(count) == 0
    # non-finite points are masked, never picked, never NaN-poison the rest
    rng = np.random.default_rng(5)
    p = _cloud(rng, 300)
    bad = rng.choice(300, 40, replace=False)
    p[bad[:20], 0] = np.nan
    p[bad[20:], 2] = np.inf
    idx, count = _jfps(p, 100)
    assert not np.isin(np.asarray(idx), bad).any()
    assert int(count) == 100
    ri, rc, _ = fps_reference(p, 100)
    np.testing.assert_array_equal(np.asarray(idx), ri)
    p2 = np.full((5, 3), np.nan, np.float32)
    idx, count = _jfps(p2, 3)
    assert int(count) == 0 and not np.asarray(idx).any()


def test_jit_eager_vmap_batch_dims():
    rng = np.random.default_rng(6)
    p = np.stack([_cloud(rng, 700) for _ in range(3)])
    mask = rng.random((3, 700)) < 0.8
    eager = [farthest_point_sample(p[b], 64, mask[b]) for b in range(3)]
    vm = jax.jit(jax.vmap(lambda a, k: farthest_point_sample(a, 64, k)))(p, mask)
    direct = farthest_point_sample(p, 64, mask)  # leading batch dim
    for b in range(3):
        ri, rc, _ = fps_reference(p[b], 64, mask[b])
        for out in (eager[b], (vm[0][b], vm[1][b]), (direct[0][b], direct[1][b])):
            np.testing.assert_array_equal(np.asarray(out[0]), ri)
            assert int(out[1]) == rc
    # two leading dims
    idx, count = farthest_point_sample(p.reshape(3, 1, 700, 3), 16)
    assert idx.shape == (3, 1, 16) and count.shape == (3, 1)
    np.testing.assert_array_equal(np.asarray(idx[:, 0]), np.asarray(farthest_point_sample(p, 16)[0]))


def test_no_recompile_on_second_call():
    traces = []

    def f(p):
        traces.append(1)
        return farthest_point_sample(p, 32)

    jf = jax.jit(f)
    rng = np.random.default_rng(7)
    jf(_cloud(rng, 500))[0].block_until_ready()
    jf(_cloud(rng, 500))[0].block_until_ready()
    assert len(traces) == 1
    if hasattr(jf, "_cache_size"):
        assert jf._cache_size() == 1


def test_float64_input_and_static_checks():
    rng = np.random.default_rng(8)
    p = _cloud(rng, 300)
    np.testing.assert_array_equal(np.asarray(_jfps(p.astype(np.float64), 20)[0]), np.asarray(_jfps(p, 20)[0]))


def test_bad_input_errors():
    p = np.zeros((10, 3), np.float32)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        farthest_point_sample(np.zeros((10, 2), np.float32), 4)
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 3\)"):
        farthest_point_sample(np.zeros((3,), np.float32), 4)
    with pytest.raises(TypeError, match="floating-point"):
        farthest_point_sample(np.zeros((10, 3), np.int32), 4)
    for bad in (0, -1, 2.0, True, None):
        with pytest.raises(ValueError, match="num_samples"):
            farthest_point_sample(p, bad)
    with pytest.raises(ValueError, match=r"mask.*\(10,\)"):
        farthest_point_sample(p, 4, np.ones(9, bool))
    with pytest.raises(TypeError, match="bool"):
        farthest_point_sample(p, 4, np.ones(10, np.int32))
    with pytest.raises(ValueError, match="num_samples"):
        jax.jit(lambda a: farthest_point_sample(a, 0))(p)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(
    n=st.sampled_from([1, 7, 64, 120]),  # few shapes: few compiles
    m=st.sampled_from([1, 5, 40]),
    seed=st.integers(0, 2**31 - 1),
    scale=st.sampled_from([1e-3, 1.0, 100.0]),
    p_valid=st.sampled_from([0.3, 1.0]),
)
def test_property_greedy_farthest(n, m, seed, scale, p_valid):
    rng = np.random.default_rng(seed)
    p = (rng.normal(size=(n, 3)) * scale).astype(np.float32)
    mask = rng.random(n) < p_valid
    idx, count = _jfps(p, m, mask)
    idx, count = np.asarray(idx), int(count)
    assert count == min(m, int(mask.sum()))
    picks = idx[:count]
    assert mask[picks].all() and len(np.unique(picks)) == count
    if count == 0:
        return
    assert picks[0] == np.argmax(mask)
    # greedy property: each pick's squared distance to the earlier picks is the
    # largest among the remaining valid points, so these are non-increasing
    q = p.astype(np.float64)
    d_prev = np.inf
    mind = np.full(n, np.inf)
    for i in range(count):
        if i:
            d_i = mind[picks[i]]
            rest = mask.copy()
            rest[picks[:i]] = False
            assert d_i >= mind[rest].max() * (1 - 1e-5) - 1e-12 * scale**2
            assert d_i <= d_prev * (1 + 1e-5) + 1e-12 * scale**2
            d_prev = d_i
        mind = np.minimum(mind, ((q - q[picks[i]]) ** 2).sum(1))
    np.testing.assert_array_equal(idx, fps_reference(p, m, mask)[0])


def test_gradient_through_gathered_picks():
    """jax.grad of a loss of points[fps indices] w.r.t. the points: 1 at every picked coordinate
    (the picks carry no gradient themselves), batched too."""
    rng = np.random.default_rng(3)
    pts = jnp.asarray(rng.normal(size=(2, 50, 3)).astype(np.float32))

    def loss(p):
        idx, _ = farthest_point_sample(p, 8)
        return jnp.sum(jnp.take_along_axis(p, idx[..., None], axis=1))

    g = np.asarray(jax.grad(loss)(pts))
    idx, _ = farthest_point_sample(pts, 8)
    want = np.zeros((2, 50, 3), np.float32)
    for b in range(2):
        want[b, np.asarray(idx[b])] = 1.0
    np.testing.assert_array_equal(g, want)
