//! Scene composition (§5.5): a table, a closed room, 6-11 annotated objects placed upright and
//! collision-free on the table top, one directional light, and the views: cameras sampled
//! around the table that see at least two annotated grasps passing the frustum, collision
//! (thin gripper marker against the whole scene) and occlusion rules. Every scene is seeded as
//! `f(global seed, scene index)`.

use parry3d::math::{Isometry, Point, Vector};
use parry3d::na::{Translation3, UnitQuaternion};
use parry3d::shape::{ConvexPolyhedron, Cylinder};

use super::acronym::{object_description, LibraryObject, MARKER_RADIUS, MARKER_SEGMENTS};
use super::antipodal::ObjectFromGrasp;
use super::assets::ProceduralAsset;
use super::mesh::{rotate, rotation_about, MeshCollider, PartMesh, Rotation, V3};
use crate::geometry::{
    Camera, Grasp, Intrinsics, Transform, World, WorldFromCamera, WorldFromGrasp,
};
use crate::rng::SplitMix64;
use crate::vec3::{add, cross, length, scale, sub, unit};
use crate::{DataError, Result};

/// How faithfully to reproduce the reference's camera sampling (REF-BUG of §5.5 step 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// As the released PRISM: "roll" about the camera's x axis, pitch and yaw ranges 57x too
    /// small, "yaw" about the optical axis.
    Compat,
    /// As intended: roll about the optical axis, pitch about x, yaw about y, ranges in radians.
    Fixed,
}

impl Mode {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "compat" => Some(Self::Compat),
            "fixed" => Some(Self::Fixed),
            _ => None,
        }
    }
}

/// How objects' parts are coloured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Palette {
    /// As the original's procedural stand-ins: every part of every object a random colour.
    Random,
    /// Every (category, part) its own colour of a fixed 20-colour table (Kelly's colours of
    /// maximum contrast), jittered by up to 0.04 per channel: a category is told by its colours,
    /// which a small vision tower trained from random weights can learn (the mini model's data).
    Category,
}

impl Palette {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "random" => Some(Self::Random),
            "category" => Some(Self::Category),
            _ => None,
        }
    }
}

/// The parameters of §5.5's table (`config/scene_gen.yaml`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SceneConfig {
    pub width: usize,
    pub height: usize,
    pub views: usize,
    pub min_annotations_per_view: usize,
    /// `randint(lo, hi)`: lo..hi-1 objects, capped by the number of categories.
    pub objects: (usize, usize),
    pub max_grasp_distance: f64,
    pub dfov_deg: (f64, f64),
    pub distance: (f64, f64),
    pub elevation: (f64, f64),
    pub roll: f64,
    pub pitch_fraction: f64,
    pub yaw_fraction: f64,
    pub light_temperature: (f64, f64),
    pub light_intensity: (f64, f64),
    pub light_inclination: f64,
    pub camera_tries: usize,
    pub arrangement_tries: usize,
    pub object_set_tries: usize,
    pub placement_tries: usize,
    pub mode: Mode,
    pub palette: Palette,
}

impl Default for SceneConfig {
    fn default() -> Self {
        use std::f64::consts::PI;
        Self {
            width: 640,
            height: 480,
            views: 10,
            min_annotations_per_view: 2,
            objects: (6, 12),
            max_grasp_distance: 1.0,
            dfov_deg: (60.0, 110.0),
            distance: (0.25, 1.25),
            elevation: (PI / 8.0, PI / 3.0),
            roll: PI / 8.0,
            pitch_fraction: 0.02,
            yaw_fraction: 0.05,
            light_temperature: (2000.0, 10000.0),
            light_intensity: (10.0, 25.0),
            light_inclination: PI / 3.0,
            camera_tries: 100,
            arrangement_tries: 10,
            object_set_tries: 50,
            placement_tries: 100,
            mode: Mode::Compat,
            palette: Palette::Random,
        }
    }
}

/// One annotated grasp of an asset, in the asset's mesh frame.
#[derive(Debug, Clone, PartialEq)]
pub struct AssetAnnotation {
    pub grasp_id: usize,
    pub pose: ObjectFromGrasp,
    /// The grasp point (§5.1 step 2), mesh frame.
    pub point: V3,
    pub grasp_description: String,
    pub object_description: String,
}

