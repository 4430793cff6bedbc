//! The DMTet background mesh (paper: GenerateBackgroundMesh, Algorithm 3).
//!
//! ```text
//! S_aorta  ← ExtractAortaSurf(M_heart)    boundary faces of the wall + leaflet cells
//! S_offset ← OffsetSurf(M_heart)          closed manifold around everything within d
//! M_prelim ← TetGenAndHollow(S_aorta, S_offset)   -pY…: boundary kept, heart interior removed
//! M_bg     ← CreateFakeElems(M_prelim)    one fake node joined to every boundary triangle
//! ```
//!
//! # Heart surface
//! [`topology::boundary_surface`] of the wall and leaflet cells ([`Role`]) in the working
//! region ([`region`]: those within the region margin of the calcification, or all of them
//! with [`Region::WholeHeart`]), quads split by the one `split_quad` rule. It must be closed
//! and consistently oriented (edges carried by 4 or 6 triangles, where a leaflet meets the
//! wall along a line of shared nodes, are accepted: TetGen takes such a PLC); otherwise
//! [`BackgroundError::BadHeartSurface`] names the offending elements and faces. Cells whose
//! faces cross other tissue are left out of it, and kept at a clearance ([`region`]).
//!
//! # Offset surface
//! The level set `{ D = L }` of the distance `D` to the heart surface, sampled exactly
//! (closest point on the triangles, [`TriangleBvh`]) at the nodes of a coarse grid of
//! spacing `g` and contoured by marching tetrahedra on the grid's Kuhn subdivision
//! ([`calcmesh_mesh::isosurface::grid_isosurface`]), then Taubin-smoothed with every vertex's total
//! displacement clamped to `s = g/2`. With the offset distance `d`:
//!
//! * `D` is 1-Lipschitz, so the piecewise-linear interpolant differs from `D` by at most
//!   `√3·g` inside a grid cell. Choosing `L = d + √3·g + s + g/10` makes every point within
//!   `d` of the heart strictly inside the surface, and every point of the surface at least
//!   `L − √3·g − s > d` away from the heart: it never touches it.
//! * Marching tetrahedra on a tetrahedral grid gives a closed, oriented 2-manifold (no
//!   ambiguous cases); the surface may have inner components (cavities of the lumen farther
//!   than `L` from any tissue), which bound the domain as well.
//!
//! The default `g = d/4` gives a few thousand triangles for the default phantom.
//!
//! # Tetrahedralisation and hollowing
//! TetGen (`-pYq…`, `Y`: no Steiner point on either surface, so every heart triangle is a
//! background face) meshes the union of both surfaces, with one hole point inside each
//! heart component (a cell centroid) and each cavity. Quality and size come from two
//! sources tied to the y_ca2 (3×) grid spacing `h`: TetGen's radius–edge bound `q`, and,
//! where the caller passes the segmentation, a body-centred-cubic lattice of extra points
//! of spacing `refine_spacing·h` around every calcified voxel (points closer to the heart
//! than `refine_clearance` spacings, inside tissue or outside the offset are dropped).
//! The lattice gives well-shaped tetrahedra exactly where DMTet needs resolution and puts
//! interior nodes into leaflet–wall gaps and commissures wider than about one lattice
//! spacing; narrower gaps are handled by the boundary rule of the `dmtet` stage. The far
//! field stays coarse, which keeps the mesh small (TetGen's own grading).
//!
//! Hollowing does not trust the hole points alone: the tetrahedra are grouped into regions
//! separated by PLC faces (flood fill over TetGen's neighbours) and a region is kept when
//! one of its tetrahedron centroids is inside the offset surface and outside the heart
//! (exact crossing-number tests).
//!
//! # Small components
//! DMTet sees calcification only through the SDF at the background nodes: a component
//! with no interior node where `y > ½` (and no heart node whose probe exceeds ½) yields no
//! surface, or a sliver shell hugging the heart that holds no voxel. The lattice above
//! (0.83 mm for a 1.25 mm image) with its clearance (0.29 mm off the heart) misses most
//! components below about 20 y_ca2 voxels and thin caps 0.2–0.8 mm above the tissue,
//! and a finer lattice everywhere would multiply the background's size.
//!
//! So every 26-connected component of the mask with at most
//! [`BackgroundParams::small_component_voxels`] voxels (default 64, a 4 × 4 × 4 block,
//! 1.7 mm for a 1.25 mm image) gets one node at the centre of each of its voxels and, with
//! [`BackgroundParams::small_component_shell`] (default on), of each empty voxel among
//! their 26 neighbours; nodes inside the tissue, farther than the offset, or closer to
//! the heart than [`BackgroundParams::small_component_clearance`] spacings (0.1 mm) are
//! dropped, the rest jittered by 10⁻³ voxel. `y` is 1 at a calcified voxel's centre and
//! 0 at an empty one's, so DMTet's vertices fall half-way between them, on the voxel
//! faces. Lattice points within ¾ voxel of such a node are dropped (they would make
//! slivers). The component's DMTet surface joins the heart through the heart nodes next to
//! its inside nodes (Eq. 5: an edge to a zero-valued heart node ends at that node), so it
//! is kept at stitching. Components above the threshold are resolved by the lattice; a
//! thin cap that is part of a large component is not treated here.
//!
//! The price is poorly shaped tetrahedra in components of a few voxels; the failures
//! this fixes and what it costs are measured in `docs/evaluation.md (stage notes)`.
//!
//! # Fake elements
//! One fake node `F` (placed at the heart's centroid; it is never used geometrically) and
//! one fake tetrahedron `[a, b, c, F]` per boundary triangle `(a, b, c)` of the hollowed
//! mesh, oriented so that `(a, b, c)` points out of the domain; `F` is "beyond" every
//! boundary face, so the domain plus the fake cone is a closed 3-pseudomanifold.
//!
//! # Node order and roles
//! `nodes[i]` for `i < heart_surface.num_vertices()` is heart-surface vertex `i`, with
//! bit-identical coordinates (`heart_node[i] = heart_surface.vertex_node[i]`); then the
//! offset-surface vertices; then the interior (TetGen Steiner, lattice and small-component)
//! nodes; the fake node last.

pub mod region;

pub use region::{DefectRegion, Region};

use crate::parts::{CellRoles, Role};
use crate::report::StageReport;
use calcmesh_mesh::isosurface::{grid_isosurface, KUHN_NEIGHBOURS};
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::tet::{orient, TET_FACES};
use calcmesh_mesh::union_find::UnionFind;
use calcmesh_mesh::vec3::{norm, sub};
use calcmesh_mesh::{intersect, topology, Affine, TriSurface, Volume, VolumeMesh};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

/// Marker of heart-surface triangles in the TetGen PLC.
pub const HEART_MARKER: i32 = 1;
/// Marker of offset-surface triangles in the TetGen PLC.
pub const OFFSET_MARKER: i32 = 2;
/// Sentinel for "no triangle" in [`BackgroundMesh::boundary_heart_triangle`].
pub const NO_TRIANGLE: u32 = u32::MAX;

/// A background node: an index into [`BackgroundMesh::nodes`]. Typed where background
/// nodes meet another index space in a signature (DMTet's merge key `VertexKey`, indexed
/// by output vertex); the mesh's own buffers keep raw `u32`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct BgNode(pub u32);

impl BgNode {
    /// The index into the node buffers.
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// What a background node is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum NodeRole {
    /// A vertex of the heart surface (a heart mesh node, see [`BackgroundMesh::heart_node`]).
    HeartBoundary,
    /// A vertex of the offset surface.
    OffsetBoundary,
    /// A node strictly inside the domain.
    Interior,
    /// The fake node of the fake tetrahedra.
    Fake,
}

/// Parameters of [`background`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BackgroundParams {
    /// Offset distance `d` in image voxel spacings (paper: 10).
    pub offset_voxels: f64,
    /// Grid spacing `g` of the offset distance field as a fraction of `d`. Default 0.25.
    pub offset_grid_fraction: f64,
    /// Taubin smoothing iterations of the offset surface (each a λ and a μ step). Default 10.
    pub offset_smoothing_iterations: usize,
    /// TetGen radius–edge ratio bound (`q`), or none. With `Y`, TetGen's quality
    /// refinement is slow (it may not split boundary faces) and the refinement lattice
    /// already shapes the tetrahedra where calcification is (docs/evaluation.md has the
    /// measured trade-off). Default none.
    pub quality_ratio: Option<f64>,
    /// TetGen minimum dihedral angle bound in degrees (`q ratio/angle`, only with
    /// `quality_ratio`); 0 leaves TetGen's default. Default 0.
    pub min_dihedral_deg: f64,
    /// Spacing of the refinement lattice around the calcification, in y_ca2 (3×) grid
    /// spacings. Default 2.0 (for a 1.25 mm image: 0.83 mm).
    pub refine_spacing: f64,
    /// Lattice points are placed within this many lattice spacings of a calcified voxel.
    /// Default 1.5.
    pub refine_margin: f64,
    /// Lattice points closer to the heart surface than this many lattice spacings are
    /// dropped (they would make slivers against the heart triangles). Default 0.35.
    pub refine_clearance: f64,
    /// Connected components (26-connected) of the calcification mask with at most this
    /// many y_ca2 voxels get a background node at every voxel centre outside the tissue
    /// (see "Small components" in the [module docs](self)); 0 turns this off. Default 64.
    pub small_component_voxels: usize,
    /// Voxel-centre nodes of small components closer to the heart surface than this many
    /// y_ca2 spacings are dropped. Default 0.25.
    pub small_component_clearance: f64,
    /// Also put a node at the centre of every empty voxel next to a small component (the
    /// same filters), so its surface runs along the voxel faces. Default true.
    pub small_component_shell: bool,
    /// Optional bound on every tetrahedron's volume, mm³ (TetGen `a`). Default none.
    pub max_volume_mm3: Option<f64>,
    /// Refuse heart surfaces with self-intersections (an O(F log F) check). Default true.
    pub check_self_intersections: bool,
    /// Time limit of the TetGen call, seconds. Default 120.
    pub tetgen_timeout_s: f64,
    /// The tissue the background is built around: `"calcification"`, the wall and
    /// leaflet cells within `region_margin_voxels` of it, or `"whole_heart"` (the paper's;
    /// see [`region`]). Default `"calcification"`.
    pub region: Region,
    /// The working region's margin around the calcification, in image voxel spacings (at
    /// least the refinement lattice's reach). Default 3.
    pub region_margin_voxels: f64,
    /// Clearance the calcification keeps from heart cells left out for crossing faces,
    /// in y_ca2 voxels (see [`region`]). Default 1.5.
    pub defect_clearance_voxels: f64,
}

