"""Batched eigendecomposition of symmetric 3x3 matrices, elementwise.

``jnp.linalg.eigh`` runs a general LAPACK / cuSOLVER routine per matrix; for
3x3 matrices that is ~1 us each on a CPU and ~10 ms for 10^6 matrices on an
H200. :func:`eigh3` is written entirely in elementwise arithmetic on the six
distinct entries (no loops, no matmuls, no transcendental functions), so XLA
fuses the whole solve into two kernels on a GPU, whose cost is close to that of
reading the input and writing the output once.

Two formulations are provided (``method=``):

``"closed"`` (default)
  1. Scale by a power of two near the largest |entry| (exact; taken from the
     exponent bits, so from 1e-30 to 1e30 nothing under- or overflows), shift by
     the mean of the diagonal, normalise: ``B = (A/s - q I) / p`` with
     ``tr B = 0`` and ``tr B^2 = 6``, so the eigenvalues ``beta`` of ``B`` are
     the roots of ``beta^3 - 3 beta - det B = 0``, all in ``[-2, 2]``.
  2. Only the *best-separated* eigenvalue is taken from the cubic: the largest
     if ``det B >= 0``, else the smallest. It is the largest root of
     ``beta^3 - 3 beta - |det B| = 0``, which lies in ``[sqrt 3, 2]`` where the
     cubic's slope is >= 6; a quadratic fit plus two Newton steps gives it to
     float32 rounding (no acos/cos, and no loss of accuracy near double
     roots, which is the weak point of the usual trigonometric formula).
  3. Its eigenvector is the largest of the three row cross products of
     ``B - beta I``; that matrix has two eigenvalues of modulus >= sqrt 3, so
     the largest cross product has norm >= 3: always well conditioned.
  4. The other two eigenpairs come from the exact 2x2 compression of ``B`` on
     the orthogonal complement of that vector, diagonalised by one Jacobi
     rotation (exact and stable for equal or nearly equal eigenvalues).
  Exactly degenerate inputs (zero matrix, multiples of I, rank 1) take the
  same arithmetic path (no special branch) and give an orthonormal basis.

``"jacobi"``
  Cyclic Jacobi with a fixed number of sweeps (default 4 for float32, 6 for
  float64; 3 rotations each) on the scaled matrix, followed by a 3-element
  sorting network. About twice the arithmetic of ``"closed"``; kept as the
  cross-check and as the benchmark's second implementation.

Measured on 10^6 random SPD float32 matrices (bench/_kernels_eigh.py):
H100, jax 0.11.2: ``"closed"`` 0.11 ms (2 fused kernels; a read+write of the
data alone takes 0.04 ms), ``"jacobi"`` (4 sweeps) 0.12 ms, ``jnp.linalg.eigh``
9.8 ms. 2-core CPU, jax 0.9.2: ``"closed"`` ~160 ms, ``"jacobi"`` ~300 ms,
``jnp.linalg.eigh`` ~830 ms, numpy ~970 ms. On the CPU XLA materialises
intermediates between ~40 fusions, which is why it is only ~5x faster there.

Both return eigenvalues ascending and an orthonormal, right-handed (det +1)
eigenvector matrix: handedness costs nothing, because every step is a rotation
and column swaps are done as 90-degree rotations ``(a, b) -> (b, -a)``.
Apart from that, the sign of each eigenvector is unspecified.

Gradients use a custom JVP with the analytic eigen-derivative
``dL = diag(V^T dA V)``, ``dV = V (F o (V^T dA V))``,
``F_ij = 1 / (l_j - l_i)``, regularised as
``F_ij = g / (g^2 + delta^2)`` with ``g = l_j - l_i`` and
``delta = 1e-6 * max|l|``: identical to the exact derivative for gaps well
above float32 noise, and finite (the mutual term of a degenerate pair is
dropped, which is the correct derivative of any function invariant to
rotations inside that eigenspace) at exact degeneracy.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _checks

__all__ = ["Eigh3Result", "eigh3"]

_METHODS = ("closed", "jacobi")
# Quadratic fit of the largest root of b^3 - 3 b - 2 rho = 0 on rho in [0, 1]
# (max error 1.1e-3, so two Newton steps reach float32 rounding).
_FIT = (-0.05313741, 0.31917996, 1.73312249)
# Relative gap below which a pair's mutual term in the eigenvector derivative
# is damped (Lorentzian broadening; see the module docstring).
_GRAD_GAP_REL = 1e-6


class Eigh3Result(NamedTuple):
    """``eigenvalues (..., 3)`` ascending, ``eigenvectors (..., 3, 3)``: column j
    is the unit eigenvector of eigenvalue j; orthonormal with det +1."""

    eigenvalues: jax.Array
    eigenvectors: jax.Array


# --------------------------------------------------------------------------
# elementwise helpers on tuples of (...) arrays


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _scale3(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


def _where3(c, a, b):
    return tuple(jnp.where(c, x, y) for x, y in zip(a, b))


def _entries(a):
    """(a00, a01, a02, a11, a12, a22) of the symmetrised matrix."""
    a00, a11, a22 = a[..., 0, 0], a[..., 1, 1], a[..., 2, 2]
    a01 = 0.5 * (a[..., 0, 1] + a[..., 1, 0])
    a02 = 0.5 * (a[..., 0, 2] + a[..., 2, 0])
    a12 = 0.5 * (a[..., 1, 2] + a[..., 2, 1])
    return a00, a01, a02, a11, a12, a22


def _scale_of(e):
    """(s, 1/s) with s a power of two near max|entry| (exact scaling, no divide).

    Built from the exponent bits, so it is cheap integer arithmetic that XLA
    fuses freely. Zero matrix: 1/s = 2^127 (or 2^1023), harmless on zeros.
    """
    m = jnp.abs(e[0])
    for x in e[1:]:
        m = jnp.maximum(m, jnp.abs(x))
    if m.dtype == jnp.float64:
        ity, shift, mask, top = jnp.int64, 52, 2047, 2046
    else:
        ity, shift, mask, top = jnp.int32, 23, 255, 254
    ebits = (jax.lax.bitcast_convert_type(m, ity) >> shift) & mask
    k_inv = jnp.clip(top - ebits, 1, top)
    k = jnp.clip(ebits, 1, top)
    inv_s = jax.lax.bitcast_convert_type(k_inv << shift, m.dtype)
    s = jax.lax.bitcast_convert_type(k << shift, m.dtype)
    return s, inv_s


def _rotate_pair(a, b, c, s):
    """(c a - s b, s a + c b) for 3-vectors a, b."""
    return (tuple(c * x - s * y for x, y in zip(a, b)), tuple(s * x + c * y for x, y in zip(a, b)))


def _jacobi_t(app, aqq, apq):
    """tan of the Jacobi angle annihilating apq (smaller of the two roots)."""
    d = aqq - app
    sgn = jnp.where(d >= 0, 1.0, -1.0).astype(d.dtype)
    den = jnp.abs(d) + jnp.sqrt(d * d + 4.0 * apq * apq)
    return 2.0 * apq * sgn / jnp.where(den > 0, den, jnp.ones_like(den))


def _pack(lam, vecs):
    w = jnp.stack(lam, axis=-1)
    # vecs[j] is column j; V[..., i, j] = vecs[j][i].
    v = jnp.stack([jnp.stack([vecs[j][i] for j in range(3)], axis=-1) for i in range(3)], axis=-2)
    return w, v


# --------------------------------------------------------------------------
# closed form


def _closed(e, newton_steps):
    s, inv_s = _scale_of(e)
    b00, b01, b02, b11, b12, b22 = (x * inv_s for x in e)
    q = (b00 + b11 + b22) * (1.0 / 3.0)
    c00, c11, c22 = b00 - q, b11 - q, b22 - q
    p2 = c00 * c00 + c11 * c11 + c22 * c22 + 2.0 * (b01 * b01 + b02 * b02 + b12 * b12)
    p = jnp.sqrt(p2 * (1.0 / 6.0))
    # p == 0: a multiple of the identity; B = 0 then gives V = an exact basis.
    inv_p = jnp.where(p > 0, 1.0 / jnp.where(p > 0, p, jnp.ones_like(p)), jnp.zeros_like(p))
    m00, m11, m22 = c00 * inv_p, c11 * inv_p, c22 * inv_p
    m01, m02, m12 = b01 * inv_p, b02 * inv_p, b12 * inv_p
    det = m00 * (m11 * m22 - m12 * m12) - m01 * (m01 * m22 - m12 * m02) + m02 * (m01 * m12 - m11 * m02)
    hi = det >= 0  # the largest eigenvalue is the best separated one
    rho = jnp.clip(0.5 * jnp.abs(det), 0.0, 1.0)
    beta = (_FIT[0] * rho + _FIT[1]) * rho + _FIT[2]
    for _ in range(newton_steps):
        beta = beta - (beta * (beta * beta - 3.0) - 2.0 * rho) / (3.0 * (beta * beta - 1.0))
    beta = jnp.where(hi, beta, -beta)

    # eigenvector of beta: largest row cross product of B - beta I.
    r0 = (m00 - beta, m01, m02)
    r1 = (m01, m11 - beta, m12)
    r2 = (m02, m12, m22 - beta)
    x01, x02, x12 = _cross(r0, r1), _cross(r0, r2), _cross(r1, r2)
    n01, n02, n12 = _dot(x01, x01), _dot(x02, x02), _dot(x12, x12)
    best = _where3(n01 >= n02, x01, x02)
    nbest = jnp.maximum(n01, n02)
    best = _where3(n12 > nbest, x12, best)
    nbest = jnp.maximum(nbest, n12)
    v = _scale3(best, jax.lax.rsqrt(nbest))  # nbest >= 9 (see module docstring)

    # orthonormal basis (u, w) of the complement, w = v x u (right-handed).
    use0 = jnp.abs(v[0]) > jnp.abs(v[1])
    zero = jnp.zeros_like(v[0])
    u = _where3(use0, (-v[2], zero, v[0]), (zero, v[2], -v[1]))
    u = _scale3(u, jax.lax.rsqrt(_dot(u, u)))  # |.|^2 >= 1/2
    w = _cross(v, u)

    # 2x2 compression of B on (u, w), diagonalised by one rotation.
    def bmul(x):
        return (
            m00 * x[0] + m01 * x[1] + m02 * x[2],
            m01 * x[0] + m11 * x[1] + m12 * x[2],
            m02 * x[0] + m12 * x[1] + m22 * x[2],
        )

    bu, bw = bmul(u), bmul(w)
    huu, huw, hww = _dot(u, bu), _dot(u, bw), _dot(w, bw)
    t = _jacobi_t(huu, hww, huw)
    cr = jax.lax.rsqrt(1.0 + t * t)
    sr = t * cr
    ea, eb = _rotate_pair(u, w, cr, sr)
    la, lb = huu - t * huw, hww + t * huw
    swap = la > lb  # order the pair; (a, b) -> (b, -a) keeps det +1
    ea, eb = _where3(swap, eb, ea), _where3(swap, _scale3(ea, -1.0), eb)
    la, lb = jnp.minimum(la, lb), jnp.maximum(la, lb)

    # (ea, eb, v) and (v, ea, eb) are both right-handed.
    l1 = jnp.where(hi, la, beta)
    l2 = jnp.where(hi, lb, la)
    l3 = jnp.where(hi, beta, lb)
    v1 = _where3(hi, ea, v)
    v2 = _where3(hi, eb, ea)
    v3 = _where3(hi, v, eb)
    lam = tuple(s * (q + p * x) for x in (l1, l2, l3))
    return lam, (v1, v2, v3)


# --------------------------------------------------------------------------
# cyclic Jacobi


def _jacobi(e, sweeps):
    # A plain divide here: the exponent-bit scaling of _scale_of gets
    # duplicated into every rotation's fusion on the CPU (2x slower there).
    s = jnp.abs(e[0])
    for x in e[1:]:
        s = jnp.maximum(s, jnp.abs(x))
    s = jnp.where(s > 0, s, jnp.ones_like(s))
    inv_s = 1.0 / s
    a00, a01, a02, a11, a12, a22 = (x * inv_s for x in e)
    a = {(0, 0): a00, (0, 1): a01, (0, 2): a02, (1, 1): a11, (1, 2): a12, (2, 2): a22}

    def g(i, j):
        return a[(min(i, j), max(i, j))]

    def put(i, j, x):
        a[(min(i, j), max(i, j))] = x

    one, zero = jnp.ones_like(a00), jnp.zeros_like(a00)
    cols = [(one, zero, zero), (zero, one, zero), (zero, zero, one)]  # columns of V
    for _ in range(sweeps):
        for p_, q_, r_ in ((0, 1, 2), (0, 2, 1), (1, 2, 0)):
            app, aqq, apq = g(p_, p_), g(q_, q_), g(p_, q_)
            t = _jacobi_t(app, aqq, apq)
            c = jax.lax.rsqrt(1.0 + t * t)
            sn = t * c
            arp, arq = g(r_, p_), g(r_, q_)
            put(p_, p_, app - t * apq)
            put(q_, q_, aqq + t * apq)
            put(p_, q_, zero)
            put(r_, p_, c * arp - sn * arq)
            put(r_, q_, sn * arp + c * arq)
            cols[p_], cols[q_] = _rotate_pair(cols[p_], cols[q_], c, sn)
    lam = [a[(0, 0)], a[(1, 1)], a[(2, 2)]]
    # sorting network (0,1), (1,2), (0,1); each swap is (a, b) -> (b, -a).
    for i, j in ((0, 1), (1, 2), (0, 1)):
        sw = lam[i] > lam[j]
        cols[i], cols[j] = _where3(sw, cols[j], cols[i]), _where3(sw, _scale3(cols[i], -1.0), cols[j])
        lam[i], lam[j] = jnp.minimum(lam[i], lam[j]), jnp.maximum(lam[i], lam[j])
    return tuple(s * x for x in lam), tuple(cols)


# --------------------------------------------------------------------------
# custom JVP wrapper


def _mm(a, b):
    """Batched 3x3 matmul as broadcast-multiply-sum (fuses; no batched GEMM)."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _make(method: str, iters: int):
    solve = _closed if method == "closed" else _jacobi

    @jax.custom_jvp
    def core(a):
        return _pack(*solve(_entries(a), iters))

    @core.defjvp
    def core_jvp(primals, tangents):
        (a,), (da,) = primals, tangents
        w, v = core(a)
        da = 0.5 * (da + jnp.swapaxes(da, -1, -2))
        vt = jnp.swapaxes(v, -1, -2)
        pm = _mm(_mm(vt, da), v)  # V^T dA V
        dw = jnp.diagonal(pm, axis1=-2, axis2=-1)
        scale = jnp.max(jnp.abs(w), axis=-1, keepdims=True)
        scale = jnp.where(scale > 0, scale, jnp.ones_like(scale))
        gap = (w[..., None, :] - w[..., :, None]) / scale[..., None]  # gap[i, j] = l_j - l_i
        f = gap / (gap * gap + _GRAD_GAP_REL**2) / scale[..., None]  # zero on the diagonal
        dv = _mm(v, f * pm)
        return (w, v), (dw, dv)

    return core


