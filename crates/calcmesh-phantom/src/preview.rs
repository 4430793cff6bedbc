//! Preview pictures of a phantom (`--preview`): CTA slices through the root with the
//! calcification truth outlined, the same with the heart mesh's cross-section, a
//! short-axis and a long-axis reformat of the valve, and 3-D renders of the heart mesh
//! coloured by part.

use crate::{Phantom, PhantomError};
use calcmesh_mesh::mesh::split_quad;
use calcmesh_mesh::{TriSurface, VolumeMesh};
use calcmesh_viz::{
    colors, draw_section, outline_mask, render, render_oblique, render_slice, Camera, Canvas, ObliqueView, Plane, Rgb,
    Scene, Window,
};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Preview file names.
pub const SLICES: &str = "preview_slices.png";
/// Slices with the mesh cross-section.
pub const SLICES_MESH: &str = "preview_slices_mesh.png";
/// Valve reformats.
pub const VALVE: &str = "preview_valve.png";
/// 3-D renders.
pub const HEART: &str = "preview_heart.png";

/// Boundary faces of the selected cells (quads kept as quads), with each face's part,
/// sorted by (cell, local face).
pub fn boundary_faces(mesh: &VolumeMesh, select: impl Fn(usize) -> bool) -> Vec<(Vec<u32>, u32)> {
    let mut count: HashMap<Vec<u32>, (usize, usize, Vec<u32>)> = HashMap::new();
    let mut order = 0usize;
    for c in 0..mesh.num_cells() {
        if !mesh.kinds[c].is_volume() || !select(c) {
            continue;
        }
        let nodes = mesh.cell(c);
        for f in mesh.kinds[c].faces() {
            let face: Vec<u32> = f.iter().map(|&i| nodes[i]).collect();
            let mut key = face.clone();
            key.sort_unstable();
            let e = count.entry(key).or_insert((0, order, face));
            e.0 += 1;
            e.2.push(mesh.cell_part[c]);
            order += 1;
        }
    }
    let mut out: Vec<(usize, Vec<u32>, u32)> = count
        .into_values()
        .filter(|(n, _, _)| *n == 1)
        .map(|(_, o, mut f)| {
            let part = f.pop().unwrap();
            (o, f, part)
        })
        .collect();
    out.sort_by_key(|x| x.0);
    out.into_iter().map(|(_, f, p)| (f, p)).collect()
}

/// The faces as a triangle surface (quads split by [`split_quad`]) with a colour per
/// triangle from the part.
fn faces_surface(mesh: &VolumeMesh, faces: &[(Vec<u32>, u32)]) -> (TriSurface, Vec<Rgb>) {
    let mut tris = Vec::new();
    let mut cols = Vec::new();
    for (f, part) in faces {
        let c = colors::PARTS[*part as usize % colors::PARTS.len()];
        let ts: Vec<[u32; 3]> =
            if f.len() == 4 { split_quad([f[0], f[1], f[2], f[3]]).to_vec() } else { vec![[f[0], f[1], f[2]]] };
        for t in ts {
            tris.push(t);
            cols.push(c);
        }
    }
    (TriSurface::new(mesh.nodes.clone(), tris), cols)
}

fn panel_title(c: &mut Canvas, text: &str) {
    c.text(6, c.height as i64 - 14, text, 1, [235, 235, 235]);
}

fn grid(panels: &[Canvas], cols: usize, title: &str) -> Canvas {
    let w = panels.iter().map(|p| p.width).max().unwrap_or(1);
    let h = panels.iter().map(|p| p.height).max().unwrap_or(1);
    let rows = panels.len().div_ceil(cols);
    let top = 22;
    let mut out = Canvas::new(cols * w + (cols + 1) * 4, top + rows * h + (rows + 1) * 4, colors::DARK);
    out.text(6, 6, title, 2, colors::WHITE);
    for (n, p) in panels.iter().enumerate() {
        let (r, c) = (n / cols, n % cols);
        out.blit(p, (4 + c * (w + 4)) as i64, (top + 4 + r * (h + 4)) as i64);
    }
    out
}

/// Writes the preview pictures; returns their paths.
pub fn write_previews(ph: &Phantom, dir: &Path) -> Result<Vec<PathBuf>, PhantomError> {
    let all_faces = boundary_faces(&ph.heart, |_| true);
    let section = faces_surface(&ph.heart, &all_faces);
    let mut out = write_slices(ph, dir, &section)?;
    out.push(write_valve_reformats(ph, dir, &section)?);
    out.push(write_heart_renders(ph, dir)?);
    Ok(out)
}

