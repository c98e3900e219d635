//! `yonder keygen`: creates the link's pre-shared key, or checks one the way the gateway and
//! the operator load it.

use crate::link::keys;
use anyhow::Context;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct KeygenArgs {
    /// Where to write the key (64 hex digits, mode 0600).
    #[arg(long, required_unless_present = "check")]
    pub out: Option<PathBuf>,
    /// Replace an existing key file.
    #[arg(long)]
    pub force: bool,
    /// Instead of creating a key, load FILE as the gateway and operator would and print its
    /// fingerprint (compare it on both PCs).
    #[arg(long, value_name = "FILE", conflicts_with_all = ["out", "force"])]
    pub check: Option<PathBuf>,
}

pub fn run(a: &KeygenArgs) -> anyhow::Result<()> {
    if let Some(path) = &a.check {
        let k = keys::load_key_file(path)?;
        println!(
            "{}: valid key, fingerprint {}",
            path.display(),
            k.fingerprint_hex()
        );
        return Ok(());
    }
    let path = a.out.as_ref().context("--out FILE is required")?;
    let key = keys::generate_key()?;
    keys::write_key_file(path, &key, a.force)?;
    println!(
        "{}: new link key, fingerprint {}. Copy it to the other PC over a secure channel \
         (e.g. scp) and keep it mode 0600.",
        path.display(),
        keys::Keys::from_bytes(&key).fingerprint_hex()
    );
    Ok(())
}
