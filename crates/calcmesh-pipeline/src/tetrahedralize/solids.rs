//! The solids of the DMTet components (an outer component with its cavities), their PLC,
//! and the improvement of each solid's TetGen mesh, a solid with cavities improved as one
//! surface and split back into its members.

use super::output::ComponentInfo;
use crate::dmtet::CalcSurface;
use crate::improve::{self, ImproveParams, ImproveReport, TissueGuard};
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::TriSurface;

/// The solids of `comps`: each outer component (its own [`CalcSurface::solid`]) first,
/// then its cavities, in component order.
pub(crate) fn solids(comps: &[CalcSurface]) -> Vec<Vec<usize>> {
    (0..comps.len())
        .filter(|&i| comps[i].solid as usize == i)
        .map(|i| {
            let mut m = vec![i];
            m.extend((0..comps.len()).filter(|&j| j != i && comps[j].solid as usize == i));
            m
        })
        .collect()
}

/// The PLC surface of one solid: the component itself, or (with cavities)
/// [`solid_calc_surface`]'s.
pub(crate) fn solid_plc(comps: &[CalcSurface], members: &[usize]) -> TriSurface {
    if members.len() == 1 {
        comps[members[0]].surface.clone()
    } else {
        solid_calc_surface(comps, members).surface
    }
}

/// The members of a solid with cavities back from its peeled or nudged surface `c`
/// ([`solid_calc_surface`], then [`crate::improve::peel::rebuild`]): each triangle goes to the
/// member it came from (`kept[i]`: the `i`-th input triangle is still there, in order;
/// `members[k]` had `counts[k]` of them), a face peeling added to the member of the faces
/// it is joined to through edges. Each member keeps its own copy of its vertices, in the
/// order of `c`. `None` when an added face joins no member, or two.
pub(super) fn split_solid(
    c: &CalcSurface,
    members: &[usize],
    counts: &[usize],
    kept: &[bool],
    comps: &[CalcSurface],
) -> Option<Vec<(usize, CalcSurface)>> {
    const NONE: usize = usize::MAX;
    let mut of: Vec<usize> = Vec::with_capacity(c.surface.num_triangles());
    for (k, &n) in counts.iter().enumerate() {
        let start: usize = counts[..k].iter().sum();
        of.extend((start..start + n).filter(|&i| kept.get(i).copied().unwrap_or(true)).map(|_| k));
    }
    of.resize(c.surface.num_triangles(), NONE);
    // added faces: flood over edges from the members' faces, in triangle order
    let mut by_edge: std::collections::HashMap<(u32, u32), Vec<usize>> = std::collections::HashMap::new();
    for (f, t) in c.surface.triangles.iter().enumerate() {
        for j in 0..3 {
            let (a, b) = (t[j], t[(j + 1) % 3]);
            by_edge.entry((a.min(b), a.max(b))).or_default().push(f);
        }
    }
    loop {
        let mut changed = false;
        for f in 0..of.len() {
            let t = c.surface.triangles[f];
            let mut seen = NONE;
            for j in 0..3 {
                let (a, b) = (t[j], t[(j + 1) % 3]);
                for &g in &by_edge[&(a.min(b), a.max(b))] {
                    if g != f && of[g] != NONE {
                        if seen != NONE && seen != of[g] {
                            return None;
                        }
                        seen = of[g];
                    }
                }
            }
            if of[f] == NONE && seen != NONE {
                of[f] = seen;
                changed = true;
            } else if of[f] != NONE && seen != NONE && seen != of[f] {
                return None;
            }
        }
        if !changed {
            break;
        }
    }
    if of.contains(&NONE) {
        return None;
    }
    let vn = c.surface.vertex_node.as_deref().unwrap_or(&[]);
    Some(
        members
            .iter()
            .enumerate()
            .map(|(k, &m)| {
                let tris: Vec<usize> = (0..of.len()).filter(|&f| of[f] == k).collect();
                let mut local = vec![u32::MAX; c.surface.num_vertices()];
                let mut verts: Vec<u32> = tris.iter().flat_map(|&f| c.surface.triangles[f]).collect();
                verts.sort_unstable();
                verts.dedup();
                for (i, &v) in verts.iter().enumerate() {
                    local[v as usize] = i as u32;
                }
                let surface = TriSurface {
                    vertices: verts.iter().map(|&v| c.surface.vertices[v as usize]).collect(),
                    triangles: tris.iter().map(|&f| c.surface.triangles[f].map(|v| local[v as usize])).collect(),
                    vertex_node: Some(verts.iter().map(|&v| vn.get(v as usize).copied().unwrap_or(NO_NODE)).collect()),
                    face_source: None,
                };
                let bg_node = verts.iter().map(|&v| c.bg_node.get(v as usize).copied().unwrap_or(NO_NODE)).collect();
                let contact = tris.iter().map(|&f| c.contact[f]).collect();
                (m, CalcSurface { surface, bg_node, contact, solid: comps[m].solid })
            })
            .collect(),
    )
}

