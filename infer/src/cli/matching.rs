//! `graspmolmo match` (the candidate whose grasp point projects nearest a pixel, GraspMolmo's
//! matcher) and `graspmolmo bench match`.

use std::path::PathBuf;
use std::time::Instant;

use graspmolmo_infer::{bench, InferError};

use super::{open_image, parse_pixel};

/// `graspmolmo match`.
#[derive(clap::Args)]
pub struct MatchCmd {
    /// Camera-frame cloud, [N, 3] or [H, W, 3] .npy (metres).
    #[arg(long, conflicts_with = "depth", required_unless_present = "depth")]
    cloud: Option<PathBuf>,
    /// Depth image instead of a cloud: 16-bit PNG or [H, W] .npy.
    #[arg(long)]
    depth: Option<PathBuf>,
    /// Metres per depth unit (0.001 for millimetre PNGs).
    #[arg(long, default_value_t = 0.001)]
    depth_scale: f64,
    /// Accept an 8-bit depth PNG, its 0-255 values as raw depth units (refused otherwise).
    #[arg(long, requires = "depth")]
    depth_8bit: bool,
    /// {"fx","fy","cx","cy"} or {"K": 3x3} JSON.
    #[arg(long)]
    intrinsics: PathBuf,
    /// Candidate grasps, [K, 4, 4] .npy, camera frame, ACRONYM/Franka convention.
    #[arg(long)]
    grasps: PathBuf,
    /// Predicted pixel "U,V" (column, row).
    #[arg(long, value_parser = parse_pixel, allow_hyphen_values = true)]
    point: [f64; 2],
    /// Drop candidates whose grasp point is a fallback farther than this (metres).
    #[arg(long)]
    max_fallback_distance: Option<f64>,
    /// Gripper geometry JSON (half_span, half_thickness, palm_depth, finger_tip_depth); Franka hand by default.
    #[arg(long)]
    gripper: Option<PathBuf>,
    /// RGB image to draw the match on (with --overlay).
    #[arg(long, requires = "overlay")]
    rgb: Option<PathBuf>,
    /// Where to write the overlay PNG.
    #[arg(long, requires = "rgb")]
    overlay: Option<PathBuf>,
    /// Print {"chosen", "ranking"} as JSON.
    #[arg(long)]
    json: bool,
}

impl MatchCmd {
    pub fn run(self) -> anyhow::Result<u8> {
        let MatchCmd {
            cloud,
            depth,
            depth_scale,
            depth_8bit,
            intrinsics,
            grasps,
            point,
            max_fallback_distance,
            gripper,
            rgb,
            overlay,
            json,
        } = self;
        use graspmolmo_data::{geometry::read_grasps, GripperGeometry, Intrinsics, PointCloud};
        use graspmolmo_infer::matcher::{match_grasp, MatchOptions};
        let k = Intrinsics::from_file(&intrinsics).map_err(InferError::from)?;
        let cloud = match (cloud, depth) {
            (Some(c), _) => PointCloud::from_npy(&c).map_err(InferError::from)?,
            (None, Some(d)) => super::open_depth(&d, depth_scale, depth_8bit)?.to_cloud(&k),
            (None, None) => {
                return Err(super::bad_arg(
                    "input",
                    "give --cloud FILE.npy or --depth FILE".into(),
                ))
            }
        };
        let candidates = read_grasps(&grasps).map_err(InferError::from)?;
        let gripper = match gripper {
            Some(p) => GripperGeometry::from_file(&p).map_err(InferError::from)?,
            None => GripperGeometry::default(),
        };
        let opts = MatchOptions {
            gripper,
            max_fallback_distance,
        };
        let result =
            match_grasp(&cloud, &k, &candidates, point, &opts).map_err(InferError::from)?;
        if let (Some(rgb), Some(out)) = (rgb, overlay) {
            let img = open_image(&rgb)?;
            let drawn = graspmolmo_infer::draw::draw_match(
                &img,
                &k,
                &result.ranking,
                Some(&candidates[result.chosen]),
                Some(point),
                &gripper,
            );
            let png = drawn.encode_png().map_err(InferError::from)?;
            graspmolmo_weights::fsutil::write_atomic(&out, &png).map_err(InferError::from)?;
        }
        for w in &result.warnings {
            eprintln!("warning: {w}");
        }
        if json {
            println!("{}", serde_json::to_string(&result)?);
        } else {
            let m = candidates[result.chosen].m;
            println!(
                "chosen grasp {} (pixel distance {:.3})",
                result.chosen,
                result.ranking[0].pixel_distance.unwrap_or(f64::NAN)
            );
            for row in m {
                println!(
                    "  {:>10.6} {:>10.6} {:>10.6} {:>10.6}",
                    row[0], row[1], row[2], row[3]
                );
            }
        }
        Ok(0)
    }
}

