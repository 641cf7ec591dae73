//! The live keyboard operator: a person flies the vehicle from the terminal.
//!
//! The person steers a reference point, the "carrot", with keys; the vehicle follows it
//! through the safety filter like any other operator's reference. Three parts:
//!
//! - [`KeyboardCarrot`]: the key-to-reference logic, pure (no terminal, no clock): key inputs
//!   with their times in, the reference at a time out. Motion keys move the carrot at a speed
//!   in the frame of its heading; a held key is a stream of repeat events, and a key without
//!   a release event stops after a timeout (most terminals report no releases).
//! - [`KeyboardOperator`]: an [`Operator`] that feeds a carrot from a [`KeySource`]: the
//!   terminal ([`TerminalKeys`], feature `keyboard`) or a script ([`ScriptedKeys`], for tests).
//!   The terminal source also paces the flight to the wall clock (the simulation runs faster
//!   than real time), so a person can fly it.
//! - [`fly_live`]: flies a [`Flight`] in short runs until the person quits (or a longest
//!   duration), one report for the whole flight; it hands each run's last filter tick to the
//!   operator's status line through a [`KeyboardLink`].
//!
//! ```
//! use nalgebra::Vector3;
//! use teleop_safety::{KeyCommand, KeyInput, KeyboardCarrot, KeyboardSettings, Reference};
//!
//! let start = Reference { position_w: Vector3::new(0.0, 0.0, 1.0), yaw_rad: 0.0 };
//! let settings = KeyboardSettings { speed_m_s: 1.0, max_lead_m: 10.0, ..Default::default() };
//! let mut carrot = KeyboardCarrot::new(settings, start);
//! // Forward held from t = 0 to 2 s: a press, the terminal's repeats, a release.
//! carrot.key(0.0, KeyInput::press(KeyCommand::Forward));
//! for k in 1..=40 {
//!     carrot.key(0.05 * f64::from(k), KeyInput::repeat(KeyCommand::Forward));
//! }
//! carrot.key(2.0, KeyInput::release(KeyCommand::Forward));
//! let r = carrot.reference(3.0, &Vector3::new(1.5, 0.0, 1.0));
//! assert!((r.position_w - Vector3::new(2.0, 0.0, 1.0)).norm() < 1e-12);
//! ```
//!
//! The terminal part uses `crossterm` (raw mode and key events on Unix and Windows, with key
//! releases where the terminal reports them); it sits behind the default cargo feature
//! `keyboard`, so a build of the pipeline for a robot (`default-features = false`) does not
//! link a terminal library it has no use for.

use std::sync::{Arc, Mutex, PoisonError};

use nalgebra::Vector3;

use crate::{Flight, FlightReport, Operator, Perception, PipelineError, Reference, TickRecord};
use crate::{FlightSettings, StateEstimator};

/// What a key asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum KeyCommand {
    /// Move the carrot along its heading.
    Forward,
    /// Move it against its heading.
    Back,
    /// Move it to the left of its heading.
    Left,
    /// Move it to the right of its heading.
    Right,
    /// Raise it (world z).
    Up,
    /// Lower it.
    Down,
    /// Turn the heading counter-clockwise seen from above (yaw +).
    YawLeft,
    /// Turn it clockwise (yaw −).
    YawRight,
    /// Stop every motion and put the carrot on the vehicle's position.
    Hold,
    /// Multiply the speeds by [`KeyboardSettings::speed_factor`].
    Faster,
    /// Divide them by it.
    Slower,
    /// Hold the vehicle where it is and end the flight.
    Quit,
}

impl KeyCommand {
    /// The motion commands, in the order of [`KeyboardCarrot`]'s key table.
    const MOTIONS: [Self; 8] = [
        Self::Forward,
        Self::Back,
        Self::Left,
        Self::Right,
        Self::Up,
        Self::Down,
        Self::YawLeft,
        Self::YawRight,
    ];

    /// Index in [`Self::MOTIONS`], for a motion command.
    fn motion_index(self) -> Option<usize> {
        Self::MOTIONS.iter().position(|m| *m == self)
    }

    /// The command that cancels this one (forward and back, ...).
    fn opposite(self) -> Option<Self> {
        Some(match self {
            Self::Forward => Self::Back,
            Self::Back => Self::Forward,
            Self::Left => Self::Right,
            Self::Right => Self::Left,
            Self::Up => Self::Down,
            Self::Down => Self::Up,
            Self::YawLeft => Self::YawRight,
            Self::YawRight => Self::YawLeft,
            _ => return None,
        })
    }
}

/// Whether a key went down, repeats while held, or went up.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KeyKind {
    /// The key went down.
    Press,
    /// The terminal's auto-repeat while the key is held.
    Repeat,
    /// The key went up (only terminals with the kitty keyboard protocol, and Windows, say so).
    Release,
}

/// One key event.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KeyInput {
    /// What the key asks for.
    pub command: KeyCommand,
    /// Down, repeat or up.
    pub kind: KeyKind,
}

impl KeyInput {
    /// A press of `command`'s key.
    #[must_use]
    pub fn press(command: KeyCommand) -> Self {
        Self {
            command,
            kind: KeyKind::Press,
        }
    }

    /// An auto-repeat of it.
    #[must_use]
    pub fn repeat(command: KeyCommand) -> Self {
        Self {
            command,
            kind: KeyKind::Repeat,
        }
    }

    /// Its release.
    #[must_use]
    pub fn release(command: KeyCommand) -> Self {
        Self {
            command,
            kind: KeyKind::Release,
        }
    }
}

/// Settings of the keyboard operator. `Default`: 0.5 m/s horizontally, 0.3 m/s vertically,
/// 45 °/s of yaw, a 1 m leash, and key timeouts that suit the usual auto-repeat (a first
/// repeat after 250-660 ms, then 25-33 repeats a second). The speed is a little above what
/// the vehicle makes under `FlightSettings::default()`'s 0.2 m bound on the reference step
/// (0.32 m/s measured with the 6 Hz position model, 0.36 m/s with the look-ahead model at
/// every tick): faster, the carrot only runs ahead to the end of its leash.
#[derive(Clone, Debug, PartialEq)]
pub struct KeyboardSettings {
    /// Horizontal speed of the carrot at the start, m/s (diagonals too: forward and left
    /// together move at this speed, not √2 times it).
    pub speed_m_s: f64,
    /// Vertical speed at the start, m/s.
    pub climb_rate_m_s: f64,
    /// Yaw rate at the start, rad/s.
    pub yaw_rate_rad_s: f64,
    /// Faster multiplies the three rates by this, Slower divides them (> 1).
    pub speed_factor: f64,
    /// Smallest horizontal speed Slower reaches, m/s (the other rates keep their ratio).
    pub min_speed_m_s: f64,
    /// Largest horizontal speed Faster reaches, m/s.
    pub max_speed_m_s: f64,
    /// A motion key pressed once moves the carrot this long when nothing follows (neither a
    /// repeat nor a release), s: longer than the terminal's delay before its first repeat.
    pub first_repeat_timeout_s: f64,
    /// Once a key repeats, it stops this long after its last repeat, s: longer than the
    /// interval between repeats.
    pub repeat_timeout_s: f64,
    /// The carrot is kept at most this far from the vehicle, m (a leash: when the filter
    /// stops the vehicle, the carrot waits instead of running away).
    pub max_lead_m: f64,
}