impl BackgroundParams {
    /// Checks every field's range (the error names the key).
    pub fn validate(&self) -> Result<(), BackgroundError> {
        use crate::params::{above, at_most, in_range, MAX_SECONDS};
        (|| {
            above("offset_voxels", self.offset_voxels, 0.0, 50.0)?;
            above("offset_grid_fraction", self.offset_grid_fraction, 0.0, 1.0)?;
            at_most("offset_smoothing_iterations", self.offset_smoothing_iterations, 1000)?;
            if let Some(q) = self.quality_ratio {
                in_range("quality_ratio", q, 1.0, 10.0)?;
            }
            in_range("min_dihedral_deg", self.min_dihedral_deg, 0.0, 30.0)?;
            above("refine_spacing", self.refine_spacing, 0.0, 100.0)?;
            in_range("refine_margin", self.refine_margin, 0.0, 100.0)?;
            in_range("refine_clearance", self.refine_clearance, 0.0, 10.0)?;
            at_most("small_component_voxels", self.small_component_voxels, 100_000)?;
            in_range("small_component_clearance", self.small_component_clearance, 0.0, 10.0)?;
            if let Some(v) = self.max_volume_mm3 {
                above("max_volume_mm3", v, 0.0, 1e9)?;
            }
            in_range("region_margin_voxels", self.region_margin_voxels, 0.0, 100.0)?;
            in_range("defect_clearance_voxels", self.defect_clearance_voxels, 0.0, 20.0)?;
            above("tetgen_timeout_s", self.tetgen_timeout_s, 0.0, MAX_SECONDS)
        })()
        .map_err(BackgroundError::BadParams)
    }
}

impl Default for BackgroundParams {
    fn default() -> Self {
        BackgroundParams {
            offset_voxels: 10.0,
            offset_grid_fraction: 0.25,
            offset_smoothing_iterations: 10,
            quality_ratio: None,
            min_dihedral_deg: 0.0,
            refine_spacing: 2.0,
            refine_margin: 1.5,
            refine_clearance: 0.35,
            small_component_voxels: 64,
            small_component_clearance: 0.25,
            small_component_shell: true,
            max_volume_mm3: None,
            check_self_intersections: true,
            tetgen_timeout_s: 120.0,
            region: Region::Calcification,
            region_margin_voxels: 3.0,
            defect_clearance_voxels: 1.5,
        }
    }
}

/// Errors of [`background`] and [`BackgroundMesh::from_tets`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BackgroundError {
    /// The wall + leaflet surface cannot bound a TetGen domain.
    #[error("the aortic wall + leaflet surface is {problem}: {details}. Fix the heart mesh (the elements named) or its element sets")]
    BadHeartSurface {
        /// `"open"`, `"inconsistently oriented"`, `"self-intersecting"`, `"empty"`, `"inside out"`.
        problem: &'static str,
        /// The offending faces as `element <id> face <k>`, and edges as node ids.
        details: String,
        /// Element ids of the offending faces (first few).
        elements: Vec<u64>,
    },
    /// The offset surface could not be made clean (a bug or extreme input).
    #[error("offset surface: {0}")]
    Offset(String),
    /// TetGen failed.
    #[error("TetGen failed on the background PLC ({switches}): {source}")]
    Tetgen {
        /// The switches used.
        switches: String,
        /// TetGen's error.
        #[source]
        source: calcmesh_tetgen::TetgenError,
    },
    /// The tetrahedra do not form the expected domain.
    #[error("background mesh is inconsistent: {0}")]
    Inconsistent(String),
    /// Parameters out of range.
    #[error("invalid background parameter: {0}")]
    BadParams(String),
    /// Heart cells whose faces cross other tissue lie inside a calcification component:
    /// its contact with the tissue cannot be made.
    #[error(
        "heart elements {elements:?} cross other tissue inside calcification component {component}: \
         {given_up} of its {voxels} voxels lie within the clearance of these elements, so it cannot \
         be meshed against the tissue. Fix the crossing faces of these elements (a leaflet cutting \
         into the wall, or cusps crossing at a commissure) in the heart mesh"
    )]
    DefectInCalcification {
        /// The calcification component (1-based, raster order of its first voxel).
        component: usize,
        /// Element ids of the crossing cells (first few).
        elements: Vec<u64>,
        /// The component's voxels within the clearance.
        given_up: usize,
        /// The component's voxels.
        voxels: usize,
    },
}

/// The hollowed, faked background mesh (see the [module docs](self)).
///
/// Shapes: `nodes`, `roles`, `heart_node` #N (the fake node last); `tets`
/// #T = `num_domain_tets` domain tetrahedra (positive volume) followed by one fake
/// tetrahedron `[a, b, c, fake_node]` per `boundary_faces[k] = [a, b, c]`.
#[derive(Clone, Debug, Default)]
pub struct BackgroundMesh {
    /// Node positions, mm.
    pub nodes: Vec<[f64; 3]>,
    /// Role per node.
    pub roles: Vec<NodeRole>,
    /// Heart mesh node index per node, or [`NO_NODE`] (offset, interior and fake nodes).
    pub heart_node: Vec<u32>,
    /// Domain tetrahedra, then fake tetrahedra.
    pub tets: Vec<[u32; 4]>,
    /// Number of domain tetrahedra (the first entries of `tets`).
    pub num_domain_tets: usize,
    /// Index of the fake node.
    pub fake_node: u32,
    /// Boundary triangles of the domain, right-hand normal pointing out of the domain;
    /// fake tetrahedron `k` is `tets[num_domain_tets + k]`, built on face `k`.
    pub boundary_faces: Vec<[u32; 3]>,
    /// Per boundary face: the heart-surface triangle it is (reversed), or [`NO_TRIANGLE`]
    /// for offset faces.
    pub boundary_heart_triangle: Vec<u32>,
    /// The heart surface (wall + leaflets), outward from the tissue; its vertex `i` is
    /// background node `i`; `vertex_node`, `face_source` filled.
    pub heart_surface: TriSurface,
    /// The offset surface, outward from the domain; its vertex `i` is background node
    /// `heart_surface.num_vertices() + i`.
    pub offset_surface: TriSurface,
    /// Heart cells left out of `heart_surface` because their faces cross other tissue,
    /// by defect region (see [`region`]): cell indices, crossing pairs.
    pub defects: Vec<(Vec<u32>, usize)>,
    /// Heart-boundary nodes of the faces next to those cells (sorted): DMTet takes them as
    /// strictly outside, so no calcification surface ends on them (set by
    /// [`region::apply_defect_clearance`]).
    pub defect_nodes: Vec<u32>,
    /// Timings, counts and warnings.
    pub report: StageReport,
}

impl BackgroundMesh {
    /// Number of nodes including the fake node.
    pub fn num_nodes(&self) -> usize {
        self.nodes.len()
    }

    /// The domain tetrahedra (no fake ones).
    pub fn domain_tets(&self) -> &[[u32; 4]] {
        &self.tets[..self.num_domain_tets]
    }

    /// True for a fake tetrahedron index.
    pub fn is_fake_tet(&self, t: usize) -> bool {
        t >= self.num_domain_tets
    }

