"""Dense analytic grasp labels per object, in GraspNet-1Billion's format.

``grasp_label/%03d_labels.npz`` (``shared/docs/graspnet-protocol.md`` section 3),
object (model) frame, metres:

- ``points`` (Np, 3) float32: grasp points on the exact surface (``surface_points``).
- ``offsets`` (Np, V, A, D, 3) float32: ``(in-plane angle, depth, width)``.
- ``collision`` (Np, V, A, D) bool: the protocol gripper hits the object itself.
- ``scores`` (Np, V, A, D) float32: the smallest mu in ``mu_bins`` (default
  0.1, ..., 1.0) at which the grasp is force-closure; -1 = not a grasp.

Entry (p, v, a, d) is the grasp that graspnetAPI's ``loadGrasp`` decodes from
those arrays: ``t = points[p]`` (the gripper origin on the surface),
``R = batch_viewpoint_params_to_matrix(-views[v], offsets[..., 0])`` (approach =
-view, ``jaxgrasp.grasp.approach_to_rotation``), ``depth = offsets[..., 1]``,
``width = offsets[..., 2]``, score ``1.1 - mu`` (kept when
``0 < mu <= fric_coef_thresh`` and not colliding). The label is computed on
exactly that grasp:

- Contacts (``kernels.contacts.jaw_contacts``): the gripper opened to
  ``max_width`` (0.1 m) closes along ``R[:, 1]`` on the line through
  ``t + depth R[:, 0]``; each jaw stops at its first face (ray cast against
  the object's exact triangles). A jaw that meets nothing, or whose first face
  is a leaving one (it starts inside the object), makes the entry -1.
- Score: ``kernels.contacts.force_closure_mu`` on the two contacts and their
  face normals (contact angle between each normal and the contact line).
- Width: ``min(2 max(|p1 - c|, |p2 - c|) + width_margin, max_width)`` with
  ``c = t + depth R[:, 0]`` the jaw centre: the contact distance plus the
  margin when the contacts are centred on ``c``, and in general the opening,
  symmetric about ``c`` as the evaluator places the jaws, that reaches both
  contacts (``symmetric_width=False``: ``|p2 - p1| + margin``, which the
  evaluator's re-closing misses for off-centre contacts); ``max_width`` where
  the score is -1. With a positive margin the evaluator's closing from
  ``c +- width / 2`` starts outside the label's contacts and meets the same
  faces (``score_grasps`` checks this).
- Collision: ``kernels.collision.gripper_collision`` (fingers at
  ``|y| in (w/2, w/2 + 0.01)``, ``x in (-0.02, depth)``, palm
  ``x in (-0.03, -0.02)``, ``|z| < 0.01``, at the entry's width) against
  dense samples of the object's own surface (``surface_points`` at
  ``collision_spacing``, default 3 mm: one sample per 3 mm voxel). Adequate
  because a surface that crosses a finger (1 cm x 2 cm x >= 3 cm) or the palm
  (1 cm x 2 cm x >= 2 cm) crosses it over a patch holding many 3 mm samples;
  only a sliver whose part inside a box is under ~3 mm across (an edge or a
  corner nicking a box) can be missed. It is the evaluator's own test (which
  sees the model points at 8 mm), at a finer sampling. (2 mm costs 1.6x the
  CPU time of 3 mm on a mug; pass ``collision_spacing`` or ``collision_points``.)

Computation: a host loop over chunks of ``point_batch`` grasp points; each
chunk is one jitted call that builds its ``point_batch x V x A x D`` grasps and
runs the three kernels on them batched (no Python loop over grasps). Before
each call the collision points are cropped on the host to those within the
gripper's reach of the chunk's grasp points (the gripper of any entry lies
within ``|(max(depth, 0.03), w_max/2 + 0.01, 0.01)|`` of its grasp point) and
padded to a power of two with a mask (a handful of compiled sizes); the
result is identical to testing all points.

Scene collision labels (``collision_label/scene_%04d/collision_labels.npz``,
``scene_collision_labels`` / ``write_collision_labels``): ``arr_i[p, v, a, d]``
is True when object i's label grasp (p, v, a, d), posed in the table frame by
the object's settled pose, hits the scene: the object's own self-collision
label (OR-ed in: it is the same gripper test against the object's own 3 mm
samples, so its own points are not tested again), the surface samples
(``surface_points`` at ``spacing``, default 3 mm) of every other object posed
in the scene, and the table. The table (the plane z = 0 of the table frame,
solid below, as the evaluator's 5 cm slab of points under z = 0) is tested
exactly, not with points: the gripper (fingers + palm) is a U whose convex
hull is the box ``x in (-palm_offset - palm_thickness - approach_dist,
max(depth, -palm_offset))``, ``|y| < w/2 + finger_width``, ``|z| < height/2``
(its 8 corners belong to the U), so its lowest table-frame z is the box's
lowest corner and the grasp hits the table iff that is below 0. Grasps whose
score is -1 are labelled too (the files are dense).
"""

