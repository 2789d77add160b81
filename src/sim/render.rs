//! The ray-casting renderer: one camera of the rig at one instant (or over an exposure for motion blur).
//! Centre sample per pixel, then 4 more rotated-grid samples on object/depth edges (adaptive
//! anti-aliasing); sun + sky lighting with shadows, Blinn–Phong highlights and Fresnel sky reflections
//! on glazed and glass insulators; filtered procedural textures; vignetting, gain / white balance and
//! sensor noise. Rows run in parallel on rayon.

use super::geom::{Hit, Material, Ray, TileObjects};
use super::ground::GroundBounds;
use super::scene::{World, OBJ_SKY, OBJ_TERRAIN};
use crate::hash::splitmix64;
use crate::stereo::CameraIntrinsics;
use nalgebra::{Matrix3, Point2, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

type P3 = Point3<f64>;
type V3 = Vector3<f64>;

const FAR_M: f64 = 6000.0;

/// One camera for one exposure: intrinsics plus its pose at the exposure's start and end.
#[derive(Debug, Clone)]
pub struct CameraShot {
    pub width: u32,
    pub height: u32,
    pub intr: CameraIntrinsics,
    pub world_from_cam: [Matrix3<f64>; 2],
    pub centre: [P3; 2],
    /// Multiplicative gain and per-channel white balance (R, G, B).
    pub gain: f64,
    pub white_balance: [f64; 3],
    pub noise_sigma: f64,
    pub motion_blur: bool,
    pub noise_seed: u64,
}

impl CameraShot {
    /// World ray through pixel (u, v) (OpenCV convention: pixel centres at integers) at exposure fraction tf.
    pub fn ray(&self, u: f64, v: f64, tf: f64) -> Ray {
        let (x, y) = if self.intr.dist.iter().all(|d| *d == 0.0) {
            // Pinhole: `normalize` without the distortion model's call.
            let k = &self.intr.k;
            let yn = (v - k[(1, 2)]) / k[(1, 1)];
            ((u - k[(0, 2)] - k[(0, 1)] * yn) / k[(0, 0)], yn)
        } else {
            self.intr.normalize(&Point2::new(u, v))
        };
        if !self.motion_blur || tf <= 0.0 {
            // One normalisation, of the world direction (the rotation keeps the length).
            let r = &self.world_from_cam[0];
            let d = V3::new(
                r[(0, 0)] * x + r[(0, 1)] * y + r[(0, 2)],
                r[(1, 0)] * x + r[(1, 1)] * y + r[(1, 2)],
                r[(2, 0)] * x + r[(2, 1)] * y + r[(2, 2)],
            );
            let inv = 1.0 / d.norm();
            return Ray {
                origin: self.centre[0],
                dir: d * inv,
            };
        }
        let d_cam = V3::new(x, y, 1.0).normalize();
        let (rot, c) = if self.motion_blur && tf > 0.0 {
            // Linear blend of the two poses; re-orthonormalising is unnecessary for mm-scale motion.
            let r = self.world_from_cam[0] * (1.0 - tf) + self.world_from_cam[1] * tf;
            let c = self.centre[0] + (self.centre[1] - self.centre[0]) * tf;
            (r, c)
        } else {
            (self.world_from_cam[0], self.centre[0])
        };
        Ray {
            origin: c,
            dir: (rot * d_cam).normalize(),
        }
    }
}

/// Centre rays of one pixel row of a pinhole shot without motion blur: the normalised-plane y is the
/// row's, x is affine in u, so the world direction before normalisation is `d0 + u · du` (two divisions
/// per pixel saved against `CameraShot::ray`; the same ray up to rounding).
struct RowRays {
    origin: P3,
    d0: V3,
    du: V3,
}

impl RowRays {
    /// None where `CameraShot::ray`'s general path is needed (lens distortion, motion blur).
    fn new(shot: &CameraShot, v: f64) -> Option<Self> {
        if shot.motion_blur || shot.intr.dist.iter().any(|d| *d != 0.0) {
            return None;
        }
        let k = &shot.intr.k;
        let yn = (v - k[(1, 2)]) / k[(1, 1)];
        let inv_fx = 1.0 / k[(0, 0)];
        let x0 = (-k[(0, 2)] - k[(0, 1)] * yn) * inv_fx;
        let r = &shot.world_from_cam[0];
        let (c0, c1, c2) = (r.column(0), r.column(1), r.column(2));
        Some(Self {
            origin: shot.centre[0],
            d0: c0 * x0 + c1 * yn + c2,
            du: c0 * inv_fx,
        })
    }

    #[inline]
    fn ray(&self, u: f64) -> Ray {
        let d = self.d0 + self.du * u;
        Ray {
            origin: self.origin,
            dir: d * (1.0 / d.norm()),
        }
    }
}

/// A rendered image: 8-bit BGR (OpenCV order), per-pixel object id and ray distance of the centre sample.
pub struct Rendered {
    pub width: u32,
    pub height: u32,
    pub bgr: Vec<u8>,
    pub ids: Vec<u32>,
    pub range_m: Vec<f32>,
    /// Pixels that got the extra anti-aliasing samples (all of them with motion blur).
    pub aa_pixels: usize,
    /// Why, per anti-aliased pixel (the first reason that holds): [an object id differs from a
    /// neighbour's, a depth step with terrain on both sides, a depth step on an object].
    pub aa_why: [usize; 3],
    /// Process CPU seconds of the phases: [tile lists, terrain raster, centre samples, anti-aliasing
    /// (edge test included), sensor]. Meaningful when nothing else runs in the process (`bench sim`).
    pub phase_cpu_s: [f64; 5],
}

impl Rendered {
    /// The image as an owned 8-bit 3-channel BGR `Mat` (what the capture and the vegetation tests feed
    /// the detectors).
    pub fn to_bgr_mat(&self) -> opencv::Result<opencv::core::Mat> {
        use opencv::prelude::*;
        opencv::core::Mat::from_slice(&self.bgr)?
            .reshape(3, self.height as i32)?
            .try_clone()
    }
}

/// Nearest surface along a ray: (distance, object id, normal, material); terrain and sky included.
pub fn trace(world: &World, ray: &Ray) -> (f64, u32, V3, Option<Material>) {
    trace_with(world, None, ray)
}

/// `trace` with the ground search accelerated by `ground` (what `render` uses).
pub fn trace_with(
    world: &World,
    ground: Option<&GroundBounds>,
    ray: &Ray,
) -> (f64, u32, V3, Option<Material>) {
    trace_culled(world, ground, ray, &TileObjects::All, None)
}

/// `trace_with`, searching only the objects of the ray's screen tile (`tile_mask`), and starting the ground search at `ground_lo` when given (a lower
/// bound on the ground distance from `raster`).
fn trace_culled(
    world: &World,
    ground: Option<&GroundBounds>,
    ray: &Ray,
    objects: &TileObjects,
    ground_lo: Option<f64>,
) -> (f64, u32, V3, Option<Material>) {
    // The ground first: its distance bounds the object search, so everything behind the ground is culled
    // at the BVH's top boxes (the same nearest surface as searching objects first).
    let t_ground = match (ground, ground_lo) {
        (Some(g), Some(lo)) => g.intersect_from(world, &ray.origin, &ray.dir, lo),
        (Some(g), None) => g.intersect(world, &ray.origin, &ray.dir, FAR_M),
        (None, _) => world.terrain.intersect(&ray.origin, &ray.dir, FAR_M),
    };
    let t_obj = t_ground.unwrap_or(FAR_M);
    let hit: Option<Hit> = match objects {
        TileObjects::All => world.bvh.intersect(ray, t_obj),
        TileObjects::Prims { near_m, .. } if t_obj < *near_m => None,
        TileObjects::Prims { list, .. } => world.bvh.intersect_among(ray, t_obj, list),
        TileObjects::Nothing => None,
    };
    match (hit, t_ground) {
        (Some(h), _) => (h.t, h.obj, h.normal, Some(h.mat)),
        (None, Some(t)) => {
            let p = ray.origin + ray.dir * t;
            (
                t,
                OBJ_TERRAIN,
                ground_normal(world, p.x, p.y),
                Some(Material::Terrain),
            )
        }
        (None, None) => (f64::INFINITY, OBJ_SKY, V3::zeros(), None),
    }
}

/// Ground normal from central differences of the height model over ±0.5 m (four grid lookups instead of
/// the analytic gradient's six cosines; the hills' shortest wavelength is 17 m, so the two agree to well
/// under a tenth of a degree).
fn ground_normal(world: &World, x: f64, y: f64) -> V3 {
    let (gx, gy) = world.terrain.central_diffs(x, y);
    V3::new(-gx, -gy, 1.0).normalize()
}

#[cfg(test)]
fn hash3(x: i64, y: i64, z: i64) -> f64 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 29;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 32;
    (h >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
}

/// `x.floor()` for |x| < 2⁶³ without the libm call (baseline x86-64 has no SSE4.1 `roundsd`): a
/// truncating conversion, one down for negative non-integers. Exactly `floor` on that range.
#[inline]
fn floor_i(x: f64) -> i64 {
    let i = x as i64;
    i - ((i as f64) > x) as i64
}

/// Value noise in [-1, 1] with C¹ interpolation. The corner hashes are `hash3`'s, with its products shared
/// between corners ((i + 1)·K = i·K + K in wrapping arithmetic: the same values, 3 multiplies instead of 24).
fn vnoise(p: &V3) -> f64 {
    vnoise_lane(p.x, p.y, p.z)
}

/// `vnoise` at (px, py, pz).
#[inline(always)]
fn vnoise_lane(px: f64, py: f64, pz: f64) -> f64 {
    let (ix, iy, iz) = (floor_i(px), floor_i(py), floor_i(pz));
    let (fx, fy, fz) = (ix as f64, iy as f64, iz as f64);
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (ux, uy, uz) = (s(px - fx), s(py - fy), s(pz - fz));
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    const KX: u64 = 0x9E37_79B9_7F4A_7C15;
    const KY: u64 = 0xC2B2_AE3D_27D4_EB4F;
    const KZ: u64 = 0x1656_67B1_9E37_79F9;
    let hx = [
        (ix as u64).wrapping_mul(KX),
        (ix as u64).wrapping_mul(KX).wrapping_add(KX),
    ];
    let hy = [
        (iy as u64).wrapping_mul(KY),
        (iy as u64).wrapping_mul(KY).wrapping_add(KY),
    ];
    let hz = [
        (iz as u64).wrapping_mul(KZ),
        (iz as u64).wrapping_mul(KZ).wrapping_add(KZ),
    ];
    let fin = |mut h: u64| {
        h ^= h >> 29;
        h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h ^= h >> 32;
        // Through i64: < 2⁵³, so the same value, with the one-instruction signed conversion.
        ((h >> 11) as i64) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    let mut c = [0.0; 8];
    for (k, v) in c.iter_mut().enumerate() {
        *v = fin(hx[k & 1] ^ hy[(k >> 1) & 1] ^ hz[(k >> 2) & 1]);
    }
    let x00 = lerp(c[0], c[1], ux);
    let x10 = lerp(c[2], c[3], ux);
    let x01 = lerp(c[4], c[5], ux);
    let x11 = lerp(c[6], c[7], ux);
    lerp(lerp(x00, x10, uy), lerp(x01, x11, uy), uz)
}

/// Fractal noise from wavelength `wl_max` down; octaves finer than the pixel footprint fade out so
/// textures stay filtered instead of aliasing.
fn fbm(p: &V3, wl_max: f64, octaves: u32, footprint_m: f64) -> f64 {
    let mut sum = 0.0;
    let mut norm = 0.0;
    let mut wl = wl_max;
    let mut amp = 1.0;
    // Reciprocals once: 1 / wl doubles exactly with each halving of wl.
    let inv_fp = 1.0 / footprint_m;
    let mut inv_wl = 1.0 / wl;
    for o in 0..octaves {
        let fade = ((wl * inv_fp - 1.0) * 0.5).clamp(0.0, 1.0);
        norm += amp;
        if fade > 0.0 {
            sum += amp * fade * vnoise(&(p * inv_wl + V3::repeat(o as f64 * 17.13)));
        }
        wl *= 0.5;
        inv_wl *= 2.0;
        amp *= 0.62;
    }
    sum / norm
}

fn sky(world: &World, d: &V3) -> V3 {
    let up = d.z.max(0.0);
    let horizon = V3::new(0.78, 0.84, 0.92);
    let zenith = V3::new(0.28, 0.46, 0.82);
    let base = horizon + (zenith - horizon) * up.powf(0.45);
    let mu = d.dot(&world.sun_dir).max(0.0);
    let glow = V3::new(1.0, 0.95, 0.85) * (0.25 * mu.powi(8) + 6.0 * mu.powi(900));
    if d.z < 0.0 {
        // Below the horizon but past the terrain's far distance: haze.
        return horizon * 0.9;
    }
    base + glow
}

struct Surf {
    albedo: V3,
    spec: f64,
    shininess: f64,
    fresnel: f64,
}

/// The ground texture's coarse colour-class terms (grass / dry grass patches, bare soil) at a ground
/// point, unfaded: 7 octaves of 3-D noise, wavelengths 40 m … 3 m.
fn ground_classes(pv: &V3) -> [f64; 2] {
    [
        fbm(pv, 40.0, 4, 0.0),
        fbm(&(pv + V3::new(91.0, 7.0, 0.0)), 12.0, 3, 0.0),
    ]
}

/// `ground_classes` at (xs[i], y, height(xs[i], y)) into `out[i]` (as f32), 8 points at a time: lanes
/// of the same operations, which the compiler turns into vector instructions in the AVX2 copy (chosen at
/// run time; AVX2 rather than AVX-512, whose target features need a newer compiler than the crate's
/// rust-version), so the values are `ground_classes`' exactly.
fn ground_classes_row(xs: &[f64], y: f64, height: impl Fn(f64, f64) -> f64, out: &mut [[f32; 2]]) {
    let n = xs.len().min(out.len());
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    {
        static AVX2: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        if *AVX2.get_or_init(|| std::arch::is_x86_feature_detected!("avx2")) {
            while done + 8 <= n {
                let mut p = [[0.0; 8]; 3];
                for l in 0..8 {
                    let x = xs[done + l];
                    (p[0][l], p[1][l], p[2][l]) = (x, y, height(x, y));
                }
                // SAFETY: the CPU has AVX2 (checked at run time just above).
                let c = unsafe { ground_classes8_avx2(&p) };
                for l in 0..8 {
                    out[done + l] = [c[0][l] as f32, c[1][l] as f32];
                }
                done += 8;
            }
        }
    }
    for i in done..n {
        let x = xs[i];
        let c = ground_classes(&V3::new(x, y, height(x, y)));
        out[i] = [c[0] as f32, c[1] as f32];
    }
}

/// `ground_classes` of 8 points (coordinates by axis), in lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn ground_classes8_avx2(p: &[[f64; 8]; 3]) -> [[f64; 8]; 2] {
    let q = [
        p[0].map(|x| x + 91.0),
        p[1].map(|y| y + 7.0),
        p[2].map(|z| z + 0.0),
    ];
    [fbm8(p, 40.0, 4), fbm8(&q, 12.0, 3)]
}

/// `fbm` with a zero footprint (every octave unfaded) at 8 points, the same operations per lane.
#[inline(always)]
fn fbm8(p: &[[f64; 8]; 3], wl_max: f64, octaves: u32) -> [f64; 8] {
    let mut sum = [0.0; 8];
    let mut norm = 0.0;
    let mut wl = wl_max;
    let mut amp = 1.0;
    let inv_fp = 1.0 / 0.0f64;
    let mut inv_wl = 1.0 / wl;
    for o in 0..octaves {
        let fade = ((wl * inv_fp - 1.0) * 0.5).clamp(0.0, 1.0);
        norm += amp;
        let off = o as f64 * 17.13;
        let mut v = [0.0; 8];
        for l in 0..8 {
            v[l] = vnoise_lane(
                p[0][l] * inv_wl + off,
                p[1][l] * inv_wl + off,
                p[2][l] * inv_wl + off,
            );
        }
        for l in 0..8 {
            sum[l] += amp * fade * v[l];
        }
        wl *= 0.5;
        inv_wl *= 2.0;
        amp *= 0.62;
    }
    sum.map(|s| s / norm)
}

/// Pixel footprint below which the coarse terms come from the 0.5 m grid (`GroundFieldCache`): up to
/// a footprint of 1 m every one of their octaves (≥ 3 m) is unfaded (fade = (wl / fp − 1) / 2 ≥ 1), so the
/// grid holds exactly what would be evaluated. Its tiles are filled once per world and serve every frame
/// and both cameras.
const COARSE_CACHE_FP_M: f64 = 1.0;

fn material(world: &World, g: &GroundBounds, mat: Material, p: &P3, _n: &V3, fp: f64) -> Surf {
    let pv = p.coords;
    let plain = |a: V3, spec, shininess| Surf {
        albedo: a,
        spec,
        shininess,
        fresnel: 0.0,
    };
    match mat {
        Material::Terrain => {
            // The coarse terms that set the colour classes (grass / dry / soil) stay the 3-D noise of the
            // reference renderer: one frame sees less than a 40 m patch, so its mean colour is this very
            // realisation. The fine terms only modulate brightness around 1 and average out within a
            // frame: 2-D noise there (11 of the 18 octaves, at half the corner hashes each).
            let (x, y) = (pv.x, pv.y);
            let cached = if fp < COARSE_CACHE_FP_M {
                g.coarse_tex.get(x, y, |xs, y, out| {
                    ground_classes_row(xs, y, |x, y| world.terrain.height(x, y), out)
                })
            } else {
                None
            };
            let [patch, bare] = cached.unwrap_or_else(|| {
                [
                    fbm(&pv, 40.0, 4, fp),
                    fbm(&(pv + V3::new(91.0, 7.0, 0.0)), 12.0, 3, fp),
                ]
            });
            let (fine, blades) = super::texture::ground_fine(x, y, fp);
            let grass = V3::new(0.16, 0.24, 0.07);
            let dry = V3::new(0.30, 0.27, 0.13);
            let soil = V3::new(0.30, 0.22, 0.14);
            let mut a = grass + (dry - grass) * (0.5 + patch).clamp(0.0, 1.0);
            if bare > 0.25 {
                a = a + (soil - a) * ((bare - 0.25) * 4.0).clamp(0.0, 1.0);
            }
            if let Some((o, dir, half_w)) = world.terrain.road {
                let rel = pv - o.coords;
                let lat = (rel - dir * rel.dot(&dir)).xy();
                // Off the track (most of the ground): no square root, no blend.
                if lat.norm_squared() < half_w * half_w {
                    let edge = ((half_w - lat.norm()) / 0.4).clamp(0.0, 1.0);
                    a = a + (V3::new(0.46, 0.43, 0.39) - a) * edge;
                }
            }
            Surf {
                albedo: a * (1.0 + 0.6 * fine + 0.35 * blades).max(0.2),
                spec: 0.0,
                shininess: 1.0,
                fresnel: 0.0,
            }
        }
        // Trees are shaded by foliage.rs (in `radiance`); this is foliage outside any tree.
        Material::Foliage | Material::Bark => plain(super::foliage::untinted(mat), 0.0, 1.0),
        Material::Steel => plain(
            V3::new(0.50, 0.52, 0.54) * (1.0 + 0.15 * fbm(&pv, 0.5, 3, fp)),
            0.25,
            18.0,
        ),
        Material::Aluminium => plain(V3::new(0.60, 0.61, 0.63), 0.5, 26.0),
        Material::CapIron => plain(V3::new(0.36, 0.36, 0.37), 0.35, 24.0),
        Material::Silicone => plain(V3::new(0.52, 0.52, 0.55), 0.12, 10.0),
        Material::Glass => Surf {
            albedo: V3::new(0.08, 0.26, 0.20),
            spec: 1.2,
            shininess: 140.0,
            fresnel: 1.0,
        },
        Material::PorcelainBrown => Surf {
            albedo: V3::new(0.32, 0.13, 0.05),
            spec: 0.8,
            shininess: 90.0,
            fresnel: 0.6,
        },
        Material::PorcelainWhite => Surf {
            albedo: V3::new(0.76, 0.76, 0.73),
            spec: 0.7,
            shininess: 70.0,
            fresnel: 0.5,
        },
    }
}

thread_local! {
    /// The primitive that blocked this thread's last shadow ray (`Bvh::occluded_hinted`), reset at the
    /// start of every row so a row's result never depends on which rows its thread ran before.
    static SHADOW_HINT: std::cell::Cell<u32> = const { std::cell::Cell::new(u32::MAX) };
}

fn reset_shadow_hint() {
    SHADOW_HINT.with(|h| h.set(u32::MAX));
}

/// Linear radiance seen along `ray`, with `pix_angle` the angular size of a pixel (texture filtering).
fn radiance(
    world: &World,
    g: &GroundBounds,
    ray: &Ray,
    pix_angle: f64,
    objects: &TileObjects,
    ground_lo: Option<f64>,
) -> (V3, u32, f64) {
    let hit = trace_culled(world, Some(g), ray, objects, ground_lo);
    (shade(world, g, ray, pix_angle, hit), hit.1, hit.0)
}

/// The nearest surface of a ray as `trace_culled` finds it: distance, object id, normal, material.
type Traced = (f64, u32, V3, Option<Material>);

/// Linear radiance of a traced ray's surface (`radiance` without the search).
fn shade(world: &World, g: &GroundBounds, ray: &Ray, pix_angle: f64, hit: Traced) -> V3 {
    let (t, obj, n, mat) = hit;
    let Some(mat) = mat else {
        return sky(world, &ray.dir);
    };
    let p = ray.origin + ray.dir * t;
    let mut n = n;
    if n.dot(&ray.dir) > 0.0 {
        n = -n; // two-sided surfaces (open tubes seen from inside, back faces)
    }
    let cos_i = (-n.dot(&ray.dir)).max(0.05);
    let fp = t * pix_angle / cos_i.sqrt();
    // Trees: leaf-cluster normals, leaf and bark colour from the tree's own look (foliage.rs).
    let s = match super::foliage::shade(world, obj, mat, &p, &n, fp) {
        Some(ts) => {
            n = ts.normal;
            Surf {
                albedo: ts.albedo,
                spec: ts.spec,
                shininess: ts.shininess,
                fresnel: 0.0,
            }
        }
        None => material(world, g, mat, &p, &n, fp),
    };
    let l = world.sun_dir;
    let ndl = n.dot(&l).max(0.0);
    // Sunlit ground outside every primitive's shadow footprint needs no shadow ray.
    let may_shadow = mat != Material::Terrain || g.shadow.may_shadow(p.x, p.y);
    let lit = if ndl > 0.0 && world.cfg.sun.shadows && may_shadow {
        let sray = Ray {
            origin: p + n * 2e-3,
            dir: l,
        };
        let blocked = SHADOW_HINT.with(|h| {
            let mut hint = h.get();
            let b = world
                .bvh
                .occluded_hinted(&sray, super::ground::SHADOW_REACH_M, &mut hint);
            h.set(hint);
            b
        });
        if blocked {
            0.0
        } else {
            1.0
        }
    } else {
        1.0
    };
    let sun = V3::new(1.0, 0.96, 0.88) * 1.05;
    let amb = V3::new(0.36, 0.42, 0.52) * (0.55 + 0.45 * n.z.max(-1.0));
    let mut c = s.albedo.component_mul(&(sun * (ndl * lit) + amb));
    if s.spec > 0.0 && ndl > 0.0 {
        let h = (l - ray.dir).normalize();
        c += sun * (s.spec * n.dot(&h).max(0.0).powf(s.shininess) * lit);
    }
    if s.fresnel > 0.0 {
        let f = 0.04 + 0.96 * (1.0 - cos_i).powi(5);
        let refl = ray.dir - n * (2.0 * ray.dir.dot(&n));
        let env = if refl.z > 0.0 {
            sky(world, &refl)
        } else {
            V3::new(0.18, 0.2, 0.12)
        };
        c += env * (s.fresnel * f);
    }
    // Aerial perspective.
    let fog = 1.0 - (t * (-1.0 / 3000.0)).exp();
    c + (V3::new(0.72, 0.78, 0.86) - c) * fog
}

/// sRGB encoding of linear [0, 1] to [0, 255] by a 4096-interval table with linear interpolation (off the
/// exact curve by < 0.005 levels, a `powf` per channel saved).
fn srgb_lut() -> &'static [f32] {
    static LUT: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    LUT.get_or_init(|| {
        (0..=SRGB_N + 1)
            .map(|i| {
                let x = (i as f64 / SRGB_N as f64).min(1.0);
                let s = if x <= 0.003_130_8 {
                    12.92 * x
                } else {
                    1.055 * x.powf(1.0 / 2.4) - 0.055
                };
                (s * 255.0) as f32
            })
            .collect()
    })
}

