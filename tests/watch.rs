//! The tower watch: schedule, journal, alarms POSTed to a local HTTP receiver, the outbox when it is down,
//! and the conductor stage on a synthetic pair seen by the field-calibrated rig.

use linescout::capture::{FlightFolder, Pace, StereoFrame};
use linescout::fieldcal::{
    run_field_calibration, simulate_poles, write_tower_pairs, FieldCalOptions, PoleSim,
    PoleSimTruth,
};
use linescout::journal::{self, FindingKind, Record, Severity};
use linescout::watch::{
    Delivery, GroundSighting, LineStage, LineStageConfig, Outbox, StageAlarm, StageOutput,
    TowerConfig, TowerGeometry, WatchError, WatchStage, Watcher,
};
use nalgebra::Point3;
use std::io::{Read, Write};
use std::net::TcpListener;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

/// Calibrated rig + ground files from the simulated pole set-up; returns the truth for drawing scenes.
fn calibrate(dir: &Path) -> PoleSimTruth {
    let (set, truth) = simulate_poles(&PoleSim::default());
    let r = run_field_calibration(&set, &FieldCalOptions::default()).unwrap();
    r.rig.save(&dir.join("rig.yml")).unwrap();
    r.ground.save(&dir.join("ground.json")).unwrap();
    truth
}

/// A pair folder with `n` frames of the simulated tower view; a conductor from `a` to `b` when given.
fn pair_folder(
    dir: &Path,
    n: usize,
    _truth: &PoleSimTruth,
    conductor: Option<(Point3<f64>, Point3<f64>)>,
) {
    write_tower_pairs(&PoleSim::default(), dir, n, conductor).unwrap();
}

fn config(dir: &Path, url: &str) -> TowerConfig {
    let text = format!(
        r#"
[site]
name = "tower-7"
lat_deg = 47.3
lon_deg = 8.5
alt_m = 420.0
y_axis_azimuth_deg = 30.0
[camera]
rig = "rig.yml"
ground = "ground.json"
[source]
kind = "folder"
path = "pairs"
[schedule]
interval_s = 0.05
captures = 0
[output]
dir = "site"
[alarm]
url = "{url}"
timeout_s = 0.5
attempts = 2
backoff_s = 0.01
[lines]
enabled = false
"#
    );
    let p = dir.join("tower.toml");
    std::fs::write(&p, text).unwrap();
    TowerConfig::load(&p).unwrap()
}

/// Raises one alarm on frame `on`, about a sighting 3 m high — a stand-in for the vegetation stage.
struct AlarmOn {
    on: u64,
}

impl WatchStage for AlarmOn {
    fn name(&self) -> &str {
        "test-alarm"
    }
    fn process(&mut self, f: &StereoFrame, _: &TowerGeometry) -> Result<StageOutput, WatchError> {
        let mut out = StageOutput::default();
        if f.index == self.on {
            out.sightings.push(GroundSighting {
                kind: FindingKind::Vegetation,
                point_ground_m: Point3::new(2.0, 30.0, 3.0),
                sigma_h_m: 0.2,
                sigma_v_m: 0.2,
                confidence: 0.9,
                attrs: serde_json::json!({"tree_height_m": 3.0}),
            });
            out.alarms.push(StageAlarm {
                severity: Severity::Critical,
                text: "vegetation inside the clearance".into(),
                sighting: Some(0),
                attrs: serde_json::json!({"clearance_m": 1.2}),
            });
        }
        Ok(out)
    }
}

/// A minimal HTTP receiver: every request body goes to the channel, answered 200.
fn receiver(listener: TcpListener) -> mpsc::Receiver<(String, Vec<u8>)> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for conn in listener.incoming() {
            let Ok(mut s) = conn else { return };
            let mut buf = Vec::new();
            let mut chunk = [0u8; 65536];
            let (head, body) = loop {
                let n = s.read(&mut chunk).unwrap_or(0);
                if n == 0 {
                    return;
                }
                buf.extend_from_slice(&chunk[..n]);
                if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
                    let head = String::from_utf8_lossy(&buf[..i]).to_string();
                    let len: usize = head
                        .lines()
                        .find_map(|l| {
                            l.to_ascii_lowercase()
                                .strip_prefix("content-length:")
                                .map(|v| v.trim().parse().unwrap())
                        })
                        .unwrap();
                    while buf.len() < i + 4 + len {
                        let n = s.read(&mut chunk).unwrap_or(0);
                        if n == 0 {
                            break;
                        }
                        buf.extend_from_slice(&chunk[..n]);
                    }
                    break (head, buf[i + 4..].to_vec());
                }
            };
            let _ =
                s.write_all(b"HTTP/1.1 200 OK\r\nContent-Length: 0\r\nConnection: close\r\n\r\n");
            if tx.send((head, body)).is_err() {
                return;
            }
        }
    });
    rx
}

