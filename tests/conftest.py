"""Suite-wide fixtures.

Each compiled XLA:CPU executable keeps its own memory mappings until it is freed, and a pytest-xdist
worker runs many test files in one process: the mesh-kernel and evaluation tests alone leave ~16,000
mappings behind. Past the kernel's ``vm.max_map_count`` (65,530 by default) an allocation inside the
LLVM backend fails and the next compilation segfaults (seen in CI in tests/test_validate.py's MJX
compile late in a worker). So every test module ends by dropping JAX's compilation caches.

Many tests compile the same programs (the tiny trainer's step in-process and in CLI subprocesses, the
evaluator, the MJX step), so the suite shares a persistent XLA compilation cache between its tests, its
xdist workers and the subprocesses they start: a fresh folder a run, made by the controlling process and
removed when it ends (tests/test_train.py's trainer tests: 391 s -> 295 s, 2 cores, cold cache). A
JAX_COMPILATION_CACHE_DIR set by the caller is used as it is and left in place.
"""

import gc
import os
import shutil
import tempfile

if "JAX_COMPILATION_CACHE_DIR" not in os.environ and "PYTEST_XDIST_WORKER" not in os.environ:
    _OWN_CACHE: str | None = tempfile.mkdtemp(prefix="jaxgrasp-tests-xla-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE  # inherited by workers and subprocesses
else:
    _OWN_CACHE = None
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402  (after the cache settings, which jax reads at import)
import pytest  # noqa: E402

if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])


def pytest_unconfigure(config):
    if _OWN_CACHE is not None and not hasattr(config, "workerinput"):
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_executables_after_each_module():
    yield
    jax.clear_caches()
    gc.collect()
