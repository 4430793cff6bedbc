//! Test hearts with the defects of real-world heart meshes (issue 22, point 6).
//!
//! Heart meshes from templates and segmentation tools come with defects that calcmesh must
//! survive or report, so the phantom can write each class into its heart, with the amount
//! as a parameter:
//!
//! | class | what is written | amount |
//! |---|---|---|
//! | `cut` | each leaflet's attachment row gets its own nodes, moved `depth` mm into the wall along the wall's normal: the leaflet faces cut into the wall, as leaflets meshed apart from the wall do | depth, mm (default 0.5) |
//! | `commissure` | near each commissure the free-edge regions of the two cusps are moved onto each other, so faces of two leaflet sets coincide | element columns per commissure (default 2) |
//! | `wedges` | wall hexahedra split along a face diagonal into two `C3D6` wedges (each the hex with one face collapsed onto an edge), whose triangle faces meet the unsplit quad faces of the neighbours | hexahedra split (default 4) |
//! | `corner` | a node of some distal wall hexahedra pushed towards the cell centre until the smallest corner scaled Jacobian is the amount, volume and centre Jacobian still positive | that Jacobian, −0.6..0 (default −0.3) |
//! | `lps` | the heart written in the LPS frame (x, y negated, as 3D Slicer exports models); the image stays RAS | — |
//! | `inverted` | elements far from the valve (bottom LV row, else the top wall row) written with mirrored node order: negative volume | elements (default 3) |
//!
//! The rule: defects are written into the finished heart *after* the image, the truth and
//! the nodules are made from the clean heart, in the fixed order of the table (node moves,
//! then the wedge split, then the frame), because then a defect phantom's image and truth
//! are those of the clean phantom and only the mesh differs — the pipeline's output on
//! both can be compared. Element ids and sets keep their meaning: a split hex keeps its
//! id for its first wedge, the second wedge gets a new id above the largest and joins the
//! same set; new nodes get ids above the largest too.
//!
//! A defect heart fails [`VolumeMesh::validate`] (that is the point); it passes
//! [`VolumeMesh::validate_structure`], which is all the writers need.

use crate::heart::{HeartError, HeartLayout, LeafletGrid};
use calcmesh_mesh::quality::cell_min_scaled_jacobian;
use calcmesh_mesh::vec3::{add, cross, dot, normalize, scale, sub};
use calcmesh_mesh::{CellKind, VolumeMesh};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// One class of real-world mesh defect and its amount (see the module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum HeartDefect {
    /// Leaflet attachment faces `depth` mm into the wall.
    Cut {
        /// Penetration depth, mm (0.01..=1.2; the wall is at least 1.5 mm thick).
        depth: f64,
    },
    /// Coincident faces of neighbouring cusps near each commissure.
    Commissure {
        /// Element columns in contact at each commissure (1..=4).
        columns: usize,
    },
    /// Hexahedra split into two wedges next to unsplit quads.
    Wedges {
        /// Hexahedra split (1..=64).
        count: usize,
    },
    /// Negative corner scaled Jacobians with positive volume.
    Corner {
        /// The smallest corner scaled Jacobian reached (−0.6..0).
        min_jacobian: f64,
    },
    /// The heart mesh in the LPS frame.
    Lps,
    /// Inverted elements far from the valve.
    Inverted {
        /// Elements inverted (1..=64).
        count: usize,
    },
}

/// What one defect did (`phantom.json`: `heart_defects`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DefectRecord {
    /// The defect and its amount.
    pub defect: HeartDefect,
    /// Ids of the elements it changed, ascending (empty for `lps`, which moves every node).
    pub elements: Vec<u64>,
    /// What was reached: the depth for `cut`, coincident face pairs for `commissure`,
    /// wedges for `wedges`, the smallest corner scaled Jacobian for `corner`, inverted
    /// elements for `inverted`; absent for `lps`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reached: Option<f64>,
}