/// An object that scenes can hold.
#[derive(Debug, Clone)]
pub struct SceneAsset {
    pub category: String,
    pub object_id: String,
    pub mesh: PartMesh,
    pub annotations: Vec<AssetAnnotation>,
}

impl SceneAsset {
    /// A procedural asset with its library entry's annotated grasps.
    pub fn from_library(asset: &ProceduralAsset, obj: &LibraryObject) -> Self {
        let centroid = asset.mesh.centroid();
        let annotations = obj
            .sampled
            .iter()
            .map(|&g| AssetAnnotation {
                grasp_id: g,
                pose: obj.grasps[g].pose,
                point: add(obj.points[g].0, centroid),
                grasp_description: asset.grasp_descriptions[obj.grasps[g].part].clone(),
                object_description: object_description(asset),
            })
            .collect();
        Self {
            category: obj.category.clone(),
            object_id: obj.object_id.clone(),
            mesh: asset.mesh.clone(),
            annotations,
        }
    }

    /// `<Category>_<objId>`: the node name in `object_names` (§3.7).
    pub fn name(&self) -> String {
        format!("{}_{}", self.category, self.object_id)
    }
}

/// What a scene node is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeKind {
    Support,
    Floor,
    Wall,
    /// Index into the assets.
    Object(usize),
}

/// A node of the scene, in world coordinates.
pub struct SceneNode {
    pub name: String,
    pub kind: NodeKind,
    pub mesh: PartMesh,
    /// Linear RGB per part of `mesh`.
    pub part_colors: Vec<[f32; 3]>,
    pub collider: MeshCollider,
}

/// An annotated grasp of a placed object, in the world.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneAnnotation {
    /// `<Category>_<objId>_<graspId>`.
    pub annot_id: String,
    /// Index of the object's node.
    pub node: usize,
    pub category: String,
    pub object_id: String,
    pub grasp_id: usize,
    pub grasp_description: String,
    pub object_description: String,
    pub grasp: WorldFromGrasp,
    pub point: V3,
}

/// One accepted camera.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneView {
    pub dfov_deg: f64,
    pub intrinsics: Intrinsics,
    /// `T_world_cv`.
    pub world_from_camera: WorldFromCamera,
    /// Indices into the scene's annotations, in annotation order.
    pub annotations: Vec<usize>,
}

/// The scene's directional light.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneLight {
    pub temperature: f64,
    /// 0-255 floats.
    pub color: [f64; 3],
    pub intensity: f64,
    /// Unit vector towards the light; it shines along `-direction`.
    pub direction: V3,
}

/// A composed scene.
pub struct Scene {
    pub index: usize,
    pub seed: u64,
    /// 32 hex digits, from the seed (stands in for the reference's uuid4).
    pub scene_id: String,
    pub nodes: Vec<SceneNode>,
    pub annotations: Vec<SceneAnnotation>,
    pub views: Vec<SceneView>,
    pub light: SceneLight,
    /// Every node's triangles in one mesh, for the occlusion rays.
    pub world: MeshCollider,
}

/// `GRASP_LOCAL_POINTS` of §1.2: the frustum and occlusion probes of a grasp.
pub const GRASP_LOCAL_POINTS: [V3; 5] = [
    [0.041, 0.0, 0.066],
    [0.041, 0.0, 0.112],
    [0.0, 0.0, 0.066],
    [-0.041, 0.0, 0.112],
    [-0.041, 0.0, 0.066],
];

/// Occlusion tolerance of §5.5 step 5.
pub const VISIBILITY_EPS: f64 = 1e-5;
/// Clearance between the table top and a placed object.
const DROP_GAP: f64 = 0.001;
/// Erosion of the table top's support polygon.
const SUPPORT_EROSION: f64 = 0.02;

const WALL_COLORS: [u32; 12] = [
    0xE8E2D0, 0xD9D4C7, 0xC9D6DF, 0xB8C4BB, 0xEDE0C8, 0xD6C2B0, 0xA9B8C9, 0xE4D8E8, 0xCFCFCF,
    0xF2EBD9, 0xBFD1C5, 0xD8C9B5,
];

fn srgb_to_linear(c: f64) -> f32 {
    let c = c.clamp(0.0, 1.0);
    (if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }) as f32
}

fn hex_color(h: u32) -> [f32; 3] {
    [(h >> 16) & 255, (h >> 8) & 255, h & 255].map(|c| srgb_to_linear(c as f64 / 255.0))
}

