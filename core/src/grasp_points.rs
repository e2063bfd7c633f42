//! Grasp points (`docs/design/graspmolmo-pipeline.md` §2.4): a grasp's point is the cloud point inside
//! its finger volume nearest the palm point, else the nearest cloud point (the reference's
//! `get_grasp_points`, lowest row on ties). [`CloudIndex`] answers both exactly with a voxel
//! grid: O(N) build, per grasp the points under the box's bounds; the nearest-point fallback
//! searches cubic shells of cells while they are cheap and switches to a k-d tree (built on first
//! need) when the shells would cost more, so a cloud far from the grasps (other units, another
//! frame) stays exact and bounded. The box test runs in f64.

use crate::{CameraFromGrasp, GripperGeometry, PointCloud};

/// Points closer to the camera plane than this never take part (their projection is unstable).
pub const MIN_Z: f64 = 1e-6;

/// Why a cloud cannot be indexed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CloudError {
    #[error("the point cloud is empty")]
    EmptyCloud,
    #[error("none of the {total} cloud points is usable (all non-finite or at z <= 0)")]
    NoValidPoints { total: usize },
}

/// Where a candidate's grasp point came from.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum PointSource {
    /// The nearest of `count` cloud points inside the finger volume.
    InVolume { count: usize },
    /// The volume was empty: the nearest cloud point, `distance` metres from the palm point.
    Fallback { distance: f64 },
}

/// The usable cloud points bucketed in a uniform voxel grid, points stored contiguously per
/// cell (f64, cell-sorted) with their rows in the input cloud. A k-d tree (kiddo) was tried first
/// and gave the same answers, but its radius queries plus random access into the point array
/// cost 42 us per candidate against about 10 us here; the box query visits only the cells under
/// the box's axis-aligned bounds and tests contiguous points.
pub struct CloudIndex {
    points: Vec<[f64; 3]>,
    rows: Vec<usize>,
    /// Cell key -> range of `points`.
    cells: std::collections::HashMap<u64, (u32, u32), CellHasher>,
    /// Cell edge in metres.
    cell: f64,
    /// Bounds of the occupied cells, to stop nearest-neighbour shells.
    lo: [i64; 3],
    hi: [i64; 3],
    /// The exact nearest-point search for queries the shells would make slow.
    tree: std::sync::OnceLock<KdTree>,
}

/// Edge of a grid cell: about a third of the finger volume's extent.
const CELL: f64 = 0.02;

/// Cells per axis the key packs (21 bits); clouds wider than this many default cells get
/// larger cells.
const KEY_CELLS: i64 = 1 << 21;

/// Cells a nearest-point search may visit in shells before it switches to the k-d tree (at
/// least; it grows with the cloud, as the tree's cost does).
const SHELL_BUDGET: u64 = 8192;

/// Multiply-shift hashing of packed cell keys (keys are already well mixed by the packing).
#[derive(Default, Clone, Copy)]
pub struct CellHasher(u64);

impl std::hash::Hasher for CellHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ b as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (v ^ (v >> 29)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

impl std::hash::BuildHasher for CellHasher {
    type Hasher = CellHasher;
    fn build_hasher(&self) -> CellHasher {
        CellHasher(0)
    }
}

fn cell_of(p: &[f64; 3], cell: f64) -> [i64; 3] {
    [0, 1, 2].map(|i| (p[i] / cell).floor() as i64)
}

/// The packed key of cell `c`, relative to the lowest occupied cell `lo` (21 bits per axis; the
/// cell size is chosen so that every occupied cell fits).
fn key(c: [i64; 3], lo: [i64; 3]) -> u64 {
    let m = |a: usize| ((c[a] - lo[a]).clamp(0, KEY_CELLS - 1)) as u64;
    m(0) | (m(1) << 21) | (m(2) << 42)
}

impl std::fmt::Debug for CloudIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "CloudIndex({} points in {} cells)",
            self.points.len(),
            self.cells.len()
        )
    }
}

