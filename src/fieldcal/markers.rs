//! The pole-marker file: surveyed ground coordinates of each marker and its pixel in both raw images.
//!
//! CSV (the field format, one marker per row, `#` lines are comments; two of them carry the image size):
//! ```text
//! # image_width=1920
//! # image_height=1080
//! pole,marker,x_m,y_m,z_m,u_left_px,v_left_px,u_right_px,v_right_px
//! 1,1,-10.000,25.000,1.000,412.31,770.02,251.77,769.85
//! ```
//! or the same as JSON (`.json`): `{"image_width", "image_height", "markers": [{"pole", "marker",
//! "ground_m": [x, y, z], "left_px": [u, v], "right_px": [u, v]}]}`.

use super::{FieldCalError, Result};
use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Marker {
    /// Pole number (any integer; poles are grouped by it).
    pub pole: u32,
    /// Marker on the pole (1 = lowest).
    pub marker: u32,
    /// Surveyed position in the ground frame (x, y horizontal, z up), metres.
    pub ground_m: [f64; 3],
    /// Raw (distorted) pixel in the left (camera 1) image.
    pub left_px: [f64; 2],
    /// Raw pixel in the right (camera 2) image.
    pub right_px: [f64; 2],
}

impl Marker {
    pub fn ground_point(&self) -> Point3<f64> {
        Point3::new(self.ground_m[0], self.ground_m[1], self.ground_m[2])
    }
    pub fn left(&self) -> Point2<f64> {
        Point2::new(self.left_px[0], self.left_px[1])
    }
    pub fn right(&self) -> Point2<f64> {
        Point2::new(self.right_px[0], self.right_px[1])
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MarkerSet {
    pub image_width: u32,
    pub image_height: u32,
    pub markers: Vec<Marker>,
    /// Where it was read from (for messages).
    #[serde(skip)]
    pub source: PathBuf,
}

const HEADER: &str = "pole,marker,x_m,y_m,z_m,u_left_px,v_left_px,u_right_px,v_right_px";

impl MarkerSet {
    /// Read a marker file (`.json` as JSON, anything else as CSV).
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| FieldCalError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut set = if path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("json"))
        {
            serde_json::from_str::<MarkerSet>(&text).map_err(|e| FieldCalError::Parse {
                path: path.to_path_buf(),
                line: e.line(),
                reason: format!("{e}; see docs/fieldcal.md for the JSON layout"),
            })?
        } else {
            Self::parse_csv(&text, path)?
        };
        set.source = path.to_path_buf();
        set.check()?;
        Ok(set)
    }

