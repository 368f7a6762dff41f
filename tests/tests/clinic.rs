//! The clinic service (`rehab clinic serve`) and the robot's session daemon (`rehab serve`):
//! real processes, real Zenoh sessions on loopback (random ports), the dashboard's HTTP API,
//! and the dashboard itself in a real headless Chromium driven through chromedriver.

use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use fantoccini::{Client, ClientBuilder, Locator};
use rehab_tests::*;

fn robot_id(tag: &str) -> String {
    format!("c{tag}{}", std::process::id())
}

/// Waits until the dashboard shows the robot online and its session live (100 samples in).
fn wait_until_live(clinic: &ClinicService, robot: &str) {
    clinic.wait_for(
        "the robot online on the dashboard",
        Duration::from_secs(15),
        |c| c.robot(robot).filter(|r| r["online"] == true),
    );
    clinic.wait_for("samples on the dashboard", Duration::from_secs(10), |c| {
        let v = c.get(&format!("/api/robots/{robot}/view"));
        (v["samples_received"].as_u64().unwrap_or(0) > 100).then_some(())
    });
}

/// The clinic service as a peer listening on a random loopback port.
fn clinic_peer() -> ClinicService {
    let cfg = config_dir().join("zenoh/clinic-peer.json5");
    ClinicService::start(&[
        "--zenoh-config",
        cfg.to_str().expect("path"),
        "--listen",
        "tcp/127.0.0.1:0",
    ])
}

#[test]
fn the_dashboard_sees_a_robot_appear_and_vanish_within_100_ms_of_a_sigkill() {
    let _one_at_a_time = realtime_lock();
    let clinic = clinic_peer();
    let robot = robot_id("a");
    let (prefix, out) = (Prefix::new("ca"), OutDir::new("ca"));
    let mut child = spawn(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &telemetry_args("20", &robot, &clinic.locators[0]),
    ));
    wait_until_live(&clinic, &robot);
    kill(child.id() as i32, libc::SIGKILL);
    let killed = Instant::now();
    clinic.wait_for(
        "the robot offline on the dashboard",
        Duration::from_secs(5),
        |c| c.robot(&robot).filter(|r| r["online"] == false),
    );
    let after = killed.elapsed();
    assert!(
        after <= Duration::from_millis(100),
        "offline on the dashboard {after:?} after the SIGKILL"
    );
    let _ = child.wait();
}

