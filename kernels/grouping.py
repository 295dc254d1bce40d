"""Neighbourhood queries on point clouds: ball, cylinder, multi-scale cylinder, kNN.

All ops are brute force over the (M centres) x (N points) pairs, written so that
XLA never stores the (M, N) pair table: the inside test of each pair is computed
inside one fused reduction that packs the hit bits of 32 consecutive points into
one uint32 word, giving an (M, ceil(N / 32)) table. The first K hits in index
order are then found from the words alone (a prefix sum of their popcounts, a
binary search per output slot, and a select-the-r-th-set-bit within the word),
so the work after the one pass over the points is O(M (N / 32 + K log N)).
(A cumsum over the full (M, N) mask, or ``top_k`` over index keys, is what this
replaces: on an H100 the cylinder query at B=4, N=20,000, M=1,024, K=16 takes
0.23 ms this way against 3.0 ms for cumsum + searchsorted; see
bench/_kernels_grouping.py.)

order="nearest" and knn use the same blocking: one fused pass takes the minimum
key of every 32-point block, ``lax.top_k`` picks the K blocks with the smallest
minima (ties: lower block first), and a final ``top_k`` runs over only those
32 K candidates, gathered in index order. This is exact, ties included: a point
outside the chosen blocks has a (distance, index) key larger than the K block
minima that were chosen, so it cannot be among the K smallest. (``top_k`` over
full 20,000-wide rows is ~10x slower on an H100 and on the CPU.)

The multi-scale query packs all scales in one pass over the points. Some
reductions have a per-backend form, chosen with ``lax.platform_dependent``
(same bits on every backend; the tests check every form): XLA:CPU gets a
variadic reduction and int32 minima, GPUs an interleaved pack and float minima.

Conventions (the pointnet2 / graspnet-baseline CUDA ops, so ported PyTorch models
match index for index):

- ball: a point is inside when ``|p - c|^2 < radius^2`` (strict), with
  ``|d|^2 = dx*dx + dy*dy + dz*dz`` in float32.
- cylinder: local coordinates ``l = R^T (p - c)`` (the columns of R are the local
  axes in the points' frame; GraspNet: local x = approach); inside when
  ``hmin < l_x < hmax`` and ``l_y^2 + l_z^2 < radius^2`` (all strict).
- order="index": the first K hits in point-index order; slots past the hit count
  repeat the first hit. order="nearest": the K hits of smallest ``|p - c|^2``
  (Euclidean distance to the centre, for cylinders too), ascending, ties by lower
  index; slots past the hit count repeat the first (nearest) hit.
- A centre with no hit gets counts 0 and indices all 0 (the pointnet2 value);
  ``counts`` (or ``arange(K) < counts[:, None]``) tells which slots are real.

Results are NamedTuples: ``Grouped(indices, counts, hits)`` for the queries, where
``hits`` is the number of points inside before the capacity cut (``hits > K``
means the neighbourhood overflowed), and ``Knn(sq_dists, indices)`` for knn.

All computation is float32 (inputs of other float dtypes are cast). The ops take
one cloud; batch them with ``jax.vmap``. They are traceable under ``jax.jit``
(capacities, orders and multi-scale radii are static Python values); they do not
jit themselves.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxgrasp import _checks

__all__ = ["Grouped", "Knn", "ball_query", "cylinder_query", "multi_scale_cylinder_query", "knn"]

_WORD = 32  # points per packed block (bits of a uint32)
_ORDERS = ("index", "nearest")
_INF_BITS = 0x7F800000  # bit pattern of float32 +inf


class Grouped(NamedTuple):
    """Result of a ball / cylinder query for M centres with capacity K.

    Attributes:
      indices: (M, K) int32 point indices into ``points``. Slots ``>= counts``
        repeat the first entry (the first hit for order="index", the nearest for
        order="nearest"); a centre with no hit has all K entries 0.
      counts: (M,) int32 number of real entries, ``min(hits, K)``.
      hits: (M,) int32 number of points inside before the capacity cut;
        ``hits > K`` flags an overflow.
    """

    indices: jax.Array
    counts: jax.Array
    hits: jax.Array


class Knn(NamedTuple):
    """Result of :func:`knn` for M queries and k neighbours.

    Attributes:
      sq_dists: (M, k) float32 squared Euclidean distances in the points' units
        squared, ascending; ``+inf`` in slots with no valid point left.
      indices: (M, k) int32 point indices, ties by lower index; ``N`` (one past
        the last point) in the ``+inf`` slots.
    """

    sq_dists: jax.Array
    indices: jax.Array


# --------------------------------------------------------------------------- checks


def _as_cloud(name: str, x: Any, where: str, rows: str) -> jax.Array:
    shape = tuple(np.shape(x))
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(f"{name} in {where}: expected shape ({rows}, 3), got {_checks.shape_str(shape)}")
    _checks.check_float(name, x, where)
    _checks.check_finite(name, x, where)
    return jnp.asarray(x, jnp.float32)


def _as_mask(mask: Any, n: int, where: str) -> jax.Array | None:
    if mask is None:
        return None
    shape = tuple(np.shape(mask))
    if shape != (n,):
        raise ValueError(f"mask in {where}: expected shape ({n},) matching points, got {_checks.shape_str(shape)}")
    dt = mask.dtype if hasattr(mask, "dtype") else np.asarray(mask).dtype
    if dt != np.bool_:
        raise TypeError(f"mask in {where}: expected a bool array, got dtype {dt}")
    return jnp.asarray(mask)


def _check_capacity(name: str, k: Any, where: str) -> int:
    if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)):
        raise TypeError(f"{name} in {where}: expected a static Python int >= 1, got {k!r} ({type(k).__name__})")
    if k < 1:
        raise ValueError(f"{name} in {where}: expected an int >= 1, got {k}")
    return int(k)


def _check_order(order: Any, where: str) -> str:
    if order not in _ORDERS:
        raise ValueError(f"order in {where}: expected one of {_ORDERS}, got {order!r}")
    return order


def _as_scalar(name: str, x: Any, where: str, positive: bool = False) -> jax.Array:
    """A float32 scalar; concrete values are checked finite (and > 0 if asked)."""
    if np.shape(x) != ():
        raise ValueError(f"{name} in {where}: expected a scalar, got shape {_checks.shape_str(np.shape(x))}")
    if _checks.is_concrete(x):
        v = float(np.asarray(x))
        if not np.isfinite(v):
            raise ValueError(f"{name} in {where}: expected a finite value, got {v}")
        if positive and v <= 0:
            raise ValueError(f"{name} in {where}: expected a value > 0, got {v}")
    return jnp.asarray(x, jnp.float32)


def _as_height(hmin: Any, hmax: Any, where: str) -> tuple[jax.Array, jax.Array]:
    lo = _as_scalar("hmin", hmin, where)
    hi = _as_scalar("hmax", hmax, where)
    if _checks.is_concrete(hmin) and _checks.is_concrete(hmax) and not float(np.asarray(hmin)) < float(np.asarray(hmax)):
        raise ValueError(f"hmin, hmax in {where}: expected hmin < hmax, got hmin={float(np.asarray(hmin))}, hmax={float(np.asarray(hmax))}")
    return lo, hi


def _as_rotations(rotations: Any, m: int, where: str) -> jax.Array:
    shape = tuple(np.shape(rotations))
    if shape != (m, 3, 3):
        raise ValueError(f"rotations in {where}: expected shape ({m}, 3, 3) matching centers, got {_checks.shape_str(shape)}")
    _checks.check_float("rotations", rotations, where)
    _checks.check_finite("rotations", rotations, where)
    return jnp.asarray(rotations, jnp.float32)


# ------------------------------------------------------------------ packed blocks


def _pad_points(points: jax.Array, mask: jax.Array | None, min_points: int = 1):
    """Pad the cloud to a whole number of 32-point words (at least ``min_points``).

    Returns (px, py, pz) each (Np,), valid (Np,) bool, W = Np / 32.
    Padding points are invalid (and placed at the origin, never NaN).
    """
    n = points.shape[0]
    w = max(-(-n // _WORD), -(-min_points // _WORD), 1)
    pad = w * _WORD - n
    valid = jnp.ones((n,), bool) if mask is None else mask
    valid = jnp.pad(valid, (0, pad))
    p = jnp.pad(points, ((0, pad), (0, 0)))
    return (p[:, 0], p[:, 1], p[:, 2]), valid, w


def _pack(hit: jax.Array, w: int) -> jax.Array:
    """(..., 32 W) bool -> (..., W) uint32, bit j of word i = hit[..., 32 i + j].

    One fused reduction: XLA computes the inside test of each element in the
    reduction's input, so the (M, N) mask is never stored."""
    bits = hit.reshape(hit.shape[:-1] + (w, _WORD)).astype(jnp.uint32)
    return jnp.sum(bits << jnp.arange(_WORD, dtype=jnp.uint32), axis=-1, dtype=jnp.uint32)


