"""Signed distance fields of object meshes: compute, SDFGen text I/O, lookup.

GraspNet-1Billion ships ``models/%03d/textured.sdf`` beside each mesh, and the
reference evaluator (graspnetAPI, dex-net's ``SdfFile`` / ``Sdf3D``) scores
force closure on it: jaw contacts are where the interpolated SDF crosses zero
and contact normals come from the SDF around them. This module writes such
files for the synthetic objects and reads them back.

Grid and file format (SDFGen, Batty / Mahler; read by dex-net ``SdfFile``)
-------------------------------------------------------------------------
Node ``(i, j, k)`` of an ``(nx, ny, nz)`` grid sits at
``origin + (i, j, k) * voxel_size`` (nodes, not cell centres: dex-net maps a
point to grid coordinates ``(p - origin) / voxel_size`` and interpolates
between the 8 surrounding nodes). The text file is::

    nx ny nz
    origin_x origin_y origin_z
    voxel_size
    value            <- one signed distance a line, metres, negative inside,
    ...                 x fastest, then y, then z (dex-net reads them with
                        ``for k: for j: for i: data[i][j][k] = float(line)``)

``Sdf.values[i, j, k]`` is node ``(i, j, k)``; the file holds
``values.ravel(order="F")``. ``write_sdf`` prints the header with Python's
``repr`` (shortest exact float64 text, so ``origin`` and ``voxel_size`` read
back bit for bit) and the values with ``digits`` significant digits (default
6, SDFGen's ``std::ostream`` default; 9 reproduces float32 values exactly).

Resolution and padding (the defaults, and what they cost)
---------------------------------------------------------
GraspNet's files come from ``pysdfgen.obj2sdf(obj, dim=100, padding=5)``
(jeffmahler/SDFGen): a 100^3 cube centred on the mesh's bounding box with
``voxel = largest extent / 90``, i.e. only 5 voxels (0.6 to 2.2 mm for
10-20 cm objects) of padding. The reference searches each jaw's contact
starting at ``width / 2`` (up to 0.05 m) from the jaw centre and misreads
queries that fall outside the grid (see shared/docs/graspnet-protocol.md,
section 4: 25% of correct grasps rejected with 5.5 mm padding, 15% with
0.1 m). So here:

- ``padding`` (default ``DEFAULT_PADDING`` = 0.1 m) of margin on every side
  of the bounding box: a jaw centre anywhere in the object's box plus the
  largest half width (0.05 m) and grasp depth (0.04 m) still starts in the
  grid.
- ``voxel_size=None`` takes GraspNet's resolution rule, ``largest extent /
  GRASPNET_CELLS_ACROSS`` (= 90), coarsened where needed so that the padded
  grid has at most ``max_cells`` (default ``DEFAULT_MAX_CELLS`` = 2^22,
  about 161^3) nodes, and rounded up to a whole micrometre.
- The grid is a box, not a cube: ``n_a = ceil((extent_a + 2 padding) /
  voxel) + 1`` nodes along axis ``a``, centred on the bounding box, so the
  margin is at least ``padding`` on every side (dex-net reads any nx, ny, nz).

Cost at the defaults over the 88-object catalogue (measured): 1.8 to 4.2 M
nodes (voxel 1.46 to 2.22 mm; the padding is most of the grid), 17 to 40 MB
of text per file (~9.4 bytes a value; SDFGen's own 100^3 files are ~10 MB),
10 to 16 s to compute on a 2-core CPU for a 3,000-face mesh (exact distances,
brute force over the faces: ``kernels.mesh.signed_distance``), about 1 s to
write and 1 s to read. Pass a smaller ``padding`` or ``max_cells`` (or an
explicit ``voxel_size``) to trade margin or resolution for size.

Computation: exact distances (``kernels.mesh.signed_distance``: the closest
point over every face, sign from the generalised winding number, so the mesh
must be closed and outward-wound, as every ``ObjectMesh`` is) at the nodes,
evaluated in 3-D tiles of ``tile^3`` nodes (the kernel's point blocks: a
compact block lets it skip face chunks farther than its current distances,
and tiles outside the mesh's bounding box, most of the padded grid, skip the
winding number). Coordinates are taken relative to the bounding-box centre in
float32 (rounding ~1e-8 m).
"""