impl Default for KeyboardSettings {
    fn default() -> Self {
        Self {
            speed_m_s: 0.5,
            climb_rate_m_s: 0.3,
            yaw_rate_rad_s: std::f64::consts::FRAC_PI_4,
            speed_factor: 1.25,
            min_speed_m_s: 0.1,
            max_speed_m_s: 3.0,
            first_repeat_timeout_s: 0.7,
            repeat_timeout_s: 0.15,
            max_lead_m: 1.0,
        }
    }
}

impl KeyboardSettings {
    /// Checks the ranges documented on the fields.
    ///
    /// # Errors
    /// [`KeyboardError::InvalidSetting`] naming the first field out of range.
    pub fn validate(&self) -> Result<(), KeyboardError> {
        let positive = |name: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(KeyboardError::InvalidSetting {
                    name,
                    value: v,
                    requirement: "finite and > 0",
                })
            }
        };
        positive("speed_m_s", self.speed_m_s)?;
        positive("climb_rate_m_s", self.climb_rate_m_s)?;
        positive("yaw_rate_rad_s", self.yaw_rate_rad_s)?;
        positive("min_speed_m_s", self.min_speed_m_s)?;
        positive("max_speed_m_s", self.max_speed_m_s)?;
        positive("first_repeat_timeout_s", self.first_repeat_timeout_s)?;
        positive("repeat_timeout_s", self.repeat_timeout_s)?;
        positive("max_lead_m", self.max_lead_m)?;
        if !self.speed_factor.is_finite() || self.speed_factor <= 1.0 {
            return Err(KeyboardError::InvalidSetting {
                name: "speed_factor",
                value: self.speed_factor,
                requirement: "finite and > 1",
            });
        }
        if self.speed_m_s < self.min_speed_m_s || self.speed_m_s > self.max_speed_m_s {
            return Err(KeyboardError::InvalidSetting {
                name: "speed_m_s",
                value: self.speed_m_s,
                requirement: "within [min_speed_m_s, max_speed_m_s]",
            });
        }
        Ok(())
    }
}

/// What can go wrong with the keyboard operator.
#[derive(Debug, thiserror::Error)]
pub enum KeyboardError {
    /// A setting is out of its documented range.
    #[error("invalid keyboard setting `{name}` = {value}: must be {requirement}")]
    InvalidSetting {
        /// The field.
        name: &'static str,
        /// The rejected value.
        value: f64,
        /// What it must satisfy.
        requirement: &'static str,
    },
    /// The standard input is not a terminal (a pipe, a file, CI): nobody can fly.
    #[error(
        "the keyboard operator needs a terminal: the standard input is not one \
         (run it from an interactive shell, not from a pipe or CI)"
    )]
    NotATerminal,
    /// The terminal could not be set up or read.
    #[error("terminal: {0}")]
    Terminal(String),
    /// The flight itself failed.
    #[error(transparent)]
    Flight(#[from] PipelineError),
}

/// A held motion key: until when it moves the carrot, and whether it has repeated yet.
#[derive(Clone, Copy, Debug, PartialEq)]
struct HeldKey {
    until_s: f64,
    repeated: bool,
}

/// The key-to-reference logic of the keyboard operator, with no terminal and no clock: feed
/// it key inputs with their times ([`key`](Self::key)) and ask for the reference at a time
/// ([`reference`](Self::reference)), both in non-decreasing time (an earlier time counts as
/// the latest one seen).
///
/// Motion keys move the carrot at constant rates in the frame of its own heading (forward is
/// `(cos ψ, sin ψ, 0)`, left `(−sin ψ, cos ψ, 0)`, world z up), integrated exactly while the
/// heading turns (an arc). A key moves from its press until its release, or, without a
/// release, until a timeout after its last press or repeat. Pressing a key cancels its
/// opposite (the last pressed wins). Hold stops everything and puts the carrot on the
/// vehicle's position at the next reference; Quit does the same and stops for good. The
/// reference handed out is never farther than `max_lead_m` from the vehicle (the carrot is
/// pulled back onto that sphere).
#[derive(Clone, Debug)]
pub struct KeyboardCarrot {
    settings: KeyboardSettings,
    position_w: Vector3<f64>,
    yaw_rad: f64,
    /// The horizontal speed now (Faster and Slower change it), m/s.
    speed_m_s: f64,
    t_s: f64,
    held: [Option<HeldKey>; 8],
    snap: bool,
    quit: bool,
}

impl KeyboardCarrot {
    /// A carrot at `start` with the given settings (use [`KeyboardSettings::validate`] first;
    /// out-of-range values are used as they are).
    #[must_use]
    pub fn new(settings: KeyboardSettings, start: Reference) -> Self {
        Self {
            speed_m_s: settings.speed_m_s,
            settings,
            position_w: start.position_w,
            yaw_rad: start.yaw_rad,
            t_s: f64::NEG_INFINITY,
            held: [None; 8],
            snap: false,
            quit: false,
        }
    }

    /// The horizontal speed now, m/s.
    #[must_use]
    pub fn speed_m_s(&self) -> f64 {
        self.speed_m_s
    }

    /// Whether Quit was pressed.
    #[must_use]
    pub fn quit_requested(&self) -> bool {
        self.quit
    }

    /// The carrot's heading now, rad in (−π, π].
    #[must_use]
    pub fn yaw_rad(&self) -> f64 {
        self.yaw_rad
    }

    /// Whether any motion key moves the carrot at `t_s` (as of the inputs fed so far).
    #[must_use]
    pub fn moving_at(&self, t_s: f64) -> bool {
        self.held.iter().flatten().any(|k| k.until_s > t_s)
    }

    /// Applies one key input at time `t_s`.
    pub fn key(&mut self, t_s: f64, input: KeyInput) {
        let t_s = self.advance(t_s);
        if self.quit {
            return;
        }
        let command = input.command;
        if let Some(index) = command.motion_index() {
            match input.kind {
                KeyKind::Release => self.held[index] = None,
                KeyKind::Press | KeyKind::Repeat => {
                    // Without the kitty protocol a terminal reports its auto-repeat as
                    // presses: a press of a key still moving is a repeat too.
                    let repeated = self.held[index].is_some_and(|k| k.until_s > t_s);
                    let timeout = if repeated {
                        self.settings.repeat_timeout_s
                    } else {
                        self.settings.first_repeat_timeout_s
                    };
                    self.held[index] = Some(HeldKey {
                        until_s: t_s + timeout.max(0.0),
                        repeated,
                    });
                    if let Some(opposite) = command.opposite().and_then(KeyCommand::motion_index) {
                        self.held[opposite] = None;
                    }
                }
            }
            return;
        }
        if input.kind == KeyKind::Release {
            return;
        }
        match command {
            KeyCommand::Hold => {
                self.held = [None; 8];
                self.snap = true;
            }
            KeyCommand::Quit => {
                self.held = [None; 8];
                self.snap = true;
                self.quit = true;
            }
            KeyCommand::Faster => {
                self.speed_m_s =
                    (self.speed_m_s * self.settings.speed_factor).min(self.settings.max_speed_m_s);
            }
            KeyCommand::Slower => {
                self.speed_m_s =
                    (self.speed_m_s / self.settings.speed_factor).max(self.settings.min_speed_m_s);
            }
            _ => {}
        }
    }

