"""bench/ship.py: a model folder through the GPU machine's transfer limits (parts of at most P MiB)
comes back with the same arrays, bit for bit; a missing, reordered or damaged part is handled."""

from __future__ import annotations

import importlib.util
import pathlib
import sys

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]


def _ship():
    name = "_bench_ship_for_tests"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, REPO / "bench" / "ship.py")
        sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules[name])
    return sys.modules[name]


@pytest.fixture
def model_dir(tmp_path):
    """A model folder with weight-like float32 arrays, a float16, an int64 scalar and an empty array."""
    rng = np.random.default_rng(0)
    arrays = {"heads/mlp1/0/layers/0/kernel": (rng.normal(0, 0.05, (256, 300))).astype(np.float32),
              "backbone/bn/mean": rng.normal(0, 1, 64).astype(np.float32),
              "half": rng.normal(0, 1, (7, 3)).astype(np.float16),
              "empty": np.zeros((0, 4), np.float32),
              "__step__": np.int64(2400)}
    d = tmp_path / "model"
    d.mkdir()
    np.savez(d / "model.npz", **arrays)
    (d / "config.json").write_text('{"model": {"name": "msgeograsp"}}')
    return d, arrays


def test_round_trip_in_parts(model_dir, tmp_path):
    S = _ship()
    d, arrays = model_dir
    parts = S.pack(d, tmp_path / "out", "model-ms", part_mib=0.05)
    size = int(0.05 * 2**20)
    assert len(parts) >= 3 and all(p.stat().st_size <= size for p in parts)
    raw = sum(a.nbytes for a in arrays.values())
    assert sum(p.stat().st_size for p in parts) < raw  # regrouped + deflated is smaller than the arrays
    back = S.unpack(list(reversed(parts)), tmp_path / "back")  # order of the arguments does not matter
    assert (tmp_path / "back" / "config.json").read_text() == (d / "config.json").read_text()
    with np.load(back) as z:
        assert sorted(z.files) == sorted(arrays)
        for k, a in arrays.items():
            assert z[k].dtype == np.asarray(a).dtype and z[k].shape == np.shape(a), k
            np.testing.assert_array_equal(z[k], a)
    assert S.main(["unpack", *map(str, parts), "--out", str(tmp_path / "cli")]) == 0
    assert (tmp_path / "cli" / "model.npz").is_file()


def test_regroup_is_a_byte_transpose():
    S = _ship()
    a = np.array([1.0, -2.0], np.float32)
    b = a.view(np.uint8).reshape(2, 4)
    assert S._regroup(a) == bytes(b[:, 0]) + bytes(b[:, 1]) + bytes(b[:, 2]) + bytes(b[:, 3])
    np.testing.assert_array_equal(S._ungroup(S._regroup(a), a.dtype, a.shape), a)


def test_missing_damaged_and_bad_input(model_dir, tmp_path, capsys):
    S = _ship()
    d, _ = model_dir
    parts = S.pack(d, tmp_path / "out", "m", part_mib=0.05)
    with pytest.raises(ValueError, match="without gaps"):
        S.unpack([parts[0], parts[2]], tmp_path / "x")
    with pytest.raises(ValueError, match="a part is missing at the end"):
        S.unpack(parts[:-1], tmp_path / "x")  # the last part missing
    junk = tmp_path / "junk.part0"
    junk.write_bytes(parts[1].read_bytes())  # a middle part where the first belongs
    with pytest.raises(ValueError, match="does not start a packed model"):
        S.unpack([junk], tmp_path / "x")
    parts = S.pack(d, tmp_path / "out2", "m", part_mib=0.05)
    b = bytearray(parts[1].read_bytes())
    b[len(b) // 2] ^= 0xFF
    parts[1].write_bytes(bytes(b))
    with pytest.raises(ValueError, match="SHA-256|inflate"):
        S.unpack(parts, tmp_path / "x")
    assert not (tmp_path / "x" / "model.npz").exists()  # nothing written from damaged parts
    with pytest.raises(FileNotFoundError, match="no config.json"):
        S.pack(tmp_path, tmp_path / "o", "m")
    with pytest.raises(ValueError, match="letters, digits"):
        S.pack(d, tmp_path / "o", "a/b")
    with pytest.raises(ValueError, match="not named"):
        S.unpack([d / "model.npz"], tmp_path / "x")
    assert S.main(["pack", str(tmp_path), str(tmp_path / "o"), "--name", "m"]) == 2
    assert "no config.json" in capsys.readouterr().err
