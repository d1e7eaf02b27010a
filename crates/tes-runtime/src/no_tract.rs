//! What takes the tract executor's place in a build without the `tract` feature (the demo's
//! lean build): a graph that cannot be built, so asking for tract is a typed error.

use crate::error::{Result, RuntimeError};
use ndarray::ArrayD;
use tes_model::pb;

/// No value of this type exists: [`TractGraph::new`] always refuses.
pub(crate) enum TractGraph {}

impl TractGraph {
    pub fn new(_model: &pb::ModelProto, _label: String) -> Result<Self> {
        Err(RuntimeError::BackendNotBuilt { backend: "tract" })
    }

    pub fn run(&self, _inputs: &[(&str, &ArrayD<f32>)], _outputs: &[String]) -> Result<Vec<ArrayD<f32>>> {
        match *self {}
    }
}
