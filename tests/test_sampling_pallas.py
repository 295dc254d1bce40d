"""jaxgrasp.kernels.sampling_pallas (the Pallas FPS kernel) in interpret mode.

On the CPU the kernel runs through the Pallas interpreter, so these tests
check its logic (chunking, register / memory chunks, tie-breaking, the
"max <= 0" tail, padding) against the numpy reference and the jnp op, bit
for bit, for the full kernel and the spatially pruned one (prune=True: the
Morton order and chunk boxes against a numpy version, the tie rule on
integer grids, and a numpy simulation of the skip rule that asserts it never
skips a chunk whose running mins would change and prints the fraction of
chunks swept a pick on the bench's table-top clouds). They do not check the
Triton lowering: bench/_kernels_sampling.py does that on a GPU (exactness
against the jnp op, and timing).
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxgrasp.kernels import sampling_pallas
from jaxgrasp.kernels.sampling import farthest_point_sample
from jaxgrasp.kernels.sampling_pallas import farthest_point_sample_pallas
from test_sampling import fps_reference  # the one numpy reference (tests/ is on sys.path under pytest)

# Every comparison is exact: indices and counts equal, distances bit for bit.


def _cloud(rng, n, kind="normal"):
    if kind == "normal":
        return (rng.normal(size=(n, 3)) * [0.3, 0.2, 0.1] + [0, 0, 0.6]).astype(np.float32)
    if kind == "grid":  # 27 distinct positions: duplicates, ties, and M > distinct (the tail)
        return (rng.integers(0, 3, size=(n, 3)) * 0.25).astype(np.float32)
    raise ValueError(kind)


def _core(points, mask, m, **kw):
    """The kernel's wrapper, interpret mode: (B, M) idx, (B,) count, (B, N) min_d."""
    p = jnp.asarray(points, jnp.float32)
    n = p.shape[-2]
    lay = sampling_pallas._layout(
        n, kw.get("block", 1024), kw.get("num_warps", 8), kw.get("reg_chunks"), kw.get("coord_chunks"), 1, "max", True,
        kw.get("prune", False),
    )
    out = sampling_pallas._fps_pallas(p, jnp.asarray(mask), m, lay)
    return (*(np.asarray(o) for o in out), lay)


_CASES = [
    # kind, n, m, p_valid, kernel layout
    ("normal", 1000, 64, 1.0, {}),  # one chunk of 1024
    ("normal", 1500, 48, 0.6, {"block": 256, "coord_chunks": 2}),  # 6 chunks in registers, 4 re-read, N not 2^k
    ("normal", 2000, 40, 0.9, {"block": 128, "reg_chunks": 3, "coord_chunks": 1}),  # + 13 memory chunks
    ("normal", 900, 32, 1.0, {"block": 64, "reg_chunks": 0}),  # memory chunks only
    ("grid", 600, 64, 1.0, {"block": 128}),  # ties, duplicates, tail after 27 picks
    ("grid", 700, 50, 0.7, {"block": 64, "reg_chunks": 4, "coord_chunks": 2}),  # tail + memory chunks
    ("normal", 50, 64, 0.6, {"block": 16}),  # fewer valid than M
]


_IDS = [f"{c[0]}-{c[1]}-{c[2]}-{c[3]}-{i}" for i, c in enumerate(_CASES)]


# every case with the full kernel; with prune=True those with several chunks, memory
# chunks and ties (one chunk, N < M and grid ties: the test_pruned_* tests below)
_PRUNED_CASES = (1, 2, 3, 5)
_PARAMS = [(*c, False) for c in _CASES] + [(*_CASES[i], True) for i in _PRUNED_CASES]
_PARAM_IDS = [f"{i}-full" for i in _IDS] + [f"{_IDS[i]}-pruned" for i in _PRUNED_CASES]


