"""python -m jaxgrasp.synth end to end: a small dataset written, read back by the reader,
checked against the meshes posed by its own annotations; resume; clear errors."""

from __future__ import annotations

import json
import os
import pathlib

import numpy as np
import pytest

from jaxgrasp import config as config_lib
from jaxgrasp import synth
from jaxgrasp.data import derived, graspnet, layout
from jaxgrasp.data import sdf as sdf_lib
from jaxgrasp.kernels import mesh as mesh_k

CONFIG = str(pathlib.Path(__file__).resolve().parents[1] / "configs" / "synth.py")
# Clean depth: the PNG stores whole millimetres (<= 0.5 mm rounding) of the exact ray cast.
_CLEAN_TOL = 0.6e-3  # m
# Sensor noise (RealSense preset at <= ~0.8 m: axial sigma of a few mm, flying pixels at edges
# are dropped by the model): the median stays small, the 95th percentile within a few sigma.
_NOISY_MEDIAN_TOL = 3e-3  # m
_NOISY_P95_TOL = 12e-3  # m


def _cfg(variant: str, **over):
    cfg = config_lib.load_config(f"{CONFIG}:{variant}")
    cfg.scenes.train, cfg.scenes.test_seen, cfg.scenes.test_similar, cfg.scenes.test_novel = 1, 0, 0, 1
    cfg.objects_per_scene = (2, 3)
    cfg.num_views = 3
    cfg.width, cfg.height = 160, 90
    cfg.workers = 1
    cfg.labels = False  # test_labels_stage runs them
    cfg.derived = False
    for k, v in over.items():
        cfg[k] = v
    return cfg


def _surface_distances(root: graspnet.GraspNetRoot, frame: graspnet.Frame) -> dict[int, np.ndarray]:
    """Distance (m) of every back-projected object pixel to its object's model mesh
    (models/%03d/nontextured.ply) posed by the frame's meta poses."""
    fp = graspnet.frame_points(frame, organised=True)
    out = {}
    for oid, pose in zip(frame.object_ids, frame.poses):
        sel = fp.valid & (fp.instance == oid + 1)
        if not sel.any():
            continue
        m = root.load_model_mesh(int(oid))
        v = np.asarray(m.vertices) @ pose[:3, :3].T + pose[:3, 3]
        tri = mesh_k.mesh_triangles(v.astype(np.float32), np.asarray(m.faces))
        d2 = np.asarray(mesh_k.closest_point_on_triangles(fp.points[sel], tri).sq_dist)
        out[int(oid)] = np.sqrt(d2)
    return out


