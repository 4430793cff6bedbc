//! Stage reports: what each stage did (timings, counts) and what it could not do cleanly
//! (structured warnings). Every stage returns one next to its output (STYLE.md §3, §4):
//! partial success is not an error, so a degraded but valid result comes back with
//! warnings that a caller (and `report.json`) cannot miss.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::Instant;

/// A warning a stage raises about a degraded but valid result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Warning {
    /// Stage that raised it (`"background"`, `"dmtet"`, ...).
    pub stage: String,
    /// A short machine-readable code (`"dropped_component"`, `"repaired_non_manifold"`).
    pub code: String,
    /// What happened and what to do about it, for a person.
    pub message: String,
}

/// The wall time of a named sub-step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Step {
    /// The sub-step (`"voxelize_coarse"`, `"tetgen"`, ...).
    pub name: String,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// Timings, counts and warnings of one stage.
///
/// `counts` and `values` are ordered maps, so the JSON is deterministic.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct StageReport {
    /// Stage name.
    pub stage: String,
    /// Wall time of the whole stage, seconds.
    pub seconds: f64,
    /// Wall time of named sub-steps, in the order they ran.
    pub steps: Vec<Step>,
    /// Integer counts (`"tets"`, `"components"`, ...).
    pub counts: BTreeMap<String, u64>,
    /// Real-valued diagnostics (`"offset_min_distance_mm"`, ...).
    pub values: BTreeMap<String, f64>,
    /// Warnings, in the order raised.
    pub warnings: Vec<Warning>,
}

impl StageReport {
    /// An empty report for `stage`.
    pub fn new(stage: &str) -> StageReport {
        StageReport { stage: stage.to_string(), ..Default::default() }
    }

    /// Sets a count.
    pub fn count(&mut self, key: &str, n: usize) {
        self.counts.insert(key.to_string(), n as u64);
    }

    /// Sets a real value.
    pub fn value(&mut self, key: &str, v: f64) {
        self.values.insert(key.to_string(), v);
    }

    /// Records a warning and emits it as a `tracing` warning.
    pub fn warn(&mut self, code: &str, message: impl Into<String>) {
        let message = message.into();
        tracing::warn!(stage = %self.stage, code, "{message}");
        self.warnings.push(Warning { stage: self.stage.clone(), code: code.to_string(), message });
    }

    /// Records a sub-step that started at `start`.
    pub fn step(&mut self, name: &str, start: Instant) {
        self.steps.push(Step { name: name.to_string(), seconds: start.elapsed().as_secs_f64() });
    }

    /// Sets `seconds` from the stage's start.
    pub fn finish(&mut self, start: Instant) {
        self.seconds = start.elapsed().as_secs_f64();
    }

    /// Seconds of a named sub-step, when recorded.
    pub fn step_seconds(&self, name: &str) -> Option<f64> {
        self.steps.iter().find(|s| s.name == name).map(|s| s.seconds)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn report_round_trips_through_json_with_its_warnings() {
        let mut r = StageReport::new("dmtet");
        r.count("triangles", 12);
        r.value("seconds_sampling", 0.5);
        r.warn("dropped_component", "component 3 touches no heart node");
        let s = serde_json::to_string(&r).unwrap();
        let back: StageReport = serde_json::from_str(&s).unwrap();
        assert_eq!(back, r);
        assert_eq!(back.warnings[0].stage, "dmtet");
        assert_eq!(back.counts["triangles"], 12);
    }
}
