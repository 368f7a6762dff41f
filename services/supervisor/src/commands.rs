//! How the robot answers a clinician's command, the same for the session daemon (between
//! sessions) and the supervisor (during one): decide by the table of `rehab_common::commands`,
//! count, log. The command comes parsed (the telemetry link parses it on Zenoh's thread, off
//! the watch loop). The caller carries the effect out and replies.

use rehab_common::commands::{decide, ClinicianCommand, CommandContext, Decision};
use tracing::{info, warn};

use crate::report::CommandCounts;

/// The decision on a parsed command (`text`: its payload, for the log); one that did not
/// parse is rejected with the reason.
pub fn judge(
    command: &Result<ClinicianCommand, String>,
    text: &str,
    ctx: &CommandContext,
    counts: &mut CommandCounts,
) -> Decision {
    let decision = match command {
        Err(e) => {
            counts.malformed += 1;
            warn!("rejected a malformed clinician command: {e}");
            Decision::reject(e.clone())
        }
        Ok(cmd) => decide(cmd, ctx),
    };
    counts.count(&decision);
    info!(
        "clinician command {text}: {} ({})",
        if decision.accepted() {
            "accepted"
        } else {
            "rejected"
        },
        decision.reason
    );
    decision
}

#[cfg(test)]
mod tests {
    use super::*;
    use rehab_common::session::SessionState;

    #[test]
    fn every_answer_is_counted_and_malformed_ones_twice_over() {
        let mut counts = CommandCounts::default();
        let ctx = CommandContext {
            running: Some(("case1", SessionState::Active)),
            offered: &[],
            daemon: false,
        };
        let mut judge = |payload: &[u8]| {
            let text = String::from_utf8_lossy(payload);
            judge(&ClinicianCommand::parse(payload), &text, &ctx, &mut counts)
        };
        assert!(judge(br#"{"command":"pause"}"#).accepted());
        assert!(!judge(br#"{"command":"resume"}"#).accepted());
        let d = judge(b"{not json");
        assert!(!d.accepted() && d.reason.contains("malformed"));
        assert_eq!(
            (counts.accepted, counts.rejected, counts.malformed),
            (1, 2, 1)
        );
    }
}
