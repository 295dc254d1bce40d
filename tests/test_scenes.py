"""jaxgrasp.data.scenes: drop placement, the MuJoCo model, settling, removal,
the interpenetration / support checks, determinism and input errors."""

import math

import mujoco
import numpy as np
import pytest

from jaxgrasp.data import objects as O
from jaxgrasp.data import scenes as S

REST_HEIGHT_TOL = 3e-4  # m: a settled box / sphere centre against its analytic height
REST_TILT_TOL = math.radians(1.0)  # a settled box's face normal against +z
INSIDE_TOL = 1e-6  # m: a fine vertex inside the union of refined pieces (qhull merges ~2e-7)
MESH_DEPTH_TOL = 1e-6  # m: mesh_penetration of two posed boxes against the analytic overlap
FAST = S.PhysicsParams(max_time=3.0)


def pose(t, R=np.eye(3)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def rot_angle(R):
    return math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))


@pytest.fixture(scope="module")
def box():  # 0.08 x 0.048 x 0.04 m
    return O.make_object(O.ObjectSpec("box", {"size": 0.08, "ratio_y": 0.6, "ratio_z": 0.5}, name="box"))


@pytest.fixture(scope="module")
def sphere():  # radius 0.03 m
    return O.make_object(O.ObjectSpec("ellipsoid", {"size": 0.06, "ratio_b": 1.0, "ratio_c": 1.0}, name="sphere"))


@pytest.fixture(scope="module")
def five():
    return S.settle_scene(S.random_scene_spec(5, seed=0, physics=FAST))


# ---------------------------------------------------------------- analytic rests


def test_box_settles_flat_at_half_height(box):
    r = S.settle([box], initial_poses=[pose([0.01, -0.02, 0.02 + 0.01])], physics=FAST)
    assert r.status == "settled" and r.valid, r
    T = r.poses[0]
    assert abs(T[2, 3] - 0.02) < REST_HEIGHT_TOL, T[2, 3]
    assert rot_angle(T[:3, :3]) < 1e-3
    np.testing.assert_allclose(T[:2, 3], [0.01, -0.02], atol=1e-3)
    assert abs(r.lowest_z[0]) < REST_HEIGHT_TOL and r.on_table[0]
    assert r.object_ids.tolist() == [-1] and r.names == ("box",)


@pytest.mark.parametrize("seed", [0, 1])
def test_randomly_dropped_box_rests_on_a_face(box, seed):
    r = S.settle([box], seed, physics=FAST)
    assert r.settled and r.valid
    R, z = r.poses[0, :3, :3], r.poses[0, 2, 3]
    k = int(np.argmax(np.abs(R[2])))  # the object axis that ends up vertical
    assert math.acos(min(1.0, abs(R[2, k]))) < REST_TILT_TOL
    assert abs(z - box.extents[k] / 2) < REST_HEIGHT_TOL, (k, z)


def test_sphere_at_rest_touches_table(sphere):
    r = S.settle([sphere], 3, physics=FAST)
    assert r.settled and r.valid
    assert -S.PENETRATION_TOLERANCE < r.lowest_z[0] < 1e-4
    # resting on a facet of the 48 x 24 fine mesh: centre between r cos(7.5 deg) and r
    assert 0.03 * math.cos(math.radians(7.5)) - 1e-4 < r.poses[0, 2, 3] < 0.03 + 1e-4
    m = S.build_model([sphere], r.poses)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, S.TABLE_GEOM)
    assert any(table in d.contact[c].geom for c in range(d.ncon))


def test_stacked_box_is_supported_not_on_table(box):
    h = box.extents[2]
    r = S.settle([box, box], initial_poses=[pose([0, 0, h / 2]), pose([0, 0, 1.5 * h + 1e-3])], physics=FAST)
    assert r.settled and r.valid
    assert abs(r.poses[1, 2, 3] - 1.5 * h) < 2 * REST_HEIGHT_TOL
    assert r.on_table.tolist() == [True, False]
    assert r.supported.tolist() == [True, True]


# ---------------------------------------------------------------- 5-object scene


