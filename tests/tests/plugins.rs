//! Adding a controller (README, "Adding a controller"): the test build `rehab-plugged`
//! (`tests/plugged`) registers one controller, `test-only-pd`, in one place. Its command line,
//! its config, its session daemon's offer and its recordings know it, with no other edit;
//! the shipped `rehab` does not, and a shipped clinic commands it by the id the robot offers.

use std::process::{Command, Stdio};
use std::time::Duration;

use rehab_recording::read::RecordingFile;
use rehab_tests::*;

const ID: &str = "test-only-pd";

/// The test build's controllers file: the shipped one and the controller's section.
const SECTION: &str =
    "\n[plugins.test-only-pd]\n# Half the compliant PD's torque.\ntorque_share = 0.5\n";

/// case1 as `dir/case1.toml`, naming the test build's controller and a controllers file with
/// its section, beside `dir` (the other files the shipped ones).
fn case1_naming_the_test_controller(dir: &std::path::Path) -> std::path::PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let config = config_dir();
    let controllers = std::fs::read_to_string(config.join("controllers.toml")).unwrap();
    // Beside the sessions' directory: a daemon takes every *.toml in it for a session.
    let controllers_file = dir.with_file_name("controllers-plugged.toml");
    std::fs::write(&controllers_file, controllers + SECTION).unwrap();
    let text = std::fs::read_to_string(session("case1")).expect("case1.toml");
    let text = text
        .replace(
            "\"../controllers.toml\"",
            &format!("{:?}", controllers_file),
        )
        .replace("\"../", &format!("\"{}/", config.display()))
        .replace("controller = \"haipc\"", &format!("controller = \"{ID}\""));
    assert!(
        text.contains(ID) && text.contains("controllers-plugged.toml"),
        "case1.toml no longer names what the test replaces"
    );
    let path = dir.join("case1.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn sim(bin: &str, file: &std::path::Path, out: &OutDir) -> std::process::Output {
    let mut c = Command::new(release_bin(bin));
    c.arg("sim").arg(file).arg("--out").arg(&out.0);
    run(c)
}

#[test]
fn the_test_build_accepts_its_controller_everywhere_and_the_shipped_build_names_the_ids() {
    let help = |bin: &str| {
        let o = run({
            let mut c = Command::new(release_bin(bin));
            c.args(["sim", "--help"]);
            c
        });
        assert!(o.status.success(), "{}", stderr(&o));
        stdout(&o)
    };
    let plugged = help("rehab-plugged");
    assert!(
        plugged.contains(ID) && plugged.contains("a share of the compliant PD"),
        "{plugged}"
    );
    assert!(!help("rehab").contains(ID));

    // The config's accepted names and its section: a session naming it runs in the test build.
    let out = OutDir::new("plugin-sim");
    let file = case1_naming_the_test_controller(&out.0.join("sessions"));
    let o = sim("rehab-plugged", &file, &out);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    assert!(stdout(&o).contains("TEST on `case1`"), "{}", stdout(&o));
    assert!(out.0.join(format!("{ID}.csv")).exists());
    // The shipped build refuses the session, naming the file, the field and the ids it runs…
    let o = sim("rehab", &file, &out);
    let err = stderr(&o);
    assert!(!o.status.success());
    assert!(
        err.contains("case1.toml") && err.contains("controller") && err.contains("aan-wolbrecht"),
        "{err}"
    );
    assert!(err.contains(&format!("got \"{ID}\"")), "{err}");
    // …and, for a shipped controller, the section of one it does not run.
    let text = std::fs::read_to_string(&file).unwrap();
    let haipc = out.0.join("haipc.toml");
    std::fs::write(&haipc, text.replace(&format!("\"{ID}\""), "\"haipc\"")).unwrap();
    let o = sim("rehab", &haipc, &out);
    let err = stderr(&o);
    assert!(!o.status.success());
    assert!(
        err.contains("controllers-plugged.toml")
            && err.contains("plugins.test-only-pd")
            && err.contains("no controller of this build has this id"),
        "{err}"
    );
}