/// Tanner Helland's colour-temperature approximation (§5.5 step 6), 0-255 per channel.
pub fn temperature_rgb(kelvin: f64) -> [f64; 3] {
    let t = kelvin / 100.0;
    let (r, g, b) = if t <= 66.0 {
        let b = if t <= 19.0 {
            0.0
        } else {
            138.517_731_223_1 * (t - 10.0).ln() - 305.044_792_730_7
        };
        (255.0, 99.470_802_586_1 * t.ln() - 161.119_568_166_1, b)
    } else {
        (
            329.698_727_446 * (t - 60.0).powf(-0.133_204_759_2),
            288.122_169_528_3 * (t - 60.0).powf(-0.075_514_849_2),
            255.0,
        )
    };
    [r, g, b].map(|c| c.clamp(0.0, 255.0))
}

/// The OpenGL look-at rotation of §5.5 step 5 (columns x, y, z; z from target to camera).
fn look_at_gl(camera: V3, target: V3) -> Rotation {
    let z = unit(sub(camera, target));
    let x = unit(cross(z, [0.0, 0.0, -1.0]));
    let y = cross(z, x);
    [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]]
}

fn matmul(a: &Rotation, b: &Rotation) -> Rotation {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

/// The view rotation's random delta (extrinsic x-y-z Euler angles), by mode.
fn camera_delta(cfg: &SceneConfig, dfov_rad: f64, rng: &mut SplitMix64) -> Rotation {
    let roll = rng.uniform(-cfg.roll, cfg.roll);
    match cfg.mode {
        Mode::Compat => {
            // `fraction * radians(fov)` with the fov already in radians.
            let p = cfg.pitch_fraction * dfov_rad.to_radians();
            let y = cfg.yaw_fraction * dfov_rad.to_radians();
            let (pitch, yaw) = (rng.uniform(-p, p), rng.uniform(-y, y));
            matmul(
                &rotation_about(2, yaw),
                &matmul(&rotation_about(1, pitch), &rotation_about(0, roll)),
            )
        }
        Mode::Fixed => {
            let p = cfg.pitch_fraction * dfov_rad;
            let y = cfg.yaw_fraction * dfov_rad;
            let (pitch, yaw) = (rng.uniform(-p, p), rng.uniform(-y, y));
            matmul(
                &rotation_about(2, roll),
                &matmul(&rotation_about(1, yaw), &rotation_about(0, pitch)),
            )
        }
    }
}

/// `K` of a diagonal field of view (§1.5).
pub fn intrinsics_from_dfov(dfov_rad: f64, width: usize, height: usize) -> Result<Intrinsics> {
    let (w, h) = (width as f64, height as f64);
    let f = ((w * w + h * h).sqrt() / 2.0) / (dfov_rad / 2.0).tan();
    Intrinsics::new(f, f, w / 2.0, h / 2.0)
}

fn pose<A, B>(r: &Rotation, t: V3) -> Transform<A, B> {
    Transform::from_parts(*r, t)
}

/// A parry pose of `(R, t)`.
fn isometry(r: &Rotation, t: V3) -> Isometry<f32> {
    let m = parry3d::na::Matrix3::from_fn(|i, j| r[i][j] as f32);
    Isometry::from_parts(
        Translation3::new(t[0] as f32, t[1] as f32, t[2] as f32),
        UnitQuaternion::from_matrix(&m),
    )
}

/// Whether the thin gripper marker at `grasp` touches any node (parry3d's exact test of each
/// cylinder against each node's surface).
pub fn marker_collides(nodes: &[SceneNode], grasp: &WorldFromGrasp) -> bool {
    let g = isometry(&grasp.rotation(), grasp.translation());
    MARKER_SEGMENTS.iter().any(|&(a, b)| {
        let d = sub(b, a);
        let len = length(d);
        let cyl = Cylinder::new((len / 2.0) as f32, MARKER_RADIUS as f32);
        let axis = Vector::new(d[0] as f32, d[1] as f32, d[2] as f32) / len as f32;
        let rot = UnitQuaternion::rotation_between(&Vector::y(), &axis).unwrap_or_else(|| {
            UnitQuaternion::from_axis_angle(&Vector::x_axis(), std::f32::consts::PI)
        });
        let mid = scale(add(a, b), 0.5);
        let local = Isometry::from_parts(
            Translation3::new(mid[0] as f32, mid[1] as f32, mid[2] as f32),
            rot,
        );
        let at = g * local;
        nodes.iter().any(|n| {
            parry3d::query::intersection_test(
                &at,
                &cyl,
                &Isometry::identity(),
                n.collider.trimesh(),
            )
            .unwrap_or(true)
        })
    })
}

/// Whether `p` is seen from `eye` (§5.5 step 5): the first hit of the ray towards `p` is not
/// closer than `|p - eye| - eps`; no hit counts as not visible.
pub fn visible(world: &MeshCollider, eye: V3, p: V3) -> bool {
    let d = sub(p, eye);
    let dist = length(d);
    if dist <= 0.0 {
        return false;
    }
    match world.cast(eye, scale(d, 1.0 / dist), dist + 1.0) {
        Some(hit) => hit.distance >= dist - VISIBILITY_EPS,
        None => false,
    }
}

/// The frustum rule: the grasp's five points in front of the camera and inside the image, the
/// grasp origin within `max_distance` of the camera.
pub fn in_frustum(
    view: &WorldFromCamera,
    k: &Intrinsics,
    grasp: &WorldFromGrasp,
    width: usize,
    height: usize,
    max_distance: f64,
) -> bool {
    let cam: Transform<Camera, Grasp> = view.inverse().compose(grasp);
    if length(cam.translation()) > max_distance {
        return false;
    }
    GRASP_LOCAL_POINTS.iter().all(|&q| {
        let p = cam.apply(q);
        p[2] > 0.0
            && k.project(p, 0.0).is_some_and(|[u, v]| {
                (0.0..width as f64).contains(&u) && (0.0..height as f64).contains(&v)
            })
    })
}

/// The occlusion rule: at least 3 of the 5 grasp points and the grasp point are visible.
pub fn grasp_visible(world: &MeshCollider, eye: V3, grasp: &WorldFromGrasp, point: V3) -> bool {
    let seen = GRASP_LOCAL_POINTS
        .iter()
        .filter(|&&q| visible(world, eye, grasp.apply(q)))
        .count();
    seen >= 3 && visible(world, eye, point)
}

fn node(
    name: &str,
    kind: NodeKind,
    mesh: PartMesh,
    part_colors: Vec<[f32; 3]>,
) -> Result<SceneNode> {
    let collider = mesh.collider()?;
    Ok(SceneNode {
        name: name.to_string(),
        kind,
        mesh,
        part_colors,
        collider,
    })
}

/// A quad `a b c d` (counter-clockwise seen from the side it faces) as a one-part mesh.
fn quad(part: &str, corners: [V3; 4]) -> PartMesh {
    PartMesh {
        vertices: corners.to_vec(),
        triangles: vec![[0, 1, 2], [0, 2, 3]],
        triangle_part: vec![0, 0],
        parts: vec![part.to_string()],
    }
}

/// The table: a top slab and four legs, standing on z = 0; returns it with its top height and
/// half extents.
fn table(rng: &mut SplitMix64) -> (PartMesh, f64, [f64; 2]) {
    let (hx, hy) = (rng.uniform(0.4, 0.8), rng.uniform(0.3, 0.5));
    let top = rng.uniform(0.7, 0.8);
    let slab = 0.03;
    let mut mesh = PartMesh::cuboid("top", [0.0, 0.0, top - slab / 2.0], [hx, hy, slab / 2.0]);
    for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
        let leg = PartMesh::cuboid(
            "legs",
            [sx * (hx - 0.04), sy * (hy - 0.04), (top - slab) / 2.0],
            [0.025, 0.025, (top - slab) / 2.0],
        );
        mesh.append(&leg);
    }
    (mesh, top, [hx, hy])
}

