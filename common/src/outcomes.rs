//! The outcome measures therapists report, per movement (one lap of the exercise path) and
//! over the session: pure functions of the session's samples (issue #12).
//!
//! - **Smoothness.**
//!   - SPARC, the spectral arc length of the speed profile (Balasubramanian, Melendez-Calderon,
//!     Roby-Brami, Burdet 2015, *J. NeuroEng. Rehabil.* 12:112). The speed profile's
//!     magnitude spectrum is zero-padded to 2^(⌈log₂ n⌉ + pad) points and normalised to its
//!     value at 0 Hz. It is cut at `cutoff_hz` and then at the last frequency whose magnitude
//!     is at least `amplitude_threshold`. SPARC is minus the arc length of that curve, with
//!     frequency normalised by the adaptive cut-off. The defaults are pad 4, cut-off 10 Hz and
//!     threshold 0.05, the paper's; they are recorded with each result. Closer to 0 is
//!     smoother.
//!   - LDLJ, the log dimensionless jerk of the speed profile (same paper, eq. 4; Hogan &
//!     Sternad 2009): −ln( T³ / v_peak² · ∫ (d²v/dt²)² dt ). Larger is smoother.
//!   - Both are invariant to the movement's amplitude and duration.
//! - **Kinematics.**
//!   - Movement time, and the mean and peak end-point speed.
//!   - Speed peaks: local maxima of the 20 ms moving-average speed above 10 % of the peak,
//!     each separated from the last by a dip of 5 % of the peak.
//!   - Path length against the reference path's.
//!   - Tracking error: the mean and RMS |p − p_r|.
//! - **Range of motion** per joint (max − min θ), and the **workspace area** the end point
//!   covered: the area of the convex hull of its path (monotone chain, shoelace).
//! - **Assistance.** The positive mechanical work of the robot's torque, Σ max(τ·θ̇, 0)·Δt,
//!   and of the patient's, Σ max(τ_h·θ̇, 0)·Δt, and the robot's share of the two. It is
//!   reported beside the smoothness, because smoothness depends on how much the robot helps.
//!   Beside them, the robot's **braking** work Σ max(−τ·θ̇, 0)·Δt: a robot that resists a
//!   motion the patient leads does no positive work, so its share alone cannot tell
//!   assistance from resistance.
//!
//! Nothing here allocates per tick except the per-movement buffers, which are bounded by one
//! movement's length.

use rustfft::{num_complex::Complex, FftPlanner};
use serde::Serialize;

// A movement's measures are a wire type (the clinic reads them); computed here.
pub use rehab_wire::report::MovementMeasures;

use crate::config::SessionConfig;
use rehab_wire::samples::TickRecord;

/// SPARC's parameters, recorded with every result.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, schemars::JsonSchema)]
pub struct SparcParams {
    /// Zero padding: the spectrum has 2^(⌈log₂ n⌉ + this) points.
    pub pad_level: u32,
    /// The first cut-off of the spectrum, Hz.
    pub cutoff_hz: f64,
    /// The second: the last frequency whose normalised magnitude is at least this.
    pub amplitude_threshold: f64,
}

impl Default for SparcParams {
    fn default() -> Self {
        SparcParams {
            pad_level: 4,
            cutoff_hz: 10.0,
            amplitude_threshold: 0.05,
        }
    }
}

