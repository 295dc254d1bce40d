"""Farthest point sampling (jaxgrasp.kernels.sampling) against numpy and open3d.

Group (paper size B=4 clouds, N=20,000 points, M=1,024 samples):
  FPS B x N -> M    numpy loop (vectorised over the batch) | open3d
                    PointCloud.farthest_point_down_sample (one cloud at a
                    time) | jaxgrasp farthest_point_sample (jit)

Group (GPU only, skipped elsewhere), same sizes:
  FPS Pallas        jaxgrasp farthest_point_sample (jnp, jit) | the Pallas
                    Triton kernel (sampling_pallas) with its default
                    parameters | with square="asm" | with prune=True (the
                    spatially pruned kernel: Morton-sorted chunks, only the
                    chunks the last pick can change are swept). With
                    JAXGRASP_FPS_SWEEP=1 also a sweep of kernel parameters
                    (num_warps, block, reg_chunks, coord_chunks; pruned:
                    block 512/1024/2048 x num_warps 4/8/16, square max/asm);
                    a sweep point that fails to compile is reported and
                    skipped.

Checks: jaxgrasp indices equal the numpy loop's exactly (same float32
arithmetic and tie rule); every Pallas variant equals the jnp op and the
numpy loop exactly (indices and counts). open3d starts elsewhere and returns points, not
indices, so for it the check is the coverage radius (largest distance from a
cloud point to its nearest sample): the two greedy samplings must agree
within 10 %.
"""

from __future__ import annotations

import functools
import inspect
import os

import jax
import numpy as np

from _harness import Case, tabletop_clouds
from jaxgrasp.kernels.sampling import farthest_point_sample

try:
    import open3d as o3d
except Exception:  # the GPU machine has no open3d
    o3d = None

try:
    from scipy.spatial import cKDTree
except Exception:
    cKDTree = None


_clouds = tabletop_clouds


def np_fps(points: np.ndarray, m: int) -> np.ndarray:
    """(B, N, 3) -> (B, m) indices; start at index 0, ties to the lowest index,
    float32 ((dx*dx + dy*dy) + dz*dz): the documented reference."""
    p = np.asarray(points, np.float32)
    b, n, _ = p.shape
    rows = np.arange(b)
    idx = np.zeros((b, m), np.int64)
    mind = np.full((b, n), np.inf, np.float32)
    last = np.zeros(b, np.int64)
    picked = np.zeros((b, n), bool)
    picked[:, 0] = True
    for i in range(1, m):
        d = p - p[rows, last][:, None, :]
        dd = (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2]
        np.minimum(mind, dd, out=mind)
        last = np.argmax(np.where(picked, np.float32(-1), mind), axis=1)
        picked[rows, last] = True
        idx[:, i] = last
    return idx


def _coverage(points, samples):
    if cKDTree is not None:
        return float(cKDTree(samples).query(points)[0].max())
    d = ((points[:, None, :] - samples[None, :, :]) ** 2).sum(-1)
    return float(np.sqrt(d.min(1).max()))


def cases(small: bool = False) -> list[Case]:
    b, n, m = (4, 20_000, 1_024) if not small else (2, 2_000, 128)
    pts = _clouds(b, n)
    group = f"FPS B={b} N={n} M={m}"
    out = [Case(group, "numpy loop (batch-vectorised)", lambda: np_fps(pts, m), b * m)]

    ref = np_fps(pts, m)
    if o3d is not None:
        pcs = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.astype(np.float64))) for p in pts]
        out.append(Case(group, "open3d farthest_point_down_sample", lambda: [pc.farthest_point_down_sample(m) for pc in pcs], b * m))
        for bi, pc in enumerate(pcs):
            o3d_s = np.asarray(pc.farthest_point_down_sample(m).points)
            r_o3d, r_ref = _coverage(pts[bi], o3d_s), _coverage(pts[bi], pts[bi][ref[bi]])
            ok = abs(r_o3d - r_ref) <= 0.1 * r_o3d and len(np.unique(o3d_s, axis=0)) == m
            print(f"check FPS cloud {bi}: coverage radius open3d {r_o3d * 1e3:.2f} mm, numpy/jaxgrasp {r_ref * 1e3:.2f} mm "
                  f"({'ok' if ok else 'MISMATCH'})")
            assert ok, "FPS coverage radius differs from open3d's by more than 10 %"

    fps = jax.jit(lambda p: farthest_point_sample(p, m))
    pj = jax.device_put(pts)
    got = np.asarray(fps(pj)[0])
    same = int((got == ref).all(1).sum())
    print(f"check FPS vs numpy loop: identical index rows {same}/{b}")
    assert same == b, "jaxgrasp FPS differs from the numpy reference"
    out.append(Case(group, "jaxgrasp farthest_point_sample (jit)", lambda: fps(pj), b * m))
    return out + _pallas_cases(pts, ref, m)


