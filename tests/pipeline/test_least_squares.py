import jax.numpy as jnp
import numpy as np
import pytest

from pipeline.least_squares import Underdetermined, levenberg_marquardt, observability, standard_errors


def test_observability_finds_the_unknowns_a_jacobian_cannot_tell_apart():
    rng = np.random.default_rng(0)
    J = rng.normal(size=(20, 3))
    assert observability(J, ("a", "b", "c")).determined
    J[:, 2] = 2.0 * J[:, 0]  # c only ever moves the residuals as a does
    seen = observability(J, ("a", "b", "c"))
    assert not seen.determined and seen.rank == 2 and set(seen.weakest) == {"a", "c"}
    assert "a and c" in seen.problem() or "c and a" in seen.problem()
    # Units do not matter: a column in millimetres instead of metres is the same problem.
    J = rng.normal(size=(20, 3)) * [1.0, 1e-3, 1e3]
    assert observability(J, ("a", "b", "c")).condition < 10


def test_levenberg_marquardt_refuses_too_few_equations_and_a_blind_direction():
    with pytest.raises(Underdetermined, match="2 equations for 3 unknowns"):
        levenberg_marquardt(lambda x: jnp.array([x[0] - 1, x[1] + x[2]]), np.zeros(3), unknowns=("a", "b", "c"))
    with pytest.raises(Underdetermined, match=r"b and c|c and b") as info:
        levenberg_marquardt(
            lambda x: jnp.array([x[0] - 1, x[1] + x[2] - 2, 2 * (x[1] + x[2]), x[0] * 3]), np.zeros(3), unknowns="abc"
        )
    assert info.value.observability.rank == 2


def test_standard_errors_of_a_line_fit_match_the_textbook_formula():
    rng = np.random.default_rng(1)
    x = np.linspace(0, 10, 30)
    y = 0.5 * x + 2.0 + rng.normal(0, 0.3, len(x))
    solve = levenberg_marquardt(lambda p: p[0] * x + p[1] - y, np.zeros(2), unknowns=("slope", "intercept"))
    residuals = solve.x[0] * x + solve.x[1] - y
    s2 = residuals @ residuals / (len(x) - 2)
    sxx = np.sum((x - x.mean()) ** 2)
    np.testing.assert_allclose(
        solve.standard_errors, [np.sqrt(s2 / sxx), np.sqrt(s2 * (1 / len(x) + x.mean() ** 2 / sxx))], rtol=1e-6
    )
    assert solve.residual_sigma == pytest.approx(np.sqrt(s2))
    assert standard_errors(np.ones((2, 2)), 1.0) == (None, pytest.approx(float("nan"), nan_ok=True))


def test_levenberg_marquardt_converges_on_a_curved_problem():
    target = jnp.array([1.0, -2.0])

    def residuals(x):
        return jnp.array([10 * (x[1] - x[0] ** 2), 1 - x[0], x[0] + x[1] - target.sum() + 2.0])

    losses = []
    solve = levenberg_marquardt(residuals, np.array([-1.2, 1.0]), on_iteration=lambda i, loss: losses.append(loss))
    assert solve.converged and solve.loss_history[-1] < solve.loss_history[0]
    assert all(b <= a for a, b in zip(solve.loss_history, solve.loss_history[1:], strict=False))
    assert losses == solve.loss_history and solve.gradient_norm < 1e-3
