"""jaxgrasp.data.derived: GSNet graspness, EconomicGrasp economic labels and
HGGD 2-D labels, checked on hand-built labels with known answers, against
independent numpy formulas (brute-force nearest neighbours, flattened argmax,
closed-form Euler angles), for invariants, file round trips and errors."""

import numpy as np
import pytest
import trimesh

from jaxgrasp import camera as C
from jaxgrasp.data import derived as D
from jaxgrasp.data import layout as L
from jaxgrasp.data.graspnet import Frame, GraspNetRoot
from jaxgrasp.grasp import approach_to_rotation, generate_views

_F32 = 1e-6


def rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def random_rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def obj_source(rng, n, v=300, a=12, d=4, index=0, object_id=0, p_coll=0.3):
    mu = rng.choice(np.array([-1, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0], np.float32), (n, v, a, d))
    off = np.zeros((n, v, a, d, 3), np.float32)
    off[..., 0] = rng.uniform(0, np.pi, (n, v, a, d))
    off[..., 1] = np.asarray([0.01, 0.02, 0.03, 0.04][:d], np.float32)
    off[..., 2] = rng.uniform(0.01, 0.12, (n, v, a, d))
    col = rng.random((n, v, a, d)) < p_coll
    pts = rng.uniform(-0.03, 0.03, (n, 3)).astype(np.float32)
    return D.ObjectSource(object_id, index, pts, off, mu, col)


# ---------------------------------------------------------------------------
# graspness
# ---------------------------------------------------------------------------


def test_label_point_graspness_exact_shares():
    s = np.full((3, 2, 2, 2), -1.0, np.float32)  # 8 grasps a point
    c = np.zeros(s.shape, bool)
    s[0, 0, 0, 0] = 0.8  # boundary: included (mu <= 0.8)
    s[0, 1, 1, 1] = 0.1
    s[0, 1, 0, 1] = 0.9  # too slippery
    s[1] = 0.5
    c[1, 0] = True  # half of point 1 collides
    s[2] = 0.0  # mu = 0 is "not a grasp"
    g = D.label_point_graspness(s, c)
    assert g.dtype == np.float32
    np.testing.assert_array_equal(g, np.float32([2 / 8, 4 / 8, 0.0]))
    np.testing.assert_array_equal(D.label_point_graspness(s, c, 0.3), np.float32([1 / 8, 0, 0]))
    assert D.label_point_graspness(np.zeros((0, 2, 2, 2), np.float32), np.zeros((0, 2, 2, 2), bool)).shape == (0,)


def test_view_graspness_counts_and_normalisation():
    s = np.full((2, 3, 2, 2), -1.0, np.float32)
    c = np.zeros(s.shape, bool)
    s[0, 0] = 0.6  # 4 of 4 valid (boundary included)
    s[0, 1, 0, 0] = 0.2  # 1 of 4
    s[0, 2, :, 0] = 0.3
    c[0, 2, 1, 0] = True  # 1 of 4 after collision
    raw = D.view_graspness(s, c, normalise=False)
    np.testing.assert_array_equal(raw, np.float32([[1.0, 0.25, 0.25], [0, 0, 0]]))
    norm = D.view_graspness(s, c)
    np.testing.assert_allclose(norm[0], (raw[0] - 0.25) / (0.75 + 1e-5), rtol=1e-6)
    np.testing.assert_array_equal(norm[1], 0.0)  # no grasp: all 0, no NaN
    assert np.all((norm >= 0) & (norm <= 1))


def test_camera_view_indices():
    np.testing.assert_array_equal(D.camera_view_indices(np.eye(3)), np.arange(300))
    rng = np.random.default_rng(1)
    r = random_rotation(rng)
    idx = D.camera_view_indices(r)
    views = generate_views(300).astype(np.float64)
    for j in (0, 17, 150, 299):  # brute force per camera view
        d = [np.linalg.norm(r @ views[i] - views[j]) for i in range(300)]
        assert idx[j] == int(np.argmin(d))
    both = D.camera_view_indices(np.stack([np.eye(3), r]))
    assert both.shape == (2, 300) and np.array_equal(both[1], idx)
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        D.camera_view_indices(np.eye(4))


