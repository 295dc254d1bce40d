"""``python -m jaxgrasp.synth``: make a synthetic dataset in the GraspNet-1Billion layout.

Two kinds of task, run together in ``workers`` processes (JAX on the CPU there),
each resumable (a rerun skips what is complete):

1. models, one object a task: ``models/%03d/{nontextured.ply, textured.obj,
   textured.sdf}`` for the objects of the scenes (or all 88, ``all_models``);
   the SDF is computed with the JAX mesh kernels.
2. scenes, one scene a task: drop the scene's objects
   on the table and settle them (C MuJoCo; a scene that does not come to rest
   cleanly is retried with new placement seeds, ``settle_attempts``), render
   every view of every camera (RGB, depth, instance labels; optional sensor
   depth noise), and write ``scenes/scene_%04d/`` (object list, per camera
   camera_poses / cam0_wrt_table / camK and rgb / depth / label / meta /
   annotations). Scene ids follow the real split (``layout.SPLIT_SCENES``).
3. labels (``labels = True``), one object a task, with the above:
   ``grasp_label/%03d_labels.npz`` for every model written
   (``jaxgrasp.data.labels.object_labels`` at grasp points ``surface_points``
   spaced ``label_spacing``).
4. collision labels, one scene a task, after all of the above:
   ``collision_label/scene_%04d/collision_labels.npz``
   (``labels.scene_collision_labels``); the settled poses are read back from
   what the scene task wrote (frame 0 of the first camera: ``cam0_wrt_table @
   camera_poses[0] @ meta poses``), so the scene task needs no labels and a
   rerun needs no re-settling.
5. derived labels (``derived = True``, needs ``labels``), one scene a task,
   after the collision labels: GSNet graspness, EconomicGrasp's economic
   labels and HGGD's 2-D labels (``derived_kinds``, default all three;
   ``jaxgrasp.data.derived.write_frame_derived``) for frames ``0,
   derived_view_stride, 2 derived_view_stride, ...`` of every camera (the
   economic file is one per scene).

Usage::

    python -m jaxgrasp.synth --config configs/synth.py:tiny --out DIR [--workers N] [--overwrite] [key=value ...]

The root gets a manifest (``jaxgrasp_synth.json``: the resolved config); a
rerun with the same config resumes, a different config in the same root is an
error unless ``--overwrite`` (which deletes the generated folders), and a
non-empty folder that is not a jaxgrasp dataset (the real dataset, say) is
refused. A summary (files, wall time per stage, settle time per scene,
rendered frames per second) is printed and written to ``synth_summary.json``.
"""

from __future__ import annotations

import argparse
import concurrent.futures as futures
import dataclasses
import functools
import json
import multiprocessing
import os
import pathlib
import sys
import time
from typing import Any, Sequence

import numpy as np

from jaxgrasp import config as config_lib

DEFAULT_CONFIG = str(pathlib.Path(__file__).resolve().parents[1] / "configs" / "synth.py")
SUMMARY_NAME = "synth_summary.json"
SPLIT_OBJECTS = {"train": "seen", "test_seen": "seen", "test_similar": "similar", "test_novel": "novel"}


@dataclasses.dataclass(frozen=True)
class ScenePlan:
    """What one scene will hold: its id, split, placement seed and object ids."""

    scene_id: int
    split: str
    seed: int
    object_ids: tuple[int, ...]


def _seed(*keys: int) -> int:
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0] & 0x7FFFFFFF)


