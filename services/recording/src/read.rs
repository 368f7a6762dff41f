//! Reading a recording back, finished or cut short by a crash: the file is mapped, its records
//! walked in order (chunks decompressed, their CRCs checked), each message decoded by its
//! channel's schema. A file without its footer reads up to its last complete chunk.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::Context;
use enumset::enum_set;
use mcap::records::Record;
use rehab_common::samples::{Estimate, JointState, TorqueCommand};

use crate::cdr::CdrRecord;
use crate::schema::{self, LoopTimingSample, SessionEvent};

/// A recording's message, decoded.
#[derive(Debug, Clone, PartialEq)]
pub enum Recorded {
    JointState(JointState),
    Estimate(Estimate),
    Command(TorqueCommand),
    Event(SessionEvent),
    Timing(LoopTimingSample),
    /// The arm's frames (not decoded further here).
    Frames,
}

/// A recording opened for reading.
pub struct RecordingFile {
    pub path: PathBuf,
    map: memmap2::Mmap,
}

/// What the walk found besides the messages.
#[derive(Debug, Default)]
pub struct Contents {
    pub attachments: Vec<(String, Vec<u8>)>,
    /// Metadata records by name (`session` at the start, `summary` at the end).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub messages: u64,
    /// Whether the file ends with its footer and magic (a finished recording).
    pub finished: bool,
    /// Why the walk stopped early, if it did (a crash's cut, a bad CRC).
    pub cut: Option<String>,
}

impl RecordingFile {
    pub fn open(path: &Path) -> anyhow::Result<RecordingFile> {
        let file =
            std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
        // SAFETY: the file is only read; a recording is not modified while it is read (the
        // writer writes a `.part` and renames it once finished).
        let map = unsafe { memmap2::Mmap::map(&file) }
            .with_context(|| format!("mapping {}", path.display()))?;
        if map.len() < 8 || &map[..8] != b"\x89MCAP0\r\n" {
            anyhow::bail!("{} is not an MCAP file (no MCAP magic)", path.display());
        }
        Ok(RecordingFile {
            path: path.to_path_buf(),
            map,
        })
    }

    /// Whether the file has its end: the footer and the closing magic.
    pub fn has_end(&self) -> bool {
        self.map.len() >= 16 && &self.map[self.map.len() - 8..] == b"\x89MCAP0\r\n"
    }

    /// Walks every record in order; `on_message` gets each decoded message with its log time
    /// (raw bytes too, for copying). The walk stops at the first damaged record (the crash's
    /// cut): `Contents::cut` says where and why.
    pub fn walk(
        &self,
        mut on_message: impl FnMut(&Recorded, u64, &MessageRaw) -> anyhow::Result<()>,
    ) -> anyhow::Result<Contents> {
        let mut contents = Contents {
            finished: self.has_end(),
            ..Contents::default()
        };
        let reader = mcap::read::ChunkFlattener::new_with_options(
            &self.map,
            enum_set!(mcap::read::Options::IgnoreEndMagic),
        )
        .with_context(|| format!("reading {}", self.path.display()))?;
        let mut schemas: HashMap<u16, (String, String, Vec<u8>)> = HashMap::new();
        let mut channels: HashMap<u16, ChannelInfo> = HashMap::new();
        for record in reader {
            let record = match record {
                Ok(r) => r,
                Err(e) => {
                    contents.cut = Some(e.to_string());
                    break;
                }
            };
            match record {
                Record::Schema { header, data } => {
                    schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
                }
                Record::Channel(c) => {
                    let (name, encoding, text) =
                        schemas.get(&c.schema_id).cloned().unwrap_or_default();
                    channels.insert(
                        c.id,
                        ChannelInfo {
                            topic: c.topic,
                            message_encoding: c.message_encoding,
                            schema_name: name,
                            schema_encoding: encoding,
                            schema: text,
                        },
                    );
                }
                Record::Message { header, data } => {
                    let Some(ch) = channels.get(&header.channel_id) else {
                        anyhow::bail!(
                            "{}: a message on channel {} that was never announced",
                            self.path.display(),
                            header.channel_id
                        );
                    };
                    let decoded = decode(&ch.topic, &data).with_context(|| {
                        format!(
                            "{}: message {} on {}",
                            self.path.display(),
                            contents.messages,
                            ch.topic
                        )
                    })?;
                    contents.messages += 1;
                    let raw = MessageRaw {
                        channel: ch,
                        sequence: header.sequence,
                        publish_time: header.publish_time,
                        data: &data,
                    };
                    on_message(&decoded, header.log_time, &raw)?;
                }
                Record::Attachment { header, data, .. } => {
                    contents.attachments.push((header.name, data.into_owned()));
                }
                Record::Metadata(m) => {
                    contents.metadata.insert(m.name, m.metadata);
                }
                _ => {}
            }
        }
        Ok(contents)
    }

    /// An attachment by name (ours come before the first message).
    pub fn attachment(&self, name: &str) -> anyhow::Result<Vec<u8>> {
        let reader = mcap::read::ChunkFlattener::new_with_options(
            &self.map,
            enum_set!(mcap::read::Options::IgnoreEndMagic),
        )?;
        for record in reader {
            match record {
                Ok(Record::Attachment { header, data, .. }) if header.name == name => {
                    return Ok(data.into_owned());
                }
                Ok(Record::Message { .. }) | Err(_) => break,
                Ok(_) => {}
            }
        }
        anyhow::bail!("{} has no attachment `{name}`", self.path.display())
    }
}

/// A channel as announced in the file.
#[derive(Debug, Clone)]
pub struct ChannelInfo {
    pub topic: String,
    pub message_encoding: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub schema: Vec<u8>,
}

/// A message's record as stored.
pub struct MessageRaw<'a> {
    pub channel: &'a ChannelInfo,
    pub sequence: u32,
    pub publish_time: u64,
    pub data: &'a [u8],
}

fn decode(topic: &str, data: &[u8]) -> anyhow::Result<Recorded> {
    Ok(match topic {
        schema::JOINT_STATE_TOPIC => Recorded::JointState(JointState::decode(data)?),
        schema::ESTIMATE_TOPIC => Recorded::Estimate(Estimate::decode(data)?),
        schema::TORQUE_COMMAND_TOPIC => Recorded::Command(TorqueCommand::decode(data)?),
        schema::EVENT_TOPIC => Recorded::Event(SessionEvent::decode(data)?),
        schema::TIMING_TOPIC => Recorded::Timing(LoopTimingSample::decode(data)?),
        schema::TF_TOPIC => {
            schema::decode_frame_transforms(data)?;
            Recorded::Frames
        }
        other => anyhow::bail!("unknown topic `{other}`"),
    })
}