def test_camera_view_indices_equal_the_plain_argmin_on_many_rotations():
    # the matmul form must give the (n, V, V) squared-distance argmin exactly, on random proper
    # and mirrored rotations (augmented samples) and symmetric ones with exact ties
    rng = np.random.default_rng(5)
    rots = [random_rotation(rng) for _ in range(150)]
    rots += [r @ np.diag([1.0, -1.0, 1.0]) for r in rots[:50]]
    rots += [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, 1.0]),
             np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])]
    r = np.stack(rots)
    for nv in (300, 60, 2, 1):
        views = generate_views(nv).astype(np.float64)
        rv = np.einsum("nij,vj->nvi", r, views)
        ref = np.argmin(((views[None, :, None, :] - rv[:, None, :, :]) ** 2).sum(-1), axis=-1)
        np.testing.assert_array_equal(D.camera_view_indices(r, nv), ref, err_msg=f"V {nv}")


def look_down_frame(label_patch=1, patch_depth_mm=490, depth_mm=500, w=40, h=30, ids=(0,), poses=None):
    """A camera 0.5 m above the table looking straight down; a patch of label
    ``label_patch`` at ``patch_depth_mm``."""
    intr = C.Intrinsics(50.0, 50.0, 19.5, 14.5, w, h)
    depth = np.full((h, w), depth_mm, np.uint16)
    label = np.zeros((h, w), np.uint8)
    depth[10:18, 12:22] = patch_depth_mm
    label[10:18, 12:22] = label_patch
    t_table_cam = np.eye(4)
    t_table_cam[:3, :3] = rx(np.pi)
    t_table_cam[2, 3] = depth_mm / 1000
    n = len(ids)
    poses = np.tile(np.eye(4), (n, 1, 1)) if poses is None else poses
    return Frame(scene_id=3, camera="kinect", ann_id=5, rgb=np.zeros((h, w, 3), np.uint8), depth=depth, label=label,
                 intrinsics=intr, factor_depth=1000.0, object_ids=np.asarray(ids, np.int64), poses=poses,
                 camera_pose=np.eye(4), cam0_wrt_table=t_table_cam)


def backproject(frame):
    h, w = frame.depth.shape
    v, u = np.mgrid[:h, :w]
    z = frame.depth / 1000.0
    k = frame.intrinsics
    return np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], -1)


def test_workspace_mask_is_the_grown_foreground_box():
    f = look_down_frame()
    mask, fb = D.workspace_mask(f)
    p = backproject(f).reshape(-1, 3)
    t = f.T_table_from_cam
    q = p @ t[:3, :3].T + t[:3, 3]
    fg = (f.label.ravel() > 0) & (f.depth.ravel() > 0)
    lo, hi = q[fg].min(0) - 0.02, q[fg].max(0) + 0.02
    want = np.all((q > lo) & (q < hi), 1) & (f.depth.ravel() > 0)
    assert not fb and np.array_equal(mask.ravel(), want)
    assert mask.sum() > fg.sum()  # table points within 2 cm of the patch are in (object 1 cm tall)
    # the 5 cm tall patch leaves the table (z = 0) outside the box
    m2, _ = D.workspace_mask(look_down_frame(patch_depth_mm=450))
    assert np.array_equal(m2, look_down_frame(patch_depth_mm=450).label > 0)
    # no foreground: the table box
    m3, fb3 = D.workspace_mask(look_down_frame(label_patch=0))
    assert fb3 and m3.all()


