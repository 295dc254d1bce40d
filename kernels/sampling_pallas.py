"""Farthest point sampling as one Pallas (Triton) GPU kernel: the whole pick loop on chip.

``farthest_point_sample_pallas`` computes exactly what
``jaxgrasp.kernels.sampling.farthest_point_sample`` computes (same indices,
same count, same float32 distances bit for bit), but in ONE kernel launch
instead of about two XLA kernels per pick.

Design (grid = (B,), one program = one thread block per cloud):

* The cloud is padded to ``n_chunks * C`` points (``C = block``, a power of
  two, as Triton tensors must be) and cut into chunks of C points. Padding
  and invalid points get a running min distance of -1, below every real
  squared distance, so they are never picked.
* The running min squared distance of the first ``reg_chunks`` chunks is a
  loop-carried value of the pick loop (registers); the remaining chunks, for
  clouds too large for the register file, keep theirs in the kernel's second
  output (global memory, L2-resident) and are swept by an inner loop.
  Coordinates of the first ``coord_chunks`` chunks are loaded once before the
  loop (registers); the others are re-read every pick (L1 / L2 hits).
  Defaults at N=20,000 (num_warps 8, C=1024): 20 chunks, all min distances
  and 2 chunks of coordinates in registers (the register budget would allow
  9, which spilled and was slower on an H200), 216 kB re-read per pick.
* Per pick: one pass over the chunks (distance to the last pick, running min,
  and an elementwise "best so far" value + chunk number across chunks, strict
  ``>`` so the lower chunk, i.e. the lower index, keeps a tie), then two
  block reductions: the max value, and the lowest global index among the lanes
  holding it. The pick goes to the output, its coordinates are read back with
  three scalar loads for the next pick.
* Already-picked points are not marked: a pick's distance to itself is
  exactly 0, so its running min becomes 0 and stays there, and it can win a
  later pick only when the max is 0, i.e. when every point left is at
  distance 0 from a picked one. From the first pick whose max is <= 0 on
  (``stop``, written after the picks) the reference picks the remaining valid
  points in index order; the wrapper fills those in with a cheap XLA pass.
  This saves a compare and a select per point and pick.
* Squared distances are ``(dx*dx + dy*dy) + dz*dz`` with each product rounded
  on its own. LLVM (and ptxas) would contract ``a*a + b`` into an FMA, which
  rounds once and differs from numpy in the last bit. ``square="max"``
  (default) writes each product as ``max(x*x, 0)`` (lowered to ``maxnumf``,
  which LLVM cannot remove since ``x*x`` may be NaN for all it knows, and
  which sits between the multiply and the add) exactly as the jnp op does;
  ``square="asm"`` (GPU only) emits ``mul.rn.f32`` through inline PTX, which
  is never contracted and saves the three max instructions.
* The re-read chunks' offsets get a traced zero (``min(last pick, 0) * C``) so
  LLVM cannot hoist their 64-bit addresses (one per load: Triton offsets
  are i32 without ``nsw``) out of the pick loop, where they took ~50
  registers and spilled; recomputing them costs ~3 instructions a load.

Spatial pruning (``prune=True``; same results, bit for bit):

* The wrapper (plain XLA, before the kernel) sorts each cloud by a Morton
  (Z-order) code of its valid points, quantised to 10 bits an axis over
  their bounding box, invalid points last, with a stable sort; ``orig[s]``
  is the original index of sorted slot s. It permutes coordinates and
  validity and computes, per chunk of C sorted slots, the box [lo, hi] of
  its valid points (lo = +inf, hi = -inf for a chunk without any). The
  kernel gets the sorted cloud, ``orig``, the boxes, and the coordinates in
  index order (to read a pick's coordinates by its original index).
* Per pick, with p the last pick's coordinates and d_p its running min when
  it was picked (the max of all running mins then; +inf for the first
  pick), chunk c is swept only if gap2(p, box_c) < d_p, where
  gap2 = (gx*gx + gy*gy) + gz*gz, gx = max(lo_x - p_x, p_x - hi_x, 0) etc.,
  with the same rounding as the point distances (products rounded on their
  own). Exactness: float32 rounding is monotone, so for every point q of
  the chunk fl(q_x - p_x) >= fl(lo_x - p_x) when p_x < lo_x (and
  symmetrically above hi_x), hence |fl(q_x - p_x)| >= gx for every axis,
  fl of each square >= the box's square, and the rounded sums keep the
  order: fl(|q - p|^2) >= gap2 >= d_p >= q's running min (every running
  min was <= the max d_p when p was picked). min(running min, distance)
  therefore leaves every point of a skipped chunk unchanged: skipping it is
  exact, whatever the order or the boxes (the Morton order only makes the
  boxes small). An empty chunk has gap2 = +inf and is never swept; after the
  ``stop`` pick (d_p <= 0) nothing is swept.
* The boxes are tested _GROUP (32) at a time as vectors; the result is one
  int32 bit mask a group (a sum of distinct powers of two; one warp holds
  the 32 lanes: a REDUX, no barrier, on sm_90), and each chunk's
  sweep sits under a ``lax.cond`` (scf.if) on its bit, a uniform branch: a
  skipped chunk costs no loads and no arithmetic. A swept chunk updates its
  running mins and its cached max (one block max reduction).
* The pick: the max of the cached chunk maxima (scalar), then the lowest
  ORIGINAL index among the points holding it (the reference's tie rule;
  after the permutation the lowest slot is not the lowest index). A swept
  register chunk also stores its running mins to the min-distance output,
  so that output is always current; when exactly one chunk holds the max
  (the usual case) the tie pass reads that chunk's running mins and
  ``orig`` there, one dynamic slice each, and takes one block min. When
  several do (the first pick, exact ties across chunks), a second path
  goes over the chunks whose max equals it (predicated per chunk) into one
  block min. The kernel writes original indices; the wrapper un-permutes
  the running mins, so ``_finish`` and every semantic above are shared.
* Registers: no per-lane best-value / best-chunk vectors, but one uniform
  word a register chunk (its cached max), the tie pass's candidate vector
  and 6 words a box group are budgeted. ``orig`` is NOT kept in registers
  (it would cost as much as a coordinate, C / 32 / num_warps words a
  chunk, and is needed only at the max): it is loaded in the tie pass, for
  the chunk(s) holding the max, 4 B a point of that chunk a pick. The
  chunk-slice offsets in the loop get the same traced zero as the re-read
  chunks (below): without it LLVM hoisted a 64-bit address a chunk for the
  tie pass, which spilled (C=512 or num_warps 16); with it nothing spills
  at C=512 / 1024 / 2048 with 8 warps, and with 16 (128 registers) one
  offset is reloaded a swept chunk.
* Work: on the bench's table-top clouds (B=4, N=20,000, M=1,024) a numpy
  simulation of this rule (tests/test_sampling_pallas.py) sweeps on average
  18.7 % of the chunks a pick with C=1024 (3.7 of 20) and 13.2 % with
  C=512 (5.3 of 40; 28.7 %, 2.9 of 10, with C=2048), against 100 %
  without pruning. The price: one block reduction (two barriers) a swept
  chunk and one a pick for the tie pass (the 32-box bit mask is a one-warp
  REDUX, no barrier), against two a pick unpruned.
* Cost model (TTIR of this module under jax 0.9.2 compiled for sm_90 with
  Triton 3.9 + its ptxas, defaults C=1024, num_warps 8; the GPU's jax 0.11
  uses XLA's Triton, so real numbers may differ): 215 registers, no spill,
  no FFMA;
  per pick ~94 instructions a thread for the box test and branches, ~87 a
  swept chunk (75 with ``square="asm"``), ~170 for the pick (scalar max and
  chunk count over the cached maxima, the one-chunk tie pass): ~620 a pick
  at 3.7 swept chunks, against ~1,540 for the unpruned loop, and ~44 kB of
  re-read coordinates a pick instead of 216 kB; plus ~9 barriers.

Cost model of the unpruned kernel (checked by compiling the TTIR this
module emits under jax 0.9.2 for sm_90 with Triton 3.9 + ptxas; jax 0.11 on
the GPU uses XLA's own Triton, so the real numbers may differ): the pick loop is ~1,430 SASS instructions a
thread at the defaults (~1,200 with ``square="asm"``), 255 registers, none
spilled inside the loop, no FFMA; 8 warps issuing 4 a cycle gives ~2,860
cycles (~2,390) a pick, plus ~600 cycles of reduction / scalar-load
latency: about 1.9 us (1.6 us) a pick at ~1.8 GHz, i.e. ~1.9 ms (~1.7 ms)
for M = 1,024, if the re-read coordinates hit in L1 (from L2 at ~64 B a
cycle they would take about as long as the arithmetic). B clouds run side
by side on B SMs.

Only APIs present in both jax 0.9.2 and 0.11.x are used: ``pl.pallas_call``
(grid, BlockSpec with a squeezed ``None`` dim, ``input_output_aliases``,
``interpret``, ``compiler_params``), ``pl.ds``, ``pl.multiple_of``,
``jax.experimental.pallas.triton.CompilerParams`` and
``elementwise_inline_asm``; ``lax.fori_loop`` with static bounds, ``lax.cond``
and ``pl.when`` (scf.if) inside the kernel. jax 0.11 warns that the Pallas
Triton backend is deprecated (it still works; Mosaic GPU is its successor).

``interpret=True`` runs the same kernel through Pallas' HLO interpreter on any
backend (slow; for tests on the CPU). ``square="asm"`` has no interpreter and
needs the GPU.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from .sampling import check_fps_inputs as _check_inputs  # one set of checks for both front ends

try:  # the Triton-specific Pallas API (compiler params, inline asm)
    from jax.experimental.pallas import triton as _pltriton
except ImportError:  # pragma: no cover - jaxlib without GPU Pallas
    _pltriton = None

__all__ = ["farthest_point_sample_pallas"]

_WHERE = "farthest_point_sample_pallas"
_BIG = 2**31 - 1  # "no index" in the index reduction
_MIN_CHUNK = 16
_RESERVE = 52  # registers a thread keeps for temporaries and addresses (see _layout), at most cap / 3
_SQUARES = ("max", "asm")
_GROUP = 32  # prune: chunk boxes tested together, one int32 bit mask of chunks to sweep
_MORTON_BITS = 10  # prune: quantisation bits an axis of the Morton code (30-bit codes)


class _Layout(NamedTuple):
    """Static kernel configuration (hashable: a jit static argument)."""

    c: int  # points per chunk (power of two)
    n_chunks: int
    n_reg: int  # chunks whose running min lives in registers
    n_coord: int  # chunks (<= n_reg) whose coordinates live in registers
    num_warps: int
    num_stages: int
    square: str
    interpret: bool
    prune: bool = False  # spatially pruned kernel (Morton order, chunk boxes; see the module docstring)


def _pow2(x: int) -> bool:
    return x >= 1 and (x & (x - 1)) == 0


def _next_pow2(x: int) -> int:
    return 1 << max(0, int(x) - 1).bit_length()


_MAX_COORD_CHUNKS = 2


def _layout(n, block, num_warps, reg_chunks, coord_chunks, num_stages, square, interpret, prune=False) -> _Layout:
    c = min(block, max(_MIN_CHUNK, _next_pow2(n)))
    n_chunks = max(1, -(-n // c))
    # Register budget a thread (one block per SM: 64K 32-bit registers, at
    # most 255 a thread) has for loop-carried / resident data, in words:
    # what it may use, less the best-value / best-chunk vectors and
    # _RESERVE for temporaries and addresses. One (C,) float32 vector takes
    # w words a thread. The min distances come first (one in registers
    # saves 8 B of traffic a pick and point, a coordinate word 4 B), at most
    # half of the registers; then coordinates. Checked by compiling for
    # sm_90 with Triton 3.9 + ptxas: no spills in the pick loop at N=20,000
    # with num_warps 8 (C=1024: 20 + 9 chunks; C=2048: 10 + 4) or 16.
    # prune: no best-value / best-chunk vectors, but one (uniform) word a
    # register chunk for its cached max, the tie pass's candidate vector (w)
    # and 6 words a group of _GROUP chunk boxes (loop-invariant loads LLVM
    # may hoist); the orig indices are not kept in registers (see
    # _fps_kernel_pruned).
    w = max(1, c // (32 * num_warps))
    cap = min(255, 65536 // (32 * num_warps))
    per_chunk = w + 1 if prune else w
    fixed = (w + 6 * -(-n_chunks // _GROUP)) if prune else 2 * w
    budget = max(0, cap - fixed - min(_RESERVE, cap // 3))
    if reg_chunks is None:
        n_reg = min(n_chunks, max(1, min(budget, cap // 2) // per_chunk))
    else:
        n_reg = min(n_chunks, reg_chunks)
    if coord_chunks is None:  # none with memory chunks: their inner loop needs the registers
        # At most _MAX_COORD_CHUNKS: measured on an H200 under jax 0.11.2's Triton (N = 20,000,
        # bench/RESULTS.md), 2 resident chunks took 3.94 ms, 5 took 3.98 ms, the register
        # budget's 9 took 5.81 ms (spills) and 0 took 7.07 ms.
        spare = max(0, budget - n_reg * per_chunk)
        n_coord = 0 if n_reg < n_chunks else min(n_reg, _MAX_COORD_CHUNKS, spare // (3 * w))
    else:
        n_coord = min(n_reg, coord_chunks)
    return _Layout(c, n_chunks, n_reg, n_coord, num_warps, num_stages, square, bool(interpret), bool(prune))


def _check_config(block, num_warps, reg_chunks, coord_chunks, num_stages, square, interpret, prune=False):
    def is_int(v):
        return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

    if not is_int(block) or not _pow2(int(block)) or block < _MIN_CHUNK:
        raise ValueError(f"block in {_WHERE}: expected a power of two >= {_MIN_CHUNK}, got {block!r}")
    if not is_int(num_warps) or not _pow2(int(num_warps)) or num_warps > 32:
        raise ValueError(f"num_warps in {_WHERE}: expected a power of two in 1..32, got {num_warps!r}")
    if not is_int(num_stages) or num_stages < 1:
        raise ValueError(f"num_stages in {_WHERE}: expected an int >= 1, got {num_stages!r}")
    for name, v in (("reg_chunks", reg_chunks), ("coord_chunks", coord_chunks)):
        if v is not None and (not is_int(v) or v < 0):
            raise ValueError(f"{name} in {_WHERE}: expected None or an int >= 0, got {v!r}")
    if not isinstance(prune, (bool, np.bool_)):
        raise ValueError(f"prune in {_WHERE}: expected a bool, got {prune!r}")
    if square not in _SQUARES:
        raise ValueError(f"square in {_WHERE}: expected one of {_SQUARES}, got {square!r}")
    if square == "asm" and interpret:
        raise ValueError(f"square in {_WHERE}: 'asm' (inline PTX) has no interpreter; use 'max' with interpret=True")
    if not interpret and jax.default_backend() != "gpu":
        raise ValueError(
            f"{_WHERE}: the Pallas Triton kernel needs a GPU backend, the default backend is "
            f"{jax.default_backend()!r}; pass interpret=True to run it (slowly) through the Pallas interpreter"
        )
    if square == "asm" and (_pltriton is None or not hasattr(_pltriton, "elementwise_inline_asm")):
        raise ValueError(f"square in {_WHERE}: 'asm' needs jax.experimental.pallas.triton.elementwise_inline_asm")


def farthest_point_sample_pallas(
    points: jax.typing.ArrayLike,
    num_samples: int,
    mask: jax.typing.ArrayLike | None = None,
    *,
    interpret: bool = False,
    num_warps: int = 8,
    block: int = 1024,
    reg_chunks: int | None = None,
    coord_chunks: int | None = None,
    num_stages: int = 1,
    square: str = "max",
    prune: bool = False,
) -> tuple[jax.Array, jax.Array]:
    """Farthest point sampling in one Pallas/Triton kernel (same results as
    ``jaxgrasp.kernels.sampling.farthest_point_sample``).

    Semantics are those of ``farthest_point_sample``, exactly: the first pick
    is the first valid point (lowest index with ``mask`` True and finite
    coordinates); every later pick is the valid point not picked yet with the
    largest float32 squared distance ``(dx*dx + dy*dy) + dz*dz`` (products
    rounded separately) to its nearest picked point, ties to the lowest index;
    masked and non-finite points are never picked; ``indices[count:]`` repeat
    the first pick.

    Args:
      points: (N, 3) or (..., N, 3) float array, any frame, metres (only
        distances are compared). Leading dims are batch dims: one kernel
        program (thread block) per cloud. Computed in float32.
      num_samples: M, static Python int >= 1.
      mask: (N,) / (..., N) bool or None (all valid).
      interpret: run through the Pallas interpreter (any backend, slow;
        tests). False needs a GPU backend.
      num_warps: warps per program (power of two, <= 32).
      block: chunk size C, a power of two >= 16 (capped at the next power of
        two >= N); N is padded to a multiple of C.
      reg_chunks: chunks whose running min distance is kept in registers
        (loop carry); None picks as many as fit a register budget. The rest
        live in global memory and are swept by an inner loop (large N).
      coord_chunks: chunks (<= reg_chunks) whose coordinates are loaded once
        and kept in registers; the rest are re-read every pick. None: what
        the register budget allows, at most 2 (fastest measured on an H200).
      num_stages: Triton software-pipelining stages (1: none; the pick loop
        is sequential, pipelining it would only cost shared memory).
      square: "max" (default: ``max(x*x, 0)``, blocks FMA contraction, as the
        jnp op does) or "asm" (inline ``mul.rn.f32``, GPU only).
      prune: bool. True: the spatially pruned kernel (module docstring):
        the cloud is Morton-sorted into chunks with bounding boxes, and each
        pick sweeps only the chunks its predecessor can change (exact, same
        results). False (default until measured on a GPU): every chunk
        every pick.

    Returns:
      indices: (M,) / (..., M) int32; ``[count:]`` repeat ``indices[0]``; all
        0 when no point is valid (or N == 0).
      count: () / (...) int32, ``min(M, number of valid points)``.

    Raises:
      ValueError: points not (..., N, 3), mask shape not points.shape[:-1],
        num_samples not an int >= 1, a bad kernel parameter, or
        ``interpret=False`` on a non-GPU backend.
      TypeError: points not floating point, mask not bool.
    """
    points, mask, m, lead = _check_inputs(points, num_samples, mask)
    _check_config(block, num_warps, reg_chunks, coord_chunks, num_stages, square, interpret, prune)
    n = points.shape[-2]
    lay = _layout(n, int(block), int(num_warps), reg_chunks, coord_chunks, int(num_stages), square, interpret,
                  bool(prune))
    b = int(np.prod(lead)) if lead else 1
    idx, count, _ = _fps_pallas(points.reshape(b, n, 3), mask.reshape(b, n), m, lay)
    return idx.reshape(lead + (m,)), count.reshape(lead)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _fps_pallas(points, mask, m: int, lay: _Layout):
    """(B, N, 3) float32, (B, N) bool -> indices (B, M) int32, count (B,)
    int32, and the running min squared distance (B, N) float32 with the
    semantics of ``sampling._fps_core``'s third output (tests)."""
    b, n, _ = points.shape
    if b == 0 or n == 0:
        return jnp.zeros((b, m), jnp.int32), jnp.zeros((b,), jnp.int32), jnp.zeros((b, n), jnp.float32)
    npad = lay.n_chunks * lay.c
    valid = mask & jnp.all(jnp.isfinite(points), axis=-1)
    clean = jnp.where(valid[..., None], points, jnp.float32(0.0))
    xyz = jnp.pad(jnp.swapaxes(clean, 1, 2), ((0, 0), (0, 0), (0, npad - n)))
    md0 = jnp.pad(jnp.where(valid, jnp.float32(jnp.inf), jnp.float32(-1.0)), ((0, 0), (0, npad - n)),
                  constant_values=-1.0)
    if lay.prune:
        orig, xyz_s, md0_s, box = jax.vmap(functools.partial(_prune_inputs, lay=lay))(xyz, md0)
        raw, md_s = _pallas_fps_call_pruned(xyz_s, md0_s, orig, box, xyz, m, lay)
        # the running min back in index order (slot s of the sorted cloud is point orig[s])
        md = jax.vmap(lambda o, d: jnp.zeros((npad,), jnp.float32).at[o].set(d, unique_indices=True))(orig, md_s)
    else:
        raw, md = _pallas_fps_call(xyz, md0, m, lay)
    idx, count, min_d = jax.vmap(functools.partial(_finish, m=m))(raw[:, :m], raw[:, m], md[:, :n], valid)
    return idx, count, min_d


