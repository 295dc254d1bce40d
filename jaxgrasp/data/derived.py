"""Derived training labels: GSNet graspness, EconomicGrasp's economic labels, HGGD's 2-D labels.

All three come from the same source: the dense per-object labels
(``grasp_label/%03d_labels.npz``: points, offsets, scores = mu, object frame;
``jaxgrasp.data.labels``) and the scene's collision labels
(``collision_label/scene_%04d/collision_labels.npz``, ``arr_i`` for object i of
``object_id_list.txt``), posed into a frame's camera by the frame's meta poses
(``Frame.poses`` = T_cam_from_obj). Units: metres, radians; camera frame
OpenCV (x right, y down, z forward); mu is the friction coefficient label
(lower = better, <= 0 = not a grasp); "valid" below always also means "not
in scene collision". The label grid is V = 300 views x A = 12 angles x D = 4
depths (``jaxgrasp.grasp``); nothing here assumes those sizes except the
reference file layouts (which store what they are given).

What each reference does (read from its source), and where jaxgrasp differs
---------------------------------------------------------------------------

**GSNet point graspness** (rhett-chen/graspness_implementation
``dataset/generate_graspness.py``; EconomicGrasp ships the same script):
per label point, ``graspness = #{(v, a, d): 0 < mu <= 0.8 and not collision}
/ (V A D)``; the label points of every object of the frame (all of them, no
visibility test) are posed into the camera frame; every point of the frame's
cloud (depth > 0 and inside ``get_workspace_mask(outlier=0.02)``: the
table-frame axis-aligned box of the foreground points grown by 2 cm, strict
inequalities) takes the graspness of its nearest label point (k = 1, no
distance cut-off, so table points near an object get that object's values);
then min-max normalised over the frame's cloud. Saved as
``graspness/scene_%04d/<camera>/%04d.npy``, shape (M, 1), rows in the
row-major order of the masked pixels. jaxgrasp: the same, except (a)
foreground pixels without depth are left out of the workspace box (the
reference back-projects them to the camera centre, which stretches the box;
``batches.Workspace("objects_bbox")`` makes the same choice, so its point pool
is exactly the rows of this file), (b) a frame with no valid foreground pixel
uses the ``batches.Workspace()`` table box (the reference crashes), (c) when
max == min the normalised graspness is 0 everywhere (the reference divides
0 by 0), (d) the file is float32 (the reference writes float64 and its loader
casts to float32).

**View graspness** (GSNet ``utils/label_generation.py`` online; EconomicGrasp
``dataset/generate_economic.py`` offline, same formula): with colliding
entries' scores set to 0, per point and view ``#{(a, d): 0 < mu <= 0.6} /
48`` (48 = A D), then per point min-max normalised over the views with
``+ 1e-5`` in the denominator. Both then re-index the V axis into the
camera's view lattice under the object pose: ``view_inds[j]`` = the object
view i whose rotated direction ``R v_i`` is nearest to lattice view ``v_j``
(``camera_view_indices``); camera view j takes object view ``view_inds[j]``.

**EconomicGrasp economic labels** (``dataset/generate_economic.py``, per
scene, object frame; loader ``dataset/graspnet_dataset.py``, pose-time
re-indexing ``utils/label_generation.py``): scores of colliding entries and
negative scores set to 0; points are kept when some entry has
``0 < mu <= 0.4`` ("graspness > 0"); view graspness as above; an entry's
score is ``1.1 - mu`` where ``mu > 0`` and ``width <= 0.1`` (else 0); per
(point, view) the best depth per angle (argmax over D), then the best angle
(argmax over A of those maxima): ``rotations`` = angle index, ``depth`` =
depth index, ``scores`` = that score, ``widths`` = that entry's width; then
all 300 views are kept ordered by descending view graspness (``torch.topk``,
k = 300): ``topview[p, k]`` is a view index and ``rotations / depth / scores
/ widths[p, k]`` belong to view ``topview[p, k]``; ``vgraspness`` stays in view
order. Saved per scene as ``economic_grasp_label_300views/scene_%04d_labels.npz``
with points float32, rotations / depth uint8, scores uint8 = score x 10,
widths uint8 = width x 1000 (mm), pointid uint8 (object index in the scene),
vgraspness float32, topview uint16; the loader divides by 10 / 1000. jaxgrasp:
the same file and keys, except that scores and widths are rounded to the
nearest step (the reference truncates with ``astype(uint8)``: float32
``(1.1 - 0.4) * 10`` is 6.9999995, stored 6), ties go to the lower index
(argmax / stable sort; torch's topk order among equal view graspness is
unspecified), and two extra keys ``scores_float`` / ``widths_float``
(float32, exact) that the reference loader ignores. All-zero views (no
grasp) get angle 0, depth 0, score 0, width of entry (a=0, d=0), as there.

**HGGD 2-D labels** (THU-VCLab/HGGD ``convert_grasp.py`` with ``util.py``,
``customgraspnetAPI/graspnet.py:loadGrasp``; loader
``dataset/grasp.py:RectGraspGroup.load_from_dict``, encoding
``dataset/base_grasp_dataset.py``): per frame,

1. the frame's 6-D grasps as graspnetAPI's ``loadGrasp(fric_coef_thresh=0.2)``
   builds them (every label point, ``0 < mu <= 0.2``, not colliding, posed into
   the camera; score ``1.1 - mu``, height 0.02);
2. kept when ``R[2, 0] > 0`` (approach away from the camera),
   ``0.03 < width < 0.15`` and ``0.015 < depth < 0.025`` (the 2 cm depth);
3. at most 5000, drawn at random;
4. centre refinement: the 40,000-point sample of the posed model points
   (``nontextured.ply`` vertices of every object) is taken to each gripper
   frame; of the points with ``|z| < h / 2``, ``depth - 0.04 < x < depth``,
   ``|y| < w / 2`` the centre of their y extent ``y_c`` moves the grasp to
   ``t + y_c R[:, 1]`` (no point: unchanged); the width is not changed;
5. grasp NMS (0.02 m, 60 degrees);
6. 2-D conversion: key points ``k0 = t``, ``k1 = t - w/2 y``,
   ``k2, k3 = k1 +- h/2 z``; ``centers_2d`` = pixel (u, v) of k0 and
   ``center_z_depths`` = 1000 z of k0 (mm); the grasp is then moved to
   (0, 0, z) and projected again (c', o', l', r' of k0..k3):
   ``theta = atan2(c'_v - o'_v, o'_u - c'_u)`` (in (-pi, pi]; = ``atan2(fy
   R11, -fx R01)``), ``gamma = arcsin((k1_z - k0_z) 2 / w)`` (= ``arcsin(-R21)``),
   ``beta = arcsin((k2_z - k3_z) / cos(gamma) / h)`` (= ``arcsin(R22 /
   cos gamma)``), so that ``R = [e_z, y0, e_z x y0] Rz(gamma) Ry(beta)`` with
   ``y0`` the in-plane jaw axis at angle theta (HGGD's ``rect2grasp`` /
   ``to_6d_grasp_group`` rebuild it this way); approach along the optical axis
   gives gamma = beta = 0; ``widths_2d = 2 |c' - o'| / cos(gamma)`` and
   ``heights_2d = |l' - r'| 2 / (1 + sqrt(1 - (cos gamma sin beta)^2))``
   (pixels); ``opens_2d = centers_2d + widths_2d / 2 (-cos theta, sin theta)``;
7. kept when the centre pixel is inside the image (``u, v > 0``, ``u < W``,
   ``v < H``).

Saved as ``<labelroot>/6d_dataset/scene_{scene}/grasp_labels/{ann}_view.npz``
(no zero padding) with centers_2d, opens_2d, thetas_rad, gammas_rad,
betas_rad, widths_2d, heights_2d, scores_from_6d, object_ids,
center_z_depths, plus ``infos/{ann}_info.json``; one labelroot per camera.
Here labelroot = ``<root>/hggd_label/<camera>``. The HGGD loader keeps
``scores_from_6d >= 0.8`` and folds theta into [-pi/2, pi/2] negating gamma
and beta (``fold_hggd_theta``). jaxgrasp: the frame's own intrinsics (meta)
instead of HGGD's hard-coded per-camera ones, and the image size instead of
1280 x 720; the random draws come from a seeded generator (seed from scene,
camera, frame); fewer than 40,000 model points are all used (the reference's
``random.sample`` raises); NMS ties go to the lower index (kernels.nms);
extra key ``grasps_6d`` (K, 17) float32: the refined 6-D grasps of the rows.
The reference also computes a visibility mask (grasp centre within 1 cm of
the depth cloud) but saves its arrays without applying it, so its labels keep
occluded grasps; ``visible_thresh=None`` (default) does the same, a number
applies the filter.

All of it is vectorised numpy (scipy cKDTree for nearest neighbours; the
refinement in chunks of grasps; NMS via ``jaxgrasp.kernels.nms``); Python
loops run over a frame's objects and over chunks only.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import zipfile
from typing import Any, Sequence

import numpy as np
from scipy.spatial import cKDTree

from jaxgrasp import _io
from jaxgrasp import camera as _camera
from jaxgrasp.grasp import generate_views

from . import layout as L
from .batches import Workspace
from .graspnet import Frame, GraspNetRoot
from .labels import labels_to_grasps, padded_size

__all__ = [
    "GSNET_FRIC_THRESH", "VIEW_FRIC_THRESH", "ECONOMIC_POINT_THRESH", "HGGD_FRIC_THRESH", "MAX_WIDTH",
    "ObjectSource", "FrameSource", "SceneSource", "scene_grasp_source", "frame_grasp_source",
    "label_point_graspness", "view_graspness", "camera_view_indices", "workspace_mask",
    "Graspness", "point_graspness", "EconomicLabels", "economic_labels", "economic_in_frame",
    "frame_grasps_6d", "refine_centres", "grasps_to_2d", "fold_hggd_theta", "HGGDLabels", "hggd_labels",
    "graspness_path", "write_graspness", "read_graspness", "graspness_image",
    "economic_path", "write_economic_labels", "read_economic_labels",
    "hggd_path", "hggd_info_path", "write_hggd_labels", "read_hggd_labels",
    "DERIVED_KINDS", "check_derived_kinds", "frame_derived_paths", "frame_derived_complete", "write_frame_derived",
]

GSNET_FRIC_THRESH = 0.8
"""mu threshold of GSNet's point graspness (``generate_graspness.py``)."""
VIEW_FRIC_THRESH = 0.6
"""mu threshold of the view graspness (GSNet / EconomicGrasp)."""
ECONOMIC_POINT_THRESH = 0.4
"""EconomicGrasp keeps points with some grasp of 0 < mu <= 0.4."""
HGGD_FRIC_THRESH = 0.2
"""mu threshold of HGGD's ``convert_grasp.py`` (``loadGrasp(fric_coef_thresh=0.2)``)."""
MAX_WIDTH = 0.1
"""EconomicGrasp's width limit (m) of a labelled grasp."""
HGGD_HEIGHT = 0.02
"""graspnetAPI's GRASP_HEIGHT (m)."""
ECONOMIC_DIR = "economic_grasp_label_300views"
GRASPNESS_DIR = "graspness"
HGGD_DIR = "hggd_label"
DERIVED_KINDS = ("graspness", "economic", "hggd")
"""The derived label kinds ``write_frame_derived`` makes: GSNet's point graspness (per frame),
EconomicGrasp's economic labels (per scene) and HGGD's 2-D labels (per frame)."""
_KIND_FILES = {"graspness": ("graspness", "graspness_mask"), "economic": ("economic",), "hggd": ("hggd", "hggd_info")}
_HGGD_KEYS = ("centers_2d", "opens_2d", "thetas_rad", "gammas_rad", "betas_rad", "widths_2d", "heights_2d",
              "scores_from_6d", "object_ids", "center_z_depths")
