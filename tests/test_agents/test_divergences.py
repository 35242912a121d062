"""Numerical checks of agents.divergences against the definitions (Table 2, Eq. 16, Eq. 59/83)."""
import math
import warnings

import numpy as np
import pytest
import torch
from scipy.optimize import minimize_scalar

from agents.divergences import DIVERGENCES, FDivergence, get_divergence

ALL = list(DIVERGENCES.values())
IDS = list(DIVERGENCES)

# y grids strictly inside the domain of f*, chosen so the maximiser (f')^{-1}(y) stays in [~0, ~30].
Y_GRID = {
    "forward_kl": np.linspace(-5.0, -0.05, 25),
    "reverse_kl": np.linspace(-4.0, 3.0, 25),
    "hellinger": np.linspace(-5.0, 0.8, 25),
    "chi2": np.linspace(-6.0, 4.0, 25),
    "tv": np.linspace(-0.5, 0.5, 25),
    "js": np.linspace(-5.0, math.log(2.0) - 0.1, 25),
}


def x_grid(d: FDivergence) -> np.ndarray:
    return np.linspace(1e-3, 10.0, 400) if d.positive_domain else np.linspace(-5.0, 5.0, 400)


def numeric_sup(d: FDivergence, y: float, lower: float) -> float:
    """sup_{x >= lower} [x y - f(x)], by Brent on a concave (hence unimodal) 1-D function."""
    if lower == -math.inf:  # real natural domain
        res = minimize_scalar(lambda x: -(x * y - float(d.f(x))), bounds=(-60.0, 60.0),
                              method="bounded", options={"xatol": 1e-12})
        return -res.fun
    # x = exp(z) covers many orders of magnitude; a monotone reparametrisation keeps unimodality.
    res = minimize_scalar(lambda z: -(math.exp(z) * y - float(d.f(math.exp(z)))), bounds=(-30.0, 8.0),
                          method="bounded", options={"xatol": 1e-12})
    best = -res.fun
    if lower == 0.0:  # the end point x = 0 is in the feasible set of f_p*; Brent never evaluates it
        best = max(best, -d.f_at_zero)
    return best


@pytest.mark.parametrize("d", ALL, ids=IDS)
def test_f_vanishes_at_one_and_is_convex(d):
    assert abs(float(d.f(1.0))) < 1e-15
    x = x_grid(d)
    fx = d.f(x)
    second_diff = fx[2:] - 2 * fx[1:-1] + fx[:-2]
    assert np.all(second_diff >= -1e-12)
    rng = np.random.default_rng(0)
    a, b = rng.choice(x, 200), rng.choice(x, 200)
    theta = rng.uniform(size=200)
    assert np.all(d.f(theta * a + (1 - theta) * b) <= theta * d.f(a) + (1 - theta) * d.f(b) + 1e-12)
    # f(t) >= 0 = f(1) on probability ratios is what makes D_f a divergence (only with f'(1) = 0 or
    # for normalised arguments); the generic fact is the tangent inequality at 1.
    slope = float(d.f_prime(1.0))
    assert np.all(fx >= slope * (x - 1.0) - 1e-12)


@pytest.mark.parametrize("d", ALL, ids=IDS)
def test_f_star_is_the_conjugate_over_the_natural_domain(d):
    lower = 0.0 if d.positive_domain else -math.inf
    for y in Y_GRID[d.name]:
        assert float(d.f_star(y)) == pytest.approx(numeric_sup(d, y, lower), abs=1e-7, rel=1e-7)


@pytest.mark.parametrize("d", ALL, ids=IDS)
def test_fp_star_is_the_conjugate_over_nonnegative_ratios(d):
    ys = np.concatenate([Y_GRID[d.name], np.linspace(-8.0, Y_GRID[d.name][0], 6)])
    for y in ys:
        assert float(d.fp_star(y)) == pytest.approx(numeric_sup(d, y, 0.0), abs=1e-7, rel=1e-7)
    # Restricting the sup can only lower it, and it changes nothing where (f')^{-1} > 0 anyway.
    inner = Y_GRID[d.name]
    assert np.all(d.fp_star(inner) <= d.f_star(inner) + 1e-12)
    positive = d.f_star_prime(inner) > 0
    np.testing.assert_allclose(d.fp_star(inner)[positive], d.f_star(inner)[positive], rtol=1e-14)


