"""Neighbourhood queries (jaxgrasp.kernels.grouping) against numpy, open3d and naive JAX.

Groups (B clouds of N points, M centres each; paper size B=4, N=20,000, M=1,024):
  ball_query K=64 r=0.05 (index order)   numpy | open3d radius search | naive JAX | jaxgrasp
  ball_query K=64 r=0.05 (nearest)       numpy | open3d hybrid search | naive JAX |
                                         [CPU: jaxgrasp brute-force form] | jaxgrasp
  cylinder_query K=16 r=0.05 h(-0.02,0.04)  numpy | naive JAX | jaxgrasp
  multi-scale cylinder (MSGeoGrasp)     numpy | jaxgrasp 4 x cylinder_query | jaxgrasp multi-scale
  knn k=16                              numpy | open3d KDTreeFlann knn | naive JAX |
                                         [CPU: jaxgrasp brute-force form] | jaxgrasp

numpy baselines are vectorised over chunks of 64 centres (partition + sort of the
chunk's (64, N) keys). open3d cases build the KD-tree of each cloud inside the timed
call (a new cloud every frame) and query one centre at a time from Python.
naive JAX: index order by cumsum of the (M, N) hit mask + searchsorted per slot;
nearest / knn by lax.top_k over the full (M, N) distance rows.
On the CPU, knn and nearest ball queries prune (Morton-sorted blocks, see
kernels/grouping.py); "jaxgrasp brute-force form" is their GPU branch run on the CPU
(checked equal bit for bit). Seen 2026-12-13 on this 2-core CPU (jax 0.9.2, best of
5 rounds, other jobs running): knn k=16 12.3 ms (brute-force form 70, open3d 32.6),
ball K=64 nearest 21.9 ms (brute-force form 173, open3d 51.4).

Run alone for GPU work: `PYTHONPATH=.:bench python bench/_kernels_grouping.py [--small]
[--with-numpy]` checks, then prints pipelined timings (50 calls in flight, hiding
the host sync latency) of the JAX cases and of the op's stages.
Seen 2026-12-13 on an H100 (jax 0.11.2, pipelined ms, B=4 N=20,000 M=1,024):
ball K=64 index 0.175 (naive 0.20), ball K=64 nearest 0.84 (naive 5.7), cylinder
K=16 0.225 (naive 3.0), multi-scale 0.42 (4 x cylinder_query 0.44), knn k=16 0.36
(naive 3.3). pointnet2's CUDA ops on an H200, for reference: cylinder K=16 3.6,
ball K=64 5.1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from _harness import Case, max_abs_diff
from jaxgrasp.kernels import grouping as G

try:
    import open3d as o3d
except Exception:  # the GPU machine has no open3d
    o3d = None

RADIUS, K_BALL = 0.05, 64
K_CYL, HMIN, HMAX = 16, -0.02, 0.04
MS_RADII, MS_K = (0.0125, 0.025, 0.0375, 0.05), (16, 24, 24, 32)
K_KNN = 16
_CHUNK = 64


# ----------------------------------------------------------------- inputs


def _scene(b, n, m, seed=0):
    """B clouds: a 0.5 m x 0.5 m table-top slab with objects (points in depth-image
    like runs), centres on the cloud, random gripper-like rotations."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-0.25, 0.25, (b, n, 3)).astype(np.float32)
    pts[..., 2] *= 0.2
    order = np.argsort(np.round(pts[..., 1] / 0.01) * 10 + pts[..., 0], axis=1)  # rows, like a depth scan
    pts = np.take_along_axis(pts, order[..., None], 1)
    ctr = np.stack([p[rng.choice(n, m, replace=False)] for p in pts])
    q, r = np.linalg.qr(rng.normal(size=(b, m, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=-2, axis2=-1))[..., None, :]
    return pts, ctr, q.astype(np.float32)


# ----------------------------------------------------------------- numpy baselines


def _np_sq(p, c):
    d0, d1, d2 = (p[None, :, i] - c[:, i, None] for i in range(3))
    return d0 * d0 + d1 * d1 + d2 * d2


def _np_local(p, c, rot):
    d = [p[None, :, i] - c[:, i, None] for i in range(3)]
    ax = [d[0] * rot[:, 0, j, None] + d[1] * rot[:, 1, j, None] + d[2] * rot[:, 2, j, None] for j in range(3)]
    return ax[0], ax[1] * ax[1] + ax[2] * ax[2]


def _np_select(hit, d2, k, order):
    """(C, N) hits -> (C, k) indices (pointnet2 padding), counts."""
    n = hit.shape[1]
    total = hit.sum(1)
    if order == "index":
        key = np.where(hit, np.arange(n), n)
        sel = np.sort(np.partition(key, k - 1, axis=1)[:, :k] if k < n else key, axis=1)[:, :k]
    else:
        key = np.where(hit, d2, np.inf)
        part = np.argpartition(key, k - 1, axis=1)[:, :k] if k < n else np.broadcast_to(np.arange(n), key.shape)
        pk = np.take_along_axis(key, part, 1)
        o = np.lexsort((part, pk), axis=1)
        sel = np.take_along_axis(part, o, 1)[:, :k]
    real = np.arange(k)[None] < total[:, None]
    first = np.where(total[:, None] > 0, sel[:, :1], 0)
    return np.where(real, sel, first), np.minimum(total, k)


def np_ball(pts, ctr, r, k, order):
    r2 = np.float32(r) * np.float32(r)
    out = []
    for p, cs in zip(pts, ctr):
        parts = []
        for s in range(0, len(cs), _CHUNK):
            d2 = _np_sq(p, cs[s : s + _CHUNK])
            parts.append(_np_select(d2 < r2, d2, k, order))
        out.append((np.concatenate([a for a, _ in parts]), np.concatenate([b for _, b in parts])))
    return np.stack([a for a, _ in out]), np.stack([b for _, b in out])


def np_cylinders(pts, ctr, rot, radii, ks, order="index"):
    res = [[] for _ in radii]
    for p, cs, rs in zip(pts, ctr, rot):
        parts = [[] for _ in radii]
        for s in range(0, len(cs), _CHUNK):
            lx, rho2 = _np_local(p, cs[s : s + _CHUNK], rs[s : s + _CHUNK])
            inside_h = (lx > np.float32(HMIN)) & (lx < np.float32(HMAX))
            d2 = _np_sq(p, cs[s : s + _CHUNK]) if order == "nearest" else None
            for i, (r, k) in enumerate(zip(radii, ks)):
                parts[i].append(_np_select(inside_h & (rho2 < np.float32(r) * np.float32(r)), d2, k, order))
        for i in range(len(radii)):
            res[i].append((np.concatenate([a for a, _ in parts[i]]), np.concatenate([b for _, b in parts[i]])))
    return [(np.stack([a for a, _ in r]), np.stack([b for _, b in r])) for r in res]


def np_knn(pts, ctr, k):
    out_d, out_i = [], []
    for p, cs in zip(pts, ctr):
        dd, ii = [], []
        for s in range(0, len(cs), _CHUNK):
            d2 = _np_sq(p, cs[s : s + _CHUNK])
            part = np.argpartition(d2, k - 1, axis=1)[:, :k]
            pk = np.take_along_axis(d2, part, 1)
            o = np.lexsort((part, pk), axis=1)
            ii.append(np.take_along_axis(part, o, 1))
            dd.append(np.take_along_axis(pk, o, 1))
        out_d.append(np.concatenate(dd))
        out_i.append(np.concatenate(ii))
    return np.stack(out_d), np.stack(out_i)


# ----------------------------------------------------------------- open3d


def _trees(pts):
    trees = []
    for p in pts:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.astype(np.float64)))
        trees.append(o3d.geometry.KDTreeFlann(pcd))
    return trees


