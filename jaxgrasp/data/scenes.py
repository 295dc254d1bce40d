"""Scene composition (pipeline stage 2): objects dropped on a table and settled
with MuJoCo.

Offline numpy / trimesh / C MuJoCo code (not jitted). A scene is 1..``MAX_OBJECTS``
objects of the library (``jaxgrasp.data.objects``) dropped from random poses
above the table and simulated until they are at rest; the result is each
object's pose in the table frame plus the checks that make the scene usable
(at rest, no interpenetration, everything supported).

Table frame
-----------
z up, origin on the table surface (the table top is the plane z = 0), metres.
Poses are 4x4 ``T_table_from_object`` acting on column vectors:
``p_table = T @ p_object`` (ARCHITECTURE.md); the object frame is
``ObjectMesh``'s (bounding-box centre at the origin).

Pipeline
--------
1. ``SceneSpec`` (or ``random_scene_spec``) names library ids, a seed, a
   ``DropRegion`` and ``PhysicsParams``.
2. ``drop_poses``: random orientations (uniform on SO(3)) and xy positions
   uniform over the drop square (default 0.3 m x 0.3 m around the table
   origin), heights staggered at random (``DropRegion.stagger``) and lifted
   so that the objects' bounding spheres (about the object origin, padded by
   ``DropRegion.gap``) do not overlap each other or the table; of
   ``DropRegion.candidates`` random xy positions per object the one needing
   the lowest start height is taken (lower drops, fewer hard impacts).
3. ``build_model``: an ``mujoco.MjSpec`` built in memory: the table is a plane
   geom at z = 0; each object is a free body whose geoms are mesh geoms, one
   per convex piece (see *Collision geometry*), with the body inertial set
   explicitly from ``ObjectMesh`` (mass, centre of mass, full inertia tensor
   of the fine mesh at its density), never inferred by MuJoCo from the hulls.
4. ``settle``: C MuJoCo (``mujoco.mj_step(m, d, nstep)`` in chunks of
   ``PhysicsParams.check_interval``) until the objects are at rest (see *Rest*)
   or ``max_time`` s have been simulated.
5. Checks on the final state (``SettledScene``): MuJoCo contact distances,
   a mesh-level interpenetration test on the fine meshes (independent of
   MuJoCo's hulls), and support (every object touches the table or rests on
   a chain of touching objects that does).

Collision geometry
------------------
MuJoCo (C and MJX) collides every mesh geom as its convex hull. ``ObjectMesh.
convex_parts`` are coarse (<= 64 vertices, MJX-ready) and mostly *inscribed*
in the fine mesh: the fine surface sticks out of them by up to ~5 mm
(ellipsoids, superquadrics; capsules 3 mm, tools ~1 mm). Settled with those
parts, two fine meshes could overlap by that much. So ``PhysicsParams.collision``:

- ``"refined"`` (default): each part is replaced by the convex hull of the part
  together with the fine-mesh vertices that lie outside every part and are
  nearest to it (exact point-to-hull distance, at most ``REFINE_MAX_DISTANCE``
  = 1 cm away); a one-part object (the convex families; a loaded mesh) gets the
  hull of its fine mesh. The refined pieces contain the fine surface up to the
  chords of the fine mesh's own triangles, so what MuJoCo keeps apart is the
  rendered geometry (catalogue: no fine vertex more than 2e-7 m outside
  them). They have up to ~1200 vertices: fine for C MuJoCo, not
  MJX-ready (MJX stages use ``convex_parts``; the coarse parts lie inside the
  refined pieces, so a settled scene is penetration-free for them too).
- ``"parts"``: ``convex_parts`` as they are (the geometry MJX sees); the
  fine-mesh check will then report the parts' approximation error (mm).

Physics defaults (``PhysicsParams``)
------------------------------------
timestep 1 ms, ``implicitfast`` integrator, Newton solver (50 iterations,
tolerance 1e-8), elliptic friction cones with ``impratio`` 10 (friction
constraints 10x harder than normal ones: no slow creep of objects leaning on
each other), condim 6 (sliding, torsional and rolling friction), friction
(0.7, 0.005, 0.002): sliding 0.7 is a mid value for wood / plastic /
cardboard (0.5-1); the torsional (m) and rolling (m) coefficients are small
but make a ball or a lying cylinder stop within a few cm instead of rolling
forever on an ideal plane. Contacts: ``solref`` (0.005, 1) (MuJoCo's default
timeconst is 0.02 s) and ``solimp`` (0.95, 0.99, 1 mm) (default 0.9, 0.95):
stiffer, so that a box resting on the table sinks by 0.003 mm instead of
0.1 mm, and a 2 g fork under a 1 kg box by 0.6 mm instead of 1.15 mm.
Measured over 100 random 10-object and 60 5-object scenes (seeds 0..99 /
0..59): all settled; deepest MuJoCo contact 0.87 mm, deepest fine-mesh
point 0.64 mm (10 objects); 9 of the 1300 objects rolled off the 0.8 m table. With the timestep at 2 ms
a thin fork tine stuck in a bowl wall at 1.6 mm (1 of 30 scenes); with
MuJoCo's softer ``solimp`` a fork under a box sank 1.15 mm (2 of 80); with
``impratio`` 1, 3 of 80 scenes crept past ``max_time``. ``noslip_iterations``
(0: off) removes the remaining micro-slip (objects restarted from the settled
poses then move ~0.01 mm instead of ~0.2 mm in 1 s) at ~3x the wall time.

Rest
----
Thin light objects (forks, wrenches, spatulas: ~1e-6 kg m^2 about their long
axis) keep a high-frequency contact jitter in MuJoCo (0.1-1 rad/s
instantaneous, amplitude ~1e-3 rad, no net motion) for any timestep, solref,
cone or condim tried. So rest is tested on net motion, not instantaneous
velocity: at each check every object's centre of mass must be within
``rest_linear_speed * rest_duration`` (1 mm) and its orientation within
``rest_angular_speed * rest_duration`` (0.01 rad) of its pose at an anchor
check; a larger excursion moves the anchor to the current state. At rest =
``rest_duration`` (0.2 s) of checks without a reset, i.e. the mean linear
and angular speed over the window are below 5 mm/s and 0.05 rad/s. Min 0.3 s,
max 5 s simulated.

Objects that fall off
---------------------
The plane is infinite for MuJoCo; the *table* is the square
``|x|, |y| <= PhysicsParams.table_half_extent`` (0.4 m). At every check an
object whose centre of mass is outside that square, or below
``PhysicsParams.fall_z`` (tunnelled through the table), is removed: the model
is rebuilt without it and the others continue from their current poses and
velocities (same time, warm start lost). The result lists it in
``SettledScene.removed_ids``. If every object falls off, the status is
``"empty"``.

Determinism
-----------
Placement draws from ``np.random.default_rng([seed, n, ...])`` only; MuJoCo's
C step is deterministic single-threaded, so a scene is the same bit for bit
for the same inputs on the same machine (``settle_many``'s threads each run
whole scenes, so it does not change that).

Speed (2-core x86_64 CPU, ``benchmark_settle``)
------------------------------------------------
About 300 us per 1 ms step with 10 objects. Wall time per scene (median of
seeds 0-4, meshes already built; three runs): 1 object 0.01 s (0.56 s
simulated), 5 objects 0.09-0.11 s (~1 s simulated), 10 objects 0.29-0.47 s
(~1.7 s simulated); the mesh check adds 0.001 / 0.01 / 0.03 s. Building a
library object (``make_object`` + refined pieces) is ~0.03-0.1 s, once. A Python loop of
``mj_step``, ``mj_step(m, d, nstep=k)`` and ``mujoco.rollout`` in chunks all
ran at 290-355 us/step on a 10-object scene (physics dominates; rollout
copies every step's state out), so ``settle`` uses ``mj_step(nstep=k)``.
``settle_many`` runs scenes on a thread pool (MuJoCo releases the GIL):
1.76x on 2 cores, bit-identical results. There is no MJX path: on this CPU MJX
is 25-35x slower than C MuJoCo, and it collides only <= 64-vertex hulls (not
the refined pieces).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import time
from typing import Any, Sequence

import mujoco
import numpy as np
import trimesh

from jaxgrasp.data import objects as O

# ---------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------

MAX_OBJECTS = 10
PENETRATION_TOLERANCE = 1e-3  # m: MuJoCo contact dist >= -this; fine meshes inside each other <= this
SUPPORT_TOLERANCE = 3e-3  # m: lowest vertex at most this above z = 0 = "on the table"
CONTACT_TOLERANCE = 1e-3  # m: a MuJoCo contact with dist <= this = "touching" (support chains)
REFINE_MAX_DISTANCE = 1e-2  # m: fine vertices farther than this from every part are not added
MESH_CHECK_SAMPLES = 400  # surface points per object (plus all its vertices) in the mesh check
COLLISION_MODES = ("refined", "parts")
TABLE_GEOM = "table"

_INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER, "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
                "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST, "rk4": mujoco.mjtIntegrator.mjINT_RK4}
_CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}
_SOLVERS = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG,
            "pgs": mujoco.mjtSolver.mjSOL_PGS}


# ---------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


def _number(where: str, name: str, v: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise TypeError(f"{where}.{name}: expected a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"{where}.{name}: expected a finite number, got {v!r}")
    if positive and not v > 0:
        raise ValueError(f"{where}.{name}: expected > 0, got {v!r}")
    if nonneg and not v >= 0:
        raise ValueError(f"{where}.{name}: expected >= 0, got {v!r}")
    return v


def _integer(where: str, name: str, v: Any, lo: int = 0) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{where}.{name}: expected an int >= {lo}, got {v!r}")
    return int(v)


def _choice(where: str, name: str, v: Any, options) -> str:
    if v not in options:
        raise ValueError(f"{where}.{name}: expected one of {sorted(options)}, got {v!r}")
    return v


@dataclasses.dataclass(frozen=True)
class DropRegion:
    """Where and how objects start (all metres, table frame).

    center: (2,) xy centre of the drop square.
    half_extent: half the side of the drop square (0.15: a 0.3 m x 0.3 m area);
        object origins are drawn uniformly in it.
    clearance: smallest gap between an object's bounding sphere and the table.
    stagger: each object's start height gets an extra U(0, stagger).
    gap: padding between two objects' bounding spheres.
    candidates: random xy positions tried per object; the one needing the
        lowest start height wins.
    """

    center: tuple[float, float] = (0.0, 0.0)
    half_extent: float = 0.15
    clearance: float = 0.01
    stagger: float = 0.05
    gap: float = 0.005
    candidates: int = 8

    def __post_init__(self) -> None:
        w = "DropRegion"
        c = tuple(self.center) if isinstance(self.center, (tuple, list, np.ndarray)) else None
        if c is None or len(c) != 2:
            raise ValueError(f"{w}.center: expected (x, y) in metres, got {self.center!r}")
        object.__setattr__(self, "center", tuple(_number(w, "center", x) for x in c))
        object.__setattr__(self, "half_extent", _number(w, "half_extent", self.half_extent, nonneg=True))
        for k in ("clearance", "stagger", "gap"):
            object.__setattr__(self, k, _number(w, k, getattr(self, k), nonneg=True))
        object.__setattr__(self, "candidates", _integer(w, "candidates", self.candidates, 1))


@dataclasses.dataclass(frozen=True)
class PhysicsParams:
    """MuJoCo model options, contact parameters, rest detection and the table.

    Model: timestep (s); integrator "implicitfast" | "implicit" | "euler" |
    "rk4"; solver "newton" | "cg" | "pgs" with ``iterations``,
    ``ls_iterations``, ``tolerance``; cone "elliptic" | "pyramidal"; gravity
    (m/s^2, -z).
    Contacts (all geoms, table included): condim 1, 3, 4 or 6; friction
    (sliding, torsional m, rolling m); solref (timeconst s, dampratio);
    solimp (5 values, MuJoCo's meaning); collision "refined" | "parts" (see
    the module docstring).
    impratio (elliptic cones: friction / normal impedance ratio);
    noslip_iterations (0 = no noslip post-pass).
    Settling: simulate in chunks of ``check_interval`` s; at rest when, for
    ``rest_duration`` s of checks, no object's centre of mass moved more than
    ``rest_linear_speed`` (m/s) x ``rest_duration`` and no orientation turned
    more than ``rest_angular_speed`` (rad/s) x ``rest_duration`` (mean speeds
    over the window; see *Rest* in the module docstring), and at least
    ``min_time`` s simulated; give up at ``max_time`` s.
    Table: the square |x|, |y| <= ``table_half_extent`` (m); objects whose
    centre of mass leaves it or drops below ``fall_z`` (m) are removed.
    """

    timestep: float = 0.001
    integrator: str = "implicitfast"
    solver: str = "newton"
    iterations: int = 50
    ls_iterations: int = 20
    tolerance: float = 1e-8
    cone: str = "elliptic"
    impratio: float = 10.0
    noslip_iterations: int = 0
    gravity: float = 9.81
    condim: int = 6
    friction: tuple[float, float, float] = (0.7, 0.005, 0.002)
    solref: tuple[float, float] = (0.005, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    collision: str = "refined"
    max_time: float = 5.0
    min_time: float = 0.3
    check_interval: float = 0.02
    rest_duration: float = 0.2
    rest_linear_speed: float = 0.005
    rest_angular_speed: float = 0.05
    table_half_extent: float = 0.4
    fall_z: float = -0.02

    def __post_init__(self) -> None:
        w = "PhysicsParams"
        for k in ("timestep", "tolerance", "impratio", "max_time", "check_interval", "rest_linear_speed",
                  "rest_angular_speed", "table_half_extent"):
            object.__setattr__(self, k, _number(w, k, getattr(self, k), positive=True))
        for k in ("gravity", "min_time", "rest_duration"):
            object.__setattr__(self, k, _number(w, k, getattr(self, k), nonneg=True))
        object.__setattr__(self, "fall_z", _number(w, "fall_z", self.fall_z))
        for k in ("iterations", "ls_iterations"):
            object.__setattr__(self, k, _integer(w, k, getattr(self, k), 1))
        object.__setattr__(self, "noslip_iterations", _integer(w, "noslip_iterations", self.noslip_iterations, 0))
        _choice(w, "integrator", self.integrator, _INTEGRATORS)
        _choice(w, "solver", self.solver, _SOLVERS)
        _choice(w, "cone", self.cone, _CONES)
        _choice(w, "collision", self.collision, COLLISION_MODES)
        if isinstance(self.condim, (bool, np.bool_)) or not isinstance(self.condim, (int, np.integer)) \
                or self.condim not in (1, 3, 4, 6):
            raise ValueError(f"{w}.condim: expected 1, 3, 4 or 6, got {self.condim!r}")
        object.__setattr__(self, "condim", int(self.condim))
        for k, n in (("friction", 3), ("solref", 2), ("solimp", 5)):
            v = getattr(self, k)
            if not isinstance(v, (tuple, list, np.ndarray)) or len(v) != n:
                raise ValueError(f"{w}.{k}: expected {n} numbers, got {v!r}")
            object.__setattr__(self, k, tuple(_number(w, k, x) for x in v))
        if min(self.friction) < 0 or self.friction[0] <= 0:
            raise ValueError(f"{w}.friction: expected sliding > 0, torsional, rolling >= 0, got {self.friction}")
        if self.solref[0] <= 0 or self.solref[1] <= 0:
            raise ValueError(f"{w}.solref: expected (timeconst > 0, dampratio > 0), got {self.solref}")
        if self.solref[0] < 2 * self.timestep:
            raise ValueError(f"{w}.solref: timeconst {self.solref[0]} s < 2 x timestep {self.timestep} s "
                             f"(MuJoCo would silently soften it); lower the timestep")
        if not (0 < self.solimp[0] <= self.solimp[1] < 1 and self.solimp[2] > 0):
            raise ValueError(f"{w}.solimp: expected 0 < dmin <= dmax < 1, width > 0, got {self.solimp}")
        if self.min_time > self.max_time:
            raise ValueError(f"{w}.min_time {self.min_time} s > max_time {self.max_time} s")
        if self.check_interval < self.timestep:
            raise ValueError(f"{w}.check_interval {self.check_interval} s < timestep {self.timestep} s")

    @property
    def steps_per_check(self) -> int:
        return max(1, int(round(self.check_interval / self.timestep)))

    @property
    def rest_checks(self) -> int:
        """Consecutive calm checks needed (at least 1)."""
        return max(1, int(math.ceil(self.rest_duration / (self.steps_per_check * self.timestep) - 1e-9)))


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """One scene: library ids (distinct, 1..MAX_OBJECTS of them), the placement
    seed, the library seed (``objects.library(library_seed)``), drop region and
    physics."""

    object_ids: tuple[int, ...]
    seed: int = 0
    library_seed: int = 0
    drop: DropRegion = DropRegion()
    physics: PhysicsParams = PhysicsParams()

    def __post_init__(self) -> None:
        ids = _check_ids(self.object_ids, "SceneSpec.object_ids")
        object.__setattr__(self, "object_ids", ids)
        object.__setattr__(self, "seed", _integer("SceneSpec", "seed", self.seed))
        object.__setattr__(self, "library_seed", _integer("SceneSpec", "library_seed", self.library_seed))
        if not isinstance(self.drop, DropRegion):
            raise TypeError(f"SceneSpec.drop: expected a DropRegion, got {type(self.drop).__name__}")
        if not isinstance(self.physics, PhysicsParams):
            raise TypeError(f"SceneSpec.physics: expected a PhysicsParams, got {type(self.physics).__name__}")

    @property
    def num_objects(self) -> int:
        return len(self.object_ids)


def _check_count(n: int, where: str) -> None:
    if not 1 <= n <= MAX_OBJECTS:
        raise ValueError(f"{where}: expected 1..{MAX_OBJECTS} objects, got {n}")


def _check_ids(ids: Any, where: str) -> tuple[int, ...]:
    try:
        ids = tuple(ids)
    except TypeError:
        raise ValueError(f"{where}: expected a sequence of library ids, got {ids!r}") from None
    _check_count(len(ids), where)
    out = []
    for k, i in enumerate(ids):
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)) \
                or not 0 <= int(i) < O.NUM_OBJECTS:
            raise ValueError(f"{where}[{k}]: unknown object id {i!r}; library ids are 0..{O.NUM_OBJECTS - 1}")
        out.append(int(i))
    if len(set(out)) != len(out):
        dup = sorted({i for i in out if out.count(i) > 1})
        raise ValueError(f"{where}: object ids must be distinct (labels are per object id), repeated {dup}")
    return tuple(out)


def random_scene_spec(num_objects: int, seed: int = 0, split: str | None = None,
                      **kwargs: Any) -> SceneSpec:
    """A ``SceneSpec`` of ``num_objects`` distinct library ids drawn without
    replacement (from ``split``'s ids, or all 88) by ``default_rng([seed, 1])``;
    kwargs go to ``SceneSpec`` (library_seed, drop, physics)."""
    if isinstance(num_objects, (bool, np.bool_)) or not isinstance(num_objects, (int, np.integer)):
        raise ValueError(f"random_scene_spec: num_objects must be an int, got {num_objects!r}")
    _check_count(int(num_objects), "random_scene_spec")
    seed = _integer("random_scene_spec", "seed", seed)
    pool = np.arange(O.NUM_OBJECTS) if split is None else np.array(O.split_ids(split))
    if num_objects > len(pool):
        raise ValueError(f"random_scene_spec: {num_objects} objects > {len(pool)} ids in split {split!r}")
    ids = np.random.default_rng([seed, 1]).choice(pool, size=int(num_objects), replace=False)
    return SceneSpec(tuple(int(i) for i in ids), seed=seed, **kwargs)


# ---------------------------------------------------------------------------
# Objects and their collision geometry
# ---------------------------------------------------------------------------


@functools.lru_cache(maxsize=4)
def _library_specs(library_seed: int) -> tuple[O.ObjectSpec, ...]:
    return tuple(O.library(library_seed))


@functools.lru_cache(maxsize=None)
def library_object(object_id: int, library_seed: int = 0) -> O.ObjectMesh:
    """``make_object(library(library_seed)[object_id])``, cached."""
    _check_ids((object_id,), "library_object")
    return O.make_object(_library_specs(int(library_seed))[int(object_id)])


def _resolve_objects(objects: Any, library_seed: int, where: str) -> tuple[list[O.ObjectMesh], np.ndarray]:
    """(meshes, ids (n,) int64; -1 for an ObjectMesh that is not from the library)."""
    if isinstance(objects, (str, bytes)) or not hasattr(objects, "__len__"):
        raise ValueError(f"{where}: expected a sequence of library ids or ObjectMesh, got {objects!r}")
    objects = list(objects)
    _check_count(len(objects), where)
    meshes, ids = [], []
    for k, o in enumerate(objects):
        if isinstance(o, O.ObjectMesh):
            meshes.append(o)
            oid = o.spec.object_id if o.spec is not None else None
            ids.append(-1 if oid is None else int(oid))
        else:
            (oid,) = _check_ids((o,), f"{where}[{k}]")
            meshes.append(library_object(oid, library_seed))
            ids.append(oid)
    real = [i for i in ids if i >= 0]
    if len(set(real)) != len(real):
        dup = sorted({i for i in real if real.count(i) > 1})
        raise ValueError(f"{where}: object ids must be distinct (labels are per object id), repeated {dup}")
    return meshes, np.array(ids, dtype=np.int64)


def _plane_sd(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) largest face-plane distance of points to a convex mesh: the exact signed
    distance inside, a lower bound of the distance outside."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1)
    ok = length > 1e-18  # drop degenerate (zero-area) hull triangles
    tri, n = tri[ok], n[ok] / length[ok, None]
    d = np.einsum("ij,ij->i", n, tri[:, 0])
    return (points @ n.T - d).max(axis=1)


def _surface_distance(points: np.ndarray, triangles: np.ndarray, chunk: int = 1 << 18) -> np.ndarray:
    """(N,) exact distance of points (N, 3) to the nearest of triangles (F, 3, 3)."""
    out = np.full(len(points), np.inf)
    if len(points) == 0:
        return out
    per = max(1, chunk // max(1, len(triangles)))
    for s in range(0, len(points), per):
        p = points[s:s + per]
        pp = np.repeat(p, len(triangles), axis=0)
        tt = np.tile(triangles, (len(p), 1, 1))
        c = trimesh.triangles.closest_point(tt, pp)
        out[s:s + per] = np.linalg.norm(c - pp, axis=1).reshape(len(p), len(triangles)).min(axis=1)
    return out


def _hull_arrays(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64))
    return _ro(np.asarray(h.vertices, dtype=np.float64)), _ro(np.asarray(h.faces, dtype=np.int64))


@functools.lru_cache(maxsize=512)
def collision_pieces(obj: O.ObjectMesh, collision: str = "refined") -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """The convex pieces MuJoCo collides for ``obj``: ((vertices (P, 3) m object
    frame, faces (Q, 3)), ...), one per ``convex_parts`` entry (see the module
    docstring for "refined" vs "parts"). Cached per object (identity); the
    arrays are read-only."""
    _choice("collision_pieces", "collision", collision, COLLISION_MODES)
    parts = obj.convex_parts
    if collision == "parts":
        return tuple((_ro(p.vertices), _ro(p.faces)) for p in parts)
    fine = np.asarray(obj.vertices)
    if len(parts) == 1:
        return (_hull_arrays(np.concatenate([parts[0].vertices, fine])),)
    dist = np.full((len(fine), len(parts)), np.inf)
    for k, p in enumerate(parts):
        sd = _plane_sd(fine, p.vertices, p.faces)
        d = np.where(sd <= 0, 0.0, np.inf)
        near = (sd > 0) & (sd <= REFINE_MAX_DISTANCE)
        if near.any():
            d[near] = _surface_distance(fine[near], p.vertices[p.faces])
        dist[:, k] = d
    owner = np.argmin(dist, axis=1)
    dmin = dist[np.arange(len(fine)), owner]
    add = (dmin > 0) & (dmin <= REFINE_MAX_DISTANCE)
    out = []
    for k, p in enumerate(parts):
        extra = fine[add & (owner == k)]
        if len(extra):
            out.append(_hull_arrays(np.concatenate([p.vertices, extra])))
        else:
            out.append((_ro(p.vertices), _ro(p.faces)))
    return tuple(out)


def bounding_radius(obj: O.ObjectMesh, collision: str = "refined") -> float:
    """Radius (m) of the sphere about the object origin that holds the fine mesh
    and the collision pieces."""
    r = float(np.linalg.norm(obj.vertices, axis=1).max())
    for v, _ in collision_pieces(obj, collision):
        r = max(r, float(np.linalg.norm(v, axis=1).max()))
    return r


# ---------------------------------------------------------------------------
# Poses
# ---------------------------------------------------------------------------


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    m = np.empty(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=np.float64))
    return m.reshape(3, 3)


def _mat_to_quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def drop_poses(objects: Sequence[O.ObjectMesh], seed: int = 0, drop: DropRegion | None = None,
               collision: str = "refined") -> np.ndarray:
    """(n, 4, 4) start poses T_table_from_object (see the module docstring, step 2).

    Deterministic in (the objects' geometry, seed, drop): draws from
    ``default_rng([seed, n])``.
    """
    drop = DropRegion() if drop is None else drop
    seed = _integer("drop_poses", "seed", seed)
    n = len(objects)
    rng = np.random.default_rng([seed, n])
    radii = [bounding_radius(o, collision) for o in objects]
    cx, cy = drop.center
    centres: list[np.ndarray] = []
    poses = np.empty((n, 4, 4))
    for i, r in enumerate(radii):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q *= 1.0 if q[0] >= 0 else -1.0
        base = r + drop.clearance + rng.uniform(0.0, drop.stagger)
        best = None
        for _ in range(drop.candidates):
            xy = np.array([cx, cy]) + rng.uniform(-drop.half_extent, drop.half_extent, size=2)
            z = base
            for c, rj in zip(centres, radii):
                reach = r + rj + drop.gap
                dxy = float(np.hypot(*(xy - c[:2])))
                if dxy < reach:
                    z = max(z, c[2] + math.sqrt(reach * reach - dxy * dxy))
            if best is None or z < best[2]:
                best = np.array([xy[0], xy[1], z])
        centres.append(best)
        poses[i] = _pose(_quat_to_mat(q), best)
    return poses


# ---------------------------------------------------------------------------
# Model
# ---------------------------------------------------------------------------


def _check_poses(poses: Any, n: int, where: str) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.shape != (n, 4, 4):
        raise ValueError(f"{where}: expected poses of shape ({n}, 4, 4) T_table_from_object, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{where}: poses must be finite")
    R = p[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    if (err > 1e-6).any() or (np.linalg.det(R) < 0).any() or np.abs(p[:, 3] - [0, 0, 0, 1]).max() > 1e-12:
        raise ValueError(f"{where}: poses must be rigid (rotation part orthonormal, det +1, last row 0 0 0 1); "
                         f"pose {int(np.argmax(err))} is off by {err.max():.2e}")
    return p


def build_model(objects: Sequence[O.ObjectMesh], poses: Any = None,
                physics: PhysicsParams | None = None) -> mujoco.MjModel:
    """The MuJoCo model of a table and free-falling objects (see the module docstring).

    objects: ObjectMesh, n >= 1 (no upper limit here).
    poses: (n, 4, 4) T_table_from_object start poses (qpos0); default: each
        object unrotated at (0, 0, -z_min), i.e. resting on the table (they
        overlap if there are several).
    physics: model options and contact parameters (default PhysicsParams()).

    Bodies are named ``obj_{i}``, their geoms ``obj_{i}_{k}``, the table geom
    ``TABLE_GEOM``. Body i's frame is object i's frame; its inertial is
    ``ObjectMesh``'s mass, centre of mass and inertia (explicit).
    """
    physics = PhysicsParams() if physics is None else physics
    objects = list(objects)
    if not objects or not all(isinstance(o, O.ObjectMesh) for o in objects):
        raise ValueError(f"build_model: expected a non-empty sequence of ObjectMesh, got {objects!r}")
    n = len(objects)
    if poses is None:
        poses = np.stack([_pose(np.eye(3), [0.0, 0.0, -float(o.vertices[:, 2].min())]) for o in objects])
    poses = _check_poses(poses, n, "build_model")
    ph = physics
    spec = mujoco.MjSpec()
    spec.modelname = "jaxgrasp_scene"
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    opt = spec.option
    opt.timestep = ph.timestep
    opt.integrator = _INTEGRATORS[ph.integrator]
    opt.solver = _SOLVERS[ph.solver]
    opt.iterations = ph.iterations
    opt.ls_iterations = ph.ls_iterations
    opt.tolerance = ph.tolerance
    opt.cone = _CONES[ph.cone]
    opt.impratio = ph.impratio
    opt.noslip_iterations = ph.noslip_iterations
    opt.gravity = [0.0, 0.0, -ph.gravity]

    def contact(g):
        g.condim = ph.condim
        g.friction = list(ph.friction)
        g.solref = list(ph.solref)
        g.solimp = list(ph.solimp)
        g.contype = 1
        g.conaffinity = 1

    half = ph.table_half_extent
    table = spec.worldbody.add_geom(name=TABLE_GEOM, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[half, half, 0.01])
    contact(table)
    table.rgba = [0.8, 0.8, 0.8, 1.0]
    for i, (obj, T) in enumerate(zip(objects, poses)):
        body = spec.worldbody.add_body(name=f"obj_{i}", pos=T[:3, 3], quat=_mat_to_quat(T[:3, :3]))
        body.explicitinertial = True
        body.mass = float(obj.mass)
        body.ipos = np.asarray(obj.center_mass, dtype=np.float64)
        I = np.asarray(obj.inertia, dtype=np.float64)
        body.fullinertia = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
        body.add_freejoint(name=f"obj_{i}_free")
        for k, (v, f) in enumerate(collision_pieces(obj, ph.collision)):
            mesh = spec.add_mesh(name=f"obj_{i}_{k}")
            mesh.uservert = np.asarray(v, dtype=np.float64).ravel()
            mesh.userface = np.asarray(f, dtype=np.int32).ravel()
            mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
            g = body.add_geom(name=f"obj_{i}_{k}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"obj_{i}_{k}")
            contact(g)
    return spec.compile()


# ---------------------------------------------------------------------------
# Settling
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class SettledScene:
    """A settled scene and its checks (arrays read-only; m, s, table frame).

    object_ids: (n,) int64 library ids of the objects left on the table (-1 for
        an ObjectMesh not from the library), in input order.
    names: the objects' names. poses: (n, 4, 4) T_table_from_object.
    removed_ids / removed_names: objects that fell off the table (removed).
    status: "settled" (at rest), "timeout" (max_time reached), "unstable"
        (MuJoCo reported a bad acceleration / non-finite state) or "empty"
        (every object fell off).
    sim_time: simulated s; wall_time: s spent in ``settle``.
    max_speed: largest final linear speed (m/s) of an object origin;
        max_angular_speed: rad/s (instantaneous: they include contact jitter).
    mean_speed / mean_angular_speed: the largest net displacement of a centre
        of mass / rotation since the rest test's anchor check, divided by the
        time since it (m/s, rad/s): what the rest test uses.
    max_penetration: m, the largest MuJoCo contact depth max(0, -dist) at the
        end (table contacts included); num_contacts: MuJoCo contacts.
    mesh_penetration: (n, n) m; [i, j] is the deepest point of fine mesh i
        inside fine mesh j ([i, i] = depth of mesh i below z = 0).
    lowest_z: (n,) m, lowest fine-mesh vertex; on_table: (n,) lowest_z <=
        SUPPORT_TOLERANCE; supported: (n,) on the table or touching (MuJoCo
        contact dist <= CONTACT_TOLERANCE) a supported object.
    initial_ids / initial_poses: the objects and start poses (n0, 4, 4) before
        any removal. seed: placement seed.
    """

    object_ids: np.ndarray
    names: tuple[str, ...]
    poses: np.ndarray
    removed_ids: tuple[int, ...]
    removed_names: tuple[str, ...]
    status: str
    sim_time: float
    wall_time: float
    max_speed: float
    max_angular_speed: float
    mean_speed: float
    mean_angular_speed: float
    max_penetration: float
    num_contacts: int
    mesh_penetration: np.ndarray
    lowest_z: np.ndarray
    on_table: np.ndarray
    supported: np.ndarray
    initial_ids: np.ndarray
    initial_poses: np.ndarray
    seed: int

    @property
    def num_objects(self) -> int:
        return int(len(self.object_ids))

    @property
    def settled(self) -> bool:
        return self.status == "settled"

    @property
    def max_mesh_penetration(self) -> float:
        return float(self.mesh_penetration.max()) if self.mesh_penetration.size else 0.0

    @property
    def valid(self) -> bool:
        """At rest, MuJoCo and mesh penetration <= PENETRATION_TOLERANCE, all supported."""
        return (self.settled and self.num_objects > 0 and self.max_penetration <= PENETRATION_TOLERANCE
                and self.max_mesh_penetration <= PENETRATION_TOLERANCE and bool(self.supported.all()))


def _state_poses(d: mujoco.MjData, n: int) -> np.ndarray:
    out = np.empty((n, 4, 4))
    for i in range(n):
        out[i] = _pose(d.xmat[i + 1].reshape(3, 3), d.xpos[i + 1])
    return out


def _speeds(d: mujoco.MjData, n: int) -> tuple[np.ndarray, np.ndarray]:
    v = d.qvel.reshape(n, 6)
    return np.linalg.norm(v[:, :3], axis=1), np.linalg.norm(v[:, 3:], axis=1)


def _deviation(anchor: tuple[np.ndarray, np.ndarray, float], d: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """Per body: distance (m) of the centre of mass and rotation angle (rad) from
    ``anchor`` = (xipos, xquat, time) to the current state."""
    p0, q0, _ = anchor
    lin = np.linalg.norm(d.xipos[1:] - p0, axis=1)
    q1 = d.xquat[1:]
    w0, v0, w1, v1 = q0[:, :1], q0[:, 1:], q1[:, :1], q1[:, 1:]
    rel_w = (w0 * w1)[:, 0] + np.einsum("ij,ij->i", v0, v1)  # conj(q0) q1
    rel_v = w0 * v1 - w1 * v0 - np.cross(v0, v1)
    ang = 2.0 * np.arctan2(np.linalg.norm(rel_v, axis=1), np.abs(rel_w))
    return lin, ang


def _unstable(d: mujoco.MjData) -> bool:
    bad = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL)
    return any(d.warning[w].number > 0 for w in bad) or not (
        np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel)))


def _make_data(objects, poses, vels, physics, t: float) -> tuple[mujoco.MjModel, mujoco.MjData]:
    m = build_model(objects, poses, physics)
    d = mujoco.MjData(m)
    if vels is not None:
        d.qvel[:] = np.asarray(vels).ravel()
    d.time = t
    mujoco.mj_forward(m, d)
    return m, d


def settle(objects: Sequence[Any], seed: int = 0, *, drop: DropRegion | None = None,
           physics: PhysicsParams | None = None, library_seed: int = 0,
           initial_poses: Any = None, check_meshes: bool = True) -> SettledScene:
    """Drop ``objects`` on the table and simulate until they rest (module docstring).

    objects: 1..MAX_OBJECTS library ids (distinct, 0..87 of
        ``objects.library(library_seed)``) and / or ObjectMesh.
    seed: placement seed (``drop_poses``); ignored with ``initial_poses``.
    initial_poses: (n, 4, 4) T_table_from_object start poses instead of the
        random drop (objects start at rest).
    check_meshes: run the fine-mesh interpenetration check (``mesh_penetration``
        is all zeros when False).

    Raises ValueError for bad input (unknown / repeated id, 0 or > MAX_OBJECTS
    objects, bad poses or params). Does not raise for a scene that fails to
    settle: see ``SettledScene.status`` and ``valid``.
    """
    t0 = time.perf_counter()
    physics = PhysicsParams() if physics is None else physics
    drop = DropRegion() if drop is None else drop
    if not isinstance(physics, PhysicsParams):
        raise TypeError(f"settle: physics must be a PhysicsParams, got {type(physics).__name__}")
    if not isinstance(drop, DropRegion):
        raise TypeError(f"settle: drop must be a DropRegion, got {type(drop).__name__}")
    seed = _integer("settle", "seed", seed)
    library_seed = _integer("settle", "library_seed", library_seed)
    meshes, ids = _resolve_objects(objects, library_seed, "settle(objects)")
    n0 = len(meshes)
    if initial_poses is None:
        poses0 = drop_poses(meshes, seed, drop, physics.collision)
    else:
        poses0 = _check_poses(initial_poses, n0, "settle(initial_poses)")

    alive = list(range(n0))
    removed: list[int] = []
    m, d = _make_data(meshes, poses0, None, physics, 0.0)
    k, need = physics.steps_per_check, physics.rest_checks
    status = "timeout"
    # rest: every object stays within rest_*_speed x rest_duration of its pose at
    # the anchor check for rest_checks checks (mean speed from the anchor below
    # the thresholds); a larger excursion moves the anchor to the current pose.
    lin_tol = physics.rest_linear_speed * need * k * physics.timestep
    ang_tol = physics.rest_angular_speed * need * k * physics.timestep
    anchor = (d.xipos[1:].copy(), d.xquat[1:].copy(), d.time)
    calm = 0
    drift = (np.zeros(n0), np.zeros(n0))
    while d.time < physics.max_time - 0.5 * physics.timestep:
        mujoco.mj_step(m, d, nstep=k)
        mujoco.mj_kinematics(m, d)  # mj_step leaves x* at the start of its last step
        n = len(alive)
        if _unstable(d):
            status = "unstable"
            break
        com = d.xipos[1:n + 1]
        off = (np.abs(com[:, 0]) > physics.table_half_extent) | (np.abs(com[:, 1]) > physics.table_half_extent) \
            | (com[:, 2] < physics.fall_z)
        if off.any():
            keep = np.flatnonzero(~off)
            removed += [alive[j] for j in np.flatnonzero(off)]
            alive = [alive[j] for j in keep]
            if not alive:
                status = "empty"
                break
            poses = _state_poses(d, n)[keep]
            vels = d.qvel.reshape(n, 6)[keep]
            m, d = _make_data([meshes[j] for j in alive], poses, vels, physics, d.time)
            anchor = (d.xipos[1:].copy(), d.xquat[1:].copy(), d.time)
            drift = _speeds(d, len(alive))
            calm = 0
            continue
        dev_lin, dev_ang = _deviation(anchor, d)
        elapsed = max(d.time - anchor[2], physics.timestep)
        drift = (dev_lin / elapsed, dev_ang / elapsed)
        if dev_lin.max() <= lin_tol and dev_ang.max() <= ang_tol:
            calm += 1
            if calm >= need and d.time >= physics.min_time - 0.5 * physics.timestep:
                status = "settled"
                break
        else:
            anchor = (d.xipos[1:].copy(), d.xquat[1:].copy(), d.time)
            calm = 0

    n = len(alive) if status != "empty" else 0
    left = [meshes[j] for j in alive][:n]
    if n:
        mujoco.mj_forward(m, d)
        poses = _state_poses(d, n)
        lin, ang = _speeds(d, n)
        dist = np.array([d.contact[c].dist for c in range(d.ncon)])
        max_pen = float(max(0.0, -dist.min())) if len(dist) else 0.0
        touching = _touching(m, d, n)
        ncon = int(d.ncon)
    else:
        poses = np.empty((0, 4, 4))
        lin = ang = np.zeros(0)
        max_pen, touching, ncon = 0.0, np.zeros((0, 0), dtype=bool), 0
    lowest = np.array([float((o.vertices @ T[:3, :3].T + T[:3, 3])[:, 2].min()) for o, T in zip(left, poses)])
    on_table = lowest <= SUPPORT_TOLERANCE
    supported = _supported(on_table, touching)
    if check_meshes and n:
        pen = mesh_penetration(left, poses)
    else:
        pen = np.zeros((n, n))
        if n:
            pen[np.diag_indices(n)] = np.maximum(0.0, -lowest)
    return SettledScene(
        object_ids=_ro(ids[alive][:n]), names=tuple(meshes[j].name for j in alive[:n]), poses=_ro(poses),
        removed_ids=tuple(int(ids[j]) for j in removed), removed_names=tuple(meshes[j].name for j in removed),
        status=status, sim_time=float(d.time), wall_time=time.perf_counter() - t0,
        max_speed=float(lin.max()) if n else 0.0, max_angular_speed=float(ang.max()) if n else 0.0,
        mean_speed=float(drift[0].max()) if n else 0.0, mean_angular_speed=float(drift[1].max()) if n else 0.0,
        max_penetration=max_pen, num_contacts=ncon, mesh_penetration=_ro(pen), lowest_z=_ro(lowest),
        on_table=_ro(on_table), supported=_ro(supported), initial_ids=_ro(ids), initial_poses=_ro(poses0),
        seed=seed)


def settle_scene(spec: SceneSpec, **kwargs: Any) -> SettledScene:
    """``settle`` with a SceneSpec's ids, seed, library seed, drop and physics."""
    if not isinstance(spec, SceneSpec):
        raise TypeError(f"settle_scene: expected a SceneSpec, got {type(spec).__name__}")
    return settle(spec.object_ids, spec.seed, drop=spec.drop, physics=spec.physics,
                  library_seed=spec.library_seed, **kwargs)


def settle_many(specs: Sequence[SceneSpec], workers: int = 2, **kwargs: Any) -> list[SettledScene]:
    """Settle several scenes on a thread pool (MuJoCo's step releases the GIL);
    each scene runs on one thread, so results equal ``settle_scene`` one by one.
    Returns the results in the order of ``specs``."""
    workers = _integer("settle_many", "workers", workers, 1)
    specs = list(specs)
    # build the (cached) library meshes first: trimesh work holds the GIL
    for s in specs:
        for i in s.object_ids:
            library_object(i, s.library_seed)
    if workers == 1 or len(specs) <= 1:
        return [settle_scene(s, **kwargs) for s in specs]
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as ex:
        return list(ex.map(lambda s: settle_scene(s, **kwargs), specs))


# ---------------------------------------------------------------------------
# Checks
# ---------------------------------------------------------------------------


def _touching(m: mujoco.MjModel, d: mujoco.MjData, n: int) -> np.ndarray:
    """(n + 1, n + 1) bool: bodies in contact with dist <= CONTACT_TOLERANCE; index 0
    is the world (table)."""
    t = np.zeros((n + 1, n + 1), dtype=bool)
    for c in range(d.ncon):
        con = d.contact[c]
        if con.dist <= CONTACT_TOLERANCE:
            a, b = int(m.geom_bodyid[con.geom[0]]), int(m.geom_bodyid[con.geom[1]])
            t[a, b] = t[b, a] = True
    return t


def _supported(on_table: np.ndarray, touching: np.ndarray) -> np.ndarray:
    """(n,) on the table, or connected through touching objects to one that is."""
    n = len(on_table)
    if n == 0:
        return np.zeros(0, dtype=bool)
    sup = on_table.copy()
    adj = touching[1:, 1:]
    while True:
        grow = sup | (adj[:, sup].any(axis=1) if sup.any() else False)
        if (grow == sup).all():
            return sup
        sup = grow


def _winding_inside(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(N,) generalized winding number > 0.5 (Van Oosterom-Strackee solid angles)."""
    out = np.zeros(len(points), dtype=bool)
    per = max(1, (1 << 18) // max(1, len(triangles)))
    for s in range(0, len(points), per):
        p = points[s:s + per]
        a = triangles[None, :, 0] - p[:, None]
        b = triangles[None, :, 1] - p[:, None]
        c = triangles[None, :, 2] - p[:, None]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        num = np.einsum("ijk,ijk->ij", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ijk,ijk->ij", a, b) * lc + np.einsum("ijk,ijk->ij", b, c) * la
               + np.einsum("ijk,ijk->ij", c, a) * lb)
        w = np.arctan2(num, den).sum(axis=1) / (2.0 * np.pi)
        out[s:s + per] = w > 0.5
    return out


def _ray_intersector(mesh: trimesh.Trimesh):
    try:
        from trimesh.ray import ray_pyembree
        return ray_pyembree.RayMeshIntersector(mesh)
    except Exception:  # no embreex: the exact winding-number test does it all (slower)
        return None


def mesh_penetration(objects: Sequence[O.ObjectMesh], poses: Any, num_samples: int = MESH_CHECK_SAMPLES,
                     seed: int = 0) -> np.ndarray:
    """(n, n) m: [i, j] = how deep surface points of fine mesh i lie inside fine
    mesh j (0 if none), and [i, i] = depth of mesh i below the table (z < 0).

    objects: ObjectMesh; poses: (n, 4, 4) T_table_from_object.
    Points of i: all its vertices plus ``num_samples`` area-uniform surface
    samples (``default_rng([seed, i])``). Only pairs whose bounding spheres
    overlap are tested, only points inside j's bounding box: Embree ray parity
    (trimesh, two opposite rays) picks candidates, the exact winding number
    confirms them, and the depth is the exact distance to j's surface. Exact
    up to sampling (the deepest point of a convex-convex contact is a vertex
    or lies on an edge; edges are sampled only at the surface points).
    """
    objects = list(objects)
    n = len(objects)
    poses = _check_poses(poses, n, "mesh_penetration")
    pen = np.zeros((n, n))
    if n == 0:
        return pen
    world_pts = []
    for i, (o, T) in enumerate(zip(objects, poses)):
        m = O.to_trimesh(o)
        samp, _ = trimesh.sample.sample_surface(m, int(num_samples), seed=np.random.default_rng([seed, i]))
        local = np.concatenate([np.asarray(o.vertices), np.asarray(samp)])
        w = local @ T[:3, :3].T + T[:3, 3]
        world_pts.append(w)
        pen[i, i] = max(0.0, -float(np.asarray(o.vertices @ T[:3, :3].T + T[:3, 3])[:, 2].min()))
    radii = [float(np.linalg.norm(o.vertices, axis=1).max()) for o in objects]
    inters: dict[int, Any] = {}
    for j, (oj, Tj) in enumerate(zip(objects, poses)):
        lo, hi = oj.vertices.min(axis=0), oj.vertices.max(axis=0)
        tri = np.asarray(oj.vertices)[np.asarray(oj.faces)]
        for i in range(n):
            if i == j or np.linalg.norm(poses[i][:3, 3] - Tj[:3, 3]) > radii[i] + radii[j]:
                continue
            p = (world_pts[i] - Tj[:3, 3]) @ Tj[:3, :3]  # into j's frame
            box = np.all((p >= lo) & (p <= hi), axis=1)
            if not box.any():
                continue
            cand = p[box]
            if j not in inters:
                inters[j] = _ray_intersector(O.to_trimesh(oj))
            if inters[j] is not None:
                cand = cand[inters[j].contains_points(cand)]
            if len(cand) == 0:
                continue
            cand = cand[_winding_inside(cand, tri)]
            if len(cand):
                pen[i, j] = float(_surface_distance(cand, tri).max())
    return pen


# ---------------------------------------------------------------------------
# Benchmark
# ---------------------------------------------------------------------------


def benchmark_settle(num_objects: Sequence[int] = (1, 5, 10), seeds: Sequence[int] = (0, 1, 2, 3, 4),
                     physics: PhysicsParams | None = None, verbose: bool = True) -> dict[int, dict[str, float]]:
    """Wall time per scene of ``settle`` on this machine for each object count:
    median over ``seeds`` of random scenes (``random_scene_spec(n, seed)``), with
    the time of the mesh check split out. The library meshes are built (cached)
    before timing. Returns {n: {"median_s", "min_s", "sim_s", "check_s",
    "valid"}} and prints a table when verbose."""
    physics = PhysicsParams() if physics is None else physics
    out = {}
    for n in num_objects:
        walls, sims, checks, valid = [], [], [], 0
        for s in seeds:
            spec = random_scene_spec(n, s, physics=physics)
            for i in spec.object_ids:
                for c in COLLISION_MODES:
                    collision_pieces(library_object(i, spec.library_seed), c)
            t = time.perf_counter()
            r = settle_scene(spec, check_meshes=False)
            walls.append(time.perf_counter() - t)
            sims.append(r.sim_time)
            t = time.perf_counter()
            objs = [library_object(i, spec.library_seed) for i in r.object_ids]
            pen = mesh_penetration(objs, r.poses) if r.num_objects else np.zeros((0, 0))
            checks.append(time.perf_counter() - t)
            valid += int(r.settled and r.max_penetration <= PENETRATION_TOLERANCE
                         and (pen.max() if pen.size else 0.0) <= PENETRATION_TOLERANCE and r.supported.all())
        out[n] = {"median_s": float(np.median(walls)), "min_s": float(np.min(walls)),
                  "sim_s": float(np.median(sims)), "check_s": float(np.median(checks)),
                  "valid": valid / len(seeds)}
    if verbose:
        print(f"{'objects':>7} {'settle median s':>16} {'min s':>7} {'sim s':>6} {'mesh check s':>13} {'valid':>6}")
        for n, r in out.items():
            print(f"{n:>7} {r['median_s']:>16.3f} {r['min_s']:>7.3f} {r['sim_s']:>6.2f} {r['check_s']:>13.3f} "
                  f"{r['valid']:>6.2f}")
    return out


__all__ = [
    "COLLISION_MODES", "CONTACT_TOLERANCE", "DropRegion", "MAX_OBJECTS", "MESH_CHECK_SAMPLES",
    "PENETRATION_TOLERANCE", "PhysicsParams", "REFINE_MAX_DISTANCE", "SUPPORT_TOLERANCE", "SceneSpec",
    "SettledScene", "TABLE_GEOM", "benchmark_settle", "bounding_radius", "build_model", "collision_pieces",
    "drop_poses", "library_object", "mesh_penetration", "random_scene_spec", "settle", "settle_many",
    "settle_scene",
]
