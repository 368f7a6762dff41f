//! `rehab`: the command line of the rehab robot.
//!
//! - `rehab compare [SESSION]`: HAIPC against HIPC on the simulated robot — the paper's Table 2,
//!   a second comparison against a pure torque-source patient, CSV and figures 5–11.
//! - `rehab sim [SESSION] --controller haipc|hipc`: one session.
//! - `rehab tune [TUNE]`: GA tuning of the PD gains (eq. 18).
//! - `rehab launch [SESSION]`: the session through the process group over iceoryx2.
//! - `rehab serve [SESSIONS_DIR]`: the robot's session daemon, commanded from the clinic.
//! - `rehab clinic serve|watch`: the clinic dashboard (browser) or a terminal view.
//! - `rehab bench loop`: the loop's latency against null stages.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use rehab_common::config::{ControllerKind, LoopMode, PatientModelKind, SessionConfig};
use rehab_common::metrics::SessionMetrics;
use rehab_common::samples::TickRecord;
use rehab_common::sim::Simulation;
use rehab_services::plots::{self, Run};
use rehab_services::report;
use rehab_services::supervisor::{self, LaunchOptions};
use tracing::info;

mod bench;
mod clinic;
mod tune;

#[derive(Parser)]
#[command(
    name = "rehab",
    version,
    about = "Control and telemetry of the desktop upper-limb rehabilitation robot"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum ControllerArg {
    Haipc,
    Hipc,
}