def o3d_radius_first(pts, ctr, r, k):
    out = []
    for tree, cs in zip(_trees(pts), ctr.astype(np.float64)):
        rows = []
        for c in cs:
            _, idx, _ = tree.search_radius_vector_3d(c, r)
            rows.append(np.sort(np.asarray(idx))[:k])
        out.append(rows)
    return out


def o3d_hybrid(pts, ctr, r, k):
    out = []
    for tree, cs in zip(_trees(pts), ctr.astype(np.float64)):
        out.append([np.asarray(tree.search_hybrid_vector_3d(c, r, k)[1]) for c in cs])
    return out


def o3d_knn(pts, ctr, k):
    out = []
    for tree, cs in zip(_trees(pts), ctr.astype(np.float64)):
        out.append([np.asarray(tree.search_knn_vector_3d(c, k)[1]) for c in cs])
    return out


# ----------------------------------------------------------------- naive JAX


def _naive_first_k(hit, k):
    cs = jnp.cumsum(hit, axis=1, dtype=jnp.int32)
    t = jnp.arange(1, k + 1, dtype=jnp.int32)
    idx = jax.vmap(lambda c: jnp.searchsorted(c, t, side="left", method="scan_unrolled"))(cs).astype(jnp.int32)
    total = cs[:, -1]
    idx = jnp.where(t[None] <= total[:, None], idx, jnp.where(total[:, None] > 0, idx[:, :1], 0))
    return idx, jnp.minimum(total, k)


