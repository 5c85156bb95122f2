"""Shared pieces of the property tests (hypothesis): the array type, derandomized settings and
strategies for plane points, velocities and angles."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from hypothesis import settings
from hypothesis import strategies as st
from numpy.typing import NDArray

__all__ = ["FloatArray", "angles", "planar", "points", "property_settings"]

FloatArray = NDArray[np.float64]

angles = st.floats(-math.pi, math.pi, allow_nan=False)
"""A heading or bearing in [-pi, pi]."""


def property_settings(max_examples: int, **more: Any) -> settings:
    """Reproducible runs (derandomized, no deadline) of `max_examples` examples."""
    return settings(derandomize=True, max_examples=max_examples, deadline=None, **more)


def planar(low: float, high: float) -> st.SearchStrategy[FloatArray]:
    """A 2-vector with each component drawn from [low, high] (no NaN)."""
    component = st.floats(low, high, allow_nan=False)
    return st.tuples(component, component).map(lambda p: np.array(p, dtype=np.float64))


def points(limit: float) -> st.SearchStrategy[FloatArray]:
    """A point in the square [-limit, limit]^2."""
    return planar(-limit, limit)
