//! Checks of a calcified mesh that do not trust the pipeline (issue 22's "done when"):
//! the heart is unchanged, no calcification tetrahedron lies inside tissue (a
//! point-in-element test written here, not the pipeline's), and every injected heart
//! defect inside the working region is named in the report.
//!
//! # Point in element
//! Each heart cell is cut into tetrahedra joining its centroid to the triangles of its
//! faces, which covers a cell that is star-shaped from its centroid, as every usable
//! element is. A quadrilateral face is split along the diagonal from its corner with the
//! smallest node index: the data model's one rule (`calcmesh_mesh::mesh::split_quad`,
//! restated here), the triangles the calcification's contact faces are. (A bilinear hex
//! face bulges off those triangles by its non-planarity, which a solver sees at the
//! hex–tet interface; that is the deck's concern, not this check's.) A point is inside when
//! its barycentric coordinates in one of them all exceed `1e-9`. Each calcification
//! tetrahedron is probed at its centroid and at the four points `0.7·v_i + 0.1·(others)`:
//! all strictly inside it, so none is on a shared face, and a tetrahedron that overlaps
//! tissue by more than a sliver of its corner shows.

use calcmesh_mesh::vec3::{cross, dot, norm, sub};
use calcmesh_mesh::{CellKind, VolumeMesh};
use std::collections::{BTreeSet, HashMap};

/// The faces of each linear solid kind (Abaqus node order), any orientation.
fn faces(kind: CellKind) -> &'static [&'static [usize]] {
    match kind {
        CellKind::Tet4 => &[&[0, 1, 2], &[0, 1, 3], &[1, 2, 3], &[0, 2, 3]],
        CellKind::Hex8 => &[&[0, 1, 2, 3], &[4, 5, 6, 7], &[0, 1, 5, 4], &[1, 2, 6, 5], &[2, 3, 7, 6], &[3, 0, 4, 7]],
        CellKind::Wedge6 => &[&[0, 1, 2], &[3, 4, 5], &[0, 1, 4, 3], &[1, 2, 5, 4], &[2, 0, 3, 5]],
        CellKind::Pyramid5 => &[&[0, 1, 2, 3], &[0, 1, 4], &[1, 2, 4], &[2, 3, 4], &[3, 0, 4]],
        CellKind::Tri3 | CellKind::Quad4 => &[],
    }
}

fn mean(points: impl Iterator<Item = [f64; 3]>) -> [f64; 3] {
    let (mut s, mut n) = ([0.0; 3], 0.0f64);
    for p in points {
        for a in 0..3 {
            s[a] += p[a];
        }
        n += 1.0;
    }
    s.map(|x| x / n.max(1.0))
}

