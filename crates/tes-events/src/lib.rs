//! Events in, voxel grids out: readers that yield time-ordered stereo windows (DSEC, MVSEC,
//! AEDAT4, Prophesee RAW EVT 2.0 / 3.0, npz/npy), the voxel grids (TES's E_t and the authors'
//! DSEC one, by [`Representation`]), disparity PNG I/O and the DSEC submission writer. See
//! docs/events.md.

pub mod aedat4;
pub mod dsec;
pub mod error;
pub mod events;
pub mod frames;
pub mod memory;
pub mod mvsec;
pub mod npy;
pub mod official_voxel;
pub mod open;
pub mod png_io;
pub mod prophesee;
pub mod representation;
pub mod sequence;
mod stream;
pub mod submission;
pub mod voxel;

pub use error::{Camera, EventsError, Result};
pub use events::{
    check_sensor_size, check_window_us, MAX_SENSOR_SIDE, MAX_WINDOWS, MAX_WINDOW_US, MIN_WINDOW_US,
    plan_continuous, plan_windows, Disparity, DropCounts, Events, Schedule, SensorSize, StereoWindow, WindowSource,
    WindowSpec, Windows,
};
pub use official_voxel::OfficialGridder;
pub use representation::{Gridder, Representation};
pub use stream::EventChunks;
pub use voxel::{voxel_grid, VoxelDrops, VoxelGrid, VoxelGridder};
