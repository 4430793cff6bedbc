//! The pictures of a calcified-mesh report, composed from the primitives of this crate:
//!
//! * [`slice_figure`]: CT slices through the aortic root (axial, coronal, sagittal, and a
//!   short- and long-axis reformat of the valve) with mask outlines (y0, y_ca2) and mesh
//!   cross-sections (heart, calcification) drawn over them, in the style of the C-MAC
//!   paper's Fig. 2: grey CT, coloured contours, orientation letters and a scale bar per
//!   panel, and a legend;
//! * [`valve_figure`]: 3-D renders of the valve (heart grey, calcification coloured) and
//!   of the calcification's footprint (its contact nodes on the heart);
//! * [`quality_figure`]: histograms of the scaled Jacobian and the dihedral angles of
//!   tetrahedra.
//!
//! The views are placed with a [`RootFrame`] estimated from the heart mesh alone
//! ([`root_frame`]), so they work on any case, not only on phantoms.

use crate::chart::{histogram, legend, Histogram, Marker, Series};
use crate::render::{Camera, Frame, Scene};
use crate::slice::{
    direction_letters, draw_edge_letters, draw_scale_bar, draw_section, fill_mask, outline_mask, render_oblique,
    ObliqueView,
};
use crate::{colors, Canvas, Plane, Rgb, Window};
use calcmesh_mesh::quality::{tet_dihedral_range, tet_scaled_jacobian};
use calcmesh_mesh::topology::boundary_surface;
use calcmesh_mesh::vec3::{cross, dot, sub};
use calcmesh_mesh::{TriSurface, Volume, VolumeMesh};

/// The anatomical class of a heart cell, for colours and cut-aways.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tissue {
    /// Aortic wall.
    Wall,
    /// A leaflet (0, 1, 2).
    Leaflet(u8),
    /// Left ventricle.
    Lv,
    /// Anything else (not drawn in 3-D).
    Other,
}

/// Report colours, chosen to stay distinct on grey CT and for the common colour-vision
/// deficiencies (no red/green pair carries meaning alone).
pub mod palette {
    use crate::Rgb;
    /// Section of the aortic wall.
    pub const WALL: Rgb = [90, 210, 110];
    /// Section of the leaflets.
    pub const LEAFLET: Rgb = [90, 170, 255];
    /// Section of the left ventricle.
    pub const LV: Rgb = [190, 150, 230];
    /// Outline of y0 (segmentation at image resolution).
    pub const Y0: Rgb = [255, 225, 40];
    /// Outline of y_ca2 (post-processed, 3× grid).
    pub const YCA2: Rgb = [255, 80, 220];
    /// Section of the calcification mesh; calcification in 3-D.
    pub const CALC: Rgb = [255, 120, 20];
    /// Heart in 3-D: wall.
    pub const HEART_WALL_3D: Rgb = [172, 172, 178];
    /// Heart in 3-D: leaflets.
    pub const HEART_LEAFLET_3D: Rgb = [214, 214, 220];
    /// Heart in 3-D: left ventricle.
    pub const HEART_LV_3D: Rgb = [150, 140, 160];
    /// Contact nodes in 3-D.
    pub const CONTACT: Rgb = [200, 20, 60];
    /// Orientation letters.
    pub const LETTERS: Rgb = [240, 240, 150];
}

/// Where the valve is: a centre, the root's long axis (unit, pointing from the valve
/// towards the ascending aorta), an in-plane "anterior" direction (unit, perpendicular to
/// the axis) and the valve's radius.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RootFrame {
    /// Centroid of the leaflet nodes (of the wall nodes when there are no leaflets), mm.
    pub centre: [f64; 3],
    /// Long axis, unit, towards the aorta.
    pub axis: [f64; 3],
    /// World anterior (+y, RAS) made perpendicular to the axis, unit.
    pub anterior: [f64; 3],
    /// Largest distance of a leaflet node from the centre, mm.
    pub radius: f64,
    /// Height of the highest leaflet node above the centre along the axis, mm.
    pub leaflet_top: f64,
}

fn unit(a: [f64; 3]) -> Option<[f64; 3]> {
    let l = dot(a, a).sqrt();
    (l > 1e-12 && l.is_finite()).then(|| a.map(|x| x / l))
}
fn neg(a: [f64; 3]) -> [f64; 3] {
    a.map(|x| -x)
}

pub use calcmesh_mesh::vec3::symmetric_eigen3;

