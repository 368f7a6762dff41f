//! The one place a drive's units meet the arm's: encoder counts ↔ joint radians, counts per
//! second ↔ rad/s, per-mille of rated torque ↔ joint N·m — through the gear ratio, the
//! mounting direction and the zero offset (CiA 402 §6.4 "factor group", done on the master).
//!
//! A joint angle θ and a motor position p in counts relate as
//! `p = offset + direction · θ · gear · counts_per_rev / 2π`; a joint torque τ and the
//! drive's target torque t (INT16, ‰ of the motor's rated torque) as
//! `t = direction · 1000 · τ / (gear · rated)`.

use std::f64::consts::TAU;

/// How one joint's drive counts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointScaling {
    /// Encoder counts per motor revolution.
    pub counts_per_rev: u32,
    /// Motor revolutions per joint revolution.
    pub gear_ratio: f64,
    /// +1 or −1: whether a positive motor turn is a positive joint angle.
    pub direction: i8,
    /// The motor's rated torque (0x6076), N·m.
    pub rated_torque_nm: f64,
    /// Counts at joint angle 0.
    pub zero_offset_counts: i32,
}

impl JointScaling {
    fn counts_per_rad(&self) -> f64 {
        self.direction as f64 * self.gear_ratio * self.counts_per_rev as f64 / TAU
    }

    /// Joint radians of a motor position.
    pub fn rad(&self, counts: i32) -> f64 {
        (counts as i64 - self.zero_offset_counts as i64) as f64 / self.counts_per_rad()
    }

    /// The motor position of a joint angle, rounded to the nearest count; `None` beyond INT32.
    pub fn counts(&self, rad: f64) -> Option<i32> {
        let c = (rad * self.counts_per_rad()).round() + self.zero_offset_counts as f64;
        (c.is_finite() && c >= i32::MIN as f64 && c <= i32::MAX as f64).then_some(c as i32)
    }

    /// The motor position of a joint angle, saturated to INT32 (NaN: 0), as a drive's
    /// position register holds it.
    pub fn counts_saturating(&self, rad: f64) -> i32 {
        let c = (rad * self.counts_per_rad()).round() + self.zero_offset_counts as f64;
        if c.is_nan() {
            0
        } else {
            c.clamp(i32::MIN as f64, i32::MAX as f64) as i32
        }
    }

    /// Joint rad/s of a motor velocity in counts per second.
    pub fn rad_per_s(&self, counts_per_s: i32) -> f64 {
        counts_per_s as f64 / self.counts_per_rad()
    }

    /// The motor velocity (counts/s) of a joint speed, saturated to INT32.
    pub fn counts_per_s(&self, rad_per_s: f64) -> i32 {
        let c = (rad_per_s * self.counts_per_rad()).round();
        if c.is_nan() {
            0
        } else {
            c.clamp(i32::MIN as f64, i32::MAX as f64) as i32
        }
    }

    /// Joint N·m per ‰ of the motor's rated torque.
    fn nm_per_permille(&self) -> f64 {
        self.direction as f64 * self.gear_ratio * self.rated_torque_nm / 1000.0
    }

    /// The target torque (‰ of rated, INT16) of a joint torque, rounded to the nearest ‰ and
    /// saturated to INT16 (the plant's limits keep it far inside).
    pub fn permille(&self, joint_nm: f64) -> i16 {
        let t = (joint_nm / self.nm_per_permille()).round();
        if t.is_nan() {
            0
        } else {
            t.clamp(i16::MIN as f64, i16::MAX as f64) as i16
        }
    }

    /// The joint torque of a drive torque in ‰ of rated.
    pub fn joint_nm(&self, permille: i16) -> f64 {
        permille as f64 * self.nm_per_permille()
    }

    /// The finest joint torque step, N·m.
    pub fn torque_resolution_nm(&self) -> f64 {
        self.nm_per_permille().abs()
    }

    /// The finest joint angle step, rad.
    pub fn angle_resolution_rad(&self) -> f64 {
        1.0 / self.counts_per_rad().abs()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn scaling() -> impl Strategy<Value = JointScaling> {
        (
            prop::sample::select(vec![1024u32, 4096, 16384, 1 << 20]),
            1.0f64..160.0,
            prop::sample::select(vec![1i8, -1]),
            0.05f64..5.0,
            -1_000_000i32..1_000_000,
        )
            .prop_map(|(c, g, d, r, o)| JointScaling {
                counts_per_rev: c,
                gear_ratio: g,
                direction: d,
                rated_torque_nm: r,
                zero_offset_counts: o,
            })
    }

    #[test]
    fn one_joint_revolution_is_gear_times_counts() {
        let s = JointScaling {
            counts_per_rev: 4096,
            gear_ratio: 50.0,
            direction: -1,
            rated_torque_nm: 0.25,
            zero_offset_counts: 1000,
        };
        assert_eq!(s.counts(TAU), Some(1000 - 4096 * 50));
        assert_eq!(s.rad(1000), 0.0);
        // 1000 ‰ of 0.25 N·m through a 50:1 gear is 12.5 N·m at the joint, reversed.
        assert_eq!(s.joint_nm(1000), -12.5);
        assert_eq!(s.permille(-10.0), 800);
        assert_eq!(s.permille(f64::NAN), 0);
        // Saturated (reversed: a huge positive joint torque is the most negative motor one).
        assert_eq!(s.permille(1e12), i16::MIN);
        assert_eq!(s.counts(1e12), None);
        assert_eq!(
            s.counts_saturating(1e12),
            i32::MIN,
            "reversed: the lowest count"
        );
        assert_eq!(s.counts_saturating(f64::NAN), 0);
        assert!((s.torque_resolution_nm() - 0.0125).abs() < 1e-15);
    }

    proptest! {
        #[test]
        fn angles_round_trip_within_half_a_count(s in scaling(), rad in -3.2f64..3.2) {
            let c = s.counts(rad).unwrap();
            prop_assert!((s.rad(c) - rad).abs() <= 0.5 * s.angle_resolution_rad() * (1.0 + 1e-9));
            prop_assert_eq!(s.counts(s.rad(c)), Some(c));
        }

        #[test]
        fn torques_round_trip_within_half_a_permille(s in scaling(), nm in -10.0f64..10.0) {
            let t = s.permille(nm);
            if (nm / s.torque_resolution_nm()).abs() < i16::MAX as f64 {
                prop_assert!((s.joint_nm(t) - nm).abs() <= 0.5 * s.torque_resolution_nm() * (1.0 + 1e-9));
            }
            // The sign follows the direction: a positive joint torque is a positive motor
            // torque exactly when the direction is +1.
            if t != 0 {
                prop_assert_eq!((t > 0) == (nm > 0.0), s.direction == 1);
            }
        }

        #[test]
        fn velocities_scale_like_angles(s in scaling(), w in -20.0f64..20.0) {
            let c = s.counts_per_s(w);
            prop_assert!((s.rad_per_s(c) - w).abs() <= 0.5 * s.angle_resolution_rad() * (1.0 + 1e-9));
        }
    }
}
