//! The U-Net's numbers: Dice / HD95 / false positives of the shipped (or a given) model
//! against the adaptive threshold on a held-out phantom cohort with artefacts on, inference
//! time on a 128³ image, and the time of one training step.
//!
//! ```text
//! cargo run -p calcmesh-unet --release --example eval -- [--model M.safetensors] [--cases 10]
//!     [--first-seed 200000] [--skip-timing] [--verbose]
//! ```
//!
//! The cohort: seeds `first-seed..first-seed+cases` (far from the shipped model's training
//! seeds, 0–29 and 100000–100239), presets cycled over none, mild, moderate, severe, default, every phantom with streak
//! artefacts and motion blur, 128³ at 1.25 mm.

use calcmesh_phantom::{generate, PhantomParams, Preset};
use calcmesh_pipeline::parts::PartMap;
use calcmesh_pipeline::seg_metrics::evaluate;
use calcmesh_pipeline::segment::{threshold, ThresholdParams};
use calcmesh_unet::data::{make_crop, Case};
use calcmesh_unet::train::{TrainConfig, Trainer};
use calcmesh_unet::{Segmenter, UNetConfig};
use rand::SeedableRng;
use std::time::Instant;

#[derive(Default)]
struct Acc {
    dice: Vec<f64>,
    hd95: Vec<f64>,
    fp: Vec<usize>,
    seconds: Vec<f64>,
}

impl Acc {
    fn row(&self, name: &str) -> String {
        let mean = |v: &[f64]| if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 };
        let sd = |v: &[f64]| {
            let m = mean(v);
            if v.len() < 2 {
                0.0
            } else {
                (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
            }
        };
        let fp: Vec<f64> = self.fp.iter().map(|&v| v as f64).collect();
        format!(
            "| {name} | {:.3} ± {:.3} ({}) | {:.2} ± {:.2} ({}) | {:.1} (max {}) ({}) | {:.1} |",
            mean(&self.dice),
            sd(&self.dice),
            self.dice.len(),
            mean(&self.hd95),
            sd(&self.hd95),
            self.hd95.len(),
            mean(&fp),
            self.fp.iter().max().copied().unwrap_or(0),
            self.fp.len(),
            mean(&self.seconds)
        )
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let get = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let model = get("--model").map(std::path::PathBuf::from).unwrap_or_else(calcmesh_unet::shipped_model_path);
    let cases: usize = get("--cases").map(|v| v.parse().expect("--cases N")).unwrap_or(10);
    let first: u64 = get("--first-seed").map(|v| v.parse().expect("--first-seed N")).unwrap_or(200_000);
    let verbose = args.iter().any(|a| a == "--verbose");
    let seg = Segmenter::load(&model).unwrap_or_else(|e| panic!("{e}"));
    println!(
        "model {} (base {}, levels {}, crop {}, window {:?})",
        model.display(),
        seg.info.config.base,
        seg.info.config.levels,
        seg.info.config.crop,
        seg.info.config.window
    );
    println!(
        "held-out cohort: {cases} phantoms, seeds {first}.., presets cycled, streaks + motion on, 128³ at 1.25 mm\n"
    );
    let (mut th, mut un) = (Acc::default(), Acc::default());
    for c in 0..cases {
        let params = PhantomParams {
            seed: first + c as u64,
            preset: Preset::ALL[c % Preset::ALL.len()],
            streaks: true,
            motion: true,
            ..Default::default()
        };
        let p = generate(&params).expect("phantom");
        let t = Instant::now();
        let y_th =
            threshold(&p.image, &p.heart, &PartMap::default(), &ThresholdParams::default()).expect("threshold").y0;
        let t_th = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let y_un = seg.segment_heart(&p.image, &p.heart).expect("unet");
        let t_un = t.elapsed().as_secs_f64();
        for (acc, y, secs, name) in [(&mut th, &y_th, t_th, "threshold"), (&mut un, &y_un, t_un, "unet")] {
            let m = evaluate(y, &p.truth, None).expect("same grid");
            acc.seconds.push(secs);
            match m.false_positive_voxels {
                Some(fp) => acc.fp.push(fp),
                None => acc.dice.push(m.dice),
            }
            if let Some(h) = m.hd95 {
                acc.hd95.push(h);
            }
            if verbose {
                println!(
                    "seed {} {:8} {name:9}: pred {:5} truth {:5} dice {:.3} hd95 {:?} ({secs:.1} s)",
                    params.seed, params.preset, m.pred_voxels, m.truth_voxels, m.dice, m.hd95
                );
            }
        }
    }
    println!("| segmenter | Dice (non-empty) | HD95 mm (both non-empty) | FP voxels (empty targets) | s/case |");
    println!("|---|---|---|---|---|");
    println!("{}", th.row("threshold (adaptive)"));
    println!("{}", un.row("U-Net (heart box + 10 mm)"));

    if args.iter().any(|a| a == "--skip-timing") {
        return;
    }
    println!("\n## Timing (threads: {})\n", rayon::current_num_threads());
    let p = generate(&PhantomParams { seed: first, ..Default::default() }).expect("phantom");
    let mut full = Segmenter::new(seg.model.clone(), seg.info.clone());
    full.options.window = Some(128);
    let t = Instant::now();
    let _ = full.probability(&p.image, None).expect("inference");
    println!(
        "inference, whole 128³ image, 128³ windows, {} mirrored passes: {:.2} s",
        1 << full.options.mirror_axes.count_ones(),
        t.elapsed().as_secs_f64()
    );
    let t = Instant::now();
    let _ = seg.segment_heart(&p.image, &p.heart).expect("inference");
    let region = calcmesh_unet::heart_region(&p.image, &p.heart, calcmesh_unet::data::HEART_MARGIN_MM).unwrap();
    println!(
        "inference, heart box + 10 mm ({:?} voxels, crop {}): {:.2} s",
        [0, 1, 2].map(|a| region.1[a] - region.0[a]),
        seg.info.config.crop,
        t.elapsed().as_secs_f64()
    );
    let case = Case::new("t".into(), p.image.clone(), p.truth.clone(), None).unwrap();
    for (crop, base) in [(64usize, seg.info.config.base), (128, seg.info.config.base)] {
        let cfg = TrainConfig { model: UNetConfig { base, crop, ..UNetConfig::default() }, ..TrainConfig::default() };
        let mut tr = Trainer::new(cfg.clone(), &calcmesh_unet::cpu_device()).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let crop_data = make_crop(&case, case.fixed_centre(), crop, cfg.model.window, &cfg.augment, &mut rng);
        let _ = tr.train_step(std::slice::from_ref(&crop_data)); // warm-up
        let n = if crop >= 128 { 2 } else { 5 };
        let t = Instant::now();
        for _ in 0..n {
            let _ = tr.train_step(std::slice::from_ref(&crop_data));
        }
        println!(
            "training step, batch 1, crop {crop}³, base {base}, GDL: {:.2} s",
            t.elapsed().as_secs_f64() / n as f64
        );
    }
}
