//! `calcmesh eval-seg-study`: studies of the segmentation stages over a phantom cohort
//! (issues 6 and 7), beyond the paper's Table 1 of `calcmesh eval-seg`:
//!
//! 1. **`post`: post-processing** (PostProcessCa2Seg, issue 6's numbers) on the phantom
//!    truth degraded the way a real segmenter errs (see `degrade`: eroded by 1–2 voxels
//!    next to tissue but never below half a component, 1-voxel shifts of whole nodules,
//!    small false-positive islands in the lumen and outside the aorta), reporting CD_heart
//!    of input and output, the Dice of the degraded input vs the truth and of the output vs
//!    the 3× truth, the *Dice loss* on one grid (the input upsampled to the 3× grid vs the
//!    output, both against the 3× truth), the outside islands left, and time per case.
//! 2. **`threshold`: the threshold segmenter** over every preset, artefacts off and on:
//!    Dice on non-empty targets and false-positive voxels on empty ones, per preset
//!    (`--per-case`: a line per case; `--variant JSON` evaluates `ThresholdParams` variants
//!    on the same cohort; `--diag`: where the errors lie against the truth's partial volume
//!    — lost lesions, FN voxels just over ½ calcium, FP voxels with some calcium or none, in
//!    heart tissue, per truth-component size — and the Dice a pointwise rule reaches on the
//!    noise-free calcium fraction blurred like the calcium, and the per-lesion ceiling: that
//!    field with each lesion cut at the fraction of its peak that the truth says is best.
//!    `--oracle-dump` prints each such lesion (peak, voxels at ½, truth voxels, best cut:
//!    the data the size-adaptive cut of `segment` was calibrated on); `--oracle-const F`
//!    cuts every lesion at F instead of its best). `--oracle-real`: the same per-lesion
//!    ceiling on the *real* images — the segmenter run at fractions 0.15–0.85, each lesion
//!    (a component of its mask at ½, with the voxels of the other masks it reaches) taking
//!    the fraction the truth says is best: the most any rule that only chooses each
//!    lesion's cut can reach (≈ 15× the run time). `--noise HU` gives every phantom that
//!    noise σ instead of its own (the geometry, blur and artefacts stay the same):
//!    `--noise 0` separates what noise costs from what the background model and the cut
//!    cost.
//! 3. **`probe`**: one threshold-cohort case (seed `--seed-base`, artefacts off): its
//!    nodules and every truth, predicted or ≥ ¼-calcium voxel with its HU and calcium
//!    fraction.
//!
//! ```text
//! calcmesh eval-seg-study [post|threshold|all] [--phantoms 30] [--seed-base 1] [--per-case]
//!     [--diag] [--oracle-real] [--noise HU] [--variant JSON ...] [--config FILE]
//! calcmesh eval-seg-study probe --seed-base SEED [--variant JSON]
//! ```
//! (default: all; the threshold cohort uses seeds seed-base + 1000 …). The threshold
//! segmenter's parameters are the `[segment]` table of `--config` (the `default` variant
//! when no `--variant` is given), the post-processing's the `[postprocess]` table. Prints
//! per-case lines and Markdown tables.

use anyhow::{Context, Result};
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::topology::boundary_surface;
use calcmesh_mesh::voxelize::voxelize_cells;
use calcmesh_mesh::Volume;
use calcmesh_phantom::cta::gaussian_blur;
use calcmesh_phantom::raster::coarse_fraction;
use calcmesh_phantom::{generate, Phantom, PhantomParams, Preset};
use calcmesh_pipeline::config::Config;
use calcmesh_pipeline::morphology::{dilate, edt, label_components, neighbours, StructuringElement};
use calcmesh_pipeline::parts::{PartMap, Role};
use calcmesh_pipeline::postprocess::{postprocess, PostprocessParams};
use calcmesh_pipeline::seg_metrics::{cd_heart, dice};
use calcmesh_pipeline::segment::{threshold, ThresholdParams};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

/// Which study `calcmesh eval-seg-study` runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Study {
    /// PostProcessCa2Seg on a degraded truth.
    Post,
    /// The threshold segmenter per preset, artefacts off and on.
    Threshold,
    /// `post`, then `threshold`.
    All,
    /// One threshold-cohort case, voxel by voxel.
    Probe,
}

