//! The inspected line's tower positions (`line.toml` or `line.json` in the flight folder, or `--line`),
//! and the placement of a finding on it: nearest tower or span, and chainage along the tower polyline.

use crate::geo::{Geodetic, LocalFrame};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// One tower, in order along the line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LineTower {
    /// The utility's tower number ("T12", "Mast 4").
    pub id: String,
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Ground height at the tower's base, metres above MSL.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_alt_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub height_m: Option<f64>,
    /// Where this tower holds its conductors (the line's `phases` where empty).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub phases: Vec<LinePhase>,
}

/// A conductor's attachment point on a tower (the bottom of its suspension string), from the tower's
/// structure drawing: lateral offset from the tower axis (+ right looking along the line, towards the
/// next tower) and height above the tower's base. Phases are listed in the same order on every tower,
/// so the k-th of two neighbouring towers hold the same conductor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LinePhase {
    pub offset_m: f64,
    pub attach_height_m: f64,
}

/// A line's geometry as a utility keeps it. Spans run between consecutive towers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LineFile {
    pub name: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub voltage_kv: Option<f64>,
    /// Vegetation clearance the utility requires, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub required_clearance_m: Option<f64>,
    /// An insulator within this horizontal distance of a tower belongs to it (default 12 m: cross-arms
    /// reach 4–8 m from the tower axis, plus the position error).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tower_radius_m: Option<f64>,
    /// The conductors' attachment points of every tower that does not list its own (one tower design).
    /// Optional: with them (and the towers' `base_alt_m`), the vegetation stage predicts where a phase
    /// it did not observe beside a tree runs, and says when that phase may be nearer than the measured
    /// clearance.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub phases: Vec<LinePhase>,
    pub towers: Vec<LineTower>,
}

#[derive(Debug, thiserror::Error)]
pub enum LineError {
    #[error("line file {path}: {reason} — fix the file or pass another with --line")]
    Invalid { path: PathBuf, reason: String },
    #[error("line file {path}: {source} — check the path given with --line")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Where a finding is on the line.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Placement {
    /// "T1" (at a tower) or "T0–T1" (in a span).
    pub label: String,
    pub tower: Option<usize>,
    pub span: Option<usize>,
    /// Distance along the tower polyline from the first tower, metres.
    pub chainage_m: f64,
    /// Horizontal distance from the polyline, metres.
    pub offset_m: f64,
}

/// Beyond this distance from the polyline a finding is flagged as off the line.
pub const CORRIDOR_M: f64 = 60.0;