/// A candidate's grasp point before projection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspPoint {
    pub point: [f64; 3],
    pub cloud_index: usize,
    pub source: PointSource,
}

fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// Lexicographic (distance, row) minimum: the reference's first-index rule on ties.
fn better(d: f64, row: usize, best: Option<(f64, usize)>) -> bool {
    best.is_none_or(|(bd, br)| d < bd || (d == bd && row < br))
}

impl CloudIndex {
    /// Indexes the finite points with z > [`MIN_Z`].
    pub fn build(cloud: &PointCloud) -> Result<Self, CloudError> {
        if cloud.is_empty() {
            return Err(CloudError::EmptyCloud);
        }
        let valid: Vec<usize> = (0..cloud.len())
            .filter(|&i| {
                cloud.points[i].iter().all(|v| v.is_finite()) && cloud.points[i][2] > MIN_Z
            })
            .collect();
        if valid.is_empty() {
            return Err(CloudError::NoValidPoints { total: cloud.len() });
        }
        // Cells of 2 cm, larger only for a cloud wider than the key's range (about 40 km).
        let (mut pmin, mut pmax) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for &i in &valid {
            for a in 0..3 {
                pmin[a] = pmin[a].min(cloud.points[i][a]);
                pmax[a] = pmax[a].max(cloud.points[i][a]);
            }
        }
        let widest = (0..3)
            .map(|a| pmax[a] - pmin[a])
            .fold(0.0, f64::max)
            .min(f64::MAX);
        let cell = CELL.max(widest / (KEY_CELLS / 2) as f64);
        let lo = cell_of(&pmin, cell);
        let hi = cell_of(&pmax, cell);
        // Counting sort by cell: count, prefix sums, scatter (rows stay ascending within a cell).
        let keys: Vec<u64> = valid
            .iter()
            .map(|&i| key(cell_of(&cloud.points[i], cell), lo))
            .collect();
        let mut cells: std::collections::HashMap<u64, (u32, u32), CellHasher> = Default::default();
        for &k in &keys {
            cells.entry(k).or_insert((0, 0)).1 += 1;
        }
        let mut offset = 0u32;
        for v in cells.values_mut() {
            let n = v.1;
            *v = (offset, offset);
            offset += n;
        }
        let mut points = vec![[0.0; 3]; valid.len()];
        let mut rows = vec![0usize; valid.len()];
        for (&i, &k) in valid.iter().zip(&keys) {
            if let Some(v) = cells.get_mut(&k) {
                points[v.1 as usize] = cloud.points[i];
                rows[v.1 as usize] = i;
                v.1 += 1;
            }
        }
        Ok(Self {
            points,
            rows,
            cells,
            cell,
            lo,
            hi,
            tree: std::sync::OnceLock::new(),
        })
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Points of the cells in the inclusive cell range `a..=b` (clipped to the occupied cells).
    fn for_cells(&self, a: [i64; 3], b: [i64; 3], mut f: impl FnMut(usize)) {
        for x in a[0].max(self.lo[0])..=b[0].min(self.hi[0]) {
            for y in a[1].max(self.lo[1])..=b[1].min(self.hi[1]) {
                for z in a[2].max(self.lo[2])..=b[2].min(self.hi[2]) {
                    if let Some(&(s, e)) = self.cells.get(&key([x, y, z], self.lo)) {
                        (s as usize..e as usize).for_each(&mut f);
                    }
                }
            }
        }
    }

    /// Points of the occupied cells at max-norm distance exactly `r` from cell `c` (one cubic
    /// shell), visiting only the shell's cells.
    fn for_shell(&self, c: [i64; 3], r: i64, mut f: impl FnMut(usize)) {
        if r == 0 {
            return self.for_cells(c, c, f);
        }
        let (x0, x1) = ((c[0] - r).max(self.lo[0]), (c[0] + r).min(self.hi[0]));
        let (y0, y1) = ((c[1] - r).max(self.lo[1]), (c[1] + r).min(self.hi[1]));
        let (z0, z1) = ((c[2] - r).max(self.lo[2]), (c[2] + r).min(self.hi[2]));
        for x in x0..=x1 {
            for y in y0..=y1 {
                let on_side = (x - c[0]).abs() == r || (y - c[1]).abs() == r;
                let mut visit = |z: i64| {
                    if let Some(&(s, e)) = self.cells.get(&key([x, y, z], self.lo)) {
                        (s as usize..e as usize).for_each(&mut f);
                    }
                };
                if on_side {
                    (z0..=z1).for_each(&mut visit);
                } else {
                    for z in [c[2] - r, c[2] + r] {
                        if (z0..=z1).contains(&z) {
                            visit(z);
                        }
                    }
                }
            }
        }
    }

    /// How many cells (occupied or not) [`for_shell`](Self::for_shell) looks up for `(c, r)`.
    fn shell_cells(&self, c: [i64; 3], r: i64) -> u64 {
        let cube = |r: i64| -> u64 {
            if r < 0 {
                return 0;
            }
            (0..3)
                .map(|a| {
                    let lo = c[a].saturating_sub(r).max(self.lo[a]);
                    let hi = c[a].saturating_add(r).min(self.hi[a]);
                    (hi - lo + 1).max(0) as u64
                })
                .fold(1u64, |p, n| p.saturating_mul(n))
        };
        cube(r).saturating_sub(cube(r - 1))
    }

    /// Calls `f(point, row)` for the indexed points in the cells overlapping the axis-aligned box
    /// `lo..=hi` (a superset of the points inside it).
    pub fn visit_cells(&self, lo: [f64; 3], hi: [f64; 3], mut f: impl FnMut(&[f64; 3], usize)) {
        let a = cell_of(&lo, self.cell);
        let b = cell_of(&hi, self.cell);
        self.for_cells(a, b, |k| f(&self.points[k], self.rows[k]));
    }

    /// The grasp point of one (rigid) candidate.
    pub fn grasp_point(&self, grasp: &CameraFromGrasp, gripper: &GripperGeometry) -> GraspPoint {
        let r = grasp.rotation();
        let t = grasp.translation();
        let z = grasp.axis(2);
        let along = |d: f64| [t[0] + d * z[0], t[1] + d * z[1], t[2] + d * z[2]];
        let reference = along(gripper.palm_depth);
        let centre = along(gripper.volume_center_depth());
        let (lo, hi) = gripper.volume();
        let half = [0, 1, 2].map(|j| (hi[j] - lo[j]) / 2.0);
        // Axis-aligned bounds of the box in the camera frame, a little inflated.
        let ext = [0, 1, 2].map(|i| (0..3).map(|j| r[i][j].abs() * half[j]).sum::<f64>() + 1e-9);
        let a = cell_of(&[0, 1, 2].map(|i| centre[i] - ext[i]), self.cell);
        let b = cell_of(&[0, 1, 2].map(|i| centre[i] + ext[i]), self.cell);
        let mut best: Option<(f64, usize)> = None;
        let mut count = 0;
        self.for_cells(a, b, |k| {
            let p = &self.points[k];
            let d = [p[0] - t[0], p[1] - t[1], p[2] - t[2]];
            let q = [0, 1, 2].map(|j| r[0][j] * d[0] + r[1][j] * d[1] + r[2][j] * d[2]);
            if (0..3).all(|j| q[j] >= lo[j] && q[j] <= hi[j]) {
                count += 1;
                let dd = dist2(p, &reference);
                if better(dd, self.rows[k], best.map(|(bd, bk)| (bd, self.rows[bk]))) {
                    best = Some((dd, k));
                }
            }
        });
        if let Some((_, k)) = best {
            return GraspPoint {
                point: self.points[k],
                cloud_index: self.rows[k],
                source: PointSource::InVolume { count },
            };
        }
        let k = self.nearest(&reference);
        let point = self.points[k];
        GraspPoint {
            point,
            cloud_index: self.rows[k],
            source: PointSource::Fallback {
                distance: dist2(&point, &reference).sqrt(),
            },
        }
    }

    /// The nearest point to `q`, lowest row among exact ties: cubic shells of cells around `q`'s
    /// cell (starting at the first shell that reaches an occupied cell) until the best distance
    /// cannot be beaten by an unvisited cell, or the k-d tree once the shells would cost more
    /// than [`SHELL_BUDGET`] (or an eighth of the points) cell look-ups.
    fn nearest(&self, q: &[f64; 3]) -> usize {
        let c = cell_of(q, self.cell);
        let outside = |a: usize| {
            (self.lo[a].saturating_sub(c[a]))
                .max(c[a].saturating_sub(self.hi[a]))
                .max(0)
        };
        let start = (0..3).map(outside).max().unwrap_or(0);
        let max_ring = (0..3)
            .map(|a| {
                c[a].saturating_sub(self.lo[a])
                    .abs()
                    .max(self.hi[a].saturating_sub(c[a]).abs())
            })
            .max()
            .unwrap_or(0);
        let mut budget = SHELL_BUDGET.max(self.points.len() as u64 / 8);
        let mut best: Option<(f64, usize)> = None;
        for ring in start..=max_ring {
            let cost = self.shell_cells(c, ring);
            if cost > budget {
                return self.tree().nearest(&self.points, &self.rows, q);
            }
            budget -= cost;
            self.for_shell(c, ring, |k| {
                let d = dist2(&self.points[k], q);
                if better(d, self.rows[k], best.map(|(bd, bk)| (bd, self.rows[bk]))) {
                    best = Some((d, k));
                }
            });
            // Every point outside the visited cube is farther than `ring * cell` from q.
            if let Some((d, _)) = best {
                let reach = ring as f64 * self.cell;
                if d < reach * reach {
                    break;
                }
            }
            // The cube holds every occupied cell: nothing is left to visit.
            if (0..3).all(|a| {
                c[a].saturating_sub(ring) <= self.lo[a] && c[a].saturating_add(ring) >= self.hi[a]
            }) {
                break;
            }
        }
        best.map_or(0, |(_, k)| k)
    }

    fn tree(&self) -> &KdTree {
        self.tree.get_or_init(|| KdTree::build(&self.points))
    }

    /// The nearest indexed point to `q` by brute force (lowest row on ties): the reference's rule,
    /// for tests.
    pub fn nearest_brute_force(&self, q: &[f64; 3]) -> usize {
        let mut best: Option<(f64, usize)> = None;
        for (k, p) in self.points.iter().enumerate() {
            let d = dist2(p, q);
            if better(d, self.rows[k], best.map(|(bd, bk)| (bd, self.rows[bk]))) {
                best = Some((d, k));
            }
        }
        best.map_or(0, |(_, k)| k)
    }

    /// The nearest indexed point to `q` as the matcher finds it, as `(point, cloud row)`.
    pub fn nearest_point(&self, q: &[f64; 3]) -> ([f64; 3], usize) {
        let k = self.nearest(q);
        (self.points[k], self.rows[k])
    }

    /// [`nearest_point`](Self::nearest_point) by brute force.
    pub fn nearest_point_brute_force(&self, q: &[f64; 3]) -> ([f64; 3], usize) {
        let k = self.nearest_brute_force(q);
        (self.points[k], self.rows[k])
    }
}

/// A static k-d tree over the index's points with a tight bounding box per node: `order` holds
/// point indices arranged so that every node owns a contiguous range; a node is split at its
/// median along its widest axis; nodes of at most [`KdTree::LEAF`] points are leaves.
struct KdTree {
    order: Vec<u32>,
    nodes: Vec<KdNode>,
}

struct KdNode {
    lo: usize,
    hi: usize,
    /// Child node indices (0 for a leaf: the root is never a child).
    children: [usize; 2],
    bbox: [[f64; 3]; 2],
}

/// Squared distance from `q` to the axis-aligned box `b` (0 inside).
fn box_dist2(q: &[f64; 3], b: &[[f64; 3]; 2]) -> f64 {
    (0..3)
        .map(|a| {
            let g = (b[0][a] - q[a]).max(q[a] - b[1][a]).max(0.0);
            g * g
        })
        .sum()
}

impl KdTree {
    const LEAF: usize = 16;

