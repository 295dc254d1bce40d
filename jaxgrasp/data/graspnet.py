"""Reader of GraspNet-1Billion-layout roots: the real dataset or a jaxgrasp one.

One code path for both (paths from ``jaxgrasp.data.layout``; the jaxgrasp
manifest is never required): scene lists per split, frames (RGB, depth,
instance labels, intrinsics, object poses, camera poses), point clouds from
depth, object models, and the dense grasp / collision labels when present.
Host-side numpy (file I/O); ``frame_points`` back-projects with the jitted
``jaxgrasp.camera.depth_to_points``.

Frames and units: camera frame OpenCV (x right, y down, z forward), metres;
poses 4x4 ``T_a_from_b`` on column vectors. ``Frame.poses`` are
T_cam_from_obj of that frame's camera (meta ``poses``), ``Frame.camera_pose``
is T_cam0_from_cam (``camera_poses.npy[ann_id]``), ``Frame.cam0_wrt_table``
is T_table_from_cam0, so T_table_from_cam = cam0_wrt_table @ camera_pose
(graspnetAPI's ``align``).

Checks (``load_frame(..., check=True)``, the default): image sizes agree;
the meta lists as many poses as ``cls_indexes``; its objects are the scene's
``object_id_list.txt`` in the same order (collision label ``arr_i`` is object
i for graspnetAPI and graspnet-baseline); label values are 0 or an object id
+ 1; meta poses are rigid; and, when ``annotations/%04d.xml`` exists, it
lists the same objects in that order with poses within
``XML_META_TRANSLATION_TOLERANCE`` / ``XML_META_ROTATION_TOLERANCE`` of the
meta (the real dataset's xml has 4 decimals). Every error names the file,
what was expected and what came.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import re
import xml.etree.ElementTree as ET
import zipfile
from typing import Any, NamedTuple

import cv2
import numpy as np
import scipy.io

from jaxgrasp import camera as _camera
from jaxgrasp.data import layout as L

__all__ = [
    "Frame", "FramePoints", "GraspLabels", "GraspNetRoot", "META_POSE_RIGID_TOLERANCE",
    "XML_META_ROTATION_TOLERANCE", "XML_META_TRANSLATION_TOLERANCE", "frame_points", "load_collision_labels",
    "load_frame", "load_grasp_labels", "load_model_mesh", "load_model_points", "read_annotations", "read_meta",
    "read_object_id_list", "T_table_from_cam", "voxel_downsample",
]

XML_META_TRANSLATION_TOLERANCE = 1e-3  # m
XML_META_ROTATION_TOLERANCE = 1e-2  # rad, geodesic angle
META_POSE_RIGID_TOLERANCE = 1e-3  # |R^T R - I| and last row, for poses read from files
_XML_TAGS = ("obj_id", "obj_name", "obj_path", "pos_in_world", "ori_in_world")
_SCENE_RE = re.compile(r"^scene_(\d{4})$")
_FRAME_RE = re.compile(r"^(\d{4})\.png$")
_MODEL_RE = re.compile(r"^(\d{3})$")


# ---------------------------------------------------------------------------
# records
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Frame:
    """One RGB-D frame of a scene with its annotations (numpy, host-side).

    scene_id, camera ('realsense' / 'kinect'), ann_id: where it came from.
    rgb: (H, W, 3) uint8, RGB order.
    depth: (H, W) uint16, depth along the optical axis in 1 / factor_depth m
        (millimetres for factor 1000), 0 = no return.
    label: (H, W) uint8, 0 = background, obj_id + 1.
    intrinsics: ``jaxgrasp.camera.Intrinsics`` from meta ``intrinsic_matrix``
        and the image size.
    factor_depth: depth units per metre (meta ``factor_depth``).
    object_ids: (n,) int64, 0-based, in meta / object_id_list order.
    poses: (n, 4, 4) float64 (the meta's float32 values), T_cam_from_obj, m.
    camera_pose: (4, 4) float64, T_cam0_from_cam (``camera_poses.npy[ann_id]``).
    cam0_wrt_table: (4, 4) float64, T_table_from_cam0.
    """

    scene_id: int
    camera: str
    ann_id: int
    rgb: np.ndarray = dataclasses.field(repr=False)
    depth: np.ndarray = dataclasses.field(repr=False)
    label: np.ndarray = dataclasses.field(repr=False)
    intrinsics: _camera.Intrinsics
    factor_depth: float
    object_ids: np.ndarray
    poses: np.ndarray = dataclasses.field(repr=False)
    camera_pose: np.ndarray = dataclasses.field(repr=False)
    cam0_wrt_table: np.ndarray = dataclasses.field(repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return tuple(self.depth.shape)

    @property
    def num_objects(self) -> int:
        return int(len(self.object_ids))

    @property
    def T_table_from_cam(self) -> np.ndarray:  # noqa: N802
        """(4, 4) float64: cam0_wrt_table @ camera_pose."""
        return self.cam0_wrt_table @ self.camera_pose


class FramePoints(NamedTuple):
    """Back-projected frame (see ``frame_points``)."""

    points: np.ndarray
    colours: np.ndarray
    instance: np.ndarray
    valid: np.ndarray


class GraspLabels(NamedTuple):
    """Dense grasp labels of one object, model frame (``grasp_label/%03d_labels.npz``).

    points: (Np, 3) float32 m; offsets: (Np, V, A, D, 3) float32 (in-plane
    angle rad, depth m, width m); collision: (Np, V, A, D) bool (hits the
    object itself); scores: (Np, V, A, D) float32, the friction coefficient mu
    (lower is better, -1 / <= 0 = not a grasp). GraspNet: V = 300 views,
    A = 12 angles, D = 4 depths.
    """

    points: np.ndarray
    offsets: np.ndarray
    collision: np.ndarray
    scores: np.ndarray


# ---------------------------------------------------------------------------
# file readers (one file each)
# ---------------------------------------------------------------------------


def _require(path: pathlib.Path, what: str) -> None:
    if not path.is_file():
        raise FileNotFoundError(f"{what}: expected a file at {path}, found none")


def read_object_id_list(path: str | os.PathLike) -> np.ndarray:
    """``object_id_list.txt`` -> (n,) int64 0-based ids, in file order.

    One integer a line (trailing blank lines allowed). Raises
    FileNotFoundError when missing, ValueError naming the line for anything
    else, an empty list, ids outside [0, 999] or repeated ids.
    """
    path = pathlib.Path(path)
    _require(path, "read_object_id_list")
    try:
        text = path.read_text(encoding="ascii")
    except UnicodeDecodeError as e:
        raise ValueError(f"read_object_id_list: {path} is not a text file (byte {e.start})") from None
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    ids = []
    for i, line in enumerate(lines):
        try:
            ids.append(int(line.strip()))
        except ValueError:
            raise ValueError(f"read_object_id_list: {path}, line {i + 1}: expected one integer object id, "
                             f"got {line!r}") from None
    if not ids:
        raise ValueError(f"read_object_id_list: {path} lists no objects")
    a = np.asarray(ids, np.int64)
    if a.min() < 0 or a.max() > L.MAX_OBJECT_ID or len(np.unique(a)) != len(a):
        raise ValueError(f"read_object_id_list: {path}: expected distinct ids in [0, {L.MAX_OBJECT_ID}], got "
                         f"{ids}")
    return a


def _check_rigid_read(poses: np.ndarray, path: pathlib.Path, what: str) -> None:
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{path}: {what} has non-finite entries")
    if poses.size == 0:
        return
    r = poses[..., :3, :3]
    err = max(np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max(),
              np.abs(poses[..., 3, :] - [0.0, 0.0, 0.0, 1.0]).max())
    if err > META_POSE_RIGID_TOLERANCE or np.any(np.linalg.det(r) <= 0):
        raise ValueError(f"{path}: {what}: expected rigid transforms (|R^T R - I| <= {META_POSE_RIGID_TOLERANCE}, "
                         f"det > 0), got an error of {err:.3g}")


def read_meta(path: str | os.PathLike) -> dict[str, Any]:
    """``meta/%04d.mat`` -> {'object_ids' (n,) int64 0-based, 'poses' (n, 4, 4) float64
    T_cam_from_obj, 'intrinsic_matrix' (3, 3) float64, 'factor_depth' float}.

    Reads it as graspnet-baseline does (``scipy.io.loadmat``; ``cls_indexes``
    flattened, obj_id + 1; ``poses[:, :, i]`` the 3x4 pose of object i).
    Raises FileNotFoundError when missing; ValueError naming the file for a
    file that is not a MAT file, a missing key, or malformed shapes / values.
    """
    path = pathlib.Path(path)
    _require(path, "read_meta")
    try:
        m = scipy.io.loadmat(str(path))
    except Exception as e:  # scipy raises a variety of errors for corrupt files
        raise ValueError(f"read_meta: {path} is not a readable MAT file ({type(e).__name__}: {e})") from None
    missing = [k for k in ("poses", "cls_indexes", "intrinsic_matrix", "factor_depth") if k not in m]
    if missing:
        raise ValueError(f"read_meta: {path}: expected keys poses, cls_indexes, intrinsic_matrix, factor_depth; "
                         f"missing {missing}")
    cls = np.asarray(m["cls_indexes"]).ravel()
    if not (np.issubdtype(cls.dtype, np.integer) or np.issubdtype(cls.dtype, np.floating)) or cls.size == 0:
        raise ValueError(f"read_meta: {path}: cls_indexes: expected a non-empty array of obj_id + 1, got "
                         f"{m['cls_indexes']!r}")
    if not np.all(cls == np.round(cls)) or cls.min() < 1:
        raise ValueError(f"read_meta: {path}: cls_indexes: expected integers >= 1 (obj_id + 1), got {cls.tolist()}")
    n = cls.size
    p = np.asarray(m["poses"])
    if p.ndim == 2 and p.shape == (3, 4) and n == 1:
        p = p[:, :, None]
    if p.shape != (3, 4, n):
        raise ValueError(f"read_meta: {path}: poses: expected shape (3, 4, {n}) for {n} cls_indexes, got "
                         f"{p.shape}")
    poses = np.zeros((n, 4, 4))
    poses[:, :3, :] = np.transpose(p.astype(np.float64), (2, 0, 1))
    poses[:, 3, 3] = 1.0
    _check_rigid_read(poses, path, "poses")
    k = np.asarray(m["intrinsic_matrix"], np.float64)
    if k.shape != (3, 3):
        raise ValueError(f"read_meta: {path}: intrinsic_matrix: expected shape (3, 3), got {k.shape}")
    f = np.asarray(m["factor_depth"], np.float64).ravel()
    if f.size != 1 or not np.isfinite(f[0]) or f[0] <= 0:
        raise ValueError(f"read_meta: {path}: factor_depth: expected one number > 0, got {m['factor_depth']!r}")
    return {"object_ids": cls.astype(np.int64) - 1, "poses": poses, "intrinsic_matrix": k,
            "factor_depth": float(f[0])}


def read_annotations(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``annotations/%04d.xml`` -> (object_ids (n,) int64, poses (n, 4, 4) float64
    T_cam_from_obj, obj_names).

    Parsed positionally as graspnetAPI's ``xmlReader`` does (each child of the
    root an object; its children 0..4 = obj_id, obj_name, obj_path,
    pos_in_world "x y z", ori_in_world quaternion "w x y z", normalised), with
    the tag names checked. Raises FileNotFoundError when missing, ValueError
    naming the file and object for malformed content.
    """
    path = pathlib.Path(path)
    _require(path, "read_annotations")
    try:
        top = ET.parse(str(path)).getroot()
    except ET.ParseError as e:
        raise ValueError(f"read_annotations: {path} is not well-formed XML ({e})") from None
    ids, pos, quat, names = [], [], [], []
    for i, obj in enumerate(top):
        tags = tuple(c.tag for c in obj)[:5]
        if tags != _XML_TAGS:
            raise ValueError(f"read_annotations: {path}, object {i}: expected children {_XML_TAGS} in this order, "
                             f"got {tags}")
        try:
            ids.append(int(obj[0].text))
            t = [float(x) for x in (obj[3].text or "").split()]
            q = [float(x) for x in (obj[4].text or "").split()]
        except (TypeError, ValueError):
            raise ValueError(f"read_annotations: {path}, object {i}: expected an integer obj_id and numbers in "
                             "pos_in_world / ori_in_world") from None
        if len(t) != 3 or len(q) != 4 or not np.all(np.isfinite(t + q)) or np.linalg.norm(q) < 1e-6:
            raise ValueError(f"read_annotations: {path}, object {i}: expected pos_in_world 'x y z' and a non-zero "
                             f"quaternion ori_in_world 'w x y z', got {obj[3].text!r} / {obj[4].text!r}")
        pos.append(t)
        quat.append(q)
        names.append(obj[1].text or "")
    n = len(ids)
    poses = np.tile(np.eye(4), (n, 1, 1))
    if n:
        poses[:, :3, :3] = L.quaternion_to_rotation(np.asarray(quat))
        poses[:, :3, 3] = pos
    return np.asarray(ids, np.int64), poses, names


def _read_png(path: pathlib.Path, what: str) -> np.ndarray:
    _require(path, what)
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise ValueError(f"{what}: {path} is not a readable image (corrupt or not a PNG)")
    return im


def _read_rgb(path: pathlib.Path, where: str = "load_frame") -> np.ndarray:
    """An 8-bit 3-channel colour PNG as (H, W, 3) uint8 RGB; errors name ``where``."""
    im = _read_png(path, f"{where} (rgb)")
    if im.dtype != np.uint8 or im.ndim != 3 or im.shape[2] != 3:
        raise ValueError(f"{where}: {path}: expected an 8-bit 3-channel colour PNG, got dtype {im.dtype} with "
                         f"shape {im.shape}")
    return np.ascontiguousarray(im[..., ::-1])  # OpenCV reads BGR


def _read_label(path: pathlib.Path) -> np.ndarray:
    im = _read_png(path, "load_frame (label)")
    if im.ndim != 2 or im.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"load_frame: {path}: expected a single-channel 8- or 16-bit label PNG, got dtype "
                         f"{im.dtype} with shape {im.shape}")
    if im.dtype == np.uint16:
        if im.max() > 255:
            raise ValueError(f"load_frame: {path}: label values up to {im.max()} do not fit uint8 (obj_id + 1 <= 255)")
        im = im.astype(np.uint8)
    return im


