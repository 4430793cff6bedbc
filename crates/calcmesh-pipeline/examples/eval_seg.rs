//! Evaluation of the segmentation stages over a phantom cohort (issues 6 and 7):
//!
//! 1. **Post-processing** (PostProcessCa2Seg) on the phantom truth degraded the way a real
//!    segmenter errs — eroded by 1–2 voxels next to tissue, a few small false-positive
//!    islands (in the lumen and outside the aorta), 1-voxel shifts of whole nodules —
//!    reporting CD_heart before/after, Dice before (image grid) / after (3× grid),
//!    false-positive islands outside the aorta before/after, and time per case.
//! 2. **Threshold segmenter** over every preset: Dice on non-empty targets and
//!    false-positive voxels on empty ones.
//!
//! ```text
//! cargo run --release -p calcmesh-pipeline --example eval_seg -- [CASES] [FIRST_SEED]
//! ```
//! (defaults: 30 cases, seed 1). Prints per-case lines and Markdown tables.

use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::topology::boundary_surface;
use calcmesh_mesh::voxelize::voxelize_cells;
use calcmesh_mesh::Volume;
use calcmesh_phantom::{generate, Phantom, PhantomParams, Preset};
use calcmesh_pipeline::morphology::{edt, label_components};
use calcmesh_pipeline::parts::{PartMap, Role};
use calcmesh_pipeline::postprocess::{postprocess, PostprocessParams};
use calcmesh_pipeline::seg_metrics::{cd_heart, dice};
use calcmesh_pipeline::segment::{threshold, ThresholdParams};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mode = args.first().cloned().unwrap_or_else(|| "all".into());
    let cases: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(30);
    let first: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1);
    let verbose = args.iter().any(|a| a == "-v");
    let mut variants: Vec<(String, ThresholdParams)> = args
        .iter()
        .filter_map(|a| a.strip_prefix("--variant="))
        .map(|j| (j.to_string(), serde_json::from_str(j).expect("--variant=JSON of ThresholdParams")))
        .collect();
    if variants.is_empty() {
        variants.push(("default".into(), ThresholdParams::default()));
    }
    println!("threads: {}", rayon::current_num_threads());
    if mode == "post" || mode == "all" {
        eval_postprocess(cases, first);
    }
    if mode == "threshold" || mode == "all" {
        eval_threshold(cases, first + 1000, &variants, verbose);
    }
}

/// Per-case result of the post-processing evaluation.
struct PostCase {
    preset: Preset,
    cd_heart: (f64, f64),
    dice: (f64, f64),
    dice_fine: (f64, f64),
    fp_outside: (usize, usize),
    seconds: f64,
}

fn heart_tissue(p: &Phantom) -> (Vec<Role>, Volume<u8>) {
    let roles = PartMap::default().classify(&p.heart).expect("phantom parts").roles;
    let tissue = voxelize_cells(&p.heart, |c| roles[c] != Role::Other, p.image.dims, *p.image.affine());
    (roles, tissue)
}

