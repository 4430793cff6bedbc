//! The report's pictures (PNG bytes): what exists of a run is drawn with
//! [`calcmesh_viz::figures`] — slices with contours, 3-D renders of the valve, element
//! quality histograms, the stage timings.

use crate::job::{Job, State};
use calcmesh_mesh::topology::boundary_surface;
use calcmesh_mesh::{TriSurface, Volume, VolumeMesh};
use calcmesh_pipeline::calcify::StageTime;
use calcmesh_pipeline::parts::Role;
use calcmesh_viz::chart::{bar_chart, Bar};
use calcmesh_viz::figures::{
    focus_point, mask_focus, palette, quality_figure, root_frame, slice_figure, valve_figure, valve_heart, MaskLayer,
    SectionLayer, SliceFigure, Tissue, ValveFigure, ValveHeart,
};
use calcmesh_viz::{Canvas, Window};
use std::time::Instant;

/// Runs `f` and returns its value with its wall time.
fn timed<T>(f: impl FnOnce() -> Option<T>) -> Option<(T, f64)> {
    let t = Instant::now();
    f().map(|v| (v, t.elapsed().as_secs_f64()))
}

/// One picture of the report.
#[derive(Clone, Debug)]
pub struct Picture {
    /// Anchor id in the HTML.
    pub id: &'static str,
    /// Heading.
    pub title: String,
    /// What it shows and how to read it.
    pub caption: String,
    /// PNG bytes.
    pub png: Vec<u8>,
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Wall time to draw and encode it, seconds.
    pub seconds: f64,
}

fn tissue_of(r: Role) -> Tissue {
    match r {
        Role::Wall => Tissue::Wall,
        Role::Leaflet(i) => Tissue::Leaflet(i),
        Role::Lv => Tissue::Lv,
        Role::Other => Tissue::Other,
    }
}

fn picture(
    id: &'static str,
    title: &str,
    caption: String,
    (c, drawn): &(Canvas, f64),
    errors: &mut Vec<String>,
) -> Option<Picture> {
    let t = Instant::now();
    let encoded = c.encode_png();
    tracing::debug!("picture {id}: drawn in {drawn:.3} s, encoded in {:.3} s", t.elapsed().as_secs_f64());
    match encoded {
        Ok(png) => Some(Picture {
            id,
            title: title.into(),
            caption,
            png,
            width: c.width,
            height: c.height,
            seconds: drawn + t.elapsed().as_secs_f64(),
        }),
        Err(e) => {
            errors.push(format!("{title}: {e}"));
            None
        }
    }
}

/// Colour of a stage in the timing chart: input/output grey, segmentation amber, meshing
/// blue, metrics and report green.
fn stage_color(stage: &str) -> [u8; 3] {
    match stage {
        "read_inputs" | "write_outputs" => [150, 150, 158],
        "segment" | "postprocess" | "postprocess_metrics" => [225, 150, 40],
        "metrics" | "pictures" | "report" => [80, 170, 110],
        _ => [70, 120, 200],
    }
}

/// The stage-timing bar chart.
pub fn timing_chart(times: &[StageTime], total: f64) -> Canvas {
    let bars: Vec<Bar> =
        times.iter().map(|t| Bar { label: t.stage.clone(), value: t.seconds, color: stage_color(&t.stage) }).collect();
    bar_chart(&format!("Stage wall time ({total:.2} s before the pictures)"), &bars, "s", 760)
}

/// Panel size of the valve figure, pixels.
const VALVE_PANEL_PX: usize = 400;

/// What the pictures need of the heart alone: the cells' roles, the tissue surface (the
/// slices' mesh sections) and the valve figure's heart part. Made beside the pipeline
/// (`calcmesh_pipeline::side`), it is drawn in otherwise idle time; `None` when the heart's
/// sets do not name its tissue.
pub struct HeartPictures {
    roles: Vec<Role>,
    surface: TriSurface,
    valve: Option<ValveHeart>,
}

/// [`HeartPictures`] of the job's heart, the valve figure's part only `with_valve` (there is
/// no valve figure without a calcified mesh). A panic drawing that part (a bug) leaves it
/// out: the figure then tries again, where a panic costs the picture only.
pub fn prepare(heart: &VolumeMesh, job: &Job, with_valve: bool) -> Option<HeartPictures> {
    let roles = job.config.mesh.parts.classify(heart).ok()?.roles;
    let surface = boundary_surface(heart, |c| roles.get(c).is_some_and(|r| *r != Role::Other));
    let tissue: Vec<Tissue> = roles.iter().map(|&r| tissue_of(r)).collect();
    let valve = with_valve
        .then(|| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                root_frame(heart, &tissue).map(|f| valve_heart(heart, &tissue, f, VALVE_PANEL_PX))
            }))
            .ok()
            .flatten()
        })
        .flatten();
    Some(HeartPictures { roles, surface, valve })
}

