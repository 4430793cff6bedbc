//! A small z-buffered triangle rasterizer with Lambert shading and depth-tested edge
//! lines, for pictures of meshes.

use crate::canvas::{Canvas, Rgb};
use calcmesh_mesh::vec3::{cross, dot};

/// An orthographic camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// The point at the picture's centre, mm.
    pub target: [f64; 3],
    /// Viewing direction (from the eye into the scene), unit.
    pub forward: [f64; 3],
    /// Screen-up direction, unit and perpendicular to `forward`.
    pub up: [f64; 3],
    /// Half the picture height in world units (mm).
    pub half_height: f64,
}

fn normalize(a: [f64; 3]) -> [f64; 3] {
    let l = dot(a, a).sqrt();
    if l > 0.0 {
        a.map(|x| x / l)
    } else {
        a
    }
}

impl Camera {
    /// A camera looking along `forward` at `target`, `up` made perpendicular, framing a
    /// sphere of `radius` mm.
    pub fn looking_at(target: [f64; 3], forward: [f64; 3], up: [f64; 3], radius: f64) -> Camera {
        let f = normalize(forward);
        let u = normalize([0, 1, 2].map(|a| up[a] - dot(up, f) * f[a]));
        Camera { target, forward: f, up: u, half_height: radius }
    }

    /// A camera framing points (their bounding sphere, with 5 % margin).
    pub fn framing(points: &[[f64; 3]], forward: [f64; 3], up: [f64; 3]) -> Camera {
        let n = points.len().max(1) as f64;
        let mut c = [0.0; 3];
        for p in points {
            for a in 0..3 {
                c[a] += p[a] / n;
            }
        }
        let r = points
            .iter()
            .map(|p| dot([p[0] - c[0], p[1] - c[1], p[2] - c[2]], [p[0] - c[0], p[1] - c[1], p[2] - c[2]]).sqrt())
            .fold(1e-6, f64::max);
        Camera::looking_at(c, forward, up, 1.05 * r)
    }

    /// Screen-right direction.
    pub fn right(&self) -> [f64; 3] {
        cross(self.forward, self.up)
    }

    /// `(x, y, depth)` of a world point in a `w × h` picture; depth grows away from the eye.
    pub fn project(&self, p: [f64; 3], w: usize, h: usize) -> [f64; 3] {
        let d = [p[0] - self.target[0], p[1] - self.target[1], p[2] - self.target[2]];
        let s = h as f64 / (2.0 * self.half_height);
        [w as f64 / 2.0 + dot(d, self.right()) * s, h as f64 / 2.0 - dot(d, self.up) * s, dot(d, self.forward)]
    }
}

/// What to draw: coloured triangles, dark edge lines (e.g. element edges) and marked
/// points (e.g. contact nodes).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Scene {
    /// Triangles, world coordinates.
    pub triangles: Vec<[[f64; 3]; 3]>,
    /// One colour per triangle.
    pub colors: Vec<Rgb>,
    /// Line segments drawn over the shading where visible.
    pub edges: Vec<[[f64; 3]; 2]>,
    /// Colour of the edge lines.
    pub edge_color: Rgb,
    /// Points drawn as discs over the shading where visible (depth-tested like edges).
    pub points: Vec<[f64; 3]>,
    /// Colour of the points.
    pub point_color: Rgb,
    /// Radius of the point discs in output pixels (0 draws nothing).
    pub point_radius: f64,
}

/// How far, in pixels, [`row_span`] reaches past the triangle. A pixel centre that far
/// outside a well-shaped triangle ([`WELL_SHAPED`]) has an edge function of at least
/// 10⁻⁵ px², against a rounding of the inside test below 10⁻⁸ px² on canvases up to 10⁴
/// pixels: skipping it changes no pixel.
const SPAN_SLACK: f64 = 0.01;

/// An edge flatter than this (pixels) counts in [`row_span`] with both its ends.
const FLAT_EDGE: f64 = 1e-3;

