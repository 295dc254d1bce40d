"""Farthest point sampling (FPS) with a static sample count and a validity mask.

The loop runs ``num_samples - 1`` sequential picks. Each pick is one pass
over the cloud: squared distance of every point to the last pick, running
minimum update and the argmax giving the next pick, fused into one XLA
reduction (the min-distance vector is a second output of it). Two lowerings,
chosen per platform with ``lax.platform_dependent``, compute the same
function bit for bit:

* GPU / default: ``lax.scan`` unrolled 16 picks per iteration; the argmax
  reduction carries the winner's coordinates. About two kernels per pick
  (XLA splits a long row reduction in two): B=4, N=20,000, M=1,024 takes
  4.7 ms on an H100 (jax 0.11.2), about 4.5 us a pick whatever B is. Going
  under ~2.5 ms needs one kernel for the whole loop: ``backend="pallas"``
  (``sampling_pallas``, a Pallas/Triton kernel with the cloud on chip).
* CPU: ``lax.fori_loop`` over an (N/128, 128) layout with the argmax split
  into vectorisable max / min reductions (XLA:CPU runs a (value, index)
  reduction element by element, 7x slower).

The public function checks its arguments, then calls a jitted core
(``num_samples`` static), so an eager call compiles once per shape.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _checks

__all__ = ["farthest_point_sample"]

_WHERE = "farthest_point_sample"


def farthest_point_sample(
    points: jax.typing.ArrayLike,
    num_samples: int,
    mask: jax.typing.ArrayLike | None = None,
    *,
    backend: str = "jnp",
) -> tuple[jax.Array, jax.Array]:
    """Farthest point sampling of ``num_samples`` indices.

    The first pick is the first valid point (lowest index with ``mask`` True
    and finite coordinates). Every later pick is the valid point not picked
    yet with the largest squared distance to its nearest picked point; ties
    go to the lowest index (``np.argmax`` order). Squared distances are
    computed in float32 as ``(dx*dx + dy*dy) + dz*dz`` with
    ``d = p - p_last``, in that order, so the result equals a plain float32
    numpy loop doing the same arithmetic.

    Differs from the pointnet2 CUDA op in two documented ways: the start is
    the first *valid* point (pointnet2 always starts at index 0), and a point
    already picked is never picked again, so with duplicate points the
    first ``count`` indices are always distinct.

    Args:
      points: (N, 3) or (..., N, 3) float array, any frame, metres (any unit
        works: only distances are compared). Leading dims are batch dims
        (vmapped on GPU, a sequential ``lax.map`` on CPU, which is faster
        there); ``jax.vmap`` over this function works too. Computed in
        float32 (float64 inputs are cast down).
      num_samples: M, static Python int >= 1.
      mask: (N,) or (..., N) bool, or None for all valid. Points with mask
        False or with a non-finite coordinate are never picked (non-finite
        points are masked, never raise, also under jit).
      backend: "jnp" (default: the XLA lowerings above, on every platform)
        or "pallas": ``sampling_pallas.farthest_point_sample_pallas``, the
        whole pick loop in one Pallas/Triton kernel, same results bit for
        bit. On a GPU backend it runs the Triton kernel; on any other
        backend it runs the same kernel through the Pallas interpreter
        (slow: for tests only). "jnp" stays the default, also on GPU, until
        the Pallas kernel has been measured there.

    Returns:
      indices: (M,) / (..., M) int32 indices into ``points``. Entries
        ``[count:]`` are padding and repeat the first pick ``indices[0]``.
        When no point is valid (or N == 0) all entries are 0.
      count: () / (...) int32, ``min(M, number of valid points)``.

    Raises:
      ValueError: points not (..., N, 3), mask shape not points.shape[:-1],
        num_samples not an int >= 1, backend not "jnp" / "pallas".
      TypeError: points not floating point, mask not bool.

    Differentiable callers: the points are ``stop_gradient``-ed (integer
    outputs); ``jax.grad`` through code that gathers ``points[indices]`` works.
    """
    if backend not in ("jnp", "pallas"):
        raise ValueError(f"backend in {_WHERE}: expected 'jnp' or 'pallas', got {backend!r}")
    points, mask, num_samples, _ = check_fps_inputs(points, num_samples, mask)
    # indices carry no gradient; without this, jax.grad through a caller (w.r.t. the points)
    # fails inside the loop (a symbolic-zero tangent reaches a reshape)
    points = jax.lax.stop_gradient(points)
    if backend == "pallas":
        from . import sampling_pallas  # imported on use: keeps jax.experimental.pallas out of plain imports

        return sampling_pallas.farthest_point_sample_pallas(
            points, num_samples, mask, interpret=jax.default_backend() != "gpu"
        )
    return _fps_batched(points, mask, num_samples)


@functools.partial(jax.jit, static_argnums=2)
def _fps_batched(points, mask, m):
    lead = points.shape[:-2]
    if not lead:
        return _fps_single(points, mask, m)
    n = points.shape[-2]
    b = int(np.prod(lead))
    p, k = points.reshape(b, n, 3), mask.reshape(b, n)
    one = functools.partial(_fps_single, m=m)
    # CPU: one cloud after the other (its working set stays in cache; 1.5x
    # faster than vmap at B=4, N=20k). GPU: all clouds in each kernel.
    idx, count = jax.lax.platform_dependent(
        p, k, cpu=lambda p, k: jax.lax.map(lambda a: one(*a), (p, k)), default=jax.vmap(one)
    )
    return idx.reshape(lead + (m,)), count.reshape(lead)


_COLS = 128  # CPU path: points laid out as (rows, _COLS), reductions over rows first


def _fps_single(points: jax.Array, mask: jax.Array, m: int) -> tuple[jax.Array, jax.Array]:
    idx, count, _ = _fps_core(points, mask, m)
    return idx, count


def _fps_core(points: jax.Array, mask: jax.Array, m: int, loop=None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """FPS of one cloud; also returns the running min squared distance (N,)
    float32 to picks 0..M-2 (the last pick is never measured from), -1 at
    those picks and at invalid points; when count < M every valid point is
    picked and all entries are -1. ``loop`` forces one lowering (tests);
    None picks it per platform."""
    n = points.shape[0]
    if n == 0:
        return jnp.zeros((m,), jnp.int32), jnp.zeros((), jnp.int32), jnp.zeros((0,), jnp.float32)
    valid = mask & jnp.all(jnp.isfinite(points), axis=-1)
    n_valid = jnp.sum(valid, dtype=jnp.int32)
    count = jnp.minimum(n_valid, m).astype(jnp.int32)
    first = jnp.argmax(valid).astype(jnp.int32)  # 0 when nothing is valid
    # Masked / non-finite points take the first valid point's coordinates so
    # every distance is finite; their running min starts (and stays) at -1,
    # below any real squared distance, so they are never the argmax. The
    # last pick's entry is set to -1 in the step that uses it.
    clean = jnp.where(valid[:, None], points, points[first][None, :])
    iota = jnp.arange(n, dtype=jnp.int32)
    min_d = jnp.where(valid & (iota != first), jnp.float32(jnp.inf), jnp.float32(-1.0))
    idx = jnp.zeros((m,), jnp.int32).at[0].set(first)
    if m > 1:
        args = (clean, min_d, first, idx)
        if loop is None:
            idx, min_d = jax.lax.platform_dependent(
                *args, cpu=functools.partial(_loop_cpu, m=m), default=functools.partial(_loop_flat, m=m)
            )
        else:
            idx, min_d = loop(*args, m=m)
    idx = jnp.where(jnp.arange(m) < count, idx, first)
    return idx, count, min_d


def _square(x):
    # max(x*x, 0) == x*x for finite x, but LLVM cannot contract a product
    # that goes through max into the following add: without it XLA (CPU,
    # seen on jax 0.9) emits fma(dz, dz, fma(dx, dx, dy*dy)), which differs
    # from numpy's separately rounded products in the last bit.
    return jnp.maximum(x * x, jnp.float32(0.0))


def _sqdist(x, y, z, p):
    """(dx*dx + dy*dy) + dz*dz in float32, this order, each product rounded
    on its own (no fused multiply-add), so it equals the numpy expression."""
    dx = x - p[0]
    dy = y - p[1]
    dz = z - p[2]
    return (_square(dx) + _square(dy)) + _square(dz)


_UNROLL = 16  # GPU path: picks per loop iteration (amortises the loop's own kernels)


def _argmax_with_coords(a, b):
    """Reduction step over (value, index, x, y, z): larger value wins, ties to
    the lower index; the winner's coordinates ride along, so the next step
    needs no gather."""
    take_a = (a[0] > b[0]) | ((a[0] == b[0]) & (a[1] < b[1]))
    return tuple(jnp.where(take_a, u, v) for u, v in zip(a, b))


def _loop_flat(clean, min_d, first, idx, m):
    """GPU / default path: per pick one fused pass over the cloud (distance,
    running min, argmax carrying the winner's coordinates). XLA:GPU splits
    an argmax over N > ~8k into a partial and a final reduction, so a pick
    costs two kernels; the picks come out as scan outputs (no per-pick
    dynamic-update-slice) and the scan is unrolled to hide the loop's own
    kernels. H100, B=4, N=20000, M=1024: 4.5 ms (9.1 ms for the plain
    fori_loop + jnp.argmax + index write form)."""
    n = clean.shape[0]
    xs, ys, zs = clean[:, 0], clean[:, 1], clean[:, 2]
    iota = jnp.arange(n, dtype=jnp.int32)
    neg = jnp.float32(-1.0)
    init = (jnp.float32(-jnp.inf), jnp.int32(n), jnp.float32(0), jnp.float32(0), jnp.float32(0))

    def body(carry, _):
        min_d, last, lp = carry
        d = _sqdist(xs, ys, zs, lp)
        # Already-picked (and masked) points hold -1; the last pick becomes -1.
        min_d = jnp.where(iota == last, neg, jnp.minimum(min_d, d))
        _, nxt, x, y, z = jax.lax.reduce((min_d, iota, xs, ys, zs), init, _argmax_with_coords, (0,))
        return (min_d, nxt, (x, y, z)), nxt

    lp0 = (xs[first], ys[first], zs[first])
    (min_d, _, _), picks = jax.lax.scan(body, (min_d, first, lp0), None, length=m - 1, unroll=min(_UNROLL, m - 1))
    return idx.at[1:].set(picks), min_d


def _loop_cpu(clean, min_d, first, idx, m):
    """CPU path. XLA:CPU runs a variadic (value, index) argmax reduction
    element by element; here the cloud is laid out as (R, _COLS) and the
    argmax is split into vectorised max / min reductions over the rows,
    then over the _COLS column results (same lowest-index tie rule)."""
    n = clean.shape[0]
    c = _COLS
    r = -(-n // c)
    pad = r * c - n
    big = jnp.int32(r * c)
    neg = jnp.float32(-1.0)
    grid = lambda a, v: jnp.pad(a, (0, pad), constant_values=v).reshape(r, c)
    xs, ys, zs = (grid(clean[:, k], 0.0) for k in range(3))
    min_d = grid(min_d, -1.0)
    flat = jnp.arange(r * c, dtype=jnp.int32).reshape(r, c)
    barrier = jax.lax.optimization_barrier

    def body(i, carry):
        min_d, last, idx = carry
        lr, lc = last // c, last % c
        d = _sqdist(xs, ys, zs, (xs[lr, lc], ys[lr, lc], zs[lr, lc]))
        min_d = jnp.where(flat == last, neg, jnp.minimum(min_d, d))
        col_max = jnp.max(min_d, axis=0)
        col_arg = jnp.min(jnp.where(min_d == col_max[None, :], flat, big), axis=0)
        col_max, col_arg = barrier((col_max, col_arg))
        top = jnp.max(col_max)
        nxt = jnp.min(jnp.where(col_max == top, col_arg, big))
        return min_d, nxt, idx.at[i].set(nxt)

    min_d, _, idx = jax.lax.fori_loop(1, m, body, (min_d, first, idx))
    return idx, min_d.reshape(-1)[:n]


def check_fps_inputs(points, num_samples, mask):
    """Shared argument checks of the FPS front ends (jnp and Pallas).

    Returns (points float32 (..., N, 3), mask bool (..., N), num_samples int, leading dims).
    """
    if not isinstance(num_samples, (int, np.integer)) or isinstance(num_samples, bool) or num_samples < 1:
        raise ValueError(f"num_samples in {_WHERE}: expected a static Python int >= 1, got {num_samples!r}")
    _checks.check_float("points", points, _WHERE)
    _checks.check_trailing_shape("points", points, (3,), _WHERE)
    if np.ndim(points) < 2:
        raise ValueError(f"points in {_WHERE}: expected shape (..., N, 3), got {_checks.shape_str(np.shape(points))}")
    points = jnp.asarray(points, jnp.float32)
    if mask is None:
        mask = jnp.ones(points.shape[:-1], bool)
    else:
        if tuple(np.shape(mask)) != tuple(points.shape[:-1]):
            raise ValueError(
                f"mask in {_WHERE}: expected shape {_checks.shape_str(points.shape[:-1])} (points.shape[:-1]), "
                f"got {_checks.shape_str(np.shape(mask))}"
            )
        mdt = mask.dtype if hasattr(mask, "dtype") else np.asarray(mask).dtype
        if mdt != np.bool_:
            raise TypeError(f"mask in {_WHERE}: expected a bool array, got dtype {mdt}")
        mask = jnp.asarray(mask)
    return points, mask, int(num_samples), tuple(points.shape[:-2])
