"""jaxgrasp.data.sdf: grids, exact values, the SDFGen text format (checked with
an independent dex-net-style reader), lookup, and errors for bad files."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxgrasp.data import objects as O
from jaxgrasp.data import sdf as S

_EXACT_ATOL = 2e-6  # m: node values vs the analytic box SDF (float32 coordinates ~0.1 m)
_SIX_DIGITS_RTOL = 5e-6  # relative rounding of '%.6g'


def box_mesh(half, centre=(0.0, 0.0, 0.0)):
    m = trimesh.creation.box(extents=2 * np.asarray(half))
    m.apply_translation(centre)
    return m


def box_sdf(p, half, centre=(0.0, 0.0, 0.0)):
    q = np.abs(np.asarray(p, np.float64) - centre) - half
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def dexnet_read(path):
    """The reference reader's loop (graspnetAPI SdfFile._read_3d), in plain Python."""
    with open(path) as fh:
        nx, ny, nz = (int(i) for i in fh.readline().split())
        origin = np.array([float(i) for i in fh.readline().split()])
        res = float(fh.readline())
        data = np.zeros((nx, ny, nz))
        for k in range(nz):
            for j in range(ny):
                for i in range(nx):
                    data[i][j][k] = float(fh.readline())
    return data, origin, res


# asymmetric: distinct extents, off-centre, so any axis mix-up shows
_HALF = np.array([0.03, 0.018, 0.011])
_CENTRE = np.array([0.012, -0.007, 0.004])


@pytest.fixture(scope="module")
def box_sdf_grid():
    return S.compute_sdf(box_mesh(_HALF, _CENTRE), voxel_size=0.004, padding=0.012)


@pytest.fixture(scope="module")
def torus():
    o = O.make_object(O.library()[64])
    return o, S.compute_sdf(o, voxel_size=0.003, padding=0.01)


def test_grid_covers_box_plus_padding(box_sdf_grid):
    sd = box_sdf_grid
    lo, hi = _CENTRE - _HALF, _CENTRE + _HALF
    assert sd.values.dtype == np.float32 and sd.origin.dtype == np.float64
    assert sd.voxel_size == 0.004
    assert np.all(sd.origin <= lo - 0.012 + 1e-12) and np.all(sd.upper >= hi + 0.012 - 1e-12)
    # centred on the box: equal margins, less than a voxel beyond the padding
    np.testing.assert_allclose((lo - sd.origin), (sd.upper - hi), atol=1e-12)
    assert np.all(lo - sd.origin < 0.012 + 0.004)
    assert sd.shape == tuple(S._grid_counts(2 * _HALF, 0.012, 0.004))
    assert len(set(sd.shape)) == 3  # a box grid, not a cube


def test_node_values_exact_and_signed(box_sdf_grid):
    sd = box_sdf_grid
    ref = box_sdf(S.grid_points(sd), _HALF, _CENTRE)
    np.testing.assert_allclose(sd.values, ref, atol=_EXACT_ATOL)
    assert (sd.values < 0).sum() > 50 and np.all(sd.values[ref < -1e-4] < 0) and np.all(sd.values[ref > 1e-4] > 0)


def test_zero_set_on_surface_and_sign(torus):
    o, sd = torus
    m = O.to_trimesh(o)
    pts, _ = trimesh.sample.sample_surface(m, 2000, seed=0)
    vals, inside = S.sdf_lookup(sd, pts.astype(np.float32))
    assert np.all(inside)
    assert np.max(np.abs(vals)) <= sd.voxel_size  # the zero level set is within a voxel of the surface
    # off the surface along the normals: sign and magnitude
    r = (o.extents[0] - o.extents[2]) / 2
    rho = np.hypot(pts[:, 0], pts[:, 1])
    normal = np.stack([(rho - r) * pts[:, 0] / rho, (rho - r) * pts[:, 1] / rho, pts[:, 2]], -1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)  # outward normal of the ideal torus
    out, _ = S.sdf_lookup(sd, (pts + 0.004 * normal).astype(np.float32))
    inn, _ = S.sdf_lookup(sd, (pts - 0.003 * normal).astype(np.float32))
    assert np.all(out > 0) and np.all(inn < 0)
    np.testing.assert_allclose(out, 0.004, atol=sd.voxel_size)