    fn build(points: &[[f64; 3]]) -> Self {
        let mut t = Self {
            order: (0..points.len() as u32).collect(),
            nodes: Vec::with_capacity(2 * points.len() / Self::LEAF + 1),
        };
        // (node index, lo, hi): nodes are created before their ranges are split.
        t.nodes.push(KdNode {
            lo: 0,
            hi: points.len(),
            children: [0, 0],
            bbox: [[0.0; 3]; 2],
        });
        let mut stack = vec![0usize];
        while let Some(n) = stack.pop() {
            let (lo, hi) = (t.nodes[n].lo, t.nodes[n].hi);
            let (mut mn, mut mx) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            for &i in &t.order[lo..hi] {
                for a in 0..3 {
                    mn[a] = mn[a].min(points[i as usize][a]);
                    mx[a] = mx[a].max(points[i as usize][a]);
                }
            }
            t.nodes[n].bbox = [mn, mx];
            if hi - lo <= Self::LEAF {
                continue;
            }
            let ax = (0..3)
                .max_by(|&a, &b| (mx[a] - mn[a]).total_cmp(&(mx[b] - mn[b])))
                .unwrap_or(0);
            let mid = (lo + hi) / 2;
            t.order[lo..hi].select_nth_unstable_by(mid - lo, |&i, &j| {
                points[i as usize][ax].total_cmp(&points[j as usize][ax])
            });
            let first = t.nodes.len();
            for (clo, chi) in [(lo, mid), (mid, hi)] {
                t.nodes.push(KdNode {
                    lo: clo,
                    hi: chi,
                    children: [0, 0],
                    bbox: [[0.0; 3]; 2],
                });
            }
            t.nodes[n].children = [first, first + 1];
            stack.extend([first, first + 1]);
        }
        t
    }

