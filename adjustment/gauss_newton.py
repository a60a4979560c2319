"""The Gauss-Newton loop shared by intersection, resection and relative orientation.

Each solver keeps its own parameterisation: it supplies ``linearize`` (the Jacobian and
residual at the current state) and ``update`` (the retraction: apply a step to the state
and say how large it was against which tolerance). This module only iterates::

    J, r = linearize(state, k)            r = observed - modelled, J = d modelled / d x
    N = J' W J,   dx = N^-1 J' W r         W = diag(weights), or I when weights is None
    state, step, tol = update(state, dx, k)
    stop when step < tol

and raises :class:`DegenerateGeometry` with the caller's code and wording when N is
singular, ``not_converged`` after ``max_iter`` steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .errors import DegenerateGeometry


@dataclass(frozen=True)
class GaussNewtonResult:
    """What :func:`gauss_newton` ends with.

    Attributes
    ----------
    state : the caller's state after the last update.
    iterations : steps taken (1-based count).
    converged : step < tol at the last step (always True unless ``raise_not_converged=False``).
    step : the size of the last update, in the caller's units (``update`` defines it).
    normal : (u, u) J'WJ of the last step, i.e. at the state *before* the last update
        (solvers that report a covariance re-linearise at ``state``); None if no step was taken.
    """

    state: Any
    iterations: int
    converged: bool
    step: float
    normal: np.ndarray


def gauss_newton(linearize: Callable, update: Callable, state, max_iter: int, *, weights=None,
                 singular_code: str = "singular_normal", singular_reason: str = "the normal matrix J'WJ is singular",
                 require_finite: bool = False, step_unit: str = "", raise_not_converged: bool = True
                 ) -> GaussNewtonResult:
    """Iterate ``state <- update(state, (J'WJ)^-1 J'W r)`` until the update is negligible.

    Parameters
    ----------
    linearize : ``(state, iteration) -> (J, r)``: J (m, u) the Jacobian of the model, r (m,)
        observed minus modelled. It may raise (e.g. a point behind the camera at step k).
    update : ``(state, dx, iteration) -> (state, step, tol)``: apply dx (u,) to the state;
        ``step`` and ``tol`` (same units) decide convergence, ``step < tol``. It may raise.
    state : the start.
    max_iter : most steps (an int >= 1; with fewer, ``not_converged`` at once).
    weights : None (unit weights) or (m,) the diagonal of W, 1 / sigma^2.
    singular_code, singular_reason : the DegenerateGeometry raised when ``np.linalg.solve``
        finds N singular.
    require_finite : also raise it when dx has a NaN or inf (a numerically singular N).
    step_unit : appended to the step size in the ``not_converged`` message, e.g. "m", "rad".
    raise_not_converged : False returns ``converged=False`` instead of raising.

    Returns
    -------
    GaussNewtonResult

    Raises
    ------
    DegenerateGeometry(singular_code, singular_reason); DegenerateGeometry('not_converged',
    "Gauss-Newton did not converge in {max_iter} steps; the last update was {step:.3g} {unit}");
    and whatever ``linearize`` or ``update`` raise.
    """
    step = np.inf
    iteration = 0
    N = None
    for iteration in range(1, max_iter + 1):
        J, r = linearize(state, iteration)
        JtW = J.T if weights is None else J.T * weights
        N = JtW @ J
        try:
            dx = np.linalg.solve(N, JtW @ r)
        except np.linalg.LinAlgError:
            raise DegenerateGeometry(singular_code, singular_reason) from None
        if require_finite and not np.all(np.isfinite(dx)):
            raise DegenerateGeometry(singular_code, singular_reason)
        state, step, tol = update(state, dx, iteration)
        if step < tol:
            return GaussNewtonResult(state=state, iterations=iteration, converged=True, step=step, normal=N)
    if raise_not_converged:
        unit = f" {step_unit}" if step_unit else ""
        raise DegenerateGeometry("not_converged", f"Gauss-Newton did not converge in {max_iter} steps; "
                                                  f"the last update was {step:.3g}{unit}")
    return GaussNewtonResult(state=state, iterations=iteration, converged=False, step=step, normal=N)
