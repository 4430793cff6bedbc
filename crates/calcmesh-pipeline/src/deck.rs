//! A simulation deck for a calcified heart mesh (CalculiX or Abaqus): the analysis
//! around the mesh, in a file that `*INCLUDE`s it.
//!
//! What [`write_deck`] guarantees, each a test:
//!
//! * **every solid element gets exactly one section**: the deck defines its own disjoint
//!   element sets (`DECK_WALL`, `DECK_LEAFLETS`, `DECK_LV`, `DECK_OTHER`,
//!   `DECK_CALCIFICATION`) from the roles of [`PartMap`] and the calcification part of
//!   [`AssembleParams`]; the mesh's own sets (`CALC_n`, `CALC_SLIVERS`, overlapping ones of
//!   the heart) carry none;
//! * **the boundary rings are found, not assumed**: the root's axis is the principal axis
//!   of the heart's nodes; `DECK_INLET` and `DECK_OUTLET` are the nodes of the boundary
//!   faces that face along the axis at its two ends (within `ring_tolerance_mm`); the
//!   inlet is the end nearer the LV (without an LV: nearer the leaflets);
//! * **the pressure surface** `DECK_PRESSURE` holds the boundary faces of the whole mesh
//!   that are leaflet faces facing downstream (the aortic side: outward normal · axis > 0)
//!   or calcification faces; faces in contact with other elements are interior and never
//!   in it;
//! * **the hex–tet interface is compatible** (with [`Interface::Equations`], the default):
//!   a heart quad covered by two calcification triangles gets `*EQUATION`s that remove
//!   its bilinear twist, so the quad and the triangles interpolate one field;
//! * one quasi-static step with nonlinear geometry: both rings fixed, the transvalvular
//!   pressure ramped on `DECK_PRESSURE`; displacements, stresses and strains written.
//!
//! Units are the mesh's: mm, so moduli and pressure are in MPa (N/mm²). The materials are
//! linear elastic (a first, stated approximation of tissue that is hyperelastic and
//! anisotropic); the defaults and their sources are in `docs/simulation.md`.

use crate::assemble::AssembleParams;
use crate::parts::{PartMap, PartsError, Role};
use calcmesh_mesh::topology::boundary_surface;
use calcmesh_mesh::vec3::{add, dot, normalize, sub};
use calcmesh_mesh::VolumeMesh;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write;

/// Which solver the deck is written for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeckFormat {
    /// No deck (the default of `run`, `mesh` and `demo`).
    #[default]
    None,
    /// CalculiX (`ccx`): `*NODE FILE` / `*EL FILE` output.
    Calculix,
    /// Abaqus/Standard: `*OUTPUT, FIELD` output.
    Abaqus,
}

/// How a heart quad face meets the two calcification triangles that cover it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Interface {
    /// Shared nodes only: the hex face is bilinear, the two triangles linear, so the
    /// fields may open a gap along the quad's diagonal (largest at its centre).
    Shared,
    /// Also `*EQUATION`s `u_a − u_b + u_c − u_d = 0` per quad and direction: the quad's
    /// bilinear twist vanishes and both sides interpolate the same linear field.
    #[default]
    Equations,
}

/// A linear elastic material.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Elastic {
    /// Young's modulus, MPa.
    pub youngs_modulus_mpa: f64,
    /// Poisson's ratio, in [0, 0.5).
    pub poisson_ratio: f64,
}

/// `[deck]`: what the simulation deck holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeckParams {
    /// `"none"`, `"calculix"` or `"abaqus"` (the CLI's `--deck`). Default `"none"`.
    pub format: DeckFormat,
    /// Transvalvular pressure on the aortic side, MPa. Default 0.0107 (80 mmHg, diastole).
    pub pressure_mpa: f64,
    /// First increment, as a fraction of the step. Default 0.1.
    pub initial_increment: f64,
    /// Most increments of the step. Default 100.
    pub max_increments: u32,
    /// How far from the axis' end a ring face may lie, mm. Default 0.5.
    pub ring_tolerance_mm: f64,
    /// The hex–tet interface: `"equations"` (default) or `"shared"` (nodes only).
    pub interface: Interface,
    /// Aortic wall. Default E 2 MPa, ν 0.45.
    pub wall: Elastic,
    /// Leaflets. Default E 2 MPa, ν 0.45.
    pub leaflet: Elastic,
    /// LV myocardium. Default E 0.5 MPa, ν 0.45.
    pub lv: Elastic,
    /// Solid elements of no role. Default E 2 MPa, ν 0.45.
    pub other: Elastic,
    /// Calcification. Default E 12.6 MPa, ν 0.3.
    pub calcification: Elastic,
}