impl HeartDefect {
    /// Every class with its default amount (the preset `all`), in the order applied.
    pub fn all() -> Vec<HeartDefect> {
        vec![
            HeartDefect::Cut { depth: 0.5 },
            HeartDefect::Commissure { columns: 2 },
            HeartDefect::Corner { min_jacobian: -0.3 },
            HeartDefect::Inverted { count: 3 },
            HeartDefect::Wedges { count: 4 },
            HeartDefect::Lps,
        ]
    }

    /// The class name used on the command line.
    pub fn name(&self) -> &'static str {
        match self {
            HeartDefect::Cut { .. } => "cut",
            HeartDefect::Commissure { .. } => "commissure",
            HeartDefect::Wedges { .. } => "wedges",
            HeartDefect::Corner { .. } => "corner",
            HeartDefect::Lps => "lps",
            HeartDefect::Inverted { .. } => "inverted",
        }
    }

    /// Position in the order of application (node moves, then the split, then the frame).
    fn rank(&self) -> usize {
        HeartDefect::all().iter().position(|d| d.name() == self.name()).unwrap_or(usize::MAX)
    }

    /// The amount in its range, else what to use instead.
    pub fn check(&self) -> Result<(), String> {
        let count = |n: usize, hi: usize| {
            if (1..=hi).contains(&n) {
                Ok(())
            } else {
                Err(format!("{}:{n}; use 1..={hi}", self.name()))
            }
        };
        match *self {
            HeartDefect::Cut { depth } if !(depth.is_finite() && (0.01..=1.2).contains(&depth)) => {
                Err(format!("cut:{depth} mm; use 0.01..=1.2"))
            }
            HeartDefect::Corner { min_jacobian: j } if !(j.is_finite() && (-0.6..0.0).contains(&j)) => {
                Err(format!("corner:{j}; use a corner Jacobian in -0.6..0 (negative)"))
            }
            HeartDefect::Commissure { columns } => count(columns, 4),
            HeartDefect::Wedges { count: n } | HeartDefect::Inverted { count: n } => count(n, 64),
            _ => Ok(()),
        }
    }

    /// Parses a comma-separated list (`cut:0.5,corner:-0.3,wedges,lps,inverted:3` or `all`;
    /// a class without an amount gets its default). Each class at most once, except that
    /// a class named after `all` sets that class's amount (`all,corner:-0.5`).
    pub fn parse_list(s: &str) -> Result<Vec<HeartDefect>, String> {
        // (defect, whether it came from `all`)
        let mut out: Vec<(HeartDefect, bool)> = Vec::new();
        for item in s.split(',').map(str::trim).filter(|t| !t.is_empty()) {
            let from_all = item.eq_ignore_ascii_case("all");
            let parsed = if from_all { HeartDefect::all() } else { vec![item.parse()?] };
            for d in parsed {
                match out.iter().position(|(o, _)| o.name() == d.name()) {
                    Some(k) if out[k].1 && !from_all => out[k] = (d, false),
                    Some(_) => return Err(format!("heart defect {} given twice", d.name())),
                    None => out.push((d, from_all)),
                }
            }
        }
        Ok(out.into_iter().map(|(d, _)| d).collect())
    }
}

impl std::fmt::Display for HeartDefect {
    /// The command-line form `class:amount` (`lps` alone), which [`str::parse`] reads back.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            HeartDefect::Cut { depth } => write!(f, "cut:{depth}"),
            HeartDefect::Commissure { columns } => write!(f, "commissure:{columns}"),
            HeartDefect::Wedges { count } => write!(f, "wedges:{count}"),
            HeartDefect::Corner { min_jacobian } => write!(f, "corner:{min_jacobian}"),
            HeartDefect::Lps => write!(f, "lps"),
            HeartDefect::Inverted { count } => write!(f, "inverted:{count}"),
        }
    }
}

