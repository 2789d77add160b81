//! Field calibration on simulated pole data (the paper's set-up with a deliberate focal gap).

use linescout::fieldcal::{
    next_scale, run_field_calibration, simulate_poles, FieldCalError, FieldCalOptions,
    GroundTransform, MarkerSet, PoleSim,
};

fn dev(r: &linescout::fieldcal::FieldCalReport, model: &str) -> f64 {
    r.deviations
        .iter()
        .find(|d| d.model == model)
        .map(|d| d.h_max_m)
        .expect("model row")
}

#[test]
fn focal_gap_closes_and_pole_deviation_drops() {
    let cfg = PoleSim::default();
    let (set, truth) = simulate_poles(&cfg);
    assert_eq!(set.markers.len(), 100, "all 25 poles x 4 markers visible");
    let r = run_field_calibration(&set, &FieldCalOptions::default()).expect("calibration");
    for row in &r.iterations {
        eprintln!(
            "{:>2} k {:.6} f_l {:.2} f_r {:.2} gap {:+.3} rms {:.3}",
            row.iteration, row.k, row.f_left_px, row.f_right_px, row.gap_px, row.rms_right_px
        );
    }
    for d in &r.deviations {
        eprintln!("{:<16} H_max {:.3} m  mean {:.3}  LS {:.3}", d.model, d.h_max_m, d.h_mean_m, d.h_max_least_squares_m);
    }
    let last = r.iterations.last().unwrap();
    assert!(last.gap_px.abs() <= 1.0, "gap closed: {}", last.gap_px);
    assert!(r.iterations.len() <= 12, "{} iterations", r.iterations.len());
    // The calibrated focal lengths are the true ones within a few pixels.
    assert!((r.f_left_px - cfg.f_left_px).abs() < 15.0, "f_l {}", r.f_left_px);
    let f_right_raw = r.rig.right.fx();
    assert!((f_right_raw - cfg.f_right_px).abs() < 15.0, "f_r raw {}", f_right_raw);
    assert!((r.baseline_m - cfg.baseline_m).abs() < 0.05, "baseline {}", r.baseline_m);
    let before = dev(&r, "paper_initial");
    let after = dev(&r, "paper_equalised");
    let rig = dev(&r, "rig");
    assert!(before / after > 5.0, "before {before} after {after}");
    // Noise-limited: 0.5 px noise is ~1 % of the 77 px disparity at 45 m.
    assert!(rig < 0.8, "rig model {rig}");
    for d in &r.deviations {
        assert!(d.h_max_m <= d.h_max_least_squares_m + 1e-9, "minimax never worse than LS: {d:?}");
    }
    // The fitted ground transform puts the left camera where it is (13 m up, 1 m left of the tower).
    let c = r.ground.ground_from_left_cam().translation.vector;
    let c_true = truth.ground_from_left_cam.translation.vector;
    assert!((c - c_true).norm() < 0.5, "camera centre {c:?} vs {c_true:?}");
}
