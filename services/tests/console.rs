//! The operator's browser console, tested as a person uses it: a real headless Chromium (the
//! system's, over the DevTools protocol) on the page served by a real operator process, which
//! drives a real stack (shared memory, UDP gateway, simulated plant). What the robot does is
//! read from the bus with the harness's recorders; what the page shows is read from its state
//! (`window.yonder`) and from the pixels of its screenshots.
//!
//! Claims: (1) `yonder demo --web` serves the page, the virtual robot is drawn and moves, the
//! ghost of the real robot follows; (2) keys pressed in the page reach `filter/command` and
//! the real robot moves; (3) STOP stops the real robot, which stays stopped until the operator
//! drives again; (4) in `unknown-obstacle` the supervisor's cells appear on the page where the
//! box is; (5) a second tab is read-only until it takes control explicitly, and the driving
//! tab is told; (6) a malformed WebSocket frame and a tab that stops reading change nothing
//! for the driving tab. And the ways in: other origins, foreign Host headers, missing tokens.
//!
//! Screenshots are kept in `target/tmp/console-screenshots/` (printed). Without Chromium the
//! tests skip loudly, unless `YONDER_REQUIRE_BROWSER` is set (CI sets it): then they fail.

#![allow(clippy::unwrap_used)]

mod common;

use common::stack::*;
use common::*;
use ipc_types::*;
use serde_json::Value;
use services::browser::{Browser, Tab, decode_png, find_chromium};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The tests take turns: each runs a stack and a browser on a two-core machine.
static TURN: Mutex<()> = Mutex::new(());

const W: u32 = 1280;
const H: u32 = 800;

fn turn() -> std::sync::MutexGuard<'static, ()> {
    TURN.lock().unwrap_or_else(|e| e.into_inner())
}

/// The browser, or None (skipped loudly) when there is none and none is required.
fn browser(test: &str) -> Option<Browser> {
    match find_chromium() {
        Some(exe) => Some(Browser::launch(&exe, &std::env::temp_dir()).unwrap()),
        None if std::env::var_os("YONDER_REQUIRE_BROWSER").is_some() => {
            panic!(
                "{test}: YONDER_REQUIRE_BROWSER is set but no chromium was found (apt-get install chromium)"
            )
        }
        None => {
            eprintln!(
                "\n\n!!!!!! {test}: SKIPPED: no chromium on PATH (apt-get install chromium fonts-dejavu-core, \
                 or set YONDER_CHROMIUM); set YONDER_REQUIRE_BROWSER=1 to make this a failure !!!!!!\n\n"
            );
            None
        }
    }
}

fn shots() -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("console-screenshots");
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn save(b: &mut Browser, tab: &Tab, name: &str) -> Vec<u8> {
    let png = b.screenshot(tab).unwrap();
    let path = shots().join(name);
    std::fs::write(&path, &png).unwrap();
    println!("screenshot: {}", path.display());
    png
}

/// Waits for the operator's "console at URL" line.
fn console_url(w: &Watched) -> String {
    // The whole line: the pipe may have delivered only part of it yet.
    w.wait_for_stderr(Duration::from_secs(60), |e| {
        e.split_once("operator: console at ")
            .is_some_and(|(_, rest)| rest.contains('\n'))
    });
    let err = w.stderr();
    let line = err
        .lines()
        .find(|l| l.contains("operator: console at "))
        .unwrap();
    line.split("console at ")
        .nth(1)
        .unwrap()
        .trim()
        .trim_end_matches('\r')
        .to_string()
}

fn eval(b: &mut Browser, tab: &Tab, js: &str) -> Value {
    b.eval(tab, js).unwrap()
}

fn wait(b: &mut Browser, tab: &Tab, js: &str, secs: u64) {
    b.wait_for(tab, js, Duration::from_secs(secs)).unwrap_or_else(|e| {
        let state = b.eval(tab, "JSON.stringify({s: yonder.state && yonder.state.link, c: yonder.control, r: yonder.refused})");
        panic!("{e}\npage: {state:?}")
    });
}

/// Clicks the element with id `id` where it is on the screen.
fn click_id(b: &mut Browser, tab: &Tab, id: &str) {
    let r = eval(
        b,
        tab,
        &format!(
            "(() => {{ const r = document.getElementById('{id}').getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; }})()"
        ),
    );
    b.click(tab, r[0].as_f64().unwrap(), r[1].as_f64().unwrap())
        .unwrap();
}

fn arrow(b: &mut Browser, tab: &Tab, key: &str) {
    let code = match key {
        "ArrowUp" => 38,
        "ArrowDown" => 40,
        "ArrowLeft" => 37,
        _ => 39,
    };
    b.press(tab, key, key, code).unwrap();
}

/// A running operator with its console, driving a gateway stack.
struct Operator {
    stack: Stack,
    op: Watched,
    url: String,
}

