"""jaxgrasp.kernels.voxel against numpy / dict references."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxgrasp.kernels import voxel as V

_MEAN_ATOL = 1e-6  # metres: float32 segment sums of ~100 points at ~1 m
_VS = 2.0**-7  # dyadic voxel size (7.8 mm): whole-voxel translations are exact


# ---------------------------------------------------------------- references


def voxelize_ref(points, vs, capacity, mask=None):
    p = np.asarray(points, np.float32)
    n = len(p)
    mask = np.ones(n, bool) if mask is None else np.asarray(mask, bool)
    with np.errstate(invalid="ignore", over="ignore"):
        q = np.floor(p / np.asarray(vs, np.float32))
    finite = mask & np.isfinite(q).all(1) if n else mask
    small = (np.abs(np.where(np.isfinite(q), q, 0)) < 2.0**30).all(1) if n else mask
    ok = finite & small
    qi = np.where(ok[:, None], q, 0).astype(np.int64)
    origin = qi[ok].min(0) if ok.any() else np.zeros(3, np.int64)
    in_span = ok & ((qi - origin) < V.SPAN).all(1)
    uniq = sorted({tuple(c) for c in qi[in_span]})
    kept = uniq[:capacity]
    slot = {c: i for i, c in enumerate(kept)}
    p2v = np.array([slot.get(tuple(qi[i]), capacity) if in_span[i] else capacity for i in range(n)], np.int64)
    coords = np.zeros((capacity, 3), np.int64)
    coords[: len(kept)] = np.array(kept).reshape(-1, 3)
    num = np.bincount(p2v, minlength=capacity + 1)[:capacity]
    sums = np.zeros((capacity + 1, 3))
    np.add.at(sums, p2v, np.where(ok[:, None], p, 0).astype(np.float64))
    mean = sums[:capacity] / np.maximum(num, 1)[:, None]
    return dict(coords=coords, count=len(kept), overflow=len(uniq) - len(kept),
                out_of_range=int((ok & ~in_span).sum() + (finite & ~small).sum()),
                p2v=p2v, num=num, mean=mean)


def kernel_map_ref(coords, count, offsets, capacity):
    d = {tuple(c): i for i, c in enumerate(np.asarray(coords)[:count].tolist())}
    out = np.full((capacity, len(offsets)), capacity, np.int64)
    for i, c in enumerate(np.asarray(coords)[:count].tolist()):
        for k, o in enumerate(offsets.tolist()):
            out[i, k] = d.get((c[0] + o[0], c[1] + o[1], c[2] + o[2]), capacity)
    return out


def assert_voxels_equal_ref(vox, ref, capacity):
    n = ref["count"]
    assert int(vox.count) == n
    assert int(vox.overflow) == ref["overflow"]
    assert int(vox.out_of_range) == ref["out_of_range"]
    np.testing.assert_array_equal(np.asarray(vox.valid), np.arange(capacity) < n)
    np.testing.assert_array_equal(np.asarray(vox.coords), ref["coords"])
    np.testing.assert_array_equal(np.asarray(vox.point_to_voxel), ref["p2v"])
    np.testing.assert_array_equal(np.asarray(vox.num_points), ref["num"])
    np.testing.assert_allclose(np.asarray(vox.mean), ref["mean"], atol=_MEAN_ATOL)
    for name, dt in (("coords", jnp.int32), ("point_to_voxel", jnp.int32), ("num_points", jnp.int32),
                     ("count", jnp.int32), ("mean", jnp.float32)):
        assert getattr(vox, name).dtype == dt, name


def scene(rng, n, centre=(0.0, 0.0, 0.6)):
    """Points on spheres and a plane (a surface scan: several points a voxel)."""
    k = rng.integers(0, 4, n)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = np.array([[0, 0, 0], [0.1, 0.05, 0.1], [-0.12, 0.0, 0.05], [0, 0, 0]])[k] + centre
    r = np.array([0.05, 0.04, 0.06, 0])[k][:, None]
    p = c + r * d
    pl = k == 3
    p[pl] = np.c_[rng.uniform(-0.3, 0.3, pl.sum()), rng.uniform(-0.2, 0.2, pl.sum()),
                  0.15 + 0.005 * rng.normal(size=pl.sum())] + centre
    return p.astype(np.float32)


_jvox = jax.jit(V.voxelize, static_argnums=2)
_jkmap = jax.jit(V.kernel_map, static_argnums=(2, 3))
_jdown = jax.jit(V.downsample, static_argnums=(2, 3))
_jup = jax.jit(V.upsample_map, static_argnums=4)


# ---------------------------------------------------------------- voxelize


@pytest.mark.parametrize("n,vs,centre", [
    (1, 0.01, (0, 0, 0.5)),
    (50, 0.02, (0, 0, 0.5)),
    (2000, 0.005, (0, 0, 0.6)),
    (3000, 0.01, (-0.5, -0.3, -0.2)),  # negative coordinates
])
def test_voxelize_matches_reference(n, vs, centre):
    rng = np.random.default_rng(n)
    p = scene(rng, n, centre)
    cap = n
    vox = _jvox(p, vs, cap)
    assert_voxels_equal_ref(vox, voxelize_ref(p, vs, cap), cap)
    if max(centre) < 0:  # the case exists to cover negative coordinates on every axis
        assert (np.asarray(vox.coords)[: int(vox.count)] < 0).any(0).all()


def test_voxelize_anisotropic_and_traced_voxel_size():
    rng = np.random.default_rng(1)
    p = scene(rng, 1500)
    vs = np.array([0.01, 0.02, 0.005], np.float32)
    vox = jax.jit(lambda a, s: V.voxelize(a, s, 1500))(p, vs)
    assert_voxels_equal_ref(vox, voxelize_ref(p, vs, 1500), 1500)


def test_capacity_overflow_keeps_lexicographic_head():
    rng = np.random.default_rng(2)
    p = scene(rng, 2000)
    full = voxelize_ref(p, 0.01, 5000)
    cap = full["count"] // 3
    vox = _jvox(p, 0.01, cap)
    ref = voxelize_ref(p, 0.01, cap)
    assert ref["overflow"] == full["count"] - cap > 0
    assert_voxels_equal_ref(vox, ref, cap)
    np.testing.assert_array_equal(np.asarray(vox.coords), full["coords"][:cap])
    assert int(vox.num_points.sum()) == int((np.asarray(vox.point_to_voxel) < cap).sum())


def test_mask_non_finite_and_out_of_range():
    rng = np.random.default_rng(3)
    p = scene(rng, 1000)
    mask = rng.random(1000) < 0.7
    p[5] = [np.nan, 0, 0]
    p[6] = [0, np.inf, 0]
    p[7] = [0, 0, 20.0]  # > 1024 voxels above the minimum: out of span
    p[8] = [1e30, 0, 0]  # |p / vs| >= 2**30
    mask[5:9] = True
    vox = _jvox(p, 0.005, 1000, mask)
    ref = voxelize_ref(p, 0.005, 1000, mask)
    assert ref["out_of_range"] == 2
    assert_voxels_equal_ref(vox, ref, 1000)
    p2v = np.asarray(vox.point_to_voxel)
    assert (p2v[~mask] == 1000).all() and (p2v[5:9] == 1000).all()
    assert np.isfinite(np.asarray(vox.mean)).all()


def test_voxelize_empty_and_all_masked():
    vox = V.voxelize(np.zeros((0, 3), np.float32), 0.01, 8)
    assert int(vox.count) == 0 and not np.asarray(vox.valid).any() and vox.point_to_voxel.shape == (0,)
    vox = _jvox(np.ones((5, 3), np.float32), 0.01, 8, np.zeros(5, bool))
    assert int(vox.count) == 0 and int(vox.overflow) == 0 and int(vox.out_of_range) == 0
    np.testing.assert_array_equal(np.asarray(vox.point_to_voxel), np.full(5, 8))
    assert not np.asarray(vox.coords).any() and not np.asarray(vox.mean).any()


def test_permutation_and_translation_invariance():
    rng = np.random.default_rng(4)
    ijk = rng.integers(-40, 40, size=(1500, 3))
    frac = rng.uniform(0.05, 0.95, size=(1500, 3))
    p = ((ijk + frac) * _VS).astype(np.float32)
    vox = _jvox(p, _VS, 1500)
    km = np.asarray(_jkmap(vox.coords, vox.valid, 3, 1))
    # permutation: same voxels, slots follow the points
    perm = rng.permutation(1500)
    vp = _jvox(p[perm], _VS, 1500)
    np.testing.assert_array_equal(np.asarray(vp.coords), np.asarray(vox.coords))
    np.testing.assert_array_equal(np.asarray(vp.point_to_voxel), np.asarray(vox.point_to_voxel)[perm])
    np.testing.assert_array_equal(np.asarray(vp.num_points), np.asarray(vox.num_points))
    np.testing.assert_array_equal(np.asarray(_jkmap(vp.coords, vp.valid, 3, 1)), km)
    # translation by whole voxels (exact in dyadic arithmetic): coords shift, maps stay
    shift = np.array([7, -300, 1000])
    vt = _jvox((p + shift * _VS).astype(np.float32), _VS, 1500)
    n = int(vox.count)
    np.testing.assert_array_equal(np.asarray(vt.coords)[:n], np.asarray(vox.coords)[:n] + shift)
    np.testing.assert_array_equal(np.asarray(vt.point_to_voxel), np.asarray(vox.point_to_voxel))
    np.testing.assert_array_equal(np.asarray(_jkmap(vt.coords, vt.valid, 3, 1)), km)
    ct = jnp.where(vox.valid[:, None], vox.coords + jnp.asarray(shift, jnp.int32), 0)
    np.testing.assert_array_equal(np.asarray(_jkmap(ct, vox.valid, 3, 1)), km)


def test_jit_equals_eager():
    rng = np.random.default_rng(11)
    p = scene(rng, 400)
    mask = rng.random(400) < 0.9
    eager = V.voxelize(p, 0.01, 300, mask)
    jitted = _jvox(p, 0.01, 300, mask)
    for a, b in zip(eager, jitted):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(V.kernel_map(eager.coords, eager.valid, 3)),
                                  np.asarray(_jkmap(jitted.coords, jitted.valid, 3, 1)))


def test_mean_is_differentiable():
    rng = np.random.default_rng(5)
    p = scene(rng, 300)
    g = jax.jit(jax.grad(lambda a: jnp.sum(V.voxelize(a, 0.01, 300).mean ** 2)))(p)
    assert np.isfinite(np.asarray(g)).all() and np.abs(np.asarray(g)).sum() > 0


# ---------------------------------------------------------------- kernel maps


def test_kernel_offsets_order():
    for k in (1, 3, 5):
        offs = V.kernel_offsets(k)
        r = k // 2
        for iz, iy, ix in itertools.product(range(k), repeat=3):
            np.testing.assert_array_equal(offs[ix + k * iy + k * k * iz], [ix - r, iy - r, iz - r])
        np.testing.assert_array_equal(offs[k ** 3 // 2], [0, 0, 0])
    np.testing.assert_array_equal(V.kernel_offsets(3, 2), V.kernel_offsets(3) * 2)
    co = V.child_offsets(2)
    np.testing.assert_array_equal(co, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0],
                                       [0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1]])


@pytest.mark.parametrize("kernel_size,dilation,cap_extra", [(3, 1, 0), (3, 1, 37), (5, 1, 5), (3, 2, 3), (1, 1, 0)])
def test_kernel_map_matches_dict(kernel_size, dilation, cap_extra):
    rng = np.random.default_rng(kernel_size * 10 + dilation)
    p = scene(rng, 2500, centre=(-0.2, 0.1, 0.5))
    vox0 = _jvox(p, 0.01, 2500)
    cap = int(vox0.count) + cap_extra
    vox = _jvox(p, 0.01, cap)
    km = np.asarray(_jkmap(vox.coords, vox.valid, kernel_size, dilation))
    offs = V.kernel_offsets(kernel_size, dilation)
    n = int(vox.count)
    ref = kernel_map_ref(vox.coords, n, offs, cap)
    np.testing.assert_array_equal(km, ref)
    assert km.dtype == np.int32 and km.shape == (cap, kernel_size ** 3)
    np.testing.assert_array_equal(km[:n, kernel_size ** 3 // 2], np.arange(n))
    assert (km[n:] == cap).all()
    if kernel_size > 1:
        assert ((km[:n] < cap).sum(1) > 1).mean() > 0.5  # a surface: most voxels have neighbours
    # symmetry: offset k from i reaches j  <=>  offset -k from j reaches i
    k3 = kernel_size ** 3
    i, k = np.nonzero(km[:n] < cap)
    np.testing.assert_array_equal(km[km[i, k], k3 - 1 - k], i)


def test_kernel_map_span_edges():
    # voxels at the edges of the key span: offsets that leave it find nothing
    c = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 0], [1, 0, 0], [0, 0, V.SPAN - 1], [0, 1, V.SPAN - 1],
                  [V.SPAN - 1, V.SPAN - 1, V.SPAN - 1], [V.SPAN - 1, V.SPAN - 1, V.SPAN - 2]]) - 5
    order = np.lexsort((c[:, 2], c[:, 1], c[:, 0]))
    c = c[order].astype(np.int32)
    cap = 10
    coords = np.zeros((cap, 3), np.int32)
    coords[: len(c)] = c
    valid = np.arange(cap) < len(c)
    for k in (3, 5):
        km = np.asarray(_jkmap(coords, valid, k, 1))
        np.testing.assert_array_equal(km, kernel_map_ref(coords, len(c), V.kernel_offsets(k), cap))


def test_kernel_map_vmap_and_recompile():
    rng = np.random.default_rng(6)
    p = np.stack([scene(rng, 800) for _ in range(3)])
    vox = jax.jit(jax.vmap(lambda a: V.voxelize(a, 0.01, 800)))(p)
    traces = []

    def f(c, v):
        traces.append(1)
        return V.kernel_map(c, v, 3)

    jf = jax.jit(jax.vmap(f))
    out = np.asarray(jf(vox.coords, vox.valid))
    jf(vox.coords, vox.valid)
    assert len(traces) == 1
    for b in range(3):
        vb = _jvox(p[b], 0.01, 800)
        for name in ("coords", "point_to_voxel", "num_points", "count"):
            np.testing.assert_array_equal(np.asarray(getattr(vox, name)[b]), np.asarray(getattr(vb, name)))
        np.testing.assert_array_equal(out[b], np.asarray(_jkmap(vb.coords, vb.valid, 3, 1)))
    # leading batch dims on voxelize equal vmap
    direct = jax.jit(lambda a: V.voxelize(a, 0.01, 800))(p)
    np.testing.assert_array_equal(np.asarray(direct.point_to_voxel), np.asarray(vox.point_to_voxel))


# ---------------------------------------------------------------- down / up


@pytest.mark.parametrize("stride,centre", [(2, (0, 0, 0.6)), (2, (-0.4, -0.3, -0.1)), (3, (0, -0.2, 0.4))])
def test_downsample_and_upsample_maps(stride, centre):
    rng = np.random.default_rng(stride)
    p = scene(rng, 2500, centre)
    fine = _jvox(p, 0.005, 2500)
    nf = int(fine.count)
    fc = np.asarray(fine.coords)[:nf].astype(np.int64)
    coarse, children = _jdown(fine.coords, fine.valid, stride, None)
    cc = np.floor_divide(fc, stride)
    uniq = sorted({tuple(c) for c in cc})
    nc = len(uniq)
    assert int(coarse.count) == nc and int(coarse.overflow) == 0
    np.testing.assert_array_equal(np.asarray(coarse.coords)[:nc], np.array(uniq))
    slot = {c: i for i, c in enumerate(uniq)}
    parent_ref = np.full(2500, 2500, np.int64)
    parent_ref[:nf] = [slot[tuple(c)] for c in cc]
    np.testing.assert_array_equal(np.asarray(coarse.point_to_voxel), parent_ref)
    # children map against the dict of fine voxels
    fd = {tuple(c): i for i, c in enumerate(fc.tolist())}
    co = V.child_offsets(stride)
    ref = np.full((2500, stride ** 3), 2500, np.int64)
    for i, c in enumerate(uniq):
        for k, o in enumerate(co):
            ref[i, k] = fd.get(tuple(np.array(c) * stride + o), 2500)
    np.testing.assert_array_equal(np.asarray(children), ref)
    np.testing.assert_array_equal(np.asarray(coarse.num_points)[:nc], (ref[:nc] < 2500).sum(1))
    mean_ref = np.array([fc[parent_ref[:nf] == i].mean(0) for i in range(nc)])
    np.testing.assert_allclose(np.asarray(coarse.mean)[:nc], mean_ref, atol=1e-4)
    # upsample map: inverse of the children map
    parent, child = _jup(fine.coords, fine.valid, coarse.coords, coarse.valid, stride)
    parent, child = np.asarray(parent), np.asarray(child)
    np.testing.assert_array_equal(parent, np.asarray(coarse.point_to_voxel))
    np.testing.assert_array_equal(children[parent[:nf], child[:nf]], np.arange(nf))
    np.testing.assert_array_equal(np.asarray(coarse.coords)[parent[:nf]] * stride + co[child[:nf]], fc)
    assert (parent[nf:] == 2500).all() and (child[nf:] == stride ** 3).all()


def test_downsample_capacity_and_upsample_missing_parent():
    rng = np.random.default_rng(9)
    fine = _jvox(scene(rng, 1500), 0.005, 1500)
    coarse, children = _jdown(fine.coords, fine.valid, 2, 50)
    full, _ = _jdown(fine.coords, fine.valid, 2, None)
    assert int(coarse.count) == 50 and int(coarse.overflow) == int(full.count) - 50
    np.testing.assert_array_equal(np.asarray(coarse.coords), np.asarray(full.coords)[:50])
    parent, child = _jup(fine.coords, fine.valid, coarse.coords, coarse.valid, 2)
    lost = np.asarray(full.point_to_voxel) >= 50
    np.testing.assert_array_equal(np.asarray(parent) == 50, lost)
    np.testing.assert_array_equal(np.asarray(child) == 8, lost)
    assert (np.asarray(children)[:50] < 1500).any(1).all()


def test_downsample_any_order_and_empty():
    # downsample takes fine slots in any order (on the CPU its key sort is the
    # unstable one: equal keys are indistinguishable, so the result is the same)
    rng = np.random.default_rng(12)
    fine = _jvox(scene(rng, 3000), 0.005, 3000)
    nf = int(fine.count)
    perm = rng.permutation(3000)
    pc, pv = np.asarray(fine.coords)[perm], np.asarray(fine.valid)[perm]
    coarse, children = _jdown(pc, pv, 2, None)
    ref, ref_children = _jdown(fine.coords, fine.valid, 2, None)
    for name in ("coords", "valid", "count", "overflow", "num_points"):
        np.testing.assert_array_equal(np.asarray(getattr(coarse, name)), np.asarray(getattr(ref, name)), err_msg=name)
    np.testing.assert_allclose(np.asarray(coarse.mean), np.asarray(ref.mean), atol=1e-4)
    np.testing.assert_array_equal(np.asarray(coarse.point_to_voxel), np.asarray(ref.point_to_voxel)[perm])
    inv = np.argsort(perm)  # slot of fine voxel j of the sorted set in the permuted one
    rc = np.asarray(ref_children)
    np.testing.assert_array_equal(np.asarray(children), np.where(rc < 3000, inv[np.minimum(rc, 2999)], 3000))
    assert int(coarse.num_points.sum()) == nf
    # an empty fine set: no coarse voxel, sentinel children
    e, ech = V.downsample(np.zeros((0, 3), np.int32), np.zeros(0, bool), 2, 4)
    assert int(e.count) == 0 and not np.asarray(e.valid).any() and e.point_to_voxel.shape == (0,)
    np.testing.assert_array_equal(np.asarray(ech), np.zeros((4, 8), np.int32))


def test_sparse_conv_equals_dense_conv():
    # The maps implement a dense 3-D correlation restricted to occupied voxels.
    rng = np.random.default_rng(10)
    c = rng.integers(0, 6, size=(60, 3))
    c = np.unique(c, axis=0)
    n, cap = len(c), len(c) + 4
    coords = np.zeros((cap, 3), np.int32)
    coords[:n] = c
    valid = np.arange(cap) < n
    f = rng.normal(size=(cap + 1,)).astype(np.float64)
    f[n:] = 0
    w = rng.normal(size=27)
    km = np.asarray(_jkmap(coords, valid, 3, 1))
    sparse = (w[None, :] * f[km]).sum(1)[:n]
    dense = np.zeros((8, 8, 8))
    dense[tuple((c + 1).T)] = f[:n]
    offs = V.kernel_offsets(3)
    ref = [sum(w[k] * dense[tuple(ci + 1 + offs[k])] for k in range(27)) for ci in c]
    np.testing.assert_allclose(sparse, ref, atol=1e-12)
    # stride-2 kernel-2 conv: out(C) = sum_k w2[k] f(2C + child_k)
    coarse, children = _jdown(coords, valid, 2, None)
    w2 = rng.normal(size=8)
    nc = int(coarse.count)
    s2 = (w2[None, :] * f[np.asarray(children)]).sum(1)[:nc]
    ref2 = [sum(w2[k] * dense[tuple(2 * cc + 1 + V.child_offsets(2)[k])] for k in range(8))
            for cc in np.asarray(coarse.coords)[:nc]]
    np.testing.assert_allclose(s2, ref2, atol=1e-12)


# ---------------------------------------------------------------- errors


def test_bad_inputs():
    p = np.zeros((10, 3), np.float32)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        V.voxelize(np.zeros((10, 2), np.float32), 0.01, 8)
    with pytest.raises(TypeError, match="floating-point"):
        V.voxelize(np.zeros((10, 3), np.int32), 0.01, 8)
    for bad in (0, -0.01, np.nan):
        with pytest.raises(ValueError, match="voxel_size"):
            V.voxelize(p, bad, 8)
    with pytest.raises(ValueError, match="voxel_size"):
        V.voxelize(p, np.ones(2, np.float32), 8)
    for bad in (0, 2.5, None):
        with pytest.raises(ValueError, match="capacity"):
            V.voxelize(p, 0.01, bad)
    with pytest.raises(ValueError, match=r"mask.*\(10,\)"):
        V.voxelize(p, 0.01, 8, np.ones(3, bool))
    c = np.zeros((4, 3), np.int32)
    v = np.zeros(4, bool)
    with pytest.raises(TypeError, match="int32"):
        V.kernel_map(c.astype(np.float32), v)
    with pytest.raises(ValueError, match=r"\(C, 3\)"):
        V.kernel_map(np.zeros((4, 2), np.int32), v)
    with pytest.raises(ValueError, match=r"valid.*\(4,\)"):
        V.kernel_map(c, np.zeros(3, bool))
    with pytest.raises(ValueError, match="odd"):
        V.kernel_map(c, v, 2)
    with pytest.raises(ValueError, match="dilation"):
        V.kernel_map(c, v, 3, 0)
    unsorted = np.array([[1, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]], np.int32)
    with pytest.raises(ValueError, match="sorted"):
        V.kernel_map(unsorted, np.array([1, 1, 0, 0], bool))
    with pytest.raises(ValueError, match="valid slots first"):
        V.kernel_map(c, np.array([0, 1, 0, 0], bool))
    with pytest.raises(ValueError, match="spans"):
        V.kernel_map(np.array([[0, 0, 0], [0, 0, V.SPAN]], np.int32), np.ones(2, bool))
    with pytest.raises(ValueError, match="stride"):
        V.downsample(c, v, 0)
    with pytest.raises(ValueError, match="stride"):
        V.upsample_map(c, v, c, v, 1.5)


# ---------------------------------------------------------------- property


@settings(max_examples=25, deadline=None, derandomize=True)
@given(
    n=st.sampled_from([1, 40, 150]),  # few shapes: few compiles
    seed=st.integers(0, 2**31 - 1),
    vs=st.sampled_from([0.003, 0.01, 0.05]),
    spread=st.sampled_from([0.02, 0.3, 2.0]),
    cap_frac=st.sampled_from([0.3, 1.0]),
    p_valid=st.sampled_from([0.5, 1.0]),
)
def test_property_voxelize_and_kernel_map(n, seed, vs, spread, cap_frac, p_valid):
    rng = np.random.default_rng(seed)
    p = (rng.normal(size=(n, 3)) * spread).astype(np.float32)
    mask = rng.random(n) < p_valid
    cap = max(1, int(n * cap_frac))
    vox = _jvox(p, vs, cap, mask)
    ref = voxelize_ref(p, vs, cap, mask)
    assert_voxels_equal_ref(vox, ref, cap)
    km = np.asarray(_jkmap(vox.coords, vox.valid, 3, 1))
    np.testing.assert_array_equal(km, kernel_map_ref(vox.coords, ref["count"], V.kernel_offsets(3), cap))
