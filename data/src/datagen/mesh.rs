//! Triangle meshes whose triangles each belong to a named part (handle, spout, blade, ...): the
//! geometry of the procedural assets, with the primitives they are built from, area-weighted
//! surface sampling, trimesh's centroid (§1.3), ray casts and closest points through parry3d,
//! and Wavefront OBJ output with one `g` group per part.

use parry3d::math::{Isometry, Point, Vector};
use parry3d::query::{PointQuery, Ray, RayCast};
use parry3d::shape::{FeatureId, TriMesh};

use crate::rng::SplitMix64;
use crate::{DataError, Result};

pub use crate::vec3::V3;
pub(crate) use crate::vec3::{add, cross, dot, length, scale, sub, unit};

/// A rotation as rows (`p' = R p`).
pub type Rotation = [[f64; 3]; 3];

/// Rotation by `angle` radians about axis 0 (x), 1 (y) or 2 (z).
pub fn rotation_about(axis: usize, angle: f64) -> Rotation {
    let (s, c) = angle.sin_cos();
    match axis {
        0 => [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]],
        1 => [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]],
        _ => [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
    }
}

pub(crate) fn rotate(r: &Rotation, p: V3) -> V3 {
    [dot(r[0], p), dot(r[1], p), dot(r[2], p)]
}

/// A mesh of named parts. Triangles wind counter-clockwise seen from outside, so
/// `(b - a) x (c - a)` is the outward normal.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PartMesh {
    pub vertices: Vec<V3>,
    pub triangles: Vec<[u32; 3]>,
    /// Index into `parts` of each triangle.
    pub triangle_part: Vec<usize>,
    pub parts: Vec<String>,
}

/// A point on a mesh's surface with its triangle's outward normal and part.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfacePoint {
    pub point: V3,
    pub normal: V3,
    pub part: usize,
}

impl PartMesh {
    /// An empty mesh of one part.
    fn part(name: &str) -> Self {
        Self {
            parts: vec![name.to_string()],
            ..Self::default()
        }
    }

    fn push_triangle(&mut self, a: usize, b: usize, c: usize) {
        self.triangles.push([a as u32, b as u32, c as u32]);
        self.triangle_part.push(0);
    }

    /// Appends `other`, merging parts of the same name.
    pub fn append(&mut self, other: &PartMesh) {
        let base = self.vertices.len() as u32;
        self.vertices.extend(&other.vertices);
        let map: Vec<usize> = other
            .parts
            .iter()
            .map(|p| match self.parts.iter().position(|q| q == p) {
                Some(i) => i,
                None => {
                    self.parts.push(p.clone());
                    self.parts.len() - 1
                }
            })
            .collect();
        for (t, &part) in other.triangles.iter().zip(&other.triangle_part) {
            self.triangles.push(t.map(|i| i + base));
            self.triangle_part.push(map[part]);
        }
    }

    /// The mesh moved by `p' = R p + t`.
    pub fn transformed(mut self, r: &Rotation, t: V3) -> Self {
        for v in &mut self.vertices {
            *v = add(rotate(r, *v), t);
        }
        self
    }

    /// The corners of triangle `i`.
    pub fn corners(&self, i: usize) -> [V3; 3] {
        self.triangles[i].map(|k| self.vertices[k as usize])
    }

    /// Area and unit outward normal of triangle `i`.
    pub fn triangle_area_normal(&self, i: usize) -> (f64, V3) {
        let [a, b, c] = self.corners(i);
        let n = cross(sub(b, a), sub(c, a));
        (0.5 * length(n), unit(n))
    }

