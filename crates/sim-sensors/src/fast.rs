//! The renderers' fast ray casts: analytic `f32` primitives, culled per tile of pixels.
//!
//! A frame builds a [`View`]: the objects whose bounding box meets the camera frustum, each
//! with its camera-to-object rotation and the camera origin in the object frame precomputed,
//! sorted by the nearest camera depth of their box. A band of [`TILE`] pixel rows culls that
//! list against the band's frustum, and each `TILE x TILE` tile culls the band's list
//! against its own frustum. A ray then tests the tile's short list in order of depth and
//! stops at the first object whose box lies beyond the nearest hit so far. Pixel rays are
//! scaled to camera `z = 1`, so the ray parameter is the depth and bounds the search.
//!
//! Boxes, cylinders, spheres and capsules are intersected analytically (solid: a ray
//! starting inside hits at 0, as parry's `solid = true`); meshes fall back to parry. The
//! reference is [`World::cast_ray`], which goes through parry's BVH; the tests compare both.

use glam::{Mat3, Mat3A, Vec3, Vec3A, Vec4};
use parry3d::math::Pose;
use parry3d::query::Ray;

use crate::raster::for_each_row;
use crate::world::World;

/// Side of a square tile of pixels that shares one culled object list.
pub(crate) const TILE: usize = 16;

/// Rays cast together (one SIMD lane each).
pub(crate) const LANES: usize = 4;

/// An object's geometry for the fast path, in `f32`.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Prim {
    /// A box: centre, object-to-world rotation, half extents.
    Cuboid { c: Vec3, rot: Mat3, h: Vec3 },
    /// A cylinder along the object's z axis.
    Cylinder {
        c: Vec3,
        rot: Mat3,
        radius: f32,
        half_height: f32,
    },
    /// A sphere.
    Sphere { c: Vec3, radius: f32 },
    /// A capsule along the object's z axis.
    Capsule {
        c: Vec3,
        rot: Mat3,
        radius: f32,
        half_height: f32,
    },
    /// A triangle mesh: cast with parry.
    Mesh,
}

/// Bounds of a bundle of pixel rays on the camera's `z = 1` plane: `[x0, x1, y0, y1]`.
pub(crate) type RayBounds = [f32; 4];

/// Pixel rays (camera frame, `z = 1`) with the bounds of every band and tile.
#[derive(Clone, Debug)]
pub(crate) struct TiledRays {
    width: usize,
    tiles_x: usize,
    /// The rays by runs of [`LANES`] pixels of a row (`width.div_ceil(LANES)` a row; tiles
    /// are a whole number of runs wide), lane-wise.
    packets: Vec<RayPacket>,
    all: Option<RayBounds>,
    bands: Vec<Option<RayBounds>>,
    tiles: Vec<Option<RayBounds>>,
}

/// [`LANES`] pixel rays of a row, lane-wise; lanes without a ray are not `valid`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RayPacket {
    x: Vec4,
    y: Vec4,
    z: Vec4,
    /// Bit `l`: lane `l` has a ray.
    valid: u8,
}

impl RayPacket {
    fn lane(&self, l: usize) -> Vec3A {
        Vec3A::new(self.x[l], self.y[l], self.z[l])
    }
}

fn grow(b: &mut Option<RayBounds>, r: Vec3) {
    match b {
        Some(b) => {
            b[0] = b[0].min(r.x);
            b[1] = b[1].max(r.x);
            b[2] = b[2].min(r.y);
            b[3] = b[3].max(r.y);
        }
        None => *b = Some([r.x, r.x, r.y, r.y]),
    }
}

