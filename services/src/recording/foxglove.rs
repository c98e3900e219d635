//! A live, read-only Foxglove WebSocket server (the published `foxglove.websocket.v1`
//! protocol): the same channels, schemas and JSON messages as the recording, to Foxglove or
//! Lichtblick while the robot drives.
//!
//! What it speaks: on connect `serverInfo` (no capabilities: clients cannot publish, call
//! services or set parameters) and `advertise` of every channel; later channels are advertised
//! as they appear. Clients send `subscribe` / `unsubscribe`; every message of a subscribed
//! channel then arrives as a binary `messageData` frame (opcode 1, subscription id u32 LE,
//! log time ns u64 LE, the JSON payload). Anything else a client sends is answered with a
//! `status` warning and otherwise ignored.
//!
//! What it must never do: block the recorder, or let a client reach the bus. [`Broadcaster::send`]
//! only hands a frame to each client's bounded queue (a slow client loses frames, counted);
//! each client has a thread of its own with a handshake timeout, a write timeout and a 64 KiB
//! limit on what it may send; at most [`ServerSettings::max_clients`] at once (others are
//! closed at once); the listener is loopback unless configured otherwise. Its threads run at
//! nice 10: a viewer gets the processor after the recorder's (or the operator's) own work.

use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::io::ErrorKind;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;
use tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

/// The WebSocket subprotocol.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Opcode of a `messageData` frame.
pub const OP_MESSAGE_DATA: u8 = 0x01;
/// Largest message a client may send (its JSON requests are tiny).
pub const MAX_CLIENT_MESSAGE_BYTES: usize = 64 * 1024;
/// Most subscriptions one client may hold.
pub const MAX_SUBSCRIPTIONS: usize = 1024;

/// Limits of a [`Broadcaster`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServerSettings {
    /// Most clients at once.
    pub max_clients: usize,
    /// Frames queued per client before it loses them.
    pub queue_frames: usize,
    /// Time a client has for its handshake, and a write to it may block.
    pub io_timeout: Duration,
}

impl Default for ServerSettings {
    fn default() -> Self {
        Self {
            max_clients: 4,
            queue_frames: 4096,
            io_timeout: Duration::from_secs(2),
        }
    }
}

/// One advertised channel.
#[derive(Debug, Clone, PartialEq)]
struct Channel {
    id: u32,
    topic: String,
    schema_name: String,
    schema: String,
}

impl Channel {
    fn advert(&self) -> Value {
        json!({
            "id": self.id, "topic": self.topic, "encoding": super::writer::MESSAGE_ENCODING,
            "schemaName": self.schema_name, "schema": self.schema,
            "schemaEncoding": super::writer::SCHEMA_ENCODING,
        })
    }
}

/// What goes to a client thread.
#[derive(Debug, Clone)]
enum Frame {
    Advertise(Channel),
    Data {
        channel: u32,
        log_ns: u64,
        payload: Arc<[u8]>,
    },
}

/// What the server counted.
#[derive(Debug, Default)]
pub struct ServerCounters {
    /// Clients that completed the handshake.
    pub clients_served: AtomicU64,
    /// Connections refused (too many clients, failed handshake).
    pub refused: AtomicU64,
    /// Frames a slow client lost.
    pub frames_dropped: AtomicU64,
    /// Messages from clients that were not a valid request.
    pub bad_requests: AtomicU64,
}

struct Shared {
    channels: Vec<Channel>,
    clients: Vec<Sender<Frame>>,
}

/// The server: an accept thread, a thread per client, and the handle the recorder sends
/// through. Dropping it stops every thread.
pub struct Broadcaster {
    shared: Arc<Mutex<Shared>>,
    stop: Arc<AtomicBool>,
    accept: Option<JoinHandle<()>>,
    addr: SocketAddr,
    counters: Arc<ServerCounters>,
}

impl std::fmt::Debug for Broadcaster {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Broadcaster")
            .field("addr", &self.addr)
            .finish_non_exhaustive()
    }
}

