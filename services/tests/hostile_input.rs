//! Hostile input through the checks of the fuzz targets (`services::fuzzing`): for each
//! target, every committed seed in `fuzz/corpus/<target>/` (`serial/fuzz/corpus/` for the
//! serial protocols), then a fixed number of mutations of them from a seeded mutator (bit
//! flips, byte and chunk insertion, deletion, truncation, splicing two inputs, repeated
//! chunks, interesting bytes and tokens, line edits), so the same inputs run every time. No
//! input may panic; the checks assert each parser's properties and panic when one fails.
//!
//! A failing input is reported with its target and hex, and written to
//! `$TMPDIR/yonder-hostile-input/<target>-<n>`: copy it into the corpus once fixed. Seeds
//! named `valid-*` or `golden-*` must be accepted and `bad-*` refused, so a seed that stops
//! exercising what it was made for fails the test too.

use services::fuzzing::{self, Verdict};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

/// Mutated inputs per target, chosen so that the file takes about 30 s in a debug build on
/// the 2-core build machine (a datagram costs about 0.4 ms in both modes, a serial stream
/// 0.15 ms, a config 0.2 ms, a scenario 2 ms on average, most of it the short simulation of
/// the ones that load). `YONDER_HOSTILE_SCALE=N` multiplies them for a longer soak (e.g.
/// `YONDER_HOSTILE_SCALE=20 cargo test --release -p yonder --test hostile_input`).
const MUTATIONS_DECODE: usize = 40_000;
/// A handshake input costs about twenty X25519 operations (a fresh robot and operator each
/// time, a genuine initiation answered twice): about 1.5 ms.
const MUTATIONS_HANDSHAKE: usize = 4_000;
const MUTATIONS_SERIAL: usize = 50_000;
const MUTATIONS_CONFIG: usize = 40_000;
const MUTATIONS_SCENARIO: usize = 10_000;

/// Mutants that were accepted join the pool they are drawn from, up to this many, so later
/// mutations start from inputs that got past the parser.
const POOL_EXTRA_MAX: usize = 512;
/// Longest input the mutator makes.
const MAX_INPUT_LEN: usize = 8192;
/// Failing inputs reported per target before giving up on it.
const MAX_FAILURES: usize = 5;

fn scaled(n: usize) -> usize {
    let scale = std::env::var("YONDER_HOSTILE_SCALE").map_or(1, |s| {
        s.parse()
            .unwrap_or_else(|_| panic!("YONDER_HOSTILE_SCALE={s:?}: must be a whole number"))
    });
    n * scale
}

/// splitmix64: small, seedable, the same on every machine.
#[derive(Debug)]
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in `0..n` (`n > 0`).
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    fn byte(&mut self) -> u8 {
        self.next() as u8
    }
}

/// Byte strings worth inserting for one target: delimiters, type codes, boundary values,
/// TOML punctuation and numbers that sit on or beyond validation limits.
fn dictionary(target: &str) -> Vec<Vec<u8>> {
    let mut d: Vec<Vec<u8>> = [0x00u8, 0xFF, 0x7F, 0x80, 0x01, 0xFE]
        .iter()
        .map(|b| vec![*b])
        .collect();
    d.extend([
        vec![0xFF; 4],
        vec![0x00; 4],
        vec![0x7F, 0xFF, 0xFF, 0xFF],
        vec![0x80, 0, 0, 0],
        0.0f64.to_le_bytes().to_vec(),
        f64::NAN.to_le_bytes().to_vec(),
        f64::INFINITY.to_le_bytes().to_vec(),
        f64::MAX.to_le_bytes().to_vec(),
        (-1i64).to_le_bytes().to_vec(),
        i64::MAX.to_le_bytes().to_vec(),
    ]);
    match target {
        "decode" | "handshake" => {
            d.extend([
                b"YL".to_vec(),
                vec![1],
                vec![2],
                vec![3],
                vec![4],
                vec![7],
                vec![8],
            ]);
        }
        "serial_frames" => {
            // Type bytes of all three protocols, another version's, COBS code bytes.
            for t in [0x11u8, 0x12, 0x13, 0x18, 0x1A, 0x21, 0x1F, 0x02, 0x06, 0x26] {
                d.push(vec![t]);
            }
            d.push(vec![0x00, 0x00]);
            d.push(31_417i16.to_be_bytes().to_vec());
            d.push(0x4000_0000i32.to_be_bytes().to_vec());
            d.push(vec![101]);
        }
        _ => {
            for t in [
                "=",
                "[",
                "]",
                "[[",
                "]]",
                "\"",
                "'",
                "{",
                "}",
                ",",
                ".",
                "#",
                "\n",
                " = ",
                "\"\"",
                "0",
                "-1",
                "1e308",
                "-1e308",
                "inf",
                "-inf",
                "nan",
                "0.0",
                "1e-9",
                "4294967296",
                "18446744073709551615",
                "9223372036854775807",
                "true",
                "[]",
                "{}",
                "1979-05-27",
                "\"../maps/room.toml\"",
                "#@file ",
                "\u{0}",
                "é",
            ] {
                d.push(t.as_bytes().to_vec());
            }
        }
    }
    d
}

