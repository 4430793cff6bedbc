//! Charts for reports: histograms (e.g. element quality) and horizontal bar charts
//! (e.g. stage timings), drawn on a light background with the built-in font, with axes,
//! tick labels, a title and a legend.

use crate::canvas::{Canvas, Rgb};

/// Text colour of charts.
const INK: Rgb = [35, 35, 40];
/// Axis and grid colours.
const AXIS: Rgb = [90, 90, 96];
const GRID: Rgb = [226, 226, 230];
/// Chart background.
pub const PAPER: Rgb = [255, 255, 255];

/// One data series of a histogram.
#[derive(Clone, Debug)]
pub struct Series<'a> {
    /// Legend label.
    pub label: String,
    /// The values (NaN values are ignored).
    pub values: &'a [f64],
    /// Bar colour.
    pub color: Rgb,
}

/// A vertical reference line drawn over a histogram (e.g. a quality threshold).
#[derive(Clone, Debug)]
pub struct Marker {
    /// Position on the x axis.
    pub x: f64,
    /// Label drawn next to the line.
    pub label: String,
    /// Line colour.
    pub color: Rgb,
}

/// A histogram: bins of equal width over `range`, counts on the y axis.
#[derive(Clone, Debug)]
pub struct Histogram<'a> {
    /// Title at the top.
    pub title: String,
    /// Label of the x axis (with its unit).
    pub x_label: String,
    /// `[lo, hi]` of the x axis; values outside are counted in the note under the title.
    pub range: [f64; 2],
    /// Number of bins.
    pub bins: usize,
    /// The series, drawn in order (later ones blended over earlier ones).
    pub series: Vec<Series<'a>>,
    /// Reference lines.
    pub markers: Vec<Marker>,
    /// Picture width, pixels.
    pub width: usize,
    /// Picture height, pixels.
    pub height: usize,
}

/// Bin counts of `values` over `[lo, hi]` in `bins` equal bins (the last bin includes
/// `hi`), and the number of values below and above the range. NaNs are skipped.
pub fn bin_counts(values: &[f64], lo: f64, hi: f64, bins: usize) -> (Vec<usize>, usize, usize) {
    let n = bins.max(1);
    let mut counts = vec![0usize; n];
    let (mut below, mut above) = (0, 0);
    let w = (hi - lo) / n as f64;
    for &v in values {
        if v.is_nan() {
            continue;
        }
        if v < lo {
            below += 1;
        } else if v > hi {
            above += 1;
        } else {
            let b = if w > 0.0 { ((v - lo) / w).floor() as usize } else { 0 };
            counts[b.min(n - 1)] += 1;
        }
    }
    (counts, below, above)
}

