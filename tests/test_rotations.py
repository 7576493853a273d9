"""Tests of jaxmb.rotations against scipy.spatial.transform.Rotation and finite differences.

Conventions under test: p = [e0, e1, e2, e3] scalar first (scipy is scalar last), scipy's
Euler-sequence names (upper case intrinsic, lower case extrinsic), scipy's as_euler ranges and
its third-angle-zero rule at gimbal lock.
"""

import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _rotation_refs import (
    SEQS,
    angle_diff,
    fd_jacobian,
    is_proper,
    near_identity,
    near_lock_angles,
    near_pi,
    sign_free_error,
    singular_middles,
    small_rotation,
    to_scalar_first,
    uniform_rotations,
    vee,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from jaxmb import rotations as rot

# Tolerances, float64 unless named otherwise.
TOL_MATRIX = 1e-12  # matrices and Euler parameters vs scipy: both are a few eps from exact
TOL_ROUND_TRIP = 1e-10  # the required accuracy; observed errors are ~1e-15
# Angles vs scipy on uniform samples: the angles' condition number grows like 1 / sin(middle)
# (Tait-Bryan: 1 / cos) and the closest of 10,000 uniform samples to lock has it ~1e3..1e4.
TOL_ANGLES = 1e-10
TOL_FD = 1e-7  # central differences, h = 1e-6: truncation ~1e-12, rounding ~1e-10
TOL32 = 2e-5  # float32 results vs float64 ones: ~100 float32 eps

# Random samples per sequence and per special-set sampler (at least 10,000). One
# batch size throughout, so each kernel compiles once for it.
N = 10_000
BATCH = (3, 1, 2, 1)  # the nested batch shape used by the transformation tests


@pytest.fixture(autouse=True)
def _no_warnings():
    """No function of the module may warn (scipy warns at gimbal lock; we must not)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def scipy_euler(rotation, seq):
    """scipy's as_euler with its gimbal-lock warning silenced (it is expected there)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return rotation.as_euler(seq)


def quats(rotation):
    """Euler parameters, scalar first, of a scipy Rotation (scipy stores scalar last)."""
    return to_scalar_first(rotation.as_quat())


# --------------------------------------------------------------------------------------------
# Seed checks (the assignment's tasks 1 and 2)
# --------------------------------------------------------------------------------------------


def test_seed_zxz_45_45_45():
    A = np.asarray(rot.euler_to_matrix(np.radians([45.0, 45.0, 45.0]), seq="ZXZ"))
    expected = np.array(
        [[0.1464, -0.8536, 0.5], [0.8536, -0.1464, -0.5], [0.5, 0.5, 0.7071]]
    )  # the seed's 4-digit values
    np.testing.assert_allclose(A, expected, atol=5e-5)
    exact = Rotation.from_euler("ZXZ", [45.0, 45.0, 45.0], degrees=True).as_matrix()
    np.testing.assert_allclose(A, exact, atol=TOL_MATRIX)


def test_seed_pi_over_6_about_y():
    A = Rotation.from_rotvec([0.0, np.pi / 6, 0.0]).as_matrix()
    np.testing.assert_allclose(
        np.asarray(rot.matrix_to_euler(A, seq="ZXZ")),
        [np.pi / 2, np.pi / 6, -np.pi / 2],
        atol=TOL_MATRIX,
    )
    expected_p = [np.cos(np.pi / 12), 0.0, np.sin(np.pi / 12), 0.0]  # 0.96593, 0, 0.25882, 0
    np.testing.assert_allclose(
        np.asarray(rot.matrix_to_euler_parameters(A)), expected_p, atol=1e-15
    )
    p = rot.axis_angle_to_euler_parameters(np.array([0.0, 1.0, 0.0]), np.pi / 6)
    np.testing.assert_allclose(np.asarray(p), expected_p, atol=1e-15)
    np.testing.assert_allclose(np.asarray(rot.euler_parameters_to_matrix(p)), A, atol=TOL_MATRIX)
    angles = rot.euler_parameters_to_euler(p, "ZXZ")
    np.testing.assert_allclose(np.asarray(angles), [np.pi / 2, np.pi / 6, -np.pi / 2], atol=1e-14)


# --------------------------------------------------------------------------------------------
# Against scipy: every sequence, uniform samples and the special sets
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seq", SEQS)
def test_euler_to_matrix_and_parameters_vs_scipy(seq, rng):
    angles = rng.uniform(-2 * np.pi, 2 * np.pi, (N, 3))  # beyond the canonical ranges too
    ref = Rotation.from_euler(seq, angles)
    A = np.asarray(rot.euler_to_matrix(angles, seq))
    np.testing.assert_allclose(A, ref.as_matrix(), rtol=0, atol=TOL_MATRIX)
    p = np.asarray(rot.euler_to_euler_parameters(angles, seq))
    assert sign_free_error(p, quats(ref)).max() <= TOL_MATRIX
    assert np.all(p[:, 0] >= 0)
    np.testing.assert_allclose(p, np.asarray(rot.matrix_to_euler_parameters(A)), atol=TOL_MATRIX)


@pytest.mark.parametrize("seq", SEQS)
def test_matrix_to_euler_vs_scipy(seq, rng):
    ref = uniform_rotations(rng, N)
    A = ref.as_matrix()
    angles, lock = rot.matrix_to_euler(A, seq), rot.matrix_gimbal_lock(A, seq)
    angles = np.asarray(angles)
    assert not np.any(np.asarray(lock))
    assert np.abs(angle_diff(angles, scipy_euler(ref, seq))).max() <= TOL_ANGLES
    check_ranges(angles, seq)
    np.testing.assert_allclose(np.asarray(rot.euler_to_matrix(angles, seq)), A, atol=TOL_MATRIX)
    # The Euler-parameter route gives the same angles, from p or from -p.
    p = quats(ref)
    for sign in (1.0, -1.0):
        from_p = np.asarray(rot.euler_parameters_to_euler(sign * p, seq))
        assert np.abs(angle_diff(from_p, angles)).max() <= TOL_ANGLES


def check_ranges(angles, seq):
    """scipy's as_euler ranges (inclusive ends)."""
    assert np.all(np.abs(angles[..., [0, 2]]) <= np.pi)
    if is_proper(seq):
        assert np.all((angles[..., 1] >= 0) & (angles[..., 1] <= np.pi))
    else:
        assert np.all(np.abs(angles[..., 1]) <= np.pi / 2)


@pytest.mark.parametrize("seq", SEQS)
def test_gimbal_lock_neighbourhood(seq, rng):
    """Middle angle on the singular set and up to 1e-4 from it: the angles rebuild the matrix,
    no NaN, lock flagged only on the set, scipy's rule (third angle 0) on it."""
    angles_in, offsets = near_lock_angles(rng, N, seq)
    ref = Rotation.from_euler(seq, angles_in)
    A = ref.as_matrix()
    angles, lock = np.asarray(rot.matrix_to_euler(A, seq)), np.asarray(
        rot.matrix_gimbal_lock(A, seq))
    # the Euler-parameter route flags the same rotations
    np.testing.assert_array_equal(
        np.asarray(rot.euler_parameters_gimbal_lock(rot.matrix_to_euler_parameters(A), seq)),
        lock)
    assert np.all(np.isfinite(angles))
    check_ranges(angles, seq)
    np.testing.assert_allclose(np.asarray(rot.euler_to_matrix(angles, seq)), A, atol=TOL_MATRIX)
    on_set = offsets == 0
    assert np.all(lock[on_set]) and not np.any(lock[np.abs(offsets) >= 1e-12])
    assert np.all(angles[lock, 2] == 0.0)
    # On the set scipy also calls it locked (it uses |offset| <= 1e-7) and the angles agree.
    s = scipy_euler(ref, seq)
    assert np.abs(angle_diff(angles[on_set], s[on_set])).max() <= TOL_ROUND_TRIP
    # Away from scipy's lock band the angles are well defined; their condition number there
    # is ~1 / |offset|, hence the looser tolerance.
    far = np.abs(offsets) >= 1e-6
    assert np.abs(angle_diff(angles[far], s[far])).max() <= 1e-8
    # Same through Euler parameters.
    from_p = np.asarray(rot.euler_parameters_to_euler(quats(ref), seq))
    np.testing.assert_allclose(np.asarray(rot.euler_to_matrix(from_p, seq)), A, atol=TOL_MATRIX)


@pytest.mark.parametrize("sampler", [uniform_rotations, near_identity, near_pi])
def test_euler_parameters_vs_scipy(sampler, rng):
    ref = sampler(rng, N)
    A = ref.as_matrix()
    p_ref = quats(ref)
    p = np.asarray(rot.matrix_to_euler_parameters(A))
    assert sign_free_error(p, p_ref).max() <= TOL_MATRIX
    assert np.all(p[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(p, axis=-1), 1.0, atol=TOL_MATRIX)
    np.testing.assert_allclose(
        np.asarray(rot.euler_parameters_to_matrix(p_ref)), A, atol=TOL_MATRIX
    )
    np.testing.assert_allclose(np.asarray(rot.euler_parameters_to_matrix(p)), A, atol=TOL_MATRIX)
    # Axis-angle against scipy's rotation vector (angle in [0, pi]).
    axis, angle = (np.asarray(x) for x in rot.euler_parameters_to_axis_angle(p_ref))
    assert np.all((angle >= 0) & (angle <= np.pi))
    np.testing.assert_allclose(np.linalg.norm(axis, axis=-1), 1.0, atol=TOL_MATRIX)
    back = Rotation.from_rotvec(axis * angle[:, None]).as_matrix()
    np.testing.assert_allclose(back, A, atol=TOL_MATRIX)
    p_aa = np.asarray(rot.axis_angle_to_euler_parameters(axis, angle))
    assert sign_free_error(p_aa, p_ref).max() <= TOL_MATRIX


@pytest.mark.parametrize("sampler", [near_identity, near_pi])
@pytest.mark.parametrize("seq", SEQS)
def test_matrix_to_euler_near_identity_and_pi(sampler, seq, rng):
    """Rebuilds the matrix everywhere; equals scipy's angles wherever they are well defined
    (the identity is a gimbal lock of every proper-Euler sequence, and some rotations by pi
    are locks too)."""
    ref = sampler(rng, N)
    A = ref.as_matrix()
    angles = np.asarray(rot.matrix_to_euler(A, seq))
    assert np.all(np.isfinite(angles))
    check_ranges(angles, seq)
    np.testing.assert_allclose(np.asarray(rot.euler_to_matrix(angles, seq)), A, atol=TOL_MATRIX)
    s = scipy_euler(ref, seq)
    middle = s[:, 1] if is_proper(seq) else s[:, 1] + np.pi / 2  # lock at 0 and pi
    conditioned = np.abs(np.sin(middle)) > 1e-3
    err = np.abs(angle_diff(angles[conditioned], s[conditioned]))
    assert err.max(initial=0.0) <= 1e-12 / 1e-3  # rounding times the condition number


def test_canonical_sign_at_pi():
    """At e0 == 0 the first nonzero component is made positive, as scipy's canonical form."""
    for axis in ([1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0], [-1.0, 2.0, 2.0]):
        ref = Rotation.from_rotvec(np.pi * np.asarray(axis) / np.linalg.norm(axis))
        p = np.asarray(rot.matrix_to_euler_parameters(ref.as_matrix()))
        np.testing.assert_allclose(p, to_scalar_first(ref.as_quat(canonical=True)), atol=1e-15)


def test_scipy_quaternion_conversions(rng):
    ref = uniform_rotations(rng, N)
    q_xyzw = ref.as_quat()
    p = rot.from_scipy_quat(q_xyzw)
    np.testing.assert_array_equal(np.asarray(p), to_scalar_first(q_xyzw))
    np.testing.assert_array_equal(np.asarray(rot.to_scipy_quat(p)), q_xyzw)
    A = Rotation.from_quat(np.asarray(rot.to_scipy_quat(p))).as_matrix()
    np.testing.assert_allclose(np.asarray(rot.euler_parameters_to_matrix(p)), A, atol=TOL_MATRIX)


def test_compose_and_conjugate_vs_scipy(rng):
    r1, r2 = uniform_rotations(rng, N), uniform_rotations(rng, N)
    p = rot.compose_euler_parameters(quats(r1), quats(r2))
    assert sign_free_error(p, quats(r1 * r2)).max() <= TOL_MATRIX
    np.testing.assert_allclose(
        np.asarray(rot.euler_parameters_to_matrix(p)), (r1 * r2).as_matrix(), atol=TOL_MATRIX
    )
    inv = np.asarray(rot.conjugate_euler_parameters(quats(r1)))
    assert sign_free_error(inv, quats(r1.inv())).max() <= TOL_MATRIX
    ident = np.asarray(rot.compose_euler_parameters(quats(r1), inv))
    np.testing.assert_allclose(ident, np.tile([1.0, 0, 0, 0], (N, 1)), atol=TOL_MATRIX)


def test_skew(rng):
    v, w = rng.normal(size=(2, N, 3))
    S = np.asarray(rot.skew(v))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", S, w), np.cross(v, w), atol=1e-13)
    np.testing.assert_array_equal(S, -np.swapaxes(S, -1, -2))


def test_normalize():
    p = np.random.default_rng(3).normal(size=(50, 4))
    out = np.asarray(rot.normalize(p))
    np.testing.assert_allclose(out, p / np.linalg.norm(p, axis=-1, keepdims=True), atol=1e-15)
    # Tiny but normal numbers (XLA flushes subnormals to zero, which then counts as zero).
    tiny = np.array([[3e-300, 4e-300, 0, 0], [0, 3e-308, 0, 0], [0, 0, -1e-307, 1e-307]])
    np.testing.assert_allclose(
        np.asarray(rot.normalize(tiny)),
        [[0.6, 0.8, 0, 0], [0, 1, 0, 0], [0, 0, -(0.5**0.5), 0.5**0.5]],
        atol=1e-15,
    )
    np.testing.assert_array_equal(np.asarray(rot.normalize(np.zeros(4))), [1.0, 0, 0, 0])
    np.testing.assert_array_equal(np.asarray(rot.normalize(np.zeros(3))), [1.0, 0, 0])
    xs = jnp.asarray(np.stack([np.zeros(4), tiny[0], tiny[2], p[0]]))
    for jac in (jax.jacfwd, jax.jacrev):
        J = jax.jit(jax.vmap(jac(rot.normalize)))(xs)
        assert np.all(np.isfinite(np.asarray(J)))


def test_axis_angle_details():
    # A non-unit axis is normalised; a zero axis is the x axis; angle 0 is the identity.
    p = rot.axis_angle_to_euler_parameters(np.array([0.0, 0.0, 5.0]), np.pi / 2)
    np.testing.assert_allclose(np.asarray(p), [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    p0 = rot.axis_angle_to_euler_parameters(np.zeros(3), 0.0)
    np.testing.assert_array_equal(np.asarray(p0), [1.0, 0, 0, 0])
    axis, angle = rot.euler_parameters_to_axis_angle(np.array([1.0, 0, 0, 0]))
    np.testing.assert_array_equal(np.asarray(axis), [1.0, 0, 0])
    assert float(angle) == 0.0
    # Angles beyond pi keep the natural sign (e0 < 0) and come back as 2 pi - angle, -axis.
    p = rot.axis_angle_to_euler_parameters(np.array([0.0, 1.0, 0.0]), 1.5 * np.pi)
    assert float(p[0]) < 0
    axis, angle = rot.euler_parameters_to_axis_angle(p)
    np.testing.assert_allclose(np.asarray(axis), [0, -1.0, 0], atol=1e-15)
    np.testing.assert_allclose(float(angle), 0.5 * np.pi, atol=1e-15)
    # Broadcasting of a batch of angles against one axis.
    p = rot.axis_angle_to_euler_parameters(np.array([1.0, 0, 0]), np.linspace(0, 1, 5))
    assert p.shape == (5, 4)


# --------------------------------------------------------------------------------------------
# E and G matrices, angular velocity
# --------------------------------------------------------------------------------------------


def test_e_g_identities(rng):
    p = jnp.asarray(quats(uniform_rotations(rng, N)))
    E, G = np.asarray(rot.e_matrix(p)), np.asarray(rot.g_matrix(p))
    A = np.asarray(rot.euler_parameters_to_matrix(p))
    eye3 = np.broadcast_to(np.eye(3), A.shape)
    np.testing.assert_allclose(E @ np.swapaxes(G, -1, -2), A, atol=1e-14)  # A = E G^T
    np.testing.assert_allclose(E @ np.swapaxes(E, -1, -2), eye3, atol=1e-14)
    np.testing.assert_allclose(G @ np.swapaxes(G, -1, -2), eye3, atol=1e-14)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", E, p), 0.0, atol=1e-15)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", G, p), 0.0, atol=1e-15)
    np.testing.assert_allclose(A @ G, E, atol=1e-14)  # E = A G: the two frames' versions


@pytest.mark.parametrize("sampler", [uniform_rotations, near_identity, near_pi])
def test_angular_velocity_vs_finite_difference(sampler, rng):
    """omega~ = A_dot A^T (global) and A^T A_dot (body), A_dot by central differences of
    scipy's matrices along p(t) = (p + t u) / |p + t u| with u tangent (so p_dot = u)."""
    n, h = N, 1e-6
    p = quats(sampler(rng, n))
    u = rng.normal(size=(n, 4))
    u -= np.sum(u * p, axis=-1, keepdims=True) * p
    A = Rotation.from_quat(p[:, [1, 2, 3, 0]]).as_matrix()
    Ap = Rotation.from_quat((p + h * u)[:, [1, 2, 3, 0]]).as_matrix()
    Am = Rotation.from_quat((p - h * u)[:, [1, 2, 3, 0]]).as_matrix()
    A_dot = (Ap - Am) / (2 * h)
    w_global = vee(A_dot @ np.swapaxes(A, -1, -2))
    w_body = vee(np.swapaxes(A, -1, -2) @ A_dot)
    np.testing.assert_allclose(np.asarray(rot.angular_velocity(p, u)), w_global, atol=TOL_FD)
    np.testing.assert_allclose(
        np.asarray(rot.angular_velocity(p, u, frame="body")), w_body, atol=TOL_FD
    )
    # The rates back from omega are the same tangent u.
    for frame, w in (("global", w_global), ("body", w_body)):
        p_dot = np.asarray(rot.euler_parameter_rates(p, w, frame=frame))
        np.testing.assert_allclose(p_dot, u, atol=TOL_FD)
        np.testing.assert_allclose(np.sum(p_dot * p, axis=-1), 0.0, atol=1e-14)
        back = np.asarray(rot.angular_velocity(p, p_dot, frame=frame))
        np.testing.assert_allclose(back, w, atol=1e-13)


@pytest.mark.parametrize("seq", SEQS)
def test_euler_rate_matrix_vs_finite_difference(seq, rng):
    """omega = B(angles) angle_rates against central differences of scipy's matrices, on
    uniform angles and on gimbal-lock angles (B is smooth there too)."""
    n, h = N, 1e-6
    angles = rng.uniform(-np.pi, np.pi, (n, 3))
    angles[: n // 4] = near_lock_angles(rng, n // 4, seq)[0]
    rates = rng.normal(size=(n, 3))
    A = Rotation.from_euler(seq, angles).as_matrix()
    A_dot = (
        Rotation.from_euler(seq, angles + h * rates).as_matrix()
        - Rotation.from_euler(seq, angles - h * rates).as_matrix()
    ) / (2 * h)
    At = np.swapaxes(A, -1, -2)
    for frame, w_ref in (("global", vee(A_dot @ At)), ("body", vee(At @ A_dot))):
        w = np.asarray(rot.euler_rates_to_angular_velocity(angles, rates, seq, frame))
        np.testing.assert_allclose(w, w_ref, atol=TOL_FD)
        B = np.asarray(rot.euler_rate_matrix(angles, seq, frame))
        np.testing.assert_allclose(np.einsum("nij,nj->ni", B, rates), w, atol=1e-14)
        # det B is +-sin (proper) or +-cos (Tait-Bryan) of the middle angle.
        trig = np.sin if is_proper(seq) else np.cos
        np.testing.assert_allclose(np.abs(np.linalg.det(B)), np.abs(trig(angles[:, 1])), atol=1e-14)


@pytest.mark.parametrize("seq", SEQS)
def test_euler_rate_inverse(seq, rng):
    """Exact inverse away from lock; at lock a flag, finite values, the third rate zero, and
    rates that reproduce every omega the locked sequence can produce."""
    n = N
    angles = rng.uniform(-np.pi, np.pi, (n, 3))
    locked_in = np.arange(n) < n // 4
    angles[locked_in, 1] = np.asarray(singular_middles(seq))[rng.integers(0, 2, n // 4)]
    for frame in ("global", "body"):
        B = np.asarray(rot.euler_rate_matrix(angles, seq, frame))
        inv = np.asarray(rot.euler_rate_matrix_inverse(angles, seq, frame))
        singular = np.asarray(rot.euler_rates_singular(angles, seq, frame))
        assert np.all(np.isfinite(inv))
        np.testing.assert_array_equal(singular, locked_in)
        eye = np.broadcast_to(np.eye(3), (n, 3, 3))
        np.testing.assert_allclose(inv[~singular] @ B[~singular], eye[~singular], atol=1e-9)
        # At lock: B B^+ omega = omega for omega = B r, and the third rate is zero.
        w = np.einsum("nij,nj->ni", B, rng.normal(size=(n, 3)))
        r = np.asarray(rot.angular_velocity_to_euler_rates(angles, w, seq, frame))
        np.testing.assert_allclose(np.einsum("nij,nj->ni", B, r), w, atol=1e-9)
        assert np.all(r[singular, 2] == 0.0)


# --------------------------------------------------------------------------------------------
# Hypothesis round trips
# --------------------------------------------------------------------------------------------

_angle = st.one_of(
    st.floats(-np.pi, np.pi, allow_nan=False),
    st.sampled_from([0.0, np.pi, -np.pi, np.pi / 2, -np.pi / 2]),
)


@settings(max_examples=150, deadline=None)
@given(seq=st.sampled_from(SEQS), a=_angle, b=_angle, c=_angle, locked=st.booleans())
def test_round_trip_angles(seq, a, b, c, locked):
    if locked:  # put the middle angle exactly on a singular value
        b = singular_middles(seq)[int(abs(b) > 1.0)]
    angles = np.array([a, b, c])
    A = np.asarray(rot.euler_to_matrix(angles, seq))
    back = np.asarray(rot.matrix_to_euler(A, seq))
    check_ranges(back, seq)
    np.testing.assert_allclose(np.asarray(rot.euler_to_matrix(back, seq)), A, atol=TOL_ROUND_TRIP)
    p = np.asarray(rot.euler_to_euler_parameters(angles, seq))
    back_p = np.asarray(rot.euler_parameters_to_euler(p, seq))
    assert np.abs(angle_diff(back_p, back)).max() <= TOL_ROUND_TRIP
    p2 = np.asarray(rot.euler_to_euler_parameters(back_p, seq))
    assert sign_free_error(p2, p) <= TOL_ROUND_TRIP


_component = st.floats(-1.0, 1.0, allow_nan=False)


# Masks that zero some components exactly: identity, rotations by pi (e0 = 0), axis-aligned.
_masks = st.sampled_from(
    [(1, 1, 1, 1), (1, 0, 0, 0), (0, 1, 1, 1), (0, 1, 0, 0), (0, 0, 1, 1), (1, 0, 1, 0)]
)


@settings(max_examples=150, deadline=None)
@given(q=st.tuples(_component, _component, _component, _component), mask=_masks)
def test_round_trip_euler_parameters(q, mask):
    q = np.array(q) * np.array(mask)
    if np.linalg.norm(q) < 1e-3:
        q = np.array(mask, dtype=float)
    p = np.asarray(rot.normalize(q))
    A = np.asarray(rot.euler_parameters_to_matrix(p))
    p2 = np.asarray(rot.matrix_to_euler_parameters(A))
    assert sign_free_error(p2, p) <= TOL_ROUND_TRIP
    assert p2[0] >= 0
    axis, angle = rot.euler_parameters_to_axis_angle(p)
    p3 = np.asarray(rot.axis_angle_to_euler_parameters(axis, angle))
    assert sign_free_error(p3, p) <= TOL_ROUND_TRIP


# --------------------------------------------------------------------------------------------
# Gradients: finite at identity, gimbal lock and pi; equal to finite differences where smooth
# --------------------------------------------------------------------------------------------


def special_angles(seq):
    """Angles at the identity, at both gimbal locks, and of two rotations by pi."""
    pis = Rotation.from_rotvec(np.pi * np.array([[1.0, 0, 0], [1 / 3, 2 / 3, 2 / 3]]))
    lock = [[0.3, m, -0.7] for m in singular_middles(seq)]
    return np.concatenate([np.zeros((1, 3)), lock, scipy_euler(pis, seq)])


def special_matrices():
    """Identity, rotations by pi (coordinate axis and general), a generic rotation."""
    rv = np.array(
        [[0, 0, 0], [np.pi, 0, 0], [0, 0, np.pi], [np.pi / 3, 2 * np.pi / 3, 2 * np.pi / 3]]
    )
    return Rotation.from_rotvec(np.concatenate([rv, [[0.3, -0.5, 0.9]]])).as_matrix()


def assert_jacobians_finite(f, xs, modes=(jax.jacfwd, jax.jacrev), jit=False):
    """Jacobians of f at each point of the batch xs are finite, in each AD mode.

    Eager by default: the library's kernels are jitted with the sequence as data, so eager
    calls reuse one compilation across all 24 sequences; ``jit=True`` suits one-off f's."""
    for jac in modes:
        g = jax.vmap(jac(f))
        J = (jax.jit(g) if jit else g)(jnp.asarray(xs))
        for leaf in jax.tree_util.tree_leaves(J):
            assert np.all(np.isfinite(np.asarray(leaf))), f"{jac.__name__} not finite"


@pytest.mark.parametrize("seq", SEQS)
def test_gradients_finite_at_special_points(seq):
    angles = special_angles(seq)
    A = np.asarray(rot.euler_to_matrix(angles, seq))
    p = np.asarray(rot.euler_to_euler_parameters(angles, seq))
    assert_jacobians_finite(lambda A: rot.matrix_to_euler(A, seq), A)
    # Reverse mode is where a NaN from an unselected jnp.where branch would show.
    reverse = (jax.jacrev,)
    assert_jacobians_finite(lambda p: rot.euler_parameters_to_euler(p, seq), p, reverse)
    for frame in ("global", "body"):
        inverse = lambda a, frame=frame: rot.euler_rate_matrix_inverse(a, seq, frame)  # noqa: E731
        assert_jacobians_finite(inverse, angles, reverse)
    # euler_to_matrix is smooth everywhere: its Jacobian equals finite differences even here.
    f = lambda a: rot.euler_to_matrix(a, seq)  # noqa: E731
    J = np.asarray(jax.vmap(jax.jacfwd(f))(jnp.asarray(angles))).reshape(len(angles), 9, 3)
    np.testing.assert_allclose(J, fd_jacobian(f, angles), atol=TOL_FD)


def test_gradients_finite_at_special_matrices():
    A = special_matrices()
    p = np.asarray(rot.matrix_to_euler_parameters(A))
    assert_jacobians_finite(
        lambda A: rot.euler_parameters_to_axis_angle(rot.matrix_to_euler_parameters(A)), A, jit=True
    )
    assert_jacobians_finite(rot.normalize, np.concatenate([p, np.zeros((1, 4))]), jit=True)
    assert_jacobians_finite(
        lambda x: rot.axis_angle_to_euler_parameters(x[:3], x[3]),
        np.array([[0.0, 0, 0, 0], [0, 0, 0, 1.0], [1, 2, 3, np.pi]]),
        jit=True,
    )


def smooth_fd_cases():
    """(name, f, points) where f is smooth at every point, special ones included."""
    A = special_matrices()
    p_special = np.asarray(rot.matrix_to_euler_parameters(A))
    p_near_pi = quats(Rotation.from_rotvec([[np.pi - 0.1, 0, 0], [0.3, 1.2, -(np.pi - 0.5)]]))
    u = np.array([0.2, -0.4, 0.1, 0.7])

    def axis_angle(p):
        axis, angle = rot.euler_parameters_to_axis_angle(p)
        return jnp.concatenate([axis, angle[..., None]], axis=-1)

    def matrix_to_p(x):  # all nine entries of A, not only rotations
        return rot.matrix_to_euler_parameters(x.reshape(x.shape[:-1] + (3, 3)))

    A_smooth = np.concatenate(
        [np.eye(3)[None], Rotation.from_rotvec([[0, np.pi - 0.1, 0], [1.0, 2, -2.5]]).as_matrix()]
    )
    return [
        ("euler_parameters_to_matrix", rot.euler_parameters_to_matrix, p_special),
        ("e_matrix", rot.e_matrix, p_special),
        ("g_matrix", rot.g_matrix, p_special),
        ("angular_velocity", lambda p: rot.angular_velocity(p, u), p_special),
        ("angular_velocity body", lambda p: rot.angular_velocity(p, u, "body"), p_special),
        ("euler_parameter_rates", lambda p: rot.euler_parameter_rates(p, u[:3]), p_special),
        ("compose", lambda p: rot.compose_euler_parameters(p, p[..., ::-1]), p_special),
        (
            "axis_angle_to_euler_parameters",
            lambda x: rot.axis_angle_to_euler_parameters(x[..., :3], x[..., 3]),
            np.array([[1.0, 2, 3, 0.0], [0, 0, 1, np.pi], [1, -1, 0.5, 2.0]]),
        ),
        ("normalize", rot.normalize, p_special * 0.7),
        # Smooth near (not at) pi and away from the identity.
        ("euler_parameters_to_axis_angle", axis_angle, p_near_pi),
        # Smooth at the identity and near (not at) pi: Shepperd's branch does not change.
        ("matrix_to_euler_parameters", matrix_to_p, A_smooth.reshape(-1, 9)),
        ("skew", rot.skew, np.array([[0.0, 0, 0], [1, 2, 3]])),
    ]


@pytest.mark.parametrize("case", smooth_fd_cases(), ids=lambda c: c[0])
def test_gradients_match_finite_differences(case):
    _, f, xs = case
    J = np.asarray(jax.jit(jax.vmap(jax.jacfwd(f)))(jnp.asarray(xs)))
    J = J.reshape(len(xs), -1, xs.shape[-1])
    np.testing.assert_allclose(J, fd_jacobian(jax.jit(f), xs), atol=TOL_FD)


@pytest.mark.parametrize("seq", SEQS)
def test_matrix_to_euler_gradient_matches_fd_where_smooth(seq):
    """Along rotations A0 exp(skew(delta)) at delta = 0, for A0 a rotation by pi about a
    general axis, a generic rotation, and the identity (smooth for Tait-Bryan sequences) or,
    for proper-Euler ones, a rotation near pi."""
    rotvecs = [np.pi * np.array([1, 2, 3]) / 14**0.5, [0.3, -0.5, 0.9]]
    rotvecs.append([0.0, 0, 0] if not is_proper(seq) else [2.0, -1.0, 2.0])
    A0 = jnp.asarray(Rotation.from_rotvec(rotvecs).as_matrix())
    zeros = np.zeros((len(A0), 3))

    def along(delta, A):
        return rot.matrix_to_euler(A @ small_rotation(delta), seq)

    J = np.asarray(jax.vmap(jax.jacfwd(along))(jnp.asarray(zeros), A0))
    np.testing.assert_allclose(J, fd_jacobian(lambda d: along(d, A0[:, None]), zeros), atol=TOL_FD)
    # Same for the Euler-parameter route, in all four components of p (p need not be unit).
    p0 = np.asarray(rot.matrix_to_euler_parameters(A0))
    f = lambda p: rot.euler_parameters_to_euler(p, seq)  # noqa: E731
    Jp = np.asarray(jax.vmap(jax.jacfwd(f))(jnp.asarray(p0)))
    np.testing.assert_allclose(Jp, fd_jacobian(f, p0), atol=TOL_FD)


# --------------------------------------------------------------------------------------------
# Transformations, dtypes, batch shapes
# --------------------------------------------------------------------------------------------


def _inputs(kinds, batch, dtype, rng):
    out = []
    for kind in kinds:
        n = int(np.prod(batch))
        if kind == "angles" or kind == "vec3":
            x = rng.uniform(-np.pi, np.pi, (n, 3))
        elif kind == "matrix":  # an empty batch is for shapes only (older scipy makes none)
            x = uniform_rotations(rng, n).as_matrix() if n else np.zeros((0, 3, 3))
        elif kind == "quat":
            x = quats(uniform_rotations(rng, n)) if n else np.zeros((0, 4))
        elif kind == "vec4":
            x = rng.normal(size=(n, 4))
        elif kind == "scalar":
            x = rng.uniform(0, np.pi, n)
        x = x.reshape(tuple(batch) + x.shape[1:]).astype(dtype)
        out.append(x)
    return out


# name -> (function, input kinds, trailing output shapes)
PUBLIC = {
    "skew": (rot.skew, ["vec3"], [(3, 3)]),
    "euler_to_matrix": (lambda a: rot.euler_to_matrix(a, "zyx"), ["angles"], [(3, 3)]),
    "matrix_to_euler": (lambda A: rot.matrix_to_euler(A, "XYX"), ["matrix"], [(3,)]),
    "matrix_gimbal_lock": (lambda A: rot.matrix_gimbal_lock(A, "XYX"), ["matrix"], [()]),
    "euler_parameters_gimbal_lock": (
        lambda p: rot.euler_parameters_gimbal_lock(p, "zyz"), ["quat"], [()]),
    "axis_angle_to_euler_parameters": (
        rot.axis_angle_to_euler_parameters,
        ["vec3", "scalar"],
        [(4,)],
    ),
    "euler_parameters_to_axis_angle": (rot.euler_parameters_to_axis_angle, ["quat"], [(3,), ()]),
    "euler_parameters_to_matrix": (rot.euler_parameters_to_matrix, ["quat"], [(3, 3)]),
    "matrix_to_euler_parameters": (rot.matrix_to_euler_parameters, ["matrix"], [(4,)]),
    "euler_to_euler_parameters": (
        lambda a: rot.euler_to_euler_parameters(a, "YXZ"),
        ["angles"],
        [(4,)],
    ),
    "euler_parameters_to_euler": (
        lambda p: rot.euler_parameters_to_euler(p, "xzx"),
        ["quat"],
        [(3,)],
    ),
    "angular_velocity": (
        lambda p, pd: rot.angular_velocity(p, pd, frame="body"),
        ["quat", "vec4"],
        [(3,)],
    ),
    "euler_parameter_rates": (rot.euler_parameter_rates, ["quat", "vec3"], [(4,)]),
    "normalize": (rot.normalize, ["vec4"], [(4,)]),
    "compose_euler_parameters": (rot.compose_euler_parameters, ["quat", "quat"], [(4,)]),
    "conjugate_euler_parameters": (rot.conjugate_euler_parameters, ["quat"], [(4,)]),
    "to_scipy_quat": (rot.to_scipy_quat, ["quat"], [(4,)]),
    "from_scipy_quat": (rot.from_scipy_quat, ["quat"], [(4,)]),
    "e_matrix": (rot.e_matrix, ["quat"], [(3, 4)]),
    "g_matrix": (rot.g_matrix, ["quat"], [(3, 4)]),
    "euler_rate_matrix": (lambda a: rot.euler_rate_matrix(a, "ZYZ", "body"), ["angles"], [(3, 3)]),
    "euler_rate_matrix_inverse": (
        lambda a: rot.euler_rate_matrix_inverse(a, "xyz"), ["angles"], [(3, 3)]),
    "euler_rates_singular": (lambda a: rot.euler_rates_singular(a, "xyz"), ["angles"], [()]),
    "euler_rates_to_angular_velocity": (
        lambda a, r: rot.euler_rates_to_angular_velocity(a, r, "ZXZ"),
        ["angles", "vec3"],
        [(3,)],
    ),
    "angular_velocity_to_euler_rates": (
        lambda a, w: rot.angular_velocity_to_euler_rates(a, w, "ZXY", "body"),
        ["angles", "vec3"],
        [(3,)],
    ),
}


def test_every_public_function_is_covered():
    covered = set(PUBLIC)
    assert covered == set(rot.__all__)


def test_flags_that_changed_the_arity_are_gone_with_a_pointer():
    A = np.eye(3)
    with pytest.raises(TypeError, match="matrix_gimbal_lock"):
        rot.matrix_to_euler(A, "ZXZ", return_gimbal_lock=True)
    with pytest.raises(TypeError, match="euler_parameters_gimbal_lock"):
        rot.euler_parameters_to_euler(np.array([1.0, 0, 0, 0]), "ZXZ", return_gimbal_lock=True)
    for fn, args in ((rot.euler_rate_matrix_inverse, (np.zeros(3),)),
                     (rot.angular_velocity_to_euler_rates, (np.zeros(3), np.ones(3)))):
        with pytest.raises(TypeError, match="euler_rates_singular"):
            fn(*args, "ZXZ", return_singular=True)
    assert bool(rot.matrix_gimbal_lock(A, "ZXZ")) and bool(rot.euler_rates_singular(
        np.zeros(3), "ZXZ"))


def _leaves(out):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(out)]


@pytest.mark.parametrize("name", list(PUBLIC))
def test_batch_shapes(name, rng):
    f, kinds, out_shapes = PUBLIC[name]
    # Shapes alone (traced, not compiled) for more batch shapes.
    for batch in [(1,), (3, 1, 2), (0,)]:
        args = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in _inputs(kinds, batch, float, rng)]
        shapes = [o.shape for o in jax.tree_util.tree_leaves(jax.eval_shape(f, *args))]
        assert shapes == [batch + s for s in out_shapes]
    # Values: each entry of a nested batch equals the unbatched result.
    xs = _inputs(kinds, BATCH, np.float64, rng)
    outs = _leaves(f(*xs))
    assert [o.shape for o in outs] == [BATCH + s for s in out_shapes]
    flat = [x.reshape((-1,) + x.shape[len(BATCH) :]) for x in xs]
    for k in range(flat[0].shape[0]):
        single = _leaves(f(*[x[k] for x in flat]))
        assert [o.shape for o in single] == list(out_shapes)
        for o, one in zip(outs, single, strict=True):
            np.testing.assert_allclose(o.reshape((-1,) + one.shape)[k], one, rtol=0, atol=1e-15)


def test_batch_axes_broadcast_between_arguments(rng):
    p = quats(uniform_rotations(rng, 3)).reshape(3, 1, 4)
    w = rng.normal(size=(2, 3))
    out = np.asarray(rot.euler_parameter_rates(p, w))
    assert out.shape == (3, 2, 4)
    np.testing.assert_allclose(out[2, 1], np.asarray(rot.euler_parameter_rates(p[2, 0], w[1])))
    q = rot.compose_euler_parameters(p, quats(uniform_rotations(rng, 2)))
    assert q.shape == (3, 2, 4)


@pytest.mark.parametrize("name", list(PUBLIC))
def test_jit_vmap_grad(name, rng):
    """jit of (vmap over the leading batch axis, grad of a scalar of the outputs)."""
    f, kinds, _ = PUBLIC[name]
    xs = _inputs(kinds, BATCH, np.float64, rng)
    eager = _leaves(f(*xs))

    def scalar(*x):
        leaves = jax.tree_util.tree_leaves(f(*x))
        # a flag alone (a boolean output) has zero derivatives, which must still be finite
        return sum((jnp.sum(jnp.sin(leaf)) for leaf in leaves if leaf.dtype != bool),
                   0.0 * jnp.sum(x[0]))

    argnums = tuple(range(len(xs)))
    mapped, grads = jax.jit(lambda *x: (jax.vmap(f)(*x), jax.grad(scalar, argnums)(*x)))(*xs)
    for a, b in zip(_leaves(mapped), eager, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13)
    for g, x in zip(grads, xs, strict=True):
        assert g.shape == x.shape and np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("name", list(PUBLIC))
def test_float32_preserved(name, rng):
    f, kinds, _ = PUBLIC[name]
    xs = _inputs(kinds, BATCH, np.float64, rng)
    out64 = _leaves(f(*xs))
    out32 = _leaves(f(*[x.astype(np.float32) for x in xs]))
    for a, b in zip(out32, out64, strict=True):
        if b.dtype == bool:
            assert a.dtype == bool
            continue
        assert a.dtype == np.float32, a.dtype
        if name.startswith("euler_rate_matrix_inverse") or "to_euler_rates" in name:
            b = np.where(np.abs(b) < 1e3, b, 0.0)  # near-singular entries amplify float32 noise
            a = np.where(np.abs(b) < 1e3, a, 0.0)
        err = np.abs(angle_diff(a, b)) if "euler" in name and a.shape[-1] == 3 else np.abs(a - b)
        assert err.max() <= TOL32 * max(1.0, np.abs(b).max()), err.max()


def test_float32_special_sets():
    """Gimbal lock, identity and pi in float32: finite, flagged, and rebuilding the matrix."""
    for seq in ("ZXZ", "xyz"):
        angles = special_angles(seq).astype(np.float32)
        A = rot.euler_to_matrix(angles, seq)
        back, lock = rot.matrix_to_euler(A, seq), rot.matrix_gimbal_lock(A, seq)
        assert back.dtype == np.float32 and np.all(np.isfinite(np.asarray(back)))
        assert bool(lock[1]) and bool(lock[2])
        err = np.abs(np.asarray(rot.euler_to_matrix(back, seq)) - np.asarray(A)).max()
        assert err <= 2e-5  # the lock band: middle angle within 64 float32 eps
    p = rot.matrix_to_euler_parameters(special_matrices().astype(np.float32))
    assert p.dtype == np.float32 and np.all(np.isfinite(np.asarray(p)))


def test_integer_and_python_inputs_promote_to_float():
    A = rot.euler_to_matrix([0, 0, 0])
    assert jnp.issubdtype(A.dtype, jnp.floating)
    np.testing.assert_array_equal(np.asarray(A), np.eye(3))
    p = rot.axis_angle_to_euler_parameters(np.array([0, 1, 0], np.float32), 0.5)
    assert p.dtype == np.float32  # a Python float angle does not widen a float32 axis


def test_import_leaves_global_config_alone():
    code = (
        "import jax, numpy as np, jaxmb\n"
        "from jaxmb import rotations as rot\n"
        "assert not jax.config.jax_enable_x64\n"
        "A = rot.euler_to_matrix(np.zeros(3, np.float32), 'ZXZ')\n"
        "assert A.dtype == np.float32 and not jax.config.jax_enable_x64\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# --------------------------------------------------------------------------------------------
# Errors a user will read
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seq", ["ZZX", "XYz", "abc", "XY", "XYZX", "", 3, None])
def test_unknown_sequence(seq):
    with pytest.raises(ValueError, match=r"unknown Euler sequence .*expected three letters"):
        rot.euler_to_matrix(np.zeros(3), seq)
    with pytest.raises(ValueError, match=r"matrix_to_euler: unknown Euler sequence"):
        rot.matrix_to_euler(np.eye(3), seq)
    with pytest.raises(ValueError, match=r"euler_rate_matrix: unknown Euler sequence"):
        rot.euler_rate_matrix(np.zeros(3), seq)


@pytest.mark.parametrize(
    "call, message",
    [
        (
            lambda: rot.euler_to_matrix(np.zeros(4)),
            r"`angles` must have shape \(\.\.\., 3\); "
            r"got an array of shape \(4,\)",
        ),
        (lambda: rot.euler_to_matrix(np.float64(1.0)), r"`angles` .* shape \(\)"),
        (
            lambda: rot.matrix_to_euler(np.eye(4)),
            r"`A` must have shape \(\.\.\., 3, 3\); .*\(4, 4\)",
        ),
        (lambda: rot.matrix_to_euler_parameters(np.zeros(9)), r"`A` must have shape"),
        (
            lambda: rot.euler_parameters_to_matrix(np.zeros((2, 3))),
            r"`p` must have shape \(\.\.\., 4\); got an array of shape \(2, 3\)",
        ),
        (lambda: rot.euler_parameters_to_euler(np.zeros(3)), r"`p` must have shape \(\.\.\., 4\)"),
        (lambda: rot.axis_angle_to_euler_parameters(np.zeros(4), 0.0), r"`axis` must have shape"),
        (lambda: rot.angular_velocity(np.ones(4), np.ones(3)), r"`p_dot` must have shape"),
        (lambda: rot.euler_parameter_rates(np.ones(4), np.ones(4)), r"`omega` must have shape"),
        (lambda: rot.skew(np.ones(2)), r"skew: `v` must have shape \(\.\.\., 3\)"),
        (lambda: rot.compose_euler_parameters(np.ones(4), np.ones(3)), r"`q` must have shape"),
        (lambda: rot.e_matrix(np.ones(3)), r"e_matrix: `p`"),
        (lambda: rot.to_scipy_quat(np.ones(3)), r"to_scipy_quat: `p`"),
        (lambda: rot.from_scipy_quat(np.ones(5)), r"from_scipy_quat: `q`"),
        (lambda: rot.normalize(np.float64(2.0)), r"normalize: `v` must have shape \(\.\.\., n\)"),
        (
            lambda: rot.angular_velocity_to_euler_rates(np.zeros(3), np.zeros(2)),
            r"`omega` must have shape",
        ),
    ],
)
def test_wrong_shapes(call, message):
    with pytest.raises(ValueError, match=message):
        call()


@pytest.mark.parametrize(
    "call",
    [
        lambda: rot.angular_velocity(np.ones(4), np.ones(4), frame="inertial"),
        lambda: rot.euler_parameter_rates(np.ones(4), np.ones(3), frame="Body"),
        lambda: rot.euler_rate_matrix(np.zeros(3), "ZXZ", frame="world"),
        lambda: rot.angular_velocity_to_euler_rates(np.zeros(3), np.zeros(3), frame=None),
    ],
)
def test_unknown_frame(call):
    with pytest.raises(ValueError, match=r"`frame` must be 'global' or 'body'; got"):
        call()


def test_errors_raise_at_trace_time_under_jit():
    with pytest.raises(ValueError, match=r"`angles` must have shape"):
        jax.jit(rot.euler_to_matrix)(jnp.zeros((2, 2)))
