"""EconomicGrasp's heads, target matching, losses and decoding (Flax NNX).

Everything here works on per-point backbone features (B, N, C) and the points
(B, N, 3), camera frame (OpenCV), metres, with static capacities and masks.
Pure functions do the work; ``EconomicHeads`` is a thin NNX shell.

What the reference does (iSEE-Laboratory/EconomicGrasp), and where jaxgrasp differs
-----------------------------------------------------------------------------------

* ``models/modules_economicgrasp.py:GraspableNet``: one 1x1 conv C -> 3:
  objectness logits (2) and graspness (1). Same here (``nnx.Linear``).
* ``models/economicgrasp.py:economicgrasp.forward``: graspable = argmax
  objectness == 1 and graspness > 0.1 (predictions, also in training); per
  frame, FPS of ``m_point`` = 1024 seeds among the graspable points (pointnet2
  FPS; with fewer graspable points it repeats picks). Here:
  ``kernels.sampling.farthest_point_sample`` with the graspable mask; seeds
  past ``count`` repeat the first pick and are masked (``seed_mask``); a frame
  with no graspable point has ``seed_mask`` all False (every seed loss term
  then ignores it, every decoded record is invalid).
* ``ViewNet``: ``res = relu(conv C->C)``, ``view_score = conv C->V(res)``;
  seed features += res. Training: the view is drawn per seed from a
  multinomial over the view scores min-max normalised to [0, 1] (+1e-8,
  detached); inference: argmax. Here the draw is ``jax.random.categorical``
  with an explicit key (log of the normalised scores; a seed whose scores are
  all equal draws uniformly instead of failing as ``torch.multinomial`` does).
* ``utils/label_generation.py:process_grasp_labels`` (training only): label
  points posed into the camera; views re-indexed under each object's rotation
  (knn of rotated lattice onto the lattice); each seed takes its nearest label
  point (knn, no distance cut-off) for the view-graspness target and the grasp
  entry of its *sampled* view (found among the kept top views; none -> angle
  12, depth 4, score 0, width 0.1); supervised seeds: nearest label within
  5 mm (strict) and the view found. The grouping rotation in training is the
  label's ``R_pose @ rot(-v_obj, 0)`` of the matched object view, at
  inference the template ``rot(-v_j, 0)``. Here ``assign_targets`` (pure,
  jittable; ``kernels.grouping.knn`` k = 1) with the host-side arrays of
  ``jaxgrasp.data.econ_targets.frame_targets``; seeds without any label point
  keep the template rotation. ``frame="template"`` (``model.grouping_frame``;
  the configs' default; the function's and the heads' default is the reference's "label") groups in the template in training too, with the
  label angles of entries with a grasp re-expressed in it (``template_angle_class``), so training and
  inference see the same frame. Note: since only matched views are supervised,
  the extra "no grasp" classes (angle 12, depth 4) are never a training target
  in the reference, and here neither.
* ``Cylinder_Grouping_Global_Interaction``: cylinder query r = 0.05,
  h in (-0.02, 0.04), 16 samples *among the seeds themselves* (xyz = new_xyz =
  seeds), grouped coordinates ``R^T (p - c) / r`` concatenated with the seed
  features; SharedMLP [3 + C, 256, 256] (1x1 conv + BN + ReLU); concat the
  seed's camera-frame xyz; one-head self-attention over the 16 samples
  (``LayerNorm(v + MHA)``, attention dropout 0.05); SharedMLP [259, 256, 256];
  max over the samples. Here ``kernels.grouping.cylinder_query`` (order
  "index", padded seeds masked out as neighbours), BN statistics masked to
  real seeds.
* ``Grasp_Head_Local_Interaction``: four 1x1 convs 256 -> 64 (angle, depth,
  width, score tokens), one-head attention over the 4 tokens + LayerNorm, then
  64 -> 13 angle logits, 64 -> 5 depth logits, 64 -> 1 width, 64 -> 6 score
  logits. Same here.
* ``models/loss_economicgrasp.py:get_loss``: objectness CE (mean over points),
  graspness SmoothL1 (mean over points with objectness label 1), view
  SmoothL1 (mean over seeds x views), angle / depth / score CE and width
  SmoothL1 against ``10 x width`` (means over supervised seeds; 0 when none);
  score class ``floor(score * 10 / 2)`` of the 0.1-step score; weights 1, 10,
  100, 1, 1, 1, 10. Here the same, with masks: points by ``point_mask``, the
  view term over real seeds that have some label point, the score class as
  ``floor(score * 5 + 1e-4)`` clipped to [0, 5] (the same classes for 0.1-step
  scores, without float32's 0.7 * 5 = 3.4999998 fragility).
* ``models/economicgrasp.py:pred_decode``: angle = argmax over the 13 classes
  x pi / 12, depth = (argmax over 5 + 1) x 0.01, width = clamp(1.2 w / 10, 0,
  0.1), height 0.02, score = sum_k (k / 5) x ``grasp_score_pred[k]`` with the
  *raw logits* (no softmax), rotation ``rot(-view_xyz, angle)``, centre = the
  seed, object id -1. Here ``decode``; the score is the softmax expectation
  (the stated intent) unless ``raw_score_logits=True`` reproduces the
  reference exactly.
* ``test.py``: optional ``ModelFreeCollisionDetector`` (voxelised cloud,
  approach_dist 0.05, IoU threshold) then dump; the evaluator does the NMS.
  Here ``postprocess``: ``kernels.collision.gripper_collision`` against the
  observed cloud (counts threshold ``max_collision_points``, approach_dist
  0.05), ``kernels.nms.grasp_nms`` (0.03 m, 30 deg), top-k.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax import lax

from jaxgrasp.grasp import GRIPPER, Grasps, approach_to_rotation, generate_views
from jaxgrasp.kernels.collision import gripper_collision
from jaxgrasp.kernels.grouping import cylinder_query, knn
from jaxgrasp.kernels.nms import grasp_nms
from jaxgrasp.kernels.sampling import farthest_point_sample

__all__ = [
    "LOSS_WEIGHTS", "SCORE_BINS", "EconomicHeads", "graspable_mask", "sample_seeds", "select_views",
    "template_rotations", "template_angle_class", "GROUPING_FRAMES", "group_in_cylinders", "assign_targets",
    "economic_loss", "decode", "postprocess", "smooth_l1", "cross_entropy",
]

LOSS_WEIGHTS = {"objectness": 1.0, "graspness": 10.0, "view": 100.0, "angle": 1.0, "depth": 1.0,
                "score": 1.0, "width": 10.0}
"""EconomicGrasp's loss weights (``utils/arguments.py``)."""
SCORE_BINS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
"""Score of each of the 6 score classes (``pred_decode``)."""
POINT_MATCH_RADIUS = 0.005
"""A seed is supervised when its nearest label point is closer than this (m, strict)."""