def _load_npy(path: pathlib.Path, shape: tuple[int | None, ...], what: str) -> np.ndarray:
    _require(path, what)
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"{what}: {path} is not a readable .npy file ({e})") from None
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{what}: {path}: expected shape {want}, got {a.shape}")
    if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: {path}: expected finite numbers, got dtype {a.dtype}")
    return a.astype(np.float64)


def _rotation_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c = (np.einsum("nij,nij->n", a, b) - 1.0) / 2.0  # trace(a^T b)
    return np.arccos(np.clip(c, -1.0, 1.0))


# ---------------------------------------------------------------------------
# the root
# ---------------------------------------------------------------------------


class GraspNetRoot:
    """A GraspNet-1Billion-layout dataset root (real or jaxgrasp-written).

    ``GraspNetRoot(root)`` checks that ``root`` is a folder with ``scenes/``
    or ``models/`` (FileNotFoundError otherwise). Per-scene static files
    (object lists, camera poses) are cached after their first read.
    """

    def __init__(self, root: str | os.PathLike):
        if isinstance(root, GraspNetRoot):
            root = root.root
        self.root = pathlib.Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"GraspNetRoot: expected a dataset folder at {self.root}, found none")
        if not (L.scenes_dir(self.root).is_dir() or (self.root / "models").is_dir()):
            raise FileNotFoundError(f"GraspNetRoot: {self.root} is not a GraspNet-1Billion root: expected a "
                                    "scenes/ or models/ folder in it")
        self._cache: dict[tuple, Any] = {}

    def __repr__(self) -> str:
        return f"GraspNetRoot({str(self.root)!r})"

    def _cached(self, key: tuple, fn):
        if key not in self._cache:
            self._cache[key] = fn()
        return self._cache[key]

    # -- listing ------------------------------------------------------------

    @property
    def manifest(self) -> dict | None:
        """The jaxgrasp manifest (``layout.read_manifest``), None for the real dataset."""
        return L.read_manifest(self.root)

    def scene_ids(self, split: str | None = "all") -> list[int]:
        """Scene ids present on disk (``scenes/scene_%04d`` folders), ascending.

        split: 'all' / None (every scene folder, numbered past 189 too),
        'train' (0-99), 'test' (100-189), 'test_seen', 'test_similar',
        'test_novel'. ValueError for another split.
        """
        if split is not None and split not in L.SPLITS:
            raise ValueError(f"scene_ids: expected split in {tuple(L.SPLITS)} or None, got {split!r}")
        try:
            names = os.listdir(L.scenes_dir(self.root))
        except OSError:
            return []
        ids = sorted(int(m.group(1)) for m in map(_SCENE_RE.match, names)
                     if m and (L.scenes_dir(self.root) / m.group(0)).is_dir())
        if split in (None, "all"):
            return ids
        r = L.SPLITS[split]
        return [i for i in ids if i in r]

    def cameras(self, scene_id: int) -> tuple[str, ...]:
        """The camera folders ('realsense', 'kinect') present in a scene."""
        d = L.scene_dir(self.root, scene_id)
        return tuple(c for c in L.CAMERAS if (d / c).is_dir())

    def ann_ids(self, scene_id: int, camera: str) -> list[int]:
        """Frame ids with a depth image (``depth/%04d.png``), ascending."""
        d = L.camera_dir(self.root, scene_id, camera) / "depth"
        try:
            names = os.listdir(d)
        except OSError:
            return []
        return sorted(int(m.group(1)) for m in map(_FRAME_RE.match, names) if m)

    def model_ids(self) -> list[int]:
        """Object ids with a ``models/%03d`` folder, ascending."""
        try:
            names = os.listdir(self.root / "models")
        except OSError:
            return []
        return sorted(int(m.group(1)) for m in map(_MODEL_RE.match, names) if m)

    # -- per scene / camera -------------------------------------------------

    def object_ids(self, scene_id: int) -> np.ndarray:
        """(n,) int64: the scene's ``object_id_list.txt`` (see ``read_object_id_list``)."""
        path = L.object_id_list_path(self.root, scene_id)
        return self._cached(("ids", int(scene_id)), lambda: read_object_id_list(path)).copy()

    def camera_poses(self, scene_id: int, camera: str) -> np.ndarray:
        """(V, 4, 4) float64 T_cam0_from_cam of every view (``camera_poses.npy``)."""
        path = L.camera_poses_path(self.root, scene_id, camera)
        return self._cached(("poses", int(scene_id), camera),
                            lambda: _load_npy(path, (None, 4, 4), "camera_poses")).copy()

    def cam0_wrt_table(self, scene_id: int, camera: str) -> np.ndarray:
        """(4, 4) float64 T_table_from_cam0 (``cam0_wrt_table.npy``)."""
        path = L.cam0_wrt_table_path(self.root, scene_id, camera)
        return self._cached(("table", int(scene_id), camera),
                            lambda: _load_npy(path, (4, 4), "cam0_wrt_table")).copy()

    def camK(self, scene_id: int, camera: str) -> np.ndarray:  # noqa: N802 (file name)
        """(3, 3) float64 camera matrix (``camK.npy``)."""
        path = L.camK_path(self.root, scene_id, camera)
        return self._cached(("K", int(scene_id), camera), lambda: _load_npy(path, (3, 3), "camK")).copy()

    # -- frames -------------------------------------------------------------

    def load_frame(self, scene_id: int, camera: str, ann_id: int, *, check: bool = True) -> Frame:
        """Read one frame (see ``Frame``; the module docstring lists the checks).

        check=False skips the consistency checks (object list, label values,
        xml vs meta) but not the format checks of each file.
        Raises FileNotFoundError naming a missing file (rgb, depth, label,
        meta, camera_poses.npy, cam0_wrt_table.npy; object_id_list.txt with
        check), ValueError for corrupt or inconsistent files, an ann_id past
        camera_poses.npy.
        """
        paths = L.frame_paths(self.root, scene_id, camera, ann_id)
        rgb = _read_rgb(paths["rgb"])
        depth = _camera.read_depth_png(paths["depth"])
        label = _read_label(paths["label"])
        if not rgb.shape[:2] == depth.shape == label.shape:
            raise ValueError(f"load_frame: scene {scene_id} {camera} frame {ann_id}: image sizes differ: rgb "
                             f"{rgb.shape[:2]}, depth {depth.shape}, label {label.shape}")
        meta = read_meta(paths["meta"])
        h, w = depth.shape
        try:
            intr = _camera.Intrinsics.from_matrix(meta["intrinsic_matrix"], w, h)
        except ValueError as e:
            raise ValueError(f"load_frame: {paths['meta']}: intrinsic_matrix: {e}") from None
        cam_poses = self.camera_poses(scene_id, camera)
        if ann_id >= len(cam_poses):
            raise ValueError(f"load_frame: {L.camera_poses_path(self.root, scene_id, camera)} holds "
                             f"{len(cam_poses)} views, frame {ann_id} has none")
        ids, poses = meta["object_ids"], meta["poses"]
        if check:
            scene_ids = self.object_ids(scene_id)
            if ids.tolist() != scene_ids.tolist():
                raise ValueError(f"load_frame: {paths['meta']}: cls_indexes - 1 = {ids.tolist()}, expected the "
                                 f"scene's object_id_list.txt {scene_ids.tolist()} in that order")
            counts = np.bincount(label.ravel(), minlength=256)
            allowed = np.zeros(256, bool)
            allowed[0] = True
            allowed[ids[ids < 255] + 1] = True
            if np.any(counts[~allowed]):
                raise ValueError(f"load_frame: {paths['label']}: label values "
                                 f"{np.nonzero(counts * ~allowed)[0].tolist()} are neither 0 nor an object id + 1 "
                                 f"({(ids + 1).tolist()})")
            if paths["annotations"].is_file():
                x_ids, x_poses, _ = read_annotations(paths["annotations"])
                if x_ids.tolist() != ids.tolist():
                    raise ValueError(f"load_frame: {paths['annotations']} lists objects {x_ids.tolist()}, the meta "
                                     f"{paths['meta']} {ids.tolist()}")
                dt = np.linalg.norm(x_poses[:, :3, 3] - poses[:, :3, 3], axis=-1)
                da = _rotation_angle(x_poses[:, :3, :3], poses[:, :3, :3])
                bad = (dt > XML_META_TRANSLATION_TOLERANCE) | (da > XML_META_ROTATION_TOLERANCE)
                if bad.any():
                    i = int(np.argmax(bad))
                    raise ValueError(f"load_frame: {paths['annotations']} and {paths['meta']} disagree on object "
                                     f"{int(ids[i])}: translation differs by {dt[i]:.3g} m (tolerance "
                                     f"{XML_META_TRANSLATION_TOLERANCE}), rotation by {da[i]:.3g} rad (tolerance "
                                     f"{XML_META_ROTATION_TOLERANCE})")
        return Frame(scene_id=int(scene_id), camera=camera, ann_id=int(ann_id), rgb=rgb, depth=depth, label=label,
                     intrinsics=intr, factor_depth=meta["factor_depth"], object_ids=ids, poses=poses,
                     camera_pose=cam_poses[ann_id], cam0_wrt_table=self.cam0_wrt_table(scene_id, camera))

    # -- models and labels --------------------------------------------------

    def load_model_mesh(self, object_id: int, name: str = "nontextured.ply"):
        """The object's mesh as a ``trimesh.Trimesh`` (metres, model frame; process=False).

        name: 'nontextured.ply' (default, what graspnetAPI loads) or
        'textured.obj'. FileNotFoundError when missing, ValueError when the
        file does not load as a mesh with faces.
        """
        import trimesh

        if name not in ("nontextured.ply", "textured.obj"):
            raise ValueError(f"load_model_mesh: expected name 'nontextured.ply' or 'textured.obj', got {name!r}")
        path = L.model_path(self.root, object_id, name)
        _require(path, "load_model_mesh")
        try:
            mesh = trimesh.load(str(path), force="mesh", process=False)
        except Exception as e:  # trimesh raises many kinds for bad files
            raise ValueError(f"load_model_mesh: {path} does not load as a mesh ({type(e).__name__}: {e})") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"load_model_mesh: {path}: expected a triangle mesh, got no faces")
        return mesh

    def load_model_points(self, object_id: int, voxel_size: float | None = None) -> np.ndarray:
        """(N, 3) float64 m: the vertices of ``nontextured.ply`` (what graspnetAPI
        reads with open3d's ``read_point_cloud``), voxel-downsampled when
        ``voxel_size`` is given (``voxel_downsample``; the evaluator uses 0.008)."""
        pts = np.asarray(self.load_model_mesh(object_id).vertices, np.float64)
        return pts if voxel_size is None else voxel_downsample(pts, voxel_size)

    def load_grasp_labels(self, object_id: int, *, missing_ok: bool = False) -> GraspLabels | None:
        """The object's dense labels (``grasp_label/%03d_labels.npz``) as ``GraspLabels``.

        Arrays are cast as graspnetAPI does (float32; collision bool). A missing
        file raises FileNotFoundError, or returns None with ``missing_ok``.
        ValueError for a corrupt file, missing keys (points, offsets,
        collision, scores) or inconsistent shapes.
        """
        path = L.grasp_label_path(self.root, object_id)
        if not path.is_file():
            if missing_ok:
                return None
            raise FileNotFoundError(f"load_grasp_labels: expected a file at {path}, found none")
        data = _load_npz(path, "load_grasp_labels")
        missing = [k for k in GraspLabels._fields if k not in data]
        if missing:
            raise ValueError(f"load_grasp_labels: {path}: expected keys {GraspLabels._fields}, missing {missing}")
        pts, off, col, sc = (data[k] for k in GraspLabels._fields)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"load_grasp_labels: {path}: points: expected shape (Np, 3), got {pts.shape}")
        grid = sc.shape
        if len(grid) != 4 or grid[0] != len(pts) or col.shape != grid or off.shape != (*grid, 3):
            raise ValueError(f"load_grasp_labels: {path}: expected points (Np, 3), scores and collision "
                             f"(Np, V, A, D), offsets (Np, V, A, D, 3); got points {pts.shape}, offsets {off.shape}, "
                             f"collision {col.shape}, scores {sc.shape}")
        return GraspLabels(pts.astype(np.float32), off.astype(np.float32), _as_bool(col, path, "collision"),
                           sc.astype(np.float32))

    def load_collision_labels(self, scene_id: int, *, missing_ok: bool = False) -> list[np.ndarray] | None:
        """The scene's collision labels: ``[arr_0, arr_1, ...]`` bool (Np_i, V, A, D),
        one per object of ``object_id_list.txt``, in that order.

        A missing file raises FileNotFoundError, or returns None with
        ``missing_ok``. ValueError for a corrupt file, keys other than arr_0 ..
        arr_{k-1}, a count other than the scene's object count (when its
        object_id_list.txt exists), or arrays that are not 4-D.
        """
        path = L.collision_label_path(self.root, scene_id)
        if not path.is_file():
            if missing_ok:
                return None
            raise FileNotFoundError(f"load_collision_labels: expected a file at {path}, found none")
        data = _load_npz(path, "load_collision_labels")
        k = len(data)
        if sorted(data) != sorted(f"arr_{i}" for i in range(k)):
            raise ValueError(f"load_collision_labels: {path}: expected keys arr_0 .. arr_{k - 1}, got {sorted(data)}")
        ids_path = L.object_id_list_path(self.root, scene_id)
        if ids_path.is_file() and k != len(self.object_ids(scene_id)):
            raise ValueError(f"load_collision_labels: {path} holds {k} arrays, the scene lists "
                             f"{len(self.object_ids(scene_id))} objects ({ids_path})")
        out = []
        for i in range(k):
            a = data[f"arr_{i}"]
            if a.ndim != 4:
                raise ValueError(f"load_collision_labels: {path}: arr_{i}: expected shape (Np, V, A, D), got {a.shape}")
            out.append(_as_bool(a, path, f"arr_{i}"))
        return out


