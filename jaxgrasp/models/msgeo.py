"""MSGeoGrasp's grouping stage: multi-scale cylinders, scale attention, geometric enhancement (NNX).

MSGeoGrasp (seed 000_96ba2aefadc64592, section III) keeps EconomicGrasp's
framework (backbone, graspable head, seeds, views, grasp head, losses) and
replaces the single cylinder grouping of each seed (r 0.05 m, 16 samples) by:

* III-B, multi-scale cylindrical local features: S = 4 cylinders at the seed in
  its view-aligned frame (x = approach), radii (0.0125, 0.025, 0.0375, 0.05) m
  with (16, 24, 24, 32) samples, h in (-0.02, 0.04) m for all (eq. 1; one
  ``kernels.grouping.multi_scale_cylinder_query`` pass). Per scale: relative
  coordinates (view frame, divided by r_k) concatenated with the grouped seed
  features -> shared MLP -> local self-attention among the scale's points ->
  MLP -> max pooling -> f_k (256). Scale fusion (eq. 2-3): a shared
  lightweight g(f_k) scores each scale, alpha = softmax over the scales,
  f_ms = sum_k alpha_k f_k.
* III-C, geometric enhancement: per scale the masked covariance of the
  neighbourhood's view-frame relative coordinates (metres) with eps I (eq.
  4-6), ``kernels.eigh3`` through ``kernels.geometry.local_geometry``: normal =
  smallest-eigenvalue eigenvector, curvature lambda1 / sum (eq. 8), density
  log(1 + sum / r_k^2) (eq. 9), g_k = [n, c, d] (eq. 10); g = the mean over
  the scales; [f_ms, g] (261) -> linear -> 256.

What the paper leaves open, and what is chosen here (each an inference):

* Which weights are per scale: the MLPs (before and after the attention) are
  per scale, the local self-attention is shared and g is Linear(256, 256) ->
  ReLU -> Linear(256, 1). With EconomicGrasp's layer widths this adds
  1,129,985 parameters to the 15.75 M base (16.88 M, +7.17%), the paper's
  15.76 M -> 16.89 M (+7.18%); the other readings (shared MLPs: +0.13 M;
  per-scale attention: +0.9 M or +1.4 M) do not.
* Neighbours are the seeds, as EconomicGrasp groups (its grouper is called with
  the seeds as both points and centres); the small scales then hold few seeds.
* Padding: a scale's slots past its hit count take no part (attention keys,
  BatchNorm statistics, max pooling, covariance), so padded slots never change
  an output; EconomicGrasp's single scale keeps the reference's padding by the
  first hit (``EconomicHeads``).
* "+Geo" without "+MS" (Table III row 3): the geometric features still come
  from the four multi-scale cylinders (the paper computes them "within
  multi-scale cylindrical neighbourhoods"), the features from the single base
  cylinder.
* The geometric features carry no gradient (they depend only on the input
  points, through a discontinuous seed choice); eps = 1e-8 m^2 (kernel default).

Shapes: B frames, M seeds, S scales, K_s samples of scale s; camera frame
(OpenCV), metres; rotations (B, M, 3, 3) with columns = view-frame axes.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx
from jax import lax

from jaxgrasp.kernels.geometry import local_geometry
from jaxgrasp.kernels.grouping import multi_scale_cylinder_query

from .economic import EconomicHeads, _SharedMLP

__all__ = ["MS_RADII", "MS_SAMPLES", "MSGeoHeads", "geometric_features", "group_multi_scale", "scale_fusion"]

MS_RADII = (0.0125, 0.025, 0.0375, 0.05)
"""Cylinder radii of the four scales, metres (MSGeoGrasp III-B)."""
MS_SAMPLES = (16, 24, 24, 32)
"""Samples per scale."""


def group_multi_scale(seed_xyz: jax.Array, seed_mask: jax.Array, rotations: jax.Array, *,
                      radii: Sequence[float], nsamples: Sequence[int], hmin: float, hmax: float
                      ) -> list[tuple[jax.Array, jax.Array, jax.Array]]:
    """Multi-scale cylinders among the seeds, one query pass.

    seed_xyz (B, M, 3) camera frame m; seed_mask (B, M); rotations (B, M, 3, 3).
    Returns per scale s: (indices (B, M, K_s) int32 into the seeds, rel (B, M, K_s, 3)
    float32 view-frame relative coordinates ``R^T (p - c)`` in metres, slot_mask
    (B, M, K_s) bool = slot < hit count and the seed is real).
    """
    groups = jax.vmap(lambda p, r, m: multi_scale_cylinder_query(
        p, p, r, tuple(float(x) for x in radii), tuple(int(k) for k in nsamples), hmin, hmax, mask=m))(
        seed_xyz, rotations, seed_mask)
    out = []
    for g in groups:
        nb = jax.vmap(lambda p, i: p[i])(seed_xyz, g.indices)  # (B, M, K, 3)
        rel = jnp.einsum("bmkj,bmji->bmki", nb - seed_xyz[:, :, None, :], rotations)
        k = g.indices.shape[-1]
        slot = (jnp.arange(k)[None, None, :] < g.counts[..., None]) & seed_mask[..., None]
        out.append((g.indices, rel, slot))
    return out


def geometric_features(rels: Sequence[jax.Array], slot_masks: Sequence[jax.Array], radii: Sequence[float],
                       eps: float = 1e-8) -> jax.Array:
    """MSGeoGrasp eq. 4-10 per scale, averaged over the scales: (..., 5) = [n_x, n_y, n_z, c, d].

    rels: per scale (..., K_s, 3) view-frame coordinates relative to the seed, metres;
    slot_masks: per scale (..., K_s) bool; radii: r_s, metres. A scale with fewer than
    the kernel's minimum of points gives its documented degenerate values (never NaN).
    The normal's sign follows ``kernels.geometry`` (its module docstring).
    """
    feats = [local_geometry(r, m, rad, eps).features for r, m, rad in zip(rels, slot_masks, radii)]
    return jnp.mean(jnp.stack(feats, axis=0), axis=0)


def scale_fusion(features: jax.Array, score_fn) -> tuple[jax.Array, jax.Array]:
    """Eq. 2-3: features (..., S, C), score_fn (..., C) -> (...,) -> (alpha (..., S), f_ms (..., C))."""
    scores = score_fn(features)  # (..., S)
    alpha = jax.nn.softmax(scores, axis=-1)
    return alpha, jnp.einsum("...s,...sc->...c", alpha, features)


class _ScaleScore(nnx.Module):
    """g(f_k): Linear(C, C) -> ReLU -> Linear(C, 1), shared by the scales."""

    def __init__(self, dim: int, *, rngs: nnx.Rngs):
        self.l1 = nnx.Linear(dim, dim, rngs=rngs)
        self.l2 = nnx.Linear(dim, 1, rngs=rngs)

    def __call__(self, x):
        return self.l2(jax.nn.relu(self.l1(x)))[..., 0]


class MSGeoHeads(EconomicHeads):
    """EconomicGrasp's heads with MSGeoGrasp's grouping (module docstring).

    Args (besides ``EconomicHeads``'): ms: multi-scale features (III-B); geo:
    geometric enhancement (III-C); radii / nsamples: the scales; geo_eps: the
    covariance regulariser (m^2). ``ms = geo = False`` is EconomicGrasp exactly.
    """

    def __init__(self, in_channels: int = 512, *, ms: bool = True, geo: bool = True,
                 radii: Sequence[float] = MS_RADII, nsamples: Sequence[int] = MS_SAMPLES, geo_eps: float = 1e-8,
                 rngs: nnx.Rngs, **kw):
        super().__init__(in_channels, rngs=rngs, **kw)
        if len(radii) != len(nsamples) or not radii:
            raise ValueError(f"MSGeoHeads: expected radii and nsamples of one non-zero length, got {radii}, {nsamples}")
        self.ms, self.geo = bool(ms), bool(geo)
        self.radii, self.nsamples, self.geo_eps = tuple(float(r) for r in radii), tuple(int(k) for k in nsamples), float(geo_eps)
        c = in_channels
        if self.ms:  # per-scale MLPs replace the single scale's
            w = self.group_width
            self.mlp1 = nnx.List([_SharedMLP((3 + c, w, w), rngs=rngs) for _ in self.radii])
            self.mlp2 = nnx.List([_SharedMLP((w + 3, w, w), rngs=rngs) for _ in self.radii])
            self.scale_score = _ScaleScore(w, rngs=rngs)
        if self.geo:
            self.geo_proj = nnx.Linear(self.group_width + 5, self.group_width, rngs=rngs)

    def group_features(self, feat, seed_xyz, seed_mask, rot):
        """(B, M, W) seed features from the multi-scale / geometric grouping; extras:
        group_index (the largest scale's, or the base cylinder's), scale_alpha (B, M, S)
        with ms, geometry (B, M, 5) with geo."""
        extra = {}
        groups = None
        if self.ms or self.geo:
            groups = group_multi_scale(seed_xyz, seed_mask, rot, radii=self.radii, nsamples=self.nsamples,
                                       hmin=self.hmin, hmax=self.hmax)
        if self.ms:
            fs = [self.encode_group(m1, m2, feat, seed_xyz, seed_mask, idx, rel / r, slot_mask=slot)
                  for (idx, rel, slot), r, m1, m2 in zip(groups, self.radii, self.mlp1, self.mlp2)]
            alpha, x = scale_fusion(jnp.stack(fs, axis=2), self.scale_score)
            extra["scale_alpha"] = alpha
            extra["group_index"] = groups[-1][0]
        else:
            x, base = super().group_features(feat, seed_xyz, seed_mask, rot)
            extra.update(base)
        if self.geo:
            g = geometric_features([lax.stop_gradient(rel) for _, rel, _ in groups], [s for _, _, s in groups],
                                   self.radii, self.geo_eps)
            g = jnp.where(seed_mask[..., None], g, 0.0)
            extra["geometry"] = g
            x = self.geo_proj(jnp.concatenate([x, g], axis=-1))
        return x, extra
