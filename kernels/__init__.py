"""jaxgrasp.kernels: the pure point-cloud and geometry ops.

Installed as ``jaxgrasp.kernels`` from the repository's top-level ``kernels/``
folder. Every function is pure, jit- and vmap-compatible, with static
capacities and masks for variable sizes; shapes and frames are in each
docstring. This package imports only jax and numpy: never models, data or
training code, so other JAX projects can reuse it alone.
"""

from .transforms import invert_pose, transform_points

__all__ = ["invert_pose", "transform_points"]
