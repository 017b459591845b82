"""H-representations {p : A p <= b} with unit-norm rows (for the OBCA constraints).

Unit-norm rows make (A p - b) a true signed distance to each face, which the OBCA duals rely on. The car
bodies and the exact polygon distances live in :mod:`cr_opt.geometry`, once; ``body_vertices`` and
``polygon_distance`` are importable from here as well (the same functions).
"""

from __future__ import annotations

import numpy as np

from cr_opt.geometry import body_polygons as body_vertices  # noqa: F401 - re-exported: (N, 4, 2) bodies
from cr_opt.geometry import polygon_distance  # noqa: F401 - re-exported: signed, batched (N,) or scalar
from cr_opt.scenario import VehicleParams

__all__ = ["body_hrep", "body_vertices", "box_hrep", "hrep_from_vertices", "polygon_distance"]


def hrep_from_vertices(vertices) -> tuple[np.ndarray, np.ndarray]:
    """A convex counter-clockwise polygon -> (A, b), one unit-norm outward row per edge."""
    V = np.asarray(vertices, float)
    E = np.roll(V, -1, axis=0) - V
    normals = np.stack([E[:, 1], -E[:, 0]], axis=1)  # outward for a CCW polygon
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return normals, np.einsum("ij,ij->i", normals, V)


def box_hrep(xmin: float, xmax: float, ymin: float, ymax: float) -> tuple[np.ndarray, np.ndarray]:
    A = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    return A, np.array([xmax, ymax, -xmin, -ymin])


def body_hrep(params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """The body in its own frame about the rear axle: -rear_overhang <= xb <= length - rear_overhang,
    |yb| <= width / 2, as (G, g)."""
    return box_hrep(*params.body_box())