const SRGB_N: usize = 4096;

#[inline]
fn srgb8(lut: &[f32], x: f32) -> f32 {
    let f = x.clamp(0.0, 1.0) * SRGB_N as f32;
    let i = (f as usize).min(SRGB_N);
    let (a, b) = (lut[i], lut[i + 1]);
    a + (b - a) * (f - i as f32)
}

/// 65 536 standard normal deviates (Box–Muller from a fixed seed): sensor noise indexes them with a
/// per-pixel hash instead of drawing from a generator (deterministic, and cheaper than ln/cos per sample).
fn gauss_table() -> &'static [f32] {
    static T: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    T.get_or_init(|| {
        let mut rng = ChaCha8Rng::seed_from_u64(0x6A05_5EED);
        (0..1 << 16)
            .map(|_| {
                let u1: f64 = rng.gen::<f64>().max(1e-12);
                let u2: f64 = rng.gen();
                ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
            })
            .collect()
    })
}

/// The sensor model's per-shot constants: vignetting, gain and white balance, sRGB encoding, noise and
/// quantisation of linear radiance to 8-bit BGR.
struct Sensor<'a> {
    lut: &'a [f32],
    gt: &'a [f32],
    wb: [f32; 3],
    sigma0: f32,
    /// 0.95 × the shot's gain.
    g95: f64,
    cx: f64,
    /// 1 / (half the image diagonal)².
    r_norm: f64,
}

