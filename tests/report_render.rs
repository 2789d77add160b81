//! The report of a short simulated flight, checked the way a reader meets it: the HTML loaded in headless
//! Chromium (screenshot not blank, no console errors, table rows counted in the DOM, every thumbnail
//! resolvable), the PDF rendered by pdftoppm (page count, A4, pages not blank, text present), GeoJSON
//! validated (RFC 7946 order, count), KML parsed; findings ordered along the line with tower/span, IDs
//! kept; the landing report of a replay; bad inputs. Needs `chromium` and `poppler-utils` (pdftoppm,
//! pdfinfo, pdftotext): the Makefile's setup installs them; a missing tool fails the test by name.

#[path = "sim_common/mod.rs"]
mod sim_common;

use linescout::journal::{
    self, Evidence, FindingKind, FlightInfo, Journal, Record, Severity, Sighting,
};
use linescout::report::{write_report, write_report_with, ReportOptions};
use linescout::sim::{record, RecordOptions};
use opencv::core::{Mat, Rect, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

const FLIGHT_T0_US: i64 = 1_781_258_400_000_000;

/// One tiny recording (5 pairs at 5 % size: tlog, line.toml, ground truth) shared by the tests here.
fn recording() -> &'static Path {
    static REC: OnceLock<PathBuf> = OnceLock::new();
    REC.get_or_init(|| {
        let dir = tempfile::Builder::new()
            .prefix("report-rec")
            .tempdir()
            .expect("temp dir")
            .keep();
        let out = dir.join("flight");
        record(&RecordOptions {
            scene: sim_common::demo_scene(),
            out: out.clone(),
            scale: 0.05,
            frames: Some(5),
            seed: Some(5),
        })
        .expect("record the test flight");
        out
    })
}

