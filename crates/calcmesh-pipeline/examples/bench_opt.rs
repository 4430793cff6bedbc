//! DMTetOpt numbers (issue 5): run time on the default phantom and the effect of the
//! optimisation on the meshing metrics over a small phantom cohort.
//!
//! ```text
//! cargo run --release -p calcmesh-pipeline --example bench_opt -- [PHANTOMS] [--sweep]
//! ```
//!
//! 1. The default phantom (`PhantomParams::default()`, its fine truth as y_ca2, resample
//!    factor 1): DMTet and DMTetOpt (100 iterations) wall time, best of 3, and the loss
//!    terms before/after.
//! 2. `PHANTOMS` phantoms (default 10; presets mild, moderate, severe in turn, seeds
//!    from 1) through `mesh_stage::mesh` with the optimisation off and on (remeshing off):
//!    success, Dice, HD95, CD, mean scaled Jacobian, min dihedral, per case and as means.
//! 3. `--sweep`: the same cohort through background → DMTet(Opt) → TetGen for a grid of
//!    learning rates, ε and λ (the study behind the defaults).

use calcmesh_mesh::isosurface::grid_isosurface;
use calcmesh_mesh::quality::triangle_min_angle;
use calcmesh_mesh::{voxelize, Volume, VolumeMesh};
use calcmesh_phantom::{generate_model, PhantomParams, Preset};
use calcmesh_pipeline::background::{background, BackgroundMesh, BackgroundParams};
use calcmesh_pipeline::dmtet::{dmtet, DmtetOutput, DmtetParams};
use calcmesh_pipeline::dmtet_opt::{dmtet_opt, OptParams};
use calcmesh_pipeline::improve::ImproveParams;
use calcmesh_pipeline::mesh_stage::{mesh, prepare_segmentation, MeshParams, MeshReport};
use calcmesh_pipeline::metrics::{check_calc_surface, dice, surface_distances, tet_quality, HeartIndex};
use calcmesh_pipeline::parts::{CellRoles, PartMap};
use calcmesh_pipeline::tetrahedralize::{tetrahedralize, TetgenParams};
use std::time::Instant;

struct Case {
    name: String,
    heart: VolumeMesh,
    roles: CellRoles,
    y: Volume<u8>,
    bg: BackgroundMesh,
    truth_fine: Volume<u8>,
}

fn phantom_params(i: usize) -> PhantomParams {
    let preset = [Preset::Mild, Preset::Moderate, Preset::Severe][i % 3];
    PhantomParams { seed: i as u64 + 1, preset, ..Default::default() }
}

/// Background and y_ca2 as `mesh_stage::mesh` builds them with `resample_factor: 1`.
fn prepare(name: String, p: &PhantomParams) -> Case {
    let ph = generate_model(p).unwrap();
    let roles = PartMap::default().classify(&ph.heart).unwrap();
    let sp = ph.truth_fine.spacing();
    let fine = sp[0].min(sp[1]).min(sp[2]);
    let image_spacing = 3.0 * fine;
    let bp = BackgroundParams::default();
    let offset = bp.offset_voxels * image_spacing;
    let y = prepare_segmentation(&ph.truth_fine, &ph.heart, offset + 3.0 * image_spacing, 1).unwrap();
    let bg = background(&ph.heart, &roles, image_spacing, fine, Some(&y), &bp).unwrap();
    Case { name, heart: ph.heart, roles, y, bg, truth_fine: ph.truth_fine }
}

fn surface_min_angles(out: &DmtetOutput) -> (f64, f64) {
    let mut all = Vec::new();
    for c in &out.components {
        for t in &c.surface.triangles {
            let p = t.map(|v| c.surface.vertices[v as usize]);
            all.push(triangle_min_angle(p[0], p[1], p[2]));
        }
    }
    let min = all.iter().cloned().fold(180.0, f64::min);
    let mean = all.iter().sum::<f64>() / all.len().max(1) as f64;
    (min, mean)
}

