//! The clearance table: FAC-003 rows, voltage rounding, altitude correction, utility margin, severities,
//! and errors that name the table and say what to add.

use linescout::vegetation::clearance::FT_TO_M;
use linescout::vegetation::{ClearanceSeverity, ClearanceTable};

#[test]
fn default_table_has_the_checked_fac003_rows() {
    let t = ClearanceTable::default_fac003();
    for (kv, ft) in [(230.0, 4.0), (345.0, 4.3), (500.0, 7.0), (765.0, 11.6)] {
        let r = t.requirement(kv, 100.0).unwrap();
        assert!((r.mvcd_m - ft * FT_TO_M).abs() < 1e-9, "{kv} kV: {r:?}");
        assert_eq!(r.altitude_factor, 1.0);
        assert!((r.required_m - (r.mvcd_m + t.utility_margin_m)).abs() < 1e-12);
    }
    // The paper quotes 1.22 m (230 kV) and 2.13 m (500 kV).
    assert!((t.requirement(230.0, 0.0).unwrap().mvcd_m - 1.22).abs() < 0.005);
    assert!((t.requirement(500.0, 0.0).unwrap().mvcd_m - 2.13).abs() < 0.005);
}

#[test]
fn untabulated_voltages_round_up_or_are_refused() {
    let t = ClearanceTable::default_fac003();
    let r = t.requirement(220.0, 0.0).unwrap();
    assert_eq!(r.table_kv, 230.0);
    let e = t.requirement(800.0, 0.0).unwrap_err().to_string();
    assert!(e.contains("800") && e.contains("[[mvcd]]"), "{e}");
    let e = t.requirement(138.0, 0.0).unwrap();
    assert_eq!(e.table_kv, 230.0, "below the lowest row rounds up to it");
    let strict = ClearanceTable::parse(
        "standard = \"x\"\nutility_margin_m = 1.0\nwarning_band_m = 1.0\nround_voltage_up = false\n\
         [[mvcd]]\nkv = 230.0\nft = 4.0\n[[altitude]]\nup_to_m = 500.0\nfactor = 1.0\n",
        "strict.toml",
    )
    .unwrap();
    assert!(strict.requirement(220.0, 0.0).is_err());
    assert!(strict.requirement(230.0, 0.0).is_ok());
}

#[test]
fn altitude_bands_scale_the_mvcd_not_the_margin() {
    let t = ClearanceTable::parse(
        "standard = \"test\"\nutility_margin_m = 2.0\nwarning_band_m = 1.0\n\
         [[mvcd]]\nkv = 500.0\nft = 7.0\n\
         [[altitude]]\nup_to_m = 1000.0\nfactor = 1.0\n\
         [[altitude]]\nup_to_m = 2000.0\nfactor = 1.2\n",
        "test.toml",
    )
    .unwrap();
    let lo = t.requirement(500.0, 999.0).unwrap();
    let hi = t.requirement(500.0, 1500.0).unwrap();
    assert_eq!(lo.altitude_factor, 1.0);
    assert_eq!(hi.altitude_factor, 1.2);
    assert!((hi.mvcd_m - 1.2 * 7.0 * FT_TO_M).abs() < 1e-9);
    assert!((hi.required_m - hi.mvcd_m - 2.0).abs() < 1e-9);
    let e = t.requirement(500.0, 2500.0).unwrap_err().to_string();
    assert!(e.contains("2500") && e.contains("altitude"), "{e}");
}

#[test]
fn severities_follow_required_clearance_and_warning_band() {
    let t = ClearanceTable::default_fac003();
    let r = t.requirement(230.0, 0.0).unwrap();
    assert_eq!(
        r.classify(r.required_m - 0.01),
        ClearanceSeverity::Violation
    );
    assert_eq!(r.classify(r.required_m + 0.01), ClearanceSeverity::Warning);
    assert_eq!(
        r.classify(r.required_m + r.warning_band_m + 0.01),
        ClearanceSeverity::Ok
    );
    assert!(r.inside_mvcd(r.mvcd_m - 0.01) && !r.inside_mvcd(r.mvcd_m + 0.01));
    assert_eq!(ClearanceSeverity::Violation.journal_str(), "critical");
}

#[test]
fn bad_tables_are_explained() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "standard = \"x\"\nutility_margin_m = 1.0\nwarning_band_m = 1.0\nmvcd = []\naltitude = []\n").unwrap();
    let e = ClearanceTable::load(&p).unwrap_err().to_string();
    assert!(e.contains("bad.toml") && e.contains("mvcd"), "{e}");
    std::fs::write(&p, "standard = \"x\"\nutility_margin = 1.0\n").unwrap();
    let e = ClearanceTable::load(&p).unwrap_err().to_string();
    assert!(e.contains("bad.toml"), "{e}");
    let e = ClearanceTable::load(&dir.path().join("missing.toml"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("missing.toml") && e.contains("fac003.toml"),
        "{e}"
    );
    std::fs::write(
        &p,
        "standard = \"x\"\nutility_margin_m = 1.0\nwarning_band_m = 1.0\n[[mvcd]]\nkv = 230.0\nft = 4.0\n\
         [[altitude]]\nup_to_m = 900.0\nfactor = 1.0\n[[altitude]]\nup_to_m = 500.0\nfactor = 1.1\n",
    )
    .unwrap();
    let e = ClearanceTable::load(&p).unwrap_err().to_string();
    assert!(e.contains("bands must rise"), "{e}");
}
