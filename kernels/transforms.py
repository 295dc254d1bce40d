"""Rigid transforms of point sets."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def transform_points(points: jax.typing.ArrayLike, pose: jax.typing.ArrayLike) -> jax.Array:
    """Apply a rigid (or any affine) 4x4 transform to points.

    Args:
      points: (..., N, 3) points in frame A.
      pose: (..., 4, 4) transform from frame A to frame B (broadcast over the
        leading dims of ``points``); only the top 3x4 block is used.

    Returns:
      (..., N, 3) the points in frame B: ``p_B = R p_A + t``.
    """
    points = jnp.asarray(points)
    pose = jnp.asarray(pose)
    if points.shape[-1:] != (3,) or pose.shape[-2:] != (4, 4):
        raise ValueError(
            f"transform_points: expected points (..., N, 3) and pose (..., 4, 4), "
            f"got {points.shape} and {pose.shape}"
        )
    rot = pose[..., None, :3, :3]
    t = pose[..., None, :3, 3]
    return jnp.sum(rot * points[..., None, :], axis=-1) + t


def invert_pose(pose: jax.typing.ArrayLike) -> jax.Array:
    """Inverse of rigid 4x4 transforms: ``[R^T, -R^T t; 0, 1]``.

    Args:
      pose: (..., 4, 4) rigid transforms (R orthonormal).

    Returns:
      (..., 4, 4) inverses.
    """
    pose = jnp.asarray(pose)
    if pose.shape[-2:] != (4, 4):
        raise ValueError(f"invert_pose: expected pose (..., 4, 4), got {pose.shape}")
    rt = jnp.swapaxes(pose[..., :3, :3], -1, -2)
    t = -jnp.sum(rt * pose[..., None, :3, 3], axis=-1)
    top = jnp.concatenate([rt, t[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], pose.dtype), pose.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)