def _load_npz(path: pathlib.Path, what: str) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise ValueError(f"{what}: {path} is not a readable .npz file ({type(e).__name__}: {e})") from None


def _as_bool(a: np.ndarray, path: pathlib.Path, name: str) -> np.ndarray:
    if a.dtype == np.bool_:
        return a
    if np.issubdtype(a.dtype, np.integer) and (a.size == 0 or (a.min() >= 0 and a.max() <= 1)):
        return a.astype(bool)
    raise ValueError(f"{path}: {name}: expected a bool array (or 0/1 integers), got dtype {a.dtype}")


# ---------------------------------------------------------------------------
# functions on frames and roots
# ---------------------------------------------------------------------------


def _root(root: str | os.PathLike | GraspNetRoot) -> GraspNetRoot:
    return root if isinstance(root, GraspNetRoot) else GraspNetRoot(root)


def load_frame(root: str | os.PathLike | GraspNetRoot, scene_id: int, camera: str, ann_id: int, *,
               check: bool = True) -> Frame:
    """``GraspNetRoot(root).load_frame(scene_id, camera, ann_id, check=check)``.

    Pass a ``GraspNetRoot`` to reuse its cache of per-scene files across frames.
    """
    return _root(root).load_frame(scene_id, camera, ann_id, check=check)


