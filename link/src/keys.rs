//! The link's keys: a static X25519 key pair per party (the robot, each operator), the
//! optional pre-shared key, their files, and fingerprints.
//!
//! Files: a private key or a pre-shared key is 64 hex digits on one line in a file of mode
//! 0600 (`yonder keygen` writes it, and the public key beside it as `FILE.pub`). Every file is
//! read through [`read_regular_file`]: opened without blocking, refused unless it is a regular
//! file (a directory, a FIFO or `/dev/zero` is named as such), bounded in size, and, for
//! secrets, refused when group or others may access it. Every error names the file and says
//! what to do.
//!
//! Nothing here may ever print, log or format secret key material: [`SecretKey`] and [`Psk`]
//! show only what they are in `Debug`, and parse errors report a position, never a character.

use snow::params::DHChoice;
use snow::resolvers::{CryptoResolver, DefaultResolver};
use std::fmt;
use std::fs::{self, File, OpenOptions};
use std::io::{Read, Write};
use std::os::unix::fs::{FileTypeExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Length of every key (bytes).
pub const KEY_LEN: usize = 32;
/// Length of a public key's fingerprint (bytes).
pub const FINGERPRINT_LEN: usize = 8;
/// The largest key file read (bytes): a key is 64 digits; whitespace and a comment fit.
pub const KEY_FILE_MAX_LEN: u64 = 4096;

const FINGERPRINT_LABEL: &[u8] = b"yonder-link fingerprint v2";

/// A party's public key (X25519, 32 bytes). Public: safe to print and to put in a config.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct PublicKey(pub [u8; KEY_LEN]);

impl PublicKey {
    /// Parses 64 hex digits (either case, surrounding whitespace ignored).
    pub fn parse(text: &str) -> Result<PublicKey, KeyTextError> {
        parse_key(text.as_bytes()).map(PublicKey)
    }

    /// The fingerprint: the first 8 bytes of BLAKE2s("yonder-link fingerprint v2" ‖ key), to
    /// compare on both PCs at a glance.
    pub fn fingerprint(&self) -> Fingerprint {
        use blake2::Digest;
        let mut h = blake2::Blake2s256::new();
        h.update(FINGERPRINT_LABEL);
        h.update(self.0);
        let out = h.finalize();
        let mut f = [0u8; FINGERPRINT_LEN];
        f.copy_from_slice(&out[..FINGERPRINT_LEN]);
        Fingerprint(f)
    }

    pub fn to_hex(&self) -> String {
        to_hex(&self.0)
    }
}

impl fmt::Display for PublicKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.to_hex())
    }
}

impl fmt::Debug for PublicKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "PublicKey({})", self.fingerprint())
    }
}

/// A public key's fingerprint, shown as 16 hex digits.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Fingerprint(pub [u8; FINGERPRINT_LEN]);

impl fmt::Display for Fingerprint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&to_hex(&self.0))
    }
}

impl fmt::Debug for Fingerprint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Fingerprint({self})")
    }
}

/// A party's static private key. Zeroed when dropped; never shown.
#[derive(Clone, PartialEq, Eq)]
pub struct SecretKey([u8; KEY_LEN]);

impl SecretKey {
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> SecretKey {
        SecretKey(bytes)
    }

    /// The raw bytes, for the Noise handshake only.
    pub(crate) fn bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }

    /// The public key of this private key (X25519 of the clamped scalar and the base point).
    pub fn public(&self) -> PublicKey {
        let mut dh = DefaultResolver
            .resolve_dh(&DHChoice::Curve25519)
            .expect("the default resolver has X25519");
        dh.set(&self.0);
        let mut p = [0u8; KEY_LEN];
        p.copy_from_slice(dh.pubkey());
        PublicKey(p)
    }
}

impl Drop for SecretKey {
    fn drop(&mut self) {
        self.0.fill(0);
        std::hint::black_box(&self.0);
    }
}

impl fmt::Debug for SecretKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("SecretKey(..)")
    }
}

/// The optional pre-shared key (Noise's `psk2`, as WireGuard's): a second, symmetric secret
/// both sides must hold. Zeroed when dropped; never shown.
#[derive(Clone, PartialEq, Eq)]
pub struct Psk([u8; KEY_LEN]);

impl Psk {
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> Psk {
        Psk(bytes)
    }

    pub(crate) fn bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }
}

impl Drop for Psk {
    fn drop(&mut self) {
        self.0.fill(0);
        std::hint::black_box(&self.0);
    }
}