def test_tiles_do_not_change_values(box_sdf_grid):
    other = S.compute_sdf(box_mesh(_HALF, _CENTRE), voxel_size=0.004, padding=0.012, tile=5)
    np.testing.assert_array_equal(other.values, box_sdf_grid.values)
    np.testing.assert_array_equal(other.origin, box_sdf_grid.origin)
    pair = S.compute_sdf((np.asarray(box_mesh(_HALF, _CENTRE).vertices), np.asarray(box_mesh(_HALF, _CENTRE).faces)),
                         voxel_size=0.004, padding=0.012)
    np.testing.assert_array_equal(pair.values, box_sdf_grid.values)


def test_write_read_round_trip(tmp_path, box_sdf_grid):
    sd = box_sdf_grid
    path = S.write_sdf(tmp_path / "m" / "textured.sdf", sd)
    lines = path.read_text().split("\n")
    assert lines[0] == " ".join(str(n) for n in sd.shape)
    assert [float(x) for x in lines[1].split()] == sd.origin.tolist()
    assert float(lines[2]) == sd.voxel_size
    assert len(lines) == 3 + sd.values.size + 1 and lines[-1] == ""  # one value a line, newline-terminated
    back = S.read_sdf(path)
    assert back.shape == sd.shape and back.voxel_size == sd.voxel_size
    np.testing.assert_array_equal(back.origin, sd.origin)
    six = np.array([float("%.6g" % v) for v in sd.values.ravel()], np.float32).reshape(sd.shape)
    np.testing.assert_array_equal(back.values, six)  # exact at SDFGen's 6 digits
    np.testing.assert_allclose(back.values, sd.values, rtol=_SIX_DIGITS_RTOL, atol=1e-12)
    S.write_sdf(path, sd, digits=9)
    np.testing.assert_array_equal(S.read_sdf(path).values, sd.values)  # float32 exact
    assert not list(path.parent.glob("*.tmp"))  # atomic write left nothing behind


def test_x_fastest_ordering_against_dexnet_reader(tmp_path, box_sdf_grid):
    sd = box_sdf_grid
    path = S.write_sdf(tmp_path / "a.sdf", sd, digits=9)
    data, origin, res = dexnet_read(path)
    np.testing.assert_array_equal(data.astype(np.float32), sd.values)
    # the reference's node (i, j, k) sits at origin + (i, j, k) * res: check against the analytic SDF
    nx, ny, nz = data.shape
    idx = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1)
    np.testing.assert_allclose(data, box_sdf(origin + idx * res, _HALF, _CENTRE), atol=_EXACT_ATOL)
    # the first values in the file walk along x
    vals = path.read_text().split("\n")[3:6]
    np.testing.assert_array_equal([np.float32(float(v)) for v in vals], sd.values[:3, 0, 0])


