//! Training: Adam on random augmented crops, per-epoch validation, checkpoints and resume,
//! the loss curve as CSV and PNG.
//!
//! # Files written beside `OUT.safetensors`
//!
//! | file | content |
//! |---|---|
//! | `OUT.safetensors`, `OUT.json` | the model with the lowest validation loss so far (the last epoch's when there is no validation set) |
//! | `OUT.loss.csv` | one row per epoch: `epoch,steps,train_loss,val_loss,val_dice,lambda,seconds` |
//! | `OUT.loss.png` | training and validation loss against the epoch |
//! | `OUT.ckpt.safetensors`, `OUT.ckpt.json` | the last epoch's weights |
//! | `OUT.ckpt.optim` | Adam's state (burn's optimizer record, burnpack bytes) |
//! | `OUT.ckpt.state.json` | [`CheckpointState`]: configuration, completed epochs, history |
//!
//! [`fit`] with `resume` continues from the checkpoint: the weights, Adam's moments, the
//! history and the epoch counter come back, and because every random draw of epoch `e` is
//! seeded from `(seed, e)` the resumed run draws the same crops as an uninterrupted one.
//!
//! # Steps
//!
//! One step draws `batch` crops (each from a random training case, centred on a calcium voxel
//! with probability `fg_fraction`, else anywhere in the case's ROI, then translated and
//! deformed, see [`crate::augment`]), runs the network on the autodiff device, and takes one
//! Adam step at `lr` on the chosen [`LossKind`]. An epoch is `steps_per_epoch` steps.

use crate::augment::AugmentConfig;
use crate::data::{make_crop, Case, Crop};
use crate::loss::{self, LossKind, Target};
use crate::model::{UNet, UNetConfig};
use crate::weights::{self, ModelInfo};
use crate::UnetError;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Everything that defines a training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Architecture and preprocessing (its `crop` is the training crop).
    pub model: UNetConfig,
    /// Loss.
    pub loss: LossKind,
    /// Adam learning rate (paper: 1e-4).
    pub lr: f64,
    /// Epochs to run in total (a resumed run continues up to this).
    pub epochs: usize,
    /// Optimiser steps per epoch.
    pub steps_per_epoch: usize,
    /// Crops per step.
    pub batch: usize,
    /// Probability that a crop is centred on a calcium voxel.
    pub fg_fraction: f64,
    /// Augmentation.
    pub augment: AugmentConfig,
    /// Seed of every random draw (initial weights, crops, augmentation, dropout).
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            model: UNetConfig::default(),
            loss: LossKind::gdl(),
            lr: 1e-4,
            epochs: 10,
            steps_per_epoch: 50,
            batch: 1,
            fg_fraction: 0.67,
            augment: AugmentConfig::default(),
            seed: 0,
        }
    }
}

impl TrainConfig {
    /// Checks ranges; the message names the option.
    pub fn validate(&self) -> Result<(), String> {
        self.model.validate()?;
        if !(self.lr.is_finite() && self.lr > 0.0 && self.lr < 1.0) {
            return Err(format!("lr = {}: use 0 < lr < 1 (paper: 1e-4)", self.lr));
        }
        if self.epochs == 0 || self.steps_per_epoch == 0 || self.batch == 0 {
            return Err("epochs, steps per epoch and batch must be at least 1".into());
        }
        if !(0.0..=1.0).contains(&self.fg_fraction) {
            return Err(format!("fg_fraction = {}: use 0..=1", self.fg_fraction));
        }
        Ok(())
    }
}

/// Statistics of one epoch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochStats {
    /// 1-based epoch.
    pub epoch: usize,
    /// Optimiser steps so far.
    pub steps: usize,
    /// Mean training loss of the epoch.
    pub train_loss: f64,
    /// Validation loss (fixed crops, no augmentation); `None` without validation cases.
    pub val_loss: Option<f64>,
    /// Dice of the validation crops at probability ½ (pooled over the crops).
    pub val_dice: Option<f64>,
    /// λ of the boundary term (0 for the other losses).
    pub lambda: f64,
    /// Wall time of the epoch, s.
    pub seconds: f64,
}

