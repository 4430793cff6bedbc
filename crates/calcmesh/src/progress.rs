//! Stage progress on stderr: a bar that names the running stage and its position in the
//! run (`[2/5] segment`), with elapsed time. Drawn only when stderr is a terminal and the
//! user did not ask for `-q`; logs and results are unaffected.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::time::Duration;

/// A progress bar over the named stages of one command.
pub struct Stages {
    bar: ProgressBar,
    names: Vec<&'static str>,
}

impl Stages {
    /// A bar over `names`, hidden when `quiet` or when stderr is not a terminal.
    pub fn new(names: &[&'static str], quiet: bool) -> Stages {
        let target = if quiet { ProgressDrawTarget::hidden() } else { ProgressDrawTarget::stderr() };
        let bar = ProgressBar::with_draw_target(Some(names.len() as u64), target);
        bar.set_style(
            ProgressStyle::with_template("{spinner} [{pos}/{len}] {msg} ({elapsed})")
                .unwrap_or_else(|_| ProgressStyle::default_spinner()),
        );
        bar.enable_steady_tick(Duration::from_millis(120));
        Stages { bar, names: names.to_vec() }
    }

    /// Marks the start of stage `name` (one of the names given to [`Stages::new`]).
    pub fn start(&self, name: &'static str) {
        let pos = self.names.iter().position(|n| *n == name).unwrap_or(0);
        self.bar.set_position(pos as u64);
        self.bar.set_message(name);
    }

    /// Prints a line above the bar.
    pub fn println(&self, line: impl AsRef<str>) {
        if self.bar.is_hidden() {
            println!("{}", line.as_ref());
        } else {
            self.bar.println(line);
        }
    }
}

impl Drop for Stages {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
    }
}
