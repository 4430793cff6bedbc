//! The C-MAC pipeline (paper Algorithm 1), one module per stage.
//!
//! | module | paper | status |
//! |---|---|---|
//! | `segment` | DLCa2Seg | not yet |
//! | `postprocess` | PostProcessCa2Seg (Alg. 2) | not yet |
//! | [`background`] | GenerateBackgroundMesh (Alg. 3) | done |
//! | [`dmtet`] | DMTet (Eq. 1, 4, 5), no optimisation | done |
//! | `remesh` | ConstrainedRemesh (Alg. 5) | not yet |
//! | [`tetrahedralize`] | TetGen + stitching | done |
//! | [`assemble`] | — | done |
//! | [`metrics`] | Tables 1–2 | done |
//! | [`mesh_stage`] | segmentation + heart mesh → calcified heart mesh | done |
//!
//! [`parts`] says which element sets are wall, leaflets and LV; [`report`] holds the
//! per-stage reports.

pub mod assemble;
pub mod background;
pub mod dmtet;
pub mod mesh_stage;
pub mod metrics;
pub mod morphology;
pub mod parts;
pub mod report;
pub mod tetrahedralize;
