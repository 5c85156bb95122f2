"""Plane geometry shared by the guidance blocks. Pure numpy."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

COURSE_MIN_SPEED_MPS = 0.5
"""Below this speed a velocity has no reliable direction: the heading (psi) comes from
elsewhere (the body yaw, or the last measured course)."""


def wrap_angle(angle: FloatArray | float) -> FloatArray:
    """Wrap angles into [-pi, pi)."""
    return np.asarray((np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi, dtype=np.float64)


def segment_circle_distance(
    seg_start: FloatArray, seg_end: FloatArray, centres: FloatArray
) -> FloatArray:
    """Distance from each circle centre to each segment.

    seg_start, seg_end: (M, 2); centres: (K, 2). Returns (M, K).
    """
    d = seg_end - seg_start  # (M, 2)
    length_sq = np.einsum("mi,mi->m", d, d)  # (M,)
    rel = centres[None, :, :] - seg_start[:, None, :]  # (M, K, 2)
    safe = np.where(length_sq > 0.0, length_sq, 1.0)
    t = np.einsum("mki,mi->mk", rel, d) / safe[:, None]
    t = np.clip(np.where(length_sq[:, None] > 0.0, t, 0.0), 0.0, 1.0)
    closest = seg_start[:, None, :] + t[:, :, None] * d[:, None, :]
    return np.asarray(np.linalg.norm(centres[None, :, :] - closest, axis=2), dtype=np.float64)


def unit(vector: FloatArray, fallback: FloatArray) -> FloatArray:
    """vector / |vector|, or `fallback` where the norm vanishes (row-wise for (N, 2))."""
    norm = np.linalg.norm(vector, axis=-1, keepdims=True)
    safe = np.where(norm > 1e-9, norm, 1.0)
    return np.asarray(np.where(norm > 1e-9, vector / safe, fallback), dtype=np.float64)


def heading_vector(angle: FloatArray | float) -> FloatArray:
    """[cos, sin] of an angle (stacked on the last axis)."""
    a = np.asarray(angle, dtype=np.float64)
    return np.stack((np.cos(a), np.sin(a)), axis=-1)