impl TiledRays {
    /// Groups `rays` (row-major, `width` wide) into bands and tiles.
    pub(crate) fn new(rays: Vec<Option<Vec3>>, width: usize) -> Self {
        let width = width.max(1);
        let height = rays.len() / width;
        let tiles_x = width.div_ceil(TILE);
        let bands_n = height.div_ceil(TILE);
        let mut all = None;
        let mut bands = vec![None; bands_n];
        let mut tiles = vec![None; bands_n * tiles_x];
        for (i, r) in rays.iter().enumerate() {
            let Some(r) = r else { continue };
            let (x, y) = (i % width, i / width);
            grow(&mut all, *r);
            if let Some(b) = bands.get_mut(y / TILE) {
                grow(b, *r);
            }
            if let Some(t) = tiles.get_mut((y / TILE) * tiles_x + x / TILE) {
                grow(t, *r);
            }
        }
        let per_row = width.div_ceil(LANES);
        let mut packets = Vec::with_capacity(per_row * height);
        for y in 0..height {
            for p in 0..per_row {
                let mut lanes = [Vec3::Z; LANES];
                let mut valid = 0u8;
                for (l, lane) in lanes.iter_mut().enumerate() {
                    let x = p * LANES + l;
                    if x < width
                        && let Some(Some(r)) = rays.get(y * width + x)
                    {
                        *lane = *r;
                        valid |= 1 << l;
                    }
                }
                packets.push(RayPacket {
                    x: Vec4::from_array(lanes.map(|r| r.x)),
                    y: Vec4::from_array(lanes.map(|r| r.y)),
                    z: Vec4::from_array(lanes.map(|r| r.z)),
                    valid,
                });
            }
        }
        Self {
            width,
            tiles_x,
            packets,
            all,
            bands,
            tiles,
        }
    }
}

/// The nearest hits of a packet's rays, lane-wise (values of lanes without a hit are
/// meaningless).
#[derive(Clone, Copy, Debug)]
pub(crate) struct PacketHits {
    /// Bit `l`: lane `l` hit something.
    pub(crate) mask: u8,
    /// Ray parameters (camera depth for pixel rays).
    pub(crate) toi: Vec4,
    /// Outward unit normals, world frame, by component (only if asked for).
    pub(crate) normal: [Vec4; 3],
    /// Hit points, world frame, by component (only if normals are asked for).
    pub(crate) point: [Vec4; 3],
    /// Texture ids of the objects hit.
    pub(crate) texture: [u32; LANES],
}

impl PacketHits {
    /// Whether lane `l` hit something.
    #[inline]
    pub(crate) fn is_hit(&self, l: usize) -> bool {
        self.mask & (1 << l) != 0
    }

    /// The hit of lane `l`.
    #[cfg(test)]
    pub(crate) fn get(&self, l: usize) -> Option<FastHit> {
        self.is_hit(l).then(|| FastHit {
            toi: self.toi[l],
            normal: Vec3::new(self.normal[0][l], self.normal[1][l], self.normal[2][l]),
        })
    }
}

/// One hit of the fast path (of a [`PacketHits`] lane).
#[cfg(test)]
#[derive(Clone, Copy, Debug)]
pub(crate) struct FastHit {
    /// Ray parameter (camera depth for pixel rays).
    pub(crate) toi: f32,
    /// Outward unit normal, world frame (only if asked for).
    pub(crate) normal: Vec3,
}

/// The geometry of a view object, for the per-ray test.
#[derive(Clone, Copy, Debug)]
enum Geom {
    /// Half extents, the slab bounds relative to the camera origin (`-h - o`, `h - o`), and
    /// the box's axes in the world frame (the outward normals of its `+` faces); `aligned`
    /// if those are the world's (the box frame's ray directions are then the world's, shared
    /// by every such box of a packet).
    Cuboid {
        lo: Vec3A,
        hi: Vec3A,
        axes: Mat3A,
        aligned: bool,
    },
    Cylinder {
        radius: f32,
        half_height: f32,
    },
    Sphere {
        radius: f32,
    },
    Capsule {
        radius: f32,
        half_height: f32,
    },
    Mesh,
}

/// One object of a view as the per-ray loop sees it (copied into each tile's list).
#[derive(Clone, Copy, Debug)]
struct Candidate {
    /// Camera-to-object rotation (`object_from_camera`; identity for spheres and meshes).
    m: Mat3A,
    /// Camera origin in the object frame (sphere: in the camera frame, relative to the centre).
    o: Vec3A,
    /// Nearest camera depth of the object's bounding box: no hit is nearer.
    z_min: f32,
    /// Object index.
    object: u32,
    /// The object's texture id.
    texture: u32,
    geom: Geom,
}