/// Estimates the [`RootFrame`] from the heart mesh: the leaflets of a closed (or partly
/// open) valve spread over the valve plane, so their nodes' direction of least variance
/// is the root's long axis; it is pointed towards the centroid of the wall (which extends
/// into the ascending aorta), or superior when the wall gives no direction. `None` when
/// the mesh has neither leaflet nor wall cells.
pub fn root_frame(heart: &VolumeMesh, tissue: &[Tissue]) -> Option<RootFrame> {
    let collect = |want: &dyn Fn(Tissue) -> bool| {
        let mut used = vec![false; heart.num_nodes()];
        for c in 0..heart.num_cells().min(tissue.len()) {
            if want(tissue[c]) {
                for &n in heart.cell(c) {
                    if let Some(u) = used.get_mut(n as usize) {
                        *u = true;
                    }
                }
            }
        }
        used.iter().enumerate().filter(|(_, &u)| u).map(|(n, _)| heart.nodes[n]).collect::<Vec<[f64; 3]>>()
    };
    let leaflets = collect(&|t| matches!(t, Tissue::Leaflet(_)));
    let wall = collect(&|t| t == Tissue::Wall);
    let pts = if leaflets.len() >= 4 { &leaflets } else { &wall };
    if pts.len() < 4 {
        return None;
    }
    let centroid = |p: &[[f64; 3]]| {
        let n = p.len() as f64;
        p.iter().fold([0.0; 3], |acc, q| [acc[0] + q[0] / n, acc[1] + q[1] / n, acc[2] + q[2] / n])
    };
    let (centre, vecs) = calcmesh_mesh::vec3::principal_axes(pts);
    // leaflets: least variance; wall only (a tube): most variance
    let mut axis = if leaflets.len() >= 4 { vecs[0] } else { vecs[2] };
    let towards_wall = if wall.is_empty() { 0.0 } else { dot(sub(centroid(&wall), centre), axis) };
    if towards_wall < -1e-6 || (towards_wall.abs() <= 1e-6 && axis[2] < 0.0) {
        axis = neg(axis);
    }
    let anterior = unit(sub([0.0, 1.0, 0.0], axis.map(|x| x * axis[1])))
        .or_else(|| unit(sub([0.0, 0.0, 1.0], axis.map(|x| x * axis[2]))))
        .unwrap_or([1.0, 0.0, 0.0]);
    let radius = pts.iter().map(|p| dot(sub(*p, centre), sub(*p, centre)).sqrt()).fold(0.0, f64::max);
    let leaflet_top = pts.iter().map(|p| dot(sub(*p, centre), axis)).fold(f64::NEG_INFINITY, f64::max);
    Some(RootFrame { centre, axis, anterior, radius, leaflet_top })
}

/// The surface point of `surface` nearest to its vertex centroid (a point on the
/// calcification through which every slice cuts it), `None` for an empty surface.
pub fn focus_point(surface: &TriSurface) -> Option<[f64; 3]> {
    if surface.vertices.is_empty() {
        return None;
    }
    let n = surface.vertices.len() as f64;
    let c = surface.vertices.iter().fold([0.0; 3], |a, v| [a[0] + v[0] / n, a[1] + v[1] / n, a[2] + v[2] / n]);
    surface.vertices.iter().copied().min_by(|a, b| dot(sub(*a, c), sub(*a, c)).total_cmp(&dot(sub(*b, c), sub(*b, c))))
}

/// The foreground voxel of `mask` nearest to the foreground's centroid (world, mm), `None`
/// for an empty mask.
pub fn mask_focus(mask: &Volume<u8>) -> Option<[f64; 3]> {
    let fg: Vec<usize> = (0..mask.data.len()).filter(|&n| mask.data[n] != 0).collect();
    if fg.is_empty() {
        return None;
    }
    let k = fg.len() as f64;
    let c = fg.iter().fold([0.0; 3], |a, &n| {
        let v = mask.ijk(n);
        [a[0] + v[0] as f64 / k, a[1] + v[1] as f64 / k, a[2] + v[2] as f64 / k]
    });
    let d = |n: usize| {
        let v = mask.ijk(n);
        (0..3).map(|a| (v[a] as f64 - c[a]).powi(2)).sum::<f64>()
    };
    let best = fg.iter().copied().min_by(|&a, &b| d(a).total_cmp(&d(b)))?;
    let v = mask.ijk(best);
    Some(mask.voxel_to_world([v[0] as f64, v[1] as f64, v[2] as f64]))
}

/// A mask drawn on the slices: outlined, or tinted (a translucent fill, so that a mesh
/// section drawn over it stays visible where the two coincide).
#[derive(Clone, Copy, Debug)]
pub struct MaskLayer<'a> {
    /// The mask (non-zero = inside), any grid.
    pub mask: &'a Volume<u8>,
    /// Outline or tint colour.
    pub color: Rgb,
    /// Tint the inside (opacity 0.4) instead of outlining it.
    pub fill: bool,
    /// Legend label.
    pub label: &'a str,
}

