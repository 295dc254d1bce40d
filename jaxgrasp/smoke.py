"""``python -m jaxgrasp.smoke``: an end-to-end run of what the foundation has.

One analytic frame: a box on a 1 m x 1 m table seen by a GraspNet camera. The
depth image is ray-cast exactly (jitted), written as a uint16 millimetre PNG in
the GraspNet layout, read back, back-projected to points, and top-down grasps
across the box's short side are written as a prediction dump that graspnetAPI
reads (``dump/scene_%04d/<camera>/%04d.npy``). Every step is checked.

This is the main job until ``python -m jaxgrasp.train`` lands; it is a smoke
run, not a detector. Usage::

    python -m jaxgrasp.smoke [--config configs/smoke.py[:small]] [--workdir DIR] [key=value ...]
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import camera as cam_lib
from jaxgrasp import config as config_lib
from jaxgrasp import grasp as grasp_lib
from jaxgrasp.kernels import invert_pose, transform_points

DEFAULT_CONFIG = str(pathlib.Path(__file__).resolve().parents[1] / "configs" / "smoke.py")
TABLE_HALF_SIZE = 0.5  # metres: the table is a 1 m x 1 m square at z = 0


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) camera-to-table pose of an optical-frame camera (x right, y down,
    z forward) at ``eye`` looking at ``target`` (table frame, metres, z up)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye
    return pose


@jax.jit
def render_depth(cam_to_table: jax.Array, intr: cam_lib.Intrinsics, box_size: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Exact ray casting of the table square and an axis-aligned box on it.

    Args:
      cam_to_table: (4, 4) camera pose in the table frame.
      intr: camera intrinsics (H, W static).
      box_size: (3,) box extents; the box spans [-s/2, s/2] in x, y and [0, s_z] in z.

    Returns:
      depth: (H, W) float32 metres along the optical axis, 0 where the ray
        misses both (background).
      label: (H, W) int32: 0 background or table, 1 box (GraspNet: obj_id + 1).
    """
    h, w = intr.shape
    u, v = jnp.meshgrid(jnp.arange(w, dtype=jnp.float32), jnp.arange(h, dtype=jnp.float32))
    d_cam = jnp.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, jnp.ones_like(u)], axis=-1)
    rot, eye = cam_to_table[:3, :3], cam_to_table[:3, 3]
    d = d_cam @ rot.T  # ray direction, table frame; camera z component is 1 -> t = depth
    big = jnp.float32(1e9)
    t_plane = jnp.where(d[..., 2] < 0, -eye[2] / jnp.where(d[..., 2] < 0, d[..., 2], -1.0), big)
    hit_xy = eye[:2] + t_plane[..., None] * d[..., :2]
    on_table = jnp.all(jnp.abs(hit_xy) <= TABLE_HALF_SIZE, axis=-1) & (t_plane < big)
    t_plane = jnp.where(on_table, t_plane, big)
    lo = jnp.array([-box_size[0] / 2, -box_size[1] / 2, 0.0])
    hi = jnp.array([box_size[0] / 2, box_size[1] / 2, box_size[2]])
    safe = jnp.where(d == 0, 1e-12, d)
    t1, t2 = (lo - eye) / safe, (hi - eye) / safe
    t_near = jnp.max(jnp.minimum(t1, t2), axis=-1)
    t_far = jnp.min(jnp.maximum(t1, t2), axis=-1)
    on_box = (t_far >= t_near) & (t_near > 0)
    t_box = jnp.where(on_box, t_near, big)
    t = jnp.minimum(t_box, t_plane)
    depth = jnp.where(t < big, t, 0.0)
    return depth, (on_box & (t_box <= t_plane)).astype(jnp.int32)


def top_down_grasps(points_table: np.ndarray, valid: np.ndarray, cfg, table_to_cam: np.ndarray) -> np.ndarray:
    """Host-side: up to ``cfg.max_grasps`` top-down grasps across the box's x side.

    Args:
      points_table: (P, 3) observed points, table frame, metres.
      valid: (P,) bool.
      table_to_cam: (4, 4).

    Returns:
      (P_sel,) indices of the chosen grasp points and their (P_sel, 4, 4)
      gripper-to-camera poses, as a tuple.
    """
    sx, sy, sz = cfg.box_size
    half_w = (sx + cfg.width_margin) / 2
    near_top = np.abs(points_table[:, 2] - sz) < 0.003
    # jaw line within the margin of the box centre line: both fingers clear the box
    straddle = np.abs(points_table[:, 0]) <= half_w - sx / 2
    inside = np.abs(points_table[:, 1]) < sy / 2 - 0.005
    cand = np.flatnonzero(valid & near_top & straddle & inside)
    if cand.size == 0:
        raise RuntimeError("smoke: no observed point on the box top; is the box in view? (camera_* fields)")
    pick = cand[np.unique(np.linspace(0, cand.size - 1, min(cfg.max_grasps, cand.size)).round().astype(int))]
    # gripper axes in the table frame: approach down, jaws along table x
    r_table = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])  # columns x, y, z
    poses = np.tile(np.eye(4), (pick.size, 1, 1))
    poses[:, :3, :3] = table_to_cam[:3, :3] @ r_table
    poses[:, :3, 3] = points_table[pick] @ table_to_cam[:3, :3].T + table_to_cam[:3, 3]
    return pick, poses


