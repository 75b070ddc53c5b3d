"""The simulator's lighting: what the ray-caster's (:class:`geometry.raycast.MeshRenderer`)
mip-mapped albedo looks like under the lab's lights."""
from __future__ import annotations

import numpy as np

__all__ = ["shade"]


def shade(albedo: np.ndarray, points_world: np.ndarray, normals_world: np.ndarray,
          lights_world: np.ndarray, *, ambient: float = 0.45) -> np.ndarray:
    """Two-sided Lambertian shading under point lights of equal power, no fall-off.

    Returns linear colour in [0, 1], shape (N, 3).
    """
    points = points_world.astype(np.float32)
    normals = normals_world.astype(np.float32)
    light = np.zeros(points.shape[0], np.float32)
    for L in lights_world.astype(np.float32):
        d = L - points
        light += np.abs(np.einsum("ij,ij->i", d, normals)) / (np.sqrt(np.einsum("ij,ij->i", d, d)) + 1e-9)
    light = ambient + (1 - ambient) * light / max(len(lights_world), 1)
    return np.clip(albedo * light[:, None], 0, 1)
