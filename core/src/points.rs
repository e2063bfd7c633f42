//! Molmo's point syntax: parsing `<point x=".." y=".." alt="..">..</point>` and
//! `<points x1=".." y1=".." ...>..</points>` out of generated text as GraspMolmo's `parse_point`
//! does (first match, XML attributes, 0-100 percent of the image), and formatting training targets.

use std::collections::BTreeMap;

/// A point in Molmo's coordinates: percent of the image width (`x`) and height (`y`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
}

impl Point {
    /// Pixel coordinates in an image of `width` x `height` (no clamping, as in the reference).
    pub fn to_pixels(&self, width: usize, height: usize) -> (f64, f64) {
        (
            self.x / 100.0 * width as f64,
            self.y / 100.0 * height as f64,
        )
    }

    /// True when both coordinates are finite and within 0..=100.
    pub fn in_range(&self) -> bool {
        (0.0..=100.0).contains(&self.x) && (0.0..=100.0).contains(&self.y)
    }
}

/// What parsing found; everything but `Found` means the answer gives no usable point.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum PointParse {
    /// The first point of the first point element, with its `alt` text and element text.
    Found {
        point: Point,
        alt: Option<String>,
        text: String,
    },
    /// No `<point>`/`<points>` element in the text.
    NoPoint,
    /// An element was found but is not well-formed XML (reference: None).
    Malformed { reason: String },
    /// The element lacks a coordinate attribute (reference: raises TypeError).
    MissingCoordinate { attribute: String },
    /// A coordinate is not a number (reference: raises ValueError).
    BadNumber { attribute: String, value: String },
}

impl PointParse {
    pub fn point(&self) -> Option<Point> {
        match self {
            PointParse::Found { point, .. } => Some(*point),
            _ => None,
        }
    }
}

/// One XML element as far as the point syntax needs it.
struct Element {
    tag: String,
    attrs: BTreeMap<String, String>,
    text: String,
}

/// The first substring matching `<point.*?</point>|<points.*?</points>` (dot matches newline).
fn first_match(text: &str) -> Option<&str> {
    let mut from = 0;
    while let Some(off) = text[from..].find("<point") {
        let start = from + off;
        let rest = &text[start..];
        if let Some(end) = rest.find("</point>") {
            return Some(&rest[..end + "</point>".len()]);
        }
        if rest.starts_with("<points") {
            if let Some(end) = rest.find("</points>") {
                return Some(&rest[..end + "</points>".len()]);
            }
        }
        from = start + 1;
    }
    None
}

fn decode_entities(s: &str, attribute: bool) -> Result<String, String> {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.char_indices();
    while let Some((i, ch)) = chars.next() {
        match ch {
            '&' => {
                let rest = &s[i + 1..];
                let semi = rest.find(';').ok_or("unterminated entity")?;
                let name = &rest[..semi];
                let c = match name {
                    "amp" => '&',
                    "lt" => '<',
                    "gt" => '>',
                    "quot" => '"',
                    "apos" => '\'',
                    n if n.starts_with("#x") => u32::from_str_radix(&n[2..], 16)
                        .ok()
                        .and_then(char::from_u32)
                        .ok_or("bad character reference")?,
                    n if n.starts_with('#') => n[1..]
                        .parse()
                        .ok()
                        .and_then(char::from_u32)
                        .ok_or("bad character reference")?,
                    _ => return Err(format!("undefined entity &{name};")),
                };
                out.push(c);
                for _ in 0..=semi {
                    chars.next();
                }
            }
            '<' => return Err("'<' in text or attribute".into()),
            '\n' | '\t' | '\r' if attribute => out.push(' '),
            c => out.push(c),
        }
    }
    Ok(out)
}

fn is_name_char(c: char) -> bool {
    c.is_alphanumeric() || matches!(c, '_' | '-' | '.' | ':')
}

