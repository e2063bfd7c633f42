//! A synthetic pointing dataset rendered in Rust: images with a few coloured shapes (circles,
//! squares, triangles) on a plain background, the prompt "point to the <colour> <shape>" and the
//! target `The <colour> <shape> is here.<point x=".." y=".." alt="<colour> <shape>"><colour>
//! <shape></point>` (Molmo's point syntax, percentages). Example `i` depends only on (seed, i).

use graspmolmo_data::points::{parse_point, points_to_text_escaped, Point};
use graspmolmo_data::RgbImage;

use crate::data::{Dataset, Example, ImageSource, Message, SplitMix64};
use crate::Result;

const COLOURS: [(&str, [u8; 3]); 4] = [
    ("red", [220, 40, 40]),
    ("green", [40, 180, 60]),
    ("blue", [40, 70, 220]),
    ("yellow", [235, 210, 40]),
];
const SHAPES: [&str; 3] = ["circle", "square", "triangle"];

/// One shape of a scene: kind, colour, centre and radius in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shape {
    pub kind: usize,
    pub colour: usize,
    pub cx: f64,
    pub cy: f64,
    pub r: f64,
}

impl Shape {
    /// True when pixel (x, y) is inside the shape.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        let (dx, dy) = (x - self.cx, y - self.cy);
        match self.kind {
            0 => dx * dx + dy * dy <= self.r * self.r,
            1 => dx.abs() <= self.r && dy.abs() <= self.r,
            _ => {
                // Upward triangle with apex at (cx, cy - r), base at y = cy + r.
                if dy < -self.r || dy > self.r {
                    return false;
                }
                let half = self.r * (dy + self.r) / (2.0 * self.r);
                dx.abs() <= half
            }
        }
    }

    pub fn name(&self) -> String {
        format!("{} {}", COLOURS[self.colour].0, SHAPES[self.kind])
    }
}

/// The rendered scene of one example.
#[derive(Debug, Clone)]
pub struct PointingScene {
    pub image: RgbImage,
    pub shapes: Vec<Shape>,
    /// Index into `shapes` of the one asked for.
    pub target: usize,
}

/// The synthetic pointing dataset.
#[derive(Debug, Clone)]
pub struct SyntheticPointing {
    pub name: String,
    pub seed: u64,
    pub len: usize,
    pub width: usize,
    pub height: usize,
    /// Shapes per scene, drawn uniformly from this inclusive range (default 2..=3).
    pub shapes: (usize, usize),
    /// Shape radius range as a fraction of the image's short side (default 0.10..0.18).
    pub radius: (f64, f64),
    /// Background colour of every scene; `None` draws a light one per scene (each channel in
    /// 200..240), the default.
    pub background: Option<[u8; 3]>,
    /// Ask "point to the shape" instead of naming it, so that the answer's colour and kind must
    /// be read from the image (meant for one-shape scenes).
    pub anonymous: bool,
}

/// Default number of shapes per scene.
pub const DEFAULT_SHAPES: (usize, usize) = (2, 3);
/// Default shape radius range, as a fraction of the image's short side.
pub const DEFAULT_RADIUS: (f64, f64) = (0.10, 0.18);

impl SyntheticPointing {
    pub fn new(name: &str, seed: u64, len: usize, width: usize, height: usize) -> Self {
        Self {
            name: name.to_string(),
            seed,
            len,
            width,
            height,
            shapes: DEFAULT_SHAPES,
            radius: DEFAULT_RADIUS,
            background: None,
            anonymous: false,
        }
    }

    /// The set a `kind = "synthetic-pointing"` source configures (default size 96x72).
    pub fn from_config(name: &str, c: &crate::config::SyntheticSourceConfig) -> Self {
        let (w, h) = c.image_size.unwrap_or((96, 72));
        let (lo, hi) = c.shapes.unwrap_or(DEFAULT_SHAPES);
        let (rmin, rmax) = c.shape_radius.unwrap_or(DEFAULT_RADIUS);
        Self::new(name, c.seed, c.count, w, h)
            .with_shapes(lo, hi)
            .with_radius(rmin, rmax)
            .with_background(c.background)
            .with_anonymous(c.anonymous)
    }

