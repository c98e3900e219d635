//! Fuzz target: any bytes as a handshake datagram at the robot's end and at an operator's end
//! with an initiation in flight, and folded into a genuine initiation (its payload, then XORed
//! over it). Never a panic; nothing but an authentic transport datagram is ever a message, no
//! datagram with a wrong mac1 is answered, a repeat gets the same answer
//! (`link::fuzz::handshake` has the properties). Depends on the `link` crate only.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = link::fuzz::handshake(data);
});
