//! Triangle surfaces.

use crate::MeshError;

/// A triangle surface: `vertices` #V × 3 (mm), `triangles` #F × 3 indices into `vertices`,
/// counter-clockwise seen from outside (outward normals by the right-hand rule).
///
/// Optional provenance, parallel to the arrays when present:
/// `vertex_node` — the volume-mesh node index each vertex came from (`NO_NODE` for a new
/// vertex); `face_source` — the `(cell, local face)` each triangle came from.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriSurface {
    /// Vertex positions, mm.
    pub vertices: Vec<[f64; 3]>,
    /// Triangles as vertex indices.
    pub triangles: Vec<[u32; 3]>,
    /// Volume-mesh node index per vertex, or [`NO_NODE`].
    pub vertex_node: Option<Vec<u32>>,
    /// `(cell index, local face index)` per triangle.
    pub face_source: Option<Vec<(u32, u8)>>,
}

/// Sentinel in [`TriSurface::vertex_node`]: the vertex is not a volume-mesh node.
pub const NO_NODE: u32 = u32::MAX;

impl TriSurface {
    /// A surface from plain arrays, without provenance.
    pub fn new(vertices: Vec<[f64; 3]>, triangles: Vec<[u32; 3]>) -> TriSurface {
        TriSurface { vertices, triangles, vertex_node: None, face_source: None }
    }

    /// Number of vertices.
    pub fn num_vertices(&self) -> usize {
        self.vertices.len()
    }

    /// Number of triangles.
    pub fn num_triangles(&self) -> usize {
        self.triangles.len()
    }

    /// The three corner positions of triangle `t`.
    #[inline]
    pub fn corners(&self, t: usize) -> [[f64; 3]; 3] {
        self.triangles[t].map(|v| self.vertices[v as usize])
    }

    /// Checks indices in range, no repeated vertex in a triangle, finite coordinates, and
    /// provenance lengths.
    pub fn validate(&self) -> Result<(), MeshError> {
        let n = self.vertices.len();
        for (i, p) in self.vertices.iter().enumerate() {
            if !p.iter().all(|x| x.is_finite()) {
                return Err(MeshError::NonFiniteNode { node: i, node_id: i as u64, coords: *p });
            }
        }
        for (t, tri) in self.triangles.iter().enumerate() {
            if tri.iter().any(|&v| v as usize >= n) {
                return Err(MeshError::BadTriangle { triangle: t, vertices: *tri, reason: "vertex index out of range" });
            }
            if tri[0] == tri[1] || tri[1] == tri[2] || tri[0] == tri[2] {
                return Err(MeshError::BadTriangle { triangle: t, vertices: *tri, reason: "repeated vertex" });
            }
        }
        if let Some(vn) = &self.vertex_node {
            if vn.len() != n {
                return Err(MeshError::LengthMismatch { what: "vertex_node", expected: n, got: vn.len() });
            }
        }
        if let Some(fs) = &self.face_source {
            if fs.len() != self.triangles.len() {
                return Err(MeshError::LengthMismatch {
                    what: "face_source",
                    expected: self.triangles.len(),
                    got: fs.len(),
                });
            }
        }
        Ok(())
    }
}
