"""Perfect hulls for the tracker tests: the body model's own surface, voxelised."""

from __future__ import annotations

import numpy as np

from service import skeleton as sk
from workers.tracker.model import BodyModel

VOXEL = 0.02  #: voxel edge of the perfect hulls, metres
LIMB_INDEX = [sk.ALL_JOINTS.index(j) for j in sk.LIMB_JOINTS]  #: the 12 limb joints


def voxelise(points: np.ndarray, size: float = VOXEL) -> np.ndarray:
    """Centres (float32) of the voxels of edge ``size`` that contain any of ``points``."""
    q = np.unique(np.floor(points / size).astype(np.int64), axis=0)
    return ((q + 0.5) * size).astype(np.float32)


def perfect_hull(model: BodyModel, params: np.ndarray) -> np.ndarray:
    """Surface voxels made of the model's own surface vertices at ``params``."""
    return voxelise(model.skin(params, np.flatnonzero(model.surface_mask)))