/// The truth degraded like a segmenter's output; also returns the false-positive
/// islands placed outside the aorta (their voxels).
fn degrade(p: &Phantom, tissue: &Volume<u8>, seed: u64) -> (Volume<u8>, Vec<Vec<usize>>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5e9_c0de);
    let spacing = p.image.spacing();
    let s = spacing.iter().sum::<f64>() / 3.0;
    let d_tissue = edt(tissue, spacing);
    let dims = p.image.dims;
    // 1. erosion next to tissue by 1 or 2 voxels (per case)
    let erode = if rng.gen_bool(0.5) { 1.0 } else { 2.0 };
    let mut y = p.truth.clone();
    for (n, v) in y.data.iter_mut().enumerate() {
        if *v != 0 && d_tissue[n] <= erode * s + 1e-6 {
            *v = 0;
        }
    }
    // 2. 1-voxel shifts of whole components (each with probability ½, random axis/sign)
    let comps = label_components(&y);
    let shifts: Vec<[i64; 3]> = (0..comps.count())
        .map(|_| {
            if rng.gen_bool(0.5) {
                let mut d = [0i64; 3];
                d[rng.gen_range(0..3)] = if rng.gen_bool(0.5) { 1 } else { -1 };
                d
            } else {
                [0; 3]
            }
        })
        .collect();
    let mut shifted = Volume::filled(dims, *y.affine(), 0u8);
    for (n, &l) in comps.labels.iter().enumerate() {
        if l == 0 {
            continue;
        }
        let v = y.ijk(n).map(|x| x as i64);
        let d = shifts[l as usize - 1];
        let q = [v[0] + d[0], v[1] + d[1], v[2] + d[2]];
        if (0..3).all(|a| q[a] >= 0 && q[a] < dims[a] as i64) {
            shifted.set(q[0] as usize, q[1] as usize, q[2] as usize, 1);
        }
    }
    let mut y = shifted;
    // 3. false-positive islands of 1–3 voxels: 2–3 in the lumen near the valve (blood,
    //    2–6 mm from tissue), 2–3 outside the aorta (fat, 4–12 mm from tissue)
    let (hlo, hhi) = p.heart.bounding_box().unwrap();
    let (lo, hi) = p.image.index_box(hlo, hhi, 10.0);
    let mut outside = Vec::new();
    for kind in 0..2 {
        let want = rng.gen_range(2..=3);
        let mut placed = 0;
        for _ in 0..20000 {
            if placed == want {
                break;
            }
            let v = [0, 1, 2].map(|a| rng.gen_range(lo[a]..hi[a]));
            let n = y.index(v[0], v[1], v[2]);
            let hu = p.image.data[n];
            let d = d_tissue[n];
            let ok =
                if kind == 0 { hu > 250.0 && (2.0..6.0).contains(&d) } else { hu < 100.0 && (4.0..12.0).contains(&d) };
            if !ok || tissue.data[n] != 0 || p.truth.data[n] != 0 {
                continue;
            }
            let size = rng.gen_range(1..=3);
            let mut vox = vec![n];
            for t in 1..size {
                let mut q = v;
                q[t % 3] = (q[t % 3] + 1).min(dims[t % 3] - 1);
                vox.push(y.index(q[0], q[1], q[2]));
            }
            for &m in &vox {
                y.data[m] = 1;
            }
            if kind == 1 {
                outside.push(vox);
            }
            placed += 1;
        }
    }
    (y, outside)
}