/// A copy of the recording's tlog, line.toml and a left frame in a fresh flight folder.
fn flight_folder(tmp: &Path) -> PathBuf {
    let rec = recording();
    let dir = tmp.join("flight");
    std::fs::create_dir_all(&dir).unwrap();
    for f in ["flight.tlog", "line.toml", "ground_truth.json"] {
        std::fs::copy(rec.join(f), dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    }
    dir
}

fn need(tool: &str) {
    let ok = Command::new(tool)
        .arg("--version")
        .output()
        .or_else(|_| Command::new(tool).arg("-v").output())
        .is_ok();
    assert!(
        ok,
        "`{tool}` is not installed: the report checks need it (apt-get install -y chromium poppler-utils; `make setup` does this)"
    );
}

/// A real evidence crop: a patch of a recorded frame, upscaled to thumbnail size.
fn crop_jpeg(rec: &Path, k: usize) -> Vec<u8> {
    let mut frames: Vec<PathBuf> = std::fs::read_dir(rec.join("left"))
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    frames.sort();
    let img = imgcodecs::imread_def(frames[k % frames.len()].to_str().unwrap()).unwrap();
    let (w, h) = (img.cols(), img.rows());
    let roi = Mat::roi(
        &img,
        Rect::new((k as i32 * 7) % (w / 2), h / 4, w / 3, h / 2),
    )
    .unwrap();
    let mut big = Mat::default();
    imgproc::resize(
        &roi,
        &mut big,
        opencv::core::Size::new(90, 120),
        0.0,
        0.0,
        imgproc::INTER_LINEAR,
    )
    .unwrap();
    let mut b = Vector::<u8>::new();
    imgcodecs::imencode_def(".jpg", &big, &mut b).unwrap();
    b.to_vec()
}

fn geo(v: &serde_json::Value) -> (f64, f64, f64) {
    (
        v["lat_deg"].as_f64().unwrap(),
        v["lon_deg"].as_f64().unwrap(),
        v["alt_m"].as_f64().unwrap(),
    )
}

/// A journal as the pipeline would write it, from the recording's ground truth: every insulator seen
/// twice (journal order deliberately NOT line order), each span's lowest conductor point, every tree
/// (those the simulator marks as violating are critical), alarms and quality samples.
fn journal_from_truth(dir: &Path) -> usize {
    let gt: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("ground_truth.json")).unwrap()).unwrap();
    let info = FlightInfo {
        flight: "demo-220kv <T0–T3>".into(),
        t_us: FLIGHT_T0_US,
        software: "test".into(),
        rig_file: Some("rig.yml".into()),
        ..Default::default()
    };
    let (mut j, _) = Journal::open(dir, info).unwrap();
    let mut n = 0;
    let ins = gt["insulators"].as_array().unwrap();
    // Reverse order: the report must sort along the line, not by journal order.
    for (k, i) in ins.iter().enumerate().rev() {
        let (lat, lon, alt) = geo(&i["centre"]);
        let crop = j
            .write_evidence(&format!("ins{k}"), &crop_jpeg(recording(), k), None)
            .unwrap();
        for (s, conf) in [(0.0, 0.6), (1e-6, 0.8)] {
            j.add_sighting(Sighting {
                t_us: FLIGHT_T0_US + 1_000_000 * k as i64,
                frame: k as u64,
                kind: FindingKind::Insulator,
                lat_deg: lat + s,
                lon_deg: lon,
                alt_m: alt,
                sigma_h_m: 0.3,
                sigma_v_m: 0.4,
                confidence: conf,
                attrs: serde_json::json!({"type": i["type"], "cap_count": i["cap_count"]}),
                evidence: Some(Evidence {
                    crop: Some(crop.clone()),
                    frame: None,
                }),
            })
            .unwrap();
        }
        n += 1;
    }
    for s in gt["spans"].as_array().unwrap() {
        let lp = &s["lowest_point"];
        let (lat, lon, alt) = geo(&lp["point"]);
        j.add_sighting(Sighting {
            t_us: FLIGHT_T0_US + 50_000_000,
            frame: 50,
            kind: FindingKind::Conductor,
            lat_deg: lat,
            lon_deg: lon,
            alt_m: alt,
            sigma_h_m: 0.5,
            sigma_v_m: 0.3,
            confidence: 0.9,
            attrs: serde_json::json!({"height_m": lp["height_above_ground_m"]}),
            evidence: None,
        })
        .unwrap();
        n += 1;
    }
    let mut critical = 0;
    for (k, t) in gt["trees"].as_array().unwrap().iter().enumerate() {
        let (lat, lon, alt) = geo(&t["top"]);
        let violates = k < 2;
        critical += violates as usize;
        let crop = j
            .write_evidence(&format!("veg{k}"), &crop_jpeg(recording(), k + 3), None)
            .unwrap();
        j.add_sighting(Sighting {
            t_us: FLIGHT_T0_US + 60_000_000 + k as i64,
            frame: 60,
            kind: FindingKind::Vegetation,
            lat_deg: lat,
            lon_deg: lon,
            alt_m: alt,
            sigma_h_m: 0.6,
            sigma_v_m: 0.6,
            confidence: 0.7,
            // Tree 1's clearance was taken to the far side's conductors only, and tree 3 has a phase
            // predicted nearer than measured that was not seen: the report must say both.
            attrs: serde_json::json!({"height_m": t["height_m"], "distance_m": if violates { 3.1 } else { 9.0 }, "severity": if violates { "critical" } else { "info" }, "tree_side_observed": k != 1, "unseen_phase_m": if k == 3 { Some(5.2) } else { None }}),
            evidence: Some(Evidence {
                crop: Some(crop),
                frame: None,
            }),
        })
        .unwrap();
        n += 1;
    }
    assert!(critical > 0);
    j.append(&Record::Alarm {
        t_us: FLIGHT_T0_US + 61_000_000,
        severity: Severity::Critical,
        text: "tree within clearance of span T0–T1".into(),
        finding_id: Some("VEG-0001".into()),
    })
    .unwrap();
    j.append(&Record::Alarm {
        t_us: FLIGHT_T0_US + 70_000_000,
        severity: Severity::Warning,
        text: "GPS h_acc above 0.5 m".into(),
        finding_id: None,
    })
    .unwrap();
    j.append(&Record::Mark {
        t_us: FLIGHT_T0_US + 80_000_000,
        text: "bird nest on the T2 cross-arm".into(),
        lat_deg: Some(47.398),
        lon_deg: Some(8.546),
        alt_m: Some(512.4),
        evidence: None,
    })
    .unwrap();
    for i in 0..30 {
        j.append(&Record::Quality {
            t_us: FLIGHT_T0_US + i * 5_000_000,
            gps_fix: 6,
            satellites: 17,
            h_acc_m: Some(0.02),
            link_loss: 0.0,
            dropped_frames: i as u64 / 10,
        })
        .unwrap();
    }
    n
}

