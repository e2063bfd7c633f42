//! PixMo and the paper's mixture: parquet files written here in each PixMo schema give the
//! targets Molmo's own formatter gives (tests/fixtures/pixmo/cases.json, made by running
//! allenai/molmo's data_formatter.py) with prompts from its template sets; `fetch-images` against
//! a loopback server caches and verifies what it can, reports the rest, and a rerun fetches
//! nothing; a training run skips exactly the examples whose image is missing; the recipe's
//! realised shares follow its weights.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use arrow_array::{
    Array, ArrayRef, BinaryArray, Float64Array, Int64Array, ListArray, RecordBatch, StringArray,
    StructArray,
};
use arrow_schema::{DataType, Field};
use graspmolmo_data::datasets::pixmo::{FormatOptions, PixmoKind, PixmoSet};
use graspmolmo_data::rng::SplitMix64;
use graspmolmo_tests::{fixture, read_json};
use serde_json::Value;

fn list_of(item: DataType, lens: &[usize], values: ArrayRef) -> ArrayRef {
    Arc::new(ListArray::new(
        Arc::new(Field::new("item", item, true)),
        arrow_buffer::OffsetBuffer::from_lengths(lens.iter().copied()),
        values,
        None,
    ))
}

fn strings(v: &[&str]) -> ArrayRef {
    Arc::new(StringArray::from(v.to_vec()))
}

fn string_lists(rows: &[Vec<String>]) -> ArrayRef {
    let lens: Vec<usize> = rows.iter().map(Vec::len).collect();
    let flat: Vec<&str> = rows.iter().flatten().map(String::as_str).collect();
    list_of(DataType::Utf8, &lens, strings(&flat))
}

fn xy_struct(x: ArrayRef, y: ArrayRef) -> ArrayRef {
    Arc::new(StructArray::from(vec![
        (Arc::new(Field::new("x", x.data_type().clone(), true)), x),
        (Arc::new(Field::new("y", y.data_type().clone(), true)), y),
    ]))
}

/// `points` as a list of `{x, y}` structs per row (PixMo-Points).
fn point_structs(rows: &[Vec<(f64, f64)>]) -> ArrayRef {
    let lens: Vec<usize> = rows.iter().map(Vec::len).collect();
    let xs: Vec<f64> = rows.iter().flatten().map(|p| p.0).collect();
    let ys: Vec<f64> = rows.iter().flatten().map(|p| p.1).collect();
    let s = xy_struct(
        Arc::new(Float64Array::from(xs)),
        Arc::new(Float64Array::from(ys)),
    );
    list_of(s.data_type().clone(), &lens, s)
}

/// `points` as `{x: [..], y: [..]}` per row (PixMo-Count).
fn point_lists(rows: &[Vec<(f64, f64)>]) -> ArrayRef {
    let lens: Vec<usize> = rows.iter().map(Vec::len).collect();
    let xs: Vec<f64> = rows.iter().flatten().map(|p| p.0).collect();
    let ys: Vec<f64> = rows.iter().flatten().map(|p| p.1).collect();
    xy_struct(
        list_of(DataType::Float64, &lens, Arc::new(Float64Array::from(xs))),
        list_of(DataType::Float64, &lens, Arc::new(Float64Array::from(ys))),
    )
}

/// `points` per row, per `<|POINT|>`, as `[x, y]` lists (PixMo-Point-Explanations).
fn nested_points(rows: &[Vec<Vec<(f64, f64)>>]) -> ArrayRef {
    let pairs: Vec<f64> = rows
        .iter()
        .flatten()
        .flatten()
        .flat_map(|p| [p.0, p.1])
        .collect();
    let n_pairs = pairs.len() / 2;
    let inner = list_of(
        DataType::Float64,
        &vec![2; n_pairs],
        Arc::new(Float64Array::from(pairs)),
    );
    let mid_lens: Vec<usize> = rows.iter().flatten().map(Vec::len).collect();
    let mid = list_of(inner.data_type().clone(), &mid_lens, inner);
    let outer_lens: Vec<usize> = rows.iter().map(Vec::len).collect();
    list_of(mid.data_type().clone(), &outer_lens, mid)
}