def test_point_graspness_nearest_label_point_and_min_max():
    rng = np.random.default_rng(2)
    o1 = obj_source(rng, 6, v=4, a=2, d=2, index=0, object_id=0)
    o2 = obj_source(rng, 5, v=4, a=2, d=2, index=1, object_id=4)
    f = look_down_frame(ids=(0, 4))
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[0, :3, :3] = random_rotation(rng)
    poses[0, :3, 3] = [0.0, 0.0, 0.49]
    poses[1, :3, 3] = [0.03, 0.01, 0.48]
    f = look_down_frame(ids=(0, 4), poses=poses)
    src = D.FrameSource(f, D.SceneSource(3, (o1, o2)))
    g = D.point_graspness(src)
    mask, _ = D.workspace_mask(f)
    cloud = backproject(f)[mask]
    lp = np.concatenate([o.points @ p[:3, :3].T + p[:3, 3] for o, p in zip((o1, o2), poses)])
    lg = np.concatenate([D.label_point_graspness(o.scores, o.collision) for o in (o1, o2)])
    nn = np.argmin(((cloud[:, None] - lp[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(g.nearest, nn)
    np.testing.assert_array_equal(g.raw, lg[nn])
    np.testing.assert_allclose(g.graspness, (lg[nn] - lg[nn].min()) / (lg[nn].max() - lg[nn].min()), atol=_F32)
    assert g.graspness.min() == 0 and g.graspness.max() == 1 and g.label_object.tolist() == [0] * 6 + [1] * 5
    np.testing.assert_allclose(g.label_points, lp, atol=_F32)
    # the camera moved rigidly (the object poses with it): the label-point values are object-frame quantities
    poses2 = poses.copy()
    poses2[:, :3, 3] += [0.0, 0.0, 0.01]
    g2 = D.point_graspness(D.FrameSource(look_down_frame(ids=(0, 4), poses=poses2), src.scene))
    np.testing.assert_array_equal(g2.label_graspness, g.label_graspness)
    # every label point equal: all 0 (no 0 / 0)
    flat = D.ObjectSource(0, 0, o1.points, o1.offsets, np.full_like(o1.scores, 0.5), np.zeros_like(o1.collision))
    g3 = D.point_graspness(D.FrameSource(look_down_frame(), D.SceneSource(3, (flat,))))
    assert np.all(g3.raw == 1) and np.all(g3.graspness == 0)
    # graspness image puts the rows back on their pixels
    img = D.graspness_image(g.graspness, g.mask)
    assert np.array_equal(img[g.mask], g.graspness) and np.all(img[~g.mask] == 0)


# ---------------------------------------------------------------------------
# EconomicGrasp
# ---------------------------------------------------------------------------


def test_economic_labels_match_an_independent_argmax():
    rng = np.random.default_rng(3)
    objs = (obj_source(rng, 7, v=300, a=3, d=2, index=0, object_id=2),
            obj_source(rng, 4, v=300, a=3, d=2, index=1, object_id=9, p_coll=0.97))
    e = D.economic_labels(objs)
    rows = 0
    for o in objs:
        mu = np.where(o.collision | (o.scores < 0), 0, o.scores)
        keep = ((mu > 0) & (mu <= 0.4)).reshape(len(mu), -1).any(1)
        sel = e.pointid == o.index
        assert sel.sum() == keep.sum()
        np.testing.assert_array_equal(e.point_index[sel], np.flatnonzero(keep))
        np.testing.assert_array_equal(e.points[sel], o.points[keep])
        for row, p in zip(np.flatnonzero(sel), np.flatnonzero(keep)):
            wid = o.offsets[p, ..., 2]
            sc = np.where((mu[p] > 0) & (wid <= 0.1), 1.1 - mu[p], 0).astype(np.float32)  # (V, A, D)
            best = sc.reshape(300, -1).argmax(1)  # flattened: lowest angle, then lowest depth
            a_best, d_best = np.divmod(best, sc.shape[2])
            vg = ((mu[p] > 0) & (mu[p] <= 0.6)).sum((1, 2)) / 6.0
            vg = (vg - vg.min()) / (vg.max() - vg.min() + 1e-5)
            np.testing.assert_allclose(e.vgraspness[row], vg, atol=_F32)
            order = e.topview[row]
            assert sorted(order.tolist()) == list(range(300))
            assert np.all(np.diff(e.vgraspness[row][order]) <= 0)
            np.testing.assert_array_equal(e.rotations[row], a_best[order])
            np.testing.assert_array_equal(e.depth[row], d_best[order])
            np.testing.assert_allclose(e.scores[row], sc.reshape(300, -1).max(1)[order], atol=_F32)
            np.testing.assert_array_equal(e.widths[row], wid[order, a_best[order], d_best[order]])
            rows += 1
    assert rows == len(e) > 0
    assert np.all((e.scores == 0) | ((e.scores >= 0.1 - _F32) & (e.scores <= 1.0 + _F32)))


def test_economic_edge_cases_and_frame_posing(tmp_path):
    rng = np.random.default_rng(4)
    o = obj_source(rng, 5, v=300, a=2, d=2)
    o.scores[0] = 0.5  # no grasp with mu <= 0.4: dropped
    o.scores[1] = -1
    o.scores[1, 7, 1, 1] = 0.3  # one grasp in view 7: kept
    o.collision[1] = False
    o.offsets[1, 7, 1, 1, 2] = 0.05
    e = D.economic_labels([o])
    assert 0 not in e.point_index and 1 in e.point_index
    r1 = int(np.flatnonzero(e.point_index == 1)[0])
    assert e.topview[r1, 0] == 7 and e.rotations[r1, 0] == 1 and e.depth[r1, 0] == 1
    np.testing.assert_allclose(e.scores[r1, 0], 0.8, atol=_F32)
    assert e.widths[r1, 0] == np.float32(0.05) and np.all(e.scores[r1, 1:] == 0)
    np.testing.assert_allclose(e.vgraspness[r1], np.eye(300)[7] * 0.25 / (0.25 + 1e-5), atol=_F32)  # 1 of A D = 4
    # too wide -> score 0 (the point is still kept: its grasp has mu <= 0.4)
    o.offsets[1, 7, 1, 1, 2] = 0.11
    assert D.economic_labels([o]).scores[r1, 0] == 0
    empty = D.economic_labels([D.ObjectSource(0, 0, o.points, o.offsets, np.full_like(o.scores, -1), o.collision)])
    assert len(empty) == 0 and empty.topview.shape == (0, 300) and empty.vgraspness.shape == (0, 300)
    # posing: points by the pose, view graspness re-indexed; object frame values unchanged
    pose = np.eye(4)
    pose[:3, :3] = random_rotation(rng)
    pose[:3, 3] = [0.1, -0.2, 0.6]
    fr = D.economic_in_frame(e, pose[None])
    np.testing.assert_allclose((fr["points"] - pose[:3, 3]) @ pose[:3, :3], e.points, atol=1e-6)
    idx = D.camera_view_indices(pose[:3, :3])
    np.testing.assert_array_equal(fr["vgraspness"], e.vgraspness[:, idx])
    ok = fr["topview"] >= 0
    np.testing.assert_array_equal(idx[fr["topview"][ok]], e.topview[ok])
    ident = D.economic_in_frame(e, np.eye(4)[None])
    np.testing.assert_array_equal(ident["topview"], e.topview)
    # file round trip: exact floats, and the reference's quantised decoding
    e = D.economic_labels([o, obj_source(rng, 3, v=300, a=2, d=2, index=1)])
    p = D.write_economic_labels(tmp_path, 12, e)
    assert p == tmp_path / "economic_grasp_label_300views" / "scene_0012_labels.npz"
    with np.load(p) as z:
        assert z["scores"].dtype == np.uint8 and z["topview"].dtype == np.uint16 and z["pointid"].dtype == np.uint8
        np.testing.assert_array_equal(z["scores"], np.rint(e.scores * 10))
    back = D.read_economic_labels(tmp_path, 12)
    for k in ("points", "pointid", "point_index", "topview", "rotations", "depth", "scores", "widths", "vgraspness"):
        np.testing.assert_array_equal(getattr(back, k), getattr(e, k))
    q = D.read_economic_labels(tmp_path, 12, quantised=True)
    assert np.abs(q.scores - e.scores).max() <= 0.05 + _F32 and np.abs(q.widths - e.widths).max() <= 5e-4 + _F32
    with pytest.raises(FileNotFoundError, match="scene_0013_labels.npz"):
        D.read_economic_labels(tmp_path, 13)


# ---------------------------------------------------------------------------
# HGGD
# ---------------------------------------------------------------------------

K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])


def test_hggd_approach_along_the_optical_axis():
    th0 = np.array([0.0, 0.4, -1.2, 2.5])
    # the protocol's rotation for the vertical approach (y0 = e_y), in float64
    r0 = np.stack([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]], axis=1)
    r = np.stack([r0 @ rx(a) for a in th0])
    np.testing.assert_allclose(r, np.asarray(approach_to_rotation(np.tile([0.0, 0.0, 1.0], (4, 1)), th0)), atol=1e-6)
    t = np.array([[0.05, -0.02, 0.5], [0.0, 0.0, 0.4], [-0.1, 0.08, 0.7], [0.02, 0.03, 0.6]])
    w = np.array([0.04, 0.06, 0.08, 0.05])
    out = D.grasps_to_2d(t, r, w, K)
    np.testing.assert_allclose(out["centers_2d"], t[:, :2] / t[:, 2:] * 600 + [320, 240], atol=1e-9)
    np.testing.assert_allclose(out["center_z_depths"], 1000 * t[:, 2], atol=1e-9)
    np.testing.assert_allclose(out["gammas_rad"], 0, atol=1e-7)
    np.testing.assert_allclose(out["betas_rad"], 0, atol=1e-7)
    np.testing.assert_allclose(out["widths_2d"], 600 * w / t[:, 2], rtol=1e-9)  # jaws at the centre's depth
    np.testing.assert_allclose(out["heights_2d"], 600 * 0.02 / t[:, 2], rtol=1e-9)
    want = np.arctan2(r[:, 1, 1], -r[:, 0, 1])
    np.testing.assert_allclose(out["thetas_rad"], want, atol=1e-9)
    # opens_2d: half the 2-D width from the centre, along (-cos theta, sin theta)
    d = out["opens_2d"] - out["centers_2d"]
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), out["widths_2d"] / 2, rtol=1e-9)


