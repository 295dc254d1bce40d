"""jaxgrasp.data.graspnet: a tiny dataset written with jaxgrasp.data.layout
(boxes on a table, depth ray-cast with trimesh/Embree) is read back: exact
images / ids / poses / intrinsics, point clouds on the posed meshes within the
depth rounding, the same numbers as graspnet-baseline's and graspnetAPI's
loaders (emulated here), and clear errors for missing / corrupt /
inconsistent files."""

import os
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest
import scipy.io
import trimesh
from scipy.spatial.transform import Rotation

from jaxgrasp import camera as C
from jaxgrasp.data import graspnet as G
from jaxgrasp.data import layout as L
from jaxgrasp.data import objects as O

_SURFACE_TOL = 1e-3  # m: frame points vs the posed meshes (depth rounded to 1 mm: <= 0.52 mm here)
_F32 = 1e-7

SCENE = 130  # first test_similar scene
OBJ_IDS = [12, 3]
BOX_PARAMS = [{"size": 0.12, "ratio_y": 0.5, "ratio_z": 0.4}, {"size": 0.08, "ratio_y": 0.9, "ratio_z": 0.7}]
SIZES = {"realsense": (160, 90), "kinect": (128, 72)}
NUM_VIEWS = 2


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def look_at(eye, target):
    """T_table_from_cam for an OpenCV camera at ``eye`` looking at ``target`` (table z up)."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image down = towards -z_table
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def render(meshes_cam, intr):
    """Depth (mm, uint16) and label of meshes given in the camera frame; labels[i] per mesh."""
    h, w = intr.shape
    allm = trimesh.util.concatenate([m for m, _ in meshes_cam])
    face_label = np.concatenate([np.full(len(m.faces), lab, np.uint8) for m, lab in meshes_cam])
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1).reshape(-1, 3)
    tri, ray, loc = allm.ray.intersects_id(np.zeros_like(d), d, multiple_hits=False, return_locations=True)
    depth = np.zeros(h * w)
    label = np.zeros(h * w, np.uint8)
    depth[ray] = loc[:, 2]
    label[ray] = face_label[tri]
    return C.metres_to_depth_mm(depth.reshape(h, w)), label.reshape(h, w)


def box_distance(p, half):
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    L.prepare_root(root, {"test": "reader"})
    objs = [O.make_object(O.ObjectSpec("box", p)) for p in BOX_PARAMS]
    for i, o in zip(OBJ_IDS, objs):
        L.write_model(root, i, o, sdf_voxel=0.02, sdf_padding=0.02)
    table_from_obj = []
    for k, o in enumerate(objs):  # resting on z = 0, turned about z
        T = rot_z(0.4 + 1.1 * k)
        T[:3, 3] = [0.09 * (2 * k - 1), 0.02 * k, o.extents[2] / 2]
        table_from_obj.append(T)
    table_from_obj = np.asarray(table_from_obj)
    table = trimesh.creation.box(extents=[1.0, 1.0, 0.02])
    table.apply_translation([0, 0, -0.01])
    truth = {}
    for c, eye in (("realsense", [0.05, -0.45, 0.5]), ("kinect", [-0.1, -0.5, 0.45])):
        w, h = SIZES[c]
        intr = C.intrinsics_preset(c, w, h)
        t_table_cam0 = look_at(np.asarray(eye), [0.0, 0.0, 0.02])
        t_table_cam = np.stack([rot_z(0.35 * i) @ t_table_cam0 for i in range(NUM_VIEWS)])
        cam_poses = np.linalg.inv(t_table_cam0) @ t_table_cam
        L.write_scene_static(root, SCENE, OBJ_IDS, c, cam_poses, t_table_cam0, intr.matrix())
        for a in range(NUM_VIEWS):
            cam_from_table = np.linalg.inv(t_table_cam[a])
            poses = cam_from_table @ table_from_obj
            items = [(trimesh.Trimesh(o.vertices, o.faces, process=False).apply_transform(p), i + 1)
                     for o, p, i in zip(objs, poses, OBJ_IDS)]
            items.append((table.copy().apply_transform(cam_from_table), 0))
            depth, label = render(items, intr)
            rgb = np.stack([label * 40, (depth % 256).astype(np.uint8), np.full_like(label, 7 + a)], -1).astype(np.uint8)
            L.write_frame(root, SCENE, c, a, rgb=rgb, depth_mm=depth, label=label, object_ids=OBJ_IDS,
                          poses_cam=poses, K=intr.matrix())
            truth[c, a] = dict(rgb=rgb, depth=depth, label=label, poses=poses, K=intr.matrix(),
                               cam_pose=cam_poses[a], table=t_table_cam0, t_table_cam=t_table_cam[a])
    return root, objs, truth


# ---------------------------------------------------------------------------
# round trip
# ---------------------------------------------------------------------------


def test_round_trip_exact(dataset):
    root, objs, truth = dataset
    assert L.scene_complete(root, SCENE, L.CAMERAS, NUM_VIEWS)
    gr = G.GraspNetRoot(root)
    assert gr.scene_ids() == [SCENE] and gr.scene_ids("test_similar") == [SCENE] and gr.scene_ids("train") == []
    assert gr.cameras(SCENE) == L.CAMERAS and gr.ann_ids(SCENE, "kinect") == list(range(NUM_VIEWS))
    assert gr.model_ids() == sorted(OBJ_IDS) and gr.manifest == {"test": "reader"}
    assert gr.object_ids(SCENE).tolist() == OBJ_IDS
    for (c, a), t in truth.items():
        f = G.load_frame(gr, SCENE, c, a)
        assert (f.scene_id, f.camera, f.ann_id) == (SCENE, c, a)
        assert f.rgb.dtype == np.uint8 and np.array_equal(f.rgb, t["rgb"])
        assert f.depth.dtype == np.uint16 and np.array_equal(f.depth, t["depth"])
        assert f.label.dtype == np.uint8 and np.array_equal(f.label, t["label"])
        assert f.shape == SIZES[c][::-1] and f.intrinsics.shape == f.shape
        assert np.array_equal(f.intrinsics.matrix(), t["K"]) and f.factor_depth == 1000.0
        assert f.object_ids.tolist() == OBJ_IDS and f.num_objects == 2
        assert f.poses.shape == (2, 4, 4) and f.poses.dtype == np.float64
        assert np.array_equal(f.poses[:, :3], t["poses"][:, :3].astype(np.float32).astype(np.float64))
        assert np.array_equal(f.poses[:, 3], np.tile([0.0, 0, 0, 1], (2, 1)))
        assert np.array_equal(f.camera_pose, t["cam_pose"].astype(np.float32).astype(np.float64))
        assert np.array_equal(f.cam0_wrt_table, t["table"].astype(np.float32).astype(np.float64))
        np.testing.assert_allclose(G.T_table_from_cam(f), t["t_table_cam"], atol=1e-6)
        assert set(np.unique(f.label)) == {0, 4, 13}  # both boxes visible


def test_points_lie_on_the_posed_meshes(dataset):
    root, objs, truth = dataset
    gr = G.GraspNetRoot(root)
    for c, a in truth:
        f = gr.load_frame(SCENE, c, a)
        fp = G.frame_points(f)
        assert fp.points.dtype == np.float32 and fp.points.shape == (int(fp.valid.sum()), 3)
        assert fp.valid.sum() == np.count_nonzero(f.depth)
        assert fp.colours.shape == fp.points.shape and fp.colours.max() <= 1.0
        np.testing.assert_allclose(fp.colours * 255, f.rgb[fp.valid], atol=1e-4)
        for k, (oid, o) in enumerate(zip(OBJ_IDS, objs)):
            sel = fp.instance == oid + 1
            assert sel.sum() > 30
            p_obj = (np.linalg.inv(f.poses[k]) @ np.c_[fp.points[sel], np.ones(sel.sum())].T).T[:, :3]
            assert np.abs(box_distance(p_obj, o.extents / 2)).max() < _SURFACE_TOL
        # the table: label 0, z = 0 in the table frame (camera_poses and cam0_wrt_table composed)
        bg = fp.instance == 0
        p_table = (f.T_table_from_cam @ np.c_[fp.points[bg], np.ones(bg.sum())].T).T
        assert bg.sum() > 100 and np.abs(p_table[:, 2]).max() < _SURFACE_TOL
        org = G.frame_points(f, organised=True)
        assert org.points.shape == (*f.shape, 3) and org.instance.shape == f.shape
        assert np.array_equal(org.points[org.valid], fp.points) and np.all(org.points[~org.valid] == 0)
        near = G.frame_points(f, max_depth=0.55)
        assert 0 < near.valid.sum() < fp.valid.sum() and near.points[:, 2].max() <= 0.55


def test_same_numbers_as_the_reference_loaders(dataset):
    root, objs, truth = dataset
    gr = G.GraspNetRoot(root)
    for c, a in truth:
        scene_dir = os.path.join(str(root), "scenes", "scene_" + str(SCENE).zfill(4), c)
        # graspnet-baseline GraspNetDataset.get_data_label (with this image size instead of 1280x720)
        depth = cv2.imread(os.path.join(scene_dir, "depth", str(a).zfill(4) + ".png"), cv2.IMREAD_UNCHANGED)
        seg = cv2.imread(os.path.join(scene_dir, "label", str(a).zfill(4) + ".png"), cv2.IMREAD_UNCHANGED)
        meta = scipy.io.loadmat(os.path.join(scene_dir, "meta", str(a).zfill(4) + ".mat"))
        obj_idxs = meta["cls_indexes"].flatten().astype(np.int32)
        poses, intrinsic, factor_depth = meta["poses"], meta["intrinsic_matrix"], meta["factor_depth"]
        xmap, ymap = np.meshgrid(np.arange(depth.shape[1]), np.arange(depth.shape[0]))
        z = depth / factor_depth
        cloud = np.stack([(xmap - intrinsic[0][2]) * z / intrinsic[0][0],
                          (ymap - intrinsic[1][2]) * z / intrinsic[1][1], z], axis=-1)
        f = gr.load_frame(SCENE, c, a)
        fp = G.frame_points(f)
        np.testing.assert_allclose(fp.points, cloud[depth > 0], atol=2e-6)
        assert np.array_equal(fp.instance, seg[depth > 0])
        for i, obj_idx in enumerate(obj_idxs):
            assert obj_idx == f.object_ids[i] + 1
            np.testing.assert_allclose(poses[:, :, i], f.poses[i, :3], atol=0)
        # graspnetAPI loadSceneModel(align=True) / loadScenePointCloud(align=True):
        # xml pose vectors (Euler, degrees), camera_poses[annId], cam0_wrt_table
        camera_pose = np.load(os.path.join(scene_dir, "cam0_wrt_table.npy")).dot(
            np.load(os.path.join(scene_dir, "camera_poses.npy"))[a])
        top = ET.parse(os.path.join(scene_dir, "annotations", "%04d.xml" % a)).getroot()
        pts_table = (camera_pose @ np.c_[cloud[depth > 0], np.ones(int((depth > 0).sum()))].T).T[:, :3]
        for i in range(len(top)):
            obj_idx = int(top[i][0].text)
            w, x, y, zq = (float(s) for s in top[i][4].text.split())
            ang = Rotation.from_quat([x, y, zq, w]).as_euler("xyz", degrees=True) / 180.0 * np.pi
            mat = np.eye(4, dtype=np.float32)
            mat[:3, :3] = Rotation.from_euler("xyz", ang).as_matrix()
            mat[:3, 3] = [float(s) for s in top[i][3].text.split()]
            pose = np.dot(camera_pose, mat)
            model = trimesh.load(os.path.join(str(root), "models", "%03d" % obj_idx, "nontextured.ply"), process=False)
            k = OBJ_IDS.index(obj_idx)
            assert np.allclose(model.vertices, O.model_mesh(objs[k]).vertices)  # the dense model file mesh
            np.testing.assert_allclose(pose, f.T_table_from_cam @ f.poses[k], atol=1e-5)
            sel = seg[depth > 0] == obj_idx + 1
            p_obj = (np.linalg.inv(pose) @ np.c_[pts_table[sel], np.ones(sel.sum())].T).T[:, :3]
            assert np.abs(box_distance(p_obj, objs[k].extents / 2)).max() < _SURFACE_TOL


def test_graspnetapi_finds_every_file(dataset):
    """The paths graspnetAPI's GraspNet(...) and checkDataCompleteness build, for the scene's frames."""
    root, objs, truth = dataset
    r = str(root)
    for obj_id in OBJ_IDS:
        for name in ("nontextured.ply", "textured.sdf", "textured.obj"):
            assert os.path.exists(os.path.join(r, "models", "%03d" % obj_id, name))
    scene_dir = os.path.join(r, "scenes", "scene_%04d" % SCENE)
    with open(os.path.join(scene_dir, "object_id_list.txt")) as f:
        assert [int(line.strip()) for line in f.readlines()] == OBJ_IDS
    assert os.path.exists(os.path.join(scene_dir, "rs_wrt_kn.npy"))
    for camera in L.CAMERAS:
        camera_dir = os.path.join(scene_dir, camera)
        for name in ("cam0_wrt_table.npy", "camera_poses.npy", "camK.npy"):
            assert os.path.exists(os.path.join(camera_dir, name))
        intrinsics = np.load(os.path.join(camera_dir, "camK.npy"))
        assert intrinsics[0, 0] == C.intrinsics_preset(camera, *SIZES[camera]).fx
        for img_num in range(NUM_VIEWS):
            for kind, ext in (("rgb", ".png"), ("depth", ".png"), ("label", ".png"), ("meta", ".mat"),
                              ("annotations", ".xml")):
                assert os.path.exists(os.path.join(camera_dir, kind, str(img_num).zfill(4) + ext))


def test_model_helpers(dataset):
    root, objs, _ = dataset
    m = G.load_model_mesh(root, OBJ_IDS[0])
    dense0, dense1 = O.model_mesh(objs[0]), O.model_mesh(objs[1])  # what the model files hold
    assert isinstance(m, trimesh.Trimesh) and np.allclose(m.vertices, dense0.vertices)
    assert np.array_equal(m.faces, dense0.faces)
    assert len(G.load_model_mesh(root, OBJ_IDS[0], "textured.obj").faces) == len(dense0.faces)
    pts = G.load_model_points(root, OBJ_IDS[1])
    assert pts.shape == dense1.vertices.shape and np.allclose(pts, dense1.vertices)
    assert G.load_model_points(root, OBJ_IDS[1], voxel_size=1.0).shape == (1, 3)
    with pytest.raises(FileNotFoundError, match="models/000/nontextured.ply"):
        G.load_model_mesh(root, 0)
    with pytest.raises(ValueError, match="name"):
        G.load_model_mesh(root, OBJ_IDS[0], "textured.sdf")


def test_voxel_downsample():
    pts = np.array([[0.0, 0, 0], [0.004, 0, 0], [0.009, 0, 0], [0.0, 0.02, 0]])
    # grid corner at min - 0.004: voxels [-0.004, 0.004), [0.004, 0.012), ...
    out = G.voxel_downsample(pts, 0.008)
    np.testing.assert_allclose(out, [[0.0, 0, 0], [0.0, 0.02, 0], [0.0065, 0, 0]])  # by voxel index, x slowest
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-0.05, 0.05, (3000, 3))
    out = G.voxel_downsample(cloud, 0.008)
    idx = np.floor((cloud - (cloud.min(0) - 0.004)) / 0.008).astype(int)
    keys = {tuple(k) for k in idx}
    assert len(out) == len(keys)
    np.testing.assert_allclose(out.mean(0), np.mean([cloud[(idx == k).all(1)].mean(0) for k in keys], 0), atol=1e-12)
    try:  # open3d's voxel_down_sample (what the reference evaluator calls), when it imports here
        import open3d as o3d
    except ImportError:
        o3d = None
    if o3d is not None:
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(cloud)
        ref = np.asarray(pc.voxel_down_sample(0.008).points)
        order = lambda a: a[np.lexsort(a.T[::-1])]  # noqa: E731
        np.testing.assert_allclose(order(out), order(ref), atol=1e-12)
    for bad in (np.zeros((3, 2)), np.full((2, 3), np.nan)):
        with pytest.raises(ValueError):
            G.voxel_downsample(bad, 0.01)
    with pytest.raises(ValueError):
        G.voxel_downsample(cloud, 0.0)


# ---------------------------------------------------------------------------
# labels
# ---------------------------------------------------------------------------


def test_grasp_and_collision_labels(tmp_path):
    (tmp_path / "scenes").mkdir()
    gr = G.GraspNetRoot(tmp_path)
    assert gr.load_grasp_labels(5, missing_ok=True) is None
    assert gr.load_collision_labels(100, missing_ok=True) is None
    with pytest.raises(FileNotFoundError, match="grasp_label/005_labels.npz"):
        G.load_grasp_labels(tmp_path, 5)
    with pytest.raises(FileNotFoundError, match="collision_label/scene_0100/collision_labels.npz"):
        G.load_collision_labels(tmp_path, 100)
    rng = np.random.default_rng(0)
    npnt, v, a, d = 7, 300, 12, 4
    lab = dict(points=rng.normal(size=(npnt, 3)), offsets=rng.normal(size=(npnt, v, a, d, 3)).astype(np.float16),
               collision=rng.random((npnt, v, a, d)) < 0.3, scores=rng.uniform(-1, 1.2, (npnt, v, a, d)))
    path = L.grasp_label_path(tmp_path, 5)
    path.parent.mkdir(parents=True)
    np.savez(path, **lab)
    g = G.load_grasp_labels(tmp_path, 5)
    assert g.points.dtype == g.offsets.dtype == g.scores.dtype == np.float32 and g.collision.dtype == bool
    assert g.offsets.shape == (npnt, v, a, d, 3) and g.scores.shape == g.collision.shape == (npnt, v, a, d)
    assert np.array_equal(g.collision, lab["collision"]) and np.array_equal(g.points, lab["points"].astype(np.float32))
    np.savez(path, **{**lab, "scores": lab["scores"][:, :10]})
    with pytest.raises(ValueError, match="scores"):
        G.load_grasp_labels(tmp_path, 5)
    np.savez(path, points=lab["points"])
    with pytest.raises(ValueError, match=r"missing \['offsets', 'collision', 'scores'\]"):
        G.load_grasp_labels(tmp_path, 5)
    path.write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(ValueError, match="not a readable .npz"):
        G.load_grasp_labels(tmp_path, 5)

    cpath = L.collision_label_path(tmp_path, 100)
    cpath.parent.mkdir(parents=True)
    arrs = [rng.random((n, v, a, d)) < 0.5 for n in (4, 6)]
    np.savez(cpath, *arrs)
    out = G.load_collision_labels(tmp_path, 100)
    assert len(out) == 2 and all(np.array_equal(x, y) for x, y in zip(out, arrs))
    L.object_id_list_path(tmp_path, 100).parent.mkdir(parents=True)
    L.object_id_list_path(tmp_path, 100).write_text("1\n2\n3\n")
    with pytest.raises(ValueError, match="holds 2 arrays, the scene lists 3"):
        G.load_collision_labels(tmp_path, 100)
    np.savez(cpath, a=arrs[0])
    with pytest.raises(ValueError, match="arr_0"):
        G.load_collision_labels(tmp_path, 100)


# ---------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------


def copy_scene(src, dst):
    import shutil

    shutil.copytree(src / "scenes", dst / "scenes")
    return dst


def test_reader_errors(dataset, tmp_path):
    root, _, truth = dataset
    r = copy_scene(root, tmp_path)
    gr = G.GraspNetRoot(r)
    paths = L.frame_paths(r, SCENE, "kinect", 1)

    with pytest.raises(FileNotFoundError, match="GraspNet-1Billion root"):
        G.GraspNetRoot(tmp_path / "scenes" / f"scene_{SCENE:04d}")
    with pytest.raises(FileNotFoundError, match="found none"):
        G.GraspNetRoot(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="split"):
        gr.scene_ids("val")
    import shutil

    for kind, src in paths.items():  # frame 2 files, but camera_poses.npy has 2 views
        shutil.copy(src, L.frame_path(r, SCENE, "kinect", kind, 2))
    with pytest.raises(ValueError, match="holds 2 views, frame 2 has none"):
        gr.load_frame(SCENE, "kinect", 2)
    # label with a value of no object
    lab = cv2.imread(str(paths["label"]), cv2.IMREAD_UNCHANGED)
    bad = lab.copy()
    bad[0, 0] = 9
    cv2.imwrite(str(paths["label"]), bad)
    with pytest.raises(ValueError, match=r"label/0001.png: label values \[9\]"):
        gr.load_frame(SCENE, "kinect", 1)
    assert gr.load_frame(SCENE, "kinect", 1, check=False).label[0, 0] == 9
    cv2.imwrite(str(paths["label"]), lab)
    # xml disagreeing with the meta, then listing another order
    xml_text = paths["annotations"].read_text()
    top = ET.fromstring(xml_text)
    t = [float(s) for s in top[1][3].text.split()]
    top[1][3].text = f"{t[0] + 0.002:.8f} {t[1]:.8f} {t[2]:.8f}"
    paths["annotations"].write_text(ET.tostring(top, encoding="unicode"))
    with pytest.raises(ValueError, match=r"disagree on object 3: translation differs by 0.002"):
        gr.load_frame(SCENE, "kinect", 1)
    top = ET.fromstring(xml_text)
    top[0], top[1] = top[1], top[0]
    paths["annotations"].write_text(ET.tostring(top, encoding="unicode"))
    with pytest.raises(ValueError, match=r"lists objects \[3, 12\], the meta .* \[12, 3\]"):
        gr.load_frame(SCENE, "kinect", 1)
    top = ET.fromstring(xml_text)
    top[0][3].tag = "position"
    paths["annotations"].write_text(ET.tostring(top, encoding="unicode"))
    with pytest.raises(ValueError, match="object 0: expected children"):
        gr.load_frame(SCENE, "kinect", 1)
    paths["annotations"].write_text("<scene><obj>")
    with pytest.raises(ValueError, match="not well-formed"):
        gr.load_frame(SCENE, "kinect", 1)
    paths["annotations"].unlink()  # optional
    gr.load_frame(SCENE, "kinect", 1)
    # meta: other object order than object_id_list, pose count, corrupt
    meta = scipy.io.loadmat(str(paths["meta"]))
    keep = {k: meta[k] for k in ("poses", "cls_indexes", "intrinsic_matrix", "factor_depth")}
    scipy.io.savemat(str(paths["meta"]), {**keep, "cls_indexes": keep["cls_indexes"][:, ::-1],
                                          "poses": keep["poses"][:, :, ::-1]})
    with pytest.raises(ValueError, match=r"cls_indexes - 1 = \[3, 12\], expected .* \[12, 3\]"):
        gr.load_frame(SCENE, "kinect", 1)
    scipy.io.savemat(str(paths["meta"]), {**keep, "poses": keep["poses"][:, :, :1]})
    with pytest.raises(ValueError, match=r"expected shape \(3, 4, 2\) for 2 cls_indexes, got \(3, 4, 1\)"):
        gr.load_frame(SCENE, "kinect", 1)
    scipy.io.savemat(str(paths["meta"]), {k: v for k, v in keep.items() if k != "factor_depth"})
    with pytest.raises(ValueError, match=r"missing \['factor_depth'\]"):
        gr.load_frame(SCENE, "kinect", 1)
    p2 = keep["poses"].copy()
    p2[:3, :3, 0] *= 2
    scipy.io.savemat(str(paths["meta"]), {**keep, "poses": p2})
    with pytest.raises(ValueError, match="rigid"):
        gr.load_frame(SCENE, "kinect", 1)
    paths["meta"].write_bytes(b"garbage" * 20)
    with pytest.raises(ValueError, match="meta/0001.mat is not a readable MAT file"):
        gr.load_frame(SCENE, "kinect", 1)
    # images: corrupt, wrong kind, missing
    rgb_bytes = paths["rgb"].read_bytes()
    paths["rgb"].write_bytes(b"\x89PNG garbage")
    with pytest.raises(ValueError, match="rgb/0001.png is not a readable image"):
        gr.load_frame(SCENE, "kinect", 1)
    cv2.imwrite(str(paths["rgb"]), lab)
    with pytest.raises(ValueError, match="8-bit 3-channel"):
        gr.load_frame(SCENE, "kinect", 1)
    paths["rgb"].write_bytes(rgb_bytes)
    cv2.imwrite(str(paths["depth"]), lab)
    with pytest.raises(ValueError, match="16-bit"):
        G.load_frame(r, SCENE, "kinect", 1)
    paths["depth"].unlink()
    with pytest.raises(FileNotFoundError, match="depth/0001.png"):
        G.load_frame(r, SCENE, "kinect", 1)
    # per-scene files
    gr2 = G.GraspNetRoot(r)
    L.object_id_list_path(r, SCENE).write_text("12\nx\n")
    with pytest.raises(ValueError, match="line 2: expected one integer"):
        gr2.load_frame(SCENE, "realsense", 0)
    L.object_id_list_path(r, SCENE).unlink()
    with pytest.raises(FileNotFoundError, match="object_id_list.txt"):
        G.load_frame(r, SCENE, "realsense", 0)
    assert G.load_frame(r, SCENE, "realsense", 0, check=False).object_ids.tolist() == OBJ_IDS
    np.save(L.camera_poses_path(r, SCENE, "realsense"), np.zeros((2, 3, 4)))
    with pytest.raises(ValueError, match=r"camera_poses.npy: expected shape \(N, 4, 4\)"):
        G.load_frame(r, SCENE, "realsense", 0, check=False)
    L.camera_poses_path(r, SCENE, "realsense").unlink()
    with pytest.raises(FileNotFoundError, match="camera_poses.npy"):
        G.load_frame(r, SCENE, "realsense", 0, check=False)


def test_reference_style_xml_with_four_decimals(dataset, tmp_path):
    """An xml as graspnetAPI's xmlWriter prints it (minidom, 4 decimals) reads back within tolerance."""
    import xml.dom.minidom

    root, _, truth = dataset
    r = copy_scene(root, tmp_path)
    paths = L.frame_paths(r, SCENE, "realsense", 0)
    ids, poses, _ = G.read_annotations(paths["annotations"])
    top = ET.Element("scene")
    for oid, pose in zip(ids, poses):
        o = ET.SubElement(top, "obj")
        ET.SubElement(o, "obj_id").text = str(oid)
        ET.SubElement(o, "obj_name").text = "%03d.ply" % oid
        ET.SubElement(o, "obj_path").text = "/data/models/%03d.ply" % oid
        ET.SubElement(o, "pos_in_world").text = "{:.4f} {:.4f} {:.4f}".format(*pose[:3, 3])
        q = L.rotation_to_quaternion(pose[:3, :3])
        ET.SubElement(o, "ori_in_world").text = "{:.4f} {:.4f} {:.4f} {:.4f}".format(*q)
    text = xml.dom.minidom.parseString(ET.tostring(top)).toprettyxml(indent="    ")
    paths["annotations"].write_text("".join(s for s in text.splitlines(True) if s.strip()))
    x_ids, x_poses, names = G.read_annotations(paths["annotations"])
    assert x_ids.tolist() == OBJ_IDS and names == ["012.ply", "003.ply"]
    np.testing.assert_allclose(x_poses, truth["realsense", 0]["poses"], atol=5e-4)
    G.load_frame(r, SCENE, "realsense", 0)  # within the xml / meta tolerances


def test_scene_ids_by_split(tmp_path):
    for i in (0, 5, 99, 100, 135, 170, 189, 200):
        (tmp_path / "scenes" / f"scene_{i:04d}").mkdir(parents=True)
    (tmp_path / "scenes" / "scene_12").mkdir()
    (tmp_path / "scenes" / "scene_0007.zip").write_bytes(b"")
    gr = G.GraspNetRoot(tmp_path)
    assert gr.scene_ids() == gr.scene_ids(None) == [0, 5, 99, 100, 135, 170, 189, 200]
    assert gr.scene_ids("train") == [0, 5, 99]
    assert gr.scene_ids("test") == [100, 135, 170, 189]
    assert gr.scene_ids("test_seen") == [100]
    assert gr.scene_ids("test_similar") == [135]
    assert gr.scene_ids("test_novel") == [170, 189]
    assert gr.cameras(0) == () and gr.ann_ids(0, "kinect") == []