/// A placed object: its node and its pose.
struct Placement {
    asset: usize,
    rotation: Rotation,
    translation: V3,
    hull: ConvexPolyhedron,
}

fn hull_of(mesh: &PartMesh) -> Result<ConvexPolyhedron> {
    let points: Vec<Point<f32>> = mesh
        .vertices
        .iter()
        .map(|v| Point::new(v[0] as f32, v[1] as f32, v[2] as f32))
        .collect();
    ConvexPolyhedron::from_convex_hull(&points)
        .ok_or_else(|| DataError::Datagen("an object mesh has no convex hull".into()))
}

/// Places the chosen assets on the table top (upright, uniform rotation about z, uniform
/// position, 1 mm above it, each fully on the top and clear of the others' convex hulls).
fn place(
    assets: &[SceneAsset],
    hulls: &[ConvexPolyhedron],
    chosen: &[usize],
    top: f64,
    half: [f64; 2],
    cfg: &SceneConfig,
    rng: &mut SplitMix64,
) -> Vec<Placement> {
    let mut placed: Vec<Placement> = Vec::new();
    for &a in chosen {
        let (lo, hi) = assets[a].mesh.bounds();
        for _ in 0..cfg.placement_tries {
            let theta = rng.uniform(0.0, std::f64::consts::TAU);
            let r = rotation_about(2, theta);
            let x = rng.uniform(-half[0] + SUPPORT_EROSION, half[0] - SUPPORT_EROSION);
            let y = rng.uniform(-half[1] + SUPPORT_EROSION, half[1] - SUPPORT_EROSION);
            let t = [x, y, top + DROP_GAP - lo[2]];
            // The footprint's corners must stay on the top.
            let on_top = [lo[0], hi[0]].iter().all(|&cx| {
                [lo[1], hi[1]].iter().all(|&cy| {
                    let p = add(rotate(&r, [cx, cy, 0.0]), t);
                    p[0].abs() <= half[0] && p[1].abs() <= half[1]
                })
            });
            if !on_top {
                continue;
            }
            let iso = isometry(&r, t);
            let clear = placed.iter().all(|p| {
                let other = isometry(&p.rotation, p.translation);
                !parry3d::query::intersection_test(&iso, &hulls[a], &other, &p.hull).unwrap_or(true)
            });
            if clear {
                placed.push(Placement {
                    asset: a,
                    rotation: r,
                    translation: t,
                    hull: hulls[a].clone(),
                });
                break;
            }
        }
    }
    placed
}

