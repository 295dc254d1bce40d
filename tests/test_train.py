"""jaxgrasp.train: overfitting a fixed batch, kill-and-resume continuing the same loss
curve, non-finite losses named, and the CLI's workdir (config.json, metrics.jsonl,
checkpoints). One tiny synthetic root per module; every training run shares one
config, so the train step compiles once (``init_train_state``'s cache)."""

from __future__ import annotations

import json
import pathlib

import jax
import numpy as np
import pytest

from jaxgrasp import config as config_lib
from jaxgrasp import synth
from jaxgrasp import train as T
from jaxgrasp.models import economic

REPO = pathlib.Path(__file__).resolve().parents[1]
CONFIG = str(REPO / "configs" / "economicgrasp.py")
SYNTH = str(REPO / "configs" / "synth.py")
NUM_STEPS = 16  # every run here: same schedule, one compile
RESUME_TOL = 1e-5  # losses of a resumed run vs the uninterrupted one (same seeds, same CPU)


def _root_synth_cfg():
    """The synth config of ``root``: 1 train + 1 test_seen scene, 2 objects, 2 views of one camera at
    160x90, coarse labels, derived on every frame."""
    cfg = config_lib.load_config(f"{SYNTH}:tiny_clean")
    cfg.scenes.train, cfg.scenes.test_seen, cfg.scenes.test_similar, cfg.scenes.test_novel = 1, 1, 0, 0
    cfg.objects_per_scene = (2, 2)
    cfg.num_views = 2
    cfg.width, cfg.height = 160, 90
    cfg.cameras = ("realsense",)
    cfg.workers = 2
    cfg.labels, cfg.derived = True, True
    cfg.label_spacing = 0.03
    cfg.derived_view_stride = 1
    return cfg


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """``_root_synth_cfg``'s set."""
    cfg = _root_synth_cfg()
    out = tmp_path_factory.mktemp("train_root")
    s = synth.run(cfg, out, quiet=True)
    assert s["complete"] and s["derived_frames_written"] == 4
    return out


def _cfg(root, **train):
    c = config_lib.load_config(f"{CONFIG}:small")
    c.data.root = str(root)
    c.data.cameras = ("realsense",)
    c.train.num_steps = NUM_STEPS
    c.train.log_every = 1
    c.train.progress = False
    c.eval.enabled = False  # the CLI run below evaluates; the others only train
    for k, v in train.items():
        c.train[k] = v
    return c


def _losses(workdir) -> dict[int, dict]:
    lines = [json.loads(x) for x in (pathlib.Path(workdir) / T.METRICS_NAME).read_text().splitlines() if x.strip()]
    return {ln["step"]: ln for ln in lines}


@pytest.fixture(scope="module")
def reference_run(root, tmp_path_factory):
    """The uninterrupted run, through the CLI main."""
    wd = tmp_path_factory.mktemp("ref")
    args = ["--config", f"{CONFIG}:small", "--workdir", str(wd), f"data.root={str(root)!r}",
            "data.cameras=('realsense',)", f"train.num_steps={NUM_STEPS}", "train.log_every=1",
            "train.checkpoint_every=4", "train.progress=False", "eval.ann_stride=1"]
    assert T.main(args) == 0
    return wd


def test_data_batches_fixed_shape_and_reproducible(root):
    cfg = _cfg(root)
    data = T.TrainData(root, cfg.data, 2, cfg.seed)
    try:
        assert data.frames == [(0, "realsense", 0), (0, "realsense", 1)]
        it = data.batches(3)
        a = next(it)
        it.close()
        it = data.batches(3)
        b = next(it)
        it.close()
    finally:
        data.close()
    n, L = cfg.data.num_points, cfg.data.label_capacity
    assert a["points"].shape == (2, n, 3) and a["point_mask"].shape == (2, n)
    assert a["label_points"].shape == (2, L, 3) and a["object_view_rot"].shape == (2, cfg.data.max_objects, 300, 3, 3)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # the batch of a step depends only on (seed, step)
    cfg.data.workers = 3  # ... not on the threads that make the samples and their targets
    data = T.TrainData(root, cfg.data, 2, cfg.seed)
    try:
        it = data.batches(3)
        c = next(it)
        it.close()
        serial = data._targets(3, next(data.loader.batches(3)))  # no pool: in this thread
    finally:
        data.close()
    assert set(c) == set(a) == set(serial)
    for k in a:
        np.testing.assert_array_equal(c[k], a[k], err_msg=k)
        np.testing.assert_array_equal(serial[k], a[k], err_msg=k)
    assert a["point_mask"].all() and set(np.unique(a["objectness"])) == {0, 1}
    assert 0.0 <= a["graspness"].min() and a["graspness"].max() <= 1.0 and a["graspness"].max() > 0
    assert a["label_mask"].any()


def _first_batch(root, cfg, batch_size: int = 2):
    data = T.TrainData(root, cfg.data, batch_size, cfg.seed)
    try:
        it = data.batches(0)
        batch = jax.device_put(next(it))
        it.close()
    finally:
        data.close()
    return batch


