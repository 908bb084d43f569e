//! `import_minari`: a Minari dataset directory on the server into a trajectory file.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::jobs::check::{exists, within_dir};
use crate::jobs::limits::Machine;
use crate::jobs::{Ctx, Job, JobEnd, JobError};

/// A Minari dataset directory on the server into a trajectory file.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct ImportMinari {
    pub dataset: String,
}

impl Job for ImportMinari {
    const KIND: &'static str = "import_minari";

    fn check(&self, _: &Machine) -> Result<(), JobError> {
        within_dir(
            "dataset",
            Path::new(&self.dataset),
            &["data/metadata.json", "data/main_data.hdf5"],
        )?;
        exists("dataset", &self.dataset)
    }

    fn run(&self, ctx: &Ctx) -> Result<(), JobEnd> {
        minari(ctx, self)
    }
}

fn minari(ctx: &Ctx, m: &ImportMinari) -> Result<(), JobEnd> {
    let out = ctx.dir.join("trajectories.parquet");
    let s = crate::data::minari::import_to_file(Path::new(&m.dataset), &out, |done, total| {
        let _ = ctx.progress(done as f64 / total.max(1) as f64, "import");
    })?;
    ctx.artifact(
        "trajectories",
        &out,
        None,
        &format!("Minari dataset {}", m.dataset),
    )?;
    ctx.log(format!("imported {:?}", s));
    Ok(())
}
