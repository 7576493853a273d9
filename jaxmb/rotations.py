"""Rotations: Euler angles, rotation matrices, Euler parameters and angular velocity.

Conventions (the same in every function of this module):

* Angles are in radians.
* ``A`` is the rotation matrix that maps body-frame components to global components,
  ``v_global = A @ v_body``.
* Euler parameters are ``p = [e0, e1, e2, e3]``, **scalar first**, unit norm:
  ``e0 = cos(phi / 2)`` and ``[e1, e2, e3] = sin(phi / 2) * u`` for a rotation by ``phi`` about
  the unit axis ``u``. ``scipy.spatial.transform.Rotation`` stores quaternions **scalar last**
  (``[x, y, z, w]``); convert with :func:`to_scipy_quat` and :func:`from_scipy_quat`.
* Euler sequences are named as in scipy: three letters, no two consecutive ones equal.
  Upper case (``"ZXZ"``, ``"XYZ"``, ...) is intrinsic: rotations about the moving axes, so
  ``A = A1 @ A2 @ A3``. Lower case (``"zxz"``, ``"xyz"``, ...) is extrinsic: rotations about the
  fixed axes, the first applied first, so ``A = A3 @ A2 @ A1``. All 6 proper-Euler sequences
  (``ZXZ XYX YZY ZYZ XZX YXY``) and all 6 Tait-Bryan sequences (``XYZ YZX ZXY XZY ZYX YXZ``)
  are accepted in both kinds.
* Angles returned by :func:`matrix_to_euler` lie in the ranges of scipy's ``as_euler``: the
  first and third in ``[-pi, pi]``; the second in ``[0, pi]`` for proper-Euler sequences and in
  ``[-pi/2, pi/2]`` for Tait-Bryan ones.
* Gimbal lock (second angle 0 or pi for proper Euler, +-pi/2 for Tait-Bryan) leaves only the sum
  or difference of the first and third angles defined. The rule here is scipy's: **the third
  angle is set to zero** and the first carries the whole rotation. No warning is issued; pass
  ``return_gimbal_lock=True`` to get a boolean flag.

Every function takes a single instance and broadcasts over leading batch axes (``...``); it
works under ``jax.jit``, ``jax.vmap``, ``jax.grad`` and ``jax.jacfwd``, with finite values and
gradients at the identity, at gimbal lock and at rotations by pi. Floating dtype is preserved
(float32 in, float32 out); integer input is promoted to JAX's default float. Wrong trailing
shapes, unknown sequences and unknown frames raise ``ValueError`` at trace time.

Angular velocity uses Haug's E and G matrices (Computer-Aided Kinematics and Dynamics of
Mechanical Systems, 1989)::

    E(p) = [-e,  e~ + e0 I]      G(p) = [-e, -e~ + e0 I]          (3 x 4, e = [e1, e2, e3])
    A = E G^T,   omega = 2 E p_dot (global),   omega_bar = 2 G p_dot (body)

where ``e~`` is ``skew(e)``. Nikravesh (Computer-Aided Analysis of Mechanical Systems, 1988)
writes the same two matrices as G and L: **Nikravesh's G is Haug's E, and Nikravesh's L is
Haug's G** (``A = G L^T``, ``omega = 2 G p_dot``, ``omega' = 2 L p_dot`` in his notation).
"""

from __future__ import annotations

import functools
import math

import jax.numpy as jnp
import numpy as np

__all__ = [
    "angular_velocity",
    "angular_velocity_to_euler_rates",
    "axis_angle_to_euler_parameters",
    "compose_euler_parameters",
    "conjugate_euler_parameters",
    "e_matrix",
    "euler_parameter_rates",
    "euler_parameters_to_axis_angle",
    "euler_parameters_to_euler",
    "euler_parameters_to_matrix",
    "euler_rate_matrix",
    "euler_rate_matrix_inverse",
    "euler_rates_to_angular_velocity",
    "euler_to_euler_parameters",
    "euler_to_matrix",
    "from_scipy_quat",
    "g_matrix",
    "matrix_to_euler",
    "matrix_to_euler_parameters",
    "normalize",
    "skew",
    "to_scipy_quat",
]

_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}
_FRAMES = ("global", "body")

# Gimbal lock is declared when sin (or cos) of half the proper-Euler middle angle falls below
# this many machine epsilons of the input dtype. The matrix rebuilt from the locked angles is
# then off by about twice that, i.e. a few hundred eps: ~5e-14 in float64, ~3e-5 in float32.
# Exact-lock inputs built in floating point sit a few eps off the lock, well inside the band.
_LOCK_EPS_FACTOR = 128.0

# The Euler-rate matrix is called singular when |det| (= |sin| or |cos| of the middle angle)
# falls below this many eps; beyond it the rates from the exact inverse are still accurate
# (relative error ~ eps / |det|), only large.
_RATE_SINGULAR_EPS_FACTOR = 128.0


# --------------------------------------------------------------------------------------------
# Argument checking and small numerical helpers
# --------------------------------------------------------------------------------------------


