"""MinkUNet14D, the sparse 3-D conv backbone of GSNet and EconomicGrasp, in Flax NNX.

Layer list as in graspness_implementation ``models/backbone_resunet14.py``
(``MinkUNet14D``) and EconomicGrasp ``models/backbone.py`` (``TDUnet``, the same
network): BasicBlock, one block per stage, INIT_DIM 32, PLANES (32, 64, 128,
256, 192, 192, 192, 192), MinkowskiBatchNorm (eps 1e-5, momentum 0.1), ReLU,
no conv bias except the final 1x1 conv. Level l has tensor stride 2**l
(voxel edge ``voxel_size * 2**l``)::

  conv0p1s1  k5  Cin->32   bn0 relu                          -> out_p1    (l0)
  conv1p1s2  k2s2 32->32   bn1 relu  block1 32->32            -> out_b1p2  (l1)
  conv2p2s2  k2s2 32->32   bn2 relu  block2 32->64   (+1x1 ds) -> out_b2p4  (l2)
  conv3p4s2  k2s2 64->64   bn3 relu  block3 64->128  (+1x1 ds) -> out_b3p8  (l3)
  conv4p8s2  k2s2 128->128 bn4 relu  block4 128->256 (+1x1 ds)             (l4)
  convtr4p16s2 k2s2 256->192 bntr4 relu  cat out_b3p8 -> block5 320->192 (+ds) (l3)
  convtr5p8s2  k2s2 192->192 bntr5 relu  cat out_b2p4 -> block6 256->192 (+ds) (l2)
  convtr6p4s2  k2s2 192->192 bntr6 relu  cat out_b1p2 -> block7 224->192 (+ds) (l1)
  convtr7p2s2  k2s2 192->192 bntr7 relu  cat out_p1   -> block8 224->192 (+ds) (l0)
  final      k1  192->512 (+bias)

BasicBlock(i, p): conv k3 i->p, bn, relu, conv k3 p->p, bn, + residual (1x1
conv i->p + bn when i != p), relu. ``cat`` puts the upsampled features first,
then the skip (``ME.cat(out, skip)``).

Input: GSNet / EconomicGrasp feed a constant 1 per channel (``np.ones_like``
of the 3-D cloud, so in_channels = 3); here ``features=None`` does that, and
given features are averaged per voxel. Voxels are ``floor(p / 0.005)``
(ME's ``sparse_quantize`` floor), output features are gathered back to
the points through the point -> voxel map.

BatchNorm statistics are taken over the valid voxels of the whole batch
(MinkowskiBatchNorm normalises all voxels of a batched sparse tensor
together), so in training mode samples of a batch interact; in eval mode
(``model.eval()``, running statistics) a batch equals separate calls.

Static capacities: level l keeps at most ``capacities[l]`` voxels; voxels
beyond are dropped (their points get zero features), and counted in the aux
output (``return_aux=True``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxgrasp import _checks
from jaxgrasp.kernels import voxel as _voxel

from .sparse import masked_moments, sparse_conv, sparse_conv_transpose

__all__ = [
    "BasicBlock",
    "Geometry",
    "MaskedBatchNorm",
    "MinkUNet14D",
    "SparseConv",
    "SparseConvTranspose",
    "build_geometry",
    "default_capacities",
]

NUM_LEVELS = 5  # tensor strides 1, 2, 4, 8, 16


# ----------------------------------------------------------------------------
# input checks (shared by the backbones)


def check_backbone_inputs(points, point_mask, features, in_channels: int, where: str):
    """A backbone's (points (B, N, 3) float, point_mask (B, N) bool or None, features
    (B, N, in_channels) float or None), checked statically. Returns (points float32,
    mask (None -> all True), features: given -> as is; None -> ones (B, N, in_channels),
    or None when in_channels is 0). Raises TypeError / ValueError naming ``where``."""
    _checks.check_float("points", points, where)
    if np.ndim(points) != 3 or np.shape(points)[-1] != 3:
        raise ValueError(f"points in {where}: expected shape (B, N, 3), got {_checks.shape_str(np.shape(points))}")
    b, n, _ = np.shape(points)
    points = jnp.asarray(points, jnp.float32)
    if point_mask is None:
        point_mask = jnp.ones((b, n), bool)
    elif tuple(np.shape(point_mask)) != (b, n) or getattr(point_mask, "dtype", None) != jnp.bool_:
        raise ValueError(f"point_mask in {where}: expected a ({b}, {n}) bool array (points.shape[:2]), got "
                         f"{_checks.shape_str(np.shape(point_mask))} {getattr(point_mask, 'dtype', None)}")
    if features is None:
        features = jnp.ones((b, n, in_channels), jnp.float32) if in_channels else None
    else:
        _checks.check_float("features", features, where)
        if tuple(np.shape(features)) != (b, n, in_channels):
            raise ValueError(f"features in {where}: expected shape ({b}, {n}, {in_channels}) (B, N, in_channels), "
                             f"got {_checks.shape_str(np.shape(features))}")
    return points, point_mask, features


# ----------------------------------------------------------------------------
# layers


class SparseConv(nnx.Module):
    """Sparse conv layer: kernel (K, Cin, Cout) applied through a map.

    K = kernel_volume (125 for k5, 27 for k3, 8 for k2-s2, 1 for k1).
    Init as the reference's ``weight_initialization``: kaiming normal,
    fan_out = K * Cout, ReLU gain (std = sqrt(2 / (K * Cout))); bias (final
    layer only) uniform(+-1 / sqrt(K * Cin)) as ME's ``reset_parameters``.
    """

    def __init__(self, in_features: int, out_features: int, kernel_volume: int, *, use_bias: bool = False,
                 rngs: nnx.Rngs):
        self.in_features, self.out_features, self.kernel_volume = in_features, out_features, kernel_volume
        std = math.sqrt(2.0 / (kernel_volume * out_features))
        self.kernel = nnx.Param(std * jax.random.normal(rngs.params(), (kernel_volume, in_features, out_features)))
        if use_bias:
            b = 1.0 / math.sqrt(kernel_volume * in_features)
            self.bias = nnx.Param(jax.random.uniform(rngs.params(), (out_features,), minval=-b, maxval=b))
        else:
            self.bias = None

    def __call__(self, x: jax.Array, nbr: jax.Array | None, valid: jax.Array | None = None) -> jax.Array:
        """x: (B, C_in, Cin); nbr: (B, C_out, K) map, or None for K = 1 on the
        same set (a per-voxel matmul); valid: (B, C_out) bool, needed with a
        bias (invalid rows stay 0). Returns (B, C_out, Cout)."""
        w = self.kernel[...]
        if nbr is None:
            if self.kernel_volume != 1:
                raise ValueError(f"SparseConv: nbr=None needs kernel_volume 1, this layer has {self.kernel_volume}")
            y = x @ w[0]
        else:
            y = sparse_conv(x, nbr, w)
        if self.bias is not None:
            if valid is None:
                raise ValueError("SparseConv with a bias needs valid (B, C_out) to keep invalid slots 0")
            y = jnp.where(valid[..., None], y + self.bias[...], 0.0)
        return y


class SparseConvTranspose(nnx.Module):
    """Kernel-2 / stride-2 transposed conv, kernel (8, Cin, Cout), no bias.
    Init as ME's default ``reset_parameters(is_transpose=True)`` (the
    reference's kaiming re-init skips transposed convs): uniform(+-1 /
    sqrt(8 * Cout))."""

    def __init__(self, in_features: int, out_features: int, kernel_volume: int = 8, *, rngs: nnx.Rngs):
        self.in_features, self.out_features, self.kernel_volume = in_features, out_features, kernel_volume
        b = 1.0 / math.sqrt(kernel_volume * out_features)
        self.kernel = nnx.Param(
            jax.random.uniform(rngs.params(), (kernel_volume, in_features, out_features), minval=-b, maxval=b))

    def __call__(self, x: jax.Array, parent: jax.Array, child: jax.Array) -> jax.Array:
        """x: (B, Cc, Cin) coarse; parent, child: (B, Cf) from upsample_map.
        Returns (B, Cf, Cout)."""
        return sparse_conv_transpose(x, parent, child, self.kernel[...])


class MaskedBatchNorm(nnx.Module):
    """BatchNorm over the valid voxels only (PyTorch BatchNorm1d semantics).

    Training (``use_running_average=False``): normalise with the biased
    mean / variance over all valid rows of the batch; update the running
    stats ``r = (1 - momentum) * r + momentum * s`` with the unbiased
    variance (n / (n - 1)); with no valid rows the running stats are kept.
    Eval (``use_running_average=True``, set by ``model.eval()``): use the
    running stats. Output rows at invalid slots are 0.
    """

    def __init__(self, num_features: int, *, momentum: float = 0.1, epsilon: float = 1e-5,
                 use_running_average: bool = False):
        self.num_features, self.momentum, self.epsilon = num_features, momentum, epsilon
        self.use_running_average = use_running_average
        self.scale = nnx.Param(jnp.ones((num_features,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((num_features,), jnp.float32))
        self.mean = nnx.BatchStat(jnp.zeros((num_features,), jnp.float32))
        self.var = nnx.BatchStat(jnp.ones((num_features,), jnp.float32))

    def __call__(self, x: jax.Array, valid: jax.Array, use_running_average: bool | None = None) -> jax.Array:
        """x: (..., C, F) float; valid: (..., C) bool. Returns (..., C, F)."""
        ura = self.use_running_average if use_running_average is None else use_running_average
        if ura:
            mean, var = self.mean[...], self.var[...]
        else:
            mean, var, n = masked_moments(x, valid)
            m = self.momentum
            upd = n > 0
            unbiased = var * (n / jnp.maximum(n - 1.0, 1.0))
            self.mean[...] = jnp.where(upd, (1 - m) * self.mean[...] + m * mean, self.mean[...])
            self.var[...] = jnp.where(upd, (1 - m) * self.var[...] + m * unbiased, self.var[...])
        y = (x - mean) * (jax.lax.rsqrt(var + self.epsilon) * self.scale[...]) + self.bias[...]
        return jnp.where(valid[..., None], y, 0.0)


class BasicBlock(nnx.Module):
    """ME ``BasicBlock`` (expansion 1, stride 1): k3 conv, BN, ReLU, k3 conv,
    BN, + residual (1x1 conv + BN when in != out), ReLU."""

    def __init__(self, in_features: int, planes: int, *, rngs: nnx.Rngs):
        self.conv1 = SparseConv(in_features, planes, 27, rngs=rngs)
        self.norm1 = MaskedBatchNorm(planes)
        self.conv2 = SparseConv(planes, planes, 27, rngs=rngs)
        self.norm2 = MaskedBatchNorm(planes)
        if in_features != planes:
            self.ds_conv = SparseConv(in_features, planes, 1, rngs=rngs)
            self.ds_norm = MaskedBatchNorm(planes)
        else:
            self.ds_conv = self.ds_norm = None

    def __call__(self, x: jax.Array, nbr: jax.Array, valid: jax.Array) -> jax.Array:
        """x: (B, C, in); nbr: (B, C, 27) kernel-3 map of the same set; valid (B, C)."""
        out = jax.nn.relu(self.norm1(self.conv1(x, nbr), valid))
        out = self.norm2(self.conv2(out, nbr), valid)
        res = x if self.ds_conv is None else self.ds_norm(self.ds_conv(x, None), valid)
        return jax.nn.relu(out + res)


# ----------------------------------------------------------------------------
# geometry (no parameters)


class Geometry(NamedTuple):
    """Voxel sets and maps of one batch, leading dim B on every field.

    levels: tuple of 5 ``Voxels`` (tensor strides 1, 2, 4, 8, 16); level 0 is
      ``voxelize(points)`` (its ``point_to_voxel`` maps points to slots), level
      l + 1 is ``downsample(level l)``.
    nbr5: (B, C0, 125) kernel-5 map of level 0.
    nbr3: tuple of 5 (B, C_l, 27) kernel-3 maps (one per level).
    children: tuple of 4 (B, C_{l+1}, 8) child maps (level l -> l + 1).
    up: tuple of 4 (parent (B, C_l), child (B, C_l)) maps (level l + 1 -> l).
    """

    levels: tuple
    nbr5: jax.Array
    nbr3: tuple
    children: tuple
    up: tuple


def default_capacities(num_voxels: int) -> tuple[int, ...]:
    """(C0, ceil(C0/2), ceil(C0/4), ceil(C0/8), ceil(C0/16)): level l keeps at
    most C0 / 2**l voxels. Surface clouds lose ~4x per level once points are
    denser than voxels, so this rarely overflows for scene clouds; volumetric
    random clouds can overflow (then pass larger capacities)."""
    return tuple(max(1, -(-int(num_voxels) // (1 << l))) for l in range(NUM_LEVELS))


def build_geometry(points: jax.Array, point_mask: jax.Array | None, voxel_size: float,
                   capacities: Sequence[int]) -> Geometry:
    """Voxelize (B, N, 3) points (metres) at ``voxel_size`` and build every
    map MinkUNet14D needs, with static ``capacities`` (5 ints)."""
    v0 = _voxel.voxelize(points, voxel_size, capacities[0], mask=point_mask)
    levels = [v0]
    children, up, nbr3 = [], [], []
    for l in range(1, NUM_LEVELS):
        fine = levels[-1]
        coarse, ch = jax.vmap(lambda c, v, cap=capacities[l]: _voxel.downsample(c, v, 2, cap))(fine.coords, fine.valid)
        par, chd = jax.vmap(lambda fc, fv, cc, cv: _voxel.upsample_map(fc, fv, cc, cv, 2))(
            fine.coords, fine.valid, coarse.coords, coarse.valid)
        levels.append(coarse)
        children.append(ch)
        up.append((par, chd))
    for v in levels:
        nbr3.append(jax.vmap(lambda c, m: _voxel.kernel_map(c, m, 3))(v.coords, v.valid))
    nbr5 = jax.vmap(lambda c, m: _voxel.kernel_map(c, m, 5))(v0.coords, v0.valid)
    return Geometry(tuple(levels), nbr5, tuple(nbr3), tuple(children), tuple(up))


# ----------------------------------------------------------------------------
# network


class MinkUNet14D(nnx.Module):
    """GSNet / EconomicGrasp backbone: per-point features from a point cloud.

    Args (constructor):
      in_channels: input feature channels (3 as the references: ones).
      out_channels: output feature channels (512).
      voxel_size: voxel edge in metres (0.005).
      capacities: static voxel capacities: None (level 0 holds N, the number
        of input points; coarser levels ``default_capacities``), an int C0
        (then ``default_capacities(C0)``), or 5 ints (levels 0..4).
      planes, init_dim: the reference's PLANES / INIT_DIM.
      rngs: nnx.Rngs with a ``params`` stream.
    """

    def __init__(self, in_channels: int = 3, out_channels: int = 512, *, voxel_size: float = 0.005,
                 capacities: int | Sequence[int] | None = None,
                 planes: Sequence[int] = (32, 64, 128, 256, 192, 192, 192, 192), init_dim: int = 32,
                 rngs: nnx.Rngs):
        planes = tuple(int(p) for p in planes)
        if len(planes) != 8:
            raise ValueError(f"MinkUNet14D: expected 8 planes, got {planes}")
        if not (isinstance(voxel_size, (int, float)) and voxel_size > 0 and math.isfinite(voxel_size)):
            raise ValueError(f"MinkUNet14D: voxel_size must be a finite float > 0 (metres), got {voxel_size!r}")
        if capacities is not None and not isinstance(capacities, (int, np.integer)):
            capacities = tuple(capacities)
            if len(capacities) != NUM_LEVELS or not all(isinstance(c, (int, np.integer)) and c >= 1 for c in capacities):
                raise ValueError(f"MinkUNet14D: capacities must be None, an int or {NUM_LEVELS} ints >= 1, got {capacities}")
            capacities = tuple(int(c) for c in capacities)
        elif capacities is not None:
            if isinstance(capacities, bool) or capacities < 1:
                raise ValueError(f"MinkUNet14D: capacities must be >= 1, got {capacities}")
            capacities = int(capacities)
        self.in_channels, self.out_channels = in_channels, out_channels
        self.voxel_size, self.capacities, self.planes, self.init_dim = float(voxel_size), capacities, planes, init_dim
        p = planes
        d = init_dim
        self.conv0p1s1 = SparseConv(in_channels, d, 125, rngs=rngs)
        self.bn0 = MaskedBatchNorm(d)
        self.conv1p1s2 = SparseConv(d, d, 8, rngs=rngs)
        self.bn1 = MaskedBatchNorm(d)
        self.block1 = BasicBlock(d, p[0], rngs=rngs)
        self.conv2p2s2 = SparseConv(p[0], p[0], 8, rngs=rngs)
        self.bn2 = MaskedBatchNorm(p[0])
        self.block2 = BasicBlock(p[0], p[1], rngs=rngs)
        self.conv3p4s2 = SparseConv(p[1], p[1], 8, rngs=rngs)
        self.bn3 = MaskedBatchNorm(p[1])
        self.block3 = BasicBlock(p[1], p[2], rngs=rngs)
        self.conv4p8s2 = SparseConv(p[2], p[2], 8, rngs=rngs)
        self.bn4 = MaskedBatchNorm(p[2])
        self.block4 = BasicBlock(p[2], p[3], rngs=rngs)
        self.convtr4p16s2 = SparseConvTranspose(p[3], p[4], rngs=rngs)
        self.bntr4 = MaskedBatchNorm(p[4])
        self.block5 = BasicBlock(p[4] + p[2], p[4], rngs=rngs)
        self.convtr5p8s2 = SparseConvTranspose(p[4], p[5], rngs=rngs)
        self.bntr5 = MaskedBatchNorm(p[5])
        self.block6 = BasicBlock(p[5] + p[1], p[5], rngs=rngs)
        self.convtr6p4s2 = SparseConvTranspose(p[5], p[6], rngs=rngs)
        self.bntr6 = MaskedBatchNorm(p[6])
        self.block7 = BasicBlock(p[6] + p[0], p[6], rngs=rngs)
        self.convtr7p2s2 = SparseConvTranspose(p[6], p[7], rngs=rngs)
        self.bntr7 = MaskedBatchNorm(p[7])
        self.block8 = BasicBlock(p[7] + d, p[7], rngs=rngs)
        self.final = SparseConv(p[7], out_channels, 1, use_bias=True, rngs=rngs)

    def level_capacities(self, num_points: int) -> tuple[int, ...]:
        """The static capacities used for clouds of ``num_points`` points."""
        c = self.capacities
        if c is None:
            return default_capacities(max(1, num_points))
        if isinstance(c, int):
            return default_capacities(c)
        return c

    def __call__(self, points: jax.Array, point_mask: jax.Array | None = None, features: jax.Array | None = None,
                 *, return_aux: bool = False):
        """Per-point features.

        Args:
          points: (B, N, 3) float, camera frame (any frame: the conv is
            translation-equivariant up to the voxel grid), metres.
          point_mask: (B, N) bool or None (all valid). Masked and non-finite
            points get no voxel.
          features: (B, N, in_channels) float or None (ones, as GSNet /
            EconomicGrasp). Averaged over the points of each voxel.
          return_aux: static; also return a dict of int32 diagnostics:
            ``counts`` (B, 5) voxels per level, ``overflow`` (B, 5) voxels
            dropped by capacity per level, ``out_of_range`` (B,) points outside
            the key span.

        Returns:
          (B, N, out_channels) float32 per-point features (0 for masked
          points and points whose voxel was dropped); with return_aux, a
          (features, aux) pair.

        Raises:
          ValueError / TypeError: shapes / dtypes (static checks).
        """
        points, point_mask, features = check_backbone_inputs(points, point_mask, features, self.in_channels,
                                                             "MinkUNet14D")
        b, n, _ = points.shape
        caps = self.level_capacities(n)
        geo = build_geometry(points, point_mask, self.voxel_size, caps)
        v = geo.levels
        valid = [lv.valid for lv in v]
        p2v = v[0].point_to_voxel  # (B, N), sentinel C0

        # mean input feature per voxel
        def pool(f, idx, num):
            s = jnp.zeros((caps[0], f.shape[-1]), jnp.float32).at[idx].add(f.astype(jnp.float32), mode="drop")
            return s / jnp.maximum(num, 1)[:, None].astype(jnp.float32)

        x = jax.vmap(pool)(jnp.where(point_mask[..., None], features, 0.0), p2v, v[0].num_points)

        relu = jax.nn.relu
        out_p1 = relu(self.bn0(self.conv0p1s1(x, geo.nbr5), valid[0]))
        out = relu(self.bn1(self.conv1p1s2(out_p1, geo.children[0]), valid[1]))
        out_b1p2 = self.block1(out, geo.nbr3[1], valid[1])
        out = relu(self.bn2(self.conv2p2s2(out_b1p2, geo.children[1]), valid[2]))
        out_b2p4 = self.block2(out, geo.nbr3[2], valid[2])
        out = relu(self.bn3(self.conv3p4s2(out_b2p4, geo.children[2]), valid[3]))
        out_b3p8 = self.block3(out, geo.nbr3[3], valid[3])
        out = relu(self.bn4(self.conv4p8s2(out_b3p8, geo.children[3]), valid[4]))
        out = self.block4(out, geo.nbr3[4], valid[4])

        out = relu(self.bntr4(self.convtr4p16s2(out, *geo.up[3]), valid[3]))
        out = self.block5(jnp.concatenate([out, out_b3p8], -1), geo.nbr3[3], valid[3])
        out = relu(self.bntr5(self.convtr5p8s2(out, *geo.up[2]), valid[2]))
        out = self.block6(jnp.concatenate([out, out_b2p4], -1), geo.nbr3[2], valid[2])
        out = relu(self.bntr6(self.convtr6p4s2(out, *geo.up[1]), valid[1]))
        out = self.block7(jnp.concatenate([out, out_b1p2], -1), geo.nbr3[1], valid[1])
        out = relu(self.bntr7(self.convtr7p2s2(out, *geo.up[0]), valid[0]))
        out = self.block8(jnp.concatenate([out, out_p1], -1), geo.nbr3[0], valid[0])
        out = self.final(out, None, valid[0])  # (B, C0, out_channels)

        # back to points (sentinel slot -> zero row)
        pad = jnp.concatenate([out, jnp.zeros((b, 1, out.shape[-1]), out.dtype)], axis=1)
        feats = jnp.take_along_axis(pad, jnp.minimum(p2v, caps[0])[..., None], axis=1)
        if not return_aux:
            return feats
        aux = {
            "counts": jnp.stack([lv.count for lv in v], axis=-1),
            "overflow": jnp.stack([lv.overflow for lv in v], axis=-1),
            "out_of_range": v[0].out_of_range + sum(lv.out_of_range for lv in v[1:]),
        }
        return feats, aux
