//! Contact-GraspNet as packaged in cgn-pytorch 0.4.3: three multi-scale set-abstraction levels
//! (ball queries, shared MLPs, max pooling), three feature-propagation levels (3-NN
//! interpolation), four 1x1-conv heads (confidence, two direction vectors, width) and the 6-DoF
//! grasp construction, with the package's quirks kept (PyG's self-loop edge, unused
//! `set_abstract_final`). Input: N x 3 points in a z-up world frame minus their mean.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::error::{ModelError, Result};
use crate::ops::MlpEpilogue;
use crate::point_ops::{farthest_point_sample, knn3, radius_tables};

/// The network's fixed hyper-parameters (the package's `checkpoints/config.yaml`).
#[derive(Debug, Clone, PartialEq)]
pub struct CgnConfig {
    /// FPS centres per level (2048, 512, 128).
    pub centres: [usize; 3],
    /// Ball-query radius per level and scale (metres).
    pub radii: [[f64; 3]; 3],
    /// Hidden sizes of the shared MLP per level and scale.
    pub sa_mlps: [[[usize; 3]; 3]; 3],
    /// Hidden sizes of the three feature-propagation MLPs.
    pub fp_mlps: [Vec<usize>; 3],
    /// Neighbours kept per ball query.
    pub max_neighbours: usize,
    /// Distance from the hand origin to the contact along the approach axis (metres).
    pub gripper_depth: f64,
    /// Largest opening (metres); predicted widths are clamped to [-width, width / 2].
    pub gripper_width: f64,
    /// Output sizes of the heads: confidence logit, z1, z2, width.
    pub head_outputs: [usize; 4],
    pub head_hidden: usize,
    pub bn_eps: f64,
}

impl Default for CgnConfig {
    fn default() -> Self {
        Self {
            centres: [2048, 512, 128],
            radii: [[0.02, 0.04, 0.08], [0.04, 0.08, 0.16], [0.08, 0.16, 0.32]],
            sa_mlps: [
                [[32, 32, 64], [64, 64, 128], [64, 96, 128]],
                [[64, 64, 128], [128, 128, 256], [128, 128, 256]],
                [[64, 64, 128], [128, 128, 256], [128, 128, 256]],
            ],
            fp_mlps: [vec![256, 256], vec![256, 128], vec![128, 128, 128]],
            max_neighbours: 64,
            // `cgn_pytorch.inference` passes these to the network.
            gripper_depth: 0.1034,
            gripper_width: 0.08,
            head_outputs: [1, 3, 3, 1],
            head_hidden: 128,
            bn_eps: 1e-5,
        }
    }
}

impl CgnConfig {
    /// Feature width after each set-abstraction level (sum of the scales' last layers).
    pub fn sa_width(&self, level: usize) -> usize {
        self.sa_mlps[level].iter().map(|m| m[2]).sum()
    }

    /// The smallest cloud the first FPS level can sample from.
    pub fn min_points(&self) -> usize {
        self.centres[0]
    }
}

/// How the three FPS levels are chosen.
#[derive(Debug, Clone, PartialEq)]
pub enum FpsSampling {
    /// Farthest-point sampling starting at these indices (the package draws them at random;
    /// `[0, 0, 0]` reproduces the fixtures).
    Starts([usize; 3]),
    /// Given indices per level (level 0 into the input, levels 1 and 2 into the previous level).
    Fixed([Vec<u32>; 3]),
}

impl FpsSampling {
    /// Random FPS starts from a seed, as the package does (reproducible for a given seed).
    pub fn seeded(seed: u64, n_points: usize, cfg: &CgnConfig) -> Self {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let sizes = [n_points, cfg.centres[0], cfg.centres[1]];
        FpsSampling::Starts(sizes.map(|n| rng.random_range(0..n.max(1))))
    }
}

/// `Linear -> ReLU -> BatchNorm1d (eval)`, the package's MLP layer, with the norm folded into a
/// per-channel scale and shift. The weight is kept transposed ([in, out]) for the matmul.
#[derive(Debug, Clone)]
struct MlpLayer {
    w_t: Tensor,
    bias: Tensor,
    bn: Bn,
}