fn count(dir: &Path, ext: &str) -> usize {
    std::fs::read_dir(dir)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == ext)
        })
        .count()
}

#[test]
fn alarm_is_posted_with_its_evidence_and_journalled() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let truth = calibrate(d);
    pair_folder(&d.join("pairs"), 3, &truth, None);
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/alarms", listener.local_addr().unwrap());
    let rx = receiver(listener);
    let cfg = config(d, &url);
    let mut src = FlightFolder::open(&d.join("pairs"), Pace::Fast).unwrap();
    let mut w = Watcher::new(cfg, vec![Box::new(AlarmOn { on: 1 })]).unwrap();
    let t0 = std::time::Instant::now();
    let sum = w.run(&mut src, Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!(
        (
            sum.captures,
            sum.alarms,
            sum.alarms_delivered,
            sum.alarms_waiting
        ),
        (3, 1, 1, 0),
        "{sum:?}"
    );
    // The schedule: three captures 50 ms apart.
    assert!(t0.elapsed() >= Duration::from_millis(100));

    let (head, body) = rx
        .recv_timeout(Duration::from_secs(5))
        .expect("the centre got the alarm");
    assert!(head.starts_with("POST /alarms HTTP/1.1"), "{head}");
    assert!(head.contains("multipart/form-data; boundary="), "{head}");
    let text = String::from_utf8_lossy(&body);
    assert!(
        text.contains("name=\"alarm\"") && text.contains("vegetation inside the clearance"),
        "alarm JSON part"
    );
    assert!(
        text.contains("name=\"evidence\"") && text.contains("image/jpeg"),
        "evidence part"
    );
    assert!(
        body.windows(3).any(|w| w == [0xFF, 0xD8, 0xFF]),
        "a JPEG in the body"
    );
    // The alarm JSON part parses and is located on the site.
    let start = text.find('{').unwrap();
    let end = text[start..].find("\r\n--").unwrap() + start;
    let rec: serde_json::Value = serde_json::from_str(&text[start..end]).unwrap();
    assert_eq!(rec["frame"], 1);
    assert_eq!(rec["site"], "tower-7");
    assert!((rec["lat_deg"].as_f64().unwrap() - 47.3).abs() < 0.001);
    assert!(
        (rec["alt_m"].as_f64().unwrap() - 423.0).abs() < 0.01,
        "site alt + 3 m: {}",
        rec["alt_m"]
    );

    let site = d.join("site");
    assert_eq!(
        count(&site.join("outbox"), "json"),
        0,
        "delivered alarms leave the outbox"
    );
    assert_eq!(count(&site.join("outbox/sent"), "json"), 1);
    assert_eq!(count(&site.join("outbox/sent"), "jpg"), 1);
    let j = journal::read(&site).unwrap();
    assert!(j.records.iter().any(|r| matches!(r, Record::Alarm { severity: Severity::Critical, text, finding_id: Some(_), .. } if text.contains("tower-7"))));
    assert_eq!(j.findings.list.len(), 1);
    assert!(site.join("report").exists(), "report written");
}

