//! Field calibration on simulated pole data (the paper's set-up with a deliberate focal gap).

use linescout::fieldcal::{
    next_scale, run_field_calibration, simulate_poles, FieldCalError, FieldCalOptions,
    FieldCalReport, GroundTransform, MarkerSet, PoleSim,
};
use nalgebra::Point3;

fn dev(r: &FieldCalReport, model: &str) -> f64 {
    r.deviations
        .iter()
        .find(|d| d.model == model)
        .map(|d| d.h_max_m)
        .expect("model row")
}

/// Heights of points inside the calibrated volume (tree tops, conductor points) that were not used for the
/// calibration: project with the true cameras, add the same pixel noise, triangulate with the calibrated rig,
/// move to the ground frame with the fitted transform.
fn height_errors(cfg: &PoleSim, r: &FieldCalReport) -> Vec<f64> {
    let (_, truth) = simulate_poles(cfg);
    let mut errs = Vec::new();
    for (i, p) in [
        Point3::new(-7.0, 27.0, 6.0),
        Point3::new(3.0, 33.0, 9.5),
        Point3::new(8.0, 41.0, 4.5),
        Point3::new(0.0, 36.0, 12.0),
        Point3::new(-4.0, 44.0, 2.0),
    ]
    .iter()
    .enumerate()
    {
        let pl = truth
            .left
            .project(&(truth.ground_from_left_cam.inverse() * p))
            .unwrap();
        let pr = truth
            .right
            .project(&(truth.ground_from_right_cam.inverse() * p))
            .unwrap();
        // Deterministic ±0.5 px perturbation (the marker noise level).
        let s = if i % 2 == 0 { 0.5 } else { -0.5 };
        let pr = nalgebra::Point2::new(pr.x + s, pr.y);
        let t = r.rig.triangulate(&pl, &pr).expect("triangulates");
        let g = r.ground.to_ground(&t.point_in_left_cam);
        errs.push((g.z - p.z).abs());
    }
    errs
}

#[test]
fn focal_gap_closes_and_pole_deviation_drops() {
    let cfg = PoleSim::default();
    let (set, _) = simulate_poles(&cfg);
    assert_eq!(set.markers.len(), 100, "all 25 poles x 4 markers visible");
    let r = run_field_calibration(&set, &FieldCalOptions::default()).expect("calibration");
    let first = &r.iterations[0];
    assert!(
        first.gap_px > 50.0,
        "a deliberate focal gap: {}",
        first.gap_px
    );
    let last = r.iterations.last().unwrap();
    assert!(last.gap_px.abs() <= 1.0, "gap closed: {}", last.gap_px);
    // The paper needed 9 calibrations; a calibration whose every parameter scales with the pixel coordinates
    // (free principal point) makes f_r exactly proportional to k, so Step 2's k already closes the gap.
    assert!(r.iterations.len() <= 9, "{} iterations", r.iterations.len());
    assert!(
        (r.f_left_px - cfg.f_left_px).abs() < 15.0,
        "f_l {}",
        r.f_left_px
    );
    assert!(
        (r.rig.right.fx() - cfg.f_right_px).abs() < 15.0,
        "raw f_r {}",
        r.rig.right.fx()
    );
    assert!((r.right_scale_k - cfg.f_left_px / cfg.f_right_px).abs() < 0.01);
    assert!(
        (r.baseline_m - cfg.baseline_m).abs() < 0.05,
        "baseline {}",
        r.baseline_m
    );
    // The paper: 3.04 m → 0.27 m (11×) with eq. (2) before / after the optimisation.
    let before = dev(&r, "paper_initial");
    let after = dev(&r, "paper_equalised");
    assert!(before / after > 5.0, "before {before} after {after}");
    // Noise-limited: 0.5 px noise is ~1 % of the 77 px disparity at 45 m.
    let rig = dev(&r, "rig");
    assert!(rig < 0.8, "rig model {rig}");
    for d in &r.deviations {
        assert!(
            d.h_max_m <= d.h_max_least_squares_m + 1e-9,
            "never worse than LS: {d:?}"
        );
    }
    let e = height_errors(&cfg, &r);
    assert!(
        e.iter().all(|&v| v < 0.5),
        "heights inside the volume: {e:?}"
    );
    // The ground transform carries the pole ids and deviations it was fitted with.
    assert_eq!(r.ground.pole_ids.len(), 25);
    assert!((r.ground.h_max_m - rig).abs() < 1e-9);
}

