//! The link's pre-shared key: generation, the key file (64 hex digits, mode 0600) and the
//! [`Keys`] handle the wire codec encrypts and authenticates with.
//!
//! Only the operator PC and the robot PC hold the key file. This module refuses key files that
//! other users could read or write, and names the problem in every error. It must never print,
//! log or format key material: [`Keys`]'s `Debug` shows only the key's fingerprint.

use chacha20poly1305::aead::AeadInPlace;
use chacha20poly1305::{KeyInit, XChaCha20Poly1305, XNonce};
use std::fmt;
use std::fs::{self, OpenOptions};
use std::io::Write;
use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Length of the pre-shared key (bytes).
pub const KEY_LEN: usize = 32;

/// Length of a key's fingerprint (bytes).
pub const FINGERPRINT_LEN: usize = 8;

/// The nonce used only to compute the fingerprint. Its first byte, 0xFF, is never a direction
/// code on the wire (1 or 2), so the fingerprint can never equal a tag of real traffic.
const FINGERPRINT_NONCE: [u8; 24] = [0xFF; 24];
const FINGERPRINT_AAD: &[u8] = b"yonder link key fingerprint v1";

/// The cipher state for one pre-shared key: XChaCha20-Poly1305 (see `docs/wire-protocol.md`).
/// Cheap to clone; cloning copies the expanded key.
#[derive(Clone)]
pub struct Keys {
    pub(crate) cipher: XChaCha20Poly1305,
    fingerprint: [u8; FINGERPRINT_LEN],
}

impl Keys {
    /// The cipher for `key`.
    pub fn from_bytes(key: &[u8; KEY_LEN]) -> Keys {
        let cipher = XChaCha20Poly1305::new(key.into());
        let mut empty = [0u8; 0];
        let mut fingerprint = [0u8; FINGERPRINT_LEN];
        // Encrypting nothing cannot fail (the length limit is 256 GiB); if it ever did, the
        // fingerprint stays zero, which only weakens a display aid, never the link.
        if let Ok(tag) = cipher.encrypt_in_place_detached(
            XNonce::from_slice(&FINGERPRINT_NONCE),
            FINGERPRINT_AAD,
            &mut empty,
        ) {
            fingerprint.copy_from_slice(&tag[..FINGERPRINT_LEN]);
        }
        Keys {
            cipher,
            fingerprint,
        }
    }

    /// A one-way function of the key (the first 8 bytes of a Poly1305 tag under a nonce that
    /// traffic never uses): safe to print, equal on both sites exactly when the keys are.
    pub fn fingerprint(&self) -> [u8; FINGERPRINT_LEN] {
        self.fingerprint
    }

    /// [`Keys::fingerprint`] as 16 lowercase hex digits.
    pub fn fingerprint_hex(&self) -> String {
        to_hex(&self.fingerprint)
    }
}

impl fmt::Debug for Keys {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Keys(fingerprint {})", self.fingerprint_hex())
    }
}

/// Why a key could not be generated, written or loaded. Every message names the file.
#[derive(Debug, Error)]
pub enum KeyFileError {
    /// The operating system's random source failed.
    #[error("cannot draw a random key from the operating system: {0}")]
    Random(getrandom::Error),
    /// `keygen` was asked to write over an existing file without `--force`.
    #[error("{}: already exists; pass --force to replace it", path.display())]
    Exists { path: PathBuf },
    /// The key file could not be created or written.
    #[error("{}: cannot write the key file: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The key file could not be opened or read.
    #[error("{}: cannot read the key file: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The path is not a regular file.
    #[error("{}: is not a regular file", path.display())]
    NotAFile { path: PathBuf },
    /// Group or other users have access to the key file.
    #[error(
        "{}: mode {mode:04o} lets other users read or change the key; \
         run `chmod 600 {}` (the file must not be accessible by group or others)",
        path.display(),
        path.display()
    )]
    Permissions { path: PathBuf, mode: u32 },
    /// The file does not hold exactly 64 hex digits.
    #[error(
        "{}: holds {digits} characters; a key is exactly 64 hex digits (32 bytes) \
         on one line; create one with `yonder keygen --out FILE`",
        path.display()
    )]
    BadLength { path: PathBuf, digits: usize },
    /// A character that is not a hex digit.
    #[error(
        "{}: character {position} is not a hex digit (0-9, a-f); a key is exactly 64 hex \
         digits; create one with `yonder keygen --out FILE`",
        path.display()
    )]
    BadHex { path: PathBuf, position: usize },
    /// The key is all zeros: a placeholder, not a key.
    #[error("{}: the key is all zeros; create a real one with `yonder keygen --out FILE`", path.display())]
    AllZero { path: PathBuf },
}

