"""Hand-written planar mechanisms in absolute coordinates (x, y, theta per body).

Every moving body has its reference point at the middle of its link and its x axis along the
link, from its first joint to its second. Coordinates are ordered body by body.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..constraints import Constraints
from ._model import Model


def _point(q, body, local):
    """Global position of a body-fixed point: r + A(theta) s, for body index ``body``."""
    x, y, th = q[3 * body], q[3 * body + 1], q[3 * body + 2]
    c, s = jnp.cos(th), jnp.sin(th)
    return jnp.stack([x + c * local[0] - s * local[1], y + s * local[0] + c * local[1]])


def _slider_crank(q, t, params):
    l1, l2, omega = params["crank"], params["rod"], params["omega"]
    zero = jnp.zeros_like(l1)
    crank_base = _point(q, 0, (-l1 / 2, zero))
    crank_tip = _point(q, 0, (l1 / 2, zero))
    rod_base = _point(q, 1, (-l2 / 2, zero))
    rod_tip = _point(q, 1, (l2 / 2, zero))
    slider = _point(q, 2, (zero, zero))
    return jnp.concatenate([
        crank_base,                      # revolute: crank pinned at the origin
        crank_tip - rod_base,            # revolute: crank to connecting rod
        rod_tip - slider,                # revolute: connecting rod to slider
        jnp.stack([q[7], q[8],           # translational: slider on the x axis, not rotating
                   q[2] - omega * t]),   # driver: crank angle = omega t
    ])


_SLIDER_CRANK = Constraints(_slider_crank, name="slider_crank")

SLIDER_CRANK_NAMES = ("x1", "y1", "theta1", "x2", "y2", "theta2", "x3", "y3", "theta3")


def slider_crank_closed_form(theta, crank, rod):
    """Exact slider-crank configuration for crank angle ``theta`` (slider on the +x side).

    Returns q of shape ``theta.shape + (9,)`` in the coordinate order of :func:`slider_crank`.
    """
    theta = np.asarray(theta, dtype=np.float64)
    tip = np.stack([crank * np.cos(theta), crank * np.sin(theta)], -1)
    x3 = crank * np.cos(theta) + np.sqrt(rod**2 - (crank * np.sin(theta)) ** 2)
    th2 = np.arctan2(-crank * np.sin(theta), x3 - crank * np.cos(theta))
    zero = np.zeros_like(theta)
    return np.stack([tip[..., 0] / 2, tip[..., 1] / 2, theta,
                     (tip[..., 0] + x3) / 2, tip[..., 1] / 2, th2,
                     x3, zero, zero], -1)


def slider_crank(crank: float = 0.2, rod: float = 0.5, omega: float = 2.0) -> Model:
    """Planar slider-crank in absolute coordinates: 3 bodies, n = 9, m = 9, driven.

    Geometry: the crank (length ``crank``) is pinned at the origin and turns at crank angle
    ``theta1 = omega * t``; the connecting rod (length ``rod``) joins the crank tip to the
    slider; the slider moves on the global x axis without rotating. Requires ``rod > crank``
    for a full revolution.

    Coordinates (each body's reference point is the middle of its link; the slider's is its
    pin): ``q = [x1, y1, theta1, x2, y2, theta2, x3, y3, theta3]`` for crank, rod, slider.
    ``params = {"crank", "rod", "omega"}``. ``q0`` is the assembled configuration at t = 0
    (slider on the +x side).
    """
    if not rod > crank > 0:
        raise ValueError(f"slider_crank needs rod > crank > 0, got crank={crank}, rod={rod}")
    q0 = slider_crank_closed_form(0.0, crank, rod)
    return Model(_SLIDER_CRANK, q0, SLIDER_CRANK_NAMES,
                 {"crank": float(crank), "rod": float(rod), "omega": float(omega)},
                 "planar slider-crank: crank at the origin, slider on the x axis")


def _four_bar(q, t, params):
    a, b, c, d = params["crank"], params["coupler"], params["rocker"], params["ground"]
    zero = jnp.zeros_like(a)
    crank_tip = _point(q, 0, (a / 2, zero))
    coupler_tip = _point(q, 1, (b / 2, zero))
    rocker_tip = _point(q, 2, (c / 2, zero))
    eqs = [
        _point(q, 0, (-a / 2, zero)),                               # revolute O2 = origin
        crank_tip - _point(q, 1, (-b / 2, zero)),                   # revolute at A
        coupler_tip - rocker_tip,                                   # revolute at B
        _point(q, 2, (-c / 2, zero)) - jnp.stack([d, zero]),        # revolute O4 = (d, 0)
        jnp.stack([q[2] - params["omega"] * t - params["theta0"]]),  # crank driver
    ]
    return jnp.concatenate(eqs)


def _four_bar_redundant(q, t, params):
    # The distance A-B = coupler length again: consistent, so the model has m = n + 1.
    a, b = params["crank"], params["coupler"]
    zero = jnp.zeros_like(a)
    ab = _point(q, 2, (params["rocker"] / 2, zero)) - _point(q, 0, (a / 2, zero))
    return jnp.concatenate([_four_bar(q, t, params), jnp.stack([ab @ ab - b * b])])


_FOUR_BAR = Constraints(_four_bar, name="four_bar")
_FOUR_BAR_REDUNDANT = Constraints(_four_bar_redundant, name="four_bar_redundant")

FOUR_BAR_NAMES = ("x1", "y1", "theta1", "x2", "y2", "theta2", "x3", "y3", "theta3")


def four_bar_closed_form(theta, crank, coupler, rocker, ground, mode="open"):
    """Exact four-bar configuration for crank angle ``theta``.

    ``mode`` is ``"open"`` (the coupler-rocker joint B on the left of the line from the crank
    tip A to the rocker pivot O4, seen from A) or ``"crossed"`` (the mirror image across that
    line). Returns q of shape ``theta.shape + (9,)``; NaN where the linkage cannot assemble.
    """
    if mode not in ("open", "crossed"):
        raise ValueError(f"mode must be 'open' or 'crossed', got {mode!r}")
    theta = np.asarray(theta, dtype=np.float64)
    ax, ay = crank * np.cos(theta), crank * np.sin(theta)
    ex, ey = ground - ax, -ay
    e = np.hypot(ex, ey)
    alpha = np.arctan2(ey, ex)
    with np.errstate(invalid="ignore"):
        beta = np.arccos((coupler**2 + e**2 - rocker**2) / (2 * coupler * e))
    ang = alpha + beta if mode == "open" else alpha - beta
    bx, by = ax + coupler * np.cos(ang), ay + coupler * np.sin(ang)
    th3 = np.arctan2(by, bx - ground)
    return np.stack([ax / 2, ay / 2, theta, (ax + bx) / 2, (ay + by) / 2, ang,
                     (ground + bx) / 2, by / 2, th3], -1)


def four_bar(crank: float = 1.0, coupler: float = 3.0, rocker: float = 2.5, ground: float = 3.0,
             omega: float = 1.0, theta0: float = np.pi / 3, mode: str = "open",
             redundant: bool = False) -> Model:
    """Planar four-bar linkage with a driven crank, absolute coordinates: n = 9.

    Geometry: ground pivots O2 = (0, 0) and O4 = (ground, 0); the crank O2-A (length
    ``crank``) turns at ``theta1 = theta0 + omega * t``; the coupler A-B (length ``coupler``);
    the rocker O4-B (length ``rocker``). The defaults are a Grashof crank-rocker
    (1 + 3 <= 2.5 + 3), so the crank turns fully.

    For each crank angle the linkage has two assembly modes, "open" and "crossed" (see
    :func:`four_bar_closed_form`); ``mode`` picks the one that ``q0`` (the exact
    configuration at t = 0) lies on. Newton from random guesses reaches both.

    Coordinates: ``q = [x1, y1, theta1, x2, y2, theta2, x3, y3, theta3]`` for crank, coupler,
    rocker; each body's reference point is the middle of its link, its x axis along the link
    (crank O2 -> A, coupler A -> B, rocker O4 -> B).

    ``redundant=True`` adds the distance |A - B| = coupler again as a tenth equation: a
    consistent redundant constraint (m = 10 > n = 9), solved by least squares.
    """
    q0 = four_bar_closed_form(theta0, crank, coupler, rocker, ground, mode)
    if not np.all(np.isfinite(q0)):
        raise ValueError("four_bar cannot assemble at theta0 with these link lengths")
    params = {"crank": float(crank), "coupler": float(coupler), "rocker": float(rocker),
              "ground": float(ground), "omega": float(omega), "theta0": float(theta0)}
    cons = _FOUR_BAR_REDUNDANT if redundant else _FOUR_BAR
    return Model(cons, q0, FOUR_BAR_NAMES, params,
                 f"planar four-bar, driven crank, {mode} assembly"
                 + (", with a redundant distance constraint" if redundant else ""))


def _closed_chain(q, t, params):
    lengths, ground, theta0, omega = (params["lengths"], params["ground"], params["theta0"],
                                      params["omega"])
    n_links = lengths.shape[0]
    body = q.reshape(n_links, 3)
    r, th = body[:, :2], body[:, 2]
    axis = jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1)
    half = 0.5 * lengths[:, None] * axis
    base, tip = r - half, r + half
    origin = jnp.zeros(2, q.dtype)
    pivot = jnp.stack([ground, jnp.zeros_like(ground)])
    n_driven = n_links - 2
    return jnp.concatenate([
        base[0] - origin,                                        # revolute at the origin
        (tip[:-1] - base[1:]).reshape(-1),                       # revolutes along the chain
        tip[-1] - pivot,                                         # revolute at (ground, 0)
        th[:n_driven] - theta0[:n_driven] - omega[:n_driven] * t,  # angle drivers
    ])


_CLOSED_CHAIN = Constraints(_closed_chain, name="closed_chain")


def closed_chain(n_links: int = 10, omega: float = 0.1) -> Model:
    """A planar closed loop of ``n_links`` moving links and the ground: n = m = 3 n_links.

    Geometry: unit-length links joined end to end by revolutes, the first pinned at the origin
    and the last at (1, 0), so that with the ground link they form a closed polygon; at t = 0
    it is the regular (n_links + 1)-gon of unit sides above the x axis. The angles of the first
    ``n_links - 2`` links are driven, ``theta_i = theta_i(0) + (-1)^i omega * t`` (alternate
    signs, so the chain flexes instead of swinging as one piece), which leaves no degree of
    freedom; the last two links close the loop (two assembly modes, elbow up or down). The
    last two links turn by only 2 pi / (n_links + 1) at t = 0, so for long chains the loop is
    near its stretched (locked) position and C_q is poorly conditioned there; large ``omega *
    t`` can leave the loop unable to close.

    Coordinates: ``q = [x_1, y_1, theta_1, ..., x_N, y_N, theta_N]``, each link's reference
    point at its middle and its x axis from its base joint to its tip joint.
    ``params = {"lengths", "ground", "theta0", "omega"}`` (arrays of per-link values).
    ``q0`` is the assembled configuration at t = 0.
    """
    if int(n_links) != n_links or n_links < 3:
        raise ValueError(f"closed_chain needs an integer n_links >= 3, got {n_links!r}")
    n_links = int(n_links)
    alpha = 2 * np.pi / (n_links + 1)
    # Walk the regular polygon clockwise from the origin: link k points at pi - (k + 1) alpha.
    theta = np.pi - alpha * np.arange(1, n_links + 1)
    axis = np.stack([np.cos(theta), np.sin(theta)], -1)
    joints = np.concatenate([np.zeros((1, 2)), np.cumsum(axis, axis=0)])
    mid = 0.5 * (joints[:-1] + joints[1:])
    q0 = np.concatenate([mid, theta[:, None]], axis=1).reshape(-1)
    params = {"lengths": np.ones(n_links), "ground": np.float64(joints[-1, 0]),
              "theta0": theta, "omega": float(omega) * (-1.0) ** np.arange(n_links)}
    names = tuple(f"{c}{i + 1}" for i in range(n_links) for c in ("x", "y", "theta"))
    return Model(_CLOSED_CHAIN, q0, names, params,
                 f"planar closed loop of {n_links} unit links and the ground, "
                 f"{n_links - 2} angle drivers")
