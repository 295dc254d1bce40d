"""Benchmark cases for jaxgrasp.kernels.heatmap / anchors (HGGD encoders) vs baselines.

Groups (full size = HGGD's: 640 x 360 input, r = 8, k_a = 6 theta anchors,
k_r = 7 gamma/beta anchors, G = 1,000 grasps, K = 10^5 angles):

  gaussian_heatmap (HGGD kernel)   numpy loop (draw_umich_gaussian style), naive dense JAX (G, H, W) max, jaxgrasp
  gaussian_heatmap (width sigma)   numpy loop, jaxgrasp   (sub-pixel centres, sigma from width)
  decode_heatmap k=48              numpy (sliding max + argsort), jaxgrasp
  greedy_center_nms                numpy loop (HGGD draw_gaussian's min_dis test), jaxgrasp
  grid_attributes                  numpy loop (get_anchor_map style), jaxgrasp
  shift_anchors to convergence     numpy Lloyd loop, jaxgrasp

Try: cd /work/main && python -c "import sys; sys.path[:0]=['bench','.']; import _harness, _kernels_heatmap as m; _harness.run_cases(m.cases(small=True))"
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from _harness import Case, max_abs_diff

from jaxgrasp.kernels import anchors as anc
from jaxgrasp.kernels import heatmap as hm

# --------------------------------------------------------------------------
# baselines
# --------------------------------------------------------------------------


def np_heatmap_hggd(c, shape, radius=10):
    """HGGD's loop: one fixed (2R+1)^2 kernel pasted with np.maximum per grasp."""
    h, w = shape
    sigma = (2 * radius + 1) / 6
    y, x = np.ogrid[-radius : radius + 1, -radius : radius + 1]
    ker = np.exp(-(x * x + y * y) / (2 * sigma * sigma)).astype(np.float32)
    out = np.zeros(shape, np.float32)
    for u, v in np.floor(c + 0.5).astype(np.int64):
        if not (0 <= u < w and 0 <= v < h):
            continue
        left, right = min(u, radius), min(w - u, radius + 1)
        top, bottom = min(v, radius), min(h - v, radius + 1)
        sl = out[v - top : v + bottom, u - left : u + right]
        np.maximum(sl, ker[radius - top : radius + bottom, radius - left : radius + right], out=sl)
    return out


def np_heatmap_general(c, widths, shape, sigma_scale, min_sigma, radius):
    h, w = shape
    out = np.zeros(shape, np.float32)
    off = np.arange(-radius, radius + 1)
    for (u, v), wd in zip(c, widths):
        pu, pv = math.floor(u + 0.5), math.floor(v + 0.5)
        if not (0 <= pu < w and 0 <= pv < h):
            continue
        s = max(min_sigma, sigma_scale * wd)
        xs, ys = pu + off, pv + off
        xs, ys = xs[(xs >= 0) & (xs < w)], ys[(ys >= 0) & (ys < h)]
        g = np.exp(-((ys[:, None] - v) ** 2 + (xs[None, :] - u) ** 2) / (2 * s * s)).astype(np.float32)
        sl = out[ys[0] : ys[-1] + 1, xs[0] : xs[-1] + 1]
        np.maximum(sl, g, out=sl)
    return out


def dense_heatmap_fn(shape, radius=10, sigma=3.5):
    """Naive JAX: every grasp evaluated on every pixel, (G, H, W), max over G."""
    h, w = shape

    @jax.jit
    def f(c):
        p = jnp.floor(c + 0.5)
        ok = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        xs = jnp.arange(w, dtype=jnp.float32)[None, :] - p[:, 0:1]
        ys = jnp.arange(h, dtype=jnp.float32)[None, :] - p[:, 1:2]
        gx = jnp.where((jnp.abs(xs) <= radius) & ok[:, None], jnp.exp(-xs * xs / (2 * sigma * sigma)), 0.0)
        gy = jnp.where(jnp.abs(ys) <= radius, jnp.exp(-ys * ys / (2 * sigma * sigma)), 0.0)
        return jnp.max(gy[:, :, None] * gx[:, None, :], axis=0, initial=0.0)

    return f