    /// Builds the fake elements and checks a hollowed domain mesh.
    ///
    /// `nodes` (without the fake node), `roles` and `heart_node` are parallel; heart
    /// surface vertex `i` must be node `i` and offset vertex `j` node
    /// `heart_surface.num_vertices() + j`. `domain_tets` are oriented positively here
    /// (exact `orient3d`); a flat tetrahedron is an error. Checks: every boundary face of
    /// the tetrahedra has only boundary nodes; every boundary face made of heart nodes is
    /// a heart triangle and every heart triangle is exactly one boundary face.
    pub fn from_tets(
        mut nodes: Vec<[f64; 3]>,
        mut roles: Vec<NodeRole>,
        mut heart_node: Vec<u32>,
        mut domain_tets: Vec<[u32; 4]>,
        heart_surface: TriSurface,
        offset_surface: TriSurface,
    ) -> Result<BackgroundMesh, BackgroundError> {
        let n = nodes.len();
        if roles.len() != n || heart_node.len() != n {
            return Err(BackgroundError::Inconsistent("nodes, roles and heart_node differ in length".into()));
        }
        let nh = heart_surface.num_vertices();
        if nh > n || nh + offset_surface.num_vertices() > n {
            return Err(BackgroundError::Inconsistent("fewer nodes than surface vertices".into()));
        }
        orient_positively(&nodes, &mut domain_tets)?;
        let boundary_faces = boundary_faces(&domain_tets)?;
        let boundary_heart_triangle = match_heart_triangles(&boundary_faces, &roles, &heart_surface)?;
        // the fake node and the fake tetrahedra
        let fake_node = n as u32;
        nodes.push(vertex_centroid(&heart_surface));
        roles.push(NodeRole::Fake);
        heart_node.push(NO_NODE);
        let num_domain_tets = domain_tets.len();
        let mut tets = domain_tets;
        tets.extend(boundary_faces.iter().map(|f| [f[0], f[1], f[2], fake_node]));
        let mut report = StageReport::new("background");
        report.count("domain_tets", num_domain_tets);
        report.count("fake_tets", boundary_faces.len());
        report.count("nodes", nodes.len());
        Ok(BackgroundMesh {
            nodes,
            roles,
            heart_node,
            tets,
            num_domain_tets,
            fake_node,
            boundary_faces,
            boundary_heart_triangle,
            heart_surface,
            offset_surface,
            defects: Vec::new(),
            defect_nodes: Vec::new(),
            report,
        })
    }
}

/// Swaps two corners of every negatively oriented tetrahedron (exact `orient3d`); an
/// error for a flat one or one that refers to a missing node.
fn orient_positively(nodes: &[[f64; 3]], tets: &mut [[u32; 4]]) -> Result<(), BackgroundError> {
    for t in tets.iter_mut() {
        if t.iter().any(|&v| v as usize >= nodes.len()) {
            return Err(BackgroundError::Inconsistent(format!("tetrahedron {t:?} refers to a missing node")));
        }
        let o = orient(nodes[t[0] as usize], nodes[t[1] as usize], nodes[t[2] as usize], nodes[t[3] as usize]);
        if o == 0.0 {
            return Err(BackgroundError::Inconsistent(format!("tetrahedron {t:?} is flat")));
        }
        if o < 0.0 {
            t.swap(1, 2);
        }
    }
    Ok(())
}

/// The faces of `tets` that appear once, oriented outward ([`TET_FACES`]), in the order
/// of their sorted node triples; an error for a face shared by more than two.
fn boundary_faces(tets: &[[u32; 4]]) -> Result<Vec<[u32; 3]>, BackgroundError> {
    let mut faces: Vec<([u32; 3], u32)> = Vec::with_capacity(tets.len() * 4);
    for (ti, t) in tets.iter().enumerate() {
        for (f, lf) in TET_FACES.iter().enumerate() {
            let mut k = [t[lf[0]], t[lf[1]], t[lf[2]]];
            k.sort_unstable();
            faces.push((k, (ti * 4 + f) as u32));
        }
    }
    faces.par_sort_unstable();
    let mut boundary_faces: Vec<[u32; 3]> = Vec::new();
    let mut i = 0;
    while i < faces.len() {
        let mut j = i + 1;
        while j < faces.len() && faces[j].0 == faces[i].0 {
            j += 1;
        }
        match j - i {
            1 => {
                let code = faces[i].1 as usize;
                let (t, f) = (code / 4, code % 4);
                let lf = TET_FACES[f];
                let tet = tets[t];
                boundary_faces.push([tet[lf[0]], tet[lf[1]], tet[lf[2]]]);
            }
            2 => {}
            m => {
                return Err(BackgroundError::Inconsistent(format!("face {:?} is shared by {m} tetrahedra", faces[i].0)))
            }
        }
        i = j;
    }
    Ok(boundary_faces)
}

/// Per boundary face: the heart triangle it is, or [`NO_TRIANGLE`]. An error when a
/// face has an interior or fake node, when a face of three heart nodes is no heart
/// triangle, or when a heart triangle is not exactly one boundary face.
fn match_heart_triangles(
    boundary_faces: &[[u32; 3]],
    roles: &[NodeRole],
    heart_surface: &TriSurface,
) -> Result<Vec<u32>, BackgroundError> {
    let mut heart_keys: Vec<([u32; 3], u32)> = heart_surface
        .triangles
        .iter()
        .enumerate()
        .map(|(t, tri)| {
            let mut k = *tri;
            k.sort_unstable();
            (k, t as u32)
        })
        .collect();
    heart_keys.sort_unstable();
    let mut heart_used = vec![0u32; heart_surface.num_triangles()];
    let mut boundary_heart_triangle = Vec::with_capacity(boundary_faces.len());
    for f in boundary_faces {
        if f.iter().any(|&v| matches!(roles[v as usize], NodeRole::Interior | NodeRole::Fake)) {
            return Err(BackgroundError::Inconsistent(format!(
                "boundary face {f:?} has an interior node: the domain has a hole that is not the heart or the outside"
            )));
        }
        let mut k = *f;
        k.sort_unstable();
        if f.iter().all(|&v| roles[v as usize] == NodeRole::HeartBoundary) {
            match heart_keys.binary_search_by(|e| e.0.cmp(&k)) {
                Ok(p) => {
                    let t = heart_keys[p].1;
                    heart_used[t as usize] += 1;
                    boundary_heart_triangle.push(t);
                }
                Err(_) => {
                    return Err(BackgroundError::Inconsistent(format!(
                        "boundary face {f:?} joins three heart nodes but is not a heart triangle"
                    )))
                }
            }
        } else {
            boundary_heart_triangle.push(NO_TRIANGLE);
        }
    }
    if let Some(t) = heart_used.iter().position(|&c| c != 1) {
        return Err(BackgroundError::Inconsistent(format!(
            "heart triangle {t} {:?} borders the domain {} times (expected once)",
            heart_surface.triangles[t], heart_used[t]
        )));
    }
    Ok(boundary_heart_triangle)
}

/// The mean of a surface's vertices (the origin for none): where the fake node sits.
fn vertex_centroid(s: &TriSurface) -> [f64; 3] {
    let nh = s.num_vertices();
    if nh > 0 {
        let mut c = [0.0; 3];
        for p in &s.vertices {
            for a in 0..3 {
                c[a] += p[a] / nh as f64;
            }
        }
        c
    } else {
        [0.0; 3]
    }
}

/// The wall + leaflet surface of `heart`, checked (see the [module docs](self)).
pub fn heart_surface(
    heart: &VolumeMesh,
    roles: &CellRoles,
    check_self_intersections: bool,
) -> Result<TriSurface, BackgroundError> {
    let select: Vec<bool> =
        (0..heart.num_cells()).map(|c| roles.roles.get(c).is_some_and(|r| r.is_valve_tissue())).collect();
    let s = topology::boundary_surface(heart, |c| select[c]);
    check_heart_topology(heart, &s)?;
    if check_self_intersections {
        let pairs = intersect::self_intersections(&s);
        if !pairs.is_empty() {
            return Err(intersection_error(heart, &s, &pairs));
        }
    }
    Ok(s)
}

/// `element <id> face <k>` of surface triangle `t` (and the element id), or
/// `triangle <t>` for a surface without face sources.
fn face_name(heart: &VolumeMesh, s: &TriSurface, t: u32) -> (u64, String) {
    match &s.face_source {
        Some(fs) => {
            let (c, f) = fs[t as usize];
            let id = heart.cell_ids[c as usize];
            (id, format!("element {id} face {}", f + 1))
        }
        None => (0, format!("triangle {t}")),
    }
}

/// The error naming the first few intersecting triangle `pairs` of heart surface `s`.
pub(crate) fn intersection_error(heart: &VolumeMesh, s: &TriSurface, pairs: &[[u32; 2]]) -> BackgroundError {
    let mut ids = Vec::new();
    let d: Vec<String> = pairs
        .iter()
        .take(8)
        .map(|p| {
            let (ia, a) = face_name(heart, s, p[0]);
            let (ib, b) = face_name(heart, s, p[1]);
            ids.push(ia);
            ids.push(ib);
            format!("{a} × {b}")
        })
        .collect();
    ids.sort_unstable();
    ids.dedup();
    BackgroundError::BadHeartSurface {
        problem: "self-intersecting",
        details: format!("{} intersecting triangle pair(s): {}", pairs.len(), d.join("; ")),
        elements: ids,
    }
}