/// Where the slices cross: the centre of the calcification if any, else on the root axis
/// below the sinotubular junction.
fn focus_point(ph: &Phantom) -> [f64; 3] {
    if ph.truth_surface.num_vertices() > 0 {
        let n = ph.truth_surface.num_vertices() as f64;
        let mut c = [0.0; 3];
        for v in &ph.truth_surface.vertices {
            for a in 0..3 {
                c[a] += v[a] / n;
            }
        }
        c
    } else {
        ph.info.root_frame.to_world([0.0, 0.0, 0.35 * ph.info.root.z_stj])
    }
}

/// The axial, coronal and sagittal slices through the focus, with the truth outlined
/// ([`SLICES`]) and with the mesh section too ([`SLICES_MESH`]).
fn write_slices(ph: &Phantom, dir: &Path, section: &(TriSurface, Vec<Rgb>)) -> Result<Vec<PathBuf>, PhantomError> {
    let (heart_surface, heart_cols) = section;
    let img = &ph.image;
    let inv = img.affine().inverse().expect("image affine is invertible");
    let fv = inv.apply(focus_point(ph)).map(|x| x.round().max(0.0) as usize);
    let scale = (384 / img.dims[0].max(1)).clamp(1, 6);
    let title = format!(
        "PHANTOM SEED {}  PRESET {}  {}^3 AT {:.2} MM  W 800 L 200",
        ph.info.params.seed,
        ph.info.params.preset.name().to_uppercase(),
        img.dims[0],
        img.spacing()[0]
    );
    let mut clean = Vec::new();
    let mut overlay = Vec::new();
    for (plane, axis) in [(Plane::Axial, 2), (Plane::Coronal, 1), (Plane::Sagittal, 0)] {
        let idx = fv[axis].min(img.dims[axis] - 1);
        let (mut c, view) = render_slice(img, plane, idx, Window::CARDIAC, scale);
        let mut m = c.clone();
        outline_mask(&mut c, &view, &ph.truth_fine, colors::RED);
        draw_section(&mut m, &view, heart_surface, heart_cols, 1.0);
        outline_mask(&mut m, &view, &ph.truth_fine, colors::RED);
        let t = format!("{} {}", plane.name(), idx);
        panel_title(&mut c, &t);
        panel_title(&mut m, &t);
        clean.push(c);
        overlay.push(m);
    }
    let mut out = Vec::new();
    let p = dir.join(SLICES);
    grid(&clean, 3, &title).save_png(&p)?;
    out.push(p);
    let p = dir.join(SLICES_MESH);
    grid(&overlay, 3, &format!("{title}  MESH SECTION + TRUTH")).save_png(&p)?;
    out.push(p);
    Ok(out)
}

/// The valve reformats ([`VALVE`]): short axis through the leaflets and through the
/// sinuses, long axis through the root.
fn write_valve_reformats(ph: &Phantom, dir: &Path, section: &(TriSurface, Vec<Rgb>)) -> Result<PathBuf, PhantomError> {
    let (heart_surface, heart_cols) = section;
    let frame = &ph.info.root_frame;
    let shape = &ph.info.root;
    let img = &ph.image;
    let ex = frame.axes[0];
    let ey = frame.axes[1];
    let ez = frame.axes[2];
    let px = 320;
    let mut valve = Vec::new();
    for (name, centre, right, down, fov) in [
        ("SHORT AXIS", frame.to_world([0.0, 0.0, 0.3 * shape.z_stj]), ex, ey.map(|x| -x), 2.6 * shape.r_ann + 16.0),
        (
            "SHORT AXIS SINUS",
            frame.to_world([0.0, 0.0, 0.55 * shape.z_stj]),
            ex,
            ey.map(|x| -x),
            2.6 * shape.r_ann + 16.0,
        ),
        ("LONG AXIS", frame.to_world([0.0, 0.0, 0.35 * shape.z_stj]), ex, ez.map(|x| -x), 70.0),
    ] {
        let view = ObliqueView { centre, right, down, mm_per_pixel: fov / px as f64, width: px, height: px };
        let mut c = render_oblique(img, &view, Window::CARDIAC);
        draw_section(&mut c, &view, heart_surface, heart_cols, 1.0);
        outline_mask(&mut c, &view, &ph.truth_fine, colors::RED);
        panel_title(&mut c, name);
        valve.push(c);
    }
    let p = dir.join(VALVE);
    grid(&valve, 3, &format!("VALVE REFORMATS  SEED {}  MESH SECTION + TRUTH", ph.info.params.seed)).save_png(&p)?;
    Ok(p)
}

