//! CT slice pictures in the radiological convention, with mask outlines and mesh
//! cross-sections drawn over them.
//!
//! Orientation (world RAS+, as NIfTI): axial slices show the patient's right on the
//! left and anterior at the top; coronal slices right on the left and superior at the
//! top; sagittal slices anterior on the left and superior at the top. The in-plane voxel
//! axes are flipped as needed from the image's affine, so any axis-aligned-ish affine
//! shows the right way round.

use crate::canvas::{Canvas, Rgb};
use calcmesh_mesh::volume::Scalar;
use calcmesh_mesh::{TriSurface, Volume};

/// A CT display window, HU.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Window {
    /// Width, HU.
    pub width: f64,
    /// Level (centre), HU.
    pub level: f64,
}

impl Window {
    /// Cardiac CTA: W 800 / L 200.
    pub const CARDIAC: Window = Window { width: 800.0, level: 200.0 };
    /// Soft tissue: W 400 / L 40.
    pub const SOFT_TISSUE: Window = Window { width: 400.0, level: 40.0 };
    /// Calcium: W 1500 / L 400.
    pub const CALCIUM: Window = Window { width: 1500.0, level: 400.0 };

    /// Grey value of a density.
    #[inline]
    pub fn grey(&self, hu: f64) -> u8 {
        let t = (hu - (self.level - self.width / 2.0)) / self.width;
        (t.clamp(0.0, 1.0) * 255.0).round() as u8
    }
}

/// Which plane a slice lies in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Plane {
    /// Constant voxel k (the third index).
    Axial,
    /// Constant voxel j.
    Coronal,
    /// Constant voxel i.
    Sagittal,
}

impl Plane {
    /// `(horizontal voxel axis, vertical voxel axis, normal voxel axis)`.
    pub fn axes(self) -> (usize, usize, usize) {
        match self {
            Plane::Axial => (0, 1, 2),
            Plane::Coronal => (0, 2, 1),
            Plane::Sagittal => (1, 2, 0),
        }
    }

    /// The plane's name in upper case.
    pub fn name(self) -> &'static str {
        match self {
            Plane::Axial => "AXIAL",
            Plane::Coronal => "CORONAL",
            Plane::Sagittal => "SAGITTAL",
        }
    }

    /// World directions of screen-right and screen-down, and the orientation letters at
    /// the left, right, top and bottom edges.
    fn screen(self) -> ([f64; 3], [f64; 3], [&'static str; 4]) {
        match self {
            Plane::Axial => ([-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], ["R", "L", "A", "P"]),
            Plane::Coronal => ([-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], ["R", "L", "S", "I"]),
            Plane::Sagittal => ([0.0, -1.0, 0.0], [0.0, 0.0, -1.0], ["A", "P", "S", "I"]),
        }
    }
}

/// The mapping between a slice picture's pixels and the volume's voxels.
#[derive(Clone, Debug, PartialEq)]
pub struct SliceView {
    /// The plane.
    pub plane: Plane,
    /// Voxel index along the plane's normal axis.
    pub index: usize,
    /// Pixels per voxel.
    pub scale: usize,
    /// Volume dims.
    pub dims: [usize; 3],
    /// Whether the horizontal / vertical voxel axis runs against the screen.
    pub flip: [bool; 2],
    /// Voxel → world of the volume.
    pub affine: calcmesh_mesh::Affine,
}

impl SliceView {
    /// Picture size `(width, height)`, pixels.
    pub fn size(&self) -> (usize, usize) {
        let (h, v, _) = self.plane.axes();
        (self.dims[h] * self.scale, self.dims[v] * self.scale)
    }

    /// Fractional voxel index at the centre of pixel `(x, y)` (any real pixel position).
    pub fn pixel_to_voxel(&self, x: f64, y: f64) -> [f64; 3] {
        let (h, v, n) = self.plane.axes();
        let s = self.scale as f64;
        let mut a = (x + 0.5) / s - 0.5;
        let mut b = (y + 0.5) / s - 0.5;
        if self.flip[0] {
            a = self.dims[h] as f64 - 1.0 - a;
        }
        if self.flip[1] {
            b = self.dims[v] as f64 - 1.0 - b;
        }
        let mut out = [0.0; 3];
        out[h] = a;
        out[v] = b;
        out[n] = self.index as f64;
        out
    }