/// The bounding box of a view object relative to the camera, for culling.
#[derive(Clone, Copy, Debug)]
struct CullBox {
    /// Box centre minus camera origin, world frame.
    center_rel: Vec3A,
    /// Box half extents.
    half: Vec3A,
}

/// The objects seen by one camera pose, sorted by `z_min`.
pub(crate) struct View<'a> {
    world: &'a World,
    pose: Pose,
    rot: Mat3A,
    candidates: Vec<Candidate>,
    boxes: Vec<CullBox>,
    max_z: f32,
}

/// The side planes (world-frame normals, inside is `n . p <= 0`) of the frustum of rays
/// `(x, y, 1)` with `x0 <= x <= x1`, `y0 <= y <= y1`, given the camera rotation `rot`.
fn frustum_planes(rot: &Mat3A, b: &RayBounds) -> [(Vec3A, Vec3A); 4] {
    const PAD: f32 = 1e-4;
    let [x0, x1, y0, y1] = [b[0] - PAD, b[1] + PAD, b[2] - PAD, b[3] + PAD];
    [
        Vec3A::new(1.0, 0.0, -x1),
        Vec3A::new(-1.0, 0.0, x0),
        Vec3A::new(0.0, 1.0, -y1),
        Vec3A::new(0.0, -1.0, y0),
    ]
    .map(|n_c| {
        let n = *rot * n_c;
        (n, n.abs())
    })
}

/// Whether a face plane of a box candidate separates it from the bundle of rays `(x, y, 1)`
/// within `b` (camera frame): the camera is outside the face and no ray of the bundle heads
/// towards it. Completes the side-plane test of [`box_meets_frustum`], which keeps the big
/// boxes around the camera (floor, ceiling, walls: they extend behind it) for every bundle.
fn box_faces_separate(c: &Candidate, b: &RayBounds) -> bool {
    let Geom::Cuboid {
        lo: below,
        hi: above,
        ..
    } = c.geom
    else {
        return false;
    };
    // The bounds padded as in `frustum_planes`; a small slack on the direction keeps the
    // test conservative against the rounding of the per-ray arithmetic.
    const PAD: f32 = 1e-4;
    const SLACK: f32 = 1e-6;
    let [x0, x1, y0, y1] = [b[0] - PAD, b[1] + PAD, b[2] - PAD, b[3] + PAD];
    (0..3).any(|k| {
        // Component k of the box-frame direction `m * (x, y, 1)`: linear in x and y, so its
        // range over the bundle is reached at the corners.
        let (a, e, d) = (c.m.x_axis[k], c.m.y_axis[k], c.m.z_axis[k]);
        let lo = d + (a * x0).min(a * x1) + (e * y0).min(e * y1);
        let hi = d + (a * x0).max(a * x1) + (e * y0).max(e * y1);
        // Outside the `+` face: `h - o < 0`; outside the `-` face: `-h - o > 0`.
        (above[k] < 0.0 && lo >= SLACK) || (below[k] > 0.0 && hi <= -SLACK)
    })
}

/// Whether a box may meet the frustum of [`frustum_planes`].
fn box_meets_frustum(planes: &[(Vec3A, Vec3A); 4], b: &CullBox) -> bool {
    planes
        .iter()
        .all(|(n, n_abs)| n.dot(b.center_rel) - n_abs.dot(b.half) <= 0.0)
}