    /// Stops every motion and ends for good, as the Quit key does (for a source that fails).
    pub fn quit(&mut self) {
        if !self.quit {
            self.held = [None; 8];
            self.snap = true;
            self.quit = true;
        }
    }

    /// The reference at `t_s`, for a vehicle at `position_w`: the carrot moved by the keys
    /// held until `t_s`, on the vehicle after a Hold, and within `max_lead_m` of it.
    pub fn reference(&mut self, t_s: f64, position_w: &Vector3<f64>) -> Reference {
        self.advance(t_s);
        if self.snap {
            self.position_w = *position_w;
            self.snap = false;
        }
        let lead = self.position_w - position_w;
        let max_lead = self.settings.max_lead_m.max(0.0);
        if lead.norm() > max_lead {
            self.position_w = position_w + lead * (max_lead / lead.norm());
        }
        Reference {
            position_w: self.position_w,
            yaw_rad: self.yaw_rad,
        }
    }

    /// Moves the carrot from its time to `t_s` (if later) with the keys held, piece by piece
    /// between the keys' timeouts; returns the carrot's time after it.
    fn advance(&mut self, t_s: f64) -> f64 {
        if !self.t_s.is_finite() {
            self.t_s = t_s;
        }
        if t_s.is_nan() || t_s <= self.t_s {
            return self.t_s;
        }
        while self.t_s < t_s {
            // The next timeout before t_s ends this piece.
            let end = self
                .held
                .iter()
                .flatten()
                .map(|k| k.until_s)
                .filter(|u| *u > self.t_s)
                .fold(t_s, f64::min);
            let on = |c: KeyCommand| {
                c.motion_index()
                    .and_then(|i| self.held[i])
                    .is_some_and(|k| k.until_s >= end)
            };
            let axis = |plus: KeyCommand, minus: KeyCommand| {
                f64::from(u8::from(on(plus))) - f64::from(u8::from(on(minus)))
            };
            let surge = axis(KeyCommand::Forward, KeyCommand::Back);
            let sway = axis(KeyCommand::Left, KeyCommand::Right);
            let heave = axis(KeyCommand::Up, KeyCommand::Down);
            let turn = axis(KeyCommand::YawLeft, KeyCommand::YawRight);
            let ratio = self.speed_m_s / self.settings.speed_m_s;
            let planar = (surge * surge + sway * sway).sqrt();
            let scale = if planar > 0.0 {
                self.speed_m_s / planar
            } else {
                0.0
            };
            let (vx, vy) = (surge * scale, sway * scale);
            let vz = heave * self.settings.climb_rate_m_s * ratio;
            let omega = turn * self.settings.yaw_rate_rad_s * ratio;
            let tau = end - self.t_s;
            // Exact integral of the body-frame velocity over the turning heading:
            // ∫cos(ψ + ωt)dt = τ cos(ψ + ωτ/2) sinc(ωτ/2), ∫sin likewise.
            let half = omega * tau / 2.0;
            let sinc = if half.abs() < 1e-9 {
                1.0 - half * half / 6.0
            } else {
                half.sin() / half
            };
            let mid = self.yaw_rad + half;
            let (c, s) = (tau * mid.cos() * sinc, tau * mid.sin() * sinc);
            self.position_w += Vector3::new(vx * c - vy * s, vx * s + vy * c, vz * tau);
            self.yaw_rad = wrap_angle(self.yaw_rad + omega * tau);
            self.t_s = end;
            for key in &mut self.held {
                if key.is_some_and(|k| k.until_s <= end) {
                    *key = None;
                }
            }
        }
        self.t_s
    }
}

/// `angle` in (−π, π].
fn wrap_angle(angle: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let a = (angle + PI).rem_euclid(TAU) - PI;
    if a <= -PI { a + TAU } else { a }
}

/// What the operator shows on its status line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyboardStatus {
    /// Simulated time, s.
    pub t_s: f64,
    /// The vehicle's position, m.
    pub position_w: Vector3<f64>,
    /// The carrot (the operator's last reference).
    pub reference: Reference,
    /// The horizontal speed setting now, m/s.
    pub speed_m_s: f64,
    /// The filter's last tick, as [`fly_live`] reports it (h, correction, fail-safe).
    pub last_tick: Option<TickRecord>,
}

/// Where a [`KeyboardOperator`]'s key inputs come from.
pub trait KeySource {
    /// The key inputs that arrived since the last call, until simulated time `t_s`, each with
    /// its simulated time (non-decreasing, at most `t_s`). A live source waits here until the
    /// wall clock reaches `t_s` (pacing the flight) and may show `status`.
    ///
    /// # Errors
    /// [`KeyboardError::Terminal`] when the terminal cannot be read.
    fn keys_until(
        &mut self,
        t_s: f64,
        status: &KeyboardStatus,
    ) -> Result<Vec<(f64, KeyInput)>, KeyboardError>;

    /// Stop waiting for the wall clock (after Quit, the rest of the flight runs at full speed).
    fn stop_pacing(&mut self) {}
}

/// A recorded key sequence, played back in simulated time (tests, demos).
#[derive(Clone, Debug, Default)]
pub struct ScriptedKeys {
    keys: Vec<(f64, KeyInput)>,
    next: usize,
}

impl ScriptedKeys {
    /// The given inputs, sorted by time (stable: inputs at one time keep their order).
    #[must_use]
    pub fn new(mut keys: Vec<(f64, KeyInput)>) -> Self {
        keys.sort_by(|a, b| a.0.total_cmp(&b.0));
        Self { keys, next: 0 }
    }

    /// Adds a key held from `from_s` to `to_s` as a terminal without release events reports
    /// it: a press, then repeats every `1 / repeat_hz` seconds after `first_repeat_s`.
    #[must_use]
    pub fn held(
        mut self,
        command: KeyCommand,
        from_s: f64,
        to_s: f64,
        first_repeat_s: f64,
        repeat_hz: f64,
    ) -> Self {
        self.keys.push((from_s, KeyInput::press(command)));
        let mut t = from_s + first_repeat_s;
        let mut k = 0.0;
        while t <= to_s && repeat_hz > 0.0 {
            self.keys.push((t, KeyInput::repeat(command)));
            k += 1.0;
            t = from_s + first_repeat_s + k / repeat_hz;
        }
        Self::new(self.keys)
    }

    /// Adds one input.
    #[must_use]
    pub fn with(mut self, t_s: f64, input: KeyInput) -> Self {
        self.keys.push((t_s, input));
        Self::new(self.keys)
    }
}

impl KeySource for ScriptedKeys {
    fn keys_until(
        &mut self,
        t_s: f64,
        _status: &KeyboardStatus,
    ) -> Result<Vec<(f64, KeyInput)>, KeyboardError> {
        let end = self.next + self.keys[self.next..].partition_point(|(t, _)| *t <= t_s);
        let out = self.keys[self.next..end].to_vec();
        self.next = end;
        Ok(out)
    }
}

/// What a [`KeyboardOperator`] and the loop flying it ([`fly_live`]) share: the quit request
/// and a source's failure one way, the filter's last tick the other. Clones share one state.
#[derive(Clone, Debug, Default)]
pub struct KeyboardLink {
    shared: Arc<Mutex<LinkState>>,
}

#[derive(Debug, Default)]
struct LinkState {
    quit: bool,
    failure: Option<String>,
    last_tick: Option<TickRecord>,
}

