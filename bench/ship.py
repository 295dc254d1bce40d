"""Move a model folder (``python -m jaxgrasp.train --export``: config.json + model.npz) through
the GPU machine's transfer limits: files back from ``$OUT`` are at most 8 a call, 16 MiB each,
64 MiB together; a carried folder counts towards the 64 MiB working tree.

MSGeoGrasp's model is 64.5 MiB of float32. Each array's bytes are regrouped by significance
(byte k of every value together: the sign / exponent bytes of trained weights repeat) and
deflated, which takes it to ~55 MiB (plain deflate: ~60), then cut into parts of at most
``--part-mib`` MiB::

    python bench/ship.py pack MODEL_DIR OUTDIR --name model-ms   # OUTDIR/model-ms.part0 ... .partN
    python bench/ship.py unpack OUTDIR/model-ms.part* --out MODEL_DIR2   # config.json + model.npz

``unpack`` checks the parts hold all the data (the header gives its length) and the arrays' SHA-256
against the packed one, and writes the same arrays (names, dtypes, shapes, bytes) into
``MODEL_DIR2/model.npz``. Stream: ``b"JGSHIP1\\n"``, 8-byte little-endian header length, JSON
header (config text, per array name / dtype / shape, the arrays' SHA-256, the data's length), then the deflated
regrouped bytes; part i is bytes [i * P, (i + 1) * P) of it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pathlib
import re
import sys
import zlib

import numpy as np

MAGIC = b"JGSHIP1\n"
MODEL = "model.npz"


def _regroup(a: np.ndarray) -> bytes:
    """(n * itemsize) bytes -> byte 0 of every value, then byte 1, ... (itemsize planes)."""
    b = np.ascontiguousarray(a).view(np.uint8).reshape(-1, a.dtype.itemsize)
    return b.T.tobytes()


def _ungroup(raw: bytes, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    n = int(np.prod(shape, dtype=np.int64))
    b = np.frombuffer(raw, np.uint8).reshape(dtype.itemsize, n).T
    return np.ascontiguousarray(b).view(dtype).reshape(shape)


def pack(model_dir: str | pathlib.Path, out: str | pathlib.Path, name: str, part_mib: float = 15.0
         ) -> list[pathlib.Path]:
    """Write ``out/<name>.part0..k`` from ``model_dir`` (config.json + model.npz); returns the parts."""
    model_dir, out = pathlib.Path(model_dir), pathlib.Path(out)
    if not re.fullmatch(r"[A-Za-z0-9._-]+", name):
        raise ValueError(f"ship: part names take letters, digits, '.', '_' and '-' only, got {name!r}")
    for f in ("config.json", MODEL):
        if not (model_dir / f).is_file():
            raise FileNotFoundError(f"ship: {model_dir} has no {f} (a model folder of python -m jaxgrasp.train "
                                    "--export)")
    z = zlib.compressobj(6)
    sha = hashlib.sha256()
    arrays, chunks = [], []
    with np.load(model_dir / MODEL, allow_pickle=False) as npz:
        for k in npz.files:
            a = npz[k]
            sha.update(k.encode() + b"\0" + np.ascontiguousarray(a).tobytes())
            arrays.append({"name": k, "dtype": a.dtype.str, "shape": list(a.shape)})
            chunks.append(z.compress(_regroup(a)))
    chunks.append(z.flush())
    data = b"".join(chunks)
    header = json.dumps({"config": (model_dir / "config.json").read_text(), "arrays": arrays,
                         "sha256": sha.hexdigest(), "data_bytes": len(data)}).encode()
    stream = MAGIC + len(header).to_bytes(8, "little") + header + data
    size = int(part_mib * 2**20)
    if size < 1:
        raise ValueError(f"ship: --part-mib must be > 0, got {part_mib}")
    n = -(-len(stream) // size)
    out.mkdir(parents=True, exist_ok=True)
    parts = []
    for i in range(n):
        p = out / f"{name}.part{i}"
        p.write_bytes(stream[i * size:(i + 1) * size])
        parts.append(p)
    return parts


def unpack(parts: list[str | pathlib.Path], out: str | pathlib.Path) -> pathlib.Path:
    """Join ``parts`` (any order; named ``<name>.part<i>``) into ``out/config.json`` + ``out/model.npz``."""
    by_index = {}
    for p in map(pathlib.Path, parts):
        m = re.fullmatch(r"(.+)\.part(\d+)", p.name)
        if not m:
            raise ValueError(f"ship: {p} is not named <name>.part<i>")
        by_index[int(m.group(2))] = p
    if not by_index:
        raise ValueError("ship: no parts given")
    stream = b"".join(by_index[i].read_bytes() for i in sorted(by_index))
    if sorted(by_index) != list(range(len(by_index))):
        raise ValueError(f"ship: parts {sorted(by_index)} given: expected 0..{len(by_index) - 1} without gaps")
    if not stream.startswith(MAGIC):
        raise ValueError(f"ship: {by_index[0]} does not start a packed model (expected {MAGIC!r})")
    hlen = int.from_bytes(stream[len(MAGIC):len(MAGIC) + 8], "little")
    try:
        header = json.loads(stream[len(MAGIC) + 8:len(MAGIC) + 8 + hlen])
    except ValueError as e:
        raise ValueError(f"ship: the header of {by_index[0]} is damaged ({e})") from e
    data = stream[len(MAGIC) + 8 + hlen:]
    if len(data) != header.get("data_bytes"):
        raise ValueError(f"ship: {len(by_index)} parts hold {len(data)} bytes of data, the header says "
                         f"{header.get('data_bytes')}: a part is missing at the end, or cut short")
    try:
        raw = zlib.decompress(data)
    except zlib.error as e:
        raise ValueError(f"ship: the data of {len(by_index)} parts does not inflate ({e}): a part is missing at the "
                         "end or damaged") from e
    sha, arrays, off = hashlib.sha256(), {}, 0
    for a in header["arrays"]:
        dt, shape = np.dtype(a["dtype"]), tuple(a["shape"])
        n = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        arr = _ungroup(raw[off:off + n], dt, shape)
        off += n
        sha.update(a["name"].encode() + b"\0" + arr.tobytes())
        arrays[a["name"]] = arr
    if off != len(raw) or sha.hexdigest() != header["sha256"]:
        raise ValueError(f"ship: the arrays' SHA-256 differs from the packed one ({len(raw)} bytes, {off} used): "
                         "a part is damaged")
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(header["config"])
    with open(out / (MODEL + ".partial"), "wb") as f:
        np.savez(f, **arrays)
    (out / (MODEL + ".partial")).replace(out / MODEL)
    return out / MODEL


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python bench/ship.py", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pack")
    p.add_argument("model_dir")
    p.add_argument("out")
    p.add_argument("--name", required=True)
    p.add_argument("--part-mib", type=float, default=15.0)
    u = sub.add_parser("unpack")
    u.add_argument("parts", nargs="+")
    u.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    try:
        if args.cmd == "pack":
            parts = pack(args.model_dir, args.out, args.name, args.part_mib)
            print(f"ship: {len(parts)} parts, {sum(p.stat().st_size for p in parts) / 2**20:.1f} MiB -> "
                  f"{parts[0].parent}/{args.name}.part*")
        else:
            path = unpack(args.parts, args.out)
            print(f"ship: {len(args.parts)} parts -> {path}")
    except (ValueError, FileNotFoundError) as e:
        print(f"ship: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
