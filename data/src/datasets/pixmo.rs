//! The PixMo datasets in their Hugging Face form (`<dataset>/data/<split>-*.parquet`, or the
//! parquet files of a folder), read row group by row group: opening reads only the files' footers,
//! a row is read with its row group (the last one cached), and a full pass holds one row group at
//! a time, so memory does not grow with the dataset. Each row is one conversation about one
//! image, formatted as Molmo trains on it ([`crate::formatter`]).
//!
//! Columns (the dataset cards and `olmo/data/pixmo_datasets.py`): every set has `image_url`
//! (and most `image_sha256`); PixMo-Points `label`, `points` (list of `{x, y}` in 0-100, the
//! original's `point_scale = 100`), `count`, `collection_method`; PixMo-Count `label`, `count`,
//! `points` (`{x: [..], y: [..]}` in pixels); PixMo-Cap `caption`, `transcripts`; PixMo-CapQA
//! `messages` (alternating user/assistant); PixMo-AskModelAnything `question`, `answer`;
//! PixMo-Point-Explanations `question`, `parsed_response` (rows without one are skipped, as the
//! original filters them), `alt_text`, `inline_text`, `points` (per `<|POINT|>`, a list of points).
//!
//! One difference from Molmo, on purpose: Molmo groups every annotation of an image into one
//! sequence whose conversations attend only within themselves (its "subsegments", with a
//! `sqrt(1/n)` loss weight); our decoder has no per-conversation mask, so each annotation is its
//! own example of the same image.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;

use super::parquet::{bad, list_at, numbers, string_at, strings, GroupCache, ParquetFiles};
use crate::formatter::{self, PointScale};
use crate::points::Point;
use crate::rng::SplitMix64;
use crate::Result;

/// Which PixMo dataset a folder holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixmoKind {
    Points,
    Count,
    Cap,
    CapQa,
    AskModelAnything,
    PointExplanations,
}

impl PixmoKind {
    /// The trainer's `kind` names: `pixmo-points`, `pixmo-count`, `pixmo-cap`, `pixmo-cap-qa`,
    /// `pixmo-ask-model-anything`, `pixmo-point-explanations`.
    pub fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "pixmo-points" => Self::Points,
            "pixmo-count" => Self::Count,
            "pixmo-cap" => Self::Cap,
            "pixmo-cap-qa" => Self::CapQa,
            "pixmo-ask-model-anything" => Self::AskModelAnything,
            "pixmo-point-explanations" => Self::PointExplanations,
            _ => return None,
        })
    }

    pub const NAMES: &'static [&'static str] = &[
        "pixmo-points",
        "pixmo-count",
        "pixmo-cap",
        "pixmo-cap-qa",
        "pixmo-ask-model-anything",
        "pixmo-point-explanations",
    ];

    /// The annotation columns read for a row (besides `image_url` / `image_sha256`).
    fn columns(self) -> &'static [&'static str] {
        match self {
            Self::Points => &["label", "points"],
            Self::Count => &["label", "points"],
            Self::Cap => &["caption", "transcripts"],
            Self::CapQa => &["messages"],
            Self::AskModelAnything => &["question", "answer"],
            Self::PointExplanations => &[
                "question",
                "parsed_response",
                "alt_text",
                "inline_text",
                "points",
            ],
        }
    }

    /// The style Molmo gives the dataset's conversations by default: `point_count` for
    /// PixMo-Points and `pointing` for PixMo-Count (`PixMoPoints(counting=False)` and
    /// `PixMoCount(counting=False)`: the original's flag reads inverted for PixMo-Points).
    pub fn default_style(self) -> &'static str {
        match self {
            Self::Points => "point_count",
            Self::Count => "pointing",
            Self::Cap => "long_caption",
            Self::CapQa => "synthetic_qa",
            Self::AskModelAnything => "user_qa",
            Self::PointExplanations => "point_qa",
        }
    }
}

