"""Planar rigid motions SE(2) on plain floats: exponential, logarithm, composition, inverse.

A pose is ``(x, y, θ)``: the rotation R(θ) and translation p = (x, y) of the matrix
``[[R(θ), p], [0, 1]]``, mapping points of its own (body) frame into its parent frame; metres and
radians. A twist ``(vx, vy, ω)`` is an element of se(2) in body coordinates (the ``∨`` of
``[[ω^, (vx, vy)], [0, 0]]``); a body velocity held for dt gives the twist ``(vx dt, vy dt, ω dt)``.

Everything is scalar and allocation-free so that it can sit in 100 Hz filter code.
"""

from __future__ import annotations

import math

# Below this |θ| the closed forms are replaced by their Taylor series; at 1e-4 the first dropped
# term is below 1e-17 relative, so the series are exact to rounding.
_SERIES_ANGLE = 1e-4


def wrap_angle(angle: float) -> float:
    """Angle (rad) wrapped to [-π, π)."""
    wrapped = math.fmod(angle + math.pi, math.tau)
    if wrapped < 0.0:
        wrapped += math.tau
    # fmod can round a value just below τ up to τ itself.
    return wrapped - math.pi if wrapped < math.tau else -math.pi


def so2_jacobian_terms(theta: float) -> tuple[float, float]:
    """``(sin θ / θ, (1 − cos θ) / θ)``: the entries of V(θ) = [[a, −b], [b, a]], exact near θ = 0.

    V(θ) maps a body twist's translational part to the translation of its exponential.
    """
    if abs(theta) < _SERIES_ANGLE:
        theta2 = theta * theta
        return 1.0 - theta2 / 6.0, theta * (0.5 - theta2 / 24.0)
    half_sin = math.sin(0.5 * theta)
    # 1 − cos θ = 2 sin²(θ/2): no cancellation for small θ.
    return math.sin(theta) / theta, 2.0 * half_sin * half_sin / theta


def exp_se2(vx: float, vy: float, omega: float) -> tuple[float, float, float]:
    """Exponential of the body twist ``(vx, vy, ω)`` (m, m, rad): the increment ``(dx, dy, dθ)``.

    ``(dx, dy)`` is the displacement in the starting body frame (m) and ``dθ = ω`` (rad, not
    wrapped): the exact arc of a unicycle holding the twist for unit time.
    """
    a, b = so2_jacobian_terms(omega)
    return a * vx - b * vy, b * vx + a * vy, omega


def log_se2(dx: float, dy: float, dtheta: float) -> tuple[float, float, float]:
    """Logarithm of the pose ``(dx, dy, dθ)``: the body twist ``(vx, vy, ω)`` with ω = wrap(dθ).

    Inverse of :func:`exp_se2` for ω in [-π, π). Uses V(ω)⁻¹ = [[α, ω/2], [−ω/2, α]] with
    α = (ω/2) cot(ω/2).
    """
    omega = wrap_angle(dtheta)
    half = 0.5 * omega
    small = abs(omega) < _SERIES_ANGLE
    alpha = 1.0 - omega * omega / 12.0 if small else half * math.cos(half) / math.sin(half)
    return alpha * dx + half * dy, -half * dx + alpha * dy, omega


def compose_se2(
    x1: float, y1: float, theta1: float, x2: float, y2: float, theta2: float
) -> tuple[float, float, float]:
    """Pose product ``X1 · X2`` (X2 expressed in X1's frame); the heading is wrapped to [-π, π)."""
    c, s = math.cos(theta1), math.sin(theta1)
    return x1 + c * x2 - s * y2, y1 + s * x2 + c * y2, wrap_angle(theta1 + theta2)


def inverse_se2(x: float, y: float, theta: float) -> tuple[float, float, float]:
    """Pose inverse ``X⁻¹`` = (−R(θ)ᵀ p, −θ); the heading is wrapped to [-π, π)."""
    c, s = math.cos(theta), math.sin(theta)
    return -(c * x + s * y), s * x - c * y, wrap_angle(-theta)


def between_se2(
    x1: float, y1: float, theta1: float, x2: float, y2: float, theta2: float
) -> tuple[float, float, float]:
    """Relative pose ``X1⁻¹ · X2``: X2 expressed in X1's frame (heading wrapped to [-π, π))."""
    c, s = math.cos(theta1), math.sin(theta1)
    dx, dy = x2 - x1, y2 - y1
    return c * dx + s * dy, -s * dx + c * dy, wrap_angle(theta2 - theta1)