impl Sensor<'_> {
    /// One pixel: `c` linear RGB at column `x` of the row with (y − cy)² = `dy2`, noise bits from
    /// `row_key`; writes B, G, R.
    #[inline(always)]
    fn pixel(&self, c: &Rgb, x: usize, row_key: u64, dy2: f64, px: &mut [u8]) {
        let r2 = ((x as f64 - self.cx).powi(2) + dy2) * self.r_norm;
        let k = (self.g95 * (1.0 - 0.18 * r2)) as f32;
        let bits = splitmix64(row_key ^ x as u64);
        for (j, ch) in [2usize, 1, 0].into_iter().enumerate() {
            let v = srgb8(self.lut, c[ch] * k * self.wb[ch]);
            let sigma = self.sigma0 * (0.6 + 0.8 * (v * (1.0 / 255.0)).sqrt());
            let g = self.gt[((bits >> (16 * j)) & 0xFFFF) as usize];
            // Round half up after the clamp: `round()` on this non-negative range, without libm.
            let q = (v + sigma * g).clamp(0.0, 255.0) + 0.5;
            px[j] = q as u8;
        }
    }

    /// One row (`lin` linear RGB → `out` BGR): 8 pixels at a time in AVX2 lanes where the CPU has
    /// them (the same IEEE operations in the same order, so the same bytes), `pixel` otherwise.
    fn row(&self, lin: &[Rgb], out: &mut [u8], row_key: u64, dy2: f64) {
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        {
            static AVX2: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
            if *AVX2.get_or_init(|| std::arch::is_x86_feature_detected!("avx2")) {
                // SAFETY: the CPU has AVX2 (checked at run time just above).
                done = unsafe { self.row_avx2(lin, out, row_key, dy2) };
            }
        }
        for (x, (c, px)) in lin
            .iter()
            .zip(out.chunks_exact_mut(3))
            .enumerate()
            .skip(done)
        {
            self.pixel(c, x, row_key, dy2, px);
        }
    }

    /// `row` on the first multiple of 8 pixels; returns how many it did.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn row_avx2(&self, lin: &[Rgb], out: &mut [u8], row_key: u64, dy2: f64) -> usize {
        use std::arch::x86_64::*;
        let n = lin.len().min(out.len() / 3) / 8 * 8;
        let (zero, one) = (_mm256_setzero_ps(), _mm256_set1_ps(1.0));
        let lut_n = _mm256_set1_ps(SRGB_N as f32);
        let lut_max = _mm256_set1_epi32(SRGB_N as i32);
        let (c06, c08, inv255) = (
            _mm256_set1_ps(0.6),
            _mm256_set1_ps(0.8),
            _mm256_set1_ps(1.0 / 255.0),
        );
        let (q_max, half) = (_mm256_set1_ps(255.0), _mm256_set1_ps(0.5));
        let sigma0 = _mm256_set1_ps(self.sigma0);
        let (cx, dy2v, r_norm) = (
            _mm256_set1_pd(self.cx),
            _mm256_set1_pd(dy2),
            _mm256_set1_pd(self.r_norm),
        );
        let (g95, one_d, c018) = (
            _mm256_set1_pd(self.g95),
            _mm256_set1_pd(1.0),
            _mm256_set1_pd(0.18),
        );
        for x0 in (0..n).step_by(8) {
            // Vignetting and gain, in f64 as `pixel` does, 4 lanes at a time.
            let xs = |o: usize| {
                _mm256_set_pd(
                    (x0 + o + 3) as f64,
                    (x0 + o + 2) as f64,
                    (x0 + o + 1) as f64,
                    (x0 + o) as f64,
                )
            };
            let k4 = |xv: __m256d| {
                let dx = _mm256_sub_pd(xv, cx);
                let r2 = _mm256_mul_pd(_mm256_add_pd(_mm256_mul_pd(dx, dx), dy2v), r_norm);
                _mm256_cvtpd_ps(_mm256_mul_pd(
                    g95,
                    _mm256_sub_pd(one_d, _mm256_mul_pd(c018, r2)),
                ))
            };
            let k = _mm256_set_m128(k4(xs(4)), k4(xs(0)));
            let mut noise_idx = [[0i32; 8]; 3];
            let mut chan = [[0f32; 8]; 3];
            for l in 0..8 {
                let bits = splitmix64(row_key ^ (x0 + l) as u64);
                for (j, idx) in noise_idx.iter_mut().enumerate() {
                    idx[l] = ((bits >> (16 * j)) & 0xFFFF) as i32;
                }
                let c = lin.get_unchecked(x0 + l);
                // Output order B, G, R: channel j is linear channel 2 − j.
                for (j, ch) in chan.iter_mut().enumerate() {
                    ch[l] = c[2 - j];
                }
            }
            let mut q8 = [[0i32; 8]; 3];
            for j in 0..3 {
                let c = _mm256_loadu_ps(chan[j].as_ptr());
                let wb = _mm256_set1_ps(self.wb[2 - j]);
                let lin_v = _mm256_mul_ps(_mm256_mul_ps(c, k), wb);
                // srgb8: clamp to [0, 1], table index and linear interpolation.
                let f = _mm256_mul_ps(_mm256_max_ps(_mm256_min_ps(lin_v, one), zero), lut_n);
                let i = _mm256_min_epi32(_mm256_cvttps_epi32(f), lut_max);
                let a = _mm256_i32gather_ps::<4>(self.lut.as_ptr(), i);
                let b = _mm256_i32gather_ps::<4>(self.lut.as_ptr().add(1), i);
                let v = _mm256_add_ps(
                    a,
                    _mm256_mul_ps(_mm256_sub_ps(b, a), _mm256_sub_ps(f, _mm256_cvtepi32_ps(i))),
                );
                let sigma = _mm256_mul_ps(
                    sigma0,
                    _mm256_add_ps(
                        c06,
                        _mm256_mul_ps(c08, _mm256_sqrt_ps(_mm256_mul_ps(v, inv255))),
                    ),
                );
                let gi = _mm256_loadu_si256(noise_idx[j].as_ptr() as *const __m256i);
                let g = _mm256_i32gather_ps::<4>(self.gt.as_ptr(), gi);
                let q = _mm256_add_ps(
                    _mm256_max_ps(
                        _mm256_min_ps(_mm256_add_ps(v, _mm256_mul_ps(sigma, g)), q_max),
                        zero,
                    ),
                    half,
                );
                // q ∈ [0.5, 255.5]: truncation is `as u8` (255.5 → 255 either way).
                let qi = _mm256_min_epi32(_mm256_cvttps_epi32(q), _mm256_set1_epi32(255));
                _mm256_storeu_si256(q8[j].as_mut_ptr() as *mut __m256i, qi);
            }
            let px = out.get_unchecked_mut(3 * x0..3 * x0 + 24);
            for l in 0..8 {
                for j in 0..3 {
                    px[3 * l + j] = q8[j][l] as u8;
                }
            }
        }
        n
    }
}