/// Keeps `prepared` in the state for [`figures`].
pub fn keep(st: &mut State, prepared: Option<HeartPictures>) {
    if let Some(p) = prepared {
        st.roles = Some(p.roles);
        st.heart_surface = Some(p.surface);
        st.valve_heart = p.valve;
    }
}

/// The pictures of a run and the errors of those that could not be made.
pub type Drawn = (Vec<Picture>, Vec<String>);

/// The pictures of the state, the timing chart aside (they need nothing the writing of
/// the outputs changes, so they may be drawn while it runs); the slices, the valve and
/// the quality histograms are drawn in parallel.
pub fn figures(st: &State, job: &Job) -> Drawn {
    let mut errors = Vec::new();
    let mut out = Vec::new();
    if let (Some(heart), Some(roles), Some(heart_surface)) = (&st.heart, &st.roles, &st.heart_surface) {
        let scene = Scene::new(st, job, roles, heart_surface);
        let ((slices, valve), quality) = rayon::join(
            || rayon::join(|| timed(|| scene.slices(roles)), || timed(|| scene.valve(heart))),
            || quality(st, job),
        );
        if let Some(c) = &slices {
            out.extend(picture(
                "slices",
                "CT slices with segmentation and mesh contours",
                scene.slices_caption(),
                c,
                &mut errors,
            ));
        }
        if let Some(c) = &valve {
            out.extend(picture("valve", "3-D view of the calcified valve", VALVE_CAPTION.into(), c, &mut errors));
        }
        if let Some((c, n)) = quality {
            let cap = format!(
                "{n} calcification tetrahedra. Left: scaled Jacobian (1 for a regular tetrahedron; the paper's |J|). \
                 Right: smallest and largest dihedral angle of each tetrahedron (slivers have both near 0 and \
                 180 degrees)."
            );
            out.extend(picture("quality", "Element quality", cap, &c, &mut errors));
        }
    }
    (out, errors)
}

/// `drawn` with the stage timing chart of `times` appended.
pub fn with_timing_chart((mut out, mut errors): Drawn, times: &[StageTime], elapsed: f64) -> Drawn {
    let c = timed(|| Some(timing_chart(times, elapsed))).expect("drawn");
    let cap = if out.is_empty() {
        "Wall time per stage."
    } else {
        "Wall time per stage (the pictures and the report itself are timed in report.json)."
    };
    out.extend(picture("timings", "Stage timing chart", cap.into(), &c, &mut errors));
    (out, errors)
}

const VALVE_CAPTION: &str = "Heart mesh grey (element edges dark), calcification orange, contact nodes (calcification \
    nodes that are heart nodes) red. Left: seen from the aorta down the root axis, wall above the leaflets cut away. \
    Middle: the same without the calcification, showing where it is attached. Right: seen from the front with the \
    front half of the wall (and of the LV) removed.";

/// What the slice and valve figures are drawn from.
struct Scene<'a> {
    st: &'a State,
    heart_surface: &'a TriSurface,
    tissue: Vec<Tissue>,
    frame: Option<calcmesh_viz::figures::RootFrame>,
    /// The final mesh's calcification: the boundary of its calcification elements (what
    /// TetGen made and assembly kept), heart nodes first and unchanged.
    calc: Option<TriSurface>,
    /// The grey background of the slices, when it is not the CTA: the input segmentation.
    seg_background: Option<Volume<f32>>,
}