impl std::str::FromStr for HeartDefect {
    type Err = String;
    /// `class` or `class:amount` (see [`HeartDefect::parse_list`]).
    fn from_str(s: &str) -> Result<HeartDefect, String> {
        let (name, amount) = match s.split_once(':') {
            Some((n, a)) => (n.trim(), Some(a.trim())),
            None => (s.trim(), None),
        };
        let default =
            HeartDefect::all().into_iter().find(|d| d.name().eq_ignore_ascii_case(name)).ok_or_else(|| {
                format!("unknown heart defect {name:?}; use cut, commissure, wedges, corner, lps, inverted or all")
            })?;
        let Some(a) = amount else { return Ok(default) };
        let real = || a.parse::<f64>().map_err(|_| format!("{name}:{a}: the amount is not a number"));
        let int = || a.parse::<usize>().map_err(|_| format!("{name}:{a}: the amount is not a whole number"));
        let d = match default {
            HeartDefect::Cut { .. } => HeartDefect::Cut { depth: real()? },
            HeartDefect::Commissure { .. } => HeartDefect::Commissure { columns: int()? },
            HeartDefect::Wedges { .. } => HeartDefect::Wedges { count: int()? },
            HeartDefect::Corner { .. } => HeartDefect::Corner { min_jacobian: real()? },
            HeartDefect::Inverted { .. } => HeartDefect::Inverted { count: int()? },
            HeartDefect::Lps => return Err("lps takes no amount".into()),
        };
        d.check()?;
        Ok(d)
    }
}

/// Writes `defects` into the clean heart `mesh` built with `layout` (world frame), in the
/// order of [`HeartDefect::all`]; returns what each did, in that order.
pub fn apply_defects(
    mesh: &mut VolumeMesh,
    layout: &HeartLayout,
    defects: &[HeartDefect],
) -> Result<Vec<DefectRecord>, HeartError> {
    let mut order: Vec<&HeartDefect> = defects.iter().collect();
    order.sort_by_key(|d| d.rank());
    let cells = CellIndex::new(layout);
    let mut records = Vec::with_capacity(order.len());
    for d in order {
        d.check().map_err(HeartError::Defect)?;
        let (touched, reached): (Vec<usize>, Option<f64>) = match *d {
            HeartDefect::Cut { depth } => (cut(mesh, layout, &cells, depth), Some(depth)),
            HeartDefect::Commissure { columns } => commissure(mesh, layout, &cells, columns)?,
            HeartDefect::Corner { min_jacobian } => corner(mesh, layout, &cells, min_jacobian)?,
            HeartDefect::Inverted { count } => inverted(mesh, layout, &cells, count)?,
            HeartDefect::Wedges { count } => wedges(mesh, layout, &cells, count)?,
            HeartDefect::Lps => {
                for p in &mut mesh.nodes {
                    *p = [-p[0], -p[1], p[2]];
                }
                (Vec::new(), None)
            }
        };
        let mut elements: Vec<u64> = touched.iter().map(|&c| mesh.cell_ids[c]).collect();
        elements.sort_unstable();
        elements.dedup();
        records.push(DefectRecord { defect: d.clone(), elements, reached });
    }
    Ok(records)
}

/// Cell indices of the structured heart ([`crate::heart`] writes AORTA rows, then each
/// leaflet, then the LV rows, each `(row, column, layer)` innermost last).
struct CellIndex {
    wall_layers: usize,
    n_theta: usize,
    row_wall: usize,
    aorta: usize,
    leaflet_start: Vec<usize>,
    lv_start: usize,
}

impl CellIndex {
    fn new(layout: &HeartLayout) -> CellIndex {
        let wall_layers = layout.n_layers - 1;
        let aorta = (layout.n_rows - 1 - layout.row_wall) * layout.n_theta * wall_layers;
        let mut leaflet_start = Vec::new();
        let mut next = aorta;
        for g in &layout.leaflets {
            leaflet_start.push(next);
            next += g.nu * g.nv * g.nt;
        }
        CellIndex {
            wall_layers,
            n_theta: layout.n_theta,
            row_wall: layout.row_wall,
            aorta,
            leaflet_start,
            lv_start: next,
        }
    }

    /// The wall hex `(column i, row m, layer l)`, `m ≥ row_wall` (AORTA) or below (LV).
    fn wall(&self, i: usize, m: usize, l: usize) -> usize {
        let i = i % self.n_theta;
        if m >= self.row_wall {
            debug_assert!((m - self.row_wall) * self.n_theta * self.wall_layers < self.aorta);
            ((m - self.row_wall) * self.n_theta + i) * self.wall_layers + l
        } else {
            self.lv_start + (m * self.n_theta + i) * self.wall_layers + l
        }
    }