def _pack_variadic(hits: Sequence[jax.Array], w: int) -> tuple[jax.Array, ...]:
    """S masks packed by ONE variadic reduction (each element's shared
    subexpressions computed once): the fastest form on XLA:CPU."""
    lead = hits[0].shape[:-1]
    shifts = jnp.arange(_WORD, dtype=jnp.uint32)
    ops = tuple(h.reshape(lead + (w, _WORD)).astype(jnp.uint32) << shifts for h in hits)
    zeros = tuple(jnp.uint32(0) for _ in hits)
    return tuple(lax.reduce(ops, zeros, lambda xs, ys: tuple(x | y for x, y in zip(xs, ys)), (len(lead) + 1,)))


def _pack_interleaved(hits: Sequence[jax.Array], w: int) -> tuple[jax.Array, ...]:
    """S <= 4 masks packed by one plain reduction into words holding g = 32 / S'
    points x S' scales (bit j S' + s, S' the next power of two >= S), then
    de-interleaved per scale by elementwise bit moves on the small word table:
    the fastest form on GPU, where XLA's variadic reduction is slow."""
    s = len(hits)
    sp = 1 << (s - 1).bit_length()
    g = _WORD // sp
    lead = hits[0].shape[:-1]
    code = hits[0].astype(jnp.uint32)
    for i in range(1, s):
        code = code | (hits[i].astype(jnp.uint32) << i)
    code = code.reshape(lead + (w * sp, g)) << (jnp.arange(g, dtype=jnp.uint32) * sp)
    comb = jnp.sum(code, axis=-1, dtype=jnp.uint32)  # (..., W sp)
    out = []
    for i in range(s):
        sub = jnp.zeros_like(comb)
        for j in range(g):
            sub = sub | (((comb >> (j * sp + i)) & jnp.uint32(1)) << j)
        sub = sub.reshape(lead + (w, sp)) << (jnp.arange(sp, dtype=jnp.uint32) * g)
        out.append(jnp.sum(sub, axis=-1, dtype=jnp.uint32))
    return tuple(out)


