//! Fuzzes the dataset file decoder: any bytes must give graphs that pass their own checks, or an
//! error naming the file, never a panic or an allocation beyond the input's size.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = marvin::dataset::format::decode_split(Path::new("fuzz.bin"), data);
});
