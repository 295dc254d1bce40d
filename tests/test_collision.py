"""jaxgrasp.kernels.collision against a plain numpy copy of graspnetAPI's
collision_detection box inequalities."""

import inspect

import jax
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from jaxgrasp.grasp import GRIPPER
from jaxgrasp.kernels import collision as C

_EPS = 1e-6  # metres: float32 vs float64 can move a point across a box face by far less


# ---------------------------------------------------------------- reference


def ref_collision(points, t, r, w, d, point_mask=None, grasp_valid=None, eps=0.0, height=0.02,
                  finger_width=0.01, palm_offset=0.02, palm_thickness=0.01, empty_thresh=10,
                  approach_dist=0.0, finger_length=None, max_collision_points=0):
    """graspnetAPI collision_detection's masks in float64, one grasp a loop step.

    ``eps > 0`` grows every box by eps (``eps < 0`` shrinks it): the true
    float32 count of a region lies between the two.
    Returns (collision, empty, inner, finger, palm)."""
    p = np.asarray(points, np.float64)
    g = len(t)
    pm = np.ones(len(p), bool) if point_mask is None else np.asarray(point_mask)
    gv = np.ones(g, bool) if grasp_valid is None else np.asarray(grasp_valid)
    h = np.broadcast_to(np.asarray(height, np.float64), (g,))
    mcp = np.broadcast_to(np.asarray(max_collision_points), (g,))
    out = np.zeros((5, g), np.int64)
    for i in range(g):
        if not gv[i]:
            continue
        target = (p - np.asarray(t[i], np.float64)) @ np.asarray(r[i], np.float64)
        x, y, z = target[:, 0], target[:, 1], target[:, 2]
        hw, dd, fw = float(w[i]) / 2, float(d[i]), finger_width
        x0 = dd - finger_length if finger_length is not None else -palm_offset
        e = eps
        mask1 = (z > -h[i] / 2 - e) & (z < h[i] / 2 + e)
        mask2 = (x > x0 - e) & (x < dd + e)
        mask3 = y > -(hw + fw) - e
        mask4 = y < -hw + e
        mask5 = y < (hw + fw) + e
        mask6 = y > hw - e
        mask7 = (x > x0 - palm_thickness - approach_dist - e) & (x < x0 + e)
        in4 = y < -hw - e  # inner's complement of mask4 / mask6, grown by eps
        in6 = y > hw + e
        left = mask1 & mask2 & mask3 & mask4 & pm
        right = mask1 & mask2 & mask5 & mask6 & pm
        palm = mask1 & mask3 & mask5 & mask7 & pm
        inner = mask1 & mask2 & ~in4 & ~in6 & pm
        fingers = int((left | right).sum())
        out[2, i], out[3, i], out[4, i] = inner.sum(), fingers, palm.sum()
        out[0, i] = fingers + palm.sum() > mcp[i]
        out[1, i] = inner.sum() < empty_thresh
    return out


def as_array(res):
    return np.stack([np.asarray(a).astype(np.int64) for a in res])


def check_against_ref(points, t, r, w, d, **kw):
    """Exact where the grasp is unambiguous (no point within _EPS of a face);
    bracketed everywhere. Returns the ambiguous-grasp mask."""
    out = as_array(C.gripper_collision(points, t, r, w, d, **kw))
    exact = ref_collision(points, t, r, w, d, **kw)
    lo = ref_collision(points, t, r, w, d, eps=-_EPS, **kw)
    hi = ref_collision(points, t, r, w, d, eps=_EPS, **kw)
    amb = (lo[2:] != hi[2:]).any(0)
    np.testing.assert_array_equal(out[:, ~amb], exact[:, ~amb])
    assert np.all(out[2:] >= lo[2:]) and np.all(out[2:] <= hi[2:])
    return out, exact, amb


# ---------------------------------------------------------------- data


def random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
         2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
         2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1
    ).reshape(n, 3, 3)


