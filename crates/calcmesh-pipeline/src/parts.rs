//! Which element sets of the heart mesh are the aortic wall, the three leaflets, the LV
//! myocardium, or something else.
//!
//! Template heart meshes name their parts differently (`AORTA`, `Aortic_Wall`, `ROOT`;
//! `LEAFLET1`, `Leaflet_2`, `NCC`; `LV`, `MYO`). A [`PartMap`] holds, per role, a list of
//! case-insensitive name patterns (`*` matches any run of characters, the rest must match
//! the whole name). The defaults cover the usual names; a TOML/JSON config overrides them:
//!
//! ```toml
//! [parts]
//! wall = ["AORTA*", "*WALL*"]
//! leaflets = [["L1"], ["L2"], ["L3"]]
//! lv = []
//! ```
//!
//! Each element set (and each part name, for cells in no matching set) is classified by
//! the first role whose pattern matches, tried in the order leaflets 1–3, LV, wall. A cell
//! claimed by two roles keeps the first in that order (a leaflet beats the wall), and the
//! conflict is counted in [`CellRoles::conflicts`].

use calcmesh_mesh::{Volume, VolumeMesh};
use serde::{Deserialize, Serialize};

/// The anatomical role of a heart cell.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Role {
    /// Aortic wall (root, sinuses, ascending aorta).
    Wall,
    /// Aortic valve leaflet 0, 1 or 2 (`LEAFLET1..3`).
    Leaflet(u8),
    /// Left-ventricular myocardium.
    Lv,
    /// Anything else (not part of the meshing surface).
    Other,
}

impl Role {
    /// True for the wall and the leaflets: the cells whose surface the calcification
    /// may touch (the paper's "aorta + aortic valve leaflets").
    pub fn is_valve_tissue(self) -> bool {
        matches!(self, Role::Wall | Role::Leaflet(_))
    }
}

/// Bounding box `(min, max)` of the nodes of the valve-tissue cells (wall + leaflets,
/// [`Role::is_valve_tissue`]); `roles` has one entry per cell. With no such cell the box
/// is empty (`min = +∞`, `max = −∞`), so every index box of it is empty too.
pub fn valve_box(heart: &VolumeMesh, roles: &[Role]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for c in 0..heart.num_cells() {
        if !roles.get(c).is_some_and(|r| r.is_valve_tissue()) {
            continue;
        }
        for &n in heart.cell(c) {
            if let Some(p) = heart.nodes.get(n as usize) {
                for a in 0..3 {
                    lo[a] = lo[a].min(p[a]);
                    hi[a] = hi[a].max(p[a]);
                }
            }
        }
    }
    (lo, hi)
}

/// A segmentation of which more than this fraction of the voxels in the valve's box (the
/// bounding box of the wall and leaflet elements) is calcification is refused: real
/// calcification fills a few per cent of it, and meshing a mask of most of it (an all-ones
/// mask, a whole-heart label map) would take minutes to make something meaningless.
pub const MAX_CALCIUM_FRACTION: f64 = 0.5;

/// The fraction of `y`'s voxels inside the bounding box of the wall and leaflet cells that
/// are set; `None` when that box holds no voxel of `y`.
pub fn valve_calcium_fraction(y: &Volume<u8>, heart: &VolumeMesh, roles: &[Role]) -> Option<f64> {
    let (lo, hi) = valve_box(heart, roles);
    if !lo[0].is_finite() {
        return None;
    }
    let (a, b) = y.index_box(lo, hi, 0.0);
    let total = (0..3).map(|k| b[k].saturating_sub(a[k])).product::<usize>();
    if total == 0 {
        return None;
    }
    let mut set = 0usize;
    for k in a[2]..b[2] {
        for j in a[1]..b[1] {
            let row = y.index(a[0], j, k);
            set += y.data[row..row + (b[0] - a[0])].iter().filter(|&&v| v != 0).count();
        }
    }
    Some(set as f64 / total as f64)
}

/// Refuses a mask of which more than [`MAX_CALCIUM_FRACTION`] of the valve's box is set,
/// with a message that says why.
pub fn check_calcium_fraction(y: &Volume<u8>, heart: &VolumeMesh, roles: &[Role]) -> Result<(), String> {
    match valve_calcium_fraction(y, heart, roles) {
        Some(f) if f > MAX_CALCIUM_FRACTION => Err(format!(
            "{:.0} % of the region around the valve is calcium (the box of the wall and leaflet elements): \
             is this a segmentation? Calcification fills a few per cent of it; a mask of most of it (all ones, \
             a label map of the whole heart, an inverted mask) cannot be meshed as calcification. Give a binary \
             mask with calcification ≥ 0.5 and everything else 0",
            100.0 * f
        )),
        _ => Ok(()),
    }
}

