"""GraspNet AP evaluation speed: frames/s of jaxgrasp ``eval_scene`` vs graspnetAPI on the same frames.

jaxgrasp: ``jaxgrasp.eval.graspnet.eval_scene`` over the chosen scenes and frames of a root in
the GraspNet-1Billion layout, with the exact-mesh scorer (``--score mesh``) and / or dex-net's
SDF scorer (``--score sdf``, graspnetAPI's numbers). One call = one pass over all chosen frames
(``_harness.time_case``): the first timed call (trace + compile + model / SDF file loads) is
reported apart from the warm median (model inputs cached across calls, see ``eval_scene(cache=)``);
the row "cache=False" re-reads and re-voxelises every scene's models each pass (what a split whose
scenes share no object costs).

graspnetAPI (named baseline, only where ``--referee-python`` exists; skipped with a note
otherwise, e.g. on a GPU machine): the body of ``GraspNetEval.eval_scene`` for each chosen frame
(``bench/referee/eval_parity.py``'s referee step without its diagnostics): per scene
``get_scene_models`` + ``voxel_sample_points`` (setup, timed apart), per frame the dump,
``get_model_poses``, the moved table grid, the width clip, ``eval_utils.eval_grasp`` and the
precision loop; one pass (its median column = that pass, its first-call column = pass + setup).
It runs in its own venv (``python bench/bench_eval.py --referee-worker JSON``, which imports no
jaxgrasp). The AP of both sides on the same frames is printed as a check.

AP check caveat: the oracle dump (``--make-dump oracle``) scores grasps ``1.1 - mu``, so a frame has
only a few distinct scores and the order among equal scores (NMS, top-10, top-50) is where jaxgrasp
(lower index first) and graspnetAPI (``np.argsort``, unspecified) part: APs differ by a few points
there; with the antipodal baseline's distinct scores they agree within ~0.2 (``eval_parity.py``).

Also printed: the projected time of a 90-scene x 256-frame test split at each measured warm rate
(the issue's target: < 5 min on one GPU, i.e. >= 77 frames/s).

    python bench/bench_eval.py --root /tmp/derived_tiny --make-dump baseline [--score both] [--small]
    python bench/bench_eval.py --root R --dump D --scenes 100 101 --anns 0 16 32
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

REFEREE_PY = "/work/referee/venv/bin/python"
MU = (0.2, 0.4, 0.6, 0.8, 1.0, 1.2)
SPLIT_FRAMES = 90 * 256
TARGET_S = 300.0


# ---------------------------------------------------------------------------
# graspnetAPI side (referee venv; numpy + graspnetAPI only)
# ---------------------------------------------------------------------------


def referee_worker(spec_path: str) -> None:
    import numpy as np
    from graspnetAPI.grasp import GraspGroup
    from graspnetAPI.graspnet_eval import GraspNetEval
    from graspnetAPI.utils import eval_utils as EU
    from graspnetAPI.utils.config import get_config

    spec = json.loads(open(spec_path).read())
    ge = GraspNetEval(spec["root"], spec["camera"], split="custom")
    setup_s = frames_s = 0.0
    precisions, crashed = [], 0
    for sid in spec["scenes"]:
        t0 = time.perf_counter()
        config = get_config()
        table = EU.create_table_points(1.0, 1.0, 0.05, dx=-0.5, dy=-0.5, dz=-0.05, grid_size=0.008)
        model_list, dexmodel_list, _ = ge.get_scene_models(sid, ann_id=0)
        sampled = [EU.voxel_sample_points(m, 0.008) for m in model_list]
        t1 = time.perf_counter()
        setup_s += t1 - t0
        for ann in spec["anns"]:
            gg = GraspGroup().from_npy(os.path.join(spec["dump"], EU.get_scene_name(sid), spec["camera"],
                                                    "%04d.npy" % ann))
            _, pose_list, camera_pose, align_mat = ge.get_model_poses(sid, ann)
            table_trans = EU.transform_points(table, np.linalg.inv(np.matmul(align_mat, camera_pose)))
            arr = gg.grasp_group_array
            arr[arr[:, 1] < 0, 1] = 0
            arr[arr[:, 1] > 0.1, 1] = 0.1
            gg.grasp_group_array = arr
            try:
                grasp_list, score_list, _ = EU.eval_grasp(gg, sampled, dexmodel_list, pose_list, config,
                                                          table=table_trans, voxel_size=0.008, TOP_K=50)
            except IndexError:  # eval_grasp indexes an empty array when no grasp is left after NMS /
                crashed += 1     # assignment (GraspNetEval.eval_scene fails there); jaxgrasp: a zero table
                grasp_list = score_list = []
            keep = [i for i in range(len(grasp_list)) if len(grasp_list[i]) != 0]
            if keep:
                g = np.concatenate([grasp_list[i] for i in keep])
                s = np.concatenate([score_list[i] for i in keep])
                s = s[np.argsort(-g[:, 0])]
            else:
                s = np.zeros(0)
            acc = np.zeros((50, len(MU)))
            for f, fric in enumerate(MU):
                for k in range(50):
                    ss = s if k + 1 > len(s) else s[: k + 1]
                    acc[k, f] = np.sum(((ss <= fric) & (ss > 0)).astype(int)) / (k + 1)
            precisions.append(acc)
        frames_s += time.perf_counter() - t1
    out = {"setup_s": setup_s, "frames_s": frames_s, "frames": len(precisions), "crashed": crashed,
           "ap": float(np.mean(precisions)) if precisions else float("nan")}
    open(spec["out"], "w").write(json.dumps(out))


# ---------------------------------------------------------------------------
# jaxgrasp side
# ---------------------------------------------------------------------------


def _frames_with_dumps(dump: str, scenes, camera: str, anns):
    missing = [(s, a) for s in scenes for a in anns
               if not os.path.isfile(os.path.join(dump, "scene_%04d" % s, camera, "%04d.npy" % a))]
    if missing:
        raise SystemExit(f"bench_eval: {len(missing)} dump files missing under {dump}, e.g. scene {missing[0][0]} "
                         f"frame {missing[0][1]} (make them with --make-dump baseline|oracle)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", help="dataset root in the GraspNet-1Billion layout (e.g. a jaxgrasp.synth root)")
    ap.add_argument("--dump", help="prediction dump <dump>/scene_%%04d/<camera>/%%04d.npy (made with --make-dump "
                                   "when given too; a temporary folder when only --make-dump is given)")
    ap.add_argument("--make-dump", choices=("baseline", "oracle"),
                    help="write the dump first: python -m jaxgrasp.baseline (antipodal, 50 grasps a frame) or "
                         "--method oracle (label grasps); existing files are kept")
    ap.add_argument("--scenes", type=int, nargs="*", help="scene ids (default: every scene of the root; "
                                                          "--small: the first)")
    ap.add_argument("--anns", type=int, nargs="*", help="frame ids (default 16 frames 0, 16, ..., 240; --small: 4)")
    ap.add_argument("--camera", default="realsense", choices=("realsense", "kinect"))
    ap.add_argument("--score", default="both", choices=("mesh", "sdf", "both"))
    ap.add_argument("--small", action="store_true", help="a seconds-long run (one scene, 4 frames, 2 repeats)")
    ap.add_argument("--repeats", type=int, default=None, help="warm passes for the median (default 3; --small 2)")
    ap.add_argument("--no-uncached", action="store_true", help="skip the cache=False row")
    ap.add_argument("--ray-methods", default="",
                    help="also the mesh scorer with these kernels.mesh ray methods (e.g. loop,dense; via "
                         "$JAXGRASP_RAY_METHOD), each checked for identical precision tables against the default")
    ap.add_argument("--referee-python", default=REFEREE_PY, help="python of a venv with graspnetAPI 1.2.11")
    ap.add_argument("--referee-worker", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.referee_worker:
        referee_worker(a.referee_worker)
        return 0
    if not a.root:
        ap.error("--root is required")

    sys.path[:0] = [os.path.dirname(os.path.abspath(__file__)),
                    os.path.dirname(os.path.dirname(os.path.abspath(__file__)))]
    import numpy as np

    from _harness import Result, device_description, print_table, time_case, Case
    from jaxgrasp.eval import graspnet as E

    root = os.path.abspath(a.root)
    scenes_dir = os.path.join(root, "scenes")
    if not os.path.isdir(scenes_dir):
        raise SystemExit(f"bench_eval: expected a root with scenes/ at {root}, found none")
    scenes = a.scenes if a.scenes else sorted(int(d[6:]) for d in os.listdir(scenes_dir) if d.startswith("scene_"))
    if a.small and not a.scenes:
        scenes = scenes[:1]
    anns = a.anns if a.anns else (list(range(0, 256, 64)) if a.small else list(range(0, 256, 16)))
    repeats = a.repeats or (2 if a.small else 3)
    dump = a.dump
    if a.make_dump:
        dump = dump or tempfile.mkdtemp(prefix="bench_eval_dump_")
        cmd = [sys.executable, "-m", "jaxgrasp.baseline", "--root", root, "--dump", dump, "--camera", a.camera,
               "--split", "custom", "--scenes", *map(str, scenes), "--anns", *map(str, anns), "--quiet",
               "--method", "antipodal" if a.make_dump == "baseline" else "oracle"]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        print(f"dump ({a.make_dump}) written to {dump} in {time.perf_counter() - t0:.1f} s")
    if not dump:
        ap.error("give --dump or --make-dump")
    dump = os.path.abspath(dump)
    _frames_with_dumps(dump, scenes, a.camera, anns)
    nf = len(scenes) * len(anns)
    sizes = [len(np.load(os.path.join(dump, "scene_%04d" % s, a.camera, "%04d.npy" % f))) for s in scenes for f in anns]
    print(f"root {root}  dump {dump}  camera {a.camera}  scenes {scenes}  frames/scene {len(anns)}  "
          f"grasps/frame mean {np.mean(sizes):.1f} max {max(sizes)}")

    group = f"eval {len(scenes)} scenes x {len(anns)} frames"
    results, aps, setup = [], {}, {}

    # graspnetAPI first: the named baseline of the ratio column
    if os.path.isfile(a.referee_python):
        with tempfile.TemporaryDirectory() as td:
            spec = {"root": root, "dump": dump, "camera": a.camera, "scenes": scenes, "anns": anns,
                    "out": os.path.join(td, "out.json")}
            sp = os.path.join(td, "spec.json")
            open(sp, "w").write(json.dumps(spec))
            r = subprocess.run([a.referee_python, os.path.abspath(__file__), "--referee-worker", sp],
                               capture_output=True, text=True)
            if r.returncode != 0 or not os.path.isfile(spec["out"]):
                print(f"note: graspnetAPI row failed (rc {r.returncode}): {r.stderr[-600:]}")
            else:
                ref = json.loads(open(spec["out"]).read())
                results.append(Result(group, "graspnetAPI 1.2.11 (1 core, one pass)", ref["frames_s"] + ref["setup_s"],
                                      ref["frames_s"], nf / ref["frames_s"], 1.0))
                aps["graspnetAPI"] = ref["ap"]
                setup[results[-1].impl] = ref["setup_s"] / len(scenes)
                print(f"graspnetAPI: scene setup (models, SDFs, voxel sampling) {ref['setup_s']:.2f} s, "
                      f"frames {ref['frames_s']:.2f} s"
                      + (f"; {ref['crashed']} frames where eval_grasp raises IndexError (no grasp left), "
                         "counted as zero tables" if ref["crashed"] else ""))
    else:
        print(f"note: no referee venv at {a.referee_python}: graspnetAPI row skipped (ratios vs the first jaxgrasp row)")

    scorers = ("mesh", "sdf") if a.score == "both" else (a.score,)
    if "sdf" in scorers:  # sdf first: it is graspnetAPI's scorer
        scorers = ("sdf",) + tuple(s for s in scorers if s != "sdf")
    methods = [m for m in a.ray_methods.split(",") if m]
    tables = {}  # scorer -> the first row's precision tables
    for sc in scorers:
        variants = [(True, f"jaxgrasp eval_scene {sc}", None)]
        if not a.no_uncached:
            variants.append((False, f"jaxgrasp eval_scene {sc} cache=False", None))
        if sc == "mesh":
            variants += [(True, f"jaxgrasp eval_scene mesh ray={m}", m) for m in methods]
        for cache, name, method in variants:
            holder = {}

            def fn(sc=sc, cache=cache, holder=holder):
                holder["p"] = [E.eval_scene(root, dump, s, a.camera, anns, scorer=sc, cache=cache) for s in scenes]
                return holder["p"]

            if cache:
                E._cache.clear()
            old_env = os.environ.pop("JAXGRASP_RAY_METHOD", None)
            if method:
                os.environ["JAXGRASP_RAY_METHOD"] = method
            try:
                first, med = time_case(Case(group, name, fn, nf), repeats=repeats, min_time_s=0.0)
            except Exception as e:  # keep the other rows
                print(f"FAILED {name}: {type(e).__name__}: {str(e)[:300]}")
                continue
            finally:
                os.environ.pop("JAXGRASP_RAY_METHOD", None)
                if old_env is not None:
                    os.environ["JAXGRASP_RAY_METHOD"] = old_env
            if method:
                same = all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(holder["p"], tables[sc]))
                print(f"check mesh ray={method} vs the default: precision tables "
                      f"{'identical' if same else 'DIFFER'} on {nf} frames")
            else:
                tables.setdefault(sc, holder["p"])
            base = results[0].median_s if results else med
            results.append(Result(group, name, first, med, nf / med, base / med))
            aps[name] = float(np.mean(holder["p"]))
            if not cache and variants[0][1] in {r.impl for r in results}:
                warm = next(r for r in results if r.impl == variants[0][1])
                setup[variants[0][1]] = max(0.0, (med - warm.median_s) / len(scenes))

    print()
    print_table(results, title=f"bench_eval: GraspNet AP evaluation, frames/s ({a.camera})")
    print()
    print("AP (mean of the precision tables of these frames): "
          + ", ".join(f"{k} {v * 100:.3f}" for k, v in aps.items()))
    print(f"projected {SPLIT_FRAMES} frames (90 scenes x 256, the test split) at each warm rate "
          f"(target < {TARGET_S / 60:.0f} min on one GPU = {SPLIT_FRAMES / TARGET_S:.0f} frames/s):")
    for r in results:
        if r.impl.endswith("cache=False"):
            continue
        t = SPLIT_FRAMES / r.items_per_s
        line = f"  {r.impl}: {t / 60:.1f} min ({r.items_per_s:.2f} frames/s)"
        if r.impl in setup:  # + each scene's model / SDF loading once (no object shared between scenes)
            line += (f"; + 90 x scene setup {setup[r.impl]:.2f} s (models read, no cache) = "
                     f"{(t + 90 * setup[r.impl]) / 60:.1f} min")
        print(line)
    print(f"device: {device_description()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
