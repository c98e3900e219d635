//! Headless Chromium over the DevTools protocol, for the console's browser tests and its
//! benchmark: launch the system's Chromium (never a downloaded one), open tabs, evaluate
//! JavaScript, send real key and mouse events, take screenshots.
//!
//! A small client on the WebSocket crate the console already uses, rather than a CDP crate:
//! those generate the whole protocol at build time or bring an async runtime and a browser
//! fetcher, which cost minutes of build on two cores for the six calls needed here.
//! Nothing here is used by the operator itself.

use anyhow::{Context, bail};
use serde_json::{Value, json};
use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tungstenite::WebSocket;
use tungstenite::protocol::WebSocketConfig;

/// Chromium's flags for a headless run on a machine with no network but loopback.
pub const FLAGS: [&str; 9] = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-renderer-backgrounding",
];

/// The system's Chromium: `$YONDER_CHROMIUM`, else the first of the usual names on PATH.
pub fn find_chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("YONDER_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    for dir in std::env::split_paths(&path) {
        for name in ["chromium", "chromium-browser", "google-chrome"] {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

/// One tab, by its DevTools session.
#[derive(Debug, Clone)]
pub struct Tab {
    pub target: String,
    pub session: String,
}

/// A running headless Chromium and the DevTools connection to it. Dropping it kills the
/// browser and removes its profile directory.
#[derive(Debug)]
pub struct Browser {
    child: Child,
    ws: WebSocket<TcpStream>,
    next_id: u64,
    profile: PathBuf,
    timeout: Duration,
}

impl Browser {
    /// Starts `exe` with a fresh profile under `tmp`.
    pub fn launch(exe: &Path, tmp: &Path) -> anyhow::Result<Self> {
        Self::launch_with(exe, tmp, None)
    }

    /// [`Browser::launch`], at nice value `nice` when given (through `nice(1)`).
    pub fn launch_with(exe: &Path, tmp: &Path, nice: Option<i32>) -> anyhow::Result<Self> {
        let profile = tmp.join(format!(
            "chromium-profile-{}-{}",
            std::process::id(),
            crate::clock::monotonic_ns()
        ));
        std::fs::create_dir_all(&profile)?;
        let mut command = match nice {
            Some(n) => {
                let mut c = Command::new("nice");
                c.arg("-n").arg(n.to_string()).arg(exe);
                c
            }
            None => Command::new(exe),
        };
        let mut child = command
            .args(FLAGS)
            .arg("--remote-debugging-port=0")
            .arg(format!("--user-data-dir={}", profile.display()))
            .arg("--window-size=1280,800")
            .arg("about:blank")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {}", exe.display()))?;
        let stderr = child.stderr.take().context("chromium's stderr")?;
        let (tx, rx) = std::sync::mpsc::channel();
        // Reads chromium's stderr for the DevTools address, then keeps draining it.
        std::thread::spawn(move || {
            let mut tx = Some(tx);
            for line in BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                if let Some(url) = line.strip_prefix("DevTools listening on ")
                    && let Some(tx) = tx.take()
                {
                    let _ = tx.send(url.trim().to_string());
                }
            }
        });
        let url = match rx.recv_timeout(Duration::from_secs(60)) {
            Ok(u) => u,
            Err(_) => {
                let _ = child.kill();
                let _ = child.wait();
                bail!("{} printed no DevTools address within 60 s", exe.display());
            }
        };
        let hostport = url
            .strip_prefix("ws://")
            .and_then(|r| r.split('/').next())
            .context("DevTools address")?
            .to_string();
        let stream =
            TcpStream::connect(&hostport).with_context(|| format!("connecting {hostport}"))?;
        let config = WebSocketConfig::default()
            .max_message_size(Some(256 << 20))
            .max_frame_size(Some(256 << 20));
        let (ws, _) = tungstenite::client::client_with_config(url.as_str(), stream, Some(config))
            .map_err(|e| anyhow::anyhow!("DevTools handshake: {e}"))?;
        Ok(Self {
            child,
            ws,
            next_id: 0,
            profile,
            timeout: Duration::from_secs(60),
        })
    }

    /// Sends one command and waits for its result (events in between are dropped).
    pub fn call(
        &mut self,
        tab: Option<&Tab>,
        method: &str,
        params: Value,
    ) -> anyhow::Result<Value> {
        self.next_id += 1;
        let id = self.next_id;
        let mut msg = json!({ "id": id, "method": method, "params": params });
        if let Some(t) = tab {
            msg["sessionId"] = json!(t.session);
        }
        self.ws
            .send(tungstenite::Message::text(msg.to_string()))
            .with_context(|| format!("sending {method}"))?;
        let t0 = Instant::now();
        loop {
            if t0.elapsed() > self.timeout {
                bail!("{method}: no answer in {:?}", self.timeout);
            }
            let m = self
                .ws
                .read()
                .with_context(|| format!("waiting for {method}"))?;
            let Ok(text) = m.to_text() else { continue };
            let v: Value = serde_json::from_str(text)?;
            if v["id"].as_u64() == Some(id) {
                if let Some(e) = v.get("error") {
                    bail!("{method}: {e}");
                }
                return Ok(v["result"].clone());
            }
        }
    }

    /// A new tab of `width` × `height` showing `url`.
    pub fn open(&mut self, url: &str, width: u32, height: u32) -> anyhow::Result<Tab> {
        let r = self.call(
            None,
            "Target.createTarget",
            json!({ "url": "about:blank", "width": width, "height": height, "newWindow": true }),
        )?;
        let target = r["targetId"].as_str().context("targetId")?.to_string();
        let r = self.call(
            None,
            "Target.attachToTarget",
            json!({ "targetId": target, "flatten": true }),
        )?;
        let tab = Tab {
            target,
            session: r["sessionId"].as_str().context("sessionId")?.to_string(),
        };
        self.call(
            Some(&tab),
            "Emulation.setDeviceMetricsOverride",
            json!({ "width": width, "height": height, "deviceScaleFactor": 1, "mobile": false }),
        )?;
        // Every tab behaves as the focused one: no throttled animation frames, no blur.
        self.call(
            Some(&tab),
            "Emulation.setFocusEmulationEnabled",
            json!({ "enabled": true }),
        )?;
        self.call(Some(&tab), "Page.navigate", json!({ "url": url }))?;
        Ok(tab)
    }

    /// Evaluates `js` in the tab (awaiting a promise) and returns its value.
    pub fn eval(&mut self, tab: &Tab, js: &str) -> anyhow::Result<Value> {
        let r = self.call(
            Some(tab),
            "Runtime.evaluate",
            json!({ "expression": js, "returnByValue": true, "awaitPromise": true }),
        )?;
        if let Some(e) = r.get("exceptionDetails") {
            bail!("{js}: {e}");
        }
        Ok(r["result"]["value"].clone())
    }

    /// Polls `js` until it is true (watchdog `timeout`).
    pub fn wait_for(&mut self, tab: &Tab, js: &str, timeout: Duration) -> anyhow::Result<()> {
        let t0 = Instant::now();
        loop {
            if self.eval(tab, js).is_ok_and(|v| v == Value::Bool(true)) {
                return Ok(());
            }
            if t0.elapsed() > timeout {
                bail!("not true within {timeout:?}: {js}");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// One key press and release, as a person types it: `key` is the DOM key name
    /// ("ArrowUp", " ", "w"), `code` the physical key ("ArrowUp", "Space", "KeyW").
    pub fn press(&mut self, tab: &Tab, key: &str, code: &str, keycode: u32) -> anyhow::Result<()> {
        self.key(tab, "keyDown", key, code, keycode)?;
        self.key(tab, "keyUp", key, code, keycode)
    }

    /// One key event (`keyDown` or `keyUp`).
    pub fn key(
        &mut self,
        tab: &Tab,
        kind: &str,
        key: &str,
        code: &str,
        keycode: u32,
    ) -> anyhow::Result<()> {
        let mut p = json!({
            "type": kind, "key": key, "code": code,
            "windowsVirtualKeyCode": keycode, "nativeVirtualKeyCode": keycode,
        });
        if kind == "keyDown" && key.chars().count() == 1 {
            p["text"] = json!(key);
        }
        self.call(Some(tab), "Input.dispatchKeyEvent", p)?;
        Ok(())
    }

    /// A left click at (x, y) CSS pixels.
    pub fn click(&mut self, tab: &Tab, x: f64, y: f64) -> anyhow::Result<()> {
        for kind in ["mouseMoved", "mousePressed", "mouseReleased"] {
            self.call(
                Some(tab),
                "Input.dispatchMouseEvent",
                json!({ "type": kind, "x": x, "y": y, "button": "left", "buttons": 1, "clickCount": 1 }),
            )?;
        }
        Ok(())
    }

    /// The tab as a PNG.
    pub fn screenshot(&mut self, tab: &Tab) -> anyhow::Result<Vec<u8>> {
        let r = self.call(
            Some(tab),
            "Page.captureScreenshot",
            json!({ "format": "png" }),
        )?;
        let b64 = r["data"].as_str().context("screenshot data")?;
        data_encoding::BASE64
            .decode(b64.as_bytes())
            .context("screenshot base64")
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.profile);
    }
}

/// Reads a PNG written by Chromium (8-bit RGB or RGBA, non-interlaced) into RGBA pixels, so
/// tests can check what was drawn where. Returns (width, height, pixels).
pub fn decode_png(png: &[u8]) -> anyhow::Result<(u32, u32, Vec<u8>)> {
    if png.len() < 8 || &png[..8] != b"\x89PNG\r\n\x1a\n" {
        bail!("not a PNG");
    }
    let (mut w, mut h, mut channels) = (0u32, 0u32, 0usize);
    let mut idat = Vec::new();
    let mut at = 8;
    while at + 8 <= png.len() {
        let len = u32::from_be_bytes(png[at..at + 4].try_into()?) as usize;
        let kind = &png[at + 4..at + 8];
        let data = png.get(at + 8..at + 8 + len).context("truncated PNG")?;
        match kind {
            b"IHDR" => {
                w = u32::from_be_bytes(data[0..4].try_into()?);
                h = u32::from_be_bytes(data[4..8].try_into()?);
                channels = match (data[8], data[9], data[12]) {
                    (8, 2, 0) => 3,
                    (8, 6, 0) => 4,
                    other => bail!("unsupported PNG format {other:?}"),
                };
            }
            b"IDAT" => idat.extend_from_slice(data),
            b"IEND" => break,
            _ => {}
        }
        at += 12 + len;
    }
    let raw = inflate_zlib(&idat)?;
    let stride = w as usize * channels;
    let mut out = vec![0u8; w as usize * h as usize * 4];
    let mut prev = vec![0u8; stride];
    for y in 0..h as usize {
        let row = raw
            .get(y * (stride + 1)..(y + 1) * (stride + 1))
            .context("short PNG data")?;
        let filter = row[0];
        let mut cur = row[1..].to_vec();
        for i in 0..stride {
            let a = if i >= channels { cur[i - channels] } else { 0 };
            let b = prev[i];
            let c = if i >= channels { prev[i - channels] } else { 0 };
            let add = match filter {
                0 => 0,
                1 => a,
                2 => b,
                3 => ((a as u16 + b as u16) / 2) as u8,
                4 => paeth(a, b, c),
                f => bail!("PNG filter {f}"),
            };
            cur[i] = cur[i].wrapping_add(add);
        }
        for x in 0..w as usize {
            let o = (y * w as usize + x) * 4;
            out[o..o + 3].copy_from_slice(&cur[x * channels..x * channels + 3]);
            out[o + 3] = if channels == 4 {
                cur[x * channels + 3]
            } else {
                255
            };
        }
        prev = cur;
    }
    Ok((w, h, out))
}

fn paeth(a: u8, b: u8, c: u8) -> u8 {
    let p = a as i16 + b as i16 - c as i16;
    let (pa, pb, pc) = (
        (p - a as i16).abs(),
        (p - b as i16).abs(),
        (p - c as i16).abs(),
    );
    if pa <= pb && pa <= pc {
        a
    } else if pb <= pc {
        b
    } else {
        c
    }
}

fn inflate_zlib(data: &[u8]) -> anyhow::Result<Vec<u8>> {
    use std::io::Read as _;
    let mut out = Vec::new();
    flate2::read::ZlibDecoder::new(data)
        .read_to_end(&mut out)
        .context("PNG image data")?;
    Ok(out)
}
