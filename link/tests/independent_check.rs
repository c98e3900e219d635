//! The golden vectors (the handshake and one transport datagram of each kind) agree with an
//! independent implementation: `docs/wire-protocol-check.py`, Noise IKpsk2 written from its
//! specification in Python (hashlib's BLAKE2s, the `cryptography` package's X25519 and
//! ChaCha20-Poly1305). `.ci/run` installs Python's `cryptography` with pip.

#![allow(clippy::unwrap_used)]

#[test]
fn the_golden_vectors_agree_with_the_python_implementation() {
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/wire-protocol-check.py");
    let out = std::process::Command::new("python3")
        .arg(&script)
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "python3 {}: {e} (install python3 and python3-cryptography)",
                script.display()
            )
        });
    let text = String::from_utf8_lossy(&out.stdout);
    println!("{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(
        out.status.success(),
        "the independent check disagrees:\n{text}"
    );
    assert!(text.contains("all golden vectors agree"), "{text}");
    assert_eq!(
        text.matches("agree").count(),
        5,
        "four handshake values and the summary: {text}"
    );
    assert_eq!(
        text.lines().filter(|l| l.starts_with("transport ")).count(),
        7,
        "{text}"
    );
}