impl Broadcaster {
    /// Listens on `addr` (port 0 picks a free one; see [`Broadcaster::local_addr`]).
    pub fn bind(addr: SocketAddr, settings: ServerSettings, name: &str) -> std::io::Result<Self> {
        let listener = TcpListener::bind(addr)?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let shared = Arc::new(Mutex::new(Shared {
            channels: Vec::new(),
            clients: Vec::new(),
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(ServerCounters::default());
        let accept = {
            let (shared, stop, counters) = (shared.clone(), stop.clone(), counters.clone());
            let name = name.to_owned();
            std::thread::Builder::new()
                .name("foxglove-accept".into())
                .spawn(move || accept_loop(listener, shared, stop, counters, settings, name))?
        };
        Ok(Self {
            shared,
            stop,
            accept: Some(accept),
            addr,
            counters,
        })
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// What it counted.
    pub fn counters(&self) -> &ServerCounters {
        &self.counters
    }

    /// Advertises a channel with id `id` to every client, now and later.
    pub fn add_channel(&self, id: u32, topic: &str, schema_name: &str, schema: &Value) {
        let ch = Channel {
            id,
            topic: topic.to_owned(),
            schema_name: schema_name.to_owned(),
            schema: schema.to_string(),
        };
        let mut s = lock(&self.shared);
        s.channels.push(ch.clone());
        self.fan_out(&mut s, Frame::Advertise(ch));
    }

    /// Sends one message of channel `id` to every client subscribed to it. Never blocks.
    pub fn send(&self, id: u32, log_ns: u64, payload: &[u8]) {
        let mut s = lock(&self.shared);
        if s.clients.is_empty() {
            return;
        }
        let frame = Frame::Data {
            channel: id,
            log_ns,
            payload: Arc::from(payload),
        };
        self.fan_out(&mut s, frame);
    }

    fn fan_out(&self, s: &mut Shared, frame: Frame) {
        s.clients.retain(|c| match c.try_send(frame.clone()) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) => {
                self.counters.frames_dropped.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(TrySendError::Disconnected(_)) => false,
        });
    }
}

impl Drop for Broadcaster {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        lock(&self.shared).clients.clear();
        if let Some(t) = self.accept.take() {
            let _ = t.join();
        }
    }
}

fn lock(m: &Mutex<Shared>) -> std::sync::MutexGuard<'_, Shared> {
    // A client thread never panics while holding it; recover the data if one did.
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn accept_loop(
    listener: TcpListener,
    shared: Arc<Mutex<Shared>>,
    stop: Arc<AtomicBool>,
    counters: Arc<ServerCounters>,
    settings: ServerSettings,
    name: String,
) {
    crate::operator::web::server::lower_priority();
    let active = Arc::new(AtomicUsize::new(0));
    let mut threads: Vec<JoinHandle<()>> = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _peer)) => {
                threads.retain(|t| !t.is_finished());
                if active.load(Ordering::Relaxed) >= settings.max_clients {
                    counters.refused.fetch_add(1, Ordering::Relaxed);
                    drop(stream);
                    continue;
                }
                active.fetch_add(1, Ordering::Relaxed);
                let (sh, st, co, ac, na) = (
                    shared.clone(),
                    stop.clone(),
                    counters.clone(),
                    active.clone(),
                    name.clone(),
                );
                let spawned = std::thread::Builder::new()
                    .name("foxglove-client".into())
                    .spawn(move || {
                        crate::operator::web::server::lower_priority();
                        serve_client(stream, &sh, &st, &co, settings, &na);
                        ac.fetch_sub(1, Ordering::Relaxed);
                    });
                match spawned {
                    Ok(t) => threads.push(t),
                    Err(_) => {
                        counters.refused.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    }
    for t in threads {
        let _ = t.join();
    }
}

/// The handshake: the client must offer the Foxglove subprotocol.
#[allow(clippy::result_large_err)] // tungstenite's callback signature
fn choose_subprotocol(req: &Request, mut resp: Response) -> Result<Response, ErrorResponse> {
    let offered = req
        .headers()
        .get_all("Sec-WebSocket-Protocol")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|p| p.trim() == SUBPROTOCOL);
    if !offered {
        let mut e = ErrorResponse::new(Some(format!("offer the {SUBPROTOCOL} subprotocol")));
        *e.status_mut() = tungstenite::http::StatusCode::BAD_REQUEST;
        return Err(e);
    }
    resp.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        tungstenite::http::HeaderValue::from_static(SUBPROTOCOL),
    );
    Ok(resp)
}

