//! Finding 5 of issue 12: `yonder run operator` says what is wrong and exits non-zero when no
//! session with the robot comes up: a robot key other than the gateway's (no answer: the
//! gateway answers only handshakes made for its key), this operator's key not on the robot's
//! allow list (refused), nothing listening at the gateway's address, port 0, an IPv6 gateway
//! with an IPv4 bind. Each message names the problem and what to do, and the run prints the
//! robot key fingerprint it expects. (That the message comes within `link-timeout-ms` is a
//! matter of the operator's own clock: `operator::tests` checks it with an injected one.)
//!
//! On the code before the handshake every case showed "link DOWN" for the whole run, reported
//! "0/30 commands executed" and exited 0.

#![allow(clippy::unwrap_used)]

mod common;

use common::stack::*;
use common::{TempDir, repo, run_yonder};
use services::keygen::write_keypair;
use services::link::PublicKey;
use std::net::UdpSocket;
use std::path::Path;
use std::time::Duration;

fn operator_file(dir: &Path, name: &str, gateway: &str, bind: &str, robot: &PublicKey) -> String {
    let path = dir.join(name);
    std::fs::write(
        &path,
        format!(
            "[operator]\ngateway = \"{gateway}\"\nbind = \"{bind}\"\nkey-file = \"operator.key\"\n\
             robot-public-key = \"{robot}\"\nscenario = \"{}\"\nduration-s = 2.0\ndrain-s = 0.5\n\
             link-timeout-ms = 500\nstatus = false\n",
            repo("scenarios/thesis-sim.toml").display()
        ),
    )
    .unwrap();
    path.to_str().unwrap().to_owned()
}

/// Runs the operator on `config`; returns (exit code, stderr).
fn run_operator(config: &str) -> (Option<i32>, String) {
    let (status, out, err) = run_yonder(
        &["run", "operator", "--config", config],
        Duration::from_secs(60),
    );
    println!("{config}: exit {status:?}\nstdout: {out}\nstderr: {err}");
    (status.code(), err)
}

#[test]
fn without_a_gateway_or_with_a_bad_address_the_operator_says_so_and_fails() {
    let dir = TempDir::new("operr");
    write_keypair(&dir.0.join("operator.key"), false).unwrap();
    let robot = write_keypair(&dir.0.join("robot.key"), false).unwrap();
    // Nothing listens on this port.
    let port = UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let nobody = operator_file(
        &dir.0,
        "nobody.toml",
        &format!("127.0.0.1:{port}"),
        "127.0.0.1:0",
        &robot,
    );
    let (code, err) = run_operator(&nobody);
    assert_ne!(code, Some(0));
    assert!(
        err.contains(&format!("cannot reach the gateway at 127.0.0.1:{port}")),
        "{err}"
    );
    assert!(
        err.contains("no session with the robot was ever established"),
        "{err}"
    );
    assert!(
        err.contains(&robot.fingerprint().to_string()),
        "the expected fingerprint: {err}"
    );
    // Port 0, and an IPv6 gateway from an IPv4 bind: refused before anything is sent.
    let zero = operator_file(&dir.0, "zero.toml", "127.0.0.1:0", "127.0.0.1:0", &robot);
    let (code, err) = run_operator(&zero);
    assert_ne!(code, Some(0));
    assert!(
        err.contains("operator.gateway = \"127.0.0.1:0\": must name the robot's gateway"),
        "{err}"
    );
    let v6 = operator_file(&dir.0, "v6.toml", "[::1]:7700", "0.0.0.0:0", &robot);
    let (code, err) = run_operator(&v6);
    assert_ne!(code, Some(0));
    assert!(
        err.contains(
            "operator.bind = \"0.0.0.0:0\": is an IPv4 address but the gateway [::1]:7700 is IPv6"
        ),
        "{err}"
    );
    assert!(err.contains("use bind = \"[::]:0\""), "{err}");
}

#[test]
fn a_wrong_robot_key_gets_no_answer_and_an_unknown_operator_is_refused() {
    let (stack, keys, gateway) = Stack::start_with_gateway("operr2", "");
    let dir = stack.dir();
    // This operator, but another robot's key: the gateway stays silent.
    let other_robot = write_keypair(&dir.join("other-robot.key"), false).unwrap();
    let wrong = operator_file(
        dir,
        "wrong-robot.toml",
        &gateway.to_string(),
        "127.0.0.1:0",
        &other_robot,
    );
    let (code, err) = run_operator(&wrong);
    assert_ne!(code, Some(0));
    assert!(
        err.contains(&format!(
            "no answer from the gateway at {gateway} within 500 ms"
        )),
        "{err}"
    );
    assert!(
        err.contains(&other_robot.fingerprint().to_string()),
        "{err}"
    );
    assert!(err.contains("robot-public-key"), "{err}");
    // The robot's key, but an operator the robot does not know: refused, at once.
    let stranger_dir = TempDir::new("operr2-stranger");
    write_keypair(&stranger_dir.0.join("operator.key"), false).unwrap();
    let stranger = operator_file(
        &stranger_dir.0,
        "stranger.toml",
        &gateway.to_string(),
        "127.0.0.1:0",
        &stack.robot_public_key(),
    );
    let (code, err) = run_operator(&stranger);
    assert_ne!(code, Some(0));
    assert!(
        err.contains(&format!(
            "the robot at {gateway} refused this operator's key"
        )),
        "{err}"
    );
    assert!(err.contains("[gateway] operators"), "{err}");
    // The right keys: a session, and exit 0.
    let right = operator_file(
        dir,
        "right.toml",
        &gateway.to_string(),
        "127.0.0.1:0",
        &stack.robot_public_key(),
    );
    assert_eq!(keys.operator_key, dir.join("operator.key"));
    let (code, err) = run_operator(&right);
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("session with the robot at"), "{err}");
    let s = stack.stats();
    let d = &s["link"]["dropped_by_reason"];
    assert!(d["bad-mac1"].as_u64().unwrap() >= 1, "{s}");
    assert!(d["unknown-peer"].as_u64().unwrap() >= 1, "{s}");
    stack.stop();
}
