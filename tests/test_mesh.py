"""jaxgrasp.kernels.mesh against plain float64 numpy references (loops over
faces), analytic boxes / spheres, trimesh's embree ray caster, and the usual
jit / vmap / mask / recompile / gradient / bad-input properties."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from hypothesis import given, settings, strategies as st

from jaxgrasp.data import objects as O
from jaxgrasp.kernels import mesh as M

_DIST_ATOL = 3e-6  # distance, unit-scale coordinates (float32 vs float64)
_DIST_ATOL_M = 2e-7  # metres, object-scale (~0.1 m) coordinates
_POINT_ATOL = 2e-5  # closest point coordinates, unit scale (in-plane error ~ eps |AP| / sin(angle))
_T_ATOL = 3e-6  # ray parameter, unit-scale
_WIND_ATOL = 1e-4  # winding number vs the float64 sum
_SD_ATOL_M = 2e-7  # metres: signed distance vs the analytic box
# a few shared shapes: every new (shape, chunk) pair costs a ~1.5 s compile
_P, _F = 256, 130  # random soups (unit-scale coordinates)
_PM = 384  # query points against object meshes


# ---------------------------------------------------------------- references


def ref_point_triangle(p, a, b, c):
    """Closest point of triangle (a, b, c) to each of p (N, 3), float64, by
    candidates: the plane projection when it lies inside a non-degenerate
    triangle, and the closest point of each edge segment. Returns (sq, q, region)
    with region 0..6 = A, B, C, AB, BC, CA, interior (the winning candidate)."""
    p = np.asarray(p, np.float64)
    a, b, c = (np.asarray(x, np.float64) for x in (a, b, c))
    cands, regions = [], []
    for k, (u, v) in enumerate(((a, b), (b, c), (c, a))):
        e = v - u
        ee = e @ e
        t = np.clip(((p - u) @ e) / ee, 0, 1) if ee > 0 else np.zeros(len(p))
        cands.append(u + t[:, None] * e)
        # region: vertex u (t=0), vertex v (t=1), else edge
        names = ((0, 1), (1, 2), (2, 0))[k]
        regions.append(np.where(t <= 0, names[0], np.where(t >= 1, names[1], 3 + k)))
    n = np.cross(b - a, c - a)
    nn = n @ n
    scale = max(np.abs(np.stack([a, b, c])).max(), 1e-300)
    if nn > 1e-24 * scale ** 4:
        q = p - (((p - a) @ n) / nn)[:, None] * n
        wa = np.cross(b - q, c - q) @ n
        wb = np.cross(c - q, a - q) @ n
        wc = np.cross(a - q, b - q) @ n
        inside = (wa >= 0) & (wb >= 0) & (wc >= 0)
        cands.append(np.where(inside[:, None], q, cands[0]))
        regions.append(np.where(inside, 6, regions[0]))
    cands = np.stack(cands, 1)
    regions = np.stack(regions, 1)
    sq = np.sum((cands - p[:, None]) ** 2, -1)
    k = np.argmin(sq, 1)
    idx = np.arange(len(p))
    return sq[idx, k], cands[idx, k], regions[idx, k]


def ref_closest(points, tris, mask=None):
    """(sq (P,), face (P,)) brute force over faces, float64."""
    points = np.asarray(points, np.float64)
    best = np.full(len(points), np.inf)
    face = np.full(len(points), -1)
    for f, t in enumerate(np.asarray(tris, np.float64)):
        if mask is not None and not mask[f]:
            continue
        sq, _, _ = ref_point_triangle(points, *t)
        better = sq < best
        best[better], face[better] = sq[better], f
    return best, face


def ref_winding(points, tris):
    p = np.asarray(points, np.float64)
    total = np.zeros(len(p))
    for t in np.asarray(tris, np.float64):
        a, b, c = t[0] - p, t[1] - p, t[2] - p
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", a, c) * lb \
            + np.einsum("ij,ij->i", b, c) * la
        total += 2 * np.arctan2(num, den)
    return total / (4 * np.pi)


def ref_rays(o, d, tris, t_min=0.0, t_max=np.inf):
    """Nearest Moller-Trumbore hit, float64: (t (R,), face (R,))."""
    o, d = np.asarray(o, np.float64), np.asarray(d, np.float64)
    best = np.full(len(o), np.inf)
    face = np.full(len(o), -1)
    for f, t in enumerate(np.asarray(tris, np.float64)):
        e1, e2 = t[1] - t[0], t[2] - t[0]
        pv = np.cross(d, e2)
        det = pv @ e1
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1 / det
            s = o - t[0]
            u = np.einsum("ij,ij->i", s, pv) * inv
            qv = np.cross(s, e1)
            v = np.einsum("ij,ij->i", d, qv) * inv
            tt = (qv @ e2) * inv
        hit = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (tt > t_min) & (tt <= t_max)
        better = hit & (tt < best)
        best[better], face[better] = tt[better], f
    return best, face


def box_sdf(p, half):
    q = np.abs(np.asarray(p, np.float64)) - half
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


# ---------------------------------------------------------------- data


def random_triangles(rng, n, degenerate=False):
    t = rng.normal(size=(n, 3, 3))
    if degenerate:  # slivers, near-collinear, tiny and zero edges, points
        k = n // 5
        t[:k, 1] = t[:k, 0] + rng.normal(size=(k, 3)) * 1e-6  # tiny edge AB
        t[k:2 * k, 2] = 0.5 * (t[k:2 * k, 0] + t[k:2 * k, 1]) + rng.normal(size=(k, 3)) * 1e-5  # sliver
        t[2 * k:3 * k, 1] = t[2 * k:3 * k, 0]  # exactly coincident A = B
        t[3 * k:4 * k, 2] = 0.3 * t[3 * k:4 * k, 0] + 0.7 * t[3 * k:4 * k, 1]  # exactly collinear
        t[4 * k:5 * k, 1:] = t[4 * k:5 * k, :1]  # a point
    return t


def region_points(rng, t, m=4):
    """m points in each of the 7 Voronoi regions of triangle t (3, 3), off the plane."""
    a, b, c = t
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    cen = (a + b + c) / 3
    out = []
    for _ in range(m):
        h = rng.normal() * 0.5
        for v, u, w in ((a, b, c), (b, c, a), (c, a, b)):  # vertex regions: along the outer bisector
            e1, e2 = (u - v) / np.linalg.norm(u - v), (w - v) / np.linalg.norm(w - v)
            out.append(v - (e1 + e2) * rng.uniform(0.1, 1) + h * n)
        for u, v in ((a, b), (b, c), (c, a)):  # edge regions: outward from the edge midpoint
            mid = u + (v - u) * rng.uniform(0.2, 0.8)
            e = (v - u) / np.linalg.norm(v - u)
            out_dir = np.cross(e, n)
            if out_dir @ (cen - mid) > 0:
                out_dir = -out_dir
            out.append(mid + out_dir * rng.uniform(0.05, 1.0) + h * n)
        w = rng.dirichlet(np.ones(3)) * 0.9 + 0.1 / 3
        out.append(w @ t + h * n)  # interior
    return np.array(out)


def library_mesh(oid):
    o = O.make_object(O.library()[oid])
    return o, np.asarray(o.vertices[o.faces], np.float32)


@pytest.fixture(scope="module")
def torus():
    return library_mesh(64)  # 3,072 faces, watertight, a hole through it


@pytest.fixture(scope="module")
def box_tris():
    half = np.array([0.05, 0.03, 0.02])
    m = trimesh.creation.box(extents=2 * half)
    return half, np.asarray(m.vertices[m.faces], np.float32)


def check_closest(points, tris, res, mask=None, atol=_DIST_ATOL):
    """sq_dist matches the reference; point, face and barycentric are consistent."""
    sq_ref, _ = ref_closest(points, tris, mask)
    sq = np.asarray(res.sq_dist, np.float64)
    np.testing.assert_allclose(np.sqrt(sq), np.sqrt(sq_ref), atol=atol, rtol=1e-6)
    face = np.asarray(res.face)
    bary = np.asarray(res.barycentric, np.float64)
    assert np.all((face >= 0) & (face < len(tris)))
    if mask is not None:
        assert np.all(mask[face])
    assert np.all(bary >= -1e-7) and np.allclose(bary.sum(-1), 1, atol=1e-6)
    t = np.asarray(tris, np.float64)[face]
    np.testing.assert_allclose(np.einsum("pi,pij->pj", bary, t), res.point, atol=max(atol, 1e-6))
    # the reported face really holds a point at that distance
    sq_face = np.array([ref_point_triangle(points[i:i + 1], *t[i])[0][0] for i in range(len(points))])
    np.testing.assert_allclose(np.sqrt(sq_face), np.sqrt(sq_ref), atol=atol, rtol=1e-6)
    np.testing.assert_allclose(np.sum((np.asarray(res.point, np.float64) - points) ** 2, -1), sq,
                               atol=atol * (1 + np.sqrt(sq.max())), rtol=1e-5)


# ---------------------------------------------------------------- closest point


def test_every_voronoi_region_single_triangle():
    rng = np.random.default_rng(0)
    for _ in range(4):
        t = random_triangles(rng, 1)[0]
        p = region_points(rng, t, m=8)
        _, q_ref, reg = ref_point_triangle(p, *t)
        assert set(reg.tolist()) == set(range(7)), "the sample misses a Voronoi region"
        p = np.concatenate([p, rng.normal(size=(_P - len(p), 3))])  # one shape for all small tests
        _, q_ref, _ = ref_point_triangle(p, *t)
        res = M.closest_point_on_triangles(p.astype(np.float32), t[None].astype(np.float32))
        np.testing.assert_allclose(res.point, q_ref, atol=_POINT_ATOL)
        check_closest(p, t[None], res)


@pytest.mark.parametrize("n_faces", [1, _F])
def test_closest_vs_reference_random(n_faces):
    rng = np.random.default_rng(n_faces)
    tris = random_triangles(rng, n_faces)
    points = rng.normal(size=(_P, 3)) * 1.5
    res = M.closest_point_on_triangles(points.astype(np.float32), tris.astype(np.float32))
    check_closest(points, tris, res)


def test_closest_degenerate_triangles():
    rng = np.random.default_rng(3)
    tris = random_triangles(rng, _F, degenerate=True)
    points = np.concatenate([rng.normal(size=(_P - 56, 3)), tris.reshape(-1, 3)[:56] + 1e-3])
    res = M.closest_point_on_triangles(points.astype(np.float32), tris.astype(np.float32))
    assert np.all(np.isfinite(res.sq_dist)) and np.all(np.isfinite(res.point))
    check_closest(points, tris, res, atol=1e-5)
    # each degenerate face alone (its own closest point must be on it)
    for f in range(0, _F, 9):
        r1 = M.closest_point_on_triangles(points.astype(np.float32), tris[f:f + 1].astype(np.float32))
        check_closest(points, tris[f:f + 1], r1, atol=1e-5)


def test_closest_cube_analytic(box_tris):
    half, tris = box_tris
    rng = np.random.default_rng(4)
    p = rng.uniform(-0.12, 0.12, size=(_PM, 3))
    res = M.closest_point_on_triangles(p.astype(np.float32), tris)
    d = np.sqrt(np.asarray(res.sq_dist, np.float64))
    np.testing.assert_allclose(d, np.abs(box_sdf(p, half)), atol=_SD_ATOL_M)


def test_closest_sphere_mesh_analytic():
    r = 0.05
    m = trimesh.creation.icosphere(subdivisions=3, radius=r)
    tris = np.asarray(m.vertices[m.faces], np.float32)
    rng = np.random.default_rng(5)
    u = rng.normal(size=(_PM, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    p = u * rng.uniform(0.06, 0.2, size=(_PM, 1))
    d = np.sqrt(np.asarray(M.closest_point_on_triangles(p.astype(np.float32), tris).sq_dist))
    # the inscribed polyhedron lies between the sphere and its inner radius
    rin = np.min(np.abs(np.einsum("fj,fj->f", m.face_normals, m.triangles[:, 0])))
    assert np.all(d >= np.linalg.norm(p, axis=1) - r - 1e-6)
    assert np.all(d <= np.linalg.norm(p, axis=1) - rin + 1e-6)


def test_closest_library_mesh_vs_reference(torus):
    o, tris = torus
    rng = np.random.default_rng(6)
    p = rng.uniform(-0.06, 0.06, size=(_PM, 3))
    res = M.closest_point_on_triangles(p.astype(np.float32), tris)
    check_closest(p[:200], tris, M.ClosestPoint(*(a[:200] for a in res)), atol=_DIST_ATOL_M)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.lists(st.floats(-2, 2, allow_nan=False), min_size=12, max_size=12))
def test_closest_property_single_triangle(xs):
    t = np.array(xs[:9]).reshape(3, 3)
    p = np.array(xs[9:])[None]
    res = M.closest_point_on_triangles(p.astype(np.float32), t[None].astype(np.float32))
    sq_ref, _, _ = ref_point_triangle(p, *t)
    d = float(np.sqrt(res.sq_dist[0]))
    assert d == pytest.approx(float(np.sqrt(sq_ref[0])), abs=1e-5)
    # never farther than any vertex or the centroid (all on the triangle)
    for q in (*t, t.mean(0)):
        assert d <= np.linalg.norm(p[0] - q) + 1e-5


# ---------------------------------------------------------------- winding number


def test_winding_closed_meshes(torus, box_tris):
    o, tris = torus
    rng = np.random.default_rng(7)
    p = rng.uniform(-0.06, 0.06, size=(4 * _PM, 3)) * np.array([1, 1, 0.3])
    w = np.asarray(M.winding_number(p.astype(np.float32), tris))
    R = (o.extents[0] - o.extents[2]) / 2  # ring radius, tube radius = extent_z / 2
    rho = np.hypot(p[:, 0], p[:, 1])
    f = np.hypot(rho - R, p[:, 2]) - o.extents[2] / 2  # analytic torus SDF (mesh is within 1e-3 of it)
    far = np.abs(f) > 1.5e-3
    inside = f < 0
    assert inside[far].sum() > 30 and (~inside[far]).sum() > 100
    np.testing.assert_allclose(w[far], inside[far].astype(float), atol=_WIND_ATOL)
    # against the float64 reference on a subset
    np.testing.assert_allclose(w[:200], ref_winding(p[:200], tris), atol=_WIND_ATOL)
    # reversed winding: -1 inside
    half, btris = box_tris
    q = rng.uniform(-0.08, 0.08, size=(_PM, 3))
    sdf = box_sdf(q, half)
    ok = np.abs(sdf) > 1e-4
    wb = np.asarray(M.winding_number(q.astype(np.float32), btris[:, ::-1]))
    np.testing.assert_allclose(wb[ok], -(sdf[ok] < 0).astype(float), atol=_WIND_ATOL)


def test_winding_open_mesh_vs_reference():
    rng = np.random.default_rng(8)
    tris = random_triangles(rng, _F)
    p = rng.normal(size=(_P, 3))
    w = np.asarray(M.winding_number(p.astype(np.float32), tris.astype(np.float32)))
    np.testing.assert_allclose(w, ref_winding(p, tris), atol=_WIND_ATOL)


def test_atan2_polynomial():
    rng = np.random.default_rng(9)
    y, x = rng.normal(size=(2, 20000)).astype(np.float32)
    y[:10], x[:10] = 0, np.array([1, -1, 0, 2, -3, 0, 1, -1, 0, 5], np.float32)
    got = np.asarray(M._atan2(jnp.asarray(y), jnp.asarray(x)))
    np.testing.assert_allclose(got, np.arctan2(y.astype(np.float64), x), atol=1.5e-6)


# ---------------------------------------------------------------- signed distance


def test_signed_distance_box_analytic(box_tris):
    half, tris = box_tris
    rng = np.random.default_rng(10)
    p = np.concatenate([rng.uniform(-0.07, 0.07, size=(_PM - 64, 3)), rng.uniform(-0.3, 0.3, size=(64, 3))])
    sd = np.asarray(M.signed_distance(p.astype(np.float32), tris))
    ref = box_sdf(p, half)
    np.testing.assert_allclose(sd, ref, atol=_SD_ATOL_M)
    assert (ref < -1e-3).sum() > 15


def test_signed_distance_library_mesh(torus):
    o, tris = torus
    rng = np.random.default_rng(11)
    p = rng.uniform(-0.08, 0.08, size=(_PM, 3)) * np.array([1, 1, 0.4])
    sd = np.asarray(M.signed_distance(p.astype(np.float32), tris))
    sq_ref, _ = ref_closest(p[:150], tris)
    np.testing.assert_allclose(np.abs(sd[:150]), np.sqrt(sq_ref), atol=_DIST_ATOL_M)
    w = ref_winding(p, tris)
    np.testing.assert_array_equal(sd < 0, w > 0.5)


def test_signed_distance_gradient(box_tris):
    half, tris = box_tris
    rng = np.random.default_rng(12)
    p = rng.uniform(-0.08, 0.08, size=(_PM, 3))
    g = np.asarray(jax.grad(lambda x: jnp.sum(M.signed_distance(x, jnp.asarray(tris))))(jnp.asarray(p, jnp.float32)))
    assert np.all(np.isfinite(g))
    keep = np.abs(box_sdf(p, half)) > 2e-3  # away from the surface (and, below, the medial planes)
    p, g = p[keep], g[keep]
    eps = 1e-4
    for k in range(3):
        e = np.zeros(3)
        e[k] = eps
        fd = (box_sdf(p + e, half) - box_sdf(p - e, half)) / (2 * eps)
        np.testing.assert_allclose(g[:, k], fd, atol=2e-3)
    # unit gradient away from medial surfaces, and translation invariance for the vertices
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1, atol=1e-5)
    p_all = jnp.asarray(rng.uniform(-0.08, 0.08, size=(_PM, 3)), jnp.float32)
    g = np.asarray(jax.grad(lambda x: jnp.sum(M.signed_distance(x, jnp.asarray(tris))))(p_all))
    gt = jax.grad(lambda t: jnp.sum(M.signed_distance(p_all, t)))(jnp.asarray(tris))
    np.testing.assert_allclose(np.asarray(gt).sum((0, 1)), -g.sum(0), atol=1e-4)


# ---------------------------------------------------------------- rays


def test_rays_vs_reference_random():
    rng = np.random.default_rng(13)
    tris = random_triangles(rng, _F)
    o = rng.normal(size=(_P, 3)) * 2
    d = rng.normal(size=(_P, 3))
    d[:5] = 0  # zero directions hit nothing
    res = M.ray_mesh_intersect(o.astype(np.float32), d.astype(np.float32), tris.astype(np.float32))
    t_ref, f_ref = ref_rays(o, d, tris)
    hit_ref = np.isfinite(t_ref)
    assert hit_ref.sum() > 50 and not np.any(np.asarray(res.hit)[:5])
    agree = np.asarray(res.hit) == hit_ref
    assert agree.mean() > 0.995  # disagreements only for rays grazing an edge
    both = np.asarray(res.hit) & hit_ref
    np.testing.assert_allclose(np.asarray(res.t)[both], t_ref[both], atol=_T_ATOL, rtol=1e-5)
    assert (np.asarray(res.face)[both] == f_ref[both]).mean() > 0.99
    assert np.all(np.asarray(res.face)[~np.asarray(res.hit)] == -1)
    assert np.all(np.isinf(np.asarray(res.t)[~np.asarray(res.hit)]))
    # a segment: t_max, and t_min excludes hits behind
    r2 = M.ray_mesh_intersect(o.astype(np.float32), d.astype(np.float32), tris.astype(np.float32),
                              t_min=0.5, t_max=2.0)
    t2, _ = ref_rays(o, d, tris, 0.5, 2.0)
    ok = np.asarray(r2.hit) == np.isfinite(t2)
    assert ok.mean() > 0.995
    assert np.all((np.asarray(r2.t)[np.asarray(r2.hit)] > 0.5) & (np.asarray(r2.t)[np.asarray(r2.hit)] <= 2.0))


def camera_rays(h=90, w=160, f=115.0, z0=-0.3):
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(u - w / 2 + 0.5) / f, (v - h / 2 + 0.5) / f, np.ones_like(u, float)], -1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.tile([0.0, 0.0, z0], (len(d), 1)), d


@pytest.mark.parametrize("oid", [10, 68])  # spoon (thin), torus (hole)
def test_rays_vs_trimesh_embree(oid):
    o, tris = library_mesh(oid)
    m = trimesh.Trimesh(o.vertices, o.faces, process=False)
    org, d = camera_rays()
    rot = trimesh.transformations.rotation_matrix(0.7, [1, 1, 0])[:3, :3]
    d = d @ rot.T
    org = org @ rot.T
    res = M.ray_mesh_intersect(org.astype(np.float32), d.astype(np.float32), tris)
    loc, ir, it = m.ray.intersects_location(org, d, multiple_hits=False)
    t_e = np.full(len(d), np.inf)
    t_e[ir] = np.einsum("ij,ij->i", loc - org[ir], d[ir])
    hit_e = np.isfinite(t_e)
    hit = np.asarray(res.hit)
    assert hit_e.sum() > 200
    assert np.mean(hit == hit_e) > 0.998
    both = hit & hit_e
    np.testing.assert_allclose(np.asarray(res.t)[both], t_e[both], atol=1e-5)


# ---------------------------------------------------------------- properties


def test_rigid_motion_invariance(torus):
    o, tris = torus
    rng = np.random.default_rng(14)
    p = rng.uniform(-0.06, 0.06, size=(_PM, 3)).astype(np.float32)
    rot = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    shift = np.array([0.3, -0.2, 0.5])
    tp = (p.astype(np.float64) @ rot.T + shift).astype(np.float32)
    tt = (tris.astype(np.float64) @ rot.T + shift).astype(np.float32)
    a, b = M.closest_point_on_triangles(p, tris), M.closest_point_on_triangles(tp, tt)
    np.testing.assert_allclose(np.sqrt(a.sq_dist), np.sqrt(b.sq_dist), atol=1e-6)
    # the moved closest point is a closest point of the moved query (ties on the torus' axis may differ)
    moved = np.asarray(a.point, np.float64) @ rot.T + shift
    np.testing.assert_allclose(np.linalg.norm(moved - tp, axis=1), np.sqrt(b.sq_dist), atol=1e-6)
    np.testing.assert_allclose(M.signed_distance(p, tris), M.signed_distance(tp, tt), atol=1e-6)
    np.testing.assert_allclose(M.winding_number(p, tris), M.winding_number(tp, tt), atol=_WIND_ATOL)
    org, d = camera_rays()
    r1 = M.ray_mesh_intersect(org.astype(np.float32), d.astype(np.float32), tris)
    r2 = M.ray_mesh_intersect((org @ rot.T + shift).astype(np.float32), (d @ rot.T).astype(np.float32), tt)
    same = np.asarray(r1.hit) & np.asarray(r2.hit)
    assert np.mean(np.asarray(r1.hit) == np.asarray(r2.hit)) > 0.995 and same.sum() > 50
    np.testing.assert_allclose(np.asarray(r1.t)[same], np.asarray(r2.t)[same], atol=1e-5)


def test_face_permutation_and_chunks_invariance(torus):
    o, tris = torus
    rng = np.random.default_rng(15)
    p = rng.uniform(-0.06, 0.06, size=(_PM, 3)).astype(np.float32)
    perm = rng.permutation(len(tris))
    base = M.closest_point_on_triangles(p, tris)
    for kw, t in (({}, tris[perm]), ({"face_chunk": 17, "point_chunk": 50}, tris)):
        r = M.closest_point_on_triangles(p, t, **kw)
        np.testing.assert_allclose(np.sqrt(r.sq_dist), np.sqrt(base.sq_dist), atol=1e-7)
        np.testing.assert_allclose(r.point, base.point, atol=1e-6)
        sd = M.signed_distance(p, t, **kw)
        np.testing.assert_allclose(sd, M.signed_distance(p, tris), atol=1e-7)


def test_masks_and_bad_values():
    rng = np.random.default_rng(16)
    tris = random_triangles(rng, _F).astype(np.float32)
    p = rng.normal(size=(_P, 3)).astype(np.float32)
    mask = rng.random(_F) < 0.5
    res = M.closest_point_on_triangles(p, tris, mask)
    check_closest(p, tris, res, mask=mask)
    sub = M.closest_point_on_triangles(p, tris[mask])
    np.testing.assert_array_equal(np.flatnonzero(mask)[np.asarray(sub.face)], res.face)
    np.testing.assert_allclose(M.winding_number(p, tris, mask), M.winding_number(p, tris[mask]), atol=1e-6)
    # non-finite faces count as masked; non-finite points get the empty result
    bad = tris.copy()
    bad[~mask, 0, 0] = np.nan
    np.testing.assert_allclose(M.closest_point_on_triangles(p, bad).sq_dist, res.sq_dist)
    pb = p.copy()
    pb[3] = np.inf
    pb[7, 1] = np.nan
    r = M.closest_point_on_triangles(pb, tris)
    assert np.isinf(r.sq_dist[3]) and r.face[7] == -1 and np.all(np.asarray(r.point)[[3, 7]] == 0)
    assert np.isinf(M.signed_distance(pb, tris)[3]) and float(M.winding_number(pb, tris)[7]) == 0
    # all masked / no faces / no points
    none = np.zeros(_F, bool)
    for r in (M.closest_point_on_triangles(p, tris, none), M.closest_point_on_triangles(p, tris[:0])):
        assert np.all(np.isinf(r.sq_dist)) and np.all(np.asarray(r.face) == -1)
        assert np.all(np.asarray(r.barycentric) == 0)
    assert np.all(np.isinf(M.signed_distance(p, tris, none)))
    assert np.all(np.asarray(M.winding_number(p, tris[:0])) == 0)
    rr = M.ray_mesh_intersect(p, p, tris, none)
    assert not np.any(rr.hit) and np.all(np.asarray(rr.face) == -1)
    assert M.closest_point_on_triangles(p[:0], tris).point.shape == (0, 3)
    assert M.signed_distance(p[:0], tris).shape == (0,)
    assert M.ray_mesh_intersect(p[:0], p[:0], tris).t.shape == (0,)
    ro = p.copy()
    ro[0] = np.nan
    assert not bool(M.ray_mesh_intersect(ro, -p, tris).hit[0])


def test_jit_vmap_and_no_recompile(box_tris):
    half, tris = box_tris
    rng = np.random.default_rng(17)
    p = rng.uniform(-0.08, 0.08, size=(3, _PM, 3)).astype(np.float32)
    eager = [M.signed_distance(x, tris) for x in p]
    jitted = jax.jit(lambda x: M.signed_distance(x, tris))(p[0])
    np.testing.assert_allclose(jitted, eager[0], rtol=1e-6, atol=1e-9)
    batched = jax.vmap(lambda x: M.signed_distance(x, tris))(p)
    np.testing.assert_allclose(batched, np.stack(eager), atol=1e-7)
    vc = jax.vmap(lambda x: M.closest_point_on_triangles(x, tris))(p)
    for i in range(3):
        np.testing.assert_allclose(vc.sq_dist[i], M.closest_point_on_triangles(p[i], tris).sq_dist, atol=1e-9)
    d = rng.normal(size=(3, _PM, 3)).astype(np.float32)
    vr = jax.vmap(lambda o, dd: M.ray_mesh_intersect(o, dd, tris))(p, d)
    for i in range(3):
        np.testing.assert_array_equal(vr.face[i], M.ray_mesh_intersect(p[i], d[i], tris).face)
    vw = jax.vmap(lambda x: M.winding_number(x, tris))(p)
    np.testing.assert_allclose(vw[1], M.winding_number(p[1], tris), atol=1e-7)
    # second call with the same shapes: no new compilation
    for impl, call in ((M._closest_impl, lambda x: M.closest_point_on_triangles(x, tris)),
                       (M._signed_impl, lambda x: M.signed_distance(x, tris)),
                       (M._winding_impl, lambda x: M.winding_number(x, tris)),
                       (M._ray_impl, lambda x: M.ray_mesh_intersect(x, x, tris))):
        call(p[0])
        if hasattr(impl, "_cache_size"):
            n0 = impl._cache_size()
            call(p[1])
            assert impl._cache_size() == n0


def test_mesh_triangles():
    o, tris = library_mesh(0)
    t = M.mesh_triangles(o.vertices.astype(np.float32), o.faces)
    np.testing.assert_array_equal(t, tris)
    with pytest.raises(ValueError, match=r"vertex indices must lie in \[0, 8\)"):
        M.mesh_triangles(o.vertices, o.faces + 5)
    with pytest.raises(TypeError, match="integer array"):
        M.mesh_triangles(o.vertices, o.faces.astype(np.float32))
    with pytest.raises(ValueError, match=r"vertices in mesh_triangles: expected shape \(V, 3\)"):
        M.mesh_triangles(o.vertices[:, :2], o.faces)


def test_bad_input():
    t = np.zeros((4, 3, 3), np.float32)
    p = np.zeros((5, 3), np.float32)
    with pytest.raises(ValueError, match=r"points in closest_point_on_triangles: expected shape \(P, 3\), got \(5, 2\)"):
        M.closest_point_on_triangles(p[:, :2], t)
    with pytest.raises(ValueError, match=r"triangles in signed_distance: expected shape \(F, 3, 3\)"):
        M.signed_distance(p, t[:, :2])
    with pytest.raises(TypeError, match="expected a floating-point array, got dtype int32"):
        M.winding_number(p.astype(np.int32), t)
    with pytest.raises(ValueError, match=r"face_mask in closest_point_on_triangles: expected shape \(4,\)"):
        M.closest_point_on_triangles(p, t, np.ones(3, bool))
    with pytest.raises(TypeError, match="face_mask in signed_distance: expected a bool array"):
        M.signed_distance(p, t, np.ones(4, np.int32))
    with pytest.raises(ValueError, match="face_chunk in winding_number: expected a positive int"):
        M.winding_number(p, t, face_chunk=0)
    with pytest.raises(ValueError, match="point_chunk in signed_distance: expected a positive int"):
        M.signed_distance(p, t, point_chunk=2.5)
    with pytest.raises(ValueError, match=r"directions in ray_mesh_intersect: expected shape \(5, 3\)"):
        M.ray_mesh_intersect(p, p[:4], t)
    with pytest.raises(ValueError, match="t_max in ray_mesh_intersect: expected a scalar"):
        M.ray_mesh_intersect(p, p, t, t_max=np.ones(5))
    # shape checks are static: they raise under jit too
    with pytest.raises(ValueError, match=r"expected shape \(P, 3\)"):
        jax.jit(lambda x: M.signed_distance(x, t))(np.zeros((5, 4), np.float32))


def test_tile_order_is_a_tiled_permutation_and_keeps_ray_results():
    h, w, tile = 37, 53, 16  # partial tiles on both edges
    order = M.tile_order(h, w, tile)
    assert order.dtype == np.int32 and np.array_equal(np.sort(order), np.arange(h * w))
    v, u = np.divmod(order, w)
    tiles = (v // tile) * (-(-w // tile)) + u // tile
    assert np.all(np.diff(tiles) >= 0)  # tile by tile, each tile contiguous, tiles row by row
    first = order[: tile * tile]
    assert set(first) == {r * w + c for r in range(tile) for c in range(tile)}
    # rays in tile order give the same hits, pixel for pixel
    obj = O.make_object(O.library()[0])
    tri = M.mesh_triangles(obj.vertices.astype(np.float32), obj.faces)
    f = 150.0  # the 5.5 cm box at 0.3 m covers ~30 px of the middle of the image
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(uu - w / 2) / f, (vv - h / 2) / f, np.ones_like(uu, float)], -1).reshape(-1, 3).astype(np.float32)
    o = np.tile(np.array([0.0, 0.0, -0.3], np.float32), (h * w, 1))
    ref = M.ray_mesh_intersect(o, d, tri)
    got = M.ray_mesh_intersect(o[order], d[order], tri)
    assert 200 < int(ref.hit.sum()) < h * w
    np.testing.assert_array_equal(np.asarray(got.t), np.asarray(ref.t)[order])
    np.testing.assert_array_equal(np.asarray(got.face), np.asarray(ref.face)[order])
    with pytest.raises(ValueError, match="tile"):
        M.tile_order(4, 4, 0)


# ---------------------------------------------------------------- prepared / batched rays


def _ray_bundles(rng, tris, k, r=24):
    """r rays of a compact bundle through mesh k's box, plus (on the box) rays through a shared diagonal."""
    lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
    c = lo + (hi - lo) * rng.uniform(0.2, 0.8, size=(r, 3))
    d = rng.normal(size=(r, 3)) * 0.5 * np.max(hi - lo)
    return (c - d).astype(np.float32), (2 * d).astype(np.float32)