/// What `OUT.ckpt.state.json` holds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointState {
    /// The run's configuration.
    pub config: TrainConfig,
    /// Completed epochs.
    pub epoch: usize,
    /// Optimiser steps done.
    pub steps: usize,
    /// Per-epoch statistics.
    pub history: Vec<EpochStats>,
    /// Lowest validation loss so far and its epoch.
    pub best: Option<(f64, usize)>,
    /// Names of the training and validation cases.
    pub cases: (Vec<String>, Vec<String>),
}

/// A model under training.
pub struct Trainer {
    /// The configuration.
    pub config: TrainConfig,
    model: UNet,
    optim: ModuleOptimizer,
    device: Device,
    /// Completed epochs.
    pub epoch: usize,
    /// Optimiser steps done.
    pub steps: usize,
    /// Per-epoch statistics.
    pub history: Vec<EpochStats>,
    /// Lowest validation loss and its epoch.
    pub best: Option<(f64, usize)>,
}

/// Path of a companion file: `OUT.safetensors` → `OUT.<suffix>`.
pub fn companion(model: &Path, suffix: &str) -> PathBuf {
    let stem = model.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "model".into());
    model.with_file_name(format!("{stem}.{suffix}"))
}

fn epoch_rng(seed: u64, epoch: usize, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed ^ 0x005e_ed0f_ca1c);
    r.set_stream(((epoch as u64) << 8) ^ stream);
    r
}

/// Turns crops into a network input and a loss target on `device`.
pub fn batch_tensors(crops: &[Crop], c: usize, needs_sdf: bool, device: &Device) -> (Tensor<5>, Target) {
    let n = crops.len();
    let v = c * c * c;
    let mut x = Vec::with_capacity(n * v);
    let mut y = Vec::with_capacity(n * v);
    let mut sdf = Vec::new();
    let mut fg = Vec::with_capacity(n);
    for cr in crops {
        x.extend_from_slice(&cr.x);
        y.extend(cr.y.iter().map(|&l| l as f32));
        fg.push(cr.y.iter().filter(|&&l| l != 0).count() as f64);
        if needs_sdf {
            sdf.extend(crate::sdf::clipped_sdf(&cr.y, [c, c, c], 3.0));
        }
    }
    let shape = [n, 1, c, c, c];
    let xt = Tensor::<5>::from_data(TensorData::new(x, shape), device);
    let yt = Tensor::<5>::from_data(TensorData::new(y, shape), device);
    let st = needs_sdf.then(|| Tensor::<5>::from_data(TensorData::new(sdf, shape), device));
    (xt, Target { y: yt, fg_counts: fg, voxels: v, sdf: st })
}

impl Trainer {
    /// A fresh model (weights seeded by `config.seed`) on the autodiff version of `device`.
    pub fn new(config: TrainConfig, device: &Device) -> Result<Trainer, UnetError> {
        config.validate().map_err(UnetError::Config)?;
        let ad = device.clone().autodiff();
        let model = weights::seeded(&config.model, config.seed, &ad).map_err(UnetError::Config)?;
        let optim = AdamConfig::new().init();
        Ok(Trainer { config, model, optim, device: ad, epoch: 0, steps: 0, history: Vec::new(), best: None })
    }

    /// Starts from existing weights (fine-tuning); the configuration's architecture must match.
    pub fn from_model(config: TrainConfig, model: &UNet, device: &Device) -> Result<Trainer, UnetError> {
        let mut t = Trainer::new(config, device)?;
        let dict = weights::state_dict(model);
        t.model = weights::from_state_dict(&t.config.model, &dict, &t.device).map_err(UnetError::Config)?;
        Ok(t)
    }

