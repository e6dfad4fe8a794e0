//! Fuzzes the `maxspeed` tag parser: any value must give a speed that is positive and finite, or
//! nothing, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Some(marvin::graph::road::MaxSpeed::Kmh(v)) =
            marvin::graph::road::parse_maxspeed(Some(text))
        {
            assert!(v.is_finite() && v > 0.0, "{text:?} -> {v}");
        }
    }
});
