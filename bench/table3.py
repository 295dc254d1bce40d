"""Issue 9's Table III from the GPU machine's detection dumps: score, tabulate, check the paper's ordering.

``bash bench/gpu_figures.sh table3`` with ``DETECT=1 ANNS="0 2 4 6"`` brings back ``<results>/t3-<set>.tgz``
(older runs: the folders themselves), unpacked here into ``t3-<set>-<row>/`` for each trained row, with
``dump.tgz`` (the test frames' grasps; the run tool returns no folders that deep, so the dump travels as a tar,
unpacked here into ``dump/``, again when a different ``dump.tgz`` comes, dropping the cached score),
``config.json``, ``metrics.jsonl`` and ``log.txt``. Copy the returned folder somewhere writable first (everything is unpacked and ``ap.json`` written
there).
This script scores each dump on a root holding the same test scenes (made on this machine: ``python -m
jaxgrasp.synth --config configs/synth.py:<set> --out R --overwrite scenes.train=0 labels=False derived=False``),
caches the result as ``t3-<set>-<row>/ap.json``, and prints one table a set (first check that the root holds
the GPU machine's scenes: ``python bench/scene_fingerprint.py R --out L.json && python bench/scene_fingerprint.py
--compare L.json fingerprint-<set>.json``, the latter from ``gpu_figures.sh medium``)::

    python bench/table3.py --results DIR [DIR ...] --root medium=R1 --root medium_clean=R2 \\
        [--ref "antipodal baseline=medium:J1"] [--anns 0 2 4 6]

``--ref LABEL=SET:JSON``: a reference row (an ``jaxgrasp.evaluate`` JSON scored on the same frames) under that
set's table. Rows: base (EconomicGrasp), +MS, +Geo, +MS+Geo (MSGeoGrasp, stage 2), and where trained the control
msft (the MS model fine-tuned with stage 2's schedule but no Geo: stage 2's extra epochs alone). The checks printed
under each table are the paper's ordering on AP (all splits): +MS+Geo >= +MS >= base, whether +Geo helps (the paper
saw it hurt on noisy depth), and with the control, Geo's gain at equal total training (+MS+Geo vs msft).
A folder ``t3-<set>-<row>+<seed>`` (``gpu_figures.sh`` row ``base+1``: the same row, ``seed=1``) adds a row for that
seed and its AP difference to the row's own run: the seed-to-seed spread the orderings should be read against.

Where scored: a row's ``ap_gpu.json`` (``gpu_figures.sh table3`` scores each dump on the GPU machine, on the
test scenes it was detected on; ``gpu_figures.sh rescore`` does so for dumps brought back there, in
``t3-rescore.tgz``) is its score, if it is newer than the row's ``dump.tgz`` (an older one scored another dump and
is dropped). Only rows without one are scored here on ``--root``, which must then be given. With both, a root
given for the set also scores the GPU-scored rows here and prints the difference: session 15 found scenes
regenerated here to differ from the GPU machine's in their poses' low bits (``bench/scene_fingerprint.py``), and
this says what that does to AP. A ``--ref`` JSON of ``ref-antipodal-<set>.json`` (from ``rescore``) is the
baseline on the GPU machine's scenes.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import sys
import tarfile
from typing import Any, Sequence

ROWS = (("base", "base (EconomicGrasp)"), ("ms", "+MS"), ("geo", "+Geo"), ("msgeo", "+MS+Geo (MSGeoGrasp)"),
        ("msft", "+MS, stage 2 without Geo (control)"))
SPLITS = ("seen", "similar", "novel", "all")


def _row_dirs(results: Sequence[pathlib.Path]) -> dict[tuple[str, str], pathlib.Path]:
    """(set, row) -> its folder, from the t3-<set>-<row> folders under each results folder (a later one wins)."""
    out = {}
    names = {r for r, _ in ROWS}
    for res in results:
        for tgz in sorted(pathlib.Path(res).glob("t3-*.tgz")):  # a lane run's one file: t3-<set>-<row>/ folders
            with tarfile.open(tgz) as tar:
                tar.extractall(res, filter="data")
        for d in sorted(p for p in pathlib.Path(res).glob("t3-*") if p.is_dir()):
            set_name, _, row = d.name[3:].rpartition("-")
            name, plus, seed = row.partition("+")  # "<row>+<seed>": another seed of that row
            if name not in names or (plus and not seed.isdigit()):
                continue
            tgz, gpu = d / "dump.tgz", d / "ap_gpu.json"
            if tgz.is_file() and gpu.is_file() and gpu.stat().st_mtime_ns < tgz.stat().st_mtime_ns:
                gpu.unlink()  # scored before this dump was made: another dump's score
            if tgz.is_file():  # unpacked once per tar: a newer dump.tgz replaces the dump and its cached score
                sig = f"{tgz.stat().st_size}:{tgz.stat().st_mtime_ns}"
                mark = d / "dump" / ".from_dump_tgz"
                if not (mark.is_file() and mark.read_text() == sig):
                    shutil.rmtree(d / "dump", ignore_errors=True)
                    (d / "ap.json").unlink(missing_ok=True)
                    with tarfile.open(tgz) as tar:
                        tar.extractall(d, filter="data")
                    mark.write_text(sig)
            if (d / "dump").is_dir():
                out[(set_name, row)] = d
    return out


def _gpu_score(d: pathlib.Path) -> dict[str, Any] | None:
    """The row's ``ap_gpu.json`` (scored on the GPU machine's scenes), or None."""
    f = d / "ap_gpu.json"
    if not f.is_file():
        return None
    try:
        r = json.loads(f.read_text())
        r["splits"]["all"]["AP"]
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{f}: not a jaxgrasp.evaluate result (expected splits.all.AP): {e}") from e
    return r


def _score(d: pathlib.Path, root: str, anns: Sequence[int] | None) -> dict[str, Any]:
    from jaxgrasp.evaluate import evaluate

    cached = d / "ap.json"
    if cached.is_file():
        r = json.loads(cached.read_text())
        if r.get("root") == str(pathlib.Path(root)) and r.get("anns") == (list(anns) if anns else None):
            return r
    r = evaluate(root, str(d / "dump"), "realsense", "all", anns=anns, quiet=True)
    r["anns"] = list(anns) if anns else None
    cached.write_text(json.dumps(r, indent=2) + "\n")
    return r


def _train_summary(d: pathlib.Path) -> str:
    """'<steps> steps, batch <b>' from the row's metrics.jsonl / config.json (empty when absent)."""
    steps, batch = None, None
    m = d / "metrics.jsonl"
    if m.is_file():
        lines = [json.loads(x) for x in m.read_text().splitlines() if x.strip()]
        steps = max((int(x["step"]) for x in lines if "step" in x), default=None)
    c = d / "config.json"
    if c.is_file():
        batch = json.loads(c.read_text()).get("train", {}).get("batch_size")
    return ", ".join(s for s in (f"{steps} steps" if steps else "", f"batch {batch}" if batch else "") if s)


