//! One stage's arithmetic for one session or several at once: the [`Lane`] a stage is written
//! over, `f64` for a session alone and the batch's four-lane type (`crate::batch::lanes::F4`)
//! for four sessions side by side. A two-joint value is a [`V2`], operated on component by
//! component in one order, so that a stage written once gives each lane the scalar stage's
//! result to the bit (no fused multiply-add is formed: Rust never contracts).
//!
//! A stage written over a lane is a generic function of its state and inputs; the scalar stage
//! calls it with `f64`, the batch with the four-lane type. Ported so far: the PD (eq. 17) and
//! the admittance (eq. 19).

use std::ops::{Add, Div, Mul, Neg, Sub};

/// A value per session: `f64` for one, a vector of lanes for several. Each operation is the
/// IEEE-754 operation of `f64`, lane by lane.
pub trait Lane:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + Mul<f64, Output = Self>
{
    /// The same value in every lane.
    fn splat(x: f64) -> Self;
}

impl Lane for f64 {
    #[inline(always)]
    fn splat(x: f64) -> f64 {
        x
    }
}

/// A two-joint value of lanes (joint 1, joint 2).
pub type V2<L> = [L; 2];

/// Component by component: `f(a[j], b[j])` for both joints, joint 1 first.
#[inline(always)]
pub fn zip2<L: Lane>(a: &V2<L>, b: &V2<L>, f: impl Fn(L, L) -> L) -> V2<L> {
    [f(a[0], b[0]), f(a[1], b[1])]
}
