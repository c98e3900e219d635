//! The counter counts: without that, every "allocates nothing" test would prove nothing.

#[global_allocator]
static ALLOCATOR: testkit::CountingAllocator = testkit::CountingAllocator;

#[test]
fn counted_sees_allocations_reallocations_and_their_largest_size() {
    let (v, a) = testkit::measure(|| {
        let mut v = Vec::<u8>::with_capacity(8);
        v.extend_from_slice(&[0; 100]);
        v
    });
    assert_eq!(a.count, 2, "one allocation and one reallocation");
    assert!(a.largest_bytes >= 100, "{a:?}");
    assert!(v.capacity() >= 100);

    let zeroed = testkit::counted(|| vec![0u64; 32]);
    assert_eq!((zeroed.0.len(), zeroed.1), (32, 1));

    let mut v = v;
    v.clear();
    let ((), n) = testkit::counted(|| v.push(1));
    assert_eq!(n, 0);
}

#[test]
fn counters_are_per_thread() {
    use std::sync::Barrier;
    let (start, done) = (Barrier::new(2), Barrier::new(2));
    std::thread::scope(|s| {
        let other = s.spawn(|| {
            start.wait();
            let ((), n) = testkit::counted(|| {
                for _ in 0..100 {
                    drop(std::hint::black_box(vec![1u8; 64]));
                }
            });
            done.wait();
            n
        });
        // This thread only waits while the other allocates 100 times.
        let ((), here) = testkit::counted(|| {
            start.wait();
            done.wait();
        });
        assert_eq!(here, 0, "another thread's allocations were counted here");
        assert_eq!(other.join().unwrap_or(0), 100);
    });
}

#[test]
fn measure_keeps_the_outer_largest_size() {
    let ((), outer) = testkit::measure(|| {
        drop(std::hint::black_box(vec![0u8; 1000]));
        let ((), inner) = testkit::measure(|| drop(std::hint::black_box(vec![0u8; 10])));
        assert_eq!(inner.largest_bytes, 10);
    });
    assert!(outer.largest_bytes >= 1000, "{outer:?}");
}
