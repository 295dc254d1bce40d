"""jaxgrasp.eval.graspnet: the GraspNet AP protocol per frame.

Analytic frames (a box on the table, exact antipodal grasps and tilted jaws),
and a plain numpy port of graspnetAPI's eval_grasp / collision_detection /
precision loop (loops allowed) on random multi-object frames, sharing a mock
force-closure score_fn so every other step is compared exactly.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxgrasp.data.graspnet import voxel_downsample
from jaxgrasp.eval import graspnet as E
from jaxgrasp.grasp import save_dump

MU = E.MU_BINS

# camera 0.5 m above the table origin looking down: x_cam = x_table, y_cam = -y_table
T_TC = np.eye(4)
T_TC[:3, :3] = np.diag([1.0, -1.0, -1.0])
T_TC[:3, 3] = [0.0, 0.0, 0.5]
T_CT = np.linalg.inv(T_TC)
HALF = 0.025  # box half-extent


def _box(half=HALF, seed=0):
    mesh = trimesh.creation.box(extents=(2 * half,) * 3)
    rng = np.random.default_rng(seed)
    # dense surface samples (exact, per face) then the evaluator's 0.008 m voxel downsample
    tri = np.asarray(mesh.vertices)[mesh.faces]
    area = np.asarray(mesh.area_faces)
    f = rng.choice(len(tri), 20000, p=area / area.sum())
    u, v = rng.random((2, 20000))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    p = tri[f, 0] + u[:, None] * (tri[f, 1] - tri[f, 0]) + v[:, None] * (tri[f, 2] - tri[f, 0])
    return voxel_downsample(p, 0.008), tri


def _pose_on_table(x, y, half=HALF, yaw=0.0):
    t = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    t[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    t[:3, 3] = [x, y, half]
    return T_CT @ t


def _top_grasp(score, width, depth, theta_deg=0.0, center=(0.0, 0.0, 2 * HALF)):
    """Top-down grasp (approach -z_table), jaw axis table x turned by theta about z."""
    th = math.radians(theta_deg)
    a = np.array([0.0, 0.0, -1.0])
    y = np.array([math.cos(th), math.sin(th), 0.0])
    r_t = np.stack([a, y, np.cross(a, y)], 1)
    r_c = T_CT[:3, :3] @ r_t
    t_c = T_CT[:3, :3] @ np.asarray(center, float) + T_CT[:3, 3]
    return np.concatenate([[score, width, 0.02, depth], r_c.ravel(), t_c, [0.0]])


@pytest.fixture(scope="module")
def box():
    return _box()


def _one_box(box, grasps, **kw):
    pts, tri = box
    return E.eval_frame(np.asarray(grasps, np.float64).reshape(-1, 17), [pts], [tri],
                        _pose_on_table(0, 0)[None], T_TC, **kw)


# ---------------------------------------------------------------------------
# analytic frames
# ---------------------------------------------------------------------------


def _expected_bin(theta_deg):
    for m in MU:
        if math.radians(theta_deg) <= math.atan(m):
            return m
    return -1.0


@pytest.mark.parametrize("theta", [0.0, 8.0, 15.0, 27.0, 35.0, 42.0])
def test_box_grasp_bins(box, theta):
    # jaw line tilted by theta in the top plane: contact angle = theta on both x faces
    r = _one_box(box, [_top_grasp(0.9, 0.09, 0.02, theta)])
    assert r.num_kept == 1 and r.valid[0] and not r.valid[1:].any()
    assert not r.collision[0] and not r.empty[0]
    assert r.scores[0] == pytest.approx(_expected_bin(theta))
    exp = np.zeros((50, 6), np.float32)
    for f, m in enumerate(MU):
        exp[:, f] = (r.scores[0] <= m + 1e-6) / np.arange(1, 51)
    np.testing.assert_allclose(r.precision, exp, atol=1e-6)


def test_table_collision_and_object_collision(box):
    pts, tri = box
    # fingertips 1 cm below the table top: table points in the fingers
    r = _one_box(box, [_top_grasp(0.9, 0.07, 0.06)])
    assert r.collision[0] and r.scores[0] == -1.0
    # same grasp 3 cm deep does not reach the table
    r = _one_box(box, [_top_grasp(0.9, 0.07, 0.03)])
    assert not r.collision[0] and r.scores[0] == pytest.approx(0.2)
    # a second box 6.5 cm away along x: its face x = 0.04 lies in the +y finger (table x in (0.035, 0.045))
    poses = np.stack([_pose_on_table(0, 0), _pose_on_table(0.065, 0.0)])
    g = _top_grasp(0.9, 0.07, 0.02)
    r = E.eval_frame(g[None], [pts, pts], [tri, tri], poses, T_TC)
    assert r.object_index[0] == 0 and r.collision[0] and r.scores[0] == -1.0
    # moved to 10 cm it is clear again
    poses[1] = _pose_on_table(0.10, 0.0)
    r = E.eval_frame(g[None], [pts, pts], [tri, tri], poses, T_TC)
    assert not r.collision[0] and r.scores[0] == pytest.approx(0.2)


def test_empty_grasp(box):
    # jaws around nothing: far above the box (still assigned to it, no distance cap)
    r = _one_box(box, [_top_grasp(0.9, 0.07, 0.02, center=(0.0, 0.0, 0.2))])
    assert r.object_index[0] == 0 and r.empty[0] and not r.collision[0] and r.scores[0] == -1.0
    assert np.all(r.precision == 0)


def test_width_clip_and_jaw_inside(box):
    # width 0.3 is clipped to 0.1 (still antipodal); a 3 cm opening starts the jaws inside the
    # 5 cm box: fingers collide (points in finger boxes)
    r = _one_box(box, [_top_grasp(0.9, 0.3, 0.02)])
    assert r.grasps[0, 1] == pytest.approx(0.1) and r.scores[0] == pytest.approx(0.2)
    r = _one_box(box, [_top_grasp(0.9, 0.03, 0.02)])
    assert r.collision[0] and r.scores[0] == -1.0


def test_nms_drops_near_duplicate(box):
    g = [_top_grasp(0.9, 0.07, 0.02), _top_grasp(0.95, 0.07, 0.02, 20.0, (0.005, 0.0, 2 * HALF)),
         _top_grasp(0.8, 0.07, 0.02, 60.0)]
    r = _one_box(box, g)
    # 0.95 kept; 0.9 is 5 mm and 20 deg away: dropped; 0.8 is 5 mm and 40 deg from 0.95: kept
    assert r.num_kept == 2
    np.testing.assert_allclose(r.grasps[:2, 0], [0.95, 0.8], rtol=1e-6)


def test_no_recompile_within_bucket(box):
    _one_box(box, [_top_grasp(0.9, 0.07, 0.02)] * 3)
    fns = [getattr(E, n) for n in ("_select_collide", "_precision", "_mesh_mu_batched") if hasattr(E, n)]
    fns = [f for f in fns if hasattr(f, "_cache_size")]
    assert fns and E._select_collide in fns  # the jitted stages of eval_frame
    sizes = [f._cache_size() for f in fns]
    _one_box(box, [_top_grasp(0.8, 0.07, 0.02, 5.0)] * 17)  # other N, same padded size (64)
    after = [f._cache_size() for f in fns]
    assert sizes == after and all(s > 0 for s in sizes)


def test_zero_grasps(box):
    r = _one_box(box, np.zeros((0, 17)))
    assert r.precision.shape == (50, 6) and np.all(r.precision == 0) and r.num_kept == 0
    assert not r.valid.any() and np.all(r.scores == -1)


def test_precision_table_vs_loop():
    rng = np.random.default_rng(3)
    for n in (1, 7, 50):
        s = rng.choice([-1.0, *MU], n)
        got = E.precision_table(s.astype(np.float32))
        for k in range(n):
            for f, m in enumerate(MU):
                assert got[k, f] == pytest.approx(np.sum((s[:k + 1] <= m) & (s[:k + 1] > 0)) / (k + 1))
    got = E.precision_table(np.array([0.4, 0.2], np.float32), np.array([True, False]))
    assert got[1, 0] == 0 and got[1, 1] == pytest.approx(0.5)


def test_ap_summary():
    rng = np.random.default_rng(0)
    p = rng.random((3, 4, 50, 6))
    s = E.ap_summary(p)
    assert s["AP"] == pytest.approx(p.mean())
    assert s["AP_0.8"] == pytest.approx(p[..., 3].mean()) and s["AP_0.4"] == pytest.approx(p[..., 1].mean())
    assert E.ap_summary([p[0], p[1]])["AP"] == pytest.approx(p[:2].mean())
    with pytest.raises(ValueError, match="precision tables"):
        E.ap_summary(np.zeros((50, 5)))
    with pytest.raises(ValueError, match="empty list"):
        E.ap_summary([])


def test_table_points_match_reference_grid():
    t = E.table_points()
    # create_table_points(1, 1, 0.05, -0.5, -0.5, -0.05, 0.008): 125 x 125 x 6 linspace grid
    assert t.shape == (125 * 125 * 6, 3)
    np.testing.assert_allclose(np.unique(t[:, 2]), np.linspace(0, 0.05, 6) - 0.05)
    np.testing.assert_allclose(np.unique(t[:, 0]), np.linspace(0, 1, 125) - 0.5)


def test_bad_inputs(box):
    pts, tri = box
    pose = _pose_on_table(0, 0)[None]
    g = _top_grasp(0.9, 0.07, 0.02)[None]
    with pytest.raises(ValueError, match=r"\(N, 17\)"):
        E.eval_frame(g[:, :16], [pts], [tri], pose, T_TC)
    bad = g.copy()
    bad[0, 5] = np.nan
    with pytest.raises(ValueError, match="finite"):
        E.eval_frame(bad, [pts], [tri], pose, T_TC)
    with pytest.raises(ValueError, match=r"poses .*\(1, 4, 4\)"):
        E.eval_frame(g, [pts], [tri], np.concatenate([pose, pose]), T_TC)
    with pytest.raises(ValueError, match="at least one object"):
        E.eval_frame(g, [], [], np.zeros((0, 4, 4)), T_TC)
    with pytest.raises(ValueError, match="has no points"):
        E.eval_frame(g, [np.zeros((0, 3))], [tri], pose, T_TC)
    with pytest.raises(ValueError, match="T_table_from_cam"):
        E.eval_frame(g, [pts], [tri], pose, np.eye(3))
    with pytest.raises(ValueError, match="triangles"):
        E.eval_frame(g, [pts], None, pose, T_TC)
    with pytest.raises(TypeError, match="floating"):
        E.eval_frame(g.astype(np.int64), [pts], [tri], pose, T_TC)
    with pytest.raises(ValueError, match=r"\(F, 3, 3\)"):
        E.mesh_score_fn([tri[:, :2]])


# ---------------------------------------------------------------------------
# numpy port of graspnetAPI's eval_grasp (loops allowed) on random frames
# ---------------------------------------------------------------------------


def _ref_nms(g, tt=0.03, rt=math.radians(30)):
    order = np.argsort(-g[:, 0], kind="stable")
    keep = []
    for i in order:
        ok = True
        for j in keep:
            dt = np.linalg.norm(g[i, 13:16] - g[j, 13:16])
            ri, rj = g[i, 4:13].reshape(3, 3), g[j, 4:13].reshape(3, 3)
            ang = math.acos(np.clip((np.trace(ri @ rj.T) - 1) / 2, -1, 1))
            if dt < tt and ang < rt:
                ok = False
                break
        if ok:
            keep.append(i)
    return g[np.sort(keep)]


def _ref_collision(grasps, model, scene, outlier=0.05, empty_thresh=10):
    h, db, fw = 0.02, 0.02, 0.01
    lo, hi = model.min(0) - outlier, model.max(0) + outlier
    ws = scene[np.all((scene > lo) & (scene < hi), axis=1)]
    out = []
    for g in grasps:
        q = (ws - g[13:16]) @ g[4:13].reshape(3, 3)
        w, d = g[1], g[3]
        m1 = np.abs(q[:, 2]) < h / 2
        m2 = (q[:, 0] > -db) & (q[:, 0] < d)
        m3, m4 = q[:, 1] > -(w / 2 + fw), q[:, 1] < -w / 2
        m5, m6 = q[:, 1] < w / 2 + fw, q[:, 1] > w / 2
        m7 = (q[:, 0] > -(db + fw)) & (q[:, 0] < -db)
        coll = np.any((m1 & m2 & m3 & m4) | (m1 & m2 & m5 & m6) | (m1 & m3 & m5 & m7))
        empty = np.sum(m1 & m2 & ~m4 & ~m6) < empty_thresh
        out.append(coll or empty)
    return np.array(out, bool)


def _ref_eval(g, models, poses, T_tc, score_of):
    g = g.copy()
    g[:, 1] = np.clip(g[:, 1], 0, 0.1)
    g = _ref_nms(g)
    posed = [m @ p[:3, :3].T + p[:3, 3] for m, p in zip(models, poses)]
    seg = np.concatenate([np.full(len(m), i) for i, m in enumerate(posed)])
    scene = np.concatenate(posed)
    owner = seg[np.argmin(np.linalg.norm(g[:, None, 13:16] - scene[None], axis=-1), axis=1)]
    pre = []
    for i in range(len(models)):
        gi = g[owner == i]
        pre.append(gi[np.argsort(-gi[:, 0], kind="stable")][:10])
    allg = np.concatenate(pre)
    min_score = allg[np.argsort(-allg[:, 0], kind="stable")[min(49, len(allg) - 1)], 0]
    cam_from_table = np.linalg.inv(T_tc)
    table = E.table_points() @ cam_from_table[:3, :3].T + cam_from_table[:3, 3]
    full = np.concatenate([scene, table])
    grasps, scores = [], []
    for i in range(len(models)):
        gi = pre[i][pre[i][:, 0] >= min_score]
        if not len(gi):
            continue
        bad = _ref_collision(gi, posed[i], full)
        grasps.append(gi)
        scores.append(np.where(bad, -1.0, [score_of(x, i) for x in gi]))
    grasps, scores = np.concatenate(grasps), np.concatenate(scores)
    order = np.argsort(-grasps[:, 0], kind="stable")
    grasps, scores = grasps[order], scores[order]
    acc = np.zeros((50, 6))
    for f, fric in enumerate(MU):
        for k in range(50):
            s = scores if k + 1 > len(scores) else scores[:k + 1]
            acc[k, f] = np.sum((s <= fric) & (s > 0)) / (k + 1)
    return acc, grasps, scores


def _mock_bin(score):
    # a force-closure stand-in that depends only on the (exactly representable) predicted score
    j = int(round(score * 4096)) % 7
    return -1.0 if j == 6 else MU[j]


def _mock_score_fn(grasps_obj, object_index):
    return np.array([_mock_bin(float(s)) for s in np.asarray(grasps_obj)[:, 0]], np.float32)


def _random_frame(rng, num_objects, n):
    models, poses = [], []
    pts, _ = _box(0.02, seed=1)
    for k in range(num_objects):
        models.append(pts * rng.uniform(0.7, 1.3, 3))
        poses.append(_pose_on_table(*rng.uniform(-0.2, 0.2, 2), half=0.02, yaw=rng.uniform(0, np.pi)))
    poses = np.stack(poses)
    owner = rng.integers(0, num_objects, n)
    centre = poses[owner, :3, 3] + rng.normal(0, 0.02, (n, 3))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    rot = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                    2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                    2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1)
    g = np.concatenate([np.zeros((n, 1)), rng.uniform(-0.01, 0.12, (n, 1)), np.full((n, 1), 0.02),
                        rng.choice([0.01, 0.02, 0.03, 0.04], (n, 1)), rot, centre, np.zeros((n, 1))], 1)
    # half of them top-down over their object's top face, wide open: mostly collision-free, non-empty
    top = rng.random(n) < 0.5
    for i in np.flatnonzero(top):
        th = rng.uniform(0, np.pi)
        a, y = np.array([0.0, 0.0, -1.0]), np.array([math.cos(th), math.sin(th), 0.0])
        g[i, 4:13] = (T_CT[:3, :3] @ np.stack([a, y, np.cross(a, y)], 1)).ravel()
        z_top = T_CT[:3, :3] @ np.array([0.0, 0.0, 0.02 * 1.3]) + poses[owner[i], :3, 3]
        g[i, 13:16] = z_top + rng.normal(0, 0.003, 3)
        g[i, 1] = rng.uniform(0.085, 0.1)
    # near-duplicates for NMS
    dup = g[: n // 5].copy()
    dup[:, 13:16] += rng.normal(0, 0.005, (len(dup), 3))
    g = np.concatenate([g, dup])
    g[:, 0] = (rng.permutation(16383)[:len(g)] + 1) / 16384  # distinct, exact in float32
    return g, models, poses


@pytest.mark.parametrize("seed,num_objects,n", [(0, 1, 40), (1, 3, 120), (2, 6, 400)])
def test_frame_vs_numpy_reference(seed, num_objects, n):
    rng = np.random.default_rng(seed)
    g, models, poses = _random_frame(rng, num_objects, n)
    assert len(np.unique(g[:, 0])) == len(g)
    acc, ref_g, ref_s = _ref_eval(g, models, poses, T_TC, lambda x, i: _mock_bin(x[0]))
    r = E.eval_frame(g, models, None, poses, T_TC, score_fn=_mock_score_fn)
    m = min(len(ref_g), 50)
    assert r.num_kept == m
    np.testing.assert_allclose(r.grasps[:m], ref_g[:m], atol=1e-6)
    np.testing.assert_array_equal(r.scores[:m], ref_s[:m].astype(np.float32))
    np.testing.assert_allclose(r.precision, acc, atol=1e-6)
    assert (ref_s[:m] == -1).any() and (ref_s[:m] > 0).any()  # the case exercises both outcomes
    if num_objects == 6:
        assert r.num_kept == 50 and np.bincount(r.object_index[r.valid]).max() <= 10


def test_top10_per_object_rule(box):
    pts, tri = box
    # 15 well-separated grasps (>= 3 cm apart) on one object: only its 10 best are kept
    gs = [_top_grasp(1.0 - 0.01 * i, 0.07, 0.02, center=(0.0, 0.0, 0.05 + 0.035 * i)) for i in range(15)]
    r = E.eval_frame(np.stack(gs), [pts], [tri], _pose_on_table(0, 0)[None], T_TC, score_fn=_mock_score_fn)
    assert r.num_kept == 10
    np.testing.assert_allclose(r.grasps[:10, 0], 1.0 - 0.01 * np.arange(10), rtol=1e-6)


def test_eval_scene_tiny_root(tmp_path, box):
    pts, tri = box
    mesh = trimesh.creation.box(extents=(2 * HALF,) * 3)
    for _ in range(4):  # dense vertices: the evaluator's model points are the PLY's vertices
        mesh = mesh.subdivide()
    (tmp_path / "models" / "000").mkdir(parents=True)
    mesh.export(tmp_path / "models" / "000" / "nontextured.ply")
    cam = tmp_path / "scenes" / "scene_0000" / "realsense"
    (cam / "annotations").mkdir(parents=True)
    np.save(cam / "camera_poses.npy", np.stack([np.eye(4)] * 2))
    np.save(cam / "cam0_wrt_table.npy", T_TC)
    pose = _pose_on_table(0, 0)
    for ann in range(2):
        (cam / "annotations" / f"{ann:04d}.xml").write_text(
            '<?xml version="1.0" ?>\n<scene><obj><obj_id>0</obj_id><obj_name>box</obj_name>'
            '<obj_path>models/000/textured.obj</obj_path>'
            f'<pos_in_world>{pose[0, 3]} {pose[1, 3]} {pose[2, 3]}</pos_in_world>'
            '<ori_in_world>0 1 0 0</ori_in_world></obj></scene>\n')
    dump = tmp_path / "dump"
    save_dump(dump, 0, "realsense", 0, np.stack([_top_grasp(0.9, 0.07, 0.02),
                                                 _top_grasp(0.8, 0.07, 0.06, center=(0.0, 0.0, 0.15))]))
    save_dump(dump, 0, "realsense", 1, np.zeros((0, 17)))
    res = E.eval_scene(tmp_path, dump, 0, "realsense", ann_ids=range(2))
    assert res.shape == (2, 50, 6)
    exp = np.ones((50, 6)) / np.arange(1, 51)[:, None]
    np.testing.assert_allclose(res[0], exp, atol=1e-6)
    assert np.all(res[1] == 0)
    assert E.ap_summary(res)["AP"] == pytest.approx(exp.mean() / 2, rel=1e-6)
    with pytest.raises(FileNotFoundError, match="0002"):
        E.eval_scene(tmp_path, dump, 0, "realsense", ann_ids=[0, 2])


# ---------------------------------------------------------------------------
# end to end on a tiny synthetic root (python -m jaxgrasp.synth)
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    import pathlib

    from jaxgrasp import config as config_lib
    from jaxgrasp import synth

    cfg = config_lib.load_config(str(pathlib.Path(__file__).resolve().parents[1] / "configs" / "synth.py") + ":tiny_clean")
    cfg.scenes.train, cfg.scenes.test_seen, cfg.scenes.test_similar, cfg.scenes.test_novel = 1, 0, 0, 0
    cfg.objects_per_scene = (2, 2)
    cfg.num_views = 3
    cfg.width, cfg.height = 160, 90
    cfg.workers = 1
    out = tmp_path_factory.mktemp("synth_eval") / "root"
    synth.run(cfg, out, quiet=True)
    return out


def _table_grasp(T_ct, score, yaw, centre_table, depth=0.02, width=0.1):  # noqa: N803
    a, y = np.array([0.0, 0.0, -1.0]), np.array([math.cos(yaw), math.sin(yaw), 0.0])
    r_t = np.stack([a, y, np.cross(a, y)], 1)
    t_t = np.asarray(centre_table) - depth * a  # jaw centre = t + depth * approach
    return np.concatenate([[score, width, 0.02, depth], (T_ct[:3, :3] @ r_t).ravel(),
                           T_ct[:3, :3] @ t_t + T_ct[:3, 3], [0.0]])


def test_eval_scene_on_synthetic_root(synth_root, tmp_path):
    from jaxgrasp.data import graspnet as G

    root = G.GraspNetRoot(synth_root)
    scene, cam = 0, "realsense"
    ids = root.object_ids(scene)
    models = [root.load_model_points(int(i), 0.008) for i in ids]
    meshes = [root.load_model_mesh(int(i)) for i in ids]
    tris = [np.asarray(m.vertices, np.float32)[np.asarray(m.faces)] for m in meshes]
    score_fn = E.mesh_score_fn(tris)
    f0 = root.load_frame(scene, cam, 0)
    T_tc0 = f0.T_table_from_cam  # noqa: N806
    # per object, in the table frame: a top-down grasp 5 mm below its top (yaw picked by the exact
    # scorer among 12) and a second one, turned 90 deg, with the jaw line 1 cm under the table top
    plan = []
    for k in range(len(ids)):
        p = models[k] @ (T_tc0 @ f0.poses[k])[:3, :3].T + (T_tc0 @ f0.poses[k])[:3, 3]
        lo, hi = p.min(0), p.max(0)
        c = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] - 0.005])
        yaws = np.arange(12) * np.pi / 12
        cand = np.stack([_table_grasp(np.eye(4), 0.5, y, c) for y in yaws])  # table frame
        T_obj_from_table = np.linalg.inv(T_tc0 @ f0.poses[k])  # noqa: N806
        g_obj = cand.copy()
        g_obj[:, 4:13] = np.einsum("ij,njk->nik", T_obj_from_table[:3, :3], cand[:, 4:13].reshape(-1, 3, 3)).reshape(-1, 9)
        g_obj[:, 13:16] = cand[:, 13:16] @ T_obj_from_table[:3, :3].T + T_obj_from_table[:3, 3]
        mu = np.asarray(score_fn(g_obj.astype(np.float32), np.full(12, k, np.int32)))
        best = yaws[int(np.argmin(np.where(mu > 0, mu, 9.0)))]
        plan.append((0.9 - 0.1 * k, best, c, 0.5 - 0.1 * k, best + np.pi / 2, c - [0.0, 0.0, c[2] + 0.01]))
    dump = tmp_path / "dump"
    frames = []
    for ann in range(3):
        f = root.load_frame(scene, cam, ann)
        T_ct = np.linalg.inv(f.T_table_from_cam)  # noqa: N806
        g = np.stack([_table_grasp(T_ct, *args) for pl in plan for args in (pl[:3], pl[3:])])
        save_dump(dump, scene, cam, ann, g)
        frames.append((f, g))
    res = E.eval_scene(root, dump, scene, cam, ann_ids=range(3), score_fn=score_fn)
    assert res.shape == (3, 50, 6)
    good = None
    for ann, (f, g) in enumerate(frames):
        r = E.eval_frame(g, models, tris, f.poses, f.T_table_from_cam)
        np.testing.assert_allclose(res[ann], r.precision, atol=1e-6)
        assert r.num_kept == 2 * len(ids)
        below = (np.abs(r.grasps[:, :1] - np.array([[pl[3] for pl in plan]])) < 1e-6).any(1) & r.valid
        assert below.sum() == len(ids) and np.all(r.collision[below]) and np.all(r.scores[below] == -1)
        s = r.scores[r.valid & ~below]
        good = s if good is None else good
        np.testing.assert_array_equal(s, good)  # the same object-frame grasps score alike in every view
    assert (good > 0).any()


def test_padded_inputs_and_jax_arrays_equal_lists(box):
    import jax.numpy as jnp

    pts, tri = box
    poses = np.stack([_pose_on_table(0, 0), _pose_on_table(0.15, 0.0)])
    g = np.stack([_top_grasp(0.9, 0.07, 0.02), _top_grasp(0.8, 0.09, 0.02, 15.0, (0.15, 0.0, 2 * HALF))])
    ref = E.eval_frame(g, [pts, pts[:40]], [tri, tri[:12]], poses, T_TC)
    mp = np.zeros((2, len(pts) + 5, 3))
    mp[0, :len(pts)], mp[1, :40] = pts, pts[:40]
    mm = np.zeros(mp.shape[:2], bool)
    mm[0, :len(pts)], mm[1, :40] = True, True
    tp = np.zeros((2, 20, 3, 3), np.float32)
    tp[0, :12], tp[1, :12] = tri, tri
    fm = np.zeros((2, 20), bool)
    fm[:, :12] = True
    got = E.eval_frame(jnp.asarray(g, jnp.float32), mp, tp, jnp.asarray(poses, jnp.float32), T_TC,
                       model_mask=mm, face_mask=fm)
    np.testing.assert_array_equal(got.scores, ref.scores)
    np.testing.assert_array_equal(got.object_index, ref.object_index)
    np.testing.assert_allclose(got.precision, ref.precision)
    assert ref.num_kept == 2 and ref.scores[0] == pytest.approx(0.2) and ref.object_index.tolist()[:2] == [0, 1]


def test_mesh_score_fn_equals_per_object_casts(box, monkeypatch):
    """The prepared, batched scorer (all objects in one call) gives bit-identical scores to
    one unprepared ``kernels.contacts`` cast per object (``_mesh_mu``, the previous path)."""
    _, tri = box
    rng = np.random.default_rng(3)
    tris = [np.asarray(tri, np.float32), np.asarray(tri, np.float32) * np.float32(1.6),
            np.asarray(_box(0.015)[1], np.float32)]
    m = 40
    oi = rng.integers(-1, 3, m).astype(np.int32)
    oi[oi == 2] = 0  # object 2 has no grasp: an inactive slot
    g = np.zeros((m, 17), np.float32)
    half = np.where(oi == 1, 1.6 * HALF, HALF)
    g[:, 0] = rng.random(m)
    g[:, 1] = rng.uniform(0.03, 0.1, m)  # some too narrow: a jaw starts inside, -1
    g[:, 3] = rng.uniform(0.005, 0.03, m)
    for i in range(m):  # top-down (approach -z), jaw axis turned in the xy plane: friction bins vary
        th = rng.uniform(0, np.pi)
        a, y = np.array([0.0, 0.0, -1.0]), np.array([np.cos(th), np.sin(th), 0.0])
        g[i, 4:13] = np.stack([a, y, np.cross(a, y)], 1).ravel()
    g[:, 13:16] = np.c_[rng.uniform(-0.3, 0.3, (m, 2)) * half[:, None], half]
    got = E.mesh_score_fn(tris)(g, oi)
    np.testing.assert_array_equal(E.mesh_score_fn(tris, ray_method="dense")(g, oi), got)  # the GPU form
    np.testing.assert_array_equal(E.mesh_score_fn(tris, ray_method="loop")(g, oi), got)
    monkeypatch.setenv("JAXGRASP_RAY_METHOD", "dense")  # the override reaching the trainer's evaluation
    np.testing.assert_array_equal(E.mesh_score_fn(tris)(g, oi), got)
    monkeypatch.setenv("JAXGRASP_RAY_METHOD", "fast")
    with pytest.raises(ValueError, match="JAXGRASP_RAY_METHOD"):
        E.mesh_score_fn(tris)
    monkeypatch.delenv("JAXGRASP_RAY_METHOD")
    fc = E._default_face_chunk()
    ref = np.full((m,), -1.0, np.float32)
    for k in np.unique(oi[oi >= 0]):
        t = tris[k]
        cap = max(1024, 1 << (len(t) - 1).bit_length())
        tp = np.zeros((cap, 3, 3), np.float32)
        tp[:len(t)] = t
        rows = np.flatnonzero(oi == k)
        sub = g[np.concatenate([rows, np.full(E._row_bucket(len(rows)) - len(rows), rows[0])])]
        mu = E._mesh_mu(jnp.asarray(tp), jnp.asarray(np.arange(cap) < len(t)), jnp.asarray(sub), mu_bins=MU,
                        face_chunk=fc)
        ref[rows] = np.asarray(mu)[:len(rows)]
    assert (ref > 0).sum() >= 5 and (ref == -1).sum() >= 5
    np.testing.assert_array_equal(got, ref)