def _pack_many(hits: Sequence[jax.Array], w: int) -> tuple[jax.Array, ...]:
    """S masks (..., 32 W) bool -> S packed word tables (..., W) uint32, in one
    pass over the points (per-backend form, same bits)."""
    if len(hits) == 1:
        return (_pack(hits[0], w),)
    if len(hits) > 4:
        return _pack_many(hits[:4], w) + _pack_many(hits[4:], w)
    return tuple(lax.platform_dependent(cpu=lambda: _pack_variadic(hits, w), default=lambda: _pack_interleaved(hits, w)))


def _block_mins_bits(hits: Sequence[jax.Array], d2: jax.Array, w: int) -> tuple[jax.Array, ...]:
    """XLA:CPU form of :func:`_block_mins`: one variadic min-reduction on the int32
    bit patterns (monotone for non-negative floats; XLA:CPU's NaN-propagating
    float min-reduction is ~7x slower)."""
    lead = hits[0].shape[:-1]
    bits = lax.bitcast_convert_type(d2, jnp.int32)
    ops = tuple(jnp.where(h, bits, jnp.int32(_INF_BITS)).reshape(lead + (w, _WORD)) for h in hits)
    inits = tuple(jnp.int32(_INF_BITS) for _ in hits)
    out = lax.reduce(ops, inits, lambda xs, ys: tuple(jnp.minimum(x, y) for x, y in zip(xs, ys)), (len(lead) + 1,))
    return tuple(lax.bitcast_convert_type(m, jnp.float32) for m in out)