impl Default for DeckParams {
    fn default() -> Self {
        let soft = Elastic { youngs_modulus_mpa: 2.0, poisson_ratio: 0.45 };
        DeckParams {
            format: DeckFormat::None,
            pressure_mpa: 0.0107,
            initial_increment: 0.1,
            max_increments: 100,
            ring_tolerance_mm: 0.5,
            interface: Interface::Equations,
            wall: soft,
            leaflet: soft,
            lv: Elastic { youngs_modulus_mpa: 0.5, poisson_ratio: 0.45 },
            other: soft,
            calcification: Elastic { youngs_modulus_mpa: 12.6, poisson_ratio: 0.3 },
        }
    }
}

impl DeckParams {
    /// Checks every value's range; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        let pos =
            |k: &str, v: f64| if v.is_finite() && v > 0.0 { Ok(()) } else { Err(format!("{k} = {v} must be > 0")) };
        pos("pressure_mpa", self.pressure_mpa)?;
        pos("ring_tolerance_mm", self.ring_tolerance_mm)?;
        if !(self.initial_increment > 0.0 && self.initial_increment <= 1.0) {
            return Err(format!("initial_increment = {} must be in (0, 1]", self.initial_increment));
        }
        if !(1..=100_000).contains(&self.max_increments) {
            return Err(format!("max_increments = {} must be in 1..=100000", self.max_increments));
        }
        for (name, m) in self.materials() {
            pos(&format!("{name}.youngs_modulus_mpa"), m.youngs_modulus_mpa)?;
            if !(m.poisson_ratio >= 0.0 && m.poisson_ratio < 0.5) {
                return Err(format!("{name}.poisson_ratio = {} must be in [0, 0.5)", m.poisson_ratio));
            }
        }
        Ok(())
    }

    fn materials(&self) -> [(&'static str, Elastic); 5] {
        [
            ("wall", self.wall),
            ("leaflet", self.leaflet),
            ("lv", self.lv),
            ("other", self.other),
            ("calcification", self.calcification),
        ]
    }
}

/// Why no deck could be written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DeckError {
    /// The heart's parts could not be told apart.
    #[error(transparent)]
    Parts(#[from] PartsError),
    /// Shell elements need a shell section, which the deck does not write.
    #[error(
        "{count} shell element(s) (S3/S4), e.g. element {first}: the deck writes solid sections only; remove them"
    )]
    ShellElements {
        /// How many.
        count: usize,
        /// The first one's id.
        first: u64,
    },
    /// An end of the root has no face facing along its axis.
    #[error(
        "no {which} ring: no boundary face at the {which} end of the root's axis faces along it (within \
         [deck] ring_tolerance_mm = {tolerance_mm} mm); is the mesh cut open there?"
    )]
    NoRing {
        /// `"inlet"` or `"outlet"`.
        which: &'static str,
        /// The tolerance used.
        tolerance_mm: f64,
    },
    /// No leaflet face faces the aorta and there is no calcification.
    #[error("the pressure surface is empty: no leaflet boundary face faces downstream and there is no calcification")]
    NoPressureFaces,
}

/// What [`write_deck`] put in the deck, for the report and the tests.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DeckSummary {
    /// `(deck element set, material, element count)`, one per non-empty section.
    pub sections: Vec<(String, String, usize)>,
    /// Node ids of `DECK_INLET` and `DECK_OUTLET`.
    pub inlet: Vec<u64>,
    /// See `inlet`.
    pub outlet: Vec<u64>,
    /// `(element id, face number Sn, 1-based)` of `DECK_PRESSURE`.
    pub pressure_faces: Vec<(u64, u8)>,
    /// Quads half covered by calcification triangles, left out of the pressure surface.
    pub half_covered_quads: usize,
    /// Unit axis from inlet to outlet.
    pub axis: [f64; 3],
    /// Heart quads covered by two calcification triangles, as node ids `[a, b, c, d]`
    /// with the triangles' diagonal `a–c`.
    pub covered_quads: Vec<[u64; 4]>,
    /// How many covered quads got `*EQUATION`s (none with `interface = "shared"`; a quad
    /// whose four nodes are all taken, or fixed, gets none).
    pub constrained_quads: usize,
}

/// A deck: its text and what it holds.
#[derive(Clone, Debug)]
pub struct Deck {
    /// The deck, `*INCLUDE, INPUT=<mesh_file>` first.
    pub text: String,
    /// What it holds.
    pub summary: DeckSummary,
}