impl<'a> View<'a> {
    /// The objects of `world` that may be hit by `rays` from `pose` up to depth `max_z`.
    pub(crate) fn new(world: &'a World, pose: &Pose, rays: &TiledRays, max_z: f32) -> Self {
        let rot = Mat3A::from_quat(pose.rotation);
        let origin = Vec3A::from(pose.translation);
        let fwd = rot.z_axis;
        let mut seen: Vec<(Candidate, CullBox)> = Vec::new();
        if let Some(all) = &rays.all {
            let planes = frustum_planes(&rot, all);
            for (i, (prim, aabb)) in world.prims().iter().zip(world.aabbs()).enumerate() {
                let b = CullBox {
                    center_rel: Vec3A::from(aabb.center()) - origin,
                    half: Vec3A::from(aabb.half_extents()),
                };
                let zc = fwd.dot(b.center_rel);
                let zr = fwd.abs().dot(b.half);
                if zc - zr > max_z || zc + zr < 0.0 || !box_meets_frustum(&planes, &b) {
                    continue;
                }
                let local = |c: Vec3, r: &Mat3| {
                    let rt = Mat3A::from(r.transpose());
                    (rt * rot, rt * (origin - Vec3A::from(c)))
                };
                let ((m, o), geom) = match prim {
                    Prim::Cuboid { c, rot: r, h } => {
                        let (m, o) = local(*c, r);
                        let h = Vec3A::from(*h);
                        (
                            (m, o),
                            Geom::Cuboid {
                                lo: -h - o,
                                hi: h - o,
                                axes: Mat3A::from(*r),
                                aligned: *r == Mat3::IDENTITY,
                            },
                        )
                    }
                    Prim::Cylinder {
                        c,
                        rot: r,
                        radius,
                        half_height,
                    } => (
                        local(*c, r),
                        Geom::Cylinder {
                            radius: *radius,
                            half_height: *half_height,
                        },
                    ),
                    Prim::Capsule {
                        c,
                        rot: r,
                        radius,
                        half_height,
                    } => (
                        local(*c, r),
                        Geom::Capsule {
                            radius: *radius,
                            half_height: *half_height,
                        },
                    ),
                    Prim::Sphere { c, radius } => (
                        (
                            Mat3A::IDENTITY,
                            rot.transpose() * (origin - Vec3A::from(*c)),
                        ),
                        Geom::Sphere { radius: *radius },
                    ),
                    Prim::Mesh => ((Mat3A::IDENTITY, Vec3A::ZERO), Geom::Mesh),
                };
                seen.push((
                    Candidate {
                        m,
                        o,
                        z_min: zc - zr,
                        object: i as u32,
                        texture: world.texture_of(i as u32),
                        geom,
                    },
                    b,
                ));
            }
        }
        seen.sort_by(|a, b| a.0.z_min.total_cmp(&b.0.z_min));
        let (candidates, boxes) = seen.into_iter().unzip();
        Self {
            world,
            pose: *pose,
            rot,
            candidates,
            boxes,
            max_z,
        }
    }

    /// Indices (into the view) of the objects in `from` that may meet the bundle `bounds`.
    fn cull(&self, from: &[u32], bounds: &RayBounds, out: &mut Vec<u32>) {
        out.clear();
        let planes = frustum_planes(&self.rot, bounds);
        out.extend(from.iter().copied().filter(|&k| {
            self.boxes
                .get(k as usize)
                .is_some_and(|b| box_meets_frustum(&planes, b))
                && self
                    .candidates
                    .get(k as usize)
                    .is_some_and(|c| !box_faces_separate(c, bounds))
        }));
    }