/// Parses `<tag attrs>text</tag>` (the whole string); child elements are not part of the syntax.
fn parse_element(s: &str) -> Result<Element, String> {
    let body = s.strip_prefix('<').ok_or("not an element")?;
    let name_len = body.find(|c: char| !is_name_char(c)).unwrap_or(body.len());
    let tag = body[..name_len].to_string();
    if tag.is_empty() {
        return Err("missing tag name".into());
    }
    let mut rest = &body[name_len..];
    let mut attrs = BTreeMap::new();
    loop {
        let trimmed = rest.trim_start();
        let had_space = trimmed.len() != rest.len();
        rest = trimmed;
        if let Some(r) = rest.strip_prefix('>') {
            rest = r;
            break;
        }
        if rest.starts_with("/>") {
            return Err("self-closing element has no closing tag".into());
        }
        if !had_space {
            return Err("expected whitespace between attributes".into());
        }
        let n = rest.find(|c: char| !is_name_char(c)).unwrap_or(rest.len());
        if n == 0 {
            return Err(format!(
                "unexpected character in tag: {:?}",
                rest.chars().next()
            ));
        }
        let name = rest[..n].to_string();
        rest = rest[n..]
            .trim_start()
            .strip_prefix('=')
            .ok_or_else(|| format!("attribute {name} has no value"))?;
        rest = rest.trim_start();
        let quote = rest
            .chars()
            .next()
            .filter(|c| *c == '"' || *c == '\'')
            .ok_or("attribute value not quoted")?;
        let close = rest[1..]
            .find(quote)
            .ok_or("unterminated attribute value")?;
        let value = decode_entities(&rest[1..1 + close], true)?;
        if attrs.insert(name.clone(), value).is_some() {
            return Err(format!("duplicate attribute {name}"));
        }
        rest = &rest[close + 2..];
    }
    let closing = format!("</{tag}>");
    let content = rest
        .strip_suffix(&closing)
        .ok_or_else(|| format!("mismatched closing tag for <{tag}>"))?;
    let text = decode_entities(content, false)?;
    Ok(Element { tag, attrs, text })
}

/// Python's `float()` on a string: surrounding whitespace, signs, exponents, inf/nan, and
/// underscores between digits.
fn python_float(s: &str) -> Option<f64> {
    let t = s.trim();
    let t = if t.contains('_') {
        let b = t.as_bytes();
        let ok = b.iter().enumerate().all(|(i, &c)| {
            c != b'_'
                || (i > 0
                    && i + 1 < b.len()
                    && b[i - 1].is_ascii_digit()
                    && b[i + 1].is_ascii_digit())
        });
        if !ok {
            return None;
        }
        t.replace('_', "")
    } else {
        t.to_string()
    };
    let lower = t.to_ascii_lowercase();
    let unsigned = lower.trim_start_matches(['+', '-']);
    if !matches!(unsigned, "inf" | "infinity" | "nan")
        && !unsigned.starts_with(|c: char| c.is_ascii_digit() || c == '.')
    {
        return None;
    }
    lower.parse().ok()
}

fn coordinate(el: &Element, attribute: &str) -> Result<f64, PointParse> {
    let value = el
        .attrs
        .get(attribute)
        .ok_or_else(|| PointParse::MissingCoordinate {
            attribute: attribute.into(),
        })?;
    python_float(value).ok_or_else(|| PointParse::BadNumber {
        attribute: attribute.into(),
        value: value.clone(),
    })
}

/// GraspMolmo's `parse_point`: the first point of the first point element in `text`.
pub fn parse_point(text: &str) -> PointParse {
    let Some(m) = first_match(text) else {
        return PointParse::NoPoint;
    };
    let el = match parse_element(m) {
        Ok(el) => el,
        Err(reason) => return PointParse::Malformed { reason },
    };
    let (ax, ay) = match el.tag.as_str() {
        "point" => ("x", "y"),
        "points" => ("x1", "y1"),
        _ => return PointParse::NoPoint,
    };
    let x = match coordinate(&el, ax) {
        Ok(v) => v,
        Err(e) => return e,
    };
    let y = match coordinate(&el, ay) {
        Ok(v) => v,
        Err(e) => return e,
    };
    PointParse::Found {
        point: Point { x, y },
        alt: el.attrs.get("alt").cloned(),
        text: el.text,
    }
}

