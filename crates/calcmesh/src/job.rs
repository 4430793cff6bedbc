//! One `run` / `mesh` / `demo` job: its inputs, configuration and output folder, the
//! names of the files it writes there and the check that none of them is an input, and
//! what it has computed so far.

use crate::mesh_cmd::{checked_config, Config};
use anyhow::{Context, Result};
use calcmesh_mesh::{TriSurface, Volume, VolumeMesh};
use calcmesh_pipeline::parts::Role;
use std::path::PathBuf;

pub use calcmesh_pipeline::calcify::run_report::{
    CONFIG_FILE, DECK_FILE, MESH_FILES, OUTPUT_FILES, REPORT_HTML, REPORT_JSON, SURFACE_FILE, Y0_FILE, YCA2_FILE,
};

/// One run: inputs, configuration, output folder.
#[derive(Clone, Debug)]
pub struct Job {
    /// The command, for the report (`run`, `mesh`, `demo`).
    pub command: &'static str,
    /// The CTA (required to segment; otherwise only drawn): a file, or a DICOM folder or
    /// DICOMDIR.
    pub image: Option<PathBuf>,
    /// `--series UID`: the DICOM series of the `image` folder to read.
    pub series: Option<String>,
    /// The heart mesh.
    pub heart: PathBuf,
    /// A segmentation to use instead of segmenting.
    pub seg: Option<PathBuf>,
    /// The segmentation is y_ca2 already.
    pub seg_fine: bool,
    /// Output folder.
    pub out: PathBuf,
    /// Effective configuration.
    pub config: Config,
    /// Where the configuration file came from, if any.
    pub config_file: Option<PathBuf>,
    /// The memory budget of each read.
    pub limits: calcmesh_io::limits::Limits,
    /// No progress bars, no summary.
    pub quiet: bool,
}

impl Job {
    /// The inputs, by role.
    fn inputs(&self) -> calcmesh_io::outputs::InputFiles {
        let mut f = calcmesh_io::outputs::InputFiles::new();
        f.add_opt("image", self.image.as_deref())
            .add("heart mesh", &self.heart)
            .add_opt("segmentation", self.seg.as_deref())
            .add_opt("configuration", self.config_file.as_deref());
        if let Some(m) = &self.config.segment.model {
            f.add("U-Net model", m);
        }
        f
    }

    /// Refuses the run when any file it may write into the output folder is one of its
    /// inputs (through symlinks and hard links too), before anything is read or written;
    /// `config.toml` may be the `--config` file, which is then kept and not written.
    pub fn check_outputs(&self) -> Result<()> {
        let inputs = self.inputs();
        for name in OUTPUT_FILES {
            let p = self.out.join(name);
            if name == CONFIG_FILE && self.config_is_output() {
                continue;
            }
            inputs.check(&p).with_context(|| format!("--out {}", self.out.display()))?;
        }
        Ok(())
    }

    /// True when `OUT/config.toml` is the `--config` file itself.
    pub fn config_is_output(&self) -> bool {
        let Some(cf) = &self.config_file else { return false };
        let mut f = calcmesh_io::outputs::InputFiles::new();
        f.add("configuration", cf);
        f.find(&self.out.join(CONFIG_FILE)).is_some()
    }
}

/// Everything computed so far (what the pictures and the failure report can use).
#[derive(Default)]
pub struct State {
    /// The CTA.
    pub image: Option<Volume<f32>>,
    /// The heart.
    pub heart: Option<VolumeMesh>,
    /// Role per heart cell.
    pub roles: Option<Vec<Role>>,
    /// Boundary surface of the heart (valve tissue and LV), with provenance.
    pub heart_surface: Option<TriSurface>,
    /// The valve figure's heart part, drawn while the pipeline ran.
    pub valve_heart: Option<calcmesh_viz::figures::ValveHeart>,
    /// The segmentation read from --seg.
    pub seg_input: Option<Volume<f32>>,
    /// y0.
    pub y0: Option<Volume<u8>>,
    /// The y_ca2 that was meshed (post-processed, resampled or given).
    pub y_ca2: Option<Volume<u8>>,
    /// y_ca2 came from post-processing.
    pub postprocessed: bool,
    /// The calcified heart mesh and the calcification surface.
    pub calcified: Option<(VolumeMesh, TriSurface)>,
}

/// The `run` / `mesh` job: the configuration file (or the defaults) with the stage flags
/// applied on top.
#[allow(clippy::too_many_arguments)]
pub fn pipeline_job(
    command: &'static str,
    image: Option<PathBuf>,
    heart: PathBuf,
    seg: Option<PathBuf>,
    seg_fine: bool,
    out: PathBuf,
    config_file: Option<PathBuf>,
    flags: &crate::mesh_cmd::StageFlags,
    max_memory: Option<&str>,
    quiet: bool,
) -> anyhow::Result<Job> {
    let mut job = Job {
        command,
        image,
        series: None,
        heart,
        seg,
        seg_fine,
        out,
        config: crate::mesh_cmd::Config::default(),
        config_file,
        limits: calcmesh_io::limits::Limits::default(),
        quiet,
    };
    // before anything is read or written: no output may be an input
    job.check_outputs()?;
    job.config = checked_config(job.config_file.as_deref(), Some(flags), max_memory)?;
    job.limits = crate::mesh_cmd::read_limits(&job.config.limits, None)?;
    Ok(job)
}

/// Refuses `out` when it resolves to one of `inputs` (`(role, path)`), before anything is
/// read or written.
pub fn check_output(out: &std::path::Path, inputs: &[(&str, Option<&std::path::Path>)]) -> anyhow::Result<()> {
    let mut files = calcmesh_io::outputs::InputFiles::new();
    for (role, p) in inputs {
        files.add_opt(role, *p);
    }
    Ok(files.check(out)?)
}