/// The section group of each cell: 0 wall, 1 leaflets, 2 LV, 3 other, 4 calcification.
const GROUPS: [(&str, &str); 5] = [
    ("DECK_WALL", "WALL"),
    ("DECK_LEAFLETS", "LEAFLET"),
    ("DECK_LV", "LV"),
    ("DECK_OTHER", "OTHER"),
    ("DECK_CALCIFICATION", "CALCIFICATION"),
];

/// Writes the deck for `mesh` (read back from, or about to be written as, `mesh_file`).
pub fn write_deck(
    mesh: &VolumeMesh,
    mesh_file: &str,
    format: DeckFormat,
    params: &DeckParams,
    parts: &PartMap,
    assemble: &AssembleParams,
) -> Result<Deck, DeckError> {
    let groups = section_groups(mesh, parts, assemble)?;
    let axis = root_axis(mesh, &groups);
    let (inlet, outlet) = rings(mesh, &groups, axis, params.ring_tolerance_mm)?;
    let (pressure_faces, half_covered_quads) = pressure_faces(mesh, &groups, axis);
    if pressure_faces.is_empty() {
        return Err(DeckError::NoPressureFaces);
    }
    let covered_quads = covered_quads(mesh, &groups);
    let mut summary =
        DeckSummary { inlet, outlet, pressure_faces, half_covered_quads, axis, covered_quads, ..Default::default() };
    let text = deck_text(mesh, mesh_file, format, params, &groups, &mut summary);
    Ok(Deck { text, summary })
}

/// The group ([`GROUPS`]) of every cell.
fn section_groups(mesh: &VolumeMesh, parts: &PartMap, assemble: &AssembleParams) -> Result<Vec<u8>, DeckError> {
    let shells: Vec<usize> = (0..mesh.num_cells()).filter(|&c| !mesh.kinds[c].is_volume()).collect();
    if let Some(&c) = shells.first() {
        return Err(DeckError::ShellElements { count: shells.len(), first: mesh.cell_ids[c] });
    }
    let roles = parts.classify(mesh)?.roles;
    let mut calc = vec![false; mesh.num_cells()];
    for (c, &p) in mesh.cell_part.iter().enumerate() {
        calc[c] = mesh.part_names.get(p as usize).is_some_and(|n| n.eq_ignore_ascii_case(&assemble.part));
    }
    if let Some(s) = mesh.element_set(&assemble.part) {
        for &c in &s.members {
            calc[c as usize] = true;
        }
    }
    Ok((0..mesh.num_cells())
        .map(|c| match (calc[c], roles[c]) {
            (true, _) => 4,
            (_, Role::Wall) => 0,
            (_, Role::Leaflet(_)) => 1,
            (_, Role::Lv) => 2,
            (_, Role::Other) => 3,
        })
        .collect())
}

/// The principal axis of the heart's nodes (power iteration on their covariance),
/// pointing from the inlet to the outlet: the inlet is the end nearer the LV, or, in a
/// heart without one, nearer the leaflets.
fn root_axis(mesh: &VolumeMesh, groups: &[u8]) -> [f64; 3] {
    let heart_nodes = nodes_of(mesh, groups, |g| g < 4);
    let lv_nodes = nodes_of(mesh, groups, |g| g == 2);
    let upstream = if lv_nodes.is_empty() { nodes_of(mesh, groups, |g| g == 1) } else { lv_nodes };
    let centre = mean(mesh, &heart_nodes);
    let mut cov = [[0.0; 3]; 3];
    for &n in &heart_nodes {
        let d = sub(mesh.nodes[n as usize], centre);
        for (i, row) in cov.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v += d[i] * d[j];
            }
        }
    }
    // start from the covariance's largest column: never orthogonal to the main axis
    let mut a = *cov.iter().max_by(|x, y| dot(**x, **x).total_cmp(&dot(**y, **y))).unwrap();
    for _ in 0..200 {
        let b = [dot(cov[0], a), dot(cov[1], a), dot(cov[2], a)];
        let n = dot(b, b).sqrt();
        if n == 0.0 {
            return [0.0, 0.0, 1.0];
        }
        a = b.map(|x| x / n);
    }
    let (lo, hi) = extent(mesh, &heart_nodes, a);
    let l = dot(mean(mesh, &upstream), a);
    if l - lo > hi - l {
        a = a.map(|x| -x);
    }
    a
}

