//! Where the bad calcification tetrahedra are: for each phantom of a cohort, the tets with
//! the smallest dihedral angles classified by how many of their corners are heart nodes
//! (H), free surface vertices (S) or TetGen's interior Steiner points (I), and the free
//! surface triangles whose three corners are all heart nodes.
//!
//! ```text
//! cargo run --release -p calcmesh-pipeline --example diag_quality -- [CASES] [FIRST_SEED]
//! ```
//! (defaults: 6 cases from seed 1, presets mild / moderate / severe in turn — `DIAG_PRESET`
//! gives one for all — `truth_fine` as y_ca2). Environment overrides of the defaults, for ablations: `DIAG_OPT` and
//! `DIAG_REMESH` (0/1), `DIAG_Q` (TetGen radius–edge bound), `DIAG_DIH` (TetGen minimum
//! dihedral), `DIAG_O` (TetGen optimisation level), `DIAG_IMP` (rounds of `improve::interior`, 0: off), `DIAG_PEEL` / `DIAG_PEELV` (`[mesh.improve]` `peel_below_deg` / `peel_max_volume_fraction`), `DIAG_NUDGE` / `DIAG_NUDGEF` (`nudge_below_deg` / `nudge_max_move_fraction`), `DIAG_FLIP` (`flip_below_deg`), `DIAG_SMOOTH` (`smooth_sweeps`), `DIAG_VOL` (TetGen volume bound, mm³), `DIAG_RS` / `DIAG_RC` (background
//! `refine_spacing` / `refine_clearance`). Per case, `by corners` gives the count and mean
//! scaled Jacobian of the tetrahedra with a heart-node corner, with surface corners only
//! and with an interior corner. The last line per corner pattern gives the
//! tetrahedra's count and mean scaled Jacobian; `SUMMARY` and the two lines after it the
//! cohort means (the per-case minimum scaled Jacobian, merged nodes, contact faces peeled).
//! `DIAG_CAV` lists the solids with cavities and what peeling did to them.