/// One random edit of `input`; `other` is another pool entry for splicing.
fn mutate_once(rng: &mut Rng, input: &mut Vec<u8>, other: &[u8], dict: &[Vec<u8>], text: bool) {
    let len = input.len();
    let at = |rng: &mut Rng, n: usize| rng.below(n + 1);
    match rng.below(if text { 13 } else { 10 }) {
        0 if len > 0 => {
            let i = rng.below(len);
            input[i] ^= 1 << rng.below(8);
        }
        1 if len > 0 => {
            let i = rng.below(len);
            input[i] = rng.byte();
        }
        2 => {
            let i = at(rng, len);
            let n = 1 + rng.below(8);
            let bytes: Vec<u8> = (0..n).map(|_| rng.byte()).collect();
            input.splice(i..i, bytes);
        }
        3 if len > 0 => {
            let i = rng.below(len);
            let n = 1 + rng.below((len - i).min(16));
            input.drain(i..i + n);
        }
        4 if len > 0 => input.truncate(rng.below(len)),
        5 => {
            // Splice: a prefix of this input, a suffix of the other.
            let i = at(rng, len);
            let j = at(rng, other.len());
            input.truncate(i);
            input.extend_from_slice(&other[j..]);
        }
        6 if len > 0 => {
            // Repeat a chunk in place, up to 4 times.
            let i = rng.below(len);
            let n = 1 + rng.below((len - i).min(64));
            let chunk = input[i..i + n].to_vec();
            for _ in 0..1 + rng.below(4) {
                input.splice(i..i, chunk.iter().copied());
            }
        }
        7 => {
            let word = &dict[rng.below(dict.len())];
            let i = at(rng, len);
            input.splice(i..i, word.iter().copied());
        }
        8 if len > 0 => {
            let word = &dict[rng.below(dict.len())];
            let i = rng.below(len);
            let end = (i + word.len()).min(len);
            input.splice(i..end, word.iter().copied());
        }
        9 if len > 1 => {
            // Copy a chunk over another place.
            let i = rng.below(len);
            let j = rng.below(len);
            let n = 1 + rng.below((len - i.max(j)).min(32));
            let chunk = input[i..i + n].to_vec();
            input[j..j + n].copy_from_slice(&chunk);
        }
        10 => {
            // Replace a number (or a word) with a dictionary token.
            if let Some((s, e)) = token_at(input, rng.below(len.max(1))) {
                let word = &dict[rng.below(dict.len())];
                input.splice(s..e, word.iter().copied());
            }
        }
        11 => {
            // Delete, duplicate or move a line.
            let lines = line_starts(input);
            let k = rng.below(lines.len());
            let (s, e) = (lines[k], lines.get(k + 1).copied().unwrap_or(len));
            let line = input[s..e].to_vec();
            match rng.below(3) {
                0 => {
                    input.drain(s..e);
                }
                1 => {
                    input.splice(s..s, line);
                }
                _ => {
                    input.drain(s..e);
                    let to = lines[rng.below(lines.len())].min(input.len());
                    input.splice(to..to, line);
                }
            }
        }
        12 => {
            // A line of the other input, inserted at a line start.
            let from = line_starts(other);
            let k = rng.below(from.len());
            let (s, e) = (from[k], from.get(k + 1).copied().unwrap_or(other.len()));
            let lines = line_starts(input);
            let to = lines[rng.below(lines.len())];
            input.splice(to..to, other[s..e].iter().copied());
        }
        _ => {
            let i = at(rng, len);
            input.insert(i, dict[rng.below(dict.len())][0]);
        }
    }
    input.truncate(MAX_INPUT_LEN);
}

