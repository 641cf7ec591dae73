//! Mesh extraction on the continuous occupancy field, and PLY output.
//!
//! The surface is the boundary between occupied and not-occupied voxels, extracted cube by
//! cube between 8 voxel centres, each cube split into 6 tetrahedra along its main diagonal
//! (the Freudenthal / Kuhn subdivision, consistent across neighbouring cubes). This "marching
//! tetrahedra" variant needs no 256-case table and has no ambiguous cases: the triangles form
//! a closed, consistently oriented 2-manifold (every edge is shared by exactly two triangles,
//! each directed edge by one), with normals pointing out of occupied space as built.
//!
//! Where a vertex lies on its edge comes from the data, not from the voxel grid:
//! - On an edge from an occupied voxel to one observed free, the vertex is where the occupancy
//!   probability `P = 1 / (1 + exp(-L))`, interpolated linearly between the two centres,
//!   crosses 0.5 (the occupied / free boundary). The sensor model marks occupied the band that
//!   starts `band(d) ≥ occupied_band_min_m` in front of each measured surface
//!   ([`MapSettings`](crate::MapSettings)), so the measured surface lies that far behind the
//!   boundary: these *surface* vertices are then moved `occupied_band_min_m` into the occupied
//!   side along the surface normal (the area-weighted normal of their triangles, averaged over
//!   their neighbours).
//! - On an edge from an occupied voxel to an unknown one, nothing was measured there: the
//!   vertex is the edge's midpoint and stays (these *closure* vertices end the map's knowledge,
//!   e.g. behind a wall seen from one side, and keep the mesh closed).
//!
//! Moving vertices changes no triangle, so the mesh stays closed and consistently oriented as
//! a surface; geometrically, a few triangles turn over where the moved surface folds (creases
//! narrower than the band: 0.8 % in the accuracy test, which allows 1 %), and there the mesh
//! may touch itself. The move is the band's minimum: beyond the range where the noise band
//! exceeds it (2.8 m with the default D455-like noise, 0.16 m at 5 m) surfaces stay up to
//! `band(d) − occupied_band_min_m` in front of where they were measured.

use std::collections::{HashMap, HashSet};
use std::io::Write;

use nalgebra::{Point3, Vector3};

use crate::map::OccupancyMap;
use crate::{BLOCK_EDGE, MapError, VoxelIndex};

/// An indexed triangle mesh, world frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions, metres.
    pub vertices: Vec<Point3<f32>>,
    /// Triangles as indices into `vertices`, counter-clockwise seen from outside (from free or
    /// unknown space).
    pub triangles: Vec<[u32; 3]>,
    /// Per vertex: `true` on the boundary with observed free space (a measured surface),
    /// `false` on the boundary with unknown space (where the map's knowledge ends).
    pub surface: Vec<bool>,
}

impl Mesh {
    /// Writes the mesh as binary little-endian PLY: vertex `x y z` and `surface` (1 for a
    /// measured surface, 0 for the boundary with unknown space), faces as index lists.
    pub fn write_ply(&self, mut w: impl Write) -> Result<(), MapError> {
        write!(
            w,
            "ply\nformat binary_little_endian 1.0\ncomment occmap-octree occupied surface\n\
             element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
             property uchar surface\n\
             element face {}\nproperty list uchar uint vertex_indices\nend_header\n",
            self.vertices.len(),
            self.triangles.len()
        )?;
        let mut buf = Vec::with_capacity(self.vertices.len() * 13 + self.triangles.len() * 13);
        for (i, v) in self.vertices.iter().enumerate() {
            for c in [v.x, v.y, v.z] {
                buf.extend_from_slice(&c.to_le_bytes());
            }
            buf.push(u8::from(self.surface.get(i).copied().unwrap_or(false)));
        }
        for t in &self.triangles {
            buf.push(3);
            for i in t {
                buf.extend_from_slice(&i.to_le_bytes());
            }
        }
        w.write_all(&buf)?;
        w.flush()?;
        Ok(())
    }

    /// Writes the mesh to a PLY file.
    pub fn write_ply_file(&self, path: impl AsRef<std::path::Path>) -> Result<(), MapError> {
        let file = std::fs::File::create(path)?;
        self.write_ply(std::io::BufWriter::new(file))
    }
}

/// The 6 tetrahedra of a cube: paths from corner `000` to `111` along the axes in each order.
const TETS: [[usize; 3]; 6] = [
    [0, 1, 2],
    [0, 2, 1],
    [1, 0, 2],
    [1, 2, 0],
    [2, 0, 1],
    [2, 1, 0],
];

impl OccupancyMap {
    /// Extracts the boundary between occupied and not-occupied voxels as a triangle mesh.
    #[must_use]
    pub fn extract_mesh(&self) -> Mesh {
        self.extract_mesh_moved(self.settings.occupied_band_min_m)
    }

