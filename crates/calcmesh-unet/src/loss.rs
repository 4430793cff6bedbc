//! Training losses of the paper ("Deep learning model training details"), on logits.
//!
//! All losses take the network's logits `z` (`ŷ = sigmoid(z)`) and a [`Target`], reduce over
//! the voxels of each sample and average over the batch.
//!
//! * **DiceCE**: `1 − 2 Σ y ŷ / (Σ y + Σ ŷ + ε) + λ · BCE`, with `BCE = −(1/N) Σ [y log ŷ +
//!   (1 − y) log(1 − ŷ)]` (the paper's bracket is the log-likelihood; its sign is the loss's),
//!   logs bounded below at −100 as in PyTorch's `BCELoss`, computed as `log_sigmoid(±z)`.
//! * **GDL** (Sudre et al. 2017, binary with background as its own class):
//!   `1 − 2 Σ_c w_c Σ_i y_ci ŷ_ci / Σ_c w_c Σ_i (y_ci + ŷ_ci)`, `w_c = 1 / (Σ_i y_ci + ε_c)²`,
//!   `c = 0` background (`y_0 = 1 − y`, `ŷ_0 = 1 − ŷ`), `c = 1` calcification. **Reading of
//!   ε₀ = −100, ε₁ = 100:** ε enters the class weight only (not the Dice fraction). ε₁ = 100 caps
//!   the weight of a small or empty calcification class at `1/100²` instead of `1/0²`, so an
//!   empty target still has a finite, smooth loss in which every predicted voxel costs
//!   (`w₁ Σ ŷ₁` in the denominator) — the "empty target" behaviour the paper wants. ε₀ = −100
//!   shifts the background count down by 100 voxels, a negligible change on a crop (a 64³ crop
//!   has 262 144 background voxels); read literally it would divide by zero on a crop with
//!   exactly 100 background voxels, so the denominator `Σ y_0 + ε₀` is clamped to ≥ 1
//!   (only reachable on crops almost entirely calcified). The weights depend on the target
//!   only and carry no gradient.
//! * **GDL + boundary** (Kervadec et al. 2019): `GDL + λ · mean_i(−SDF(y)_i ŷ_i)`, SDF in
//!   voxels, positive inside, clipped to `[−3, 3]` ([`crate::sdf`]). The paper writes a sum
//!   over voxels with λ up to 1000; a sum scales with the crop size, so here it is the mean
//!   and λ is on that scale (default ramp to 1). λ follows [`lambda_schedule`]: 0 until a
//!   fraction of the training, then linear to its maximum (paper: 0 until epoch 1000, linear
//!   to the maximum at 2000, of 4000 epochs: fractions 0.25 and 0.5).
//! * **GDL + chamfer** (`gdl+chamfer`, the paper's `L_Gch`): `GDL + λ · C(A, B)`, `C` the
//!   symmetric chamfer distance (mean squared nearest-neighbour distance both ways, in
//!   squared voxels) between the points of the marching-tetrahedra surfaces of `ŷ = ½` and of
//!   the target, differentiable in `ŷ` through the zero-crossing positions
//!   ([`crate::chamfer`]; 0 for a sample where either surface is empty). λ follows
//!   [`lambda_schedule`] up to the paper's λ = 0.1 over the same ramp as the boundary loss.
//!   The points are found on the CPU each step, so a step costs more than GDL's (see the
//!   crate README).

pub use crate::target::Target;
use burn::prelude::*;
use burn::tensor::activation::{log_sigmoid, sigmoid};
use serde::{Deserialize, Serialize};