@pytest.mark.parametrize("kind,n,m,p_valid,kw,prune", _PARAMS, ids=_PARAM_IDS)
def test_kernel_bit_exact_vs_reference_and_jnp(kind, n, m, p_valid, kw, prune):
    kw = {**kw, "prune": prune}
    rng = np.random.default_rng(n * 7 + m)
    b = 2  # two programs (grid = (B,)), different clouds and masks
    p = np.stack([_cloud(rng, n, kind) for _ in range(b)])
    mask = rng.random((b, n)) < p_valid
    mask[0, 0] = p_valid == 1.0  # start not always at index 0
    mask[1, :3] = False
    idx, count, mind, lay = _core(p, mask, m, **kw)
    if "reg_chunks" in kw:
        assert lay.n_reg == min(kw["reg_chunks"], lay.n_chunks) < lay.n_chunks  # the memory path runs
    jidx, jcount = farthest_point_sample(p, m, mask)  # the jnp op
    for i in range(b):
        ri, rc, rmind = fps_reference(p[i], m, mask[i])
        np.testing.assert_array_equal(idx[i], ri)
        np.testing.assert_array_equal(idx[i], np.asarray(jidx[i]))
        assert int(count[i]) == rc == int(jcount[i])
        # distances bit for bit: catches fused multiply-adds or reassociation
        np.testing.assert_array_equal(mind[i].view(np.int32), rmind.view(np.int32))
    assert idx.dtype == np.int32 and count.dtype == np.int32


def test_tail_picks_distinct_points_in_index_order():
    # 27 distinct positions, M > 27: after them every point left is at
    # distance 0 from a picked one; the picks must still be distinct, lowest
    # index first, as in the reference.
    rng = np.random.default_rng(3)
    p = _cloud(rng, 300, "grid")
    n_unique = len(np.unique(p, axis=0))
    m = n_unique + 30
    idx, count = farthest_point_sample(p, m, backend="pallas")
    idx = np.asarray(idx)
    assert int(count) == m and len(np.unique(idx)) == m
    assert len(np.unique(p[idx[:n_unique]], axis=0)) == n_unique
    tail = idx[n_unique:]
    assert (np.diff(tail) > 0).all()
    np.testing.assert_array_equal(idx, fps_reference(p, m)[0])


def test_backend_dispatch_batch_jit_vmap():
    rng = np.random.default_rng(6)
    p = np.stack([_cloud(rng, 300) for _ in range(3)])
    mask = rng.random((3, 300)) < 0.8
    ref = farthest_point_sample(p, 24, mask)  # jnp backend, leading batch dim
    direct = farthest_point_sample(p, 24, mask, backend="pallas")
    jitted = jax.jit(lambda a, k: farthest_point_sample(a, 24, k, backend="pallas"))(p, mask)
    vm = jax.vmap(lambda a, k: farthest_point_sample(a, 24, k, backend="pallas"))(p, mask)
    one = farthest_point_sample(p[1], 24, mask[1], backend="pallas")
    for out in (direct, jitted, vm):
        np.testing.assert_array_equal(np.asarray(out[0]), np.asarray(ref[0]))
        np.testing.assert_array_equal(np.asarray(out[1]), np.asarray(ref[1]))
    np.testing.assert_array_equal(np.asarray(one[0]), np.asarray(ref[0][1]))
    idx, count = farthest_point_sample(p.reshape(3, 1, 300, 3), 8, backend="pallas")
    assert idx.shape == (3, 1, 8) and count.shape == (3, 1) and idx.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(idx[:, 0]), np.asarray(farthest_point_sample(p, 8)[0]))


def test_small_and_degenerate_inputs():
    f = farthest_point_sample_pallas
    idx, count = f(np.zeros((0, 3), np.float32), 5, interpret=True)
    np.testing.assert_array_equal(np.asarray(idx), np.zeros(5))
    assert int(count) == 0
    idx, count = f(np.ones((10, 3), np.float32), 4, np.zeros(10, bool), interpret=True)
    np.testing.assert_array_equal(np.asarray(idx), np.zeros(4))
    assert int(count) == 0
    idx, count = f(np.full((5, 3), np.nan, np.float32), 3, interpret=True)
    assert int(count) == 0 and not np.asarray(idx).any()
    idx, count = f(np.zeros((0, 7, 3), np.float32), 3, interpret=True)  # empty batch
    assert idx.shape == (0, 3) and count.shape == (0,)
    rng = np.random.default_rng(5)
    for n, m in ((1, 1), (7, 3), (2, 5), (40, 1)):
        p = _cloud(rng, n)
        ri, rc, _ = fps_reference(p, m)
        idx, count = f(p, m, interpret=True)
        np.testing.assert_array_equal(np.asarray(idx), ri)
        assert int(count) == rc
    # non-finite points are masked, never picked, never poison the rest
    p = _cloud(rng, 300)
    bad = rng.choice(300, 40, replace=False)
    p[bad[:20], 0] = np.nan
    p[bad[20:], 2] = -np.inf
    idx, count = f(p, 64, interpret=True)
    assert not np.isin(np.asarray(idx), bad).any() and int(count) == 64
    np.testing.assert_array_equal(np.asarray(idx), fps_reference(p, 64)[0])
    # float64 input is computed in float32
    np.testing.assert_array_equal(np.asarray(f(p.astype(np.float64), 16, interpret=True)[0]), np.asarray(idx[:16]))


