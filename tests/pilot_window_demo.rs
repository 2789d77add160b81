//! The pilot window under Xvfb (screenshot compared for content with the composed frame, keys M and Q),
//! and `linescout demo` end to end headless with the telemetry over UDP.
//!
//! Needs Xvfb (xvfb), `import` (imagemagick), xdotool and the GL drivers (libgl1-mesa-dri): the test fails
//! naming what is missing rather than passing without them.

#[path = "sim_common/mod.rs"]
mod sim_common;

use linescout::journal::{self, Record};
use linescout::sim::{record, RecordOptions};
use opencv::core::{self, Mat, Point, Rect, Vec3b};
use opencv::imgcodecs;
use opencv::imgproc;
use opencv::prelude::*;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_linescout")
}

/// Ten pairs of the demo flight at the demo's scale (0.4), recorded once for this test binary.
fn flight() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir =
            std::env::temp_dir().join(format!("linescout-window-test-{}", std::process::id()));
        let out = dir.join("flight");
        record(&RecordOptions {
            scene: sim_common::demo_scene(),
            out: out.clone(),
            scale: 0.4,
            frames: Some(10),
            seed: None,
        })
        .expect("record the test flight");
        out
    })
}

fn need(tool: &str, package: &str) {
    let ok = Command::new("sh")
        .arg("-c")
        .arg(format!("command -v {tool}"))
        .stdout(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "`{tool}` is missing: install the Debian package {package} (the Makefile's setup does)"
    );
}

struct Xvfb {
    child: Child,
    display: String,
}

impl Xvfb {
    fn start() -> Self {
        need("Xvfb", "xvfb");
        need("import", "imagemagick");
        need("xdotool", "xdotool");
        // A display number no other test run uses.
        for n in (100 + std::process::id() % 400)..(140 + std::process::id() % 400) {
            if Path::new(&format!("/tmp/.X11-unix/X{n}")).exists() {
                continue;
            }
            let child = Command::new("Xvfb")
                .args([
                    &format!(":{n}"),
                    "-screen",
                    "0",
                    "1280x1024x24",
                    "-nolisten",
                    "tcp",
                ])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .expect("start Xvfb");
            let t = Instant::now();
            while t.elapsed() < Duration::from_secs(10) {
                if Path::new(&format!("/tmp/.X11-unix/X{n}")).exists() {
                    return Self {
                        child,
                        display: format!(":{n}"),
                    };
                }
                std::thread::sleep(Duration::from_millis(100));
            }
            let mut c = child;
            let _ = c.kill();
        }
        panic!("could not start Xvfb on any display");
    }
}