def _as_float(x):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _checked(x, trailing, fn, name):
    """``x`` as a float array whose trailing axes are ``trailing``; ValueError otherwise."""
    x = _as_float(x)
    k = len(trailing)
    if x.ndim < k or tuple(x.shape[x.ndim - k :]) != tuple(trailing):
        want = "(..., " + ", ".join(str(t) for t in trailing) + ")"
        raise ValueError(
            f"{fn}: `{name}` must have shape {want}; got an array of shape {tuple(x.shape)}"
        )
    return x


def _common_dtype(*xs):
    # Arrays rather than dtypes, so a weakly typed Python scalar does not widen float32.
    return jnp.result_type(*xs)


def _const(value, dtype):
    """A NumPy constant as a JAX array of ``dtype`` (keeps float32 inputs float32)."""
    return jnp.asarray(np.asarray(value), dtype=dtype)


def _eps(dtype):
    return float(jnp.finfo(dtype).eps)


@functools.cache
def _parse_seq_cached(seq):
    if len(seq) != 3 or not (seq.isupper() or seq.islower()):
        return None
    low = seq.lower()
    if any(c not in _AXIS_INDEX for c in low) or low[0] == low[1] or low[1] == low[2]:
        return None
    axes = tuple(_AXIS_INDEX[c] for c in low)
    return axes, seq.islower()


def _parse_seq(seq, fn):
    """(axes in the user's order, extrinsic flag) of an Euler sequence name."""
    parsed = _parse_seq_cached(seq) if isinstance(seq, str) else None
    if parsed is None:
        raise ValueError(
            f"{fn}: unknown Euler sequence {seq!r}; expected three letters, all from 'XYZ' "
            "(intrinsic) or all from 'xyz' (extrinsic), with no two consecutive letters equal, "
            "e.g. 'ZXZ', 'XYZ', 'zyx'"
        )
    return parsed


def _check_frame(frame, fn):
    if frame not in _FRAMES:
        raise ValueError(f"{fn}: `frame` must be 'global' or 'body'; got {frame!r}")


def _parity(i, j, k):
    """+1 if (i, j, k) is a cyclic order of (0, 1, 2), -1 otherwise."""
    return 1 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1


def _safe_hypot(x, y):
    """sqrt(x**2 + y**2) with gradient 0 (not NaN) at x = y = 0."""
    r2 = x * x + y * y
    positive = r2 > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, r2, 1.0)), 0.0)


def _safe_atan2(y, x, degenerate):
    """atan2(y, x), with the inputs replaced by (0, 1) where ``degenerate`` (finite gradient)."""
    return jnp.arctan2(jnp.where(degenerate, 0.0, y), jnp.where(degenerate, 1.0, x))


def _wrap(angle):
    """Angle reduced to [-pi, pi]."""
    return angle - (2.0 * math.pi) * jnp.round(angle / (2.0 * math.pi))


def _canonical_sign(p):
    """+1 or -1 such that ``sign * p`` has e0 > 0, or, where e0 == 0, its first nonzero entry
    positive. A constant with respect to AD."""
    sign = jnp.sign(p[3])
    for i in (2, 1, 0):
        sign = jnp.where(p[i] != 0, jnp.sign(p[i]), sign)
    return jnp.where(sign == 0, 1.0, sign).astype(p.dtype)


# --------------------------------------------------------------------------------------------
# Single-instance kernels (broadcast with jnp.vectorize in the public functions)
# --------------------------------------------------------------------------------------------


def _skew_kernel(v):
    z = jnp.zeros((), v.dtype)
    return jnp.stack(
        [
            jnp.stack([z, -v[2], v[1]]),
            jnp.stack([v[2], z, -v[0]]),
            jnp.stack([-v[1], v[0], z]),
        ]
    )


def _elementary_matrix(axis, angle):
    """Rotation by ``angle`` about coordinate axis ``axis`` (0, 1, 2): P + c (I - P) + s K,
    with P the projector on the axis and K its cross-product matrix (exact 0s and 1s)."""
    dtype = angle.dtype
    e = np.zeros(3)
    e[axis] = 1.0
    proj = np.outer(e, e)
    cross = np.array([[0.0, -e[2], e[1]], [e[2], 0.0, -e[0]], [-e[1], e[0], 0.0]])
    return (
        _const(proj, dtype)
        + jnp.cos(angle) * _const(np.eye(3) - proj, dtype)
        + jnp.sin(angle) * _const(cross, dtype)
    )


def _elementary_quat(axis, angle):
    half = 0.5 * angle
    z = jnp.zeros((), angle.dtype)
    vec = [z, z, z]
    vec[axis] = jnp.sin(half)
    return jnp.stack([jnp.cos(half), *vec])


def _quat_mul_kernel(p, q):
    p0, pv = p[0], p[1:]
    q0, qv = q[0], q[1:]
    return jnp.concatenate(
        [
            jnp.reshape(p0 * q0 - jnp.dot(pv, qv), (1,)),
            p0 * qv + q0 * pv + jnp.cross(pv, qv),
        ]
    )