/// Rotated-grid offsets of the 4 extra anti-aliasing samples (and their exposure fractions).
const AA: [(f64, f64, f64); 4] = [
    (-0.125, -0.375, 0.125),
    (0.375, -0.125, 0.375),
    (0.125, 0.375, 0.625),
    (-0.375, 0.125, 0.875),
];

type Rgb = [f32; 3];

/// Linear colour difference (any channel) between terrain neighbours across a range kink below which
/// the pixel gets no anti-aliasing samples: ≈ 2 8-bit levels on grass, about the sensor noise.
const AA_TERRAIN_CONTRAST: f32 = 0.008;

fn rgb(c: &V3) -> Rgb {
    [c.x as f32, c.y as f32, c.z as f32]
}

/// Side of the screen tiles of primary-ray culling, pixels.
const TILE_PX: usize = 16;

/// Per 16 × 16 screen tile, the primitives whose boxes meet the tile's view pyramid (with half a pixel
/// of margin, so the anti-aliasing samples are inside it): rays of the tile test only those (up to 48;
/// the whole BVH above that), and none at all where no box meets it.
/// The pyramid is the undistorted normalised-plane rectangle of the tile's corners (exact for a pinhole
/// camera, whose map is affine there), or of its border sampled every 4 px and padded by a pixel when the
/// lens has distortion. All true with motion blur (rays from blended poses).
fn tile_mask(world: &World, shot: &CameraShot) -> (usize, Vec<TileObjects>) {
    let (w, h) = (shot.width as usize, shot.height as usize);
    let (tx, ty) = (w.div_ceil(TILE_PX), h.div_ceil(TILE_PX));
    if shot.motion_blur {
        return (tx, vec![TileObjects::All; tx * ty]);
    }
    let distorted = shot.intr.dist.iter().any(|d| *d != 0.0);
    let rot = shot.world_from_cam[0];
    let o = shot.centre[0];
    let pad = if distorted { 1.0 / shot.intr.fx() } else { 0.0 };
    let mask = (0..tx * ty)
        .into_par_iter()
        .map(|k| {
            let (i, j) = (k % tx, k / tx);
            let u0 = (i * TILE_PX) as f64 - 0.5;
            let v0 = (j * TILE_PX) as f64 - 0.5;
            let u1 = ((i + 1) * TILE_PX).min(w) as f64 - 0.5;
            let v1 = ((j + 1) * TILE_PX).min(h) as f64 - 0.5;
            let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
            let mut add = |u: f64, v: f64| {
                let (x, y) = shot.intr.normalize(&Point2::new(u, v));
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(y);
                y1 = y1.max(y);
            };
            if distorted {
                let n = TILE_PX / 4;
                for s in 0..=n {
                    let f = s as f64 / n as f64;
                    let (u, v) = (u0 + (u1 - u0) * f, v0 + (v1 - v0) * f);
                    add(u, v0);
                    add(u, v1);
                    add(u0, v);
                    add(u1, v);
                }
            } else {
                add(u0, v0);
                add(u1, v0);
                add(u0, v1);
                add(u1, v1);
            }
            let (x0, x1, y0, y1) = (x0 - pad, x1 + pad, y0 - pad, y1 + pad);
            // Inward normals of the pyramid's sides (camera frame), turned into the world.
            let planes = [
                rot * V3::new(1.0, 0.0, -x0),
                rot * V3::new(-1.0, 0.0, x1),
                rot * V3::new(0.0, 1.0, -y0),
                rot * V3::new(0.0, -1.0, y1),
            ];
            world.bvh.frustum_prims(&o, &planes, 48)
        })
        .collect();
    (tx, mask)
}

