//! The record as ticks: the three samples of each tick joined (the first of each kind per
//! tick, as the supervisor records them), in tick order, streaming over a bounded window —
//! the source of `ticks.csv` and of the metrics recomputed from a file.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use rehab_wire::samples::{TickRecord, TickRow};

use crate::read::{Contents, Recorded, RecordingFile};

/// Ticks this far behind the newest JointState are complete or never will be.
const WINDOW_TICKS: u64 = 8192;

/// Joins a recording's samples into ticks: `on_tick(parts, record)` for every tick from 0 to
/// the last JointState's, in order (`parts`: 1 joint state, 2 estimate, 4 command; a tick
/// nothing arrived for has parts 0).
pub fn ticks(
    file: &RecordingFile,
    mut on_tick: impl FnMut(u8, &TickRecord) -> anyhow::Result<()>,
) -> anyhow::Result<Contents> {
    let mut pending: BTreeMap<u64, (u8, TickRecord)> = BTreeMap::new();
    let mut next = 0u64;
    let mut newest_js: Option<u64> = None;
    let mut emit_before = |limit: u64,
                           pending: &mut BTreeMap<u64, (u8, TickRecord)>,
                           next: &mut u64|
     -> anyhow::Result<()> {
        while *next < limit {
            let (parts, r) = pending.remove(next).unwrap_or_default();
            on_tick(parts, &r)?;
            *next += 1;
        }
        Ok(())
    };
    let contents = file.walk(|m, _, _| {
        let (tick, bit) = match m {
            Recorded::JointState(j) => (j.tick, 1),
            Recorded::Estimate(e) => (e.tick, 2),
            Recorded::Command(c) => (c.tick, 4),
            _ => return Ok(()),
        };
        if tick < next {
            return Ok(()); // a sample for a tick already written out (late or repeated)
        }
        let slot = pending.entry(tick).or_default();
        if slot.0 & bit == 0 {
            slot.0 |= bit;
            match m {
                Recorded::JointState(j) => slot.1.joint_state = *j,
                Recorded::Estimate(e) => slot.1.estimate = *e,
                Recorded::Command(c) => slot.1.command = *c,
                _ => {}
            }
        }
        if bit == 1 {
            newest_js = Some(newest_js.map_or(tick, |n| n.max(tick)));
        }
        if let Some(n) = newest_js {
            emit_before(n.saturating_sub(WINDOW_TICKS), &mut pending, &mut next)?;
        }
        // A flood of samples for far-future ticks (a lying stage) cannot grow the window.
        while pending.len() as u64 > 4 * WINDOW_TICKS {
            pending.pop_last();
        }
        Ok(())
    })?;
    if let Some(n) = newest_js {
        emit_before(n + 1, &mut pending, &mut next)?;
    }
    Ok(contents)
}

/// Writes `ticks.csv` from a recording: one row per tick, every field ([`TickRow`]).
pub fn write_ticks_csv(file: &RecordingFile, csv_path: &Path) -> anyhow::Result<u64> {
    write_whole_with(csv_path, |f| {
        let mut w = csv::Writer::from_writer(f);
        let mut rows = 0;
        ticks(file, |parts, r| {
            w.serialize(TickRow::new(parts, r))?;
            rows += 1;
            Ok(())
        })?;
        if rows == 0 {
            // The header comes with the first row: a session without a tick still gets it,
            // so that the file is never empty.
            w.write_record(tick_csv_header()?.split(','))?;
        }
        w.flush()?;
        Ok(rows)
    })
}

/// The header line of `ticks.csv` (the names of [`TickRow`]'s fields, in order).
pub fn tick_csv_header() -> anyhow::Result<String> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.serialize(TickRow::new(0, &Default::default()))?;
    let bytes = w.into_inner().map_err(|e| anyhow::anyhow!("{e}"))?;
    let text = String::from_utf8(bytes)?;
    Ok(text.lines().next().unwrap_or_default().to_string())
}

/// The temporary name a file is written under before it takes its own: beside it (the same
/// file system, so that the rename is atomic), hidden.
pub fn temporary_path(path: &Path) -> std::path::PathBuf {
    let name = path
        .file_name()
        .map_or_else(Default::default, |n| n.to_string_lossy().into_owned());
    path.with_file_name(format!(".{name}.tmp"))
}

/// Writes `path` whole or not at all: under a temporary name, synced, then renamed over it.
/// On any failure (a full disk) the temporary file is removed and `path` is left as it was: a
/// reader never finds an empty or half-written file.
pub fn write_whole_with<T>(
    path: &Path,
    write: impl FnOnce(&mut std::io::BufWriter<&std::fs::File>) -> anyhow::Result<T>,
) -> anyhow::Result<T> {
    let tmp = temporary_path(path);
    let result = (|| -> anyhow::Result<T> {
        let f = std::fs::File::create(&tmp)?;
        let mut w = std::io::BufWriter::new(&f);
        let value = write(&mut w)?;
        std::io::Write::flush(&mut w)?;
        drop(w);
        f.sync_all()?;
        std::fs::rename(&tmp, path)?;
        Ok(value)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.with_context(|| format!("cannot write {}", path.display()))
}

/// [`write_whole_with`] for bytes in hand.
pub fn write_whole(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    write_whole_with(path, |w| Ok(std::io::Write::write_all(w, bytes)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tick_header_names_every_column_in_order() {
        let h = tick_csv_header().unwrap();
        assert!(
            h.starts_with("parts,tick,js_timestamp_ns,theta1,theta2"),
            "{h}"
        );
        assert!(
            h.ends_with(",cmd_limit_flags,fault,teleop_state,teleop_status,teleop_flags"),
            "{h}"
        );
    }

    #[test]
    fn a_whole_write_replaces_the_file_or_leaves_it_and_no_temporary() {
        let dir = std::env::temp_dir().join(format!("rehab-whole-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("summary.json");
        write_whole(&path, b"first").unwrap();
        write_whole(&path, b"second").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        // A write that fails halfway leaves the old file as it was and no temporary one.
        let failed = write_whole_with::<()>(&path, |w| {
            std::io::Write::write_all(w, b"half")?;
            anyhow::bail!("the disk is full")
        });
        assert!(failed.is_err());
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        assert!(!temporary_path(&path).exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
