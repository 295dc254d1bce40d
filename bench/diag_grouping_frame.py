"""How far off are a trained EconomicGrasp model's grasp rotations, grouped as in training vs as at inference?

    python bench/diag_grouping_frame.py WORKDIR [BATCHES]

On training batches of the run's own root (no augmentation), for the supervised seeds (a label point within
the match radius, an entry at the seed's argmax view), the geodesic angle between the label grasp's rotation
and the model's (a parallel jaw: R and R Rx(pi) are one grasp):
  - grouped in the training frame (model.grouping_frame; with "label", the label's own view frame);
  - grouped in the template frame, as ``jaxgrasp.detect`` does;
  - and the label angle applied unchanged to the template frame (what a head that ignores the frame predicts).
Each row is printed for all supervised seeds and for those with a grasp in their view (score > 0; a score-0
entry is the labels' "no grasp", class 0 by convention, and its angle means nothing). Session 10
(configs/economicgrasp.py:demo on a 12-scene thick-object set, median error on the grasps): label frame, 1,500
steps: 0.0 deg grouped as in training, 51.4 deg as at inference; template frame, 1,500 steps: 30.0 deg both
ways; template frame, 4,000 steps: 15.0 deg both ways (bench/RESULTS.md).
"""
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import detect as D
from jaxgrasp import train as T

if len(sys.argv) < 2:
    sys.exit(__doc__)
wd = sys.argv[1]
nb = int(sys.argv[2]) if len(sys.argv) > 2 else 6
cfg = D.load_config_json(wd); cfg.data.workers = 1; cfg.data.augment = False
model, step = T.load_model(cfg, wd); model.eval()
data = T.TrainData(cfg.data.root, cfg.data, int(cfg.train.batch_size), 321)
it = data.batches(0)
fa = jax.jit(lambda m, b: m(b["points"], b["point_mask"], targets=b, key=None))
fb = jax.jit(lambda m, b: m(b["points"], b["point_mask"], key=None))
def rx(t):
    c, s = np.cos(t), np.sin(t); o, z = np.ones_like(t), np.zeros_like(t)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)
def geo(r1, r2):
    # parallel jaw: R and R @ Rx(pi) are the same grasp
    e = []
    for f in (np.eye(3), rx(np.array(np.pi))):
        m = np.einsum("...ji,...jk->...ik", r1, r2 @ f)
        e.append(np.degrees(np.arccos(np.clip((np.trace(m, axis1=-2, axis2=-1) - 1) / 2, -1, 1))))
    return np.minimum(*e)
ea, eb, e0, pos, same_seed = [], [], [], [], []
for _ in range(nb):
    b = {k: jnp.asarray(v) for k, v in next(it).items()}
    oa, ob = fa(model, b), fb(model, b)
    a = {k: np.asarray(v) for k, v in oa["assigned"].items()}
    v = a["valid"]
    same_seed.append((np.asarray(oa["seed_index"]) == np.asarray(ob["seed_index"]))[v].mean())
    rl = np.asarray(oa["rotation"]); rt = np.asarray(ob["rotation"])
    ka = np.asarray(oa["angle_logits"])[..., :12].argmax(-1); kb = np.asarray(ob["angle_logits"])[..., :12].argmax(-1)
    kt = a["angle"]
    th = np.pi / 12
    Rt = rl @ rx(kt * th); Ra = rl @ rx(ka * th); Rb = rt @ rx(kb * th)
    ea.append(geo(Rt, Ra)[v]); eb.append(geo(Rt, Rb)[v]); e0.append(geo(Rt, rt @ rx(kt * th))[v])
    pos.append(a["score"][v] > 0)  # a grasp in this view (score 0: "no grasp", angle class 0 by convention)
it.close()
ea, eb, e0, pos = map(np.concatenate, (ea, eb, e0, pos))
print(f"step {step}, grouping frame {cfg.model.get('grouping_frame', 'label')!r}: {len(ea)} supervised seeds, "
      f"{int(pos.sum())} with a grasp in the view (score > 0) (same seeds both ways: {np.mean(same_seed):.3f})")
for n, e in (("training-frame grouping", ea), ("template grouping (inference)", eb),
             ("label angle applied to the template frame", e0)):
    for sel, m in (("all", np.ones_like(pos)), ("score > 0", pos)):
        if m.any():
            x = e[m]
            print(f"  {n}, {sel}: median {np.median(x):.1f} deg, <= 15 deg {np.mean(x <= 15):.3f}, "
                  f"<= 30 deg {np.mean(x <= 30):.3f}")