from __future__ import annotations

import functools
import os
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _io
from jaxgrasp.grasp import (GRASP_DEPTHS, GRIPPER, NUM_ANGLES, NUM_VIEWS, approach_to_rotation, generate_views,
                            grasp_angles)
from jaxgrasp.kernels import collision as _collision
from jaxgrasp.kernels import contacts as _contacts

from . import layout as L
from .objects import ObjectMesh

__all__ = ["DEFAULT_MU_BINS", "WIDTH_MARGIN", "surface_points", "object_labels", "write_object_labels",
           "labels_to_grasps", "padded_size", "score_grasps", "scene_collision_labels", "write_collision_labels"]

DEFAULT_MU_BINS = _contacts.DEFAULT_MU_BINS
WIDTH_MARGIN = 0.01
"""Metres added to the jaw contact distance for the label width (a choice: the
toolkit does not publish its value)."""

_KEYS = ("points", "offsets", "collision", "scores")


def _check_obj(obj: Any, where: str) -> None:
    if not isinstance(obj, ObjectMesh):
        raise TypeError(f"{where}: expected an ObjectMesh, got {type(obj).__name__}")
    if len(obj.faces) == 0:
        raise ValueError(f"{where}: the object {obj.name!r} has no faces")


def _positive(name: str, v: Any, where: str, allow_zero: bool = False) -> float:
    ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and np.isfinite(v)
    if not ok or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name} in {where}: expected a {'non-negative' if allow_zero else 'positive'} "
                         f"finite number, got {v!r}")
    return float(v)


def _select_views(num_views: int, view_ids: Any, where: str) -> np.ndarray:
    """(V, 3) approach-view lattice ``generate_views(num_views)``, or its rows
    ``view_ids`` (a non-empty 1-D int sequence in [0, num_views))."""
    views = generate_views(int(num_views))
    if view_ids is None:
        return views
    vi = np.asarray(view_ids)
    if vi.ndim != 1 or len(vi) == 0 or not np.issubdtype(vi.dtype, np.integer) or vi.min() < 0 \
            or vi.max() >= num_views:
        raise ValueError(f"view_ids in {where}: expected a non-empty 1-D int sequence in [0, {num_views}), "
                         f"got {view_ids!r}")
    return views[vi]


def _triangles(obj: ObjectMesh) -> np.ndarray:
    return np.asarray(obj.vertices, np.float64)[np.asarray(obj.faces)]


