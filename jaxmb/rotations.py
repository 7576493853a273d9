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
  angle is set to zero** and the first carries the whole rotation. No warning is raised;
  :func:`matrix_gimbal_lock` and :func:`euler_parameters_gimbal_lock` say where.

Every function takes a single instance and broadcasts over leading batch axes (``...``); it
works under ``jax.jit``, ``jax.vmap``, ``jax.grad`` and ``jax.jacfwd``, with finite values and
gradients at the identity, at gimbal lock and at rotations by pi. Floating dtype is preserved
(float32 in, float32 out); integer input is promoted to JAX's default float. Wrong trailing
shapes, unknown sequences and unknown frames raise ``ValueError`` at trace time.

The kernels are jit-compiled with the sequence and the frame passed as data, so an eager call
compiles once per input shape and dtype (a fraction of a second), whatever the sequence;
inside a user's ``jax.jit`` they inline into the caller's computation.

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

import jax
import jax.numpy as jnp
import numpy as np

from ._validation import renamed

__all__ = [
    "angular_velocity",
    "angular_velocity_to_euler_rates",
    "axis_angle_to_euler_parameters",
    "compose_euler_parameters",
    "conjugate_euler_parameters",
    "e_matrix",
    "euler_parameter_rates",
    "euler_parameters_gimbal_lock",
    "euler_parameters_to_axis_angle",
    "euler_parameters_to_euler",
    "euler_parameters_to_matrix",
    "euler_rate_matrix",
    "euler_rate_matrix_inverse",
    "euler_rates_singular",
    "euler_rates_to_angular_velocity",
    "euler_to_euler_parameters",
    "euler_to_matrix",
    "from_scipy_quat",
    "g_matrix",
    "matrix_gimbal_lock",
    "matrix_to_euler",
    "matrix_to_euler_parameters",
    "normalize",
    "skew",
    "to_scipy_quat",
]

_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}
_FRAMES = {"global": 0, "body": 1}

# Gimbal lock is declared when the sine of half the (proper-Euler) distance of the middle angle
# from its singular value is at most this many machine epsilons of the input dtype, i.e. the
# middle angle is within 64 eps of it. The matrix rebuilt from the locked angles is then off
# by at most ~128 eps (~3e-14 in float64, ~1.5e-5 in float32). Matrices built in floating point
# at an exact lock measure about 1 eps off it, well inside the band.
_LOCK_EPS_FACTOR = 32.0

# The Euler-rate matrix is called singular when |det| (= |sin| or |cos| of the middle angle)
# is at most this many eps; outside, the rates from the exact inverse are still accurate
# (relative error ~ eps / |det|), only large.
_RATE_SINGULAR_EPS_FACTOR = 32.0


# --------------------------------------------------------------------------------------------
# Argument checking and small numerical functions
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


def _eps(dtype):
    return float(jnp.finfo(dtype).eps)


def _parity(i, j, k):
    """+1 if (i, j, k) is a cyclic order of (0, 1, 2), -1 otherwise."""
    return 1 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1


# Layout of a sequence code, the small integer array that parametrises every Euler kernel.
# The sequence is data, not a static argument, so one compiled kernel serves all 24 sequences.
# Entries 0-2: the axes (0 = x, 1 = y, 2 = z) in intrinsic form, i.e. A = R(c0) R(c1) R(c2):
# the user's axes for an intrinsic sequence, reversed for an extrinsic one (an extrinsic
# sequence ijk with angles (a, b, c) is the intrinsic sequence KJI with angles (c, b, a)).
_I, _J, _L = 3, 4, 5  # extrinsic form i, j and the axis completing (i, j) (see _ep_to_euler)
_PARITY, _PROPER, _EXTRINSIC = 6, 7, 8


@functools.cache
def _seq_code_cached(seq):
    if len(seq) != 3 or not (seq.isupper() or seq.islower()):
        return None
    low = seq.lower()
    if any(c not in _AXIS_INDEX for c in low) or low[0] == low[1] or low[1] == low[2]:
        return None
    axes = tuple(_AXIS_INDEX[c] for c in low)
    extrinsic = seq.islower()
    # An intrinsic sequence IJK with angles (a, b, c) is the extrinsic sequence kji with
    # angles (c, b, a); the Euler-parameter kernel works on the extrinsic form.
    i, j, k = axes if extrinsic else axes[::-1]
    proper = i == k
    l_axis = 3 - i - j if proper else k
    intrinsic_axes = axes[::-1] if extrinsic else axes
    code = np.array(
        [*intrinsic_axes, i, j, l_axis, _parity(i, j, l_axis), int(proper), int(extrinsic)],
        np.int32,
    )
    code.setflags(write=False)
    return code