impl fmt::Debug for Psk {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Psk(..)")
    }
}

/// A fresh key pair from the operating system's CSPRNG.
pub fn generate_keypair() -> Result<(SecretKey, PublicKey), KeyFileError> {
    let secret = SecretKey(random_bytes()?);
    let public = secret.public();
    Ok((secret, public))
}

/// A fresh pre-shared key from the operating system's CSPRNG.
pub fn generate_psk() -> Result<Psk, KeyFileError> {
    Ok(Psk(random_bytes()?))
}

fn random_bytes() -> Result<[u8; KEY_LEN], KeyFileError> {
    let mut rng = DefaultResolver.resolve_rng().ok_or(KeyFileError::Random)?;
    let mut b = [0u8; KEY_LEN];
    rng.try_fill_bytes(&mut b)
        .map_err(|_| KeyFileError::Random)?;
    Ok(b)
}

/// Why a file could not be read by [`read_regular_file`].
#[derive(Debug, Error)]
pub enum FileError {
    /// It could not be opened or read.
    #[error("{}: cannot read it: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    /// It is not a regular file.
    #[error("{}: is {what}, not a regular file; name the file itself", path.display())]
    NotAFile { path: PathBuf, what: &'static str },
    /// It is larger than the reader accepts.
    #[error("{}: is larger than {max} bytes; this is not the file meant", path.display())]
    TooLarge { path: PathBuf, max: u64 },
}

/// What kind of non-regular file `t` is, for messages.
fn file_kind(t: fs::FileType) -> &'static str {
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a FIFO (named pipe)"
    } else if t.is_char_device() {
        "a character device (such as /dev/zero)"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    }
}

/// Reads the regular file at `path`, at most `max_len` bytes, with its mode bits. Opened
/// non-blocking (a FIFO cannot stall the caller) and checked on the open descriptor, so the
/// checks and the read concern the same file.
pub fn read_regular_file(path: &Path, max_len: u64) -> Result<(Vec<u8>, u32), FileError> {
    let p = || path.to_path_buf();
    let file: File = OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY | libc::O_CLOEXEC)
        .open(path)
        .map_err(|source| FileError::Read { path: p(), source })?;
    let meta = file
        .metadata()
        .map_err(|source| FileError::Read { path: p(), source })?;
    if !meta.is_file() {
        return Err(FileError::NotAFile {
            path: p(),
            what: file_kind(meta.file_type()),
        });
    }
    if meta.len() > max_len {
        return Err(FileError::TooLarge {
            path: p(),
            max: max_len,
        });
    }
    let mut bytes = Vec::with_capacity(usize::try_from(meta.len()).unwrap_or(0));
    file.take(max_len + 1)
        .read_to_end(&mut bytes)
        .map_err(|source| FileError::Read { path: p(), source })?;
    if bytes.len() as u64 > max_len {
        return Err(FileError::TooLarge {
            path: p(),
            max: max_len,
        });
    }
    Ok((bytes, meta.permissions().mode() & 0o7777))
}

/// Why key text is malformed (positions count from 1, after leading whitespace).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum KeyTextError {
    /// Not exactly 64 hex digits.
    #[error("holds {0} characters; a key is exactly 64 hex digits (32 bytes)")]
    Length(usize),
    /// A character that is not a hex digit (reported by position, never echoed).
    #[error(
        "character {0} is not a hex digit (0-9, a-f or A-F); a key is exactly 64 hex digits"
    )]
    Hex(usize),
    /// A space or a line break inside the text: two keys, or a key split over lines.
    #[error(
        "character {0} is a space or a line break: a key file holds one key, 64 hex digits on \
         one line"
    )]
    Whitespace(usize),
    /// All zeros: a placeholder, not a key.
    #[error("the key is all zeros: a placeholder, not a key")]
    AllZero,
}

/// Why a key could not be generated, written or loaded. Every message names the file.
#[derive(Debug, Error)]
pub enum KeyFileError {
    /// The operating system's random source failed.
    #[error("cannot draw a random key from the operating system")]
    Random,
    /// `keygen` was asked to write over an existing file without `--force`.
    #[error("{}: already exists; pass --force to replace it", path.display())]
    Exists { path: PathBuf },
    /// The key file could not be created or written.
    #[error("{}: cannot write the key file: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The file could not be read, or is not a regular file of a sensible size.
    #[error(transparent)]
    File(#[from] FileError),
    /// Group or other users have access to a secret.
    #[error(
        "{}: mode {mode:04o} lets other users read or change the key; \
         run `chmod 600 {}` (the file must not be accessible by group or others)",
        path.display(),
        path.display()
    )]
    Permissions { path: PathBuf, mode: u32 },
    /// The contents are not a key.
    #[error("{}: {error}; create one with `yonder keygen --out FILE`", path.display())]
    Malformed { path: PathBuf, error: KeyTextError },
}