def _finish(picks, stop, md, valid, m):
    """One cloud: kernel picks [0, stop) are final; from ``stop`` on, the
    remaining valid points in index order (every point left is at distance 0
    from a picked one, so the reference takes them lowest index first).
    Then padding with the first pick, and the min distances with picks
    0..M-2 and invalid points set to -1 (``_fps_core``'s convention)."""
    n = valid.shape[0]
    ar = jnp.arange(m, dtype=jnp.int32)
    head = ar < stop
    picked = jnp.zeros((n,), bool).at[jnp.where(head, picks, n)].set(True, mode="drop")
    tail = jnp.nonzero(valid & ~picked, size=m, fill_value=0)[0].astype(jnp.int32)
    idx = jnp.where(head, picks, tail[jnp.clip(ar - stop, 0, m - 1)])
    count = jnp.minimum(jnp.sum(valid, dtype=jnp.int32), m).astype(jnp.int32)
    idx = jnp.where(ar < count, idx, idx[0])
    k = m - 1
    marked = jnp.zeros((n,), bool).at[jnp.where(ar[:k] < count, idx[:k], n)].set(True, mode="drop")
    min_d = jnp.where(valid & ~marked, md, jnp.float32(-1.0))
    return idx, count, min_d


def _spread3(v):
    """10-bit ints (int32) -> their bits at every third position (bit i at 3 i)."""
    v = v & 0x3FF
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    return (v | (v << 2)) & 0x09249249