def _seq_code(seq, fn):
    """The sequence code of an Euler sequence name; ValueError naming ``fn`` if unknown."""
    code = _seq_code_cached(seq) if isinstance(seq, str) else None
    if code is None:
        raise ValueError(
            f"{fn}: unknown Euler sequence {seq!r}; expected three letters, all from 'XYZ' "
            "(intrinsic) or all from 'xyz' (extrinsic), with no two consecutive letters equal, "
            "e.g. 'ZXZ', 'XYZ', 'zyx'"
        )
    return code


def _frame_code(frame, fn):
    if not isinstance(frame, str) or frame not in _FRAMES:
        raise ValueError(f"{fn}: `frame` must be 'global' or 'body'; got {frame!r}")
    return np.int32(_FRAMES[frame])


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
# Single-instance kernels (broadcast with jnp.vectorize in the jitted implementations)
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


def _unit(axis, dtype):
    """Coordinate unit vector of a (traced) axis index."""
    return (jnp.arange(3) == axis).astype(dtype)


def _elementary_matrix(axis, angle):
    """Rotation by ``angle`` about coordinate axis ``axis``: P + cos (I - P) + sin K, with P the
    projector on the axis and K its cross-product matrix (so the 0s and 1s are exact)."""
    e = _unit(axis, angle.dtype)
    proj = jnp.outer(e, e)
    eye = jnp.eye(3, dtype=angle.dtype)
    return proj + jnp.cos(angle) * (eye - proj) + jnp.sin(angle) * _skew_kernel(e)


def _elementary_quat(axis, angle):
    half = 0.5 * angle
    return jnp.concatenate(
        [jnp.reshape(jnp.cos(half), (1,)), jnp.sin(half) * _unit(axis, angle.dtype)]
    )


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
    pick = (jnp.arange(4) == jnp.argmax(d)).astype(A.dtype)  # one-hot: a dot, not a gather
    row = pick @ m
    p = row / (2.0 * jnp.sqrt(jnp.maximum(pick @ d, 0.25)))
    # Unit norm even for a slightly non-orthogonal A; |p| >= 1/2 here, so no guard is needed.
    p = p / jnp.sqrt(jnp.dot(p, p))
    return _canonical_sign(p) * p


def _intrinsic_angles(angles, code):
    """The user's angles in the order of the intrinsic-form axes code[0:3]."""
    return jnp.where(code[_EXTRINSIC] == 1, angles[::-1], angles)


def _euler_to_matrix_kernel(angles, code):
    a = _intrinsic_angles(angles, code)
    R0, R1, R2 = (_elementary_matrix(code[n], a[n]) for n in range(3))
    return (R0 @ R1) @ R2


def _euler_to_ep_kernel(angles, code):
    a = _intrinsic_angles(angles, code)
    q0, q1, q2 = (_elementary_quat(code[n], a[n]) for n in range(3))
    q = _quat_mul_kernel(_quat_mul_kernel(q0, q1), q2)
    return _canonical_sign(q) * q


def _ep_to_euler_kernel(p, code):
    """Euler angles of any (not necessarily unit) p, for any sequence, in one parametrised path.

    Work in the extrinsic form (i, j, k): A = R_k(phi3) R_j(phi2) R_i(phi1). For a
    proper-Euler sequence (k == i) the product of the three elementary quaternions is

        [cos(b/2) cos(s), cos(b/2) sin(s), sin(b/2) cos(d), par * sin(b/2) sin(d)]

    on the components (0, i, j, l), with l the remaining axis, par the parity of (i, j, l),
    b = phi2, s = (phi1 + phi3)/2 and d = (phi3 - phi1)/2; so b, s and d follow from two hypots
    and two atan2s. A Tait-Bryan sequence (l == k) reduces to that case by a fixed 45-degree
    change of variables on the quaternion components (Bernardes and Viollet, 2022), after
    which the middle angle is shifted by -pi/2 and the third one takes the parity's sign.
    """
    dtype = p.dtype
    i, j, l_axis = code[_I], code[_J], code[_L]
    par = code[_PARITY].astype(dtype)
    proper = code[_PROPER] == 1
    extrinsic = code[_EXTRINSIC] == 1
    q0, qi, qj, ql = p[0], p[1 + i], p[1 + j], p[1 + l_axis]
    a = jnp.where(proper, q0, q0 - qj)
    b = jnp.where(proper, qi, qi + par * ql)
    c = jnp.where(proper, qj, qj + q0)
    d = jnp.where(proper, par * ql, par * ql - qi)

    r_ab = _safe_hypot(a, b)
    r_cd = _safe_hypot(c, d)
    total = _safe_hypot(r_ab, r_cd)
    tol = _LOCK_EPS_FACTOR * _eps(dtype)
    lock_zero = r_cd <= tol * total  # proper-Euler middle angle 0: only s is defined
    lock_pi = r_ab <= tol * total  # proper-Euler middle angle pi: only d is defined
    locked = lock_zero | lock_pi

    middle = 2.0 * jnp.arctan2(r_cd, r_ab)
    half_sum = _safe_atan2(b, a, lock_pi)
    half_diff = _safe_atan2(d, c, lock_zero)
    # In lock, fill in the undefined half-angle so that the user's third angle comes out zero:
    # extrinsic -> phi3 = 0 -> d = -s; intrinsic (user's third is phi1) -> phi1 = 0 -> d = s.
    fill = jnp.where(extrinsic, -1.0, 1.0).astype(dtype)
    half_diff = jnp.where(lock_zero, fill * half_sum, half_diff)
    half_sum = jnp.where(lock_pi, fill * half_diff, half_sum)

    phi1 = _wrap(half_sum - half_diff)
    phi3 = _wrap(jnp.where(proper, 1.0, par) * (half_sum + half_diff))
    middle = jnp.where(proper, middle, middle - 0.5 * math.pi)
    first = jnp.where(extrinsic, phi1, phi3)
    third = jnp.where(extrinsic, phi3, phi1)
    third = jnp.where(locked, 0.0, third)  # exact 0 (not -0.0, not a rounding residue)
    return jnp.stack([first, middle, third]).astype(dtype), locked