def surface_points(obj: ObjectMesh, spacing: float | None = 0.005, *, count: int | None = None,
                   seed: int = 0, oversample: float = 8.0) -> np.ndarray:
    """Grasp points on the object's exact surface, object frame.

    Dense area-weighted uniform samples of the faces (``oversample`` per
    ``spacing^2`` of area), then thinned to one sample per voxel of edge
    ``spacing`` on a grid with a corner at the mesh's minimum - spacing / 2
    (open3d's ``voxel_down_sample`` grid) (the sample
    nearest the voxel's mean, so every point lies
    exactly on a face, unlike a voxel average). With ``count`` instead
    (``spacing=None``): exactly ``count`` area-weighted samples.

    Args:
      obj: the ObjectMesh.
      spacing: voxel edge in metres (> 0), or None with ``count``.
      count: number of points (>= 1) when ``spacing`` is None.
      seed: RNG seed (deterministic for a given seed).
      oversample: dense samples per ``spacing^2`` of area (> 0).

    Returns:
      (Np, 3) float32, metres, sorted by voxel (spacing) or in draw order (count).

    Raises TypeError for a non-ObjectMesh, ValueError for both / neither of
    spacing and count, non-positive values, or a mesh of zero area.
    """
    where = "surface_points"
    _check_obj(obj, where)
    if (spacing is None) == (count is None):
        raise ValueError(f"{where}: give exactly one of spacing and count, got spacing={spacing!r}, count={count!r}")
    tri = _triangles(obj)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
    total = float(area.sum())
    if not np.isfinite(total) or total <= 0:
        raise ValueError(f"{where}: the object {obj.name!r} has zero or non-finite surface area ({total})")
    if count is not None:
        if isinstance(count, bool) or int(count) != count or count < 1:
            raise ValueError(f"count in {where}: expected a positive int, got {count!r}")
        n = int(count)
    else:
        spacing = _positive("spacing", spacing, where)
        _positive("oversample", oversample, where)
        n = max(1, int(np.ceil(oversample * total / spacing**2)))
    rng = np.random.default_rng(seed)
    f = rng.choice(len(tri), size=n, p=area / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    b = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    pts = np.einsum("nk,nkd->nd", b, tri[f])
    if count is not None:
        return pts.astype(np.float32)
    corner = tri.reshape(-1, 3).min(axis=0) - 0.5 * spacing  # open3d's voxel grid corner
    idx = np.floor((pts - corner) / spacing).astype(np.int64)
    _, inv = np.unique(idx, axis=0, return_inverse=True)
    inv = inv.ravel()
    m = inv.max() + 1
    cnt = np.bincount(inv, minlength=m)
    mean = np.stack([np.bincount(inv, weights=pts[:, k], minlength=m) for k in range(3)], axis=1) / cnt[:, None]
    d2 = np.sum((pts - mean[inv]) ** 2, axis=1)
    order = np.lexsort((d2, inv))  # by voxel, nearest the mean first
    first = order[np.r_[True, inv[order][1:] != inv[order][:-1]]]
    return pts[first].astype(np.float32)


@functools.partial(jax.jit, static_argnames=("max_width", "margin", "mu_bins", "finger_width", "palm_offset",
                                             "palm_thickness", "height", "ray_chunk", "grasp_chunk", "symmetric"))
def _label_chunk(triangles, coll_pts, coll_mask, pts, rot, depths, *, max_width, margin, mu_bins, finger_width,
                 palm_offset, palm_thickness, height, ray_chunk, grasp_chunk, symmetric):
    b = pts.shape[0]
    v, a = rot.shape[:2]
    d = depths.shape[0]
    grid = (b, v, a, d)
    t = jnp.broadcast_to(pts[:, None, None, None, :], (*grid, 3)).reshape(-1, 3)
    r = jnp.broadcast_to(rot[None, :, :, None], (*grid, 3, 3)).reshape(-1, 3, 3)
    dep = jnp.broadcast_to(depths[None, None, None, :], grid).reshape(-1)
    jc = _contacts.jaw_contacts(triangles, t, r, dep, max_width, ray_chunk=ray_chunk)
    fc = _contacts.force_closure_mu(jc.p1, jc.p2, jc.n1, jc.n2, jc.valid, mu_bins)
    if symmetric:  # the jaws' reach from the jaw centre: 2 max(|p_i - c|) (= distance when centred)
        span = 2 * jnp.maximum(0.5 * max_width - jc.s1, 0.5 * max_width - jc.s2)
    else:
        span = jc.distance
    width = jnp.where(fc.index >= 0, jnp.minimum(span + margin, max_width), max_width).astype(jnp.float32)
    col = _collision.gripper_collision(coll_pts, t, r, width, dep, point_mask=coll_mask, height=height,
                                       finger_width=finger_width, palm_offset=palm_offset,
                                       palm_thickness=palm_thickness, grasp_chunk=grasp_chunk)
    return fc.mu.reshape(grid), width.reshape(grid), col.collision.reshape(grid)


def object_labels(
    obj: ObjectMesh,
    points: Any,
    *,
    mu_bins: Sequence[float] = DEFAULT_MU_BINS,
    width_margin: float = WIDTH_MARGIN,
    symmetric_width: bool = True,
    max_width: float = GRIPPER.max_width,
    num_views: int = NUM_VIEWS,
    num_angles: int = NUM_ANGLES,
    depths: Sequence[float] = GRASP_DEPTHS,
    view_ids: Sequence[int] | None = None,
    collision_points: Any = None,
    collision_spacing: float = 0.003,
    point_batch: int = 8,
    ray_chunk: int | None = None,
    grasp_chunk: int | None = 4096,
) -> dict[str, np.ndarray]:
    """Dense labels of ``obj`` at ``points`` (module docstring for the rules).

    Args:
      obj: the ObjectMesh (object frame, metres; closed, outward-wound).
      points: (Np, 3) float grasp points on its surface (``surface_points``), metres.
      mu_bins: strictly increasing friction bins (static).
      width_margin: metres (>= 0; > 0 keeps the evaluator's re-closing
        consistent) added to the contact distance.
      symmetric_width: True (default): width = twice the larger distance
        from the jaw centre to a contact, plus the margin (the opening,
        symmetric about the jaw centre as the evaluator places the fingers,
        that reaches both contacts); False: the contact distance plus the
        margin (equal when the contacts are centred).
      max_width: open width (m) and the width cap.
      num_views, num_angles, depths: the label grid (300, 12, (0.01..0.04)).
      view_ids: optional subset of view indices (tests; the output's V axis is
        then ``len(view_ids)`` and ``offsets`` cannot be decoded by loadGrasp).
      collision_points: (P, 3) float object-frame points for the self-collision
        test, or None for ``surface_points(obj, collision_spacing, seed=1)``.
      collision_spacing: metres, see the module docstring.
      point_batch: grasp points per jitted call (static; ``min(point_batch, Np)``;
        the last chunk is padded by repeating its last point).
      ray_chunk, grasp_chunk: kernel chunk sizes (memory / speed).

    Returns:
      dict(points (Np, 3) float32, offsets (Np, V, A, D, 3) float32
      [angle rad, depth m, width m], collision (Np, V, A, D) bool,
      scores (Np, V, A, D) float32 in mu_bins or -1).

    Raises TypeError for a non-ObjectMesh, ValueError for bad shapes,
    non-finite points, empty points, bad bins / sizes / view ids.
    """
    where = "object_labels"
    _check_obj(obj, where)
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points in {where}: expected shape (Np, 3), got {p.shape}")
    if not np.issubdtype(p.dtype, np.floating):
        raise TypeError(f"points in {where}: expected a float array, got dtype {p.dtype}")
    if len(p) == 0:
        raise ValueError(f"points in {where}: expected at least one point, got 0")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"points in {where}: expected finite values, got {int((~np.isfinite(p)).sum())} non-finite")
    margin = _positive("width_margin", width_margin, where, allow_zero=True)
    mw = _positive("max_width", max_width, where)
    dep = np.asarray(depths, np.float32)
    if dep.ndim != 1 or len(dep) == 0 or not np.all(np.isfinite(dep)) or np.any(dep < 0):
        raise ValueError(f"depths in {where}: expected a non-empty 1-D sequence of non-negative metres, got {depths!r}")
    for name, v in (("num_views", num_views), ("num_angles", num_angles), ("point_batch", point_batch)):
        if isinstance(v, bool) or int(v) != v or v < 1:
            raise ValueError(f"{name} in {where}: expected a positive int, got {v!r}")
    bins = tuple(float(m) for m in mu_bins)
    bb = np.asarray(bins)
    if bb.size == 0 or not np.all(np.isfinite(bb)) or np.any(bb <= 0) or np.any(np.diff(bb) <= 0):
        raise ValueError(f"mu_bins in {where}: expected strictly increasing positive finite values, got {mu_bins!r}")
    views = _select_views(num_views, view_ids, where)
    rot = approach_to_rotation(-views[:, None, :], grasp_angles(int(num_angles))[None, :])  # (V, A, 3, 3)
    if collision_points is None:
        cp = surface_points(obj, collision_spacing, seed=1)
    else:
        cp = np.asarray(collision_points)
        if cp.ndim != 2 or cp.shape[1] != 3 or not np.issubdtype(cp.dtype, np.floating):
            raise ValueError(f"collision_points in {where}: expected a float (P, 3) array, got {cp.dtype} {cp.shape}")
    tri = jnp.asarray(_triangles(obj), jnp.float32)
    depj = jnp.asarray(dep)
    p32 = p.astype(np.float32)
    n = len(p32)
    pb = min(int(point_batch), n)  # no padding work for fewer points than a batch
    mus, widths, cols = [], [], []
    kw = dict(max_width=mw, margin=margin, mu_bins=bins, finger_width=GRIPPER.finger_width,
              palm_offset=GRIPPER.palm_offset, palm_thickness=GRIPPER.palm_thickness, height=GRIPPER.height,
              ray_chunk=ray_chunk, grasp_chunk=grasp_chunk, symmetric=bool(symmetric_width))
    # the gripper (fingers, palm) of any entry lies within `reach` of its grasp point
    # (|x| <= max(depth, palm back face), |y| < w/2 + finger, |z| < height/2, w <= max_width)
    reach = float(np.linalg.norm([max(float(dep.max()), GRIPPER.palm_offset + GRIPPER.palm_thickness),
                                  mw / 2 + GRIPPER.finger_width, GRIPPER.height / 2])) + 1e-4
    cp64 = cp.astype(np.float64)
    for s in range(0, n, pb):
        chunk = p32[s:s + pb]
        k = len(chunk)
        if k < pb:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pb - k, axis=0)])
        # host-side crop of the collision points to the chunk's reach, padded to a power of two
        d2 = np.sum((cp64[:, None, :] - chunk[None, :k].astype(np.float64)) ** 2, axis=-1)  # (P, k)
        near = np.any(d2 < reach**2, axis=1)
        sel = cp[near].astype(np.float32)
        cap = 256 if len(sel) <= 256 else 1 << int(np.ceil(np.log2(len(sel))))
        cpad = np.zeros((cap, 3), np.float32)
        cpad[:len(sel)] = sel
        cmask = np.arange(cap) < len(sel)
        mu, w, c = _label_chunk(tri, jnp.asarray(cpad), jnp.asarray(cmask), jnp.asarray(chunk), rot, depj, **kw)
        mus.append(np.asarray(mu)[:k])
        widths.append(np.asarray(w)[:k])
        cols.append(np.asarray(c)[:k])
    scores = np.concatenate(mus).astype(np.float32)
    width = np.concatenate(widths).astype(np.float32)
    collision = np.concatenate(cols).astype(bool)
    grid = scores.shape
    ang = np.broadcast_to(grasp_angles(int(num_angles))[None, None, :, None], grid)
    dd = np.broadcast_to(dep[None, None, None, :], grid)
    offsets = np.stack([ang, dd, width], axis=-1).astype(np.float32)
    return {"points": p32, "offsets": offsets, "collision": collision, "scores": scores}


