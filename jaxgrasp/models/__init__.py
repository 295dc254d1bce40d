"""jaxgrasp.models: networks (Flax NNX) and their pure building blocks.

  sparse    sparse 3-D convolutions over the kernels' voxel maps
            (``sparse_conv``, ``sparse_conv_transpose``, ``masked_moments``)
  minkunet  MinkUNet14D, the GSNet / EconomicGrasp sparse conv backbone
            (``MinkUNet14D``, ``SparseConv``, ``SparseConvTranspose``,
            ``MaskedBatchNorm``, ``BasicBlock``, ``build_geometry``)
  pointnet2 the PointNet++ backbone (graspnet-baseline's, with masks), the
            config alternative to MinkUNet14D (``PointNet2Backbone``)
  economic  EconomicGrasp's heads (objectness / graspness, seeds, views,
            cylinder grouping, grasp head), ``economic_loss``, ``decode``,
            ``postprocess``
"""

from .minkunet import (
    BasicBlock,
    Geometry,
    MaskedBatchNorm,
    MinkUNet14D,
    SparseConv,
    SparseConvTranspose,
    build_geometry,
    default_capacities,
)
from .economic import EconomicHeads, decode, economic_loss, postprocess
from .pointnet2 import PointNet2Backbone
from .sparse import masked_moments, sparse_conv, sparse_conv_transpose

__all__ = [
    "BasicBlock",
    "EconomicHeads",
    "Geometry",
    "MaskedBatchNorm",
    "MinkUNet14D",
    "PointNet2Backbone",
    "SparseConv",
    "SparseConvTranspose",
    "build_geometry",
    "decode",
    "default_capacities",
    "economic_loss",
    "postprocess",
    "masked_moments",
    "sparse_conv",
    "sparse_conv_transpose",
]