/// Render one camera.
pub fn render(world: &World, shot: &CameraShot) -> Rendered {
    let (w, h) = (shot.width as usize, shot.height as usize);
    let pix_angle = 1.0 / shot.intr.fx();
    // Linear radiance in f32: half the memory traffic of f64 triples, far below 8-bit quantisation.
    let mut lin: Vec<Rgb> = vec![[0.0; 3]; w * h];
    let mut ids = vec![0u32; w * h];
    let mut range = vec![0f32; w * h];
    let blur = shot.motion_blur;
    let ground = world.ground_bounds();
    let mut phase_cpu_s = [0.0; 5];
    let mut clock = super::bench::cpu_seconds();
    let mut lap = |k: usize| {
        let now = super::bench::cpu_seconds();
        phase_cpu_s[k] = now - clock;
        clock = now;
    };
    let (tiles_x, tiles) = tile_mask(world, shot);
    lap(0);
    let objects_at = |x: usize, y: usize| &tiles[(y / TILE_PX) * tiles_x + x / TILE_PX];
    // Centre rays start their ground search at the rasterised terrain's depth (pinhole shots).
    let inv_depth = super::raster::ground_inv_depth(world, shot, ground.raise);
    lap(1);
    let forward = shot.world_from_cam[0] * V3::z();
    // Camera depth bound → distance along a ray (its camera-frame z is dir · forward).
    let bound_along = |iz: f32, ray: &Ray| {
        if iz > 0.0 {
            1.0 / (iz as f64 * ray.dir.dot(&forward))
        } else {
            f64::INFINITY
        }
    };
    // Pass 1: centre samples (with motion blur: every pixel gets all time samples).
    lin.par_chunks_mut(w)
        .zip(ids.par_chunks_mut(w))
        .zip(range.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, ((lr, ir), rr))| {
            let row_rays = RowRays::new(shot, y as f64);
            reset_shadow_hint();
            for x in 0..w {
                let obj = objects_at(x, y);
                let ray = match &row_rays {
                    Some(rr) => rr.ray(x as f64),
                    None => shot.ray(x as f64, y as f64, 0.5),
                };
                // Camera depth bound → distance along this ray (its camera-frame z is dir · forward).
                let lo = inv_depth
                    .as_ref()
                    .map(|b| bound_along(b.centre[y * w + x], &ray));
                let (c, id, t) = radiance(world, ground, &ray, pix_angle, obj, lo);
                let mut acc = c;
                if blur {
                    for (dx, dy, tf) in AA {
                        acc += radiance(
                            world,
                            ground,
                            &shot.ray(x as f64 + dx, y as f64 + dy, tf),
                            pix_angle,
                            obj,
                            None,
                        )
                        .0;
                    }
                    acc /= 5.0;
                }
                lr[x] = rgb(&acc);
                ir[x] = id;
                rr[x] = t as f32;
            }
        });
    lap(2);
    // Pass 2: supersample pixels on object or depth discontinuities.
    let mut aa_pixels = if blur { w * h } else { 0 };
    let mut aa_why = [0usize; 3];
    if !blur {
        // Why the pixel needs the extra samples: None, or the `aa_why` index.
        let edge = |x: usize, y: usize| {
            let i = y * w + x;
            let (id, r) = (ids[i], range[i]);
            let (mut id_step, mut depth_step) = (false, false);
            let nb = [
                (x.wrapping_sub(1), y),
                (x + 1, y),
                (x, y.wrapping_sub(1)),
                (x, y + 1),
            ];
            for (nx, ny) in nb {
                if nx < w && ny < h {
                    let j = ny * w + nx;
                    let rj = range[j];
                    id_step |= ids[j] != id;
                    depth_step |= (rj - r).abs() > 0.03 * r.min(rj) && r.is_finite();
                }
            }
            if id_step {
                return Some(0);
            }
            if !depth_step {
                return None;
            }
            if id != OBJ_TERRAIN {
                return Some(2);
            }
            // Terrain on all sides: smooth ground seen at a grazing angle has range steps of more than
            // 3 % between neighbours (the far band below the horizon) without any edge; what needs the
            // samples is a crest in front of farther ground, a kink in the range. The second difference
            // along each axis tells them apart (at the image border the plain step decides).
            let kink = |a: (usize, usize), b: (usize, usize)| {
                if a.0 < w && a.1 < h && b.0 < w && b.1 < h {
                    let (ra, rb) = (range[a.1 * w + a.0], range[b.1 * w + b.0]);
                    (ra + rb - 2.0 * r).abs() > 0.03 * r.min(ra).min(rb)
                } else {
                    true
                }
            };
            if !(kink(nb[0], nb[1]) || kink(nb[2], nb[3])) {
                return None;
            }
            // Ground behind ground far out (the micro-occlusions of grazing rays) mostly differs by
            // less than the sensor noise: samples only where a neighbour's colour stands out.
            let c = lin[i];
            let contrast = nb.iter().any(|&(nx, ny)| {
                nx < w
                    && ny < h
                    && lin[ny * w + nx]
                        .iter()
                        .zip(&c)
                        .any(|(a, b)| (a - b).abs() > AA_TERRAIN_CONTRAST)
            });
            contrast.then_some(1)
        };
        let extra: Vec<(usize, Rgb, usize)> = (0..h)
            .into_par_iter()
            .flat_map_iter(|y| {
                let mut v = Vec::new();
                reset_shadow_hint();
                // `edge` needs a neighbour with another id or a range step: flag those pixels first in
                // branch-free row loops (the step without `edge`'s finiteness test: a superset), so the
                // full test runs on a few percent of the pixels.
                let row = y * w..(y + 1) * w;
                let (ir, rr) = (&ids[row.clone()], &range[row]);
                let differ = |ia: u32, ra: f32, ib: u32, rb: f32| {
                    (ia != ib) | ((ra - rb).abs() > 0.03 * ra.min(rb))
                };
                let mut flag = vec![false; w];
                for x in 1..w {
                    let d = differ(ir[x - 1], rr[x - 1], ir[x], rr[x]);
                    flag[x - 1] |= d;
                    flag[x] |= d;
                }
                for ny in [y.wrapping_sub(1), y + 1] {
                    if ny < h {
                        let (io, ro) = (&ids[ny * w..(ny + 1) * w], &range[ny * w..(ny + 1) * w]);
                        for x in 0..w {
                            flag[x] |= differ(ir[x], rr[x], io[x], ro[x]);
                        }
                    }
                }
                for x in (0..w).filter(|&x| flag[x]) {
                    if let Some(why) = edge(x, y) {
                        let c0 = lin[y * w + x];
                        let mut acc = V3::new(c0[0] as f64, c0[1] as f64, c0[2] as f64);
                        for (dx, dy, _) in AA {
                            let ray = shot.ray(x as f64 + dx, y as f64 + dy, 0.5);
                            // The pixel square's bound holds for every ray through the square.
                            let lo = inv_depth
                                .as_ref()
                                .map(|b| bound_along(b.square[y * w + x], &ray));
                            acc += radiance(world, ground, &ray, pix_angle, objects_at(x, y), lo).0;
                        }
                        v.push((y * w + x, rgb(&(acc / 5.0)), why));
                    }
                }
                v
            })
            .collect();
        aa_pixels = extra.len();
        for (i, c, why) in extra {
            lin[i] = c;
            aa_why[why] += 1;
        }
    }
    lap(3);
    // Sensor: vignetting, gain and white balance, sRGB encoding, noise, quantisation (f32: the 8-bit
    // output is far coarser than its rounding).
    let (cx, cy) = (shot.intr.cx(), shot.intr.cy());
    let r_norm = 1.0 / ((w * w + h * h) as f64 / 4.0);
    let gt = gauss_table();
    let lut = srgb_lut();
    let wb = shot.white_balance.map(|b| b as f32);
    let sigma0 = shot.noise_sigma as f32;
    let mut bgr = vec![0u8; w * h * 3];
    let sensor = Sensor {
        lut,
        gt,
        wb,
        sigma0,
        g95: 0.95 * shot.gain,
        cx,
        r_norm,
    };
    bgr.par_chunks_mut(w * 3).enumerate().for_each(|(y, row)| {
        let row_key = splitmix64(shot.noise_seed ^ 0x5EED_0000_0000) ^ ((y as u64) << 32);
        let dy2 = (y as f64 - cy).powi(2);
        sensor.row(&lin[y * w..(y + 1) * w], row, row_key, dy2);
    });
    lap(4);
    Rendered {
        width: shot.width,
        height: shot.height,
        bgr,
        ids,
        range_m: range,
        aa_pixels,
        aa_why,
        phase_cpu_s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The coarse texture tiles' row fill (8 lanes where the CPU has AVX2) gives `ground_classes`'
    /// values bit for bit, and the sensor's AVX2 row the scalar pixel's bytes.
    #[test]
    fn lane_copies_match_the_scalar_code() {
        let mut s: u64 = 0x0C0A_25E5;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let height = |x: f64, y: f64| 3.0 * (0.01 * x).sin() + (0.03 * y).cos();
        for _ in 0..200 {
            let (x0, y) = (-2000.0 + 4000.0 * rnd(), -2000.0 + 4000.0 * rnd());
            let xs: Vec<f64> = (0..29).map(|i| x0 + i as f64 * 0.5).collect();
            let mut out = vec![[0f32; 2]; xs.len()];
            ground_classes_row(&xs, y, height, &mut out);
            for (x, o) in xs.iter().zip(&out) {
                let c = ground_classes(&V3::new(*x, y, height(*x, y)));
                assert_eq!(*o, [c[0] as f32, c[1] as f32], "at ({x}, {y})");
            }
        }
        let sensor = Sensor {
            lut: srgb_lut(),
            gt: gauss_table(),
            wb: [1.03, 1.0, 0.97],
            sigma0: 1.5,
            g95: 0.95 * 0.96,
            cx: 611.3,
            r_norm: 1.0 / (1224.0f64 * 1224.0 + 1024.0 * 1024.0) * 4.0,
        };
        for y in [0usize, 17, 1023] {
            let lin: Vec<Rgb> = (0..83)
                .map(|_| {
                    // Beyond [0, 1] too: the clamps.
                    let mut c = || (1.3 * rnd() - 0.1) as f32;
                    [c(), c(), c()]
                })
                .collect();
            let (key, dy2) = (splitmix64(y as u64), (y as f64 - 511.7).powi(2));
            let mut fast = vec![0u8; lin.len() * 3];
            sensor.row(&lin, &mut fast, key, dy2);
            let mut slow = vec![0u8; lin.len() * 3];
            for (x, (c, px)) in lin.iter().zip(slow.chunks_exact_mut(3)).enumerate() {
                sensor.pixel(c, x, key, dy2, px);
            }
            assert_eq!(fast, slow, "row {y}");
        }
    }

    /// `vnoise` with shared corner products is `hash3` at the lattice points (the same texture as before).
    #[test]
    fn vnoise_corners_are_hash3() {
        for (x, y, z) in [
            (0i64, 0i64, 0i64),
            (-3, 7, 2),
            (123_456, -98_765, -1),
            (-1, -1, -1),
        ] {
            let v = vnoise(&V3::new(x as f64, y as f64, z as f64));
            assert_eq!(v, hash3(x, y, z), "at ({x}, {y}, {z})");
        }
    }
}
