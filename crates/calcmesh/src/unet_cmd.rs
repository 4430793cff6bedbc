//! `calcmesh train` and `calcmesh segment --method unet`: the 3-D U-Net of calcmesh-unet.
//!
//! Self-contained (uses only calcmesh-unet, calcmesh-io, calcmesh-mesh, clap, indicatif, anyhow) so that
//! calcmesh-unet's `train` example can compile this very file.

use anyhow::Context as _;
use calcmesh_unet::augment::AugmentConfig;
use calcmesh_unet::data;
use calcmesh_unet::loss::LossKind;
use calcmesh_unet::train::{self, Event, TrainConfig, Trainer};
use calcmesh_unet::{Segmenter, UNetConfig};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::path::{Path, PathBuf};

/// Options of `calcmesh train`.
#[derive(clap::Args, Debug, Clone)]
pub struct TrainArgs {
    /// Training data: nnU-Net-style folder with imagesTr/<case>_0000.nii.gz and
    /// labelsTr/<case>.nii.gz (labels on the image grid, > 0 = calcium).
    #[arg(long, conflicts_with = "phantoms", required_unless_present_any = ["phantoms", "resume"])]
    pub data: Option<PathBuf>,
    /// Train on N phantoms generated on the fly instead (presets cycled; streak, motion and
    /// open-leaflet variants on part of them).
    #[arg(long)]
    pub phantoms: Option<usize>,
    /// With --phantoms: domain-randomised phantoms (acquired at 0.4–1.25 mm and resampled
    /// to the model's 1.25 mm, blur, noise, contrast, streaks, motion, open leaflets and
    /// coronary stents drawn per phantom; HU scale and offset, noise and blur per crop; see
    /// `calcmesh_unet::data::randomised_params`). --phantom-size is then unused.
    #[arg(long, requires = "phantoms")]
    pub randomise: bool,
    /// Per-crop augmentation: `default` (translation, B-spline deformation, ±5 % / ±30 HU),
    /// `domain` (that, plus HU scale ±15 %, offset ±80 HU, extra noise and blur; the default
    /// with --randomise, and what a run on a --save-data folder of such phantoms wants) or
    /// `none`.
    #[arg(long, value_parser = ["default", "domain", "none"])]
    pub augment: Option<String>,
    /// Also write the generated phantoms, as trained on, to this new (or empty) folder in the
    /// nnU-Net layout that --data reads (imagesTr, labelsTr, roisTr): later runs on the same
    /// cases skip the generation, and the cases can be looked at in a viewer.
    #[arg(long, value_name = "DIR", requires = "phantoms")]
    pub save_data: Option<PathBuf>,
    /// Image size of the generated phantoms (voxels per axis, 1.25 mm spacing).
    #[arg(long, default_value_t = 128)]
    pub phantom_size: usize,
    /// Total epochs (a resumed run continues up to this number).
    #[arg(long, default_value_t = 10)]
    pub epochs: usize,
    /// Optimiser steps per epoch.
    #[arg(long, default_value_t = 50)]
    pub steps: usize,
    /// Output model (.safetensors); OUT.json, OUT.loss.csv/png and OUT.ckpt.* go beside it.
    #[arg(long)]
    pub out: PathBuf,
    /// Training crop edge in voxels (a multiple of 4; paper: 128).
    #[arg(long, default_value_t = 64)]
    pub crop: usize,
    /// Filters of the first level (paper: 16).
    #[arg(long, default_value_t = 8)]
    pub base: usize,
    /// Crops per step.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Adam learning rate (paper: 1e-4).
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// Loss: gdl (paper's choice), dice_ce, gdl_boundary or gdl+chamfer (GDL + λ·chamfer distance of
    /// the marching-tetrahedra surfaces, λ ramped to 0.1 from 25 % to 50 % of the epochs).
    #[arg(long, default_value = "gdl")]
    pub loss: String,
    /// Intensity window in HU, clipped and mapped to [0, 1] (paper's best: -200,1500).
    #[arg(long, value_delimiter = ',', num_args = 2, default_values_t = [-200.0, 1500.0], allow_hyphen_values = true)]
    pub window: Vec<f64>,
    /// Fraction of the cases held out for validation.
    #[arg(long, default_value_t = 0.2)]
    pub val_fraction: f64,
    /// Continue from OUT.ckpt.* (weights, Adam state, history, and every training option of
    /// the checkpoint: model, loss, lr, steps, batch, seed, foreground fraction and
    /// augmentation; one given with another value is refused, and --init with it); --epochs
    /// may raise the total; give the same --data or --phantoms as the first run.
    #[arg(long)]
    pub resume: bool,
    /// Seed of the phantoms, the initial weights, crops and augmentation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Probability that a crop is centred on calcium.
    #[arg(long, default_value_t = 0.67)]
    pub fg_fraction: f64,
    /// Start from these weights (fine-tuning; same architecture).
    #[arg(long, conflicts_with = "resume")]
    pub init: Option<PathBuf>,
}