def _ep_to_matrix_kernel(p):
    e0, e = p[0], p[1:]
    eye = jnp.eye(3, dtype=p.dtype)
    return (e0 * e0 - jnp.dot(e, e)) * eye + 2.0 * jnp.outer(e, e) + 2.0 * e0 * _skew_kernel(e)


def _matrix_to_ep_kernel(A):
    # 4 p p^T is a linear function of A for a rotation matrix. Its largest diagonal entry is
    # >= 1 (the four sum to 4), so dividing the matching row by its square root is always
    # well conditioned: Shepperd's choice, written as one row pick instead of four branches.
    t = A[0, 0] + A[1, 1] + A[2, 2]
    d = jnp.stack(
        [1.0 + t, 1.0 + 2.0 * A[0, 0] - t, 1.0 + 2.0 * A[1, 1] - t, 1.0 + 2.0 * A[2, 2] - t]
    )
    s01 = A[2, 1] - A[1, 2]
    s02 = A[0, 2] - A[2, 0]
    s03 = A[1, 0] - A[0, 1]
    s12 = A[0, 1] + A[1, 0]
    s13 = A[0, 2] + A[2, 0]
    s23 = A[1, 2] + A[2, 1]
    m = jnp.stack(
        [
            jnp.stack([d[0], s01, s02, s03]),
            jnp.stack([s01, d[1], s12, s13]),
            jnp.stack([s02, s12, d[2], s23]),
            jnp.stack([s03, s13, s23, d[3]]),
        ]
    )
    k = jnp.argmax(d)
    row = m[k]
    p = row / (2.0 * jnp.sqrt(jnp.maximum(row[k], 0.25)))
    # Unit norm even for a slightly non-orthogonal A; |p| >= 1/2 here, so no guard is needed.
    p = p / jnp.sqrt(jnp.dot(p, p))
    return _canonical_sign(p) * p


def _euler_to_matrix_kernel(angles, axes, extrinsic):
    mats = [_elementary_matrix(a, angles[n]) for n, a in enumerate(axes)]
    if extrinsic:
        mats = mats[::-1]
    return mats[0] @ mats[1] @ mats[2]


def _euler_to_ep_kernel(angles, axes, extrinsic):
    qs = [_elementary_quat(a, angles[n]) for n, a in enumerate(axes)]
    if extrinsic:
        qs = qs[::-1]
    q = _quat_mul_kernel(_quat_mul_kernel(qs[0], qs[1]), qs[2])
    return _canonical_sign(q) * q


def _ep_to_euler_kernel(p, axes, extrinsic):
    """Euler angles of any (not necessarily unit) p, for any sequence, in one parametrised path.

    Work in the extrinsic form (i, j, k): A = R_k(phi3) R_j(phi2) R_i(phi1); an intrinsic
    sequence IJK with angles (a, b, c) is the extrinsic sequence kji with angles (c, b, a).
    For a proper-Euler sequence (k == i) the product of the three elementary quaternions is

        [cos(b/2) cos(s), cos(b/2) sin(s), sin(b/2) cos(d), sin(b/2) sin(d)]

    on the components (0, i, j, l) (sign of the last one by the parity of (i, j, l), l the
    remaining axis), with s = (phi1 + phi3)/2 and d = (phi3 - phi1)/2, so b, s, d follow from
    two hypots and two atan2s. A Tait-Bryan sequence reduces to the proper-Euler case by a
    fixed 45-degree change of variables on the quaternion components (the method of Bernardes
    and Viollet, 2022), after which the middle angle is shifted by -pi/2.
    """
    dtype = p.dtype
    if extrinsic:
        i, j, k = axes
    else:
        k, j, i = axes
    proper = i == k
    l_axis = 3 - i - j if proper else k
    eps_ijl = float(_parity(i, j, l_axis))
    q0, qi, qj, ql = p[0], p[1 + i], p[1 + j], p[1 + l_axis]
    if proper:
        a, b, c, d = q0, qi, qj, eps_ijl * ql
    else:
        a, b, c, d = q0 - qj, qi + eps_ijl * ql, qj + q0, eps_ijl * ql - qi

    r_ab = _safe_hypot(a, b)
    r_cd = _safe_hypot(c, d)
    total = _safe_hypot(r_ab, r_cd)
    tol = _LOCK_EPS_FACTOR * _eps(dtype)
    lock_zero = r_cd <= tol * total  # middle proper-Euler angle 0: only s is defined
    lock_pi = r_ab <= tol * total  # middle proper-Euler angle pi: only d is defined
    locked = lock_zero | lock_pi

    middle = 2.0 * jnp.arctan2(r_cd, r_ab)
    half_sum = _safe_atan2(b, a, lock_pi)
    half_diff = _safe_atan2(d, c, lock_zero)
    # In lock, fill in the undefined half-angle so that the user's third angle comes out zero:
    # extrinsic -> phi3 = 0 -> d = -s; intrinsic -> phi1 = 0 -> d = s.
    fill = 1.0 if not extrinsic else -1.0
    half_diff = jnp.where(lock_zero, fill * half_sum, half_diff)
    half_sum = jnp.where(lock_pi, fill * half_diff, half_sum)

    phi1 = half_sum - half_diff
    phi3 = half_sum + half_diff
    if not proper:
        phi3 = eps_ijl * phi3
        middle = middle - 0.5 * math.pi
    phi1 = _wrap(phi1)
    phi3 = _wrap(phi3)
    # Exact zeros for the locked angle (wrap(0) is already 0; this also fixes -0.0).
    if extrinsic:
        phi3 = jnp.where(locked, 0.0, phi3)
        out = jnp.stack([phi1, middle, phi3])
    else:
        phi1 = jnp.where(locked, 0.0, phi1)
        out = jnp.stack([phi3, middle, phi1])
    return out.astype(dtype), locked


