"""Parallel-jaw contacts on an exact triangle mesh and two-contact force closure.

The protocol's closing model (``shared/docs/graspnet-protocol.md`` section 5.6;
graspnetAPI's dex-net ``ParallelJawPtGrasp3D.close_fingers`` / ``find_contact``
and ``PointGraspMetrics3D.force_closure``):

- The jaw line of a grasp with origin ``t``, rotation ``R`` (columns = gripper
  x approach, y jaw axis, z) and depth ``d`` passes through the jaw centre
  ``c = t + d R[:, 0]`` along ``y = R[:, 1]``. With the gripper opened to
  ``max_width``, jaw 1 starts at ``c - (max_width / 2) y`` and travels along
  ``+y``; jaw 2 starts at ``c + (max_width / 2) y`` and travels along ``-y``;
  each travels at most ``max_width / 2`` (to the centre) and stops at its
  first contact with the surface.
- With per-grasp ``widths`` (the evaluator's closing of a given grasp) each
  jaw starts at ``c -+ (w / 2) y`` instead and travels ``w / 2``.
- Here the contact is found exactly: a ray cast against the mesh's triangles
  (``kernels.mesh.ray_mesh_intersect``, watertight, two-sided), with hits at
  travel ``s`` in ``(0, w / 2]`` (the ray direction is ``+-(w / 2) y`` and
  ``t`` in ``(0, 1]``; a start exactly on the surface does not count as a hit
  there). The contact normal is the unit
  (outward, by the mesh's winding) face normal of the face hit.
- Jaw starting inside the object (the rule chosen here, exact for a closed,
  outward-wound mesh): a jaw's first hit must be an *entering* one, outward
  normal against the travel direction (``n . dir < 0``). If the first face it
  meets faces along its travel (``n . dir >= 0``, the jaw is leaving the
  solid, so its start point is inside the object; also an exactly grazing
  face), the contact is rejected: ``inside`` is True and the grasp has no
  valid contact pair. A jaw that meets nothing within its travel has
  ``hit`` False (a miss, or a jaw deep inside that meets no face before the
  centre). Either way the grasp is not a grasp (score -1 downstream).
  (dex-net walks an SDF and would look for a later zero crossing; the exact
  rule is that a jaw cannot close from inside the material.)
- Force closure (dex-net's antipodality test with ``use_abs_value=True``):
  with ``u = (p2 - p1) / |p2 - p1|``, contact angle
  ``alpha_i = arccos(|n_i . u|)`` in [0, pi/2] (the sign of the normal is
  irrelevant); the grasp holds at friction ``mu`` when
  ``alpha_i <= atan(mu)`` for both contacts. Coincident contacts
  (``p1 == p2``) never hold. The label is the smallest bin of ``mu_bins``
  that holds, -1 when none does.

All functions are pure and jit/vmap-compatible; ``jaw_contacts`` jits itself
(``max_width`` and chunk sizes static) and calls ``ray_mesh_intersect``, whose
culling (mesh box, chunk boxes visited by entry distance) skips most faces
when the rays of a block are spatially coherent (e.g. all grasps of one grasp
point): order grasps so that neighbouring rows share a grasp point.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _checks

from .mesh import ray_mesh_intersect

__all__ = ["DEFAULT_MU_BINS", "JawContacts", "ForceClosure", "jaw_contacts", "force_closure_mu", "contact_angles"]

DEFAULT_MU_BINS = tuple(round(0.1 * k, 1) for k in range(1, 11))
"""Friction bins of the dense labels: 0.1, 0.2, ..., 1.0."""


class JawContacts(NamedTuple):
    """Per-grasp result of ``jaw_contacts`` (G grasps; all in the mesh's frame, metres).

    Attributes:
      p1, p2: (G, 3) float, contact points of jaw 1 (travelling +y) and jaw 2
        (travelling -y); the jaw centre ``c`` where there is no hit.
      s1, s2: (G,) float, travel of each jaw from its start to its contact,
        in ``(0, w / 2]`` (w = max_width or the grasp's width); +inf where there is no hit.
      n1, n2: (G, 3) float, unit outward face normals at the contacts (0
        where there is no hit).
      hit1, hit2: (G,) bool, the jaw met a face within its travel.
      inside1, inside2: (G,) bool, the jaw's first face is a leaving one
        (the jaw starts inside the object, see the module docstring).
      valid: (G,) bool, both jaws hit entering faces (``hit & ~inside`` for
        both) at distinct points: a contact pair the force-closure test can use.
      distance: (G,) float, ``|p2 - p1|`` (the jaw contact distance, metres)
        where valid, else 0.
    """

    p1: jax.Array
    p2: jax.Array
    s1: jax.Array
    s2: jax.Array
    n1: jax.Array
    n2: jax.Array
    hit1: jax.Array
    hit2: jax.Array
    inside1: jax.Array
    inside2: jax.Array
    valid: jax.Array
    distance: jax.Array


class ForceClosure(NamedTuple):
    """Per-grasp result of ``force_closure_mu`` (G grasps).

    Attributes:
      index: (G,) int32, index into ``mu_bins`` of the smallest holding bin; -1 if none.
      mu: (G,) float32, that bin's value; -1.0 if none.
      alpha: (G,) float32, ``max(alpha_1, alpha_2)`` in radians, the larger
        contact angle (pi/2 where the pair is invalid).
    """

    index: jax.Array
    mu: jax.Array
    alpha: jax.Array


def _check_static_positive(name: str, v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} in {where}: expected a positive finite Python number (static), got {v!r}")
    return float(v)


def _unit_normals(triangles: jax.Array, face: jax.Array) -> jax.Array:
    tri = triangles[jnp.maximum(face, 0)]  # (R, 3, 3)
    n = jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = jnp.linalg.norm(n, axis=-1, keepdims=True)
    return jnp.where((face >= 0)[:, None] & (ln > 0), n / jnp.where(ln > 0, ln, 1), 0)


def _jaw_rays(centers: jax.Array, rotations: jax.Array, depths: jax.Array,
              half: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The two jaws' rays of G grasps: centers (G, 3), rotations (G, 3, 3), depths (G,),
    half (G, 1) each jaw's travel (m; 0 = a zero direction, no hit). Returns origins
    (2G, 3) and directions (2G, 3) (rows: jaw 1 then jaw 2 of the same grasp side by
    side, coherent ray blocks; directions scaled to the travel, so t in (0, 1] is the
    whole travel) and the jaw-line centres c (G, 3). Same frame as the inputs."""
    g = centers.shape[0]
    c = centers + depths[:, None] * rotations[:, :, 0]
    y = rotations[:, :, 1]
    y = y / jnp.maximum(jnp.linalg.norm(y, axis=-1, keepdims=True), jnp.finfo(y.dtype).tiny)
    origins = jnp.stack([c - half * y, c + half * y], axis=1).reshape(2 * g, 3)
    dirs = jnp.stack([half * y, -half * y], axis=1).reshape(2 * g, 3)
    return origins, dirs, c


def _width_travel(widths: jax.Array) -> jax.Array:
    """(G,) per-grasp open widths -> (G, 1) jaw travel w / 2 (0 where non-positive or non-finite)."""
    return jnp.where(jnp.isfinite(widths) & (widths > 0), 0.5 * widths, 0)[:, None]


def _contacts_from_hits(triangles: jax.Array, origins: jax.Array, dirs: jax.Array, c: jax.Array, half: jax.Array,
                        hit: jax.Array, t: jax.Array, face: jax.Array) -> JawContacts:
    """``JawContacts`` of G grasps from their jaw rays (``_jaw_rays``: origins / dirs
    (2G, 3), c (G, 3), half (G, 1)) and the first hits of those rays on ``triangles``
    (F, 3, 3): hit (2G,) bool, t (2G,) ray parameter, face (2G,) int (-1 = none), as
    ``kernels.mesh.ray_mesh_intersect`` returns them."""
    g = c.shape[0]
    n = _unit_normals(triangles, face)
    entering = jnp.sum(n * dirs, axis=-1) < 0
    inside = hit & ~entering
    tt = jnp.where(hit, t, 0)
    pts = jnp.where(hit[:, None], origins + tt[:, None] * dirs, jnp.repeat(c, 2, axis=0))
    s = jnp.where(hit, tt * jnp.repeat(half[:, 0], 2), jnp.inf)
    pts, s, n, hit, inside = (a.reshape(g, 2, *a.shape[1:]) for a in (pts, s, n, hit, inside))
    p1, p2 = pts[:, 0], pts[:, 1]
    dist = jnp.linalg.norm(p2 - p1, axis=-1)
    good = hit & ~inside
    valid = good[:, 0] & good[:, 1] & (dist > 0)
    return JawContacts(p1, p2, s[:, 0], s[:, 1], n[:, 0], n[:, 1], hit[:, 0], hit[:, 1], inside[:, 0],
                       inside[:, 1], valid, jnp.where(valid, dist, 0).astype(p1.dtype))


@functools.partial(jax.jit, static_argnames=("max_width", "face_chunk", "ray_chunk"))
def _contacts_impl(triangles, centers, rotations, depths, widths, face_mask, *, max_width, face_chunk, ray_chunk):
    dt = jnp.result_type(triangles.dtype, centers.dtype, rotations.dtype, depths.dtype)
    triangles, centers, rotations, depths = (a.astype(dt) for a in (triangles, centers, rotations, depths))
    g = centers.shape[0]
    half = jnp.full((g, 1), 0.5 * max_width, dt) if widths is None else _width_travel(widths.astype(dt))
    origins, dirs, c = _jaw_rays(centers, rotations, depths, half)
    ray = ray_mesh_intersect(origins, dirs, triangles, face_mask, t_min=0.0, t_max=1.0,
                             face_chunk=face_chunk, ray_chunk=ray_chunk)
    return _contacts_from_hits(triangles, origins, dirs, c, half, ray.hit, ray.t, ray.face)


def jaw_contacts(
    triangles: jax.typing.ArrayLike,
    centers: jax.typing.ArrayLike,
    rotations: jax.typing.ArrayLike,
    depths: jax.typing.ArrayLike,
    max_width: float = 0.1,
    face_mask: jax.typing.ArrayLike | None = None,
    *,
    widths: jax.typing.ArrayLike | None = None,
    face_chunk: int | None = None,
    ray_chunk: int | None = None,
) -> JawContacts:
    """Where the two jaws of each grasp first meet the mesh (module docstring).

    Args:
      triangles: (F, 3, 3) float, the object's faces (``kernels.mesh.mesh_triangles``),
        any frame, metres; closed and outward-wound for the ``inside`` rule.
      centers: (G, 3) float, grasp origins ``t`` (the protocol's gripper origin,
        on the surface for labels), same frame, metres.
      rotations: (G, 3, 3) float, columns = gripper x (approach), y (jaw), z.
      depths: (G,) float, metres; the jaw line is at ``t + depth * R[:, 0]``.
      max_width: static positive float, the open width (m); each jaw travels
        ``max_width / 2``.
      face_mask: (F,) bool or None, False faces are ignored.
      widths: (G,) float or None: per-grasp open widths (m) instead of
        ``max_width`` (the evaluator's closing: jaws start at the grasp's own
        ``+-w/2``); a non-positive or non-finite width hits nothing.
      face_chunk, ray_chunk: static chunk sizes passed to ``ray_mesh_intersect``.

    Returns:
      ``JawContacts`` of (G, ...) arrays (dtype: the promoted float dtype).
      G = 0 gives empty arrays; a grasp with a non-finite entry hits nothing
      (``hit`` False, ``valid`` False).

    Jitted internally; jit/vmap-compatible. Wrong shapes raise ValueError,
    non-float arrays TypeError, a non-positive / non-static max_width ValueError.
    Concrete non-finite triangles raise ValueError (``ray_mesh_intersect`` would
    mask such faces; here they are refused so no object silently loses faces).
    """
    where = "jaw_contacts"
    triangles, centers, rotations, depths = (_checks.as_array(a) for a in (triangles, centers, rotations, depths))
    ts = tuple(np.shape(triangles))
    if len(ts) != 3 or ts[1:] != (3, 3):
        raise ValueError(f"triangles in {where}: expected shape (F, 3, 3), got {_checks.shape_str(ts)}")
    cs = tuple(np.shape(centers))
    if len(cs) != 2 or cs[1] != 3:
        raise ValueError(f"centers in {where}: expected shape (G, 3), got {_checks.shape_str(cs)}")
    g = cs[0]
    if tuple(np.shape(rotations)) != (g, 3, 3):
        raise ValueError(
            f"rotations in {where}: expected shape ({g}, 3, 3), got {_checks.shape_str(np.shape(rotations))}")
    if tuple(np.shape(depths)) != (g,):
        raise ValueError(f"depths in {where}: expected shape ({g},), got {_checks.shape_str(np.shape(depths))}")
    for name, a in (("triangles", triangles), ("centers", centers), ("rotations", rotations), ("depths", depths)):
        _checks.check_float(name, a, where)
    _checks.check_finite("triangles", triangles, where)
    mw = _check_static_positive("max_width", max_width, where)
    if face_mask is not None:
        face_mask = _checks.check_mask(face_mask, ts[0], "face_mask", where)
    if widths is not None:
        widths = _checks.as_array(widths)
        if tuple(np.shape(widths)) != (g,):
            raise ValueError(f"widths in {where}: expected shape ({g},), got {_checks.shape_str(np.shape(widths))}")
        _checks.check_float("widths", widths, where)
        widths = jnp.asarray(widths)
    if g == 0:
        dt = jnp.result_type(triangles.dtype, centers.dtype, rotations.dtype, depths.dtype)
        z3, z1, zb = jnp.zeros((0, 3), dt), jnp.zeros((0,), dt), jnp.zeros((0,), bool)
        return JawContacts(z3, z3, z1, z1, z3, z3, zb, zb, zb, zb, zb, z1)
    return _contacts_impl(jnp.asarray(triangles), jnp.asarray(centers), jnp.asarray(rotations), jnp.asarray(depths),
                          widths, face_mask, max_width=mw, face_chunk=face_chunk, ray_chunk=ray_chunk)


def contact_angles(p1: jax.Array, p2: jax.Array, n1: jax.Array, n2: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Contact angles (radians, [0, pi/2]) between each normal's line and the line
    joining the contacts: ``arccos(|n_i . u|)``, ``u = (p2 - p1) / |p2 - p1|``.

    p1, p2, n1, n2: (G, 3) float (normals need not be unit). Returns two (G,)
    arrays; pi/2 where ``p1 == p2`` or a normal is zero (never NaN).
    """
    d = p2 - p1
    ld = jnp.linalg.norm(d, axis=-1)
    u = d / jnp.where(ld > 0, ld, 1)[..., None]

    def ang(n):
        ln = jnp.linalg.norm(n, axis=-1)
        cos = jnp.abs(jnp.sum(n * u, axis=-1)) / jnp.where(ln > 0, ln, 1)
        cos = jnp.where((ld > 0) & (ln > 0), jnp.clip(cos, 0, 1), 0)
        return jnp.arccos(cos)

    return ang(n1), ang(n2)


def force_closure_mu(
    p1: jax.typing.ArrayLike,
    p2: jax.typing.ArrayLike,
    n1: jax.typing.ArrayLike,
    n2: jax.typing.ArrayLike,
    valid: jax.typing.ArrayLike | None = None,
    mu_bins: Sequence[float] = DEFAULT_MU_BINS,
) -> ForceClosure:
    """Smallest friction bin at which each two-contact grasp is force-closure.

    Holds at ``mu`` iff ``alpha_1 <= atan(mu)`` and ``alpha_2 <= atan(mu)``
    (``contact_angles``; dex-net's antipodal test, normals unsigned).

    Args:
      p1, p2: (G, 3) float contact points (any frame, metres).
      n1, n2: (G, 3) float contact normals (any length > 0; sign ignored).
      valid: (G,) bool or None; invalid rows give index -1, mu -1.
        (``JawContacts.valid`` is the right mask.)
      mu_bins: static, strictly increasing positive friction values.

    Returns:
      ``ForceClosure(index (G,) int32, mu (G,) float32, alpha (G,) float32)``.
      Coincident contacts or a zero normal never hold. G = 0: empty arrays.

    jit/vmap-compatible (not jitted itself). Wrong shapes ValueError,
    non-float TypeError, bad mu_bins (empty, non-increasing, non-positive,
    non-finite) ValueError.
    """
    where = "force_closure_mu"
    arrs = [_checks.as_array(a) for a in (p1, p2, n1, n2)]
    s0 = tuple(np.shape(arrs[0]))
    if len(s0) != 2 or s0[1] != 3:
        raise ValueError(f"p1 in {where}: expected shape (G, 3), got {_checks.shape_str(s0)}")
    for name, a in zip(("p1", "p2", "n1", "n2"), arrs):
        if tuple(np.shape(a)) != s0:
            raise ValueError(
                f"{name} in {where}: expected shape {_checks.shape_str(s0)}, got {_checks.shape_str(np.shape(a))}")
        _checks.check_float(name, a, where)
    g = s0[0]
    if valid is not None:
        valid = _checks.check_mask(valid, g, "valid", where)
    try:
        bins = np.asarray([float(m) for m in mu_bins], np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"mu_bins in {where}: expected a sequence of numbers, got {mu_bins!r}") from None
    if bins.size == 0 or not np.all(np.isfinite(bins)) or np.any(bins <= 0) or np.any(np.diff(bins) <= 0):
        raise ValueError(f"mu_bins in {where}: expected strictly increasing positive finite values, got {mu_bins!r}")
    a1, a2 = contact_angles(*(jnp.asarray(a) for a in arrs))
    alpha = jnp.maximum(a1, a2).astype(jnp.float32)
    ok = jnp.isfinite(alpha) & (alpha < np.float32(np.pi / 2))  # pi/2: coincident / zero normal
    if valid is not None:
        ok = ok & jnp.asarray(valid)
    limits = jnp.asarray(np.arctan(bins), jnp.float32)  # (K,)
    holds = (alpha[:, None] <= limits[None, :]) & ok[:, None]  # (G, K), monotone in k
    any_ = jnp.any(holds, axis=1)
    idx = jnp.where(any_, jnp.argmax(holds, axis=1), -1).astype(jnp.int32)
    mu = jnp.where(any_, jnp.asarray(bins, jnp.float32)[jnp.maximum(idx, 0)], -1.0).astype(jnp.float32)
    alpha = jnp.where(ok, alpha, np.float32(np.pi / 2))
    return ForceClosure(idx, mu, alpha)
