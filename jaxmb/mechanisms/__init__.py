"""Building blocks for mechanisms: bodies, joints and drivers that produce C(q, t, params).

A :class:`Mechanism` holds bodies (planar: ``x, y, theta``; spatial: ``x, y, z`` and Euler
parameters ``e0, e1, e2, e3``, scalar first) and the joints between them, made by the functions
of :mod:`jaxmb.mechanisms.planar` and :mod:`jaxmb.mechanisms.spatial`. It assembles them into
one :class:`jaxmb.Constraints`, names the coordinates and equations, counts the degrees of
freedom, stacks an initial guess and makes a :class:`jaxmb.models.Model`::

    from jaxmb.mechanisms import Mechanism, param, planar

    mech = Mechanism("planar")
    link = mech.add_body("link", x=0.5, theta=0.0)           # a pendulum of length L
    mech.add(planar.revolute(mech.ground, link, (0, 0), (-param("L") / 2, 0)),
             planar.angle_driver(link, lambda t: 2.0 * t))
    res = jaxmb.kinematic_analysis(mech.constraints, mech.initial_guess(), times, {"L": 1.0})

Geometry (points, axes, lengths) may be numbers or :func:`param` expressions read from
``params`` when the equations are evaluated, so results can be differentiated with respect to
them; drivers are numbers or functions ``f(t)`` / ``f(t, params)``.
"""

from . import planar as planar
from . import spatial as spatial
from ._assembly import Body as Body
from ._assembly import Joint as Joint
from ._assembly import Mechanism as Mechanism
from ._assembly import Param as Param
from ._assembly import geometric_joint as geometric_joint
from ._assembly import param as param

__all__ = ["Body", "Joint", "Mechanism", "Param", "geometric_joint", "param", "planar",
           "spatial"]