def _check_labels(labels: Any, where: str) -> tuple[np.ndarray, ...]:
    if not isinstance(labels, dict) or any(k not in labels for k in _KEYS):
        got = sorted(labels) if isinstance(labels, dict) else type(labels).__name__
        raise ValueError(f"{where}: expected a dict with keys {_KEYS}, got {got}")
    pts, off, col, sc = (np.asarray(labels[k]) for k in _KEYS)
    grid = sc.shape
    if pts.ndim != 2 or pts.shape[1] != 3 or len(grid) != 4 or grid[0] != len(pts) or col.shape != grid \
            or off.shape != (*grid, 3):
        raise ValueError(f"{where}: expected points (Np, 3), scores and collision (Np, V, A, D), offsets "
                         f"(Np, V, A, D, 3); got points {pts.shape}, offsets {off.shape}, collision {col.shape}, "
                         f"scores {sc.shape}")
    if col.dtype != np.bool_:
        raise TypeError(f"{where}: collision: expected a bool array, got dtype {col.dtype}")
    return pts, off, col, sc


def write_object_labels(root: str | os.PathLike, object_id: int, labels: dict[str, np.ndarray]):
    """Write ``root/grasp_label/%03d_labels.npz`` atomically (``_io.atomic_path``).

    Keys points / offsets / scores float32, collision bool (``np.savez_compressed``);
    graspnetAPI's ``loadGraspLabels`` and ``jaxgrasp.data.graspnet.load_grasp_labels``
    read it. Returns the path. ValueError for inconsistent shapes or a bad
    object id; TypeError for a non-bool collision array.
    """
    pts, off, col, sc = _check_labels(labels, "write_object_labels")
    path = L.grasp_label_path(root, object_id)
    with _io.atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, points=pts.astype(np.float32), offsets=off.astype(np.float32), collision=col,
                                scores=sc.astype(np.float32))
    return path