fn stddev_of_png(path: &Path) -> f64 {
    let img = imgcodecs::imread(path.to_str().unwrap(), imgcodecs::IMREAD_GRAYSCALE).unwrap();
    assert!(!img.empty(), "{} does not decode", path.display());
    let (mut mean, mut sd) = (Mat::default(), Mat::default());
    opencv::core::mean_std_dev_def(&img, &mut mean, &mut sd).unwrap();
    *sd.at::<f64>(0).unwrap()
}

/// Share of non-white pixels between a page's header and footer rules (7 % and 93 % of its height).
fn ink_in_body(path: &Path) -> f64 {
    let img = imgcodecs::imread(path.to_str().unwrap(), imgcodecs::IMREAD_GRAYSCALE).unwrap();
    assert!(!img.empty(), "{} does not decode", path.display());
    let (h, w) = (img.rows(), img.cols());
    let body = Mat::roi(&img, Rect::new(0, h * 7 / 100, w, h * 86 / 100)).unwrap();
    let mut ink = Mat::default();
    opencv::core::compare(
        &body,
        &opencv::core::Scalar::all(235.0),
        &mut ink,
        opencv::core::CMP_LT,
    )
    .unwrap();
    opencv::core::count_non_zero(&ink).unwrap() as f64 / (body.rows() * body.cols()) as f64
}

/// Page count from `pdfinfo`, and its whole output.
fn pdfinfo(pdf: &Path) -> (usize, String) {
    let o = Command::new("pdfinfo")
        .arg(pdf)
        .output()
        .expect("pdfinfo (poppler-utils)");
    let info = String::from_utf8_lossy(&o.stdout).to_string();
    let pages = info
        .lines()
        .find_map(|l| l.strip_prefix("Pages:"))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("no page count in pdfinfo output: {info}"));
    (pages, info)
}

fn table_rows(dom: &str, id: &str) -> usize {
    let start = dom
        .find(&format!("<table id=\"{id}\">"))
        .unwrap_or_else(|| panic!("table #{id} not in the DOM"));
    let t = &dom[start..];
    let body = &t[t.find("<tbody>").unwrap()..t.find("</tbody>").unwrap()];
    body.matches("<tr>").count()
}