fn eval_postprocess(cases: usize, first: u64) {
    let presets = [Preset::Mild, Preset::Moderate, Preset::Severe, Preset::Default];
    let mut rows = Vec::new();
    println!("\n## PostProcessCa2Seg on degraded truth\n");
    for c in 0..cases {
        let seed = first + c as u64;
        let preset = presets[c % presets.len()];
        let params = PhantomParams { seed, preset, ..Default::default() };
        let p = match generate(&params) {
            Ok(p) => p,
            Err(e) => {
                println!("seed {seed} {preset}: phantom failed: {e}");
                continue;
            }
        };
        let (_, tissue) = heart_tissue(&p);
        let (y0, outside) = degrade(&p, &tissue, seed);
        let bvh = TriangleBvh::new(&boundary_surface(&p.heart, |_| true));
        let t = Instant::now();
        let out = match postprocess(&y0, &p.heart, &PartMap::default(), &PostprocessParams::default()) {
            Ok(o) => o,
            Err(e) => {
                println!("seed {seed} {preset}: postprocess failed: {e}");
                continue;
            }
        };
        let seconds = t.elapsed().as_secs_f64();
        let y = &out.y_ca2;
        let cd = (cd_heart(&y0, &bvh).unwrap_or(f64::NAN), cd_heart(y, &bvh).unwrap_or(f64::NAN));
        let d = (dice(&y0, &p.truth).unwrap(), dice(y, &p.truth_fine).unwrap());
        // the same comparison on the 3× grid: the degraded input and the truth, upsampled
        let d_fine_before = dice(&y0.resample_nearest(y.dims, *y.affine()), &p.truth_fine).unwrap();
        let d_ceiling = dice(&p.truth.resample_nearest(y.dims, *y.affine()), &p.truth_fine).unwrap();
        // outside islands surviving: an output voxel whose centre is within 1 image voxel
        // of an inserted outside island
        let s = p.image.spacing()[0];
        let fine_pts: Vec<[f64; 3]> =
            (0..y.len()).filter(|&n| y.data[n] != 0).map(|n| y.voxel_to_world(y.ijk(n).map(|x| x as f64))).collect();
        let survived = outside
            .iter()
            .filter(|isl| {
                isl.iter().any(|&n| {
                    let w = p.image.voxel_to_world(p.image.ijk(n).map(|x| x as f64));
                    fine_pts.iter().any(|q| (0..3).map(|a| (w[a] - q[a]).powi(2)).sum::<f64>() <= s * s)
                })
            })
            .count();
        println!(
            "seed {seed:3} {:8} CD_heart {:.3} -> {:.3} mm  Dice {:.3} -> {:.3} (3x grid: input {:.3}, upsampled truth {:.3})  outside FP islands {} -> {}  {:.2} s  (iterations {:?}, {:?})",
            preset.name(),
            cd.0,
            cd.1,
            d.0,
            d.1,
            d_fine_before,
            d_ceiling,
            outside.len(),
            survived,
            seconds,
            out.report.iterations,
            out.report.stop_reasons
        );
        rows.push(PostCase {
            preset,
            cd_heart: cd,
            dice: d,
            dice_fine: (d_fine_before, d_ceiling),
            fp_outside: (outside.len(), survived),
            seconds,
        });
    }
    // means over the cases where the value is defined (CD_heart is undefined for an empty mask)
    let mean = |f: &dyn Fn(&PostCase) -> f64| {
        let v: Vec<f64> = rows.iter().map(f).filter(|x| x.is_finite()).collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    let undefined = rows.iter().filter(|r| !r.cd_heart.0.is_finite() || !r.cd_heart.1.is_finite()).count();
    println!("\n(CD_heart undefined — empty mask — in {undefined} of {} cases; left out of its means)", rows.len());
    let cd0 = mean(&|r| r.cd_heart.0);
    let cd1 = mean(&|r| r.cd_heart.1);
    let d0 = mean(&|r| r.dice.0);
    let d1 = mean(&|r| r.dice.1);
    let df0 = mean(&|r| r.dice_fine.0);
    let dfc = mean(&|r| r.dice_fine.1);
    let fp0: usize = rows.iter().map(|r| r.fp_outside.0).sum();
    let fp1: usize = rows.iter().map(|r| r.fp_outside.1).sum();
    let t_mean = mean(&|r| r.seconds);
    let t_max = rows.iter().map(|r| r.seconds).fold(0.0, f64::max);
    let t_default: Vec<f64> = rows.iter().filter(|r| r.preset == Preset::Default).map(|r| r.seconds).collect();
    println!("\n| cases | CD_heart before (mm) | CD_heart after (mm) | change | Dice before | Dice after | Dice loss | Dice on 3× grid: upsampled input / upsampled truth | outside FP islands before → after | time mean / max (s) | time default preset mean (s) |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    println!(
        "| {} | {:.3} | {:.3} | {:+.1} % | {:.3} | {:.3} | {:.3} | {:.3} / {:.3} | {} → {} | {:.2} / {:.2} | {:.2} |",
        rows.len(),
        cd0,
        cd1,
        100.0 * (cd1 - cd0) / cd0,
        d0,
        d1,
        d0 - d1,
        df0,
        dfc,
        fp0,
        fp1,
        t_mean,
        t_max,
        t_default.iter().sum::<f64>() / t_default.len().max(1) as f64
    );
}

/// One cohort phantom kept for the threshold evaluation (the fine grids dropped).
struct Case {
    seed: u64,
    preset: Preset,
    artefacts: bool,
    image: Volume<f32>,
    heart: calcmesh_mesh::VolumeMesh,
    truth: Volume<u8>,
}

fn eval_threshold(cases: usize, first: u64, variants: &[(String, ThresholdParams)], verbose: bool) {
    println!("\n## Threshold segmenter\n");
    let mut cohort = Vec::new();
    for artefacts in [false, true] {
        for c in 0..cases {
            let seed = first + c as u64;
            let preset = Preset::ALL[c % Preset::ALL.len()];
            let params = PhantomParams { seed, preset, streaks: artefacts, motion: artefacts, ..Default::default() };
            match generate(&params) {
                Ok(p) => cohort.push(Case { seed, preset, artefacts, image: p.image, heart: p.heart, truth: p.truth }),
                Err(e) => println!("seed {seed} {preset}: phantom failed: {e}"),
            }
        }
    }
    for (name, tp) in variants {
        println!("\n### variant {name}: {}\n", serde_json::to_string(tp).unwrap());
        // (artefacts, preset) -> (dice values, fp values)
        let mut acc: std::collections::BTreeMap<(bool, usize), (Vec<f64>, Vec<usize>)> = Default::default();
        let mut times = Vec::new();
        for case in &cohort {
            let t = Instant::now();
            let out = match threshold(&case.image, &case.heart, &PartMap::default(), tp) {
                Ok(o) => o,
                Err(e) => {
                    println!("seed {} {}: threshold failed: {e}", case.seed, case.preset);
                    continue;
                }
            };
            times.push(t.elapsed().as_secs_f64());
            let pi = Preset::ALL.iter().position(|&p| p == case.preset).unwrap();
            let e = acc.entry((case.artefacts, pi)).or_default();
            let truth_voxels = case.truth.data.iter().filter(|&&v| v != 0).count();
            let r = &out.report;
            let inter = out.y0.data.iter().zip(&case.truth.data).filter(|(&a, &b)| a != 0 && b != 0).count();
            if truth_voxels == 0 {
                e.1.push(r.voxels);
            } else {
                e.0.push(dice(&out.y0, &case.truth).unwrap());
            }
            if verbose {
                println!(
                    "seed {:4} {:8} art {} pred {:5} truth {:5} tp {:5} dice {:.3} (LA {:.0} SD {:.1} tissue {:.0} blur {:.2} SD_E {:.1} T {:.0}, kept {} far {} small {}) {:.2} s",
                    case.seed,
                    case.preset.name(),
                    case.artefacts as u8,
                    r.voxels,
                    truth_voxels,
                    inter,
                    if truth_voxels > 0 { 2.0 * inter as f64 / (r.voxels + truth_voxels) as f64 } else { f64::NAN },
                    r.lumen_mean_hu,
                    r.lumen_sd_hu,
                    r.tissue_hu,
                    r.blur_mm,
                    r.excess_sd_hu,
                    r.threshold_hu,
                    r.components_kept,
                    r.components_removed_far,
                    r.components_removed_small,
                    r.seconds
                );
            }
        }
        println!("| artefacts | preset | cases | Dice mean | Dice min | FP voxels mean | FP max |");
        println!("|---|---|---|---|---|---|---|");
        for art in [false, true] {
            let mut all_d = Vec::new();
            let mut all_fp = Vec::new();
            for (pi, p) in Preset::ALL.iter().enumerate() {
                let Some((d, fp)) = acc.get(&(art, pi)) else { continue };
                all_d.extend_from_slice(d);
                all_fp.extend_from_slice(fp);
                println!(
                    "| {} | {} | {} | {} |",
                    if art { "on" } else { "off" },
                    p.name(),
                    d.len() + fp.len(),
                    stats(d, fp)
                );
            }
            println!(
                "| {} | **all** | {} | {} |",
                if art { "on" } else { "off" },
                all_d.len() + all_fp.len(),
                stats(&all_d, &all_fp)
            );
        }
        println!("time per case mean {:.2} s", times.iter().sum::<f64>() / times.len().max(1) as f64);
    }
}

fn stats(d: &[f64], fp: &[usize]) -> String {
    let dm = if d.is_empty() { "—".into() } else { format!("{:.3}", d.iter().sum::<f64>() / d.len() as f64) };
    let dmin =
        if d.is_empty() { "—".into() } else { format!("{:.3}", d.iter().copied().fold(f64::INFINITY, f64::min)) };
    let fm =
        if fp.is_empty() { "—".into() } else { format!("{:.1}", fp.iter().sum::<usize>() as f64 / fp.len() as f64) };
    let fmax = fp.iter().max().map(|m| m.to_string()).unwrap_or_else(|| "—".into());
    format!("{dm} | {dmin} | {fm} | {fmax}")
}
