//! Where a remote operator may take the hand (TELEOP.md T1, §5.2): the limits box ∩ the
//! reachable annulus, shrunk by `workspace_shrink_m`, and further to where κ(J) ≤ the hard
//! stop threshold (MoveIt Servo's singularity measure, the condition number of the Jacobian).
//! For this arm κ depends only on the shoulder-to-hand distance r (|∂p/∂θ1|² = r²,
//! |∂p/∂θ2|² = l2², det J = −l1 l2 cosθ2), so the κ bound is one more annulus.
//!
//! The joint ranges less their margin must hold the whole region; that is checked when the
//! region is built, so a reference inside it keeps every joint margin.

use crate::robot::{Mat2, RobotModel, Vec2};
use crate::safety::LimitsConfig;

use super::config::TeleopConfig;

/// κ(J) = σ_max / σ_min of a 2×2 matrix (∞ when singular).
pub fn condition_number(j: &Mat2) -> f64 {
    let t = j.norm_squared();
    let d = j.determinant();
    let disc = (t * t - 4.0 * d * d).max(0.0).sqrt();
    let (s_max2, s_min2) = ((t + disc) / 2.0, (t - disc) / 2.0);
    if s_min2 <= 0.0 {
        f64::INFINITY
    } else {
        (s_max2 / s_min2).sqrt()
    }
}

/// κ(J) of the arm with its hand at distance r from the shoulder.
pub fn condition_at_reach(model: &RobotModel, r: f64) -> f64 {
    let (l1, l2) = (model.l1, model.l2);
    let t = r * r + l2 * l2;
    let s2 = ((l1 * l1 + l2 * l2 - r * r) / (2.0 * l1 * l2)).clamp(-1.0, 1.0);
    let d2 = (l1 * l2) * (l1 * l2) * (1.0 - s2 * s2);
    let disc = (t * t - 4.0 * d2).max(0.0).sqrt();
    let s_min2 = (t - disc) / 2.0;
    if s_min2 <= 0.0 {
        f64::INFINITY
    } else {
        ((t + disc) / 2.0 / s_min2).sqrt()
    }
}

/// What is wrong with a `[teleop]` table against the arm and the limits.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WorkspaceError {
    /// Nothing is left of the box once shrunk and cut to the annulus.
    #[error("the teleop workspace is empty: the limits box shrunk by {shrink_m} m leaves nothing within reach {r_lo:.4}..{r_hi:.4} m")]
    Empty {
        /// The shrink, m.
        shrink_m: f64,
        /// The annulus' inner radius, m.
        r_lo: f64,
        /// Its outer radius, m.
        r_hi: f64,
    },
    /// A point of the region needs a joint beyond its range less the margin.
    #[error("the teleop workspace reaches ({x:.4}, {y:.4}) m, where the {joint} needs {angle:.3} rad, outside its range {lo}..{hi} rad less the {margin} rad margin")]
    JointRange {
        /// The point's x, m.
        x: f64,
        /// The point's y, m.
        y: f64,
        /// `shoulder` or `elbow`.
        joint: &'static str,
        /// The angle it needs, rad.
        angle: f64,
        /// The range's lower end, rad.
        lo: f64,
        /// Its upper end, rad.
        hi: f64,
        /// The margin, rad.
        margin: f64,
    },
}

/// A region the shaper keeps a point in: it must contain the stopping path of every state
/// it lets the point reach.
pub trait Region {
    /// Whether `p` lies in it.
    fn contains(&self, p: &Vec2) -> bool;
    /// Whether the straight segment from `a` to `b` lies in it.
    fn segment_inside(&self, a: &Vec2, b: &Vec2) -> bool;
}

/// The teleop workspace of one arm: a box and an annulus about the shoulder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeleopWorkspace {
    x: [f64; 2],
    y: [f64; 2],
    r: [f64; 2],
    model: RobotModel,
    joint_lo: [f64; 2],
    joint_hi: [f64; 2],
    lower_kappa: f64,
    hard_kappa: f64,
    leaving_multiplier: f64,
}

/// Bisection for the reach where κ crosses `kappa`, between `a` (κ below) and `b` (above).
fn reach_at_condition(model: &RobotModel, kappa: f64, mut a: f64, mut b: f64) -> f64 {
    for _ in 0..200 {
        let m = 0.5 * (a + b);
        if condition_at_reach(model, m) < kappa {
            a = m;
        } else {
            b = m;
        }
    }
    a
}

