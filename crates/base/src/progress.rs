//! Progress of the long subcommands: a bar on a terminal, plain lines where nobody sees one,
//! nothing with `--quiet`.
//!
//! indicatif draws nothing when stderr is not a terminal, so `marvin train … > log 2>&1` (a
//! background run, a sweep cell, CI) would write nothing until the run ended, and a run killed
//! for memory would leave an empty log. Where stderr is not a terminal, a [`Bar`] made here
//! writes a line instead: when a stage starts (its length or prefix changes) and reaches its
//! end, when it moved and [`LOG_EVERY`] passed since the last line, at least every
//! [`HEARTBEAT`] while it lives, and a last one when the command finishes it. [`set_quiet`] (the
//! commands' `--quiet`) turns bars and [`note`]s off; errors and warnings still print.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use indicatif::{FormattedDuration, ProgressBar, ProgressStyle};

/// Least time between two lines of a moving bar.
pub const LOG_EVERY: Duration = Duration::from_secs(5);
/// Most time between two lines of a bar that does not move: the log shows it is alive.
pub const HEARTBEAT: Duration = Duration::from_secs(60);
/// Least time between any two lines of one bar (stage changes included).
const MIN_GAP: Duration = Duration::from_secs(1);
/// How often the logging thread looks at its bar.
const POLL: Duration = Duration::from_millis(200);

static QUIET: AtomicBool = AtomicBool::new(false);

/// Turns progress (bars, their lines and [`note`]s) off for the rest of the process.
pub fn set_quiet(quiet: bool) {
    QUIET.store(quiet, Ordering::Relaxed);
}

/// Whether progress is off ([`set_quiet`]).
pub fn quiet() -> bool {
    QUIET.load(Ordering::Relaxed)
}

/// A progress message on stderr (a stage starting, a cell finishing), unless [`quiet`].
pub fn note(message: impl std::fmt::Display) {
    if !quiet() {
        eprintln!("{message}");
    }
}

/// A warning on stderr (weights trained for another objective, a cache solved again): printed
/// even when [`quiet`], since it says something about the result. The library's one place that
/// writes a warning.
pub fn warn(message: impl std::fmt::Display) {
    eprintln!("{message}");
}

/// A bar of `len` steps drawn with `template` (indicatif's syntax) on a terminal, logged as
/// lines elsewhere, hidden when [`quiet`].
pub fn bar(len: u64, template: &str) -> Bar {
    if quiet() {
        return Bar {
            bar: ProgressBar::with_draw_target(Some(len), indicatif::ProgressDrawTarget::hidden()),
            log: None,
        };
    }
    let style =
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar());
    let bar = ProgressBar::new(len).with_style(style);
    if std::io::stderr().is_terminal() {
        return Bar { bar, log: None };
    }
    // Nothing can be drawn: the bar only carries the state the lines report.
    bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    let log = Arc::new(Log::default());
    let weak = bar.downgrade();
    let thread_log = Arc::clone(&log);
    // The thread holds only a weak reference and ends when the bar is dropped.
    std::thread::spawn(move || loop {
        std::thread::sleep(POLL);
        if thread_log.stop.load(Ordering::Relaxed) {
            return;
        }
        let Some(bar) = weak.upgrade() else { return };
        thread_log.tick(&bar, false);
    });
    Bar {
        bar,
        log: Some(log),
    }
}

/// A progress bar (it dereferences to indicatif's) whose [`Bar::finish`] and
/// [`Bar::finish_and_clear`] write its last line at once where it is logged, so that the end of
/// a stage is in the log before what the command prints next, even when the process exits
/// right after.
#[derive(Debug)]
pub struct Bar {
    bar: ProgressBar,
    log: Option<Arc<Log>>,
}

impl std::ops::Deref for Bar {
    type Target = ProgressBar;
    fn deref(&self) -> &ProgressBar {
        &self.bar
    }
}

impl Bar {
    /// Writes the last line now where the bar is logged (once, whatever comes after), so that
    /// it comes before what the command prints next.
    fn last_line(&self) {
        if let Some(log) = &self.log {
            log.stop.store(true, Ordering::Relaxed);
            log.tick(&self.bar, true);
        }
    }

    /// Ends the bar, leaving it drawn on a terminal; its last line where it is logged.
    pub fn finish(&self) {
        self.last_line();
        self.bar.finish();
    }

    /// Ends the bar and clears it from a terminal; its last line where it is logged.
    pub fn finish_and_clear(&self) {
        self.last_line();
        self.bar.finish_and_clear();
    }
}

impl Drop for Bar {
    /// Stops the lines without a last one: a bar dropped unfinished is work that failed, and
    /// its error is the line that matters.
    fn drop(&mut self) {
        if let Some(log) = &self.log {
            log.stop.store(true, Ordering::Relaxed);
        }
    }
}