#[test]
fn centre_down_keeps_the_alarm_in_the_outbox_until_it_is_back() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let truth = calibrate(d);
    pair_folder(&d.join("pairs"), 2, &truth, None);
    // A port with nobody listening.
    let addr = {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap()
    };
    let url = format!("http://{addr}/alarms");
    let cfg = config(d, &url);
    let mut src = FlightFolder::open(&d.join("pairs"), Pace::Fast).unwrap();
    let mut w = Watcher::new(cfg, vec![Box::new(AlarmOn { on: 0 })]).unwrap();
    let sum = w.run(&mut src, Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!(
        (sum.alarms, sum.alarms_delivered, sum.alarms_waiting),
        (1, 0, 1),
        "{sum:?}"
    );
    let outbox = d.join("site/outbox");
    assert_eq!(count(&outbox, "json"), 1);
    assert_eq!(count(&outbox, "jpg"), 1);
    drop(w);

    // The centre comes back on the same address: the next flush delivers.
    let rx = receiver(TcpListener::bind(addr).unwrap());
    let ob = Outbox::open(
        &outbox,
        Some(Delivery {
            url,
            timeout: Duration::from_secs(2),
            attempts: 2,
            backoff: Duration::from_millis(10),
        }),
    )
    .unwrap();
    let rep = ob.flush();
    assert_eq!((rep.delivered, rep.waiting), (1, 0), "{rep:?}");
    let (_, body) = rx.recv_timeout(Duration::from_secs(5)).unwrap();
    assert!(body.windows(3).any(|w| w == [0xFF, 0xD8, 0xFF]));
    assert_eq!(count(&outbox, "json"), 0);
    assert_eq!(count(&outbox.join("sent"), "json"), 1);
}

#[test]
fn bad_config_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("tower.toml");
    std::fs::write(&p, "[site]\nname = 1\n").unwrap();
    let e = TowerConfig::load(&p).unwrap_err().to_string();
    assert!(
        e.contains("tower.toml") && e.contains("tower.example.toml"),
        "{e}"
    );
    // The shipped example parses.
    let ex = Path::new(env!("CARGO_MANIFEST_DIR")).join("tower.example.toml");
    TowerConfig::load(&ex).unwrap();
}

#[test]
fn conductor_stage_measures_the_lowest_point_in_the_ground_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let truth = calibrate(d);
    // A conductor rising away from the tower, 9 m high at its far end, 5 m at its near end (it must cross
    // the image rows at more than 10°: epipolar matching is blind along the rows).
    let (b, a) = (Point3::new(-2.0, 26.0, 5.0), Point3::new(3.0, 46.0, 9.0));
    pair_folder(&d.join("pairs"), 1, &truth, Some((a, b)));
    let cfg = config(d, "");
    let rig = linescout::stereo::StereoRig::load(&d.join("rig.yml")).unwrap();
    let ground = linescout::fieldcal::GroundTransform::load(&d.join("ground.json")).unwrap();
    let geo = TowerGeometry::new(rig, ground, &cfg.site).unwrap();
    let mut src = FlightFolder::open(&d.join("pairs"), Pace::Fast).unwrap();
    let linescout::capture::Next::Frame(f) = linescout::capture::StereoSource::next(&mut src)
    else {
        panic!("no frame")
    };
    let mut stage = LineStage::new(LineStageConfig::default());
    let out = stage.process(&f, &geo).unwrap();
    assert!(
        !out.sightings.is_empty(),
        "the conductor is found and triangulated"
    );
    let s = &out.sightings[0];
    eprintln!("lowest point {:?}", s.point_ground_m);
    // The drawn end points may be cut by a few pixels; the lowest point is near the near end.
    assert!(
        (s.point_ground_m.z - b.z).abs() < 0.6,
        "lowest {:?} vs {b:?}",
        s.point_ground_m
    );
    assert!(
        (s.point_ground_m - b).norm() < 2.0,
        "lowest {:?} vs {b:?}",
        s.point_ground_m
    );
    assert_eq!(out.alarms.len(), 1, "5 m is below the 8 m default limit");
}

/// Tree box of the drawn tree: its crown sphere and base projected through the calibrated rig, rectified.
struct DrawnTreeBox {
    rect_px: [f64; 4],
}

impl linescout::vegetation::TreeBoxSource for DrawnTreeBox {
    fn boxes(
        &mut self,
        _: u64,
        _: u64,
        _: &opencv::core::Mat,
    ) -> Result<Vec<linescout::vegetation::TreeBox>, linescout::vegetation::VegetationError> {
        Ok(vec![linescout::vegetation::TreeBox {
            rect_px: self.rect_px,
            score: 1.0,
            truth_id: Some(0),
        }])
    }
    fn label(&self) -> String {
        "drawn (test)".into()
    }
    fn is_oracle(&self) -> bool {
        true
    }
}

