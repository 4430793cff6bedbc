//! An RGB canvas with lines, rectangles, text and PNG output.

use crate::font::{glyph, GLYPH_H, GLYPH_W};
use crate::VizError;
use std::path::Path;

/// An 8-bit RGB colour.
pub type Rgb = [u8; 3];

/// Named colours used by the calcmesh pictures.
pub mod colors {
    use super::Rgb;
    /// Black.
    pub const BLACK: Rgb = [0, 0, 0];
    /// White.
    pub const WHITE: Rgb = [255, 255, 255];
    /// Calcification outline red.
    pub const RED: Rgb = [255, 40, 40];
    /// Yellow.
    pub const YELLOW: Rgb = [255, 220, 40];
    /// Cyan.
    pub const CYAN: Rgb = [40, 220, 255];
    /// Green.
    pub const GREEN: Rgb = [60, 220, 90];
    /// Dark grey background.
    pub const DARK: Rgb = [24, 24, 28];
    /// A colour per part index, distinct and readable on dark and light backgrounds.
    pub const PARTS: [Rgb; 8] = [
        [214, 96, 77],   // aorta: brick
        [67, 147, 195],  // leaflet 1: blue
        [90, 180, 100],  // leaflet 2: green
        [230, 180, 60],  // leaflet 3: amber
        [170, 110, 190], // LV: violet
        [120, 200, 200],
        [200, 200, 120],
        [160, 160, 160],
    ];
    /// Calcification.
    pub const CALCIUM: Rgb = [250, 250, 235];
}

/// A `width × height` RGB image, row-major from the top-left corner.
#[derive(Clone, Debug, PartialEq)]
pub struct Canvas {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Pixels, row-major, `width·height` entries.
    pub pixels: Vec<Rgb>,
}

impl Canvas {
    /// A canvas filled with `background`.
    pub fn new(width: usize, height: usize, background: Rgb) -> Canvas {
        Canvas { width, height, pixels: vec![background; width * height] }
    }

