//! The bridge on its links: a reader thread per link decodes what arrives, the filter loop
//! ticks at the setpoint rate, feeds the depth frames due, and sends what the bridge decides.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use mavlink::MavHeader;
use mavlink::dialects::common::MavMessage;
use teleop_safety::Perception;

use crate::codec::{Frame, FrameDecoder, encode};
use crate::{Bridge, BridgeError, Counters, DepthSource, Hold, LinkRole, link::Link};

/// What a run of the bridge did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RunReport {
    /// Filter ticks.
    pub ticks: u64,
    /// Setpoints sent to the autopilot.
    pub setpoints_sent: u64,
    /// Ticks that held the vehicle (any [`Hold`]).
    pub hold_ticks: u64,
    /// Depth frames integrated into the map.
    pub depth_frames: u64,
    /// Sends that failed (the peer not up, a full buffer), and depth or pipeline errors
    /// (logged; the run goes on).
    pub errors: u64,
    /// What was received and what became of it.
    pub counters: Counters,
    /// Wall-clock time of the run, s.
    pub duration_s: f64,
}

/// What a reader thread hands the filter loop.
struct Received {
    t_s: f64,
    frames: Vec<Frame>,
    counts: Counters,
}

/// Runs the bridge on its links until `stop` is set (or for `duration` if given): the
/// bridge's clock is this run's, from 0 at its start (make the bridge with `t0_s = 0`). The
/// ground station's link may be the autopilot's own (`None`: a ground station routed through
/// the autopilot, e.g. by mavlink-router, speaks on the autopilot's link; its messages are
/// told apart by their system id).
///
/// # Errors
/// A link's socket error (the reader threads stop and the loop ends); depth, pipeline and
/// send errors are logged and counted instead.
pub fn run(
    bridge: &mut Bridge,
    autopilot: &dyn Link,
    gcs: Option<&dyn Link>,
    perception: &mut dyn Perception,
    depth: &mut dyn DepthSource,
    stop: &AtomicBool,
    duration: Option<Duration>,
) -> Result<RunReport, BridgeError> {
    let start = Instant::now();
    let done = AtomicBool::new(false);
    let (tx, rx) = mpsc::channel::<Received>();
    std::thread::scope(|scope| {
        let mut readers = Vec::new();
        for (role, link) in [
            (LinkRole::Autopilot, Some(autopilot)),
            (LinkRole::GroundStation, gcs),
        ] {
            let Some(link) = link else { continue };
            let tx = tx.clone();
            let done = &done;
            readers.push(scope.spawn(move || read_link(role, link, start, &tx, done, stop)));
        }
        drop(tx);
        let result = filter_loop(
            bridge, autopilot, gcs, perception, depth, &rx, start, stop, duration,
        );
        done.store(true, Ordering::Relaxed);
        let mut report = result?;
        for r in readers {
            match r.join() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => return Err(BridgeError::Io(e)),
                Err(_) => log::error!("a link reader panicked"),
            }
        }
        // The last counts the readers sent after the loop ended.
        for received in rx.try_iter() {
            add(bridge.counters_mut(), &received.counts);
        }
        report.counters = *bridge.counters();
        report.duration_s = start.elapsed().as_secs_f64();
        Ok(report)
    })
}

fn read_link(
    role: LinkRole,
    link: &dyn Link,
    start: Instant,
    tx: &mpsc::Sender<Received>,
    done: &AtomicBool,
    stop: &AtomicBool,
) -> std::io::Result<()> {
    let mut decoder = FrameDecoder::new();
    let mut buf = vec![0u8; 65_536];
    while !done.load(Ordering::Relaxed) && !stop.load(Ordering::Relaxed) {
        let Some(n) = link.recv(&mut buf)? else {
            continue;
        };
        let t_s = start.elapsed().as_secs_f64();
        let mut counts = Counters::default();
        let frames = if link.is_stream() {
            decoder.decode_stream(&buf[..n], &mut counts)
        } else {
            decoder.decode_datagram(&buf[..n], &mut counts)
        };
        log::trace!("{role:?}: {} frames", frames.len());
        if tx
            .send(Received {
                t_s,
                frames,
                counts,
            })
            .is_err()
        {
            break;
        }
    }
    Ok(())
}