/// The run of number or identifier characters around `i`, if any.
fn token_at(input: &[u8], i: usize) -> Option<(usize, usize)> {
    let word = |b: u8| b.is_ascii_alphanumeric() || b"+-._".contains(&b);
    if input.get(i).is_none_or(|&b| !word(b)) {
        return None;
    }
    let s = input[..i]
        .iter()
        .rposition(|&b| !word(b))
        .map_or(0, |p| p + 1);
    let e = input[i..]
        .iter()
        .position(|&b| !word(b))
        .map_or(input.len(), |p| i + p);
    Some((s, e))
}

/// Byte offsets where lines start (always at least `[0]`).
fn line_starts(input: &[u8]) -> Vec<usize> {
    let mut v = vec![0];
    v.extend(
        input
            .iter()
            .enumerate()
            .filter(|&(i, &b)| b == b'\n' && i + 1 < input.len())
            .map(|(i, _)| i + 1),
    );
    v
}

/// `fuzz/corpus/<target>/`; the serial protocols' target lives with its crate, in
/// `serial/fuzz/corpus/`.
fn corpus_dir(target: &str) -> PathBuf {
    let fuzz = if target == "serial_frames" {
        "../serial/fuzz"
    } else {
        "../fuzz"
    };
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(fuzz)
        .join("corpus")
        .join(target)
}

/// The committed seeds of `target`, sorted by name.
fn corpus(target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = corpus_dir(target);
    let mut seeds: Vec<(String, Vec<u8>)> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| {
            let path = entry.expect("corpus entry").path();
            let name = path
                .file_name()
                .expect("file name")
                .to_string_lossy()
                .into_owned();
            (name, std::fs::read(&path).expect("corpus file"))
        })
        .collect();
    seeds.sort();
    assert!(!seeds.is_empty(), "{}: no seeds", dir.display());
    seeds
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[derive(Debug, Default)]
struct Counts {
    inputs: usize,
    accepted: usize,
    rejected: usize,
    failures: Vec<String>,
}

/// Runs `check` on one input; a panic is recorded with the input, written to a file.
fn run_one(target: &str, check: fn(&[u8]) -> Verdict, input: &[u8], c: &mut Counts) -> bool {
    c.inputs += 1;
    match catch_unwind(AssertUnwindSafe(|| check(input))) {
        Ok(Verdict::Accepted) => {
            c.accepted += 1;
            true
        }
        Ok(Verdict::Rejected) => {
            c.rejected += 1;
            false
        }
        Err(panic) => {
            let why = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_owned()))
                .unwrap_or_default();
            let dir = std::env::temp_dir().join("yonder-hostile-input");
            let file = dir.join(format!("{target}-{}", c.failures.len()));
            let saved = std::fs::create_dir_all(&dir)
                .and_then(|()| std::fs::write(&file, input))
                .map_or_else(
                    |e| format!("not saved: {e}"),
                    |()| file.display().to_string(),
                );
            c.failures.push(format!(
                "{target}: panic `{why}` on input #{} ({} bytes, saved to {saved}): {}",
                c.inputs,
                input.len(),
                hex(input)
            ));
            false
        }
    }
}

