"""Sparse voxel grids for a sparse 3-D convolution UNet (gather -> matmul ->
scatter per kernel offset), with static capacities and no hash tables.

Voxel sets are sorted integer keys. A voxel's key packs its coordinates
relative to the set's ``origin`` (the per-axis minimum voxel coordinate of the
set) into one int32: ``key = (rx << 20) | (ry << 10) | rz`` with
``rx, ry, rz`` in ``[0, 1024)``. So a set may span at most ``SPAN = 1024``
voxels along each axis (5.12 m at 5 mm voxels); inputs beyond that span are
dropped and counted (``Voxels.out_of_range``). Ascending key order is
lexicographic order of ``(x, y, z)``, x most significant; every voxel set
here is stored in that order, valid slots first.

* ``voxelize``: points -> voxels (sort + run boundaries + cumsum).
* ``kernel_map``: submanifold (stride 1, odd kernel) neighbour slots, by
  binary search over the sorted keys.
* ``downsample``: kernel-2 / stride-2 coarsening and its (coarse, 8) child
  map, as MinkowskiEngine's ``MinkowskiConvolution(kernel_size=2, stride=2)``
  in MinkUNet (conv1p1s2 .. conv4p8s2) needs;
* ``upsample_map``: fine voxel -> (coarse parent, child offset), what the
  kernel-2 / stride-2 ``MinkowskiConvolutionTranspose`` (convtr4p16s2 ..
  convtr7p2s2) needs: each fine output voxel gets ``W[child] @ f[parent]``.

MinkUNet14 (GSNet / EconomicGrasp backbone) also uses a kernel-5 stride-1 conv
(conv0p1s1: ``kernel_map(..., kernel_size=5)``), kernel-3 stride-1 convs in
its BasicBlocks (``kernel_size=3``) and a final 1x1 conv (no map needed). At
tensor stride s MinkowskiEngine's offsets are multiples of s in original
units; here each level has its own integer coordinates (coarse = floor(fine /
2)), so a kernel-3 conv at any level uses ``dilation=1``.

Each public function checks its arguments (statically; concrete values too
where said) and then calls a jitted core with the static sizes as static
arguments, so an eager call compiles once; inside a caller's jit the core is
traced inline.

Offset order (kernel weight index): x fastest, then y, then z, for both the
odd kernels and the stride-2 children, as MinkowskiEngine 0.5's
``kernel_region`` iterator enumerates them (read from its source; not run
against MinkowskiEngine here).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _checks

__all__ = [
    "SPAN",
    "Voxels",
    "child_offsets",
    "downsample",
    "kernel_map",
    "kernel_offsets",
    "upsample_map",
    "voxelize",
]

BITS = 10
SPAN = 1 << BITS  # voxels per axis a set may span
_SENTINEL_KEY = 1 << (3 * BITS)  # larger than every valid key
_INT_LIMIT = float(1 << 30)  # |floor(p / voxel_size)| must stay below this


class Voxels(NamedTuple):
    """A sparse voxel set of static capacity C (a pytree of arrays).

    Attributes:
      coords: (C, 3) int32 voxel coordinates (``floor(p / voxel_size)`` for
        ``voxelize``, ``floor(fine / stride)`` for ``downsample``), sorted
        ascending lexicographically by (x, y, z) over the valid slots; 0 in
        invalid slots.
      valid: (C,) bool, True for slots ``[0, count)``.
      count: () int32 voxels kept.
      overflow: () int32 occupied voxels dropped because there were more than
        C (the largest keys, i.e. the lexicographic tail, are dropped).
      out_of_range: () int32 valid inputs (points / fine voxels) dropped
        because their voxel lies more than SPAN - 1 voxels above the set's
        per-axis minimum, or ``|p / voxel_size| >= 2**30``.
      point_to_voxel: (N,) int32 slot of each input point (``voxelize``) or
        fine voxel slot (``downsample``); C (sentinel) for masked inputs and
        inputs whose voxel was dropped.
      num_points: (C,) int32 inputs in each voxel (points, or fine child
        voxels for ``downsample``); 0 in invalid slots.
      mean: (C, 3) float32 mean of each voxel's inputs: points in the input
        frame and units (metres) for ``voxelize``; fine voxel coordinates
        (fine-grid voxel units) for ``downsample``; 0 in invalid slots.
    """

    coords: jax.Array
    valid: jax.Array
    count: jax.Array
    overflow: jax.Array
    out_of_range: jax.Array
    point_to_voxel: jax.Array
    num_points: jax.Array
    mean: jax.Array


# ----------------------------------------------------------------------------
# offsets


def kernel_offsets(kernel_size: int = 3, dilation: int = 1) -> np.ndarray:
    """Offsets of an odd cubic kernel, centre included.

    Args:
      kernel_size: K, odd static int >= 1.
      dilation: static int >= 1, multiplies the offsets.

    Returns:
      (K**3, 3) int32 numpy array; row ``k = ix + K*iy + K*K*iz`` holds
      ``(ix - K//2, iy - K//2, iz - K//2) * dilation`` (x fastest; the centre
      is row ``K**3 // 2``).
    """
    _check_odd_kernel(kernel_size, dilation, "kernel_offsets")
    r = np.arange(kernel_size) - kernel_size // 2
    z, y, x = np.meshgrid(r, r, r, indexing="ij")
    return (np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1) * dilation).astype(np.int32)


def child_offsets(stride: int = 2) -> np.ndarray:
    """Child offsets of a stride-s coarsening (the kernel-s / stride-s conv).

    Returns:
      (s**3, 3) int32 numpy array; row ``k = ox + s*oy + s*s*oz`` holds
      ``(ox, oy, oz)`` in ``[0, s)**3`` (x fastest). The child of coarse voxel
      C at row k is the fine voxel ``s*C + offsets[k]``.
    """
    _check_stride(stride, "child_offsets")
    r = np.arange(stride)
    z, y, x = np.meshgrid(r, r, r, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1).astype(np.int32)


def _check_odd_kernel(kernel_size, dilation, where):
    for name, v in (("kernel_size", kernel_size), ("dilation", dilation)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name} in {where}: expected a static Python int >= 1, got {v!r}")
    if kernel_size % 2 == 0:
        raise ValueError(
            f"kernel_size in {where}: expected an odd kernel size (submanifold conv); got {kernel_size}. "
            "Kernel-2 stride-2 convs use downsample() / upsample_map()"
        )
    if (kernel_size // 2) * dilation >= SPAN:
        raise ValueError(f"{where}: kernel reach (kernel_size // 2) * dilation must be < {SPAN}, got {(kernel_size // 2) * dilation}")


def _check_stride(stride, where):
    if not isinstance(stride, (int, np.integer)) or isinstance(stride, bool) or stride < 1:
        raise ValueError(f"stride in {where}: expected a static Python int >= 1, got {stride!r}")


def _check_capacity(capacity, where):
    if not isinstance(capacity, (int, np.integer)) or isinstance(capacity, bool) or capacity < 1:
        raise ValueError(f"capacity in {where}: expected a static Python int >= 1, got {capacity!r}")


def _check_coords(coords, valid, where):
    cdt = coords.dtype if hasattr(coords, "dtype") else np.asarray(coords).dtype
    if cdt != np.int32:
        raise TypeError(f"coords in {where}: expected an int32 array, got dtype {cdt}")
    if np.ndim(coords) != 2 or np.shape(coords)[1] != 3:
        raise ValueError(f"coords in {where}: expected shape (C, 3), got {_checks.shape_str(np.shape(coords))}")
    vdt = valid.dtype if hasattr(valid, "dtype") else np.asarray(valid).dtype
    if vdt != np.bool_:
        raise TypeError(f"valid in {where}: expected a bool array, got dtype {vdt}")
    if tuple(np.shape(valid)) != (np.shape(coords)[0],):
        raise ValueError(
            f"valid in {where}: expected shape ({np.shape(coords)[0]},) (coords.shape[0]), "
            f"got {_checks.shape_str(np.shape(valid))}"
        )


def _batched(fn, n_batch, n_args):
    for _ in range(n_batch):
        fn = jax.vmap(fn, in_axes=(0,) * n_args)
    return fn


# ----------------------------------------------------------------------------
# keys


def _pack(rel):
    return (rel[..., 0] << (2 * BITS)) | (rel[..., 1] << BITS) | rel[..., 2]


def _origin(coords, ok):
    """Per-axis minimum over the ok rows (0 when none), int32 (3,)."""
    big = jnp.iinfo(jnp.int32).max
    if coords.shape[0] == 0:  # an empty set (e.g. downsample of 0 slots)
        return jnp.zeros((3,), jnp.int32)
    lo = jnp.min(jnp.where(ok[:, None], coords, big), axis=0)
    return jnp.where(jnp.any(ok), lo, 0).astype(jnp.int32)


def _set_keys(coords, valid):
    """Keys of a stored (sorted) voxel set: (C,) int32, sentinel in invalid slots."""
    origin = _origin(coords, valid)
    rel = coords - origin
    return jnp.where(valid, _pack(rel), _SENTINEL_KEY), origin


def _check_sorted_set(coords, valid, where):
    """With concrete inputs, require a stored voxel set: valid slots first,
    strictly increasing (x, y, z), within the key span."""
    if not (_checks.is_concrete(coords) and _checks.is_concrete(valid)):
        return
    c = np.asarray(coords)
    v = np.asarray(valid)
    n = int(v.sum())
    if not v[:n].all():
        raise ValueError(f"valid in {where}: expected the valid slots first (a voxel set as voxelize/downsample return)")
    if n:
        rel = c[:n].astype(np.int64) - c[:n].min(0)
        if rel.max() >= SPAN:
            raise ValueError(f"coords in {where}: the set spans more than {SPAN} voxels along an axis")
        k = (rel[:, 0] << (2 * BITS)) | (rel[:, 1] << BITS) | rel[:, 2]
        if n > 1 and not np.all(np.diff(k) > 0):
            raise ValueError(
                f"coords in {where}: expected unique coordinates sorted ascending by (x, y, z) "
                "(a voxel set as voxelize/downsample return)"
            )


def _searchsorted(keys, queries):
    """Left insertion points of int32 ``queries`` in sorted int32 ``keys``:
    a branchless binary search unrolled over log2(len(keys)) steps (one
    fused elementwise loop). The optimization barrier stops XLA from
    duplicating the search into each consumer of the positions."""
    n = keys.shape[0]
    p2 = 1 << int(np.ceil(np.log2(n + 1)))
    kp = jnp.concatenate([keys, jnp.full((p2 - n,), np.iinfo(np.int32).max, jnp.int32)])
    pos = jnp.zeros(queries.shape, jnp.int32)
    step = p2 // 2
    while step >= 1:
        pos = jnp.where(kp[pos + (step - 1)] < queries, pos + step, pos)
        step //= 2
    return jax.lax.optimization_barrier(pos)


def _group(coords, ok, capacity, values, unstable_on_cpu=False):
    """Unique voxels of integer coordinates.

    coords (N, 3) int32, ok (N,) bool, values (N, 3) float32 to average;
    unstable_on_cpu (static): sort with XLA:CPU's unstable sort (same result).
    """
    origin = _origin(coords, ok)
    rel = coords - origin
    in_span = ok & jnp.all(rel < SPAN, axis=-1)
    out_of_range = jnp.sum(ok & ~in_span, dtype=jnp.int32)
    keys = jnp.where(in_span, _pack(rel), _SENTINEL_KEY)
    # Sort the keys alone (a key-only sort is several times faster than a
    # key + payload sort on XLA:CPU; XLA:GPU uses a radix sort either way),
    # then find each input's slot by binary search over the unique keys.
    # Equal keys are indistinguishable, so an unstable sort gives the same
    # array. On XLA:CPU it is faster for the nearly sorted keys of a stored
    # set (downsample: 0.26 vs 0.47 ms at 20,000 slots) and slower for the
    # shuffled keys of a point cloud (1.0 vs 0.88 ms), so only there.
    if unstable_on_cpu:
        skeys = jax.lax.platform_dependent(keys, cpu=lambda k: jax.lax.sort(k, is_stable=False), default=jax.lax.sort)
    else:
        skeys = jax.lax.sort(keys)
    prev = jnp.concatenate([jnp.full((1,), -1, jnp.int32), skeys[:-1]])
    start = (skeys != prev) & (skeys < _SENTINEL_KEY)
    run = jnp.cumsum(start, dtype=jnp.int32) - 1
    n_vox = run[-1] + 1 if keys.shape[0] else jnp.int32(0)  # (a separate sum is one more pass)
    count = jnp.minimum(n_vox, capacity).astype(jnp.int32)
    overflow = (n_vox - count).astype(jnp.int32)
    dst = jnp.where(start & (run < capacity), run, capacity)
    vkeys = jnp.full((capacity,), _SENTINEL_KEY, jnp.int32).at[dst].set(skeys, mode="drop")
    valid = jnp.arange(capacity) < count
    pos = _searchsorted(vkeys, keys)
    hit = in_span & (pos < capacity)
    hit = hit & (vkeys[jnp.minimum(pos, capacity - 1)] == keys)
    p2v = jnp.where(hit, pos, capacity).astype(jnp.int32)
    # counts and coordinate sums in one scatter (counts < 2**24 are exact in float32)
    acc = jnp.zeros((capacity, 4), jnp.float32).at[p2v].add(
        jnp.concatenate([values, jnp.ones_like(values[:, :1])], axis=1), mode="drop")
    num = acc[:, 3].astype(jnp.int32)
    mean = acc[:, :3] / jnp.maximum(acc[:, 3:], 1.0)
    r = jnp.stack([vkeys >> (2 * BITS), (vkeys >> BITS) & (SPAN - 1), vkeys & (SPAN - 1)], axis=-1)
    vcoords = jnp.where(valid[:, None], r + origin, 0).astype(jnp.int32)
    return Voxels(vcoords, valid, count, overflow, out_of_range, p2v, num, mean)


# ----------------------------------------------------------------------------
# public ops


def voxelize(
    points: jax.typing.ArrayLike,
    voxel_size: float | jax.typing.ArrayLike,
    capacity: int,
    mask: jax.typing.ArrayLike | None = None,
) -> Voxels:
    """Voxelize a point cloud: occupied voxels, sorted, with per-point slots.

    Voxel coordinates are ``floor(p / voxel_size)`` (float32 division, then
    floor; negative coordinates are fine). Occupied voxels are stored in
    ascending lexicographic (x, y, z) order; at most ``capacity`` are kept
    (the largest are dropped and counted in ``overflow``).

    Args:
      points: (N, 3) or (..., N, 3) float, any frame, metres; leading dims
        are batch dims (mapped with vmap; vmap over this function works too).
        Computed in float32.
      voxel_size: voxel edge in metres, a float or a () / (3,) float array
        (per-axis sizes), > 0. May be traced. With concrete values a
        non-positive or non-finite size raises; under jit it is not checked.
      capacity: C, static Python int >= 1, voxel slots.
      mask: (N,) / (..., N) bool or None (all valid). Points with mask False,
        a non-finite coordinate (masked, never raise, also under jit) or
        ``|p / voxel_size| >= 2**30`` (counted in ``out_of_range``) get no
        voxel.

    Returns:
      ``Voxels`` (see its docstring), with leading batch dims if given:
      coords (C, 3) int32, valid (C,), count (), overflow (), out_of_range (),
      point_to_voxel (N,) int32 (sentinel C), num_points (C,) int32 points per
      voxel, mean (C, 3) float32 mean point (metres). N == 0 or nothing valid
      gives count 0, all slots invalid, zeros.

    Raises:
      ValueError / TypeError: wrong shapes or dtypes, bad capacity, concrete
        voxel_size not finite and > 0.
    """
    where = "voxelize"
    _check_capacity(capacity, where)
    capacity = int(capacity)
    _checks.check_float("points", points, where)
    _checks.check_trailing_shape("points", points, (3,), where)
    if np.ndim(points) < 2:
        raise ValueError(f"points in {where}: expected shape (..., N, 3), got {_checks.shape_str(np.shape(points))}")
    points = jnp.asarray(points, jnp.float32)
    vs = voxel_size
    if np.shape(vs) not in ((), (3,)):
        raise ValueError(f"voxel_size in {where}: expected a scalar or shape (3,), got {_checks.shape_str(np.shape(vs))}")
    if _checks.is_concrete(vs):
        a = np.asarray(vs, np.float64)
        if not (np.all(np.isfinite(a)) and np.all(a > 0)):
            raise ValueError(f"voxel_size in {where}: expected finite values > 0, got {a}")
    vs = jnp.asarray(vs, jnp.float32)
    if mask is None:
        mask = jnp.ones(points.shape[:-1], bool)
    else:
        if tuple(np.shape(mask)) != tuple(points.shape[:-1]):
            raise ValueError(
                f"mask in {where}: expected shape {_checks.shape_str(points.shape[:-1])} (points.shape[:-1]), "
                f"got {_checks.shape_str(np.shape(mask))}"
            )
        mdt = mask.dtype if hasattr(mask, "dtype") else np.asarray(mask).dtype
        if mdt != np.bool_:
            raise TypeError(f"mask in {where}: expected a bool array, got dtype {mdt}")
        mask = jnp.asarray(mask)

    return _voxelize(points, vs, mask, capacity)


@functools.partial(jax.jit, static_argnums=3)
def _voxelize(points, vs, mask, capacity):
    def one(p, m):
        if p.shape[0] == 0:
            z = jnp.zeros((), jnp.int32)
            return Voxels(jnp.zeros((capacity, 3), jnp.int32), jnp.zeros((capacity,), bool), z, z, z,
                          jnp.zeros((0,), jnp.int32), jnp.zeros((capacity,), jnp.int32),
                          jnp.zeros((capacity, 3), jnp.float32))
        q = jnp.floor(p / vs)
        finite = m & jnp.all(jnp.isfinite(q), axis=-1)
        small = jnp.all(jnp.abs(q) < _INT_LIMIT, axis=-1)
        ok = finite & small
        qi = jnp.where(ok[:, None], q, 0.0).astype(jnp.int32)
        vox = _group(qi, ok, capacity, jnp.where(ok[:, None], p, 0.0))
        return vox._replace(out_of_range=vox.out_of_range + jnp.sum(finite & ~small, dtype=jnp.int32))

    return _batched(one, points.ndim - 2, 2)(points, mask)


def kernel_map(
    coords: jax.typing.ArrayLike,
    valid: jax.typing.ArrayLike,
    kernel_size: int = 3,
    dilation: int = 1,
) -> jax.Array:
    """Neighbour slots for a stride-1 (submanifold) sparse conv.

    Args:
      coords: (C, 3) int32 voxel coordinates of a stored voxel set (as
        ``voxelize`` / ``downsample`` return: valid slots first, sorted
        ascending by (x, y, z), unique, spanning < SPAN per axis). With
        concrete inputs this is checked (ValueError); under jit it is not,
        and an unsorted set gives wrong maps.
      valid: (C,) bool.
      kernel_size: K, odd static int (3 for BasicBlocks, 5 for MinkUNet's
        conv0p1s1).
      dilation: static int >= 1, offset multiplier.

    Returns:
      (C, K**3) int32: entry [i, k] is the slot of the voxel at
      ``coords[i] + kernel_offsets(K, dilation)[k]``, or C (sentinel) where
      that voxel is absent or slot i is invalid. The centre column is
      ``i`` for valid slots. Conv: ``out[i] = sum_k W[k] @ f[map[i, k]]``
      with f padded by one zero row at index C.

    Raises:
      ValueError / TypeError: shapes, dtypes, even kernel_size, unsorted set.
    """
    where = "kernel_map"
    _check_odd_kernel(kernel_size, dilation, where)
    _check_coords(coords, valid, where)
    _check_sorted_set(coords, valid, where)
    return _kernel_map(jnp.asarray(coords), jnp.asarray(valid), kernel_size, dilation)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _kernel_map(coords, valid, kernel_size, dilation):
    # Works offset-major ((offsets, C) blocks: C contiguous, which XLA:CPU
    # vectorises), transposed at the end.
    cap = coords.shape[0]
    k = kernel_size
    kk = k * k
    keys, origin = _set_keys(coords, valid)
    rel = (coords - origin).T  # (3, C), in [0, SPAN) on valid slots
    offs = kernel_offsets(k, dilation)  # (K^3, 3), x fastest
    delta = (offs[:, 0].astype(np.int64) << (2 * BITS)) + (offs[:, 1].astype(np.int64) << BITS) + offs[:, 2]

    def in_span(o):  # (len(o), C): slot valid and rel + o inside the key span
        ok = valid[None, :]
        for ax in range(3):
            t = rel[ax][None, :] + jnp.asarray(o[:, ax])[:, None]
            ok = ok & (t >= 0) & (t < SPAN)
        return ok

    if dilation == 1:
        # One binary search per (dx, dy) column, for (x+dx, y+dy, z-r). The keys
        # of (x+dx, y+dy, z-r+i), i = 0..k-1, are the consecutive integers
        # q0 + i and the stored keys are distinct integers, so q0 + i can only
        # sit in slots pos0 .. pos0 + i: gather that window once, then match.
        q0 = jnp.asarray(delta[:kk], jnp.int32)[:, None] + keys[None, :]  # (k*k, C)
        pos0 = _searchsorted(keys, q0)
        win = []
        for j in range(k):
            pj = pos0 + j
            win.append(jnp.where(pj < cap, keys[jnp.minimum(pj, cap - 1)] - q0, -1))
        win = jax.lax.optimization_barrier(win)
        blocks = []
        for iz in range(k):  # offsets iz*k*k .. (iz+1)*k*k - 1 (z slowest)
            slot = jnp.full(q0.shape, cap, jnp.int32)
            for j in range(iz + 1):
                slot = jnp.where(win[j] == iz, pos0 + j, slot)
            blocks.append(jnp.where(in_span(offs[iz * kk : (iz + 1) * kk]), slot, cap))
        out = jnp.concatenate(jax.lax.optimization_barrier(blocks), axis=0)
    else:
        q = jnp.asarray(delta, jnp.int32)[:, None] + keys[None, :]  # (K^3, C)
        pos = _searchsorted(keys, q)
        hit = (keys[jnp.minimum(pos, cap - 1)] == q) & (pos < cap) & in_span(offs)
        out = jnp.where(hit, pos, cap)
    return out.T.astype(jnp.int32)


def downsample(
    coords: jax.typing.ArrayLike,
    valid: jax.typing.ArrayLike,
    stride: int = 2,
    capacity: int | None = None,
) -> tuple[Voxels, jax.Array]:
    """Coarsen a voxel set by ``stride`` (kernel = stride, as MinkUNet's
    kernel-2 / stride-2 convs).

    Coarse coordinates are ``floor(coords / stride)`` (floor also for
    negative coordinates). The children of coarse voxel C are the fine voxels
    ``stride*C + child_offsets(stride)[k]``.

    Args:
      coords: (Cf, 3) int32 fine voxel coordinates; valid (Cf,) bool. Any
        order (need not be sorted).
      stride: s, static int >= 1.
      capacity: Cc, static int, coarse slots (default Cf, which never
        overflows).

    Returns:
      coarse: ``Voxels`` of capacity Cc (sorted like voxelize's);
        ``point_to_voxel`` (Cf,) maps each fine slot to its coarse parent
        slot (sentinel Cc), ``num_points`` counts children, ``mean`` is the
        mean child coordinate in fine voxel units.
      children: (Cc, s**3) int32, [c, k] = fine slot of child k of coarse
        voxel c, or Cf (sentinel) where absent / c invalid. Strided conv:
        ``out[c] = sum_k W[k] @ f_fine[children[c, k]]`` (f padded with a
        zero row at Cf).

    Raises:
      ValueError / TypeError: shapes, dtypes, bad stride / capacity.
    """
    where = "downsample"
    _check_stride(stride, where)
    _check_coords(coords, valid, where)
    cap_f = np.shape(coords)[0]
    capacity = cap_f if capacity is None else capacity
    _check_capacity(capacity, where)
    return _downsample(jnp.asarray(coords), jnp.asarray(valid), int(stride), int(capacity))


@functools.partial(jax.jit, static_argnums=(2, 3))
def _downsample(coords, valid, s, capacity):
    cap_f = coords.shape[0]
    parent = jnp.floor_divide(coords, s)
    coarse = _group(parent, valid, int(capacity), coords.astype(jnp.float32), unstable_on_cpu=True)
    child = _child_index(coords - s * parent, s)
    dst = jnp.where(coarse.point_to_voxel < capacity, coarse.point_to_voxel, capacity)
    children = (
        jnp.full((capacity, s ** 3), cap_f, jnp.int32)
        .at[dst, child]
        .set(jnp.arange(cap_f, dtype=jnp.int32), mode="drop")
    )
    return coarse, children


def _child_index(off, s):
    return off[:, 0] + s * off[:, 1] + (s * s) * off[:, 2]


def upsample_map(
    fine_coords: jax.typing.ArrayLike,
    fine_valid: jax.typing.ArrayLike,
    coarse_coords: jax.typing.ArrayLike,
    coarse_valid: jax.typing.ArrayLike,
    stride: int = 2,
) -> tuple[jax.Array, jax.Array]:
    """Parent and child offset of each fine voxel, for a kernel-s / stride-s
    transposed conv from a coarse set back onto a fine set.

    Args:
      fine_coords: (Cf, 3) int32, fine_valid (Cf,) bool: the output set (any
        order).
      coarse_coords: (Cc, 3) int32, coarse_valid (Cc,) bool: a stored coarse
        set (sorted, as ``downsample`` returns; checked when concrete).
      stride: s, static int >= 1.

    Returns:
      parent: (Cf,) int32 coarse slot of ``floor(fine / s)``, Cc (sentinel)
        where that voxel is not in the coarse set or the fine slot is
        invalid. Equals ``downsample(...)[0].point_to_voxel`` for the set it
        came from.
      child: (Cf,) int32 in [0, s**3): row of ``child_offsets(s)`` equal to
        ``fine - s * floor(fine / s)``; s**3 (sentinel) where parent is the
        sentinel. Transposed conv: ``out[f] = W[child[f]] @ g[parent[f]]``.
    """
    where = "upsample_map"
    _check_stride(stride, where)
    _check_coords(fine_coords, fine_valid, where)
    _check_coords(coarse_coords, coarse_valid, where)
    _check_sorted_set(coarse_coords, coarse_valid, where)
    return _upsample_map(jnp.asarray(fine_coords), jnp.asarray(fine_valid), jnp.asarray(coarse_coords),
                         jnp.asarray(coarse_valid), int(stride))


@functools.partial(jax.jit, static_argnums=4)
def _upsample_map(fine_coords, fine_valid, coarse_coords, coarse_valid, s):
    cap_c = coarse_coords.shape[0]
    keys, origin = _set_keys(coarse_coords, coarse_valid)
    par = jnp.floor_divide(fine_coords, s)
    rel = par - origin
    ok = fine_valid & jnp.all((rel >= 0) & (rel < SPAN), axis=-1)
    q = jnp.where(ok, _pack(jnp.clip(rel, 0, SPAN - 1)), _SENTINEL_KEY)
    pos = _searchsorted(keys, q)
    hit = ok & (pos < cap_c) & (keys[jnp.minimum(pos, cap_c - 1)] == q)
    parent = jnp.where(hit, pos, cap_c).astype(jnp.int32)
    child = jnp.where(hit, _child_index(fine_coords - s * par, s), s ** 3).astype(jnp.int32)
    return parent, child
