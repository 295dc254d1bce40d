"""Shared benchmark harness: compile timed apart, warm-up, median, items/s, ratio.

Every benchmark in bench/ builds a list of `Case`s (one per implementation, the
first of a group being the named baseline) and calls `run_cases`, which prints

    | case | impl | first timed call s | median ms | items/s | ratio vs baseline |

`ratio` is baseline median / this median (so > 1 means faster than the baseline).
JAX callables are timed after `block_until_ready`; the first timed call is
reported apart from the median. It includes trace + compile only when the
case's function was not already called: most `_kernels_*.py` modules run
their correctness checks first, so there it is a warm call.
"""

from __future__ import annotations

import dataclasses
import datetime
import platform
import statistics
import sys
import time
from typing import Any, Callable, Sequence

import jax
import numpy as np


@dataclasses.dataclass
class Case:
    group: str  # what is computed, e.g. "depth_to_points 1280x720"
    impl: str  # who computes it, e.g. "jax jit", "numpy", "open3d"
    fn: Callable[[], Any]  # zero-argument callable doing one full computation
    items: int  # items processed per call (points, matrices, ...)


@dataclasses.dataclass
class Result:
    group: str
    impl: str
    compile_s: float
    median_s: float
    items_per_s: float
    ratio: float


def _block(x: Any) -> Any:
    return jax.tree_util.tree_map(lambda a: a.block_until_ready() if hasattr(a, "block_until_ready") else a, x)


def time_case(case: Case, repeats: int = 20, min_time_s: float = 0.5) -> tuple[float, float]:
    """Returns (first-call seconds, median seconds of the following calls)."""
    t0 = time.perf_counter()
    _block(case.fn())
    first = time.perf_counter() - t0
    _block(case.fn())  # warm-up
    times = []
    start = time.perf_counter()
    while len(times) < repeats or (time.perf_counter() - start < min_time_s and len(times) < 10 * repeats):
        t0 = time.perf_counter()
        _block(case.fn())
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


def device_description() -> str:
    d = jax.devices()[0]
    kind = getattr(d, "device_kind", d.platform)
    return f"{d.platform}:{kind} x{jax.device_count()} (jax {jax.__version__}, {platform.machine()}, {platform.python_version()})"


def run_cases(cases: Sequence[Case], repeats: int = 20, title: str = "") -> list[Result]:
    """Time every case; each row is printed (flushed) as soon as it is measured, so a run cut
    short by a time limit keeps its figures, and the whole table again at the end."""
    results: list[Result] = []
    baseline: dict[str, float] = {}
    for case in cases:
        try:
            first, med = time_case(case, repeats=repeats)
        except Exception as e:  # one failing implementation must not lose the others' figures
            print(f"FAILED {case.group} / {case.impl}: {type(e).__name__}: {str(e)[:300]}", flush=True)
            baseline.setdefault(case.group, float("nan"))  # a failed baseline: no ratios in its group
            continue
        baseline.setdefault(case.group, med)
        results.append(Result(case.group, case.impl, first, med, case.items / med, baseline[case.group] / med))
        print("row " + _row(results[-1]), flush=True)
    print_table(results, title=title)
    return results


def _row(r: Result) -> str:
    return f"| {r.group} | {r.impl} | {r.compile_s:.3f} | {r.median_s * 1e3:.3f} | {r.items_per_s:.3g} | {r.ratio:.2f} |"


def print_table(results: Sequence[Result], title: str = "") -> None:
    print(f"# {title}  {datetime.date.today().isoformat()}  {device_description()}")
    print("| case | impl | first timed call s | median ms | items/s | ratio vs baseline |")
    print("|---|---|---:|---:|---:|---:|")
    for r in results:
        print(_row(r))
    sys.stdout.flush()


def max_abs_diff(a: Any, b: Any) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def tabletop_clouds(b: int, n: int, seed: int = 0) -> np.ndarray:
    """(b, n, 3) float32 table-top-like clouds, camera frame, metres: surface
    samples of 4 spheres (2-6 cm) over a noisy table slab at z ~ 0.7 m."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(b):
        k = rng.integers(0, 5, n)
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        c = rng.uniform([-0.15, -0.1, 0.55], [0.15, 0.1, 0.65], (5, 3))[k]
        r = rng.uniform(0.02, 0.06, 5)[k][:, None]
        p = c + r * d
        slab = k == 0
        p[slab] = np.c_[rng.uniform(-0.25, 0.25, (slab.sum(), 2)), 0.7 + 0.002 * rng.normal(size=slab.sum())]
        out.append(p)
    return np.stack(out).astype(np.float32)
