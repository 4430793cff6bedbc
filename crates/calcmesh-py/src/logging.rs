//! `tracing` into Python: events at info level and above go to the `calcmesh` logger of
//! Python's `logging`; the stage spans of a calcify call move that call's progress
//! callback forward.
//!
//! The subscriber is process-wide (installed on the first call; a program that installed
//! its own keeps it). The callback is per thread: calcify opens its stage spans on the
//! thread that called it, so concurrent calls from a Python thread pool each see their
//! own stages only.

use pyo3::prelude::*;
use std::cell::RefCell;
use tracing::field::{Field, Visit};
use tracing_subscriber::layer::{Context, Layer};
use tracing_subscriber::prelude::*;

/// The stages a calcify reports, in order; the fraction of a stage is its rank over
/// their number. Other span names stand for one of them or are not stages.
const STAGES: [&str; 8] =
    ["check_inputs", "segment", "postprocess", "prepare", "background", "dmtet", "remesh", "tetrahedralize"];
const ALIASES: [(&str, &str); 1] = [("mesh", "prepare")];

thread_local! {
    static PROGRESS: RefCell<Option<Py<PyAny>>> = const { RefCell::new(None) };
    static CALLBACK_ERROR: RefCell<Option<PyErr>> = const { RefCell::new(None) };
}

/// Installs the subscriber once.
pub fn install() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // below info nothing is forwarded: those callsites stay disabled (no cost in loops)
        let layer = PyLayer.with_filter(tracing_subscriber::filter::LevelFilter::INFO);
        let _ = tracing_subscriber::registry().with(layer).try_init();
    });
}

/// The progress callback of the calls on this thread while it lives.
pub struct ProgressGuard;

impl ProgressGuard {
    /// Sets `callback` for this thread.
    pub fn set(callback: Option<Py<PyAny>>) -> ProgressGuard {
        PROGRESS.with(|p| *p.borrow_mut() = callback);
        ProgressGuard
    }
}

impl Drop for ProgressGuard {
    fn drop(&mut self) {
        if let Some(cb) = PROGRESS.with(|p| p.borrow_mut().take()) {
            // dropping a Python object needs the GIL
            Python::attach(|_| drop(cb));
        }
    }
}

/// The first exception the callback raised on this thread, if any.
pub fn take_callback_error() -> Option<PyErr> {
    CALLBACK_ERROR.with(|e| e.borrow_mut().take())
}

/// Where a stage span stands: `(stage, fraction)`.
fn stage_of(name: &str) -> Option<(&'static str, f64)> {
    let name = ALIASES.iter().find(|(a, _)| *a == name).map_or(name, |&(_, s)| s);
    let i = STAGES.iter().position(|s| *s == name)?;
    Some((STAGES[i], i as f64 / STAGES.len() as f64))
}

struct PyLayer;

/// An event's message and its other fields, `key=value`.
#[derive(Default)]
struct Message(String);

impl Visit for Message {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0.insert_str(0, &format!("{value:?}"));
        } else {
            self.0.push_str(&format!(" {}={value:?}", field.name()));
        }
    }

    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.0.insert_str(0, value);
        } else {
            self.0.push_str(&format!(" {}={value:?}", field.name()));
        }
    }
}

/// Python's level number of a `tracing` level.
fn py_level(level: &tracing::Level) -> u32 {
    match *level {
        tracing::Level::ERROR => 40,
        tracing::Level::WARN => 30,
        tracing::Level::INFO => 20,
        _ => 10,
    }
}

impl<S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>> Layer<S> for PyLayer {
    fn on_new_span(&self, attrs: &tracing::span::Attributes<'_>, _: &tracing::span::Id, _: Context<'_, S>) {
        let Some((stage, fraction)) = stage_of(attrs.metadata().name()) else { return };
        PROGRESS.with(|p| {
            let p = p.borrow();
            let Some(cb) = p.as_ref() else { return };
            Python::attach(|py| {
                if let Err(e) = cb.call1(py, (stage, fraction)) {
                    CALLBACK_ERROR.with(|slot| {
                        slot.borrow_mut().get_or_insert(e);
                    });
                }
            });
        });
    }

    fn on_event(&self, event: &tracing::Event<'_>, _: Context<'_, S>) {
        let level = event.metadata().level();
        if *level > tracing::Level::INFO {
            return;
        }
        let mut m = Message::default();
        event.record(&mut m);
        let target = event.metadata().target().to_string();
        Python::attach(|py| {
            let log = || -> PyResult<()> {
                let logger = py.import("logging")?.call_method1("getLogger", ("calcmesh",))?;
                logger.call_method1("log", (py_level(level), "%s (%s)", m.0.as_str(), target.as_str()))?;
                Ok(())
            };
            // a failing handler must not end the meshing; Python prints what it can
            if let Err(e) = log() {
                e.print(py);
            }
        });
    }
}
