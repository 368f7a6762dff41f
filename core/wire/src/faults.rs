//! Fault injection for the fault tests (`tests/tests/faults.rs`): what a stage can be told to
//! do wrong from a chosen tick on. Never on by default: a stage gets a plan only from the
//! hidden `--inject-fault` flag, which `rehab launch` passes on and records in its report.
//!
//! The plan is pure data and its effect on an output sample a pure function
//! ([`FaultPlan::corrupt`]); what a stage does with the process (spin, hang, exit, signals) the
//! stage loop carries out ([`ProcessFault`]).

use crate::samples::Sample;

/// What goes wrong.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultKind {
    /// Kill itself with SIGKILL.
    Sigkill,
    /// Stop itself with SIGSTOP.
    Sigstop,
    /// Busy-loop for ever at its own (real-time) priority.
    Spin,
    /// Stop answering: block for ever, alive.
    Hang,
    /// `exit(1)`.
    Exit,
    /// `exit(0)`: a clean exit mid-session is a stage gone all the same.
    ExitClean,
    /// The plant only: it reports a controlled stop that never settles (its ramp done, it
    /// still says "stopping"), so that the supervisor's fallback must act.
    NeverSettles,
    /// Publish this value in a field (both joints).
    Value {
        /// The value (NaN, ±∞, huge).
        value: f64,
        /// The field's index in the sample's [`Sample::FIELDS`].
        field: usize,
    },
    /// Publish an old tick (two before) instead of this one.
    StaleTick,
    /// Publish every sample twice.
    DuplicateTick,
    /// Publish the next tick instead of this one.
    FutureTick,
    /// Publish the stage's fault code.
    FaultCode,
}

/// A fault from a tick on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultPlan {
    /// What goes wrong.
    pub kind: FaultKind,
    /// The first tick it goes wrong at.
    pub from_tick: u64,
}

/// What the stage loop must do to its own process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProcessFault {
    /// SIGKILL to itself.
    Sigkill,
    /// SIGSTOP to itself.
    Sigstop,
    /// Busy-loop for ever.
    Spin,
    /// Block for ever.
    Hang,
    /// `exit(1)`.
    Exit,
    /// `exit(0)`.
    ExitClean,
}

/// How a fault plan's text is wrong.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FaultPlanError {
    /// Not `KIND[:FIELD]@TICK`.
    #[error("a fault is KIND[:FIELD]@TICK (e.g. nan:tau@500), got {0:?}")]
    Syntax(String),
    /// No such fault kind.
    #[error("unknown fault kind {0:?}: sigkill, sigstop, spin, hang, exit, exit0, never_settles, nan, inf, neg_inf, huge, stale, duplicate, future, fault_code")]
    Kind(String),
    /// A value fault without its field.
    #[error("the {kind} fault needs a field: one of {fields}")]
    NeedsField {
        /// The kind.
        kind: String,
        /// The sample's fields, comma-separated.
        fields: String,
    },
    /// A field the stage's sample does not have.
    #[error("unknown field {field:?}: one of {fields}")]
    Field {
        /// The field named.
        field: String,
        /// The sample's fields, comma-separated.
        fields: String,
    },
}

impl FaultPlan {
    /// Parses `KIND[:FIELD]@TICK` against the fields of the stage's output sample `S`.
    pub fn parse<S: Sample>(text: &str) -> Result<FaultPlan, FaultPlanError> {
        let syntax = || FaultPlanError::Syntax(text.to_string());
        let (what, tick) = text.split_once('@').ok_or_else(syntax)?;
        let from_tick = tick.trim().parse::<u64>().map_err(|_| syntax())?;
        let (kind, field) = match what.split_once(':') {
            Some((k, f)) => (k.trim(), Some(f.trim())),
            None => (what.trim(), None),
        };
        let fields = || S::FIELDS.join(", ");
        let value = match kind {
            "nan" => Some(f64::NAN),
            "inf" => Some(f64::INFINITY),
            "neg_inf" => Some(f64::NEG_INFINITY),
            "huge" => Some(1e300),
            _ => None,
        };
        let kind = match (kind, value) {
            (_, Some(value)) => {
                let name = field.ok_or_else(|| FaultPlanError::NeedsField {
                    kind: kind.to_string(),
                    fields: fields(),
                })?;
                let field = S::FIELDS.iter().position(|f| *f == name).ok_or_else(|| {
                    FaultPlanError::Field {
                        field: name.to_string(),
                        fields: fields(),
                    }
                })?;
                FaultKind::Value { value, field }
            }
            ("sigkill", _) => FaultKind::Sigkill,
            ("sigstop", _) => FaultKind::Sigstop,
            ("spin", _) => FaultKind::Spin,
            ("hang", _) => FaultKind::Hang,
            ("exit", _) => FaultKind::Exit,
            ("exit0", _) => FaultKind::ExitClean,
            ("never_settles", _) => FaultKind::NeverSettles,
            ("stale", _) => FaultKind::StaleTick,
            ("duplicate", _) => FaultKind::DuplicateTick,
            ("future", _) => FaultKind::FutureTick,
            ("fault_code", _) => FaultKind::FaultCode,
            (other, _) => return Err(FaultPlanError::Kind(other.to_string())),
        };
        Ok(FaultPlan { kind, from_tick })
    }

