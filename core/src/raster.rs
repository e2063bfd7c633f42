//! Drawing on an [`RgbImage`] in place: pixels, discs and rings, wide segments, filled
//! rectangles and text in the 8x8 bitmap font. The overlays of `graspmolmo-infer` (grasps and
//! points on a frame) and the charts of [`crate::chart`] draw with these; nothing here reads or
//! writes a file. Coordinates are pixels (x right, y down, as OpenCV's image frame); whatever
//! falls outside the image is clipped, and non-finite positions draw nothing.

use crate::RgbImage;

/// Sets one pixel; outside the image nothing happens.
pub fn put(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as usize) < img.width && (y as usize) < img.height {
        let i = (y as usize * img.width + x as usize) * 3;
        img.data[i..i + 3].copy_from_slice(&c);
    }
}

/// Filled disc (or ring when `inner` > 0) centred at (cx, cy).
pub fn disc(img: &mut RgbImage, cx: f64, cy: f64, r: f64, inner: f64, c: [u8; 3]) {
    if !(cx.is_finite() && cy.is_finite() && r.is_finite()) || r > 1e5 {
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
pub fn line(img: &mut RgbImage, a: [f64; 2], b: [f64; 2], width: f64, c: [u8; 3]) {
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

/// A filled axis-aligned rectangle, corners included.
pub fn rect(img: &mut RgbImage, x0: i64, y0: i64, x1: i64, y1: i64, c: [u8; 3]) {
    let (xa, xb) = (x0.min(x1).max(0), x0.max(x1).min(img.width as i64 - 1));
    let (ya, yb) = (y0.min(y1).max(0), y0.max(y1).min(img.height as i64 - 1));
    for y in ya..=yb {
        for x in xa..=xb {
            put(img, x, y, c);
        }
    }
}

/// Pixels per character cell of [`text`] at `scale` 1 (the font is 8x8).
pub const GLYPH: i64 = 8;

/// Text in the 8x8 bitmap font (ASCII; others as `?`), top-left at (x, y), `scale` px per dot.
pub fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, scale: i64, c: [u8; 3]) {
    for (i, ch) in s.chars().enumerate() {
        let code = if ch.is_ascii() {
            ch as usize
        } else {
            '?' as usize
        };
        let glyph = font8x8::legacy::BASIC_LEGACY[code];
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..GLYPH {
                if bits >> col & 1 == 1 {
                    let (px, py) = (x + (i as i64 * GLYPH + col) * scale, y + row as i64 * scale);
                    rect(img, px, py, px + scale - 1, py + scale - 1, c);
                }
            }
        }
    }
}

/// A blank image of one colour.
pub fn canvas(width: usize, height: usize, c: [u8; 3]) -> RgbImage {
    RgbImage {
        width,
        height,
        data: c.repeat(width * height),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drawing_clips_at_the_edges_and_ignores_non_finite_positions() {
        let mut img = canvas(10, 6, [255; 3]);
        rect(&mut img, -5, -5, 100, 2, [0; 3]);
        disc(&mut img, f64::NAN, 3.0, 2.0, 0.0, [9; 3]);
        line(&mut img, [0.0, 0.0], [f64::INFINITY, 0.0], 2.0, [9; 3]);
        text(&mut img, 8, 4, "AB", 1, [7; 3]);
        let px = |x: usize, y: usize| img.data[(y * 10 + x) * 3];
        assert_eq!(px(0, 0), 0);
        assert_eq!(px(9, 2), 0);
        assert_eq!(px(0, 3), 255);
        assert!(img.data.iter().all(|&v| v != 9));
    }

    #[test]
    fn text_draws_the_font_glyph() {
        let mut img = canvas(8, 8, [0; 3]);
        text(&mut img, 0, 0, "|", 1, [255; 3]);
        let lit: usize = img.data.chunks(3).filter(|p| p[0] == 255).count();
        let dots: u32 = font8x8::legacy::BASIC_LEGACY['|' as usize]
            .iter()
            .map(|r| r.count_ones())
            .sum();
        assert_eq!(lit, dots as usize);
    }
}
