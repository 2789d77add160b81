//! The report's drawings as SVG text, inlined in the HTML and converted to vector PDF (usvg): the track
//! map (flown track, line and towers, numbered findings, scale bar, north arrow; no tiles) and the GPS
//! quality chart. Only plain SVG 1.1 features usvg renders: no CSS, no unicode arrows.

use super::gis::xml_escape as esc;
use super::model::Model;
use super::utc;
use crate::journal::{metres_per_degree, FindingKind, Severity};
use std::fmt::Write;

pub const MAP_W: f64 = 900.0;
pub const MAP_H: f64 = 560.0;
pub const CHART_W: f64 = 900.0;
pub const CHART_H: f64 = 200.0;
const FONT: &str = "DejaVu Sans";

pub fn severity_colour(kind: FindingKind, s: Severity) -> &'static str {
    match (kind, s) {
        (_, Severity::Critical) => "#b3001b",
        (_, Severity::Warning) => "#d98200",
        (FindingKind::Insulator, _) => "#1f5fa8",
        (FindingKind::Conductor, _) => "#6a3d9a",
        (FindingKind::Vegetation, _) => "#1f7a3a",
    }
}

/// Draws a legend symbol at an x position.
type LegendSymbol = Box<dyn Fn(f64) -> String>;

/// A round length (1, 2, 5 × 10^k) not above `target`.
fn round_length(target: f64) -> f64 {
    let mag = 10f64.powf(target.max(1e-3).log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .filter(|l| *l <= target)
        .fold(mag, f64::max)
}

/// The map, or None when there is nothing with a position (no track, no towers, no findings).
pub fn map_svg(m: &Model) -> Option<String> {
    // The view covers what was flown and found; the line runs on beyond it (clipped) — a flight often
    // inspects a few towers of a long line. Only without either does the line set the view.
    let mut geo: Vec<(f64, f64)> = m.items.iter().map(|i| (i.f.lat_deg, i.f.lon_deg)).collect();
    if let Some(t) = &m.track {
        geo.extend(t.points.iter().map(|p| (p.lat_deg, p.lon_deg)));
    }
    if let Some(l) = &m.line {
        if geo.is_empty() {
            geo.extend(l.towers.iter().map(|t| (t.lat_deg, t.lon_deg)));
        } else {
            // Towers the flight came near (the inspected ones) are in view too.
            let (mlat, mlon) = metres_per_degree(geo[0].0);
            let near: Vec<(f64, f64)> = l
                .towers
                .iter()
                .map(|t| (t.lat_deg, t.lon_deg))
                .filter(|t| {
                    geo.iter()
                        .any(|g| ((g.0 - t.0) * mlat).hypot((g.1 - t.1) * mlon) < 80.0)
                })
                .collect();
            geo.extend(near);
        }
    }
    if geo.is_empty() {
        return None;
    }
    let lat0 = geo.iter().map(|g| g.0).sum::<f64>() / geo.len() as f64;
    let lon0 = geo.iter().map(|g| g.1).sum::<f64>() / geo.len() as f64;
    let (mlat, mlon) = metres_per_degree(lat0);
    // Local east/north metres; fine for the few kilometres of one flight.
    let en = |lat: f64, lon: f64| ((lon - lon0) * mlon, (lat - lat0) * mlat);
    let pts: Vec<(f64, f64)> = geo.iter().map(|g| en(g.0, g.1)).collect();
    let (pad_l, pad_r, pad_t, pad_b) = (40.0, 60.0, 40.0, 70.0);
    let (minx, maxx) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
    let (miny, maxy) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.1), a.1.max(p.1)));
    let (aw, ah) = (MAP_W - pad_l - pad_r, MAP_H - pad_t - pad_b);
    // Metres per pixel, the same on both axes (north up, true shape).
    let mpp = ((maxx - minx) / aw).max((maxy - miny) / ah).max(0.05);
    let ox = pad_l + (aw - (maxx - minx) / mpp) / 2.0;
    let oy = pad_t + (ah - (maxy - miny) / mpp) / 2.0;
    let sx = |x: f64| ox + (x - minx) / mpp;
    let sy = |y: f64| oy + (maxy - y) / mpp;
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" viewBox=\"0 0 {MAP_W} {MAP_H}\" width=\"{MAP_W}\" height=\"{MAP_H}\" font-family=\"{FONT}\" font-size=\"12\" id=\"trackmap\"><rect x=\"0\" y=\"0\" width=\"{MAP_W}\" height=\"{MAP_H}\" fill=\"#fbfcfd\" stroke=\"#c9d3dd\"/>"
    );
    // The line: spans and towers.
    if let Some(l) = &m.line {
        let tp: Vec<(f64, f64)> = l.towers.iter().map(|t| en(t.lat_deg, t.lon_deg)).collect();
        let poly: Vec<String> = tp
            .iter()
            .map(|p| format!("{:.1},{:.1}", sx(p.0), sy(p.1)))
            .collect();
        let _ = write!(
            s,
            "<polyline fill=\"none\" stroke=\"#8a8f96\" stroke-width=\"4\" stroke-linejoin=\"round\" points=\"{}\"/>",
            poly.join(" ")
        );
        for (t, p) in l.towers.iter().zip(&tp) {
            let _ = write!(
                s,
                "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"10\" height=\"10\" fill=\"#2b2f36\"/><text x=\"{:.1}\" y=\"{:.1}\" font-weight=\"bold\" stroke=\"#fff\" stroke-width=\"3\" paint-order=\"stroke\">{}</text>",
                sx(p.0) - 5.0,
                sy(p.1) - 5.0,
                sx(p.0) + 8.0,
                sy(p.1) + 18.0,
                esc(&t.id)
            );
        }
    }
    // The flown track.
    if let Some(t) = m.track.as_ref().filter(|t| t.points.len() >= 2) {
        let poly: Vec<String> = t
            .points
            .iter()
            .map(|p| {
                let q = en(p.lat_deg, p.lon_deg);
                format!("{:.1},{:.1}", sx(q.0), sy(q.1))
            })
            .collect();
        let _ = write!(
            s,
            "<polyline fill=\"none\" stroke=\"#2f7fd8\" stroke-width=\"1.6\" stroke-opacity=\"0.85\" stroke-linejoin=\"round\" points=\"{}\"/>",
            poly.join(" ")
        );
        let a = t.points[0];
        let b = t.points[t.points.len() - 1];
        let (ax, ay) = en(a.lat_deg, a.lon_deg);
        let (bx, by) = en(b.lat_deg, b.lon_deg);
        let _ = write!(
            s,
            "<path d=\"M{:.1},{:.1} l7,12 l-14,0 z\" fill=\"#1f7a3a\"><title>take-off</title></path><circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"5\" fill=\"none\" stroke=\"#2b2f36\" stroke-width=\"2\"><title>landing</title></circle>",
            sx(ax),
            sy(ay) - 7.0,
            sx(bx),
            sy(by)
        );
    }
    // Findings, numbered as in the tables; labels alternate sides so neighbours stay readable.
    for (k, it) in m.items.iter().enumerate() {
        let (x, y) = en(it.f.lat_deg, it.f.lon_deg);
        let col = severity_colour(it.f.kind, it.severity);
        let (dx, anchor) = if k % 2 == 0 {
            (9.0, "start")
        } else {
            (-9.0, "end")
        };
        let _ = write!(
            s,
            "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"6\" fill=\"{col}\" stroke=\"#fff\" stroke-width=\"1.5\"><title>{}</title></circle><text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"{anchor}\" font-weight=\"bold\" fill=\"{col}\" stroke=\"#fff\" stroke-width=\"3\" paint-order=\"stroke\">{}</text>",
            sx(x),
            sy(y),
            esc(&it.f.id),
            sx(x) + dx,
            sy(y) - 5.0 + 10.0 * (k % 3) as f64 - 5.0,
            it.n
        );
    }
    // Scale bar: a round length near a fifth of the width, with its two halves.
    let len_m = round_length(aw * mpp / 5.0);
    let px = len_m / mpp;
    let (bx, by) = (pad_l, MAP_H - 22.0);
    let _ = write!(
        s,
        "<rect x=\"{bx}\" y=\"{by}\" width=\"{:.1}\" height=\"6\" fill=\"#2b2f36\"/><rect x=\"{:.1}\" y=\"{by}\" width=\"{:.1}\" height=\"6\" fill=\"#fff\" stroke=\"#2b2f36\"/><text x=\"{bx}\" y=\"{:.1}\">0</text><text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{} m</text>",
        px / 2.0,
        bx + px / 2.0,
        px / 2.0,
        by - 4.0,
        bx + px,
        by - 4.0,
        len_m
    );
    // North arrow.
    let (nx, ny) = (MAP_W - 40.0, 26.0);
    let _ = write!(
        s,
        "<path d=\"M{nx},{ny} l10,28 l-10,-7 l-10,7 z\" fill=\"#2b2f36\"/><text x=\"{nx}\" y=\"{:.1}\" text-anchor=\"middle\" font-weight=\"bold\">N</text>",
        ny + 44.0
    );
    // Legend: each entry's symbol is drawn at the running x.
    let mut lx = bx + px + 60.0;
    let ly = MAP_H - 16.0;
    let mut entries: Vec<(LegendSymbol, &str)> = Vec::new();
    if m.track.is_some() {
        entries.push((
            Box::new(move |x| format!("<line x1=\"{x:.1}\" y1=\"{ly}\" x2=\"{:.1}\" y2=\"{ly}\" stroke=\"#2f7fd8\" stroke-width=\"2\"/>", x + 12.0)),
            "flown track",
        ));
    }
    if m.line.is_some() {
        entries.push((
            Box::new(move |x| {
                format!(
                    "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"9\" height=\"9\" fill=\"#2b2f36\"/>",
                    x + 1.0,
                    ly - 4.5
                )
            }),
            "tower / span",
        ));
    }
    for (label, col) in [
        (
            "insulator",
            severity_colour(FindingKind::Insulator, Severity::Info),
        ),
        (
            "conductor",
            severity_colour(FindingKind::Conductor, Severity::Info),
        ),
        (
            "vegetation",
            severity_colour(FindingKind::Vegetation, Severity::Info),
        ),
        (
            "warning",
            severity_colour(FindingKind::Insulator, Severity::Warning),
        ),
        (
            "critical",
            severity_colour(FindingKind::Insulator, Severity::Critical),
        ),
    ] {
        entries.push((
            Box::new(move |x| {
                format!(
                    "<circle cx=\"{:.1}\" cy=\"{ly}\" r=\"5\" fill=\"{col}\"/>",
                    x + 6.0
                )
            }),
            label,
        ));
    }
    for (sym, label) in entries {
        let _ = write!(
            s,
            "{}<text x=\"{:.1}\" y=\"{:.1}\">{label}</text>",
            sym(lx),
            lx + 16.0,
            ly + 4.0
        );
        lx += 26.0 + 7.2 * label.len() as f64;
    }
    s.push_str("</svg>");
    Some(s)
}