/// One row's annotation.
#[derive(Debug, Clone, PartialEq)]
pub enum PixmoRecord {
    /// Points in 0-100 (Points) or pixels (Count).
    Points {
        label: String,
        points: Vec<(f64, f64)>,
    },
    Cap {
        caption: String,
        transcripts: Vec<String>,
    },
    CapQa {
        messages: Vec<String>,
    },
    Qa {
        question: String,
        answer: String,
    },
    PointExplanation {
        question: String,
        response: String,
        /// Per `<|POINT|>`: its points (0-100), inline text and alt text.
        annotations: Vec<formatter::Annotation>,
    },
}

/// A row: the image it is about and its annotation.
#[derive(Debug, Clone, PartialEq)]
pub struct PixmoRow {
    pub image_url: String,
    pub image_sha256: Option<String>,
    pub record: PixmoRecord,
}

/// A conversation ready for tokenization: user prompts (the style prefix already on the first)
/// and targets.
#[derive(Debug, Clone, PartialEq)]
pub struct Conversation {
    pub style: String,
    pub turns: Vec<(String, String)>,
}

/// Points from any of the layouts the sets use: a list of `{x, y}` structs (given here as the
/// struct array), a struct of `x` and `y` lists (a struct scalar: `row` selects it), or a list of
/// `[x, y]` lists.
fn points_of(a: &dyn Array) -> Option<Vec<(f64, f64)>> {
    match a.data_type() {
        DataType::Struct(_) => {
            let s = a.as_struct();
            let (x, y) = (s.column_by_name("x")?, s.column_by_name("y")?);
            let (xs, ys) = (numbers(x.as_ref())?, numbers(y.as_ref())?);
            Some(xs.into_iter().zip(ys).collect())
        }
        DataType::List(_) | DataType::LargeList(_) | DataType::FixedSizeList(_, _) => (0..a.len())
            .map(|i| {
                let p = numbers(list_at(a, i)?.as_ref())?;
                (p.len() == 2).then(|| (p[0], p[1]))
            })
            .collect(),
        _ => None,
    }
}

/// The struct-of-lists points of row `i` (PixMo-Count), as f32 values widened like the
/// original's `np.stack(.., dtype=np.float32)`.
fn struct_of_lists_at(a: &dyn Array, i: usize) -> Option<Vec<(f64, f64)>> {
    let s = a.as_struct_opt()?;
    let x = list_at(s.column_by_name("x")?.as_ref(), i)?;
    let y = list_at(s.column_by_name("y")?.as_ref(), i)?;
    let (xs, ys) = (numbers(x.as_ref())?, numbers(y.as_ref())?);
    Some(
        xs.into_iter()
            .zip(ys)
            .map(|(x, y)| (x as f32 as f64, y as f32 as f64))
            .collect(),
    )
}

/// A PixMo dataset opened for reading.
#[derive(Debug)]
pub struct PixmoSet {
    pub kind: PixmoKind,
    pub dir: PathBuf,
    files: ParquetFiles,
    cache: GroupCache,
}

impl PixmoSet {
    pub fn open(kind: PixmoKind, dir: &Path, split: Option<&str>) -> Result<Self> {
        Ok(Self {
            kind,
            dir: dir.to_path_buf(),
            files: ParquetFiles::open(dir, split)?,
            cache: GroupCache::default(),
        })
    }

