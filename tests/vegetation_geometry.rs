//! Synthetic two-view conductor geometry: a known catenary span is drawn into rectified stereo pairs seen
//! from three viewpoints along it; 2-D detection, epipolar-line intersection matching, triangulation and
//! the span fit must recover the lowest point. A second, parallel conductor checks the order-preserving
//! assignment (a shifted pairing would put one conductor at a wrong height).

use linescout::lines::LineDetector;
use linescout::stereo::StereoRig;
use linescout::vegetation::clearance::ClearanceTable;
use linescout::vegetation::conductors::{conductors_in_pair, ConductorConfig};
use linescout::vegetation::span::{plausible_conductor, SpanConfig, SpanTracker};
use linescout::vegetation::{GroundFromRect, VegetationConfig};
use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use opencv::core::{Mat, Point, Scalar, CV_8UC1};
use opencv::imgproc;
use opencv::prelude::*;

const W: u32 = 1224;
const H: u32 = 1024;

/// Catenary between (0, y, z_a) and (L, y, z_b) along east, lowest `sag` below the chord middle (level).
fn catenary(y: f64, z: f64, l: f64, sag: f64, s: f64) -> Point3<f64> {
    // Level span: z(s) = z + a (cosh((s - L/2)/a) - cosh(L/(2a))), a from the sag by bisection.
    let (mut lo, mut hi) = (1.0, 1e6);
    for _ in 0..200 {
        let a = 0.5 * (lo + hi);
        let sg = a * ((l / (2.0 * a)).cosh() - 1.0);
        if sg > sag {
            lo = a;
        } else {
            hi = a;
        }
    }
    let a = 0.5 * (lo + hi);
    Point3::new(
        s,
        y,
        z + a * (((s - l / 2.0) / a).cosh() - (l / (2.0 * a)).cosh()),
    )
}

fn background(seed: u64) -> Mat {
    let mut m =
        Mat::new_rows_cols_with_default(H as i32, W as i32, CV_8UC1, Scalar::all(0.0)).unwrap();
    let mut s = seed;
    for y in 0..H as i32 {
        for x in 0..W as i32 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let n = ((s >> 33) % 21) as f64 - 10.0;
            *m.at_2d_mut::<u8>(y, x).unwrap() = (90.0 + 15.0 * ((x as f64) / 97.0).sin() + n) as u8;
        }
    }
    let mut b = Mat::default();
    imgproc::gaussian_blur_def(&m, &mut b, opencv::core::Size::new(3, 3), 1.0).unwrap();
    b
}

fn draw(img: &mut Mat, pts: &[(f64, f64)]) {
    // 8× sub-pixel shift for anti-aliased, sub-pixel accurate polylines.
    for w in pts.windows(2) {
        let p = |q: (f64, f64)| Point::new((q.0 * 8.0).round() as i32, (q.1 * 8.0).round() as i32);
        imgproc::line(
            img,
            p(w[0]),
            p(w[1]),
            Scalar::all(200.0),
            2,
            imgproc::LINE_AA,
            3,
        )
        .unwrap();
    }
}

#[test]
fn catenary_points_are_matched_onto_the_true_wires() {
    views_and_curves(false);
}

/// Views far apart along the span (no overlap) are joined through the track's extrapolated profile
/// (`SpanTracker::add`): the span's lowest point must come out of all views together.
#[test]
fn catenary_lowest_point_is_recovered_from_epipolar_matches() {
    views_and_curves(true);
}