    /// The network for inference (plain device, no dropout).
    pub fn inference_model(&self) -> UNet {
        self.model.valid()
    }

    /// Training fraction of the current epoch (for the λ schedule).
    pub fn progress(&self) -> f64 {
        self.epoch as f64 / self.config.epochs.max(1) as f64
    }

    /// One Adam step on `crops` (edge `config.model.crop`); returns the loss before the step.
    pub fn train_step(&mut self, crops: &[Crop]) -> f64 {
        let c = self.config.model.crop;
        let (x, target) = batch_tensors(crops, c, self.config.loss.needs_sdf(), &self.device);
        let logits = self.model.forward(x);
        let l = loss::loss(&self.config.loss, logits, &target, self.progress());
        let value = l.clone().into_scalar::<f32>() as f64;
        let grads = GradientsParams::from_grads(l.backward(), &self.model);
        self.model = self.optim.step(self.config.lr, self.model.clone(), grads);
        self.steps += 1;
        value
    }

    /// Loss and pooled Dice (at ½) of the current weights on `crops`, without gradients or
    /// dropout.
    pub fn evaluate(&self, crops: &[Crop]) -> (f64, f64) {
        let model = self.inference_model();
        let device = self.device.clone().inner();
        let c = self.config.model.crop;
        let (mut total, mut inter, mut sum) = (0.0, 0.0, 0.0);
        for cr in crops {
            let (x, target) = batch_tensors(std::slice::from_ref(cr), c, self.config.loss.needs_sdf(), &device);
            let logits = model.forward(x);
            let l = loss::loss(&self.config.loss, logits.clone(), &target, self.progress());
            total += l.into_scalar::<f32>() as f64;
            let p = logits.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 logits");
            for (z, &y) in p.iter().zip(&cr.y) {
                let pred = (*z >= 0.0) as u8;
                inter += (pred & y) as f64;
                sum += (pred + y) as f64;
            }
        }
        let dice = if sum == 0.0 { 1.0 } else { 2.0 * inter / sum };
        (total / crops.len().max(1) as f64, dice)
    }

    /// The random training crops of step `step` of epoch `epoch` (deterministic in the seed).
    pub fn sample_crops(&self, cases: &[Case], epoch: usize, step: usize) -> Vec<Crop> {
        let cfg = &self.config;
        (0..cfg.batch)
            .into_par_iter()
            .map(|b| {
                let mut rng = epoch_rng(cfg.seed, epoch, 1 + (step * cfg.batch + b) as u64 * 2);
                let case = &cases[rng.gen_range(0..cases.len())];
                let centre = case.sample_centre(cfg.fg_fraction, cfg.augment.translate_vox, &mut rng);
                make_crop(case, centre, cfg.model.crop, cfg.model.window, &cfg.augment, &mut rng)
            })
            .collect()
    }

    /// Writes the checkpoint files (module docs) for `out`.
    pub fn save_checkpoint(&self, out: &Path, cases: &(Vec<String>, Vec<String>)) -> Result<(), UnetError> {
        let info = self.model_info();
        weights::save_model(&companion(out, "ckpt.safetensors"), &self.inference_model(), &info)?;
        let bytes = self
            .optim
            .into_bytes()
            .map_err(|e| UnetError::Model { path: companion(out, "ckpt.optim"), message: format!("{e:?}") })?;
        calcmesh_io::atomic::write_atomic(&companion(out, "ckpt.optim"), |w| w.write_all(&bytes))?;
        let state = CheckpointState {
            config: self.config.clone(),
            epoch: self.epoch,
            steps: self.steps,
            history: self.history.clone(),
            best: self.best,
            cases: cases.clone(),
        };
        let json = serde_json::to_string_pretty(&state).expect("state serialises");
        calcmesh_io::atomic::write_atomic(&companion(out, "ckpt.state.json"), |w| w.write_all(json.as_bytes()))?;
        Ok(())
    }

