//! Fuzz target: any bytes as a scenario file, with the maps and delay traces it names appended
//! after `#@file NAME` lines. Never a panic; a valid scenario re-serialises to itself and
//! builds what the simulation builds; a rejected one names a line, a key or the field
//! (`services::fuzzing::scenario`).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = services::fuzzing::scenario(data);
});
