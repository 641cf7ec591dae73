//! The keyboard operator's terminal: raw mode, the key reader thread, pacing to the wall
//! clock, the status line. `crossterm` gives raw mode and key events (with key releases where
//! the terminal reports them) on Unix and Windows alike.

use std::io::{IsTerminal, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::sync::{Arc, Once};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossterm::event::{
    self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers, KeyboardEnhancementFlags,
    PopKeyboardEnhancementFlags, PushKeyboardEnhancementFlags,
};
use crossterm::{cursor, queue, terminal};

use teleop_sim::{KeyCommand, KeyInput, KeyKind, KeySource, KeyboardError, KeyboardStatus};

/// Whether the kitty keyboard protocol was pushed (the panic hook pops it).
static ENHANCED: AtomicBool = AtomicBool::new(false);
static PANIC_HOOK: Once = Once::new();

/// Puts the terminal back: the keyboard protocol popped, raw mode off. Harmless when
/// nothing is to undo.
fn restore_terminal() {
    if ENHANCED.swap(false, Ordering::SeqCst) {
        let mut out = std::io::stdout();
        let _ = crossterm::execute!(out, PopKeyboardEnhancementFlags);
    }
    let _ = terminal::disable_raw_mode();
}

/// The key of a terminal event, if it is one of the operator's keys:
///
/// | keys | command |
/// |---|---|
/// | ↑ / W, ↓ / S | forward, back |
/// | ← / A, → / D | left, right |
/// | R / PgUp, F / PgDn | up, down |
/// | Q, E | yaw left, yaw right |
/// | space | hold |
/// | + / =, - / _ | faster, slower |
/// | Esc, Ctrl-C, Shift-Q, X | quit |
#[must_use]
pub(crate) fn key_input(event: &KeyEvent) -> Option<KeyInput> {
    let kind = match event.kind {
        KeyEventKind::Press => KeyKind::Press,
        KeyEventKind::Repeat => KeyKind::Repeat,
        KeyEventKind::Release => KeyKind::Release,
    };
    let ctrl = event.modifiers.contains(KeyModifiers::CONTROL);
    let shift = event.modifiers.contains(KeyModifiers::SHIFT);
    let command = match event.code {
        KeyCode::Esc => KeyCommand::Quit,
        KeyCode::Char('c' | 'C') if ctrl => KeyCommand::Quit,
        KeyCode::Char('Q') => KeyCommand::Quit,
        KeyCode::Char('q') if shift => KeyCommand::Quit,
        _ if ctrl => return None,
        KeyCode::Up => KeyCommand::Forward,
        KeyCode::Down => KeyCommand::Back,
        KeyCode::Left => KeyCommand::Left,
        KeyCode::Right => KeyCommand::Right,
        KeyCode::PageUp => KeyCommand::Up,
        KeyCode::PageDown => KeyCommand::Down,
        KeyCode::Char(c) => match c.to_ascii_lowercase() {
            'w' => KeyCommand::Forward,
            's' => KeyCommand::Back,
            'a' => KeyCommand::Left,
            'd' => KeyCommand::Right,
            'r' => KeyCommand::Up,
            'f' => KeyCommand::Down,
            'q' => KeyCommand::YawLeft,
            'e' => KeyCommand::YawRight,
            ' ' => KeyCommand::Hold,
            '+' | '=' => KeyCommand::Faster,
            '-' | '_' => KeyCommand::Slower,
            'x' => KeyCommand::Quit,
            _ => return None,
        },
        _ => return None,
    };
    Some(KeyInput { command, kind })
}

/// Puts the terminal back when dropped (raw mode on from its creation).
#[derive(Debug)]
struct RawModeGuard;

impl Drop for RawModeGuard {
    fn drop(&mut self) {
        restore_terminal();
    }
}

/// What the reader thread hands over.
#[derive(Debug)]
enum Arrival {
    /// One of the operator's keys, when it arrived.
    Key(Instant, KeyInput),
    /// The terminal could not be read; the thread has ended.
    Failed(String),
}

/// The terminal as a [`KeySource`]: raw mode from [`open`](Self::open) until it is
/// dropped (also on an error or a panic: a panic hook puts the terminal back before the
/// message is printed); a thread reads the key events as they arrive and stamps them with
/// the wall clock, so the flight never blocks on the keyboard; the flight is paced so that
/// simulated time keeps up with, and never runs ahead of, the wall clock; a status line
/// goes to the standard error (when it is a terminal).
///
/// Where the terminal speaks the kitty keyboard protocol (kitty, foot, WezTerm, Ghostty,
/// recent Alacritty), key releases are reported and a key stops the moment it is let go;
/// elsewhere it stops after [`KeyboardSettings`](teleop_sim::KeyboardSettings)' timeouts.
#[derive(Debug)]
pub(crate) struct TerminalKeys {
    arrivals: Receiver<Arrival>,
    stop: Arc<AtomicBool>,
    reader: Option<JoinHandle<()>>,
    /// Wall instant and simulated time that correspond, for the pacing.
    anchor: Option<(Instant, f64)>,
    /// Wall instant and simulated time of the end of the last call: the keys read in a
    /// call are placed in simulated time between it and this call's.
    previous: Option<(Instant, f64)>,
    pacing: bool,
    status_line: bool,
    last_draw: Option<Instant>,
    releases: bool,
    /// Simulated seconds the flight fell behind the wall clock.
    behind_s: f64,
    /// Last field: dropped after the reader has stopped.
    _raw: RawModeGuard,
}

/// How far the simulation may lag the wall clock before the pacing gives up catching up
/// (the simulation is slower than real time): the clocks are matched again, s.
const MAX_LAG_S: f64 = 0.25;

/// How often the reader thread looks whether it should stop.
const READER_POLL: Duration = Duration::from_millis(20);

/// Smallest interval between two status lines.
const DRAW_INTERVAL: Duration = Duration::from_millis(100);

fn read_keys(sender: &Sender<Arrival>, stop: &AtomicBool) {
    while !stop.load(Ordering::SeqCst) {
        let event = match event::poll(READER_POLL) {
            Ok(false) => continue,
            Ok(true) => event::read(),
            Err(e) => Err(e),
        };
        let arrival = match event {
            Ok(Event::Key(key)) => match key_input(&key) {
                Some(input) => Arrival::Key(Instant::now(), input),
                None => continue,
            },
            Ok(_) => continue,
            Err(e) => {
                let _ = sender.send(Arrival::Failed(e.to_string()));
                return;
            }
        };
        if sender.send(arrival).is_err() {
            return;
        }
    }
}

impl TerminalKeys {
    /// Raw mode on, the kitty keyboard protocol on where the terminal has it, the reader
    /// thread started.
    ///
    /// # Errors
    /// [`KeyboardError::NotATerminal`] when the standard input is not a terminal,
    /// [`KeyboardError::Terminal`] when raw mode cannot be set or the thread not started.
    pub(crate) fn open() -> Result<Self, KeyboardError> {
        if !std::io::stdin().is_terminal() {
            return Err(KeyboardError::NotATerminal);
        }
        PANIC_HOOK.call_once(|| {
            let previous = std::panic::take_hook();
            std::panic::set_hook(Box::new(move |info| {
                restore_terminal();
                previous(info);
            }));
        });
        terminal::enable_raw_mode().map_err(|e| KeyboardError::Terminal(e.to_string()))?;
        // From here on the guard restores the terminal, whatever happens.
        let raw = RawModeGuard;
        let mut releases = false;
        if std::io::stdout().is_terminal()
            && matches!(terminal::supports_keyboard_enhancement(), Ok(true))
        {
            let flags = KeyboardEnhancementFlags::DISAMBIGUATE_ESCAPE_CODES
                | KeyboardEnhancementFlags::REPORT_EVENT_TYPES
                | KeyboardEnhancementFlags::REPORT_ALL_KEYS_AS_ESCAPE_CODES;
            let mut out = std::io::stdout();
            if crossterm::execute!(out, PushKeyboardEnhancementFlags(flags)).is_ok() {
                ENHANCED.store(true, Ordering::SeqCst);
                releases = true;
            }
        }
        let (sender, arrivals) = mpsc::channel();
        let stop = Arc::new(AtomicBool::new(false));
        let reader_stop = Arc::clone(&stop);
        let reader = std::thread::Builder::new()
            .name("keyboard".into())
            .spawn(move || read_keys(&sender, &reader_stop))
            .map_err(|e| KeyboardError::Terminal(e.to_string()))?;
        Ok(Self {
            arrivals,
            stop,
            reader: Some(reader),
            anchor: None,
            previous: None,
            pacing: true,
            status_line: std::io::stderr().is_terminal(),
            last_draw: None,
            releases,
            behind_s: 0.0,
            _raw: raw,
        })
    }

    /// Whether the terminal reports key releases.
    #[must_use]
    pub(crate) fn reports_releases(&self) -> bool {
        self.releases
    }

    fn draw(&mut self, status: &KeyboardStatus) {
        if !self.status_line || self.last_draw.is_some_and(|t| t.elapsed() < DRAW_INTERVAL) {
            return;
        }
        self.last_draw = Some(Instant::now());
        let mut err = std::io::stderr();
        let _ = queue!(
            err,
            cursor::MoveToColumn(0),
            terminal::Clear(terminal::ClearType::CurrentLine)
        );
        let _ = err.write_all(status_line(status, self.behind_s).as_bytes());
        let _ = err.flush();
    }

    /// The keys that arrive until `deadline` (none waited for when not pacing), and
    /// those already waiting.
    fn collect(&mut self, deadline: Instant) -> Result<Vec<(Instant, KeyInput)>, KeyboardError> {
        let stopped = || KeyboardError::Terminal("the key reader stopped".into());
        let mut keys = Vec::new();
        loop {
            let wait = if self.pacing {
                deadline.saturating_duration_since(Instant::now())
            } else {
                Duration::ZERO
            };
            let arrival = if wait.is_zero() {
                match self.arrivals.try_recv() {
                    Ok(a) => a,
                    Err(TryRecvError::Empty) => return Ok(keys),
                    Err(TryRecvError::Disconnected) => return Err(stopped()),
                }
            } else {
                match self.arrivals.recv_timeout(wait) {
                    Ok(a) => a,
                    Err(RecvTimeoutError::Timeout) => continue,
                    Err(RecvTimeoutError::Disconnected) => return Err(stopped()),
                }
            };
            match arrival {
                Arrival::Key(at, input) => {
                    if input.command == KeyCommand::Quit {
                        // The rest of the flight need not wait for the clock.
                        self.pacing = false;
                    }
                    keys.push((at, input));
                }
                Arrival::Failed(reason) => return Err(KeyboardError::Terminal(reason)),
            }
        }
    }
}

/// The status line's text.
fn status_line(status: &KeyboardStatus, behind_s: f64) -> String {
    let p = status.position_w;
    let mut line = format!(
        "t {:6.1} s  pos {:6.2} {:6.2} {:5.2} m  yaw {:4.0}°  speed {:.2} m/s",
        status.t_s,
        p.x,
        p.y,
        p.z,
        status.reference.yaw_rad.to_degrees(),
        status.speed_m_s,
    );
    if let Some(tick) = &status.last_tick {
        line.push_str(&format!(
            "  h {:5.2} m  |du| {:4.2} m",
            tick.h_m, tick.correction_m
        ));
        if let Some(reason) = tick.fail_safe {
            line.push_str(&format!("  HOLD ({reason:?})"));
        }
    }
    if behind_s > 0.5 {
        line.push_str(&format!("  (sim {behind_s:.1} s behind)"));
    }
    line
}

/// Simulated time of a key that arrived at wall instant `at`, between the last call (wall
/// `from.0`, simulated `from.1`) and this one (`to`, `t_s`): linear in between, which is
/// the pacing's one-to-one map when the flight keeps up with the clock and stretches
/// when it is slower.
fn sim_time(at: Instant, from: Option<(Instant, f64)>, to: Instant, t_s: f64) -> f64 {
    let Some((wall, sim)) = from else {
        return t_s;
    };
    let span = to.saturating_duration_since(wall).as_secs_f64();
    if span <= 0.0 || sim >= t_s {
        return t_s;
    }
    let f = (at.saturating_duration_since(wall).as_secs_f64() / span).clamp(0.0, 1.0);
    sim + f * (t_s - sim)
}

impl KeySource for TerminalKeys {
    fn keys_until(
        &mut self,
        t_s: f64,
        status: &KeyboardStatus,
    ) -> Result<Vec<(f64, KeyInput)>, KeyboardError> {
        self.draw(status);
        let now = Instant::now();
        let (wall, sim) = *self.anchor.get_or_insert((now, t_s));
        let target = wall + Duration::from_secs_f64((t_s - sim).max(0.0));
        let lag_s = now.saturating_duration_since(target).as_secs_f64();
        if lag_s > MAX_LAG_S {
            // The simulation is slower than real time: match the clocks again rather
            // than race to catch up.
            self.behind_s += lag_s;
            self.anchor = Some((now, t_s));
        }
        let arrived = self.collect(target.max(now))?;
        let end = Instant::now();
        let from = self.previous;
        let keys = arrived
            .into_iter()
            .map(|(at, input)| (sim_time(at, from, end, t_s), input))
            .collect();
        self.previous = Some((end, t_s));
        Ok(keys)
    }

    fn stop_pacing(&mut self) {
        self.pacing = false;
    }
}

impl Drop for TerminalKeys {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(reader) = self.reader.take() {
            let _ = reader.join();
        }
        // `_raw` restores the terminal after this.
        if self.status_line {
            // Leave the status line ("\r\n": raw mode is still on).
            let _ = std::io::stderr().write_all(b"\r\n");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(code: KeyCode, modifiers: KeyModifiers, kind: KeyEventKind) -> KeyEvent {
        KeyEvent {
            code,
            modifiers,
            kind,
            state: event::KeyEventState::NONE,
        }
    }

    #[test]
    fn the_key_table_maps_arrows_wasd_and_the_quit_keys() {
        let none = KeyModifiers::NONE;
        let press = KeyEventKind::Press;
        let cases = [
            (KeyCode::Up, none, KeyCommand::Forward),
            (KeyCode::Char('w'), none, KeyCommand::Forward),
            (KeyCode::Char('W'), KeyModifiers::SHIFT, KeyCommand::Forward),
            (KeyCode::Down, none, KeyCommand::Back),
            (KeyCode::Char('s'), none, KeyCommand::Back),
            (KeyCode::Left, none, KeyCommand::Left),
            (KeyCode::Char('a'), none, KeyCommand::Left),
            (KeyCode::Right, none, KeyCommand::Right),
            (KeyCode::Char('d'), none, KeyCommand::Right),
            (KeyCode::PageUp, none, KeyCommand::Up),
            (KeyCode::Char('r'), none, KeyCommand::Up),
            (KeyCode::PageDown, none, KeyCommand::Down),
            (KeyCode::Char('f'), none, KeyCommand::Down),
            (KeyCode::Char('q'), none, KeyCommand::YawLeft),
            (KeyCode::Char('e'), none, KeyCommand::YawRight),
            (KeyCode::Char(' '), none, KeyCommand::Hold),
            (KeyCode::Char('+'), KeyModifiers::SHIFT, KeyCommand::Faster),
            (KeyCode::Char('='), none, KeyCommand::Faster),
            (KeyCode::Char('-'), none, KeyCommand::Slower),
            (KeyCode::Esc, none, KeyCommand::Quit),
            (KeyCode::Char('c'), KeyModifiers::CONTROL, KeyCommand::Quit),
            (KeyCode::Char('Q'), KeyModifiers::SHIFT, KeyCommand::Quit),
            (KeyCode::Char('q'), KeyModifiers::SHIFT, KeyCommand::Quit),
            (KeyCode::Char('x'), none, KeyCommand::Quit),
        ];
        for (code, modifiers, command) in cases {
            assert_eq!(
                key_input(&key(code, modifiers, press)),
                Some(KeyInput::press(command)),
                "{code:?} {modifiers:?}"
            );
        }
        assert_eq!(
            key_input(&key(KeyCode::Up, none, KeyEventKind::Release)),
            Some(KeyInput::release(KeyCommand::Forward))
        );
        assert_eq!(
            key_input(&key(KeyCode::Char('w'), none, KeyEventKind::Repeat)),
            Some(KeyInput::repeat(KeyCommand::Forward))
        );
        // Other keys, and Ctrl with a motion key (Ctrl-S, Ctrl-D), do nothing.
        for (code, modifiers) in [
            (KeyCode::Char('z'), none),
            (KeyCode::Enter, none),
            (KeyCode::Char('s'), KeyModifiers::CONTROL),
            (KeyCode::Char('d'), KeyModifiers::CONTROL),
        ] {
            assert_eq!(key_input(&key(code, modifiers, press)), None, "{code:?}");
        }
    }

    #[test]
    fn keys_are_placed_linearly_between_the_calls() {
        let w0 = Instant::now();
        let w1 = w0 + Duration::from_millis(400);
        let at = |ms: u64| w0 + Duration::from_millis(ms);
        // First call: everything at its time.
        assert!((sim_time(at(100), None, w1, 5.0) - 5.0).abs() < 1e-12);
        // Keeping up with the clock: 0.4 s of wall, 0.4 s of simulation.
        let from = Some((w0, 4.6));
        assert!((sim_time(at(100), from, w1, 5.0) - 4.7).abs() < 1e-9);
        assert!((sim_time(at(400), from, w1, 5.0) - 5.0).abs() < 1e-9);
        // Half as fast as the clock: the wall interval maps onto 0.2 s.
        let slow = Some((w0, 4.8));
        assert!((sim_time(at(200), slow, w1, 5.0) - 4.9).abs() < 1e-9);
        // Outside the interval: clamped to it.
        assert!((sim_time(w0, Some((w1, 4.8)), w1, 5.0) - 5.0).abs() < 1e-12);
        assert!((sim_time(at(900), from, w1, 5.0) - 5.0).abs() < 1e-9);
        assert!((sim_time(w0 - Duration::from_millis(5), from, w1, 5.0) - 4.6).abs() < 1e-9);
    }

    #[test]
    fn the_status_line_shows_position_barrier_and_holds() {
        let mut status = KeyboardStatus {
            t_s: 12.34,
            position_w: nalgebra::Vector3::new(1.5, -2.25, 1.0),
            reference: teleop_sim::Reference {
                position_w: nalgebra::Vector3::zeros(),
                yaw_rad: std::f64::consts::FRAC_PI_2,
            },
            speed_m_s: 1.25,
            last_tick: None,
        };
        let line = status_line(&status, 0.0);
        for part in [
            "t   12.3 s",
            "1.50  -2.25  1.00 m",
            "yaw   90°",
            "speed 1.25",
        ] {
            assert!(line.contains(part), "{line} lacks {part}");
        }
        assert!(!line.contains("h ") && !line.contains("behind"), "{line}");
        status.last_tick = Some(teleop_sim::TickRecord {
            t_s: 12.0,
            position_w: status.position_w,
            estimated_w: None,
            teleop_w: status.position_w,
            teleop_yaw_rad: 0.0,
            applied_w: status.position_w,
            h_m: 0.42,
            teleop_h_m: 0.1,
            applied_h_m: 0.4,
            correction_m: 0.07,
            status: None,
            fail_safe: Some(teleop_safety::FailSafe::EstimatorUntrusted),
            clearance_m: 1.0,
            collided: false,
        });
        let line = status_line(&status, 2.0);
        for part in [
            "h  0.42 m",
            "|du| 0.07 m",
            "HOLD (EstimatorUntrusted)",
            "2.0 s behind",
        ] {
            assert!(line.contains(part), "{line} lacks {part}");
        }
    }

    #[test]
    fn without_a_terminal_opening_is_a_clear_error() {
        // Test runners (and CI) give no terminal as standard input.
        if std::io::stdin().is_terminal() {
            return;
        }
        match TerminalKeys::open() {
            Err(KeyboardError::NotATerminal) => {}
            other => panic!("expected NotATerminal, got {other:?}"),
        }
        assert!(
            KeyboardError::NotATerminal
                .to_string()
                .contains("needs a terminal")
        );
    }
}