#[test]
fn the_daemon_starts_sessions_and_takes_the_next_controller_from_the_clinic() {
    let _one_at_a_time = realtime_lock();
    let clinic = clinic_peer();
    let robot = robot_id("b");
    let prefix = Prefix::new("cb");
    let out = OutDir::new("cb");
    let mut args = vec!["--zenoh-listen".to_string(), "tcp/127.0.0.1:0".into()];
    args.extend(telemetry_args("3", &robot, &clinic.locators[0]));
    let sessions = config_dir().join("session");
    let daemon = serve_cmd("rehab", &sessions, &prefix, &out.0, &args);
    let daemon = KillOnDrop(Some(spawn(daemon)));
    let info = clinic.wait_for(
        "the daemon online with its info",
        Duration::from_secs(15),
        |c| {
            c.robot(&robot).and_then(|r| {
                (r["online"] == true && r["info"]["daemon"] == true).then(|| r["info"].clone())
            })
        },
    );
    assert_eq!(info["state"], "idle");
    let offered: Vec<&str> = info["sessions"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|s| s.as_str())
        .collect();
    assert_eq!(offered, ["case1", "case2", "learning", "passive"], "{info}");

    // Idle: nothing to pause or stop; an unknown session is named; malformed is rejected.
    let (_, r) = clinic.command(&robot, r#"{"command":"pause"}"#);
    assert_eq!(
        (r["accepted"].as_bool(), r["reason"].as_str()),
        (Some(false), Some("no session is running (Idle)")),
        "{r}"
    );
    let (_, r) = clinic.command(&robot, r#"{"command":"start","session":"case9"}"#);
    assert_eq!(r["accepted"], false, "{r}");
    assert!(
        r["reason"].as_str().unwrap().contains(
            "unknown session `case9`; this robot offers: case1, case2, learning, passive"
        ),
        "{r}"
    );
    // Malformed: the clinic refuses it itself and never forwards it (the robot counts none).
    let (status, r) = clinic.command(&robot, r#"{"command":"start""#);
    assert_eq!(
        (status, &r["accepted"]),
        (400, &serde_json::json!(false)),
        "{r}"
    );
    assert!(r["reason"].as_str().unwrap().contains("malformed"), "{r}");

    // A form post (what another web page could send) is refused before it reaches the robot.
    let refused = ureq::post(format!("{}/api/robots/{robot}/cmd", clinic.http))
        .config()
        .http_status_as_error(false)
        .build()
        .header("content-type", "application/x-www-form-urlencoded")
        .header("cookie", clinic.cookie.as_deref().expect("logged in"))
        .send(r#"{"command":"start","session":"case1"}"#)
        .expect("POST");
    assert_eq!(refused.status().as_u16(), 415);

    // Choose HIPC, then start case2: it runs with HIPC. A session whose plant stop the robot's
    // probes blame on the machine is noted and run once more.
    let mut attempt = 1;
    let mut previous: Option<String> = None;
    let summary = loop {
        let summary = hipc_case2(&clinic, &robot, previous.as_deref());
        previous = summary["session_id"].as_str().map(String::from);
        let stall = unexpected_stop_explained(&summary);
        let Some(why) = stall.filter(|_| summary["final_state"] != "finished" && attempt < 2)
        else {
            break summary;
        };
        note_retry("the_daemon_starts_sessions", &why);
        attempt += 1;
        clinic.wait_for("idle again", Duration::from_secs(5), |c| {
            c.robot(&robot).filter(|r| r["info"]["state"] == "idle")
        });
    };
    assert_eq!(summary["session"], "case2", "{summary}");
    assert_eq!(summary["controller"], "HIPC", "{summary}");
    assert_eq!(summary["final_state"], "finished", "{summary}");
    assert_eq!(summary["telemetry"]["dropped_items"], 0, "{summary}");
    // Back to idle; the choice was for that one session.
    let info = clinic.wait_for("idle again", Duration::from_secs(5), |c| {
        c.robot(&robot)
            .and_then(|r| (r["info"]["state"] == "idle").then(|| r["info"].clone()))
    });
    assert!(info["next_controller"].is_null(), "{info}");
    assert!(
        info["last_outcome"].as_str().unwrap().contains("Finished"),
        "{info}"
    );
    // The robot offers every controller of the one list, for the dashboard's choices.
    let offered: Vec<&str> = info["controllers"]
        .as_array()
        .unwrap_or_else(|| panic!("no controllers in {info}"))
        .iter()
        .filter_map(|c| c["id"].as_str())
        .collect();
    assert_eq!(
        offered,
        rehab_common::config::ControllerKind::all()
            .map(|k| k.id())
            .collect::<Vec<_>>(),
        "{info}"
    );

    // The second session gets the file's controller (HAIPC in case1).
    let (_, r) = clinic.command(&robot, r#"{"command":"start","session":"case1"}"#);
    assert_eq!(r["accepted"], true, "{r}");
    let summary = clinic.wait_for("the second summary", Duration::from_secs(20), |c| {
        let v = c.get(&format!("/api/robots/{robot}/view"));
        (v["summary"]["session"] == "case1").then(|| v["summary"].clone())
    });
    assert_eq!(summary["controller"], "HAIPC", "{summary}");

    kill(daemon.id() as i32, libc::SIGINT);
    let o = wait_output(daemon.take(), Duration::from_secs(10));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("commands: 3 accepted, 2 rejected (0 malformed)"),
        "{}",
        stderr(&o)
    );
}

/// chromedriver on a free port, and a headless Chromium session through it.
struct Browser {
    rt: tokio::runtime::Runtime,
    client: Option<Client>,
    driver: Child,
    _profile: OutDir,
}

impl Browser {
    fn start() -> Browser {
        let port = free_port();
        let driver = Command::new("/usr/bin/chromedriver")
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver (scripts/test installs chromium-driver)");
        poll_until("chromedriver listens", Duration::from_secs(20), || {
            std::net::TcpStream::connect(("127.0.0.1", port)).ok()
        });
        // A profile of its own: two browsers on one profile directory, the second Chromium
        // exits at once (and a new OutDir would remove the first one's).
        static PROFILES: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = PROFILES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let profile = OutDir::new(&format!("chromium-profile-{n}"));
        let mut caps = serde_json::Map::new();
        caps.insert(
            "goog:chromeOptions".into(),
            serde_json::json!({
                "binary": "/usr/bin/chromium",
                "args": [
                    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    "--window-size=1400,1400", format!("--user-data-dir={}", profile.0.display()),
                ],
            }),
        );
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let client = rt
            .block_on(
                ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
                    .capabilities(caps)
                    .connect(&format!("http://127.0.0.1:{port}")),
            )
            .expect("a Chromium session through chromedriver");
        Browser {
            rt,
            client: Some(client),
            driver,
            _profile: profile,
        }
    }

    fn c(&self) -> &Client {
        self.client.as_ref().expect("client")
    }

    fn goto(&self, url: &str) {
        self.rt.block_on(self.c().goto(url)).expect("goto");
    }

    /// The first element matching `css`, if present now.
    fn attr(&self, css: &str, attr: &str) -> Option<String> {
        self.rt.block_on(async {
            let e = self.c().find(Locator::Css(css)).await.ok()?;
            e.attr(attr).await.ok().flatten()
        })
    }

    fn text(&self, css: &str) -> Option<String> {
        self.rt.block_on(async {
            self.c()
                .find(Locator::Css(css))
                .await
                .ok()?
                .text()
                .await
                .ok()
        })
    }

    /// Clicks the element in one script, as a user's click lands: the dashboard re-renders its
    /// robot list on every poll, so an element found in one WebDriver call may be replaced
    /// before a second call clicks it ("stale element reference").
    fn click(&self, css: &str) {
        let script = "const e = document.querySelector(arguments[0]); if (e) { e.click(); } return e !== null;";
        let found = self
            .rt
            .block_on(self.c().execute(script, vec![serde_json::json!(css)]))
            .unwrap_or_else(|e| panic!("click {css}: {e}"));
        assert_eq!(
            found,
            serde_json::json!(true),
            "click {css}: no such element"
        );
    }

    /// Logs in through the page's form (a no-op when this user is logged in already).
    fn login(&self, user: &str, password: &str) {
        if self
            .text("#who")
            .is_some_and(|w| w.starts_with(&format!("{user} ")))
        {
            return;
        }
        self.wait_for("the login form", Duration::from_secs(10), |b| {
            b.text("#login-submit").filter(|t| !t.is_empty())
        });
        let script = "document.getElementById('login-user').value = arguments[0]; \
                      document.getElementById('login-password').value = arguments[1]; \
                      document.getElementById('login-submit').click(); return true;";
        self.rt
            .block_on(self.c().execute(
                script,
                vec![serde_json::json!(user), serde_json::json!(password)],
            ))
            .expect("fill in the login form");
        let who = format!("{user} (");
        self.wait_for(
            &format!("logged in as {user}"),
            Duration::from_secs(10),
            |b| b.text("#who").filter(|w| w.starts_with(&who)),
        );
    }

    /// Runs a script in the page; returns its value.
    fn script(&self, js: &str) -> serde_json::Value {
        self.rt
            .block_on(self.c().execute(js, vec![]))
            .unwrap_or_else(|e| panic!("script {js}: {e}"))
    }

    fn wait_for<T>(
        &self,
        what: &str,
        timeout: Duration,
        mut f: impl FnMut(&Self) -> Option<T>,
    ) -> T {
        // Every 100 ms: each poll is a WebDriver round trip that costs the browser CPU.
        let what = format!("in the browser, {what}");
        poll_every(Duration::from_millis(100), &what, timeout, || f(self))
    }

    fn screenshot(&self, path: &std::path::Path) {
        if let Ok(png) = self.rt.block_on(self.c().screenshot()) {
            let _ = std::fs::write(path, png);
        }
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        if let Some(c) = self.client.take() {
            let _ = self.rt.block_on(c.close());
        }
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

#[test]
fn the_dashboard_in_headless_chromium_shows_the_robot_plots_live_and_its_stop_button_stops_the_session(
) {
    let _one_at_a_time = realtime_lock();
    let clinic = clinic_peer();
    let prefix = Prefix::new("cc");
    let browser = Browser::start();
    // The session must be live while the page is checked. On this VM a freeze longer than the
    // 20 ms hold time now and then ends a session protectively (as it must); an attempt whose
    // stop the robot's probes blame on the machine is noted and run again with a new robot,
    // once.
    let mut attempt = 1;
    let (_robot, child, out) = loop {
        let robot = robot_id(&format!("c{attempt}"));
        let out = OutDir::new(&format!("cc{attempt}"));
        let mut child = spawn(launch_cmd(
            &session("case1"),
            &prefix,
            &out,
            &telemetry_args("60", &robot, &clinic.locators[0]),
        ));
        match the_page_follows_the_live_session(&browser, &clinic, &robot, &mut child, &out) {
            Ok(()) => break (robot, child, out),
            Err(why) if attempt == 1 => {
                let o = child.wait_with_output().expect("output");
                let summary = out.summary();
                let Some(stall) = unexpected_stop_explained(&summary) else {
                    panic!("{why}: {summary}\n{}", stderr(&o));
                };
                note_retry(
                    "the_dashboard_in_headless_chromium",
                    &format!("{why}: {stall}"),
                );
                attempt += 1;
            }
            Err(why) => panic!("{why}"),
        }
    };

    // Stop, from the button: accepted, the session ends, the page shows it.
    browser.click("#cmd-stop");
    let result = browser.wait_for("the command's answer", Duration::from_secs(10), |b| {
        b.text("#cmd-result").filter(|t| t.starts_with("stop: "))
    });
    assert!(result.starts_with("stop: accepted"), "{result}");
    let o = wait_output(child, Duration::from_secs(15));
    assert!(
        o.status.success(),
        "the stopped session exits 0: {}",
        stderr(&o)
    );
    let summary = out.summary();
    assert_eq!(summary["final_state"], "finished", "{summary}");
    let reasons: Vec<&str> = summary["transitions"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|t| t["reason"]["reason"].as_str())
        .collect();
    assert!(reasons.contains(&"stop_commanded"), "{reasons:?}");
    let ticks = summary["timing"]["ticks"].as_u64().unwrap();
    assert!(ticks < 40_000, "the 60 s session ran on for {ticks} ticks");
    browser.wait_for("the state badge `finished`", Duration::from_secs(10), |b| {
        b.text("#state")
            .filter(|t| t == "finished" || t == "offline")
    });
}

/// The page shows the robot and its plots advance. Err: the session ended before (a freeze).
fn the_page_follows_the_live_session(
    browser: &Browser,
    clinic: &ClinicService,
    robot: &str,
    child: &mut Child,
    out: &OutDir,
) -> Result<(), String> {
    let mut live =
        |what: &str, b: &Browser, timeout: Duration, f: &dyn Fn(&Browser) -> Option<u64>| {
            let waiting = format!("in the browser, {what}");
            poll_every(Duration::from_millis(100), &waiting, timeout, || {
                match f(b) {
                    Some(v) => Some(Ok(v)),
                    None => match child.try_wait() {
                        Ok(Some(status)) => {
                            Some(Err(format!("{what}: the session ended first ({status})")))
                        }
                        _ => None,
                    },
                }
            })
        };
    browser.goto(&clinic.http);
    let title = browser.rt.block_on(browser.c().title()).expect("title");
    assert!(title.contains("Rehab clinic"), "{title}");
    browser.login("admin", &example_password("admin"));

    // The robot appears in the list, online; selecting it shows it.
    let item = format!(r#"li[data-robot="{robot}"].online button"#);
    live(
        "the robot in the list",
        browser,
        Duration::from_secs(20),
        &|b| b.text(&item).map(|_| 0),
    )?;
    browser.click(&item);
    live("the robot's title", browser, Duration::from_secs(5), &|b| {
        b.text("#robot-title").filter(|t| *t == robot).map(|_| 0)
    })?;
    live(
        "the state badge `active`",
        browser,
        Duration::from_secs(10),
        &|b| b.text("#state").filter(|t| t == "active").map(|_| 0),
    )?;

    // Every plot has points, and they keep coming.
    let last_tick = |b: &Browser, id: &str| -> Option<u64> {
        b.attr(&format!("#{id}"), "data-last-tick")?.parse().ok()
    };
    let first = live(
        "points on the angle plot",
        browser,
        Duration::from_secs(10),
        &|b| last_tick(b, "plot-theta1").filter(|&t| t > 0),
    )?;
    for id in [
        "plot-theta2",
        "plot-path",
        "plot-tau",
        "plot-tauh",
        "plot-adapt",
    ] {
        let n: u64 = browser
            .attr(&format!("#{id}"), "data-points")
            .and_then(|p| p.parse().ok())
            .unwrap_or(0);
        assert!(n > 0, "{id} has no points");
    }
    let later = live(
        "the plots to advance by 1 s of ticks",
        browser,
        Duration::from_secs(10),
        &|b| last_tick(b, "plot-theta1").filter(|&t| t >= first + 1000),
    )?;
    assert!(later > first);
    browser.screenshot(&out.0.join("dashboard.png"));
    Ok(())
}

/// A therapist guides the hand from the dashboard in real Chromium: the live link pushes the
/// view over a WebSocket (pushed: over 10 messages a second here; it sends 30), "Guide the hand"
/// takes the lease, and WebDriver pointer actions drag the target on the x–y plot and hold it
/// there for 2.5 s: the target streams (25 Hz) and the reference reaches it. The clinic is
/// then SIGKILLed mid-drag: the page shows "connection lost — robot holding" within 300 ms of
/// the link's silence, and the robot holds (stale), loses the lease and pauses — never a
/// protective stop.
#[test]
fn in_a_real_browser_a_therapist_drags_the_hand_and_a_killed_clinic_shows_the_banner_within_300_ms()
{
    use fantoccini::actions::{InputSource, MouseActions, PointerAction, MOUSE_BUTTON_LEFT};
    let _one_at_a_time = realtime_lock();
    let mut clinic = clinic_peer();
    let browser = Browser::start();
    let robot = robot_id("dr");
    let (prefix, out) = (Prefix::new("cdr"), OutDir::new("cdr"));
    let launched = spawn(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &telemetry_args("60", &robot, &clinic.locators[0]),
    ));
    browser.goto(&clinic.http);
    browser.login("admin", &example_password("admin"));
    let item = format!(r#"li[data-robot="{robot}"].online button"#);
    browser.wait_for("the robot in the list", Duration::from_secs(20), |b| {
        b.text(&item)
    });
    browser.click(&item);
    browser.wait_for("points on the path plot", Duration::from_secs(10), |b| {
        b.attr("#plot-path", "data-points")
            .and_then(|p| p.parse::<u64>().ok())
            .filter(|&n| n > 100)
    });
    let views = |b: &Browser| {
        b.script("return Number(document.body.dataset.views || 0);")
            .as_u64()
            .unwrap_or(0)
    };
    let (v0, t0) = (views(&browser), Instant::now());
    std::thread::sleep(Duration::from_secs(2));
    let rate = (views(&browser) - v0) as f64 / t0.elapsed().as_secs_f64();
    // Pushed, not polled (the fallback polls once a second); its 30 Hz is the benchmark's.
    assert!(
        rate >= 10.0,
        "the live link pushed {rate:.1} views a second"
    );

    browser.click("#teleop-guide");
    let granted = browser.wait_for("the lease", Duration::from_secs(5), |b| {
        b.text("#teleop-result")
            .filter(|t| t.contains("under lease") || t.contains("refused"))
    });
    assert!(granted.contains("under lease"), "{granted}");
    let canvas = browser
        .rt
        .block_on(browser.c().find(Locator::Css("#plot-path")))
        .expect("the path plot");
    let drag = MouseActions::new("therapist".into())
        .then(PointerAction::MoveToElement {
            element: canvas.clone(),
            duration: None,
            x: 0.0,
            y: 0.0,
        })
        .then(PointerAction::Down {
            button: MOUSE_BUTTON_LEFT,
        })
        .then(PointerAction::MoveBy {
            duration: Some(Duration::from_millis(300)),
            x: 30.0,
            y: -20.0,
        })
        .pause(Duration::from_millis(2500));
    browser
        .rt
        .block_on(browser.c().perform_actions(drag))
        .expect("the drag");
    let target = browser
        .attr("#plot-path", "data-target")
        .expect("a target sent");
    let sent: u64 = browser
        .attr("#plot-path", "data-sent")
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    // Re-sent while held, not once per pointer event (its 25 Hz rate is the benchmark's to
    // judge: a loaded machine throttles the page's timers).
    assert!(sent >= 10, "{sent} targets in 2.8 s of drag");
    // Still pressed: the clinic dies mid-drag.
    kill(clinic.child.id() as i32, libc::SIGKILL);
    let banner = browser.wait_for("the banner", Duration::from_secs(3), |b| {
        b.script("const e = document.getElementById('link-banner'); return e.hidden ? null : [e.textContent, e.dataset.silentMs];")
            .as_array()
            .cloned()
    });
    assert_eq!(banner[0], "connection lost — robot holding", "{banner:?}");
    let silent: f64 = banner[1]
        .as_str()
        .and_then(|s| s.parse().ok())
        .expect("the silence measured");
    assert!(
        silent <= 300.0,
        "the banner came after {silent} ms of silence"
    );
    let _ = clinic.child.wait();
    // The lease lapses (1 s) and pauses the session; end it.
    std::thread::sleep(Duration::from_millis(1500));
    kill(launched.id() as i32, libc::SIGINT);
    let _ = wait_output(launched, Duration::from_secs(20));

    let (tx, ty) = target
        .split_once(',')
        .map(|(x, y)| (x.parse::<f64>().unwrap(), y.parse::<f64>().unwrap()))
        .unwrap();
    let csv = out.ticks();
    let n = csv.rows.len();
    let nearest = csv.closest_reference(tx, ty);
    assert!(
        nearest < 0.002,
        "the reference came only within {nearest} m of the dragged target ({tx}, {ty})"
    );
    use rehab_common::teleop::TeleopState as S;
    let states: Vec<u64> = (0..n).map(|k| csv.u64(k, "teleop_state")).collect();
    for s in [S::Active, S::Holding, S::Lost] {
        assert!(states.contains(&(s as u64)), "never {s:?}");
    }
    assert!(
        (0..n).all(|k| csv.u64(k, "plant_mode") != 1),
        "no protective stop"
    );
    let summary = out.summary();
    let pauses = summary["transitions"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["reason"]["reason"] == "remote_guidance_lost")
        .count();
    assert_eq!(pauses, 1, "{}", summary["transitions"]);
}

/// Selects HIPC for the next session, starts case2, checks it runs and refuses another start,
/// and returns its summary from the dashboard.
fn hipc_case2(clinic: &ClinicService, robot: &str, previous: Option<&str>) -> serde_json::Value {
    let (_, r) = clinic.command(
        robot,
        r#"{"command":"select_controller","controller":"hipc"}"#,
    );
    assert_eq!(r["accepted"], true, "{r}");
    clinic.wait_for("next_controller in the info", Duration::from_secs(3), |c| {
        c.robot(robot)
            .filter(|r| r["info"]["next_controller"] == "hipc")
    });
    let (_, r) = clinic.command(robot, r#"{"command":"start","session":"case2"}"#);
    assert_eq!(r["accepted"], true, "{r}");
    let sid = clinic.wait_for(
        "the session on the dashboard",
        Duration::from_secs(15),
        |c| {
            let v = c.get(&format!("/api/robots/{robot}/view"));
            let sid = v["session_id"].as_str()?.to_string();
            let new = previous.is_none_or(|p| p != sid);
            (new && v["samples_received"].as_u64()? > 0).then_some(sid)
        },
    );
    assert!(sid.starts_with("case2-"), "{sid}");
    // While it runs another start is refused, naming the running session.
    let (_, r) = clinic.command(robot, r#"{"command":"start","session":"case1"}"#);
    assert_eq!(r["accepted"], false, "{r}");
    assert!(
        r["reason"].as_str().unwrap().contains("`case2` is running"),
        "{r}"
    );
    clinic.wait_for(
        "the summary on the dashboard",
        Duration::from_secs(20),
        |c| {
            let v = c.get(&format!("/api/robots/{robot}/view"));
            (v["summary"]["session_id"] == sid.as_str()).then(|| v["summary"].clone())
        },
    )
}

/// Decodes a CDR message by a ros2msg schema of flat fields (the types the recording uses):
/// (field name, its values as f64, or the string).
fn decode_by_schema(schema: &str, data: &[u8]) -> Vec<(String, Vec<f64>, String)> {
    assert_eq!(&data[..4], &[0, 1, 0, 0], "CDR little endian");
    let mut pos = 4usize;
    let take = |pos: &mut usize, n: usize| -> &[u8] {
        while !(*pos - 4).is_multiple_of(n.min(8)) {
            *pos += 1;
        }
        let s = &data[*pos..*pos + n];
        *pos += n;
        s
    };
    let mut out = Vec::new();
    for line in schema.lines().filter(|l| !l.trim().is_empty()) {
        let (ty, name) = line.split_once(' ').expect("`type name`");
        let (values, text) = match ty {
            "uint8" => (vec![take(&mut pos, 1)[0] as f64], String::new()),
            "uint16" => (
                vec![u16::from_le_bytes(take(&mut pos, 2).try_into().unwrap()) as f64],
                String::new(),
            ),
            "uint32" => (
                vec![u32::from_le_bytes(take(&mut pos, 4).try_into().unwrap()) as f64],
                String::new(),
            ),
            "uint64" => (
                vec![u64::from_le_bytes(take(&mut pos, 8).try_into().unwrap()) as f64],
                String::new(),
            ),
            "float64" => (
                vec![f64::from_le_bytes(take(&mut pos, 8).try_into().unwrap())],
                String::new(),
            ),
            "float64[2]" => (
                (0..2)
                    .map(|_| f64::from_le_bytes(take(&mut pos, 8).try_into().unwrap()))
                    .collect(),
                String::new(),
            ),
            "string" => {
                let n = u32::from_le_bytes(take(&mut pos, 4).try_into().unwrap()) as usize;
                let s = String::from_utf8(data[pos..pos + n - 1].to_vec()).unwrap();
                pos += n;
                (Vec::new(), s)
            }
            other => panic!("unexpected type {other}"),
        };
        out.push((name.to_string(), values, text));
    }
    assert!(data.len() - pos < 8, "the whole message was read");
    out
}

/// A clinic peer following a robot's live 20 s session, and the clinic's Foxglove URL (the
/// session is killed, and its files removed, when it is dropped).
struct LiveView {
    clinic: ClinicService,
    robot: String,
    url: String,
    _launched: KillOnDrop,
    _prefix: Prefix,
    _out: OutDir,
}

fn live_view(tag: &str) -> LiveView {
    let clinic = clinic_peer();
    let robot = robot_id(tag);
    let (prefix, out) = (
        Prefix::new(&format!("c{tag}")),
        OutDir::new(&format!("c{tag}")),
    );
    let launched = KillOnDrop(Some(spawn(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &telemetry_args("20", &robot, &clinic.locators[0]),
    ))));
    wait_until_live(&clinic, &robot);
    let url = format!("{}/foxglove", clinic.http.replace("http://", "ws://"));
    LiveView {
        clinic,
        robot,
        url,
        _launched: launched,
        _prefix: prefix,
        _out: out,
    }
}

#[test]
fn a_foxglove_client_follows_a_live_session_and_decodes_it_by_the_advertised_schema() {
    use tungstenite::client::IntoClientRequest;
    let _one_at_a_time = realtime_lock();
    let view = live_view("f");
    let (clinic, robot, url) = (&view.clinic, &view.robot, &view.url);
    let mut req = url.as_str().into_client_request().unwrap();
    req.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        "foxglove.websocket.v1".parse().unwrap(),
    );
    // Without a login the live view is refused; with the admin's cookie it opens.
    match tungstenite::connect(req.clone()) {
        Err(tungstenite::Error::Http(r)) => assert_eq!(r.status().as_u16(), 401),
        other => panic!("a Foxglove client without a login got {other:?}"),
    }
    req.headers_mut().insert(
        "Cookie",
        clinic
            .cookie
            .as_deref()
            .expect("logged in")
            .parse()
            .unwrap(),
    );
    let (mut ws, resp) = tungstenite::connect(req).expect("the Foxglove WebSocket");
    // The dashboard's link for Foxglove's own app: a one-time ticket, no cookie needed.
    let link = clinic.get("/api/foxglove");
    let url = link["url"].as_str().expect("a link").to_string();
    assert!(url.contains("/foxglove?ticket="), "{url}");
    let mut by_ticket = url.as_str().into_client_request().unwrap();
    by_ticket.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        "foxglove.websocket.v1".parse().unwrap(),
    );
    let (other, _) = tungstenite::connect(by_ticket.clone()).expect("the live view by ticket");
    drop(other);
    match tungstenite::connect(by_ticket) {
        Err(tungstenite::Error::Http(r)) => {
            assert_eq!(r.status().as_u16(), 401, "a ticket is good once")
        }
        other => panic!("a used ticket opened the live view: {other:?}"),
    }
    assert_eq!(
        resp.headers()["sec-websocket-protocol"],
        "foxglove.websocket.v1"
    );
    let ticks = follow_joint_state(&mut ws, robot, 200);
    // A live session's ticks, in order (the frames carry consecutive ticks).
    assert!(ticks.windows(2).all(|w| w[1] > w[0]), "{ticks:?}");
    assert!(ticks[0] > 0);
}

/// Foxglove's own client (`@foxglove/ws-protocol` on Node.js, `tests/node/foxglove_teleop.js`)
/// guides a live session's arm through the clinic by client publish: the server offers
/// `clientPublish` with json and cdr; targets on `/<robot>/clicked_point` in json bring the
/// reference to the point; a slow cdr jog under the ROS 1 name `geometry_msgs/Twist` is
/// relayed and warned about (5 Hz, under 20); a message that is not a PointStamped and a topic
/// the robot has not are refused with a status naming why; the clinic's lease names the
/// logged-in user, and is released when the client unadvertises.
#[test]
fn foxglove_s_own_client_guides_the_arm_by_client_publish_and_hears_every_refusal() {
    let _one_at_a_time = realtime_lock();
    let clinic = clinic_peer();
    let robot = robot_id("fp");
    let (prefix, out) = (Prefix::new("cfp"), OutDir::new("cfp"));
    let launched = spawn(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &telemetry_args("12", &robot, &clinic.locators[0]),
    ));
    wait_until_live(&clinic, &robot);
    let url = format!("{}/foxglove", clinic.http.replace("http://", "ws://"));
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("node/foxglove_teleop.js");
    let cookie = clinic.cookie.clone().expect("logged in");
    let (x, y) = (0.20, 0.27);
    let client = wait_output(
        spawn({
            let mut c = Command::new("node");
            c.arg(&script).args([&url, &cookie, &robot, "0.20", "0.27"]);
            c.stdout(Stdio::piped()).stderr(Stdio::piped());
            c
        }),
        Duration::from_secs(70),
    );
    assert!(client.status.success(), "node: {}", stderr(&client));
    let got: serde_json::Value =
        serde_json::from_str(stdout(&client).trim()).expect("the client's JSON");
    let o = wait_output(launched, Duration::from_secs(60));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        got["capabilities"]
            .as_array()
            .unwrap()
            .contains(&serde_json::json!("clientPublish")),
        "{got}"
    );
    assert_eq!(
        got["supportedEncodings"],
        serde_json::json!(["json", "cdr"])
    );
    let statuses = got["statuses"].as_array().unwrap();
    let said = |level: u64, words: &str| {
        statuses
            .iter()
            .any(|s| s["level"] == level && s["message"].as_str().unwrap_or("").contains(words))
    };
    assert!(said(0, "under lease"), "{got}");
    assert!(said(1, "5."), "the 5 Hz jog is warned: {got}");
    assert!(said(2, "`point.x`"), "{got}");
    assert!(said(2, "no_such_topic"), "{got}");
    // The robot's own refusal, relayed back to the client that sent it.
    assert!(
        said(2, "refused command") && said(2, "wrong_frame"),
        "{got}"
    );
    let summary = out.summary();
    let t = &summary["teleop"];
    let sent = got["sent"]["targets"].as_u64().unwrap() + got["sent"]["jogs"].as_u64().unwrap();
    // Every relayed command applied, and the two ends the unadvertises sent.
    assert_eq!(t["applied"].as_u64(), Some(sent + 2), "{t}");
    let refused: u64 = t["refused_by_reason"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(
        (refused, t["refused_by_reason"]["wrong_frame"].as_u64()),
        (1, Some(1)),
        "the robot refused the one target in another frame, nothing else: {t}"
    );
    assert!(
        t["latency"]["clinic_to_applied"]["n"].as_u64().unwrap() >= sent,
        "{t}"
    );
    let csv = out.ticks();
    let nearest = csv.closest_reference(x, y);
    assert!(
        nearest < 0.001,
        "the reference came only within {nearest} m of the target"
    );
    assert!(
        (0..csv.rows.len()).all(|k| csv.u64(k, "plant_mode") != 1),
        "no protective stop"
    );
}

/// Both names of the Foxglove protocol: a client offering only `foxglove.sdk.v1` (Foxglove's
/// SDK and bridge 3.x), and one offering only the deprecated `foxglove.websocket.v1`
/// (PlotJuggler), each get their name back and decode the live channels; one offering both
/// gets `foxglove.sdk.v1`; one offering neither is refused, naming both, before its login.
#[test]
fn foxglove_clients_of_either_protocol_name_decode_the_live_view_and_others_are_refused() {
    use tungstenite::client::IntoClientRequest;
    let _one_at_a_time = realtime_lock();
    let view = live_view("fx");
    let (clinic, robot, url) = (&view.clinic, &view.robot, &view.url);
    let request = |offer: &str| {
        let mut req = url.as_str().into_client_request().unwrap();
        req.headers_mut()
            .insert("Sec-WebSocket-Protocol", offer.parse().unwrap());
        let cookie = clinic.cookie.as_deref().expect("logged in");
        req.headers_mut().insert("Cookie", cookie.parse().unwrap());
        req
    };
    for (offer, chosen) in [
        ("foxglove.sdk.v1", "foxglove.sdk.v1"),
        ("foxglove.websocket.v1", "foxglove.websocket.v1"),
        ("foxglove.websocket.v1, foxglove.sdk.v1", "foxglove.sdk.v1"),
    ] {
        let (mut ws, resp) = tungstenite::connect(request(offer)).expect(offer);
        assert_eq!(resp.headers()["sec-websocket-protocol"], chosen, "{offer}");
        let ticks = follow_joint_state(&mut ws, robot, 50);
        assert!(ticks.windows(2).all(|w| w[1] > w[0]), "{offer}: {ticks:?}");
    }
    match tungstenite::connect(request("foxglove.sdk.v2")) {
        Err(tungstenite::Error::Http(r)) => {
            assert_eq!(r.status().as_u16(), 400);
            let body = String::from_utf8_lossy(r.body().as_deref().unwrap_or_default()).to_string();
            assert!(
                body.contains("foxglove.sdk.v1") && body.contains("foxglove.websocket.v1"),
                "{body}"
            );
        }
        other => panic!("a client of neither name got {other:?}"),
    }
}

type FoxgloveSocket =
    tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<std::net::TcpStream>>;

/// A Foxglove client's view of a live robot: serverInfo, the robot's `joint_state` channel
/// advertised with its ros2msg schema, subscribed, and `n` messages decoded by that schema;
/// their ticks.
fn follow_joint_state(ws: &mut FoxgloveSocket, robot: &str, n: usize) -> Vec<u64> {
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    }
    let mut read = || ws.read().expect("a message within 5 s");
    let hello: serde_json::Value = match read() {
        tungstenite::Message::Text(t) => serde_json::from_str(t.as_str()).unwrap(),
        m => panic!("expected serverInfo, got {m:?}"),
    };
    assert_eq!(hello["op"], "serverInfo");
    // The robot's channels are advertised (at once, or as its next frame comes).
    let topic = format!("/{robot}/joint_state");
    let mut channel = None;
    let start = Instant::now();
    while channel.is_none() {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "no {topic} advertised"
        );
        if let tungstenite::Message::Text(t) = read() {
            let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
            if v["op"] == "advertise" {
                channel = v["channels"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .find(|c| c["topic"] == topic)
                    .cloned();
            }
        }
    }
    let channel = channel.unwrap();
    assert_eq!(channel["encoding"], "cdr");
    assert_eq!(channel["schemaEncoding"], "ros2msg");
    assert_eq!(channel["schemaName"], "rehab_msgs/msg/JointState");
    let schema = channel["schema"].as_str().unwrap().to_string();
    let subscribe = serde_json::json!({
        "op": "subscribe",
        "subscriptions": [{"id": 7, "channelId": channel["id"]}],
    });
    ws.send(tungstenite::Message::Text(subscribe.to_string().into()))
        .unwrap();
    let mut ticks = Vec::new();
    while ticks.len() < n {
        match ws.read().expect("a message within 5 s") {
            tungstenite::Message::Binary(b) => {
                assert_eq!(b[0], 0x01, "message data");
                assert_eq!(u32::from_le_bytes(b[1..5].try_into().unwrap()), 7);
                let fields = decode_by_schema(&schema, &b[13..]);
                let get = |n: &str| fields.iter().find(|f| f.0 == n).unwrap().1.clone();
                let theta = get("theta");
                assert!(
                    theta.iter().all(|x| x.is_finite() && x.abs() < 4.0),
                    "{fields:?}"
                );
                ticks.push(get("tick")[0] as u64);
            }
            tungstenite::Message::Text(_) => {} // more advertisements
            m => panic!("unexpected {m:?}"),
        }
    }
    ticks
}

/// A session daemon for `robot` in lockstep (a session is over in about a second), connected
/// to the clinic.
fn lockstep_daemon(robot: &str, prefix: &Prefix, out: &OutDir, connect: &str) -> KillOnDrop {
    let mut args: Vec<String> = ["--zenoh-listen", "tcp/127.0.0.1:0", "--mode", "lockstep"]
        .map(String::from)
        .to_vec();
    args.extend(telemetry_args("3", robot, connect));
    let sessions = config_dir().join("session");
    KillOnDrop(Some(spawn(serve_cmd(
        "rehab", &sessions, prefix, &out.0, &args,
    ))))
}

/// The browser's answer line to its last command, once it has one for `command`.
fn command_answer(browser: &Browser, command: &str) -> String {
    let prefix = format!("{command}: ");
    browser.wait_for("the command's answer", Duration::from_secs(10), |b| {
        b.text("#cmd-result").filter(|t| t.starts_with(&prefix))
    })
}

#[test]
fn in_a_real_browser_users_log_in_roles_and_robot_access_hold_and_the_patient_page_shows_the_sessions_run(
) {
    let (visible, hidden) = (robot_id("va"), robot_id("hi"));
    let patient = format!("P-{}", std::process::id());
    let cfg_dir = OutDir::new("ch-config");
    let config = clinic_config_with_users(
        &cfg_dir,
        &[
            ("thera", "therapist", &[visible.as_str()]),
            ("watcher", "viewer", &[visible.as_str()]),
            ("boss", "admin", &["*"]),
        ],
        "",
    );
    let data = std::sync::Arc::new(OutDir::new("ch-data"));
    let mut clinic = ClinicService::peer(&config, &data);
    assert_eq!(clinic.login("boss", &test_password("boss")), 200);
    let (pa, pb) = (Prefix::new("cva"), Prefix::new("cvb"));
    let (oa, ob) = (OutDir::new("cva"), OutDir::new("cvb"));
    let _a = lockstep_daemon(&visible, &pa, &oa, &clinic.locators[0]);
    let _b = lockstep_daemon(&hidden, &pb, &ob, &clinic.locators[0]);
    for r in [&visible, &hidden] {
        clinic.wait_for(
            "both robots online (the admin sees all)",
            Duration::from_secs(15),
            |c| {
                c.robot(r)
                    .filter(|v| v["online"] == true && v["info"]["daemon"] == true)
            },
        );
    }
    let boss = clinic.cookie.clone();
    let boss_cookie = boss.clone();

    // The viewer: sees only its robot; its Start is rejected; the other robot's API is a 403.
    let browser = Browser::start();
    browser.goto(&clinic.http);
    browser.login("watcher", &test_password("watcher"));
    let item = format!(r#"li[data-robot="{visible}"].online button"#);
    browser.wait_for(
        "the viewer's robot in the list",
        Duration::from_secs(10),
        |b| b.text(&item),
    );
    let listed = browser.script(
        "return [...document.querySelectorAll('li[data-robot]')].map(e => e.dataset.robot);",
    );
    assert_eq!(
        listed,
        serde_json::json!([visible]),
        "the viewer sees only its robot"
    );
    assert_eq!(clinic.login("watcher", &test_password("watcher")), 200);
    let (status, body) = clinic.get_status(&format!("/api/robots/{hidden}/view"), &[]);
    assert_eq!(status, 403, "{body}");
    let (status, _) = clinic.command(&hidden, r#"{"command":"stop"}"#);
    assert_eq!(status, 403);
    browser.click(&item);
    browser.wait_for("the robot's title", Duration::from_secs(5), |b| {
        b.text("#robot-title").filter(|t| *t == visible)
    });
    browser.script(&format!(
        "document.getElementById('plan-patient').value = '{patient}'; return 0;"
    ));
    browser.click("#cmd-start");
    let answer = command_answer(&browser, "start");
    assert!(
        answer.starts_with("start: rejected") && answer.contains("may not"),
        "{answer}"
    );

    // The therapist: two sessions for the patient, one with the plan's HIPC.
    browser.click("#logout");
    browser.login("thera", &test_password("thera"));
    browser.wait_for("the therapist's robot", Duration::from_secs(10), |b| {
        b.text(&item)
    });
    browser.click(&item);
    clinic.cookie = boss;
    // The controller choices are the robot's (its info), not the page's.
    let ids = rehab_common::config::ControllerKind::all()
        .map(|k| k.id())
        .collect::<Vec<_>>()
        .join(",");
    browser.wait_for("the robot's controllers in the page", Duration::from_secs(10), |b| {
        let got = b.script(
            "return Array.from(document.getElementById('controller-select').options).map(o => o.value).join(',');",
        );
        (got.as_str() == Some(ids.as_str())).then_some(())
    });
    // A session the machine stopped (the robot's own summary says so: a stall, or the
    // hypervisor's steal) is noted and run again, three times at most; it stays in the
    // history, counted below.
    let mut retries = 0;
    let plan = [("", "HAIPC"), ("hipc", "HIPC")];
    let mut next = 0;
    while next < plan.len() {
        let (controller, _) = plan[next];
        let stored = next + 1 + retries;
        browser.script(&format!(
            "document.getElementById('plan-patient').value = '{patient}'; \
             document.getElementById('plan-duration').value = '12'; \
             document.getElementById('plan-controller').value = '{controller}'; \
             document.getElementById('cmd-result').textContent = ''; return 0;"
        ));
        browser.click("#cmd-start");
        let answer = command_answer(&browser, "start");
        assert!(
            answer.starts_with("start: accepted") && answer.contains(&patient),
            "{answer}"
        );
        let newest = clinic.wait_for(
            "the session in the patient's history",
            Duration::from_secs(30),
            |c| {
                let list = c.get(&format!("/api/patients/{patient}/sessions"));
                let list = list.as_array()?;
                (list.len() == stored).then(|| list[stored - 1].clone())
            },
        );
        if newest["outcome"] != "finished" && retries < 3 {
            let id = newest["session_id"].as_str().unwrap_or_default();
            let summary = &clinic.get(&format!("/api/sessions/{id}"))["summary"];
            // Only for the robot's probes catching the machine in the window before the stop
            // (not for steal over the whole session), or, these daemons running lockstep, the
            // kernel's account of a stage starved for half the hold time before it.
            if let Some(why) = stopped_by_the_machine(summary) {
                note_retry(
                    "the_patient_page_in_headless_chromium",
                    &format!("{}: {why}", newest["outcome"]),
                );
                retries += 1;
                continue;
            }
        }
        next += 1;
    }
    // The live view names the last session's controller and its states as its registry
    // entry does (HIPC: its fixed D_i and K_i).
    browser.wait_for(
        "the controller's states named",
        Duration::from_secs(10),
        |b| {
            let caption = b.text("#adapt-caption")?;
            (caption.contains("(HIPC)") && caption.contains("D_i")).then_some(())
        },
    );
    let sessions = clinic.get(&format!("/api/patients/{patient}/sessions"));
    let all = sessions.as_array().unwrap();
    assert_eq!(all.len(), plan.len() + retries, "{sessions}");
    let finished: Vec<&serde_json::Value> =
        all.iter().filter(|s| s["outcome"] == "finished").collect();
    let controllers: Vec<&str> = finished
        .iter()
        .map(|s| s["controller"].as_str().unwrap())
        .collect();
    assert_eq!(
        controllers,
        ["HAIPC", "HIPC"],
        "{sessions}\nthe last summary: {}",
        all.last()
            .and_then(|s| s["session_id"].as_str())
            .map(|id| clinic.get(&format!("/api/sessions/{id}"))["summary"].clone())
            .unwrap_or_default()
    );
    for s in finished {
        assert_eq!(
            (s["robot_id"].as_str(), s["source"].as_str()),
            (Some(visible.as_str()), Some("live"))
        );
        assert_eq!(s["plan"]["duration_s"], 12.0, "{s}");
        assert!(
            s["measures"]["repetitions"].as_u64() >= Some(1),
            "a 12 s session has a 10 s lap: {s}"
        );
        assert!(
            s["measures"]["session"]["sparc"]
                .as_f64()
                .is_some_and(|x| x < 0.0),
            "{s}"
        );
    }

    // The patient page: both sessions, with their measures and trends.
    browser.goto(&format!("{}/#patient/{patient}", clinic.http));
    browser.wait_for(
        "both sessions on the patient page",
        Duration::from_secs(10),
        |b| {
            b.attr("#patient-sessions", "data-sessions")
                .filter(|n| *n == (plan.len() + retries).to_string())
        },
    );
    let sparc = browser.script("return [...document.querySelectorAll('tr.stored-session')].map(tr => tr.children[7].textContent);");
    let sparc: Vec<f64> = sparc
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap().parse().expect("a SPARC figure"))
        .collect();
    assert!(sparc.iter().all(|x| *x < 0.0 && *x > -10.0), "{sparc:?}");
    assert_eq!(
        browser.attr("#trend-sparc", "data-points"),
        Some((plan.len() + retries).to_string())
    );
    browser.screenshot(&data.0.join("patient-page.png"));

    // The audit: who sent what, and the answer.
    let audit = clinic.get("/api/audit/commands");
    let starts: Vec<(String, bool, String)> = audit
        .as_array()
        .unwrap()
        .iter()
        .filter(|a| a["command"]["command"] == "start")
        .map(|a| {
            (
                a["user"].as_str().unwrap().to_string(),
                a["accepted"].as_bool().unwrap(),
                a["answer"]["reason"].as_str().unwrap_or("").to_string(),
            )
        })
        .collect();
    let therapist_starts = plan.len() + retries;
    assert_eq!(starts.len(), therapist_starts + 1, "{audit}");
    assert_eq!(
        (
            starts[therapist_starts].0.as_str(),
            starts[therapist_starts].1
        ),
        ("watcher", false),
        "oldest last: {starts:?}"
    );
    assert!(
        starts[..therapist_starts]
            .iter()
            .all(|(u, ok, why)| u == "thera" && *ok && why.contains(&patient)),
        "{starts:?}"
    );
    assert_eq!(clinic.login("watcher", &test_password("watcher")), 200);
    assert_eq!(
        clinic.get_status("/api/audit/commands", &[]).0,
        403,
        "the audit is for admins"
    );

    // The same service under a name it does not answer to (a DNS-rebinding page): refused,
    // and what that page posts to the real name reaches no login (its Origin is foreign, and
    // it cannot send JSON without a preflight the service never grants).
    let port = clinic.http.rsplit(':').next().unwrap().to_string();
    browser.goto(&format!("http://localhost:{port}/"));
    let body = browser.text("body").unwrap_or_default();
    assert!(
        body.contains("is not a name of this clinic service"),
        "{body}"
    );
    clinic.cookie = boss_cookie;
    let logins_before = clinic.get("/api/audit/logins").as_array().unwrap().len();
    let posted = browser.rt.block_on(browser.c().execute_async(
        &format!(
            "const done = arguments[arguments.length - 1]; \
             fetch('http://127.0.0.1:{port}/api/login', {{method: 'POST', mode: 'no-cors', body: JSON.stringify({{user: 'boss', password: 'boss-pw-for-tests'}})}}) \
               .then(() => done('sent'), (e) => done('failed: ' + e));"
        ),
        vec![],
    ));
    assert!(posted.is_ok(), "{posted:?}");
    let logins_after = clinic.get("/api/audit/logins").as_array().unwrap().len();
    assert_eq!(
        logins_after, logins_before,
        "the foreign page's post reached no login"
    );
}

#[test]
fn two_clinic_routers_joined_carry_robots_on_each_to_one_dashboard_that_sees_and_commands_all() {
    let _one_at_a_time = realtime_lock();
    let plain = config_dir().join("zenoh/clinic-router-plain.json5");
    let plain = plain.to_str().unwrap();
    let a = ClinicService::start(&["--zenoh-config", plain, "--listen", "tcp/127.0.0.1:0"]);
    let b = ClinicService::start(&[
        "--zenoh-config",
        plain,
        "--listen",
        "tcp/127.0.0.1:0",
        "--connect",
        &a.locators[0],
    ]);
    let (r1, r2) = (robot_id("ra"), robot_id("rb"));
    let (p1, p2) = (Prefix::new("cra"), Prefix::new("crb"));
    let (o1, o2) = (OutDir::new("cra"), OutDir::new("crb"));
    // Robot 1 on router A, robot 2 on router B.
    let _s1 = KillOnDrop(Some(spawn(launch_cmd(
        &session("case1"),
        &p1,
        &o1,
        &telemetry_args("20", &r1, &a.locators[0]),
    ))));
    let _s2 = KillOnDrop(Some(spawn(launch_cmd(
        &session("case1"),
        &p2,
        &o2,
        &telemetry_args("20", &r2, &b.locators[0]),
    ))));
    // Router A's dashboard follows both, and so does B's.
    for clinic in [&a, &b] {
        for r in [&r1, &r2] {
            wait_until_live(clinic, r);
        }
    }
    // A command from A's dashboard reaches the robot behind B, and its answer comes back.
    let (status, answer) = a.command(&r2, r#"{"command":"pause"}"#);
    assert_eq!(
        (status, &answer["accepted"]),
        (200, &serde_json::json!(true)),
        "{answer}"
    );
    let (_, answer) = a.command(&r2, r#"{"command":"resume"}"#);
    assert_eq!(answer["accepted"], true, "{answer}");
    // Frames keep coming from both on A, without gaps.
    let before = a.get(&format!("/api/robots/{r2}/view"))["samples_received"]
        .as_u64()
        .unwrap();
    a.wait_for(
        "robot 2's samples advancing on A",
        Duration::from_secs(5),
        |c| {
            let v = c.get(&format!("/api/robots/{r2}/view"));
            (v["samples_received"].as_u64().unwrap_or(0) > before + 500).then_some(())
        },
    );
    for r in [&r1, &r2] {
        let v = a.get(&format!("/api/robots/{r}/view"));
        assert_eq!(v["frames_missing"], 0, "{r}: {}", v["frames_missing"]);
    }
}

/// A page of the attacker's own on `127.0.0.1:<another port>`: same name as the clinic, so
/// same-site, and the browser sends the clinic's SameSite=Strict cookie with its requests. It
/// opens the live view and posts a logout to the clinic; `window.seen` tells what happened.
fn serve_attacker_page(clinic_port: &str) -> u16 {
    use std::io::{Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let page = format!(
        "<!doctype html><title>attacker</title><script>\
         window.seen = [];\
         const ws = new WebSocket('ws://127.0.0.1:{clinic_port}/foxglove', 'foxglove.websocket.v1');\
         ws.onopen = () => seen.push('open'); ws.onmessage = () => seen.push('message');\
         ws.onerror = () => seen.push('error'); ws.onclose = () => seen.push('closed');\
         fetch('http://127.0.0.1:{clinic_port}/api/logout', {{method: 'POST', mode: 'no-cors',\
           credentials: 'include', headers: {{'content-type': 'application/x-www-form-urlencoded'}},\
           body: 'a=b'}}).then(() => seen.push('posted'), () => seen.push('post failed'));\
         </script>"
    );
    std::thread::spawn(move || {
        for mut s in listener.incoming().map_while(Result::ok).take(20) {
            let mut buf = [0u8; 4096];
            let _ = s.read(&mut buf);
            let _ = write!(
                s,
                "HTTP/1.1 200 OK\r\ncontent-type: text/html\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{page}",
                page.len()
            );
        }
    });
    port
}

#[test]
fn in_a_real_browser_a_page_on_another_port_gets_no_live_view_and_cannot_log_the_user_out() {
    let dir = OutDir::new("cw");
    let config = clinic_config_with_users(&dir, &[("thera", "therapist", &["*"])], "");
    let data = std::sync::Arc::new(OutDir::new("cw-data"));
    let clinic = ClinicService::peer(&config, &data);
    let port = clinic.http.rsplit(':').next().unwrap().to_string();
    let attacker = serve_attacker_page(&port);
    let browser = Browser::start();
    browser.goto(&format!("{}/", clinic.http));
    browser.login("thera", &test_password("thera"));
    // The control: the clinic's own page opens the live view with the same cookie.
    let own = browser.rt.block_on(browser.c().execute_async(
        &format!(
            "const done = arguments[arguments.length - 1]; \
             const ws = new WebSocket('ws://127.0.0.1:{port}/foxglove', 'foxglove.websocket.v1'); \
             ws.onopen = () => {{ ws.close(); done('open'); }}; ws.onerror = () => done('error');"
        ),
        vec![],
    ));
    assert_eq!(
        own.unwrap(),
        serde_json::json!("open"),
        "the clinic's own page"
    );
    browser.goto(&format!("http://127.0.0.1:{attacker}/"));
    let seen = browser.wait_for(
        "the attacker page's socket refused and its post answered",
        Duration::from_secs(15),
        |b| {
            let seen = b.script("return window.seen || [];");
            let has = |w: &str| seen.as_array().is_some_and(|a| a.iter().any(|x| x == w));
            (has("closed") && (has("posted") || has("post failed"))).then_some(seen)
        },
    );
    let list = seen.as_array().unwrap();
    assert!(
        !list.iter().any(|x| x == "open" || x == "message"),
        "the attacker page: {seen}"
    );
    // Back on the clinic, the user is still logged in; the dashboard's own logout works.
    browser.goto(&format!("{}/", clinic.http));
    browser.wait_for("still logged in", Duration::from_secs(10), |b| {
        b.text("#who").filter(|w| w.starts_with("thera ("))
    });
    let me = |b: &Browser| {
        b.rt.block_on(b.c().execute_async(
            "const done = arguments[arguments.length - 1]; \
             fetch('/api/me').then((r) => done(r.status), (e) => done('failed: ' + e));",
            vec![],
        ))
        .unwrap()
    };
    assert_eq!(me(&browser), serde_json::json!(200));
    browser.click("#logout");
    browser.wait_for(
        "logged out by the page's own button",
        Duration::from_secs(10),
        |b| (me(b) == serde_json::json!(401)).then_some(()),
    );
}

/// Two clinic services, each on its own router, the routers joined, one PostgreSQL behind
/// both: a patient's sessions on a robot behind each router are stored once each, in one
/// history, and both dashboards show both on the patient's page in a real browser.
#[test]
fn two_sites_on_joined_routers_and_one_postgres_show_a_patients_sessions_once_on_both_dashboards() {
    let _one_at_a_time = realtime_lock();
    let pg = rehab_tests::postgres::PgServer::start("sites");
    let dir = OutDir::new("pg-sites");
    let extra = format!("database_url = {:?}", pg.url());
    let config = clinic_config_with_users(&dir, &[("ana", "therapist", &["*"])], &extra);
    let plain = config_dir().join("zenoh/clinic-router-plain.json5");
    let plain = plain.to_str().unwrap();
    let router = ["--zenoh-config", plain, "--listen", "tcp/127.0.0.1:0"];
    let a = ClinicService::spawn(&config, &Arc::new(OutDir::new("pg-site-a")), &router);
    let b = ClinicService::spawn(
        &config,
        &Arc::new(OutDir::new("pg-site-b")),
        &[&router[..], &["--connect", &a.locators[0]]].concat(),
    );
    let patient = format!("P-sites{}", std::process::id());
    let (r1, r2) = (robot_id("sa"), robot_id("sb"));
    let robots = [(&r1, &a, "psa"), (&r2, &b, "psb")].map(|(robot, site, tag)| {
        let (prefix, out) = (Prefix::new(tag), OutDir::new(tag));
        let mut args = telemetry_args("3", robot, &site.locators[0]);
        args.extend(["--patient-id".into(), patient.clone()]);
        let child = spawn(launch_cmd(&session("case1"), &prefix, &out, &args));
        (KillOnDrop(Some(child)), prefix, out)
    });
    for (child, _, _) in robots {
        let o = wait_output(child.take(), Duration::from_secs(60));
        assert!(o.status.success(), "{}", stderr(&o));
    }
    for mut site in [a, b] {
        assert_eq!(site.login("ana", &test_password("ana")), 200);
        let sessions = site.wait_for("both sessions", Duration::from_secs(20), |c| {
            let s = c.get(&format!("/api/patients/{patient}/sessions"));
            (s.as_array().map(Vec::len) == Some(2)).then_some(s)
        });
        let mut robots: Vec<&str> = sessions
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["robot_id"].as_str().unwrap())
            .collect();
        robots.sort();
        let mut want = [r1.as_str(), r2.as_str()];
        want.sort();
        assert_eq!(robots, want, "one session of each robot");
        let browser = Browser::start();
        browser.goto(&site.http);
        browser.login("ana", &test_password("ana"));
        browser.goto(&format!("{}/#patient/{patient}", site.http));
        browser.wait_for(
            "both sessions on the patient page",
            Duration::from_secs(10),
            |b| {
                b.attr("#patient-sessions", "data-sessions")
                    .filter(|n| n == "2")
            },
        );
        assert_eq!(
            browser.script("return document.getElementById('history-status').hidden;"),
            true,
            "the history answers: no warning on the page"
        );
    }
    assert_eq!(
        pg.psql(&format!(
            "SELECT count(*) FROM sessions WHERE patient_id = '{patient}'"
        )),
        "2",
        "each session stored once, though both services stored both"
    );
}

/// `scripts/demo` (README, "Try it: guide the hand from a browser"): one command starts the
/// simulated robot's session daemon and the clinic on loopback and prints the URL and the demo
/// therapist's login. That login works, sees the robot, starts a session and takes the lease
/// through the dashboard's API — named as the logged-in therapist though the body claimed an
/// admin — and Ctrl-C stops both, freeing the dashboard's port.
#[test]
fn the_demo_script_starts_the_robot_and_the_clinic_and_its_therapist_takes_the_lease() {
    use std::io::BufRead;
    let _one_at_a_time = realtime_lock();
    let (http_port, zenoh_port) = (free_port(), free_port());
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut c = Command::new(root.join("scripts/demo"));
    c.args([
        "--http",
        &format!("127.0.0.1:{http_port}"),
        "--zenoh",
        &format!("tcp/127.0.0.1:{zenoh_port}"),
        "--seconds",
        "60",
    ])
    .stdout(Stdio::piped())
    .stderr(Stdio::piped());
    let mut demo = spawn(c);
    let out = std::io::BufReader::new(demo.stdout.take().unwrap());
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in out.lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let open = poll_until("the demo's URL", Duration::from_secs(30), || {
        rx.try_recv().ok().filter(|l| l.contains("open http://"))
    });
    let http = format!("http://127.0.0.1:{http_port}");
    assert!(open.contains(&format!("{http}/")), "{open}");
    assert!(open.contains("therapist / therapist-example"), "{open}");
    let login = ureq::post(format!("{http}/api/login"))
        .header("content-type", "application/json")
        .send(r#"{"user":"therapist","password":"therapist-example"}"#)
        .expect("the demo therapist logs in");
    let cookie = login.headers()["set-cookie"]
        .to_str()
        .unwrap()
        .split(';')
        .next()
        .unwrap()
        .to_string();
    let get = |path: &str| -> serde_json::Value {
        ureq::get(format!("{http}{path}"))
            .header("cookie", &cookie)
            .call()
            .unwrap()
            .body_mut()
            .read_json()
            .unwrap()
    };
    let post = |robot: &str, body: &str| -> serde_json::Value {
        ureq::post(format!("{http}/api/robots/{robot}/cmd"))
            .header("cookie", &cookie)
            .header("content-type", "application/json")
            .send(body)
            .unwrap()
            .body_mut()
            .read_json()
            .unwrap()
    };
    let robot = poll_until("the demo robot online", Duration::from_secs(30), || {
        let list = get("/api/robots");
        let r = list
            .as_array()?
            .iter()
            .find(|r| r["online"] == true && r["info"]["daemon"] == true)?;
        r["robot_id"].as_str().map(String::from)
    });
    let r = post(&robot, r#"{"command":"start","session":"case1"}"#);
    assert_eq!(r["accepted"], true, "{r}");
    let r = poll_until("the lease", Duration::from_secs(10), || {
        let r = post(
            &robot,
            r#"{"command":"teleop_acquire","operator":"root","role":"admin","force":true}"#,
        );
        (r["accepted"] == true).then_some(r)
    });
    let reason = r["reason"].as_str().unwrap_or("");
    assert!(
        reason.contains("granted to therapist (therapist"),
        "the login, not the body: {r}"
    );
    kill(demo.id() as i32, libc::SIGINT);
    let o = wait_output(demo, Duration::from_secs(20));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        std::net::TcpStream::connect(("127.0.0.1", http_port)).is_err(),
        "the clinic stopped with the demo"
    );
}