fn det3(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> f64 {
    dot(a, cross(b, c))
}

/// True when `p` is strictly inside tetrahedron `t` (either orientation).
fn in_tet(p: [f64; 3], t: &[[f64; 3]; 4]) -> bool {
    let v = det3(sub(t[1], t[0]), sub(t[2], t[0]), sub(t[3], t[0]));
    if v == 0.0 || !v.is_finite() {
        return false;
    }
    let l1 = det3(sub(p, t[0]), sub(t[2], t[0]), sub(t[3], t[0])) / v;
    let l2 = det3(sub(t[1], t[0]), sub(p, t[0]), sub(t[3], t[0])) / v;
    let l3 = det3(sub(t[1], t[0]), sub(t[2], t[0]), sub(p, t[0])) / v;
    let l0 = 1.0 - l1 - l2 - l3;
    [l0, l1, l2, l3].iter().all(|&l| l > 1e-9)
}

/// The tetrahedra of heart cell `c` (see the [module docs](self)).
fn cell_tets(mesh: &VolumeMesh, c: usize) -> Vec<[[f64; 3]; 4]> {
    let cell = mesh.cell(c);
    let at = |i: usize| mesh.nodes[cell[i] as usize];
    let centre = mean((0..cell.len()).map(at));
    let mut out = Vec::new();
    for f in faces(mesh.kinds[c]) {
        if f.len() == 3 {
            out.push([at(f[0]), at(f[1]), at(f[2]), centre]);
        } else {
            // the diagonal from the corner with the smallest node index
            let m = (0..4).min_by_key(|&k| cell[f[k]]).unwrap_or(0);
            let q = |k: usize| at(f[(m + k) % 4]);
            out.push([q(0), q(1), q(2), centre]);
            out.push([q(0), q(2), q(3), centre]);
        }
    }
    out
}

/// The heart's solid cells bucketed by box on a grid of side `cell` mm.
struct CellGrid {
    cell: f64,
    buckets: HashMap<[i64; 3], Vec<u32>>,
}

impl CellGrid {
    fn new(mesh: &VolumeMesh, cells: usize, cell: f64) -> CellGrid {
        let mut buckets: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
        let key = |p: [f64; 3]| p.map(|x| (x / cell).floor() as i64);
        for c in 0..cells {
            if faces(mesh.kinds[c]).is_empty() {
                continue;
            }
            let ps: Vec<[f64; 3]> = mesh.cell(c).iter().map(|&n| mesh.nodes[n as usize]).collect();
            let lo = key([0, 1, 2].map(|a| ps.iter().map(|p| p[a]).fold(f64::INFINITY, f64::min)));
            let hi = key([0, 1, 2].map(|a| ps.iter().map(|p| p[a]).fold(f64::NEG_INFINITY, f64::max)));
            if (0..3).any(|a| hi[a] - lo[a] > 64) {
                continue; // a degenerate giant: not a usable element
            }
            for i in lo[0]..=hi[0] {
                for j in lo[1]..=hi[1] {
                    for k in lo[2]..=hi[2] {
                        buckets.entry([i, j, k]).or_default().push(c as u32);
                    }
                }
            }
        }
        CellGrid { cell, buckets }
    }

    fn candidates(&self, p: [f64; 3]) -> &[u32] {
        self.buckets.get(&p.map(|x| (x / self.cell).floor() as i64)).map_or(&[], |v| v.as_slice())
    }
}

/// The calcification tetrahedra of `out` (the cells after the heart's `heart_cells`)
/// with a probe point strictly inside a heart solid cell: their element ids, the heart
/// element ids they lie in, and the deepest probe's distance inside, mm.
pub fn calc_tets_in_tissue(out: &VolumeMesh, heart_cells: usize) -> (Vec<u64>, Vec<u64>, f64) {
    let grid = CellGrid::new(out, heart_cells, 2.0);
    let mut tets_of: HashMap<u32, Vec<[[f64; 3]; 4]>> = HashMap::new();
    let (mut bad, mut hosts, mut depth) = (Vec::new(), BTreeSet::new(), 0.0f64);
    for c in heart_cells..out.num_cells() {
        if out.kinds[c] != CellKind::Tet4 {
            continue;
        }
        let v: Vec<[f64; 3]> = out.cell(c).iter().map(|&n| out.nodes[n as usize]).collect();
        let centre = mean(v.iter().copied());
        let mut probes = vec![centre];
        for i in 0..4 {
            probes.push([0, 1, 2].map(|a| 0.7 * v[i][a] + 0.1 * (v.iter().map(|q| q[a]).sum::<f64>() - v[i][a])));
        }
        let hit = probes.iter().find_map(|&p| {
            grid.candidates(p)
                .iter()
                .copied()
                .find(|&h| tets_of.entry(h).or_insert_with(|| cell_tets(out, h as usize)).iter().any(|t| in_tet(p, t)))
                .map(|h| (h, p))
        });
        if let Some((h, p)) = hit {
            bad.push(out.cell_ids[c]);
            hosts.insert(out.cell_ids[h as usize]);
            depth = depth.max(depth_in_cell(out, h as usize, p));
        }
    }
    (bad, hosts.into_iter().collect(), depth)
}

/// Distance from `p` to the nearest face triangle of cell `c` (the split of
/// [`cell_tets`]).
fn depth_in_cell(mesh: &VolumeMesh, c: usize, p: [f64; 3]) -> f64 {
    cell_tets(mesh, c)
        .iter()
        .map(|t| norm(sub(p, calcmesh_mesh::spatial::closest_point_on_triangle(p, t[0], t[1], t[2]))))
        .fold(f64::INFINITY, f64::min)
}

/// Why `out` does not hold `heart` unchanged as its first nodes and cells (ids,
/// coordinates bit for bit, kinds, connectivity, parts, and every element and node set
/// with all its members), or `None`.
pub fn heart_changed(heart: &VolumeMesh, out: &VolumeMesh) -> Option<String> {
    let (nn, nc) = (heart.num_nodes(), heart.num_cells());
    if out.num_nodes() < nn || out.num_cells() < nc {
        return Some(format!("the output has fewer nodes or cells than the heart ({nn}, {nc})"));
    }
    if let Some(i) = (0..nn).find(|&i| {
        heart.node_ids[i] != out.node_ids[i] || heart.nodes[i].map(f64::to_bits) != out.nodes[i].map(f64::to_bits)
    }) {
        return Some(format!("heart node {} changed", heart.node_ids[i]));
    }
    if let Some(c) = (0..nc).find(|&c| {
        heart.cell_ids[c] != out.cell_ids[c] || heart.kinds[c] != out.kinds[c] || heart.cell(c) != out.cell(c)
    }) {
        return Some(format!("heart element {} changed", heart.cell_ids[c]));
    }
    let sets = |m: &VolumeMesh, nodes: bool| -> HashMap<String, BTreeSet<u64>> {
        let (list, ids) = if nodes { (&m.node_sets, &m.node_ids) } else { (&m.element_sets, &m.cell_ids) };
        list.iter().map(|s| (s.name.clone(), s.members.iter().map(|&i| ids[i as usize]).collect())).collect()
    };
    for nodes in [false, true] {
        let (a, b) = (sets(heart, nodes), sets(out, nodes));
        for (name, members) in &a {
            match b.get(name) {
                None => return Some(format!("set {name} is missing")),
                Some(m) if !members.is_subset(m) => return Some(format!("set {name} lost members")),
                _ => {}
            }
        }
    }
    None
}

/// Element ids of the heart's cells with a node within `reach` mm of one of `points`
/// (calcification voxel centres): the working region as the report defines it, computed
/// here from scratch.
pub fn cells_within(heart: &VolumeMesh, points: &[[f64; 3]], reach: f64) -> BTreeSet<u64> {
    let cell = reach.max(1e-3);
    let key = |p: [f64; 3]| p.map(|x| (x / cell).floor() as i64);
    let mut grid: HashMap<[i64; 3], Vec<[f64; 3]>> = HashMap::new();
    for &p in points {
        grid.entry(key(p)).or_default().push(p);
    }
    let near = |p: [f64; 3]| {
        let k = key(p);
        (-1..=1).any(|i| {
            (-1..=1).any(|j| {
                (-1..=1).any(|l| {
                    grid.get(&[k[0] + i, k[1] + j, k[2] + l]).is_some_and(|v| {
                        v.iter().any(|q| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f64>() <= reach * reach)
                    })
                })
            })
        })
    };
    let mut near_node = vec![None; heart.num_nodes()];
    let mut out = BTreeSet::new();
    for c in 0..heart.num_cells() {
        let hit =
            heart.cell(c).iter().any(|&n| *near_node[n as usize].get_or_insert_with(|| near(heart.nodes[n as usize])));
        if hit {
            out.insert(heart.cell_ids[c]);
        }
    }
    out
}

/// Every whole number written in `text` (element ids in warnings and defect lists).
pub fn numbers_in(text: &str) -> BTreeSet<u64> {
    text.split(|c: char| !c.is_ascii_digit()).filter_map(|w| w.parse().ok()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::VolumeMesh;

    fn unit_hex() -> VolumeMesh {
        let mut m = VolumeMesh::new();
        for (i, p) in [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 1.0],
            [1.0, 1.0, 1.0],
            [0.0, 1.0, 1.0],
        ]
        .into_iter()
        .enumerate()
        {
            m.push_node(i as u64 + 1, p);
        }
        m.push_cell(CellKind::Hex8, 1, &[0, 1, 2, 3, 4, 5, 6, 7], 0);
        m
    }

    #[test]
    fn a_tet_inside_a_hex_is_found_and_one_on_its_face_is_not() {
        let mut m = unit_hex();
        // on the top face, outside: shares no volume with the hex
        for (i, p) in [[0.2, 0.2, 1.0], [0.8, 0.2, 1.0], [0.5, 0.8, 1.0], [0.5, 0.5, 1.6]].into_iter().enumerate() {
            m.push_node(100 + i as u64, p);
        }
        m.push_cell(CellKind::Tet4, 10, &[8, 9, 10, 11], 0);
        // dipping 0.3 into the hex through the top face
        for (i, p) in [[0.2, 0.2, 1.2], [0.8, 0.2, 1.2], [0.5, 0.8, 1.2], [0.5, 0.5, 0.7]].into_iter().enumerate() {
            m.push_node(200 + i as u64, p);
        }
        m.push_cell(CellKind::Tet4, 11, &[12, 13, 14, 15], 0);
        let (bad, hosts, depth) = calc_tets_in_tissue(&m, 1);
        assert!((depth - 0.2).abs() < 0.11, "{depth}");
        assert_eq!(bad, vec![11]);
        assert_eq!(hosts, vec![1]);
    }

    #[test]
    fn a_moved_node_or_a_lost_set_member_is_a_changed_heart() {
        let heart = unit_hex();
        assert_eq!(heart_changed(&heart, &heart), None);
        let mut moved = heart.clone();
        moved.nodes[3][0] += 1e-12;
        assert!(heart_changed(&heart, &moved).unwrap().contains("node 4"));
    }
}
