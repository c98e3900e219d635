//! The console's HTTP and WebSocket server, on threads it owns: one acceptor, one hub (turns
//! snapshots into messages), one thread per connection, at most [`MAX_CONNECTIONS`] at once.
//!
//! Requests are read and checked here (bounded head, deadline, `httparse`); the WebSocket
//! handshake is answered here and the framing is `tungstenite`'s, with message and frame size
//! limits. Every WebSocket must come from a page of this server (Origin equals the Host, and
//! the Host is this server's), and carry the token when one is required (any address other
//! than loopback). The browser never sees the link key: nothing of the link's secrets is in
//! any message.
//!
//! A tab gets the newest frame when it has taken the previous one: a slow tab skips frames
//! (and gets a whole one next), a tab whose socket has not drained for [`STALL_CUT_NS`] is cut
//! off. None of this can reach the T-loop, which only ever `try_send`s and `try_recv`s.

use super::input::{ClientMessage, ConsoleInput};
use super::state::{Control, Counters, Hub};
use crate::operator::snapshot::SnapshotReceiver;
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender};
use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tungstenite::protocol::{CloseFrame, Role, WebSocketConfig, frame::coding::CloseCode};
use tungstenite::{Message, WebSocket};

/// Connections (page loads and WebSockets) served at once; more get 503.
pub const MAX_CONNECTIONS: u64 = 16;
/// Largest request head (bytes).
const MAX_HEAD: usize = 8192;
/// A request head must arrive within this.
const HEAD_DEADLINE: Duration = Duration::from_secs(5);
/// Largest WebSocket message from a tab (bytes): every console message is far smaller.
pub const MAX_MESSAGE: usize = 1024;
/// A tab whose socket has not taken a frame for this long is cut off (ns).
pub const STALL_CUT_NS: u128 = 2_000_000_000;
/// Kernel send buffer per connection: bounds what a tab that stops reading costs.
const SEND_BUFFER_BYTES: libc::c_int = 256 * 1024;
/// How long a connection thread waits for a tab's message before looking for a new frame.
const POLL: Duration = Duration::from_millis(10);
/// The console's threads run at this nice value: when the PC is busy the T-loop, at the
/// process's own priority, gets the processor first.
const CONSOLE_NICE: libc::c_int = 10;

/// Lowers the calling thread's priority to [`CONSOLE_NICE`] (raising nice needs no
/// privilege; if it fails anyway the thread runs as it is).
pub(crate) fn lower_priority() {
    // SAFETY: setpriority on this thread's own id; no memory is passed.
    unsafe {
        libc::setpriority(
            libc::PRIO_PROCESS,
            libc::gettid() as libc::id_t,
            CONSOLE_NICE,
        );
    }
}

/// A report to publish: the run's trace, computed into metrics and plots on the hub thread.
#[derive(Debug)]
pub struct ReportJob {
    pub trace: teleop::sim::Trace,
    pub label: String,
}

/// What every thread shares.
#[derive(Debug)]
pub struct Shared {
    pub hub: Mutex<Hub>,
    pub counters: Counters,
    stop: AtomicBool,
    inputs: Sender<ConsoleInput>,
    token: Option<String>,
    /// Host header values a request may carry (loopback binds), or None (any, with a token).
    hosts: Option<Vec<String>>,
    next_id: AtomicU64,
    map_cm: (f64, f64),
    started: Instant,
    /// Each open tab: (id, newest frame taken, report taken), for [`Server::settle`].
    tabs: Mutex<Vec<(u64, u64, bool)>>,
}

impl Shared {
    fn hub(&self) -> MutexGuard<'_, Hub> {
        // A panic on another thread while holding the lock leaves the hub usable.
        self.hub.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn tabs(&self) -> MutexGuard<'_, Vec<(u64, u64, bool)>> {
        self.tabs.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn tab_took(&self, id: u64, frame: u64, report: bool) {
        let mut t = self.tabs();
        match t.iter_mut().find(|e| e.0 == id) {
            Some(e) => *e = (id, frame, report),
            None => t.push((id, frame, report)),
        }
    }

