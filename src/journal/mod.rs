//! The crash-safe flight journal: every finding, alarm, operator mark and data-quality sample is appended
//! to `flight_logs/<flight>/journal.lsj` as it is made, with its evidence images beside it.
//!
//! Owns: the record format and framing, durability (write-through + batched fsync), recovery of a torn tail,
//! resuming a flight directory, the association of re-sightings to one finding with a stable ID, evidence
//! JPEGs with EXIF GPS tags. Must not touch: detection or positioning (it stores what they report), report
//! rendering (`report` reads the journal and never writes to it).
//!
//! Durability: each record is written with one `write(2)` on an append-only file, so a process crash or
//! `kill -9` loses nothing that `append` returned for; a flusher thread `fdatasync`s the file whenever it is
//! dirty, every [`SYNC_INTERVAL`], so a power cut loses at most that much. A torn record at the tail is cut off
//! on the next open; earlier records are never rewritten. See docs/report.md for why this and not SQLite.

pub mod exif;
pub mod frame;

use serde::{Deserialize, Serialize};
use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

pub const JOURNAL_FILE: &str = "journal.lsj";
pub const EVIDENCE_DIR: &str = "evidence";
pub const SYNC_INTERVAL: Duration = Duration::from_millis(250);

#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    #[error("journal {path}: {source} — check the disk is mounted, writable and not full")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("journal {path}: record at byte {offset} is not valid ({reason}); the file is not a linescout journal or is damaged — run `linescout journal verify`")]
    BadRecord {
        path: PathBuf,
        offset: u64,
        reason: String,
    },
    #[error("evidence image: {0}")]
    Evidence(#[from] exif::ExifError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> JournalError + '_ {
    move |source| JournalError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FindingKind {
    Insulator,
    Conductor,
    Vegetation,
}

impl FindingKind {
    pub fn prefix(self) -> &'static str {
        match self {
            Self::Insulator => "INS",
            Self::Conductor => "CON",
            Self::Vegetation => "VEG",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    Info,
    Warning,
    Critical,
}

/// Evidence images of one sighting, relative to the flight directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evidence {
    pub crop: Option<String>,
    pub frame: Option<String>,
}

/// One located detection in one frame, as a stage reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sighting {
    pub t_us: i64,
    pub frame: u64,
    pub kind: FindingKind,
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_m: f64,
    pub sigma_h_m: f64,
    pub sigma_v_m: f64,
    pub confidence: f64,
    /// Kind-specific attributes (cap count, insulator type, tree height, clearance…).
    #[serde(default)]
    pub attrs: serde_json::Value,
    pub evidence: Option<Evidence>,
}

/// Flight metadata written first.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FlightInfo {
    pub flight: String,
    pub t_us: i64,
    pub software: String,
    pub vehicle: Option<String>,
    pub autopilot: Option<String>,
    pub rig_file: Option<String>,
    pub line: Option<String>,
    /// The flight's telemetry log, where the report finds the track (absolute, or relative to the
    /// flight directory).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tlog: Option<String>,
    /// The line file (tower positions), same convention.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub line_file: Option<String>,
    /// Weather as the crew noted it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weather: Option<String>,
}

/// A journal record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Record {
    FlightStart(FlightInfo),
    /// A sighting, already associated to its finding.
    Sighting {
        finding_id: String,
        sighting: Sighting,
    },
    Alarm {
        t_us: i64,
        severity: Severity,
        text: String,
        finding_id: Option<String>,
    },
    Mark {
        t_us: i64,
        text: String,
        lat_deg: Option<f64>,
        lon_deg: Option<f64>,
        alt_m: Option<f64>,
    },
    /// Periodic data quality.
    Quality {
        t_us: i64,
        gps_fix: u8,
        satellites: u8,
        h_acc_m: Option<f64>,
        link_loss: f64,
        dropped_frames: u64,
    },
    /// The flight directory was reopened after a stop or crash.
    Resume {
        t_us: i64,
        records: usize,
        torn_tail_bytes: u64,
        skipped_bytes: u64,
    },
    FlightEnd {
        t_us: i64,
        reason: String,
    },
}