/// A fresh key from the operating system's CSPRNG (`getrandom`).
pub fn generate_key() -> Result<[u8; KEY_LEN], KeyFileError> {
    let mut key = [0u8; KEY_LEN];
    getrandom::fill(&mut key).map_err(KeyFileError::Random)?;
    Ok(key)
}

/// Writes `key` to `path` as 64 lowercase hex digits and a newline, in a file created with
/// mode 0600. Refuses an existing file unless `force`; with `force` the new key is written to
/// a temporary file beside it (also 0600) and renamed over the old one, so a crash never
/// leaves a half-written key.
pub fn write_key_file(path: &Path, key: &[u8; KEY_LEN], force: bool) -> Result<(), KeyFileError> {
    let write_err = |source| KeyFileError::Write {
        path: path.to_path_buf(),
        source,
    };
    let exists = fs::symlink_metadata(path).is_ok();
    if exists && !force {
        return Err(KeyFileError::Exists {
            path: path.to_path_buf(),
        });
    }
    let target = if exists {
        let mut name = path.file_name().unwrap_or_default().to_os_string();
        name.push(format!(".tmp{}", std::process::id()));
        path.with_file_name(name)
    } else {
        path.to_path_buf()
    };
    let mut text = to_hex(key);
    text.push('\n');
    let result = (|| {
        let mut file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&target)?;
        // The creation mode is masked by the umask; make sure it is exactly 0600.
        file.set_permissions(fs::Permissions::from_mode(0o600))?;
        file.write_all(text.as_bytes())?;
        file.sync_all()?;
        if target != path {
            fs::rename(&target, path)?;
        }
        Ok(())
    })();
    if result.is_err() && target != path {
        let _ = fs::remove_file(&target);
    }
    result.map_err(write_err)
}

/// Reads a key file written by [`write_key_file`] (or by hand: 64 hex digits, either case,
/// surrounding whitespace ignored). Refuses files that group or others can access, files that
/// are not regular files, malformed contents and the all-zero key.
pub fn load_key_file(path: &Path) -> Result<Keys, KeyFileError> {
    let p = || path.to_path_buf();
    let meta = fs::metadata(path).map_err(|source| KeyFileError::Read { path: p(), source })?;
    if !meta.is_file() {
        return Err(KeyFileError::NotAFile { path: p() });
    }
    let mode = meta.permissions().mode() & 0o7777;
    if mode & 0o077 != 0 {
        return Err(KeyFileError::Permissions { path: p(), mode });
    }
    let text = fs::read(path).map_err(|source| KeyFileError::Read { path: p(), source })?;
    let key = parse_key(&text).map_err(|e| match e {
        ParseKeyError::Length(digits) => KeyFileError::BadLength { path: p(), digits },
        ParseKeyError::Hex(position) => KeyFileError::BadHex {
            path: p(),
            position,
        },
        ParseKeyError::AllZero => KeyFileError::AllZero { path: p() },
    })?;
    Ok(Keys::from_bytes(&key))
}

/// Why key text is malformed (positions count from 1, after leading whitespace).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ParseKeyError {
    Length(usize),
    Hex(usize),
    AllZero,
}