def _rate_matrix_kernel(angles, code, body):
    """B with omega = B @ angle_rates; column n is the axis of angle n in the chosen frame.

    In intrinsic form A = R0 R1 R2, the rate of the angle of factor Rn adds R0 .. R(n-1) e_n
    to the global omega and (R(n+1) .. R2)^T e_n to the body one.
    """
    dtype = angles.dtype
    a = _intrinsic_angles(angles, code)
    R0, R1, R2 = (_elementary_matrix(code[n], a[n]) for n in range(3))
    e0, e1, e2 = (_unit(code[n], dtype) for n in range(3))
    cols_global = jnp.stack([e0, R0 @ e1, R0 @ (R1 @ e2)], axis=1)
    cols_body = jnp.stack([R2.T @ (R1.T @ e0), R2.T @ e1, e2], axis=1)
    B = jnp.where(body == 1, cols_body, cols_global)
    # Back to the user's angle order.
    return jnp.where(code[_EXTRINSIC] == 1, B[:, ::-1], B)


def _rate_matrix_inverse_kernel(angles, code, body):
    B = _rate_matrix_kernel(angles, code, body)
    b1, b2, b3 = B[:, 0], B[:, 1], B[:, 2]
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
    default = _unit(0, p.dtype)
    axis = jnp.where(nonzero, e / jnp.where(nonzero, n, 1.0), default)
    return axis, angle


def _normalize_kernel(v):
    # Scale by the largest magnitude first, so tiny vectors normalize exactly instead of
    # underflowing in v . v. (XLA on CPU flushes subnormals to zero; those count as zero.)
    # The scale cancels in v / |v|, so it is held constant for AD: differentiating through it
    # would square a tiny number and overflow.
    m = jax.lax.stop_gradient(jnp.max(jnp.abs(v)))
    nonzero = m > 0
    w = v / jnp.where(nonzero, m, 1.0)
    n = jnp.sqrt(jnp.where(nonzero, jnp.dot(w, w), 1.0))
    default = (jnp.arange(v.shape[0]) == 0).astype(v.dtype)
    return jnp.where(nonzero, w / n, default)


def _e_matrix_kernel(p):
    e0, e = p[0], p[1:]
    eye = jnp.eye(3, dtype=p.dtype)
    return jnp.concatenate([-e[:, None], _skew_kernel(e) + e0 * eye], axis=1)


def _g_matrix_kernel(p):
    e0, e = p[0], p[1:]
    eye = jnp.eye(3, dtype=p.dtype)
    return jnp.concatenate([-e[:, None], -_skew_kernel(e) + e0 * eye], axis=1)


def _angular_velocity_kernel(p, p_dot, body):
    mat = jnp.where(body == 1, _g_matrix_kernel(p), _e_matrix_kernel(p))
    return 2.0 * (mat @ p_dot)


def _ep_rates_kernel(p, omega, body):
    mat = jnp.where(body == 1, _g_matrix_kernel(p), _e_matrix_kernel(p))
    return 0.5 * (mat.T @ omega)


def _axis_angle_to_ep_kernel(axis, angle):
    u = _normalize_kernel(axis)
    half = 0.5 * angle
    return jnp.concatenate([jnp.reshape(jnp.cos(half), (1,)), jnp.sin(half) * u])


