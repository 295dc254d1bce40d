"""Non-uniform angle anchors: HGGD's anchor shifting (Chen et al., RA-L 2023).

HGGD predicts the two out-of-plane grasp angles (gamma, beta), each in
[-pi/2, pi/2], by classification over ``k_r = 7`` angle anchors per angle.
During training the anchors are moved to fit the distribution of ground-truth
angles (paper eq. 3-4, Algorithm 1):

  eq. 3  B[i, j] = 1 if anchor i is the nearest anchor to angle j, else 0
  eq. 4  anchors = (B B^T)^-1 B gamma     (each anchor -> mean of its angles)

which is one Lloyd (1-D k-means) step. ``shift_anchors`` repeats it as a
bounded ``lax.while_loop`` fixed-point iteration.

Conventions taken from the reference code (THU-VCLab/HGGD, ``dataset/utils.py``
``iter_anchors`` / ``shift_anchors`` and ``train_graspnet.py``):

* The angles live on the interval [-pi/2, pi/2] with **no periodic wrap**
  (the code keeps anchors sorted and assigns by the mid-points between them,
  with -1 / +1 as the outer bounds of the normalised range ``angle / (pi/2)``).
  That is the default here (``period=None``); ``period=p`` gives circular
  nearest-anchor assignment for periodic angles (e.g. ``p = pi`` for the
  in-plane angle of a parallel-jaw gripper).
* Initial anchors: the centres of ``k_r`` equal bins of [-pi/2, pi/2]
  (``torch.linspace(-1, 1, k_r + 1)`` mid-points): ``uniform_anchors(7)``.
* An anchor with no assigned angle keeps its value.
* HGGD runs ``T = 1`` iteration per shift (``iter_times=1``) and then takes a
  moving average ``(new + old) / 2``: ``shift_anchors(..., iterations=1,
  momentum=0.5)`` reproduces that update.
* Quirk not reproduced: the code inverts ``B B^T + I`` instead of ``B B^T``
  (an anchor becomes ``sum / (count + 1)``, a shrink towards 0 that is not
  the least-squares fit of eq. 4). We follow eq. 4 of the paper.

Speed: each iteration is one fused pass over the (k, K) residual matrix
(residual, |residual|, argmin across the k rows, one-hot masked sums along
K), no scatter and no atomics, so K = 10^5 angles and k = 7 anchors cost
~one memory pass of K floats per iteration on CPU or GPU; one more pass
gives the error and counts at the returned anchors.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _checks

__all__ = ["AnchorShift", "shift_anchors", "uniform_anchors"]

_WHERE = "shift_anchors"


def uniform_anchors(num: int, low: float = -np.pi / 2, high: float = np.pi / 2) -> np.ndarray:
    """Centres of ``num`` equal bins of [low, high]: ``low + (i + 0.5)(high - low)/num``.

    HGGD's initial gamma / beta anchors (``num = 7``) and its in-plane theta
    anchors (``num = 6``) are both of this form on [-pi/2, pi/2].

    Args:
      num: static int >= 1.
      low, high: interval bounds, radians (any unit), ``high > low``.

    Returns:
      (num,) float32 numpy array, increasing.
    """
    if not isinstance(num, (int, np.integer)) or isinstance(num, bool) or num < 1:
        raise ValueError(f"uniform_anchors: expected num a Python int >= 1, got {num!r}")
    if not high > low:
        raise ValueError(f"uniform_anchors: expected high > low, got low={low}, high={high}")
    step = (high - low) / num
    return (low + (np.arange(num) + 0.5) * step).astype(np.float32)


class AnchorShift(NamedTuple):
    """Result of ``shift_anchors`` (a pytree; batched under vmap).

    anchors: (k,) float32, sorted increasing, radians. With ``period`` set
      they are wrapped into [-period/2, period/2) first.
    error: () float32, the fitting error of eq. 4 at the returned anchors:
      the MEAN over valid angles of the squared residual (radians^2) to the
      nearest anchor (circular residual with ``period``). 0 with no valid angle.
    num_iterations: () int32, assignment + fit steps performed (<= iterations).
    converged: () bool, the stopping rule fired within ``iterations`` steps
      (see ``shift_anchors``). True for ``iterations == 0`` only when there
      is no valid angle.
    counts: (k,) int32, number of valid angles whose nearest anchor is
      ``anchors[i]`` (of the returned, sorted anchors).
    """

    anchors: jax.Array
    error: jax.Array
    num_iterations: jax.Array
    converged: jax.Array
    counts: jax.Array


def _residuals(angles: jax.Array, anchors: jax.Array, period: float | None) -> jax.Array:
    """(k, K) signed residual angle - anchor (wrapped into [-p/2, p/2) with a period).

    Anchor-major layout: the argmin runs across k rows (elementwise over K)
    and the per-anchor sums reduce along the contiguous K axis.
    """
    r = angles[None, :] - anchors[:, None]
    if period is not None:
        r = r - period * jnp.floor(r / period + 0.5)
    return r


def _assign(angles, valid, anchors, period):
    """Nearest anchor per angle (first index on ties), its (k, K) one-hot (masked) and residuals."""
    r = _residuals(angles, anchors, period)
    idx = jnp.argmin(jnp.abs(r), axis=0).astype(jnp.int32)
    onehot = (idx[None, :] == jnp.arange(anchors.shape[0], dtype=jnp.int32)[:, None]) & valid[None, :]
    return idx, onehot, r


@functools.partial(jax.jit, static_argnames=("period",))
def _shift_impl(anchors, angles, mask, iterations, tol, period, momentum):
    anchors, angles, tol, momentum = (jnp.asarray(x, jnp.float32) for x in (anchors, angles, tol, momentum))
    iterations = jnp.asarray(iterations, jnp.int32)
    valid = jnp.isfinite(angles) if mask is None else mask & jnp.isfinite(angles)
    angles = jnp.where(valid, angles, 0.0)
    n_valid = jnp.sum(valid, dtype=jnp.int32)

    def step(a):
        idx, onehot, r = _assign(angles, valid, a, period)
        sums = jnp.sum(jnp.where(onehot, r, 0.0), axis=1)
        counts = jnp.sum(onehot, axis=1, dtype=jnp.int32)
        # eq. 4 as anchor + mean residual (= mean of the assigned angles,
        # better conditioned in float32); empty anchors stay put.
        shift = jnp.where(counts > 0, sums / jnp.maximum(counts, 1).astype(jnp.float32), 0.0)
        return idx, a + (1.0 - momentum) * shift

    def cond(state):
        _, _, it, done = state
        return (~done) & (it < iterations)

    def body(state):
        a, prev_idx, it, _ = state
        idx, new = step(a)
        delta = jnp.max(jnp.abs(new - a))
        same = jnp.all((idx == prev_idx) | ~valid)
        # undamped: an unchanged assignment means the anchors are a fixed point;
        # damped: anchors still move towards the means, so only delta counts.
        done = (delta <= tol) | (same & (momentum == 0))
        return new, idx, it + 1, done

    init = (anchors, jnp.full(angles.shape, -1, jnp.int32), jnp.zeros((), jnp.int32), n_valid == 0)
    a, _, it, done = jax.lax.while_loop(cond, body, init)
    if period is not None:
        a = a - period * jnp.floor(a / period + 0.5)
    a = jnp.sort(a)
    _, onehot, r = _assign(angles, valid, a, period)
    counts = jnp.sum(onehot, axis=1, dtype=jnp.int32)
    error = jnp.sum(jnp.where(onehot, r * r, 0.0)) / jnp.maximum(n_valid, 1).astype(jnp.float32)
    return AnchorShift(a, error, it, done, counts)


def shift_anchors(
    anchors: jax.typing.ArrayLike,
    angles: jax.typing.ArrayLike,
    iterations: int = 100,
    mask: jax.typing.ArrayLike | None = None,
    tol: float = 1e-6,
    *,
    period: float | None = None,
    momentum: float = 0.0,
) -> AnchorShift:
    """HGGD anchor shifting (eq. 3-4): Lloyd iterations of 1-D k-means (jitted).

    Each iteration assigns every valid angle to its nearest anchor (eq. 3;
    ties go to the lower anchor index) and moves each anchor to
    ``anchor + (1 - momentum) * mean(residuals of its angles)`` (eq. 4 for
    ``momentum = 0``: the least-squares anchor is the mean of its angles).
    Anchors with no assigned angle keep their value. The loop stops when

    * ``momentum == 0``: no valid angle changed its anchor since the previous
      iteration (the anchors are then a fixed point of eq. 3-4), or no anchor
      moved by more than ``tol``;
    * ``momentum > 0``: no anchor moved by more than ``tol``;

    or after ``iterations`` steps (``converged`` False). With
    ``momentum = 0`` the fitting error never increases from one iteration to
    the next (k-means monotonicity), and ``iterations=1, momentum=0.5`` is
    HGGD's training-time update (T = 1 and the (new + old)/2 moving average).

    Args:
      anchors: (k,) float, initial anchors, radians (any unit consistent with
        ``angles``), k >= 1, finite (checked when concrete), any order.
      angles: (K,) float, ground-truth angles, radians; K may be 0. Cast to
        float32. Non-finite angles are ignored (masked, also under jit).
      iterations: int >= 0 (may be traced: no recompile per value), maximum
        number of steps (HGGD: T = 1).
      mask: (K,) bool or None; False entries are ignored.
      tol: float >= 0 (may be traced), radians, anchor-movement stopping threshold.
      period: None (HGGD: an interval, no wrap) or a static float > 0 for
        periodic angles (residuals wrapped into [-period/2, period/2)).
      momentum: float in [0, 1) (may be traced): damping of each update (HGGD 0.5).

    Returns:
      ``AnchorShift(anchors (k,) float32 sorted, error () float32 mean squared
      residual, num_iterations () int32, converged () bool, counts (k,) int32)``.
      With no valid angle: anchors = sorted input, error 0, counts 0,
      num_iterations 0, converged True.

    Raises:
      ValueError: anchors not (k,) with k >= 1, angles not (K,), mask not
        (K,), iterations not an int >= 0, tol < 0, period <= 0, momentum
        outside [0, 1), non-finite concrete anchors.
      TypeError: anchors / angles not floating point, mask not bool.
    """
    _checks.check_float("anchors", anchors, _WHERE)
    _checks.check_ndim("anchors", anchors, 1, "shape (k,)", _WHERE)
    if np.shape(anchors)[0] < 1:
        raise ValueError(f"anchors in {_WHERE}: expected shape (k,) with k >= 1, got (0,)")
    _checks.check_finite("anchors", anchors, _WHERE)
    _checks.check_float("angles", angles, _WHERE)
    _checks.check_ndim("angles", angles, 1, "shape (K,)", _WHERE)
    _scalar_arg("iterations", iterations, lambda v: float(v).is_integer() and v >= 0, "an int >= 0", integer=True)
    _scalar_arg("tol", tol, lambda v: v >= 0, "a float >= 0")
    _scalar_arg("momentum", momentum, lambda v: 0.0 <= v < 1.0, "a float in [0, 1)")
    if period is not None and not (isinstance(period, (int, float)) and not isinstance(period, bool) and period > 0):
        raise ValueError(f"period in {_WHERE}: expected None or a Python float > 0, got {period!r}")
    anchors, angles = _checks.as_array(anchors), _checks.as_array(angles)
    mask = _checks.check_mask(mask, np.shape(angles)[0], "mask", _WHERE)
    return _shift_impl(anchors, angles, mask, iterations, tol, None if period is None else float(period), momentum)


def _scalar_arg(name, x, ok, what, integer=False):
    """Scalar check; the value test runs only when concrete (traced scalars are allowed)."""
    if isinstance(x, bool) or np.ndim(x) != 0:
        raise ValueError(f"{name} in {_WHERE}: expected {what} (a scalar), got {x!r}")
    dt = np.asarray(x).dtype if _checks.is_concrete(x) else x.dtype
    if integer and not np.issubdtype(dt, np.integer):
        raise ValueError(f"{name} in {_WHERE}: expected {what}, got dtype {dt}")
    if _checks.is_concrete(x) and not ok(np.asarray(x).item()):
        raise ValueError(f"{name} in {_WHERE}: expected {what}, got {x!r}")