from __future__ import annotations

import io
import math
import os
import pathlib
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _checks, _io
from jaxgrasp.kernels import mesh as _mesh

__all__ = [
    "DEFAULT_MAX_CELLS", "DEFAULT_PADDING", "GRASPNET_CELLS_ACROSS", "Sdf", "compute_sdf", "default_voxel_size",
    "grid_points", "read_sdf", "sdf_lookup", "write_sdf",
]

DEFAULT_PADDING = 0.1  # m of margin around the bounding box on every side
DEFAULT_MAX_CELLS = 2 ** 22  # nodes, bound on the automatic resolution
GRASPNET_CELLS_ACROSS = 90  # pysdfgen dim 100 - 2 * padding 5: voxels across the largest extent
_PER_METRE = 1_000_000  # automatic voxel sizes are rounded up to whole micrometres


class Sdf(NamedTuple):
    """A signed distance field on a regular grid (a pytree: usable under jit).

    values: (nx, ny, nz) float32, metres, negative inside the object;
        ``values[i, j, k]`` is the distance at node ``origin + (i, j, k) * voxel_size``.
    origin: (3,) float64, metres, position of node (0, 0, 0), object frame.
    voxel_size: float, metres, node spacing (the same along x, y, z).
    """

    values: Any
    origin: Any
    voxel_size: Any

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in np.shape(self.values))

    @property
    def upper(self) -> np.ndarray:
        """(3,) float64 m: position of the last node ``origin + (n - 1) * voxel_size``."""
        return np.asarray(self.origin, np.float64) + (np.asarray(self.shape) - 1) * float(self.voxel_size)


# ---------------------------------------------------------------------------
# grid
# ---------------------------------------------------------------------------


def _mesh_arrays(mesh: Any, where: str) -> tuple[np.ndarray, np.ndarray]:
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        v, f = mesh.vertices, mesh.faces
    elif isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        v, f = mesh
    else:
        raise TypeError(f"{where}: expected an ObjectMesh (or anything with .vertices and .faces) or a "
                        f"(vertices, faces) pair, got {type(mesh).__name__}")
    v, f = np.asarray(v), np.asarray(f)
    if v.ndim != 2 or v.shape[1] != 3 or not np.issubdtype(v.dtype, np.floating):
        raise ValueError(f"vertices in {where}: expected a (V, 3) float array, got shape "
                         f"{_checks.shape_str(v.shape)} dtype {v.dtype}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces in {where}: expected an (F, 3) int array, got shape "
                         f"{_checks.shape_str(f.shape)} dtype {f.dtype}")
    if len(f) == 0:
        raise ValueError(f"faces in {where}: the mesh has no faces")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces in {where}: vertex indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    _checks.check_finite("vertices", v, where)
    return v.astype(np.float64), f


def _check_positive(name: str, v: Any, where: str, allow_zero: bool = False) -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} in {where}: expected a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name} in {where}: expected a finite number {'>=' if allow_zero else '>'} 0, got {v!r}")
    return v


def _grid_counts(extents: np.ndarray, padding: float, voxel: float) -> np.ndarray:
    # tiny slack so that an extent that is a whole number of voxels gets no extra node
    return np.ceil((np.asarray(extents, np.float64) + 2 * padding) / voxel - 1e-9).astype(np.int64) + 1