/// "Nice" tick positions (steps of 1, 2 or 5 × 10^k) covering `[lo, hi]` with about
/// `target` ticks.
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if hi <= lo || !lo.is_finite() || !hi.is_finite() {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

/// A tick label: as many decimals as the tick step needs.
pub fn tick_label(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 { 0 } else { (-step.log10().floor()) as usize };
    let s = format!("{v:.decimals$}");
    if s.starts_with('-') && s[1..].chars().all(|c| c == '0' || c == '.') {
        s[1..].to_string()
    } else {
        s
    }
}

fn text_w(t: &str) -> i64 {
    Canvas::text_width(t, 1) as i64
}

/// Draws a histogram.
pub fn histogram(h: &Histogram<'_>) -> Canvas {
    let (w, hh) = (h.width.max(160), h.height.max(120));
    let mut c = Canvas::new(w, hh, PAPER);
    let [lo, hi] = h.range;
    let binned: Vec<(Vec<usize>, usize, usize)> =
        h.series.iter().map(|s| bin_counts(s.values, lo, hi, h.bins)).collect();
    let ymax = binned.iter().flat_map(|b| b.0.iter().copied()).max().unwrap_or(0).max(1);
    let yticks = nice_ticks(0.0, ymax as f64 * 1.05, 4);
    let ytop = yticks.last().copied().unwrap_or(1.0).max(ymax as f64);
    let ylabels: Vec<String> = yticks.iter().map(|&v| tick_label(v, 1.0)).collect();
    let left = 12 + ylabels.iter().map(|l| text_w(l)).max().unwrap_or(6);
    let (top, right, bottom) = (44i64, 12i64, 34i64);
    let (pw, ph) = (w as i64 - left - right, hh as i64 - top - bottom);
    c.text_plain(8, 6, &h.title, 2, INK);
    // note: counts outside the range
    let outside: Vec<String> = h
        .series
        .iter()
        .zip(&binned)
        .filter(|(_, b)| b.1 + b.2 > 0)
        .map(|(s, b)| format!("{}: {} below, {} above the axis", s.label, b.1, b.2))
        .collect();
    if !outside.is_empty() {
        c.text_plain(8, 26, &outside.join("; "), 1, [150, 60, 40]);
    }
    let xpix = |x: f64| left as f64 + (x - lo) / (hi - lo) * pw as f64;
    let ypix = |y: f64| (top + ph) as f64 - y / ytop * ph as f64;
    for (&v, l) in yticks.iter().zip(&ylabels) {
        let y = ypix(v).round() as i64;
        c.fill_rect(left, y, pw as usize, 1, GRID);
        c.text_plain(left - 6 - text_w(l), y - 3, l, 1, INK);
    }
    let nb = h.bins.max(1);
    for (s, (counts, _, _)) in h.series.iter().zip(&binned) {
        for (b, &n) in counts.iter().enumerate() {
            if n == 0 {
                continue;
            }
            let x0 = xpix(lo + (hi - lo) * b as f64 / nb as f64).round() as i64;
            let x1 = xpix(lo + (hi - lo) * (b + 1) as f64 / nb as f64).round() as i64;
            let y0 = ypix(n as f64).round() as i64;
            for y in y0..top + ph {
                for x in x0..x1.max(x0 + 1) {
                    c.blend(x, y, s.color, 0.78);
                }
            }
            // a darker cap so adjacent bars stay distinguishable
            let cap = s.color.map(|v| (v as f64 * 0.6) as u8);
            c.fill_rect(x0, y0, (x1 - x0).max(1) as usize, 1, cap);
        }
    }
    // axes
    c.fill_rect(left, top, 1, ph as usize + 1, AXIS);
    c.fill_rect(left, top + ph, pw as usize + 1, 1, AXIS);
    let xt = nice_ticks(lo, hi, 6);
    let step = if xt.len() > 1 { xt[1] - xt[0] } else { (hi - lo).abs().max(1e-12) };
    for &v in &xt {
        let x = xpix(v).round() as i64;
        c.fill_rect(x, top + ph, 1, 4, AXIS);
        let l = tick_label(v, step);
        c.text_plain(x - text_w(&l) / 2, top + ph + 7, &l, 1, INK);
    }
    c.text_plain(left + pw / 2 - text_w(&h.x_label) / 2, hh as i64 - 12, &h.x_label, 1, INK);
    c.text_plain(left - text_w("count") / 2, top - 11, "count", 1, INK);
    for m in &h.markers {
        if m.x < lo || m.x > hi {
            continue;
        }
        let x = xpix(m.x).round() as i64;
        let mut y = top;
        while y < top + ph {
            c.fill_rect(x, y, 1, 4.min((top + ph - y) as usize), m.color);
            y += 7;
        }
        let tw = text_w(&m.label);
        let tx = if x + 4 + tw < left + pw { x + 4 } else { x - 4 - tw };
        c.fill_rect(tx - 2, top, (tw + 4) as usize, 11, PAPER);
        c.text_plain(tx, top + 2, &m.label, 1, m.color);
    }
    // legend, top right
    let mut lx = w as i64 - right;
    for s in h.series.iter().rev() {
        lx -= text_w(&s.label) + 16;
        c.fill_rect(lx, top - 12, 9, 9, s.color);
        c.text_plain(lx + 12, top - 11, &s.label, 1, INK);
        lx -= 8;
    }
    c
}

/// One bar of a [`bar_chart`].
#[derive(Clone, Debug)]
pub struct Bar {
    /// Label left of the bar.
    pub label: String,
    /// Length.
    pub value: f64,
    /// Colour.
    pub color: Rgb,
}

/// A horizontal bar chart: one labelled bar per row, the value printed at its end with
/// `unit`, and an x axis from 0.
pub fn bar_chart(title: &str, bars: &[Bar], unit: &str, width: usize) -> Canvas {
    let row = 18i64;
    let (top, bottom) = (34i64, 30i64);
    let height = (top + bottom + row * bars.len().max(1) as i64) as usize;
    let w = width.max(200);
    let mut c = Canvas::new(w, height, PAPER);
    c.text_plain(8, 6, title, 2, INK);
    let left = 14 + bars.iter().map(|b| text_w(&b.label)).max().unwrap_or(0);
    let vmax = bars.iter().map(|b| b.value).filter(|v| v.is_finite()).fold(0.0, f64::max);
    let labels: Vec<String> = bars.iter().map(|b| format!("{:.2} {unit}", b.value)).collect();
    let right = 16 + labels.iter().map(|l| text_w(l)).max().unwrap_or(0);
    let pw = (w as i64 - left - right).max(20);
    let ticks = nice_ticks(0.0, vmax.max(1e-9), 5);
    let xmax = ticks.last().copied().unwrap_or(1.0).max(vmax).max(1e-9);
    let xpix = |v: f64| left as f64 + v / xmax * pw as f64;
    let ph = row * bars.len() as i64;
    let step = if ticks.len() > 1 { ticks[1] - ticks[0] } else { xmax };
    for &t in &ticks {
        let x = xpix(t).round() as i64;
        c.fill_rect(x, top, 1, ph as usize, GRID);
        c.fill_rect(x, top + ph, 1, 4, AXIS);
        let l = tick_label(t, step);
        c.text_plain(x - text_w(&l) / 2, top + ph + 7, &l, 1, INK);
    }
    for (i, (b, l)) in bars.iter().zip(&labels).enumerate() {
        let y = top + i as i64 * row;
        c.text_plain(left - 8 - text_w(&b.label), y + 5, &b.label, 1, INK);
        let len = if b.value.is_finite() { (xpix(b.value.max(0.0)) - left as f64).round() as usize } else { 0 };
        c.fill_rect(left, y + 3, len.max(1), (row - 6) as usize, b.color);
        c.text_plain(left + len as i64 + 5, y + 5, l, 1, INK);
    }
    c.fill_rect(left, top, 1, ph as usize + 1, AXIS);
    c.fill_rect(left, top + ph, pw as usize, 1, AXIS);
    let axis = format!("wall time, {unit}");
    c.text_plain(left + pw / 2 - text_w(&axis) / 2, height as i64 - 12, &axis, 1, INK);
    c
}

/// A legend strip: a swatch (a filled box, or a short line when `line` is set) and a
/// label per item, left to right, wrapped to `width`.
pub fn legend(items: &[(Rgb, &str, bool)], width: usize, background: Rgb, ink: Rgb) -> Canvas {
    let row = 18i64;
    let mut rows = 1i64;
    let mut x = 8i64;
    let mut pos = Vec::with_capacity(items.len());
    for (_, label, _) in items {
        let item_w = 26 + text_w(label) + 14;
        if x + item_w > width as i64 && x > 8 {
            rows += 1;
            x = 8;
        }
        pos.push((x, (rows - 1) * row));
        x += item_w;
    }
    let mut c = Canvas::new(width.max(1), (rows * row + 4) as usize, background);
    for ((color, label, line), (x, y)) in items.iter().zip(pos) {
        if *line {
            c.fill_rect(x, y + 8, 20, 3, *color);
        } else {
            c.fill_rect(x + 4, y + 4, 12, 11, *color);
        }
        c.text_plain(x + 26, y + 6, label, 1, ink);
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_count_every_value_once_and_report_the_outside() {
        let v = [0.0, 0.1, 0.25, 0.5, 0.99, 1.0, -0.2, 1.5, f64::NAN];
        let (counts, below, above) = bin_counts(&v, 0.0, 1.0, 4);
        assert_eq!(counts, vec![2, 1, 1, 2]);
        assert_eq!((below, above), (1, 1));
    }

    #[test]
    fn ticks_are_round_numbers_inside_the_range() {
        assert_eq!(nice_ticks(0.0, 1.0, 5), vec![0.0, 0.2, 0.4, 0.6000000000000001, 0.8, 1.0]);
        let t = nice_ticks(0.0, 180.0, 6);
        assert_eq!(t.first(), Some(&0.0));
        assert!(t.iter().all(|&x| (0.0..=180.0).contains(&x)));
        assert!(t.windows(2).all(|w| (w[1] - w[0] - 30.0).abs() < 1e-9 || (w[1] - w[0] - 50.0).abs() < 1e-9));
        assert_eq!(tick_label(0.6000000000000001, 0.2), "0.6");
        assert_eq!(tick_label(-0.0, 0.5), "0.0");
        assert_eq!(tick_label(150.0, 50.0), "150");
    }

    #[test]
    fn histogram_bars_grow_with_their_counts() {
        // 10 values in the first bin, 1 in the last: the first bar is the tallest column
        let mut v = vec![0.05; 10];
        v.push(0.95);
        let h = Histogram {
            title: "t".into(),
            x_label: "x".into(),
            range: [0.0, 1.0],
            bins: 10,
            series: vec![Series { label: "a".into(), values: &v, color: [200, 0, 0] }],
            markers: vec![],
            width: 400,
            height: 240,
        };
        let c = histogram(&h);
        let reddish = |x: usize| (0..c.height).filter(|&y| c.pixels[y * c.width + x][1] < 120).count();
        let cols: Vec<usize> = (0..c.width).map(reddish).collect();
        let first = cols[..c.width / 4].iter().max().copied().unwrap();
        let last = cols[3 * c.width / 4..].iter().max().copied().unwrap();
        assert!(first > 5 * last.max(1) / 2, "first {first} last {last}");
        assert!(c.encode_png().is_ok());
    }

    #[test]
    fn bar_lengths_are_proportional_to_values() {
        let bars = [
            Bar { label: "a".into(), value: 1.0, color: [0, 0, 200] },
            Bar { label: "b".into(), value: 3.0, color: [0, 0, 200] },
        ];
        let c = bar_chart("t", &bars, "s", 500);
        let len = |i: usize| {
            let y = 34 + i * 18 + 9;
            (0..c.width).filter(|&x| c.pixels[y * c.width + x] == [0, 0, 200]).count() as f64
        };
        let (a, b) = (len(0), len(1));
        assert!((b / a - 3.0).abs() < 0.05, "{a} {b}");
    }
}