/// A surface whose cross-section is drawn on the slices.
#[derive(Clone, Debug)]
pub struct SectionLayer<'a> {
    /// The surface.
    pub surface: &'a TriSurface,
    /// One colour per triangle, or one colour for all.
    pub colors: Vec<Rgb>,
    /// Line width, pixels.
    pub width: f64,
    /// Legend entries `(colour, label)`.
    pub legend: Vec<(Rgb, String)>,
}

/// Inputs of [`slice_figure`].
#[derive(Clone, Debug)]
pub struct SliceFigure<'a> {
    /// The grey background (the CT in HU, or a segmentation when there is no CT).
    pub background: &'a Volume<f32>,
    /// Display window of the background.
    pub window: Window,
    /// What the background is, for the caption (`"CTA W 800 L 200"`).
    pub background_label: String,
    /// Sections, drawn first (in order).
    pub sections_below: Vec<SectionLayer<'a>>,
    /// Masks, outlined after the lower sections.
    pub masks: Vec<MaskLayer<'a>>,
    /// Sections drawn last (on top).
    pub sections_above: Vec<SectionLayer<'a>>,
    /// The valve frame.
    pub frame: RootFrame,
    /// The point every plane passes through.
    pub focus: [f64; 3],
    /// Field of view of each panel, mm.
    pub fov_mm: f64,
    /// Panel size, pixels.
    pub panel_px: usize,
    /// Title over the figure.
    pub title: String,
}

/// The five planes of [`slice_figure`] with their titles: axial, coronal, sagittal, the
/// valve's short axis (perpendicular to the root axis, seen from below as an axial image
/// is, anterior up) and its long axis (containing the root axis, seen from the front,
/// aorta up), each centred at the focus point.
pub fn figure_views(frame: &RootFrame, focus: [f64; 3], fov_mm: f64, px: usize) -> Vec<(String, ObliqueView)> {
    let mut v = Vec::new();
    for plane in [Plane::Axial, Plane::Coronal, Plane::Sagittal] {
        let name = match plane {
            Plane::Axial => format!("Axial  z = {:.1} mm", focus[2]),
            Plane::Coronal => format!("Coronal  y = {:.1} mm", focus[1]),
            Plane::Sagittal => format!("Sagittal  x = {:.1} mm", focus[0]),
        };
        v.push((name, ObliqueView::axis_aligned(plane, focus, fov_mm, px)));
    }
    let (n, u) = (frame.axis, frame.anterior);
    let mm = fov_mm / px as f64;
    // short axis: looking along +axis (from the ventricle), anterior up
    let right = cross(n, u);
    v.push((
        "Valve short axis".to_string(),
        ObliqueView { centre: focus, right, down: neg(u), mm_per_pixel: mm, width: px, height: px },
    ));
    // long axis: looking posteriorly, aorta up
    let right = cross(neg(u), n);
    v.push((
        "Valve long axis".to_string(),
        ObliqueView { centre: focus, right, down: neg(n), mm_per_pixel: mm, width: px, height: px },
    ));
    v
}

