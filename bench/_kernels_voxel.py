"""Sparse voxel ops (jaxgrasp.kernels.voxel) against numpy and open3d.

Groups (paper size: N = 20,000 points, B = 4 clouds, 5 mm voxels, as the
MinkUNet14 backbone of GSNet / EconomicGrasp takes them):
  voxelize N @5mm             numpy (np.unique on packed keys, bincount,
                              add.at mean) | open3d VoxelGrid
                              .create_from_point_cloud (timing only) |
                              jaxgrasp voxelize (jit)
  voxelize 4xN @5mm           numpy loop over the clouds | jaxgrasp (jit, batched)
  kernel_map 3^3 / 5^3        numpy searchsorted of each offset's packed keys
                              into the sorted keys | jaxgrasp kernel_map (jit)
  downsample stride 2         numpy np.unique of floor(c / 2) keys + child map |
                              jaxgrasp downsample (jit) | the same with the set
                              stored at a capacity just above its voxel count

downsample stays slower than numpy on the CPU (2 cores, 2026-12-13: 0.98 ms vs
0.43 ms; 1.35 ms before the CPU-only unstable sort and the merged count/sum
scatter): it works on the 20,000 static slots where numpy sees the 7,092 voxels
(at capacity 7,168 it takes ~0.54 ms), and its ~40 small XLA:CPU kernels cost
~20 us each whatever their size; the key sort alone is 0.26 ms.
2026-12-13, second try (not kept; 2 shared cores, medians of 200 calls): a
CPU-only path that packs the fine slot into the sort key (parent coordinates
in only the bits the set's extent needs, plus the slot's bits: 30 bits for
this set, lax.cond to the general path when more than 31 are needed) drops
the 0.3 ms binary search and gives bit-identical outputs, but measured
1.04-1.10 ms against 1.07-1.17 ms for the current path in the same runs
(numpy 0.43-0.50): within noise, and its cond would turn into "run both"
under vmap. The floors on XLA:CPU at 20,000 slots: a single-operand int32
sort costs ~8 ns per element even on sorted input (0.17 ms; nearly sorted
0.26 ms), any sort carrying a payload (two operands, complex64, top_k,
argsort) 1.9-2.8 ms, a scatter ~4 ns per update (three or four are needed:
parents, children, coarse keys, sums), jnp.cumsum 0.13 ms (matmul prefix
sums 0.06 ms alone, no gain in context). Beating numpy here would need the
static slots gone (a capacity near the voxel count).

Checks (exact, integer results): voxel coordinates, point -> voxel slots,
per-voxel counts (means within 1e-6 m); kernel and child maps entry by entry.
"""

from __future__ import annotations

import jax
import numpy as np

from _harness import Case, max_abs_diff, tabletop_clouds
from jaxgrasp.kernels import voxel as V

try:
    import open3d as o3d
except Exception:  # the GPU machine has no open3d
    o3d = None

VOXEL = 0.005
_MEAN_ATOL = 1e-6


_clouds = tabletop_clouds


# ----------------------------------------------------------------- numpy baselines


def _np_keys(q):
    q = q.astype(np.int64)
    rel = q - q.min(0)
    return (rel[:, 0] << 42) | (rel[:, 1] << 21) | rel[:, 2]