def _check_config(cfg) -> None:
    from jaxgrasp.data import layout, objects

    where = "synth config"
    for split, count in cfg.scenes.items():
        if split not in layout.SPLIT_SCENES:
            raise ValueError(f"{where}: scenes.{split}: unknown split (expected {sorted(layout.SPLIT_SCENES)})")
        cap = len(layout.SPLIT_SCENES[split])
        if not isinstance(count, int) or not 0 <= count <= cap:
            raise ValueError(f"{where}: scenes.{split} must be an int in [0, {cap}] (the real split's size), got {count!r}")
    if sum(cfg.scenes.values()) == 0:
        raise ValueError(f"{where}: no scenes asked for (every scenes.* is 0)")
    lo, hi = tuple(cfg.objects_per_scene)
    pool = min(len(objects.split_ids(s)) for s in SPLIT_OBJECTS.values())
    if not 1 <= lo <= hi <= 10 or hi > pool:
        raise ValueError(f"{where}: objects_per_scene must be (lo, hi) with 1 <= lo <= hi <= 10, got {(lo, hi)}")
    t = cfg.get("min_object_thickness", 0.0)
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0 <= t < objects.MAX_EXTENT:
        raise ValueError(f"{where}: min_object_thickness must be a number of metres in [0, {objects.MAX_EXTENT}), "
                         f"got {t!r}")
    if t > 0:
        for split, objs in SPLIT_OBJECTS.items():
            n = len(split_pool(objs, t, cfg.library_seed))
            if cfg.scenes.get(split, 0) and n < hi:
                raise ValueError(f"{where}: min_object_thickness {t} m leaves {n} {objs} objects for scenes.{split}, "
                                 f"fewer than objects_per_scene's largest count {hi}")
    bad = [c for c in cfg.cameras if c not in layout.CAMERAS]
    if bad or not cfg.cameras:
        raise ValueError(f"{where}: cameras must be a non-empty subset of {layout.CAMERAS}, got {tuple(cfg.cameras)}")
    if not isinstance(cfg.num_views, int) or not 1 <= cfg.num_views <= layout.MAX_ANN_ID + 1:
        raise ValueError(f"{where}: num_views must be an int in [1, {layout.MAX_ANN_ID + 1}], got {cfg.num_views!r}")
    for name in ("width", "height"):
        v = cfg[name]
        if not isinstance(v, int) or not 16 <= v <= 4096:
            raise ValueError(f"{where}: {name} must be an int in [16, 4096], got {v!r}")
    if not isinstance(cfg.workers, int) or cfg.workers < 1:
        raise ValueError(f"{where}: workers must be an int >= 1, got {cfg.workers!r}")
    if not isinstance(cfg.settle_attempts, int) or cfg.settle_attempts < 1:
        raise ValueError(f"{where}: settle_attempts must be an int >= 1, got {cfg.settle_attempts!r}")
    if not isinstance(cfg.labels, bool):
        raise ValueError(f"{where}: labels must be True or False, got {cfg.labels!r}")
    if not isinstance(cfg.derived, bool):
        raise ValueError(f"{where}: derived must be True or False, got {cfg.derived!r}")
    if cfg.derived and not cfg.labels:
        raise ValueError(f"{where}: derived = True needs labels = True (the derived labels are made from them)")
    derived_kinds(cfg, f"{where}: derived_kinds")
    if isinstance(cfg.derived_view_stride, bool) or not isinstance(cfg.derived_view_stride, int) \
            or cfg.derived_view_stride < 1:
        raise ValueError(f"{where}: derived_view_stride must be an int >= 1, got {cfg.derived_view_stride!r}")
    for name in ("label_spacing", "label_collision_spacing"):
        v = cfg[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 1:
            raise ValueError(f"{where}: {name} must be a number of metres in (0, 1], got {v!r}")


@functools.lru_cache(maxsize=None)
def object_thickness(object_id: int, library_seed: int = 0) -> float:
    """m: the smallest extent of library object ``object_id``'s bounding box (its
    thickness lying on its largest face). With the protocol's gripper (finger
    tips 0.01-0.04 m past the grasp point, 0.02 m high) an object lying on the
    table thinner than ~2.5 cm has no grasp that clears the table."""
    from jaxgrasp.data import scenes

    return float(np.min(scenes.library_object(int(object_id), int(library_seed)).extents))


def split_pool(objects_split: str, min_thickness: float = 0.0, library_seed: int = 0) -> list[int]:
    """Catalogue ids of an object split (seen / similar / novel) at least
    ``min_thickness`` m thick (``object_thickness``); 0 = all of them."""
    from jaxgrasp.data import objects

    ids = list(objects.split_ids(objects_split))
    if min_thickness > 0:
        ids = [i for i in ids if object_thickness(i, library_seed) >= min_thickness]
    return ids


def plan_scenes(cfg) -> list[ScenePlan]:
    """The scenes of a config, deterministic in ``cfg.seed``: ids from each
    split's first id on, 1..10 distinct objects from the split's object pool
    (those at least ``cfg.min_object_thickness`` m thick, when it is > 0)."""
    from jaxgrasp.data import layout

    plans = []
    lo, hi = tuple(cfg.objects_per_scene)
    thick = float(cfg.get("min_object_thickness", 0.0))
    for split in layout.SPLIT_SCENES:
        pool = np.array(split_pool(SPLIT_OBJECTS[split], thick, cfg.library_seed))
        for k in range(cfg.scenes.get(split, 0)):
            scene_id = layout.scene_id_for(split, k)
            rng = np.random.default_rng(_seed(cfg.seed, scene_id, 0))
            n = int(rng.integers(lo, hi + 1))
            ids = tuple(int(i) for i in np.sort(rng.choice(pool, size=n, replace=False)))
            plans.append(ScenePlan(scene_id, split, _seed(cfg.seed, scene_id, 1), ids))
    return plans


def _progress(iterable=None, total=None, desc="", disable=False):
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, disable=disable, unit="it", dynamic_ncols=True,
                file=sys.stderr, mininterval=1.0)


