"""Exact queries against triangle meshes: closest points, winding numbers,
signed distance and ray casting.

No acceleration structure: every answer is exact (up to float rounding) for
any triangle soup, and the work is organised so that XLA never stores the
(points x faces) pair table and can skip what provably cannot matter:

- Faces are cut into static chunks of ``face_chunk`` consecutive faces, each
  with the bounding box of its valid faces; queries into blocks of
  ``point_chunk`` walked by ``lax.map``. One loop step is one fused
  elementwise-plus-reduction pass over a ``(face_chunk, point_chunk)`` tile
  whose result is a running (point_chunk,) minimum or sum. Peak memory is
  O(point_chunk * F / face_chunk + F) whatever P is.
- Distances: a bounded ``lax.while_loop`` visits the chunks of a block
  nearest box first and stops once the nearest unvisited box is farther than
  the block's worst current distance (exact: no face in it can be closer).
  Spatially compact blocks (grid tiles, neighbouring points) skip most chunks;
  unordered points visit all of them (brute force).
- Rays: a block whose rays all miss the mesh's box costs one box test; else
  each chunk's box is slab-tested against the block's rays and the chunks are
  visited by entry distance, each only if some ray could still hit it before
  its current best.
- Winding numbers: a ``lax.scan`` over all chunks (every face contributes).

Layout: faces on the major axis and queries on the minor one, each step
reducing over the faces with a plain min / sum: XLA:CPU vectorises that form
across the queries (2.5x faster than reducing along the minor axis) while a
variadic min+argmin reduction runs scalar there (5-8x slower). So the loops
carry only the running minimum and the *chunk* that holds it; the face index
is then recovered by re-evaluating that one chunk for each query (an argmin
over ``face_chunk`` faces). Exact ties between faces (a shared edge or
vertex) go to the first chunk visited, then the lowest index in it.
``atan2`` is a polynomial (max error 1e-6 rad, about float32 rounding)
because XLA:CPU's atan2 does not vectorise (4.5x slower).

Geometry conventions:

- ``closest_point_on_triangles``: the Voronoi regions of a triangle (Ericson,
  Real-Time Collision Detection 5.1.5: interior, 3 edges, 3 vertices) covered
  branch-free as the minimum over four candidate points that all lie on the
  triangle: the plane projection when it falls inside, and the clamped
  projections onto the three edges (a vertex region is an edge clamped at an
  end). Ericson's own region tests cancel catastrophically for slivers in
  float32 (measured: distance errors up to 0.6 on unit-size near-collinear
  faces); with candidates on the triangle a bad pick can only be another point
  of the triangle, so the minimum is exact for degenerate faces too (a segment
  or a point), never NaN. Per-face constants (edge lengths, Gram matrix and
  reciprocals) are hoisted out of the pair loop: a pair costs two dot
  products and no division.
- ``winding_number``: the generalised winding number (Jacobson et al. 2013),
  the sum of the faces' signed solid angles (Van Oosterom & Strackee 1983:
  ``tan(omega / 2) = a . (b x c) / (|a||b||c| + (a.b)|c| + (a.c)|b| + (b.c)|a|)``
  with ``a, b, c`` the vertices relative to the query point) over 4 pi. For a
  closed, outward-wound (counter-clockwise seen from outside) mesh it is 1
  inside and 0 outside; ``> 0.5`` is the inside test. On the surface it is
  undefined (some value in between).
- ``signed_distance``: ``sqrt(sq_dist)``, negative where the winding number is
  above 0.5. For a point block that has no point inside the bounding box of
  the valid faces the winding number is skipped (it is exactly 0 there for a
  closed mesh): a ``lax.cond``, which halves the cost of a padded SDF grid.
- ``ray_mesh_intersect``: a watertight ray-triangle test (edge functions that
  are exactly antisymmetric between the two faces sharing an edge, so float
  rounding can never let a ray slip between them; Moller-Trumbore's
  barycentrics can, by ~eps * distance / face size), two-sided (front and
  back faces), the nearest hit with ``t_min < t <= t_max`` (t in units of the
  direction's length). A ray through a shared edge or vertex reports either
  face.

Bad values are masked, never NaN: a face with a non-finite vertex counts as
masked; a non-finite query point gets the "no face" result (sq_dist +inf,
face -1, winding number 0); a ray with a non-finite or zero origin/direction
hits nothing. (Under ``vmap`` the skips become selects and the loops run until
every batch member is done: still exact, no longer cheaper.)

All ops take one mesh and one set of queries; batch with ``jax.vmap``. They
jit themselves (chunk sizes static); calling them inside an outer jit is fine.

Prepare once, cast often: ``prepare_ray_mesh`` does the per-mesh half of
``ray_mesh_intersect`` (clean and chunk the faces, chunk and mesh boxes, the
per-face constants: O(F) work on every call there) and returns a ``RayMesh``
pytree that stays on the device; ``ray_mesh_intersect_prepared`` casts on
it, and ``ray_mesh_intersect_batched`` casts K meshes' own rays in one call
(a stack from ``stack_ray_meshes`` or a (K, F, 3, 3) ``prepare_ray_mesh``):
one culling loop over all meshes' chunks (``method="loop"``, the CPU form),
or every face of every chunk the loop would visit with its tie rule
reproduced (``"dense"``, for devices where a loop step costs more than a
chunk). All give bit-identical hits to ``ray_mesh_intersect``.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxgrasp import _checks

# The prepare-once ray API (RayMesh, prepare_ray_mesh, stack_ray_meshes, ray_mesh_intersect_prepared,
# ray_mesh_intersect_batched) is public here but not yet in __all__: kernels/__init__.py re-exports
# every name of __all__ (tests/test_kernels_api.py) and is edited separately.
__all__ = [
    "ClosestPoint", "RayHit", "RayMesh", "closest_point_on_triangles", "mesh_triangles", "prepare_ray_mesh",
    "ray_mesh_intersect", "ray_mesh_intersect_batched", "ray_mesh_intersect_prepared", "signed_distance",
    "stack_ray_meshes", "tile_order", "winding_number",
]

# Chunk defaults per backend: (face_chunk, point_chunk). CPU values measured on
# a 2-core x86 CPU with 3,072-face meshes (distance: face chunks 32..256 within
# 20% on unordered points; rays: 32 is 1.7x faster than 64 on camera rays, the
# block-level box skip doing most of the work); GPU values give each loop step
# ~1e7..3e7 pairs (to be tuned on the device).
_DEFAULT_CHUNKS = {"cpu": (64, 4096), "gpu": (512, 65536)}
# rays on the CPU: blocks of 1024 in tile_order (16x16 pixel tiles) took 25 ms for 640x360
# camera rays on a 3,072-face torus, against 100 ms for row-major blocks of 4096.
_DEFAULT_RAY_CHUNKS = {"cpu": (32, 1024), "gpu": (256, 65536)}


class ClosestPoint(NamedTuple):
    """Result of ``closest_point_on_triangles`` (P queries).

    Attributes:
      sq_dist: (P,) float, squared distance to the nearest valid face,
        squared metres (the points' unit squared); +inf when there is none.
      point: (P, 3) float, the closest point on the mesh, the points' frame;
        0 when there is no valid face.
      face: (P,) int32, index of the face that holds it (one of exactly tied
        faces, deterministically); -1 when there is none.
      barycentric: (P, 3) float, ``(u, v, w)`` with ``point = u A + v B + w C``
        for that face's vertices, each in [0, 1], summing to 1; 0 when none.
    """

    sq_dist: jax.Array
    point: jax.Array
    face: jax.Array
    barycentric: jax.Array


class RayHit(NamedTuple):
    """Result of ``ray_mesh_intersect`` (R rays).

    Attributes:
      t: (R,) float, ray parameter of the nearest hit, ``hit point = origin +
        t * direction`` (metres when the direction is a unit vector); +inf
        when the ray hits nothing.
      face: (R,) int32, the face hit; -1 when nothing is hit.
      hit: (R,) bool.
    """

    t: jax.Array
    face: jax.Array
    hit: jax.Array


# ---------------------------------------------------------------------------
# input checks
# ---------------------------------------------------------------------------


def _as(x: Any) -> Any:
    return x if x is None or hasattr(x, "dtype") else np.asarray(x)


def _check_chunk(name: str, v: Any, where: str) -> None:
    if v is not None and (isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < 1):
        raise ValueError(f"{name} in {where}: expected a positive int or None, got {v!r}")


def _chunks(face_chunk: int | None, point_chunk: int | None, num_faces: int, rays: bool = False) -> tuple[int, int]:
    """Static chunk sizes: the backend's defaults where None; a face chunk
    never larger than the face count (at least 1)."""
    backend = jax.default_backend()
    fc, pc = (_DEFAULT_RAY_CHUNKS if rays else _DEFAULT_CHUNKS)["cpu" if backend == "cpu" else "gpu"]
    fc = int(face_chunk or fc)
    return max(1, min(fc, num_faces)), int(point_chunk or pc)


def _check_queries(name: str, x: Any, where: str) -> int:
    shape = tuple(np.shape(x))
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(f"{name} in {where}: expected shape (P, 3), got {_checks.shape_str(shape)}")
    _checks.check_float(name, x, where)
    return shape[0]


def _check_triangles(triangles: Any, face_mask: Any, where: str) -> int:
    shape = tuple(np.shape(triangles))
    if len(shape) != 3 or shape[1:] != (3, 3):
        raise ValueError(
            f"triangles in {where}: expected shape (F, 3, 3) (face, vertex, xyz), got {_checks.shape_str(shape)}"
        )
    _checks.check_float("triangles", triangles, where)
    _checks.check_mask(face_mask, shape[0], "face_mask", where)
    return shape[0]


def _full_mask(face_mask: Any, nf: int) -> Any:
    """An explicit all-True mask for None, so that masked and unmasked calls
    share one compilation."""
    return np.ones((nf,), bool) if face_mask is None else face_mask


def _dtype(*xs: Any) -> Any:
    return jnp.result_type(*(x.dtype for x in xs))


# ---------------------------------------------------------------------------
# shared machinery
# ---------------------------------------------------------------------------


def _inv(x: jax.Array) -> jax.Array:
    """1 / x where x > 0, else 0 (no inf / NaN)."""
    pos = x > 0
    return jnp.where(pos, 1 / jnp.where(pos, x, 1), 0)


def _faces(triangles: jax.Array, face_mask: jax.Array | None, fc: int):
    """Clean, chunked faces.

    Returns ``(tri, valid, lo, hi)``: tri (n fc, 3, 3) with invalid (masked,
    non-finite) faces zeroed and zero padding appended so that there are
    n >= 1 whole chunks; valid (n fc,); lo, hi (n, 3), the bounding box of
    each chunk's valid faces (lo > hi for a chunk without one). Chunks are
    consecutive faces: culling is best when the face order is spatially
    coherent, as meshes built or loaded as surfaces are.
    """
    valid = jnp.all(jnp.isfinite(triangles), axis=(1, 2))
    if face_mask is not None:
        valid = valid & face_mask
    f = triangles.shape[0]
    n = max(1, -(-f // fc))
    pad = n * fc - f
    tri = jnp.pad(jnp.where(valid[:, None, None], triangles, 0), ((0, pad), (0, 0), (0, 0)))
    valid = jnp.pad(valid, (0, pad))
    v = tri.reshape(n, fc * 3, 3)
    m = jnp.repeat(valid, 3).reshape(n, fc * 3, 1)
    big = jnp.asarray(jnp.finfo(tri.dtype).max, tri.dtype)
    lo, hi = jnp.min(jnp.where(m, v, big), axis=1), jnp.max(jnp.where(m, v, -big), axis=1)
    return tri, valid, lo, hi


def _split_faces(arrays: dict[str, jax.Array], fc: int) -> dict[str, jax.Array]:
    """(n fc, ...) -> (n, fc, ...)."""
    return {k: v.reshape((v.shape[0] // fc, fc) + v.shape[1:]) for k, v in arrays.items()}


def _blocks(x: jax.Array, pc: int) -> jax.Array:
    """(P, ...) -> (ceil(P / pc), pc, ...), padded by repeating the last row
    (so padding never enlarges a block's bounding box)."""
    p = x.shape[0]
    n = -(-p // pc)
    x = jnp.pad(x, ((0, n * pc - p),) + ((0, 0),) * (x.ndim - 1), mode="edge")
    return x.reshape((n, pc) + x.shape[1:])


def _map_blocks(fn, args: tuple, p: int, pc: int):
    """Apply fn to blocks of pc rows of every arg (lax.map) and stitch the rows back."""
    if p <= pc:
        return fn(*args)
    out = lax.map(lambda a: fn(*a), tuple(_blocks(a, pc) for a in args))
    return jax.tree_util.tree_map(lambda o: o.reshape((-1,) + o.shape[2:])[:p], out)


def _valid_bounds(tri: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(3,) lo, hi of the valid faces' vertices (lo > hi when there are none)."""
    v = tri.reshape(-1, 3)
    m = jnp.repeat(valid, 3)[:, None]
    big = jnp.asarray(jnp.finfo(tri.dtype).max, tri.dtype)
    return jnp.min(jnp.where(m, v, big), axis=0), jnp.max(jnp.where(m, v, -big), axis=0)


def _col(f: dict[str, jax.Array]) -> dict[str, jax.Array]:
    return {k: v[:, None] for k, v in f.items()}


def _chunk(chunks: dict[str, jax.Array], k: jax.Array) -> dict[str, jax.Array]:
    return {key: lax.dynamic_index_in_dim(v, k, 0, keepdims=False) for key, v in chunks.items()}


def _resolve(pair_fn, chunks: dict[str, jax.Array], arg: jax.Array, q: tuple[jax.Array, ...], fc: int):
    """Face index (Q,) of the minimum of pair_fn within each query's chunk
    ``arg`` (-1 where arg is -1): one argmin over fc faces a query."""
    safe = jnp.maximum(arg, 0)
    g = {k: jnp.take(v, safe, axis=0).T for k, v in chunks.items()}  # (fc, Q)
    vals = pair_fn(*(x[None, :] for x in q), g)
    j = jnp.argmin(vals, axis=0).astype(jnp.int32)
    return jnp.where(arg >= 0, safe * fc + j, -1)


def _finite_points(points: jax.Array) -> tuple[jax.Array, jax.Array]:
    ok = jnp.all(jnp.isfinite(points), axis=-1)
    return jnp.where(ok[:, None], points, 0), ok


# ---------------------------------------------------------------------------
# point-triangle distance
# ---------------------------------------------------------------------------


def _dist_faces(tri: jax.Array, valid: jax.Array) -> dict[str, jax.Array]:
    """Per-face constants of the closest-point test (each (F,))."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, cb = b - a, c - a, c - b
    bb, cc, bc = (jnp.sum(u * v, -1) for u, v in ((ab, ab), (ac, ac), (ab, ac)))
    ee = jnp.sum(cb * cb, -1)
    det = bb * cc - bc * bc  # |ab x ac|^2 (Lagrange)
    out = {f"a{k}": a[:, i] for i, k in enumerate("xyz")}
    out.update({f"ab{k}": ab[:, i] for i, k in enumerate("xyz")})
    out.update({f"ac{k}": ac[:, i] for i, k in enumerate("xyz")})
    out.update(bb=bb, cc=cc, bc=bc, ibb=_inv(bb), icc=_inv(cc), iee=_inv(ee), idet=_inv(det),
               pen=jnp.where(valid, 0, jnp.inf).astype(tri.dtype))
    return out


def _pair_closest(px, py, pz, f, vw: bool = True):
    """Squared distance (and the (v, w) of the closest point ``A + v AB + w AC``)
    of points (1, Q) or (Q,) to faces whose constants broadcast to them.

    The minimum over four candidates, each a point of the triangle: the
    projection onto the plane when it falls inside (Gram-matrix barycentrics,
    ``(v, w) = G^-1 (AB.AP, AC.AP)``), and the clamped projections onto the
    three edges. Every dot product a pair needs is ``d1 = AB.AP`` or
    ``d2 = AC.AP`` (``BP.BC = d2 - d1 - AB.AC + |AB|^2``); the reciprocals are
    per-face constants, 0 for a zero-length edge or a zero-area face (whose
    "interior" candidate is then vertex A). Unlike Ericson's region tests
    (products of nearly cancelling dot products, which pick the wrong region
    for slivers in float32), a wrong pick here can only return another point
    of the triangle, so the minimum stays exact.
    """
    apx, apy, apz = px - f["ax"], py - f["ay"], pz - f["az"]
    abx, aby, abz, acx, acy, acz = f["abx"], f["aby"], f["abz"], f["acx"], f["acy"], f["acz"]
    bb, cc, bc = f["bb"], f["cc"], f["bc"]
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz

    def sq(ex, ey, ez):
        return ex * ex + ey * ey + ez * ez

    t_ab = jnp.clip(d1 * f["ibb"], 0, 1)
    s_ab = sq(apx - t_ab * abx, apy - t_ab * aby, apz - t_ab * abz)
    t_ac = jnp.clip(d2 * f["icc"], 0, 1)
    s_ac = sq(apx - t_ac * acx, apy - t_ac * acy, apz - t_ac * acz)
    t_bc = jnp.clip((d2 - d1 + (bb - bc)) * f["iee"], 0, 1)
    u_bc = 1 - t_bc
    s_bc = sq(apx - u_bc * abx - t_bc * acx, apy - u_bc * aby - t_bc * acy, apz - u_bc * abz - t_bc * acz)
    v_in = (cc * d1 - bc * d2) * f["idet"]
    w_in = (bb * d2 - bc * d1) * f["idet"]
    inside = (v_in >= 0) & (w_in >= 0) & (v_in + w_in <= 1)
    s_in = jnp.where(inside, sq(apx - v_in * abx - w_in * acx, apy - v_in * aby - w_in * acy,
                                apz - v_in * abz - w_in * acz), jnp.inf)
    best = jnp.minimum(jnp.minimum(s_ab, s_ac), jnp.minimum(s_bc, s_in))
    if not vw:
        return best, None, None
    v = jnp.where(s_in == best, v_in, jnp.where(s_ab == best, t_ab, jnp.where(s_ac == best, 0, u_bc)))
    w = jnp.where(s_in == best, w_in, jnp.where(s_ab == best, 0, jnp.where(s_ac == best, t_ac, t_bc)))
    return best, v, w


def _sq_only(px, py, pz, f):
    return _pair_closest(px, py, pz, f, vw=False)[0] + f["pen"]


def _min_culled(chunks, lo, hi, q, dtype):
    """Exact minimum over all faces of the squared distance, visiting chunks
    nearest-box first and stopping once the nearest unvisited chunk's box is
    farther than the block's worst current distance. Returns ((Q,) min, (Q,)
    chunk of it or -1)."""
    pts = jnp.stack(q, axis=-1)
    plo, phi = jnp.min(pts, axis=0), jnp.max(pts, axis=0)
    gap = jnp.maximum(jnp.maximum(lo - phi, plo - hi), 0)
    lb = jnp.sum(gap * gap, axis=-1)  # (n,) lower bound of any pair's squared distance
    n = lb.shape[0]
    qr = tuple(x[None, :] for x in q)
    nq = q[0].shape[0]

    def cond(c):
        s, lbs, best, _ = c
        return (s < n) & (jnp.min(lbs) <= jnp.max(best))

    def body(c):
        s, lbs, best, arg = c
        k = jnp.argmin(lbs).astype(jnp.int32)  # nearest unvisited chunk (no sort: a few dozen chunks)
        m = jnp.min(_sq_only(*qr, _col(_chunk(chunks, k))), axis=0)
        better = m < best
        return s + 1, lbs.at[k].set(jnp.inf), jnp.where(better, m, best), jnp.where(better, k, arg)

    init = (jnp.int32(0), lb, jnp.full((nq,), jnp.inf, dtype), jnp.full((nq,), -1, jnp.int32))
    _, _, best, arg = lax.while_loop(cond, body, init)
    return best, arg


def _prepare_distance(points, triangles, face_mask, fc):
    dt = _dtype(points, triangles)
    tri, valid, lo, hi = _faces(triangles.astype(dt), face_mask, fc)
    faces = _dist_faces(tri, valid)
    pts, ok = _finite_points(points.astype(dt))
    return dt, tri, valid, lo, hi, faces, pts, ok


@functools.partial(jax.jit, static_argnames=("fc", "pc"))
def _closest_impl(points, triangles, face_mask, *, fc, pc):
    dt, tri, _, lo, hi, faces, pts, ok = _prepare_distance(points, triangles, face_mask, fc)
    chunks = _split_faces(faces, fc)

    def block(p):
        q = (p[:, 0], p[:, 1], p[:, 2])
        _, arg = _min_culled(chunks, lo, hi, q, dt)
        pos = _resolve(_sq_only, chunks, arg, q, fc)  # the face within the winning chunk
        f = {k: jnp.take(v, jnp.maximum(pos, 0), axis=0) for k, v in faces.items()}
        sq, v, w = _pair_closest(*q, f)
        return sq, v, w, pos

    sq, v, w, pos = _map_blocks(block, (pts,), pts.shape[0], pc)
    hit = ok & (pos >= 0)
    t = jnp.take(tri, jnp.maximum(pos, 0), axis=0)
    bary = jnp.stack([1 - v - w, v, w], axis=-1)
    point = jnp.sum(bary[:, :, None] * t, axis=1)
    return ClosestPoint(
        jnp.where(hit, sq, jnp.inf).astype(dt),
        jnp.where(hit[:, None], point, 0).astype(dt),
        jnp.where(hit, pos, -1).astype(jnp.int32),
        jnp.where(hit[:, None], bary, 0).astype(dt),
    )


def closest_point_on_triangles(
    points: jax.typing.ArrayLike,
    triangles: jax.typing.ArrayLike,
    face_mask: jax.typing.ArrayLike | None = None,
    *,
    face_chunk: int | None = None,
    point_chunk: int | None = None,
) -> ClosestPoint:
    """Exact closest point on a set of triangles for every query point.

    Args:
      points: (P, 3) float, query points, any frame, metres.
      triangles: (F, 3, 3) float, ``triangles[f, i]`` = vertex i of face f,
        same frame (``mesh_triangles(vertices, faces)``). Any soup: no
        connectivity, orientation or closedness is needed.
      face_mask: (F,) bool or None; False faces are ignored.
      face_chunk: static, faces per chunk (None: 64 on CPU, 512 on GPU).
        Changes speed only (and which of exactly tied faces is reported).
      point_chunk: static, points per ``lax.map`` block (None: 4096 on CPU,
        65536 on GPU). Bounds memory; spatially compact blocks cull better.

    Returns:
      ``ClosestPoint(sq_dist (P,), point (P, 3), face (P,) int32,
      barycentric (P, 3))``, dtype of the inputs. Exact ties between faces
      (a shared edge or vertex) report one of them, deterministically. No
      valid face (F = 0, all masked or non-finite) or a non-finite query
      point: sq_dist +inf, face -1, point and barycentric 0. P = 0 gives
      empty arrays.

    Jitted internally (compiles once per shape and chunk sizes); jit- and
    vmap-compatible (under vmap the culling loop runs until every batch
    member is done). Forward-mode derivatives only (the face loop is a
    ``while_loop``); use ``signed_distance`` for gradients. Wrong shapes
    raise ValueError, non-float arrays or a non-bool mask TypeError.
    """
    where = "closest_point_on_triangles"
    points, triangles, face_mask = _as(points), _as(triangles), _as(face_mask)
    p = _check_queries("points", points, where)
    nf = _check_triangles(triangles, face_mask, where)
    face_mask = _full_mask(face_mask, nf)
    _check_chunk("face_chunk", face_chunk, where)
    _check_chunk("point_chunk", point_chunk, where)
    fc, pc = _chunks(face_chunk, point_chunk, nf)
    if p == 0:
        dt = _dtype(points, triangles)
        return ClosestPoint(jnp.zeros((0,), dt), jnp.zeros((0, 3), dt), jnp.zeros((0,), jnp.int32),
                            jnp.zeros((0, 3), dt))
    return _closest_impl(points, triangles, face_mask, fc=fc, pc=pc)


# ---------------------------------------------------------------------------
# winding number
# ---------------------------------------------------------------------------


# Minimax odd polynomial for atan on [0, 1] (max error 1e-6 rad in float32).
_ATAN_COEFFS = (-0.0040540580, 0.0218612288, -0.0559098861, 0.0964200441, -0.1390853351, 0.1994653599,
                -0.3332985605)


def _atan2(y: jax.Array, x: jax.Array) -> jax.Array:
    """atan2 to 1e-6 rad from a polynomial (vectorises on XLA:CPU, unlike lax.atan2).
    atan2(0, 0) = 0, atan2(0, -x) = pi."""
    ax, ay = jnp.abs(x), jnp.abs(y)
    mx, mn = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    a = mn / jnp.where(mx > 0, mx, 1)
    s = a * a
    r = _ATAN_COEFFS[0]
    for c in _ATAN_COEFFS[1:]:
        r = r * s + c
    r = r * s * a + a
    r = jnp.where(ay > ax, math.pi / 2 - r, r)
    r = jnp.where(x < 0, math.pi - r, r)
    return jnp.where(y < 0, -r, r)


def _pair_angle(px, py, pz, f):
    """Half the signed solid angle of each face seen from each point (Van Oosterom-Strackee)."""
    xx, xy, xz = f["ax"] - px, f["ay"] - py, f["az"] - pz
    yx, yy, yz = xx + f["abx"], xy + f["aby"], xz + f["abz"]
    zx, zy, zz = xx + f["acx"], xy + f["acy"], xz + f["acz"]
    lx = jnp.sqrt(xx * xx + xy * xy + xz * xz)
    ly = jnp.sqrt(yx * yx + yy * yy + yz * yz)
    lz = jnp.sqrt(zx * zx + zy * zy + zz * zz)
    num = xx * (yy * zz - yz * zy) + xy * (yz * zx - yx * zz) + xz * (yx * zy - yy * zx)
    den = (lx * ly * lz + (xx * yx + xy * yy + xz * yz) * lz + (xx * zx + xy * zy + xz * zz) * ly
           + (yx * zx + yy * zy + yz * zz) * lx)
    return _atan2(num, den)


def _wind_chunks(tri, fc):
    a, ab, ac = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    f = {f"a{k}": a[:, i] for i, k in enumerate("xyz")}
    f.update({f"ab{k}": ab[:, i] for i, k in enumerate("xyz")})
    f.update({f"ac{k}": ac[:, i] for i, k in enumerate("xyz")})
    return _split_faces(f, fc)


def _half_angle_sum(chunks, q, dtype):
    """(Q,) sum over all faces of half their solid angles (= 2 pi winding number)."""
    qr = tuple(x[None, :] for x in q)

    def step(acc, xs):
        return acc + jnp.sum(_pair_angle(*qr, _col(xs)), axis=0), None

    out, _ = lax.scan(step, jnp.zeros((q[0].shape[0],), dtype), chunks)
    return out


@functools.partial(jax.jit, static_argnames=("fc", "pc"))
def _winding_impl(points, triangles, face_mask, *, fc, pc):
    dt = _dtype(points, triangles)
    tri = _faces(triangles.astype(dt), face_mask, fc)[0]  # invalid faces zeroed: zero area, angle 0
    chunks = _wind_chunks(tri, fc)
    pts, ok = _finite_points(points.astype(dt))
    half = _map_blocks(lambda p: _half_angle_sum(chunks, (p[:, 0], p[:, 1], p[:, 2]), dt),
                       (pts,), pts.shape[0], pc)
    return jnp.where(ok, half * (1 / (2 * math.pi)), 0).astype(dt)


def winding_number(
    points: jax.typing.ArrayLike,
    triangles: jax.typing.ArrayLike,
    face_mask: jax.typing.ArrayLike | None = None,
    *,
    face_chunk: int | None = None,
    point_chunk: int | None = None,
) -> jax.Array:
    """Generalised winding number of a triangle mesh at each query point.

    Args:
      points: (P, 3) float, any frame, metres.
      triangles: (F, 3, 3) float, same frame; orientation matters (outward =
        counter-clockwise seen from outside gives +1 inside).
      face_mask: (F,) bool or None; False faces are left out of the sum.
      face_chunk, point_chunk: static chunk sizes (see
        ``closest_point_on_triangles``).

    Returns:
      (P,) float: sum of the faces' signed solid angles / (4 pi). For a closed
      outward mesh: 1 inside, 0 outside (nested shells add up), within ~1e-5
      for F of a few thousand in float32; ``> 0.5`` is the inside test. On
      the surface the value is meaningless. Non-finite points: 0. No valid
      face: 0.

    Jitted internally; jit- and vmap-compatible. Errors as
    ``closest_point_on_triangles``.
    """
    where = "winding_number"
    points, triangles, face_mask = _as(points), _as(triangles), _as(face_mask)
    p = _check_queries("points", points, where)
    nf = _check_triangles(triangles, face_mask, where)
    face_mask = _full_mask(face_mask, nf)
    _check_chunk("face_chunk", face_chunk, where)
    _check_chunk("point_chunk", point_chunk, where)
    fc, pc = _chunks(face_chunk, point_chunk, nf)
    if p == 0:
        return jnp.zeros((0,), _dtype(points, triangles))
    return _winding_impl(points, triangles, face_mask, fc=fc, pc=pc)


# ---------------------------------------------------------------------------
# signed distance
# ---------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("fc", "pc"))
def _signed_impl(points, triangles, face_mask, *, fc, pc):
    dt, tri, valid, lo, hi, faces, pts, ok = _prepare_distance(points, triangles, face_mask, fc)
    dchunks = _split_faces(faces, fc)
    wchunks = _wind_chunks(tri, fc)
    blo, bhi = _valid_bounds(tri, valid)
    eps = 1e-6 * jnp.max(jnp.maximum(bhi - blo, 0)) + jnp.asarray(jnp.finfo(dt).tiny, dt)
    blo, bhi = blo - eps, bhi + eps  # conservative box: no rounding can push an inside point out

    def block(p):
        q = (p[:, 0], p[:, 1], p[:, 2])
        sq, _ = _min_culled(dchunks, lo, hi, q, dt)
        in_box = jnp.all((p >= blo) & (p <= bhi), axis=-1)
        half = lax.cond(jnp.any(in_box), lambda: _half_angle_sum(wchunks, q, dt),
                        lambda: jnp.zeros((p.shape[0],), dt))
        inside = in_box & (half > math.pi)  # winding number > 0.5
        d = jnp.sqrt(sq)
        return jnp.where(inside, -d, d)

    out = _map_blocks(block, (pts,), pts.shape[0], pc)
    return jnp.where(ok, out, jnp.inf).astype(dt)


def signed_distance(
    points: jax.typing.ArrayLike,
    triangles: jax.typing.ArrayLike,
    face_mask: jax.typing.ArrayLike | None = None,
    *,
    face_chunk: int | None = None,
    point_chunk: int | None = None,
) -> jax.Array:
    """Signed distance to a closed triangle mesh: negative inside.

    Args:
      points: (P, 3) float, any frame, metres.
      triangles: (F, 3, 3) float, same frame, a closed outward-wound mesh
        (e.g. ``ObjectMesh`` faces); for an open mesh the sign is that of
        the winding number test (> 0.5 inside) inside the faces' bounding
        box and + outside it.
      face_mask: (F,) bool or None; False faces are ignored.
      face_chunk, point_chunk: static chunk sizes (see
        ``closest_point_on_triangles``).

    Returns:
      (P,) float, metres: ``+-sqrt(sq_dist)`` of
      ``closest_point_on_triangles``, minus where the winding number is
      above 0.5. No valid face or a non-finite point: +inf. Points exactly
      on the surface: 0 (either sign of zero).

    Differentiable (custom JVP, forward and reverse mode) with respect to
    ``points`` and ``triangles``: the exact derivative of the distance to
    the closest point, ``sign * n`` for the points (n the unit vector from
    the closest point), 0 on the surface. Jitted internally; jit- and
    vmap-compatible. Errors as ``closest_point_on_triangles``.
    """
    where = "signed_distance"
    points, triangles, face_mask = _as(points), _as(triangles), _as(face_mask)
    p = _check_queries("points", points, where)
    nf = _check_triangles(triangles, face_mask, where)
    face_mask = _full_mask(face_mask, nf)
    _check_chunk("face_chunk", face_chunk, where)
    _check_chunk("point_chunk", point_chunk, where)
    fc, pc = _chunks(face_chunk, point_chunk, nf)
    if p == 0:
        return jnp.zeros((0,), _dtype(points, triangles))
    return _signed(points, triangles, face_mask, fc, pc)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3, 4))
def _signed(points, triangles, face_mask, fc, pc):
    return _signed_impl(points, triangles, face_mask, fc=fc, pc=pc)


@_signed.defjvp
def _signed_jvp(fc, pc, primals, tangents):
    """Envelope theorem: with q = u A + v B + w C the closest point of face f
    and n = (p - q) / |p - q|, d(sd) = sign * n . (dp - u dA - v dB - w dC)
    (0 where p is on the surface or has no face)."""
    points, triangles, face_mask = primals
    dp, dtri = tangents[0], tangents[1]
    sd = _signed_impl(points, triangles, face_mask, fc=fc, pc=pc)
    cp = _closest_impl(points, triangles, face_mask, fc=fc, pc=pc)
    dt = sd.dtype
    p = jnp.where(jnp.isfinite(points), points, 0).astype(dt)
    r = p - cp.point
    d = jnp.sqrt(jnp.sum(r * r, axis=-1))
    good = jnp.isfinite(sd) & (d > 0)
    n = r / jnp.where(good, d, 1)[:, None] * jnp.where(good & (sd < 0), -1, 1).astype(dt)[:, None]
    n = jnp.where(good[:, None], n, 0)
    dq = jnp.einsum("pi,pij->pj", cp.barycentric, jnp.take(dtri.astype(dt), jnp.maximum(cp.face, 0), axis=0))
    return sd, jnp.sum(n * (dp.astype(dt) - dq), axis=-1)


# ---------------------------------------------------------------------------
# rays
# ---------------------------------------------------------------------------


def _lex_greater(p: jax.Array, q: jax.Array) -> jax.Array:
    """(F,) p > q lexicographically in (x, y, z)."""
    gt_z = p[:, 2] > q[:, 2]
    gt_yz = (p[:, 1] > q[:, 1]) | ((p[:, 1] == q[:, 1]) & gt_z)
    return (p[:, 0] > q[:, 0]) | ((p[:, 0] == q[:, 0]) & gt_yz)


def _ray_faces(tri):
    """Per-face constants of the ray test: for each edge (opposite A, B, C) its
    endpoints (P, Q) in canonical (lexicographic) order, so that two faces
    sharing an edge store the same pair, as ``Q x P`` and ``Q - P``, with the
    sign ``s`` that restores the face's orientation; the normal
    ``n = (B - A) x (C - A)`` and ``n . A``."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    f = {}
    for e, (p, q) in enumerate(((b, c), (c, a), (a, b))):
        swap = _lex_greater(p, q)
        p_, q_ = jnp.where(swap[:, None], q, p), jnp.where(swap[:, None], p, q)
        qxp, qmp = jnp.cross(q_, p_), q_ - p_
        f.update({f"c{e}{k}": qxp[:, i] for i, k in enumerate("xyz")})
        f.update({f"e{e}{k}": qmp[:, i] for i, k in enumerate("xyz")})
        f[f"s{e}"] = jnp.where(swap, -1, 1).astype(tri.dtype)
    n = jnp.cross(b - a, c - a)
    f.update({f"n{k}": n[:, i] for i, k in enumerate("xyz")})
    f["na"] = jnp.sum(n * a, axis=-1)
    return f


def _pair_ray(ox, oy, oz, dx, dy, dz, mx, my, mz, t_min, t_max, f):
    """Hit parameter t (inf for a miss) of each (face, ray) pair, watertight.

    The ray o + t d crosses the triangle when the edge functions
    ``d . ((Q - o) x (P - o))`` of its edges P -> Q (B->C, C->A, A->B) share a
    sign (either sign: two-sided); expanded, an edge function is
    ``d . (Q x P) + (Q - P) . m`` with ``m = d x o`` per ray and the rest per
    face, two dot products. t comes from the plane: ``(n . A - n . o) / n . d``.
    Two faces sharing an edge traverse it in opposite directions but store the
    same canonical endpoint pair, so they evaluate bit-identical numbers
    (whatever FMA contraction the compiler applies) and flip only the sign:
    their edge functions are exact negatives and a ray through the edge is
    inside at least one of them, never slipping between (Moller-Trumbore's
    barycentrics lose this by ~eps * distance / face size, 4e-6 measured at
    0.3 m from 5 mm faces).
    """

    def edge(e):
        g = (dx * f[f"c{e}x"] + dy * f[f"c{e}y"] + dz * f[f"c{e}z"]) + (
            mx * f[f"e{e}x"] + my * f[f"e{e}y"] + mz * f[f"e{e}z"])
        return g * f[f"s{e}"]

    u, v, w = edge(0), edge(1), edge(2)
    inside = ((u >= 0) & (v >= 0) & (w >= 0)) | ((u <= 0) & (v <= 0) & (w <= 0))
    nd = dx * f["nx"] + dy * f["ny"] + dz * f["nz"]
    ok = nd != 0
    t = (f["na"] - (ox * f["nx"] + oy * f["ny"] + oz * f["nz"])) / jnp.where(ok, nd, 1)
    hit = inside & ok & (t > t_min) & (t <= t_max)
    return jnp.where(hit, t, jnp.inf)


def _slab(o, d, lo, hi):
    """Entry and exit t of rays o + t d (Q, 3) through boxes [lo, hi] (n, 3):
    (n, Q) each; empty (tnear > tfar) for a miss. Conservative, NaN-free."""
    par = jnp.abs(d) <= jnp.finfo(d.dtype).tiny  # no inf * 0 below
    inv = 1 / jnp.where(par, 1, d)
    tn = tf = None
    for k in range(3):
        ok_, ik, pk = o[None, :, k], inv[None, :, k], par[None, :, k]
        t1, t2 = (lo[:, k, None] - ok_) * ik, (hi[:, k, None] - ok_) * ik
        inside = (ok_ >= lo[:, k, None]) & (ok_ <= hi[:, k, None])
        n_k = jnp.where(pk, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
        f_k = jnp.where(pk, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
        tn = n_k if tn is None else jnp.maximum(tn, n_k)
        tf = f_k if tf is None else jnp.minimum(tf, f_k)
    return tn, tf


class RayMesh(NamedTuple):
    """A triangle mesh prepared once for ray casting (``prepare_ray_mesh``): a pytree.

    The faces cut into n chunks of fc consecutive faces (invalid faces zeroed
    and masked, zero padding to whole chunks), in the mesh's own frame and
    units (metres), one float dtype throughout.

    Attributes:
      chunks: dict of (n, fc) float arrays, the per-face constants of the
        watertight test (canonical edge pairs ``c{e}xyz = Q x P``,
        ``e{e}xyz = Q - P``, signs ``s{e}``, normal ``nxyz`` and ``na = n . A``).
      lo, hi: (n, 3) float, each chunk's bounding box of its valid faces,
        widened by ``1e-4`` of the mesh's extent (empty chunks: lo > hi).
      blo, bhi: (1, 3) float, the same widened box of all valid faces.

    A stack of K meshes with the same chunk layout has a leading K axis on
    every leaf (``stack_ray_meshes``). Pass it to ``ray_mesh_intersect_prepared``
    / ``ray_mesh_intersect_batched`` instead of re-deriving all of this per call.
    """

    chunks: dict
    lo: jax.Array
    hi: jax.Array
    blo: jax.Array
    bhi: jax.Array


def _ray_prepare(triangles, face_mask, fc, dt) -> RayMesh:
    tri, valid, lo, hi = _faces(triangles.astype(dt), face_mask, fc)  # invalid: zero normal, no hit
    blo, bhi = _valid_bounds(tri, valid)
    eps = 1e-4 * jnp.max(jnp.maximum(bhi - blo, 0)) + jnp.asarray(jnp.finfo(dt).tiny, dt)
    lo, hi = lo - eps, hi + eps  # conservative chunk boxes, far beyond rounding (empty ones stay empty)
    blo, bhi = (blo - eps)[None], (bhi + eps)[None]
    return RayMesh(_split_faces(_ray_faces(tri), fc), lo, hi, blo, bhi)


def _ray_query(ob, db):
    """Per-ray terms of the pair test: (ox, oy, oz, dx, dy, dz, mx, my, mz), m = d x o."""
    m = jnp.cross(db, ob)
    return (ob[:, 0], ob[:, 1], ob[:, 2], db[:, 0], db[:, 1], db[:, 2], m[:, 0], m[:, 1], m[:, 2])


def _chunk_entries(mesh: RayMesh, ob, db, t_min, t_max):
    """Slab entries of a block of rays into one mesh's chunk boxes: ``tn`` (n, Q),
    +inf where the chunk's box cannot hold a hit of that ray in range, and
    ``first`` (n,), its minimum over the block (the chunks' visiting key)."""
    tn, tf = _slab(ob, db, mesh.lo, mesh.hi)  # (n, Q)
    tn = jnp.maximum(tn, t_min)
    box = (tn <= tf) & (tn <= t_max)  # the ray may hit a face of the chunk
    tn = jnp.where(box, tn, jnp.inf)
    return tn, jnp.min(tn, axis=1)  # (n,) earliest entry over the block


def _mesh_any_hit(mesh: RayMesh, ob, db, t_min, t_max):
    """() bool: some ray of the block meets the whole mesh's box in range."""
    gn, gf = _slab(ob, db, mesh.blo, mesh.bhi)  # (1, Q)
    gn = jnp.maximum(gn, t_min)
    return jnp.any((gn <= gf) & (gn <= t_max))


def _ray_entries(mesh: RayMesh, ob, db, t_min, t_max):
    tn, first = _chunk_entries(mesh, ob, db, t_min, t_max)
    return tn, first, _mesh_any_hit(mesh, ob, db, t_min, t_max)


def _ray_cast(mesh: RayMesh, o, d, t_min, t_max, pc):
    """Nearest hits (t (R,), face (R,)) of clean rays o, d (R, 3) on a prepared mesh, in blocks of pc."""
    chunks = mesh.chunks
    fc = next(iter(chunks.values())).shape[1]
    dt = o.dtype

    def pair(ox, oy, oz, dx, dy, dz, mx, my, mz, f):
        return _pair_ray(ox, oy, oz, dx, dy, dz, mx, my, mz, t_min, t_max, f)

    def chunks_loop(ob, db):
        q = _ray_query(ob, db)
        qr = tuple(x[None, :] for x in q)
        tn, first = _chunk_entries(mesh, ob, db, t_min, t_max)

        def body(c):
            firsts, best, arg = c
            k = jnp.argmin(firsts).astype(jnp.int32)  # next chunk by entry distance
            need = jnp.any(lax.dynamic_index_in_dim(tn, k, 0, keepdims=False) <= best)

            def run():
                mk = jnp.min(pair(*qr, _col(_chunk(chunks, k))), axis=0)
                better = mk < best
                return jnp.where(better, mk, best), jnp.where(better, k, arg)

            best, arg = lax.cond(need, run, lambda: (best, arg))
            return firsts.at[k].set(jnp.inf), best, arg

        init = (first, jnp.full((ob.shape[0],), jnp.inf, dt), jnp.full((ob.shape[0],), -1, jnp.int32))
        _, best, arg = lax.while_loop(lambda c: jnp.min(c[0]) < jnp.inf, body, init)
        return best, _resolve(pair, chunks, arg, q, fc)

    def block(ob, db):
        any_hit = _mesh_any_hit(mesh, ob, db, t_min, t_max)  # the whole mesh's box first
        miss = (jnp.full((ob.shape[0],), jnp.inf, dt), jnp.full((ob.shape[0],), -1, jnp.int32))
        return lax.cond(any_hit, chunks_loop, lambda *_: miss, ob, db)

    return _map_blocks(block, (o, d), o.shape[0], pc)


def _clean_rays(origins, directions, dt):
    origins, directions = origins.astype(dt), directions.astype(dt)
    ok = jnp.all(jnp.isfinite(origins), -1) & jnp.all(jnp.isfinite(directions), -1)
    o = jnp.where(ok[..., None], origins, 0)
    d = jnp.where(ok[..., None], directions, 0)  # zero direction: no hit
    return o, d, ok


def _ray_result(t, pos, ok, dt):
    hit = ok & (pos >= 0) & (t < jnp.inf)
    return RayHit(jnp.where(hit, t, jnp.inf).astype(dt), jnp.where(hit, pos, -1).astype(jnp.int32), hit)


@functools.partial(jax.jit, static_argnames=("fc", "pc"))
def _ray_impl(origins, directions, triangles, face_mask, t_min, t_max, *, fc, pc):
    dt = _dtype(origins, directions, triangles)
    mesh = _ray_prepare(triangles, face_mask, fc, dt)
    o, d, ok = _clean_rays(origins, directions, dt)
    t_min, t_max = jnp.asarray(t_min, dt), jnp.asarray(t_max, dt)
    t, pos = _ray_cast(mesh, o, d, t_min, t_max, pc)
    return _ray_result(t, pos, ok, dt)


@functools.partial(jax.jit, static_argnames=("pc",))
def _ray_prepared_impl(origins, directions, mesh, t_min, t_max, *, pc):
    dt = mesh.lo.dtype
    o, d, ok = _clean_rays(origins, directions, dt)
    t_min, t_max = jnp.asarray(t_min, dt), jnp.asarray(t_max, dt)
    t, pos = _ray_cast(mesh, o, d, t_min, t_max, pc)
    return _ray_result(t, pos, ok, dt)


def _batched_loop(mesh: RayMesh, o, d, t_min, t_max, active):
    """K meshes, one block of rays each (o, d (K, R, 3)): one culling loop over all
    (mesh, chunk) pairs, each mesh's chunks visited in its own entry order."""
    chunks = mesh.chunks
    kk, n, fc = next(iter(chunks.values())).shape
    r = o.shape[1]
    dt = o.dtype

    def pair(ox, oy, oz, dx, dy, dz, mx, my, mz, f):
        return _pair_ray(ox, oy, oz, dx, dy, dz, mx, my, mz, t_min, t_max, f)

    tn, first, any_hit = jax.vmap(lambda m, ob, db: _ray_entries(m, ob, db, t_min, t_max))(mesh, o, d)
    q = jax.vmap(_ray_query)(o, d)  # 9 x (K, R)
    firsts = jnp.where((any_hit & active)[:, None], first, jnp.inf).reshape(kk * n)

    def body(c):
        firsts, best, arg = c
        i = jnp.argmin(firsts).astype(jnp.int32)
        km, k = i // n, i % n
        bk = lax.dynamic_index_in_dim(best, km, 0, keepdims=False)
        ak = lax.dynamic_index_in_dim(arg, km, 0, keepdims=False)
        tk = lax.dynamic_index_in_dim(lax.dynamic_index_in_dim(tn, km, 0, keepdims=False), k, 0, keepdims=False)
        need = jnp.any(tk <= bk)

        def run():
            qr = tuple(lax.dynamic_index_in_dim(x, km, 0, keepdims=True) for x in q)  # (1, R)
            ck = {key: lax.dynamic_index_in_dim(lax.dynamic_index_in_dim(v, km, 0, keepdims=False), k, 0,
                                                keepdims=False) for key, v in chunks.items()}
            mk = jnp.min(pair(*qr, _col(ck)), axis=0)
            better = mk < bk
            return (lax.dynamic_update_index_in_dim(best, jnp.where(better, mk, bk), km, 0),
                    lax.dynamic_update_index_in_dim(arg, jnp.where(better, k, ak), km, 0))

        best, arg = lax.cond(need, run, lambda: (best, arg))
        return firsts.at[i].set(jnp.inf), best, arg

    init = (firsts, jnp.full((kk, r), jnp.inf, dt), jnp.full((kk, r), -1, jnp.int32))
    _, best, arg = lax.while_loop(lambda c: jnp.min(c[0]) < jnp.inf, body, init)
    pos = jax.vmap(lambda ch, a, qq: _resolve(pair, ch, a, qq, fc))(chunks, arg, q)
    return best, pos


def _batched_dense(mesh: RayMesh, o, d, t_min, t_max, active):
    """As ``_batched_loop`` without a loop: every face of every chunk that the loop
    would visit, then the loop's tie rule (the first chunk in entry order, then
    the lowest face in it). For devices where a loop step costs more than a chunk."""
    chunks = mesh.chunks
    fc = next(iter(chunks.values())).shape[2]

    def pair(ox, oy, oz, dx, dy, dz, mx, my, mz, f):
        return _pair_ray(ox, oy, oz, dx, dy, dz, mx, my, mz, t_min, t_max, f)

    def one(m, ob, db, act):
        tn, first, any_hit = _ray_entries(m, ob, db, t_min, t_max)
        any_hit = any_hit & act
        q = _ray_query(ob, db)
        qr = tuple(x[None, None, :] for x in q)  # (1, 1, R)
        cm = jnp.min(pair(*qr, {k: v[:, :, None] for k, v in m.chunks.items()}), axis=1)  # (n, R)
        visited = any_hit & (first < jnp.inf)  # (n,): the chunks the loop visits
        cm = jnp.where(visited[:, None], cm, jnp.inf)
        best = jnp.min(cm, axis=0)  # (R,)
        tied = (cm == best[None, :]) & (best < jnp.inf)[None, :]
        key = jnp.where(tied, first[:, None], jnp.inf)
        kmin = jnp.min(key, axis=0)
        win = tied & (first[:, None] == kmin[None, :])
        arg = jnp.where(best < jnp.inf, jnp.argmax(win, axis=0).astype(jnp.int32), -1)
        return best, _resolve(pair, m.chunks, arg, q, fc)

    return jax.vmap(one)(mesh, o, d, active)


@functools.partial(jax.jit, static_argnames=("method",))
def _ray_batched_impl(origins, directions, mesh, active, t_min, t_max, *, method):
    dt = mesh.lo.dtype
    o, d, ok = _clean_rays(origins, directions, dt)
    t_min, t_max = jnp.asarray(t_min, dt), jnp.asarray(t_max, dt)
    t, pos = (_batched_loop if method == "loop" else _batched_dense)(mesh, o, d, t_min, t_max, active)
    return _ray_result(t, pos, ok & active[:, None], dt)


@functools.partial(jax.jit, static_argnames=("fc",))
def _prepare_impl(triangles, face_mask, *, fc):
    prep = functools.partial(_ray_prepare, fc=fc, dt=triangles.dtype)
    return prep(triangles, face_mask) if triangles.ndim == 3 else jax.vmap(prep)(triangles, face_mask)


def prepare_ray_mesh(
    triangles: jax.typing.ArrayLike,
    face_mask: jax.typing.ArrayLike | None = None,
    *,
    face_chunk: int | None = None,
) -> RayMesh:
    """Prepare a mesh once for many ray casts (``ray_mesh_intersect_prepared``).

    Does the per-mesh half of ``ray_mesh_intersect`` (clean and chunk the
    faces, the chunk and mesh boxes, the watertight test's per-face
    constants, O(F) work on every call there) and returns it as a
    ``RayMesh`` pytree that stays where it was computed (the default device).

    Args:
      triangles: (F, 3, 3) float, any frame, metres; the casts run in this
        dtype. Or (K, F, 3, 3): K meshes at once (one compilation), each
        prepared alone and stacked as ``stack_ray_meshes`` does (pad
        smaller meshes with masked faces to a whole number of chunks each:
        trailing all-masked chunks are empty and never visited).
      face_mask: (F,) (or (K, F)) bool or None; False faces are ignored.
      face_chunk: static, faces per chunk (None: 32 on CPU, 256 on GPU), as
        ``ray_mesh_intersect``'s.

    Returns:
      ``RayMesh`` with ``ceil(F / fc)`` chunks (at least 1; a leading K axis
      for stacked input). Casting rays on it gives bit-identical
      ``RayHit``s to ``ray_mesh_intersect`` with the same triangles, mask
      and face_chunk (rays in the same dtype). Errors as
      ``ray_mesh_intersect``.
    """
    where = "prepare_ray_mesh"
    triangles, face_mask = _as(triangles), _as(face_mask)
    if np.ndim(triangles) == 4:
        k = np.shape(triangles)[0]
        nf = _check_triangles(np.empty(np.shape(triangles)[1:], np.float32), None, where)
        _checks.check_float("triangles", triangles, where)
        if face_mask is None:
            face_mask = np.ones((k, nf), bool)
        elif tuple(np.shape(face_mask)) != (k, nf) or face_mask.dtype != np.bool_:
            raise ValueError(f"face_mask in {where}: expected a ({k}, {nf}) bool array for (K, F, 3, 3) triangles, "
                             f"got {face_mask.dtype} {_checks.shape_str(np.shape(face_mask))}")
    else:
        nf = _check_triangles(triangles, face_mask, where)
        face_mask = _full_mask(face_mask, nf)
    _check_chunk("face_chunk", face_chunk, where)
    fc, _ = _chunks(face_chunk, None, nf, rays=True)
    return _prepare_impl(jnp.asarray(triangles), jnp.asarray(face_mask), fc=fc)


def stack_ray_meshes(meshes: list[RayMesh]) -> RayMesh:
    """Stack K prepared meshes of one face chunk size (and dtype) into one
    ``RayMesh`` with a leading K axis, for ``ray_mesh_intersect_batched``.
    Meshes with fewer chunks are padded with empty chunks (never visited).
    ValueError for an empty list or different chunk sizes / dtypes."""
    if not meshes:
        raise ValueError("stack_ray_meshes: expected at least one RayMesh, got none")
    fcs = {next(iter(m.chunks.values())).shape[1] for m in meshes}
    dts = {m.lo.dtype for m in meshes}
    if len(fcs) != 1 or len(dts) != 1:
        raise ValueError(f"stack_ray_meshes: expected one face chunk size and dtype, got {sorted(fcs)} / {dts}")
    n = max(m.lo.shape[0] for m in meshes)
    dt = next(iter(dts))
    big = jnp.finfo(dt).max

    fill = {k: v[0] for k, v in _ray_faces(jnp.zeros((1, 3, 3), dt)).items()}  # what a masked face holds

    def pad(m: RayMesh) -> RayMesh:
        e = n - m.lo.shape[0]
        if e == 0:
            return m
        return RayMesh({k: jnp.pad(v, ((0, e), (0, 0)), constant_values=fill[k]) for k, v in m.chunks.items()},
                       jnp.pad(m.lo, ((0, e), (0, 0)), constant_values=big),
                       jnp.pad(m.hi, ((0, e), (0, 0)), constant_values=-big), m.blo, m.bhi)

    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[pad(m) for m in meshes])


def _check_prepared(mesh: Any, lead: tuple, where: str) -> None:
    if not isinstance(mesh, RayMesh):
        raise TypeError(f"mesh in {where}: expected a RayMesh (prepare_ray_mesh), got {type(mesh).__name__}")
    if tuple(mesh.lo.shape[:len(lead)]) != lead or mesh.lo.ndim != len(lead) + 2:
        raise ValueError(f"mesh in {where}: expected chunk boxes of shape {lead + ('n', 3)}, got "
                         f"{_checks.shape_str(mesh.lo.shape)}")


def _check_dtype(origins, directions, mesh, where):
    dt = _dtype(origins, directions, mesh.lo)
    if dt != mesh.lo.dtype:
        raise TypeError(f"origins / directions in {where}: rays of dtype {dt} on a mesh prepared in "
                        f"{mesh.lo.dtype}; prepare the mesh in {dt}")


def ray_mesh_intersect_prepared(
    origins: jax.typing.ArrayLike,
    directions: jax.typing.ArrayLike,
    mesh: RayMesh,
    *,
    t_min: float | jax.typing.ArrayLike = 0.0,
    t_max: float | jax.typing.ArrayLike = math.inf,
    ray_chunk: int | None = None,
) -> RayHit:
    """``ray_mesh_intersect`` on a mesh from ``prepare_ray_mesh`` (no per-call mesh work).

    Args:
      origins, directions: (R, 3) float rays in the mesh's frame (see
        ``ray_mesh_intersect``); their dtype must not promote beyond the mesh's.
      mesh: a single (unstacked) ``RayMesh``.
      t_min, t_max, ray_chunk: as ``ray_mesh_intersect``.

    Returns ``RayHit(t (R,), face (R,) int32, hit (R,))``, bit-identical to
    ``ray_mesh_intersect(origins, directions, triangles, face_mask,
    face_chunk=fc)`` for the prepared triangles. Jitted; jit/vmap-compatible.
    """
    where = "ray_mesh_intersect_prepared"
    origins, directions = _as(origins), _as(directions)
    r = _check_queries("origins", origins, where)
    _check_queries("directions", directions, where)
    if np.shape(directions)[0] != r:
        raise ValueError(f"directions in {where}: expected shape ({r}, 3) like origins, got "
                         f"{_checks.shape_str(np.shape(directions))}")
    _check_prepared(mesh, (), where)
    _check_dtype(origins, directions, mesh, where)
    _check_chunk("ray_chunk", ray_chunk, where)
    _, pc = _chunks(None, ray_chunk, 1, rays=True)
    dt = mesh.lo.dtype
    if r == 0:
        return RayHit(jnp.zeros((0,), dt), jnp.zeros((0,), jnp.int32), jnp.zeros((0,), bool))
    return _ray_prepared_impl(origins, directions, mesh, t_min, t_max, pc=pc)


def ray_mesh_intersect_batched(
    origins: jax.typing.ArrayLike,
    directions: jax.typing.ArrayLike,
    meshes: RayMesh,
    active: jax.typing.ArrayLike | None = None,
    *,
    t_min: float | jax.typing.ArrayLike = 0.0,
    t_max: float | jax.typing.ArrayLike = math.inf,
    method: str | None = None,
) -> RayHit:
    """Rays against K prepared meshes in one call: mesh k gets its own R rays.

    Args:
      origins, directions: (K, R, 3) float; row k in mesh k's frame, metres
        (as ``ray_mesh_intersect``). Each mesh's R rays are one block (cull
        best when they form a compact bundle, e.g. the jaws of a few grasps).
      meshes: a ``stack_ray_meshes`` stack of K ``RayMesh``.
      active: (K,) bool or None (all): an inactive mesh's rays hit nothing and
        cost no loop steps (padding slots of a fixed K capacity).
      t_min, t_max: scalars, as ``ray_mesh_intersect``.
      method: "loop" (one culling loop over all K meshes' chunks, each
        mesh's in its own entry order: the work of K separate casts in one
        call), "dense" (every face of every chunk the loop would visit, no
        loop: for devices where a loop step costs more than a chunk), or
        None: "loop" on CPU, "dense" elsewhere.

    Returns:
      ``RayHit`` of (K, R) arrays, either method bit-identical to
      ``ray_mesh_intersect_prepared(origins[k], directions[k], meshes[k],
      ray_chunk >= R)`` for each k (same t, same face: the tie rule, first
      chunk in entry order then the lowest face index, is reproduced).
      Jitted (``method`` static).
    """
    where = "ray_mesh_intersect_batched"
    origins, directions = _as(origins), _as(directions)
    os_, ds_ = tuple(np.shape(origins)), tuple(np.shape(directions))
    if len(os_) != 3 or os_[2] != 3 or ds_ != os_:
        raise ValueError(f"origins / directions in {where}: expected two (K, R, 3) arrays, got "
                         f"{_checks.shape_str(os_)} and {_checks.shape_str(ds_)}")
    _checks.check_float("origins", origins, where)
    _checks.check_float("directions", directions, where)
    _check_prepared(meshes, (os_[0],), where)
    _check_dtype(origins, directions, meshes, where)
    if method is None:
        method = "loop" if jax.default_backend() == "cpu" else "dense"
    if method not in ("loop", "dense"):
        raise ValueError(f"method in {where}: expected 'loop', 'dense' or None, got {method!r}")
    active = np.ones((os_[0],), bool) if active is None else _checks.check_mask(active, os_[0], "active", where)
    dt = meshes.lo.dtype
    if os_[1] == 0:
        return RayHit(jnp.zeros(os_[:2], dt), jnp.zeros(os_[:2], jnp.int32), jnp.zeros(os_[:2], bool))
    return _ray_batched_impl(origins, directions, meshes, active, t_min, t_max, method=method)


def ray_mesh_intersect(
    origins: jax.typing.ArrayLike,
    directions: jax.typing.ArrayLike,
    triangles: jax.typing.ArrayLike,
    face_mask: jax.typing.ArrayLike | None = None,
    *,
    t_min: float | jax.typing.ArrayLike = 0.0,
    t_max: float | jax.typing.ArrayLike = math.inf,
    face_chunk: int | None = None,
    ray_chunk: int | None = None,
) -> RayHit:
    """Nearest intersection of each ray with a triangle mesh (watertight).

    Args:
      origins: (R, 3) float, ray origins, any frame, metres.
      directions: (R, 3) float, ray directions, same frame; need not be unit
        (t is then in units of their length). A zero direction hits nothing.
      triangles: (F, 3, 3) float, same frame. Both sides of a face are hit.
      face_mask: (F,) bool or None; False faces are ignored.
      t_min, t_max: scalars (traced): only hits with ``t_min < t <= t_max``
        count (e.g. ``t_min = 1e-6`` to leave the surface a ray starts on,
        ``t_max = 1`` for a segment ``origin -> origin + direction``).
      face_chunk: static, faces per chunk (None: 32 on CPU, 256 on GPU).
      ray_chunk: static, rays per ``lax.map`` block (None: 1024 on CPU, 65536
        on GPU). A block whose rays all miss the mesh's bounding box costs
        one box test; coherent blocks (neighbouring pixels) cull best: pass
        camera rays in ``tile_order`` (4x faster than row-major on the CPU).

    Returns:
      ``RayHit(t (R,), face (R,) int32, hit (R,) bool)``: the smallest t in
      range (+inf, -1, False for a miss, a non-finite ray, or no valid face).
      R = 0 gives empty arrays.

    Jitted internally; jit- and vmap-compatible; forward-mode derivatives
    only (``while_loop``). Wrong shapes raise ValueError, non-float arrays
    or a non-bool mask TypeError.
    """
    where = "ray_mesh_intersect"
    origins, directions, triangles, face_mask = _as(origins), _as(directions), _as(triangles), _as(face_mask)
    r = _check_queries("origins", origins, where)
    _check_queries("directions", directions, where)
    if np.shape(directions)[0] != r:
        raise ValueError(
            f"directions in {where}: expected shape ({r}, 3) like origins, got {_checks.shape_str(np.shape(directions))}"
        )
    nf = _check_triangles(triangles, face_mask, where)
    face_mask = _full_mask(face_mask, nf)
    for name, v in (("t_min", t_min), ("t_max", t_max)):
        if np.shape(v) != ():
            raise ValueError(f"{name} in {where}: expected a scalar, got shape {_checks.shape_str(np.shape(v))}")
    _check_chunk("face_chunk", face_chunk, where)
    _check_chunk("ray_chunk", ray_chunk, where)
    fc, pc = _chunks(face_chunk, ray_chunk, nf, rays=True)
    if r == 0:
        dt = _dtype(origins, directions, triangles)
        return RayHit(jnp.zeros((0,), dt), jnp.zeros((0,), jnp.int32), jnp.zeros((0,), bool))
    return _ray_impl(origins, directions, triangles, face_mask, t_min, t_max, fc=fc, pc=pc)


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def tile_order(height: int, width: int, tile: int = 16) -> np.ndarray:
    """Row-major pixel indices reordered tile by tile (host-side numpy, static).

    ``order[i]`` is the row-major index ``v * width + u`` of the i-th pixel
    when the image is walked in ``tile x tile`` squares (tiles row by row,
    pixels row by row inside a tile; partial tiles at the right and bottom
    edges). Rays of consecutive pixels in this order form compact bundles,
    which ``ray_mesh_intersect`` culls per block far better than image rows:
    ``hit = ray_mesh_intersect(o[order], d[order], tri)``, then
    ``t = jnp.empty_like(hit.t).at[order].set(hit.t)`` (or index with
    ``np.argsort(order)``) for row-major results.

    Returns (height * width,) int32, a permutation. Raises ValueError for
    non-positive sizes.
    """
    for name, v in (("height", height), ("width", width), ("tile", tile)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"tile_order: {name} must be an int >= 1, got {v!r}")
    v, u = np.divmod(np.arange(height * width, dtype=np.int64), width)
    return np.lexsort((u % tile, v % tile, u // tile, v // tile)).astype(np.int32)


def mesh_triangles(vertices: jax.typing.ArrayLike, faces: jax.typing.ArrayLike) -> jax.Array:
    """(F, 3, 3) triangle corners ``vertices[faces]`` for the queries above.

    Args:
      vertices: (V, 3) float, metres.
      faces: (F, 3) int vertex indices (concrete indices are range-checked:
        ValueError for an index outside [0, V)).

    Returns:
      (F, 3, 3) float (vertices' dtype; float64 numpy input gives float32
      unless x64 is enabled).
    """
    where = "mesh_triangles"
    vertices, faces = _as(vertices), _as(faces)
    vs, fs = tuple(np.shape(vertices)), tuple(np.shape(faces))
    if len(vs) != 2 or vs[1] != 3:
        raise ValueError(f"vertices in {where}: expected shape (V, 3), got {_checks.shape_str(vs)}")
    if len(fs) != 2 or fs[1] != 3:
        raise ValueError(f"faces in {where}: expected shape (F, 3), got {_checks.shape_str(fs)}")
    _checks.check_float("vertices", vertices, where)
    if not (np.issubdtype(faces.dtype, np.integer) and faces.dtype != np.bool_):
        raise TypeError(f"faces in {where}: expected an integer array, got dtype {faces.dtype}")
    if _checks.is_concrete(faces) and fs[0]:
        f = np.asarray(faces)
        if f.min() < 0 or f.max() >= vs[0]:
            raise ValueError(f"faces in {where}: vertex indices must lie in [0, {vs[0]}), got [{f.min()}, {f.max()}]")
    return jnp.asarray(vertices)[jnp.asarray(faces)]
