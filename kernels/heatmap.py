"""HGGD's 2-D grasp representation on the image plane (Chen et al., RA-L 2023).

The Grasp Heatmap Model of HGGD encodes the ground-truth grasps projected on
the image as

* a **confidence heatmap** (H, W): a 2-D Gaussian per grasp centre, merged by
  max (``gaussian_heatmap``; decoded by ``decode_heatmap``);
* **grid attributes** on cells of side r = 8 px (``grid_attributes``;
  decoded by ``decode_grid``): per cell and per in-plane angle anchor an
  occupancy target, the angle offset from the anchor, and the mean
  normalised width and depth.

Constants and conventions come from the paper / slides (input 640 x 360,
grid r = 8, k_a anchors, heatmap threshold 0.01) and the reference code
(THU-VCLab/HGGD: ``dataset/base_grasp_dataset.py`` ``draw_gaussian``,
``get_anchor_map``; ``dataset/evaluation.py`` ``detect_2d_grasp``;
``train_utils.py`` defaults); each function says which it follows.

Image conventions are jaxgrasp's (``jaxgrasp.camera``): arrays are (H, W)
row-major, a point is ``uv = (u, v) = (column, row)`` in pixels with pixel
centres at integers, so pixel (i, j) covers [j - 0.5, j + 0.5) x
[i - 0.5, i + 0.5). (HGGD stores its maps transposed, (W, H); ours are
(H, W) and channels-last.)

Speed: the heatmap never builds a (G, H, W) tensor. Each grasp's Gaussian is
evaluated on a static (2R+1)^2 window as an outer product of two 1-D
profiles and merged with ONE windowed ``lax.scatter_max`` into a padded
image (an XLA scatter whose updates are whole windows: G index computations,
not G (2R+1)^2). The grid encoder is one scatter-add of G x 5 values.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxgrasp import _checks

from .anchors import uniform_anchors

__all__ = [
    "HGGD_CELL",
    "HGGD_CENTER_MIN_DISTANCE",
    "HGGD_DEPTH_NORM",
    "HGGD_HEATMAP_THRESHOLD",
    "HGGD_NUM_ANCHORS",
    "HGGD_RADIUS",
    "HGGD_SIGMA",
    "HGGD_WIDTH_NORM",
    "GridAttributes",
    "GridGrasps",
    "HeatmapPeaks",
    "decode_grid",
    "decode_heatmap",
    "gaussian_heatmap",
    "greedy_center_nms",
    "grid_attributes",
]

# HGGD defaults (train_utils.py / demo.py / *.sh of THU-VCLab/HGGD).
HGGD_RADIUS = 10  # --sigma 10: the Gaussian's half-window, px
HGGD_SIGMA = (2 * HGGD_RADIUS + 1) / 6.0  # draw_umich_gaussian: sigma = diameter / 6 = 3.5 px
HGGD_CELL = 8  # --ratio 8 / --grid-size 8
HGGD_NUM_ANCHORS = 6  # --anchor-k 6 (in-plane theta anchors)
HGGD_WIDTH_NORM = 50.0  # --anchor-w 50 (px at 640 x 360)
HGGD_DEPTH_NORM = 0.04  # 2 * --anchor-z (anchor_z = 20 mm), here in metres
HGGD_HEATMAP_THRESHOLD = 0.01  # --heatmap-thres 0.01
HGGD_CENTER_MIN_DISTANCE = 8.0  # draw_gaussian(rect_points, min_dis=ratio)


# --------------------------------------------------------------------------
# Argument checks
# --------------------------------------------------------------------------


def _check_int(name: str, x, where: str, lo: int) -> int:
    if not isinstance(x, (int, np.integer)) or isinstance(x, bool) or x < lo:
        raise ValueError(f"{name} in {where}: expected a Python int >= {lo}, got {x!r}")
    return int(x)


def _check_image_shape(shape, where: str) -> tuple[int, int]:
    ok = isinstance(shape, (tuple, list)) and len(shape) == 2 and all(
        isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s > 0 for s in shape
    )
    if not ok:
        raise ValueError(f"shape in {where}: expected (H, W), two Python ints > 0, got {shape!r}")
    return int(shape[0]), int(shape[1])


# The wrappers only check and pass the arguments on (no eager device op):
# casts, default masks and default anchors are made inside the jitted
# implementations, so a call costs one dispatch.




def _centers_arg(centers_uv, where: str):
    centers_uv = _checks.as_array(centers_uv)
    _checks.check_float("centers_uv", centers_uv, where)
    s = tuple(np.shape(centers_uv))
    if len(s) != 2 or s[1] != 2:
        raise ValueError(f"centers_uv in {where}: expected shape (G, 2) (u, v) pixels, got {_checks.shape_str(s)}")
    return centers_uv


def _vector_arg(x, n: int, name: str, where: str):
    x = _checks.as_array(x)
    _checks.check_float(name, x, where)
    if tuple(np.shape(x)) != (n,):
        raise ValueError(f"{name} in {where}: expected shape ({n},), got {_checks.shape_str(np.shape(x))}")
    return x




def _mask_in(mask, n: int) -> jax.Array:
    """Inside jit: the mask, or all True for None."""
    return jnp.ones((n,), bool) if mask is None else mask


def _scalar_arg(name: str, x, where: str, positive: bool = False):
    if np.ndim(x) != 0:
        raise ValueError(f"{name} in {where}: expected a scalar, got shape {_checks.shape_str(np.shape(x))}")
    if positive and _checks.is_concrete(x) and not (np.isfinite(x) and x > 0):
        raise ValueError(f"{name} in {where}: expected a finite value > 0, got {x!r}")
    return x


def _anchors_arg(anchors, num_anchors, where: str):
    """(anchors or None, k_a); None means uniform_anchors(k_a), built inside jit."""
    if anchors is None:
        k = HGGD_NUM_ANCHORS if num_anchors is None else _check_int("num_anchors", num_anchors, where, 1)
        return None, k
    anchors = _checks.as_array(anchors)
    _checks.check_float("anchors", anchors, where)
    _checks.check_ndim("anchors", anchors, 1, "shape (k_a,)", where)
    k = np.shape(anchors)[0]
    if k < 1:
        raise ValueError(f"anchors in {where}: expected shape (k_a,) with k_a >= 1, got (0,)")
    if num_anchors is not None and num_anchors != k:
        raise ValueError(f"num_anchors in {where}: got {num_anchors!r} but anchors has {k} entries")
    _checks.check_finite("anchors", anchors, where)
    return anchors, k


def _anchors_in(anchors, k: int) -> jax.Array:
    return jnp.asarray(uniform_anchors(k)) if anchors is None else jnp.asarray(anchors, jnp.float32)


def _wrap_pi(x: jax.Array) -> jax.Array:
    """Angle(s) wrapped into [-pi/2, pi/2) (period pi: a parallel-jaw grasp)."""
    return x - jnp.float32(np.pi) * jnp.floor(x / jnp.float32(np.pi) + 0.5)


def _pixel(x: jax.Array) -> jax.Array:
    """Index of the pixel containing coordinate x (pixel centres at integers)."""
    return jnp.floor(x + 0.5)


# --------------------------------------------------------------------------
# Gaussian confidence heatmap
# --------------------------------------------------------------------------


def gaussian_heatmap(
    centers_uv: jax.typing.ArrayLike,
    widths: jax.typing.ArrayLike | None,
    shape: tuple[int, int],
    mask: jax.typing.ArrayLike | None = None,
    *,
    sigma_scale: float = 0.0,
    min_sigma: float = HGGD_SIGMA,
    radius: int = HGGD_RADIUS,
    round_centers: bool = True,
) -> jax.Array:
    """HGGD grasp-confidence heatmap: a Gaussian per grasp centre, merged by max (jitted).

    Pixel (i, j) takes ``max_g exp(-((j - u_g)^2 + (i - v_g)^2) / (2 sigma_g^2))``
    over the grasps g whose window contains it: the window is the square of
    half-side ``radius`` px around the centre's pixel
    ``(floor(v_g + 0.5), floor(u_g + 0.5))``; pixels outside every window are
    0. With ``round_centers`` the centre is first moved to its pixel centre,
    so the heatmap is exactly 1 at that pixel (what HGGD's penalty-reduced
    focal loss treats as positives).

    sigma: ``sigma_g = max(min_sigma, sigma_scale * widths[g])``. The paper
    says sigma "depends on the grasp width"; the released code draws a fixed
    kernel (``draw_umich_gaussian`` with radius ``--sigma 10``:
    sigma = (2*10 + 1)/6 = 3.5 px, window 21 x 21). The defaults
    (``sigma_scale=0``, ``min_sigma=3.5``, ``radius=10``, ``round_centers``)
    reproduce that code exactly (HGGD additionally zeroes values below
    2.2e-16 of the peak; with these constants none exist in the window).
    For a width rule pass ``sigma_scale`` > 0 with widths in pixels (or in
    any unit, ``sigma_scale`` being pixels of sigma per unit of width; for
    metric widths convert per grasp first: ``w_px = w_m * fx / z``) and a
    ``radius`` of about 3 * the largest sigma (the window is static).

    HGGD also drops a grasp whose centre lies within 8 px of an earlier kept
    one before drawing: that is ``greedy_center_nms`` (pass its result as
    ``mask``).

    Args:
      centers_uv: (G, 2) float, grasp centres (u, v) = (column, row), pixels,
        pixel centres at integers. G may be 0.
      widths: (G,) float grasp widths (pixels, see above) or None; used only
        when ``sigma_scale != 0`` (then required).
      shape: (H, W) static Python ints > 0 (HGGD: (360, 640)).
      mask: (G,) bool or None; False grasps contribute nothing.
      sigma_scale: static float >= 0, sigma per unit width.
      min_sigma: static float > 0, pixels.
      radius: static int >= 0, half-side of the window, pixels.
      round_centers: static bool, snap centres to their pixel centre.

    Returns:
      (H, W) float32 heatmap in [0, 1]. All zeros when G == 0 or every grasp
      is masked.

    Grasps with a non-finite centre or width, or whose centre pixel is
    outside the image, are ignored (masked, also under jit); a grasp near
    the border draws only the in-image part of its window.

    Raises:
      ValueError: centers_uv not (G, 2); widths / mask not (G,); widths None
        with ``sigma_scale != 0``; shape not two ints > 0; bad static
        parameters. TypeError: non-float centres / widths, non-bool mask.
    """
    where = "gaussian_heatmap"
    c = _centers_arg(centers_uv, where)
    g = c.shape[0]
    hw = _check_image_shape(shape, where)
    radius = _check_int("radius", radius, where, 0)
    if not (isinstance(sigma_scale, (int, float)) and sigma_scale >= 0):
        raise ValueError(f"sigma_scale in {where}: expected a float >= 0, got {sigma_scale!r}")
    if not (isinstance(min_sigma, (int, float)) and min_sigma > 0 and math.isfinite(min_sigma)):
        raise ValueError(f"min_sigma in {where}: expected a finite float > 0, got {min_sigma!r}")
    if sigma_scale != 0:
        if widths is None:
            raise ValueError(f"widths in {where}: required (shape ({g},)) when sigma_scale != 0")
        w = _vector_arg(widths, g, "widths", where)
    else:
        if widths is not None:
            _vector_arg(widths, g, "widths", where)
        w = None
    valid = _checks.check_mask(mask, g, "mask", where)
    return _heatmap_impl(c, w, valid, hw, float(sigma_scale), float(min_sigma), radius, bool(round_centers))


@functools.partial(jax.jit, static_argnames=("shape", "sigma_scale", "min_sigma", "radius", "round_centers"))
def _heatmap_impl(c, widths, valid, shape, sigma_scale, min_sigma, radius, round_centers):
    h, w = shape
    r = radius
    c = jnp.asarray(c, jnp.float32)
    valid = _mask_in(valid, c.shape[0])
    pu, pv = _pixel(c[:, 0]), _pixel(c[:, 1])
    ok = valid & (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)  # False for NaN centres too
    if sigma_scale == 0:
        sigma = jnp.full(c.shape[:1], min_sigma, jnp.float32)
    else:
        sigma = jnp.maximum(jnp.float32(min_sigma), jnp.float32(sigma_scale) * jnp.asarray(widths, jnp.float32))
        ok = ok & jnp.isfinite(sigma)
    cu, cv = (pu, pv) if round_centers else (c[:, 0], c[:, 1])
    pu = jnp.where(ok, pu, 0.0)
    pv = jnp.where(ok, pv, 0.0)
    cu = jnp.where(ok, cu, 0.0)
    cv = jnp.where(ok, cv, 0.0)
    coef = jnp.where(ok, -0.5 / (sigma * sigma), 0.0)[:, None]
    off = jnp.arange(-r, r + 1, dtype=jnp.float32)[None, :]
    dx = (pu[:, None] + off) - cu[:, None]
    dy = (pv[:, None] + off) - cv[:, None]
    gx = jnp.exp(dx * dx * coef)  # (G, 2R+1) 1-D profiles: exp separates
    gy = jnp.exp(dy * dy * coef)
    win = jnp.where(ok[:, None, None], gy[:, :, None] * gx[:, None, :], 0.0)
    # Window top-left corner in the image padded by R on each side is the
    # centre pixel itself, always in bounds for ok grasps; others add zeros.
    idx = jnp.stack([pv, pu], axis=-1).astype(jnp.int32)
    dnums = lax.ScatterDimensionNumbers(
        update_window_dims=(1, 2), inserted_window_dims=(), scatter_dims_to_operand_dims=(0, 1)
    )
    out = lax.scatter_max(
        jnp.zeros((h + 2 * r, w + 2 * r), jnp.float32),
        idx,
        win,
        dnums,
        indices_are_sorted=False,
        unique_indices=False,
        mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS,
    )
    return out[r : r + h, r : r + w]


def greedy_center_nms(
    centers_uv: jax.typing.ArrayLike,
    min_distance: float = HGGD_CENTER_MIN_DISTANCE,
    mask: jax.typing.ArrayLike | None = None,
    *,
    round_centers: bool = True,
) -> jax.Array:
    """HGGD's centre thinning before drawing the heatmap (jitted).

    ``draw_gaussian(rect_points, min_dis=8)`` keeps a grasp only if its
    centre is at least ``min_distance`` px (Euclidean) from every grasp kept
    before it, in label order. This is that greedy pass as a
    ``lax.fori_loop`` over the G grasps (O(G^2) work, G sequential steps).
    With ``round_centers`` distances are measured between pixel centres
    (HGGD truncates to int; we use jaxgrasp's pixel convention).

    Args:
      centers_uv: (G, 2) float, pixels (u, v).
      min_distance: float (may be traced), pixels; <= 0 keeps every valid grasp.
      mask: (G,) bool or None; masked grasps are never kept and never suppress.
      round_centers: static bool.

    Returns:
      (G,) bool, the kept grasps (a subset of the valid ones). Non-finite
      centres are never kept.

    Raises:
      ValueError / TypeError: as ``gaussian_heatmap`` for centers_uv / mask.
    """
    where = "greedy_center_nms"
    c = _centers_arg(centers_uv, where)
    valid = _checks.check_mask(mask, c.shape[0], "mask", where)
    if np.ndim(min_distance) != 0:
        raise ValueError(f"min_distance in {where}: expected a scalar, got shape {np.shape(min_distance)}")
    return _nms_impl(c, valid, min_distance, bool(round_centers))


@functools.partial(jax.jit, static_argnames=("round_centers",))
def _nms_impl(c, valid, min_distance, round_centers):
    if c.shape[0] == 0:
        return jnp.zeros((0,), bool)
    c = jnp.asarray(c, jnp.float32)
    min_distance = jnp.asarray(min_distance, jnp.float32)
    valid = _mask_in(valid, c.shape[0]) & jnp.all(jnp.isfinite(c), axis=-1)
    c = jnp.where(valid[:, None], c, 0.0)
    if round_centers:
        c = _pixel(c)
    md2 = jnp.where(min_distance > 0, min_distance * min_distance, 0.0)

    def body(i, keep):
        d = c - c[i]
        d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
        conflict = jnp.any(keep & (d2 < md2))
        return keep.at[i].set(valid[i] & ~conflict)

    return lax.fori_loop(0, c.shape[0], body, jnp.zeros(c.shape[:1], bool))


class HeatmapPeaks(NamedTuple):
    """Result of ``decode_heatmap`` (a pytree).

    uv: (k, 2) float32 (u, v) = (column, row) pixels of the peaks, best
      first; (0, 0) for invalid entries.
    score: (k,) float32 heatmap value at the peak pixel; 0 for invalid.
    valid: (k,) bool, a peak above the threshold (the first ``count`` entries).
    count: () int32 number of valid peaks (<= k).
    """

    uv: jax.Array
    score: jax.Array
    valid: jax.Array
    count: jax.Array


def decode_heatmap(
    heatmap: jax.typing.ArrayLike,
    k: int,
    threshold: float = HGGD_HEATMAP_THRESHOLD,
    *,
    window: int = 3,
    cell: int | None = None,
    refine: bool = False,
) -> HeatmapPeaks:
    """Top-k local maxima of a heatmap: the inverse of ``gaussian_heatmap`` (jitted).

    Two candidate rules:

    * ``cell=None`` (CenterNet-style max-pool NMS): a pixel is a peak when it
      equals the maximum of the ``window`` x ``window`` neighbourhood around
      it (plateaus give several peaks) and exceeds ``threshold``.
    * ``cell=r`` (HGGD's ``select_2d_center``, reduce='max'): one candidate
      per r x r cell, the cell's maximum pixel (first in row-major order on
      ties), kept when above ``threshold``. HGGD pads each cell by 1 px
      when searching its maximum; we do not (cells do not overlap).
      (H, W) must be divisible by r.

    The top ``k`` candidates by value are returned, best first (ties: lower
    flat index first). NaN pixels are never peaks.

    ``refine`` adds a sub-pixel offset per axis from the parabola through the
    logs of the peak and its two neighbours (exact for an isolated
    untruncated Gaussian, i.e. ``gaussian_heatmap(..., round_centers=False)``),
    clipped to [-0.5, 0.5]; no offset on an axis at the border or where the
    log-profile is not strictly concave.

    Args:
      heatmap: (H, W) float heatmap (any range; HGGD: sigmoid scores).
      k: static int, 1 <= k <= number of candidates (H*W, or cells).
      threshold: float (may be traced); candidates need value > threshold
        (HGGD ``--heatmap-thres 0.01``).
      window: static odd int >= 1 (``cell=None`` only).
      cell: None or static int >= 1 dividing H and W.
      refine: static bool.

    Returns:
      ``HeatmapPeaks(uv (k, 2) float32, score (k,) float32, valid (k,) bool,
      count () int32)``.

    Raises:
      ValueError: heatmap not 2-D, k out of range, even window, cell not
        dividing the shape. TypeError: heatmap not floating point.
    """
    where = "decode_heatmap"
    _checks.check_float("heatmap", heatmap, where)
    _checks.check_ndim("heatmap", heatmap, 2, "shape (H, W)", where)
    h, w = np.shape(heatmap)
    if cell is None:
        window = _check_int("window", window, where, 1)
        if window % 2 == 0:
            raise ValueError(f"window in {where}: expected an odd int, got {window}")
        n_cand = h * w
    else:
        cell = _check_int("cell", cell, where, 1)
        if h % cell or w % cell:
            raise ValueError(f"cell in {where}: expected a divisor of the heatmap shape {(h, w)}, got {cell}")
        n_cand = (h // cell) * (w // cell)
    k = _check_int("k", k, where, 1)
    if k > n_cand:
        raise ValueError(f"k in {where}: expected 1 <= k <= {n_cand} candidates, got {k}")
    if np.ndim(threshold) != 0:
        raise ValueError(f"threshold in {where}: expected a scalar, got shape {np.shape(threshold)}")
    return _decode_heatmap_impl(_checks.as_array(heatmap), threshold, k, window, cell, bool(refine))


@functools.partial(jax.jit, static_argnames=("k", "window", "cell", "refine"))
def _decode_heatmap_impl(hm, threshold, k, window, cell, refine):
    h, w = hm.shape
    hm = jnp.asarray(hm, jnp.float32)
    threshold = jnp.asarray(threshold, jnp.float32)
    neg = jnp.float32(-jnp.inf)
    hm = jnp.where(jnp.isnan(hm), neg, hm)
    if cell is None:
        pooled = lax.reduce_window(hm, neg, lax.max, (window, window), (1, 1), "SAME")
        cand = jnp.where((hm >= pooled) & (hm > threshold), hm, neg).reshape(-1)
        top, flat = lax.top_k(cand, k)
        rows, cols = flat // w, flat % w
    else:
        hc, wc = h // cell, w // cell
        blocks = hm.reshape(hc, cell, wc, cell).transpose(0, 2, 1, 3).reshape(hc * wc, cell * cell)
        j = jnp.argmax(blocks, axis=1)
        best = jnp.take_along_axis(blocks, j[:, None], axis=1)[:, 0]
        top, ci = lax.top_k(jnp.where(best > threshold, best, neg), k)
        jj = j[ci]
        rows = (ci // wc) * cell + jj // cell
        cols = (ci % wc) * cell + jj % cell
    valid = top > neg
    u = cols.astype(jnp.float32)
    v = rows.astype(jnp.float32)
    if refine:
        tiny = jnp.float32(1e-30)
        lg = lambda a: jnp.log(jnp.maximum(a, tiny))  # noqa: E731
        centre = lg(hm[rows, cols])

        def offset(lo, hi, inside):
            den = lo - 2.0 * centre + hi
            ok = inside & (den < 0)
            d = jnp.where(ok, 0.5 * (lo - hi) / jnp.where(ok, den, -1.0), 0.0)
            return jnp.clip(d, -0.5, 0.5)

        cl, cr = jnp.maximum(cols - 1, 0), jnp.minimum(cols + 1, w - 1)
        rt, rb = jnp.maximum(rows - 1, 0), jnp.minimum(rows + 1, h - 1)
        u = u + offset(lg(hm[rows, cl]), lg(hm[rows, cr]), (cols > 0) & (cols < w - 1))
        v = v + offset(lg(hm[rt, cols]), lg(hm[rb, cols]), (rows > 0) & (rows < h - 1))
    uv = jnp.where(valid[:, None], jnp.stack([u, v], axis=-1), 0.0)
    return HeatmapPeaks(uv, jnp.where(valid, top, 0.0), valid, jnp.sum(valid, dtype=jnp.int32))


# --------------------------------------------------------------------------
# Grid attributes (theta anchors, width, depth) on r x r cells
# --------------------------------------------------------------------------


class GridAttributes(NamedTuple):
    """Per-cell HGGD attribute maps, channels-last (a pytree; Hc = H/r, Wc = W/r).

    The four decoded fields come first; the rest have defaults so the
    network's predictions can be wrapped as
    ``GridAttributes(occupancy, angle_offset, width, depth)`` for ``decode_grid``.

    occupancy: (Hc, Wc, k_a) float32, ``2 sigmoid(n) - 1 = tanh(n / 2)`` of the
      number n of grasps in the cell assigned to the anchor (HGGD cls target:
      0 empty, 0.46 for one grasp, -> 1).
    angle_offset: (Hc, Wc, k_a) float32, mean of ``wrap_pi(theta - anchor) /
      (pi / k_a)`` over those grasps (HGGD: in [-0.5, 0.5) for uniform anchors).
    width: (Hc, Wc, k_a) float32, mean of ``log(width / width_norm)`` (HGGD's
      log-normalised width; a geometric mean of the widths).
    depth: (Hc, Wc, k_a) float32, mean of ``clip(depth / depth_norm, -0.5, 0.5)``
      over the grasps with a known depth.
    count: (Hc, Wc, k_a) int32, n.
    depth_count: (Hc, Wc, k_a) int32, grasps contributing to ``depth``.
    cell_width: (Hc, Wc) float32, mean normalised width over all the cell's grasps.
    cell_depth: (Hc, Wc) float32, mean normalised depth over all the cell's
      grasps with a known depth.
    mask: (Hc, Wc) bool, the cell holds at least one grasp.

    Empty entries (n = 0) are 0 in every float field.
    """

    occupancy: jax.Array
    angle_offset: jax.Array
    width: jax.Array
    depth: jax.Array
    count: jax.Array | None = None
    depth_count: jax.Array | None = None
    cell_width: jax.Array | None = None
    cell_depth: jax.Array | None = None
    mask: jax.Array | None = None


def grid_attributes(
    centers_uv: jax.typing.ArrayLike,
    angles: jax.typing.ArrayLike,
    widths: jax.typing.ArrayLike,
    depths: jax.typing.ArrayLike,
    shape: tuple[int, int],
    cell: int = HGGD_CELL,
    num_anchors: int | None = None,
    anchors: jax.typing.ArrayLike | None = None,
    width_norm: float = HGGD_WIDTH_NORM,
    depth_norm: float = HGGD_DEPTH_NORM,
    mask: jax.typing.ArrayLike | None = None,
    depth_mask: jax.typing.ArrayLike | None = None,
) -> GridAttributes:
    """HGGD grid-based attribute targets (``get_anchor_map``) on r x r cells (jitted).

    Each valid grasp falls in the cell ``(floor((v + 0.5) / r), floor((u + 0.5) / r))``
    (the cell of its centre pixel) and is assigned to the anchor nearest its
    in-plane angle theta, distances taken modulo pi (a parallel-jaw grasp is
    symmetric; HGGD's theta lies in [-pi/2, pi/2)). Its targets are

    * angle offset ``wrap_pi(theta - anchor) / (pi / k_a)`` (HGGD's
      ``delta_theta / anchor_step - 0.5``, in [-0.5, 0.5) for uniform
      anchors; the same normalisation is used for non-uniform anchors);
    * width ``log(width / width_norm)`` (HGGD ``log(width / anchor_w)``,
      anchor_w = 50 px at 640 x 360);
    * depth ``clip(depth / depth_norm, -0.5, 0.5)`` (HGGD ``(grasp depth -
      median observed depth) / (2 anchor_z)``, anchor_z = 20 mm, clipped).

    and every (cell, anchor) entry holds the MEAN over its grasps (HGGD adds,
    then divides by the count), the count, and the occupancy
    ``2 sigmoid(count) - 1``. Like HGGD the width / depth / offset are kept
    per anchor; cell-level means over all anchors are returned too.

    Anchors: ``k_a`` uniform anchors ``-pi/2 + (i + 0.5) pi / k_a`` (HGGD,
    ``--anchor-k 6``), or any given (k_a,) array (e.g. from
    ``shift_anchors``), radians.

    Args:
      centers_uv: (G, 2) float, grasp centres (u, v), pixels. G may be 0.
      angles: (G,) float, in-plane angle theta, radians (any range; period pi).
      widths: (G,) float > 0, grasp widths in the unit of ``width_norm``
        (HGGD: pixels at the heatmap resolution).
      depths: (G,) float, the depth quantity to encode in the unit of
        ``depth_norm`` (HGGD: grasp depth minus the observed depth at the
        centre; here metres by default).
      shape: (H, W) static ints > 0, each divisible by ``cell``.
      cell: static int >= 1, cell side r, pixels (HGGD 8).
      num_anchors: static int >= 1 or None (6, or len(anchors)).
      anchors: (k_a,) float or None, radians, finite.
      width_norm, depth_norm: floats > 0 (may be traced).
      mask: (G,) bool or None; False grasps are ignored.
      depth_mask: (G,) bool or None; False grasps count everywhere except in
        the depth means (HGGD: observed depth missing at the centre).

    Returns:
      ``GridAttributes`` of (H/r, W/r, k_a) / (H/r, W/r) arrays (see there).
      All-empty (zeros, mask False) when G == 0 or all grasps are masked.

    Grasps with non-finite centre / angle / width, width <= 0, or a centre
    pixel outside the image are ignored (masked, also under jit); a
    non-finite depth only drops the grasp from the depth means.

    Raises:
      ValueError: centers_uv not (G, 2); other per-grasp arrays not (G,);
        shape not two ints > 0 or not divisible by cell (we raise instead
        of HGGD's silent floor); num_anchors / anchors mismatch; a
        concrete width_norm / depth_norm <= 0. TypeError: non-float arrays,
        non-bool masks.
    """
    where = "grid_attributes"
    c = _centers_arg(centers_uv, where)
    g = c.shape[0]
    h, w = _check_image_shape(shape, where)
    cell = _check_int("cell", cell, where, 1)
    if h % cell or w % cell:
        raise ValueError(f"cell in {where}: expected a divisor of shape {(h, w)} (H and W), got {cell}")
    a = _vector_arg(angles, g, "angles", where)
    wd = _vector_arg(widths, g, "widths", where)
    dp = _vector_arg(depths, g, "depths", where)
    anc, k = _anchors_arg(anchors, num_anchors, where)
    valid = _checks.check_mask(mask, g, "mask", where)
    dvalid = _checks.check_mask(depth_mask, g, "depth_mask", where)
    wn = _scalar_arg("width_norm", width_norm, where, positive=True)
    dn = _scalar_arg("depth_norm", depth_norm, where, positive=True)
    return _grid_impl(c, a, wd, dp, valid, dvalid, anc, wn, dn, (h, w), cell, k)


@functools.partial(jax.jit, static_argnames=("shape", "cell", "k"))
def _grid_impl(c, angles, widths, depths, valid, dvalid, anchors, width_norm, depth_norm, shape, cell, k):
    h, w = shape
    hc, wc = h // cell, w // cell
    c, angles, widths, depths = (jnp.asarray(x, jnp.float32) for x in (c, angles, widths, depths))
    width_norm = jnp.asarray(width_norm, jnp.float32)
    depth_norm = jnp.asarray(depth_norm, jnp.float32)
    valid = _mask_in(valid, c.shape[0])
    dvalid = _mask_in(dvalid, c.shape[0])
    anchors = _anchors_in(anchors, k)
    ci = jnp.floor((c[:, 1] + 0.5) / cell)
    cj = jnp.floor((c[:, 0] + 0.5) / cell)
    ok = (
        valid
        & (ci >= 0) & (ci < hc) & (cj >= 0) & (cj < wc)
        & jnp.isfinite(angles) & jnp.isfinite(widths) & (widths > 0)
    )
    theta = jnp.where(ok, angles, 0.0)
    r = _wrap_pi(theta[:, None] - anchors[None, :])  # (G, k_a)
    ai = jnp.argmin(jnp.abs(r), axis=1)
    off = jnp.take_along_axis(r, ai[:, None], axis=1)[:, 0] / jnp.float32(np.pi / k)
    wt = jnp.log(jnp.where(ok, widths, width_norm) / width_norm)
    dok = ok & dvalid & jnp.isfinite(depths)
    dt = jnp.clip(jnp.where(dok, depths, 0.0) / depth_norm, -0.5, 0.5)
    one = jnp.ones_like(off)
    vals = jnp.stack([one, off, wt, dok.astype(jnp.float32), jnp.where(dok, dt, 0.0)], axis=-1)
    vals = jnp.where(ok[:, None], vals, 0.0)
    nbin = hc * wc * k
    b = (jnp.where(ok, ci, 0).astype(jnp.int32) * wc + jnp.where(ok, cj, 0).astype(jnp.int32)) * k + ai.astype(jnp.int32)
    b = jnp.where(ok, b, nbin)  # masked grasps go out of range and are dropped
    sums = jnp.zeros((nbin, 5), jnp.float32).at[b].add(vals, mode="drop").reshape(hc, wc, k, 5)
    n = sums[..., 0]
    nd = sums[..., 3]
    mean = lambda s, m: jnp.where(m > 0, s / jnp.maximum(m, 1.0), 0.0)  # noqa: E731
    cs = jnp.sum(sums, axis=2)  # (Hc, Wc, 5) cell totals
    return GridAttributes(
        occupancy=2.0 * jax.nn.sigmoid(n) - 1.0,
        angle_offset=mean(sums[..., 1], n),
        width=mean(sums[..., 2], n),
        depth=mean(sums[..., 4], nd),
        count=jnp.round(n).astype(jnp.int32),
        depth_count=jnp.round(nd).astype(jnp.int32),
        cell_width=mean(cs[..., 2], cs[..., 0]),
        cell_depth=mean(cs[..., 4], cs[..., 3]),
        mask=cs[..., 0] > 0,
    )


class GridGrasps(NamedTuple):
    """Result of ``decode_grid``: R = num_rotations grasps per query point (a pytree).

    uv: (P, R, 2) float32, the query centre (u, v) pixels (repeated over R).
    angle: (P, R) float32, in-plane angle theta in [-pi/2, pi/2), radians.
    width: (P, R) float32, in the unit of ``width_norm``.
    depth: (P, R) float32, in the unit of ``depth_norm``.
    score: (P, R) float32, occupancy of the chosen anchor.
    anchor: (P, R) int32, anchor index (best occupancy first).
    valid: (P, R) bool. Invalid entries are 0 (anchor 0).
    """

    uv: jax.Array
    angle: jax.Array
    width: jax.Array
    depth: jax.Array
    score: jax.Array
    anchor: jax.Array
    valid: jax.Array


def decode_grid(
    attrs: GridAttributes,
    centers_uv: jax.typing.ArrayLike,
    valid: jax.typing.ArrayLike | None = None,
    *,
    anchors: jax.typing.ArrayLike | None = None,
    cell: int = HGGD_CELL,
    num_rotations: int = 1,
    width_norm: float = HGGD_WIDTH_NORM,
    depth_norm: float = HGGD_DEPTH_NORM,
    min_score: float = 0.0,
) -> GridGrasps:
    """Inverse of ``grid_attributes`` (HGGD ``detect_2d_grasp``) at query centres (jitted).

    For each query centre (e.g. ``decode_heatmap(...).uv``; pass cell-centre
    pixels ``(r j + (r-1)/2, r i + (r-1)/2)`` to select cells directly) the
    cell containing it is read, its ``num_rotations`` anchors with the
    highest occupancy are taken (HGGD ``--rotation-num 1``) and each gives

    * ``angle = wrap_pi(anchor + angle_offset * pi / k_a)`` in [-pi/2, pi/2),
    * ``width = width_norm * exp(width)``,  ``depth = depth * depth_norm``.

    Network outputs are used as they come: HGGD first applies sigmoid to the
    occupancy and clamps offsets (theta, depth to [-0.5, 0.5], width to
    [-1, 1]); do that before calling.

    Args:
      attrs: ``GridAttributes`` (only occupancy, angle_offset, width, depth
        are read: (Hc, Wc, k_a) float arrays of one shape).
      centers_uv: (P, 2) float, query centres (u, v), pixels.
      valid: (P,) bool or None (e.g. ``HeatmapPeaks.valid``).
      anchors: (k_a,) float or None (uniform); must be those used to encode.
      cell: static int >= 1, cell side, pixels.
      num_rotations: static int in [1, k_a].
      width_norm, depth_norm: floats > 0 (may be traced).
      min_score: float (may be traced); an entry is valid only if its
        occupancy > min_score (0: for targets, an occupied anchor).

    Returns:
      ``GridGrasps`` of (P, R) / (P, R, 2) arrays. A query that is invalid,
      non-finite or outside the grid gives invalid entries.

    Raises:
      ValueError: attribute maps not one (Hc, Wc, k_a) shape, anchors of
        another length, centers_uv not (P, 2), valid not (P,), bad static
        ints. TypeError: non-float maps / centres, non-bool valid.
    """
    where = "decode_grid"
    maps = []
    for name in ("occupancy", "angle_offset", "width", "depth"):
        x = getattr(attrs, name, None)
        if x is None:
            raise ValueError(f"attrs in {where}: expected a GridAttributes with field {name!r}")
        _checks.check_float(f"attrs.{name}", x, where)
        maps.append(x)
    s = tuple(np.shape(maps[0]))
    if len(s) != 3:
        raise ValueError(f"attrs.occupancy in {where}: expected shape (Hc, Wc, k_a), got {_checks.shape_str(s)}")
    for name, x in zip(("angle_offset", "width", "depth"), maps[1:]):
        if tuple(np.shape(x)) != s:
            raise ValueError(
                f"attrs.{name} in {where}: expected shape {_checks.shape_str(s)} (as occupancy), "
                f"got {_checks.shape_str(np.shape(x))}"
            )
    k = s[2]
    anc, ka = _anchors_arg(anchors, None if anchors is not None else k, where)
    if ka != k:
        raise ValueError(f"anchors in {where}: expected {k} anchors (attrs has k_a = {k}), got {ka}")
    c = _centers_arg(centers_uv, where)
    v = _checks.check_mask(valid, c.shape[0], "valid", where)
    cell = _check_int("cell", cell, where, 1)
    num_rotations = _check_int("num_rotations", num_rotations, where, 1)
    if num_rotations > k:
        raise ValueError(f"num_rotations in {where}: expected <= k_a = {k}, got {num_rotations}")
    wn = _scalar_arg("width_norm", width_norm, where, positive=True)
    dn = _scalar_arg("depth_norm", depth_norm, where, positive=True)
    ms = _scalar_arg("min_score", min_score, where)
    maps = [_checks.as_array(x) for x in maps]
    return _decode_grid_impl(*maps, c, v, anc, wn, dn, ms, cell, num_rotations)


@functools.partial(jax.jit, static_argnames=("cell", "num_rotations"))
def _decode_grid_impl(occ, aoff, wmap, dmap, c, valid, anchors, width_norm, depth_norm, min_score, cell, num_rotations):
    hc, wc, k = occ.shape
    occ, aoff, wmap, dmap, c = (jnp.asarray(x, jnp.float32) for x in (occ, aoff, wmap, dmap, c))
    width_norm, depth_norm, min_score = (jnp.asarray(x, jnp.float32) for x in (width_norm, depth_norm, min_score))
    valid = _mask_in(valid, c.shape[0])
    anchors = _anchors_in(anchors, k)
    ci = jnp.floor((c[:, 1] + 0.5) / cell)
    cj = jnp.floor((c[:, 0] + 0.5) / cell)
    inside = valid & (ci >= 0) & (ci < hc) & (cj >= 0) & (cj < wc)  # False for NaN
    ci = jnp.where(inside, ci, 0).astype(jnp.int32)
    cj = jnp.where(inside, cj, 0).astype(jnp.int32)
    score, a = lax.top_k(occ[ci, cj], num_rotations)  # (P, R)
    pick = lambda m: jnp.take_along_axis(m[ci, cj], a, axis=1)  # noqa: E731
    angle = _wrap_pi(anchors[a] + pick(aoff) * jnp.float32(np.pi / k))
    width = width_norm * jnp.exp(pick(wmap))
    depth = pick(dmap) * depth_norm
    ok = inside[:, None] & (score > min_score)
    z = lambda x: jnp.where(ok, x, 0.0)  # noqa: E731
    uv = jnp.where(ok[..., None], jnp.broadcast_to(c[:, None, :], ok.shape + (2,)), 0.0)
    return GridGrasps(uv, z(angle), z(width), z(depth), z(score), jnp.where(ok, a, 0).astype(jnp.int32), ok)