/// Refuses a heart surface `s` (the boundary of some of `heart`'s cells) that is empty,
/// open, inconsistently oriented or inside out, naming the elements.
pub(crate) fn check_heart_topology(heart: &VolumeMesh, s: &TriSurface) -> Result<(), BackgroundError> {
    let node_id = |v: u32| -> u64 {
        match &s.vertex_node {
            Some(vn) => heart.node_ids[vn[v as usize] as usize],
            None => v as u64,
        }
    };
    if s.num_triangles() == 0 {
        return Err(BackgroundError::BadHeartSurface {
            problem: "empty",
            details: "no wall or leaflet solid cell has a boundary face".into(),
            elements: vec![],
        });
    }
    let rep = topology::check_surface(s);
    let describe = |edges: &[topology::EdgeIssue]| -> (String, Vec<u64>) {
        let mut parts = Vec::new();
        let mut ids = Vec::new();
        for e in edges.iter().take(8) {
            let names: Vec<String> = e
                .triangles
                .iter()
                .map(|&t| {
                    let (id, n) = face_name(heart, s, t);
                    ids.push(id);
                    n
                })
                .collect();
            parts.push(format!(
                "edge between nodes {} and {} ({})",
                node_id(e.vertices[0]),
                node_id(e.vertices[1]),
                names.join(", ")
            ));
        }
        ids.sort_unstable();
        ids.dedup();
        (parts.join("; "), ids)
    };
    if !rep.closed {
        let (d, ids) = describe(&rep.open_edges);
        return Err(BackgroundError::BadHeartSurface {
            problem: "open",
            details: format!("{} open edge(s): {d}", rep.num_open_edges),
            elements: ids,
        });
    }
    if !rep.oriented {
        let (d, ids) = describe(&rep.misoriented_edges);
        return Err(BackgroundError::BadHeartSurface {
            problem: "inconsistently oriented",
            details: format!(
                "{} edge(s) used twice in one direction (inverted elements?): {d}",
                rep.num_misoriented_edges
            ),
            elements: ids,
        });
    }
    if rep.enclosed_volume <= 0.0 {
        return Err(BackgroundError::BadHeartSurface {
            problem: "inside out",
            details: format!("the enclosed volume is {:.3} mm³ (the elements are inverted)", rep.enclosed_volume),
            elements: vec![],
        });
    }
    Ok(())
}

/// The offset surface and what was measured while making it.
#[derive(Clone, Debug)]
pub struct OffsetSurface {
    /// Closed oriented manifold, outward from the domain (outer component outward, cavity
    /// components pointing into their cavity).
    pub surface: TriSurface,
    /// One point strictly inside each cavity (inner component) of the level set.
    pub cavity_points: Vec<[f64; 3]>,
    /// The iso-level `L` used, mm.
    pub level: f64,
    /// Smallest distance of an offset vertex to the heart surface, mm.
    pub min_distance: f64,
}

/// Builds the offset surface around `heart` (see the [module docs](self)): every point
/// within `offset` mm of the heart surface is strictly inside it, and it never comes
/// closer than `offset` to the heart.
pub fn offset_surface(
    heart: &TriSurface,
    bvh: &TriangleBvh,
    offset: f64,
    grid: f64,
    smoothing_iterations: usize,
) -> Result<OffsetSurface, BackgroundError> {
    if !(offset > 0.0 && grid > 0.0 && offset.is_finite() && grid.is_finite()) {
        return Err(BackgroundError::BadParams(format!("offset {offset} mm and grid {grid} mm must be positive")));
    }
    let Some((lo, hi)) = calcmesh_mesh::mesh::bounding_box(&heart.vertices) else {
        return Err(BackgroundError::Offset("empty heart surface".into()));
    };
    let smooth_clamp = 0.5 * grid;
    let level = offset + 3f64.sqrt() * grid + smooth_clamp + 0.1 * grid;
    let margin = level + 2.0 * grid;
    let origin = [lo[0] - margin, lo[1] - margin, lo[2] - margin];
    let dims = [0, 1, 2].map(|a| ((hi[a] - lo[a] + 2.0 * margin) / grid).ceil() as usize + 1);
    let affine = Affine::from_parts([[grid, 0.0, 0.0], [0.0, grid, 0.0], [0.0, 0.0, grid]], origin);
    // inside = L - D > 0; the grid border is outside by construction (D > L there)
    let n = dims[0] * dims[1] * dims[2];
    let values: Vec<f32> = (0..n)
        .into_par_iter()
        .map(|idx| {
            let i = idx % dims[0];
            let j = (idx / dims[0]) % dims[1];
            let k = idx / (dims[0] * dims[1]);
            let p = affine.apply([i as f64, j as f64, k as f64]);
            let d = bvh.closest_point_within(p, level + 2.0 * grid).map_or(level + 2.0 * grid, |c| c.0);
            let v = level - d;
            // keep values off the level so that no crossing sits exactly on a grid node
            let v = if v == 0.0 { -1e-6 } else { v };
            v as f32
        })
        .collect();
    let field = Volume::from_data(dims, affine, values).map_err(|e| BackgroundError::Offset(e.to_string()))?;
    let mut surface = grid_isosurface(&field, 0.0);
    if surface.num_triangles() == 0 {
        return Err(BackgroundError::Offset("the distance field has no level set".into()));
    }
    taubin_smooth(&mut surface, smoothing_iterations, smooth_clamp);
    let rep = topology::check_surface(&surface);
    if !rep.is_closed_manifold() {
        return Err(BackgroundError::Offset(format!("not a closed manifold: {rep}")));
    }
    // cavities: connected components of the outside grid nodes not reaching the border
    let cavity_points = cavity_points(&field);
    let min_distance = surface.vertices.par_iter().map(|&p| bvh.distance(p)).reduce(|| f64::INFINITY, f64::min);
    if min_distance.is_nan() || min_distance <= offset {
        return Err(BackgroundError::Offset(format!(
            "an offset vertex is {min_distance:.4} mm from the heart, less than the offset {offset:.4} mm"
        )));
    }
    Ok(OffsetSurface { surface, cavity_points, level, min_distance })
}

/// Taubin λ|μ smoothing (λ = 0.5, μ = −0.53) over the vertex neighbourhoods, each
/// vertex's total displacement clamped to `clamp`.
fn taubin_smooth(s: &mut TriSurface, iterations: usize, clamp: f64) {
    if iterations == 0 {
        return;
    }
    let nv = s.num_vertices();
    let mut nbr: Vec<Vec<u32>> = vec![Vec::new(); nv];
    for t in &s.triangles {
        for e in 0..3 {
            let (a, b) = (t[e] as usize, t[(e + 1) % 3]);
            nbr[a].push(b);
        }
    }
    for l in nbr.iter_mut() {
        l.sort_unstable();
        l.dedup();
    }
    let orig = s.vertices.clone();
    for it in 0..2 * iterations {
        let f = if it % 2 == 0 { 0.5 } else { -0.53 };
        let cur = s.vertices.clone();
        s.vertices = (0..nv)
            .into_par_iter()
            .map(|v| {
                let l = &nbr[v];
                if l.is_empty() {
                    return cur[v];
                }
                let mut c = [0.0; 3];
                for &w in l {
                    for a in 0..3 {
                        c[a] += cur[w as usize][a];
                    }
                }
                let mut p = [0.0; 3];
                for a in 0..3 {
                    p[a] = cur[v][a] + f * (c[a] / l.len() as f64 - cur[v][a]);
                }
                let d = sub(p, orig[v]);
                let dl = norm(d);
                if dl > clamp {
                    for a in 0..3 {
                        p[a] = orig[v][a] + d[a] * clamp / dl;
                    }
                }
                p
            })
            .collect();
    }
}

/// A point in every cavity: connected components (over the Kuhn lattice's 14
/// neighbours, the connectivity marching tetrahedra separates) of the grid nodes with
/// value ≤ 0 that do not touch the grid border; for each, its node of lowest value.
fn cavity_points(field: &Volume<f32>) -> Vec<[f64; 3]> {
    let d = field.dims;
    let n = field.len();
    let mut comp = vec![u32::MAX; n];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    let mut next = 0u32;
    for start in 0..n {
        if field.data[start] > 0.0 || comp[start] != u32::MAX {
            continue;
        }
        let mut border = false;
        let mut best = (f32::INFINITY, start);
        comp[start] = next;
        stack.push(start);
        while let Some(v) = stack.pop() {
            let [i, j, k] = field.ijk(v);
            if i == 0 || j == 0 || k == 0 || i + 1 == d[0] || j + 1 == d[1] || k + 1 == d[2] {
                border = true;
            }
            if field.data[v] < best.0 {
                best = (field.data[v], v);
            }
            for o in KUHN_NEIGHBOURS {
                let (ni, nj, nk) = (i as i64 + o[0], j as i64 + o[1], k as i64 + o[2]);
                if ni < 0 || nj < 0 || nk < 0 || ni >= d[0] as i64 || nj >= d[1] as i64 || nk >= d[2] as i64 {
                    continue;
                }
                let w = field.index(ni as usize, nj as usize, nk as usize);
                if field.data[w] <= 0.0 && comp[w] == u32::MAX {
                    comp[w] = next;
                    stack.push(w);
                }
            }
        }
        if !border {
            let [i, j, k] = field.ijk(best.1);
            out.push(field.voxel_to_world([i as f64, j as f64, k as f64]));
        }
        next += 1;
    }
    out
}

