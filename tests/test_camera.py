"""jaxgrasp.camera against numpy references, open3d, and round trips."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import camera as C

POINT_TOL = 1e-6  # metres, float32 back-projection vs float64 reference
PIXEL_TOL = 1e-4  # pixels, depth -> points -> pixels


def ref_points(depth_m, k):
    """graspnetAPI's create_point_cloud_from_depth_image, float64."""
    h, w = depth_m.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    z = depth_m.astype(np.float64)
    return np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=-1)


def test_presets_are_the_protocol():
    assert (C.REALSENSE.fx, C.REALSENSE.fy, C.REALSENSE.cx, C.REALSENSE.cy) == (927.17, 927.37, 651.32, 349.62)
    assert (C.KINECT.fx, C.KINECT.fy, C.KINECT.cx, C.KINECT.cy) == (631.55, 631.21, 638.43, 366.50)
    assert C.REALSENSE.shape == C.KINECT.shape == (720, 1280)
    assert C.intrinsics_preset("kinect") is C.KINECT
    np.testing.assert_array_equal(
        C.REALSENSE.matrix(), [[927.17, 0, 651.32], [0, 927.37, 349.62], [0, 0, 1]])
    with pytest.raises(ValueError, match="realsense"):
        C.intrinsics_preset("zed")


def test_from_matrix_round_trip_and_errors():
    k = C.Intrinsics.from_matrix(C.KINECT.matrix(), 1280, 720)
    assert k == C.KINECT
    with pytest.raises(ValueError, match="3x3 camera matrix, got shape \\(2, 3\\)"):
        C.Intrinsics.from_matrix(np.zeros((2, 3)), 1280, 720)
    with pytest.raises(ValueError, match="3x3 camera matrix, got shape \\(9,\\)"):
        C.Intrinsics.from_matrix(np.eye(3).ravel(), 1280, 720)
    m = C.KINECT.matrix()
    m[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        C.Intrinsics.from_matrix(m, 1280, 720)
    m = C.KINECT.matrix()
    m[0, 1] = 0.5
    with pytest.raises(ValueError, match="no skew"):
        C.Intrinsics.from_matrix(m, 1280, 720)
    m = C.KINECT.matrix()
    m[1, 1] = -3
    with pytest.raises(ValueError, match="positive focal"):
        C.Intrinsics.from_matrix(m, 1280, 720)
    with pytest.raises(ValueError, match="width"):
        C.Intrinsics(500.0, 500.0, 320.0, 240.0, 0, 480)


def test_rescale_keeps_points_on_the_same_spot():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.3, 0.3, (100, 2)), rng.uniform(0.3, 1.5, 100)].astype(np.float32)
    full = C.REALSENSE
    half = C.intrinsics_preset("realsense", 640, 360)
    uv_full, _ = C.project_points(pts, full)
    uv_half, _ = C.project_points(pts, half)
    np.testing.assert_allclose(np.asarray(uv_half), (np.asarray(uv_full) + 0.5) * 0.5 - 0.5, atol=1e-3)
    back = half.rescale(1280, 720)
    for f in ("fx", "fy", "cx", "cy"):
        assert getattr(back, f) == pytest.approx(getattr(full, f), abs=1e-9)
    # anisotropic rescale
    odd = full.rescale(320, 720)
    assert odd.fx == pytest.approx(full.fx / 4) and odd.fy == pytest.approx(full.fy)


@pytest.mark.parametrize("cam", ["realsense", "kinect"])
def test_depth_to_points_matches_reference(cam):
    k = C.intrinsics_preset(cam)
    rng = np.random.default_rng(1)
    d = rng.uniform(0.2, 2.0, k.shape).astype(np.float32)
    pts, valid = jax.jit(C.depth_to_points)(d, k)
    assert pts.shape == (720, 1280, 3) and pts.dtype == jnp.float32 and bool(valid.all())
    np.testing.assert_allclose(np.asarray(pts), ref_points(d, k), rtol=0, atol=POINT_TOL * 3)


def test_depth_to_points_matches_open3d():
    import open3d as o3d  # a runtime dependency: an independent back-projection

    k = C.intrinsics_preset("realsense", 320, 180)
    rng = np.random.default_rng(2)
    mm = rng.integers(200, 3000, k.shape).astype(np.uint16)
    mm[rng.random(k.shape) < 0.1] = 0  # holes
    pts, valid = C.depth_to_points(mm, k, depth_scale=C.DEPTH_FACTOR)
    intr = o3d.camera.PinholeCameraIntrinsic(k.width, k.height, k.fx, k.fy, k.cx, k.cy)
    pcd = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(mm), intr, depth_scale=C.DEPTH_FACTOR, depth_trunc=100.0)
    ref = np.asarray(pcd.points)  # valid pixels, row-major
    ours = np.asarray(pts)[np.asarray(valid)]
    assert ours.shape == ref.shape
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-5)


@pytest.mark.parametrize("cam,size", [("realsense", (1280, 720)), ("kinect", (1280, 720)), ("kinect", (640, 360))])
def test_depth_points_pixels_round_trip(cam, size):
    k = C.intrinsics_preset(cam, *size)
    rng = np.random.default_rng(3)
    d = rng.uniform(0.2, 3.0, k.shape).astype(np.float32)
    pts, valid = C.depth_to_points(d, k)
    uv, ok = jax.jit(C.project_points)(pts, k)
    u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
    assert bool(ok.all()) and bool(C.in_image(uv, k).all())
    err = np.abs(np.asarray(uv) - np.stack([u, v], axis=-1)).max()
    assert err < PIXEL_TOL


