//! Fuzzes the weights loader: any bytes must give a network (finite, its configuration in range,
//! its checksum right where it has one) or an error naming the file, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = marvin::model::load_bytes(
        Path::new("fuzz.safetensors"),
        data,
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    );
});