/// Arguments of `calcmesh eval-seg-study`.
#[derive(Clone, Debug, clap::Args)]
pub struct SegStudyArgs {
    /// The study.
    #[arg(value_enum, default_value = "all")]
    pub study: Study,
    /// Phantoms per cohort (the threshold cohort has them with artefacts off and on).
    #[arg(long, default_value_t = 30)]
    pub phantoms: usize,
    /// First seed of the post-processing cohort; the threshold cohort starts 1000 later;
    /// `probe`: the seed of the case.
    #[arg(long, default_value_t = 1)]
    pub seed_base: u64,
    /// A line per case of the threshold cohort.
    #[arg(long)]
    pub per_case: bool,
    /// The threshold segmenter's error breakdown and its noise-free ceilings.
    #[arg(long)]
    pub diag: bool,
    /// The per-lesion ceiling on the real images (about 15 times the run time).
    #[arg(long)]
    pub oracle_real: bool,
    /// Every phantom of the threshold cohort with this noise σ (HU) instead of its own.
    #[arg(long, value_name = "HU")]
    pub noise: Option<f64>,
    /// A `ThresholdParams` variant as JSON (repeatable); default: the `[segment]` table.
    #[arg(long, value_name = "JSON")]
    pub variant: Vec<String>,
    /// Cut every lesion of the per-lesion ceiling at this fraction of its peak.
    #[arg(long, value_name = "F")]
    pub oracle_const: Option<f64>,
    /// A line per lesion of the per-lesion ceiling.
    #[arg(long)]
    pub oracle_dump: bool,
    /// Configuration (TOML, as for `calcmesh run --config`): `[segment]` and `[postprocess]`.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// Runs the study of `args` with `config`'s `[segment]` and `[postprocess]` tables.
pub fn run(args: &SegStudyArgs, config: &Config) -> Result<()> {
    let mut variants: Vec<(String, ThresholdParams)> = Vec::new();
    for j in &args.variant {
        let tp = serde_json::from_str(j).with_context(|| format!("--variant {j}: not ThresholdParams JSON"))?;
        variants.push((j.clone(), tp));
    }
    if variants.is_empty() {
        variants.push(("default".into(), config.segment.threshold.clone()));
    }
    println!("threads: {}", rayon::current_num_threads());
    if args.study == Study::Probe {
        probe(args.seed_base, &variants[0].1)?;
        return Ok(());
    }
    if matches!(args.study, Study::Post | Study::All) {
        eval_postprocess(args.phantoms, args.seed_base, &config.postprocess.params);
    }
    if matches!(args.study, Study::Threshold | Study::All) {
        let flags = Flags {
            verbose: args.per_case,
            diag: args.diag,
            oracle_real: args.oracle_real,
            noise: args.noise,
            oracle_const: args.oracle_const,
            oracle_dump: args.oracle_dump,
        };
        eval_threshold(args.phantoms, args.seed_base + 1000, &variants, flags);
    }
    Ok(())
}

/// Per-case result of the post-processing evaluation.
struct PostCase {
    preset: Preset,
    /// CD_heart of the degraded input and of the post-processed output, mm.
    cd_heart: (f64, f64),
    /// Dice of the degraded input vs the truth (image grid) and of the output vs the 3×
    /// truth.
    dice: (f64, f64),
    /// Dice on the 3× grid: the degraded input upsampled, and the image-grid truth
    /// upsampled (the ceiling of any image-resolution input), both vs the 3× truth.
    dice_fine: (f64, f64),
    /// Outside-the-aorta false-positive islands placed, and still present after.
    fp_outside: (usize, usize),
    /// Truth components, and components the erosion would have deleted without the cap.
    components: (usize, usize),
    seconds: f64,
}

fn heart_tissue(p: &Phantom) -> (Vec<Role>, Volume<u8>) {
    let roles = PartMap::default().classify(&p.heart).expect("phantom parts").roles;
    let tissue = voxelize_cells(&p.heart, |c| roles[c] != Role::Other, p.image.dims, *p.image.affine());
    (roles, tissue)
}

/// Most of a truth component the erosion may remove (the rest, at least one voxel, stays).
const MAX_ERODED_FRACTION: f64 = 0.5;

/// The degraded truth, the outside-the-aorta false-positive islands (their voxels), and
/// how many truth components the uncapped erosion would have deleted.
struct Degraded {
    y0: Volume<u8>,
    outside: Vec<Vec<usize>>,
    components: usize,
    would_vanish: usize,
}

/// The truth degraded like a segmenter's output:
///
/// 1. **Erosion next to tissue** by 1 or 2 voxels (drawn per case): the voxels of each
///    truth component within that distance of tissue are removed, *capped per component*
///    at [`MAX_ERODED_FRACTION`] of its voxels (those nearest to tissue go first) and never
///    the last voxel, so small nodules shrink but do not vanish (a vanished nodule would
///    make the Dice loss of the post-processing meaningless: no closing can bring it
///    back).
/// 2. **1-voxel shifts**: each truth component, with probability ½, moves by one voxel
///    along a random axis and sign.
/// 3. **False-positive islands** of 1–3 voxels: 2–3 in the lumen near the valve (blood,
///    2–6 mm from tissue) and 2–3 outside the aorta (fat, 4–12 mm from any voxel that
///    holds tissue).
fn degrade(p: &Phantom, tissue: &Volume<u8>, seed: u64) -> Degraded {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5e9_c0de);
    let spacing = p.image.spacing();
    let s = spacing.iter().sum::<f64>() / 3.0;
    let d_tissue = edt(tissue, spacing);
    // distances for placing the outside islands: from every voxel that holds any tissue
    // (the centre mask grown by one voxel), so an island is never within reach of a thin
    // wall edge that no voxel centre falls in
    let d_any = edt(&dilate(tissue, &StructuringElement::cube(1), None), spacing);
    let dims = p.image.dims;
    let comps = label_components(&p.truth);
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); comps.count()];
    for (n, &l) in comps.labels.iter().enumerate() {
        if l != 0 {
            members[l as usize - 1].push(n);
        }
    }
    // 1. capped erosion next to tissue
    let depth = if rng.gen_bool(0.5) { 1.0 } else { 2.0 };
    let mut kept: Vec<Vec<usize>> = Vec::new();
    let mut would_vanish = 0;
    for m in &members {
        let mut near: Vec<usize> = m.iter().copied().filter(|&n| d_tissue[n] <= depth * s + 1e-6).collect();
        if near.len() == m.len() {
            would_vanish += 1;
        }
        let cap = ((MAX_ERODED_FRACTION * m.len() as f64).floor() as usize).min(m.len() - 1);
        near.sort_by(|&a, &b| d_tissue[a].total_cmp(&d_tissue[b]).then(a.cmp(&b)));
        near.truncate(cap);
        near.sort_unstable();
        kept.push(m.iter().copied().filter(|n| near.binary_search(n).is_err()).collect());
    }
    // 2. 1-voxel shifts of whole components
    let mut y = Volume::filled(dims, *p.truth.affine(), 0u8);
    for k in &kept {
        let mut d = [0i64; 3];
        if rng.gen_bool(0.5) {
            d[rng.gen_range(0..3)] = if rng.gen_bool(0.5) { 1 } else { -1 };
        }
        for &n in k {
            let v = y.ijk(n).map(|x| x as i64);
            let q = [v[0] + d[0], v[1] + d[1], v[2] + d[2]];
            if (0..3).all(|a| q[a] >= 0 && q[a] < dims[a] as i64) {
                y.set(q[0] as usize, q[1] as usize, q[2] as usize, 1);
            }
        }
    }
    // 3. false-positive islands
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
            let ok = if kind == 0 {
                hu > 250.0 && (2.0..6.0).contains(&d)
            } else {
                hu < 100.0 && (4.0..12.0).contains(&d_any[n])
            };
            if !ok || tissue.data[n] != 0 || p.truth.data[n] != 0 || y.data[n] != 0 {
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
    Degraded { y0: y, outside, components: members.len(), would_vanish }
}