    /// Pixel position of a fractional voxel index (its in-plane components).
    pub fn voxel_to_pixel(&self, vox: [f64; 3]) -> (f64, f64) {
        let (h, v, _) = self.plane.axes();
        let s = self.scale as f64;
        let mut a = vox[h];
        let mut b = vox[v];
        if self.flip[0] {
            a = self.dims[h] as f64 - 1.0 - a;
        }
        if self.flip[1] {
            b = self.dims[v] as f64 - 1.0 - b;
        }
        ((a + 0.5) * s - 0.5, (b + 0.5) * s - 0.5)
    }

    /// World position at the centre of pixel `(x, y)`.
    pub fn pixel_to_world(&self, x: f64, y: f64) -> [f64; 3] {
        self.affine.apply(self.pixel_to_voxel(x, y))
    }

    /// The slice plane in world coordinates: a point and the unit normal.
    pub fn world_plane(&self) -> ([f64; 3], [f64; 3]) {
        let (_, _, n) = self.plane.axes();
        let mut e = [0.0; 3];
        e[n] = 1.0;
        let p = self.pixel_to_world(0.0, 0.0);
        let d = self.affine.apply_vector(e);
        // normal of the plane spanned by the two in-plane axes
        let (h, v, _) = self.plane.axes();
        let mut eh = [0.0; 3];
        eh[h] = 1.0;
        let mut ev = [0.0; 3];
        ev[v] = 1.0;
        let a = self.affine.apply_vector(eh);
        let b = self.affine.apply_vector(ev);
        let mut nrm = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
        let l = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
        if nrm[0] * d[0] + nrm[1] * d[1] + nrm[2] * d[2] < 0.0 {
            nrm = nrm.map(|x| -x);
        }
        (p, nrm.map(|x| x / l))
    }
}

/// A picture's pixel ↔ world mapping: what the overlays need.
pub trait View {
    /// Picture size `(width, height)`, pixels.
    fn size(&self) -> (usize, usize);
    /// World position at pixel `(x, y)` (pixel centres at integers).
    fn to_world(&self, x: f64, y: f64) -> [f64; 3];
    /// Pixel position of a world point on the picture's plane.
    fn to_pixel(&self, p: [f64; 3]) -> (f64, f64);
    /// The plane: a point and the unit normal.
    fn plane(&self) -> ([f64; 3], [f64; 3]);
}

impl View for SliceView {
    fn size(&self) -> (usize, usize) {
        SliceView::size(self)
    }
    fn to_world(&self, x: f64, y: f64) -> [f64; 3] {
        self.pixel_to_world(x, y)
    }
    fn to_pixel(&self, p: [f64; 3]) -> (f64, f64) {
        match self.affine.inverse() {
            Some(inv) => self.voxel_to_pixel(inv.apply(p)),
            None => (f64::NAN, f64::NAN),
        }
    }
    fn plane(&self) -> ([f64; 3], [f64; 3]) {
        self.world_plane()
    }
}

/// An oblique (double-oblique, multiplanar-reformat) view: a square of world plane
/// centred at `centre`, spanned by unit `right` and `down`, `mm_per_pixel`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObliqueView {
    /// World point at the picture's centre.
    pub centre: [f64; 3],
    /// Screen-right direction, unit.
    pub right: [f64; 3],
    /// Screen-down direction, unit, perpendicular to `right`.
    pub down: [f64; 3],
    /// Pixel size, mm.
    pub mm_per_pixel: f64,
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
}