@pytest.mark.parametrize("theta,gamma,beta", [(0.3, 0.2, -0.4), (-2.0, -0.6, 0.5), (1.4, 0.0, 1.1), (3.0, 0.7, 0.0)])
def test_hggd_recovers_known_angles(theta, gamma, beta):
    # HGGD's rebuild: R = [e_z, y0, e_z x y0] Rz(gamma) Ry(beta), y0 the image-plane jaw axis of angle theta
    # (open point at (-cos theta, sin theta) in pixels, so y0 = (-cos theta, sin theta, 0) up to HGGD's sign)
    y0 = np.array([-np.cos(theta), np.sin(theta), 0.0])
    r0 = np.stack([[0, 0, 1.0], y0, np.cross([0, 0, 1.0], y0)], axis=1)
    r = r0 @ rz(gamma) @ ry(beta)
    out = D.grasps_to_2d(np.array([[0.03, 0.01, 0.55]]), r[None], np.array([0.05]), K)
    # the open key point is at -w/2 y: its image direction is the opposite of y0, theta is measured to it
    # reversed -> theta + pi; HGGD stores the angle of (c - o) rotated: check with its own closed form
    want_theta = np.arctan2(r[1, 1], -r[0, 1])
    np.testing.assert_allclose(out["thetas_rad"][0], want_theta, atol=1e-9)
    np.testing.assert_allclose(np.cos(out["thetas_rad"][0] - theta), 1.0, atol=1e-9)
    np.testing.assert_allclose(out["gammas_rad"][0], gamma, atol=1e-9)
    np.testing.assert_allclose(out["betas_rad"][0], beta, atol=1e-9)
    # the same grasp turned by pi about its approach: HGGD's fold gives identical labels
    out2 = D.grasps_to_2d(np.array([[0.03, 0.01, 0.55]]), (r @ rx(np.pi))[None], np.array([0.05]), K)
    a = D.fold_hggd_theta(out["thetas_rad"], out["gammas_rad"], out["betas_rad"])
    b = D.fold_hggd_theta(out2["thetas_rad"], out2["gammas_rad"], out2["betas_rad"])
    np.testing.assert_allclose(np.concatenate(a), np.concatenate(b), atol=1e-9)
    assert -np.pi / 2 <= a[0][0] <= np.pi / 2


