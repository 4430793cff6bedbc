//! The CLI's tracing subscriber (libraries only emit events and open one span per stage).

use std::io::Write;
use tracing_subscriber::filter::{filter_fn, EnvFilter};
use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::prelude::*;

/// Installs the subscriber: log lines on stderr — warnings by default, `-v` info, `-vv`
/// debug, `-vvv` trace, `-q` errors only; `RUST_LOG` overrides — printed without tearing
/// the progress bars; and the [`crate::progress::SpanLayer`], which sees every stage span
/// whatever the log level.
pub fn init(verbose: u8, quiet: bool) {
    let level = match (quiet, verbose) {
        (true, _) => "error",
        (false, 0) => "warn",
        (false, 1) => "info",
        (false, 2) => "debug",
        _ => "trace",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(level));
    let fmt = tracing_subscriber::fmt::layer()
        .with_writer(BarSafeStderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .with_filter(filter);
    let spans = crate::progress::SpanLayer.with_filter(filter_fn(|m| m.is_span()));
    let _ = tracing_subscriber::registry().with(fmt).with(spans).try_init();
}

/// Stderr, one buffered log line at a time, written while the progress bars are
/// suspended.
struct BarSafeStderr;

/// One log line being formatted.
struct LineBuffer(Vec<u8>);

impl Write for LineBuffer {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for LineBuffer {
    fn drop(&mut self) {
        if !self.0.is_empty() {
            let bytes = std::mem::take(&mut self.0);
            crate::progress::suspend(|| {
                let mut e = std::io::stderr().lock();
                let _ = e.write_all(&bytes);
                let _ = e.flush();
            });
        }
    }
}

impl<'a> MakeWriter<'a> for BarSafeStderr {
    type Writer = LineBuffer;
    fn make_writer(&'a self) -> LineBuffer {
        LineBuffer(Vec::new())
    }
}