def test_bad_files(tmp_path, box_sdf_grid):
    good = S.write_sdf(tmp_path / "good.sdf", box_sdf_grid)
    text = good.read_text()
    lines = text.split("\n")
    n = box_sdf_grid.values.size

    def bad(name, content, exc, match):
        p = tmp_path / name
        p.write_bytes(content if isinstance(content, bytes) else content.encode())
        with pytest.raises(exc, match=match):
            S.read_sdf(p)

    with pytest.raises(FileNotFoundError, match="no SDF file at"):
        S.read_sdf(tmp_path / "missing.sdf")
    bad("empty.sdf", "", ValueError, "truncated header")
    bad("trunc.sdf", "\n".join(lines[: 3 + n - 7]) + "\n", ValueError,
        rf"truncated: expected {n} values \({' x '.join(map(str, box_sdf_grid.shape))}\).*found {n - 7} lines")
    bad("extra.sdf", text + "0.5\n", ValueError,
        rf"expected {n} values.*found {n + 1} lines \(extra data from line {n + 4}\)")
    bad("word.sdf", "\n".join(lines[:10] + ["abc"] + lines[11:]), ValueError, r"line 11: expected one number, got 'abc'")
    bad("two.sdf", "\n".join(lines[:9] + ["1 2"] + lines[10:]), ValueError, r"line 10: expected one number, got '1 2'")
    bad("blank.sdf", "\n".join(lines[:9] + [""] + lines[10:]), ValueError, r"line 10: expected one number, got ''")
    bad("nan.sdf", "\n".join(lines[:12] + ["nan"] + lines[13:]), ValueError, r"line 13: expected a finite number")
    bad("dims.sdf", "\n".join(["10 10"] + lines[1:]), ValueError, r"line 1: expected the grid size 'nx ny nz'")
    bad("dims0.sdf", "\n".join(["0 4 4"] + lines[1:]), ValueError, r"line 1: expected the grid size")
    bad("origin.sdf", "\n".join(lines[:1] + ["0 x 0"] + lines[2:]), ValueError, r"line 2: expected the origin")
    bad("voxel.sdf", "\n".join(lines[:2] + ["-0.1"] + lines[3:]), ValueError, r"line 3: expected a voxel size > 0")
    bad("binary.sdf", b"\x89PNG\r\n\x1a\n" + bytes(range(256)), ValueError, "not an SDF text file")
    # CRLF line ends and a missing final newline are fine
    p = tmp_path / "crlf.sdf"
    p.write_bytes(text.rstrip("\n").replace("\n", "\r\n").encode())
    np.testing.assert_array_equal(S.read_sdf(p).values, S.read_sdf(good).values)


def test_write_errors(tmp_path, box_sdf_grid):
    sd = box_sdf_grid
    with pytest.raises(ValueError, match="digits in write_sdf"):
        S.write_sdf(tmp_path / "x.sdf", sd, digits=0)
    bad = sd.values.copy()
    bad[1, 2, 3] = np.nan
    with pytest.raises(ValueError, match="sdf.values in write_sdf: expected finite values"):
        S.write_sdf(tmp_path / "x.sdf", sd._replace(values=bad))
    with pytest.raises(ValueError, match=r"expected a non-empty \(nx, ny, nz\) array"):
        S.write_sdf(tmp_path / "x.sdf", sd._replace(values=sd.values[0]))
    with pytest.raises(ValueError, match="sdf.voxel_size in write_sdf"):
        S.write_sdf(tmp_path / "x.sdf", sd._replace(voxel_size=0.0))
    assert not (tmp_path / "x.sdf").exists()


def test_lookup_trilinear_and_outside():
    rng = np.random.default_rng(0)
    shape, origin, dx = (7, 5, 6), np.array([-0.02, 0.01, 0.03]), 0.004
    idx = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), -1)
    coef = np.array([0.3, -0.7, 0.5])
    values = ((origin + idx * dx) @ coef + 0.01).astype(np.float32)  # linear: trilinear is exact
    sd = S.Sdf(values, origin, dx)
    upper = sd.upper
    p = rng.uniform(origin, upper, size=(500, 3))
    v, inside = S.sdf_lookup(sd, p.astype(np.float32))
    assert np.all(inside)
    np.testing.assert_allclose(v, p @ coef + 0.01, atol=1e-6)
    # nodes are exact, the upper corner included
    nodes = np.stack([origin, upper, origin + np.array([2, 3, 1]) * dx])
    v, inside = S.sdf_lookup(sd, nodes.astype(np.float32))
    np.testing.assert_allclose(v, nodes @ coef + 0.01, atol=1e-6)
    # outside: mask False, value at the nearest box point + the distance to it
    q = np.array([[upper[0] + 0.01, origin[1] + 0.005, origin[2] + 0.005], [origin[0] - 0.003, origin[1] - 0.004, 0.04]])
    v, inside = S.sdf_lookup(sd, q.astype(np.float32))
    near = np.clip(q, origin, upper)
    np.testing.assert_allclose(v, near @ coef + 0.01 + np.linalg.norm(q - near, axis=1), atol=1e-6)
    assert not np.any(inside)
    v, inside = S.sdf_lookup(sd, np.array([[np.nan, 0, 0]], np.float32))
    assert np.isinf(v[0]) and not inside[0]
    # an Sdf of jax arrays is a pytree: works under jit and vmap
    f = jax.jit(lambda s, x: S.sdf_lookup(s, x)[0])
    js = S.Sdf(jnp.asarray(values), jnp.asarray(origin, jnp.float32), jnp.float32(dx))
    np.testing.assert_allclose(f(js, p[:10].astype(np.float32)), p[:10] @ coef + 0.01, atol=1e-6)
    vm = jax.vmap(lambda x: S.sdf_lookup(sd, x)[0])(p[:20].reshape(4, 5, 3).astype(np.float32))
    np.testing.assert_allclose(vm.reshape(-1), p[:20] @ coef + 0.01, atol=1e-6)
    with pytest.raises(ValueError, match=r"points in sdf_lookup: expected shape \(P, 3\)"):
        S.sdf_lookup(sd, np.zeros(3, np.float32))
    with pytest.raises(TypeError, match="expected a floating-point array"):
        S.sdf_lookup(sd, np.zeros((2, 3), np.int32))
    with pytest.raises(ValueError, match=r"sdf.values in sdf_lookup: expected a non-empty \(nx, ny, nz\)"):
        S.sdf_lookup(sd._replace(values=values[0]), np.zeros((2, 3), np.float32))


