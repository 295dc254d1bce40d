"""jaxgrasp.grasp against plain numpy references of the GraspNet protocol."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import grasp as G

ROT_TOL = 2e-6  # float32 rotations vs the float64 reference, per entry
ORTHO_TOL = 2e-6


# ---------------------------------------------------------------- references


def ref_views_f64(n, phi=(np.sqrt(5) - 1) / 2):
    """The protocol's Fibonacci lattice in float64."""
    i = np.arange(n, dtype=np.float64)
    z = (2 * i + 1) / n - 1
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(2 * i * np.pi * phi), r * np.sin(2 * i * np.pi * phi), z], axis=1)


def ref_rotation(approach, angle):
    """graspnetAPI's batch_viewpoint_params_to_matrix, float64, loop-free numpy."""
    a = np.asarray(approach, np.float64).reshape(-1, 3)
    t = np.broadcast_to(np.asarray(angle, np.float64), a.shape[:1])
    y = np.stack([-a[:, 1], a[:, 0], np.zeros(len(a))], axis=-1)
    y[np.linalg.norm(y, axis=-1) == 0] = [0, 1, 0]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    y = y / np.linalg.norm(y, axis=-1, keepdims=True)
    z = np.cross(x, y)
    c, s = np.cos(t), np.sin(t)
    o, zz = np.ones_like(t), np.zeros_like(t)
    r1 = np.stack([o, zz, zz, zz, c, -s, zz, s, c], axis=-1).reshape(-1, 3, 3)
    r2 = np.stack([x, y, z], axis=-1)
    return r2 @ r1


def random_approaches(rng, n):
    """Gaussian directions of random length, with exact and near vertical ones."""
    a = rng.normal(size=(n, 3)) * rng.uniform(0.1, 10.0, size=(n, 1))
    k = n // 10
    a[:k] = [0.0, 0.0, 1.0]
    a[k : 2 * k] = [0.0, 0.0, -1.0]
    a[:2 * k] *= rng.uniform(0.01, 100.0, size=(2 * k, 1))
    a[2 * k : 3 * k, :2] = rng.normal(size=(k, 2)) * 1e-7  # nearly vertical
    a[2 * k : 3 * k, 2] = rng.choice([-1.0, 1.0], size=k)
    return a


# ---------------------------------------------------------------- constants


def test_gripper_constants_are_the_protocol():
    g = G.GRIPPER
    assert (g.height, g.finger_width, g.palm_offset, g.palm_thickness, g.max_width) == (
        0.02, 0.01, 0.02, 0.01, 0.1)
    assert G.GRASP_DEPTHS == (0.01, 0.02, 0.03, 0.04)
    np.testing.assert_allclose(G.grasp_angles(), np.arange(12) * np.pi / 12, rtol=0, atol=1e-7)


# ---------------------------------------------------------------- views


def test_views_equal_the_protocol_formula():
    v = G.generate_views(300)
    assert v.shape == (300, 3) and v.dtype == np.float32
    ref = ref_views_f64(300)
    # z is exact up to float32 rounding; x, y carry the reference's float32
    # angle rounding (argument up to 2*299*pi*0.618 = 1161 rad, ulp 1.2e-4).
    np.testing.assert_allclose(v[:, 2], ref[:, 2], rtol=0, atol=1e-7)
    np.testing.assert_allclose(v[:, :2], ref[:, :2], rtol=0, atol=2e-4)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=3e-7)
    assert np.all(np.diff(v[:, 2]) > 0)  # z ascends from south to north pole


def test_views_other_counts_and_bad_count():
    v = G.generate_views(64)
    np.testing.assert_allclose(v, ref_views_f64(64), atol=1e-4)
    for bad in (0, -3, 2.5):
        with pytest.raises(ValueError, match="num_views"):
            G.generate_views(bad)


# ---------------------------------------------------------------- rotations