def _rate_columns(angles, axes, extrinsic, frame):
    """Columns b1, b2, b3 of B with omega = B @ angle_rates, in the user's angle order."""
    dtype = angles.dtype
    unit = [_const(np.eye(3)[a], dtype) for a in axes]
    R = [_elementary_matrix(a, angles[n]) for n, a in enumerate(axes)]
    # Write the user's sequence as A = M1 @ M2 @ M3 (intrinsic: Mn = R_n; extrinsic: the
    # reversed order). The rate of the angle of factor Mn contributes, in the global frame,
    # (M1 .. M(n-1)) e_n, and in the body frame (M(n+1) .. M3)^T e_n.
    order = [2, 1, 0] if extrinsic else [0, 1, 2]  # user angle index of M1, M2, M3
    M = [R[n] for n in order]
    e = [unit[n] for n in order]
    if frame == "global":
        cols_m = [e[0], M[0] @ e[1], M[0] @ (M[1] @ e[2])]
    else:
        cols_m = [M[2].T @ (M[1].T @ e[0]), M[2].T @ e[1], e[2]]
    cols = [None, None, None]
    for pos, n in enumerate(order):
        cols[n] = cols_m[pos]
    return cols


def _rate_matrix_kernel(angles, axes, extrinsic, frame):
    return jnp.stack(_rate_columns(angles, axes, extrinsic, frame), axis=-1)


def _rate_matrix_inverse_kernel(angles, axes, extrinsic, frame):
    b1, b2, b3 = _rate_columns(angles, axes, extrinsic, frame)
    det = jnp.dot(b1, jnp.cross(b2, b3))
    singular = jnp.abs(det) <= _RATE_SINGULAR_EPS_FACTOR * _eps(angles.dtype)
    safe_det = jnp.where(singular, 1.0, det)
    regular = jnp.stack([jnp.cross(b2, b3), jnp.cross(b3, b1), jnp.cross(b1, b2)]) / safe_det
    # At the singularity b3 is parallel to b1, and b1, b2 are orthonormal (always: adjacent
    # axes of a sequence stay perpendicular). Keeping the third rate zero, as the angle rule
    # keeps the third angle zero, gives the generalized inverse with rows b1, b2, 0.
    fallback = jnp.stack([b1, b2, jnp.zeros_like(b1)])
    return jnp.where(singular, fallback, regular), singular


def _ep_to_axis_angle_kernel(p):
    p = _canonical_sign(p) * p
    e = p[1:]
    n2 = jnp.dot(e, e)
    nonzero = n2 > 0
    n = jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, n2, 1.0)), 0.0)
    angle = 2.0 * jnp.arctan2(n, p[0])
    default = _const([1.0, 0.0, 0.0], p.dtype)
    axis = jnp.where(nonzero, e / jnp.where(nonzero, n, 1.0), default)
    return axis, angle


def _normalize_kernel(v):
    # Scale by the largest magnitude first, so tiny (even subnormal) vectors normalize exactly
    # instead of underflowing in v . v.
    m = jnp.max(jnp.abs(v))
    nonzero = m > 0
    w = v / jnp.where(nonzero, m, 1.0)
    n = jnp.sqrt(jnp.where(nonzero, jnp.dot(w, w), 1.0))
    default = _const(np.eye(v.shape[0])[0], v.dtype)
    return jnp.where(nonzero, w / n, default)


def _e_matrix_kernel(p):
    e0, e = p[0], p[1:]
    return jnp.concatenate([-e[:, None], _skew_kernel(e) + e0 * jnp.eye(3, dtype=p.dtype)], axis=1)


def _g_matrix_kernel(p):
    e0, e = p[0], p[1:]
    return jnp.concatenate([-e[:, None], -_skew_kernel(e) + e0 * jnp.eye(3, dtype=p.dtype)], axis=1)


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


def skew(v):
    """Cross-product matrix: ``skew(v) @ w == cross(v, w)``.

    Args:
      v: shape ``(..., 3)``.

    Returns:
      Shape ``(..., 3, 3)``, antisymmetric.
    """
    v = _checked(v, (3,), "skew", "v")
    return jnp.vectorize(_skew_kernel, signature="(3)->(3,3)")(v)


