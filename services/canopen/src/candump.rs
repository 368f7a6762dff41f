//! The bus log in candump's format (`candump -l`): one `(seconds.micros) can0 ID#DATA` line per
//! frame, as python-can's `CanutilsLogReader`, Wireshark and `canplayer` read it; and the
//! reader that replays such a log.

use std::io::{BufRead, BufWriter, Write};
use std::path::Path;

use crate::frame::{CanFrame, FrameError};

/// Writes a candump log, flushed at most `flush_every` frames apart and on drop.
pub struct CandumpWriter {
    out: BufWriter<std::fs::File>,
    interface: String,
    unflushed: usize,
    /// Frames between flushes (256 unless changed).
    pub flush_every: usize,
}

impl CandumpWriter {
    /// Creates the log at `path`, its lines naming `interface`.
    pub fn create(path: &Path, interface: &str) -> std::io::Result<CandumpWriter> {
        Ok(CandumpWriter {
            out: BufWriter::new(std::fs::File::create(path)?),
            interface: interface.to_string(),
            unflushed: 0,
            flush_every: 256,
        })
    }

    /// One frame at `time_ns` since the Unix epoch.
    pub fn write(&mut self, time_ns: u64, frame: &CanFrame) -> std::io::Result<()> {
        writeln!(self.out, "{}", frame.candump_line(time_ns, &self.interface))?;
        self.unflushed += 1;
        if self.unflushed >= self.flush_every {
            self.flush()?;
        }
        Ok(())
    }

    /// Writes out what is buffered.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.unflushed = 0;
        self.out.flush()
    }
}

impl Drop for CandumpWriter {
    fn drop(&mut self) {
        let _ = self.out.flush();
    }
}

/// Reads a candump log: every line's (time ns, frame), or the first bad line's error with its
/// number.
pub fn read_log(reader: impl BufRead) -> Result<Vec<(u64, CanFrame)>, (usize, FrameError)> {
    let mut out = Vec::new();
    for (i, line) in reader.lines().enumerate() {
        let line = line.map_err(|_| {
            (
                i + 1,
                FrameError::Candump {
                    line: String::new(),
                    rule: "not UTF-8 text",
                },
            )
        })?;
        if line.trim().is_empty() {
            continue;
        }
        let (t, _, f) = CanFrame::parse_candump_line(&line).map_err(|e| (i + 1, e))?;
        out.push((t, f));
    }
    Ok(out)
}