def test_no_recompile_on_second_call():
    traces = []

    def g(p):
        traces.append(1)
        return farthest_point_sample(p, 16, backend="pallas")

    jg = jax.jit(g)
    rng = np.random.default_rng(7)
    jg(_cloud(rng, 200))[0].block_until_ready()
    jg(_cloud(rng, 200))[0].block_until_ready()
    assert len(traces) == 1
    if hasattr(jg, "_cache_size"):
        assert jg._cache_size() == 1


def test_layout_defaults():
    # the defaults (num_warps=8, block=1024) at the target size: every min
    # distance in registers, 2 of 20 chunks of coordinates too (the register
    # budget allows 9, which ran slower on an H200: bench/RESULTS.md)
    lay = sampling_pallas._layout(20_000, 1024, 8, None, None, 1, "max", False)
    assert (lay.c, lay.n_chunks, lay.n_reg, lay.n_coord) == (1024, 20, 20, sampling_pallas._MAX_COORD_CHUNKS) == (1024, 20, 20, 2)
    # a small cloud: the budget, not the cap, limits (one chunk, its coordinates resident)
    small = sampling_pallas._layout(1000, 1024, 8, None, None, 1, "max", False)
    assert (small.n_chunks, small.n_reg, small.n_coord) == (1, 1, 1)
    big = sampling_pallas._layout(200_000, 1024, 8, None, None, 1, "max", False)
    assert 1 <= big.n_reg < big.n_chunks == 196 and big.n_coord == 0  # large clouds: min distances in memory
    assert sampling_pallas._layout(7, 1024, 8, None, None, 1, "max", True).c == 16
    # prune: every running min (and chunk max) in registers at the target size, C = 512 / 1024 / 2048
    for c, chunks in ((512, 40), (1024, 20), (2048, 10)):
        lay = sampling_pallas._layout(20_000, c, 8, None, None, 1, "max", False, True)
        assert lay.prune and (lay.n_chunks, lay.n_reg, lay.n_coord) == (chunks, chunks, 2)


def test_bad_input_errors():
    p = np.zeros((10, 3), np.float32)
    with pytest.raises(ValueError, match="backend"):
        farthest_point_sample(p, 4, backend="triton")
    f = farthest_point_sample_pallas
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        f(np.zeros((10, 2), np.float32), 4, interpret=True)
    with pytest.raises(TypeError, match="floating-point"):
        f(np.zeros((10, 3), np.int32), 4, interpret=True)
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="num_samples"):
            f(p, bad, interpret=True)
    with pytest.raises(ValueError, match=r"mask.*\(10,\)"):
        f(p, 4, np.ones(9, bool), interpret=True)
    with pytest.raises(TypeError, match="bool"):
        f(p, 4, np.ones(10, np.int32), interpret=True)
    for kw, what in (({"block": 100}, "block"), ({"block": 8}, "block"), ({"num_warps": 3}, "num_warps"),
                     ({"num_warps": 64}, "num_warps"), ({"reg_chunks": -1}, "reg_chunks"),
                     ({"coord_chunks": 1.5}, "coord_chunks"), ({"num_stages": 0}, "num_stages"),
                     ({"square": "fma"}, "square"), ({"square": "asm"}, "interpret"), ({"prune": 1}, "prune")):
        with pytest.raises(ValueError, match=what):
            f(p, 4, interpret=True, **kw)
    if jax.default_backend() != "gpu":
        with pytest.raises(ValueError, match="GPU"):
            f(p, 4)


_RANDOM_CLOUD = dict(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([1e-3, 1.0, 100.0]),
                     p_valid=st.sampled_from([0.2, 0.9]), quantize=st.booleans())
"""Strategies of ``_check_random_cloud``'s arguments (the property tests)."""