/// SPARC of a speed profile sampled at `fs_hz` (0 for a profile with no motion).
pub fn sparc(speed: &[f64], fs_hz: f64, p: &SparcParams) -> f64 {
    if speed.len() < 2 || speed.iter().all(|&v| v == 0.0) || fs_hz.is_nan() || fs_hz <= 0.0 {
        return 0.0;
    }
    let bits = (speed.len() as f64).log2().ceil() as u32 + p.pad_level;
    let n = 1usize << bits.min(26);
    let mut buf: Vec<Complex<f64>> = speed
        .iter()
        .map(|&v| Complex::new(v, 0.0))
        .chain(std::iter::repeat(Complex::new(0.0, 0.0)))
        .take(n)
        .collect();
    FftPlanner::new().plan_fft_forward(n).process(&mut buf);
    let df = fs_hz / n as f64;
    let last = ((p.cutoff_hz / df).floor() as usize).min(n / 2);
    let mag: Vec<f64> = buf[..=last].iter().map(|c| c.norm()).collect();
    let max = mag.iter().cloned().fold(0.0, f64::max);
    if max <= 0.0 {
        return 0.0;
    }
    let mag: Vec<f64> = mag.iter().map(|m| m / max).collect();
    let above: Vec<usize> = (0..mag.len())
        .filter(|&i| mag[i] >= p.amplitude_threshold)
        .collect();
    let (Some(&lo), Some(&hi)) = (above.first(), above.last()) else {
        return 0.0;
    };
    if hi == lo {
        return 0.0;
    }
    let span = (hi - lo) as f64 * df;
    -(lo..hi)
        .map(|i| {
            let dfn = df / span;
            let dm = mag[i + 1] - mag[i];
            (dfn * dfn + dm * dm).sqrt()
        })
        .sum::<f64>()
}

/// LDLJ of a speed profile sampled every `dt` s (0 for a profile with no motion).
pub fn ldlj(speed: &[f64], dt: f64) -> f64 {
    let n = speed.len();
    let peak = speed.iter().cloned().fold(0.0, f64::max);
    if n < 3 || peak <= 0.0 || dt.is_nan() || dt <= 0.0 {
        return 0.0;
    }
    let t = (n - 1) as f64 * dt;
    // d²v/dt² by central differences; at the two end samples the nearest inner value (the
    // integral by the trapezoid rule over all n samples).
    let accel = |k: usize| {
        let k = k.clamp(1, n - 2);
        (speed[k + 1] - 2.0 * speed[k] + speed[k - 1]) / (dt * dt)
    };
    let jerk2: f64 = (0..n)
        .map(|k| {
            let w = if k == 0 || k == n - 1 { 0.5 } else { 1.0 };
            accel(k).powi(2) * w * dt
        })
        .sum();
    if jerk2 <= 0.0 {
        return 0.0;
    }
    -(t.powi(3) / (peak * peak) * jerk2).ln()
}

/// Speed peaks ([module doc](self)): of the 20 ms moving average, above 10 % of the peak,
/// separated by dips of 5 % of the peak.
pub fn speed_peaks(speed: &[f64], dt: f64) -> u32 {
    let w = ((0.02 / dt).round() as usize).max(1);
    if speed.len() < 3 {
        return 0;
    }
    let mut smooth = Vec::with_capacity(speed.len());
    let mut sum = 0.0;
    for (i, &v) in speed.iter().enumerate() {
        sum += v;
        if i >= w {
            sum -= speed[i - w];
        }
        smooth.push(sum / (i + 1).min(w) as f64);
    }
    let peak = smooth.iter().cloned().fold(0.0, f64::max);
    if peak <= 0.0 {
        return 0;
    }
    let (floor, dip) = (0.1 * peak, 0.05 * peak);
    let mut count = 0;
    // Hysteresis: a peak is counted when the speed falls `dip` below its running maximum.
    let mut rising_max: Option<f64> = None;
    let mut low = f64::INFINITY;
    for &v in &smooth {
        match rising_max {
            Some(m) if v > m => rising_max = Some(v),
            Some(m) if v < m - dip => {
                count += 1;
                rising_max = None;
                low = v;
            }
            Some(_) => {}
            None => {
                low = low.min(v);
                if v > floor && v > low + dip {
                    rising_max = Some(v);
                }
            }
        }
    }
    if rising_max.is_some() {
        count += 1;
    }
    count
}