/// `DECK_INLET`, `DECK_OUTLET`: nodes of the heart's boundary faces at the ends of `axis`
/// that face along it.
fn rings(mesh: &VolumeMesh, groups: &[u8], axis: [f64; 3], tol: f64) -> Result<(Vec<u64>, Vec<u64>), DeckError> {
    let heart_nodes = nodes_of(mesh, groups, |g| g < 4);
    let (lo, hi) = extent(mesh, &heart_nodes, axis);
    let surface = boundary_surface(mesh, |c| groups[c] < 4);
    let node_of = surface.vertex_node.as_ref().expect("boundary_surface fills vertex_node");
    let mut ends = [Vec::new(), Vec::new()];
    for t in &surface.triangles {
        let p = t.map(|v| surface.vertices[v as usize]);
        let n = normal(&p);
        let c = dot(p.iter().fold([0.0; 3], |s, q| add(s, *q)).map(|x| x / 3.0), axis);
        let along = dot(n, axis);
        let end = if c - lo <= tol && along < -0.8 {
            0
        } else if hi - c <= tol && along > 0.8 {
            1
        } else {
            continue;
        };
        ends[end].extend(t.iter().map(|&v| mesh.node_ids[node_of[v as usize] as usize]));
    }
    for (e, which) in ends.iter_mut().zip(["inlet", "outlet"]) {
        e.sort_unstable();
        e.dedup();
        if e.is_empty() {
            return Err(DeckError::NoRing { which, tolerance_mm: tol });
        }
    }
    let [inlet, outlet] = ends;
    Ok((inlet, outlet))
}

/// `DECK_PRESSURE`: whole boundary faces of leaflets facing downstream and of the
/// calcification, as `(element id, Sn)`; and how many quads were only half on the
/// boundary (covered by one calcification triangle) and left out.
fn pressure_faces(mesh: &VolumeMesh, groups: &[u8], axis: [f64; 3]) -> (Vec<(u64, u8)>, usize) {
    let surface = boundary_surface(mesh, |_| true);
    let sources = surface.face_source.as_ref().expect("boundary_surface fills face_source");
    let mut triangles: BTreeMap<(u32, u8), usize> = BTreeMap::new();
    for &s in sources {
        *triangles.entry(s).or_default() += 1;
    }
    let mut faces = Vec::new();
    let mut half = 0;
    for (&(c, f), &count) in &triangles {
        let (c, f) = (c as usize, f as usize);
        let local = mesh.kinds[c].faces()[f];
        if count < local.len() - 2 {
            half += 1;
            continue;
        }
        let p: Vec<[f64; 3]> = local.iter().map(|&i| mesh.nodes[mesh.cell(c)[i] as usize]).collect();
        let keep = match groups[c] {
            4 => true,
            1 => dot(normal(&p), axis) > 0.0,
            _ => false,
        };
        if keep {
            faces.push((mesh.cell_ids[c], f as u8 + 1));
        }
    }
    faces.sort_unstable();
    (faces, half)
}

/// Heart quad faces covered by two faces of calcification tetrahedra, as node ids
/// rotated so that the triangles' diagonal is `a–c`; sorted.
fn covered_quads(mesh: &VolumeMesh, groups: &[u8]) -> Vec<[u64; 4]> {
    let mut triangles = std::collections::HashSet::new();
    for c in (0..mesh.num_cells()).filter(|&c| groups[c] == 4) {
        for f in mesh.kinds[c].faces() {
            let mut t: Vec<u32> = f.iter().map(|&i| mesh.cell(c)[i]).collect();
            t.sort_unstable();
            triangles.insert(t);
        }
    }
    let has = |a: u32, b: u32, c: u32| {
        let mut t = vec![a, b, c];
        t.sort_unstable();
        triangles.contains(&t)
    };
    let mut out = BTreeMap::new();
    for c in (0..mesh.num_cells()).filter(|&c| groups[c] < 4) {
        for f in mesh.kinds[c].faces().iter().filter(|f| f.len() == 4) {
            let q: Vec<u32> = f.iter().map(|&i| mesh.cell(c)[i]).collect();
            for r in 0..2 {
                let [a, b, c2, d] = [q[r], q[r + 1], q[(r + 2) % 4], q[(r + 3) % 4]];
                if has(a, b, c2) && has(a, c2, d) {
                    let mut key = q.clone();
                    key.sort_unstable();
                    out.insert(key, [a, b, c2, d].map(|n| mesh.node_ids[n as usize]));
                }
            }
        }
    }
    out.into_values().collect()
}