    fn now_ns(&self) -> i64 {
        self.hub().t0_ns + self.started.elapsed().as_nanos() as i64
    }

    fn send_input(&self, i: ConsoleInput) {
        if self.inputs.try_send(i).is_err() {
            Counters::add(&self.counters.inputs_dropped);
        }
    }

    /// Makes `id` the driver (or nobody); tells the loop.
    fn set_driver(&self, driver: Option<u64>, by: Option<u64>, why: &'static str) {
        let now = self.now_ns();
        let mut h = self.hub();
        let c = h.control;
        if c.driver == driver {
            return;
        }
        h.control = Control {
            driver,
            version: c.version + 1,
            prev: c.driver,
            by,
            why,
            at_ns: now,
        };
        drop(h);
        match driver {
            Some(d) => tracing::info!("console: tab {d} drives ({why})"),
            None => tracing::info!("console: nobody drives ({why} by tab {})", by.unwrap_or(0)),
        }
        self.send_input(if driver.is_some() {
            ConsoleInput::Engage
        } else {
            ConsoleInput::Release
        });
    }
}

/// The running server. Dropping it stops every thread.
#[derive(Debug)]
pub struct Server {
    pub shared: Arc<Shared>,
    addr: SocketAddr,
    threads: Vec<JoinHandle<()>>,
}

/// Why the console could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error(
        "cannot listen on {addr}: {source}; choose another address or port (`--web ADDR`, `[operator] web`)"
    )]
    Listen {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("cannot draw a random token: {0}")]
    Token(getrandom::Error),
    #[error("cannot start a thread: {0}")]
    Thread(std::io::Error),
}

/// The parts the server needs from the operator.
#[derive(Debug)]
pub struct ServerParts {
    pub addr: SocketAddr,
    pub snapshots: SnapshotReceiver,
    pub reports: Receiver<ReportJob>,
    pub inputs: Sender<ConsoleInput>,
    pub hub: Hub,
    pub scenario: teleop::scenario::Scenario,
    pub arch: teleop::sim::Architecture,
}