fn views_and_curves(check_curves: bool) {
    let f = 1800.0;
    let rig = StereoRig::ideal_rectified(W, H, f, 611.5, 511.5, 0.25, 0.0).unwrap();
    let fb = f * 0.25;
    let (l, sag) = (120.0, 4.0);
    // Two phases 5 m apart laterally, attachment heights 22 m and 24 m.
    let wires = [(0.0, 22.0), (5.0, 24.0)];
    let true_low: Vec<f64> = wires.iter().map(|w| w.1 - sag).collect();
    // The vegetation stage's detector and its ridge thresholds.
    let vcfg = VegetationConfig::new(220.0, ClearanceTable::default_fac003());
    let (det, ks) = (LineDetector::new(vcfg.lines.clone()), vcfg.line_k_sigmas());
    let ccfg = ConductorConfig::default();
    let mut tracker = SpanTracker::new(SpanConfig::default());
    let mut views_matched = 0;
    // Views in which each wire was matched as a plausible conductor: a span curve needs two.
    let mut views_of_wire = vec![std::collections::BTreeSet::new(); wires.len()];
    // East extents of each wire's plausible matched conductors: which views saw its lowest point.
    let mut extents_of_wire: Vec<Vec<(f64, f64)>> = vec![Vec::new(); wires.len()];
    for (k, cam_s) in [-25.0, 5.0, 35.0].iter().enumerate() {
        // Camera 9 m south of the first wire, 20 m up, looking east along the span, yawed 12° towards the
        // wires and pitched 4° down. ground_from_rect = [e | n | u] of the camera axes (x right, y down, z fwd).
        let c = Vector3::new(*cam_s, -9.0, 20.0);
        let yaw = 12f64.to_radians();
        let pitch = -4f64.to_radians();
        let fwd = Vector3::new(
            yaw.cos() * pitch.cos(),
            yaw.sin() * pitch.cos(),
            pitch.sin(),
        );
        let right = fwd.cross(&Vector3::z()).normalize();
        let down = fwd.cross(&right);
        let ground_from_cam = Matrix3::from_columns(&[right, down, fwd]);
        let _ = Rotation3::from_matrix(&ground_from_cam);
        let g = GroundFromRect {
            rotation: ground_from_cam,
            translation_m: c,
        };
        let (mut left, mut rightimg) = (background(1 + k as u64), background(100 + k as u64));
        for w in &wires {
            let (mut pl, mut pr) = (Vec::new(), Vec::new());
            let mut s = 0.0;
            while s <= l {
                let p = catenary(w.0, w.1, l, sag, s);
                let pc = Point3::from(ground_from_cam.transpose() * (p.coords - c));
                if pc.z > 1.0 {
                    if let (Some(a), Some(b)) =
                        (rig.project_rect_left(&pc), rig.project_rect_right(&pc))
                    {
                        pl.push((a.x, a.y));
                        pr.push((b.x, b.y));
                    }
                }
                s += 0.5;
            }
            draw(&mut left, &pl);
            draw(&mut rightimg, &pr);
        }
        let pc = conductors_in_pair(
            &rig,
            &left,
            &rightimg,
            &det,
            &ks,
            (fb / 200.0, fb / 3.0),
            &ccfg,
        )
        .unwrap();
        // A view may lose a wire where it runs along the rows or leaves the image; most views must see them.
        if pc.matched.len() >= 2 {
            views_matched += 1;
        }
        eprintln!(
            "view {k}: {} left, {} right curves, {} matched",
            pc.left_curves.len(),
            pc.right_curves.len(),
            pc.matched.len()
        );
        let mut plausible = 0;
        for m in &pc.matched {
            let pts: Vec<Point3<f64>> = m.points_in_rect.iter().map(|p| g.apply(p)).collect();
            // Each matched conductor lies on one of the true wires: median height error at its s < 0.3 m.
            let med_err = |w: &(f64, f64)| {
                let mut e: Vec<f64> = pts
                    .iter()
                    .map(|p| (p.z - catenary(w.0, w.1, l, sag, p.x).z).abs())
                    .collect();
                e.sort_by(f64::total_cmp);
                e[e.len() / 2]
            };
            let (wi, best) =
                wires
                    .iter()
                    .map(med_err)
                    .enumerate()
                    .fold(
                        (0, f64::INFINITY),
                        |a, (i, e)| if e < a.1 { (i, e) } else { a },
                    );
            // And it lies in that wire's vertical plane: a mispairing with the other wire's curve moves
            // it sideways by metres (its height can still come out near one wire's).
            let mut lat: Vec<f64> = pts.iter().map(|p| (p.y - wires[wi].0).abs()).collect();
            lat.sort_by(f64::total_cmp);
            assert!(
                lat[lat.len() / 2] < 1.0,
                "view {k}: matched conductor (left {}, right {}) is {:.2} m beside wire {wi}",
                m.left,
                m.right,
                lat[lat.len() / 2]
            );
            assert!(
                best < 0.3,
                "view {k}: matched conductor (left {}, right {}) is {best:.2} m off every wire; first point {:?}",
                m.left,
                m.right,
                pts[0]
            );
            // Short pieces (a wire clipped by the image border) are left to the stage's plausibility rule.
            if plausible_conductor(&pts, &SpanConfig::default()) {
                plausible += 1;
                views_of_wire[wi].insert(k);
                let tr = tracker.add(k as u64, &pts);
                let (s0, s1) = pts
                    .iter()
                    .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.x), a.1.max(p.x)));
                extents_of_wire[wi].push((s0, s1));
                eprintln!(
                    "view {k}: conductor of {} points, e {s0:.1}..{s1:.1}, n {:.1} → track {tr:?}",
                    pts.len(),
                    pts[0].y
                );
            }
        }
        let _ = plausible;
    }
    assert!(
        views_matched >= 2,
        "only {views_matched} of 3 views matched both wires"
    );
    if !check_curves {
        return;
    }
    let curves = tracker.curves();
    // The views are 30 m apart along the span and do not overlap: each wire seen in two of them must be
    // joined into one curve through the views' gap (the join by one parabola, `SpanTracker::add`).
    let joinable: Vec<usize> = (0..wires.len())
        .filter(|&i| views_of_wire[i].len() >= 2)
        .collect();
    assert!(
        !joinable.is_empty(),
        "no wire was matched in two views: {views_of_wire:?}"
    );
    // A wire whose lowest point (mid-span) lay in none of its views is extrapolated there, and must say so;
    // at least one joined wire must have been seen at its lowest point.
    let seen_lowest = |i: usize| {
        extents_of_wire[i]
            .iter()
            .any(|&(a, b)| a <= l / 2.0 && l / 2.0 <= b)
    };
    assert!(
        joinable.iter().any(|&i| seen_lowest(i)),
        "no joined wire was seen at its lowest point: {extents_of_wire:?}"
    );
    for (i, w, low) in joinable.iter().map(|&i| (i, &wires[i], &true_low[i])) {
        let c = curves
            .iter()
            .filter(|c| (c.lowest_enu[1] - w.0).abs() < 1.0)
            .max_by_key(|c| c.points)
            .unwrap_or_else(|| panic!("no curve for the wire at y = {}: {curves:?}", w.0));
        assert_eq!(c.lowest_observed, seen_lowest(i), "{c:?}");
        assert!(
            (c.lowest_enu[2] - low).abs() < 0.15,
            "lowest point height {} vs {low}: {c:?}",
            c.lowest_enu[2]
        );
        assert!(
            (c.lowest_enu[0] - l / 2.0).abs() < 6.0,
            "lowest point at s = {}",
            c.lowest_enu[0]
        );
    }
}

