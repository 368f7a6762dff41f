//! Replay: each stage is fed, in order, the inputs the recording shows it received — the
//! estimator every `/joint_state`, the controller every `/estimate` — through the same stage
//! code the processes run (its sequence check included), and its outputs are compared bit for
//! bit with those recorded, the n-th output with the n-th recorded (only the send timestamp, a
//! clock reading, is left out). The first difference is named: stage, tick, field. A what-if
//! runs the recorded estimates through another controller and compares the commands.
//!
//! Its own crate, above the recording (which knows only the wire types) and the control core
//! (whose stages it runs): the clinic reads recordings without compiling the stages.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

use std::collections::{BTreeMap, VecDeque};

use anyhow::Context;
use rehab_common::config::{ControllerKind, SessionConfig};
use rehab_common::metrics::{MetricsAccumulator, SessionMetrics};
use rehab_common::robot::RobotModel;
use rehab_common::safety::SequenceFault;
use rehab_common::samples::{Estimate, JointState, Sample, TickRecord, TorqueCommand};
use rehab_common::stages::{ControllerStage, EstimatorStage};

use rehab_recording::cdr::CdrRecord;
use rehab_recording::read::{Recorded, RecordingFile};
use rehab_recording::CONFIG_ATTACHMENT;

/// The session config a recording carries, every float exact.
pub fn session_config(file: &RecordingFile) -> anyhow::Result<SessionConfig> {
    let bytes = file.attachment(CONFIG_ATTACHMENT)?;
    postcard::from_bytes(&bytes).with_context(|| {
        format!(
            "{}: the attachment {CONFIG_ATTACHMENT} does not decode: the file is damaged, or was \
             recorded by a build whose configuration has other fields (replay it with the build \
             that recorded it)",
            file.path.display()
        )
    })
}

/// Where a replayed output first differs from the recorded one.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Difference {
    /// The output's index in the stage's stream (0 = its first output).
    pub index: u64,
    /// The tick of that output.
    pub tick: u64,
    /// The field that differs.
    pub field: String,
    /// The recorded value (bits and number).
    pub recorded: String,
    /// The replayed value (bits and number).
    pub replayed: String,
}

/// One stage's replay.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StageReplay {
    /// Inputs the stage was fed from the recording.
    pub inputs: u64,
    /// Outputs compared with the recorded ones.
    pub compared: u64,
    /// Outputs the recording has and the replay does not, or the other way round.
    pub unmatched: u64,
    /// The first output that differs, if any.
    pub first_difference: Option<Difference>,
}

impl StageReplay {
    /// Whether the replay reproduced every output bit for bit.
    pub fn identical(&self) -> bool {
        self.first_difference.is_none() && self.unmatched == 0
    }
}

/// What `rehab replay` found: each stage fed the recorded inputs, its outputs compared.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ReplayReport {
    /// The controller the recording ran.
    pub controller: ControllerKind,
    /// The estimator's replay.
    pub estimator_stage: StageReplay,
    /// The controller's replay.
    pub controller_stage: StageReplay,
    /// The session's metrics, recomputed from the recorded ticks.
    pub metrics: SessionMetrics,
    /// Ticks in the recording.
    pub ticks: u64,
    /// Replay speed, ticks per second.
    pub ticks_per_s: f64,
}

/// A stage as the relay runs it: a sample in sequence is stepped, one out of sequence yields
/// the stage's fault sample for the tick it expected (`rehab_ipc::stage::relay`).
struct Relayed<S> {
    last_tick: Option<u64>,
    stage: S,
}

impl<S> Relayed<S> {
    fn new(stage: S) -> Relayed<S> {
        Relayed {
            last_tick: None,
            stage,
        }
    }

    fn feed<In: Sample, Out>(
        &mut self,
        input: &In,
        step: impl FnOnce(&mut S, &In) -> Out,
        on_fault: impl FnOnce(&mut S, u64, SequenceFault) -> Out,
    ) -> Out {
        match SequenceFault::judge(self.last_tick, input.tick()) {
            None => {
                self.last_tick = Some(input.tick());
                step(&mut self.stage, input)
            }
            Some(fault) => {
                let expected = self.last_tick.map_or(0, |t| t.saturating_add(1));
                on_fault(&mut self.stage, expected, fault)
            }
        }
    }
}

impl Relayed<EstimatorStage> {
    fn estimate(&mut self, js: &JointState) -> Estimate {
        self.feed(js, |s, js| s.step(js), |s, t, f| s.out_of_sequence(t, f))
    }
}

impl Relayed<ControllerStage> {
    fn command(&mut self, est: &Estimate) -> TorqueCommand {
        self.feed(est, |s, e| s.step(e), |s, t, f| s.out_of_sequence(t, f))
    }
}

