//! A synthetic PRISM set in the released layout (§3.7-§3.9), for benchmarks of the data path at
//! realistic sizes: `PRISM-test/*.tar` of gzip-compressed `<scene_id>.hdf5` scenes (views of a
//! tilted, bumpy table seen by a 60-degree camera, obs grasps on its surface) and a `test.csv` with
//! one row per obs. Content is seeded and not meant to be looked at.

use std::path::Path;

use crate::datasets::prism::CSV_COLUMNS;
use crate::rng::SplitMix64;
use crate::{DataError, Intrinsics, Result};

/// Size of the set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SyntheticPrism {
    pub scenes: usize,
    pub views: usize,
    pub obs_per_view: usize,
    pub width: usize,
    pub height: usize,
    /// Scenes per tar shard.
    pub scenes_per_tar: usize,
    pub seed: u64,
}

impl Default for SyntheticPrism {
    fn default() -> Self {
        Self {
            scenes: 10,
            views: 10,
            obs_per_view: 20,
            width: 640,
            height: 480,
            scenes_per_tar: 8,
            seed: 1,
        }
    }
}

fn io(path: &Path, e: impl std::fmt::Display) -> DataError {
    DataError::Dataset {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

impl SyntheticPrism {
    /// Writes the set under `root` (created); returns the number of CSV rows.
    pub fn write(&self, root: &Path) -> Result<usize> {
        let tars = root.join("PRISM-test");
        std::fs::create_dir_all(&tars).map_err(|e| io(&tars, e))?;
        std::fs::create_dir_all(root.join("PRISM-train")).map_err(|e| io(root, e))?;
        let csv_path = root.join("test.csv");
        let mut csv = csv::WriterBuilder::new()
            .terminator(csv::Terminator::CRLF)
            .from_path(&csv_path)
            .map_err(|e| io(&csv_path, e))?;
        csv.write_record(CSV_COLUMNS)
            .map_err(|e| io(&csv_path, e))?;
        let mut rng = SplitMix64(self.seed);
        let mut rows = 0;
        let mut builder: Option<(std::path::PathBuf, tar::Builder<std::fs::File>)> = None;
        for s in 0..self.scenes {
            if s % self.scenes_per_tar.max(1) == 0 {
                if let Some((p, b)) = builder.take() {
                    b.into_inner().map_err(|e| io(&p, e))?;
                }
                let p = tars.join(format!(
                    "test_shard_{:03}.tar",
                    s / self.scenes_per_tar.max(1)
                ));
                let f = std::fs::File::create(&p).map_err(|e| io(&p, e))?;
                builder = Some((p, tar::Builder::new(f)));
            }
            let scene_id = format!("{:016x}{:016x}", rng.next_u64(), rng.next_u64());
            let bytes = self.scene_bytes(&mut rng)?;
            let name = format!("{scene_id}.hdf5");
            if let Some((p, b)) = builder.as_mut() {
                let mut header = tar::Header::new_ustar();
                header.set_size(bytes.len() as u64);
                header.set_mode(0o644);
                header.set_mtime(1_735_689_600);
                header.set_cksum();
                b.append_data(&mut header, &name, bytes.as_slice())
                    .map_err(|e| io(p, e))?;
            }
            for v in 0..self.views {
                for o in 0..self.obs_per_view {
                    csv.write_record([
                        name.as_str(),
                        scene_id.as_str(),
                        &format!("view_{v}"),
                        &format!("obs_{o}"),
                        "hand me the object",
                        "The grasp is on the side.",
                        "The grasp is on the side.",
                    ])
                    .map_err(|e| io(&csv_path, e))?;
                    rows += 1;
                }
            }
        }
        if let Some((p, b)) = builder.take() {
            b.into_inner().map_err(|e| io(&p, e))?;
        }
        csv.flush().map_err(|e| io(&csv_path, e))?;
        Ok(rows)
    }

    /// One scene's HDF5 bytes.
    fn scene_bytes(&self, rng: &mut SplitMix64) -> Result<Vec<u8>> {
        let (w, h) = (self.width, self.height);
        let f = 0.5 * w as f64 / (30f64.to_radians()).tan();
        let k = Intrinsics::new(f, f, w as f64 / 2.0, h as f64 / 2.0)?;
        let mut file = hdf5_pure::FileBuilder::new();
        for v in 0..self.views {
            let (tilt, phase) = (0.2 + 0.3 * rng.next_f64(), 6.0 * rng.next_f64());
            let mut xyz = Vec::with_capacity(w * h * 3);
            let mut rgb = Vec::with_capacity(w * h * 3);
            for y in 0..h {
                for x in 0..w {
                    let (fx, fy) = (x as f64 / w as f64, y as f64 / h as f64);
                    let d = 0.6 + tilt * fy + 0.02 * (12.0 * fx + phase).sin() * (9.0 * fy).cos();
                    let p = k.back_project(x as f64, y as f64, d as f32);
                    xyz.extend(p.map(|c| c as f32));
                    let shade = (40.0 + 180.0 * fy + 30.0 * (20.0 * fx).sin()) as u8;
                    rgb.extend([shade, shade / 2 + (x % 7) as u8, 255 - shade]);
                }
            }
            let mut view = file.create_group(&format!("view_{v}"));
            let chunk3 = [(h as u64).min(64), w as u64, 3];
            view.create_dataset("rgb")
                .with_u8_data(&rgb)
                .with_shape(&[h as u64, w as u64, 3])
                .with_chunks(&chunk3)
                .with_deflate(4);
            view.create_dataset("xyz")
                .with_f32_data(&xyz)
                .with_shape(&[h as u64, w as u64, 3])
                .with_chunks(&chunk3)
                .with_deflate(4);
            view.create_dataset("seg")
                .with_u32_data(&vec![1u32; w * h])
                .with_shape(&[h as u64, w as u64])
                .with_chunks(&[(h as u64).min(64), w as u64])
                .with_deflate(4);
            view.create_dataset("object_names")
                .with_vlen_strings(&["Mug_0123456789abcdef0123456789abcdef_0.02"]);
            let identity = [
                1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
            ];
            view.create_dataset("view_pose")
                .with_f64_data(&identity)
                .with_shape(&[4, 4]);
            let km: Vec<f64> = k.k.iter().flatten().copied().collect();
            view.create_dataset("cam_params")
                .with_f64_data(&km)
                .with_shape(&[3, 3]);
            for o in 0..self.obs_per_view {
                let (u, vv) = (rng.below(w), rng.below(h));
                let i = (vv * w + u) * 3;
                let p = [xyz[i] as f64, xyz[i + 1] as f64, xyz[i + 2] as f64];
                // Approach along the view ray, the palm 8 cm before the surface point.
                let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                let z = p.map(|c| c / n);
                let xa = {
                    let a = [z[1], -z[0], 0.0];
                    let m = (a[0] * a[0] + a[1] * a[1]).sqrt().max(1e-9);
                    a.map(|c| c / m)
                };
                let ya = [
                    z[1] * xa[2] - z[2] * xa[1],
                    z[2] * xa[0] - z[0] * xa[2],
                    z[0] * xa[1] - z[1] * xa[0],
                ];
                let t = [0, 1, 2].map(|j| p[j] - 0.09 * z[j]);
                let pose = [
                    xa[0], ya[0], z[0], t[0], xa[1], ya[1], z[1], t[1], xa[2], ya[2], z[2], t[2],
                    0.0, 0.0, 0.0, 1.0,
                ];
                let px = k.project(p, 1e-6).unwrap_or([u as f64, vv as f64]);
                let mut obs = view.create_group(&format!("obs_{o}"));
                obs.create_dataset("grasp_pose")
                    .with_f64_data(&pose)
                    .with_shape(&[4, 4]);
                obs.create_dataset("grasp_point").with_f64_data(&p);
                obs.create_dataset("grasp_point_px").with_f64_data(&px);
                let annot = format!(
                    "annotation_id: Mug_0123_{o}\ngrasp_description: The grasp is on the side.\n\
                     grasp_id: {o}\nobject_category: Mug\nobject_description: A mug.\nobject_id: '0123'\n"
                );
                obs.create_dataset("annot")
                    .with_vlen_strings(&[annot.as_str()]);
                view.add_group(obs.finish());
            }
            file.add_group(view.finish());
        }
        file.finish().map_err(|e| DataError::Dataset {
            path: "<synthetic scene>".into(),
            reason: e.to_string(),
        })
    }
}
