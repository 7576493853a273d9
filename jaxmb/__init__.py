"""jaxmb: an autodiff-based constraint engine for multibody kinematics, in JAX.

Write the constraint equations C(q, t) of a mechanism as one pure JAX function; jaxmb derives
every term of kinematic analysis from it and solves positions with a jit-compiled, vmappable
Newton-Raphson over batches of initial guesses.
"""

from . import mechanisms as mechanisms
from . import models as models
from . import rotations as rotations
from ._compile import clear_caches as clear_caches
from ._compile import enable_compilation_cache as enable_compilation_cache
from ._status import DynamicsStatus as DynamicsStatus
from .constraints import Constraints as Constraints
from .constraints import degrees_of_freedom as degrees_of_freedom
from .dynamics import Accelerations as Accelerations
from .dynamics import Dopri5 as Dopri5
from .dynamics import Dynamics as Dynamics
from .dynamics import GeneralizedAlpha as GeneralizedAlpha
from .dynamics import InitialState as InitialState
from .dynamics import Reactions as Reactions
from .dynamics import Simulation as Simulation
from .dynamics import consistent_initial_state as consistent_initial_state
from .dynamics import forward_accelerations as forward_accelerations
from .dynamics import inverse_dynamics as inverse_dynamics
from .dynamics import simulate as simulate
from .dynamics import simulate_batch as simulate_batch
from .kinematics import KinematicAnalysis as KinematicAnalysis
from .kinematics import accelerations as accelerations
from .kinematics import kinematic_analysis as kinematic_analysis
from .kinematics import kinematic_analysis_batch as kinematic_analysis_batch
from .kinematics import velocities as velocities
from .newton import Solution as Solution
from .newton import Status as Status
from .newton import default_tolerances as default_tolerances
from .newton import solve as solve
from .newton import solve_batch as solve_batch
from .newton import unique_solutions as unique_solutions

__version__ = "0.1.0"

__all__ = [
    "Accelerations",
    "Constraints",
    "Dopri5",
    "Dynamics",
    "DynamicsStatus",
    "GeneralizedAlpha",
    "InitialState",
    "KinematicAnalysis",
    "Reactions",
    "Simulation",
    "Solution",
    "Status",
    "accelerations",
    "clear_caches",
    "consistent_initial_state",
    "default_tolerances",
    "degrees_of_freedom",
    "enable_compilation_cache",
    "forward_accelerations",
    "inverse_dynamics",
    "kinematic_analysis",
    "kinematic_analysis_batch",
    "mechanisms",
    "models",
    "rotations",
    "simulate",
    "simulate_batch",
    "solve",
    "solve_batch",
    "unique_solutions",
    "velocities",
]
