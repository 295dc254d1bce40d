"""EconomicGrasp in jaxgrasp: parameter count, training samples/s, inference latency per frame.

Training: the jitted, donated step of ``jaxgrasp.train`` (Adam, the config's batch B)
on a real batch of a synthetic root (``TrainData``: points, objectness / graspness,
economic targets), device-resident, per backbone (MinkUNet14D, the reference's;
PointNet++, the option); then the same step fed by the host loader
(``TrainData.batches``, ``data.workers`` threads), i.e. what ``python -m
jaxgrasp.train`` sees. The quoted reference is EconomicGrasp's PyTorch training,
about 8.6 samples/s on one RTX 3090 (8.3 h for 10 epochs; not run here: it needs
MinkowskiEngine).

Inference: ``jaxgrasp.detect.Detector.detect_points`` (backbone, heads, decode,
collision filter, NMS, top-k; one jitted call) on frames' N input points at
batch 1 and batch 4, per frame; the named baseline in the same run is the
analytic antipodal detector (``jaxgrasp.baseline.antipodal_baseline``) on the
same frame's voxelised cloud. Target on one H100 / H200: > 50 samples/s
training, < 30 ms a frame.

    python bench/bench_train.py [--config configs/economicgrasp.py[:small]] [--root ROOT] [--steps 20]
        [--small]   # CPU minutes: the small variant
    python bench/bench_train.py --compare configs/msgeograsp.py:msgeo --backbones minkunet
        # + MSGeoGrasp beside EconomicGrasp in the same run (the paper: +2.3% to +6.0% latency)

``--compare SPEC`` adds the model of another config (same sizes expected) to every table.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path[:0] = [os.path.dirname(os.path.abspath(__file__)), os.path.dirname(os.path.dirname(os.path.abspath(__file__)))]

import jax  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from _harness import Case, device_description, run_cases  # noqa: E402
from jaxgrasp import config as config_lib  # noqa: E402
from jaxgrasp import train as T  # noqa: E402

REFERENCE_SAMPLES_PER_S = 8.6  # EconomicGrasp README / paper: one RTX 3090
REFERENCE_PARAMS = 15.76e6  # EconomicGrasp's parameter count (MSGeoGrasp Table III, base row)


def _count(m) -> int:
    return int(sum(x.size for x in jax.tree.leaves(nnx.state(m, nnx.Param))))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=None, help="default configs/economicgrasp.py (full; --small: :small)")
    ap.add_argument("--root", default=None, help="GraspNet-layout root with derived labels (default: the synthetic "
                                                  "default, generated into $JAXGRASP_CACHE on first use)")
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--steps", type=int, default=20, help="loader-fed steps timed")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--backbones", default="minkunet,pointnet2")
    ap.add_argument("--workers", type=int, default=None,
                    help="loader threads of the loader-fed row (default: the config's data.workers)")
    ap.add_argument("--compare", default=None, help="another config spec measured beside (e.g. "
                                                     "configs/msgeograsp.py:msgeo)")
    a = ap.parse_args()
    spec = a.config or (T.CONFIG_FILE + (":small" if a.small else ":full"))
    base = config_lib.load_config(spec)
    root = a.root or str(T.default_data_root(base.data.synth_variant, quiet=False))
    base.data.root = root
    base.train.progress = False
    print(f"# bench_train {spec}, root {root}, {device_description()}")

    # ---- parameter counts -------------------------------------------------------
    print("\n| config | backbone | parameters | vs EconomicGrasp 15.76 M |\n|---|---|---:|---:|")
    for kind in a.backbones.split(","):
        c = config_lib.load_config(spec)
        c.model.backbone = kind
        m = T.build_model(c)
        n, nb = _count(m), _count(m.backbone)
        print(f"| {spec.split('/')[-1]} | {kind} (backbone {nb / 1e6:.2f} M) | {n:,} | {n / REFERENCE_PARAMS:.3f} |")

    # ---- one real batch ------------------------------------------------------------
    data = T.TrainData(root, base.data, base.train.batch_size, base.seed)
    it = data.batches(0)
    host_batches = [next(it) for _ in range(2)]
    it.close()
    data.close()
    bsz = int(base.train.batch_size)

    cases = []
    detectors = {}
    variants = [(spec, kind) for kind in a.backbones.split(",")]
    if a.compare:
        variants.append((a.compare, a.backbones.split(",")[0]))
        print(f"| {a.compare.split('/')[-1]} | {variants[-1][1]} | "
              f"{_count(T.build_model(config_lib.load_config(a.compare))):,} | |")
    for vspec, kind in variants:
        c = config_lib.load_config(vspec)
        c.data.root = root
        c.model.backbone = kind
        kind = kind if vspec == spec else f"{c.model.name} {c.variant} {kind}"
        mesh = T.make_mesh(1)
        repl, split = T.shardings(mesh)
        _, state, step = T.init_train_state(c, mesh)
        batch = jax.device_put(host_batches[0], split)
        box = {"state": state, "k": 0}

        def one(box=box, step=step, batch=batch):
            box["state"], m = step(box["state"], batch, jax.random.fold_in(jax.random.key(0), box["k"]))
            box["k"] += 1
            return m["loss"]

        cases.append(Case(f"train step, batch {bsz}", f"{kind} (jit, donated, device-resident batch)", one, bsz))
        from jaxgrasp import detect as D

        model = T.build_model(c)
        detectors[kind] = D.Detector(c, model)
    res_train = run_cases(cases, repeats=a.repeats, title="training step (samples/s)")

    # loader-fed: what python -m jaxgrasp.train sees (first backbone)
    kind = a.backbones.split(",")[0]
    c = config_lib.load_config(spec)
    c.data.root = root
    c.model.backbone = kind
    if a.workers is not None:
        c.data.workers = a.workers
    _, state, step = T.init_train_state(c, T.make_mesh(1))
    data = T.TrainData(root, c.data, bsz, c.seed)
    it = data.batches(0)
    split = T.shardings(T.make_mesh(1))[1]
    state, m = step(state, jax.device_put(next(it), split), jax.random.key(0))
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for s in range(a.steps):
        state, m = step(state, jax.device_put(next(it), split), jax.random.fold_in(jax.random.key(0), s + 1))
    jax.block_until_ready(m)
    dt = time.perf_counter() - t0
    it.close()
    data.close()
    fed = a.steps * bsz / dt
    print(f"\nloader-fed ({kind}, {c.data.workers} loader threads, {a.steps} steps): {fed:.3g} samples/s "
          f"({dt / a.steps * 1e3:.1f} ms a step); reference EconomicGrasp (PyTorch, RTX 3090, quoted): "
          f"{REFERENCE_SAMPLES_PER_S} samples/s -> {fed / REFERENCE_SAMPLES_PER_S:.1f}x")
    for r in res_train:
        print(f"  {r.impl}: {r.items_per_s:.3g} samples/s = {r.items_per_s / REFERENCE_SAMPLES_PER_S:.1f}x the "
              "quoted reference")

    # ---- inference -------------------------------------------------------------------
    from jaxgrasp import baseline as BL
    from jaxgrasp.data import graspnet as G

    groot = G.GraspNetRoot(root)
    scenes = groot.scene_ids("test_seen") or groot.scene_ids("all")
    s0 = scenes[0]
    anns = list(groot.ann_ids(s0, "realsense"))[:4]
    frames = [groot.load_frame(s0, "realsense", x, check=False) for x in anns]
    cloud, cmask = BL.frame_cloud(frames[0])
    key = jax.random.key(0)
    cases = [Case("inference, per call", f"antipodal baseline, 1 frame ({len(cloud)} points)",
                  lambda: BL.antipodal_baseline(cloud, key=key, contact_mask=cmask, max_grasps=50), 1)]
    for kind, det in detectors.items():
        xs = [det.frame_input(f) for f in frames]
        for b in (1, 4):
            pts = jax.device_put(np.stack([x[0] for x in xs[:b]]))
            msk = jax.device_put(np.stack([x[1] for x in xs[:b]]))
            cases.append(Case("inference, per call", f"{kind} detect_points, batch {b} (N {det.num_points})",
                              lambda det=det, pts=pts, msk=msk: det.detect_points(pts, msk).score, b))
    res = run_cases(cases, repeats=a.repeats, title="inference (items = frames)")
    for r in res[1:]:
        print(f"  {r.impl}: {1e3 / r.items_per_s:.1f} ms a frame")


if __name__ == "__main__":
    main()
