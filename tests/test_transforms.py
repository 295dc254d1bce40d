"""jaxgrasp.kernels.transforms against numpy."""

import jax
import numpy as np
import pytest

from jaxgrasp.grasp import approach_to_rotation
from jaxgrasp.kernels import invert_pose, transform_points


def random_poses(rng, n):
    r = np.asarray(approach_to_rotation(rng.normal(size=(n, 3)), rng.uniform(-np.pi, np.pi, n)), np.float64)
    p = np.tile(np.eye(4), (n, 1, 1))
    p[:, :3, :3] = r
    p[:, :3, 3] = rng.normal(size=(n, 3))
    return p


def test_transform_points_matches_numpy_and_batches():
    rng = np.random.default_rng(0)
    poses = random_poses(rng, 5)
    pts = rng.normal(size=(5, 100, 3))
    ref = np.einsum("bij,bnj->bni", poses[:, :3, :3], pts) + poses[:, None, :3, 3]
    out = np.asarray(jax.jit(transform_points)(pts.astype(np.float32), poses.astype(np.float32)))
    np.testing.assert_allclose(out, ref, atol=1e-5)
    # one pose broadcast over a set; vmap equals the batched call
    np.testing.assert_allclose(np.asarray(transform_points(pts[0], poses[0])), ref[0], atol=1e-5)
    np.testing.assert_allclose(np.asarray(jax.vmap(transform_points)(pts, poses)), out, atol=1e-5)


def test_invert_pose_is_the_inverse():
    rng = np.random.default_rng(1)
    poses = random_poses(rng, 50)
    inv = np.asarray(invert_pose(poses.astype(np.float32)))
    np.testing.assert_allclose(inv, np.linalg.inv(poses), atol=1e-5)
    pts = rng.normal(size=(50, 7, 3)).astype(np.float32)
    back = transform_points(transform_points(pts, poses.astype(np.float32)), inv)
    np.testing.assert_allclose(np.asarray(back), pts, atol=1e-5)


def test_transform_bad_shapes():
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 3\)"):
        transform_points(np.zeros((4, 2)), np.eye(4))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        invert_pose(np.eye(3))