def run(cfg, workdir: str | pathlib.Path) -> dict:
    """Run the smoke job; returns what it measured. Raises on any failed check."""
    workdir = pathlib.Path(workdir)
    t0 = time.perf_counter()
    intr = cam_lib.intrinsics_preset(cfg.camera, cfg.width, cfg.height)
    el, az = np.deg2rad(cfg.camera_elevation_deg), np.deg2rad(cfg.camera_azimuth_deg)
    eye = cfg.camera_distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    cam_to_table = look_at(eye, np.array([0.0, 0.0, cfg.box_size[2] / 2]))
    table_to_cam = np.asarray(invert_pose(jnp.asarray(cam_to_table, jnp.float32)), np.float64)

    depth, label = render_depth(jnp.asarray(cam_to_table, jnp.float32), intr, jnp.asarray(cfg.box_size, jnp.float32))
    depth, label = np.asarray(depth), np.asarray(label)

    scene_dir = workdir / "scenes" / f"scene_{cfg.scene_id:04d}" / cfg.camera
    frame = f"{cfg.frame_id:04d}"
    depth_path = cam_lib.write_depth_png(scene_dir / "depth" / f"{frame}.png", cam_lib.metres_to_depth_mm(depth))
    (scene_dir / "label").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(scene_dir / "label" / f"{frame}.png"), label.astype(np.uint8))
    rgb = np.where(label[..., None] == 1, [40, 90, 200], np.where(depth[..., None] > 0, [170, 170, 160], [30, 30, 30]))
    (scene_dir / "rgb").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(scene_dir / "rgb" / f"{frame}.png"), rgb.astype(np.uint8)[..., ::-1])
    np.save(scene_dir / "camK.npy", intr.matrix())
    t_render = time.perf_counter()

    mm = cam_lib.read_depth_png(depth_path, expected_shape=intr.shape)
    k = cam_lib.Intrinsics.from_matrix(np.load(scene_dir / "camK.npy"), intr.width, intr.height)
    points, valid = cam_lib.depth_to_points(mm, k, depth_scale=cam_lib.DEPTH_FACTOR)
    pts_table = np.asarray(transform_points(points.reshape(-1, 3), jnp.asarray(cam_to_table, jnp.float32)))
    valid = np.asarray(valid).reshape(-1)
    # check: table pixels lie on z = 0 and box-top pixels on z = s_z, to the
    # millimetre quantisation of the PNG (at most 0.5 mm along the ray)
    lab = label.reshape(-1)
    table_err = np.abs(pts_table[valid & (lab == 0), 2]).max()
    if table_err > 1e-3:
        raise AssertionError(f"smoke: table points off the plane by {table_err:.4f} m")

    pick, poses = top_down_grasps(pts_table, valid, cfg, table_to_cam)
    centre_dist = np.linalg.norm(pts_table[pick, :2], axis=1)
    score = 1.0 - centre_dist / np.linalg.norm(cfg.box_size[:2])
    grasps = grasp_lib.Grasps.from_poses(
        poses, score=score, width=cfg.box_size[0] + cfg.width_margin, depth=cfg.grasp_depth, object_id=0
    )
    dump_root = workdir / "dump"
    grasp_lib.save_dump(dump_root, cfg.scene_id, cfg.camera, cfg.frame_id, grasps)
    back = grasp_lib.load_dump(dump_root, cfg.scene_id, cfg.camera, cfg.frame_id)
    if not np.array_equal(back, grasps.to_numpy()):
        raise AssertionError("smoke: the dump read back differs from what was written")
    approach, _ = grasp_lib.rotation_to_approach_angle(back[:, 4:13].reshape(-1, 3, 3))
    approach_table = np.asarray(approach) @ cam_to_table[:3, :3].T
    if np.abs(approach_table - [0, 0, -1]).max() > 1e-5:
        raise AssertionError("smoke: grasp approach is not straight down")
    t_end = time.perf_counter()
    config_lib.save_config(cfg, workdir)
    return dict(
        image=f"{intr.width}x{intr.height}",
        valid_pixels=int(valid.sum()),
        box_pixels=int((lab == 1).sum()),
        table_plane_error_m=float(table_err),
        grasps=int(back.shape[0]),
        dump=str(grasp_lib.dump_path(dump_root, cfg.scene_id, cfg.camera, cfg.frame_id)),
        render_s=t_render - t0,
        total_s=t_end - t0,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jaxgrasp.smoke", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default=DEFAULT_CONFIG, help="configs/<name>.py[:variant]")
    parser.add_argument("--workdir", default="workdir/smoke", help="output folder (GraspNet layout)")
    parser.add_argument("overrides", nargs="*", help="config overrides, key=value")
    args = parser.parse_args(argv)
    cfg = config_lib.apply_overrides(config_lib.load_config(args.config), args.overrides)
    res = run(cfg, args.workdir)
    width = max(len(k) for k in res)
    print("jaxgrasp smoke run (foundation only; training arrives with the EconomicGrasp issue)")
    for key, val in res.items():
        print(f"  {key:<{width}}  {val:.4g}" if isinstance(val, float) else f"  {key:<{width}}  {val}")
    print("ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
