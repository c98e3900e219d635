//! Fuzz target: any bytes as a stack configuration, as `yonder config check` reads it, with the
//! files it names (maps, key file) appended after `#@file NAME` lines. Never a panic; a valid
//! configuration prints and re-validates to itself and builds what the services build; a
//! rejected one names a line, a key or the field (`services::fuzzing::stack_config`).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = services::fuzzing::stack_config(data);
});