def padded_size(n: int, minimum: int = 64) -> int:
    """The capacity host-side callers pad a variable count n to before a JAX call: the next power
    of two, at least ``minimum`` (a handful of compiled sizes instead of one per n)."""
    return max(minimum, 1 << max(0, int(n) - 1).bit_length())


def _rotations(approach: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(G, 3), (G,) -> (G, 3, 3) float64 ``approach_to_rotation``, on inputs padded to
    ``padded_size(G)``: its eager JAX ops are compiled once per padded size, not once per G (a
    frame's grasp count; per-G compiles took ~3 s a frame of the derived labels)."""
    g = len(approach)
    cap = padded_size(g)
    a = np.zeros((cap, 3), np.float32)
    a[:, 0] = 1.0
    th = np.zeros(cap, np.float32)
    a[:g], th[:g] = approach, angle
    return np.asarray(approach_to_rotation(a, th), np.float64)[:g]


def labels_to_grasps(labels: dict[str, np.ndarray], mu_threshold: float = 0.4, *, collision: Any = None,
                     object_id: int = -1, pose: Any = None, height: float = GRIPPER.height,
                     num_views: int = NUM_VIEWS, view_ids: Any = None) -> np.ndarray:
    """The (N, 17) grasps graspnetAPI's ``loadGrasp`` builds from these labels.

    Kept: ``0 < score <= mu_threshold`` and not ``collision`` (the labels' own
    collision by default, or a scene's (Np, V, A, D) collision label).
    ``[1.1 - mu, width, height, depth, R (row-major), t, object_id]`` with
    ``t = points[p]``, ``R = approach_to_rotation(-views[v], angle)``; with
    ``pose`` (4, 4) T_frame_from_object, ``R <- pose_R @ R``, ``t <- pose @ t``
    (else object frame). Rows in (p, v, a, d) order. Returns float32.
    ``num_views``: the view lattice (300); ``view_ids``: the lattice indices of
    the V axis when the labels hold a subset (``object_labels(view_ids=...)``);
    without them V must equal ``num_views`` (ValueError otherwise).
    """
    where = "labels_to_grasps"
    pts, off, col, sc = _check_labels(labels, where)
    if collision is not None:
        collision = np.asarray(collision)
        if collision.shape != sc.shape or collision.dtype != np.bool_:
            raise ValueError(f"collision in {where}: expected bool {sc.shape}, got {collision.dtype} {collision.shape}")
        col = collision
    mask = (sc <= mu_threshold) & (sc > 0) & ~col
    pi, vi, _, _ = np.nonzero(mask)
    views = _select_views(num_views, view_ids, where)
    if len(views) != sc.shape[1]:
        raise ValueError(f"{where}: labels have {sc.shape[1]} views, got {len(views)} "
                         f"({'the lattice: pass view_ids' if view_ids is None else 'view_ids'})")
    r = _rotations(-views[vi], off[mask][:, 0])
    t = pts[pi].astype(np.float64)
    if pose is not None:
        pose = np.asarray(pose, np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f"pose in {where}: expected a finite (4, 4) matrix, got shape {pose.shape}")
        r = pose[None, :3, :3] @ r
        t = t @ pose[:3, :3].T + pose[:3, 3]
    n = len(pi)
    out = np.concatenate([(1.1 - sc[mask])[:, None], off[mask][:, 2:3], np.full((n, 1), height),
                          off[mask][:, 1:2], r.reshape(n, 9), t, np.full((n, 1), object_id)], axis=1)
    return out.astype(np.float32)


def score_grasps(obj: ObjectMesh, grasps: Any, pose: Any = None, mu_bins: Sequence[float] = (0.2, 0.4, 0.6, 0.8,
                 1.0, 1.2), max_width: float = GRIPPER.max_width) -> np.ndarray:
    """Force-closure score of (N, 17) grasps the way the evaluator closes them, on
    the exact mesh: widths clipped to [0, max_width], jaws start at ``+-w / 2``
    about ``t + depth R[:, 0]``, smallest holding bin of ``mu_bins`` (the
    evaluator's 0.2..1.2 by default), -1 if none / no contact. ``pose``: (4, 4)
    T_frame_from_object of the grasps' frame (None: object frame).
    Returns (N,) float32. Collision and emptiness are not tested here.
    """
    where = "score_grasps"
    _check_obj(obj, where)
    g = np.asarray(grasps, np.float32)
    if g.ndim != 2 or g.shape[1] != 17:
        raise ValueError(f"grasps in {where}: expected shape (N, 17), got {g.shape}")
    tri = _triangles(obj)
    if pose is not None:
        pose = np.asarray(pose, np.float64)
        if pose.shape != (4, 4):
            raise ValueError(f"pose in {where}: expected (4, 4), got {pose.shape}")
        tri = tri @ pose[:3, :3].T + pose[:3, 3]
    if len(g) == 0:
        return np.zeros((0,), np.float32)
    w = np.clip(g[:, 1], 0, max_width)
    jc = _contacts.jaw_contacts(jnp.asarray(tri, jnp.float32), g[:, 13:16], g[:, 4:13].reshape(-1, 3, 3), g[:, 3],
                                max_width, widths=w)
    fc = _contacts.force_closure_mu(jc.p1, jc.p2, jc.n1, jc.n2, jc.valid, tuple(mu_bins))
    return np.asarray(fc.mu)


# ---------------------------------------------------------------------------
# scene collision labels
# ---------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("table", "finger_width", "palm_offset", "palm_thickness", "height",
                                             "approach_dist", "grasp_chunk"))
