"""The GraspNet-1Billion grasp record and the geometry every stage shares.

Conventions (``shared/docs/graspnet-protocol.md`` sections 1-2):

- A grasp is 17 floats ``[score, width, height, depth, R (9, row-major),
  t (3), object_id]``. ``R``'s columns are the gripper axes in the camera
  frame: x = approach (palm towards object), y = jaw-closing axis (fingers at
  y = +-width/2), z = x cross y. ``t`` (metres, camera frame) is the gripper
  origin on the object surface; the palm's inner face is at x = -0.02 and the
  fingertips reach x = +depth.
- 300 approach views from the toolkit's Fibonacci lattice; approach = -view.
- Rotation from (approach a, in-plane angle theta):
  ``y0 = normalize([-a_y, a_x, 0])`` (``[0, 1, 0]`` if a is vertical),
  ``R = [a, y0, a x y0] @ Rx(theta)``.

Everything here that takes arrays is jit/vmap-compatible except the file I/O
(``save_dump`` / ``load_dump``) and ``Grasps.to_numpy``, which are host-side.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Any, Union

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _checks, _io

GRASP_ARRAY_LEN = 17
"""Number of floats in one GraspNet grasp record."""


@dataclasses.dataclass(frozen=True)
class GripperGeometry:
    """The protocol's parallel-jaw gripper, in metres, gripper frame.

    Attributes:
      height: finger extent along z (the evaluator always uses 0.02).
      finger_width: finger thickness along y; fingers occupy
        ``|y| in (w/2, w/2 + finger_width)``.
      palm_offset: the palm's inner face is at ``x = -palm_offset``; fingers
        span ``x in (-palm_offset, depth)``.
      palm_thickness: the palm occupies
        ``x in (-palm_offset - palm_thickness, -palm_offset)``.
      max_width: widths are clipped to ``[0, max_width]``.
    """

    height: float = 0.02
    finger_width: float = 0.01
    palm_offset: float = 0.02
    palm_thickness: float = 0.01
    max_width: float = 0.1


GRIPPER = GripperGeometry()
"""The gripper every stage uses (labels, collision checks, evaluation, MJX)."""

NUM_VIEWS = 300
NUM_ANGLES = 12
GRASP_DEPTHS = (0.01, 0.02, 0.03, 0.04)
"""Label grid: 300 approach views x 12 in-plane angles x 4 depths (metres)."""


def grasp_angles(num_angles: int = NUM_ANGLES) -> np.ndarray:
    """In-plane angles of the label grid: ``k * pi / num_angles``, (A,) float32 rad."""
    return (np.arange(num_angles, dtype=np.float64) * np.pi / num_angles).astype(np.float32)


# --------------------------------------------------------------------------
# Views and rotations
# --------------------------------------------------------------------------


def generate_views(num_views: int = NUM_VIEWS, phi: float = (np.sqrt(5.0) - 1.0) / 2.0) -> np.ndarray:
    """The toolkit's Fibonacci lattice of views on the unit sphere.

    ``z_i = (2i + 1) / N - 1``, ``x_i = sqrt(1 - z_i^2) cos(2 pi i phi)``,
    ``y_i = sqrt(1 - z_i^2) sin(2 pi i phi)`` for ``i = 0..N-1``. Evaluated
    in float32 in the reference's operation order (``graspnetAPI``'s
    ``generate_views`` under numpy 1.x, whose value-based casting keeps every
    step float32), so the angles carry the same float32 rounding (up to about
    1e-4 rad for i near 300) as the views the reference labels were made with.

    Returns:
      views: (num_views, 3) float32, unit vectors pointing from the object
        towards the viewer; the approach direction of view i is ``-views[i]``.
    """
    if int(num_views) != num_views or num_views < 1:
        raise ValueError(f"generate_views: expected a positive integer num_views, got {num_views!r}")
    f32 = np.float32
    idxs = np.arange(int(num_views), dtype=f32)
    z = (f32(2) * idxs + f32(1)) / f32(num_views) - f32(1)
    r = np.sqrt(f32(1) - z**2)
    t = f32(2) * idxs * f32(np.pi) * f32(phi)
    return np.stack([r * np.cos(t), r * np.sin(t), z], axis=1).astype(f32)


def approach_to_rotation(approach: jax.typing.ArrayLike, angle: jax.typing.ArrayLike) -> jax.Array:
    """Gripper rotation from an approach vector and an in-plane angle.

    ``R = [a, y0, a x y0] @ Rx(angle)`` with ``a = approach / |approach|`` and
    ``y0 = normalize([-a_y, a_x, 0])``, or ``y0 = [0, 1, 0]`` when
    ``a_x = a_y = 0`` exactly (the protocol's vertical case). ``y0`` is
    normalised after scaling by ``max(|a_x|, |a_y|)``, so approaches within
    1e-30 of vertical still get the protocol's ``y0`` instead of an underflow.

    Args:
      approach: (..., 3) approach directions (any positive length), camera frame.
      angle: (...) in-plane angles in radians; broadcasts against ``approach[..., 0]``.

    Returns:
      (..., 3, 3) rotations whose columns are the gripper x, y, z axes.

    Bad values: a concrete zero-length or non-finite approach raises
    ``ValueError``; under ``jit`` such a row comes out NaN (never a plausible
    rotation).
    """
    _checks.check_trailing_shape("approach", approach, (3,), "approach_to_rotation")
    _checks.check_finite("approach", approach, "approach_to_rotation")
    _checks.check_finite("angle", angle, "approach_to_rotation")
    if _checks.is_concrete(approach):
        norms = np.linalg.norm(np.asarray(approach, dtype=np.float64), axis=-1)
        if np.any(norms == 0):
            raise ValueError(
                f"approach in approach_to_rotation: expected non-zero vectors, got "
                f"{int(np.sum(norms == 0))} of length 0 (first at index "
                f"{_checks.first_index(norms == 0)})"
            )
    a = jnp.asarray(approach)
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.float32)
    theta = jnp.asarray(angle, dtype=a.dtype)
    x = a / jnp.linalg.norm(a, axis=-1, keepdims=True)
    ax, ay = a[..., 0], a[..., 1]
    scale = jnp.maximum(jnp.abs(ax), jnp.abs(ay))
    vertical = scale == 0
    safe = jnp.where(vertical, 1.0, scale)
    yx = jnp.where(vertical, 0.0, -ay / safe)
    yy = jnp.where(vertical, 1.0, ax / safe)
    n = jnp.sqrt(yx * yx + yy * yy)  # >= 1 off the vertical, == 1 on it
    y0 = jnp.stack([yx / n, yy / n, jnp.zeros_like(yx)], axis=-1)
    z0 = jnp.cross(x, y0)
    c, s = jnp.cos(theta)[..., None], jnp.sin(theta)[..., None]
    x, y0, z0 = jnp.broadcast_arrays(x, y0, z0)
    y = c * y0 + s * z0
    z = c * z0 - s * y0
    x, y, z = jnp.broadcast_arrays(x, y, z)
    return jnp.stack([x, y, z], axis=-1)


def rotation_to_approach_angle(rotation: jax.typing.ArrayLike) -> tuple[jax.Array, jax.Array]:
    """Inverse of ``approach_to_rotation`` for proper rotations.

    Args:
      rotation: (..., 3, 3) gripper rotations (columns = gripper axes).

    Returns:
      approach: (..., 3) unit approach vectors (``rotation[..., :, 0]``).
      angle: (...) in-plane angle in (-pi, pi] such that
        ``approach_to_rotation(approach, angle) == rotation``.
    """
    _checks.check_trailing_shape("rotation", rotation, (3, 3), "rotation_to_approach_angle")
    r = jnp.asarray(rotation)
    approach = r[..., :, 0]
    base = approach_to_rotation(approach, jnp.zeros(approach.shape[:-1], r.dtype))
    y = r[..., :, 1]
    cos = jnp.sum(base[..., :, 1] * y, axis=-1)
    sin = jnp.sum(base[..., :, 2] * y, axis=-1)
    return approach, jnp.arctan2(sin, cos)


def view_angle_rotations(num_views: int = NUM_VIEWS, num_angles: int = NUM_ANGLES) -> jax.Array:
    """Rotations of the label grid: approach ``-views[v]``, angle ``k pi / A``.

    Returns:
      (num_views, num_angles, 3, 3) float32.
    """
    views = generate_views(num_views)
    angles = grasp_angles(num_angles)
    return approach_to_rotation(-views[:, None, :], angles[None, :])


# --------------------------------------------------------------------------
# The grasp record
# --------------------------------------------------------------------------

Array = Union[np.ndarray, jax.Array]


def _xp(x: Any):
    """numpy for host arrays (keeps dtype, exact), jax.numpy for jax arrays/tracers."""
    return jnp if isinstance(x, (jax.Array, jax.core.Tracer)) else np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Grasps:
    """A fixed-capacity batch of grasps with a validity mask (a pytree).

    Leading dimensions ``...`` are free (a frame's N grasps, or (B, N) for a
    batch); all fields share them. Fields hold numpy arrays when built from
    numpy input (exact round trips of any float dtype) and jax arrays or
    tracers otherwise.

    Attributes:
      score: (..., N) predicted quality, higher is better.
      width: (..., N) jaw opening in metres.
      height: (..., N) finger height in metres (the evaluator uses 0.02).
      depth: (..., N) fingertip depth beyond the origin along x, metres.
      rotation: (..., N, 3, 3) columns = gripper x (approach), y (jaw), z axes,
        camera frame.
      translation: (..., N, 3) gripper origin, camera frame, metres.
      object_id: (..., N) int32 object index (-1 = unknown).
      valid: (..., N) bool; False rows are padding and are never written out.
    """

    score: Array
    width: Array
    height: Array
    depth: Array
    rotation: Array
    translation: Array
    object_id: Array
    valid: Array

    @property
    def capacity(self) -> int:
        """N, the static number of rows (valid or not)."""
        return self.score.shape[-1]

    def num_valid(self) -> Array:
        """(...) number of valid rows."""
        return _xp(self.valid).sum(self.valid, axis=-1)

    @classmethod
    def from_array(cls, array: Array, *, capacity: int | None = None) -> "Grasps":
        """Split (..., N, 17) GraspNet records into fields.

        Args:
          array: (..., N, 17) float records as graspnetAPI reads them.
          capacity: if given, pad the N axis to this many rows with invalid
            rows (zeros, identity rotation, object_id -1); N > capacity raises.

        Exact: ``Grasps.from_array(a).to_array() == a`` bit for bit for
        numpy and jax input of any float dtype (object ids must be integers
        within +-2**24, which the float32 record represents exactly).
        """
        _checks.check_trailing_shape("grasp array", array, (GRASP_ARRAY_LEN,), "Grasps.from_array")
        _checks.check_float("grasp array", array, "Grasps.from_array")
        if array.ndim < 2:
            raise ValueError(f"grasp array in Grasps.from_array: expected shape (..., N, 17), got {_checks.shape_str(array.shape)}")
        xp = _xp(array)
        if _checks.is_concrete(array):
            ids = np.asarray(array[..., 16])
            bad = ~np.isfinite(ids) | (ids != np.round(ids)) | (np.abs(ids) > 2**24)
            if np.any(bad):
                i = _checks.first_index(bad)
                raise ValueError(
                    f"grasp array in Grasps.from_array: column 16 (object_id) must hold integers "
                    f"within +-2**24, got {ids[i]} at row {i}"
                )
        n = array.shape[-2]
        if capacity is not None:
            if n > capacity:
                raise ValueError(f"Grasps.from_array: got {n} grasps, more than capacity {capacity}")
            pad_row = np.zeros((GRASP_ARRAY_LEN,), array.dtype)
            pad_row[[4, 8, 12]] = 1  # identity rotation
            pad_row[16] = -1  # unknown object
            pad_row = xp.asarray(pad_row)
            pad = xp.broadcast_to(pad_row, array.shape[:-2] + (capacity - n, GRASP_ARRAY_LEN))
            valid = xp.concatenate(
                [xp.ones(array.shape[:-1], bool), xp.zeros(array.shape[:-2] + (capacity - n,), bool)], axis=-1
            )
            array = xp.concatenate([array, pad], axis=-2)
        else:
            valid = xp.ones(array.shape[:-1], bool)
        lead = array.shape[:-1]
        return cls(
            score=array[..., 0],
            width=array[..., 1],
            height=array[..., 2],
            depth=array[..., 3],
            rotation=array[..., 4:13].reshape(lead + (3, 3)),
            translation=array[..., 13:16],
            object_id=array[..., 16].astype(xp.int32),
            valid=valid,
        )

    def to_array(self) -> Array:
        """(..., N, 17) records in the score's dtype; padding rows included.

        Use ``to_numpy`` (host) to get only the valid rows.
        """
        xp = _xp(self.score)
        dt = self.score.dtype
        lead = self.score.shape
        return xp.concatenate(
            [
                xp.stack([self.score, self.width, self.height, self.depth], axis=-1).astype(dt),
                self.rotation.reshape(lead + (9,)).astype(dt),
                self.translation.astype(dt),
                self.object_id[..., None].astype(dt),
            ],
            axis=-1,
        )

    def to_numpy(self) -> np.ndarray:
        """Host-side (K, 17) array of the valid rows (for one frame: no batch dims)."""
        if self.score.ndim != 1:
            raise ValueError(
                f"Grasps.to_numpy: expected one frame's grasps with fields of shape (N,), "
                f"got score of shape {_checks.shape_str(self.score.shape)}; index the batch first"
            )
        arr = np.asarray(self.to_array())
        return arr[np.asarray(self.valid)]

    def poses(self) -> Array:
        """(..., N, 4, 4) homogeneous gripper-to-camera transforms."""
        xp = _xp(self.rotation)
        lead = self.rotation.shape[:-2]
        top = xp.concatenate([self.rotation, self.translation[..., :, None]], axis=-1)
        bottom = xp.broadcast_to(xp.asarray([0, 0, 0, 1], self.rotation.dtype), lead + (1, 4))
        return xp.concatenate([top, bottom], axis=-2)

    @classmethod
    def from_poses(
        cls,
        poses: Array,
        *,
        score: Array,
        width: Array,
        depth: Array,
        height: Array | float = GRIPPER.height,
        object_id: Array | int = -1,
        valid: Array | None = None,
    ) -> "Grasps":
        """Build grasps from (..., N, 4, 4) gripper-to-camera poses.

        ``score``, ``width``, ``depth``, ``height``, ``object_id`` broadcast to
        (..., N). A concrete pose whose 3x3 block is not a rotation (|R^T R - I|
        > 1e-4 or det < 0) or whose last row is not [0, 0, 0, 1] raises.
        """
        _checks.check_trailing_shape("poses", poses, (4, 4), "Grasps.from_poses")
        _checks.check_finite("poses", poses, "Grasps.from_poses")
        if _checks.is_concrete(poses):
            p = np.asarray(poses, dtype=np.float64)
            r = p[..., :3, :3]
            err = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max(axis=(-1, -2)) if p.size else np.zeros(0)
            det = np.linalg.det(r) if p.size else np.zeros(0)
            bottom = np.abs(p[..., 3, :] - np.array([0, 0, 0, 1.0])).max(axis=-1) if p.size else np.zeros(0)
            bad = (err > 1e-4) | (det < 0) | (bottom > 0)
            if np.any(bad):
                i = _checks.first_index(bad)
                raise ValueError(
                    f"poses in Grasps.from_poses: expected rigid transforms, pose {i} has "
                    f"|R^T R - I| = {err[i]:.2e}, det R = {det[i]:.4f}, last row {p[i][3]}"
                )
        xp = _xp(poses)
        lead = poses.shape[:-2]
        dt = poses.dtype

        def full(v, dtype):
            return xp.broadcast_to(xp.asarray(v, dtype=dtype), lead)

        return cls(
            score=full(score, dt),
            width=full(width, dt),
            height=full(height, dt),
            depth=full(depth, dt),
            rotation=poses[..., :3, :3],
            translation=poses[..., :3, 3],
            object_id=full(object_id, xp.int32),
            valid=full(True if valid is None else valid, bool),
        )


# --------------------------------------------------------------------------
# Prediction dumps: dump/scene_%04d/<camera>/%04d.npy
# --------------------------------------------------------------------------

CAMERAS = ("realsense", "kinect")


def _check_ids(scene_id: int, camera: str, frame_id: int) -> None:
    if camera not in CAMERAS:
        raise ValueError(f"camera: expected one of {CAMERAS}, got {camera!r}")
    for name, v, hi in (("scene_id", scene_id, 9999), ("frame_id", frame_id, 9999)):
        if isinstance(v, bool) or int(v) != v or not 0 <= int(v) <= hi:
            raise ValueError(f"{name}: expected an integer in [0, {hi}] (written as %04d), got {v!r}")


def dump_path(dump_root: str | os.PathLike, scene_id: int, camera: str, frame_id: int) -> pathlib.Path:
    """``<dump_root>/scene_%04d/<camera>/%04d.npy``, the reference toolkit's layout."""
    _check_ids(scene_id, camera, frame_id)
    return pathlib.Path(dump_root) / f"scene_{int(scene_id):04d}" / camera / f"{int(frame_id):04d}.npy"


def _check_records(arr: np.ndarray, where: str) -> None:
    if arr.ndim != 2 or arr.shape[1] != GRASP_ARRAY_LEN:
        raise ValueError(f"{where}: expected an (N, 17) grasp array, got shape {_checks.shape_str(arr.shape)}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{where}: expected a float grasp array, got dtype {arr.dtype}")
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        rows = np.flatnonzero(~finite)
        raise ValueError(f"{where}: {len(rows)} grasp row(s) hold NaN or inf (first: row {rows[0]})")


def save_dump(
    dump_root: str | os.PathLike,
    scene_id: int,
    camera: str,
    frame_id: int,
    grasps: Union[Grasps, np.ndarray, jax.Array],
) -> pathlib.Path:
    """Write one frame's grasps where ``GraspNetEval.eval_scene`` reads them.

    Args:
      grasps: a one-frame ``Grasps`` (only valid rows are written) or an
        (N, 17) float array. N = 0 is allowed (the file then holds a (0, 17)
        array; jaxgrasp's evaluator scores it 0, the reference crashes on it).

    The file is written to a temporary name and renamed, so a reader never
    sees half a file. Returns the path written.
    """
    path = dump_path(dump_root, scene_id, camera, frame_id)
    arr = grasps.to_numpy() if isinstance(grasps, Grasps) else np.asarray(grasps)
    _check_records(arr, f"save_dump({path})")
    with _io.atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, np.ascontiguousarray(arr), allow_pickle=False)
    return path


def load_dump(dump_root: str | os.PathLike, scene_id: int, camera: str, frame_id: int) -> np.ndarray:
    """Read one frame's (N, 17) grasp array from a dump in the reference layout.

    Raises ``FileNotFoundError`` for a missing frame and ``ValueError`` for a
    file that is not a plain (N, 17) finite float array (corrupt, pickled,
    wrong shape, NaN rows), naming the path.
    """
    path = dump_path(dump_root, scene_id, camera, frame_id)
    if not path.is_file():
        raise FileNotFoundError(f"load_dump: no grasp dump for scene {scene_id}, {camera}, frame {frame_id} at {path}")
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise ValueError(f"load_dump: {path} is not a readable .npy array ({e})") from e
    if not isinstance(arr, np.ndarray):
        raise ValueError(f"load_dump: {path} holds {type(arr).__name__}, expected an (N, 17) array")
    _check_records(arr, f"load_dump({path})")
    return arr