def scene(rng, g, p_near, p_far=0):
    """Grasps in a 0.6 m cube around (0, 0, 0.6) and about p_near points
    placed in their own gripper frames (half the grasps get points only
    between their fingers, half anywhere around the gripper, so collisions,
    empties and clean grasps all occur) plus p_far background points; float32."""
    t = rng.uniform(-0.3, 0.3, (g, 3)) + [0, 0, 0.6]
    r = random_rotations(rng, g)
    w = rng.uniform(0.0, 0.1, g)
    d = rng.choice([0.01, 0.02, 0.03, 0.04], g)
    owner = rng.integers(0, g, p_near)
    inside = rng.uniform(size=g) < 0.5
    u = rng.uniform(size=(p_near, 3))
    box_lo, box_hi = np.array([-0.045, -0.07, -0.015]), np.array([0.05, 0.07, 0.015])
    local = box_lo + u * (box_hi - box_lo)
    o = owner[inside[owner]]
    hw = w[o] / 2
    local[inside[owner]] = np.stack([-0.0199 + u[inside[owner], 0] * (d[o] + 0.0198),
                                     (2 * u[inside[owner], 1] - 1) * 0.999 * hw,
                                     (2 * u[inside[owner], 2] - 1) * 0.0099], 1)
    near = np.einsum("pij,pj->pi", r[owner], local) + t[owner]
    far = rng.uniform(-0.3, 0.3, (p_far, 3)) + [0, 0, 0.6]
    pts = np.concatenate([near, far])
    f = np.float32
    return pts.astype(f), t.astype(f), r.astype(f), w.astype(f), d.astype(f)


# ---------------------------------------------------------------- vs reference


@pytest.mark.parametrize("g,p_near,p_far,seed", [(1, 50, 0, 0), (40, 3000, 1000, 1), (257, 6000, 2000, 2)])
def test_matches_numpy_reference(g, p_near, p_far, seed):
    rng = np.random.default_rng(seed)
    pts, t, r, w, d = scene(rng, g, p_near, p_far)
    out, exact, amb = check_against_ref(pts, t, r, w, d)
    assert amb.mean() < 0.1
    if g > 1:  # the scenes exercise every outcome
        assert exact[0].any() and (~exact[0].astype(bool)).any()
        assert exact[1].any() and (~exact[1].astype(bool)).any()
        assert exact[2:].min(1).max() >= 0 and (exact[2:].sum(1) > 0).all()


def test_options_match_reference():
    rng = np.random.default_rng(3)
    pts, t, r, w, d = scene(rng, 60, 4000, 500)
    h = rng.uniform(0.01, 0.04, 60).astype(np.float32)
    mcp = rng.integers(0, 5, 60).astype(np.int32)
    for kw in (
        dict(approach_dist=0.03),
        dict(finger_length=0.06, approach_dist=0.03, max_collision_points=3),
        dict(height=h, finger_width=0.015, palm_offset=0.01, palm_thickness=0.02, empty_thresh=3),
        dict(max_collision_points=mcp),
    ):
        check_against_ref(pts, t, r, w, d, **kw)


def test_grasp_chunk_gives_the_same_result():
    rng = np.random.default_rng(4)
    pts, t, r, w, d = scene(rng, 100, 3000, 1000)
    full = as_array(C.gripper_collision(pts, t, r, w, d))
    for chunk in (1, 7, 64, 100, 500):
        np.testing.assert_array_equal(as_array(C.gripper_collision(pts, t, r, w, d, grasp_chunk=chunk)), full)


# ---------------------------------------------------------------- analytic

W, D = 0.04, 0.03  # width 4 cm (hw 0.02, fingers out to |y| 0.03), depth 3 cm


def one_grasp(points, **kw):
    res = C.gripper_collision(np.asarray(points, np.float32).reshape(-1, 3), np.zeros((1, 3), np.float32),
                              np.eye(3, dtype=np.float32)[None], np.array([W], np.float32),
                              np.array([D], np.float32), **kw)
    return {k: np.asarray(v)[0] for k, v in res._asdict().items()}


