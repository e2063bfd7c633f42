//! Charts as images (PNG through [`RgbImage::encode_png`]): the evaluation's accuracy per group
//! beside the random baseline (`graspmolmo eval`), and line charts of values against a shared x
//! axis in stacked panels (the trainer's loss and accuracy curves, `graspmolmo-train plot`).
//! Drawn with [`crate::raster`]; no plotting library, no fonts beyond the built-in 8x8 one.

use crate::raster::{canvas, disc, line, rect, text, GLYPH};
use crate::RgbImage;

const INK: [u8; 3] = [30, 30, 30];
const GRID: [u8; 3] = [225, 225, 225];
/// Axis labels of secondary text; also a baseline's series.
pub const GREY: [u8; 3] = [170, 170, 170];
/// The run's colour in every chart.
pub const BLUE: [u8; 3] = [40, 90, 255];
/// A lighter blue for raw per-step values behind their mean.
pub const LIGHT_BLUE: [u8; 3] = [170, 195, 255];
pub const GREEN: [u8; 3] = [30, 160, 60];
pub const ORANGE: [u8; 3] = [240, 140, 20];
pub const PURPLE: [u8; 3] = [150, 60, 200];

/// A bar chart of accuracy per group beside the random baseline: `groups` are (label, top-1,
/// random expectation) in [0, 1]. Bars in blue (the run) and grey (random), a 0-100% axis with
/// grid lines, the title and a legend.
pub fn accuracy_chart(title: &str, groups: &[(String, f64, f64)]) -> RgbImage {
    let slot = 96i64;
    let (left, top, plot_h) = (56i64, 48i64, 300i64);
    let width = (left + 24 + slot * groups.len().max(1) as i64).max(480);
    let height = top + plot_h + 64;
    let mut img = canvas(width as usize, height as usize, [255; 3]);
    text(&mut img, left, 12, title, 2, INK);
    let y_of = |v: f64| top + plot_h - (v.clamp(0.0, 1.0) * plot_h as f64).round() as i64;
    for pct in [0, 25, 50, 75, 100] {
        let y = y_of(pct as f64 / 100.0);
        rect(
            &mut img,
            left,
            y,
            width - 16,
            y,
            if pct == 0 { INK } else { GRID },
        );
        text(&mut img, 8, y - 4, &format!("{pct:>3}%"), 1, INK);
    }
    rect(&mut img, left, top, left, top + plot_h, INK);
    for (i, (label, top1, random)) in groups.iter().enumerate() {
        let x = left + 16 + i as i64 * slot;
        let bar = 32;
        rect(&mut img, x, y_of(*top1), x + bar, y_of(0.0) - 1, BLUE);
        rect(
            &mut img,
            x + bar + 4,
            y_of(*random),
            x + 2 * bar + 4,
            y_of(0.0) - 1,
            GREY,
        );
        text(
            &mut img,
            x,
            y_of(*top1) - 10,
            &format!("{:.0}", top1 * 100.0),
            1,
            INK,
        );
        let short: String = label.chars().take(((slot - 8) / 8) as usize).collect();
        text(&mut img, x, top + plot_h + 8, &short, 1, INK);
    }
    let ly = height - 24;
    rect(&mut img, left, ly, left + 12, ly + 8, BLUE);
    text(&mut img, left + 18, ly, "top-1", 1, INK);
    rect(&mut img, left + 90, ly, left + 102, ly + 8, GREY);
    text(
        &mut img,
        left + 108,
        ly,
        "random baseline (expected)",
        1,
        INK,
    );
    img
}

/// One line of a [`Panel`]: (x, y) points in x order; non-finite points are left out (the line
/// breaks there).
#[derive(Debug, Clone)]
pub struct Series {
    pub label: String,
    pub points: Vec<[f64; 2]>,
    pub color: [u8; 3],
    /// Line width in pixels.
    pub width: f64,
    /// A dot at every point (for sparse series such as evaluations).
    pub marks: bool,
}