/// A finding: all sightings of one object fused.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Finding {
    pub id: String,
    pub kind: FindingKind,
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_m: f64,
    /// 1-σ of the fused position (inverse-variance), metres.
    pub sigma_h_m: f64,
    pub sigma_v_m: f64,
    /// Weighted spread of the sightings around the fused position, metres.
    pub spread_h_m: f64,
    pub spread_v_m: f64,
    pub sightings: usize,
    pub first_t_us: i64,
    pub last_t_us: i64,
    pub best_confidence: f64,
    /// Evidence of the most confident sighting.
    pub best_evidence: Option<Evidence>,
    /// Attributes of the most confident sighting.
    pub attrs: serde_json::Value,
    #[serde(skip)]
    members: Vec<Sighting>,
}

/// Metres per degree of latitude and longitude at `lat_deg` on the WGS-84 ellipsoid (radii of curvature).
pub fn metres_per_degree(lat_deg: f64) -> (f64, f64) {
    const A: f64 = 6_378_137.0;
    const E2: f64 = 6.694_379_990_14e-3;
    let phi = lat_deg.to_radians();
    let s2 = phi.sin().powi(2);
    let n = A / (1.0 - E2 * s2).sqrt();
    let m = A * (1.0 - E2) / (1.0 - E2 * s2).powf(1.5);
    (m.to_radians(), (n * phi.cos()).to_radians())
}

impl Finding {
    fn new(id: String, s: &Sighting) -> Self {
        let mut f = Self {
            id,
            kind: s.kind,
            lat_deg: s.lat_deg,
            lon_deg: s.lon_deg,
            alt_m: s.alt_m,
            sigma_h_m: s.sigma_h_m,
            sigma_v_m: s.sigma_v_m,
            spread_h_m: 0.0,
            spread_v_m: 0.0,
            sightings: 0,
            first_t_us: s.t_us,
            last_t_us: s.t_us,
            best_confidence: f64::MIN,
            best_evidence: None,
            attrs: serde_json::Value::Null,
            members: Vec::new(),
        };
        f.add(s.clone());
        f
    }

    /// Horizontal and vertical distance (m) of a sighting from the fused position.
    pub fn distance_to(&self, s: &Sighting) -> (f64, f64) {
        let (mlat, mlon) = metres_per_degree(self.lat_deg);
        let dn = (s.lat_deg - self.lat_deg) * mlat;
        let de = (s.lon_deg - self.lon_deg) * mlon;
        ((dn * dn + de * de).sqrt(), (s.alt_m - self.alt_m).abs())
    }

    fn add(&mut self, s: Sighting) {
        if s.confidence > self.best_confidence {
            self.best_confidence = s.confidence;
            if s.evidence.is_some() {
                self.best_evidence = s.evidence.clone();
            }
            self.attrs = s.attrs.clone();
        }
        self.first_t_us = self.first_t_us.min(s.t_us);
        self.last_t_us = self.last_t_us.max(s.t_us);
        self.members.push(s);
        self.sightings = self.members.len();
        self.fuse();
    }

    /// Inverse-variance fusion in a local tangent plane at the first sighting.
    fn fuse(&mut self) {
        let o = &self.members[0];
        let (mlat, mlon) = metres_per_degree(o.lat_deg);
        let (mut wh, mut wv, mut n, mut e, mut u) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for s in &self.members {
            let ah = 1.0 / s.sigma_h_m.max(1e-3).powi(2);
            let av = 1.0 / s.sigma_v_m.max(1e-3).powi(2);
            n += ah * (s.lat_deg - o.lat_deg) * mlat;
            e += ah * (s.lon_deg - o.lon_deg) * mlon;
            u += av * s.alt_m;
            wh += ah;
            wv += av;
        }
        let (n, e, u) = (n / wh, e / wh, u / wv);
        let (mut sh, mut sv) = (0.0, 0.0);
        for s in &self.members {
            let ah = 1.0 / s.sigma_h_m.max(1e-3).powi(2);
            let av = 1.0 / s.sigma_v_m.max(1e-3).powi(2);
            let dn = (s.lat_deg - o.lat_deg) * mlat - n;
            let de = (s.lon_deg - o.lon_deg) * mlon - e;
            sh += ah * (dn * dn + de * de);
            sv += av * (s.alt_m - u).powi(2);
        }
        self.lat_deg = o.lat_deg + n / mlat;
        self.lon_deg = o.lon_deg + e / mlon;
        self.alt_m = u;
        self.sigma_h_m = wh.sqrt().recip();
        self.sigma_v_m = wv.sqrt().recip();
        self.spread_h_m = (sh / wh).sqrt();
        self.spread_v_m = (sv / wv).sqrt();
    }
}