fn eval_postprocess(cases: usize, first: u64, pp: &PostprocessParams) {
    let presets = [Preset::Mild, Preset::Moderate, Preset::Severe, Preset::Default];
    println!("\n## PostProcessCa2Seg on degraded truth\n");
    let rows: Vec<PostCase> =
        (0..cases).filter_map(|c| post_case(first + c as u64, presets[c % presets.len()], pp)).collect();
    post_table(&rows);
}

/// One phantom: its truth degraded, post-processed with `pp`, measured; a line printed.
/// `None` (with a line saying why) when the phantom or the post-processing failed.
fn post_case(seed: u64, preset: Preset, pp: &PostprocessParams) -> Option<PostCase> {
    let params = PhantomParams { seed, preset, ..Default::default() };
    let p = match generate(&params) {
        Ok(p) => p,
        Err(e) => {
            println!("seed {seed} {preset}: phantom failed: {e}");
            return None;
        }
    };
    let (_, tissue) = heart_tissue(&p);
    let deg = degrade(&p, &tissue, seed);
    let y0 = &deg.y0;
    let bvh = TriangleBvh::new(&boundary_surface(&p.heart, |_| true));
    let t = Instant::now();
    let out = match postprocess(y0, &p.heart, &PartMap::default(), pp) {
        Ok(o) => o,
        Err(e) => {
            println!("seed {seed} {preset}: postprocess failed: {e}");
            return None;
        }
    };
    let seconds = t.elapsed().as_secs_f64();
    let y = &out.y_ca2;
    let cd = (cd_heart(y0, &bvh).unwrap_or(f64::NAN), cd_heart(y, &bvh).unwrap_or(f64::NAN));
    let d = (dice(y0, &p.truth).unwrap(), dice(y, &p.truth_fine).unwrap());
    // the same comparison on the 3× grid: the degraded input and the truth, upsampled
    let d_fine_before = dice(&y0.resample_nearest(y.dims, *y.affine()), &p.truth_fine).unwrap();
    let d_ceiling = dice(&p.truth.resample_nearest(y.dims, *y.affine()), &p.truth_fine).unwrap();
    // outside islands surviving: an output voxel whose centre is within 1 image voxel
    // of an inserted outside island
    let s = p.image.spacing()[0];
    let fine_pts: Vec<[f64; 3]> =
        (0..y.len()).filter(|&n| y.data[n] != 0).map(|n| y.voxel_to_world(y.ijk(n).map(|x| x as f64))).collect();
    let survived = deg
        .outside
        .iter()
        .filter(|isl| {
            isl.iter().any(|&n| {
                let w = p.image.voxel_to_world(p.image.ijk(n).map(|x| x as f64));
                fine_pts.iter().any(|q| (0..3).map(|a| (w[a] - q[a]).powi(2)).sum::<f64>() <= s * s)
            })
        })
        .count();
    println!(
        "seed {seed:3} {:8} CD_heart {:.3} -> {:.3} mm  Dice {:.3} (input vs truth) -> {:.3} (output vs 3x truth); 3x grid: input {:.3}, truth {:.3}  outside FP islands {} -> {}  components {} ({} capped from vanishing)  {:.2} s  (iterations {:?}, {:?})",
        preset.name(),
        cd.0,
        cd.1,
        d.0,
        d.1,
        d_fine_before,
        d_ceiling,
        deg.outside.len(),
        survived,
        deg.components,
        deg.would_vanish,
        seconds,
        out.report.groups.iter().map(|g| g.iterations).collect::<Vec<_>>(),
        out.report.groups.iter().map(|g| g.stop_reason.as_str()).collect::<Vec<_>>()
    );
    Some(PostCase {
        preset,
        cd_heart: cd,
        dice: d,
        dice_fine: (d_fine_before, d_ceiling),
        fp_outside: (deg.outside.len(), survived),
        components: (deg.components, deg.would_vanish),
        seconds,
    })
}