def euler_to_matrix(angles, seq="ZXZ"):
    """Rotation matrix of Euler angles.

    Args:
      angles: shape ``(..., 3)``, radians, in the order the sequence names the axes.
      seq: Euler sequence, scipy's naming: upper case intrinsic (``A = A1 A2 A3``), lower case
        extrinsic (``A = A3 A2 A1``); any of the 12 proper-Euler / Tait-Bryan sequences.

    Returns:
      ``A``, shape ``(..., 3, 3)``, mapping body components to global ones.
    """
    axes, extrinsic = _parse_seq(seq, "euler_to_matrix")
    angles = _checked(angles, (3,), "euler_to_matrix", "angles")
    kernel = functools.partial(_euler_to_matrix_kernel, axes=axes, extrinsic=extrinsic)
    return jnp.vectorize(kernel, signature="(3)->(3,3)")(angles)


def euler_parameters_to_euler(p, seq="ZXZ", *, return_gimbal_lock=False):
    """Euler angles of the rotation given by Euler parameters.

    Args:
      p: Euler parameters ``[e0, e1, e2, e3]``, scalar first, shape ``(..., 4)``. Need not be
        unit: only the direction of ``p`` matters (``p`` and ``-p`` give the same angles).
      seq: Euler sequence, as in :func:`euler_to_matrix`.
      return_gimbal_lock: also return a boolean array, shape ``(...)``, true where the sequence
        is at gimbal lock.

    Returns:
      Angles, shape ``(..., 3)``, in scipy's ``as_euler`` ranges (module docstring). At gimbal
      lock the third angle is exactly 0 and the first carries the rotation; the angles always
      rebuild the rotation. Lock is declared when the middle angle is within about
      ``256 * eps`` of its singular value, so the rebuilt matrix matches to that order.
    """
    axes, extrinsic = _parse_seq(seq, "euler_parameters_to_euler")
    p = _checked(p, (4,), "euler_parameters_to_euler", "p")
    kernel = functools.partial(_ep_to_euler_kernel, axes=axes, extrinsic=extrinsic)
    angles, locked = jnp.vectorize(kernel, signature="(4)->(3),()")(p)
    return (angles, locked) if return_gimbal_lock else angles


def matrix_to_euler(A, seq="ZXZ", *, return_gimbal_lock=False):
    """Euler angles of a rotation matrix.

    Args:
      A: rotation matrix, shape ``(..., 3, 3)``.
      seq: Euler sequence, as in :func:`euler_to_matrix`.
      return_gimbal_lock: also return a boolean array, shape ``(...)``, true at gimbal lock.

    Returns:
      Angles, shape ``(..., 3)``, in scipy's ``as_euler`` ranges: first and third in
      ``[-pi, pi]``, second in ``[0, pi]`` (proper Euler) or ``[-pi/2, pi/2]`` (Tait-Bryan).
      At gimbal lock the third angle is set to 0 (scipy's rule), without a warning.

    The matrix goes through :func:`matrix_to_euler_parameters` (Euler parameters
    ``[e0, e1, e2, e3]``, scalar first) and :func:`euler_parameters_to_euler`, which is accurate
    for every rotation, including near gimbal lock and near pi.
    """
    _parse_seq(seq, "matrix_to_euler")
    A = _checked(A, (3, 3), "matrix_to_euler", "A")
    p = matrix_to_euler_parameters(A)
    return euler_parameters_to_euler(p, seq, return_gimbal_lock=return_gimbal_lock)


def euler_parameters_to_matrix(p):
    """Rotation matrix of Euler parameters ``p = [e0, e1, e2, e3]`` (scalar first).

    ``A = (e0^2 - e.e) I + 2 e e^T + 2 e0 skew(e) = E(p) G(p)^T`` with ``e = [e1, e2, e3]``.

    Args:
      p: shape ``(..., 4)``, assumed unit. The formula is the homogeneous quadratic one, so a
        non-unit ``p`` gives ``|p|^2`` times the rotation of ``p / |p|``; call
        :func:`normalize` first if ``p`` may drift off the unit sphere.

    Returns:
      ``A``, shape ``(..., 3, 3)``.
    """
    p = _checked(p, (4,), "euler_parameters_to_matrix", "p")
    return jnp.vectorize(_ep_to_matrix_kernel, signature="(4)->(3,3)")(p)


def matrix_to_euler_parameters(A):
    """Euler parameters ``p = [e0, e1, e2, e3]`` (scalar first) of a rotation matrix.

    Shepperd's method: of ``e0^2, e1^2, e2^2, e3^2`` the largest is taken from the diagonal of
    ``A`` and the other components from off-diagonal sums and differences, which is accurate for
    every rotation, including rotations by pi (where ``e0`` vanishes). The result is normalised
    (so a slightly non-orthogonal ``A`` still gives a unit ``p``).

    Args:
      A: rotation matrix, shape ``(..., 3, 3)``.

    Returns:
      ``p``, shape ``(..., 4)``, unit, with the canonical sign ``e0 >= 0`` (and, where
      ``e0 == 0``, the first nonzero component positive).
    """
    A = _checked(A, (3, 3), "matrix_to_euler_parameters", "A")
    return jnp.vectorize(_matrix_to_ep_kernel, signature="(3,3)->(4)")(A)


