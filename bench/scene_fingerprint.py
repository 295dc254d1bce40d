"""Fingerprints of a GraspNet-layout root's scenes, to check that two machines made the same set.

Table III's rows are trained and detected on the GPU machine and scored here on test scenes regenerated on this
machine (``bench/table3.py``). That is valid only if both machines made the same scenes: the same objects at the
same poses, seen from the same cameras, with the same meshes. Depth images may legitimately differ in their last
bits between ray-casting engines (embreex there, open3d here); they change what a detector sees, not how its
grasps are scored, so they get their own hash.

    python bench/scene_fingerprint.py ROOT [--scenes 100-189] [--out F.json]   # one root
    python bench/scene_fingerprint.py --compare A.json B.json                   # 0: same poses; 1: not (listed)

Per scene: ``poses`` = SHA-256 of ``object_id_list.txt``, each camera's ``camera_poses.npy``,
``cam0_wrt_table.npy``, ``camK.npy``, its ``annotations/*.xml`` and the arrays of its ``meta/*.mat`` (loaded, so
the MAT header's creation time is left out); ``depth`` = SHA-256 of its ``depth/*.png`` bytes. ``models`` = one
SHA-256 over the ``nontextured.ply`` of the objects those scenes hold.

A hash says only whether two sets are equal. To say how far apart they are, the fingerprint also keeps numbers:
per scene ``frame0`` = the first camera's (sorted by name) frame-0 object poses (``meta/0000.mat``: ids, camera
frame, metres) and its ``camera_poses.npy``; per object ``model_stats`` = the vertex count and bounding box of
``nontextured.ply`` (metres). ``--compare`` then prints the largest object translation (mm) and rotation (deg)
difference between the two sets, the largest camera pose difference, and the models whose vertex count or
bounding box differ (by how much).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pathlib
import sys
from typing import Any, Sequence

import numpy as np


def _update_arrays(h, mat: pathlib.Path) -> None:
    import scipy.io as sio

    try:
        d = sio.loadmat(mat)
    except Exception as e:  # a corrupt file is a difference, named
        raise ValueError(f"{mat}: not a readable MAT file ({e})") from e
    for k in sorted(x for x in d if not x.startswith("__")):
        a = np.ascontiguousarray(d[k])
        h.update(k.encode() + str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())


def _frame0(scene: pathlib.Path) -> dict[str, Any] | None:
    """The first camera's frame-0 object poses and camera poses (module docstring), or None without meta."""
    import scipy.io as sio

    for cam in sorted(p for p in scene.iterdir() if p.is_dir()):
        mat = cam / "meta" / "0000.mat"
        if not mat.is_file():
            continue
        d = sio.loadmat(mat)
        if "poses" not in d or "cls_indexes" not in d:
            raise ValueError(f"{mat}: expected 'poses' (3, 4, n) and 'cls_indexes' (1, n), got keys "
                             f"{sorted(k for k in d if not k.startswith('__'))}")
        poses = np.asarray(d["poses"], np.float64).reshape(3, 4, -1)
        ids = np.asarray(d["cls_indexes"]).reshape(-1).astype(int)
        if ids.shape[0] != poses.shape[2]:
            raise ValueError(f"{mat}: {ids.shape[0]} cls_indexes for {poses.shape[2]} poses")
        cp = cam / "camera_poses.npy"
        return {"camera": cam.name, "ids": ids.tolist(), "poses": np.moveaxis(poses, 2, 0).tolist(),
                "camera_poses": np.load(cp).astype(np.float64).tolist() if cp.is_file() else None}
    return None


def _model_stats(ply: pathlib.Path) -> dict[str, Any] | None:
    """Vertex count and bounding box (metres) of a mesh file; None where it does not read as a mesh."""
    import trimesh

    try:
        v = np.asarray(trimesh.load(ply, force="mesh", process=False).vertices, np.float64)
    except Exception:  # an unreadable mesh: its hash still differs; no numbers
        return None
    if v.ndim != 2 or v.shape[0] == 0:
        return None
    return {"n": int(v.shape[0]), "lo": v.min(0).tolist(), "hi": v.max(0).tolist()}