def test_rotations_match_reference_and_are_proper_10000():
    rng = np.random.default_rng(0)
    a = random_approaches(rng, 10_000)
    t = rng.uniform(-2 * np.pi, 2 * np.pi, size=10_000)
    r = np.asarray(G.approach_to_rotation(a.astype(np.float32), t.astype(np.float32)))
    assert r.shape == (10_000, 3, 3) and np.all(np.isfinite(r))
    np.testing.assert_allclose(r, ref_rotation(a.astype(np.float32), t.astype(np.float32)), rtol=0, atol=ROT_TOL)
    r64 = r.astype(np.float64)
    eye_err = np.abs(np.swapaxes(r64, 1, 2) @ r64 - np.eye(3)).max()
    assert eye_err < ORTHO_TOL
    np.testing.assert_allclose(np.linalg.det(r64), 1.0, atol=ORTHO_TOL)
    # Column 0 is the normalised approach.
    np.testing.assert_allclose(r[:, :, 0], a / np.linalg.norm(a, axis=1, keepdims=True), atol=ROT_TOL)


def test_vertical_approach_uses_y0_unit_y():
    r = np.asarray(G.approach_to_rotation(np.array([[0, 0, 2.0], [0, 0, -0.5]], np.float32), np.zeros(2, np.float32)))
    np.testing.assert_array_equal(r[0], [[0, 0, -1], [0, 1, 0], [1, 0, 0]])
    np.testing.assert_array_equal(r[1], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]])


def test_grid_rotations_match_reference():
    r = np.asarray(G.view_angle_rotations())
    assert r.shape == (300, 12, 3, 3)
    v = G.generate_views(300)
    ref = ref_rotation(np.repeat(-v, 12, axis=0), np.tile(G.grasp_angles(), 300)).reshape(300, 12, 3, 3)
    np.testing.assert_allclose(r, ref, atol=ROT_TOL)


def test_rotation_jit_vmap_broadcast_and_inverse():
    rng = np.random.default_rng(1)
    a = random_approaches(rng, 200).astype(np.float32)
    t = rng.uniform(-np.pi, np.pi, 200).astype(np.float32)
    eager = np.asarray(G.approach_to_rotation(a, t))
    np.testing.assert_allclose(np.asarray(jax.jit(G.approach_to_rotation)(a, t)), eager, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.vmap(G.approach_to_rotation)(a, t)), eager, atol=1e-6)
    # one approach against many angles broadcasts
    many = np.asarray(G.approach_to_rotation(a[:1], t))
    np.testing.assert_allclose(many, ref_rotation(np.repeat(a[:1], 200, 0), t), atol=ROT_TOL)
    # inverse recovers approach and angle (mod 2 pi)
    app, ang = G.rotation_to_approach_angle(eager)
    np.testing.assert_allclose(np.asarray(app), a / np.linalg.norm(a, axis=1, keepdims=True), atol=ROT_TOL)
    d = np.angle(np.exp(1j * (np.asarray(ang, np.float64) - t)))
    assert np.abs(d).max() < 1e-5


def test_rotation_gradients_finite_including_vertical():
    def f(a, t):
        return jnp.sum(G.approach_to_rotation(a, t) * jnp.arange(9.0).reshape(3, 3))

    for a in ([0.3, -0.2, 0.9], [0.0, 0.0, 1.0]):
        ga, gt = jax.grad(f, argnums=(0, 1))(jnp.array(a), 0.4)
        assert np.all(np.isfinite(np.asarray(ga))) and np.isfinite(float(gt))
    # gradient w.r.t. angle equals a central finite difference
    a = jnp.array([0.3, -0.2, 0.9])
    eps = 1e-3
    fd = (f(a, 0.4 + eps) - f(a, 0.4 - eps)) / (2 * eps)
    np.testing.assert_allclose(float(jax.grad(f, argnums=1)(a, 0.4)), float(fd), rtol=1e-2)


def test_rotation_bad_input():
    with pytest.raises(ValueError, match="non-zero"):
        G.approach_to_rotation(np.array([[1.0, 0, 0], [0, 0, 0]]), 0.0)
    with pytest.raises(ValueError, match="finite"):
        G.approach_to_rotation(np.array([[np.nan, 0, 1.0]]), 0.0)
    with pytest.raises(ValueError, match="finite"):
        G.approach_to_rotation(np.array([[0, 0, 1.0]]), np.inf)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        G.approach_to_rotation(np.ones((4, 2)), 0.0)
    # Under jit a zero approach cannot raise: it comes out NaN, never a rotation.
    r = jax.jit(G.approach_to_rotation)(jnp.zeros((1, 3)), jnp.zeros(1))
    assert np.all(np.isnan(np.asarray(r)[0, :, 0]))