    /// The hex `(j, kk, w)` of leaflet `k`.
    fn leaflet(&self, g: &LeafletGrid, k: usize, j: usize, kk: usize, w: usize) -> usize {
        self.leaflet_start[k] + (w * g.nv + kk) * g.nu + j
    }
}

/// `cut`: per leaflet, new nodes for the attachment row, `depth` along the wall's normal
/// (from the inner wall node to the next layer's), put into the leaflet's first row of
/// hexahedra instead of the shared wall nodes.
fn cut(mesh: &mut VolumeMesh, layout: &HeartLayout, cells: &CellIndex, depth: f64) -> Vec<usize> {
    let mut next_id = mesh.max_node_id() + 1;
    let mut touched = Vec::new();
    for (k, g) in layout.leaflets.iter().enumerate() {
        let mut remap: HashMap<u32, u32> = HashMap::new();
        for w in 0..=g.nt {
            for j in 0..=g.nu {
                let old = g.node(j, 0, w);
                let outer = layout.wall_node(g.first_column + j, layout.row_attach + w, 1);
                let p = mesh.nodes[old as usize];
                let n = normalize(sub(mesh.nodes[outer as usize], p));
                remap.insert(old, mesh.push_node(next_id, add(p, scale(n, depth))));
                next_id += 1;
            }
        }
        for w in 0..g.nt {
            for j in 0..g.nu {
                let c = cells.leaflet(g, k, j, 0, w);
                let (a, b) = (mesh.offsets[c] as usize, mesh.offsets[c + 1] as usize);
                for slot in &mut mesh.connectivity[a..b] {
                    if let Some(&n) = remap.get(slot) {
                        *slot = n;
                    }
                }
                touched.push(c);
            }
        }
    }
    touched
}

/// Moves a leaflet node column `(j, kk, ·)` by `d` (every thickness layer alike).
fn shift_column(mesh: &mut VolumeMesh, g: &LeafletGrid, j: usize, kk: usize, d: [f64; 3]) {
    for w in 0..=g.nt {
        let n = g.node(j, kk, w) as usize;
        mesh.nodes[n] = add(mesh.nodes[n], d);
    }
}

/// `commissure`: at each commissure, the facing surface nodes of the two cusps' last
/// `columns` element columns and top third of rows go to their common midpoint (each node
/// column moved alike through the thickness; the next column and row half-way, so no
/// element folds), making `columns × rows` face pairs of two leaflet sets coincide.
fn commissure(
    mesh: &mut VolumeMesh,
    layout: &HeartLayout,
    cells: &CellIndex,
    columns: usize,
) -> Result<(Vec<usize>, Option<f64>), HeartError> {
    let mut touched = Vec::new();
    let mut pairs = 0usize;
    for k in 0..3 {
        let (a, b) = (&layout.leaflets[k], &layout.leaflets[(k + 1) % 3]);
        let (nu, nv, nt) = (a.nu, a.nv, a.nt);
        let rows = nv.div_ceil(3);
        if columns + 1 >= nu / 2 || rows + 1 > nv {
            return Err(HeartError::Defect(format!("commissure:{columns} needs more than {nu} leaflet columns")));
        }
        // the thickness layers of `a` and `b` that face each other at the free-edge end
        let (wa, wb) = [(0, 0), (0, nt), (nt, 0), (nt, nt)]
            .into_iter()
            .min_by(|&(p, q), &(r, s)| {
                let d = |wa: usize, wb: usize| {
                    let v = sub(mesh.nodes[a.node(nu, nv, wa) as usize], mesh.nodes[b.node(0, nv, wb) as usize]);
                    dot(v, v)
                };
                d(p, q).total_cmp(&d(r, s))
            })
            .unwrap();
        for kk in nv - rows - 1..=nv {
            for s in 0..=columns + 1 {
                let weight = if kk < nv - rows || s > columns { 0.5 } else { 1.0 };
                let pa = mesh.nodes[a.node(nu - s, kk, wa) as usize];
                let pb = mesh.nodes[b.node(s, kk, wb) as usize];
                let mid = scale(add(pa, pb), 0.5);
                shift_column(mesh, a, nu - s, kk, scale(sub(mid, pa), weight));
                shift_column(mesh, b, s, kk, scale(sub(mid, pb), weight));
                if weight == 1.0 {
                    // bit-identical positions on both sides
                    mesh.nodes[b.node(s, kk, wb) as usize] = mesh.nodes[a.node(nu - s, kk, wa) as usize];
                }
            }
        }
        for kk in nv - rows - 2..nv {
            for s in 0..=columns + 1 {
                for w in 0..nt {
                    touched.push(cells.leaflet(a, k, nu - 1 - s, kk, w));
                    touched.push(cells.leaflet(b, (k + 1) % 3, s, kk, w));
                }
            }
        }
        pairs += columns * rows;
    }
    Ok((touched, Some(pairs as f64)))
}

