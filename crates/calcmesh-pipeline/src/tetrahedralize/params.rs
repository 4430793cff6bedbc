//! The parameters of the tetrahedralize stage (`[mesh.tetrahedralize]`), with the
//! improvement keys old configuration files put there, and the stage's errors.

use crate::improve::{ImproveError, ImproveParams};
use serde::{Deserialize, Serialize};

/// Parameters of `tetrahedralize`'s TetGen runs and stitching; the
/// `[mesh.tetrahedralize]` table of a config file (the improvement after TetGen is
/// [`ImproveParams`], `[mesh.improve]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TetgenParams {
    /// TetGen radius–edge ratio bound (`q`). Default 1.1: looser bounds leave markedly
    /// flatter tetrahedra.
    pub quality_ratio: f64,
    /// TetGen minimum dihedral angle bound, degrees (`q<ratio>/<angle>`); `None`: TetGen's
    /// own. Default 15.
    pub min_dihedral_deg: Option<f64>,
    /// TetGen mesh optimisation level 0–9 (`O<level>/7`: flips, smoothing, vertex
    /// insertion and deletion). Default 2, TetGen's own: higher levels gave the same
    /// quality and can run into the time limit.
    pub optimize_level: u8,
    /// Optional upper bound on tetrahedron volume, mm³ (`a`). Default none.
    pub max_volume_mm3: Option<f64>,
    /// DESIGN.md's stitching tolerance, mm. Default 1e−3.
    pub merge_tolerance_mm: f64,
    /// Time limit per TetGen call, seconds. Default 60.
    pub timeout_s: f64,
    /// The improvement keys of a configuration file written before `[mesh.improve]`
    /// existed, until [`TetgenParams::move_legacy_keys`] moves them there; empty otherwise.
    #[serde(flatten)]
    pub legacy: LegacyImproveKeys,
}

/// The keys of [`ImproveParams`] that configuration files written before
/// `[mesh.improve]` existed have under `[mesh.tetrahedralize]`: read there, so those files
/// keep working, and never written ([`TetgenParams::move_legacy_keys`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LegacyImproveKeys {
    /// [`ImproveParams::interior_passes`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub improve_passes: Option<usize>,
    /// [`ImproveParams::peel_below_deg`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peel_below_deg: Option<f64>,
    /// [`ImproveParams::peel_max_volume_fraction`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peel_max_volume_fraction: Option<f64>,
    /// [`ImproveParams::nudge_below_deg`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nudge_below_deg: Option<f64>,
    /// [`ImproveParams::nudge_max_move_fraction`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nudge_max_move_fraction: Option<f64>,
    /// [`ImproveParams::flip_below_deg`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub flip_below_deg: Option<f64>,
    /// [`ImproveParams::smooth_sweeps`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub smooth_sweeps: Option<usize>,
}

impl LegacyImproveKeys {
    /// The keys that are set.
    fn names(&self) -> Vec<&'static str> {
        let set = [
            ("improve_passes", self.improve_passes.is_some()),
            ("peel_below_deg", self.peel_below_deg.is_some()),
            ("peel_max_volume_fraction", self.peel_max_volume_fraction.is_some()),
            ("nudge_below_deg", self.nudge_below_deg.is_some()),
            ("nudge_max_move_fraction", self.nudge_max_move_fraction.is_some()),
            ("flip_below_deg", self.flip_below_deg.is_some()),
            ("smooth_sweeps", self.smooth_sweeps.is_some()),
        ];
        set.into_iter().filter(|(_, s)| *s).map(|(n, _)| n).collect()
    }
}

/// Moves one legacy key's value into its [`ImproveParams`] field; an error when the field
/// was set to another value already (it differs from `default`).
fn move_key<T: PartialEq + Copy + std::fmt::Display>(
    old: (&str, Option<T>),
    new: (&str, &mut T),
    default: T,
) -> Result<(), TetError> {
    let ((old_key, Some(v)), (new_key, field)) = (old, new) else { return Ok(()) };
    if *field != default && *field != v {
        return Err(TetError::BadParams(format!(
            "[mesh.tetrahedralize] {old_key} = {v} and [mesh.improve] {new_key} = {field} disagree: keep the one in \
             [mesh.improve]"
        )));
    }
    *field = v;
    Ok(())
}

impl TetgenParams {
    /// Checks every parameter's range (what `tetrahedralize` checks first), so a caller
    /// can refuse a bad configuration before any work. Improvement keys not yet moved to
    /// [`ImproveParams`] ([`TetgenParams::move_legacy_keys`]) are refused.
    pub fn validate(&self) -> Result<(), TetError> {
        if !(self.quality_ratio >= 1.0 && self.merge_tolerance_mm >= 0.0) {
            return Err(TetError::BadParams("quality_ratio must be ≥ 1 and merge_tolerance_mm ≥ 0".into()));
        }
        if let Some(d) = self.min_dihedral_deg {
            if !(0.0..=30.0).contains(&d) {
                return Err(TetError::BadParams(format!("min_dihedral_deg {d} must be in 0–30")));
            }
        }
        use crate::params::{above, at_most, in_range, MAX_SECONDS};
        (|| {
            in_range("quality_ratio", self.quality_ratio, 1.0, 10.0)?;
            in_range("merge_tolerance_mm", self.merge_tolerance_mm, 0.0, 1.0)?;
            at_most("optimize_level", usize::from(self.optimize_level), 10)?;
            if let Some(v) = self.max_volume_mm3 {
                above("max_volume_mm3", v, 0.0, 1e9)?;
            }
            above("timeout_s", self.timeout_s, 0.0, MAX_SECONDS)
        })()
        .map_err(TetError::BadParams)?;
        let legacy = self.legacy.names();
        if !legacy.is_empty() {
            return Err(TetError::BadParams(format!(
                "{} belong(s) in [mesh.improve] (TetgenParams::move_legacy_keys moves them there)",
                legacy.join(", ")
            )));
        }
        Ok(())
    }