@pytest.mark.parametrize("point,region", [
    ((0.01, -0.025, 0.0), "finger"),  # left finger
    ((0.01, 0.025, 0.0), "finger"),  # right finger
    ((-0.019, 0.029, 0.009), "finger"),  # finger corner
    ((-0.025, 0.0, 0.0), "palm"),
    ((-0.029, -0.0299, -0.0099), "palm"),  # palm corner
    ((0.01, 0.0, 0.0), "inner"),
    ((0.029, 0.0199, 0.0), "inner"),
    # just outside each face: nowhere
    ((D + 1e-4, 0.0, 0.0), None),  # beyond the fingertips
    ((D + 1e-4, 0.025, 0.0), None),
    ((-0.03 - 1e-4, 0.0, 0.0), None),  # behind the palm
    ((0.01, 0.0, 0.01 + 1e-4), None),  # above the gripper
    ((0.01, 0.025, -0.01 - 1e-4), None),  # below a finger
    ((0.01, -0.03 - 1e-4, 0.0), None),  # outside the left finger
    ((-0.025, 0.03 + 1e-4, 0.0), None),  # beside the palm
    # exactly on faces (exact in float32 with an identity pose): strictness
    ((0.01, 0.0, 0.01), None),  # |z| < h/2 is strict
    ((-0.02, 0.0, 0.0), None),  # the palm's inner face is in no region
    ((-0.02, 0.025, 0.0), None),
    ((D, 0.0, 0.0), None),  # fingertip plane
    ((0.01, 0.02, 0.0), "inner"),  # |y| <= w/2 is inner, not finger
    ((0.01, -0.02, 0.0), "inner"),
])
def test_single_points(point, region):
    out = one_grasp([point])
    want = {"inner": 0, "finger": 0, "palm": 0}
    if region:
        want[region] = 1
    assert (out["inner_count"], out["finger_count"], out["palm_count"]) == (want["inner"], want["finger"], want["palm"])
    assert out["collision"] == (region in ("finger", "palm"))
    assert out["empty"]  # at most one inner point < 10


def test_every_face_exactly_with_dyadic_geometry():
    # All sizes and coordinates are dyadic, so float32 and float64 agree
    # exactly and points lying ON each face test the strictness of each bound.
    geo = dict(height=0.5, finger_width=0.25, palm_offset=0.25, palm_thickness=0.25, approach_dist=0.125)
    xs, ys, zs = [-0.75, -0.625, -0.5, -0.375, -0.25, 0.0, 0.5, 0.625], [-1, -0.75, -0.625, -0.5, 0, 0.5, 0.75], [
        -0.25, 0.0, 0.25, 0.375]
    local = np.array(np.meshgrid(xs, ys, zs, indexing="ij")).reshape(3, -1).T
    shift = np.array([0.5, -1.0, 2.0])
    for rot in (np.eye(3), np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], float)):  # exact permutation pose
        pts = (local @ rot.T + shift).astype(np.float32)[:, None, :]  # one point per call (vmapped)
        t, r = shift[None].astype(np.float32), rot[None].astype(np.float32)
        w, d = np.array([1.0], np.float32), np.array([0.5], np.float32)
        out = jax.vmap(lambda p: C.gripper_collision(p, t, r, w, d, **geo))(pts)
        got = np.stack([np.asarray(a)[:, 0].astype(np.int64) for a in out], 1)
        want = np.stack([ref_collision(p, t, r, w, d, **geo)[:, 0] for p in pts])
        np.testing.assert_array_equal(got, want)
        assert got[:, 2].sum() > 0 and got[:, 3].sum() > 0 and got[:, 4].sum() > 0


