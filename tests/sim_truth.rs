//! Ground-truth boxes are tight on the rendered insulators; clearance and catenary truth are consistent.

mod sim_common;

use linescout::sim::render::render;
use linescout::sim::truth::{insulators_in_frame, static_truth, InsulatorGeometry};
use linescout::sim::Simulation;

#[test]
fn ground_truth_boxes_are_tight_on_rendered_insulators() {
    let sim = Simulation::load(&sim_common::demo_scene(), 0.2, None).unwrap();
    let geom = InsulatorGeometry::new(&sim.world);
    let views = sim_common::close_views(&sim, 60.0);
    assert!(views.len() >= 3, "too few close views: {}", views.len());
    let mut times: Vec<f64> = views.iter().map(|v| v.0).collect();
    times.dedup();
    let picks: Vec<f64> = (0..8).map(|k| times[k * (times.len() - 1) / 7]).collect();
    let mut compared = 0;
    for t in picks {
        let (ls, _) = sim.shots(t, 9);
        let img = render(&sim.world, &ls);
        let w = img.width as usize;
        for f in insulators_in_frame(&sim.world, &geom, &sim.rig, &ls, &img) {
            if f.visible_fraction < 0.999 || f.in_image_fraction < 1.0 || f.visible_px < 50 {
                continue;
            }
            let obj = sim.world.insulator_obj[f.id];
            let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
            for (i, id) in img.ids.iter().enumerate() {
                if *id == obj {
                    let (x, y) = (i % w, i / w);
                    x0 = x0.min(x);
                    y0 = y0.min(y);
                    x1 = x1.max(x);
                    y1 = y1.max(y);
                }
            }
            // Rendered mask pixels are centre samples: the true outline lies within one pixel of them.
            let mask = [
                x0 as f64 - 0.5,
                y0 as f64 - 0.5,
                x1 as f64 + 0.5,
                y1 as f64 + 0.5,
            ];
            for k in 0..4 {
                let d = (mask[k] - f.bbox_px[k]).abs();
                assert!(
                    d <= 1.0,
                    "t {t} string {} side {k}: truth {:?} vs rendered {:?}",
                    f.id,
                    f.bbox_px,
                    mask
                );
            }
            compared += 1;
        }
    }
    assert!(
        compared >= 3,
        "only {compared} fully visible strings compared"
    );
}

#[test]
fn clearance_and_sag_truth_are_consistent() {
    let sim = Simulation::load(&sim_common::demo_scene(), 0.1, None).unwrap();
    let (towers, insulators, trees, spans) = static_truth(&sim.world);
    assert_eq!(towers.len(), 4);
    assert!(insulators.len() >= 24);
    assert!(trees.len() >= 12);
    let sag = sim.world.cfg.line.sag_m;
    for s in &spans {
        // Lowest point sits about one sag below the lower attachment points.
        let lower = sim
            .world
            .insulators
            .iter()
            .filter(|i| (i.tower == s.from_tower || i.tower == s.to_tower) && i.position % 3 == 2)
            .map(|i| i.bottom_enu[2])
            .fold(f64::INFINITY, f64::min);
        let drop = lower - s.lowest_point.point_enu[2];
        assert!(
            drop > 0.5 * sag && drop < 1.5 * sag,
            "span {} drop {drop} for sag {sag}",
            s.id
        );
        // The clearance is a real distance: no conductor sample is closer to the named tree.
        if let (Some(tree), Some(phase)) = (s.clearance.tree, s.clearance.phase) {
            let c = sim
                .world
                .conductors
                .iter()
                .find(|c| c.span == s.id && c.phase == phase)
                .unwrap();
            let crown = &sim.world.trees[tree].crown;
            for p in &c.points {
                let d = crown
                    .iter()
                    .map(|sh| sh.distance(p))
                    .fold(f64::INFINITY, f64::min)
                    - c.radius_m;
                assert!(d >= s.clearance.min_distance_m - 1e-9);
            }
        }
        assert_eq!(
            s.clearance.violated,
            s.clearance.min_distance_m < s.clearance.required_m
        );
    }
    assert!(
        spans.iter().any(|s| s.clearance.violated),
        "the demo scene must have a clearance violation"
    );
    assert!(spans.iter().any(|s| !s.clearance.violated));
    // Each tree's own least distance to any conductor: the span's clearance tree has its span's
    // minimum (or a nearer conductor of another span), every violating tree is inside the requirement,
    // and the conductor point it names is that far from the crown.
    for s in &spans {
        let req = s.clearance.required_m;
        if let Some(tree) = s.clearance.tree {
            let d = trees[tree].min_distance_to_conductor_m.unwrap();
            assert!(d <= s.clearance.min_distance_m + 1e-9, "tree {tree}: {d}");
        }
        for &v in &s.clearance.violating_trees {
            assert!(
                trees[v].min_distance_to_conductor_m.unwrap() < req,
                "tree {v}"
            );
        }
    }
    for t in &trees {
        let (Some(d), Some(q)) = (t.min_distance_to_conductor_m, t.closest_conductor_enu) else {
            panic!("tree {} without a conductor distance", t.id);
        };
        let q = nalgebra::Point3::from(q);
        let r = sim
            .world
            .conductors
            .iter()
            .map(|c| c.radius_m)
            .fold(0.0f64, f64::max);
        let to_crown = sim.world.trees[t.id]
            .crown
            .iter()
            .map(|sh| sh.distance(&q))
            .fold(f64::INFINITY, f64::min);
        assert!(
            (to_crown - r - d).abs() < 0.05,
            "tree {}: {to_crown} vs {d}",
            t.id
        );
    }
    // Tree tops are height above the ground at the trunk.
    for t in &trees {
        assert!(
            (t.top.alt_m - t.ground_alt_m - t.height_m).abs() < 0.02,
            "tree {}",
            t.id
        );
    }
}