def _block_mins_float(hits: Sequence[jax.Array], d2: jax.Array, w: int) -> tuple[jax.Array, ...]:
    """GPU form of :func:`_block_mins`: one float min-reduction per mask (XLA's
    GPU int32 min-reduction measured ~10x slower on an H100)."""
    lead = hits[0].shape[:-1]
    return tuple(jnp.min(jnp.where(h, d2, jnp.inf).reshape(lead + (w, _WORD)), axis=-1) for h in hits)


def _block_mins(hits: Sequence[jax.Array], d2: jax.Array, w: int) -> tuple[jax.Array, ...]:
    """Per 32-point block, the minimum of d2 (float32 >= 0) over each mask's
    hits: S arrays (..., W) float32 (+inf where a block has no hit)."""
    return tuple(
        lax.platform_dependent(cpu=lambda: _block_mins_bits(hits, d2, w), default=lambda: _block_mins_float(hits, d2, w))
    )


def _popcount_total(words: jax.Array) -> jax.Array:
    return jnp.sum(lax.population_count(words).astype(jnp.int32), axis=-1)


def _lower_bound(cs: jax.Array, target: jax.Array) -> jax.Array:
    """For each row of a non-decreasing (R, W) int32 table, the number of entries
    < target (= first position with cs >= target); target (K,) -> (R, K) int32."""
    r, w = cs.shape
    pos = jnp.zeros((r, target.shape[0]), jnp.int32)
    for b in reversed(range(w.bit_length())):
        cand = pos + (1 << b)
        val = jnp.take_along_axis(cs, jnp.clip(cand - 1, 0, w - 1), axis=1)
        pos = jnp.where((cand <= w) & (val < target[None, :]), cand, pos)
    return pos


def _select_bit(word: jax.Array, rank: jax.Array) -> jax.Array:
    """Position (0..31) of the set bit of rank ``rank`` (0 = lowest) in ``word``."""
    pos = jnp.zeros(rank.shape, jnp.int32)
    for width in (16, 8, 4, 2, 1):
        c = lax.population_count(word & jnp.uint32((1 << width) - 1)).astype(jnp.int32)
        go = rank >= c
        rank = jnp.where(go, rank - c, rank)
        pos = jnp.where(go, pos + width, pos)
        word = jnp.where(go, word >> width, word)
    return pos


def _first_k(words: jax.Array, k: int) -> Grouped:
    """First k set bits (in index order) of each row of packed words (R, W)."""
    pc = lax.population_count(words).astype(jnp.int32)
    cs = jnp.cumsum(pc, axis=1)
    total = cs[:, -1]
    target = jnp.arange(1, k + 1, dtype=jnp.int32)
    w = jnp.minimum(_lower_bound(cs, target), words.shape[1] - 1)
    before = jnp.take_along_axis(cs - pc, w, axis=1)
    word = jnp.take_along_axis(words, w, axis=1)
    idx = w * _WORD + _select_bit(word, target[None, :] - 1 - before)
    return _finish(idx, total, k)


def _finish(idx: jax.Array, total: jax.Array, k: int) -> Grouped:
    """Pad slots past the hit count with the first entry (0 when no hit)."""
    real = jnp.arange(k, dtype=jnp.int32)[None, :] < total[:, None]
    first = jnp.where(total[:, None] > 0, idx[:, :1], 0)
    idx = jnp.where(real, idx, first).astype(jnp.int32)
    return Grouped(idx, jnp.minimum(total, k).astype(jnp.int32), total.astype(jnp.int32))


def _k_smallest(block_min: jax.Array, key_at, k: int) -> tuple[jax.Array, jax.Array]:
    """Exact k smallest keys per row, ties by lower index, from 32-point blocks.

    block_min: (R, W) float32, min key of each block (+inf for no candidate).
    key_at: cand (R, C) int32 point indices -> (R, C) float32 keys (same formula).
    Returns (keys (R, k) ascending, indices (R, k) int32).
    """
    r, w = block_min.shape
    kb = min(k, w)
    _, blocks = lax.top_k(-block_min, kb)  # smallest minima; ties -> lower block
    blocks = jnp.sort(blocks, axis=1)  # candidates in index order, so top_k ties go to lower index
    cand = (blocks[:, :, None] * _WORD + jnp.arange(_WORD, dtype=jnp.int32)).reshape(r, kb * _WORD)
    neg, j = lax.top_k(-key_at(cand), k)
    return -neg, jnp.take_along_axis(cand, j, axis=1)