fn parse_key(text: &[u8]) -> Result<[u8; KEY_LEN], ParseKeyError> {
    let trimmed = text.trim_ascii();
    // A stray character is reported by position, never echoed: it may be next to key material.
    if let Some(i) = trimmed.iter().position(|c| hex_value(*c).is_none()) {
        return Err(ParseKeyError::Hex(i + 1));
    }
    if trimmed.len() != 2 * KEY_LEN {
        return Err(ParseKeyError::Length(trimmed.len()));
    }
    let mut key = [0u8; KEY_LEN];
    for (k, pair) in key.iter_mut().zip(trimmed.chunks_exact(2)) {
        let hi = hex_value(pair[0]).unwrap_or(0);
        let lo = hex_value(pair[1]).unwrap_or(0);
        *k = (hi << 4) | lo;
    }
    if key.iter().all(|b| *b == 0) {
        return Err(ParseKeyError::AllZero);
    }
    Ok(key)
}

fn hex_value(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        b'A'..=b'F' => Some(c - b'A' + 10),
        _ => None,
    }
}

/// Lowercase hex of `bytes`.
pub fn to_hex(bytes: &[u8]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut s = String::with_capacity(2 * bytes.len());
    for b in bytes {
        s.push(char::from(DIGITS[usize::from(b >> 4)]));
        s.push(char::from(DIGITS[usize::from(b & 0xF)]));
    }
    s
}