def test_empty_threshold_and_collision_threshold():
    rng = np.random.default_rng(5)
    inner = np.stack([rng.uniform(-0.019, 0.029, 12), rng.uniform(-0.019, 0.019, 12), rng.uniform(-0.009, 0.009, 12)], 1)
    assert one_grasp(inner[:9])["empty"] and not one_grasp(inner[:9])["collision"]
    assert not one_grasp(inner[:10])["empty"]
    assert one_grasp(inner[:10], empty_thresh=11)["empty"]
    hits = np.array([[0.01, -0.025, 0], [0.01, 0.025, 0], [-0.025, 0, 0]])
    assert one_grasp(hits, max_collision_points=2)["collision"]
    assert not one_grasp(hits, max_collision_points=3)["collision"]


def test_approach_dist_and_finger_length():
    behind = [(-0.035, 0.0, 0.0)]  # 5 mm behind the palm
    assert not one_grasp(behind)["collision"]
    out = one_grasp(behind, approach_dist=0.01)
    assert out["collision"] and out["palm_count"] == 1
    # fingers of 6 cm: palm inner face at x = D - 0.06 = -0.03
    out = one_grasp([(-0.025, 0.025, 0.0), (-0.035, 0.0, 0.0), (-0.025, 0.0, 0.0)], finger_length=0.06)
    assert (out["finger_count"], out["palm_count"], out["inner_count"]) == (1, 1, 1)


# ---------------------------------------------------------------- properties


def rigid(rng):
    return random_rotations(rng, 1)[0], rng.normal(scale=0.5, size=3)


def test_rigid_motion_of_cloud_and_grasps():
    rng = np.random.default_rng(6)
    pts, t, r, w, d = scene(rng, 80, 5000, 1000)
    rot, shift = rigid(rng)
    pts2 = (pts.astype(np.float64) @ rot.T + shift).astype(np.float32)
    t2 = (t.astype(np.float64) @ rot.T + shift).astype(np.float32)
    r2 = (rot @ r.astype(np.float64)).astype(np.float32)
    out1, _, amb1 = check_against_ref(pts, t, r, w, d)
    out2, _, amb2 = check_against_ref(pts2, t2, r2, w, d)
    same = ~(amb1 | amb2)
    assert same.mean() > 0.9
    np.testing.assert_array_equal(out1[:, same], out2[:, same])


def test_point_order_does_not_matter():
    rng = np.random.default_rng(7)
    pts, t, r, w, d = scene(rng, 30, 2000, 500)
    a = as_array(C.gripper_collision(pts, t, r, w, d))
    b = as_array(C.gripper_collision(pts[rng.permutation(len(pts))], t, r, w, d))
    np.testing.assert_array_equal(a, b)


def test_masks_honoured():
    rng = np.random.default_rng(8)
    pts, t, r, w, d = scene(rng, 50, 3000, 500)
    pm = rng.uniform(size=len(pts)) < 0.5
    gv = rng.uniform(size=50) < 0.7
    out = as_array(C.gripper_collision(pts, t, r, w, d, pm, gv))
    sub = as_array(C.gripper_collision(pts[pm], t, r, w, d))
    np.testing.assert_array_equal(out[:, gv], sub[:, gv])
    assert not out[:, ~gv].any()
    check_against_ref(pts, t, r, w, d, point_mask=pm, grasp_valid=gv)


def test_non_finite_points_ignored_and_grasps_invalid():
    rng = np.random.default_rng(9)
    pts, t, r, w, d = scene(rng, 20, 1000)
    bad = pts.copy()
    bad[::7, 1] = np.nan
    bad[3::11, 0] = np.inf
    keep = np.isfinite(bad).all(1)
    np.testing.assert_array_equal(as_array(C.gripper_collision(bad, t, r, w, d)),
                                  as_array(C.gripper_collision(pts[keep], t, r, w, d)))
    t[2, 0], r[5, 1, 1], w[7], d[9] = np.nan, np.inf, np.nan, -np.inf
    out = as_array(C.gripper_collision(pts, t, r, w, d))
    assert not out[:, [2, 5, 7, 9]].any()