/// Writes one parquet file with row groups of `group` rows.
fn write_parquet(path: &Path, columns: Vec<(&str, ArrayRef)>, group: usize) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let batch = RecordBatch::try_from_iter(columns).unwrap();
    let props = parquet::file::properties::WriterProperties::builder()
        .set_max_row_group_size(group)
        .set_compression(parquet::basic::Compression::SNAPPY)
        .build();
    let file = std::fs::File::create(path).unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(file, batch.schema(), Some(props)).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

fn pts(v: &Value) -> Vec<(f64, f64)> {
    v.as_array()
        .map(|a| {
            a.iter()
                .map(|p| match p {
                    Value::Array(xy) => (xy[0].as_f64().unwrap(), xy[1].as_f64().unwrap()),
                    o => (o["x"].as_f64().unwrap(), o["y"].as_f64().unwrap()),
                })
                .collect()
        })
        .unwrap_or_default()
}

fn s(v: &Value) -> &str {
    v.as_str().unwrap()
}

fn str_list(v: &Value) -> Vec<String> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_str().unwrap().to_string())
        .collect()
}

/// Writes the rows of `cases` (all of one kind) as that kind's parquet set under `dir`.
fn write_set(kind: &str, rows: &[&Value], dir: &Path, group: usize) {
    let col = |k: &str| -> Vec<&str> { rows.iter().map(|r| s(&r[k])).collect() };
    let path = dir.join("data/train-00000-of-00001.parquet");
    let url = strings(&col("image_url"));
    let sha = |rows: &[&Value]| -> ArrayRef {
        Arc::new(StringArray::from(
            rows.iter()
                .map(|r| r["image_sha256"].as_str())
                .collect::<Vec<_>>(),
        ))
    };
    let columns: Vec<(&str, ArrayRef)> = match kind {
        "pixmo-points" => vec![
            ("image_url", url),
            ("image_sha256", sha(rows)),
            (
                "points",
                point_structs(&rows.iter().map(|r| pts(&r["points"])).collect::<Vec<_>>()),
            ),
            (
                "count",
                Arc::new(Int64Array::from(
                    rows.iter()
                        .map(|r| r["count"].as_i64().unwrap())
                        .collect::<Vec<_>>(),
                )),
            ),
            ("label", strings(&col("label"))),
            ("collection_method", strings(&col("collection_method"))),
        ],
        "pixmo-count" => vec![
            ("image_url", url),
            ("image_sha256", sha(rows)),
            (
                "count",
                Arc::new(Int64Array::from(
                    rows.iter()
                        .map(|r| r["count"].as_i64().unwrap())
                        .collect::<Vec<_>>(),
                )),
            ),
            (
                "points",
                point_lists(
                    &rows
                        .iter()
                        .map(|r| {
                            let x = r["points"]["x"].as_array().unwrap();
                            let y = r["points"]["y"].as_array().unwrap();
                            x.iter()
                                .zip(y)
                                .map(|(a, b)| (a.as_f64().unwrap(), b.as_f64().unwrap()))
                                .collect()
                        })
                        .collect::<Vec<_>>(),
                ),
            ),
            ("label", strings(&col("label"))),
        ],
        "pixmo-cap" => vec![
            ("image_url", url),
            ("caption", strings(&col("caption"))),
            (
                "transcripts",
                string_lists(
                    &rows
                        .iter()
                        .map(|r| str_list(&r["transcripts"]))
                        .collect::<Vec<_>>(),
                ),
            ),
        ],
        "pixmo-cap-qa" => vec![
            ("image_url", url),
            (
                "messages",
                string_lists(
                    &rows
                        .iter()
                        .map(|r| str_list(&r["messages"]))
                        .collect::<Vec<_>>(),
                ),
            ),
        ],
        "pixmo-ask-model-anything" => vec![
            ("image_url", url),
            ("image_sha256", sha(rows)),
            ("question", strings(&col("question"))),
            ("answer", strings(&col("answer"))),
        ],
        "pixmo-point-explanations" => vec![
            ("image_url", url),
            ("image_sha256", sha(rows)),
            ("question", strings(&col("question"))),
            ("parsed_response", strings(&col("parsed_response"))),
            (
                "alt_text",
                string_lists(
                    &rows
                        .iter()
                        .map(|r| str_list(&r["alt_text"]))
                        .collect::<Vec<_>>(),
                ),
            ),
            (
                "inline_text",
                string_lists(
                    &rows
                        .iter()
                        .map(|r| str_list(&r["inline_text"]))
                        .collect::<Vec<_>>(),
                ),
            ),
            (
                "points",
                nested_points(
                    &rows
                        .iter()
                        .map(|r| r["points"].as_array().unwrap().iter().map(pts).collect())
                        .collect::<Vec<_>>(),
                ),
            ),
        ],
        k => panic!("unknown kind {k}"),
    };
    write_parquet(&path, columns, group);
}