# --------------------------------------------------------------------------------------------
# Jitted, broadcasting implementations. Sequence codes and frames are traced arguments, so a
# shape and dtype compile once for every sequence and frame; under a user's jit these inline.
# --------------------------------------------------------------------------------------------


def _broadcasting(kernel, signature, n_data):
    """jit(vectorize(kernel)) over the first ``n_data`` arguments; the rest (sequence code,
    frame flag) are passed unbatched to every instance."""

    @jax.jit
    def impl(*args):
        data, extra = args[:n_data], args[n_data:]
        return jnp.vectorize(lambda *x: kernel(*x, *extra), signature=signature)(*data)

    return impl


_skew = _broadcasting(_skew_kernel, "(3)->(3,3)", 1)
_euler_to_matrix = _broadcasting(_euler_to_matrix_kernel, "(3)->(3,3)", 1)
_euler_to_ep = _broadcasting(_euler_to_ep_kernel, "(3)->(4)", 1)
_ep_to_euler = _broadcasting(_ep_to_euler_kernel, "(4)->(3),()", 1)
_ep_to_matrix = _broadcasting(_ep_to_matrix_kernel, "(4)->(3,3)", 1)
_matrix_to_ep = _broadcasting(_matrix_to_ep_kernel, "(3,3)->(4)", 1)
_axis_angle_to_ep = _broadcasting(_axis_angle_to_ep_kernel, "(3),()->(4)", 2)
_ep_to_axis_angle = _broadcasting(_ep_to_axis_angle_kernel, "(4)->(3),()", 1)
_normalize = _broadcasting(_normalize_kernel, "(n)->(n)", 1)
_quat_mul = _broadcasting(_quat_mul_kernel, "(4),(4)->(4)", 2)
_e_matrix = _broadcasting(_e_matrix_kernel, "(4)->(3,4)", 1)
_g_matrix = _broadcasting(_g_matrix_kernel, "(4)->(3,4)", 1)
_angular_velocity = _broadcasting(_angular_velocity_kernel, "(4),(4)->(3)", 2)
_ep_rates = _broadcasting(_ep_rates_kernel, "(4),(3)->(4)", 2)
_rate_matrix = _broadcasting(_rate_matrix_kernel, "(3)->(3,3)", 1)
_rate_matrix_inverse = _broadcasting(_rate_matrix_inverse_kernel, "(3)->(3,3),()", 1)


@jax.jit
def _matrix_to_euler(A, code):
    return _ep_to_euler(_matrix_to_ep(A), code)


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


def skew(v):
    """Cross-product matrix: ``skew(v) @ w == cross(v, w)``.

    Args:
      v: shape ``(..., 3)``.

    Returns:
      Shape ``(..., 3, 3)``, antisymmetric.

    Example::

        v, u = np.array([1.0, 2.0, 3.0]), np.array([0.0, 1.0, 0.0])
        rot.skew(v) @ u    # the cross product v x u
    """
    v = _checked(v, (3,), "skew", "v")
    return _skew(v)


def euler_to_matrix(angles, seq="ZXZ"):
    """Rotation matrix of Euler angles.

    Args:
      angles: shape ``(..., 3)``, radians, in the order the sequence names the axes.
      seq: Euler sequence, scipy's naming: upper case intrinsic (``A = A1 A2 A3``), lower case
        extrinsic (``A = A3 A2 A1``); any of the 12 proper-Euler / Tait-Bryan sequences.

    Returns:
      ``A``, shape ``(..., 3, 3)``, mapping body components to global ones.

    Example::

        A = rot.euler_to_matrix(np.radians([30.0, 50.0, -20.0]), "ZXZ")
        # the same as scipy's Rotation.from_euler("ZXZ", ...).as_matrix()
    """
    code = _seq_code(seq, "euler_to_matrix")
    angles = _checked(angles, (3,), "euler_to_matrix", "angles")
    return _euler_to_matrix(angles, code)


_LOCK_FLAG = "the flag has its own function"


