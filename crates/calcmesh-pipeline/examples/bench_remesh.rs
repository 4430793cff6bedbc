//! ConstrainedRemesh numbers (issue 5):
//!
//! 1. the remesh stage time (all rounds and every candidate's TetGen call included) on the
//!    default phantom from its fine truth (`PhantomParams::default()`, `truth_fine` as
//!    y_ca2, `resample_factor` 1), with what each solid did;
//! 2. `mesh_stage::mesh` with the remeshing off and on over a phantom cohort (presets
//!    mild / moderate / severe in turn, seeds from `FIRST_SEED`): success, Dice, HD95, CD,
//!    mean scaled Jacobian and minimum dihedral angle of the calcification tetrahedra.
//!
//! ```text
//! cargo run --release -p calcmesh-pipeline --example bench_remesh -- [CASES] [FIRST_SEED]
//! ```
//! (defaults: 10 cases, seed 1). DMTetOpt stays as `OptParams::default()` leaves it.

use calcmesh_phantom::{generate_model, PhantomParams, Preset};
use calcmesh_pipeline::mesh_stage::{mesh, MeshParams, MeshReport};
use calcmesh_pipeline::remesh::RemeshParams;
use std::time::Instant;

fn params(remesh: bool) -> MeshParams {
    MeshParams {
        resample_factor: 1,
        remesh: RemeshParams { enabled: remesh, ..Default::default() },
        ..Default::default()
    }
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n;
    (m, var.sqrt())
}

#[derive(Default)]
struct Row {
    success: usize,
    cases: usize,
    dice: Vec<f64>,
    hd95: Vec<f64>,
    cd: Vec<f64>,
    sj: Vec<f64>,
    min_dih: Vec<f64>,
    min_sj: Vec<f64>,
    remesh_s: Vec<f64>,
    tets: Vec<f64>,
}

impl Row {
    fn add(&mut self, r: &MeshReport) {
        self.cases += 1;
        self.success += r.metrics.success as usize;
        self.dice.extend(r.metrics.dice);
        self.hd95.extend(r.metrics.hd95_mm);
        self.cd.extend(r.metrics.cd_mm);
        let q = &r.metrics.quality;
        if q.count > 0 {
            self.sj.push(q.mean_scaled_jacobian);
            self.min_dih.push(q.min_dihedral_deg);
            self.min_sj.push(q.min_scaled_jacobian);
            self.tets.push(q.count as f64);
        }
        self.remesh_s.extend(r.stage_seconds("remesh"));
    }

    fn line(&self, name: &str) -> String {
        let (sj, sjsd) = mean_sd(&self.sj);
        let worst = self.min_dih.iter().cloned().fold(f64::INFINITY, f64::min);
        format!(
            "| {name} | {:.0} % | {:.3} | {:.3} | {:.3} | {:.3} ± {:.3} | {:.2} / {:.2} | {:.3} | {:.0} | {} |",
            100.0 * self.success as f64 / self.cases.max(1) as f64,
            mean_sd(&self.dice).0,
            mean_sd(&self.hd95).0,
            mean_sd(&self.cd).0,
            sj,
            sjsd,
            worst,
            mean_sd(&self.min_dih).0,
            self.min_sj.iter().cloned().fold(f64::INFINITY, f64::min),
            mean_sd(&self.tets).0,
            if self.remesh_s.is_empty() { "—".to_string() } else { format!("{:.2}", mean_sd(&self.remesh_s).0) },
        )
    }
}

fn print_remesh_stage(r: &MeshReport) {
    if let Some(s) = r.stages.iter().find(|s| s.stage == "remesh") {
        println!("remesh stage {:.3} s, steps {:?}", s.seconds, s.steps);
        println!("  counts {:?}", s.counts);
        for w in &s.warnings {
            println!("  warning {}: {}", w.code, w.message);
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let cases: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(10);
    let first: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1);
    println!("threads: {}", rayon::current_num_threads());

    // 1. default phantom
    let ph = generate_model(&PhantomParams::default()).expect("default phantom");
    for remesh in [false, true] {
        let t = Instant::now();
        let out = mesh(&ph.truth_fine, &ph.heart, &params(remesh)).expect("mesh stage");
        let r = &out.report;
        println!(
            "default phantom, remesh {remesh}: mesh stage {:.2} s, success {}, dice {:.3}, hd95 {:.3} mm, cd {:.3} mm, \
             |J| {:.3}, min dihedral {:.2}°, tets {}",
            t.elapsed().as_secs_f64(),
            r.metrics.success,
            r.metrics.dice.unwrap_or(f64::NAN),
            r.metrics.hd95_mm.unwrap_or(f64::NAN),
            r.metrics.cd_mm.unwrap_or(f64::NAN),
            r.metrics.quality.mean_scaled_jacobian,
            r.metrics.quality.min_dihedral_deg,
            r.metrics.quality.count
        );
        if !r.metrics.success {
            println!("  failure: {:?}", r.metrics.failure);
        }
        if remesh {
            print_remesh_stage(r);
            println!(
                "ConstrainedRemesh + all its tetrahedralisations, default phantom: {:.3} s",
                r.stage_seconds("remesh").unwrap_or(f64::NAN)
            );
        }
    }

    // 2. cohort
    let presets = [Preset::Mild, Preset::Moderate, Preset::Severe];
    let (mut off, mut on) = (Row::default(), Row::default());
    for i in 0..cases {
        let seed = first + i as u64;
        let preset = presets[i % 3];
        let ph = generate_model(&PhantomParams { seed, preset, ..Default::default() }).expect("phantom");
        for remesh in [false, true] {
            let out = mesh(&ph.truth_fine, &ph.heart, &params(remesh)).expect("mesh stage");
            let r = &out.report;
            let q = &r.metrics.quality;
            println!(
                "seed {seed:3} {preset:9} remesh {remesh:5}: success {:5} dice {:.3} hd95 {:.3} cd {:.3} |J| {:.3} \
                 min dih {:5.2} tets {:6} remesh {:.2} s {}",
                r.metrics.success,
                r.metrics.dice.unwrap_or(f64::NAN),
                r.metrics.hd95_mm.unwrap_or(f64::NAN),
                r.metrics.cd_mm.unwrap_or(f64::NAN),
                q.mean_scaled_jacobian,
                q.min_dihedral_deg,
                q.count,
                r.stage_seconds("remesh").unwrap_or(0.0),
                if r.metrics.success { String::new() } else { format!("{:?}", r.metrics.failure) }
            );
            if remesh {
                on.add(r);
            } else {
                off.add(r);
            }
        }
    }
    println!();
    println!("{cases} phantoms (seeds {first}–{}), truth_fine, resample_factor 1:", first + cases as u64 - 1);
    println!("| remesh | success | Dice | HD95 mm | CD mm | mean |J| ± sd | min dihedral ° (worst / mean) | min |J| | tets | remesh s |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    println!("{}", off.line("off"));
    println!("{}", on.line("on"));
}
