"""Bodies, joints, parameter expressions and the :class:`Mechanism` that assembles them."""

from __future__ import annotations

import inspect
import numbers
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import rotations as rot
from ..constraints import Constraints, degrees_of_freedom

__all__ = ["Body", "ForceElement", "Joint", "Mechanism", "Param", "applied_function",
           "body_torque", "geometric_joint", "param", "point_force", "spring_damper"]

KINDS = ("planar", "spatial")
PLANAR_COORDS = ("x", "y", "theta")
SPATIAL_COORDS = ("x", "y", "z", "e0", "e1", "e2", "e3")


# --------------------------------------------------------------------------------------------
# parameter expressions


class Param:
    """A geometric value read from ``params`` when the constraints are evaluated.

    Made with :func:`param`; arithmetic with numbers and other ``Param`` s builds new ones, so
    a body-fixed point half a crank length from the centre is ``(param("crank") / 2, 0)``.
    A ``Param`` is a callable ``value(params)``; any callable of ``params`` is accepted where a
    ``Param`` is.
    """

    def __init__(self, fn: Callable[[Any], Any], label: str):
        self._fn = fn
        self.label = label

    def __call__(self, params):
        return self._fn(params)

    def __repr__(self):
        return f"Param({self.label})"

    def _binary(self, other, op, symbol, reflected=False):
        def fn(params):
            a, b = self(params), _evaluate(other, params)
            return op(b, a) if reflected else op(a, b)

        other_label = other.label if isinstance(other, Param) else repr(other)
        label = (f"({other_label} {symbol} {self.label})" if reflected
                 else f"({self.label} {symbol} {other_label})")
        return Param(fn, label)

    def __add__(self, o):
        return self._binary(o, lambda a, b: a + b, "+")

    def __radd__(self, o):
        return self._binary(o, lambda a, b: a + b, "+", True)

    def __sub__(self, o):
        return self._binary(o, lambda a, b: a - b, "-")

    def __rsub__(self, o):
        return self._binary(o, lambda a, b: a - b, "-", True)

    def __mul__(self, o):
        return self._binary(o, lambda a, b: a * b, "*")

    def __rmul__(self, o):
        return self._binary(o, lambda a, b: a * b, "*", True)

    def __truediv__(self, o):
        return self._binary(o, lambda a, b: a / b, "/")

    def __rtruediv__(self, o):
        return self._binary(o, lambda a, b: a / b, "/", True)

    def __pow__(self, o):
        return self._binary(o, lambda a, b: a**b, "**")

    def __neg__(self):
        return Param(lambda params: -self(params), f"-{self.label}")


def param(key, *path) -> Param:
    """A value taken from the parameter pytree: ``params[key]`` (``params[key][p0]...``).

    Example: ``planar.distance(a, b, (0, 0), (0, 0), length=param("rod"))``. The key is looked
    up when the constraints are traced, and a missing key raises a ``ValueError`` that lists
    the keys present.
    """
    keys = (key, *path)
    label = "params" + "".join(f"[{k!r}]" for k in keys)

    def fn(params):
        if params is None:
            raise ValueError(f"the mechanism's geometry reads {label}, but params is None: "
                             f"pass params=...")
        node = params
        for k in keys:
            try:
                node = node[k]
            except (KeyError, IndexError, TypeError):
                have = list(node.keys()) if isinstance(node, dict) else type(node).__name__
                raise ValueError(f"the mechanism's geometry reads {label}, but params has no "
                                 f"entry {k!r} (it has {have})") from None
        return node

    return Param(fn, label)


def _evaluate(value, params):
    """A geometric value resolved against params: Params and callables are called, sequences
    resolved element by element; numbers and arrays pass through."""
    if isinstance(value, Param) or callable(value):
        return value(params)
    if isinstance(value, (list, tuple)):
        return jnp.stack([jnp.asarray(_evaluate(v, params)) for v in value])
    return value


def _is_symbolic(value):
    if isinstance(value, Param) or callable(value):
        return True
    if isinstance(value, (list, tuple)):
        return any(_is_symbolic(v) for v in value)
    return False


def vector(value, size, what):
    """Check a geometric vector argument now (shape, finite) and return a resolver.

    Returns ``resolve(params, dtype) -> array (size,)``. Constant vectors are checked here;
    vectors that read params are checked for shape when resolved.
    """
    if _is_symbolic(value):
        if isinstance(value, (list, tuple)) and len(value) != size:
            raise ValueError(f"{what} must have {size} components, got {len(value)}")

        def resolve(params, dtype):
            v = jnp.asarray(_evaluate(value, params), dtype)
            if v.shape != (size,):
                raise ValueError(f"{what} must have shape ({size},), got shape {v.shape} from "
                                 f"params")
            return v

        return resolve
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (size,):
        raise ValueError(f"{what} must have shape ({size},), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite, got {arr}")
    return lambda params, dtype: np.asarray(arr, dtype)


def scalar(value, what):
    """Like :func:`vector` for a scalar argument (a length, an angle)."""
    if _is_symbolic(value):
        def resolve(params, dtype):
            v = jnp.asarray(_evaluate(value, params), dtype)
            if v.shape != ():
                raise ValueError(f"{what} must be a scalar, got shape {v.shape} from params")
            return v

        return resolve
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != ():
        raise ValueError(f"{what} must be a scalar, got shape {arr.shape}")
    return lambda params, dtype: np.asarray(arr, dtype)


def unit_vector(value, size, what):
    """Like :func:`vector`, normalised to unit length (a zero constant vector is an error)."""
    if _is_symbolic(value):
        resolve = vector(value, size, what)

        def resolve_unit(params, dtype):
            v = resolve(params, dtype)
            return v / jnp.sqrt(v @ v)

        return resolve_unit
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape == (size,) and np.all(np.isfinite(arr)):
        if not np.linalg.norm(arr) > 0:
            raise ValueError(f"{what} must be a nonzero vector, got {arr}")
        arr = arr / np.linalg.norm(arr)
    return vector(arr, size, what)