    pub fn area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|i| self.triangle_area_normal(i).0)
            .sum()
    }

    /// trimesh's `Trimesh.centroid`: the area-weighted mean of the triangle centroids.
    pub fn centroid(&self) -> V3 {
        let mut acc = [0.0; 3];
        let mut total = 0.0;
        for i in 0..self.triangles.len() {
            let [a, b, c] = self.corners(i);
            let area = self.triangle_area_normal(i).0;
            acc = add(acc, scale(add(add(a, b), c), area / 3.0));
            total += area;
        }
        if total > 0.0 {
            scale(acc, 1.0 / total)
        } else {
            acc
        }
    }

    /// Axis-aligned bounds (min, max).
    pub fn bounds(&self) -> (V3, V3) {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for v in &self.vertices {
            for k in 0..3 {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
        }
        (lo, hi)
    }

    /// `n` points drawn uniformly over the surface (triangles by area, then barycentric).
    pub fn sample_surface(&self, n: usize, rng: &mut SplitMix64) -> Vec<SurfacePoint> {
        let mut cumulative = Vec::with_capacity(self.triangles.len());
        let mut total = 0.0;
        for i in 0..self.triangles.len() {
            total += self.triangle_area_normal(i).0;
            cumulative.push(total);
        }
        if total <= 0.0 {
            return Vec::new();
        }
        (0..n)
            .map(|_| {
                let x = rng.next_f64() * total;
                let i = cumulative
                    .partition_point(|&c| c < x)
                    .min(cumulative.len() - 1);
                let (mut u, mut v) = (rng.next_f64(), rng.next_f64());
                if u + v > 1.0 {
                    (u, v) = (1.0 - u, 1.0 - v);
                }
                let [a, b, c] = self.corners(i);
                let point = add(a, add(scale(sub(b, a), u), scale(sub(c, a), v)));
                SurfacePoint {
                    point,
                    normal: self.triangle_area_normal(i).1,
                    part: self.triangle_part[i],
                }
            })
            .collect()
    }

    /// parry3d's triangle mesh of this one (f32), for ray casts and closest points.
    pub fn collider(&self) -> Result<MeshCollider> {
        let vertices: Vec<Point<f32>> = self
            .vertices
            .iter()
            .map(|v| Point::new(v[0] as f32, v[1] as f32, v[2] as f32))
            .collect();
        let mesh = TriMesh::new(vertices, self.triangles.clone()).map_err(|e| {
            DataError::Datagen(format!(
                "cannot build a collision mesh of {} triangles: {e}",
                self.triangles.len()
            ))
        })?;
        Ok(MeshCollider {
            mesh,
            triangles: self.triangles.len(),
        })
    }

    /// Wavefront OBJ text: the vertices, then one `g <part>` group of faces per part.
    pub fn to_obj(&self, name: &str) -> String {
        use std::fmt::Write;
        let mut s = format!("# {name}: procedural asset of graspmolmo-rs\no {name}\n");
        for v in &self.vertices {
            let _ = writeln!(s, "v {:.6} {:.6} {:.6}", v[0], v[1], v[2]);
        }
        for (p, part) in self.parts.iter().enumerate() {
            let _ = writeln!(s, "g {part}");
            for (t, _) in self
                .triangles
                .iter()
                .zip(&self.triangle_part)
                .filter(|(_, &q)| q == p)
            {
                let _ = writeln!(s, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
            }
        }
        s
    }

    /// A closed cylinder of `radius` along z from `z0` to `z1`.
    pub fn cylinder(part: &str, radius: f64, z0: f64, z1: f64, segments: usize) -> Self {
        Self::frustum(part, radius, radius, z0, z1, segments)
    }

    /// A closed truncated cone along z: radius `r0` at `z0`, `r1` at `z1`.
    pub fn frustum(part: &str, r0: f64, r1: f64, z0: f64, z1: f64, segments: usize) -> Self {
        let mut m = Self::part(part);
        let n = segments.max(3);
        for k in 0..n {
            let a = std::f64::consts::TAU * k as f64 / n as f64;
            m.vertices.push([r0 * a.cos(), r0 * a.sin(), z0]);
            m.vertices.push([r1 * a.cos(), r1 * a.sin(), z1]);
        }
        let (bottom, top) = (m.vertices.len(), m.vertices.len() + 1);
        m.vertices.push([0.0, 0.0, z0]);
        m.vertices.push([0.0, 0.0, z1]);
        for k in 0..n {
            let (a, d) = (2 * k, 2 * k + 1);
            let (b, c) = (2 * ((k + 1) % n), 2 * ((k + 1) % n) + 1);
            m.push_triangle(a, b, c);
            m.push_triangle(a, c, d);
            m.push_triangle(bottom, b, a);
            m.push_triangle(top, d, c);
        }
        m
    }

    /// A box of half extents `half` centred at `centre`.
    pub fn cuboid(part: &str, centre: V3, half: V3) -> Self {
        let mut m = Self::part(part);
        // (normal axis, sign, u axis, v axis) with u x v = sign * e_axis.
        let faces = [
            (0, 1.0, 1, 2),
            (0, -1.0, 2, 1),
            (1, 1.0, 2, 0),
            (1, -1.0, 0, 2),
            (2, 1.0, 0, 1),
            (2, -1.0, 1, 0),
        ];
        for (k, s, u, v) in faces {
            let base = m.vertices.len();
            for (su, sv) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                let mut p = centre;
                p[k] += s * half[k];
                p[u] += su * half[u];
                p[v] += sv * half[v];
                m.vertices.push(p);
            }
            m.push_triangle(base, base + 1, base + 2);
            m.push_triangle(base, base + 2, base + 3);
        }
        m
    }

    /// A tube of radius `minor` around the arc of radius `major` in the x-z plane, from angle
    /// `from` to `to` (radians from +x towards +z), open at its ends (they sit inside a body).
    pub fn torus_arc(
        part: &str,
        major: f64,
        minor: f64,
        from: f64,
        to: f64,
        segments: usize,
    ) -> Self {
        let mut m = Self::part(part);
        let (na, nt) = (segments.max(3), 12);
        for i in 0..=na {
            let phi = from + (to - from) * i as f64 / na as f64;
            let u = [phi.cos(), 0.0, phi.sin()];
            for j in 0..nt {
                let psi = std::f64::consts::TAU * j as f64 / nt as f64;
                let n = add(scale(u, psi.cos()), [0.0, psi.sin(), 0.0]);
                m.vertices.push(add(scale(u, major), scale(n, minor)));
            }
        }
        for i in 0..na {
            for j in 0..nt {
                let a = i * nt + j;
                let b = i * nt + (j + 1) % nt;
                let c = (i + 1) * nt + (j + 1) % nt;
                let d = (i + 1) * nt + j;
                m.push_triangle(a, b, c);
                m.push_triangle(a, c, d);
            }
        }
        m
    }

    /// An ellipsoid of semi-axes `radii` centred at `centre`.
    pub fn ellipsoid(part: &str, centre: V3, radii: V3, segments: usize) -> Self {
        let mut m = Self::part(part);
        let (nt, np) = (segments.max(3), 2 * segments.max(3));
        for i in 0..=nt {
            let theta = std::f64::consts::PI * i as f64 / nt as f64;
            for j in 0..np {
                let phi = std::f64::consts::TAU * j as f64 / np as f64;
                m.vertices.push(add(
                    centre,
                    [
                        radii[0] * theta.sin() * phi.cos(),
                        radii[1] * theta.sin() * phi.sin(),
                        radii[2] * theta.cos(),
                    ],
                ));
            }
        }
        for i in 0..nt {
            for j in 0..np {
                let a = i * np + j;
                let b = (i + 1) * np + j;
                let c = (i + 1) * np + (j + 1) % np;
                let d = i * np + (j + 1) % np;
                if i + 1 < nt {
                    m.push_triangle(a, b, c);
                }
                if i > 0 {
                    m.push_triangle(a, c, d);
                }
            }
        }
        m
    }
}

