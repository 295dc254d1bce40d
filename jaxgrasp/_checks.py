"""Input checks shared by the public functions: errors that say what was
expected, what came, and where.

Shape and dtype checks are static and run at trace time, so they raise under
``jax.jit`` too. Value checks (finite, positive) need concrete values: they run
when the argument is a numpy array, a Python number or a concrete ``jax.Array``
and are skipped for tracers; each function's docstring says what it does with
bad values under ``jit`` instead.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np


def is_concrete(x: Any) -> bool:
    """True when ``x`` holds values (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def shape_str(shape: Sequence[Any]) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def first_index(mask: np.ndarray) -> tuple[int, ...]:
    """Index (plain ints) of the first True entry of a boolean array."""
    return tuple(int(i) for i in np.argwhere(mask)[0])


def check_trailing_shape(name: str, x: Any, trailing: Sequence[int], where: str = "") -> None:
    """Require ``x.shape[-len(trailing):] == trailing`` (and enough dims)."""
    shape = tuple(np.shape(x))
    k = len(trailing)
    if len(shape) < k or tuple(shape[len(shape) - k:]) != tuple(trailing):
        loc = f" in {where}" if where else ""
        raise ValueError(
            f"{name}{loc}: expected shape (..., {', '.join(map(str, trailing))}), "
            f"got {shape_str(shape)}"
        )


def check_ndim(name: str, x: Any, ndim: int, what: str, where: str = "") -> None:
    shape = tuple(np.shape(x))
    if len(shape) != ndim:
        loc = f" in {where}" if where else ""
        raise ValueError(f"{name}{loc}: expected {what}, got shape {shape_str(shape)}")


def check_float(name: str, x: Any, where: str = "") -> None:
    dt = np.asarray(x).dtype if not hasattr(x, "dtype") else x.dtype
    if not np.issubdtype(dt, np.floating):
        loc = f" in {where}" if where else ""
        raise TypeError(f"{name}{loc}: expected a floating-point array, got dtype {dt}")


def check_finite(name: str, x: Any, where: str = "") -> None:
    """Raise if a concrete ``x`` has NaN or +-inf entries (no-op for tracers)."""
    if not is_concrete(x):
        return
    a = np.asarray(x)
    if a.size and not np.all(np.isfinite(a)):
        bad = ~np.isfinite(a)
        i, n = first_index(bad), int(bad.sum())
        loc = f" in {where}" if where else ""
        raise ValueError(
            f"{name}{loc}: expected finite values, got {n} non-finite "
            f"entr{'y' if n == 1 else 'ies'} (first at index {i}: {a[i]})"
        )


def as_array(x: Any) -> Any:
    """``x`` itself if it is an array (numpy, jax, tracer), else ``np.asarray(x)``
    (so shape/dtype checks need no device op)."""
    return x if isinstance(x, (jax.Array, np.ndarray)) else np.asarray(x)


def check_mask(mask: Any, n: int, name: str, where: str) -> Any:
    """``None`` (all valid) or ``mask`` after checking it is an (n,) bool array."""
    if mask is None:
        return None
    mask = as_array(mask)
    if tuple(np.shape(mask)) != (n,):
        raise ValueError(f"{name} in {where}: expected shape ({n},), got {shape_str(np.shape(mask))}")
    if mask.dtype != np.bool_:
        raise TypeError(f"{name} in {where}: expected a bool array, got dtype {mask.dtype}")
    return mask
