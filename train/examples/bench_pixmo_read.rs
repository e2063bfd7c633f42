//! Peak memory and speed of reading a PixMo-Points parquet set: writes ROWS rows (default
//! 100,000, row groups of GROUP rows, default 10,000, snappy) in a child process, then reads
//! every row in order and 10,000 rows in random order in this one, formatting each as training
//! does, and prints rows/s and the peak RSS (VmHWM) of the reading process.
//!
//!   cargo run --release -p graspmolmo-train --example bench_pixmo_read -- [ROWS] [GROUP]

use std::sync::Arc;
use std::time::Instant;

use arrow_array::{
    ArrayRef, Float64Array, Int64Array, ListArray, RecordBatch, StringArray, StructArray,
};
use arrow_schema::{DataType, Field};
use graspmolmo_data::datasets::pixmo::{FormatOptions, PixmoKind, PixmoSet};
use graspmolmo_data::rng::SplitMix64;

fn write(dir: &std::path::Path, rows: usize, group: usize) -> anyhow::Result<()> {
    let path = dir.join("data/train-00000-of-00001.parquet");
    std::fs::create_dir_all(path.parent().unwrap_or(dir))?;
    let file = std::fs::File::create(&path)?;
    let props = parquet::file::properties::WriterProperties::builder()
        .set_max_row_group_size(group)
        .set_compression(parquet::basic::Compression::SNAPPY)
        .build();
    let mut writer: Option<parquet::arrow::ArrowWriter<std::fs::File>> = None;
    let mut file = Some(file);
    for start in (0..rows).step_by(group) {
        let n = group.min(rows - start);
        let urls: Vec<String> = (start..start + n)
            .map(|i| format!("https://images.example.org/pixmo/{i:08}.jpg"))
            .collect();
        let shas: Vec<String> = (start..start + n)
            .map(|i| format!("{:064x}", i as u128 * 7919))
            .collect();
        let labels: Vec<String> = (start..start + n)
            .map(|i| format!("object {}", i % 997))
            .collect();
        let pts_per = 5;
        let xs: Vec<f64> = (0..n * pts_per).map(|k| (k % 100) as f64 + 0.25).collect();
        let ys: Vec<f64> = (0..n * pts_per).map(|k| (k % 97) as f64 + 0.5).collect();
        let st: ArrayRef = Arc::new(StructArray::from(vec![
            (
                Arc::new(Field::new("x", DataType::Float64, true)),
                Arc::new(Float64Array::from(xs)) as ArrayRef,
            ),
            (
                Arc::new(Field::new("y", DataType::Float64, true)),
                Arc::new(Float64Array::from(ys)) as ArrayRef,
            ),
        ]));
        let points: ArrayRef = Arc::new(ListArray::new(
            Arc::new(Field::new("item", st.data_type().clone(), true)),
            arrow_buffer::OffsetBuffer::from_lengths(vec![pts_per; n]),
            st,
            None,
        ));
        let batch = RecordBatch::try_from_iter(vec![
            ("image_url", Arc::new(StringArray::from(urls)) as ArrayRef),
            (
                "image_sha256",
                Arc::new(StringArray::from(shas)) as ArrayRef,
            ),
            ("points", points),
            (
                "count",
                Arc::new(Int64Array::from(vec![pts_per as i64; n])) as ArrayRef,
            ),
            ("label", Arc::new(StringArray::from(labels)) as ArrayRef),
            (
                "collection_method",
                Arc::new(StringArray::from(vec!["pointing"; n])) as ArrayRef,
            ),
        ])?;
        if writer.is_none() {
            let f = file.take().ok_or_else(|| anyhow::anyhow!("writer"))?;
            writer = Some(parquet::arrow::ArrowWriter::try_new(
                f,
                batch.schema(),
                Some(props.clone()),
            )?);
        }
        if let Some(w) = writer.as_mut() {
            w.write(&batch)?;
        }
    }
    if let Some(w) = writer {
        w.close()?;
    }
    Ok(())
}

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("--write") {
        let dir = std::path::Path::new(&args[1]);
        return write(dir, args[2].parse()?, args[3].parse()?);
    }
    let rows: usize = args.first().map_or(Ok(100_000), |s| s.parse())?;
    let group: usize = args.get(1).map_or(Ok(10_000), |s| s.parse())?;
    let dir = tempfile::tempdir()?;
    let t = Instant::now();
    let st = std::process::Command::new(std::env::current_exe()?)
        .arg("--write")
        .arg(dir.path())
        .args([rows.to_string(), group.to_string()])
        .status()?;
    anyhow::ensure!(st.success(), "writing failed");
    let size = std::fs::metadata(dir.path().join("data/train-00000-of-00001.parquet"))?.len();
    println!(
        "wrote {rows} rows ({:.1} MiB, row groups of {group}) in {:.1} s (child process)",
        size as f64 / (1 << 20) as f64,
        t.elapsed().as_secs_f64()
    );
    let set = PixmoSet::open(PixmoKind::Points, dir.path(), None)?;
    let opts = FormatOptions {
        style: "pointing".into(),
        transcripts: false,
    };
    let mut rng = SplitMix64(1);
    let t = Instant::now();
    let mut chars = 0usize;
    for i in 0..set.len() {
        let conv = set
            .row(i)?
            .conversation(PixmoKind::Points, &opts, None, &mut rng)
            .map_err(anyhow::Error::msg)?;
        chars += conv.turns[0].1.len();
    }
    let seq = t.elapsed().as_secs_f64();
    let draws = 10_000.min(set.len());
    let t = Instant::now();
    for _ in 0..draws {
        let i = rng.below(set.len());
        chars += set.row(i)?.image_url.len();
    }
    let rand = t.elapsed().as_secs_f64();
    println!("| pass | rows | rows/s |\n|---|---|---|");
    println!(
        "| every row in order (read + format) | {} | {:.0} |",
        set.len(),
        set.len() as f64 / seq
    );
    println!(
        "| random rows (one row group read per miss) | {draws} | {:.0} |",
        draws as f64 / rand
    );
    println!(
        "peak RSS of the reading process: {:.1} MiB ({chars} target bytes formatted)",
        peak_rss_mib()
    );
    Ok(())
}