# --------------------------------------------------------------------------
# Pure pieces
# --------------------------------------------------------------------------


def smooth_l1(x: jax.Array, y: jax.Array) -> jax.Array:
    """Elementwise SmoothL1 (beta 1, torch's default)."""
    d = jnp.abs(x - y)
    return jnp.where(d < 1.0, 0.5 * d * d, d - 0.5)


def cross_entropy(logits: jax.Array, labels: jax.Array) -> jax.Array:
    """(..., C) logits, (...) int labels -> (...) negative log-likelihood."""
    lse = jax.nn.logsumexp(logits, axis=-1)
    return lse - jnp.take_along_axis(logits, labels[..., None].astype(jnp.int32), axis=-1)[..., 0]


def _masked_mean(x: jax.Array, m: jax.Array) -> jax.Array:
    m = m.astype(x.dtype)
    return jnp.sum(x * m) / jnp.maximum(jnp.sum(m), 1.0)


def graspable_mask(objectness_logits: jax.Array, graspness: jax.Array, point_mask: jax.Array,
                   threshold: float = 0.1) -> jax.Array:
    """(B, N) bool: argmax objectness == 1 (ties -> 0, as torch) & graspness > threshold & point_mask."""
    return (objectness_logits[..., 1] > objectness_logits[..., 0]) & (graspness > threshold) & point_mask