/// Reads a private key file written by [`write_secret_file`] (or by hand: 64 hex digits,
/// either case, surrounding whitespace ignored). Refuses files that group or others can
/// access, files that are not regular, oversized or malformed files and the all-zero key.
pub fn load_secret_key(path: &Path) -> Result<SecretKey, KeyFileError> {
    load_secret(path).map(SecretKey)
}

/// Reads a pre-shared key file, with the checks of [`load_secret_key`].
pub fn load_psk(path: &Path) -> Result<Psk, KeyFileError> {
    load_secret(path).map(Psk)
}

fn load_secret(path: &Path) -> Result<[u8; KEY_LEN], KeyFileError> {
    let (text, mode) = read_regular_file(path, KEY_FILE_MAX_LEN)?;
    if mode & 0o077 != 0 {
        return Err(KeyFileError::Permissions {
            path: path.to_path_buf(),
            mode,
        });
    }
    parse_key(&text).map_err(|error| KeyFileError::Malformed {
        path: path.to_path_buf(),
        error,
    })
}

/// Reads a public key file (`FILE.pub` of `yonder keygen`); any mode.
pub fn load_public_key(path: &Path) -> Result<PublicKey, KeyFileError> {
    let (text, _) = read_regular_file(path, KEY_FILE_MAX_LEN)?;
    parse_key(&text)
        .map(PublicKey)
        .map_err(|error| KeyFileError::Malformed {
            path: path.to_path_buf(),
            error,
        })
}

/// Writes a secret (`key`) to `path` as 64 lowercase hex digits and a newline, in a file
/// created with mode 0600. Refuses an existing file unless `force`; with `force` the new key
/// is written to a temporary file beside it (also 0600) and renamed over the old one, so a
/// crash never leaves a half-written key.
pub fn write_secret_file(path: &Path, key: &SecretKey, force: bool) -> Result<(), KeyFileError> {
    write_key_text(path, &key.0, 0o600, force)
}

/// [`write_secret_file`] for a pre-shared key.
pub fn write_psk_file(path: &Path, key: &Psk, force: bool) -> Result<(), KeyFileError> {
    write_key_text(path, &key.0, 0o600, force)
}

/// Writes a public key to `path` (mode 0644), with the rules of [`write_secret_file`].
pub fn write_public_file(path: &Path, key: &PublicKey, force: bool) -> Result<(), KeyFileError> {
    write_key_text(path, &key.0, 0o644, force)
}

fn write_key_text(
    path: &Path,
    key: &[u8; KEY_LEN],
    mode: u32,
    force: bool,
) -> Result<(), KeyFileError> {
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
            .mode(mode)
            .open(&target)?;
        // The creation mode is masked by the umask; make sure it is exactly `mode`.
        file.set_permissions(fs::Permissions::from_mode(mode))?;
        file.write_all(text.as_bytes())?;
        file.sync_all()?;
        if target != path {
            fs::rename(&target, path)?;
        }
        Ok(())
    })();
    text.replace_range(.., &"0".repeat(text.len()));
    if result.is_err() && target != path {
        let _ = fs::remove_file(&target);
    }
    result.map_err(write_err)
}