@renamed(return_gimbal_lock=f"{_LOCK_FLAG}, euler_parameters_gimbal_lock(p, seq)")
def euler_parameters_to_euler(p, seq="ZXZ"):
    """Euler angles of the rotation given by Euler parameters.

    Args:
      p: Euler parameters ``[e0, e1, e2, e3]``, scalar first, shape ``(..., 4)``. Need not be
        unit: only the direction of ``p`` matters (``p`` and ``-p`` give the same angles).
      seq: Euler sequence, as in :func:`euler_to_matrix`.

    Returns:
      Angles, shape ``(..., 3)``, in scipy's ``as_euler`` ranges (module docstring). At gimbal
      lock the third angle is exactly 0 and the first carries the rotation; the angles always
      rebuild the rotation. Lock is declared when the middle angle is within ``64 * eps`` of
      its singular value (eps of the input dtype), so the rebuilt matrix matches to ~128 eps;
      :func:`euler_parameters_gimbal_lock` says where.

    Example::

        p = rot.euler_to_euler_parameters(np.array([0.3, 0.5, -0.2]), "ZXZ")
        rot.euler_parameters_to_euler(p, "ZXZ")    # [0.3, 0.5, -0.2]
    """
    code = _seq_code(seq, "euler_parameters_to_euler")
    p = _checked(p, (4,), "euler_parameters_to_euler", "p")
    return _ep_to_euler(p, code)[0]


def euler_parameters_gimbal_lock(p, seq="ZXZ"):
    """Where :func:`euler_parameters_to_euler` finds the rotation at gimbal lock (and sets the
    third angle to 0): a boolean array, shape ``(...)``.

    Example::

        p = rot.euler_to_euler_parameters(np.array([0.3, 0.0, 0.2]), "ZXZ")
        bool(rot.euler_parameters_gimbal_lock(p, "ZXZ"))   # True: the middle angle is 0
    """
    code = _seq_code(seq, "euler_parameters_gimbal_lock")
    p = _checked(p, (4,), "euler_parameters_gimbal_lock", "p")
    return _ep_to_euler(p, code)[1]


def matrix_gimbal_lock(A, seq="ZXZ"):
    """Where :func:`matrix_to_euler` finds the rotation matrix at gimbal lock (and sets the
    third angle to 0): a boolean array, shape ``(...)``.

    Example::

        A = rot.euler_to_matrix(np.array([0.3, 0.0, 0.2]), "ZXZ")
        rot.matrix_gimbal_lock(A, "ZXZ")    # True: the middle angle is 0
    """
    code = _seq_code(seq, "matrix_gimbal_lock")
    A = _checked(A, (3, 3), "matrix_gimbal_lock", "A")
    return _matrix_to_euler(A, code)[1]


@renamed(return_gimbal_lock=f"{_LOCK_FLAG}, matrix_gimbal_lock(A, seq)")
def matrix_to_euler(A, seq="ZXZ"):
    """Euler angles of a rotation matrix.

    Args:
      A: rotation matrix, shape ``(..., 3, 3)``.
      seq: Euler sequence, as in :func:`euler_to_matrix`.

    Returns:
      Angles, shape ``(..., 3)``, in scipy's ``as_euler`` ranges: first and third in
      ``[-pi, pi]``, second in ``[0, pi]`` (proper Euler) or ``[-pi/2, pi/2]`` (Tait-Bryan).
      At gimbal lock the third angle is set to 0 (scipy's rule), without a warning;
      :func:`matrix_gimbal_lock` says where.

    The matrix goes through :func:`matrix_to_euler_parameters` (Euler parameters
    ``[e0, e1, e2, e3]``, scalar first) and :func:`euler_parameters_to_euler`, which is accurate
    for every rotation, including near gimbal lock and near pi.

    Example::

        A = rot.euler_to_matrix(np.array([0.3, 0.5, -0.2]), "zyx")
        rot.matrix_to_euler(A, "zyx")    # [0.3, 0.5, -0.2]
    """
    code = _seq_code(seq, "matrix_to_euler")
    A = _checked(A, (3, 3), "matrix_to_euler", "A")
    return _matrix_to_euler(A, code)[0]


