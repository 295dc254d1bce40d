"""EconomicGrasp training: ``python -m jaxgrasp.train``.

    python -m jaxgrasp.train --config configs/economicgrasp.py:demo --workdir runs/econ_demo    # ~8 min on a CPU
    python -m jaxgrasp.train --config configs/economicgrasp.py --workdir runs/econ               # reference sizes
    python -m jaxgrasp.train --config configs/economicgrasp.py:small --workdir /tmp/econ_small   # ~1 min on a CPU
    python -m jaxgrasp.train --config configs/economicgrasp.py:small --workdir W data.root=/data/graspnet train.num_steps=50

Variants:
  ''/full  EconomicGrasp's reference sizes: MinkUNet14D (INIT_DIM 32, PLANES 32 64 128 256
           192 192 192 192, 512 output channels, 0.005 m voxels), 20,000 points, 1024
           seeds, Adam 1e-3 with cosine decay, batch 4.
  demo     the CPU demo sizes (``python -m jaxgrasp.train`` without arguments runs
           MSGeoGrasp's, configs/msgeograsp.py:msgeo-demo, built on these): about 10 minutes
           on a 2-core CPU from nothing (the tiny synthetic set generated on first use,
           ~2 min; 600 steps at batch 2, ~5 min; evaluation of its test scenes, ~1 min):
           4096 points, 128 seeds, INIT_DIM 16, planes 16-32, 64 output channels, a 12.5 mm
           supervision radius (tiny's labels are 2.5 cm apart).
  gpu      the reference sizes trained on the GPU machine on configs/synth.py:medium (100
           training scenes, 1,600 frames; generated into $JAXGRASP_CACHE on first use):
           20 epochs at batch 4 (8,000 steps, ~10 min on an H100), 8 loader threads, evaluation of the 30 test
           scenes' realsense frames (8 a scene) beside the baseline and the oracle, a 1 cm
           supervision radius (medium's labels are 1 cm apart). Resumes
           from its workdir: run it again after a time limit until it finishes.
  small    tiny capacities for a CPU smoke run: 2048 points, 64 seeds, a narrow backbone
           (INIT_DIM 8, planes 8-16, 32 output channels), batch 2, 40 steps, XLA
           optimisation level 0 (the compile dominates such a run).

``data.root`` empty = the embedded synthetic default (``configs/synth.py:<data.synth_variant>``)
generated into ``$JAXGRASP_CACHE`` (default ``~/.cache/jaxgrasp``)/<variant> on first use.
"""

import ml_collections


