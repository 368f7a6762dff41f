//! Recovering a recording a crash left as `NAME.mcap.part`: every record up to the last
//! complete chunk (CRCs checked) is copied into a finished `NAME.mcap` with its summary and
//! indexes; the `.part` is removed once the copy is on disk.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::Context;
use mcap::records::{MessageHeader, Record};

use crate::read::{for_each_record, Flow, RecordingFile};

/// What a recovery kept.
#[derive(Debug, Clone, PartialEq, serde::Serialize, schemars::JsonSchema)]
pub struct Recovered {
    /// The damaged file.
    pub from: PathBuf,
    /// The readable copy written.
    pub to: PathBuf,
    /// Messages copied.
    pub messages: u64,
    /// The last plant tick in the copy (of `/joint_state`), if any.
    pub last_tick: Option<u64>,
    /// Why the copy stopped where it did (the crash's cut).
    pub cut: Option<String>,
}

/// `NAME.mcap.part` → `NAME.mcap`; another name gets `.recovered.mcap`.
pub fn recovered_path(part: &Path) -> PathBuf {
    let s = part.to_string_lossy();
    match s.strip_suffix(".part") {
        Some(stem) if stem.ends_with(".mcap") => PathBuf::from(stem),
        _ => PathBuf::from(format!("{s}.recovered.mcap")),
    }
}

/// The copy under way: the new file, and the old file's schema and channel ids mapped to it.
struct Copy {
    w: mcap::Writer<BufWriter<File>>,
    schema_ids: HashMap<u16, u16>,
    channel_ids: HashMap<u16, u16>,
    joint_state_channel: Option<u16>,
    messages: u64,
    last_tick: Option<u64>,
    cut: Option<String>,
}

impl Copy {
    fn record(&mut self, record: Record<'_>) -> anyhow::Result<Flow> {
        match record {
            Record::Schema { header, data } => {
                let id = self.w.add_schema(&header.name, &header.encoding, &data)?;
                self.schema_ids.insert(header.id, id);
            }
            Record::Channel(c) => {
                let sid = self.schema_ids.get(&c.schema_id).copied().unwrap_or(0);
                let id = self
                    .w
                    .add_channel(sid, &c.topic, &c.message_encoding, &c.metadata)?;
                self.channel_ids.insert(c.id, id);
                if c.topic == crate::schema::JOINT_STATE_TOPIC {
                    self.joint_state_channel = Some(c.id);
                }
            }
            Record::Message { header, data } => {
                let Some(&id) = self.channel_ids.get(&header.channel_id) else {
                    self.cut = Some(format!(
                        "a message on channel {} that was never announced",
                        header.channel_id
                    ));
                    return Ok(Flow::Stop);
                };
                if Some(header.channel_id) == self.joint_state_channel && data.len() >= 12 {
                    let mut tick = [0u8; 8];
                    tick.copy_from_slice(&data[4..12]);
                    self.last_tick = Some(u64::from_le_bytes(tick));
                }
                let header = MessageHeader {
                    channel_id: id,
                    ..header
                };
                self.w.write_to_known_channel(&header, &data)?;
                self.messages += 1;
            }
            Record::Attachment { header, data, .. } => {
                self.w.attach(&mcap::Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name,
                    media_type: header.media_type,
                    data,
                })?;
            }
            Record::Metadata(m) => self.w.write_metadata(&m)?,
            _ => {}
        }
        Ok(Flow::Continue)
    }
}

/// Recovers `part` into `recovered_path(part)`, refusing to overwrite a file there.
pub fn recover(part: &Path) -> anyhow::Result<Recovered> {
    let to = recovered_path(part);
    anyhow::ensure!(
        !to.exists(),
        "{} already exists: not overwriting it",
        to.display()
    );
    RecordingFile::open(part)?;
    // A `.part` whose writer is alive (another session recording into this directory) is
    // not a crash's: leave it.
    let held = File::open(part)?;
    if crate::writer::lock_exclusive(&held, true).is_err() {
        anyhow::bail!(
            "{} is being written by a running session: not recovering it",
            part.display()
        );
    }
    let tmp = PathBuf::from(format!("{}.recovering", to.display()));
    let out = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let mut copy = Copy {
        w: mcap::WriteOptions::new()
            .profile("")
            .create(BufWriter::new(out))?,
        schema_ids: HashMap::new(),
        channel_ids: HashMap::new(),
        joint_state_channel: None,
        messages: 0,
        last_tick: None,
        cut: None,
    };
    let walked = for_each_record(part, |record| copy.record(record))?;
    let cut = copy.cut.take().or(walked);
    let meta = BTreeMap::from([
        ("recovered_from".to_string(), part.display().to_string()),
        ("messages".to_string(), copy.messages.to_string()),
        ("cut".to_string(), cut.clone().unwrap_or_default()),
    ]);
    let mut w = copy.w;
    w.write_metadata(&mcap::records::Metadata {
        name: "recovery".into(),
        metadata: meta,
    })?;
    w.finish()?;
    let out = w.into_inner().into_inner().map_err(|e| e.into_error())?;
    out.sync_all()?;
    drop(out);
    std::fs::rename(&tmp, &to)?;
    std::fs::remove_file(part)?;
    Ok(Recovered {
        from: part.to_path_buf(),
        to,
        messages: copy.messages,
        last_tick: copy.last_tick,
        cut,
    })
}

/// Recovers every `*.mcap.part` in `dir` (what a crash of the last session left).
pub fn recover_dir(dir: &Path) -> Vec<anyhow::Result<Recovered>> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.to_string_lossy().ends_with(".mcap.part"))
        .map(|p| recover(&p))
        .collect()
}
