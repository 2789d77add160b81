//! Ground truth: WGS-84 positions of every insulator, tree and conductor lowest point, true vegetation
//! clearance per span, and per frame the true pose and each insulator's box, visibility and range in the
//! left image. Serialised as `ground_truth.json` (schema in docs/sim.md; top-level keys are stable).

use super::flight::Pose;
use super::geo::Geodetic;
use super::geom::{Bvh, Prim, Ray, Shape};
use super::render::{CameraShot, Rendered};
use super::scene::World;
use super::tlog::gimbal_relative;
use crate::stereo::StereoRig;
use nalgebra::{Matrix3, Point3, Vector3};
use serde::Serialize;

type P3 = Point3<f64>;

#[derive(Debug, Clone, Serialize)]
pub struct Reference {
    #[serde(flatten)]
    pub origin: Geodetic,
    pub frame: &'static str,
}

#[derive(Debug, Clone, Serialize)]
pub struct RigTruth {
    pub file: String,
    pub source_file: String,
    pub scale: f64,
    pub image_width: u32,
    pub image_height: u32,
    pub focal_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub baseline_m: f64,
    pub distortion: Vec<f64>,
    pub gimbal_down_m: f64,
    pub mount: &'static str,
}

#[derive(Debug, Clone, Serialize)]
pub struct InsulatorTruth {
    pub id: usize,
    pub tower: usize,
    pub position: usize,
    #[serde(rename = "type")]
    pub kind: super::scene::InsulatorType,
    pub cap_count: u32,
    pub length_m: f64,
    pub disc_diameter_m: f64,
    pub top: Geodetic,
    pub centre: Geodetic,
    pub bottom: Geodetic,
    pub top_enu: [f64; 3],
    pub centre_enu: [f64; 3],
    pub bottom_enu: [f64; 3],
}

#[derive(Debug, Clone, Serialize)]
pub struct TreeTruth {
    pub id: usize,
    pub kind: String,
    pub span: usize,
    pub top: Geodetic,
    pub top_enu: [f64; 3],
    pub ground_alt_m: f64,
    pub height_m: f64,
    /// The least 3-D distance from any of the tree's crown solids to any conductor of the line, of any span
    /// (conductor radius subtracted), m: what a clearance measurement of this tree should find. None for a
    /// scene without conductors.
    pub min_distance_to_conductor_m: Option<f64>,
    /// The conductor point where that distance is reached (WGS-84 and ENU).
    pub closest_conductor: Option<Geodetic>,
    pub closest_conductor_enu: Option<[f64; 3]>,
}