/// Every point of the first point element (`x`, `y` or `x1`, `y1`, `x2`, `y2`, ...).
pub fn parse_points(text: &str) -> Vec<Point> {
    let Some(el) = first_match(text).and_then(|m| parse_element(m).ok()) else {
        return vec![];
    };
    let get = |a: &str| el.attrs.get(a).and_then(|v| python_float(v));
    match el.tag.as_str() {
        "point" => get("x")
            .zip(get("y"))
            .map(|(x, y)| vec![Point { x, y }])
            .unwrap_or_default(),
        "points" => (1..)
            .map_while(|i| get(&format!("x{i}")).zip(get(&format!("y{i}"))))
            .map(|(x, y)| Point { x, y })
            .collect(),
        _ => vec![],
    }
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// `round(v, 1)` of a numpy float, as Molmo's formatter calls it on its point arrays: numpy's
/// `rint(v * 10) / 10` (ties to even after the product's own rounding, so 0.05 gives 0.0, where
/// Python's correctly rounded `round` on a plain float would give 0.1).
pub fn round1(v: f64) -> f64 {
    (v * 10.0).round_ties_even() / 10.0
}

/// Molmo's `DataFormatter.points_to_text` (allenai/molmo `olmo/data/data_formatter.py`) on
/// points already in 0-100 coordinates: each coordinate `round(v, 1)`, several points sorted by
/// the key `x * 10000 + y` of the rounded values (a stable sort), `<point>` for one point and
/// `<points x1= y1= ...>` for more; texts are written as they are, as in the original.
pub fn points_to_text(points: &[Point], label_text: &str, alt_text: &str) -> String {
    let mut rounded: Vec<(f64, f64)> = points.iter().map(|p| (round1(p.x), round1(p.y))).collect();
    if rounded.len() == 1 {
        let (x, y) = rounded[0];
        return format!("<point x=\"{x:.1}\" y=\"{y:.1}\" alt=\"{alt_text}\">{label_text}</point>");
    }
    rounded.sort_by(|a, b| (a.0 * 10000.0 + a.1).total_cmp(&(b.0 * 10000.0 + b.1)));
    let attrs: Vec<String> = rounded
        .iter()
        .enumerate()
        .map(|(i, (x, y))| format!("x{n}=\"{x:.1}\" y{n}=\"{y:.1}\"", n = i + 1))
        .collect();
    format!(
        "<points {} alt=\"{alt_text}\">{label_text}</points>",
        attrs.join(" ")
    )
}

/// [`points_to_text`] with the texts XML-escaped (for labels we make up, e.g. synthetic data).
pub fn points_to_text_escaped(points: &[Point], alt: &str, text: &str) -> String {
    points_to_text(points, &escape(text), &escape(alt))
}

/// The alt text (and element text) of GraspMolmo's grasp points.
pub const GRASP_POINT_ALT: &str = "Where to grasp the object";

/// A grasp point as GraspMolmo's packaging scripts write it: `%.1f` of each coordinate (correctly
/// rounded from the exact value; no pre-rounding, unlike Molmo's `points_to_text`).
pub fn point_xml(point: Point) -> String {
    format!(
        "<point x=\"{:.1}\" y=\"{:.1}\" alt=\"{GRASP_POINT_ALT}\">{GRASP_POINT_ALT}</point>",
        point.x, point.y
    )
}

/// GraspMolmo's training target: the task, the grasp description, a blank line and the point.
pub fn graspmolmo_target(task: &str, description: &str, point: Point) -> String {
    format!(
        "In order to accomplish the task \"{task}\", the optimal grasp is described as follows: \"{description}\".\n\n{}",
        point_xml(point)
    )
}

/// The grasp description of an answer: the quoted text after "described as follows:" in
/// GraspMolmo's format, else the text before the first point element (trimmed), if any.
pub fn grasp_description(text: &str) -> Option<String> {
    let key = "described as follows: \"";
    if let Some(start) = text.find(key).map(|i| i + key.len()) {
        if let Some(end) = text[start..].find("\".") {
            return Some(text[start..start + end].to_string());
        }
    }
    let before = first_match(text)
        .map_or(text, |m| &text[..text.find(m).unwrap_or(0)])
        .trim();
    (!before.is_empty() && first_match(text).is_some()).then(|| before.to_string())
}