# ---------------------------------------------------------------------------
# stage 1: models
# ---------------------------------------------------------------------------


def make_model(root: str, object_id: int, cfg_dict: dict) -> dict[str, Any]:
    """Write models/%03d/ for one library object (resumable); runs in a worker
    process (or inline). Returns {"object_id", "written", "seconds"}."""
    import ml_collections

    from jaxgrasp.data import layout, scenes

    cfg = ml_collections.ConfigDict(cfg_dict)
    t0 = time.perf_counter()
    obj = scenes.library_object(object_id, cfg.library_seed)
    if all(layout.model_complete(root, object_id, obj).values()):
        return {"object_id": object_id, "written": False, "seconds": time.perf_counter() - t0}
    layout.write_model(root, object_id, obj, sdf_voxel=cfg.sdf_voxel or None, sdf_padding=cfg.sdf_padding,
                       sdf_max_cells=cfg.sdf_max_cells or None)
    return {"object_id": object_id, "written": True, "seconds": time.perf_counter() - t0}


# ---------------------------------------------------------------------------
# labels (one process an object; collision labels one process a scene)
# ---------------------------------------------------------------------------


def _npz_headers(path) -> dict[str, tuple[tuple[int, ...], str]] | None:
    """{key: (shape, dtype str)} of an .npz from its array headers (no data read),
    or None when the file is missing or unreadable (files are written atomically,
    so a readable header means a complete file)."""
    import zipfile

    try:
        out = {}
        with zipfile.ZipFile(path) as zf:
            for name in zf.namelist():
                if not name.endswith(".npy"):
                    return None
                with zf.open(name) as f:
                    version = np.lib.format.read_magic(f)
                    fmt = np.lib.format
                    read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
                    shape, _, dtype = read(f)
                out[name[:-4]] = (tuple(shape), dtype.str)
        return out
    except (OSError, ValueError, zipfile.BadZipFile, KeyError):
        return None


def _grasp_labels_ok(root, object_id: int) -> tuple[int, ...] | None:
    """The (Np, V, A, D) grid of a complete grasp_label file, else None."""
    from jaxgrasp.data import layout

    h = _npz_headers(layout.grasp_label_path(root, object_id))
    if h is None or sorted(h) != ["collision", "offsets", "points", "scores"]:
        return None
    grid = h["scores"][0]
    if len(grid) != 4 or h["collision"][0] != grid or h["offsets"][0] != (*grid, 3) or h["points"][0] != (grid[0], 3):
        return None
    return grid


def make_labels(root: str, object_id: int, cfg_dict: dict) -> dict[str, Any]:
    """Write grasp_label/%03d_labels.npz for one library object (skipped when a
    complete file is there). Returns {"object_id", "written", "points", "seconds"}."""
    import ml_collections

    from jaxgrasp.data import labels, scenes

    cfg = ml_collections.ConfigDict(cfg_dict)
    t0 = time.perf_counter()
    grid = _grasp_labels_ok(root, object_id)
    if grid is not None:
        return {"object_id": object_id, "written": False, "points": grid[0], "seconds": time.perf_counter() - t0}
    obj = scenes.library_object(object_id, cfg.library_seed)
    pts = labels.surface_points(obj, cfg.label_spacing)
    lab = labels.object_labels(obj, pts, collision_spacing=cfg.label_collision_spacing)
    labels.write_object_labels(root, object_id, lab)
    return {"object_id": object_id, "written": True, "points": len(pts), "seconds": time.perf_counter() - t0}