    /// The same set with one background colour for every scene instead of a random light one.
    pub fn with_background(mut self, background: Option<[u8; 3]>) -> Self {
        self.background = background;
        self
    }

    /// The same set with `min..=max` shapes per scene (1..=12; distinct colour-kind pairs).
    pub fn with_shapes(mut self, min: usize, max: usize) -> Self {
        let max = max.clamp(1, COLOURS.len() * SHAPES.len());
        self.shapes = (min.clamp(1, max), max);
        self
    }

    /// The same set with shape radii drawn from `min..max` times the short side (clamped to
    /// 0.02..0.45 so a shape fits).
    pub fn with_radius(mut self, min: f64, max: f64) -> Self {
        let lo = min.clamp(0.02, 0.45);
        self.radius = (lo, max.clamp(lo, 0.45));
        self
    }

    /// The same set asking "point to the shape" (see [`SyntheticPointing::anonymous`]).
    pub fn with_anonymous(mut self, anonymous: bool) -> Self {
        self.anonymous = anonymous;
        self
    }

    /// Renders example `i`: `shapes` shapes of distinct (colour, kind), not overlapping.
    pub fn scene(&self, i: usize) -> PointingScene {
        let mut rng = SplitMix64(self.seed.wrapping_mul(0x9E37_79B9).wrapping_add(i as u64));
        let (w, h) = (self.width as f64, self.height as f64);
        let (lo, hi) = self.shapes;
        let n = lo + rng.below(hi - lo + 1);
        let mut shapes: Vec<Shape> = Vec::new();
        let mut tries = 0;
        while shapes.len() < n && tries < 200 {
            tries += 1;
            let (lo, hi) = self.radius;
            let r = (lo + (hi - lo) * rng.next_f64()) * w.min(h);
            let s = Shape {
                kind: rng.below(SHAPES.len()),
                colour: rng.below(COLOURS.len()),
                cx: r + rng.next_f64() * (w - 2.0 * r),
                cy: r + rng.next_f64() * (h - 2.0 * r),
                r,
            };
            let clash = shapes.iter().any(|o| {
                (o.kind == s.kind && o.colour == s.colour)
                    || ((o.cx - s.cx).powi(2) + (o.cy - s.cy).powi(2)).sqrt() < o.r + s.r + 2.0
            });
            if !clash {
                shapes.push(s);
            }
        }
        // Drawn even for a fixed background so that shapes and targets do not depend on it.
        let drawn = [
            200 + rng.below(40) as u8,
            200 + rng.below(40) as u8,
            200 + rng.below(40) as u8,
        ];
        let bg = self.background.unwrap_or(drawn);
        let mut data = Vec::with_capacity(self.width * self.height * 3);
        for y in 0..self.height {
            for x in 0..self.width {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                let c = shapes
                    .iter()
                    .find(|s| s.contains(px, py))
                    .map_or(bg, |s| COLOURS[s.colour].1);
                data.extend_from_slice(&c);
            }
        }
        let target = rng.below(shapes.len());
        PointingScene {
            image: RgbImage {
                width: self.width,
                height: self.height,
                data,
            },
            shapes,
            target,
        }
    }

    /// Prompt and target text of a scene.
    pub fn texts(&self, scene: &PointingScene) -> (String, String) {
        let s = scene.shapes[scene.target];
        let name = s.name();
        let p = Point {
            x: 100.0 * s.cx / self.width as f64,
            y: 100.0 * s.cy / self.height as f64,
        };
        let prompt = if self.anonymous {
            "point to the shape".to_string()
        } else {
            format!("point to the {name}")
        };
        (
            prompt,
            format!(
                "The {name} is here.{}",
                points_to_text_escaped(&[p], &name, &name)
            ),
        )
    }

    /// Whether `answer`'s point lies inside the asked-for shape.
    pub fn is_hit(&self, scene: &PointingScene, answer: &str) -> bool {
        match parse_point(answer).point() {
            Some(p) => {
                let (x, y) = p.to_pixels(self.width, self.height);
                scene.shapes[scene.target].contains(x, y)
            }
            None => false,
        }
    }