impl TeleopWorkspace {
    /// The region of a `[teleop]` table on this arm within these limits; an error if it is
    /// empty or reaches beyond a joint's range less its margin (checked on a 2 mm grid and
    /// along the region's edges).
    pub fn new(
        cfg: &TeleopConfig,
        limits: &LimitsConfig,
        model: &RobotModel,
    ) -> Result<TeleopWorkspace, WorkspaceError> {
        let s = cfg.workspace_shrink_m;
        let (r_min, r_max) = ((model.l1 - model.l2).abs(), model.l1 + model.l2);
        // κ is least near the middle of the reach; find it, then each side's crossing.
        let best = (1..1000)
            .map(|i| r_min + (r_max - r_min) * i as f64 / 1000.0)
            .min_by(|a, b| condition_at_reach(model, *a).total_cmp(&condition_at_reach(model, *b)))
            .unwrap_or(0.5 * (r_min + r_max));
        let hard = cfg.hard_stop_singularity_threshold;
        let r_lo = reach_at_condition(model, hard, best, r_min).max(r_min + s);
        let r_hi = reach_at_condition(model, hard, best, r_max).min(r_max - s);
        let m = cfg.joint_limit_margin_rad;
        let w = TeleopWorkspace {
            x: [limits.workspace_x_m[0] + s, limits.workspace_x_m[1] - s],
            y: [limits.workspace_y_m[0] + s, limits.workspace_y_m[1] - s],
            r: [r_lo, r_hi],
            model: *model,
            joint_lo: [
                cfg.joint_limits_rad[0][0] + m,
                cfg.joint_limits_rad[1][0] + m,
            ],
            joint_hi: [
                cfg.joint_limits_rad[0][1] - m,
                cfg.joint_limits_rad[1][1] - m,
            ],
            lower_kappa: cfg.lower_singularity_threshold,
            hard_kappa: hard,
            leaving_multiplier: cfg.leaving_singularity_threshold_multiplier,
        };
        if w.x[0] >= w.x[1] || w.y[0] >= w.y[1] || r_lo >= r_hi || w.interior_point().is_none() {
            return Err(WorkspaceError::Empty {
                shrink_m: s,
                r_lo,
                r_hi,
            });
        }
        w.check_joint_ranges(cfg)?;
        Ok(w)
    }

    fn check_joint_ranges(&self, cfg: &TeleopConfig) -> Result<(), WorkspaceError> {
        let step = 0.002;
        let nx = ((self.x[1] - self.x[0]) / step).ceil() as usize;
        let ny = ((self.y[1] - self.y[0]) / step).ceil() as usize;
        let grid = (0..=nx).flat_map(|i| {
            (0..=ny).map(move |j| {
                Vec2::new(
                    (self.x[0] + i as f64 * step).min(self.x[1]),
                    (self.y[0] + j as f64 * step).min(self.y[1]),
                )
            })
        });
        // The annulus' edges inside the box, where a grid may step over a joint's extreme.
        let edges = (0..=2000).flat_map(|i| {
            let phi = std::f64::consts::FRAC_PI_2 * i as f64 / 2000.0;
            self.r
                .map(|r| Vec2::new(r * phi.cos(), r * phi.sin()))
                .into_iter()
        });
        for p in grid.chain(edges).filter(|p| self.in_region(p)) {
            let Ok(theta) = self.model.inverse(&p) else {
                continue;
            };
            for (i, joint) in ["shoulder", "elbow"].into_iter().enumerate() {
                if theta[i] < self.joint_lo[i] || theta[i] > self.joint_hi[i] {
                    return Err(WorkspaceError::JointRange {
                        x: p[0],
                        y: p[1],
                        joint,
                        angle: theta[i],
                        lo: cfg.joint_limits_rad[i][0],
                        hi: cfg.joint_limits_rad[i][1],
                        margin: cfg.joint_limit_margin_rad,
                    });
                }
            }
        }
        Ok(())
    }

    fn in_region(&self, p: &Vec2) -> bool {
        let r = p.norm();
        p[0] >= self.x[0]
            && p[0] <= self.x[1]
            && p[1] >= self.y[0]
            && p[1] <= self.y[1]
            && r >= self.r[0]
            && r <= self.r[1]
    }

    fn interior_point(&self) -> Option<Vec2> {
        let centre = Vec2::new(0.5 * (self.x[0] + self.x[1]), 0.5 * (self.y[0] + self.y[1]));
        let mid_r = 0.5 * (self.r[0] + self.r[1]);
        [centre, centre.normalize() * mid_r]
            .into_iter()
            .find(|p| p.iter().all(|v| v.is_finite()) && self.in_region(p))
    }

    /// The box, [x min, x max] and [y min, y max], m.
    pub fn bounds(&self) -> ([f64; 2], [f64; 2]) {
        (self.x, self.y)
    }

    /// The annulus [r min, r max] about the shoulder, m.
    pub fn reach(&self) -> [f64; 2] {
        self.r
    }

    /// How far `p` lies inside the region (negative: outside), m.
    pub fn depth(&self, p: &Vec2) -> f64 {
        let r = p.norm();
        [
            p[0] - self.x[0],
            self.x[1] - p[0],
            p[1] - self.y[0],
            self.y[1] - p[1],
            r - self.r[0],
            self.r[1] - r,
        ]
        .into_iter()
        .fold(f64::INFINITY, f64::min)
    }

