"""Model-free gripper collision and emptiness of grasps against a point cloud.

The protocol's box test (``shared/docs/graspnet-protocol.md`` section 5.5;
graspnetAPI ``eval_utils.collision_detection``): each point is moved into the
gripper frame, ``q = R^T (p - t)`` (x approach, y jaw axis, z finger
thickness), and with ``hw = width / 2``, ``f = finger_width``,
``x0 = -palm_offset`` (the palm's inner face) and every region also needing
``|q_z| < height / 2``:

- fingers: ``x0 < q_x < depth`` and ``hw < |q_y| < hw + f``
  (left ``-hw - f < q_y < -hw``, right mirrored);
- palm: ``x0 - palm_thickness < q_x < x0`` and ``|q_y| < hw + f``;
- inner region: ``x0 < q_x < depth`` and ``|q_y| <= hw``.

A grasp collides when a point lies in a finger or the palm; it is empty when
fewer than ``empty_thresh`` points lie in its inner region. The evaluator
scores both -1 (its returned "collision" mask is ``collision | empty``).
Points with ``q_x == x0`` exactly belong to no region, as in the reference.

Post-processing options (defaults reproduce the evaluator):

- ``approach_dist > 0`` extends the palm box backwards by that much, to
  ``x0 - palm_thickness - approach_dist < q_x < x0`` (the space the gripper
  sweeps while approaching; graspnet-baseline's ``ModelFreeCollisionDetector``
  uses 0.03 there).
- ``finger_length`` puts the palm's inner face at ``x0 = depth - finger_length``
  per grasp instead of ``-palm_offset`` (that detector's geometry, 0.06 m
  fingers; it counts ``q_x == x0`` in the palm, here it is in no region).
- ``max_collision_points``: a grasp collides when MORE than this many points
  are in the fingers or palm (0 = any point, the evaluator). The detector's
  volume-normalised threshold is ``max_collision_points = thresh * volume /
  voxel_size^3`` computed by the caller from the counts' regions.

Computation: one fused pass over the (G, P) pairs computes the three region
counts as a single variadic reduction (the transformed points are never
stored); ``grasp_chunk`` optionally maps over grasp chunks to bound memory.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxgrasp import _checks

__all__ = ["GripperCollision", "gripper_collision", "collision_of_grasps"]


class GripperCollision(NamedTuple):
    """Per-grasp results of ``gripper_collision`` (all (G,); invalid grasps
    give False / 0 everywhere).

    Attributes:
      collision: bool, ``finger_count + palm_count > max_collision_points``.
      empty: bool, ``inner_count < empty_thresh``.
      inner_count: int32, points in the inner region (between the fingers).
      finger_count: int32, points in either finger.
      palm_count: int32, points in the palm box (extended by ``approach_dist``).
    """

    collision: jax.Array
    empty: jax.Array
    inner_count: jax.Array
    finger_count: jax.Array
    palm_count: jax.Array


def _counts(pts, pmask, t, r, hz, hw, band, x0, xd, xb):
    """(G,) int32 inner / finger / palm counts for a set of grasps.

    pts (P, 3), pmask (P,), t (G, 3), r (G, 3, 3); hz, hw, band, x0, xd, xb
    (G,) per-grasp bounds: |z| < hz, |y| <= hw (inner), |y| < band, finger /
    inner x in (x0, xd), palm x in (xb, x0).
    """
    pt = pts.T  # (3, P)
    d = [pt[None, k, :] - t[:, k, None] for k in range(3)]  # (G, P) each
    q = [d[0] * r[:, 0, j, None] + d[1] * r[:, 1, j, None] + d[2] * r[:, 2, j, None] for j in range(3)]
    x, y, z = q
    ay = jnp.abs(y)
    live = pmask[None, :] & (jnp.abs(z) < hz[:, None])
    in_band = ay < band[:, None]
    in_x = (x > x0[:, None]) & (x < xd[:, None])
    in_y = ay <= hw[:, None]
    inner = live & in_x & in_y
    finger = live & in_x & in_band & ~in_y
    palm = live & in_band & (x > xb[:, None]) & (x < x0[:, None])
    zero = jnp.int32(0)
    ops = tuple(m.astype(jnp.int32) for m in (inner, finger, palm))
    return lax.reduce(ops, (zero, zero, zero), lambda a, b: (a[0] + b[0], a[1] + b[1], a[2] + b[2]), (1,))


_STATIC = ("height", "finger_width", "palm_offset", "palm_thickness", "approach_dist", "finger_length",
           "empty_thresh", "max_collision_points", "grasp_chunk")


@functools.partial(jax.jit, static_argnames=_STATIC)
def _impl(points, t, r, w, d, pmask, valid, height_arr, mcp_arr, *, height, finger_width, palm_offset,
          palm_thickness, approach_dist, finger_length, empty_thresh, max_collision_points, grasp_chunk):
    # Python scalars arrive static (no per-call host->device transfers);
    # height / max_collision_points given as arrays arrive as height_arr / mcp_arr.
    g, p = t.shape[0], points.shape[0]
    dt = jnp.result_type(points.dtype, t.dtype, r.dtype, w.dtype, d.dtype)
    points, t, r, w, d = (a.astype(dt) for a in (points, t, r, w, d))
    pmask = jnp.ones((p,), bool) if pmask is None else pmask
    valid = jnp.ones((g,), bool) if valid is None else valid
    pmask = pmask & jnp.all(jnp.isfinite(points), axis=-1)
    pts = jnp.where(pmask[:, None], points, jnp.zeros((), dt))
    h = jnp.broadcast_to((jnp.asarray(height, dt) if height_arr is None else height_arr.astype(dt)), (g,))
    ok = (valid & jnp.all(jnp.isfinite(t), -1) & jnp.all(jnp.isfinite(r.reshape(g, 9)), -1)
          & jnp.isfinite(w) & jnp.isfinite(d) & jnp.isfinite(h))
    hw = w * 0.5
    x0 = d - jnp.asarray(finger_length, dt) if finger_length is not None else jnp.full((g,), -palm_offset, dt)
    per_grasp = (  # rejected grasps are zeroed here and their results below
        jnp.where(ok[:, None], t, 0), jnp.where(ok[:, None, None], r, 0),
        h * 0.5, hw, hw + jnp.asarray(finger_width, dt), x0, d,
        x0 - jnp.asarray(palm_thickness, dt) - jnp.asarray(approach_dist, dt),
    )
    if grasp_chunk is None or grasp_chunk >= g:
        inner, finger, palm = _counts(pts, pmask, *per_grasp)
    else:
        n = -(-g // grasp_chunk)
        pad = n * grasp_chunk - g

        def split(a):
            a = jnp.pad(a, ((0, pad),) + ((0, 0),) * (a.ndim - 1))
            return a.reshape((n, grasp_chunk) + a.shape[1:])

        out = lax.map(lambda args: _counts(pts, pmask, *args), tuple(split(a) for a in per_grasp))
        inner, finger, palm = (o.reshape(-1)[:g] for o in out)
    zero = jnp.zeros((), jnp.int32)
    inner, finger, palm = (jnp.where(ok, c, zero) for c in (inner, finger, palm))
    mcp = jnp.int32(max_collision_points) if mcp_arr is None else mcp_arr.astype(jnp.int32)
    collision = ok & (finger + palm > mcp)
    empty = ok & (inner < jnp.int32(empty_thresh))
    return GripperCollision(collision, empty, inner, finger, palm)


def _is_scalar(v: Any) -> bool:
    return isinstance(v, (int, float, np.generic)) and not isinstance(v, (bool, np.bool_))


def _check_scalar(name: str, v: Any, where: str, integer: bool = False, array_shape: tuple | None = None) -> None:
    """Python / numpy scalars: type and value (finite, >= 0) checked. Arrays
    (only where ``array_shape`` allows them; traced, e.g. per-grasp values):
    shape and dtype checked, values not (no device sync)."""
    if _is_scalar(v):
        if integer and not isinstance(v, (int, np.integer)):
            raise TypeError(f"{name} in {where}: expected an integer, got {v!r}")
        if not np.isfinite(float(v)) or float(v) < 0:
            raise ValueError(f"{name} in {where}: expected a finite value >= 0, got {v!r}")
        return
    if array_shape is None:
        raise TypeError(
            f"{name} in {where}: expected a Python {'int' if integer else 'float'} (static), "
            f"got {type(v).__name__}"
        )
    shp = tuple(np.shape(v))
    if shp not in ((), array_shape):
        raise ValueError(
            f"{name} in {where}: expected a scalar or shape {_checks.shape_str(array_shape)}, "
            f"got shape {_checks.shape_str(shp)}"
        )
    dt = v.dtype if hasattr(v, "dtype") else np.asarray(v).dtype
    if integer and not (np.issubdtype(dt, np.integer) and dt != np.bool_):
        raise TypeError(f"{name} in {where}: expected integers, got dtype {dt}")
    if not integer and not np.issubdtype(dt, np.floating):
        raise TypeError(f"{name} in {where}: expected a floating-point array, got dtype {dt}")


def gripper_collision(
    points: jax.typing.ArrayLike,
    translations: jax.typing.ArrayLike,
    rotations: jax.typing.ArrayLike,
    widths: jax.typing.ArrayLike,
    depths: jax.typing.ArrayLike,
    point_mask: jax.typing.ArrayLike | None = None,
    grasp_valid: jax.typing.ArrayLike | None = None,
    height: float | jax.typing.ArrayLike = 0.02,
    finger_width: float = 0.01,
    palm_offset: float = 0.02,
    palm_thickness: float = 0.01,
    empty_thresh: int = 10,
    *,
    approach_dist: float = 0.0,
    finger_length: float | None = None,
    max_collision_points: int | jax.typing.ArrayLike = 0,
    grasp_chunk: int | None = None,
) -> GripperCollision:
    """Collision and emptiness of G grasps against P points (protocol 5.5).

    Region inequalities, strictness included, are those of graspnetAPI's
    ``collision_detection`` (module docstring). The evaluator also crops the
    scene to the grasped object's box +- 0.05 m first: pass that crop as
    ``point_mask`` (or crop beforehand) to reproduce it.

    Args:
      points: (P, 3) float, the cloud, same frame as the grasps (camera
        frame), metres. Non-finite points are ignored.
      translations: (G, 3) float, gripper origins, metres.
      rotations: (G, 3, 3) float, columns = gripper x (approach), y (jaw),
        z axes in the points' frame.
      widths: (G,) float, jaw openings, metres, used as given (the evaluator
        clips them to [0, 0.1] first: clip before calling to match it).
      depths: (G,) float, fingertip x, metres.
      point_mask: (P,) bool or None; False points are ignored.
      grasp_valid: (G,) bool or None; invalid grasps (and grasps with any
        non-finite translation/rotation/width/depth/height) get
        collision = empty = False and counts 0.
      height: finger extent along z, metres: a float or a (G,) array
        (the evaluator always uses 0.02; graspnet-baseline's detector uses
        each grasp's height).
      finger_width: finger thickness along y, metres (Python float).
      palm_offset: the palm's inner face is at x = -palm_offset, metres.
      palm_thickness: palm extent along x, metres.
      empty_thresh: int; a grasp is empty with fewer inner points than this.
      approach_dist: extend the palm box backwards by this (metres, >= 0).
      finger_length: if given (metres), the palm's inner face is at
        x = depth - finger_length per grasp and ``palm_offset`` is unused.
      max_collision_points: int or (G,) int; collision = more finger + palm
        points than this.
      grasp_chunk: static; None computes all pairs in one fused pass,
        an int maps over chunks of that many grasps (bounds memory when a
        backend cannot fuse the pass).

    Defaults are the protocol's gripper (``jaxgrasp.grasp.GRIPPER``).

    Returns:
      ``GripperCollision`` of (G,) arrays. P = 0 (or all points masked):
      counts 0, so every valid grasp is empty and none collides. G = 0:
      empty (0,) arrays.

    Jitted internally. The geometry and thresholds are Python numbers and
    static (each new value compiles once; no per-call host-to-device
    transfers); ``height`` and ``max_collision_points`` may instead be
    arrays, which are traced. jit- and vmap-compatible (e.g. vmap over
    frames). Wrong ranks/shapes raise ``ValueError``; non-float arrays,
    non-int counts or traced geometry ``TypeError``; negative or non-finite
    scalar geometry ``ValueError`` (array heights are not value-checked: a
    non-finite one makes its grasp invalid).
    """
    where = "gripper_collision"
    points, translations, rotations, widths, depths, point_mask, grasp_valid = (
        a if a is None or hasattr(a, "dtype") else np.asarray(a)
        for a in (points, translations, rotations, widths, depths, point_mask, grasp_valid))
    for name, x, what in (("points", points, "(P, 3)"), ("translations", translations, "(G, 3)")):
        shape = tuple(np.shape(x))
        if len(shape) != 2 or shape[1] != 3:
            raise ValueError(f"{name} in {where}: expected shape {what}, got {_checks.shape_str(shape)}")
    g = int(np.shape(translations)[0])
    p = int(np.shape(points)[0])
    expected = {"rotations": (g, 3, 3), "widths": (g,), "depths": (g,)}
    for name, x in (("rotations", rotations), ("widths", widths), ("depths", depths)):
        if tuple(np.shape(x)) != expected[name]:
            raise ValueError(
                f"{name} in {where}: expected shape {_checks.shape_str(expected[name])} (G = {g} from "
                f"translations), got {_checks.shape_str(np.shape(x))}"
            )
    for name, x in (("points", points), ("translations", translations), ("rotations", rotations),
                    ("widths", widths), ("depths", depths)):
        _checks.check_float(name, x, where)
    for name, m, n in (("point_mask", point_mask, p), ("grasp_valid", grasp_valid, g)):
        if m is None:
            continue
        if tuple(np.shape(m)) != (n,):
            raise ValueError(f"{name} in {where}: expected shape ({n},), got {_checks.shape_str(np.shape(m))}")
        mdt = m.dtype if hasattr(m, "dtype") else np.asarray(m).dtype
        if mdt != np.bool_:
            raise TypeError(f"{name} in {where}: expected a bool array, got dtype {mdt}")
    _check_scalar("height", height, where, array_shape=(g,))
    for name, v in (("finger_width", finger_width), ("palm_offset", palm_offset),
                    ("palm_thickness", palm_thickness), ("approach_dist", approach_dist)):
        _check_scalar(name, v, where)
    if finger_length is not None:
        _check_scalar("finger_length", finger_length, where)
    _check_scalar("empty_thresh", empty_thresh, where, integer=True)
    _check_scalar("max_collision_points", max_collision_points, where, integer=True, array_shape=(g,))
    if grasp_chunk is not None and (isinstance(grasp_chunk, bool) or int(grasp_chunk) != grasp_chunk
                                    or grasp_chunk < 1):
        raise ValueError(f"grasp_chunk in {where}: expected a positive int or None, got {grasp_chunk!r}")

    if g == 0:
        z = jnp.zeros((0,), jnp.int32)
        return GripperCollision(jnp.zeros((0,), bool), jnp.zeros((0,), bool), z, z, z)

    def static_or_array(v, cast):
        # Python / numpy scalars are static; arrays (and tracers) are traced.
        return (cast(v), None) if _is_scalar(v) else (None, jnp.asarray(v))

    h_static, h_arr = static_or_array(height, float)
    m_static, m_arr = static_or_array(max_collision_points, lambda v: min(int(v), 2**31 - 1))
    return _impl(
        points, translations, rotations, widths, depths, point_mask, grasp_valid, h_arr, m_arr,
        height=h_static, finger_width=float(finger_width), palm_offset=float(palm_offset),
        palm_thickness=float(palm_thickness), approach_dist=float(approach_dist),
        finger_length=None if finger_length is None else float(finger_length), empty_thresh=min(int(empty_thresh), 2**31 - 1),
        max_collision_points=m_static, grasp_chunk=None if grasp_chunk is None else int(grasp_chunk),
    )


def collision_of_grasps(points: jax.typing.ArrayLike, grasps: Any, point_mask: jax.typing.ArrayLike | None = None,
                        **kwargs: Any) -> GripperCollision:
    """``gripper_collision`` of any object with ``translation`` (G, 3),
    ``rotation`` (G, 3, 3), ``width`` (G,), ``depth`` (G,) and ``valid`` (G,)
    attributes (e.g. one frame's ``jaxgrasp.grasp.Grasps``). The grasps'
    ``height`` is NOT used (the evaluator uses 0.02); pass
    ``height=grasps.height`` for graspnet-baseline's behaviour. Widths are
    used as given (clip them first to match the evaluator)."""
    return gripper_collision(points, grasps.translation, grasps.rotation, grasps.width, grasps.depth,
                             point_mask, grasps.valid, **kwargs)