    /// Restores a trainer from the checkpoint of `out`; `epochs` (when given) replaces the
    /// total number of epochs, so a finished run can be extended.
    pub fn resume(out: &Path, epochs: Option<usize>, device: &Device) -> Result<Trainer, UnetError> {
        let state_path = companion(out, "ckpt.state.json");
        let text = std::fs::read_to_string(&state_path).map_err(|e| calcmesh_io::IoError::os(&state_path, e))?;
        let mut state: CheckpointState = serde_json::from_str(&text)
            .map_err(|e| UnetError::Model { path: state_path.clone(), message: format!("line {}: {e}", e.line()) })?;
        if let Some(e) = epochs {
            state.config.epochs = e;
        }
        let mut t = Trainer::new(state.config.clone(), device)?;
        let (model, _) = weights::load_model(&companion(out, "ckpt.safetensors"), None, &t.device)?;
        t.model = model;
        let optim_path = companion(out, "ckpt.optim");
        let bytes = std::fs::read(&optim_path).map_err(|e| calcmesh_io::IoError::os(&optim_path, e))?;
        t.optim = AdamConfig::new()
            .init()
            .from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
            .map_err(|e| UnetError::Model { path: optim_path, message: format!("{e:?}") })?;
        t.epoch = state.epoch;
        t.steps = state.steps;
        t.history = state.history;
        t.best = state.best;
        Ok(t)
    }

    /// The [`ModelInfo`] of the current run.
    pub fn model_info(&self) -> ModelInfo {
        let mut info = ModelInfo::new(self.config.model.clone());
        info.training = Some(serde_json::json!({
            "loss": self.config.loss,
            "lr": self.config.lr,
            "epochs": self.epoch,
            "steps": self.steps,
            "batch": self.config.batch,
            "seed": self.config.seed,
            "best": self.best,
        }));
        info
    }
}

/// Progress reported by [`fit`].
#[derive(Clone, Debug)]
pub enum Event {
    /// Training starts (or resumes) at epoch `from` of `epochs`, `steps` steps each.
    Start {
        /// First epoch to run (1-based).
        from: usize,
        /// Total epochs.
        epochs: usize,
        /// Steps per epoch.
        steps: usize,
    },
    /// A step finished.
    Step {
        /// 1-based epoch.
        epoch: usize,
        /// 1-based step within the epoch.
        step: usize,
        /// Its loss.
        loss: f64,
    },
    /// An epoch finished (after validation and checkpointing).
    Epoch(EpochStats),
}

/// What [`fit`] did.
#[derive(Clone, Debug, Serialize)]
pub struct TrainSummary {
    /// Epochs completed in total.
    pub epochs: usize,
    /// Optimiser steps in total.
    pub steps: usize,
    /// Wall time of this call, s.
    pub seconds: f64,
    /// Best validation loss and its epoch.
    pub best: Option<(f64, usize)>,
    /// The model written.
    pub model: PathBuf,
}

