"""``python -m jaxgrasp.detect``: run a trained grasp model on RGB-D frames.

Usage::

    # one frame (16-bit depth PNG in mm, 8-bit colour PNG); grasps as an (G, 17) .npy
    python -m jaxgrasp.detect --workdir DIR --rgb a.png --depth b.png --camera realsense --out grasps.npy
    # every frame of a GraspNet-layout root's test scenes, into the reference dump layout
    python -m jaxgrasp.detect --workdir DIR --root ROOT --dump DUMP [--split seen|similar|novel|all|custom]
        [--scenes ...] [--anns ...] [--camera realsense]

Pipeline of one frame (``Detector``):

1. input: ``batches.sample_frame`` with the training config's ``data.num_points``
   (N) and ``data.workspace`` (a dataset frame; GSNet / EconomicGrasp test on
   the same workspace as they train on), no augmentation; the pixels are drawn
   with ``np.random.default_rng(SeedSequence(detect.seed, spawn_key=(scene,
   ann)))``, so a frame's grasps are reproducible. A single RGB-D pair has no
   table pose or labels: its pool is every pixel with depth in
   (0, ``--max-depth``] m (``workspace=None``).
2. model: the registered model of the workdir's ``config.json``
   (``jaxgrasp.train.MODELS``), its parameters from the latest (or
   ``--step``) checkpoint, in eval mode (BatchNorm running statistics, no
   dropout, argmax views); ``model.predict(points, mask) -> Grasps (B, M)``.
3. post-processing (``models.economic.postprocess``, vmapped over frames):
   ``gripper_collision`` against the frame's N input points (optional,
   ``detect.collision``), NMS 0.03 m / 30 deg, the top ``detect.top_k``
   (0 = every seed) by score.

Frames: camera frame (OpenCV: x right, y down, z forward), metres; the records
are GraspNet-1Billion's 17 values (``jaxgrasp.grasp``), object id -1.
Steps 2-3 are one jitted function of (state, points (B, N, 3), mask (B, N));
frames are batched ``--batch-size`` at a time (the last batch padded with
masked copies, so every call has the same shapes).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

__all__ = ["Detector", "load_config_json", "single_frame", "main"]


def load_config_json(workdir: str | os.PathLike) -> ml_collections.ConfigDict:
    """The resolved config ``<workdir>/config.json`` a training run saved, as a ConfigDict
    (lists back to tuples, as the config files write them)."""
    path = pathlib.Path(workdir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"detect: no trained run at {workdir} (expected {path}, written by "
                                "python -m jaxgrasp.train)")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"detect: {path} is not valid JSON ({e})") from e

    def fix(x):
        if isinstance(x, dict):
            return {k: fix(v) for k, v in x.items()}
        if isinstance(x, list):
            return tuple(fix(v) for v in x)
        return x

    return ml_collections.ConfigDict(fix(raw))


def _detect_cfg(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """The config's ``detect`` section, with defaults for configs saved before it existed."""
    d = ml_collections.ConfigDict({"top_k": 0, "collision": True, "approach_dist": 0.05,
                                   "max_collision_points": 0, "seed": 0, "batch_size": 1})
    if "detect" in config:
        for k, v in config.detect.items():
            d[k] = v
    return d