def get_config(variant: str = "") -> ml_collections.ConfigDict:
    if variant not in ("", "full", "gpu", "demo", "small"):
        raise ValueError(f"configs/economicgrasp.py: unknown variant {variant!r} (expected '', 'full', 'gpu', 'demo' "
                         "or 'small')")
    c = ml_collections.ConfigDict()
    c.variant = variant or "full"
    c.seed = 0  # model init, data order, per-step PRNG keys: everything follows from it

    c.data = ml_collections.ConfigDict()
    c.data.root = ""  # GraspNet-layout root with labels + derived labels; '' = the synthetic default
    c.data.synth_variant = "tiny"  # configs/synth.py variant generated when root is ''
    c.data.split = "train"
    c.data.cameras = ("realsense", "kinect")
    c.data.num_points = 20000  # N, points per sample (graspnet-baseline / EconomicGrasp)
    c.data.workspace = "objects_bbox"  # the graspness files' pool (derived.workspace_mask)
    c.data.max_objects = 10  # K, per-object capacity
    c.data.label_capacity = 8192  # L, economic label points per frame (econ_targets.frame_targets)
    c.data.label_near = 0.01  # m: keep label points within this of the cloud (0 or less = keep all)
    c.data.augment = True  # graspnet-baseline's flip + rotation about camera x
    c.data.workers = 2  # loader threads
    c.data.prefetch = 2  # batches prepared ahead

    c.model = ml_collections.ConfigDict()
    c.model.name = "economicgrasp"  # jaxgrasp.train.MODELS key
    c.model.backbone = "minkunet"  # or "pointnet2" (below)
    c.model.pointnet2 = ml_collections.ConfigDict()  # graspnet-baseline's Pointnet2Backbone (+ FP to every point)
    c.model.pointnet2.num_centres = (2048, 1024, 512, 256)
    c.model.pointnet2.radii = (0.04, 0.1, 0.2, 0.3)
    c.model.pointnet2.samples = (64, 32, 16, 16)
    c.model.pointnet2.sa_mlps = ((64, 64, 128), (128, 128, 256), (128, 128, 256), (128, 128, 256))
    c.model.pointnet2.fp_mlps = ((256, 256), (256, 256), (256, 256), (256, 256))
    c.model.voxel_size = 0.005
    c.model.init_dim = 32
    c.model.planes = (32, 64, 128, 256, 192, 192, 192, 192)
    c.model.feature_dim = 512
    c.model.capacity = 0  # level-0 voxel capacity; 0 = num_points (default_capacities)
    c.model.num_seeds = 1024
    c.model.num_views = 300
    c.model.graspness_threshold = 0.1
    c.model.dropout = 0.05
    c.model.group_width = 256  # the grouped-feature encoder's width (mlp1 / local attention / mlp2)
    c.model.match_radius = 0.005  # m: a seed is supervised when its nearest label point is closer (EconomicGrasp)
    # the training-time grouping rotation. "template" (jaxgrasp's default) = the frame inference groups in,
    # the angles of label entries with a grasp re-expressed in it. "label" = the reference's (the label's own
    # view frame R_pose @ rot(-v_obj, 0)): its in-plane turn from the template follows the object's pose, and on
    # the randomly posed synthetic objects a label-frame model's angles are wrong at inference
    # (demo, thick12: 51 deg median error on the grasps, AP 4.41; template frame 30 deg, AP 5.34; RESULTS.md
    # session 10). Set "label" to reproduce the reference on GraspNet-1Billion.
    c.model.grouping_frame = "template"

    c.train = ml_collections.ConfigDict()
    c.train.batch_size = 4
    c.train.num_steps = 20000
    c.train.epochs = 0  # > 0: num_steps = ceil(epochs x training frames / batch_size), set at the start
    c.train.init_from = ""  # a run folder whose latest parameters initialise this run (matching names/shapes)
    c.train.optimizer = "adam"  # or "sgd" (with momentum)
    c.train.momentum = 0.9  # sgd only
    c.train.learning_rate = 1e-3
    c.train.lr_final_fraction = 0.0  # cosine decay to lr x this at num_steps
    c.train.checkpoint_every = 500
    c.train.keep_checkpoints = 3
    c.train.log_every = 10
    c.train.progress = True  # tqdm bar
    c.train.tensorboard = True  # also write workdir/tensorboard when tensorboardX or torch is installed
    c.train.xla_opt_level = -1  # -1 = XLA default; 0 = ~3x faster compile, ~25% slower steps (CPU)
    c.train.num_devices = 0  # data parallel over this many local devices (0 = all); batch_size % it == 0

    c.detect = ml_collections.ConfigDict()  # jaxgrasp.detect (and the evaluation's dumps)
    c.detect.top_k = 0  # grasps kept a frame after collision filter + NMS (0 = num_seeds)
    c.detect.collision = True  # gripper_collision against the frame's input points
    c.detect.approach_dist = 0.05  # m, the approach box behind the palm (EconomicGrasp's test)
    c.detect.max_collision_points = 0  # a grasp collides when more input points than this are inside
    c.detect.seed = 0  # the input-point draw per frame
    c.detect.batch_size = 1  # frames a call

    c.eval = ml_collections.ConfigDict()  # after training (and every `every` steps) on the root's test scenes
    c.eval.enabled = True
    c.eval.every = 0  # steps between evaluations; 0 = only at the end
    c.eval.camera = "realsense"
    c.eval.split = "all"  # seen / similar / novel / all (the test scenes present in the root)
    c.eval.ann_stride = 16  # every 16th frame of a scene (16 of 256)
    c.eval.anns = ()  # explicit frame ids instead of the stride
    c.eval.scorer = "mesh"  # jaxgrasp.evaluate --score: exact-mesh force closure, or "sdf" (the reference's)
    c.eval.references = ("antipodal", "oracle")  # also evaluated on the same frames, once a run (the AP to beat / ceiling)

    if variant == "gpu":
        c.data.synth_variant = "medium"
        c.data.label_capacity = 4096  # medium's 1 cm label grid leaves ~2,000 label points near a frame's cloud
        # match at the label grid's spacing (the reference's 5 mm was made for GraspNet's dense labels)
        c.model.match_radius = 0.01
        c.data.workers = 8
        c.data.prefetch = 4
        c.train.epochs = 20  # the measured recipe: AP x100 66.42 on medium's test frames (bench/RESULTS.md, 2026-12-14)
        c.train.checkpoint_every = 250
        c.train.log_every = 50
        c.train.progress = False  # a log line every log_every steps instead (logs of time-limited runs)
        c.eval.ann_stride = 1  # every frame of the test scenes (medium renders 8 a camera)
    if variant == "demo":
        # half tiny's 2.5 cm label grid: at the reference's 5 mm (made for GraspNet-dense labels) ~1 of 60 seeds
        # a batch is supervised on tiny, at 12.5 mm ~40 (measured: MSGeoGrasp demo AP x100 0.00 -> 0.70)
        c.model.match_radius = 0.0125
        c.data.num_points = 4096
        c.data.label_capacity = 4096
        c.model.init_dim = 16
        c.model.planes = (16, 32, 32, 32, 32, 32, 32, 32)
        c.model.feature_dim = 64
        c.model.num_seeds = 128
        c.train.batch_size = 2
        c.train.num_steps = 600
        c.train.checkpoint_every = 100
        c.train.log_every = 20
        c.eval.ann_stride = 32
    if variant == "small":
        c.data.num_points = 2048
        c.data.label_capacity = 1024
        c.data.workers = 1
        c.data.prefetch = 1
        c.model.init_dim = 8
        c.model.planes = (8, 16, 16, 16, 16, 16, 16, 16)
        c.model.feature_dim = 32
        c.model.num_seeds = 64
        c.model.pointnet2.num_centres = (256, 64)
        c.model.pointnet2.radii = (0.04, 0.1)
        c.model.pointnet2.samples = (16, 16)
        c.model.pointnet2.sa_mlps = ((16, 32), (32, 32))
        c.model.pointnet2.fp_mlps = ((32,), (32,))
        c.train.batch_size = 2
        c.train.num_steps = 40
        c.train.checkpoint_every = 20
        c.train.log_every = 5
        c.train.xla_opt_level = 0
        c.eval.references = ()
    return c