/// Bytes of an even-length hex string (either case); `None` if malformed.
pub fn from_hex(text: &str) -> Option<Vec<u8>> {
    let t = text.as_bytes();
    if !t.len().is_multiple_of(2) {
        return None;
    }
    t.chunks_exact(2)
        .map(|p| Some((hex_value(p[0])? << 4) | hex_value(p[1])?))
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU32, Ordering};

    /// A fresh directory under the system temp dir, removed on drop.
    pub(crate) struct TempDir(pub PathBuf);
    impl TempDir {
        pub(crate) fn new(tag: &str) -> TempDir {
            static N: AtomicU32 = AtomicU32::new(0);
            let dir = std::env::temp_dir().join(format!(
                "yonder-{tag}-{}-{}",
                std::process::id(),
                N.fetch_add(1, Ordering::Relaxed)
            ));
            fs::create_dir_all(&dir).unwrap();
            TempDir(dir)
        }
    }
    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = fs::remove_dir_all(&self.0);
        }
    }

    fn mode_of(path: &Path) -> u32 {
        fs::metadata(path).unwrap().permissions().mode() & 0o7777
    }

    #[test]
    fn keygen_writes_hex_file_with_mode_0600_and_loads_back() {
        let dir = TempDir::new("keys");
        let path = dir.0.join("link.key");
        let key = generate_key().unwrap();
        write_key_file(&path, &key, false).unwrap();
        assert_eq!(mode_of(&path), 0o600);
        let text = fs::read_to_string(&path).unwrap();
        assert_eq!(text.len(), 65);
        assert!(text.ends_with('\n'));
        assert_eq!(from_hex(text.trim()).unwrap(), key);
        let loaded = load_key_file(&path).unwrap();
        assert_eq!(loaded.fingerprint(), Keys::from_bytes(&key).fingerprint());
    }

    #[test]
    fn keygen_existing_file_refused_without_force_replaced_with_force() {
        let dir = TempDir::new("keys");
        let path = dir.0.join("link.key");
        let first = generate_key().unwrap();
        let second = generate_key().unwrap();
        assert_ne!(first, second, "two draws of the CSPRNG");
        write_key_file(&path, &first, false).unwrap();
        let e = write_key_file(&path, &second, false).unwrap_err();
        assert!(matches!(e, KeyFileError::Exists { .. }), "{e}");
        assert!(e.to_string().contains("--force"), "{e}");
        assert_eq!(
            from_hex(fs::read_to_string(&path).unwrap().trim()).unwrap(),
            first
        );
        write_key_file(&path, &second, true).unwrap();
        assert_eq!(mode_of(&path), 0o600);
        assert_eq!(
            from_hex(fs::read_to_string(&path).unwrap().trim()).unwrap(),
            second
        );
        // No temporary file is left behind.
        assert_eq!(fs::read_dir(&dir.0).unwrap().count(), 1);
    }

    #[test]
    fn load_world_or_group_readable_key_refused_with_chmod_hint() {
        let dir = TempDir::new("keys");
        let path = dir.0.join("link.key");
        write_key_file(&path, &generate_key().unwrap(), false).unwrap();
        for mode in [0o644, 0o640, 0o604, 0o660] {
            fs::set_permissions(&path, fs::Permissions::from_mode(mode)).unwrap();
            let e = load_key_file(&path).unwrap_err();
            assert!(
                matches!(e, KeyFileError::Permissions { mode: m, .. } if m == mode),
                "{e}"
            );
            let msg = e.to_string();
            assert!(msg.contains("chmod 600"), "{msg}");
            assert!(msg.contains(&format!("{mode:04o}")), "{msg}");
            assert!(msg.contains("link.key"), "{msg}");
        }
        fs::set_permissions(&path, fs::Permissions::from_mode(0o400)).unwrap();
        assert!(
            load_key_file(&path).is_ok(),
            "read-only for the owner is fine"
        );
    }

    fn load_text(text: &[u8]) -> KeyFileError {
        let dir = TempDir::new("keys");
        let path = dir.0.join("bad.key");
        fs::write(&path, text).unwrap();
        fs::set_permissions(&path, fs::Permissions::from_mode(0o600)).unwrap();
        load_key_file(&path).unwrap_err()
    }

    #[test]
    fn load_malformed_key_names_the_problem() {
        let good = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF";
        let short = &good[..62];
        let e = load_text(short.as_bytes());
        assert!(
            matches!(e, KeyFileError::BadLength { digits: 62, .. }),
            "{e}"
        );
        assert!(e.to_string().contains("62 characters"), "{e}");

        let mut long = good.to_string();
        long.push_str("00");
        assert!(matches!(
            load_text(long.as_bytes()),
            KeyFileError::BadLength { digits: 66, .. }
        ));

        let mut bad = good.as_bytes().to_vec();
        bad[9] = b'g';
        let e = load_text(&bad);
        assert!(
            matches!(e, KeyFileError::BadHex { position: 10, .. }),
            "{e}"
        );
        assert!(e.to_string().contains("character 10"), "{e}");
        assert!(
            !e.to_string().contains("0011223344"),
            "no key material: {e}"
        );

        let zeros = "0".repeat(64);
        assert!(matches!(
            load_text(zeros.as_bytes()),
            KeyFileError::AllZero { .. }
        ));
        assert!(matches!(
            load_text(b""),
            KeyFileError::BadLength { digits: 0, .. }
        ));
        // Surrounding whitespace and upper case are fine.
        let dir = TempDir::new("keys");
        let path = dir.0.join("ok.key");
        fs::write(&path, format!("  {good}\r\n\n")).unwrap();
        fs::set_permissions(&path, fs::Permissions::from_mode(0o600)).unwrap();
        assert!(load_key_file(&path).is_ok());
    }

    #[test]
    fn load_missing_or_directory_names_the_path() {
        let dir = TempDir::new("keys");
        let missing = dir.0.join("none.key");
        let e = load_key_file(&missing).unwrap_err();
        assert!(matches!(e, KeyFileError::Read { .. }));
        assert!(e.to_string().contains("none.key"), "{e}");
        assert!(matches!(
            load_key_file(&dir.0).unwrap_err(),
            KeyFileError::NotAFile { .. }
        ));
    }

    #[test]
    fn keys_debug_shows_fingerprint_only() {
        let key = [7u8; KEY_LEN];
        let keys = Keys::from_bytes(&key);
        let dbg = format!("{keys:?}");
        assert!(dbg.contains(&keys.fingerprint_hex()));
        assert!(!dbg.contains("0707070707"), "{dbg}");
        assert_ne!(
            keys.fingerprint(),
            Keys::from_bytes(&[8u8; KEY_LEN]).fingerprint()
        );
    }

    #[test]
    fn hex_round_trip_and_rejects_odd_or_non_hex() {
        assert_eq!(to_hex(&[0x00, 0xAB, 0x7F]), "00ab7f");
        assert_eq!(from_hex("00Ab7f").unwrap(), vec![0x00, 0xAB, 0x7F]);
        assert!(from_hex("abc").is_none());
        assert!(from_hex("zz").is_none());
    }
}