def euler_parameters_to_matrix(p):
    """Rotation matrix of Euler parameters ``p = [e0, e1, e2, e3]`` (scalar first).

    ``A = (e0^2 - e.e) I + 2 e e^T + 2 e0 skew(e) = E(p) G(p)^T`` with ``e = [e1, e2, e3]``.

    Args:
      p: shape ``(..., 4)``, assumed unit. The formula is the homogeneous quadratic one, so a
        non-unit ``p`` gives ``|p|^2`` times the rotation of ``p / |p|``; call
        :func:`normalize` first if ``p`` may drift off the unit sphere.

    Returns:
      ``A``, shape ``(..., 3, 3)``.

    Example::

        rot.euler_parameters_to_matrix(np.array([np.cos(0.2), 0.0, 0.0, np.sin(0.2)]))
        # a rotation by 0.4 about z
    """
    p = _checked(p, (4,), "euler_parameters_to_matrix", "p")
    return _ep_to_matrix(p)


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

    Example::

        rot.matrix_to_euler_parameters(np.eye(3))    # [1, 0, 0, 0]
    """
    A = _checked(A, (3, 3), "matrix_to_euler_parameters", "A")
    return _matrix_to_ep(A)


def euler_to_euler_parameters(angles, seq="ZXZ"):
    """Euler parameters ``p = [e0, e1, e2, e3]`` (scalar first) of Euler angles.

    Args:
      angles: shape ``(..., 3)``, radians.
      seq: Euler sequence, as in :func:`euler_to_matrix`.

    Returns:
      ``p``, shape ``(..., 4)``, unit, canonical sign as :func:`matrix_to_euler_parameters`
      (``e0 >= 0``), so both give the same ``p`` for the same rotation.

    Example::

        p = rot.euler_to_euler_parameters(np.array([np.pi / 2, 0.0, 0.0]), "ZXZ")
        # [cos(pi/4), 0, 0, sin(pi/4)]
    """
    code = _seq_code(seq, "euler_to_euler_parameters")
    angles = _checked(angles, (3,), "euler_to_euler_parameters", "angles")
    return _euler_to_ep(angles, code)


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

    Example::

        rot.axis_angle_to_euler_parameters(np.array([0.0, 0.0, 1.0]), np.pi / 2)
        # [cos(pi/4), 0, 0, sin(pi/4)]
    """
    axis = _checked(axis, (3,), "axis_angle_to_euler_parameters", "axis")
    angle = _as_float(angle)
    dtype = _common_dtype(axis, angle)
    axis, angle = axis.astype(dtype), angle.astype(dtype)

    return _axis_angle_to_ep(axis, angle)


def euler_parameters_to_axis_angle(p):
    """Axis and angle of the rotation given by ``p = [e0, e1, e2, e3]`` (scalar first).

    Args:
      p: shape ``(..., 4)``, unit (only its direction matters; ``p`` and ``-p`` agree).

    Returns:
      ``(axis, angle)``: ``axis`` shape ``(..., 3)``, unit; ``angle`` shape ``(...)``, in
      ``[0, pi]``. At angle 0 the axis is ``[1, 0, 0]``; values and gradients stay finite there.
      At angle pi the axis sign follows the canonical sign of ``p``
      (see :func:`matrix_to_euler_parameters`).

    Example::

        p = np.array([np.cos(0.2), 0.0, np.sin(0.2), 0.0])
        axis, angle = rot.euler_parameters_to_axis_angle(p)
        # axis [0, 1, 0], angle 0.4
    """
    p = _checked(p, (4,), "euler_parameters_to_axis_angle", "p")
    return _ep_to_axis_angle(p)