/// `*EQUATION`s `u_a − u_b + u_c − u_d = 0` (each direction) for the covered quads.
/// The dependent (first) node of each is one that no earlier equation uses and no
/// boundary condition fixes, so substituting earlier dependents never cancels it
/// (CalculiX's cascade refuses a zero dependent coefficient); a quad whose four nodes
/// are all taken gets none. Returns how many quads got them.
fn interface_equations(d: &mut String, summary: &DeckSummary) -> usize {
    let mut used: std::collections::HashSet<u64> = summary.inlet.iter().chain(&summary.outlet).copied().collect();
    let mut n = 0;
    for q in &summary.covered_quads {
        let Some(k) = (0..4).find(|&k| !used.contains(&q[k])) else { continue };
        used.extend(q);
        n += 1;
        let order = [k, (k + 1) % 4, (k + 2) % 4, (k + 3) % 4];
        for dof in 1..=3 {
            let terms: Vec<String> = order
                .iter()
                .map(|&i| format!("{}, {dof}, {}", q[i], if i % 2 == k % 2 { "1." } else { "-1." }))
                .collect();
            let _ = writeln!(d, "*EQUATION\n4\n{}", terms.join(", "));
        }
    }
    n
}

/// The deck's text.
fn deck_text(
    mesh: &VolumeMesh,
    mesh_file: &str,
    format: DeckFormat,
    params: &DeckParams,
    groups: &[u8],
    summary: &mut DeckSummary,
) -> String {
    let mut d = String::new();
    let solver = if format == DeckFormat::Abaqus { "Abaqus/Standard" } else { "CalculiX" };
    let _ = writeln!(d, "** simulation deck for {solver}, written by calcmesh {}", env!("CARGO_PKG_VERSION"));
    let _ = writeln!(d, "** units: mm, MPa (N/mm^2); linear elastic materials from the [deck] configuration");
    let _ = writeln!(
        d,
        "** rings: DECK_INLET {} nodes, DECK_OUTLET {} nodes; axis inlet->outlet ({:.4}, {:.4}, {:.4})",
        summary.inlet.len(),
        summary.outlet.len(),
        summary.axis[0],
        summary.axis[1],
        summary.axis[2]
    );
    if format == DeckFormat::Abaqus {
        d += "*HEADING\ncalcmesh simulation deck\n";
    }
    let _ = writeln!(d, "*INCLUDE, INPUT={mesh_file}");
    let materials = [params.wall, params.leaflet, params.lv, params.other, params.calcification];
    for (g, ((set, material), m)) in GROUPS.iter().zip(materials).enumerate() {
        let ids: Vec<u64> = (0..mesh.num_cells()).filter(|&c| groups[c] == g as u8).map(|c| mesh.cell_ids[c]).collect();
        if ids.is_empty() {
            continue;
        }
        id_list(&mut d, &format!("*ELSET, ELSET={set}"), &ids);
        let _ = writeln!(d, "*MATERIAL, NAME={material}\n*ELASTIC\n{:e}, {}", m.youngs_modulus_mpa, m.poisson_ratio);
        let _ = writeln!(d, "*SOLID SECTION, ELSET={set}, MATERIAL={material}");
        summary.sections.push((set.to_string(), material.to_string(), ids.len()));
    }
    id_list(&mut d, "*NSET, NSET=DECK_INLET", &summary.inlet);
    id_list(&mut d, "*NSET, NSET=DECK_OUTLET", &summary.outlet);
    let leaflet_nodes: Vec<u64> =
        nodes_of(mesh, groups, |g| g == 1).iter().map(|&n| mesh.node_ids[n as usize]).collect();
    id_list(&mut d, "*NSET, NSET=DECK_LEAFLET_NODES", &leaflet_nodes);
    let mut quad_nodes: Vec<u64> = summary.covered_quads.iter().flatten().copied().collect();
    quad_nodes.sort_unstable();
    quad_nodes.dedup();
    if !quad_nodes.is_empty() {
        id_list(&mut d, "*NSET, NSET=DECK_INTERFACE_NODES", &quad_nodes);
    }
    if params.interface == Interface::Equations {
        summary.constrained_quads = interface_equations(&mut d, summary);
    }
    d += "*SURFACE, NAME=DECK_PRESSURE, TYPE=ELEMENT\n";
    for (e, s) in &summary.pressure_faces {
        let _ = writeln!(d, "{e}, S{s}");
    }
    step_text(&mut d, format, params, !quad_nodes.is_empty());
    d
}