def test_overfit_one_batch(root):
    cfg = _cfg(root)
    batch = _first_batch(root, cfg)
    _, state, step = T.init_train_state(cfg)
    key = jax.random.key(0)
    losses = []
    for s in range(NUM_STEPS):
        state, m = step(state, batch, jax.random.fold_in(key, s))
        losses.append(float(m["loss"]))
    assert np.all(np.isfinite(losses)), losses
    assert losses[-1] < 0.7 * losses[0], losses


def test_pointnet2_backbone_config_trains(root):
    """model.backbone = "pointnet2": the registered model trains with the PointNet++ backbone (its
    parameters are the PointNet2Backbone's + the same heads) and overfits a fixed batch."""
    from jaxgrasp.models import PointNet2Backbone
    from flax import nnx

    cfg = _cfg(root)
    cfg.model.backbone = "pointnet2"
    model = T.build_model(cfg)
    assert isinstance(model.backbone, PointNet2Backbone)
    pn = cfg.model.pointnet2
    alone = PointNet2Backbone(0, cfg.model.feature_dim, num_centres=pn.num_centres, radii=pn.radii,
                              samples=pn.samples, sa_mlps=pn.sa_mlps, fp_mlps=pn.fp_mlps, rngs=nnx.Rngs(0))

    def count(m):
        return sum(x.size for x in jax.tree.leaves(nnx.state(m, nnx.Param)))

    assert count(model.backbone) == count(alone) and count(model) == count(alone) + count(model.heads)
    batch = _first_batch(root, cfg)
    _, state, step = T.init_train_state(cfg)
    losses = []
    for s in range(NUM_STEPS):
        state, m = step(state, batch, jax.random.fold_in(jax.random.key(0), s))
        losses.append(float(m["loss"]))
    assert np.all(np.isfinite(losses)) and losses[-1] < 0.7 * losses[0], losses
    cfg.model.backbone = "nope"
    with pytest.raises(ValueError, match="model.backbone"):
        T.build_model(cfg)


def test_cli_writes_config_metrics_checkpoints(reference_run):
    wd = reference_run
    saved = json.loads((wd / "config.json").read_text())
    assert saved["train"]["num_steps"] == NUM_STEPS and saved["model"]["name"] == "economicgrasp"
    lines = _losses(wd)
    assert sorted(lines) == list(range(1, NUM_STEPS + 1))
    terms = set(economic.LOSS_WEIGHTS) | {"loss", "lr", "seeds", "supervised"}
    for ln in lines.values():
        assert terms <= set(ln) and all(np.isfinite(ln[k]) for k in terms)
    assert "steps_per_s" in lines[NUM_STEPS] and lines[NUM_STEPS]["steps_per_s"] > 0
    ckpts = sorted(int(p.name) for p in (wd / T.CHECKPOINT_DIR).iterdir() if p.name.isdigit())
    assert ckpts == [8, 12, 16]  # every 4 steps, keep 3

    # a rerun of a finished run resumes at the end and trains nothing
    root = pathlib.Path(saved["data"]["root"])
    res = T.train_and_evaluate(_cfg(root, checkpoint_every=4), wd)
    assert res["resumed_from"] == NUM_STEPS and res["step"] == NUM_STEPS
    assert _losses(wd) == lines


def test_kill_and_resume_continues_the_loss_curve(root, reference_run, tmp_path, monkeypatch):
    ref = _losses(reference_run)
    cfg = _cfg(root, checkpoint_every=4)
    real = T.init_train_state
    kill_after = 11

    def killing(config, mesh=None):
        graphdef, state, step = real(config, mesh)
        calls = {"n": 0}

        def step_then_die(*a):
            if calls["n"] == kill_after:
                raise KeyboardInterrupt("simulated kill")
            calls["n"] += 1
            return step(*a)

        return graphdef, state, step_then_die

    monkeypatch.setattr(T, "init_train_state", killing)
    with pytest.raises(KeyboardInterrupt):
        T.train_and_evaluate(cfg, tmp_path)
    monkeypatch.setattr(T, "init_train_state", real)
    part = _losses(tmp_path)
    assert max(part) == kill_after - 1  # the killed step's metrics were never fetched
    res = T.train_and_evaluate(cfg, tmp_path)
    assert res["resumed_from"] == 8 and res["step"] == NUM_STEPS  # lost no more than one interval
    after = _losses(tmp_path)
    assert sorted(after) == list(range(1, NUM_STEPS + 1))  # the redone steps' lines replaced, not duplicated
    for s in range(1, NUM_STEPS + 1):
        for k in list(economic.LOSS_WEIGHTS) + ["loss"]:
            np.testing.assert_allclose(after[s][k], ref[s][k], rtol=RESUME_TOL, atol=RESUME_TOL, err_msg=f"{k} @ {s}")
    # a different config in the same workdir is refused
    other = _cfg(root, checkpoint_every=4)
    other.train.learning_rate = 3e-4
    with pytest.raises(ValueError, match="learning_rate"):
        T.train_and_evaluate(other, tmp_path)