/// What the last line of a logged bar said, and when.
#[derive(Debug, Default)]
struct Log {
    last: Mutex<Option<Printed>>,
    stop: AtomicBool,
}

#[derive(Debug, Clone, PartialEq)]
struct Logged {
    prefix: String,
    len: Option<u64>,
    pos: u64,
    msg: String,
}

#[derive(Debug)]
struct Printed {
    state: Logged,
    at: Instant,
}

impl Log {
    /// Writes a line for `bar` if one is due ([`should_print`]); `last`: the bar goes away.
    fn tick(&self, bar: &ProgressBar, last: bool) {
        let now = Logged {
            prefix: bar.prefix(),
            len: bar.length(),
            pos: bar.position(),
            msg: bar.message(),
        };
        let Ok(mut printed) = self.last.lock() else {
            return;
        };
        let before = printed.as_ref().map(|p| (&p.state, p.at.elapsed()));
        if should_print(before, &now, last) {
            eprintln!("{}", line(bar));
            *printed = Some(Printed {
                state: now,
                at: Instant::now(),
            })
        }
    }
}

/// Whether a bar in state `now` gets a line, given the last line's state and age (`None`:
/// no line yet); `last`: the bar goes away, so any news is written at once.
fn should_print(before: Option<(&Logged, Duration)>, now: &Logged, last: bool) -> bool {
    let started = now.len.unwrap_or(0) > 0 || now.pos > 0 || !now.msg.is_empty();
    if !started {
        return false;
    }
    let Some((was, age)) = before else {
        return true;
    };
    if last {
        return was != now;
    }
    let stage = was.len != now.len || was.prefix != now.prefix;
    let moved = was.pos != now.pos || was.msg != now.msg;
    let at_end = now.len == Some(now.pos) && was.pos != now.pos;
    ((stage || at_end) && age >= MIN_GAP) || (moved && age >= LOG_EVERY) || age >= HEARTBEAT
}

/// One log line: `table 1: 412/1000 (41%), 00:12:31 elapsed: <message>`.
fn line(bar: &ProgressBar) -> String {
    let pos = bar.position();
    // The same clock as the bar's `{elapsed}`.
    let clock = FormattedDuration(bar.elapsed());
    let share = match bar.length() {
        Some(len) if len > 0 => format!("{pos}/{len} ({:.0}%)", 100.0 * pos as f64 / len as f64),
        _ => pos.to_string(),
    };
    let prefix = bar.prefix();
    let prefix = prefix.trim();
    let msg = bar.message();
    let mut out = if prefix.is_empty() {
        String::new()
    } else {
        format!("{prefix}: ")
    };
    out.push_str(&format!("{share}, {clock} elapsed"));
    if !msg.is_empty() {
        out.push_str(&format!(": {msg}"));
    }
    out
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
        bar.set_prefix("  table 1");
        assert!(
            line(&bar).starts_with("table 1: 412/1000"),
            "{}",
            line(&bar)
        );
        let unknown = ProgressBar::with_draw_target(None, indicatif::ProgressDrawTarget::hidden());
        unknown.set_position(7);
        assert!(line(&unknown).starts_with("7, "), "{}", line(&unknown));
    }

    #[test]
    fn lines_come_at_stages_and_at_most_every_few_seconds() {
        let state = |len, pos: u64| Logged {
            prefix: String::new(),
            len: Some(len),
            pos,
            msg: String::new(),
        };
        let (a, b) = (state(100, 10), state(100, 11));
        let secs = Duration::from_secs;
        // Nothing to say before a bar has a length, a position or a message.
        assert!(!should_print(None, &state(0, 0), false));
        assert!(should_print(None, &a, false));
        // A moving bar: not twice in a few seconds, but once LOG_EVERY passed.
        assert!(!should_print(Some((&a, secs(1))), &b, false));
        assert!(should_print(Some((&a, LOG_EVERY)), &b, false));
        // A new stage or the end of one at once (after the least gap).
        assert!(should_print(Some((&a, secs(1))), &state(7, 0), false));
        assert!(should_print(Some((&a, secs(1))), &state(100, 100), false));
        assert!(!should_print(
            Some((&a, Duration::ZERO)),
            &state(7, 0),
            false
        ));
        // A bar standing still: only the heartbeat.
        assert!(!should_print(Some((&a, secs(30))), &a, false));
        assert!(should_print(Some((&a, HEARTBEAT)), &a, false));
        // The last line only where something changed since the one before.
        assert!(should_print(Some((&a, Duration::ZERO)), &b, true));
        assert!(!should_print(Some((&a, Duration::ZERO)), &a, true));
    }
}
