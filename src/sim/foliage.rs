//! Trees of the simulator: crown and wood geometry built from each tree's seed, and the foliage / bark
//! appearance the renderers shade them with.
//!
//! Owns: the clumped crowns (many small spheroids per tree inside a species envelope, a dark core, a trunk
//! and main branches), each tree's look (leaf colour, crown envelope for self-shadowing), leaf-cluster
//! normals and textures, bark texture. Every crown's highest point is exactly the configured tree height
//! (the ground truth's `trees[].top`).
//! Must not touch: ray traversal, the BVH, lighting and the sensor model (render.rs / geom.rs), the ground.
//!
//! Why clumps: the real tree CNN (trained on photos) found almost none of the earlier smooth spheroid and
//! cone crowns with painted-on noise. Real crowns have irregular silhouettes with background showing
//! through, a darker interior and lower side, and leaf-cluster-scale light/dark texture.

use super::geom::{Material, Shape};
use super::scene::{ObjectKind, World};
use crate::hash::splitmix64;
use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

type P3 = Point3<f64>;
type V3 = Vector3<f64>;

/// Tree species the scene files name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Species {
    Conifer,
    Broadleaf,
    Poplar,
}

impl Species {
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "conifer" => Self::Conifer,
            "broadleaf" => Self::Broadleaf,
            "poplar" => Self::Poplar,
            _ => return None,
        })
    }
}

/// The crown's overall volume, for self-shadowing (interior and lower side darker).
#[derive(Debug, Clone, Copy)]
pub enum Envelope {
    /// Broadleaf and poplar: an upright ellipsoid.
    Ellipsoid { c: P3, r_h: f64, r_v: f64 },
    /// Conifer: an upright cone from `bottom_z` (radius `r_base`) to the apex.
    Cone {
        apex: P3,
        bottom_z: f64,
        r_base: f64,
    },
}

/// How one tree looks.
#[derive(Debug, Clone, Copy)]
pub struct TreeLook {
    pub species: Species,
    /// Linear albedo of sunlit leaves (before leaf texture and self-shadowing).
    pub leaf: V3,
    pub bark: V3,
    pub envelope: Envelope,
    /// Texture salt (different leaf patterns per tree).
    pub salt: u64,
}

/// A tree's solids.
#[derive(Debug, Clone)]
pub struct TreeParts {
    /// Foliage solids (clumps and core).
    pub crown: Vec<Shape>,
    /// Trunk and main branches.
    pub wood: Vec<Shape>,
    pub look: TreeLook,
}

/// Highest point of a shape (exact: spheroid by its axis, open tube by its end rims, cone at its apex).
pub fn shape_top_z(s: &Shape) -> f64 {
    match *s {
        Shape::Spheroid {
            c,
            axis,
            r_eq,
            r_pol,
        } => {
            let az = axis.z.clamp(-1.0, 1.0);
            c.z + ((r_pol * az).powi(2) + r_eq * r_eq * (1.0 - az * az)).sqrt()
        }
        Shape::Cylinder { a, b, r } => {
            let wz = ((b - a).normalize().z).clamp(-1.0, 1.0);
            a.z.max(b.z) + r * (1.0 - wz * wz).sqrt()
        }
        Shape::Cone { apex, .. } => apex.z,
    }
}

fn lerp3(a: V3, b: V3, t: f64) -> V3 {
    a + (b - a) * t
}

/// A spheroid whose top is at most `top_z`: lowered where it would poke out.
fn clump(c: P3, axis: V3, r_eq: f64, r_pol: f64, top_z: f64) -> Shape {
    let mut s = Shape::Spheroid {
        c,
        axis,
        r_eq,
        r_pol,
    };
    let over = shape_top_z(&s) - top_z;
    if over > 0.0 {
        s = Shape::Spheroid {
            c: c - V3::z() * over,
            axis,
            r_eq,
            r_pol,
        };
    }
    s
}