impl LineFile {
    pub fn load(path: &Path) -> Result<Self, LineError> {
        let text = std::fs::read_to_string(path).map_err(|source| LineError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let invalid = |reason: String| LineError::Invalid {
            path: path.to_path_buf(),
            reason,
        };
        let line: LineFile = match path.extension().and_then(|e| e.to_str()) {
            Some("json") => serde_json::from_str(&text).map_err(|e| invalid(e.to_string()))?,
            _ => toml::from_str(&text).map_err(|e| invalid(e.to_string()))?,
        };
        if line.towers.is_empty() {
            return Err(invalid("no [[towers]] listed".into()));
        }
        for t in &line.towers {
            if !(-90.0..=90.0).contains(&t.lat_deg)
                || !(-180.0..=180.0).contains(&t.lon_deg)
                || !t.lat_deg.is_finite()
                || !t.lon_deg.is_finite()
            {
                return Err(invalid(format!(
                    "tower {}: lat {} / lon {} is not a WGS-84 position in degrees",
                    t.id, t.lat_deg, t.lon_deg
                )));
            }
        }
        let n_phases = line.tower_phases(0).len();
        for (i, t) in line.towers.iter().enumerate() {
            let ph = line.tower_phases(i);
            if ph.len() != n_phases {
                return Err(invalid(format!(
                    "tower {}: {} phases where tower {} has {} (every tower lists its conductors in the same order)",
                    t.id,
                    ph.len(),
                    line.towers[0].id,
                    n_phases
                )));
            }
            let valid = |p: &&LinePhase| {
                p.offset_m.is_finite() && p.attach_height_m.is_finite() && p.attach_height_m > 0.0
            };
            if let Some(p) = ph.iter().find(|p| !valid(p)) {
                return Err(invalid(format!(
                    "tower {}: phase offset {} m / attachment height {} m (need finite metres, the height above the base)",
                    t.id, p.offset_m, p.attach_height_m
                )));
            }
        }
        Ok(line)
    }

    /// Tower `i`'s conductor attachment points: its own, else the line's.
    pub fn tower_phases(&self, i: usize) -> &[LinePhase] {
        match self.towers.get(i) {
            Some(t) if !t.phases.is_empty() => &t.phases,
            Some(_) => &self.phases,
            None => &[],
        }
    }

    pub fn to_toml(&self) -> String {
        let body = toml::to_string_pretty(self).unwrap_or_default();
        format!("# Tower positions of the inspected line, in order along it (WGS-84 degrees). Spans run\n# between consecutive towers. Read by `linescout report` to name the tower or span of each finding.\n{body}")
    }

    fn frame(&self) -> LocalFrame {
        let t = &self.towers[0];
        LocalFrame::new(Geodetic::new(t.lat_deg, t.lon_deg, 0.0))
    }

    /// Towers in the line's local plane (east, north), metres.
    pub fn towers_en(&self) -> Vec<(f64, f64)> {
        let f = self.frame();
        self.towers
            .iter()
            .map(|t| {
                let n = f.ned_from_geodetic(&Geodetic::new(t.lat_deg, t.lon_deg, 0.0));
                (n.y, n.x)
            })
            .collect()
    }

    pub fn length_m(&self) -> f64 {
        self.towers_en()
            .windows(2)
            .map(|w| (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1))
            .sum()
    }

    pub fn span_label(&self, i: usize) -> String {
        format!("{}–{}", self.towers[i].id, self.towers[i + 1].id)
    }

    /// Place a point: nearest tower when `at_tower` kinds (insulators) lie within the tower radius, else
    /// the span whose segment is nearest.
    pub fn place(&self, lat_deg: f64, lon_deg: f64, at_tower: bool) -> Placement {
        let en = self.towers_en();
        let n = self
            .frame()
            .ned_from_geodetic(&Geodetic::new(lat_deg, lon_deg, 0.0));
        let p = (n.y, n.x);
        let d = |a: (f64, f64)| (p.0 - a.0).hypot(p.1 - a.1);
        // Chainage of each tower.
        let mut s = vec![0.0];
        for w in en.windows(2) {
            let last = s.last().copied().unwrap_or(0.0);
            s.push(last + (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1));
        }
        let (ti, td) = en
            .iter()
            .enumerate()
            .map(|(i, t)| (i, d(*t)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((0, f64::INFINITY));
        let radius = self.tower_radius_m.unwrap_or(12.0);
        // Nearest segment (projection clamped to it).
        let best = en
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let (ax, ay) = w[0];
                let (vx, vy) = (w[1].0 - ax, w[1].1 - ay);
                let l2 = (vx * vx + vy * vy).max(1e-9);
                let t = (((p.0 - ax) * vx + (p.1 - ay) * vy) / l2).clamp(0.0, 1.0);
                let q = (ax + t * vx, ay + t * vy);
                (i, t, d(q))
            })
            .min_by(|a, b| a.2.total_cmp(&b.2));
        match best {
            Some((i, t, off)) => {
                let chainage_m = s[i] + t * (s[i + 1] - s[i]);
                if at_tower && td <= radius {
                    Placement {
                        label: self.towers[ti].id.clone(),
                        tower: Some(ti),
                        span: None,
                        chainage_m,
                        offset_m: off,
                    }
                } else {
                    let mut label = self.span_label(i);
                    if off > CORRIDOR_M {
                        label = format!("{label} ({off:.0} m off the line)");
                    }
                    Placement {
                        label,
                        tower: None,
                        span: Some(i),
                        chainage_m,
                        offset_m: off,
                    }
                }
            }
            // One tower only: a finding is at it or near it.
            None => Placement {
                label: if td <= radius {
                    self.towers[0].id.clone()
                } else {
                    format!("{:.0} m from {}", td, self.towers[0].id)
                },
                tower: (td <= radius).then_some(0),
                span: None,
                chainage_m: 0.0,
                offset_m: td,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line() -> LineFile {
        let (mlat, mlon) = crate::journal::metres_per_degree(47.0);
        // Three towers due east, 200 m apart.
        LineFile {
            name: "test".into(),
            voltage_kv: Some(110.0),
            required_clearance_m: None,
            tower_radius_m: None,
            phases: vec![
                LinePhase {
                    offset_m: -4.0,
                    attach_height_m: 20.0,
                },
                LinePhase {
                    offset_m: 4.0,
                    attach_height_m: 20.0,
                },
            ],
            towers: (0..3)
                .map(|i| LineTower {
                    id: format!("T{}", i + 10),
                    lat_deg: 47.0,
                    lon_deg: 8.0 + 200.0 * i as f64 / mlon,
                    base_alt_m: None,
                    height_m: None,
                    phases: Vec::new(),
                })
                .chain(std::iter::once(LineTower {
                    id: "T13".into(),
                    lat_deg: 47.0 + 200.0 / mlat,
                    lon_deg: 8.0 + 400.0 / mlon,
                    base_alt_m: None,
                    height_m: None,
                    // A taller tower of the same design.
                    phases: vec![
                        LinePhase {
                            offset_m: -4.0,
                            attach_height_m: 24.0,
                        },
                        LinePhase {
                            offset_m: 4.0,
                            attach_height_m: 24.0,
                        },
                    ],
                }))
                .collect(),
        }
    }

    #[test]
    fn placement_names_tower_or_span_and_orders_by_chainage() {
        let l = line();
        let (mlat, mlon) = crate::journal::metres_per_degree(47.0);
        let at = |e: f64, n: f64, tower: bool| l.place(47.0 + n / mlat, 8.0 + e / mlon, tower);
        let p = at(204.0, 5.0, true);
        assert_eq!(p.label, "T11");
        assert!((p.chainage_m - 204.0).abs() < 0.5, "{p:?}");
        let p = at(100.0, -7.0, true);
        assert_eq!(p.label, "T10–T11");
        assert!((p.offset_m - 7.0).abs() < 0.1);
        // Conductors and trees are always in a span, even near a tower.
        assert_eq!(at(204.0, 5.0, false).label, "T11–T12");
        // The last span turns north.
        let p = at(395.0, 100.0, false);
        assert_eq!(p.label, "T12–T13");
        assert!((p.chainage_m - 500.0).abs() < 1.0, "{p:?}");
        assert!(at(100.0, 300.0, false).label.contains("off the line"));
        assert!((l.length_m() - 600.0).abs() < 0.5);
    }

    #[test]
    fn line_files_round_trip_and_bad_ones_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("line.toml");
        std::fs::write(&p, line().to_toml()).unwrap();
        assert_eq!(LineFile::load(&p).unwrap(), line());
        let j = dir.path().join("line.json");
        std::fs::write(&j, serde_json::to_string(&line()).unwrap()).unwrap();
        assert_eq!(LineFile::load(&j).unwrap(), line());
        assert_eq!(line().tower_phases(1)[0].attach_height_m, 20.0);
        assert_eq!(line().tower_phases(3)[0].attach_height_m, 24.0);
        let mut bad = line();
        bad.towers[3].phases.pop();
        std::fs::write(&p, bad.to_toml()).unwrap();
        let e = LineFile::load(&p).unwrap_err().to_string();
        assert!(e.contains("T13: 1 phases where tower T10 has 2"), "{e}");
        std::fs::write(&p, "name = \"x\"\ntowers = []\n").unwrap();
        let e = LineFile::load(&p).unwrap_err().to_string();
        assert!(
            e.contains("line.toml") && e.contains("no [[towers]]"),
            "{e}"
        );
        std::fs::write(
            &p,
            "name = \"x\"\n[[towers]]\nid = \"A\"\nlat_deg = 470\nlon_deg = 8\n",
        )
        .unwrap();
        assert!(LineFile::load(&p)
            .unwrap_err()
            .to_string()
            .contains("WGS-84"));
    }
}
