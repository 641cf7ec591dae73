//! The key-to-reference logic: key events in, the carrot (the reference) at a time out.

use nalgebra::Vector3;

use super::KeyboardError;
use crate::Reference;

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

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use crate::keyboard::{KeyboardOperator, ScriptedKeys};
    use nalgebra::Vector3;
    use std::f64::consts::{FRAC_PI_2, PI};

    pub(in crate::keyboard) fn settings() -> KeyboardSettings {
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

    pub(in crate::keyboard) fn start(yaw_rad: f64) -> Reference {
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