def _prune_inputs(xyz, md0, lay: _Layout):
    """One cloud, prune mode. xyz (3, Npad) clean coordinates, md0 (Npad,)
    (inf valid, -1 invalid / padding) -> orig (Npad,) int32 (the original
    index of each sorted slot: a permutation of 0..Npad-1, padding last in
    its own order), xyz and md0 in that order, and the chunk boxes (6, G)
    float32 (G = n_chunks rounded up to _GROUP): rows lo_x, lo_y, lo_z,
    hi_x, hi_y, hi_z of the valid points of each chunk of the sorted cloud,
    +inf / -inf for a chunk without any (and for the G - n_chunks dummies),
    so that such a chunk is never swept.

    The order is a Morton (Z-order) code of the valid points quantised to
    _MORTON_BITS bits an axis over their bounding box, invalid points after
    every valid one, a stable sort (equal codes keep index order). Any order
    gives the same picks (the skip test is exact for any boxes); this one
    makes the boxes small."""
    c, nch = lay.c, lay.n_chunks
    valid = md0 > 0  # inf: valid, -1: invalid or padding
    lo = jnp.min(jnp.where(valid, xyz, jnp.inf), axis=1, keepdims=True)
    hi = jnp.max(jnp.where(valid, xyz, -jnp.inf), axis=1, keepdims=True)
    ext = hi - lo
    t = (xyz - lo) / jnp.where(ext > 0, ext, jnp.float32(1.0))
    t = jnp.where(valid & (ext > 0) & jnp.isfinite(t), t, jnp.float32(0.0))  # nothing valid / flat axis / overflow: 0
    qn = 1 << _MORTON_BITS
    q = jnp.clip((t * qn).astype(jnp.int32), 0, qn - 1)
    code = _spread3(q[0]) | (_spread3(q[1]) << 1) | (_spread3(q[2]) << 2)
    code = jnp.where(valid, code, jnp.int32(1 << (3 * _MORTON_BITS)))  # after every valid code
    orig = jnp.argsort(code, stable=True).astype(jnp.int32)
    xyz_s = xyz[:, orig]
    md0_s = md0[orig]
    v = (md0_s > 0).reshape(nch, c)
    pc = xyz_s.reshape(3, nch, c)
    blo = jnp.min(jnp.where(v, pc, jnp.inf), axis=2)  # (3, n_chunks)
    bhi = jnp.max(jnp.where(v, pc, -jnp.inf), axis=2)
    g = _GROUP * -(-nch // _GROUP)
    box = jnp.concatenate([
        jnp.pad(blo, ((0, 0), (0, g - nch)), constant_values=jnp.inf),
        jnp.pad(bhi, ((0, 0), (0, g - nch)), constant_values=-jnp.inf),
    ])
    return orig, xyz_s, md0_s, box


def _compiler_kwargs(lay: _Layout):
    if lay.interpret:
        return {}
    params_cls = getattr(_pltriton, "CompilerParams", None) or getattr(_pltriton, "TritonCompilerParams")
    return {"compiler_params": params_cls(num_warps=lay.num_warps, num_stages=lay.num_stages)}


def _pallas_fps_call_pruned(xyz_s, md0_s, orig, box, xyz, m, lay: _Layout):
    """Prune mode: xyz_s (B, 3, Npad), md0_s (B, Npad) and orig (B, Npad)
    in sorted order, box (B, 6, G), xyz (B, 3, Npad) in index order (the
    next pick's coordinates are read from it by original index) -> raw
    (B, M + 1) int32 (original indices, then ``stop``) and the running min
    distances (B, Npad) in sorted order."""
    b, _, npad = xyz.shape
    g = box.shape[-1]
    kernel = functools.partial(_fps_kernel_pruned, m=m, lay=lay)
    row = lambda i: (i, 0)
    mat = lambda i: (i, 0, 0)
    raw, md, _ = pl.pallas_call(
        kernel,
        out_shape=(
            jax.ShapeDtypeStruct((b, m + 1), jnp.int32),
            jax.ShapeDtypeStruct((b, npad), jnp.float32),
            jax.ShapeDtypeStruct((b, g), jnp.float32),  # scratch: the memory chunks' cached max
        ),
        grid=(b,),
        in_specs=[
            pl.BlockSpec(block_shape=(None, 3, npad), index_map=mat),
            pl.BlockSpec(block_shape=(None, npad), index_map=row),
            pl.BlockSpec(block_shape=(None, npad), index_map=row),
            pl.BlockSpec(block_shape=(None, 6, g), index_map=mat),
            pl.BlockSpec(block_shape=(None, 3, npad), index_map=mat),
        ],
        out_specs=[
            pl.BlockSpec(block_shape=(None, m + 1), index_map=row),
            pl.BlockSpec(block_shape=(None, npad), index_map=row),
            pl.BlockSpec(block_shape=(None, g), index_map=row),
        ],
        input_output_aliases={1: 1},  # md0_s is the initial content of the min-distance output
        interpret=lay.interpret,
        **_compiler_kwargs(lay),
    )(xyz_s, md0_s, orig, box, xyz)
    return raw, md


def _pallas_fps_call(xyz, md0, m, lay: _Layout):
    """xyz (B, 3, Npad) float32, md0 (B, Npad) float32 (inf valid, -1 not)
    -> raw (B, M + 1) int32 (picks, then ``stop``) and the kernel's running
    min distances (B, Npad)."""
    b, _, npad = xyz.shape
    kernel = functools.partial(_fps_kernel, m=m, lay=lay)
    return pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((b, m + 1), jnp.int32), jax.ShapeDtypeStruct((b, npad), jnp.float32)),
        grid=(b,),
        in_specs=[
            pl.BlockSpec(block_shape=(None, 3, npad), index_map=lambda i: (i, 0, 0)),
            pl.BlockSpec(block_shape=(None, npad), index_map=lambda i: (i, 0)),
        ],
        out_specs=[
            pl.BlockSpec(block_shape=(None, m + 1), index_map=lambda i: (i, 0)),
            pl.BlockSpec(block_shape=(None, npad), index_map=lambda i: (i, 0)),
        ],
        input_output_aliases={1: 1},  # md0 is the initial content of the min-distance output
        interpret=lay.interpret,
        **_compiler_kwargs(lay),
    )(xyz, md0)