def T_table_from_cam(frame: Frame) -> np.ndarray:  # noqa: N802
    """(4, 4) float64: T_table_from_cam = cam0_wrt_table @ camera_pose (graspnetAPI's align)."""
    if not isinstance(frame, Frame):
        raise TypeError(f"T_table_from_cam: expected a Frame, got {type(frame).__name__}")
    return frame.T_table_from_cam


def frame_points(frame: Frame, *, organised: bool = False, min_depth: float = 0.0,
                 max_depth: float = float("inf")) -> FramePoints:
    """Back-project a frame's depth (``jaxgrasp.camera.depth_to_points``).

    Returns ``FramePoints(points, colours, instance, valid)`` (numpy):
      organised=False: points (M, 3) float32, camera frame, m, of the M valid
        pixels in row-major order; colours (M, 3) float32 RGB in [0, 1];
        instance (M,) int32 label values (0 = background, obj_id + 1);
        valid (H, W) bool, the pixels kept.
      organised=True: points (H, W, 3) (invalid pixels at 0), colours
        (H, W, 3), instance (H, W), valid (H, W).
    A pixel is valid when its depth is > min_depth and <= max_depth metres
    (depth 0 = no return is always invalid).
    """
    if not isinstance(frame, Frame):
        raise TypeError(f"frame_points: expected a Frame, got {type(frame).__name__}")
    pts, valid = _camera.depth_to_points(frame.depth, frame.intrinsics, depth_scale=float(frame.factor_depth),
                                         min_depth=float(min_depth), max_depth=float(max_depth))
    pts, valid = np.asarray(pts), np.asarray(valid)
    if organised:
        return FramePoints(pts, frame.rgb.astype(np.float32) / np.float32(255.0), frame.label.astype(np.int32), valid)
    idx = np.flatnonzero(valid)  # np.take on flat views: ~4x faster than boolean indexing at 1280x720
    return FramePoints(np.take(pts.reshape(-1, 3), idx, axis=0),
                       np.take(frame.rgb.reshape(-1, 3), idx, axis=0).astype(np.float32) / np.float32(255.0),
                       np.take(frame.label.ravel(), idx).astype(np.int32), valid)