def scene_fingerprint(scene: pathlib.Path) -> dict[str, Any]:
    """{"poses": hex, "depth": hex, "frame0": numbers or None} of one ``scenes/scene_%04d`` folder (module
    docstring)."""
    ids = scene / "object_id_list.txt"
    if not ids.is_file():
        raise FileNotFoundError(f"{scene}: no object_id_list.txt (expected a GraspNet scene folder)")
    hp, hd = hashlib.sha256(), hashlib.sha256()
    hp.update(ids.read_bytes())
    for cam in sorted(p for p in scene.iterdir() if p.is_dir()):
        hp.update(cam.name.encode())
        for name in ("camera_poses.npy", "cam0_wrt_table.npy", "camK.npy"):
            f = cam / name
            if f.is_file():
                hp.update(name.encode() + np.load(f).tobytes())
        for f in sorted((cam / "annotations").glob("*.xml")):
            hp.update(f.name.encode() + f.read_bytes())
        for f in sorted((cam / "meta").glob("*.mat")):
            hp.update(f.name.encode())
            _update_arrays(hp, f)
        for f in sorted((cam / "depth").glob("*.png")):
            hd.update(cam.name.encode() + f.name.encode() + f.read_bytes())
    return {"poses": hp.hexdigest(), "depth": hd.hexdigest(), "frame0": _frame0(scene)}


def root_fingerprint(root: str | pathlib.Path, scenes: Sequence[int]) -> dict:
    """{"scenes": {id: scene_fingerprint}, "models": hex, "model_stats": {id: stats or None}, "missing": [ids]}
    over ``scenes`` of ``root``."""
    root = pathlib.Path(root)
    if not (root / "scenes").is_dir():
        raise FileNotFoundError(f"{root}: no scenes/ folder (expected a GraspNet-layout root)")
    out, missing, objects = {}, [], set()
    for s in scenes:
        d = root / "scenes" / f"scene_{s:04d}"
        if not d.is_dir():
            missing.append(int(s))
            continue
        out[str(s)] = scene_fingerprint(d)
        objects.update(int(x) for x in (d / "object_id_list.txt").read_text().split())
    hm, stats = hashlib.sha256(), {}
    for o in sorted(objects):
        f = root / "models" / f"{o:03d}" / "nontextured.ply"
        hm.update(f"{o:03d}".encode() + (f.read_bytes() if f.is_file() else b"<missing>"))
        stats[str(o)] = _model_stats(f) if f.is_file() else None
    return {"scenes": out, "models": hm.hexdigest(), "model_stats": stats, "missing": missing}


def _rot_deg(ra: np.ndarray, rb: np.ndarray) -> float:
    """Angle (deg) between two rotations, as 2 asin(|Ra - Rb|_F / sqrt(8)): well conditioned near 0, where
    arccos of the trace turns float32 round-off into ~0.01 deg."""
    f = float(np.linalg.norm(ra - rb)) / np.sqrt(8.0)
    return float(np.degrees(2.0 * np.arcsin(min(f, 1.0))))


def distances(a: dict, b: dict) -> dict[str, Any]:
    """How far apart two fingerprints' numbers are (see the module docstring).

    Returns {"objects": {scene: (max translation mm, max rotation deg)} over the objects both frame-0 poses hold
    (matched by id; an id in one only is listed in "unmatched"), "cameras": {scene: max |camera pose entry
    difference| in mm for the translation column}, "models": {id: (vertex count A, B, max bounding-box corner
    difference mm)} for the models whose numbers differ, "no_numbers": scenes or models without numbers}.
    """
    objs, cams, unmatched, none = {}, {}, [], []
    for s in sorted(set(a["scenes"]) & set(b["scenes"]), key=int):
        fa, fb = a["scenes"][s].get("frame0"), b["scenes"][s].get("frame0")
        if fa is None or fb is None or fa["camera"] != fb["camera"]:
            none.append(f"scene {s}")
            continue
        pb = dict(zip(fb["ids"], fb["poses"]))
        dt, dr = 0.0, 0.0
        for i, p in zip(fa["ids"], fa["poses"]):
            if i not in pb:
                unmatched.append(f"scene {s} object {i}")
                continue
            pa, q = np.asarray(p), np.asarray(pb[i])
            dt = max(dt, 1e3 * float(np.linalg.norm(pa[:, 3] - q[:, 3])))
            dr = max(dr, _rot_deg(pa[:, :3], q[:, :3]))
        unmatched += [f"scene {s} object {i}" for i in fb["ids"] if i not in fa["ids"]]
        objs[s] = (dt, dr)
        ca, cb = fa.get("camera_poses"), fb.get("camera_poses")
        if ca is not None and cb is not None and np.shape(ca) == np.shape(cb):
            cams[s] = 1e3 * float(np.max(np.abs(np.asarray(ca)[..., :3, 3] - np.asarray(cb)[..., :3, 3])))
    models = {}
    sa, sb = a.get("model_stats", {}), b.get("model_stats", {})
    for o in sorted(set(sa) & set(sb), key=int):
        x, y = sa[o], sb[o]
        if x is None or y is None:
            none.append(f"model {o}")
            continue
        d = 1e3 * max(float(np.max(np.abs(np.subtract(x["lo"], y["lo"])))),
                      float(np.max(np.abs(np.subtract(x["hi"], y["hi"])))))
        if x["n"] != y["n"] or d > 0.0:
            models[o] = (x["n"], y["n"], d)
    return {"objects": objs, "cameras": cams, "models": models, "unmatched": unmatched, "no_numbers": none}