impl KeyboardLink {
    fn with<T>(&self, f: impl FnOnce(&mut LinkState) -> T) -> T {
        let mut state = self.shared.lock().unwrap_or_else(PoisonError::into_inner);
        f(&mut state)
    }

    /// Whether the person quit (or the key source failed).
    #[must_use]
    pub fn quit_requested(&self) -> bool {
        self.with(|s| s.quit)
    }

    /// Asks the flight to end.
    pub fn request_quit(&self) {
        self.with(|s| s.quit = true);
    }

    /// Why the key source failed, if it did.
    #[must_use]
    pub fn failure(&self) -> Option<String> {
        self.with(|s| s.failure.clone())
    }

    /// The filter's last tick, for the status line.
    #[must_use]
    pub fn last_tick(&self) -> Option<TickRecord> {
        self.with(|s| s.last_tick)
    }

    fn set_last_tick(&self, tick: Option<TickRecord>) {
        self.with(|s| {
            if tick.is_some() {
                s.last_tick = tick;
            }
        });
    }

    fn fail(&self, reason: String) {
        self.with(|s| {
            s.quit = true;
            s.failure.get_or_insert(reason);
        });
    }
}

/// An [`Operator`] a person flies with keys: a [`KeyboardCarrot`] fed by a [`KeySource`].
///
/// When the source fails (the terminal cannot be read), the operator holds the vehicle and
/// asks the flight to end, as Quit does; [`fly_live`] then returns the failure.
pub struct KeyboardOperator<S> {
    carrot: KeyboardCarrot,
    source: S,
    link: KeyboardLink,
    last: Reference,
}

impl<S: KeySource> KeyboardOperator<S> {
    /// A carrot at `start` steered by the keys of `source`.
    ///
    /// # Errors
    /// [`KeyboardError::InvalidSetting`] for settings out of range.
    pub fn new(
        settings: KeyboardSettings,
        start: Reference,
        source: S,
    ) -> Result<Self, KeyboardError> {
        settings.validate()?;
        Ok(Self {
            carrot: KeyboardCarrot::new(settings, start),
            source,
            link: KeyboardLink::default(),
            last: start,
        })
    }

    /// The link to give [`fly_live`].
    #[must_use]
    pub fn link(&self) -> KeyboardLink {
        self.link.clone()
    }

    /// The key logic (speed, heading, quit).
    #[must_use]
    pub fn carrot(&self) -> &KeyboardCarrot {
        &self.carrot
    }
}

impl<S: KeySource> Operator for KeyboardOperator<S> {
    fn reference(&mut self, t_s: f64, position_w: &Vector3<f64>) -> Reference {
        let status = KeyboardStatus {
            t_s,
            position_w: *position_w,
            reference: self.last,
            speed_m_s: self.carrot.speed_m_s(),
            last_tick: self.link.last_tick(),
        };
        match self.source.keys_until(t_s, &status) {
            Ok(keys) => {
                for (t, input) in keys {
                    self.carrot.key(t, input);
                }
            }
            Err(e) => {
                self.link.fail(e.to_string());
                self.carrot.quit();
            }
        }
        if self.carrot.quit_requested() {
            self.link.request_quit();
            self.source.stop_pacing();
        }
        self.last = self.carrot.reference(t_s, position_w);
        self.last
    }
}

/// The length of the runs [`fly_live`] flies between looks at the quit request, s: a whole
/// number of filter periods (so the filter keeps its phase across runs) of at least 0.25 s.
#[must_use]
pub fn live_run_s(settings: &FlightSettings) -> f64 {
    let ticks_per_filter = match settings.pipeline.filter_model {
        crate::FilterModel::Position => {
            (settings.control_rate_hz / settings.filter_rate_hz).round()
        }
        crate::FilterModel::Lookahead { .. } | crate::FilterModel::Trajectory => 1.0,
    }
    .max(1.0);
    let wanted_ticks = (0.25 * settings.control_rate_hz).ceil();
    (wanted_ticks / ticks_per_filter).ceil().max(1.0) * ticks_per_filter / settings.control_rate_hz
}

/// Flies `flight` in runs of `run_s` (see [`live_run_s`]) until the operator behind `link`
/// quits or `max_duration_s` is flown; one report for the whole flight (the ticks of all
/// runs, the metrics over all of them). Before each run the link gets the last filter tick,
/// for the operator's status line.
///
/// # Errors
/// [`KeyboardError::Flight`] when a run fails, [`KeyboardError::Terminal`] when the key
/// source failed (the vehicle was held and the flight ended), and
/// [`KeyboardError::InvalidSetting`] for a non-positive `run_s`.
pub fn fly_live(
    flight: &mut Flight<'_>,
    operator: &mut dyn Operator,
    link: &KeyboardLink,
    perception: &mut dyn Perception,
    estimator: &mut dyn StateEstimator,
    max_duration_s: f64,
    run_s: f64,
) -> Result<FlightReport, KeyboardError> {
    if !run_s.is_finite() || run_s <= 0.0 {
        return Err(KeyboardError::InvalidSetting {
            name: "run_s",
            value: run_s,
            requirement: "finite and > 0",
        });
    }
    let mut total: Option<FlightReport> = None;
    let mut flown_s = 0.0;
    while flown_s < max_duration_s - 1e-9 && !link.quit_requested() {
        let run = run_s.min(max_duration_s - flown_s);
        let report = flight.run_with(operator, perception, estimator, run)?;
        if report.ticks.is_empty() && report.sim_time_s <= 0.0 {
            break;
        }
        flown_s += report.sim_time_s;
        link.set_last_tick(report.ticks.last().copied());
        total = Some(match total {
            None => report,
            Some(mut total) => {
                append(&mut total, report);
                total
            }
        });
    }
    if let Some(reason) = link.failure() {
        return Err(KeyboardError::Terminal(reason));
    }
    match total {
        Some(total) => Ok(total),
        // Nothing flown (quit before the start, or no time): an empty flight.
        None => Ok(flight.run_with(operator, perception, estimator, 0.0)?),
    }
}