@settings(max_examples=15, deadline=None, derandomize=True)
@given(**_RANDOM_CLOUD)
def test_property_matches_reference(seed, scale, p_valid, quantize):
    _check_random_cloud(seed, scale, p_valid, quantize, block=32, reg_chunks=2, coord_chunks=1)


def _check_random_cloud(seed, scale, p_valid, quantize, **kernel):
    """One shape (one compile): a random cloud, mask and scale (quantised: duplicates and equal
    distances) through the kernel with ``kernel`` options = the numpy reference bit for bit."""
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(2, 96, 3)) * scale
    if quantize:
        p = np.round(p / scale * 2) * scale / 2  # duplicates and equal distances
    p = p.astype(np.float32)
    mask = rng.random((2, 96)) < p_valid
    idx, count, mind, _ = _core(p, mask, 24, **kernel)
    for i in range(2):
        ri, rc, rmind = fps_reference(p[i], 24, mask[i])
        np.testing.assert_array_equal(idx[i], ri)
        assert int(count[i]) == rc
        np.testing.assert_array_equal(mind[i].view(np.int32), rmind.view(np.int32))


# ---------------------------------------------------------------------------
# prune=True: the spatially pruned kernel (Morton order, chunk boxes, skip test)


def _pruned(p, m, mask=None, **kw):
    return farthest_point_sample_pallas(p, m, mask, interpret=True, prune=True, **kw)


def _assert_same_as_reference(p, m, mask, idx, count):
    """Batched (..., N, 3) results against the numpy reference."""
    p = np.asarray(p, np.float32)
    n = p.shape[-2]
    flat_p = p.reshape(-1, n, 3)
    flat_k = np.ones(flat_p.shape[:2], bool) if mask is None else np.asarray(mask).reshape(-1, n)
    idx = np.asarray(idx).reshape(-1, m)
    count = np.asarray(count).reshape(-1)
    assert idx.dtype == np.int32 and count.dtype == np.int32
    for i in range(len(flat_p)):
        ri, rc, _ = fps_reference(flat_p[i], m, flat_k[i])
        np.testing.assert_array_equal(idx[i], ri)
        assert int(count[i]) == rc