/// Compares a stream of replayed outputs with the recorded ones, in order.
struct Comparison<T> {
    replayed: VecDeque<T>,
    recorded: VecDeque<T>,
    result: StageReplay,
}

impl<T: CdrRecord + Sample + Copy> Comparison<T> {
    fn new() -> Self {
        Comparison {
            replayed: VecDeque::new(),
            recorded: VecDeque::new(),
            result: StageReplay {
                inputs: 0,
                compared: 0,
                unmatched: 0,
                first_difference: None,
            },
        }
    }

    fn settle(&mut self) {
        while let (Some(a), Some(b)) = (self.replayed.front(), self.recorded.front()) {
            let (mut a, mut b) = (*a, *b);
            a.set_timestamp_ns(0);
            b.set_timestamp_ns(0);
            let index = self.result.compared;
            if self.result.first_difference.is_none() && a.encode() != b.encode() {
                let (fa, fb) = (a.field_bytes(), b.field_bytes());
                let (name, _) = fa
                    .iter()
                    .zip(&fb)
                    .find(|(x, y)| x.1 != y.1)
                    .map(|(x, _)| x.clone())
                    .unwrap_or(("(bytes)", Vec::new()));
                self.result.first_difference = Some(Difference {
                    index,
                    tick: b.tick(),
                    field: name.to_string(),
                    recorded: field_text(&b, name),
                    replayed: field_text(&a, name),
                });
            }
            self.result.compared += 1;
            self.replayed.pop_front();
            self.recorded.pop_front();
        }
    }

    fn finish(mut self) -> StageReplay {
        self.settle();
        self.result.unmatched = (self.replayed.len() + self.recorded.len()) as u64;
        self.result
    }
}

/// A field's value as text: its bits for floats (NaN payloads and -0 show), else Debug.
fn field_text<T: CdrRecord>(v: &T, name: &str) -> String {
    v.field_bytes()
        .into_iter()
        .find(|(n, _)| *n == name)
        .map(|(_, bytes)| {
            let data = &bytes[4..];
            match data.len() {
                16 => {
                    let x = f64::from_le_bytes(data[..8].try_into().unwrap_or_default());
                    let y = f64::from_le_bytes(data[8..16].try_into().unwrap_or_default());
                    format!(
                        "[{x:?}, {y:?}] (bits {:#018x}, {:#018x})",
                        x.to_bits(),
                        y.to_bits()
                    )
                }
                _ => format!("{data:02x?}"),
            }
        })
        .unwrap_or_default()
}

/// Replays both stages of a recording against it.
pub fn replay(file: &RecordingFile) -> anyhow::Result<ReplayReport> {
    let cfg = session_config(file)?;
    let null = session_flag(file, "null_stages")?;
    let started = std::time::Instant::now();
    let mut estimator = Relayed::new(EstimatorStage::new(&cfg, null));
    let mut controller = Relayed::new(ControllerStage::new(&cfg, cfg.controller, null));
    let mut est_cmp = Comparison::<Estimate>::new();
    let mut cmd_cmp = Comparison::<TorqueCommand>::new();
    file.walk(|m, _, _| {
        match m {
            Recorded::JointState(js) => {
                est_cmp.result.inputs += 1;
                let out = estimator.estimate(js);
                est_cmp.replayed.push_back(out);
                est_cmp.settle();
            }
            Recorded::Estimate(e) => {
                est_cmp.recorded.push_back(*e);
                est_cmp.settle();
                cmd_cmp.result.inputs += 1;
                let out = controller.command(e);
                cmd_cmp.replayed.push_back(out);
                cmd_cmp.settle();
            }
            Recorded::Command(c) => {
                cmd_cmp.recorded.push_back(*c);
                cmd_cmp.settle();
            }
            _ => {}
        }
        Ok(())
    })?;
    let (metrics, ticks) = metrics_of(file, &cfg)?;
    let elapsed = started.elapsed().as_secs_f64();
    Ok(ReplayReport {
        controller: cfg.controller,
        estimator_stage: est_cmp.finish(),
        controller_stage: cmd_cmp.finish(),
        metrics,
        ticks,
        ticks_per_s: ticks as f64 / elapsed.max(1e-9),
    })
}

/// A boolean of the recording's `session` metadata (absent: false). It is written before the
/// first message, so the walk stops there.
fn session_flag(file: &RecordingFile, key: &str) -> anyhow::Result<bool> {
    let mut value = false;
    rehab_recording::read::for_each_record(&file.path, |record| {
        Ok(match record {
            mcap::records::Record::Metadata(m) if m.name == "session" => {
                value = m.metadata.get(key).is_some_and(|v| v == "true");
                rehab_recording::read::Flow::Stop
            }
            mcap::records::Record::Message { .. } => rehab_recording::read::Flow::Stop,
            _ => rehab_recording::read::Flow::Continue,
        })
    })?;
    Ok(value)
}

