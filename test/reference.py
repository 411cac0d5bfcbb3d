"""Independent references shared by the filter tests (written out from SPEC, not from the code)."""

from __future__ import annotations

import numpy as np


def jacobian(omega: float, speed: float) -> np.ndarray:
    """SPEC §3's A of the left-invariant error state [ξx, ξy, ξθ, ξω, ξv, ξz], written out."""
    A = np.zeros((6, 6))
    A[0, 1], A[0, 4] = omega, 1.0
    A[1, 0], A[1, 2] = -omega, speed
    A[2, 3] = 1.0
    return A
