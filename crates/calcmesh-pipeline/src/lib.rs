//! The C-MAC pipeline (paper Algorithm 1), one module per stage.
//!
//! | module | paper | status |
//! |---|---|---|
//! | [`segment`] | DLCa2Seg: luminal-attenuation-adaptive threshold (the U-Net is the `calcmesh-unet` crate) | done |
//! | [`postprocess`] | PostProcessCa2Seg (Alg. 2) | done |
//! | [`background`] | GenerateBackgroundMesh (Alg. 3) | done |
//! | [`dmtet`] | DMTet (Eq. 1, 4, 5) | done |
//! | [`dmtet_opt`] | DMTetOpt (Alg. 4, Eq. 6) | done |
//! | [`remesh`] | ConstrainedRemesh (Alg. 5) | done |
//! | [`tetrahedralize`] | TetGen + stitching | done |
//! | [`improve`] | each solid's tetrahedra improved: interior, peel, nudge, sliver flips, surface smoothing | done |
//! | [`assemble`] | — | done |
//! | [`metrics`] | Tables 1–2 | done |
//! | [`mesh_stage`] | segmentation + heart mesh → calcified heart mesh | done |
//!
//! [`parts`] says which element sets are wall, leaflets and LV; [`report`] holds the
//! per-stage reports; [`morphology`] and [`seg_metrics`] serve the segmentation stages.

pub mod assemble;
pub mod background;
pub mod dmtet;
pub mod dmtet_opt;
pub mod improve;
pub mod mesh_stage;
pub mod metrics;
pub mod morphology;
mod params;
pub mod parts;
pub mod postprocess;
pub mod remesh;
pub mod report;
mod rng;
pub mod seg_metrics;
pub mod segment;
pub mod tetrahedralize;