# ---------------------------------------------------------------- the record


def random_records(rng, n, dtype):
    a = rng.normal(size=(n, 17)).astype(dtype)
    r = np.asarray(G.approach_to_rotation(rng.normal(size=(n, 3)), rng.uniform(0, np.pi, n)), np.float64)
    a[:, 4:13] = r.reshape(n, 9)
    a[:, 16] = rng.integers(-1, 88, n)
    return a


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_17_value_round_trip_is_exact(dtype):
    rng = np.random.default_rng(2)
    a = random_records(rng, 257, dtype)
    g = G.Grasps.from_array(a)
    assert g.object_id.dtype == np.int32 and g.valid.all() and g.capacity == 257
    np.testing.assert_array_equal(g.rotation[5], a[5, 4:13].reshape(3, 3))
    np.testing.assert_array_equal(g.translation, a[:, 13:16])
    back = g.to_array()
    assert back.dtype == a.dtype
    np.testing.assert_array_equal(back, a)
    np.testing.assert_array_equal(g.to_numpy(), a)


def test_round_trip_exact_in_jax_and_under_jit():
    rng = np.random.default_rng(3)
    a = random_records(rng, 64, np.float32)
    back = jax.jit(lambda x: G.Grasps.from_array(x).to_array())(jnp.asarray(a))
    np.testing.assert_array_equal(np.asarray(back), a)
    # a batch of frames through vmap
    b = np.stack([a, a[::-1]])
    back = jax.vmap(lambda x: G.Grasps.from_array(x).to_array())(jnp.asarray(b))
    np.testing.assert_array_equal(np.asarray(back), b)


