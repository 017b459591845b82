"""Kinematic bicycle model about the rear axle: state z = (x, y, psi, v, delta), input u = (a, omega)."""

from __future__ import annotations

import casadi as ca
import numpy as np

NX, NU = 5, 2
STATES = ("x", "y", "psi", "v", "delta")
INPUTS = ("a", "omega")


def bicycle(wheelbase: float) -> ca.Function:
    """``f(z, u) -> dz/dt`` as an SX function (SX keeps IPOPT's callbacks cheap)."""
    z = ca.SX.sym("z", NX)
    u = ca.SX.sym("u", NU)
    dz = ca.vertcat(z[3] * ca.cos(z[2]), z[3] * ca.sin(z[2]), z[3] / wheelbase * ca.tan(z[4]), u[0], u[1])
    return ca.Function("bicycle", [z, u], [dz], ["z", "u"], ["dz"])


def bicycle_np(z: np.ndarray, u: np.ndarray, wheelbase: float) -> np.ndarray:
    """The same right-hand side in numpy, for checks and integration (z: (5, ...), u: (2, ...))."""
    x, y, psi, v, delta = z
    return np.array([v * np.cos(psi), v * np.sin(psi), v / wheelbase * np.tan(delta), u[0], u[1]])