/// Paint a textured crown (sphere `c`, radius `r`) and trunk into the recorded pairs with the true cameras:
/// the same 3-D texture points in both views, far to near, so that features match at the true depth.
fn paint_tree(dir: &Path, c: Point3<f64>, r: f64, base: Point3<f64>) {
    use opencv::core::{Point, Scalar};
    use opencv::prelude::*;
    use opencv::{imgcodecs, imgproc};
    use rand::{Rng, SeedableRng};
    let (_, truth) = linescout::fieldcal::simulate_poles(&PoleSim::default());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    // Texture: points on the sphere with a grey value and a size (m).
    let tex: Vec<(Point3<f64>, f64, f64)> = (0..3000)
        .map(|_| {
            let z: f64 = rng.gen_range(-1.0..1.0);
            let a: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
            let s = (1.0 - z * z).sqrt();
            let p = c + nalgebra::Vector3::new(s * a.cos(), s * a.sin(), z) * r;
            (p, rng.gen_range(10.0..120.0), rng.gen_range(0.08..0.25))
        })
        .collect();
    let names: Vec<String> = std::fs::read_dir(dir.join("left"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    for (sub, iso, cam) in [
        ("left", truth.ground_from_left_cam, &truth.left),
        ("right", truth.ground_from_right_cam, &truth.right),
    ] {
        let cam_from_ground = iso.inverse();
        let eye = iso * Point3::origin();
        let mut vis: Vec<&(Point3<f64>, f64, f64)> = tex
            .iter()
            .filter(|(p, _, _)| (p - c).dot(&(eye - p)) > 0.0)
            .collect();
        vis.sort_by(|a, b| (b.0 - eye).norm().total_cmp(&(a.0 - eye).norm()));
        for n in &names {
            let path = dir.join(sub).join(n);
            let mut img =
                imgcodecs::imread(path.to_str().unwrap(), imgcodecs::IMREAD_COLOR).unwrap();
            let px = |p: &Point3<f64>| cam.project(&(cam_from_ground * p));
            if let (Some(a), Some(b)) = (px(&base), px(&(c - nalgebra::Vector3::z() * r))) {
                imgproc::line(
                    &mut img,
                    Point::new(a.x as i32, a.y as i32),
                    Point::new(b.x as i32, b.y as i32),
                    Scalar::all(60.0),
                    5,
                    imgproc::LINE_AA,
                    0,
                )
                .unwrap();
            }
            for (p, g, size) in &vis {
                let Some(q) = px(p) else { continue };
                let depth = (cam_from_ground * p).z;
                let rad = (size * cam.fx() / depth).max(1.5);
                imgproc::circle(
                    &mut img,
                    Point::new((q.x * 8.0) as i32, (q.y * 8.0) as i32),
                    (rad * 8.0) as i32,
                    Scalar::new(*g * 0.6, *g, *g * 0.5, 0.0),
                    -1,
                    imgproc::LINE_AA,
                    3,
                )
                .unwrap();
            }
            assert!(
                imgcodecs::imwrite(path.to_str().unwrap(), &img, &opencv::core::Vector::new())
                    .unwrap()
            );
            let _ = img.rows();
        }
    }
}

/// The vegetation stage in the watch: on the field-calibrated rig, the conductor's span curve and a tree
/// under it are measured in the ground frame; the tree's clearance violation is journalled and alarmed.
#[test]
fn vegetation_stage_measures_a_tree_under_the_conductor_and_alarms() {
    use linescout::watch::{VegStageConfig, VegWatchStage};
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let truth = calibrate(d);
    let (b, a) = (Point3::new(-2.0, 26.0, 5.0), Point3::new(3.0, 46.0, 9.0));
    pair_folder(&d.join("pairs"), 3, &truth, Some((a, b)));
    // A 4.5 m tree under the conductor's middle (7 m there): 2.5 m clearance, inside 1.22 + 3.0 m.
    let (c, r, base) = (
        Point3::new(0.5, 36.0, 2.5),
        2.0,
        Point3::new(0.5, 36.0, 0.0),
    );
    paint_tree(&d.join("pairs"), c, r, base);
    let cfg = config(d, "");
    let geo = TowerGeometry::load(&cfg).unwrap();
    // The box: the crown and base projected through the calibrated rig, rectified.
    let ground_from_left = {
        let g = &geo.ground;
        let m = nalgebra::Matrix3::from_fn(|i, j| g.rotation[i][j]);
        (m, nalgebra::Vector3::from(g.translation_m))
    };
    let mut bx = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
    let mut samples = vec![base];
    for k in 0..64 {
        let a = k as f64 * std::f64::consts::TAU / 64.0;
        for z in [-1.0, -0.5, 0.0, 0.5, 1.0f64] {
            let s = (1.0 - z * z).sqrt();
            samples.push(c + nalgebra::Vector3::new(s * a.cos(), s * a.sin(), z) * r);
        }
    }
    for p in samples {
        let pc = Point3::from(ground_from_left.0.transpose() * (p.coords - ground_from_left.1));
        let raw = geo.rig.project_left(&pc).unwrap();
        let q = geo.rig.rectify_left_pixel(&raw).unwrap();
        bx = [
            bx[0].min(q.x),
            bx[1].min(q.y),
            bx[2].max(q.x),
            bx[3].max(q.y),
        ];
    }
    let vcfg = VegStageConfig {
        enabled: true,
        ..Default::default()
    };
    let stage =
        VegWatchStage::with_boxes(&vcfg, &geo, Box::new(DrawnTreeBox { rect_px: bx })).unwrap();
    let mut w = Watcher::new(cfg.clone(), vec![Box::new(stage)]).unwrap();
    let mut src = FlightFolder::open(&d.join("pairs"), Pace::Fast).unwrap();
    let sum = w.run(&mut src, Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!(sum.captures, 3);
    assert_eq!(sum.stage_errors, 0);
    let recs = journal::read(&cfg.output.dir).unwrap().records;
    let sightings: Vec<&journal::Sighting> = recs
        .iter()
        .filter_map(|r| match r {
            Record::Sighting { sighting, .. } => Some(sighting),
            _ => None,
        })
        .collect();
    let tree = sightings
        .iter()
        .rev()
        .find(|s| s.kind == FindingKind::Vegetation)
        .unwrap_or_else(|| panic!("no tree sighting: {sightings:?}"));
    let h = tree.attrs["height_m"].as_f64().unwrap();
    eprintln!("tree: {}", tree.attrs);
    assert!(
        (h - 4.5).abs() < 0.6,
        "tree height {h} vs 4.5: {}",
        tree.attrs
    );
    let g = tree.attrs["ground_m"].as_array().unwrap();
    let top = Point3::new(
        g[0].as_f64().unwrap(),
        g[1].as_f64().unwrap(),
        g[2].as_f64().unwrap(),
    );
    assert!(
        (top - Point3::new(0.5, 36.0, 4.5)).norm() < 1.5,
        "top {top:?}"
    );
    let n_cond = sightings
        .iter()
        .filter(|s| s.kind == FindingKind::Conductor)
        .count();
    let d_m = tree.attrs["distance_m"]
        .as_f64()
        .unwrap_or_else(|| panic!("no clearance to a span ({n_cond} conductor sightings)"));
    assert!((d_m - 2.5).abs() < 1.0, "clearance {d_m} vs about 2.5");
    assert_eq!(tree.attrs["severity"], "critical");
    assert!(sum.alarms >= 1, "the violation raises an alarm");
    let alarm_texts: Vec<&String> = recs
        .iter()
        .filter_map(|r| match r {
            Record::Alarm { text, .. } => Some(text),
            _ => None,
        })
        .collect();
    assert!(
        alarm_texts.iter().any(|t| t.contains("VIOLATION")),
        "{alarm_texts:?}"
    );
    // The first sighting alone is not enough for the alarm: a notice asks for another look first.
    let notice = alarm_texts
        .iter()
        .position(|t| t.contains("possible violation"));
    let alarm = alarm_texts.iter().position(|t| t.contains("VIOLATION"));
    assert!(
        notice.is_some() && notice < alarm,
        "notice before the alarm: {alarm_texts:?}"
    );
    assert!(sightings.iter().any(|s| s.kind == FindingKind::Conductor));
}