/// Columns `count` evenly spaced round the root, starting `offset` columns in.
fn spread(n_theta: usize, count: usize, offset: usize) -> Vec<usize> {
    (0..count).map(|t| (offset + t * n_theta / count) % n_theta).collect()
}

/// `corner`: at three columns of the outlet ring, the outer node is pushed along the line
/// to the centre of the inner face of the hex it is corner 7 of (a dent through the wall,
/// which passes no other node, so the corner Jacobians fall continuously, to about −0.7
/// for these flat hexahedra; the line to the hex's centre reaches only about −0.4), until
/// the smallest corner scaled Jacobian of its two hexahedra is `target` (scan, then
/// bisection). Refused when that would cost a hex its positive volume or centre Jacobian.
fn corner(
    mesh: &mut VolumeMesh,
    layout: &HeartLayout,
    cells: &CellIndex,
    target: f64,
) -> Result<(Vec<usize>, Option<f64>), HeartError> {
    let (m, l) = (layout.n_rows - 2, layout.n_layers - 2);
    let mut touched = Vec::new();
    let mut reached = f64::INFINITY;
    for i in spread(layout.n_theta, 3, layout.n_theta / 6) {
        let node = layout.wall_node(i, m + 1, l + 1) as usize;
        let own = cells.wall(i, m, l);
        let pair = [own, cells.wall(i + layout.n_theta - 1, m, l)];
        let p0 = mesh.nodes[node];
        // the centre of the hex's inner face (the one opposite the node through the wall)
        let face = scale(mesh.cell(own)[..4].iter().fold([0.0; 3], |s, &n| add(s, mesh.nodes[n as usize])), 0.25);
        let at = |mesh: &mut VolumeMesh, t: f64| {
            mesh.nodes[node] = add(p0, scale(sub(face, p0), t));
            pair.iter().map(|&c| cell_min_scaled_jacobian(mesh, c)).fold(f64::INFINITY, f64::min)
        };
        let step = 0.01;
        let hi = (1..=95).map(|s| s as f64 * step).find(|&t| at(mesh, t) <= target);
        let Some(mut hi) = hi else {
            mesh.nodes[node] = p0;
            return Err(HeartError::Defect(format!("corner:{target} is out of reach at wall column {i}")));
        };
        let mut lo = hi - step;
        for _ in 0..50 {
            let t = 0.5 * (lo + hi);
            if at(mesh, t) <= target {
                hi = t;
            } else {
                lo = t;
            }
        }
        reached = reached.min(at(mesh, hi));
        for &c in &pair {
            if cell_volume(mesh, c) <= 0.0 || centre_jacobian(mesh, c) <= 0.0 {
                return Err(HeartError::Defect(format!(
                    "corner:{target} would invert element {} (wall column {i})",
                    mesh.cell_ids[c]
                )));
            }
        }
        touched.extend(pair);
    }
    Ok((touched, Some(reached)))
}