    /// Index (into `points`) of the point nearest `q`, the lowest `rows` entry among exact ties.
    fn nearest(&self, points: &[[f64; 3]], rows: &[usize], q: &[f64; 3]) -> usize {
        let mut best: Option<(f64, usize)> = None;
        // Depth-first, nearer child first; a node is entered only when its box is not farther
        // than the best distance (equal distances are entered, for the tie rule).
        let mut stack: Vec<(usize, f64)> = vec![(0, box_dist2(q, &self.nodes[0].bbox))];
        while let Some((n, bound)) = stack.pop() {
            if best.is_some_and(|(bd, _)| bound > bd) {
                continue;
            }
            let node = &self.nodes[n];
            if node.children[0] == 0 {
                for &i in &self.order[node.lo..node.hi] {
                    let k = i as usize;
                    let d = dist2(&points[k], q);
                    if better(d, rows[k], best.map(|(bd, bk)| (bd, rows[bk]))) {
                        best = Some((d, k));
                    }
                }
                continue;
            }
            let [a, b] = node.children;
            let (da, db) = (
                box_dist2(q, &self.nodes[a].bbox),
                box_dist2(q, &self.nodes[b].bbox),
            );
            if da <= db {
                stack.push((b, db));
                stack.push((a, da));
            } else {
                stack.push((a, da));
                stack.push((b, db));
            }
        }
        best.map_or(0, |(_, k)| k)
    }
}