@pytest.mark.parametrize("d", ALL, ids=IDS)
def test_f_star_is_infinite_off_domain(d):
    """Outside the domain of f* the supremum of Eq. 16 really diverges, so inf is the right value."""
    beyond = [y for y in (d.y_max + 0.05, d.y_max + 1.0, d.y_min - 0.05) if math.isfinite(y)]
    for y in beyond:
        assert float(d.f_star(y)) == math.inf
        assert math.isnan(float(d.f_star_prime(y)))
        # The objective x y - f(x) along the ray in the direction of sign(y - domain) grows unboundedly.
        x = 1e4 if y > d.y_max else -1e4
        if d.positive_domain and x < 0:
            continue
        assert x * y - float(d.f(x)) > 10.0
    if d.positive_domain:
        assert float(d.f(-0.5)) == math.inf
        assert float(d.f(0.0)) == d.f_at_zero


@pytest.mark.parametrize("d", ALL, ids=IDS)
def test_f_star_prime_inverts_f_prime_and_differentiates_f_star(d):
    ys = Y_GRID[d.name][1:-1]  # central differences need room on both sides
    w = d.f_star_prime(ys)
    if d.name == "tv":
        # f' is not invertible for TV: w = 1 and y must be a subgradient of f at 1, i.e. |y| <= 1/2.
        np.testing.assert_array_equal(w, 1.0)
        assert np.all(np.abs(ys) <= 0.5)
    else:
        np.testing.assert_allclose(d.f_prime(w), ys, rtol=1e-10, atol=1e-12)
    h = 1e-6
    fd = (d.f_star(ys + h) - d.f_star(ys - h)) / (2 * h)
    np.testing.assert_allclose(w, fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("d", ALL, ids=IDS)
def test_fp_star_prime_is_a_nonnegative_derivative(d):
    ys = np.linspace(-8.0, Y_GRID[d.name][-1], 200)
    w = d.fp_star_prime(ys)
    assert np.all(w >= 0.0)
    assert np.all(np.diff(w) >= -1e-12)  # f_p* is convex
    # The positivity form of A.2: w = max(0, (f')^{-1}(y)), zero exactly below f'(0+).
    y0 = d.f_prime_at_zero
    if math.isfinite(y0):
        np.testing.assert_array_equal(w[ys <= y0], 0.0)
    away = np.abs(ys - y0) > 1e-3 if math.isfinite(y0) else np.ones_like(ys, bool)
    h = 1e-7
    inner = ys[away][1:-1]
    fd = (d.fp_star(inner + h) - d.fp_star(inner - h)) / (2 * h)
    np.testing.assert_allclose(d.fp_star_prime(inner), fd, rtol=1e-6, atol=1e-7)


def _probe_points(d: FDivergence) -> tuple[np.ndarray, np.ndarray]:
    xs = np.array([-1.0, 0.0, 1e-3, 0.5, 1.0, 2.0, 7.0])
    ys = np.concatenate([Y_GRID[d.name], [-20.0, d.y_max + 0.3 if math.isfinite(d.y_max) else 9.0]])
    return xs, ys


@pytest.mark.parametrize("d", ALL, ids=IDS)
def test_torch_and_numpy_agree(d):
    xs, ys = _probe_points(d)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the double-where must keep numpy silent off-domain too
        for name, grid in (("f", xs), ("f_prime", xs), ("f_star", ys), ("f_star_prime", ys),
                           ("fp_star", ys), ("fp_star_prime", ys)):
            ref = getattr(d, name)(grid)
            out = getattr(d, name)(torch.tensor(grid))
            assert isinstance(out, torch.Tensor) and out.dtype == torch.float64
            np.testing.assert_allclose(out.numpy(), ref, rtol=1e-13, atol=1e-15, err_msg=name)
    out32 = d.fp_star(torch.tensor(Y_GRID[d.name], dtype=torch.float32))
    assert out32.dtype == torch.float32


@pytest.mark.parametrize("d", ALL, ids=IDS)
def test_autograd_matches_closed_form_derivatives(d):
    ys = np.linspace(-8.0, Y_GRID[d.name][-1], 97)
    if math.isfinite(d.f_prime_at_zero):
        ys = ys[np.abs(ys - d.f_prime_at_zero) > 1e-6]  # the kink of f_p* has no derivative
    y = torch.tensor(ys, requires_grad=True)
    (grad,) = torch.autograd.grad(d.fp_star(y).sum(), y)
    np.testing.assert_allclose(grad.numpy(), d.fp_star_prime(ys), rtol=1e-12, atol=1e-14)
    inner = torch.tensor(Y_GRID[d.name], requires_grad=True)
    (grad,) = torch.autograd.grad(d.f_star(inner).sum(), inner)
    np.testing.assert_allclose(grad.numpy(), d.f_star_prime(Y_GRID[d.name]), rtol=1e-12)
    # Off the domain of f* the value is inf, but the gradient of the discarded branch stays finite.
    if math.isfinite(d.y_max):
        y = torch.tensor([d.y_max - 0.5, d.y_max + 0.5], requires_grad=True)
        (grad,) = torch.autograd.grad(d.fp_star(y)[0], y)
        assert torch.isfinite(grad).all()


def test_table2_values_and_kl_naming():
    """Spot values of Table 2, and which KL is which under D_f(P||Q) = E_Q[f(P/Q)] (Eq. 3)."""
    assert float(get_divergence("forward_kl").f_star(-1.0)) == pytest.approx(-1.0)
    assert float(get_divergence("reverse_kl").f_star(1.0)) == pytest.approx(1.0)
    assert float(get_divergence("hellinger").f_star(0.5)) == pytest.approx(1.0)
    assert float(get_divergence("chi2").f_star(2.0)) == pytest.approx(3.0)
    assert float(get_divergence("tv").f_star(0.25)) == pytest.approx(0.25)
    assert float(get_divergence("js").f_star(0.0)) == pytest.approx(0.0, abs=1e-15)
    p, q = np.array([0.2, 0.5, 0.3]), np.array([0.4, 0.4, 0.2])

    def divergence(name):
        return float(np.sum(q * get_divergence(name).f(p / q)))

    assert divergence("reverse_kl") == pytest.approx(np.sum(p * np.log(p / q)))  # KL(P || Q)
    assert divergence("forward_kl") == pytest.approx(np.sum(q * np.log(q / p)))  # KL(Q || P)
    assert divergence("tv") == pytest.approx(0.5 * np.abs(p - q).sum())
    m = (p + q) / 2  # the Table 2 JS generator is 2 * JS(P, Q) in the usual normalisation
    js = 0.5 * np.sum(p * np.log(p / m)) + 0.5 * np.sum(q * np.log(q / m))
    assert divergence("js") == pytest.approx(2 * js)


def test_registry_and_unknown_names():
    assert set(DIVERGENCES) == {"forward_kl", "reverse_kl", "hellinger", "chi2", "tv", "js"}
    assert get_divergence("chi2") is DIVERGENCES["chi2"]
    assert get_divergence(DIVERGENCES["js"]) is DIVERGENCES["js"]
    with pytest.raises(ValueError, match="known: forward_kl, reverse_kl.*did you mean 'reverse_kl'"):
        get_divergence("reverse-kl")
    with pytest.raises(ValueError, match="unknown f-divergence 'wasserstein'"):
        get_divergence("wasserstein")
