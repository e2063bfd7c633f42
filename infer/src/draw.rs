//! Drawing a match onto a copy of the RGB image (never the input): every candidate's grasp point
//! as a filled circle of radius 5 px (red), the chosen grasp as its projected finger "U" 2 px wide
//! (blue), and the predicted point (green ring). Proposals are drawn as thin yellow "U"s. Also
//! the evaluation chart (accuracy per group beside the random baseline).

use graspmolmo_data::{CameraFromGrasp, GripperGeometry, Intrinsics, RgbImage};

use crate::matcher::{CandidateMatch, MIN_Z};

const RED: [u8; 3] = [230, 40, 40];
const BLUE: [u8; 3] = [40, 90, 255];
const GREEN: [u8; 3] = [40, 220, 60];
const YELLOW: [u8; 3] = [250, 210, 30];

fn put(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as usize) < img.width && (y as usize) < img.height {
        let i = (y as usize * img.width + x as usize) * 3;
        img.data[i..i + 3].copy_from_slice(&c);
    }
}

/// Filled disc (or ring when `inner` > 0) centred at (cx, cy).
fn disc(img: &mut RgbImage, cx: f64, cy: f64, r: f64, inner: f64, c: [u8; 3]) {
    if !(cx.is_finite() && cy.is_finite()) {
        return;
    }
    let (x0, x1) = ((cx - r).floor() as i64, (cx + r).ceil() as i64);
    let (y0, y1) = ((cy - r).floor() as i64, (cy + r).ceil() as i64);
    for y in y0..=y1 {
        for x in x0..=x1 {
            let d = ((x as f64 - cx).powi(2) + (y as f64 - cy).powi(2)).sqrt();
            if d <= r && d >= inner {
                put(img, x, y, c);
            }
        }
    }
}

/// A segment of the given width between two pixel positions.
fn line(img: &mut RgbImage, a: [f64; 2], b: [f64; 2], width: f64, c: [u8; 3]) {
    let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
    if !len.is_finite() || len > 1e5 {
        return;
    }
    let steps = (len.ceil() as usize).max(1) * 2;
    for s in 0..=steps {
        let t = s as f64 / steps as f64;
        disc(
            img,
            a[0] + t * (b[0] - a[0]),
            a[1] + t * (b[1] - a[1]),
            width / 2.0,
            0.0,
            c,
        );
    }
}

/// The overlay of a match: a new image, `rgb` untouched.
pub fn draw_match(
    rgb: &RgbImage,
    k: &Intrinsics,
    candidates: &[CandidateMatch],
    chosen: Option<&CameraFromGrasp>,
    predicted: Option<[f64; 2]>,
    gripper: &GripperGeometry,
) -> RgbImage {
    let mut img = rgb.clone();
    for c in candidates {
        if let Some(p) = c.pixel {
            disc(&mut img, p[0], p[1], 5.0, 0.0, RED);
        }
    }
    if let Some(g) = chosen {
        gripper_u(&mut img, k, g, gripper, 2.0, BLUE);
    }
    if let Some(p) = predicted {
        disc(&mut img, p[0], p[1], 7.0, 4.0, GREEN);
    }
    img
}

/// A grasp's projected finger "U".
fn gripper_u(
    img: &mut RgbImage,
    k: &Intrinsics,
    g: &CameraFromGrasp,
    gripper: &GripperGeometry,
    width: f64,
    c: [u8; 3],
) {
    let pts: Vec<Option<[f64; 2]>> = gripper
        .draw_points()
        .iter()
        .map(|p| {
            k.project(g.apply(*p), MIN_Z)
                .map(|q| [q[0].round(), q[1].round()])
        })
        .collect();
    for w in pts.windows(2) {
        if let (Some(a), Some(b)) = (w[0], w[1]) {
            line(img, a, b, width, c);
        }
    }
}

/// Proposed grasps as thin yellow "U"s on a copy of `rgb` (the first, most confident, thicker).
pub fn draw_grasps(
    rgb: &RgbImage,
    k: &Intrinsics,
    grasps: &[CameraFromGrasp],
    gripper: &GripperGeometry,
) -> RgbImage {
    let mut img = rgb.clone();
    for (i, g) in grasps.iter().enumerate().rev() {
        gripper_u(
            &mut img,
            k,
            g,
            gripper,
            if i == 0 { 2.0 } else { 1.0 },
            YELLOW,
        );
    }
    img
}

/// A filled axis-aligned rectangle.
fn rect(img: &mut RgbImage, x0: i64, y0: i64, x1: i64, y1: i64, c: [u8; 3]) {
    for y in y0.min(y1)..=y0.max(y1) {
        for x in x0.min(x1)..=x0.max(x1) {
            put(img, x, y, c);
        }
    }
}

/// Text in the 8x8 bitmap font (ASCII; others as `?`), top-left at (x, y), `scale` px per dot.
fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, scale: i64, c: [u8; 3]) {
    for (i, ch) in s.chars().enumerate() {
        let code = if ch.is_ascii() {
            ch as usize
        } else {
            '?' as usize
        };
        let glyph = font8x8::legacy::BASIC_LEGACY[code];
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits >> col & 1 == 1 {
                    let (px, py) = (x + (i as i64 * 8 + col) * scale, y + row as i64 * scale);
                    rect(img, px, py, px + scale - 1, py + scale - 1, c);
                }
            }
        }
    }
}

/// A bar chart of accuracy per group beside the random baseline: `groups` are (label, top-1,
/// random expectation) in [0, 1]. Bars in blue (the run) and grey (random), a 0-100% axis with
/// grid lines, the title and a legend.
pub fn accuracy_chart(title: &str, groups: &[(String, f64, f64)]) -> RgbImage {
    const GREY: [u8; 3] = [170, 170, 170];
    const INK: [u8; 3] = [30, 30, 30];
    const GRID: [u8; 3] = [225, 225, 225];
    let slot = 96i64;
    let (left, top, plot_h) = (56i64, 48i64, 300i64);
    let width = (left + 24 + slot * groups.len().max(1) as i64).max(480);
    let height = top + plot_h + 64;
    let mut img = RgbImage {
        width: width as usize,
        height: height as usize,
        data: vec![255; (width * height * 3) as usize],
    };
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