/// Which loss, with its hyper-parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LossKind {
    /// Dice + λ·binary cross entropy.
    DiceCe {
        /// Weight of the cross entropy.
        lambda: f64,
        /// ε of the Dice denominator.
        eps: f64,
    },
    /// Generalised Dice loss.
    Gdl {
        /// ε₀ (background).
        eps0: f64,
        /// ε₁ (calcification).
        eps1: f64,
    },
    /// GDL + λ(t) · boundary loss.
    GdlBoundary {
        /// ε₀ (background).
        eps0: f64,
        /// ε₁ (calcification).
        eps1: f64,
        /// Final λ of the boundary term (mean over voxels).
        lambda_max: f64,
        /// Training fractions where λ starts rising from 0 and where it reaches `lambda_max`.
        ramp: [f64; 2],
    },
    /// GDL + λ(t) · chamfer distance of the ½-surfaces ([`crate::chamfer`]).
    GdlChamfer {
        /// ε₀ (background).
        eps0: f64,
        /// ε₁ (calcification).
        eps1: f64,
        /// Final λ of the chamfer term (squared voxels; paper: 0.1).
        lambda_max: f64,
        /// Training fractions where λ starts rising from 0 and where it reaches `lambda_max`.
        ramp: [f64; 2],
    },
}

impl LossKind {
    /// DiceCE with λ = 1, ε = 1.
    pub fn dice_ce() -> LossKind {
        LossKind::DiceCe { lambda: 1.0, eps: 1.0 }
    }
    /// GDL with the paper's ε₀ = −100, ε₁ = 100.
    pub fn gdl() -> LossKind {
        LossKind::Gdl { eps0: -100.0, eps1: 100.0 }
    }
    /// GDL + boundary with the paper's ε and ramp fractions, λ_max = 1 (mean form).
    pub fn gdl_boundary() -> LossKind {
        LossKind::GdlBoundary { eps0: -100.0, eps1: 100.0, lambda_max: 1.0, ramp: [0.25, 0.5] }
    }
    /// GDL + chamfer with the paper's ε, λ_max = 0.1 and ramp fractions 0.25 → 0.5.
    pub fn gdl_chamfer() -> LossKind {
        LossKind::GdlChamfer { eps0: -100.0, eps1: 100.0, lambda_max: 0.1, ramp: [0.25, 0.5] }
    }
    /// Parses `dice_ce`, `gdl`, `gdl_boundary` or `gdl+chamfer` (also `gdl_chamfer`, `gch`;
    /// defaults as the constructors).
    pub fn from_name(name: &str) -> Result<LossKind, String> {
        match name.to_ascii_lowercase().replace('-', "_").as_str() {
            "dice_ce" | "dicece" => Ok(LossKind::dice_ce()),
            "gdl" => Ok(LossKind::gdl()),
            "gdl_boundary" | "gdl+boundary" | "gbd" => Ok(LossKind::gdl_boundary()),
            "gdl+chamfer" | "gdl_chamfer" | "gch" => Ok(LossKind::gdl_chamfer()),
            other => Err(format!("unknown loss {other:?}; use dice_ce, gdl, gdl_boundary or gdl+chamfer")),
        }
    }
    /// Whether the loss needs the target's SDF.
    pub fn needs_sdf(&self) -> bool {
        matches!(self, LossKind::GdlBoundary { .. })
    }
}

/// λ of the boundary or chamfer term at training fraction `t ∈ [0, 1]`: 0 before `ramp[0]`, linear to
/// `lambda_max` at `ramp[1]`, constant after.
pub fn lambda_schedule(t: f64, lambda_max: f64, ramp: [f64; 2]) -> f64 {
    if t <= ramp[0] {
        0.0
    } else if t >= ramp[1] || ramp[1] <= ramp[0] {
        lambda_max
    } else {
        lambda_max * (t - ramp[0]) / (ramp[1] - ramp[0])
    }
}

fn per_sample(t: Tensor<5>) -> Tensor<2> {
    let n = t.dims()[0];
    t.reshape([n as i32, -1]).sum_dim(1)
}

