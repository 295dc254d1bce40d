"""Smoke run of the foundation: one analytic RGB-D frame -> points -> grasps -> dump.

Run:   python -m jaxgrasp.smoke                                 (this config, full size)
       python -m jaxgrasp.smoke --config configs/smoke.py:small (320x180, seconds on a CPU)

Until `python -m jaxgrasp.train` lands (the EconomicGrasp issue) this is the
project's main job: it exercises every stage that exists so far.
"""

import ml_collections


def get_config(variant: str = "") -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.camera = "realsense"  # realsense | kinect (GraspNet-1Billion intrinsics)
    c.width, c.height = 1280, 720
    c.camera_distance = 0.6  # metres from the table origin
    c.camera_elevation_deg = 55.0  # above the table plane
    c.camera_azimuth_deg = 30.0
    c.box_size = (0.05, 0.08, 0.06)  # metres, x y z, standing on the table at the origin
    c.max_grasps = 64  # grasps kept on the box top, evenly spread
    c.grasp_depth = 0.02  # metres, one of the label grid's depths
    c.width_margin = 0.01  # metres added to the box's x size
    c.scene_id, c.frame_id = 0, 0
    if variant == "small":
        c.width, c.height = 320, 180
        c.max_grasps = 16
    elif variant not in ("", "full"):
        raise ValueError(f"configs/smoke.py: unknown variant {variant!r} (expected '', 'full' or 'small')")
    return c