#[test]
fn report_of_a_simulated_flight_in_chromium_pdftoppm_and_gis_readers() {
    need("chromium");
    need("pdftoppm");
    let tmp = tempfile::tempdir().unwrap();
    let dir = flight_folder(tmp.path());
    let n = journal_from_truth(&dir);
    let before = std::fs::read(dir.join(journal::JOURNAL_FILE)).unwrap();
    let r = write_report(&dir, None).expect("report");
    assert_eq!(
        std::fs::read(dir.join(journal::JOURNAL_FILE)).unwrap(),
        before,
        "the journal is never touched"
    );
    assert_eq!(r.findings, n);
    assert_eq!(r.towers, 4, "line.toml written by `sim record` is found");
    assert!(
        r.track_points > 50,
        "track from flight.tlog: {}",
        r.track_points
    );
    assert!(r.pdf_pages >= 2, "24 insulators with thumbnails need pages");

    // --- HTML in Chromium.
    let html_url = format!("file://{}", r.html.canonicalize().unwrap().display());
    let shot = tmp.path().join("shot.png");
    let chrome = |extra: &[&str]| {
        Command::new("chromium")
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--no-first-run",
                "--enable-logging=stderr",
                "--v=0",
            ])
            .args(extra)
            .arg(&html_url)
            .output()
            .expect("run chromium")
    };
    let o = chrome(&[
        &format!("--screenshot={}", shot.display()),
        "--window-size=1280,2400",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o2 = chrome(&["--dump-dom"]);
    let dom = String::from_utf8_lossy(&o2.stdout).to_string();
    for err in [&o.stderr, &o2.stderr] {
        let console: Vec<&str> = std::str::from_utf8(err)
            .unwrap_or("")
            .lines()
            .filter(|l| l.contains(":CONSOLE"))
            .collect();
        assert!(console.is_empty(), "console messages: {console:#?}");
    }
    assert!(
        stddev_of_png(&shot) > 20.0,
        "the screenshot {} looks blank",
        shot.display()
    );
    assert_eq!(table_rows(&dom, "insulators"), 24);
    assert_eq!(table_rows(&dom, "conductors"), 3);
    assert_eq!(table_rows(&dom, "vegetation"), n - 27);
    assert_eq!(dom.matches("(far side only)").count(), 1);
    assert_eq!(dom.matches("9 (unseen phase ≈ 5.2)").count(), 1);
    assert_eq!(table_rows(&dom, "alarms"), 2);
    assert_eq!(
        table_rows(&dom, "marks"),
        1,
        "the operator's mark is listed"
    );
    assert!(dom.contains("id=\"trackmap\"") && dom.contains("<polyline"));
    // Every thumbnail resolves to a file (a broken <img> is silent in the console).
    let report_dir = r.html.parent().unwrap();
    let srcs: Vec<&str> = dom
        .split("<img ")
        .skip(1)
        .filter_map(|s| s.split("src=\"").nth(1)?.split('"').next())
        .collect();
    assert_eq!(
        srcs.len(),
        24 + (n - 27),
        "one thumbnail per insulator and tree"
    );
    for s in &srcs {
        assert!(
            report_dir.join(s).is_file(),
            "thumbnail {s} does not resolve"
        );
    }
    // Rows are in order along the line: tower labels never go back, IDs are the journal's.
    let ins = &dom[dom.find("<table id=\"insulators\">").unwrap()..];
    let ins = &ins[..ins.find("</table>").unwrap()];
    let cells: Vec<Vec<String>> = ins
        .split("<tr>")
        .skip(2)
        .map(|row| {
            row.split("<td")
                .skip(1)
                .map(|c| {
                    let c = &c[c.find('>').unwrap() + 1..];
                    c[..c.find("</td>").unwrap()].to_string()
                })
                .collect()
        })
        .collect();
    let towers: Vec<&str> = cells.iter().map(|c| c[2].as_str()).collect();
    assert!(towers.iter().all(|t| t.starts_with('T')), "{towers:?}");
    let mut sorted = towers.clone();
    sorted.sort();
    assert_eq!(towers, sorted, "insulators ordered along the line");
    let nums: Vec<usize> = cells.iter().map(|c| c[0].parse().unwrap()).collect();
    assert!(nums.windows(2).all(|w| w[0] < w[1]), "{nums:?}");
    let mut ids: Vec<String> = cells.iter().map(|c| c[1].clone()).collect();
    ids.sort();
    let want: Vec<String> = (1..=24).map(|k| format!("INS-{k:04}")).collect();
    assert_eq!(ids, want, "journal IDs kept");

    // --- PDF through poppler.
    let (pages, info) = pdfinfo(&r.pdf);
    assert_eq!(pages, r.pdf_pages, "{info}");
    assert!(info.contains("595.276 x 841.89 pts (A4)"), "{info}");
    let stem = tmp.path().join("page");
    let o = Command::new("pdftoppm")
        .args(["-r", "60", "-png"])
        .arg(&r.pdf)
        .arg(&stem)
        .output()
        .expect("pdftoppm");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut pngs: Vec<PathBuf> = std::fs::read_dir(tmp.path())
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("page-")
        })
        .collect();
    pngs.sort();
    assert_eq!(pngs.len(), r.pdf_pages);
    if let Ok(keep) = std::env::var("LINESCOUT_KEEP_REPORT") {
        // For looking at the pages and screenshot by eye.
        let keep = PathBuf::from(keep);
        std::fs::create_dir_all(&keep).unwrap();
        for p in pngs.iter().chain([&shot]) {
            std::fs::copy(p, keep.join(p.file_name().unwrap())).unwrap();
        }
        std::fs::copy(&r.pdf, keep.join("report.pdf")).unwrap();
    }
    for p in &pngs {
        let ink = ink_in_body(p);
        assert!(
            ink > 0.01,
            "{} looks blank: {:.4} of its body is ink",
            p.display(),
            ink
        );
    }
    let text = Command::new("pdftotext")
        .args(["-layout"])
        .arg(&r.pdf)
        .arg("-")
        .output()
        .expect("pdftotext");
    let text = String::from_utf8_lossy(&text.stdout).to_string();
    for want in [
        "Inspection report",
        "demo-220kv <T0–T3>",
        &format!("page {}/{}", r.pdf_pages, r.pdf_pages),
        "INS-0024",
        "Data quality",
        "RTK fixed",
        "tree within clearance of span T0–T1",
        "bird nest on the T2 cross-arm",
        "critical",
        "T0–T1",
    ] {
        assert!(text.contains(want), "PDF text lacks {want:?}");
    }
    // A table row is never cut: every ID appears whole exactly once in the insulator table pages.
    for id in &want {
        assert_eq!(text.matches(id.as_str()).count(), 1, "{id} in the PDF text");
    }

    // --- GeoJSON (RFC 7946) and KML.
    let gj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&r.geojson).unwrap()).unwrap();
    assert_eq!(gj["type"], "FeatureCollection");
    let feats = gj["features"].as_array().unwrap();
    assert_eq!(feats.len(), n);
    for (k, f) in feats.iter().enumerate() {
        assert_eq!(f["type"], "Feature");
        assert_eq!(f["geometry"]["type"], "Point");
        let c: Vec<f64> = f["geometry"]["coordinates"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(c.len(), 3);
        // The demo line is near Zurich: lon ≈ 8.55, lat ≈ 47.40; swapped axes would be caught.
        assert!(
            (8.5..8.6).contains(&c[0]) && (47.35..47.45).contains(&c[1]),
            "lon,lat order: {c:?}"
        );
        assert_eq!(f["properties"]["n"], k + 1);
        assert!(f["properties"]["tower_span"]
            .as_str()
            .unwrap()
            .starts_with('T'));
    }
    let kml = std::fs::read_to_string(&r.kml).unwrap();
    let doc = roxmltree::Document::parse(&kml).expect("KML is well-formed XML");
    let placemarks: Vec<_> = doc
        .descendants()
        .filter(|n| n.has_tag_name("Placemark"))
        .collect();
    assert_eq!(placemarks.len(), n);
    for p in &placemarks {
        let c = p
            .descendants()
            .find(|n| n.has_tag_name("coordinates"))
            .and_then(|n| n.text())
            .unwrap();
        let v: Vec<f64> = c.split(',').map(|x| x.trim().parse().unwrap()).collect();
        assert!((8.5..8.6).contains(&v[0]) && (47.35..47.45).contains(&v[1]));
    }
    assert_eq!(
        doc.root_element().tag_name().namespace(),
        Some("http://www.opengis.net/kml/2.2")
    );
}

