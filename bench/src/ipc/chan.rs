//! crossbeam-channel between two threads of one process: the lower bound of any hop, since
//! nothing crosses a process boundary. Each thread applies its side's real-time settings;
//! bounded(1) channels carry the payload by value.

use super::{BenchPayload, CaseOutput, CaseSpec, Mode, Patience, STOP_TAG, check_tag, measure};
use anyhow::{Context, anyhow, bail};
use crossbeam_channel::{Receiver, RecvTimeoutError, TryRecvError, bounded};
use std::time::Duration;

fn receive<P>(rx: &Receiver<P>, mode: Mode, timeout: Duration) -> anyhow::Result<P> {
    match mode {
        Mode::Poll => {
            let mut patience = Patience::new(timeout);
            loop {
                match rx.try_recv() {
                    Ok(m) => return Ok(m),
                    Err(TryRecvError::Empty) => {
                        if patience.expired() {
                            bail!("nothing received within {timeout:?}");
                        }
                    }
                    Err(TryRecvError::Disconnected) => bail!("the peer thread is gone"),
                }
            }
        }
        Mode::Wait => rx.recv_timeout(timeout).map_err(|e| match e {
            RecvTimeoutError::Timeout => anyhow!("nothing received within {timeout:?}"),
            RecvTimeoutError::Disconnected => anyhow!("the peer thread is gone"),
        }),
    }
}

pub fn crossbeam<P: BenchPayload + Send>(spec: &CaseSpec) -> anyhow::Result<CaseOutput> {
    let (to_echo, echo_rx) = bounded::<P>(1);
    let (to_ping, ping_rx) = bounded::<P>(1);
    let (echo_rt, mode, timeout) = (spec.echo_rt.clone(), spec.mode, spec.timeout);
    let (ready_tx, ready_rx) = bounded::<String>(1);
    let echo = std::thread::spawn(move || -> anyhow::Result<()> {
        let rt = rt_config::apply(&echo_rt).context("echo thread: real-time settings")?;
        let _ = ready_tx.send(rt.to_string());
        loop {
            let m = receive(&echo_rx, mode, Duration::from_secs(10))?;
            if m.tag() == STOP_TAG {
                return Ok(());
            }
            to_ping
                .send(m)
                .map_err(|_| anyhow!("the ping thread is gone"))?;
        }
    });
    let rt_echo = ready_rx
        .recv_timeout(Duration::from_secs(10))
        .map_err(|_| anyhow!("the echo thread did not start"))?;
    let h = measure(spec.warmup, spec.iterations, |tag, _| {
        to_echo
            .send(P::with_tag(tag))
            .map_err(|_| anyhow!("the echo thread is gone"))?;
        let m = receive(&ping_rx, mode, timeout)?;
        check_tag(tag, Some(m.tag()))
    });
    let _ = to_echo.send(P::with_tag(STOP_TAG));
    drop(to_echo);
    let joined = echo
        .join()
        .map_err(|_| anyhow!("the echo thread panicked"))?;
    let h = h?;
    joined?;
    Ok(CaseOutput {
        round_trip_ns: h,
        header_ns: None,
        rt: [String::new(), rt_echo],
    })
}