def scene_table_poses(root, scene_id: int, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """(object_ids (n,), poses (n, 4, 4) T_table_from_object) of a written scene,
    from frame 0 of ``camera``: ``cam0_wrt_table @ camera_poses[0] @ meta poses``.
    FileNotFoundError / ValueError from the reader for missing or bad files, and
    ValueError when the meta lists other objects than object_id_list.txt."""
    from jaxgrasp.data import graspnet, layout

    r = graspnet.GraspNetRoot(root)
    ids = np.asarray(r.object_ids(scene_id))
    meta = graspnet.read_meta(layout.frame_path(root, scene_id, camera, "meta", 0))
    if not np.array_equal(meta["object_ids"], ids):
        raise ValueError(f"scene {scene_id}: meta of frame 0 lists objects {meta['object_ids'].tolist()}, "
                         f"object_id_list.txt {ids.tolist()}")
    t = r.cam0_wrt_table(scene_id, camera) @ r.camera_poses(scene_id, camera)[0]
    return ids, t[None] @ meta["poses"]


def make_collision_labels(root: str, scene_id: int, cfg_dict: dict) -> dict[str, Any]:
    """Write collision_label/scene_%04d/collision_labels.npz for one written scene
    whose objects' grasp labels exist (skipped when a complete file consistent with
    them is there). Returns {"scene_id", "written", "seconds"}."""
    import ml_collections

    from jaxgrasp.data import graspnet, labels, layout, scenes

    cfg = ml_collections.ConfigDict(cfg_dict)
    t0 = time.perf_counter()
    ids, poses = scene_table_poses(root, scene_id, cfg.cameras[0])
    grids = [_grasp_labels_ok(root, int(i)) for i in ids]
    if any(g is None for g in grids):
        missing = [int(i) for i, g in zip(ids, grids) if g is None]
        raise FileNotFoundError(f"scene {scene_id}: grasp labels missing or incomplete for objects {missing}")
    h = _npz_headers(layout.collision_label_path(root, scene_id))
    if h is not None and sorted(h) == sorted(f"arr_{i}" for i in range(len(ids))) \
            and all(h[f"arr_{i}"] == (g, "|b1") for i, g in enumerate(grids)):
        return {"scene_id": scene_id, "written": False, "seconds": time.perf_counter() - t0}
    r = graspnet.GraspNetRoot(root)
    labs = [r.load_grasp_labels(int(i))._asdict() for i in ids]
    meshes = [scenes.library_object(int(i), cfg.library_seed) for i in ids]
    arrs = labels.scene_collision_labels(labs, meshes, poses, spacing=cfg.label_collision_spacing)
    labels.write_collision_labels(root, scene_id, arrs)
    return {"scene_id": scene_id, "written": True, "seconds": time.perf_counter() - t0}


def derived_frames(cfg) -> list[tuple[str, int]]:
    """(camera, ann_id) of the frames whose derived labels ``cfg`` asks for."""
    return [(c, a) for c in cfg.cameras for a in range(0, cfg.num_views, cfg.derived_view_stride)]


def derived_kinds(cfg, where: str = "derived_kinds") -> tuple[str, ...]:
    """The derived label kinds ``cfg`` asks for (``derived_kinds``; all of
    ``derived.DERIVED_KINDS`` for a config without the key); ValueError naming
    ``where`` for bad ones."""
    from jaxgrasp.data import derived

    return derived.check_derived_kinds(cfg.get("derived_kinds", derived.DERIVED_KINDS), where)


def make_derived(root: str, scene_id: int, cfg_dict: dict) -> dict[str, Any]:
    """Write the derived labels (``derived_kinds``: graspness, economic, HGGD 2-D)
    of one scene's selected frames (``derived_frames``), skipping complete frames.
    Returns {"scene_id", "written" (frames), "seconds"}."""
    import ml_collections

    from jaxgrasp.data import derived, graspnet

    cfg = ml_collections.ConfigDict(cfg_dict)
    kinds = derived_kinds(cfg)
    t0 = time.perf_counter()
    todo = [(c, a) for c, a in derived_frames(cfg)
            if not derived.frame_derived_complete(root, scene_id, c, a, kinds)]
    if todo:
        r = graspnet.GraspNetRoot(root)
        src = derived.scene_grasp_source(r, scene_id)
        pts = [r.load_model_points(o.object_id) for o in src.objects] if "hggd" in kinds else None
        for c, a in todo:
            derived.write_frame_derived(r, scene_id, c, a, scene=src, model_points=pts, kinds=kinds)
    return {"scene_id": scene_id, "written": len(todo), "seconds": time.perf_counter() - t0}


def labels_complete(root, scene_ids: Sequence[int], object_ids: Sequence[int]) -> bool:
    """Every object's grasp_label file and every scene's collision_label file in place
    (headers only; collision arrays consistent with the grasp labels' grids)."""
    from jaxgrasp.data import graspnet, layout

    grids = {int(i): _grasp_labels_ok(root, int(i)) for i in object_ids}
    if any(g is None for g in grids.values()):
        return False
    r = graspnet.GraspNetRoot(root)
    for s in scene_ids:
        h = _npz_headers(layout.collision_label_path(root, s))
        try:
            ids = [int(i) for i in r.object_ids(s)]
        except (FileNotFoundError, ValueError):
            return False
        if h is None or sorted(h) != sorted(f"arr_{i}" for i in range(len(ids))):
            return False
        if any(grids.get(oid) is None or h[f"arr_{k}"][0] != grids[oid] for k, oid in enumerate(ids)):
            return False
    return True


# ---------------------------------------------------------------------------
# stage 2: scenes (one process a scene)
# ---------------------------------------------------------------------------


def _settle(plan: ScenePlan, cfg):
    from jaxgrasp.data import scenes

    last = None
    for attempt in range(cfg.settle_attempts):
        seed = plan.seed if attempt == 0 else _seed(plan.seed, attempt)
        s = scenes.settle(list(plan.object_ids), seed, library_seed=cfg.library_seed)
        if s.valid:
            return s, attempt + 1
        last = s
    raise RuntimeError(
        f"scene {plan.scene_id}: objects {plan.object_ids} did not settle cleanly in {cfg.settle_attempts} "
        f"attempts (last: status {last.status}, MuJoCo penetration {last.max_penetration * 1e3:.2f} mm, "
        f"mesh penetration {last.max_mesh_penetration * 1e3:.2f} mm, supported {last.supported.tolist()}); "
        "raise settle_attempts or change the seed")


def make_scene(root: str, plan: ScenePlan, cfg_dict: dict) -> dict[str, Any]:
    """Settle, render and write one scene (skipping frames already on disk).
    Runs in a worker process; returns its stats."""
    import ml_collections

    from jaxgrasp import camera as cam_lib
    from jaxgrasp.data import layout, noise, render, scenes

    cfg = ml_collections.ConfigDict(cfg_dict)
    root = pathlib.Path(root)
    t0 = time.perf_counter()
    settled, attempts = _settle(plan, cfg)
    t_settle = time.perf_counter() - t0
    ids = [int(i) for i in settled.object_ids]
    meshes = [scenes.library_object(i, cfg.library_seed) for i in ids]
    names = [m.name for m in meshes]
    threads = max(1, (os.cpu_count() or 1) // max(1, cfg.workers))  # the worker processes share the cores
    renderer = render.SceneRenderer(meshes, settled.poses, ids, seed=_seed(plan.seed, 7), num_threads=threads)
    frames = 0
    t_render = t_noise = t_write = 0.0
    try:
        for ci, camera in enumerate(cfg.cameras):
            intr = cam_lib.intrinsics_preset(camera, cfg.width, cfg.height)
            table_from_cams = render.camera_arc(cfg.num_views, seed=_seed(plan.seed, 11, ci))
            camera_poses, cam0_wrt_table = render.arc_files(table_from_cams)
            layout.write_scene_static(root, plan.scene_id, ids, camera, camera_poses, cam0_wrt_table, intr.matrix())
            model = noise.PRESETS[camera] if cfg.depth_noise else None
            for ann in layout.missing_frames(root, plan.scene_id, camera, cfg.num_views):
                ta = time.perf_counter()
                fr = renderer.render(table_from_cams[ann], intr, view=ci * 10_000 + ann)
                tb = time.perf_counter()
                depth = fr.depth
                if model is not None:
                    depth = noise.apply_depth_noise(depth, model, _seed(plan.seed, 13, ci, ann), intrinsics=intr,
                                                    cos_incidence=fr.cos_incidence)
                tc = time.perf_counter()
                poses_cam = np.linalg.inv(table_from_cams[ann]) @ settled.poses
                layout.write_frame(root, plan.scene_id, camera, ann, rgb=fr.rgb, depth_mm=cam_lib.metres_to_depth_mm(depth),
                                   label=fr.label, object_ids=ids, poses_cam=poses_cam, K=intr.matrix(), obj_names=names)
                td = time.perf_counter()
                t_render += tb - ta
                t_noise += tc - tb
                t_write += td - tc
                frames += 1
    finally:
        renderer.close()
    return {"scene_id": plan.scene_id, "split": plan.split, "objects": len(ids), "removed": len(settled.removed_ids),
            "attempts": attempts, "settle_s": t_settle, "frames": frames, "render_s": t_render,
            "noise_s": t_noise, "write_s": t_write, "wall_s": time.perf_counter() - t0}


_NOT_IN_MANIFEST = ("workers", "label_devices", "label_threads_per_device")
"""Config fields that choose where the work runs, not what is written: a root made with other
values of them is the same dataset (and resumes)."""


def _label_devices(cfg) -> list | None:
    """The JAX devices the label tasks run on in this process (``label_threads_per_device``
    threads each, default 2), or None = in the worker processes (on their CPU).
    ``cfg.label_devices``: "workers", "devices" (every local device: several GPUs, or the CPU
    devices of --xla_force_host_platform_device_count), "auto" (devices when JAX's default
    backend is an accelerator). ValueError for a bad mode or thread count."""
    mode = cfg.get("label_devices", "auto")
    if mode not in ("auto", "workers", "devices"):
        raise ValueError(f"synth config: label_devices must be 'auto', 'workers' or 'devices', got {mode!r}")
    per = cfg.get("label_threads_per_device", 2)
    if isinstance(per, bool) or not isinstance(per, int) or per < 1:
        raise ValueError(f"synth config: label_threads_per_device must be an int >= 1, got {per!r}")
    if mode == "workers" or not (cfg.labels or cfg.derived):
        return None
    import jax

    if mode == "auto" and jax.default_backend() == "cpu":
        return None
    return list(jax.local_devices())


class _DevicePool:
    """Threads, ``per_device`` per JAX device (two overlap one task's host work, the surface
    sampling, candidate selection and file writes, with the other's device work); a task runs
    under ``jax.default_device`` of its thread's device and its result dict gets ``"device"``
    (the device's string)."""

    def __init__(self, devices, per_device: int = 1):
        import queue
        import threading

        self._free: queue.Queue = queue.Queue()
        for _ in range(per_device):
            for d in devices:
                self._free.put(d)
        self._local = threading.local()
        self._ex = futures.ThreadPoolExecutor(len(devices) * per_device, initializer=self._init,
                                              thread_name_prefix="jaxgrasp-label-device")

    def _init(self):
        self._local.device = self._free.get()

    def _call(self, fn, *args):
        import jax

        dev = self._local.device
        with jax.default_device(dev):
            out = fn(*args)
        return {**out, "device": str(dev)}

    def submit(self, fn, *args):
        return self._ex.submit(self._call, fn, *args)

    def shutdown(self):
        self._ex.shutdown(wait=True, cancel_futures=True)


def _worker_init(parent: int | None = None) -> None:
    # Scene workers need no accelerator (C MuJoCo, Embree / open3d, numpy): keep their
    # JAX on the CPU so a dozen processes do not each take a GPU context and memory.
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    if parent is not None:  # a killed parent (SIGKILL, `timeout`) must not leave workers running on
        import threading

        threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True).start()


def _exit_with_parent(parent: int, every: float = 1.0) -> None:
    """Worker watchdog: end this process (mid-task; every file is written atomically, so a
    resumed run redoes the task) once its parent ``parent`` is gone (re-parented)."""
    while os.getppid() == parent:
        time.sleep(every)
    os._exit(3)


def _cfg_dict(cfg) -> dict:
    return json.loads(json.dumps(cfg.to_dict(), default=list))


def manifest(cfg) -> dict[str, Any]:
    """The root's manifest: what the data depends on, not where the work runs (``_NOT_IN_MANIFEST``).
    Keys at the value roots made before them had (no thickness floor; every derived kind, in any
    order) are left out, so those roots resume."""
    from jaxgrasp.data import derived

    return {"generator": "jaxgrasp.synth",
            "config": {k: v for k, v in _cfg_dict(cfg).items() if k not in _NOT_IN_MANIFEST
                       and not (k == "min_object_thickness" and not v)
                       and not (k == "derived_kinds" and set(derived_kinds(cfg)) == set(derived.DERIVED_KINDS))}}


def run(cfg, out: str | os.PathLike, *, overwrite: bool = False, quiet: bool = False) -> dict[str, Any]:
    """Generate (or resume) the dataset of ``cfg`` under ``out``; returns the summary."""
    from jaxgrasp.data import derived, layout

    _check_config(cfg)
    t0 = time.perf_counter()
    root = layout.prepare_root(out, manifest(cfg), overwrite=overwrite)
    plans = plan_scenes(cfg)
    used = sorted({i for p in plans for i in p.object_ids})
    from jaxgrasp.data import objects

    model_ids = list(range(objects.NUM_OBJECTS)) if cfg.all_models else used
    stats: dict[str, Any] = {"root": str(root), "variant": cfg.variant}
    todo = [p for p in plans if not layout.scene_complete(root, p.scene_id, tuple(cfg.cameras), cfg.num_views)]
    stats["scenes_skipped"] = len(plans) - len(todo)
    cfg_d = _cfg_dict(cfg)
    # Models, object labels and scenes are independent (all made from the library meshes,
    # not the files), so they share one pool; models first (their SDFs are the longest
    # tasks). Collision labels read the written scenes and grasp labels: a second phase
    # in the same pool.
    phase1 = [(make_model, oid) for oid in model_ids] + [(make_scene, p) for p in todo]
    if cfg.labels:
        # label tasks after the models (both per object; the SDFs are the longest tasks)
        phase1 = phase1[:len(model_ids)] + [(make_labels, oid) for oid in model_ids] + phase1[len(model_ids):]
    # collision labels need every scene written and its objects' grasp labels: a second phase
    phase2 = [(make_collision_labels, p.scene_id) for p in plans] if cfg.labels else []
    # derived labels read the collision labels: a third phase
    phase3 = [(make_derived, p.scene_id) for p in plans] if cfg.derived else []
    by_fn: dict[Any, list] = {make_model: [], make_scene: [], make_labels: [], make_collision_labels: [],
                              make_derived: []}
    t1 = time.perf_counter()
    devices = _label_devices(cfg)
    on_dev = (make_labels, make_collision_labels) if devices else ()
    n_pool = max(len([t for t in ph if t[0] not in on_dev]) for ph in (phase1, phase2, phase3))
    workers = min(cfg.workers, n_pool)
    bar = _progress(total=len(phase1) + len(phase2) + len(phase3), desc="models + scenes + labels", disable=quiet)
    times = []
    pool = dpool = None
    try:
        if workers > 1:
            # spawn, not fork: a parent with JAX initialised must not be forked
            pool = futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                               initializer=_worker_init, initargs=(os.getpid(),))
        if devices:
            dpool = _DevicePool(devices, cfg.get("label_threads_per_device", 2))

        def submit(fn, arg):
            if fn in on_dev:
                return dpool.submit(fn, str(root), arg, cfg_d)
            if pool is not None:
                return pool.submit(fn, str(root), arg, cfg_d)
            done = futures.Future()  # no pool: run here, in order
            try:
                done.set_result(fn(str(root), arg, cfg_d))
            except BaseException as e:  # noqa: BLE001 (re-raised by job.result())
                done.set_exception(e)
            return done

        for phase in (phase1, phase2, phase3):
            jobs = {}
            try:
                for fn, arg in phase:
                    jobs[submit(fn, arg)] = fn
                for job in futures.as_completed(jobs):
                    by_fn[jobs[job]].append(job.result())
                    bar.update(1)
            except BaseException:
                for j in jobs:
                    j.cancel()
                raise
            times.append(time.perf_counter())
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        if dpool is not None:
            dpool.shutdown()
    models, results = by_fn[make_model], by_fn[make_scene]
    labs, cols = by_fn[make_labels], by_fn[make_collision_labels]
    stats["labels_written"] = sum(m["written"] for m in labs)
    stats["labels_s_mean"] = (float(np.mean([m["seconds"] for m in labs if m["written"]]))
                              if stats["labels_written"] else None)
    stats["label_points_mean"] = float(np.mean([m["points"] for m in labs])) if labs else None
    stats["label_devices"] = ({d: sum(1 for r in labs + cols if r.get("device") == d)
                               for d in sorted({r["device"] for r in labs + cols})} if devices else None)
    stats["collision_labels_written"] = sum(c["written"] for c in cols)
    stats["collision_s_mean"] = (float(np.mean([c["seconds"] for c in cols if c["written"]]))
                                 if stats["collision_labels_written"] else None)
    stats["collision_phase_s"] = times[1] - times[0] if cfg.labels and len(times) >= 2 else None
    ders = by_fn[make_derived]
    stats["derived_frames_written"] = sum(d["written"] for d in ders)
    stats["derived_ms_per_frame"] = (1e3 * sum(d["seconds"] for d in ders) / stats["derived_frames_written"]
                                     if stats["derived_frames_written"] else None)
    stats["derived_phase_s"] = times[2] - times[1] if cfg.derived and len(times) >= 3 else None
    stats["models_written"] = sum(m["written"] for m in models)
    stats["models_skipped"] = len(models) - stats["models_written"]
    stats["model_s_mean"] = float(np.mean([m["seconds"] for m in models if m["written"]])) if stats["models_written"] else None
    results.sort(key=lambda r: r["scene_id"])
    stats["scenes_written"] = len(results)
    stats["scenes_s"] = (times[0] if times else time.perf_counter()) - t1  # phase 1: models (+ labels) + scenes
    frames = sum(r["frames"] for r in results)
    stats["frames_written"] = frames
    if results:
        stats["settle_s_per_scene"] = float(np.mean([r["settle_s"] for r in results]))
        rs = sum(r["render_s"] for r in results)
        stats["render_fps_per_process"] = frames / rs if rs else None
        stats["noise_ms_per_frame"] = 1e3 * sum(r["noise_s"] for r in results) / max(frames, 1)
        stats["write_ms_per_frame"] = 1e3 * sum(r["write_s"] for r in results) / max(frames, 1)
        stats["frames_per_s_overall"] = frames / stats["scenes_s"]  # models included
    stats["scenes"] = results
    stats["total_s"] = time.perf_counter() - t0
    stats["complete"] = all(layout.scene_complete(root, p.scene_id, tuple(cfg.cameras), cfg.num_views) for p in plans)
    if cfg.labels:
        stats["complete"] = stats["complete"] and labels_complete(root, [p.scene_id for p in plans], model_ids)
    if cfg.derived:
        stats["complete"] = stats["complete"] and all(
            derived.frame_derived_complete(root, p.scene_id, c, a, derived_kinds(cfg))
            for p in plans for c, a in derived_frames(cfg))
    (root / SUMMARY_NAME).write_text(json.dumps(stats, indent=2) + "\n")
    return stats