def test_hggd_theta_with_unequal_focal_lengths_and_errors():
    k = np.array([[500.0, 0, 300], [0, 700.0, 200], [0, 0, 1]])
    rng = np.random.default_rng(5)
    r = np.stack([random_rotation(rng) for _ in range(20)])
    r = r[r[:, 2, 0] > 0.3]
    t = np.tile([0.0, 0.0, 0.6], (len(r), 1))
    out = D.grasps_to_2d(t, r, np.full(len(r), 0.05), k)
    np.testing.assert_allclose(out["thetas_rad"], np.arctan2(700 * r[:, 1, 1], -500 * r[:, 0, 1]), atol=1e-9)
    np.testing.assert_allclose(out["gammas_rad"], np.arcsin(-r[:, 2, 1]), atol=1e-9)
    np.testing.assert_allclose(out["betas_rad"], np.arcsin(r[:, 2, 2] / np.cos(np.arcsin(-r[:, 2, 1]))), atol=1e-9)
    with pytest.raises(ValueError, match="widths > 0"):
        D.grasps_to_2d(t[:1], r[:1], np.zeros(1), k)
    with pytest.raises(ValueError, match="z > 0"):
        D.grasps_to_2d(-t[:1], r[:1], np.full(1, 0.05), k)
    with pytest.raises(ValueError, match=r"rotations \(G, 3, 3\)"):
        D.grasps_to_2d(t[:2], r[:1], np.full(2, 0.05), k)
    assert D.grasps_to_2d(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0), k)["thetas_rad"].shape == (0,)