/// The means over the cases, the table and the verdicts on issue 6's targets.
fn post_table(rows: &[PostCase]) {
    // means over the cases where the value is defined (CD_heart is undefined for an empty
    // mask; Dice is left out where the truth on the image grid is empty: sub-voxel calcium)
    let mean = |f: &dyn Fn(&PostCase) -> f64| {
        let v: Vec<f64> = rows.iter().map(f).filter(|x| x.is_finite()).collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    let nonempty = rows.iter().filter(|r| r.components.0 > 0).count();
    println!(
        "({} of {} cases have calcium filling an image voxel to 50 %; the Dice means are over those)",
        nonempty,
        rows.len()
    );
    let undefined = rows.iter().filter(|r| !r.cd_heart.0.is_finite() || !r.cd_heart.1.is_finite()).count();
    println!("\n(CD_heart undefined — empty mask — in {undefined} of {} cases; left out of its means)", rows.len());
    let cd0 = mean(&|r| r.cd_heart.0);
    let cd1 = mean(&|r| r.cd_heart.1);
    let d0 = mean(&|r| if r.components.0 > 0 { r.dice.0 } else { f64::NAN });
    let d1 = mean(&|r| if r.components.0 > 0 { r.dice.1 } else { f64::NAN });
    let df0 = mean(&|r| if r.components.0 > 0 { r.dice_fine.0 } else { f64::NAN });
    let dfc = mean(&|r| if r.components.0 > 0 { r.dice_fine.1 } else { f64::NAN });
    let fp0: usize = rows.iter().map(|r| r.fp_outside.0).sum();
    let fp1: usize = rows.iter().map(|r| r.fp_outside.1).sum();
    let comps: usize = rows.iter().map(|r| r.components.0).sum();
    let capped: usize = rows.iter().map(|r| r.components.1).sum();
    let t_mean = mean(&|r| r.seconds);
    let t_max = rows.iter().map(|r| r.seconds).fold(0.0, f64::max);
    let t_default: Vec<f64> = rows.iter().filter(|r| r.preset == Preset::Default).map(|r| r.seconds).collect();
    let t_def = t_default.iter().sum::<f64>() / t_default.len().max(1) as f64;
    let change = 100.0 * (cd1 - cd0) / cd0;
    let loss = df0 - d1;
    println!("\n| cases | CD_heart input → output (mm) | change | Dice input vs truth (image grid) | Dice output vs 3× truth | Dice of the input on the 3× grid (upsampled) | Dice loss (3× grid: input − output) | upsampled-truth ceiling | outside FP islands input → output | truth components (capped from vanishing) | post-processing time mean / max (s) | default preset mean (s) |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    println!(
        "| {} | {:.3} → {:.3} | {:+.1} % | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {} → {} | {} ({}) | {:.2} / {:.2} | {:.2} |",
        rows.len(),
        cd0,
        cd1,
        change,
        d0,
        d1,
        df0,
        loss,
        dfc,
        fp0,
        fp1,
        comps,
        capped,
        t_mean,
        t_max,
        t_def
    );
    let verdict = |ok: bool| if ok { "met" } else { "NOT met" };
    println!(
        "\nIssue 6 targets: CD_heart down ≥ 40 %: {:.1} % ({}); Dice loss ≤ 0.06: {:.3} ({}); outside false positives removed: {} of {} left ({}); ≤ 1.5 s per default phantom: {:.2} s ({})",
        -change,
        verdict(-change >= 40.0),
        loss,
        verdict(loss <= 0.06),
        fp1,
        fp0,
        verdict(fp1 == 0),
        t_def,
        verdict(t_def <= 1.5)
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
    /// Calcium fraction of each image voxel (of its 27 fine samples), for `--diag`.
    frac: Volume<f32>,
    /// Heart tissue (every part) on the image grid, for `--diag`.
    tissue: Volume<u8>,
    /// Dice of the noise-free calcium fraction blurred like the calcium, at ½, vs the
    /// truth (what a pointwise half-maximum rule reaches at best).
    oracle: f64,
    /// Dice of the same noise-free field cut per lesion at the level, relative to the
    /// lesion's peak, that the truth says is best (the ceiling of per-lesion threshold
    /// rules without noise).
    oracle_lesion: f64,
}

/// The per-lesion oracle: components of `bl ≥ 0.05` (26-connected), each cut at the
/// fraction of its peak that maximises the case's Dice against `truth` (coordinate
/// ascent over the components, fractions 0.10–0.90 in steps of 0.025).
fn oracle_per_lesion(bl: &[f32], truth: &Volume<u8>, flags: Flags) -> f64 {
    let mask = Volume::from_data(truth.dims, *truth.affine(), bl.iter().map(|&v| (v >= 0.05) as u8).collect()).unwrap();
    let comps = label_components(&mask);
    let k = comps.count();
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); k];
    for (n, &l) in comps.labels.iter().enumerate() {
        if l > 0 {
            members[l as usize - 1].push(n);
        }
    }
    let peaks: Vec<f32> = members.iter().map(|m| m.iter().map(|&n| bl[n]).fold(0.0, f32::max)).collect();
    let truth_total = truth.data.iter().filter(|&&v| v != 0).count() as f64;
    let fracs: Vec<f64> = (0..=32).map(|i| 0.10 + 0.025 * i as f64).collect();
    // per component and fraction: (tp, predicted)
    let counts: Vec<Vec<(f64, f64)>> = members
        .iter()
        .zip(&peaks)
        .map(|(m, &p)| {
            fracs
                .iter()
                .map(|&f| {
                    let (mut tp, mut pr) = (0.0, 0.0);
                    for &n in m {
                        if bl[n] as f64 >= f * p as f64 {
                            pr += 1.0;
                            tp += (truth.data[n] != 0) as u8 as f64;
                        }
                    }
                    (tp, pr)
                })
                .collect()
        })
        .collect();
    let (mut choice, _) = best_choice(&counts, truth_total, 16);
    if let Some(f) = flags.oracle_const {
        choice.iter_mut().for_each(|c| *c = ((f - 0.10) / 0.025).round().clamp(0.0, 32.0) as usize);
    }
    if flags.oracle_dump {
        for c in 0..k {
            let tv = members[c].iter().filter(|&&n| truth.data[n] != 0).count();
            if tv == 0 {
                continue;
            }
            let half = counts[c][16].1;
            println!(
                "ORACLE peak {:.3} half {} truth {} best {:.3} q25 {} q75 {}",
                peaks[c], half, tv, fracs[choice[c]], counts[c][6].1, counts[c][26].1
            );
        }
    }
    choice_dice(&counts, truth_total, &choice)
}