def test_empty_inputs():
    rng = np.random.default_rng(10)
    _, t, r, w, d = scene(rng, 5, 0)
    res = C.gripper_collision(np.zeros((0, 3), np.float32), t, r, w, d)
    assert np.asarray(res.empty).all() and not np.asarray(res.collision).any()
    assert np.asarray(res.inner_count).dtype == np.int32 and not np.asarray(res.inner_count).any()
    res = C.gripper_collision(np.ones((4, 3), np.float32), t, r, w, d, np.zeros(4, bool))
    assert np.asarray(res.empty).all() and not np.asarray(res.collision).any()
    res = C.gripper_collision(np.ones((4, 3), np.float32), t[:0], r[:0], w[:0], d[:0])
    assert all(np.asarray(a).shape == (0,) for a in res)


def test_jit_equals_eager_vmap_equals_loop_and_no_recompile():
    rng = np.random.default_rng(11)
    frames = [scene(rng, 24, 1500, 500) for _ in range(3)]
    stack = [np.stack([f[i] for f in frames]) for i in range(5)]
    eager = np.stack([as_array(C.gripper_collision(*f)) for f in frames])
    for f, e in zip(frames, eager):
        _, exact, amb = check_against_ref(*f)
        np.testing.assert_array_equal(e[:, ~amb], exact[:, ~amb])
    np.testing.assert_array_equal(as_array(jax.jit(C.gripper_collision)(*frames[0])), eager[0])
    vm = jax.vmap(C.gripper_collision)(*stack)
    np.testing.assert_array_equal(np.stack([np.asarray(a) for a in vm], 1).astype(np.int64), eager)
    traces = []

    def counted(*a):
        traces.append(1)
        return C.gripper_collision(*a)

    cj = jax.jit(counted)
    cj(*frames[1])
    cj(*frames[2])
    assert len(traces) == 1
    if hasattr(C._impl, "_cache_size"):
        C.gripper_collision(*frames[1], empty_thresh=5, finger_width=0.02)
        n0 = C._impl._cache_size()
        C.gripper_collision(*frames[2], empty_thresh=5, finger_width=0.02)  # same static values
        h = np.full(24, 0.03, np.float32)
        C.gripper_collision(*frames[1], height=h)
        n1 = C._impl._cache_size()
        C.gripper_collision(*frames[2], height=h * 0.5)  # traced per-grasp heights
        assert C._impl._cache_size() == n1 == n0 + 1


def test_defaults_are_the_protocol_gripper():
    p = inspect.signature(C.gripper_collision).parameters
    assert p["height"].default == GRIPPER.height
    assert p["finger_width"].default == GRIPPER.finger_width
    assert p["palm_offset"].default == GRIPPER.palm_offset
    assert p["palm_thickness"].default == GRIPPER.palm_thickness
    assert p["empty_thresh"].default == 10
    assert p["approach_dist"].default == 0.0 and p["finger_length"].default is None
    assert p["max_collision_points"].default == 0


def test_duck_typed_wrapper():
    from jaxgrasp.grasp import Grasps

    rng = np.random.default_rng(12)
    pts, t, r, w, d = scene(rng, 16, 800)
    arr = np.zeros((16, 17), np.float32)
    arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4:13], arr[:, 13:16] = w, 0.5, d, r.reshape(16, 9), t
    gr = Grasps.from_array(arr, capacity=20)
    out = as_array(C.collision_of_grasps(pts, gr))
    assert out.shape == (5, 20) and not out[:, 16:].any()
    np.testing.assert_array_equal(out[:, :16], as_array(C.gripper_collision(pts, t, r, w, d)))  # height 0.5 unused


# ---------------------------------------------------------------- hypothesis


@settings(max_examples=50, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), width=st.floats(0.0, 0.1), depth=st.sampled_from([0.01, 0.02, 0.03, 0.04]),
       n=st.integers(0, 64))