def np_voxelize(p: np.ndarray, vs: float):
    """-> coords (V, 3) lexicographic, point -> voxel (N,), counts (V,), mean (V, 3)."""
    q = np.floor(p / np.float32(vs)).astype(np.int64)
    _, first, inv, cnt = np.unique(_np_keys(q), return_index=True, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    sums = np.zeros((len(cnt), 3))
    np.add.at(sums, inv, p)
    return q[first], inv, cnt, sums / cnt[:, None]


def np_kernel_map(coords: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(V, 3) sorted unique coords -> (V, K) neighbour slots, V = absent."""
    n = len(coords)
    base = coords.min(0) - np.abs(offsets).max()  # keep shifted coordinates non-negative
    keys = _pack64(coords - base)
    out = np.empty((n, len(offsets)), np.int64)
    for k, o in enumerate(offsets):
        q = _pack64(coords + o - base)
        pos = np.searchsorted(keys, q)
        hit = keys[np.minimum(pos, n - 1)] == q
        out[:, k] = np.where(hit, pos, n)
    return out


def _pack64(rel):
    return (rel[:, 0].astype(np.int64) << 42) | (rel[:, 1].astype(np.int64) << 21) | rel[:, 2].astype(np.int64)


def np_downsample(coords: np.ndarray, s: int = 2):
    """-> coarse coords (Vc, 3), parent (V,), children (Vc, s^3) with V = absent."""
    par = np.floor_divide(coords, s)
    _, first, inv = np.unique(_np_keys(par), return_index=True, return_inverse=True)
    inv = inv.ravel()
    co = coords - s * par
    child = co[:, 0] + s * co[:, 1] + s * s * co[:, 2]
    children = np.full((len(first), s ** 3), len(coords), np.int64)
    children[inv, child] = np.arange(len(coords))
    return par[first], inv, children


# ----------------------------------------------------------------- cases


def cases(small: bool = False) -> list[Case]:
    n = 20_000 if not small else 2_000
    b = 4
    pts = _clouds(b, n)
    p0 = pts[0]
    out: list[Case] = []

    # voxelize, one cloud
    group = f"voxelize N={n} @{VOXEL * 1e3:g}mm"
    out.append(Case(group, "numpy np.unique", lambda: np_voxelize(p0, VOXEL), n))
    if o3d is not None:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p0.astype(np.float64)))
        out.append(Case(group, "open3d VoxelGrid.create_from_point_cloud (timing only)",
                        lambda: o3d.geometry.VoxelGrid.create_from_point_cloud(pc, VOXEL), n))
    vox1 = jax.jit(lambda p: V.voxelize(p, VOXEL, n))
    pj = jax.device_put(p0)
    got = vox1(pj)
    rc, rinv, rcnt, rmean = np_voxelize(p0, VOXEL)
    nv = len(rc)
    ok = (int(got.count) == nv and (np.asarray(got.coords)[:nv] == rc).all()
          and (np.asarray(got.point_to_voxel) == rinv).all() and (np.asarray(got.num_points)[:nv] == rcnt).all())
    err = max_abs_diff(np.asarray(got.mean)[:nv], rmean)
    print(f"check voxelize N={n}: {nv} voxels, coords/slots/counts {'equal' if ok else 'DIFFER'}, mean max err {err:.2e} m")
    assert ok and err < _MEAN_ATOL
    out.append(Case(group, "jaxgrasp voxelize (jit)", lambda: vox1(pj), n))

    # voxelize, batch of 4
    group = f"voxelize {b}x{n} @{VOXEL * 1e3:g}mm"
    out.append(Case(group, "numpy np.unique (loop)", lambda: [np_voxelize(p, VOXEL) for p in pts], b * n))
    vox4 = jax.jit(lambda p: V.voxelize(p, VOXEL, n))
    pj4 = jax.device_put(pts)
    got4 = vox4(pj4)
    same = 0
    for i in range(b):
        rc_i, rinv_i, _, _ = np_voxelize(pts[i], VOXEL)
        same += int(int(got4.count[i]) == len(rc_i) and (np.asarray(got4.point_to_voxel[i]) == rinv_i).all()
                    and (np.asarray(got4.coords[i])[: len(rc_i)] == rc_i).all())
    print(f"check voxelize {b}x{n}: clouds equal {same}/{b}")
    assert same == b
    out.append(Case(group, "jaxgrasp voxelize (jit, batched)", lambda: vox4(pj4), b * n))

    # kernel maps on the voxels of cloud 0
    coords, valid = got.coords, got.valid
    for k in (3, 5):
        group = f"kernel_map {k}^3 on {nv} voxels (capacity {n})"
        offs = V.kernel_offsets(k)
        out.append(Case(group, "numpy searchsorted per offset", lambda offs=offs: np_kernel_map(rc, offs), nv))
        km = jax.jit(lambda c, v, k=k: V.kernel_map(c, v, k))
        ref = np_kernel_map(rc, offs)
        gk = np.asarray(km(coords, valid))[:nv]
        gk = np.where(gk == n, nv, gk)
        ok = (gk == ref).all()
        print(f"check kernel_map {k}^3: entries {'equal' if ok else 'DIFFER'} ({int((ref < nv).sum())} neighbours)")
        assert ok
        out.append(Case(group, "jaxgrasp kernel_map (jit)", lambda km=km: km(coords, valid), nv))

    # stride-2 downsample + child map
    group = f"downsample stride 2 on {nv} voxels"
    out.append(Case(group, "numpy np.unique + child map", lambda: np_downsample(rc), nv))
    ds = jax.jit(lambda c, v: V.downsample(c, v, 2))
    coarse, children = ds(coords, valid)
    dc, dpar, dch = np_downsample(rc)
    ncv = len(dc)
    gch = np.asarray(children)[:ncv]
    gch = np.where(gch == n, nv, gch)
    ok = (int(coarse.count) == ncv and (np.asarray(coarse.coords)[:ncv] == dc).all()
          and (np.asarray(coarse.point_to_voxel)[:nv] == dpar).all() and (gch == dch).all())
    print(f"check downsample: {ncv} coarse voxels, coords/parents/children {'equal' if ok else 'DIFFER'}")
    assert ok
    out.append(Case(group, "jaxgrasp downsample (jit)", lambda: ds(coords, valid), nv))
    # the same set stored at a capacity just above its count: what the static capacity costs
    cap_t = -(-nv // 256) * 256
    tight = jax.jit(lambda p: V.voxelize(p, VOXEL, cap_t))(pj)
    ct, cht = ds(tight.coords, tight.valid)
    ok = (int(ct.count) == ncv and (np.asarray(ct.coords)[:ncv] == dc).all()
          and (np.asarray(ct.point_to_voxel)[:nv] == dpar).all() and (np.where(np.asarray(cht)[:ncv] == cap_t, nv, np.asarray(cht)[:ncv]) == dch).all())
    print(f"check downsample at capacity {cap_t}: coords/parents/children {'equal' if ok else 'DIFFER'}")
    assert ok
    out.append(Case(group, f"jaxgrasp downsample (jit), set stored at capacity {cap_t}", lambda: ds(tight.coords, tight.valid), nv))
    return out