/// CT slices with outlines and sections (see the [module docs](self)): five panels and a
/// legend panel in a 3 × 2 grid.
pub fn slice_figure(f: &SliceFigure<'_>) -> Canvas {
    let views = figure_views(&f.frame, f.focus, f.fov_mm, f.panel_px);
    let mut panels: Vec<Canvas> = Vec::with_capacity(6);
    for (name, view) in &views {
        let mut c = render_oblique(f.background, view, f.window);
        for s in &f.sections_below {
            draw_section(&mut c, view, s.surface, &s.colors, s.width);
        }
        for m in f.masks.iter().filter(|m| m.fill) {
            fill_mask(&mut c, view, m.mask, m.color, 0.4);
        }
        for m in f.masks.iter().filter(|m| !m.fill) {
            outline_mask(&mut c, view, m.mask, m.color);
        }
        for s in &f.sections_above {
            draw_section(&mut c, view, s.surface, &s.colors, s.width);
        }
        draw_edge_letters(&mut c, &view.edge_letters(), 2, palette::LETTERS);
        draw_scale_bar(&mut c, view.mm_per_pixel, 10.0, colors::WHITE);
        c.text(6, c.height as i64 - 14, name, 1, colors::WHITE);
        panels.push(c);
    }
    // legend panel
    let px = f.panel_px;
    let mut items: Vec<(Rgb, String, bool)> = Vec::new();
    for s in &f.sections_below {
        items.extend(s.legend.iter().map(|(c, l)| (*c, l.clone(), false)));
    }
    for m in &f.masks {
        items.push((m.color, m.label.to_string(), m.fill));
    }
    for s in &f.sections_above {
        items.extend(s.legend.iter().map(|(c, l)| (*c, l.clone(), false)));
    }
    let mut lp = Canvas::new(px, px, colors::DARK);
    lp.text(10, 10, "Legend", 2, colors::WHITE);
    let mut y = 38;
    for (c, label, fill) in &items {
        if *fill {
            lp.fill_rect(12, y - 2, 22, 11, [90, 90, 90]);
            for yy in y - 2..y + 9 {
                for xx in 12..34 {
                    lp.blend(xx, yy, *c, 0.4);
                }
            }
        } else {
            lp.fill_rect(12, y + 2, 22, 3, *c);
        }
        lp.text(42, y, label, 1, colors::WHITE);
        y += 18;
    }
    y += 10;
    let notes = [
        format!("Background: {}", f.background_label),
        format!("Field of view {:.0} mm, {:.2} mm/pixel", f.fov_mm, f.fov_mm / px as f64),
        format!("Planes through ({:.1}, {:.1}, {:.1}) mm", f.focus[0], f.focus[1], f.focus[2]),
        "World frame RAS; radiological view:".to_string(),
        "patient right on screen left.".to_string(),
        "Short axis: seen from the ventricle.".to_string(),
        "Long axis: seen from the front.".to_string(),
        "Letters: R/L, A/P, S/I edges.".to_string(),
    ];
    for line in &notes {
        lp.text(12, y, line, 1, [200, 200, 205]);
        y += 14;
    }
    panels.push(lp);
    grid(&panels, 3, &f.title)
}

/// Panels in a grid of `cols` columns with a title bar.
pub fn grid(panels: &[Canvas], cols: usize, title: &str) -> Canvas {
    let w = panels.iter().map(|p| p.width).max().unwrap_or(1);
    let h = panels.iter().map(|p| p.height).max().unwrap_or(1);
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols);
    let top = 30;
    let mut out = Canvas::new(cols * w + (cols + 1) * 4, top + rows * h + (rows + 1) * 4, colors::DARK);
    out.text(8, 8, title, 2, colors::WHITE);
    for (n, p) in panels.iter().enumerate() {
        let (r, c) = (n / cols, n % cols);
        out.blit(p, (4 + c * (w + 4)) as i64, (top + 4 + r * (h + 4)) as i64);
    }
    out
}

/// Inputs of [`valve_figure`].
#[derive(Clone, Debug)]
pub struct ValveFigure<'a> {
    /// The heart mesh.
    pub heart: &'a VolumeMesh,
    /// Class of each heart cell.
    pub tissue: &'a [Tissue],
    /// The calcification surface.
    pub calcification: &'a TriSurface,
    /// The contact nodes (calcification nodes that are heart nodes), world positions.
    pub contact_nodes: Vec<[f64; 3]>,
    /// The valve frame.
    pub frame: RootFrame,
    /// Panel size, pixels.
    pub panel_px: usize,
    /// Title.
    pub title: String,
    /// The heart's part of the figure, made beforehand by [`valve_heart`] from the same
    /// heart and tissue; made here when `None`, or drawn for another frame, panel size or
    /// number of nodes, cells or tissue classes.
    pub heart_part: Option<&'a ValveHeart>,
}

/// The part of [`valve_figure`] drawn from the heart alone: the boundary of the heart
/// cells each 3-D view shows (from the aorta: the leaflets and the wall below their top;
/// from the front: the leaflets and the back half of the wall and LV) with its element
/// edges, and those triangles filled. It needs no calcification, so it can be made while
/// the calcification is being meshed; the figure is the same with it as without.
#[derive(Clone, Debug)]
pub struct ValveHeart {
    frame: RootFrame,
    panel_px: usize,
    /// Nodes, cells and tissue classes of the heart it was drawn from (a cheap check that
    /// it is the figure's heart).
    sizes: [usize; 3],
    top: (Scene, Frame),
    side: (Scene, Frame),
}

const VALVE_BACKGROUND: Rgb = [236, 236, 240];