/// One panel of a [`line_chart`]: its series over the chart's x range.
#[derive(Debug, Clone)]
pub struct Panel {
    pub title: String,
    pub series: Vec<Series>,
    /// The y range; `None`: the series' own, padded.
    pub y_range: Option<[f64; 2]>,
    /// Tick labels as percentages of 1.
    pub percent: bool,
}

/// A step of about a fifth of `span` from 1, 2 or 5 times a power of ten.
fn tick_step(span: f64) -> f64 {
    if !(span.is_finite() && span > 0.0) {
        return 1.0;
    }
    let raw = span / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag)
}

/// A tick label: as few digits as the step needs.
fn tick_label(v: f64, step: f64, percent: bool) -> String {
    // A tick at zero reached from below is -0.0 or -1e-17, not "-0".
    let v = if v.abs() < step * 1e-6 { 0.0 } else { v };
    if percent {
        let digits = if step * 100.0 >= 1.0 { 0 } else { 1 };
        return format!("{:.*}%", digits, v * 100.0);
    }
    let digits = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    if v.abs() >= 1e5 {
        format!("{v:.1e}")
    } else {
        format!("{v:.digits$}")
    }
}

/// Whether a point is drawn (both coordinates finite).
fn finite(p: &[f64; 2]) -> bool {
    p[0].is_finite() && p[1].is_finite()
}

/// The range along `axis` of the finite points of `series` (`None` when there are none).
fn extent<'a>(series: impl IntoIterator<Item = &'a Series>, axis: usize) -> Option<[f64; 2]> {
    series
        .into_iter()
        .flat_map(|s| &s.points)
        .filter(|p| finite(p))
        .map(|p| p[axis])
        .fold(None, |r, v| {
            Some(r.map_or([v, v], |[a, b]: [f64; 2]| [a.min(v), b.max(v)]))
        })
}

/// Widens an empty range so that it can be drawn.
fn widen([a, b]: [f64; 2]) -> [f64; 2] {
    if b > a {
        [a, b]
    } else {
        let d = if a == 0.0 { 1.0 } else { a.abs() * 0.1 };
        [a - d, b + d]
    }
}