# ----------------------------------------------------------------------- geometry


def _sq_dist(px, py, pz, cx, cy, cz):
    dx, dy, dz = px - cx, py - cy, pz - cz
    return dx * dx + dy * dy + dz * dz


def _local(px, py, pz, c, rot):
    """Local cylinder coordinates (x, y^2 + z^2) of points for centres c (M, 3),
    rotations rot (M, 3, 3); px.. broadcast against (M, 1)."""
    dx, dy, dz = px - c[:, 0:1], py - c[:, 1:2], pz - c[:, 2:3]

    def axis(j):
        return dx * rot[:, 0, j, None] + dy * rot[:, 1, j, None] + dz * rot[:, 2, j, None]

    lx, ly, lz = axis(0), axis(1), axis(2)
    return lx, ly * ly + lz * lz


def _gather(coords, valid, cand):
    (px, py, pz) = coords
    return px[cand], py[cand], pz[cand], valid[cand]


def _ball_keys(coords, valid, centers, r2):
    px, py, pz = (a[None, :] for a in coords)
    c = centers
    d2 = _sq_dist(px, py, pz, c[:, 0:1], c[:, 1:2], c[:, 2:3])
    return d2, valid[None, :] & (d2 < r2)


# ---------------------------------------------------------------------------- ops


def ball_query(
    points: jax.typing.ArrayLike,
    centers: jax.typing.ArrayLike,
    radius: jax.typing.ArrayLike,
    max_samples: int,
    mask: jax.typing.ArrayLike | None = None,
    order: str = "index",
) -> Grouped:
    """Points within a ball around each centre (pointnet2 ``ball_query``).

    Args:
      points: (N, 3) float, any frame, metres.
      centers: (M, 3) float, same frame, metres.
      radius: scalar float > 0, metres (Python number or traced scalar). A point
        is inside when ``|p - c|^2 < radius^2`` (strict, as pointnet2). Under jit
        a traced radius <= 0 gives no hits.
      max_samples: K, static int >= 1, the capacity per centre.
      mask: optional (N,) bool, False excludes a point.
      order: "index" (first K hits by point index, pointnet2) or "nearest"
        (K hits of smallest distance, ascending, ties by lower index).

    Returns:
      Grouped(indices (M, K) int32, counts (M,) int32, hits (M,) int32); see
      :class:`Grouped` for the padding (first entry; 0 when no hit).

    Raises:
      ValueError for shapes other than (N, 3) / (M, 3) / (N,), a concrete
      non-finite input or radius <= 0, K < 1, an unknown order; TypeError for
      non-float coordinates, a non-bool mask or a non-int K. Under jit,
      non-finite points never count as inside (comparisons with NaN are False).
    """
    where = "ball_query"
    pts = _as_cloud("points", points, where, "N")
    ctr = _as_cloud("centers", centers, where, "M")
    msk = _as_mask(mask, pts.shape[0], where)
    k = _check_capacity("max_samples", max_samples, where)
    order = _check_order(order, where)
    r = _as_scalar("radius", radius, where, positive=True)
    r2 = jnp.where(r > 0, r * r, 0.0)

    coords, valid, w = _pad_points(pts, msk, k if order == "nearest" else 1)
    d2, hit = _ball_keys(coords, valid, ctr, r2)
    if order == "index":
        return _first_k(_pack(hit, w), k)

    total = _popcount_total(_pack(hit, w))
    (block_min,) = _block_mins((hit,), d2, w)

    def key_at(cand):
        px, py, pz, ok = _gather(coords, valid, cand)
        d = _sq_dist(px, py, pz, ctr[:, 0:1], ctr[:, 1:2], ctr[:, 2:3])
        return jnp.where(ok & (d < r2), d, jnp.inf)

    _, idx = _k_smallest(block_min, key_at, k)
    return _finish(idx, total, k)