/// Refinement points: a body-centred-cubic lattice of spacing `spacing` (world axes,
/// anchored at the world origin so it does not depend on the crop) within
/// `margin` of every voxel of `mask` that is set.
pub fn lattice_points_near(mask: &Volume<u8>, spacing: f64, margin: f64) -> Vec<[f64; 3]> {
    let mut cells: Vec<[i64; 3]> = Vec::new();
    let r = (margin / spacing).ceil() as i64;
    for (idx, &m) in mask.data.iter().enumerate() {
        if m == 0 {
            continue;
        }
        let [i, j, k] = mask.ijk(idx);
        let p = mask.voxel_to_world([i as f64, j as f64, k as f64]);
        let c = p.map(|x| (x / spacing).floor() as i64);
        for dz in -r..=r {
            for dy in -r..=r {
                for dx in -r..=r {
                    cells.push([c[0] + dx, c[1] + dy, c[2] + dz]);
                }
            }
        }
        if cells.len() > 4_000_000 {
            cells.sort_unstable();
            cells.dedup();
        }
    }
    cells.sort_unstable();
    cells.dedup();
    // a deterministic jitter of 1e-3 spacings breaks the lattice's exact coplanarities
    let jitter = |c: [i64; 3], k: u64| -> [f64; 3] {
        let h = (c[0] as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (c[1] as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
            ^ (c[2] as u64).wrapping_mul(0x1656_67B1_9E37_79F9)
            ^ k;
        jitter3(h, spacing)
    };
    let mut pts = Vec::with_capacity(cells.len() * 2);
    for c in &cells {
        let base = c.map(|x| x as f64 * spacing);
        let (j0, j1) = (jitter(*c, 1), jitter(*c, 2));
        pts.push([base[0] + j0[0], base[1] + j0[1], base[2] + j0[2]]);
        pts.push([base[0] + 0.5 * spacing + j1[0], base[1] + 0.5 * spacing + j1[1], base[2] + 0.5 * spacing + j1[2]]);
    }
    pts
}

/// Three deterministic offsets in ±½·10⁻³·`scale` from the hash state `h` (a
/// multiply–xorshift finaliser per coordinate): the jitter that breaks the exact
/// coplanarities of lattice and voxel-centre nodes.
fn jitter3(mut h: u64, scale: f64) -> [f64; 3] {
    [0, 1, 2].map(|_| {
        h ^= h >> 33;
        h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
        h ^= h >> 29;
        ((h >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 1e-3 * scale
    })
}

/// Nodes for the small components of `mask` (see "Small components" in the
/// [module docs](self)): the centre of every voxel of a 26-connected component of at most
/// `max_voxels` voxels that is outside the heart surface, within `offset` of it and at
/// least `clearance` mm away from it, jittered by 10⁻³ voxel; with the voxel indices of
/// the points (sorted, parallel to the points).
pub fn small_component_points(
    mask: &Volume<u8>,
    heart: &TriangleBvh,
    offset: f64,
    max_voxels: usize,
    clearance: f64,
    shell: bool,
) -> (Vec<[f64; 3]>, Vec<[i64; 3]>) {
    let labels = crate::morphology::label_components(mask);
    let small: Vec<bool> = labels.sizes.iter().map(|&s| s as usize <= max_voxels).collect();
    let mut cand: Vec<usize> =
        (0..mask.len()).filter(|&i| labels.labels[i] != 0 && small[labels.labels[i] as usize - 1]).collect();
    if shell {
        // the empty voxels among their 26 neighbours: outside nodes half a voxel from the
        // calcified ones put the surface on the voxel faces
        let d = mask.dims.map(|x| x as i64);
        let mut empty = Vec::new();
        for &i in &cand {
            let p = mask.ijk(i).map(|x| x as i64);
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let q = [p[0] + dx, p[1] + dy, p[2] + dz];
                        if (0..3).all(|a| q[a] >= 0 && q[a] < d[a]) {
                            let j = mask.index(q[0] as usize, q[1] as usize, q[2] as usize);
                            if mask.data[j] == 0 {
                                empty.push(j);
                            }
                        }
                    }
                }
            }
        }
        cand.extend(empty);
        cand.sort_unstable();
        cand.dedup();
    }
    let h = mask.spacing().iter().cloned().fold(f64::INFINITY, f64::min);
    let mut pts: Vec<([i64; 3], [f64; 3])> = cand
        .into_par_iter()
        .filter_map(|i| {
            let [a, b, c] = mask.ijk(i);
            let key = [a as i64, b as i64, c as i64];
            let mut p = mask.voxel_to_world([a as f64, b as f64, c as f64]);
            let j = jitter3((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5851_F42D_4C95_7F2D, h);
            for (x, d) in p.iter_mut().zip(j) {
                *x += d;
            }
            let d = heart.closest_point_within(p, offset).map(|c| c.0)?;
            (d >= clearance && heart.crossing_number(p) == Some(0)).then_some((key, p))
        })
        .collect();
    pts.sort_by_key(|x| x.0);
    pts.into_iter().map(|(k, p)| (p, k)).unzip()
}

/// The background mesh for `heart` (see the [module docs](self)).
///
/// * `roles`: cell roles from [`crate::parts::PartMap::classify`];
/// * `image_spacing`: the image's voxel spacing, mm (the offset is
///   `offset_voxels · image_spacing`);
/// * `fine_spacing`: the y_ca2 (3×) grid spacing `h`, mm;
/// * `refine`: the calcification mask on that grid, when known: lattice points are added
///   around it (see [`BackgroundParams::refine_spacing`]).
pub fn background(
    heart: &VolumeMesh,
    roles: &CellRoles,
    image_spacing: f64,
    fine_spacing: f64,
    refine: Option<&Volume<u8>>,
    params: &BackgroundParams,
) -> Result<BackgroundMesh, BackgroundError> {
    let _span = tracing::info_span!("background").entered();
    let t0 = Instant::now();
    check_spacings(image_spacing, fine_spacing, params)?;
    let mut report = StageReport::new("background");
    let t = Instant::now();
    let points = refine.map(region::foreground_points);
    let margin = region::region_margin(image_spacing, fine_spacing, params);
    let cells = region::region_cells(heart, roles, params.region, points.as_deref(), margin);
    let sel = region::select_surface(heart, roles, cells, params.check_self_intersections)?;
    let hs = sel.surface;
    report.count("tissue_cells", sel.tissue_cells);
    report.count("region_cells", sel.cells.iter().filter(|&&c| c).count());
    report.value("region_margin_mm", margin);
    report.count("defect_cells", sel.defects.iter().map(|d| d.0.len()).sum());
    report.step("heart_surface", t);
    let t = Instant::now();
    let bvh = TriangleBvh::new(&hs);
    let offset = params.offset_voxels * image_spacing;
    let mut off =
        offset_surface(&hs, &bvh, offset, params.offset_grid_fraction * offset, params.offset_smoothing_iterations)?;
    report.step("offset_surface", t);
    report.value("offset_mm", offset);
    report.value("offset_level_mm", off.level);
    report.value("offset_min_distance_mm", off.min_distance);
    report.count("heart_triangles", hs.num_triangles());
    report.count("offset_triangles", off.surface.num_triangles());

    // hole points: one cell centroid per connected component of the tissue cells
    let holes = tissue_hole_points(heart, &sel.cells);
    let off_bvh = TriangleBvh::new(&off.surface);
    let mut all_holes = holes.clone();
    all_holes.extend(off.cavity_points.iter().copied().filter(|&p| off_bvh.crossing_number(p) == Some(0)));

    // refinement lattice
    let t = Instant::now();
    let refinement = match refine {
        Some(mask) => refinement_points(mask, &bvh, offset, fine_spacing, params, &mut report),
        None => Refinement::default(),
    };
    report.count("refine_points", refinement.lattice.len() + refinement.small.len());
    report.step("refine_points", t);

    // TetGen
    let t = Instant::now();
    let (nh, no) = (hs.num_vertices(), off.surface.num_vertices());
    // the moved lattice points at least `d` from the heart and offset surfaces, with the
    // small-component points; moved only when TetGen failed with the lattice as it is
    let jittered = std::cell::OnceCell::new();
    let moved = |d: f64| -> Vec<[f64; 3]> {
        let clear = |p: &&[f64; 3]| [&bvh, &off_bvh].iter().all(|b| b.closest_point_within(**p, d).is_none());
        let lattice = jittered.get_or_init(|| refinement.jittered()).iter().filter(clear);
        lattice.chain(&refinement.small).copied().collect()
    };
    let fallbacks = [
        Fallback {
            what: "the lattice points moved by up to a tenth of the lattice spacing (those still clear of the \
                   heart and offset surfaces), with the small-component points",
            points: &|| moved(refinement.clearance),
        },
        Fallback {
            what: "those moved lattice points at least twice as far from the heart and offset surfaces, with the \
                   small-component points",
            points: &|| moved(2.0 * refinement.clearance),
        },
        Fallback { what: "the small-component points only", points: &|| refinement.small.clone() },
        Fallback { what: "no refinement points", points: &Vec::new },
    ];
    let tries = Tries { extra: &refinement.all(), fallbacks: &fallbacks, holes: all_holes };
    let (out, plc, offset_moved) = run_tetgen_moving_offset(&hs, &mut off.surface, tries, offset, params, &mut report)?;
    let off_bvh = if offset_moved { TriangleBvh::new(&off.surface) } else { off_bvh };
    report.step("tetgen", t);
    report.count("tetgen_tets", out.tets.len());
    report.count("tetgen_points", out.points.len());
    if out.points.len() < plc.points.len() || out.points[..nh + no] != plc.points[..nh + no] {
        return Err(BackgroundError::Inconsistent("TetGen did not keep the input points".into()));
    }

    // hollow: regions separated by PLC faces, classified by exact inside tests
    let t = Instant::now();
    let keep = hollow(&out, &plc, &bvh, &off_bvh)?;
    report.step("hollow", t);
    let (nodes, domain) = compact(&out, &keep, nh + no);
    let mut roles_n = vec![NodeRole::HeartBoundary; nh];
    roles_n.resize(nh + no, NodeRole::OffsetBoundary);
    roles_n.resize(nodes.len(), NodeRole::Interior);
    let vn = hs.vertex_node.clone().unwrap_or_else(|| (0..nh as u32).collect());
    let mut heart_node = vn;
    heart_node.resize(nodes.len(), NO_NODE);
    let mut bg = BackgroundMesh::from_tets(nodes, roles_n, heart_node, domain, hs, off.surface)?;
    bg.defects = sel.defects;
    let counts = std::mem::take(&mut bg.report.counts);
    report.counts.extend(counts);
    report.count("interior_nodes", bg.roles.iter().filter(|r| **r == NodeRole::Interior).count());
    let q: Vec<f64> = bg
        .domain_tets()
        .par_iter()
        .map(|t| calcmesh_mesh::quality::tet_scaled_jacobian(t.map(|v| bg.nodes[v as usize])))
        .collect();
    let st = calcmesh_mesh::quality::Stats::of(q.iter().copied());
    report.value("min_scaled_jacobian", st.min);
    report.value("mean_scaled_jacobian", st.mean);
    report.finish(t0);
    bg.report = report;
    Ok(bg)
}

/// The spacings must be positive, the offset parameters positive and the quality ratio
/// at least 1.
fn check_spacings(image_spacing: f64, fine_spacing: f64, params: &BackgroundParams) -> Result<(), BackgroundError> {
    if !(image_spacing > 0.0 && fine_spacing > 0.0) {
        return Err(BackgroundError::BadParams(format!(
            "image spacing {image_spacing} and fine spacing {fine_spacing} must be positive"
        )));
    }
    if !(params.offset_voxels > 0.0
        && params.offset_grid_fraction > 0.0
        && params.quality_ratio.is_none_or(|q| q >= 1.0))
    {
        return Err(BackgroundError::BadParams(
            "offset_voxels and offset_grid_fraction must be positive, quality_ratio ≥ 1".into(),
        ));
    }
    Ok(())
}

/// The points added inside the background: the lattice around the calcification and the
/// voxel-centre points of its small components (see [`refinement_points`]).
#[derive(Default)]
struct Refinement {
    lattice: Vec<[f64; 3]>,
    small: Vec<[f64; 3]>,
    /// The lattice's spacing and its clearance from the heart surface, mm.
    spacing: f64,
    clearance: f64,
}

impl Refinement {
    /// Lattice points, then small-component points.
    fn all(&self) -> Vec<[f64; 3]> {
        self.lattice.iter().chain(&self.small).copied().collect()
    }

    /// The lattice points each moved by a deterministic pseudo-random offset of up to a
    /// tenth of the spacing per axis. A regular lattice is co-spherical everywhere (the
    /// degenerate case of Delaunay); moved, it let TetGen through in every large-heart case
    /// that had aborted on it (docs/evaluation.md, "Large hearts").
    fn jittered(&self) -> Vec<[f64; 3]> {
        jitter(&self.lattice, 0.1 * self.spacing, 0x6a09_e667_f3bc_c908)
    }
}

/// `points` each moved by a deterministic pseudo-random offset, uniform in `[-h, h)` per
/// axis, from the generator seeded with `seed`.
fn jitter(points: &[[f64; 3]], h: f64, seed: u64) -> Vec<[f64; 3]> {
    let mut rng = calcmesh_mesh::rng::SplitMix64(seed);
    points.iter().map(|p| p.map(|x| x + h * (2.0 * rng.uniform() - 1.0))).collect()
}

/// The extra nodes around the calcification `mask` (y_ca2 grid of spacing
/// `fine_spacing`): the refinement lattice within the offset, outside the tissue and
/// `refine_clearance` off it, and the small-component nodes, which replace the lattice
/// points within ¾ voxel of them.
fn refinement_points(
    mask: &Volume<u8>,
    bvh: &TriangleBvh,
    offset: f64,
    fine_spacing: f64,
    params: &BackgroundParams,
    report: &mut StageReport,
) -> Refinement {
    let s = params.refine_spacing * fine_spacing;
    let cand = lattice_points_near(mask, s, params.refine_margin * s);
    let clearance = params.refine_clearance * s;
    let mut extra: Vec<[f64; 3]> = cand
        .into_par_iter()
        .filter(|&p| {
            let d = bvh.closest_point_within(p, offset).map(|c| c.0);
            match d {
                None => false, // farther than the offset
                Some(d) => d >= clearance && bvh.crossing_number(p) == Some(0),
            }
        })
        .collect();
    if params.small_component_voxels > 0 {
        let (small, keys) = small_component_points(
            mask,
            bvh,
            offset,
            params.small_component_voxels,
            params.small_component_clearance * fine_spacing,
            params.small_component_shell,
        );
        // lattice points within ¾ of a voxel of a voxel-centre node would make slivers
        extra.retain(|&p| !near_voxel_node(mask, &keys, p, fine_spacing));
        report.count("small_component_points", small.len());
        return Refinement { lattice: extra, small, spacing: s, clearance };
    }
    Refinement { lattice: extra, small: Vec::new(), spacing: s, clearance }
}

/// True when `p` lies within ¾·`h` of the centre of one of the voxels `keys` (sorted)
/// among the 27 around it.
fn near_voxel_node(mask: &Volume<u8>, keys: &[[i64; 3]], p: [f64; 3], h: f64) -> bool {
    let v = mask.world_to_voxel(p).map(|x| x.round() as i64);
    (-1..=1).any(|dz| {
        (-1..=1).any(|dy| {
            (-1..=1).any(|dx| {
                let k = [v[0] + dx, v[1] + dy, v[2] + dz];
                keys.binary_search(&k).is_ok() && {
                    let c = mask.voxel_to_world(k.map(|x| x as f64));
                    norm(sub(p, c)) < 0.75 * h
                }
            })
        })
    })
}

/// The PLC of the heart and offset surfaces (heart vertices first, markers
/// [`HEART_MARKER`] and [`OFFSET_MARKER`]) with the hole points.
fn surface_plc(hs: &TriSurface, off: &TriSurface, holes: Vec<[f64; 3]>) -> calcmesh_tetgen::Plc {
    let nh = hs.num_vertices();
    let mut plc = calcmesh_tetgen::Plc::default();
    plc.points.extend_from_slice(&hs.vertices);
    plc.points.extend_from_slice(&off.vertices);
    plc.triangles.extend_from_slice(&hs.triangles);
    plc.triangles.extend(off.triangles.iter().map(|t| t.map(|v| v + nh as u32)));
    plc.triangle_markers = vec![HEART_MARKER; hs.num_triangles()];
    plc.triangle_markers.resize(hs.num_triangles() + off.num_triangles(), OFFSET_MARKER);
    plc.holes = holes;
    plc
}

/// TetGen's switches: `pYn`, the quality bound and the volume bound.
fn tetgen_switches(params: &BackgroundParams) -> String {
    let mut switches = "pYn".to_string();
    if let Some(q) = params.quality_ratio {
        switches.push_str(&format!("q{q}"));
        if params.min_dihedral_deg > 0.0 {
            switches.push_str(&format!("/{}", params.min_dihedral_deg));
        }
    }
    if let Some(a) = params.max_volume_mm3 {
        switches.push_str(&format!("a{a}"));
    }
    switches
}

/// A smaller set of refinement points for [`run_tetgen`] to try when TetGen fails with
/// all of them.
#[derive(Clone, Copy)]
struct Fallback<'a> {
    /// What the set is, for the warning.
    what: &'static str,
    points: &'a dyn Fn() -> Vec<[f64; 3]>,
}

/// TetGen on the surface PLC with the refinement points `extra` added as isolated
/// vertices (inserted by TetGen's robust Delaunay step; its `-i` insertion asserts on
/// lattice-regular points); returns the output and the PLC used. TetGen can still fail
/// (an assertion, or a surface triangle split by a Steiner point despite `Y`; both seen on
/// fine heart surfaces) on some configurations of points: then the
/// `fallbacks` are tried in turn (a set equal to the one that failed last is skipped), and
/// the one used is warned about (`refinement_reduced`, or `refinement_dropped` for an
/// empty set): a background without the lattice makes a coarse, poor calcification mesh.
/// Each attempt has the whole `tetgen_timeout_s`, so a case TetGen cannot mesh at all
/// takes up to five times that per pass ([`run_tetgen_moving_offset`] makes two). The
/// moved lattice is not filtered again against the small-component points, which the
/// first set keeps ¾ voxel away.
fn run_tetgen(
    surface_plc: calcmesh_tetgen::Plc,
    extra: &[[f64; 3]],
    fallbacks: &[Fallback<'_>],
    params: &BackgroundParams,
    report: &mut StageReport,
) -> Result<(calcmesh_tetgen::TetOutput, calcmesh_tetgen::Plc), BackgroundError> {
    let switches = tetgen_switches(params);
    let opts = calcmesh_tetgen::Options::new(switches.clone())
        .with_timeout(Duration::from_secs_f64(params.tetgen_timeout_s.max(1.0)));
    let with = |points: &[[f64; 3]]| {
        let mut plc = surface_plc.clone();
        plc.points.extend_from_slice(points);
        let out = calcmesh_tetgen::tetrahedralize(&plc, &opts)
            .map_err(|source| BackgroundError::Tetgen { switches: switches.clone(), source })?;
        // `Y` keeps every surface triangle, but TetGen may still split one it cannot
        // recover with a Steiner point on it: no node-to-node contact there
        if out.boundary_triangles.len() > plc.triangles.len() {
            return Err(BackgroundError::Inconsistent(format!(
                "TetGen split surface triangles with Steiner points ({} boundary triangles for {} in its input)",
                out.boundary_triangles.len(),
                plc.triangles.len()
            )));
        }
        Ok((out, plc))
    };
    let first = match with(extra) {
        Ok(r) => return Ok(r),
        Err(e) if extra.is_empty() => return Err(e),
        Err(e) => e,
    };
    let mut tried = extra.to_vec();
    for f in fallbacks {
        let points = (f.points)();
        if points == tried {
            continue; // the set that failed last
        }
        let last = points.is_empty();
        match with(&points) {
            Ok(r) => {
                report.warn(
                    if last { "refinement_dropped" } else { "refinement_reduced" },
                    format!(
                        "TetGen failed with the {} refinement points ({first}); meshed with {}{}",
                        extra.len(),
                        f.what,
                        if last { String::new() } else { format!(" ({})", points.len()) }
                    ),
                );
                return Ok(r);
            }
            Err(e) if last => return Err(e),
            Err(_) => tried = points,
        }
    }
    Err(first)
}

/// The refinement point sets [`run_tetgen`] tries, and the PLC's hole points.
struct Tries<'a> {
    extra: &'a [[f64; 3]],
    fallbacks: &'a [Fallback<'a>],
    holes: Vec<[f64; 3]>,
}

