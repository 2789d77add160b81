//! `linescout calibrate --field` (pole-ruler field calibration) and `linescout sim poles`.

use anyhow::{Context, Result};
use clap::Args;
use linescout::fieldcal::{self, FieldCalOptions, MarkerSet, PoleSim};
use std::path::{Path, PathBuf};

/// `linescout sim poles`: write a simulated marker file of the pole-ruler set-up.
#[derive(Args)]
pub struct SimPolesArgs {
    /// Marker file to write (CSV).
    #[arg(long)]
    pub out: PathBuf,
    /// Simulation parameters (TOML, the fields of `PoleSim`; missing fields take the defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Focal lengths of the two cameras (px): the gap the calibration has to close.
    #[arg(long)]
    pub f_left: Option<f64>,
    #[arg(long)]
    pub f_right: Option<f64>,
    /// Marker pixel noise, 1-σ (px).
    #[arg(long)]
    pub noise_px: Option<f64>,
    /// Ground slope rising away from the tower (deg).
    #[arg(long, allow_hyphen_values = true)]
    pub slope_deg: Option<f64>,
    /// Also write a folder of simulated tower pairs (manifest.json, left/, right/) for `linescout watch`.
    #[arg(long)]
    pub pairs: Option<PathBuf>,
    /// Frames in --pairs.
    #[arg(long, default_value_t = 3)]
    pub frames: usize,
    /// Conductor drawn in --pairs, ground frame "x1,y1,z1,x2,y2,z2" (m); default: 5 m high 26 m out rising
    /// to 9 m at 46 m.
    #[arg(long, value_delimiter = ',', num_args = 6, allow_hyphen_values = true)]
    pub conductor: Option<Vec<f64>>,
    #[arg(long)]
    pub json: bool,
}

pub fn sim_poles(a: SimPolesArgs) -> Result<()> {
    let mut cfg = match &a.config {
        Some(p) => toml::from_str::<PoleSim>(
            &std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?,
        )
        .with_context(|| {
            format!(
                "{}: not a pole-simulation TOML (fields of PoleSim, docs/fieldcal.md)",
                p.display()
            )
        })?,
        None => PoleSim::default(),
    };
    if let Some(v) = a.seed {
        cfg.seed = v;
    }
    if let Some(v) = a.f_left {
        cfg.f_left_px = v;
    }
    if let Some(v) = a.f_right {
        cfg.f_right_px = v;
    }
    if let Some(v) = a.noise_px {
        cfg.noise_px = v;
    }
    if let Some(v) = a.slope_deg {
        cfg.slope_forward_deg = v;
    }
    let (set, truth) = fieldcal::simulate_poles(&cfg);
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    std::fs::write(&a.out, set.to_csv())
        .with_context(|| format!("cannot write {}", a.out.display()))?;
    let c = truth.ground_from_left_cam.translation.vector;
    if let Some(dir) = &a.pairs {
        let v = a
            .conductor
            .clone()
            .unwrap_or(vec![-2.0, 26.0, 5.0, 3.0, 46.0, 9.0]);
        let seg = (
            nalgebra::Point3::new(v[0], v[1], v[2]),
            nalgebra::Point3::new(v[3], v[4], v[5]),
        );
        fieldcal::write_tower_pairs(&cfg, dir, a.frames, Some(seg))?;
        tracing::info!(dir = %dir.display(), frames = a.frames, "tower pairs written");
    }
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "markers": set.markers.len(),
                "out": a.out.display().to_string(),
                "f_left_px": cfg.f_left_px,
                "f_right_px": cfg.f_right_px,
                "left_cam_in_ground_m": [c.x, c.y, c.z],
                "config": cfg,
            })
        );
    } else {
        println!(
            "{} markers written to {} (f_left {:.1} px, f_right {:.1} px, noise {:.2} px, left camera at ({:.2}, {:.2}, {:.2}) m)",
            set.markers.len(),
            a.out.display(),
            cfg.f_left_px,
            cfg.f_right_px,
            cfg.noise_px,
            c.x,
            c.y,
            c.z
        );
    }
    Ok(())
}

/// Default ground-transform path next to the rig: `rig.yml` → `rig.ground.json`.
pub fn default_ground_path(rig: &Path) -> PathBuf {
    rig.with_extension("ground.json")
}

pub fn calibrate_field(
    markers: &Path,
    out: &Path,
    ground_out: Option<PathBuf>,
    (beta, tol_px, tie_break): (f64, f64, f64),
    json: bool,
) -> Result<()> {
    let set = MarkerSet::load(markers)?;
    let opt = FieldCalOptions {
        beta,
        tol_px,
        tie_break,
        ..Default::default()
    };
    let report = fieldcal::run_field_calibration(&set, &opt)
        .with_context(|| format!("field calibration of {} failed", markers.display()))?;
    let ground_out = ground_out.unwrap_or_else(|| default_ground_path(out));
    report.rig.save(out).context("could not write the rig")?;
    report
        .ground
        .save(&ground_out)
        .context("could not write the ground transform")?;
    if json {
        let mut v = serde_json::to_value(&report)?;
        if let Some(o) = v.as_object_mut() {
            o.insert("rig_file".into(), out.display().to_string().into());
            o.insert(
                "ground_file".into(),
                ground_out.display().to_string().into(),
            );
            o.insert(
                "ground_from_left_cam".into(),
                serde_json::to_value(&report.ground)?,
            );
        }
        println!("{v}");
        return Ok(());
    }
    println!(
        "{} markers on {} poles; focal-length equalisation (β = {beta}, stop at |f_l − f_r| ≤ {tol_px} px):",
        report.markers, report.poles
    );
    println!("iter  k          f_left px  f_right px  gap px    RMS right px");
    for r in &report.iterations {
        println!(
            "{:>4}  {:.7}  {:>9.2}  {:>10.2}  {:>+8.3}  {:>8.3}",
            r.iteration, r.k, r.f_left_px, r.f_right_px, r.gap_px, r.rms_right_px
        );
    }
    println!(
        "converged after {} calibrations, k = {:.6}; RMS left {:.3} px right {:.3} px; baseline {:.4} m",
        report.converged_after,
        report.right_scale_k,
        report.rms_left_px,
        report.rms_right_px,
        report.baseline_m
    );
    println!("\nmax pole deviation H_max (eq. 5) after the ground fit:");
    println!("model            minimax H_max m  mean m   least-squares H_max m  reconstruction");
    for d in &report.deviations {
        println!(
            "{:<16} {:>15.3}  {:>6.3}   {:>21.3}  {}",
            d.model, d.h_max_m, d.h_mean_m, d.h_max_least_squares_m, d.what
        );
    }
    let g = &report.ground;
    println!(
        "\nground_from_left_cam: angles x {:.3}° y {:.3}° z {:.3}°, translation ({:.3}, {:.3}, {:.3}) m",
        g.angles_deg[0],
        g.angles_deg[1],
        g.angles_deg[2],
        g.translation_m[0],
        g.translation_m[1],
        g.translation_m[2]
    );
    println!(
        "rig written to {}, ground transform to {}",
        out.display(),
        ground_out.display()
    );
    Ok(())
}