/// Appends the run `next` to the flight `total` (its metrics over both).
fn append(total: &mut FlightReport, next: FlightReport) {
    let estimated = |r: &FlightReport| r.ticks.iter().filter(|t| t.estimated_w.is_some()).count();
    let (n_a, n_b) = (total.ticks.len() as f64, next.ticks.len() as f64);
    let (e_a, e_b) = (estimated(total) as f64, estimated(&next) as f64);
    let a = &mut total.summary;
    // Every field named, so that a new metric cannot be forgotten here.
    let crate::FlightSummary {
        distance_m,
        unsafe_teleop_references,
        unsafe_applied_references,
        unsafe_teleop_ticks,
        unsafe_applied_ticks,
        h_min_m,
        mean_correction_m,
        safe_teleop_ticks,
        mean_correction_safe_teleop_m,
        free_space_ticks,
        free_space_untouched_ticks,
        fail_safe_ticks,
        fail_safe,
        collision_steps,
        min_clearance_bound_m,
        position_error_rms_m,
        position_error_max_m,
    } = next.summary;
    a.distance_m += distance_m;
    a.unsafe_teleop_references += unsafe_teleop_references;
    a.unsafe_applied_references += unsafe_applied_references;
    a.unsafe_teleop_ticks += unsafe_teleop_ticks;
    a.unsafe_applied_ticks += unsafe_applied_ticks;
    a.h_min_m = a.h_min_m.min(h_min_m);
    if n_a + n_b > 0.0 {
        a.mean_correction_m = (a.mean_correction_m * n_a + mean_correction_m * n_b) / (n_a + n_b);
    }
    let (s_a, s_b) = (a.safe_teleop_ticks as f64, safe_teleop_ticks as f64);
    if s_a + s_b > 0.0 {
        a.mean_correction_safe_teleop_m = (a.mean_correction_safe_teleop_m * s_a
            + mean_correction_safe_teleop_m * s_b)
            / (s_a + s_b);
    }
    a.safe_teleop_ticks += safe_teleop_ticks;
    a.free_space_ticks += free_space_ticks;
    a.free_space_untouched_ticks += free_space_untouched_ticks;
    a.fail_safe_ticks += fail_safe_ticks;
    a.fail_safe.infeasible += fail_safe.infeasible;
    a.fail_safe.estimator_untrusted += fail_safe.estimator_untrusted;
    a.fail_safe.state_stale += fail_safe.state_stale;
    a.fail_safe.map_stale += fail_safe.map_stale;
    a.collision_steps += collision_steps;
    a.min_clearance_bound_m = a.min_clearance_bound_m.min(min_clearance_bound_m);
    if e_a + e_b > 0.0 {
        a.position_error_rms_m = ((a.position_error_rms_m.powi(2) * e_a
            + position_error_rms_m.powi(2) * e_b)
            / (e_a + e_b))
            .sqrt();
    }
    a.position_error_max_m = a.position_error_max_m.max(position_error_max_m);
    total.ticks.extend(next.ticks);
    total.sim_time_s += next.sim_time_s;
    total.wall_time_s += next.wall_time_s;
}

#[cfg(feature = "keyboard")]
pub use terminal::{TerminalKeys, key_input};

#[cfg(feature = "keyboard")]
mod terminal {
    //! The terminal part: raw mode, the key reader thread, pacing, the status line.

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