/// Stacked panels over one shared x axis (labelled `x_label` under the last), each with its own
/// y axis, grid, tick labels, title and legend. Panels without a finite point say so.
pub fn line_chart(title: &str, x_label: &str, panels: &[Panel]) -> RgbImage {
    let (width, left, right) = (760i64, 72i64, 24i64);
    let (top, panel_h, gap) = (44i64, 220i64, 56i64);
    let n = panels.len().max(1) as i64;
    let height = top + n * panel_h + (n - 1) * gap + 48;
    let mut img = canvas(width as usize, height as usize, [255; 3]);
    text(&mut img, left, 12, title, 2, INK);
    let all = panels.iter().flat_map(|p| &p.series);
    let [x0, x1] = widen(extent(all, 0).unwrap_or([0.0, 1.0]));
    let plot_w = width - left - right;
    let x_of = |x: f64| left as f64 + (x - x0) / (x1 - x0) * plot_w as f64;
    let x_step = tick_step(x1 - x0);
    for (i, panel) in panels.iter().enumerate() {
        let py = top + i as i64 * (panel_h + gap) + 16;
        let ph = panel_h - 16;
        text(&mut img, left, py - 16, &panel.title, 1, INK);
        let Some(data_y) = extent(&panel.series, 1) else {
            rect(&mut img, left, py, left + plot_w, py + ph, [245; 3]);
            text(&mut img, left + 16, py + ph / 2, "no values", 1, INK);
            continue;
        };
        let [y0, y1] = match panel.y_range {
            Some(r) => widen(r),
            None => {
                let [a, b] = widen(data_y);
                let pad = (b - a) * 0.05;
                [a - pad, b + pad]
            }
        };
        let y_of = |y: f64| (py + ph) as f64 - (y - y0) / (y1 - y0) * ph as f64;
        let y_step = tick_step(y1 - y0);
        let mut t = (y0 / y_step).ceil() * y_step;
        while t <= y1 + y_step * 1e-9 {
            let y = y_of(t).round() as i64;
            rect(&mut img, left, y, left + plot_w, y, GRID);
            let label = tick_label(t, y_step, panel.percent);
            let lx = left - 6 - GLYPH * label.len() as i64;
            text(&mut img, lx, y - 4, &label, 1, INK);
            t += y_step;
        }
        let mut t = (x0 / x_step).ceil() * x_step;
        while t <= x1 + x_step * 1e-9 {
            let x = x_of(t).round() as i64;
            rect(&mut img, x, py + ph, x, py + ph + 4, INK);
            let label = tick_label(t, x_step, false);
            let lx = x - GLYPH * label.len() as i64 / 2;
            text(&mut img, lx, py + ph + 8, &label, 1, INK);
            t += x_step;
        }
        rect(&mut img, left, py, left, py + ph, INK);
        rect(&mut img, left, py + ph, left + plot_w, py + ph, INK);
        for s in &panel.series {
            let mut last: Option<[f64; 2]> = None;
            for p in &s.points {
                if !finite(p) {
                    last = None;
                    continue;
                }
                let q = [x_of(p[0]), y_of(p[1].clamp(y0, y1))];
                if let Some(a) = last {
                    line(&mut img, a, q, s.width, s.color);
                }
                if s.marks || s.points.len() == 1 {
                    disc(&mut img, q[0], q[1], s.width + 2.0, 0.0, s.color);
                }
                last = Some(q);
            }
        }
        // The legend, right-aligned above the panel.
        let mut lx = left + plot_w;
        for s in panel.series.iter().rev() {
            lx -= GLYPH * s.label.len() as i64 + 30;
            rect(&mut img, lx, py - 14, lx + 12, py - 8, s.color);
            text(&mut img, lx + 18, py - 16, &s.label, 1, INK);
        }
    }
    let label_x = left + plot_w / 2 - GLYPH * x_label.len() as i64 / 2;
    text(&mut img, label_x, height - 20, x_label, 1, INK);
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(img: &RgbImage, c: [u8; 3]) -> usize {
        img.data.chunks(3).filter(|p| *p == c).count()
    }

    #[test]
    fn ticks_are_one_two_or_five_times_a_power_of_ten() {
        assert_eq!(tick_step(100.0), 20.0);
        assert_eq!(tick_step(7.0), 2.0);
        assert_eq!(tick_step(0.9), 0.2);
        assert_eq!(tick_step(0.0), 1.0);
        assert_eq!(tick_label(0.25, 0.05, true), "25%");
        assert_eq!(tick_label(2.4, 0.2, false), "2.4");
        assert_eq!(tick_label(400.0, 100.0, false), "400");
        assert_eq!(tick_label(-1e-17, 5.0, false), "0");
    }

    #[test]
    fn each_series_is_drawn_in_its_colour_and_non_finite_points_are_skipped() {
        let panel = |color, points: Vec<[f64; 2]>| Panel {
            title: "p".into(),
            series: vec![Series {
                label: "s".into(),
                points,
                color,
                width: 1.0,
                marks: false,
            }],
            y_range: None,
            percent: false,
        };
        let img = line_chart(
            "t",
            "step",
            &[
                panel(BLUE, vec![[0.0, 1.0], [5.0, f64::NAN], [10.0, 0.5]]),
                panel(GREEN, vec![]),
                panel(ORANGE, vec![[3.0, 2.0]]),
            ],
        );
        // A NaN breaks the line: only the legend swatch is blue.
        assert_eq!(count(&img, BLUE), 13 * 7);
        // An empty panel says so (no legend); a single point draws a dot.
        assert_eq!(count(&img, GREEN), 0);
        assert!(count(&img, ORANGE) > 13 * 7);
        let img = line_chart("t", "step", &[panel(BLUE, vec![[0.0, 1.0], [10.0, 0.5]])]);
        assert!(count(&img, BLUE) > 13 * 7 + 500, "a line across the panel");
    }
}