    /// [`Self::extract_mesh`] with the surface vertices moved by `offset_m`.
    pub(crate) fn extract_mesh_moved(&self, offset_m: f64) -> Mesh {
        let occupied = |v: VoxelIndex| self.voxel_log_odds(v) > 0.0;
        // Cubes (named by their lowest corner voxel) that touch an occupied voxel.
        let mut cubes: HashSet<VoxelIndex> = HashSet::new();
        let e = BLOCK_EDGE as i32;
        for (b, block) in &self.blocks {
            if block.max <= 0.0 {
                continue;
            }
            for i in 0..crate::BLOCK_VOXELS {
                if block.get(i) > 0.0 {
                    let v = [
                        b[0] * e + (i % 8) as i32,
                        b[1] * e + ((i / 8) % 8) as i32,
                        b[2] * e + (i / 64) as i32,
                    ];
                    for k in 0..8 {
                        cubes.insert([
                            v[0] - (k & 1),
                            v[1] - ((k >> 1) & 1),
                            v[2] - ((k >> 2) & 1),
                        ]);
                    }
                }
            }
        }
        let mut cubes: Vec<VoxelIndex> = cubes.into_iter().collect();
        cubes.sort_unstable();
        let res = self.settings.resolution_m;
        let mut mesh = Mesh::default();
        // Vertex positions in f64 until the surface vertices have moved.
        let mut positions: Vec<Vector3<f64>> = Vec::new();
        let mut vertex_of_edge: HashMap<(VoxelIndex, VoxelIndex), u32> = HashMap::new();
        let centre = |v: VoxelIndex| Vector3::from(v.map(|k| (f64::from(k) + 0.5) * res));
        let probability = |l: f32| 1.0 / (1.0 + (-f64::from(l)).exp());
        let mut vertex = |a: VoxelIndex, b: VoxelIndex, mesh: &mut Mesh| -> u32 {
            let key = if a < b { (a, b) } else { (b, a) };
            *vertex_of_edge.entry(key).or_insert_with(|| {
                let (occ, other) = if occupied(a) { (a, b) } else { (b, a) };
                let (l_occ, l_other) = (self.voxel_log_odds(occ), self.voxel_log_odds(other));
                let (t, surface) = if l_other < 0.0 {
                    let (p_occ, p_other) = (probability(l_occ), probability(l_other));
                    // Kept off the centres so that no triangle degenerates.
                    (((p_occ - 0.5) / (p_occ - p_other)).clamp(0.1, 0.9), true)
                } else {
                    (0.5, false)
                };
                positions.push(centre(occ) + (centre(other) - centre(occ)) * t);
                mesh.surface.push(surface);
                (positions.len() - 1) as u32
            })
        };
        for c in cubes {
            for order in TETS {
                let mut t = [c; 4];
                for (j, axis) in order.iter().enumerate() {
                    t[j + 1] = t[j];
                    t[j + 1][*axis] += 1;
                }
                let inside: [bool; 4] = t.map(occupied);
                let n_in = inside.iter().filter(|x| **x).count();
                if n_in == 0 || n_in == 4 {
                    continue;
                }
                let ins: Vec<VoxelIndex> = (0..4).filter(|k| inside[*k]).map(|k| t[k]).collect();
                let outs: Vec<VoxelIndex> = (0..4).filter(|k| !inside[*k]).map(|k| t[k]).collect();
                let mean = |pts: &[VoxelIndex]| {
                    let n = pts.len() as f64;
                    [0, 1, 2].map(|k| pts.iter().map(|p| f64::from(p[k])).sum::<f64>() / n)
                };
                let (mi, mo) = (mean(&ins), mean(&outs));
                let outward = [mo[0] - mi[0], mo[1] - mi[1], mo[2] - mi[2]];
                let mut tris: Vec<[(VoxelIndex, VoxelIndex); 3]> = Vec::new();
                match n_in {
                    1 => tris.push([(ins[0], outs[0]), (ins[0], outs[1]), (ins[0], outs[2])]),
                    3 => tris.push([(outs[0], ins[0]), (outs[0], ins[1]), (outs[0], ins[2])]),
                    _ => {
                        let q = [
                            (ins[0], outs[0]),
                            (ins[0], outs[1]),
                            (ins[1], outs[1]),
                            (ins[1], outs[0]),
                        ];
                        tris.push([q[0], q[1], q[2]]);
                        tris.push([q[0], q[2], q[3]]);
                    }
                }
                for tri in tris {
                    let mid = |(a, b): (VoxelIndex, VoxelIndex)| {
                        [0, 1, 2].map(|k| (f64::from(a[k]) + f64::from(b[k])) * 0.5)
                    };
                    let (p0, p1, p2) = (mid(tri[0]), mid(tri[1]), mid(tri[2]));
                    let u = [p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]];
                    let w = [p2[0] - p0[0], p2[1] - p0[1], p2[2] - p0[2]];
                    let n = [
                        u[1] * w[2] - u[2] * w[1],
                        u[2] * w[0] - u[0] * w[2],
                        u[0] * w[1] - u[1] * w[0],
                    ];
                    let dot = n[0] * outward[0] + n[1] * outward[1] + n[2] * outward[2];
                    let i0 = vertex(tri[0].0, tri[0].1, &mut mesh);
                    let i1 = vertex(tri[1].0, tri[1].1, &mut mesh);
                    let i2 = vertex(tri[2].0, tri[2].1, &mut mesh);
                    mesh.triangles.push(if dot >= 0.0 {
                        [i0, i1, i2]
                    } else {
                        [i0, i2, i1]
                    });
                }
            }
        }
        move_surface_vertices(&mut positions, &mesh, offset_m);
        mesh.vertices = positions
            .iter()
            .map(|p| Point3::new(p.x as f32, p.y as f32, p.z as f32))
            .collect();
        mesh
    }
}