    use super::{KeyCommand, KeyInput, KeyKind, KeySource, KeyboardError, KeyboardStatus};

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
    pub fn key_input(event: &KeyEvent) -> Option<KeyInput> {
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
    /// elsewhere it stops after [`KeyboardSettings`](super::KeyboardSettings)' timeouts.
    #[derive(Debug)]
    pub struct TerminalKeys {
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
        pub fn open() -> Result<Self, KeyboardError> {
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
        pub fn reports_releases(&self) -> bool {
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
        fn collect(
            &mut self,
            deadline: Instant,
        ) -> Result<Vec<(Instant, KeyInput)>, KeyboardError> {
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
                reference: crate::Reference {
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
            status.last_tick = Some(crate::TickRecord {
                t_s: 12.0,
                position_w: status.position_w,
                estimated_w: None,
                teleop_w: status.position_w,
                applied_w: status.position_w,
                h_m: 0.42,
                teleop_h_m: 0.1,
                applied_h_m: 0.4,
                correction_m: 0.07,
                status: None,
                fail_safe: Some(crate::FailSafe::EstimatorUntrusted),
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn settings() -> KeyboardSettings {
        KeyboardSettings {
            max_lead_m: 1e6,
            ..KeyboardSettings::default()
        }
    }

    /// Keys that stay down until released (no timeout within a test's seconds), as a
    /// terminal with release events and repeats sees them.
    fn until_released() -> KeyboardSettings {
        KeyboardSettings {
            first_repeat_timeout_s: 100.0,
            repeat_timeout_s: 100.0,
            ..settings()
        }
    }

    fn start(yaw_rad: f64) -> Reference {
        Reference {
            position_w: Vector3::new(1.0, 2.0, 3.0),
            yaw_rad,
        }
    }

    fn near(a: &Vector3<f64>, b: &Vector3<f64>, tol: f64) -> bool {
        (a - b).norm() < tol
    }

    /// A key held from `from` to `to` with repeats every 1/30 s after 0.5 s, then released
    /// (or not: a terminal without release events).
    fn hold(carrot: &mut KeyboardCarrot, command: KeyCommand, from: f64, to: f64, release: bool) {
        let keys = ScriptedKeys::default().held(command, from, to, 0.5, 30.0);
        for (t, k) in keys.keys {
            carrot.key(t, k);
        }
        if release {
            carrot.key(to, KeyInput::release(command));
        }
    }

    #[test]
    fn holding_forward_moves_the_carrot_v_t_along_the_heading() {
        for psi in [0.0, 0.3, FRAC_PI_2, 2.5, -1.0, PI] {
            let s = settings();
            let v = s.speed_m_s;
            let mut c = KeyboardCarrot::new(s, start(psi));
            let t = 2.0;
            hold(&mut c, KeyCommand::Forward, 0.0, t, true);
            let r = c.reference(5.0, &Vector3::zeros());
            let expected = start(psi).position_w + v * t * Vector3::new(psi.cos(), psi.sin(), 0.0);
            assert!(near(&r.position_w, &expected, 1e-12), "{psi}: {r:?}");
            assert!((r.yaw_rad - psi).abs() < 1e-12);
        }
    }

    #[test]
    fn back_left_right_up_down_move_along_their_axes() {
        let psi: f64 = 0.7;
        let fwd = Vector3::new(psi.cos(), psi.sin(), 0.0);
        let left = Vector3::new(-psi.sin(), psi.cos(), 0.0);
        let s = settings();
        let (v, w) = (s.speed_m_s, s.climb_rate_m_s);
        for (command, direction) in [
            (KeyCommand::Back, -fwd * v),
            (KeyCommand::Left, left * v),
            (KeyCommand::Right, -left * v),
            (KeyCommand::Up, Vector3::z() * w),
            (KeyCommand::Down, -Vector3::z() * w),
        ] {
            let mut c = KeyboardCarrot::new(s.clone(), start(psi));
            hold(&mut c, command, 1.0, 2.5, true);
            let r = c.reference(4.0, &Vector3::zeros());
            let expected = start(psi).position_w + direction * 1.5;
            assert!(near(&r.position_w, &expected, 1e-12), "{command:?}: {r:?}");
        }
    }

    #[test]
    fn a_diagonal_moves_at_the_speed_not_faster() {
        let s = until_released();
        let v = s.speed_m_s;
        let mut c = KeyboardCarrot::new(s, start(0.0));
        c.key(0.0, KeyInput::press(KeyCommand::Forward));
        c.key(0.0, KeyInput::press(KeyCommand::Left));
        c.key(1.0, KeyInput::release(KeyCommand::Forward));
        c.key(1.0, KeyInput::release(KeyCommand::Left));
        let r = c.reference(2.0, &Vector3::zeros());
        let d = r.position_w - start(0.0).position_w;
        let h = v / 2f64.sqrt();
        assert!(near(&d, &Vector3::new(h, h, 0.0), 1e-12), "{d:?}");
    }

    #[test]
    fn turning_while_moving_forward_drives_an_arc() {
        let s = settings();
        let (v, omega) = (s.speed_m_s, s.yaw_rate_rad_s);
        let psi0 = 0.4;
        // A full turn: 2π/ω seconds forward while yawing left is a circle back to the start.
        let t_full = 2.0 * PI / omega;
        let mut c = KeyboardCarrot::new(s, start(psi0));
        c.key(0.0, KeyInput::press(KeyCommand::Forward));
        c.key(0.0, KeyInput::press(KeyCommand::YawLeft));
        // Asked at many times in between (the result must not depend on the steps).
        for k in 1..100 {
            // Keep the keys alive as a terminal's repeats would.
            let t = f64::from(k) * t_full / 100.0;
            c.key(t, KeyInput::repeat(KeyCommand::Forward));
            c.key(t, KeyInput::repeat(KeyCommand::YawLeft));
            let r = c.reference(t, &Vector3::zeros());
            // The circle of radius v/ω, centred to the left of the start.
            let centre =
                start(psi0).position_w + v / omega * Vector3::new(-psi0.sin(), psi0.cos(), 0.0);
            assert!(((r.position_w - centre).norm() - v / omega).abs() < 1e-9);
            assert!((wrap_angle(r.yaw_rad - (psi0 + omega * t))).abs() < 1e-9);
        }
        c.key(t_full, KeyInput::release(KeyCommand::Forward));
        c.key(t_full, KeyInput::release(KeyCommand::YawLeft));
        let r = c.reference(t_full + 1.0, &Vector3::zeros());
        assert!(near(&r.position_w, &start(psi0).position_w, 1e-9), "{r:?}");
        assert!(wrap_angle(r.yaw_rad - psi0).abs() < 1e-9);
        // A quarter turn from heading 0: (R, R) with R = v/ω.
        let mut c = KeyboardCarrot::new(until_released(), start(0.0));
        c.key(0.0, KeyInput::press(KeyCommand::Forward));
        c.key(0.0, KeyInput::press(KeyCommand::YawLeft));
        c.key(t_full / 4.0, KeyInput::release(KeyCommand::Forward));
        c.key(t_full / 4.0, KeyInput::release(KeyCommand::YawLeft));
        let d = c.reference(10.0, &Vector3::zeros()).position_w - start(0.0).position_w;
        let radius = v / omega;
        assert!(near(&d, &Vector3::new(radius, radius, 0.0), 1e-9), "{d:?}");
    }

    #[test]
    fn yaw_keys_turn_at_the_yaw_rate_and_wrap() {
        let s = settings();
        let omega = s.yaw_rate_rad_s;
        let mut c = KeyboardCarrot::new(s.clone(), start(3.0));
        hold(&mut c, KeyCommand::YawLeft, 0.0, 1.0, true);
        let r = c.reference(2.0, &Vector3::zeros());
        assert!((r.yaw_rad - wrap_angle(3.0 + omega)).abs() < 1e-12, "{r:?}");
        assert!(r.yaw_rad < 0.0, "wrapped into (-π, π]");
        assert_eq!(r.position_w, start(3.0).position_w);
        let mut c = KeyboardCarrot::new(s, start(0.0));
        hold(&mut c, KeyCommand::YawRight, 0.0, 2.0, true);
        assert!((c.reference(2.0, &Vector3::zeros()).yaw_rad + 2.0 * omega).abs() < 1e-12);
    }

    #[test]
    fn without_release_events_a_key_stops_after_its_timeout() {
        let s = settings();
        let (v, first, repeat) = (s.speed_m_s, s.first_repeat_timeout_s, s.repeat_timeout_s);
        // One press, nothing after it: it moves for the first-repeat timeout.
        let mut c = KeyboardCarrot::new(s.clone(), start(0.0));
        c.key(1.0, KeyInput::press(KeyCommand::Forward));
        assert!(c.moving_at(1.0 + first - 1e-9));
        assert!(!c.moving_at(1.0 + first));
        let r = c.reference(5.0, &Vector3::zeros());
        assert!((r.position_w.x - (1.0 + v * first)).abs() < 1e-12, "{r:?}");
        // Held for 3 s with repeats at 30 Hz after 0.5 s, never released: it moves until
        // the repeat timeout after the last repeat.
        let mut c = KeyboardCarrot::new(s, start(0.0));
        hold(&mut c, KeyCommand::Forward, 0.0, 3.0, false);
        let last_repeat = 0.5 + ((3.0 - 0.5) * 30.0_f64).floor() / 30.0;
        let r = c.reference(10.0, &Vector3::zeros());
        let expected = 1.0 + v * (last_repeat + repeat);
        assert!(
            (r.position_w.x - expected).abs() < 1e-9,
            "{r:?} vs {expected}"
        );
        // Asked halfway, the same motion so far (time is integrated, not sampled).
        let mut c2 = KeyboardCarrot::new(settings(), start(0.0));
        let keys = ScriptedKeys::default().held(KeyCommand::Forward, 0.0, 3.0, 0.5, 30.0);
        for (t, k) in keys.keys {
            c2.key(t, k);
            let _ = c2.reference(t, &Vector3::new(1.0 + t, 2.0, 3.0));
        }
        let r2 = c2.reference(10.0, &Vector3::zeros());
        assert!(near(&r.position_w, &r2.position_w, 1e-9));
    }

    #[test]
    fn repeats_reported_as_presses_count_as_repeats() {
        // Without the kitty protocol crossterm reports the auto-repeat as presses.
        let s = settings();
        let (v, repeat) = (s.speed_m_s, s.repeat_timeout_s);
        let mut c = KeyboardCarrot::new(s, start(0.0));
        c.key(0.0, KeyInput::press(KeyCommand::Forward));
        let mut t = 0.5;
        while t <= 2.0 + 1e-9 {
            c.key(t, KeyInput::press(KeyCommand::Forward));
            t += 0.04;
        }
        let last = t - 0.04;
        let r = c.reference(10.0, &Vector3::zeros());
        assert!(
            (r.position_w.x - (1.0 + v * (last + repeat))).abs() < 1e-9,
            "{r:?}"
        );
    }

    fn tick(t_s: f64, error_m: f64, correction_m: f64) -> TickRecord {
        let position_w = Vector3::new(t_s, 0.0, 1.0);
        TickRecord {
            t_s,
            position_w,
            estimated_w: Some(position_w + Vector3::new(0.0, error_m, 0.0)),
            teleop_w: position_w,
            applied_w: position_w,
            h_m: 0.3 - t_s / 100.0,
            teleop_h_m: 0.25 - t_s / 20.0,
            applied_h_m: 0.3,
            correction_m,
            status: None,
            fail_safe: None,
            clearance_m: 1.0 - t_s / 10.0,
            collided: false,
        }
    }

    /// A report over `ticks` with its metrics computed from them (as `Flight` does).
    fn report(ticks: Vec<TickRecord>, collisions: usize) -> FlightReport {
        let n = ticks.len() as f64;
        let errors: Vec<f64> = ticks
            .iter()
            .map(|t| (t.estimated_w.unwrap() - t.position_w).norm())
            .collect();
        let safe: Vec<&TickRecord> = ticks.iter().filter(|t| t.teleop_h_m >= 0.0).collect();
        let summary = crate::FlightSummary {
            distance_m: n * 0.5,
            unsafe_teleop_references: ticks.len(),
            unsafe_applied_references: 0,
            unsafe_teleop_ticks: 2 * ticks.len(),
            unsafe_applied_ticks: 1,
            h_min_m: ticks.iter().map(|t| t.h_m).fold(f64::INFINITY, f64::min),
            mean_correction_m: ticks.iter().map(|t| t.correction_m).sum::<f64>() / n,
            safe_teleop_ticks: safe.len(),
            mean_correction_safe_teleop_m: safe.iter().map(|t| t.correction_m).sum::<f64>()
                / safe.len().max(1) as f64,
            free_space_ticks: ticks.len(),
            free_space_untouched_ticks: 1,
            fail_safe_ticks: 1,
            fail_safe: crate::FailSafeCounts {
                infeasible: 1,
                ..Default::default()
            },
            collision_steps: collisions,
            min_clearance_bound_m: ticks
                .iter()
                .map(|t| t.clearance_m)
                .fold(f64::INFINITY, f64::min),
            position_error_rms_m: (errors.iter().map(|e| e * e).sum::<f64>() / n).sqrt(),
            position_error_max_m: errors.iter().copied().fold(0.0, f64::max),
        };
        FlightReport {
            ticks,
            summary,
            sim_time_s: n * 0.1,
            wall_time_s: n * 0.05,
        }
    }

    #[test]
    fn appending_runs_gives_the_metrics_of_the_whole_flight() {
        let all: Vec<TickRecord> = (0..7)
            .map(|k| {
                let k = f64::from(k);
                tick(k, 0.01 * (k + 1.0), 0.1 * k * k)
            })
            .collect();
        let whole = report(all.clone(), 5);
        let mut merged = report(all[..3].to_vec(), 2);
        append(&mut merged, report(all[3..].to_vec(), 3));
        assert_eq!(merged.ticks, whole.ticks);
        let (a, b) = (&merged.summary, &whole.summary);
        assert!((a.distance_m - b.distance_m).abs() < 1e-12);
        assert!((a.mean_correction_m - b.mean_correction_m).abs() < 1e-12);
        // Six of the seven operator references are in the safe set, three in each run.
        assert_eq!((a.safe_teleop_ticks, b.safe_teleop_ticks), (6, 6));
        assert!((a.mean_correction_safe_teleop_m - b.mean_correction_safe_teleop_m).abs() < 1e-12);
        assert!((a.position_error_rms_m - b.position_error_rms_m).abs() < 1e-12);
        assert!((a.position_error_max_m - b.position_error_max_m).abs() < 1e-12);
        assert!((a.h_min_m - b.h_min_m).abs() < 1e-12);
        assert!((a.min_clearance_bound_m - b.min_clearance_bound_m).abs() < 1e-12);
        assert_eq!(a.unsafe_teleop_references, b.unsafe_teleop_references);
        assert_eq!(a.unsafe_teleop_ticks, b.unsafe_teleop_ticks);
        assert_eq!(a.collision_steps, b.collision_steps);
        // Counted once a run.
        assert_eq!(a.unsafe_applied_ticks, 2);
        assert_eq!(a.fail_safe_ticks, 2);
        assert_eq!(a.fail_safe.infeasible, 2);
        assert_eq!(a.free_space_ticks, b.free_space_ticks);
        assert_eq!(a.free_space_untouched_ticks, 2);
        assert!((merged.sim_time_s - whole.sim_time_s).abs() < 1e-12);
        assert!((merged.wall_time_s - whole.wall_time_s).abs() < 1e-12);
    }

    #[test]
    fn a_repeat_after_the_timeout_is_a_new_press() {
        let s = settings();
        let (v, first) = (s.speed_m_s, s.first_repeat_timeout_s);
        let mut c = KeyboardCarrot::new(s, start(0.0));
        c.key(0.0, KeyInput::press(KeyCommand::Forward));
        c.key(2.0, KeyInput::repeat(KeyCommand::Forward));
        let r = c.reference(5.0, &Vector3::zeros());
        assert!(
            (r.position_w.x - (1.0 + 2.0 * v * first)).abs() < 1e-12,
            "{r:?}"
        );
    }

    #[test]
    fn the_opposite_key_cancels_and_the_last_pressed_wins() {
        let s = settings();
        let v = s.speed_m_s;
        let mut c = KeyboardCarrot::new(s, start(0.0));
        c.key(0.0, KeyInput::press(KeyCommand::Forward));
        c.key(0.3, KeyInput::press(KeyCommand::Back));
        c.key(0.5, KeyInput::release(KeyCommand::Back));
        // Forward's press is cancelled: its late release does nothing.
        c.key(0.6, KeyInput::release(KeyCommand::Forward));
        let r = c.reference(3.0, &Vector3::zeros());
        assert!(
            (r.position_w.x - (1.0 + v * 0.3 - v * 0.2)).abs() < 1e-12,
            "{r:?}"
        );
    }

    #[test]
    fn hold_puts_the_carrot_on_the_vehicle_and_stops_it() {
        let mut c = KeyboardCarrot::new(settings(), start(0.5));
        c.key(0.0, KeyInput::press(KeyCommand::Forward));
        c.key(0.2, KeyInput::press(KeyCommand::Hold));
        let vehicle = Vector3::new(1.1, 2.05, 3.0);
        let r = c.reference(1.0, &vehicle);
        assert_eq!(r.position_w, vehicle);
        assert!((r.yaw_rad - 0.5).abs() < 1e-15, "the heading stays");
        assert!(!c.moving_at(1.0));
        // It stays there while the vehicle moves on (a hold, not a follow).
        let r = c.reference(2.0, &(vehicle + Vector3::new(0.1, 0.0, 0.0)));
        assert_eq!(r.position_w, vehicle);
        assert!(!c.quit_requested());
    }

    #[test]
    fn quit_holds_for_good_and_ignores_later_keys() {
        let mut c = KeyboardCarrot::new(settings(), start(0.0));
        c.key(0.0, KeyInput::press(KeyCommand::Left));
        c.key(0.5, KeyInput::press(KeyCommand::Quit));
        assert!(c.quit_requested());
        let vehicle = Vector3::new(1.0, 2.3, 3.0);
        assert_eq!(c.reference(1.0, &vehicle).position_w, vehicle);
        c.key(1.5, KeyInput::press(KeyCommand::Forward));
        assert!(!c.moving_at(1.5));
        assert_eq!(c.reference(3.0, &Vector3::zeros()).position_w, vehicle);
    }

    #[test]
    fn speed_keys_scale_every_rate_within_bounds() {
        let s = until_released();
        let factor = s.speed_factor;
        let mut c = KeyboardCarrot::new(s.clone(), start(0.0));
        c.key(0.0, KeyInput::press(KeyCommand::Faster));
        c.key(0.0, KeyInput::repeat(KeyCommand::Faster));
        c.key(0.0, KeyInput::release(KeyCommand::Faster));
        assert!((c.speed_m_s() - s.speed_m_s * factor * factor).abs() < 1e-12);
        c.key(0.0, KeyInput::press(KeyCommand::Up));
        c.key(0.0, KeyInput::press(KeyCommand::YawLeft));
        c.key(1.0, KeyInput::release(KeyCommand::Up));
        c.key(1.0, KeyInput::release(KeyCommand::YawLeft));
        let r = c.reference(1.0, &Vector3::zeros());
        assert!((r.position_w.z - (3.0 + s.climb_rate_m_s * factor * factor)).abs() < 1e-12);
        assert!((r.yaw_rad - s.yaw_rate_rad_s * factor * factor).abs() < 1e-12);
        for _ in 0..100 {
            c.key(2.0, KeyInput::press(KeyCommand::Faster));
        }
        assert!((c.speed_m_s() - s.max_speed_m_s).abs() < 1e-12);
        for _ in 0..100 {
            c.key(2.0, KeyInput::press(KeyCommand::Slower));
        }
        assert!((c.speed_m_s() - s.min_speed_m_s).abs() < 1e-12);
    }

    #[test]
    fn the_reference_never_leads_the_vehicle_by_more_than_the_leash() {
        let s = KeyboardSettings::default();
        let (lead, v) = (s.max_lead_m, s.speed_m_s);
        let mut c = KeyboardCarrot::new(s, start(0.0));
        let vehicle = start(0.0).position_w;
        c.key(0.0, KeyInput::press(KeyCommand::Forward));
        // The vehicle does not move (the filter stops it): the carrot waits 1 m ahead.
        for k in 1..40 {
            let t = f64::from(k) * 0.1;
            c.key(t, KeyInput::repeat(KeyCommand::Forward));
            let r = c.reference(t, &vehicle);
            assert!(
                (r.position_w - vehicle).norm() <= lead + 1e-12,
                "{t}: {r:?}"
            );
            if t < lead / v {
                assert!((r.position_w.x - (vehicle.x + v * t)).abs() < 1e-12);
            } else {
                assert!(((r.position_w - vehicle).norm() - lead).abs() < 1e-12);
            }
        }
        // Stopping now: the carrot is 1 m ahead, not 2 m.
        c.key(4.0, KeyInput::release(KeyCommand::Forward));
        let r = c.reference(4.0, &vehicle);
        assert!((r.position_w.x - (vehicle.x + lead)).abs() < 1e-9, "{r:?}");
        // A vehicle pushed aside pulls the carrot along.
        let pushed = vehicle + Vector3::new(0.0, 3.0, 0.0);
        let r = c.reference(5.0, &pushed);
        assert!(((r.position_w - pushed).norm() - lead).abs() < 1e-12);
    }

    #[test]
    fn time_going_back_and_the_first_input_are_handled() {
        let s = settings();
        let v = s.speed_m_s;
        let mut c = KeyboardCarrot::new(s, start(0.0));
        // The first input starts the clock, wherever it starts.
        c.key(100.0, KeyInput::press(KeyCommand::Forward));
        // An input stamped earlier counts at the latest time seen.
        c.key(99.0, KeyInput::release(KeyCommand::Forward));
        let r = c.reference(101.0, &Vector3::zeros());
        assert_eq!(r.position_w, start(0.0).position_w);
        c.key(101.0, KeyInput::press(KeyCommand::Forward));
        c.key(101.5, KeyInput::release(KeyCommand::Forward));
        let r = c.reference(50.0, &Vector3::zeros());
        assert!((r.position_w.x - (1.0 + 0.5 * v)).abs() < 1e-12);
    }

    #[test]
    fn settings_are_validated() {
        assert!(KeyboardSettings::default().validate().is_ok());
        let bad = [
            KeyboardSettings {
                speed_m_s: -1.0,
                ..KeyboardSettings::default()
            },
            KeyboardSettings {
                speed_factor: 1.0,
                ..KeyboardSettings::default()
            },
            KeyboardSettings {
                max_lead_m: f64::NAN,
                ..KeyboardSettings::default()
            },
            KeyboardSettings {
                speed_m_s: 5.0,
                ..KeyboardSettings::default()
            },
        ];
        for s in bad {
            assert!(
                matches!(s.validate(), Err(KeyboardError::InvalidSetting { .. })),
                "{s:?}"
            );
            let source = ScriptedKeys::default();
            assert!(KeyboardOperator::new(s, start(0.0), source).is_err());
        }
    }

    #[test]
    fn the_operator_plays_scripted_keys_and_tells_the_link_on_quit() {
        let keys = ScriptedKeys::new(vec![
            (0.0, KeyInput::press(KeyCommand::Right)),
            (0.5, KeyInput::release(KeyCommand::Right)),
            (1.0, KeyInput::press(KeyCommand::Quit)),
        ]);
        let s = settings();
        let v = s.speed_m_s;
        let mut op = KeyboardOperator::new(s, start(0.0), keys).unwrap();
        let link = op.link();
        let r = op.reference(0.0, &start(0.0).position_w);
        assert_eq!(r.position_w, start(0.0).position_w);
        let r = op.reference(0.8, &start(0.0).position_w);
        assert!((r.position_w.y - (2.0 - 0.5 * v)).abs() < 1e-12, "{r:?}");
        assert!(!link.quit_requested());
        let here = Vector3::new(1.0, 1.6, 3.0);
        assert_eq!(op.reference(1.2, &here).position_w, here);
        assert!(link.quit_requested());
        assert!(link.failure().is_none());
        assert!(op.carrot().quit_requested());
    }

    #[test]
    fn a_failing_source_holds_and_reports() {
        struct Broken;
        impl KeySource for Broken {
            fn keys_until(
                &mut self,
                _t_s: f64,
                _status: &KeyboardStatus,
            ) -> Result<Vec<(f64, KeyInput)>, KeyboardError> {
                Err(KeyboardError::Terminal("gone".into()))
            }
        }
        let mut op = KeyboardOperator::new(settings(), start(0.0), Broken).unwrap();
        let link = op.link();
        let here = Vector3::new(0.5, 0.5, 0.5);
        assert_eq!(op.reference(0.0, &here).position_w, here);
        assert!(link.quit_requested());
        assert_eq!(link.failure().as_deref(), Some("terminal: gone"));
    }

    #[test]
    fn scripted_held_keys_repeat_at_the_given_rate() {
        let keys = ScriptedKeys::default()
            .held(KeyCommand::Up, 1.0, 2.0, 0.5, 10.0)
            .with(0.5, KeyInput::press(KeyCommand::Hold));
        let times: Vec<f64> = keys.keys.iter().map(|(t, _)| *t).collect();
        let expected = [0.5, 1.0, 1.5, 1.6, 1.7, 1.8, 1.9, 2.0];
        assert_eq!(times.len(), expected.len(), "{times:?}");
        for (t, e) in times.iter().zip(expected) {
            assert!((t - e).abs() < 1e-12, "{times:?}");
        }
        assert_eq!(keys.keys[1].1, KeyInput::press(KeyCommand::Up));
        assert_eq!(keys.keys[2].1, KeyInput::repeat(KeyCommand::Up));
    }

    #[test]
    fn run_lengths_are_whole_filter_periods() {
        let mut s = FlightSettings::default();
        s.pipeline.filter_model = crate::FilterModel::Position;
        // 6 Hz at 60 Hz: 10 ticks a period, 15 wanted -> 2 periods, 1/3 s.
        assert!((live_run_s(&s) - 1.0 / 3.0).abs() < 1e-12);
        s.filter_rate_hz = 7.5;
        assert!((live_run_s(&s) - 16.0 / 60.0).abs() < 1e-12);
        s.filter_rate_hz = 1.0;
        assert!((live_run_s(&s) - 1.0).abs() < 1e-12);
        s.pipeline.filter_model = crate::FilterModel::LOOKAHEAD;
        assert!((live_run_s(&s) - 0.25).abs() < 1e-12);
    }

    #[test]
    fn wrap_angle_stays_in_the_half_open_interval() {
        for a in [-10.0, -PI, -3.0, 0.0, 3.0, PI, 7.0, 100.0] {
            let w = wrap_angle(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            let turns = (w - a) / (2.0 * PI);
            assert!((turns - turns.round()).abs() < 1e-9, "{a} -> {w}");
        }
        assert!((wrap_angle(-PI) - PI).abs() < 1e-15);
    }
}