impl View for ObliqueView {
    fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }
    fn to_world(&self, x: f64, y: f64) -> [f64; 3] {
        let a = (x + 0.5 - self.width as f64 / 2.0) * self.mm_per_pixel;
        let b = (y + 0.5 - self.height as f64 / 2.0) * self.mm_per_pixel;
        [0, 1, 2].map(|c| self.centre[c] + a * self.right[c] + b * self.down[c])
    }
    fn to_pixel(&self, p: [f64; 3]) -> (f64, f64) {
        let d = [p[0] - self.centre[0], p[1] - self.centre[1], p[2] - self.centre[2]];
        let a = d[0] * self.right[0] + d[1] * self.right[1] + d[2] * self.right[2];
        let b = d[0] * self.down[0] + d[1] * self.down[1] + d[2] * self.down[2];
        (a / self.mm_per_pixel + self.width as f64 / 2.0 - 0.5, b / self.mm_per_pixel + self.height as f64 / 2.0 - 0.5)
    }
    fn plane(&self) -> ([f64; 3], [f64; 3]) {
        let (r, d) = (self.right, self.down);
        let n = [r[1] * d[2] - r[2] * d[1], r[2] * d[0] - r[0] * d[2], r[0] * d[1] - r[1] * d[0]];
        let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        (self.centre, n.map(|x| x / l))
    }
}

impl ObliqueView {
    /// An axis-aligned view in the radiological convention of [`Plane`] (axial: patient
    /// right on the left, anterior on top; coronal: right on the left, superior on top;
    /// sagittal: anterior on the left, superior on top), centred at `centre`, `fov_mm`
    /// wide, `pixels` square. Unlike [`render_slice`] it can zoom onto a region.
    pub fn axis_aligned(plane: Plane, centre: [f64; 3], fov_mm: f64, pixels: usize) -> ObliqueView {
        let (right, down, _) = plane.screen();
        let px = pixels.max(1);
        ObliqueView { centre, right, down, mm_per_pixel: fov_mm / px as f64, width: px, height: px }
    }

    /// Orientation letters at the `[left, right, top, bottom]` edges (see
    /// [`direction_letters`]).
    pub fn edge_letters(&self) -> [String; 4] {
        let neg = |d: [f64; 3]| d.map(|x| -x);
        [
            direction_letters(neg(self.right)),
            direction_letters(self.right),
            direction_letters(neg(self.down)),
            direction_letters(self.down),
        ]
    }
}

/// The patient-direction letters of a world (RAS+) direction: `R`/`L` for ±x, `A`/`P`
/// for ±y, `S`/`I` for ±z; every component at least 0.35 of the unit vector, largest
/// first (`"LA"` for a direction between left and anterior), as radiology viewers label
/// oblique planes.
pub fn direction_letters(d: [f64; 3]) -> String {
    let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    if l.is_nan() || l <= 0.0 {
        return String::new();
    }
    let mut comps: Vec<(f64, char)> = (0..3)
        .map(|a| {
            let v = d[a] / l;
            let c = match (a, v >= 0.0) {
                (0, true) => 'R',
                (0, false) => 'L',
                (1, true) => 'A',
                (1, false) => 'P',
                (_, true) => 'S',
                (_, false) => 'I',
            };
            (v.abs(), c)
        })
        .collect();
    comps.sort_by(|a, b| b.0.total_cmp(&a.0));
    comps.iter().enumerate().filter(|(i, (v, _))| *i == 0 || *v >= 0.35).map(|(_, (_, c))| *c).collect()
}

/// Writes `[left, right, top, bottom]` orientation letters at the middle of each edge.
pub fn draw_edge_letters(canvas: &mut Canvas, letters: &[String; 4], scale: usize, color: Rgb) {
    let (w, h) = (canvas.width as i64, canvas.height as i64);
    let th = Canvas::text_height(scale) as i64;
    let tw = |t: &str| Canvas::text_width(t, scale) as i64;
    let [l, r, t, b] = letters;
    canvas.text(4, h / 2 - th / 2, l, scale, color);
    canvas.text(w - 4 - tw(r), h / 2 - th / 2, r, scale, color);
    canvas.text(w / 2 - tw(t) / 2, 4, t, scale, color);
    canvas.text(w / 2 - tw(b) / 2, h - 4 - th, b, scale, color);
}

