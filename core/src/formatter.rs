//! Molmo's data formatting for the PixMo styles, as Molmo-7B-D was trained
//! (`prompt_templates = "uber_model"`, `system_prompt = "demo_or_style"`): the template lists of
//! `GENERAL_PROMPTS_V1` and `NO_POINT_PREFIX`, `apply_keywords`, `format_points` and the style
//! prefix. Sources: allenai/molmo at 793fa38, `olmo/data/data_formatter.py` (templates,
//! `points_to_text`, `format_points`, `get_user_prompt`, `get_system_prompt`) and
//! `olmo/data/pixmo_datasets.py` (`NO_POINT_PREFIX`, the per-dataset styles). Templates are
//! drawn with our seeded [`SplitMix64`] where the original draws with numpy's `randint`: the
//! template sets and the target syntax are the original's, the random stream is not.

use crate::points::{points_to_text, Point};
use crate::rng::SplitMix64;

/// `GENERAL_PROMPTS_V1["pointing"]` (duplicates kept: they weigh the draw).
pub const POINTING_PROMPTS: &[&str] = &[
    "Point to {label}\nPlease say 'This isn't in the image.' if it is not in the image.",
    "Point to all occurrences of \"{label}\"",
    "Point to any {label} in the image",
    "Point to any {label} in the image.",
    "Point: Where are the {label}",
    "Show me where the {label} are",
    "Can you show me where the {label} are?",
    "Show me where the {label} are",
    "Show me where a {label} is",
    "Show me where a {label} is.",
    "If there are any {label} in the image? Show me where they are.",
    "Where are the {label}?",
    "Generate a list of points showing where the {label} are.",
    "Find the \"{label}\".",
    "Find a \"{label}\".",
    "Locate all {label}.",
    "Locate an {label}.",
    "Locate a {label}.",
    "Locate every {label}.",
    "Locate {label}.",
    "Locate the {label}.",
    "Object: {label}\nInstruction: Point to the object.",
    "find {label}",
    "find {label}.",
    "Point to every {label}",
    "find any {label} in the picture",
    "Find the {label}",
    "Find any {label}",
    "Point to a {label}",
    "Point to an {label}",
    "Look for {label} in the image and show me where they are.",
    "Help me find an object in the image by pointing to them.\nObject: {label}.",
    "I am looking for {label}, where can they be found in the image?",
    "Can you see any {label} in the image? Point to them.",
    "Point out each {label} in the image.",
    "Point out every {label} in the image.",
    "Point to the {label} in the image.",
    "Locate each {label} in the image.",
    "Can you point out all {label} in this image?",
    "Please find {label} and show me where they are.",
    "If there are any {label} present, indicate their positions.",
    "If there is a {label} present, indicate its positions.",
    "show me all visible {label}",
];
/// `GENERAL_PROMPTS_V1["point_count"]`.
pub const POINT_COUNT_PROMPTS: &[&str] = &[
    "How many {label} are there?",
    "How many {label}?",
    "How many {label}.",
    "how many {label}.",
    "how many {label}?",
    "How many {label} are there in the image?",
    "Tell me how many {label} there are",
    "Tell me how many {label} there are and point to them.",
    "how many {label}",
    "Tell me where each {label} is.",
    "Tell me how many {label} are in the image",
    "count {label}",
    "count every {label}",
    "count each {label}",
    "count {label}.",
    "Count the {label}.",
    "How many {label} do you see?",
    "How many {label} are visible?",
    "Count all the {label}",
    "how mmny {label}?",
    "Count every {label} in the picture.",
    "Count all the {label}",
    "Count each {label}",
    "Point to and count the {label} in the picture.",
    "Point and count {label}",
    "Point to every {label}",
    "Locate the {label} and count them",
    "Locate every {label} and count them",
    "Find all the {label}. How many are there?",
    "Find each {label}. How many are there?",
    "Point at {label} and then tell me the count.",
    "What is the total number of {label} in the image?",
    "In all the picture, how many {label} are there?",
    "Point at the {label} and then count them.",
    "Point to all the visible {label} output the total count.",
    "Point to all the {label} visible and output the total count. \nPlease say 'This isn't in the image.' if it is not in the image.",
    "Point to all occurrences of \"{label}\" and output the total count.",
    "Show me where the {label} are and output the total count.",
    "Where are the {label}? How many are there?",
    "Generate list of points showing where the {label} are and output the total count.",
    "Object: {label}\nInstruction: Point to the object and output the total count.",
    "find any {label} in the picture and output the total count.",
    "Can you see any {label} in the image? Point to them and output the total count.",
    "Can you point out all {label} in this image? How many are there?",
    "If there are any {label} present, indicate their positions and output the total count.",
    "How many {label} are there in the image? Point to them and output the total count.",
    "How many {label} are there in the image?",
    "Give me the count of {label} in the image.",
    "How many {label} are visible in the image?",
    "How many {label} are there?",
    "In the image, how many {label} are there?",
    "Can you count the number of {label} in the image?",
    "Can you count every {label} in the picture?",
    "Can you see any {label} in the image? How many are there?",
    "Are there any {label} in the image? How many are there?",
    "If you see any {label} in the image, give me the count. Otherwise, say 'This isn't in the image.'",
    "Object: {label}\nInstruction: How many are there?",
];
/// `GENERAL_PROMPTS_V1["long_caption"]`.
pub const LONG_CAPTION_PROMPTS: &[&str] = &[
    "Describe this image.",
    "Describe this image",
    "describe the image",
    "Write a long description of this image.",
    "caption the picture",
    "Caption",
    "caption",
    "Construct a long caption for this image",
    "Generate a caption",
    "Create a detailed caption",
    "Write a long caption",
    "Describe this image in detail",
    "Describe this",
    "describe this",
    "Caption this",
    "What can be seen in this image?",
    "What do you see in the image?",
    "Look at this photo carefully and then tell me about it in detail",
    "Write a long description of this image",
    "Tell me about this picture.",
    "Write a paragraph about this image.",
    "Look at this image carefully and then describe it in detail",
    "Generate a long caption about this image.",
];
/// `pixmo_datasets.NO_POINT_PREFIX`: put before "how many" questions of PixMo-AskModelAnything and PixMo-CapQA so that counting questions without points stay answerable in text.
pub const NO_POINT_PREFIX: &[&str] = &[
    "No pointing: ",
    "No pointing: ",
    "no pointing:\n",
    "No pointing:\n",
    "Not pointing:\n",
    "No Points: ",
    "No Points: ",
    "NO POINTING\n",
    "No pontiing\n",
    "No Points:\n ",
    "No pointing\n",
    "Do not point. ",
    "Refrain from pointing. ",
    "Avoid generating points . ",
    "For this question, do not use points. ",
    "Refrain from using points:\n",
    "Don't include points in your response. ",
    "Don't point. ",
    "Don't use points. ",
    "Please don't use points.\n\n",
    "Please don't use points.\n\n",
    "Respond without using points. ",
    "Respond without pointing:\n",
    "Do not generate ponits: ",
    "Do not point. ",
    "Do not point\n",
    "no pointing\n\n",
    "Answer without points: ",
    "Answer this question without pointing: ",
    "Answer without poiints. ",
    "answer without points: ",
    "answer with text only, do not points\n",
];