const SMOOTHING_PASSES: usize = 8;

/// Moves each surface vertex `offset_m` against its normal (into occupied space): the normal is
/// the area-weighted sum of its triangles' outward normals, made unit and averaged with its
/// neighbours'.
fn move_surface_vertices(positions: &mut [Vector3<f64>], mesh: &Mesh, offset_m: f64) {
    let n = positions.len();
    let mut normals = vec![Vector3::zeros(); n];
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| positions[i as usize]);
        // Twice the area times the unit normal.
        let w = (b - a).cross(&(c - a));
        for i in t {
            normals[*i as usize] += w;
        }
    }
    let unit: Vec<Vector3<f64>> = normals
        .iter()
        .map(|v| v.try_normalize(1e-12).unwrap_or_default())
        .collect();
    let mut smoothed = unit;
    for _ in 0..SMOOTHING_PASSES {
        let previous = smoothed.clone();
        for t in &mesh.triangles {
            for k in 0..3 {
                let (i, j) = (t[k] as usize, t[(k + 1) % 3] as usize);
                // Each edge is in two triangles: each neighbour counts twice, evenly.
                smoothed[i] += previous[j];
                smoothed[j] += previous[i];
            }
        }
        for n in &mut smoothed {
            *n = n.try_normalize(1e-12).unwrap_or_default();
        }
    }
    for (i, p) in positions.iter_mut().enumerate() {
        if mesh.surface[i]
            && let Some(n) = smoothed[i].try_normalize(1e-12)
        {
            *p -= n * offset_m;
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;
    use crate::MapSettings;

    /// Every undirected edge in exactly two triangles, every directed edge in exactly one.
    fn assert_closed(mesh: &Mesh) {
        let mut directed: HashMap<(u32, u32), usize> = HashMap::new();
        for t in &mesh.triangles {
            assert!(
                t[0] != t[1] && t[1] != t[2] && t[0] != t[2],
                "degenerate {t:?}"
            );
            for k in 0..3 {
                *directed.entry((t[k], t[(k + 1) % 3])).or_default() += 1;
            }
        }
        for ((a, b), n) in &directed {
            assert_eq!(*n, 1, "directed edge {a}-{b} used {n} times");
            assert_eq!(
                directed.get(&(*b, *a)),
                Some(&1),
                "edge {a}-{b} has no twin"
            );
        }
    }

    /// The room of the integration tests seen by 20 noisy D455-like 640 x 480 frames.
    fn room_map(settings: MapSettings) -> (OccupancyMap, sim_sensors::World) {
        use sim_sensors::{DepthCamera, DepthSettings, look_at};
        let world = crate::integrate_tests::room();
        let depth = DepthSettings {
            seed: 11,
            ..DepthSettings::default()
        };
        let cam = DepthCamera::new(sensor_types::PinholeCamera::d455_like(), depth).unwrap();
        let mut map = OccupancyMap::new(settings).unwrap();
        for i in 0u32..20 {
            let a = f64::from(i) * std::f64::consts::TAU / 20.0;
            let eye = Point3::new(0.8 * a.cos(), 0.8 * a.sin(), 1.0 + 0.3 * (3.0 * a).sin());
            let target = Point3::new(2.5 * (a + 0.9).cos(), 2.5 * (a + 0.9).sin(), 0.7);
            let t_w_c = look_at(&eye, &target);
            let frame = cam.render_frame(&world, &t_w_c, u64::from(i));
            map.integrate(&frame, cam.camera(), &t_w_c).unwrap();
        }
        (map, world)
    }

    fn median(mut v: Vec<f64>) -> f64 {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    }

    #[test]
    fn surface_vertices_lie_on_the_true_surfaces() {
        let (map, world) = room_map(MapSettings::default());
        let mesh = map.extract_mesh();
        assert_closed(&mesh);
        let distance = |v: &Point3<f32>| world.distance(&v.cast::<f64>()).abs();
        let surface: Vec<f64> = (0..mesh.vertices.len())
            .filter(|i| mesh.surface[*i])
            .map(|i| distance(&mesh.vertices[i]))
            .collect();
        let all: Vec<f64> = mesh.vertices.iter().map(distance).collect();
        let (n_surface, n_all) = (surface.len(), all.len());
        let (m_surface, m_all) = (median(surface), median(all));
        eprintln!(
            "{n_surface} of {n_all} vertices on measured surfaces: median distance {m_surface:.4} m; all vertices {m_all:.4} m"
        );
        // Walls seen from one side are closed behind by vertices where nothing was measured.
        assert!(n_surface * 3 > n_all, "{n_surface} of {n_all}");
        assert!(m_surface <= 0.025, "median {m_surface} m");
        // Shape by shape (the nearest one): the yawed box, the sphere and the cylinder are
        // not aligned with the grid as the walls are.
        let singles: Vec<sim_sensors::World> = world
            .objects()
            .iter()
            .map(|o| sim_sensors::World::new(vec![o.clone()]).unwrap())
            .collect();
        let mut by_object = vec![Vec::new(); singles.len()];
        for (v, _) in mesh.vertices.iter().zip(&mesh.surface).filter(|(_, s)| **s) {
            let d: Vec<f64> = singles
                .iter()
                .map(|w| w.distance(&v.cast::<f64>()).abs())
                .collect();
            let (k, dk) = d
                .iter()
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(b.1))
                .unwrap();
            by_object[k].push(*dk);
        }
        for (k, name) in [(6, "box"), (7, "sphere"), (8, "cylinder")] {
            let n = by_object[k].len();
            let m = median(by_object[k].clone());
            eprintln!("{name}: {n} surface vertices, median distance {m:.4} m");
            assert!(n > 500 && m <= 0.025, "{name}: {n} vertices, median {m} m");
        }
        // Moving the vertices turns few triangles over (where the offset surface folds, in
        // creases narrower than the band).
        let unmoved = map.extract_mesh_moved(0.0);
        assert_eq!(unmoved.triangles, mesh.triangles);
        let normal = |m: &Mesh, t: &[u32; 3]| {
            let [a, b, c] = t.map(|i| m.vertices[i as usize]);
            (b - a).cross(&(c - a))
        };
        let flipped = mesh
            .triangles
            .iter()
            .filter(|t| normal(&mesh, t).dot(&normal(&unmoved, t)) < 0.0)
            .count();
        eprintln!(
            "{flipped} of {} triangles turned over",
            mesh.triangles.len()
        );
        assert!(
            flipped * 100 < mesh.triangles.len(),
            "{flipped} of {} triangles turned over",
            mesh.triangles.len()
        );
    }

    #[test]
    fn random_voxel_sets_give_closed_oriented_meshes() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        for _ in 0..5 {
            let mut map = OccupancyMap::new(MapSettings::default()).unwrap();
            for _ in 0..200 {
                let v = [
                    rng.random_range(-6..6),
                    rng.random_range(-6..6),
                    rng.random_range(-6..6),
                ];
                let _ = map.set_voxel_log_odds(v, 1.0);
            }
            let mesh = map.extract_mesh();
            assert!(!mesh.triangles.is_empty());
            assert_closed(&mesh);
        }
    }

    #[test]
    fn one_voxel_gives_an_octahedron_pointing_out() {
        let mut map = OccupancyMap::new(MapSettings::default()).unwrap();
        let _ = map.set_voxel_log_odds([2, -3, 4], 1.0);
        let mesh = map.extract_mesh();
        assert_closed(&mesh);
        let c = map.voxel_center([2, -3, 4]).map(|x| x as f32);
        for t in &mesh.triangles {
            let [a, b, d] = t.map(|i| mesh.vertices[i as usize]);
            let n = (b - a).cross(&(d - a));
            assert!(
                n.dot(&(a - c)) > 0.0,
                "normal points out of the occupied voxel"
            );
        }
        for v in &mesh.vertices {
            assert!((v - c).norm() <= 0.05 * 0.87 + 1e-6);
        }
        let mut ply = Vec::new();
        mesh.write_ply(&mut ply).unwrap();
        let text = String::from_utf8_lossy(&ply);
        assert!(text.contains(&format!("element vertex {}", mesh.vertices.len())));
        let header_end = text.find("end_header\n").unwrap() + "end_header\n".len();
        assert_eq!(
            ply.len() - header_end,
            mesh.vertices.len() * 13 + mesh.triangles.len() * 13
        );
    }
}