fn serve_client(
    stream: TcpStream,
    shared: &Mutex<Shared>,
    stop: &AtomicBool,
    counters: &ServerCounters,
    settings: ServerSettings,
    name: &str,
) {
    let setup = stream
        .set_nonblocking(false)
        .and_then(|()| stream.set_read_timeout(Some(settings.io_timeout)))
        .and_then(|()| stream.set_write_timeout(Some(settings.io_timeout)))
        .and_then(|()| stream.set_nodelay(true));
    if setup.is_err() {
        counters.refused.fetch_add(1, Ordering::Relaxed);
        return;
    }
    let config = WebSocketConfig::default()
        .max_message_size(Some(MAX_CLIENT_MESSAGE_BYTES))
        .max_frame_size(Some(MAX_CLIENT_MESSAGE_BYTES));
    let mut ws = match tungstenite::accept_hdr_with_config(stream, choose_subprotocol, Some(config))
    {
        Ok(ws) => ws,
        Err(_) => {
            counters.refused.fetch_add(1, Ordering::Relaxed);
            return;
        }
    };
    // Reads from here on only poll: the loop alternates between the queue and the socket.
    if ws
        .get_ref()
        .set_read_timeout(Some(Duration::from_millis(10)))
        .is_err()
    {
        return;
    }
    let (tx, rx) = bounded(settings.queue_frames);
    let channels = {
        let mut s = lock(shared);
        s.clients.push(tx);
        s.channels.clone()
    };
    counters.clients_served.fetch_add(1, Ordering::Relaxed);
    let info = json!({
        "op": "serverInfo", "name": name, "capabilities": [], "supportedEncodings": [],
        "metadata": {}, "sessionId": format!("{}", crate::clock::monotonic_ns()),
    });
    let advert = json!({"op": "advertise", "channels": channels.iter().map(Channel::advert).collect::<Vec<_>>()});
    if send_text(&mut ws, &info).is_err() || send_text(&mut ws, &advert).is_err() {
        return;
    }
    let _ = client_loop(&mut ws, &rx, stop, counters);
    let _ = ws.close(None);
    let _ = ws.flush();
}

fn send_text(ws: &mut WebSocket<TcpStream>, v: &Value) -> tungstenite::Result<()> {
    ws.send(Message::text(v.to_string()))
}

fn status(ws: &mut WebSocket<TcpStream>, level: u8, message: &str) -> tungstenite::Result<()> {
    send_text(
        ws,
        &json!({"op": "status", "level": level, "message": message}),
    )
}