/// Name patterns per role (see the [module docs](self)).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PartMap {
    /// Patterns of the aortic wall's sets. Default `AORTA*`, `*WALL*`, `*ROOT*`.
    pub wall: Vec<String>,
    /// Patterns of leaflets 1, 2, 3. Defaults `LEAFLET1`, `LEAFLET_1`, `LEAFLET-1`,
    /// `LEAFLET 1`, `*LEAFLET1`, `*LEAFLET_1` and `LCC` (1), `RCC` (2), `NCC` (3).
    pub leaflets: [Vec<String>; 3],
    /// Patterns of the LV myocardium. Default `LV`, `LV_*`, `*MYO*`.
    pub lv: Vec<String>,
}

impl Default for PartMap {
    fn default() -> PartMap {
        let leaflet = |i: usize, cusp: &str| {
            vec![
                format!("LEAFLET{i}"),
                format!("LEAFLET_{i}"),
                format!("LEAFLET-{i}"),
                format!("LEAFLET {i}"),
                format!("*LEAFLET{i}"),
                format!("*LEAFLET_{i}"),
                cusp.to_string(),
            ]
        };
        PartMap {
            wall: vec!["AORTA*".into(), "*WALL*".into(), "*ROOT*".into()],
            leaflets: [leaflet(1, "LCC"), leaflet(2, "RCC"), leaflet(3, "NCC")],
            lv: vec!["LV".into(), "LV_*".into(), "*MYO*".into()],
        }
    }
}

/// Errors of [`PartMap::classify`].
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum PartsError {
    /// No cell was classified as wall or as leaflet.
    #[error(
        "the heart mesh has no {missing} cells: no element set or part name matches {patterns:?} \
         (sets found: {available:?}); rename the sets, or give their names in the [mesh.parts] table of the configuration"
    )]
    MissingRole {
        /// `"aortic wall"` or `"leaflet"`.
        missing: &'static str,
        /// The patterns tried.
        patterns: Vec<String>,
        /// The names the mesh has.
        available: Vec<String>,
    },
}

/// The role of every cell, and how it was found.
#[derive(Clone, Debug, PartialEq)]
pub struct CellRoles {
    /// Role per cell index.
    pub roles: Vec<Role>,
    /// `(set or part name, role)` for every name that matched, in mesh order.
    pub matched: Vec<(String, Role)>,
    /// Cells claimed by two different roles (the first role in priority order wins).
    pub conflicts: usize,
}

impl CellRoles {
    /// Number of cells with each role: `[wall, leaflet1, leaflet2, leaflet3, lv, other]`.
    pub fn histogram(&self) -> [usize; 6] {
        let mut h = [0usize; 6];
        for r in &self.roles {
            h[match r {
                Role::Wall => 0,
                Role::Leaflet(i) => 1 + *i as usize,
                Role::Lv => 4,
                Role::Other => 5,
            }] += 1;
        }
        h
    }
}

/// Case-insensitive glob match: `*` matches any (possibly empty) run of characters.
pub fn glob_match(pattern: &str, name: &str) -> bool {
    let p: Vec<char> = pattern.to_uppercase().chars().collect();
    let s: Vec<char> = name.to_uppercase().chars().collect();
    // classic two-pointer wildcard match with backtracking to the last star
    let (mut i, mut j) = (0usize, 0usize);
    let (mut star, mut mark) = (None::<usize>, 0usize);
    while j < s.len() {
        if i < p.len() && p[i] != '*' && p[i] == s[j] {
            i += 1;
            j += 1;
        } else if i < p.len() && p[i] == '*' {
            star = Some(i);
            mark = j;
            i += 1;
        } else if let Some(st) = star {
            i = st + 1;
            mark += 1;
            j = mark;
        } else {
            return false;
        }
    }
    while i < p.len() && p[i] == '*' {
        i += 1;
    }
    i == p.len()
}

impl PartMap {
    /// The role a set or part called `name` stands for, if any (priority: leaflets 1–3,
    /// LV, wall).
    pub fn role_of_name(&self, name: &str) -> Option<Role> {
        let any = |pats: &[String]| pats.iter().any(|p| glob_match(p, name.trim()));
        for (i, pats) in self.leaflets.iter().enumerate() {
            if any(pats) {
                return Some(Role::Leaflet(i as u8));
            }
        }
        if any(&self.lv) {
            return Some(Role::Lv);
        }
        if any(&self.wall) {
            return Some(Role::Wall);
        }
        None
    }

