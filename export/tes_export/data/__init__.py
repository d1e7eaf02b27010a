"""Event data for training: the voxel grid (``voxel``) and dataset readers (``dsec``, ``mvsec``).

numpy + h5py + hdf5plugin only (no torch), so the readers run in data-loader workers and in the
conformance tests alike. The Rust crate ``tes-events`` implements the same readers and grid;
docs/events.md describes both.
"""

from .voxel import voxel_grid

__all__ = ["voxel_grid"]
