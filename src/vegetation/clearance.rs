//! The clearance table: minimum vegetation clearance distance (MVCD) by voltage, altitude correction,
//! utility margin, and the severity of a measured clearance. Values live in TOML
//! (`assets/clearance/fac003.toml`, the default); see docs/vegetation.md for where they come from.

use super::VegetationError;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const FT_TO_M: f64 = 0.3048;

/// The default table (NERC FAC-003-4 Table 2 rows that could be checked), compiled in so the stage works
/// without the asset folder.
pub const DEFAULT_TABLE_TOML: &str = include_str!("../../assets/clearance/fac003.toml");

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MvcdRow {
    pub kv: f64,
    pub ft: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AltitudeBand {
    pub up_to_m: f64,
    pub factor: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClearanceTable {
    pub standard: String,
    pub utility_margin_m: f64,
    pub warning_band_m: f64,
    #[serde(default = "yes")]
    pub round_voltage_up: bool,
    pub mvcd: Vec<MvcdRow>,
    pub altitude: Vec<AltitudeBand>,
}

fn yes() -> bool {
    true
}

/// The clearance a line needs at its voltage and altitude.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Requirement {
    /// Tabulated voltage row used.
    pub table_kv: f64,
    pub mvcd_sea_level_m: f64,
    pub altitude_factor: f64,
    /// MVCD at the line's altitude.
    pub mvcd_m: f64,
    /// MVCD + utility margin: what the utility must keep.
    pub required_m: f64,
    pub warning_band_m: f64,
}

/// How a measured clearance compares with the requirement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClearanceSeverity {
    Ok,
    /// Within `warning_band_m` above the required clearance.
    Warning,
    /// Closer than the required clearance (MVCD + margin).
    Violation,
}

impl ClearanceSeverity {
    /// The journal/report spelling (`attrs.severity`).
    pub fn journal_str(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::Warning => "warning",
            Self::Violation => "critical",
        }
    }
}

impl Requirement {
    pub fn classify(&self, distance_m: f64) -> ClearanceSeverity {
        if distance_m < self.required_m {
            ClearanceSeverity::Violation
        } else if distance_m < self.required_m + self.warning_band_m {
            ClearanceSeverity::Warning
        } else {
            ClearanceSeverity::Ok
        }
    }
    /// Inside the MVCD itself (a FAC-003 sustained-encroachment condition, not just the utility margin).
    pub fn inside_mvcd(&self, distance_m: f64) -> bool {
        distance_m < self.mvcd_m
    }
}

impl ClearanceTable {
    pub fn parse(text: &str, origin: &str) -> Result<Self, VegetationError> {
        let t: Self = toml::from_str(text).map_err(|e| VegetationError::Table {
            origin: origin.into(),
            reason: format!("{e}"),
        })?;
        t.validate(origin)?;
        Ok(t)
    }

    pub fn load(path: &Path) -> Result<Self, VegetationError> {
        let text = std::fs::read_to_string(path).map_err(|e| VegetationError::Table {
            origin: path.display().to_string(),
            reason: format!("cannot read ({e}); the default is assets/clearance/fac003.toml"),
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    pub fn default_fac003() -> Self {
        // The compiled-in asset is checked by a test; a failure here is a build defect.
        Self::parse(
            DEFAULT_TABLE_TOML,
            "assets/clearance/fac003.toml (built in)",
        )
        .unwrap_or_else(|e| panic!("built-in clearance table is invalid: {e}"))
    }

    fn validate(&self, origin: &str) -> Result<(), VegetationError> {
        let bad = |reason: String| {
            Err(VegetationError::Table {
                origin: origin.into(),
                reason,
            })
        };
        if self.mvcd.is_empty() {
            return bad("no [[mvcd]] rows".into());
        }
        if self.altitude.is_empty() {
            return bad("no [[altitude]] bands (give at least one with factor = 1.0)".into());
        }
        for r in &self.mvcd {
            if !(r.kv > 0.0 && r.ft > 0.0 && r.kv.is_finite() && r.ft.is_finite()) {
                return bad(format!(
                    "mvcd row kv = {}, ft = {}: both must be > 0",
                    r.kv, r.ft
                ));
            }
        }
        let mut last = f64::NEG_INFINITY;
        for b in &self.altitude {
            if !(b.up_to_m > last && b.factor >= 1.0 && b.factor.is_finite()) {
                return bad(format!(
                    "altitude band up_to_m = {}, factor = {}: bands must rise and factors be >= 1",
                    b.up_to_m, b.factor
                ));
            }
            last = b.up_to_m;
        }
        if !(self.utility_margin_m >= 0.0 && self.warning_band_m >= 0.0) {
            return bad("utility_margin_m and warning_band_m must be >= 0".into());
        }
        Ok(())
    }

    /// The requirement for a line of `voltage_kv` at `altitude_m` AMSL.
    pub fn requirement(
        &self,
        voltage_kv: f64,
        altitude_m: f64,
    ) -> Result<Requirement, VegetationError> {
        let mut rows = self.mvcd.clone();
        rows.sort_by(|a, b| a.kv.total_cmp(&b.kv));
        let exact = rows.iter().find(|r| (r.kv - voltage_kv).abs() < 0.5);
        let row = match exact {
            Some(r) => r,
            None if self.round_voltage_up => {
                rows.iter().find(|r| r.kv >= voltage_kv).ok_or_else(|| {
                    VegetationError::NoClearanceRow {
                        voltage_kv,
                        reason: format!(
                            "above the highest tabulated voltage ({} kV)",
                            rows.last().map_or(0.0, |r| r.kv)
                        ),
                    }
                })?
            }
            None => {
                return Err(VegetationError::NoClearanceRow {
                    voltage_kv,
                    reason: "not tabulated and round_voltage_up = false".into(),
                })
            }
        };
        let band = self
            .altitude
            .iter()
            .find(|b| altitude_m <= b.up_to_m)
            .ok_or(VegetationError::NoAltitudeBand {
                altitude_m,
                top_m: self.altitude.last().map_or(0.0, |b| b.up_to_m),
            })?;
        let mvcd0 = row.ft * FT_TO_M;
        let mvcd = mvcd0 * band.factor;
        Ok(Requirement {
            table_kv: row.kv,
            mvcd_sea_level_m: mvcd0,
            altitude_factor: band.factor,
            mvcd_m: mvcd,
            required_m: mvcd + self.utility_margin_m,
            warning_band_m: self.warning_band_m,
        })
    }
}
