//! `rehab launch` and `rehab serve`: the robot PC's side.

use rehab_supervisor::{self as supervisor, LaunchOptions};

use crate::cli::{LaunchArgs, ServeArgs};

/// One session through the process group; exits with the session's code (README).
pub fn launch(a: LaunchArgs) -> anyhow::Result<()> {
    let opts = LaunchOptions {
        session: a.session,
        prefix: a.prefix,
        mode: a.mode.map(Into::into),
        out: a.out,
        duration_s: a.seconds,
        controller: a.controller,
        robot_id: a.robot_id,
        zenoh_config: a.zenoh.zenoh_config,
        zenoh_connect: a.zenoh.zenoh_connect,
        zenoh_listen: a.zenoh.zenoh_listen,
        no_telemetry: a.no_telemetry,
        no_record: a.no_record,
        no_stall_probes: a.no_stall_probes,
        null: a.null_stages,
        inject_fault: a.inject_fault,
        patient_id: a.patient_id,
        robot_pc: a.robot_pc,
        drive_sim_args: a.drive_sim_arg,
        teleop_log: a.teleop_log,
        ..Default::default()
    };
    let report = supervisor::launch(&opts)?;
    println!("{}", supervisor::launch_summary(&report));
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

pub fn serve(a: ServeArgs) -> anyhow::Result<()> {
    rehab_supervisor::daemon::serve(&rehab_supervisor::daemon::ServeOptions {
        sessions_dir: a.sessions,
        out: a.out,
        launch: LaunchOptions {
            prefix: a.prefix,
            mode: a.mode.map(Into::into),
            duration_s: a.seconds,
            robot_id: a.robot_id,
            zenoh_config: a.zenoh.zenoh_config,
            zenoh_connect: a.zenoh.zenoh_connect,
            zenoh_listen: a.zenoh.zenoh_listen,
            ..Default::default()
        },
    })
}
