"""Bodies, joints, parameter expressions and the :class:`Mechanism` that assembles them."""

from __future__ import annotations

import inspect
import numbers
from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from .. import rotations as rot
from ..constraints import Constraints, degrees_of_freedom

__all__ = ["Body", "Joint", "Mechanism", "Param", "param"]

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
    return lambda params, dtype: jnp.asarray(arr, dtype)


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
    return lambda params, dtype: jnp.asarray(arr, dtype)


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
    """

    __slots__ = ("name", "kind", "offset", "size", "_mechanism")

    def __init__(self, name, kind, offset, size, mechanism):
        self.name = name
        self.kind = kind
        self.offset = offset
        self.size = size
        self._mechanism = mechanism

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
        :class:`Frame` (spatial: coordinates and rotation matrix).
      equation_names: a short name per equation (``"x"``, ``"y"``, ``"driver"``...).
      kind: ``"planar"`` or ``"spatial"``: the kind of bodies it needs.
    """

    name: str
    bodies: tuple
    n_eq: int
    fn: Callable
    equation_names: tuple
    kind: str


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
        res = jaxmb.kinematic_analysis(cons, mech.initial_guess(), times,
                                       {"crank": 0.2, "rod": 0.5, "omega": 2.0})
    """

    def __init__(self, kind: str = "planar", name: str = "mechanism",
                 name_format: str = "{coord}_{body}"):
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
        self._guess: dict[str, np.ndarray] = {}
        self._constraints = None
        self.ground = Body("ground", kind, None, 0, self)

    # -- building -----------------------------------------------------------------------------

    @property
    def body_size(self) -> int:
        return 3 if self.kind == "planar" else 7

    @property
    def coordinate_labels(self) -> tuple[str, ...]:
        return PLANAR_COORDS if self.kind == "planar" else SPATIAL_COORDS

    def add_body(self, name: str, *, x=0.0, y=0.0, z=0.0, theta=0.0, p=None, A=None) -> Body:
        """Add a moving body and its initial guess; returns its :class:`Body` handle.

        Planar bodies take ``x, y, theta``; spatial bodies ``x, y, z`` and an orientation:
        Euler parameters ``p = [e0, e1, e2, e3]`` (scalar first; normalised here) or a rotation
        matrix ``A`` (body to global), default the identity. The guess only seeds
        :meth:`initial_guess`; it need not satisfy the constraints.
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
        body = Body(name, self.kind, len(self._bodies) * self.body_size, self.body_size, self)
        self._bodies.append(body)
        self._guess[name] = guess
        self._constraints = None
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

    def add(self, *joints: Joint) -> Mechanism:
        """Add joints and drivers (from :mod:`jaxmb.mechanisms.planar` / ``.spatial``).
        Returns the mechanism, so calls chain."""
        for j in joints:
            if not isinstance(j, Joint):
                raise TypeError(f"Mechanism.add takes joints from jaxmb.mechanisms.planar / "
                                f".spatial, got {type(j).__name__}")
            if j.kind != self.kind:
                raise ValueError(f"{j.name} is a {j.kind} joint; this mechanism is {self.kind}")
            for b in j.bodies:
                if b._mechanism is not self:
                    raise ValueError(f"{j.name}: body {b.name!r} belongs to another mechanism")
            self._joints.append(j)
        self._constraints = None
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
        ground = self.ground

        def fn(q, t, params=None):
            q = jnp.asarray(q)
            if q.shape != (n,):
                raise ValueError(f"q must have shape ({n},) for this mechanism ({len(bodies)} "
                                 f"bodies), got shape {q.shape}")
            dtype = q.dtype
            # Each body's state once per evaluation: its coordinates, and for spatial bodies a
            # Frame holding its rotation matrix too, shared by all of its joints.
            state = {id(b): b.coordinates(q) for b in (ground, *bodies)}
            if spatial:
                state = {k: as_frame(v) for k, v in state.items()}
            rows = [j.fn(tuple(state[id(b)] for b in j.bodies), t, params, dtype)
                    for j in joints]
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

    def to_model(self, params=None, q0=None, description: str | None = None):
        """A :class:`jaxmb.models.Model` of this mechanism (constraints, q0, names, params).

        ``q0`` defaults to :meth:`initial_guess`.
        """
        from ..models._model import Model

        q0 = self.initial_guess() if q0 is None else np.asarray(q0, dtype=np.float64)
        if q0.shape != (self.n,):
            raise ValueError(f"q0 must have shape ({self.n},), got {q0.shape}")
        desc = description if description is not None else (
            f"{self.kind} mechanism {self.name}: {len(self._bodies)} bodies, "
            f"{len(self._joints)} joints and drivers")
        return Model(self.constraints, q0, self.coordinate_names, params, desc)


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

