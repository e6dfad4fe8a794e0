//! Progress bars for the long subcommands, and a plain log of them where nobody sees the bar.
//!
//! indicatif draws nothing when stderr is not a terminal, so `marvin train … > log 2>&1` (a
//! background run, a sweep cell, CI) would write nothing until the run ended, and a run killed
//! for memory would leave an empty log. Where stderr is not a terminal, a bar made here also writes one
//! line (position, length, elapsed time and message) every [`LOG_EVERY`], while the bar lives.

use std::io::IsTerminal;
use std::time::Duration;

use indicatif::{FormattedDuration, ProgressBar, ProgressStyle};

/// How often a bar that nobody sees writes its line.
const LOG_EVERY: Duration = Duration::from_secs(60);

/// A bar of `len` steps drawn with `template` (indicatif's syntax), logged to stderr every
/// [`LOG_EVERY`] where stderr is not a terminal.
pub fn bar(len: u64, template: &str) -> ProgressBar {
    let style =
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar());
    let bar = ProgressBar::new(len).with_style(style);
    if !std::io::stderr().is_terminal() {
        log_lines(&bar);
    }
    bar
}

/// Writes `bar`'s state to stderr every [`LOG_EVERY`] from a thread that holds only a weak
/// reference, so the thread ends once the bar is finished or dropped.
fn log_lines(bar: &ProgressBar) {
    let weak = bar.downgrade();
    std::thread::spawn(move || loop {
        std::thread::sleep(LOG_EVERY);
        let Some(bar) = weak.upgrade() else { return };
        if bar.is_finished() {
            return;
        }
        eprintln!("{}", line(&bar));
    });
}

/// One log line: `412/1000 (41%), 00:12:31 elapsed: <message>`.
fn line(bar: &ProgressBar) -> String {
    let pos = bar.position();
    // The same clock as the bar's `{elapsed}`.
    let clock = FormattedDuration(bar.elapsed());
    let share = match bar.length() {
        Some(len) if len > 0 => format!("{pos}/{len} ({:.0}%)", 100.0 * pos as f64 / len as f64),
        _ => pos.to_string(),
    };
    let msg = bar.message();
    if msg.is_empty() {
        format!("{share}, {clock} elapsed")
    } else {
        format!("{share}, {clock} elapsed: {msg}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_log_line_says_where_the_bar_is_and_its_message() {
        let bar = ProgressBar::hidden();
        bar.set_length(1000);
        bar.set_position(412);
        assert!(
            line(&bar).starts_with("412/1000 (41%), 00:00:0"),
            "{}",
            line(&bar)
        );
        bar.set_message("loss 0.5");
        assert!(line(&bar).ends_with(" elapsed: loss 0.5"), "{}", line(&bar));
        let unknown = ProgressBar::with_draw_target(None, indicatif::ProgressDrawTarget::hidden());
        unknown.set_position(7);
        assert!(line(&unknown).starts_with("7, "), "{}", line(&unknown));
    }
}
