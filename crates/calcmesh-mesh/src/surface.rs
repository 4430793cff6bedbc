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
                return Err(MeshError::BadTriangle {
                    triangle: t,
                    vertices: *tri,
                    reason: "vertex index out of range",
                });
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

    /// Axis-aligned bounding box of all vertices (used or not), `None` when there are none.
    pub fn bounding_box(&self) -> Option<([f64; 3], [f64; 3])> {
        crate::mesh::bounding_box(&self.vertices)
    }

    /// The edge-connected components ([`crate::topology::connected_components`]) as
    /// separate surfaces, in component order. Each keeps its triangles in their original
    /// order and its vertices in ascending original index, with `vertex_node` and
    /// `face_source` carried over when present. A vertex where two components touch is
    /// copied into both. Triangles with an out-of-range vertex index are dropped. O(F log F).
    pub fn split_components(&self) -> Vec<TriSurface> {
        let (n, label) = crate::topology::connected_components(self);
        let nv = self.vertices.len();
        let mut tris_of: Vec<Vec<u32>> = vec![Vec::new(); n];
        for (t, &c) in label.iter().enumerate() {
            if self.triangles[t].iter().all(|&v| (v as usize) < nv) {
                tris_of[c as usize].push(t as u32);
            }
        }
        tris_of
            .into_iter()
            .filter(|ts| !ts.is_empty())
            .map(|ts| {
                let mut verts: Vec<u32> = ts.iter().flat_map(|&t| self.triangles[t as usize]).collect();
                verts.sort_unstable();
                verts.dedup();
                let local = |v: u32| verts.binary_search(&v).unwrap() as u32;
                TriSurface {
                    vertices: verts.iter().map(|&v| self.vertices[v as usize]).collect(),
                    triangles: ts.iter().map(|&t| self.triangles[t as usize].map(local)).collect(),
                    vertex_node: self.vertex_node.as_ref().map(|vn| verts.iter().map(|&v| vn[v as usize]).collect()),
                    face_source: self.face_source.as_ref().map(|fs| ts.iter().map(|&t| fs[t as usize]).collect()),
                }
            })
            .collect()
    }

    /// Drops the vertices no triangle uses, keeping the others in order (and
    /// `vertex_node` in step). Returns the map old vertex index → new index, `u32::MAX`
    /// for a removed vertex. An out-of-range index in a triangle becomes `u32::MAX`
    /// (still invalid for [`TriSurface::validate`]). O(V + F).
    pub fn remove_unused_vertices(&mut self) -> Vec<u32> {
        let nv = self.vertices.len();
        let mut map = vec![u32::MAX; nv];
        for t in &self.triangles {
            for &v in t {
                if (v as usize) < nv {
                    map[v as usize] = 0;
                }
            }
        }
        let mut next = 0u32;
        for (old, m) in map.iter_mut().enumerate() {
            if *m == 0 {
                *m = next;
                self.vertices[next as usize] = self.vertices[old];
                if let Some(vn) = &mut self.vertex_node {
                    if old < vn.len() {
                        vn[next as usize] = vn[old];
                    }
                }
                next += 1;
            }
        }
        self.vertices.truncate(next as usize);
        if let Some(vn) = &mut self.vertex_node {
            vn.truncate(next as usize);
        }
        for t in &mut self.triangles {
            *t = t.map(|v| if (v as usize) < nv { map[v as usize] } else { u32::MAX });
        }
        map
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn remove_unused_vertices_keeps_order_and_provenance() {
        let mut s = TriSurface::new(
            vec![[9.0; 3], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [7.0; 3], [0.0, 1.0, 0.0]],
            vec![[1, 2, 4]],
        );
        s.vertex_node = Some(vec![10, 11, 12, 13, 14]);
        let map = s.remove_unused_vertices();
        assert_eq!(map, vec![u32::MAX, 0, 1, u32::MAX, 2]);
        assert_eq!(s.vertices, vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
        assert_eq!(s.triangles, vec![[0, 1, 2]]);
        assert_eq!(s.vertex_node, Some(vec![11, 12, 14]));
        assert!(s.validate().is_ok());
    }

    #[test]
    fn split_components_keeps_provenance() {
        // two separate triangles, the second listed first in the vertex array
        let mut s = TriSurface::new(
            vec![[5.0, 0.0, 0.0], [6.0, 0.0, 0.0], [5.0, 1.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            vec![[3, 4, 5], [0, 1, 2]],
        );
        s.vertex_node = Some(vec![100, 101, 102, 103, 104, 105]);
        s.face_source = Some(vec![(7, 1), (8, 2)]);
        let parts = s.split_components();
        assert_eq!(parts.len(), 2);
        assert_eq!(parts[0].vertices[0], [0.0, 0.0, 0.0]);
        assert_eq!(parts[0].vertex_node, Some(vec![103, 104, 105]));
        assert_eq!(parts[0].face_source, Some(vec![(7, 1)]));
        assert_eq!(parts[1].triangles, vec![[0, 1, 2]]);
        assert_eq!(parts[1].face_source, Some(vec![(8, 2)]));
        assert_eq!(s.bounding_box(), Some(([0.0, 0.0, 0.0], [6.0, 1.0, 0.0])));
    }
}