def test_default_resolution_and_cost():
    # GraspNet's rule where it fits: largest extent / 90, rounded up to a micrometre
    assert S.default_voxel_size([0.09, 0.05, 0.02], padding=0.0) == pytest.approx(0.001)
    assert S.default_voxel_size([0.1, 0.05, 0.02], padding=0.0) == 0.001112
    # with the default 0.1 m padding the node budget decides, and is respected
    for oid in (0, 10, 30, 64, 86):
        ext = O.make_object(O.library()[oid]).extents
        v = S.default_voxel_size(ext)
        cells = int(np.prod(S._grid_counts(ext, S.DEFAULT_PADDING, v)))
        assert cells <= S.DEFAULT_MAX_CELLS
        assert cells > 0.85 * S.DEFAULT_MAX_CELLS or v == pytest.approx(max(ext) / 90, abs=1e-6)
        assert v >= max(ext) / 90 - 1e-12 and round(v * 1e6) == pytest.approx(v * 1e6)
    assert repr(S.default_voxel_size([0.2, 0.1, 0.05])).count("0") < 8  # short decimal text
    small = S.default_voxel_size([0.1, 0.1, 0.1], padding=0.05, max_cells=10_000)
    assert np.prod(S._grid_counts([0.1] * 3, 0.05, small)) <= 10_000
    with pytest.raises(ValueError, match="max_cells in default_voxel_size"):
        S.default_voxel_size([0.1] * 3, max_cells=4)
    with pytest.raises(ValueError, match="extents in default_voxel_size"):
        S.default_voxel_size([0.1, -1, 0.1])


def test_compute_errors():
    m = box_mesh(_HALF)
    with pytest.raises(TypeError, match="compute_sdf: expected an ObjectMesh"):
        S.compute_sdf(np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"faces in compute_sdf: vertex indices must lie in \[0, 8\)"):
        S.compute_sdf((m.vertices, m.faces + 1))
    with pytest.raises(ValueError, match=r"vertices in compute_sdf: expected a \(V, 3\) float array"):
        S.compute_sdf((m.vertices[:, :2], m.faces))
    with pytest.raises(ValueError, match="the mesh has no faces"):
        S.compute_sdf((m.vertices, m.faces[:0]))
    with pytest.raises(ValueError, match="padding in compute_sdf"):
        S.compute_sdf(m, padding=-0.01)
    with pytest.raises(ValueError, match=r"nodes\) > max_cells = 1000; pass a larger max_cells or voxel_size"):
        S.compute_sdf(m, voxel_size=0.001, padding=0.01, max_cells=1000)
    with pytest.raises(ValueError, match="voxel_size in compute_sdf"):
        S.compute_sdf(m, voxel_size=math.inf)
    with pytest.raises(ValueError, match="vertices in compute_sdf: expected finite values"):
        v = np.array(m.vertices)
        v[0, 0] = np.nan
        S.compute_sdf((v, m.faces))
