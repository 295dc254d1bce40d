"""Pinhole cameras: intrinsics presets, depth image <-> points, depth PNGs.

Frames and units: the camera frame is the optical frame (x right, y down,
z forward), metres. Pixel (u, v) = (column, row) with pixel centres at integer
coordinates, as graspnetAPI's ``create_point_cloud_from_depth_image`` uses:
``x = (u - cx) z / fx``, ``y = (v - cy) z / fy``. Depth PNGs are uint16
millimetres (``factor_depth`` 1000), 0 = no measurement.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _checks, _io

DEPTH_FACTOR = 1000.0
"""Depth PNG units per metre (GraspNet ``factor_depth``)."""

MAX_DEPTH_MM = np.iinfo(np.uint16).max
"""Largest depth a uint16 millimetre PNG holds (65.535 m)."""


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.number)) or (isinstance(v, np.ndarray) and v.ndim == 0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels.

    A pytree: ``fx, fy, cx, cy`` (pixels) are leaves (so a batch of cameras can
    be vmapped); ``width`` and ``height`` are static metadata.
    """

    fx: Any
    fy: Any
    cx: Any
    cy: Any
    width: int = dataclasses.field(metadata=dict(static=True))
    height: int = dataclasses.field(metadata=dict(static=True))

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"Intrinsics.{name}: expected a positive integer, got {v!r}")
        # Values are checked when they are plain numbers (jax may rebuild the
        # pytree with tracers or placeholders; those are left alone).
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if _is_number(v) and not np.isfinite(v):
                raise ValueError(f"Intrinsics.{name}: expected a finite number, got {v!r}")
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if _is_number(v) and not v > 0:
                raise ValueError(f"Intrinsics.{name}: expected a positive focal length in pixels, got {v!r}")

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the images this camera makes."""
        return (self.height, self.width)

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K (float64 numpy; host-side)."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @classmethod
    def from_matrix(cls, k: Any, width: int, height: int) -> "Intrinsics":
        """Intrinsics from a 3x3 K (e.g. ``camK.npy`` or meta ``intrinsic_matrix``).

        Raises ``ValueError`` if K is not 3x3, not finite, has a skew term, a
        non-positive focal length, or a last row other than [0, 0, 1].
        """
        k = np.asarray(k, dtype=np.float64)
        if k.shape != (3, 3):
            raise ValueError(f"Intrinsics.from_matrix: expected a 3x3 camera matrix, got shape {k.shape}")
        if not np.all(np.isfinite(k)):
            raise ValueError(f"Intrinsics.from_matrix: camera matrix has non-finite entries:\n{k}")
        if k[0, 1] != 0 or k[1, 0] != 0 or not np.allclose(k[2], [0, 0, 1]):
            raise ValueError(
                "Intrinsics.from_matrix: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
                f"(no skew), got\n{k}"
            )
        return cls(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), int(width), int(height))

    def rescale(self, width: int, height: int) -> "Intrinsics":
        """The same camera at another resolution (image resized, not cropped).

        With pixel centres at integer coordinates, a resize by ``s = new / old``
        maps ``u -> (u + 0.5) s - 0.5``: ``fx' = s fx``, ``cx' = (cx + 0.5) s - 0.5``
        (and likewise in y with its own scale), which keeps a 3-D point on the
        same spot of the resized image (``cv2.resize`` samples this way).
        """
        width, height = int(width), int(height)
        if width <= 0 or height <= 0:
            raise ValueError(f"Intrinsics.rescale: expected a positive size, got {width}x{height}")
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, width, height
        )


REALSENSE = Intrinsics(927.17, 927.37, 651.32, 349.62, 1280, 720)
"""GraspNet-1Billion's RealSense D435 intrinsics at 1280x720."""
KINECT = Intrinsics(631.55, 631.21, 638.43, 366.50, 1280, 720)
"""GraspNet-1Billion's Azure Kinect intrinsics at 1280x720."""

PRESETS = {"realsense": REALSENSE, "kinect": KINECT}