fn batch_norm_affine(vb: &VarBuilder, n: usize, eps: f64) -> Result<Tensor> {
    let gamma = vb.get(n, "weight")?;
    let beta = vb.get(n, "bias")?;
    let mean = vb.get(n, "running_mean")?;
    let var = vb.get(n, "running_var")?;
    // torch's eval batch norm computes exactly this folding: alpha = gamma / sqrt(var + eps).
    let scale = gamma.broadcast_div(&(var + eps)?.sqrt()?)?;
    let shift = (beta - mean.mul(&scale)?)?;
    Ok(Tensor::stack(&[scale, shift], 0)?)
}

impl MlpLayer {
    fn new(vb: VarBuilder, in_dim: usize, out_dim: usize, eps: f64) -> Result<Self> {
        let lin = vb.pp("0");
        let w = lin.get((out_dim, in_dim), "weight")?;
        Ok(Self {
            w_t: w.t()?.contiguous()?,
            bias: lin.get(out_dim, "bias")?.unsqueeze(0)?,
            bn: Bn::new(&vb.pp("2"), out_dim, eps)?,
        })
    }

    /// The layer, then a max over groups of `pool` consecutive rows (1: none).
    fn forward_pooled(&self, x: &Tensor, pool: usize) -> Result<Tensor> {
        epilogue(&x.matmul(&self.w_t)?, None, &self.bias, &self.bn, pool)
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_pooled(x, 1)
    }
}

/// A stack of [`MlpLayer`]s under `<prefix>.<i>.{0,2}`.
#[derive(Debug, Clone)]
struct SharedMlp {
    layers: Vec<MlpLayer>,
}

impl SharedMlp {
    fn new(vb: VarBuilder, in_dim: usize, dims: &[usize], eps: f64) -> Result<Self> {
        let mut layers = Vec::with_capacity(dims.len());
        let mut d = in_dim;
        for (i, &o) in dims.iter().enumerate() {
            layers.push(MlpLayer::new(vb.pp(i.to_string()), d, o, eps)?);
            d = o;
        }
        Ok(Self { layers })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for l in &self.layers {
            h = l.forward(&h)?;
        }
        Ok(h)
    }
}

/// One scale of a set-abstraction level: PyG `PointNetConv` with message `[x_j, p_j - c_i]`,
/// the shared MLP, max over the edges.
#[derive(Debug, Clone)]
struct SaScale {
    mlp: SharedMlp,
    /// Columns of the first weight that multiply `p_j - c_i`, transposed: [3, hidden].
    w_pos_t: Tensor,
}

impl SaScale {
    fn new(vb: VarBuilder, in_feat: usize, dims: &[usize; 3], eps: f64) -> Result<Self> {
        let mlp = SharedMlp::new(vb.pp("conv.local_nn"), in_feat + 3, dims, eps)?;
        let w_pos_t = mlp.layers[0].w_t.narrow(0, in_feat, 3)?.contiguous()?;
        Ok(Self { mlp, w_pos_t })
    }

    /// `source` = [x | p] rows of the previous level ([S, C + 3]), `centres` [M, 3], `edges`
    /// [M * k] source indices (k per centre, padded by repeating an edge: max is unaffected).
    /// Centres go through in chunks so the per-edge activations stay cache- and allocator-sized.
    fn forward(
        &self,
        source: &Tensor,
        centres: &Tensor,
        edges: &Tensor,
        k: usize,
    ) -> Result<Tensor> {
        let first = &self.mlp.layers[0];
        let m = centres.dim(0)?;
        // W [x_j, p_j - c_i] + b = (W [x_j, p_j]) - (W_p c_i - b): one product per source point
        // and one per centre instead of one per edge.
        let per_source = source.matmul(&first.w_t)?;
        let per_centre = first.bias.broadcast_sub(&centres.matmul(&self.w_pos_t)?)?;
        let chunk = SA_CHUNK_CENTRES.min(m.max(1));
        let mut outs = Vec::with_capacity(m.div_ceil(chunk));
        for start in (0..m).step_by(chunk) {
            let len = chunk.min(m - start);
            let e = edges.narrow(0, start * k, len * k)?;
            let rest = &self.mlp.layers[1..];
            let pool_first = if rest.is_empty() { k } else { 1 };
            let off = per_centre.narrow(0, start, len)?;
            let mut h = epilogue(&per_source, Some(&e), &off, &first.bn, pool_first)?;
            for (i, l) in rest.iter().enumerate() {
                let pool = if i + 1 == rest.len() { k } else { 1 };
                h = l.forward_pooled(&h, pool)?;
            }
            outs.push(h);
        }
        Ok(Tensor::cat(&outs, 0)?)
    }
}