/// The session's metrics from the recorded ticks: every complete tick in order, up to the first
/// incomplete one, the last tick (which has no command of the session) left out — as the
/// supervisor computes them while the session runs.
pub fn metrics_of(
    file: &RecordingFile,
    cfg: &SessionConfig,
) -> anyhow::Result<(SessionMetrics, u64)> {
    let mut acc = MetricsAccumulator::new(RobotModel::new(&cfg.robot), cfg.control_period_s);
    let last = cfg.ticks();
    let mut complete = true;
    let mut n = 0;
    rehab_recording::export::ticks(file, |parts, r: &TickRecord| {
        complete &= parts == 7;
        if complete && r.joint_state.tick < last {
            acc.step(r);
            n += 1;
        }
        Ok(())
    })?;
    Ok((acc.summary(), n))
}

/// The what-if: the recorded estimates through another controller (another kind, other
/// gains), against the recorded commands. Open loop: the plant's answer to the new commands is
/// Per joint: Σ|τ|, max |τ|, Σ(τ − τ_recorded)²; and the ticks summed.
type TorqueSums = ([f64; 2], [f64; 2], [f64; 2], u64);

/// not simulated; what differs is what the controller would have commanded.
#[derive(Debug, Clone, serde::Serialize)]
pub struct WhatIf {
    /// The alternative's name.
    pub label: String,
    /// Its controller.
    pub controller: ControllerKind,
    /// Ticks replayed.
    pub ticks: u64,
    /// Mean |τ| per joint, N·m.
    pub mean_abs_torque_nm: [f64; 2],
    /// Peak |τ| per joint, N·m.
    pub peak_abs_torque_nm: [f64; 2],
    /// RMS of (this − recorded) torque per joint.
    pub rms_difference_nm: [f64; 2],
}

/// What each alternative controller would have commanded given the recording's estimates.
pub fn what_if(
    file: &RecordingFile,
    alternatives: &[(String, SessionConfig, ControllerKind)],
) -> anyhow::Result<Vec<WhatIf>> {
    let cfg = session_config(file)?;
    let stage = |c: &SessionConfig, kind| Relayed::new(ControllerStage::new(c, kind, false));
    let mut runs: Vec<(String, ControllerKind, Relayed<ControllerStage>)> = vec![(
        "recorded".to_string(),
        cfg.controller,
        stage(&cfg, cfg.controller),
    )];
    for (label, c, kind) in alternatives {
        runs.push((label.clone(), *kind, stage(c, *kind)));
    }
    let mut sums: Vec<TorqueSums> = vec![([0.0f64; 2], [0.0f64; 2], [0.0f64; 2], 0u64); runs.len()];
    let mut recorded: BTreeMap<u64, [f64; 2]> = BTreeMap::new();
    let mut outputs: Vec<BTreeMap<u64, [f64; 2]>> = vec![BTreeMap::new(); runs.len()];
    let flush = |recorded: &mut BTreeMap<u64, [f64; 2]>,
                 outputs: &mut Vec<BTreeMap<u64, [f64; 2]>>,
                 sums: &mut Vec<TorqueSums>| {
        let ticks: Vec<u64> = recorded.keys().copied().collect();
        for t in ticks {
            if outputs.iter().all(|o| o.contains_key(&t)) {
                let r = recorded.remove(&t).unwrap_or_default();
                for (o, s) in outputs.iter_mut().zip(sums.iter_mut()) {
                    let tau = o.remove(&t).unwrap_or_default();
                    for j in 0..2 {
                        s.0[j] += tau[j].abs();
                        s.1[j] = s.1[j].max(tau[j].abs());
                        s.2[j] += (tau[j] - r[j]).powi(2);
                    }
                    s.3 += 1;
                }
            }
        }
    };
    file.walk(|m, _, _| {
        match m {
            Recorded::Estimate(e) => {
                for (o, run) in outputs.iter_mut().zip(runs.iter_mut()) {
                    let c = run.2.command(e);
                    o.entry(c.tick).or_insert(c.tau);
                }
            }
            Recorded::Command(c) => {
                recorded.entry(c.tick).or_insert(c.tau);
            }
            _ => {}
        }
        flush(&mut recorded, &mut outputs, &mut sums);
        Ok(())
    })?;
    Ok(runs
        .iter()
        .zip(&sums)
        .map(|((label, kind, _), s)| {
            let n = s.3.max(1) as f64;
            WhatIf {
                label: label.clone(),
                controller: *kind,
                ticks: s.3,
                mean_abs_torque_nm: [s.0[0] / n, s.0[1] / n],
                peak_abs_torque_nm: s.1,
                rms_difference_nm: [(s.2[0] / n).sqrt(), (s.2[1] / n).sqrt()],
            }
        })
        .collect())
}
