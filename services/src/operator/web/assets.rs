//! The page's files, embedded in the binary: the console works offline and needs no build
//! step. Plain HTML, CSS and JavaScript, nothing fetched from anywhere else.

const INDEX: &str = include_str!("assets/index.html");
const APP: &str = include_str!("assets/app.js");
const STYLE: &str = include_str!("assets/style.css");

/// The content type and bytes served at `path`, if it is one of the page's files.
pub fn get(path: &str) -> Option<(&'static str, &'static [u8])> {
    Some(match path {
        "/" | "/index.html" => ("text/html; charset=utf-8", INDEX.as_bytes()),
        "/app.js" => ("text/javascript; charset=utf-8", APP.as_bytes()),
        "/style.css" => ("text/css; charset=utf-8", STYLE.as_bytes()),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_page_loads_only_its_own_files() {
        let (_, html) = super::get("/").unwrap();
        let html = std::str::from_utf8(html).unwrap();
        assert!(html.contains("app.js") && html.contains("style.css"));
        // Offline: no script, style or font from another host.
        for f in [super::INDEX, super::APP, super::STYLE] {
            assert!(
                !f.contains("http://") && !f.contains("https://"),
                "an external address"
            );
        }
        assert!(super::get("/../Cargo.toml").is_none());
    }
}