/// The trainer of `train` on the CPU: resumed from the checkpoint, or new (from `--init`
/// or seeded).
fn new_trainer(args: &TrainArgs) -> anyhow::Result<Trainer> {
    let device = calcmesh_unet::cpu_device();
    let trainer = if args.resume {
        let t = Trainer::resume(&args.out, Some(args.epochs), &device)
            .with_context(|| format!("resuming from the checkpoint of {}", args.out.display()))?;
        let differ = overridden_on_resume(args, &t.config);
        anyhow::ensure!(
            differ.is_empty(),
            "--resume continues with the options of the checkpoint of {}, and these differ: {}. Drop them, or \
             train a new model (another --out)",
            args.out.display(),
            differ.join(", ")
        );
        t
    } else {
        let config = TrainConfig {
            model: UNetConfig {
                base: args.base,
                crop: args.crop,
                window: [args.window[0], args.window[1]],
                ..UNetConfig::default()
            },
            loss: LossKind::from_name(&args.loss).map_err(|m| anyhow::anyhow!("--loss: {m}"))?,
            lr: args.lr,
            epochs: args.epochs,
            steps_per_epoch: args.steps,
            batch: args.batch,
            fg_fraction: args.fg_fraction,
            seed: args.seed,
            augment: match args.augment.as_deref() {
                Some(name) => augment_config(name),
                None if args.randomise => AugmentConfig::domain(),
                None => AugmentConfig::default(),
            },
        };
        match &args.init {
            Some(p) => {
                let (m, _) = calcmesh_unet::load_model(p, None, &device)?;
                Trainer::from_model(config, &m, &device)?
            }
            None => Trainer::new(config, &device)?,
        }
    };
    Ok(trainer)
}

/// The options of a `--resume` run that its checkpoint `kept` would override: each one
/// unlike its default (so given; one given at its default value is not seen) and unlike
/// the checkpoint's, as `--name value (the checkpoint's: value)`.
fn overridden_on_resume(args: &TrainArgs, kept: &TrainConfig) -> Vec<String> {
    #[derive(clap::Parser)]
    struct Defaults {
        #[command(flatten)]
        args: TrainArgs,
    }
    let d = <Defaults as clap::Parser>::parse_from(["train", "--resume", "--out", "m.safetensors"]).args;
    let mut out = Vec::new();
    let mut check = |name: &str, given: String, default: String, kept: String| {
        if given != default && given != kept {
            out.push(format!("--{name} {given} (the checkpoint's: {kept})"));
        }
    };
    let window = |w: &[f64]| format!("{},{}", w[0], w[1]);
    check("lr", args.lr.to_string(), d.lr.to_string(), kept.lr.to_string());
    check("steps", args.steps.to_string(), d.steps.to_string(), kept.steps_per_epoch.to_string());
    check("batch", args.batch.to_string(), d.batch.to_string(), kept.batch.to_string());
    check("seed", args.seed.to_string(), d.seed.to_string(), kept.seed.to_string());
    check("fg-fraction", args.fg_fraction.to_string(), d.fg_fraction.to_string(), kept.fg_fraction.to_string());
    check("base", args.base.to_string(), d.base.to_string(), kept.model.base.to_string());
    check("crop", args.crop.to_string(), d.crop.to_string(), kept.model.crop.to_string());
    check("window", window(&args.window), window(&d.window), window(&kept.model.window));
    if args.loss != d.loss && LossKind::from_name(&args.loss).ok().as_ref() != Some(&kept.loss) {
        out.push(format!("--loss {} (the checkpoint's: {:?})", args.loss, kept.loss));
    }
    if let Some(a) = &args.augment {
        if augment_config(a) != kept.augment {
            out.push(format!("--augment {a} (the checkpoint trained with other augmentation)"));
        }
    }
    out
}

