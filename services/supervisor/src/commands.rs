//! How the robot answers a clinician's command, the same for the session daemon (between
//! sessions) and the supervisor (during one): parse, decide by the table of
//! `rehab_common::commands`, count, log. The caller carries the effect out and replies.

use rehab_common::commands::{decide, ClinicianCommand, CommandContext, Decision};
use tracing::{info, warn};

use crate::report::CommandCounts;

/// The decision on a command's payload; a malformed one is rejected with the reason.
pub fn judge(payload: &[u8], ctx: &CommandContext, counts: &mut CommandCounts) -> Decision {
    let decision = match ClinicianCommand::parse(payload) {
        Err(e) => {
            counts.malformed += 1;
            warn!("rejected a malformed clinician command: {e}");
            Decision::reject(e)
        }
        Ok(cmd) => decide(&cmd, ctx),
    };
    counts.count(&decision);
    info!(
        "clinician command {}: {} ({})",
        String::from_utf8_lossy(payload),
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
        assert!(judge(br#"{"command":"pause"}"#, &ctx, &mut counts).accepted());
        assert!(!judge(br#"{"command":"resume"}"#, &ctx, &mut counts).accepted());
        let d = judge(b"{not json", &ctx, &mut counts);
        assert!(!d.accepted() && d.reason.contains("malformed"));
        assert_eq!(
            (counts.accepted, counts.rejected, counts.malformed),
            (1, 2, 1)
        );
    }
}