fn add(total: &mut Counters, c: &Counters) {
    total.frames += c.frames;
    total.bad_crc += c.bad_crc;
    total.unknown_message += c.unknown_message;
    total.malformed += c.malformed;
    total.other_system += c.other_system;
    total.unused += c.unused;
    total.used += c.used;
}

#[allow(clippy::too_many_arguments)]
fn filter_loop(
    bridge: &mut Bridge,
    autopilot: &dyn Link,
    gcs: Option<&dyn Link>,
    perception: &mut dyn Perception,
    depth: &mut dyn DepthSource,
    rx: &mpsc::Receiver<Received>,
    start: Instant,
    stop: &AtomicBool,
    duration: Option<Duration>,
) -> Result<RunReport, BridgeError> {
    let period = Duration::from_secs_f64(1.0 / bridge.settings().rate_hz);
    let header = MavHeader {
        system_id: u32::from(bridge.settings().system_id),
        component_id: bridge.settings().component_id,
        sequence: 0,
    };
    let mut sequence: u8 = 0;
    let mut report = RunReport::default();
    let mut next_tick = start;
    let mut last_hold: Option<Hold> = None;
    loop {
        if stop.load(Ordering::Relaxed) || duration.is_some_and(|d| start.elapsed() >= d) {
            break;
        }
        // Take in what arrives until the tick is due.
        loop {
            let now = Instant::now();
            if now >= next_tick {
                break;
            }
            match rx.recv_timeout(next_tick - now) {
                Ok(r) => handle(bridge, &r),
                Err(mpsc::RecvTimeoutError::Timeout) => break,
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    // Every reader ended (a link error): the run ends with it.
                    return Ok(report);
                }
            }
        }
        for r in rx.try_iter() {
            handle(bridge, &r);
        }
        let t_s = start.elapsed().as_secs_f64();
        if let Some(estimate) = bridge.estimate() {
            let t_w_b = estimate.t_w_b();
            match depth.poll(t_s, &t_w_b) {
                Ok(Some(frame)) => {
                    let t_w_c = t_w_b * frame.t_b_c;
                    match perception.push_depth(frame.t_s, &frame.depth, &frame.camera, &t_w_c) {
                        Ok(()) => report.depth_frames += 1,
                        Err(e) => {
                            report.errors += 1;
                            log::warn!("depth frame at {:.3} s not integrated: {e}", frame.t_s);
                        }
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    report.errors += 1;
                    log::warn!("{e}");
                }
            }
        }
        match bridge.tick(t_s, perception) {
            Ok(tick) => {
                report.ticks += 1;
                if tick.hold.is_some() {
                    report.hold_ticks += 1;
                }
                if tick.hold != last_hold {
                    match tick.hold {
                        Some(h) => log::warn!("{} at {t_s:.2} s", h.text()),
                        None => log::info!("hold ended at {t_s:.2} s"),
                    }
                    last_hold = tick.hold;
                }
                for (role, message) in &tick.messages {
                    let link = match role {
                        LinkRole::Autopilot => autopilot,
                        LinkRole::GroundStation => gcs.unwrap_or(autopilot),
                    };
                    let h = MavHeader { sequence, ..header };
                    sequence = sequence.wrapping_add(1);
                    match link.send(&encode(h, message)) {
                        Ok(sent) => {
                            if sent
                                && matches!(message, MavMessage::SET_POSITION_TARGET_LOCAL_NED(_))
                            {
                                report.setpoints_sent += 1;
                            }
                        }
                        Err(e) => {
                            report.errors += 1;
                            log::debug!("send failed: {e}");
                        }
                    }
                }
            }
            Err(e) => {
                report.errors += 1;
                log::error!("tick at {t_s:.3} s failed, nothing sent: {e}");
            }
        }
        next_tick += period;
        let now = Instant::now();
        if now > next_tick + period {
            // Far behind (a slow tick): tick again now rather than in a burst.
            next_tick = now;
        }
    }
    Ok(report)
}

fn handle(bridge: &mut Bridge, r: &Received) {
    add(bridge.counters_mut(), &r.counts);
    for f in &r.frames {
        bridge.handle(r.t_s, &f.header, &f.message);
    }
}
