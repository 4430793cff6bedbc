//! Times the default phantom: `cargo run --release -p calcmesh-phantom --example bench_phantom
//! [-- --seed N --preset P --size N --spacing MM --reps R --out DIR]`. With `--out`, also
//! writes the files and previews there and times that.

use calcmesh_phantom::{generate, generate_model, PhantomParams, Preset};
use std::time::Instant;

/// Process CPU time (user + system), seconds, from /proc (Linux); 0 elsewhere.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let fields: Vec<&str> = stat.rsplit(')').next().unwrap_or("").split_whitespace().collect();
    let ticks = |i: usize| fields.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // after the command name: state is field 0, utime 11, stime 12 (clock ticks, 100 Hz)
    (ticks(11) + ticks(12)) / 100.0
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let get = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let mut params = PhantomParams::default();
    if let Some(s) = get("--seed") {
        params.seed = s.parse().expect("--seed N");
    }
    if let Some(p) = get("--preset") {
        params.preset = p.parse::<Preset>().expect("--preset none|mild|moderate|severe|default");
    }
    if let Some(s) = get("--size") {
        params.size = s.parse().expect("--size N");
    }
    if let Some(s) = get("--spacing") {
        params.spacing = s.parse().expect("--spacing MM");
    }
    params.streaks = args.iter().any(|a| a == "--streaks");
    params.motion = args.iter().any(|a| a == "--motion");
    if let Some(o) = get("--open") {
        params.open_fraction = o.parse().expect("--open F");
    }
    let reps: usize = get("--reps").map(|s| s.parse().expect("--reps R")).unwrap_or(3);
    println!("threads: {}", rayon::current_num_threads());
    let mut best = f64::INFINITY;
    let mut best_cpu = f64::INFINITY;
    let mut best_model = f64::INFINITY;
    let mut last = None;
    for _ in 0..reps {
        let t = Instant::now();
        let m = generate_model(&params).expect("phantom model");
        best_model = best_model.min(t.elapsed().as_secs_f64());
        drop(m);
        let t = Instant::now();
        let c = cpu_seconds();
        let ph = generate(&params).expect("phantom");
        best = best.min(t.elapsed().as_secs_f64());
        best_cpu = best_cpu.min(cpu_seconds() - c);
        last = Some(ph);
    }
    let ph = last.expect("at least one repetition");
    println!(
        "phantom seed {} preset {} {}^3 at {} mm: generate {:.3} s wall, {:.2} s CPU (best of {reps}), model only {:.3} s wall",
        params.seed, params.preset, params.size, params.spacing, best, best_cpu, best_model
    );
    println!(
        "  mesh {} nodes {} hex (min scaled Jacobian {:.3}), {} nodules ({} dropped), truth {} fine voxels = {:.1} mm³, surface {} triangles",
        ph.info.mesh.nodes,
        ph.info.mesh.elements,
        ph.info.mesh.min_scaled_jacobian,
        ph.info.nodules.len(),
        ph.info.nodules_dropped,
        ph.info.truth.fine_voxels,
        ph.info.truth.volume_mm3,
        ph.info.truth.surface_triangles
    );
    if let Some(out) = get("--out") {
        let t = Instant::now();
        let files = ph.write(std::path::Path::new(&out), true).expect("write");
        println!("  wrote {} files to {out} in {:.3} s", files.len(), t.elapsed().as_secs_f64());
    }
}