def _naive_d2(p, c):
    d = p[None] - c[:, None]
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]


def naive_ball_index(p, c):
    return _naive_first_k(_naive_d2(p, c) < RADIUS * RADIUS, K_BALL)


def naive_ball_nearest(p, c):
    d2 = _naive_d2(p, c)
    hit = d2 < RADIUS * RADIUS
    _, idx = lax.top_k(-jnp.where(hit, d2, jnp.inf), K_BALL)
    total = jnp.sum(hit, 1)
    real = jnp.arange(K_BALL)[None] < total[:, None]
    return jnp.where(real, idx, jnp.where(total[:, None] > 0, idx[:, :1], 0)), jnp.minimum(total, K_BALL)


def naive_cyl_index(p, c, rot):
    d = p[None] - c[:, None]
    loc = jnp.einsum("mni,mij->mnj", d, rot, precision=lax.Precision.HIGHEST)  # GPU default is TF32
    hit = (loc[..., 1] ** 2 + loc[..., 2] ** 2 < RADIUS * RADIUS) & (loc[..., 0] > HMIN) & (loc[..., 0] < HMAX)
    return _naive_first_k(hit, K_CYL)


def naive_knn(p, c):
    neg, idx = lax.top_k(-_naive_d2(p, c), K_KNN)
    return -neg, idx


# ----------------------------------------------------------------- jaxgrasp's brute-force form
# The GPU branch of knn / order="nearest" (one pass over all pairs + top_k), forced on
# any backend: on the CPU the ops prune instead (same results); this shows the gap.


def brute_knn(p, c):
    coords, valid, w = G._pad_points(p, None, K_KNN)
    sq, idx = G._knn_brute(c, coords, valid, w, K_KNN)
    real = sq < jnp.inf
    return G.Knn(jnp.where(real, sq, jnp.inf), jnp.where(real, idx, p.shape[0]).astype(jnp.int32))


def brute_ball_nearest(p, c):
    coords, valid, w = G._pad_points(p, None, K_BALL)
    return G._finish(*G._ball_nearest_brute(coords, valid, w, c, jnp.float32(RADIUS) * jnp.float32(RADIUS), K_BALL), K_BALL)


# ----------------------------------------------------------------- cases


def _check(name, ok, detail="", strict=True):
    print(f"check {name}: {'OK' if ok else 'MISMATCH'} {detail}")
    assert ok or not strict, f"{name}: {detail}"


def _boundary_rows(a_idx, b_idx):
    return int(np.sum(np.any(np.asarray(a_idx) != np.asarray(b_idx), axis=-1)))


