//! Fuzzes the scenario reader: any text must give a checked scenario or an error naming the
//! file, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(s) = marvin::scenario::Scenario::parse(text, Path::new("fuzz.toml")) {
            // What a parsed scenario promises: its numbers are in range.
            assert!(s.fleet.size >= 1);
            assert!(s.pass_dist().is_ok());
            assert!(s.traffic.step_s > 0.0 && s.traffic.max_time_s > 0.0);
        }
    }
});