    /// The nearest hits of the rays of a packet (lanes without a ray are skipped) among
    /// the candidates `list` (sorted by `z_min`, so the loop stops at the first box beyond
    /// every lane's nearest hit), with normals and hit points if `normals`. Boxes are tested
    /// on all lanes together (the arithmetic of [`ray_box`], lane-wise), other shapes lane by
    /// lane.
    #[inline(always)]
    fn cast_packet(&self, list: &[&Candidate], packet: &RayPacket, normals: bool) -> PacketHits {
        let (rx, ry, rz) = (packet.x, packet.y, packet.z);
        let start: [f32; LANES] = std::array::from_fn(|l| {
            if packet.valid & (1 << l) != 0 {
                self.max_z
            } else {
                -1.0
            }
        });
        // Unused lanes start with a negative bound: nothing can improve them.
        let mut best = Vec4::from_array(start);
        // Bit masks of the lanes that hit something, and of those whose nearest hit is a box
        // (its normal is computed with the hit); the texture of each lane's nearest hit.
        let (mut mask, mut box_mask) = (0u8, 0u8);
        let mut texture = [0u32; LANES];
        // The nearest non-box hit of each lane (its normal is computed at the end).
        let mut other: [Option<&Candidate>; LANES] = [None; LANES];
        // World normals of box hits, lane-wise (x, y, z components).
        let mut best_n = [Vec4::ZERO; 3];
        // The rays in the world frame, and their reciprocals, for the axis-aligned boxes
        // (their `m` is the camera rotation: the same arithmetic as `local` below).
        let world_dir = |k: usize| {
            let (a, b, d) = (self.rot.x_axis[k], self.rot.y_axis[k], self.rot.z_axis[k]);
            Vec4::splat(a) * rx + Vec4::splat(b) * ry + Vec4::splat(d) * rz
        };
        let dw = [world_dir(0), world_dir(1), world_dir(2)];
        let inv_dw = [dw[0].recip(), dw[1].recip(), dw[2].recip()];
        for &c in list {
            if c.z_min > best.max_element() {
                break;
            }
            match c.geom {
                Geom::Cuboid {
                    lo,
                    hi,
                    axes,
                    aligned,
                    ..
                } => {
                    let m = &c.m;
                    let local = |k: usize| {
                        let (a, b, d) = (m.x_axis[k], m.y_axis[k], m.z_axis[k]);
                        Vec4::splat(a) * rx + Vec4::splat(b) * ry + Vec4::splat(d) * rz
                    };
                    let (d, inv) = if aligned {
                        (dw, inv_dw)
                    } else {
                        let d = [local(0), local(1), local(2)];
                        (d, [d[0].recip(), d[1].recip(), d[2].recip()])
                    };
                    let axis = |k: usize| {
                        let inv = inv[k];
                        let t1 = Vec4::splat(lo[k]) * inv;
                        let t2 = Vec4::splat(hi[k]) * inv;
                        (t1.min(t2), t1.max(t2))
                    };
                    let ((lx, hx), (ly, hy), (lz, hz)) = (axis(0), axis(1), axis(2));
                    let t_in = lx.max(ly).max(lz).max(Vec4::ZERO);
                    let t_out = hx.min(hy).min(hz);
                    let take = t_out.cmpge(t_in) & t_in.cmple(best);
                    let bits = take.bitmask();
                    if bits != 0 {
                        best = Vec4::select(take, t_in, best);
                        let bits = bits as u8;
                        mask |= bits;
                        box_mask |= bits;
                        for (l, t) in texture.iter_mut().enumerate() {
                            if bits & (1 << l) != 0 {
                                *t = c.texture;
                            }
                        }
                        if normals {
                            // The entry face: the axis of the latest slab entry (ties to the
                            // lower axis), facing against the ray.
                            let on_x = lx.cmpge(ly) & lx.cmpge(lz);
                            let on_y = ly.cmpge(lz);
                            let sign = |k: usize| -d[k].signum();
                            let (sx, sy, sz) = (sign(0), sign(1), sign(2));
                            for (j, n) in best_n.iter_mut().enumerate() {
                                let face = Vec4::select(
                                    on_x,
                                    sx * axes.x_axis[j],
                                    Vec4::select(on_y, sy * axes.y_axis[j], sz * axes.z_axis[j]),
                                );
                                *n = Vec4::select(take, face, *n);
                            }
                        }
                    }
                }
                _ => {
                    for l in 0..LANES {
                        let b = best[l];
                        if c.z_min > b {
                            continue;
                        }
                        if let Some(t) = self.hit(c, packet.lane(l), b)
                            && t <= b
                        {
                            best[l] = t;
                            other[l] = Some(c);
                            texture[l] = c.texture;
                            mask |= 1 << l;
                            box_mask &= !(1 << l);
                        }
                    }
                }
            }
        }
        // World hit points: origin + world ray * t, lane-wise.
        let point = if normals {
            let o = self.pose.translation;
            [
                Vec4::splat(o.x) + dw[0] * best,
                Vec4::splat(o.y) + dw[1] * best,
                Vec4::splat(o.z) + dw[2] * best,
            ]
        } else {
            [Vec4::ZERO; 3]
        };
        if normals && mask & !box_mask != 0 {
            for (l, c) in other.iter().enumerate() {
                if let Some(c) = c
                    && (mask & !box_mask) & (1 << l) != 0
                {
                    let n = self.normal(c, packet.lane(l), best[l]);
                    for (k, comp) in best_n.iter_mut().enumerate() {
                        comp[l] = n[k];
                    }
                }
            }
        }
        PacketHits {
            mask,
            toi: best,
            normal: best_n,
            point,
            texture,
        }
    }

