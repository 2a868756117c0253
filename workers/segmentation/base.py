"""The segmenter interface and the optional morphological cleanup.

Every segmenter is built from a :class:`~workers.segmentation.background.BackgroundModel`
and turns a (H, W, 3) uint8 BGR frame of that camera into a (H, W) **bool**
foreground mask (True = changed / object). ``mask.view(np.uint8)`` gives the
DESIGN's uint8 0/1 form without a copy.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from workers.segmentation.background import BackgroundModel


@dataclass(frozen=True)
class Cleanup:
    """Optional morphological cleanup of a foreground mask.

    Applied in this order; every step is off when its size is 0.

    Attributes
    ----------
    open_size : int
        Side of the square opening (removes specks and lines thinner than it), pixels.
    close_size : int
        Side of the square closing (bridges gaps narrower than it), pixels.
    max_hole_area : int
        Background components enclosed by foreground (not touching the image
        border) with at most this many pixels are filled.
    min_blob_area : int
        Foreground components with fewer pixels are removed.
    """

    open_size: int = 0
    close_size: int = 0
    max_hole_area: int = 0
    min_blob_area: int = 0

    def __post_init__(self) -> None:
        for field in ("open_size", "close_size", "max_hole_area", "min_blob_area"):
            if getattr(self, field) < 0:
                raise ValueError(f"cleanup {field} must be >= 0, got {getattr(self, field)}")

    @property
    def enabled(self) -> bool:
        """True when any step is on."""
        return bool(self.open_size or self.close_size or self.max_hole_area or self.min_blob_area)

    def apply(self, mask: np.ndarray) -> None:
        """Clean ``mask`` ((H, W) bool) in place."""
        if not self.enabled:
            return
        plane = mask.view(np.uint8)
        if self.open_size > 1:
            kernel = np.ones((self.open_size, self.open_size), np.uint8)
            cv2.morphologyEx(plane, cv2.MORPH_OPEN, kernel, dst=plane)
        if self.close_size > 1:
            kernel = np.ones((self.close_size, self.close_size), np.uint8)
            cv2.morphologyEx(plane, cv2.MORPH_CLOSE, kernel, dst=plane)
        if self.max_hole_area > 0:
            _fill_small_holes(plane, self.max_hole_area)
        if self.min_blob_area > 0:
            _remove_small_blobs(plane, self.min_blob_area)


def _fill_small_holes(plane: np.ndarray, max_area: int) -> None:
    holes = np.logical_not(plane).view(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(holes, connectivity=4)
    height, width = plane.shape
    x, y, w, h, area = (stats[:, k] for k in range(5))
    touches_border = (x == 0) | (y == 0) | (x + w == width) | (y + h == height)
    fill = (area <= max_area) & ~touches_border
    fill[0] = False  # label 0 is the foreground itself
    if count > 1 and fill.any():
        plane[fill[labels]] = 1


def _remove_small_blobs(plane: np.ndarray, min_area: int) -> None:
    count, labels, stats, _ = cv2.connectedComponentsWithStats(plane, connectivity=8)
    small = stats[:, cv2.CC_STAT_AREA] < min_area
    small[0] = False
    if count > 1 and small.any():
        plane[small[np.asarray(labels)]] = 0


class Segmenter(ABC):
    """Foreground/background segmentation of one camera's frames.

    Parameters
    ----------
    background : BackgroundModel
        The empty scene of this camera; frames must have its size.
    """

    name: ClassVar[str] = "segmenter"

    def __init__(self, background: BackgroundModel) -> None:
        self.background = background

    def segment(self, image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The foreground mask of ``image``.

        Parameters
        ----------
        image : (H, W, 3) uint8 BGR, the size of the background.
        out : (H, W) bool, optional
            Where to write the mask; a new array when omitted.

        Returns
        -------
        (H, W) bool
            True where the scene changed (the object), False for background,
            shadows and brightness changes.

        Raises
        ------
        ValueError
            When the image is not (H, W, 3) uint8 of the background's size
            (the message gives both sizes), or ``out`` does not fit.
        """
        self.background.check_image(image)
        height, width = self.background.shape
        if out is None:
            out = np.empty((height, width), dtype=bool)
        elif out.shape != (height, width) or out.dtype != np.bool_ or not out.flags.c_contiguous:
            raise ValueError(f"{self.background.name}: out must be a C-contiguous "
                             f"({height}, {width}) bool array, got {out.shape} {out.dtype}")
        self._segment(image, out)
        return out

    @abstractmethod
    def _segment(self, image: np.ndarray, out: np.ndarray) -> None:
        """Write the mask of a validated ``image`` into ``out`` ((H, W) bool)."""