_CORES: dict = {}


def eigh3(matrices: jax.typing.ArrayLike, *, method: str = "closed", iterations: int | None = None) -> Eigh3Result:
    """Eigendecomposition of batched symmetric 3x3 matrices.

    Args:
      matrices: (..., 3, 3) floating array, any leading dims (including none
        or size 0). The matrix is symmetrised as ``(A + A^T) / 2`` (as
        ``jnp.linalg.eigh`` does), so an asymmetric input gives the
        decomposition of its symmetric part. float16/bfloat16 are computed
        in float32 and cast back; float32 and float64 are computed natively.
        Any units; eigenvalues come in the same units.
      method: ``"closed"`` (default, fastest) or ``"jacobi"`` (fixed-sweep
        cyclic Jacobi); static Python string.
      iterations: static int; Newton steps on the cubic for ``"closed"``
        (default 2 for float32, 3 for float64) or Jacobi sweeps for
        ``"jacobi"`` (default 4 for float32, 6 for float64).

    Returns:
      ``Eigh3Result(eigenvalues, eigenvectors)`` (a NamedTuple, unpacks like
      ``w, v = eigh3(a)``): eigenvalues (..., 3) ascending; eigenvectors
      (..., 3, 3) with column ``j`` the unit eigenvector of eigenvalue ``j``,
      orthonormal and right-handed (det +1); the sign of each column is
      otherwise unspecified, and inside a degenerate eigenspace the basis is
      arbitrary (but orthonormal). Same dtype as the input.

      Accuracy in float32, both methods (tests/test_eigh.py, against float64
      LAPACK on SPD, indefinite, rank-1/2, zero, near- and exactly degenerate
      matrices, entries from 1e-8 to 1e4): tested bounds
      ``max|dl| <= 2e-6 ||A||_2``, ``||A v - l v|| <= 3e-6 ||A||_2``,
      ``max|V^T V - I| <= 2e-6``, ``|det V - 1| <= 2e-6``; measured maxima
      are about 4e-7, 4e-7, 7e-7, 8e-7.

      Differentiable (forward and reverse) through a custom JVP using the
      analytic eigen-derivative, finite everywhere (pairs closer than
      ``1e-6 max|l|`` are damped, see the module docstring).

    Raises:
      ValueError: shape not (..., 3, 3); unknown method; iterations < 1;
        concrete input with NaN/inf (under jit non-finite entries propagate
        to NaN outputs for that matrix only).
      TypeError: non-floating dtype.
    """
    where = "eigh3"
    _checks.check_trailing_shape("matrices", matrices, (3, 3), where)
    _checks.check_float("matrices", matrices, where)
    if method not in _METHODS:
        raise ValueError(f"{where}: method must be one of {_METHODS}, got {method!r}")
    if iterations is not None and (not isinstance(iterations, (int, np.integer)) or iterations < 1):
        raise ValueError(f"{where}: iterations must be a positive int or None, got {iterations!r}")
    _checks.check_finite("matrices", matrices, where)
    a = jnp.asarray(matrices)
    out_dtype = a.dtype
    if a.dtype not in (jnp.float32, jnp.float64):
        a = a.astype(jnp.float32)
    if iterations is None:
        wide = a.dtype == jnp.float64
        iterations = (3 if wide else 2) if method == "closed" else (6 if wide else 4)
    key = (method, int(iterations))
    if key not in _CORES:
        _CORES[key] = _make(method, int(iterations))
    w, v = _CORES[key](a)
    return Eigh3Result(w.astype(out_dtype), v.astype(out_dtype))