fn parse_key(text: &[u8]) -> Result<[u8; KEY_LEN], KeyTextError> {
    let trimmed = text.trim_ascii();
    // A stray character is reported by position, never echoed: it may be next to key material.
    if let Some(i) = trimmed.iter().position(|c| hex_value(*c).is_none()) {
        return Err(if trimmed[i].is_ascii_whitespace() {
            KeyTextError::Whitespace(i + 1)
        } else {
            KeyTextError::Hex(i + 1)
        });
    }
    if trimmed.len() != 2 * KEY_LEN {
        return Err(KeyTextError::Length(trimmed.len()));
    }
    let mut key = [0u8; KEY_LEN];
    for (k, pair) in key.iter_mut().zip(trimmed.chunks_exact(2)) {
        let hi = hex_value(pair[0]).unwrap_or(0);
        let lo = hex_value(pair[1]).unwrap_or(0);
        *k = (hi << 4) | lo;
    }
    if key.iter().all(|b| *b == 0) {
        return Err(KeyTextError::AllZero);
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
                "yonder-link-{tag}-{}-{}",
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

    /// RFC 7748 §6.1: Alice's private and public keys.
    #[test]
    fn public_key_is_x25519_of_the_private_key() {
        let sk: [u8; 32] =
            from_hex("77076d0a7318a57d3c16c17251b26645df4c2f87ebc0992ab177fba51db92c2a")
                .unwrap()
                .try_into()
                .unwrap();
        assert_eq!(
            SecretKey::from_bytes(sk).public().to_hex(),
            "8520f0098930a754748b7ddcb43ef75a0dbf3a0d26381af4eba4a98eaa9b4e6a"
        );
    }

    #[test]
    fn keygen_writes_secret_0600_and_public_0644_and_loads_back() {
        let dir = TempDir::new("keys");
        let path = dir.0.join("robot.key");
        let pub_path = dir.0.join("robot.key.pub");
        let (secret, public) = generate_keypair().unwrap();
        write_secret_file(&path, &secret, false).unwrap();
        write_public_file(&pub_path, &public, false).unwrap();
        assert_eq!(mode_of(&path), 0o600);
        assert_eq!(mode_of(&pub_path), 0o644);
        let text = fs::read_to_string(&path).unwrap();
        assert_eq!(text.len(), 65);
        assert!(text.ends_with('\n'));
        assert_eq!(load_secret_key(&path).unwrap(), secret);
        assert_eq!(load_public_key(&pub_path).unwrap(), public);
        assert_eq!(load_secret_key(&path).unwrap().public(), public);
    }

    #[test]
    fn keygen_existing_file_refused_without_force_replaced_with_force() {
        let dir = TempDir::new("keys");
        let path = dir.0.join("op.key");
        let (first, _) = generate_keypair().unwrap();
        let (second, _) = generate_keypair().unwrap();
        assert_ne!(first, second, "two draws of the CSPRNG");
        write_secret_file(&path, &first, false).unwrap();
        let e = write_secret_file(&path, &second, false).unwrap_err();
        assert!(matches!(e, KeyFileError::Exists { .. }), "{e}");
        assert!(e.to_string().contains("--force"), "{e}");
        assert_eq!(load_secret_key(&path).unwrap(), first);
        write_secret_file(&path, &second, true).unwrap();
        assert_eq!(mode_of(&path), 0o600);
        assert_eq!(load_secret_key(&path).unwrap(), second);
        // No temporary file is left behind.
        assert_eq!(fs::read_dir(&dir.0).unwrap().count(), 1);
    }

    #[test]
    fn load_group_or_world_accessible_secret_refused_with_chmod_hint() {
        let dir = TempDir::new("keys");
        let path = dir.0.join("op.key");
        write_secret_file(&path, &generate_keypair().unwrap().0, false).unwrap();
        for mode in [0o644, 0o640, 0o604, 0o660, 0o602] {
            fs::set_permissions(&path, fs::Permissions::from_mode(mode)).unwrap();
            for e in [
                load_secret_key(&path).unwrap_err(),
                load_psk(&path).unwrap_err(),
            ] {
                assert!(
                    matches!(e, KeyFileError::Permissions { mode: m, .. } if m == mode),
                    "{e}"
                );
                let msg = e.to_string();
                assert!(msg.contains("chmod 600"), "{msg}");
                assert!(msg.contains(&format!("{mode:04o}")), "{msg}");
                assert!(msg.contains("op.key"), "{msg}");
            }
        }
        fs::set_permissions(&path, fs::Permissions::from_mode(0o400)).unwrap();
        assert!(
            load_secret_key(&path).is_ok(),
            "read-only for the owner is fine"
        );
    }

    fn load_text(text: &[u8]) -> KeyFileError {
        let dir = TempDir::new("keys");
        let path = dir.0.join("bad.key");
        fs::write(&path, text).unwrap();
        fs::set_permissions(&path, fs::Permissions::from_mode(0o600)).unwrap();
        load_secret_key(&path).unwrap_err()
    }

    fn text_error(e: KeyFileError) -> KeyTextError {
        match e {
            KeyFileError::Malformed { error, .. } => error,
            e => panic!("not a malformed key: {e}"),
        }
    }

    fn e_has_both_cases() -> bool {
        KeyTextError::Hex(1).to_string().contains("a-f or A-F")
    }

    #[test]
    fn load_malformed_key_names_the_problem_and_never_echoes_it() {
        let good = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF";
        let e = load_text(&good.as_bytes()[..62]);
        assert!(e.to_string().contains("62 characters"), "{e}");
        assert!(e.to_string().contains("yonder keygen"), "{e}");
        assert_eq!(text_error(e), KeyTextError::Length(62));
        let mut long = good.to_string();
        long.push_str("00");
        assert_eq!(
            text_error(load_text(long.as_bytes())),
            KeyTextError::Length(66)
        );
        let mut bad = good.as_bytes().to_vec();
        bad[9] = b'g';
        let e = load_text(&bad);
        assert!(e.to_string().contains("character 10"), "{e}");
        assert!(
            !e.to_string().contains("0011223344"),
            "no key material: {e}"
        );
        assert_eq!(text_error(e), KeyTextError::Hex(10));
        assert!(e_has_both_cases(), "the message names the case it accepts");
        // Two keys in one file: the line break is named, not reported as a stray character.
        let two = format!("{good}\n{good}\n");
        let e = load_text(two.as_bytes());
        assert!(e.to_string().contains("one key, 64 hex digits on one line"), "{e}");
        assert_eq!(text_error(e), KeyTextError::Whitespace(65));
        assert_eq!(
            text_error(load_text(format!("{} {}", &good[..32], &good[32..]).as_bytes())),
            KeyTextError::Whitespace(33)
        );
        assert_eq!(
            text_error(load_text("0".repeat(64).as_bytes())),
            KeyTextError::AllZero
        );
        assert_eq!(text_error(load_text(b"")), KeyTextError::Length(0));
        // Surrounding whitespace and upper case are fine.
        let dir = TempDir::new("keys");
        let path = dir.0.join("ok.key");
        fs::write(&path, format!("  {good}\r\n\n")).unwrap();
        fs::set_permissions(&path, fs::Permissions::from_mode(0o600)).unwrap();
        assert!(load_secret_key(&path).is_ok());
    }

    #[test]
    fn non_regular_or_oversized_files_are_refused_by_name_without_blocking() {
        let dir = TempDir::new("keys");
        let missing = dir.0.join("none.key");
        let e = load_secret_key(&missing).unwrap_err();
        assert!(
            matches!(e, KeyFileError::File(FileError::Read { .. })),
            "{e}"
        );
        assert!(e.to_string().contains("none.key"), "{e}");
        let e = load_secret_key(&dir.0).unwrap_err();
        assert!(
            e.to_string().contains("is a directory, not a regular file"),
            "{e}"
        );
        let e = load_secret_key(Path::new("/dev/zero")).unwrap_err();
        assert!(e.to_string().contains("character device"), "{e}");
        // A FIFO with no writer: a blocking open would hang here.
        let fifo = dir.0.join("fifo.key");
        let status = std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap();
        assert!(status.success());
        let e = load_secret_key(&fifo).unwrap_err();
        assert!(e.to_string().contains("FIFO"), "{e}");
        let big = dir.0.join("big.key");
        fs::write(&big, vec![b'a'; KEY_FILE_MAX_LEN as usize + 1]).unwrap();
        fs::set_permissions(&big, fs::Permissions::from_mode(0o600)).unwrap();
        let e = load_secret_key(&big).unwrap_err();
        assert!(e.to_string().contains("larger than 4096 bytes"), "{e}");
    }

    #[test]
    fn secrets_debug_shows_nothing_public_key_shows_its_fingerprint() {
        let (s, p) = generate_keypair().unwrap();
        let dbg = format!("{s:?} {:?}", Psk::from_bytes([7; 32]));
        assert_eq!(dbg, "SecretKey(..) Psk(..)");
        assert!(format!("{p:?}").contains(&p.fingerprint().to_string()));
        assert_eq!(p.fingerprint().to_string().len(), 16);
        assert_ne!(p.fingerprint(), generate_keypair().unwrap().1.fingerprint());
    }

    #[test]
    fn public_key_text_round_trip() {
        let (_, p) = generate_keypair().unwrap();
        assert_eq!(PublicKey::parse(&format!(" {p}\n")).unwrap(), p);
        assert_eq!(PublicKey::parse("abc"), Err(KeyTextError::Length(3)));
    }

    #[test]
    fn hex_round_trip_and_rejects_odd_or_non_hex() {
        assert_eq!(to_hex(&[0x00, 0xAB, 0x7F]), "00ab7f");
        assert_eq!(from_hex("00Ab7f").unwrap(), vec![0x00, 0xAB, 0x7F]);
        assert!(from_hex("abc").is_none());
        assert!(from_hex("zz").is_none());
    }
}
