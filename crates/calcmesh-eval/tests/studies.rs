//! Timings and parameter studies on phantoms (issue 4's numbers), kept as ignored tests
//! because they print rather than assert. Run with
//! `cargo test -p calcmesh-eval --release --test studies -- --ignored --nocapture`.
//! Every mesh goes through `calcify`, as the `eval-*` commands do.

use calcmesh_eval::eval_mesh::calcify_case;
use calcmesh_mesh::{Volume, VolumeMesh};
use calcmesh_phantom::{generate_model, PhantomParams, Preset};
use calcmesh_pipeline::calcify::Mask;
use calcmesh_pipeline::mesh_stage::{MeshParams, MeshReport};
use std::time::Instant;

/// What a study reads of a run.
struct Meshed {
    report: MeshReport,
}

/// `seg` meshed with `p` through `calcify` (no post-processing; y_ca2 when the resample
/// factor is 1).
fn mesh(seg: &Volume<u8>, heart: &VolumeMesh, p: &MeshParams) -> anyhow::Result<Meshed> {
    let c = calcify_case(Mask::U8(seg), heart, p)?;
    Ok(Meshed { report: c.report.mesh.ok_or_else(|| anyhow::anyhow!("no mesh report"))? })
}

fn print_report(r: &calcmesh_pipeline::mesh_stage::MeshReport) {
    for s in &r.stages {
        println!("{:16} {:7.3} s  {:?}", s.stage, s.seconds, s.steps);
        println!("                 {:?}", s.counts);
        if !s.warnings.is_empty() {
            println!("                 warnings {:?}", s.warnings);
        }
    }
    println!("total {:.3} s success {} {:?}", r.seconds, r.metrics.success, r.metrics.failure);
    println!(
        "dice {:?} hd95 {:?} cd {:?} merged {} quality {:?}",
        r.metrics.dice, r.metrics.hd95_mm, r.metrics.cd_mm, r.metrics.merged_nodes, r.metrics.quality
    );
}

#[test]
#[ignore = "timing of the default phantom from its fine truth; prints numbers"]
fn default_phantom_fine_truth() {
    let ph = generate_model(&PhantomParams::default()).unwrap();
    let p = MeshParams { resample_factor: 1, ..Default::default() };
    let out = mesh(&ph.truth_fine, &ph.heart, &p).unwrap();
    print_report(&out.report);
}

#[test]
#[ignore = "timing of the default phantom; prints numbers"]
fn default_phantom_timing() {
    let t = Instant::now();
    let ph = generate_model(&PhantomParams::default()).unwrap();
    println!(
        "phantom model: {:.2} s, heart {} nodes {} cells, truth {:?}",
        t.elapsed().as_secs_f64(),
        ph.heart.num_nodes(),
        ph.heart.num_cells(),
        ph.truth.dims
    );
    let out = mesh(&ph.truth, &ph.heart, &MeshParams::default()).unwrap();
    let r = &out.report;
    print_report(r);
    let _ = Preset::Mild;
}

#[test]
#[ignore = "background parameter study on the default phantom; prints numbers"]
fn background_parameter_study() {
    use calcmesh_pipeline::background::{background, BackgroundParams};
    use calcmesh_pipeline::parts::PartMap;
    let ph = generate_model(&PhantomParams::default()).unwrap();
    let roles = PartMap::default().classify(&ph.heart).unwrap();
    let y = calcmesh_pipeline::mesh_stage::prepare_segmentation(&ph.truth_fine, &ph.heart, 15.0, 1).unwrap();
    for (q, g, refine) in
        [(None, 0.25, true), (Some(2.0), 0.25, true), (None, 0.5, true), (Some(2.0), 0.5, true), (None, 0.5, false)]
    {
        let p = BackgroundParams { quality_ratio: q, offset_grid_fraction: g, ..Default::default() };
        let t = Instant::now();
        let bg = background(&ph.heart, &roles, 1.25, 1.25 / 3.0, if refine { Some(&y) } else { None }, &p).unwrap();
        println!(
            "q {q:?} g {g} refine {refine}: {:.2} s tetgen {:.2} s, tets {} offset tris {} refine pts {} meanSJ {:.3}",
            t.elapsed().as_secs_f64(),
            bg.report.step_seconds("tetgen").unwrap(),
            bg.num_domain_tets,
            bg.offset_surface.num_triangles(),
            bg.report.counts["refine_points"],
            bg.report.values["mean_scaled_jacobian"]
        );
    }
}

#[test]
#[ignore = "TetGen phase timings of the default phantom's background PLC"]
fn background_tetgen_phases() {
    use calcmesh_mesh::spatial::TriangleBvh;
    use calcmesh_pipeline::background::{heart_surface, offset_surface};
    use calcmesh_pipeline::parts::PartMap;
    let ph = generate_model(&PhantomParams::default()).unwrap();
    let roles = PartMap::default().classify(&ph.heart).unwrap();
    let hs = heart_surface(&ph.heart, &roles, false).unwrap();
    let bvh = TriangleBvh::new(&hs);
    let off = offset_surface(&hs, &bvh, 12.5, 6.25, 10).unwrap();
    let nh = hs.num_vertices() as u32;
    let mut plc = calcmesh_tetgen::Plc::default();
    plc.points.extend_from_slice(&hs.vertices);
    plc.points.extend_from_slice(&off.surface.vertices);
    plc.triangles.extend_from_slice(&hs.triangles);
    plc.triangles.extend(off.surface.triangles.iter().map(|t| t.map(|v| v + nh)));
    for sw in ["pYV", "pYq2V", "pV"] {
        let t = Instant::now();
        let out = calcmesh_tetgen::tetrahedralize(&plc, &calcmesh_tetgen::Options::new(sw)).unwrap();
        println!("== {sw}: {:.2} s, {} tets", t.elapsed().as_secs_f64(), out.tets.len());
        for l in out.log.lines().filter(|l| l.contains("seconds") || l.contains("Steiner") || l.contains("time")) {
            println!("   {l}");
        }
    }
}