def test_sigterm_saves_a_checkpoint_at_the_step_and_the_cli_resumes(root, reference_run, tmp_path, monkeypatch,
                                                                     capsys):
    """SIGTERM during step 6 (checkpoints every 4): the CLI finishes the step, saves checkpoint 6, exits 143
    and restores the handler; the rerun resumes at 6 and its losses equal the uninterrupted run's."""
    import os
    import signal

    ref = _losses(reference_run)
    real = T.init_train_state
    args = ["--config", f"{CONFIG}:small", "--workdir", str(tmp_path), f"data.root={str(root)!r}",
            "data.cameras=('realsense',)", f"train.num_steps={NUM_STEPS}", "train.log_every=1",
            "train.checkpoint_every=4", "train.progress=False", "eval.enabled=False"]

    def signalling(config, mesh=None):
        graphdef, state, step = real(config, mesh)
        calls = {"n": 0}

        def step_then_signal(*a):
            out = step(*a)
            calls["n"] += 1
            if calls["n"] == 6:
                os.kill(os.getpid(), signal.SIGTERM)  # as `timeout` sends it, mid-run
            return out

        return graphdef, state, step_then_signal

    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(T, "init_train_state", signalling)
    assert T.main(args) == 128 + signal.SIGTERM
    assert "stopped by SIGTERM after step 6 of 16" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) == before
    monkeypatch.setattr(T, "init_train_state", real)
    saved = sorted(int(p.name) for p in (tmp_path / T.CHECKPOINT_DIR).iterdir() if p.name.isdigit())
    assert saved == [4, 6]
    assert max(_losses(tmp_path)) == 6
    assert T.main(args) == 0
    assert "step 16 (resumed from 6)" in capsys.readouterr().out
    after = _losses(tmp_path)
    assert sorted(after) == list(range(1, NUM_STEPS + 1))
    for s in range(1, NUM_STEPS + 1):
        for k in list(economic.LOSS_WEIGHTS) + ["loss"]:
            np.testing.assert_allclose(after[s][k], ref[s][k], rtol=RESUME_TOL, atol=RESUME_TOL, err_msg=f"{k} @ {s}")


def test_non_finite_loss_names_the_term(root, tmp_path, monkeypatch):
    real = T.init_train_state

    def nan_at_step_3(config, mesh=None):  # the step's metrics are the loss terms: poison one at step 3
        graphdef, state, step = real(config, mesh)
        calls = {"n": 0}

        def poisoned(*a):
            state, m = step(*a)
            calls["n"] += 1
            if calls["n"] == 3:
                m = {**m, "width": m["width"] * np.nan}
            return state, m

        return graphdef, state, poisoned

    monkeypatch.setattr(T, "init_train_state", nan_at_step_3)
    with pytest.raises(T.NonFiniteLossError, match="'width' is nan at step 3"):
        T.train_and_evaluate(_cfg(root, checkpoint_every=4), tmp_path)
    assert not any(p.name.isdigit() for p in (tmp_path / T.CHECKPOINT_DIR).iterdir())  # nothing saved
    assert max(_losses(tmp_path)) == 2
    with pytest.raises(T.NonFiniteLossError, match="'graspness' is inf at step 7"):
        T.check_finite({"loss": 1.0, "graspness": float("inf"), "view": 0.2}, 7)
    T.check_finite({"loss": 1.0, "graspness": 0.5}, 7)


def test_cli_bad_input_exits_2(root, tmp_path, capsys):
    assert T.main(["--config", f"{CONFIG}:small", "--workdir", str(tmp_path), "train.nope=3"]) == 2
    assert "no field 'train.nope'" in capsys.readouterr().err
    assert T.main(["--config", f"{CONFIG}:huge", "--workdir", str(tmp_path)]) == 2
    assert "unknown variant 'huge'" in capsys.readouterr().err
    assert T.main(["--config", f"{CONFIG}:small", "--workdir", str(tmp_path), f"data.root={str(tmp_path)!r}"]) == 2
    assert "is not a GraspNet-1Billion root" in capsys.readouterr().err


def test_unknown_model_and_bad_fields(root, tmp_path):
    cfg = _cfg(root)
    cfg.model.name = "nope"
    with pytest.raises(ValueError, match="'nope' is not registered"):
        T.build_model(cfg)
    with pytest.raises(ValueError, match="train.checkpoint_every"):
        T.train_and_evaluate(_cfg(root, checkpoint_every=0), tmp_path)
    empty = tmp_path / "empty"
    (empty / "scenes" / "scene_0000").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="derived labels"):
        T.TrainData(empty, cfg.data, 2, 0)


# --------------------------------------------------------------------------
# evaluation after training, jaxgrasp.detect
# --------------------------------------------------------------------------