/// The prompt without the `style:` prefix, checking the prefix rule: demo styles may have it,
/// every other style must.
fn unprefixed<'a>(prompt: &'a str, style: &str, demo: &[String]) -> &'a str {
    let p = format!("{style}:");
    match prompt.strip_prefix(&p) {
        Some(rest) => rest.strip_prefix(' ').unwrap_or(rest),
        None => {
            assert!(
                demo.iter().any(|d| d == style),
                "{style} must be prefixed: {prompt:?}"
            );
            prompt
        }
    }
}

#[test]
fn pixmo_targets_equal_molmos_formatter_and_prompts_come_from_its_templates() {
    let cases = read_json("pixmo/cases.json");
    let demo = str_list(&cases["demo_styles"]);
    let templates = &cases["templates"];
    // Our template lists are the original's, entry for entry.
    use graspmolmo_data::formatter as f;
    for (name, ours) in [
        ("pointing", f::POINTING_PROMPTS),
        ("point_count", f::POINT_COUNT_PROMPTS),
        ("long_caption", f::LONG_CAPTION_PROMPTS),
        ("no_point_prefix", f::NO_POINT_PREFIX),
    ] {
        assert_eq!(str_list(&templates[name]), ours.to_vec(), "{name}");
    }
    let mut by_kind: BTreeMap<String, Vec<&Value>> = BTreeMap::new();
    for c in cases["cases"].as_array().unwrap() {
        by_kind
            .entry(s(&c["kind"]).to_string())
            .or_default()
            .push(c);
    }
    let dir = tempfile::tempdir().unwrap();
    let mut checked = 0;
    let mut seen_prefixed = 0;
    for (kind, cs) in &by_kind {
        // One set per (kind, style): row i is case i.
        let mut by_style: BTreeMap<String, Vec<&Value>> = BTreeMap::new();
        for c in cs {
            by_style
                .entry(s(&c["style"]).to_string())
                .or_default()
                .push(c);
        }
        for (style, cs) in by_style {
            let set_dir = dir.path().join(format!("{kind}-{style}"));
            let rows: Vec<&Value> = cs.iter().map(|c| &c["row"]).collect();
            // Row groups of 2 rows: reading crosses row groups.
            write_set(kind, &rows, &set_dir, 2);
            let k = PixmoKind::parse(kind).unwrap();
            let set = PixmoSet::open(k, &set_dir, Some("train")).unwrap();
            assert_eq!(set.len(), cs.len());
            let opts = FormatOptions {
                style: style.clone(),
                transcripts: false,
            };
            for (i, c) in cs.iter().enumerate() {
                let row = set.row(i).unwrap();
                let size = c["image_size"].as_array().map(|a| {
                    (
                        a[0].as_u64().unwrap() as usize,
                        a[1].as_u64().unwrap() as usize,
                    )
                });
                let mut prompts_seen = std::collections::BTreeSet::new();
                for seed in 0..200 {
                    let conv = row
                        .conversation(k, &opts, size, &mut SplitMix64(seed))
                        .unwrap();
                    assert_eq!(conv.style, style);
                    if kind == "pixmo-cap-qa" {
                        let turns = c["turns"].as_array().unwrap();
                        assert_eq!(conv.turns.len(), turns.len());
                        for (j, ((p, t), want)) in conv.turns.iter().zip(turns).enumerate() {
                            assert_eq!(t, s(&want[1]));
                            let q = if j == 0 {
                                unprefixed(p, &style, &demo)
                            } else {
                                p.as_str()
                            };
                            if j == 1 {
                                // "How many ..." gets a no-pointing prefix from the original's list.
                                assert!(
                                    str_list(&c["how_many_prompts"]).contains(&q.to_string()),
                                    "{q:?}"
                                );
                            } else {
                                assert_eq!(q, s(&want[0]));
                            }
                        }
                        continue;
                    }
                    assert_eq!(conv.turns.len(), 1);
                    let (prompt, target) = &conv.turns[0];
                    assert_eq!(target, s(&c["target"]), "{kind} {style} row {i}");
                    if prompt.starts_with(&format!("{style}:")) {
                        seen_prefixed += 1;
                    }
                    let bare = unprefixed(prompt, &style, &demo);
                    assert!(
                        str_list(&c["prompts"]).contains(&bare.to_string()),
                        "{kind} {style} row {i}: {bare:?} is not one of the original's prompts"
                    );
                    prompts_seen.insert(bare.to_string());
                }
                // Templates are drawn, not fixed.
                if c["prompts"].as_array().map_or(0, Vec::len) > 5 {
                    assert!(
                        prompts_seen.len() > 5,
                        "{kind}: only {} prompts drawn",
                        prompts_seen.len()
                    );
                }
                checked += 1;
            }
        }
    }
    assert_eq!(checked, cases["cases"].as_array().unwrap().len());
    // Demo styles are prefixed about 10% of the time; the rest always.
    assert!(seen_prefixed > 0);
}