/// How re-sightings are associated with existing findings.
#[derive(Debug, Clone, Copy)]
pub struct Association {
    /// A sighting joins a finding when its horizontal distance is within this many combined σ…
    pub gate_sigma: f64,
    /// …or within this many metres (so very precise sightings of one object still merge).
    pub min_gate_m: f64,
    /// …but never beyond this (two insulators on one cross-arm are ~3–6 m apart).
    pub max_gate_m: f64,
}

impl Default for Association {
    fn default() -> Self {
        Self {
            gate_sigma: 3.0,
            min_gate_m: 0.75,
            max_gate_m: 2.5,
        }
    }
}

/// Findings rebuilt from records (the fold used when writing, resuming and reporting).
#[derive(Debug, Clone, Default)]
pub struct Findings {
    pub list: Vec<Finding>,
    next_serial: std::collections::HashMap<FindingKind, u32>,
}

impl Findings {
    /// The finding a new sighting belongs to, if any: the nearest of its kind inside the gate.
    pub fn associate(&self, s: &Sighting, a: &Association) -> Option<&Finding> {
        self.list
            .iter()
            .filter(|f| f.kind == s.kind)
            .map(|f| {
                let (dh, dv) = f.distance_to(s);
                let sig = (f.sigma_h_m.powi(2) + s.sigma_h_m.powi(2)).sqrt();
                let sig_v = (f.sigma_v_m.powi(2) + s.sigma_v_m.powi(2)).sqrt();
                let gate = (a.gate_sigma * sig).max(a.min_gate_m).min(a.max_gate_m);
                let gate_v = (a.gate_sigma * sig_v)
                    .max(a.min_gate_m)
                    .min(2.0 * a.max_gate_m);
                (f, dh, dh <= gate && dv <= gate_v)
            })
            .filter(|x| x.2)
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|x| x.0)
    }

    /// Associate `s` (or open a new finding) and fold it in; returns the finding ID. The pipeline keeps
    /// such a fold to label live detections with the IDs the journal gives the same sequence.
    pub fn assign(&mut self, s: &Sighting, a: &Association) -> String {
        let id = match self.associate(s, a) {
            Some(f) => f.id.clone(),
            None => self.new_id(s.kind),
        };
        self.apply(&Record::Sighting {
            finding_id: id.clone(),
            sighting: s.clone(),
        });
        id
    }

    fn new_id(&mut self, kind: FindingKind) -> String {
        let n = self.next_serial.entry(kind).or_insert(0);
        *n += 1;
        format!("{}-{:04}", kind.prefix(), n)
    }

    fn apply(&mut self, r: &Record) {
        if let Record::Sighting {
            finding_id,
            sighting,
        } = r
        {
            match self.list.iter_mut().find(|f| &f.id == finding_id) {
                Some(f) => f.add(sighting.clone()),
                None => {
                    // Keep serials above every ID seen so a resumed flight never reuses one.
                    if let Some(n) = finding_id
                        .rsplit('-')
                        .next()
                        .and_then(|n| n.parse::<u32>().ok())
                    {
                        let e = self.next_serial.entry(sighting.kind).or_insert(0);
                        *e = (*e).max(n);
                    }
                    self.list.push(Finding::new(finding_id.clone(), sighting));
                }
            }
        }
    }
}

