//! Stage progress on stderr: one line per stage — a spinner with the elapsed time while
//! it runs, `✓ stage  1.23 s` once done — drawn only when stderr is a terminal and the
//! user did not ask for `-q`; logs and results are unaffected.
//!
//! Stages inside one library call (the meshing core runs background, DMTet, remesh and
//! TetGen in one function) are followed through their `tracing` spans: the library opens
//! an `info_span!("background")` etc. per stage, and [`SpanLayer`] (installed by
//! the CLI's logging set-up) moves the active [`Stages`] forward when it sees a span named
//! after one of its stages. Log lines are printed through [`suspend`] so that they never
//! tear a bar.

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};

/// Span names that stand for another stage's bar.
const SPAN_ALIASES: &[(&str, &str)] = &[("dmtet_opt", "dmtet"), ("mesh", "prepare")];

struct Running {
    index: usize,
    bar: ProgressBar,
    started: Instant,
}

struct Inner {
    multi: MultiProgress,
    names: Vec<&'static str>,
    hidden: bool,
    quiet: bool,
    running: Mutex<Option<Running>>,
}

static ACTIVE: Mutex<Option<Weak<Inner>>> = Mutex::new(None);

fn active() -> Option<Arc<Inner>> {
    ACTIVE.lock().ok().and_then(|g| g.as_ref().and_then(Weak::upgrade))
}

/// Progress over the named stages of one command.
pub struct Stages {
    inner: Arc<Inner>,
}

impl Stages {
    /// Progress over `names`, hidden when `quiet` or when stderr is not a terminal. It
    /// becomes the active one that [`SpanLayer`] advances.
    pub fn new(names: &[&'static str], quiet: bool) -> Stages {
        let hidden = quiet || !std::io::IsTerminal::is_terminal(&std::io::stderr());
        let target = if hidden { ProgressDrawTarget::hidden() } else { ProgressDrawTarget::stderr() };
        let inner = Arc::new(Inner {
            multi: MultiProgress::with_draw_target(target),
            names: names.to_vec(),
            hidden,
            quiet,
            running: Mutex::new(None),
        });
        if let Ok(mut g) = ACTIVE.lock() {
            *g = Some(Arc::downgrade(&inner));
        }
        Stages { inner }
    }

    /// Marks the start of stage `name` (one of the names given to [`Stages::new`]); the
    /// running stage is marked done.
    pub fn start(&self, name: &str) {
        self.inner.start(name, false);
    }

    /// Prints a line above the bars (or plainly on stdout when they are hidden; nothing
    /// with `-q`).
    pub fn println(&self, line: impl AsRef<str>) {
        if self.inner.quiet {
            return;
        }
        if self.inner.hidden {
            println!("{}", line.as_ref());
        } else {
            let _ = self.inner.multi.println(line.as_ref());
        }
    }

    /// Marks the running stage done.
    pub fn finish(&self) {
        self.inner.finish_running();
    }
}

impl Inner {
    fn start(&self, name: &str, forward_only: bool) {
        let Some(index) = self.names.iter().position(|n| *n == name) else { return };
        let Ok(mut running) = self.running.lock() else { return };
        if let Some(r) = running.as_ref() {
            if r.index == index || (forward_only && r.index > index) {
                return;
            }
        }
        if let Some(r) = running.take() {
            done(&r, self.names[r.index], self.names.len());
        }
        let bar = ProgressBar::new_spinner()
            .with_style(
                ProgressStyle::with_template("{spinner:.cyan} [{prefix}] {msg} ({elapsed})")
                    .unwrap_or_else(|_| ProgressStyle::default_spinner()),
            )
            .with_prefix(format!("{}/{}", index + 1, self.names.len()))
            .with_message(self.names[index]);
        let bar = self.multi.add(bar);
        bar.enable_steady_tick(Duration::from_millis(120));
        *running = Some(Running { index, bar, started: Instant::now() });
    }

    fn finish_running(&self) {
        if let Ok(mut running) = self.running.lock() {
            if let Some(r) = running.take() {
                done(&r, self.names[r.index], self.names.len());
            }
        }
    }
}

fn done(r: &Running, name: &str, total: usize) {
    r.bar
        .set_style(ProgressStyle::with_template("✓ [{prefix}] {msg}").unwrap_or_else(|_| ProgressStyle::default_bar()));
    r.bar.set_prefix(format!("{}/{}", r.index + 1, total));
    r.bar.finish_with_message(format!("{name}  {:.2} s", r.started.elapsed().as_secs_f64()));
}

impl Drop for Stages {
    fn drop(&mut self) {
        self.inner.finish_running();
        if let Ok(mut g) = ACTIVE.lock() {
            if g.as_ref().is_some_and(|w| std::ptr::eq(w.as_ptr(), Arc::as_ptr(&self.inner))) {
                *g = None;
            }
        }
    }
}

/// Runs `f` with the active progress bars cleared (for log output), or just runs it.
pub fn suspend<R>(f: impl FnOnce() -> R) -> R {
    match active() {
        Some(inner) if !inner.hidden => inner.multi.suspend(f),
        _ => f(),
    }
}

/// Moves the active [`Stages`] forward to the stage named like a span (or its alias);
/// spans of earlier or unknown stages change nothing.
pub fn on_span(name: &str) {
    let Some(inner) = active() else { return };
    let name = SPAN_ALIASES.iter().find(|(span, _)| *span == name).map_or(name, |(_, stage)| stage);
    inner.start(name, true);
}

/// A `tracing` layer that forwards span creation to [`on_span`].
pub struct SpanLayer;

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for SpanLayer {
    fn on_new_span(
        &self,
        attrs: &tracing::span::Attributes<'_>,
        _id: &tracing::span::Id,
        _ctx: tracing_subscriber::layer::Context<'_, S>,
    ) {
        on_span(attrs.metadata().name());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn running(s: &Stages) -> Option<&'static str> {
        s.inner.running.lock().unwrap().as_ref().map(|r| s.inner.names[r.index])
    }

    #[test]
    fn spans_move_the_active_stages_forward_only() {
        let s = Stages::new(&["prepare", "background", "dmtet", "tetrahedralize"], true);
        s.start("prepare");
        on_span("dmtet");
        assert_eq!(running(&s), Some("dmtet"));
        on_span("background"); // an earlier stage's span (e.g. a helper called later)
        assert_eq!(running(&s), Some("dmtet"));
        on_span("unrelated");
        assert_eq!(running(&s), Some("dmtet"));
        on_span("tetrahedralize");
        assert_eq!(running(&s), Some("tetrahedralize"));
        s.start("background"); // an explicit start may go back
        assert_eq!(running(&s), Some("background"));
        s.finish();
        assert_eq!(running(&s), None);
    }
}