/// A scale bar of `length_mm` at the bottom-right corner, labelled (`"10 mm"`), for a
/// picture of `mm_per_pixel`. Returns its length in pixels.
pub fn draw_scale_bar(canvas: &mut Canvas, mm_per_pixel: f64, length_mm: f64, color: Rgb) -> usize {
    if mm_per_pixel.is_nan() || mm_per_pixel <= 0.0 || length_mm.is_nan() || length_mm <= 0.0 {
        return 0;
    }
    let px = (length_mm / mm_per_pixel).round() as usize;
    let (w, h) = (canvas.width as i64, canvas.height as i64);
    let x1 = w - 10;
    let x0 = x1 - px as i64;
    let y = h - 12;
    canvas.fill_rect(x0 + 1, y + 1, px, 3, crate::colors::BLACK);
    canvas.fill_rect(x0, y, px, 3, color);
    let label = format!("{} mm", length_mm);
    let tw = Canvas::text_width(&label, 1) as i64;
    canvas.text(x0 + px as i64 / 2 - tw / 2, y - 11, &label, 1, color);
    px
}

/// A greyscale oblique reformat of `vol` (trilinear; outside the volume black).
pub fn render_oblique<T: Scalar>(vol: &Volume<T>, view: &ObliqueView, window: Window) -> Canvas {
    let mut c = Canvas::new(view.width, view.height, [0, 0, 0]);
    let inv = match vol.affine().inverse() {
        Some(i) => i,
        None => return c,
    };
    for y in 0..view.height {
        for x in 0..view.width {
            let v = inv.apply(view.to_world(x as f64, y as f64));
            let inside = (0..3).all(|a| v[a] >= -0.5 && v[a] <= vol.dims[a] as f64 - 0.5);
            if inside {
                let g = window.grey(vol.sample_voxel_trilinear(v.map(|q| q.max(0.0)), 0.0));
                c.pixels[y * view.width + x] = [g, g, g];
            }
        }
    }
    c
}

/// A greyscale picture of one slice of `vol` (nearest voxel, `scale` pixels per voxel),
/// with the orientation letters at the edges, and its view for overlays.
pub fn render_slice<T: Scalar>(
    vol: &Volume<T>,
    plane: Plane,
    index: usize,
    window: Window,
    scale: usize,
) -> (Canvas, SliceView) {
    let (h, v, n) = plane.axes();
    let index = index.min(vol.dims[n].saturating_sub(1));
    let (right, down, letters) = plane.screen();
    let lin = vol.affine().linear();
    let col = |a: usize| [lin[0][a], lin[1][a], lin[2][a]];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let flip = [dot(col(h), right) < 0.0, dot(col(v), down) < 0.0];
    let view = SliceView { plane, index, scale: scale.max(1), dims: vol.dims, flip, affine: *vol.affine() };
    let (w, hgt) = view.size();
    let mut c = Canvas::new(w, hgt, [0, 0, 0]);
    for y in 0..hgt {
        for x in 0..w {
            let vox = view.pixel_to_voxel(x as f64, y as f64).map(|q| q.round().max(0.0) as usize);
            let vox = [0, 1, 2].map(|a| vox[a].min(vol.dims[a].saturating_sub(1)));
            let g = window.grey(vol.get(vox[0], vox[1], vox[2]).to_f64());
            c.pixels[y * w + x] = [g, g, g];
        }
    }
    let s = (scale / 2).clamp(1, 3);
    let th = Canvas::text_height(s) as i64;
    let [l, r, t, b] = letters;
    c.text(4, hgt as i64 / 2 - th / 2, l, s, [230, 230, 120]);
    c.text(w as i64 - 4 - Canvas::text_width(r, s) as i64, hgt as i64 / 2 - th / 2, r, s, [230, 230, 120]);
    c.text(w as i64 / 2 - Canvas::text_width(t, s) as i64 / 2, 4, t, s, [230, 230, 120]);
    c.text(w as i64 / 2 - Canvas::text_width(b, s) as i64 / 2, hgt as i64 - 4 - th, b, s, [230, 230, 120]);
    (c, view)
}

