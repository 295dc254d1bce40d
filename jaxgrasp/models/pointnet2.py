"""PointNet++ backbone (graspnet-baseline / VoteNet ``Pointnet2Backbone``) in Flax NNX, with masks.

Layer list as graspnet-baseline ``models/backbone.py`` (``Pointnet2Backbone``,
the VoteNet backbone): four set-abstraction (SA) layers, then feature
propagation (FP) back up. The reference stops at FP2 (1024 points, the seeds);
the jaxgrasp heads need one feature per input point, so two more FP layers go
back to SA1's centres and to the input points, and a 1x1 linear maps to
``out_channels`` (512 by default, MinkUNet14D's width)::

  SA1  FPS 2048 centres, ball r 0.04, 64 samples, MLP 3 (+Cin) -> 64, 64, 128
  SA2  FPS 1024,         ball r 0.1,  32,         MLP 3 + 128  -> 128, 128, 256
  SA3  FPS 512,          ball r 0.2,  16,         MLP 3 + 256  -> 128, 128, 256
  SA4  FPS 256,          ball r 0.3,  16,         MLP 3 + 256  -> 128, 128, 256
  FP1  SA4 -> SA3   3-NN interpolation, cat skip, MLP 256 + 256 -> 256, 256
  FP2  SA3 -> SA2                                  MLP 256 + 256 -> 256, 256   (reference ends here)
  FP3  SA2 -> SA1                                  MLP 256 + 128 -> 256, 256
  FP4  SA1 -> input points                         MLP 256 (+Cin) -> 256, 256
  final  linear 256 -> out_channels (+bias)

Set abstraction (pointnet2 ``PointnetSAModuleVotes`` with ``use_xyz=True,
normalize_xyz=True``): centres are a farthest point sample of the layer's
input points (``kernels.sampling.farthest_point_sample``); each centre groups
the first K points (index order, as the CUDA ``ball_query``) with
``|p - c|^2 < r^2`` (``kernels.grouping.ball_query``); each neighbour's input
is ``[(p - c) / r, f]`` (relative xyz divided by the radius first, then its
features); a shared MLP (per layer: linear without bias, BatchNorm, ReLU;
pointnet2's ``SharedMLP(bn=True)``) runs on every (centre, neighbour) pair and
a max over the neighbours gives the centre's feature.

Feature propagation (pointnet2 ``PointnetFPModule``): each target point takes
the 3 nearest source points (``kernels.grouping.knn``), weights
``w_j = 1 / (d_j + 1e-8)`` (d the Euclidean distance, metres) normalised to
sum 1, interpolates their features, concatenates the skip features of the
target level (interpolated first, as the reference's ``torch.cat``), and
runs a shared MLP. The weights carry no gradient (pointnet2's ``three_nn`` /
``three_interpolate`` have none for them); gradients reach the points through
the grouped relative coordinates.

Masks (what differs from the reference, which has no padding):

* points with ``point_mask`` False or a non-finite coordinate take no part:
  FPS never picks them, no ball or 3-NN query returns them, and their
  outputs are 0. Appending masked points changes nothing for the valid ones
  (training mode included: statistics skip them too).
* FPS returns ``count = min(M, valid points)``; centres past the count are
  padding: masked at that level and every later one (so fewer valid points
  than centres works). A sample with no valid point gives all zeros.
* a neighbour slot is real when ``slot < counts`` of its ball; the max-pool
  and the BatchNorm statistics use real slots of valid centres only. (The
  reference pads each ball by repeating its first hit; the max is the same,
  but its BatchNorm statistics count the repeats. In eval mode, with running
  statistics, the two agree.)
* BatchNorm (``MaskedBatchNorm``: eps 1e-5, momentum 0.1, PyTorch semantics)
  normalises over the valid entries of the whole batch in training mode, so
  samples of a batch interact there; in eval mode (``model.eval()``) a batch
  equals separate calls.

Permutation: the output is equivariant to permutations of the valid points
that keep the first valid point first (FPS starts there) and, for the
index-order ball query, when no ball holds more than K points (otherwise the
first K by index depend on the order; ``group_order="nearest"`` takes the K
nearest instead, order-independent up to distance ties).

Init: shared-MLP linears kaiming normal (std sqrt(2 / fan_in), pointnet2's
``SharedMLP`` init); the final linear PyTorch's default (weight and bias
uniform(+-1 / sqrt(fan_in))).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxgrasp.kernels import grouping as _grouping
from jaxgrasp.kernels import sampling as _sampling

from .minkunet import MaskedBatchNorm, check_backbone_inputs

__all__ = [
    "FeaturePropagation",
    "PointNet2Backbone",
    "SetAbstraction",
    "SharedMLP",
    "group_points",
    "masked_max",
    "three_nn_weights",
]

_EPS_DIST = 1e-8  # pointnet2 PointnetFPModule: 1 / (dist + 1e-8)


# ----------------------------------------------------------------------------
# pure building blocks


def _gather(x: jax.Array, idx: jax.Array) -> jax.Array:
    """x: (B, N, C); idx: (B, ...) int in [0, N). Returns (B, ..., C)."""
    return jax.vmap(lambda a, i: a[i])(x, idx)


def group_points(points: jax.Array, mask: jax.Array, num_centres: int, radius: float, num_samples: int,
                 *, order: str = "index"):
    """FPS centres and their ball neighbourhoods for a batch of clouds.

    Args:
      points: (B, N, 3) float32, any frame, metres; entries at masked points
        must be finite (``PointNet2Backbone`` zeroes them).
      mask: (B, N) bool, False excludes a point.
      num_centres: M, static int >= 1.
      radius: static float > 0, metres (strict ``|p - c|^2 < r^2``).
      num_samples: K, static int >= 1, neighbours kept per centre.
      order: ball query order, "index" (pointnet2) or "nearest".

    Returns:
      centre_idx: (B, M) int32 FPS indices into points (padding repeats the
        first pick).
      centre_mask: (B, M) bool, ``arange(M) < count``.
      nbr_idx: (B, M, K) int32 neighbour indices into points.
      slot_valid: (B, M, K) bool, real neighbour slots of valid centres.
      hits: (B, M) int32 points inside each ball before the K cut (0 at
        padding centres).
    """
    # indices only: no gradient through the queries (farthest_point_sample
    # does not trace under jax.grad of its points on jax 0.9: stop it here)
    pts = jax.lax.stop_gradient(points)
    centre_idx, count = _sampling.farthest_point_sample(pts, num_centres, mask)
    m = centre_idx.shape[-1]
    centre_mask = jnp.arange(m, dtype=jnp.int32)[None, :] < count[:, None]
    centres = _gather(pts, centre_idx)
    g = jax.vmap(lambda p, c, k: _grouping.ball_query(p, c, radius, num_samples, k, order=order))(pts, centres, mask)
    slot_valid = (jnp.arange(num_samples, dtype=jnp.int32)[None, None, :] < g.counts[..., None]) & centre_mask[..., None]
    hits = jnp.where(centre_mask, g.hits, 0)
    return centre_idx.astype(jnp.int32), centre_mask, g.indices, slot_valid, hits


def masked_max(x: jax.Array, valid: jax.Array) -> jax.Array:
    """Max over axis -2 of ``x`` (..., K, C) where ``valid`` (..., K); 0 where
    no slot is valid (never -inf)."""
    m = jnp.max(jnp.where(valid[..., None], x, -jnp.inf), axis=-2)
    return jnp.where(jnp.any(valid, axis=-1)[..., None], m, 0.0)


def three_nn_weights(targets: jax.Array, sources: jax.Array, source_mask: jax.Array):
    """Inverse-distance weights of the 3 nearest valid sources of each target.

    Args:
      targets: (B, n, 3) float32, metres. sources: (B, m, 3) float32, same frame.
      source_mask: (B, m) bool.

    Returns:
      idx: (B, n, 3) int32 in [0, m) (clamped; weight 0 where no source).
      weight: (B, n, 3) float32, ``(1 / (d + 1e-8))`` normalised to sum 1 over
        the real neighbours (d Euclidean, metres); all 0 when no source is
        valid; no gradient (stop_gradient, as pointnet2's three_nn).
    """
    m = sources.shape[1]
    nn = jax.vmap(lambda q, p, k: _grouping.knn(q, p, 3, k))(
        jax.lax.stop_gradient(targets), jax.lax.stop_gradient(sources), source_mask)
    real = nn.indices < m
    d = jnp.sqrt(jnp.where(real, nn.sq_dists, 0.0))
    recip = jnp.where(real, 1.0 / (d + _EPS_DIST), 0.0)
    norm = jnp.sum(recip, axis=-1, keepdims=True)
    weight = jnp.where(norm > 0, recip / jnp.where(norm > 0, norm, 1.0), 0.0)
    return jnp.minimum(nn.indices, m - 1).astype(jnp.int32), jax.lax.stop_gradient(weight)


# ----------------------------------------------------------------------------
# layers


def _kaiming_normal(key, shape, dtype=jnp.float32):
    """PyTorch ``kaiming_normal_`` (fan_in, ReLU gain) for an (in, out) kernel."""
    return math.sqrt(2.0 / shape[0]) * jax.random.normal(key, shape, dtype)


class SharedMLP(nnx.Module):
    """pointnet2 ``SharedMLP(bn=True)``: per layer linear (no bias),
    ``MaskedBatchNorm``, ReLU, applied to every entry of (..., F) features.

    Args: in_features; widths: output width of each layer (>= 1 layer); rngs.
    """

    def __init__(self, in_features: int, widths: Sequence[int], *, rngs: nnx.Rngs):
        dims = (int(in_features),) + tuple(int(w) for w in widths)
        self.in_features, self.widths = dims[0], dims[1:]
        self.layers = nnx.List([nnx.Linear(a, b, use_bias=False, kernel_init=_kaiming_normal, rngs=rngs)
                                for a, b in zip(dims[:-1], dims[1:])])
        self.norms = nnx.List([MaskedBatchNorm(b) for b in dims[1:]])

    def __call__(self, x: jax.Array, valid: jax.Array) -> jax.Array:
        """x: (..., F_in) float; valid: x.shape[:-1] bool (statistics over
        valid entries only). Returns (..., widths[-1]), 0 at invalid entries."""
        for lin, bn in zip(self.layers, self.norms):
            x = jax.nn.relu(bn(lin(x), valid))
        return x


class SetAbstraction(nnx.Module):
    """One SA layer: FPS centres, ball grouping, shared MLP, masked max-pool.

    Args (constructor):
      in_features: feature channels of the input points (0: xyz only).
      num_centres: M; radius: metres; num_samples: K; widths: MLP widths
        (the first layer takes 3 + in_features: normalised xyz, then features).
      order: ball query order ("index" as pointnet2, or "nearest").
      rngs: nnx.Rngs with a ``params`` stream.
    """

    def __init__(self, in_features: int, num_centres: int, radius: float, num_samples: int, widths: Sequence[int],
                 *, order: str = "index", rngs: nnx.Rngs):
        self.in_features, self.num_centres, self.radius = int(in_features), int(num_centres), float(radius)
        self.num_samples, self.order = int(num_samples), order
        self.mlp = SharedMLP(3 + self.in_features, widths, rngs=rngs)
        self.out_features = self.mlp.widths[-1]

    def __call__(self, points: jax.Array, mask: jax.Array, features: jax.Array | None):
        """points: (B, N, 3) float32 metres (finite); mask: (B, N) bool;
        features: (B, N, in_features) float32 or None (in_features 0).

        Returns (centres (B, M, 3) metres, centre_mask (B, M) bool,
        features (B, M, out_features) float32 (0 at padding centres),
        centre_idx (B, M) int32 into points, hits (B, M) int32)."""
        cidx, cmask, nidx, slot, hits = group_points(points, mask, self.num_centres, self.radius,
                                                     self.num_samples, order=self.order)
        centres = _gather(points, cidx)
        rel = (_gather(points, nidx) - centres[:, :, None, :]) / self.radius  # (B, M, K, 3)
        x = rel if features is None else jnp.concatenate([rel, _gather(features, nidx)], axis=-1)
        x = jnp.where(slot[..., None], x, 0.0)
        x = self.mlp(x, slot)
        return centres, cmask, masked_max(x, slot), cidx, hits


class FeaturePropagation(nnx.Module):
    """One FP layer: 3-NN inverse-distance interpolation from sources to
    targets, concat the targets' skip features, shared MLP.

    Args (constructor): in_features (source + skip channels), widths, rngs.
    """

    def __init__(self, in_features: int, widths: Sequence[int], *, rngs: nnx.Rngs):
        self.mlp = SharedMLP(in_features, widths, rngs=rngs)
        self.in_features, self.out_features = self.mlp.in_features, self.mlp.widths[-1]

    def __call__(self, targets: jax.Array, target_mask: jax.Array, skip: jax.Array | None,
                 sources: jax.Array, source_mask: jax.Array, source_features: jax.Array) -> jax.Array:
        """targets: (B, n, 3), sources: (B, m, 3) metres; masks (B, n) / (B, m)
        bool; skip: (B, n, C_skip) or None; source_features: (B, m, C_src).
        Returns (B, n, out_features), 0 at masked targets."""
        idx, w = three_nn_weights(targets, sources, source_mask)
        interp = jnp.sum(_gather(source_features, idx) * w[..., None], axis=-2)  # (B, n, C_src)
        x = interp if skip is None else jnp.concatenate([interp, skip], axis=-1)
        x = jnp.where(target_mask[..., None], x, 0.0)
        return self.mlp(x, target_mask)


# ----------------------------------------------------------------------------
# network


def _ints(name, v, n, where):
    v = tuple(v)
    if len(v) != n or not all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x >= 1 for x in v):
        raise ValueError(f"{name} in {where}: expected {n} ints >= 1, got {v}")
    return tuple(int(x) for x in v)


def _widths(name, v, n, where):
    v = tuple(tuple(w) for w in v)
    if len(v) != n:
        raise ValueError(f"{name} in {where}: expected {n} width tuples (one per level), got {len(v)}")
    for i, w in enumerate(v):
        _ints(f"{name}[{i}]", w, len(w), where)
        if not w:
            raise ValueError(f"{name}[{i}] in {where}: expected at least one width, got ()")
    return tuple(tuple(int(x) for x in w) for w in v)


class PointNet2Backbone(nnx.Module):
    """PointNet++ backbone (graspnet-baseline's, with FP layers down to the
    input points): per-point features from a point cloud; a config
    alternative to ``MinkUNet14D`` with the same call.

    Args (constructor):
      in_channels: input feature channels per point (0, the reference: xyz
        only). Enter the first SA MLP after the 3 normalised coordinates and
        FP4's MLP as its skip.
      out_channels: output feature channels (512, as MinkUNet14D).
      num_centres: FPS centres per SA level, L static ints (2048, 1024, 512, 256).
      radii: ball radius per level, metres (0.04, 0.1, 0.2, 0.3).
      samples: neighbours per centre, per level (64, 32, 16, 16).
      sa_mlps: L tuples of MLP widths ((64, 64, 128), (128, 128, 256),
        (128, 128, 256), (128, 128, 256)); input widths follow (3 + previous).
      fp_mlps: L tuples of MLP widths, FP1 (level L -> L-1) first, the last
        one to the input points ((256, 256),) * 4.
      group_order: ball query order: "index" (pointnet2) or "nearest".
      rngs: nnx.Rngs with a ``params`` stream.
    """

    def __init__(self, in_channels: int = 0, out_channels: int = 512, *,
                 num_centres: Sequence[int] = (2048, 1024, 512, 256),
                 radii: Sequence[float] = (0.04, 0.1, 0.2, 0.3),
                 samples: Sequence[int] = (64, 32, 16, 16),
                 sa_mlps: Sequence[Sequence[int]] = ((64, 64, 128), (128, 128, 256), (128, 128, 256), (128, 128, 256)),
                 fp_mlps: Sequence[Sequence[int]] = ((256, 256), (256, 256), (256, 256), (256, 256)),
                 group_order: str = "index",
                 rngs: nnx.Rngs):
        where = "PointNet2Backbone"
        if isinstance(in_channels, bool) or not isinstance(in_channels, (int, np.integer)) or in_channels < 0:
            raise ValueError(f"in_channels in {where}: expected an int >= 0, got {in_channels!r}")
        if isinstance(out_channels, bool) or not isinstance(out_channels, (int, np.integer)) or out_channels < 1:
            raise ValueError(f"out_channels in {where}: expected an int >= 1, got {out_channels!r}")
        num_centres = tuple(num_centres)
        nl = len(num_centres)
        if nl < 1:
            raise ValueError(f"num_centres in {where}: expected at least one level, got ()")
        num_centres = _ints("num_centres", num_centres, nl, where)
        samples = _ints("samples", samples, nl, where)
        radii = tuple(radii)
        if len(radii) != nl or not all(isinstance(r, (int, float, np.floating, np.integer)) and math.isfinite(r) and r > 0
                                       for r in radii):
            raise ValueError(f"radii in {where}: expected {nl} finite floats > 0 (metres), got {radii}")
        radii = tuple(float(r) for r in radii)
        sa_mlps = _widths("sa_mlps", sa_mlps, nl, where)
        fp_mlps = _widths("fp_mlps", fp_mlps, nl, where)
        if group_order not in ("index", "nearest"):
            raise ValueError(f"group_order in {where}: expected 'index' or 'nearest', got {group_order!r}")
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.num_centres, self.radii, self.samples = num_centres, radii, samples
        self.sa_mlps, self.fp_mlps, self.group_order = sa_mlps, fp_mlps, group_order

        sa, c = [], self.in_channels
        level_ch = [c]  # feature channels at level 0 (input) .. L
        for l in range(nl):
            sa.append(SetAbstraction(c, num_centres[l], radii[l], samples[l], sa_mlps[l], order=group_order, rngs=rngs))
            c = sa[-1].out_features
            level_ch.append(c)
        fp = []
        for i in range(nl):
            tgt = nl - 1 - i  # FP i: level tgt + 1 -> tgt
            fp.append(FeaturePropagation(c + level_ch[tgt], fp_mlps[i], rngs=rngs))
            c = fp[-1].out_features
        self.sa = nnx.List(sa)
        self.fp = nnx.List(fp)
        b = 1.0 / math.sqrt(c)
        self.final = nnx.Linear(
            c, self.out_channels, use_bias=True,
            kernel_init=lambda k, s, d=jnp.float32: jax.random.uniform(k, s, d, -b, b),
            bias_init=lambda k, s, d=jnp.float32: jax.random.uniform(k, s, d, -b, b), rngs=rngs)

    def __call__(self, points: jax.Array, point_mask: jax.Array | None = None, features: jax.Array | None = None,
                 *, return_aux: bool = False):
        """Per-point features.

        Args:
          points: (B, N, 3) float, camera frame (any frame works; radii are in
            its units), metres.
          point_mask: (B, N) bool or None (all valid). Masked and non-finite
            points take no part and get zero features.
          features: (B, N, in_channels) float or None (ones, as MinkUNet14D;
            nothing when in_channels is 0).
          return_aux: static; also return a dict of int32 diagnostics:
            ``counts`` (B, L) valid centres per SA level (``min(M_l, valid
            points of the level below)``), ``overflow`` (B, L) valid centres
            whose ball held more than K points (the extra ones are dropped).

        Returns:
          (B, N, out_channels) float32 (0 at masked points); with return_aux a
          (features, aux) pair.

        Raises:
          ValueError / TypeError: shapes / dtypes (static checks).
        """
        points, point_mask, features = check_backbone_inputs(points, point_mask, features, self.in_channels,
                                                             "PointNet2Backbone")
        b, n, _ = points.shape
        mask = jnp.asarray(point_mask) & jnp.all(jnp.isfinite(points), axis=-1)
        points = jnp.where(mask[..., None], points, 0.0)
        if features is not None:
            features = jnp.where(mask[..., None], jnp.asarray(features, jnp.float32), 0.0)

        xyz, masks, feats = [points], [mask], [features]
        counts, overflow = [], []
        for l, layer in enumerate(self.sa):
            c, cm, f, _, hits = layer(xyz[-1], masks[-1], feats[-1])
            xyz.append(c)
            masks.append(cm)
            feats.append(f)
            counts.append(jnp.sum(cm, axis=-1, dtype=jnp.int32))
            overflow.append(jnp.sum(hits > self.samples[l], axis=-1, dtype=jnp.int32))
        nl = len(self.sa)
        x = feats[-1]
        for i, layer in enumerate(self.fp):
            t = nl - 1 - i
            x = layer(xyz[t], masks[t], feats[t], xyz[t + 1], masks[t + 1], x)
        out = jnp.where(mask[..., None], self.final(x), 0.0)
        if not return_aux:
            return out
        return out, {"counts": jnp.stack(counts, axis=-1), "overflow": jnp.stack(overflow, axis=-1)}