impl<'a> Scene<'a> {
    fn new(st: &'a State, job: &Job, roles: &[Role], heart_surface: &'a TriSurface) -> Scene<'a> {
        let tissue: Vec<Tissue> = roles.iter().map(|&r| tissue_of(r)).collect();
        let frame = st.heart.as_ref().and_then(|h| root_frame(h, &tissue));
        let calc = st
            .calcified
            .as_ref()
            .and_then(|(m, _)| {
                let part = m.part_names.iter().position(|p| *p == job.config.mesh.assemble.part)? as u32;
                Some(boundary_surface(m, |c| m.cell_part[c] == part))
            })
            .filter(|s| s.num_triangles() > 0);
        let seg_background = if st.image.is_some() {
            None
        } else {
            st.seg_input.clone().or_else(|| st.y0.as_ref().map(|v| v.map(f32::from)))
        };
        Scene { st, heart_surface, tissue, frame, calc, seg_background }
    }

    fn background(&self) -> (Option<&Volume<f32>>, Window, String) {
        match (&self.st.image, &self.seg_background) {
            (Some(img), _) => (Some(img), Window::CARDIAC, "CTA, window W 800 / L 200 HU".to_string()),
            (None, Some(s)) => {
                (Some(s), Window { width: 1.6, level: 0.8 }, "the input segmentation (grey = calcified)".into())
            }
            _ => (None, Window::CARDIAC, String::new()),
        }
    }

    fn slices_caption(&self) -> String {
        let planes = "Axial, coronal and sagittal slices and the valve's short-axis (perpendicular to the root axis, \
                      seen from the ventricle) and long-axis (seen from the front, aorta up) reformats, all through \
                      one point on the calcification";
        format!(
            "{planes}. Grey: {}. Contours: heart mesh section (green wall, blue leaflets), y0 outline \
             (yellow), y_ca2 (magenta tint), section of the final mesh's calcification elements (orange). \
             Orientation letters R/L, A/P, S/I at the edges (radiological convention: patient right on screen \
             left); bar = 10 mm.",
            self.background().2
        )
    }

    /// The heart section's colour per triangle of the heart surface.
    fn heart_colors(&self, roles: &[Role]) -> Vec<[u8; 3]> {
        self.heart_surface
            .face_source
            .as_ref()
            .map(|src| {
                src.iter()
                    .map(|(c, _)| match roles.get(*c as usize) {
                        Some(Role::Leaflet(_)) => palette::LEAFLET,
                        Some(Role::Lv) => palette::LV,
                        _ => palette::WALL,
                    })
                    .collect()
            })
            .unwrap_or_else(|| vec![palette::WALL])
    }

    fn masks(&self) -> Vec<MaskLayer<'a>> {
        let mut masks = Vec::new();
        if let Some(y0) = &self.st.y0 {
            masks.push(MaskLayer { mask: y0, color: palette::Y0, label: "y0: segmentation (image grid)", fill: false });
        }
        if let Some(y) = &self.st.y_ca2 {
            let label = if self.st.postprocessed { "y_ca2: post-processed (3x grid)" } else { "y_ca2: resampled mask" };
            masks.push(MaskLayer { mask: y, color: palette::YCA2, label, fill: true });
        }
        masks
    }

    /// The slice figure, through one point on the calcification (else on the masks, else
    /// the root's centre).
    fn slices(&self, roles: &[Role]) -> Option<Canvas> {
        let (Some(bg), window, bg_label) = self.background() else { return None };
        let f = self.frame?;
        let focus = self
            .calc
            .as_ref()
            .and_then(focus_point)
            .or_else(|| self.st.y_ca2.as_ref().and_then(mask_focus))
            .or_else(|| self.st.y0.as_ref().and_then(mask_focus))
            .or(Some(f.centre))?;
        let fov = (2.0 * f.radius + 24.0).clamp(40.0, 120.0);
        let mut legend_heart = vec![(palette::WALL, "aortic wall (mesh section)".to_string())];
        legend_heart.push((palette::LEAFLET, "leaflets (mesh section)".to_string()));
        if roles.contains(&Role::Lv) {
            legend_heart.push((palette::LV, "LV (mesh section)".to_string()));
        }
        let fig = SliceFigure {
            background: bg,
            window,
            background_label: bg_label,
            sections_below: vec![SectionLayer {
                surface: self.heart_surface,
                colors: self.heart_colors(roles),
                width: 1.0,
                legend: legend_heart,
            }],
            masks: self.masks(),
            sections_above: self
                .calc
                .as_ref()
                .map(|s| SectionLayer {
                    surface: s,
                    colors: vec![palette::CALC],
                    width: 1.0,
                    legend: vec![(palette::CALC, "calcification mesh (section)".to_string())],
                })
                .into_iter()
                .collect(),
            frame: f,
            focus,
            fov_mm: fov,
            panel_px: 340,
            title: "Slices through the aortic root".into(),
        };
        Some(slice_figure(&fig))
    }

    /// The 3-D views of the calcified valve, with its contact nodes.
    fn valve(&self, heart: &calcmesh_mesh::VolumeMesh) -> Option<Canvas> {
        let (Some(f), Some((m, _)), Some(calc)) = (self.frame, self.st.calcified.as_ref(), self.calc.as_ref()) else {
            return None;
        };
        let contact: Vec<[f64; 3]> = calc
            .vertex_node
            .iter()
            .flatten()
            .filter(|&&n| (n as usize) < heart.num_nodes())
            .map(|&n| m.nodes[n as usize])
            .collect();
        let fig = ValveFigure {
            heart,
            tissue: &self.tissue,
            calcification: calc,
            contact_nodes: contact,
            frame: f,
            panel_px: VALVE_PANEL_PX,
            title: "Calcified valve".into(),
            heart_part: self.st.valve_heart.as_ref(),
        };
        Some(valve_figure(&fig))
    }
}

/// The quality histograms of the calcification tetrahedra, and how many there are.
fn quality(st: &State, job: &Job) -> Option<((Canvas, f64), usize)> {
    let (mesh, _) = st.calcified.as_ref()?;
    let part = mesh.part_names.iter().position(|p| *p == job.config.mesh.assemble.part)?;
    let tets: Vec<[u32; 4]> = (0..mesh.num_cells())
        .filter(|&c| mesh.cell_part[c] == part as u32 && mesh.cell(c).len() == 4)
        .map(|c| {
            let n = mesh.cell(c);
            [n[0], n[1], n[2], n[3]]
        })
        .collect();
    if tets.is_empty() {
        return None;
    }
    let c = timed(|| Some(quality_figure(&mesh.nodes, &tets, "Quality of the calcification tetrahedra", 520)))?;
    Some((c, tets.len()))
}