/// Twice a triangle's area over its bounding box's squared diagonal, below which the
/// triangle is filled over its whole bounding box, as before [`row_span`]: a nearly
/// degenerate triangle's inside test is rounding noise (it can take pixel centres past its
/// ends), which only the old loop reproduces.
const WELL_SHAPED: f64 = 1e-4;

/// The x extent of the projected triangle `p` on the row `y` (a superset: every edge
/// within [`SPAN_SLACK`] of the row counts, an edge flatter than [`FLAT_EDGE`] with both
/// its ends), or `None` when the row misses it.
fn row_span(p: &[[f64; 3]; 3], y: f64) -> Option<(f64, f64)> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (a, b) in [(p[0], p[1]), (p[1], p[2]), (p[2], p[0])] {
        if y < a[1].min(b[1]) - SPAN_SLACK || y > a[1].max(b[1]) + SPAN_SLACK {
            continue;
        }
        let dy = b[1] - a[1];
        let xs = if dy.abs() < FLAT_EDGE {
            [a[0], b[0]]
        } else {
            let x = a[0] + ((y - a[1]) / dy).clamp(0.0, 1.0) * (b[0] - a[0]);
            [x, x]
        };
        for x in xs {
            lo = lo.min(x);
            hi = hi.max(x);
        }
    }
    (lo <= hi).then_some((lo, hi))
}

/// Fills the projected triangle `p` (twice its signed area `area`, not ~0) with `col`
/// where it is nearer than `depth`, on a `w` × `h` canvas: the pixels whose centres pass
/// the barycentric inside test, tested over its bounding box, or with `spans` over each
/// row's [`row_span`] where the triangle is well shaped (the same pixels, fewer tests).
#[allow(clippy::too_many_arguments)]
fn fill_triangle(
    p: &[[f64; 3]; 3],
    area: f64,
    col: Rgb,
    pixels: &mut [Rgb],
    depth: &mut [f64],
    w: usize,
    h: usize,
    spans: bool,
) {
    let (fxmin, fxmax) = (
        p.iter().map(|q| q[0]).fold(f64::INFINITY, f64::min),
        p.iter().map(|q| q[0]).fold(f64::NEG_INFINITY, f64::max),
    );
    let (fymin, fymax) = (
        p.iter().map(|q| q[1]).fold(f64::INFINITY, f64::min),
        p.iter().map(|q| q[1]).fold(f64::NEG_INFINITY, f64::max),
    );
    let xmin = fxmin.floor().max(0.0) as usize;
    let xmax = (fxmax.ceil() as i64).min(w as i64 - 1);
    let ymin = fymin.floor().max(0.0) as usize;
    let ymax = (fymax.ceil() as i64).min(h as i64 - 1);
    if xmax < 0 || ymax < 0 {
        return;
    }
    let spans = spans && area.abs() >= WELL_SHAPED * ((fxmax - fxmin).powi(2) + (fymax - fymin).powi(2));
    for y in ymin..=ymax as usize {
        let (x0, x1) = if spans {
            // only the pixels whose centres lie on the row's span of the triangle (and a
            // hair either side) can pass the inside test below
            let Some((xl, xr)) = row_span(p, y as f64 + 0.5) else { continue };
            (
                ((xl - 0.5 - SPAN_SLACK).floor() as i64).max(xmin as i64),
                ((xr - 0.5 + SPAN_SLACK).ceil() as i64).min(xmax),
            )
        } else {
            (xmin as i64, xmax)
        };
        if x1 < x0 {
            continue;
        }
        for x in x0 as usize..=x1 as usize {
            let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
            let w0 = ((p[1][0] - px) * (p[2][1] - py) - (p[2][0] - px) * (p[1][1] - py)) / area;
            let w1 = ((p[2][0] - px) * (p[0][1] - py) - (p[0][0] - px) * (p[2][1] - py)) / area;
            let w2 = 1.0 - w0 - w1;
            if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                continue;
            }
            let z = w0 * p[0][2] + w1 * p[1][2] + w2 * p[2][2];
            let k = y * w + x;
            if z < depth[k] {
                depth[k] = z;
                pixels[k] = col;
            }
        }
    }
}

