"""jaxgrasp.train, the trainer's other configurations: the PointNet++ backbone, data parallelism over a
4-device CPU mesh, and MSGeoGrasp's two-stage schedule. Apart from tests/test_train.py (same tiny root,
built again here) so that pytest-xdist's file-level scheduling can run the two files on both workers."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from jaxgrasp import config as config_lib
from jaxgrasp import train as T
from jaxgrasp.models import economic
from test_train import CONFIG, NUM_STEPS, REPO, _cfg, _first_batch, build_root


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return build_root(tmp_path_factory)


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