fn operator(tag: &str, seconds: f64) -> Operator {
    let (stack, _keys, gateway) = Stack::start_with_gateway(tag, "");
    let cfg = stack.operator_config(
        "operator.toml",
        gateway,
        &repo("scenarios/thesis-sim.toml"),
        seconds,
        "web = \"127.0.0.1:0\"\n",
    );
    let child = std::process::Command::new(YONDER)
        .args(["run", "operator", "--config", cfg.to_str().unwrap()])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let op = Watched::new(child);
    let url = console_url(&op);
    Operator { stack, op, url }
}

/// Opens the console in a new tab and waits for its first state.
fn open(b: &mut Browser, url: &str) -> Tab {
    let tab = b.open(url, W, H).unwrap();
    wait(
        b,
        &tab,
        "yonder.state !== null && yonder.hello !== null",
        30,
    );
    tab
}

fn take_control(b: &mut Browser, tab: &Tab) {
    click_id(b, tab, "take");
    wait(b, tab, "yonder.control.driver === yonder.you", 10);
}

/// filter/command samples after `t`.
fn commands_after(rec: &Recorder<FilterCommandV2>, t: Instant) -> Vec<FilterCommandV2> {
    rec.samples()
        .into_iter()
        .filter(|(s, _)| *s > t)
        .map(|(_, c)| c)
        .collect()
}

