"""The statuses of the dynamics: :class:`DynamicsStatus`, apart from the module that computes them
so that the integrator (``_integrate``) reports them too."""

from __future__ import annotations

import enum

__all__ = ["DynamicsStatus"]


class DynamicsStatus(enum.IntEnum):
    """Outcome of a dynamics computation. ``DynamicsStatus(code).message`` says what to do."""

    OK = 0
    REDUNDANT = 1
    SINGULAR = 2
    NONFINITE = 3
    INCONSISTENT = 4
    NOT_ASSEMBLED = 5
    STEP_SIZE_UNDERFLOW = 6
    MAX_STEPS = 7
    PROJECTION_FAILED = 8
    NEWTON_FAILED = 9

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    DynamicsStatus.OK: "ok.",
    DynamicsStatus.REDUNDANT: (
        "C_q has dependent rows (redundant constraints): the accelerations are determined, "
        "but the multipliers are not; lam is the one of minimum norm."),
    DynamicsStatus.SINGULAR: (
        "the saddle system [M C_q^T; C_q 0] is singular: M is singular on the tangent space "
        "of the constraints (a coordinate without mass or inertia that no constraint fixes), "
        "or the constraints are inconsistent there, or M is not positive semidefinite as a "
        "mass matrix must be; for redundant constraints pass redundant=True."),
    DynamicsStatus.NONFINITE: (
        "a NaN or inf in the state, M, the forces or C: check q0, q_dot0 and params (a NaN "
        "parameter, a force that blows up)."),
    DynamicsStatus.INCONSISTENT: (
        "these accelerations are not what any multipliers give: a coordinate the constraints "
        "leave free would need a force (drive it, or pass the accelerations forward_"
        "accelerations gives)."),
    DynamicsStatus.NOT_ASSEMBLED: (
        "the position solve for C = 0 did not converge from q0 (see jaxmb.solve): give a "
        "guess nearer to an assembled configuration."),
    DynamicsStatus.STEP_SIZE_UNDERFLOW: (
        "the step size fell below the resolution of t: the motion became singular or "
        "stiff there (a lock, an impact-like force); see the status of the last time "
        "reached, or loosen rtol."),
    DynamicsStatus.MAX_STEPS: (
        "max_steps steps were not enough to reach the last time: raise max_steps, loosen "
        "rtol, or split the run; a stiff model (stiff springs or dampers, where the explicit "
        "method='dopri5' takes tiny steps however loose rtol is) needs "
        "method='generalized-alpha'."),
    DynamicsStatus.PROJECTION_FAILED: (
        "projecting the state back onto C = 0 did not converge: the mechanism is near a "
        "singular configuration, or the step left the constraints too far (tighten rtol)."),
    DynamicsStatus.NEWTON_FAILED: (
        "the implicit method's Newton iterations did not converge however small the step: "
        "the Jacobian of the equations of motion is singular there (a singular configuration, "
        "redundant constraints, a coordinate without mass), or a force is not smooth."),
}
