//! Progress bars of the offline commands (`detect --split`, `eval`, `train`, `depth-eval`).
//!
//! One bar at a time on stderr through indicatif, drawn only when stderr is a terminal (in a pipe, a
//! log file or CI nothing is drawn and nothing is written). Log lines go through [`suspend`], so a
//! warning printed mid-run does not tear the bar.

use std::sync::OnceLock;

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

fn multi() -> &'static MultiProgress {
    static MULTI: OnceLock<MultiProgress> = OnceLock::new();
    MULTI.get_or_init(|| {
        let target = if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        };
        MultiProgress::with_draw_target(target)
    })
}

/// Runs `f` (a write to stderr) with the bars hidden, then draws them again.
pub fn suspend<R>(f: impl FnOnce() -> R) -> R {
    match MULTI_READY.get() {
        Some(()) => multi().suspend(f),
        None => f(),
    }
}

/// Set once a bar exists: before that, log lines need not look for one.
static MULTI_READY: OnceLock<()> = OnceLock::new();

/// A bar over `len` items of `what` ("frames", "pairs"); it ends, staying on screen, when dropped.
#[derive(Debug)]
pub struct Progress {
    bar: ProgressBar,
}

/// A progress bar: `what` counts `len` items.
pub fn bar(len: u64, what: &str) -> Progress {
    let _ = MULTI_READY.set(());
    let bar = multi().add(ProgressBar::new(len));
    let style = ProgressStyle::with_template(
        "{prefix:>12} [{bar:32}] {pos}/{len} {msg} ({elapsed}, eta {eta})",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar())
    .progress_chars("=> ");
    bar.set_style(style);
    bar.set_prefix(what.to_string());
    Progress { bar }
}

impl Progress {
    /// One more item done.
    pub fn inc(&self) {
        self.bar.inc(1);
    }

    /// The text after the count (the current frame, a running score).
    pub fn message(&self, msg: impl Into<String>) {
        self.bar.set_message(msg.into());
    }

    /// Whether anything is drawn (stderr is a terminal).
    pub fn is_drawn(&self) -> bool {
        !self.bar.is_hidden()
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.bar.finish();
    }
}

#[cfg(test)]
mod tests {
    /// A bar is drawn only when stderr is a terminal (in CI and under a pipe it is hidden), and counts
    /// either way.
    #[test]
    fn a_bar_is_drawn_only_on_a_terminal() {
        let p = super::bar(3, "frames");
        p.inc();
        p.message("000001");
        assert_eq!(
            p.is_drawn(),
            std::io::IsTerminal::is_terminal(&std::io::stderr())
        );
        assert_eq!(p.bar.position(), 1);
        assert_eq!(super::suspend(|| 7), 7);
    }
}
