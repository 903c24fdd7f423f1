"""Nonlinear least squares for the calibration: Levenberg-Marquardt on JAX Jacobians, with the checks a user needs
to trust an estimate: whether the residuals determine every unknown (observability) and how well (standard errors).

A problem with fewer equations than unknowns, or whose Jacobian has a direction it does not see, has a whole family
of minima; a solver still stops at one of them with a small loss. `levenberg_marquardt` therefore looks at the
Jacobian at the start and refuses such a problem (`Underdetermined`) with the unknowns it cannot tell apart.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

# Standard errors and rank decisions at 1e-5 need float64 (as the kinematics do, pipeline/robot.py).
jax.config.update("jax_enable_x64", True)

MAX_CONDITION = 1e5
"""A Jacobian (its columns scaled to unit length) whose condition number exceeds this is taken as rank deficient: a
direction of the unknowns moves the residuals 1e5 times less than another. Generous: the lab's 10-capture keypoint
dataset gives 3-5 in each step, the four keypoints of one capture in one camera 24."""


class Underdetermined(ValueError):
    """The residuals do not determine every unknown; the message says which and how many equations there are."""

    def __init__(self, message: str, observability: Observability | None = None) -> None:
        super().__init__(message)
        self.observability = observability


@dataclass(frozen=True, eq=False)
class Observability:
    """How well a problem's Jacobian determines its unknowns."""

    unknowns: tuple[str, ...]
    equations: int
    rank: int  # numerical rank of the column-scaled Jacobian
    condition: float  # its condition number (inf when rank deficient)
    weakest: tuple[str, ...]  # the unknowns the least determined direction moves most, largest first

    @property
    def determined(self) -> bool:
        return self.equations >= len(self.unknowns) and self.rank == len(self.unknowns)

    def problem(self) -> str | None:
        """None when every unknown is determined, else what is wrong (a sentence, without advice)."""
        n = len(self.unknowns)
        if self.equations < n:
            return f"{self.equations} equations for {n} unknowns ({', '.join(self.unknowns)})"
        if self.rank < n:
            how = "not at all" if not np.isfinite(self.condition) else f"condition number {self.condition:.3g}"
            return (
                f"{self.equations} equations determine only {self.rank} of {n} unknowns ({how}): the keypoints do "
                f"not tell {' and '.join(self.weakest)} apart from the others"
            )
        return None


def observability(jacobian: np.ndarray, unknowns: Sequence[str], max_condition: float = MAX_CONDITION) -> Observability:
    """The rank and condition number of `jacobian` (M, N) with its columns scaled to unit length (so that metres
    and radians compare), and the unknowns along its weakest right singular vector."""
    J = np.asarray(jacobian, np.float64)
    m, n = J.shape
    norms = np.linalg.norm(J, axis=0)
    if m == 0 or not np.all(np.isfinite(J)):
        return Observability(tuple(unknowns), m, 0, float("inf"), tuple(unknowns))
    scaled = J / np.where(norms > 0, norms, 1.0)
    _, s, Vt = np.linalg.svd(scaled, full_matrices=True)
    s = np.r_[s, np.zeros(n - len(s))]
    condition = float(s[0] / s[-1]) if s[-1] > 0 else float("inf")
    rank = int(np.sum(s > s[0] / max_condition)) if s[0] > 0 else 0
    weakest_direction = np.abs(Vt[-1])
    order = np.argsort(-weakest_direction)
    # The unknowns that make up most of the weakest direction (in order, until 90 % of its length).
    share = np.cumsum(weakest_direction[order] ** 2)
    weakest = tuple(unknowns[i] for i in order[: int(np.searchsorted(share, 0.9)) + 1])
    return Observability(tuple(unknowns), m, rank, condition, weakest)