/// `inverted`: `count` hexahedra of the bottom LV row (the top wall row without an LV),
/// evenly spaced, written with top and bottom faces swapped: mirrored node order, so the
/// volume is exactly the clean element's negated and no node moves.
fn inverted(
    mesh: &mut VolumeMesh,
    layout: &HeartLayout,
    cells: &CellIndex,
    count: usize,
) -> Result<(Vec<usize>, Option<f64>), HeartError> {
    if count > layout.n_theta {
        return Err(HeartError::Defect(format!("inverted:{count} exceeds the {} wall columns", layout.n_theta)));
    }
    let (m, l) = if layout.row_wall > 0 { (0, cells.wall_layers / 2) } else { (layout.n_rows - 2, 0) };
    let mut touched = Vec::new();
    for i in spread(layout.n_theta, count, layout.n_theta / 12) {
        let c = cells.wall(i, m, l);
        let a = mesh.offsets[c] as usize;
        let hex = &mut mesh.connectivity[a..a + 8];
        let (bottom, top) = hex.split_at_mut(4);
        bottom.swap_with_slice(top);
        touched.push(c);
    }
    Ok((touched, Some(count as f64)))
}

/// `wedges`: `count` wall hexahedra half-way up the ascending aorta, in the middle layer,
/// split along the diagonal `(i, m)–(i+1, m+1)` of their two layer faces into the wedges
/// `0 1 2 4 5 6` (the hex's id) and `0 2 3 4 6 7` (a new id, same set and part). That
/// diagonal is the one [`calcmesh_mesh::mesh::split_quad`] picks for the neighbours' quads
/// (it starts at the smallest node index), so the wedges' triangles cover those quads
/// wholly and the boundary stays closed.
fn wedges(
    mesh: &mut VolumeMesh,
    layout: &HeartLayout,
    cells: &CellIndex,
    count: usize,
) -> Result<(Vec<usize>, Option<f64>), HeartError> {
    if 2 * count > layout.n_theta {
        return Err(HeartError::Defect(format!("wedges:{count} exceeds half the {} wall columns", layout.n_theta)));
    }
    let rows_above = layout.n_rows - 1 - (layout.row_attach + layout.leaflets[0].nt);
    let m = layout.n_rows - 1 - rows_above / 2;
    let l = cells.wall_layers / 2;
    let mut split: HashMap<usize, [u32; 6]> = HashMap::new();
    let mut second: Vec<(usize, [u32; 6])> = Vec::new();
    for i in spread(layout.n_theta, count, 1) {
        let i = i.min(layout.n_theta - 2);
        let c = cells.wall(i, m, l);
        let h: [u32; 8] = mesh.cell(c).try_into().expect("a hex");
        split.insert(c, [h[0], h[1], h[2], h[4], h[5], h[6]]);
        second.push((c, [h[0], h[2], h[3], h[4], h[6], h[7]]));
    }
    // rebuild the CSR arrays with the first wedges in place of their hexahedra
    let old = std::mem::take(&mut mesh.connectivity);
    let old_offsets = std::mem::replace(&mut mesh.offsets, vec![0]);
    for c in 0..mesh.num_cells() {
        match split.get(&c) {
            Some(w) => {
                mesh.kinds[c] = CellKind::Wedge6;
                mesh.connectivity.extend_from_slice(w);
            }
            None => mesh.connectivity.extend_from_slice(&old[old_offsets[c] as usize..old_offsets[c + 1] as usize]),
        }
        mesh.offsets.push(mesh.connectivity.len() as u32);
    }
    let mut touched: Vec<usize> = split.keys().copied().collect();
    let first_id = mesh.max_cell_id() + 1;
    for (next_id, (c, w)) in (first_id..).zip(second) {
        let part = mesh.cell_part[c];
        let new = mesh.push_cell(CellKind::Wedge6, next_id, &w, part) as usize;
        for set in mesh.element_sets.iter_mut().filter(|s| s.members.contains(&(c as u32))) {
            set.members.push(new as u32);
        }
        touched.push(new);
    }
    Ok((touched, Some(2.0 * count as f64)))
}

/// Reference coordinates of the hex corners (`Hex8` node order).
const HEX_REF: [[f64; 3]; 8] = [
    [-1.0, -1.0, -1.0],
    [1.0, -1.0, -1.0],
    [1.0, 1.0, -1.0],
    [-1.0, 1.0, -1.0],
    [-1.0, -1.0, 1.0],
    [1.0, -1.0, 1.0],
    [1.0, 1.0, 1.0],
    [-1.0, 1.0, 1.0],
];