def _check_records(g):
    from jaxgrasp.grasp import GRIPPER

    assert g.ndim == 2 and g.shape[1] == 17 and g.dtype == np.float32 and np.isfinite(g).all()
    assert np.all(np.diff(g[:, 0]) <= 0)  # by descending score
    assert np.all((g[:, 1] >= 0) & (g[:, 1] <= GRIPPER.max_width + 1e-6))
    np.testing.assert_allclose(g[:, 2], 0.02)  # height
    assert np.all(np.min(np.abs(g[:, 3:4] - np.array([0.01, 0.02, 0.03, 0.04])), axis=1) < 1e-6)  # depth classes
    r = g[:, 4:13].reshape(-1, 3, 3)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-5)
    np.testing.assert_array_equal(g[:, 16], -1)


def test_cli_run_ends_with_the_evaluation(reference_run, root):
    """The CLI run evaluated its final model on the root's test scene: AP table JSON, a dump per frame,
    and the same AP as evaluating that dump again; the dump equals the restored checkpoint's detections."""
    from jaxgrasp import detect as D
    from jaxgrasp import evaluate as EV
    from jaxgrasp.data import graspnet as G
    from jaxgrasp.grasp import load_dump

    wd = reference_run
    out = wd / T.EVAL_DIR / f"step_{NUM_STEPS:06d}"
    res = json.loads((out / "ap.json").read_text())
    assert set(res["splits"]) == {"seen"} and res["step"] == NUM_STEPS
    for v in res["splits"]["seen"].values():
        assert 0.0 <= v <= 1.0
    log = [json.loads(x) for x in (wd / T.EVAL_LOG).read_text().splitlines()]
    assert log[-1]["step"] == NUM_STEPS and log[-1]["splits"] == res["splits"]
    groot = G.GraspNetRoot(root)
    (test_scene,) = groot.scene_ids("test_seen")
    anns = groot.ann_ids(test_scene, "realsense")
    assert res["detect"]["frames"] == len(anns) == 2
    again = EV.evaluate(str(root), str(out / "dump"), "realsense", "all", anns=anns, quiet=True)
    assert again["splits"] == res["splits"]
    det = D.Detector.from_workdir(wd)
    assert det.step == NUM_STEPS
    for a in anns:
        saved = load_dump(out / "dump", test_scene, "realsense", a)
        _check_records(saved)
        (g,) = det.detect_frames([groot.load_frame(test_scene, "realsense", a)])
        np.testing.assert_allclose(g, saved, rtol=1e-5, atol=1e-6)  # the in-memory model == the checkpoint


def test_detect_cli_one_frame_and_root(reference_run, root, tmp_path):
    from jaxgrasp import detect as D
    from jaxgrasp.data import graspnet as G
    from jaxgrasp.grasp import load_dump

    wd = reference_run
    sdir = pathlib.Path(root) / "scenes" / "scene_0100" / "realsense"
    rgb, depth = sdir / "rgb" / "0000.png", sdir / "depth" / "0000.png"
    out = tmp_path / "g.npy"
    assert D.main(["--workdir", str(wd), "--rgb", str(rgb), "--depth", str(depth), "--out", str(out),
                   "--top-k", "8"]) == 0
    g = np.load(out)
    _check_records(g)
    assert len(g) <= 8
    # the same frame through the API: no workspace, depth within 1 m
    det = D.Detector.from_workdir(wd, top_k=8)
    frame = D.single_frame(rgb, depth, "realsense")
    import dataclasses

    frame = dataclasses.replace(frame, depth=np.where(frame.depth > 1000, 0, frame.depth).astype(np.uint16))
    (ref,) = det.detect_frames([frame], workspace=None)
    np.testing.assert_allclose(g, ref, rtol=1e-5, atol=1e-6)
    # the camK intrinsics of the synthetic root are the realsense preset at that size
    groot = G.GraspNetRoot(root)
    fr = groot.load_frame(100, "realsense", 0)
    np.testing.assert_allclose([frame.intrinsics.fx, frame.intrinsics.cx], [fr.intrinsics.fx, fr.intrinsics.cx],
                               rtol=1e-6)

    dump = tmp_path / "dump"
    assert D.main(["--workdir", str(wd), "--root", str(root), "--dump", str(dump), "--split", "seen",
                   "--batch-size", "2", "--quiet"]) == 0
    ev = wd / T.EVAL_DIR / f"step_{NUM_STEPS:06d}" / "dump"
    for a in groot.ann_ids(100, "realsense"):  # batched (2 frames a call) == the evaluation's one at a time
        np.testing.assert_allclose(load_dump(dump, 100, "realsense", a), load_dump(ev, 100, "realsense", a),
                                   rtol=1e-5, atol=1e-6)