def test_refine_centres():
    r = np.eye(3)[None]  # approach x, jaws along y, z
    t = np.zeros((1, 3))
    inside = np.array([[0.01, 0.01, 0.0], [0.015, 0.03, 0.005], [0.0, 0.02, -0.009]])
    outside = np.array([[0.01, 0.045, 0.0],  # beyond the jaws (w/2 = 0.04)
                        [0.03, -0.03, 0.0],  # past the fingertips (depth 0.02)
                        [-0.03, -0.03, 0.0],  # behind depth - 0.04
                        [0.01, -0.03, 0.011]])  # above the fingers
    new = D.refine_centres(t, r, [0.08], [0.02], np.concatenate([inside, outside]))
    np.testing.assert_allclose(new, [[0.0, 0.02, 0.0]], atol=1e-7)  # (0.01 + 0.03) / 2 along y
    rot = rz(0.7) @ rx(0.3)
    new2 = D.refine_centres(t + 0.1, rot[None], [0.08], [0.02], inside @ rot.T + 0.1)
    np.testing.assert_allclose(new2, 0.1 + 0.02 * rot[:, 1][None], atol=1e-6)
    assert np.array_equal(D.refine_centres(t, r, [0.08], [0.02], outside), t)  # none between: unchanged


# ---------------------------------------------------------------------------
# the whole frame on a tiny root
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    """One scene, one kinect frame looking down at a 4 cm box lying on the table."""
    root = tmp_path_factory.mktemp("derived")
    w, h = 64, 48
    intr = C.Intrinsics(60.0, 60.0, 31.5, 23.5, w, h)
    t_table_cam = np.eye(4)
    t_table_cam[:3, :3] = rx(np.pi)
    t_table_cam[2, 3] = 0.4
    L.write_scene_static(root, 7, [5], "kinect", np.eye(4)[None], t_table_cam, intr.matrix())
    box = trimesh.creation.box(extents=[0.06, 0.04, 0.04])
    pose_table = np.eye(4)
    pose_table[2, 3] = 0.02
    pose_cam = np.linalg.inv(t_table_cam) @ pose_table
    # depth: table at 0.4 m, the box top (z_table = 0.04) at 0.36 m
    p = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1)
    x = (p[..., 0] - intr.cx) / intr.fx * 0.36
    y = (p[..., 1] - intr.cy) / intr.fy * 0.36
    on = (np.abs(x) < 0.03) & (np.abs(y) < 0.02)
    depth = np.where(on, 360, 400).astype(np.uint16)
    label = np.where(on, 6, 0).astype(np.uint8)
    L.write_frame(root, 7, "kinect", 0, rgb=np.zeros((h, w, 3), np.uint8), depth_mm=depth, label=label,
                  object_ids=[5], poses_cam=pose_cam[None], K=intr.matrix())
    mp = L.model_path(root, 5)
    mp.parent.mkdir(parents=True, exist_ok=True)
    box.export(mp)
    # labels: grasp points on the box top, a vertical-from-above grasp in view 299 (approach -v ~ -z_obj)
    rng = np.random.default_rng(6)
    n, v, a, d = 6, 300, 12, 4
    pts = np.column_stack([rng.uniform(-0.02, 0.02, n), rng.uniform(-0.01, 0.01, n), np.full(n, 0.02)])
    scores = np.full((n, v, a, d), -1, np.float32)
    scores[:, 299, :, 1] = 0.1  # approach towards -z_obj (= +z_cam: into the scene), depth 0.02
    scores[:, 299, 0, 0] = 0.5
    off = np.zeros((n, v, a, d, 3), np.float32)
    off[..., 0] = np.arange(a)[:, None] * np.pi / a
    off[..., 1] = [0.01, 0.02, 0.03, 0.04]
    off[..., 2] = 0.07
    L.grasp_label_path(root, 5).parent.mkdir(parents=True, exist_ok=True)
    np.savez(L.grasp_label_path(root, 5), points=pts.astype(np.float32), offsets=off,
             collision=np.zeros((n, v, a, d), bool), scores=scores)
    col = np.zeros((n, v, a, d), bool)
    col[0] = True  # point 0 collides with the scene
    L.collision_label_path(root, 7).parent.mkdir(parents=True, exist_ok=True)
    np.savez(L.collision_label_path(root, 7), col)
    return root