/// The 3-D renders of the heart mesh by part with the truth surface ([`HEART`]): from the
/// aorta with the wall cut above the commissures, and a cut-away side view; a legend below.
fn write_heart_renders(ph: &Phantom, dir: &Path) -> Result<PathBuf, PhantomError> {
    let frame = &ph.info.root_frame;
    let shape = &ph.info.root;
    let ey = frame.axes[1];
    let ez = frame.axes[2];
    let local = |n: u32| frame.to_local(ph.heart.nodes[n as usize]);
    let cut_z = shape.commissure_z.iter().cloned().fold(f64::NEG_INFINITY, f64::max) + 2.0;
    let mut renders = Vec::new();
    type Select<'a> = Box<dyn Fn(usize) -> bool + 'a>;
    let views: [(&str, [f64; 3], [f64; 3], Select); 2] = [
        (
            "FROM THE AORTA",
            ez.map(|x| -x),
            ey,
            Box::new(|c: usize| ph.heart.cell_part[c] != 0 || ph.heart.cell(c).iter().all(|&n| local(n)[2] < cut_z)),
        ),
        (
            "CUT-AWAY SIDE VIEW",
            ey,
            ez,
            Box::new(|c: usize| {
                ph.heart.cell_part[c] != 0 && ph.heart.cell_part[c] != 4
                    || ph.heart.cell(c).iter().all(|&n| local(n)[1] > -0.5)
            }),
        ),
    ];
    for (name, forward, up, select) in views {
        let faces = boundary_faces(&ph.heart, &select);
        let scene = heart_scene(ph, &faces);
        let pts: Vec<[f64; 3]> =
            faces.iter().flat_map(|(f, _)| f.iter().map(|&n| ph.heart.nodes[n as usize])).collect();
        let cam = Camera::framing(&pts, forward, up);
        let mut c = render(&scene, &cam, 440, 440, [236, 236, 240], 2);
        c.text(8, 8, name, 1, [30, 30, 30]);
        renders.push(c);
    }
    let legend = part_legend();
    let sheet = grid(&renders, 2, &format!("HEART MESH  {} HEX  SEED {}", ph.heart.num_cells(), ph.info.params.seed));
    let mut full = Canvas::new(sheet.width, sheet.height + legend.height, colors::DARK);
    full.blit(&sheet, 0, 0);
    full.blit(&legend, 0, sheet.height as i64);
    let p = dir.join(HEART);
    full.save_png(&p)?;
    Ok(p)
}

/// The boundary faces coloured by part with their edges, and the truth surface.
fn heart_scene(ph: &Phantom, faces: &[(Vec<u32>, u32)]) -> Scene {
    let mut scene = Scene { edge_color: [20, 20, 20], ..Default::default() };
    for (f, part) in faces {
        let col = colors::PARTS[*part as usize % colors::PARTS.len()];
        let pts: Vec<[f64; 3]> = f.iter().map(|&n| ph.heart.nodes[n as usize]).collect();
        let ts: Vec<[u32; 3]> =
            if f.len() == 4 { split_quad([f[0], f[1], f[2], f[3]]).to_vec() } else { vec![[f[0], f[1], f[2]]] };
        for t in ts {
            scene.triangles.push(t.map(|n| ph.heart.nodes[n as usize]));
            scene.colors.push(col);
        }
        for e in 0..pts.len() {
            scene.edges.push([pts[e], pts[(e + 1) % pts.len()]]);
        }
    }
    for t in 0..ph.truth_surface.num_triangles() {
        scene.triangles.push(ph.truth_surface.corners(t));
        scene.colors.push(colors::CALCIUM);
    }
    scene
}

/// The part colours and the calcification's, named, on one strip as wide as two renders.
fn part_legend() -> Canvas {
    let mut legend = Canvas::new(2 * 444 + 4, 22, colors::DARK);
    let mut x = 6;
    for (i, name) in crate::heart::PART_NAMES.iter().enumerate() {
        legend.fill_rect(x, 6, 10, 10, colors::PARTS[i]);
        legend.text(x + 14, 7, name, 1, colors::WHITE);
        x += 24 + Canvas::text_width(name, 1) as i64;
    }
    legend.fill_rect(x, 6, 10, 10, colors::CALCIUM);
    legend.text(x + 14, 7, "CALCIFICATION", 1, colors::WHITE);
    legend
}