def driver_function(f, what):
    """A driver's prescribed value as ``g(t, params)``.

    ``f`` is a number (a constant), a :class:`Param`, or a function ``f(t)`` or
    ``f(t, params)`` (anything jax can trace; differentiated twice in t for accelerations).
    """
    if isinstance(f, Param):
        return lambda t, params: f(params)
    if callable(f):
        try:
            sig = inspect.signature(f)
        except (TypeError, ValueError):
            return lambda t, params: f(t)
        positional = [p for p in sig.parameters.values()
                      if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
        var = any(p.kind is p.VAR_POSITIONAL for p in sig.parameters.values())
        required = [p for p in positional if p.default is p.empty]
        if var or len(positional) >= 2:
            return lambda t, params: f(t, params)
        if len(required) <= 1 and len(positional) == 1:
            return lambda t, params: f(t)
        raise TypeError(f"{what}: a driver function must take (t) or (t, params), got "
                        f"{getattr(f, '__name__', f)}{sig}")
    if isinstance(f, numbers.Real) or (np.ndim(f) == 0 and np.isrealobj(f)):
        value = float(f)
        return lambda t, params: value
    raise TypeError(f"{what}: expected a number, a Param or a function f(t) / f(t, params), "
                    f"got {type(f).__name__}")


def driver_value(g, t, params, dtype):
    v = jnp.asarray(g(t, params))
    if v.shape != ():
        raise ValueError(f"a driver function must return a scalar, got shape {v.shape}")
    return v.astype(dtype)


# --------------------------------------------------------------------------------------------
# bodies and joints


class Body:
    """A rigid body of a :class:`Mechanism` (or its ground), made by :meth:`Mechanism.add_body`.

    Attributes:
      name: the body's name, used in coordinate names.
      kind: ``"planar"`` (coordinates ``x, y, theta``) or ``"spatial"`` (``x, y, z`` of the
        reference point and Euler parameters ``e0, e1, e2, e3``, scalar first).
      offset: index of the body's first coordinate in q (``None`` for the ground).
      size: number of coordinates (3 planar, 7 spatial; the ground has none in q).
      mass, inertia: resolvers ``(params, dtype) -> value`` of the body's mass and of its
        inertia about the reference point, which is the centre of mass (``None``: massless).
    """

    __slots__ = ("name", "kind", "offset", "size", "_mechanism", "mass", "inertia", "given")

    def __init__(self, name, kind, offset, size, mechanism, mass=None, inertia=None,
                 given=(0.0, 0.0)):
        self.name = name
        self.kind = kind
        self.offset = offset
        self.size = size
        self._mechanism = mechanism
        self.mass = mass  # resolver of the mass (params, dtype) -> scalar, None: massless
        self.inertia = inertia  # resolver of the inertia: scalar (planar) or (3, 3)
        self.given = given  # the (mass, inertia) arguments as given

    @property
    def is_ground(self) -> bool:
        return self.offset is None

    @property
    def slice(self) -> slice:
        """Where the body's coordinates sit in q."""
        if self.is_ground:
            raise ValueError("the ground has no coordinates in q")
        return slice(self.offset, self.offset + self.size)

    def coordinates(self, q):
        """This body's coordinates taken from q (the ground's constant pose for the ground:
        zeros, and p = [1, 0, 0, 0] when spatial)."""
        q = jnp.asarray(q)
        if self.is_ground:
            if self.kind == "planar":
                return jnp.zeros(3, q.dtype)
            return jnp.asarray([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], q.dtype)
        return q[..., self.offset:self.offset + self.size]

    def __repr__(self):
        return f"Body({self.name!r}, {self.kind})"


class Joint(NamedTuple):
    """A block of constraint equations between bodies: what the planar and spatial builders
    return and :meth:`Mechanism.add` takes.

    Attributes:
      name: a label such as ``"revolute(crank, rod)"``.
      bodies: the bodies it connects (the ground may be one of them).
      n_eq: number of equations.
      fn: ``fn(coords, t, params, dtype)`` returning the residuals, shape ``(n_eq,)``;
        ``coords`` holds, for each body in ``bodies``, its coordinate vector (planar) or its
        :class:`Frame` (spatial: coordinates and rotation matrix); the ground's are NumPy
        constants (use ``jnp`` functions on them, not ``.at``).
      equation_names: a short name per equation (``"x"``, ``"y"``, ``"driver"``...).
      kind: ``"planar"`` or ``"spatial"``: the kind of bodies it needs.
      points: the body-fixed points the joint connects, as ``(body, resolve)`` pairs with
        ``resolve(params, dtype)`` the point in the body's frame (animations draw bodies
        through them); empty for drivers.
      batch: ``(rows, geometry)`` where ``fn`` is ``rows(coords, geo, dtype)`` with ``geo``
        the values ``resolve(params, dtype)`` of the resolvers in the tuple ``geometry``
        (:func:`geometric_joint` makes such joints), or None. The mechanism evaluates the
        joints that share ``rows`` together, vectorised over them, so its program does not
        grow with their number; ``None`` (drivers, joints written by hand): ``fn`` alone.
    """

    name: str
    bodies: tuple
    n_eq: int
    fn: Callable
    equation_names: tuple
    kind: str
    points: tuple = ()
    batch: tuple | None = None


def geometric_joint(name, bodies, rows, geometry, equation_names, kind, points=()) -> Joint:
    """A :class:`Joint` whose equations ``rows(coords, geo, dtype)`` depend on the bodies'
    coordinates and on the geometry ``geo = tuple(r(params, dtype) for r in geometry)`` alone
    (not on time): joints made with the same ``rows`` are evaluated as one vectorised block.
    ``rows`` must be one function shared by those joints (defined once, not per joint), and
    traceable in ``geo`` and ``coords``: in a block of several joints it sees them batched
    (tracers), alone NumPy arrays (constant geometry) or JAX arrays."""
    geometry = tuple(geometry)

    def fn(coords, t, params, dtype):
        return rows(coords, tuple(r(params, dtype) for r in geometry), dtype)

    return Joint(name, tuple(bodies), len(equation_names), fn, tuple(equation_names), kind,
                 tuple(points), (rows, geometry))


def distance_rows(point_fn):
    """The rows function of a distance joint, ``|P_j - P_i|^2 - length^2``, for bodies whose
    points ``point_fn(coords, s)`` gives (one per kind of body, made once, so that a kind's
    distance joints form one block)."""
    def rows(coords, geo, dtype):
        (qi, qj), (si, sj, ell) = coords, geo
        d = point_fn(qj, sj) - point_fn(qi, si)
        return jnp.stack([jnp.sum(d * d) - ell * ell])

    return rows


def distance_joint(kind, rows, size, body_i, body_j, s_i, s_j, length) -> Joint:
    """A distance joint (one row) between point ``s_i`` of body i and ``s_j`` of body j, for
    the planar and spatial builders; ``rows`` from :func:`distance_rows`."""
    check_bodies("distance", kind, body_i, body_j)
    ri, rj = vector(s_i, size, "distance: s_i"), vector(s_j, size, "distance: s_j")
    L = scalar(length, "distance: length")
    return geometric_joint(label("distance", body_i, body_j), (body_i, body_j), rows,
                           (ri, rj, L), ("length",), kind, ((body_i, ri), (body_j, rj)))


def _stack(values):
    """Stack arrays along a new first axis: in NumPy where all are NumPy constants (one
    constant in the program), else in JAX."""
    if all(isinstance(v, np.ndarray | np.generic) for v in values):
        return np.stack([np.asarray(v) for v in values])
    return jnp.stack([jnp.asarray(v) for v in values])


class ForceElement(NamedTuple):
    """Applied forces on bodies: what the force builders of :mod:`jaxmb.mechanisms.planar` and
    ``.spatial`` return and :meth:`Mechanism.add` takes alongside joints.

    Attributes:
      name: a label such as ``"spring_damper(crank, ground)"``.
      bodies: the bodies it acts on (the ground may be one: it takes no force).
      fn: ``fn(coords, rates, q, q_dot, t, params, dtype)`` returning the generalised force on
        each body's coordinates, a tuple in ``bodies`` order; ``coords`` and ``rates`` hold
        each body's coordinate vector and its time derivative, ``q`` and ``q_dot`` the whole
        mechanism's.
      potential: ``potential(coords, params, dtype)``, the energy it stores (a spring), or None.
      kind: ``"planar"`` or ``"spatial"``.
      points: as for :class:`Joint` (where the force acts, for drawing).
    """

    name: str
    bodies: tuple
    fn: Callable
    potential: Callable | None
    kind: str
    points: tuple = ()


def applied_function(f, what):
    """An applied force or torque as ``g(q, q_dot, t, params)``: a constant (number, array,
    :class:`Param`), or a function ``f(t)``, ``f(t, params)`` or ``f(q, q_dot, t, params)``."""
    if isinstance(f, Param):
        return lambda q, q_dot, t, params: f(params)
    if callable(f):
        try:
            sig = inspect.signature(f)
        except (TypeError, ValueError):
            return lambda q, q_dot, t, params: f(q, q_dot, t, params)
        positional = [p for p in sig.parameters.values()
                      if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
        if any(p.kind is p.VAR_POSITIONAL for p in sig.parameters.values()) or \
                len(positional) >= 4:
            return lambda q, q_dot, t, params: f(q, q_dot, t, params)
        if len(positional) == 2:
            return lambda q, q_dot, t, params: f(t, params)
        if len(positional) == 1:
            return lambda q, q_dot, t, params: f(t)
        raise TypeError(f"{what}: a force function takes (t), (t, params) or (q, q_dot, t, "
                        f"params), got {getattr(f, '__name__', f)}{sig}")
    if _is_symbolic(f):
        return lambda q, q_dot, t, params: _evaluate(f, params)
    value = np.asarray(f, dtype=np.float64)
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{what} must be finite, got {value}")
    return lambda q, q_dot, t, params: value


class Frame(NamedTuple):
    """A spatial body's coordinates ``q = (x, y, z, e0, e1, e2, e3)`` with its rotation matrix
    ``A = A(p)`` (body to global), computed once per evaluation and shared by its joints."""

    q: Any
    A: Any


def as_frame(body):
    """A :class:`Frame` from a spatial body's 7 coordinates (a ``Frame`` passes through)."""
    if isinstance(body, Frame):
        return body
    qb = jnp.asarray(body)
    if qb.shape != (7,):
        raise ValueError(f"a spatial body has 7 coordinates (x, y, z, e0, e1, e2, e3), got "
                         f"shape {qb.shape}")
    return Frame(qb, rot.euler_parameters_to_matrix(qb[3:7]))


def check_bodies(builder, kind, *bodies):
    for i, b in enumerate(bodies):
        if not isinstance(b, Body):
            raise TypeError(f"{builder}: body argument {i + 1} must be a Body (from "
                            f"Mechanism.add_body or Mechanism.ground), got {type(b).__name__}")
        if b.kind != kind:
            raise ValueError(f"{builder} joins {kind} bodies, but {b.name!r} is {b.kind}: use "
                             f"jaxmb.mechanisms.{b.kind}.{builder.split('(')[0]}")
    if len(bodies) == 2 and bodies[0] is bodies[1]:
        raise ValueError(f"{builder}: a joint needs two different bodies, got {bodies[0].name!r}"
                         f" twice")
    if len(bodies) == 2 and bodies[0]._mechanism is not bodies[1]._mechanism:
        raise ValueError(f"{builder}: bodies {bodies[0].name!r} and {bodies[1].name!r} belong "
                         f"to different mechanisms")


def label(builder, *bodies):
    return f"{builder}({', '.join(b.name for b in bodies)})"


class _States:
    """The bodies' coordinates stacked, (nb, size), and for spatial bodies their rotation
    matrices, (nb, 3, 3), computed once per evaluation; ``one`` gives one body's coordinates
    (planar) or :class:`Frame` (spatial), ``many`` those of several bodies stacked (for a
    vectorised block of joints). Index nb is the ground, whose pose stays a constant (so the
    sparsity pattern of C_q sees the zeros it makes)."""

    def __init__(self, mech, nb, q):
        size = mech.body_size
        self.ground = nb
        self.q = jnp.reshape(q, (nb, size))
        self.spatial = mech.kind == "spatial"
        dtype = q.dtype
        if self.spatial:
            self.A = rot.euler_parameters_to_matrix(self.q[:, 3:])
            fixed = Frame(np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], dtype),
                          np.eye(3, dtype=dtype))
        else:
            fixed = np.zeros(3, dtype)
        self._one = {nb: fixed}

    def one(self, i):
        if i not in self._one:
            self._one[i] = Frame(self.q[i], self.A[i]) if self.spatial else self.q[i]
        return self._one[i]

    def many(self, indices):
        k = len(indices)

        def pick(x):
            if indices == list(range(indices[0], indices[0] + k)):
                return x[indices[0]:indices[0] + k]
            return jnp.stack([x[i] for i in indices])

        return Frame(pick(self.q), pick(self.A)) if self.spatial else pick(self.q)