    /// The pixel at `(x, y)`, `None` outside.
    pub fn get(&self, x: i64, y: i64) -> Option<Rgb> {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return None;
        }
        Some(self.pixels[y as usize * self.width + x as usize])
    }

    /// Sets a pixel; coordinates outside the canvas are ignored.
    #[inline]
    pub fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && x < self.width as i64 && y < self.height as i64 {
            self.pixels[y as usize * self.width + x as usize] = c;
        }
    }

    /// Blends `c` over a pixel with opacity `alpha ∈ [0, 1]`.
    pub fn blend(&mut self, x: i64, y: i64, c: Rgb, alpha: f64) {
        if let Some(old) = self.get(x, y) {
            let a = alpha.clamp(0.0, 1.0);
            let mix = |o: u8, n: u8| ((1.0 - a) * o as f64 + a * n as f64).round() as u8;
            self.set(x, y, [mix(old[0], c[0]), mix(old[1], c[1]), mix(old[2], c[2])]);
        }
    }

    /// Fills the rectangle `[x, x+w) × [y, y+h)`.
    pub fn fill_rect(&mut self, x: i64, y: i64, w: usize, h: usize, c: Rgb) {
        for yy in y..y + h as i64 {
            for xx in x..x + w as i64 {
                self.set(xx, yy, c);
            }
        }
    }

    /// A line from `(x0, y0)` to `(x1, y1)` (pixel-centre coordinates, sub-pixel accurate
    /// endpoints), `width` pixels wide.
    pub fn line(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, c: Rgb, width: f64) {
        let len = ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt();
        let steps = (len * 2.0).ceil().max(1.0) as usize;
        let r = (width / 2.0).max(0.5);
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            let (x, y) = (x0 + t * (x1 - x0), y0 + t * (y1 - y0));
            let (xa, xb) = ((x - r + 0.5).floor() as i64, (x + r - 0.5).ceil() as i64);
            let (ya, yb) = ((y - r + 0.5).floor() as i64, (y + r - 0.5).ceil() as i64);
            for yy in ya..=yb {
                for xx in xa..=xb {
                    self.set(xx, yy, c);
                }
            }
        }
    }

    /// Width in pixels of `text` drawn at `scale`.
    pub fn text_width(text: &str, scale: usize) -> usize {
        let n = text.chars().count();
        if n == 0 {
            0
        } else {
            (n * (GLYPH_W + 1) - 1) * scale
        }
    }

    /// Height in pixels of a line of text at `scale`.
    pub fn text_height(scale: usize) -> usize {
        GLYPH_H * scale
    }

    /// Draws `text` with its top-left corner at `(x, y)`, each font pixel `scale × scale`,
    /// with a one-pixel dark shadow so it reads on any background (pictures of CT).
    pub fn text(&mut self, x: i64, y: i64, text: &str, scale: usize, c: Rgb) {
        self.glyphs(x + 1, y + 1, text, scale, colors::BLACK);
        self.glyphs(x, y, text, scale, c);
    }

    /// Draws `text` without a shadow (charts on a light background).
    pub fn text_plain(&mut self, x: i64, y: i64, text: &str, scale: usize, c: Rgb) {
        self.glyphs(x, y, text, scale, c);
    }

    fn glyphs(&mut self, x: i64, y: i64, text: &str, scale: usize, colour: Rgb) {
        let mut cx = x;
        for ch in text.chars() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..GLYPH_W {
                    if bits & (1 << (GLYPH_W - 1 - col)) != 0 {
                        self.fill_rect(cx + (col * scale) as i64, y + (row * scale) as i64, scale, scale, colour);
                    }
                }
            }
            cx += ((GLYPH_W + 1) * scale) as i64;
        }
    }

    /// Draws the outline of the rectangle `[x, x+w) × [y, y+h)`, one pixel wide.
    pub fn rect(&mut self, x: i64, y: i64, w: usize, h: usize, c: Rgb) {
        if w == 0 || h == 0 {
            return;
        }
        self.fill_rect(x, y, w, 1, c);
        self.fill_rect(x, y + h as i64 - 1, w, 1, c);
        self.fill_rect(x, y, 1, h, c);
        self.fill_rect(x + w as i64 - 1, y, 1, h, c);
    }

    /// A filled disc of `radius` pixels centred at `(x, y)`.
    pub fn disc(&mut self, x: f64, y: f64, radius: f64, c: Rgb) {
        let r = radius.max(0.5);
        for yy in (y - r).floor() as i64..=(y + r).ceil() as i64 {
            for xx in (x - r).floor() as i64..=(x + r).ceil() as i64 {
                if (xx as f64 - x).powi(2) + (yy as f64 - y).powi(2) <= r * r {
                    self.set(xx, yy, c);
                }
            }
        }
    }

    /// Copies `other` with its top-left corner at `(x, y)`.
    pub fn blit(&mut self, other: &Canvas, x: i64, y: i64) {
        for yy in 0..other.height {
            for xx in 0..other.width {
                self.set(x + xx as i64, y + yy as i64, other.pixels[yy * other.width + xx]);
            }
        }
    }

    /// Box-filter downsampling by an integer factor (anti-aliasing of supersampled renders).
    pub fn downsample(&self, factor: usize) -> Canvas {
        let f = factor.max(1);
        let (w, h) = (self.width / f, self.height / f);
        let mut out = Canvas::new(w, h, colors::BLACK);
        for y in 0..h {
            for x in 0..w {
                let mut acc = [0u32; 3];
                for dy in 0..f {
                    for dx in 0..f {
                        let p = self.pixels[(y * f + dy) * self.width + x * f + dx];
                        for c in 0..3 {
                            acc[c] += p[c] as u32;
                        }
                    }
                }
                let n = (f * f) as u32;
                out.pixels[y * w + x] = acc.map(|a| ((a + n / 2) / n) as u8);
            }
        }
        out
    }

    /// The image as PNG bytes (8-bit RGB).
    pub fn encode_png(&self) -> Result<Vec<u8>, VizError> {
        if self.width == 0 || self.height == 0 {
            return Err(VizError::Empty { width: self.width, height: self.height });
        }
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width as u32, self.height as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().map_err(|e| VizError::Png(e.to_string()))?;
            let data: Vec<u8> = self.pixels.iter().flatten().copied().collect();
            w.write_image_data(&data).map_err(|e| VizError::Png(e.to_string()))?;
        }
        Ok(out)
    }

    /// Writes the image as a PNG file (atomically).
    pub fn save_png(&self, path: &Path) -> Result<(), VizError> {
        let bytes = self.encode_png()?;
        calcmesh_io::atomic::write_atomic(path, |w| w.write_all(&bytes))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trips_size_and_pixels() {
        let mut c = Canvas::new(7, 5, colors::DARK);
        c.set(3, 2, colors::RED);
        let bytes = c.encode_png().unwrap();
        let dec = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (7, 5));
        assert_eq!(&buf[(2 * 7 + 3) * 3..(2 * 7 + 3) * 3 + 3], &colors::RED);
        assert_eq!(&buf[0..3], &colors::DARK);
    }

    #[test]
    fn text_draws_inside_its_box_only() {
        let mut c = Canvas::new(40, 12, colors::BLACK);
        c.text(1, 1, "A1", 1, colors::WHITE);
        let w = Canvas::text_width("A1", 1);
        assert_eq!(w, 11);
        let lit: Vec<(usize, usize)> = (0..12)
            .flat_map(|y| (0..40).map(move |x| (x, y)))
            .filter(|&(x, y)| c.pixels[y * 40 + x] == colors::WHITE)
            .collect();
        assert!(!lit.is_empty());
        assert!(lit.iter().all(|&(x, y)| (1..1 + w).contains(&x) && (1..8).contains(&y)));
    }

    #[test]
    fn empty_canvas_is_refused() {
        assert!(matches!(Canvas::new(0, 3, colors::BLACK).encode_png(), Err(VizError::Empty { .. })));
    }
}