/// Centres per chunk of a set-abstraction MLP (128 x 65 edges x 128 channels = 4 MiB).
const SA_CHUNK_CENTRES: usize = 128;

/// One head: `Conv1d 1x1 -> BatchNorm1d -> Dropout (eval: identity) -> Conv1d 1x1`.
#[derive(Debug, Clone)]
struct Head {
    w0_t: Tensor,
    b0: Tensor,
    bn: Bn,
    w1_t: Tensor,
    b1: Tensor,
}

impl Head {
    fn new(vb: VarBuilder, in_dim: usize, hidden: usize, out: usize, eps: f64) -> Result<Self> {
        let c0 = vb.pp("0");
        let c1 = vb.pp("3");
        Ok(Self {
            w0_t: c0
                .get((hidden, in_dim, 1), "weight")?
                .squeeze(2)?
                .t()?
                .contiguous()?,
            b0: c0.get(hidden, "bias")?,
            bn: Bn::new(&vb.pp("1"), hidden, eps)?,
            w1_t: c1
                .get((out, hidden, 1), "weight")?
                .squeeze(2)?
                .t()?
                .contiguous()?,
            b1: c1.get(out, "bias")?,
        })
    }

    fn forward(&self, f: &Tensor) -> Result<Tensor> {
        let h = f.matmul(&self.w0_t)?.broadcast_add(&self.b0)?;
        let h = self.bn.apply(&h)?;
        Ok(h.matmul(&self.w1_t)?.broadcast_add(&self.b1)?)
    }
}

/// Everything one forward pass computes, intermediates included (they are small next to the
/// work, and tests and debugging read them).
#[derive(Debug, Clone)]
pub struct CgnOutput {
    /// FPS indices per level (level 0 into the input; 1 and 2 into the previous level).
    pub fps: [Vec<u32>; 3],
    /// Raw ball-query tables `neighbours[level][scale][centre]`, before the self-loop quirk.
    pub neighbours: [Vec<Vec<Vec<u32>>>; 3],
    /// Set-abstraction features per level: [2048, 320], [512, 640], [128, 640].
    pub sa_features: [Tensor; 3],
    /// 3-NN indices of each feature-propagation step (FP0: level 2 on itself, FP1: level 1, FP2: level 0).
    pub fp_knn: [Vec<[u32; 3]>; 3],
    /// Feature-propagation outputs: [128, 256], [512, 128], [2048, 128].
    pub fp_features: [Tensor; 3],
    /// The level-0 points (the contact points), in the input frame.
    pub points: Vec<[f32; 3]>,
    pub conf_logit: Vec<f32>,
    pub z1_raw: Vec<[f32; 3]>,
    pub z2_raw: Vec<[f32; 3]>,
    pub width_raw: Vec<f32>,
    /// `sigmoid(conf_logit)`.
    pub confidence: Vec<f32>,
    /// Width clamped to [-gripper_width, gripper_width / 2] (what the pose uses).
    pub width_clamped: Vec<f32>,
    /// `relu(width_clamped)`, the reported opening.
    pub width: Vec<f32>,
    /// Grasps (ACRONYM convention, input frame), row-major 4x4.
    pub grasps: Vec<[[f32; 4]; 4]>,
}

/// The Contact-GraspNet network (eval mode).
#[derive(Debug, Clone)]
pub struct ContactGraspNet {
    cfg: CgnConfig,
    sa: [[SaScale; 3]; 3],
    fp: [SharedMlp; 3],
    heads: [Head; 4],
    device: Device,
}

