"""The GraspNet-1Billion AP protocol, per frame, in JAX.

What graspnetAPI v1.2.11 does (``graspnet_eval.GraspNetEval.eval_scene`` and
``utils/eval_utils.eval_grasp`` / ``collision_detection`` /
``get_grasp_score``; ``shared/docs/graspnet-protocol.md`` section 5) and how it
is done here:

1. Widths clipped to [0, 0.1] m (``eval_scene``: ``< 0 -> 0``, ``> 0.1 -> 0.1``).
2. Greedy NMS, 0.03 m AND 30 deg (``GraspGroup.nms``): ``kernels.nms.grasp_nms``.
3. Each grasp goes to the object of the nearest posed model point
   (``compute_closest_points(translations, scene)``: argmin of the Euclidean
   distance over all objects' points concatenated in object order, no cap).
   Model points are the vertices of ``nontextured.ply`` voxel-downsampled at
   0.008 m (``voxel_sample_points`` = open3d ``voxel_down_sample``; jaxgrasp's
   ``GraspNetRoot.load_model_points(id, 0.008)``). Here: exact brute-force
   argmin in blocks of grasps (first index on ties, like ``np.argmin``).
4. The 10 best grasps per object, then those scoring at least the 50th best
   score of that union. Since only the 50 best of the frame enter the
   precision table (step 7), this keeps exactly the 50 best of the union
   (ties: lower input index first; the reference's ``np.argsort`` order among
   equal scores is unspecified, and with ties at the 50th score it keeps more
   than 50 rows but scores only 50 of them).
5. Collision / emptiness against all posed model points plus the table grid
   (``create_table_points(1.0, 1.0, 0.05, dx=-0.5, dy=-0.5, dz=-0.05,
   grid_size=0.008)`` in the table frame: 125 x 125 x 6 points with
   ``np.linspace``, moved to the camera frame by ``inv(T_table_from_cam)``),
   cropped per grasp to its object's posed-point box +- 0.05 m (strict), then
   ``kernels.collision.gripper_collision`` with the protocol gripper
   (height 0.02, finger 0.01, palm at x = -0.02, 10 points for non-empty).
6. Force closure of the rest: a swappable ``score_fn`` (see ``mesh_score_fn``,
   the default: jaw contacts by exact ray casting on the model triangles) that
   returns the smallest friction bin of {0.2, ..., 1.2} that holds, or -1.
   The reference scores it with dex-net on the SDF (see the protocol notes).
7. ``precision[k, f] = #{i <= k : 0 < s_i <= mu_f} / k`` over the kept grasps
   sorted by predicted score, k = 1..50; missing grasps count as failures.

AP (``eval_seen`` etc.): ``np.mean`` of the stacked (scenes, 256, 50, 6)
tables; AP_0.8 / AP_0.4 are the same mean over the mu = 0.8 / 0.4 columns.

Jitted pieces (fixed shapes): selection (clip + NMS + assignment + top-10 +
top-50) and collision in one call, then force closure, then precision. Grasp
count (>= 64), object count (>= 16), model points and the table points near
the objects (>= 4096 each) are padded to powers of two (masked), so the
frames of a scene, and scenes of a split, share a handful of compilations.
The default force-closure step is one jitted ray cast per frame for all
objects, each on its own grasps only, against meshes prepared once per scene
(``mesh_score_fn``). ``eval_scene`` keeps each object's model points,
triangles and SDF (and the scene's scorer, with its prepared meshes on the
device) in memory across calls.
Speed: ``bench/bench_eval.py``.
"""

from __future__ import annotations

import collections
import functools
import os
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _checks
from jaxgrasp.grasp import GRASP_ARRAY_LEN, load_dump
from jaxgrasp.kernels.collision import gripper_collision
from jaxgrasp.kernels import contacts
from jaxgrasp.kernels import mesh as mesh_kernels
from jaxgrasp.kernels.nms import grasp_nms

__all__ = [
    "MU_BINS",
    "FrameResult",
    "ScoreFn",
    "table_points",
    "mesh_score_fn",
    "precision_table",
    "eval_frame",
    "eval_scene",
    "ap_summary",
]

MU_BINS = (0.2, 0.4, 0.6, 0.8, 1.0, 1.2)
"""Friction coefficients of the precision table's columns (graspnet_eval.py
``list_coe_of_friction``)."""

TOP_K = 50
PER_OBJECT = 10
MAX_WIDTH = 0.1
NMS_TRANSLATION = 0.03
NMS_ROTATION_DEG = 30.0
CROP_MARGIN = 0.05
TABLE_GRID = 0.008
_BLOCK = 256  # grasps per block of the nearest-point search
_MU_TOL = 1e-6  # score <= mu_f with float32 bin values

ScoreFn = Callable[[np.ndarray, np.ndarray], Any]
"""``score_fn(grasps_obj (M, 17) float32, object_index (M,) int32) -> (M,) float``:
each row in the model frame of object ``object_index[i]`` (rows with index -1
are padding: return anything there). Returns the smallest holding friction
bin of ``MU_BINS`` or -1 (no force closure, no contacts)."""