/// How far [`run_tetgen_moving_offset`] moves the offset surface's vertices, per axis, as a
/// fraction of the offset distance.
const OFFSET_NUDGE: f64 = 1e-5;

/// [`run_tetgen`] on the heart surface `hs` and the offset surface `off` with the
/// refinement points of `tries` and their fallbacks. Where every set fails, all of them
/// once more with `off`'s vertices each moved by a deterministic pseudo-random offset of up
/// to [`OFFSET_NUDGE`] × `offset` per axis: TetGen's aborts on fine heart surfaces
/// (`removeedgebyflips` on a 300k-element phantom heart, with the surfaces alone) come and
/// go with such changes far from the heart, and the offset surface is ours to move (each
/// vertex by at most √3 · 10⁻⁵ of the offset distance, which is how far the surface lies
/// from the heart: it stays a closed manifold). The refinement points and cavity points
/// keep the clearances they were given against the surface before it moved. A case
/// TetGen cannot mesh at all thus takes up to ten attempts (timeouts included), and its
/// error is the first pass's last.
/// Returns whether `off` was moved (then warned about, `offset_surface_moved`); the heart
/// surface is never touched.
fn run_tetgen_moving_offset(
    hs: &TriSurface,
    off: &mut TriSurface,
    tries: Tries<'_>,
    offset: f64,
    params: &BackgroundParams,
    report: &mut StageReport,
) -> Result<(calcmesh_tetgen::TetOutput, calcmesh_tetgen::Plc, bool), BackgroundError> {
    let plc = surface_plc(hs, off, tries.holes.clone());
    // the error of the last set tried
    let failed = match run_tetgen(plc, tries.extra, tries.fallbacks, params, report) {
        Ok((out, plc)) => return Ok((out, plc, false)),
        Err(e) => e,
    };
    let h = OFFSET_NUDGE * offset;
    let moved = TriSurface { vertices: jitter(&off.vertices, h, 0xbb67_ae85_84ca_a73b), ..off.clone() };
    let plc = surface_plc(hs, &moved, tries.holes);
    let Ok((out, plc)) = run_tetgen(plc, tries.extra, tries.fallbacks, params, report) else { return Err(failed) };
    report.warn(
        "offset_surface_moved",
        format!(
            "TetGen failed on the background PLC with every set of refinement points (the last: {failed}); meshed \
             again with the offset surface's vertices moved by up to {h:.1e} mm per axis"
        ),
    );
    *off = moved;
    Ok((out, plc, true))
}