/// What `eval_threshold` prints beyond its tables.
#[derive(Clone, Copy)]
struct Flags {
    /// A line per case (`--per-case`).
    verbose: bool,
    /// Error breakdown and the noise-free ceilings (`--diag`).
    diag: bool,
    /// The real-image per-lesion ceiling (`--oracle-real`).
    oracle_real: bool,
    /// The images' noise σ, HU, instead of the phantoms' own (`--noise HU`).
    noise: Option<f64>,
    /// Every lesion of the per-lesion oracle cut at this fraction of its peak instead of
    /// its best (`--oracle-const F`).
    oracle_const: Option<f64>,
    /// A line per lesion of the per-lesion oracle (`--oracle-dump`).
    oracle_dump: bool,
}

fn eval_threshold(cases: usize, first: u64, variants: &[(String, ThresholdParams)], flags: Flags) {
    println!("\n## Threshold segmenter\n");
    let cohort = threshold_cohort(cases, first, flags);
    for (name, tp) in variants {
        println!("\n### variant {name}: {}\n", serde_json::to_string(tp).unwrap_or_default());
        print_scores(&score_variant(&cohort, tp, flags));
    }
}

/// The threshold cohort: `cases` phantoms from seed `first`, presets cycled, artefacts off
/// then on, each with its noise-free ceilings (kept so every variant is scored on the
/// same images).
fn threshold_cohort(cases: usize, first: u64, flags: Flags) -> Vec<Case> {
    let noise = flags.noise;
    let mut cohort = Vec::new();
    for artefacts in [false, true] {
        for c in 0..cases {
            let seed = first + c as u64;
            let preset = Preset::ALL[c % Preset::ALL.len()];
            let params = PhantomParams {
                seed,
                preset,
                streaks: artefacts,
                motion: artefacts,
                noise_sigma: noise,
                ..Default::default()
            };
            match generate(&params) {
                Ok(p) => {
                    let frac = coarse_fraction(&p.labels_fine, p.image.dims, *p.image.affine());
                    // the ceiling of a pointwise rule: the noise-free calcium fraction blurred
                    // like the calcium (blur and blooming), at ½
                    let im = &p.info.imaging;
                    let sc = (im.blur_sigma.powi(2) + im.bloom_sigma.powi(2)).sqrt();
                    let sp = p.image.spacing();
                    let mut bl = frac.data.clone();
                    gaussian_blur(&mut bl, frac.dims, [sc / sp[0], sc / sp[1], sc / sp[2]]);
                    let half =
                        Volume::from_data(frac.dims, *frac.affine(), bl.iter().map(|&v| (v >= 0.5) as u8).collect())
                            .unwrap();
                    let oracle =
                        if p.truth.data.iter().any(|&v| v != 0) { dice(&half, &p.truth).unwrap() } else { f64::NAN };
                    let oracle_lesion = if p.truth.data.iter().any(|&v| v != 0) {
                        oracle_per_lesion(&bl, &p.truth, flags)
                    } else {
                        f64::NAN
                    };
                    let (_, tissue) = heart_tissue(&p);
                    cohort.push(Case {
                        seed,
                        preset,
                        artefacts,
                        image: p.image,
                        heart: p.heart,
                        truth: p.truth,
                        frac,
                        tissue,
                        oracle,
                        oracle_lesion,
                    })
                }
                Err(e) => println!("seed {seed} {preset}: phantom failed: {e}"),
            }
        }
    }
    cohort
}

/// One variant's scores over the cohort.
#[derive(Default)]
struct Scores {
    /// (artefacts, preset) → (Dice of the non-empty targets, false-positive voxels of the empty ones).
    acc: BTreeMap<(bool, usize), (Vec<f64>, Vec<usize>)>,
    /// artefacts → (Dice, truth voxels) of every non-empty target.
    sized: BTreeMap<bool, Vec<(f64, usize)>>,
    /// Seconds per case.
    times: Vec<f64>,
    /// artefacts → error breakdown summed over the cohort (`--diag`).
    diags: BTreeMap<bool, Diag>,
    /// artefacts → the blur, per-lesion and real-image ceilings of the non-empty targets.
    oracles: BTreeMap<bool, Vec<f64>>,
    oracles_lesion: BTreeMap<bool, Vec<f64>>,
    oracles_real: BTreeMap<bool, Vec<f64>>,
}

