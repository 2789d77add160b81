//! The dense ground disparities (`vegetation::dense::dense_disparity`, SGBM, and the same after
//! `refine_ground_planes`) on rendered views of the veg-corridor flight's far ground, against the
//! renderer's true disparity: what the terrain estimate under the spans is built from
//! (docs/vegetation.md, "Ground under the spans").

use linescout::sim::render::{render, trace, Rendered};
use linescout::sim::scene::OBJ_TERRAIN;
use linescout::sim::Simulation;
use linescout::stereo::StereoRig;
use linescout::vegetation::dense::{
    dense_disparity, refine_ground_planes, DenseCrop, GroundShape, PlaneRefineOptions,
};
use nalgebra::{Point3, Vector3};
use opencv::core::Mat;
use opencv::imgproc;
use std::path::PathBuf;

fn gray(img: &Rendered) -> Mat {
    let mut g = Mat::default();
    imgproc::cvt_color_def(&img.to_bgr_mat().unwrap(), &mut g, imgproc::COLOR_BGR2GRAY).unwrap();
    g
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() as f64 * q) as usize).min(sorted.len() - 1)]
}

/// Two views at the recording's scale (0.4): t = 24 s (outbound, 25.7 m up, the ground 70–400 m
/// ahead at grazing angles) and t = 66 s (return, 42.8 m up). SGBM's errors on terrain pixels of the
/// lower image half (ground at 40–160 m, 4.5–18 px of disparity): median −0.14 px in the outbound
/// view (−0.01 on the return), quartiles ±0.2–0.4 px; at 100 m and 7 px, 0.1 px is 1.5 m of range
/// and ≈ 0.5 m of ground height. After the per-tile plane fit with its slopes fitted (session 10):
/// median −0.007 / +0.014 px, quartiles ±0.12–0.18 px, 88–93 % within ±0.5 px (the tiles that fail
/// keep SGBM's values). With the slopes from the ground's orientation and failing tiles dropped (what
/// the span ground uses, session 11): median −0.010 / +0.008 px, quartiles ±0.07–0.11 px, 97–100 %
/// within ±0.5 px, mean +0.027 / +0.012 px (when written).
#[test]
fn sgbm_far_ground_disparities_against_the_renderer() {
    let scene = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/scenes/veg_corridor.toml");
    let scale = 0.4;
    let sim = Simulation::load(&scene, scale, None).expect("scene loads");
    let rig = StereoRig::load(&sim.rig_path)
        .unwrap()
        .scaled(scale)
        .unwrap();
    let fb = rig.focal_px() * rig.baseline_m();
    for (t, frame) in [(24.0, 24u64), (66.0, 66)] {
        let (ls, rs) = sim.shots(t, frame);
        let (l, r) = (render(&sim.world, &ls), render(&sim.world, &rs));
        let (w, h) = (l.width as i32, l.height as i32);
        let (lg, rg) = (gray(&l), gray(&r));
        let crop = dense_disparity(
            &lg,
            &rg,
            [40, h / 2, w - 40, h - 10],
            fb / 160.0,
            fb / 40.0,
            true,
        )
        .unwrap()
        .expect("a crop");
        let errors = |crop: &DenseCrop| {
            let mut err = Vec::new();
            for (x, y, d) in crop.pixels().filter(|(x, y, _)| x % 3 == 0 && y % 3 == 0) {
                let ray = ls.ray(x as f64, y as f64, 0.5);
                let (t_hit, id, _, mat) = trace(&sim.world, &ray);
                if mat.is_none() || id != OBJ_TERRAIN {
                    continue;
                }
                let p = ray.origin + ray.dir * t_hit;
                let p_left = Point3::from(ls.world_from_cam[0].transpose() * (p - ls.centre[0]));
                let Some(pr) = rig.project_right(&p_left) else {
                    continue;
                };
                err.push(d - (x as f64 - pr.x));
            }
            err.sort_by(f64::total_cmp);
            let n = err.len();
            let mean = err.iter().sum::<f64>() / n as f64;
            let q = [0.25, 0.5, 0.75].map(|q| quantile(&err, q));
            let within = err.iter().filter(|e| e.abs() <= 0.5).count() as f64 / n as f64;
            (n, q, mean, within)
        };
        let (n, [q25, med, q75], mean, within) = errors(&crop);
        eprintln!(
            "t = {t} s: {n} terrain pixels, SGBM error median {med:+.3} px, quartiles {q25:+.3} / \
             {q75:+.3}, mean {mean:+.3}, within ±0.5 px {:.0} %",
            100.0 * within
        );
        assert!(n > 5000, "t = {t}: {n} terrain pixels");
        assert!(med.abs() < 0.25, "t = {t}: median error {med} px");
        assert!(q75 - q25 < 0.7, "t = {t}: quartiles {q25} / {q75} px");
        assert!(within > 0.6, "t = {t}: {within} within ±0.5 px");

        // The same crop after the per-tile plane fit: slopes fitted (session 10), then as the span
        // ground uses it, slopes from the ground's orientation (the renders are rectified already:
        // the left camera's frame is the rectified one) and the failing tiles dropped.
        let up_rect = ls.world_from_cam[0].transpose() * Vector3::z();
        let (cx_px, cy_px) = rig.principal_point_rect();
        let shaped = PlaneRefineOptions {
            shape: Some(GroundShape {
                normal_rect: [up_rect.x, up_rect.y, up_rect.z],
                cx_px,
                cy_px,
                f_px: rig.focal_px(),
            }),
            drop_failed: true,
        };
        for (label, opt, iqr_max, within_min) in [
            ("slopes fitted", PlaneRefineOptions::default(), 0.4, 0.85),
            ("slopes from the ground's orientation", shaped, 0.25, 0.95),
        ] {
            let mut refined = crop.clone();
            let st = refine_ground_planes(&lg, &rg, &mut refined, |_, _| false, opt).unwrap();
            let (n, [q25, med, q75], mean, within) = errors(&refined);
            eprintln!(
                "t = {t} s: plane-refined, {label} ({} of {} tiles kept): {n} terrain pixels, error \
                 median {med:+.3} px, quartiles {q25:+.3} / {q75:+.3}, mean {mean:+.3}, within \
                 ±0.5 px {:.0} %",
                st.accepted,
                st.tried,
                100.0 * within
            );
            assert!(n > 5000, "t = {t}, {label}: {n} refined terrain pixels");
            assert!(
                med.abs() < 0.05,
                "t = {t}, {label}: refined median error {med} px"
            );
            assert!(
                q75 - q25 < iqr_max,
                "t = {t}, {label}: refined quartiles {q25} / {q75} px"
            );
            assert!(
                within > within_min,
                "t = {t}, {label}: refined {within} within ±0.5 px"
            );
        }
    }
}
