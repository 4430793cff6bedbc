//! `report.html`: one self-contained page (inline CSS, pictures as `data:image/png;base64`
//! URIs, no script, nothing fetched) with the run's outcome, the key numbers in tables,
//! the pictures, the stage timings, the warnings and the effective configuration.

use crate::pictures::Picture;
use crate::run_report::RunReport;
use base64::Engine;
use calcmesh_pipeline::mesh_stage::MeshReport;
use std::fmt::Write;

/// HTML-escapes text.
pub fn escape(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            _ => o.push(c),
        }
    }
    o
}

const CSS: &str = "
body{font-family:-apple-system,'Segoe UI',Helvetica,Arial,sans-serif;margin:24px auto;max-width:1180px;color:#222;padding:0 16px}
h1{font-size:26px;margin:0 0 4px}h2{font-size:19px;margin:28px 0 8px;border-bottom:1px solid #ddd;padding-bottom:4px}
.sub{color:#666;margin:0 0 14px}
.status{padding:12px 16px;border-radius:6px;font-size:17px;font-weight:600;margin:12px 0}
.ok{background:#e3f4e6;color:#145a23;border:1px solid #9fd3a9}.warn{background:#fff4d9;color:#6b4a00;border:1px solid #f0cf7a}
.bad{background:#fde4e4;color:#7a1010;border:1px solid #eba5a5}
table{border-collapse:collapse;margin:6px 0 10px;font-size:14px}
td,th{border:1px solid #d9d9de;padding:4px 9px;text-align:left;vertical-align:top}
th{background:#f2f2f5;font-weight:600}td.n{text-align:right;font-variant-numeric:tabular-nums}
.grid{display:flex;flex-wrap:wrap;gap:18px;align-items:flex-start}
figure{margin:10px 0 18px}figure img{max-width:100%;height:auto;border:1px solid #ccc;display:block}
figcaption{font-size:13px;color:#444;margin-top:6px;max-width:1150px}
pre{background:#f6f6f8;border:1px solid #ddd;padding:10px;font-size:12px;overflow:auto;max-height:420px}
.pass{color:#145a23;font-weight:600}.fail{color:#a01010;font-weight:600}
ul.w li{margin:3px 0;font-size:14px}code{font-size:13px}
";

fn num(v: f64, decimals: usize) -> String {
    if v.is_finite() {
        format!("{v:.decimals$}")
    } else {
        "n/a".into()
    }
}

fn opt(v: Option<f64>, decimals: usize) -> String {
    v.map_or("n/a".into(), |x| num(x, decimals))
}

fn yes(b: bool) -> &'static str {
    if b {
        "<span class=pass>yes</span>"
    } else {
        "<span class=fail>no</span>"
    }
}

/// A two-column table of `(label, value-html)` rows.
fn kv_table(rows: &[(&str, String)]) -> String {
    let mut s = String::from("<table>");
    for (k, v) in rows {
        let _ = write!(s, "<tr><th>{}</th><td>{}</td></tr>", escape(k), v);
    }
    s.push_str("</table>");
    s
}

/// The page.
pub fn html(r: &RunReport, pictures: &[Picture], config_toml: &str) -> String {
    let mut h = String::with_capacity(pictures.iter().map(|p| p.png.len() * 4 / 3 + 512).sum::<usize>() + 32_768);
    let _ = write!(
        h,
        "<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>calcmesh report</title><style>{CSS}</style></head><body>"
    );
    let _ = write!(
        h,
        "<h1>calcmesh report</h1><p class=sub>C-MAC calcified heart mesh &middot; <code>calcmesh {}</code> \
         &middot; version {}</p>",
        escape(&r.command),
        escape(&r.calcmesh_version)
    );
    status_section(&mut h, r);
    inputs_section(&mut h, r);
    if let Some(m) = &r.result.mesh {
        key_numbers_section(&mut h, r, m);
        checks_section(&mut h, m);
        slivers_section(&mut h, m);
    }
    segmentation_section(&mut h, r);
    pictures_section(&mut h, pictures);
    timings_section(&mut h, r);
    warnings_section(&mut h, r);
    let _ = write!(h, "<h2>Effective configuration</h2><pre>{}</pre>", escape(config_toml));
    h.push_str("<p class=sub>Everything on this page is also in report.json.</p></body></html>\n");
    h
}

/// The run's outcome, in one coloured line.
fn status_section(h: &mut String, r: &RunReport) {
    let (class, text) = match (&r.failed_stage, r.result.success) {
        (Some(stage), _) => (
            "bad",
            format!(
                "FAILED in stage <code>{}</code>: {} — no mesh was written.",
                escape(stage),
                escape(r.error.as_deref().unwrap_or("unknown error"))
            ),
        ),
        (None, true) => ("ok", "SUCCESS — calcified mesh written; every check passed.".to_string()),
        (None, false) => (
            "warn",
            format!(
                "CHECKS FAILED — the mesh was written but did not pass: {}",
                escape(&r.result.failed_checks.join("; "))
            ),
        ),
    };
    let _ = write!(h, "<div class='status {class}'>{text}</div>");
}

/// The inputs and the files written.
fn inputs_section(h: &mut String, r: &RunReport) {
    let mut io_rows: Vec<(&str, String)> = Vec::new();
    if let Some(i) = &r.inputs.image {
        io_rows.push(("CTA image", format!("<code>{}</code>", escape(i))));
    }
    io_rows.push(("heart mesh", format!("<code>{}</code>", escape(&r.inputs.heart))));
    let seg = match &r.inputs.segmentation {
        Some(s) => format!("<code>{}</code> ({} grid)", escape(s), escape(&r.inputs.segmentation_grid)),
        None => format!("segmented here ({})", escape(r.inputs.segmenter.as_deref().unwrap_or("adaptive threshold"))),
    };
    io_rows.push(("segmentation", seg));
    io_rows.push((
        "configuration",
        match &r.inputs.config {
            Some(c) => format!("<code>{}</code> (+ flags; effective: config.toml)", escape(c)),
            None => "defaults (+ flags; effective: config.toml)".into(),
        },
    ));
    let files: Vec<String> =
        r.outputs.iter().map(|f| format!("<a href='{0}'><code>{0}</code></a>", escape(f))).collect();
    io_rows.push(("outputs", files.join(" ")));
    h.push_str("<h2>Inputs and outputs</h2>");
    h.push_str(&kv_table(&io_rows));
}

/// The meshing core's counts, metrics and timings.
fn key_numbers_section(h: &mut String, r: &RunReport, m: &MeshReport) {
    let q = &m.metrics.quality;
    h.push_str("<h2>Key numbers</h2><div class=grid>");
    let kept = m.components.iter().filter(|c| !c.dropped).count();
    h.push_str(&kv_table(&[
        ("success", yes(m.metrics.success).to_string()),
        ("calcification components (kept / found)", format!("{kept} / {}", m.components.len())),
        ("calcification tetrahedra", q.count.to_string()),
        ("new nodes / new elements", format!("{} / {}", m.assembled.new_nodes, m.assembled.new_elements)),
        ("merged (contact) nodes", m.metrics.merged_nodes.to_string()),
        ("contact faces", m.assembled.contact_faces.to_string()),
        ("slivers peeled: tetrahedra / contact faces / mm³", {
            let kept = || m.components.iter().filter(|c| !c.dropped);
            format!(
                "{} / {} / {}",
                kept().map(|c| c.peel.peeled).sum::<usize>(),
                kept().map(|c| c.peel.contact_faces_removed).sum::<usize>(),
                num(kept().map(|c| c.peel.volume_mm3).sum::<f64>(), 4)
            )
        }),
        ("calcified voxels (y_ca2 grid)", m.calcified_voxels.to_string()),
        ("empty segmentation", if m.empty_segmentation { "yes: heart returned unchanged".into() } else { "no".into() }),
    ]));
    h.push_str(&kv_table(&[
        ("Dice vs segmentation (y_ca2)", opt(m.metrics.dice, 3)),
        ("HD95 vs segmentation, mm", opt(m.metrics.hd95_mm, 3)),
        ("CD vs segmentation, mm", opt(m.metrics.cd_mm, 3)),
        ("mean scaled Jacobian |J|", num(q.mean_scaled_jacobian, 3)),
        ("min scaled Jacobian", num(q.min_scaled_jacobian, 3)),
        ("min / max dihedral angle, °", format!("{} / {}", num(q.min_dihedral_deg, 1), num(q.max_dihedral_deg, 1))),
        ("inverted tetrahedra", q.inverted.to_string()),
        (
            "tetrahedra with a dihedral angle below the sliver bound",
            match (&m.metrics.slivers.element_set, m.metrics.slivers.below_deg > 0.0) {
                (_, false) => "not counted (assemble.sliver_below_deg = 0)".into(),
                (Some(set), true) => format!(
                    "{} below {}° (element set <code>{}</code>)",
                    m.metrics.slivers.count,
                    num(m.metrics.slivers.below_deg, 1),
                    escape(set)
                ),
                (None, true) => format!("none below {}°", num(m.metrics.slivers.below_deg, 1)),
            },
        ),
    ]));
    let mem = match r.peak_memory_mib {
        Some(v) => format!("{v:.0} MiB"),
        None => "unknown".into(),
    };
    h.push_str(&kv_table(&[
        ("total wall time, s", num(r.total_seconds, 2)),
        ("meshing core, s", num(m.seconds, 2)),
        ("peak memory", mem),
        ("threads", r.threads.to_string()),
        ("y_ca2 grid", format!("{:?} at {} mm", m.grid_dims, num(m.grid_spacing_mm[0], 3))),
    ]));
    h.push_str(
        "</div><p class=sub>Paper (C-MAC, Table 2, 35 patients): success 100 %, Dice 0.831, HD95 \
                1.035 mm, CD 0.226 mm, merged nodes 3576, |J| 0.588. Dice/HD95/CD here compare the final \
                calcification surface with the mask it was meshed from (y_ca2), not with a ground truth.</p>",
    );
}

/// The checks of each calcification surface.
fn checks_section(h: &mut String, m: &MeshReport) {
    h.push_str(
        "<h2>Checks per calcification component</h2><table><tr><th>#</th><th>leaflet</th><th>closed, oriented</th>\
                <th>edge-manifold</th><th>self-intersections</th><th>moved heart vertices</th>\
                <th>contact triangles</th><th>contact not on heart faces</th><th>tets</th><th>merged nodes</th>\
                <th>TetGen switches</th><th>volume, mm³</th></tr>",
    );
    // checks are per DMTet surface (cavities included); component infos are per solid
    // (an outer surface with its cavities), in the order of the outer surfaces
    let mut solid = 0;
    for (i, c) in m.metrics.surface_checks.iter().enumerate() {
        let info = if c.cavity {
            None
        } else {
            solid += 1;
            m.components.get(solid - 1)
        };
        let leaflet = info.and_then(|x| x.leaflet).map_or("wall / none".into(), |l| format!("{}", l + 1));
        let tetgen = match info {
            Some(x) if x.tetgen_error.is_some() => {
                format!("<span class=fail>{}</span>", escape(x.tetgen_error.as_deref().unwrap_or("")))
            }
            Some(x) if x.dropped => "<span class=fail>dropped</span>".into(),
            Some(x) => escape(x.switches.as_deref().unwrap_or("ok")),
            None if c.cavity => "cavity, meshed with its solid".into(),
            None => "—".into(),
        };
        let _ = write!(
            h,
            "<tr><td class=n>{i}{}</td><td>{leaflet}</td><td>{}</td><td>{}</td><td class=n>{}</td><td class=n>{}</td>\
             <td class=n>{}</td><td class=n>{}</td><td class=n>{}</td><td class=n>{}</td><td>{tetgen}</td><td class=n>{}</td></tr>",
            if c.cavity { " (cavity)" } else { "" },
            yes(c.closed_oriented),
            yes(c.edge_manifold),
            c.self_intersections,
            c.moved_heart_vertices,
            c.contact_triangles,
            c.non_heart_contact_triangles,
            info.map_or(0, |x| x.tets),
            info.map_or(0, |x| x.merged_nodes),
            num(c.enclosed_volume_mm3, 1),
        );
    }
    h.push_str("</table>");
}

/// The worst calcification tetrahedra.
fn slivers_section(h: &mut String, m: &MeshReport) {
    let sl = &m.metrics.slivers;
    if !sl.worst.is_empty() {
        let _ = write!(
            h,
            "<h2>Worst calcification tetrahedra</h2><p class=sub>The {} with the smallest dihedral angles of the {} \
             below {}°{}. With three or four heart-node corners, the heart's faces fix most of a tetrahedron's \
             shape: there the calcification is a thin film on the heart surface.</p><table><tr><th>element id</th>\
             <th>min / max dihedral, °</th><th>scaled Jacobian</th><th>heart-node corners</th><th>centroid, mm</th></tr>",
            sl.worst.len(),
            sl.count,
            num(sl.below_deg, 1),
            sl.element_set.as_deref().map_or(String::new(), |s| format!(" (all in element set <code>{}</code>)", escape(s)))
        );
        for w in &sl.worst {
            let _ = write!(
                h,
                "<tr><td class=n>{}</td><td class=n>{} / {}</td><td class=n>{}</td><td class=n>{}</td><td class=n>({}, {}, {})</td></tr>",
                w.element_id,
                num(w.min_dihedral_deg, 2),
                num(w.max_dihedral_deg, 1),
                num(w.scaled_jacobian, 3),
                w.heart_corners,
                num(w.centroid_mm[0], 2),
                num(w.centroid_mm[1], 2),
                num(w.centroid_mm[2], 2)
            );
        }
        h.push_str("</table>");
    }
}

/// How y0 was made and what post-processing changed.
fn segmentation_section(h: &mut String, r: &RunReport) {
    if r.result.segment.is_some() || r.result.postprocess.is_some() {
        h.push_str("<h2>Segmentation and post-processing</h2><div class=grid>");
        if let Some(u) = r.result.segment.as_ref().filter(|s| s.threshold.is_none()) {
            h.push_str(&kv_table(&[
                ("segmenter", escape(&u.segmenter)),
                ("y0 voxels / components", format!("{} / {}", u.voxels, u.components)),
                ("time, s", num(u.seconds, 1)),
            ]));
        }
        if let Some(s) = r.result.segment.as_ref().and_then(|s| s.threshold.as_ref()) {
            h.push_str(&kv_table(&[
                ("segmenter", "adaptive threshold (luminal attenuation)".into()),
                ("lumen attenuation, HU", format!("{} ± {}", num(s.lumen_mean_hu, 0), num(s.lumen_sd_hu, 0))),
                ("detection threshold, HU", num(s.threshold_hu, 0)),
                (
                    "components kept / removed far / removed small",
                    format!("{} / {} / {}", s.components_kept, s.components_removed_far, s.components_removed_small),
                ),
                ("y0 voxels", s.voxels.to_string()),
            ]));
        }
        if let Some(p) = &r.result.postprocess {
            let _ = write!(
                h,
                "<table><tr><th></th><th>before (y0)</th><th>after (y_ca2)</th></tr>\
                 <tr><th>voxels</th><td class=n>{}</td><td class=n>{}</td></tr>\
                 <tr><th>volume, mm³</th><td class=n>{}</td><td class=n>{}</td></tr>\
                 <tr><th>components</th><td class=n>{}</td><td class=n>{}</td></tr>\
                 <tr><th>CD<sub>heart</sub>, mm (gap to the heart)</th><td class=n>{}</td><td class=n>{}</td></tr>\
                 <tr><th>Dice of y_ca2 with y0</th><td class=n colspan=2>{}</td></tr>\
                 <tr><th>islands removed / far components removed</th><td class=n colspan=2>{} / {}</td></tr>\
                 <tr><th>voxels added by closing / contact fill</th><td class=n colspan=2>{} / {}</td></tr>\
                 <tr><th>fine voxels removed as tissue</th><td class=n colspan=2>{}</td></tr></table>",
                p.before.voxels,
                p.after.voxels,
                num(p.before.volume_mm3, 1),
                num(p.after.volume_mm3, 1),
                p.before.components,
                p.after.components,
                opt(p.before.cd_heart_mm, 3),
                opt(p.after.cd_heart_mm, 3),
                opt(p.dice_with_input, 3),
                p.islands_removed,
                p.far_components_removed,
                p.report.closing_added_voxels,
                p.report.contact_fill_voxels,
                p.report.tissue_voxels_removed,
            );
        }
        h.push_str("</div>");
    }
}

/// The pictures, embedded as PNG data.
fn pictures_section(h: &mut String, pictures: &[Picture]) {
    if !pictures.is_empty() {
        h.push_str("<h2>Pictures</h2>");
        let b64 = base64::engine::general_purpose::STANDARD;
        for p in pictures {
            let _ = write!(
                h,
                "<figure id='{}'><h3>{}</h3><img alt='{}' width={} height={} src='data:image/png;base64,{}'>\
                 <figcaption>{}</figcaption></figure>",
                p.id,
                escape(&p.title),
                escape(&p.title),
                p.width,
                p.height,
                b64.encode(&p.png),
                escape(&p.caption)
            );
        }
    }
}

/// The stage timings.
fn timings_section(h: &mut String, r: &RunReport) {
    h.push_str("<h2>Stage timings</h2><table><tr><th>stage</th><th>seconds</th></tr>");
    for t in &r.result.timings {
        let _ = write!(h, "<tr><td>{}</td><td class=n>{}</td></tr>", escape(&t.stage), num(t.seconds, 3));
    }
    let mem = match r.peak_memory_mib {
        Some(v) => format!("{v:.1} MiB"),
        None => "unknown".into(),
    };
    let _ = write!(
        h,
        "<tr><th>total</th><th class=n>{}</th></tr></table><p class=sub>Peak memory (VmHWM): {mem}; {} threads.</p>",
        num(r.total_seconds, 3),
        r.threads
    );
}

/// Every stage's warnings.
fn warnings_section(h: &mut String, r: &RunReport) {
    h.push_str("<h2>Warnings</h2>");
    if r.result.warnings.is_empty() {
        h.push_str("<p>None.</p>");
    } else {
        h.push_str("<ul class=w>");
        for w in &r.result.warnings {
            let _ = write!(
                h,
                "<li><code>{}</code> / <code>{}</code>: {}</li>",
                escape(&w.stage),
                escape(&w.code),
                escape(&w.message)
            );
        }
        h.push_str("</ul>");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_is_escaped() {
        assert_eq!(escape("<a href='x'>&</a>"), "&lt;a href=&#39;x&#39;&gt;&amp;&lt;/a&gt;");
    }

    #[test]
    fn failure_page_names_the_stage_and_embeds_pictures_as_data() {
        let r = RunReport {
            command: "run".into(),
            failed_stage: Some("background".into()),
            error: Some("offset <surface> failed".into()),
            ..Default::default()
        };
        let p = Picture {
            id: "t",
            title: "T".into(),
            caption: "c".into(),
            png: vec![1, 2, 3],
            width: 1,
            height: 1,
            seconds: 0.0,
        };
        let page = html(&r, &[p], "a = 1");
        assert!(page.contains("FAILED in stage <code>background</code>"));
        assert!(page.contains("offset &lt;surface&gt; failed"));
        assert!(page.contains("src='data:image/png;base64,AQID'"));
        assert!(!page.contains("http://") && !page.contains("https://"), "nothing is fetched");
    }
}