def test_prepared_and_batched_rays_are_bit_identical(torus, box_tris):
    """prepare_ray_mesh + ray_mesh_intersect_prepared == ray_mesh_intersect, and
    ray_mesh_intersect_batched (loop and dense) == per-mesh prepared casts: same t and
    the same face, also on exact ties (a ray through the shared diagonal of two faces)."""
    rng = np.random.default_rng(23)
    half, box = box_tris
    meshes = [torus[1], box, random_triangles(rng, 300).astype(np.float32) * 0.05]
    masks = [None, None, rng.random(300) > 0.2]
    rays = [_ray_bundles(rng, t, k) for k, t in enumerate(meshes)]
    # ties: straight down through the top face's centre (both top triangles hit at the same t)
    o_tie = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], np.float32)
    d_tie = np.array([[0.0, 0.0, -2.0], [0.0, 0.0, 2.0]], np.float32)
    rays[1] = (np.concatenate([o_tie, rays[1][0][2:]]), np.concatenate([d_tie, rays[1][1][2:]]))
    for fc in (None, 1, 4, 12):  # None: the backend's default, clamped to the box's 12 faces
        prepared, refs = [], []
        for t, m, (o, d) in zip(meshes, masks, rays):
            ref = M.ray_mesh_intersect(o, d, t, m, t_min=0.0, t_max=1.0, face_chunk=fc)
            pm = M.prepare_ray_mesh(t, m, face_chunk=fc)
            got = M.ray_mesh_intersect_prepared(o, d, pm, t_min=0.0, t_max=1.0)
            for a, b in zip(ref, got):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
            prepared.append(pm)
            refs.append(ref)
        assert np.asarray(refs[1].hit[:2]).all() and np.asarray(refs[0].hit).sum() > 5
        if fc is None:
            continue
        stacked = M.stack_ray_meshes(prepared)  # different chunk counts: padded with empty chunks
        fmax = max(len(t) for t in meshes)  # the same stack from one (K, F, 3, 3) preparation
        tri_all = np.zeros((3, fmax, 3, 3), np.float32)
        mask_all = np.zeros((3, fmax), bool)
        for k, (t, m) in enumerate(zip(meshes, masks)):
            tri_all[k, :len(t)] = t
            mask_all[k, :len(t)] = True if m is None else m
        at_once = M.prepare_ray_mesh(tri_all, mask_all, face_chunk=fc)
        for a, b in zip(jax.tree_util.tree_leaves(stacked), jax.tree_util.tree_leaves(at_once)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        o, d = np.stack([x[0] for x in rays]), np.stack([x[1] for x in rays])
        for method in ("loop", "dense"):
            got = M.ray_mesh_intersect_batched(o, d, stacked, t_min=0.0, t_max=1.0, method=method)
            for k, ref in enumerate(refs):
                for a, b in zip(ref, got):
                    np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[k])
            off = M.ray_mesh_intersect_batched(o, d, stacked, np.array([True, False, True]), t_min=0.0, t_max=1.0,
                                               method=method)
            assert not np.asarray(off.hit[1]).any() and np.all(np.asarray(off.face[1]) == -1)
            np.testing.assert_array_equal(np.asarray(off.face[0]), np.asarray(refs[0].face))


def test_prepared_rays_bad_input(box_tris):
    _, box = box_tris
    pm = M.prepare_ray_mesh(box)
    o = np.zeros((4, 3), np.float32)
    with pytest.raises(TypeError, match="RayMesh"):
        M.ray_mesh_intersect_prepared(o, o, box)
    if jax.config.jax_enable_x64:  # float64 rays on a float32 mesh
        with pytest.raises(TypeError, match="prepare the mesh"):
            M.ray_mesh_intersect_prepared(o.astype(np.float64), o.astype(np.float64), pm)
    with pytest.raises(ValueError, match=r"\(K, R, 3\)"):
        M.ray_mesh_intersect_batched(o, o, M.stack_ray_meshes([pm]))
    with pytest.raises(ValueError, match="method"):
        M.ray_mesh_intersect_batched(o[None], o[None], M.stack_ray_meshes([pm]), method="bvh")
    with pytest.raises(ValueError, match="chunk"):
        M.stack_ray_meshes([pm, M.prepare_ray_mesh(box, face_chunk=2)])
    assert M.ray_mesh_intersect_prepared(o[:0], o[:0], pm).t.shape == (0,)