def intrinsics_preset(camera: str, width: int = 1280, height: int = 720) -> Intrinsics:
    """The dataset camera ``camera`` ('realsense' or 'kinect') at ``width`` x ``height``."""
    if camera not in PRESETS:
        raise ValueError(f"intrinsics_preset: expected camera in {sorted(PRESETS)}, got {camera!r}")
    base = PRESETS[camera]
    return base if (width, height) == (base.width, base.height) else base.rescale(width, height)


# --------------------------------------------------------------------------
# Depth <-> points
# --------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("depth_scale", "min_depth", "max_depth"))
def depth_to_points(
    depth: jax.typing.ArrayLike,
    intrinsics: Intrinsics,
    *,
    depth_scale: float = 1.0,
    min_depth: float = 0.0,
    max_depth: float = float("inf"),
) -> tuple[jax.Array, jax.Array]:
    """Back-project a depth image to an organised point cloud (jitted).

    Args:
      depth: (..., H, W) depth along the optical axis, in units of
        ``1 / depth_scale`` metres (``depth_scale=1.0`` for metres,
        ``DEPTH_FACTOR`` for raw uint16 millimetre PNGs). (H, W) must equal
        ``intrinsics.shape``.
      intrinsics: the camera; its fields broadcast against the leading dims.
      depth_scale: depth units per metre.
      min_depth, max_depth: metres; depths outside (min_depth, max_depth]
        are invalid.

    Returns:
      points: (..., H, W, 3) float32, camera frame, metres.
      valid: (..., H, W) bool.

    Bad values are masked, never propagated: a pixel whose depth is zero,
    negative, NaN, inf or out of range gets ``valid = False`` and the point
    (0, 0, 0). Wrong shapes raise ``ValueError``.
    """
    if not isinstance(intrinsics, Intrinsics):
        raise TypeError(f"depth_to_points: expected an Intrinsics, got {type(intrinsics).__name__}")
    shape = tuple(np.shape(depth))
    if len(shape) < 2 or shape[-2:] != intrinsics.shape:
        raise ValueError(
            f"depth_to_points: expected depth of shape (..., {intrinsics.height}, {intrinsics.width}) "
            f"to match the intrinsics, got {_checks.shape_str(shape)}"
        )
    if not depth_scale > 0:
        raise ValueError(f"depth_to_points: expected depth_scale > 0, got {depth_scale}")
    z = jnp.asarray(depth).astype(jnp.float32) / jnp.float32(depth_scale)
    valid = jnp.isfinite(z) & (z > min_depth) & (z <= max_depth)
    z = jnp.where(valid, z, 0.0)
    h, w = intrinsics.shape
    u = jnp.arange(w, dtype=jnp.float32)
    v = jnp.arange(h, dtype=jnp.float32)[:, None]
    fx, fy, cx, cy = (jnp.asarray(getattr(intrinsics, k), jnp.float32)[..., None, None] for k in ("fx", "fy", "cx", "cy"))
    x = (u - cx) * z / fx
    y = (v - cy) * z / fy
    return jnp.stack([x, y, z], axis=-1), valid


@jax.jit
def project_points(points: jax.typing.ArrayLike, intrinsics: Intrinsics) -> tuple[jax.Array, jax.Array]:
    """Project camera-frame points to pixel coordinates (jitted).

    Args:
      points: (..., 3) camera frame, metres.
      intrinsics: the camera (fields broadcast against ``points[..., 0]``).

    Returns:
      uv: (..., 2) float32 (column, row); pixel centres are integers. May lie
        outside the image: see ``in_image``.
      valid: (..., ) bool, the point is finite and in front of the camera
        (z > 0). Invalid points get uv = (0, 0).
    """
    _checks.check_trailing_shape("points", points, (3,), "project_points")
    p = jnp.asarray(points).astype(jnp.float32)
    z = p[..., 2]
    valid = jnp.all(jnp.isfinite(p), axis=-1) & (z > 0)
    zs = jnp.where(valid, z, 1.0)
    xs = jnp.where(valid, p[..., 0], 0.0)
    ys = jnp.where(valid, p[..., 1], 0.0)
    fx, fy, cx, cy = (jnp.asarray(getattr(intrinsics, k), jnp.float32) for k in ("fx", "fy", "cx", "cy"))
    u = jnp.where(valid, fx * xs / zs + cx, 0.0)
    v = jnp.where(valid, fy * ys / zs + cy, 0.0)
    return jnp.stack([u, v], axis=-1), valid