def default_voxel_size(extents: Any, padding: float = DEFAULT_PADDING, max_cells: int = DEFAULT_MAX_CELLS) -> float:
    """The automatic voxel size of ``compute_sdf`` for a bounding box.

    ``largest extent / GRASPNET_CELLS_ACROSS`` (GraspNet's pysdfgen rule),
    enlarged until the padded grid has at most ``max_cells`` nodes, rounded
    up to a micrometre. extents: (3,) m; padding: m; returns metres.
    """
    where = "default_voxel_size"
    ext = np.asarray(extents, np.float64)
    if ext.shape != (3,) or not np.all(np.isfinite(ext)) or np.any(ext < 0):
        raise ValueError(f"extents in {where}: expected 3 finite lengths >= 0 (m), got {extents!r}")
    padding = _check_positive("padding", padding, where, allow_zero=True)
    if isinstance(max_cells, bool) or not isinstance(max_cells, (int, np.integer)) or max_cells < 8:
        raise ValueError(f"max_cells in {where}: expected an int >= 8, got {max_cells!r}")
    span = ext + 2 * padding
    if not np.max(span) > 0:
        raise ValueError(f"{where}: the padded box has no extent (extents {ext.tolist()}, padding {padding})")
    voxel = float(np.max(ext)) / GRASPNET_CELLS_ACROSS if np.max(ext) > 0 else float(np.max(span)) / 2
    # smallest voxel with prod(span / voxel + 2) <= max_cells, approached from the volume estimate
    floor = float(np.prod(np.maximum(span, np.max(span) * 1e-9)) / max_cells) ** (1 / 3)
    voxel = max(voxel, floor)
    k = math.ceil(voxel * _PER_METRE - 1e-6)  # whole micrometres (k / 1e6 has a short repr)
    while int(np.prod(_grid_counts(ext, padding, k / _PER_METRE))) > max_cells:
        k = max(k + 1, math.ceil(k * 1.005))
    return k / _PER_METRE