/// Loss of `logits` against `target` at training fraction `t` (λ schedule). Returns a
/// 1-element tensor.
pub fn loss(kind: &LossKind, logits: Tensor<5>, target: &Target, t: f64) -> Tensor<1> {
    match kind {
        LossKind::DiceCe { lambda, eps } => dice_ce(logits, target, *lambda, *eps),
        LossKind::Gdl { eps0, eps1 } => gdl(sigmoid(logits), target, *eps0, *eps1),
        LossKind::GdlBoundary { eps0, eps1, lambda_max, ramp } => {
            let p = sigmoid(logits);
            let g = gdl(p.clone(), target, *eps0, *eps1);
            let lam = lambda_schedule(t, *lambda_max, *ramp);
            if lam == 0.0 {
                return g;
            }
            let sdf = target.sdf.clone().expect("boundary loss needs Target::sdf");
            g + (sdf.neg() * p).mean().mul_scalar(lam)
        }
        LossKind::GdlChamfer { eps0, eps1, lambda_max, ramp } => {
            let p = sigmoid(logits);
            let g = gdl(p.clone(), target, *eps0, *eps1);
            let lam = lambda_schedule(t, *lambda_max, *ramp);
            if lam == 0.0 {
                return g;
            }
            g + crate::chamfer::chamfer(p, target).mul_scalar(lam)
        }
    }
}

/// DiceCE (module docs).
pub fn dice_ce(logits: Tensor<5>, target: &Target, lambda: f64, eps: f64) -> Tensor<1> {
    let y = target.y.clone();
    let p = sigmoid(logits.clone());
    let inter = per_sample(y.clone() * p.clone());
    let den = per_sample(y.clone()) + per_sample(p) + eps;
    let dice = (inter.mul_scalar(2.0) / den).neg().add_scalar(1.0).mean();
    let log_p = log_sigmoid(logits.clone()).clamp_min(-100.0);
    let log_q = log_sigmoid(logits.neg()).clamp_min(-100.0);
    let one_minus_y = y.clone().neg().add_scalar(1.0);
    let bce = (y * log_p + one_minus_y * log_q).mean().neg();
    dice + bce.mul_scalar(lambda)
}

/// GDL of probabilities `p` (module docs).
pub fn gdl(p: Tensor<5>, target: &Target, eps0: f64, eps1: f64) -> Tensor<1> {
    let device = p.device();
    let n = p.dims()[0];
    let y1 = target.y.clone();
    let y0 = y1.clone().neg().add_scalar(1.0);
    let p0 = p.clone().neg().add_scalar(1.0);
    let weights = |eps: f64, count: &dyn Fn(f64) -> f64| -> Tensor<2> {
        let w: Vec<f32> =
            target.fg_counts.iter().map(|&c| 1.0 / (count(c) + eps).max(1.0).powi(2)).map(|w| w as f32).collect();
        Tensor::<2>::from_data(TensorData::new(w, [n, 1]), &device)
    };
    let v = target.voxels as f64;
    let w1 = weights(eps1, &|c| c);
    let w0 = weights(eps0, &|c| v - c);
    // w0 ≈ 1/V² (≈ 1e-11 for a 64³ crop) times sums ≈ V: far from f32 underflow.
    let num = w0.clone() * per_sample(y0.clone() * p0.clone()) + w1.clone() * per_sample(y1.clone() * p.clone());
    let den = w0 * (per_sample(y0) + per_sample(p0)) + w1 * (per_sample(y1) + per_sample(p));
    (num.mul_scalar(2.0) / den).neg().add_scalar(1.0).mean()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lambda_ramps_linearly_between_the_fractions() {
        assert_eq!(lambda_schedule(0.1, 2.0, [0.25, 0.5]), 0.0);
        assert!((lambda_schedule(0.375, 2.0, [0.25, 0.5]) - 1.0).abs() < 1e-12);
        assert_eq!(lambda_schedule(0.9, 2.0, [0.25, 0.5]), 2.0);
    }

    #[test]
    fn names_parse() {
        assert_eq!(LossKind::from_name("GDL").unwrap(), LossKind::gdl());
        assert_eq!(LossKind::from_name("gdl+chamfer").unwrap(), LossKind::gdl_chamfer());
        assert_eq!(LossKind::from_name("gdl_chamfer").unwrap(), LossKind::gdl_chamfer());
        assert!(LossKind::from_name("foo").is_err());
    }
}
