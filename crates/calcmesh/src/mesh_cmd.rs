//! `calcmesh mesh --seg SEG --heart HEART --out DIR`: segmentation + heart mesh →
//! calcified heart mesh (the meshing core: background, DMTet, TetGen, stitching, assembly).

use anyhow::{Context, Result};
use calcmesh_io::{image, mesh_io, nifti, surface_io};
use calcmesh_mesh::{volume::Scalar, Volume, VolumeMesh};
use calcmesh_pipeline::mesh_stage::{self, MeshParams, MeshStageError};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The configuration file (`calcmesh.toml`): one table per stage.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// `[mesh]`: the meshing core.
    pub mesh: MeshParams,
}

impl Config {
    /// Reads a TOML configuration; a missing path gives the defaults.
    pub fn load(path: Option<&Path>) -> Result<Config> {
        let Some(path) = path else { return Ok(Config::default()) };
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("{}: not a valid calcmesh configuration", path.display()))
    }
}

/// The stage an error of the meshing core comes from (for the report).
pub fn failed_stage(e: &MeshStageError) -> &'static str {
    match e {
        MeshStageError::Heart(_) | MeshStageError::Parts(_) => "input",
        MeshStageError::Segmentation(_) | MeshStageError::BadParams(_) => "prepare",
        MeshStageError::Background(_) => "background",
        MeshStageError::Dmtet(_) => "dmtet",
        MeshStageError::Tetrahedralize(_) => "tetrahedralize",
        MeshStageError::Assemble(_) => "assemble",
        _ => "mesh",
    }
}

/// Outputs of one run, removed again if a later one fails (a failed run leaves no mesh).
struct Outputs {
    written: Vec<PathBuf>,
    done: bool,
}

impl Outputs {
    fn add(&mut self, p: PathBuf, r: Result<(), calcmesh_io::IoError>) -> Result<()> {
        r?;
        self.written.push(p);
        Ok(())
    }
}

impl Drop for Outputs {
    fn drop(&mut self) {
        if !self.done {
            for p in &self.written {
                let _ = std::fs::remove_file(p);
            }
        }
    }
}

/// Runs the meshing core and writes `calcified.{inp,vtu,msh}`, `calcification_surface.ply`,
/// `y_ca2.nii.gz`, `config.toml` (the effective configuration) and `report.json` into
/// `out`. On failure `report.json` names the stage and the reason and no mesh is written.
pub fn run(seg_path: &Path, heart_path: &Path, out: &Path, config: &Config, quiet: bool) -> Result<bool> {
    let stages = crate::progress::Stages::new(&["read inputs", "mesh"], quiet);
    stages.start("read inputs");
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let seg = image::read_image(seg_path)?.volume;
    let heart = mesh_io::read_mesh(heart_path)?;
    let config_text = toml::to_string_pretty(config).context("serialising the configuration")?;
    calcmesh_io::atomic::write_atomic(&out.join("config.toml"), |w| w.write_all(config_text.as_bytes()))?;
    stages.start("mesh");
    mesh_and_write(&seg, &heart, out, &config.mesh)
}

/// Runs the meshing core on in-memory inputs and writes its outputs into `out` (see
/// [`run`]).
pub fn mesh_and_write<T: Scalar>(seg: &Volume<T>, heart: &VolumeMesh, out: &Path, params: &MeshParams) -> Result<bool> {
    let result = mesh_stage::mesh(seg, heart, params);
    let output = match result {
        Ok(o) => o,
        Err(e) => {
            let stage = failed_stage(&e);
            let report = serde_json::json!({
                "success": false,
                "failed_stage": stage,
                "error": format!("{e:#}"),
            });
            write_json(&out.join("report.json"), &report)?;
            return Err(anyhow::Error::new(e))
                .with_context(|| format!("stage {stage} failed; see {}", out.join("report.json").display()));
        }
    };
    let mut outputs = Outputs { written: Vec::new(), done: false };
    for name in ["calcified.inp", "calcified.vtu", "calcified.msh"] {
        let p = out.join(name);
        let r = mesh_io::write_mesh(&p, &output.mesh);
        outputs.add(p, r)?;
    }
    let p = out.join("calcification_surface.ply");
    let r = surface_io::write_ply(&p, &output.calc_surface);
    outputs.add(p, r)?;
    if let Some(y) = &output.y_ca2 {
        let p = out.join("y_ca2.nii.gz");
        let r = nifti::write_nifti(&p, y, nifti::NiftiKind::Label);
        outputs.add(p, r)?;
    }
    let mut report = serde_json::to_value(&output.report).context("serialising the report")?;
    if let Some(obj) = report.as_object_mut() {
        obj.insert("success".into(), output.report.metrics.success.into());
    }
    write_json(&out.join("report.json"), &report)?;
    outputs.done = true;
    Ok(output.report.metrics.success)
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    calcmesh_io::atomic::write_atomic(path, |w| w.write_all(text.as_bytes()))?;
    Ok(())
}