_ECON_KEYS = ("points", "rotations", "depth", "scores", "widths", "pointid", "vgraspness", "topview")


# ---------------------------------------------------------------------------
# the source: labels + collision labels, posed
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectSource:
    """One object's labels in one scene (object frame).

    object_id: 0-based model id; index: its position i in the scene's
    ``object_id_list.txt`` (collision ``arr_i``, EconomicGrasp's ``pointid``).
    points: (Np, 3) float32 m; offsets: (Np, V, A, D, 3) float32 (angle rad,
    depth m, width m); scores: (Np, V, A, D) float32 mu; collision:
    (Np, V, A, D) bool, the scene's collision label ``arr_i``.
    """

    object_id: int
    index: int
    points: np.ndarray = dataclasses.field(repr=False)
    offsets: np.ndarray = dataclasses.field(repr=False)
    scores: np.ndarray = dataclasses.field(repr=False)
    collision: np.ndarray = dataclasses.field(repr=False)

    @property
    def num_points(self) -> int:
        return int(len(self.points))


@dataclasses.dataclass(frozen=True, eq=False)
class SceneSource:
    """A scene's objects' labels (frame independent): ``objects`` in
    ``object_id_list.txt`` order."""

    scene_id: int
    objects: tuple[ObjectSource, ...]

    @property
    def object_ids(self) -> np.ndarray:
        return np.asarray([o.object_id for o in self.objects], np.int64)


@dataclasses.dataclass(frozen=True, eq=False)
class FrameSource:
    """A frame and its scene's labels: ``frame`` (``graspnet.Frame``) and
    ``scene`` (``SceneSource``); ``poses`` (n, 4, 4) float64 T_cam_from_obj of
    ``scene.objects`` (the frame's meta poses)."""

    frame: Frame
    scene: SceneSource

    @property
    def poses(self) -> np.ndarray:
        return self.frame.poses

    @property
    def objects(self) -> tuple[ObjectSource, ...]:
        return self.scene.objects


def _as_root(root: Any) -> GraspNetRoot:
    return root if isinstance(root, GraspNetRoot) else GraspNetRoot(root)


def scene_grasp_source(root: str | os.PathLike | GraspNetRoot, scene_id: int) -> SceneSource:
    """Gather a scene's per-object labels and collision labels.

    Reads ``object_id_list.txt``, ``grasp_label/%03d_labels.npz`` of each
    object and ``collision_label/scene_%04d/collision_labels.npz``.
    FileNotFoundError names a missing file; ValueError when collision
    ``arr_i`` does not have the shape (Np_i, V, A, D) of object i's scores.
    """
    r = _as_root(root)
    ids = r.object_ids(scene_id)
    col = r.load_collision_labels(scene_id)
    if len(col) != len(ids):
        raise ValueError(f"scene_grasp_source: scene {scene_id}: {len(col)} collision arrays for {len(ids)} objects")
    objs = []
    for i, oid in enumerate(ids):
        lab = r.load_grasp_labels(int(oid))
        if col[i].shape != lab.scores.shape:
            raise ValueError(f"scene_grasp_source: scene {scene_id}, object {int(oid)} (arr_{i}): collision shape "
                             f"{col[i].shape}, expected the scores' {lab.scores.shape} "
                             f"({L.collision_label_path(r.root, scene_id)} vs {L.grasp_label_path(r.root, int(oid))})")
        objs.append(ObjectSource(int(oid), i, lab.points, lab.offsets, lab.scores, col[i]))
    return SceneSource(int(scene_id), tuple(objs))


def frame_grasp_source(root: str | os.PathLike | GraspNetRoot, scene_id: int, camera: str, ann_id: int, *,
                       scene: SceneSource | None = None, check: bool = True) -> FrameSource:
    """The frame (``GraspNetRoot.load_frame``) with its scene's labels.

    Pass ``scene`` (from ``scene_grasp_source``) to reuse the labels across a
    scene's frames. ValueError when the frame's objects differ from the
    scene source's (order included).
    """
    r = _as_root(root)
    frame = r.load_frame(scene_id, camera, ann_id, check=check)
    if scene is None:
        scene = scene_grasp_source(r, scene_id)
    if not isinstance(scene, SceneSource) or scene.scene_id != int(scene_id):
        raise ValueError(f"frame_grasp_source: expected the SceneSource of scene {scene_id}, got "
                         f"{getattr(scene, 'scene_id', type(scene).__name__)}")
    if frame.object_ids.tolist() != scene.object_ids.tolist():
        raise ValueError(f"frame_grasp_source: scene {scene_id} {camera} frame {ann_id} lists objects "
                         f"{frame.object_ids.tolist()}, the labels {scene.object_ids.tolist()}")
    return FrameSource(frame, scene)


# ---------------------------------------------------------------------------
# graspness
# ---------------------------------------------------------------------------


