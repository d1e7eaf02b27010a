//! Which voxel grid a model takes. A package records it (`representation` in its network
//! configuration, docs/package.md); `tes run` and `tes voxelize` build the grid from it.

use crate::error::{EventsError, Result};
use crate::events::Events;
use crate::official_voxel::OfficialGridder;
use crate::voxel::{VoxelDrops, VoxelGrid, VoxelGridder};

/// An event representation (voxel grid) by its name in package configurations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Representation {
    /// The TES grid (docs/events.md "Voxel grid"): time by the window's bounds, `floor` corners.
    Tes,
    /// The authors' DSEC preprocessing ([`crate::official_voxel`]).
    DsecOfficial,
}

impl Representation {
    pub const ALL: [Representation; 2] = [Representation::Tes, Representation::DsecOfficial];

    pub fn name(self) -> &'static str {
        match self {
            Representation::Tes => "tes",
            Representation::DsecOfficial => "dsec-official",
        }
    }

    /// A package's representation: `None` (a configuration without the key) is `tes`.
    pub fn from_config(name: Option<&str>) -> Result<Self> {
        name.map_or(Ok(Representation::Tes), str::parse)
    }
}

impl std::fmt::Display for Representation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Representation {
    type Err = EventsError;
    fn from_str(s: &str) -> Result<Self> {
        Representation::ALL.into_iter().find(|r| r.name() == s).ok_or_else(|| {
            let known: Vec<&str> = Representation::ALL.iter().map(|r| r.name()).collect();
            EventsError::InvalidArgument(format!("unknown event representation `{s}` (known: {})", known.join(", ")))
        })
    }
}

/// A voxel gridder of either representation, one frame size.
#[derive(Debug, Clone)]
pub enum Gridder {
    Tes(VoxelGridder),
    DsecOfficial(OfficialGridder),
}

impl Gridder {
    pub fn new(representation: Representation, bins: usize, height: usize, width: usize) -> Result<Self> {
        Ok(match representation {
            Representation::Tes => Gridder::Tes(VoxelGridder::new(bins, height, width)?),
            Representation::DsecOfficial => Gridder::DsecOfficial(OfficialGridder::new(bins, height, width)?),
        })
    }

    pub fn representation(&self) -> Representation {
        match self {
            Gridder::Tes(_) => Representation::Tes,
            Gridder::DsecOfficial(_) => Representation::DsecOfficial,
        }
    }

    /// The normalised grid `[bins, height, width]` of `events` in the window `[t0, t1)`.
    pub fn grid(&mut self, events: &Events, t0: i64, t1: i64) -> Result<(VoxelGrid, VoxelDrops)> {
        match self {
            Gridder::Tes(g) => g.grid(events, t0, t1),
            Gridder::DsecOfficial(g) => g.grid(events, t0, t1),
        }
    }

    /// As [`grid`](Self::grid), into `out` (every value of it).
    pub fn grid_into(&mut self, events: &Events, t0: i64, t1: i64, out: &mut [f32]) -> Result<VoxelDrops> {
        match self {
            Gridder::Tes(g) => g.grid_into(events, t0, t1, out),
            Gridder::DsecOfficial(g) => g.grid_into(events, t0, t1, out),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_ones_are_refused() {
        for r in Representation::ALL {
            assert_eq!(r.name().parse::<Representation>().unwrap(), r);
        }
        assert_eq!(Representation::from_config(None).unwrap(), Representation::Tes);
        let e = Representation::from_config(Some("ev-image")).unwrap_err().to_string();
        assert!(e.contains("ev-image") && e.contains("dsec-official"), "{e}");
    }

    #[test]
    fn gridders_differ_where_the_representations_do() {
        // Two events 10 us apart in a 100 us window: the TES grid puts the second near bin 0
        // (window bounds), the official one in the last bin (first / last event).
        let ev = Events::from_arrays(vec![1.0, 2.0], vec![1.0, 1.0], vec![0, 10], vec![1, -1]).unwrap();
        let last_bin_nonzero = |r| {
            let (g, _) = Gridder::new(r, 3, 3, 4).unwrap().grid(&ev, 0, 100).unwrap();
            g.data[2 * 12..].iter().any(|&v| v != 0.0)
        };
        assert!(!last_bin_nonzero(Representation::Tes));
        assert!(last_bin_nonzero(Representation::DsecOfficial));
    }
}