/// A ray hit on a [`MeshCollider`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    pub distance: f64,
    pub point: V3,
    /// The hit triangle's normal as parry reports it (facing the ray's origin side).
    pub normal: V3,
    pub triangle: usize,
}

/// A mesh for geometric queries.
pub struct MeshCollider {
    mesh: TriMesh,
    triangles: usize,
}

impl MeshCollider {
    /// The parry3d mesh (for the hand's exact intersection test).
    pub fn trimesh(&self) -> &TriMesh {
        &self.mesh
    }

    /// The first hit of the ray `origin + s dir` (`dir` a unit vector), `s <= max`. Triangles
    /// are two-sided, so a ray starting inside a closed part hits its exit point.
    pub fn cast(&self, origin: V3, dir: V3, max: f64) -> Option<RayHit> {
        let ray = Ray::new(
            Point::new(origin[0] as f32, origin[1] as f32, origin[2] as f32),
            Vector::new(dir[0] as f32, dir[1] as f32, dir[2] as f32),
        );
        let hit =
            self.mesh
                .cast_ray_and_get_normal(&Isometry::identity(), &ray, max as f32, false)?;
        let s = hit.time_of_impact as f64;
        let triangle = match hit.feature {
            FeatureId::Face(f) => f as usize % self.triangles.max(1),
            _ => 0,
        };
        Some(RayHit {
            distance: s,
            point: add(origin, scale(dir, s)),
            normal: [
                hit.normal.x as f64,
                hit.normal.y as f64,
                hit.normal.z as f64,
            ],
            triangle,
        })
    }