def _grid(scores: Any, collision: Any, where: str) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores)
    c = np.asarray(collision)
    if s.ndim != 4:
        raise ValueError(f"{where}: expected scores of shape (Np, V, A, D), got {s.shape}")
    if c.shape != s.shape:
        raise ValueError(f"{where}: expected collision of the scores' shape {s.shape}, got {c.shape}")
    if c.dtype != np.bool_:
        raise TypeError(f"{where}: expected a bool collision array, got dtype {c.dtype}")
    if not np.issubdtype(s.dtype, np.floating) or not np.all(np.isfinite(s)):
        raise ValueError(f"{where}: expected finite float scores (mu, -1 = not a grasp)")
    return s, c


def _thresh(name: str, v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} in {where}: expected a positive finite number, got {v!r}")
    return float(v)


def label_point_graspness(scores: Any, collision: Any, fric_coef_thresh: float = GSNET_FRIC_THRESH) -> np.ndarray:
    """GSNet's graspness of each label point: the share of its V A D grasps
    with ``0 < mu <= fric_coef_thresh`` and not colliding.

    scores: (Np, V, A, D) float mu; collision: (Np, V, A, D) bool.
    Returns (Np,) float32 in [0, 1] (Np = 0 gives (0,)).
    """
    s, c = _grid(scores, collision, "label_point_graspness")
    t = _thresh("fric_coef_thresh", fric_coef_thresh, "label_point_graspness")
    n = s.shape[0]
    if n == 0 or s[0].size == 0:
        return np.zeros(n, np.float32)
    ok = (s <= t) & (s > 0) & ~c
    return (ok.reshape(n, -1).sum(axis=1) / ok[0].size).astype(np.float32)


def view_graspness(scores: Any, collision: Any, fric_coef_thresh: float = VIEW_FRIC_THRESH, *,
                   normalise: bool = True) -> np.ndarray:
    """Per point and view: ``#{(a, d): 0 < mu <= thresh, not colliding} / (A D)``.

    scores: (Np, V, A, D) float mu; collision: (Np, V, A, D) bool.
    normalise: min-max over each point's views with ``+ 1e-5`` in the
    denominator (GSNet / EconomicGrasp; a point with no grasp gets all 0).
    Returns (Np, V) float32 in [0, 1], in the object frame's view order
    (``camera_view_indices`` re-indexes it for a pose).
    """
    s, c = _grid(scores, collision, "view_graspness")
    t = _thresh("fric_coef_thresh", fric_coef_thresh, "view_graspness")
    ok = (s <= t) & (s > 0) & ~c
    ad = s.shape[2] * s.shape[3]
    g = (ok.sum(axis=(2, 3)) / max(ad, 1)).astype(np.float32)
    if normalise and g.size:
        lo = g.min(axis=1, keepdims=True)
        hi = g.max(axis=1, keepdims=True)
        g = ((g - lo) / (hi - lo + np.float32(1e-5))).astype(np.float32)
    return g


def camera_view_indices(rotation: Any, num_views: int = 300) -> np.ndarray:
    """Re-index the view lattice under a rotation (GSNet / EconomicGrasp).

    rotation: (3, 3) R_cam_from_obj (or (n, 3, 3)). Returns (V,) int64 (or
    (n, V)): ``idx[j]`` = the object-frame view i whose rotated direction
    ``R v_i`` is nearest (Euclidean) to lattice view ``v_j``; a per-view
    array ``x`` (..., V) in object view order becomes ``x[..., idx]`` in the
    camera's. Ties go to the lower i. The identity gives ``arange(V)``.
    """
    r = np.asarray(rotation, np.float64)
    single = r.ndim == 2
    if r.shape[-2:] != (3, 3) or r.ndim not in (2, 3) or not np.all(np.isfinite(r)):
        raise ValueError(f"camera_view_indices: expected finite rotations (3, 3) or (n, 3, 3), got {r.shape}")
    views = generate_views(num_views).astype(np.float64)
    rv = np.einsum("nij,vj->nvi", r.reshape(-1, 3, 3), views)  # (n, V_obj, 3)
    # |v_j - R v_i|^2 = |v_j|^2 + |R v_i|^2 - 2 v_j . R v_i, so per camera view j the nearest i is
    # the largest 2 v_j . R v_i - |R v_i|^2 (one matmul instead of the (n, V, V, 3) differences; the
    # float32 views are unit only to ~1e-7, hence the |R v_i|^2 term). Rows whose best
    # two scores are within _VIEW_TIE_GAP (ties, or rounding could order them differently) are decided
    # by the squared distances themselves, so the result is the plain argmin's, ties to the lower i.
    score = 2.0 * np.matmul(views, rv.transpose(0, 2, 1)) - (rv * rv).sum(-1)[:, None, :]  # (n, V_cam, V_obj)
    idx = np.argmax(score, axis=-1)
    if score.shape[-1] > 1:
        best = np.take_along_axis(score, idx[..., None], -1)[..., 0]
        np.put_along_axis(score, idx[..., None], -np.inf, -1)
        near = np.argwhere(best - score.max(-1) < _VIEW_TIE_GAP)
        if len(near):
            d2 = ((views[near[:, 1], None, :] - rv[near[:, 0]]) ** 2).sum(-1)  # (t, V_obj)
            idx[near[:, 0], near[:, 1]] = np.argmin(d2, axis=-1)
    return idx[0] if single else idx


_VIEW_TIE_GAP = 1e-9  # score gap below which camera_view_indices checks the exact distances


def workspace_mask(frame: Frame, outlier: float = 0.02) -> tuple[np.ndarray, bool]:
    """GSNet's point mask: depth > 0 and inside the table-frame box of the
    foreground points grown by ``outlier`` m (strict inequalities).

    Foreground = label > 0 with depth > 0 (pixels without depth are left
    out, unlike the reference; see the module docstring). No valid
    foreground pixel: the ``batches.Workspace()`` table box is used.
    Returns (mask (H, W) bool, fallback bool). This is the pool of
    ``batches.sample_frame(workspace="objects_bbox")``.
    """
    if not isinstance(frame, Frame):
        raise TypeError(f"workspace_mask: expected a graspnet.Frame, got {type(frame).__name__}")
    if not (np.isfinite(outlier) and outlier >= 0):
        raise ValueError(f"workspace_mask: expected outlier >= 0 m, got {outlier!r}")
    h, w = frame.depth.shape
    valid = frame.depth != 0
    intr = frame.intrinsics
    f32 = np.float32
    z = frame.depth.astype(f32) / f32(frame.factor_depth)
    gx = (np.arange(w, dtype=f32) - f32(intr.cx)) / f32(intr.fx)
    gy = (np.arange(h, dtype=f32) - f32(intr.cy)) / f32(intr.fy)
    t = frame.T_table_from_cam
    fg = np.flatnonzero(valid & (frame.label > 0))
    fallback = fg.size == 0
    if fallback:
        ws = Workspace()
        lo, hi = np.asarray(ws.box_min, np.float64), np.asarray(ws.box_max, np.float64)
    else:
        v, u = np.divmod(fg, w)
        zf = z.reshape(-1)[fg].astype(np.float64)
        p = np.stack([gx[u] * zf, gy[v] * zf, zf], axis=-1) @ t[:3, :3].T + t[:3, 3]
        lo, hi = p.min(axis=0) - outlier, p.max(axis=0) + outlier
    idx = np.flatnonzero(valid)
    v, u = np.divmod(idx, w)
    zz = z.reshape(-1)[idx].astype(np.float64)
    p = np.stack([gx[u] * zz, gy[v] * zz, zz], axis=-1) @ t[:3, :3].T + t[:3, 3]
    inside = np.all((p > lo) & (p < hi), axis=1)
    mask = np.zeros(h * w, bool)
    mask[idx[inside]] = True
    return mask.reshape(h, w), bool(fallback)


@dataclasses.dataclass(frozen=True, eq=False)
class Graspness:
    """GSNet graspness of one frame (``point_graspness``).

    graspness: (M,) float32 in [0, 1], min-max normalised, one per masked
      pixel in row-major order (the rows of the reference file).
    raw: (M,) float32, the share before normalisation.
    mask: (H, W) bool, the pixels of the rows (``workspace_mask``).
    workspace_fallback: bool, the mask used the table box (no foreground).
    label_points: (L, 3) float32, every object's label points, camera frame, m.
    label_graspness: (L,) float32 share per label point (not normalised).
    label_object: (L,) int32 object index in the scene of each label point.
    nearest: (M,) int64 index into label_points of each row (-1 if L = 0).
    """

    graspness: np.ndarray
    raw: np.ndarray
    mask: np.ndarray
    workspace_fallback: bool
    label_points: np.ndarray
    label_graspness: np.ndarray
    label_object: np.ndarray
    nearest: np.ndarray