@dataclass(frozen=True, eq=False)
class Solve:
    """One minimisation: the estimate, how it got there and how well the residuals determine it."""

    x: np.ndarray
    loss_history: list[float]  # the loss after each accepted iteration, the initial one first
    iterations: int
    converged: bool
    time_s: float
    gradient_norm: float  # |grad loss| at the estimate
    observability: Observability | None = None  # at the start; None when the solve was given no unknowns' names
    standard_errors: np.ndarray | None = None  # (N,) one sigma of each unknown; None with as many equations as unknowns
    residual_sigma: float = float("nan")  # the residuals' standard deviation sqrt(loss / (M - N))


def standard_errors(jacobian: np.ndarray, loss: float) -> tuple[np.ndarray | None, float]:
    """((N,) standard errors, residual sigma) of a least-squares estimate: sigma^2 (J^T J)^-1 with sigma^2 estimated
    from the final loss over M - N degrees of freedom (None, nan when there are none)."""
    J = np.asarray(jacobian, np.float64)
    m, n = J.shape
    if m <= n:
        return None, float("nan")
    sigma2 = float(loss) / (m - n)
    covariance = sigma2 * np.linalg.pinv(J.T @ J)
    return np.sqrt(np.maximum(np.diag(covariance), 0.0)), float(np.sqrt(sigma2))


def levenberg_marquardt(
    residuals: Callable[[jnp.ndarray], jnp.ndarray],
    x0: np.ndarray,
    max_iterations: int = 100,
    tolerance: float = 1e-12,
    on_iteration: Callable[[int, float], None] | None = None,
    unknowns: Sequence[str] | None = None,
) -> Solve:
    """Minimise sum(residuals(x)^2) with Marquardt-scaled damping; the Jacobian is JAX's (forward mode). A host
    loop, so that each accepted iteration's loss reaches `on_iteration` (the GUI's progress) and the history.

    With `unknowns` (a name per element of x), a problem whose Jacobian at x0 does not determine them raises
    Underdetermined before any step, and the Solve carries the observability and the standard errors.
    Converged when an accepted step lowers the loss by less than `tolerance` relative, or the step is below 1e-12.
    """
    t0 = time.perf_counter()
    f = jax.jit(residuals)
    jac = jax.jit(jax.jacfwd(residuals))
    x = jnp.asarray(x0, jnp.float64)
    r = f(x)
    seen = None
    if unknowns is not None:
        if len(unknowns) != len(x):
            raise ValueError(f"levenberg_marquardt: {len(unknowns)} names for {len(x)} unknowns")
        seen = observability(np.asarray(jac(x)), unknowns) if len(r) >= len(x) else None
        seen = seen or Observability(tuple(unknowns), len(r), 0, float("inf"), tuple(unknowns))
        if (problem := seen.problem()) is not None:
            raise Underdetermined(problem, seen)
    loss = float(r @ r)
    history, mu, converged, it = [loss], 1e-3, False, 0
    if on_iteration:
        on_iteration(0, loss)
    for it in range(1, max_iterations + 1):
        J = jac(x)
        A, g = J.T @ J, J.T @ r
        while True:
            step = jnp.linalg.solve(A + mu * jnp.diag(jnp.maximum(jnp.diag(A), 1e-12)), -g)
            r_new = f(x + step)
            loss_new = float(r_new @ r_new)
            if np.isfinite(loss_new) and loss_new <= loss:
                break
            mu *= 10.0
            if mu > 1e12:
                converged = True  # no step lowers the loss: at a minimum to machine precision
                break
        if mu > 1e12:
            break
        x, r, decrease, loss = x + step, r_new, loss - loss_new, loss_new
        mu = max(mu / 10.0, 1e-12)
        history.append(loss)
        if on_iteration:
            on_iteration(it, loss)
        if decrease <= tolerance * max(loss, 1e-30) or float(jnp.linalg.norm(step)) < 1e-12:
            converged = True
            break
    J = np.asarray(jac(x))
    r = np.asarray(f(x))
    errors, sigma = standard_errors(J, float(r @ r)) if unknowns is not None else (None, float("nan"))
    return Solve(
        np.asarray(x),
        history,
        it,
        converged,
        time.perf_counter() - t0,
        float(np.linalg.norm(2.0 * J.T @ r)),
        seen,
        errors,
        sigma,
    )
