"""Ready models: each function returns a :class:`Model`.

A ``Model`` bundles a mechanism's :class:`jaxmb.Constraints`, a sensible initial guess, the
names of its coordinates (in order) and its parameters::

    m = jaxmb.models.seed_task4()
    sol = jaxmb.solve(m.constraints, m.q0, params=m.params)
"""

from ._model import Model as Model
from ._seed import seed_task3 as seed_task3
from ._seed import seed_task4 as seed_task4

__all__ = ["Model", "seed_task3", "seed_task4"]