#[test]
fn pure_minimax_has_the_lowest_maximum() {
    let cfg = PoleSim::default();
    let (set, _) = simulate_poles(&cfg);
    let pure = run_field_calibration(
        &set,
        &FieldCalOptions {
            tie_break: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let tb = run_field_calibration(&set, &FieldCalOptions::default()).unwrap();
    let (p, t) = (dev(&pure, "rig"), dev(&tb, "rig"));
    assert!(p <= t + 1e-6, "pure {p} vs tie-break {t}");
    assert!(t <= p * 1.05, "the tie-break costs little: {t} vs {p}");
    // Local optimality of the pure fit: no small rigid perturbation lowers the maximum.
    let groups: Vec<(u32, Vec<usize>)> = pure
        .pole_ids
        .iter()
        .map(|&id| {
            (
                id,
                (0..set.markers.len())
                    .filter(|&i| set.markers[i].pole == id)
                    .collect(),
            )
        })
        .collect();
    let pts: Vec<Point3<f64>> = set
        .markers
        .iter()
        .map(|m| {
            pure.rig
                .triangulate(&m.left(), &m.right())
                .unwrap()
                .point_in_left_cam
        })
        .collect();
    let truth: Vec<Point3<f64>> = set.markers.iter().map(|m| m.ground_point()).collect();
    let base = pure.ground.ground_from_left_cam();
    for axis in 0..6 {
        for sign in [-1.0, 1.0] {
            let mut v = [0.0; 6];
            v[axis] = sign * if axis < 3 { 2e-4 } else { 0.02 };
            let d = nalgebra::Isometry3::new(
                nalgebra::Vector3::new(v[3], v[4], v[5]),
                nalgebra::Vector3::new(v[0], v[1], v[2]),
            );
            let moved = GroundTransform::from_isometry(&(d * base), "perturbed");
            let h = linescout::fieldcal::pole_deviations(&moved, &pts, &truth, &groups);
            let m = h.iter().cloned().fold(0.0, f64::max);
            assert!(m >= p - 1e-4, "axis {axis} sign {sign}: {m} < {p}");
        }
    }
}

#[test]
fn sloping_ground_and_no_gap() {
    let cfg = PoleSim {
        slope_forward_deg: 4.0,
        slope_across_deg: -2.0,
        f_right_px: 1800.3,
        seed: 3,
        ..Default::default()
    };
    let (set, _) = simulate_poles(&cfg);
    let r = run_field_calibration(&set, &FieldCalOptions::default()).unwrap();
    // Noise alone leaves a gap of about a pixel: one update at most.
    assert!(
        r.iterations.len() <= 2,
        "no gap to close: {:?}",
        r.iterations
    );
    assert!(dev(&r, "rig") < 0.8);
    let e = height_errors(&cfg, &r);
    assert!(e.iter().all(|&v| v < 0.5), "{e:?}");
}

#[test]
fn scale_update_follows_the_paper_on_a_nonproportional_response() {
    // A camera-2 calibration whose focal length responds to k by only 60 % of proportionality (what the
    // paper's 9-iteration curve implies): β-extrapolation brackets, then bisection closes the gap.
    let (f_l, f_r1) = (1800.0, 1700.0);
    let f_r = |k: f64| f_r1 * (1.0 + 0.6 * (k - 1.0));
    let mut ks = vec![1.0];
    let mut k = f_l / f_r1;
    let mut n = 1;
    loop {
        n += 1;
        ks.push(k);
        let fr = f_r(k);
        if (f_l - fr).abs() <= 1.0 {
            break;
        }
        assert!(n < 40, "no convergence");
        let next = next_scale(&ks, k, f_l >= fr, 2.0);
        assert!(
            if f_l >= fr { next > k } else { next < k },
            "moves the right way"
        );
        k = next;
    }
    assert!((5..=12).contains(&n), "{n} calibrations");
    // First update after Step 2 is the β extrapolation: k_3 = 2 (k_2 − 1) + 1.
    assert!((ks[2] - (2.0 * (ks[1] - 1.0) + 1.0)).abs() < 1e-12);
}

#[test]
fn marker_files_round_trip_and_bad_input_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let (set, _) = simulate_poles(&PoleSim::default());
    let csv = dir.path().join("m.csv");
    std::fs::write(&csv, set.to_csv()).unwrap();
    let back = MarkerSet::load(&csv).unwrap();
    assert_eq!(back.markers.len(), set.markers.len());
    assert!((back.markers[7].left_px[0] - set.markers[7].left_px[0]).abs() < 1e-3);
    let json = dir.path().join("m.json");
    std::fs::write(&json, serde_json::to_string(&set).unwrap()).unwrap();
    let j = MarkerSet::load(&json).unwrap();
    assert_eq!(j.markers.len(), set.markers.len());
    for (a, b) in j.markers.iter().zip(&set.markers) {
        assert_eq!((a.pole, a.marker), (b.pole, b.marker));
        assert!(
            (a.right_px[1] - b.right_px[1]).abs() < 1e-9
                && (a.ground_m[2] - b.ground_m[2]).abs() < 1e-9
        );
    }

    let mut text = set.to_csv();
    text = text.replacen(",25.0000,", ",twenty,", 1);
    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, &text).unwrap();
    let e = MarkerSet::load(&bad).unwrap_err().to_string();
    assert!(e.contains("bad.csv line") && e.contains("twenty"), "{e}");

    let nosize = dir.path().join("nosize.csv");
    std::fs::write(&nosize, set.to_csv().replace("# image_width=1920\n", "")).unwrap();
    let e = MarkerSet::load(&nosize).unwrap_err().to_string();
    assert!(e.contains("image_width"), "{e}");

    // One row of poles only: coplanar markers.
    let mut one_row = set.clone();
    one_row.markers.retain(|m| m.pole <= 5);
    let row = dir.path().join("row.csv");
    std::fs::write(&row, one_row.to_csv()).unwrap();
    assert!(matches!(
        MarkerSet::load(&row),
        Err(FieldCalError::Invalid { .. })
    ));
}

#[test]
fn ground_file_round_trips_and_rejects_garbage() {
    let dir = tempfile::tempdir().unwrap();
    let (set, _) = simulate_poles(&PoleSim::default());
    let r = run_field_calibration(&set, &FieldCalOptions::default()).unwrap();
    let p = dir.path().join("g.json");
    r.ground.save(&p).unwrap();
    let g = GroundTransform::load(&p).unwrap();
    assert_eq!(g.pole_ids, r.ground.pole_ids);
    assert!((g.right_scale_k - r.ground.right_scale_k).abs() < 1e-12);
    let q = Point3::new(1.0, 2.0, 30.0);
    assert!((g.to_ground(&q) - r.ground.to_ground(&q)).norm() < 1e-9);
    let text = std::fs::read_to_string(&p).unwrap().replacen("0.", "7.", 1);
    std::fs::write(&p, text).unwrap();
    let e = GroundTransform::load(&p).unwrap_err().to_string();
    assert!(e.contains("g.json"), "{e}");
}