# --------------------------------------------------------------------------------------------
# the mechanism


class Mechanism:
    """Bodies and joints assembled into one set of constraint equations C(q, t, params).

    Args:
      kind: ``"planar"`` (each body has coordinates ``x, y, theta``: its reference point and
        the angle of its x axis) or ``"spatial"`` (``x, y, z`` and Euler parameters
        ``p = [e0, e1, e2, e3]``, scalar first; the mechanism adds each spatial body's
        normalisation constraint ``p^T p - 1 = 0``).
      name: a label for the constraints and models.
      name_format: how coordinate names are formed, from ``{coord}`` (``x``, ``theta``,
        ``e0``...) and ``{body}`` (the body name); ``"{coord}{body}"`` with bodies named
        ``"1", "2", ...`` gives ``x1, y1, theta1, ...``.

    Coordinates are ordered body by body, in the order the bodies were added. Equations are
    ordered joint by joint, in the order the joints were added, followed (spatial) by the
    normalisation constraints of the bodies in body order. :attr:`equation_names` labels them.

    Example (a slider-crank; see also ``jaxmb.models.slider_crank_built``)::

        from jaxmb.mechanisms import Mechanism, param, planar
        mech = Mechanism("planar")
        crank = mech.add_body("crank", x=0.1)        # guesses near the intended assembly
        rod = mech.add_body("rod", x=0.45)
        slider = mech.add_body("slider", x=0.7)
        L1, L2 = param("crank"), param("rod")
        mech.add(planar.revolute(crank, mech.ground, (-L1 / 2, 0), (0, 0)),
                 planar.revolute(crank, rod, (L1 / 2, 0), (-L2 / 2, 0)),
                 planar.revolute(rod, slider, (L2 / 2, 0), (0, 0)),
                 planar.translational(mech.ground, slider, (0, 0), (0, 0), axis_i=(1, 0)),
                 planar.angle_driver(crank, lambda t, p: p["omega"] * t))
        cons = mech.constraints          # a jaxmb.Constraints of fn(q, t, params)
        res = jaxmb.kinematic_analysis(cons, mech.initial_guess(), np.linspace(0.0, 1.0, 21),
                                       {"crank": 0.2, "rod": 0.5, "omega": 2.0})
        assert res.ok.all()
    """

    def __init__(self, kind: str = "planar", name: str = "mechanism",
                 name_format: str = "{coord}_{body}", gravity=None):
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        try:
            name_format.format(coord="x", body="b")
        except (KeyError, IndexError, ValueError) as err:
            raise ValueError(f"name_format may use only {{coord}} and {{body}}, got "
                             f"{name_format!r} ({err})") from None
        self.kind = kind
        self.name = name
        self.name_format = name_format
        self._bodies: list[Body] = []
        self._joints: list[Joint] = []
        self._forces: list[ForceElement] = []
        self._guess: dict[str, np.ndarray] = {}
        self._constraints = None
        self._dynamics = None
        self.ground = Body("ground", kind, None, 0, self)
        self.gravity = gravity

    @property
    def gravity(self):
        """The gravitational acceleration, a global vector ((2,) planar, (3,) spatial) or a
        :class:`Param`; ``None`` for none. Each body with mass feels ``mass * gravity`` at its
        reference point (its centre of mass)."""
        return self._gravity_value

    @gravity.setter
    def gravity(self, value):
        size = 2 if self.kind == "planar" else 3
        self._gravity_value = value
        self._gravity = None if value is None else vector(value, size, "gravity")
        self._dynamics = None

    # -- building -----------------------------------------------------------------------------

    @property
    def body_size(self) -> int:
        return 3 if self.kind == "planar" else 7

    @property
    def coordinate_labels(self) -> tuple[str, ...]:
        return PLANAR_COORDS if self.kind == "planar" else SPATIAL_COORDS

    def add_body(self, name: str, *, x=0.0, y=0.0, z=0.0, theta=0.0, p=None, A=None,
                 mass=0.0, inertia=0.0) -> Body:
        """Add a moving body and its initial guess; returns its :class:`Body` handle.

        Planar bodies take ``x, y, theta``; spatial bodies ``x, y, z`` and an orientation:
        Euler parameters ``p = [e0, e1, e2, e3]`` (scalar first; normalised here) or a rotation
        matrix ``A`` (body to global), default the identity. The guess only seeds
        :meth:`initial_guess`; it need not satisfy the constraints.

        For dynamics, the body's reference point is its centre of mass: ``mass`` (a number or
        :func:`param`) and ``inertia`` about it, a scalar for planar bodies, and for spatial
        ones the 3x3 inertia matrix in the body frame or its three principal moments (the body
        axes being principal). Massless bodies (the default) are fine for kinematics; in
        dynamics every coordinate the constraints leave free needs mass or inertia.
        """
        name = str(name)
        if name == "ground" or any(b.name == name for b in self._bodies):
            raise ValueError(f"a body named {name!r} already exists in this mechanism")
        if self.kind == "planar":
            if p is not None or A is not None or z != 0.0:
                raise ValueError("planar bodies take x, y and theta only (no z, p or A)")
            guess = np.array([x, y, theta], dtype=np.float64)
        else:
            if theta != 0.0:
                raise ValueError("spatial bodies take an orientation as p (Euler parameters) "
                                 "or A (rotation matrix), not theta")
            guess = np.concatenate([np.array([x, y, z], np.float64),
                                    _orientation_guess(p, A)])
        if guess.shape != (self.body_size,) or not np.all(np.isfinite(guess)):
            raise ValueError(f"the guess of body {name!r} must be finite scalars, got {guess}")
        body = Body(name, self.kind, len(self._bodies) * self.body_size, self.body_size, self,
                    scalar(mass, f"add_body({name!r}): mass"), _inertia(inertia, self.kind, name),
                    (mass, inertia))
        self._bodies.append(body)
        self._guess[name] = guess
        self._constraints = None
        self._dynamics = None
        return body

    def set_guess(self, body: Body, **values):
        """Change part of a body's initial guess: e.g. ``set_guess(rod, theta=-0.3)`` or
        ``set_guess(link, p=[...])`` / ``A=...`` for a spatial orientation."""
        self._own(body, "set_guess")
        g = self._guess[body.name]
        if self.kind == "spatial" and ("p" in values or "A" in values):
            g[3:] = _orientation_guess(values.pop("p", None), values.pop("A", None))
        allowed = ("x", "y", "theta") if self.kind == "planar" else ("x", "y", "z")
        for k, v in values.items():
            if k not in allowed:
                raise ValueError(f"set_guess: unknown coordinate {k!r}; a {self.kind} body "
                                 f"takes {allowed}" + ("" if self.kind == "planar"
                                                        else " and p or A"))
            g[allowed.index(k)] = float(v)

    def add(self, *items) -> Mechanism:
        """Add joints, drivers and force elements (from :mod:`jaxmb.mechanisms.planar` /
        ``.spatial``). Returns the mechanism, so calls chain."""
        for j in items:
            if not isinstance(j, (Joint, ForceElement)):
                raise TypeError(f"Mechanism.add takes joints and force elements from "
                                f"jaxmb.mechanisms.planar / .spatial, got {type(j).__name__}")
            what = "joint" if isinstance(j, Joint) else "force element"
            if j.kind != self.kind:
                raise ValueError(f"{j.name} is a {j.kind} {what}; this mechanism is {self.kind}")
            for b in j.bodies:
                if b._mechanism is not self:
                    raise ValueError(f"{j.name}: body {b.name!r} belongs to another mechanism")
            (self._joints if isinstance(j, Joint) else self._forces).append(j)
        self._constraints = None
        self._dynamics = None
        return self

    def _own(self, body, what):
        if not isinstance(body, Body) or body._mechanism is not self or body.is_ground:
            raise ValueError(f"{what}: expected a moving body of this mechanism, got {body!r}")

    # -- layout -------------------------------------------------------------------------------

    @property
    def bodies(self) -> tuple[Body, ...]:
        return tuple(self._bodies)

    @property
    def joints(self) -> tuple[Joint, ...]:
        return tuple(self._joints)

    @property
    def force_elements(self) -> tuple[ForceElement, ...]:
        return tuple(self._forces)

    @property
    def n(self) -> int:
        """Number of coordinates."""
        return len(self._bodies) * self.body_size

    @property
    def m(self) -> int:
        """Number of equations (joints, drivers and, spatial, one normalisation per body)."""
        extra = len(self._bodies) if self.kind == "spatial" else 0
        return sum(j.n_eq for j in self._joints) + extra

    @property
    def nominal_dof(self) -> int:
        """n - m: the degrees of freedom counted from the equations (Gruebler's count).

        Redundant equations make it smaller than the true number; :meth:`degrees_of_freedom`
        finds that from the rank of C_q at a configuration.
        """
        return self.n - self.m

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        return tuple(self.name_format.format(coord=c, body=b.name)
                     for b in self._bodies for c in self.coordinate_labels)

    @property
    def equation_names(self) -> tuple[str, ...]:
        names = [f"{j.name}.{e}" for j in self._joints for e in j.equation_names]
        if self.kind == "spatial":
            names += [f"normalisation({b.name})" for b in self._bodies]
        return tuple(names)

    def index(self, coordinate: str) -> int:
        """Position in q of a coordinate, by name (e.g. ``"x_slider"``)."""
        names = self.coordinate_names
        if coordinate not in names:
            raise ValueError(f"no coordinate named {coordinate!r}; the coordinates are {names}")
        return names.index(coordinate)

    def describe(self) -> str:
        """A table of the bodies, coordinates and equations."""
        lines = [f"{self.kind} mechanism {self.name!r}: {len(self._bodies)} bodies, n = "
                 f"{self.n} coordinates, m = {self.m} equations, n - m = {self.nominal_dof}"]
        for b in self._bodies:
            lines.append(f"  body {b.name}: q[{b.offset}:{b.offset + b.size}] = "
                         f"{', '.join(self.coordinate_names[b.slice])}")
        row = 0
        for j in self._joints:
            lines.append(f"  rows {row}..{row + j.n_eq - 1}: {j.name}")
            row += j.n_eq
        if self.kind == "spatial" and self._bodies:
            lines.append(f"  rows {row}..{row + len(self._bodies) - 1}: normalisation p^T p = 1 "
                         f"of each body")
        return "\n".join(lines)

    def __repr__(self):
        return (f"Mechanism({self.name!r}, {self.kind}, bodies={len(self._bodies)}, "
                f"n={self.n}, m={self.m})")

    # -- the assembled equations --------------------------------------------------------------

    def _make_function(self):
        bodies = tuple(self._bodies)
        joints = tuple(self._joints)
        n = self.n
        spatial = self.kind == "spatial"
        index = {id(b): k for k, b in enumerate(bodies)}
        index[id(self.ground)] = len(bodies)  # the ground is stacked after the bodies
        # joints sharing a rows function, and the places of the ground among their bodies,
        # form one vectorised block (in the order first met)
        blocks: dict = {}
        for k, j in enumerate(joints):
            key = (("single", k) if j.batch is None else
                   (j.batch[0], tuple(b.is_ground for b in j.bodies)))
            blocks.setdefault(key, []).append(k)

        def fn(q, t, params=None):
            q = jnp.asarray(q)
            if q.shape != (n,):
                raise ValueError(f"q must have shape ({n},) for this mechanism ({len(bodies)} "
                                 f"bodies), got shape {q.shape}")
            dtype = q.dtype
            states = _States(self, len(bodies), q)
            rows = [None] * len(joints)
            for members in blocks.values():
                if len(members) == 1:
                    j = joints[members[0]]
                    rows[members[0]] = j.fn(tuple(states.one(index[id(b)]) for b in j.bodies),
                                            t, params, dtype)
                    continue
                first = joints[members[0]]
                # the ground (a constant pose) is not stacked: the same for every member
                coords = tuple(states.one(states.ground) if b.is_ground else
                               states.many([index[id(joints[k].bodies[a])] for k in members])
                               for a, b in enumerate(first.bodies))
                axes = tuple(None if b.is_ground else 0 for b in first.bodies)
                geos = [tuple(r(params, dtype) for r in joints[k].batch[1]) for k in members]
                geo = jax.tree_util.tree_map(lambda *xs: _stack(xs), *geos)
                out = jax.vmap(lambda c, g, rows_=first.batch[0]: rows_(c, g, dtype),
                               in_axes=(axes, 0))(coords, geo)
                for a, k in enumerate(members):
                    rows[k] = out[a]
            if spatial:
                ps = jnp.reshape(q, (len(bodies), 7))[:, 3:]
                rows.append(jnp.sum(ps * ps, axis=1) - 1.0)
            if not rows:
                return jnp.zeros((0,), dtype)
            return jnp.concatenate([jnp.reshape(jnp.asarray(r, dtype), (-1,)) for r in rows])

        fn.__name__ = self.name.replace(" ", "_")
        return fn

    @property
    def constraints(self) -> Constraints:
        """The :class:`jaxmb.Constraints` of the assembled ``fn(q, t, params=None)``.

        It is built once and reused while the mechanism is unchanged (so jit caches hold); the
        function captures the bodies and joints as they are now, and adding more later makes a
        new one.
        """
        if self._constraints is None:
            if not self._bodies:
                raise ValueError("the mechanism has no bodies: add some with add_body")
            self._constraints = Constraints(self._make_function(), name=self.name)
        return self._constraints

    def __call__(self, q, t=0.0, params=None):
        """C(q, t, params), shape (m,)."""
        return self.constraints(q, t, params)

    # -- initial guesses, degrees of freedom, models -------------------------------------------

    def initial_guess(self) -> np.ndarray:
        """The bodies' guesses stacked in coordinate order, shape ``(n,)`` (NumPy float64).

        Solve it onto the constraints with ``jaxmb.solve(mech.constraints, mech.initial_guess(),
        t, params)``; a guess near the intended assembly picks that assembly mode.
        """
        if not self._bodies:
            return np.zeros(0)
        return np.concatenate([self._guess[b.name] for b in self._bodies])

    def degrees_of_freedom(self, q=None, t=0.0, params=None):
        """``jaxmb.degrees_of_freedom`` of the assembled constraints at q.

        ``q`` defaults to :meth:`initial_guess`; pass an assembled (solved) configuration for a
        meaningful rank, since an arbitrary guess can sit at a special configuration.
        """
        q = self.initial_guess() if q is None else q
        return degrees_of_freedom(self.constraints, q, t, params)

    def to_model(self, params=None, q0=None, description: str | None = None, q_dot0=None):
        """A :class:`jaxmb.models.Model` of this mechanism (constraints, q0, names, params;
        with :meth:`dynamics` when a body has mass, and ``q_dot0``, default zero).

        ``q0`` defaults to :meth:`initial_guess`.
        """
        from ..models._model import Model

        q0 = self.initial_guess() if q0 is None else np.asarray(q0, dtype=np.float64)
        if q0.shape != (self.n,):
            raise ValueError(f"q0 must have shape ({self.n},), got {q0.shape}")
        desc = description if description is not None else (
            f"{self.kind} mechanism {self.name}: {len(self._bodies)} bodies, "
            f"{len(self._joints)} joints and drivers")
        dyn = self.dynamics() if self.has_mass else None
        if dyn is not None:
            q_dot0 = np.zeros(self.n) if q_dot0 is None else np.asarray(q_dot0, np.float64)
        return Model(self.constraints, q0, self.coordinate_names, params, desc, dyn, q_dot0,
                     self)

    # -- dynamics -----------------------------------------------------------------------------

    @property
    def has_mass(self) -> bool:
        """Whether any body was given a nonzero mass or inertia (or one read from params)."""
        return any(not (_is_zero(b.given[0]) and _is_zero(b.given[1])) for b in self._bodies)

    def _body_states(self, q):
        return {id(b): b.coordinates(q) for b in (self.ground, *self._bodies)}

    def _masses(self, params, dtype):
        """The bodies' masses, (nb,), and inertias, (nb,) planar or (nb, 3, 3) spatial."""
        return (_stack([b.mass(params, dtype) for b in self._bodies]),
                _stack([b.inertia(params, dtype) for b in self._bodies]))

    def mass_matrix(self, q, params=None):
        """The mass matrix M(q), (n, n): per planar body ``diag(m, m, I)``; per spatial body
        ``m I_3`` and, for its Euler parameters, ``4 G^T J' G`` (Haug; Nikravesh's
        ``4 L^T J' L``), which is singular along p (the normalisation constraint fixes it)."""
        q = jnp.asarray(q)
        dtype = q.dtype
        nb, size = len(self._bodies), self.body_size
        if not nb:
            return jnp.zeros((0, 0), dtype)
        m, J = self._masses(params, dtype)
        if self.kind == "planar":
            return jnp.diag(jnp.stack([m, m, J], axis=1).astype(dtype).reshape(-1))
        # all bodies at once: G (nb, 3, 4), 4 G^T J' G (nb, 4, 4) as broadcast products
        G = rot.g_matrix(jnp.reshape(q, (nb, size))[:, 3:])
        JG = jnp.sum(J[:, :, :, None] * G[:, None, :, :], axis=2)
        Jp = 4.0 * jnp.sum(G[:, :, :, None] * JG[:, :, None, :], axis=1)
        zeros = jnp.zeros((nb, 3, 4), dtype)
        blocks = jnp.concatenate(
            [jnp.concatenate([m[:, None, None] * jnp.eye(3, dtype=dtype), zeros], axis=2),
             jnp.concatenate([jnp.swapaxes(zeros, 1, 2), Jp.astype(dtype)], axis=2)], axis=1)
        diagonal = np.eye(nb, dtype=bool)[:, None, :, None]
        full = jnp.where(diagonal, blocks[:, :, None, :], jnp.zeros((), dtype))
        return full.reshape(nb * size, nb * size)

    def applied_forces(self, q, q_dot, t=0.0, params=None):
        """The generalised applied forces Q(q, q_dot, t), (n,): gravity, the force elements,
        and for spatial bodies the quadratic-velocity term of their Euler parameters,
        ``8 G_dot^T J' G_dot p`` with ``G_dot = G(p_dot)``."""
        q, q_dot = jnp.asarray(q), jnp.asarray(q_dot)
        dtype = q.dtype
        nb, size = len(self._bodies), self.body_size
        Q = jnp.zeros_like(q)
        if nb:
            m, J = self._masses(params, dtype)
            parts = []
            if self._gravity is not None:
                g = jnp.asarray(self._gravity(params, dtype), dtype)
                parts.append(m[:, None] * g[None, :])
            else:
                parts.append(jnp.zeros((nb, 2 if self.kind == "planar" else 3), dtype))
            if self.kind == "spatial":
                p = jnp.reshape(q, (nb, size))[:, 3:]
                Gd = rot.g_matrix(jnp.reshape(q_dot, (nb, size))[:, 3:])
                w = jnp.sum(Gd * p[:, None, :], axis=2)  # G_dot p, (nb, 3)
                Jw = jnp.sum(J * w[:, None, :], axis=2)
                parts.append(8.0 * jnp.sum(Gd * Jw[:, :, None], axis=1))
            else:
                parts.append(jnp.zeros((nb, 1), dtype))
            Q = jnp.concatenate([jnp.asarray(x, dtype) for x in parts], axis=1).reshape(-1)
        coords = self._body_states(q)
        rates = {id(b): (jnp.zeros_like(coords[id(b)]) if b.is_ground else b.coordinates(q_dot))
                 for b in (self.ground, *self._bodies)}
        for e in self._forces:
            parts = e.fn(tuple(coords[id(b)] for b in e.bodies),
                         tuple(rates[id(b)] for b in e.bodies), q, q_dot, t, params, dtype)
            for b, part in zip(e.bodies, parts, strict=True):
                if not b.is_ground:
                    Q = Q.at[b.slice].add(jnp.asarray(part, dtype))
        return Q

    def energy(self, q, q_dot, params=None):
        """``(T, V)``: the kinetic energy q_dot^T M q_dot / 2 and the potential energy of
        gravity and of the springs (forces given as functions store none)."""
        q, q_dot = jnp.asarray(q), jnp.asarray(q_dot)
        dtype = q.dtype
        T = 0.5 * q_dot @ self.mass_matrix(q, params) @ q_dot
        V = jnp.zeros((), dtype)
        if self._gravity is not None:
            g = self._gravity(params, dtype)
            for b in self._bodies:
                V = V - b.mass(params, dtype) * (g @ q[b.offset:b.offset + g.shape[0]])
        coords = self._body_states(q)
        for e in self._forces:
            if e.potential is not None:
                V = V + e.potential(tuple(coords[id(b)] for b in e.bodies), params, dtype)
        return T, V

    def dynamics(self):
        """The :class:`jaxmb.Dynamics` of this mechanism: its constraints,
        :meth:`mass_matrix` and :meth:`applied_forces` (built once while it is unchanged)."""
        from ..dynamics import Dynamics

        if not self._bodies:
            raise ValueError("the mechanism has no bodies: add some with add_body")
        if self._dynamics is None:
            def mass_matrix(q, params=None):
                return self.mass_matrix(q, params)

            def forces(q, q_dot, t, params=None):
                return self.applied_forces(q, q_dot, t, params)

            self._dynamics = Dynamics(self.constraints, mass_matrix, forces, name=self.name)
        return self._dynamics


