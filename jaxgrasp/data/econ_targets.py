"""Host-side, fixed-shape per-frame targets for EconomicGrasp from the economic labels.

``frame_targets`` turns one scene's ``derived.EconomicLabels`` (object frames)
and one sample's object poses (``batches.sample_frame``'s ``object_poses``,
augmentation included) into numpy arrays of static shape, which
``jaxgrasp.models.economic.assign_targets`` matches to seeds on the device.

It does what EconomicGrasp's ``utils/label_generation.py:process_grasp_labels``
does before its nearest-neighbour step: label points posed into the camera
(``transform_point_cloud(points, pose)``), view graspness re-indexed into the
camera's view lattice, each kept view's camera index (``top_view_index_trans``,
-1 for an object view that lost a tie), and the per-object camera-view
rotations ``R_pose @ rot(-v[view_inds[j]], 0)`` (``grasp_views_rot_trans``).
Unlike the reference, the per-kept-view entries (``rotations``, ``depth``,
``scores``, ``widths``, indexed by k with ``topview[p, k]``) are scattered into
dense per-camera-view arrays (indexed by view j, -1 angle = no entry), so the
device lookup is a single gather; with the 300 kept views this is the same
information (each camera view is matched by at most one k).

Shapes (L = ``capacity`` label points, V views, K = len(object_poses)):

- ``label_points`` (L, 3) float32, camera frame, metres (padding rows 0).
- ``label_mask`` (L,) bool.
- ``label_object`` (L,) int32 object slot (index into ``object_poses``; 0 on padding).
- ``label_vgraspness`` (L, V) float32 view graspness, camera view order.
- ``label_angle`` (L, V) int8: angle class 0..11 of camera view j, -1 where the
  label has no entry for that view (the reference's "no match").
- ``label_depth`` (L, V) int8: depth class 0..3, -1 as above.
- ``label_score`` (L, V) float32: ``1.1 - mu`` of the entry (0 = none).
- ``label_width`` (L, V) float32, metres.
- ``object_view_rot`` (K, V, 3, 3) float32: rotation of camera view j in the
  posed frame of object k (columns = gripper axes; improper when the sample was
  mirrored, as in the reference). Padding objects: the template rotations.

Memory: 14 V bytes per label point (L = 8192, V = 300: 34 MB a frame).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from jaxgrasp.grasp import approach_to_rotation, generate_views

from .derived import EconomicLabels, economic_in_frame

__all__ = ["frame_targets", "target_layout", "template_view_rotations"]


def template_view_rotations(num_views: int = 300) -> np.ndarray:
    """(V, 3, 3) float32 ``approach_to_rotation(-views[j], 0)`` (camera lattice); a
    read-only array computed once per V (it is needed for every frame)."""
    return _template_view_rotations(int(num_views))


@functools.lru_cache(maxsize=8)
def _template_view_rotations(num_views: int) -> np.ndarray:
    v = generate_views(num_views)
    r = np.array(approach_to_rotation(-v, np.zeros(num_views, np.float32)), np.float32)
    r.setflags(write=False)
    return r


def target_layout(capacity: int, num_views: int, num_objects: int) -> dict[str, tuple[tuple[int, ...], Any, Any]]:
    """``{key: (shape, dtype, padding value)}`` of ``frame_targets``' arrays for L = capacity,
    V = num_views, K = num_objects (module docstring; ``object_view_rot``'s padding is the
    template rotations, None here). A batch stacks them along a leading B axis."""
    L, nv = int(capacity), int(num_views)
    return {
        "label_points": ((L, 3), np.float32, 0), "label_mask": ((L,), np.bool_, False),
        "label_object": ((L,), np.int32, 0), "label_vgraspness": ((L, nv), np.float32, 0),
        "label_angle": ((L, nv), np.int8, -1), "label_depth": ((L, nv), np.int8, -1),
        "label_score": ((L, nv), np.float32, 0), "label_width": ((L, nv), np.float32, 0),
        "object_view_rot": ((int(num_objects), nv, 3, 3), np.float32, None),
    }


def frame_targets(labels: EconomicLabels, object_poses: Any, object_valid: Any = None, *, capacity: int,
                  points: Any = None, near: float | None = 0.01,
                  rng: np.random.Generator | None = None,
                  out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Fixed-shape EconomicGrasp targets of one frame (module docstring).

    Args:
      labels: the scene's ``EconomicLabels`` (``pointid`` = object slot).
      object_poses: (K, 4, 4) T_cam_from_obj (after augmentation), metres.
      object_valid: (K,) bool or None (all valid); labels of invalid slots are dropped.
      capacity: L, static number of label rows (int >= 1).
      points: optional (N, 3) camera-frame cloud; with ``near`` given, only label
        points within ``near`` metres of some cloud point are kept (the seeds are
        cloud points and only seeds within 5 mm of a label are supervised with
        grasp terms, so ``near >= 0.005`` leaves those terms unchanged; the view
        term of seeds far from every label then uses the nearest *kept* label).
      near: metres or None (keep all).
      rng: draws which label points to keep when more than L remain (a uniform
        subset, kept in label order); None = the first L (deterministic).
      out: optional dict of writable arrays with exactly the module docstring's keys,
        shapes and dtypes (e.g. one sample's slices of preallocated batch arrays): they
        are overwritten in place and returned, which saves allocating and stacking
        ~14 V bytes a label point per frame in a training loader.

    Returns the dict of the module docstring (``out`` itself when given). No label
    point: all masks False.

    Raises ValueError for bad shapes, capacity < 1, or labels that refer to a
    missing object slot; TypeError when labels is not an EconomicLabels.
    """
    if not isinstance(labels, EconomicLabels):
        raise TypeError(f"frame_targets: expected EconomicLabels, got {type(labels).__name__}")
    if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
        raise ValueError(f"frame_targets: expected capacity to be an int >= 1, got {capacity!r}")
    poses = np.asarray(object_poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"frame_targets: expected object_poses (K, 4, 4), got {poses.shape}")
    k_obj = poses.shape[0]
    ov = np.ones(k_obj, bool) if object_valid is None else np.asarray(object_valid, bool)
    if ov.shape != (k_obj,):
        raise ValueError(f"frame_targets: expected object_valid ({k_obj},), got {ov.shape}")
    nv = labels.vgraspness.shape[1]
    if len(labels) and labels.pointid.max() >= k_obj:
        raise ValueError(f"frame_targets: labels refer to object slot {int(labels.pointid.max())}, "
                         f"got {k_obj} poses")
    safe_poses = np.where(ov[:, None, None], poses, np.eye(4))
    posed = economic_in_frame(labels, safe_poses) if k_obj else None
    keep = ov[labels.pointid] if len(labels) else np.zeros(0, bool)
    if len(labels) and points is not None and near is not None:
        pts = np.asarray(points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"frame_targets: expected points (N, 3), got {pts.shape}")
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts):
            d, _ = cKDTree(pts).query(posed["points"].astype(np.float64), k=1)
            keep &= d <= float(near)
        else:
            keep[:] = False
    sel = np.flatnonzero(keep)
    if len(sel) > capacity:
        sel = np.sort(rng.choice(sel, capacity, replace=False)) if rng is not None else sel[:capacity]
    n, L = len(sel), int(capacity)
    tmpl = template_view_rotations(nv)
    fills = target_layout(L, nv, k_obj)
    if out is None:
        out = {k: np.empty(shape, dt) for k, (shape, dt, _) in fills.items()}
    elif not isinstance(out, dict) or set(out) != set(fills):
        raise ValueError(f"frame_targets: expected out to be a dict with keys {sorted(fills)}, "
                         f"got {sorted(out) if isinstance(out, dict) else type(out).__name__}")
    for k, (shape, dt, v) in fills.items():
        a = out[k]
        if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype != dt or not a.flags.writeable:
            raise ValueError(f"frame_targets: expected out[{k!r}] to be a writable {np.dtype(dt).name} array "
                             f"of shape {shape}, got {getattr(a, 'dtype', type(a).__name__)} {getattr(a, 'shape', '')}")
        if v is not None:
            a[...] = v
    out["object_view_rot"][...] = tmpl[None]
    if k_obj:
        rot = np.einsum("kij,kvjl->kvil", poses[:, :3, :3], tmpl[posed["view_index"]].astype(np.float64))
        out["object_view_rot"][ov] = rot[ov]
    if n:
        out["label_points"][:n] = posed["points"][sel]
        out["label_mask"][:n] = True
        out["label_object"][:n] = labels.pointid[sel]
        out["label_vgraspness"][:n] = posed["vgraspness"][sel]
        top = posed["topview"][sel]  # (n, Kv) camera view index or -1
        rows, ks = np.nonzero(top >= 0)
        cols = top[rows, ks]
        out["label_angle"][rows, cols] = labels.rotations[sel][rows, ks]
        out["label_depth"][rows, cols] = labels.depth[sel][rows, ks]
        out["label_score"][rows, cols] = labels.scores[sel][rows, ks]
        out["label_width"][rows, cols] = labels.widths[sel][rows, ks]
    return out
