//! Fuzz target: any bytes as a serial stream into the decoders of all three serial protocols
//! (robot telemetry, vision poses, host setpoints). Never a panic; every accepted frame is
//! exactly the bytes of a valid frame, chunking changes nothing, the decoder is back in sync
//! after the input, and accepted frames convert to finite values (`serial::fuzzing::frames`
//! has the properties).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = serial::fuzzing::frames(data);
});