def _is_zero(value):
    return not _is_symbolic(value) and not np.any(np.asarray(value, np.float64))


def _inertia(value, kind, name):
    """Resolver of a body's inertia: a scalar (planar), or a (3, 3) matrix from three
    principal moments or a matrix (spatial)."""
    what = f"add_body({name!r}): inertia"
    if kind == "planar":
        return scalar(value, what)
    if _is_symbolic(value) and not isinstance(value, (list, tuple)):
        def resolve(params, dtype):
            J = jnp.asarray(_evaluate(value, params), dtype)
            return jnp.diag(J) if J.shape == (3,) else J

        return resolve
    arr = np.asarray(value, np.float64) if not _is_symbolic(value) else None
    if arr is not None and arr.shape == ():
        arr = np.full(3, float(arr))
    if arr is not None and arr.shape == (3,):
        return lambda params, dtype: np.diag(np.asarray(arr, dtype))
    if arr is not None and arr.shape == (3, 3):
        if not np.allclose(arr, arr.T):
            raise ValueError(f"{what} must be symmetric, got {arr}")
        return lambda params, dtype: np.asarray(arr, dtype)
    resolve = vector(value, 3, what)
    return lambda params, dtype: jnp.diag(resolve(params, dtype))


def _orientation_guess(p, A):
    if p is not None and A is not None:
        raise ValueError("give the orientation as p or as A, not both")
    if A is not None:
        A = np.asarray(A, dtype=np.float64)
        if A.shape != (3, 3):
            raise ValueError(f"A must be a 3x3 rotation matrix, got shape {A.shape}")
        return np.asarray(rot.matrix_to_euler_parameters(A), dtype=np.float64)
    if p is None:
        return np.array([1.0, 0.0, 0.0, 0.0])
    p = np.asarray(p, dtype=np.float64)
    if p.shape != (4,) or not np.linalg.norm(p) > 0:
        raise ValueError(f"p must be 4 Euler parameters [e0, e1, e2, e3] (scalar first), not "
                         f"all zero, got {p}")
    return p / np.linalg.norm(p)