def test_invalid_depth_is_masked_never_nan():
    k = C.intrinsics_preset("kinect", 8, 4)
    d = np.full(k.shape, 0.5, np.float32)
    d[0, 0], d[0, 1], d[0, 2], d[0, 3], d[1, 0] = 0.0, -1.0, np.nan, np.inf, 5.0
    pts, valid = C.depth_to_points(d, k, max_depth=3.0)
    pts, valid = np.asarray(pts), np.asarray(valid)
    assert np.all(np.isfinite(pts))
    expect = np.ones(k.shape, bool)
    expect[0, :4] = False
    expect[1, 0] = False
    np.testing.assert_array_equal(valid, expect)
    np.testing.assert_array_equal(pts[~expect], 0.0)
    # A batch of frames (vmap and leading dims agree).
    batch = np.stack([d, d * 2])
    pb, vb = C.depth_to_points(batch, k)
    pv, vv = jax.vmap(lambda x: C.depth_to_points(x, k))(batch)
    np.testing.assert_array_equal(np.asarray(pb), np.asarray(pv))
    np.testing.assert_array_equal(np.asarray(vb), np.asarray(vv))


def test_depth_to_points_bad_shapes():
    k = C.intrinsics_preset("kinect", 8, 4)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 8\).*got \(8, 4\)"):
        C.depth_to_points(np.ones((8, 4)), k)
    with pytest.raises(ValueError, match="got \\(32,\\)"):
        C.depth_to_points(np.ones(32), k)
    with pytest.raises(TypeError, match="Intrinsics"):
        C.depth_to_points(np.ones((4, 8)), np.eye(3))
    with pytest.raises(ValueError, match="depth_scale"):
        C.depth_to_points(np.ones((4, 8)), k, depth_scale=0.0)


def test_project_points_masks_behind_and_non_finite():
    k = C.KINECT
    p = np.array([[0.1, 0.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [np.nan, 0, 1.0]], np.float32)
    uv, ok = C.project_points(p, k)
    np.testing.assert_array_equal(np.asarray(ok), [True, False, False, False])
    assert np.all(np.isfinite(np.asarray(uv)))
    np.testing.assert_allclose(np.asarray(uv)[0], [k.fx * 0.1 + k.cx, k.cy], rtol=1e-6)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        C.project_points(np.zeros((5, 2)), k)
    np.testing.assert_array_equal(
        np.asarray(C.in_image(np.array([[-0.5, 0], [-0.51, 0], [1279.49, 719.49], [1279.5, 0]]), k)),
        [True, False, True, False])


def test_depth_png_round_trip_exact(tmp_path):
    rng = np.random.default_rng(4)
    mm = rng.integers(0, 65536, (720, 1280)).astype(np.uint16)
    p = C.write_depth_png(tmp_path / "depth" / "0000.png", mm)
    back = C.read_depth_png(p, expected_shape=(720, 1280))
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, mm)
    # metres -> mm -> metres to the millimetre, holes stay 0
    m = rng.uniform(0.1, 3.0, (30, 40))
    m[0, :4] = [0.0, -1.0, np.nan, np.inf]
    mm = C.metres_to_depth_mm(m)
    np.testing.assert_array_equal(mm[0, :4], 0)
    np.testing.assert_allclose(C.depth_mm_to_metres(mm)[1:], m[1:], atol=5e-4 + 1e-7)


def test_depth_png_bad_input(tmp_path):
    import cv2

    with pytest.raises(TypeError, match="uint16"):
        C.write_depth_png(tmp_path / "a.png", np.ones((4, 4), np.float32))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        C.write_depth_png(tmp_path / "a.png", np.ones((4, 4, 3), np.uint16))
    with pytest.raises(ValueError, match="does not fit"):
        C.metres_to_depth_mm(np.array([70.0]))
    with pytest.raises(FileNotFoundError, match="no depth image"):
        C.read_depth_png(tmp_path / "missing.png")
    (tmp_path / "corrupt.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(ValueError, match="not a readable image"):
        C.read_depth_png(tmp_path / "corrupt.png")
    cv2.imwrite(str(tmp_path / "eight.png"), np.ones((4, 4), np.uint8))
    with pytest.raises(ValueError, match="16-bit single-channel"):
        C.read_depth_png(tmp_path / "eight.png")
    C.write_depth_png(tmp_path / "ok.png", np.ones((4, 4), np.uint16))
    with pytest.raises(ValueError, match="expected shape"):
        C.read_depth_png(tmp_path / "ok.png", expected_shape=(720, 1280))


def test_intrinsics_pytree_batches_cameras():
    ks = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]),
                                C.intrinsics_preset("realsense", 16, 8), C.intrinsics_preset("kinect", 16, 8))
    d = np.full((2, 8, 16), 1.0, np.float32)
    pts, _ = jax.vmap(C.depth_to_points)(d, ks)
    for i, cam in enumerate(["realsense", "kinect"]):
        np.testing.assert_allclose(np.asarray(pts[i]), ref_points(d[i], C.intrinsics_preset(cam, 16, 8)), atol=1e-6)
