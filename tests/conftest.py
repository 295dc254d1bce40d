"""Suite-wide fixtures.

Each compiled XLA:CPU executable keeps its own memory mappings until it is freed, and a pytest-xdist
worker runs many test files in one process: the mesh-kernel and evaluation tests alone leave ~16,000
mappings behind. Past the kernel's ``vm.max_map_count`` (65,530 by default) an allocation inside the
LLVM backend fails and the next compilation segfaults (seen in CI in tests/test_validate.py's MJX
compile late in a worker). So every test module ends by dropping JAX's compilation caches.
"""

import gc

import jax
import pytest


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_executables_after_each_module():
    yield
    jax.clear_caches()
    gc.collect()