    /// Chance level: the mean share of the image a target covers, over the first `n` scenes.
    pub fn chance(&self, n: usize) -> f64 {
        (0..n).map(|i| self.target_share(i)).sum::<f64>() / n.max(1) as f64
    }

    /// The share of scene `i`'s pixels inside its target shape (a uniform guess's hit rate).
    pub fn target_share(&self, i: usize) -> f64 {
        let sc = self.scene(i);
        let s = sc.shapes[sc.target];
        let inside = (0..self.height)
            .flat_map(|y| (0..self.width).map(move |x| (x, y)))
            .filter(|&(x, y)| s.contains(x as f64 + 0.5, y as f64 + 0.5))
            .count();
        inside as f64 / (self.width * self.height) as f64
    }
}

impl Dataset for SyntheticPointing {
    fn name(&self) -> &str {
        &self.name
    }
    fn len(&self) -> usize {
        self.len
    }
    fn get(&self, index: usize) -> Result<Example> {
        let scene = self.scene(index);
        let (prompt, target) = self.texts(&scene);
        Ok(Example {
            image: ImageSource::Decoded(scene.image),
            messages: vec![Message { prompt, target }],
            style: Some("pointing".into()),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_are_deterministic_and_targets_point_inside_their_shape() {
        let d = SyntheticPointing::new("synthetic", 5, 100, 96, 72);
        for i in 0..20 {
            let a = d.scene(i);
            let b = d.scene(i);
            assert_eq!(a.image.data, b.image.data);
            let (prompt, target) = d.texts(&a);
            assert!(prompt.starts_with("point to the "));
            assert!(d.is_hit(&a, &target), "{target}");
            assert!(a.shapes.len() >= 2);
        }
        let c = d.chance(20);
        assert!(c > 0.0 && c < 0.2, "chance {c}");
    }

    #[test]
    fn the_shape_count_follows_the_configured_range() {
        let d = SyntheticPointing::new("synthetic", 5, 100, 96, 72);
        assert_eq!(d.shapes, DEFAULT_SHAPES);
        let one = d.clone().with_shapes(1, 1);
        let few = d.clone().with_shapes(1, 2);
        let mut seen = std::collections::BTreeSet::new();
        for i in 0..40 {
            assert_eq!(one.scene(i).shapes.len(), 1);
            let n = few.scene(i).shapes.len();
            assert!((1..=2).contains(&n));
            seen.insert(n);
            assert!((2..=3).contains(&d.scene(i).shapes.len()));
        }
        assert_eq!(seen.len(), 2, "both counts occur");
        assert_eq!(d.clone().with_shapes(0, 99).shapes, (1, 12), "clamped");
    }

    #[test]
    fn shape_radii_follow_the_configured_range() {
        let d = SyntheticPointing::new("synthetic", 5, 100, 96, 72);
        assert_eq!(d.radius, DEFAULT_RADIUS);
        let big = d.clone().with_shapes(1, 1).with_radius(0.25, 0.3);
        for i in 0..30 {
            for s in d.scene(i).shapes {
                assert!((0.10 * 72.0..=0.18 * 72.0).contains(&s.r), "{}", s.r);
            }
            let s = big.scene(i).shapes[0];
            assert!((0.25 * 72.0..=0.3 * 72.0).contains(&s.r), "{}", s.r);
            assert!(s.cx >= s.r && s.cx <= 96.0 - s.r && s.cy >= s.r && s.cy <= 72.0 - s.r);
        }
        let anon = d.clone().with_shapes(1, 1).with_anonymous(true);
        let (prompt, target) = anon.texts(&anon.scene(0));
        assert_eq!(prompt, "point to the shape");
        assert!(target.starts_with(&format!("The {} is here.", anon.scene(0).shapes[0].name())));
        let plain = d.clone().with_background(Some([255, 255, 255]));
        for i in 0..5 {
            let (a, b) = (d.scene(i), plain.scene(i));
            assert_eq!(a.shapes, b.shapes, "same shapes with a fixed background");
            assert_eq!(a.target, b.target);
            assert_eq!(&b.image.data[..3], &[255, 255, 255], "corner is background");
        }
        assert_eq!(
            d.clone().with_radius(0.0, 9.0).radius,
            (0.02, 0.45),
            "clamped"
        );
    }
}