class FrameResult(NamedTuple):
    """What ``eval_frame`` returns (numpy arrays, M = top_k = 50 slots).

    Attributes:
      precision: (M, 6) float32, precision[k - 1, f] at k = 1..M, mu_f = MU_BINS[f].
      scores: (M,) float32, per kept grasp: -1 (collision, empty or no force
        closure) or its friction bin mu; -1 on padded slots too.
      grasps: (M, 17) float32, the kept grasps (width clipped), camera frame,
        by descending predicted score; zeros on padded slots.
      object_index: (M,) int32, index (into the frame's K objects) of the
        object each kept grasp is assigned to; -1 on padded slots.
      valid: (M,) bool, True for the ``num_kept`` leading slots.
      collision: (M,) bool, a finger or the palm hits a point (False if padded).
      empty: (M,) bool, fewer than 10 points between the jaws (False if padded).
      num_kept: int, grasps kept by step 4 (<= M).
    """

    precision: np.ndarray
    scores: np.ndarray
    grasps: np.ndarray
    object_index: np.ndarray
    valid: np.ndarray
    collision: np.ndarray
    empty: np.ndarray
    num_kept: int


# ---------------------------------------------------------------------------
# fixed geometry
# ---------------------------------------------------------------------------


def table_points(grid_size: float = TABLE_GRID) -> np.ndarray:
    """The evaluator's table point grid, table frame (z up, top at z = 0), metres.

    graspnetAPI ``create_table_points(1.0, 1.0, 0.05, dx=-0.5, dy=-0.5,
    dz=-0.05, grid_size)``: ``np.linspace(0, l, int(l / grid_size))`` per axis,
    meshgrid ('xy'), shifted; x, y in [-0.5, 0.5], z in [-0.05, 0].

    Returns (125 * 125 * 6, 3) float64 for the default 0.008 m. ValueError for
    a non-positive or non-finite grid size.
    """
    if not (isinstance(grid_size, (int, float, np.number)) and np.isfinite(grid_size) and 0 < grid_size <= 0.05):
        raise ValueError(f"table_points: expected 0 < grid_size <= 0.05 (m), got {grid_size!r}")
    return _table_points(float(grid_size)).copy()