    /// The region's point nearest `p` (a non-finite `p` gives an interior point).
    pub fn project(&self, p: &Vec2) -> Vec2 {
        let fallback = self.interior_point().unwrap_or_else(Vec2::zeros);
        if !p.iter().all(|v| v.is_finite()) {
            return fallback;
        }
        let mut q = *p;
        for _ in 0..32 {
            if self.in_region(&q) {
                return q;
            }
            q = Vec2::new(
                q[0].clamp(self.x[0], self.x[1]),
                q[1].clamp(self.y[0], self.y[1]),
            );
            let r = q.norm();
            if r > 0.0 && (r < self.r[0] || r > self.r[1]) {
                q *= r.clamp(self.r[0], self.r[1]) / r;
            }
        }
        if self.in_region(&q) {
            q
        } else {
            fallback
        }
    }

    /// The joint angles of a point of the region, if they keep every margin.
    pub fn joints_within_margins(&self, p: &Vec2) -> Option<Vec2> {
        let theta = self.model.inverse(p).ok()?;
        (0..2)
            .all(|i| theta[i] >= self.joint_lo[i] && theta[i] <= self.joint_hi[i])
            .then_some(theta)
    }

    /// κ(J) with the hand at `p`.
    pub fn condition(&self, p: &Vec2) -> f64 {
        condition_at_reach(&self.model, p.norm())
    }

    /// MoveIt Servo's singularity scaling of a velocity `v` at `p`: 1 below the lower
    /// threshold, falling linearly to 0 at the hard stop while approaching the singularity,
    /// the thresholds times the multiplier while leaving it; and the status it implies.
    pub fn singularity_scale(&self, p: &Vec2, v: &Vec2) -> (f64, ServoStatus) {
        let r = p.norm();
        let kappa = condition_at_reach(&self.model, r);
        if r <= 0.0 || v.norm() == 0.0 {
            return (1.0, ServoStatus::NoWarning);
        }
        let dr = 1e-6 * (self.r[1] - self.r[0]);
        let outward = p.dot(v) / r;
        let ahead = condition_at_reach(&self.model, r + dr * outward.signum());
        let approaching = ahead > kappa;
        let (lo, hi) = if approaching {
            (self.lower_kappa, self.hard_kappa)
        } else {
            (
                self.lower_kappa * self.leaving_multiplier,
                self.hard_kappa * self.leaving_multiplier,
            )
        };
        if kappa <= lo {
            return (1.0, ServoStatus::NoWarning);
        }
        if kappa >= hi {
            return if approaching {
                (0.0, ServoStatus::HaltForSingularity)
            } else {
                (0.0, ServoStatus::DecelerateForLeavingSingularity)
            };
        }
        let scale = (hi - kappa) / (hi - lo);
        if approaching {
            (scale, ServoStatus::DecelerateForApproachingSingularity)
        } else {
            (scale, ServoStatus::DecelerateForLeavingSingularity)
        }
    }
}

impl Region for TeleopWorkspace {
    fn contains(&self, p: &Vec2) -> bool {
        self.in_region(p)
    }

    fn segment_inside(&self, a: &Vec2, b: &Vec2) -> bool {
        // Box and outer circle are convex: the ends decide. The inner circle is not: the
        // segment's nearest approach to the shoulder decides.
        if !(self.in_region(a) && self.in_region(b)) {
            return false;
        }
        let d = b - a;
        let len2 = d.norm_squared();
        let t = if len2 > 0.0 {
            (-a.dot(&d) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        (a + d * t).norm() >= self.r[0]
    }
}

/// A disk about the origin: the overlay offset's region.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Disk {
    /// Its radius, m.
    pub radius: f64,
}

impl Region for Disk {
    fn contains(&self, p: &Vec2) -> bool {
        p.norm() <= self.radius
    }
    fn segment_inside(&self, a: &Vec2, b: &Vec2) -> bool {
        self.contains(a) && self.contains(b)
    }
}

/// MoveIt Servo's status codes (`moveit_servo::StatusCode`), published as they are so a
/// MoveIt-aware client reads them.
#[repr(i8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ServoStatus {
    /// −1: the command could not be used.
    Invalid = -1,
    /// 0: nothing to report.
    #[default]
    NoWarning = 0,
    /// 1: slowing, the motion approaches the singularity.
    DecelerateForApproachingSingularity = 1,
    /// 2: stopped before the singularity.
    HaltForSingularity = 2,
    /// 3: slowing, the motion leaves the singularity.
    DecelerateForLeavingSingularity = 3,
    /// 4: slowing for a collision (not raised: no collision model).
    DecelerateForCollision = 4,
    /// 5: stopped for a collision (not raised).
    HaltForCollision = 5,
    /// 6: a joint at its range less the margin, or the workspace's edge.
    JointBound = 6,
}

impl ServoStatus {
    /// The status of a code, if any.
    pub fn from_code(c: i8) -> Option<ServoStatus> {
        use ServoStatus::*;
        [
            Invalid,
            NoWarning,
            DecelerateForApproachingSingularity,
            HaltForSingularity,
            DecelerateForLeavingSingularity,
            DecelerateForCollision,
            HaltForCollision,
            JointBound,
        ]
        .into_iter()
        .find(|s| *s as i8 == c)
    }
}