def test_write_frame_derived_end_to_end(tiny_root):
    root = tiny_root
    assert not D.frame_derived_complete(root, 7, "kinect", 0)
    paths = D.write_frame_derived(root, 7, "kinect", 0)
    assert D.frame_derived_complete(root, 7, "kinect", 0)
    assert paths["graspness"] == root / "graspness" / "scene_0007" / "kinect" / "0000.npy"
    assert paths["hggd"] == root / "hggd_label" / "kinect" / "6d_dataset" / "scene_7" / "grasp_labels" / "0_view.npz"
    g, mask = D.read_graspness(root, 7, "kinect", 0)
    assert np.load(paths["graspness"]).shape == (mask.sum(), 1) and g.min() == 0 and g.max() == 1
    src = D.frame_grasp_source(root, 7, "kinect", 0)
    assert np.array_equal(mask, D.workspace_mask(src.frame)[0])
    # point 0 collides everywhere: raw graspness 0; the others 12 of 14400 (mu 0.1) + 1 (mu 0.5)
    lg = D.point_graspness(src).label_graspness
    np.testing.assert_allclose(lg, [0] + [13 / 14400] * 5, rtol=1e-6)
    e = D.read_economic_labels(root, 7)
    assert e.point_index.tolist() == [1, 2, 3, 4, 5] and np.all(e.topview[:, 0] == 299)
    np.testing.assert_allclose(e.scores[:, 0], 1.0, atol=_F32)
    assert np.all(e.depth[:, 0] == 1) and np.all(e.rotations[:, 0] == 0)
    hg = D.read_hggd_labels(root, 7, "kinect", 0)
    assert 1 <= len(hg["centers_2d"]) <= 5 * 12
    # approach within 0.0817 rad of the optical axis (view 299: z = 0.99667): small gamma, beta, as the
    # closed forms of the rows' 6-D rotations say
    g6 = hg["grasps_6d"]
    r6 = g6[:, 4:13].reshape(-1, 3, 3).astype(np.float64)
    assert np.all(np.abs(hg["gammas_rad"]) < 0.082) and np.all(np.abs(hg["betas_rad"]) < 0.082)
    gam = np.arcsin(-r6[:, 2, 1])
    np.testing.assert_allclose(hg["gammas_rad"], gam, atol=1e-5)
    np.testing.assert_allclose(hg["betas_rad"], np.arcsin(r6[:, 2, 2] / np.cos(gam)), atol=1e-5)
    np.testing.assert_allclose(hg["center_z_depths"], 1000 * g6[:, 15], rtol=1e-6)
    # on the box top (0.36 m), moved by the refinement along the slightly tilted jaw axis (< 0.082 x 4 cm)
    np.testing.assert_allclose(hg["center_z_depths"], 360, atol=3.3)
    np.testing.assert_allclose(hg["scores_from_6d"], 1.0, atol=_F32)
    assert np.all(hg["object_ids"] == 5)
    c = g6[:, 13:16] / g6[:, 15:16] * 60 + [31.5, 23.5, 0]
    np.testing.assert_allclose(hg["centers_2d"], c[:, :2], atol=1e-3)
    assert (root / "hggd_label" / "kinect" / "6d_dataset" / "scene_7" / "infos" / "0_info.json").is_file()
    # skipped when complete, redone with overwrite
    before = paths["graspness"].stat().st_mtime_ns
    D.write_frame_derived(root, 7, "kinect", 0)
    assert paths["graspness"].stat().st_mtime_ns == before
    D.write_frame_derived(root, 7, "kinect", 0, overwrite=True)
    assert D.frame_derived_complete(root, 7, "kinect", 0)