/// The augmentation `--augment NAME` stands for (clap allows only `default`, `domain`
/// and `none`).
fn augment_config(name: &str) -> AugmentConfig {
    match name {
        "domain" => AugmentConfig::domain(),
        "none" => AugmentConfig::none(),
        _ => AugmentConfig::default(),
    }
}

/// The cases of `train`: `--data`, or generated phantoms (written to `--save-data`).
fn load_cases(args: &TrainArgs, cfg: &TrainConfig, quiet: bool) -> anyhow::Result<Vec<data::Case>> {
    if let Some(dir) = &args.save_data {
        data::ensure_new_folder(dir).with_context(|| format!("--save-data {}", dir.display()))?;
    }
    let cases = match (&args.data, args.phantoms) {
        (Some(dir), _) => data::load_folder(dir)?,
        (None, Some(n)) => {
            anyhow::ensure!(n >= 1, "--phantoms {n}: use at least 1");
            if args.randomise {
                if !quiet {
                    eprintln!(
                        "generating {n} domain-randomised phantoms (0.4–1.25 mm, resampled to {} mm) …",
                        cfg.model.spacing_mm
                    );
                }
                data::randomised_cases(cfg.seed, n, cfg.model.spacing_mm)?
            } else {
                if !quiet {
                    eprintln!("generating {n} phantoms ({}³ at 1.25 mm) …", args.phantom_size);
                }
                data::phantom_cases(cfg.seed, n, args.phantom_size)?
            }
        }
        (None, None) => anyhow::bail!("give --data DIR or --phantoms N"),
    };
    if let Some(dir) = &args.save_data {
        data::write_folder(dir, &cases).with_context(|| format!("--save-data {}", dir.display()))?;
        if !quiet {
            eprintln!("wrote the {} cases to {} (--data reads them)", cases.len(), dir.display());
        }
    }
    Ok(cases)
}