def test_five_object_scene_rests_without_interpenetration(five):
    r = five
    assert r.status == "settled" and r.valid
    assert r.num_objects + len(r.removed_ids) == 5
    assert r.mean_speed < FAST.rest_linear_speed and r.mean_angular_speed < FAST.rest_angular_speed
    assert r.max_penetration <= S.PENETRATION_TOLERANCE
    assert r.max_mesh_penetration <= S.PENETRATION_TOLERANCE
    assert r.supported.all() and (r.lowest_z >= -S.PENETRATION_TOLERANCE).all()
    assert r.poses.shape == (r.num_objects, 4, 4) and not r.poses.flags.writeable
    R = r.poses[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    # both checks again, independently of settle's own bookkeeping
    objs = [S.library_object(i) for i in r.object_ids]
    assert S.mesh_penetration(objs, r.poses, num_samples=800, seed=5).max() <= S.PENETRATION_TOLERANCE
    m = S.build_model(objs, r.poses)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert d.ncon > 0 and min(d.contact[c].dist for c in range(d.ncon)) >= -S.PENETRATION_TOLERANCE
    # every object in contact with the table or another object
    bodies = {int(m.geom_bodyid[g]) for c in range(d.ncon) for g in d.contact[c].geom}
    assert bodies >= set(range(1, r.num_objects + 1))


# ---------------------------------------------------------------- determinism


def test_settle_is_deterministic():
    spec = S.random_scene_spec(3, seed=4, physics=FAST)
    a = S.settle_scene(spec)
    b = S.settle_scene(spec)
    assert np.array_equal(a.poses, b.poses) and a.sim_time == b.sim_time
    assert np.array_equal(a.initial_poses, b.initial_poses)
    many = S.settle_many([spec, S.random_scene_spec(2, seed=5, physics=FAST)], workers=2)
    assert np.array_equal(many[0].poses, a.poses)
    other = S.settle_scene(S.SceneSpec(spec.object_ids, seed=5, physics=FAST))
    assert not np.array_equal(other.initial_poses, a.initial_poses)


def test_drop_poses_in_region_and_spheres_apart():
    ids = list(range(0, 88, 9))[:10]
    objs = [S.library_object(i) for i in ids]
    drop = S.DropRegion()
    P = S.drop_poses(objs, 7, drop)
    np.testing.assert_array_equal(P, S.drop_poses(objs, 7, drop))
    radii = np.array([S.bounding_radius(o) for o in objs])
    c = P[:, :3, 3]
    assert (np.abs(c[:, :2]) <= drop.half_extent + 1e-12).all()
    assert (c[:, 2] - radii >= drop.clearance - 1e-12).all()
    dist = np.linalg.norm(c[:, None] - c[None], axis=-1)
    reach = radii[:, None] + radii[None] + drop.gap
    iu = np.triu_indices(len(objs), 1)
    assert (dist[iu] >= reach[iu] - 1e-9).all()
    R = P[:, :3, :3]
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)


# ---------------------------------------------------------------- removal


def test_object_off_the_table_is_removed_and_rest_resettled(box):
    phys = S.PhysicsParams(max_time=3.0, table_half_extent=0.2)
    r = S.settle([3, 0], initial_poses=[pose([0.35, 0, 0.05]), pose([0, 0, 0.05])], physics=phys)
    assert r.removed_ids == (3,) and r.object_ids.tolist() == [0]
    assert r.initial_ids.tolist() == [3, 0] and r.initial_poses.shape == (2, 4, 4)
    assert r.settled and r.valid and r.poses.shape == (1, 4, 4)
    empty = S.settle([box], initial_poses=[pose([0.5, 0.5, 0.05])], physics=phys)
    assert empty.status == "empty" and empty.num_objects == 0 and not empty.valid
    assert empty.removed_names == ("box",) and empty.poses.shape == (0, 4, 4)


def test_timeout_is_reported_not_raised(box):
    r = S.settle([box], initial_poses=[pose([0, 0, 0.5])], physics=S.PhysicsParams(max_time=0.05, min_time=0.0))
    assert r.status == "timeout" and not r.settled and not r.valid
    assert r.sim_time == pytest.approx(0.05, abs=0.021)


# ---------------------------------------------------------------- model and geometry


def test_build_model_uses_explicit_inertia_and_pieces():
    objs = [S.library_object(i) for i in (6, 10)]  # mug (24 parts), spoon
    m = S.build_model(objs, [pose([0, 0, 0.1]), pose([0.2, 0, 0.1])])
    assert m.nbody == 3 and m.njnt == 2 and m.opt.timestep == S.PhysicsParams().timestep
    assert m.ngeom == 1 + sum(len(o.convex_parts) for o in objs)
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, S.TABLE_GEOM)
    assert m.geom_type[table] == mujoco.mjtGeom.mjGEOM_PLANE and np.allclose(m.geom_pos[table], 0)
    for b, o in enumerate(objs, start=1):
        assert m.body_mass[b] == pytest.approx(o.mass, rel=1e-12)
        np.testing.assert_allclose(m.body_ipos[b], o.center_mass, atol=1e-12)
        Ri = np.empty(9)
        mujoco.mju_quat2Mat(Ri, m.body_iquat[b])
        Ri = Ri.reshape(3, 3)
        np.testing.assert_allclose(Ri @ np.diag(m.body_inertia[b]) @ Ri.T, o.inertia,
                                   atol=1e-9 * np.abs(o.inertia).max())
        assert (m.geom_condim[m.geom_bodyid == b] == 6).all()
    parts = S.build_model(objs[:1], physics=S.PhysicsParams(collision="parts"))
    assert parts.mesh_vertnum.max() <= O.MAX_PART_VERTICES