/// The quasi-static pressure step with nonlinear geometry, and its output requests.
fn step_text(d: &mut String, format: DeckFormat, params: &DeckParams, interface_nodes: bool) {
    let _ = writeln!(d, "*STEP, NLGEOM, INC={}", params.max_increments);
    let min = (params.initial_increment * 1e-4).min(1e-5);
    let _ = writeln!(d, "*STATIC\n{}, 1.0, {min:e}, {}", params.initial_increment, params.initial_increment.max(0.25));
    d.push_str("*BOUNDARY\nDECK_INLET, 1, 3\nDECK_OUTLET, 1, 3\n");
    let _ = writeln!(d, "*DSLOAD\nDECK_PRESSURE, P, {:e}", params.pressure_mpa);
    if format == DeckFormat::Abaqus {
        d.push_str("*OUTPUT, FIELD\n*NODE OUTPUT\nU, RF\n*ELEMENT OUTPUT\nS, LE\n");
    } else {
        d.push_str("*NODE FILE\nU, RF\n*EL FILE\nS, E\n");
    }
    d.push_str("*NODE PRINT, NSET=DECK_LEAFLET_NODES\nU\n");
    if interface_nodes {
        d.push_str("*NODE PRINT, NSET=DECK_INTERFACE_NODES\nU\n");
    }
    d.push_str("*END STEP\n");
}

/// `header` and then `ids`, 16 per line.
fn id_list(d: &mut String, header: &str, ids: &[u64]) {
    d.push_str(header);
    d.push('\n');
    for chunk in ids.chunks(16) {
        let line: Vec<String> = chunk.iter().map(u64::to_string).collect();
        d.push_str(&line.join(", "));
        d.push('\n');
    }
}

/// Node indices used by cells whose group passes `keep`, ascending.
fn nodes_of(mesh: &VolumeMesh, groups: &[u8], keep: impl Fn(u8) -> bool) -> Vec<u32> {
    let mut used = vec![false; mesh.num_nodes()];
    for c in (0..mesh.num_cells()).filter(|&c| keep(groups[c])) {
        for &n in mesh.cell(c) {
            used[n as usize] = true;
        }
    }
    (0..mesh.num_nodes() as u32).filter(|&n| used[n as usize]).collect()
}

fn mean(mesh: &VolumeMesh, nodes: &[u32]) -> [f64; 3] {
    let s = nodes.iter().fold([0.0; 3], |s, &n| add(s, mesh.nodes[n as usize]));
    s.map(|x| x / nodes.len().max(1) as f64)
}

fn extent(mesh: &VolumeMesh, nodes: &[u32], axis: [f64; 3]) -> (f64, f64) {
    nodes.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &n| {
        let t = dot(mesh.nodes[n as usize], axis);
        (lo.min(t), hi.max(t))
    })
}

