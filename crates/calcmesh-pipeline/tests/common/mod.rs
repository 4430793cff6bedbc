//! Test fixtures: a hexahedral "heart" of unit cubes on a lattice, and a background mesh
//! made without TetGen (the other lattice cubes, Kuhn-split into 6 tetrahedra each).
//!
//! The lattice nodes are numbered `i + n·(j + n·k)`, monotone in every coordinate, so
//! `split_quad` (diagonal from the smallest node index) splits every heart quad along the
//! same diagonal as the Kuhn subdivision (from the face's lowest corner): the heart
//! triangles are exactly background faces, as TetGen `-Y` guarantees for real meshes.
#![allow(dead_code)]

use calcmesh_mesh::isosurface::KUHN_TETS;
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::{shapes, topology, Affine, CellKind, NamedSet, TriSurface, Volume, VolumeMesh};
use calcmesh_pipeline::background::{BackgroundMesh, NodeRole};
use calcmesh_pipeline::parts::{PartMap, Role};
use std::collections::BTreeMap;

/// Lattice cells per axis.
pub const N: usize = 16;

/// A lattice heart: role per cube (absent = domain).
pub struct LatticeHeart {
    pub cubes: BTreeMap<[usize; 3], Role>,
}

fn lattice_index(i: usize, j: usize, k: usize) -> u32 {
    (i + (N + 1) * (j + (N + 1) * k)) as u32
}

impl LatticeHeart {
    /// Wall slab, leaflet 1 standing on it (face strip shared), leaflet 2 a horizontal
    /// plate hanging from leaflet 1 one cube above the wall (a one-cube gap whose
    /// tetrahedra have all four nodes on the heart), leaflet 3 touching the wall only
    /// along a line (edges with 4 triangles).
    pub fn standard() -> LatticeHeart {
        let mut cubes = BTreeMap::new();
        for i in 2..14 {
            for j in 2..14 {
                for k in 3..5 {
                    cubes.insert([i, j, k], Role::Wall);
                }
            }
        }
        for i in 4..12 {
            for k in 5..11 {
                cubes.insert([i, 7, k], Role::Leaflet(0));
            }
        }
        for i in 8..12 {
            for j in 8..12 {
                cubes.insert([i, j, 6], Role::Leaflet(1));
            }
        }
        for j in 5..9 {
            for k in 5..9 {
                cubes.insert([14, j, k], Role::Leaflet(2));
            }
        }
        LatticeHeart { cubes }
    }

    /// The heart as a hex mesh: only the nodes its cubes use, in lattice order, ids from 1;
    /// element sets AORTA, LEAFLET1..3.
    pub fn mesh(&self) -> VolumeMesh {
        // the lattice is shapes::hex_grid's: node and cube numbering as `lattice_index`
        let lattice = shapes::hex_grid(N, N, N, 1.0);
        let cube = |c: &[usize; 3]| lattice.cell(c[0] + N * (c[1] + N * c[2]));
        let mut used = vec![false; lattice.num_nodes()];
        for c in self.cubes.keys() {
            for &l in cube(c) {
                used[l as usize] = true;
            }
        }
        let mut m = VolumeMesh::new();
        let mut idx = vec![u32::MAX; used.len()];
        for (l, p) in lattice.nodes.iter().enumerate() {
            if used[l] {
                idx[l] = m.push_node(m.num_nodes() as u64 + 1, *p);
            }
        }
        let part = m.part_index("HEART");
        let mut sets: BTreeMap<&str, Vec<u32>> = BTreeMap::new();
        for (c, role) in &self.cubes {
            let hex: Vec<u32> = cube(c).iter().map(|&l| idx[l as usize]).collect();
            let cell = m.push_cell(CellKind::Hex8, m.num_cells() as u64 + 1, &hex, part);
            let name = match role {
                Role::Wall => "AORTA",
                Role::Leaflet(0) => "LEAFLET1",
                Role::Leaflet(1) => "LEAFLET2",
                Role::Leaflet(_) => "LEAFLET3",
                _ => "OTHER",
            };
            sets.entry(name).or_default().push(cell);
        }
        for (name, members) in sets {
            m.element_sets.push(NamedSet { name: name.into(), members });
        }
        m.validate().unwrap();
        m
    }