/// Jacobian determinant of the trilinear map of hex `p` at reference point `x`.
fn hex_jacobian(p: &[[f64; 3]], x: [f64; 3]) -> f64 {
    let mut d = [[0.0; 3]; 3];
    for (n, r) in HEX_REF.iter().enumerate() {
        let f = [1.0 + r[0] * x[0], 1.0 + r[1] * x[1], 1.0 + r[2] * x[2]];
        let g = [r[0] * f[1] * f[2], r[1] * f[0] * f[2], r[2] * f[0] * f[1]];
        for (a, da) in d.iter_mut().enumerate() {
            *da = add(*da, scale(p[n], g[a] / 8.0));
        }
    }
    dot(cross(d[0], d[1]), d[2])
}

/// Jacobian determinant of the linear-by-linear map of wedge `p` at `(r, s, ζ)`.
fn wedge_jacobian(p: &[[f64; 3]], r: f64, s: f64, z: f64) -> f64 {
    let (lo, hi) = (0.5 * (1.0 - z), 0.5 * (1.0 + z));
    let bottom = |a: usize, b: usize| sub(p[b], p[a]);
    let dr = add(scale(bottom(0, 1), lo), scale(bottom(3, 4), hi));
    let ds = add(scale(bottom(0, 2), lo), scale(bottom(3, 5), hi));
    let w = [1.0 - r - s, r, s];
    let dz = (0..3).fold([0.0; 3], |acc, k| add(acc, scale(sub(p[k + 3], p[k]), 0.5 * w[k])));
    dot(cross(dr, ds), dz)
}

/// Signed volume of solid cell `c`: the integral of its Jacobian determinant (2×2×2 Gauss
/// for a hex, centroid × 2-point Gauss for a wedge, exact for both; tetrahedra and
/// pyramids by their tetrahedra). Negative for an inverted cell; shells give 0.
pub fn cell_volume(mesh: &VolumeMesh, c: usize) -> f64 {
    let p: Vec<[f64; 3]> = mesh.cell(c).iter().map(|&n| mesh.nodes[n as usize]).collect();
    let g = 1.0 / 3f64.sqrt();
    match mesh.kinds[c] {
        CellKind::Hex8 => {
            let pts = (0..8).map(|k| [k & 1, (k >> 1) & 1, (k >> 2) & 1].map(|b| if b == 0 { -g } else { g }));
            pts.map(|x| hex_jacobian(&p, x)).sum()
        }
        CellKind::Wedge6 => {
            0.5 * (wedge_jacobian(&p, 1.0 / 3.0, 1.0 / 3.0, -g) + wedge_jacobian(&p, 1.0 / 3.0, 1.0 / 3.0, g))
        }
        CellKind::Tet4 => calcmesh_mesh::tet::volume(p[0], p[1], p[2], p[3]),
        CellKind::Pyramid5 => {
            calcmesh_mesh::tet::volume(p[0], p[1], p[2], p[4]) + calcmesh_mesh::tet::volume(p[0], p[2], p[3], p[4])
        }
        CellKind::Tri3 | CellKind::Quad4 => 0.0,
    }
}

/// Jacobian determinant at the centre of solid cell `c` (per unit reference volume, so a
/// hex's value × 8 is its volume when it is a parallelepiped); what a solver checks
/// first. Tetrahedra and pyramids: their volume; shells 0.
pub fn centre_jacobian(mesh: &VolumeMesh, c: usize) -> f64 {
    let p: Vec<[f64; 3]> = mesh.cell(c).iter().map(|&n| mesh.nodes[n as usize]).collect();
    match mesh.kinds[c] {
        CellKind::Hex8 => hex_jacobian(&p, [0.0; 3]),
        CellKind::Wedge6 => wedge_jacobian(&p, 1.0 / 3.0, 1.0 / 3.0, 0.0),
        _ => cell_volume(mesh, c),
    }
}