/// Serves one client until it leaves, errs, or the server stops.
fn client_loop(
    ws: &mut WebSocket<TcpStream>,
    rx: &Receiver<Frame>,
    stop: &AtomicBool,
    counters: &ServerCounters,
) -> tungstenite::Result<()> {
    // channel id → subscription id
    let mut subs: BTreeMap<u32, u32> = BTreeMap::new();
    while !stop.load(Ordering::Relaxed) {
        let mut wrote = false;
        for frame in rx.try_iter().take(1024) {
            match frame {
                Frame::Advertise(ch) => {
                    ws.write(Message::text(
                        json!({"op": "advertise", "channels": [ch.advert()]}).to_string(),
                    ))?;
                }
                Frame::Data {
                    channel,
                    log_ns,
                    payload,
                } => {
                    let Some(&sub) = subs.get(&channel) else {
                        continue;
                    };
                    let mut b = Vec::with_capacity(13 + payload.len());
                    b.push(OP_MESSAGE_DATA);
                    b.extend_from_slice(&sub.to_le_bytes());
                    b.extend_from_slice(&log_ns.to_le_bytes());
                    b.extend_from_slice(&payload);
                    ws.write(Message::binary(b))?;
                }
            }
            wrote = true;
        }
        if wrote {
            ws.flush()?;
        }
        match ws.read() {
            Ok(Message::Text(t)) => {
                if let Err(why) = handle_request(t.as_str(), &mut subs) {
                    counters.bad_requests.fetch_add(1, Ordering::Relaxed);
                    status(ws, 1, &why)?;
                }
            }
            Ok(Message::Binary(_)) => {
                counters.bad_requests.fetch_add(1, Ordering::Relaxed);
                status(
                    ws,
                    1,
                    "this server is read-only: binary client messages are ignored",
                )?;
            }
            Ok(Message::Close(_)) => return Ok(()),
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// Applies one client request; `Err(why)` for anything this server does not do.
fn handle_request(text: &str, subs: &mut BTreeMap<u32, u32>) -> Result<(), String> {
    let v: Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
    match v["op"].as_str() {
        Some("subscribe") => {
            let list = v["subscriptions"]
                .as_array()
                .ok_or("subscribe: `subscriptions` must be an array")?;
            for s in list {
                let (Some(id), Some(ch)) = (s["id"].as_u64(), s["channelId"].as_u64()) else {
                    return Err(
                        "subscribe: each subscription needs integer `id` and `channelId`".into(),
                    );
                };
                let (Ok(id), Ok(ch)) = (u32::try_from(id), u32::try_from(ch)) else {
                    return Err("subscribe: `id` and `channelId` must fit 32 bits".into());
                };
                if subs.values().any(|&x| x == id) {
                    return Err(format!("subscribe: subscription id {id} is in use"));
                }
                if subs.len() >= MAX_SUBSCRIPTIONS && !subs.contains_key(&ch) {
                    return Err(format!(
                        "subscribe: at most {MAX_SUBSCRIPTIONS} subscriptions"
                    ));
                }
                subs.insert(ch, id);
            }
            Ok(())
        }
        Some("unsubscribe") => {
            let ids = v["subscriptionIds"]
                .as_array()
                .ok_or("unsubscribe: `subscriptionIds` must be an array")?;
            for id in ids {
                let id = id.as_u64().ok_or("unsubscribe: ids must be integers")?;
                subs.retain(|_, s| u64::from(*s) != id);
            }
            Ok(())
        }
        Some(op) => Err(format!(
            "op `{op:.40}` is not supported: this server is read-only"
        )),
        None => Err("every request needs an `op`".into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subscribe_and_unsubscribe_keep_a_bounded_map() {
        let mut subs = BTreeMap::new();
        handle_request(
            r#"{"op":"subscribe","subscriptions":[{"id":7,"channelId":1}]}"#,
            &mut subs,
        )
        .unwrap();
        assert_eq!(subs.get(&1), Some(&7));
        let e = handle_request(
            r#"{"op":"subscribe","subscriptions":[{"id":7,"channelId":2}]}"#,
            &mut subs,
        )
        .unwrap_err();
        assert!(e.contains("in use"), "{e}");
        handle_request(r#"{"op":"unsubscribe","subscriptionIds":[7]}"#, &mut subs).unwrap();
        assert!(subs.is_empty());
        for bad in [
            "nope",
            "{}",
            r#"{"op":"advertise","channels":[]}"#,
            r#"{"op":"subscribe","subscriptions":[{"id":-1,"channelId":2}]}"#,
            r#"{"op":"subscribe","subscriptions":[{"id":99999999999,"channelId":2}]}"#,
            r#"{"op":"subscribe","subscriptions":7}"#,
        ] {
            assert!(handle_request(bad, &mut subs).is_err(), "{bad}");
        }
        for k in 0..MAX_SUBSCRIPTIONS as u32 {
            subs.insert(k, k);
        }
        let e = handle_request(
            r#"{"op":"subscribe","subscriptions":[{"id":5000,"channelId":5000}]}"#,
            &mut subs,
        )
        .unwrap_err();
        assert!(e.contains("at most"), "{e}");
    }
}
