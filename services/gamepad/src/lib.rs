//! `rehab-gamepad`: a gamepad as a remote operator (TELEOP.md T6). It takes the robot's lease
//! with a `teleop_acquire` on `rehab/<robot>/cmd`, reads the pad through `gilrs`, maps it with
//! [`mapping`] (deadman, deadzone, one zero command on release) and streams
//! `geometry_msgs/msg/Twist` in CDR on the native key `rehab/<robot>/teleop/cmd` with its
//! 32-byte attachment at 50 Hz while the deadman is held (each command renews the lease); it
//! releases the lease on Ctrl-C. The robot enforces every limit: the pad only asks.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

pub mod mapping;

pub use mapping::{PadCommand, PadConfig, PadInput, PadMapper};

/// The pad's event as the mapping reads it: the left bumper is the deadman, the left stick
/// the velocity (gilrs's y is up +), a disconnection a release; any other, nothing.
pub fn input_of(event: &gilrs::EventType) -> Option<PadInput> {
    use gilrs::{Axis, Button, EventType};
    match *event {
        EventType::ButtonPressed(Button::LeftTrigger, _) => Some(PadInput::Deadman(true)),
        EventType::ButtonReleased(Button::LeftTrigger, _) => Some(PadInput::Deadman(false)),
        EventType::AxisChanged(Axis::LeftStickX, v, _) => Some(PadInput::StickX(v as f64)),
        EventType::AxisChanged(Axis::LeftStickY, v, _) => Some(PadInput::StickY(v as f64)),
        EventType::Disconnected => Some(PadInput::Lost),
        _ => None,
    }
}

/// A twist in CDR (little-endian encapsulation), linear x, y; the rest zero.
pub fn twist_cdr(v: [f64; 2]) -> Vec<u8> {
    let mut b = vec![0x00, 0x01, 0x00, 0x00];
    for x in [v[0], v[1], 0.0, 0.0, 0.0, 0.0] {
        b.extend_from_slice(&x.to_le_bytes());
    }
    b
}

/// The native key's attachment: lease, seq, CLOCK_MONOTONIC and wall clock, ns.
pub fn attachment(lease: u64, seq: u64, mono_ns: u64, wall_ns: u64) -> [u8; 32] {
    let mut a = [0; 32];
    for (i, v) in [lease, seq, mono_ns, wall_ns].into_iter().enumerate() {
        a[8 * i..8 * i + 8].copy_from_slice(&v.to_le_bytes());
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_twist_is_52_bytes_of_cdr_and_the_attachment_32() {
        let b = twist_cdr([0.01, -0.02]);
        assert_eq!(b.len(), 52);
        assert_eq!(&b[4..12], &0.01f64.to_le_bytes());
        assert_eq!(&b[12..20], &(-0.02f64).to_le_bytes());
        // The robot's own decoder reads it as the twist sent.
        use rehab_telemetry::teleop::{decode, TeleopType};
        let (s, why) = decode(TeleopType::Twist, &b, "robot1", 1024);
        assert_eq!((why, &s.values[..2]), (None, &[0.01, -0.02][..]));
        let a = attachment(7, 9, 11, 13);
        assert_eq!(&a[8..16], &9u64.to_le_bytes());
        assert_eq!(
            input_of(&gilrs::EventType::Disconnected),
            Some(PadInput::Lost)
        );
        assert_eq!(input_of(&gilrs::EventType::Connected), None);
    }
}