#[test]
fn the_test_builds_daemon_offers_its_controller_runs_it_and_records_its_states() {
    let _one_at_a_time = realtime_lock();
    let cfg = config_dir().join("zenoh/clinic-peer.json5");
    // The shipped clinic: it knows nothing of the test build's controller.
    let clinic = ClinicService::start(&[
        "--zenoh-config",
        cfg.to_str().expect("path"),
        "--listen",
        "tcp/127.0.0.1:0",
    ]);
    let robot = format!("cplug{}", std::process::id());
    let prefix = Prefix::new("plug");
    let out = OutDir::new("plug");
    let sessions = out.0.join("sessions");
    case1_naming_the_test_controller(&sessions);
    let mut args = vec!["--zenoh-listen".to_string(), "tcp/127.0.0.1:0".into()];
    args.extend(telemetry_args("3", &robot, &clinic.locators[0]));
    let daemon = serve_cmd("rehab-plugged", &sessions, &prefix, &out.0, &args);
    let daemon = KillOnDrop(Some(spawn(daemon)));
    let info = clinic.wait_for("the daemon online", Duration::from_secs(15), |c| {
        c.robot(&robot)
            .and_then(|r| (r["info"]["daemon"] == true).then(|| r["info"].clone()))
    });
    // The offer: the shipped controllers, then the build's own, with its named states.
    let offered: Vec<&str> = info["controllers"]
        .as_array()
        .unwrap_or_else(|| panic!("no controllers in {info}"))
        .iter()
        .filter_map(|c| c["id"].as_str())
        .collect();
    let mut expected: Vec<&str> = rehab_common::config::ControllerKind::all()
        .map(|k| k.id())
        .collect();
    expected.push(ID);
    assert_eq!(offered, expected, "{info}");
    let choice = &info["controllers"][expected.len() - 1];
    assert_eq!(choice["name"], "TEST", "{info}");
    assert_eq!(
        choice["state_names"],
        serde_json::json!(["e_rad", "e_dot_rad_per_s"])
    );

    // Chosen through the shipped clinic, by its id, it runs the next session.
    let body = format!(r#"{{"command":"select_controller","controller":"{ID}"}}"#);
    let (_, r) = clinic.command(&robot, &body);
    assert_eq!(r["accepted"], true, "{r}");
    assert_eq!(r["reason"], "TEST will run the next session", "{r}");
    clinic.wait_for("next_controller in the info", Duration::from_secs(3), |c| {
        c.robot(&robot)
            .filter(|r| r["info"]["next_controller"] == ID)
    });
    let start = r#"{"command":"start","session":"case1","duration_s":3}"#;
    let (_, r) = clinic.command(&robot, start);
    assert_eq!(r["accepted"], true, "{r}");
    let summary = clinic.wait_for("the session's summary", Duration::from_secs(30), |c| {
        let v = c.get(&format!("/api/robots/{robot}/view"));
        (v["summary"]["session"] == "case1").then(|| v["summary"].clone())
    });
    assert_eq!(summary["controller"], "TEST", "{summary}");
    kill(daemon.id() as i32, libc::SIGINT);
    let o = wait_output(daemon.take(), Duration::from_secs(10));
    assert!(o.status.success(), "{}", stderr(&o));

    // The recording names the controller and its states, and they are what the law computed.
    let text = std::fs::read_to_string(out.0.join("run1/summary.json")).expect("summary.json");
    let local: serde_json::Value = serde_json::from_str(&text).expect("summary.json parses");
    let file = RecordingFile::open(&recording_of(&local)).unwrap();
    // Each tick's command with the joint state it answered (parts: 1 joint state, 4 command).
    let mut commands = Vec::new();
    let contents = rehab_recording::export::ticks(&file, |parts, r| {
        if parts & 4 != 0 {
            assert!(
                parts & 1 != 0,
                "tick {}: a command without its joint state",
                r.command.tick
            );
            commands.push((r.command, r.joint_state.theta));
        }
        Ok(())
    })
    .unwrap();
    let meta = &contents.metadata["session"];
    assert_eq!(meta["controller_id"], ID);
    assert_eq!(meta["torque_command.d_hat"], "e_rad");
    assert_eq!(meta["torque_command.k_hat"], "e_dot_rad_per_s");
    // However the session ended (a stall of the machine may stop it early), what was
    // commanded was this law's.
    assert!(commands.len() >= 500, "{} commands", commands.len());
    let moving = commands.iter().filter(|(c, _)| c.d_hat != [0.0; 2]).count();
    assert!(
        moving * 2 > commands.len(),
        "{moving} of {}",
        commands.len()
    );
    for (c, th) in &commands {
        assert_eq!(
            c.d_hat,
            [c.theta_d[0] - th[0], c.theta_d[1] - th[1]],
            "tick {}",
            c.tick
        );
        assert_eq!(c.tau_i, c.tau_pd.map(|t| -0.5 * t), "tick {}", c.tick);
    }
}

/// The test build's controller drives the bench-top robot's CiA 402 path too: the plant
/// commands the simulated drives over the emulated bus, and the drive simulator the build
/// starts (`rehab-plugged-drive-sim`, named after it) loads the session that names the
/// controller. A session the machine stopped (its probes say so) is noted and run once more.
#[test]
fn the_test_builds_controller_runs_through_the_cia402_drives() {
    let _one_at_a_time = realtime_lock();
    let robot_pc = config_dir().join("robot_pc.cia402-sim.toml");
    for attempt in 1..=2 {
        let out = OutDir::new(&format!("plug-c4-{attempt}"));
        let file = case1_naming_the_test_controller(&out.0.join("sessions"));
        let prefix = Prefix::new(&format!("plc4{attempt}"));
        let mut c = Command::new(release_bin("rehab-plugged"));
        c.arg("launch")
            .arg(&file)
            .args(["--prefix", &prefix.0, "--robot-pc"])
            .arg(&robot_pc)
            .args([
                "--no-telemetry",
                "--mode",
                "lockstep",
                "--seconds",
                "2",
                "--out",
            ])
            .arg(&out.0)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null());
        let o = run(c);
        let s = out.summary();
        if !o.status.success() && attempt == 1 {
            if let Some(why) = unexpected_stop_explained(&s) {
                note_retry(
                    "the_test_builds_controller_runs_through_the_cia402_drives",
                    &why,
                );
                continue;
            }
        }
        assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
        assert_eq!(s["controller"], "TEST", "{s}");
        assert_eq!(s["final_state"], "finished", "{s}");
        assert!(
            s["drive_bus"].is_object(),
            "no drive simulator's account: {s}"
        );
        let file = RecordingFile::open(&recording_of(&s)).unwrap();
        let contents = file.walk(|_, _, _| Ok(())).unwrap();
        assert_eq!(contents.metadata["session"]["controller_id"], ID);
        return;
    }
}
