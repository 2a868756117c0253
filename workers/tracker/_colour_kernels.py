"""Numba kernel of the colour selection (private: call it through
:meth:`workers.tracker.colour.ColourModel.selection`, which validates shapes and dtypes).

One pass over the voxels: each BGR colour to YUV (the 3x3 matrix of
:func:`workers.tracker.colour.bgr_to_yuv`), then its squared Mahalanobis distance to every
cluster's mean under the cluster's inverse covariance, compared with the threshold. Why:
as numpy it took one (M, 3) product per cluster and the temporaries between (1.3 ms per
frame for 6-8k voxels and 6 clusters, most of it memory traffic); here nothing but the
(M, C) answer is written.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def compatible(bgr: np.ndarray, to_yuv: np.ndarray, means: np.ndarray, inverse: np.ndarray,
               threshold: float, out: np.ndarray) -> None:
    """``out[m, c]`` = whether voxel m's colour lies within ``threshold`` (squared
    Mahalanobis) of cluster c.

    ``bgr`` (M, 3) 0..255, ``to_yuv`` (3, 3), ``means`` (C, 3) YUV, ``inverse`` (C, 3, 3),
    ``out`` (M, C) bool.
    """
    n_clusters = means.shape[0]
    for m in range(bgr.shape[0]):
        b, g, r = float(bgr[m, 0]), float(bgr[m, 1]), float(bgr[m, 2])
        y = to_yuv[0, 0] * b + to_yuv[0, 1] * g + to_yuv[0, 2] * r
        u = to_yuv[1, 0] * b + to_yuv[1, 1] * g + to_yuv[1, 2] * r
        v = to_yuv[2, 0] * b + to_yuv[2, 1] * g + to_yuv[2, 2] * r
        for c in range(n_clusters):
            d0 = y - means[c, 0]
            d1 = u - means[c, 1]
            d2 = v - means[c, 2]
            q = (d0 * (inverse[c, 0, 0] * d0 + inverse[c, 0, 1] * d1 + inverse[c, 0, 2] * d2)
                 + d1 * (inverse[c, 1, 0] * d0 + inverse[c, 1, 1] * d1 + inverse[c, 1, 2] * d2)
                 + d2 * (inverse[c, 2, 0] * d0 + inverse[c, 2, 1] * d1
                         + inverse[c, 2, 2] * d2))
            out[m, c] = q < threshold
