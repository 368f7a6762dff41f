//! The command line's arguments, one `Args` struct per subcommand; the Zenoh flags a robot
//! takes are declared once ([`RobotZenohArgs`]).

use std::path::PathBuf;

use clap::{Args, Subcommand, ValueEnum};
use rehab_common::config::{ControllerKind, LoopMode};

/// `--controller`: any id of [`ControllerKind::all`], the list shown in `--help`.
fn controller_parser() -> impl clap::builder::TypedValueParser<Value = ControllerKind> {
    use clap::builder::TypedValueParser as _;
    clap::builder::PossibleValuesParser::new(
        ControllerKind::all().map(|k| clap::builder::PossibleValue::new(k.id()).help(k.summary())),
    )
    .try_map(|id| id.parse::<ControllerKind>())
}

#[derive(Clone, Copy, ValueEnum)]
pub enum ModeArg {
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
pub enum ClinicCommand {
    /// The clinic service: follows every robot it may see and serves the browser dashboard.
    Serve(ClinicServeArgs),
    /// Follows a robot's sessions in the terminal: robots online, frames (with gap detection),
    /// events, running metrics, the summary.
    Watch(WatchArgs),
    /// Prints the argon2 hash of the password read from standard input (one line), for a
    /// user's `password_argon2` in the clinic's users file.
    HashPassword,
}

#[derive(Subcommand)]
pub enum RecordCommand {
    /// Recovers a recording a crash left (`NAME.mcap.part`) into `NAME.mcap`, up to its last
    /// complete chunk.
    Recover { file: PathBuf },
    /// What a recording holds: channels, messages, ticks, the session and its summary.
    Info { file: PathBuf },
}

#[derive(Args)]
pub struct ReportArgs {
    /// A recording (.mcap) or a stored session's summary (JSON).
    pub file: PathBuf,
    /// The page (default: FILE with the extension .html).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Args)]
pub struct ExportArgs {
    /// The recording (`.mcap`, or a crash's `.mcap.part`: read up to its last chunk).
    pub file: PathBuf,
    /// Write every tick, every field, here (`ticks.csv`).
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Write the recorded summary (`summary.json`) here.
    #[arg(long)]
    pub summary: Option<PathBuf>,
}

#[derive(Args)]
pub struct ReplayArgs {
    /// The recording.
    pub file: PathBuf,
    /// What-if: the recorded estimates through this controller too (repeatable).
    #[arg(long, value_parser = controller_parser())]
    pub controller: Vec<ControllerKind>,
    /// What-if: the recorded estimates through the recorded controller with these gains
    /// (e.g. the tuning's output).
    #[arg(long)]
    pub controllers_file: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Subcommand)]
pub enum BenchCommand {
    /// The session over Zenoh: end-to-end latency supervisor → clinic, frames and samples per
    /// second, loss, and the loop's latency with N clinic subscribers against none.
    Telemetry(TelemetryBenchArgs),
    /// The loop's sensor-to-command latency in real time, against null stages (the floor).
    Loop(LoopBenchArgs),
    /// Many robots per clinic: N robots' telemetry at the real rate into one clinic service;
    /// its end-to-end latency, loss, CPU and memory for each N.
    Clinic(ClinicBenchArgs),
    /// The clinic's history on each backend: sessions stored per second, and a patient
    /// page's p50/p99 with many sessions stored (SQLite, and PostgreSQL with --database-url).
    History(HistoryBenchArgs),
    /// Remote guidance: operator → applied tick on loopback (native key) against a bare Zenoh
    /// put → subscriber, and the loop's timing with the operator against none.
    Teleop(TeleopBenchArgs),
}

#[derive(Args)]
pub struct TeleopBenchArgs {
    #[arg(long, default_value = "config/session/case1.toml")]
    pub session: PathBuf,
    /// Each run's length, s.
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    /// The operator's command rate, Hz.
    #[arg(long, default_value_t = 50.0)]
    pub rate_hz: f64,
}

#[derive(Args)]
pub struct HistoryBenchArgs {
    /// An empty PostgreSQL database to measure beside SQLite (`postgres://…`).
    #[arg(long)]
    pub database_url: Option<String>,
    #[arg(long, default_value_t = 10_000)]
    pub sessions: usize,
    #[arg(long, default_value_t = 100)]
    pub patients: usize,
    #[arg(long, default_value_t = 2_000)]
    pub queries: usize,
}

#[derive(Args)]
pub struct ClinicServeArgs {
    /// Zenoh configuration (JSON5): a client of the clinic's router (with its
    /// credentials), or `mode: "router"` to be the router. Default: a client of
    /// --connect.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Zenoh endpoint of the robot or router (repeatable; default tcp/127.0.0.1:7447
    /// without --zenoh-config).
    #[arg(long)]
    pub connect: Vec<String>,
    /// Replaces the Zenoh listen endpoints (a router's), e.g. tls/127.0.0.1:0.
    #[arg(long)]
    pub listen: Vec<String>,
    /// The dashboard's HTTP address (port 0: any free port; the address is printed).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub http: std::net::SocketAddr,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// The clinic's config: accounts, names it answers to, data directory.
    #[arg(long, default_value = "config/clinic/clinic.toml")]
    pub config: PathBuf,
    /// Replaces the config's data directory (the history database lives there).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// Development mode: allows the committed example accounts, on a loopback --http only.
    #[arg(long)]
    pub dev: bool,
}

#[derive(Args)]
pub struct WatchArgs {
    /// Zenoh endpoint of the robot or the clinic's router (repeatable).
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    pub connect: Vec<String>,
    /// Robot id, or `*` for every robot.
    #[arg(long, default_value = "*")]
    pub robot: String,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    pub seconds: Option<f64>,
}

#[derive(Args)]
pub struct TelemetryBenchArgs {
    #[arg(long, default_value = "config/session/case1.toml")]
    pub session: PathBuf,
    #[arg(long, default_value_t = 1000.0)]
    pub rate: f64,
    #[arg(long, default_value_t = 30.0)]
    pub seconds: f64,
    #[arg(long, default_value_t = 10)]
    pub subscribers: usize,
    #[arg(long)]
    pub prefix: Option<String>,
    /// The loaded run also publishes to ROS 2 over rmw_zenoh (robot_pc's `[ros2]` at its
    /// defaults): everything on against everything off.
    #[arg(long)]
    pub ros2: bool,
}

#[derive(Args)]
pub struct ClinicBenchArgs {
    /// The robot counts, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,5,10,20,50")]
    pub robots: Vec<usize>,
    /// Seconds measured per N (after a 2 s warm-up).
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
}

#[derive(Args)]
pub struct LoopBenchArgs {
    #[arg(long, default_value = "config/session/case1.toml")]
    pub session: PathBuf,
    /// Loop rate, Hz.
    #[arg(long, default_value_t = 1000.0)]
    pub rate: f64,
    #[arg(long, default_value_t = 60.0)]
    pub seconds: f64,
    /// CPU for all three stages (the cheap path on a 2-vCPU machine); -1: no pinning.
    #[arg(long, default_value_t = 1, allow_negative_numbers = true)]
    pub cpu: i64,
    /// SCHED_FIFO priority of the estimator and controller; 0: default scheduler.
    #[arg(long, default_value_t = 80)]
    pub rt_priority: u8,
    /// SCHED_FIFO priority of the plant (above the other stages).
    #[arg(long, default_value_t = 90)]
    pub plant_rt_priority: u8,
    /// The plant sleeps until this long before each deadline, then spins (robot_pc's
    /// deadline_spin_s): CPU for a wake-up independent of the timer's lateness.
    #[arg(long, default_value_t = 0.0)]
    pub deadline_spin_us: f64,
    /// Rounds of bare timer, floor and product, interleaved, each `--seconds` long: the
    /// machine's noise, which changes by the minute, then falls on all three alike, and the
    /// missed ticks are also pooled over the rounds.
    #[arg(long, default_value_t = 1)]
    pub rounds: u32,
    #[arg(long)]
    pub prefix: Option<String>,
}

#[derive(Args)]
pub struct CompareArgs {
    /// Session file.
    #[arg(default_value = "config/session/case1.toml")]
    pub session: PathBuf,
    /// The controllers to compare, comma-separated, in the table's order.
    #[arg(long, value_delimiter = ',', default_value = "haipc,hipc", value_parser = controller_parser())]
    pub controllers: Vec<ControllerKind>,
    /// Output directory (default: out/<session name>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Skip the PNG figures.
    #[arg(long)]
    pub no_plots: bool,
    /// Use this controllers file instead of the session's (e.g. `rehab tune`'s output).
    #[arg(long)]
    pub controllers_file: Option<PathBuf>,
    #[command(flatten)]
    pub perturb: PerturbationArgs,
}

#[derive(Args)]
pub struct SimArgs {
    #[arg(default_value = "config/session/case1.toml")]
    pub session: PathBuf,
    /// Overrides the session file's controller.
    #[arg(long, value_parser = controller_parser())]
    pub controller: Option<ControllerKind>,
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Use this controllers file instead of the session's.
    #[arg(long)]
    pub controllers_file: Option<PathBuf>,
    #[command(flatten)]
    pub perturb: PerturbationArgs,
    /// A remote operator's command log (JSON lines, `rehab_common::teleop::log`) guiding the
    /// session; the same log in `rehab launch --mode lockstep` gives the same ticks.
    #[arg(long)]
    pub teleop_log: Option<PathBuf>,
}

#[derive(Args)]
pub struct LaunchArgs {
    #[arg(default_value = "config/session/case1.toml")]
    pub session: PathBuf,
    /// iceoryx2 service prefix (default: the robot_pc file's); two groups need two prefixes.
    #[arg(long)]
    pub prefix: Option<String>,
    #[arg(long, value_enum)]
    pub mode: Option<ModeArg>,
    /// Output directory (default: out/launch-<session>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Overrides the session's duration.
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Overrides the session's controller.
    #[arg(long, value_parser = controller_parser())]
    pub controller: Option<ControllerKind>,
    /// Overrides the robot id (the Zenoh key space rehab/<robot>/…).
    #[arg(long)]
    pub robot_id: Option<String>,
    #[command(flatten)]
    pub zenoh: RobotZenohArgs,
    /// Publish nothing over Zenoh.
    #[arg(long)]
    pub no_telemetry: bool,
    /// Do not record the session (no MCAP file, no ticks.csv): for benchmarks against the
    /// recorder's cost only.
    #[arg(long)]
    pub no_record: bool,
    /// Run without the machine's stall probes (SCHED_FIFO 99 on every CPU): for benchmarks
    /// against their cost only; the report then has no `machine_stalls`.
    #[arg(long)]
    pub no_stall_probes: bool,
    /// Stages that do no work: the transport's and the platform's floor, to read a session's
    /// timing against (as `rehab bench loop` does).
    #[arg(long)]
    pub null_stages: bool,
    /// Fault tests only: STAGE=KIND[:FIELD]@TICK makes that stage misbehave from the tick on
    /// (`rehab_common::faults`). Recorded in the report.
    #[arg(long, hide = true)]
    pub inject_fault: Option<String>,
    /// The pseudonymous patient the session is for (1–32 of A-Za-z0-9_-): in its summary,
    /// recording and telemetry.
    #[arg(long)]
    pub patient_id: Option<String>,
    /// Lockstep only: a remote operator's command log replayed into the controller, each
    /// input before the tick it names (bit-identical to `rehab sim --teleop-log`).
    #[arg(long)]
    pub teleop_log: Option<PathBuf>,
    /// Replaces the session's robot_pc file: the same session through another driver, e.g.
    /// `config/robot_pc.cia402-sim.toml` (the bench-top robot: CiA 402 drives, simulated).
    #[arg(long)]
    pub robot_pc: Option<PathBuf>,
    /// Fault tests only: an argument for the drive simulator (`--drive-fault=…`,
    /// `--bus-fault=…`; repeatable).
    #[arg(long, hide = true, allow_hyphen_values = true)]
    pub drive_sim_arg: Vec<String>,
}

#[derive(Args)]
pub struct ServeArgs {
    /// Directory of the session configs the robot offers (every *.toml, validated now).
    #[arg(default_value = "config/session")]
    pub sessions: PathBuf,
    #[arg(long)]
    pub prefix: Option<String>,
    #[arg(long, value_enum)]
    pub mode: Option<ModeArg>,
    /// Output root (each session in run<N>/).
    #[arg(long, default_value = "out/serve")]
    pub out: PathBuf,
    /// Overrides every session's duration.
    #[arg(long)]
    pub seconds: Option<f64>,
    #[arg(long)]
    pub robot_id: Option<String>,
    #[command(flatten)]
    pub zenoh: RobotZenohArgs,
}

#[derive(Args)]
pub struct TuneArgs {
    #[arg(default_value = "config/tune/default.toml")]
    pub tune: PathBuf,
    /// --out defaults to out/tune.
    #[command(flatten)]
    pub job: JobArgs,
}

/// What a seeded, parallel offline job (`rehab tune`, `rehab sweep`) lets the command line
/// override.
#[derive(Args)]
pub struct JobArgs {
    /// Output directory.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Override the file's seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override the file's thread count (0: every core).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// How a robot reaches the clinic over Zenoh (`rehab launch`, `rehab serve`).
#[derive(Args)]
pub struct RobotZenohArgs {
    /// Replaces the robot_pc file's Zenoh configuration (JSON5), e.g. a client of the
    /// clinic's router over TLS with this robot's credentials.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Zenoh endpoint to connect to, e.g. the clinic's router (repeatable).
    #[arg(long)]
    pub zenoh_connect: Vec<String>,
    /// Replaces the Zenoh listen endpoints (repeatable), e.g. tcp/127.0.0.1:0.
    #[arg(long)]
    pub zenoh_listen: Vec<String>,
}

/// Noise on the measured angles and a model mismatch (`rehab sim`, `rehab compare`).
#[derive(Args, Clone, Copy)]
pub struct PerturbationArgs {
    /// Standard deviation of Gaussian noise on the measured joint angles, rad.
    #[arg(long, default_value_t = 0.0)]
    pub angle_noise_rad: f64,
    /// Fractional error of every mass and inertia in the controller's and observer's model
    /// (0.1: modelled 10 % heavier than the plant).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub model_error: f64,
    /// Seed of the angle noise.
    #[arg(long, default_value_t = 0)]
    pub noise_seed: u64,
}

impl PerturbationArgs {
    /// The perturbation, checked.
    pub fn perturbation(&self) -> anyhow::Result<rehab_common::sim::Perturbation> {
        if !(self.angle_noise_rad.is_finite() && (0.0..=0.1).contains(&self.angle_noise_rad)) {
            anyhow::bail!(
                "--angle-noise-rad must be in [0, 0.1] rad, got {}",
                self.angle_noise_rad
            );
        }
        if !(self.model_error.is_finite() && (-0.9..=2.0).contains(&self.model_error)) {
            anyhow::bail!(
                "--model-error must be in [-0.9, 2], got {}",
                self.model_error
            );
        }
        Ok(rehab_common::sim::Perturbation {
            angle_noise_rad: self.angle_noise_rad,
            model_error: self.model_error,
            seed: self.noise_seed,
        })
    }
}

#[derive(Args)]
pub struct SweepArgs {
    /// The study file.
    #[arg(default_value = "config/sweep/default.toml")]
    pub study: PathBuf,
    /// The controllers each point runs, comma-separated (default: the study file's).
    #[arg(long, value_delimiter = ',', value_parser = controller_parser())]
    pub controllers: Option<Vec<ControllerKind>>,
    /// --out defaults to out/sweep.
    #[command(flatten)]
    pub job: JobArgs,
    /// Skip the heat maps.
    #[arg(long)]
    pub no_plots: bool,
}