/// Kelly's 22 colours of maximum contrast without white and black (sRGB).
const KELLY: [u32; 20] = [
    0xF3C300, 0x875692, 0xF38400, 0xA1CAF1, 0xBE0032, 0xC2B280, 0x848482, 0x008856, 0xE68FAC,
    0x0067A5, 0xF99379, 0x604E97, 0xF6A600, 0xB3446C, 0xDCD300, 0x882D17, 0x8DB600, 0x654522,
    0xE25822, 0x2B3D26,
];

/// The built-in categories in the order their parts take [`KELLY`]'s colours.
const PALETTE_CATEGORIES: [(&str, usize); 8] = [
    ("Mug", 2),
    ("Teapot", 4),
    ("Knife", 2),
    ("Spatula", 2),
    ("Bottle", 3),
    ("Pan", 2),
    ("Scissors", 3),
    ("Hammer", 2),
];

/// [`Palette::Category`]'s colours of `category`'s `n` parts: the built-in categories' parts
/// each their own table colour, another category's from the FNV-1a hash of its name.
fn category_palette(category: &str, n: usize, rng: &mut SplitMix64) -> Vec<[f32; 3]> {
    let mut offset = 0;
    let mut start = None;
    for (c, parts) in PALETTE_CATEGORIES {
        if c == category {
            start = Some(offset);
        }
        offset += parts;
    }
    let start = start.unwrap_or_else(|| crate::hash::fnv1a(category) as usize);
    (0..n)
        .map(|p| {
            let h = KELLY[(start + p) % KELLY.len()];
            // Jittered in sRGB, as part_palette draws.
            [(h >> 16) & 255, (h >> 8) & 255, h & 255]
                .map(|c| srgb_to_linear(c as f64 / 255.0 + rng.uniform(-0.04, 0.04)))
        })
        .collect()
}

fn part_palette(n: usize, rng: &mut SplitMix64) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| {
            let base = [
                rng.uniform(0.1, 0.9),
                rng.uniform(0.1, 0.9),
                rng.uniform(0.1, 0.9),
            ];
            base.map(srgb_to_linear)
        })
        .collect()
}

/// The seed of scene `index` of a run seeded `seed`.
pub fn scene_seed(seed: u64, index: usize) -> u64 {
    SplitMix64::derive(seed, index as u64)
}

/// The id of scene `index`: 32 hex digits from its seed.
pub fn scene_id(seed: u64, index: usize) -> String {
    let mut r = SplitMix64(scene_seed(seed, index) ^ 0x5CE7_E1D5);
    format!("{:016x}{:016x}", r.next_u64(), r.next_u64())
}