use calcmesh_mesh::quality::{cross, dot, norm, sub, tet_dihedral_range, tet_scaled_jacobian};
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::topology;
use calcmesh_phantom::{generate_model, PhantomParams, Preset};
use calcmesh_pipeline::mesh_stage::{mesh, MeshParams};
use std::collections::{BTreeMap, HashSet};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let cases: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(6);
    let first: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1);
    let presets = [Preset::Mild, Preset::Moderate, Preset::Severe];
    let mut bad_patterns: BTreeMap<String, usize> = BTreeMap::new();
    let mut all_patterns: BTreeMap<String, (usize, f64)> = BTreeMap::new();
    let mut summary: Vec<[f64; 7]> = Vec::new();
    let mut min_sj: Vec<f64> = Vec::new();
    let (mut merged, mut peeled_contact): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
    for i in 0..cases {
        let seed = first + i as u64;
        let preset = match std::env::var("DIAG_PRESET") {
            Ok(p) => p.parse().expect("DIAG_PRESET: none, mild, moderate, severe or default"),
            Err(_) => presets[i % 3],
        };
        let ph = generate_model(&PhantomParams { seed, preset, ..Default::default() }).expect("phantom");
        let mut params = MeshParams { resample_factor: 1, ..Default::default() };
        let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
        if let Some(v) = env("DIAG_OPT") {
            params.opt.enabled = v != 0.0;
        }
        if let Some(v) = env("DIAG_REMESH") {
            params.remesh.enabled = v != 0.0;
        }
        if let Some(v) = env("DIAG_Q") {
            params.tetrahedralize.quality_ratio = v;
        }
        if let Some(v) = env("DIAG_DIH") {
            params.tetrahedralize.min_dihedral_deg = Some(v);
        }
        if let Some(v) = env("DIAG_O") {
            params.tetrahedralize.optimize_level = v as u8;
        }
        if let Some(v) = env("DIAG_IMP") {
            params.improve.interior_passes = v as usize;
        }
        if let Some(v) = env("DIAG_PEEL") {
            params.improve.peel_below_deg = v;
        }
        if let Some(v) = env("DIAG_PEELV") {
            params.improve.peel_max_volume_fraction = v;
        }
        if let Some(v) = env("DIAG_NUDGE") {
            params.improve.nudge_below_deg = v;
        }
        if let Some(v) = env("DIAG_NUDGEF") {
            params.improve.nudge_max_move_fraction = v;
        }
        if let Some(v) = env("DIAG_FLIP") {
            params.improve.flip_below_deg = v;
        }
        if let Some(v) = env("DIAG_SMOOTH") {
            params.improve.smooth_sweeps = v as usize;
        }
        if let Some(v) = env("DIAG_VOL") {
            params.tetrahedralize.max_volume_mm3 = Some(v);
        }
        if let Some(v) = env("DIAG_RS") {
            params.background.refine_spacing = v;
        }
        if let Some(v) = env("DIAG_RC") {
            params.background.refine_clearance = v;
        }
        let t0 = std::time::Instant::now();
        let out = mesh(&ph.truth_fine, &ph.heart, &params).expect("mesh");
        let secs = t0.elapsed().as_secs_f64();
        let mm = &out.report.metrics;
        min_sj.push(mm.quality.min_scaled_jacobian);
        merged.push(mm.merged_nodes as f64);
        peeled_contact.push(out.report.components.iter().map(|c| c.peel.contact_faces_removed).sum::<usize>() as f64);
        summary.push([
            mm.success as u8 as f64,
            mm.dice.unwrap_or(f64::NAN),
            mm.hd95_mm.unwrap_or(f64::NAN),
            mm.cd_mm.unwrap_or(f64::NAN),
            mm.quality.mean_scaled_jacobian,
            mm.quality.min_dihedral_deg,
            secs,
        ]);
        for c in out.report.components.iter().filter(|c| c.cavities > 0 && std::env::var("DIAG_CAV").is_ok()) {
            println!("seed {seed}: solid with {} cavities, {} tets, peel {:?}", c.cavities, c.tets, c.peel);
        }
        if !mm.success {
            println!("seed {seed}: FAILED {:?}", mm.failure);
        }
        let nh = ph.heart.num_nodes();
        let free: HashSet<[u64; 3]> = out
            .calc_surface
            .vertices
            .iter()
            .zip(out.calc_surface.vertex_node.as_deref().unwrap_or(&[]))
            .filter(|(_, &n)| n == NO_NODE)
            .map(|(p, _)| p.map(f64::to_bits))
            .collect();
        let hs = topology::boundary_surface(&ph.heart, |_| true);
        let hvn = hs.vertex_node.clone().unwrap_or_default();
        let heart_tris: HashSet<[u32; 3]> = hs
            .triangles
            .iter()
            .map(|t| {
                let mut k = t.map(|v| hvn[v as usize]);
                k.sort_unstable();
                k
            })
            .collect();
        let vn = out.calc_surface.vertex_node.clone().unwrap_or_default();
        let (mut all_h, mut all_h_heart) = (0, 0);
        for t in &out.calc_surface.triangles {
            let k = t.map(|v| vn[v as usize]);
            if k.iter().all(|&n| n != NO_NODE) {
                all_h += 1;
                let mut s = k;
                s.sort_unstable();
                all_h_heart += heart_tris.contains(&s) as usize;
            }
        }
        // The surface's own bound: a tetrahedralisation that keeps the surface has a
        // tetrahedron with a dihedral no larger than the interior angle between the two
        // faces at any surface edge. Edge classes: CC (two contact faces), CF (rim), FF.
        let mut edge_faces: BTreeMap<(u32, u32), Vec<usize>> = BTreeMap::new();
        for (f, t) in out.calc_surface.triangles.iter().enumerate() {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                edge_faces.entry((a.min(b), a.max(b))).or_default().push(f);
            }
        }
        let sv = &out.calc_surface.vertices;
        let is_contact = |f: usize| out.calc_surface.triangles[f].iter().all(|&v| vn[v as usize] != NO_NODE);
        let normal = |f: usize| {
            let t = out.calc_surface.triangles[f].map(|v| sv[v as usize]);
            let n = cross(sub(t[1], t[0]), sub(t[2], t[0]));
            let l = norm(n).max(1e-300);
            n.map(|x| x / l)
        };
        let mut node_parts: Vec<Vec<u32>> = vec![Vec::new(); nh];
        for c in 0..ph.heart.num_cells() {
            let (s, e) = (ph.heart.offsets[c] as usize, ph.heart.offsets[c + 1] as usize);
            for &v in &ph.heart.connectivity[s..e] {
                let p = ph.heart.cell_part[c];
                if !node_parts[v as usize].contains(&p) {
                    node_parts[v as usize].push(p);
                }
            }
        }
        let mut bound: BTreeMap<&str, (f64, usize)> = BTreeMap::new();
        for (&(a, b), fs) in &edge_faces {
            if fs.len() != 2 {
                continue;
            }
            let (n1, n2) = (normal(fs[0]), normal(fs[1]));
            let t2 = out.calc_surface.triangles[fs[1]];
            let c = t2.iter().copied().find(|&v| v != a && v != b).unwrap();
            let (pa, pc) = (sv[a as usize], sv[c as usize]);
            let side = dot(n1, sub(pc, pa));
            let between = dot(n1, n2).clamp(-1.0, 1.0).acos().to_degrees();
            let interior = if side <= 0.0 { 180.0 - between } else { 180.0 + between };
            let class = match (is_contact(fs[0]), is_contact(fs[1])) {
                (true, true) => "CC",
                (false, false) => "FF",
                _ => "CF",
            };
            if interior < 2.0 && std::env::var("DIAG_WHERE").is_ok() {
                let parts = |v: u32| {
                    let n = vn[v as usize];
                    if n == NO_NODE {
                        return "free".to_string();
                    }
                    node_parts[n as usize]
                        .iter()
                        .map(|&p| ph.heart.part_names[p as usize].clone())
                        .collect::<Vec<_>>()
                        .join("+")
                };
                let t1 = out.calc_surface.triangles[fs[0]];
                let c1 = t1.iter().copied().find(|&v| v != a && v != b).unwrap();
                let gap = |x: u32, f: usize| dot(normal(f), sub(sv[x as usize], pa)).abs();
                let l = |x: u32| norm(sub(sv[x as usize], pa));
                let hf = |f: usize| {
                    let mut k = out.calc_surface.triangles[f].map(|v| vn[v as usize]);
                    k.sort_unstable();
                    heart_tris.contains(&k)
                };
                print!("   heart faces {}/{} ", hf(fs[0]), hf(fs[1]));
                println!(
                    "   {class} edge {:.2}°: a {} b {} | c {} (dist {:.2}, off f2 {:.3}) | d {} (dist {:.2}, off f1 {:.3}) at {:?}",
                    interior, parts(a), parts(b), parts(c1), l(c1), gap(c1, fs[1]), parts(c), l(c), gap(c, fs[0]),
                    pa.map(|x| (x * 10.0).round() / 10.0)
                );
            }
            let e = bound.entry(class).or_insert((f64::INFINITY, 0));
            e.0 = e.0.min(interior);
            e.1 += (interior < 5.0) as usize;
        }
        println!(
            "seed {seed}: surface interior angle bound (min°, edges < 5°): {:?}",
            bound.iter().map(|(k, v)| format!("{k} {:.2} {}", v.0, v.1)).collect::<Vec<_>>()
        );
        let m = &out.mesh;
        let mut calc_faces: std::collections::HashMap<[usize; 3], usize> = Default::default();
        for c in ph.heart.num_cells()..m.num_cells() {
            let (s, e) = (m.offsets[c] as usize, m.offsets[c + 1] as usize);
            let t: Vec<usize> = m.connectivity[s..e].iter().map(|&v| v as usize).collect();
            if t.len() == 4 {
                for k in 0..4 {
                    let mut f: Vec<usize> = (0..4).filter(|&j| j != k).map(|j| t[j]).collect();
                    f.sort_unstable();
                    *calc_faces.entry([f[0], f[1], f[2]]).or_default() += 1;
                }
            }
        }
        let mut worst = Vec::new();
        let mut groups = [(0usize, 0.0f64); 3];
        for c in ph.heart.num_cells()..m.num_cells() {
            let (s, e) = (m.offsets[c] as usize, m.offsets[c + 1] as usize);
            let t: Vec<usize> = m.connectivity[s..e].iter().map(|&v| v as usize).collect();
            if t.len() != 4 {
                continue;
            }
            let p = [m.nodes[t[0]], m.nodes[t[1]], m.nodes[t[2]], m.nodes[t[3]]];
            let (lo, _) = tet_dihedral_range(p);
            let sj = tet_scaled_jacobian(p);
            let (mut h, mut sf, mut it) = (0, 0, 0);
            for &v in &t {
                if v < nh {
                    h += 1;
                } else if free.contains(&m.nodes[v].map(f64::to_bits)) {
                    sf += 1;
                } else {
                    it += 1;
                }
            }
            let nb = (0..4)
                .filter(|&k| {
                    let mut f: Vec<usize> = (0..4).filter(|&j| j != k).map(|j| t[j]).collect();
                    f.sort_unstable();
                    calc_faces.get(&[f[0], f[1], f[2]]) == Some(&1)
                })
                .count();
            let pat = format!("{h}H{sf}S{it}I/{nb}b");
            let e = all_patterns.entry(pat.clone()).or_default();
            e.0 += 1;
            e.1 += sj;
            if lo < 5.0 {
                *bad_patterns.entry(pat.clone()).or_default() += 1;
            }
            let g = if h > 0 {
                0
            } else if it == 0 {
                1
            } else {
                2
            };
            groups[g].0 += 1;
            groups[g].1 += sj;
            worst.push((lo, sj, pat));
        }
        println!(
            "seed {seed}: by corners (count, mean |J|): heart {:?}, surface only {:?}, with interior {:?}",
            groups.map(|(n, s)| (n, (s / n.max(1) as f64 * 1000.0).round() / 1000.0))[0],
            groups.map(|(n, s)| (n, (s / n.max(1) as f64 * 1000.0).round() / 1000.0))[1],
            groups.map(|(n, s)| (n, (s / n.max(1) as f64 * 1000.0).round() / 1000.0))[2]
        );
        worst.sort_by(|a, b| a.0.total_cmp(&b.0));
        let imp: f64 = out.report.components.iter().map(|c| c.improve.seconds).sum();
        let imp_before: f64 = out
            .report
            .components
            .iter()
            .filter(|c| !c.dropped)
            .map(|c| c.improve.mean_before * c.tets as f64)
            .sum::<f64>()
            / out.report.components.iter().filter(|c| !c.dropped).map(|c| c.tets as f64).sum::<f64>().max(1.0);
        println!(
            "seed {seed}: improve::interior {imp:.3} s, |J| {imp_before:.3} before it (tet-weighted), total {secs:.2} s; \
             dice {:.4} hd95 {:.4} cd {:.4}; failure {:?}",
            mm.dice.unwrap_or(f64::NAN),
            mm.hd95_mm.unwrap_or(f64::NAN),
            mm.cd_mm.unwrap_or(f64::NAN),
            mm.failure
        );
        println!(
            "seed {seed} {preset:?}: tets {} |J| {:.3} min dih {:.2}; surface tris with 3 heart corners: {all_h} ({all_h_heart} are heart faces); worst: {:?}",
            worst.len(),
            out.report.metrics.quality.mean_scaled_jacobian,
            out.report.metrics.quality.min_dihedral_deg,
            worst.iter().take(6).map(|w| format!("{:.1}° {:.2} {}", w.0, w.1, w.2)).collect::<Vec<_>>()
        );
    }
    let n = summary.len() as f64;
    let mean = |k: usize| summary.iter().map(|r| r[k]).filter(|v| v.is_finite()).sum::<f64>() / n;
    println!(
        "SUMMARY {} cases: success {:.0} % dice {:.3} hd95 {:.3} cd {:.3} |J| {:.3} min dih mean {:.2} worst {:.2} time {:.2} s",
        summary.len(),
        100.0 * mean(0),
        mean(1),
        mean(2),
        mean(3),
        mean(4),
        mean(5),
        summary.iter().map(|r| r[5]).fold(f64::INFINITY, f64::min),
        mean(6)
    );
    println!(
        "min |J| per case: mean {:.4} worst {:.4}",
        min_sj.iter().sum::<f64>() / n,
        min_sj.iter().copied().fold(f64::INFINITY, f64::min)
    );
    println!(
        "merged nodes mean {:.1}, contact faces peeled mean {:.1}",
        merged.iter().sum::<f64>() / n,
        peeled_contact.iter().sum::<f64>() / n
    );
    println!("tets with min dihedral < 5° by corner pattern: {bad_patterns:?}");
    for (k, (n, s)) in &all_patterns {
        println!("  {k}: {n} tets, mean |J| {:.3}", s / *n as f64);
    }
}
