//! Cohort evaluations of calcmesh, behind the CLI's `eval-*` commands. Each module has
//! its `clap` arguments and a `run` that takes the configuration the CLI read from
//! `--config` (the schema of `calcmesh run`, [`calcmesh_pipeline::config::Config`]), so an
//! evaluation measures exactly what a run of that file would do.
//!
//! | module | command | what |
//! |---|---|---|
//! | [`eval_mesh`] | `calcmesh eval-mesh` | the ablation of the paper's Table 2 (DMTetOpt, ConstrainedRemesh) |
//! | [`eval_seg`] | `calcmesh eval-seg` | the paper's Table 1 columns for each segmenter, with and without post-processing |
//! | [`seg_study`] | `calcmesh eval-seg-study` | PostProcessCa2Seg on a degraded truth; the threshold segmenter per preset, its errors and ceilings |
//! | [`quality`] | `calcmesh eval-quality` | where the bad calcification tetrahedra are (corner patterns, surface angle bounds) |
//!
//! Meshing goes through [`calcmesh_pipeline::calcify::calcify`] only (the library's one
//! door to Algorithm 1), so no evaluation re-implements a stage sequence. This crate does
//! not depend on the U-Net: a build with it passes its segmenter to [`eval_seg::run`].

pub mod batch;
pub mod checks;
pub mod child;
pub mod eval_mesh;
pub mod eval_seg;
pub mod quality;
pub mod seg_study;