    /// The Kuhn background around the heart inside the box `[0, N]³` (the box is the
    /// "offset" surface), with fake elements.
    pub fn background(&self, heart: &VolumeMesh) -> BackgroundMesh {
        let roles = PartMap::default().classify(heart).unwrap();
        let hs = topology::boundary_surface(heart, |c| roles.roles[c].is_valve_tissue());
        let hv = hs.vertex_node.clone().unwrap();
        // lattice index of each heart node
        let to_lattice = |p: [f64; 3]| lattice_index(p[0] as usize, p[1] as usize, p[2] as usize);
        let mut map = vec![u32::MAX; (N + 1).pow(3)];
        let mut nodes = Vec::new();
        let mut node_roles = Vec::new();
        let mut heart_node = Vec::new();
        for (v, &hn) in hv.iter().enumerate() {
            map[to_lattice(hs.vertices[v]) as usize] = v as u32;
            nodes.push(hs.vertices[v]);
            node_roles.push(NodeRole::HeartBoundary);
            heart_node.push(hn);
        }
        let on_border = |i: usize, j: usize, k: usize| i == 0 || j == 0 || k == 0 || i == N || j == N || k == N;
        for pass in 0..2 {
            for k in 0..=N {
                for j in 0..=N {
                    for i in 0..=N {
                        let l = lattice_index(i, j, k) as usize;
                        if map[l] != u32::MAX || on_border(i, j, k) != (pass == 0) {
                            continue;
                        }
                        // used by a domain cube?
                        let mut used = false;
                        for d in 0..8usize {
                            let (ci, cj, ck) = (
                                i as i64 - (d & 1) as i64,
                                j as i64 - ((d >> 1) & 1) as i64,
                                k as i64 - ((d >> 2) & 1) as i64,
                            );
                            if ci < 0 || cj < 0 || ck < 0 || ci >= N as i64 || cj >= N as i64 || ck >= N as i64 {
                                continue;
                            }
                            if !self.cubes.contains_key(&[ci as usize, cj as usize, ck as usize]) {
                                used = true;
                            }
                        }
                        if !used {
                            continue;
                        }
                        map[l] = nodes.len() as u32;
                        nodes.push([i as f64, j as f64, k as f64]);
                        node_roles.push(if pass == 0 { NodeRole::OffsetBoundary } else { NodeRole::Interior });
                        heart_node.push(NO_NODE);
                    }
                }
            }
        }
        let mut tets = Vec::new();
        for k in 0..N {
            for j in 0..N {
                for i in 0..N {
                    if self.cubes.contains_key(&[i, j, k]) {
                        continue;
                    }
                    for kt in &KUHN_TETS {
                        let t = kt.map(|c| {
                            let c = c as usize;
                            map[lattice_index(i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1)) as usize]
                        });
                        assert!(t.iter().all(|&v| v != u32::MAX));
                        tets.push(t);
                    }
                }
            }
        }
        // the box faces: boundary faces of the tets made of border nodes
        let nh = hs.num_vertices();
        let no = node_roles.iter().filter(|r| **r == NodeRole::OffsetBoundary).count();
        let mut faces: BTreeMap<[u32; 3], ([u32; 3], usize)> = BTreeMap::new();
        for t in &tets {
            for f in calcmesh_mesh::tet::TET_FACES {
                let tri = [t[f[0]], t[f[1]], t[f[2]]];
                let mut k = tri;
                k.sort_unstable();
                faces.entry(k).or_insert((tri, 0)).1 += 1;
            }
        }
        let mut off = TriSurface { vertices: nodes[nh..nh + no].to_vec(), ..Default::default() };
        for (tri, cnt) in faces.values() {
            if *cnt == 1 && tri.iter().all(|&v| node_roles[v as usize] == NodeRole::OffsetBoundary) {
                off.triangles.push(tri.map(|v| v - nh as u32));
            }
        }
        let bg = BackgroundMesh::from_tets(nodes, node_roles, heart_node, tets, hs, off).unwrap();
        bg.check().unwrap();
        bg
    }
}

/// A segmentation on a grid of `res` voxels per lattice unit over the box, 1 where
/// `inside(p)` and the point is not in a heart cube (calcification never sits inside
/// tissue, as after the post-processing's subtraction).
pub fn segmentation(heart: &LatticeHeart, res: usize, inside: impl Fn([f64; 3]) -> bool + Sync) -> Volume<u8> {
    let h = 1.0 / res as f64;
    let n = N * res;
    let aff = Affine::from_parts([[h, 0.0, 0.0], [0.0, h, 0.0], [0.0, 0.0, h]], [0.5 * h, 0.5 * h, 0.5 * h]);
    Volume::from_fn([n, n, n], aff, |i, j, k| {
        let p = [(i as f64 + 0.5) * h, (j as f64 + 0.5) * h, (k as f64 + 0.5) * h];
        let cube = [p[0] as usize, p[1] as usize, p[2] as usize];
        (inside(p) && !heart.cubes.contains_key(&cube)) as u8
    })
}

/// Euclidean distance.
pub fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// A ball predicate.
pub fn ball(c: [f64; 3], r: f64) -> impl Fn([f64; 3]) -> bool + Sync {
    move |p| dist(p, c) <= r
}

/// An axis-aligned box predicate.
pub fn cuboid(lo: [f64; 3], hi: [f64; 3]) -> impl Fn([f64; 3]) -> bool + Sync {
    move |p| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a])
}