def _cloud(frame: Frame, mask: np.ndarray) -> np.ndarray:
    h, w = frame.depth.shape
    intr = frame.intrinsics
    f32 = np.float32
    idx = np.flatnonzero(mask)
    v, u = np.divmod(idx, w)
    z = frame.depth.reshape(-1)[idx].astype(f32) / f32(frame.factor_depth)
    return np.stack([(u.astype(f32) - f32(intr.cx)) * z / f32(intr.fx),
                     (v.astype(f32) - f32(intr.cy)) * z / f32(intr.fy), z], axis=-1)


def _posed(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return (points.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)


def point_graspness(source: FrameSource, *, fric_coef_thresh: float = GSNET_FRIC_THRESH,
                    outlier: float = 0.02) -> Graspness:
    """GSNet's per-point graspness of a frame's cloud (module docstring).

    Each masked cloud point (camera frame, m; ``workspace_mask``) takes the
    ``label_point_graspness`` of its nearest posed label point; then min-max
    over the frame's rows. No label point at all (every object has Np = 0):
    all rows 0. No masked pixel: M = 0 (empty arrays). max == min: all 0.
    """
    if not isinstance(source, FrameSource):
        raise TypeError(f"point_graspness: expected a FrameSource, got {type(source).__name__}")
    mask, fallback = workspace_mask(source.frame, outlier)
    cloud = _cloud(source.frame, mask)
    pts, g, obj = [], [], []
    for o, pose in zip(source.objects, source.poses):
        pts.append(_posed(o.points, pose))
        g.append(label_point_graspness(o.scores, o.collision, fric_coef_thresh))
        obj.append(np.full(o.num_points, o.index, np.int32))
    lp = np.concatenate(pts) if pts else np.zeros((0, 3), np.float32)
    lg = np.concatenate(g) if g else np.zeros(0, np.float32)
    lo = np.concatenate(obj) if obj else np.zeros(0, np.int32)
    m = len(cloud)
    if len(lp) == 0 or m == 0:
        nearest = np.full(m, -1, np.int64)
        raw = np.zeros(m, np.float32)
    else:
        _, nearest = cKDTree(lp.astype(np.float64)).query(cloud.astype(np.float64), k=1)
        nearest = nearest.astype(np.int64)
        raw = lg[nearest]
    if m and raw.max() > raw.min():
        norm = ((raw - raw.min()) / (raw.max() - raw.min())).astype(np.float32)
    else:
        norm = np.zeros(m, np.float32)
    return Graspness(norm, raw, mask, fallback, lp, lg, lo, nearest)


# ---------------------------------------------------------------------------
# EconomicGrasp
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class EconomicLabels:
    """EconomicGrasp's per-scene labels, object frames (``economic_labels``).

    Ns kept points, K kept views per point (300):
    points: (Ns, 3) float32 m, each in its own object's frame.
    pointid: (Ns,) int64 object index in the scene.
    point_index: (Ns,) int64 row of the point in its object's label file.
    topview: (Ns, K) int64 view indices by descending view graspness.
    rotations, depth: (Ns, K) int64 angle / depth index of the best entry of
      view ``topview[p, k]``; scores: (Ns, K) float32 ``1.1 - mu`` (0 = none);
      widths: (Ns, K) float32 m.
    vgraspness: (Ns, V) float32 view graspness, view order.
    """

    points: np.ndarray
    pointid: np.ndarray
    point_index: np.ndarray
    topview: np.ndarray
    rotations: np.ndarray
    depth: np.ndarray
    scores: np.ndarray
    widths: np.ndarray
    vgraspness: np.ndarray

    def __len__(self) -> int:
        return int(len(self.points))


def _best_entries(score: np.ndarray, width: np.ndarray) -> tuple[np.ndarray, ...]:
    """(N, V, A, D) score / width -> best (angle, depth, score, width) per (N, V);
    depth first (argmax over D per angle), then angle (argmax over A)."""
    di = np.argmax(score, axis=-1)  # (N, V, A)
    sd = np.take_along_axis(score, di[..., None], -1)[..., 0]
    wd = np.take_along_axis(width, di[..., None], -1)[..., 0]
    ai = np.argmax(sd, axis=-1)  # (N, V)
    s = np.take_along_axis(sd, ai[..., None], -1)[..., 0]
    w = np.take_along_axis(wd, ai[..., None], -1)[..., 0]
    d = np.take_along_axis(di, ai[..., None], -1)[..., 0]
    return ai, d, s, w


def economic_labels(objects: Sequence[ObjectSource] | SceneSource, *, point_thresh: float = ECONOMIC_POINT_THRESH,
                    view_thresh: float = VIEW_FRIC_THRESH, max_width: float = MAX_WIDTH,
                    num_views_kept: int | None = None) -> EconomicLabels:
    """EconomicGrasp's economic labels of a scene (module docstring).

    objects: the scene's ``ObjectSource``s (or a ``SceneSource``), in scene
    order (``pointid`` = ``ObjectSource.index``). Object frame, m.
    num_views_kept: top-k views per point (None = all V, as the reference's
    300). No point with a grasp: an EconomicLabels with Ns = 0.
    """
    objs = objects.objects if isinstance(objects, SceneSource) else tuple(objects)
    where = "economic_labels"
    pt = _thresh("point_thresh", point_thresh, where)
    vt = _thresh("view_thresh", view_thresh, where)
    mw = _thresh("max_width", max_width, where)
    pts, pid, pix, top, rot, dep, sco, wid, vg = ([] for _ in range(9))
    shape = None
    for o in objs:
        if not isinstance(o, ObjectSource):
            raise TypeError(f"{where}: expected ObjectSource items, got {type(o).__name__}")
        s, c = _grid(o.scores, o.collision, where)
        if o.offsets.shape != (*s.shape, 3):
            raise ValueError(f"{where}: object {o.object_id}: offsets {o.offsets.shape}, expected {(*s.shape, 3)}")
        if shape is None:
            shape = s.shape[1:]
        elif s.shape[1:] != shape:
            raise ValueError(f"{where}: object {o.object_id} has a (V, A, D) grid {s.shape[1:]}, others {shape}")
        mu = np.where(c | (s < 0), np.float32(0), s).astype(np.float32)
        keep = np.any((mu <= pt) & (mu > 0), axis=(1, 2, 3))
        if not keep.any():
            continue
        mu, width = mu[keep], o.offsets[keep][..., 2]
        nv = mu.shape[1]
        k = nv if num_views_kept is None else int(num_views_kept)
        if not 1 <= k <= nv:
            raise ValueError(f"{where}: expected num_views_kept in [1, {nv}], got {num_views_kept!r}")
        vgr = view_graspness(mu, np.zeros(mu.shape, bool), vt)
        score = np.where((mu > 0) & (width <= mw), np.float32(1.1) - mu, np.float32(0)).astype(np.float32)
        ai, di, sb, wb = _best_entries(score, width)
        order = np.argsort(-vgr, axis=1, kind="stable")[:, :k]
        pts.append(o.points[keep])
        pid.append(np.full(int(keep.sum()), o.index, np.int64))
        pix.append(np.flatnonzero(keep))
        top.append(order)
        rot.append(np.take_along_axis(ai, order, 1))
        dep.append(np.take_along_axis(di, order, 1))
        sco.append(np.take_along_axis(sb, order, 1).astype(np.float32))
        wid.append(np.take_along_axis(wb, order, 1).astype(np.float32))
        vg.append(vgr)
    if not pts:
        nv = shape[0] if shape else 300
        k = nv if num_views_kept is None else int(num_views_kept)
        z2 = np.zeros((0, k), np.int64)
        return EconomicLabels(np.zeros((0, 3), np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64), z2, z2, z2,
                              z2.astype(np.float32), z2.astype(np.float32), np.zeros((0, nv), np.float32))
    return EconomicLabels(*(np.concatenate(a) for a in (pts, pid, pix, top, rot, dep, sco, wid, vg)))


def economic_in_frame(labels: EconomicLabels, poses: Any) -> dict[str, np.ndarray]:
    """Pose economic labels into a frame (EconomicGrasp ``process_grasp_labels``).

    poses: (n, 4, 4) T_cam_from_obj of the scene's objects (``Frame.poses``).
    Returns {'points' (Ns, 3) float32 camera frame m, 'vgraspness' (Ns, V)
    float32 in the camera's view order, 'topview' (Ns, K) int64 camera view
    index of each kept view, -1 where two object views map to one camera view
    and this one lost (as the reference), 'view_index' (n, V) int64 the
    per-object ``camera_view_indices``}. rotations / depth / scores / widths
    are unchanged (per kept view).
    """
    p = np.asarray(poses, np.float64)
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"economic_in_frame: expected poses (n, 4, 4), got {p.shape}")
    if len(labels) and labels.pointid.max() >= len(p):
        raise ValueError(f"economic_in_frame: labels refer to object index {int(labels.pointid.max())}, "
                         f"got {len(p)} poses")
    nv = labels.vgraspness.shape[1]
    vidx = camera_view_indices(p[:, :3, :3], nv) if len(p) else np.zeros((0, nv), np.int64)
    pts = np.zeros(labels.points.shape, np.float32)
    vg = np.zeros(labels.vgraspness.shape, np.float32)
    top = np.full(labels.topview.shape, -1, np.int64)
    for i in range(len(p)):
        sel = np.flatnonzero(labels.pointid == i)
        if not sel.size:
            continue
        pts[sel] = _posed(labels.points[sel], p[i])
        vg[sel] = labels.vgraspness[sel][:, vidx[i]]
        # inverse map object view -> camera view j with vidx[j] == view (the last such j, as torch's
        # index_put with duplicate indices in practice; unmatched: -1)
        inv = np.full(nv, -1, np.int64)
        inv[vidx[i]] = np.arange(nv)
        top[sel] = inv[labels.topview[sel]]
    return {"points": pts, "vgraspness": vg, "topview": top, "view_index": vidx}