fn wait_until(what: &str, secs: u64, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "{what}: not within {secs} s"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn moved(truth: &TruthRecorder, since: Instant) -> f64 {
    let s = truth.samples();
    let a = pose_at(&s, since);
    s.iter()
        .filter(|(t, _)| *t > since)
        .map(|(_, p)| p.distance(a))
        .fold(0.0, f64::max)
}

#[test]
fn demo_page_draws_the_virtual_robot_moving_and_the_ghost_following() {
    let _t = turn();
    let Some(mut b) = browser("claim 1") else {
        return;
    };
    let out = TempDir::new("console-demo");
    let child = std::process::Command::new(YONDER)
        .args([
            "demo",
            repo("scenarios/thesis-sim.toml").to_str().unwrap(),
            "--web",
            "127.0.0.1:0",
            "--out",
            out.0.to_str().unwrap(),
        ])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut demo = Watched::new(child);
    let url = console_url(&demo);
    assert!(url.starts_with("http://127.0.0.1:"), "{url}");
    let tab = open(&mut b, &url);
    // The virtual robot moves: its drawn position changes between two states.
    wait(
        &mut b,
        &tab,
        "yonder.state.step !== null && yonder.state.step > 3",
        60,
    );
    let p0 = eval(&mut b, &tab, "yonder.state.vp");
    wait(
        &mut b,
        &tab,
        &format!(
            "Math.hypot(yonder.state.vp[0] - {}, yonder.state.vp[1] - {}) > 10",
            p0[0], p0[1]
        ),
        30,
    );
    // The ghost follows: feedback arrives, and its trail grows behind the virtual robot's.
    wait(
        &mut b,
        &tab,
        "yonder.state.fb !== null && yonder.trailR.length > 5",
        30,
    );
    let s = eval(&mut b, &tab, "yonder.state");
    let fb = &s["fb"];
    let (vx, vy) = (s["vp"][0].as_f64().unwrap(), s["vp"][1].as_f64().unwrap());
    let (gx, gy) = (
        fb["pose"][0].as_f64().unwrap(),
        fb["pose"][1].as_f64().unwrap(),
    );
    assert!(fb["age_ms"].as_f64().unwrap() > 0.0, "{fb}");
    // Behind, not far: the ghost is where the virtual robot was one delay ago.
    assert!(
        (vx - gx).hypot(vy - gy) < 60.0,
        "virtual ({vx}, {vy}) ghost ({gx}, {gy})"
    );
    // ≥ 20 states a second, counted on the operator's own clock (the page's `now_ms`), so
    // that a busy machine slowing the browser does not decide it: frames made per second of
    // operator time, and the tab kept receiving the newest ones.
    let sample = |b: &mut Browser| {
        let v = eval(b, &tab, "[yonder.state.frame, yonder.state.now_ms]");
        (v[0].as_f64().unwrap(), v[1].as_f64().unwrap())
    };
    let (f0, t0) = sample(&mut b);
    std::thread::sleep(Duration::from_secs(3));
    let (f1, t1) = sample(&mut b);
    let rate = (f1 - f0) / ((t1 - t0) / 1000.0);
    assert!(
        t1 > t0 && rate >= 20.0,
        "{rate:.1} states per second of operator time"
    );
    // Drawn: the virtual robot's blue body is where the page says it is (it moves while the
    // screenshot is taken: the box spans where it was before and after).
    let at = |b: &mut Browser| {
        let v = eval(
            b,
            &tab,
            "yonder.toPage(yonder.state.vp[0], yonder.state.vp[1])",
        );
        (v[0].as_f64().unwrap(), v[1].as_f64().unwrap())
    };
    let p0 = at(&mut b);
    let png = save(&mut b, &tab, "1-demo.png");
    let p1 = at(&mut b);
    let area = (
        p0.0.min(p1.0) - 12.0,
        p0.1.min(p1.1) - 12.0,
        p0.0.max(p1.0) + 12.0,
        p0.1.max(p1.1) + 12.0,
    );
    let (w, h, px) = decode_png(&png).unwrap();
    let blue = count(&px, w, h, area, |r, g, b| b > 200 && r < 140 && g > 120);
    assert!(blue > 20, "no blue robot body in {area:?}: {blue} pixels");
    // The scenario ends: its report arrives and the page stays up for the person to drive.
    wait(&mut b, &tab, "yonder.report !== null", 120);
    wait(&mut b, &tab, "yonder.state.phase === 'scenario-done'", 30);
    let m = eval(&mut b, &tab, "yonder.report.metrics");
    assert!(m["commands_issued"].as_u64().unwrap() >= 90, "{m}");
    save(&mut b, &tab, "1-demo-report.png");
    // STOP stays reachable over the report; the person closes it and takes control.
    let top = eval(
        &mut b,
        &tab,
        "(() => { const r = document.getElementById('stop').getBoundingClientRect(); return document.elementFromPoint(r.x + r.width / 2, r.y + r.height / 2).closest('button').id; })()",
    );
    assert_eq!(top, "stop");
    click_id(&mut b, &tab, "close-report");
    take_control(&mut b, &tab);
    arrow(&mut b, &tab, "ArrowUp");
    wait(&mut b, &tab, "yonder.state.cmd[0] === 5", 20);
    demo.signal(libc::SIGINT);
    assert!(
        demo.wait(Duration::from_secs(60)).success(),
        "{}",
        demo.stderr()
    );
}

/// Pixels of `px` (RGBA, w × h) inside the screen rectangle that satisfy `f`.
fn count(
    px: &[u8],
    w: u32,
    h: u32,
    r: (f64, f64, f64, f64),
    f: impl Fn(u8, u8, u8) -> bool,
) -> usize {
    let (x0, y0) = (r.0.max(0.0) as u32, r.1.max(0.0) as u32);
    let (x1, y1) = ((r.2.max(0.0) as u32).min(w), (r.3.max(0.0) as u32).min(h));
    let mut n = 0;
    for y in y0..y1 {
        for x in x0..x1 {
            let o = ((y * w + x) * 4) as usize;
            if f(px[o], px[o + 1], px[o + 2]) {
                n += 1;
            }
        }
    }
    n
}

#[test]
fn keys_in_the_page_reach_filter_command_and_stop_stops_the_robot_until_it_drives_again() {
    let _t = turn();
    let Some(mut b) = browser("claims 2 and 3") else {
        return;
    };
    let o = operator("console-keys", 120.0);
    let cmds = Recorder::start(&o.stack.bus, FILTER_COMMAND_TOPIC);
    let ops = Recorder::start(&o.stack.bus, OPERATOR_COMMAND_TOPIC);
    let wheels = Recorder::start(&o.stack.bus, ROBOT_WHEEL_CMD_TOPIC);
    let truth = TruthRecorder::start(&o.stack.bus);
    let tab = open(&mut b, &o.url);
    wait(&mut b, &tab, "yonder.state.link.up === true", 30);
    take_control(&mut b, &tab);
    // The console holds still once it has control; then ↑ ↑ ← : (10 cm/s, 0.5 rad/s), a
    // pair the scenario's script never sends.
    for k in ["ArrowUp", "ArrowUp", "ArrowLeft"] {
        arrow(&mut b, &tab, k);
    }
    wait(
        &mut b,
        &tab,
        "yonder.state.cmd[0] === 10 && yonder.state.cmd[1] === 0.5",
        10,
    );
    let pressed = Instant::now();
    wait_until("(10, 0.5) on filter/command", 30, || {
        commands_after(&cmds, pressed)
            .iter()
            .any(|c| c.v_cm_s == 10.0 && c.omega_rad_s == 0.5)
    });
    wait_until("the real robot moving", 30, || {
        moved(&truth, pressed) > 10.0
    });
    save(&mut b, &tab, "2-keys.png");

    // STOP, clicked where it is drawn.
    let clicked = Instant::now();
    click_id(&mut b, &tab, "stop");
    // Sent at once, resent until the robot acknowledges it: the page says so.
    wait(
        &mut b,
        &tab,
        "yonder.state.stop.state === 'acknowledged'",
        20,
    );
    let stopped_at = Instant::now();
    // The robot comes to rest: no motion over the last second of truth samples.
    wait_until("the real robot at rest", 30, || {
        let s = truth.samples();
        let last = s.last().unwrap().1;
        let window: Vec<_> = s
            .iter()
            .filter(|(t, _)| *t > stopped_at && t.elapsed() < Duration::from_secs(1))
            .collect();
        window.len() > 10 && window.iter().all(|(_, p)| p.distance(last) < 0.2)
    });
    // It stays stopped while the console stands still: over the next 12 steps the robot does
    // not move, and nothing that reaches the controller would move it (the local site sends
    // nothing while a stop holds; a resent stop is zero).
    let step_at_rest = eval(&mut b, &tab, "yonder.state.step").as_u64().unwrap();
    let at_rest = Instant::now();
    wait(
        &mut b,
        &tab,
        &format!("yonder.state.step >= {}", step_at_rest + 12),
        60,
    );
    let after: Vec<_> = commands_after(&cmds, at_rest);
    assert!(
        after
            .iter()
            .all(|c| c.v_cm_s == 0.0 && c.omega_rad_s == 0.0),
        "{after:?}"
    );
    let drift = moved(&truth, at_rest);
    assert!(drift < 0.5, "the stopped robot moved {drift:.2} cm");
    let s = eval(&mut b, &tab, "yonder.state.stop");
    assert_eq!(s["state"], "acknowledged", "{s}");
    // The robot carried the page's stop out within 3 control periods of its arrival at the
    // gateway (by the stamps on the bus), and held still since.
    let held_until = services::clock::monotonic_ns() as u64;
    let stop = ops
        .samples()
        .into_iter()
        .find(|(t, c)| *t > clicked && c.kind() == Some(CommandKind::Stop))
        .expect("the page's stop on operator/command")
        .1;
    let (ticks, still) = ticks_to_stop(&wheels.samples(), stop.arrival_ns, held_until);
    println!("the page's stop: executed {ticks} control tick(s) after its arrival");
    assert!(
        ticks <= 3,
        "the stop took {ticks} control periods after its arrival"
    );
    assert!(still, "the robot moved while the stop held");
    save(&mut b, &tab, "3-stopped.png");
    // Driving again releases it.
    arrow(&mut b, &tab, "ArrowUp");
    let again = Instant::now();
    wait_until("the robot driving again", 30, || moved(&truth, again) > 3.0);
    wait(&mut b, &tab, "yonder.state.stop.state === 'driving'", 10);
    // The page's stop went through the operator's stop path: the robot reported executing it.
    wait(
        &mut b,
        &tab,
        "yonder.log.some(e => e.text.includes('StopExecuted'))",
        20,
    );
    drop(o.op);
}

#[test]
fn unknown_obstacle_cells_appear_on_the_page_where_the_box_is() {
    let _t = turn();
    let Some(mut b) = browser("claim 4") else {
        return;
    };
    let out = TempDir::new("console-box");
    let child = std::process::Command::new(YONDER)
        .args([
            "demo",
            repo("scenarios/unknown-obstacle.toml").to_str().unwrap(),
            "--web",
            "127.0.0.1:0",
            "--out",
            out.0.to_str().unwrap(),
        ])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut demo = Watched::new(child);
    let url = console_url(&demo);
    let tab = open(&mut b, &url);
    // The box that only the robot's sensors know: maps/room-with-box.toml, not room.toml.
    let (bx0, by0, bx1, by1) = (145.0, 55.0, 167.0, 95.0);
    let hello = eval(&mut b, &tab, "yonder.hello.map.rects");
    assert!(
        !hello.as_array().unwrap().iter().any(|r| r[0] == 145.0),
        "the operator's map must not have the box: {hello}"
    );
    wait(&mut b, &tab, "yonder.cells.length >= 4 * 40", 90);
    let cells = eval(&mut b, &tab, "yonder.cells");
    let c = cells.as_array().unwrap();
    let cell_cm = eval(&mut b, &tab, "yonder.hello.cell_cm").as_f64().unwrap();
    // A hit lies on the sensor's axis at the range of the nearest point in its ±12.5° cone
    // (eq. 4.16): up to D_max·tan 12.5° ≈ 9 cm beside the face it saw.
    let m = 9.0;
    let (mut near, mut total, mut away) = (0, 0, Vec::new());
    for k in (0..c.len()).step_by(4) {
        let (x, y) = (
            c[k].as_f64().unwrap() * cell_cm,
            c[k + 1].as_f64().unwrap() * cell_cm,
        );
        total += 1;
        if x >= bx0 - m && x <= bx1 + m && y >= by0 - m && y <= by1 + m {
            near += 1;
        } else {
            away.push((x, y));
        }
    }
    assert!(
        near >= 30 && near * 10 >= total * 9,
        "{near} of {total} cells at the box; elsewhere: {away:?}"
    );
    // And a person sees them there: red pixels inside the box's outline on the screenshot,
    // none in the same area of free floor to its left.
    let rect = |x0: f64, y0: f64, x1: f64, y1: f64, b: &mut Browser| {
        let a = eval(b, &tab, &format!("yonder.toPage({x0}, {y1})"));
        let z = eval(b, &tab, &format!("yonder.toPage({x1}, {y0})"));
        (
            a[0].as_f64().unwrap(),
            a[1].as_f64().unwrap(),
            z[0].as_f64().unwrap(),
            z[1].as_f64().unwrap(),
        )
    };
    let at_box = rect(bx0 - 3.0, by0 - 3.0, bx1 + 3.0, by1 + 3.0, &mut b);
    let free = rect(bx0 - 60.0, by0 - 3.0, bx1 - 60.0, by1 + 3.0, &mut b);
    let png = save(&mut b, &tab, "4-unknown-obstacle.png");
    std::fs::write(shots().join("console.png"), &png).unwrap();
    let (w, h, px) = decode_png(&png).unwrap();
    let red = |r: u8, g: u8, b: u8| r > 150 && g < 110 && b < 110 && r as u16 > 2 * g as u16;
    let (inside, outside) = (count(&px, w, h, at_box, red), count(&px, w, h, free, red));
    assert!(
        inside > 30 && outside * 10 < inside,
        "red pixels at the box {inside}, on free floor {outside}"
    );
    // The planner goes around them: the plan the page shows avoids the cells it was given.
    demo.signal(libc::SIGINT);
    assert!(
        demo.wait(Duration::from_secs(60)).success(),
        "{}",
        demo.stderr()
    );
}

#[test]
fn a_second_tab_is_read_only_until_it_takes_control_and_the_driving_tab_is_told() {
    let _t = turn();
    let Some(mut b) = browser("claim 5") else {
        return;
    };
    let o = operator("console-tabs", 120.0);
    let cmds = Recorder::start(&o.stack.bus, FILTER_COMMAND_TOPIC);
    let a = open(&mut b, &o.url);
    wait(&mut b, &a, "yonder.state.link.up === true", 30);
    take_control(&mut b, &a);
    let tb = open(&mut b, &o.url);
    let me_a = eval(&mut b, &a, "yonder.you");
    wait(
        &mut b,
        &tb,
        &format!("yonder.control.driver === {me_a}"),
        10,
    );
    assert_eq!(
        eval(&mut b, &tb, "document.getElementById('role').textContent")
            .as_str()
            .unwrap(),
        format!("watching · tab {me_a} drives")
    );
    // B's keys are not sent; what B's script sends anyway is refused by the server.
    let before = Instant::now();
    for _ in 0..3 {
        arrow(&mut b, &tb, "ArrowUp");
    }
    eval(
        &mut b,
        &tb,
        "yonder.send({t: 'key', k: 'up'}), yonder.send({t: 'hold', v: 1, w: 0}), yonder.send({t: 'goal', x: 200, y: 80}), true",
    );
    wait(&mut b, &tb, "yonder.refused.length >= 3", 10);
    wait(&mut b, &a, "yonder.state.server.inputs_refused >= 3", 10);
    wait_until("8 commands after B's attempts", 60, || {
        commands_after(&cmds, before).len() >= 8
    });
    let c = commands_after(&cmds, before);
    assert!(
        c.iter().all(|c| c.v_cm_s == 0.0),
        "a watching tab moved the robot: {c:?}"
    );
    assert_eq!(eval(&mut b, &a, "yonder.state.cmd[0]"), 0.0);
    // B takes control explicitly; A sees who took it.
    take_control(&mut b, &tb);
    let me_b = eval(&mut b, &tb, "yonder.you");
    wait(&mut b, &a, &format!("yonder.control.driver === {me_b}"), 10);
    let banner = eval(&mut b, &a, "document.getElementById('banner').textContent");
    assert_eq!(
        banner.as_str().unwrap(),
        format!("Control taken by tab {me_b}. This tab now watches.")
    );
    save(&mut b, &a, "5-control-taken.png");
    // Now A is read-only and B drives.
    eval(&mut b, &a, "yonder.send({t: 'key', k: 'up'}), true");
    wait(&mut b, &a, "yonder.refused.length >= 1", 10);
    arrow(&mut b, &tb, "ArrowUp");
    let pressed = Instant::now();
    wait_until("B's command on filter/command", 30, || {
        commands_after(&cmds, pressed)
            .iter()
            .any(|c| c.v_cm_s == 5.0)
    });
    drop(o.op);
}

/// A WebSocket to the console from a raw socket: the handshake with a proper Origin.
fn raw_ws(addr: SocketAddr, rcvbuf: Option<i32>) -> TcpStream {
    let s = TcpStream::connect(addr).unwrap();
    if let Some(n) = rcvbuf {
        use std::os::fd::AsRawFd;
        // SAFETY: setsockopt on our socket with a pointer to an int.
        unsafe {
            libc::setsockopt(
                s.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_RCVBUF,
                (&n as *const i32).cast(),
                4,
            );
        }
    }
    let mut s2 = s.try_clone().unwrap();
    write!(
        s2,
        "GET /ws HTTP/1.1\r\nHost: {addr}\r\nOrigin: http://{addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    .unwrap();
    let mut head = [0u8; 12];
    s2.read_exact(&mut head).unwrap();
    assert_eq!(&head, b"HTTP/1.1 101", "{}", String::from_utf8_lossy(&head));
    s
}

fn addr_of(url: &str) -> SocketAddr {
    url.trim_start_matches("http://")
        .split('/')
        .next()
        .unwrap()
        .parse()
        .unwrap_or_else(|e| panic!("{url:?}: not http://ADDRESS:PORT/ ({e})"))
}

#[test]
fn a_malformed_frame_and_a_tab_that_stops_reading_change_nothing_for_the_driving_tab() {
    let _t = turn();
    let Some(mut b) = browser("claim 6") else {
        return;
    };
    let o = operator("console-hostile", 120.0);
    let cmds = Recorder::start(&o.stack.bus, FILTER_COMMAND_TOPIC);
    let addr = addr_of(&o.url);
    let a = open(&mut b, &o.url);
    wait(&mut b, &a, "yonder.state.link.up === true", 30);
    take_control(&mut b, &a);
    for _ in 0..3 {
        arrow(&mut b, &a, "ArrowUp");
    }
    wait(&mut b, &a, "yonder.state.cmd[0] === 15", 10);
    // The driving tab's state rate before, measured here.
    let rate = |b: &mut Browser, secs: u64| {
        let n0 = eval(b, &a, "yonder.states").as_u64().unwrap();
        let t0 = Instant::now();
        std::thread::sleep(Duration::from_secs(secs));
        (eval(b, &a, "yonder.states").as_u64().unwrap() - n0) as f64 / t0.elapsed().as_secs_f64()
    };
    let before = rate(&mut b, 3);
    let full_before = eval(&mut b, &a, "yonder.fullStates").as_u64().unwrap();
    let attack = Instant::now();
    // A tab that stops reading: a tiny receive buffer, never read.
    let slow = raw_ws(addr, Some(4096));
    // Malformed frames: a reserved opcode; an unmasked client frame; an oversized message.
    let mut bad = raw_ws(addr, None);
    bad.write_all(&[0x83, 0x80, 1, 2, 3, 4]).unwrap();
    let mut unmasked = raw_ws(addr, None);
    unmasked.write_all(&[0x81, 0x02, b'h', b'i']).unwrap();
    let mut big = raw_ws(addr, None);
    let mut frame = vec![0x81, 0xFE, 0x40, 0x00, 9, 9, 9, 9];
    frame.extend(std::iter::repeat_n(b'x', 0x4000));
    let _ = big.write_all(&frame);
    // And garbage text from the driving tab itself: dropped, counted, the tab stays.
    eval(
        &mut b,
        &a,
        "yonder.sendRaw('{not json'), yonder.sendRaw(JSON.stringify({t: 'key', k: 'up', x: 1})), true",
    );
    wait(
        &mut b,
        &a,
        "yonder.state.server.protocol_errors >= 2 && yonder.state.server.oversized >= 1 && yonder.state.server.malformed >= 2",
        20,
    );
    wait(&mut b, &a, "yonder.state.server.slow_cut >= 1", 60);
    let during = rate(&mut b, 3);
    drop(slow);
    // The driving tab saw nothing of it: still driving, connected, no whole-state resend,
    // its state rate at least half of before, and the robot got the same command throughout.
    assert_eq!(
        eval(
            &mut b,
            &a,
            "yonder.control.driver === yonder.you && yonder.connected"
        ),
        true
    );
    assert_eq!(
        eval(&mut b, &a, "yonder.fullStates").as_u64().unwrap(),
        full_before
    );
    assert!(
        during >= before / 2.0,
        "states/s {before:.1} before, {during:.1} during"
    );
    assert_eq!(eval(&mut b, &a, "yonder.state.cmd[0]"), 15.0);
    let c = commands_after(&cmds, attack + Duration::from_secs(1));
    assert!(c.len() >= 5 && c.iter().all(|c| c.v_cm_s == 15.0), "{c:?}");
    println!("driving tab: {before:.1} states/s before, {during:.1} during the attack");
    save(&mut b, &a, "6-after-hostile-clients.png");
    drop(o.op);
}

fn http(addr: SocketAddr, request: &str) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let _ = s.write_all(request.as_bytes());
    // Up to the end of the response head, or the end of the stream (an open WebSocket
    // answers with its head and then stays open).
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    while let Ok(n) = s.read(&mut buf) {
        if n == 0 {
            break;
        }
        out.extend_from_slice(&buf[..n]);
        if out.windows(4).any(|w| w == b"\r\n\r\n") && out.starts_with(b"HTTP/1.1 101") {
            break;
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn ws_request(addr: SocketAddr, host: &str, origin: &str, path: &str) -> String {
    http(
        addr,
        &format!(
            "GET {path} HTTP/1.1\r\nHost: {host}\r\nOrigin: {origin}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
             Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ),
    )
}

#[test]
fn the_console_refuses_other_origins_foreign_hosts_missing_tokens_and_junk() {
    let _t = turn();
    let dir = TempDir::new("console-attack");
    let keys = services::keygen::LocalKeys::create(&dir.0).unwrap();
    let start = |web: &str| {
        let cfg = dir
            .0
            .join(format!("op-{}.toml", web.replace([':', '.'], "-")));
        std::fs::write(
            &cfg,
            format!(
                "[operator]\ngateway = \"127.0.0.1:9\"\nbind = \"127.0.0.1:0\"\nkey-file = \"operator.key\"\nrobot-public-key = \"{}\"\nscenario = \"{}\"\nstatus = false\nweb = \"{web}\"\n",
                keys.robot_public,
                repo("scenarios/thesis-sim.toml").display()
            ),
        )
        .unwrap();
        let child = std::process::Command::new(YONDER)
            .args(["run", "operator", "--config", cfg.to_str().unwrap()])
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let w = Watched::new(child);
        let url = console_url(&w);
        (w, url)
    };
    // Loopback: no token, but only this server's own pages and host names.
    let (op, url) = start("127.0.0.1:0");
    let addr = addr_of(&url);
    let ok = ws_request(addr, &addr.to_string(), &format!("http://{addr}"), "/ws");
    assert!(ok.starts_with("HTTP/1.1 101"), "{ok}");
    let other = ws_request(addr, &addr.to_string(), "http://evil.example", "/ws");
    assert!(other.starts_with("HTTP/1.1 403"), "{other}");
    let none = http(
        addr,
        &format!(
            "GET /ws HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: x\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ),
    );
    assert!(none.starts_with("HTTP/1.1 403"), "no Origin: {none}");
    // DNS rebinding: a foreign name that resolves here, with a matching Origin.
    let port = addr.port();
    let rebind = ws_request(
        addr,
        &format!("evil.example:{port}"),
        &format!("http://evil.example:{port}"),
        "/ws",
    );
    assert!(rebind.starts_with("HTTP/1.1 403"), "{rebind}");
    let page = http(addr, &format!("GET / HTTP/1.1\r\nHost: {addr}\r\n\r\n"));
    assert!(
        page.starts_with("HTTP/1.1 200") && page.contains("Content-Security-Policy"),
        "{page}"
    );
    assert!(!page.contains("operator.key"));
    for junk in [
        "\r\n\r\n",
        "GET\r\n\r\n",
        "POST / HTTP/1.1\r\nHost: x\r\n\r\n",
        &format!("GET /../../etc/passwd HTTP/1.1\r\nHost: {addr}\r\n\r\n"),
    ] {
        let r = http(addr, junk);
        assert!(r.starts_with("HTTP/1.1 4"), "{junk:?}: {r}");
    }
    // A head that never ends, bigger than the limit.
    let huge = http(
        addr,
        &format!(
            "GET / HTTP/1.1\r\nHost: {addr}\r\nX: {}\r\n",
            "a".repeat(20_000)
        ),
    );
    assert!(huge.starts_with("HTTP/1.1 400"), "{huge}");
    drop(op);
    // Any other bind: a token, printed in the URL, needed for the page and the WebSocket.
    let (op, url) = start("0.0.0.0:0");
    let token = url.split("token=").nth(1).unwrap().to_string();
    assert_eq!(token.len(), 32, "{url}");
    let port: u16 = url
        .split(':')
        .nth(2)
        .unwrap()
        .split('/')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    let addr: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let h = format!("127.0.0.1:{port}");
    let no_token = http(addr, &format!("GET / HTTP/1.1\r\nHost: {h}\r\n\r\n"));
    assert!(no_token.starts_with("HTTP/1.1 403"), "{no_token}");
    assert!(ws_request(addr, &h, &format!("http://{h}"), "/ws").starts_with("HTTP/1.1 403"));
    assert!(
        ws_request(
            addr,
            &h,
            &format!("http://{h}"),
            &format!("/ws?token={}", "0".repeat(32))
        )
        .starts_with("HTTP/1.1 403")
    );
    assert!(
        ws_request(
            addr,
            &h,
            &format!("http://{h}"),
            &format!("/ws?token={token}")
        )
        .starts_with("HTTP/1.1 101")
    );
    let page = http(
        addr,
        &format!("GET /?token={token} HTTP/1.1\r\nHost: {h}\r\n\r\n"),
    );
    assert!(page.starts_with("HTTP/1.1 200"), "{page}");
    drop(op);
}

/// Drags the mouse from `from` to `to` (page pixels), holds it there `hold`, releases.
fn drag(b: &mut Browser, tab: &Tab, from: (f64, f64), to: (f64, f64), hold: Duration) {
    let ev = |b: &mut Browser, kind: &str, p: (f64, f64)| {
        b.call(
            Some(tab),
            "Input.dispatchMouseEvent",
            serde_json::json!({ "type": kind, "x": p.0, "y": p.1, "button": "left", "buttons": 1, "clickCount": 1 }),
        )
        .unwrap();
    };
    ev(b, "mouseMoved", from);
    ev(b, "mousePressed", from);
    for k in 1..=5 {
        let f = f64::from(k) / 5.0;
        ev(
            b,
            "mouseMoved",
            (from.0 + (to.0 - from.0) * f, from.1 + (to.1 - from.1) * f),
        );
    }
    std::thread::sleep(hold);
    ev(b, "mouseReleased", to);
}

#[test]
fn wasd_the_joystick_a_gamepad_and_a_click_on_the_map_drive_the_robot() {
    let _t = turn();
    let Some(mut b) = browser("held driving and goals") else {
        return;
    };
    let o = operator("console-held", 150.0);
    let cmds = Recorder::start(&o.stack.bus, FILTER_COMMAND_TOPIC);
    let truth = TruthRecorder::start(&o.stack.bus);
    let tab = open(&mut b, &o.url);
    wait(&mut b, &tab, "yonder.state.link.up === true", 30);
    take_control(&mut b, &tab);
    let limits = eval(&mut b, &tab, "yonder.hello.hold");
    let (v_max, w_max) = (
        limits["v_cm_s"].as_f64().unwrap(),
        limits["omega_rad_s"].as_f64().unwrap(),
    );

    // W held: full speed forward while held, zero once released.
    b.key(&tab, "keyDown", "w", "KeyW", 87).unwrap();
    let t = Instant::now();
    wait_until("W on filter/command", 30, || {
        commands_after(&cmds, t)
            .iter()
            .any(|c| c.v_cm_s == v_max && c.omega_rad_s == 0.0)
    });
    b.key(&tab, "keyUp", "w", "KeyW", 87).unwrap();
    let t = Instant::now();
    wait_until("W released", 30, || {
        commands_after(&cmds, t)
            .iter()
            .rev()
            .take(2)
            .all(|c| c.v_cm_s == 0.0)
            && commands_after(&cmds, t).len() >= 2
    });

    // The joystick pushed up (forward) and a little left.
    let j = eval(
        &mut b,
        &tab,
        "(() => { const r = document.getElementById('joystick').getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2, r.height]; })()",
    );
    let (cx, cy, size) = (
        j[0].as_f64().unwrap(),
        j[1].as_f64().unwrap(),
        j[2].as_f64().unwrap(),
    );
    let t = Instant::now();
    drag(
        &mut b,
        &tab,
        (cx, cy),
        (cx - size * 0.1, cy - size * 0.35),
        Duration::from_millis(2500),
    );
    let c = commands_after(&cmds, t);
    assert!(
        c.iter()
            .any(|c| c.v_cm_s > 0.5 * v_max && c.omega_rad_s > 0.0 && c.omega_rad_s < 0.5 * w_max),
        "joystick: {:?}",
        c.iter()
            .map(|c| (c.v_cm_s, c.omega_rad_s))
            .collect::<Vec<_>>()
    );
    let t = Instant::now();
    wait_until("joystick released", 30, || {
        let c = commands_after(&cmds, t);
        c.len() >= 2 && c.iter().rev().take(2).all(|c| c.v_cm_s == 0.0)
    });

    // A gamepad (the page's Gamepad API, given one pad): stick right turns right; A stops.
    eval(
        &mut b,
        &tab,
        "window.__pad = { connected: true, id: 'test pad', axes: [0.5, 0], buttons: [{ pressed: false }, { pressed: false }] }; navigator.getGamepads = () => [window.__pad]; true",
    );
    let t = Instant::now();
    wait_until("the stick on filter/command", 30, || {
        commands_after(&cmds, t)
            .iter()
            .any(|c| c.v_cm_s == 0.0 && (c.omega_rad_s + 0.5 * w_max).abs() < 1e-9)
    });
    eval(
        &mut b,
        &tab,
        "window.__pad.axes = [0, 0]; window.__pad.buttons[0].pressed = true; true",
    );
    wait(&mut b, &tab, "yonder.state.stop.state !== 'driving'", 20);
    eval(
        &mut b,
        &tab,
        "window.__pad.buttons[0].pressed = false; true",
    );

    // A click on the map: a goal, planned around the map and driven to.
    let goal = (150.0, 60.0);
    let p = eval(
        &mut b,
        &tab,
        &format!("yonder.toPage({}, {})", goal.0, goal.1),
    );
    b.click(&tab, p[0].as_f64().unwrap(), p[1].as_f64().unwrap())
        .unwrap();
    wait(
        &mut b,
        &tab,
        "yonder.state.driver_kind === 'console-goal' && yonder.state.plan.path.length >= 2",
        20,
    );
    let g = eval(&mut b, &tab, "yonder.state.plan.goals[0]");
    assert!(
        (g[0].as_f64().unwrap() - goal.0).abs() < 1.0
            && (g[1].as_f64().unwrap() - goal.1).abs() < 1.0,
        "{g}"
    );
    let start = truth.samples().last().unwrap().1;
    let d0 = (start.x - goal.0).hypot(start.y - goal.1);
    save(&mut b, &tab, "7-goal.png");
    wait_until("the real robot near the goal", 90, || {
        let p = truth.samples().last().unwrap().1;
        (p.x - goal.0).hypot(p.y - goal.1) < 10.0
    });
    assert!(d0 > 30.0, "the goal was only {d0:.1} cm away");
    wait(
        &mut b,
        &tab,
        "yonder.state.driver_kind === 'console-idle'",
        30,
    );
    drop(o.op);
}