/// Unit normal of a planar polygon (Newell's method), following its node order.
fn normal(p: &[[f64; 3]]) -> [f64; 3] {
    let mut n = [0.0; 3];
    for i in 0..p.len() {
        let (a, b) = (p[i], p[(i + 1) % p.len()]);
        n[0] += (a[1] - b[1]) * (a[2] + b[2]);
        n[1] += (a[2] - b[2]) * (a[0] + b[0]);
        n[2] += (a[0] - b[0]) * (a[1] + b[1]);
    }
    normalize(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::{CellKind, NamedSet};
    use calcmesh_phantom::{generate_model, PhantomParams, Preset};
    use std::collections::BTreeSet;

    /// The phantom's heart with one calcification tetrahedron on a leaflet node and a
    /// reporting set (`CALC_1`) overlapping both.
    fn heart_with_calcification() -> VolumeMesh {
        let params = PhantomParams { preset: Preset::None, ..PhantomParams::default() };
        let mut m = generate_model(&params).unwrap().heart;
        let leaflet = m.element_set("LEAFLET1").unwrap().members[0] as usize;
        let base = m.cell(leaflet)[0];
        let p = m.nodes[base as usize];
        let ids = m.max_node_id();
        let n: Vec<u32> = (1..=3)
            .map(|k| {
                let mut q = p;
                q[k - 1] += 0.3;
                m.push_node(ids + k as u64, q)
            })
            .collect();
        let part = m.part_index("CALCIFICATION");
        let id = m.max_cell_id() + 1;
        let c = m.push_cell(CellKind::Tet4, id, &[base, n[0], n[1], n[2]], part);
        m.element_sets.push(NamedSet { name: "CALCIFICATION".into(), members: vec![c] });
        m.element_sets.push(NamedSet { name: "CALC_1".into(), members: vec![c, leaflet as u32] });
        m
    }

    fn deck(m: &VolumeMesh, format: DeckFormat) -> Deck {
        write_deck(m, "calcified.inp", format, &DeckParams::default(), &PartMap::default(), &AssembleParams::default())
            .unwrap()
    }

    /// `name` → its ids, for every `*ELSET`/`*NSET` of the deck.
    fn sets(text: &str) -> BTreeMap<String, Vec<u64>> {
        let mut out: BTreeMap<String, Vec<u64>> = BTreeMap::new();
        let mut current = None;
        for line in text.lines() {
            if line.starts_with('*') {
                let is_set = line.starts_with("*ELSET") || line.starts_with("*NSET");
                current = line.split("SET=").nth(1).filter(|_| is_set).map(str::to_string);
                continue;
            }
            if let Some(name) = &current {
                out.entry(name.clone()).or_default().extend(line.split(',').map(|t| t.trim().parse::<u64>().unwrap()));
            }
        }
        out
    }

    #[test]
    fn every_solid_element_gets_exactly_one_section_and_reporting_sets_none() {
        let m = heart_with_calcification();
        let d = deck(&m, DeckFormat::Calculix);
        let sets = sets(&d.text);
        let sectioned: Vec<&str> =
            d.text.lines().filter_map(|l| l.strip_prefix("*SOLID SECTION, ELSET=")?.split(',').next()).collect();
        assert_eq!(sectioned, ["DECK_WALL", "DECK_LEAFLETS", "DECK_LV", "DECK_CALCIFICATION"]);
        let mut seen = BTreeSet::new();
        for s in &sectioned {
            for id in &sets[*s] {
                assert!(seen.insert(*id), "element {id} has two sections");
            }
        }
        assert_eq!(seen, m.cell_ids.iter().copied().collect::<BTreeSet<_>>(), "every element has a section");
        assert_eq!(sets["DECK_CALCIFICATION"], [m.max_cell_id()]);
        assert!(!d.text.contains("ELSET=CALC_1"), "a reporting set carries no section");
    }

    #[test]
    fn the_rings_are_the_phantoms_lv_base_and_aortic_outlet() {
        let m = heart_with_calcification();
        let d = deck(&m, DeckFormat::Calculix);
        let ids = |name: &str| {
            let mut v: Vec<u64> = m.node_set(name).unwrap().members.iter().map(|&n| m.node_ids[n as usize]).collect();
            v.sort_unstable();
            v
        };
        assert_eq!(d.summary.inlet, ids("LV_BASE"));
        assert_eq!(d.summary.outlet, ids("AORTA_OUTLET"));
        assert_eq!(sets(&d.text)["DECK_INLET"], d.summary.inlet);
    }

    #[test]
    fn the_pressure_surface_is_downstream_leaflet_faces_and_calcification_faces() {
        let m = heart_with_calcification();
        let d = deck(&m, DeckFormat::Calculix);
        let params = AssembleParams::default();
        let groups = section_groups(&m, &PartMap::default(), &params).unwrap();
        let index: BTreeMap<u64, usize> = m.cell_ids.iter().enumerate().map(|(c, &id)| (id, c)).collect();
        let mut calc_faces = 0;
        for &(id, s) in &d.summary.pressure_faces {
            let c = index[&id];
            match groups[c] {
                4 => calc_faces += 1,
                1 => {
                    let local = m.kinds[c].faces()[s as usize - 1];
                    let p: Vec<[f64; 3]> = local.iter().map(|&i| m.nodes[m.cell(c)[i] as usize]).collect();
                    assert!(dot(normal(&p), d.summary.axis) > 0.0, "element {id} S{s} faces upstream");
                }
                g => panic!("element {id} of group {g} is in the pressure surface"),
            }
        }
        // the tetrahedron's face on the leaflet node fan is exposed: all 4 faces, as it
        // shares only one node with the leaflet
        assert_eq!(calc_faces, 4);
        assert!(d.summary.pressure_faces.len() > 100, "{}", d.summary.pressure_faces.len());
        let text_faces =
            d.text.lines().filter(|l| l.ends_with(|c: char| c.is_ascii_digit()) && l.contains(", S")).count();
        assert_eq!(text_faces, d.summary.pressure_faces.len());
    }

    #[test]
    fn the_formats_differ_only_in_their_output_requests() {
        let m = heart_with_calcification();
        let (c, a) = (deck(&m, DeckFormat::Calculix).text, deck(&m, DeckFormat::Abaqus).text);
        assert!(c.contains("*NODE FILE") && !c.contains("*OUTPUT, FIELD"));
        assert!(a.contains("*OUTPUT, FIELD") && a.contains("*HEADING") && !a.contains("*NODE FILE"));
        for t in [&c, &a] {
            assert!(t.contains("*INCLUDE, INPUT=calcified.inp\n") && t.contains("*STEP, NLGEOM"));
            assert!(t.contains("*DSLOAD\nDECK_PRESSURE, P, 1.07e-2\n"), "{}", &t[t.len() - 300..]);
        }
    }

    #[test]
    fn a_quad_covered_by_two_triangles_gets_equations_that_vanish_on_linear_fields() {
        let mut m = VolumeMesh::new();
        let cube = [
            [0., 0., 0.],
            [1., 0., 0.],
            [1., 1., 0.],
            [0., 1., 0.],
            [0., 0., 1.],
            [1., 0., 1.],
            [1., 1., 1.],
            [0., 1., 1.],
        ];
        for (i, p) in cube.iter().chain(&[[0.5, 0.5, -1.0]]).enumerate() {
            m.push_node(i as u64 + 1, *p);
        }
        let (wall, calc) = (m.part_index("AORTA"), m.part_index("CALCIFICATION"));
        m.push_cell(CellKind::Hex8, 1, &[0, 1, 2, 3, 4, 5, 6, 7], wall);
        m.push_cell(CellKind::Tet4, 2, &[0, 2, 1, 8], calc);
        m.push_cell(CellKind::Tet4, 3, &[0, 3, 2, 8], calc);
        let groups = [0, 4, 4];
        let quads = covered_quads(&m, &groups);
        assert_eq!(quads.len(), 1, "the hex's bottom face is covered: {quads:?}");
        let q = quads[0];
        assert!(q[0] == 1 && q[2] == 3 || q[0] == 3 && q[2] == 1, "the diagonal is nodes 1-3: {q:?}");
        let summary = DeckSummary { covered_quads: quads, ..Default::default() };
        let mut text = String::new();
        assert_eq!(interface_equations(&mut text, &summary), 1);
        assert_eq!(text.matches("*EQUATION\n4\n").count(), 3, "{text}");
        // each equation is zero on a linear field and not on the twist x·y
        for line in text.lines().filter(|l| l.split(", ").nth(1) == Some("1")) {
            let f: Vec<&str> = line.split(", ").collect();
            let terms: Vec<(usize, f64)> =
                (0..4).map(|i| (f[3 * i].parse::<usize>().unwrap() - 1, f[3 * i + 2].parse().unwrap())).collect();
            let apply = |u: &dyn Fn([f64; 3]) -> f64| terms.iter().map(|&(n, c)| c * u(m.nodes[n])).sum::<f64>();
            assert_eq!(apply(&|p| 2.0 * p[0] - 3.0 * p[1] + 0.5), 0.0);
            assert_ne!(apply(&|p| p[0] * p[1]), 0.0);
        }
    }

    #[test]
    fn bad_values_are_refused_by_key() {
        let mut p = DeckParams::default();
        p.validate().unwrap();
        p.calcification.poisson_ratio = 0.5;
        assert!(p.validate().unwrap_err().contains("calcification.poisson_ratio"));
        p = DeckParams { pressure_mpa: -1.0, ..DeckParams::default() };
        assert!(p.validate().unwrap_err().contains("pressure_mpa"));
        p = DeckParams { initial_increment: 2.0, ..DeckParams::default() };
        assert!(p.validate().unwrap_err().contains("initial_increment"));
    }

    #[test]
    fn a_mesh_without_open_ends_is_refused_naming_the_ring() {
        let mut m = VolumeMesh::new();
        for (i, p) in [[0., 0., 0.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.]].iter().enumerate() {
            m.push_node(i as u64 + 1, *p);
        }
        let wall = m.part_index("AORTA");
        m.push_cell(CellKind::Tet4, 1, &[0, 1, 2, 3], wall);
        let leaflet = m.part_index("LEAFLET1");
        for (i, p) in [[5., 0., 0.], [6., 0., 0.], [5., 1., 0.], [5., 0., 1.]].iter().enumerate() {
            m.push_node(i as u64 + 5, *p);
        }
        m.push_cell(CellKind::Tet4, 2, &[4, 5, 6, 7], leaflet);
        let p = DeckParams { ring_tolerance_mm: 1e-9, ..DeckParams::default() };
        let e = write_deck(&m, "m.inp", DeckFormat::Calculix, &p, &PartMap::default(), &AssembleParams::default());
        let msg = e.unwrap_err().to_string();
        assert!(msg.contains("ring") && msg.contains("ring_tolerance_mm"), "{msg}");
    }
}
