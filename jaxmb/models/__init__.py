"""Ready models: each function returns a :class:`Model`.

A ``Model`` bundles a mechanism's :class:`jaxmb.Constraints`, a sensible initial guess, the
names of its coordinates (in order) and its parameters::

    m = jaxmb.models.seed_task4()
    sol = jaxmb.solve(m.constraints, m.q0, params=m.params)
"""

from ._andrews import andrews_squeezer as andrews_squeezer
from ._andrews import andrews_squeezer_reference as andrews_squeezer_reference
from ._built import four_bar_built as four_bar_built
from ._built import four_bar_mechanism as four_bar_mechanism
from ._built import slider_crank_built as slider_crank_built
from ._built import slider_crank_mechanism as slider_crank_mechanism
from ._built import spatial_slider_crank as spatial_slider_crank
from ._built import spatial_slider_crank_closed_form as spatial_slider_crank_closed_form
from ._built import spatial_slider_crank_mechanism as spatial_slider_crank_mechanism
from ._dynamic import double_pendulum as double_pendulum
from ._dynamic import heavy_top as heavy_top
from ._dynamic import heavy_top_precession as heavy_top_precession
from ._dynamic import pendulum as pendulum
from ._dynamic import slider_crank_dynamics as slider_crank_dynamics
from ._iftomm import bricard as bricard
from ._iftomm import flyball_governor as flyball_governor
from ._iftomm import n_four_bar as n_four_bar
from ._iftomm import n_four_bar_reference as n_four_bar_reference
from ._model import Model as Model
from ._planar import closed_chain as closed_chain
from ._planar import four_bar as four_bar
from ._planar import four_bar_closed_form as four_bar_closed_form
from ._planar import slider_crank as slider_crank
from ._planar import slider_crank_closed_form as slider_crank_closed_form
from ._seed import seed_task3 as seed_task3
from ._seed import seed_task3_closed_form as seed_task3_closed_form
from ._seed import seed_task4 as seed_task4

__all__ = [
    "Model",
    "andrews_squeezer",
    "andrews_squeezer_reference",
    "bricard",
    "closed_chain",
    "double_pendulum",
    "flyball_governor",
    "four_bar",
    "four_bar_built",
    "four_bar_closed_form",
    "four_bar_mechanism",
    "heavy_top",
    "heavy_top_precession",
    "n_four_bar",
    "n_four_bar_reference",
    "pendulum",
    "seed_task3",
    "seed_task3_closed_form",
    "seed_task4",
    "slider_crank",
    "slider_crank_built",
    "slider_crank_closed_form",
    "slider_crank_dynamics",
    "slider_crank_mechanism",
    "spatial_slider_crank",
    "spatial_slider_crank_closed_form",
    "spatial_slider_crank_mechanism",
]