/// Composes scene `index` of a run seeded `seed` from `assets`.
pub fn compose(assets: &[SceneAsset], cfg: &SceneConfig, seed: u64, index: usize) -> Result<Scene> {
    if assets.is_empty() {
        return Err(DataError::Datagen(
            "no assets to compose scenes from".into(),
        ));
    }
    let scene_seed = scene_seed(seed, index);
    let mut rng = SplitMix64(scene_seed);
    let hulls = assets
        .iter()
        .map(|a| hull_of(&a.mesh))
        .collect::<Result<Vec<_>>>()?;
    // One instance per category: the assets grouped by category.
    let mut categories: Vec<&str> = assets.iter().map(|a| a.category.as_str()).collect();
    categories.sort_unstable();
    categories.dedup();
    for _ in 0..cfg.object_set_tries {
        let lo = cfg.objects.0.min(categories.len());
        let hi = cfg
            .objects
            .1
            .saturating_sub(1)
            .clamp(lo, categories.len().max(lo));
        let n = lo + rng.below(hi - lo + 1);
        let mut pool = categories.clone();
        let mut chosen = Vec::with_capacity(n);
        for _ in 0..n.min(pool.len()) {
            let c = pool.remove(rng.below(pool.len()));
            let instances: Vec<usize> = (0..assets.len())
                .filter(|&i| assets[i].category == c)
                .collect();
            chosen.push(instances[rng.below(instances.len())]);
        }
        for _ in 0..cfg.arrangement_tries {
            if let Some(mut scene) =
                arrange(assets, &hulls, &chosen, cfg, &mut rng, scene_seed, index)?
            {
                scene.scene_id = scene_id(seed, index);
                return Ok(scene);
            }
        }
    }
    Err(DataError::Datagen(format!(
        "scene {index} (seed {scene_seed}): no arrangement gave {} views of {} visible grasps \
         after {} object sets",
        cfg.views, cfg.min_annotations_per_view, cfg.object_set_tries
    )))
}

