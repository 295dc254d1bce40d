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

On the CPU, knn and order="nearest" ball queries over clouds of more than a
few thousand points instead prune (see "CPU: pruned exact search" below): the
cloud is sorted along a Morton curve into 32-point blocks with bounding boxes,
each query examines only the blocks that can hold a result, and the few queries
where a static capacity overflows are recomputed by the brute-force form. The
results are the brute-force ones bit for bit (XLA:CPU's ``top_k`` is a sort per
row, so the GPU form costs ~5x open3d's KD-tree there; pruned, ~0.4x).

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


# --------------------------------------------------------- CPU: pruned exact search
#
# On XLA:CPU the one pass over all (centre, point) pairs above is cheap (~0.1 ns a
# pair), but ``top_k`` is a sort per row (~5 us a row of 600) and integer sums over
# long rows are slow, so knn and order="nearest" ball queries take this route on the
# CPU (same results bit for bit; tests check both):
#
# 1. The cloud is sorted along a Morton curve (one key-only int32 sort of
#    ``code << ib | index``) so that 32-point blocks are compact, and each block gets
#    the bounding box of its valid, finite points (valid points sort first).
# 2. Per query, a lower bound of the squared distance to every box, computed with the
#    same float32 operations as the distance itself, so (rounding being monotone) it
#    never exceeds the distance computed for any point of the box. The blocks with
#    bound <= theta are gathered (at most L of them), with theta = r^2 (ball) or an
#    estimate of the k-th distance (knn: the k-th smallest among the points of the
#    few blocks around the query's place on the Morton curve, rounded up to a level).
# 3. Among those candidates, a threshold tau <= theta is picked from G geometric
#    levels (counted with packed bits) such that at least k keys are <= tau; those
#    (at most S) survivors are ranked exactly by (distance, original index) by
#    counting, giving the k smallest in order.
#
# Exactness: a point outside the chosen blocks has distance >= its box's bound >
# theta. If the candidates hold >= k keys <= theta (checked), the true k-th key is
# <= theta, so such a point is strictly worse than the k-th and cannot be a result,
# whatever the tie rule. (knn with theta = inf: every non-empty block is taken.) The
# survivors hold every candidate key <= tau, and tau >= the k-th key. Queries where a
# capacity overflows (more than L blocks, more than S survivors) or the count check
# fails are recomputed by the brute-force form in chunks of _FALLBACK_CHUNK queries
# (a while_loop, so a batch without such queries never runs it).

_LB_SHRINK = np.float32(1.0 - 2.0**-20)  # slack for a fused multiply-add in either form
_FALLBACK_CHUNK = 32


class _Cloud(NamedTuple):
    """A cloud sorted along a Morton curve in 32-point blocks (CPU search)."""

    xyz: tuple  # 3 x (W + 1, 32) float32 sorted coordinates; row W is an empty block
    ok: jax.Array  # (W + 1, 32) bool: valid and finite
    orig: jax.Array  # (W + 1, 32) int32 index into the padded input cloud
    lo: tuple  # 3 x (Wp,) float32 box minima, +inf for empty blocks (Wp = W rounded up to 32)
    hi: tuple  # 3 x (Wp,) float32 box maxima, -inf for empty blocks
    keys: jax.Array  # (32 W,) int32 sorted keys, code << ib | index
    nblk: jax.Array  # () int32 non-empty blocks (they come first)
    origin: tuple  # 3 x () float32, and scale (), for the Morton codes of queries
    scale: jax.Array


def _materialize(x: jax.Array) -> jax.Array:
    """x unchanged, but computed once into memory: a reduction is never fused into its
    consumers, whereas XLA:CPU would recompute a cheap elementwise producer inside an
    (R, S, S) consumer (and drops optimization barriers before fusion)."""
    fill = False if x.dtype == jnp.bool_ else (-jnp.inf if jnp.issubdtype(x.dtype, jnp.floating) else jnp.iinfo(x.dtype).min)
    return jnp.max(jnp.stack([x, jnp.full_like(x, fill)], axis=-1), axis=-1)


def _morton_bits(w: int) -> tuple[int, int]:
    """(index bits, code bits per axis) for a padded cloud of 32 w points."""
    ib = max(1, (_WORD * w - 1).bit_length())
    return ib, max(0, min(10, (30 - ib) // 3))


def _pruning_pays(w: int) -> bool:
    """Static gate: a cloud of >= 96 blocks (> 3,040 points) and room in an int32 key
    for a Morton code. The pruned route is faster from ~1,000 points on (it also
    avoids ``top_k``), but compiles in ~3 s against ~0.3 s, so small clouds keep the
    brute-force form."""
    _, b = _morton_bits(w)
    return w >= 3 * _WORD and b >= 2


def _spread3(c: jax.Array) -> jax.Array:
    """10-bit int32 -> its bits at positions 0, 3, 6, ... (int32)."""
    x = c.astype(jnp.uint32) & jnp.uint32(0x3FF)
    for shift, m in ((16, 0xFF0000FF), (8, 0x0300F00F), (4, 0x030C30C3), (2, 0x09249249)):
        x = (x ^ (x << shift)) & jnp.uint32(m)
    return x.astype(jnp.int32)


def _morton(xs, origin, scale, b: int) -> jax.Array:
    code = jnp.zeros(xs[0].shape, jnp.int32)
    for ax in range(3):
        t = (xs[ax] - origin[ax]) * scale
        c = jnp.clip(jnp.where(jnp.isfinite(t), t, 0.0), 0, 2**b - 1).astype(jnp.int32)
        code = code | (_spread3(c) << (2 - ax))
    return code


def _sort_cloud(coords, valid: jax.Array, w: int) -> _Cloud:
    ib, b = _morton_bits(w)
    ok = valid & jnp.isfinite(coords[0]) & jnp.isfinite(coords[1]) & jnp.isfinite(coords[2])
    inf = jnp.float32(np.inf)
    origin = tuple(jnp.min(jnp.where(ok, a, inf)) for a in coords)
    top = tuple(jnp.max(jnp.where(ok, a, -inf)) for a in coords)
    ext = jnp.maximum(jnp.maximum(top[0] - origin[0], top[1] - origin[1]), top[2] - origin[2])
    scale = jnp.where(jnp.isfinite(ext) & (ext > 0), jnp.float32(2.0**b) / ext, 0.0)
    origin = tuple(jnp.where(jnp.isfinite(o), o, 0.0) for o in origin)
    sentinel = 1 << (3 * b)  # past every code: invalid points sort last
    code = jnp.where(ok, _morton(coords, origin, scale, b), sentinel)
    keys = lax.sort((code << ib) | jnp.arange(_WORD * w, dtype=jnp.int32), is_stable=False)  # distinct keys
    perm = keys & ((1 << ib) - 1)
    sok = keys < (sentinel << ib)

    def blocks(a, fill):
        return jnp.concatenate([a.reshape(w, _WORD), jnp.full((1, _WORD), fill, a.dtype)])

    xyz = tuple(blocks(a[perm], 0) for a in coords)
    okb = blocks(sok, False)
    wp = -(-w // _WORD) * _WORD
    lo = tuple(jnp.min(jnp.where(okb, a, inf)[:w], axis=1) for a in xyz)
    hi = tuple(jnp.max(jnp.where(okb, a, -inf)[:w], axis=1) for a in xyz)
    # padded to whole words and materialised (a pad fused into the (M, W) pass is slow)
    lo = tuple(_materialize(jnp.pad(a, (0, wp - w), constant_values=np.inf)) for a in lo)
    hi = tuple(_materialize(jnp.pad(a, (0, wp - w), constant_values=-np.inf)) for a in hi)
    nblk = (jnp.sum(sok.astype(jnp.int32)) + _WORD - 1) // _WORD
    return _Cloud(xyz, okb, blocks(perm, 0), lo, hi, keys, nblk, origin, scale)


def _box_bound(cloud: _Cloud, q: jax.Array) -> jax.Array:
    """(R, 3) queries -> (R, Wp) lower bound of ``_sq_dist`` to each block's points,
    shrunk by _LB_SHRINK; +inf for empty blocks."""
    g = []
    for ax in range(3):
        qa = q[:, ax : ax + 1]
        g.append(jnp.maximum(jnp.maximum(cloud.lo[ax][None, :] - qa, qa - cloud.hi[ax][None, :]), 0.0))
    return (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]) * _LB_SHRINK


def _block_sq_dist(cloud: _Cloud, blk: jax.Array, q: jax.Array):
    """blk (R, l) block ids -> squared distances (R, l * 32) and ok mask, the same
    formula as the brute-force forms (gathered inside the consumer's fused loop)."""
    x, y, z, ok = (a[blk] for a in (*cloud.xyz, cloud.ok))
    d = _sq_dist(x, y, z, q[:, 0, None, None], q[:, 1, None, None], q[:, 2, None, None])
    r = blk.shape[0]
    return d.reshape(r, -1), ok.reshape(r, -1)


def _popsum(words: jax.Array) -> jax.Array:
    """(..., n) uint32 -> (...,) int32 total of set bits."""
    pc = lax.population_count(words).astype(jnp.int32)
    n = pc.shape[-1]
    if n > _WORD and n % _WORD == 0:
        pc = jnp.sum(pc.reshape(pc.shape[:-1] + (n // _WORD, _WORD)), axis=-1)
    return jnp.sum(pc, axis=-1)


def _count_true(mask: jax.Array) -> jax.Array:
    """(..., 32 n) bool -> (...,) int32, via packed words (XLA:CPU's long int sums are slow)."""
    return _popsum(_pack(mask, mask.shape[-1] // _WORD))


def _first_set(words: jax.Array, s: int) -> tuple[jax.Array, jax.Array]:
    """Positions of the first s set bits of each row of (R, n) uint32 words (bit j of
    word i is position 32 i + j): (R, s) int32, -1 past the row's total; total (R,)."""
    n = words.shape[1]
    npd = -(-n // _WORD) * _WORD
    if npd != n:
        words = jnp.pad(words, ((0, 0), (0, npd - n)))
    pc = lax.population_count(words).astype(jnp.int32)
    tri = jnp.asarray(np.triu(np.ones((npd, npd), np.float32)))  # exact for counts < 2^24
    cs = jnp.dot(pc.astype(jnp.float32), tri, precision=lax.Precision.HIGHEST).astype(jnp.int32)
    total = cs[:, -1]
    j = jnp.arange(s, dtype=jnp.int32)
    wi = jnp.minimum(_count_true(cs[:, None, :] <= j[None, :, None]), npd - 1)  # word of set bit j
    word = jnp.take_along_axis(words, wi, axis=1)
    before = jnp.take_along_axis(cs - pc, wi, axis=1)
    pos = wi * _WORD + _select_bit(word, j[None, :] - before)
    return jnp.where(j[None, :] < total[:, None], pos, -1), total


def _level_masks(key: jax.Array, taus: jax.Array) -> list[jax.Array]:
    fin = key < jnp.inf
    return [fin & (key <= taus[:, g, None]) for g in range(taus.shape[1])]


def _pick_level(key: jax.Array, taus: jax.Array, need: int):
    """key (R, 32 n) float32, taus (R, G) non-increasing thresholds. The last level
    whose count of finite keys <= tau is >= need (level 0 if none): its packed words
    (R, n), its tau (R,), its count (R,), and the count at level 0 (R,)."""
    masks = _level_masks(key, taus)
    words = _pack_variadic(masks, key.shape[-1] // _WORD)
    cnts = [_popsum(wd) for wd in words]
    gi = jnp.zeros(key.shape[:1], jnp.int32)
    for g in range(1, len(cnts)):
        gi = gi + (cnts[g] >= need).astype(jnp.int32)  # counts are non-increasing in g
    chosen, tau, cnt = words[0], taus[:, 0], cnts[0]
    for g in range(1, len(cnts)):
        at = gi == g
        chosen = jnp.where(at[:, None], words[g], chosen)
        tau = jnp.where(at, taus[:, g], tau)
        cnt = jnp.where(at, cnts[g], cnt)
    return chosen, tau, cnt, cnts[0]


def _max_rows(ops: tuple, init) -> tuple:
    """Variadic max over the last axis (a multiple of 32) in two steps of <= 32: XLA:CPU
    rewrites longer reductions into a slow reduce-window."""
    shape = ops[0].shape
    n = shape[-1]

    def red(xs, axis):
        return lax.reduce(xs, tuple(jnp.asarray(init, x.dtype) for x in xs),
                          lambda a, b: tuple(jnp.maximum(u, v) for u, v in zip(a, b)), (axis,))

    if n > _WORD:
        ops = red(tuple(x.reshape(shape[:-1] + (n // _WORD, _WORD)) for x in ops), len(shape))
    return red(tuple(ops), len(shape) - 1)


def _rank_select(sk: jax.Array, oi: jax.Array, ok: jax.Array, k: int, n: int):
    """(R, S) keys >= 0, original indices, real-slot mask (S a multiple of 32) -> the
    k smallest by (key, index), ascending: keys (R, k) (+inf past the real ones) and
    indices (R, k) int32 (n there). Ranks by counting, on packed bits."""
    r, s = sk.shape
    kb = lax.bitcast_convert_type(jnp.where(ok, sk, jnp.inf), jnp.int32)  # monotone for keys >= 0
    kb, oi, ok = _materialize(kb), _materialize(oi), _materialize(ok)  # once, not per pair below
    a, b = kb[:, :, None], kb[:, None, :]
    before = ok[:, None, :] & ((b < a) | ((b == a) & (oi[:, None, :] < oi[:, :, None])))
    rank = jnp.where(ok, _count_true(before), s + k)  # (R, S); distinct among real slots
    neg = jnp.int32(-1)
    if s == _WORD:  # slot r <- the entry of rank r: one variadic max over the 32 entries
        at = rank[:, None, :] == jnp.arange(k, dtype=jnp.int32)[None, :, None]  # (R, k, S)
        kk, ii = _max_rows((jnp.where(at, kb[:, None, :], neg), jnp.where(at, oi[:, None, :], neg)), neg)
    else:  # a scatter (XLA:CPU turns the (R, k, S) form into a slow reduce-window)
        rows = jnp.arange(r, dtype=jnp.int32)[:, None]
        slot = jnp.minimum(rank, k)
        kk = jnp.full((r, k + 1), neg).at[rows, slot].set(kb)[:, :k]
        ii = jnp.full((r, k + 1), neg).at[rows, slot].set(oi)[:, :k]
    found = ii >= 0
    return jnp.where(found, lax.bitcast_convert_type(kk, jnp.float32), jnp.inf), jnp.where(found, ii, n)


def _survivors(cloud: _Cloud, blk: jax.Array, words: jax.Array, q: jax.Array, s: int):
    """The (at most s) candidates flagged in words (R, L): their distances (R, s),
    original indices (R, s), real-slot mask (R, s) and count (R,)."""
    pos, total = _first_set(words, s)
    real = pos >= 0
    pos = jnp.maximum(pos, 0)
    flat = jnp.take_along_axis(blk, pos // _WORD, axis=1) * _WORD + pos % _WORD
    x, y, z = (a.reshape(-1)[flat] for a in cloud.xyz)
    d = _sq_dist(x, y, z, q[:, 0:1], q[:, 1:2], q[:, 2:3])
    return d, cloud.orig.reshape(-1)[flat], real, total


def _take_blocks(cloud: _Cloud, bound: jax.Array, theta: jax.Array, blocks: int, strict: bool):
    """Blocks with bound <= theta (< theta if strict), in block order: ids (R, blocks)
    (the empty block past the count) and count (R,). A bound of +inf (an empty block,
    or one whose distances all overflow) never holds a result: not taken."""
    sel = (bound < theta[:, None] if strict else bound <= theta[:, None]) & (bound < jnp.inf)
    pos, total = _first_set(_pack(sel, sel.shape[1] // _WORD), min(blocks, sel.shape[1]))
    empty = cloud.ok.shape[0] - 1
    return jnp.where(pos >= 0, pos, empty), total


def _search_sorted(keys: jax.Array, queries: jax.Array) -> jax.Array:
    """Left insertion points of int32 queries in sorted int32 keys (unrolled binary search)."""
    n = keys.shape[0]
    p2 = 1 << n.bit_length()
    kp = jnp.concatenate([keys, jnp.full((p2 - n,), np.iinfo(np.int32).max, jnp.int32)])
    pos = jnp.zeros(queries.shape, jnp.int32)
    step = p2 // 2
    while step >= 1:
        pos = jnp.where(kp[pos + (step - 1)] < queries, pos + step, pos)
        step //= 2
    return pos


def _knn_params(k: int) -> tuple[int, int, int]:
    """(blocks L, survivors S, stage-1 blocks) for knn with k neighbours."""
    return max(32, -(-2 * k // _WORD) * _WORD), -(-(k + k // 2 + 8) // _WORD) * _WORD, max(3, -(-k // _WORD) + 2)


def _knn_pruned(q, coords, valid, w: int, k: int, n: int, blocks: int, survivors: int, near: int):
    """CPU knn over the sorted cloud: (sq (M, k), idx (M, k) int32, exact (M,) bool)."""
    cloud = _sort_cloud(coords, valid, w)
    ib, b = _morton_bits(w)
    inf = jnp.float32(np.inf)
    # stage 1: theta from the `near` blocks around the query's place on the curve
    qkey = _morton((q[:, 0], q[:, 1], q[:, 2]), cloud.origin, cloud.scale, b) << ib
    start = jnp.clip(_search_sorted(cloud.keys, qkey) // _WORD - near // 2, 0, jnp.maximum(cloud.nblk - near, 0))
    blk1 = start[:, None] + jnp.arange(near, dtype=jnp.int32)[None, :]
    blk1 = jnp.where(blk1 < cloud.nblk, blk1, w)
    d1, ok1 = _block_sq_dist(cloud, blk1, q)
    key1 = jnp.where(ok1 & (d1 < inf), d1, inf)
    (top,) = _max_rows((lax.bitcast_convert_type(jnp.where(key1 < inf, key1, 0.0), jnp.int32),), 0)
    top = lax.bitcast_convert_type(top, jnp.float32)  # the largest finite key (bits monotone)
    _, t_a, _, c1 = _pick_level(key1, top[:, None] * jnp.asarray(0.5 ** np.arange(8), jnp.float32)[None, :], k)
    _, t_b, _, _ = _pick_level(key1, t_a[:, None] * jnp.asarray(2.0 ** (-np.arange(4) / 4), jnp.float32)[None, :], k)
    theta = jnp.where(c1 >= k, t_b, inf)
    # stage 2: every block that may hold a key <= theta
    blk, nsel = _take_blocks(cloud, _box_bound(cloud, q), theta, blocks, strict=False)

    d2, ok2 = _block_sq_dist(cloud, blk, q)
    key2 = jnp.where(ok2 & (d2 < inf), d2, inf)
    taus = theta[:, None] * jnp.asarray(0.5 ** (np.arange(8) / 2), jnp.float32)[None, :]
    words, _, _, c0 = _pick_level(key2, taus, k)
    sd, so, sreal, nsurv = _survivors(cloud, blk, words, q, survivors)
    sq, idx = _rank_select(sd, so, sreal & (sd < inf), k, n)
    exact = (nsel <= blocks) & (nsurv <= survivors) & ((c0 >= k) | (theta == inf))
    return sq, idx, exact


def _ball_params(k: int) -> tuple[int, int]:
    """(blocks L, survivors S) for a nearest ball query of capacity k."""
    return 64 if k <= 64 else -(-2 * k // _WORD) * _WORD, -(-(k + k // 2) // _WORD) * _WORD


def _ball_pruned(ctr, coords, valid, w: int, r2, k: int, n: int, blocks: int, survivors: int):
    """CPU nearest ball query: (idx (M, k) int32 ascending, n past the hits; hits (M,);
    exact (M,) bool)."""
    cloud = _sort_cloud(coords, valid, w)
    m = ctr.shape[0]
    theta = jnp.broadcast_to(r2, (m,))
    blk, nsel = _take_blocks(cloud, _box_bound(cloud, ctr), theta, blocks, strict=True)
    d, ok = _block_sq_dist(cloud, blk, ctr)
    key = jnp.where(ok & (d < r2), d, jnp.inf)
    taus = theta[:, None] * jnp.asarray(0.5 ** (np.arange(12) / 4), jnp.float32)[None, :]
    words, _, _, hits = _pick_level(key, taus, k)
    sd, so, sreal, nsurv = _survivors(cloud, blk, words, ctr, survivors)
    _, idx = _rank_select(sd, so, sreal & (sd < r2), k, n)
    exact = (nsel <= blocks) & (nsurv <= survivors)
    return idx, hits, exact


def _fallback(todo: jax.Array, outs: tuple, fn, chunk: int = _FALLBACK_CHUNK) -> tuple:
    """Recompute the rows flagged in todo (M,) with fn(ids (F,)) -> tuple of (F, ...)
    arrays, F rows at a time, into outs (tuple of (M, ...) arrays). A while_loop: no
    iteration when nothing is flagged (under vmap, while any batch member has some)."""
    m = todo.shape[0]
    if m == 0:
        return outs
    f = min(chunk, m)

    def body(carry):
        todo, outs = carry
        rank = jnp.cumsum(todo.astype(jnp.int32)) - 1
        slot = jnp.where(todo & (rank < f), rank, f)
        ids = jnp.full((f + 1,), m, jnp.int32).at[slot].set(jnp.arange(m, dtype=jnp.int32))[:f]
        res = fn(jnp.minimum(ids, m - 1))
        outs = tuple(o.at[ids].set(r, mode="drop") for o, r in zip(outs, res))
        return todo.at[ids].set(False, mode="drop"), outs

    return lax.while_loop(lambda c: jnp.any(c[0]), body, (todo, outs))[1]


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
    if order == "index":
        _, hit = _ball_keys(coords, valid, ctr, r2)
        return _first_k(_pack(hit, w), k)

    def default():
        return _ball_nearest_brute(coords, valid, w, ctr, r2, k)

    blocks, survivors = _ball_params(k)
    if not _pruning_pays(w):
        return _finish(*default(), k)

    def cpu():  # pruned search (same result); see "CPU: pruned exact search"
        idx, total, exact = _ball_pruned(ctr, coords, valid, w, r2, k, pts.shape[0], blocks, survivors)
        chunk = lambda ids: _ball_nearest_brute(coords, valid, w, ctr[ids], r2, k)  # noqa: E731
        return _fallback(~exact, (idx, total), chunk)

    return _finish(*lax.platform_dependent(cpu=cpu, default=default), k)


def _ball_nearest_brute(coords, valid, w, ctr, r2, k):
    """order="nearest" by one pass over all pairs: (idx (M, k) int32, hits (M,) int32)."""
    d2, hit = _ball_keys(coords, valid, ctr, r2)
    total = _popcount_total(_pack(hit, w))
    (block_min,) = _block_mins((hit,), d2, w)

    def key_at(cand):
        px, py, pz, ok = _gather(coords, valid, cand)
        d = _sq_dist(px, py, pz, ctr[:, 0:1], ctr[:, 1:2], ctr[:, 2:3])
        return jnp.where(ok & (d < r2), d, jnp.inf)

    _, idx = _k_smallest(block_min, key_at, k)
    return idx, total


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
    """The k nearest points of each query (exact).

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
    blocks, survivors, near = _knn_params(k)

    def default():
        sq, idx = _knn_brute(q, coords, valid, w, k)
        real = sq < jnp.inf
        return jnp.where(real, sq, jnp.inf), jnp.where(real, idx, n).astype(jnp.int32)

    if not _pruning_pays(w):
        return Knn(*default())

    def cpu():  # pruned search (same result); see "CPU: pruned exact search"
        qs, cs = lax.stop_gradient(q), tuple(lax.stop_gradient(a) for a in coords)
        _, idx, exact = _knn_pruned(qs, cs, valid, w, k, n, blocks, survivors, near)

        def chunk(ids):
            sq, ix = _knn_brute(qs[ids], cs, valid, w, k)
            return (jnp.where(sq < jnp.inf, ix, n).astype(jnp.int32),)

        (idx,) = _fallback(~exact, (idx,), chunk)
        # the distances of the chosen points, by the same formula (and differentiable)
        j = jnp.minimum(idx, n - 1)
        sq = _sq_dist(coords[0][j], coords[1][j], coords[2][j], q[:, 0:1], q[:, 1:2], q[:, 2:3])
        return jnp.where(idx < n, sq, jnp.inf), idx

    return Knn(*lax.platform_dependent(cpu=cpu, default=default))


def _knn_brute(q, coords, valid, w, k):
    """knn by one pass over all pairs: (sq (M, k), idx (M, k)) before the padding fix-up."""
    px, py, pz = (a[None, :] for a in coords)
    qx, qy, qz = q[:, 0:1], q[:, 1:2], q[:, 2:3]
    d2 = _sq_dist(px, py, pz, qx, qy, qz)
    (block_min,) = _block_mins((valid[None, :] & (d2 < jnp.inf),), d2, w)

    def key_at(cand):
        cx, cy, cz, ok = _gather(coords, valid, cand)
        d = _sq_dist(cx, cy, cz, qx, qy, qz)
        return jnp.where(ok & (d < jnp.inf), d, jnp.inf)

    return _k_smallest(block_min, key_at, k)