# --------------------------------------------------------------------------------------------
# force elements shared by the planar and spatial builders (generalised forces by autodiff:
# a force F at a point P(q) does the virtual work F . dP, so its generalised force is
# (dP/dq)^T F, one vjp of the point function)


def point_force(kind, point_fn, size, body, f, s):
    """A force ``f`` (global components, ``size`` of them) at the body-fixed point ``s``."""
    check_bodies("force", kind, body)
    if body.is_ground:
        raise ValueError("force acts on a moving body; the ground does not move")
    g = applied_function(f, "force")
    rs = vector(s, size, "force: s")

    def fn(coords, rates, q, q_dot, t, params, dtype):
        (qb,) = coords
        F = jnp.asarray(g(q, q_dot, t, params), dtype)
        if F.shape != (size,):
            raise ValueError(f"force on {body.name!r} must have shape ({size},), got {F.shape}")
        s_ = rs(params, dtype)
        return (jax.vjp(lambda x: point_fn(x, s_), qb)[1](F)[0],)

    return ForceElement(label("force", body), (body,), fn, None, kind, ((body, rs),))


def body_torque(kind, torque_of, shape, body, tau):
    """A torque ``tau`` on a body; ``torque_of(qb, tau)`` gives its generalised force."""
    check_bodies("torque", kind, body)
    if body.is_ground:
        raise ValueError("torque acts on a moving body; the ground does not move")
    g = applied_function(tau, "torque")

    def fn(coords, rates, q, q_dot, t, params, dtype):
        (qb,) = coords
        T = jnp.asarray(g(q, q_dot, t, params), dtype)
        if T.shape != shape:
            raise ValueError(f"torque on {body.name!r} must have shape {shape}, got {T.shape}")
        return (torque_of(qb, T),)

    return ForceElement(label("torque", body), (body,), fn, None, kind)