/// Outlines the non-zero region of `mask` (any grid, sampled at each pixel's world
/// position, nearest voxel) in `color`: a pixel is drawn when it is inside and one of its
/// four neighbours is not. Returns the number of pixels drawn.
pub fn outline_mask<T: Scalar>(canvas: &mut Canvas, view: &impl View, mask: &Volume<T>, color: Rgb) -> usize {
    let (w, h) = (canvas.width, canvas.height);
    let inside: Vec<bool> = (0..w * h)
        .map(|n| {
            let p = view.to_world((n % w) as f64, (n / w) as f64);
            mask.sample_nearest(p).is_some_and(|v| v.to_f64() != 0.0)
        })
        .collect();
    let mut drawn = 0;
    for y in 0..h {
        for x in 0..w {
            if !inside[y * w + x] {
                continue;
            }
            let edge = [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)].iter().any(|&(dx, dy)| {
                let (a, b) = (x as i64 + dx, y as i64 + dy);
                a < 0 || b < 0 || a >= w as i64 || b >= h as i64 || !inside[b as usize * w + a as usize]
            });
            if edge {
                canvas.set(x as i64, y as i64, color);
                drawn += 1;
            }
        }
    }
    drawn
}

/// Tints the non-zero region of `mask` (sampled at each pixel's world position, nearest
/// voxel) with `color` at opacity `alpha`. Returns the number of pixels tinted.
pub fn fill_mask<T: Scalar>(canvas: &mut Canvas, view: &impl View, mask: &Volume<T>, color: Rgb, alpha: f64) -> usize {
    let (w, h) = (canvas.width, canvas.height);
    let mut n = 0;
    for y in 0..h {
        for x in 0..w {
            let p = view.to_world(x as f64, y as f64);
            if mask.sample_nearest(p).is_some_and(|v| v.to_f64() != 0.0) {
                canvas.blend(x as i64, y as i64, color, alpha);
                n += 1;
            }
        }
    }
    n
}