class Detector:
    """A trained model and its jitted inference (module docstring).

    Build with ``Detector.from_workdir(dir)`` or ``Detector(config, model)``
    (an in-memory model, e.g. the trainer's). ``top_k`` / ``collision`` default
    to the config's ``detect`` section.
    """

    def __init__(self, config: ml_collections.ConfigDict, model: nnx.Module, *, top_k: int | None = None,
                 collision: bool | None = None):
        d = _detect_cfg(config)
        self.config = config
        self.num_points = int(config.data.num_points)
        self.workspace = config.data.workspace
        self.seed = int(d.seed)
        self.top_k = int(d.top_k if top_k is None else top_k) or int(config.model.num_seeds)
        self.collision = bool(d.collision if collision is None else collision)
        if self.top_k < 1:
            raise ValueError(f"Detector: expected top_k >= 1, got {self.top_k}")
        if not hasattr(model, "predict"):
            raise TypeError(f"Detector: the model {type(model).__name__} has no predict(points, mask) method")
        model.eval()
        self.graphdef, self.state = nnx.split(model)
        approach, max_pts = float(d.approach_dist), int(d.max_collision_points)
        top_k_, collision_ = self.top_k, self.collision
        graphdef = self.graphdef

        def infer(state, points, mask):
            from jaxgrasp.models import economic

            m = nnx.merge(graphdef, state)
            g = m.predict(points, mask)
            return jax.vmap(lambda gg, p, pm: economic.postprocess(
                gg, p, pm, top_k=top_k_, collision=collision_, approach_dist=approach,
                max_collision_points=max_pts))(g, points, mask)

        self._infer = jax.jit(infer)

    @classmethod
    def from_workdir(cls, workdir: str | os.PathLike, step: int | None = None, **kw) -> "Detector":
        """The model of a training run: ``config.json`` + the latest (or ``step``) checkpoint."""
        from jaxgrasp import train as T

        config = load_config_json(workdir)
        model, step = T.load_model(config, workdir, step)
        det = cls(config, model, **kw)
        det.step = step
        return det

    # ---- input --------------------------------------------------------------

    def frame_input(self, frame: Any, *, workspace: Any = "config") -> tuple[np.ndarray, np.ndarray]:
        """One ``graspnet.Frame`` -> points (N, 3) float32 camera frame m, mask (N,) bool.

        ``workspace="config"`` = the training config's ``data.workspace``; None =
        every valid-depth pixel. The draw is seeded by (detect.seed, scene, ann).
        """
        from jaxgrasp.data import batches

        ws = self.workspace if workspace == "config" else workspace
        rng = np.random.default_rng(np.random.SeedSequence(
            self.seed, spawn_key=(int(frame.scene_id) % 2**31, int(frame.ann_id) % 2**31)))
        s = batches.sample_frame(frame, self.num_points, rng, workspace=ws, augment=None, max_objects=max(
            int(self.config.data.max_objects), int(frame.num_objects)))
        return s["points"].astype(np.float32), np.asarray(s["point_valid"], bool)

    # ---- inference ------------------------------------------------------------

    def detect_points(self, points: Any, mask: Any | None = None):
        """points (B, N, 3) float32 camera frame m, mask (B, N) bool (None = all) ->
        ``Grasps`` (B, top_k) on the device, sorted by descending score, invalid rows padded."""
        points = jnp.asarray(points, jnp.float32)
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"Detector.detect_points: expected points (B, N, 3), got {tuple(points.shape)}")
        mask = jnp.ones(points.shape[:2], bool) if mask is None else jnp.asarray(mask, bool)
        if mask.shape != points.shape[:2]:
            raise ValueError(f"Detector.detect_points: expected mask {tuple(points.shape[:2])}, got {tuple(mask.shape)}")
        return self._infer(self.state, points, mask)

    def detect_frames(self, frames: Sequence[Any], *, workspace: Any = "config") -> list[np.ndarray]:
        """Frames -> one (G_i, 17) float32 record array each (valid rows, by descending score)."""
        if not frames:
            return []
        xs = [self.frame_input(f, workspace=workspace) for f in frames]
        pts = np.stack([x[0] for x in xs])
        msk = np.stack([x[1] for x in xs])
        g = jax.device_get(self.detect_points(pts, msk))
        out = []
        for i in range(len(frames)):
            gi = jax.tree_util.tree_map(lambda x: np.asarray(x[i]), g)
            out.append(gi.to_numpy().astype(np.float32))
        return out

    def dump_root(self, root: Any, dump: str | os.PathLike, frames: Sequence[tuple[int, int]], camera: str, *,
                  batch_size: int | None = None, overwrite: bool = True, quiet: bool = True) -> dict[str, Any]:
        """Detect on ``frames`` [(scene, ann)] of ``root`` (a ``GraspNetRoot``) and write
        ``<dump>/scene_%04d/<camera>/%04d.npy``. Batches of ``batch_size`` frames
        (default ``detect.batch_size``), the last one padded. Returns counts and timing."""
        from tqdm import tqdm

        from jaxgrasp.grasp import dump_path, save_dump

        bs = int(batch_size or _detect_cfg(self.config).batch_size)
        if bs < 1:
            raise ValueError(f"Detector.dump_root: expected batch_size >= 1, got {bs}")
        todo = [(s, a) for s, a in frames if overwrite or not dump_path(dump, s, camera, a).is_file()]
        t0 = time.perf_counter()
        n_grasps = 0
        bar = tqdm(total=len(todo), desc="detect", disable=quiet, file=sys.stderr)
        for k in range(0, len(todo), bs):
            chunk = todo[k:k + bs]
            xs = [self.frame_input(root.load_frame(s, camera, a, check=False)) for s, a in chunk]
            pad = bs - len(xs)
            pts = np.stack([x[0] for x in xs] + [xs[0][0]] * pad)
            msk = np.stack([x[1] for x in xs] + [np.zeros_like(xs[0][1])] * pad)
            g = jax.device_get(self.detect_points(pts, msk))
            for i, (s, a) in enumerate(chunk):
                gi = jax.tree_util.tree_map(lambda x: np.asarray(x[i]), g)
                arr = gi.to_numpy().astype(np.float32)
                save_dump(dump, s, camera, a, arr)
                n_grasps += len(arr)
            bar.update(len(chunk))
        bar.close()
        dt = time.perf_counter() - t0
        return {"frames": len(todo), "skipped": len(frames) - len(todo), "grasps": n_grasps, "seconds": dt}