/// Runs `calcmesh train`.
pub fn train(args: &TrainArgs, quiet: bool) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.out.extension().is_some_and(|e| e == "safetensors"),
        "--out {}: the model is written as .safetensors (e.g. --out model.safetensors)",
        args.out.display()
    );
    if let Some(dir) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut trainer = new_trainer(args)?;
    let cfg = trainer.config.clone();
    let cases = load_cases(args, &cfg, quiet)?;
    let (train_cases, val_cases) = data::split(cases, args.val_fraction);
    let hidden = quiet || !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let bar = ProgressBar::with_draw_target(
        Some((cfg.epochs * cfg.steps_per_epoch) as u64),
        if hidden { ProgressDrawTarget::hidden() } else { ProgressDrawTarget::stderr() },
    );
    bar.set_style(
        ProgressStyle::with_template("{spinner} epoch {msg} [{bar:30}] {pos}/{len} steps  {elapsed} (eta {eta})")
            .expect("template")
            .progress_chars("=> "),
    );
    let mut last = String::new();
    let mut on_event = |e: Event| match e {
        Event::Start { from, epochs, steps } => {
            bar.set_position(((from - 1) * steps) as u64);
            last = format!("{from}/{epochs}");
            bar.set_message(last.clone());
        }
        Event::Step { epoch, step, loss } => {
            bar.inc(1);
            bar.set_message(format!("{epoch}/{} step {step} loss {loss:.4} {last}", cfg.epochs));
        }
        Event::Epoch(s) => {
            last = format!(
                "(last: train {:.4}{})",
                s.train_loss,
                s.val_loss.map(|v| format!(", val {v:.4}, dice {:.3}", s.val_dice.unwrap_or(0.0))).unwrap_or_default()
            );
            if hidden && !quiet {
                eprintln!(
                    "epoch {}/{}: train loss {:.4}{}  ({:.1} s)",
                    s.epoch,
                    cfg.epochs,
                    s.train_loss,
                    s.val_loss
                        .map(|v| format!(", val loss {v:.4}, val dice {:.3}", s.val_dice.unwrap_or(0.0)))
                        .unwrap_or_default(),
                    s.seconds
                );
            }
        }
    };
    if !quiet {
        eprintln!(
            "training on {} case(s), validating on {}; {} epochs × {} steps, crop {}³, base {}, batch {}, lr {:e}",
            train_cases.len(),
            val_cases.len(),
            cfg.epochs,
            cfg.steps_per_epoch,
            cfg.model.crop,
            cfg.model.base,
            cfg.batch,
            cfg.lr
        );
    }
    let summary = train::fit(&mut trainer, &train_cases, &val_cases, &args.out, &mut on_event)?;
    bar.finish_and_clear();
    println!(
        "{}: {} epochs, {} steps in {:.0} s{}; loss curve {}",
        summary.model.display(),
        summary.epochs,
        summary.steps,
        summary.seconds,
        summary.best.map(|(v, e)| format!(", best validation loss {v:.4} at epoch {e}")).unwrap_or_default(),
        train::companion(&args.out, "loss.png").display()
    );
    Ok(())
}

/// Loads the U-Net at `model`, or the shipped phantom model embedded in the binary when
/// `None` (trained on phantoms only: for the demo and tests, not for patients).
pub fn load_segmenter(model: Option<&Path>) -> anyhow::Result<Segmenter> {
    match model {
        Some(p) => Segmenter::load(p).with_context(|| format!("loading the U-Net model {}", p.display())),
        None => Ok(Segmenter::shipped().context("loading the built-in U-Net model")?),
    }
}

/// The model's name in messages: its path, or that of the built-in model.
pub fn model_name(model: Option<&Path>) -> String {
    model.map(|p| p.display().to_string()).unwrap_or_else(|| calcmesh_unet::SHIPPED_MODEL_NAME.to_string())
}

/// Runs the U-Net on `image` inside the box of the heart mesh (plus 10 mm) and writes the
/// mask to `out` (.nii/.nii.gz). `model`: `None` = the shipped phantom model.
pub fn segment_unet(image: &Path, heart: &Path, model: Option<&Path>, out: &Path) -> anyhow::Result<()> {
    let seg = load_segmenter(model)?;
    let img = calcmesh_io::image::read_image(image)?;
    let heart_mesh = calcmesh_io::mesh_io::read_mesh(heart)?;
    let t0 = std::time::Instant::now();
    let y0 = seg.segment_heart(&img.volume, &heart_mesh).with_context(|| format!("segmenting {}", image.display()))?;
    calcmesh_io::nifti::write_nifti(out, &y0, calcmesh_io::nifti::NiftiKind::Label)?;
    println!(
        "{}: {} calcified voxels (U-Net {}, base {}, window {:?} HU, {:.1} s)",
        out.display(),
        y0.data.iter().filter(|&&v| v != 0).count(),
        model_name(model),
        seg.info.config.base,
        seg.info.config.window,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The U-Net as Algorithm 1's segmenter (what `run` uses with `[segment] method =
/// "unet"`). `model`: `None` = the shipped phantom model.
pub fn segmenter(model: Option<&Path>) -> anyhow::Result<Box<dyn calcmesh_pipeline::calcify::Segmenter>> {
    let segmenter = load_segmenter(model)?;
    Ok(Box::new(calcmesh_unet::calcify::UnetSegmenter { segmenter, model: model_name(model) }))
}
