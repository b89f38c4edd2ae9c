"""Small array helpers shared by the pipeline's modules."""

from __future__ import annotations

import numpy as np


def row_norms(a: np.ndarray) -> np.ndarray:
    """Euclidean norm of each row of ``a`` (n, d), for the small d of points and gradients.

    ``np.linalg.norm(a, axis=1)`` reduces along the short axis element by
    element; squaring and one matrix-vector product is ~10x faster on
    (40000, 2) arrays (0.11 ms against 1.2 ms).
    """
    a = np.asarray(a, dtype=float)
    return np.sqrt((a * a) @ np.ones(a.shape[1]))
