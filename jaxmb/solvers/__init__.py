"""The step solvers behind one interface, and the one function that picks among them.

Every linear system of Newton's method, C_q x = b for a chunk of lanes, goes through a
:class:`StepSolver` (see ``_base.py`` for the interface and the shared notions of scaling and
singularity). :func:`select` builds the one to use from what is static: the shapes, the
structural pattern of C_q read from the program of C, and how the constraints differentiate.
``solve``, ``solve_batch`` (traced or not), ``kinematic_analysis`` and the dynamics all call
it.

| solver | for | name |
| --- | --- | --- |
| `LeastSquares` | non-square systems: least squares or minimum norm (SVD) | "lstsq" |
| `MinimumNorm` | m <= n, independent rows: minimum norm (normal equations) | "normal" |
| `Banded` | C_q banded after reordering (chains of bodies), n >= 16 | "band" |
| `BlockTriangular` | C_q block triangular with small blocks (mechanisms) | "btf" |
| `SmallDense` | square n <= 4 without such structure | "gauss" |
| `DenseLU` | everything else | "lu" |

Beside them, for the dynamics: :func:`spd_solve` (symmetric positive definite systems, as
C_q C_q^T) and :func:`saddle_solve` ([M C_q^T; C_q 0]), unrolled Cholesky factorisations;
for redundant constraints, :func:`augmented_lagrangian_solve` (the saddle system) and
:func:`damped_minimum_norm` (the projections), which need no rank decision.

To add a solver: write a :class:`StepSolver` subclass (``linearize`` and ``solve``) and add
one line to :func:`select`'s list of candidates.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from .._compile import abstract_key, abstract_values, per_function
from ..constraints import Constraints
from ._band import MIN_N as BAND_MIN_N
from ._band import Banded
from ._base import Linearization as Linearization
from ._base import StepSolver as StepSolver
from ._blocks import MAX_BLOCK as BTF_MAX_BLOCK
from ._blocks import MAX_N as BTF_MAX_N
from ._blocks import BlockTriangular
from ._dense import DenseLU, SmallDense
from ._dense import dense_linearization as dense_linearization
from ._dense import lu_apply as lu_apply
from ._dense import lu_factor as lu_factor
from ._dense import lu_solve as lu_solve
from ._dense import rcond as rcond
from ._lstsq import LeastSquares, MinimumNorm
from ._lstsq import damped_minimum_norm as damped_minimum_norm
from ._ordering import band_order, block_triangular, structural_rank
from ._pattern import jacobian_pattern, pattern_of_program
from ._spd import augmented_lagrangian_solve as augmented_lagrangian_solve
from ._spd import saddle_solve as saddle_solve
from ._spd import spd_solve as spd_solve

__all__ = ["LINEAR_SOLVERS", "Banded", "BlockTriangular", "DenseLU", "LeastSquares",
           "Linearization", "MinimumNorm", "SmallDense", "StepSolver", "Structure",
           "augmented_lagrangian_solve", "check_name", "damped_minimum_norm",
           "dense_linearization",
           "jacobian_pattern", "lu_apply",
           "lu_factor", "lu_solve", "program", "rcond", "saddle_solve", "select", "spd_solve",
           "structure"]

LINEAR_SOLVERS = ("auto", "lu", "gauss", "band", "btf", "lstsq", "normal")


def _identity(cons):
    """What the caches below are kept by: the user's function, and the Jacobian mode."""
    return cons.fn, cons.jacobian


class Structure:
    """What the solvers are built from: the shapes, C_q's structural pattern (an (m, n) bool
    array) and its band and block triangular orderings, each computed when first asked for."""

    def __init__(self, pattern):
        self.pattern = np.asarray(pattern, bool)
        self.m, self.n = self.pattern.shape

    @functools.cached_property
    def pairs(self) -> tuple:
        return tuple((int(i), int(j)) for i, j in zip(*np.nonzero(self.pattern), strict=True))

    @functools.cached_property
    def band(self):
        return band_order(self.pattern)

    @functools.cached_property
    def blocks(self):
        return block_triangular(self.pattern)

    @functools.cached_property
    def rank(self) -> int:
        """The structural rank: no values give C_q a larger one."""
        return structural_rank(self.pattern)


def structure(cons: Constraints, q, t, params) -> Structure:
    """The :class:`Structure` of C_q, read from the program of C at the shapes and dtypes of
    ``q``, ``t`` and ``params`` (which may be tracers); cached per function and shapes."""
    return _structure(cons, *abstract_key((q, t, params)))


def program(cons: Constraints, q, t, params):
    """The ClosedJaxpr of C at the shapes and dtypes of ``q``, ``t`` and ``params``, traced
    once per function and shapes: what :func:`select`, :func:`structure` and the kernel's
    checks read."""
    return _program(cons, *abstract_key((q, t, params)))