    /// Classifies every cell of `mesh`: first through the element sets, then, for cells
    /// no matching set claims, through the cell's part name. Fails when no cell is wall or
    /// no cell is a leaflet.
    pub fn classify(&self, mesh: &VolumeMesh) -> Result<CellRoles, PartsError> {
        let nc = mesh.num_cells();
        let prio = |r: Role| match r {
            Role::Leaflet(i) => i as u32,
            Role::Lv => 3,
            Role::Wall => 4,
            Role::Other => 5,
        };
        let mut roles = vec![Role::Other; nc];
        let mut matched = Vec::new();
        let mut conflicts = 0usize;
        for set in &mesh.element_sets {
            let Some(role) = self.role_of_name(&set.name) else { continue };
            matched.push((set.name.clone(), role));
            for &c in &set.members {
                let c = c as usize;
                if c >= nc {
                    continue;
                }
                let old = roles[c];
                if old == Role::Other {
                    roles[c] = role;
                } else if old != role {
                    conflicts += 1;
                    if prio(role) < prio(old) {
                        roles[c] = role;
                    }
                }
            }
        }
        let part_roles: Vec<Option<Role>> = mesh.part_names.iter().map(|n| self.role_of_name(n)).collect();
        for (name, r) in mesh.part_names.iter().zip(&part_roles) {
            if let Some(r) = r {
                if !matched.iter().any(|(n, _)| n == name) {
                    matched.push((name.clone(), *r));
                }
            }
        }
        for c in 0..nc {
            if roles[c] == Role::Other {
                if let Some(Some(r)) = mesh.cell_part.get(c).and_then(|&p| part_roles.get(p as usize)) {
                    roles[c] = *r;
                }
            }
        }
        let available = || {
            let mut v: Vec<String> = mesh.element_sets.iter().map(|s| s.name.clone()).collect();
            for p in &mesh.part_names {
                if !v.contains(p) {
                    v.push(p.clone());
                }
            }
            v
        };
        if !roles.contains(&Role::Wall) {
            return Err(PartsError::MissingRole {
                missing: "aortic wall",
                patterns: self.wall.clone(),
                available: available(),
            });
        }
        if !roles.iter().any(|r| matches!(r, Role::Leaflet(_))) {
            return Err(PartsError::MissingRole {
                missing: "leaflet",
                patterns: self.leaflets.iter().flatten().cloned().collect(),
                available: available(),
            });
        }
        Ok(CellRoles { roles, matched, conflicts })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::{CellKind, NamedSet};

    #[test]
    fn glob_matches_case_insensitively_with_stars() {
        assert!(glob_match("AORTA*", "aorta"));
        assert!(glob_match("AORTA*", "Aorta_Root"));
        assert!(glob_match("*WALL*", "aortic_wall_outer"));
        assert!(!glob_match("LV", "LV_APEX"));
        assert!(glob_match("LV_*", "lv_apex"));
        assert!(!glob_match("LEAFLET1", "LEAFLET12"));
        assert!(glob_match("*", ""));
        assert!(!glob_match("A*B", "AC"));
    }

    #[test]
    fn default_names_map_to_their_roles() {
        let m = PartMap::default();
        assert_eq!(m.role_of_name("AORTA"), Some(Role::Wall));
        assert_eq!(m.role_of_name("Aortic_Wall"), Some(Role::Wall));
        assert_eq!(m.role_of_name("leaflet_2"), Some(Role::Leaflet(1)));
        assert_eq!(m.role_of_name("NCC"), Some(Role::Leaflet(2)));
        assert_eq!(m.role_of_name("Myocardium"), Some(Role::Lv));
        assert_eq!(m.role_of_name("LV"), Some(Role::Lv));
        assert_eq!(m.role_of_name("ALL"), None);
        // leaflets have priority over the wall pattern
        assert_eq!(m.role_of_name("AORTA_LEAFLET1"), Some(Role::Leaflet(0)));
    }

    fn two_cell_mesh() -> VolumeMesh {
        let mut m = VolumeMesh::new();
        for (i, p) in [[0., 0., 0.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.], [1., 1., 1.]].iter().enumerate() {
            m.push_node(i as u64 + 1, *p);
        }
        let p = m.part_index("PART-1");
        m.push_cell(CellKind::Tet4, 1, &[0, 1, 2, 3], p);
        m.push_cell(CellKind::Tet4, 2, &[1, 2, 3, 4], p);
        m
    }

    #[test]
    fn classify_uses_sets_then_part_names_and_counts_conflicts() {
        let mut m = two_cell_mesh();
        m.element_sets.push(NamedSet { name: "Wall".into(), members: vec![0, 1] });
        m.element_sets.push(NamedSet { name: "LCC".into(), members: vec![1] });
        let r = PartMap::default().classify(&m).unwrap();
        assert_eq!(r.roles, vec![Role::Wall, Role::Leaflet(0)]);
        assert_eq!(r.conflicts, 1);
        assert_eq!(r.histogram(), [1, 1, 0, 0, 0, 0]);
    }

    #[test]
    fn classify_names_the_missing_role_and_the_sets_it_saw() {
        let mut m = two_cell_mesh();
        m.element_sets.push(NamedSet { name: "AORTA".into(), members: vec![0, 1] });
        let e = PartMap::default().classify(&m).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("leaflet") && msg.contains("AORTA") && msg.contains("PART-1"), "{msg}");
    }

    #[test]
    fn overrides_come_from_toml_with_defaults_for_the_rest() {
        let m: PartMap = toml::from_str("wall = [\"W\"]\nleaflets = [[\"A\"], [\"B\"], [\"C\"]]\n").unwrap();
        assert_eq!(m.role_of_name("w"), Some(Role::Wall));
        assert_eq!(m.role_of_name("AORTA"), None);
        assert_eq!(m.role_of_name("b"), Some(Role::Leaflet(1)));
        assert_eq!(m.role_of_name("LV"), Some(Role::Lv));
    }
}