def compare(a: dict, b: dict) -> list[str]:
    """Lines naming every difference in poses, models or scene coverage; depth differences as notes."""
    lines = []
    for s in sorted(set(a["scenes"]) | set(b["scenes"]), key=int):
        x, y = a["scenes"].get(s), b["scenes"].get(s)
        if x is None or y is None:
            lines.append(f"scene {s}: only in {'B' if x is None else 'A'}")
        elif x["poses"] != y["poses"]:
            lines.append(f"scene {s}: poses differ")
    if a["models"] != b["models"]:
        lines.append("models differ")
    return lines


def _range(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python bench/scene_fingerprint.py", description=__doc__.splitlines()[0])
    ap.add_argument("root", nargs="?")
    ap.add_argument("--scenes", default="100-189", help="scene ids, LO-HI (default the test scenes 100-189)")
    ap.add_argument("--out", type=pathlib.Path)
    ap.add_argument("--compare", nargs=2, type=pathlib.Path, metavar=("A", "B"))
    args = ap.parse_args(argv)
    if args.compare:
        a, b = (json.loads(p.read_text()) for p in args.compare)
        diff = compare(a, b)
        both = set(a["scenes"]) & set(b["scenes"])
        depth = sum(1 for s in both if a["scenes"][s]["depth"] != b["scenes"][s]["depth"])
        common = len(both)
        print(f"{common} scenes in both; poses and models {'differ' if diff else 'equal'}; "
              f"depth images differ in {depth} of them")
        for line in diff:
            print("  " + line)
        if diff:
            dist = distances(a, b)
            if dist["objects"]:
                worst = max(dist["objects"].items(), key=lambda kv: kv[1][0])
                rot = max(dist["objects"].items(), key=lambda kv: kv[1][1])
                med = float(np.median([v[0] for v in dist["objects"].values()]))
                print(f"frame-0 object poses: largest translation difference {worst[1][0]:.3f} mm (scene "
                      f"{worst[0]}), largest rotation difference {rot[1][1]:.3f} deg (scene {rot[0]}); median of "
                      f"the scenes' largest translation differences {med:.3f} mm")
                for sc, (t, r) in sorted(dist["objects"].items(), key=lambda kv: -kv[1][0])[:10]:
                    print(f"  scene {sc}: {t:.3f} mm, {r:.3f} deg")
            if dist["cameras"]:
                print(f"camera poses: largest translation difference {max(dist['cameras'].values()):.3f} mm")
            for o, (na, nb, d) in dist["models"].items():
                print(f"  model {o}: {na} vs {nb} vertices, bounding box differs by {d:.4f} mm")
            for line in dist["unmatched"]:
                print(f"  {line}: in one set only")
            if dist["no_numbers"]:
                print(f"  no numbers to compare for {len(dist['no_numbers'])} scenes / models (a fingerprint "
                      f"from before the numbers were kept?): {', '.join(dist['no_numbers'][:4])}"
                      + (" ..." if len(dist["no_numbers"]) > 4 else ""))
        return 1 if diff else 0
    if not args.root:
        ap.error("a ROOT, or --compare A B")
    fp = root_fingerprint(args.root, _range(args.scenes))
    text = json.dumps(fp, indent=1, sort_keys=True) + "\n"
    if args.out:
        args.out.write_text(text)
    print(f"{len(fp['scenes'])} scenes fingerprinted ({len(fp['missing'])} of the range absent)"
          + (f" -> {args.out}" if args.out else ""))
    if not args.out:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