/// The kept tetrahedra over compacted nodes: the first `surface_points` points keep their
/// indices, the interior points the kept tetrahedra use follow in order of first use.
fn compact(out: &calcmesh_tetgen::TetOutput, keep: &[bool], surface_points: usize) -> (Vec<[f64; 3]>, Vec<[u32; 4]>) {
    let domain: Vec<[u32; 4]> = out.tets.iter().zip(keep).filter(|(_, &k)| k).map(|(t, _)| *t).collect();
    let mut map = vec![u32::MAX; out.points.len()];
    for (i, m) in map.iter_mut().enumerate().take(surface_points) {
        *m = i as u32;
    }
    let mut nodes: Vec<[f64; 3]> = out.points[..surface_points].to_vec();
    for t in &domain {
        for &v in t {
            if map[v as usize] == u32::MAX {
                map[v as usize] = nodes.len() as u32;
                nodes.push(out.points[v as usize]);
            }
        }
    }
    let domain: Vec<[u32; 4]> = domain.iter().map(|t| t.map(|v| map[v as usize])).collect();
    (nodes, domain)
}

/// One hole point per connected component of the wall + leaflet cells (a centroid of a
/// cell of the component), components found over shared nodes.
fn tissue_hole_points(heart: &VolumeMesh, cells: &[bool]) -> Vec<[f64; 3]> {
    let nn = heart.num_nodes();
    let mut sets = UnionFind::new(nn);
    let sel: Vec<usize> = (0..heart.num_cells()).filter(|&c| heart.kinds[c].is_volume() && cells[c]).collect();
    for &c in &sel {
        let cell = heart.cell(c);
        if cell.iter().any(|&v| v as usize >= nn) {
            continue;
        }
        let r0 = sets.find(cell[0]);
        for &v in &cell[1..] {
            let r = sets.find(v);
            if r != r0 {
                sets.link(r, r0);
            }
        }
    }
    let mut seen = std::collections::BTreeMap::new();
    for &c in &sel {
        let cell = heart.cell(c);
        if cell.iter().any(|&v| v as usize >= nn) {
            continue;
        }
        let r = sets.find(cell[0]);
        // the best-shaped cell of the component gives the hole point (its centroid is
        // well inside the tissue)
        let q = calcmesh_mesh::quality::cell_min_scaled_jacobian(heart, c);
        let e = seen.entry(r).or_insert((f64::NEG_INFINITY, c));
        if q > e.0 {
            *e = (q, c);
        }
    }
    seen.values()
        .map(|&(_, c)| {
            let cell = heart.cell(c);
            let mut p = [0.0; 3];
            for &v in cell {
                for a in 0..3 {
                    p[a] += heart.nodes[v as usize][a] / cell.len() as f64;
                }
            }
            p
        })
        .collect()
}

/// The regions of a tetrahedralisation separated by `faces` (any corner order): flood fill
/// over the neighbours (`nb[t][i]`: across the face opposite corner `i`, −1 for none) that
/// never crosses one of them. Each region lists its tetrahedra in the order the fill reached
/// them, starting with its lowest-numbered one; regions are ordered by that tetrahedron.
pub(crate) fn face_regions(tets: &[[u32; 4]], nb: &[[i32; 4]], faces: &[[u32; 3]]) -> Vec<Vec<usize>> {
    let mut sorted: Vec<[u32; 3]> = faces
        .iter()
        .map(|t| {
            let mut k = *t;
            k.sort_unstable();
            k
        })
        .collect();
    sorted.par_sort_unstable();
    let is_face = |t: &[u32; 4], i: usize| {
        let mut k = [0u32; 3];
        let mut m = 0;
        for (j, &v) in t.iter().enumerate() {
            if j != i {
                k[m] = v;
                m += 1;
            }
        }
        k.sort_unstable();
        sorted.binary_search(&k).is_ok()
    };
    let mut seen = vec![false; tets.len()];
    let mut regions = Vec::new();
    let mut stack = Vec::new();
    for s in 0..tets.len() {
        if seen[s] {
            continue;
        }
        seen[s] = true;
        stack.push(s);
        let mut members = Vec::new();
        while let Some(t) = stack.pop() {
            members.push(t);
            for i in 0..4 {
                let o = nb[t][i];
                if o < 0 || seen[o as usize] || is_face(&tets[t], i) {
                    continue;
                }
                seen[o as usize] = true;
                stack.push(o as usize);
            }
        }
        regions.push(members);
    }
    regions
}