@pytest.mark.parametrize("as_jax", [False, True])
def test_capacity_padding_and_to_numpy(as_jax):
    rng = np.random.default_rng(4)
    a = random_records(rng, 5, np.float32)
    g = G.Grasps.from_array(jnp.asarray(a) if as_jax else a, capacity=8)
    assert g.capacity == 8 and int(g.num_valid()) == 5
    np.testing.assert_array_equal(np.asarray(g.valid), [1, 1, 1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(np.asarray(g.rotation)[6], np.eye(3))
    np.testing.assert_array_equal(np.asarray(g.object_id)[6], -1)
    np.testing.assert_array_equal(g.to_numpy(), a)
    with pytest.raises(ValueError, match="more than capacity 4"):
        G.Grasps.from_array(a, capacity=4)


def test_record_bad_input():
    with pytest.raises(ValueError, match=r"\(\.\.\., 17\)"):
        G.Grasps.from_array(np.zeros((3, 16)))
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 17\)"):
        G.Grasps.from_array(np.zeros(17))
    with pytest.raises(TypeError, match="floating"):
        G.Grasps.from_array(np.zeros((3, 17), np.int64))
    a = np.zeros((3, 17), np.float32)
    a[1, 16] = 2.5
    with pytest.raises(ValueError, match="object_id"):
        G.Grasps.from_array(a)
    with pytest.raises(ValueError, match="index the batch"):
        G.Grasps.from_array(np.zeros((2, 3, 17), np.float32)).to_numpy()


def test_pose_round_trip():
    rng = np.random.default_rng(5)
    a = random_records(rng, 40, np.float64)
    g = G.Grasps.from_array(a)
    poses = g.poses()
    assert poses.shape == (40, 4, 4)
    np.testing.assert_array_equal(poses[:, :3, :3], g.rotation)
    np.testing.assert_array_equal(poses[:, :3, 3], g.translation)
    np.testing.assert_array_equal(poses[:, 3], np.broadcast_to([0, 0, 0, 1.0], (40, 4)))
    h = G.Grasps.from_poses(poses, score=g.score, width=g.width, depth=g.depth, height=g.height, object_id=g.object_id)
    np.testing.assert_array_equal(h.to_array(), a)
    # jax poses, scalar broadcasting
    h = G.Grasps.from_poses(jnp.asarray(poses, jnp.float32), score=1.0, width=0.05, depth=0.02)
    assert h.object_id.shape == (40,) and int(h.object_id[0]) == -1 and float(h.height[3]) == pytest.approx(0.02)


def test_from_poses_rejects_non_rigid():
    p = np.tile(np.eye(4), (3, 1, 1))
    p[1, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="pose \\(1,\\)"):
        G.Grasps.from_poses(p, score=1.0, width=0.05, depth=0.02)
    p = np.tile(np.eye(4), (2, 1, 1))
    p[0, 0, 0] = -1  # reflection
    with pytest.raises(ValueError, match="det R = -1"):
        G.Grasps.from_poses(p, score=1.0, width=0.05, depth=0.02)


def test_grasps_is_a_pytree():
    rng = np.random.default_rng(6)
    g = G.Grasps.from_array(jnp.asarray(random_records(rng, 10, np.float32)))
    leaves = jax.tree_util.tree_leaves(g)
    assert len(leaves) == 8
    doubled = jax.jit(lambda x: jax.tree_util.tree_map(lambda v: v, x))(g)
    np.testing.assert_array_equal(np.asarray(doubled.to_array()), np.asarray(g.to_array()))


# ---------------------------------------------------------------- dumps


def test_dump_layout_and_round_trip(tmp_path):
    rng = np.random.default_rng(7)
    p = G.dump_path(tmp_path, 3, "kinect", 12)
    assert p == tmp_path / "scene_0003" / "kinect" / "0012.npy"
    for dtype in (np.float32, np.float64):
        a = random_records(rng, 30, dtype)
        G.save_dump(tmp_path, 3, "kinect", 12, a)
        b = G.load_dump(tmp_path, 3, "kinect", 12)
        assert b.dtype == dtype
        np.testing.assert_array_equal(b, a)
    # Grasps input writes only its valid rows
    g = G.Grasps.from_array(a, capacity=40)
    G.save_dump(tmp_path, 100, "realsense", 255, g)
    np.testing.assert_array_equal(G.load_dump(tmp_path, 100, "realsense", 255), a)
    # a frame with no grasps is a (0, 17) array, not an error
    G.save_dump(tmp_path, 0, "realsense", 0, np.zeros((0, 17), np.float32))
    assert G.load_dump(tmp_path, 0, "realsense", 0).shape == (0, 17)
    leftovers = [f for _, _, fs in os.walk(tmp_path) for f in fs if f.endswith(".tmp")]
    assert leftovers == []


def test_dump_bad_input(tmp_path):
    with pytest.raises(ValueError, match="camera"):
        G.dump_path(tmp_path, 0, "zed", 0)
    with pytest.raises(ValueError, match="scene_id"):
        G.dump_path(tmp_path, 10000, "kinect", 0)
    with pytest.raises(ValueError, match="frame_id"):
        G.dump_path(tmp_path, 0, "kinect", -1)
    with pytest.raises(ValueError, match=r"\(N, 17\)"):
        G.save_dump(tmp_path, 0, "kinect", 0, np.zeros((4, 16)))
    bad = np.zeros((4, 17))
    bad[2, 5] = np.nan
    with pytest.raises(ValueError, match="row 2"):
        G.save_dump(tmp_path, 0, "kinect", 0, bad)
    assert not G.dump_path(tmp_path, 0, "kinect", 0).exists()  # nothing half-written
    with pytest.raises(FileNotFoundError, match="scene 0, kinect, frame 1"):
        G.load_dump(tmp_path, 0, "kinect", 1)
    p = G.dump_path(tmp_path, 0, "kinect", 2)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(b"not an npy file at all")
    with pytest.raises(ValueError, match="not a readable .npy"):
        G.load_dump(tmp_path, 0, "kinect", 2)
    np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="not a readable .npy"):
        G.load_dump(tmp_path, 0, "kinect", 2)
    np.save(p, np.zeros((3, 7)))
    with pytest.raises(ValueError, match=r"got shape \(3, 7\)"):
        G.load_dump(tmp_path, 0, "kinect", 2)
