//! Test harness for `tes run --protocol clip:N` (tests/test_protocol.py): the clips done by hand
//! through the libraries, none of the CLI's protocol code. For each clip, the windows
//! `[end - window, end)` are read from the DSEC folder's two cameras (`DsecCamera::read_window`,
//! rectified), gridded with the package's representation (`Gridder`) and run through a fresh
//! stream of the package (`tes_runtime`), oldest first; the last window's disparity is kept.
//!
//! Usage: `clip_by_hand PKG DSEC_SEQ OUT.npy WINDOW_US E1,E2,..,EN [E1,..,EN ...]`
//! (one argument per clip: its windows' end times in us, oldest first). Writes
//! `[clips, H, W]` float32.

use anyhow::{bail, Context, Result};
use ndarray::{ArrayD, IxDyn};
use std::path::PathBuf;
use tes_events::dsec::DsecCamera;
use tes_events::{Camera, Gridder, Representation, SensorSize};
use tes_runtime::{Backend, Model, ModelOptions};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 5 {
        bail!("usage: clip_by_hand PKG DSEC_SEQ OUT.npy WINDOW_US E1,..,EN [E1,..,EN ...]");
    }
    let (pkg, seq, out) = (PathBuf::from(&args[0]), PathBuf::from(&args[1]), PathBuf::from(&args[2]));
    let window_us: i64 = args[3].parse().context("WINDOW_US")?;
    let clips: Vec<Vec<i64>> = args[4..]
        .iter()
        .map(|c| c.split(',').map(|e| e.parse::<i64>().context("window end")).collect::<Result<Vec<_>>>())
        .collect::<Result<_>>()?;

    let model = Model::load(&pkg, Backend::Ort, &ModelOptions { intra_threads: 2, ..Default::default() })?;
    let size = model.input_size();
    let sensor = SensorSize { height: size.height as usize, width: size.width as usize };
    let name = model.config().get("representation").and_then(|v| v.as_str());
    let representation = Representation::from_config(name)?;
    let mut gridder = Gridder::new(representation, model.bins(), sensor.height, sensor.width)?;
    let camera = |c: Camera, side: &str| -> Result<DsecCamera> {
        let dir = seq.join("events").join(side);
        Ok(DsecCamera::open(c, &dir.join("events.h5"), Some(&dir.join("rectify_map.h5")), sensor)?)
    };
    let (left, right) = (camera(Camera::Left, "left")?, camera(Camera::Right, "right")?);

    let mut data = Vec::new();
    for ends in &clips {
        let mut stream = model.stream();
        let mut last = None;
        for &end in ends {
            let mut dropped = 0;
            let mut grid = |cam: &DsecCamera| -> Result<ArrayD<f32>> {
                let ev = cam.read_window(end - window_us, end, &mut dropped)?;
                let (v, _) = gridder.grid(&ev, end - window_us, end)?;
                Ok(ArrayD::from_shape_vec(IxDyn(&[v.bins, sensor.height, sensor.width]), v.data)?)
            };
            let (l, r) = (grid(&left)?, grid(&right)?);
            last = Some(stream.step(l.view(), r.view())?);
        }
        let disp = last.context("a clip without windows")?;
        data.extend(disp.iter().copied());
    }
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}, {}), }}",
        clips.len(),
        sensor.height,
        sensor.width
    );
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(&out, bytes).with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}