def _scene_chunk(scene_pts, scene_mask, pts, pose_r, views, off, *, table, finger_width, palm_offset, palm_thickness,
                 height, approach_dist, grasp_chunk):
    """(b, V, A, D) bool: the grasps of b points (table frame) vs the scene points and the table."""
    grid = off.shape[:4]
    ang, dep, wid = off[..., 0], off[..., 1], off[..., 2]
    appr = jnp.broadcast_to(-views[None, :, None, None, :], (*grid, 3))
    r = pose_r @ approach_to_rotation(appr, ang)  # (b, V, A, D, 3, 3) table frame
    t = jnp.broadcast_to(pts[:, None, None, None, :], (*grid, 3))
    col = _collision.gripper_collision(scene_pts, t.reshape(-1, 3), r.reshape(-1, 3, 3), wid.reshape(-1),
                                       dep.reshape(-1), point_mask=scene_mask, height=height,
                                       finger_width=finger_width, palm_offset=palm_offset,
                                       palm_thickness=palm_thickness, approach_dist=approach_dist,
                                       grasp_chunk=grasp_chunk).collision.reshape(grid)
    if table:  # lowest corner of the gripper's hull box (module docstring) below z = 0
        rz = r[..., 2, :]  # table-frame z of the gripper's x, y, z axes
        xlo = -(palm_offset + palm_thickness + approach_dist)
        xhi = jnp.maximum(dep, -palm_offset)
        low = (t[..., 2] + jnp.minimum(rz[..., 0] * xlo, rz[..., 0] * xhi)
               - jnp.abs(rz[..., 1]) * (0.5 * wid + finger_width) - jnp.abs(rz[..., 2]) * (0.5 * height))
        col = col | (low < 0)
    return col