# ---------------------------------------------------------------------------
# HGGD
# ---------------------------------------------------------------------------


def frame_grasps_6d(source: FrameSource, fric_coef_thresh: float = HGGD_FRIC_THRESH, *,
                    entry_mask: Any = None) -> np.ndarray:
    """graspnetAPI ``loadGrasp(format='6d')`` of a frame: (N, 17) float32
    records ``[1.1 - mu, width, 0.02, depth, R, t, object_id]``, camera frame,
    every object's grasps with ``0 < mu <= thresh`` and not colliding, in
    scene-object then (p, v, a, d) order.

    entry_mask: optional callable ``(ObjectSource, pose (4, 4)) -> (Np, V, A, D)
    bool``; entries where it is False are dropped before the grasps are built
    (a cheap elementwise pre-filter; the result equals filtering afterwards).
    """
    if not isinstance(source, FrameSource):
        raise TypeError(f"frame_grasps_6d: expected a FrameSource, got {type(source).__name__}")
    out = [np.zeros((0, 17), np.float32)]
    for o, pose in zip(source.objects, source.poses):
        col = o.collision if entry_mask is None else o.collision | ~np.asarray(entry_mask(o, pose), bool)
        lab = {"points": o.points, "offsets": o.offsets, "collision": col, "scores": o.scores}
        out.append(labels_to_grasps(lab, fric_coef_thresh, collision=col, object_id=o.object_id,
                                    pose=pose, height=HGGD_HEIGHT, num_views=o.scores.shape[1]))
    return np.concatenate(out)


def refine_centres(translations: Any, rotations: Any, widths: Any, depths: Any, points: Any, *,
                   height: float = HGGD_HEIGHT, finger_length: float = 0.04, chunk: int = 64) -> np.ndarray:
    """HGGD's centre refinement (``convert_grasp.py``, step 4 of the module docstring).

    translations (G, 3), rotations (G, 3, 3) (columns = gripper axes), widths
    (G,), depths (G,): the grasps, camera frame, m. points (P, 3): the scene's
    model points, same frame. A point is between the jaws when, in the
    gripper frame, ``|z| < height / 2``, ``depth - finger_length < x < depth``
    and ``|y| < width / 2``; the grasp moves by ``y_c R[:, 1]`` with ``y_c``
    the mid-point of those points' y range (0 when none).
    Returns (G, 3) float64. Chunks of ``chunk`` grasps (memory chunk x P x 3).
    """
    t = np.asarray(translations, np.float64)
    r = np.asarray(rotations, np.float64)
    w = np.asarray(widths, np.float64)
    d = np.asarray(depths, np.float64)
    p = np.asarray(points, np.float64)
    g = len(t)
    if t.shape != (g, 3) or r.shape != (g, 3, 3) or w.shape != (g,) or d.shape != (g,):
        raise ValueError(f"refine_centres: expected translations (G, 3), rotations (G, 3, 3), widths and depths "
                         f"(G,); got {t.shape}, {r.shape}, {w.shape}, {d.shape}")
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"refine_centres: expected points (P, 3), got {p.shape}")
    out = t.copy()
    if g == 0 or len(p) == 0:
        return out
    # grasps in spatial order (5 cm cells), so a chunk's grasps are near each other and only the points
    # within the gripper's reach of the chunk's box are tested (the result equals testing all points)
    reach = np.sqrt(np.maximum(np.abs(d), np.abs(d - finger_length)) ** 2 + (w / 2) ** 2 + (height / 2) ** 2)
    cell = np.floor((t - t.min(0)) / 0.05).astype(np.int64)
    order = np.lexsort((cell[:, 2], cell[:, 1], cell[:, 0]))
    p32 = p.astype(np.float32)
    for s in range(0, g, chunk):
        sel = order[s:s + chunk]
        lo_box = (t[sel] - reach[sel, None]).min(0)
        hi_box = (t[sel] + reach[sel, None]).max(0)
        near = p32[np.all((p >= lo_box) & (p <= hi_box), axis=1)]
        if not len(near):
            continue
        # local = (p - t) R: (c, m, 3)
        loc = np.matmul(near[None] - t[sel, None].astype(np.float32), r[sel].astype(np.float32))
        x, y, z = loc[..., 0], loc[..., 1], loc[..., 2]
        hw = (w[sel] / 2)[:, None]
        dd = d[sel, None]
        m = (np.abs(z) < height / 2) & (x > dd - finger_length) & (x < dd) & (y > -hw) & (y < hw)
        lo = np.where(m, y, np.inf).min(axis=1)
        hi = np.where(m, y, -np.inf).max(axis=1)
        hit = m.any(axis=1)
        yc = np.where(hit, (np.where(hit, lo, 0).astype(np.float64) + np.where(hit, hi, 0)) / 2, 0.0)
        out[sel] += yc[:, None] * r[sel, :, 1]
    return out


def _project(p: np.ndarray, k: np.ndarray) -> np.ndarray:
    return np.stack([p[..., 0] / p[..., 2] * k[0, 0] + k[0, 2], p[..., 1] / p[..., 2] * k[1, 1] + k[1, 2]], -1)


def _camera_matrix(intrinsics: Any, where: str) -> np.ndarray:
    if isinstance(intrinsics, _camera.Intrinsics):
        return np.array([[float(intrinsics.fx), 0, float(intrinsics.cx)], [0, float(intrinsics.fy),
                                                                           float(intrinsics.cy)], [0, 0, 1.0]])
    k = np.asarray(intrinsics, np.float64)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError(f"{where}: expected an Intrinsics or a (3, 3) camera matrix with fx, fy > 0, got {k}")
    return k


