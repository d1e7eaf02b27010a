"""Event data for training: the voxel grid (``voxel``) and dataset readers (``dsec``, ``mvsec``).

numpy + h5py + hdf5plugin only (no torch), so the readers run in data-loader workers and in the
conformance tests alike. The Rust crate ``tes-events`` implements the same readers and grid;
docs/events.md describes both.
"""

from . import official_voxel
from .voxel import voxel_grid

# The event representations a package can name (``representation`` in its config; absent: tes).
REPRESENTATIONS = {"tes": voxel_grid, official_voxel.NAME: official_voxel.voxel_grid}

__all__ = ["voxel_grid", "official_voxel", "REPRESENTATIONS"]