def test_pruned_integer_grid_ties_across_chunks():
    # a regular integer grid: huge numbers of exact distance ties, between
    # points that the Morton order puts in different chunks, in any index
    # order (shuffled): the lowest ORIGINAL index must win every tie
    rng = np.random.default_rng(11)
    g = np.stack(np.meshgrid(*[np.arange(9)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    p = np.stack([g, g[rng.permutation(len(g))]])  # 729 points, 12 chunks of 64 (the last partial)
    idx, count, mind, lay = _core(p, np.ones((2, 729), bool), 150, block=64, prune=True)
    assert lay.prune and lay.n_chunks == 12
    jidx = np.asarray(farthest_point_sample(p, 150)[0])
    for i in range(2):
        ri, rc, rmind = fps_reference(p[i], 150)
        np.testing.assert_array_equal(idx[i], ri)
        np.testing.assert_array_equal(idx[i], jidx[i])
        np.testing.assert_array_equal(mind[i].view(np.int32), rmind.view(np.int32))
    # a plane of integer points with duplicates, M > the 400 distinct ones: the tail fill
    flat = np.c_[rng.integers(0, 20, (600, 2)), np.zeros(600)].astype(np.float32)
    _assert_same_as_reference(flat, 450, None, *_pruned(flat, 450, block=32))


def test_pruned_sizes_masks_nonfinite_batch_dims():
    rng = np.random.default_rng(12)
    f = _pruned
    # N not a multiple of C with leading batch dims; N < C and N < M (tail fill, padding)
    for n, m, kw in ((1000, 40, {"block": 128}), (30, 50, {})):
        p = np.stack([_cloud(rng, n) for _ in range(2)]).reshape(2, 1, n, 3)
        mask = rng.random((2, 1, n)) < 0.7
        idx, count = f(p, m, mask, **kw)
        assert idx.shape == (2, 1, m) and count.shape == (2, 1)
        _assert_same_as_reference(p, m, mask, idx, count)
    # duplicates (exact ties) and non-finite points: masked, never picked
    p = _cloud(rng, 500, "grid")
    bad = rng.choice(500, 50, replace=False)
    p[bad[:25], 1] = np.inf
    p[bad[25:], 0] = np.nan
    idx, count = f(p, 64, block=64)
    assert not np.isin(np.asarray(idx), bad).any()
    _assert_same_as_reference(p, 64, None, idx, count)
    # degenerate: N = 0, empty batch, all masked / all non-finite (one shape), one point
    idx, count = f(np.zeros((0, 3), np.float32), 5)
    assert int(count) == 0 and not np.asarray(idx).any()
    assert f(np.zeros((0, 7, 3), np.float32), 3)[0].shape == (0, 3)
    nan = np.ones((2, 10, 3), np.float32)
    nan[1] = np.nan
    idx, count = f(nan, 4, np.array([[False] * 10, [True] * 10]))
    assert not np.asarray(count).any() and not np.asarray(idx).any()
    _assert_same_as_reference(_cloud(rng, 1), 3, None, *f(_cloud(rng, 1), 3))


def test_pruned_jit_vmap_no_recompile():
    rng = np.random.default_rng(15)
    p = np.stack([_cloud(rng, 200) for _ in range(2)])
    eager = _pruned(p, 16, block=64)
    _assert_same_as_reference(p, 16, None, *eager)
    traces = []

    def g(a):
        traces.append(1)
        return _pruned(a, 16, block=64)

    jg = jax.jit(g)
    for _ in range(2):
        out = jg(p)
    assert len(traces) == 1
    vm = jax.vmap(lambda a: _pruned(a, 16, block=64))(p)
    for o in (out, vm):
        np.testing.assert_array_equal(np.asarray(o[0]), np.asarray(eager[0]))
        np.testing.assert_array_equal(np.asarray(o[1]), np.asarray(eager[1]))


@settings(max_examples=10, deadline=None, derandomize=True)
@given(**_RANDOM_CLOUD)
def test_property_pruned_matches_reference(seed, scale, p_valid, quantize):
    _check_random_cloud(seed, scale, p_valid, quantize, block=16, reg_chunks=4, coord_chunks=1, prune=True)


def _np_spread3(v):
    out = np.zeros_like(v)
    for bit in range(10):
        out |= ((v >> bit) & 1) << (3 * bit)
    return out


def _np_sorted_chunks(p, valid, c):
    """numpy version of the wrapper's order and chunk boxes: Morton code of
    the valid points quantised to 10 bits an axis over their bounding box,
    invalid points last, stable sort; per chunk of c sorted slots the box of
    its valid points (+inf / -inf when it has none)."""
    n = len(p)
    nch = max(1, -(-n // c))
    code = np.full(nch * c, 1 << 30, np.int32)
    if valid.any():
        lo, hi = p[valid].min(0), p[valid].max(0)
        ext = hi - lo
        with np.errstate(invalid="ignore"):
            t = (p - lo) / np.where(ext > 0, ext, np.float32(1))
        t = np.where(valid[:, None] & (ext > 0) & np.isfinite(t), t, np.float32(0))
        q = np.clip((t * np.float32(1024)).astype(np.int32), 0, 1023)
        mc = _np_spread3(q[:, 0]) | (_np_spread3(q[:, 1]) << 1) | (_np_spread3(q[:, 2]) << 2)
        code[:n] = np.where(valid, mc, 1 << 30)
    orig = np.argsort(code, kind="stable").astype(np.int32)
    pp = np.zeros((nch * c, 3), np.float32)
    pp[:n] = np.where(valid[:, None], p, 0)
    vv = np.zeros(nch * c, bool)
    vv[:n] = valid
    ps, vs = pp[orig].reshape(nch, c, 3), vv[orig].reshape(nch, c)
    lo = np.where(vs[..., None], ps, np.inf).min(1).astype(np.float32)
    hi = np.where(vs[..., None], ps, -np.inf).max(1).astype(np.float32)
    return orig, lo, hi


def _simulate_pruning(p, m, c, mask=None):
    """The pruned kernel's pick loop in numpy (sorted order, chunks of c,
    skip test gap2(p, box) >= d_p with the kernel's arithmetic), also
    computing the skipped chunks' distances to assert that their running
    mins never change. Returns (picks in original indices, number of picks
    simulated, mean fraction of the chunks swept a pick)."""
    n = len(p)
    valid = np.isfinite(p).all(1) & (np.ones(n, bool) if mask is None else mask)
    orig, lo, hi = _np_sorted_chunks(p, valid, c)
    nch = len(lo)
    pp = np.zeros((nch * c, 3), np.float32)
    pp[:n] = np.where(valid[:, None], p, 0)
    ps = pp[orig]
    vv = np.zeros(nch * c, bool)
    vv[:n] = valid
    md = np.where(vv[orig], np.float32(np.inf), np.float32(-1))
    picks, swept = [], []
    top = md.max()
    while top > 0 and len(picks) < m:
        slot = int(np.argmin(np.where(md == top, orig, np.iinfo(np.int32).max)))
        picks.append(int(orig[slot]))
        lp = ps[slot]
        g = np.maximum(np.maximum(lo - lp, lp - hi), np.float32(0))
        gap2 = (g[:, 0] * g[:, 0] + g[:, 1] * g[:, 1]) + g[:, 2] * g[:, 2]
        sweep = gap2 < top
        d = ps - lp
        dd = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
        new = np.minimum(md, dd)
        changed = (new != md).reshape(nch, c).any(1)
        assert not (changed & ~sweep).any(), "a skipped chunk's running mins would change"
        assert sweep[slot // c]  # the pick's own chunk is always swept (its min becomes 0)
        if len(picks) < m:
            swept.append(sweep.mean())
        md = new
        top = md.max()
    return np.array(picks), len(picks), float(np.mean(swept)) if swept else 0.0


def _bench_harness():
    """bench/_harness.py, loaded from its file (bench/ is not a package)."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "bench" / "_harness.py"
    name = "_bench_harness_for_tests"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod  # dataclasses look their module up there
        spec.loader.exec_module(mod)
    return sys.modules[name]


def test_wrapper_order_and_boxes_match_numpy():
    rng = np.random.default_rng(13)
    p = _cloud(rng, 1000)
    p[::7] = p[3]  # equal codes: the stable sort keeps index order
    p[5, 2] = np.nan
    mask = rng.random(1000) < 0.9
    valid = mask & np.isfinite(p).all(1)
    lay = sampling_pallas._layout(1000, 128, 8, None, None, 1, "max", True, True)
    xyz = np.zeros((3, lay.n_chunks * lay.c), np.float32)
    xyz[:, :1000] = np.where(valid[:, None], p, 0).T
    md0 = np.full(lay.n_chunks * lay.c, -1, np.float32)
    md0[:1000][valid] = np.inf
    out = sampling_pallas._prune_inputs(jnp.asarray(xyz), jnp.asarray(md0), lay)
    orig, xyz_s, md0_s, box = (np.asarray(a) for a in out)
    r_orig, r_lo, r_hi = _np_sorted_chunks(p, valid, 128)
    np.testing.assert_array_equal(orig, r_orig)
    assert sorted(orig) == list(range(len(orig))) and (orig[valid.sum():] >= 0).all()
    assert set(orig[: valid.sum()]) == set(np.flatnonzero(valid))  # valid first
    np.testing.assert_array_equal(box[:3, : lay.n_chunks].T, r_lo)
    np.testing.assert_array_equal(box[3:, : lay.n_chunks].T, r_hi)
    assert np.isposinf(box[:3, lay.n_chunks:]).all() and np.isneginf(box[3:, lay.n_chunks:]).all()
    np.testing.assert_array_equal(xyz_s, xyz[:, orig])
    np.testing.assert_array_equal(md0_s, md0[orig])


def test_simulated_pruning_is_exact_and_reports_work():
    # small clouds, masks, ties: the simulated picks are the reference's
    rng = np.random.default_rng(14)
    for kind, n, m, c in (("normal", 3000, 200, 256), ("grid", 800, 100, 64)):
        p = _cloud(rng, n, kind)
        mask = rng.random(n) < 0.8
        picks, k, _ = _simulate_pruning(p, m, c, mask)
        np.testing.assert_array_equal(picks, fps_reference(p, m, mask)[0][:k])
    # the bench's table-top clouds at the target size: the fraction of
    # chunks swept a pick (the expected work reduction on the GPU)
    pts = _bench_harness().tabletop_clouds(4, 20_000)
    for c in (1024, 512):
        fr = [_simulate_pruning(pts[i], 1024, c)[2] for i in range(len(pts))]
        print(f"prune simulation: tabletop B=4 N=20000 M=1024 C={c}: mean fraction of chunks swept a pick "
              f"{np.mean(fr):.3f} (per cloud {', '.join(f'{x:.3f}' for x in fr)})")
        assert np.mean(fr) < 0.5  # pruning must cut the work well below a full sweep