@pytest.mark.parametrize("oid", [2, 6, 10, 64])  # ellipsoid, mug, spoon, torus
def test_refined_pieces_contain_fine_mesh_and_parts(oid):
    o = S.library_object(oid)
    pieces = S.collision_pieces(o, "refined")
    assert len(pieces) == len(o.convex_parts)
    sd = np.min([S._plane_sd(np.asarray(o.vertices), v, f) for v, f in pieces], axis=0)
    assert sd.max() <= INSIDE_TOL
    for p, (v, f) in zip(o.convex_parts, pieces):
        assert S._plane_sd(np.asarray(p.vertices), v, f).max() <= INSIDE_TOL
    if oid == 2:  # the coarse part alone misses the fine ellipsoid by millimetres
        (v, f), = S.collision_pieces(o, "parts")
        assert S._plane_sd(np.asarray(o.vertices), v, f).max() > 1e-3


def test_mesh_penetration_analytic(box, sphere):
    h = box.extents[2] / 2
    for overlap in (0.005, 0.001):
        pen = S.mesh_penetration([box, box], [pose([0, 0, h]), pose([box.extents[0] - overlap, 0, h])])
        np.testing.assert_allclose(pen, [[0, overlap], [overlap, 0]], atol=MESH_DEPTH_TOL)
    apart = S.mesh_penetration([box, sphere], [pose([0, 0, h]), pose([box.extents[0] / 2 + 0.031, 0, 0.03])])
    assert apart.max() < 1e-9
    sunk = S.mesh_penetration([box], [pose([0, 0, h - 0.002])])
    assert sunk[0, 0] == pytest.approx(0.002, abs=1e-12)


# ---------------------------------------------------------------- specs and errors


def test_random_scene_spec():
    a = S.random_scene_spec(10, seed=3, split="novel")
    assert a == S.random_scene_spec(10, seed=3, split="novel")
    assert len(set(a.object_ids)) == 10 and set(a.object_ids) <= set(O.split_ids("novel"))
    assert a.num_objects == 10


@pytest.mark.parametrize("objects, match", [
    ([88], "unknown object id"), ([-1], "unknown object id"), (["mug"], "unknown object id"),
    ([1.0], "unknown object id"), ([], "1..10 objects"), (list(range(11)), "1..10 objects"),
    ([3, 3], "distinct"), (5, "sequence"),
])
def test_bad_objects(objects, match):
    with pytest.raises(ValueError, match=match):
        S.settle(objects)


@pytest.mark.parametrize("make, match", [
    (lambda: S.PhysicsParams(timestep=float("nan")), "finite"),
    (lambda: S.PhysicsParams(max_time=float("inf")), "finite"),
    (lambda: S.PhysicsParams(friction=(0.7, float("nan"), 0.0)), "finite"),
    (lambda: S.PhysicsParams(timestep=-0.001), "> 0"),
    (lambda: S.PhysicsParams(solref=(0.0015, 1.0)), "timestep"),
    (lambda: S.PhysicsParams(condim=2), "condim"),
    (lambda: S.PhysicsParams(collision="sdf"), "collision"),
    (lambda: S.PhysicsParams(min_time=9.0), "max_time"),
    (lambda: S.DropRegion(half_extent=float("inf")), "finite"),
    (lambda: S.DropRegion(center=(0.0, float("nan"))), "finite"),
    (lambda: S.DropRegion(center=(0.0,)), "center"),
    (lambda: S.SceneSpec((1, 2), seed=-1), "seed"),
    (lambda: S.SceneSpec(()), "1..10 objects"),
    (lambda: S.random_scene_spec(0), "1..10 objects"),
    (lambda: S.random_scene_spec(11), "1..10 objects"),
])
def test_bad_params(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_poses(box):
    with pytest.raises(ValueError, match=r"shape \(1, 4, 4\)"):
        S.settle([box], initial_poses=np.eye(4))
    skew = pose([0, 0, 0.1])
    skew[0, 1] = 0.5
    with pytest.raises(ValueError, match="rigid"):
        S.settle([box], initial_poses=[skew])
    with pytest.raises(ValueError, match="finite"):
        S.build_model([box], [pose([0, 0, float("nan")])])
    with pytest.raises(ValueError, match="ObjectMesh"):
        S.build_model([])
    with pytest.raises(TypeError, match="PhysicsParams"):
        S.settle([box], physics={"timestep": 0.001})