def test_property_counts_in_the_gripper_frame(seed, width, depth, n):
    """Points placed in the gripper frame at least 1e-4 m from every face,
    then moved by a random pose with the grasp: counts are the local ones."""
    rng = np.random.default_rng(seed)
    cap = 64
    local = rng.uniform([-0.045, -0.07, -0.015], [0.05, 0.07, 0.015], (cap, 3))
    hw = width / 2
    faces_x = np.array([-0.03, -0.02, depth])
    faces_y = np.array([-hw - 0.01, -hw, hw, hw + 0.01])
    far = (np.abs(local[:, 0:1] - faces_x).min(1) > 1e-4) & (np.abs(local[:, 1:2] - faces_y).min(1) > 1e-4) & (
        np.abs(np.abs(local[:, 2]) - 0.01) > 1e-4)
    mask = far & (np.arange(cap) < n)
    x, y, z = local.T
    zin = np.abs(z) < 0.01
    xin = (x > -0.02) & (x < depth)
    inner = mask & zin & xin & (np.abs(y) <= hw)
    finger = mask & zin & xin & (np.abs(y) > hw) & (np.abs(y) < hw + 0.01)
    palm = mask & zin & (x > -0.03) & (x < -0.02) & (np.abs(y) < hw + 0.01)
    rot, shift = rigid(rng)
    pts = (local @ rot.T + shift).astype(np.float32)
    out = C.gripper_collision(pts, shift[None].astype(np.float32), rot[None].astype(np.float32),
                              np.array([width], np.float32), np.array([depth], np.float32), mask)
    assert (int(out.inner_count[0]), int(out.finger_count[0]), int(out.palm_count[0])) == (
        inner.sum(), finger.sum(), palm.sum())
    assert bool(out.collision[0]) == bool(finger.any() or palm.any())
    assert bool(out.empty[0]) == (inner.sum() < 10)


# ---------------------------------------------------------------- bad input


def test_bad_inputs():
    rng = np.random.default_rng(13)
    pts, t, r, w, d = scene(rng, 4, 10)
    with pytest.raises(ValueError, match=r"points in gripper_collision: expected shape \(P, 3\), got \(10, 2\)"):
        C.gripper_collision(pts[:, :2], t, r, w, d)
    with pytest.raises(ValueError, match=r"rotations in gripper_collision: expected shape \(4, 3, 3\)"):
        C.gripper_collision(pts, t, r[:3], w, d)
    with pytest.raises(ValueError, match=r"widths in gripper_collision: expected shape \(4,\)"):
        C.gripper_collision(pts, t, r, w[:, None], d)
    with pytest.raises(TypeError, match=r"depths in gripper_collision: expected a floating-point array"):
        C.gripper_collision(pts, t, r, w, np.ones(4, np.int32))
    with pytest.raises(TypeError, match=r"point_mask in gripper_collision: expected a bool array"):
        C.gripper_collision(pts, t, r, w, d, np.ones(10, np.float32))
    with pytest.raises(ValueError, match=r"grasp_valid in gripper_collision: expected shape \(4,\)"):
        C.gripper_collision(pts, t, r, w, d, None, np.ones(3, bool))
    with pytest.raises(ValueError, match=r"finger_width in gripper_collision: expected a finite value >= 0"):
        C.gripper_collision(pts, t, r, w, d, finger_width=-0.01)
    with pytest.raises(TypeError, match=r"empty_thresh in gripper_collision: expected an integer"):
        C.gripper_collision(pts, t, r, w, d, empty_thresh=2.5)
    with pytest.raises(ValueError, match=r"height in gripper_collision: expected a scalar or shape \(4,\)"):
        C.gripper_collision(pts, t, r, w, d, height=np.ones(3, np.float32))
    with pytest.raises(TypeError, match=r"max_collision_points in gripper_collision: expected integers"):
        C.gripper_collision(pts, t, r, w, d, max_collision_points=np.ones(4, np.float32))
    with pytest.raises(TypeError, match=r"palm_offset in gripper_collision: expected a Python float \(static\)"):
        jax.jit(lambda po: C.gripper_collision(pts, t, r, w, d, palm_offset=po))(0.02)
    with pytest.raises(ValueError, match=r"grasp_chunk in gripper_collision: expected a positive int"):
        C.gripper_collision(pts, t, r, w, d, grasp_chunk=0)