/// The vertices of the convex hull of planar points, counter-clockwise (monotone chain).
pub fn convex_hull(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p: Vec<[f64; 2]> = points
        .iter()
        .copied()
        .filter(|q| q[0].is_finite() && q[1].is_finite())
        .collect();
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = hull.len();
        let ordered: Vec<[f64; 2]> = match pass {
            0 => p.clone(),
            _ => p.iter().rev().copied().collect(),
        };
        for q in ordered {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0
            {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop();
    }
    hull
}

/// Area of the convex hull of planar points, m² (shoelace over its vertices).
pub fn convex_hull_area(points: &[[f64; 2]]) -> f64 {
    let hull = convex_hull(points);
    let n = hull.len();
    if n < 3 {
        return 0.0;
    }
    0.5 * (0..n)
        .map(|i| {
            let (a, b) = (hull[i], hull[(i + 1) % n]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum::<f64>()
        .abs()
}

/// One tick's inputs to the measures.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OutcomeInput {
    /// Joint angles θ, rad.
    pub theta: [f64; 2],
    /// Joint velocities θ̇, rad/s.
    pub theta_dot: [f64; 2],
    /// The end point p, m.
    pub endpoint: [f64; 2],
    /// The exercise's end point p_r, m.
    pub endpoint_r: [f64; 2],
    /// The robot's torque applied over the last period.
    pub tau: [f64; 2],
    /// The patient's torque (the true one in simulation, else the observer's estimate).
    pub tau_h: [f64; 2],
}

/// The session's outcome: every movement, and the session as a whole.
#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
pub struct OutcomeSummary {
    /// SPARC's parameters the results used.
    pub sparc_params: SparcParams,
    /// Speed profiles are resampled to this rate (block means) for SPARC, LDLJ and peaks.
    pub profile_rate_hz: f64,
    /// Movements completed (laps of the exercise path).
    pub repetitions: u32,
    /// Time the end point moved faster than 1 cm/s.
    pub active_time_s: f64,
    /// Every completed movement, in order.
    pub movements: Vec<MovementMeasures>,
    /// The whole session as one movement.
    pub session: Option<MovementMeasures>,
}

/// A window of ticks being measured.
#[derive(Debug, Clone, Default)]
struct Window {
    start_tick: u64,
    ticks: u64,
    /// Block means of the speed at `profile_rate_hz` (a movement's only: the session's
    /// smoothness is its movements').
    profile: Vec<f64>,
    keep_profile: bool,
    peak_speed: f64,
    block_sum: f64,
    block_n: u32,
    speed_sum: f64,
    path: f64,
    ref_path: f64,
    err_sum: f64,
    err2_sum: f64,
    theta_min: [f64; 2],
    theta_max: [f64; 2],
    /// End points at the profile rate, for the hull.
    points: Vec<[f64; 2]>,
    robot_work: f64,
    patient_work: f64,
    robot_braking: f64,
}

/// Accumulates the measures tick by tick; a movement is one exercise period.
#[derive(Debug, Clone)]
pub struct OutcomeAccumulator {
    dt: f64,
    lap_ticks: u64,
    block: u32,
    params: SparcParams,
    lap: Window,
    whole: Window,
    last: Option<OutcomeInput>,
    active_ticks: u64,
    movements: Vec<MovementMeasures>,
    tick: u64,
}

/// The rate speed profiles are resampled to.
const PROFILE_RATE_HZ: f64 = 100.0;
/// Movements kept per session (a 30-minute session of 10 s laps has 180).
const MAX_MOVEMENTS: usize = 10_000;

impl Window {
    fn new(start_tick: u64, keep_profile: bool) -> Window {
        Window {
            start_tick,
            keep_profile,
            theta_min: [f64::INFINITY; 2],
            theta_max: [f64::NEG_INFINITY; 2],
            ..Window::default()
        }
    }

    fn step(&mut self, x: &OutcomeInput, prev: &OutcomeInput, dt: f64, block: u32) {
        let d = |a: [f64; 2], b: [f64; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        let step = d(x.endpoint, prev.endpoint);
        let speed = step / dt;
        self.ticks += 1;
        self.path += step;
        self.ref_path += d(x.endpoint_r, prev.endpoint_r);
        self.speed_sum += speed;
        let e = d(x.endpoint, x.endpoint_r);
        self.err_sum += e;
        self.err2_sum += e * e;
        for j in 0..2 {
            self.theta_min[j] = self.theta_min[j].min(x.theta[j]);
            self.theta_max[j] = self.theta_max[j].max(x.theta[j]);
            let robot_power = x.tau[j] * x.theta_dot[j];
            self.robot_work += robot_power.max(0.0) * dt;
            self.robot_braking += (-robot_power).max(0.0) * dt;
            self.patient_work += (x.tau_h[j] * x.theta_dot[j]).max(0.0) * dt;
        }
        self.block_sum += speed;
        self.block_n += 1;
        if self.block_n >= block {
            let mean = self.block_sum / self.block_n as f64;
            self.peak_speed = self.peak_speed.max(mean);
            if self.keep_profile {
                self.profile.push(mean);
            }
            self.points.push(x.endpoint);
            self.block_sum = 0.0;
            self.block_n = 0;
        }
    }

    fn measures(&self, index: u32, dt: f64, params: &SparcParams) -> MovementMeasures {
        let t = self.ticks as f64 * dt;
        let n = self.ticks.max(1) as f64;
        let rom = |j: usize| match self.theta_max[j] - self.theta_min[j] {
            r if r.is_finite() => r,
            _ => 0.0,
        };
        let (rw, pw) = (self.robot_work, self.patient_work);
        MovementMeasures {
            index,
            start_tick: self.start_tick,
            movement_time_s: t,
            mean_speed_m_per_s: self.speed_sum / n,
            peak_speed_m_per_s: self.peak_speed,
            speed_peaks: speed_peaks(&self.profile, 1.0 / PROFILE_RATE_HZ),
            sparc: sparc(&self.profile, PROFILE_RATE_HZ, params),
            ldlj: ldlj(&self.profile, 1.0 / PROFILE_RATE_HZ),
            path_length_m: self.path,
            reference_path_length_m: self.ref_path,
            path_length_ratio: if self.ref_path > 0.0 {
                self.path / self.ref_path
            } else {
                0.0
            },
            tracking_error_mean_m: self.err_sum / n,
            tracking_error_rms_m: (self.err2_sum / n).sqrt(),
            range_of_motion_rad: [rom(0), rom(1)],
            workspace_area_m2: convex_hull_area(&self.points),
            robot_positive_work_j: rw,
            patient_positive_work_j: pw,
            robot_work_share: if rw + pw > 0.0 { rw / (rw + pw) } else { 0.0 },
            robot_braking_work_j: self.robot_braking,
        }
    }
}

impl OutcomeAccumulator {
    /// `lap_s`: the exercise's period (one movement).
    pub fn new(dt: f64, lap_s: f64, params: SparcParams) -> OutcomeAccumulator {
        OutcomeAccumulator {
            dt,
            lap_ticks: ((lap_s / dt).round() as u64).max(1),
            block: ((1.0 / (PROFILE_RATE_HZ * dt)).round() as u32).max(1),
            params,
            lap: Window::new(0, true),
            whole: Window::new(0, false),
            last: None,
            active_ticks: 0,
            movements: Vec::new(),
            tick: 0,
        }
    }

    /// For a session: a movement is one period of its exercise.
    pub fn from_session(cfg: &SessionConfig) -> OutcomeAccumulator {
        OutcomeAccumulator::new(
            cfg.control_period_s,
            cfg.exercise.period_s,
            SparcParams::default(),
        )
    }

    /// One recorded tick: the patient's torque is the true one where the plant knows it
    /// (simulation), else the observer's estimate.
    pub fn step_record(&mut self, r: &TickRecord) {
        let (js, est, cmd) = (&r.joint_state, &r.estimate, &r.command);
        self.step(&OutcomeInput {
            theta: js.theta,
            theta_dot: js.theta_dot,
            endpoint: js.endpoint,
            endpoint_r: cmd.endpoint_r,
            tau: cmd.tau,
            tau_h: if js.truth_valid == 1 {
                js.tau_h_true
            } else {
                est.tau_h_hat
            },
        });
    }

    /// Adds one tick (a tick with a non-finite value is skipped).
    pub fn step(&mut self, x: &OutcomeInput) {
        let finite = x
            .theta
            .iter()
            .chain(&x.theta_dot)
            .chain(&x.endpoint)
            .all(|v| v.is_finite());
        if !finite {
            return;
        }
        if let Some(prev) = self.last {
            self.lap.step(x, &prev, self.dt, self.block);
            self.whole.step(x, &prev, self.dt, self.block);
            let d = ((x.endpoint[0] - prev.endpoint[0]).powi(2)
                + (x.endpoint[1] - prev.endpoint[1]).powi(2))
            .sqrt();
            if d / self.dt > 0.01 {
                self.active_ticks += 1;
            }
        }
        self.last = Some(*x);
        self.tick += 1;
        // A movement is every `lap_ticks` samples: a 30 s session of 10 s laps has three.
        if self.tick.is_multiple_of(self.lap_ticks) {
            if self.movements.len() < MAX_MOVEMENTS {
                let index = self.movements.len() as u32;
                self.movements
                    .push(self.lap.measures(index, self.dt, &self.params));
            }
            // The session's end points shrink to their hull (the area is the same): its
            // memory does not grow with the session.
            let mut all = std::mem::take(&mut self.whole.points);
            all.extend_from_slice(&self.lap.points);
            self.whole.points = convex_hull(&all);
            self.lap = Window::new(self.tick, true);
        }
    }

    /// The movements completed so far, in order.
    pub fn movements(&self) -> &[MovementMeasures] {
        &self.movements
    }

    /// The outcome so far: every completed movement and the session as a whole.
    pub fn summary(&self) -> OutcomeSummary {
        OutcomeSummary {
            sparc_params: self.params,
            profile_rate_hz: PROFILE_RATE_HZ,
            repetitions: self.movements.len() as u32,
            active_time_s: self.active_ticks as f64 * self.dt,
            movements: self.movements.clone(),
            session: (self.whole.ticks > 0).then(|| self.session_measures()),
        }
    }

    /// The session as one: its own path, range, area and work; the smoothness of its
    /// movements (their mean SPARC and LDLJ, their speed peaks summed), or of the movement
    /// under way when none is complete.
    fn session_measures(&self) -> MovementMeasures {
        let mut whole = self.whole.clone();
        whole.points.extend_from_slice(&self.lap.points);
        let mut m = whole.measures(0, self.dt, &self.params);
        match self.movements.len() {
            0 => {
                let lap = self.lap.measures(0, self.dt, &self.params);
                (m.sparc, m.ldlj, m.speed_peaks) = (lap.sparc, lap.ldlj, lap.speed_peaks);
            }
            n => {
                let mean = |f: fn(&MovementMeasures) -> f64| {
                    self.movements.iter().map(f).sum::<f64>() / n as f64
                };
                m.sparc = mean(|x| x.sparc);
                m.ldlj = mean(|x| x.ldlj);
                m.speed_peaks = self.movements.iter().map(|x| x.speed_peaks).sum();
            }
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The minimum-jerk speed profile of a point-to-point reach of `amp` m in `t` s.
    fn min_jerk(amp: f64, t: f64, fs: f64) -> Vec<f64> {
        let n = (t * fs).round() as usize;
        (0..=n)
            .map(|k| {
                let tau = k as f64 / n as f64;
                amp / t * 30.0 * tau.powi(2) * (1.0 - tau).powi(2)
            })
            .collect()
    }

    fn gaussian(t: f64, fs: f64, centres: &[f64], sd: f64) -> Vec<f64> {
        let n = (t * fs).round() as usize;
        (0..=n)
            .map(|k| {
                let x = k as f64 / fs;
                centres
                    .iter()
                    .map(|c| (-(x - c).powi(2) / (2.0 * sd * sd)).exp())
                    .sum()
            })
            .collect()
    }

    #[test]
    fn sparc_of_a_minimum_jerk_reach_is_the_papers_value_and_invariant_to_amplitude_and_duration() {
        let p = SparcParams::default();
        let s = sparc(&min_jerk(0.2, 1.0, 100.0), 100.0, &p);
        // Balasubramanian et al. 2015 report about −1.4 to −1.6 for smooth reaches.
        assert!((-1.7..-1.3).contains(&s), "{s}");
        // Amplitude: exactly invariant (the spectrum is normalised).
        let s_amp = sparc(&min_jerk(0.05, 1.0, 100.0), 100.0, &p);
        assert!((s - s_amp).abs() < 1e-12, "{s} vs {s_amp}");
        // Duration: a reach twice as long is as smooth (within the grid's resolution).
        let s_dur = sparc(&min_jerk(0.2, 2.0, 100.0), 100.0, &p);
        assert!((s - s_dur).abs() < 0.05, "{s} vs {s_dur}");
        // Sampling rate: the same.
        let s_fs = sparc(&min_jerk(0.2, 1.0, 1000.0), 1000.0, &p);
        assert!((s - s_fs).abs() < 0.05, "{s} vs {s_fs}");
    }

    #[test]
    fn more_submovements_are_less_smooth_by_both_measures() {
        let p = SparcParams::default();
        let one = gaussian(2.0, 100.0, &[1.0], 0.2);
        let two = gaussian(2.0, 100.0, &[0.7, 1.3], 0.12);
        let four = gaussian(2.0, 100.0, &[0.4, 0.8, 1.2, 1.6], 0.08);
        let (s1, s2, s4) = (
            sparc(&one, 100.0, &p),
            sparc(&two, 100.0, &p),
            sparc(&four, 100.0, &p),
        );
        assert!(s1 > s2 && s2 > s4, "SPARC {s1} {s2} {s4}");
        let dt = 0.01;
        let (l1, l2, l4) = (ldlj(&one, dt), ldlj(&two, dt), ldlj(&four, dt));
        assert!(l1 > l2 && l2 > l4, "LDLJ {l1} {l2} {l4}");
        assert_eq!(speed_peaks(&one, dt), 1);
        assert_eq!(speed_peaks(&two, dt), 2);
        assert_eq!(speed_peaks(&four, dt), 4);
    }

    #[test]
    fn ldlj_of_a_minimum_jerk_reach_is_its_closed_form_and_invariant_to_amplitude_and_duration() {
        let fine = ldlj(&min_jerk(1.0, 1.0, 10_000.0), 1e-4);
        // Closed form: v'' = A/T³·60(1 − 6τ + 6τ²); ∫₀¹(1−6τ+6τ²)²dτ = 1/5; v_peak = 30/16·A/T.
        // T³/v_peak²·∫(v'')²dt = 3600/5 / (30/16)² = 204.8; LDLJ = −ln 204.8.
        let closed = -(204.8f64).ln();
        assert!((fine - closed).abs() < 1e-3, "{fine} vs {closed}");
        let coarse = ldlj(&min_jerk(0.1, 3.0, 100.0), 0.01);
        assert!((coarse - closed).abs() < 0.005, "{coarse} vs {closed}");
    }

    #[test]
    fn the_convex_hull_area_of_an_ellipse_and_a_square() {
        let (a, b) = (0.08, 0.05);
        let pts: Vec<[f64; 2]> = (0..2000)
            .map(|k| {
                let t = k as f64 / 2000.0 * std::f64::consts::TAU;
                [0.3 + a * t.cos(), 0.2 + b * t.sin()]
            })
            .collect();
        let area = convex_hull_area(&pts);
        let exact = std::f64::consts::PI * a * b;
        assert!((area - exact).abs() / exact < 1e-4, "{area} vs {exact}");
        let square = [
            [0.0, 0.0],
            [1.0, 0.0],
            [1.0, 1.0],
            [0.0, 1.0],
            [0.5, 0.5],
            [0.2, 0.9],
        ];
        assert!((convex_hull_area(&square) - 1.0).abs() < 1e-12);
        assert_eq!(convex_hull_area(&[[0.0, 0.0], [1.0, 1.0]]), 0.0);
        assert_eq!(convex_hull_area(&[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]), 0.0);
    }

    /// Joint 1 sweeps ±0.3 rad sinusoidally with a 2 s period, joint 2 still; the arm's first
    /// link (0.3 m) carries the end point on an arc; `laps` laps of 2 s at 1 kHz. The robot's
    /// and the patient's torques are `torques(θ̇1)` on joint 1. Returns the accumulator.
    fn arc(laps: u32, torques: impl Fn(f64) -> (f64, f64)) -> OutcomeAccumulator {
        let dt = 1e-3;
        let mut acc = OutcomeAccumulator::new(dt, 2.0, SparcParams::default());
        let w = std::f64::consts::TAU / 2.0;
        for k in 0..=2000 * laps {
            let t = f64::from(k) * dt;
            let th = 0.3 * (w * t).sin();
            let thd = 0.3 * w * (w * t).cos();
            let p = [0.3 * th.cos(), 0.3 * th.sin()];
            let (tau, tau_h) = torques(thd);
            acc.step(&OutcomeInput {
                theta: [th, 0.5],
                theta_dot: [thd, 0.0],
                endpoint: p,
                endpoint_r: p,
                tau: [tau, 0.0],
                tau_h: [tau_h, 0.0],
            });
        }
        acc
    }

    #[test]
    fn a_robot_that_resists_the_motion_does_braking_work_and_no_positive_work() {
        // The patient leads with 1 N·m, the robot brakes with 0.5 N·m.
        let s = arc(2, |thd| (-0.5 * thd.signum(), thd.signum())).summary();
        let m = &s.movements[1];
        // ∫|θ̇|dt = 1.2 rad per lap: the robot takes 0.5 × 1.2 J out, puts nothing in.
        assert_eq!(m.robot_positive_work_j, 0.0);
        assert!((m.robot_braking_work_j - 0.6).abs() < 1e-2, "{m:?}");
        assert!((m.patient_positive_work_j - 1.2).abs() < 1e-2, "{m:?}");
        assert_eq!(m.robot_work_share, 0.0);
    }

    #[test]
    fn a_known_circular_path_gives_its_rom_laps_path_length_and_work_share() {
        // Three laps; the robot pushes along the motion with 1 N·m, the patient resists half.
        let acc = arc(3, |thd| (thd.signum(), -0.5 * thd.signum()));
        let s = acc.summary();
        assert_eq!(s.repetitions, 3);
        let m = &s.movements[1];
        assert!((m.range_of_motion_rad[0] - 0.6).abs() < 1e-4, "{m:?}");
        assert_eq!(m.range_of_motion_rad[1], 0.0);
        // Path: 4 × 0.3 rad of a 0.3 m radius per lap.
        assert!((m.path_length_m - 4.0 * 0.3 * 0.3).abs() < 1e-3, "{m:?}");
        assert!((m.path_length_ratio - 1.0).abs() < 1e-12);
        assert_eq!(m.tracking_error_mean_m, 0.0);
        // The robot's positive work is ∫|θ̇|dt = 4 × 0.3 J per lap; the patient never does
        // positive work: the robot's share is 1.
        assert!((m.robot_positive_work_j - 1.2).abs() < 1e-2, "{m:?}");
        assert_eq!(m.patient_positive_work_j, 0.0);
        assert_eq!(m.robot_work_share, 1.0);
        assert_eq!(
            m.robot_braking_work_j, 0.0,
            "the robot never resists: {m:?}"
        );
        // Two speed peaks per lap (out and back).
        assert_eq!(m.speed_peaks, 2, "{m:?}");
        assert!((s.active_time_s - 6.0).abs() < 0.2, "{}", s.active_time_s);
        let whole = s.session.as_ref().unwrap();
        assert!(whole.workspace_area_m2 > 0.0);
        // The session's area is its laps' (the same arc each time), from the hull it keeps.
        assert!(
            (whole.workspace_area_m2 - m.workspace_area_m2).abs() < 1e-6,
            "{whole:?}"
        );
        assert_eq!(whole.speed_peaks, 3 * m.speed_peaks);
        assert!(
            (whole.sparc - s.movements.iter().map(|x| x.sparc).sum::<f64>() / 3.0).abs() < 1e-12
        );
        // Of the 600 end points seen (100 Hz), only the hull's vertices are kept: on this
        // convex arc the laps repeat the same positions, so about half.
        assert!(
            acc.whole.points.len() <= 310,
            "{} hull points kept",
            acc.whole.points.len()
        );
    }
}