def sample_seeds(points: jax.Array, graspable: jax.Array, num_seeds: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Masked FPS of ``num_seeds`` among graspable points.

    points: (B, N, 3) camera frame m; graspable: (B, N) bool.
    Returns (index (B, M) int32, seed_mask (B, M) bool = slot < count, count (B,) int32).
    Slots past count repeat the first pick (index 0 when nothing is graspable).
    """
    idx, count = farthest_point_sample(lax.stop_gradient(points), num_seeds, graspable)
    return idx, jnp.arange(num_seeds)[None, :] < count[:, None], count


def select_views(view_score: jax.Array, key: jax.Array | None = None) -> jax.Array:
    """(B, M, V) scores -> (B, M) int32 view index: argmax (key None) or a draw
    proportional to the per-seed min-max normalised scores (training)."""
    if key is None:
        return jnp.argmax(view_score, axis=-1).astype(jnp.int32)
    s = lax.stop_gradient(view_score)
    lo, hi = s.min(-1, keepdims=True), s.max(-1, keepdims=True)
    p = (s - lo) / (hi - lo + 1e-8)
    flat = jnp.all(p <= 0, axis=-1, keepdims=True)
    logits = jnp.where(flat, 0.0, jnp.where(p > 0, jnp.log(jnp.maximum(p, 1e-30)), -jnp.inf))
    return jax.random.categorical(key, logits, axis=-1).astype(jnp.int32)


def template_rotations(num_views: int = 300) -> np.ndarray:
    """(V, 3, 3) float32 ``approach_to_rotation(-views[j], 0)``; views (V, 3) by ``generate_views``."""
    v = generate_views(num_views)
    return np.asarray(approach_to_rotation(-v, np.zeros(num_views, np.float32)), np.float32)


def group_in_cylinders(seed_xyz: jax.Array, seed_mask: jax.Array, rotations: jax.Array, *, radius: float,
                       hmin: float, hmax: float, nsample: int) -> tuple[jax.Array, jax.Array]:
    """Cylinder grouping among the seeds.

    seed_xyz (B, M, 3) m; seed_mask (B, M); rotations (B, M, 3, 3) (x = approach).
    Returns (indices (B, M, K) int32 into the seeds, local (B, M, K, 3) float32
    ``R^T (p - c) / radius``). A masked seed groups nothing real (its slots repeat
    index 0); its outputs are masked downstream.
    """
    g = jax.vmap(lambda p, r, m: cylinder_query(p, p, r, radius, hmin, hmax, nsample, mask=m))(
        seed_xyz, rotations, seed_mask)
    idx = g.indices
    nb = jax.vmap(lambda p, i: p[i])(seed_xyz, idx)  # (B, M, K, 3)
    d = (nb - seed_xyz[:, :, None, :]) / radius
    local = jnp.einsum("bmkj,bmji->bmki", d, rotations)
    return idx, local


GROUPING_FRAMES = ("label", "template")
"""``assign_targets`` / ``EconomicHeads`` ``grouping_frame``: the training-time grouping rotation."""


def template_angle_class(label_rotation: jax.Array, template_rotation: jax.Array, angle_class: jax.Array,
                         num_angles: int = 12) -> jax.Array:
    """The in-plane angle class, relative to the template view frame, of a label grasp.

    The label grasp is ``label_rotation @ Rx(k pi / A)``. Its closing axis is
    ``y_g = cos(k pi / A) y_l + sin(k pi / A) z_l`` (the columns of
    ``label_rotation``). The class returned is ``round(psi / (pi / A)) mod A``,
    with ``psi = atan2(z_t . y_g, y_t . y_g)`` measured in the template
    rotation's y-z plane. A parallel jaw is the same grasp at psi + pi, and
    that is A classes later: the same class mod A. The two approach axes
    differ only by the view lattice's re-indexing. The rounding error is at
    most pi / 2A (7.5 deg at A = 12). A mirrored (improper) label rotation is
    fine: only the approach and closing axes define the grasp.

    Args:
      label_rotation, template_rotation: (..., 3, 3), columns = gripper axes, camera frame.
      angle_class: (...) int, the label's class k in [0, A).
      num_angles: A.

    Returns:
      (...) int32 classes in [0, A).
    """
    step = jnp.pi / num_angles
    th = angle_class.astype(jnp.float32) * step
    y_g = jnp.cos(th)[..., None] * label_rotation[..., :, 1] + jnp.sin(th)[..., None] * label_rotation[..., :, 2]
    c = jnp.sum(template_rotation[..., :, 1] * y_g, axis=-1)
    s = jnp.sum(template_rotation[..., :, 2] * y_g, axis=-1)
    k = jnp.round(jnp.arctan2(s, c) / step).astype(jnp.int32)
    return jnp.mod(k, num_angles)


def assign_targets(seed_xyz: jax.Array, seed_mask: jax.Array, view_index: jax.Array,
                   targets: Mapping[str, jax.Array], *, template: jax.Array | None = None,
                   radius: float = POINT_MATCH_RADIUS, frame: str = "label") -> dict[str, jax.Array]:
    """Match seeds to economic labels (``process_grasp_labels``; module docstring).

    Args:
      seed_xyz: (B, M, 3) camera frame m; seed_mask: (B, M) bool; view_index: (B, M) int.
      targets: ``econ_targets.frame_targets`` arrays stacked over B: label_points (B, L, 3),
        label_mask (B, L), label_object (B, L), label_vgraspness (B, L, V), label_angle,
        label_depth (B, L, V) int (-1 = no entry), label_score, label_width (B, L, V),
        object_view_rot (B, K, V, 3, 3).
      template: (V, 3, 3) fallback rotations (default ``template_rotations(V)``).
      radius: point-match radius (m, strict).
      frame: the grouping rotation. "label" (the reference): the matched label's
        ``R_pose @ rot(-v_obj, 0)``; the label angles are relative to it.
        "template": ``template[view_index]``, the frame inference groups in;
        the angle targets of entries with a grasp (score > 0) are re-expressed
        in it (``template_angle_class``); a "no grasp" entry (score 0, which
        the economic labels store as angle 0, depth 0) keeps class 0, so the
        head learns one constant there in either frame. (Re-expressing those
        too turns ~85% of the angle targets of a synthetic set into
        pose-dependent noise: an earlier version did, and its angle loss
        stayed at chance.)
        Measured on a trained demo model (randomly posed synthetic objects):
        grouped in the label frame in training and in the template frame at
        inference, its predicted rotations of the entries with a grasp were a
        median 51 deg off the labels (0 deg grouped as in training): the head
        had not learned to be equivariant to the frame's in-plane turn.

    Returns dict (all (B, M) unless noted): vgraspness (B, M, V), angle int32 (12 where
      unmatched), depth int32 (4), score float32 (0), width float32 (0.1 m), has_label
      (seed real and some label point), point_valid, view_valid, valid (supervised seeds),
      rotation (B, M, 3, 3) grouping rotation (frame "label": the label's, the template without
      a label; "template": the template),
      nearest (B, M) int32 label row.
    """
    if frame not in GROUPING_FRAMES:
        raise ValueError(f"assign_targets: frame must be one of {GROUPING_FRAMES}, got {frame!r}")
    lp, lm = targets["label_points"], targets["label_mask"]
    nv = targets["label_vgraspness"].shape[-1]
    num_angles = 12
    num_depths = 4
    if template is None:
        template = jnp.asarray(template_rotations(nv))
    res = jax.vmap(lambda q, p, m: knn(q, p, 1, mask=m))(lax.stop_gradient(seed_xyz), lp, lm)
    sq, nn = res.sq_dists[..., 0], res.indices[..., 0]
    has = seed_mask & (nn < lp.shape[1])
    nn = jnp.where(has, nn, 0)

    def per_view(name):
        a = targets[name]  # (B, L, V)
        return jax.vmap(lambda t, i, v: t[i, v])(a, nn, view_index)

    ang, dep = per_view("label_angle").astype(jnp.int32), per_view("label_depth").astype(jnp.int32)
    view_valid = has & (ang >= 0)
    point_valid = has & (sq < radius * radius)
    valid = point_valid & view_valid
    vg = jax.vmap(lambda t, i: t[i])(targets["label_vgraspness"], nn)
    obj = jax.vmap(lambda t, i: t[i])(targets["label_object"], nn)
    rot_lab = jax.vmap(lambda r, o, v: r[o, v])(targets["object_view_rot"], obj, view_index)
    tmpl = template[view_index]
    score = per_view("label_score")
    if frame == "template":
        # only entries with a grasp (score > 0) have an angle to re-express: an all-zero view's entry is the
        # labels' "no grasp" (angle 0, depth 0, score 0), class 0 in whatever frame groups it
        grasp = view_valid & (score > 0)
        ang = jnp.where(grasp, template_angle_class(rot_lab, tmpl, jnp.maximum(ang, 0), num_angles), ang)
        rot = tmpl
    else:
        rot = jnp.where(has[..., None, None], rot_lab, tmpl)
    return {
        "vgraspness": vg,
        "angle": jnp.where(view_valid, ang, num_angles),
        "depth": jnp.where(view_valid, dep, num_depths),
        "score": jnp.where(view_valid, score, 0.0),
        "width": jnp.where(view_valid, per_view("label_width"), 0.1),
        "has_label": has, "point_valid": point_valid, "view_valid": view_valid, "valid": valid,
        "rotation": rot, "nearest": nn.astype(jnp.int32),
    }


def economic_loss(outputs: Mapping[str, Any], targets: Mapping[str, jax.Array],
                  weights: Mapping[str, float] = LOSS_WEIGHTS) -> tuple[jax.Array, dict[str, jax.Array]]:
    """EconomicGrasp's loss (``loss_economicgrasp.get_loss``; module docstring).

    outputs: ``EconomicHeads`` outputs with ``assigned`` (run with targets).
    targets: objectness (B, N) int/bool object label (instance > 0), graspness (B, N)
      float point graspness, point_mask (B, N) bool (optional, default all True).
    Returns (total, {term: value}); a term with nothing to average is 0.
    """
    a = outputs["assigned"]
    obj_lab = jnp.asarray(targets["objectness"]).astype(jnp.int32)
    pmask = targets.get("point_mask")
    pmask = jnp.ones(obj_lab.shape, bool) if pmask is None else jnp.asarray(pmask, bool)
    terms = {}
    terms["objectness"] = _masked_mean(cross_entropy(outputs["objectness_logits"], obj_lab), pmask)
    terms["graspness"] = _masked_mean(smooth_l1(outputs["graspness"], targets["graspness"]), pmask & (obj_lab > 0))
    vmask = jnp.broadcast_to(a["has_label"][..., None], outputs["view_score"].shape)
    terms["view"] = _masked_mean(smooth_l1(outputs["view_score"], a["vgraspness"]), vmask)
    valid = a["valid"]
    terms["angle"] = _masked_mean(cross_entropy(outputs["angle_logits"], a["angle"]), valid)
    terms["depth"] = _masked_mean(cross_entropy(outputs["depth_logits"], a["depth"]), valid)
    score_cls = jnp.clip(jnp.floor(a["score"] * 5.0 + 1e-4), 0, len(SCORE_BINS) - 1).astype(jnp.int32)
    terms["score"] = _masked_mean(cross_entropy(outputs["score_logits"], score_cls), valid)
    terms["width"] = _masked_mean(smooth_l1(outputs["width"], a["width"] * 10.0), valid)
    total = sum(weights[k] * v for k, v in terms.items())
    return total, terms


def decode(outputs: Mapping[str, jax.Array], *, num_angles: int = 12, depth_step: float = 0.01,
           max_width: float = GRIPPER.max_width, height: float = GRIPPER.height,
           raw_score_logits: bool = False) -> Grasps:
    """Head outputs -> (B, M) ``Grasps`` (``pred_decode``; module docstring).

    Uses seed_xyz (B, M, 3), seed_mask, view_index (B, M), angle_logits (B, M, A+1),
    depth_logits (B, M, D+1), score_logits (B, M, 6), width (B, M), and the
    template views (approach = -views[view_index]). Records are valid where
    ``seed_mask``; ``Grasps.to_array()`` gives the 17-value records.
    """
    nv = outputs["view_score"].shape[-1]
    views = jnp.asarray(generate_views(nv))
    k_a = jnp.argmax(outputs["angle_logits"], axis=-1)
    k_d = jnp.argmax(outputs["depth_logits"], axis=-1)
    angle = k_a.astype(jnp.float32) * (np.pi / num_angles)
    depth = (k_d.astype(jnp.float32) + 1.0) * depth_step
    s = outputs["score_logits"]
    p = s if raw_score_logits else jax.nn.softmax(s, axis=-1)
    score = jnp.sum(p * jnp.asarray(SCORE_BINS, s.dtype), axis=-1)
    width = jnp.clip(1.2 * outputs["width"] / 10.0, 0.0, max_width)
    rot = approach_to_rotation(-views[outputs["view_index"]], angle)
    return Grasps(score=score, width=width, height=jnp.full_like(score, height), depth=depth, rotation=rot,
                  translation=outputs["seed_xyz"], object_id=jnp.full(score.shape, -1, jnp.int32),
                  valid=outputs["seed_mask"])


def postprocess(grasps: Grasps, cloud: jax.Array, cloud_mask: jax.Array | None = None, *, top_k: int,
                collision: bool = True, approach_dist: float = 0.05, max_collision_points: int = 0,
                nms_translation: float = 0.03, nms_rotation_deg: float = 30.0) -> Grasps:
    """One frame: collision filter (optional) -> NMS -> top-k by score.

    grasps: (G,) fields; cloud: (P, 3) observed cloud, camera frame m; cloud_mask (P,) bool.
    Returns (top_k,) Grasps sorted by descending score; rows past the kept
    count are invalid. vmap over frames for a batch.
    """
    valid = grasps.valid & jnp.isfinite(grasps.score)
    if collision:
        c = gripper_collision(cloud, grasps.translation, grasps.rotation, grasps.width, grasps.depth,
                              point_mask=cloud_mask, grasp_valid=valid, height=grasps.height,
                              approach_dist=approach_dist, max_collision_points=max_collision_points)
        valid = valid & ~c.collision
    keep = grasp_nms(grasps.translation, grasps.rotation, grasps.score, valid, nms_translation, nms_rotation_deg)
    k = min(int(top_k), grasps.capacity)
    _, idx = lax.top_k(jnp.where(keep, grasps.score, -jnp.inf), k)
    out = jax.tree_util.tree_map(lambda x: x[idx], grasps)
    out = Grasps(**{**out.__dict__, "valid": keep[idx]})
    if k < top_k:  # pad to the requested capacity
        pad = top_k - k
        out = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, jnp.repeat(x[:1], pad, 0)], 0), out)
        out = Grasps(**{**out.__dict__, "valid": out.valid.at[k:].set(False)})
    return out


# --------------------------------------------------------------------------
# NNX modules
# --------------------------------------------------------------------------


class _SharedMLP(nnx.Module):
    """Per-element Linear + BatchNorm (masked statistics) + ReLU, layer by layer.

    A mask without any True entry (a batch with no seed at all: nothing graspable yet) would
    make the masked statistics 0 / 0: NaN in the masked outputs and, through them, NaN
    gradients and running statistics. Then the statistics are taken over every element
    instead (finite; the outputs are masked downstream) and the running statistics are
    left as they were.
    """

    def __init__(self, dims: tuple[int, ...], *, rngs: nnx.Rngs):
        self.layers = nnx.List([nnx.Linear(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:])])
        self.norms = nnx.List([nnx.BatchNorm(b, momentum=0.9, epsilon=1e-5, rngs=rngs) for b in dims[1:]])

    def __call__(self, x, mask):
        some = jnp.any(mask)
        mask = mask | ~some
        for lin, bn in zip(self.layers, self.norms):
            old = (bn.mean[...], bn.var[...])
            x = jax.nn.relu(bn(lin(x), mask=mask))
            bn.mean[...] = jnp.where(some, bn.mean[...], old[0])
            bn.var[...] = jnp.where(some, bn.var[...], old[1])
        return x


class _Attention(nnx.Module):
    """``LayerNorm(x + MHA(x, x, x))`` with one head (EconomicGrasp's AttentionModule)."""

    def __init__(self, dim: int, dropout: float, *, rngs: nnx.Rngs):
        self.mha = nnx.MultiHeadAttention(num_heads=1, in_features=dim, dropout_rate=dropout, decode=False,
                                          rngs=rngs)
        self.norm = nnx.LayerNorm(dim, epsilon=1e-5, rngs=rngs)

    def __call__(self, x, key_mask=None):
        """x (R, K, D); key_mask (R, K) bool or None: queries attend to True keys only
        (a row without any True key attends to all: its outputs are masked downstream)."""
        mask = None
        if key_mask is not None:
            km = key_mask | ~jnp.any(key_mask, axis=-1, keepdims=True)
            mask = jnp.broadcast_to(km[:, None, None, :], (x.shape[0], 1, x.shape[1], x.shape[1]))
        return self.norm(x + self.mha(x, x, x, mask=mask))


class EconomicHeads(nnx.Module):
    """EconomicGrasp after the backbone: graspable head, seeds, views, cylinder grouping, grasp head.

    Call ``model.train()`` / ``model.eval()`` for BatchNorm / dropout modes.
    ``group_width`` W is the grouped-feature encoder's width (mlp1 / attention / mlp2; EconomicGrasp's
    256, smaller for the CPU demo sizes). ``match_radius``: a seed is supervised when its nearest label
    point is closer than this (m; EconomicGrasp's 5 mm, for labels as dense as GraspNet's; a coarser
    label grid needs a larger one or few seeds are supervised). ``grouping_frame``: the training-time
    grouping rotation, "label" (the reference) or "template" (inference's; ``assign_targets``).
    """

    def __init__(self, in_channels: int = 512, *, num_seeds: int = 1024, num_views: int = 300,
                 num_angles: int = 12, num_depths: int = 4, cylinder_radius: float = 0.05, hmin: float = -0.02,
                 hmax: float = 0.04, nsample: int = 16, graspness_threshold: float = 0.1, dropout: float = 0.05,
                 group_width: int = 256, match_radius: float = POINT_MATCH_RADIUS, grouping_frame: str = "label",
                 rngs: nnx.Rngs):
        if grouping_frame not in GROUPING_FRAMES:
            raise ValueError(f"EconomicHeads: grouping_frame must be one of {GROUPING_FRAMES}, got {grouping_frame!r}")
        self.grouping_frame = grouping_frame
        self.in_channels, self.num_seeds, self.num_views = in_channels, num_seeds, num_views
        self.group_width = w = int(group_width)
        self.match_radius = float(match_radius)
        self.num_angles, self.num_depths = num_angles, num_depths
        self.radius, self.hmin, self.hmax, self.nsample = cylinder_radius, hmin, hmax, nsample
        self.graspness_threshold = graspness_threshold
        c = in_channels
        self.graspable = nnx.Linear(c, 3, rngs=rngs)
        self.view1 = nnx.Linear(c, c, rngs=rngs)
        self.view2 = nnx.Linear(c, num_views, rngs=rngs)
        self.mlp1 = _SharedMLP((3 + c, w, w), rngs=rngs)
        self.local_attn = _Attention(w + 3, dropout, rngs=rngs)
        self.mlp2 = _SharedMLP((w + 3, w, w), rngs=rngs)
        self.head_in = nnx.List([nnx.Linear(w, 64, rngs=rngs) for _ in range(4)])
        self.global_attn = _Attention(64, dropout, rngs=rngs)
        self.angle_out = nnx.Linear(64, num_angles + 1, rngs=rngs)
        self.depth_out = nnx.Linear(64, num_depths + 1, rngs=rngs)
        self.width_out = nnx.Linear(64, 1, rngs=rngs)
        self.score_out = nnx.Linear(64, len(SCORE_BINS), rngs=rngs)
        self.template = nnx.Variable(jnp.asarray(template_rotations(num_views)))

    def group_features(self, feat: jax.Array, seed_xyz: jax.Array, seed_mask: jax.Array, rot: jax.Array
                       ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Cylinder grouping among the seeds and the grouped-feature encoder (EconomicGrasp's
        ``Cylinder_Grouping_Global_Interaction``): feat (B, M, C) seed features, seed_xyz (B, M, 3)
        camera frame m, seed_mask (B, M), rot (B, M, 3, 3) view frames -> ((B, M, W) per-seed
        features, {"group_index": (B, M, K)}). Subclasses (MSGeoGrasp) replace this step."""
        gidx, local = group_in_cylinders(seed_xyz, seed_mask, rot, radius=self.radius, hmin=self.hmin,
                                         hmax=self.hmax, nsample=self.nsample)
        x = self.encode_group(self.mlp1, self.mlp2, feat, seed_xyz, seed_mask, gidx, local)
        return x, {"group_index": gidx}

    def encode_group(self, mlp1, mlp2, feat, seed_xyz, seed_mask, gidx, local, slot_mask=None):
        """One cylinder scale: [local coords, grouped seed features] -> mlp1 -> cat seed xyz ->
        local self-attention over the K slots -> mlp2 -> max over the slots.

        feat (B, M, C), seed_xyz (B, M, 3), seed_mask (B, M), gidx (B, M, K) into the seeds,
        local (B, M, K, 3) normalised view-frame coords; slot_mask (B, M, K) bool or None.
        None = EconomicGrasp's behaviour (every slot counts; padded slots repeat the first
        hit, as the CUDA query pads); given = padded slots take no part (attention keys,
        BatchNorm statistics, the max). Returns (B, M, W), W = ``group_width``.
        """
        b, m, k = gidx.shape
        gfeat = jax.vmap(lambda f, i: f[i])(feat, gidx)  # (B, M, K, C)
        m4 = seed_mask[:, :, None, None]
        if slot_mask is not None:
            m4 = m4 & slot_mask[..., None]
        x = mlp1(jnp.concatenate([local, gfeat], axis=-1), jnp.broadcast_to(m4, (b, m, k, 1)))
        coords = jnp.broadcast_to(seed_xyz[:, :, None, :], x.shape[:-1] + (3,))
        x = jnp.concatenate([x, coords], axis=-1)
        keys = None if slot_mask is None else slot_mask.reshape(-1, k)
        x = self.local_attn(x.reshape(-1, k, x.shape[-1]), key_mask=keys).reshape(x.shape)
        x = mlp2(x, jnp.broadcast_to(m4, x.shape[:-1] + (1,)))
        if slot_mask is not None:
            x = jnp.where(slot_mask[..., None], x, -jnp.inf).max(axis=2)
            return jnp.where(jnp.isfinite(x), x, 0.0)  # a seed without any real slot: 0
        return x.max(axis=2)

    def __call__(self, features: jax.Array, points: jax.Array, point_mask: jax.Array | None = None, *,
                 targets: Mapping[str, jax.Array] | None = None, key: jax.Array | None = None) -> dict[str, Any]:
        """Run the heads.

        Args:
          features: (B, N, C) float backbone features per point.
          points: (B, N, 3) float32 camera frame, metres.
          point_mask: (B, N) bool (None = all valid); masked points are never seeds.
          targets: training label arrays (``assign_targets``); when given, seeds are matched
            and grouped in the label frames (outputs["assigned"]).
          key: PRNG key for training-time view sampling (None = argmax).

        Returns dict: objectness_logits (B, N, 2), graspness (B, N), graspable (B, N) bool,
          seed_index (B, M) int32, seed_mask (B, M) bool, seed_count (B,), seed_xyz (B, M, 3),
          view_score (B, M, V), view_index (B, M) int32, rotation (B, M, 3, 3) grouping
          rotation, group_index (B, M, K), angle_logits (B, M, A+1), depth_logits (B, M, D+1),
          score_logits (B, M, 6), width (B, M) (10 x metres), and assigned (with targets).
        """
        b, n, c = features.shape
        if c != self.in_channels or points.shape != (b, n, 3):
            raise ValueError(f"EconomicHeads: expected features (B, N, {self.in_channels}) and points (B, N, 3), "
                             f"got {features.shape} and {points.shape}")
        pmask = jnp.ones((b, n), bool) if point_mask is None else jnp.asarray(point_mask, bool)
        g = self.graspable(features)
        obj_logits, graspness = g[..., :2], g[..., 2]
        graspable = graspable_mask(obj_logits, graspness, pmask, self.graspness_threshold)
        idx, seed_mask, count = sample_seeds(points, graspable, self.num_seeds)
        seed_xyz = jnp.take_along_axis(points, idx[..., None], axis=1)
        feat = jnp.take_along_axis(features, idx[..., None], axis=1)
        res = jax.nn.relu(self.view1(feat))
        view_score = self.view2(res)
        feat = feat + res
        view_index = select_views(view_score, key)
        out = {"objectness_logits": obj_logits, "graspness": graspness, "graspable": graspable,
               "seed_index": idx, "seed_mask": seed_mask, "seed_count": count, "seed_xyz": seed_xyz,
               "view_score": view_score, "view_index": view_index}
        template = self.template[...]
        if targets is not None:
            assigned = assign_targets(seed_xyz, seed_mask, view_index, targets, template=template,
                                      radius=self.match_radius, frame=self.grouping_frame)
            out["assigned"] = assigned
            rot = lax.stop_gradient(assigned["rotation"])
        else:
            rot = template[view_index]
        out["rotation"] = rot
        x, extra = self.group_features(feat, seed_xyz, seed_mask, rot)  # (B, M, W)
        out.update(extra)
        tokens = jnp.stack([lin(x) for lin in self.head_in], axis=2)  # (B, M, 4, 64)
        tokens = self.global_attn(tokens.reshape(-1, 4, 64)).reshape(tokens.shape)
        out["angle_logits"] = self.angle_out(tokens[:, :, 0])
        out["depth_logits"] = self.depth_out(tokens[:, :, 1])
        out["width"] = self.width_out(tokens[:, :, 2])[..., 0]
        out["score_logits"] = self.score_out(tokens[:, :, 3])
        return out