/// Builds a tree standing on `base`, `h` metres high (its highest point is exactly `base.z + h`).
pub fn build_tree(species: Species, base: &P3, h: f64, seed: u64) -> TreeParts {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7EE5_F0E1_1A6E_0000);
    let top_z = base.z + h;
    let up = V3::z();
    let trunk_r = 0.012 * h + 0.06;
    let mut crown = Vec::new();
    let mut wood = Vec::new();
    // Leaf colours, linear albedo: dark green, mid green, yellow-green, olive; conifers bluish and dark.
    let dark = V3::new(0.035, 0.075, 0.028);
    let mid = V3::new(0.065, 0.135, 0.040);
    let yellow = V3::new(0.125, 0.190, 0.045);
    let olive = V3::new(0.105, 0.120, 0.045);
    let blue_dark = V3::new(0.030, 0.058, 0.028);
    let t: f64 = rng.gen();
    let leaf = match species {
        Species::Conifer => lerp3(blue_dark, dark, t) * rng.gen_range(0.85..1.2),
        Species::Poplar => lerp3(mid, yellow, t * 0.8) * rng.gen_range(0.85..1.1),
        Species::Broadleaf => {
            let u: f64 = rng.gen();
            let a = if u < 0.7 {
                lerp3(dark, mid, t)
            } else {
                lerp3(mid, yellow, t)
            };
            lerp3(a, olive, rng.gen_range(0.0..0.5)) * rng.gen_range(0.85..1.15)
        }
    };
    let bark = V3::new(0.20, 0.17, 0.135) * rng.gen_range(0.75..1.15);
    let salt = rng.gen::<u64>();
    // Uniform direction on the sphere.
    let dir = |rng: &mut ChaCha8Rng| {
        let z: f64 = rng.gen_range(-1.0..1.0);
        let a: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
        let s = (1.0 - z * z).sqrt();
        V3::new(s * a.cos(), s * a.sin(), z)
    };
    let envelope = match species {
        Species::Conifer => {
            let bottom_z = base.z + h * rng.gen_range(0.1..0.17);
            let r_base = h * rng.gen_range(0.19..0.24);
            let apex = base + up * h;
            let r_at = |z: f64| r_base * (top_z - z) / (top_z - bottom_z);
            // Dark core (its apex is the tree's top) with whorls of drooping branch sprays around it:
            // elongated spheroids pointing outwards and down, a few per whorl at irregular angles.
            // The leader shoot carries the top (a spheroid: its top is met exactly by a ray, a cone's apex
            // is a single point); the core cone's apex sits inside it.
            let lead_r = (0.012 * h).max(0.04);
            let lead_len = (0.04 * h).max(0.2);
            crown.push(Shape::Spheroid {
                c: P3::new(apex.x, apex.y, top_z - lead_len),
                axis: up,
                r_eq: lead_r,
                r_pol: lead_len,
            });
            crown.push(Shape::Cone {
                apex: apex - up * lead_len,
                height: top_z - lead_len - bottom_z,
                r_base: 0.42 * r_base * (top_z - lead_len - bottom_z) / (top_z - bottom_z),
            });
            let whorls = (((top_z - bottom_z) / 0.55).round() as usize).clamp(8, 26);
            for k in 0..whorls {
                let f = (k as f64 + rng.gen_range(0.0..0.8)) / whorls as f64;
                let z = bottom_z + (top_z - bottom_z) * f * 0.95;
                let r = r_at(z) * rng.gen_range(0.8..1.1);
                let m = rng.gen_range(3..8);
                for _ in 0..m {
                    let a: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
                    let out = V3::new(a.cos(), a.sin(), 0.0);
                    let axis = (out - up * rng.gen_range(0.15..0.5)).normalize();
                    let r_pol = r * rng.gen_range(0.4..0.62) + 0.1;
                    let r_eq = r_pol * rng.gen_range(0.28..0.45);
                    let c = P3::new(base.x, base.y, z) + out * (r * rng.gen_range(0.4..0.6));
                    crown.push(clump(c, axis, r_eq, r_pol, top_z));
                }
            }
            wood.push(Shape::Cylinder {
                a: base - up * 0.5,
                b: base + up * (h * 0.8),
                r: trunk_r * 0.8,
            });
            Envelope::Cone {
                apex,
                bottom_z,
                r_base,
            }
        }
        Species::Broadleaf | Species::Poplar => {
            let poplar = species == Species::Poplar;
            let (r_h, r_v) = if poplar {
                (h * rng.gen_range(0.12..0.15), h * rng.gen_range(0.38..0.41))
            } else {
                (h * rng.gen_range(0.34..0.44), h * rng.gen_range(0.31..0.35))
            };
            let c = P3::new(base.x, base.y, top_z - r_v);
            // A dark core so the crown's middle is mostly closed, as a real one is.
            crown.push(Shape::Spheroid {
                c,
                axis: up,
                r_eq: if poplar { 0.55 } else { 0.62 } * r_h,
                r_pol: if poplar { 0.75 } else { 0.62 } * r_v,
            });
            let n = if poplar {
                rng.gen_range(34..44)
            } else {
                rng.gen_range(55..75)
            };
            let mut centres = Vec::with_capacity(n);
            while centres.len() < n {
                let d = dir(&mut rng);
                // Broadleaf crowns are flatter and thinner underneath: fewer clumps on the lower side
                // (a poplar's column is leafy down to its base).
                if !poplar && d.z < -0.55 && rng.gen::<f64>() < 0.6 {
                    continue;
                }
                let s = if poplar {
                    rng.gen_range(0.6..1.05)
                } else {
                    rng.gen_range(0.55..1.0)
                };
                let p = c + V3::new(d.x * r_h * s, d.y * r_h * s, d.z * r_v * s);
                // Clump sizes skewed to small ones (a few big masses, many small tufts).
                let u: f64 = rng.gen();
                let (r_eq, r_pol) = if poplar {
                    let r = r_h * (0.2 + 0.22 * u * u);
                    (r, r * rng.gen_range(1.3..1.9))
                } else {
                    let r = r_h * (0.13 + 0.2 * u * u);
                    (r, r * rng.gen_range(0.7..0.95))
                };
                crown.push(clump(p, up, r_eq, r_pol, top_z));
                centres.push(p);
            }
            // Small tufts on the outer shell break the clumps' smooth arcs into a ragged silhouette.
            let tufts = if poplar { 24 } else { 40 };
            for _ in 0..tufts {
                let d = dir(&mut rng);
                if d.z < -0.5 {
                    continue;
                }
                let s = rng.gen_range(0.82..1.0);
                let p = c + V3::new(d.x * r_h * s, d.y * r_h * s, d.z * r_v * s);
                let r = r_h * rng.gen_range(0.07..0.13);
                crown.push(clump(p, up, r, r * rng.gen_range(0.8..1.4), top_z));
            }
            // The leader clump: its top is the tree's top.
            let (r_eq, r_pol) = if poplar {
                (0.42 * r_h, 0.8 * r_h)
            } else {
                (0.3 * r_h, 0.26 * r_h)
            };
            let off = dir(&mut rng).xy() * (0.12 * r_h);
            crown.push(Shape::Spheroid {
                c: P3::new(c.x + off.x, c.y + off.y, top_z - r_pol),
                axis: up,
                r_eq,
                r_pol,
            });
            // Trunk into the crown's centre, main branches out towards outer clumps (seen through gaps).
            let fork = base + up * (c.z - base.z - r_v * rng.gen_range(0.55..0.8));
            wood.push(Shape::Cylinder {
                a: base - up * 0.5,
                b: c,
                r: trunk_r,
            });
            let branches = if poplar { 3 } else { rng.gen_range(4..7) };
            for k in 0..branches {
                let target = centres[(k * centres.len()) / branches];
                let end = fork + (target - fork) * rng.gen_range(0.6..0.85);
                if end.z + trunk_r < top_z {
                    wood.push(Shape::Cylinder {
                        a: fork,
                        b: end,
                        r: trunk_r * rng.gen_range(0.35..0.5),
                    });
                }
            }
            Envelope::Ellipsoid { c, r_h, r_v }
        }
    };
    TreeParts {
        crown,
        wood,
        look: TreeLook {
            species,
            leaf,
            bark,
            envelope,
            salt,
        },
    }
}