#[derive(Debug, Clone, Serialize)]
pub struct LowestPoint {
    pub phase: usize,
    pub point: Geodetic,
    pub point_enu: [f64; 3],
    pub height_above_ground_m: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Clearance {
    /// Smallest 3-D distance between any tree of the span and any conductor surface of the span.
    pub min_distance_m: f64,
    pub tree: Option<usize>,
    pub phase: Option<usize>,
    pub conductor_point: Option<Geodetic>,
    pub required_m: f64,
    pub violated: bool,
    /// Trees whose distance is below the requirement.
    pub violating_trees: Vec<usize>,
}

#[derive(Debug, Clone, Serialize)]
pub struct SpanTruth {
    pub id: usize,
    pub from_tower: usize,
    pub to_tower: usize,
    pub length_m: f64,
    /// Lowest conductor point of the span (over all phases).
    pub lowest_point: LowestPoint,
    pub conductors: Vec<LowestPoint>,
    pub clearance: Clearance,
}

#[derive(Debug, Clone, Serialize)]
pub struct TowerTruth {
    pub id: usize,
    pub base: Geodetic,
    pub base_enu: [f64; 3],
    pub height_m: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct UavTruth {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_m: f64,
    pub position_enu: [f64; 3],
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub yaw_rad: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct GimbalTruth {
    pub roll_rad: f64,
    pub pitch_rad: f64,
    /// Earth-frame yaw (clockwise from north).
    pub yaw_rad: f64,
    /// Yaw relative to the vehicle heading (what GIMBAL_DEVICE_ATTITUDE_STATUS reports).
    pub yaw_rel_rad: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CameraTruth {
    pub position: Geodetic,
    pub position_enu: [f64; 3],
    /// `enu_from_camera`, row-major; camera axes OpenCV (x right, y down, z forward).
    pub enu_from_camera: [[f64; 3]; 3],
}

#[derive(Debug, Clone, Serialize)]
pub struct InsulatorInFrame {
    pub id: usize,
    /// [x_min, y_min, x_max, y_max] in left-image pixels (pixel i spans [i − 0.5, i + 0.5]), clipped to the image.
    pub bbox_px: [f64; 4],
    /// Visible pixels / pixels the string would cover with nothing in front (both inside the image).
    pub visible_fraction: f64,
    pub occluded_fraction: f64,
    /// Share of the unclipped box inside the image.
    pub in_image_fraction: f64,
    pub visible_px: u64,
    /// Distance from the left camera centre to the string centre.
    pub range_m: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct FrameTruth {
    pub index: usize,
    pub t_us: u64,
    pub flight_time_s: f64,
    pub left: String,
    pub right: String,
    pub uav: UavTruth,
    pub gimbal: GimbalTruth,
    pub left_camera: CameraTruth,
    pub insulators: Vec<InsulatorInFrame>,
}

#[derive(Debug, Clone, Serialize)]
pub struct GroundTruth {
    pub schema_version: u32,
    pub scene: String,
    pub seed: u64,
    pub reference: Reference,
    pub rig: RigTruth,
    pub clocks: super::tlog::Clocks,
    pub noise: serde_json::Value,
    pub towers: Vec<TowerTruth>,
    pub insulators: Vec<InsulatorTruth>,
    pub trees: Vec<TreeTruth>,
    pub spans: Vec<SpanTruth>,
    pub frames: Vec<FrameTruth>,
}

fn arr(p: &P3) -> [f64; 3] {
    [p.x, p.y, p.z]
}

pub fn static_truth(
    world: &World,
) -> (
    Vec<TowerTruth>,
    Vec<InsulatorTruth>,
    Vec<TreeTruth>,
    Vec<SpanTruth>,
) {
    let g = |p: &P3| world.frame.geodetic_from_enu(&p.coords);
    let towers = world
        .towers
        .iter()
        .enumerate()
        .map(|(id, b)| TowerTruth {
            id,
            base: g(b),
            base_enu: arr(b),
            height_m: world.cfg.line.tower_height_m,
        })
        .collect();
    let insulators = world
        .insulators
        .iter()
        .map(|i| {
            let top = P3::from(i.top_enu);
            let bottom = P3::from(i.bottom_enu);
            let centre = nalgebra::center(&top, &bottom);
            InsulatorTruth {
                id: i.id,
                tower: i.tower,
                position: i.position,
                kind: i.kind,
                cap_count: i.cap_count,
                length_m: i.length_m,
                disc_diameter_m: i.disc_diameter_m,
                top: g(&top),
                centre: g(&centre),
                bottom: g(&bottom),
                top_enu: arr(&top),
                centre_enu: arr(&centre),
                bottom_enu: arr(&bottom),
            }
        })
        .collect();
    let all_conductors: Vec<_> = world.conductors.iter().collect();
    let trees: Vec<TreeTruth> = world
        .trees
        .iter()
        .map(|t| {
            let top = world.tree_top(t.id);
            let closest = tree_conductor_distance(t, &all_conductors);
            TreeTruth {
                id: t.id,
                kind: t.kind.clone(),
                span: t.span,
                top: g(&top),
                top_enu: arr(&top),
                ground_alt_m: g(&t.base).alt_m,
                height_m: t.height_m,
                min_distance_to_conductor_m: closest.0.is_finite().then_some(closest.0),
                closest_conductor: closest.1.map(|(_, p)| g(&p)),
                closest_conductor_enu: closest.1.map(|(_, p)| arr(&p)),
            }
        })
        .collect();
    let req = world.cfg.line.required_clearance_m;
    let spans = (0..world.cfg.line.spans_m.len())
        .map(|s| {
            let conds: Vec<_> = world.conductors.iter().filter(|c| c.span == s).collect();
            let lows: Vec<LowestPoint> = conds
                .iter()
                .map(|c| {
                    let low = lowest_on_curve(&c.points);
                    LowestPoint {
                        phase: c.phase,
                        point: g(&low),
                        point_enu: arr(&low),
                        height_above_ground_m: low.z - world.terrain.height(low.x, low.y),
                    }
                })
                .collect();
            let lowest = lows
                .iter()
                .min_by(|a, b| a.point_enu[2].total_cmp(&b.point_enu[2]))
                .cloned()
                .unwrap_or(LowestPoint {
                    phase: 0,
                    point: world.frame.origin,
                    point_enu: [0.0; 3],
                    height_above_ground_m: 0.0,
                });
            let mut best: (f64, Option<usize>, Option<usize>, Option<P3>) =
                (f64::INFINITY, None, None, None);
            let mut violating = Vec::new();
            for t in world.trees.iter().filter(|t| t.span == s) {
                let (tree_best, at) = tree_conductor_distance(t, &conds);
                if let Some((phase, p)) = at.filter(|_| tree_best < best.0) {
                    best = (tree_best, Some(t.id), Some(phase), Some(p));
                }
                if tree_best < req {
                    violating.push(t.id);
                }
            }
            SpanTruth {
                id: s,
                from_tower: s,
                to_tower: s + 1,
                length_m: (world.towers[s + 1] - world.towers[s]).xy().norm(),
                lowest_point: lowest,
                conductors: lows,
                clearance: Clearance {
                    min_distance_m: best.0,
                    tree: best.1,
                    phase: best.2,
                    conductor_point: best.3.map(|p| g(&p)),
                    required_m: req,
                    violated: best.0 < req,
                    violating_trees: violating,
                },
            }
        })
        .collect();
    (towers, insulators, trees, spans)
}

/// The least distance from any of a tree's crown solids to any of `conds` (conductor radius subtracted),
/// and the conductor's phase and point where it is reached (infinite, None without conductors).
fn tree_conductor_distance(
    t: &super::scene::TreeInfo,
    conds: &[&super::scene::ConductorInfo],
) -> (f64, Option<(usize, P3)>) {
    let mut tree_best = (f64::INFINITY, None);
    // A crown is ~100 clumps: bounding spheres skip the exact distances that cannot be the
    // minimum (the same minimum, found without most of the ellipse iterations).
    let spheres: Vec<(P3, f64)> = t.crown.iter().map(bounding_sphere).collect();
    let (tc, tr) = spheres.iter().fold((t.base, 0.0f64), |(c0, r0), (c, r)| {
        (c0, r0.max((c - c0).norm() + r))
    });
    for c in conds {
        for p in densify(&c.points, 0.1) {
            if (p - tc).norm() - tr - c.radius_m >= tree_best.0 {
                continue; // no solid of this tree is nearer than its best so far
            }
            let mut m = f64::INFINITY;
            for (sh, (sc, sr)) in t.crown.iter().zip(&spheres) {
                if (p - sc).norm() - sr < m {
                    m = m.min(sh.distance(&p));
                }
            }
            let d = m - c.radius_m;
            if d < tree_best.0 {
                tree_best = (d, Some((c.phase, p)));
            }
        }
    }
    tree_best
}

/// A sphere containing the shape (for distance lower bounds).
fn bounding_sphere(s: &Shape) -> (P3, f64) {
    match *s {
        Shape::Spheroid { c, r_eq, r_pol, .. } => (c, r_eq.max(r_pol)),
        Shape::Cylinder { a, b, r } => (nalgebra::center(&a, &b), (b - a).norm() / 2.0 + r),
        _ => {
            let bb = s.aabb();
            (bb.centre(), (bb.max - bb.min).norm() / 2.0)
        }
    }
}

/// The lowest point of a sagging conductor given as its polyline samples (`catenary_points`, 4 m
/// apart): the vertex of the parabola through the lowest sample and its two neighbours. The lowest
/// sample itself is up to half a segment (2 m) along the span from the curve's true bottom — the same
/// offset for every phase of a span — while the parabola through three samples of a catenary this flat
/// has its vertex within millimetres of it. A bottom at an end (one clamp higher than the whole curve's
/// bottom would be) is that end.
pub fn lowest_on_curve(pts: &[P3]) -> P3 {
    let Some((i, _)) = pts
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.z.total_cmp(&b.1.z))
    else {
        return P3::origin();
    };
    if i == 0 || i + 1 >= pts.len() {
        return pts[i];
    }
    let (a, b, c) = (pts[i - 1], pts[i], pts[i + 1]);
    // Horizontal distance along the (straight) span from a; z as a parabola in it.
    let h = |p: &P3| (p.x - a.x).hypot(p.y - a.y);
    let (xb, xc) = (h(&b), h(&c));
    let denom = xb * xc * (xc - xb);
    if xb <= 0.0 || xc <= xb || denom == 0.0 {
        return b;
    }
    // z = z_a + p x + q x² through the three samples.
    let q = ((c.z - a.z) * xb - (b.z - a.z) * xc) / denom;
    let pl = (b.z - a.z) / xb - q * xb;
    if q <= 0.0 {
        return b;
    }
    let x = (-pl / (2.0 * q)).clamp(0.0, xc);
    let dir = (c - a) / xc;
    let mut out = a + dir * x;
    out.z = a.z + pl * x + q * x * x;
    out
}

fn densify(pts: &[P3], step: f64) -> Vec<P3> {
    let mut out = Vec::new();
    for w in pts.windows(2) {
        let n = ((w[1] - w[0]).norm() / step).ceil().max(1.0) as usize;
        for k in 0..n {
            out.push(w[0] + (w[1] - w[0]) * (k as f64 / n as f64));
        }
    }
    if let Some(l) = pts.last() {
        out.push(*l);
    }
    out
}

/// Surface sample points of a primitive (dense enough that their projected extent is the silhouette's
/// to well under a pixel at inspection ranges).
fn surface_samples(s: &Shape, out: &mut Vec<P3>) {
    match *s {
        Shape::Spheroid {
            c,
            axis,
            r_eq,
            r_pol,
        } => {
            let u = axis
                .cross(&Vector3::x())
                .try_normalize(1e-9)
                .unwrap_or_else(|| axis.cross(&Vector3::y()).normalize());
            let v = axis.cross(&u);
            for i in 0..=16 {
                let th = std::f64::consts::PI * i as f64 / 16.0;
                for j in 0..48 {
                    let ph = std::f64::consts::TAU * j as f64 / 48.0;
                    out.push(
                        c + (u * ph.cos() + v * ph.sin()) * (r_eq * th.sin())
                            + axis * (r_pol * th.cos()),
                    );
                }
            }
        }
        Shape::Cylinder { a, b, r } => {
            let w = (b - a).normalize();
            let u = w
                .cross(&Vector3::x())
                .try_normalize(1e-9)
                .unwrap_or_else(|| w.cross(&Vector3::y()).normalize());
            let v = w.cross(&u);
            for e in [a, b] {
                for j in 0..48 {
                    let ph = std::f64::consts::TAU * j as f64 / 48.0;
                    out.push(e + (u * ph.cos() + v * ph.sin()) * r);
                }
            }
        }
        Shape::Cone {
            apex,
            height,
            r_base,
        } => {
            out.push(apex);
            for j in 0..48 {
                let ph = std::f64::consts::TAU * j as f64 / 48.0;
                out.push(apex + Vector3::new(ph.cos() * r_base, ph.sin() * r_base, -height));
            }
        }
    }
}

/// Per-insulator helpers for the per-frame truth, built once per recording.
pub struct InsulatorGeometry {
    pub samples: Vec<Vec<P3>>,
    pub bvhs: Vec<Bvh>,
}

impl InsulatorGeometry {
    pub fn new(world: &World) -> Self {
        let samples = world
            .insulator_prims
            .iter()
            .map(|ps: &Vec<Prim>| {
                let mut v = Vec::new();
                for p in ps {
                    surface_samples(&p.shape, &mut v);
                }
                v
            })
            .collect();
        let bvhs = world
            .insulator_prims
            .iter()
            .map(|ps| Bvh::build(ps.clone()))
            .collect();
        Self { samples, bvhs }
    }
}

/// Analytic box of each insulator in the left image and its visibility from the rendered id buffer.
pub fn insulators_in_frame(
    world: &World,
    geom: &InsulatorGeometry,
    rig: &StereoRig,
    shot: &CameraShot,
    left: &Rendered,
) -> Vec<InsulatorInFrame> {
    let rot: Matrix3<f64> = shot.world_from_cam[0];
    let c = shot.centre[0];
    let (w, h) = (rig.image_width as f64, rig.image_height as f64);
    let mut out = Vec::new();
    for (id, pts) in geom.samples.iter().enumerate() {
        let (mut x0, mut y0, mut x1, mut y1) = (
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        );
        let mut behind = false;
        for p in pts {
            let pc = rot.transpose() * (p - c);
            if pc.z < 0.2 {
                behind = true;
                break;
            }
            let Some(px) = rig.project_left(&Point3::from(pc)) else {
                behind = true;
                break;
            };
            x0 = x0.min(px.x);
            y0 = y0.min(px.y);
            x1 = x1.max(px.x);
            y1 = y1.max(px.y);
        }
        if behind || !x0.is_finite() {
            continue;
        }
        let cx0 = x0.max(-0.5);
        let cy0 = y0.max(-0.5);
        let cx1 = x1.min(w - 0.5);
        let cy1 = y1.min(h - 0.5);
        if cx1 <= cx0 || cy1 <= cy0 || (y1 - y0) < 2.0 {
            continue;
        }
        let in_image = (cx1 - cx0) * (cy1 - cy0) / ((x1 - x0) * (y1 - y0)).max(1e-9);
        let obj = world.insulator_obj[id];
        let (mut vis, mut unocc) = (0u64, 0u64);
        let (px0, py0) = (cx0.ceil().max(0.0) as usize, cy0.ceil().max(0.0) as usize);
        let (px1, py1) = (
            (cx1.floor() as usize).min(rig.image_width as usize - 1),
            (cy1.floor() as usize).min(rig.image_height as usize - 1),
        );
        for y in py0..=py1 {
            for x in px0..=px1 {
                let ray: Ray = shot.ray(x as f64, y as f64, 0.5);
                if geom.bvhs[id].occluded(&ray, 1e4) {
                    unocc += 1;
                }
                if left.ids[y * left.width as usize + x] == obj {
                    vis += 1;
                }
            }
        }
        if unocc == 0 {
            continue;
        }
        let ins = &world.insulators[id];
        let centre = nalgebra::center(&P3::from(ins.top_enu), &P3::from(ins.bottom_enu));
        let vf = (vis as f64 / unocc as f64).min(1.0);
        out.push(InsulatorInFrame {
            id,
            bbox_px: [cx0, cy0, cx1, cy1],
            visible_fraction: vf,
            occluded_fraction: 1.0 - vf,
            in_image_fraction: in_image.min(1.0),
            visible_px: vis,
            range_m: (centre - c).norm(),
        });
    }
    out
}

pub fn pose_truth(world: &World, pose: &Pose) -> (UavTruth, GimbalTruth) {
    let g = world.frame.geodetic_from_enu(&pose.pos_enu.coords);
    let (_, _, yaw_rel) = gimbal_relative(pose);
    (
        UavTruth {
            lat_deg: g.lat_deg,
            lon_deg: g.lon_deg,
            alt_m: g.alt_m,
            position_enu: arr(&pose.pos_enu),
            roll_rad: pose.roll_rad,
            pitch_rad: pose.pitch_rad,
            yaw_rad: pose.yaw_rad,
        },
        GimbalTruth {
            roll_rad: pose.gimbal_roll_rad,
            pitch_rad: pose.gimbal_pitch_rad,
            yaw_rad: pose.gimbal_yaw_rad,
            yaw_rel_rad: yaw_rel,
        },
    )
}

pub fn camera_truth(world: &World, rot: &Matrix3<f64>, c: &P3) -> CameraTruth {
    CameraTruth {
        position: world.frame.geodetic_from_enu(&c.coords),
        position_enu: arr(c),
        enu_from_camera: [
            [rot[(0, 0)], rot[(0, 1)], rot[(0, 2)]],
            [rot[(1, 0)], rot[(1, 1)], rot[(1, 2)]],
            [rot[(2, 0)], rot[(2, 1)], rot[(2, 2)]],
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scene::catenary_points;

    #[test]
    fn lowest_point_is_the_curve_bottom_not_the_nearest_sample() {
        // A level and two inclined spans (one with its bottom beyond the low clamp); the reference
        // bottom is the same catenary sampled every millimetre.
        for (b_z, sag) in [(30.0, 8.0), (33.5, 7.0), (60.0, 6.0)] {
            let (a, b) = (P3::new(10.0, -5.0, 30.0), P3::new(290.0, 95.0, b_z));
            let coarse = catenary_points(&a, &b, sag, 4.0);
            let fine = catenary_points(&a, &b, sag, 0.001);
            let want = fine
                .iter()
                .copied()
                .fold(fine[0], |m, p| if p.z < m.z { p } else { m });
            let sample = coarse
                .iter()
                .copied()
                .fold(coarse[0], |m, p| if p.z < m.z { p } else { m });
            let got = lowest_on_curve(&coarse);
            let off = |p: &P3| (p.x - want.x).hypot(p.y - want.y);
            assert!(
                off(&got) < 0.01,
                "bottom {:.3} m along from the curve's",
                off(&got)
            );
            assert!((got.z - want.z).abs() < 0.001, "dz {}", got.z - want.z);
            // The old answer, the lowest sample, is what this fixes (when the bottom is inside).
            if want != fine[0] {
                assert!(off(&sample) > 10.0 * off(&got) || off(&sample) < 0.05);
            }
        }
    }
}