/// What reading or reopening a journal found.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Recovery {
    pub records: usize,
    pub torn_tail_bytes: u64,
    pub skipped_regions: usize,
    pub skipped_bytes: u64,
    /// Records whose frame was intact but whose content could not be decoded (newer format?).
    pub undecodable: usize,
}

/// A journal read without modifying it.
pub struct JournalContents {
    pub records: Vec<Record>,
    pub findings: Findings,
    pub recovery: Recovery,
}

/// Read a flight directory's journal (read-only: the report and `journal verify` use this).
pub fn read(dir: &Path) -> Result<JournalContents, JournalError> {
    let path = dir.join(JOURNAL_FILE);
    let mut bytes = Vec::new();
    File::open(&path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(io(&path))?;
    let scan = frame::scan(&bytes);
    let mut recovery = Recovery {
        torn_tail_bytes: scan.torn_tail_bytes,
        skipped_regions: scan.skipped.len(),
        skipped_bytes: scan.skipped.iter().map(|s| s.1).sum(),
        ..Default::default()
    };
    let mut records = Vec::with_capacity(scan.records.len());
    let mut findings = Findings::default();
    for (off, payload) in &scan.records {
        match serde_json::from_slice::<Record>(payload) {
            Ok(r) => {
                findings.apply(&r);
                records.push(r);
            }
            Err(e) => {
                tracing::warn!(offset = off, error = %e, "journal record not decodable; skipped");
                recovery.undecodable += 1;
            }
        }
    }
    recovery.records = records.len();
    Ok(JournalContents {
        records,
        findings,
        recovery,
    })
}

/// The open journal of the current flight. One writer per flight directory.
pub struct Journal {
    dir: PathBuf,
    path: PathBuf,
    file: Arc<File>,
    dirty: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    flusher: Option<std::thread::JoinHandle<()>>,
    findings: Findings,
    association: Association,
    evidence_seq: u64,
}

impl Journal {
    /// Open `dir` for writing: create a new journal (writing `info` as its first record) or resume an
    /// existing one (cutting a torn tail, rebuilding the findings, appending a `Resume` record).
    pub fn open(dir: &Path, info: FlightInfo) -> Result<(Self, Recovery), JournalError> {
        std::fs::create_dir_all(dir.join(EVIDENCE_DIR)).map_err(io(dir))?;
        let path = dir.join(JOURNAL_FILE);
        let existed = path.exists();
        let (recovery, findings, valid_len) = if existed {
            let c = read(dir)?;
            let len = std::fs::metadata(&path).map_err(io(&path))?.len();
            (
                c.recovery.clone(),
                c.findings,
                len - c.recovery.torn_tail_bytes,
            )
        } else {
            (Recovery::default(), Findings::default(), 0)
        };
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(&path)
            .map_err(io(&path))?;
        if existed && recovery.torn_tail_bytes > 0 {
            tracing::warn!(
                bytes = recovery.torn_tail_bytes,
                "journal had a torn tail (crash mid-write); cut off"
            );
            file.set_len(valid_len).map_err(io(&path))?;
            file.sync_all().map_err(io(&path))?;
        }
        // Append mode from here on: every write lands at the end.
        drop(file);
        let file = OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(io(&path))?;
        if !existed {
            // Make the new file's directory entry durable too.
            if let Ok(d) = File::open(dir) {
                let _ = d.sync_all();
            }
        }
        let file = Arc::new(file);
        let dirty = Arc::new(AtomicBool::new(false));
        let stop = Arc::new(AtomicBool::new(false));
        let flusher = {
            let (file, dirty, stop) = (file.clone(), dirty.clone(), stop.clone());
            std::thread::Builder::new()
                .name("journal-sync".into())
                .spawn(move || {
                    while !stop.load(Ordering::Acquire) {
                        std::thread::sleep(SYNC_INTERVAL);
                        if dirty.swap(false, Ordering::AcqRel) {
                            if let Err(e) = file.sync_data() {
                                tracing::error!(error = %e, "journal fdatasync failed; findings may not survive a power cut");
                            }
                        }
                    }
                })
                .map_err(io(&path))?
        };
        // Continue numbering above every evidence file already there (names start with the sequence).
        let evidence_seq = std::fs::read_dir(dir.join(EVIDENCE_DIR))
            .map(|d| {
                d.filter_map(|e| e.ok())
                    .filter_map(|e| {
                        e.file_name()
                            .to_str()?
                            .split('_')
                            .next()?
                            .parse::<u64>()
                            .ok()
                    })
                    .max()
                    .unwrap_or(0)
            })
            .unwrap_or(0);
        let mut j = Self {
            dir: dir.to_path_buf(),
            path,
            file,
            dirty,
            stop,
            flusher: Some(flusher),
            findings,
            association: Association::default(),
            evidence_seq,
        };
        if existed {
            j.append(&Record::Resume {
                t_us: info.t_us,
                records: recovery.records,
                torn_tail_bytes: recovery.torn_tail_bytes,
                skipped_bytes: recovery.skipped_bytes,
            })?;
        } else {
            j.append(&Record::FlightStart(info))?;
        }
        Ok((j, recovery))
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn findings(&self) -> &[Finding] {
        &self.findings.list
    }

    pub fn set_association(&mut self, a: Association) {
        self.association = a;
    }

    /// Append one record. When this returns Ok the record survives a crash of this process.
    pub fn append(&mut self, r: &Record) -> Result<(), JournalError> {
        let payload = serde_json::to_vec(r).map_err(|e| JournalError::BadRecord {
            path: self.path.clone(),
            offset: 0,
            reason: format!("cannot encode record: {e}"),
        })?;
        let bytes = frame::encode(&payload);
        // One write call per record: O_APPEND makes it atomic with respect to the file position.
        (&*self.file).write_all(&bytes).map_err(io(&self.path))?;
        self.dirty.store(true, Ordering::Release);
        self.findings.apply(r);
        Ok(())
    }

    /// Record a sighting: associate it with an existing finding or open a new one. Returns the finding ID.
    pub fn add_sighting(&mut self, s: Sighting) -> Result<String, JournalError> {
        let id = match self.findings.associate(&s, &self.association) {
            Some(f) => f.id.clone(),
            None => self.findings.new_id(s.kind),
        };
        self.append(&Record::Sighting {
            finding_id: id.clone(),
            sighting: s,
        })?;
        Ok(id)
    }

    /// Write an evidence JPEG (GPS-tagged when `gps` is given) durably; returns its path relative to the
    /// flight directory. Written to a temporary name, synced and renamed, so a crash never leaves half an
    /// image under the final name. Call before appending the record that refers to it.
    pub fn write_evidence(
        &mut self,
        stem: &str,
        jpeg: &[u8],
        gps: Option<exif::GpsTag>,
    ) -> Result<String, JournalError> {
        let bytes = match gps {
            Some(g) => exif::tag_jpeg(jpeg, &g)?,
            None => jpeg.to_vec(),
        };
        self.evidence_seq += 1;
        let safe: String = stem
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let rel = format!("{EVIDENCE_DIR}/{:06}_{safe}.jpg", self.evidence_seq);
        let fin = self.dir.join(&rel);
        let tmp = self.dir.join(format!("{rel}.tmp"));
        {
            let mut f = File::create(&tmp).map_err(io(&tmp))?;
            f.write_all(&bytes).map_err(io(&tmp))?;
            f.sync_data().map_err(io(&tmp))?;
        }
        std::fs::rename(&tmp, &fin).map_err(io(&fin))?;
        Ok(rel)
    }

    /// Sync now (at landing, before writing the report).
    pub fn sync(&self) -> Result<(), JournalError> {
        self.dirty.store(false, Ordering::Release);
        self.file.sync_data().map_err(io(&self.path))
    }
}

impl Drop for Journal {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(h) = self.flusher.take() {
            let _ = h.join();
        }
        if let Err(e) = self.file.sync_data() {
            tracing::error!(error = %e, path = %self.path.display(), "final journal sync failed");
        }
    }
}
