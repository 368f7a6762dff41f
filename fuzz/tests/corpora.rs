//! Every committed corpus input (`fuzz/corpus/<target>/`, grown by cargo-fuzz) through its
//! target's body, on stable: a finding once fixed stays fixed.

use std::path::Path;

fn replay(target: &str, body: fn(&[u8])) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("corpus")
        .join(target);
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let path = entry.expect("a corpus entry").path();
        let data = std::fs::read(&path).expect("a corpus file");
        body(&data);
        n += 1;
    }
    assert!(n > 0, "{}: an empty corpus", dir.display());
}

#[test]
fn the_command_corpus_replays() {
    replay("command", rehab_fuzz::command);
}

#[test]
fn the_frame_corpus_replays() {
    replay("frame", rehab_fuzz::frame);
}

#[test]
fn the_session_corpus_replays() {
    replay("session", rehab_fuzz::session);
}

#[test]
fn the_can_master_corpus_replays() {
    replay("can_master", rehab_fuzz::can_master);
}