/// The corpus of `target`, then `mutations` mutants of it; panics listing every failure.
fn hostile(target: &str, check: fn(&[u8]) -> Verdict, mutations: usize, text: bool) {
    let seeds = corpus(target);
    let mut c = Counts::default();
    let mut misjudged = Vec::new();
    for (name, bytes) in &seeds {
        let accepted = run_one(target, check, bytes, &mut c);
        let expect = if name.starts_with("valid-") || name.starts_with("golden-") {
            Some(true)
        } else if name.starts_with("bad-") {
            Some(false)
        } else {
            None
        };
        if expect.is_some_and(|e| e != accepted) {
            misjudged.push(format!("{name}: accepted = {accepted}"));
        }
    }
    let dict = dictionary(target);
    let mut pool: Vec<Vec<u8>> = seeds.iter().map(|(_, b)| b.clone()).collect();
    let base = pool.len();
    let mut extra = 0;
    // One seed per target name, so the targets' sequences do not depend on each other.
    let mut rng = Rng(target
        .bytes()
        .fold(0x5EED_F00D, |h, b| h.rotate_left(5) ^ u64::from(b)));
    for _ in 0..scaled(mutations) {
        if c.failures.len() >= MAX_FAILURES {
            break;
        }
        let mut input = pool[rng.below(pool.len())].clone();
        let other = pool[rng.below(pool.len())].clone();
        for _ in 0..1 + rng.below(4) {
            mutate_once(&mut rng, &mut input, &other, &dict, text);
        }
        if run_one(target, check, &input, &mut c) {
            // Accepted mutants seed later mutations (replacing the oldest once full).
            if pool.len() < base + POOL_EXTRA_MAX {
                pool.push(input);
            } else {
                pool[base + extra % POOL_EXTRA_MAX] = input;
            }
            extra += 1;
        }
    }
    println!(
        "{target}: {} inputs ({} seeds + {} mutants), {} accepted, {} rejected, {} panics",
        c.inputs,
        seeds.len(),
        c.inputs - seeds.len(),
        c.accepted,
        c.rejected,
        c.failures.len()
    );
    assert!(
        c.failures.is_empty(),
        "{} failing inputs:\n{}",
        c.failures.len(),
        c.failures.join("\n")
    );
    assert!(
        misjudged.is_empty(),
        "seeds no longer judged as their names say:\n{}",
        misjudged.join("\n")
    );
    assert!(c.accepted > 0 && c.rejected > 0, "one-sided run: {c:?}");
}

#[test]
fn decode_hostile_datagrams_never_panic() {
    hostile("decode", fuzzing::wire_datagram, MUTATIONS_DECODE, false);
}

#[test]
fn handshake_hostile_datagrams_never_panic() {
    hostile(
        "handshake",
        fuzzing::handshake_datagram,
        MUTATIONS_HANDSHAKE,
        false,
    );
}

#[test]
fn serial_frames_hostile_streams_never_panic() {
    hostile(
        "serial_frames",
        fuzzing::serial_frames,
        MUTATIONS_SERIAL,
        false,
    );
}

#[test]
fn stack_config_hostile_files_never_panic() {
    hostile(
        "stack_config",
        fuzzing::stack_config,
        MUTATIONS_CONFIG,
        true,
    );
}

#[test]
fn scenario_hostile_files_never_panic() {
    hostile("scenario", fuzzing::scenario, MUTATIONS_SCENARIO, true);
}

#[test]
fn mutator_is_deterministic_and_bounded() {
    let dict = dictionary("scenario");
    let run = || {
        let mut rng = Rng(42);
        let mut out = Vec::new();
        let mut input = b"a = 1\nb = [2, 3]\n".to_vec();
        for _ in 0..2000 {
            mutate_once(&mut rng, &mut input, b"[x]\ny = 'z'\n", &dict, true);
            assert!(input.len() <= MAX_INPUT_LEN);
            out.push(input.clone());
        }
        out
    };
    let a = run();
    assert_eq!(a, run());
    // It does change things: most steps give a new input.
    let changed = a.windows(2).filter(|w| w[0] != w[1]).count();
    assert!(
        changed > 1500,
        "only {changed} of 2000 mutations changed the input"
    );
}