def cylinder_query(
    points: jax.typing.ArrayLike,
    centers: jax.typing.ArrayLike,
    rotations: jax.typing.ArrayLike,
    radius: jax.typing.ArrayLike,
    hmin: jax.typing.ArrayLike,
    hmax: jax.typing.ArrayLike,
    max_samples: int,
    mask: jax.typing.ArrayLike | None = None,
    order: str = "index",
) -> Grouped:
    """Points inside an oriented cylinder around each centre (graspnet-baseline
    ``cylinder_query``).

    The cylinder of centre c and rotation R has its axis along R's first column
    (GraspNet: the approach direction). With local coordinates
    ``l = R^T (p - c)``, a point is inside when ``hmin < l_x < hmax`` and
    ``l_y^2 + l_z^2 < radius^2`` (all strict, as the CUDA kernel).

    Args:
      points: (N, 3) float, any frame, metres.
      centers: (M, 3) float, same frame, metres.
      rotations: (M, 3, 3) float; columns are the local axes in the points' frame
        (orthonormal; not checked).
      radius: scalar float > 0, metres. Under jit a traced radius <= 0 gives no hits.
      hmin, hmax: scalar floats, metres along the local x axis, hmin < hmax.
        Under jit, traced hmin >= hmax gives no hits.
      max_samples: K, static int >= 1.
      mask: optional (N,) bool, False excludes a point.
      order: "index" (first K hits by index) or "nearest" (K hits of smallest
        Euclidean distance ``|p - c|^2``, ascending, ties by lower index).

    Returns:
      Grouped(indices (M, K) int32, counts (M,) int32, hits (M,) int32).

    Raises:
      ValueError / TypeError as :func:`ball_query`, plus rotations not (M, 3, 3)
      and (concrete) hmin >= hmax.
    """
    where = "cylinder_query"
    pts = _as_cloud("points", points, where, "N")
    ctr = _as_cloud("centers", centers, where, "M")
    rot = _as_rotations(rotations, ctr.shape[0], where)
    msk = _as_mask(mask, pts.shape[0], where)
    k = _check_capacity("max_samples", max_samples, where)
    order = _check_order(order, where)
    r = _as_scalar("radius", radius, where, positive=True)
    lo, hi = _as_height(hmin, hmax, where)
    return _cylinders(pts, ctr, rot, (r,), (k,), lo, hi, msk, order)[0]


def multi_scale_cylinder_query(
    points: jax.typing.ArrayLike,
    centers: jax.typing.ArrayLike,
    rotations: jax.typing.ArrayLike,
    radii: Sequence[float],
    max_samples: Sequence[int],
    hmin: jax.typing.ArrayLike,
    hmax: jax.typing.ArrayLike,
    mask: jax.typing.ArrayLike | None = None,
    order: str = "index",
) -> tuple[Grouped, ...]:
    """:func:`cylinder_query` at several radii sharing one height range, in one pass.

    The local coordinates of every (centre, point) pair are computed once and the
    S inside tests are packed together in one fused reduction; results equal S
    separate :func:`cylinder_query` calls exactly.

    Args:
      points, centers, rotations, hmin, hmax, mask, order: as :func:`cylinder_query`.
      radii: static tuple of S floats > 0, metres (e.g. MSGeoGrasp
        (0.0125, 0.025, 0.0375, 0.05)); any order.
      max_samples: static tuple of S ints >= 1, the capacity of each scale
        (e.g. (16, 24, 24, 32)).

    Returns:
      tuple of S :class:`Grouped`, the s-th with indices (M, max_samples[s]).

    Raises:
      as :func:`cylinder_query`; also ValueError when radii and max_samples are
      empty, not static, or of different lengths.
    """
    where = "multi_scale_cylinder_query"
    pts = _as_cloud("points", points, where, "N")
    ctr = _as_cloud("centers", centers, where, "M")
    rot = _as_rotations(rotations, ctr.shape[0], where)
    msk = _as_mask(mask, pts.shape[0], where)
    order = _check_order(order, where)
    if not isinstance(radii, (tuple, list)) or not isinstance(max_samples, (tuple, list)):
        raise ValueError(f"radii, max_samples in {where}: expected static tuples, got {type(radii).__name__}, {type(max_samples).__name__}")
    if len(radii) == 0 or len(radii) != len(max_samples):
        raise ValueError(f"radii, max_samples in {where}: expected two non-empty tuples of one length, got lengths {len(radii)} and {len(max_samples)}")
    ks = tuple(_check_capacity(f"max_samples[{i}]", k, where) for i, k in enumerate(max_samples))
    rs = []
    for i, r in enumerate(radii):
        if not _checks.is_concrete(r):
            raise ValueError(f"radii[{i}] in {where}: expected a static Python float, got a traced value")
        rs.append(_as_scalar(f"radii[{i}]", r, where, positive=True))
    lo, hi = _as_height(hmin, hmax, where)
    return _cylinders(pts, ctr, rot, tuple(rs), ks, lo, hi, msk, order)


