//! Fuzz target: any bytes through the link's receive path must never panic, and a datagram
//! that decodes must be canonical (re-encoding its header and message gives the same bytes),
//! which is what an unforgeable format implies. The key is the golden key of the wire tests
//! (bytes 0x00..0x1f), so the seed corpus (`corpus/decode/`, the golden datagrams) is
//! authentic and the fuzzer starts past the tag check.
#![no_main]

use libfuzzer_sys::fuzz_target;
use services::link::wire::{self, Direction, MAX_DATAGRAM_LEN};
use services::link::{Keys, LinkReceiver, ReceiverParams};
use std::net::{Ipv4Addr, SocketAddr};
use std::sync::OnceLock;

fn keys() -> &'static Keys {
    static K: OnceLock<Keys> = OnceLock::new();
    K.get_or_init(|| {
        let mut k = [0u8; 32];
        for (i, b) in k.iter_mut().enumerate() {
            *b = i as u8;
        }
        Keys::from_bytes(&k)
    })
}

fuzz_target!(|data: &[u8]| {
    for dir in [Direction::LocalToRemote, Direction::RemoteToLocal] {
        let _ = wire::peek_header(data, dir);
        if let Ok(d) = wire::decode(data, keys(), dir) {
            let mut out = [0u8; MAX_DATAGRAM_LEN];
            let n = wire::encode(
                &d.msg,
                keys(),
                d.header.direction,
                d.header.session,
                d.header.seq,
                d.header.stamp_ns,
                &mut out,
            )
            .expect("a decoded message re-encodes");
            assert_eq!(&out[..n], data, "decoded datagram is not canonical");
        }
        // The stateful path: feed the same bytes twice; the second must never be accepted.
        let mut rx = LinkReceiver::new(keys().clone(), dir, ReceiverParams::default(), 0);
        let from = SocketAddr::from((Ipv4Addr::LOCALHOST, 9));
        let session_ms = data.get(8..16).map_or(0, |s| {
            u64::from_le_bytes(s.try_into().unwrap_or([0; 8])) >> 16
        });
        let first = rx.receive(data, from, 0, session_ms);
        let second = rx.receive(data, from, 1, session_ms);
        if first.is_ok() {
            assert!(second.is_err(), "the same datagram was accepted twice");
        }
    }
});