def spring_damper(kind, point_fn, size, body_i, body_j, s_i, s_j, stiffness, damping, length,
                  actuator):
    """A translational spring-damper-actuator between P_i and P_j: along the line between the
    points, tension ``stiffness (l - length) + damping l_dot + actuator`` pulls them together
    (a negative actuator force pushes them apart)."""
    check_bodies("spring_damper", kind, body_i, body_j)
    ri, rj = vector(s_i, size, "spring_damper: s_i"), vector(s_j, size, "spring_damper: s_j")
    k, c, l0 = (scalar(v, f"spring_damper: {n}") for v, n in
                ((stiffness, "stiffness"), (damping, "damping"), (length, "length")))
    fa = applied_function(actuator, "spring_damper: actuator")

    def length_of(qi, qj, params, dtype):
        d = point_fn(qj, rj(params, dtype)) - point_fn(qi, ri(params, dtype))
        return jnp.sqrt(d @ d)

    def fn(coords, rates, q, q_dot, t, params, dtype):
        (qi, qj), (vi, vj) = coords, rates
        ell, (gi, gj) = jax.value_and_grad(lambda a, b: length_of(a, b, params, dtype),
                                           argnums=(0, 1))(qi, qj)
        tension = (k(params, dtype) * (ell - l0(params, dtype))
                   + c(params, dtype) * (gi @ vi + gj @ vj)
                   + jnp.asarray(fa(q, q_dot, t, params), dtype))
        return -tension * gi, -tension * gj

    def potential(coords, params, dtype):
        stretch = length_of(*coords, params, dtype) - l0(params, dtype)
        return 0.5 * k(params, dtype) * stretch * stretch

    return ForceElement(label("spring_damper", body_i, body_j), (body_i, body_j), fn, potential,
                        kind, ((body_i, ri), (body_j, rj)))