impl From<ControllerArg> for ControllerKind {
    fn from(c: ControllerArg) -> Self {
        match c {
            ControllerArg::Haipc => ControllerKind::Haipc,
            ControllerArg::Hipc => ControllerKind::Hipc,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum ModeArg {
    Realtime,
    Lockstep,
}

impl From<ModeArg> for LoopMode {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Realtime => LoopMode::Realtime,
            ModeArg::Lockstep => LoopMode::Lockstep,
        }
    }
}

#[derive(Subcommand)]
enum ClinicCommand {
    /// The clinic service: follows every robot it may see and serves the browser dashboard.
    Serve {
        /// Zenoh configuration (JSON5): a client of the clinic's router (with its
        /// credentials), or `mode: "router"` to be the router. Default: a client of
        /// --connect.
        #[arg(long)]
        zenoh_config: Option<PathBuf>,
        /// Zenoh endpoint of the robot or router (repeatable; default tcp/127.0.0.1:7447
        /// without --zenoh-config).
        #[arg(long)]
        connect: Vec<String>,
        /// Replaces the Zenoh listen endpoints (a router's), e.g. tls/127.0.0.1:0.
        #[arg(long)]
        listen: Vec<String>,
        /// The dashboard's HTTP address (port 0: any free port; the address is printed).
        #[arg(long, default_value = "127.0.0.1:8080")]
        http: std::net::SocketAddr,
        /// Stop after this many seconds (default: until Ctrl-C).
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// Follows a robot's sessions in the terminal: robots online, frames (with gap detection),
    /// events, running metrics, the summary.
    Watch {
        /// Zenoh endpoint of the robot or the clinic's router (repeatable).
        #[arg(long, default_value = "tcp/127.0.0.1:7447")]
        connect: Vec<String>,
        /// Robot id, or `*` for every robot.
        #[arg(long, default_value = "*")]
        robot: String,
        /// Stop after this many seconds (default: until Ctrl-C).
        #[arg(long)]
        seconds: Option<f64>,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The session over Zenoh: end-to-end latency supervisor → clinic, frames and samples per
    /// second, loss, and the loop's latency with N clinic subscribers against none.
    Telemetry {
        #[arg(long, default_value = "config/session/case1.toml")]
        session: PathBuf,
        #[arg(long, default_value_t = 1000.0)]
        rate: f64,
        #[arg(long, default_value_t = 30.0)]
        seconds: f64,
        #[arg(long, default_value_t = 10)]
        subscribers: usize,
        #[arg(long)]
        prefix: Option<String>,
    },
    /// The loop's sensor-to-command latency in real time, against null stages (the floor).
    Loop {
        #[arg(long, default_value = "config/session/case1.toml")]
        session: PathBuf,
        /// Loop rate, Hz.
        #[arg(long, default_value_t = 1000.0)]
        rate: f64,
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        /// CPU for all three stages (the cheap path on a 2-vCPU machine); -1: no pinning.
        #[arg(long, default_value_t = 1, allow_negative_numbers = true)]
        cpu: i64,
        /// SCHED_FIFO priority for the stages; 0: default scheduler.
        #[arg(long, default_value_t = 80)]
        rt_priority: u8,
        /// The plant sleeps until this long before each deadline, then spins (robot_pc's
        /// deadline_spin_s): CPU for a wake-up independent of the timer's lateness.
        #[arg(long, default_value_t = 0.0)]
        deadline_spin_us: f64,
        #[arg(long)]
        prefix: Option<String>,
    },
}

#[derive(Subcommand)]
enum Command {
    /// HAIPC against HIPC on the simulated robot: table, CSV, plots.
    Compare {
        /// Session file.
        #[arg(default_value = "config/session/case1.toml")]
        session: PathBuf,
        /// Output directory (default: out/<session name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Skip the PNG figures.
        #[arg(long)]
        no_plots: bool,
        /// Use this controllers file instead of the session's (e.g. `rehab tune`'s output).
        #[arg(long)]
        controllers: Option<PathBuf>,
    },
    /// One session in-process with one controller.
    Sim {
        #[arg(default_value = "config/session/case1.toml")]
        session: PathBuf,
        /// Overrides the session file's controller.
        #[arg(long, value_enum)]
        controller: Option<ControllerArg>,
        #[arg(long)]
        out: Option<PathBuf>,
        /// Use this controllers file instead of the session's.
        #[arg(long)]
        controllers: Option<PathBuf>,
    },
    /// Run a session through the robot PC's process group (plant, estimator, controller,
    /// supervisor over iceoryx2).
    Launch {
        #[arg(default_value = "config/session/case1.toml")]
        session: PathBuf,
        /// iceoryx2 service prefix (default: the robot_pc file's); two groups need two prefixes.
        #[arg(long)]
        prefix: Option<String>,
        #[arg(long, value_enum)]
        mode: Option<ModeArg>,
        /// Output directory (default: out/launch-<session>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Overrides the session's duration.
        #[arg(long)]
        seconds: Option<f64>,
        /// Overrides the session's controller.
        #[arg(long, value_enum)]
        controller: Option<ControllerArg>,
        /// Overrides the robot id (the Zenoh key space rehab/<robot>/…).
        #[arg(long)]
        robot_id: Option<String>,
        /// Replaces the robot_pc file's Zenoh configuration (JSON5), e.g. a client of the
        /// clinic's router over TLS with this robot's credentials.
        #[arg(long)]
        zenoh_config: Option<PathBuf>,
        /// Zenoh endpoint to connect to, e.g. the clinic's router (repeatable).
        #[arg(long)]
        zenoh_connect: Vec<String>,
        /// Replaces the Zenoh listen endpoints (repeatable), e.g. tcp/127.0.0.1:0.
        #[arg(long)]
        zenoh_listen: Vec<String>,
        /// Publish nothing over Zenoh.
        #[arg(long)]
        no_telemetry: bool,
    },
    /// The robot's session daemon: online over Zenoh, runs the sessions clinicians start
    /// (`start`, `select_controller`, and pause/resume/stop while one runs).
    Serve {
        /// Directory of the session configs the robot offers (every *.toml, validated now).
        #[arg(default_value = "config/session")]
        sessions: PathBuf,
        #[arg(long)]
        prefix: Option<String>,
        #[arg(long, value_enum)]
        mode: Option<ModeArg>,
        /// Output root (each session in run<N>/).
        #[arg(long, default_value = "out/serve")]
        out: PathBuf,
        /// Overrides every session's duration.
        #[arg(long)]
        seconds: Option<f64>,
        #[arg(long)]
        robot_id: Option<String>,
        /// Replaces the robot_pc file's Zenoh configuration (JSON5).
        #[arg(long)]
        zenoh_config: Option<PathBuf>,
        #[arg(long)]
        zenoh_connect: Vec<String>,
        #[arg(long)]
        zenoh_listen: Vec<String>,
    },
    /// The clinic side: follow robots and sessions over Zenoh.
    Clinic {
        #[command(subcommand)]
        what: ClinicCommand,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Tune the PD gains with the genetic algorithm (eq. 18).
    Tune {
        #[arg(default_value = "config/tune/default.toml")]
        tune: PathBuf,
        /// Output directory (default: out/tune).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Override the file's seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Override the file's thread count (0: every core).
        #[arg(long)]
        threads: Option<usize>,
    },
}

fn main() {
    rehab_services::stage::init_logging();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Compare {
            session,
            out,
            no_plots,
            controllers,
        } => compare(&session, controllers.as_deref(), out, no_plots),
        Command::Sim {
            session,
            controller,
            out,
            controllers,
        } => sim(
            &session,
            controllers.as_deref(),
            controller.map(Into::into),
            out,
        ),
        Command::Tune {
            tune,
            out,
            seed,
            threads,
        } => tune::run(&tune, out, seed, threads),
        Command::Clinic {
            what:
                ClinicCommand::Serve {
                    zenoh_config,
                    connect,
                    listen,
                    http,
                    seconds,
                },
        } => clinic::zenoh_config(zenoh_config.as_deref(), &connect, &listen)
            .and_then(|zc| rehab_services::clinic::serve(zc, http, seconds)),
        Command::Clinic {
            what:
                ClinicCommand::Watch {
                    connect,
                    robot,
                    seconds,
                },
        } => clinic::watch(&connect, &robot, seconds),
        Command::Launch {
            session,
            prefix,
            mode,
            out,
            seconds,
            controller,
            robot_id,
            zenoh_config,
            zenoh_connect,
            zenoh_listen,
            no_telemetry,
        } => {
            let opts = LaunchOptions {
                session,
                prefix,
                mode: mode.map(Into::into),
                out,
                duration_s: seconds,
                controller: controller.map(Into::into),
                robot_id,
                zenoh_config,
                zenoh_connect,
                zenoh_listen,
                no_telemetry,
                ..Default::default()
            };
            match supervisor::launch(&opts) {
                Ok(report) => {
                    println!("{}", report::launch_summary(&report));
                    if report.outcome != supervisor::Outcome::Finished {
                        eprintln!(
                            "error: {}",
                            report
                                .failure
                                .as_deref()
                                .unwrap_or("session did not finish")
                        );
                    }
                    std::process::exit(report.outcome.exit_code() as i32);
                }
                Err(e) => Err(e),
            }
        }
        Command::Serve {
            sessions,
            prefix,
            mode,
            out,
            seconds,
            robot_id,
            zenoh_config,
            zenoh_connect,
            zenoh_listen,
        } => rehab_services::daemon::serve(&rehab_services::daemon::ServeOptions {
            sessions_dir: sessions,
            out,
            launch: LaunchOptions {
                prefix,
                mode: mode.map(Into::into),
                duration_s: seconds,
                robot_id,
                zenoh_config,
                zenoh_connect,
                zenoh_listen,
                ..Default::default()
            },
        }),
        Command::Bench {
            what:
                BenchCommand::Telemetry {
                    session,
                    rate,
                    seconds,
                    subscribers,
                    prefix,
                },
        } => bench::run_telemetry(&session, rate, seconds, subscribers, prefix),
        Command::Bench {
            what:
                BenchCommand::Loop {
                    session,
                    rate,
                    seconds,
                    cpu,
                    rt_priority,
                    deadline_spin_us,
                    prefix,
                },
        } => bench::run_loop(
            &session,
            rate,
            seconds,
            cpu,
            rt_priority,
            deadline_spin_us,
            prefix,
        ),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}

fn load(path: &Path, controllers: Option<&Path>) -> anyhow::Result<SessionConfig> {
    let cfg = SessionConfig::load(path)?;
    Ok(match controllers {
        Some(c) => cfg.with_controllers_file(c)?,
        None => cfg,
    })
}

/// Runs one session and keeps every tick (memory reserved before the loop).
fn run(
    cfg: &SessionConfig,
    kind: ControllerKind,
) -> anyhow::Result<(SessionMetrics, Vec<TickRecord>)> {
    let mut sim = Simulation::new(cfg, kind)?;
    let mut records = Vec::with_capacity(sim.ticks() as usize);
    let metrics = sim.run(|r| records.push(*r));
    Ok((metrics, records))
}

fn out_dir(cfg: &SessionConfig, out: Option<PathBuf>) -> anyhow::Result<PathBuf> {
    let dir = out.unwrap_or_else(|| PathBuf::from("out").join(&cfg.name));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(dir)
}

fn compare(
    session: &Path,
    controllers: Option<&Path>,
    out: Option<PathBuf>,
    no_plots: bool,
) -> anyhow::Result<()> {
    let cfg = load(session, controllers)?;
    let dir = out_dir(&cfg, out)?;
    let (hipc, hipc_rec) = run(&cfg, ControllerKind::Hipc)?;
    let (haipc, haipc_rec) = run(&cfg, ControllerKind::Haipc)?;
    println!("{}", report::comparison_table(&cfg, &hipc, &haipc));

    // The same session against a pure torque source: what the patient model does to the result.
    let mut source = cfg.clone();
    if source.patient.model == PatientModelKind::TorqueSource {
        source.patient.model = PatientModelKind::StiffContact;
    } else {
        source.patient.model = PatientModelKind::TorqueSource;
    }
    // A torque source does not relent: a limit at or below its amplitude would clip the
    // comparison (PARAMETERS.md), so raise it explicitly for this run and say so.
    let mut raised = Vec::new();
    for j in 0..2 {
        let amp = source
            .patient
            .window
            .iter()
            .map(|w| w.amplitude_nm[j].abs())
            .fold(0.0, f64::max);
        let limit = &mut source.limits.torque_limit_nm[j];
        if source.patient.model == PatientModelKind::TorqueSource && *limit < 2.0 * amp {
            raised.push(format!(
                "joint {} torque limit raised from {} to {} N·m",
                j + 1,
                *limit,
                2.0 * amp
            ));
            *limit = 2.0 * amp;
        }
    }
    let (hipc_s, _) = run(&source, ControllerKind::Hipc)?;
    let (haipc_s, _) = run(&source, ControllerKind::Haipc)?;
    println!("Second comparison, same session with the other patient model:");
    if !raised.is_empty() {
        println!(
            "  ({} for this comparison only: the source would otherwise saturate the motor)",
            raised.join("; ")
        );
    }
    println!("{}", report::comparison_table(&source, &hipc_s, &haipc_s));
    println!(
        "Against a pure torque source no compliance law can save torque: at equilibrium the motors must\n\
         push back with the full patient torque, so the control-torque totals come out close. The saving\n\
         above comes from the stiff contact, where a more compliant robot meets a smaller patient torque.\n"
    );

    for (name, rec) in [("hipc", &hipc_rec), ("haipc", &haipc_rec)] {
        let path = dir.join(format!("{name}.csv"));
        report::write_csv(&path, &cfg, rec)?;
        info!("wrote {}", path.display());
    }
    let summary = serde_json::json!({
        "session": cfg.name,
        "patient_model": cfg.patient.model,
        "hipc": hipc, "haipc": haipc,
        "torque_source": { "patient_model": source.patient.model, "hipc": hipc_s, "haipc": haipc_s },
    });
    std::fs::write(
        dir.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    if !no_plots {
        let runs = [
            Run {
                name: "HIPC",
                color: plots::HIPC,
                records: &hipc_rec,
            },
            Run {
                name: "HAIPC",
                color: plots::HAIPC,
                records: &haipc_rec,
            },
        ];
        for f in plots::paper_figures(&dir, &cfg, &runs)? {
            info!("wrote {}", f.display());
        }
    }
    println!("CSV, summary.json and figures in {}", dir.display());
    Ok(())
}

fn sim(
    session: &Path,
    controllers: Option<&Path>,
    controller: Option<ControllerKind>,
    out: Option<PathBuf>,
) -> anyhow::Result<()> {
    let cfg = load(session, controllers)?;
    let kind = controller.unwrap_or(cfg.controller);
    let dir = out_dir(&cfg, out)?;
    let (m, rec) = run(&cfg, kind)?;
    println!(
        "{} on `{}` ({}):",
        kind.name(),
        cfg.name,
        cfg.patient.model.name()
    );
    println!("{}", serde_json::to_string_pretty(&m)?);
    println!("{}", report::limits_line(&m));
    let path = dir.join(format!("{}.csv", kind.name().to_lowercase()));
    report::write_csv(&path, &cfg, &rec)?;
    println!("wrote {}", path.display());
    Ok(())
}
