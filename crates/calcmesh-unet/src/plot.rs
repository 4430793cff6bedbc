//! The loss curve as a small PNG chart (calcmesh-viz canvas and bitmap font).

use calcmesh_viz::chart::{nice_ticks, tick_label};
use calcmesh_viz::Canvas;

const PAPER: [u8; 3] = [255, 255, 255];
const INK: [u8; 3] = [30, 30, 30];
const GRID: [u8; 3] = [225, 225, 225];
const TRAIN: [u8; 3] = [40, 90, 200];
const VAL: [u8; 3] = [220, 90, 30];

/// Training (blue) and validation (orange) loss against the epoch, 640 × 400 pixels.
pub fn loss_plot(train: &[(f64, f64)], val: &[(f64, f64)]) -> Canvas {
    let (w, h) = (640usize, 400usize);
    let mut c = Canvas::new(w, h, PAPER);
    c.text_plain(10, 8, "loss per epoch", 2, INK);
    let all: Vec<(f64, f64)> =
        train.iter().chain(val).copied().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
    if all.is_empty() {
        c.text_plain(10, 40, "no epochs yet", 1, INK);
        return c;
    }
    let (x0, x1) = (
        all.iter().map(|p| p.0).fold(f64::INFINITY, f64::min),
        all.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max),
    );
    let (mut y0, mut y1) = (
        all.iter().map(|p| p.1).fold(f64::INFINITY, f64::min),
        all.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max),
    );
    let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
    if y1 <= y0 {
        y0 -= 0.5;
        y1 += 0.5;
    }
    let pad = 0.05 * (y1 - y0);
    let (y0, y1) = (y0 - pad, y1 + pad);
    let (left, right, top, bottom) = (70i64, 20i64, 44i64, 40i64);
    let (pw, ph) = ((w as i64 - left - right) as f64, (h as i64 - top - bottom) as f64);
    let xp = |x: f64| left as f64 + (x - x0) / (x1 - x0) * pw;
    let yp = |y: f64| top as f64 + (1.0 - (y - y0) / (y1 - y0)) * ph;
    let yt = nice_ticks(y0, y1, 5);
    let ystep = if yt.len() > 1 { yt[1] - yt[0] } else { 1.0 };
    for &v in &yt {
        let y = yp(v).round() as i64;
        c.fill_rect(left, y, pw as usize, 1, GRID);
        let l = tick_label(v, ystep);
        c.text_plain(left - 6 - Canvas::text_width(&l, 1) as i64, y - 3, &l, 1, INK);
    }
    let xt = nice_ticks(x0, x1, 6);
    let xstep = if xt.len() > 1 { xt[1] - xt[0] } else { 1.0 };
    for &v in &xt {
        let x = xp(v).round() as i64;
        c.fill_rect(x, top, 1, ph as usize, GRID);
        let l = tick_label(v, xstep.max(1.0));
        c.text_plain(x - Canvas::text_width(&l, 1) as i64 / 2, top + ph as i64 + 6, &l, 1, INK);
    }
    c.rect(left, top, pw as usize, ph as usize, INK);
    c.text_plain(left + pw as i64 / 2 - 15, h as i64 - 16, "epoch", 1, INK);
    for (series, colour) in [(train, TRAIN), (val, VAL)] {
        for p in series.windows(2) {
            c.line(xp(p[0].0), yp(p[0].1), xp(p[1].0), yp(p[1].1), colour, 2.0);
        }
        for p in series {
            c.disc(xp(p.0), yp(p.1), 2.5, colour);
        }
    }
    c.fill_rect(w as i64 - 200, 12, 14, 3, TRAIN);
    c.text_plain(w as i64 - 180, 8, "train", 1, INK);
    c.fill_rect(w as i64 - 120, 12, 14, 3, VAL);
    c.text_plain(w as i64 - 100, 8, "validation", 1, INK);
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plot_draws_both_series() {
        let c = loss_plot(&[(1.0, 0.9), (2.0, 0.5), (3.0, 0.3)], &[(1.0, 0.95), (3.0, 0.4)]);
        assert_eq!((c.width, c.height), (640, 400));
        assert!(c.pixels.contains(&TRAIN) && c.pixels.contains(&VAL));
        let empty = loss_plot(&[], &[]);
        assert!(!empty.pixels.contains(&TRAIN));
    }
}
