//! Four sessions' values side by side: the lane type [`F4`] the batch steps its sessions in,
//! and sin/cos of four angles at once to the bit of [`crate::robot::sin_cos`] (musl's
//! kernels, FreeBSD `k_sin.c`/`k_cos.c`, with `rem_pio2`'s one-round reductions for
//! |x| ≤ 5π/4 done lane-wise; any other lane takes the scalar function).
//!
//! Every operation is the IEEE-754 operation the scalar code does, in its order: a lane's
//! result is the scalar stage's, bit for bit. No fused multiply-add is formed (Rust never
//! contracts), so the compiler's vector instructions change the speed and nothing else.

use std::ops::{Add, Div, Mul, Neg, Sub};

use crate::robot::sin_cos;

/// Lanes in a batch.
pub const LANES: usize = 4;

/// One f64 per lane.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct F4(pub [f64; LANES]);

/// One flag per lane (a lane that left the normal path, or one a condition holds in).
pub type M4 = [bool; LANES];

impl F4 {
    /// The same value in every lane.
    #[inline(always)]
    pub fn splat(x: f64) -> F4 {
        F4([x; LANES])
    }

    /// The lanes from a function of the lane index.
    #[inline(always)]
    pub fn from_fn(f: impl FnMut(usize) -> f64) -> F4 {
        F4(std::array::from_fn(f))
    }

    /// Lane-wise map.
    #[inline(always)]
    pub fn map(self, f: impl Fn(f64) -> f64) -> F4 {
        let a = self.0;
        F4([f(a[0]), f(a[1]), f(a[2]), f(a[3])])
    }

    /// Lane-wise combination.
    #[inline(always)]
    pub fn zip(self, o: F4, f: impl Fn(f64, f64) -> f64) -> F4 {
        let (a, b) = (self.0, o.0);
        F4([f(a[0], b[0]), f(a[1], b[1]), f(a[2], b[2]), f(a[3], b[3])])
    }

    /// |x|.
    #[inline(always)]
    pub fn abs(self) -> F4 {
        self.map(f64::abs)
    }

    /// √x.
    #[inline(always)]
    pub fn sqrt(self) -> F4 {
        self.map(f64::sqrt)
    }

    /// `f64::max` lane-wise (the scalar code's peak and projection).
    #[inline(always)]
    pub fn max(self, o: F4) -> F4 {
        self.zip(o, f64::max)
    }

    /// `f64::min` lane-wise.
    #[inline(always)]
    pub fn min(self, o: F4) -> F4 {
        self.zip(o, f64::min)
    }

    /// Lanes where `|x| ≤ bound` is false (NaN and ±∞ included): the samples' plausibility.
    #[inline(always)]
    #[allow(clippy::neg_cmp_op_on_partial_ord)] // the negation is the point: NaN is beyond
    pub fn beyond(self, bound: f64) -> M4 {
        let b = self.abs().0;
        [
            !(b[0] <= bound),
            !(b[1] <= bound),
            !(b[2] <= bound),
            !(b[3] <= bound),
        ]
    }

    /// Lanes equal to `v`.
    #[inline(always)]
    pub fn eq(self, v: f64) -> M4 {
        let a = self.0;
        [a[0] == v, a[1] == v, a[2] == v, a[3] == v]
    }

    /// x − x: 0 where x is finite, NaN where it is not (a sum of these is 0 exactly when
    /// every term was finite: one comparison for many values).
    #[inline(always)]
    #[allow(clippy::eq_op)] // x − x is the point: it is NaN for NaN and ±∞
    pub fn residue(self) -> F4 {
        self - self
    }

    /// Lanes where the value is not finite.
    #[inline(always)]
    pub fn non_finite(self) -> M4 {
        let a = self.0;
        [
            !a[0].is_finite(),
            !a[1].is_finite(),
            !a[2].is_finite(),
            !a[3].is_finite(),
        ]
    }

    /// `mask ? a : b` lane-wise.
    #[inline(always)]
    pub fn select(mask: M4, a: F4, b: F4) -> F4 {
        let pick = |i: usize| if mask[i] { a.0[i] } else { b.0[i] };
        F4([pick(0), pick(1), pick(2), pick(3)])
    }
}