#[test]
fn horizontal_conductors_and_empty_images_give_no_matches_and_no_panic() {
    let rig = StereoRig::ideal_rectified(W, H, 1800.0, 611.5, 511.5, 0.25, 0.0).unwrap();
    // The vegetation stage's detector and its ridge thresholds.
    let vcfg = VegetationConfig::new(220.0, ClearanceTable::default_fac003());
    let (det, ks) = (LineDetector::new(vcfg.lines.clone()), vcfg.line_k_sigmas());
    let mut l = background(7);
    let mut r = background(8);
    // A wire along the image rows: the epipolar crossing is degenerate and must be skipped.
    draw(&mut l, &[(100.0, 500.0), (1100.0, 502.0)]);
    draw(&mut r, &[(80.0, 500.0), (1080.0, 502.0)]);
    let pc = conductors_in_pair(
        &rig,
        &l,
        &r,
        &det,
        &ks,
        (2.0, 150.0),
        &ConductorConfig::default(),
    )
    .unwrap();
    assert!(pc.matched.is_empty(), "{} matched", pc.matched.len());
    let blank = background(9);
    let pc = conductors_in_pair(
        &rig,
        &blank,
        &blank,
        &det,
        &ks,
        (2.0, 150.0),
        &ConductorConfig::default(),
    )
    .unwrap();
    assert!(pc.matched.is_empty());
}
