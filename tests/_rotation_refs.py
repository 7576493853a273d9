"""Samplers, references and finite differences for the rotation tests.

Everything here is NumPy/scipy (the independent side of each comparison) except
``small_rotation``, which must be differentiable by JAX.
"""

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

PROPER = ["ZXZ", "XYX", "YZY", "ZYZ", "XZX", "YXY"]
TAIT_BRYAN = ["XYZ", "YZX", "ZXY", "XZY", "ZYX", "YXZ"]
SEQS = PROPER + TAIT_BRYAN + [s.lower() for s in PROPER + TAIT_BRYAN]

# Offsets from a singular set: exactly on it, then log-spaced from below rounding up to 1e-4.
OFFSETS = np.concatenate([[0.0], np.logspace(-16, -4, 13), -np.logspace(-16, -4, 13)])


def is_proper(seq):
    return seq[0].lower() == seq[2].lower()


def singular_middles(seq):
    """Values of the middle angle at which ``seq`` is at gimbal lock."""
    return (0.0, np.pi) if is_proper(seq) else (np.pi / 2, -np.pi / 2)


def angle_diff(a, b):
    """a - b reduced to [-pi, pi], elementwise (angles are equal modulo 2 pi)."""
    return (np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi


def sign_free_error(p, q):
    """Per-sample max |p - q| where p and -q count as equal (same rotation), shape (...)."""
    p, q = np.asarray(p), np.asarray(q)
    return np.minimum(np.abs(p - q).max(-1), np.abs(p + q).max(-1))


def to_scalar_first(q_xyzw):
    return np.concatenate([q_xyzw[..., 3:], q_xyzw[..., :3]], axis=-1)


def random_unit_vectors(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def uniform_rotations(rng, n):
    """n rotations, uniform on SO(3)."""
    return Rotation.random(n, random_state=rng)


def near_identity(rng, n):
    """Rotations by angles from 0 (exactly) up to 1e-4, log-spread, about random axes."""
    angles = np.concatenate([[0.0], 10.0 ** rng.uniform(-16, -4, n - 1)])
    return Rotation.from_rotvec(random_unit_vectors(rng, n) * angles[:, None])


def near_pi(rng, n):
    """Rotations by pi (exactly) and by pi - delta, delta log-spread up to 1e-4, random axes
    (a few exactly along coordinate axes, where e0 and two more components vanish)."""
    delta = np.concatenate([[0.0, 0.0, 0.0, 0.0], 10.0 ** rng.uniform(-16, -4, n - 4)])
    axes = random_unit_vectors(rng, n)
    axes[1:4] = np.eye(3)
    return Rotation.from_rotvec(axes * (np.pi - delta)[:, None])


def near_lock_angles(rng, n, seq):
    """Euler angles whose middle angle is a singular value plus an offset from OFFSETS.

    Returns (angles (n, 3), offsets (n,))."""
    angles = rng.uniform(-np.pi, np.pi, (n, 3))
    offsets = OFFSETS[rng.integers(0, len(OFFSETS), n)]
    middles = np.asarray(singular_middles(seq))[rng.integers(0, 2, n)]
    angles[:, 1] = middles + offsets
    return angles, offsets


def vee(S):
    """Axial vector of the antisymmetric part of S (..., 3, 3)."""
    return 0.5 * np.stack(
        [S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0], S[..., 1, 0] - S[..., 0, 1]],
        axis=-1,
    )


def fd_jacobian(f, x, h=1e-6):
    """Central-difference Jacobian of a broadcasting f at a batch x (B, n): (B, m, n).

    All 2 n perturbed points go through f in one batched call."""
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[-1]
    step = h * np.eye(n)
    plus = np.asarray(f(x[:, None, :] + step))  # (B, n, m...)
    minus = np.asarray(f(x[:, None, :] - step))
    d = (plus - minus) / (2 * h)
    d = d.reshape(d.shape[0], n, -1)
    return np.swapaxes(d, 1, 2)


@jax.jit  # one compilation per shape instead of one per operation in eager mode
def small_rotation(delta):
    """Rotation matrix of a small rotation vector, smooth (and JAX-differentiable) at 0.

    From the quaternion [1, delta / 2] without normalising, so this is a rotation whose
    derivative at delta = 0 is skew(delta); written here, independently of jaxmb.
    """
    q0 = jnp.ones_like(delta[..., 0])
    v = 0.5 * delta
    n2 = q0 * q0 + jnp.sum(v * v, axis=-1)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    rows = [
        [q0 * q0 + x * x - y * y - z * z, 2 * (x * y - q0 * z), 2 * (x * z + q0 * y)],
        [2 * (x * y + q0 * z), q0 * q0 - x * x + y * y - z * z, 2 * (y * z - q0 * x)],
        [2 * (x * z - q0 * y), 2 * (y * z + q0 * x), q0 * q0 - x * x - y * y + z * z],
    ]
    A = jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)
    return A / n2[..., None, None]