/// [`ValveHeart`] of `heart` (cell classes `tissue`) for the valve frame `fr` and panels of
/// `panel_px` pixels.
pub fn valve_heart(heart: &VolumeMesh, tissue: &[Tissue], fr: RootFrame, panel_px: usize) -> ValveHeart {
    let tissue_len = tissue.len();
    let tissue = |c: usize| tissue.get(c).copied().unwrap_or(Tissue::Other);
    let centroid_of = |c: usize| {
        let ns = heart.cell(c);
        let k = ns.len().max(1) as f64;
        ns.iter().fold([0.0; 3], |a, &n| {
            let p = heart.nodes[n as usize];
            [a[0] + p[0] / k, a[1] + p[1] / k, a[2] + p[2] / k]
        })
    };
    let height = |p: [f64; 3]| dot(sub(p, fr.centre), fr.axis);
    let cut = fr.leaflet_top + 1.0;
    let shade = |c: usize| match tissue(c) {
        Tissue::Leaflet(_) => palette::HEART_LEAFLET_3D,
        Tissue::Lv => palette::HEART_LV_3D,
        _ => palette::HEART_WALL_3D,
    };
    let near_valve = |c: usize| {
        let p = centroid_of(c);
        let h = height(p);
        h <= cut && h >= -(fr.radius + 4.0)
    };
    let top_select = |c: usize| match tissue(c) {
        Tissue::Leaflet(_) => true,
        Tissue::Wall => heart.cell(c).iter().all(|&n| height(heart.nodes[n as usize]) <= cut) && near_valve(c),
        _ => false,
    };
    // the back half of the wall at every height: calcification above the leaflets stays
    // attached to the wall in the picture (the camera frames the valve)
    let side_select = |c: usize| match tissue(c) {
        Tissue::Leaflet(_) => true,
        Tissue::Wall | Tissue::Lv => dot(sub(centroid_of(c), fr.centre), fr.anterior) < 0.0,
        Tissue::Other => false,
    };
    let radius = fr.radius * 1.25 + 2.0;
    let cam_top = Camera::looking_at(fr.centre, neg(fr.axis), fr.anterior, radius);
    let cam_side = Camera::looking_at(fr.centre, neg(fr.anterior), fr.axis, radius);
    let drawn = |select: &(dyn Fn(usize) -> bool + Sync), cam: &Camera| {
        let mut s = Scene { edge_color: [70, 70, 76], ..Default::default() };
        heart_scene(heart, select, shade, &mut s);
        let mut f = Frame::new(cam, panel_px, panel_px, VALVE_BACKGROUND, 2);
        f.fill(&s.triangles, &s.colors);
        (s, f)
    };
    let (top, side) = rayon::join(|| drawn(&top_select, &cam_top), || drawn(&side_select, &cam_side));
    ValveHeart { frame: fr, panel_px, sizes: [heart.num_nodes(), heart.num_cells(), tissue_len], top, side }
}

/// Triangles and quad-outline edges of the boundary of the selected heart cells.
fn heart_scene(heart: &VolumeMesh, select: impl Fn(usize) -> bool, color: impl Fn(usize) -> Rgb, scene: &mut Scene) {
    let s = boundary_surface(heart, select);
    let src = s.face_source.clone().unwrap_or_default();
    let mut t = 0;
    while t < s.triangles.len() {
        // a split quad: two consecutive triangles from the same (cell, face)
        let pair = t + 1 < s.triangles.len() && !src.is_empty() && src[t] == src[t + 1];
        let group: &[[u32; 3]] = if pair { &s.triangles[t..t + 2] } else { &s.triangles[t..t + 1] };
        let cell = src.get(t).map_or(0, |x| x.0 as usize);
        let col = color(cell);
        let mut edges: Vec<[u32; 2]> = Vec::new();
        for tri in group {
            scene.triangles.push(tri.map(|v| s.vertices[v as usize]));
            scene.colors.push(col);
            for e in 0..3 {
                let (a, b) = (tri[e], tri[(e + 1) % 3]);
                let key = [a.min(b), a.max(b)];
                if let Some(i) = edges.iter().position(|x| *x == key) {
                    edges.remove(i); // the quad's diagonal
                } else {
                    edges.push(key);
                }
            }
        }
        for e in edges {
            scene.edges.push([s.vertices[e[0] as usize], s.vertices[e[1] as usize]]);
        }
        t += group.len();
    }
}

/// A title and subtitle on a band at the top of a 3-D panel, and the patient-direction
/// letters of the camera at the edges (the screen's right and up directions, RAS).
fn label_render(c: &mut Canvas, cam: &Camera, title: &str, subtitle: &str, band: Rgb) {
    c.fill_rect(0, 0, c.width, 32, band);
    c.text_plain(8, 6, title, 1, [30, 30, 30]);
    c.text_plain(8, 18, subtitle, 1, [90, 90, 90]);
    let right = cam.right();
    let (w, h) = (c.width as i64, c.height as i64);
    let ink = [40, 40, 150];
    let l = direction_letters(neg(right));
    let r = direction_letters(right);
    let t = direction_letters(cam.up);
    let b = direction_letters(neg(cam.up));
    c.text_plain(6, h / 2 - 7, &l, 2, ink);
    c.text_plain(w - 6 - Canvas::text_width(&r, 2) as i64, h / 2 - 7, &r, 2, ink);
    c.text_plain(w / 2 - Canvas::text_width(&t, 2) as i64 / 2, 36, &t, 2, ink);
    c.text_plain(w / 2 - Canvas::text_width(&b, 2) as i64 / 2, h - 20, &b, 2, ink);
}