/// Renders a scene: z-buffer, two-sided Lambert shading from a light near the eye,
/// `supersample`² samples per pixel (box-filtered), edge lines depth-tested with a
/// small bias. The same as [`Frame::new`], [`Frame::fill`] with the scene's triangles and
/// [`Frame::finish`].
pub fn render(
    scene: &Scene,
    camera: &Camera,
    width: usize,
    height: usize,
    background: Rgb,
    supersample: usize,
) -> Canvas {
    let mut frame = Frame::new(camera, width, height, background, supersample);
    frame.fill(&scene.triangles, &scene.colors);
    frame.finish(scene)
}

/// A [`render`] in progress: the supersampled canvas and its depth buffer with the
/// triangles filled so far. Triangles are filled in order (a later one wins only where it
/// is strictly nearer), so a frame cloned after some triangles draws any scene that begins
/// with them exactly as [`render`] would.
#[derive(Clone, Debug)]
pub struct Frame {
    canvas: Canvas,
    depth: Vec<f64>,
    camera: Camera,
    supersample: usize,
    light: [f64; 3],
}

impl Frame {
    /// An empty frame: `background` everywhere, nothing drawn.
    pub fn new(camera: &Camera, width: usize, height: usize, background: Rgb, supersample: usize) -> Frame {
        let ss = supersample.max(1);
        let (w, h) = (width * ss, height * ss);
        let light = normalize([
            -camera.forward[0] + 0.35 * camera.up[0] - 0.25 * camera.right()[0],
            -camera.forward[1] + 0.35 * camera.up[1] - 0.25 * camera.right()[1],
            -camera.forward[2] + 0.35 * camera.up[2] - 0.25 * camera.right()[2],
        ]);
        Frame {
            canvas: Canvas::new(w, h, background),
            depth: vec![f64::INFINITY; w * h],
            camera: *camera,
            supersample: ss,
            light,
        }
    }

    /// The camera the frame is drawn with.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// Fills `triangles` in order, triangle `t` shaded from `colors[t]` (light grey where
    /// `colors` is shorter).
    pub fn fill(&mut self, triangles: &[[[f64; 3]; 3]], colors: &[Rgb]) {
        let (w, h) = (self.canvas.width, self.canvas.height);
        for (t, tri) in triangles.iter().enumerate() {
            let p = tri.map(|v| self.camera.project(v, w, h));
            let n = normalize(cross(
                [tri[1][0] - tri[0][0], tri[1][1] - tri[0][1], tri[1][2] - tri[0][2]],
                [tri[2][0] - tri[0][0], tri[2][1] - tri[0][1], tri[2][2] - tri[0][2]],
            ));
            let lambert = dot(n, self.light).abs();
            let shade = 0.22 + 0.78 * lambert;
            let base = colors.get(t).copied().unwrap_or([200, 200, 200]);
            let col = base.map(|c| (c as f64 * shade).round().min(255.0) as u8);
            let area = (p[1][0] - p[0][0]) * (p[2][1] - p[0][1]) - (p[2][0] - p[0][0]) * (p[1][1] - p[0][1]);
            if area.abs() < 1e-12 {
                continue;
            }
            fill_triangle(&p, area, col, &mut self.canvas.pixels, &mut self.depth, w, h, true);
        }
    }