#[test]
fn torn_tail_missing_evidence_and_no_track_still_give_a_report() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = flight_folder(tmp.path());
    let n = journal_from_truth(&dir);
    std::fs::remove_file(dir.join("flight.tlog")).unwrap();
    // Evidence of one insulator lost, and a record torn by a power cut.
    let ev = std::fs::read_dir(dir.join("evidence"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    std::fs::remove_file(ev.path()).unwrap();
    let mut bytes = std::fs::read(dir.join(journal::JOURNAL_FILE)).unwrap();
    bytes.extend_from_slice(b"LSJ1\x40\x00\x00\x00\x00\x00\x00\x00{\"type\":\"sigh");
    std::fs::write(dir.join(journal::JOURNAL_FILE), &bytes).unwrap();
    let r = write_report(&dir, None).expect("report despite the damage");
    assert_eq!(r.findings, n);
    assert!(r.torn_tail_bytes > 0);
    assert_eq!(r.track_points, 0);
    assert!(r.tlog.is_none());
    assert_eq!(
        std::fs::read(dir.join(journal::JOURNAL_FILE)).unwrap(),
        bytes,
        "report generation does not repair the journal either: that is the next open's job"
    );
    let html = std::fs::read_to_string(&r.html).unwrap();
    assert!(html.contains("image missing"));
    assert!(html.contains("no telemetry log: track not drawn"));
    assert!(html.contains("torn tail"));
    assert!(r.pdf_pages >= 2 && std::fs::metadata(&r.pdf).unwrap().len() > 10_000);
}

#[test]
fn an_empty_flight_gets_a_pdf_that_says_so() {
    need("pdftoppm");
    let tmp = tempfile::tempdir().unwrap();
    let dir = flight_folder(tmp.path());
    drop(Journal::open(&dir, FlightInfo::default()).unwrap());
    let r = write_report(&dir, None).unwrap();
    assert_eq!(r.findings, 0);
    assert_eq!(pdfinfo(&r.pdf).0, r.pdf_pages);
    let text = Command::new("pdftotext")
        .arg(&r.pdf)
        .arg("-")
        .output()
        .expect("pdftotext");
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(
        text.contains("No findings were made on this flight."),
        "{text}"
    );
    assert!(text.contains(&format!("page {n}/{n}", n = r.pdf_pages)));
    assert!(text.contains("None."), "no alarms said as such");
}

#[test]
fn bad_line_files_and_a_full_disk_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = flight_folder(tmp.path());
    journal_from_truth(&dir);
    // A given line file that is wrong: an error naming it.
    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, "name = 3\n").unwrap();
    let e = write_report_with(
        &dir,
        &ReportOptions {
            line: Some(bad.clone()),
            ..Default::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("bad.toml") && e.contains("--line"), "{e}");
    // A discovered one that is wrong: the report is written and says why towers are missing.
    std::fs::write(dir.join("line.toml"), "name = \"x\"\ntowers = []\n").unwrap();
    let r = write_report(&dir, None).unwrap();
    assert_eq!(r.towers, 0);
    let html = std::fs::read_to_string(&r.html).unwrap();
    assert!(html.contains("no [[towers]] listed"), "the report says why");
    // A full disk (ENOSPC from /dev/full): the error names the file and what to do.
    let out = tmp.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    std::os::unix::fs::symlink("/dev/full", out.join("findings.tmp")).unwrap();
    let e = write_report(&dir, Some(&out)).unwrap_err().to_string();
    assert!(
        e.contains("findings") && e.contains("No space left") && e.contains("--out"),
        "{e}"
    );
}

