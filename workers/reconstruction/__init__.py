"""Silhouettes to a textured voxel hull (paper section 2).

- :mod:`~workers.reconstruction.grid`: the voxel grid over the working volume;
- :mod:`~workers.reconstruction.lut`: per-camera pixel -> voxels look-up tables, cached on disk;
- :mod:`~workers.reconstruction.hull`: the per-voxel camera bitmask with its incremental update,
  occupancy (all or all-but-k cameras) and surface voxels;
- :mod:`~workers.reconstruction.texture`: depth-buffered mean colour of the surface voxels;
- :mod:`~workers.reconstruction.phantom`: an analytic ellipsoid body for tests and benchmarks.

Pure algorithms: no ZeroMQ, no Rerun, no configuration files.
"""

from workers.reconstruction.grid import VoxelGrid
from workers.reconstruction.hull import HullReconstructor, Surface, hull_min_views, surface_mask
from workers.reconstruction.lut import CameraLUT, Footprint, RigLUT, build_rig_lut
from workers.reconstruction.texture import SurfaceTexturer, Texture

__all__ = [
    "CameraLUT",
    "Footprint",
    "HullReconstructor",
    "RigLUT",
    "Surface",
    "SurfaceTexturer",
    "Texture",
    "VoxelGrid",
    "build_rig_lut",
    "hull_min_views",
    "surface_mask",
]