#[test]
#[ignore = "parameter study on moderate phantoms; prints numbers"]
fn quality_parameter_study() {
    let phantoms: Vec<_> = (0..4u64)
        .map(|seed| generate_model(&PhantomParams { seed, preset: Preset::Moderate, ..Default::default() }).unwrap())
        .collect();
    for q in [Some(2.0), None] {
        for (d, b) in [(0.02, 0.2), (0.5, 0.5), (1.0, 1.0)] {
            let mut p = MeshParams { resample_factor: 1, ..Default::default() };
            p.background.quality_ratio = q;
            p.dmtet.min_abs_sdf = d;
            p.dmtet.min_boundary_sdf = b;
            let (mut dice, mut hd, mut sj, mut minsj, mut ok, mut t) = (0.0, 0.0, 0.0, 1.0f64, 0, 0.0);
            for ph in &phantoms {
                let out = mesh(&ph.truth_fine, &ph.heart, &p).unwrap();
                let m = &out.report.metrics;
                ok += m.success as usize;
                dice += m.dice.unwrap_or(0.0) / 4.0;
                hd += m.hd95_mm.unwrap_or(0.0) / 4.0;
                sj += m.quality.mean_scaled_jacobian / 4.0;
                minsj = minsj.min(m.quality.min_scaled_jacobian);
                t += out.report.seconds / 4.0;
            }
            println!("q {q:?} push {d} bnd {b}: ok {ok}/4 dice {dice:.3} hd95 {hd:.3} meanSJ {sj:.3} minSJ {minsj:.4} time {t:.2}");
        }
    }
}

/// Issue 4's numbers: 20 seeds × mild / moderate / severe, truth segmentation on the 3×
/// grid (`truth_fine`, resample factor 1), default parameters.
#[test]
#[ignore = "evaluation: 60 phantoms; prints the table"]
fn evaluate_presets() {
    for preset in [Preset::Mild, Preset::Moderate, Preset::Severe] {
        let (mut n, mut ok) = (0usize, 0usize);
        let mut acc = [0.0f64; 6]; // dice, hd95, cd, merged, sj, seconds
        let mut stage_t: std::collections::BTreeMap<String, f64> = Default::default();
        let mut worst = (f64::INFINITY, 0u64);
        let mut with_surface = 0usize;
        for seed in 0..20u64 {
            let ph = generate_model(&PhantomParams { seed, preset, ..Default::default() }).unwrap();
            let p = MeshParams { resample_factor: 1, ..Default::default() };
            let out = match mesh(&ph.truth_fine, &ph.heart, &p) {
                Ok(o) => o,
                Err(e) => {
                    println!("{preset:?} seed {seed}: ERROR {e}");
                    n += 1;
                    continue;
                }
            };
            let r = &out.report;
            let m = &r.metrics;
            n += 1;
            if !m.success {
                println!("{preset:?} seed {seed}: FAILED {:?}", m.failure);
                continue;
            }
            ok += 1;
            match (m.dice, m.hd95_mm, m.cd_mm) {
                (Some(d), Some(h), Some(c)) => {
                    acc[0] += d;
                    acc[1] += h;
                    acc[2] += c;
                    with_surface += 1;
                }
                _ => println!("{preset:?} seed {seed}: no calcification surface ({} fine voxels)", r.calcified_voxels),
            }
            if m.dice.is_some_and(|d| d < 0.7) {
                println!("{preset:?} seed {seed}: Dice {:.3} ({} fine voxels)", m.dice.unwrap(), r.calcified_voxels);
            }
            acc[3] += m.merged_nodes as f64;
            acc[4] += m.quality.mean_scaled_jacobian;
            acc[5] += r.seconds;
            if m.quality.min_scaled_jacobian < worst.0 {
                worst = (m.quality.min_scaled_jacobian, seed);
            }
            for s in &r.stages {
                *stage_t.entry(s.stage.clone()).or_default() += s.seconds;
            }
        }
        let k = ok.max(1) as f64;
        let ks = with_surface.max(1) as f64;
        println!(
            "{preset:?}: success {ok}/{n}; Dice {:.3}  HD95 {:.3} mm  CD {:.3} mm (over {with_surface} cases with a surface)  merged nodes {:.0}  mean |J| {:.3}  (min |J| {:.4} seed {})  time {:.2} s",
            acc[0] / ks, acc[1] / ks, acc[2] / ks, acc[3] / k, acc[4] / k, worst.0, worst.1, acc[5] / k
        );
        let st: Vec<String> = stage_t.iter().map(|(s, t)| format!("{s} {:.3}", t / k)).collect();
        println!("   mean stage seconds: {}", st.join(", "));
    }
}
