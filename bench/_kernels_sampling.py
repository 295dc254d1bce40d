"""Farthest point sampling (jaxgrasp.kernels.sampling) against numpy and open3d.

Group (paper size B=4 clouds, N=20,000 points, M=1,024 samples):
  FPS B x N -> M    numpy loop (vectorised over the batch) | open3d
                    PointCloud.farthest_point_down_sample (one cloud at a
                    time) | jaxgrasp farthest_point_sample (jit)

Checks: jaxgrasp indices equal the numpy loop's exactly (same float32
arithmetic and tie rule). open3d starts elsewhere and returns points, not
indices, so for it the check is the coverage radius (largest distance from a
cloud point to its nearest sample): the two greedy samplings must agree
within 10 %.
"""

from __future__ import annotations

import jax
import numpy as np

from _harness import Case
from jaxgrasp.kernels.sampling import farthest_point_sample

try:
    import open3d as o3d
except Exception:  # the GPU machine has no open3d
    o3d = None

try:
    from scipy.spatial import cKDTree
except Exception:
    cKDTree = None


def _clouds(b, n, seed=0):
    """Table-top-like clouds: a slab with a few spherical objects, camera frame, m."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(b):
        k = rng.integers(0, 5, n)
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        c = rng.uniform([-0.15, -0.1, 0.55], [0.15, 0.1, 0.65], (5, 3))[k]
        r = rng.uniform(0.02, 0.06, 5)[k][:, None]
        p = c + r * d
        slab = k == 0
        p[slab] = np.c_[rng.uniform(-0.25, 0.25, (slab.sum(), 2)), 0.7 + 0.002 * rng.normal(size=slab.sum())]
        out.append(p)
    return np.stack(out).astype(np.float32)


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
    return out