@functools.lru_cache(maxsize=4)
def _table_grid(grid_size: float) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``table_points`` as its (ny, nx, nz, 3) grid ('xy' meshgrid) and the x, y, z axes (read-only)."""
    pts = _table_points(grid_size)
    n = int(1.0 / grid_size)
    grid = pts.reshape(n, n, int(0.05 / grid_size), 3)
    axes = (grid[0, :, 0, 0].copy(), grid[:, 0, 0, 1].copy(), grid[0, 0, :, 2].copy())
    for a in axes:
        a.setflags(write=False)
    return grid, axes


@functools.lru_cache(maxsize=4)
def _table_points(grid_size: float) -> np.ndarray:
    xs = np.linspace(0, 1.0, int(1.0 / grid_size)) - 0.5
    ys = np.linspace(0, 1.0, int(1.0 / grid_size)) - 0.5
    zs = np.linspace(0, 0.05, int(0.05 / grid_size)) - 0.05
    x, y, z = np.meshgrid(xs, ys, zs, indexing="xy")
    out = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    out.setflags(write=False)
    return out


# ---------------------------------------------------------------------------
# jitted stages
# ---------------------------------------------------------------------------


def _nearest(t, pts, valid):
    """(N,) index of the nearest valid point of ``pts`` (Q, 3) to each t (N, 3)."""
    n = t.shape[0]
    nb = -(-n // _BLOCK)
    tp = jnp.pad(t, ((0, nb * _BLOCK - n), (0, 0))).reshape(nb, _BLOCK, 3)

    def block(tb):
        d = tb[:, None, :] - pts[None, :, :]
        d2 = jnp.sum(d * d, axis=-1)
        d2 = jnp.where(valid[None, :], d2, jnp.inf)
        return jnp.argmin(d2, axis=-1)

    return jax.lax.map(block, tp).reshape(-1)[:n]


@functools.partial(jax.jit, static_argnames=("num_objects", "top_k", "per_object"))
def _select(arr, valid, model_pts, model_obj, model_valid, *, num_objects, top_k, per_object):
    n = arr.shape[0]
    arr = arr.at[:, 1].set(jnp.clip(arr[:, 1], 0.0, MAX_WIDTH))
    s = arr[:, 0]
    rot = arr[:, 4:13].reshape(n, 3, 3)
    t = arr[:, 13:16]
    valid = valid & jnp.all(jnp.isfinite(arr), axis=1)
    keep = grasp_nms(t, rot, s, valid, NMS_TRANSLATION, NMS_ROTATION_DEG)
    obj = model_obj[_nearest(t, model_pts, model_valid)]
    obj = jnp.where(jnp.any(model_valid), obj, -1)
    keep = keep & (obj >= 0)
    # descending score, kept first, ties -> lower index first (stable)
    order = jnp.lexsort((jnp.where(keep, -s, 0.0), ~keep))
    sk, so = keep[order], obj[order]
    onehot = (so[:, None] == jnp.arange(num_objects)[None, :]) & sk[:, None]
    rank = jnp.cumsum(onehot, axis=0) - 1
    rank = jnp.take_along_axis(rank, jnp.clip(so, 0, num_objects - 1)[:, None], axis=1)[:, 0]
    top = sk & (rank < per_object)
    pos = jnp.cumsum(top) - 1
    final = top & (pos < top_k)
    slot = jnp.where(final, pos, top_k)
    idx = jnp.zeros((top_k,), jnp.int32).at[slot].set(order.astype(jnp.int32), mode="drop")
    count = jnp.sum(final)
    kvalid = jnp.arange(top_k) < count
    kept = jnp.where(kvalid[:, None], arr[idx], 0.0)
    kobj = jnp.where(kvalid, obj[idx], -1).astype(jnp.int32)
    return kept, kobj, kvalid, count


@jax.jit
def _collide(kept, kobj, kvalid, scene, scene_valid, boxes):
    m = kept.shape[0]
    box = boxes[jnp.clip(kobj, 0, boxes.shape[0] - 1)]  # (M, 2, 3)
    lo = box[:, 0] - CROP_MARGIN
    hi = box[:, 1] + CROP_MARGIN
    crop = jnp.all((scene[None] > lo[:, None]) & (scene[None] < hi[:, None]), axis=-1) & scene_valid[None]
    rot = kept[:, 4:13].reshape(m, 3, 3)

    def one(t, r, w, d, mask, v):
        c = gripper_collision(scene, t[None], r[None], w[None], d[None], point_mask=mask, grasp_valid=v[None])
        return c.collision[0], c.empty[0]

    return jax.vmap(one)(kept[:, 13:16], rot, kept[:, 1], kept[:, 3], crop, kvalid)


@functools.partial(jax.jit, static_argnames=("num_objects", "top_k", "per_object"))
def _select_collide(arr, valid, scene, model_obj, scene_valid, boxes, *, num_objects, top_k, per_object):
    """``_select`` then ``_collide`` in one call; ``scene`` = the model points (first
    ``model_obj.shape[0]`` rows) then the table points."""
    q = model_obj.shape[0]
    kept, kobj, kvalid, count = _select.__wrapped__(arr, valid, scene[:q], model_obj, scene_valid[:q],
                                                    num_objects=num_objects, top_k=top_k, per_object=per_object)
    coll, empty = _collide.__wrapped__(kept, kobj, kvalid, scene, scene_valid, boxes)
    return kept, kobj, kvalid, count, coll, empty


@functools.partial(jax.jit, static_argnames=("mu_bins",))
def _precision(scores, valid, *, mu_bins):
    mu = jnp.asarray(mu_bins, jnp.float32)
    hit = valid[:, None] & (scores[:, None] > 0) & (scores[:, None] <= mu[None, :] + _MU_TOL)
    k = jnp.arange(1, scores.shape[0] + 1, dtype=jnp.float32)
    return jnp.cumsum(hit.astype(jnp.float32), axis=0) / k[:, None]


def precision_table(scores: Any, valid: Any | None = None, mu_bins: Sequence[float] = MU_BINS) -> np.ndarray:
    """Step 7: the (M, len(mu_bins)) precision table of one frame.

    Args:
      scores: (M,) float, the kept grasps' protocol scores (-1 or a friction
        bin) in descending order of PREDICTED score.
      valid: (M,) bool or None (all valid); invalid slots count as failures.
      mu_bins: the columns' friction coefficients.

    Returns:
      (M, F) float32, ``[k - 1, f] = #{i < k, valid, 0 < s_i <= mu_f} / k``.
      ValueError for a wrong shape, TypeError for a non-float array.
    """
    scores = _checks.as_array(scores)
    _checks.check_ndim("scores", scores, 1, "(M,)", "precision_table")
    _checks.check_float("scores", scores, "precision_table")
    valid = np.ones(scores.shape, bool) if valid is None else np.asarray(valid)
    if valid.shape != scores.shape or valid.dtype != np.bool_:
        raise ValueError(f"valid in precision_table: expected a bool array of shape {scores.shape}, got "
                         f"{valid.dtype} {valid.shape}")
    if scores.shape[0] == 0:
        return np.zeros((0, len(mu_bins)), np.float32)
    return np.asarray(_precision(jnp.asarray(scores, jnp.float32), jnp.asarray(valid),
                                 mu_bins=tuple(float(m) for m in mu_bins)))


# ---------------------------------------------------------------------------
# force closure on the exact mesh (default score_fn)
# ---------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("mu_bins", "face_chunk"))
def _mesh_mu(tri, face_mask, grasps, *, mu_bins, face_chunk=None):
    """(M,) smallest holding mu bin or -1 for object-frame (M, 17) grasps on one mesh:
    ``kernels.contacts`` (the same contacts and force closure as the dense labels).
    The unprepared one-mesh form of ``_mesh_mu_batched`` (its reference in the tests)."""
    m = grasps.shape[0]
    rot = grasps[:, 4:13].reshape(m, 3, 3)
    jc = contacts.jaw_contacts(tri, grasps[:, 13:16], rot, grasps[:, 3], face_mask=face_mask, widths=grasps[:, 1],
                               face_chunk=face_chunk)
    return contacts.force_closure_mu(jc.p1, jc.p2, jc.n1, jc.n2, jc.valid, mu_bins=mu_bins).mu


def _default_face_chunk() -> int | None:
    # faces per culling chunk of ray_mesh_intersect: on CPU 1024 is ~5x faster than the kernel's
    # default (32) on 10^4-10^5-face models (bench/bench_eval.py); elsewhere the kernel's default
    return 1024 if jax.default_backend() == "cpu" else None


def _row_bucket(n: int) -> int:
    # >= 16: the protocol keeps at most 10 grasps an object, so one compilation per face bucket
    return max(16, 1 << max(0, int(n) - 1).bit_length())


def mesh_score_fn(triangles: Sequence[Any] | Any, face_mask: Any | None = None,
                  mu_bins: Sequence[float] = MU_BINS, *, face_chunk: int | None = None,
                  ray_method: str | None = None) -> ScoreFn:
    """The default force-closure step: exact jaw contacts on the model meshes.

    For a grasp (model frame of its object) with origin t, rotation R, depth
    d and width w, the jaw line passes through ``c = t + d R[:, 0]`` along
    ``y = R[:, 1]``; jaw 1 starts at ``c - (w/2) y`` and travels along +y at
    most w/2 (to the centre), jaw 2 mirrored; the contact is the first
    triangle hit (``kernels.contacts.jaw_contacts``, ray casting), its normal the unit
    face normal. A jaw whose first face is not an entering one (normal along
    its travel: the jaw started inside the solid) or that meets nothing gives
    no contact, and the grasp scores -1. With ``u`` the unit vector between
    the contacts and ``alpha_i = arccos(|n_i . u|)`` (dex-net's
    ``force_closure`` with ``use_abs_value=True``), the grasp holds at mu when
    ``alpha_i <= atan(mu)`` for both; the score is the smallest such bin.

    Args:
      triangles: a list of K (F_k, 3, 3) float arrays (object k's triangles,
        model frame, metres, outward winding), or one (K, F, 3, 3) array
        with ``face_mask`` (K, F) bool.
      face_mask: None or (K, F) bool (only with the stacked form).
      mu_bins: increasing friction bins.
      face_chunk: faces per culling chunk of ``kernels.mesh.ray_mesh_intersect``
        (a speed knob; the contacts do not depend on it); None: 1024 on CPU,
        the kernel's default elsewhere.
      ray_method: ``kernels.mesh.ray_mesh_intersect_batched``'s ``method``
        ("loop" / "dense"; None: ``$JAXGRASP_RAY_METHOD`` when set, else loop on
        CPU, dense elsewhere; the variable reaches the evaluations that the
        trainer and ``python -m jaxgrasp.evaluate`` run). A speed knob: both give
        the same contacts.

    Returns:
      ``score_fn(grasps_obj (M, 17), object_index (M,)) -> (M,) float32``
      (numpy). The meshes are prepared here once (``kernels.mesh.prepare_ray_mesh``:
      each padded to a power-of-two face count >= 1024, masked, its chunk
      boxes and per-face constants computed) and kept on the device, stacked
      (K padded to a power of two with empty meshes). Each call is one jitted
      cast for all objects (``kernels.mesh.ray_mesh_intersect_batched``: the
      culling loop on CPU, the dense form elsewhere), object k's rows only in
      its slot (padded by repeating its first row to a power of two >= 16):
      one upload of the rows, one download of the scores. Bit-identical to one
      ``kernels.contacts.jaw_contacts`` cast per object (``_mesh_mu``).
      ValueError for bad shapes, TypeError for non-float triangles.
    """
    where = "mesh_score_fn"
    if isinstance(triangles, (list, tuple)):
        tris = [_checks.as_array(t) for t in triangles]
        masks = [None] * len(tris)
        if face_mask is not None:
            raise ValueError(f"face_mask in {where}: give it only with a stacked (K, F, 3, 3) triangles array")
    else:
        arr = _checks.as_array(triangles)
        if arr.ndim != 4 or arr.shape[2:] != (3, 3):
            raise ValueError(f"triangles in {where}: expected a list of (F, 3, 3) arrays or a (K, F, 3, 3) array, "
                             f"got shape {_checks.shape_str(arr.shape)}")
        tris = [arr[k] for k in range(arr.shape[0])]
        if face_mask is None:
            masks = [None] * len(tris)
        else:
            fm = np.asarray(face_mask)
            if fm.shape != arr.shape[:2] or fm.dtype != np.bool_:
                raise ValueError(f"face_mask in {where}: expected bool {arr.shape[:2]}, got {fm.dtype} {fm.shape}")
            masks = [fm[k] for k in range(fm.shape[0])]
    for k, t in enumerate(tris):
        if t.ndim != 3 or t.shape[1:] != (3, 3) or t.shape[0] == 0:
            raise ValueError(f"triangles[{k}] in {where}: expected shape (F, 3, 3) with F >= 1, got "
                             f"{_checks.shape_str(t.shape)}")
        _checks.check_float(f"triangles[{k}]", t, where)
        _checks.check_finite(f"triangles[{k}]", t, where)
    bins = tuple(float(m) for m in mu_bins)
    if list(bins) != sorted(bins) or not bins:
        raise ValueError(f"mu_bins in {where}: expected increasing values, got {bins}")
    if ray_method is None:
        ray_method = os.environ.get("JAXGRASP_RAY_METHOD") or None
    if ray_method not in (None, "loop", "dense"):
        raise ValueError(f"ray_method in {where} (or $JAXGRASP_RAY_METHOD): expected 'loop', 'dense' or None, "
                         f"got {ray_method!r}")
    method = ray_method or ("loop" if jax.default_backend() == "cpu" else "dense")
    fc = _default_face_chunk() if face_chunk is None else int(face_chunk)
    # prepared once here, kept on the device: each mesh padded to a power-of-two face count (>= 1024,
    # masked) and cut into its ray-casting chunks, the K meshes stacked (K padded to a power of two
    # with empty meshes) so that a frame is one jitted call and scenes share compilations
    kc = 1 << max(0, len(tris) - 1).bit_length()
    fmax = max(max(1024, 1 << (t.shape[0] - 1).bit_length()) for t in tris)
    tri_all = np.zeros((kc, fmax, 3, 3), np.float32)
    mask_all = np.zeros((kc, fmax), bool)
    for k, (t, m) in enumerate(zip(tris, masks)):
        tri_all[k, :t.shape[0]] = np.asarray(t, np.float32)
        mask_all[k, :t.shape[0]] = True if m is None else np.asarray(m)
    # one jitted preparation for all K (a padded mesh's trailing all-masked chunks are empty, so
    # each slot equals that mesh prepared alone at its own power-of-two face count)
    stacked = mesh_kernels.prepare_ray_mesh(tri_all, mask_all, face_chunk=fc)
    tri_dev = jnp.asarray(tri_all)
    nk = len(tris)

    def score_fn(grasps_obj, object_index):
        g = np.asarray(grasps_obj, np.float32)
        oi = np.asarray(object_index)
        out = np.full((g.shape[0],), -1.0, np.float32)
        objs = np.unique(oi[oi >= 0]).tolist()
        if not objs:
            return out
        if objs[-1] >= nk:
            raise ValueError(f"score_fn: object index {objs[-1]} but only {nk} meshes were given")
        # each object's rows (a ray cast's cost grows with the rows of its block; rows are independent),
        # padded by repeating its first one to a bucketed count; all objects in one call
        rows = [np.flatnonzero(oi == k) for k in range(nk)]
        r = _row_bucket(max(len(x) for x in rows))
        sub = np.zeros((kc, r, g.shape[1]), np.float32)
        active = np.zeros((kc,), bool)
        for k in objs:
            x = rows[k]
            sub[k] = g[np.concatenate([x, np.full(r - len(x), x[0])])]
            active[k] = True
        mu = np.asarray(_mesh_mu_batched(stacked, tri_dev, jnp.asarray(sub), jnp.asarray(active), mu_bins=bins,
                                         method=method))
        for k in objs:
            out[rows[k]] = mu[k, :len(rows[k])]
        return out

    return score_fn


@functools.partial(jax.jit, static_argnames=("mu_bins", "method"))
def _mesh_mu_batched(meshes, tris, grasps, active, *, mu_bins, method):
    """(K, R) smallest holding mu bin or -1 for object-frame grasps (K, R, 17), row k on
    prepared mesh k (``tris`` (K, F, 3, 3) its padded triangles): ``_mesh_mu`` (the jaw
    contacts of ``kernels.contacts.jaw_contacts``, by its own ray and contact helpers) for all
    objects in one call."""
    kk, r = grasps.shape[:2]
    rot = grasps[..., 4:13].reshape(kk, r, 3, 3)
    half = jax.vmap(contacts._width_travel)(grasps[..., 1])  # (K, R, 1)
    origins, dirs, c = jax.vmap(contacts._jaw_rays)(grasps[..., 13:16], rot, grasps[..., 3], half)  # (K, 2R, 3)
    ray = mesh_kernels.ray_mesh_intersect_batched(origins, dirs, meshes, active, t_min=0.0, t_max=1.0, method=method)
    jc = jax.vmap(contacts._contacts_from_hits)(tris, origins, dirs, c, half, ray.hit, ray.t, ray.face)
    flat = [x.reshape(kk * r, *x.shape[2:]) for x in (jc.p1, jc.p2, jc.n1, jc.n2, jc.valid)]
    mu = contacts.force_closure_mu(*flat, mu_bins=mu_bins).mu
    return mu.reshape(kk, r)


# ---------------------------------------------------------------------------
# frame
# ---------------------------------------------------------------------------


def _pad_models(model_points, model_mask, where):
    if isinstance(model_points, (list, tuple)):
        if model_mask is not None:
            raise ValueError(f"model_mask in {where}: give it only with a padded (K, P, 3) model_points array")
        pts = [np.asarray(p) for p in model_points]
        for k, p in enumerate(pts):
            if p.ndim != 2 or p.shape[1] != 3:
                raise ValueError(f"model_points[{k}] in {where}: expected shape (P, 3), got {_checks.shape_str(p.shape)}")
            _checks.check_float(f"model_points[{k}]", p, where)
        k = len(pts)
        cap = max([len(p) for p in pts] + [1])
        out = np.zeros((k, cap, 3), np.float64)
        mask = np.zeros((k, cap), bool)
        for i, p in enumerate(pts):
            out[i, :len(p)] = p
            mask[i, :len(p)] = True
    else:
        out = np.asarray(model_points)
        if out.ndim != 3 or out.shape[2] != 3:
            raise ValueError(f"model_points in {where}: expected a list of (P, 3) arrays or a (K, P, 3) array, got "
                             f"shape {_checks.shape_str(out.shape)}")
        _checks.check_float("model_points", out, where)
        if model_mask is None:
            mask = np.ones(out.shape[:2], bool)
        else:
            mask = np.asarray(model_mask)
            if mask.shape != out.shape[:2] or mask.dtype != np.bool_:
                raise ValueError(f"model_mask in {where}: expected bool {out.shape[:2]}, got {mask.dtype} {mask.shape}")
    if not np.all(np.isfinite(out[mask])):
        raise ValueError(f"model_points in {where}: expected finite values, got NaN or inf")
    if out.shape[0] == 0:
        raise ValueError(f"model_points in {where}: expected at least one object, got none")
    empty = np.flatnonzero(~mask.any(axis=1))
    if len(empty):
        raise ValueError(f"model_points in {where}: object {int(empty[0])} has no points")
    return out, mask


def _bucket(n: int) -> int:
    return max(64, 1 << max(0, (n - 1).bit_length()))


def _obj_bucket(k: int) -> int:
    return max(16, 1 << max(0, (k - 1).bit_length()))


def _point_bucket(q: int) -> int:
    return max(4096, 1 << max(0, (q - 1).bit_length()))


def _empty_result(top_k: int, nbins: int) -> FrameResult:
    return FrameResult(np.zeros((top_k, nbins), np.float32), np.full((top_k,), -1.0, np.float32),
                       np.zeros((top_k, GRASP_ARRAY_LEN), np.float32), np.full((top_k,), -1, np.int32),
                       np.zeros((top_k,), bool), np.zeros((top_k,), bool), np.zeros((top_k,), bool), 0)


def eval_frame(
    grasps: Any,
    model_points: Sequence[Any] | Any,
    triangles: Sequence[Any] | Any | None,
    poses: Any,
    T_table_from_cam: Any,  # noqa: N803
    *,
    model_mask: Any | None = None,
    face_mask: Any | None = None,
    score_fn: ScoreFn | None = None,
    top_k: int = TOP_K,
    per_object: int = PER_OBJECT,
    mu_bins: Sequence[float] = MU_BINS,
) -> FrameResult:
    """Score one frame's predicted grasps with the GraspNet protocol (module docstring).

    Args:
      grasps: (N, 17) float GraspNet records, camera frame, metres
        (``jaxgrasp.grasp``). N = 0 gives an all-zero precision table.
      model_points: the frame's K objects' model points, model frame, metres
        (``GraspNetRoot.load_model_points(id, 0.008)``): a list of (P_k, 3)
        arrays, or a padded (K, P, 3) array with ``model_mask`` (K, P) bool.
      triangles: the objects' meshes for the default force closure (see
        ``mesh_score_fn``): a list of K (F_k, 3, 3) arrays, model frame, or
        (K, F, 3, 3) with ``face_mask``; unused (may be None) when
        ``score_fn`` is given.
      poses: (K, 4, 4) float, T_cam_from_obj, metres.
      T_table_from_cam: (4, 4) float (``cam0_wrt_table @ camera_poses[ann]``).
      score_fn: the force-closure step (``ScoreFn``); None uses
        ``mesh_score_fn(triangles, face_mask, mu_bins)``.
      top_k, per_object: 50 and 10 in the protocol.
      mu_bins: the precision table's friction columns.

    Returns:
      ``FrameResult`` (numpy; shapes (top_k, ...)).

    Raises ValueError for wrong shapes, non-finite inputs, K = 0, an object
    without points, or K mismatches; TypeError for non-float arrays.
    """
    where = "eval_frame"
    g = _checks.as_array(grasps)
    if g.ndim != 2 or g.shape[1] != GRASP_ARRAY_LEN:
        raise ValueError(f"grasps in {where}: expected an (N, 17) grasp array, got shape {_checks.shape_str(g.shape)}")
    _checks.check_float("grasps", g, where)
    _checks.check_finite("grasps", g, where)
    pts, pmask = _pad_models(model_points, model_mask, where)
    k = pts.shape[0]
    poses = _checks.as_array(poses)
    if poses.shape != (k, 4, 4):
        raise ValueError(f"poses in {where}: expected shape ({k}, 4, 4) (K = {k} from model_points), got "
                         f"{_checks.shape_str(poses.shape)}")
    T = _checks.as_array(T_table_from_cam)  # noqa: N806
    if T.shape != (4, 4):
        raise ValueError(f"T_table_from_cam in {where}: expected shape (4, 4), got {_checks.shape_str(T.shape)}")
    for name, x in (("poses", poses), ("T_table_from_cam", T)):
        _checks.check_float(name, x, where)
        _checks.check_finite(name, x, where)
    for name, v in (("top_k", top_k), ("per_object", per_object)):
        if isinstance(v, bool) or int(v) != v or v < 1:
            raise ValueError(f"{name} in {where}: expected a positive int, got {v!r}")
    bins = tuple(float(m) for m in mu_bins)
    if score_fn is None:
        if triangles is None:
            raise ValueError(f"triangles in {where}: needed by the default force closure (or pass score_fn)")
        score_fn = mesh_score_fn(triangles, face_mask, bins)
    n = g.shape[0]
    if n == 0:
        return _empty_result(int(top_k), len(bins))

    poses = np.asarray(poses, np.float64)
    posed = np.einsum("kij,kpj->kpi", poses[:, :3, :3], pts) + poses[:, None, :3, 3]  # (K, P, 3) camera frame
    boxes = np.stack([np.where(pmask[..., None], posed, np.inf).min(1),
                      np.where(pmask[..., None], posed, -np.inf).max(1)], axis=1)  # (K, 2, 3)
    # fixed capacities (objects, model points, grasps: powers of two) so that frames, scenes and
    # splits share a handful of compilations; padding is masked (never nearest, never in a crop)
    kc, qc, nb = _obj_bucket(k), _point_bucket(k * pts.shape[1]), _bucket(n)
    flat = np.zeros((qc, 3), np.float32)
    flat[:k * pts.shape[1]] = posed.reshape(-1, 3)
    fmask = np.zeros((qc,), bool)
    fmask[:k * pts.shape[1]] = pmask.reshape(-1)
    fobj = np.zeros((qc,), np.int32)
    fobj[:k * pts.shape[1]] = np.repeat(np.arange(k, dtype=np.int32), pts.shape[1])
    boxes_p = np.zeros((kc, 2, 3), np.float32)
    boxes_p[:k] = boxes

    arr = np.zeros((nb, GRASP_ARRAY_LEN), np.float32)
    arr[:n] = np.asarray(g, np.float32)
    gvalid = np.arange(nb) < n

    T64 = np.asarray(T, np.float64)  # noqa: N806
    cam_from_table = np.linalg.inv(T64)
    # only table points that some grasp's crop (its object's box +- CROP_MARGIN, strict) can hold:
    # those in the camera-frame box around all objects, 1 mm wider (a superset, so nothing changes
    # but the work), found on the grid through that box's table-frame bounds (no pass over all
    # 93750 points: a BLAS product of that size costs ~1-30 ms here, by the load)
    lo, hi = boxes[:, 0].min(0) - CROP_MARGIN - 1e-3, boxes[:, 1].max(0) + CROP_MARGIN + 1e-3
    corners = np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), -1).reshape(-1, 3)
    ct = corners @ T64[:3, :3].T + T64[:3, 3]
    tlo, thi = ct.min(0) - 1e-6, ct.max(0) + 1e-6
    grid, axes = _table_grid(TABLE_GRID)
    sel = [np.flatnonzero((ax >= tlo[d]) & (ax <= thi[d])) for d, ax in enumerate(axes)]  # x, y, z
    table = grid[np.ix_(sel[1], sel[0], sel[2])].reshape(-1, 3)
    table = table @ cam_from_table[:3, :3].T + cam_from_table[:3, 3]
    table = table[np.all((table > lo) & (table < hi), axis=1)]
    tc = _point_bucket(len(table))
    scene = np.zeros((qc + tc, 3), np.float32)
    scene[:qc] = flat
    scene[qc:qc + len(table)] = table
    svalid = np.zeros((qc + tc,), bool)
    svalid[:qc] = fmask
    svalid[qc:qc + len(table)] = True
    kept, kobj, kvalid, count, coll, empty = _select_collide(
        jnp.asarray(arr), jnp.asarray(gvalid), jnp.asarray(scene), jnp.asarray(fobj), jnp.asarray(svalid),
        jnp.asarray(boxes_p), num_objects=kc, top_k=int(top_k), per_object=int(per_object))
    kept, kobj, kvalid, count, coll, empty = jax.device_get((kept, kobj, kvalid, count, coll, empty))

    # grasps in their object's model frame for the force-closure step
    kept_np = np.asarray(kept, np.float64)
    kobj_np = np.asarray(kobj)
    kv = np.asarray(kvalid)
    pr = poses[np.clip(kobj_np, 0, k - 1)]
    rot = kept_np[:, 4:13].reshape(-1, 3, 3)
    r_obj = np.einsum("mji,mjk->mik", pr[:, :3, :3], rot)
    t_obj = np.einsum("mji,mj->mi", pr[:, :3, :3], kept_np[:, 13:16] - pr[:, :3, 3])
    g_obj = kept_np.copy()
    g_obj[:, 4:13] = r_obj.reshape(-1, 9)
    g_obj[:, 13:16] = t_obj
    alive = kv & ~np.asarray(coll) & ~np.asarray(empty)
    sidx = np.where(alive, kobj_np, -1).astype(np.int32)
    if alive.any():
        mu = np.asarray(score_fn(g_obj.astype(np.float32), sidx), np.float32)
        if mu.shape != (int(top_k),):
            raise ValueError(f"score_fn in {where}: expected a ({top_k},) result, got shape {mu.shape}")
    else:
        mu = np.full((int(top_k),), -1.0, np.float32)
    scores = np.where(alive, mu, -1.0).astype(np.float32)
    prec = np.asarray(_precision(jnp.asarray(scores), jnp.asarray(kv), mu_bins=bins))
    return FrameResult(prec, scores, np.asarray(kept, np.float32), kobj_np.astype(np.int32), kv,
                       np.asarray(coll) & kv, np.asarray(empty) & kv, int(count))


# ---------------------------------------------------------------------------
# scene and AP
# ---------------------------------------------------------------------------

_CACHE_BYTES = 2 << 30  # per-object inputs kept across eval_scene calls (model points, triangles, SDFs)
_cache: "collections.OrderedDict[tuple, tuple[Any, int]]" = collections.OrderedDict()


def _nbytes(x: Any) -> int:
    if callable(x):  # a scorer: the arrays it closes over (device or host)
        cells = [c.cell_contents for c in (getattr(x, "__closure__", None) or ())]
        return sum(_nbytes(c) for c in cells if not callable(c))
    if isinstance(x, (list, tuple)):
        return sum(_nbytes(v) for v in x)
    if isinstance(x, dict):  # e.g. a prepared mesh's per-face constants
        return sum(_nbytes(v) for v in x.values())
    return int(getattr(x, "nbytes", 0) or 0)


def _cached(enabled: bool, path: Any, kind: str, load: Callable[[], Any]) -> Any:
    """``load()``, memoised on (kind, each path's real path, size and mtime) when ``enabled``
    (``path``: one path or a list of the files ``load`` reads); a missing file still raises
    (FileNotFoundError from ``load``). Cached numpy arrays are made read-only."""
    if not enabled:
        return load()
    paths = path if isinstance(path, list) else [path]
    try:
        key = (kind,) + tuple((os.path.realpath(q), st.st_size, st.st_mtime_ns) for q in paths
                              for st in [os.stat(q)])
    except OSError:
        return load()  # let the loader raise its own error
    hit = _cache.get(key)
    if hit is not None:
        _cache.move_to_end(key)
        return hit[0]
    val = load()
    if isinstance(val, np.ndarray):
        val.setflags(write=False)
    size = _nbytes(val)
    _cache[key] = (val, size)
    total = sum(v[1] for v in _cache.values())
    while total > _CACHE_BYTES and len(_cache) > 1:
        _, (_, sz) = _cache.popitem(last=False)
        total -= sz
    return val


def eval_scene(
    root: Any,
    dump_dir: str | os.PathLike,
    scene_id: int,
    camera: str,
    ann_ids: Sequence[int] = range(256),
    *,
    score_fn: ScoreFn | None = None,
    scorer: str = "mesh",
    top_k: int = TOP_K,
    cache: bool = True,
) -> np.ndarray:
    """Precision tables of a scene's frames (graspnetAPI ``eval_scene``).

    Reads, as the reference does: the object list of annotation 0
    (``annotations/0000.xml``) and each model's ``nontextured.ply`` vertices
    voxel-downsampled at 0.008 m; per frame the poses from
    ``annotations/%04d.xml`` (T_cam_from_obj), ``T_table_from_cam =
    cam0_wrt_table @ camera_poses[ann]``, and the grasps from
    ``<dump_dir>/scene_%04d/<camera>/%04d.npy``.

    Args:
      root: dataset root path or ``jaxgrasp.data.graspnet.GraspNetRoot``.
      dump_dir: prediction dump root.
      scene_id, camera: which scene and camera ('realsense' / 'kinect').
      ann_ids: frames to score (default all 256).
      score_fn: force-closure step; default: built from ``scorer``.
      scorer: "mesh" (``mesh_score_fn`` on the models' ``nontextured.ply``
        meshes: exact contacts and face normals) or "sdf"
        (``jaxgrasp.eval.dexnet.sdf_score_fn`` on ``textured.sdf``: dex-net's
        SDF contact search and normals, the reference toolkit's numbers).
      cache: keep each object's model points, triangles and SDF in memory
        across calls (keyed by file path, size and mtime; least recently used
        dropped beyond ``_CACHE_BYTES``), so a split's scenes that share
        objects read and voxelise each model once. False reads everything.

    Returns:
      (len(ann_ids), top_k, 6) float32.

    Raises FileNotFoundError for a missing root, model, annotation or dump
    file; ValueError for corrupt files or a frame whose object list differs
    from annotation 0's.
    """
    from jaxgrasp.data import graspnet as G
    from jaxgrasp.data import layout as L

    r = root if isinstance(root, G.GraspNetRoot) else G.GraspNetRoot(root)
    ann_ids = [int(a) for a in ann_ids]
    ids0, _, _ = G.read_annotations(L.frame_path(r.root, scene_id, camera, "annotations", 0))
    if scorer not in ("mesh", "sdf"):
        raise ValueError(f"eval_scene: scorer must be 'mesh' or 'sdf', got {scorer!r}")
    ids0_l = [int(i) for i in ids0]
    mesh_path = lambda i: L.model_path(r.root, i, "nontextured.ply")  # noqa: E731
    models = [_cached(cache, mesh_path(i), "points", lambda i=i: r.load_model_points(i, voxel_size=TABLE_GRID))
              for i in ids0_l]
    pts, pmask = _pad_models(models, None, "eval_scene")  # once per scene, not per frame
    if score_fn is None and scorer == "sdf":
        from jaxgrasp.data.sdf import read_sdf
        from jaxgrasp.eval import dexnet

        sdf_paths = [os.path.join(os.fspath(r.root), "models", "%03d" % i, "textured.sdf") for i in ids0_l]
        sdfs = lambda: [_cached(cache, q, "sdf", lambda q=q: read_sdf(q)) for q in sdf_paths]  # noqa: E731
        # the scorer itself (stacked, padded, on the device) is kept for the scene's object list
        score_fn = _cached(cache, sdf_paths, "sdf_score_fn", lambda: dexnet.sdf_score_fn(sdfs()))
    if score_fn is None:
        def tris_of(i):
            mesh = r.load_model_mesh(i)
            return np.asarray(mesh.vertices, np.float32)[np.asarray(mesh.faces)]

        tris = lambda: [_cached(cache, mesh_path(i), "triangles", lambda i=i: tris_of(i)) for i in ids0_l]  # noqa: E731
        score_fn = _cached(cache, [mesh_path(i) for i in ids0_l], "mesh_score_fn", lambda: mesh_score_fn(tris()))
    cam_poses = r.camera_poses(scene_id, camera)
    cam0 = r.cam0_wrt_table(scene_id, camera)
    out = np.zeros((len(ann_ids), int(top_k), len(MU_BINS)), np.float32)
    for j, ann in enumerate(ann_ids):
        xml = L.frame_path(r.root, scene_id, camera, "annotations", ann)
        ids, poses, _ = G.read_annotations(xml)
        if ids.tolist() != ids0.tolist():
            raise ValueError(f"eval_scene: {xml} lists objects {ids.tolist()}, annotation 0 {ids0.tolist()}")
        if ann >= len(cam_poses):
            raise ValueError(f"eval_scene: camera_poses.npy of scene {scene_id} {camera} has {len(cam_poses)} views, "
                             f"frame {ann} has none")
        grasps = load_dump(dump_dir, scene_id, camera, ann)
        res = eval_frame(grasps, pts, None, poses, cam0 @ cam_poses[ann], model_mask=pmask, score_fn=score_fn,
                         top_k=top_k)
        out[j] = res.precision
    return out


def ap_summary(precisions: Any) -> dict[str, float]:
    """AP, AP_0.8 and AP_0.4 (fractions in [0, 1]; papers print 100x).

    ``precisions``: (..., 50, 6) precision tables (any leading frames /
    scenes axes, e.g. ``eval_scene`` outputs stacked), or a list of arrays of
    that trailing shape. AP = the mean over everything (graspnetAPI
    ``eval_seen``: ``np.mean(res)``); AP_0.8 / AP_0.4 = the mean of the
    mu = 0.8 / 0.4 columns. ValueError for a wrong trailing shape or no frames.
    """
    if isinstance(precisions, (list, tuple)):
        if not precisions:
            raise ValueError("ap_summary: expected precision tables, got an empty list")
        precisions = np.concatenate([np.asarray(p, np.float64).reshape(-1, *np.shape(p)[-2:]) for p in precisions])
    p = np.asarray(precisions, np.float64)
    if p.ndim < 2 or p.shape[-1] != len(MU_BINS) or p.size == 0:
        raise ValueError(f"ap_summary: expected (..., K, {len(MU_BINS)}) precision tables, got shape "
                         f"{_checks.shape_str(p.shape)}")
    if not np.all(np.isfinite(p)):
        raise ValueError("ap_summary: precision tables hold NaN or inf")
    return {"AP": float(p.mean()), "AP_0.8": float(p[..., MU_BINS.index(0.8)].mean()),
            "AP_0.4": float(p[..., MU_BINS.index(0.4)].mean())}