    /// Draws `scene`'s edges and points over the filled triangles (its triangles are not
    /// drawn: [`Frame::fill`] them first) and box-filters the samples down to the picture.
    pub fn finish(mut self, scene: &Scene) -> Canvas {
        let (w, h, camera) = (self.canvas.width, self.canvas.height, self.camera);
        let (canvas, depth) = (&mut self.canvas, &self.depth);
        // edges: sample along each segment, draw where not hidden
        let bias = 0.02 * camera.half_height;
        for e in &scene.edges {
            let a = camera.project(e[0], w, h);
            let b = camera.project(e[1], w, h);
            let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
            let steps = (len * 1.5).ceil().max(1.0) as usize;
            for s in 0..=steps {
                let t = s as f64 / steps as f64;
                let (x, y, z) = (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2]));
                let (xi, yi) = (x.floor() as i64, y.floor() as i64);
                if xi < 0 || yi < 0 || xi >= w as i64 || yi >= h as i64 {
                    continue;
                }
                let k = yi as usize * w + xi as usize;
                if z <= depth[k] + bias {
                    let old = canvas.pixels[k];
                    canvas.pixels[k] = [0, 1, 2].map(|c| ((old[c] as u16 + 2 * scene.edge_color[c] as u16) / 3) as u8);
                }
            }
        }
        if scene.point_radius > 0.0 {
            for &q in &scene.points {
                let p = camera.project(q, w, h);
                let (xi, yi) = (p[0].floor() as i64, p[1].floor() as i64);
                if xi < 0 || yi < 0 || xi >= w as i64 || yi >= h as i64 {
                    continue;
                }
                if p[2] <= depth[yi as usize * w + xi as usize] + bias {
                    canvas.disc(p[0], p[1], scene.point_radius * self.supersample as f64, scene.point_color);
                }
            }
        }
        self.canvas.downsample(self.supersample)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Random triangles on a wide and a tall canvas (coordinates up to 4096 px, where the
    /// inside test rounds most): well-shaped ones of every size, slivers, and nearly or
    /// exactly collinear ones along pixel-centre lines (a face seen edge-on), filled with
    /// row spans and over the bounding box: the same pixels and depths.
    #[test]
    fn a_frame_filled_in_two_parts_and_cloned_between_draws_what_render_draws() {
        let mut rng = calcmesh_mesh::rng::SplitMix64(7);
        let mut u = move || rng.uniform() * 20.0 - 10.0;
        let mut scene =
            Scene { edge_color: [10, 20, 30], point_color: [250, 0, 0], point_radius: 1.5, ..Default::default() };
        for t in 0..400 {
            let c = [u(), u(), u()];
            scene.triangles.push(std::array::from_fn(|_| [c[0] + 0.3 * u(), c[1] + 0.3 * u(), c[2] + 0.3 * u()]));
            scene.colors.push([(t % 200) as u8 + 40, 90, 200 - (t % 150) as u8]);
            scene.edges.push([[u(), u(), u()], [u(), u(), u()]]);
            scene.points.push([u(), u(), u()]);
        }
        let cam = Camera::looking_at([0.0; 3], [0.3, -1.0, 0.2], [0.0, 0.0, 1.0], 12.0);
        let whole = render(&scene, &cam, 90, 70, [236, 236, 240], 2);
        let mut frame = Frame::new(&cam, 90, 70, [236, 236, 240], 2);
        frame.fill(&scene.triangles[..150], &scene.colors[..150]);
        let kept = frame.clone();
        frame.fill(&scene.triangles[150..], &scene.colors[150..]);
        assert!(frame.finish(&scene) == whole, "two parts differ from one render");
        let mut again = kept;
        again.fill(&scene.triangles[150..], &scene.colors[150..]);
        assert!(again.finish(&scene) == whole, "the clone differs");
        assert!(whole.pixels.iter().filter(|p| **p != [236, 236, 240]).count() > 1000, "little was drawn");
    }

    #[test]
    fn row_spans_fill_exactly_the_pixels_the_bounding_box_loop_fills() {
        let mut rng = calcmesh_mesh::rng::SplitMix64(0x9e37_79b9_7f4a_7c15);
        let mut uniform = move || rng.uniform();
        for (w, h) in [(4096usize, 64usize), (64, 4096)] {
            let (mut pa, mut pb) = (vec![[0u8; 3]; w * h], vec![[0u8; 3]; w * h]);
            let (mut da, mut db) = (vec![f64::INFINITY; w * h], vec![f64::INFINITY; w * h]);
            let mut filled = 0;
            for t in 0..20_000 {
                let base = [uniform() * w as f64, uniform() * h as f64];
                let size = [0.5, 3.0, 20.0, 200.0][t % 4] * (0.2 + uniform());
                let mut q = [[0.0; 3]; 3];
                match t % 3 {
                    0 => {
                        for c in &mut q {
                            *c = [base[0] + size * uniform(), base[1] + size * uniform(), uniform()];
                        }
                    }
                    _ => {
                        // along a diagonal, horizontal or vertical line through pixel centres
                        let dir = [[1.0, 1.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.37]][t % 4];
                        let o = [base[0].floor() + 0.5, base[1].floor() + 0.5];
                        let off = if t % 3 == 1 { 0.0 } else { 1e-9 * 10f64.powf(6.0 * uniform()) };
                        for (k, c) in q.iter_mut().enumerate() {
                            let s = size * uniform();
                            let side = if k == 1 { off } else { 0.0 };
                            *c = [o[0] + s * dir[0] - side * dir[1], o[1] + s * dir[1] + side * dir[0], uniform()];
                        }
                    }
                }
                let area = (q[1][0] - q[0][0]) * (q[2][1] - q[0][1]) - (q[2][0] - q[0][0]) * (q[1][1] - q[0][1]);
                if area.abs() < 1e-12 {
                    continue;
                }
                let col = [(t % 251) as u8, (t / 251 % 251) as u8, 7];
                fill_triangle(&q, area, col, &mut pa, &mut da, w, h, true);
                fill_triangle(&q, area, col, &mut pb, &mut db, w, h, false);
                filled += 1;
            }
            assert!(filled > 12_000, "{filled} triangles drawn");
            assert!(pa == pb && da == db, "the row spans changed a pixel on the {w} x {h} canvas");
            assert!(pa.iter().filter(|c| **c != [0, 0, 0]).count() > w * h / 4, "the canvas is mostly drawn on");
        }
    }

    #[test]
    fn nearer_triangle_hides_the_farther_one() {
        let cam = Camera::looking_at([0.0; 3], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0], 2.0);
        let quad = |z: f64| [[-1.0, -1.0, z], [1.0, -1.0, z], [0.0, 1.0, z]];
        for order in [[0, 1], [1, 0]] {
            let tris = [quad(0.0), quad(1.0)];
            let cols = [[255, 0, 0], [0, 0, 255]];
            let scene = Scene {
                triangles: order.iter().map(|&i| tris[i]).collect(),
                colors: order.iter().map(|&i| cols[i]).collect(),
                ..Default::default()
            };
            let c = render(&scene, &cam, 40, 40, [0, 0, 0], 1);
            let centre = c.pixels[20 * 40 + 20];
            // the eye looks along −z, so the triangle at z = 1 is nearer: blue wins
            assert!(centre[2] > 100 && centre[0] == 0, "{centre:?}");
        }
    }

    #[test]
    fn points_are_drawn_in_front_and_hidden_behind() {
        let cam = Camera::looking_at([0.0; 3], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0], 2.0);
        let tri = [[-2.0, -2.0, 0.0], [2.0, -2.0, 0.0], [0.0, 2.0, 0.0]];
        for (z, visible) in [(0.5, true), (-0.5, false)] {
            let scene = Scene {
                triangles: vec![tri],
                colors: vec![[0, 0, 255]],
                points: vec![[0.0, 0.0, z]],
                point_color: [255, 0, 0],
                point_radius: 3.0,
                ..Default::default()
            };
            let c = render(&scene, &cam, 40, 40, [0, 0, 0], 2);
            let centre = c.pixels[20 * 40 + 20];
            assert_eq!(centre[0] == 255, visible, "point at z = {z}: {centre:?}");
        }
    }

    #[test]
    fn projection_centres_the_target() {
        let cam = Camera::looking_at([1.0, 2.0, 3.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], 10.0);
        let p = cam.project([1.0, 2.0, 3.0], 100, 80);
        assert_eq!((p[0], p[1]), (50.0, 40.0));
        let up = cam.project([1.0, 2.0, 8.0], 100, 80);
        assert!(up[1] < 40.0);
    }
}
