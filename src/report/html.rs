//! `report.html`: one self-contained page (inline CSS and SVG; evidence thumbnails by relative path),
//! readable on a phone and a desktop. Renders [`Model`], as the PDF does.

use super::gis::xml_escape as esc;
use super::model::{attr, severity_word, Item, Model};
use super::svg;
use super::utc;
use crate::journal::{Finding, FindingKind, Severity};
use std::fmt::Write;

const CSS: &str = r#"
body{font-family:"DejaVu Sans",Helvetica,Arial,sans-serif;margin:0;color:#1d2430;background:#f4f6f8}
main{max-width:1100px;margin:auto;padding:12px 16px 40px}
h1{font-size:1.5em;margin:.4em 0}h2{font-size:1.15em;margin:1.4em 0 .4em;border-bottom:2px solid #c9d3dd;padding-bottom:3px}
.cards{display:flex;flex-wrap:wrap;gap:10px}.card{background:#fff;border-radius:6px;padding:8px 12px;box-shadow:0 1px 2px #0002;min-width:120px}
.card b{display:block;font-size:1.4em}.crit{color:#b3001b}.warn{color:#a65b00}.ok{color:#1f7a3a}
.tw{overflow-x:auto;background:#fff;border-radius:6px;box-shadow:0 1px 2px #0002}
table{border-collapse:collapse;width:100%;font-size:.9em}th,td{padding:5px 8px;border-bottom:1px solid #e3e8ee;text-align:left;white-space:nowrap}
th{background:#e9eef3}td.n{text-align:right;font-variant-numeric:tabular-nums}table.kv td{white-space:normal}
img.th{height:56px;border-radius:3px}svg{width:100%;height:auto;display:block}
.note{color:#555;font-size:.9em}
"#;

fn sev_class(s: Severity) -> &'static str {
    match s {
        Severity::Critical => "crit",
        Severity::Warning => "warn",
        Severity::Info => "ok",
    }
}

fn kv_table(h: &mut String, id: &str, rows: &[(String, String)]) {
    let _ = write!(h, "<div class=\"tw\"><table class=\"kv\" id=\"{id}\">");
    for (k, v) in rows {
        let _ = write!(h, "<tr><th>{}</th><td>{}</td></tr>", esc(k), esc(v));
    }
    h.push_str("</table></div>");
}

/// Render the page. `prefix` leads from the report folder to the flight folder; `missing(rel)` says whether
/// an evidence file is absent.
pub fn render(m: &Model, prefix: &str, missing: &dyn Fn(&str) -> bool) -> String {
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><meta name=\"viewport\" content=\"width=device-width,initial-scale=1\"><title>Inspection report — {}</title><style>{CSS}</style></head><body><main>",
        esc(&m.flight)
    );
    let _ = write!(h, "<h1>Inspection report — {}</h1>", esc(&m.flight));

    h.push_str("<h2>Flight</h2>");
    kv_table(&mut h, "flight", &m.summary);

    // Severity summary: cards, then findings by severity and kind.
    let sev = m.severity_table();
    let total = |s: Severity| sev.iter().find(|r| r.0 == s).map_or(0, |r| r.1[4]);
    let by = |k: FindingKind| m.of_kind(k).count();
    h.push_str("<h2>Summary</h2><div class=\"cards\">");
    for (label, n, cls) in [
        ("Critical", total(Severity::Critical), "crit"),
        ("Warning", total(Severity::Warning), "warn"),
        ("Insulators", by(FindingKind::Insulator), ""),
        ("Conductors", by(FindingKind::Conductor), ""),
        ("Vegetation", by(FindingKind::Vegetation), ""),
        ("Alarms", m.alarms.len(), ""),
    ] {
        let _ = write!(
            h,
            "<div class=\"card\"><b class=\"{cls}\">{n}</b>{label}</div>"
        );
    }
    h.push_str("</div>");
    if m.items.is_empty() {
        h.push_str("<p><b>No findings were made on this flight.</b></p>");
    }
    h.push_str("<p></p><div class=\"tw\"><table id=\"severity\"><thead><tr><th>Severity</th><th>Insulators</th><th>Conductors</th><th>Vegetation</th><th>Other alarms</th><th>Total</th></tr></thead><tbody>");
    for (s, row) in &sev {
        let _ = write!(
            h,
            "<tr><td class=\"{}\">{}</td>",
            sev_class(*s),
            severity_word(*s)
        );
        for v in row {
            let _ = write!(h, "<td class=\"n\">{v}</td>");
        }
        h.push_str("</tr>");
    }
    h.push_str("</tbody></table></div>");

    // Map.
    h.push_str("<h2>Map</h2>");
    match svg::map_svg(m) {
        Some(s) => {
            h.push_str("<div class=\"tw\">");
            h.push_str(&s);
            h.push_str("</div>");
            let what = match (&m.track, &m.line) {
                (Some(_), Some(_)) => {
                    "flown track from the telemetry log, the line's towers and spans"
                }
                (Some(_), None) => {
                    "flown track from the telemetry log (no line file: towers not drawn)"
                }
                (None, Some(_)) => {
                    "the line's towers and spans (no telemetry log: track not drawn)"
                }
                (None, None) => "findings only (no telemetry log, no line file)",
            };
            let _ = write!(
                h,
                "<p class=\"note\">North up, local projection, no background map; {what}. Numbers are the findings' numbers (#) in the tables, in order along the line.</p>"
            );
        }
        None => h.push_str("<p>Nothing to draw: no track, towers or findings.</p>"),
    }

    // Tables.
    let ins: Vec<&Item> = m.of_kind(FindingKind::Insulator).collect();
    if !ins.is_empty() {
        h.push_str("<h2>Insulators</h2><div class=\"tw\"><table id=\"insulators\"><thead><tr><th>#</th><th>ID</th><th>Tower/span</th><th>Type</th><th>Latitude</th><th>Longitude</th><th>Alt m</th><th>±h m</th><th>±v m</th><th>Caps</th><th>Confidence</th><th>Sightings</th><th>Evidence</th></tr></thead><tbody>");
        for it in ins {
            let f = it.f;
            let _ = write!(
                h,
                "<tr><td class=\"n\">{}</td><td>{}</td><td>{}</td><td>{}</td><td class=\"n\">{:.7}</td><td class=\"n\">{:.7}</td><td class=\"n\">{:.2}</td><td class=\"n\">{:.2}</td><td class=\"n\">{:.2}</td><td class=\"n\">{}</td><td class=\"n\">{:.2}</td><td class=\"n\">{}</td><td>{}</td></tr>",
                it.n,
                esc(&f.id),
                esc(&Model::place_label(it)),
                esc(&attr(f, &["type", "insulator_type"])),
                f.lat_deg,
                f.lon_deg,
                f.alt_m,
                f.sigma_h_m,
                f.sigma_v_m,
                esc(&attr(f, &["caps", "cap_count"])),
                f.best_confidence,
                f.sightings,
                thumb(f, prefix, missing)
            );
        }
        h.push_str("</tbody></table></div>");
    }
    let con: Vec<&Item> = m.of_kind(FindingKind::Conductor).collect();
    if !con.is_empty() {
        h.push_str("<h2>Conductor heights</h2><div class=\"tw\"><table id=\"conductors\"><thead><tr><th>#</th><th>ID</th><th>Span</th><th>Lowest point alt m</th><th>Height above ground m</th><th>±v m</th><th>Sightings</th></tr></thead><tbody>");
        for it in con {
            let f = it.f;
            let _ = write!(
                h,
                "<tr><td class=\"n\">{}</td><td>{}</td><td>{}</td><td class=\"n\">{:.2}</td><td class=\"n\">{}</td><td class=\"n\">{:.2}</td><td class=\"n\">{}</td></tr>",
                it.n,
                esc(&f.id),
                esc(&Model::place_label(it)),
                f.alt_m,
                esc(&attr(f, &["height_m", "height_above_ground_m"])),
                f.sigma_v_m,
                f.sightings
            );
        }
        h.push_str("</tbody></table></div>");
    }
    let veg: Vec<&Item> = m.of_kind(FindingKind::Vegetation).collect();
    if !veg.is_empty() {
        h.push_str("<h2>Vegetation</h2><div class=\"tw\"><table id=\"vegetation\"><thead><tr><th>#</th><th>ID</th><th>Span</th><th>Tree height m</th><th>Distance to conductor m</th><th>Required m</th><th>Severity</th><th>Evidence</th></tr></thead><tbody>");
        for it in veg {
            let f = it.f;
            let _ = write!(
                h,
                "<tr><td class=\"n\">{}</td><td>{}</td><td>{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"{}\">{}</td><td>{}</td></tr>",
                it.n,
                esc(&f.id),
                esc(&Model::place_label(it)),
                esc(&attr(f, &["height_m"])),
                esc(&attr(f, &["distance_m", "clearance_m"])),
                esc(&m.required_m(f)),
                sev_class(it.severity),
                severity_word(it.severity),
                thumb(f, prefix, missing)
            );
        }
        h.push_str("</tbody></table></div>");
    }

    // Alarms.
    h.push_str("<h2>Alarms raised in flight</h2>");
    if m.alarms.is_empty() {
        h.push_str("<p>None.</p>");
    } else {
        h.push_str("<div class=\"tw\"><table id=\"alarms\"><thead><tr><th>Time (UTC)</th><th>Severity</th><th>Finding</th><th>Message</th></tr></thead><tbody>");
        for a in &m.alarms {
            let _ = write!(
                h,
                "<tr><td>{}</td><td class=\"{}\">{}</td><td>{}</td><td>{}</td></tr>",
                utc(a.t_us),
                sev_class(a.severity),
                severity_word(a.severity),
                esc(a.finding.as_deref().unwrap_or("–")),
                esc(&a.text)
            );
        }
        h.push_str("</tbody></table></div>");
    }

    // Data quality.
    h.push_str("<h2>Data quality</h2>");
    kv_table(&mut h, "quality", &m.quality);
    if let Some(s) = svg::gps_svg(m) {
        h.push_str("<p></p><div class=\"tw\">");
        h.push_str(&s);
        h.push_str("</div>");
    }
    for n in &m.notes {
        let _ = write!(h, "<p class=\"note\">Note: {}</p>", esc(n));
    }
    h.push_str("</main></body></html>\n");
    h
}

fn thumb(f: &Finding, prefix: &str, missing: &dyn Fn(&str) -> bool) -> String {
    match f
        .best_evidence
        .as_ref()
        .and_then(|e| e.crop.clone().or(e.frame.clone()))
    {
        Some(rel) if !missing(&rel) => format!(
            "<a href=\"{p}{r}\"><img class=\"th\" src=\"{p}{r}\" alt=\"{}\"></a>",
            esc(&f.id),
            p = esc(prefix),
            r = esc(&rel)
        ),
        Some(_) => "image missing".into(),
        None => "–".into(),
    }
}
