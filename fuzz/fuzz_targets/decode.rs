//! Fuzz target: any bytes through the link's receive path, as a datagram and as the plaintext
//! of one sealed with the fuzz key. Never a panic; a datagram that decodes is canonical and
//! accepted once (`services::fuzzing::wire_datagram` has the properties). The key is the
//! golden key of the wire tests, so the seeds in `corpus/decode/` (the golden datagrams and
//! their plaintexts) get past the tag.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = services::fuzzing::wire_datagram(data);
});