def cases(small: bool = False) -> list[Case]:
    b, n, m = (1, 2000, 128) if small else (4, 20000, 1024)
    pts, ctr, rot = _scene(b, n, m)
    P, C, R = (jnp.asarray(x) for x in (pts, ctr, rot))
    q = b * m
    out: list[Case] = []

    ball_i = jax.jit(jax.vmap(lambda p, c: G.ball_query(p, c, RADIUS, K_BALL)))
    ball_n = jax.jit(jax.vmap(lambda p, c: G.ball_query(p, c, RADIUS, K_BALL, order="nearest")))
    cyl = jax.jit(jax.vmap(lambda p, c, r: G.cylinder_query(p, c, r, RADIUS, HMIN, HMAX, K_CYL)))
    cyls = jax.jit(jax.vmap(lambda p, c, r: tuple(G.cylinder_query(p, c, r, rr, HMIN, HMAX, kk) for rr, kk in zip(MS_RADII, MS_K))))
    ms = jax.jit(jax.vmap(lambda p, c, r: G.multi_scale_cylinder_query(p, c, r, MS_RADII, MS_K, HMIN, HMAX)))
    kn = jax.jit(jax.vmap(lambda p, c: G.knn(c, p, K_KNN)))
    nv_bi, nv_bn, nv_ci, nv_kn = (jax.jit(jax.vmap(f)) for f in (naive_ball_index, naive_ball_nearest, naive_cyl_index, naive_knn))
    bf_bn, bf_kn = jax.jit(jax.vmap(brute_ball_nearest)), jax.jit(jax.vmap(brute_knn))
    cpu = jax.default_backend() == "cpu"  # where the ops prune, so the brute-force form differs

    # ---- ball query, index order
    g = f"ball_query K={K_BALL} r={RADIUS} index B={b} N={n} M={m}"
    ref = np_ball(pts, ctr, RADIUS, K_BALL, "index")
    res = ball_i(P, C)
    _check(g + " jaxgrasp == numpy", np.array_equal(res.indices, ref[0]) and np.array_equal(res.counts, ref[1]))
    nv = nv_bi(P, C)
    _check(g + " naive JAX == numpy", np.array_equal(nv[0], ref[0]))
    out.append(Case(g, "numpy (chunked partition)", lambda: np_ball(pts, ctr, RADIUS, K_BALL, "index"), q))
    if o3d is not None:
        o = o3d_radius_first(pts, ctr, RADIUS, K_BALL)
        cnt = np.asarray(res.counts)
        bad = sum(not np.array_equal(o[i][j], np.asarray(res.indices)[i, j, : cnt[i, j]]) for i in range(b) for j in range(m))
        _check(g + " open3d radius (first K by index) == jaxgrasp", bad <= max(1, q // 1000), f"({bad} of {q} rows differ: float64 boundary)")
        out.append(Case(g, "open3d KDTree radius, per query", lambda: o3d_radius_first(pts, ctr, RADIUS, K_BALL), q))
    out.append(Case(g, "naive JAX (cumsum + searchsorted)", lambda: nv_bi(P, C), q))
    out.append(Case(g, "jaxgrasp jit", lambda: ball_i(P, C), q))

    # ---- ball query, nearest order
    g = f"ball_query K={K_BALL} r={RADIUS} nearest B={b} N={n} M={m}"
    ref = np_ball(pts, ctr, RADIUS, K_BALL, "nearest")
    res = ball_n(P, C)
    _check(g + " jaxgrasp == numpy", np.array_equal(res.indices, ref[0]) and np.array_equal(res.counts, ref[1]))
    _check(g + " naive JAX == numpy", np.array_equal(nv_bn(P, C)[0], ref[0]))
    out.append(Case(g, "numpy (chunked argpartition)", lambda: np_ball(pts, ctr, RADIUS, K_BALL, "nearest"), q))
    if o3d is not None:
        o = o3d_hybrid(pts, ctr, RADIUS, K_BALL)
        cnt = np.asarray(res.counts)
        bad = sum(set(o[i][j].tolist()) != set(np.asarray(res.indices)[i, j, : cnt[i, j]].tolist()) for i in range(b) for j in range(m))
        _check(g + " open3d hybrid (set) == jaxgrasp", bad <= max(1, q // 1000), f"({bad} of {q} rows differ: float64 boundary)")
        out.append(Case(g, "open3d KDTree hybrid, per query", lambda: o3d_hybrid(pts, ctr, RADIUS, K_BALL), q))
    out.append(Case(g, "naive JAX (full-row top_k)", lambda: nv_bn(P, C), q))
    if cpu:
        bf = bf_bn(P, C)
        _check(g + " jaxgrasp (pruned) == its brute-force form", all(np.array_equal(x, y) for x, y in zip(res, bf)), "(bit for bit)")
        out.append(Case(g, "jaxgrasp brute-force form (the GPU branch) jit", lambda: bf_bn(P, C), q))
    out.append(Case(g, "jaxgrasp jit", lambda: ball_n(P, C), q))

    # ---- cylinder query
    g = f"cylinder_query K={K_CYL} r={RADIUS} h=({HMIN},{HMAX}) B={b} N={n} M={m}"
    ref = np_cylinders(pts, ctr, rot, (RADIUS,), (K_CYL,))[0]
    res = cyl(P, C, R)
    diff = _boundary_rows(res.indices, ref[0])
    _check(g + " jaxgrasp == numpy", diff == 0 and np.array_equal(res.counts, ref[1]), f"({diff} rows differ)")
    diff = _boundary_rows(nv_ci(P, C, R)[0], ref[0])
    _check(g + " naive JAX ~= numpy", diff <= max(1, q // 1000), f"({diff} of {q} rows differ: einsum rounding at the boundary)", strict=False)
    out.append(Case(g, "numpy (chunked partition)", lambda: np_cylinders(pts, ctr, rot, (RADIUS,), (K_CYL,)), q))
    out.append(Case(g, "naive JAX (cumsum + searchsorted)", lambda: nv_ci(P, C, R), q))
    out.append(Case(g, "jaxgrasp jit", lambda: cyl(P, C, R), q))

    # ---- multi-scale cylinder
    g = f"multi_scale_cylinder_query r={MS_RADII} K={MS_K} B={b} N={n} M={m}"
    refs = np_cylinders(pts, ctr, rot, MS_RADII, MS_K)
    res = ms(P, C, R)
    one = cyls(P, C, R)
    ok = all(np.array_equal(a.indices, r[0]) and np.array_equal(a.counts, r[1]) for a, r in zip(res, refs))
    _check(g + " jaxgrasp == numpy", ok)
    _check(g + " multi-scale == 4 x cylinder_query", all(np.array_equal(a.indices, c.indices) for a, c in zip(res, one)))
    out.append(Case(g, "numpy (chunked, local coords once)", lambda: np_cylinders(pts, ctr, rot, MS_RADII, MS_K), q))
    out.append(Case(g, "jaxgrasp 4 x cylinder_query", lambda: cyls(P, C, R), q))
    out.append(Case(g, "jaxgrasp multi_scale jit", lambda: ms(P, C, R), q))

    # ---- knn
    g = f"knn k={K_KNN} B={b} N={n} M={m}"
    ref_d, ref_i = np_knn(pts, ctr, K_KNN)
    res = kn(P, C)
    _check(g + " jaxgrasp == numpy", np.array_equal(res.indices, ref_i), f"max |d2 diff| {max_abs_diff(res.sq_dists, ref_d):.2e}")
    nvd, nvi = nv_kn(P, C)
    _check(g + " naive JAX == numpy", np.array_equal(nvi, ref_i))
    out.append(Case(g, "numpy (chunked argpartition)", lambda: np_knn(pts, ctr, K_KNN), q))
    if o3d is not None:
        o = o3d_knn(pts, ctr, K_KNN)
        bad = sum(set(o[i][j].tolist()) != set(np.asarray(res.indices)[i, j].tolist()) for i in range(b) for j in range(m))
        _check(g + " open3d knn (set) == jaxgrasp", bad <= max(1, q // 1000), f"({bad} of {q} rows differ: float64 near-ties)")
        out.append(Case(g, "open3d KDTree knn, per query", lambda: o3d_knn(pts, ctr, K_KNN), q))
    out.append(Case(g, "naive JAX (full-row top_k)", lambda: nv_kn(P, C), q))
    if cpu:
        bf = bf_kn(P, C)
        _check(g + " jaxgrasp (pruned) == its brute-force form", all(np.array_equal(x, y) for x, y in zip(res, bf)), "(bit for bit)")
        out.append(Case(g, "jaxgrasp brute-force form (the GPU branch) jit", lambda: bf_kn(P, C), q))
    out.append(Case(g, "jaxgrasp jit", lambda: kn(P, C), q))
    return out


# ----------------------------------------------------------------- device diagnostics


def _pipelined_ms(fn, n=50):
    """Mean ms per call with n calls in flight (hides the host sync latency)."""
    import time

    jax.block_until_ready(fn())
    t0 = time.perf_counter()
    for _ in range(n):
        r = fn()
    jax.block_until_ready(r)
    return (time.perf_counter() - t0) / n * 1e3


def diagnostics(small: bool = False, skip_numpy: bool = True) -> None:
    """Pipelined timings of the JAX cases and of the op's stages (for GPU work).

    python bench/_kernels_grouping.py [--small] [--with-numpy]
    """
    import _harness

    cs = cases(small)
    if not skip_numpy:
        _harness.run_cases(cs)
    print(f"# pipelined (50 calls in flight), {_harness.device_description()}")
    for c in cs:
        if c.impl.startswith(("numpy", "open3d")):
            continue
        print(f"| {c.group} | {c.impl} | {_pipelined_ms(c.fn):.3f} ms |")
    b, n, m = (1, 2000, 128) if small else (4, 20000, 1024)
    pts, ctr, _ = _scene(b, n, m)
    P, C = jnp.asarray(pts), jnp.asarray(ctr)

    def words_of(p, c):
        coords, valid, w = G._pad_points(p, None)
        _, hit = G._ball_keys(coords, valid, c, RADIUS * RADIUS)
        return G._pack(hit, w)

    def block_min_of(p, c):
        coords, valid, w = G._pad_points(p, None)
        d2, hit = G._ball_keys(coords, valid, c, RADIUS * RADIUS)
        return G._block_mins((hit,), d2, w)[0]

    def count_long(p, c):
        coords, valid, w = G._pad_points(p, None)
        _, hit = G._ball_keys(coords, valid, c, RADIUS * RADIUS)
        return jnp.sum(hit, axis=1, dtype=jnp.int32)

    def ms_words(p, c, r):
        coords, valid, w = G._pad_points(p, None)
        px, py, pz = (a[None, :] for a in coords)
        lx, rho2 = G._local(px, py, pz, c, r)
        inside_h = (lx > HMIN) & (lx < HMAX)
        return G._pack_many(tuple(inside_h & (rho2 < rr * rr) for rr in MS_RADII), w)

    wf = jax.jit(jax.vmap(words_of))
    words = wf(P, C)
    bm = jax.jit(jax.vmap(block_min_of))(P, C)
    stages = {
        "x + 1 (dispatch floor)": (jax.jit(lambda x: x + 1), (P[:, :8],)),
        "pack hit bits (one fused pass)": (wf, (P, C)),
        "multi-scale pack, 4 scales (one pass)": (jax.jit(jax.vmap(ms_words)), (P, C, jnp.asarray(_scene(b, n, m)[2]))),
        "long bool sum over N (for contrast)": (jax.jit(jax.vmap(count_long)), (P, C)),
        "first_k K=64 from words": (jax.jit(jax.vmap(lambda w: G._first_k(w, 64))), (words,)),
        "first_k K=16 from words": (jax.jit(jax.vmap(lambda w: G._first_k(w, 16))), (words,)),
        "cumsum of popcounts": (jax.jit(jax.vmap(lambda w: jnp.cumsum(lax.population_count(w).astype(jnp.int32), axis=1))), (words,)),
        "block min (one fused pass)": (jax.jit(jax.vmap(block_min_of)), (P, C)),
        "top_k over block minima k=64": (jax.jit(jax.vmap(lambda x: lax.top_k(-x, min(64, x.shape[-1])))), (bm,)),
        "top_k over block minima k=16": (jax.jit(jax.vmap(lambda x: lax.top_k(-x, min(16, x.shape[-1])))), (bm,)),
    }
    for name, (f, a) in stages.items():
        print(f"| stage | {name} | {_pipelined_ms(lambda: f(*a)):.3f} ms |")


if __name__ == "__main__":
    import os
    import sys

    sys.path[:0] = [os.path.dirname(os.path.abspath(__file__)), os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")]
    diagnostics(small="--small" in sys.argv, skip_numpy="--with-numpy" not in sys.argv)