def grasps_to_2d(translations: Any, rotations: Any, widths: Any, intrinsics: Any, *,
                 height: float = HGGD_HEIGHT) -> dict[str, np.ndarray]:
    """HGGD's 6-D -> 2-D conversion (step 6 of the module docstring).

    translations: (G, 3) gripper origins, camera frame, m (z > 0).
    rotations: (G, 3, 3) columns = approach, jaw, third axis, camera frame.
    widths: (G,) m, > 0. intrinsics: ``camera.Intrinsics`` or (3, 3) K.
    Returns float64 arrays: centers_2d (G, 2) pixel (u, v); center_z_depths
    (G,) mm; thetas_rad (G,) in (-pi, pi]; gammas_rad, betas_rad (G,) in
    [-pi/2, pi/2]; widths_2d, heights_2d (G,) pixels; opens_2d (G, 2).
    ValueError for bad shapes, non-positive widths or z <= 0.
    """
    where = "grasps_to_2d"
    t = np.asarray(translations, np.float64)
    r = np.asarray(rotations, np.float64)
    w = np.asarray(widths, np.float64)
    g = len(t)
    if t.shape != (g, 3) or r.shape != (g, 3, 3) or w.shape != (g,):
        raise ValueError(f"{where}: expected translations (G, 3), rotations (G, 3, 3), widths (G,); got "
                         f"{t.shape}, {r.shape}, {w.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(r)) and np.all(np.isfinite(w))):
        raise ValueError(f"{where}: expected finite grasps")
    if g and (w.min() <= 0 or t[:, 2].min() <= 0):
        raise ValueError(f"{where}: expected widths > 0 and centres in front of the camera (z > 0), got min width "
                         f"{w.min()}, min z {t[:, 2].min()}")
    k = _camera_matrix(intrinsics, where)
    h = float(height)
    ya, za = r[:, :, 1], r[:, :, 2]
    k1 = t - (w / 2)[:, None] * ya
    k2 = k1 + h / 2 * za
    k3 = k1 - h / 2 * za
    centers = _project(t, k)
    depth_mm = 1000.0 * t[:, 2]
    axis = np.zeros_like(t)
    axis[:, 2] = t[:, 2]
    c2, o2, l2, r2 = (_project(q - t + axis, k) for q in (t, k1, k2, k3))
    dx = c2[:, 0] - o2[:, 0]
    dy = c2[:, 1] - o2[:, 1]
    theta = np.arctan2(dy, -dx)
    gamma = np.arcsin(np.clip((k1[:, 2] - t[:, 2]) * 2 / w, -1, 1))
    cg = np.maximum(np.cos(gamma), 1e-12)
    beta = np.arcsin(np.clip((k2[:, 2] - k3[:, 2]) / cg / h, -1, 1))
    widths_2d = np.linalg.norm(c2 - o2, axis=1) * 2 / cg
    heights_2d = np.linalg.norm(l2 - r2, axis=1) * 2 / (1 + np.sqrt(1 - np.square(np.cos(gamma) * np.sin(beta))))
    opens = centers + (widths_2d / 2)[:, None] * np.stack([-np.cos(theta), np.sin(theta)], -1)
    return {"centers_2d": centers, "opens_2d": opens, "thetas_rad": theta, "gammas_rad": gamma, "betas_rad": beta,
            "widths_2d": widths_2d, "heights_2d": heights_2d, "center_z_depths": depth_mm}


def fold_hggd_theta(thetas: Any, gammas: Any, betas: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """HGGD's loader symmetry (``RectGraspGroup.load_from_dict``): theta
    outside [-pi/2, pi/2] becomes ``(theta + pi/2) % pi - pi/2`` and that
    grasp's gamma and beta change sign (the same parallel-jaw grasp turned
    by pi about its approach). Arrays (G,) rad; returns copies."""
    th = np.array(thetas, np.float64, copy=True)
    ga = np.array(gammas, np.float64, copy=True)
    be = np.array(betas, np.float64, copy=True)
    m = (th > np.pi / 2) | (th < -np.pi / 2)
    th[m] = (th[m] + np.pi / 2) % np.pi - np.pi / 2
    ga[m] = -ga[m]
    be[m] = -be[m]
    return th, ga, be


@dataclasses.dataclass(frozen=True, eq=False)
class HGGDLabels:
    """One frame's HGGD 2-D labels (``hggd_labels``), K rows.

    centers_2d, opens_2d (K, 2) float32 pixels (u, v); thetas_rad,
    gammas_rad, betas_rad (K,) float32 rad; widths_2d, heights_2d (K,)
    float32 pixels; scores_from_6d (K,) float32 ``1.1 - mu``; object_ids (K,)
    int32 0-based; center_z_depths (K,) float32 mm; grasps_6d (K, 17)
    float32, the refined 6-D grasps (camera frame). info: grasp counts after
    step 2 ('masked'), NMS ('nms') and the image test ('in_image').
    """

    centers_2d: np.ndarray
    opens_2d: np.ndarray
    thetas_rad: np.ndarray
    gammas_rad: np.ndarray
    betas_rad: np.ndarray
    widths_2d: np.ndarray
    heights_2d: np.ndarray
    scores_from_6d: np.ndarray
    object_ids: np.ndarray
    center_z_depths: np.ndarray
    grasps_6d: np.ndarray
    info: dict

    def __len__(self) -> int:
        return int(len(self.centers_2d))

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in (*_HGGD_KEYS, "grasps_6d")}


def _frame_seed(frame: Frame) -> int:
    cam = L.CAMERAS.index(frame.camera) if frame.camera in L.CAMERAS else 7
    return int(frame.scene_id) * 10007 + cam * 100003 + int(frame.ann_id) + 0x5EED


def hggd_labels(source: FrameSource, model_points: Sequence[np.ndarray] | None, *,
                fric_coef_thresh: float = HGGD_FRIC_THRESH, max_grasps: int = 5000, num_model_points: int = 40000,
                nms_translation: float = 0.02, nms_rotation_deg: float = 60.0,
                visible_thresh: float | None = None, seed: int | None = None) -> HGGDLabels:
    """HGGD's per-frame 2-D labels (module docstring, steps 1-7).

    source: the frame and labels. model_points: per scene object (scene
    order) its model points (P_i, 3), object frame, m (``GraspNetRoot.
    load_model_points``), used for the centre refinement; None skips the
    refinement. visible_thresh: None keeps occluded grasps (what the
    reference saves); a distance in m keeps only grasps whose refined centre
    lies within it of the frame's depth cloud. seed: the random draws
    (None: from scene, camera, frame). A frame without grasps gives K = 0.
    """
    from jaxgrasp.kernels.nms import grasp_nms

    if not isinstance(source, FrameSource):
        raise TypeError(f"hggd_labels: expected a FrameSource, got {type(source).__name__}")
    frame = source.frame
    rng = np.random.default_rng(_frame_seed(frame) if seed is None else seed)

    def _pre(o: ObjectSource, pose: np.ndarray) -> np.ndarray:
        # step 2's test on the grid: approach z = (R_pose (-v))_z > 0 (the in-plane angle leaves the
        # approach alone), depth and width from the offsets; compared again on the built grasps below
        az = -(generate_views(o.scores.shape[1]).astype(np.float64) @ pose[2, :3])  # (V,)
        wd, dp = o.offsets[..., 2], o.offsets[..., 1]
        return (az[None, :, None, None] > -1e-6) & (wd > 0.03) & (wd < 0.15) & (dp > 0.015) & (dp < 0.025)

    g = frame_grasps_6d(source, fric_coef_thresh, entry_mask=_pre).astype(np.float64)
    rot = g[:, 4:13].reshape(-1, 3, 3)
    keep = (rot[:, 2, 0] > 0) & (g[:, 1] > 0.03) & (g[:, 1] < 0.15) & (g[:, 3] > 0.015) & (g[:, 3] < 0.025)
    g = g[keep]
    info = {"masked": int(len(g))}
    if len(g) > max_grasps:
        g = g[np.sort(rng.choice(len(g), max_grasps, replace=False))]
    rot = g[:, 4:13].reshape(-1, 3, 3)
    if model_points is not None and len(g):
        if len(model_points) != len(source.objects):
            raise ValueError(f"hggd_labels: expected model points for {len(source.objects)} objects, got "
                             f"{len(model_points)}")
        mp = []
        for pts, pose in zip(model_points, source.poses):
            pts = np.asarray(pts, np.float64)
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise ValueError(f"hggd_labels: expected model points (P, 3), got {pts.shape}")
            mp.append(pts @ pose[:3, :3].T + pose[:3, 3])
        mp = np.concatenate(mp) if mp else np.zeros((0, 3))
        if len(mp) > num_model_points:
            mp = mp[rng.choice(len(mp), num_model_points, replace=False)]
        g[:, 13:16] = refine_centres(g[:, 13:16], rot, g[:, 1], g[:, 3], mp)
    if len(g):
        # padded to a power of two (>= 64) with invalid rows: a handful of compiled NMS sizes, not one per frame
        n, cap = len(g), padded_size(len(g))
        tt = np.zeros((cap, 3), np.float32)
        rr = np.tile(np.eye(3, dtype=np.float32), (cap, 1, 1))
        ss = np.zeros(cap, np.float32)
        tt[:n], rr[:n], ss[:n] = g[:, 13:16], rot, g[:, 0]
        kept = np.asarray(grasp_nms(tt, rr, ss, np.arange(cap) < n, float(nms_translation),
                                    float(nms_rotation_deg)))[:n]
        g = g[kept]
        rot = rot[kept]
    info["nms"] = int(len(g))
    if len(g) and g[:, 15].min() <= 0:
        g, rot = g[g[:, 15] > 0], rot[g[:, 15] > 0]
    two = grasps_to_2d(g[:, 13:16], rot, g[:, 1], frame.intrinsics, height=HGGD_HEIGHT)
    c = two["centers_2d"]
    h, w = frame.depth.shape
    ok = (np.min(c, axis=1) > 0) & (c[:, 0] < w) & (c[:, 1] < h) if len(c) else np.zeros(0, bool)
    if visible_thresh is not None and ok.any():
        cloud = _cloud(frame, frame.depth != 0)
        if len(cloud):
            dist, _ = cKDTree(cloud.astype(np.float64)).query(g[:, 13:16])
            ok &= dist < float(visible_thresh)
        else:
            ok[:] = False
    info["in_image"] = int(ok.sum())
    f32 = np.float32
    return HGGDLabels(
        centers_2d=two["centers_2d"][ok].astype(f32), opens_2d=two["opens_2d"][ok].astype(f32),
        thetas_rad=two["thetas_rad"][ok].astype(f32), gammas_rad=two["gammas_rad"][ok].astype(f32),
        betas_rad=two["betas_rad"][ok].astype(f32), widths_2d=two["widths_2d"][ok].astype(f32),
        heights_2d=two["heights_2d"][ok].astype(f32), scores_from_6d=g[ok, 0].astype(f32),
        object_ids=g[ok, 16].astype(np.int32), center_z_depths=two["center_z_depths"][ok].astype(f32),
        grasps_6d=g[ok].astype(f32), info=info)


# ---------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------


def _ids(scene_id: Any, camera: Any, ann_id: Any, where: str) -> tuple[int, str, int]:
    if camera not in L.CAMERAS:
        raise ValueError(f"{where}: expected camera in {L.CAMERAS}, got {camera!r}")
    for name, v, hi in (("scene_id", scene_id, L.MAX_SCENE_ID), ("ann_id", ann_id, L.MAX_ANN_ID)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= hi:
            raise ValueError(f"{where}: expected {name} an int in [0, {hi}], got {v!r}")
    return int(scene_id), camera, int(ann_id)


def graspness_path(root: str | os.PathLike, scene_id: int, camera: str, ann_id: int) -> pathlib.Path:
    """``<root>/graspness/scene_%04d/<camera>/%04d.npy`` (GSNet's layout)."""
    s, c, a = _ids(scene_id, camera, ann_id, "graspness_path")
    return pathlib.Path(root) / GRASPNESS_DIR / f"scene_{s:04d}" / c / f"{a:04d}.npy"


def _mask_path(p: pathlib.Path) -> pathlib.Path:
    return p.with_name(p.stem + "_mask.npz")


def write_graspness(root: str | os.PathLike, scene_id: int, camera: str, ann_id: int, g: Graspness) -> pathlib.Path:
    """Write ``g.graspness`` as the GSNet file (M, 1) float32 and, beside it,
    ``%04d_mask.npz`` (jaxgrasp's: ``mask`` bit-packed, ``shape``, ``raw``) so
    a row can be found from its pixel. Atomic. Returns the .npy path."""
    if not isinstance(g, Graspness):
        raise TypeError(f"write_graspness: expected a Graspness, got {type(g).__name__}")
    if g.graspness.shape != (int(g.mask.sum()),):
        raise ValueError(f"write_graspness: {g.graspness.shape} rows for a mask of {int(g.mask.sum())} pixels")
    p = graspness_path(root, scene_id, camera, ann_id)
    with _io.atomic_path(_mask_path(p), ".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, mask=np.packbits(g.mask.ravel()), shape=np.asarray(g.mask.shape, np.int64),
                     raw=g.raw.astype(np.float32))
    with _io.atomic_path(p, ".npy") as tmp:
        with open(tmp, "wb") as f:
            np.save(f, g.graspness.astype(np.float32)[:, None], allow_pickle=False)
    return p


def _npz(path: pathlib.Path, where: str) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise FileNotFoundError(f"{where}: expected a file at {path}, found none")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise ValueError(f"{where}: {path} is not a readable .npz file ({type(e).__name__}: {e})") from None


def read_graspness(root: str | os.PathLike, scene_id: int, camera: str, ann_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Read a frame's graspness: (graspness (M,) float32, mask (H, W) bool).

    The mask comes from jaxgrasp's ``%04d_mask.npz``; FileNotFoundError when
    either file is missing, ValueError when they disagree or are corrupt.
    """
    p = graspness_path(root, scene_id, camera, ann_id)
    if not p.is_file():
        raise FileNotFoundError(f"read_graspness: expected a file at {p}, found none")
    try:
        a = np.load(p, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise ValueError(f"read_graspness: {p} is not a readable .npy file ({e})") from None
    if a.ndim != 2 or a.shape[1] != 1 or not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"read_graspness: {p}: expected a float (M, 1) array, got {a.dtype} {a.shape}")
    m = _npz(_mask_path(p), "read_graspness")
    if "mask" not in m or "shape" not in m:
        raise ValueError(f"read_graspness: {_mask_path(p)}: expected keys mask, shape; got {sorted(m)}")
    shape = tuple(int(s) for s in m["shape"])
    mask = np.unpackbits(m["mask"], count=int(np.prod(shape))).astype(bool).reshape(shape)
    if int(mask.sum()) != len(a):
        raise ValueError(f"read_graspness: {p} has {len(a)} rows, its mask {_mask_path(p)} {int(mask.sum())} pixels")
    return a[:, 0].astype(np.float32), mask


def graspness_image(graspness: Any, mask: Any) -> np.ndarray:
    """(H, W) float32 image of per-row graspness (M,) over ``mask`` (H, W);
    0 outside the mask. Gather it with ``batches.sample_frame``'s ``pixel``."""
    g = np.asarray(graspness, np.float32)
    m = np.asarray(mask, bool)
    if g.shape != (int(m.sum()),):
        raise ValueError(f"graspness_image: expected {int(m.sum())} values for the mask, got {g.shape}")
    out = np.zeros(m.shape, np.float32)
    out[m] = g
    return out


def economic_path(root: str | os.PathLike, scene_id: int) -> pathlib.Path:
    """``<root>/economic_grasp_label_300views/scene_%04d_labels.npz`` (EconomicGrasp's layout)."""
    s, _, _ = _ids(scene_id, L.CAMERAS[0], 0, "economic_path")
    return pathlib.Path(root) / ECONOMIC_DIR / f"scene_{s:04d}_labels.npz"


def write_economic_labels(root: str | os.PathLike, scene_id: int, labels: EconomicLabels) -> pathlib.Path:
    """Write the scene's economic labels in EconomicGrasp's file (module
    docstring; scores x 10 and widths x 1000 rounded to uint8) plus
    ``scores_float`` / ``widths_float`` / ``point_index``. Atomic.
    ValueError when an index or object id does not fit the reference dtypes."""
    if not isinstance(labels, EconomicLabels):
        raise TypeError(f"write_economic_labels: expected EconomicLabels, got {type(labels).__name__}")
    if len(labels) and (labels.pointid.max() > 255 or labels.rotations.max() > 255 or labels.depth.max() > 255):
        raise ValueError("write_economic_labels: object index, angle and depth indices must fit uint8")
    if len(labels) and labels.widths.max() > 0.255:
        raise ValueError(f"write_economic_labels: widths up to {labels.widths.max()} m do not fit uint8 mm")
    p = economic_path(root, scene_id)
    arrs = {
        "points": labels.points.astype(np.float32),
        "rotations": labels.rotations.astype(np.uint8),
        "depth": labels.depth.astype(np.uint8),
        "scores": np.rint(labels.scores * 10).astype(np.uint8),
        "widths": np.rint(labels.widths * 1000).astype(np.uint8),
        "pointid": labels.pointid.astype(np.uint8),
        "vgraspness": labels.vgraspness.astype(np.float32),
        "topview": labels.topview.astype(np.uint16),
        "scores_float": labels.scores.astype(np.float32),
        "widths_float": labels.widths.astype(np.float32),
        "point_index": labels.point_index.astype(np.int32),
    }
    with _io.atomic_path(p, ".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrs)
    return p


def read_economic_labels(root: str | os.PathLike, scene_id: int, *, quantised: bool = False) -> EconomicLabels:
    """Read a scene's economic labels. quantised=True decodes the uint8
    scores / 10 and widths / 1000 as EconomicGrasp's loader does; False uses
    the exact float keys when present. A file without jaxgrasp's extra keys
    (the reference's own) reads with quantised values and point_index -1.
    FileNotFoundError / ValueError (missing keys, inconsistent shapes)."""
    p = economic_path(root, scene_id)
    z = _npz(p, "read_economic_labels")
    missing = [k for k in _ECON_KEYS if k not in z]
    if missing:
        raise ValueError(f"read_economic_labels: {p}: expected keys {_ECON_KEYS}, missing {missing}")
    n = len(z["points"])
    k = z["topview"].shape[1] if z["topview"].ndim == 2 else -1
    for key in ("rotations", "depth", "scores", "widths", "topview"):
        if z[key].shape != (n, k):
            raise ValueError(f"read_economic_labels: {p}: {key} has shape {z[key].shape}, expected ({n}, {k})")
    if z["points"].shape != (n, 3) or z["pointid"].shape != (n,) or z["vgraspness"].ndim != 2 \
            or len(z["vgraspness"]) != n:
        raise ValueError(f"read_economic_labels: {p}: points {z['points'].shape}, pointid {z['pointid'].shape}, "
                         f"vgraspness {z['vgraspness'].shape} disagree")
    exact = not quantised and "scores_float" in z and "widths_float" in z
    scores = z["scores_float"] if exact else z["scores"].astype(np.float32) / 10
    widths = z["widths_float"] if exact else z["widths"].astype(np.float32) / 1000
    pix = z["point_index"].astype(np.int64) if "point_index" in z else np.full(n, -1, np.int64)
    return EconomicLabels(z["points"].astype(np.float32), z["pointid"].astype(np.int64), pix,
                          z["topview"].astype(np.int64), z["rotations"].astype(np.int64), z["depth"].astype(np.int64),
                          scores.astype(np.float32), widths.astype(np.float32), z["vgraspness"].astype(np.float32))


def hggd_path(root: str | os.PathLike, scene_id: int, camera: str, ann_id: int) -> pathlib.Path:
    """``<root>/hggd_label/<camera>/6d_dataset/scene_{scene}/grasp_labels/{ann}_view.npz``
    (HGGD's layout under labelroot ``hggd_label/<camera>``; no zero padding)."""
    s, c, a = _ids(scene_id, camera, ann_id, "hggd_path")
    return pathlib.Path(root) / HGGD_DIR / c / "6d_dataset" / f"scene_{s}" / "grasp_labels" / f"{a}_view.npz"


def hggd_info_path(root: str | os.PathLike, scene_id: int, camera: str, ann_id: int) -> pathlib.Path:
    """``.../6d_dataset/scene_{scene}/infos/{ann}_info.json`` (HGGD's completion marker)."""
    s, c, a = _ids(scene_id, camera, ann_id, "hggd_info_path")
    return pathlib.Path(root) / HGGD_DIR / c / "6d_dataset" / f"scene_{s}" / "infos" / f"{a}_info.json"


def write_hggd_labels(root: str | os.PathLike, scene_id: int, camera: str, ann_id: int,
                      labels: HGGDLabels) -> pathlib.Path:
    """Write HGGD's ``{ann}_view.npz`` (its 10 keys + ``grasps_6d``), then its
    ``{ann}_info.json`` (``numgrasp`` and the stage counts). Atomic."""
    if not isinstance(labels, HGGDLabels):
        raise TypeError(f"write_hggd_labels: expected HGGDLabels, got {type(labels).__name__}")
    p = hggd_path(root, scene_id, camera, ann_id)
    with _io.atomic_path(p, ".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **labels.arrays())
    info = {"numgrasp": len(labels), **{k: int(v) for k, v in labels.info.items()}}
    with _io.atomic_path(hggd_info_path(root, scene_id, camera, ann_id), ".json") as tmp:
        with open(tmp, "w") as f:
            json.dump(info, f)
    return p


def read_hggd_labels(root: str | os.PathLike, scene_id: int, camera: str, ann_id: int) -> dict[str, np.ndarray]:
    """Read a frame's HGGD labels: the file's arrays by key (HGGD's 10 keys,
    plus ``grasps_6d`` when jaxgrasp wrote it). FileNotFoundError / ValueError
    (missing keys, lengths that differ)."""
    p = hggd_path(root, scene_id, camera, ann_id)
    z = _npz(p, "read_hggd_labels")
    missing = [k for k in _HGGD_KEYS if k not in z]
    if missing:
        raise ValueError(f"read_hggd_labels: {p}: expected keys {_HGGD_KEYS}, missing {missing}")
    n = {k: len(z[k]) for k in z}
    if len(set(n.values())) > 1:
        raise ValueError(f"read_hggd_labels: {p}: arrays of different lengths {n}")
    return z


def check_derived_kinds(kinds: Any, where: str) -> tuple[str, ...]:
    """``kinds`` as a tuple when it is a non-empty sequence of distinct names of
    ``DERIVED_KINDS``; ValueError naming ``where`` otherwise."""
    k = (kinds,) if isinstance(kinds, str) else tuple(kinds) if isinstance(kinds, (tuple, list)) else None
    if not k or any(x not in DERIVED_KINDS for x in k) or len(set(k)) != len(k):
        raise ValueError(f"{where}: derived kinds must be a non-empty tuple of distinct names from {DERIVED_KINDS}, "
                         f"got {kinds!r}")
    return k


def frame_derived_paths(root: str | os.PathLike, scene_id: int, camera: str, ann_id: int,
                        kinds: Sequence[str] = DERIVED_KINDS) -> dict[str, pathlib.Path]:
    """The files ``write_frame_derived`` writes for ``kinds`` (default all):
    graspness (.npy and _mask.npz), economic (per scene), hggd (.npz and info .json)."""
    kinds = check_derived_kinds(kinds, "frame_derived_paths")
    g = graspness_path(root, scene_id, camera, ann_id)
    every = {"graspness": g, "graspness_mask": _mask_path(g), "economic": economic_path(root, scene_id),
             "hggd": hggd_path(root, scene_id, camera, ann_id),
             "hggd_info": hggd_info_path(root, scene_id, camera, ann_id)}
    return {name: every[name] for k in kinds for name in _KIND_FILES[k]}


def frame_derived_complete(root: str | os.PathLike, scene_id: int, camera: str, ann_id: int,
                           kinds: Sequence[str] = DERIVED_KINDS) -> bool:
    """True when every file of ``frame_derived_paths(..., kinds)`` exists and is non-empty."""
    return all(p.is_file() and p.stat().st_size > 0 for p in frame_derived_paths(root, scene_id, camera,
                                                                                 ann_id, kinds).values())


def write_frame_derived(root: str | os.PathLike | GraspNetRoot, scene_id: int, camera: str, ann_id: int, *,
                        overwrite: bool = False, scene: SceneSource | None = None,
                        model_points: Sequence[np.ndarray] | None = None,
                        visible_thresh: float | None = None,
                        kinds: Sequence[str] = DERIVED_KINDS) -> dict[str, pathlib.Path]:
    """Compute and write a frame's derived labels of ``kinds`` (default all three;
    skipped when ``frame_derived_complete`` for them unless ``overwrite``); the
    scene's economic file is written when missing (or with ``overwrite``).

    scene / model_points: reuse across a scene's frames (``scene_grasp_source``
    and the objects' ``GraspNetRoot.load_model_points``, scene order; the model
    points serve HGGD's labels only).
    Returns ``frame_derived_paths`` of ``kinds``. Errors of the readers propagate
    (FileNotFoundError for missing label files, ValueError for bad ones; ValueError
    for bad kinds).
    """
    kinds = check_derived_kinds(kinds, "write_frame_derived")
    r = _as_root(root)
    paths = frame_derived_paths(r.root, scene_id, camera, ann_id, kinds)
    if not overwrite and frame_derived_complete(r.root, scene_id, camera, ann_id, kinds):
        return paths
    src = frame_grasp_source(r, scene_id, camera, ann_id, scene=scene)
    if "graspness" in kinds:
        write_graspness(r.root, scene_id, camera, ann_id, point_graspness(src))
    if "economic" in kinds and (overwrite or not paths["economic"].is_file()):
        write_economic_labels(r.root, scene_id, economic_labels(src.scene))
    if "hggd" in kinds:
        if model_points is None:
            model_points = [r.load_model_points(o.object_id) for o in src.objects]
        write_hggd_labels(r.root, scene_id, camera, ann_id,
                          hggd_labels(src, model_points, visible_thresh=visible_thresh))
    return paths