    /// The entry parameter of ray `r` into candidate `c`, if it hits within `max_t`.
    #[inline]
    fn hit(&self, c: &Candidate, r: Vec3A, max_t: f32) -> Option<f32> {
        match c.geom {
            Geom::Cuboid { lo, hi, .. } => ray_box(c.m * r, lo, hi),
            Geom::Cylinder {
                radius,
                half_height,
            } => ray_cylinder(c.o.into(), (c.m * r).into(), radius, half_height).map(|(t, _)| t),
            Geom::Sphere { radius } => ray_sphere(c.o.into(), r.into(), radius),
            Geom::Capsule {
                radius,
                half_height,
            } => ray_capsule(c.o.into(), (c.m * r).into(), radius, half_height),
            Geom::Mesh => {
                let ray = Ray::new(self.pose.translation, (self.rot * r).into());
                self.world.cast_object_parry(c.object, &ray, max_t)
            }
        }
    }

    /// The world-frame outward normal of candidate `c` where ray `r` enters it at `t`.
    fn normal(&self, c: &Candidate, r: Vec3A, t: f32) -> Vec3 {
        // Object-frame normal to world: the object's rotation is `rot_cam * m^T`.
        let to_world =
            |n: Vec3A| Vec3::from(self.rot * (c.m.transpose() * n)).normalize_or(Vec3::Z);
        match c.geom {
            Geom::Cuboid { lo, hi, .. } => {
                let d = c.m * r;
                let inv = d.recip();
                let lo = (lo * inv).min(hi * inv);
                let axis = if lo.x >= lo.y && lo.x >= lo.z {
                    0
                } else if lo.y >= lo.z {
                    1
                } else {
                    2
                };
                // A column of the box's rotation: unit already (no normalisation).
                let sign = -d[axis].signum();
                match self.world.prims().get(c.object as usize) {
                    Some(Prim::Cuboid { rot, .. }) => rot.col(axis) * sign,
                    _ => {
                        let mut n = Vec3A::ZERO;
                        n[axis] = sign;
                        to_world(n)
                    }
                }
            }
            Geom::Cylinder {
                radius,
                half_height,
            } => {
                let d = Vec3::from(c.m * r);
                let p = Vec3::from(c.o) + d * t;
                match ray_cylinder(c.o.into(), d, radius, half_height) {
                    Some((_, true)) => to_world(Vec3A::new(0.0, 0.0, -d.z.signum())),
                    _ => to_world(Vec3A::new(p.x, p.y, 0.0)),
                }
            }
            Geom::Sphere { .. } => Vec3::from(self.rot * (c.o + r * t)).normalize_or(Vec3::Z),
            Geom::Capsule { half_height, .. } => {
                let p = c.o + c.m * r * t;
                let axis_point = Vec3A::new(0.0, 0.0, p.z.clamp(-half_height, half_height));
                to_world(p - axis_point)
            }
            Geom::Mesh => {
                let ray = Ray::new(self.pose.translation, (self.rot * r).into());
                self.world
                    .cast_object_parry_normal(c.object, &ray, self.max_z)
                    .unwrap_or(Vec3::Z)
            }
        }
    }
}