/// What the shader needs of a tree surface.
#[derive(Debug, Clone, Copy)]
pub struct TreeSurf {
    pub normal: V3,
    pub albedo: V3,
    pub spec: f64,
    pub shininess: f64,
}

fn unit(h: u64, shift: u32) -> f64 {
    ((h >> shift) & 0x1F_FFFF) as f64 / 0x20_0000 as f64
}

/// Cellular (Worley) noise: one jittered feature point per unit cell. Returns the distances to the
/// nearest and second-nearest feature points, the offset from the nearest one to `p`, and its cell's
/// hash. Leaf clusters are the cells: each is shaded as a small dome, with dark crevices where two meet.
struct Cell {
    f1: f64,
    f2: f64,
    off: V3,
    id: u64,
}

fn cellular(p: &V3, salt: u64) -> Cell {
    let (fx, fy, fz) = (p.x.floor(), p.y.floor(), p.z.floor());
    let (ix, iy, iz) = (fx as i64, fy as i64, fz as i64);
    let (mut d1, mut d2) = (f64::INFINITY, f64::INFINITY);
    let mut off = V3::zeros();
    let mut id = 0;
    for dz in -1..=1i64 {
        for dy in -1..=1i64 {
            for dx in -1..=1i64 {
                let h = splitmix64(
                    salt ^ ((ix + dx) as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                        ^ ((iy + dy) as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
                        ^ ((iz + dz) as u64).wrapping_mul(0x1656_67B1_9E37_79F9),
                );
                let q = V3::new(
                    fx + dx as f64 + unit(h, 0),
                    fy + dy as f64 + unit(h, 21),
                    fz + dz as f64 + unit(h, 42),
                );
                let o = p - q;
                let d = o.norm_squared();
                if d < d1 {
                    d2 = d1;
                    d1 = d;
                    off = o;
                    id = h;
                } else if d < d2 {
                    d2 = d;
                }
            }
        }
    }
    Cell {
        f1: d1.sqrt(),
        f2: d2.sqrt(),
        off,
        id,
    }
}

/// How much of a texture of wavelength `wl_m` survives a pixel footprint `fp` (1 = all, 0 = averaged
/// out): the same fade the renderer's other textures use, so nothing aliases.
fn fade(wl_m: f64, fp: f64) -> f64 {
    ((wl_m / fp - 1.0) / 2.0).clamp(0.0, 1.0)
}

fn smoothstep(a: f64, b: f64, x: f64) -> f64 {
    let t = ((x - a) / (b - a)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Mean of `0.35 + 0.65 · crevice` over space (measured by `leaf_texture_keeps_its_mean_brightness`).
const CREVICE_MEAN: f64 = 0.85;

/// Leaf clusters at one scale: (normal bump, brightness factor with mean ≈ 1, hue factor for red).
fn leaf_octave(p: &P3, scale_m: f64, salt: u64, fp: f64) -> (V3, f64, f64) {
    let f = fade(scale_m, fp);
    if f <= 0.0 {
        return (V3::zeros(), 1.0, 1.0);
    }
    let c = cellular(&(p.coords / scale_m), salt);
    // Dome around the cluster's centre: the sun-facing side of every cluster lights up.
    let bump = c.off / c.f1.max(1e-6);
    let crevice = smoothstep(0.0, 0.14, c.f2 - c.f1);
    let bright = (0.6 + 0.8 * unit(c.id, 7)) * (0.35 + 0.65 * crevice) / CREVICE_MEAN;
    let hue = 0.8 + 0.4 * unit(c.id, 29);
    (bump * f, 1.0 + (bright - 1.0) * f, 1.0 + (hue - 1.0) * f)
}

/// Shading of leaves and bark at a hit on a tree (`None` for every other material).
pub fn shade(world: &World, obj: u32, mat: Material, p: &P3, n: &V3, fp: f64) -> Option<TreeSurf> {
    if !matches!(mat, Material::Foliage | Material::Bark) {
        return None;
    }
    let look = match world.objects.get(obj as usize) {
        Some(ObjectKind::Tree(i)) => world.trees.get(*i).map(|t| t.look),
        _ => None,
    }
    .unwrap_or_else(default_look);
    Some(if mat == Material::Bark {
        bark(&look, p, n, fp)
    } else {
        leaves(&look, p, n, fp)
    })
}

/// The look of foliage that belongs to no tree (this module builds none such; a hand-made scene could).
fn default_look() -> TreeLook {
    TreeLook {
        species: Species::Broadleaf,
        leaf: V3::new(0.065, 0.135, 0.040),
        bark: V3::new(0.20, 0.17, 0.135),
        envelope: Envelope::Ellipsoid {
            c: P3::new(0.0, 0.0, -1e9),
            r_h: 1.0,
            r_v: 1.0,
        },
        salt: 0,
    }
}

/// Mean colour of leaves / bark, for foliage that belongs to no tree.
pub fn untinted(mat: Material) -> V3 {
    let l = default_look();
    if mat == Material::Bark {
        l.bark
    } else {
        l.leaf
    }
}

/// Self-shadowing of the crown: darker towards its interior and its lower side (light enters from the
/// top and the outside; the shadow rays between clumps add the direct part).
fn crown_occlusion(env: &Envelope, p: &P3) -> f64 {
    let (rho, zf) = match *env {
        Envelope::Ellipsoid { c, r_h, r_v } => {
            let d = p - c;
            let rho = (d.x * d.x / (r_h * r_h) + d.y * d.y / (r_h * r_h) + d.z * d.z / (r_v * r_v))
                .sqrt();
            (rho, (d.z / r_v * 0.5 + 0.5).clamp(0.0, 1.0))
        }
        Envelope::Cone {
            apex,
            bottom_z,
            r_base,
        } => {
            let zf = ((p.z - bottom_z) / (apex.z - bottom_z)).clamp(0.0, 1.0);
            let r = (r_base * (1.0 - zf)).max(0.15);
            let rho = (p.x - apex.x).hypot(p.y - apex.y) / r;
            (rho, zf)
        }
    };
    let interior = (0.3 + 0.7 * rho.clamp(0.0, 1.0).powf(1.5)).min(1.0);
    interior * (0.6 + 0.4 * zf)
}

fn leaves(look: &TreeLook, p: &P3, n: &V3, fp: f64) -> TreeSurf {
    // Two scales of leaf clusters: twig masses (0.5 m) and leaf bunches (0.14 m; needles for conifers).
    let (fine_m, coarse_m) = match look.species {
        Species::Conifer => (0.10, 0.4),
        _ => (0.14, 0.5),
    };
    let (b1, k1, h1) = leaf_octave(p, coarse_m, look.salt, fp);
    let (b2, k2, h2) = leaf_octave(p, fine_m, look.salt ^ 0x5A5A, fp);
    let normal = (n + b1 * 0.35 + b2 * 0.75).normalize();
    let hue = h1 * h2;
    let a = V3::new(look.leaf.x * hue, look.leaf.y, look.leaf.z * (2.0 - hue));
    TreeSurf {
        normal,
        albedo: a * (k1 * k2 * crown_occlusion(&look.envelope, p)),
        spec: 0.05,
        shininess: 12.0,
    }
}

fn bark(look: &TreeLook, p: &P3, n: &V3, fp: f64) -> TreeSurf {
    // Furrows: cells stretched along the (mostly vertical) wood, dark where two plates meet.
    let q = P3::new(p.x / 0.05, p.y / 0.05, p.z / 0.3);
    let f = fade(0.05, fp);
    let k = if f > 0.0 {
        let c = cellular(&q.coords, look.salt ^ 0xB4);
        let plate = (0.8 + 0.4 * unit(c.id, 3)) * (0.45 + 0.55 * smoothstep(0.0, 0.3, c.f2 - c.f1));
        1.0 + (plate / 0.82 - 1.0) * f
    } else {
        1.0
    };
    TreeSurf {
        normal: *n,
        albedo: look.bark * k,
        spec: 0.0,
        shininess: 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leaf_texture_keeps_its_mean_brightness() {
        // The texture only redistributes light: averaged over many points it stays near 1, so far trees
        // (texture faded out) and near ones have the same overall colour.
        let (mut s, mut n) = (0.0, 0);
        for i in 0..40000 {
            let p = P3::new(i as f64 * 0.00371, (i * 7 % 1013) as f64 * 0.0053, 3.0);
            let (_, k, _) = leaf_octave(&p, 0.14, 9, 1e-3);
            s += k;
            n += 1;
        }
        let mean = s / n as f64;
        assert!((mean - 1.0).abs() < 0.03, "mean leaf brightness {mean}");
    }

    #[test]
    fn shape_tops_are_exact() {
        let s = Shape::Spheroid {
            c: P3::new(0.0, 0.0, 1.0),
            axis: V3::z(),
            r_eq: 2.0,
            r_pol: 0.5,
        };
        assert!((shape_top_z(&s) - 1.5).abs() < 1e-12);
        let c = Shape::Cylinder {
            a: P3::new(0.0, 0.0, 0.0),
            b: P3::new(0.0, 0.0, 3.0),
            r: 0.2,
        };
        assert!((shape_top_z(&c) - 3.0).abs() < 1e-12);
        let tilted = Shape::Cylinder {
            a: P3::new(0.0, 0.0, 0.0),
            b: P3::new(1.0, 0.0, 0.0),
            r: 0.2,
        };
        assert!((shape_top_z(&tilted) - 0.2).abs() < 1e-12);
    }
}