def _check_pose_stack(poses: Any, n: int, where: str) -> np.ndarray:
    p = np.asarray(poses)
    if p.shape != (n, 4, 4) or not np.issubdtype(p.dtype, np.floating):
        raise ValueError(f"poses in {where}: expected a float ({n}, 4, 4) array (one per object), got "
                         f"{p.dtype} {p.shape}")
    p = p.astype(np.float64)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"poses in {where}: expected finite values")
    r = p[:, :3, :3]
    err = np.abs(r @ np.swapaxes(r, 1, 2) - np.eye(3)).max(axis=(1, 2))
    bad = np.nonzero((err > 1e-4) | (np.linalg.det(r) < 0) | np.any(np.abs(p[:, 3] - [0, 0, 0, 1]) > 1e-9, axis=1))[0]
    if len(bad):
        raise ValueError(f"poses in {where}: expected rigid transforms (orthonormal R, det +1, last row 0 0 0 1); "
                         f"poses {bad.tolist()} are not")
    return p


def scene_collision_labels(
    object_labels: Sequence[dict[str, np.ndarray]],
    objects: Sequence[ObjectMesh],
    poses: Any,
    *,
    table: bool = True,
    spacing: float = 0.003,
    scene_points: Sequence[Any] | None = None,
    approach_dist: float = 0.0,
    num_views: int = NUM_VIEWS,
    view_ids: Sequence[int] | None = None,
    point_batch: int = 8,
    grasp_chunk: int | None = 4096,
) -> list[np.ndarray]:
    """Scene collision labels of a settled scene (module docstring for the rule).

    Args:
      object_labels: n dicts as ``object_labels`` returns / ``load_grasp_labels``
        reads (points (Np_i, 3), offsets (Np_i, V, A, D, 3) [angle rad, depth
        m, width m], collision (Np_i, V, A, D) bool self-collision, scores),
        each in its object's model frame, metres.
      objects: the n ObjectMesh, same order (the scene's object_id_list order).
      poses: (n, 4, 4) float, T_table_from_object (rigid), metres; table top z = 0, z up.
      table: test the table (z <= 0 is solid) too.
      spacing: metres (> 0), voxel spacing of the other objects' surface samples
        (``surface_points(obj, spacing, seed=1)``, as the self-collision label's
        default 3 mm samples).
      scene_points: optional n (P_i, 3) float arrays, object-frame points used
        for object i instead of its surface samples (tests, cached samples).
      approach_dist: metres (>= 0) added behind the palm (0 = the evaluator's
        gripper, as the self-collision labels).
      num_views: the view lattice (300) the V axis indexes; view_ids: the lattice
        indices of the V axis when the labels hold a subset (else V must be
        ``num_views``).
      point_batch: grasp points per jitted call; grasp_chunk: kernel chunk.

    Returns:
      n arrays, bool (Np_i, V, A, D): True = collides with the scene (self
      collision included); grasps whose score is -1 are labelled too.

    Raises TypeError for non-ObjectMesh objects or a non-bool collision array;
    ValueError for mismatched counts (labels / objects / poses), inconsistent
    label shapes, non-finite points or offsets, non-rigid poses, bad spacing,
    view ids or sizes.
    """
    where = "scene_collision_labels"
    labs, objs = list(object_labels), list(objects)
    n = len(objs)
    if n == 0 or len(labs) != n:
        raise ValueError(f"{where}: expected one label dict per object (n >= 1), got {len(labs)} label dicts and "
                         f"{n} objects")
    for i, o in enumerate(objs):
        _check_obj(o, f"{where} (object {i})")
    pose = _check_pose_stack(poses, n, where)
    checked = [_check_labels(lab, f"{where} (object {i})") for i, lab in enumerate(labs)]
    spacing = _positive("spacing", spacing, where)
    ad = _positive("approach_dist", approach_dist, where, allow_zero=True)
    for name, v in (("num_views", num_views), ("point_batch", point_batch)):
        if isinstance(v, bool) or int(v) != v or v < 1:
            raise ValueError(f"{name} in {where}: expected a positive int, got {v!r}")
    views = _select_views(num_views, view_ids, where)
    for i, (pts, off, _, sc) in enumerate(checked):
        if sc.shape[1] != len(views):
            raise ValueError(f"{where}: object {i}'s labels have {sc.shape[1]} views, expected {len(views)} "
                             "(pass view_ids for a subset)")
        if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(off))):
            raise ValueError(f"{where}: object {i}'s label points / offsets: expected finite values")
    if scene_points is None:
        local = [surface_points(o, spacing, seed=1) for o in objs]
    else:
        local = [np.asarray(s) for s in scene_points]
        if len(local) != n or any(s.ndim != 2 or s.shape[1] != 3 or not np.issubdtype(s.dtype, np.floating)
                                  or not np.all(np.isfinite(s)) for s in local):
            raise ValueError(f"scene_points in {where}: expected {n} finite float (P_i, 3) arrays")
    posed = [s.astype(np.float64) @ pose[j, :3, :3].T + pose[j, :3, 3] for j, s in enumerate(local)]
    owner = np.concatenate([np.full(len(s), j) for j, s in enumerate(posed)])
    allpts = np.concatenate(posed) if posed else np.zeros((0, 3))
    kw = dict(table=bool(table), finger_width=GRIPPER.finger_width, palm_offset=GRIPPER.palm_offset,
              palm_thickness=GRIPPER.palm_thickness, height=GRIPPER.height, approach_dist=ad,
              grasp_chunk=grasp_chunk)
    views_j = jnp.asarray(views, jnp.float32)
    out = []
    for i, (pts, off, col, _) in enumerate(checked):
        others = allpts[owner != i]
        npt = len(pts)
        if npt == 0:
            out.append(np.zeros(col.shape, bool))
            continue
        tp = pts.astype(np.float64) @ pose[i, :3, :3].T + pose[i, :3, 3]  # grasp points, table frame
        dmax = max(float(off[..., 1].max()), 0.0)
        wmax = max(float(off[..., 2].max()), 0.0)
        reach = float(np.linalg.norm([max(dmax, GRIPPER.palm_offset + GRIPPER.palm_thickness + ad),
                                      wmax / 2 + GRIPPER.finger_width, GRIPPER.height / 2])) + 1e-4
        pb = min(int(point_batch), npt)
        pr = jnp.asarray(pose[i, :3, :3], jnp.float32)
        res = []
        for s in range(0, npt, pb):
            k = min(pb, npt - s)
            idx = np.minimum(np.arange(s, s + pb), npt - 1)  # pad by repeating the last point
            cp = tp[idx]
            lo, hi = cp[:k].min(axis=0) - reach, cp[:k].max(axis=0) + reach
            cand = others[np.all((others > lo) & (others < hi), axis=1)]
            near = np.any(np.sum((cand[:, None, :] - cp[None, :k]) ** 2, axis=-1) < reach**2, axis=1)
            sel = cand[near].astype(np.float32)
            cap = 256 if len(sel) <= 256 else 1 << int(np.ceil(np.log2(len(sel))))
            spad = np.zeros((cap, 3), np.float32)
            spad[:len(sel)] = sel
            smask = np.arange(cap) < len(sel)
            c = _scene_chunk(jnp.asarray(spad), jnp.asarray(smask), jnp.asarray(cp, jnp.float32), pr, views_j,
                             jnp.asarray(off[idx], jnp.float32), **kw)
            res.append(np.asarray(c)[:k])
        out.append(np.concatenate(res).astype(bool) | col)
    return out


