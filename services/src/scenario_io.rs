//! Loading scenario files from disk: the files a scenario names (maps, delay traces) are read
//! relative to the scenario file.

use rt_config::files::{MAX_DATA_BYTES, read_text};
use std::path::Path;
use teleop::scenario::Scenario;

/// Reads and validates a scenario file; errors name the file, the field and the allowed range.
/// The scenario and every file it names must be regular files of at most
/// [`MAX_DATA_BYTES`] (`rt_config::files`).
pub fn load_scenario(path: &Path) -> anyhow::Result<Scenario> {
    let text = read_text(path, "scenario", MAX_DATA_BYTES)?;
    let dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
    let mut loader = |p: &str| {
        // The map or trace file is named in the message by the scenario's path to it.
        read_text(&dir.join(p), "map or delay trace", MAX_DATA_BYTES).map_err(|e| e.reason())
    };
    Scenario::from_toml_str(&path.display().to_string(), &text, &mut loader)
        .map_err(anyhow::Error::msg)
}