/// One solid's PLC as one [`CalcSurface`]: an outer component and its cavities, vertices
/// shared through their background node, with the members' contact flags in member order
/// (the PLC TetGen meshes, and what peeling and nudging work on for a solid with
/// cavities; [`split_solid`] gives the members back).
fn solid_calc_surface(comps: &[CalcSurface], members: &[usize]) -> CalcSurface {
    let mut s = TriSurface { vertex_node: Some(Vec::new()), ..Default::default() };
    let mut bg_node = Vec::new();
    let mut by_bg: std::collections::HashMap<u32, u32> = std::collections::HashMap::new();
    for &m in members {
        let c = &comps[m];
        let vn = c.surface.vertex_node.clone().unwrap_or_else(|| vec![NO_NODE; c.surface.num_vertices()]);
        let map: Vec<u32> = (0..c.surface.num_vertices())
            .map(|v| {
                let bg = c.bg_node.get(v).copied().unwrap_or(NO_NODE);
                let mut push = |s: &mut TriSurface| {
                    s.vertices.push(c.surface.vertices[v]);
                    s.vertex_node.as_mut().unwrap().push(vn[v]);
                    bg_node.push(bg);
                    (s.vertices.len() - 1) as u32
                };
                if bg == NO_NODE {
                    push(&mut s)
                } else if let Some(&i) = by_bg.get(&bg) {
                    i
                } else {
                    let i = push(&mut s);
                    by_bg.insert(bg, i);
                    i
                }
            })
            .collect();
        s.triangles.extend(c.surface.triangles.iter().map(|t| t.map(|v| map[v as usize])));
    }
    let contact = members.iter().flat_map(|&m| comps[m].contact.iter().copied()).collect();
    CalcSurface { surface: s, bg_node, contact, solid: comps[members[0]].solid }
}

