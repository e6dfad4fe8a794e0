//! The `marvin` command line.

mod cli;

use clap::Parser;

fn main() {
    // Die quietly on a closed pipe (`marvin graph info f | head`) like other Unix tools, instead
    // of panicking inside println!.
    #[cfg(unix)]
    // SAFETY: restoring the default action of SIGPIPE before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    // candle asks for its thread count on every matrix product and, without RAYON_NUM_THREADS,
    // answers by parsing /proc/cpuinfo each time (6% of a training step). Fixing the variable
    // once keeps the same count and makes the question free.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    // SAFETY: no thread has started yet (see the function's doc).
    unsafe { marvin::sumo::prepare_process_environment() };
    let args = cli::Cli::parse();
    if let Err(e) = cli::run(args) {
        if let Some(u) = e.downcast_ref::<cli::Unfinished>() {
            eprintln!("{}", u.message);
            std::process::exit(u.code);
        }
        eprintln!("error: {}", one_line(&e));
        std::process::exit(1);
    }
}

/// The error and its causes on one line, leaving out causes the message above already quotes
/// (library errors embed their source in their own text).
fn one_line(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if !out.contains(&text) {
            if !out.is_empty() {
                out.push_str(": ");
            }
            out.push_str(&text);
        }
    }
    out.replace('\n', " ")
}