/// "0.005", "0.25", "2": enough decimals for 1-2-5 steps, no trailing zeros.
fn tick_label(v: f64) -> String {
    let t = format!("{v:.4}");
    let t = t.trim_end_matches('0').trim_end_matches('.');
    if t.is_empty() {
        "0".into()
    } else {
        t.to_string()
    }
}

/// GPS h_acc (line, left axis) and fix type (steps, right axis) over the flight; None without samples.
pub fn gps_svg(m: &Model) -> Option<String> {
    if m.hacc.len() < 2 && m.fix.len() < 2 {
        return None;
    }
    let ts = m.hacc.iter().map(|h| h.0).chain(m.fix.iter().map(|f| f.0));
    let (t0, t1) = ts.fold((i64::MAX, i64::MIN), |a, t| (a.0.min(t), a.1.max(t)));
    let (pl, pr, pt, pb) = (52.0, 70.0, 24.0, 34.0);
    let (w, h) = (CHART_W - pl - pr, CHART_H - pt - pb);
    // Axis top: the smallest 1, 2, 5 × 10^k at or above the worst h_acc.
    let worst = m.hacc.iter().map(|x| x.1).fold(0.01, f64::max);
    let mag = 10f64.powf(worst.log10().floor());
    let amax = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|k| k * mag)
        .find(|v| *v >= worst)
        .unwrap_or(10.0 * mag);
    let x = |t: i64| pl + (t - t0) as f64 / ((t1 - t0).max(1) as f64) * w;
    let ya = |a: f64| pt + h - a / amax * h;
    let yf = |f: u8| pt + h - f.min(6) as f64 / 6.0 * h;
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" viewBox=\"0 0 {CHART_W} {CHART_H}\" width=\"{CHART_W}\" height=\"{CHART_H}\" font-family=\"{FONT}\" font-size=\"11\" id=\"gpschart\"><rect x=\"0\" y=\"0\" width=\"{CHART_W}\" height=\"{CHART_H}\" fill=\"#fff\" stroke=\"#c9d3dd\"/>"
    );
    for k in 0..=4 {
        let a = amax * k as f64 / 4.0;
        let _ = write!(
            s,
            "<line x1=\"{pl}\" y1=\"{y:.1}\" x2=\"{:.1}\" y2=\"{y:.1}\" stroke=\"#e3e8ee\"/><text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>",
            pl + w,
            pl - 4.0,
            ya(a) + 4.0,
            tick_label(a),
            y = ya(a)
        );
    }
    for f in [0u8, 3, 6] {
        let _ = write!(
            s,
            "<text x=\"{:.1}\" y=\"{:.1}\" fill=\"#a65b00\">{}</text>",
            pl + w + 4.0,
            yf(f) + 4.0,
            super::model::fix_name(f)
        );
    }
    if m.fix.len() >= 2 {
        let mut d = String::new();
        for (k, (t, f)) in m.fix.iter().enumerate() {
            if k == 0 {
                let _ = write!(d, "M{:.1},{:.1}", x(*t), yf(*f));
            } else {
                let _ = write!(d, " H{:.1} V{:.1}", x(*t), yf(*f));
            }
        }
        let _ = write!(
            s,
            "<path d=\"{d}\" fill=\"none\" stroke=\"#d98200\" stroke-width=\"1.2\" stroke-dasharray=\"4 2\"/>"
        );
    }
    if m.hacc.len() >= 2 {
        let pts: Vec<String> = m
            .hacc
            .iter()
            .map(|(t, a)| format!("{:.1},{:.1}", x(*t), ya(*a)))
            .collect();
        let _ = write!(
            s,
            "<polyline fill=\"none\" stroke=\"#1f5fa8\" stroke-width=\"1.5\" points=\"{}\"/>",
            pts.join(" ")
        );
    }
    let _ = write!(
        s,
        "<text x=\"{pl}\" y=\"15\" fill=\"#1f5fa8\" font-weight=\"bold\">GPS h_acc (m)</text><text x=\"{:.1}\" y=\"15\" text-anchor=\"end\" fill=\"#a65b00\" font-weight=\"bold\">fix type (dashed)</text><text x=\"{pl}\" y=\"{:.1}\">{}</text><text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{} UTC</text></svg>",
        pl + w,
        CHART_H - 10.0,
        utc(t0),
        pl + w,
        CHART_H - 10.0,
        utc(t1)
    );
    Some(s)
}