/// The improvement schedule ([`crate::improve`]) on one solid's TetGen mesh `out`,
/// recorded in `info`: the solid's surface when the schedule changed it, and the new
/// surfaces of its members. A solid with cavities is improved as one surface and split
/// back into its members ([`split_solid`]); when it cannot be, it is kept as it was before
/// peeling.
pub(super) fn improve_solid(
    out: &mut calcmesh_tetgen::TetOutput,
    info: &mut ComponentInfo,
    comps: &[CalcSurface],
    members: &[usize],
    guard: &TissueGuard<'_>,
    params: &ImproveParams,
) -> (Option<CalcSurface>, Vec<(usize, CalcSurface)>) {
    // the passes work on the solid's whole surface: the component itself, or (with
    // cavities) all its members in one
    let whole = if members.len() == 1 {
        std::borrow::Cow::Borrowed(&comps[members[0]])
    } else {
        std::borrow::Cow::Owned(solid_calc_surface(comps, members))
    };
    let mut imp = improve::improve_solid(&mut out.points, &mut out.tets, &whole, guard, params, members.len() > 1);
    info.set_improve(&imp.report);
    if let Some(c) = &imp.surface {
        info.surface_triangles = c.surface.num_triangles();
    }
    let finals = match &imp.surface {
        None => Vec::new(),
        Some(c) if members.len() == 1 => vec![(members[0], c.clone())],
        Some(c) => {
            let counts: Vec<usize> = members.iter().map(|&m| comps[m].surface.num_triangles()).collect();
            match split_solid(c, members, &counts, &imp.kept, comps) {
                Some(f) => f,
                None => {
                    // an added face joins two members: the solid as it was before peeling
                    info.set_improve(&ImproveReport { interior: imp.report.interior, ..Default::default() });
                    info.unsplit = true;
                    info.surface_triangles = whole.surface.num_triangles();
                    if let Some((p, t)) = imp.before_peel.take() {
                        (out.points, out.tets) = (p, t);
                    }
                    return (None, Vec::new());
                }
            }
        }
    };
    (imp.surface, finals)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tetrahedron's closed surface at `o` scaled by `r` (inward for `r < 0`), its first
    /// face a contact face, background nodes from `bg_base + 1`.
    fn tet_surface(o: [f64; 3], r: f64, solid: u32, bg_base: u32) -> CalcSurface {
        let vertices =
            vec![o, [o[0] + r.abs(), o[1], o[2]], [o[0], o[1] + r.abs(), o[2]], [o[0], o[1], o[2] + r.abs()]];
        let mut triangles = vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]];
        if r < 0.0 {
            triangles.iter_mut().for_each(|t| t.swap(1, 2));
        }
        let surface = TriSurface {
            vertices,
            triangles,
            vertex_node: Some(vec![7, NO_NODE, NO_NODE, NO_NODE]),
            face_source: None,
        };
        CalcSurface {
            surface,
            bg_node: [1, 2, 3, 4].iter().map(|b| b + bg_base).collect(),
            contact: vec![true, false, false, false],
            solid,
        }
    }

    #[test]
    fn a_solid_with_a_cavity_splits_back_into_its_members() {
        let comps = vec![tet_surface([0.0; 3], 10.0, 0, 0), tet_surface([1.0; 3], -1.0, 0, 10)];
        let whole = solid_calc_surface(&comps, &[0, 1]);
        assert_eq!((whole.surface.num_vertices(), whole.surface.num_triangles()), (8, 8));
        assert_eq!(whole.contact, [true, false, false, false, true, false, false, false]);
        let split = split_solid(&whole, &[0, 1], &[4, 4], &[], &comps).expect("two separate members");
        assert_eq!(split, vec![(0, comps[0].clone()), (1, comps[1].clone())]);
        // peeling took the outer's contact face and added one joined to the outer only
        let mut peeled = whole.clone();
        peeled.surface.triangles.remove(0);
        peeled.contact.remove(0);
        let added = whole.surface.triangles[0];
        peeled.surface.triangles.push(added);
        peeled.contact.push(false);
        let kept = [false, true, true, true, true, true, true, true];
        let split = split_solid(&peeled, &[0, 1], &[4, 4], &kept, &comps).expect("the added face joins the outer");
        assert_eq!(split[0].1.surface.num_triangles(), 4);
        assert_eq!(split[0].1.contact, [false, false, false, false]);
        assert_eq!(split[1], (1, comps[1].clone()));
        // added faces joining the outer (edge 0–1) and the cavity (edge 4–5): no split
        let mut bridged = whole.clone();
        bridged.surface.triangles.extend([[0, 1, 4], [1, 4, 5]]);
        bridged.contact.extend([false, false]);
        assert!(split_solid(&bridged, &[0, 1], &[4, 4], &[], &comps).is_none());
    }
}