/// A loopback HTTP server with fixed answers per path, counting requests.
struct Server {
    addr: String,
    hits: Arc<Mutex<BTreeMap<String, usize>>>,
}

enum Reply {
    Ok(Vec<u8>),
    NotFound,
    /// Answers after a pause.
    Slow(Vec<u8>, Duration),
    /// 500 on the first request, then the bytes.
    Flaky(Vec<u8>),
}

fn serve(routes: BTreeMap<String, Reply>) -> Server {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let hits: Arc<Mutex<BTreeMap<String, usize>>> = Arc::default();
    let routes = Arc::new(routes);
    let h = hits.clone();
    std::thread::spawn(move || {
        for conn in listener.incoming() {
            let Ok(mut conn) = conn else { continue };
            let (routes, h) = (routes.clone(), h.clone());
            std::thread::spawn(move || {
                let mut reader = BufReader::new(conn.try_clone().unwrap());
                let mut line = String::new();
                if reader.read_line(&mut line).is_err() {
                    return;
                }
                let path = line.split_whitespace().nth(1).unwrap_or("/").to_string();
                loop {
                    let mut l = String::new();
                    if reader.read_line(&mut l).is_err() || l.trim().is_empty() {
                        break;
                    }
                }
                let n = {
                    let mut m = h.lock().unwrap();
                    let e = m.entry(path.clone()).or_default();
                    *e += 1;
                    *e
                };
                let (status, body): (&str, Vec<u8>) = match routes.get(&path) {
                    Some(Reply::Ok(b)) => ("200 OK", b.clone()),
                    Some(Reply::Slow(b, d)) => {
                        std::thread::sleep(*d);
                        ("200 OK", b.clone())
                    }
                    Some(Reply::Flaky(b)) if n > 1 => ("200 OK", b.clone()),
                    Some(Reply::Flaky(_)) => ("500 Internal Server Error", b"try again".to_vec()),
                    Some(Reply::NotFound) | None => ("404 Not Found", b"no".to_vec()),
                };
                let _ = write!(
                    conn,
                    "HTTP/1.1 {status}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
                    body.len()
                );
                let _ = conn.write_all(&body);
            });
        }
    });
    Server { addr, hits }
}

fn png(w: u32, h: u32, shade: u8) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([shade, (x * 7) as u8, (y * 5) as u8])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn sha(b: &[u8]) -> String {
    graspmolmo_train::data::images::sha256_hex(b)
}