impl ContactGraspNet {
    /// Builds the modules from a var builder holding the package's `state_dict` names.
    pub fn new(cfg: &CgnConfig, vb: VarBuilder) -> Result<Self> {
        let eps = cfg.bn_eps;
        let sa_vb = vb.pp("set_abstract_msg");
        let mut in_feat = 0;
        let mut levels = Vec::with_capacity(3);
        for l in 0..3 {
            let mut scales = Vec::with_capacity(3);
            for s in 0..3 {
                scales.push(SaScale::new(
                    sa_vb.pp(format!("{l}.{s}")),
                    in_feat,
                    &cfg.sa_mlps[l][s],
                    eps,
                )?);
            }
            levels.push(array3(scales));
            in_feat = cfg.sa_width(l);
        }
        // FP inputs: interpolated coarse features + the skip features of the finer level.
        let fp_vb = vb.pp("feat_prop");
        let skips = [cfg.sa_width(2), cfg.sa_width(1), cfg.sa_width(0)];
        let mut coarse = cfg.sa_width(2);
        let mut fp = Vec::with_capacity(3);
        for (i, skip) in skips.iter().enumerate() {
            fp.push(SharedMlp::new(
                fp_vb.pp(format!("{i}.nn")),
                coarse + skip,
                &cfg.fp_mlps[i],
                eps,
            )?);
            coarse = *cfg.fp_mlps[i].last().unwrap_or(&coarse);
        }
        let head_in = 3 + coarse;
        let heads = cfg
            .head_outputs
            .iter()
            .enumerate()
            .map(|(i, &o)| {
                Head::new(
                    vb.pp(format!("multihead.{i}")),
                    head_in,
                    cfg.head_hidden,
                    o,
                    eps,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            sa: array3(levels),
            fp: array3(fp),
            heads: [
                heads[0].clone(),
                heads[1].clone(),
                heads[2].clone(),
                heads[3].clone(),
            ],
            device: vb.device().clone(),
        })
    }

    pub fn config(&self) -> &CgnConfig {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The outputs of each layer of one set-abstraction MLP on explicit edge messages
    /// `[E, C + 3]` (`[x_j, p_j - c_i]`), for checking a layer against the reference.
    pub fn debug_mlp(&self, level: usize, scale: usize, messages: &Tensor) -> Result<Vec<Tensor>> {
        let mlp = &self
            .sa
            .get(level)
            .and_then(|l| l.get(scale))
            .ok_or_else(|| ModelError::Sampling(format!("no SA level {level} scale {scale}")))?
            .mlp;
        let mut h = messages.clone();
        let mut out = Vec::with_capacity(mlp.layers.len());
        for l in &mlp.layers {
            h = l.forward(&h)?;
            out.push(h.clone());
        }
        Ok(out)
    }

    /// Runs the network on `points` (z-up world frame minus the cloud mean, as the package's
    /// training data; at most 20,000 points is what it was trained with).
    pub fn forward(&self, points: &[[f32; 3]], sampling: &FpsSampling) -> Result<CgnOutput> {
        let cfg = &self.cfg;
        check_points(points, cfg.min_points())?;
        let dev = &self.device;
        let k = cfg.max_neighbours + 1;

        let mut fps: Vec<Vec<u32>> = Vec::with_capacity(3);
        let mut neighbours = Vec::with_capacity(3);
        let mut sa_features: Vec<Tensor> = Vec::with_capacity(3);
        let mut positions: Vec<Vec<[f32; 3]>> = Vec::with_capacity(3);
        let mut src_pos: Vec<[f32; 3]> = points.to_vec();
        let mut src_feat: Option<Tensor> = None;
        let mut clock = std::time::Instant::now();
        for level in 0..3 {
            let idx = match sampling {
                FpsSampling::Starts(starts) => {
                    let start = starts[level];
                    if start >= src_pos.len() {
                        return Err(ModelError::Sampling(format!(
                            "FPS start {start} of level {level} is past its {} points",
                            src_pos.len()
                        )));
                    }
                    farthest_point_sample(&src_pos, cfg.centres[level], start)
                }
                FpsSampling::Fixed(all) => {
                    let idx = &all[level];
                    if idx.len() != cfg.centres[level] {
                        return Err(ModelError::Sampling(format!(
                            "level {level} needs {} indices, got {}",
                            cfg.centres[level],
                            idx.len()
                        )));
                    }
                    if let Some(&bad) = idx.iter().find(|&&i| i as usize >= src_pos.len()) {
                        return Err(ModelError::Sampling(format!(
                            "level {level} index {bad} is past its {} points",
                            src_pos.len()
                        )));
                    }
                    idx.clone()
                }
            };
            let centres: Vec<[f32; 3]> = idx.iter().map(|&i| src_pos[i as usize]).collect();
            let t_fps = clock.elapsed();
            let tables = radius_tables(&src_pos, &centres, &cfg.radii[level], cfg.max_neighbours);
            let t_ball = clock.elapsed();

            let pos_t = points_tensor(&src_pos, dev)?;
            let source = match &src_feat {
                Some(f) => Tensor::cat(&[f, &pos_t], 1)?,
                None => pos_t,
            };
            let centres_t = points_tensor(&centres, dev)?;
            let mut feats = Vec::with_capacity(3);
            for (scale, table) in tables.iter().enumerate() {
                let edges = edge_table(table, k);
                let edges = Tensor::from_vec(edges, table.len() * k, dev)?;
                feats.push(self.sa[level][scale].forward(&source, &centres_t, &edges, k)?);
            }
            let feat = Tensor::cat(&feats, 1)?;
            tracing::debug!(
                "CGN level {level}: FPS {:.1} ms, ball query {:.1} ms, MLPs {:.1} ms",
                t_fps.as_secs_f64() * 1e3,
                (t_ball - t_fps).as_secs_f64() * 1e3,
                (clock.elapsed() - t_ball).as_secs_f64() * 1e3
            );
            clock = std::time::Instant::now();
            src_feat = Some(feat.clone());
            sa_features.push(feat);
            neighbours.push(tables);
            fps.push(idx);
            src_pos = centres.clone();
            positions.push(centres);
        }

        // Feature propagation: level 2 onto itself, then onto level 1, then onto level 0.
        let mut fp_knn = Vec::with_capacity(3);
        let mut fp_features: Vec<Tensor> = Vec::with_capacity(3);
        let mut coarse_pos = &positions[2];
        let mut coarse_feat = sa_features[2].clone();
        for (step, fine) in [2usize, 1, 0].into_iter().enumerate() {
            let fine_pos = &positions[fine];
            let nn = knn3(coarse_pos, fine_pos);
            let interp = interpolate(&coarse_feat, &nn, coarse_pos.len(), dev)?;
            let x = Tensor::cat(&[&interp, &sa_features[fine]], 1)?;
            let out = self.fp[step].forward(&x)?;
            fp_knn.push(nn.into_iter().map(|(i, _)| i).collect());
            fp_features.push(out.clone());
            coarse_feat = out;
            coarse_pos = fine_pos;
        }

        tracing::debug!(
            "CGN feature propagation {:.1} ms",
            clock.elapsed().as_secs_f64() * 1e3
        );
        let level0 = positions[0].clone();
        let f = Tensor::cat(&[&points_tensor(&level0, dev)?, &fp_features[2]], 1)?;
        let heads: Vec<Vec<f32>> = self
            .heads
            .iter()
            .map(|h| Ok(h.forward(&f)?.flatten_all()?.to_vec1::<f32>()?))
            .collect::<Result<_>>()?;
        let conf_logit = heads[0].clone();
        let z1_raw: Vec<[f32; 3]> = heads[1]
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        let z2_raw: Vec<[f32; 3]> = heads[2]
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        let width_raw = heads[3].clone();
        let (lo, hi) = (-cfg.gripper_width as f32, (cfg.gripper_width / 2.0) as f32);
        let width_clamped: Vec<f32> = width_raw.iter().map(|w| w.clamp(lo, hi)).collect();
        let grasps = level0
            .iter()
            .zip(z1_raw.iter().zip(&z2_raw))
            .zip(&width_clamped)
            .map(|((p, (z1, z2)), &w)| build_grasp(*p, *z1, *z2, w, cfg.gripper_depth as f32))
            .collect();
        Ok(CgnOutput {
            fps: array3(fps),
            neighbours: array3(neighbours),
            sa_features: array3(sa_features),
            fp_knn: array3(fp_knn),
            fp_features: array3(fp_features),
            points: level0,
            confidence: conf_logit
                .iter()
                .map(|&l| 1.0 / (1.0 + (-l).exp()))
                .collect(),
            width: width_clamped.iter().map(|w| w.max(0.0)).collect(),
            conf_logit,
            z1_raw,
            z2_raw,
            width_raw,
            width_clamped,
            grasps,
        })
    }
}

fn array3<T>(v: Vec<T>) -> [T; 3] {
    let mut it = v.into_iter();
    match (it.next(), it.next(), it.next()) {
        (Some(a), Some(b), Some(c)) => [a, b, c],
        _ => unreachable!("array3 is only called with three elements"),
    }
}

/// Rejects clouds the sampling cannot run on: too few points, or non-finite coordinates.
fn check_points(points: &[[f32; 3]], needed: usize) -> Result<()> {
    if let Some(i) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(ModelError::NonFinitePoint { index: i });
    }
    if points.len() < needed {
        return Err(ModelError::TooFewPoints {
            found: points.len(),
            needed,
        });
    }
    Ok(())
}

fn points_tensor(p: &[[f32; 3]], dev: &Device) -> Result<Tensor> {
    Ok(Tensor::from_vec(
        p.iter().flatten().copied().collect::<Vec<f32>>(),
        (p.len(), 3),
        dev,
    )?)
}

/// PyG `PointNetConv(add_self_loops=True)` on the bipartite graph: the table's `j == i` entry is
/// dropped and the edge `j = i` (the centre's ordinal, an index into the previous level) added.
/// Every list is padded to `k` by repeating that edge, which leaves the max unchanged.
pub fn edge_table(table: &[Vec<u32>], k: usize) -> Vec<u32> {
    let mut out = Vec::with_capacity(table.len() * k);
    for (i, list) in table.iter().enumerate() {
        let start = out.len();
        out.extend(list.iter().copied().filter(|&j| j as usize != i));
        out.push(i as u32);
        out.resize(start + k, i as u32);
    }
    out
}

/// PyG `knn_interpolate`: `sum_k w_k x_k / sum_k w_k` with `w = 1 / max(d^2, 1e-16)`, written as
/// one dense [fine, coarse] weight matrix times the coarse features.
fn interpolate(
    coarse: &Tensor,
    nn: &[([u32; 3], [f32; 3])],
    n_coarse: usize,
    dev: &Device,
) -> Result<Tensor> {
    let mut w = vec![0f32; nn.len() * n_coarse];
    for (row, (idx, d2)) in nn.iter().enumerate() {
        let ws = d2.map(|d| 1.0 / d.max(1e-16));
        let sum = (ws[0] + ws[1]) + ws[2];
        for (&j, &wk) in idx.iter().zip(&ws) {
            w[row * n_coarse + j as usize] += wk / sum;
        }
    }
    let w = Tensor::from_vec(w, (nn.len(), n_coarse), dev)?;
    Ok(w.matmul(coarse)?)
}

fn norm3(v: [f32; 3]) -> f32 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn scale3(v: [f32; 3], s: f32) -> [f32; 3] {
    v.map(|c| c * s)
}

fn dot3(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The package's grasp construction, step by step in f32 (`CGN.forward` normalises and
/// orthogonalises, then `build_6d_grasps` normalises again): x = baseline, z = approach,
/// y = z x x, t = contact - depth z + (w / 2) x.
fn build_grasp(p: [f32; 3], z1: [f32; 3], z2: [f32; 3], w: f32, depth: f32) -> [[f32; 4]; 4] {
    let z1n = scale3(z1, 1.0 / norm3(z1));
    let d = dot3(z1n, z2);
    let z2o = [z2[0] - d * z1n[0], z2[1] - d * z1n[1], z2[2] - d * z1n[2]];
    let z2n = scale3(z2o, 1.0 / norm3(z2o));
    // build_6d_grasps
    let base = scale3(z1n, 1.0 / norm3(z1n));
    let inner = dot3(base, z2n);
    let appr = scale3(
        [
            z2n[0] - inner * base[0],
            z2n[1] - inner * base[1],
            z2n[2] - inner * base[2],
        ],
        1.0 / norm3(z2n),
    );
    let x = scale3(base, 1.0 / norm3(base));
    let z = scale3(appr, 1.0 / norm3(appr));
    let y = [
        z[1] * x[2] - z[2] * x[1],
        z[2] * x[0] - z[0] * x[2],
        z[0] * x[1] - z[1] * x[0],
    ];
    let y = scale3(y, 1.0 / norm3(y));
    let t = [0, 1, 2].map(|i| p[i] - depth * z[i] + (w / 2.0) * x[i]);
    [
        [x[0], y[0], z[0], t[0]],
        [x[1], y[1], z[1], t[1]],
        [x[2], y[2], z[2], t[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// Folded BatchNorm of one layer: [2, H] (scale, shift) on the device, and on the host for the
/// fused CPU kernels.
#[derive(Debug, Clone)]
struct Bn {
    t: Tensor,
    scale: Vec<f32>,
    shift: Vec<f32>,
}

impl Bn {
    fn new(vb: &VarBuilder, n: usize, eps: f64) -> Result<Self> {
        let t = batch_norm_affine(vb, n, eps)?;
        let host = t.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
        Ok(Self {
            scale: host.get(0)?.to_vec1()?,
            shift: host.get(1)?.to_vec1()?,
            t,
        })
    }

    fn apply(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.broadcast_mul(&self.t.get(0)?)?
            .broadcast_add(&self.t.get(1)?)?)
    }
}

/// The epilogue of every MLP layer, `bn(relu(x + offset))`, optionally reading `x` as rows of
/// `src` picked by `rows` (the edge gather) and optionally max-pooling groups of `pool`
/// consecutive rows (the max over a centre's edges). `offset` is [G, H]; row r uses offset row
/// `r / (R / G)`. On CPU f32 one fused parallel pass; elsewhere candle ops.
fn epilogue(
    src: &Tensor,
    rows: Option<&Tensor>,
    offset: &Tensor,
    bn: &Bn,
    pool: usize,
) -> Result<Tensor> {
    let h = src.dim(1)?;
    let r = match rows {
        Some(e) => e.dim(0)?,
        None => src.dim(0)?,
    };
    let g = offset.dim(0)?;
    if g == 0 || r % g != 0 || offset.dim(1)? != h || pool == 0 || r % pool != 0 {
        return Err(ModelError::Shape {
            what: "MLP epilogue offset",
            found: offset.dims().to_vec(),
            expected: format!("[G, {h}] with G dividing {r} (pool {pool})"),
        });
    }
    if src.device().is_cpu() && src.dtype() == DType::F32 {
        let op = MlpEpilogue {
            per: r / g,
            pool,
            scale: &bn.scale,
            shift: &bn.shift,
        };
        let (src, offset) = (src.contiguous()?, offset.contiguous()?);
        return Ok(match rows {
            Some(e) => src.apply_op3_no_bwd(&e.contiguous()?, &offset, &op)?,
            None => src.apply_op2_no_bwd(&offset, &op)?,
        });
    }
    let x = match rows {
        Some(e) => src.index_select(e, 0)?,
        None => src.clone(),
    };
    let y = x
        .reshape((g, r / g, h))?
        .broadcast_add(&offset.unsqueeze(1)?)?
        .relu()?
        .reshape((r, h))?;
    let y = bn.apply(&y)?;
    Ok(if pool > 1 {
        y.reshape((r / pool, pool, h))?.max(1)?
    } else {
        y
    })
}

/// The `state_dict` entries the network does not use: the package computes
/// `set_abstract_final` but never reads its output, and BatchNorm's step counters.
pub fn is_unused_tensor(name: &str) -> bool {
    name.starts_with("set_abstract_final.") || name.ends_with(".num_batches_tracked")
}