def in_image(uv: jax.typing.ArrayLike, intrinsics: Intrinsics) -> jax.Array:
    """(..., ) bool: pixel coordinates (..., 2) fall inside the image.

    Pixel (i, j) covers [j - 0.5, j + 0.5) x [i - 0.5, i + 0.5), so inside
    means ``-0.5 <= u < W - 0.5`` and ``-0.5 <= v < H - 0.5``.
    """
    _checks.check_trailing_shape("uv", uv, (2,), "in_image")
    uv = jnp.asarray(uv)
    u, v = uv[..., 0], uv[..., 1]
    return (u >= -0.5) & (u < intrinsics.width - 0.5) & (v >= -0.5) & (v < intrinsics.height - 0.5)


# --------------------------------------------------------------------------
# Depth PNGs (uint16 millimetres)
# --------------------------------------------------------------------------


def metres_to_depth_mm(depth_m: Any) -> np.ndarray:
    """Metres -> uint16 millimetres, rounded to the nearest mm. Host-side.

    NaN, inf, zero and negative depths become 0 (= no measurement, how the
    dataset marks holes). Depths above 65.535 m do not fit a uint16 and raise.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    bad = ~np.isfinite(d) | (d <= 0)
    mm = np.where(bad, 0.0, np.rint(d * DEPTH_FACTOR))
    if np.any(mm > MAX_DEPTH_MM):
        raise ValueError(
            f"metres_to_depth_mm: depth up to {d[~bad].max():.3f} m does not fit a uint16 "
            f"millimetre image (max {MAX_DEPTH_MM / DEPTH_FACTOR} m)"
        )
    return mm.astype(np.uint16)


def depth_mm_to_metres(depth_mm: Any) -> np.ndarray:
    """uint16 millimetres -> float32 metres (0 stays 0 = invalid). Host-side."""
    return np.asarray(depth_mm, dtype=np.float32) / np.float32(DEPTH_FACTOR)


def write_depth_png(path: str | os.PathLike, depth_mm: Any) -> pathlib.Path:
    """Write an (H, W) uint16 millimetre depth image as a 16-bit PNG.

    Only uint16 input is accepted (convert metres with ``metres_to_depth_mm``),
    so no rounding or wrap-around happens silently. Written to a temporary
    file and renamed into place.
    """
    path = pathlib.Path(path)
    d = np.asarray(depth_mm)
    if d.dtype != np.uint16:
        raise TypeError(
            f"write_depth_png({path}): expected uint16 millimetres, got dtype {d.dtype} "
            "(use metres_to_depth_mm for metres)"
        )
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"write_depth_png({path}): expected a non-empty (H, W) image, got shape {d.shape}")
    if path.suffix.lower() != ".png":
        raise ValueError(f"write_depth_png: expected a .png path, got {path}")
    with _io.atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(tmp, np.ascontiguousarray(d)):
            raise OSError(f"write_depth_png: OpenCV could not write {path}")
    return path


def read_depth_png(path: str | os.PathLike, expected_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a 16-bit single-channel depth PNG: (H, W) uint16 millimetres.

    Raises ``FileNotFoundError`` when missing and ``ValueError`` when the file
    does not decode, is not 16-bit single-channel, or (if ``expected_shape``
    is given) has another (H, W).
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"read_depth_png: no depth image at {path}")
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise ValueError(f"read_depth_png: {path} is not a readable image (corrupt or not a PNG)")
    if d.ndim != 2 or d.dtype != np.uint16:
        raise ValueError(
            f"read_depth_png: {path}: expected a 16-bit single-channel PNG (uint16 millimetres), "
            f"got dtype {d.dtype} with shape {d.shape}"
        )
    if expected_shape is not None and d.shape != tuple(expected_shape):
        raise ValueError(f"read_depth_png: {path}: expected shape {tuple(expected_shape)}, got {d.shape}")
    return d