@per_function(_identity)
def _program(cons, tree, avals):
    """The jaxpr of C at these shapes and dtypes: one trace gives m and the pattern."""
    q, t, params = abstract_values(tree, avals)
    return jax.make_jaxpr(lambda q_, t_, p_: cons._direct(q_, t_, p_))(q, t, params)


@per_function(_identity)
def _structure(cons, tree, avals):
    return Structure(pattern_of_program(_program(cons, tree, avals)))


def _banded(s: Structure, mode, forced):
    """Banded steps: where the band pays (square n >= 16 and (kl + 1)(kl + ku + 1) <= 2n, as
    measured against LAPACK's dense LU on the CPU: 2.5 ns per entry and lane), or any band when
    asked for."""
    band = s.band
    if band is None or not (forced or (s.n >= BAND_MIN_N and band.cost <= 2 * s.n)):
        return None
    return Banded(s.m, s.n, s.pairs, band, mode)


def _blocks(s: Structure, mode, forced):
    """Block steps: blocks of at most 8 in at most 32 coordinates (unrolled code) and, unless
    asked for, more than one block (one dense block is the plain elimination's job)."""
    blocks = s.blocks
    if blocks is None or blocks.largest > BTF_MAX_BLOCK:
        return None
    if not forced and (len(blocks.blocks) < 2 or blocks.n > BTF_MAX_N):
        return None
    return BlockTriangular(s.m, s.n, blocks, mode)


def _small(s, mode, forced):
    """Unrolled elimination of the whole matrix: n <= 4 (compile time grows as n^3)."""
    return SmallDense(s.m, s.n, mode) if s.n <= SmallDense.MAX_N else None


# the candidates for square systems, in the order "auto" tries them; DenseLU ends the list
_SQUARE = (("band", _banded), ("btf", _blocks), ("gauss", _small))


def select(cons: Constraints, q, t, params, linear_solver: str = "auto", *,
           per_matrix: bool = False, redundant: bool = False) -> StepSolver:
    """The step solver for C(q, t, params) = 0: the one function that decides.

    ``q``, ``t`` and ``params`` give shapes and dtypes only (they may be tracers).
    ``linear_solver``: "auto" (non-square: :class:`LeastSquares`; square: banded steps where
    the band pays, else block steps where the blocks do, else unrolled elimination for n <= 4,
    else :class:`DenseLU`), or a name from :data:`LINEAR_SOLVERS` to ask for one. A structured
    solver asked for where the structure does not allow it (no band, a block above 8, "gauss"
    for n > 4) gives :class:`DenseLU`; "normal" (:class:`MinimumNorm`) for m > n gives
    :class:`LeastSquares`. ``per_matrix``: LAPACK one matrix per call (for
    sharded CPU runs). ``redundant`` with "normal": damped minimum-norm steps
    (:class:`MinimumNorm` with ``damped=True``) for any m and n.
    """
    check_name(linear_solver)
    # cached: tracing C for its shape costs a solve_batch call 1-20 ms
    return _select(cons, *abstract_key((q, t, params)), linear_solver, per_matrix,
                   redundant and linear_solver == "normal")


def check_name(linear_solver: str) -> None:
    """A ValueError unless ``linear_solver`` is one of :data:`LINEAR_SOLVERS`."""
    if linear_solver not in LINEAR_SOLVERS:
        raise ValueError(f"linear_solver must be one of {LINEAR_SOLVERS}, got "
                         f"{linear_solver!r}")


@per_function(_identity)
def _select(cons, tree, avals, linear_solver, per_matrix, damped):
    n = avals[0][0][-1]
    m = _program(cons, tree, avals).out_avals[0].shape[0]
    mode = cons._jacobian_mode(m, n)
    if damped:
        return MinimumNorm(m, n, mode, damped=True)
    if linear_solver == "normal" and m <= n:
        return MinimumNorm(m, n, mode)
    if m != n or linear_solver in ("lstsq", "normal"):
        if linear_solver not in ("auto", "lstsq", "normal"):
            raise ValueError(f"linear_solver={linear_solver!r} needs a square system, got "
                             f"m={m} equations for n={n} coordinates: use 'auto', 'lstsq' or "
                             f"'normal'")
        return LeastSquares(m, n, mode)
    if linear_solver != "lu" and n > 0:
        s = _structure(cons, tree, avals)
        for name, build in _SQUARE:
            if linear_solver in ("auto", name):
                solver = build(s, mode, linear_solver == name)
                if solver is not None:
                    return solver
    return DenseLU(m, n, mode, per_matrix)
