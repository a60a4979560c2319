"""The shared Gauss-Newton helper on its own: a weighted nonlinear curve fit with a known truth,
scipy.optimize.least_squares as the peer, and the refusals the solvers rely on."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from mri3d.adjustment.errors import DegenerateGeometry
from mri3d.adjustment.gauss_newton import gauss_newton

TRUTH = np.array([2.5, 0.8, 0.4, 1.3])  # y = a exp(-b x) + c sin(d x)
X = np.linspace(0.0, 6.0, 80)


def model(p, x=X):
    a, b, c, d = p
    return a * np.exp(-b * x) + c * np.sin(d * x)


def jacobian(p, x=X):
    a, b, c, d = p
    e = np.exp(-b * x)
    return np.column_stack([e, -a * x * e, np.sin(d * x), c * x * np.cos(d * x)])


def fit(y, start, weights=None, max_iter=50, **kwargs):
    return gauss_newton(lambda p, k: (jacobian(p), y - model(p)),
                        lambda p, dp, k: (p + dp, float(np.max(np.abs(dp))), 1e-13),
                        np.asarray(start, float), max_iter, weights=weights, **kwargs)


def test_exact_data_recover_the_truth():
    result = fit(model(TRUTH), [2.0, 1.0, 0.5, 1.2])
    assert result.converged and 2 <= result.iterations < 50
    assert np.abs(result.state - TRUTH).max() < 1e-12
    assert result.step < 1e-13
    assert np.allclose(result.normal, jacobian(result.state).T @ jacobian(result.state), rtol=1e-6)


def test_weighted_fit_equals_scipy_least_squares():
    rng = np.random.default_rng(11)
    sigma = rng.uniform(0.02, 0.2, X.size)
    y = model(TRUTH) + rng.normal(0, sigma)
    w = 1.0 / sigma**2
    result = fit(y, [2.0, 1.0, 0.5, 1.2], weights=w)
    peer = least_squares(lambda p: (y - model(p)) / sigma, [2.0, 1.0, 0.5, 1.2],
                         jac=lambda p: -jacobian(p) / sigma[:, None], method="lm",
                         xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert peer.success
    assert np.allclose(result.state, peer.x, rtol=1e-10, atol=1e-12)
    # the covariance (J'WJ)^-1 at the solution: the helper's last normal matrix is one (tiny)
    # step before it, the peer's Jacobian at it
    cov = np.linalg.inv(result.normal)
    cov_peer = np.linalg.inv(peer.jac.T @ peer.jac)
    assert np.allclose(cov, cov_peer, rtol=1e-8, atol=0)
    # and the truth is inside the 4-sigma box
    assert np.all(np.abs(result.state - TRUTH) < 4 * np.sqrt(np.diag(cov)))


def test_not_converged_raises_or_reports():
    y = model(TRUTH)
    with pytest.raises(DegenerateGeometry) as exc:
        fit(y, [2.0, 1.0, 0.5, 1.2], max_iter=1, step_unit="rad")
    assert exc.value.code == "not_converged"
    assert str(exc.value).startswith("not_converged: Gauss-Newton did not converge in 1 steps; the last update was ")
    assert str(exc.value).endswith(" rad")
    result = fit(y, [2.0, 1.0, 0.5, 1.2], max_iter=2, raise_not_converged=False)
    assert not result.converged and result.iterations == 2 and result.step > 1e-13
    with pytest.raises(DegenerateGeometry, match="in 0 steps; the last update was inf$"):
        fit(y, TRUTH, max_iter=0)


def test_singular_normal_uses_the_callers_code_and_words():
    def linearize(p, k):
        J = jacobian(p)
        J[:, 2] = 0.0  # c unobservable: N exactly singular
        return J, model(TRUTH) - model(p)

    with pytest.raises(DegenerateGeometry) as exc:
        gauss_newton(linearize, lambda p, dp, k: (p + dp, 0.0, 1.0), TRUTH.copy(), 5,
                     singular_code="parallel_rays", singular_reason="the normal matrix A'WA is singular")
    assert exc.value.code == "parallel_rays" and exc.value.reason == "the normal matrix A'WA is singular"


def test_non_finite_step_is_refused_only_when_asked():
    def linearize(p, k):
        r = model(TRUTH) - model(p)
        r[0] = np.nan
        return jacobian(p), r

    seen = []

    def update(p, dp, k):
        seen.append(dp)
        return p + dp, float(np.max(np.abs(dp))), 1e-12

    with pytest.raises(DegenerateGeometry) as exc:
        gauss_newton(linearize, update, TRUTH.copy(), 3, require_finite=True)
    assert exc.value.code == "singular_normal" and not seen
    with pytest.raises(DegenerateGeometry) as exc:  # NaN steps never converge
        gauss_newton(linearize, update, TRUTH.copy(), 3)
    assert exc.value.code == "not_converged" and len(seen) == 3 and np.isnan(seen[0]).all()


def test_callbacks_see_the_step_number_and_their_errors_propagate():
    calls = []

    def linearize(p, k):
        calls.append(k)
        if k == 3:
            raise DegenerateGeometry("behind_camera", f"during Gauss-Newton step {k}")
        return jacobian(p), model(TRUTH) - model(p)

    with pytest.raises(DegenerateGeometry, match="step 3"):
        gauss_newton(linearize, lambda p, dp, k: (p + dp, 1.0, 0.0), np.array([2.0, 1.0, 0.5, 1.2]), 10)
    assert calls == [1, 2, 3]