/// Draws the cross-section of `surface` with the slice plane (the segments where its
/// triangles cross the plane), `colors[t]` per triangle or one colour for all. Returns
/// the number of segments drawn.
pub fn draw_section(canvas: &mut Canvas, view: &impl View, surface: &TriSurface, colors: &[Rgb], width: f64) -> usize {
    let (p0, n) = view.plane();
    let dist: Vec<f64> = surface
        .vertices
        .iter()
        .map(|v| (v[0] - p0[0]) * n[0] + (v[1] - p0[1]) * n[1] + (v[2] - p0[2]) * n[2])
        .collect();
    let mut count = 0;
    for (t, tri) in surface.triangles.iter().enumerate() {
        let d = tri.map(|v| dist[v as usize]);
        let mut pts = Vec::with_capacity(2);
        for e in 0..3 {
            let (a, b) = (e, (e + 1) % 3);
            if (d[a] < 0.0) != (d[b] < 0.0) {
                let s = d[a] / (d[a] - d[b]);
                let (pa, pb) = (surface.vertices[tri[a] as usize], surface.vertices[tri[b] as usize]);
                pts.push([0, 1, 2].map(|c| pa[c] + s * (pb[c] - pa[c])));
            }
        }
        if pts.len() == 2 {
            let (x0, y0) = view.to_pixel(pts[0]);
            let (x1, y1) = view.to_pixel(pts[1]);
            let c = if colors.len() == surface.triangles.len() {
                colors[t]
            } else {
                colors.first().copied().unwrap_or([255, 255, 0])
            };
            canvas.line(x0, y0, x1, y1, c, width);
            count += 1;
        }
    }
    count
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::Affine;

    #[test]
    fn axial_view_puts_patient_right_on_the_left_and_anterior_on_top() {
        // voxel i increases towards +x (patient left is −x in RAS), j towards +y (anterior)
        let v = Volume::from_fn([8, 6, 3], Affine::scaling([1.0, 1.0, 1.0]), |i, j, _| (10 * i + j) as f32);
        let (c, view) = render_slice(&v, Plane::Axial, 1, Window { width: 100.0, level: 50.0 }, 1);
        assert_eq!((c.width, c.height), (8, 6));
        assert_eq!(view.flip, [true, true]);
        // top-left pixel = largest x (patient right), largest y (anterior)
        assert_eq!(view.pixel_to_voxel(0.0, 0.0), [7.0, 5.0, 1.0]);
        let (x, y) = view.voxel_to_pixel([7.0, 5.0, 1.0]);
        assert!((x - 0.0).abs() < 1e-12 && (y - 0.0).abs() < 1e-12);
    }

    #[test]
    fn letters_follow_ras_and_name_oblique_directions() {
        assert_eq!(direction_letters([1.0, 0.0, 0.0]), "R");
        assert_eq!(direction_letters([-1.0, 0.0, 0.0]), "L");
        assert_eq!(direction_letters([0.0, -2.0, 0.0]), "P");
        assert_eq!(direction_letters([0.0, 0.0, 0.5]), "S");
        assert_eq!(direction_letters([-0.8, 0.6, 0.0]), "LA");
        assert_eq!(direction_letters([0.1, 0.0, -1.0]), "I");
        // the axis-aligned views carry the same letters as render_slice's pictures
        let v = ObliqueView::axis_aligned(Plane::Axial, [0.0; 3], 50.0, 100);
        assert_eq!(v.edge_letters(), ["R", "L", "A", "P"].map(String::from));
        let v = ObliqueView::axis_aligned(Plane::Coronal, [0.0; 3], 50.0, 100);
        assert_eq!(v.edge_letters(), ["R", "L", "S", "I"].map(String::from));
        let v = ObliqueView::axis_aligned(Plane::Sagittal, [0.0; 3], 50.0, 100);
        assert_eq!(v.edge_letters(), ["A", "P", "S", "I"].map(String::from));
        assert!((v.mm_per_pixel - 0.5).abs() < 1e-12);
    }

    #[test]
    fn scale_bar_has_the_length_it_says() {
        let mut c = Canvas::new(200, 100, [0, 0, 0]);
        let px = draw_scale_bar(&mut c, 0.25, 10.0, [255, 255, 255]);
        assert_eq!(px, 40);
        let row = c.height - 11;
        let lit = (0..c.width).filter(|&x| c.pixels[row * c.width + x] == [255, 255, 255]).count();
        assert_eq!(lit, 40);
    }

    #[test]
    fn outline_of_a_block_is_its_border() {
        let v = Volume::from_fn([10, 10, 1], Affine::IDENTITY, |i, j, _| {
            u8::from((3..7).contains(&i) && (3..7).contains(&j))
        });
        let (mut c, view) = render_slice(&v, Plane::Axial, 0, Window::CARDIAC, 1);
        let n = outline_mask(&mut c, &view, &v, [255, 0, 0]);
        assert_eq!(n, 12);
    }

    #[test]
    fn fill_tints_the_inside_only() {
        let v = Volume::from_fn([10, 10, 1], Affine::IDENTITY, |i, j, _| {
            u8::from((3..7).contains(&i) && (3..7).contains(&j))
        });
        let (mut c, view) = render_slice(&v, Plane::Axial, 0, Window { width: 2.0, level: 1.0 }, 1);
        let before = c.clone();
        assert_eq!(fill_mask(&mut c, &view, &v, [255, 0, 255], 0.5), 16);
        let changed = c.pixels.iter().zip(&before.pixels).filter(|(a, b)| a != b).count();
        assert_eq!(changed, 16);
    }

    #[test]
    fn section_of_a_triangle_crossing_the_plane_is_one_segment() {
        let v = Volume::filled([10, 10, 10], Affine::IDENTITY, 0f32);
        let (mut c, view) = render_slice(&v, Plane::Axial, 5, Window::CARDIAC, 2);
        let s = TriSurface::new(vec![[2.0, 2.0, 3.0], [7.0, 2.0, 7.0], [2.0, 7.0, 7.0]], vec![[0, 1, 2]]);
        assert_eq!(draw_section(&mut c, &view, &s, &[[255, 0, 0]], 1.0), 1);
        assert!(c.pixels.contains(&[255, 0, 0]));
    }
}