def euler_to_euler_parameters(angles, seq="ZXZ"):
    """Euler parameters ``p = [e0, e1, e2, e3]`` (scalar first) of Euler angles.

    Args:
      angles: shape ``(..., 3)``, radians.
      seq: Euler sequence, as in :func:`euler_to_matrix`.

    Returns:
      ``p``, shape ``(..., 4)``, unit, canonical sign as :func:`matrix_to_euler_parameters`
      (``e0 >= 0``), so both give the same ``p`` for the same rotation.
    """
    axes, extrinsic = _parse_seq(seq, "euler_to_euler_parameters")
    angles = _checked(angles, (3,), "euler_to_euler_parameters", "angles")
    kernel = functools.partial(_euler_to_ep_kernel, axes=axes, extrinsic=extrinsic)
    return jnp.vectorize(kernel, signature="(3)->(4)")(angles)


def axis_angle_to_euler_parameters(axis, angle):
    """Euler parameters ``p = [e0, e1, e2, e3]`` (scalar first) of a rotation about an axis.

    ``p = [cos(angle / 2), sin(angle / 2) * u]`` with ``u = axis / |axis|``.

    Args:
      axis: shape ``(..., 3)``; need not be unit. A zero axis is read as the x axis (so the
        result is always a unit ``p``; with angle 0 it is the identity).
      angle: radians, shape ``(...)``; broadcasts against ``axis``'s batch shape.

    Returns:
      ``p``, shape ``(..., 4)``. The sign is not canonicalised: ``e0 < 0`` for angles beyond pi,
      so ``p`` varies continuously with ``angle``.
    """
    axis = _checked(axis, (3,), "axis_angle_to_euler_parameters", "axis")
    angle = _as_float(angle)
    dtype = _common_dtype(axis, angle)
    axis, angle = axis.astype(dtype), angle.astype(dtype)

    def kernel(ax, ang):
        u = _normalize_kernel(ax)
        half = 0.5 * ang
        return jnp.concatenate([jnp.reshape(jnp.cos(half), (1,)), jnp.sin(half) * u])

    return jnp.vectorize(kernel, signature="(3),()->(4)")(axis, angle)


def euler_parameters_to_axis_angle(p):
    """Axis and angle of the rotation given by ``p = [e0, e1, e2, e3]`` (scalar first).

    Args:
      p: shape ``(..., 4)``, unit (only its direction matters; ``p`` and ``-p`` agree).

    Returns:
      ``(axis, angle)``: ``axis`` shape ``(..., 3)``, unit; ``angle`` shape ``(...)``, in
      ``[0, pi]``. At angle 0 the axis is ``[1, 0, 0]``; values and gradients stay finite there.
      At angle pi the axis sign follows the canonical sign of ``p``
      (see :func:`matrix_to_euler_parameters`).
    """
    p = _checked(p, (4,), "euler_parameters_to_axis_angle", "p")
    return jnp.vectorize(_ep_to_axis_angle_kernel, signature="(4)->(3),()")(p)


def normalize(v):
    """``v / |v|`` along the last axis, safe at tiny and zero norms.

    Meant for Euler parameters ``p = [e0, e1, e2, e3]`` (scalar first), shape ``(..., 4)``, but
    works for any trailing length ``n >= 1``. The norm is computed after scaling by the largest
    entry, so even subnormal vectors normalise correctly. The zero vector maps to
    ``[1, 0, ..., 0]`` (the identity, for Euler parameters) with a finite gradient.
    """
    v = _as_float(v)
    if v.ndim < 1 or v.shape[-1] < 1:
        raise ValueError(
            f"normalize: `v` must have shape (..., n) with n >= 1; got an array of shape "
            f"{tuple(v.shape)}"
        )
    return jnp.vectorize(_normalize_kernel, signature="(n)->(n)")(v)


def compose_euler_parameters(p, q):
    """Euler parameters of the rotation ``A(p) @ A(q)``: the quaternion product ``p * q``.

    ``r0 = p0 q0 - pv.qv``, ``rv = p0 qv + q0 pv + pv x qv``, all scalar first
    (``[e0, e1, e2, e3]``). ``q`` is applied first: for a body frame ``q`` relative to an
    intermediate frame ``p``, the result is the body relative to global. Bilinear, so the
    sign is not canonicalised.

    Args:
      p, q: shape ``(..., 4)`` each; batch shapes broadcast.

    Returns:
      Shape ``(..., 4)``.
    """
    p = _checked(p, (4,), "compose_euler_parameters", "p")
    q = _checked(q, (4,), "compose_euler_parameters", "q")
    dtype = _common_dtype(p, q)
    return jnp.vectorize(_quat_mul_kernel, signature="(4),(4)->(4)")(
        p.astype(dtype), q.astype(dtype)
    )


