"""Synthetic GraspNet-1Billion-layout dataset: ``python -m jaxgrasp.synth``.

    python -m jaxgrasp.synth --config configs/synth.py:tiny --out data/tiny     # CI / quickstart, < 5 min on 2 CPUs
    python -m jaxgrasp.synth --config configs/synth.py:small --out data/small   # 12 scenes, full size
    python -m jaxgrasp.synth --config configs/synth.py:full --out data/full     # the real benchmark's size

Variants:
  full   190 scenes (train 0-99, test seen 100-129 / similar 130-159 / novel
         160-189, as the real split) x 256 views x 2 cameras at 1280x720,
         all 88 models, GraspNet-resolution SDFs, sensor depth noise on.
  small  the same at 4 + 3 x 3 scenes (train 0-3, 100-102, 130-132, 160-162).
  tiny   2 + 1 + 1 + 1 scenes of 2-3 objects, 256 views a camera at 320x180,
         SDFs of at most 2^19 nodes, coarse grasp labels (grasp points every
         LABEL_SPACING_TINY m): the CI / README quickstart set.
  medium the GPU training set (configs/economicgrasp.py:gpu), made in one GPU
         session: all 100 training scenes + 10 a test split (100-109, 130-139,
         160-169) of 2-6 objects at least MIN_THICKNESS_MEDIUM thick (thinner
         ones lying on the table have no collision-free grasp), 8 views a
         camera (spread over the same arc as 256) at 640x360, tiny's SDF size,
         grasp points every LABEL_SPACING_MEDIUM m, derived labels on every
         frame (1,600 training frames; graspness and economic labels, not
         HGGD's); one worker process a core.
  clean  (suffix, e.g. ``tiny_clean``): the same without depth noise.
"""

import os

import ml_collections

LABEL_SPACING_TINY = 0.025
"""m: tiny's grasp-point spacing (coarse: the whole tiny set stays within minutes on 2 CPU cores)."""
LABEL_SPACING_MEDIUM = 0.01
"""m: medium's grasp-point spacing (its 130 scenes' labels within minutes on one GPU)."""
MIN_THICKNESS_MEDIUM = 0.025
"""m: medium's smallest object thickness (synth.object_thickness): 33 seen, 16 similar, 10 novel objects."""


def get_config(variant: str = "") -> ml_collections.ConfigDict:
    base, _, suffix = (variant or "full").partition("_")
    if base not in ("full", "small", "medium", "tiny") or suffix not in ("", "clean"):
        raise ValueError(f"configs/synth.py: unknown variant {variant!r} (expected full, small, medium or tiny, "
                         "optionally with the suffix _clean)")
    c = ml_collections.ConfigDict()
    c.variant = variant or "full"
    c.seed = 0  # scene specs, placements, appearance, noise: everything follows from it
    c.library_seed = 0  # jaxgrasp.data.objects.library(seed): the 88 objects
    # scenes per split; ids follow the real numbering (layout.SPLIT_SCENES)
    c.scenes = ml_collections.ConfigDict({"train": 100, "test_seen": 30, "test_similar": 30, "test_novel": 30})
    # object pools per split: training and test_seen scenes draw seen objects, the other test
    # splits their own (objects.split_ids)
    c.objects_per_scene = (1, 10)  # inclusive range, drawn per scene
    c.all_models = True  # write models/ for all 88 objects (as the real dataset), not only those used
    c.cameras = ("realsense", "kinect")
    c.num_views = 256
    c.width, c.height = 1280, 720
    c.depth_noise = True  # per-sensor noise model (jaxgrasp.data.noise); False = clean depth
    c.sdf_voxel = 0.0  # 0 = GraspNet's rule (largest extent / 90), bounded by sdf_max_cells
    c.sdf_max_cells = 0  # 0 = jaxgrasp.data.sdf.DEFAULT_MAX_CELLS
    c.sdf_padding = 0.1
    c.min_object_thickness = 0.0  # m: draw only objects at least this thick (synth.object_thickness); 0 = all
    c.settle_attempts = 4  # new placement seeds for a scene that does not settle cleanly
    c.workers = 2  # scene processes (settle + render + write)
    c.label_devices = "auto"  # grasp / collision labels: "workers" (in the scene processes, on their CPU),
    #   "devices" (this process, threads on each local JAX device: GPUs), "auto" (devices on an accelerator)
    c.label_threads_per_device = 2  # label tasks at once on one device (one's host work overlaps the other's device work)
    # dense grasp labels (grasp_label/, per object) and scene collision labels (collision_label/)
    c.labels = True
    c.label_spacing = 0.005  # m, grasp points on each surface (labels.surface_points voxel), ~GraspNet's density
    c.label_collision_spacing = 0.003  # m, surface samples for the self / scene collision tests
    # derived labels per frame (GSNet graspness, EconomicGrasp economic labels, HGGD 2-D labels)
    c.derived = True
    c.derived_view_stride = 1  # frames 0, stride, 2 stride, ... of each camera
    c.derived_kinds = ("graspness", "economic", "hggd")  # jaxgrasp.data.derived.DERIVED_KINDS: which to make
    if base == "small":
        c.scenes = ml_collections.ConfigDict({"train": 4, "test_seen": 3, "test_similar": 3, "test_novel": 3})
    elif base == "tiny":
        c.scenes = ml_collections.ConfigDict({"train": 2, "test_seen": 1, "test_similar": 1, "test_novel": 1})
        c.objects_per_scene = (2, 3)
        c.all_models = False
        # 256 views as the real layout (graspnetAPI's eval_scene reads frames 0..255), small images
        c.width, c.height = 320, 180
        # ~3-4 mm SDF voxels (the reference evaluator misses contacts on ~1 cm thin parts at >5 mm)
        c.sdf_max_cells = 2 ** 19
        c.label_spacing = LABEL_SPACING_TINY
        c.derived_view_stride = 64  # 4 frames a camera
    elif base == "medium":
        c.scenes = ml_collections.ConfigDict({"train": 100, "test_seen": 10, "test_similar": 10, "test_novel": 10})
        c.objects_per_scene = (2, 6)
        c.all_models = False
        c.min_object_thickness = MIN_THICKNESS_MEDIUM
        # 8 views a camera, all labelled: every rendered frame is a training frame (the
        # rendering was most of the time at 64); jaxgrasp.evaluate reads the frames present
        # (graspnetAPI's eval_scene wants 256)
        c.num_views = 8
        c.width, c.height = 640, 360
        c.sdf_max_cells = 2 ** 19
        c.label_spacing = LABEL_SPACING_MEDIUM
        c.derived_view_stride = 1
        # the set EconomicGrasp / MSGeoGrasp train on, which read graspness and the economic labels:
        # HGGD's 2-D labels were 85% of a frame's derived-label time and the derived phase ~40% of the
        # set's ~550 s on an H100 (bench/RESULTS.md, 2026-12-14); configs/synth.py:small has them
        c.derived_kinds = ("graspness", "economic")
        c.workers = max(2, os.cpu_count() or 1)
    if suffix == "clean":
        c.depth_noise = False
    return c