/// `graspmolmo bench match`: index build and matching on synthetic depth frames, then the worst
/// cases of a wrong unit or frame: `far_candidates` candidates against the same cloud in
/// millimetres, and translated by 100 m (every candidate takes the nearest-point fallback).
pub fn run_bench_match(
    width: usize,
    height: usize,
    candidates: &[usize],
    far_candidates: usize,
    runs: usize,
    json: bool,
) -> anyhow::Result<u8> {
    use graspmolmo_infer::matcher::{match_indexed, CloudIndex, MatchOptions, PointSource};
    let mut cases: Vec<(&str, usize, f64)> =
        candidates.iter().map(|&k| ("normal", k, 1.0)).collect();
    if far_candidates > 0 {
        cases.push(("cloud in mm", far_candidates, 1000.0));
        cases.push(("cloud 100 m away", far_candidates, -100.0));
    }
    let mut rows = Vec::new();
    for (scene, kk, change) in cases {
        let (mut cloud, k, grasps) = bench::synthetic_scene(width, height, kk, 42);
        for p in &mut cloud.points {
            if change > 0.0 {
                *p = p.map(|v| v * change);
            } else {
                p[0] -= change;
            }
        }
        let (mut build, mut matching) = (Vec::new(), Vec::new());
        let (mut fallbacks, mut warned) = (0, false);
        for _ in 0..runs.max(1) {
            let t = Instant::now();
            let index = CloudIndex::build(&cloud).map_err(InferError::from)?;
            build.push(t.elapsed().as_secs_f64());
            let t = Instant::now();
            let r = match_indexed(
                &index,
                &k,
                &grasps,
                [width as f64 / 2.0, height as f64 / 2.0],
                &MatchOptions::default(),
            )
            .map_err(InferError::from)?;
            matching.push(t.elapsed().as_secs_f64());
            fallbacks = r
                .ranking
                .iter()
                .filter(|c| matches!(c.source, PointSource::Fallback { .. }))
                .count();
            warned = !r.warnings.is_empty();
        }
        rows.push((
            scene,
            cloud.len(),
            kk,
            bench::median(&build),
            bench::median(&matching),
            fallbacks,
            warned,
        ));
    }
    let rss = graspmolmo_model::peak_rss_bytes();
    if json {
        let v: Vec<_> = rows
            .iter()
            .map(|(s, n, k, b, m, f, w)| {
                serde_json::json!({"scene": s, "points": n, "candidates": k, "build_s": b,
                    "match_s": m, "fallbacks": f, "warned": w})
            })
            .collect();
        println!("{}", serde_json::json!({"cases": v, "peak_rss_bytes": rss}));
    } else {
        println!(
            "| scene | points | candidates | index build | match | total | fallbacks | warning |"
        );
        println!("|---|---|---|---|---|---|---|---|");
        for (s, n, k, b, m, f, w) in rows {
            println!(
                "| {s} | {n} | {k} | {:.1} ms | {:.1} ms | {:.1} ms | {f} | {} |",
                b * 1e3,
                m * 1e3,
                (b + m) * 1e3,
                if w { "yes" } else { "no" }
            );
        }
        if let Some(b) = rss {
            println!(
                "peak RSS of the whole run: {:.1} MiB",
                b as f64 / (1u64 << 20) as f64
            );
        }
    }
    Ok(0)
}
