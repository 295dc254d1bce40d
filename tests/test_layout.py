"""jaxgrasp.data.layout: paths and numbering of the real dataset, the root /
manifest rules, the writer's files in the exact form the reference tools read
them (graspnetAPI's xmlReader, graspnet-baseline's loadmat / PIL-style reads,
emulated here without importing them), resume, atomic writes, bad input."""

import json
import os
import pathlib
import struct
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest
import scipy.io
from scipy.spatial.transform import Rotation

from jaxgrasp import camera as C
from jaxgrasp.data import layout as L
from jaxgrasp.data import objects as O
from jaxgrasp.data import sdf as S

_POSE_F32_ATOL = 1e-7  # m / unit rotation entries: float64 poses stored as float32 (|t| < 1 m)
_XML_ATOL = 1e-7  # 8 decimals in the xml


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def rigid(rng, n=None, t_scale=0.3):
    shape = () if n is None else (n,)
    R = Rotation.random(int(np.prod(shape)) or 1, random_state=rng).as_matrix().reshape(*shape, 3, 3)
    T = np.zeros((*shape, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = rng.uniform(-t_scale, t_scale, (*shape, 3))
    T[..., 3, 3] = 1.0
    return T


def camera_poses(rng, v):
    p = rigid(rng, v)
    p[0] = np.eye(4)
    return p


def frame_inputs(rng, ids, h=12, w=16):
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.integers(1, 3000, (h, w)).astype(np.uint16)
    depth[0, 0] = 0
    label = np.zeros((h, w), np.uint8)
    for k, i in enumerate(ids):
        label[k + 1, :] = i + 1
    poses = rigid(rng, len(ids))
    return dict(rgb=rgb, depth_mm=depth, label=label, object_ids=np.asarray(ids), poses_cam=poses,
                K=C.intrinsics_preset("realsense", w, h).matrix())


def png_header(path):
    """(width, height, bit depth, colour type) from the PNG IHDR chunk."""
    b = pathlib.Path(path).read_bytes()[:32]
    assert b[:8] == b"\x89PNG\r\n\x1a\n" and b[12:16] == b"IHDR"
    w, h = struct.unpack(">II", b[16:24])
    return w, h, b[24], b[25]


def xml_reader_poses(path):
    """graspnetAPI's xmlReader.getposevectorlist + parse_posevector, in scipy:
    positional children, quaternion 'w x y z' -> static xyz Euler angles in
    degrees (transforms3d quat2euler, 'sxyz') -> euler2mat."""
    top = ET.parse(str(path)).getroot()
    ids, poses = [], []
    for i in range(len(top)):
        obj_id = int(top[i][0].text)
        t = [float(x) for x in top[i][3].text.split()]
        w, x, y, z = (float(v) for v in top[i][4].text.split())
        deg = Rotation.from_quat([x, y, z, w]).as_euler("xyz", degrees=True)  # 'sxyz' = extrinsic xyz
        m = np.zeros((4, 4), np.float32)
        m[:3, :3] = Rotation.from_euler("xyz", deg / 180.0 * np.pi).as_matrix()
        m[:3, 3] = t
        m[3, 3] = 1
        ids.append(obj_id)
        poses.append(m)
    return ids, np.asarray(poses)


def quat_to_matrix(q):
    """Hamilton (w, x, y, z) -> R, written out (independent of scipy)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@pytest.fixture
def scene(tmp_path):
    """A root with scene 101's static files for realsense (3 objects, 2 views)."""
    rng = np.random.default_rng(0)
    ids = [7, 0, 42]
    L.write_scene_static(tmp_path, 101, ids, "realsense", camera_poses(rng, 2), rigid(rng),
                         C.intrinsics_preset("realsense", 16, 12).matrix())
    return tmp_path, ids, rng


# ---------------------------------------------------------------------------
# numbering and paths
# ---------------------------------------------------------------------------


def test_split_numbering_matches_the_real_dataset():
    assert [L.scene_id_for(s, 0) for s in ("train", "test_seen", "test_similar", "test_novel")] == [0, 100, 130, 160]
    assert L.scene_id_for("train", 99) == 99 and L.scene_id_for("test_novel", 29) == 189
    assert list(L.SPLITS["test"]) == list(range(100, 190)) and list(L.SPLITS["all"]) == list(range(190))
    assert [L.split_of(i) for i in (0, 99, 100, 129, 130, 159, 160, 189, 190)] == [
        "train", "train", "test_seen", "test_seen", "test_similar", "test_similar", "test_novel", "test_novel", None]
    assert L.NUM_VIEWS == 256 and L.CAMERAS == ("realsense", "kinect")
    with pytest.raises(ValueError, match=r"\[0, 99\]"):
        L.scene_id_for("train", 100)
    with pytest.raises(ValueError, match=r"\[0, 29\]"):
        L.scene_id_for("test_seen", 30)
    with pytest.raises(ValueError, match="split"):
        L.scene_id_for("test", 0)
    with pytest.raises(TypeError):
        L.scene_id_for("train", True)
    with pytest.raises(TypeError):
        L.scene_id_for("train", 1.0)


def test_paths_are_the_real_dataset_paths(tmp_path):
    r = tmp_path
    assert L.scene_dir(r, 7) == r / "scenes" / "scene_0007"
    assert L.frame_path(r, 101, "kinect", "meta", 7) == r / "scenes/scene_0101/kinect/meta/0007.mat"
    assert L.frame_path(r, 0, "realsense", "annotations", 255) == r / "scenes/scene_0000/realsense/annotations/0255.xml"
    assert L.frame_path(r, 0, "realsense", "rect", 3) == r / "scenes/scene_0000/realsense/rect/0003.npy"
    assert {k: p.relative_to(r).as_posix() for k, p in L.frame_paths(r, 5, "kinect", 12).items()} == {
        "rgb": "scenes/scene_0005/kinect/rgb/0012.png", "depth": "scenes/scene_0005/kinect/depth/0012.png",
        "label": "scenes/scene_0005/kinect/label/0012.png", "meta": "scenes/scene_0005/kinect/meta/0012.mat",
        "annotations": "scenes/scene_0005/kinect/annotations/0012.xml"}
    assert L.camera_poses_path(r, 3, "kinect") == r / "scenes/scene_0003/kinect/camera_poses.npy"
    assert L.cam0_wrt_table_path(r, 3, "kinect") == r / "scenes/scene_0003/kinect/cam0_wrt_table.npy"
    assert L.camK_path(r, 3, "realsense") == r / "scenes/scene_0003/realsense/camK.npy"
    assert L.object_id_list_path(r, 3) == r / "scenes/scene_0003/object_id_list.txt"
    assert L.rs_wrt_kn_path(r, 3) == r / "scenes/scene_0003/rs_wrt_kn.npy"
    assert L.model_path(r, 5, "textured.sdf") == r / "models/005/textured.sdf"
    assert L.grasp_label_path(r, 87) == r / "grasp_label/087_labels.npz"
    assert L.collision_label_path(r, 160) == r / "collision_label/scene_0160/collision_labels.npz"
    assert L.dex_model_path(r, 1) == r / "dex_models/001.pkl"
    for bad in (lambda: L.camera_dir(r, 0, "Kinect"), lambda: L.frame_path(r, 0, "kinect", "depths", 0),
                lambda: L.frame_path(r, 0, "kinect", "rgb", 10000), lambda: L.model_dir(r, 1000),
                lambda: L.scene_dir(r, -1), lambda: L.model_path(r, 0, "model.ply")):
        with pytest.raises(ValueError):
            bad()


# ---------------------------------------------------------------------------
# root and manifest
# ---------------------------------------------------------------------------


def test_prepare_root_creates_accepts_and_refuses(tmp_path):
    root = tmp_path / "a" / "b"
    man = {"seed": 3, "scenes": [0, 1], "sizes": (640, 360)}
    assert L.prepare_root(root, man) == root
    stored = json.loads(L.manifest_path(root).read_text())
    assert stored["manifest"] == {"seed": 3, "scenes": [0, 1], "sizes": [640, 360]}
    assert L.read_manifest(root) == stored["manifest"]
    (root / "scenes" / "scene_0000").mkdir(parents=True)
    (root / "notes.txt").write_text("mine")
    L.prepare_root(root, dict(man))  # same manifest: resume
    assert (root / "scenes" / "scene_0000").is_dir()
    with pytest.raises(ValueError, match=r"another manifest.*\['seed'\]"):
        L.prepare_root(root, {**man, "seed": 4})
    assert L.read_manifest(root)["seed"] == 3
    L.prepare_root(root, {**man, "seed": 4}, overwrite=True)
    assert L.read_manifest(root)["seed"] == 4
    assert not (root / "scenes").exists() and (root / "notes.txt").read_text() == "mine"

    foreign = tmp_path / "real"
    (foreign / "scenes").mkdir(parents=True)
    for ow in (False, True):
        with pytest.raises(ValueError, match="foreign folder.*scenes"):
            L.prepare_root(foreign, man, overwrite=ow)
    assert (foreign / "scenes").is_dir() and not L.manifest_path(foreign).exists()

    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ValueError, match="not a folder"):
        L.prepare_root(f, man)
    with pytest.raises(ValueError, match="cannot create"):
        L.prepare_root(f / "sub", man)
    with pytest.raises(TypeError, match="JSON"):
        L.prepare_root(tmp_path / "c", {"x": object()})
    with pytest.raises(TypeError, match="JSON"):
        L.prepare_root(tmp_path / "c", {"x": float("nan")})
    with pytest.raises(TypeError, match="dict"):
        L.prepare_root(tmp_path / "c", [1])

    bad = tmp_path / "bad"
    bad.mkdir()
    L.manifest_path(bad).write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        L.prepare_root(bad, man)
    L.prepare_root(bad, man, overwrite=True)
    assert L.read_manifest(bad) == json.loads(json.dumps(man))


def test_prepare_root_unwritable(tmp_path, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() != 0:  # root ignores permission bits
        ro.chmod(0o500)
        try:
            with pytest.raises(ValueError, match="not writable"):
                L.prepare_root(ro, {})
        finally:
            ro.chmod(0o700)

    def deny(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(L.tempfile, "mkstemp", deny)
    with pytest.raises(ValueError, match="not writable.*Permission denied"):
        L.prepare_root(ro, {})


# ---------------------------------------------------------------------------
# scene static files
# ---------------------------------------------------------------------------


def test_write_scene_static_files(tmp_path):
    rng = np.random.default_rng(1)
    ids = [3, 0, 17]
    poses = {c: camera_poses(rng, 4) for c in L.CAMERAS}
    table = {c: rigid(rng) for c in L.CAMERAS}
    K = {c: C.intrinsics_preset(c).matrix() for c in L.CAMERAS}
    out = L.write_scene_static(tmp_path, 12, ids, "realsense", poses["realsense"], table["realsense"], K["realsense"])
    assert "rs_wrt_kn.npy" not in out and not L.rs_wrt_kn_path(tmp_path, 12).exists()
    # object_id_list.txt exactly as graspnetAPI's getObjIds reads it
    text = L.object_id_list_path(tmp_path, 12).read_text()
    assert text == "3\n0\n17\n"
    with open(L.object_id_list_path(tmp_path, 12)) as f:
        assert [int(line.strip()) for line in f.readlines()] == ids
    cp = np.load(L.camera_poses_path(tmp_path, 12, "realsense"))
    assert cp.dtype == np.float32 and cp.shape == (4, 4, 4)
    np.testing.assert_allclose(cp, poses["realsense"], atol=_POSE_F32_ATOL)
    assert np.array_equal(cp[0], np.eye(4))
    t = np.load(L.cam0_wrt_table_path(tmp_path, 12, "realsense"))
    assert t.dtype == np.float32 and t.shape == (4, 4)
    k = np.load(L.camK_path(tmp_path, 12, "realsense"))
    assert k.dtype == np.float64 and np.array_equal(k, K["realsense"])
    assert (k[0, 0], k[1, 1], k[0, 2], k[1, 2]) == (927.17, 927.37, 651.32, 349.62)

    with pytest.raises(ValueError, match="4 realsense views, this call passes 3 kinect views"):
        L.write_scene_static(tmp_path, 12, ids, "kinect", poses["kinect"][:3], table["kinect"], K["kinect"])
    assert not L.camera_dir(tmp_path, 12, "kinect").exists()
    out = L.write_scene_static(tmp_path, 12, ids, "kinect", poses["kinect"], table["kinect"], K["kinect"])
    rel = np.load(out["rs_wrt_kn.npy"])
    assert rel.dtype == np.float32 and rel.shape == (4, 4, 4)
    for i in range(4):  # T_kinect_i_from_realsense_i
        want = np.linalg.inv(table["kinect"] @ poses["kinect"][i]) @ table["realsense"] @ poses["realsense"][i]
        np.testing.assert_allclose(rel[i], want, atol=1e-6)


def test_write_scene_static_resume_and_conflicts(tmp_path):
    rng = np.random.default_rng(2)
    args = ([1, 2], "kinect", camera_poses(rng, 3), rigid(rng), C.KINECT.matrix())
    out = L.write_scene_static(tmp_path, 0, *args)
    stamps = {k: p.stat().st_mtime_ns for k, p in out.items()}
    L.write_scene_static(tmp_path, 0, *args)  # same values: nothing rewritten
    assert {k: p.stat().st_mtime_ns for k, p in out.items()} == stamps
    with pytest.raises(ValueError, match=r"lists objects \[1, 2\]"):
        L.write_scene_static(tmp_path, 0, [2, 1], *args[1:])
    other = camera_poses(rng, 3)
    with pytest.raises(ValueError, match="camera_poses.npy already holds other values"):
        L.write_scene_static(tmp_path, 0, args[0], "kinect", other, *args[3:])
    L.write_scene_static(tmp_path, 0, [2, 1], "kinect", other, *args[3:], overwrite=True)
    assert L.object_id_list_path(tmp_path, 0).read_text() == "2\n1\n"
    np.testing.assert_allclose(np.load(out["camera_poses.npy"]), other, atol=_POSE_F32_ATOL)


def test_write_scene_static_bad_input(tmp_path):
    rng = np.random.default_rng(3)
    cp, tb, K = camera_poses(rng, 2), rigid(rng), C.KINECT.matrix()
    cases = [
        (ValueError, "distinct", dict(object_ids=[1, 1])),
        (ValueError, r"\[0, 254\]", dict(object_ids=[255])),
        (ValueError, r"\[0, 254\]", dict(object_ids=[-1])),
        (TypeError, "integer", dict(object_ids=[1.0])),
        (ValueError, "non-empty", dict(object_ids=[])),
        (ValueError, "camera", dict(camera="zed")),
        (ValueError, "identity", dict(camera_poses=rigid(rng, 2))),
        (ValueError, r"\(V, 4, 4\)", dict(camera_poses=np.eye(4))),
        (ValueError, "rigid", dict(camera_poses=np.stack([np.eye(4), np.diag([2.0, 1, 1, 1])]))),
        (ValueError, "rigid", dict(cam0_wrt_table=np.diag([1.0, 1, -1, 1]))),  # a reflection
        (ValueError, "finite", dict(cam0_wrt_table=np.full((4, 4), np.nan))),
        (ValueError, r"\(4, 4\)", dict(cam0_wrt_table=np.eye(3))),
        (TypeError, "floating", dict(cam0_wrt_table=np.eye(4, dtype=int))),
        (ValueError, "skew", dict(K=np.array([[500.0, 1, 10], [0, 500, 10], [0, 0, 1]]))),
        (ValueError, "3x3", dict(K=np.eye(4))),
    ]
    base = dict(object_ids=[1, 2], camera="kinect", camera_poses=cp, cam0_wrt_table=tb, K=K)
    for exc, match, change in cases:
        kw = {**base, **change}
        with pytest.raises(exc, match=match):
            L.write_scene_static(tmp_path, 0, kw["object_ids"], kw["camera"], kw["camera_poses"],
                                 kw["cam0_wrt_table"], kw["K"])
    assert not (tmp_path / "scenes").exists()  # nothing written by a rejected call


# ---------------------------------------------------------------------------
# frames
# ---------------------------------------------------------------------------


def test_write_frame_files_as_the_reference_tools_read_them(scene):
    root, ids, rng = scene
    inp = frame_inputs(rng, ids)
    paths = L.write_frame(root, 101, "realsense", 1, **inp, obj_names=["a", "b", "c"])
    assert set(paths) == set(L.FRAME_KINDS) and all(p.stat().st_size > 0 for p in paths.values())
    h, w = inp["depth_mm"].shape
    # PNG bit depths / colour types: RGB 8-bit (2), depth 16-bit gray (0), label 8-bit gray (0)
    assert png_header(paths["rgb"]) == (w, h, 8, 2)
    assert png_header(paths["depth"]) == (w, h, 16, 0)
    assert png_header(paths["label"]) == (w, h, 8, 0)
    # graspnetAPI loadRGB / loadDepth / loadMask
    assert np.array_equal(cv2.cvtColor(cv2.imread(str(paths["rgb"])), cv2.COLOR_BGR2RGB), inp["rgb"])
    d = cv2.imread(str(paths["depth"]), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and np.array_equal(d, inp["depth_mm"])
    assert np.array_equal(cv2.imread(str(paths["label"]), cv2.IMREAD_UNCHANGED), inp["label"])
    # graspnet-baseline: scio.loadmat(meta)
    meta = scipy.io.loadmat(str(paths["meta"]))
    assert {k for k in meta if not k.startswith("__")} == {"poses", "cls_indexes", "intrinsic_matrix", "factor_depth"}
    assert meta["poses"].dtype == np.float32 and meta["poses"].shape == (3, 4, 3)
    assert meta["cls_indexes"].dtype == np.int64 and meta["cls_indexes"].shape == (1, 3)
    assert meta["intrinsic_matrix"].dtype == np.float64 and meta["factor_depth"].shape == (1, 1)
    assert meta["factor_depth"][0, 0] == 1000.0
    obj_idxs = meta["cls_indexes"].flatten().astype(np.int32)
    assert obj_idxs.tolist() == [8, 1, 43]
    for i in range(3):
        np.testing.assert_allclose(meta["poses"][:, :, i], inp["poses_cam"][i, :3], atol=_POSE_F32_ATOL)
        assert np.array_equal(meta["poses"][:, :, i], inp["poses_cam"][i, :3].astype(np.float32))
    assert np.array_equal(meta["intrinsic_matrix"], inp["K"])
    # graspnetAPI xmlReader: positional children; poses agree with the meta
    top = ET.parse(str(paths["annotations"])).getroot()
    assert top.tag == "scene" and [o.tag for o in top] == ["obj"] * 3
    assert [[c.tag for c in o] for o in top] == [["obj_id", "obj_name", "obj_path", "pos_in_world", "ori_in_world"]] * 3
    assert [top[i][1].text for i in range(3)] == ["a", "b", "c"]
    x_ids, x_poses = xml_reader_poses(paths["annotations"])
    assert x_ids == ids  # 0-based, in object_id_list order
    for i in range(3):
        np.testing.assert_allclose(x_poses[i, :3], meta["poses"][:, :, i], atol=1e-6)
        q = [float(v) for v in top[i][4].text.split()]
        assert q[0] >= 0
        np.testing.assert_allclose(quat_to_matrix(q), inp["poses_cam"][i, :3, :3], atol=_XML_ATOL)
        np.testing.assert_allclose([float(v) for v in top[i][3].text.split()], inp["poses_cam"][i, :3, 3],
                                   atol=_XML_ATOL)


def test_single_object_meta_keeps_three_dims(tmp_path):
    rng = np.random.default_rng(4)
    inp = frame_inputs(rng, [5])
    L.write_scene_static(tmp_path, 0, [5], "kinect", camera_poses(rng, 1), rigid(rng), inp["K"])
    p = L.write_frame(tmp_path, 0, "kinect", 0, **inp)
    meta = scipy.io.loadmat(str(p["meta"]))
    assert meta["poses"].shape == (3, 4, 1) and meta["poses"][:, :, 0].shape == (3, 4)


def test_rotation_to_quaternion():
    rng = np.random.default_rng(5)
    R = Rotation.random(50, random_state=rng).as_matrix()
    special = np.array([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]),
                        [[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]])
    R = np.concatenate([R, special])
    q = L.rotation_to_quaternion(R)
    assert q.shape == (55, 4) and np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    for qi, Ri in zip(q, R):
        np.testing.assert_allclose(quat_to_matrix(qi), Ri, atol=1e-12)
    np.testing.assert_allclose(q[50], [1, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(q[54], [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], atol=1e-12)
    assert L.rotation_to_quaternion(R.reshape(5, 11, 3, 3)).shape == (5, 11, 4)
    with pytest.raises(ValueError):
        L.rotation_to_quaternion(np.eye(4))


def test_write_frame_bad_input(scene):
    root, ids, rng = scene
    good = frame_inputs(rng, ids)
    lab_bad = good["label"].copy()
    lab_bad[0, 1] = 2  # object id 1 is not in the scene
    poses_bad = good["poses_cam"].copy()
    poses_bad[1, :3, :3] *= 1.01
    cases = [
        (TypeError, "uint8", dict(rgb=good["rgb"].astype(np.float32))),
        (ValueError, r"\(H, W, 3\)", dict(rgb=good["rgb"][..., :2])),
        (TypeError, "uint16", dict(depth_mm=good["depth_mm"].astype(np.float32) / 1000)),
        (TypeError, "uint8", dict(label=good["label"].astype(np.uint16))),
        (ValueError, "same", dict(label=good["label"][:-1])),
        (ValueError, "every pixel is 0", dict(depth_mm=np.zeros_like(good["depth_mm"]))),
        (ValueError, r"values \[2\]", dict(label=lab_bad)),
        (ValueError, "rigid", dict(poses_cam=poses_bad)),
        (ValueError, r"\(3, 4, 4\)", dict(poses_cam=good["poses_cam"][:2])),
        (ValueError, "object list", dict(object_ids=np.asarray(ids[::-1]), label=np.zeros_like(good["label"]))),
        (ValueError, "obj_names", dict(obj_names=["a"])),
        (ValueError, "factor_depth", dict(factor_depth=0.0)),
        (ValueError, "skew", dict(K=np.ones((3, 3)))),
    ]
    for exc, match, change in cases:
        with pytest.raises(exc, match=match):
            L.write_frame(root, 101, "realsense", 0, **{**good, **change})
    with pytest.raises(ValueError, match="ann_id"):
        L.write_frame(root, 101, "realsense", 10000, **good)
    with pytest.raises(ValueError, match="write_scene_static"):
        L.write_frame(root, 102, "realsense", 0, **good)
    with pytest.raises(ValueError, match="holds 2 views, got ann_id 2"):
        L.write_frame(root, 101, "realsense", 2, **good)
    with pytest.raises(ValueError, match="expected the camera matrix of .*camK.npy"):
        L.write_frame(root, 101, "realsense", 0, **{**good, "K": C.intrinsics_preset("kinect", 16, 12).matrix()})
    assert not (L.camera_dir(root, 101, "realsense") / "rgb").exists()


def test_failed_writes_leave_no_partial_file(scene, monkeypatch):
    root, ids, rng = scene
    inp = frame_inputs(rng, ids)
    paths = L.write_frame(root, 101, "realsense", 0, **inp)
    before = {k: p.read_bytes() for k, p in paths.items()}

    def broken_savemat(fh, *a, **k):
        fh.write(b"MATLAB 5.0 half a file")
        raise OSError("disk full")

    monkeypatch.setattr(L.scipy.io, "savemat", broken_savemat)
    inp2 = frame_inputs(np.random.default_rng(9), ids)
    with pytest.raises(OSError, match="disk full"):
        L.write_frame(root, 101, "realsense", 0, **inp2)
    assert paths["meta"].read_bytes() == before["meta"]  # old file intact
    with pytest.raises(OSError, match="disk full"):
        L.write_frame(root, 101, "realsense", 1, **inp2)
    assert not L.frame_path(root, 101, "realsense", "meta", 1).exists()
    for kind in L.FRAME_KINDS:  # no temporary files left behind
        names = os.listdir(L.camera_dir(root, 101, "realsense") / kind)
        assert sorted(names) == sorted({f"0000{L.FRAME_KINDS[kind]}"} | ({f"0001{L.FRAME_KINDS[kind]}"}
                                                                           if kind in ("rgb", "depth", "label") else set()))
    assert not L.scene_complete(root, 101, ["realsense"], num_views=2)
    assert L.missing_frames(root, 101, "realsense", 2) == [1]


# ---------------------------------------------------------------------------
# resume
# ---------------------------------------------------------------------------


def test_scene_complete_and_missing_frames(scene):
    root, ids, rng = scene
    assert not L.scene_complete(root, 101, ["realsense"], 2)
    assert L.missing_frames(root, 101, "realsense", 2) == [0, 1]
    for a in range(2):
        L.write_frame(root, 101, "realsense", a, **frame_inputs(rng, ids))
    assert L.scene_complete(root, 101, ["realsense"], 2)
    assert L.scene_complete(root, 101, "realsense", 2)
    assert not L.scene_complete(root, 101, ["realsense"], 3)  # no frame 2
    assert not L.scene_complete(root, 101, ["realsense"], 1)  # camera_poses.npy holds 2 views, not 1
    assert not L.scene_complete(root, 101, L.CAMERAS, 2)  # no kinect, no rs_wrt_kn.npy
    assert not L.scene_complete(root, 100, ["realsense"], 2)
    xml = L.frame_path(root, 101, "realsense", "annotations", 1)
    xml.write_bytes(b"")
    assert not L.scene_complete(root, 101, ["realsense"], 2)
    assert L.missing_frames(root, 101, "realsense", 2) == [1]
    xml.unlink()
    assert L.missing_frames(root, 101, "realsense", 2) == [1]
    L.camK_path(root, 101, "realsense").unlink()
    assert not L.scene_complete(root, 101, ["realsense"], 1)
    with pytest.raises(ValueError):
        L.scene_complete(root, 101, ["zed"], 2)
    with pytest.raises(ValueError):
        L.scene_complete(root, 101, [], 2)


def box_object():
    return O.make_object(O.ObjectSpec("box", {"size": 0.1, "ratio_y": 0.6, "ratio_z": 0.4}))


def test_write_model_resume_and_sdf(tmp_path):
    obj = box_object()
    kw = dict(sdf_voxel=0.01, sdf_padding=0.02)
    out = L.write_model(tmp_path, 3, obj, **kw)
    assert set(out) == set(L.MODEL_FILES) and all(p.parent == tmp_path / "models" / "003" for p in out.values())
    assert L.model_complete(tmp_path, 3, obj) == {n: True for n in L.MODEL_FILES}
    sdf = S.read_sdf(out["textured.sdf"])
    assert sdf.voxel_size == 0.01
    np.testing.assert_allclose(sdf.origin, obj.bounds[0] - 0.02, atol=0.01)
    assert sdf.values.min() < 0 < sdf.values.max()
    stamps = {n: p.stat().st_mtime_ns for n, p in out.items()}
    L.write_model(tmp_path, 3, obj, **kw)  # complete: skipped
    assert {n: p.stat().st_mtime_ns for n, p in out.items()} == stamps
    out["textured.sdf"].unlink()
    assert L.model_complete(tmp_path, 3, obj)["textured.sdf"] is False
    L.write_model(tmp_path, 3, obj, **kw)  # only the SDF is recomputed
    assert out["textured.sdf"].stat().st_size > 0
    assert out["nontextured.ply"].stat().st_mtime_ns == stamps["nontextured.ply"]
    with open(out["textured.sdf"], "r+b") as fh:  # truncated SDF (not written by jaxgrasp) is redone
        fh.truncate(40)
    assert L.model_complete(tmp_path, 3)["textured.sdf"] is False
    other = O.make_object(O.ObjectSpec("cylinder", {k: (lo + hi) / 2 for k, (lo, hi) in
                                                    O.param_ranges("cylinder").items()}))
    with pytest.raises(ValueError, match="another object"):
        L.write_model(tmp_path, 3, other, **kw)
    with pytest.raises(ValueError, match=r"\[0, 999\]"):
        L.write_model(tmp_path, 1000, obj, **kw)
    with pytest.raises(TypeError, match="ObjectMesh"):
        L.write_model(tmp_path, 4, "box", **kw)


def test_quaternion_to_rotation_equals_scipys_and_inverts_rotation_to_quaternion():
    """read_annotations' quaternion -> matrix (plain numpy, used by the loader threads instead of scipy) against
    scipy's Rotation on random and unnormalised quaternions, the identity and w < 0; and the round trip with
    rotation_to_quaternion."""
    rng = np.random.default_rng(7)
    q = rng.normal(size=(200, 4)) * rng.uniform(0.1, 10.0, (200, 1))
    q = np.concatenate([q, [[1, 0, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1e-3]]])
    r = L.quaternion_to_rotation(q)
    np.testing.assert_allclose(r, Rotation.from_quat(q, scalar_first=True).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    np.testing.assert_allclose(L.quaternion_to_rotation(L.rotation_to_quaternion(r)), r, atol=1e-12)
    assert L.quaternion_to_rotation(q.reshape(-1, 1, 4)).shape == (len(q), 1, 3, 3)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        L.quaternion_to_rotation(np.zeros((3, 3)))