    pub fn len(&self) -> usize {
        self.files.rows()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn files(&self) -> &ParquetFiles {
        &self.files
    }

    fn group(&self, g: usize) -> Result<Arc<RecordBatch>> {
        let mut cols = vec!["image_url"];
        cols.extend_from_slice(self.kind.columns());
        self.cache
            .get_or_read(g, || self.files.read_group(g, &cols, &["image_sha256"]))
    }

    /// Row `index` (0-based over every file).
    pub fn row(&self, index: usize) -> Result<PixmoRow> {
        let (g, i) = self
            .files
            .locate(index)
            .ok_or_else(|| bad(&self.dir, format!("row {index} of {}", self.len())))?;
        let batch = self.group(g)?;
        let path = self.files.file_of_group(g).to_path_buf();
        parse_row(self.kind, &batch, i)
            .map_err(|reason| bad(&path, format!("row {index}: {reason}")))
    }

    /// Every row's (image_url, image_sha256), one row group at a time.
    pub fn for_each_image(&self, mut f: impl FnMut(&str, Option<&str>)) -> Result<()> {
        for g in 0..self.files.n_groups() {
            let b = self
                .files
                .read_group(g, &["image_url"], &["image_sha256"])?;
            let url = b.column_by_name("image_url").cloned();
            let sha = b.column_by_name("image_sha256").cloned();
            let Some(url) = url else { continue };
            for i in 0..b.num_rows() {
                if let Some(u) = string_at(url.as_ref(), i) {
                    let s = sha.as_ref().and_then(|s| string_at(s.as_ref(), i));
                    f(&u, s.as_deref());
                }
            }
        }
        Ok(())
    }
}

fn col<'a>(b: &'a RecordBatch, name: &str) -> std::result::Result<&'a ArrayRef, String> {
    b.column_by_name(name)
        .ok_or_else(|| format!("no column {name:?}"))
}

fn text(b: &RecordBatch, name: &str, i: usize) -> std::result::Result<String, String> {
    string_at(col(b, name)?.as_ref(), i).ok_or_else(|| format!("{name} is null or not a string"))
}

fn parse_row(kind: PixmoKind, b: &RecordBatch, i: usize) -> std::result::Result<PixmoRow, String> {
    let image_url = text(b, "image_url", i)?;
    let image_sha256 = b
        .column_by_name("image_sha256")
        .and_then(|c| string_at(c.as_ref(), i));
    let record = match kind {
        PixmoKind::Points => {
            let pts = list_at(col(b, "points")?.as_ref(), i)
                .and_then(|a| points_of(a.as_ref()))
                .ok_or("points is not a list of {x, y}")?;
            PixmoRecord::Points {
                label: text(b, "label", i)?,
                points: pts,
            }
        }
        PixmoKind::Count => {
            let c = col(b, "points")?;
            let pts = struct_of_lists_at(c.as_ref(), i)
                .or_else(|| list_at(c.as_ref(), i).and_then(|a| points_of(a.as_ref())))
                .ok_or("points is not {x: [..], y: [..]}")?;
            PixmoRecord::Points {
                label: text(b, "label", i)?,
                points: pts,
            }
        }
        PixmoKind::Cap => PixmoRecord::Cap {
            caption: text(b, "caption", i)?,
            transcripts: list_at(col(b, "transcripts")?.as_ref(), i)
                .map(|a| strings(a.as_ref()))
                .unwrap_or_default(),
        },
        PixmoKind::CapQa => PixmoRecord::CapQa {
            messages: list_at(col(b, "messages")?.as_ref(), i)
                .map(|a| strings(a.as_ref()))
                .ok_or("messages is not a list of strings")?,
        },
        PixmoKind::AskModelAnything => PixmoRecord::Qa {
            question: text(b, "question", i)?,
            answer: text(b, "answer", i)?,
        },
        PixmoKind::PointExplanations => {
            let response = text(b, "parsed_response", i).map_err(|_| {
                "parsed_response is null (the original drops such rows)".to_string()
            })?;
            let alts = list_at(col(b, "alt_text")?.as_ref(), i)
                .map(|a| strings(a.as_ref()))
                .unwrap_or_default();
            let inlines = list_at(col(b, "inline_text")?.as_ref(), i)
                .map(|a| strings(a.as_ref()))
                .unwrap_or_default();
            let per = list_at(col(b, "points")?.as_ref(), i).ok_or("points is null")?;
            let mut annotations = Vec::new();
            for k in 0..per.len() {
                let pts = list_at(per.as_ref(), k)
                    .and_then(|a| points_of(a.as_ref()))
                    .ok_or("points is not a list of point lists")?;
                annotations.push(formatter::Annotation {
                    points: formatter::to_percent(&pts, PointScale::Percent),
                    inline_text: inlines.get(k).cloned().unwrap_or_default(),
                    alt_text: alts.get(k).cloned().unwrap_or_default(),
                });
            }
            PixmoRecord::PointExplanation {
                question: text(b, "question", i)?,
                response,
                annotations,
            }
        }
    };
    Ok(PixmoRow {
        image_url,
        image_sha256,
        record,
    })
}

