//! A gamepad as a remote operator's jog (TELEOP.md T6): the left stick is the hand's velocity
//! in the robot's base frame, streamed only while the deadman button is held; a radial
//! deadzone removes the stick's rest noise (rescaled so that speed grows from zero at its
//! edge); releasing the deadman — or the pad going away — sends exactly one zero twist, the
//! explicit end the robot's teleop stage decelerates on within two ticks. Pure: inputs in,
//! commands out, no clock and no device.

/// The mapping's parameters (`rehab-gamepad`'s flags).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PadConfig {
    /// The stick's deflection below which it reads as rest (0–1).
    pub deadzone: f64,
    /// The hand's speed at full deflection, m/s.
    pub full_scale_m_per_s: f64,
}

impl Default for PadConfig {
    fn default() -> PadConfig {
        PadConfig {
            deadzone: 0.15,
            full_scale_m_per_s: 0.05,
        }
    }
}

impl PadConfig {
    /// The error naming the flag and its rule, if any.
    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..0.9).contains(&self.deadzone) {
            return Err(format!("--deadzone {}: must be in [0, 0.9)", self.deadzone));
        }
        if !(self.full_scale_m_per_s > 0.0 && self.full_scale_m_per_s <= 0.2) {
            return Err(format!(
                "--full-scale-m-per-s {}: must be in (0, 0.2]",
                self.full_scale_m_per_s
            ));
        }
        Ok(())
    }
}

/// What the pad did, as the mapping reads it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PadInput {
    /// The deadman button went down (true) or up (false).
    Deadman(bool),
    /// The left stick's x (right +) moved to this value in [-1, 1].
    StickX(f64),
    /// The left stick's y (up +) moved to this value in [-1, 1].
    StickY(f64),
    /// The pad was disconnected: as a deadman release.
    Lost,
}

/// What to send.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PadCommand {
    /// A twist: the hand's velocity (x, y), m/s; (0, 0) once on release.
    Twist([f64; 2]),
}

/// The mapping's state.
#[derive(Debug, Clone, Default)]
pub struct PadMapper {
    config: PadConfig,
    held: bool,
    stick: [f64; 2],
    /// A release not yet answered by its zero twist.
    release_pending: bool,
}

/// A stick value in [-1, 1], non-finite as rest.
fn sanitized(v: f64) -> f64 {
    if v.is_finite() {
        v.clamp(-1.0, 1.0)
    } else {
        0.0
    }
}

impl PadMapper {
    /// A mapper with the deadman up and the stick at rest.
    pub fn new(config: PadConfig) -> PadMapper {
        PadMapper {
            config,
            ..PadMapper::default()
        }
    }

    /// Takes one input.
    pub fn input(&mut self, i: PadInput) {
        match i {
            PadInput::Deadman(down) => {
                self.release_pending |= self.held && !down;
                self.held = down;
            }
            PadInput::Lost => {
                self.release_pending |= self.held;
                self.held = false;
                self.stick = [0.0; 2];
            }
            PadInput::StickX(v) => self.stick[0] = sanitized(v),
            PadInput::StickY(v) => self.stick[1] = sanitized(v),
        }
    }

    /// The command of this stream tick: the stick's velocity while the deadman is held, one
    /// zero twist after a release, else nothing.
    pub fn tick(&mut self) -> Option<PadCommand> {
        if self.held {
            self.release_pending = false;
            return Some(PadCommand::Twist(self.velocity()));
        }
        std::mem::take(&mut self.release_pending).then_some(PadCommand::Twist([0.0; 2]))
    }

    /// The stick through the radial deadzone, scaled to m/s (its norm at most full scale).
    pub fn velocity(&self) -> [f64; 2] {
        let [x, y] = self.stick;
        let r = x.hypot(y);
        let dz = self.config.deadzone;
        if r <= dz {
            return [0.0; 2];
        }
        let gain = ((r.min(1.0) - dz) / (1.0 - dz)) * self.config.full_scale_m_per_s / r;
        [x * gain, y * gain]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn norm(v: [f64; 2]) -> f64 {
        v[0].hypot(v[1])
    }

    #[test]
    fn nothing_streams_without_the_deadman_and_the_stick_s_rest_noise_is_zero() {
        let mut m = PadMapper::new(PadConfig::default());
        m.input(PadInput::StickX(0.8));
        assert_eq!(m.tick(), None, "the deadman is up");
        m.input(PadInput::StickX(0.1));
        m.input(PadInput::StickY(-0.1));
        m.input(PadInput::Deadman(true));
        assert_eq!(
            m.tick(),
            Some(PadCommand::Twist([0.0, 0.0])),
            "inside the deadzone"
        );
        m.input(PadInput::StickX(1.0));
        m.input(PadInput::StickY(0.0));
        let Some(PadCommand::Twist(v)) = m.tick() else {
            panic!()
        };
        assert!((v[0] - 0.05).abs() < 1e-12 && v[1] == 0.0, "{v:?}");
        // Speed grows continuously from the deadzone's edge.
        m.input(PadInput::StickX(0.16));
        let Some(PadCommand::Twist(v)) = m.tick() else {
            panic!()
        };
        assert!(norm(v) > 0.0 && norm(v) < 0.001, "{v:?}");
    }

    #[test]
    fn a_release_or_a_lost_pad_sends_exactly_one_zero_twist() {
        let mut m = PadMapper::new(PadConfig::default());
        m.input(PadInput::Deadman(true));
        m.input(PadInput::StickY(0.9));
        assert!(matches!(m.tick(), Some(PadCommand::Twist(v)) if v[1] > 0.0));
        m.input(PadInput::Deadman(false));
        assert_eq!(m.tick(), Some(PadCommand::Twist([0.0, 0.0])));
        assert_eq!(m.tick(), None, "one zero command, not a stream");
        // Pressed and released between two ticks: still one zero twist.
        m.input(PadInput::Deadman(true));
        m.input(PadInput::Deadman(false));
        assert_eq!(m.tick(), Some(PadCommand::Twist([0.0, 0.0])));
        assert_eq!(m.tick(), None);
        // The pad unplugged mid-jog: as a release, and the stick reads rest after.
        m.input(PadInput::Deadman(true));
        m.tick();
        m.input(PadInput::Lost);
        assert_eq!(m.tick(), Some(PadCommand::Twist([0.0, 0.0])));
        assert_eq!(m.tick(), None);
        m.input(PadInput::Deadman(true));
        assert_eq!(m.tick(), Some(PadCommand::Twist([0.0, 0.0])));
    }

    #[test]
    fn any_stick_values_give_a_finite_velocity_within_full_scale() {
        let mut m = PadMapper::new(PadConfig::default());
        m.input(PadInput::Deadman(true));
        let values = [
            f64::NAN,
            f64::INFINITY,
            -f64::INFINITY,
            1e9,
            -1e9,
            1.0,
            -1.0,
            0.5,
            0.0,
        ];
        for x in values {
            for y in values {
                m.input(PadInput::StickX(x));
                m.input(PadInput::StickY(y));
                let Some(PadCommand::Twist(v)) = m.tick() else {
                    panic!()
                };
                assert!(v.iter().all(|c| c.is_finite()), "{x} {y}: {v:?}");
                assert!(norm(v) <= 0.05 + 1e-12, "{x} {y}: {v:?}");
            }
        }
        assert!(PadConfig {
            deadzone: 0.95,
            ..PadConfig::default()
        }
        .validate()
        .unwrap_err()
        .contains("--deadzone"));
        assert!(PadConfig::default().validate().is_ok());
    }
}