#[test]
fn flights_keep_clear_of_towers_conductors_and_trees() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    for scene in ["assets/scenes/demo.toml", "assets/scenes/full_line.toml"] {
        let sim = Simulation::load(&root.join(scene), 0.05, None).unwrap();
        let mut t = 0.0;
        let mut closest = f64::INFINITY;
        let mut worst = (0.0, 0);
        while t < sim.flight.duration_s {
            let p = sim.flight.pose(t).pos_enu;
            for prim in &sim.world.bvh.prims {
                let d = prim.shape.distance(&p);
                if d < closest {
                    closest = d;
                    worst = (t, prim.obj);
                }
            }
            t += 0.5;
        }
        // 12 m stand-off from the strings; nothing on the way may come closer than 5 m.
        assert!(
            closest > 5.0,
            "{scene}: the UAV passes {closest:.2} m from {:?} at t = {} s",
            sim.world.objects[worst.1 as usize],
            worst.0
        );
    }
}

/// The line file a recording carries gives each tower's conductor attachment points: the k-th phase of
/// tower i is where span i's conductor k starts, and of tower i + 1 where it ends (to the rendered
/// polyline's first and last points, whose axis hangs the conductor's radius, 1.35 cm, below the string
/// bottom).
#[test]
fn the_line_files_phases_are_where_the_conductors_hang() {
    let sim = Simulation::load(&sim_common::demo_scene(), 0.2, None).unwrap();
    let (towers, _, _, _) = static_truth(&sim.world);
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("line.toml");
    std::fs::write(&p, linescout::sim::sim_line_file(&sim.world, &towers)).unwrap();
    let line = linescout::report::line::LineFile::load(&p).unwrap();
    let w = &sim.world;
    let at = |i: usize, k: usize| {
        let ph = line.tower_phases(i)[k];
        w.towers[i] + w.line_right * ph.offset_m + nalgebra::Vector3::z() * ph.attach_height_m
    };
    assert_eq!(line.tower_phases(0).len(), 6);
    let mut checked = 0;
    for c in &w.conductors {
        let (a, b) = (c.points[0], *c.points.last().unwrap());
        assert!(
            (at(c.span, c.phase) - a).norm() < 0.02,
            "span {} phase {}",
            c.span,
            c.phase
        );
        assert!(
            (at(c.span + 1, c.phase) - b).norm() < 0.02,
            "span {} phase {}",
            c.span,
            c.phase
        );
        checked += 1;
    }
    assert_eq!(checked, 6 * (w.towers.len() - 1));
}