impl Drop for Xvfb {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("run linescout");
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Pixels of the box colours (green: located, orange: not) in the left-view area of a composed frame.
fn box_pixels(img: &Mat) -> Vec<(i32, i32, Vec3b)> {
    let mut v = Vec::new();
    for y in 0..620 {
        for x in 0..960 {
            let p = *img.at_2d::<Vec3b>(y, x).unwrap();
            if p == Vec3b::from([0, 255, 0]) || p == Vec3b::from([0, 165, 255]) {
                v.push((x, y, p));
            }
        }
    }
    v
}

/// Where `frame` lies in `shot` (top-left), and the mean absolute difference there.
fn locate(shot: &Mat, frame: &Mat) -> (Point, f64) {
    let mut res = Mat::default();
    imgproc::match_template_def(shot, frame, &mut res, imgproc::TM_SQDIFF).unwrap();
    let mut lo = 0.0;
    let mut at = Point::default();
    core::min_max_loc(
        &res,
        Some(&mut lo),
        None,
        Some(&mut at),
        None,
        &core::no_array(),
    )
    .unwrap();
    let roi = Mat::roi(shot, Rect::new(at.x, at.y, frame.cols(), frame.rows())).unwrap();
    let mut diff = Mat::default();
    core::absdiff(&roi, frame, &mut diff).unwrap();
    let m = core::mean_def(&diff).unwrap();
    (at, (m[0] + m[1] + m[2]) / 3.0)
}

#[test]
fn window_shows_the_composed_frame_and_takes_marks_and_quit() {
    let x = Xvfb::start();
    let tmp = tempfile::tempdir().unwrap();
    let src = flight();

    // 1. Headless replay: find a frame where the detector drew a box.
    let probe = tmp.path().join("probe");
    run_ok(Command::new(bin()).args([
        "replay",
        src.to_str().unwrap(),
        "--out",
        probe.to_str().unwrap(),
        "--fast",
        "--png",
        "--headless",
    ]));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("manifest.json")).unwrap()).unwrap();
    let frames = manifest["frames"].as_array().unwrap().clone();
    let with_box = frames
        .iter()
        .find(|f| {
            let p = probe.join(format!("overlay/{:06}.png", f["index"].as_u64().unwrap()));
            let img = imgcodecs::imread(p.to_str().unwrap(), imgcodecs::IMREAD_COLOR).unwrap();
            !img.empty() && box_pixels(&img).len() >= 40
        })
        .expect(
            "no frame of the test flight has an insulator box: the window's box check needs one",
        )
        .clone();

    // 2. A one-pair flight of that frame, replayed with the window (held open on it).
    let one = tmp.path().join("one");
    std::fs::create_dir_all(&one).unwrap();
    for entry in std::fs::read_dir(src).unwrap() {
        let e = entry.unwrap();
        let name = e.file_name();
        if name != "manifest.json" {
            std::os::unix::fs::symlink(e.path(), one.join(&name)).unwrap();
        }
    }
    let mut m1 = manifest.clone();
    m1["frames"] = serde_json::Value::Array(vec![with_box.clone()]);
    std::fs::write(one.join("manifest.json"), m1.to_string()).unwrap();
    let run = tmp.path().join("run");
    let log = std::fs::File::create(tmp.path().join("window.log")).unwrap();
    let mut child = Command::new(bin())
        .args([
            "replay",
            one.to_str().unwrap(),
            "--out",
            run.to_str().unwrap(),
            "--fast",
            "--png",
            "--hold",
        ])
        .env("DISPLAY", &x.display)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    let idx = with_box["index"].as_u64().unwrap();
    let composed_path = run.join(format!("overlay/{idx:06}.png"));
    let shot_path = tmp.path().join("shot.png");
    let t = Instant::now();
    let mut best = (Point::default(), f64::MAX);
    let mut composed = Mat::default();
    let mut shot = Mat::default();
    while t.elapsed() < Duration::from_secs(60) {
        if let Ok(Some(_)) = child.try_wait() {
            panic!(
                "the window process exited early: {}",
                std::fs::read_to_string(tmp.path().join("window.log")).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(500));
        if !run.join("report/report.html").exists() || !composed_path.exists() {
            continue;
        }
        composed =
            imgcodecs::imread(composed_path.to_str().unwrap(), imgcodecs::IMREAD_COLOR).unwrap();
        let ok = Command::new("import")
            .args(["-display", &x.display, "-window", "root"])
            .arg(&shot_path)
            .status()
            .is_ok_and(|s| s.success());
        if !ok {
            continue;
        }
        shot = imgcodecs::imread(shot_path.to_str().unwrap(), imgcodecs::IMREAD_COLOR).unwrap();
        if shot.empty() || shot.cols() < composed.cols() || shot.rows() < composed.rows() {
            continue;
        }
        best = locate(&shot, &composed);
        if best.1 < 3.0 {
            break;
        }
    }
    let (at, mad) = best;
    assert!(
        mad < 3.0,
        "the window does not show the composed frame (best match at {at:?}, mean abs diff {mad:.1}); \
         screenshot {}, log: {}",
        shot_path.display(),
        std::fs::read_to_string(tmp.path().join("window.log")).unwrap_or_default()
    );
    // Boxes: the composed frame's box pixels have the box colour on screen, where the frame has them.
    let boxes = box_pixels(&composed);
    let on_screen = boxes
        .iter()
        .filter(|(x, y, c)| {
            let s = *shot.at_2d::<Vec3b>(y + at.y, x + at.x).unwrap();
            (0..3).all(|k| (s[k] as i32 - c[k] as i32).abs() <= 40)
        })
        .count();
    assert!(
        on_screen as f64 >= 0.9 * boxes.len() as f64,
        "{on_screen} of {} box pixels have the box colour on screen",
        boxes.len()
    );
    // HUD strip (bottom 100 rows): its text is where the composed frame has it.
    let hud = Rect::new(0, 620, 1280, 100);
    let text_px: Vec<(i32, i32)> = (hud.y..hud.y + hud.height)
        .flat_map(|y| (0..1280).map(move |x| (x, y)))
        .filter(|&(x, y)| {
            let p = composed.at_2d::<Vec3b>(y, x).unwrap();
            p[0] > 200 && p[1] > 200 && p[2] > 200
        })
        .collect();
    assert!(text_px.len() > 300, "the composed HUD strip has no text");
    let text_on_screen = text_px
        .iter()
        .filter(|&&(x, y)| {
            let s = shot.at_2d::<Vec3b>(y + at.y, x + at.x).unwrap();
            s[0] > 160 && s[1] > 160 && s[2] > 160
        })
        .count();
    assert!(
        text_on_screen as f64 >= 0.9 * text_px.len() as f64,
        "HUD text: {text_on_screen} of {} pixels bright on screen",
        text_px.len()
    );

    // 3. Keys: M marks the shown frame, Q quits cleanly (the run is over: the window closes).
    let key = |k: &str| {
        let ok = Command::new("xdotool")
            .args([
                "search",
                "--name",
                "linescout replay",
                "windowactivate",
                "--sync",
                "key",
                k,
            ])
            .env("DISPLAY", &x.display)
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "xdotool could not send {k} to the window");
    };
    key("m");
    let t = Instant::now();
    let mut marks = Vec::new();
    while t.elapsed() < Duration::from_secs(20) && marks.is_empty() {
        std::thread::sleep(Duration::from_millis(300));
        if let Ok(c) = journal::read(&run) {
            marks = c
                .records
                .iter()
                .filter_map(|r| match r {
                    Record::Mark {
                        evidence, lat_deg, ..
                    } => Some((evidence.clone(), *lat_deg)),
                    _ => None,
                })
                .collect();
        }
    }
    assert_eq!(marks.len(), 1, "one operator mark in the journal");
    let (ev, lat) = &marks[0];
    assert!(
        lat.is_some(),
        "the mark carries the pose at the shown frame"
    );
    let ev = run.join(ev.as_ref().expect("the mark has the frame as evidence"));
    let jpeg = std::fs::read(&ev).unwrap();
    assert!(
        linescout::journal::exif::read_gps(&jpeg).is_some(),
        "GPS EXIF in the mark's frame"
    );
    key("q");
    let t = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "Q did not close the window"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(status.success(), "linescout replay exited with {status}");
}

