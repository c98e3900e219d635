//! Loads the shipped scenarios from the repository for the simulation tests.

use std::path::{Path, PathBuf};
use teleop::scenario::Scenario;

pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("teleop sits in the workspace")
        .to_path_buf()
}

/// Loads `scenarios/<name>.toml`, resolving the files it names relative to it.
pub fn load(name: &str) -> Scenario {
    let path = repo_root().join("scenarios").join(format!("{name}.toml"));
    load_path(&path)
}

pub fn load_path(path: &Path) -> Scenario {
    let text = std::fs::read_to_string(path).expect("scenario file is readable");
    let dir = path
        .parent()
        .expect("scenario has a directory")
        .to_path_buf();
    let mut loader = |p: &str| std::fs::read_to_string(dir.join(p)).map_err(|e| e.to_string());
    Scenario::from_toml_str(&path.display().to_string(), &text, &mut loader)
        .unwrap_or_else(|e| panic!("{e}"))
}