macro_rules! lane_op {
    ($tr:ident, $f:ident, $op:tt) => {
        impl $tr for F4 {
            type Output = F4;
            #[inline(always)]
            fn $f(self, o: F4) -> F4 {
                let (a, b) = (self.0, o.0);
                F4([a[0] $op b[0], a[1] $op b[1], a[2] $op b[2], a[3] $op b[3]])
            }
        }
        impl $tr<f64> for F4 {
            type Output = F4;
            #[inline(always)]
            fn $f(self, o: f64) -> F4 {
                let a = self.0;
                F4([a[0] $op o, a[1] $op o, a[2] $op o, a[3] $op o])
            }
        }
        impl $tr<F4> for f64 {
            type Output = F4;
            #[inline(always)]
            fn $f(self, o: F4) -> F4 {
                let b = o.0;
                F4([self $op b[0], self $op b[1], self $op b[2], self $op b[3]])
            }
        }
    };
}
lane_op!(Add, add, +);
lane_op!(Sub, sub, -);
lane_op!(Mul, mul, *);
lane_op!(Div, div, /);

impl Neg for F4 {
    type Output = F4;
    #[inline(always)]
    fn neg(self) -> F4 {
        self.map(|x| -x)
    }
}

/// Lane-wise OR of flags.
#[inline(always)]
pub fn any_of(a: M4, b: M4) -> M4 {
    [a[0] | b[0], a[1] | b[1], a[2] | b[2], a[3] | b[3]]
}

// musl's kernel coefficients and π/2's first part and tail, by their bits (k_sin.c, k_cos.c,
// rem_pio2.c).
const S1: f64 = f64::from_bits(0xBFC5_5555_5555_5549);
const S2: f64 = f64::from_bits(0x3F81_1111_1110_F8A6);
const S3: f64 = f64::from_bits(0xBF2A_01A0_19C1_61D5);
const S4: f64 = f64::from_bits(0x3EC7_1DE3_57B1_FE7D);
const S5: f64 = f64::from_bits(0xBE5A_E5E6_8A2B_9CEB);
const S6: f64 = f64::from_bits(0x3DE5_D93A_5ACF_D57C);
const C1: f64 = f64::from_bits(0x3FA5_5555_5555_554C);
const C2: f64 = f64::from_bits(0xBF56_C16C_16C1_5177);
const C3: f64 = f64::from_bits(0x3EFA_01A0_19CB_1590);
const C4: f64 = f64::from_bits(0xBE92_7E4F_809C_52AD);
const C5: f64 = f64::from_bits(0x3E21_EE9E_BDB4_B1C4);
const C6: f64 = f64::from_bits(0xBDA8_FAE9_BE88_38D4);
const PIO2_1: f64 = f64::from_bits(0x3FF9_21FB_5440_0000);
const PIO2_1T: f64 = f64::from_bits(0x3DD0_B461_1A62_6331);

// musl's branch points on |x|'s high word, as values: for positive doubles the order of the
// bits is the order of the values, so `ix ≤ H` is `|x| < from_bits((H + 1) << 32)`.
const PI_4: f64 = f64::from_bits(0x3fe9_21fc << 32);
const TINY: f64 = f64::from_bits(0x3e46_a09e << 32);
const PI3_4: f64 = f64::from_bits(0x4002_d97d << 32);
const PI5_4: f64 = f64::from_bits(0x400f_6a7b << 32);
/// The two high words within 5π/4 where `rem_pio2` takes its medium path (π/2 and π), as
/// [from, to) ranges of |x|.
const CANCELLATION: [(f64, f64); 2] = [
    (
        f64::from_bits(0x3ff9_21fb << 32),
        f64::from_bits(0x3ff9_21fc << 32),
    ),
    (
        f64::from_bits(0x4009_21fb << 32),
        f64::from_bits(0x4009_21fc << 32),
    ),
];