# (name, kernel keyword arguments); the first is the default configuration.
_PALLAS_CONFIGS = [("default", {}), ("square=asm", {"square": "asm"}), ("prune", {"prune": True})]
_PALLAS_SWEEP = [
    ("num_warps=16", {"num_warps": 16}),
    ("num_warps=32", {"num_warps": 32}),
    ("num_warps=4", {"num_warps": 4}),
    ("block=4096", {"block": 4096}),
    ("block=1024", {"block": 1024}),
    ("coord_chunks=0", {"coord_chunks": 0}),
    ("coord_chunks=2", {"coord_chunks": 2}),
    ("coord_chunks=5", {"coord_chunks": 5}),
    ("reg_chunks=5", {"reg_chunks": 5}),
    ("reg_chunks=0 (all in memory)", {"reg_chunks": 0}),
    ("num_warps=16 square=asm", {"num_warps": 16, "square": "asm"}),
    ("coord_chunks=2 square=asm", {"coord_chunks": 2, "square": "asm"}),
    # the spatially pruned kernel (prune=True): chunk size x warps, square max / asm
    *[(f"prune block={c} num_warps={w}", {"prune": True, "block": c, "num_warps": w})
      for c in (512, 1024, 2048) for w in (4, 8, 16) if (c, w) != (1024, 8)],
    *[(f"prune block={c} num_warps={w} square=asm", {"prune": True, "block": c, "num_warps": w, "square": "asm"})
      for c, w in ((512, 8), (1024, 8), (2048, 8), (1024, 16), (2048, 16))],
    ("prune coord_chunks=0", {"prune": True, "coord_chunks": 0}),
]


def _pallas_cases(pts: np.ndarray, ref: np.ndarray, m: int) -> list[Case]:
    """GPU only: the Pallas kernel beside the jnp op, each variant checked
    exactly against the jnp op's indices and counts and the numpy loop's."""
    if jax.default_backend() != "gpu":
        print("skip FPS Pallas cases: default backend is not gpu")
        return []
    from jaxgrasp.kernels import sampling_pallas

    b, n, _ = pts.shape
    group = f"FPS Pallas B={b} N={n} M={m}"
    pj = jax.device_put(pts)
    jfps = jax.jit(lambda p: farthest_point_sample(p, m))
    j_idx, j_count = (np.asarray(a) for a in jfps(pj))
    out = [Case(group, "jaxgrasp farthest_point_sample jnp (jit)", lambda: jfps(pj), b * m)]
    configs = _PALLAS_CONFIGS + (_PALLAS_SWEEP if os.environ.get("JAXGRASP_FPS_SWEEP") else [])
    params = inspect.signature(sampling_pallas.farthest_point_sample_pallas).parameters
    defaults = {k: v.default for k, v in params.items() if v.kind is inspect.Parameter.KEYWORD_ONLY}
    for name, kw in configs:
        fn = jax.jit(functools.partial(sampling_pallas.farthest_point_sample_pallas, num_samples=m, **kw))
        p = {**defaults, **kw}
        lay = sampling_pallas._layout(n, p["block"], p["num_warps"], p["reg_chunks"], p["coord_chunks"],
                                      p["num_stages"], p["square"], False, p.get("prune", False))
        try:
            idx, count = (np.asarray(a) for a in fn(pj))
        except Exception as e:  # a sweep point Triton cannot compile: report, go on
            print(f"check FPS Pallas {name}: FAILED to compile or run ({type(e).__name__}: {str(e)[:400]})")
            continue
        same_j = int((idx == j_idx).all(1).sum())
        same_r = int((idx == ref).all(1).sum())
        ok = same_j == b and same_r == b and (count == j_count).all()
        print(f"check FPS Pallas {name} [C={lay.c} chunks={lay.n_chunks} reg={lay.n_reg} coord={lay.n_coord} "
              f"warps={lay.num_warps}{' pruned' if lay.prune else ''}]: identical index rows vs jnp {same_j}/{b}, vs numpy {same_r}/{b}, "
              f"counts {'equal' if (count == j_count).all() else 'DIFFER'} ({'OK' if ok else 'MISMATCH'})")
        if not ok:  # reported above; a mismatching variant is not timed
            continue
        out.append(Case(group, f"jaxgrasp FPS Pallas {name} (jit)", lambda fn=fn: fn(pj), b * m))
    return out