#[test]
fn a_replay_writes_the_pdf_report_at_landing() {
    use linescout::capture::Pace;
    use linescout::pipeline::replay::{replay, ReplayOptions};
    use linescout::pipeline::DropPolicy;
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let o = replay(
        recording(),
        &ReplayOptions {
            out: Some(out.clone()),
            pace: Pace::Fast,
            policy: DropPolicy::Block,
            log_every: 0,
            overlay_every: 0,
            ..ReplayOptions::default()
        },
        std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false)),
    )
    .expect("replay");
    assert!(o.report_html.is_some());
    let c = journal::read(&out).unwrap();
    let end = c.records.iter().rev().find_map(|r| match r {
        Record::FlightEnd { reason, .. } => Some(reason.clone()),
        _ => None,
    });
    assert_eq!(
        end.as_deref(),
        Some("landed"),
        "the landing in the tlog ends the flight"
    );
    let pdf = out.join("report").join("report.pdf");
    assert!(std::fs::metadata(&pdf).unwrap().len() > 5_000);
    // The journal names the recording's tlog and line file, so the report finds them from any --out.
    let html = std::fs::read_to_string(out.join("report").join("report.html")).unwrap();
    assert!(html.contains("id=\"trackmap\""));
    assert!(
        html.contains("4 (T0 … T3), 3 spans"),
        "towers from line.toml"
    );
}