#[derive(Default, Clone, Copy)]
struct Row {
    ok: bool,
    dice: f64,
    hd95: f64,
    cd: f64,
    mean_sj: f64,
    min_dih: f64,
    tri_min: f64,
    tri_mean: f64,
    secs: f64,
}

/// background → DMTet(Opt) → TetGen → the metrics, on a prepared case.
fn run_direct(c: &Case, opt: Option<&OptParams>) -> Row {
    let t = Instant::now();
    let dm = match opt {
        Some(o) => dmtet_opt(&c.bg, &c.y, &DmtetParams::default(), o).unwrap(),
        None => dmtet(&c.bg, &c.y, &DmtetParams::default()).unwrap(),
    };
    let secs = t.elapsed().as_secs_f64();
    let idx = HeartIndex::new(&c.heart, &c.bg.heart_surface);
    let surf_ok = dm.components.iter().all(|s| check_calc_surface(&s.surface, &idx, 1e-9).ok());
    let calc = tetrahedralize(&dm.components, &c.heart, &c.roles, &TetgenParams::default(), &ImproveParams::default())
        .unwrap();
    let q = tet_quality(&calc.nodes, &calc.tets);
    let comb = dm.combined();
    let vox = voxelize::voxelize_surface(&comb, c.y.dims, *c.y.affine());
    let d = dice(&vox, &c.y).unwrap_or(f64::NAN);
    let (hd, cd) = surface_distances(&comb, &grid_isosurface(&c.y, 0.5), 20_000).unwrap_or((f64::NAN, f64::NAN));
    let (tri_min, tri_mean) = surface_min_angles(&dm);
    Row {
        ok: surf_ok && !calc.any_tetgen_failure() && q.inverted == 0,
        dice: d,
        hd95: hd,
        cd,
        mean_sj: q.mean_scaled_jacobian,
        min_dih: q.min_dihedral_deg,
        tri_min,
        tri_mean,
        secs,
    }
}

fn quantiles(mut v: Vec<f64>) -> String {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return "-".into();
    }
    let q = |f: f64| v[((v.len() - 1) as f64 * f) as usize];
    format!("[{:.2} {:.2} {:.2} {:.2} {:.2}]", q(0.0), q(0.1), q(0.5), q(0.9), q(1.0))
}

