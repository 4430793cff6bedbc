//! The C-MAC pipeline (paper Algorithm 1): one entry point, [`calcify::calcify`], over one
//! module per stage.
//!
//! ```text
//! calcify(Input, heart, &Config) ─► check_inputs ─► segment ─► postprocess ─► mesh_stage::mesh
//!   (prepare ─► background ─► dmtet (+ dmtet_opt) ─► remesh ─► tetrahedralize (+ improve)
//!    ─► assemble ─► metrics) ─► Calcified
//! ```
//!
//! | module | paper | what |
//! |---|---|---|
//! | [`calcify`] | Algorithm 1 | the entry point: input, configuration, one report |
//! | [`config`] | — | the configuration schema: one table per stage, ranges checked |
//! | [`heart_check`] | — | the heart mesh's check: what is refused, what is reported; its frame |
//! | [`segment`] | DLCa2Seg | luminal-attenuation-adaptive threshold (the U-Net is the `calcmesh-unet` crate, a [`calcify::Segmenter`]) |
//! | [`postprocess`] | PostProcessCa2Seg (Alg. 2) | y0 → y_ca2 on the 3× grid |
//! | [`background`] | GenerateBackgroundMesh (Alg. 3) | the background tetrahedra around the heart surface |
//! | [`dmtet`] | DMTet (Eq. 1, 4, 5) | the calcification surface on the background |
//! | [`dmtet_opt`] | DMTetOpt (Alg. 4, Eq. 6) | its optimisation |
//! | [`remesh`] | ConstrainedRemesh (Alg. 5) | remeshing, every candidate tetrahedralised |
//! | [`tetrahedralize`] | TetGen + stitching | calcification tetrahedra on the heart's nodes |
//! | [`improve`] | — | each solid's tetrahedra improved: interior, peel, nudge, sliver flips, surface smoothing |
//! | [`assemble`] | — | heart + calcification → one mesh |
//! | [`metrics`] | Tables 1–2 | quality and agreement with y_ca2 |
//! | [`mesh_stage`] | — | segmentation + heart mesh → calcified heart mesh (the meshing core) |
//!
//! [`parts`] says which element sets are wall, leaflets and LV; [`report`] holds the
//! per-stage reports; [`morphology`] and [`seg_metrics`] serve the segmentation stages.

pub mod assemble;
pub mod background;
pub mod calcify;
pub mod config;
pub mod deck;
pub mod dmtet;
pub mod dmtet_opt;
pub mod heart_check;
pub mod improve;
pub mod mesh_stage;
pub mod metrics;
pub mod morphology;
mod params;
pub mod parts;
pub mod postprocess;
pub mod remesh;
pub mod report;
pub mod seg_metrics;
pub mod segment;
pub mod side;
pub mod tetrahedralize;