fn train_bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_graspmolmo-train"))
}

#[test]
fn fetch_images_caches_verified_files_reports_the_rest_and_training_skips_them() {
    let imgs: Vec<Vec<u8>> = (0..4).map(|i| png(40 + i * 4, 30, i as u8 * 50)).collect();
    let wrong = png(20, 20, 9);
    let mut routes = BTreeMap::new();
    routes.insert("/a.png".to_string(), Reply::Ok(imgs[0].clone()));
    routes.insert(
        "/b.png".to_string(),
        Reply::Slow(imgs[1].clone(), Duration::from_millis(1500)),
    );
    routes.insert("/c.png".to_string(), Reply::Flaky(imgs[2].clone()));
    routes.insert("/d.png".to_string(), Reply::Ok(imgs[3].clone()));
    routes.insert("/gone.png".to_string(), Reply::NotFound);
    routes.insert("/wrong.png".to_string(), Reply::Ok(wrong.clone()));
    let srv = serve(routes);
    let url = |p: &str| format!("http://{}{p}", srv.addr);
    // A PixMo-Points set: six images, two labels on image a (one image, fetched once).
    let rows: Vec<(String, String, &str)> = vec![
        (url("/a.png"), sha(&imgs[0]), "mug"),
        (url("/a.png"), sha(&imgs[0]), "spoon"),
        (url("/b.png"), sha(&imgs[1]), "cup"),
        (url("/c.png"), sha(&imgs[2]), "bowl"),
        (url("/d.png"), sha(&imgs[3]), "plate"),
        (url("/gone.png"), sha(&imgs[3]).replace('0', "1"), "fork"),
        // The set's hash is of an image no server has: the served bytes cannot match it.
        (url("/wrong.png"), sha(&png(21, 21, 1)), "knife"),
    ];
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("pixmo-points");
    let n = rows.len();
    write_parquet(
        &data.join("data/train-00000-of-00001.parquet"),
        vec![
            (
                "image_url",
                strings(&rows.iter().map(|r| r.0.as_str()).collect::<Vec<_>>()),
            ),
            (
                "image_sha256",
                strings(&rows.iter().map(|r| r.1.as_str()).collect::<Vec<_>>()),
            ),
            (
                "points",
                point_structs(&vec![vec![(10.0, 20.0), (30.0, 40.0)]; n]),
            ),
            ("count", Arc::new(Int64Array::from(vec![2i64; n]))),
            (
                "label",
                strings(&rows.iter().map(|r| r.2).collect::<Vec<_>>()),
            ),
            ("collection_method", strings(&vec!["pointing"; n])),
        ],
        3,
    );
    let cache = dir.path().join("images");
    let fetch = || {
        let o = train_bin()
            .args([
                "fetch-images",
                "--quiet",
                "--json",
                "--jobs",
                "4",
                "--timeout",
                "10",
                "--data",
            ])
            .arg(&data)
            .arg("--cache")
            .arg(&cache)
            .output()
            .unwrap();
        let report: Value = serde_json::from_slice(&o.stdout)
            .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&o.stderr)));
        (o.status.code(), report)
    };
    let (code, r) = fetch();
    assert_eq!(code, Some(3), "{r}");
    assert_eq!(r["images"], 6, "{r}");
    assert_eq!(r["downloaded"], 4, "{r}");
    assert_eq!(r["already_cached"], 0);
    let failed = r["failed"].as_object().unwrap();
    assert_eq!(failed.len(), 2, "{r}");
    assert!(s(&failed[&url("/gone.png")]).contains("404"), "{r}");
    assert!(s(&failed[&url("/wrong.png")]).contains("sha256"), "{r}");
    assert_eq!(r["hash_mismatch"], serde_json::json!([url("/wrong.png")]));
    for b in &imgs {
        let p = graspmolmo_train::data::images::content_path(&cache, &sha(b));
        assert_eq!(std::fs::read(&p).unwrap(), *b, "{}", p.display());
    }
    // The flaky server was retried; the report is on disk too.
    assert_eq!(srv.hits.lock().unwrap()["/c.png"], 2);
    assert!(cache.join("fetch-report.json").is_file());
    // A rerun fetches nothing new (only the two failures are tried again).
    let before = srv.hits.lock().unwrap().clone();
    let (code, r) = fetch();
    assert_eq!(code, Some(3));
    assert_eq!(
        (r["already_cached"].as_u64(), r["downloaded"].as_u64()),
        (Some(4), Some(0)),
        "{r}"
    );
    let after = srv.hits.lock().unwrap().clone();
    for p in ["/a.png", "/b.png", "/c.png", "/d.png"] {
        assert_eq!(before[p], after[p], "{p} fetched again");
    }
    // Training on the set: the two rows without a cached image are skipped and counted.
    let out = dir.path().join("run");
    let config = dir.path().join("run.toml");
    let base = fixture("molmo-tiny");
    std::fs::write(
        &config,
        format!(
            r#"[model]
base = "{}"
init = "random"
[data]
seed = 3
sources = [{{ name = "points", kind = "pixmo-points", weight = 1.0, path = "{}", images = "{}" }}]
[run]
out = "{}"
max_steps = 3
batch_size = 2
checkpoint_every = 3
max_consecutive_skips = 50
"#,
            base.display(),
            data.display(),
            cache.display(),
            out.display()
        ),
    )
    .unwrap();
    let o = train_bin()
        .args(["--quiet", "--json", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: Value = serde_json::from_slice(&o.stdout).unwrap();
    let skipped = summary["skipped_examples"].as_u64().unwrap() as usize;
    // The same draws, replayed without a model: exactly the rows of gone.png and wrong.png fail.
    let drawn = 3 * 2 + skipped;
    let o = train_bin()
        .args([
            "inspect",
            "--json",
            "--count",
            &drawn.to_string(),
            "--config",
        ])
        .arg(&config)
        .output()
        .unwrap();
    let rows_drawn: Vec<Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let failing: Vec<u64> = rows_drawn
        .iter()
        .filter(|r| !r["error"].is_null())
        .map(|r| r["index"].as_u64().unwrap())
        .collect();
    assert_eq!(failing.len(), skipped, "{rows_drawn:?}");
    assert!(failing.iter().all(|&i| i == 5 || i == 6), "{failing:?}");
}

/// Small stand-ins for every source of the recipe: the dataset fixtures for PRISM and
/// TaskGrasp-Image, a few parquet rows for the others.
fn stand_in(kind: &str, dir: &Path, rows: usize) {
    let n = rows;
    let urls: Vec<String> = (0..n).map(|i| format!("http://x/{kind}/{i}.jpg")).collect();
    let url: Vec<&str> = urls.iter().map(String::as_str).collect();
    let text: Vec<String> = (0..n).map(|i| format!("text {i}")).collect();
    let t: Vec<&str> = text.iter().map(String::as_str).collect();
    let path = dir.join("data/train-00000-of-00001.parquet");
    let cols: Vec<(&str, ArrayRef)> = match kind {
        "pixmo-points" => vec![
            ("image_url", strings(&url)),
            ("label", strings(&t)),
            ("points", point_structs(&vec![vec![(1.0, 2.0)]; n])),
        ],
        "pixmo-count" => vec![
            ("image_url", strings(&url)),
            ("label", strings(&t)),
            ("points", point_lists(&vec![vec![(1.0, 2.0)]; n])),
        ],
        "pixmo-cap" => vec![
            ("image_url", strings(&url)),
            ("caption", strings(&t)),
            ("transcripts", string_lists(&vec![vec!["t".to_string()]; n])),
        ],
        "pixmo-cap-qa" => vec![
            ("image_url", strings(&url)),
            (
                "messages",
                string_lists(&vec![vec!["q".to_string(), "a".to_string()]; n]),
            ),
        ],
        "pixmo-ask-model-anything" => vec![
            ("image_url", strings(&url)),
            ("question", strings(&t)),
            ("answer", strings(&t)),
        ],
        "pixmo-point-explanations" => vec![
            ("image_url", strings(&url)),
            ("question", strings(&t)),
            ("parsed_response", strings(&t)),
            ("alt_text", string_lists(&vec![vec![]; n])),
            ("inline_text", string_lists(&vec![vec![]; n])),
            ("points", nested_points(&vec![vec![]; n])),
        ],
        _ => {
            let bytes: Vec<Vec<u8>> = (0..n).map(|i| png(8, 8, i as u8)).collect();
            let img: ArrayRef = Arc::new(StructArray::from(vec![
                (
                    Arc::new(Field::new("bytes", DataType::Binary, true)),
                    Arc::new(BinaryArray::from(
                        bytes.iter().map(|b| b.as_slice()).collect::<Vec<_>>(),
                    )) as ArrayRef,
                ),
                (
                    Arc::new(Field::new("path", DataType::Utf8, true)),
                    strings(&vec!["x.png"; n]),
                ),
            ]));
            vec![
                ("question", strings(&t)),
                ("answer", strings(&t)),
                ("image", img),
            ]
        }
    };
    write_parquet(&path, cols, 64);
}

#[test]
fn the_recipe_realises_its_mixture_within_two_points() {
    let recipe = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/graspmolmo.toml");
    let mut cfg: toml::Table = toml::from_str(&std::fs::read_to_string(&recipe).unwrap()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    cfg["model"]["base"] = toml::Value::String(fixture("molmo-tiny").display().to_string());
    cfg["run"]["out"] = toml::Value::String(dir.path().join("run").display().to_string());
    let images = dir.path().join("images");
    std::fs::create_dir_all(&images).unwrap();
    let sources = cfg["data"]["sources"].as_array_mut().unwrap();
    let n_sources = sources.len();
    for (i, src) in sources.iter_mut().enumerate() {
        let kind = src["kind"].as_str().unwrap().to_string();
        let path: PathBuf = match kind.as_str() {
            "prism" => fixture("datasets/prism"),
            "taskgrasp-image" => fixture("datasets/taskgrasp-image"),
            k => {
                let p = dir.path().join(format!("set-{i}"));
                // Sizes differ so that the square-root split is visible.
                stand_in(k, &p, 5 + 7 * (i % 4));
                p
            }
        };
        src["path"] = toml::Value::String(path.display().to_string());
        if src.get("images").is_some() {
            src["images"] = toml::Value::String(images.display().to_string());
        }
    }
    let cfg_path = dir.path().join("recipe.toml");
    std::fs::write(&cfg_path, toml::to_string(&cfg).unwrap()).unwrap();
    let o = train_bin()
        .args(["inspect", "--json", "--shares", "5000", "--config"])
        .arg(&cfg_path)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows: Vec<Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), n_sources);
    let mut group_share: BTreeMap<String, f64> = BTreeMap::new();
    for r in &rows {
        let (c, re) = (
            r["configured"].as_f64().unwrap(),
            r["realised"].as_f64().unwrap(),
        );
        assert!((c - re).abs() < 0.02, "{r}");
        *group_share.entry(s(&r["group"]).to_string()).or_default() += c;
    }
    // The groups' shares are the paper's table.
    for (g, want) in [
        ("prism", 0.45),
        ("taskgrasp", 0.10),
        ("pixmo-demo", 0.15),
        ("pixmo-pointing", 0.20),
        ("academic", 0.10),
    ] {
        assert!(
            (group_share[g] - want).abs() < 1e-9,
            "{g}: {}",
            group_share[g]
        );
    }
    // Within a group, by the square root of the size (PixMo-Cap counted as 50,000).
    let by_name: BTreeMap<&str, &Value> = rows.iter().map(|r| (s(&r["source"]), r)).collect();
    let cap = by_name["pixmo-cap"]["configured"].as_f64().unwrap();
    let ask = by_name["pixmo-ask-model-anything"];
    let ratio = cap / ask["configured"].as_f64().unwrap();
    let want = (50000f64).sqrt() / (ask["examples"].as_f64().unwrap()).sqrt();
    assert!((ratio - want).abs() < 1e-9, "{ratio} vs {want}");
}
