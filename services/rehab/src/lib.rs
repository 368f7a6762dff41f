//! `rehab`: the command line of the rehab robot, a thin dispatcher over the crates.
//!
//! - `rehab compare [SESSION]`: HAIPC against HIPC on the simulated robot — the paper's Table 2,
//!   a second comparison against a pure torque-source patient, CSV and figures 5–11.
//! - `rehab sim [SESSION] --controller haipc|hipc`: one session.
//! - `rehab tune [TUNE]`: GA tuning of the PD gains (eq. 18).
//! - `rehab sweep [STUDY]`: where HAIPC pays, over grids of patient, task, noise, model error.
//! - `rehab launch [SESSION]`: the session through the process group over iceoryx2.
//! - `rehab serve [SESSIONS_DIR]`: the robot's session daemon, commanded from the clinic.
//! - `rehab clinic serve|watch`: the clinic dashboard (browser) or a terminal view.
//! - `rehab record recover|info FILE`, `rehab export FILE --csv`, `rehab replay FILE`: the
//!   session's MCAP recording — recover a crash's, export its ticks, replay its stages.
//! - `rehab bench loop|telemetry`: the loop's latency against null stages; the session over
//!   Zenoh.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

use clap::{Parser, Subcommand};

mod bench;
mod bench_clinic;
mod bench_history;
mod bench_teleop;
mod cli;
mod offline;
mod recording;
mod robot;
mod sweep;
mod tune;

use cli::{BenchCommand, ClinicCommand, RecordCommand};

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

#[derive(Subcommand)]
enum Command {
    /// HAIPC against HIPC on the simulated robot: table, CSV, plots.
    Compare(cli::CompareArgs),
    /// One session in-process with one controller.
    Sim(cli::SimArgs),
    /// Run a session through the robot PC's process group (plant, estimator, controller,
    /// supervisor over iceoryx2).
    Launch(cli::LaunchArgs),
    /// The robot's session daemon: online over Zenoh, runs the sessions clinicians start
    /// (`start`, `select_controller`, and pause/resume/stop while one runs).
    Serve(cli::ServeArgs),
    /// The clinic side: follow robots and sessions over Zenoh.
    Clinic {
        #[command(subcommand)]
        what: ClinicCommand,
    },
    /// The session's recording: recover a crash's, or show what it holds.
    Record {
        #[command(subcommand)]
        what: RecordCommand,
    },
    /// A recording's ticks as CSV (every field) and its summary as JSON.
    Export(cli::ExportArgs),
    /// One session as a self-contained HTML page: plots, the measures per movement, the
    /// events. FILE: a recording (.mcap), or a stored session's summary (summary.json, or the
    /// clinic's /api/sessions/<id> answer).
    Report(cli::ReportArgs),
    /// Replays a recording: each stage fed its recorded inputs must reproduce its recorded
    /// outputs bit for bit; the metrics recomputed; what-ifs through other controllers.
    Replay(cli::ReplayArgs),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Tune the PD gains with the genetic algorithm (eq. 18).
    Tune(cli::TuneArgs),
    /// Where HAIPC pays: both controllers over grids of patient, task, observer, adaptive-law,
    /// noise and model-error values; CSV, JSON and heat maps.
    Sweep(cli::SweepArgs),
}

/// The command line: parses the arguments, runs the subcommand, exits 2 on its error.
pub fn main() {
    rehab_ipc::stage::init_logging();
    let result = match Cli::parse().command {
        Command::Compare(a) => a.perturb.perturbation().and_then(|p| {
            offline::compare(
                &a.session,
                a.controllers_file.as_deref(),
                &a.controllers,
                a.out,
                a.no_plots,
                &p,
            )
        }),
        Command::Sim(a) => a.perturb.perturbation().and_then(|p| {
            offline::sim(
                &a.session,
                a.controllers_file.as_deref(),
                a.controller,
                a.out,
                &p,
                a.teleop_log.as_deref(),
            )
        }),
        Command::Sweep(a) => sweep::run(&a),
        Command::Tune(a) => tune::run(&a.tune, a.job.out, a.job.seed, a.job.threads),
        Command::Launch(a) => robot::launch(a),
        Command::Serve(a) => robot::serve(a),
        Command::Clinic {
            what: ClinicCommand::Serve(a),
        } => clinic_serve(a),
        Command::Clinic {
            what: ClinicCommand::HashPassword,
        } => hash_password(),
        Command::Clinic {
            what: ClinicCommand::Watch(a),
        } => rehab_clinic::watch::watch(&a.connect, &a.robot, a.seconds),
        Command::Record {
            what: RecordCommand::Recover { file },
        } => recording::recover(&file),
        Command::Record {
            what: RecordCommand::Info { file },
        } => recording::info(&file),
        Command::Export(a) => recording::export(&a),
        Command::Report(a) => report(&a),
        Command::Replay(a) => recording::replay(&a),
        Command::Bench {
            what: BenchCommand::Telemetry(a),
        } => bench::run_telemetry(&a),
        Command::Bench {
            what: BenchCommand::Loop(a),
        } => bench::run_loop(&a),
        Command::Bench {
            what: BenchCommand::Clinic(a),
        } => bench_clinic::run(&a),
        Command::Bench {
            what: BenchCommand::History(a),
        } => bench_history::run(&a),
        Command::Bench {
            what: BenchCommand::Teleop(a),
        } => bench_teleop::run(&a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}

/// `rehab clinic serve`: the config loaded and checked before anything opens.
fn clinic_serve(a: cli::ClinicServeArgs) -> anyhow::Result<()> {
    let mut clinic = rehab_clinic::config::ClinicConfig::load(&a.config)?;
    if let Some(d) = a.data_dir {
        clinic.data_dir = d;
    }
    let zc = rehab_clinic::watch::zenoh_config(a.zenoh_config.as_deref(), &a.connect, &a.listen)?;
    rehab_clinic::dashboard::serve(
        zc,
        rehab_clinic::dashboard::ServeOptions {
            clinic,
            http: a.http,
            seconds: a.seconds,
            development: a.dev,
        },
    )
}

/// `rehab clinic hash-password`: one line from standard input, its argon2 hash out.
fn hash_password() -> anyhow::Result<()> {
    let mut line = String::new();
    std::io::stdin().read_line(&mut line)?;
    let password = line.trim_end_matches(['\r', '\n']);
    if password.chars().count() < 12 {
        anyhow::bail!("the password must have at least 12 characters");
    }
    let hash = rehab_clinic::auth::hash_password(password).map_err(|e| anyhow::anyhow!(e))?;
    println!("{hash}");
    Ok(())
}

/// `rehab report FILE [--out PAGE.html]`.
fn report(a: &cli::ReportArgs) -> anyhow::Result<()> {
    let page = rehab_analysis::session_report::SessionReport::of_file(&a.file)?.html()?;
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| a.file.with_extension("html"));
    std::fs::write(&out, page)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", out.display()))?;
    println!("wrote {}", out.display());
    Ok(())
}
