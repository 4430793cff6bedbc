//! The C-MAC pipeline (paper Algorithm 1), one module per stage.
//!
//! | module | paper | status |
//! |---|---|---|
//! | `segment` | DLCa2Seg | not yet |
//! | `postprocess` | PostProcessCa2Seg (Alg. 2) | not yet |
//! | `background` | GenerateBackgroundMesh (Alg. 3) | not yet |
//! | `dmtet` | DMTet / DMTetOpt (Alg. 4) | not yet |
//! | `remesh` | ConstrainedRemesh (Alg. 5) | not yet |
//! | `tetrahedralize` | TetGen + stitching | not yet |
//! | `assemble` | — | not yet |
//! | `metrics` | Tables 1–2 | not yet |

pub mod morphology;
pub mod seg_metrics;