def np_decode(x, k, threshold, window=3):
    h, w = x.shape
    r = window // 2
    pad = np.pad(x, r, constant_values=-np.inf)
    pooled = np.max(np.lib.stride_tricks.sliding_window_view(pad, (window, window)), axis=(-1, -2))
    cand = np.where((x >= pooled) & (x > threshold), x, -np.inf).ravel()
    part = np.argpartition(-cand, k)[:k]
    order = part[np.argsort(-cand[part], kind="stable")]
    valid = cand[order] > -np.inf
    return np.stack([order % w, order // w], -1) * valid[:, None], cand[order], valid


def np_greedy_nms(c, min_distance):
    p = np.floor(c + 0.5)
    keep = np.zeros(len(c), bool)
    kept = np.zeros((0, 2))
    for i in range(len(c)):
        if (np.linalg.norm(kept - p[i], axis=1) >= min_distance).all():
            kept = np.vstack([kept, p[i]])
            keep[i] = True
    return keep


def np_grid(c, angles, widths, depths, shape, cell=8, k=6, width_norm=50.0, depth_norm=0.04):
    """HGGD get_anchor_map's loop (channels-last, our pixel convention)."""
    h, w = shape
    hc, wc = h // cell, w // cell
    n, so, sw, sd = (np.zeros((hc, wc, k)) for _ in range(4))
    step = np.pi / k
    for (u, v), th, wd, dp in zip(c, angles, widths, depths):
        ci, cj = math.floor((v + 0.5) / cell), math.floor((u + 0.5) / cell)
        if not (0 <= ci < hc and 0 <= cj < wc):
            continue
        t = (th + np.pi / 2) % np.pi
        pos, delta = divmod(t, step)
        pos = int(pos) % k
        n[ci, cj, pos] += 1
        so[ci, cj, pos] += delta / step - 0.5
        sw[ci, cj, pos] += math.log(wd / width_norm)
        sd[ci, cj, pos] += min(max(dp / depth_norm, -0.5), 0.5)
    cnt = n + (n == 0)
    return 2 / (1 + np.exp(-n)) - 1, so / cnt, sw / cnt, sd / cnt


def np_shift(anchors, x, iterations=100):
    """Lloyd loop, HGGD's iter_anchors structure (sorted anchors, mid-point bins) without its +1."""
    a = np.sort(np.asarray(anchors, np.float64))
    prev = None
    it = 0
    for it in range(1, iterations + 1):
        ranges = np.concatenate([[-np.inf], (a[1:] + a[:-1]) / 2, [np.inf]])
        b = np.searchsorted(ranges, x) - 1
        cnt = np.bincount(b, minlength=len(a))
        sums = np.bincount(b, weights=x, minlength=len(a))
        new = np.where(cnt > 0, sums / np.maximum(cnt, 1), a)
        same = prev is not None and np.array_equal(b, prev)
        a, prev = new, b
        if same:
            break
    return np.sort(a), it


def np_hggd_step(anchors, x, momentum=0.5):
    """HGGD's training update (one step, (new + old)/2), plus the error and
    counts at the new anchors that shift_anchors also returns."""
    a = np.sort(np.asarray(anchors, np.float64))
    new, _ = np_shift(a, x, 1)
    new = np.sort(momentum * a + (1 - momentum) * new)
    ranges = np.concatenate([[-np.inf], (new[1:] + new[:-1]) / 2, [np.inf]])
    b = np.searchsorted(ranges, x) - 1
    counts = np.bincount(b, minlength=len(a))
    error = np.mean((x - new[b]) ** 2)
    return new, error, counts


# --------------------------------------------------------------------------
# cases
# --------------------------------------------------------------------------


def cases(small: bool = False) -> list[Case]:
    rng = np.random.default_rng(0)
    shape = (96, 160) if small else (360, 640)
    h, w = shape
    g = 100 if small else 1000
    kang = 10_000 if small else 100_000
    out: list[Case] = []
    checks: list[tuple[str, float, float]] = []

    c = rng.uniform([0, 0], [w - 1, h - 1], (g, 2)).astype(np.float32)
    widths = rng.uniform(10, 80, g).astype(np.float32)
    c_dev, w_dev = jnp.asarray(c), jnp.asarray(widths)

    # 1. HGGD fixed kernel
    grp = f"gaussian_heatmap HGGD kernel {w}x{h} G={g}"
    dense = dense_heatmap_fn(shape)
    op = lambda: hm.gaussian_heatmap(c_dev, None, shape)  # noqa: E731
    ref = np_heatmap_hggd(c, shape)
    checks.append((f"{grp}: dense vs numpy", max_abs_diff(dense(c_dev), ref), 1e-6))
    checks.append((f"{grp}: jaxgrasp vs numpy", max_abs_diff(op(), ref), 1e-6))
    out += [
        Case(grp, "numpy loop (HGGD draw_umich_gaussian)", lambda: np_heatmap_hggd(c, shape), g),
        Case(grp, "naive dense JAX (G,H,W) jit", lambda: dense(c_dev), g),
        Case(grp, "jaxgrasp windowed scatter_max", op, g),
    ]

    # 2. width-dependent sigma, sub-pixel centres
    grp = f"gaussian_heatmap width sigma {w}x{h} G={g}"
    kw = dict(sigma_scale=0.1, min_sigma=1.0, radius=12, round_centers=False)
    op2 = lambda: hm.gaussian_heatmap(c_dev, w_dev, shape, **kw)  # noqa: E731
    ref2 = np_heatmap_general(c, widths, shape, 0.1, 1.0, 12)
    checks.append((f"{grp}: jaxgrasp vs numpy", max_abs_diff(op2(), ref2), 1e-6))
    out += [
        Case(grp, "numpy loop", lambda: np_heatmap_general(c, widths, shape, 0.1, 1.0, 12), g),
        Case(grp, "jaxgrasp windowed scatter_max", op2, g),
    ]

    # 3. decode
    heat = np.asarray(hm.gaussian_heatmap(c_dev, None, shape, round_centers=False))
    heat_dev = jnp.asarray(heat)
    kpk = 48
    grp = f"decode_heatmap {w}x{h} k={kpk}"
    op3 = lambda: hm.decode_heatmap(heat_dev, kpk, 0.01)  # noqa: E731
    r_uv, r_s, r_v = np_decode(heat, kpk, 0.01)
    p = op3()
    checks.append((f"{grp}: uv vs numpy (exact)", max_abs_diff(p.uv, r_uv) + float(np.any(np.asarray(p.valid) != r_v)), 0.0))
    out += [Case(grp, "numpy sliding max + argpartition", lambda: np_decode(heat, kpk, 0.01), h * w), Case(grp, "jaxgrasp", op3, h * w)]

    # 4. greedy centre NMS
    grp = f"greedy_center_nms G={g} min_dis=8"
    op4 = lambda: hm.greedy_center_nms(c_dev, 8.0)  # noqa: E731
    checks.append((f"{grp}: keep vs numpy (exact)", float(np.sum(np.asarray(op4()) != np_greedy_nms(c, 8.0))), 0.0))
    out += [Case(grp, "numpy loop (HGGD draw_gaussian)", lambda: np_greedy_nms(c, 8.0), g), Case(grp, "jaxgrasp fori_loop", op4, g)]

    # 5. grid attributes
    theta = rng.uniform(-np.pi / 2, np.pi / 2, g).astype(np.float32)
    depths = rng.uniform(-0.03, 0.03, g).astype(np.float32)
    t_dev, d_dev = jnp.asarray(theta), jnp.asarray(depths)
    grp = f"grid_attributes {w}x{h} r=8 k_a=6 G={g}"
    op5 = lambda: hm.grid_attributes(c_dev, t_dev, w_dev, d_dev, shape)  # noqa: E731
    ga = op5()
    rg = np_grid(c, theta, widths, depths, shape)
    err = max(max_abs_diff(a, b) for a, b in zip((ga.occupancy, ga.angle_offset, ga.width, ga.depth), rg))
    checks.append((f"{grp}: jaxgrasp vs numpy", err, 1e-5))
    out += [Case(grp, "numpy loop (HGGD get_anchor_map)", lambda: np_grid(c, theta, widths, depths, shape), g), Case(grp, "jaxgrasp scatter-add", op5, g)]

    # 6. anchor shifting
    x = np.clip(np.concatenate([rng.normal(0, 0.35, kang - kang // 3), rng.uniform(-1.5, 1.5, kang // 3)]), -np.pi / 2, np.pi / 2)
    x = x.astype(np.float32)
    x_dev = jnp.asarray(x)
    init = anc.uniform_anchors(7)
    grp = f"shift_anchors K={kang} k_r=7 to convergence"
    op6 = lambda: anc.shift_anchors(init, x_dev)  # noqa: E731
    res = op6()
    ra, rit = np_shift(init, x.astype(np.float64))
    checks.append((f"{grp}: anchors vs numpy (iters {int(res.num_iterations)} vs {rit})", max_abs_diff(res.anchors, ra), 1e-4))
    out += [Case(grp, "numpy Lloyd loop (searchsorted + bincount)", lambda: np_shift(init, x.astype(np.float64)), kang), Case(grp, "jaxgrasp while_loop", op6, kang)]

    grp = f"shift_anchors K={kang} k_r=7 HGGD step (T=1, momentum 0.5)"
    op7 = lambda: anc.shift_anchors(init, x_dev, 1, momentum=0.5)  # noqa: E731
    x64 = x.astype(np.float64)
    ra1, rerr, rcnt = np_hggd_step(init, x64)
    r7 = op7()
    checks.append((f"{grp}: anchors vs numpy", max_abs_diff(r7.anchors, ra1), 1e-5))
    checks.append((f"{grp}: error vs numpy (relative)", abs(float(r7.error) - rerr) / rerr, 1e-4))
    checks.append((f"{grp}: counts vs numpy", max_abs_diff(r7.counts, rcnt), 2))
    out += [Case(grp, "numpy one step + error/counts", lambda: np_hggd_step(init, x64), kang), Case(grp, "jaxgrasp", op7, kang)]

    for name, e, tol in checks:
        ok = e <= tol
        print(f"check {name}: max abs diff {e:.3g} (tol {tol:g}) {'OK' if ok else 'FAIL'}")
        assert ok, name
    return out
