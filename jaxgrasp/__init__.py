"""jaxgrasp: 6-DoF grasp detection from RGB-D images in JAX / Flax NNX.

The package is organised one pipeline stage per module (see ARCHITECTURE.md):

- ``jaxgrasp.grasp``   the 17-value GraspNet grasp record, gripper geometry,
                       approach views and rotations, prediction dumps.
- ``jaxgrasp.camera``  intrinsics, depth image <-> point cloud, depth PNGs.
- ``jaxgrasp.kernels`` the pure, jit/vmap-able point-cloud and geometry ops
                       (source folder ``kernels/`` at the repository root).

Importing ``jaxgrasp`` itself is cheap: submodules are imported on demand.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import pathlib
import sys

__version__ = "0.1.0"


def _attach_source_tree_kernels() -> None:
    """Map ``<repo>/kernels`` to ``jaxgrasp.kernels`` when run from a source tree.

    An installed jaxgrasp (``pip install .`` or ``pip install -e .``) gets this
    mapping from setuptools' ``package-dir``. When the source folder itself is
    first on ``sys.path`` (``python -m jaxgrasp.x`` from a checkout of a
    non-editable install, or ``PYTHONPATH=.`` on a machine without the install)
    that mapping is absent; this finder supplies it. It only ever answers for
    the name ``jaxgrasp.kernels`` and only if the sibling folder exists.
    """
    name = __name__ + ".kernels"
    here = pathlib.Path(__file__).resolve().parent
    src = here.parent / "kernels"
    if not (src / "__init__.py").is_file():
        return
    if (here / "kernels" / "__init__.py").is_file():  # installed layout
        return

    class _KernelsFinder:
        @classmethod
        def find_spec(cls, fullname, path=None, target=None):
            if fullname != name:
                return None
            return importlib.util.spec_from_file_location(
                fullname, src / "__init__.py", submodule_search_locations=[str(src)]
            )

    # Appended: an installed mapping (editable finder or wheel) wins if present.
    if not any(getattr(f, "_jaxgrasp_kernels", False) for f in sys.meta_path):
        _KernelsFinder._jaxgrasp_kernels = True
        sys.meta_path.append(_KernelsFinder)


_attach_source_tree_kernels()