def _cylinders(pts, ctr, rot, radii, ks, lo, hi, msk, order) -> tuple[Grouped, ...]:
    s = len(radii)
    r2 = [jnp.where(r > 0, r * r, 0.0) for r in radii]
    coords, valid, w = _pad_points(pts, msk, max(ks) if order == "nearest" else 1)
    px, py, pz = (a[None, :] for a in coords)
    lx, rho2 = _local(px, py, pz, ctr, rot)  # (M, Np), fused into the reduction below
    inside_h = valid[None, :] & (lx > lo) & (lx < hi)
    hits = tuple(inside_h & (rho2 < r2[i]) for i in range(s))
    if order == "index":
        words = _pack_many(hits, w)  # one pass for all scales
        return tuple(_first_k(words[i], ks[i]) for i in range(s))

    d2 = _sq_dist(px, py, pz, ctr[:, 0:1], ctr[:, 1:2], ctr[:, 2:3])
    words = _pack_many(hits, w)
    block_min = _block_mins(hits, d2, w)
    out = []
    for i in range(s):

        def key_at(cand, i=i):
            cx, cy, cz, ok = _gather(coords, valid, cand)
            clx, crho2 = _local(cx, cy, cz, ctr, rot)
            d = _sq_dist(cx, cy, cz, ctr[:, 0:1], ctr[:, 1:2], ctr[:, 2:3])
            inside = ok & (clx > lo) & (clx < hi) & (crho2 < r2[i])
            return jnp.where(inside, d, jnp.inf)

        _, idx = _k_smallest(block_min[i], key_at, ks[i])
        out.append(_finish(idx, _popcount_total(words[i]), ks[i]))
    return tuple(out)


def knn(
    queries: jax.typing.ArrayLike,
    points: jax.typing.ArrayLike,
    k: int,
    mask: jax.typing.ArrayLike | None = None,
) -> Knn:
    """The k nearest points of each query (exact brute force).

    Args:
      queries: (M, 3) float, any frame, metres.
      points: (N, 3) float, same frame, metres.
      k: static int >= 1 (may exceed N or the number of valid points).
      mask: optional (N,) bool, False excludes a point.

    Returns:
      Knn(sq_dists (M, k) float32 ascending, squared metres, computed as
      ``dx*dx + dy*dy + dz*dz``; indices (M, k) int32, ties by lower index).
      Slots past the number of valid points hold sq_dist ``+inf`` and index
      ``N`` (one past the last point; never NaN).

    Raises:
      ValueError for shapes other than (M, 3) / (N, 3) / (N,), concrete
      non-finite inputs, k < 1; TypeError for non-float coordinates, a non-bool
      mask or a non-int k. Under jit, points whose squared distance is not
      finite are treated as masked.
    """
    where = "knn"
    q = _as_cloud("queries", queries, where, "M")
    pts = _as_cloud("points", points, where, "N")
    msk = _as_mask(mask, pts.shape[0], where)
    k = _check_capacity("k", k, where)
    n = pts.shape[0]
    coords, valid, w = _pad_points(pts, msk, k)
    px, py, pz = (a[None, :] for a in coords)
    qx, qy, qz = q[:, 0:1], q[:, 1:2], q[:, 2:3]
    d2 = _sq_dist(px, py, pz, qx, qy, qz)
    (block_min,) = _block_mins((valid[None, :] & (d2 < jnp.inf),), d2, w)

    def key_at(cand):
        cx, cy, cz, ok = _gather(coords, valid, cand)
        d = _sq_dist(cx, cy, cz, qx, qy, qz)
        return jnp.where(ok & (d < jnp.inf), d, jnp.inf)

    sq, idx = _k_smallest(block_min, key_at, k)
    real = sq < jnp.inf
    return Knn(jnp.where(real, sq, jnp.inf), jnp.where(real, idx, n).astype(jnp.int32))