    /// Whether `p` is inside the closed surface, by the parity of the crossings of a ray from it
    /// (overlapping closed parts count as outside where they overlap: a probe, not a solid).
    pub fn contains(&self, p: V3) -> bool {
        let dir = unit([0.301, 0.456, 0.838]);
        let mut origin = p;
        let mut crossings = 0;
        while let Some(hit) = self.cast(origin, dir, 10.0) {
            crossings += 1;
            origin = add(hit.point, scale(dir, 1e-6));
            if crossings > 64 {
                break;
            }
        }
        crossings % 2 == 1
    }

    /// The closest point of the surface to `p`.
    pub fn closest(&self, p: V3) -> V3 {
        let q = Point::new(p[0] as f32, p[1] as f32, p[2] as f32);
        let proj = self.mesh.project_local_point(&q, false);
        [
            proj.point.x as f64,
            proj.point.y as f64,
            proj.point.z as f64,
        ]
    }

    /// Distance from `p` to the surface.
    pub fn distance(&self, p: V3) -> f64 {
        length(sub(self.closest(p), p))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outward(m: &PartMesh) -> bool {
        let c = m.centroid();
        (0..m.triangles.len()).all(|i| {
            let (area, n) = m.triangle_area_normal(i);
            let [a, b, cc] = m.corners(i);
            let mid = scale(add(add(a, b), cc), 1.0 / 3.0);
            area < 1e-12 || dot(n, sub(mid, c)) > 0.0
        })
    }

    #[test]
    fn primitives_wind_outwards_and_have_their_areas() {
        let cyl = PartMesh::cylinder("body", 0.05, 0.0, 0.1, 64);
        assert!(outward(&cyl));
        let want =
            std::f64::consts::TAU * 0.05 * 0.1 + 2.0 * std::f64::consts::PI * 0.05f64.powi(2);
        assert!(
            (cyl.area() - want).abs() / want < 0.01,
            "{} vs {want}",
            cyl.area()
        );
        let cube = PartMesh::cuboid("b", [0.0, 0.0, 0.0], [0.01, 0.02, 0.03]);
        assert!(outward(&cube));
        assert!((cube.area() - 8.0 * (0.0002 + 0.0003 + 0.0006)).abs() < 1e-12);
        assert!(outward(&PartMesh::ellipsoid(
            "e",
            [0.0; 3],
            [0.05, 0.04, 0.03],
            16
        )));
        // The centroid of a closed symmetric surface is its centre.
        let c = PartMesh::cuboid("b", [0.1, -0.2, 0.3], [0.01, 0.02, 0.03]).centroid();
        assert!(length(sub(c, [0.1, -0.2, 0.3])) < 1e-12);
    }

    #[test]
    fn rays_from_inside_exit_and_closest_points_lie_on_the_surface() {
        let cube = PartMesh::cuboid("b", [0.0; 3], [0.02, 0.02, 0.02]);
        let col = cube.collider().unwrap();
        let hit = col.cast([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 1.0).unwrap();
        assert!((hit.distance - 0.02).abs() < 1e-6, "{hit:?}");
        let hit = col.cast([-0.1, 0.0, 0.0], [1.0, 0.0, 0.0], 1.0).unwrap();
        assert!((hit.distance - 0.08).abs() < 1e-6, "{hit:?}");
        assert!(col.cast([-0.1, 0.0, 0.0], [-1.0, 0.0, 0.0], 1.0).is_none());
        assert!(col.contains([0.01, 0.005, -0.01]));
        assert!(!col.contains([0.03, 0.0, 0.0]));
        let p = col.closest([0.0, 0.0, 0.05]);
        assert!(length(sub(p, [0.0, 0.0, 0.02])) < 1e-6);
        let mut rng = SplitMix64(3);
        for s in cube.sample_surface(100, &mut rng) {
            assert!(col.distance(s.point) < 1e-6);
        }
    }
}