    /// Moves the improvement keys an old configuration file gave under
    /// `[mesh.tetrahedralize]` into `improve` (`improve_passes` becomes
    /// [`ImproveParams::interior_passes`]), leaving [`TetgenParams::legacy`] empty, so the
    /// configuration reads as if the file had them in `[mesh.improve]`. A key also given
    /// there with another value is an error naming both.
    pub fn move_legacy_keys(&mut self, improve: &mut ImproveParams) -> Result<(), TetError> {
        let l = std::mem::take(&mut self.legacy);
        let d = ImproveParams::default();
        move_key(
            ("improve_passes", l.improve_passes),
            ("interior_passes", &mut improve.interior_passes),
            d.interior_passes,
        )?;
        move_key(
            ("peel_below_deg", l.peel_below_deg),
            ("peel_below_deg", &mut improve.peel_below_deg),
            d.peel_below_deg,
        )?;
        move_key(
            ("peel_max_volume_fraction", l.peel_max_volume_fraction),
            ("peel_max_volume_fraction", &mut improve.peel_max_volume_fraction),
            d.peel_max_volume_fraction,
        )?;
        move_key(
            ("nudge_below_deg", l.nudge_below_deg),
            ("nudge_below_deg", &mut improve.nudge_below_deg),
            d.nudge_below_deg,
        )?;
        move_key(
            ("nudge_max_move_fraction", l.nudge_max_move_fraction),
            ("nudge_max_move_fraction", &mut improve.nudge_max_move_fraction),
            d.nudge_max_move_fraction,
        )?;
        move_key(
            ("flip_below_deg", l.flip_below_deg),
            ("flip_below_deg", &mut improve.flip_below_deg),
            d.flip_below_deg,
        )?;
        move_key(("smooth_sweeps", l.smooth_sweeps), ("smooth_sweeps", &mut improve.smooth_sweeps), d.smooth_sweeps)
    }
}

impl Default for TetgenParams {
    fn default() -> Self {
        TetgenParams {
            quality_ratio: 1.1,
            min_dihedral_deg: Some(15.0),
            optimize_level: 2,
            max_volume_mm3: None,
            merge_tolerance_mm: 1e-3,
            timeout_s: 60.0,
            legacy: LegacyImproveKeys::default(),
        }
    }
}

/// Errors of `tetrahedralize`.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TetError {
    /// Parameters out of range.
    #[error("invalid tetrahedralize parameter: {0}")]
    BadParams(String),
    /// Improvement parameters out of range.
    #[error(transparent)]
    Improve(#[from] ImproveError),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn legacy_improvement_keys_move_to_the_improve_parameters() {
        let legacy = LegacyImproveKeys {
            improve_passes: Some(3),
            peel_below_deg: Some(4.0),
            peel_max_volume_fraction: Some(0.02),
            nudge_below_deg: Some(8.0),
            nudge_max_move_fraction: Some(0.2),
            flip_below_deg: Some(0.0),
            smooth_sweeps: Some(1),
        };
        let mut tet = TetgenParams { quality_ratio: 1.3, legacy, ..Default::default() };
        let e = tet.validate().unwrap_err().to_string();
        assert!(e.contains("improve_passes") && e.contains("smooth_sweeps") && e.contains("[mesh.improve]"), "{e}");
        let mut improve = ImproveParams::default();
        tet.move_legacy_keys(&mut improve).unwrap();
        assert_eq!(tet, TetgenParams { quality_ratio: 1.3, ..Default::default() });
        assert!(tet.validate().is_ok());
        let want = ImproveParams {
            interior_passes: 3,
            peel_below_deg: 4.0,
            peel_max_volume_fraction: 0.02,
            nudge_below_deg: 8.0,
            nudge_max_move_fraction: 0.2,
            flip_below_deg: 0.0,
            smooth_sweeps: 1,
        };
        assert_eq!(improve, want);
        // the same key in both places: the same value is fine, another one is refused
        let mut tet =
            TetgenParams { legacy: LegacyImproveKeys { smooth_sweeps: Some(2), ..Default::default() }, ..tet };
        let mut improve = ImproveParams { smooth_sweeps: 2, ..Default::default() };
        assert!(tet.clone().move_legacy_keys(&mut improve.clone()).is_ok());
        improve.smooth_sweeps = 3;
        let e = tet.move_legacy_keys(&mut improve).unwrap_err().to_string();
        assert!(e.contains("smooth_sweeps = 2") && e.contains("smooth_sweeps = 3"), "{e}");
    }
}