/// Distributions of one case: surface edge lengths (h), crease angles (degrees between
/// adjacent triangle normals), triangle min angles, tet scaled Jacobians.
fn diag(c: &Case, label: &str, opt: Option<&OptParams>) {
    use calcmesh_mesh::quality::{cross, dot, norm, sub, tet_scaled_jacobian};
    let dm = match opt {
        Some(o) => dmtet_opt(&c.bg, &c.y, &DmtetParams::default(), o).unwrap(),
        None => dmtet(&c.bg, &c.y, &DmtetParams::default()).unwrap(),
    };
    let h = c.y.spacing()[0];
    let (mut el, mut crease, mut tmin) = (Vec::new(), Vec::new(), Vec::new());
    for s in &dm.components {
        let em = calcmesh_mesh::topology::EdgeMap::new(&s.surface);
        let nrm: Vec<[f64; 3]> = s
            .surface
            .triangles
            .iter()
            .map(|t| {
                let p = t.map(|v| s.surface.vertices[v as usize]);
                let n = cross(sub(p[1], p[0]), sub(p[2], p[0]));
                let l = norm(n);
                [n[0] / l, n[1] / l, n[2] / l]
            })
            .collect();
        for e in 0..em.num_edges() {
            let [a, b] = em.edge(e);
            el.push(norm(sub(s.surface.vertices[a as usize], s.surface.vertices[b as usize])) / h);
            let ts = em.triangles(e);
            if ts.len() == 2 {
                crease.push(dot(nrm[ts[0] as usize], nrm[ts[1] as usize]).clamp(-1.0, 1.0).acos().to_degrees());
            }
        }
        for t in &s.surface.triangles {
            let p = t.map(|v| s.surface.vertices[v as usize]);
            tmin.push(triangle_min_angle(p[0], p[1], p[2]));
        }
    }
    let calc = tetrahedralize(&dm.components, &c.heart, &c.roles, &TetgenParams::default(), &ImproveParams::default())
        .unwrap();
    let sj: Vec<f64> = calc.tets.iter().map(|t| tet_scaled_jacobian(t.map(|v| calc.nodes[v as usize]))).collect();
    // surface nodes of the TetGen mesh: nodes at surface vertex positions
    let mut surf_pts: Vec<[u64; 3]> =
        dm.components.iter().flat_map(|s| s.surface.vertices.iter().map(|p| p.map(f64::to_bits))).collect();
    surf_pts.sort_unstable();
    let on_surf: Vec<bool> = calc.nodes.iter().map(|p| surf_pts.binary_search(&p.map(f64::to_bits)).is_ok()).collect();
    let mut by_class = [(0.0, 0usize); 5];
    for (t, &q) in calc.tets.iter().zip(&sj) {
        let k = t.iter().filter(|&&v| on_surf[v as usize]).count();
        by_class[k].0 += q;
        by_class[k].1 += 1;
    }
    let cls: Vec<String> = by_class.iter().map(|(s, n)| format!("{}:{:.2}", n, s / (*n).max(1) as f64)).collect();
    println!("   tets by #surface nodes (count:meanSJ) {cls:?}");
    // the worst tets: how many of their nodes are heart nodes / surface nodes
    let mut order: Vec<usize> = (0..sj.len()).collect();
    order.sort_by(|&a, &b| sj[a].total_cmp(&sj[b]));
    let worst: Vec<String> = order
        .iter()
        .take(12)
        .map(|&t| {
            let tt = calc.tets[t];
            let nh = tt.iter().filter(|&&v| calc.heart_node[v as usize] != calcmesh_mesh::surface::NO_NODE).count();
            let ns = tt.iter().filter(|&&v| on_surf[v as usize]).count();
            format!("{:.3}/h{nh}s{ns}", sj[t])
        })
        .collect();
    let frac_heart = |lim: f64| {
        let sel: Vec<usize> = (0..sj.len()).filter(|&t| sj[t] < lim).collect();
        let with_h = sel
            .iter()
            .filter(|&&t| calc.tets[t].iter().any(|&v| calc.heart_node[v as usize] != calcmesh_mesh::surface::NO_NODE))
            .count();
        format!("{}/{}", with_h, sel.len())
    };
    let all_h = (0..sj.len())
        .filter(|&t| calc.tets[t].iter().any(|&v| calc.heart_node[v as usize] != calcmesh_mesh::surface::NO_NODE))
        .count();
    println!("   worst {worst:?}; SJ<0.1 with a heart node {}; all with heart node {all_h}", frac_heart(0.1));
    let vol: f64 = dm.components.iter().map(|s| calcmesh_mesh::topology::enclosed_volume(&s.surface)).sum();
    println!(
        "{} {label}: vol {vol:.2} tets {} meanSJ {:.3} SJ<0.2 {:.1}% | edge/h {} crease {} tri-min {} SJ {}",
        c.name,
        sj.len(),
        sj.iter().sum::<f64>() / sj.len().max(1) as f64,
        100.0 * sj.iter().filter(|&&x| x < 0.2).count() as f64 / sj.len().max(1) as f64,
        quantiles(el),
        quantiles(crease),
        quantiles(tmin),
        quantiles(sj)
    );
}

fn row_of(r: &MeshReport) -> Row {
    let m = &r.metrics;
    Row {
        ok: m.success,
        dice: m.dice.unwrap_or(f64::NAN),
        hd95: m.hd95_mm.unwrap_or(f64::NAN),
        cd: m.cd_mm.unwrap_or(f64::NAN),
        mean_sj: m.quality.mean_scaled_jacobian,
        min_dih: m.quality.min_dihedral_deg,
        tri_min: f64::NAN,
        tri_mean: f64::NAN,
        secs: r.stage_seconds("dmtet_opt").or(r.stage_seconds("dmtet")).unwrap_or(f64::NAN),
    }
}

