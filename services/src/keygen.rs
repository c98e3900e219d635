//! `yonder keygen`: makes a party's key pair (the robot's, or an operator's) or the optional
//! pre-shared key, or checks a private key file the way the gateway and the operator load it.
//!
//! It prints what goes where: the public key and its fingerprint, the operator line for the
//! robot's `[gateway] operators`, and the `robot-public-key` line for an operator's config.
//! It never prints a private key.

use crate::link::keys::{self, PublicKey};
use anyhow::Context;
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct KeygenArgs {
    /// Where to write the private key (64 hex digits, mode 0600); the public key goes to
    /// FILE.pub.
    #[arg(long, required_unless_present = "check")]
    pub out: Option<PathBuf>,
    /// Make the optional pre-shared key instead (`psk-file` on both PCs).
    #[arg(long)]
    pub psk: bool,
    /// Replace existing files.
    #[arg(long)]
    pub force: bool,
    /// The operator's name for the line to paste into the robot's `[gateway] operators`
    /// (default: the file's name without extension).
    #[arg(long)]
    pub name: Option<String>,
    /// Instead of creating a key, load FILE (a private key) as the gateway and the operator
    /// would and print its public key and fingerprint.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["out", "force", "psk", "name"])]
    pub check: Option<PathBuf>,
}

/// The public key file beside a private key file: `FILE.pub`.
pub fn public_path(private: &Path) -> PathBuf {
    let mut name = private.file_name().unwrap_or_default().to_os_string();
    name.push(".pub");
    private.with_file_name(name)
}

/// Makes a key pair: the private key at `path` (0600), the public key at `FILE.pub` (0644).
pub fn write_keypair(path: &Path, force: bool) -> anyhow::Result<PublicKey> {
    let (secret, public) = keys::generate_keypair()?;
    keys::write_secret_file(path, &secret, force)?;
    keys::write_public_file(&public_path(path), &public, force)?;
    Ok(public)
}

fn describe(public: &PublicKey, name: &str) -> String {
    format!(
        "  public key  {public}\n  fingerprint {}\n\
         If this is the robot's key: [gateway] key-file names the private key, and each \
         operator's config gets\n  robot-public-key = \"{public}\"\n\
         If this is an operator's key: [operator] key-file names the private key, and the \
         robot's [gateway] operators gets\n  {{ name = \"{name}\", public-key = \"{public}\" }}",
        public.fingerprint()
    )
}

pub fn run(a: &KeygenArgs) -> anyhow::Result<()> {
    if let Some(path) = &a.check {
        let secret = keys::load_secret_key(path)?;
        let name = path.file_stem().unwrap_or_default().to_string_lossy();
        println!(
            "{}: a valid private key\n{}",
            path.display(),
            describe(&secret.public(), &name)
        );
        return Ok(());
    }
    let path = a.out.as_ref().context("--out FILE is required")?;
    if a.psk {
        keys::write_psk_file(path, &keys::generate_psk()?, a.force)?;
        println!(
            "{}: new pre-shared key (mode 0600). Copy it to the robot PC and to every operator \
             PC over a secure channel (e.g. scp), and name it in [gateway] psk-file and \
             [operator] psk-file.",
            path.display()
        );
        return Ok(());
    }
    let public = write_keypair(path, a.force)?;
    let name = a.name.clone().unwrap_or_else(|| {
        path.file_stem()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned()
    });
    println!(
        "{}: new private key (mode 0600): it never leaves this PC.\n{}: its public key:\n{}",
        path.display(),
        public_path(path).display(),
        describe(&public, &name)
    );
    Ok(())
}

/// Key pairs for a robot and one operator on one machine, as `yonder demo`, the tests and the
/// benchmarks set the link up.
#[derive(Debug, Clone)]
pub struct LocalKeys {
    /// The robot's private key file (`[gateway] key-file`).
    pub robot_key: PathBuf,
    pub robot_public: PublicKey,
    /// The operator's private key file (`[operator] key-file`).
    pub operator_key: PathBuf,
    pub operator_public: PublicKey,
}

impl LocalKeys {
    /// Makes both pairs in `dir` (`robot.key`, `operator.key` and their `.pub`), replacing
    /// any there.
    pub fn create(dir: &Path) -> anyhow::Result<LocalKeys> {
        let robot_key = dir.join("robot.key");
        let operator_key = dir.join("operator.key");
        Ok(LocalKeys {
            robot_public: write_keypair(&robot_key, true)?,
            operator_public: write_keypair(&operator_key, true)?,
            robot_key,
            operator_key,
        })
    }

    /// The `[gateway] operators` entry of the operator, named `name`.
    pub fn allowed(&self, name: &str) -> rt_config::config::AllowedOperator {
        rt_config::config::AllowedOperator {
            name: name.to_owned(),
            public_key: self.operator_public.to_hex(),
        }
    }
}