def test_write_frame_derived_kinds(tiny_root, tmp_path):
    """kinds: only the asked labels are written, and completeness is judged on them alone."""
    import shutil

    root = tmp_path / "root"
    shutil.copytree(tiny_root, root)
    for d in (D.GRASPNESS_DIR, D.HGGD_DIR, D.ECONOMIC_DIR):
        shutil.rmtree(root / d, ignore_errors=True)
    assert set(D.frame_derived_paths(root, 7, "kinect", 0, ("hggd",))) == {"hggd", "hggd_info"}
    paths = D.write_frame_derived(root, 7, "kinect", 0, kinds=("graspness", "economic"))
    assert set(paths) == {"graspness", "graspness_mask", "economic"}
    assert all(p.is_file() for p in paths.values())
    assert not D.hggd_path(root, 7, "kinect", 0).exists() and not D.hggd_info_path(root, 7, "kinect", 0).exists()
    assert D.frame_derived_complete(root, 7, "kinect", 0, ("graspness", "economic"))
    assert not D.frame_derived_complete(root, 7, "kinect", 0)  # all three: HGGD's are missing
    g, mask = D.read_graspness(root, 7, "kinect", 0)
    np.testing.assert_allclose(g, D.point_graspness(D.frame_grasp_source(root, 7, "kinect", 0)).graspness,
                               rtol=1e-6)
    D.write_frame_derived(root, 7, "kinect", 0, kinds=("hggd",))  # the rest, later
    assert D.frame_derived_complete(root, 7, "kinect", 0)
    for bad in ((), ("graspness", "graspness"), ("normals",), 3):
        with pytest.raises(ValueError, match="write_frame_derived: derived kinds must be a non-empty tuple"):
            D.write_frame_derived(root, 7, "kinect", 0, kinds=bad)


def test_errors(tiny_root, tmp_path):
    with pytest.raises(ValueError, match="collision of the scores' shape"):
        D.label_point_graspness(np.zeros((2, 3, 2, 2), np.float32), np.zeros((2, 3, 2), bool))
    with pytest.raises(TypeError, match="bool collision"):
        D.view_graspness(np.zeros((2, 3, 2, 2), np.float32), np.zeros((2, 3, 2, 2), np.int8))
    with pytest.raises(ValueError, match="fric_coef_thresh"):
        D.label_point_graspness(np.zeros((2, 3, 2, 2), np.float32), np.zeros((2, 3, 2, 2), bool), 0)
    with pytest.raises(ValueError, match="camera in"):
        D.graspness_path(tmp_path, 0, "webcam", 0)
    with pytest.raises(FileNotFoundError, match="graspness/scene_0001/kinect/0002.npy"):
        D.read_graspness(tmp_path, 1, "kinect", 2)
    with pytest.raises(FileNotFoundError, match="0_view.npz"):
        D.read_hggd_labels(tmp_path, 1, "kinect", 0)
    # missing collision labels / grasp labels name the file
    (tmp_path / "scenes").mkdir()
    with pytest.raises(FileNotFoundError):
        D.scene_grasp_source(GraspNetRoot(tmp_path), 7)
    # mismatched collision shape
    bad = tmp_path / "bad"
    import shutil
    shutil.copytree(tiny_root, bad, ignore=shutil.ignore_patterns("graspness", "hggd_label", "economic*"))
    np.savez(L.collision_label_path(bad, 7), np.zeros((2, 300, 12, 4), bool))
    with pytest.raises(ValueError, match=r"collision shape \(2, 300, 12, 4\)"):
        D.scene_grasp_source(bad, 7)
    # corrupt derived file
    p = D.hggd_path(bad, 7, "kinect", 0)
    p.parent.mkdir(parents=True)
    p.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable .npz"):
        D.read_hggd_labels(bad, 7, "kinect", 0)
    np.savez(D.economic_path(bad, 7) if D.economic_path(bad, 7).parent.mkdir(parents=True) is None else None,
             points=np.zeros((1, 3)))
    with pytest.raises(ValueError, match="missing"):
        D.read_economic_labels(bad, 7)