def conjugate_euler_parameters(p):
    """``[e0, -e1, -e2, -e3]``: the inverse rotation of a unit ``p`` (scalar first)."""
    p = _checked(p, (4,), "conjugate_euler_parameters", "p")
    return p * _const([1.0, -1.0, -1.0, -1.0], p.dtype)


def to_scipy_quat(p):
    """Euler parameters ``[e0, e1, e2, e3]`` (scalar first) to scipy's scalar-last quaternion
    ``[x, y, z, w] = [e1, e2, e3, e0]``, e.g. for ``Rotation.from_quat``. Shape ``(..., 4)``."""
    p = _checked(p, (4,), "to_scipy_quat", "p")
    return jnp.concatenate([p[..., 1:], p[..., :1]], axis=-1)


def from_scipy_quat(q):
    """scipy's scalar-last quaternion ``[x, y, z, w]`` (``Rotation.as_quat()``) to Euler
    parameters ``[e0, e1, e2, e3] = [w, x, y, z]`` (scalar first). Shape ``(..., 4)``."""
    q = _checked(q, (4,), "from_scipy_quat", "q")
    return jnp.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def e_matrix(p):
    """Haug's ``E(p) = [-e, skew(e) + e0 I]``, shape ``(..., 3, 4)``, of ``p = [e0, e1, e2, e3]``
    (scalar first).

    ``omega = 2 E p_dot`` (global angular velocity), ``A = E G^T``, ``E E^T = |p|^2 I`` and
    ``E p = 0``. This is the matrix Nikravesh calls G.
    """
    p = _checked(p, (4,), "e_matrix", "p")
    return jnp.vectorize(_e_matrix_kernel, signature="(4)->(3,4)")(p)


def g_matrix(p):
    """Haug's ``G(p) = [-e, -skew(e) + e0 I]``, shape ``(..., 3, 4)``, of
    ``p = [e0, e1, e2, e3]`` (scalar first).

    ``omega_bar = 2 G p_dot`` (body-frame angular velocity), ``A = E G^T``,
    ``G G^T = |p|^2 I`` and ``G p = 0``. This is the matrix Nikravesh calls L.
    """
    p = _checked(p, (4,), "g_matrix", "p")
    return jnp.vectorize(_g_matrix_kernel, signature="(4)->(3,4)")(p)


def angular_velocity(p, p_dot, frame="global"):
    """Angular velocity from Euler parameters and their rates.

    ``omega = 2 E(p) p_dot`` for ``frame="global"`` (so ``skew(omega) = A_dot A^T``) and
    ``omega_bar = 2 G(p) p_dot`` for ``frame="body"`` (``skew(omega_bar) = A^T A_dot``).

    Args:
      p: Euler parameters ``[e0, e1, e2, e3]``, scalar first, unit, shape ``(..., 4)``.
      p_dot: their time derivative, shape ``(..., 4)``, tangent (``p . p_dot = 0``); a radial
        component of ``p_dot`` is ignored (``E p = G p = 0``).
      frame: ``"global"`` or ``"body"``.

    Returns:
      Shape ``(..., 3)``.
    """
    _check_frame(frame, "angular_velocity")
    p = _checked(p, (4,), "angular_velocity", "p")
    p_dot = _checked(p_dot, (4,), "angular_velocity", "p_dot")
    dtype = _common_dtype(p, p_dot)
    mat = _e_matrix_kernel if frame == "global" else _g_matrix_kernel

    def kernel(p, pd):
        return 2.0 * (mat(p) @ pd)

    return jnp.vectorize(kernel, signature="(4),(4)->(3)")(p.astype(dtype), p_dot.astype(dtype))


def euler_parameter_rates(p, omega, frame="global"):
    """Euler-parameter rates from angular velocity; the inverse of :func:`angular_velocity`.

    ``p_dot = E(p)^T omega / 2`` (global) or ``G(p)^T omega_bar / 2`` (body), the tangent rate
    (``p . p_dot = 0``) that reproduces ``omega`` for a unit ``p``.

    Args:
      p: Euler parameters ``[e0, e1, e2, e3]``, scalar first, unit, shape ``(..., 4)``.
      omega: angular velocity in the chosen frame, shape ``(..., 3)``.
      frame: ``"global"`` or ``"body"``.

    Returns:
      Shape ``(..., 4)``.
    """
    _check_frame(frame, "euler_parameter_rates")
    p = _checked(p, (4,), "euler_parameter_rates", "p")
    omega = _checked(omega, (3,), "euler_parameter_rates", "omega")
    dtype = _common_dtype(p, omega)
    mat = _e_matrix_kernel if frame == "global" else _g_matrix_kernel

    def kernel(p, w):
        return 0.5 * (mat(p).T @ w)

    return jnp.vectorize(kernel, signature="(4),(3)->(4)")(p.astype(dtype), omega.astype(dtype))


