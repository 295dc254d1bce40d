"""MSGeoGrasp's grouping (jaxgrasp.models.msgeo): scale attention vs numpy, geometric features of a
plane and a sphere cap, padding and slot order, EconomicGrasp when both modules are off, and the
parameter counts of the Table III rows against the paper's."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxgrasp.models import EconomicHeads
from jaxgrasp.models import msgeo as MG

TOL = 1e-5


def _heads(ms=True, geo=True, c=16, m=12, seed=0):
    h = MG.MSGeoHeads(c, ms=ms, geo=geo, num_seeds=m, num_views=300, dropout=0.0, rngs=nnx.Rngs(seed))
    h.eval()
    return h


def _seeds(b=2, m=12, c=16, seed=0):
    """Seeds on a 4 x 3 grid of 8 mm pitch near z = 0.6 m (so several fall in each cylinder)."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(4), np.arange(3), indexing="ij"), -1).reshape(-1, 2)[:m] * 0.008
    xyz = np.concatenate([g, np.full((m, 1), 0.6)], -1)[None].repeat(b, 0) + rng.normal(0, 1e-3, (b, m, 3))
    feat = rng.normal(size=(b, m, c)).astype(np.float32)
    # view frames: approach = +z (camera forward), i.e. columns (x_local = z_cam, y_local = x_cam, z = y_cam)
    rot = np.broadcast_to(np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]], np.float32), (b, m, 3, 3)).copy()
    mask = np.ones((b, m), bool)
    mask[1, -2:] = False
    return jnp.asarray(feat), jnp.asarray(xyz, jnp.float32), jnp.asarray(mask), jnp.asarray(rot)