def normalize(v):
    """``v / |v|`` along the last axis, safe at tiny and zero norms.

    Meant for Euler parameters ``p = [e0, e1, e2, e3]`` (scalar first), shape ``(..., 4)``, but
    works for any trailing length ``n >= 1``. The norm is computed after scaling by the largest
    entry, so tiny vectors (down to the smallest normal number) normalise correctly. The zero
    vector maps to ``[1, 0, ..., 0]`` (the identity, for Euler parameters) with a finite gradient.

    Example::

        rot.normalize(np.array([2.0, 0.0, 0.0, 0.0]))    # [1, 0, 0, 0]
    """
    v = _as_float(v)
    if v.ndim < 1 or v.shape[-1] < 1:
        raise ValueError(
            f"normalize: `v` must have shape (..., n) with n >= 1; got an array of shape "
            f"{tuple(v.shape)}"
        )
    return _normalize(v)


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

    Example::

        p = rot.axis_angle_to_euler_parameters(np.array([1.0, 0.0, 0.0]), 0.4)
        q = rot.axis_angle_to_euler_parameters(np.array([0.0, 1.0, 0.0]), -0.7)
        pq = rot.compose_euler_parameters(p, q)    # A(pq) = A(p) A(q)
    """
    p = _checked(p, (4,), "compose_euler_parameters", "p")
    q = _checked(q, (4,), "compose_euler_parameters", "q")
    dtype = _common_dtype(p, q)
    return _quat_mul(p.astype(dtype), q.astype(dtype))


def conjugate_euler_parameters(p):
    """``[e0, -e1, -e2, -e3]``: the inverse rotation of a unit ``p`` (scalar first).

    Example::

        p = rot.axis_angle_to_euler_parameters(np.array([0.0, 1.0, 0.0]), 0.4)
        rot.compose_euler_parameters(p, rot.conjugate_euler_parameters(p))    # [1, 0, 0, 0]
    """
    p = _checked(p, (4,), "conjugate_euler_parameters", "p")
    return p * jnp.asarray([1.0, -1.0, -1.0, -1.0], dtype=p.dtype)


def to_scipy_quat(p):
    """Euler parameters ``[e0, e1, e2, e3]`` (scalar first) to scipy's scalar-last quaternion
    ``[x, y, z, w] = [e1, e2, e3, e0]``, e.g. for ``Rotation.from_quat``. Shape ``(..., 4)``.

    Example::

        rot.to_scipy_quat(np.array([1.0, 0.0, 0.0, 0.0]))    # [0, 0, 0, 1]: scalar last
    """
    p = _checked(p, (4,), "to_scipy_quat", "p")
    return jnp.concatenate([p[..., 1:], p[..., :1]], axis=-1)


def from_scipy_quat(q):
    """scipy's scalar-last quaternion ``[x, y, z, w]`` (``Rotation.as_quat()``) to Euler
    parameters ``[e0, e1, e2, e3] = [w, x, y, z]`` (scalar first). Shape ``(..., 4)``.

    Example::

        rot.from_scipy_quat(np.array([0.0, 0.0, 0.0, 1.0]))    # [1, 0, 0, 0]
    """
    q = _checked(q, (4,), "from_scipy_quat", "q")
    return jnp.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def e_matrix(p):
    """Haug's ``E(p) = [-e, skew(e) + e0 I]``, shape ``(..., 3, 4)``, of ``p = [e0, e1, e2, e3]``
    (scalar first).

    ``omega = 2 E p_dot`` (global angular velocity), ``A = E G^T``, ``E E^T = |p|^2 I`` and
    ``E p = 0``. This is the matrix Nikravesh calls G.

    Example::

        p = rot.normalize(np.array([0.9, 0.1, -0.3, 0.2]))
        rot.e_matrix(p) @ rot.g_matrix(p).T    # the rotation matrix of p
    """
    p = _checked(p, (4,), "e_matrix", "p")
    return _e_matrix(p)


def g_matrix(p):
    """Haug's ``G(p) = [-e, -skew(e) + e0 I]``, shape ``(..., 3, 4)``, of
    ``p = [e0, e1, e2, e3]`` (scalar first).

    ``omega_bar = 2 G p_dot`` (body-frame angular velocity), ``A = E G^T``,
    ``G G^T = |p|^2 I`` and ``G p = 0``. This is the matrix Nikravesh calls L.

    Example::

        p = rot.normalize(np.array([0.9, 0.1, -0.3, 0.2]))
        omega_body = 2 * rot.g_matrix(p) @ np.zeros(4)    # at rest
    """
    p = _checked(p, (4,), "g_matrix", "p")
    return _g_matrix(p)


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

    Example::

        p = rot.axis_angle_to_euler_parameters(np.array([0.0, 0.0, 1.0]), 0.3)
        p_dot = rot.euler_parameter_rates(p, np.array([0.0, 0.0, 2.0]))
        rot.angular_velocity(p, p_dot)    # [0, 0, 2]
    """
    body = _frame_code(frame, "angular_velocity")
    p = _checked(p, (4,), "angular_velocity", "p")
    p_dot = _checked(p_dot, (4,), "angular_velocity", "p_dot")
    dtype = _common_dtype(p, p_dot)
    return _angular_velocity(p.astype(dtype), p_dot.astype(dtype), body)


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

    Example::

        p = rot.normalize(np.array([0.9, 0.1, -0.3, 0.2]))
        p_dot = rot.euler_parameter_rates(p, np.array([0.3, -1.0, 2.0]))    # p . p_dot = 0
    """
    body = _frame_code(frame, "euler_parameter_rates")
    p = _checked(p, (4,), "euler_parameter_rates", "p")
    omega = _checked(omega, (3,), "euler_parameter_rates", "omega")
    dtype = _common_dtype(p, omega)
    return _ep_rates(p.astype(dtype), omega.astype(dtype), body)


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

    Example::

        B = rot.euler_rate_matrix(np.array([0.3, 0.5, -0.2]), "ZXZ")
        omega = B @ np.array([1.0, 0.0, 0.0])    # the first rate alone turns about z
    """
    code = _seq_code(seq, "euler_rate_matrix")
    body = _frame_code(frame, "euler_rate_matrix")
    angles = _checked(angles, (3,), "euler_rate_matrix", "angles")
    return _rate_matrix(angles, code, body)


_SINGULAR_FLAG = "the flag has its own function, euler_rates_singular(angles, seq, frame)"


