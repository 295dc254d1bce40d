"""Foundation ops against numpy (and open3d where installed).

    python bench/bench_camera.py [--repeats 20]

Groups:
  depth_to_points HxW       jitted JAX vs numpy vs open3d.geometry.PointCloud.create_from_depth_image
  approach_to_rotation N    jitted JAX vs a plain numpy implementation of the protocol formula
  project_points N          jitted JAX vs numpy
Each JAX result is checked against its baseline after timing (so first calls include compile).
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import camera, grasp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _harness import Case, max_abs_diff, run_cases  # noqa: E402

try:
    import open3d as o3d
except Exception:  # the GPU machine has no open3d
    o3d = None


def np_depth_to_points(depth_m: np.ndarray, k: camera.Intrinsics):
    h, w = depth_m.shape
    u = np.arange(w, dtype=np.float32)
    v = np.arange(h, dtype=np.float32)[:, None]
    z = depth_m.astype(np.float32)
    valid = np.isfinite(z) & (z > 0)
    z = np.where(valid, z, 0)
    return np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], -1), valid


def np_approach_to_rotation(a: np.ndarray, theta: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    y0 = np.stack([-a[:, 1], a[:, 0], np.zeros(len(a))], -1)
    n = np.linalg.norm(y0, axis=-1, keepdims=True)
    vertical = n[:, 0] == 0
    y0 = np.where(vertical[:, None], np.array([0.0, 1.0, 0.0]), y0 / np.where(n == 0, 1, n))
    z0 = np.cross(a, y0)
    r0 = np.stack([a, y0, z0], -1)
    c, s = np.cos(theta), np.sin(theta)
    one, zero = np.ones_like(c), np.zeros_like(c)
    rx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, c, -s], -1), np.stack([zero, s, c], -1)], -2)
    return r0 @ rx


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    cases = []
    checks = []  # (name, fn -> max abs error vs the baseline, tolerance); run after timing so first calls include compile
    for w, h in [(1280, 720), (640, 360)]:
        k = camera.intrinsics_preset("realsense", w, h)
        depth = rng.uniform(0.3, 1.2, (h, w)).astype(np.float32)
        depth[rng.random((h, w)) < 0.05] = 0.0
        depth_mm = np.round(depth * 1000).astype(np.uint16)
        d_dev = jnp.asarray(depth)
        checks.append((f"depth_to_points {w}x{h}", lambda d=d_dev, k=k, depth=depth: max_abs_diff(camera.depth_to_points(d, k)[0], np_depth_to_points(depth, k)[0]), 1e-5))
        g = f"depth_to_points {w}x{h}"
        cases.append(Case(g, "numpy", lambda depth=depth, k=k: np_depth_to_points(depth, k), w * h))
        cases.append(Case(g, "jax jit (device-resident input)", lambda d=d_dev, k=k: camera.depth_to_points(d, k), w * h))
        cases.append(Case(g, "jax jit (host input + fetch)", lambda d=depth, k=k: jax.device_get(camera.depth_to_points(d, k)), w * h))
        if o3d is not None:
            o3k = o3d.camera.PinholeCameraIntrinsic(w, h, k.fx, k.fy, k.cx, k.cy)
            img = o3d.geometry.Image(depth_mm)
            cases.append(Case(g, "open3d create_from_depth_image", lambda img=img, o3k=o3k: o3d.geometry.PointCloud.create_from_depth_image(img, o3k, depth_scale=1000.0, depth_trunc=10.0), w * h))
    for n in [10_000, 1_000_000]:
        a = rng.normal(size=(n, 3))
        theta = rng.uniform(0, np.pi, n)
        a_j, t_j = jnp.asarray(a, jnp.float32), jnp.asarray(theta, jnp.float32)
        checks.append((f"approach_to_rotation {n}", lambda a=a, t=theta, a_j=a_j, t_j=t_j: max_abs_diff(grasp.approach_to_rotation(a_j, t_j), np_approach_to_rotation(a, t)), 1e-5))
        g = f"approach_to_rotation {n}"
        cases.append(Case(g, "numpy float64", lambda a=a, t=theta: np_approach_to_rotation(a, t), n))
        f = jax.jit(grasp.approach_to_rotation)
        cases.append(Case(g, "jax jit float32", lambda a=a_j, t=t_j, f=f: f(a, t), n))
        p = rng.uniform(-0.3, 0.3, (n, 3)).astype(np.float32)
        p[:, 2] += 0.8
        k = camera.REALSENSE
        uv_n = np.stack([k.fx * p[:, 0] / p[:, 2] + k.cx, k.fy * p[:, 1] / p[:, 2] + k.cy], -1)
        checks.append((f"project_points {n}", lambda p=p, k=k, uv_n=uv_n: max_abs_diff(camera.project_points(jnp.asarray(p), k)[0], uv_n), 1e-3))
        g = f"project_points {n}"
        cases.append(Case(g, "numpy", lambda p=p, k=k: np.stack([k.fx * p[:, 0] / p[:, 2] + k.cx, k.fy * p[:, 1] / p[:, 2] + k.cy], -1), n))
        pj = jnp.asarray(p)
        cases.append(Case(g, "jax jit", lambda p=pj, k=k: camera.project_points(p, k), n))
    run_cases(cases, repeats=args.repeats, title="bench_camera")
    print("| check | max abs error vs baseline | tolerance |")
    print("|---|---:|---:|")
    for name, fn, tol in checks:
        err = fn()
        print(f"| {name} | {err:.2e} | {tol:.0e} |")
        assert err < tol, (name, err, tol)


if __name__ == "__main__":
    main()
