"""Benchmarks of jaxgrasp.kernels.eigh.eigh3 and jaxgrasp.kernels.geometry.

Groups:
  eigh3 N SPD 3x3          jnp.linalg.eigh (baseline) | numpy np.linalg.eigh (float32) |
                           eigh3 closed (jit) | eigh3 jacobi (jit)
  multi_scale_geometry     numpy (np.linalg.eigh, float64) (baseline) | jax jit
    BxM seeds x 4 scales (K = 16, 24, 24, 32; r = 0.0125..0.05 m)

Full size: N = 10^6 matrices; B = 4 x M = 1024 seeds. small: N = 10^4, B = 1 x M = 256.
Accuracy of each jaxgrasp result against its baseline is asserted and printed.

    python -c "import sys; sys.path[:0]=['bench','.']; import _harness, _kernels_eigh as m; _harness.run_cases(m.cases(small=True))"
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from _harness import Case, max_abs_diff

from jaxgrasp.kernels.eigh import eigh3
from jaxgrasp.kernels.geometry import multi_scale_geometry

RADII = (0.0125, 0.025, 0.0375, 0.05)
KS = (16, 24, 24, 32)
EPS = 1e-8

# float32 tolerances (relative to ||A||_2 per matrix); see tests/test_eigh.py
EIG_TOL = 2e-6
RES_TOL = 3e-6
ORTH_TOL = 2e-6
GEO_ATOL = 1e-5  # curvature, density vs numpy float64
NORMAL_ATOL = 1e-4  # mean normals where every scale has l2 - l1 > 0.05 l3 and |n_x| > 1e-3


def _spd(rng, n):
    x = rng.normal(size=(n, 3, 3)).astype(np.float32)
    return np.einsum("nij,nkj->nik", x, x)


def _eigh_errors(a64, w, v):
    w, v = np.asarray(w, np.float64), np.asarray(v, np.float64)
    ref = np.linalg.eigvalsh(a64)
    norm = np.abs(ref).max(-1)
    eig = float((np.abs(w - ref).max(-1) / norm).max())
    res = float((np.linalg.norm(a64 @ v - v * w[:, None, :], axis=-2).max(-1) / norm).max())
    orth = float(np.abs(np.swapaxes(v, -1, -2) @ v - np.eye(3)).max())
    return eig, res, orth


def _neighbourhoods(rng, lead, k, radius):
    """Noisy tilted surface patches inside a cylinder of the given radius, with a
    random number of valid points (>= 3) and padding = copies of the first point
    (as cylinder_query pads)."""
    n = int(np.prod(lead))
    yz = rng.uniform(-radius, radius, size=(n, k, 2))
    tilt = rng.normal(scale=0.3, size=(n, 1, 2))
    x = np.sum(yz * tilt, -1, keepdims=True) + rng.normal(scale=0.05 * radius, size=(n, k, 1))
    p = np.concatenate([x, yz], -1)
    count = rng.integers(3, k + 1, size=n)
    mask = np.arange(k)[None, :] < count[:, None]
    p = np.where(mask[..., None], p, p[:, :1])
    return p.reshape(lead + (k, 3)).astype(np.float32), mask.reshape(lead + (k,))


def np_multi_scale_geometry(points, masks, radii, eps=EPS, with_conditioning=False):
    """Vectorised numpy float64 reference of MSGeoGrasp eq. 4-10 + averaging
    (optionally also a mask of the seeds whose normals are well conditioned)."""
    feats = []
    good = True
    for p, m, r in zip(points, masks, radii):
        p, m = p.astype(np.float64), m.astype(np.float64)
        n = m.sum(-1)
        mean = (p * m[..., None]).sum(-2) / np.maximum(n, 1)[..., None]
        c = (p - mean[..., None, :]) * m[..., None]
        cov = np.einsum("...ki,...kj->...ij", c, c) / np.maximum(n, 1)[..., None, None] + eps * np.eye(3)
        w, v = np.linalg.eigh(cov)
        nrm = v[..., :, 0]
        flip = (nrm[..., 0] > 0) | ((nrm[..., 0] == 0) & ((nrm[..., 1] > 0) | ((nrm[..., 1] == 0) & (nrm[..., 2] > 0))))
        nrm = np.where(flip[..., None], -nrm, nrm)
        tot = np.trace(cov, axis1=-2, axis2=-1)
        curv = np.where(tot > 0, np.maximum(w[..., 0], 0) / np.where(tot > 0, tot, 1), 0)
        dens = np.log1p(tot / r**2)
        ok = n >= 2
        good = good & ok & (w[..., 1] - w[..., 0] > 0.05 * w[..., 2]) & (np.abs(nrm[..., 0]) > 1e-3)
        nrm = np.where(ok[..., None], nrm, [-1.0, 0, 0])
        feats.append(np.concatenate([nrm, np.where(ok, curv, 0)[..., None], np.where(ok, dens, 0)[..., None]], -1))
    g = np.mean(feats, axis=0)
    return (g, good) if with_conditioning else g


def cases(small: bool = False) -> list[Case]:
    rng = np.random.default_rng(0)
    out: list[Case] = []

    # ---- eigh3 ---------------------------------------------------------------
    n = 10_000 if small else 1_000_000
    a_np = _spd(rng, n)
    a = jnp.asarray(a_np)
    group = f"eigh3 {n} SPD 3x3 float32"
    jnp_eigh = jax.jit(jnp.linalg.eigh)
    closed = jax.jit(lambda m: eigh3(m, method="closed"))
    jacobi = jax.jit(lambda m: eigh3(m, method="jacobi"))
    out.append(Case(group, "jnp.linalg.eigh (jit)", lambda: jnp_eigh(a), n))
    out.append(Case(group, "numpy np.linalg.eigh float32", lambda: np.linalg.eigh(a_np), n))
    out.append(Case(group, "eigh3 closed (jit)", lambda: closed(a), n))
    out.append(Case(group, "eigh3 jacobi 4 sweeps (jit)", lambda: jacobi(a), n))

    # accuracy on a subset (float64 LAPACK reference), and agreement with the baseline
    sub = slice(0, min(n, 100_000))
    a64 = a_np[sub].astype(np.float64)
    wj, _ = jnp_eigh(a)
    for name, fn in (("jnp.linalg.eigh", jnp_eigh), ("eigh3 closed", closed), ("eigh3 jacobi", jacobi)):
        w, v = fn(a)
        eig, res, orth = _eigh_errors(a64, np.asarray(w)[sub], np.asarray(v)[sub])
        d = max_abs_diff(w, wj) / float(np.abs(np.asarray(wj)).max())
        print(
            f"check {group} {name}: eig err/||A|| {eig:.2e} (tol {EIG_TOL:g}), residual/||A|| {res:.2e} "
            f"(tol {RES_TOL:g}), |V^T V - I| {orth:.2e} (tol {ORTH_TOL:g}), |w - w_jnp|/max|w| {d:.2e}"
        )
        if name != "jnp.linalg.eigh":
            assert eig <= EIG_TOL and res <= RES_TOL and orth <= ORTH_TOL, (name, eig, res, orth)

    # ---- multi-scale geometry -------------------------------------------------
    lead = (1, 256) if small else (4, 1024)
    pts, masks = zip(*(_neighbourhoods(rng, lead, k, r) for k, r in zip(KS, RADII)))
    pts_j = [jnp.asarray(p) for p in pts]
    masks_j = [jnp.asarray(m) for m in masks]
    geo = jax.jit(lambda p, m: multi_scale_geometry(p, m, RADII, EPS))
    items = int(np.prod(lead))
    group = f"multi_scale_geometry {lead[0]}x{lead[1]} seeds x 4 scales (K=16,24,24,32)"
    out.append(Case(group, "numpy (np.linalg.eigh float64)", lambda: np_multi_scale_geometry(pts, masks, RADII), items))
    out.append(Case(group, "jax jit (eigh3 closed)", lambda: geo(pts_j, masks_j), items))
    ref, good = np_multi_scale_geometry(pts, masks, RADII, with_conditioning=True)
    g = np.asarray(geo(pts_j, masks_j))
    err_cd = max_abs_diff(g[..., 3:], ref[..., 3:])
    err_n = max_abs_diff(g[good][:, :3], ref[good][:, :3])
    err_all = max_abs_diff(g[..., :3], ref[..., :3])
    print(
        f"check {group}: max |(c, d) - numpy| {err_cd:.2e} (tol {GEO_ATOL:g}); max |n - numpy| {err_n:.2e} "
        f"(tol {NORMAL_ATOL:g}) on the {good.mean():.0%} well-conditioned seeds ({err_all:.2e} over all, "
        f"ill-conditioned normals included)"
    )
    assert err_cd <= GEO_ATOL and err_n <= NORMAL_ATOL, (err_cd, err_n)
    return out
