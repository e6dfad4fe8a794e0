//! A pool of child processes, at most `jobs` at a time, each one's output collected whole: the
//! one way marvin runs work in other processes (`marvin run --jobs`, `marvin bench scenarios`).
//! libsumo holds one simulation per process, so parallel SUMO runs need processes, not threads;
//! and a process that dies takes only its own work with it. A killed parent takes its children
//! with it ([`die_with_parent`]), so no run goes on writing into a folder nobody watches.

use std::process::{Command, ExitStatus, Output, Stdio};
use std::sync::mpsc;

/// `marvin run`'s exit code for a run that ended unfinished (status `incomplete` or `mapped`):
/// its result folder is written and is a result like any other.
pub const EXIT_UNFINISHED: i32 = 3;

/// `marvin run`'s exit code for a run that aborted part-way (status `aborted`).
pub const EXIT_ABORTED: i32 = 4;

/// Whether a `marvin run` child wrote a finished result: it exited 0 or [`EXIT_UNFINISHED`].
pub fn run_wrote_result(status: ExitStatus) -> bool {
    matches!(status.code(), Some(0) | Some(EXIT_UNFINISHED))
}

/// Runs every command, at most `jobs` at once, and calls `done(index, output)` in the calling
/// thread as each one ends (in the order they end). Each child's stdout and stderr are
/// collected by a thread of its own, so two children never interleave their lines. A command
/// that cannot be started is reported as an `Err` of its own; the others still run.
pub fn pool(
    commands: Vec<Command>,
    jobs: usize,
    mut done: impl FnMut(usize, std::io::Result<Output>),
) {
    let jobs = jobs.max(1);
    let mut queue: Vec<(usize, Command)> = commands.into_iter().enumerate().collect();
    queue.reverse();
    let (tx, rx) = mpsc::channel::<(usize, std::io::Result<Output>)>();
    let mut running = 0usize;
    while !queue.is_empty() || running > 0 {
        while running < jobs {
            let Some((i, mut cmd)) = queue.pop() else {
                break;
            };
            // Spawned from this thread, which waits for every child: a killed parent takes
            // its runs with it instead of leaving them writing on.
            die_with_parent(&mut cmd);
            let child = cmd
                .stdin(Stdio::null())
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn();
            match child {
                Ok(child) => {
                    let tx = tx.clone();
                    std::thread::spawn(move || {
                        // The receiver lives until every child has reported.
                        let _ = tx.send((i, child.wait_with_output()));
                    });
                    running += 1;
                }
                Err(e) => done(i, Err(e)),
            }
        }
        if running == 0 {
            continue;
        }
        let Ok((i, out)) = rx.recv() else {
            break;
        };
        running -= 1;
        done(i, out);
    }
}

/// Makes the child `cmd` starts die (SIGKILL) when this process dies, so that nothing it runs
/// goes on as an orphan when it is killed: a sweep's `marvin sweep-cell` processes, and the
/// command each of those runs. The kernel sends the signal when the *thread* that spawned the
/// child ends, so spawn from a thread that outlives the child (the main thread, or the thread
/// that waits for it).
#[cfg(target_os = "linux")]
pub fn die_with_parent(cmd: &mut Command) {
    use std::os::unix::process::CommandExt;
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: prctl(PR_SET_PDEATHSIG) and getppid are async-signal-safe and touch no memory of
    // the parent.
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The parent died between fork and prctl: the signal will never come.
            if libc::getppid() != parent {
                return Err(std::io::Error::other("the parent process has ended"));
            }
            Ok(())
        });
    }
}

/// Elsewhere a child may run on after its parent is killed.
#[cfg(not(target_os = "linux"))]
pub fn die_with_parent(_cmd: &mut Command) {}

/// The last `lines` non-empty lines of a child's stderr, for error messages.
pub fn stderr_tail(out: &Output, lines: usize) -> String {
    last_lines(&String::from_utf8_lossy(&out.stderr), lines)
}

/// The last `lines` non-empty lines of a tool's output, joined by newlines.
pub fn last_lines(text: &str, lines: usize) -> String {
    let all: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every command runs once, no more than `jobs` at a time, and each output comes back whole
    /// with its own index, also for a command that cannot start.
    #[test]
    fn runs_everything_with_bounded_parallelism() {
        let dir = tempfile::tempdir().expect("tempdir");
        let log = dir.path().join("log");
        let mut cmds = Vec::new();
        for i in 0..6 {
            let mut c = Command::new("sh");
            // Each child records how many others run beside it while it sleeps.
            c.arg("-c").arg(format!(
                "echo start >> {log}; sleep 0.2; grep -c start {log}; echo end-{i} >> {log}; echo out-{i}",
                log = log.display()
            ));
            cmds.push(c);
        }
        cmds.push(Command::new("/nonexistent/program"));
        let mut seen: Vec<Option<std::io::Result<Output>>> = (0..7).map(|_| None).collect();
        pool(cmds, 2, |i, out| seen[i] = Some(out));
        for (i, out) in seen.iter().enumerate().take(6) {
            let out = out.as_ref().expect("reported").as_ref().expect("ran");
            let text = String::from_utf8_lossy(&out.stdout);
            assert!(text.ends_with(&format!("out-{i}\n")), "{text}");
        }
        assert!(matches!(seen[6], Some(Err(_))));
        let log = std::fs::read_to_string(&log).expect("log");
        // With two at a time, the k-th start finds at most k starts and k-2 ends before it.
        let mut running = 0i32;
        let mut most = 0;
        for l in log.lines() {
            running += if l == "start" { 1 } else { -1 };
            most = most.max(running);
        }
        assert!(most <= 2, "{log}");
        assert_eq!(log.lines().count(), 12);
    }
}