/// Styles that get their `style:` prefix only 10% of the time (`DEMO_STYLES`); every other
/// style always gets it (`demo_or_style`).
pub const DEMO_STYLES: &[&str] = &["point_count", "pointing", "user_qa", "long_caption"];

/// Probability of the style prefix for a demo style (`rng.random() > 0.1` means no prefix).
pub const DEMO_PREFIX_PROBABILITY: f64 = 0.1;

/// One of `templates`, uniformly (`prompts[rng.randint(0, len(prompts))]`).
pub fn choose<'a>(templates: &[&'a str], rng: &mut SplitMix64) -> &'a str {
    templates[rng.below(templates.len())]
}

/// `apply_keywords` for one keyword: `prompt.split("{kw}", maxsplit=2)` then
/// `res[0] + value + res[1]`, so text after a second occurrence is dropped, as in the original.
pub fn apply_keyword(template: &str, keyword: &str, value: &str) -> String {
    let pat = format!("{{{keyword}}}");
    let parts: Vec<&str> = template.splitn(3, pat.as_str()).collect();
    match parts.as_slice() {
        [a, b, ..] => format!("{a}{value}{b}"),
        [a] => a.to_string(),
        [] => String::new(),
    }
}

/// Where a dataset's point coordinates live.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PointScale {
    /// Already in 0-100 (`point_scale = 100`: PixMo-Points, PixMo-Point-Explanations).
    Percent,
    /// Pixels of an image of this size (PixMo-Count): divided by `[w / 100, h / 100]`.
    Pixels { width: usize, height: usize },
}