def test_scale_attention_weights_sum_to_one_and_match_numpy():
    h = _heads()
    rng = np.random.default_rng(1)
    f = rng.normal(size=(3, 5, 4, 256)).astype(np.float32)
    alpha, fused = MG.scale_fusion(jnp.asarray(f), h.scale_score)
    w1, b1 = np.asarray(h.scale_score.l1.kernel[...]), np.asarray(h.scale_score.l1.bias[...])
    w2, b2 = np.asarray(h.scale_score.l2.kernel[...]), np.asarray(h.scale_score.l2.bias[...])
    s = (np.maximum(f @ w1 + b1, 0) @ w2 + b2)[..., 0].astype(np.float64)
    a = np.exp(s - s.max(-1, keepdims=True))
    a /= a.sum(-1, keepdims=True)
    np.testing.assert_allclose(np.asarray(alpha), a, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(alpha).sum(-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(fused), np.einsum("...s,...sc->...c", a, f), rtol=1e-4, atol=1e-5)


def _numpy_geometry(p, r):
    q = p - p.mean(0)
    cov = q.T @ q / len(p) + 1e-8 * np.eye(3)
    lam, vec = np.linalg.eigh(cov)
    n = vec[:, 0] * (-1 if vec[0, 0] > 0 else 1)
    return n, lam[0] / lam.sum(), np.log1p(lam.sum() / r ** 2)


def test_geometric_features_of_a_plane_and_a_sphere_cap():
    rng = np.random.default_rng(2)
    radii = MG.MS_RADII
    # plane through the seed, tilted: normal n0 (view frame, n0_x < 0: facing the gripper)
    n0 = np.array([-0.8, 0.36, 0.48])
    n0 /= np.linalg.norm(n0)
    u = np.cross(n0, [0, 0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(n0, u)
    rels, masks, want = [], [], []
    for r, k in zip(radii, MG.MS_SAMPLES):
        ab = rng.uniform(-0.7 * r, 0.7 * r, (k, 2))
        p = ab[:, :1] * u + ab[:, 1:] * v
        rels.append(jnp.asarray(p[None], jnp.float32))
        masks.append(jnp.ones((1, k), bool))
        want.append(np.concatenate([*_numpy_geometry(p, r)[:1], _numpy_geometry(p, r)[1:]], axis=None))
    g = np.asarray(MG.geometric_features(rels, masks, radii))[0]
    np.testing.assert_allclose(g[:3], n0, atol=1e-3)  # the plane normal, sign rule n_x <= 0
    assert abs(g[3]) < 1e-4  # curvature of a plane ~ 0
    np.testing.assert_allclose(g, np.mean(want, axis=0), rtol=1e-3, atol=1e-4)  # eq. 4-10, averaged
    # sphere cap of radius R around the view axis: the normal at the cap's centre is radial
    big = 0.2
    rels, masks = [], []
    for r, k in zip(radii, MG.MS_SAMPLES):
        ab = rng.uniform(-0.7 * r, 0.7 * r, (k, 2))
        x = big - np.sqrt(big ** 2 - (ab ** 2).sum(1))  # cap bulging towards -x (the gripper)
        p = np.concatenate([x[:, None], ab], 1)
        rels.append(jnp.asarray(p[None], jnp.float32))
        masks.append(jnp.ones((1, k), bool))
    g = np.asarray(MG.geometric_features(rels, masks, radii))[0]
    np.testing.assert_allclose(g[:3], [-1.0, 0.0, 0.0], atol=2e-2)  # radial normal at the cap's apex
    assert g[3] > 0  # curved: lambda1 > 0


def test_padding_and_slot_order_do_not_change_outputs():
    h = _heads()
    feat, xyz, mask, rot = _seeds()
    groups = MG.group_multi_scale(xyz, mask, rot, radii=MG.MS_RADII, nsamples=MG.MS_SAMPLES, hmin=-0.02, hmax=0.04)
    counts = [np.asarray(s).sum(-1) for _, _, s in groups]
    assert all((c < k).any() for c, k in zip(counts, MG.MS_SAMPLES))  # some padding at every scale
    assert (counts[-1][np.asarray(mask)] > 1).all()  # the largest cylinder holds neighbours of every real seed
    rng = np.random.default_rng(3)

    def run(gs):
        fs = [h.encode_group(m1, m2, feat, xyz, mask, i, rel / r, slot_mask=s)
              for (i, rel, s), r, m1, m2 in zip(gs, MG.MS_RADII, h.mlp1, h.mlp2)]
        _, x = MG.scale_fusion(jnp.stack(fs, 2), h.scale_score)
        g = MG.geometric_features([rel for _, rel, _ in gs], [s for _, _, s in gs], MG.MS_RADII)
        return np.asarray(x), np.asarray(g)

    x0, g0 = run(groups)
    # garbage in the padded slots (indices and coordinates)
    garbage = []
    for i, rel, s in groups:
        gi = jnp.where(s, i, jnp.asarray(rng.integers(0, i.shape[1], i.shape), jnp.int32))
        gr = jnp.where(s[..., None], rel, jnp.asarray(rng.normal(size=rel.shape), jnp.float32))
        garbage.append((gi, gr, s))
    x1, g1 = run(garbage)
    np.testing.assert_allclose(x1, x0, rtol=TOL, atol=TOL)
    np.testing.assert_allclose(g1, g0, rtol=TOL, atol=TOL)
    # the same slots in another order (real and padded slots permuted together)
    perm = []
    for i, rel, s in groups:
        p = rng.permutation(i.shape[-1])
        perm.append((i[..., p], rel[..., p, :], s[..., p]))
    x2, g2 = run(perm)
    np.testing.assert_allclose(x2, x0, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(g2, g0, rtol=1e-4, atol=1e-5)
    # the module end to end gives the same features, masked seeds zero geometry
    x3, extra = h.group_features(feat, xyz, mask, rot)
    assert extra["scale_alpha"].shape == (2, 12, 4)
    np.testing.assert_allclose(np.asarray(extra["scale_alpha"]).sum(-1), 1.0, atol=1e-6)
    assert np.all(np.asarray(extra["geometry"])[1, -2:] == 0) and x3.shape == (2, 12, 256)


def test_both_modules_off_is_economicgrasp():
    feat, xyz, mask, rot = _seeds()
    a = MG.MSGeoHeads(16, ms=False, geo=False, num_seeds=12, dropout=0.0, rngs=nnx.Rngs(0))
    b = EconomicHeads(16, num_seeds=12, dropout=0.0, rngs=nnx.Rngs(0))
    a.eval()
    b.eval()
    xa, _ = a.group_features(feat, xyz, mask, rot)
    xb, _ = b.group_features(feat, xyz, mask, rot)
    np.testing.assert_array_equal(np.asarray(xa), np.asarray(xb))
    count = lambda m: sum(x.size for x in jax.tree.leaves(nnx.state(m, nnx.Param)))  # noqa: E731
    assert count(a) == count(b)
    with pytest.raises(ValueError, match="radii and nsamples"):
        MG.MSGeoHeads(16, radii=(0.01,), nsamples=(4, 8), rngs=nnx.Rngs(0))


def test_parameter_counts_of_the_table_iii_rows():
    """Full sizes: base = EconomicGrasp (15.76 M in the paper), +MS+Geo = 16.89 M (+7.18%); the
    differences are the per-scale MLPs (3 more pairs), the scale score g and the 261 -> 256 projection."""
    from jaxgrasp import config as config_lib
    from jaxgrasp import train as T

    def count(m):
        return sum(x.size for x in jax.tree.leaves(nnx.state(m, nnx.Param)))

    n = {}
    for row in ("base", "ms", "geo", "msgeo"):
        cfg = config_lib.load_config(f"{T.REPO}/configs/msgeograsp.py:{row}")
        n[row] = count(T.build_model(cfg).heads)
    c = 512
    mlp1 = (3 + c) * 256 + 256 + 2 * 256 + 256 * 256 + 256 + 2 * 256  # Linear+BN, Linear+BN
    mlp2 = 259 * 256 + 256 + 2 * 256 + 256 * 256 + 256 + 2 * 256
    score = 256 * 256 + 256 + 256 + 1
    proj = 261 * 256 + 256
    assert n["ms"] - n["base"] == 3 * (mlp1 + mlp2) + score
    assert n["geo"] - n["base"] == proj
    assert n["msgeo"] - n["base"] == 3 * (mlp1 + mlp2) + score + proj
    backbone = 14_646_816  # MinkUNet14D (tests/test_sparse_conv.py derives it from the layer list)
    base, full = backbone + n["base"], backbone + n["msgeo"]
    assert abs(base / 1e6 - 15.76) < 0.015 and abs(full / 1e6 - 16.89) < 0.015, (base, full)
    assert abs(100 * (full / base - 1) - 7.18) < 0.05, (base, full)


def test_group_width_sets_every_grouped_encoder_layer():
    """``model.group_width`` W replaces EconomicGrasp's 256 in the grouped-feature encoder and in
    every MSGeoGrasp addition: the Table III deltas follow the same formula with W for 256."""
    from jaxgrasp import config as config_lib
    from jaxgrasp import train as T

    def count(m):
        return sum(x.size for x in jax.tree.leaves(nnx.state(m, nnx.Param)))

    w = 48
    n = {}
    for row in ("base", "msgeo"):
        cfg = config_lib.load_config(f"{T.REPO}/configs/msgeograsp.py:{row}-small")
        cfg.model.group_width = w
        heads = T.build_model(cfg).heads
        assert (heads.mlp1 if row == "base" else heads.mlp1[0]).layers[-1].out_features == w
        n[row] = count(heads)
    c = int(cfg.model.feature_dim)
    mlp1 = (3 + c) * w + w + 2 * w + w * w + w + 2 * w
    mlp2 = (w + 3) * w + w + 2 * w + w * w + w + 2 * w
    score = w * w + w + w + 1
    proj = (w + 5) * w + w
    assert n["msgeo"] - n["base"] == 3 * (mlp1 + mlp2) + score + proj


def test_msgeograsp_is_the_default_training_config():
    """``python -m jaxgrasp.train`` without --config trains MSGeoGrasp (both modules on)."""
    from jaxgrasp import config as config_lib
    from jaxgrasp import train as T

    cfg = config_lib.load_config(T.DEFAULT_CONFIG)
    assert cfg.model.name == "msgeograsp" and cfg.model.ms and cfg.model.geo
    assert isinstance(T.build_model(cfg).heads, MG.MSGeoHeads)


def _bench(stem: str):
    """bench/<stem>.py, loaded from its file (bench/ is not a package)."""
    import importlib.util
    import pathlib
    import sys

    name = f"_bench_{stem}_for_tests"
    if name not in sys.modules:
        path = pathlib.Path(__file__).resolve().parents[1] / "bench" / f"{stem}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules[name])
    return sys.modules[name]


def test_table3_ordering_checks_and_the_stage2_control(tmp_path):
    """bench/table3.py: the paper's orderings on AP (all) with signed differences in AP x100; a
    missing row is named; the msft control (stage 2 without Geo) adds the equal-training check only
    when trained; the rows come from t3-<set>-<row>/ folders holding a dump (a set name may hold '-')."""
    t3 = _bench("table3")
    lines = t3.ordering({"base": 0.50, "ms": 0.56, "geo": 0.48, "msgeo": 0.62})
    assert lines == ["+MS+Geo (MSGeoGrasp) >= +MS: +6.00 AP", "+MS >= base (EconomicGrasp): +6.00 AP",
                     "+Geo < base (EconomicGrasp): -2.00 AP", "+MS+Geo (MSGeoGrasp) >= base (EconomicGrasp): +12.00 AP"]
    lines = t3.ordering({"base": 0.50, "ms": 0.56, "msgeo": 0.55, "msft": 0.575})
    assert lines[1:3] == ["+MS >= base (EconomicGrasp): +6.00 AP",
                          "+Geo vs base (EconomicGrasp): not measured (geo missing)"]
    assert lines[0] == "+MS+Geo (MSGeoGrasp) < +MS: -1.00 AP"
    assert lines[-1] == "+MS+Geo (MSGeoGrasp) < +MS, stage 2 without Geo (control): -2.50 AP"
    for row in ("base", "msft"):
        (tmp_path / f"t3-medium_clean-{row}" / "dump").mkdir(parents=True)
    (tmp_path / "t3-medium-ms").mkdir()  # no dump: not a row
    (tmp_path / "t3-medium-other" / "dump").mkdir(parents=True)  # not a row name
    (tmp_path / "t3-medium-base+x" / "dump").mkdir(parents=True)  # a seed must be a number
    (tmp_path / "t3-medium-geo+2" / "dump").mkdir(parents=True)  # geo again with seed 2
    assert set(t3._row_dirs([tmp_path])) == {("medium_clean", "base"), ("medium_clean", "msft"), ("medium", "geo+2")}
    # gpu_figures' lanes send one t3-<set>.tgz of t3-<set>-<row>/ folders, each with the dump as dump.tgz
    import os
    import tarfile

    src, res = tmp_path / "src", tmp_path / "res"
    (src / "dump" / "scene_0100" / "realsense").mkdir(parents=True)
    (src / "dump" / "scene_0100" / "realsense" / "0000.npy").write_bytes(b"x")
    (src / "t3-medium-geo").mkdir()
    with tarfile.open(src / "t3-medium-geo" / "dump.tgz", "w:gz") as tar:
        tar.add(src / "dump", arcname="dump")
    res.mkdir()
    with tarfile.open(res / "t3-medium.tgz", "w:gz") as tar:
        tar.add(src / "t3-medium-geo", arcname="t3-medium-geo")
    assert t3._row_dirs([res]) == {("medium", "geo"): res / "t3-medium-geo"}
    got = res / "t3-medium-geo" / "dump" / "scene_0100" / "realsense" / "0000.npy"
    assert got.read_bytes() == b"x"
    (res / "t3-medium-geo" / "ap.json").write_text("{}")  # a cached score of that dump
    t3._row_dirs([res])  # the same tar again: nothing redone
    assert (res / "t3-medium-geo" / "ap.json").is_file()
    # a later call's tar with a completed dump: unpacked over the old one, the cached score dropped
    (src / "dump" / "scene_0100" / "realsense" / "0000.npy").write_bytes(b"y")
    (src / "t3-medium-geo" / "dump.tgz").unlink()
    with tarfile.open(src / "t3-medium-geo" / "dump.tgz", "w:gz") as tar:
        tar.add(src / "dump", arcname="dump")
    os.utime(src / "t3-medium-geo" / "dump.tgz", ns=(10**18, 10**18))  # another mtime whatever the clock
    with tarfile.open(res / "t3-medium.tgz", "w:gz") as tar:
        tar.add(src / "t3-medium-geo", arcname="t3-medium-geo")
    t3._row_dirs([res])
    assert got.read_bytes() == b"y" and not (res / "t3-medium-geo" / "ap.json").exists()


def test_scene_fingerprint_sees_poses_not_mat_header_times(tmp_path):
    """bench/scene_fingerprint.py: two roots equal but for the MAT header's creation time and the depth bytes
    compare equal in poses (depth noted apart); a moved object, a missing scene or another mesh is a difference."""
    import shutil

    import scipy.io as sio

    fp = _bench("scene_fingerprint")

    def make(root, pose_x=0.1, depth=b"\x89PNG-a"):
        cam = root / "scenes" / "scene_0100" / "realsense"
        (cam / "meta").mkdir(parents=True)
        (cam / "depth").mkdir()
        (root / "scenes" / "scene_0100" / "object_id_list.txt").write_text("3\n7\n")
        np.save(cam / "camera_poses.npy", np.eye(4)[None].repeat(2, 0))
        poses = np.zeros((3, 4, 2))
        poses[0, 3, 0] = pose_x
        sio.savemat(cam / "meta" / "0000.mat", {"poses": poses, "cls_indexes": np.array([[4, 8]])})
        (cam / "depth" / "0000.png").write_bytes(depth)
        for o in (3, 7):
            (root / "models" / f"{o:03d}").mkdir(parents=True)
            (root / "models" / f"{o:03d}" / "nontextured.ply").write_bytes(b"ply %d" % o)

    make(tmp_path / "a")
    make(tmp_path / "b", depth=b"\x89PNG-b")
    mat = tmp_path / "b" / "scenes" / "scene_0100" / "realsense" / "meta" / "0000.mat"
    raw = bytearray(mat.read_bytes())
    raw[40:60] = b"Mon Jan  1 00:00:00 "  # another creation time in the text header
    mat.write_bytes(bytes(raw))
    a = fp.root_fingerprint(tmp_path / "a", [100, 101])
    b = fp.root_fingerprint(tmp_path / "b", [100, 101])
    assert a["missing"] == [101] and fp.compare(a, b) == []
    assert a["scenes"]["100"]["depth"] != b["scenes"]["100"]["depth"]
    make(tmp_path / "c", pose_x=0.1 + 1e-7)
    c = fp.root_fingerprint(tmp_path / "c", [100])
    assert fp.compare(a, c) == ["scene 100: poses differ"]
    (tmp_path / "c" / "models" / "007" / "nontextured.ply").write_bytes(b"ply other")
    assert fp.compare(c, fp.root_fingerprint(tmp_path / "c", [100]))[-1] == "models differ"
    shutil.rmtree(tmp_path / "b" / "scenes" / "scene_0100")
    assert fp.compare(a, {"scenes": {}, "models": a["models"], "missing": [100]}) == ["scene 100: only in A"]
    with pytest.raises(FileNotFoundError, match="no scenes/ folder"):
        fp.root_fingerprint(tmp_path / "b" / "models", [100])


def test_scene_fingerprint_distances_say_how_far_two_sets_are(tmp_path):
    """bench/scene_fingerprint.py's numbers: an object moved by 2 mm and turned by 3 deg about z, a camera moved
    by 0.5 mm and a mesh grown by 1 mm along x come out as those sizes; identical sets as zeros."""
    import scipy.io as sio
    import trimesh

    fp = _bench("scene_fingerprint")

    def make(root, dx=0.0, deg=0.0, cam_dx=0.0, grow=0.0):
        cam = root / "scenes" / "scene_0100" / "realsense"
        (cam / "meta").mkdir(parents=True)
        (root / "scenes" / "scene_0100" / "object_id_list.txt").write_text("3\n7\n")
        cp = np.eye(4)[None].repeat(3, 0)
        cp[2, 0, 3] += cam_dx
        np.save(cam / "camera_poses.npy", cp)
        poses = np.zeros((3, 4, 2), np.float32)
        poses[:, :3, 0] = poses[:, :3, 1] = np.eye(3)
        poses[:, 3, 0] = (0.1, 0.0, 0.6)
        poses[:, 3, 1] = (0.0, 0.1, 0.6)
        c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        poses[:, :3, 1] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        poses[0, 3, 0] += dx
        sio.savemat(cam / "meta" / "0000.mat", {"poses": poses, "cls_indexes": np.array([[4, 8]])})
        for o, ext in ((3, 0.05), (7, 0.04)):
            (root / "models" / f"{o:03d}").mkdir(parents=True)
            size = (ext + (grow if o == 7 else 0.0), ext, ext)
            trimesh.creation.box(extents=size).export(root / "models" / f"{o:03d}" / "nontextured.ply")

    make(tmp_path / "a")
    make(tmp_path / "b", dx=0.002, deg=3.0, cam_dx=0.0005, grow=0.001)
    a = fp.root_fingerprint(tmp_path / "a", [100])
    b = fp.root_fingerprint(tmp_path / "b", [100])
    assert a["model_stats"]["3"]["n"] == 8 and a["model_stats"]["7"]["hi"][0] == pytest.approx(0.02)
    d = fp.distances(a, b)
    t_mm, r_deg = d["objects"]["100"]
    assert t_mm == pytest.approx(2.0, abs=1e-3) and r_deg == pytest.approx(3.0, abs=1e-3)
    assert d["cameras"]["100"] == pytest.approx(0.5, abs=1e-6)
    assert set(d["models"]) == {"7"} and d["models"]["7"][:2] == (8, 8)
    assert d["models"]["7"][2] == pytest.approx(0.5, abs=1e-5)  # 0.5 mm at each end (float32 PLY)
    z = fp.distances(a, fp.root_fingerprint(tmp_path / "a", [100]))
    assert z["objects"]["100"] == (0.0, 0.0) and z["models"] == {} and z["cameras"]["100"] == 0.0
    assert fp.compare(a, b) == ["scene 100: poses differ", "models differ"]


def test_table3_prefers_the_gpu_machines_scores(tmp_path, capsys):
    """bench/table3.py: a row's ap_gpu.json newer than its dump.tgz is its score (no --root needed); one older
    than the dump.tgz scored another dump and is dropped, and then the row needs a --root."""
    import json
    import os
    import tarfile

    t3 = _bench("table3")

    def result(ap):
        splits = {k: {"AP": ap, "AP_0.8": ap + 0.1, "AP_0.4": ap - 0.1} for k in ("seen", "similar", "novel", "all")}
        return {"splits": splits, "scenes": {}}

    res = tmp_path / "res"
    for row, ap, stale in (("base", 0.51, False), ("ms", 0.56, True)):
        d = res / f"t3-medium-{row}"
        (d / "dump").mkdir(parents=True)
        with tarfile.open(d / "dump.tgz", "w:gz") as tar:
            tar.add(d / "dump", arcname="dump")
        (d / "ap_gpu.json").write_text(json.dumps(result(ap)))
        t_dump, t_ap = (2 * 10**18, 10**18) if stale else (10**18, 2 * 10**18)
        os.utime(d / "dump.tgz", ns=(t_dump, t_dump))
        os.utime(d / "ap_gpu.json", ns=(t_ap, t_ap))
    assert t3.main(["--results", str(res)]) == 2  # ms has no valid GPU score and no root is given
    assert "without ap_gpu.json (ms)" in capsys.readouterr().err
    assert not (res / "t3-medium-ms" / "ap_gpu.json").exists()
    import shutil

    shutil.rmtree(res / "t3-medium-ms")
    assert t3.main(["--results", str(res)]) == 0
    out = capsys.readouterr().out
    assert "| base (EconomicGrasp) | 51.00 | 51.00 | 51.00 | 51.00 | 61.00 | 41.00 |" in out
    assert "scored on the GPU machine's scenes (ap_gpu.json): base; here on -: none" in out
    with pytest.raises(ValueError, match="expected splits.all.AP"):
        (res / "t3-medium-base" / "ap_gpu.json").write_text("{}")
        os.utime(res / "t3-medium-base" / "ap_gpu.json", ns=(3 * 10**18, 3 * 10**18))
        t3.main(["--results", str(res)])
