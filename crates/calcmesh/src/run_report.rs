//! `report.json`'s types, which live in the pipeline crate so that every writer of a run's
//! output set (this CLI, the Python package) writes the same layout.

pub use calcmesh_pipeline::calcify::run_report::{Inputs, PictureInfo, RunReport, REPORT_SCHEMA_VERSION};