fn random_token() -> Result<String, getrandom::Error> {
    let mut b = [0u8; 16];
    getrandom::fill(&mut b)?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

impl Server {
    pub fn start(p: ServerParts) -> Result<Self, StartError> {
        let listener = TcpListener::bind(p.addr).map_err(|source| StartError::Listen {
            addr: p.addr,
            source,
        })?;
        let addr = listener.local_addr().map_err(|source| StartError::Listen {
            addr: p.addr,
            source,
        })?;
        listener
            .set_nonblocking(true)
            .map_err(|source| StartError::Listen {
                addr: p.addr,
                source,
            })?;
        let loopback = addr.ip().is_loopback();
        let token = if loopback {
            None
        } else {
            Some(random_token().map_err(StartError::Token)?)
        };
        let port = addr.port();
        let hosts = loopback.then(|| {
            vec![
                format!("127.0.0.1:{port}"),
                format!("localhost:{port}"),
                format!("[::1]:{port}"),
                addr.to_string(),
            ]
        });
        let map_cm = (
            p.scenario.virtual_map.width_cm(),
            p.scenario.virtual_map.height_cm(),
        );
        let shared = Arc::new(Shared {
            hub: Mutex::new(p.hub),
            counters: Counters::default(),
            stop: AtomicBool::new(false),
            inputs: p.inputs,
            token,
            hosts,
            next_id: AtomicU64::new(1),
            map_cm,
            started: Instant::now(),
            tabs: Mutex::new(Vec::new()),
        });
        let mut threads = Vec::new();
        let sh = shared.clone();
        let (snapshots, reports, scenario, arch) = (p.snapshots, p.reports, p.scenario, p.arch);
        threads.push(
            std::thread::Builder::new()
                .name("console-hub".into())
                .spawn(move || {
                    lower_priority();
                    hub_thread(&sh, &snapshots, &reports, &scenario, arch)
                })
                .map_err(StartError::Thread)?,
        );
        let sh = shared.clone();
        threads.push(
            std::thread::Builder::new()
                .name("console-accept".into())
                .spawn(move || {
                    lower_priority();
                    accept_thread(&sh, &listener)
                })
                .map_err(StartError::Thread)?,
        );
        Ok(Self {
            shared,
            addr,
            threads,
        })
    }

    /// The address to open in a browser (with the token when one is required).
    pub fn url(&self) -> String {
        let host = if self.addr.ip().is_unspecified() {
            format!("<this PC's address>:{}", self.addr.port())
        } else {
            self.addr.to_string()
        };
        match &self.shared.token {
            Some(t) => format!("http://{host}/?token={t}"),
            None => format!("http://{host}/"),
        }
    }

    /// Waits up to `timeout` until every open tab has taken the newest frame and the report.
    pub fn settle(&self, timeout: Duration) {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            let h = self.shared.hub();
            let (frame, report) = (h.frame, h.report.is_some());
            drop(h);
            let behind = self
                .shared
                .tabs()
                .iter()
                .any(|&(_, f, r)| f < frame || (report && !r));
            if !behind {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn hub_thread(
    sh: &Shared,
    snapshots: &SnapshotReceiver,
    reports: &Receiver<ReportJob>,
    scenario: &teleop::scenario::Scenario,
    arch: teleop::sim::Architecture,
) {
    while !sh.stop.load(Ordering::Relaxed) {
        if let Ok(job) = reports.try_recv() {
            let mut h = sh.hub();
            h.set_report(scenario, arch, &job.trace, &job.label);
        }
        match snapshots.full.recv_timeout(Duration::from_millis(50)) {
            Ok(s) => {
                sh.hub().on_snapshot(&s, &sh.counters);
                snapshots.recycle(s);
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => {
                // The loop is gone: keep serving the last state until stopped.
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

fn accept_thread(sh: &Arc<Shared>, listener: &TcpListener) {
    // Connection threads end on their own within a poll (a tab) or the head deadline (a
    // request): they are not joined, so stopping never hangs on a silent client.
    while !sh.stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _)) => {
                Counters::add(&sh.counters.connections);
                let _ = stream.set_nonblocking(false);
                if sh.counters.open.load(Ordering::Relaxed) >= MAX_CONNECTIONS {
                    Counters::add(&sh.counters.refused_busy);
                    tracing::warn!("console: {MAX_CONNECTIONS} connections open; refused one more");
                    let _ = respond(&stream, 503, "text/plain", b"too many connections\n");
                    continue;
                }
                sh.counters.open.fetch_add(1, Ordering::Relaxed);
                let s = sh.clone();
                let spawned = std::thread::Builder::new()
                    .name("console-conn".into())
                    .spawn(move || {
                        lower_priority();
                        connection(&s, stream);
                        s.counters.open.fetch_sub(1, Ordering::Relaxed);
                    });
                if spawned.is_err() {
                    sh.counters.open.fetch_sub(1, Ordering::Relaxed);
                }
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    }
}

/// One parsed request head.
#[derive(Debug, Default)]
struct Request {
    method: String,
    path: String,
    query: String,
    headers: Vec<(String, String)>,
    /// Bytes read past the head.
    rest: Vec<u8>,
}

impl Request {
    fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(n, _)| n.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }

    fn query_param(&self, name: &str) -> Option<&str> {
        self.query.split('&').find_map(|kv| {
            let (k, v) = kv.split_once('=')?;
            (k == name).then_some(v)
        })
    }
}

fn read_head(stream: &mut TcpStream) -> Option<Request> {
    let t0 = Instant::now();
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        let left = HEAD_DEADLINE.checked_sub(t0.elapsed())?;
        stream
            .set_read_timeout(Some(left.max(Duration::from_millis(1))))
            .ok()?;
        let n = stream.read(&mut chunk).ok()?;
        if n == 0 {
            return None;
        }
        buf.extend_from_slice(&chunk[..n]);
        let mut headers = [httparse::EMPTY_HEADER; 32];
        let mut req = httparse::Request::new(&mut headers);
        match req.parse(&buf) {
            Ok(httparse::Status::Complete(len)) => {
                let target = req.path?;
                let (path, query) = target.split_once('?').unwrap_or((target, ""));
                return Some(Request {
                    method: req.method?.to_string(),
                    path: path.to_string(),
                    query: query.to_string(),
                    headers: req
                        .headers
                        .iter()
                        .map(|h| {
                            (
                                h.name.to_string(),
                                String::from_utf8_lossy(h.value).into_owned(),
                            )
                        })
                        .collect(),
                    rest: buf[len..].to_vec(),
                });
            }
            Ok(httparse::Status::Partial) if buf.len() < MAX_HEAD => {}
            _ => return None,
        }
    }
}

fn respond(mut stream: &TcpStream, code: u16, ctype: &str, body: &[u8]) -> std::io::Result<()> {
    let reason = match code {
        200 => "OK",
        400 => "Bad Request",
        403 => "Forbidden",
        404 => "Not Found",
        405 => "Method Not Allowed",
        503 => "Service Unavailable",
        _ => "Error",
    };
    let _ = stream.set_write_timeout(Some(Duration::from_secs(5)));
    let head = format!(
        "HTTP/1.1 {code} {reason}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\n\
         Cache-Control: no-store\r\nX-Content-Type-Options: nosniff\r\nReferrer-Policy: no-referrer\r\n\
         Content-Security-Policy: default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; frame-ancestors 'none'\r\n\
         Connection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes())?;
    stream.write_all(body)?;
    stream.flush()
}

/// Equal-time comparison, so the token cannot be guessed byte by byte from response times.
fn same(a: &str, b: &str) -> bool {
    a.len() == b.len()
        && a.bytes()
            .zip(b.bytes())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y))
            == 0
}

fn connection(sh: &Arc<Shared>, mut stream: TcpStream) {
    let Some(req) = read_head(&mut stream) else {
        Counters::add(&sh.counters.http_bad);
        let _ = respond(&stream, 400, "text/plain", b"bad request\n");
        return;
    };
    Counters::add(&sh.counters.http_requests);
    let host_ok = match (&sh.hosts, req.header("host")) {
        (None, Some(_)) => true,
        (Some(allowed), Some(h)) => allowed.iter().any(|a| a.eq_ignore_ascii_case(h)),
        (_, None) => false,
    };
    if !host_ok {
        Counters::add(&sh.counters.http_bad);
        let _ = respond(
            &stream,
            403,
            "text/plain",
            b"this console answers only to its own address\n",
        );
        return;
    }
    let token_ok = match &sh.token {
        None => true,
        Some(t) => req.query_param("token").is_some_and(|q| same(q, t)),
    };
    if req.method != "GET" {
        let _ = respond(&stream, 405, "text/plain", b"only GET\n");
        return;
    }
    if req.path == "/ws" {
        return websocket(sh, stream, &req, token_ok);
    }
    if let Some((ctype, body)) = super::assets::get(&req.path) {
        if req.path == "/" && !token_ok {
            Counters::add(&sh.counters.ws_bad_token);
            let _ = respond(
                &stream,
                403,
                "text/plain",
                b"this console needs the token the operator printed at start-up (?token=...)\n",
            );
            return;
        }
        let _ = respond(&stream, 200, ctype, body);
    } else {
        let _ = respond(&stream, 404, "text/plain", b"not found\n");
    }
}

fn websocket(sh: &Arc<Shared>, mut stream: TcpStream, req: &Request, token_ok: bool) {
    let c = &sh.counters;
    let upgrade = req
        .header("upgrade")
        .is_some_and(|u| u.eq_ignore_ascii_case("websocket"));
    let key = req.header("sec-websocket-key");
    if !upgrade || key.is_none() || req.header("sec-websocket-version") != Some("13") {
        Counters::add(&c.http_bad);
        let _ = respond(
            &stream,
            400,
            "text/plain",
            b"a WebSocket upgrade was expected\n",
        );
        return;
    }
    // Same origin only: a page of another site in the same browser must not drive the robot.
    let origin_ok = match (req.header("origin"), req.header("host")) {
        (Some(o), Some(h)) => o
            .strip_prefix("http://")
            .is_some_and(|rest| rest.eq_ignore_ascii_case(h)),
        _ => false,
    };
    if !origin_ok {
        Counters::add(&c.ws_bad_origin);
        tracing::warn!(
            "console: refused a WebSocket from origin {:?} (host {:?})",
            req.header("origin").unwrap_or_default(),
            req.header("host").unwrap_or_default()
        );
        let _ = respond(
            &stream,
            403,
            "text/plain",
            b"WebSocket from another origin\n",
        );
        return;
    }
    if !token_ok {
        Counters::add(&c.ws_bad_token);
        tracing::warn!("console: refused a WebSocket without the right token");
        let _ = respond(&stream, 403, "text/plain", b"missing or wrong token\n");
        return;
    }
    let accept = tungstenite::handshake::derive_accept_key(key.unwrap_or_default().as_bytes());
    let head = format!(
        "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {accept}\r\n\r\n"
    );
    if stream.write_all(head.as_bytes()).is_err() {
        return;
    }
    set_send_buffer(&stream);
    let _ = stream.set_read_timeout(Some(POLL));
    let _ = stream.set_write_timeout(Some(POLL));
    let _ = stream.set_nodelay(true);
    let config = WebSocketConfig::default()
        .max_message_size(Some(MAX_MESSAGE))
        .max_frame_size(Some(MAX_MESSAGE));
    let ws = WebSocket::from_partially_read(stream, req.rest.clone(), Role::Server, Some(config));
    let id = sh.next_id.fetch_add(1, Ordering::Relaxed);
    tab(sh, ws, id);
    sh.tabs().retain(|e| e.0 != id);
    let driving = sh.hub().control.driver == Some(id);
    if driving {
        sh.set_driver(None, Some(id), "left");
    }
}

fn set_send_buffer(stream: &TcpStream) {
    use std::os::fd::AsRawFd;
    // SAFETY: setsockopt on a socket we own, with a pointer to a c_int and its size.
    unsafe {
        libc::setsockopt(
            stream.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_SNDBUF,
            (&SEND_BUFFER_BYTES as *const libc::c_int).cast(),
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        );
    }
}

fn is_timeout(e: &tungstenite::Error) -> bool {
    matches!(e, tungstenite::Error::Io(io) if matches!(io.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut))
}

/// One tab's WebSocket until it closes, fails, or is cut off.
fn tab(sh: &Arc<Shared>, mut ws: WebSocket<TcpStream>, id: u64) {
    let c = &sh.counters;
    let mut sent_frame = 0u64;
    let mut sent_report = false;
    // Set while the socket has not taken everything written.
    let mut stalled: Option<Instant> = None;
    let (hello, mut sent_control) = {
        let h = sh.hub();
        let mut v = h.hello.clone();
        if let serde_json::Value::Object(m) = &mut v {
            m.insert("you".into(), id.into());
            m.insert("token_required".into(), sh.token.is_some().into());
            m.insert("control".into(), h.control.to_json(h.t0_ns));
        }
        (v.to_string(), h.control.version)
    };
    let mut outbox: Vec<String> = vec![hello];
    loop {
        if sh.stop.load(Ordering::Relaxed) {
            let _ = ws.close(Some(CloseFrame {
                code: CloseCode::Away,
                reason: "the operator has ended".into(),
            }));
            let _ = ws.flush();
            return;
        }
        // What the tab sends.
        match ws.read() {
            Ok(Message::Text(t)) => {
                Counters::add(&c.messages);
                on_message(sh, id, t.as_str(), &mut outbox);
            }
            Ok(Message::Binary(_)) => Counters::add(&c.malformed),
            Ok(Message::Close(_)) => return,
            Ok(_) => {}
            Err(e) if is_timeout(&e) => {}
            Err(tungstenite::Error::Capacity(_)) => {
                // The rest of that frame is still in the socket: the stream cannot be resynced.
                Counters::add(&c.oversized);
                let _ = ws.close(Some(CloseFrame {
                    code: CloseCode::Size,
                    reason: "message too big".into(),
                }));
                let _ = ws.flush();
                return;
            }
            Err(tungstenite::Error::Protocol(_)) | Err(tungstenite::Error::Utf8(_)) => {
                Counters::add(&c.protocol_errors);
                return;
            }
            Err(_) => return,
        }
        // What the tab is shown: control changes, the report, the newest frame.
        if stalled.is_none() {
            let h = sh.hub();
            if h.control.version != sent_control {
                sent_control = h.control.version;
                outbox.push(h.control.to_json(h.t0_ns).to_string());
            }
            let (msgs, whole) = h.since(sent_frame);
            if !msgs.is_empty() {
                if whole {
                    Counters::add(&c.full_frames_sent);
                }
                for m in msgs {
                    Counters::add(&c.frames_sent);
                    outbox.push(m.to_string());
                }
                sent_frame = h.frame;
            }
            if !sent_report && let Some(r) = &h.report {
                outbox.push(r.to_string());
                sent_report = true;
            }
            drop(h);
            for m in outbox.drain(..) {
                match ws.write(Message::text(m)) {
                    Ok(()) => {}
                    Err(e) if is_timeout(&e) => {}
                    Err(_) => return,
                }
            }
            sh.tab_took(id, sent_frame, sent_report);
        }
        match ws.flush() {
            Ok(()) => stalled = None,
            Err(e) if is_timeout(&e) => {
                let since = *stalled.get_or_insert_with(Instant::now);
                if since.elapsed().as_nanos() > STALL_CUT_NS {
                    Counters::add(&c.slow_cut);
                    tracing::warn!("console: tab {id} stopped reading; cut off");
                    return;
                }
            }
            Err(_) => return,
        }
    }
}

fn on_message(sh: &Arc<Shared>, id: u64, text: &str, outbox: &mut Vec<String>) {
    let c = &sh.counters;
    let msg = match ClientMessage::parse(text, sh.map_cm) {
        Ok(m) => m,
        Err(_) => {
            Counters::add(&c.malformed);
            return;
        }
    };
    let driver = sh.hub().control.driver;
    match msg {
        ClientMessage::Take {} => sh.set_driver(Some(id), Some(id), "take"),
        ClientMessage::Release {} => {
            if driver == Some(id) {
                sh.set_driver(None, Some(id), "release");
            }
        }
        // Anyone watching may stop the robot.
        ClientMessage::Stop {} => {
            if let Some(i) = msg.input() {
                sh.send_input(i);
            }
        }
        _ if driver == Some(id) => {
            if let Some(i) = msg.input() {
                sh.send_input(i);
            }
        }
        _ => {
            Counters::add(&c.inputs_refused);
            outbox.push(
                serde_json::json!({
                    "t": "refused",
                    "why": match driver {
                        Some(d) => format!("tab {d} drives; take control to drive from this tab"),
                        None => "nobody drives from the console; take control first".to_string(),
                    },
                })
                .to_string(),
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_comparison_needs_every_byte() {
        assert!(same("abc", "abc"));
        assert!(!same("abc", "abd"));
        assert!(!same("abc", "ab"));
        assert_eq!(random_token().unwrap().len(), 32);
    }

    #[test]
    fn query_params_are_found_by_name() {
        let r = Request {
            query: "a=1&token=xyz".into(),
            ..Request::default()
        };
        assert_eq!(r.query_param("token"), Some("xyz"));
        assert_eq!(r.query_param("tok"), None);
    }
}