@pytest.fixture(scope="module")
def clean_root(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "clean"
    summary = synth.run(_cfg("tiny_clean", workers=2), out, quiet=True)
    return out, summary


def test_layout_complete_and_read_back(clean_root):
    out, summary = clean_root
    assert summary["complete"] and summary["scenes_written"] == 2 and summary["frames_written"] == 2 * 2 * 3
    root = graspnet.GraspNetRoot(out)
    assert root.scene_ids("all") == [0, 160] and root.scene_ids("train") == [0] and root.scene_ids("test_novel") == [160]
    assert layout.read_manifest(out)["config"]["variant"] == "tiny_clean"
    plans = {p.scene_id: p for p in synth.plan_scenes(_cfg("tiny_clean"))}
    for scene_id in (0, 160):
        ids = root.object_ids(scene_id)
        assert set(ids) <= set(plans[scene_id].object_ids)  # objects that fell off are not listed
        split = "seen" if scene_id < 100 else "novel"
        from jaxgrasp.data import objects

        assert set(ids) <= set(objects.split_ids(split))
        for camera in layout.CAMERAS:
            assert root.ann_ids(scene_id, camera) == [0, 1, 2]
            assert root.camera_poses(scene_id, camera).shape == (3, 4, 4)
            np.testing.assert_allclose(root.camera_poses(scene_id, camera)[0], np.eye(4), atol=1e-6)
            for ann in range(3):
                fr = root.load_frame(scene_id, camera, ann)
                assert fr.rgb.shape == (90, 160, 3) and fr.depth.dtype == np.uint16
                assert set(np.unique(fr.label)) <= {0} | {i + 1 for i in ids}
                assert (fr.label > 0).any(), "no object visible"
                # the table is seen and lies on z = 0 of the table frame
                fp = graspnet.frame_points(fr, organised=True)
                T = fr.T_table_from_cam
                table = fp.valid & (fp.instance == 0)
                z = fp.points[table] @ T[:3, :3].T[:, 2] + T[2, 3]
                assert np.median(np.abs(z)) < _CLEAN_TOL
                for oid, d in _surface_distances(root, fr).items():
                    # silhouette pixels hit the mesh at grazing angles: all of them still lie on it
                    assert np.max(d) < _CLEAN_TOL, (scene_id, camera, ann, oid, float(np.max(d)))
    # models: every listed object has its three files, and the SDF is ~0 on the mesh surface
    for oid in sorted({i for s in (0, 160) for i in root.object_ids(s)}):
        for name in layout.MODEL_FILES:
            assert layout.model_path(out, oid, name).stat().st_size > 0
    oid = root.object_ids(0)[0]
    grid = sdf_lib.read_sdf(layout.model_path(out, oid, "textured.sdf"))
    m = root.load_model_mesh(oid)
    vals, inside = sdf_lib.sdf_lookup(grid, np.asarray(m.vertices, np.float32))
    assert bool(np.all(inside)) and float(np.max(np.abs(vals))) <= float(grid.voxel_size)


def test_resume_skips_and_regenerates_identically(clean_root):
    out, _ = clean_root
    victim = layout.frame_path(out, 160, "kinect", "depth", 1)
    rgb = layout.frame_path(out, 160, "kinect", "rgb", 1)
    before = victim.read_bytes(), rgb.read_bytes()
    untouched = layout.frame_path(out, 0, "realsense", "rgb", 0)
    mtime = untouched.stat().st_mtime_ns
    victim.unlink()
    s = synth.run(_cfg("tiny_clean"), out, quiet=True)  # workers differ: not part of the manifest
    assert s["scenes_skipped"] == 1 and s["scenes_written"] == 1 and s["frames_written"] == 1
    assert s["models_written"] == 0
    assert (victim.read_bytes(), rgb.read_bytes()) == before  # deterministic: the same bytes again
    assert untouched.stat().st_mtime_ns == mtime
    s = synth.run(_cfg("tiny_clean"), out, quiet=True)
    assert s["scenes_skipped"] == 2 and s["frames_written"] == 0 and s["complete"]


def test_noisy_depth_near_the_meshes(tmp_path):
    cfg = _cfg("tiny")
    cfg.scenes.test_novel = 0
    cfg.cameras = ("realsense",)
    cfg.num_views = 2
    s = synth.run(cfg, tmp_path / "noisy", quiet=True)
    assert s["complete"] and s["frames_written"] == 2
    root = graspnet.GraspNetRoot(tmp_path / "noisy")
    clean_like = 0
    for ann in range(2):
        fr = root.load_frame(0, "realsense", ann)
        d = np.concatenate(list(_surface_distances(root, fr).values()))
        assert np.median(d) < _NOISY_MEDIAN_TOL and np.percentile(d, 95) < _NOISY_P95_TOL
        clean_like += int(np.mean(d < 0.6e-3) > 0.9)
    assert clean_like == 0, "depth noise switched on but the depth is exact"


def test_cli_errors(tmp_path, capsys):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("not a dataset")
    rc = synth.main(["--config", f"{CONFIG}:tiny", "--out", str(foreign), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "foreign" in err or "non-empty" in err or "not a jaxgrasp" in err, err
    assert (foreign / "notes.txt").read_text() == "not a dataset"
    with pytest.raises(ValueError, match="scenes.train"):
        synth._check_config(config_lib.apply_overrides(_cfg("tiny"), ["scenes.train=101"]))
    with pytest.raises(ValueError, match="cameras"):
        synth._check_config(config_lib.apply_overrides(_cfg("tiny"), ["cameras=('zed',)"]))
    with pytest.raises(ValueError, match="objects_per_scene"):
        synth._check_config(config_lib.apply_overrides(_cfg("tiny"), ["objects_per_scene=(0, 3)"]))
    with pytest.raises(ValueError, match="unknown variant"):
        config_lib.load_config(f"{CONFIG}:huge")


def test_other_config_in_same_root_refused(clean_root, capsys):
    out, _ = clean_root
    rc = synth.main(["--config", f"{CONFIG}:tiny_clean", "--out", str(out), "--quiet", "num_views=4"])
    assert rc == 2 and "manifest" in capsys.readouterr().err
    # every derived kind (the default) is left out of the manifest, as in roots made before the key;
    # a subset is a different dataset
    assert "derived_kinds" not in layout.read_manifest(out)["config"]
    rc = synth.main(["--config", f"{CONFIG}:tiny_clean", "--out", str(out), "--quiet",
                     "derived_kinds=('graspness', 'economic')"])
    assert rc == 2 and "manifest" in capsys.readouterr().err


def test_derived_kinds_config():
    assert synth.derived_kinds(_cfg("tiny")) == derived.DERIVED_KINDS
    # every kind, in any order, is the dataset of roots made before the key: not in the manifest
    for kinds in (derived.DERIVED_KINDS, ("hggd", "graspness", "economic")):
        cfg = config_lib.apply_overrides(_cfg("tiny"), [f"derived_kinds={kinds}"])
        assert "derived_kinds" not in synth.manifest(cfg)["config"]
    assert synth.manifest(config_lib.load_config(f"{CONFIG}:medium"))["config"]["derived_kinds"] in (
        ("graspness", "economic"), ["graspness", "economic"])
    # the GPU training set makes what EconomicGrasp / MSGeoGrasp read, not HGGD's 2-D labels
    assert synth.derived_kinds(config_lib.load_config(f"{CONFIG}:medium")) == ("graspness", "economic")
    for bad in ("()", "('graspness', 'graspness')", "('normals',)"):
        with pytest.raises(ValueError, match="derived_kinds: derived kinds must be a non-empty tuple"):
            synth._check_config(config_lib.apply_overrides(_cfg("tiny"), [f"derived_kinds={bad}"]))


def test_plans_deterministic_and_in_the_real_numbering():
    cfg = config_lib.load_config(f"{CONFIG}:full")
    plans = synth.plan_scenes(cfg)
    assert [p.scene_id for p in plans] == list(range(190))
    assert plans == synth.plan_scenes(cfg)
    from jaxgrasp.data import objects

    for p in plans:
        pool = set(objects.split_ids(synth.SPLIT_OBJECTS[p.split]))
        assert 1 <= len(p.object_ids) <= 10 and set(p.object_ids) <= pool and len(set(p.object_ids)) == len(p.object_ids)
        assert layout.split_of(p.scene_id) == p.split
    assert len({p.object_ids for p in plans}) > 150  # scenes differ


def test_training_scenes_do_not_depend_on_the_test_scenes():
    """A set made without its test scenes (bench/gpu_figures.sh SYNTH_ARGS, where the rows are detected
    elsewhere) plans the same training scenes: ids, objects and placement seeds are drawn per scene id."""
    full = config_lib.load_config(f"{CONFIG}:medium_clean")
    train_only = config_lib.apply_overrides(
        config_lib.load_config(f"{CONFIG}:medium_clean"),
        ["scenes.test_seen=0", "scenes.test_similar=0", "scenes.test_novel=0"])
    a = [p for p in synth.plan_scenes(full) if p.split == "train"]
    b = synth.plan_scenes(train_only)
    assert len(a) == full.scenes.train == 100 and b == a
    assert len({p.seed for p in b}) == 100


def test_min_object_thickness_draws_only_thick_objects():
    """configs/synth.py:medium draws objects at least MIN_THICKNESS_MEDIUM thick: every planned object's
    smallest mesh extent (recomputed from the mesh's vertices) is at or above it, the other draws of the
    same seeds are unchanged where no thin object was drawn, and a pool too small for objects_per_scene
    is refused by name."""
    from jaxgrasp.data import objects, scenes

    med = config_lib.load_config(f"{CONFIG}:medium")
    t = med.min_object_thickness
    assert t == 0.025
    plans = synth.plan_scenes(med)
    assert len(plans) == 130
    used = {i for p in plans for i in p.object_ids}
    for i in used:
        v = np.asarray(scenes.library_object(i, med.library_seed).vertices)
        assert np.ptp(v, axis=0).min() >= t
    pools = {s: synth.split_pool(s, t) for s in objects.SPLITS}
    assert [len(pools[s]) for s in objects.SPLITS] == [33, 16, 10]
    # the thin knives / spoons / forks are out; a thick object of each split is in
    assert {9, 24, 25}.isdisjoint(used) and 66 not in pools["novel"] and 1 in pools["seen"]
    for p in plans:
        assert set(p.object_ids) <= set(pools[synth.SPLIT_OBJECTS[p.split]])
    bad = config_lib.load_config(f"{CONFIG}:medium")
    bad.min_object_thickness = 0.06
    with pytest.raises(ValueError, match="min_object_thickness 0.06 m leaves .* novel objects"):
        synth._check_config(bad)
    bad.min_object_thickness = -0.01
    with pytest.raises(ValueError, match="min_object_thickness must be"):
        synth._check_config(bad)


_ON_DEVICES = r"""
import json, sys
import jax
from jaxgrasp import config as config_lib, synth

if __name__ == "__main__":  # the scene workers are spawned: they re-import this file
    assert len(jax.local_devices()) == 4
    cfg = config_lib.load_config(sys.argv[1] + ":tiny_clean")
    cfg.scenes.train, cfg.scenes.test_seen, cfg.scenes.test_similar, cfg.scenes.test_novel = 1, 0, 0, 0
    cfg.objects_per_scene, cfg.num_views, cfg.width, cfg.height = (3, 3), 1, 160, 90
    cfg.cameras, cfg.workers, cfg.labels, cfg.derived, cfg.label_spacing = ("realsense",), 2, True, False, 0.04
    cfg.label_devices = sys.argv[3]
    s = synth.run(cfg, sys.argv[2], quiet=True)
    print(json.dumps({"complete": s["complete"], "label_devices": s["label_devices"]}))
"""


def test_labels_spread_over_devices_equal_the_workers(tmp_path):
    """label_devices="devices" with 4 (CPU) JAX devices: the object and collision labels run in this
    process, one thread a device, spread over the devices, and the files equal the worker-made ones."""
    import os
    import subprocess
    import sys

    script = tmp_path / "on_devices.py"
    script.write_text(_ON_DEVICES)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    res = {}
    for mode in ("devices", "workers"):
        r = subprocess.run([sys.executable, str(script), CONFIG, str(tmp_path / mode), mode], env=env,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        res[mode] = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["devices"]["complete"] and res["workers"]["complete"]
    assert res["workers"]["label_devices"] is None
    used = res["devices"]["label_devices"]
    assert sum(used.values()) == 4 and len(used) >= 2, used  # 3 objects + 1 scene over >= 2 devices
    a, b = graspnet.GraspNetRoot(tmp_path / "devices"), graspnet.GraspNetRoot(tmp_path / "workers")
    ids = [int(i) for i in a.object_ids(0)]
    assert ids == [int(i) for i in b.object_ids(0)] and len(ids) == 3
    for oid in ids:
        la, lb = a.load_grasp_labels(oid), b.load_grasp_labels(oid)
        for f in la._fields:
            np.testing.assert_array_equal(getattr(la, f), getattr(lb, f), err_msg=f"{oid} {f}")
    for x, y in zip(a.load_collision_labels(0), b.load_collision_labels(0)):
        np.testing.assert_array_equal(x, y)
    cfg = _cfg("tiny_clean")
    cfg.label_devices = "gpus"
    with pytest.raises(ValueError, match="label_devices"):
        synth.run(cfg, tmp_path / "bad", quiet=True)
    cfg = _cfg("tiny_clean")
    cfg.label_threads_per_device = 0
    with pytest.raises(ValueError, match="label_threads_per_device"):
        synth.run(cfg, tmp_path / "bad2", quiet=True)


def test_labels_stage(tmp_path):
    cfg = _cfg("tiny_clean", labels=True, label_spacing=0.04, objects_per_scene=(2, 2), num_views=1,
               cameras=("realsense",), derived=True)
    cfg.scenes.test_novel = 0
    out = tmp_path / "labels"
    s = synth.run(cfg, out, quiet=True)
    assert s["complete"] and s["scenes_written"] == 1 and s["collision_labels_written"] == 1
    assert s["derived_frames_written"] == 1  # frame 0 of the one camera
    assert derived.frame_derived_complete(out, 0, "realsense", 0)
    g, mask = derived.read_graspness(out, 0, "realsense", 0)
    assert g.shape == (mask.sum(),) and 0.0 <= g.min() and g.max() <= 1.0  # one value a workspace pixel
    (plan,) = synth.plan_scenes(cfg)
    assert s["labels_written"] == len(plan.object_ids) == 2
    root = graspnet.GraspNetRoot(out)
    ids = [int(i) for i in root.object_ids(0)]
    col = root.load_collision_labels(0)
    assert len(col) == len(ids) >= 1
    _, poses = synth.scene_table_poses(out, 0, "realsense")
    for oid, arr in zip(ids, col):
        lab = root.load_grasp_labels(oid)
        assert lab.points.shape[1] == 3 and lab.scores.shape == (len(lab.points), 300, 12, 4)
        assert arr.shape == lab.collision.shape and arr.dtype == np.bool_
        assert np.all(arr[lab.collision])  # self-collision included
        assert arr.mean() > lab.collision.mean()  # the table (and any neighbour) adds collisions
        assert (lab.scores > 0).any()
    # the settled poses read back rest the objects on the table: lowest vertex at z ~ 0
    for oid, pose in zip(ids, poses):
        v = np.asarray(root.load_model_mesh(oid).vertices) @ pose[:3, :3].T + pose[:3, 3]
        assert abs(v[:, 2].min()) < 3e-3
    # resume: nothing to do; a deleted collision file is rebuilt identically
    path = layout.collision_label_path(out, 0)
    before = [a.copy() for a in col]
    path.unlink()
    s = synth.run(cfg, out, quiet=True)
    assert s["labels_written"] == 0 and s["collision_labels_written"] == 1 and s["complete"]
    for a, b in zip(before, root.load_collision_labels(0)):
        np.testing.assert_array_equal(a, b)
    s = synth.run(cfg, out, quiet=True)
    assert s["labels_written"] == 0 and s["collision_labels_written"] == 0 and s["complete"]
    assert s["derived_frames_written"] == 0


def test_scene_workers_exit_when_their_parent_is_killed(tmp_path):
    """A killed ``jaxgrasp.synth`` (SIGKILL, a `timeout`) must not leave its scene worker processes
    running: each worker's watchdog (``_worker_init(parent)``) ends it once it is re-parented."""
    import signal
    import subprocess
    import sys
    import textwrap
    import time as _time

    pidfile = tmp_path / "worker.pid"
    script = textwrap.dedent(f"""
        import multiprocessing, time
        from concurrent import futures
        import os
        from jaxgrasp import synth

        def task():
            open({str(pidfile)!r}, "w").write(str(os.getpid()))
            time.sleep(120)

        if __name__ == "__main__":
            pool = futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                               initializer=synth._worker_init, initargs=(os.getpid(),))
            pool.submit(task)
            time.sleep(120)
    """)
    (tmp_path / "parent.py").write_text(script)
    parent = subprocess.Popen([sys.executable, str(tmp_path / "parent.py")], cwd=tmp_path)
    try:
        deadline = _time.time() + 120
        while not (pidfile.is_file() and pidfile.read_text()) and _time.time() < deadline:
            _time.sleep(0.2)
        worker = int(pidfile.read_text())
        os.kill(worker, 0)  # it runs
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    def running(pid):  # a zombie (ended, not reaped by a container's init) counts as ended
        try:
            return pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except (FileNotFoundError, ProcessLookupError):
            return False

    deadline = _time.time() + 10
    alive = running(worker)
    while alive and _time.time() < deadline:
        _time.sleep(0.2)
        alive = running(worker)
    if alive:
        os.kill(worker, signal.SIGKILL)
    assert not alive, "the scene worker outlived its killed parent by 10 s"
