//! Loading scenario files from disk: the files a scenario names (maps, delay traces) are read
//! relative to the scenario file.

use anyhow::Context;
use std::path::Path;
use teleop::scenario::Scenario;

/// Reads and validates a scenario file; errors name the file, the field and the allowed range.
pub fn load_scenario(path: &Path) -> anyhow::Result<Scenario> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read the scenario", path.display()))?;
    let dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
    let mut loader = |p: &str| {
        let full = dir.join(p);
        std::fs::read_to_string(&full).map_err(|e| format!("cannot read {}: {e}", full.display()))
    };
    Scenario::from_toml_str(&path.display().to_string(), &text, &mut loader)
        .map_err(anyhow::Error::msg)
}