/// 3-D renders of the valve: from the aorta with the calcification (wall above the
/// leaflets cut away), the same without the calcification showing its contact nodes, and
/// a side view with the front half of the wall removed. Heart grey, calcification
/// orange, contact nodes red.
pub fn valve_figure(v: &ValveFigure<'_>) -> Canvas {
    let made;
    let part = match v.heart_part {
        Some(p)
            if p.frame == v.frame
                && p.panel_px == v.panel_px
                && p.sizes == [v.heart.num_nodes(), v.heart.num_cells(), v.tissue.len()] =>
        {
            p
        }
        _ => {
            made = valve_heart(v.heart, v.tissue, v.frame, v.panel_px);
            &made
        }
    };
    let ((top, top_frame), (side, side_frame)) = (&part.top, &part.side);
    let (cam_top, cam_side) = (*top_frame.camera(), *side_frame.camera());
    // each view's heart triangles are filled already; the calcification's come after them
    let calc: Vec<[[f64; 3]; 3]> = (0..v.calcification.num_triangles()).map(|t| v.calcification.corners(t)).collect();
    let calc_colors = vec![palette::CALC; calc.len()];
    let with_calc = |frame: &Frame, scene: &Scene| {
        let mut f = frame.clone();
        f.fill(&calc, &calc_colors);
        f.finish(scene)
    };
    // 2. footprint: contact nodes on the heart, calcification hidden
    let footprint = Scene {
        edges: top.edges.clone(),
        edge_color: top.edge_color,
        points: v.contact_nodes.clone(),
        point_color: palette::CONTACT,
        point_radius: 1.6,
        ..Default::default()
    };
    let bg = VALVE_BACKGROUND;
    let (a, (b, c)) = rayon::join(
        || with_calc(top_frame, top),
        || rayon::join(|| top_frame.clone().finish(&footprint), || with_calc(side_frame, side)),
    );
    let mut panels = vec![a, b, c];
    // 1. from the aorta, with calcification
    label_render(&mut panels[0], &cam_top, "From the aorta", "wall above the leaflets cut away", bg);
    let sub = format!("{} heart nodes shared with calcification", v.contact_nodes.len());
    label_render(&mut panels[1], &cam_top, "Contact nodes (calcification hidden)", &sub, bg);
    // 3. side view, front half of the wall removed
    label_render(
        &mut panels[2],
        &cam_side,
        "Side view from the front",
        "front half of wall and LV removed; aorta up",
        bg,
    );
    let mut sheet = grid(&panels, 3, &v.title);
    let mut items =
        vec![(palette::HEART_WALL_3D, "aortic wall", false), (palette::HEART_LEAFLET_3D, "leaflets", false)];
    if v.tissue.contains(&Tissue::Lv) {
        items.push((palette::HEART_LV_3D, "LV (side view)", false));
    }
    items.extend([(palette::CALC, "calcification", false), (palette::CONTACT, "contact node", false)]);
    let lg = legend(&items, sheet.width, colors::DARK, colors::WHITE);
    let mut full = Canvas::new(sheet.width, sheet.height + lg.height, colors::DARK);
    full.blit(&sheet, 0, 0);
    full.blit(&lg, 0, sheet.height as i64);
    sheet = full;
    sheet
}

/// Per-tetrahedron quality: scaled Jacobian, minimum and maximum dihedral angle (degrees).
pub fn tet_quality_samples(nodes: &[[f64; 3]], tets: &[[u32; 4]]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut sj = Vec::with_capacity(tets.len());
    let mut lo = Vec::with_capacity(tets.len());
    let mut hi = Vec::with_capacity(tets.len());
    for t in tets {
        let p = t.map(|v| nodes[v as usize]);
        sj.push(tet_scaled_jacobian(p));
        let (a, b) = tet_dihedral_range(p);
        lo.push(a);
        hi.push(b);
    }
    (sj, lo, hi)
}

