//! The arithmetic every stage shares: two-joint vectors and 2×2 matrices (nalgebra), their
//! closed-form solves, the sines and cosines one evaluation needs (the musl kernels in pure
//! Rust, so every process and machine gets the same bits), and the conversions between a
//! sample's `[f64; 2]` fields and vectors. A leaf: it names no other module of the crate.

use nalgebra::{Matrix2, Vector2};

/// A two-joint (or planar) vector: angles, speeds, torques, a point.
pub type Vec2 = Vector2<f64>;
/// A 2×2 matrix: the mass and Coriolis matrices, the Jacobian.
pub type Mat2 = Matrix2<f64>;

/// sin/cos of the angles one evaluation needs, computed once.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trig {
    /// sin θ1.
    pub s1: f64,
    /// cos θ1.
    pub c1: f64,
    /// sin θ2.
    pub s2: f64,
    /// cos θ2.
    pub c2: f64,
    /// sin(θ1 + θ2).
    pub s12: f64,
    /// cos(θ1 + θ2).
    pub c12: f64,
}

impl Trig {
    /// The sines and cosines of the angles θ.
    #[inline]
    pub fn new(theta: &Vec2) -> Trig {
        let (s1, c1) = sin_cos(theta[0]);
        let (s2, c2) = sin_cos(theta[1]);
        // sin/cos of θ1+θ2 from the two pairs: one fewer transcendental call.
        Trig {
            s1,
            c1,
            s2,
            c2,
            s12: s1 * c2 + c1 * s2,
            c12: c1 * c2 - s1 * s2,
        }
    }
}

/// Solves a 2×2 system by Cramer's rule (no allocation, no pivoting needed for SPD M).
#[inline]
pub fn solve2(a: &Mat2, b: &Vec2) -> Vec2 {
    let inv_det = 1.0 / (a[(0, 0)] * a[(1, 1)] - a[(0, 1)] * a[(1, 0)]);
    Vec2::new(
        (b[0] * a[(1, 1)] - a[(0, 1)] * b[1]) * inv_det,
        (a[(0, 0)] * b[1] - a[(1, 0)] * b[0]) * inv_det,
    )
}

/// Inverse of a 2×2 matrix in closed form.
#[inline]
pub fn inverse2(a: &Mat2) -> Mat2 {
    let inv_det = 1.0 / (a[(0, 0)] * a[(1, 1)] - a[(0, 1)] * a[(1, 0)]);
    Mat2::new(a[(1, 1)], -a[(0, 1)], -a[(1, 0)], a[(0, 0)]) * inv_det
}

/// sin x and cos x, to within one unit in the last place: the pure-Rust port of musl's
/// kernels (the `libm` crate). Every stage's per-tick trigonometry goes through it: it is a
/// third faster here than the system's libm (BENCHMARKS.md, "The simulation's speed"), inlined
/// where it is used, and the same bits in every process of the group and on every machine
/// with IEEE-754 doubles (no FMA contraction, no library version to differ).
#[inline]
pub fn sin_cos(x: f64) -> (f64, f64) {
    libm::sincos(x)
}

/// sin and cos of (θ + δ) from s = sinθ, c = cosθ. For |δ| ≤ 10⁻² the sine and cosine of δ come
/// from their Taylor series, exact to machine precision (the first omitted term is below
/// 10⁻²³); larger δ calls libm. RK4's stage angles differ from the step's start by h·θ̇, far
/// below that bound at 1 kHz, so a step needs one libm call instead of four.
#[inline]
pub fn sin_cos_offset(s: f64, c: f64, theta: f64, delta: f64) -> (f64, f64) {
    if delta.abs() > 1e-2 {
        return sin_cos(theta + delta);
    }
    // Horner form with reciprocal constants (a division would cost more than libm).
    const S3: f64 = 1.0 / 6.0;
    const S5: f64 = 1.0 / 120.0;
    const S7: f64 = 1.0 / 5040.0;
    const C2: f64 = 1.0 / 2.0;
    const C4: f64 = 1.0 / 24.0;
    const C6: f64 = 1.0 / 720.0;
    const C8: f64 = 1.0 / 40320.0;
    let d2 = delta * delta;
    let sd = delta * (1.0 - d2 * (S3 - d2 * (S5 - d2 * S7)));
    let cd = 1.0 - d2 * (C2 - d2 * (C4 - d2 * (C6 - d2 * C8)));
    (s * cd + c * sd, c * cd - s * sd)
}

/// A sample's two-joint array as a vector.
#[inline]
pub fn v(a: [f64; 2]) -> Vec2 {
    Vec2::new(a[0], a[1])
}

/// A vector as a sample's two-joint array.
#[inline]
pub fn a(v: &Vec2) -> [f64; 2] {
    [v[0], v[1]]
}