fn mean_row(rows: &[Row]) -> Row {
    let n = rows.len().max(1) as f64;
    let m = |f: &dyn Fn(&Row) -> f64| rows.iter().map(f).sum::<f64>() / n;
    Row {
        ok: rows.iter().all(|r| r.ok),
        dice: m(&|r| r.dice),
        hd95: m(&|r| r.hd95),
        cd: m(&|r| r.cd),
        mean_sj: m(&|r| r.mean_sj),
        min_dih: rows.iter().map(|r| r.min_dih).fold(f64::INFINITY, f64::min),
        tri_min: rows.iter().map(|r| r.tri_min).fold(f64::INFINITY, f64::min),
        tri_mean: m(&|r| r.tri_mean),
        secs: m(&|r| r.secs),
    }
}

fn print_row(label: &str, r: &Row, success: f64) {
    println!(
        "| {label:28} | {:5.1} % | {:.4} | {:.3} | {:.4} | {:.3} | {:6.2} | {:6.2} | {:6.2} | {:.3} |",
        success * 100.0,
        r.dice,
        r.hd95,
        r.cd,
        r.mean_sj,
        r.min_dih,
        r.tri_min,
        r.tri_mean,
        r.secs
    );
}

const HEADER: &str = "| run                          | success | Dice   | HD95  | CD     | mean SJ | min dih | tri min | tri mean | s opt |\n|---|---|---|---|---|---|---|---|---|---|";