/// Histograms of the scaled Jacobian and of the per-tetrahedron minimum and maximum
/// dihedral angles, side by side.
pub fn quality_figure(nodes: &[[f64; 3]], tets: &[[u32; 4]], title: &str, panel_w: usize) -> Canvas {
    let (sj, lo, hi) = tet_quality_samples(nodes, tets);
    let mean = |v: &[f64]| if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 };
    let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let h1 = Histogram {
        title: "Scaled Jacobian".into(),
        x_label: "scaled Jacobian (1 = regular tetrahedron, <= 0 inverted)".into(),
        range: [0.0, 1.0],
        bins: 40,
        series: vec![Series { label: format!("{} tets", sj.len()), values: &sj, color: [70, 120, 200] }],
        markers: vec![Marker { x: mean(&sj), label: format!("mean {:.3}", mean(&sj)), color: [200, 40, 40] }],
        width: panel_w,
        height: 300,
    };
    let h2 = Histogram {
        title: "Dihedral angles".into(),
        x_label: "dihedral angle, degrees (regular tetrahedron: 70.5)".into(),
        range: [0.0, 180.0],
        bins: 60,
        series: vec![
            Series { label: "min per tet".into(), values: &lo, color: [230, 140, 30] },
            Series { label: "max per tet".into(), values: &hi, color: [60, 160, 120] },
        ],
        markers: vec![Marker { x: min(&lo), label: format!("min {:.1}", min(&lo)), color: [200, 40, 40] }],
        width: panel_w,
        height: 300,
    };
    let a = histogram(&h1);
    let b = histogram(&h2);
    let top = 30;
    let mut out = Canvas::new(a.width + b.width + 12, top + a.height.max(b.height) + 8, [245, 245, 247]);
    out.text_plain(8, 8, title, 2, [30, 30, 30]);
    out.blit(&a, 4, top as i64);
    out.blit(&b, (a.width + 8) as i64, top as i64);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::{Affine, CellKind};

    #[test]
    fn jacobi_finds_the_eigenvectors_of_a_rotated_diagonal_matrix() {
        // R diag(1, 4, 9) Rᵀ with R a rotation about z by 30°
        let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
        let r = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let d = [1.0, 4.0, 9.0];
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|k| r[i][k] * d[k] * r[j][k]).sum();
            }
        }
        let (vals, vecs) = symmetric_eigen3(m);
        for k in 0..3 {
            assert!((vals[k] - d[k]).abs() < 1e-10, "{vals:?}");
            let col = [r[0][k], r[1][k], r[2][k]];
            assert!((dot(vecs[k], col).abs() - 1.0).abs() < 1e-10, "{k}: {:?}", vecs[k]);
        }
    }

    /// A flat "leaflet" disc of hexes in the plane ⊥ `axis` and a "wall" block above it.
    fn toy_heart(axis: [f64; 3]) -> (VolumeMesh, Vec<Tissue>) {
        let a = unit(axis).unwrap();
        let e1 = unit(cross(a, [0.3, 0.5, 0.8])).unwrap();
        let e2 = cross(a, e1);
        let mut m = VolumeMesh::new();
        let p = m.part_index("L");
        let w = m.part_index("W");
        let mut tissue = Vec::new();
        let mut id = 1;
        let mut hex = |m: &mut VolumeMesh, origin: [f64; 3], size: [f64; 3], part: u32| {
            let mut ns = Vec::new();
            for (dx, dy, dz) in [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
            {
                let q = [0, 1, 2].map(|k| {
                    origin[k] + dx as f64 * size[0] * e1[k] + dy as f64 * size[1] * e2[k] + dz as f64 * size[2] * a[k]
                });
                ns.push(m.push_node(id, q));
                id += 1;
            }
            m.push_cell(CellKind::Hex8, id, &ns, part);
        };
        for i in -3..3 {
            for j in -3..3 {
                let o = [0, 1, 2].map(|k| 4.0 * i as f64 * e1[k] + 4.0 * j as f64 * e2[k]);
                hex(&mut m, o, [4.0, 4.0, 0.5], p);
                tissue.push(Tissue::Leaflet(0));
            }
        }
        hex(&mut m, a.map(|x| 10.0 * x), [2.0, 2.0, 8.0], w);
        tissue.push(Tissue::Wall);
        (m, tissue)
    }

    #[test]
    fn root_frame_axis_is_normal_to_the_leaflets_and_points_to_the_wall() {
        for axis in [[0.3, 0.25, 0.92], [0.0, 0.0, -1.0], [1.0, 0.2, 0.1]] {
            let (m, tissue) = toy_heart(axis);
            let f = root_frame(&m, &tissue).unwrap();
            let a = unit(axis).unwrap();
            assert!(dot(f.axis, a) > 0.999, "axis {:?} for {a:?}", f.axis);
            assert!(dot(f.anterior, f.axis).abs() < 1e-9);
            assert!(f.radius > 10.0 && f.leaflet_top > 0.0);
        }
    }

    #[test]
    fn short_axis_view_is_perpendicular_to_the_axis_and_long_axis_contains_it() {
        let (m, tissue) = toy_heart([0.3, 0.25, 0.92]);
        let f = root_frame(&m, &tissue).unwrap();
        let views = figure_views(&f, f.centre, 60.0, 120);
        assert_eq!(views.len(), 5);
        let sa = &views[3].1;
        assert!(dot(sa.right, f.axis).abs() < 1e-9 && dot(sa.down, f.axis).abs() < 1e-9);
        let la = &views[4].1;
        assert!((dot(la.down, f.axis) + 1.0).abs() < 1e-9, "aorta up");
        // the short axis is seen from below like an axial image: for a vertical root it
        // has the axial view's orientation letters
        let (m, tissue) = toy_heart([0.0, 0.0, 1.0]);
        let f = root_frame(&m, &tissue).unwrap();
        let views = figure_views(&f, f.centre, 60.0, 120);
        assert_eq!(views[3].1.edge_letters(), views[0].1.edge_letters());
        assert_eq!(views[4].1.edge_letters(), views[1].1.edge_letters());
    }

    #[test]
    fn slice_and_valve_figures_show_their_overlays() {
        let (m, tissue) = toy_heart([0.0, 0.0, 1.0]);
        let f = root_frame(&m, &tissue).unwrap();
        let ct = Volume::from_fn(
            [40, 40, 40],
            Affine::from_parts([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [-20.0; 3]),
            |_, _, _| 100.0f32,
        );
        let mask = ct.map(|_| 0u8);
        let mut mask = mask;
        for k in 18..23 {
            for j in 18..23 {
                for i in 18..23 {
                    mask.set(i, j, k, 1);
                }
            }
        }
        let fig = SliceFigure {
            background: &ct,
            window: Window::CARDIAC,
            background_label: "test".into(),
            sections_below: vec![],
            masks: vec![MaskLayer { mask: &mask, color: palette::Y0, label: "y0", fill: false }],
            sections_above: vec![],
            frame: f,
            focus: [0.0, 0.0, 0.0],
            fov_mm: 30.0,
            panel_px: 120,
            title: "t".into(),
        };
        let c = slice_figure(&fig);
        assert_eq!(c.width, 3 * 120 + 16);
        assert!(c.pixels.iter().filter(|&&p| p == palette::Y0).count() > 5 * 40, "every panel shows the outline");
        let calc = TriSurface::new(
            vec![[0.0, 0.0, 1.0], [3.0, 0.0, 1.0], [0.0, 3.0, 1.0], [0.0, 0.0, 4.0]],
            vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]],
        );
        let v = ValveFigure {
            heart: &m,
            tissue: &tissue,
            calcification: &calc,
            contact_nodes: vec![[8.0, 8.0, 0.5]],
            frame: f,
            panel_px: 160,
            title: "t".into(),
            heart_part: None,
        };
        let c = valve_figure(&v);
        let orange = c.pixels.iter().filter(|p| p[0] > 150 && p[1] > 50 && p[1] < 140 && p[2] < 60).count();
        assert!(orange > 20, "calcification drawn: {orange}");
        assert!(c.pixels.iter().any(|p| p[0] > 150 && p[1] < 60 && p[2] > 30 && p[2] < 100), "contact node drawn");
        // the heart's part made beforehand draws the same figure; one made for another
        // panel size is not used
        let part = valve_heart(&m, &tissue, f, 160);
        assert!(valve_figure(&ValveFigure { heart_part: Some(&part), ..v.clone() }) == c, "prepared part changed it");
        let other = valve_heart(&m, &tissue, f, 120);
        assert!(valve_figure(&ValveFigure { heart_part: Some(&other), ..v.clone() }) == c, "wrong part used");
    }

    #[test]
    fn quality_of_a_regular_tet_is_one_and_seventy_degrees() {
        let s = 8f64.sqrt();
        let nodes =
            [[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]].map(|p| p.map(|x| x / s));
        let (sj, lo, hi) = tet_quality_samples(&nodes, &[[0, 1, 2, 3]]);
        assert!((sj[0].abs() - 1.0).abs() < 1e-9);
        assert!((lo[0] - 70.528).abs() < 1e-2 && (hi[0] - 70.528).abs() < 1e-2);
        let c = quality_figure(&nodes, &[[0, 1, 2, 3]], "q", 400);
        assert!(c.encode_png().is_ok());
    }
}