/// Renders every pixel of `out` (row-major, `rays`' width) by runs of up to [`LANES`]
/// pixels of a row: `f(index of the first pixel, hits, values)`; lane `l` of the hits is
/// pixel `l` of the values (there may be fewer values than lanes at the end of a row).
pub(crate) fn render_tiles<T: Send>(
    view: &View<'_>,
    rays: &TiledRays,
    out: &mut [T],
    parallel: bool,
    normals: bool,
    f: impl Fn(usize, &PacketHits, &mut [T]) + Sync,
) {
    let w = rays.width;
    let all: Vec<u32> = (0..view.candidates.len() as u32).collect();
    for_each_row(out, w * TILE, parallel, |band, px| {
        let Some(Some(band_bounds)) = rays.bands.get(band) else {
            let none = PacketHits {
                mask: 0,
                toi: Vec4::ZERO,
                normal: [Vec4::ZERO; 3],
                point: [Vec4::ZERO; 3],
                texture: [0; LANES],
            };
            for (j, p) in px.iter_mut().enumerate() {
                f(band * TILE * w + j, &none, std::slice::from_mut(p));
            }
            return;
        };
        let mut band_list = Vec::with_capacity(all.len());
        view.cull(&all, band_bounds, &mut band_list);
        let mut tile_idx = Vec::with_capacity(band_list.len());
        let mut tile_list: Vec<&Candidate> = Vec::with_capacity(band_list.len());
        let rows = px.len() / w;
        for tx in 0..rays.tiles_x {
            let tile_bounds = rays.tiles.get(band * rays.tiles_x + tx).copied().flatten();
            match &tile_bounds {
                Some(b) => view.cull(&band_list, b, &mut tile_idx),
                None => tile_idx.clear(),
            }
            tile_list.clear();
            tile_list.extend(
                tile_idx
                    .iter()
                    .filter_map(|&k| view.candidates.get(k as usize)),
            );
            let x_end = ((tx + 1) * TILE).min(w);
            for yy in 0..rows {
                for x in (tx * TILE..x_end).step_by(LANES) {
                    let row = (band * TILE + yy) * w;
                    let Some(packet) = rays
                        .packets
                        .get((band * TILE + yy) * rays.width.div_ceil(LANES) + x / LANES)
                    else {
                        continue;
                    };
                    let hits = view.cast_packet(&tile_list, packet, normals);
                    let n = LANES.min(x_end - x);
                    if let Some(p) = px.get_mut(yy * w + x..yy * w + x + n) {
                        f(row + x, &hits, p);
                    }
                }
            }
        }
    });
}

/// Solid ray-box entry parameter in the box frame, the slab bounds `lo = -h - o`,
/// `hi = h - o` relative to the ray origin `o` (`None`: misses).
#[inline]
fn ray_box(d: Vec3A, lo: Vec3A, hi: Vec3A) -> Option<f32> {
    let inv = d.recip();
    let t1 = lo * inv;
    let t2 = hi * inv;
    let t_in = t1.min(t2).max_element().max(0.0);
    let t_out = t1.max(t2).min_element();
    // Written so that a NaN (origin on a face plane, ray parallel to it) is a miss.
    if t_out >= t_in { Some(t_in) } else { None }
}

/// The interval of a ray in the infinite z cylinder of radius `radius` (`None`: misses).
fn cylinder_interval(o: Vec3, d: Vec3, radius: f32) -> Option<(f32, f32)> {
    let a = d.x * d.x + d.y * d.y;
    if a <= 0.0 {
        return (o.x * o.x + o.y * o.y <= radius * radius)
            .then_some((f32::NEG_INFINITY, f32::INFINITY));
    }
    // Closest approach to the axis, then the half chord (stabler than the plain quadratic).
    let tc = -(o.x * d.x + o.y * d.y) / a;
    let (px, py) = (o.x + tc * d.x, o.y + tc * d.y);
    let q = radius * radius - (px * px + py * py);
    if q < 0.0 {
        return None;
    }
    let hc = (q / a).sqrt();
    Some((tc - hc, tc + hc))
}

