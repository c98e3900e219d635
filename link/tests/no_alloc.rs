//! The per-datagram path allocates nothing once a session is up: opening and sealing
//! transport datagrams at both ends, and dropping junk. (A handshake allocates: snow's state;
//! handshakes are rare and bounded by the handshake budget.) A counting global allocator, per
//! thread, proves it.

#![allow(clippy::unwrap_used)]

use link::fuzz::fuzz_key;
use link::wire::{self, Command, INIT_LEN, MAX_DATAGRAM_LEN, Ping};
use link::{
    LinkParams, Message, OperatorEntry, OperatorEvent, OperatorLink, RobotEvent, RobotLink,
};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::net::SocketAddr;

struct Counting;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

fn bump() {
    // `try_with`: allocations during thread teardown must not panic.
    let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
}

// SAFETY: every method forwards to the system allocator with the caller's arguments; the
// counter is a const-initialised thread-local Cell, which itself never allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        bump();
        // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract; forwarded unchanged.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        bump();
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System` through this allocator with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        bump();
        // SAFETY: as for `dealloc`; the caller upholds `realloc`'s contract.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> u64 {
    ALLOCS.with(|c| c.get())
}

#[test]
fn both_ends_open_and_seal_and_drop_junk_without_allocating() {
    let op_key = fuzz_key(0x10);
    let mut robot = RobotLink::new(
        fuzz_key(0x40),
        None,
        &[OperatorEntry {
            name: "alice".into(),
            public_key: op_key.public(),
        }],
        LinkParams::default(),
    )
    .unwrap();
    let mut op = OperatorLink::new(
        op_key,
        fuzz_key(0x40).public(),
        None,
        LinkParams::default(),
        1 << 40,
    )
    .unwrap();
    let from = SocketAddr::from(([127, 0, 0, 1], 4000));
    let mut init = [0u8; INIT_LEN];
    let mut out = [0u8; MAX_DATAGRAM_LEN];
    let mut buf = [0u8; MAX_DATAGRAM_LEN];
    op.poll(0, 1, &mut init).unwrap();
    let RobotEvent::Reply(n) = robot.receive(&init, from, 0, &mut out) else {
        panic!()
    };
    assert!(matches!(
        op.receive(&out[..n], 0),
        OperatorEvent::Established { .. }
    ));
    let n = op
        .seal(&Message::Ping(Ping { t1_ns: 0 }), 1, &mut buf)
        .unwrap();
    let RobotEvent::Message { peer, .. } = robot.receive(&buf[..n], from, 1, &mut out) else {
        panic!()
    };
    let junk = [0x59u8; 88];
    let before = allocations();
    let mut accepted = 0;
    for k in 0..1000u32 {
        // 50 datagrams a second: within the session's own rate limit.
        let t = 10 + i64::from(k) * 20_000_000;
        let cmd = Message::Command(Command {
            index: k,
            after_stop: 0,
            epoch: 1,
            v_cm_s: 10.0,
            omega_rad_s: 0.0,
            issue_ns: t,
        });
        let n = op.seal(&cmd, t, &mut buf).unwrap();
        accepted += usize::from(matches!(
            robot.receive(&buf[..n], from, t, &mut out),
            RobotEvent::Message { .. }
        ));
        let _ = robot.receive(&junk, from, t, &mut out);
        let (m, _) = robot
            .seal_to(peer, &Message::Ping(Ping { t1_ns: t }), t, &mut out)
            .unwrap();
        accepted += usize::from(matches!(
            op.receive(&out[..m], t),
            OperatorEvent::Message(_)
        ));
        let _ = wire::peek_transport(&junk, link::Direction::LocalToRemote);
    }
    let after = allocations();
    assert_eq!(accepted, 2000);
    assert_eq!(after - before, 0, "the per-datagram path allocated");
}