/// `key=value,...` over the defaults: lr, sdf (ΔSDF learning rate), eps, lam (a/b/c/d),
/// max (max_abs_sdf), fid (fidelity weight), qpen (ΔSDF penalty), it, kappa.
fn parse_config(c: &str, base: &OptParams) -> OptParams {
    let mut o = base.clone();
    for kv in c.split(',') {
        let (k, v) = kv.split_once('=').expect("key=value");
        let f = || v.parse::<f64>().expect("a number");
        match k {
            "lr" => o.learning_rate = f(),
            "sdf" => o.sdf_learning_rate = f(),
            "eps" => o.epsilon_voxels = f(),
            "lam" => {
                let l: Vec<f64> = v.split('/').map(|x| x.parse().unwrap()).collect();
                o.lambda = [l[0], l[1], l[2], l[3]];
            }
            "max" => o.max_abs_sdf = f(),
            "fid" => o.fidelity_weight = f(),
            "qpen" => o.sdf_penalty = f(),
            "it" => o.iterations = f() as usize,
            "kappa" => o.min_volume_fraction = f(),
            "init" => o.init_scale = f(),
            "flip" => o.resplit_quads = f() != 0.0,
            _ => panic!("unknown key {k}"),
        }
    }
    o
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let n: usize = args.iter().find_map(|a| a.parse().ok()).unwrap_or(10);
    let sweep = args.iter().any(|a| a == "--sweep");

    // 1. timing on the default phantom
    let c = prepare("default".into(), &PhantomParams::default());
    let opt = OptParams { enabled: true, ..Default::default() };
    let best = |f: &dyn Fn() -> DmtetOutput| {
        let mut b = f64::INFINITY;
        let mut out = DmtetOutput::default();
        for _ in 0..3 {
            let t = Instant::now();
            out = f();
            b = b.min(t.elapsed().as_secs_f64());
        }
        (b, out)
    };
    let (t_dm, dm) = best(&|| dmtet(&c.bg, &c.y, &DmtetParams::default()).unwrap());
    let (t_opt, op) = best(&|| dmtet_opt(&c.bg, &c.y, &DmtetParams::default(), &opt).unwrap());
    println!(
        "default phantom: {} vertices, {} triangles, {} background nodes; rayon threads {}",
        op.components.iter().map(|c| c.surface.num_vertices()).sum::<usize>(),
        dm.num_triangles(),
        c.bg.num_nodes(),
        rayon::current_num_threads()
    );
    println!("DMTet {t_dm:.3} s, DMTetOpt ({} iterations) {t_opt:.3} s (best of 3)", opt.iterations);
    let r = &op.report;
    println!("  steps {:?}", r.steps);
    println!("  counts {:?}", r.counts);
    println!("  values {:?}", r.values);
    let (a0, m0) = surface_min_angles(&dm);
    let (a1, m1) = surface_min_angles(&op);
    println!("  surface min angle {a0:.2}° → {a1:.2}°, mean min angle {m0:.2}° → {m1:.2}°");
    let _ = &c.truth_fine;
    let _ = &c.name;

    // 2. the cohort through mesh_stage::mesh
    let params: Vec<PhantomParams> = (0..n).map(phantom_params).collect();
    if !sweep {
        println!("\n{n} phantoms through mesh_stage::mesh (resample_factor 1, remesh off)\n");
        println!("{HEADER}");
        let (mut off, mut on) = (Vec::new(), Vec::new());
        for p in &params {
            let ph = generate_model(p).unwrap();
            let label = format!("{} seed {}", p.preset.name(), p.seed);
            for (en, rows) in [(false, &mut off), (true, &mut on)] {
                let mut mp = MeshParams { resample_factor: 1, ..Default::default() };
                mp.remesh.enabled = false;
                mp.opt = OptParams { enabled: en, ..Default::default() };
                let out = mesh(&ph.truth_fine, &ph.heart, &mp).unwrap();
                let row = row_of(&out.report);
                if !row.ok {
                    println!("  {label} opt {en}: {:?}", out.report.metrics.failure);
                }
                print_row(&format!("{label} opt {}", if en { "on" } else { "off" }), &row, row.ok as u8 as f64);
                rows.push(row);
            }
        }
        println!("\nmeans (min dihedral: min over cases)\n");
        println!("{HEADER}");
        for (label, rows) in [("no opt", &off), ("opt", &on)] {
            let s = rows.iter().filter(|r| r.ok).count() as f64 / rows.len().max(1) as f64;
            print_row(label, &mean_row(rows), s);
        }
        return;
    }

    // 3. parameter sweep on prepared cases
    let cases: Vec<Case> = params.iter().map(|p| prepare(format!("{} seed {}", p.preset.name(), p.seed), p)).collect();
    if args.iter().any(|a| a == "--diag") {
        let configs: Vec<&String> = args.iter().filter(|a| a.contains('=')).collect();
        for c in &cases {
            diag(c, "no opt", None);
            for cf in &configs {
                diag(c, cf, Some(&parse_config(cf, &OptParams { enabled: true, ..Default::default() })));
            }
        }
        return;
    }
    let mut grid: Vec<(String, Option<OptParams>)> = vec![("no opt".into(), None)];
    let base = OptParams { enabled: true, ..Default::default() };
    let configs: Vec<&String> = args.iter().filter(|a| a.contains('=')).collect();
    if configs.is_empty() {
        for lr in [0.02, 0.05, 0.1] {
            for eps in [1.0, 1.5, 2.0] {
                grid.push((
                    format!("lr {lr} eps {eps}"),
                    Some(OptParams { learning_rate: lr, sdf_learning_rate: lr, epsilon_voxels: eps, ..base.clone() }),
                ));
            }
        }
    }
    for c in configs {
        grid.push((c.clone(), Some(parse_config(c, &base))));
    }
    println!("{HEADER}");
    for (label, o) in &grid {
        let rows: Vec<Row> = cases.iter().map(|c| run_direct(c, o.as_ref())).collect();
        let s = rows.iter().filter(|r| r.ok).count() as f64 / rows.len().max(1) as f64;
        print_row(label, &mean_row(&rows), s);
    }
}