def ordering(ap_all: dict[str, float]) -> list[str]:
    """The paper's Table III claims checked on AP (all splits), one line each; rows missing from
    ``ap_all`` (row name -> AP) are said to be missing."""
    out = []
    for a, b in (("msgeo", "ms"), ("ms", "base"), ("geo", "base"), ("msgeo", "base"), ("msgeo", "msft")):
        if (a, b) == ("msgeo", "msft") and b not in ap_all:
            continue  # the control is optional
        if a in ap_all and b in ap_all:
            d = 100 * (ap_all[a] - ap_all[b])
            out.append(f"{dict(ROWS)[a]} {'>=' if d >= 0 else '<'} {dict(ROWS)[b]}: {d:+.2f} AP")
        else:
            out.append(f"{dict(ROWS)[a]} vs {dict(ROWS)[b]}: not measured ({', '.join(x for x in (a, b) if x not in ap_all)} missing)")
    return out


def _line(label: str, r: dict[str, Any], extra: str = "") -> str:
    s = r["splits"]
    cells = [f"{100 * s[k]['AP']:.2f}" for k in SPLITS] + [f"{100 * s['all'][k]:.2f}" for k in ("AP_0.8", "AP_0.4")]
    return f"| {label} | " + " | ".join(cells) + f" | {extra} |"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python bench/table3.py", description=__doc__.splitlines()[0])
    ap.add_argument("--results", nargs="+", required=True, type=pathlib.Path,
                    help="folders holding t3-<set>-<row>/ (the GPU machine's $OUT folders)")
    ap.add_argument("--root", action="append", default=[], help="SET=ROOT: the test scenes of that set, here")
    ap.add_argument("--ref", action="append", default=[], help="LABEL=SET:JSON, a reference row")
    ap.add_argument("--anns", type=int, nargs="*", default=[0, 2, 4, 6], help="frame ids (the dumps' frames)")
    args = ap.parse_args(argv)
    roots = dict(x.split("=", 1) for x in args.root)
    rows = _row_dirs(args.results)
    if not rows:
        print(f"table3: no t3-<set>-<row>/dump folders (or dump.tgz) under {[str(r) for r in args.results]}", file=sys.stderr)
        return 2
    for set_name in sorted({s for s, _ in rows}):
        mine = {row: d for (s_, row), d in rows.items() if s_ == set_name}
        gpu = {row: _gpu_score(d) for row, d in mine.items()}
        if set_name not in roots and any(g is None for g in gpu.values()):
            print(f"table3: no --root {set_name}=... for the rows of set {set_name} without ap_gpu.json "
                  f"({', '.join(r for r, g in sorted(gpu.items()) if g is None)})", file=sys.stderr)
            return 2
        anns = args.anns or None

        def score(row: str) -> dict[str, Any]:
            return gpu[row] if gpu[row] is not None else _score(mine[row], roots[set_name], anns)

        print(f"\n### {set_name} (AP x100, realsense, frames {args.anns} of every test scene)\n")
        print("| row | " + " | ".join(SPLITS) + " | AP_0.8 | AP_0.4 | training |")
        print("|---|" + "---:|" * 6 + "---|")
        ap_all = {}
        for row, label in ROWS:
            d = mine.get(row)
            if d is None:
                print(f"| {label} | " + " | ".join(["-"] * 6) + " | not trained |")
                continue
            r = score(row)
            ap_all[row] = r["splits"]["all"]["AP"]
            print(_line(label, r, _train_summary(d)))
        spreads = []
        for row, d in sorted(mine.items()):  # other seeds of a row: "<row>+<seed>"
            name, _, seed = row.partition("+")
            if not seed:
                continue
            r = score(row)
            print(_line(f"{dict(ROWS)[name]}, seed {seed}", r, _train_summary(d)))
            if name in ap_all:
                spreads.append(f"{dict(ROWS)[name]}: seed {seed} - seed 0 = "
                               f"{100 * (r['splits']['all']['AP'] - ap_all[name]):+.2f} AP")
        for ref in args.ref:
            label, _, rest = ref.partition("=")
            ref_set, _, path = rest.partition(":")
            if ref_set == set_name:
                print(_line(label, json.loads(pathlib.Path(path).read_text()), "reference"))
        print()
        for line in ordering(ap_all) + spreads:
            print(f"- {line}")
        on_gpu = sorted(r for r, g in gpu.items() if g is not None)
        here = sorted(r for r, g in gpu.items() if g is None)
        print(f"- scored on the GPU machine's scenes (ap_gpu.json): {', '.join(on_gpu) or 'none'}; "
              f"here on {roots.get(set_name, '-')}: {', '.join(here) or 'none'}")
        if on_gpu and set_name in roots:  # the same dumps on the scenes regenerated here
            for row in on_gpu:
                h = _score(mine[row], roots[set_name], anns)
                d = {k: 100 * (gpu[row]["splits"][k]["AP"] - h["splits"][k]["AP"]) for k in SPLITS}
                print(f"- {row} scored here on {roots[set_name]}: all {100 * h['splits']['all']['AP']:.2f} "
                      f"(GPU scenes - here: " + ", ".join(f"{k} {v:+.2f}" for k, v in d.items()) + ")")
    return 0


if __name__ == "__main__":
    sys.exit(main())