/// sin and cos of four angles, each the bits of [`crate::robot::sin_cos`]: for
/// 2⁻²⁷√2 ≤ |x| ≤ 5π/4 (outside π/2's and π's cancellation words) musl's one-round
/// reduction by n·π/2, n ∈ {0, ±1, ±2}, and its kernels, lane-wise and without a branch;
/// any other lane calls the scalar function.
#[inline(always)]
pub fn sin_cos4(x: F4) -> (F4, F4) {
    let a = x.abs().0;
    let lt = |b: f64| [a[0] < b, a[1] < b, a[2] < b, a[3] < b];
    let (in_pi_4, in_3pi_4) = (lt(PI_4), lt(PI3_4));
    // n·sign: 0 within π/4, ±1 within 3π/4, ±2 beyond.
    let one = F4::select(in_pi_4, F4::splat(0.0), F4::splat(1.0));
    let n_abs = F4::select(in_3pi_4, one, F4::splat(2.0));
    let negative = [x.0[0] < 0.0, x.0[1] < 0.0, x.0[2] < 0.0, x.0[3] < 0.0];
    let n = F4::select(negative, -n_abs, n_abs);
    let (k, kt) = (n * PIO2_1, n * PIO2_1T);
    // y0 + y1 = x − n·π/2 (n = 0: y0 = x, y1 = +0, as the kernels are called then).
    let z = x - k;
    let y0 = z - kt;
    let y1 = (z - y0) - kt;
    let zz = y0 * y0;
    let w = zz * zz;
    let r = S2 + zz * (S3 + zz * S4) + zz * w * (S5 + zz * S6);
    let v = zz * y0;
    let sin_plain = y0 + v * (S1 + zz * r);
    let sin_reduced = y0 - ((zz * (0.5 * y1 - v * r) - y1) - v * S1);
    let s = F4::select(in_pi_4, sin_plain, sin_reduced);
    let rc = zz * (C1 + zz * (C2 + zz * C3)) + w * w * (C4 + zz * (C5 + zz * C6));
    let hz = 0.5 * zz;
    let wc = 1.0 - hz;
    let c = wc + (((1.0 - wc) - hz) + (zz * rc - y0 * y1));
    // The quadrant n & 3: 1 (n = 1), 2 (n = ±2), 3 (n = −1).
    let q1 = n.eq(1.0);
    let q2 = n_abs.eq(2.0);
    let q3 = n.eq(-1.0);
    let sin = F4::select(q1, c, F4::select(q2, -s, F4::select(q3, -c, s)));
    let cos = F4::select(q1, -s, F4::select(q2, -c, F4::select(q3, s, c)));
    let [(f1, t1), (f2, t2)] = CANCELLATION;
    let in_range = |i: usize| {
        let inside = (a[i] >= TINY) & (a[i] < PI5_4);
        inside & !((a[i] >= f1) & (a[i] < t1)) & !((a[i] >= f2) & (a[i] < t2))
    };
    let covered = [in_range(0), in_range(1), in_range(2), in_range(3)];
    if covered[0] & covered[1] & covered[2] & covered[3] {
        (sin, cos)
    } else {
        scalar_where_not(covered, x, sin, cos)
    }
}

/// The lanes [`sin_cos4`]'s reduction does not cover, by the scalar function (rare: tiny,
/// beyond 5π/4, or at a cancellation word; kept out of line so the common path stays vector).
#[cold]
#[inline(never)]
fn scalar_where_not(covered: M4, x: F4, mut sin: F4, mut cos: F4) -> (F4, F4) {
    for i in (0..LANES).filter(|&i| !covered[i]) {
        (sin.0[i], cos.0[i]) = sin_cos(x.0[i]);
    }
    (sin, cos)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn sin_cos4_is_the_scalar_function_to_the_bit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let check = |x: F4| {
            let (s, c) = sin_cos4(x);
            for i in 0..LANES {
                let (es, ec) = sin_cos(x.0[i]);
                assert_eq!(
                    (s.0[i].to_bits(), c.0[i].to_bits()),
                    (es.to_bits(), ec.to_bits()),
                    "sin_cos({:e})",
                    x.0[i]
                );
            }
        };
        for _ in 0..500_000 {
            check(F4::from_fn(|_| rng.gen_range(-7.0..7.0)));
        }
        for _ in 0..50_000 {
            check(F4::from_fn(|_| rng.gen_range(-1e-7..1e-7)));
        }
        // The branch points, their neighbours, the cancellation points, and the odd values.
        let mut special = vec![0.0, -0.0, f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300];
        for hw in [
            0x3fe9_21fbu64,
            0x4002_d97c,
            0x400f_6a7a,
            0x3ff9_21fb,
            0x4009_21fb,
        ] {
            for lo in [0u64, 1, 0x5444_2d18, 0xffff_ffff] {
                let x = f64::from_bits(hw << 32 | lo);
                special.extend([x, -x, f64::from_bits(x.to_bits() + 1)]);
            }
        }
        for chunk in special.chunks(LANES) {
            check(F4::from_fn(|i| chunk.get(i).copied().unwrap_or(0.5)));
        }
    }
}