def _square_max(v):
    # max(v*v, 0) == v*v for every v that can come here (finite or +-inf:
    # coordinates are cleaned; v*v is never -0), but a product that goes
    # through max cannot be contracted into the following add. Lowered to
    # maxnumf, which LLVM keeps: for a NaN v*v it would differ from v*v.
    return jnp.maximum(v * v, jnp.float32(0.0))


def _square_asm(v):
    (out,) = _pltriton.elementwise_inline_asm(
        "mul.rn.f32 $0, $1, $1;",  # .rn: rounded product, never fused into an FMA
        args=[v],
        constraints="=r,r",
        pack=1,
        result_shape_dtypes=[jax.ShapeDtypeStruct(v.shape, v.dtype)],
    )
    return out


def _fps_kernel(p_ref, md_in_ref, idx_ref, md_ref, *, m: int, lay: _Layout):
    """One cloud. p_ref (3, Npad) clean coordinates; md_ref (Npad,) running
    min distance, aliased with md_in_ref (initial: inf valid, -1 invalid /
    padding); idx_ref (M + 1,): picks, then ``stop`` = first pick index
    whose max was <= 0 (M if none)."""
    del md_in_ref  # same buffer as md_ref
    c, n_chunks, n_reg, n_coord = lay.c, lay.n_chunks, lay.n_reg, lay.n_coord
    square = _square_asm if lay.square == "asm" else _square_max
    lane = jax.lax.iota(jnp.int32, c)

    def sl(k):
        return pl.ds(k * c, c)

    resident = [tuple(p_ref[a, sl(k)] for a in range(3)) for k in range(n_coord)]

    def sqdist(x, y, z, lp):
        # (dx*dx + dy*dy) + dz*dz, this order, products rounded on their own
        return (square(x - lp[0]) + square(y - lp[1])) + square(z - lp[2])

    def sweep(mds, lp, zero=None):
        """Update the running min with the last pick's coordinates ``lp``
        (None: no update, the first pick) and return the new register
        chunks and the per-lane best value and chunk (lowest chunk on ties).
        ``zero`` is a traced int32 0 that the compiler cannot prove to be 0:
        added to the re-read chunks' offsets it keeps LLVM from hoisting
        their (64-bit, one per load) addresses out of the pick loop, where
        they would take registers (and spill) instead of ~3 instructions a
        load to recompute."""
        new, bv, bk = [], None, None
        for k in range(n_reg):
            md = mds[k]
            if lp is not None:
                if k < n_coord:
                    xyz_k = resident[k]
                else:
                    s = sl(k) if zero is None else pl.ds(pl.multiple_of(k * c + zero, c), c)
                    xyz_k = tuple(p_ref[a, s] for a in range(3))
                md = jnp.minimum(md, sqdist(*xyz_k, lp))
            new.append(md)
            if bv is None:
                bv, bk = md, jnp.zeros((c,), jnp.int32)
            else:
                take = md > bv
                bv, bk = jnp.where(take, md, bv), jnp.where(take, jnp.int32(k), bk)
        if bv is None:
            bv, bk = jnp.full((c,), -jnp.inf, jnp.float32), jnp.zeros((c,), jnp.int32)
        if n_chunks > n_reg:

            def chunk(j, carry):
                bv, bk = carry
                s = pl.ds(pl.multiple_of(j * c, c), c)
                md = md_ref[s]
                if lp is not None:
                    md = jnp.minimum(md, sqdist(p_ref[0, s], p_ref[1, s], p_ref[2, s], lp))
                    md_ref[s] = md
                take = md > bv
                return jnp.where(take, md, bv), jnp.where(take, j, bk)

            bv, bk = jax.lax.fori_loop(n_reg, n_chunks, chunk, (bv, bk))
        return tuple(new), bv, bk

    def select(bv, bk):
        top = jnp.max(bv)
        nxt = jnp.min(jnp.where(bv == top, bk * c + lane, _BIG))
        return top, nxt

    def coords(i):
        return tuple(p_ref[a, i] for a in range(3))

    mds, bv, bk = sweep(tuple(md_ref[sl(k)] for k in range(n_reg)), None)
    top, nxt = select(bv, bk)
    idx_ref[0] = nxt
    stop = jnp.where(top > 0, jnp.int32(m), jnp.int32(0))

    def pick(i, carry):
        mds, lp, zero, stop = carry
        # zero * c: Triton's alignment analysis sees a multiple of c even for
        # chunk 0 (where 0 + zero folds away a multiple_of hint), so every
        # re-read chunk still loads as 128-bit vectors
        mds, bv, bk = sweep(mds, lp, zero * c)
        top, nxt = select(bv, bk)
        idx_ref[i] = nxt
        stop = jnp.where((stop == m) & (top <= 0), i, stop)
        return mds, coords(nxt), jnp.minimum(nxt, 0), stop  # nxt >= 0: min(nxt, 0) == 0

    mds, _, _, stop = jax.lax.fori_loop(1, m, pick, (mds, coords(nxt), jnp.minimum(nxt, 0), stop))
    for k in range(n_reg):
        md_ref[sl(k)] = mds[k]
    idx_ref[m] = stop


