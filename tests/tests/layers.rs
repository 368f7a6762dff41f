//! The layers hold: no module cycle in any crate of the workspace (`scripts/module-cycles`, the
//! strongly-connected-components check `scripts/lint` runs), and the check itself finds a cycle
//! where there is one — through grouped `use` trees and `super::` — and none where only a test
//! module, a comment or a string names a module above.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Runs the check on the given crate directories (none: the whole workspace).
fn module_cycles(dirs: &[&Path]) -> (bool, String) {
    let out = Command::new("python3")
        .arg(repo().join("scripts/module-cycles"))
        .args(dirs)
        .output()
        .expect("python3 runs scripts/module-cycles");
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

/// A crate of the given files under a fresh directory.
fn fixture(name: &str, files: &[(&str, &str)]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rehab-layers-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    for (path, text) in files {
        let p = dir.join("src").join(path);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, text).unwrap();
    }
    dir
}

#[test]
fn no_crate_of_the_workspace_has_a_module_cycle() {
    let (ok, text) = module_cycles(&[]);
    assert!(ok, "scripts/module-cycles found a cycle:\n{text}");
    assert!(text.contains("none in"), "{text}");
}

#[test]
fn a_cycle_through_a_use_tree_and_super_is_found_and_named() {
    let dir = fixture(
        "cycle",
        &[
            ("lib.rs", "pub mod low;\npub mod high;\n"),
            ("low/mod.rs", "pub mod leaf;\n"),
            // low::leaf reaches up to high through super:: and a grouped use tree.
            (
                "low/leaf.rs",
                "use super::super::{high::{Top, other}};\npub struct Leaf(pub Top);\n",
            ),
            (
                "high.rs",
                "pub struct Top;\npub fn other() {}\npub fn f(_: crate::low::leaf::Leaf) {}\n",
            ),
        ],
    );
    let (ok, text) = module_cycles(&[&dir]);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(!ok, "a cycle must fail the check:\n{text}");
    assert!(text.contains("2 files"), "{text}");
    assert!(
        text.contains("low/leaf.rs -> ") && text.contains("high.rs -> "),
        "{text}"
    );
    assert!(
        text.contains("high::Top"),
        "the arrow names what it takes:\n{text}"
    );
}

#[test]
fn a_test_module_a_comment_or_a_string_makes_no_arrow() {
    let dir = fixture(
        "clean",
        &[
            ("lib.rs", "pub mod low;\npub mod high;\n"),
            (
                "low.rs",
                "//! Used by [`crate::high`].\n\
                 pub const NAME: &str = \"crate::high::Top\";\n\
                 pub struct Leaf;\n\
                 #[cfg(test)]\nmod tests {\n    use crate::high::Top;\n    #[test]\n    fn t() { let _ = Top; }\n}\n",
            ),
            ("high.rs", "use crate::low::Leaf;\npub struct Top(pub Leaf);\n"),
        ],
    );
    let (ok, text) = module_cycles(&[&dir]);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(ok, "no cycle here:\n{text}");
}

/// The workspace crates in a package's normal (non-dev) dependency tree.
fn workspace_deps(package: &str) -> Vec<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "tree",
            "--offline",
            "-e",
            "normal",
            "--prefix",
            "none",
            "-p",
            package,
        ])
        .arg("--manifest-path")
        .arg(repo().join("Cargo.toml"))
        .output()
        .expect("cargo tree runs");
    assert!(
        out.status.success(),
        "cargo tree -p {package}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut deps: Vec<String> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .filter(|name| name.starts_with("rehab") && *name != package)
        .map(String::from)
        .collect();
    deps.sort();
    deps.dedup();
    deps
}

/// Cargo refuses an arrow back up: the wire crate is at the bottom, and the clinic's side —
/// the clinic, the telemetry and the recording it reads — compiles the wire crate alone of the
/// control core (no dynamics, no lanes, no FFT, no random distributions).
#[test]
fn the_wire_crate_is_the_bottom_and_the_clinic_compiles_it_alone_of_the_core() {
    assert_eq!(workspace_deps("rehab-wire"), Vec::<String>::new());
    for (package, expected) in [
        ("rehab-recording", vec!["rehab-wire"]),
        ("rehab-telemetry", vec!["rehab-recording", "rehab-wire"]),
        (
            "rehab-clinic",
            vec!["rehab-recording", "rehab-telemetry", "rehab-wire"],
        ),
    ] {
        assert_eq!(workspace_deps(package), expected, "{package}'s tree");
    }
    let common = workspace_deps("rehab-common");
    assert_eq!(common, vec!["rehab-wire"], "the core above the wire");
}