def test_detect_bad_inputs(reference_run, tmp_path, capsys):
    import cv2

    from jaxgrasp import detect as D

    wd = reference_run
    z = tmp_path / "zero.png"
    cv2.imwrite(str(z), np.zeros((90, 160), np.uint16))
    c = tmp_path / "rgb.png"
    cv2.imwrite(str(c), np.zeros((90, 160, 3), np.uint8))
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((45, 80, 3), np.uint8))
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    cases = [
        (["--rgb", str(c), "--depth", str(z), "--out", str(tmp_path / "o.npy")], "no valid depth"),
        (["--rgb", str(small), "--depth", str(z), "--out", str(tmp_path / "o.npy")], "differ in size"),
        (["--rgb", str(c), "--depth", str(bad), "--out", str(tmp_path / "o.npy")], "not a readable image"),
        (["--rgb", str(c), "--depth", str(tmp_path / "missing.png"), "--out", "o.npy"], "no depth image"),
        (["--rgb", str(c)], "needs --rgb, --depth and --out"),
        (["--root", str(tmp_path)], "--root needs --dump"),
        ([], "either --rgb"),
    ]
    for extra, msg in cases:
        assert D.main(["--workdir", str(wd), *extra]) == 2, extra
        assert msg in capsys.readouterr().err, (extra, msg)
    assert D.main(["--workdir", str(tmp_path), "--rgb", str(c), "--depth", str(z), "--out", "o.npy"]) == 2
    assert "no trained run" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="no checkpoint of step 5"):
        D.Detector.from_workdir(wd, step=5)


# --------------------------------------------------------------------------
# data parallelism
# --------------------------------------------------------------------------

_SHARDED = r"""
import json, pathlib, sys
import jax, numpy as np
from jaxgrasp import config as config_lib, train as T
root, cfg_path, workdir = sys.argv[1], sys.argv[2], sys.argv[3]
assert len(jax.devices()) == 4, jax.devices()
cfg = config_lib.load_config(cfg_path + ":small")
cfg.data.root, cfg.data.cameras, cfg.train.batch_size = root, ("realsense",), 4
cfg.train.num_steps, cfg.train.log_every, cfg.train.progress, cfg.eval.enabled = 3, 1, False, False
data = T.TrainData(root, cfg.data, 4, cfg.seed)
it = data.batches(0)
batches = [next(it) for _ in range(3)]
it.close(); data.close()


def leaves(tree):
    return [np.asarray(x, np.float64) for x in jax.tree.leaves(T._saveable(tree))]


out = {1: [], 4: []}
for n in (1, 4):
    mesh = T.make_mesh(n)
    repl, split = T.shardings(mesh)
    for s, b in enumerate(batches):  # one step from the initial state on each batch
        _, state, step = T.init_train_state(cfg, mesh)
        b = jax.device_put(b, split)
        assert len(b["points"].sharding.device_set) == n
        state, m = step(state, b, jax.random.fold_in(jax.random.key(1), s))
        assert len(jax.tree.leaves(state)[0].sharding.device_set) == n
        # Adam's first moment after one step is 0.1 x the gradient
        out[n].append(({k: float(v) for k, v in m.items()}, leaves(state[1].opt_state[0].mu)))
res = {"steps": []}
for (m1, g1), (m4, g4) in zip(out[1], out[4]):
    # relative to the largest gradient: biases ahead of a BatchNorm (and attention key biases) have an
    # exactly-zero gradient in exact arithmetic, so theirs is float noise that differs in any reduction order
    res["steps"].append({"m1": m1, "m4": m4,
                         "grad_rel": max(float(np.max(np.abs(a - b), initial=0.0)) for a, b in zip(g1, g4))
                         / max(float(np.max(np.abs(a), initial=0.0)) for a in g1)})
r = T.train_and_evaluate(cfg, workdir)  # the trainer itself over the 4-device mesh (same compiled step)
res["trainer"] = {"devices": r["devices"], "step": r["step"],
                  "lines": len(pathlib.Path(workdir, T.METRICS_NAME).read_text().splitlines())}
json.dump(res, sys.stdout)
"""
SHARD_TOL = 1e-4  # float32 reductions in another order (BatchNorm statistics, batch means across devices)
GRAD_TOL = 1e-3  # gradients, relative to the largest one (measured 1e-5 - 2e-4)