/// Points in 0-100 coordinates (`points /= [w/100, h/100]` for pixel points).
pub fn to_percent(points: &[(f64, f64)], scale: PointScale) -> Vec<Point> {
    points
        .iter()
        .map(|&(x, y)| match scale {
            PointScale::Percent => Point { x, y },
            PointScale::Pixels { width, height } => Point {
                x: x / (width as f64 / 100.0),
                y: y / (height as f64 / 100.0),
            },
        })
        .collect()
}

/// `format_points` of a pointing or counting example: the label lower-cased as both texts,
/// "There are none." without points, and the counting sentence for `point_count`.
pub fn format_points(points: &[Point], label: &str, style: &str) -> String {
    if points.is_empty() {
        return "There are none.".to_string();
    }
    let label = label.to_lowercase();
    let text = points_to_text(points, &label, &label);
    if style == "point_count" {
        format!("Counting the {text} shows a total of {}.", points.len())
    } else {
        text
    }
}

/// The user prompt of a pointing (`pointing`) or counting (`point_count`) example: a template of
/// that style with the lower-cased label.
pub fn pointing_prompt(label: &str, style: &str, rng: &mut SplitMix64) -> String {
    let templates = if style == "point_count" {
        POINT_COUNT_PROMPTS
    } else {
        POINTING_PROMPTS
    };
    apply_keyword(choose(templates, rng), "label", &label.to_lowercase())
}

/// The points (0-100) that replace one `<|POINT|>` of an answer, with their texts.
#[derive(Debug, Clone, PartialEq)]
pub struct Annotation {
    pub points: Vec<Point>,
    pub inline_text: String,
    pub alt_text: String,
}

/// `format_annotated_text`: each `<|POINT|>` of the answer replaced, in order, by its
/// annotation's points.
pub fn format_annotated_text(answer: &str, annotations: &[Annotation]) -> String {
    let mut out = answer.to_string();
    for a in annotations {
        if let Some(i) = out.find("<|POINT|>") {
            let text = points_to_text(&a.points, &a.inline_text, &a.alt_text);
            out = format!("{}{}{}", &out[..i], text, &out[i + "<|POINT|>".len()..]);
        }
    }
    out
}

/// True for questions that get a no-pointing prefix (`re.fullmatch("how many.*", q.lower())`).
pub fn is_how_many(question: &str) -> bool {
    // `.` does not match a newline, so the whole rest must be one line.
    let q = question.to_lowercase();
    q.strip_prefix("how many")
        .is_some_and(|rest| !rest.contains('\n'))
}

/// `demo_or_style`'s prefix for a conversation of `style`: `Some("style:")` always for non-demo
/// styles, with probability 0.1 for demo styles.
pub fn style_prefix(style: &str, rng: &mut SplitMix64) -> Option<String> {
    if style == "demo" || style == "android_control" {
        return None;
    }
    let demo = DEMO_STYLES.contains(&style);
    if demo && rng.next_f64() > DEMO_PREFIX_PROBABILITY {
        return None;
    }
    Some(format!("{style}:"))
}

/// The first user message with the system prefix: `prefix + " " + message`, or the prefix alone
/// when the message is empty (captions and transcripts have no prompt).
pub fn with_prefix(prefix: Option<&str>, message: &str) -> String {
    match prefix {
        Some(p) if !message.is_empty() => format!("{p} {message}"),
        Some(p) => p.to_string(),
        None => message.to_string(),
    }
}