def _gap2(lo, hi, lp, square):
    """Squared distance from ``lp`` to the boxes [lo, hi] (per axis: lo, hi
    arrays or scalars), (gx*gx + gy*gy) + gz*gz with products rounded on
    their own, exactly like the point distances: a lower bound of every
    box point's float32 squared distance to ``lp`` (rounding is monotone).
    An empty box (lo = +inf, hi = -inf) is at +inf."""
    g = [jnp.maximum(jnp.maximum(lo[a] - lp[a], lp[a] - hi[a]), jnp.float32(0.0)) for a in range(3)]
    return (square(g[0]) + square(g[1])) + square(g[2])


def _tree(op, xs):
    xs = list(xs)
    while len(xs) > 1:
        xs = [op(xs[i], xs[i + 1]) if i + 1 < len(xs) else xs[i] for i in range(0, len(xs), 2)]
    return xs[0]


def _fps_kernel_pruned(p_ref, md_in_ref, orig_ref, box_ref, q_ref, idx_ref, md_ref, cm_ref, *, m: int, lay: _Layout):
    """One cloud, prune mode. p_ref (3, Npad) clean coordinates, md_ref
    (Npad,) running min (aliased with md_in_ref; always current: swept
    register chunks are stored too) and orig_ref (Npad,) in the
    wrapper's Morton order; box_ref (6, G) the chunk boxes; q_ref (3, Npad)
    the coordinates in index order; idx_ref (M + 1,) the picks (original
    indices), then ``stop``; cm_ref (G,) scratch: the cached max running
    min of the memory chunks (the register chunks' are loop carries).

    Per pick, with ``lp`` / ``dp`` the last pick's coordinates and value:
    the chunks with gap2(lp, box) < dp (one vector test a group of _GROUP
    boxes, reduced to a bit mask) are swept (distance, running min, stored
    to md_ref too, the chunk's max: one block reduction); the others,
    skipped under a uniform ``lax.cond``, cost neither loads nor
    arithmetic. The next pick's value is the max of the cached chunk maxima
    (scalar); the tie pass then takes the lowest original index holding it:
    from md_ref / orig_ref of the one chunk holding it, or, when several
    do, over those chunks; in one block min."""
    del md_in_ref  # same buffer as md_ref
    c, n_chunks, n_reg, n_coord = lay.c, lay.n_chunks, lay.n_reg, lay.n_coord
    square = _square_asm if lay.square == "asm" else _square_max
    n_groups = -(-n_reg // _GROUP)
    g_iota = jax.lax.iota(jnp.int32, _GROUP)
    g_bit = jnp.left_shift(jnp.int32(1), g_iota)  # bit k of a group's mask: sweep chunk 32 g + k

    def sl(k):
        return pl.ds(k * c, c)

    resident = [tuple(p_ref[a, sl(k)] for a in range(3)) for k in range(n_coord)]

    def sqdist(x, y, z, lp):
        return (square(x - lp[0]) + square(y - lp[1])) + square(z - lp[2])

    def sweep_masks(lp, dp):
        masks = []
        for g in range(n_groups):
            s = pl.ds(g * _GROUP, _GROUP)
            gap = _gap2([box_ref[a, s] for a in range(3)], [box_ref[3 + a, s] for a in range(3)], lp, square)
            # distinct powers of two: the sum is their bitwise or
            masks.append(jnp.sum(jnp.where(gap < dp, g_bit, jnp.int32(0))))
        return masks

    def is_set(masks, k):
        bit = np.int32(np.uint32(1 << (k % _GROUP)).view(np.int32))
        return (masks[k // _GROUP] & bit) != 0

    def mem_slice(j):
        return pl.ds(pl.multiple_of(j * c, c), c)

    def dyn(k, zero):  # chunk k's slice, with the anti-hoisting zero in the loop (see _fps_kernel's sweep)
        return sl(k) if zero is None else pl.ds(pl.multiple_of(k * c + zero, c), c)

    def update(mds, cms, lp, dp, zero):
        """Sweep the chunks ``lp`` can change; returns the new register
        chunks and their cached maxima (the memory chunks' are updated in
        place)."""
        masks = sweep_masks(lp, dp)
        new_md, new_cm = [], []
        for k in range(n_reg):

            def swept(md, cm, k=k):
                if k < n_coord:
                    xyz_k = resident[k]
                else:
                    xyz_k = tuple(p_ref[a, dyn(k, zero)] for a in range(3))
                md = jnp.minimum(md, sqdist(*xyz_k, lp))
                md_ref[dyn(k, zero)] = md  # kept current in memory too: the tie pass reads it there
                return md, jnp.max(md)

            md, cm = jax.lax.cond(is_set(masks, k), swept, lambda md, cm: (md, cm), mds[k], cms[k])
            new_md.append(md)
            new_cm.append(cm)
        if n_chunks > n_reg:

            def chunk(j, carry):
                gap = _gap2([box_ref[a, j] for a in range(3)], [box_ref[3 + a, j] for a in range(3)], lp, _square_max)

                @pl.when(gap < dp)
                def _():
                    s = mem_slice(j)
                    md = jnp.minimum(md_ref[s], sqdist(p_ref[0, s], p_ref[1, s], p_ref[2, s], lp))
                    md_ref[s] = md
                    cm_ref[j] = jnp.max(md)

                return carry

            jax.lax.fori_loop(n_reg, n_chunks, chunk, 0)
        return tuple(new_md), tuple(new_cm)

    def select(mds, cms, zero=None):
        """(max running min, lowest original index holding it)."""
        top = _tree(jnp.maximum, cms) if cms else jnp.float32(-jnp.inf)
        if n_chunks > n_reg:
            top = jax.lax.fori_loop(n_reg, n_chunks, lambda j, t: jnp.maximum(t, cm_ref[j]), top)

        # the chunks holding the max: the lowest one, and how many
        hit = [cms[k] == top for k in range(n_reg)]
        kstar = _tree(jnp.minimum, [jnp.where(h, jnp.int32(k), _BIG) for k, h in enumerate(hit)]) if hit else _BIG
        n_top = _tree(jnp.add, [h.astype(jnp.int32) for h in hit]) if hit else jnp.int32(0)
        if n_chunks > n_reg:

            def count(j, carry):
                h = cm_ref[j] == top
                # (no literal operand in this select: Pallas' Triton lowering typed one as i1)
                return jnp.where(h, jnp.minimum(carry[0], j), carry[0]), carry[1] + h.astype(jnp.int32)

            kstar, n_top = jax.lax.fori_loop(n_reg, n_chunks, count, (kstar, n_top))

        def single():
            # one chunk holds the max (the usual case): its running mins (md_ref is kept
            # current) and orig, one dynamic slice each, no per-chunk work
            s = pl.ds(pl.multiple_of(kstar * c, c), c)
            return jnp.min(jnp.where(md_ref[s] == top, orig_ref[s], _BIG))

        def ties():
            cand = jnp.full((c,), _BIG, jnp.int32)
            for k in range(n_reg):

                def take(cand, k=k):
                    return jnp.minimum(cand, jnp.where(mds[k] == top, orig_ref[dyn(k, zero)], _BIG))

                cand = jax.lax.cond(cms[k] == top, take, lambda cand: cand, cand)
            if n_chunks > n_reg:

                def mem(j, cand):
                    def take(cand):
                        s = mem_slice(j)
                        return jnp.minimum(cand, jnp.where(md_ref[s] == top, orig_ref[s], _BIG))

                    return jax.lax.cond(cm_ref[j] == top, take, lambda cand: cand, cand)

                cand = jax.lax.fori_loop(n_reg, n_chunks, mem, cand)
            return jnp.min(cand)

        # top <= 0: this pick and every later one are replaced by the wrapper's tail fill, and
        # no later sweep changes anything (gap2 >= 0 >= top): any in-range index will do
        # (the else branch computes its 0: a Triton scf.yield needs a value, not a literal)
        nxt = jax.lax.cond(
            top > 0,
            lambda t: jax.lax.cond(n_top == 1, single, ties),
            lambda t: (t > 0).astype(jnp.int32),
            top,
        )
        return top, nxt

    def coords(i):
        return tuple(q_ref[a, i] for a in range(3))

    mds = tuple(md_ref[sl(k)] for k in range(n_reg))
    cms = tuple(jnp.max(md) for md in mds)
    if n_chunks > n_reg:

        def init(j, carry):
            cm_ref[j] = jnp.max(md_ref[mem_slice(j)])
            return carry

        jax.lax.fori_loop(n_reg, n_chunks, init, 0)
    top, nxt = select(mds, cms)
    idx_ref[0] = nxt
    stop = jnp.where(top > 0, jnp.int32(m), jnp.int32(0))

    def pick(i, carry):
        mds, cms, lp, dp, zero, stop = carry
        mds, cms = update(mds, cms, lp, dp, zero * c)
        top, nxt = select(mds, cms, zero * c)
        idx_ref[i] = nxt
        stop = jnp.where((stop == m) & (top <= 0), i, stop)
        return mds, cms, coords(nxt), top, jnp.minimum(nxt, 0), stop

    carry = (mds, cms, coords(nxt), top, jnp.minimum(nxt, 0), stop)
    _, _, _, _, _, stop = jax.lax.fori_loop(1, m, pick, carry)  # md_ref is current: no write-back
    idx_ref[m] = stop