def write_collision_labels(root: str | os.PathLike, scene_id: int, arrays: Sequence[Any]):
    """Write ``root/collision_label/scene_%04d/collision_labels.npz`` atomically.

    ``arrays``: the scene's n >= 1 bool (Np_i, V, A, D) collision labels
    (``scene_collision_labels``), in object_id_list order, saved as ``arr_0 ..
    arr_{n-1}`` (``np.savez_compressed``), as graspnetAPI's ``loadGrasp`` and
    ``GraspNetRoot.load_collision_labels`` read them. Returns the path.
    ValueError for an empty list, non-4-D arrays or a bad scene id; TypeError
    for non-bool arrays.
    """
    where = "write_collision_labels"
    arrs = [np.asarray(a) for a in arrays]
    if not arrs:
        raise ValueError(f"{where}: expected at least one array (one per object), got none")
    for i, a in enumerate(arrs):
        if a.ndim != 4:
            raise ValueError(f"{where}: arrays[{i}]: expected shape (Np, V, A, D), got {a.shape}")
        if a.dtype != np.bool_:
            raise TypeError(f"{where}: arrays[{i}]: expected a bool array, got dtype {a.dtype}")
    path = L.collision_label_path(root, scene_id)
    with _io.atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **{f"arr_{i}": a for i, a in enumerate(arrs)})
    return path
