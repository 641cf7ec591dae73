//! Where the keys come from, and the operator that turns them into references.

use std::sync::{Arc, Mutex, PoisonError};

use nalgebra::Vector3;

use super::{KeyCommand, KeyInput, KeyboardCarrot, KeyboardError, KeyboardSettings};
use crate::{Operator, Reference, TickRecord};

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
    /// The filter's last tick, as [`fly_live`](crate::fly_live) reports it (h, correction, fail-safe).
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
    pub(super) keys: Vec<(f64, KeyInput)>,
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

/// What a [`KeyboardOperator`] and the loop flying it ([`fly_live`](crate::fly_live)) share: the quit request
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

    pub(super) fn set_last_tick(&self, tick: Option<TickRecord>) {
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
/// asks the flight to end, as Quit does; [`fly_live`](crate::fly_live) then returns the failure.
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

    /// The link to give [`fly_live`](crate::fly_live).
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::keyboard::carrot::tests::{settings, start};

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
}