/// Runs the threshold segmenter with `tp` on every case (a line per case with
/// `--per-case`).
fn score_variant(cohort: &[Case], tp: &ThresholdParams, flags: Flags) -> Scores {
    let Flags { verbose, diag, oracle_real: oracle_real_on, .. } = flags;
    let mut scores = Scores::default();
    let Scores { acc, sized, times, diags, oracles, oracles_lesion, oracles_real } = &mut scores;
    for case in cohort {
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
            let d = dice(&out.y0, &case.truth).unwrap();
            e.0.push(d);
            sized.entry(case.artefacts).or_default().push((d, truth_voxels));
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
        if oracle_real_on && truth_voxels > 0 {
            oracles_real.entry(case.artefacts).or_default().push(oracle_real(case, tp));
        }
        if diag {
            if truth_voxels > 0 {
                oracles.entry(case.artefacts).or_default().push(case.oracle);
                oracles_lesion.entry(case.artefacts).or_default().push(case.oracle_lesion);
            }
            let dg = diagnose(&out.y0, case);
            if verbose {
                println!("    {}", dg.line());
            }
            diags.entry(case.artefacts).or_default().add(&dg);
        }
    }
    scores
}

/// The ceilings, the error breakdown and the per-preset table of one variant.
fn print_scores(scores: &Scores) {
    let Scores { acc, sized, times, diags, oracles, oracles_lesion, oracles_real } = scores;
    let ceilings = [
        ("blur ceiling (noise-free fraction blurred like the calcium, at ½)", oracles),
        (
            "per-lesion ceiling (the same field, each lesion cut at its best fraction of its peak, chosen with the truth)",
            oracles_lesion,
        ),
        ("real-image per-lesion ceiling (the segmenter's cut at 0.15–0.85 of the peak, chosen per lesion with the truth)", oracles_real),
    ];
    for (what, per_art) in ceilings {
        for (art, o) in per_art {
            println!(
                "artefacts {}: {what} Dice {:.3} over {} non-empty targets; per case {:.2?}",
                if *art { "on" } else { "off" },
                o.iter().sum::<f64>() / o.len().max(1) as f64,
                o.len(),
                o
            );
        }
    }
    for (art, dg) in diags {
        println!("error breakdown, artefacts {}: {}", if *art { "on" } else { "off" }, dg.line());
        dg.table();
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
    // the headline is every non-empty target (image-grid truth with at least one voxel);
    // targets of 1–2 image voxels are calcium at or below the resolution and noise
    // floor, so the mean without them is shown beside it, labelled, never instead
    for art in [false, true] {
        let v = sized.get(&art).cloned().unwrap_or_default();
        let mean = |f: &dyn Fn(usize) -> bool| {
            let d: Vec<f64> = v.iter().filter(|x| f(x.1)).map(|x| x.0).collect();
            (d.iter().sum::<f64>() / d.len().max(1) as f64, d.len())
        };
        let (all, n_all) = mean(&|_| true);
        let (big, n_big) = mean(&|t| t >= MIN_SCORABLE_VOXELS);
        println!(
            "artefacts {}: Dice over all {n_all} non-empty targets {all:.3}; over the {n_big} with ≥ {MIN_SCORABLE_VOXELS} truth voxels {big:.3} (the other {} have 1–{} voxels)",
            if art { "on " } else { "off" },
            n_all - n_big,
            MIN_SCORABLE_VOXELS - 1
        );
    }
}

/// Image-grid targets smaller than this (voxels) are reported apart as well (never instead).
const MIN_SCORABLE_VOXELS: usize = 3;

fn stats(d: &[f64], fp: &[usize]) -> String {
    let dm = if d.is_empty() { "—".into() } else { format!("{:.3}", d.iter().sum::<f64>() / d.len() as f64) };
    let dmin =
        if d.is_empty() { "—".into() } else { format!("{:.3}", d.iter().copied().fold(f64::INFINITY, f64::min)) };
    let fm =
        if fp.is_empty() { "—".into() } else { format!("{:.1}", fp.iter().sum::<usize>() as f64 / fp.len() as f64) };
    let fmax = fp.iter().max().map(|m| m.to_string()).unwrap_or_else(|| "—".into());
    format!("{dm} | {dmin} | {fm} | {fmax}")
}

/// Where the threshold segmentation's errors lie (`--diag`), against the truth's partial
/// volume (`frac`: the calcium fraction of each image voxel; truth = frac ≥ ½).
#[derive(Default, Clone)]
struct Diag {
    tp: usize,
    fn_: usize,
    fp: usize,
    /// FN voxels in truth components with no true positive at all (lost lesions).
    fn_missed: usize,
    /// Truth components, and those lost.
    comps: usize,
    comps_missed: usize,
    /// FN voxels with frac in [½, ⅝) (marginal: just over the line).
    fn_marginal: usize,
    /// FN voxels inside heart tissue.
    fn_tissue: usize,
    /// FP voxels more than 2 voxels from any truth voxel (spurious).
    fp_spurious: usize,
    /// FP voxels with some calcium (0 < frac < ½), with frac ≥ ⅜, and without (frac = 0).
    fp_partial: usize,
    fp_partial_high: usize,
    fp_zero: usize,
    /// FP voxels inside heart tissue.
    fp_tissue: usize,
    /// Per truth-component size bin (1–2, 3–9, 10–49, ≥ 50 voxels): components, truth
    /// voxels, TP, FN, FP within 2 voxels of the component, lost components.
    bins: [[usize; 6]; 4],
}

const BIN_NAMES: [&str; 4] = ["1–2", "3–9", "10–49", "≥ 50"];

fn size_bin(v: usize) -> usize {
    match v {
        0..=2 => 0,
        3..=9 => 1,
        10..=49 => 2,
        _ => 3,
    }
}

impl Diag {
    fn add(&mut self, o: &Diag) {
        self.tp += o.tp;
        self.fn_ += o.fn_;
        self.fp += o.fp;
        self.fn_missed += o.fn_missed;
        self.comps += o.comps;
        self.comps_missed += o.comps_missed;
        self.fn_marginal += o.fn_marginal;
        self.fn_tissue += o.fn_tissue;
        self.fp_spurious += o.fp_spurious;
        self.fp_partial += o.fp_partial;
        self.fp_partial_high += o.fp_partial_high;
        self.fp_zero += o.fp_zero;
        self.fp_tissue += o.fp_tissue;
        for b in 0..4 {
            for k in 0..6 {
                self.bins[b][k] += o.bins[b][k];
            }
        }
    }

    fn line(&self) -> String {
        format!(
            "TP {} FN {} (lost lesions {} of {}: {} vox; marginal ½–⅝ {}; in tissue {}) FP {} (spurious {}; partial 0–½ {} of which ≥ ⅜ {}; no calcium {}; in tissue {})",
            self.tp,
            self.fn_,
            self.comps_missed,
            self.comps,
            self.fn_missed,
            self.fn_marginal,
            self.fn_tissue,
            self.fp,
            self.fp_spurious,
            self.fp_partial,
            self.fp_partial_high,
            self.fp_zero,
            self.fp_tissue
        )
    }

    fn table(&self) {
        println!("| truth component voxels | components | lost | truth voxels | TP | FN | FP nearby | pooled Dice |");
        println!("|---|---|---|---|---|---|---|---|");
        for (b, name) in BIN_NAMES.iter().enumerate() {
            let [c, t, tp, fn_, fp, lost] = self.bins[b];
            let d = 2.0 * tp as f64 / (2 * tp + fn_ + fp).max(1) as f64;
            println!("| {name} | {c} | {lost} | {t} | {tp} | {fn_} | {fp} | {d:.3} |");
        }
    }
}

fn diagnose(y0: &Volume<u8>, case: &Case) -> Diag {
    let mut d = Diag::default();
    let comps = label_components(&case.truth);
    let nc = comps.count();
    d.comps = nc;
    let mut tp_c = vec![0usize; nc];
    for n in 0..y0.len() {
        let l = comps.labels[n];
        if l != 0 && y0.data[n] != 0 {
            tp_c[l as usize - 1] += 1;
        }
    }
    // nearest truth component within 2 voxels (Chebyshev), by breadth-first growth
    let dims = y0.dims;
    let mut near = comps.labels.clone();
    for _ in 0..2 {
        let src = near.clone();
        for n in 0..near.len() {
            if src[n] != 0 {
                continue;
            }
            if let Some(m) = neighbours(dims, n).find(|&m| src[m] != 0) {
                near[n] = src[m];
            }
        }
    }
    for c in 0..nc {
        let b = size_bin(comps.sizes[c] as usize);
        d.bins[b][0] += 1;
        d.bins[b][1] += comps.sizes[c] as usize;
        d.bins[b][2] += tp_c[c];
        d.bins[b][3] += comps.sizes[c] as usize - tp_c[c];
        if tp_c[c] == 0 {
            d.comps_missed += 1;
            d.fn_missed += comps.sizes[c] as usize;
            d.bins[b][5] += 1;
        }
    }
    for n in 0..y0.len() {
        let (p, t) = (y0.data[n] != 0, case.truth.data[n] != 0);
        let f = case.frac.data[n];
        let in_tissue = case.tissue.data[n] != 0;
        match (p, t) {
            (true, true) => d.tp += 1,
            (false, true) => {
                d.fn_ += 1;
                if f < 0.625 {
                    d.fn_marginal += 1;
                }
                if in_tissue {
                    d.fn_tissue += 1;
                }
            }
            (true, false) => {
                d.fp += 1;
                if near[n] == 0 {
                    d.fp_spurious += 1;
                } else {
                    d.bins[size_bin(comps.sizes[near[n] as usize - 1] as usize)][4] += 1;
                }
                if f > 0.0 {
                    d.fp_partial += 1;
                    if f >= 0.375 {
                        d.fp_partial_high += 1;
                    }
                } else {
                    d.fp_zero += 1;
                }
                if in_tissue {
                    d.fp_tissue += 1;
                }
            }
            _ => {}
        }
    }
    d
}

/// `probe SEED`: one case (preset by the cohort's rule, artefacts off), its nodules and
/// every truth or predicted voxel (HU, calcium fraction, tissue, predicted, truth).
fn probe(seed: u64, tp: &ThresholdParams) -> Result<()> {
    let preset = Preset::ALL[(seed.saturating_sub(1001) % 5) as usize];
    let p = generate(&PhantomParams { seed, preset, ..Default::default() }).context("the phantom")?;
    let out = threshold(&p.image, &p.heart, &PartMap::default(), tp).context("the threshold segmenter")?;
    println!("seed {seed} {preset}: {:?}", out.report);
    for n in &p.info.nodules {
        println!(
            "  nodule {:?} size {:.2} pen {:.2} hu {:.0} fine {} vol {:.1} mm3 wall {} leaflets {:?}",
            n.site,
            n.size,
            n.penetration,
            n.hu,
            n.stats.fine_voxels,
            n.stats.volume_mm3,
            n.stats.touches_wall,
            n.stats.touches_leaflets
        );
    }
    let frac = coarse_fraction(&p.labels_fine, p.image.dims, *p.image.affine());
    let (_, tissue) = heart_tissue(&p);
    for n in 0..p.image.len() {
        if p.truth.data[n] != 0 || out.y0.data[n] != 0 || frac.data[n] >= 0.25 {
            println!(
                "  {:?} hu {:5.0} frac {:.2} tissue {} pred {} truth {}",
                p.image.ijk(n),
                p.image.data[n],
                frac.data[n],
                tissue.data[n],
                out.y0.data[n],
                p.truth.data[n]
            );
        }
    }
    Ok(())
}

/// The per-lesion ceiling of the real segmenter on the real image (`--oracle-real`): the
/// segmenter's masks at delineation fractions 0.15–0.85 (steps of 0.05), each voxel of
/// their union given to the lesion it belongs to (the lesions are the components of the
/// mask at ½; a union voxel goes to the one it reaches first through the union, and a
/// component of the union with no voxel at ½ is a lesion of its own), each lesion taking
/// the fraction that maximises the case's Dice (chosen with the truth). What no
/// per-lesion choice of the cut can beat, the opt-in size-adaptive cut included.
fn oracle_real(case: &Case, tp: &ThresholdParams) -> f64 {
    let fracs: Vec<f64> = (0..=14).map(|i| 0.15 + 0.05 * i as f64).collect();
    let half = 7;
    let masks: Vec<Volume<u8>> = fracs
        .iter()
        .map(|&f| {
            let p = ThresholdParams { delineation_fraction: f, size_adaptive: false, ..tp.clone() };
            threshold(&case.image, &case.heart, &PartMap::default(), &p)
                .unwrap_or_else(|e| panic!("seed {}: threshold failed: {e}", case.seed))
                .y0
        })
        .collect();
    let mut union = masks[0].clone();
    for m in &masks[1..] {
        for (u, &v) in union.data.iter_mut().zip(&m.data) {
            *u |= v;
        }
    }
    // lesion of every union voxel: the components at ½, grown through the union
    // breadth-first (26-connected); what they never reach keeps its union component
    let at_half = label_components(&masks[half]);
    let k_half = at_half.count() as u32;
    let mut lesion: Vec<u32> = at_half.labels;
    let mut queue: std::collections::VecDeque<usize> = (0..lesion.len()).filter(|&n| lesion[n] != 0).collect();
    while let Some(n) = queue.pop_front() {
        for m in neighbours(union.dims, n) {
            if union.data[m] != 0 && lesion[m] == 0 {
                lesion[m] = lesion[n];
                queue.push_back(m);
            }
        }
    }
    let rest = label_components(&union);
    for (l, &r) in lesion.iter_mut().zip(&rest.labels) {
        if *l == 0 && r != 0 {
            *l = k_half + r;
        }
    }
    // counts[c][i] = (tp, predicted) of lesion c at fraction i
    let mut counts = vec![vec![(0.0f64, 0.0f64); fracs.len()]; (k_half as usize) + rest.count()];
    for (n, &l) in lesion.iter().enumerate() {
        if l == 0 {
            continue;
        }
        for (i, m) in masks.iter().enumerate() {
            if m.data[n] != 0 {
                counts[l as usize - 1][i].1 += 1.0;
                counts[l as usize - 1][i].0 += (case.truth.data[n] != 0) as u8 as f64;
            }
        }
    }
    let truth_total = case.truth.data.iter().filter(|&&v| v != 0).count() as f64;
    best_choice(&counts, truth_total, half).1
}

/// Coordinate ascent over the lesions for the choice of cut (index into each lesion's
/// `counts`: (true-positive, predicted) voxels) that maximises the case's Dice against
/// `truth_total` truth voxels, from `start` for every lesion: the choice and its Dice.
/// Swept until no lesion's change raises the Dice. That fixed point is the global
/// maximum: there, with D its Dice, every lesion's choice maximises 2·TP − D·P (else
/// changing it would raise the Dice), so any other choice has 2·ΣTP′ − D·ΣP′ ≤ D·T and a
/// Dice ≤ D.
fn best_choice(counts: &[Vec<(f64, f64)>], truth_total: f64, start: usize) -> (Vec<usize>, f64) {
    let total = |choice: &[usize]| choice_dice(counts, truth_total, choice);
    let mut choice = vec![start; counts.len()];
    let mut changed = true;
    while changed {
        changed = false;
        for c in 0..counts.len() {
            let mut best = (total(&choice), choice[c]);
            for i in 0..counts[c].len() {
                choice[c] = i;
                let d = total(&choice);
                if d > best.0 + 1e-12 {
                    best = (d, i);
                    changed = true;
                }
            }
            choice[c] = best.1;
        }
    }
    let d = total(&choice);
    (choice, d)
}

/// The case's Dice when lesion `c` takes cut `choice[c]` (see [`best_choice`]).
fn choice_dice(counts: &[Vec<(f64, f64)>], truth_total: f64, choice: &[usize]) -> f64 {
    let (t, p) = choice.iter().enumerate().fold((0.0, 0.0), |a, (c, &i)| (a.0 + counts[c][i].0, a.1 + counts[c][i].1));
    2.0 * t / (p + truth_total).max(1.0)
}
