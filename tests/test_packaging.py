"""Packaging: kernels/ installs as jaxgrasp.kernels (wheel and editable), is
importable alone without models/data code, and never shadows the registry's
top-level `kernels` package."""

import pathlib
import subprocess
import sys
import zipfile

REPO = pathlib.Path(__file__).resolve().parents[1]

HEAVY = ("flax", "optax", "orbax", "mujoco", "open3d", "cv2", "trimesh",
         "jaxgrasp.models", "jaxgrasp.data", "jaxgrasp.train", "jaxgrasp.eval")


def run_py(code, cwd, env=None):
    out = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()[-1]


def test_kernels_import_alone_and_light(tmp_path):
    code = (
        "import sys, jaxgrasp.kernels as k\n"
        f"heavy = [m for m in sys.modules if m.split('.')[0] in {HEAVY!r} or m in {HEAVY!r} "
        f"or any(m.startswith(h + '.') for h in {HEAVY!r})]\n"
        "print(k.__file__ + '|' + ','.join(sorted(heavy)))"
    )
    path, heavy = run_py(code, tmp_path).split("|")
    assert pathlib.Path(path) == REPO / "kernels" / "__init__.py"
    assert heavy.strip() == ""


def test_no_top_level_kernels_from_this_repo(tmp_path):
    code = "import importlib.util as u; s = u.find_spec('kernels'); print(s.origin if s else None)"
    origin = run_py(code, tmp_path)
    assert origin == "None" or not origin.startswith(str(REPO))


def test_source_tree_without_install_finds_kernels(tmp_path):
    # A checkout first on sys.path with no setuptools mapping (a non-editable
    # install run from the repo root, or PYTHONPATH=. on a bare machine).
    code = (
        "import sys\n"
        "sys.meta_path[:] = [f for f in sys.meta_path if 'editable' not in repr(f).lower()]\n"
        f"sys.path.insert(0, {str(REPO)!r})\n"
        "import jaxgrasp, jaxgrasp.kernels\n"
        "print(jaxgrasp.__file__, jaxgrasp.kernels.__file__)"
    )
    pkg, kern = run_py(code, tmp_path).split()
    assert pathlib.Path(pkg) == REPO / "jaxgrasp" / "__init__.py"
    assert pathlib.Path(kern) == REPO / "kernels" / "__init__.py"


def test_wheel_maps_kernels_into_jaxgrasp(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path / "w"), str(REPO)],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    (wheel,) = (tmp_path / "w").glob("jaxgrasp-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "jaxgrasp/kernels/__init__.py" in names and "jaxgrasp/kernels/transforms.py" in names
    assert "jaxgrasp/grasp.py" in names and "jaxgrasp/camera.py" in names
    assert not any(n.startswith("kernels/") for n in names)
    # every module of the source tree is in the wheel (a new subpackage must be listed in pyproject.toml)
    expected = {f"jaxgrasp/{p.relative_to(REPO / 'jaxgrasp').as_posix()}" for p in (REPO / "jaxgrasp").rglob("*.py")}
    expected |= {f"jaxgrasp/kernels/{p.name}" for p in (REPO / "kernels").glob("*.py")}
    assert expected <= set(names), sorted(expected - set(names))
    out = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(tmp_path / "site"), str(wheel)],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    code = (
        f"import sys; sys.path.insert(0, {str(tmp_path / 'site')!r})\n"
        "import jaxgrasp.kernels, jaxgrasp.grasp\n"
        "print(jaxgrasp.kernels.__file__, jaxgrasp.grasp.generate_views(300).shape)"
    )
    line = run_py(code, tmp_path)
    assert line.startswith(str(tmp_path / "site" / "jaxgrasp" / "kernels" / "__init__.py"))
    assert line.endswith("(300, 3)")