    fn parse_csv(text: &str, path: &Path) -> Result<Self> {
        let err = |line: usize, reason: String| FieldCalError::Parse {
            path: path.to_path_buf(),
            line,
            reason,
        };
        let (mut w, mut h) = (None, None);
        let mut markers = Vec::new();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() {
                continue;
            }
            if let Some(c) = line.strip_prefix('#') {
                if let Some((k, v)) = c.split_once('=') {
                    let v = v.trim();
                    let parse = |v: &str| {
                        v.parse::<u32>()
                            .map_err(|_| err(i + 1, format!("{} is not a whole number", v)))
                    };
                    match k.trim() {
                        "image_width" => w = Some(parse(v)?),
                        "image_height" => h = Some(parse(v)?),
                        _ => {}
                    }
                }
                continue;
            }
            if line.replace(' ', "") == HEADER {
                continue;
            }
            let f: Vec<&str> = line.split(',').map(str::trim).collect();
            if f.len() != 9 {
                return Err(err(
                    i + 1,
                    format!("{} fields, expected 9: {HEADER}", f.len()),
                ));
            }
            let int = |s: &str, what: &str| {
                s.parse::<u32>()
                    .map_err(|_| err(i + 1, format!("{what} {s:?} is not a whole number")))
            };
            let num = |s: &str, what: &str| {
                s.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| err(i + 1, format!("{what} {s:?} is not a finite number")))
            };
            markers.push(Marker {
                pole: int(f[0], "pole")?,
                marker: int(f[1], "marker")?,
                ground_m: [num(f[2], "x_m")?, num(f[3], "y_m")?, num(f[4], "z_m")?],
                left_px: [num(f[5], "u_left_px")?, num(f[6], "v_left_px")?],
                right_px: [num(f[7], "u_right_px")?, num(f[8], "v_right_px")?],
            });
        }
        let missing = |k: &str| FieldCalError::Invalid {
            path: path.to_path_buf(),
            reason: format!("no `# {k}=…` line: add the image size of the cameras"),
        };
        Ok(Self {
            image_width: w.ok_or_else(|| missing("image_width"))?,
            image_height: h.ok_or_else(|| missing("image_height"))?,
            markers,
            source: path.to_path_buf(),
        })
    }

    /// The CSV form (what `linescout sim poles` writes).
    pub fn to_csv(&self) -> String {
        let mut s = format!(
            "# linescout pole markers (docs/fieldcal.md)\n# image_width={}\n# image_height={}\n{HEADER}\n",
            self.image_width, self.image_height
        );
        for m in &self.markers {
            s.push_str(&format!(
                "{},{},{:.4},{:.4},{:.4},{:.3},{:.3},{:.3},{:.3}\n",
                m.pole,
                m.marker,
                m.ground_m[0],
                m.ground_m[1],
                m.ground_m[2],
                m.left_px[0],
                m.left_px[1],
                m.right_px[0],
                m.right_px[1]
            ));
        }
        s
    }

    /// Enough, finite, non-degenerate markers inside the images.
    pub fn check(&self) -> Result<()> {
        let bad = |reason: String| FieldCalError::Invalid {
            path: self.source.clone(),
            reason,
        };
        if self.image_width < 16 || self.image_height < 16 {
            return Err(bad(format!(
                "image size {}x{} is too small",
                self.image_width, self.image_height
            )));
        }
        let mut poles: Vec<u32> = self.markers.iter().map(|m| m.pole).collect();
        poles.sort_unstable();
        poles.dedup();
        if self.markers.len() < 12 || poles.len() < 4 {
            return Err(bad(format!(
                "{} markers on {} poles; the calibration needs at least 12 markers on 4 poles (the set-up: 25 poles × 4 markers)",
                self.markers.len(),
                poles.len()
            )));
        }
        let (w, h) = (self.image_width as f64, self.image_height as f64);
        for m in &self.markers {
            for (cam, p) in [("left", m.left_px), ("right", m.right_px)] {
                if !(p[0] >= -0.5 && p[0] < w && p[1] >= -0.5 && p[1] < h) {
                    return Err(bad(format!(
                        "pole {} marker {}: {cam} pixel ({:.1}, {:.1}) is outside the {}x{} image",
                        m.pole, m.marker, p[0], p[1], self.image_width, self.image_height
                    )));
                }
            }
        }
        // All markers on one vertical plane cannot fix a general camera (DLT needs non-coplanar points).
        let g: Vec<Point3<f64>> = self.markers.iter().map(|m| m.ground_point()).collect();
        let c = g
            .iter()
            .fold(nalgebra::Vector3::zeros(), |a, p| a + p.coords)
            / g.len() as f64;
        let mut cov = nalgebra::Matrix3::zeros();
        for p in &g {
            let d = p.coords - c;
            cov += d * d.transpose();
        }
        let ev = cov.symmetric_eigenvalues();
        let (lo, hi) = (ev.min(), ev.max());
        if hi <= 0.0 || lo / hi < 1e-6 {
            return Err(bad(
                "the markers are (nearly) coplanar: place the poles on a grid (several rows and columns), not in one line"
                    .into(),
            ));
        }
        Ok(())
    }
}