def test_sharded_step_equals_single_device(root, tmp_path):
    """XLA_FLAGS=--xla_force_host_platform_device_count=4: the train step sharded over 4 CPU devices
    (batch 4, one sample a device) equals the same step on one device, from the same state, on 3 batches:
    every loss term and every gradient; and ``train_and_evaluate`` runs over the 4-device mesh.

    Not compared: parameters after several steps. The seeds are the FPS of the points whose *predicted*
    graspness passes 0.1, a discontinuous choice: parameters that differ by float noise (~1e-8) flip a
    seed after 1-2 steps of this tiny model, and the runs then diverge as two seeds would."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    script = tmp_path / "sharded.py"
    script.write_text(_SHARDED)
    r = subprocess.run([sys.executable, str(script), str(root), CONFIG, str(tmp_path / "wd")], env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    terms = list(economic.LOSS_WEIGHTS) + ["loss", "seeds", "supervised"]
    assert len(res["steps"]) == 3
    for s, st in enumerate(res["steps"]):
        for k in terms:
            np.testing.assert_allclose(st["m4"][k], st["m1"][k], rtol=SHARD_TOL, atol=SHARD_TOL, err_msg=f"{k} @ {s}")
        assert st["grad_rel"] < GRAD_TOL, (s, st["grad_rel"])
    assert len({st["m1"]["loss"] for st in res["steps"]}) == 3  # three different batches
    assert res["trainer"] == {"devices": 4, "step": 3, "lines": 3}


def test_compile_only_fills_the_persistent_cache_a_run_then_loads(root, tmp_path, capsys):
    """``python -m jaxgrasp.train --compile-only`` compiles, without data, the very program the run of
    the same config compiles: after it, in a fresh persistent cache, the run (train.epochs=2: num_steps
    from the root's 2 frames) adds no ``jit__step`` entry (a different program, e.g. another schedule
    length or batch shape, would add a second one). Also: the frame count the
    compile predicts for the synthetic default equals what ``TrainData`` finds (here and, from the
    config's numbers, on the GPU set medium_clean), and bad ``--frames`` exits 2."""
    import os
    import subprocess
    import sys

    from jaxgrasp.data import graspnet

    c = _cfg(root, epochs=2)
    found = T.training_frames(graspnet.GraspNetRoot(root), c.data)[0]
    assert T.predicted_training_frames(_root_synth_cfg(), c.data) == len(found) == 2
    assert T.resolve_num_steps(c.train, len(found)) == 2 == c.train.num_steps  # ceil(2 epochs x 2 frames / B 2)
    med = config_lib.load_config(f"{SYNTH}:medium_clean")
    gpu = config_lib.load_config(f"{REPO}/configs/msgeograsp.py:ms-gpu")
    assert med.derived_view_stride == 1
    assert T.predicted_training_frames(med, gpu.data) == med.scenes.train * len(med.cameras) * med.num_views
    c.data.split = "test"
    with pytest.raises(ValueError, match="only 'train'"):
        T.predicted_training_frames(med, c.data)

    cache = tmp_path / "xla_cache"
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
           "JAX_PLATFORMS": "cpu"}
    args = ["--config", f"{CONFIG}:small", f"data.root={str(root)!r}", "data.cameras=('realsense',)",
            "train.epochs=2", "train.log_every=1", "train.progress=False", "eval.enabled=False"]

    def cli(*extra):
        r = subprocess.run([sys.executable, "-m", "jaxgrasp.train", *extra, *args], env=env, capture_output=True,
                           text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        return r.stdout

    def step_entries():
        return sorted(p.name for p in cache.iterdir() if p.name.startswith("jit__step-"))

    out = cli("--compile-only")
    assert "compiled the step for 2 steps" in out and "2 training frames (root)" in out and str(cache) in out
    before = step_entries()
    assert len(before) == 1
    out = cli("--workdir", str(tmp_path / "wd"))
    assert "step 2" in out and (tmp_path / "wd" / "checkpoints").is_dir()
    assert step_entries() == before  # loaded, not compiled again

    assert T.main(["--frames", "3", "--workdir", str(tmp_path / "cw"), *args]) == 2
    assert not (tmp_path / "cw").exists()  # refused before the run starts
    assert T.main(["--compile-only", "--frames", "0", *args]) == 2
    err = capsys.readouterr().err
    assert "--frames goes with --compile-only" in err and "num_frames: expected an int >= 1, got 0" in err


def test_default_data_root_generates_once(tmp_path, monkeypatch):
    """data.root = '' -> the synthetic default is generated into $JAXGRASP_CACHE/<variant> on first use
    (a complete root, with derived labels) and reused after, without running the generator again."""
    real_load = config_lib.load_config

    def shrunk(spec):
        cfg = real_load(spec)
        if spec.startswith(SYNTH):
            cfg.scenes.train, cfg.scenes.test_seen, cfg.scenes.test_similar, cfg.scenes.test_novel = 1, 0, 0, 0
            cfg.objects_per_scene = (1, 1)
            cfg.num_views, cfg.width, cfg.height, cfg.cameras = 1, 160, 90, ("realsense",)
            cfg.label_spacing, cfg.derived_view_stride, cfg.workers = 0.03, 1, 1
        return cfg

    calls = []
    real_run = synth.run

    def counting(cfg, out, **kw):
        calls.append(str(out))
        return real_run(cfg, out, **kw)

    monkeypatch.setattr(T.config_lib, "load_config", shrunk)
    monkeypatch.setattr(synth, "run", counting)
    monkeypatch.setenv("JAXGRASP_CACHE", str(tmp_path / "cache"))
    out = T.default_data_root("tiny")
    assert out == tmp_path / "cache" / "tiny" and calls == [str(out)]
    assert json.loads((out / synth.SUMMARY_NAME).read_text())["complete"]
    data = T.TrainData(out, _cfg(out).data, 1, 0)  # trainable: frames with derived labels
    data.close()
    assert data.frames == [(0, "realsense", 0)]
    assert T.default_data_root("tiny") == out and len(calls) == 1  # reused


def test_msgeograsp_two_stage_schedule(root, tmp_path):
    """configs/msgeograsp.py: stage 1 (ms) trains; stage 2 (msgeo, train.init_from = stage 1) starts
    from stage 1's parameters everywhere but the new Geo projection, trains, and evaluates; train.epochs
    sets the step count from the training set (2 frames, batch 2: 3 epochs = 3 steps)."""
    from flax import nnx

    def cfg(variant, **kw):
        c = config_lib.load_config(f"{REPO}/configs/msgeograsp.py:{variant}")
        c.data.root, c.data.cameras, c.train.progress, c.eval.enabled = str(root), ("realsense",), False, False
        c.train.checkpoint_every, c.train.log_every = 2, 1
        for k, v in kw.items():
            c.train[k] = v
        return c

    s1 = T.train_and_evaluate(cfg("ms-small", epochs=3), tmp_path / "s1")
    assert s1["step"] == 3 and json.loads((tmp_path / "s1" / "config.json").read_text())["train"]["num_steps"] == 3
    m1, _ = T.load_model(cfg("ms-small"), tmp_path / "s1")
    c2 = cfg("msgeo-small", init_from=str(tmp_path / "s1"), num_steps=2)
    graphdef, state, _ = T.init_train_state(c2)
    started = T.init_from(graphdef, state, tmp_path / "s1")
    m2, _ = nnx.merge(graphdef, started)
    p1 = nnx.to_pure_dict(nnx.state(m1, nnx.Param))
    p2 = nnx.to_pure_dict(nnx.state(m2, nnx.Param))
    np.testing.assert_array_equal(np.asarray(p2["heads"]["mlp1"][0]["layers"][0]["kernel"]),
                                  np.asarray(p1["heads"]["mlp1"][0]["layers"][0]["kernel"]))
    np.testing.assert_array_equal(np.asarray(p2["backbone"]["final"]["kernel"]), np.asarray(p1["backbone"]["final"]["kernel"]))
    assert "geo_proj" in p2["heads"] and "geo_proj" not in p1["heads"]
    s2 = T.train_and_evaluate(c2, tmp_path / "s2")
    assert s2["step"] == 2 and np.isfinite(s2["metrics"]["loss"])
    with pytest.raises(ValueError, match="unknown variant"):
        config_lib.load_config(f"{REPO}/configs/msgeograsp.py:msgeo-huge")


def test_tensorboard_scalars_when_a_writer_is_installed(root, tmp_path, monkeypatch):
    """With a SummaryWriter importable (a recording stand-in for tensorboardX), every metrics.jsonl value
    is written as train/<term> at its step and the evaluation's APs as eval/<split>/<AP>."""
    import sys
    import types

    import threading

    calls, events = [], []
    base_threads = {t.ident for t in threading.enumerate()}

    class Writer:
        def __init__(self, logdir):
            # opened before the loader starts: importing torch's writer while loader threads run broke a GPU
            # run (they saw a half-imported torch through scipy)
            calls.append(logdir)
            calls.append(sorted(t.name for t in threading.enumerate() if t.ident not in base_threads))

        def add_scalar(self, tag, value, step):
            events.append((tag, float(value), int(step)))

        def flush(self):
            pass

        def close(self):
            calls.append("closed")

    monkeypatch.setitem(sys.modules, "tensorboardX", types.SimpleNamespace(SummaryWriter=Writer))
    cfg = _cfg(root, num_steps=4, checkpoint_every=4)
    cfg.eval.enabled, cfg.eval.anns = True, (0,)
    res = T.train_and_evaluate(cfg, tmp_path)
    assert calls == [str(tmp_path / T.TENSORBOARD_DIR), [], "closed"]
    lines = _losses(tmp_path)
    for s, ln in lines.items():
        for k, v in ln.items():
            if k != "step":
                assert (f"train/{k}", pytest.approx(v), s) in events, (k, s)
    for k, v in res["eval"]["splits"]["seen"].items():
        assert (f"eval/seen/{k}", pytest.approx(v), 4) in events
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # not installed -> no writer
    monkeypatch.setitem(sys.modules, "torch", None)
    assert T.tensorboard_writer(tmp_path / "x") is None


def test_evaluation_references_equal_the_baseline_cli(reference_run, root, tmp_path, capsys):
    """eval.references: the antipodal baseline and the oracle on the evaluation's frames give the APs
    of python -m jaxgrasp.baseline + jaxgrasp.evaluate on those frames; computed once, then reused."""
    from jaxgrasp import baseline as BL
    from jaxgrasp import evaluate as EV

    cfg = _cfg(root)
    cfg.eval.enabled, cfg.eval.ann_stride, cfg.eval.references = True, 1, ("antipodal", "oracle")
    ev = T._Evaluator(cfg, root, tmp_path, quiet=True)
    refs = ev.references()
    for name, method in (("antipodal", "antipodal"), ("oracle", "oracle")):
        dump = tmp_path / f"cli_{method}"
        assert BL.main(["--root", str(root), "--dump", str(dump), "--method", method, "--split", "seen",
                        "--quiet"]) == 0
        want = EV.evaluate(str(root), str(dump), "realsense", "all", anns=ev.anns, quiet=True)
        assert refs[name]["splits"] == want["splits"], name
    assert refs["oracle"]["splits"]["seen"]["AP"] > 0  # the labels hold force-closure grasps
    before = (tmp_path / T.EVAL_DIR / "reference_oracle" / "ap.json").stat().st_mtime_ns
    assert ev.references()["oracle"]["splits"] == refs["oracle"]["splits"]
    assert (tmp_path / T.EVAL_DIR / "reference_oracle" / "ap.json").stat().st_mtime_ns == before  # reused
    cfg.eval.references = ("nope",)
    with pytest.raises(ValueError, match="eval.references"):
        T._Evaluator(cfg, root, tmp_path / "x", quiet=True).references()


def test_export_model_loads_like_the_run_folder(reference_run, root, tmp_path, capsys):
    """``--export``: a model folder (config.json + model.npz, no optimizer state) holding exactly the
    checkpoint's model arrays; detection from it equals detection from the run folder bit for bit,
    ``init_from`` of it equals ``init_from`` of the run; a damaged or foreign model file is refused
    with the array named."""
    from flax import nnx

    from jaxgrasp import detect as D
    from jaxgrasp.data import graspnet as G

    wd, out = reference_run, tmp_path / "model"
    assert T.main(["--workdir", str(wd), "--export", str(out)]) == 0
    assert "exported" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["config.json", T.MODEL_NAME]
    cfg = D.load_config_json(wd)
    ref_model, step = T.load_model(cfg, wd)
    ref = T._flat_model_state(ref_model)
    with np.load(out / T.MODEL_NAME) as z:
        saved = {k: z[k] for k in z.files}
    assert int(saved.pop("__step__")) == step == NUM_STEPS
    assert set(saved) == set(ref) and len(ref) > 10
    for k in ref:
        np.testing.assert_array_equal(saved[k], ref[k], err_msg=k)
        assert saved[k].dtype == ref[k].dtype
    # no optimizer state: the arrays are the model's parameters + batch statistics only
    n_params = sum(np.size(x) for x in jax.tree.leaves(nnx.to_pure_dict(nnx.state(ref_model, nnx.Param))))
    n_saved = sum(v.size for v in saved.values())
    assert n_params <= n_saved < 1.01 * n_params

    groot = G.GraspNetRoot(root)
    frame = groot.load_frame(100, "realsense", 0)
    (g_run,) = D.Detector.from_workdir(wd).detect_frames([frame])
    det = D.Detector.from_workdir(out)
    assert det.step == NUM_STEPS
    (g_exp,) = det.detect_frames([frame])
    np.testing.assert_array_equal(g_exp, g_run)

    graphdef, state, _ = T.init_train_state(cfg)
    a = jax.tree.leaves(T._saveable(T.init_from(graphdef, state, wd)))
    b = jax.tree.leaves(T._saveable(T.init_from(graphdef, state, out)))
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)

    # an earlier checkpoint exports its own step; a model folder holds one step
    steps = sorted(int(p.name) for p in (wd / T.CHECKPOINT_DIR).iterdir() if p.name.isdigit())
    early = tmp_path / "early"
    assert T.main(["--workdir", str(wd), "--export", str(early), "--step", str(steps[0])]) == 0
    assert T.load_model(cfg, early)[1] == steps[0] != NUM_STEPS
    with pytest.raises(FileNotFoundError, match=f"holds step {NUM_STEPS}"):
        T.load_model(cfg, out, step=steps[0])

    # damaged and foreign files
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_bytes((out / "config.json").read_bytes())
    (bad / T.MODEL_NAME).write_bytes((out / T.MODEL_NAME).read_bytes()[:1000])
    with pytest.raises(ValueError, match="not a readable model file"):
        T.load_model(cfg, bad)
    name = sorted(ref)[0]
    for change, msg in [(lambda d: d.pop(name), "1 missing"),
                        (lambda d: d.__setitem__(name, np.zeros((3, 1), np.float32)), "expected"),
                        (lambda d: d.__setitem__("x/y", np.zeros(2, np.float32)), "not in the model"),
                        (lambda d: d.pop("__step__"), "no __step__")]:
        d = dict(saved, __step__=np.int64(NUM_STEPS))
        change(d)
        np.savez(bad / T.MODEL_NAME, **d)
        with pytest.raises(ValueError, match=msg):
            T.load_model(cfg, bad)
    assert T.main(["--workdir", str(tmp_path / "nothing"), "--export", str(tmp_path / "o")]) == 2
    assert "no trained run" in capsys.readouterr().err
    assert T.main(["--workdir", str(wd), "--step", "4"]) == 2
    assert "--step goes with --export" in capsys.readouterr().err
    assert T.main(["--workdir", str(wd), "--export", str(tmp_path / "o"), "train.num_steps=3"]) == 2
    assert not (tmp_path / "o").exists()