/// Solid ray-cylinder (along z) entry: `(t, entered through a cap)`.
fn ray_cylinder(o: Vec3, d: Vec3, radius: f32, half_height: f32) -> Option<(f32, bool)> {
    let (l0, l1) = cylinder_interval(o, d, radius)?;
    let (z0, z1) = if d.z != 0.0 {
        let inv = 1.0 / d.z;
        let (a, b) = ((-half_height - o.z) * inv, (half_height - o.z) * inv);
        (a.min(b), a.max(b))
    } else if o.z.abs() <= half_height {
        (f32::NEG_INFINITY, f32::INFINITY)
    } else {
        return None;
    };
    let (t_in, cap) = if z0 > l0 { (z0, true) } else { (l0, false) };
    let t_out = z1.min(l1);
    if t_out < t_in.max(0.0) {
        return None;
    }
    Some((t_in.max(0.0), cap))
}

/// Solid ray-sphere entry, with `o` the ray origin relative to the centre.
fn ray_sphere(o: Vec3, d: Vec3, radius: f32) -> Option<f32> {
    let a = d.length_squared();
    let tc = -o.dot(d) / a;
    let q = radius * radius - (o + d * tc).length_squared();
    if q < 0.0 {
        return None;
    }
    let hc = (q / a).sqrt();
    let t1 = tc + hc;
    if t1 < 0.0 {
        return None;
    }
    Some((tc - hc).max(0.0))
}

/// Solid ray-capsule (segment along z from `-half_height` to `half_height`) entry.
fn ray_capsule(o: Vec3, d: Vec3, radius: f32, half_height: f32) -> Option<f32> {
    let mut best: Option<f32> = None;
    let mut take = |t: f32| {
        if best.is_none_or(|b| t < b) {
            best = Some(t);
        }
    };
    if let Some((l0, l1)) = cylinder_interval(o, d, radius) {
        let (z0, z1) = if d.z != 0.0 {
            let inv = 1.0 / d.z;
            let (a, b) = ((-half_height - o.z) * inv, (half_height - o.z) * inv);
            (a.min(b), a.max(b))
        } else if o.z.abs() <= half_height {
            (f32::NEG_INFINITY, f32::INFINITY)
        } else {
            (f32::INFINITY, f32::NEG_INFINITY)
        };
        let (t_in, t_out) = (l0.max(z0), l1.min(z1));
        if t_out >= t_in.max(0.0) {
            take(t_in.max(0.0));
        }
    }
    for z in [-half_height, half_height] {
        if let Some(t) = ray_sphere(o - Vec3::new(0.0, 0.0, z), d, radius) {
            take(t);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn primitives_match_simple_cases() {
        let slab = |o: Vec3A| (-Vec3A::ONE - o, Vec3A::ONE - o);
        let (lo, hi) = slab(Vec3A::new(-5.0, 0.0, 0.0));
        let t = ray_box(Vec3A::X, lo, hi).unwrap();
        assert!((t - 4.0).abs() < 1e-6);
        let (lo, hi) = slab(Vec3A::ZERO);
        assert!(ray_box(Vec3A::X, lo, hi).unwrap().abs() < f32::EPSILON);
        let (lo, hi) = slab(Vec3A::new(-5.0, 2.0, 0.0));
        assert!(ray_box(Vec3A::X, lo, hi).is_none());
        let (t, cap) = ray_cylinder(Vec3::new(0.0, 0.0, 5.0), -Vec3::Z, 1.0, 2.0).unwrap();
        assert!((t - 3.0).abs() < 1e-6 && cap);
        let (t, cap) = ray_cylinder(Vec3::new(5.0, 0.0, 0.0), -Vec3::X, 1.0, 2.0).unwrap();
        assert!((t - 4.0).abs() < 1e-6 && !cap);
        assert!((ray_sphere(Vec3::new(0.0, 0.0, -5.0), Vec3::Z, 1.0).unwrap() - 4.0).abs() < 1e-6);
        let t = ray_capsule(Vec3::new(0.0, 0.0, 10.0), -Vec3::Z, 1.0, 2.0).unwrap();
        assert!((t - 7.0).abs() < 1e-6);
    }
}