def single_frame(rgb_path: str | os.PathLike, depth_path: str | os.PathLike, camera: str, *,
                 intrinsics: Sequence[float] | None = None, factor_depth: float = 1000.0):
    """An RGB-D pair as a ``graspnet.Frame`` without labels or poses (scene / ann id -1).

    rgb: 8-bit 3-channel PNG (read as RGB); depth: 16-bit PNG in 1 / factor_depth m,
    same size. Intrinsics: ``fx, fy, cx, cy`` in pixels, or the ``camera`` preset
    scaled to the image size.
    """
    from jaxgrasp import camera as C
    from jaxgrasp.data import graspnet as G

    depth = C.read_depth_png(depth_path)
    rgb = G._read_rgb(pathlib.Path(rgb_path), "detect")
    if rgb.shape[:2] != depth.shape:
        raise ValueError(f"detect: colour {rgb.shape[:2]} and depth {depth.shape} images differ in size")
    h, w = depth.shape
    if intrinsics is None:
        intr = C.intrinsics_preset(camera, w, h)
    else:
        if len(intrinsics) != 4:
            raise ValueError(f"detect: expected intrinsics fx fy cx cy, got {list(intrinsics)}")
        intr = C.Intrinsics(*(float(v) for v in intrinsics), width=w, height=h)
    if not (np.isfinite(factor_depth) and factor_depth > 0):
        raise ValueError(f"detect: expected factor_depth > 0, got {factor_depth}")
    if not np.any(depth):
        raise ValueError(f"detect: {depth_path} has no valid depth (every pixel is 0)")
    eye = np.eye(4)
    return G.Frame(scene_id=-1, camera=camera, ann_id=-1, rgb=rgb, depth=depth,
                   label=np.zeros(depth.shape, np.uint8), intrinsics=intr, factor_depth=float(factor_depth),
                   object_ids=np.zeros((0,), np.int64), poses=np.zeros((0, 4, 4)), camera_pose=eye,
                   cam0_wrt_table=eye)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m jaxgrasp.detect``; returns the exit status (0 ok, 2 bad input)."""
    ap = argparse.ArgumentParser(prog="python -m jaxgrasp.detect", description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", required=True, help="a python -m jaxgrasp.train run folder")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    ap.add_argument("--rgb", help="one frame: 8-bit colour PNG")
    ap.add_argument("--depth", help="one frame: 16-bit depth PNG (mm unless --factor-depth)")
    ap.add_argument("--out", help="one frame: output (G, 17) .npy of GraspNet records")
    ap.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                    help="one frame: pinhole intrinsics (default: the --camera preset scaled to the image)")
    ap.add_argument("--factor-depth", type=float, default=1000.0, help="one frame: depth units per metre")
    ap.add_argument("--max-depth", type=float, default=1.0, help="one frame: ignore depth beyond this (m)")
    ap.add_argument("--root", help="dataset root in the GraspNet-1Billion layout")
    ap.add_argument("--dump", help="output dump <dump>/scene_%%04d/<camera>/%%04d.npy")
    ap.add_argument("--camera", default="realsense", choices=("realsense", "kinect"))
    ap.add_argument("--split", default="all", choices=("seen", "similar", "novel", "all", "custom"))
    ap.add_argument("--scenes", type=int, nargs="*", default=None, help="scene ids (with --split custom)")
    ap.add_argument("--anns", type=int, nargs="*", default=None, help="frame ids (default: every frame)")
    ap.add_argument("--batch-size", type=int, default=None, help="frames a call (default: detect.batch_size)")
    ap.add_argument("--top-k", type=int, default=None, help="grasps kept a frame after NMS (default: detect.top_k)")
    ap.add_argument("--no-collision", action="store_true", help="skip the gripper collision filter")
    ap.add_argument("--skip-existing", action="store_true", help="--root: keep frames whose dump file exists")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    single = args.rgb is not None or args.depth is not None
    try:
        if single == (args.root is not None):
            raise ValueError("give either --rgb/--depth/--out (one frame) or --root/--dump (a dataset)")
        if single and not (args.rgb and args.depth and args.out):
            raise ValueError("one frame needs --rgb, --depth and --out")
        if not single and not args.dump:
            raise ValueError("--root needs --dump")
        if not 0 < args.max_depth <= 10:
            raise ValueError(f"--max-depth: expected (0, 10] m, got {args.max_depth}")
        det = Detector.from_workdir(args.workdir, args.step, top_k=args.top_k,
                                    collision=False if args.no_collision else None)
        if single:
            frame = single_frame(args.rgb, args.depth, args.camera, intrinsics=args.intrinsics,
                                 factor_depth=args.factor_depth)
            far = frame.depth.astype(np.float64) / frame.factor_depth > args.max_depth
            depth = np.where(far, 0, frame.depth).astype(frame.depth.dtype)
            if not np.any(depth):
                raise ValueError(f"detect: no depth within --max-depth {args.max_depth} m in {args.depth}")
            import dataclasses

            frame = dataclasses.replace(frame, depth=depth)
            t0 = time.perf_counter()
            (g,) = det.detect_frames([frame], workspace=None)
            dt = time.perf_counter() - t0
            out = pathlib.Path(args.out)
            out.parent.mkdir(parents=True, exist_ok=True)
            np.save(out, g, allow_pickle=False)
            best = f"; best score {g[0, 0]:.3f} at {np.round(g[0, 13:16], 3).tolist()} m" if len(g) else ""
            print(f"detect: {len(g)} grasps -> {out} ({dt:.2f} s incl. compilation, checkpoint step {det.step}){best}")
            return 0
        from jaxgrasp.baseline import _frames
        from jaxgrasp.data import graspnet as G

        root = G.GraspNetRoot(args.root)
        frames = _frames(root, args.split, args.scenes, args.anns, args.camera)
        res = det.dump_root(root, args.dump, frames, args.camera, batch_size=args.batch_size,
                            overwrite=not args.skip_existing, quiet=args.quiet)
    except (ValueError, FileNotFoundError, TypeError) as e:
        print(f"jaxgrasp.detect: error: {e}", file=sys.stderr)
        return 2
    rate = res["frames"] / res["seconds"] if res["frames"] and res["seconds"] > 0 else 0.0
    print(f"detect: {res['frames']} frames written, {res['skipped']} skipped (exist), "
          f"{res['grasps'] / max(res['frames'], 1):.1f} grasps a frame, {rate:.2f} frames/s -> {args.dump} "
          f"(checkpoint step {det.step})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