def _print_summary(s: dict[str, Any]) -> None:
    def f(key, fmt="{:.2f}"):
        v = s.get(key)
        return "-" if v is None else fmt.format(v)

    print(f"jaxgrasp.synth ({s['variant']}) -> {s['root']}")
    print(f"  models: {s['models_written']} written ({f('model_s_mean', '{:.1f}')} s each), {s['models_skipped']} already there")
    print(f"  scenes: {s['scenes_written']} written, {s['scenes_skipped']} already complete; models + scenes{' + labels' if s.get('label_points_mean') is not None else ''} {f('scenes_s', '{:.1f}')} s")
    print(f"  frames: {s['frames_written']} written; settle {f('settle_s_per_scene')} s/scene, "
          f"render {f('render_fps_per_process', '{:.1f}')} frames/s a process, noise {f('noise_ms_per_frame', '{:.1f}')} ms "
          f"and write {f('write_ms_per_frame', '{:.1f}')} ms a frame, {f('frames_per_s_overall', '{:.1f}')} frames/s overall")
    if s.get("label_points_mean") is not None:  # the labels stage ran
        print(f"  labels: {s['labels_written']} objects written ({f('labels_s_mean', '{:.1f}')} s each, "
              f"{f('label_points_mean', '{:.0f}')} grasp points an object), {s['collision_labels_written']} scenes' "
              f"collision labels ({f('collision_s_mean', '{:.1f}')} s each; phase {f('collision_phase_s', '{:.1f}')} s)")
    if s.get("derived_phase_s") is not None:
        print(f"  derived labels: {s['derived_frames_written']} frames written "
              f"({f('derived_ms_per_frame', '{:.0f}')} ms each; phase {f('derived_phase_s', '{:.1f}')} s)")
    print(f"  total {f('total_s', '{:.1f}')} s; complete: {s['complete']}; summary in {SUMMARY_NAME}")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jaxgrasp.synth", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=DEFAULT_CONFIG + ":tiny",
                    help="configs/synth.py[:variant] (tiny | small | full, optionally _clean; default tiny)")
    ap.add_argument("--out", required=True, help="dataset root to create or resume")
    ap.add_argument("--workers", type=int, default=None, help="scene processes (default: the config's)")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace a jaxgrasp dataset made with another config in --out (deletes its generated folders)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("overrides", nargs="*", help="config overrides key=value (e.g. scenes.train=3 num_views=8)")
    args = ap.parse_args(argv)
    cfg = config_lib.load_config(args.config)
    config_lib.apply_overrides(cfg, args.overrides)
    if args.workers is not None:
        cfg.workers = args.workers
    try:
        summary = run(cfg, args.out, overwrite=args.overwrite, quiet=args.quiet)
    except (ValueError, RuntimeError, FileNotFoundError, TypeError) as e:
        print(f"jaxgrasp.synth: error: {e}", file=sys.stderr)
        return 2
    _print_summary(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