    /// Whether the fault acts on the sample of `tick`.
    pub fn active(&self, tick: u64) -> bool {
        tick >= self.from_tick
    }

    /// Whether the sample of `tick` is to hide a settled controlled stop
    /// ([`FaultKind::NeverSettles`]).
    pub fn hides_settling(&self, tick: u64) -> bool {
        self.kind == FaultKind::NeverSettles && self.active(tick)
    }

    /// The process-level fault due at `tick`, if any.
    pub fn process_fault(&self, tick: u64) -> Option<ProcessFault> {
        if !self.active(tick) {
            return None;
        }
        Some(match self.kind {
            FaultKind::Sigkill => ProcessFault::Sigkill,
            FaultKind::Sigstop => ProcessFault::Sigstop,
            FaultKind::Spin => ProcessFault::Spin,
            FaultKind::Hang => ProcessFault::Hang,
            FaultKind::Exit => ProcessFault::Exit,
            FaultKind::ExitClean => ProcessFault::ExitClean,
            _ => return None,
        })
    }

    /// Corrupts an output sample as planned; returns how many times to publish it (2 for a
    /// duplicate). `fault_code` is the stage's own code for an injected fault.
    pub fn corrupt<S: Sample>(&self, out: &mut S, fault_code: impl FnOnce(&mut S)) -> usize {
        if !self.active(out.tick()) {
            return 1;
        }
        match self.kind {
            FaultKind::Value { value, field } => {
                if let Some(f) = out.field_mut(field) {
                    *f = [value, value];
                }
            }
            FaultKind::StaleTick => out.set_tick(out.tick().saturating_sub(2)),
            FaultKind::FutureTick => out.set_tick(out.tick().saturating_add(1)),
            FaultKind::DuplicateTick => return 2,
            FaultKind::FaultCode => fault_code(out),
            FaultKind::Sigkill
            | FaultKind::Sigstop
            | FaultKind::Spin
            | FaultKind::Hang
            | FaultKind::Exit
            | FaultKind::ExitClean
            | FaultKind::NeverSettles => {}
        }
        1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::samples::{Estimate, TorqueCommand};

    #[test]
    fn plans_parse_against_the_stage_fields_and_bad_ones_say_why() {
        let p = FaultPlan::parse::<Estimate>("nan:tau_h_hat@300").unwrap();
        assert!(matches!(p.kind, FaultKind::Value { field: 4, value } if value.is_nan()));
        assert_eq!(
            FaultPlan::parse::<TorqueCommand>("spin@5").unwrap(),
            FaultPlan {
                kind: FaultKind::Spin,
                from_tick: 5
            }
        );
        let e = FaultPlan::parse::<TorqueCommand>("huge:tau_h_hat@5").unwrap_err();
        assert!(
            e.to_string()
                .contains("unknown field \"tau_h_hat\": one of tau, theta_r"),
            "{e}"
        );
        assert!(matches!(
            FaultPlan::parse::<TorqueCommand>("nan@5"),
            Err(FaultPlanError::NeedsField { .. })
        ));
        assert!(matches!(
            FaultPlan::parse::<TorqueCommand>("melt@5"),
            Err(FaultPlanError::Kind(_))
        ));
        assert!(matches!(
            FaultPlan::parse::<TorqueCommand>("spin"),
            Err(FaultPlanError::Syntax(_))
        ));
    }

    #[test]
    fn a_plan_acts_from_its_tick_on() {
        let p = FaultPlan::parse::<TorqueCommand>("future@10").unwrap();
        let mut c = TorqueCommand {
            tick: 9,
            ..Default::default()
        };
        assert_eq!(p.corrupt(&mut c, |_| {}), 1);
        assert_eq!(c.tick, 9);
        c.tick = 10;
        p.corrupt(&mut c, |_| {});
        assert_eq!(c.tick, 11);
        let d = FaultPlan::parse::<TorqueCommand>("duplicate@0").unwrap();
        assert_eq!(d.corrupt(&mut c, |_| {}), 2);
        let f = FaultPlan::parse::<TorqueCommand>("fault_code@0").unwrap();
        f.corrupt(&mut c, |c| c.fault = 9);
        assert_eq!(c.fault, 9);
        let k = FaultPlan::parse::<TorqueCommand>("sigstop@3").unwrap();
        assert_eq!(k.process_fault(2), None);
        assert_eq!(k.process_fault(3), Some(ProcessFault::Sigstop));
        let z = FaultPlan::parse::<TorqueCommand>("exit0@3").unwrap();
        assert_eq!(z.process_fault(3), Some(ProcessFault::ExitClean));
        let n = FaultPlan::parse::<TorqueCommand>("never_settles@7").unwrap();
        assert_eq!((n.hides_settling(6), n.hides_settling(7)), (false, true));
        assert_eq!(n.process_fault(7), None);
        assert!(!k.hides_settling(7));
    }
}