@renamed(return_singular=_SINGULAR_FLAG)
def euler_rate_matrix_inverse(angles, seq="ZXZ", frame="global"):
    """Matrix ``B^-1`` with ``angle_rates = B^-1 @ omega``, safe at gimbal lock.

    Away from lock this is the exact inverse of :func:`euler_rate_matrix`. Where
    ``|det B| <= 32 eps`` (middle angle at its singular value to within that) the first and
    third rates are not separable; then the generalized inverse that keeps the **third rate
    zero** is returned (rows ``b1, b2, 0``, where ``b1`` and ``b2``, the first two columns of
    ``B``, are perpendicular unit vectors), matching the third-angle-zero rule of
    :func:`matrix_to_euler`. It is exact for every ``omega`` that the locked sequence can
    produce, and least squares otherwise. No NaN.

    Args:
      angles: shape ``(..., 3)``, radians.
      seq: Euler sequence, as in :func:`euler_to_matrix`.
      frame: ``"global"`` or ``"body"``: the frame ``omega`` is given in.

    Returns:
      Shape ``(..., 3, 3)``. Near, but not at, lock the entries grow like ``1 / |det B|``:
      that is the true inverse. :func:`euler_rates_singular` says where ``B`` is singular.

    Example::

        angles = np.array([0.3, 0.5, -0.2])
        rot.euler_rate_matrix_inverse(angles, "ZXZ") @ rot.euler_rate_matrix(angles, "ZXZ")    # I
    """
    code = _seq_code(seq, "euler_rate_matrix_inverse")
    body = _frame_code(frame, "euler_rate_matrix_inverse")
    angles = _checked(angles, (3,), "euler_rate_matrix_inverse", "angles")
    return _rate_matrix_inverse(angles, code, body)[0]


def euler_rates_singular(angles, seq="ZXZ", frame="global"):
    """Where the Euler-rate matrix ``B`` is singular (gimbal lock: ``|det B| <= 32 eps``), as
    :func:`euler_rate_matrix_inverse` and :func:`angular_velocity_to_euler_rates` decide
    (there the third rate is zero): a boolean array, shape ``(...)``.

    Example::

        rot.euler_rates_singular(np.array([[0.3, 0.0, 0.1], [0.3, 0.5, 0.1]]), "ZXZ")
        # [True, False]: ZXZ locks where the middle angle is 0
    """
    code = _seq_code(seq, "euler_rates_singular")
    body = _frame_code(frame, "euler_rates_singular")
    angles = _checked(angles, (3,), "euler_rates_singular", "angles")
    return _rate_matrix_inverse(angles, code, body)[1]


def euler_rates_to_angular_velocity(angles, angle_rates, seq="ZXZ", frame="global"):
    """Angular velocity ``B(angles) @ angle_rates`` (see :func:`euler_rate_matrix`).

    Args:
      angles, angle_rates: shape ``(..., 3)`` each; batch shapes broadcast.
      seq: Euler sequence. frame: ``"global"`` or ``"body"``.

    Returns:
      Shape ``(..., 3)``.

    Example::

        rot.euler_rates_to_angular_velocity(np.zeros(3), np.array([0.0, 0.0, 2.0]), "xyz")
        # [0, 0, 2]: at zero angles the third rate of xyz turns about z
    """
    fn = "euler_rates_to_angular_velocity"
    code, body = _seq_code(seq, fn), _frame_code(frame, fn)
    angles = _checked(angles, (3,), fn, "angles")
    rates = _checked(angle_rates, (3,), fn, "angle_rates")
    dtype = _common_dtype(angles, rates)
    B = _rate_matrix(angles.astype(dtype), code, body)
    return jnp.einsum("...ij,...j->...i", B, rates.astype(dtype))


@renamed(return_singular=_SINGULAR_FLAG)
def angular_velocity_to_euler_rates(angles, omega, seq="ZXZ", frame="global"):
    """Euler-angle rates ``B^-1(angles) @ omega`` (see :func:`euler_rate_matrix_inverse`).

    Args:
      angles: shape ``(..., 3)``, radians. omega: shape ``(..., 3)``, in ``frame``.
      seq: Euler sequence. frame: ``"global"`` or ``"body"``.

    Returns:
      Shape ``(..., 3)``; at gimbal lock (:func:`euler_rates_singular`) the third rate is
      zero.

    Example::

        angles = np.array([0.3, 0.5, -0.2])
        rates = rot.angular_velocity_to_euler_rates(angles, np.array([0.1, 0.2, 0.3]), "ZXZ")
        rot.euler_rates_to_angular_velocity(angles, rates, "ZXZ")    # [0.1, 0.2, 0.3]
    """
    fn = "angular_velocity_to_euler_rates"
    code, body = _seq_code(seq, fn), _frame_code(frame, fn)
    angles = _checked(angles, (3,), fn, "angles")
    omega = _checked(omega, (3,), fn, "omega")
    dtype = _common_dtype(angles, omega)
    inv, _ = _rate_matrix_inverse(angles.astype(dtype), code, body)
    return jnp.einsum("...ij,...j->...i", inv, omega.astype(dtype))
