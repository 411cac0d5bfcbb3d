"""SE(2) helpers against dense 3×3 matrices and scipy's matrix exponential/logarithm."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm, logm

from target_protection.core.se2 import (
    between_se2,
    compose_se2,
    exp_se2,
    inverse_se2,
    log_se2,
    so2_jacobian_terms,
    wrap_angle,
)

finite = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False)
angle = st.floats(min_value=-math.pi + 1e-9, max_value=math.pi - 1e-9, allow_nan=False)


def matrix(x: float, y: float, theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def hat(vx: float, vy: float, omega: float) -> np.ndarray:
    return np.array([[0.0, -omega, vx], [omega, 0.0, vy], [0.0, 0.0, 0.0]])


@settings(derandomize=True, database=None)
@given(st.floats(min_value=-1e6, max_value=1e6, allow_nan=False))
def test_wrap_angle_range_and_equivalence(a: float) -> None:
    w = wrap_angle(a)
    assert -math.pi <= w < math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


def test_wrap_angle_boundaries() -> None:
    assert wrap_angle(math.pi) == -math.pi
    assert wrap_angle(-math.pi) == -math.pi
    assert wrap_angle(0.0) == 0.0
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


@settings(max_examples=300, derandomize=True, database=None)
@given(finite, finite, st.floats(min_value=-3.0, max_value=3.0, allow_nan=False))
def test_exp_matches_matrix_exponential(vx: float, vy: float, omega: float) -> None:
    dx, dy, dtheta = exp_se2(vx, vy, omega)
    reference = expm(hat(vx, vy, omega))
    assert dtheta == omega
    np.testing.assert_allclose(matrix(dx, dy, dtheta), reference, rtol=1e-12, atol=1e-12 * (1 + abs(vx) + abs(vy)))


@pytest.mark.parametrize("omega", [0.0, 1e-12, -3e-9, 1e-5, -9.99e-5, 1.0001e-4, 0.3, -2.9])
def test_exp_near_zero_yaw_rate_is_continuous(omega: float) -> None:
    """The series branch and the closed form agree with expm around the switch at |ω| = 1e-4."""
    vx, vy = 0.7, -0.2
    dx, dy, _ = exp_se2(vx, vy, omega)
    reference = expm(hat(vx, vy, omega))
    assert dx == pytest.approx(reference[0, 2], rel=1e-15, abs=1e-16)
    assert dy == pytest.approx(reference[1, 2], rel=1e-14, abs=1e-16)


def test_so2_jacobian_terms_against_direct_formula() -> None:
    for theta in np.concatenate([np.linspace(-3, 3, 61), [1e-3, 2e-4, -5e-5, 1e-7]]):
        if theta == 0:
            continue
        a, b = so2_jacobian_terms(float(theta))
        assert a == pytest.approx(math.sin(theta) / theta, rel=1e-13)
        # (1 − cos θ)/θ evaluated in extended precision through the half-angle identity
        assert b == pytest.approx(2 * math.sin(theta / 2) ** 2 / theta, rel=1e-13)
    assert so2_jacobian_terms(0.0) == (1.0, 0.0)


@settings(max_examples=300, derandomize=True, database=None)
@given(finite, finite, angle)
def test_log_inverts_exp_and_matches_logm(x: float, y: float, theta: float) -> None:
    vx, vy, omega = log_se2(x, y, theta)
    assert omega == pytest.approx(theta, abs=1e-15)
    back = exp_se2(vx, vy, omega)
    np.testing.assert_allclose(back, (x, y, theta), rtol=1e-10, atol=1e-10)
    if abs(theta) < 3.0:  # logm's principal branch is unambiguous away from ±π
        reference = np.real(logm(matrix(x, y, theta)))
        np.testing.assert_allclose((vx, vy, omega), (reference[0, 2], reference[1, 2], reference[1, 0]),
                                   rtol=1e-8, atol=1e-8)


def test_log_wraps_the_angle() -> None:
    vx, vy, omega = log_se2(1.0, 2.0, 3 * math.pi / 2)
    assert omega == pytest.approx(-math.pi / 2)
    np.testing.assert_allclose(exp_se2(vx, vy, omega), (1.0, 2.0, -math.pi / 2), atol=1e-12)


def test_compose_inverse_between_against_matrices() -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        a = (*rng.uniform(-5, 5, 2), rng.uniform(-math.pi, math.pi))
        b = (*rng.uniform(-5, 5, 2), rng.uniform(-math.pi, math.pi))
        Ma, Mb = matrix(*a), matrix(*b)
        np.testing.assert_allclose(matrix(*compose_se2(*a, *b)), Ma @ Mb, atol=1e-12)
        np.testing.assert_allclose(matrix(*inverse_se2(*a)), np.linalg.inv(Ma), atol=1e-12)
        np.testing.assert_allclose(matrix(*between_se2(*a, *b)), np.linalg.inv(Ma) @ Mb, atol=1e-12)
        for value in (compose_se2(*a, *b)[2], inverse_se2(*a)[2], between_se2(*a, *b)[2]):
            assert -math.pi <= value < math.pi