def euler_rate_matrix(angles, seq="ZXZ", frame="global"):
    """Matrix ``B(angles)`` with ``omega = B @ angle_rates`` for an Euler sequence.

    Column n is the unit axis about which angle n turns, expressed in the global frame
    (``frame="global"``) or in the body frame (``frame="body"``). ``det B`` is ``+-sin`` of the
    middle angle (proper Euler) or ``+-cos`` of it (Tait-Bryan), zero at gimbal lock. ``B``
    itself is finite everywhere; for its inverse see :func:`euler_rate_matrix_inverse`.

    Args:
      angles: shape ``(..., 3)``, radians.
      seq: Euler sequence, as in :func:`euler_to_matrix`.
      frame: ``"global"`` or ``"body"``.

    Returns:
      Shape ``(..., 3, 3)``.
    """
    axes, extrinsic = _parse_seq(seq, "euler_rate_matrix")
    _check_frame(frame, "euler_rate_matrix")
    angles = _checked(angles, (3,), "euler_rate_matrix", "angles")
    kernel = functools.partial(_rate_matrix_kernel, axes=axes, extrinsic=extrinsic, frame=frame)
    return jnp.vectorize(kernel, signature="(3)->(3,3)")(angles)


def euler_rate_matrix_inverse(angles, seq="ZXZ", frame="global", *, return_singular=False):
    """Matrix ``B^-1`` with ``angle_rates = B^-1 @ omega``, safe at gimbal lock.

    Away from lock this is the exact inverse of :func:`euler_rate_matrix`. Where
    ``|det B| <= 128 eps`` (middle angle at its singular value to within that) the first and
    third rates are not separable; then the generalized inverse that keeps the **third rate
    zero** is returned (rows ``b1, b2, 0``, where ``b1`` and ``b2``, the first two columns of
    ``B``, are perpendicular unit vectors), matching the third-angle-zero rule of
    :func:`matrix_to_euler`. It is exact for every ``omega`` that the locked sequence can
    produce, and least squares otherwise. No NaN.

    Args:
      angles: shape ``(..., 3)``, radians.
      seq: Euler sequence, as in :func:`euler_to_matrix`.
      frame: ``"global"`` or ``"body"``: the frame ``omega`` is given in.
      return_singular: also return a boolean array, shape ``(...)``, true where ``B`` was
        singular.

    Returns:
      Shape ``(..., 3, 3)`` (and the flag). Near, but not at, lock the entries grow like
      ``1 / |det B|``: that is the true inverse.
    """
    axes, extrinsic = _parse_seq(seq, "euler_rate_matrix_inverse")
    _check_frame(frame, "euler_rate_matrix_inverse")
    angles = _checked(angles, (3,), "euler_rate_matrix_inverse", "angles")
    kernel = functools.partial(
        _rate_matrix_inverse_kernel, axes=axes, extrinsic=extrinsic, frame=frame
    )
    inv, singular = jnp.vectorize(kernel, signature="(3)->(3,3),()")(angles)
    return (inv, singular) if return_singular else inv


def euler_rates_to_angular_velocity(angles, angle_rates, seq="ZXZ", frame="global"):
    """Angular velocity ``B(angles) @ angle_rates`` (see :func:`euler_rate_matrix`).

    Args:
      angles, angle_rates: shape ``(..., 3)`` each; batch shapes broadcast.
      seq: Euler sequence. frame: ``"global"`` or ``"body"``.

    Returns:
      Shape ``(..., 3)``.
    """
    angles = _checked(angles, (3,), "euler_rates_to_angular_velocity", "angles")
    rates = _checked(angle_rates, (3,), "euler_rates_to_angular_velocity", "angle_rates")
    dtype = _common_dtype(angles, rates)
    B = euler_rate_matrix(angles.astype(dtype), seq, frame)
    return jnp.einsum("...ij,...j->...i", B, rates.astype(dtype))


def angular_velocity_to_euler_rates(
    angles, omega, seq="ZXZ", frame="global", *, return_singular=False
):
    """Euler-angle rates ``B^-1(angles) @ omega`` (see :func:`euler_rate_matrix_inverse`).

    Args:
      angles: shape ``(..., 3)``, radians. omega: shape ``(..., 3)``, in ``frame``.
      seq: Euler sequence. frame: ``"global"`` or ``"body"``.
      return_singular: also return the boolean gimbal-lock flag, shape ``(...)``; at lock
        the third rate is zero.

    Returns:
      Shape ``(..., 3)`` (and the flag).
    """
    angles = _checked(angles, (3,), "angular_velocity_to_euler_rates", "angles")
    omega = _checked(omega, (3,), "angular_velocity_to_euler_rates", "omega")
    dtype = _common_dtype(angles, omega)
    inv, singular = euler_rate_matrix_inverse(
        angles.astype(dtype), seq, frame, return_singular=True
    )
    rates = jnp.einsum("...ij,...j->...i", inv, omega.astype(dtype))
    return (rates, singular) if return_singular else rates