def load_model_mesh(root: str | os.PathLike | GraspNetRoot, object_id: int, name: str = "nontextured.ply"):
    """``GraspNetRoot(root).load_model_mesh(object_id, name)``: a trimesh.Trimesh."""
    return _root(root).load_model_mesh(object_id, name)


def load_model_points(root: str | os.PathLike | GraspNetRoot, object_id: int,
                      voxel_size: float | None = None) -> np.ndarray:
    """``GraspNetRoot(root).load_model_points(object_id, voxel_size)``: (N, 3) float64 m."""
    return _root(root).load_model_points(object_id, voxel_size)


def load_grasp_labels(root: str | os.PathLike | GraspNetRoot, object_id: int, *,
                      missing_ok: bool = False) -> GraspLabels | None:
    """``GraspNetRoot(root).load_grasp_labels(object_id, missing_ok=...)``."""
    return _root(root).load_grasp_labels(object_id, missing_ok=missing_ok)


def load_collision_labels(root: str | os.PathLike | GraspNetRoot, scene_id: int, *,
                          missing_ok: bool = False) -> list[np.ndarray] | None:
    """``GraspNetRoot(root).load_collision_labels(scene_id, missing_ok=...)``."""
    return _root(root).load_collision_labels(scene_id, missing_ok=missing_ok)


def voxel_downsample(points: Any, voxel_size: float) -> np.ndarray:
    """Average of the points in each voxel, as open3d's ``voxel_down_sample``.

    points: (N, 3) float m; voxel_size > 0 m. Voxels are cells of a grid whose
    corner is ``min(points) - voxel_size / 2`` (open3d's). Returns (M, 3)
    float64, sorted by voxel index (x slowest). ValueError for bad shapes,
    non-finite points or a non-positive voxel size.
    """
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"voxel_downsample: expected points of shape (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("voxel_downsample: points have non-finite entries")
    if not (isinstance(voxel_size, (int, float, np.number)) and np.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_downsample: expected voxel_size > 0 (m), got {voxel_size!r}")
    if len(p) == 0:
        return p
    idx = np.floor((p - (p.min(axis=0) - 0.5 * voxel_size)) / voxel_size).astype(np.int64)
    _, inv, counts = np.unique(idx, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    sums = np.stack([np.bincount(inv, weights=p[:, a], minlength=len(counts)) for a in range(3)], axis=-1)
    return sums / counts[:, None]