/// Trains up to `trainer.config.epochs`, writing the files of the module docs for `out`.
pub fn fit(
    trainer: &mut Trainer,
    train: &[Case],
    val: &[Case],
    out: &Path,
    on_event: &mut dyn FnMut(Event),
) -> Result<TrainSummary, UnetError> {
    if train.is_empty() {
        return Err(UnetError::Input("no training cases".into()));
    }
    let t0 = Instant::now();
    let names = (train.iter().map(|c| c.name.clone()).collect(), val.iter().map(|c| c.name.clone()).collect());
    let c = trainer.config.model.crop;
    let none = AugmentConfig::none();
    let val_crops: Vec<Crop> = val
        .iter()
        .map(|case| {
            let mut rng = epoch_rng(trainer.config.seed, 0, 0);
            make_crop(case, case.fixed_centre(), c, trainer.config.model.window, &none, &mut rng)
        })
        .collect();
    let epochs = trainer.config.epochs;
    let steps = trainer.config.steps_per_epoch;
    on_event(Event::Start { from: trainer.epoch + 1, epochs, steps });
    while trainer.epoch < epochs {
        let e = trainer.epoch + 1;
        let te = Instant::now();
        trainer.device.seed(trainer.config.seed.wrapping_add(e as u64));
        let mut sum = 0.0;
        for s in 0..steps {
            let crops = trainer.sample_crops(train, e, s);
            let l = trainer.train_step(&crops);
            if !l.is_finite() {
                return Err(UnetError::Input(format!(
                    "epoch {e}, step {}: the loss is {l}; lower --lr or check the data (labels 0/1, image in HU)",
                    s + 1
                )));
            }
            sum += l;
            on_event(Event::Step { epoch: e, step: s + 1, loss: l });
        }
        trainer.epoch = e;
        let (val_loss, val_dice) = if val_crops.is_empty() {
            (None, None)
        } else {
            let (l, d) = trainer.evaluate(&val_crops);
            (Some(l), Some(d))
        };
        let lambda = match &trainer.config.loss {
            LossKind::GdlBoundary { lambda_max, ramp, .. } | LossKind::GdlChamfer { lambda_max, ramp, .. } => {
                loss::lambda_schedule((e - 1) as f64 / epochs as f64, *lambda_max, *ramp)
            }
            _ => 0.0,
        };
        let stats = EpochStats {
            epoch: e,
            steps: trainer.steps,
            train_loss: sum / steps as f64,
            val_loss,
            val_dice,
            lambda,
            seconds: te.elapsed().as_secs_f64(),
        };
        trainer.history.push(stats.clone());
        let improved = match (val_loss, trainer.best) {
            (None, _) => true,
            (Some(v), None) => v.is_finite(),
            (Some(v), Some((b, _))) => v < b,
        };
        if improved {
            if let Some(v) = val_loss {
                trainer.best = Some((v, e));
            }
            weights::save_model(out, &trainer.inference_model(), &trainer.model_info())?;
        }
        trainer.save_checkpoint(out, &names)?;
        write_curve(out, &trainer.history)?;
        on_event(Event::Epoch(stats));
    }
    Ok(TrainSummary {
        epochs: trainer.epoch,
        steps: trainer.steps,
        seconds: t0.elapsed().as_secs_f64(),
        best: trainer.best,
        model: out.to_path_buf(),
    })
}

/// Writes `OUT.loss.csv` and `OUT.loss.png`.
pub fn write_curve(out: &Path, history: &[EpochStats]) -> Result<(), UnetError> {
    let opt = |v: Option<f64>| v.map(|v| format!("{v:.6}")).unwrap_or_default();
    let mut csv = String::from("epoch,steps,train_loss,val_loss,val_dice,lambda,seconds\n");
    for h in history {
        csv.push_str(&format!(
            "{},{},{:.6},{},{},{:.4},{:.2}\n",
            h.epoch,
            h.steps,
            h.train_loss,
            opt(h.val_loss),
            opt(h.val_dice),
            h.lambda,
            h.seconds
        ));
    }
    calcmesh_io::atomic::write_atomic(&companion(out, "loss.csv"), |w| w.write_all(csv.as_bytes()))?;
    let train: Vec<(f64, f64)> = history.iter().map(|h| (h.epoch as f64, h.train_loss)).collect();
    let val: Vec<(f64, f64)> = history.iter().filter_map(|h| h.val_loss.map(|v| (h.epoch as f64, v))).collect();
    let png = crate::plot::loss_plot(&train, &val);
    let path = companion(out, "loss.png");
    let bytes = png.encode_png().map_err(|e| UnetError::Model { path: path.clone(), message: e.to_string() })?;
    calcmesh_io::atomic::write_atomic(&path, |w| w.write_all(&bytes))?;
    Ok(())
}