/// How a row becomes a conversation.
#[derive(Debug, Clone, PartialEq)]
pub struct FormatOptions {
    /// The conversation's style (default: [`PixmoKind::default_style`]); for Points and Count,
    /// `pointing` or `point_count`.
    pub style: String,
    /// PixMo-Cap: a random transcript instead of the caption (style `transcript`).
    pub transcripts: bool,
}

impl PixmoRow {
    /// The row as Molmo formats it (`uber_model` templates, `demo_or_style` prefix). `image_size`
    /// (width, height) is needed for PixMo-Count's pixel points.
    pub fn conversation(
        &self,
        kind: PixmoKind,
        opts: &FormatOptions,
        image_size: Option<(usize, usize)>,
        rng: &mut SplitMix64,
    ) -> std::result::Result<Conversation, String> {
        let style = opts.style.clone();
        let turns: Vec<(String, String)> = match &self.record {
            PixmoRecord::Points { label, points } => {
                let scale = match kind {
                    PixmoKind::Count => {
                        let (width, height) =
                            image_size.ok_or("PixMo-Count's pixel points need the image size")?;
                        PointScale::Pixels { width, height }
                    }
                    _ => PointScale::Percent,
                };
                let pts: Vec<Point> = formatter::to_percent(points, scale);
                vec![(
                    formatter::pointing_prompt(label, &style, rng),
                    formatter::format_points(&pts, label, &style),
                )]
            }
            PixmoRecord::Cap {
                caption,
                transcripts,
            } => {
                if opts.transcripts && !transcripts.is_empty() {
                    let t = transcripts[rng.below(transcripts.len())].clone();
                    return Ok(Conversation {
                        turns: vec![(formatter::with_prefix(Some("transcript:"), ""), t)],
                        style: "transcript".into(),
                    });
                }
                vec![(
                    formatter::choose(formatter::LONG_CAPTION_PROMPTS, rng).to_string(),
                    caption.clone(),
                )]
            }
            PixmoRecord::CapQa { messages } => {
                if messages.len() < 2 {
                    return Err("messages has no question and answer".into());
                }
                messages
                    .chunks_exact(2)
                    .map(|qa| (no_point_prefixed(&qa[0], rng), qa[1].clone()))
                    .collect()
            }
            PixmoRecord::Qa { question, answer } => {
                vec![(no_point_prefixed(question, rng), answer.clone())]
            }
            PixmoRecord::PointExplanation {
                question,
                response,
                annotations,
            } => {
                vec![(
                    question.clone(),
                    formatter::format_annotated_text(response, annotations),
                )]
            }
        };
        let mut turns = turns;
        let prefix = formatter::style_prefix(&style, rng);
        if let Some(first) = turns.first_mut() {
            first.0 = formatter::with_prefix(prefix.as_deref(), &first.0);
        }
        Ok(Conversation { style, turns })
    }
}

/// A question with a random no-pointing prefix when it asks "how many" (PixMo-AskModelAnything
/// and PixMo-CapQA; the original's CapQA code prefixes the conversation's first message instead
/// of the question it tested, an evident slip we do not copy).
fn no_point_prefixed(question: &str, rng: &mut SplitMix64) -> String {
    if formatter::is_how_many(question) {
        format!(
            "{}{question}",
            formatter::choose(formatter::NO_POINT_PREFIX, rng)
        )
    } else {
        question.to_string()
    }
}
