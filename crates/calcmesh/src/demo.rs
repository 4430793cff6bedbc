//! `calcmesh demo`: the built-in phantom through every stage that exists today.
//!
//! phantom → threshold segmentation (y0) → PostProcessCa2Seg (y_ca2, 3× grid) → meshing
//! core (background, DMTet, TetGen, stitching, assembly) → files, with the phantom's
//! preview pictures. Stages that do not exist yet are named at the end.

use crate::mesh_cmd;
use crate::progress::Stages;
use anyhow::{Context, Result};
use calcmesh_io::nifti::{write_nifti, NiftiKind};
use calcmesh_phantom::{generate, PhantomParams, Preset};
use calcmesh_pipeline::{postprocess, segment};
use std::path::Path;
use std::time::Instant;

/// Runs the demo into `out`; returns whether the mesh passed every check.
pub fn run(out: &Path, preset: Preset, seed: u64, quiet: bool) -> Result<bool> {
    let t0 = Instant::now();
    let stages = Stages::new(&["phantom", "segment", "postprocess", "mesh"], quiet);
    stages.start("phantom");
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let params = PhantomParams { seed, preset, ..PhantomParams::default() };
    let phantom = generate(&params).context("generating the phantom")?;
    let pdir = out.join("phantom");
    phantom.write(&pdir, true).context("writing the phantom")?;
    stages.println(format!(
        "phantom ({preset}, seed {seed}) written to {} in {:.2} s",
        pdir.display(),
        t0.elapsed().as_secs_f64()
    ));

    let config = mesh_cmd::Config::default();
    let parts = &config.mesh.parts;
    stages.start("segment");
    let t = Instant::now();
    let seg = segment::threshold(&phantom.image, &phantom.heart, parts, &segment::ThresholdParams::default())
        .context("stage segment failed")?;
    write_nifti(&out.join("y0.nii.gz"), &seg.y0, NiftiKind::Label)?;
    stages.println(format!(
        "segment: adaptive threshold {:.0} HU (lumen {:.0} ± {:.0} HU), {} voxels in {:.2} s",
        seg.report.threshold_hu,
        seg.report.lumen_mean_hu,
        seg.report.lumen_sd_hu,
        seg.report.voxels,
        t.elapsed().as_secs_f64()
    ));

    stages.start("postprocess");
    let t = Instant::now();
    let post = postprocess::postprocess(&seg.y0, &phantom.heart, parts, &postprocess::PostprocessParams::default())
        .context("stage postprocess failed")?;
    stages.println(format!(
        "postprocess: y_ca2 {} voxels on the 3x grid in {:.2} s",
        post.y_ca2.data.iter().filter(|&&v| v != 0).count(),
        t.elapsed().as_secs_f64()
    ));

    // y_ca2 is already on the fine grid: the mesher must not refine it again.
    let mut mesh_params = config.mesh.clone();
    mesh_params.resample_factor = 1;
    stages.start("mesh");
    let t = Instant::now();
    let ok = mesh_cmd::mesh_and_write(&post.y_ca2, &phantom.heart, out, &mesh_params)
        .with_context(|| format!("meshing; see {}", out.join("report.json").display()))?;
    stages.println(format!(
        "mesh: calcified heart mesh in {:.2} s (whole demo {:.2} s)",
        t.elapsed().as_secs_f64(),
        t0.elapsed().as_secs_f64()
    ));
    drop(stages);
    println!("outputs: {}", out.display());
    println!("  calcified.inp / calcified.vtu / calcified.msh, calcification_surface.ply, y0.nii.gz, y_ca2.nii.gz, report.json");
    println!("  phantom/ (image, heart mesh, truth) with preview PNGs");
    println!("not built yet: DMTet optimisation and constrained remeshing (issue 5), the U-Net segmenter (issue 7), report.html with pictures (issue 8)");
    Ok(ok)
}
