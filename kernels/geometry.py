"""MSGeoGrasp geometric features of masked point neighbourhoods (sec. III-C).

For each grasp candidate and each cylinder scale k, the neighbourhood
``{p_i}`` (points relative to the candidate, in the candidate's view-aligned
frame: x = approach, metres) gives

* eq. 4-6: ``mean = 1/n sum p_i``, ``C = 1/n sum (p_i - mean)(p_i - mean)^T + eps I``
  (the paper's 1/N_k normalisation, not 1/(n-1)), over the n valid points only;
* eq. 7: eigenvalues ``l1 <= l2 <= l3`` of C (:func:`jaxgrasp.kernels.eigh.eigh3`);
* normal ``n`` = unit eigenvector of ``l1``;
* eq. 8: curvature ``c = l1 / (l1 + l2 + l3)``;
* eq. 9: density ``d = log(1 + (l1 + l2 + l3) / r_k^2)``;
* eq. 10: ``g_k = [n_x, n_y, n_z, c, d]``;
* multi-scale: ``g = mean_k g_k`` ("average pooling" over the scales; the
  5-vectors are averaged as they are, so the mean normal is not re-normalised;
  every per-scale normal obeys the same sign rule, so they are averaged on the
  same side).

Sign rule of the normal: ``n_x <= 0``, i.e. the normal points back along the
approach axis, towards the side the gripper (and the camera) comes from; that
is the outward normal of the surface the gripper sees. Ties (``n_x == 0``)
are broken lexicographically: the first non-zero of ``(n_x, n_y, n_z)`` is
negative.

Degenerate neighbourhoods never give NaN:

* fewer than 2 valid points: normal ``(-1, 0, 0)`` (the approach prior),
  curvature 0, density 0;
* 2 valid points, or collinear / coincident points: ``l1 = l2``; the normal is
  then some unit vector perpendicular to the line (which one is unspecified
  but deterministic), curvature and density follow the formulas;
* ``l1 + l2 + l3 == 0`` (``eps = 0`` and coincident points): curvature 0.

Eigenvalues are clamped at 0 (a float32 covariance can give ``-1e-12``).
``l1 + l2 + l3`` is computed as ``trace(C)``, which equals it exactly in exact
arithmetic and is cheaper and smoother.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _checks

from .eigh import eigh3

__all__ = ["LocalGeometry", "local_geometry", "masked_covariance", "multi_scale_geometry"]

DEFAULT_EPS = 1e-8  # m^2; the paper gives no value (0.1 mm std: far below any real spread)
_DEFAULT_NORMAL = (-1.0, 0.0, 0.0)


class LocalGeometry(NamedTuple):
    """Per-neighbourhood geometric features (leading dims ``...``).

    normal: (..., 3) unit normal, view-aligned frame, ``n_x <= 0``.
    curvature: (...,) ``l1 / (l1 + l2 + l3)`` in [0, 1/3].
    density: (...,) ``log(1 + (l1 + l2 + l3) / r^2)`` (dimensionless, >= 0).
    features: (..., 5) ``[n_x, n_y, n_z, curvature, density]`` (eq. 10).
    count: (...,) int32 number of valid (masked-in, finite) points used.
    """

    normal: jax.Array
    curvature: jax.Array
    density: jax.Array
    features: jax.Array
    count: jax.Array


# --------------------------------------------------------------------------
# checks


def _check_points(neighbours, mask, where, name="neighbours", mname="mask"):
    _checks.check_trailing_shape(name, neighbours, (3,), where)
    _checks.check_float(name, neighbours, where)
    if len(np.shape(neighbours)) < 2:
        got = _checks.shape_str(np.shape(neighbours))
        raise ValueError(f"{name} in {where}: expected shape (..., K, 3), got {got}")
    if tuple(np.shape(mask)) != tuple(np.shape(neighbours))[:-1]:
        raise ValueError(
            f"{mname} in {where}: expected shape {_checks.shape_str(np.shape(neighbours)[:-1])} "
            f"(the leading dims of {name}), got {_checks.shape_str(np.shape(mask))}"
        )
    dt = mask.dtype if hasattr(mask, "dtype") else np.asarray(mask).dtype
    if dt != np.bool_:
        raise TypeError(f"{mname} in {where}: expected a bool array, got dtype {dt}")
    if _checks.is_concrete(neighbours) and _checks.is_concrete(mask):
        p, m = np.asarray(neighbours), np.asarray(mask)
        if p.size:
            bad = m & ~np.all(np.isfinite(p), axis=-1)
            if bad.any():
                i = _checks.first_index(bad)
                raise ValueError(
                    f"{name} in {where}: expected finite values at valid (mask True) points, got "
                    f"{int(bad.sum())} non-finite point(s) (first at index {i}: {p[i]})"
                )


def _check_scalar(name, x, where, allow_zero):
    _checks.check_float(name, jnp.asarray(x, jnp.float32) if isinstance(x, (int, float)) else x, where)
    if _checks.is_concrete(x):
        a = np.asarray(x)
        ok = np.isfinite(a) & ((a >= 0) if allow_zero else (a > 0))
        if a.size and not np.all(ok):
            want = ">= 0" if allow_zero else "> 0"
            raise ValueError(f"{name} in {where}: expected finite values {want}, got {a.ravel()[~ok.ravel()][0]}")


def _compute_dtype(x):
    return jnp.float64 if jnp.asarray(x).dtype == jnp.float64 else jnp.float32


# --------------------------------------------------------------------------
# core (no checks)


def _covariance(p, valid, eps):
    """(C (..., 3, 3), count (...) int32) over the valid points."""
    m = valid[..., None]
    p = jnp.where(m, p, 0.0)  # padding may hold anything, NaN included
    count = jnp.sum(valid, axis=-1, dtype=jnp.int32)
    inv_n = 1.0 / jnp.maximum(count, 1).astype(p.dtype)
    mean = jnp.sum(p, axis=-2) * inv_n[..., None]
    c = jnp.where(m, p - mean[..., None, :], 0.0)
    cov = jnp.sum(c[..., :, :, None] * c[..., :, None, :], axis=-3) * inv_n[..., None, None]
    eye = jnp.eye(3, dtype=p.dtype)
    return cov + jnp.asarray(eps, p.dtype)[..., None, None] * eye, count


def _features(cov, count, radius):
    w, v = eigh3(cov)
    n = v[..., :, 0]
    flip = (n[..., 0] > 0) | ((n[..., 0] == 0) & ((n[..., 1] > 0) | ((n[..., 1] == 0) & (n[..., 2] > 0))))
    n = jnp.where(flip[..., None], -n, n)
    l1 = jnp.maximum(w[..., 0], 0.0)
    total = jnp.maximum(jnp.trace(cov, axis1=-2, axis2=-1), 0.0)
    safe = jnp.where(total > 0, total, jnp.ones_like(total))
    curvature = jnp.where(total > 0, jnp.minimum(l1, total) / safe, 0.0)
    r = jnp.asarray(radius, cov.dtype)
    density = jnp.log1p(total / (r * r))
    ok = count >= 2
    n = jnp.where(ok[..., None], n, jnp.asarray(_DEFAULT_NORMAL, cov.dtype))
    curvature = jnp.where(ok, curvature, 0.0)
    density = jnp.where(ok, density, 0.0)
    feats = jnp.concatenate([n, curvature[..., None], density[..., None]], axis=-1)
    return LocalGeometry(n, curvature, density, feats, count)


def _prepare(neighbours, mask):
    p = jnp.asarray(neighbours)
    p = p.astype(_compute_dtype(p))
    m = jnp.asarray(mask)
    valid = m & jnp.all(jnp.isfinite(p), axis=-1)
    return p, valid


# --------------------------------------------------------------------------
# public


def masked_covariance(
    neighbours: jax.typing.ArrayLike, mask: jax.typing.ArrayLike, eps: jax.typing.ArrayLike = DEFAULT_EPS
) -> jax.Array:
    """Covariance of the valid points of each neighbourhood (eq. 4-6).

    ``C = 1/n sum_i (p_i - mean)(p_i - mean)^T + eps I`` over the n points
    with ``mask`` True (the paper's 1/N_k; mean of the valid points only).

    Args:
      neighbours: (..., K, 3) float points, any frame, metres (MSGeoGrasp:
        relative to the candidate, view-aligned frame). Entries with
        ``mask`` False are ignored whatever they hold (NaN included).
      mask: (..., K) bool, True for a real point.
      eps: float or array broadcasting to ``...``, m^2, >= 0 (default 1e-8).

    Returns:
      (..., 3, 3) symmetric covariance, float32 (float64 for float64 input),
      m^2. No valid point, or one: ``eps I``.

    Raises:
      ValueError: bad shapes; concrete non-finite valid point (under jit such
        a point is dropped, i.e. treated as masked); concrete eps < 0 or not
        finite.
      TypeError: non-float neighbours or eps, non-bool mask.
    """
    where = "masked_covariance"
    _check_points(neighbours, mask, where)
    _check_scalar("eps", eps, where, allow_zero=True)
    p, valid = _prepare(neighbours, mask)
    return _covariance(p, valid, eps)[0]


def local_geometry(
    neighbours: jax.typing.ArrayLike,
    mask: jax.typing.ArrayLike,
    radius: jax.typing.ArrayLike,
    eps: jax.typing.ArrayLike = DEFAULT_EPS,
) -> LocalGeometry:
    """MSGeoGrasp geometric features of one scale (eq. 4-10).

    Args:
      neighbours: (..., K, 3) float points relative to the grasp candidate in
        its view-aligned frame (x = approach), metres. Padding (``mask``
        False) is ignored whatever it holds.
      mask: (..., K) bool, True for a real point.
      radius: cylinder radius r_k, metres, > 0: float or array broadcasting
        to ``...``.
      eps: covariance regulariser, m^2, >= 0 (default 1e-8).

    Returns:
      :class:`LocalGeometry` (normal (..., 3), curvature (...), density (...),
      features (..., 5), count (...) int32); see the module docstring for the
      sign rule and the degenerate cases (never NaN).

    Raises:
      ValueError / TypeError: as :func:`masked_covariance`; concrete
        radius <= 0 or not finite (under jit radius must be > 0).
    """
    where = "local_geometry"
    _check_points(neighbours, mask, where)
    _check_scalar("radius", radius, where, allow_zero=False)
    _check_scalar("eps", eps, where, allow_zero=True)
    p, valid = _prepare(neighbours, mask)
    cov, count = _covariance(p, valid, eps)
    return _features(cov, count, radius)


def multi_scale_geometry(
    neighbours_per_scale: Sequence[jax.typing.ArrayLike],
    masks_per_scale: Sequence[jax.typing.ArrayLike],
    radii: Sequence[jax.typing.ArrayLike],
    eps: jax.typing.ArrayLike = DEFAULT_EPS,
) -> jax.Array:
    """The multi-scale geometric feature g (eq. 10 + average pooling).

    ``g = 1/S sum_k g_k``: the plain mean of the per-scale 5-vectors, as the
    paper's average pooling (the mean normal is not re-normalised; all
    per-scale normals satisfy ``n_x <= 0``). The S covariances are stacked and
    decomposed in one :func:`eigh3` call.

    Args:
      neighbours_per_scale: S arrays (..., K_s, 3) float, same leading dims,
        view-aligned frame relative to the candidate, metres (MSGeoGrasp:
        S = 4, K_s = 16, 24, 24, 32).
      masks_per_scale: S bool arrays (..., K_s).
      radii: S radii r_s (metres, > 0), floats or arrays broadcasting to ``...``
        (MSGeoGrasp: 0.0125, 0.025, 0.0375, 0.05).
      eps: covariance regulariser, m^2, >= 0 (default 1e-8).

    Returns:
      (..., 5) ``g = [n_x, n_y, n_z, c, d]`` averaged over the scales, float32
      (float64 for float64 input). A scale with fewer than 2 valid points
      contributes its defaults (normal (-1, 0, 0), c = d = 0).

    Raises:
      ValueError: S == 0, lengths differ, leading dims differ; and as
        :func:`local_geometry`.
      TypeError: as :func:`local_geometry`.
    """
    where = "multi_scale_geometry"
    s = len(neighbours_per_scale)
    if s == 0 or len(masks_per_scale) != s or len(radii) != s:
        raise ValueError(
            f"{where}: expected S >= 1 scales with one mask and one radius each, got "
            f"{s} neighbour arrays, {len(masks_per_scale)} masks, {len(radii)} radii"
        )
    lead = None
    for k, (p, m, r) in enumerate(zip(neighbours_per_scale, masks_per_scale, radii)):
        _check_points(p, m, where, name=f"neighbours_per_scale[{k}]", mname=f"masks_per_scale[{k}]")
        _check_scalar(f"radii[{k}]", r, where, allow_zero=False)
        if lead is None:
            lead = tuple(np.shape(p))[:-2]
        elif tuple(np.shape(p))[:-2] != lead:
            raise ValueError(
                f"neighbours_per_scale[{k}] in {where}: expected leading dims {_checks.shape_str(lead)} "
                f"(as scale 0), got {_checks.shape_str(np.shape(p)[:-2])}"
            )
    _check_scalar("eps", eps, where, allow_zero=True)
    dtype = jnp.float64 if any(jnp.asarray(p).dtype == jnp.float64 for p in neighbours_per_scale) else jnp.float32
    covs, counts, rads = [], [], []
    for p, m, r in zip(neighbours_per_scale, masks_per_scale, radii):
        pp, valid = _prepare(jnp.asarray(p, dtype), m)
        c, n = _covariance(pp, valid, eps)
        covs.append(c)
        counts.append(n)
        rads.append(jnp.broadcast_to(jnp.asarray(r, dtype), lead))
    geo = _features(jnp.stack(covs, axis=-3), jnp.stack(counts, axis=-1), jnp.stack(rads, axis=-1))
    return jnp.mean(geo.features, axis=-2)