fn arrange(
    assets: &[SceneAsset],
    hulls: &[ConvexPolyhedron],
    chosen: &[usize],
    cfg: &SceneConfig,
    rng: &mut SplitMix64,
    seed: u64,
    index: usize,
) -> Result<Option<Scene>> {
    let (table_mesh, top, half) = table(rng);
    let wood = hex_color(0x8B6A4A);
    let mut nodes = vec![node(
        "support",
        NodeKind::Support,
        table_mesh,
        vec![wood, wood],
    )?];
    // Room: at least the table plus 2 m, centred anywhere that keeps the table inside.
    let w = rng.uniform(4.0, 10.0).max(2.0 * half[0] + 2.0);
    let d = rng.uniform(4.0, 10.0).max(2.0 * half[1] + 2.0);
    let cx = rng.uniform(-(w / 2.0 - half[0]), w / 2.0 - half[0]);
    let cy = rng.uniform(-(d / 2.0 - half[1]), d / 2.0 - half[1]);
    let (fx, fy) = ((w + 0.2) / 2.0, (d + 0.2) / 2.0);
    let floor_color = {
        let g = rng.uniform(0.25, 0.6);
        [g, g * 0.9, g * 0.8].map(srgb_to_linear)
    };
    nodes.push(node(
        "floor",
        NodeKind::Floor,
        quad(
            "floor",
            [
                [cx - fx, cy - fy, 0.0],
                [cx + fx, cy - fy, 0.0],
                [cx + fx, cy + fy, 0.0],
                [cx - fx, cy + fy, 0.0],
            ],
        ),
        vec![floor_color],
    )?);
    let wall_color = hex_color(WALL_COLORS[rng.below(WALL_COLORS.len())]);
    let zh = top + 2.0;
    let (x0, x1, y0, y1) = (cx - w / 2.0, cx + w / 2.0, cy - d / 2.0, cy + d / 2.0);
    let walls = [
        (
            "x_pos_wall",
            [[x1, y0, 0.0], [x1, y1, 0.0], [x1, y1, zh], [x1, y0, zh]],
        ),
        (
            "x_neg_wall",
            [[x0, y1, 0.0], [x0, y0, 0.0], [x0, y0, zh], [x0, y1, zh]],
        ),
        (
            "y_pos_wall",
            [[x1, y1, 0.0], [x0, y1, 0.0], [x0, y1, zh], [x1, y1, zh]],
        ),
        (
            "y_neg_wall",
            [[x0, y0, 0.0], [x1, y0, 0.0], [x1, y0, zh], [x0, y0, zh]],
        ),
    ];
    for (name, corners) in walls {
        nodes.push(node(
            name,
            NodeKind::Wall,
            quad(name, corners),
            vec![wall_color],
        )?);
    }
    let placed = place(assets, hulls, chosen, top, half, cfg, rng);
    // The original retries with fewer than two objects placed; a one-object config needs one.
    if placed.len() < cfg.objects.0.clamp(1, 2) {
        return Ok(None);
    }
    let mut annotations = Vec::new();
    for p in &placed {
        let asset = &assets[p.asset];
        let world_from_object: Transform<World, super::antipodal::Object> =
            pose(&p.rotation, p.translation);
        let colors = match cfg.palette {
            Palette::Random => part_palette(asset.mesh.parts.len(), rng),
            Palette::Category => category_palette(&asset.category, asset.mesh.parts.len(), rng),
        };
        let mesh = asset.mesh.clone().transformed(&p.rotation, p.translation);
        let node_index = nodes.len();
        nodes.push(node(
            &asset.name(),
            NodeKind::Object(p.asset),
            mesh,
            colors,
        )?);
        for a in &asset.annotations {
            annotations.push(SceneAnnotation {
                annot_id: format!("{}_{}_{}", asset.category, asset.object_id, a.grasp_id),
                node: node_index,
                category: asset.category.clone(),
                object_id: asset.object_id.clone(),
                grasp_id: a.grasp_id,
                grasp_description: a.grasp_description.clone(),
                object_description: a.object_description.clone(),
                grasp: world_from_object.compose(&a.pose),
                point: world_from_object.apply(a.point),
            });
        }
    }
    let mut world_mesh = PartMesh::default();
    for n in &nodes {
        world_mesh.append(&n.mesh);
    }
    let world = world_mesh.collider()?;
    // Collision is a property of the grasp in the scene: computed once per annotation.
    let mut collides: Vec<Option<bool>> = vec![None; annotations.len()];
    let mut views = Vec::with_capacity(cfg.views);
    for _ in 0..cfg.views {
        let dfov_deg = rng.uniform(cfg.dfov_deg.0, cfg.dfov_deg.1);
        let dfov = dfov_deg.to_radians();
        let k = intrinsics_from_dfov(dfov, cfg.width, cfg.height)?;
        let mut accepted = None;
        for _ in 0..cfg.camera_tries {
            let target = [
                rng.uniform(-half[0] + SUPPORT_EROSION, half[0] - SUPPORT_EROSION),
                rng.uniform(-half[1] + SUPPORT_EROSION, half[1] - SUPPORT_EROSION),
                top,
            ];
            let dist = rng.uniform(cfg.distance.0, cfg.distance.1);
            let elevation = rng.uniform(cfg.elevation.0, cfg.elevation.1);
            let azimuth = rng.uniform(0.0, std::f64::consts::TAU);
            let inc = std::f64::consts::FRAC_PI_2 - elevation;
            let eye = add(
                target,
                scale(
                    [
                        inc.sin() * azimuth.cos(),
                        inc.sin() * azimuth.sin(),
                        inc.cos(),
                    ],
                    dist,
                ),
            );
            let r_gl = matmul(&look_at_gl(eye, target), &camera_delta(cfg, dfov, rng));
            // T_world_cv = T_world_gl F, F = diag(1, -1, -1).
            let r_cv: Rotation = std::array::from_fn(|i| [r_gl[i][0], -r_gl[i][1], -r_gl[i][2]]);
            let view: WorldFromCamera = pose(&r_cv, eye);
            let mut kept = Vec::new();
            for (i, a) in annotations.iter().enumerate() {
                if !in_frustum(
                    &view,
                    &k,
                    &a.grasp,
                    cfg.width,
                    cfg.height,
                    cfg.max_grasp_distance,
                ) {
                    continue;
                }
                let hit = *collides[i].get_or_insert_with(|| marker_collides(&nodes, &a.grasp));
                if hit || !grasp_visible(&world, eye, &a.grasp, a.point) {
                    continue;
                }
                kept.push(i);
            }
            if kept.len() >= cfg.min_annotations_per_view {
                accepted = Some(SceneView {
                    dfov_deg,
                    intrinsics: k,
                    world_from_camera: view,
                    annotations: kept,
                });
                break;
            }
        }
        match accepted {
            Some(v) => views.push(v),
            None => return Ok(None),
        }
    }
    let temperature = rng.uniform(cfg.light_temperature.0, cfg.light_temperature.1);
    let intensity = rng.uniform(cfg.light_intensity.0, cfg.light_intensity.1);
    let az = rng.uniform(0.0, std::f64::consts::TAU);
    let inc = rng.uniform(0.0, cfg.light_inclination);
    let light = SceneLight {
        temperature,
        color: temperature_rgb(temperature),
        intensity,
        direction: [inc.sin() * az.cos(), inc.sin() * az.sin(), inc.cos()],
    };
    tracing::debug!(index, seed, objects = placed.len(), "arrangement accepted");
    Ok(Some(Scene {
        index,
        seed,
        scene_id: String::new(),
        nodes,
        annotations,
        views,
        light,
        world,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Linear RGB back to sRGB in 0-1.
    fn srgb(c: f32) -> f64 {
        let c = c as f64;
        if c <= 0.0031308 {
            c * 12.92
        } else {
            1.055 * c.powf(1.0 / 2.4) - 0.055
        }
    }

    #[test]
    fn the_category_palette_gives_each_built_in_part_its_own_colour_within_the_jitter() {
        let mut rng = SplitMix64(7);
        let mut all: Vec<(String, [f64; 3])> = Vec::new();
        for (category, parts) in PALETTE_CATEGORIES {
            let table: Vec<[f64; 3]> = (0..parts)
                .map(|p| {
                    let h = KELLY[(all.len() + p) % KELLY.len()];
                    [(h >> 16) & 255, (h >> 8) & 255, h & 255].map(|c| c as f64 / 255.0)
                })
                .collect();
            // Two draws of one category: each part within the jitter of its table colour.
            for _ in 0..2 {
                let got = category_palette(category, parts, &mut rng);
                for (g, t) in got.iter().zip(&table) {
                    for k in 0..3 {
                        let d = (srgb(g[k]) - t[k].clamp(0.0, 1.0)).abs();
                        assert!(d <= 0.04 + 1e-4, "{category}: {d}");
                    }
                }
            }
            for (p, t) in table.into_iter().enumerate() {
                all.push((format!("{category}/{p}"), t));
            }
        }
        // The 20 built-in parts take the 20 table colours, no two alike.
        assert_eq!(all.len(), KELLY.len());
        for (i, (a, ca)) in all.iter().enumerate() {
            for (b, cb) in &all[i + 1..] {
                let d: f64 = (0..3).map(|k| (ca[k] - cb[k]).abs()).sum();
                assert!(d > 0.1, "{a} and {b} look alike");
            }
        }
        // Another library's category still gets colours, the same ones for the same name.
        let (mut r1, mut r2) = (SplitMix64(1), SplitMix64(1));
        assert_eq!(
            category_palette("Colander", 3, &mut r1),
            category_palette("Colander", 3, &mut r2)
        );
    }

    #[test]
    fn tanner_helland_at_known_temperatures() {
        assert_eq!(temperature_rgb(6600.0)[0], 255.0);
        let warm = temperature_rgb(2000.0);
        assert_eq!(warm[0], 255.0);
        assert!((warm[1] - (99.4708025861 * 20f64.ln() - 161.1195681661)).abs() < 1e-9);
        let cold = temperature_rgb(10000.0);
        assert_eq!(cold[2], 255.0);
        assert!(cold[0] < 255.0 && cold[0] > 150.0);
    }

    #[test]
    fn look_at_points_the_gl_camera_at_its_target() {
        let eye = [1.0, 2.0, 3.0];
        let r = look_at_gl(eye, [0.0, 0.0, 0.5]);
        // The camera looks along -z.
        let fwd = [-r[0][2], -r[1][2], -r[2][2]];
        let want = unit(sub([0.0, 0.0, 0.5], eye));
        assert!(length(sub(fwd, want)) < 1e-12);
        // x is horizontal, y points up.
        assert!(r[2][0].abs() < 1e-12 && r[2][1] > 0.0);
    }
}