/// Which TetGen tetrahedra are in the domain: regions bounded by PLC faces, each kept
/// when a centroid is inside the offset surface and outside the heart.
fn hollow(
    out: &calcmesh_tetgen::TetOutput,
    plc: &calcmesh_tetgen::Plc,
    heart: &TriangleBvh,
    offset: &TriangleBvh,
) -> Result<Vec<bool>, BackgroundError> {
    let nt = out.tets.len();
    let Some(nb) = &out.neighbors else {
        return Err(BackgroundError::Inconsistent("TetGen returned no neighbours".into()));
    };
    let regions = face_regions(&out.tets, nb, &plc.triangles);
    let mut keep_region: Vec<bool> = Vec::with_capacity(regions.len());
    let mut region = vec![0u32; nt];
    for (r, members) in regions.iter().enumerate() {
        for &t in members {
            region[t] = r as u32;
        }
        // classify by the centroid of the region's best-shaped tetrahedron among the first few
        let mut votes = [0usize; 2];
        for &t in members.iter().take(5) {
            let p = out.tets[t].map(|v| out.points[v as usize]);
            let c = [0, 1, 2].map(|a| (p[0][a] + p[1][a] + p[2][a] + p[3][a]) / 4.0);
            let inside = offset.crossing_number(c) != Some(0) && heart.crossing_number(c) == Some(0);
            votes[inside as usize] += 1;
        }
        if votes[0] > 0 && votes[1] > 0 {
            return Err(BackgroundError::Inconsistent(format!(
                "a region of {} tetrahedra is partly inside and partly outside the domain",
                members.len()
            )));
        }
        keep_region.push(votes[1] > 0);
    }
    Ok(region.iter().map(|&r| keep_region[r as usize]).collect())
}

impl BackgroundMesh {
    /// Structural self-check used by tests: positive domain tets, fake tets on boundary
    /// faces, roles consistent with the surfaces. Returns a description of the first
    /// problem.
    pub fn check(&self) -> Result<(), String> {
        for (i, t) in self.domain_tets().iter().enumerate() {
            let p = t.map(|v| self.nodes[v as usize]);
            if orient(p[0], p[1], p[2], p[3]) <= 0.0 {
                return Err(format!("domain tet {i} is not positive"));
            }
        }
        for (k, f) in self.boundary_faces.iter().enumerate() {
            let t = self.tets[self.num_domain_tets + k];
            if t != [f[0], f[1], f[2], self.fake_node] {
                return Err(format!("fake tet {k} does not sit on boundary face {k}"));
            }
        }
        for (i, r) in self.roles.iter().enumerate() {
            let ok = match r {
                NodeRole::HeartBoundary => i < self.heart_surface.num_vertices() && self.heart_node[i] != NO_NODE,
                NodeRole::OffsetBoundary => self.heart_node[i] == NO_NODE,
                NodeRole::Interior => self.heart_node[i] == NO_NODE,
                NodeRole::Fake => i as u32 == self.fake_node,
            };
            if !ok {
                return Err(format!("node {i} has an inconsistent role {r:?}"));
            }
        }
        Ok(())
    }
}

/// Roles used by the surface selection (re-exported for callers that build their own).
pub fn is_surface_role(r: Role) -> bool {
    r.is_valve_tissue()
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::shapes::icosphere;

    /// A shell PLC: a "heart" sphere of radius 5 inside an "offset" sphere of radius 10,
    /// the inner ball a hole; and refinement points in the shell between them.
    fn shell() -> (calcmesh_tetgen::Plc, Vec<[f64; 3]>) {
        let inner = icosphere(1, 5.0, [0.0; 3]);
        let outer = icosphere(1, 10.0, [0.0; 3]);
        let plc = surface_plc(&inner, &outer, vec![[0.0; 3]]);
        let good = vec![[7.5, 0.3, 0.2], [-0.1, 7.4, 0.5], [0.4, -0.2, -7.6], [-5.1, -5.2, 0.3]];
        (plc, good)
    }

    fn codes(r: &StageReport) -> Vec<&str> {
        r.warnings.iter().map(|w| w.code.as_str()).collect()
    }

    #[test]
    fn the_jittered_lattice_moves_every_point_by_at_most_a_tenth_of_the_spacing_the_same_way_each_time() {
        let lattice: Vec<[f64; 3]> = (0..200).map(|i| [i as f64, 2.0 * i as f64, 0.5]).collect();
        let r = Refinement { lattice: lattice.clone(), small: vec![[9.0; 3]], spacing: 0.8, clearance: 0.28 };
        let j = r.jittered();
        assert_eq!(j.len(), lattice.len());
        assert_eq!(j, r.jittered(), "deterministic");
        let moves: Vec<f64> = j.iter().zip(&lattice).flat_map(|(a, b)| (0..3).map(move |k| a[k] - b[k])).collect();
        assert!(moves.iter().all(|d| d.abs() <= 0.08), "at most 0.1 · spacing per axis");
        assert!(moves.iter().all(|d| *d != 0.0), "every coordinate moves");
        let mean = moves.iter().sum::<f64>() / moves.len() as f64;
        assert!(mean.abs() < 0.01, "no drift: mean move {mean}");
    }

    #[test]
    fn tetgen_failing_with_all_refinement_points_falls_back_to_the_next_set() {
        let (plc, good) = shell();
        let n = plc.points.len();
        // a refinement point on a surface vertex: TetGen's input is refused
        let mut bad = good.clone();
        bad.push(plc.points[3]);
        let params = BackgroundParams::default();
        let fallbacks = [
            Fallback { what: "the same points", points: &|| bad.clone() },
            Fallback { what: "the good ones", points: &|| good.clone() },
            Fallback { what: "none", points: &Vec::new },
        ];
        let mut report = StageReport::new("background");
        let (out, used) = run_tetgen(plc.clone(), &bad, &fallbacks, &params, &mut report).unwrap();
        assert_eq!(used.points.len(), n + good.len(), "the PLC of the set that worked");
        assert_eq!(&used.points[n..], &good[..]);
        assert!(out.points.len() >= n + good.len() && !out.tets.is_empty());
        assert_eq!(codes(&report), ["refinement_reduced"]);
        assert!(report.warnings[0].message.contains("the good ones (4)"), "{}", report.warnings[0].message);

        // every smaller set failing too: meshed without refinement, and said so
        let fallbacks = [Fallback { what: "still bad", points: &|| bad[1..].to_vec() }, fallbacks[2]];
        let mut report = StageReport::new("background");
        let (_, used) = run_tetgen(plc.clone(), &bad, &fallbacks, &params, &mut report).unwrap();
        assert_eq!(used.points.len(), n);
        assert_eq!(codes(&report), ["refinement_dropped"]);

        // points TetGen takes: no fallback, no warning
        let mut report = StageReport::new("background");
        let (_, used) = run_tetgen(plc, &good, &fallbacks, &params, &mut report).unwrap();
        assert_eq!(used.points.len(), n + good.len());
        assert!(report.warnings.is_empty());
    }

    #[test]
    fn tetgen_failing_with_every_set_is_tried_again_with_the_offset_surface_moved() {
        let heart = icosphere(1, 5.0, [0.0; 3]);
        let offset = icosphere(1, 10.0, [0.0; 3]);
        let (_, good) = shell();
        // every set holds a point on an offset vertex: TetGen refuses them all until the
        // offset surface moves off it
        let mut bad = good.clone();
        bad.push(offset.vertices[2]);
        let fallbacks = [Fallback { what: "fewer", points: &|| bad[1..].to_vec() }];
        let params = BackgroundParams::default();
        let tries = || Tries { extra: &bad, fallbacks: &fallbacks, holes: vec![[0.0; 3]] };
        let mut off = offset.clone();
        let mut report = StageReport::new("background");
        let (out, plc, moved) =
            run_tetgen_moving_offset(&heart, &mut off, tries(), 10.0, &params, &mut report).unwrap();
        assert!(moved && !out.tets.is_empty());
        assert_eq!(codes(&report), ["offset_surface_moved"]);
        let (nh, no) = (heart.num_vertices(), offset.num_vertices());
        assert_eq!(&plc.points[..nh], &heart.vertices[..], "the heart surface is never moved");
        assert_eq!(&plc.points[nh..nh + no], &off.vertices[..], "off is the surface meshed");
        assert_eq!(plc.points.len(), nh + no + bad.len(), "with the first set");
        let h = OFFSET_NUDGE * 10.0;
        for (a, b) in off.vertices.iter().zip(&offset.vertices) {
            assert!((0..3).all(|k| a[k] != b[k] && (a[k] - b[k]).abs() <= h), "{a:?} from {b:?}");
        }
        assert_eq!(off.triangles, offset.triangles);

        // a set TetGen takes: nothing moves, nothing is said
        let mut off = offset.clone();
        let mut report = StageReport::new("background");
        let tries = Tries { extra: &good, fallbacks: &fallbacks, holes: vec![[0.0; 3]] };
        let (_, _, moved) = run_tetgen_moving_offset(&heart, &mut off, tries, 10.0, &params, &mut report).unwrap();
        assert!(!moved && off == offset && report.warnings.is_empty());
    }
}
