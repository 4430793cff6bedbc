//! The calcmesh data model: everything the pipeline passes between stages.
//!
//! * [`Volume`] — a scalar image on a regular grid with a 4×4 voxel→world affine (mm).
//! * [`VolumeMesh`] — a mixed-cell volumetric mesh (tet4, hex8, wedge6, pyramid5, plus
//!   shell tri3/quad4) that keeps the node and element ids and the named sets of the
//!   file it came from.
//! * [`TriSurface`] — a triangle surface, with topology, orientation, self-intersection
//!   and quality queries in [`topology`], [`intersect`] and [`quality`], and closest-point
//!   and inside queries in [`spatial`].
//!
//! No module of this crate does file I/O; readers and writers live in `calcmesh-io`.
//!
//! ```
//! use calcmesh_mesh::{Volume, Affine};
//! let v = Volume::from_fn([4, 4, 4], Affine::scaling([0.5, 0.5, 0.5]), |i, _, _| i as f32);
//! // voxel centres sit at integer indices: voxel (2,0,0) is at x = 1 mm
//! assert_eq!(v.voxel_to_world([2.0, 0.0, 0.0]), [1.0, 0.0, 0.0]);
//! assert!((v.sample_trilinear([0.75, 0.0, 0.0]) - 1.5).abs() < 1e-6);
//! ```

pub mod affine;
pub(crate) mod face_index;
pub mod intersect;
pub mod isosurface;
pub mod mesh;
mod predicates;
pub mod quality;
pub mod rng;
pub mod shapes;
pub mod spatial;
pub mod surface;
pub mod tet;
pub mod topology;
pub mod union_find;
pub mod vec3;
pub mod volume;
pub mod voxelize;

pub use affine::Affine;
pub use mesh::{CellKind, NamedSet, VolumeMesh};
pub use surface::TriSurface;
pub use volume::Volume;

/// Errors found by the `validate()` checks and by constructors of this crate.
///
/// Every variant names the offending ids so that a user can open the mesh and find the
/// problem from the message alone.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum MeshError {
    /// A cell refers to a node index that does not exist.
    #[error(
        "element {element_id} (cell index {cell}) refers to node index {node}, but the mesh has only {num_nodes} nodes"
    )]
    NodeOutOfRange {
        /// Cell index.
        cell: usize,
        /// Element id from the file.
        element_id: u64,
        /// The bad node index.
        node: usize,
        /// Number of nodes.
        num_nodes: usize,
    },
    /// A node coordinate is NaN or infinite.
    #[error("node {node_id} (index {node}) has a non-finite coordinate {coords:?}")]
    NonFiniteNode {
        /// Node index.
        node: usize,
        /// Node id from the file.
        node_id: u64,
        /// The coordinates.
        coords: [f64; 3],
    },
    /// Two nodes share one id.
    #[error("node id {id} is used twice (node indices {first} and {second})")]
    DuplicateNodeId {
        /// The id.
        id: u64,
        /// First index.
        first: usize,
        /// Second index.
        second: usize,
    },
    /// Two elements share one id.
    #[error("element id {id} is used twice (cell indices {first} and {second})")]
    DuplicateElementId {
        /// The id.
        id: u64,
        /// First index.
        first: usize,
        /// Second index.
        second: usize,
    },
    /// A cell has the wrong number of nodes for its kind.
    #[error("element {element_id} (cell index {cell}) is a {kind:?} with {got} nodes; expected {expected}")]
    WrongNodeCount {
        /// Cell index.
        cell: usize,
        /// Element id.
        element_id: u64,
        /// Cell kind.
        kind: CellKind,
        /// Nodes given.
        got: usize,
        /// Nodes expected.
        expected: usize,
    },
    /// A cell uses one node twice.
    #[error("element {element_id} (cell index {cell}) uses node index {node} twice")]
    RepeatedNode {
        /// Cell index.
        cell: usize,
        /// Element id.
        element_id: u64,
        /// The node index.
        node: usize,
    },
    /// A volume cell has non-positive volume at some corner.
    #[error("element {element_id} (cell index {cell}) is inverted or degenerate (scaled Jacobian {scaled_jacobian:.3} at its worst corner)")]
    InvertedCell {
        /// Cell index.
        cell: usize,
        /// Element id.
        element_id: u64,
        /// Minimum corner scaled Jacobian.
        scaled_jacobian: f64,
    },
    /// A set refers to a missing member.
    #[error("set {set:?} refers to index {index}, but there are only {len} entries")]
    SetOutOfRange {
        /// The set's name.
        set: String,
        /// The bad member index.
        index: usize,
        /// Number of nodes or cells.
        len: usize,
    },
    /// Parallel arrays have different lengths.
    #[error("{what}: expected {expected} entries, found {got}")]
    LengthMismatch {
        /// Which array.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Found length.
        got: usize,
    },
    /// A triangle of a surface refers to a missing vertex, or repeats one.
    #[error("triangle {triangle} {vertices:?} is invalid: {reason}")]
    BadTriangle {
        /// Triangle index.
        triangle: usize,
        /// Its vertices.
        vertices: [u32; 3],
        /// What is wrong.
        reason: &'static str,
    },
    /// The affine of a volume is singular or not finite.
    #[error("the voxel-to-world affine is not usable: {0}")]
    BadAffine(String),
    /// An edge is carried by more than two triangles where a 2-manifold is required
    /// (for instance by [`topology::orient_consistently`]). Split the surface at that edge
    /// or orient its components one at a time.
    #[error("edge {edge:?} (vertex indices) is shared by {} triangles {triangles:?}; an edge-manifold surface is required here", triangles.len())]
    NonManifoldEdge {
        /// The edge's two vertex indices, smaller first.
        edge: [u32; 2],
        /// The triangles that carry it.
        triangles: Vec<u32>,
    },
    /// A connected surface cannot be given one orientation (a Möbius strip, or two sheets
    /// glued with a twist): orienting outward from one triangle contradicts itself across
    /// this edge.
    #[error(
        "the surface is not orientable: triangles {triangles:?} cannot agree across edge {edge:?} (vertex indices)"
    )]
    NonOrientable {
        /// The edge's two vertex indices, smaller first.
        edge: [u32; 2],
        /// The two triangles that disagree.
        triangles: [u32; 2],
    },
}