#[test]
fn demo_runs_headless_with_telemetry_over_udp() {
    let tmp = tempfile::tempdir().unwrap();
    let src = flight();
    let run = tmp.path().join("demo-run");
    let out = run_ok(
        Command::new(bin())
            .args([
                "demo",
                "--flight-out",
                src.to_str().unwrap(),
                "--scale",
                "0.4",
                "--speed",
                "20",
                "--run-out",
                run.to_str().unwrap(),
                "--headless",
                "--json",
            ])
            .env_remove("DISPLAY"),
    );
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("one JSON object on stdout");
    let sent = v["vehicle"]["frames_sent"].as_u64().unwrap();
    let in_tlog = v["vehicle"]["frames_in_tlog"].as_u64().unwrap();
    let tele = &v["telemetry"];
    let received = tele["messages"]
        .as_object()
        .expect("the onboard node's message counters")
        .values()
        .map(|c| c.as_u64().unwrap())
        .sum::<u64>();
    eprintln!(
        "demo: sent {sent} of {in_tlog}, received {received}, summary {}",
        v["summary"]
    );
    assert!(
        sent > 0 && sent as f64 >= 0.9 * in_tlog as f64,
        "vehicle sent {sent} of {in_tlog}"
    );
    assert!(
        received as f64 >= 0.99 * sent as f64,
        "the onboard node received {received} of {sent} frames over UDP"
    );
    assert!(
        tele["heartbeats_sent"].as_u64().unwrap() > 0,
        "onboard heartbeats go back to the vehicle"
    );
    // What came over UDP was recorded, and it is what the poses came from.
    let (rec, _) = linescout::telemetry::tlog::read_tlog(&run.join("received.tlog")).unwrap();
    assert_eq!(rec.len() as u64, tele["recorded"].as_u64().unwrap());
    let s = &v["summary"];
    assert_eq!(
        s["processed"].as_u64(),
        Some(10),
        "every pair processed: {s}"
    );
    assert_eq!(
        s["alarms"].as_u64(),
        Some(0),
        "no 'no pose' alarm: every frame got its pose from the UDP telemetry: {s}"
    );
    assert!(
        s["landing_t_us"].as_u64().is_some(),
        "the landing came over the link"
    );
    let c = journal::read(&run).unwrap();
    let end = c.records.iter().rev().find_map(|r| match r {
        Record::FlightEnd { reason, .. } => Some(reason.clone()),
        _ => None,
    });
    assert_eq!(
        end.as_deref(),
        Some("landed"),
        "the report is written at the landing"
    );
    assert!(run.join("report/report.html").exists());
    // Positions from the live link: the findings lie near the true strings.
    let gt: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("ground_truth.json")).unwrap())
            .unwrap();
    let truth: Vec<(f64, f64, f64)> = gt["insulators"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| {
            let c = &i["centre"];
            (
                c["lat_deg"].as_f64().unwrap(),
                c["lon_deg"].as_f64().unwrap(),
                c["alt_m"].as_f64().unwrap(),
            )
        })
        .collect();
    assert!(
        !c.findings.list.is_empty(),
        "the detector located nothing in the demo pairs (it did in the headless replay of the same flight)"
    );
    for f in &c.findings.list {
        let (mlat, mlon) = linescout::journal::metres_per_degree(f.lat_deg);
        let (dh, dv) = truth
            .iter()
            .map(|&(la, lo, al)| {
                (
                    ((f.lat_deg - la) * mlat).hypot((f.lon_deg - lo) * mlon),
                    (f.alt_m - al).abs(),
                )
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .unwrap();
        eprintln!(
            "{}: {dh:.2} m horizontally, {dv:.2} m vertically from the nearest true string",
            f.id
        );
        assert!(
            dh < 3.0 && dv < 3.0,
            "{} located {dh:.2} m / {dv:.2} m from the nearest true string: poses from the UDP link are off",
            f.id
        );
    }
}