def _grid(vertices: np.ndarray, voxel: float, padding: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    centre = 0.5 * (lo + hi)
    n = _grid_counts(hi - lo, padding, voxel)
    origin = centre - 0.5 * (n - 1) * voxel
    return n, origin, centre


def grid_points(sdf: Sdf) -> np.ndarray:
    """(nx, ny, nz, 3) float64 m: the node positions of ``sdf``."""
    nx, ny, nz = sdf.shape
    o = np.asarray(sdf.origin, np.float64)
    dx = float(sdf.voxel_size)
    axes = [o[a] + np.arange(n) * dx for a, n in enumerate((nx, ny, nz))]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


# ---------------------------------------------------------------------------
# compute
# ---------------------------------------------------------------------------


def compute_sdf(
    mesh: Any,
    voxel_size: float | None = None,
    padding: float = DEFAULT_PADDING,
    *,
    max_cells: int = DEFAULT_MAX_CELLS,
    tile: int | None = None,
    face_chunk: int | None = None,
) -> Sdf:
    """Exact signed distance field of a closed mesh on a padded regular grid.

    Args:
      mesh: an ``ObjectMesh`` (or anything with ``.vertices`` (V, 3) float m
        and ``.faces`` (F, 3) int, e.g. a trimesh), or a ``(vertices,
        faces)`` pair; closed and outward-wound (the sign comes from the
        winding number).
      voxel_size: node spacing, metres; None: ``default_voxel_size`` (GraspNet's
        ``largest extent / 90``, coarsened to at most ``max_cells`` nodes).
      padding: metres of margin beyond the bounding box on every side (>= 0;
        default 0.1, see the module docstring).
      max_cells: bound on the node count. With ``voxel_size=None`` it picks the
        resolution; with an explicit ``voxel_size`` a larger grid raises
        ValueError (say so with a larger ``max_cells``).
      tile: static edge of the cubic tiles of nodes evaluated together (the
        distance kernel's point blocks; None: 8 on CPU, 32 on GPU); speed only.
      face_chunk: passed to ``kernels.mesh.signed_distance`` (None: 128 on
        CPU, the kernel's default elsewhere); speed only.

    Returns:
      ``Sdf(values (nx, ny, nz) float32 m, origin (3,) float64 m,
      voxel_size float m)`` in the mesh's frame, centred on its bounding box.

    Raises:
      TypeError / ValueError for a malformed mesh (shapes, dtypes, indices out
      of range, no faces, non-finite vertices) or bad sizes.
    """
    where = "compute_sdf"
    vertices, faces = _mesh_arrays(mesh, where)
    padding = _check_positive("padding", padding, where, allow_zero=True)
    if isinstance(max_cells, bool) or not isinstance(max_cells, (int, np.integer)) or max_cells < 8:
        raise ValueError(f"max_cells in {where}: expected an int >= 8, got {max_cells!r}")
    ext = vertices.max(axis=0) - vertices.min(axis=0)
    if voxel_size is None:
        voxel = default_voxel_size(ext, padding, int(max_cells))
    else:
        voxel = _check_positive("voxel_size", voxel_size, where)
    n, origin, centre = _grid(vertices, voxel, padding)
    cells = int(np.prod(n))
    if cells > max_cells:
        raise ValueError(f"{where}: voxel_size {voxel} m with padding {padding} m gives a {n[0]} x {n[1]} x {n[2]} "
                         f"grid ({cells} nodes) > max_cells = {max_cells}; pass a larger max_cells or voxel_size")
    cpu = jax.default_backend() == "cpu"
    if tile is None:
        tile = 8 if cpu else 32
    if face_chunk is None and cpu:
        face_chunk = 128  # with 8^3-node tiles: 2.5x faster than the kernel's default on a 2-core CPU
    if isinstance(tile, bool) or not isinstance(tile, (int, np.integer)) or tile < 1:
        raise ValueError(f"tile in {where}: expected a positive int, got {tile!r}")
    tile = int(tile)

    # node coordinates relative to the box centre (small numbers: float32 keeps ~1e-8 m)
    tris = (vertices - centre)[faces].astype(np.float32)
    # nodes in tile-major order: consecutive blocks of tile^3 nodes are compact boxes
    ijk = np.stack(np.meshgrid(*(np.arange(k) for k in n), indexing="ij"), -1).reshape(-1, 3)
    nt = -(-n // tile)
    t, r = ijk // tile, ijk % tile
    key = ((t[:, 0] * nt[1] + t[:, 1]) * nt[2] + t[:, 2]) * tile ** 3 + (r[:, 0] * tile + r[:, 1]) * tile + r[:, 2]
    order = np.argsort(key, kind="stable")
    pts = ((origin - centre)[None, :] + ijk[order] * voxel).astype(np.float32)
    d = np.asarray(_mesh.signed_distance(pts, tris, face_chunk=face_chunk, point_chunk=tile ** 3))
    values = np.empty(cells, np.float32)
    values[order] = d
    return Sdf(values.reshape(tuple(n)), origin.astype(np.float64), float(voxel))


# ---------------------------------------------------------------------------
# lookup
# ---------------------------------------------------------------------------


@jax.jit
def _lookup(values, origin, voxel, points):
    dt = jnp.result_type(points.dtype, jnp.float32)
    nx, ny, nz = values.shape
    n = jnp.asarray([nx, ny, nz], dt)
    ok = jnp.all(jnp.isfinite(points), axis=-1)
    p = jnp.where(ok[:, None], points.astype(dt), 0)
    g = (p - origin.astype(dt)) / voxel.astype(dt)  # grid coordinates
    gc = jnp.clip(g, 0, n - 1)
    in_grid = ok & jnp.all(g == gc, axis=-1)
    i0 = jnp.clip(jnp.floor(gc), 0, jnp.maximum(n - 2, 0)).astype(jnp.int32)
    f = jnp.clip(gc - i0, 0, 1)
    i1 = jnp.minimum(i0 + 1, (n - 1).astype(jnp.int32))
    flat = values.reshape(-1).astype(dt)
    out = jnp.zeros(p.shape[0], dt)
    for cx in (0, 1):
        for cy in (0, 1):
            for cz in (0, 1):
                ix = i1[:, 0] if cx else i0[:, 0]
                iy = i1[:, 1] if cy else i0[:, 1]
                iz = i1[:, 2] if cz else i0[:, 2]
                wgt = ((f[:, 0] if cx else 1 - f[:, 0]) * (f[:, 1] if cy else 1 - f[:, 1])
                       * (f[:, 2] if cz else 1 - f[:, 2]))
                out = out + wgt * flat[(ix * ny + iy) * nz + iz]
    outside = jnp.sqrt(jnp.sum(((g - gc) * voxel.astype(dt)) ** 2, axis=-1))
    return jnp.where(ok, out + outside, jnp.inf), in_grid


def sdf_lookup(sdf: Sdf, points: jax.typing.ArrayLike) -> tuple[jax.Array, jax.Array]:
    """Trilinear interpolation of an SDF at query points (JAX, jitted).

    Args:
      sdf: an ``Sdf`` (numpy or jax leaves; traced leaves are fine).
      points: (P, 3) float, metres, the SDF's frame.

    Returns:
      ``(values (P,) float32 m, in_grid (P,) bool)``. Inside the grid box
      ``[origin, upper]`` (closed) the value interpolates the 8 surrounding
      nodes (exact at nodes). Outside it, ``in_grid`` is False and the value
      is that at the nearest point of the box plus the distance to it (an
      upper bound of the distance for a grid whose boundary lies outside the
      object, as ``compute_sdf``'s does). Non-finite points: +inf, False.

    Raises ValueError for a values array that is not 3-D (or empty) or points
    not (P, 3), TypeError for non-float points.
    """
    where = "sdf_lookup"
    values = _checks.as_array(sdf.values)
    if len(np.shape(values)) != 3 or 0 in np.shape(values):
        raise ValueError(f"sdf.values in {where}: expected a non-empty (nx, ny, nz) array, got shape "
                         f"{_checks.shape_str(np.shape(values))}")
    points = _checks.as_array(points)
    _checks.check_ndim("points", points, 2, "shape (P, 3)", where)
    _checks.check_trailing_shape("points", points, (3,), where)
    _checks.check_float("points", points, where)
    origin = jnp.asarray(sdf.origin, jnp.float32)
    if origin.shape != (3,):
        raise ValueError(f"sdf.origin in {where}: expected shape (3,), got {_checks.shape_str(origin.shape)}")
    return _lookup(jnp.asarray(values, jnp.float32), origin, jnp.asarray(sdf.voxel_size, jnp.float32), points)


# ---------------------------------------------------------------------------
# file I/O
# ---------------------------------------------------------------------------


def write_sdf(path: str | os.PathLike, sdf: Sdf, digits: int = 6) -> pathlib.Path:
    """Write ``sdf`` in SDFGen's text format (module docstring), atomically.

    Args:
      path: the ``.sdf`` file to write (parent folders are created; the file
        appears complete or not at all).
      sdf: ``Sdf`` with finite values.
      digits: significant digits of each value (1..17; 6 = SDFGen, 9 =
        float32 exact).

    Returns the path. Raises ValueError for a malformed ``sdf`` (values not
    3-D or not finite, origin not 3 finite numbers, voxel size not > 0) or
    bad ``digits``.
    """
    where = "write_sdf"
    if isinstance(digits, bool) or not isinstance(digits, (int, np.integer)) or not 1 <= digits <= 17:
        raise ValueError(f"digits in {where}: expected an int in [1, 17], got {digits!r}")
    values = np.asarray(sdf.values)
    if values.ndim != 3 or 0 in values.shape:
        raise ValueError(f"sdf.values in {where}: expected a non-empty (nx, ny, nz) array, got shape "
                         f"{_checks.shape_str(values.shape)}")
    _checks.check_float("sdf.values", values, where)
    _checks.check_finite("sdf.values", values, where)
    origin = np.asarray(sdf.origin, np.float64)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"sdf.origin in {where}: expected 3 finite numbers (m), got {sdf.origin!r}")
    voxel = _check_positive("sdf.voxel_size", float(np.asarray(sdf.voxel_size)), where)
    nx, ny, nz = values.shape
    flat = values.astype(np.float32).ravel(order="F").tolist()  # x fastest
    header = f"{nx} {ny} {nz}\n{' '.join(repr(float(o)) for o in origin)}\n{voxel!r}\n"
    body = (f"%.{int(digits)}g\n" * len(flat)) % tuple(flat)
    path = pathlib.Path(path)
    with _io.atomic_path(path) as tmp:
        with open(tmp, "w", encoding="ascii", newline="\n") as fh:
            fh.write(header)
            fh.write(body)
    return path


def _floats(line: str, count: int, what: str, where: str, lineno: int) -> list[float]:
    tok = line.split()
    if len(tok) != count:
        raise ValueError(f"{where}, line {lineno}: expected {what} ({count} number{'s' if count > 1 else ''}), "
                         f"got {line.strip()!r}")
    try:
        out = [float(t) for t in tok]
    except ValueError:
        raise ValueError(f"{where}, line {lineno}: expected {what}, got {line.strip()!r}") from None
    if not all(math.isfinite(x) for x in out):
        raise ValueError(f"{where}, line {lineno}: expected finite numbers for {what}, got {line.strip()!r}")
    return out


def read_sdf(path: str | os.PathLike) -> Sdf:
    """Read an SDFGen text file (GraspNet's ``textured.sdf``) as an ``Sdf``.

    Strict, like the reference reader that fails on anything else: three
    header lines (``nx ny nz`` positive ints; origin, 3 finite numbers;
    voxel size, a finite number > 0) then exactly ``nx * ny * nz`` lines of
    one finite number each (trailing blank lines are allowed, blank lines
    among the values are not).

    Raises:
      FileNotFoundError: no such file.
      ValueError: naming the file and line: not text, a header line malformed,
        too few values (truncated file) or too many, a line that is not one
        finite number.
    """
    path = pathlib.Path(path)
    where = f"read_sdf({str(path)!r})"
    if not path.is_file():
        raise FileNotFoundError(f"read_sdf: no SDF file at {str(path)!r}")
    data = path.read_bytes()
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError as e:
        raise ValueError(f"{where}: not an SDF text file (non-ASCII byte at offset {e.start})") from None
    text = text.rstrip()
    head = text.split("\n", 3)
    if len(head) < 3:
        raise ValueError(f"{where}: truncated header: expected 3 lines (nx ny nz / origin / voxel size), "
                         f"got {len(head) if text else 0}")
    dims = head[0].split()
    if len(dims) != 3 or not all(t.isdigit() and int(t) > 0 for t in dims):
        raise ValueError(f"{where}, line 1: expected the grid size 'nx ny nz' (3 positive ints), got {head[0].strip()!r}")
    nx, ny, nz = (int(t) for t in dims)
    origin = _floats(head[1], 3, "the origin 'x y z'", where, 2)
    (voxel,) = _floats(head[2], 1, "the voxel size", where, 3)
    if not voxel > 0:
        raise ValueError(f"{where}, line 3: expected a voxel size > 0, got {head[2].strip()!r}")
    n = nx * ny * nz
    body = head[3] if len(head) > 3 else ""
    lines = body.count("\n") + 1 if body else 0
    if lines < n:
        raise ValueError(f"{where}: truncated: expected {n} values ({nx} x {ny} x {nz}) after the header, "
                         f"found {lines} lines")
    if lines > n:
        raise ValueError(f"{where}: expected {n} values ({nx} x {ny} x {nz}) after the header, found {lines} "
                         f"lines (extra data from line {n + 4})")
    try:
        vals = np.loadtxt(io.StringIO(body), dtype=np.float64, comments=None, ndmin=1)
        bad = vals.ndim != 1 or vals.shape[0] != n
    except ValueError:
        bad = True
    if bad:  # locate the first bad line (error path only)
        for i, line in enumerate(body.split("\n")):
            tok = line.split()
            try:
                if len(tok) != 1:
                    raise ValueError
                float(tok[0])
            except ValueError:
                raise ValueError(f"{where}, line {i + 4}: expected one number, got {line.strip()!r}") from None
        raise ValueError(f"{where}: could not parse the {n} values")
    if not np.all(np.isfinite(vals)):
        i = int(np.argmax(~np.isfinite(vals)))
        raise ValueError(f"{where}, line {i + 4}: expected a finite number, got {vals[i]!r}")
    values = np.ascontiguousarray(vals.astype(np.float32).reshape(nz, ny, nx).transpose(2, 1, 0))
    return Sdf(values, np.asarray(origin, np.float64), float(voxel))
