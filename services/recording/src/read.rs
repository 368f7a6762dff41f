//! Reading a recording back, finished or cut short by a crash: the file is streamed (one
//! chunk in memory at a time, whatever the file's size), its records walked in order (chunks
//! decompressed, their CRCs checked before any of their messages is used), each message decoded
//! by its channel's schema. A file without its footer reads up to its last complete chunk.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use std::io::{Read, Seek, SeekFrom};

use anyhow::Context;
use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use rehab_wire::samples::{Estimate, JointState, TorqueCommand};

use crate::cdr::CdrRecord;
use crate::schema::{self, LoopTimingSample, SessionEvent, TeleopCommandRecord};

/// A recording's message, decoded.
#[derive(Debug, Clone, PartialEq)]
pub enum Recorded {
    /// On `/joint_state`.
    JointState(JointState),
    /// On `/estimate`.
    Estimate(Estimate),
    /// On `/torque_command`.
    Command(TorqueCommand),
    /// On `/session/event`.
    Event(SessionEvent),
    /// On `/loop_timing`.
    Timing(LoopTimingSample),
    /// The arm's frames (not decoded further here).
    Frames,
    /// On `/teleop/command`.
    Teleop(TeleopCommandRecord),
}

/// A recording opened for reading.
pub struct RecordingFile {
    /// The file.
    pub path: PathBuf,
    finished: bool,
}

/// Whether a walk goes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Read the next record.
    Continue,
    /// End the walk here.
    Stop,
}

/// Every record of the MCAP file at `path`, in order, chunks flattened and CRC-checked;
/// returns why the walk ended early (a truncated or damaged record: a crash's cut), if it did.
pub fn for_each_record(
    path: &Path,
    mut on_record: impl FnMut(Record<'_>) -> anyhow::Result<Flow>,
) -> anyhow::Result<Option<String>> {
    let mut file =
        std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_end_magic(true)
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(256 << 20),
    );
    while let Some(event) = reader.next_event() {
        match event {
            Err(e) => return Ok(Some(e.to_string())),
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let got = file
                    .read(reader.insert(need))
                    .with_context(|| format!("reading {}", path.display()))?;
                reader.notify_read(got);
            }
            Ok(LinearReadEvent::Record { opcode, data }) => {
                let record = match mcap::parse_record(opcode, data) {
                    Ok(r) => r,
                    Err(e) => return Ok(Some(e.to_string())),
                };
                if on_record(record)? == Flow::Stop {
                    return Ok(None);
                }
            }
        }
    }
    Ok(None)
}

/// What the walk found besides the messages.
#[derive(Debug, Default)]
pub struct Contents {
    /// Every attachment: its name and bytes.
    pub attachments: Vec<(String, Vec<u8>)>,
    /// Metadata records by name (`session` at the start, `summary` at the end).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Messages in the file.
    pub messages: u64,
    /// Whether the file ends with its footer and magic (a finished recording).
    pub finished: bool,
    /// Why the walk stopped early, if it did (a crash's cut, a bad CRC).
    pub cut: Option<String>,
}

impl RecordingFile {
    /// Opens an MCAP file (refused when it does not start with MCAP's magic).
    pub fn open(path: &Path) -> anyhow::Result<RecordingFile> {
        let mut file =
            std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
        let mut magic = [0u8; 8];
        let len = file.metadata()?.len();
        if len < 8 || file.read_exact(&mut magic).is_err() || &magic != MAGIC {
            anyhow::bail!("{} is not an MCAP file (no MCAP magic)", path.display());
        }
        let mut finished = false;
        if len >= 16 {
            file.seek(SeekFrom::End(-8))?;
            file.read_exact(&mut magic)?;
            finished = &magic == MAGIC;
        }
        Ok(RecordingFile {
            path: path.to_path_buf(),
            finished,
        })
    }

    /// Whether the file has its end: the footer and the closing magic.
    pub fn has_end(&self) -> bool {
        self.finished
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
        let mut schemas: HashMap<u16, (String, String, Vec<u8>)> = HashMap::new();
        let mut channels: HashMap<u16, ChannelInfo> = HashMap::new();
        let path = self.path.clone();
        let cut = for_each_record(&self.path, |record| {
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
                            path.display(),
                            header.channel_id
                        );
                    };
                    let decoded = decode(&ch.topic, &data).with_context(|| {
                        format!(
                            "{}: message {} on {}",
                            path.display(),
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
            Ok(Flow::Continue)
        })?;
        contents.cut = cut;
        Ok(contents)
    }

    /// An attachment by name (ours come before the first message, so the walk ends early;
    /// another writer's may be anywhere).
    pub fn attachment(&self, name: &str) -> anyhow::Result<Vec<u8>> {
        let mut found = None;
        for_each_record(&self.path, |record| {
            Ok(match record {
                Record::Attachment { header, data, .. } if header.name == name => {
                    found = Some(data.into_owned());
                    Flow::Stop
                }
                _ => Flow::Continue,
            })
        })?;
        found.with_context(|| format!("{} has no attachment `{name}`", self.path.display()))
    }
}

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// A channel as announced in the file.
#[derive(Debug, Clone)]
pub struct ChannelInfo {
    /// Its topic.
    pub topic: String,
    /// Its message encoding (`cdr`).
    pub message_encoding: String,
    /// Its schema's name (`package/msg/Type`).
    pub schema_name: String,
    /// Its schema's encoding (`ros2msg`).
    pub schema_encoding: String,
    /// Its schema's text.
    pub schema: Vec<u8>,
}

/// A message's record as stored.
pub struct MessageRaw<'a> {
    /// The channel it was published on.
    pub channel: &'a ChannelInfo,
    /// Its sequence number in the channel.
    pub sequence: u32,
    /// Its publish time, ns.
    pub publish_time: u64,
    /// Its encoded bytes (CDR).
    pub data: &'a [u8],
}

fn decode(topic: &str, data: &[u8]) -> anyhow::Result<Recorded> {
    Ok(match topic {
        schema::JOINT_STATE_TOPIC => Recorded::JointState(JointState::decode(data)?),
        schema::ESTIMATE_TOPIC => Recorded::Estimate(Estimate::decode(data)?),
        schema::TORQUE_COMMAND_TOPIC => Recorded::Command(TorqueCommand::decode(data)?),
        schema::EVENT_TOPIC => Recorded::Event(SessionEvent::decode(data)?),
        schema::TIMING_TOPIC => Recorded::Timing(LoopTimingSample::decode(data)?),
        schema::TELEOP_COMMAND_TOPIC => Recorded::Teleop(TeleopCommandRecord::decode(data)?),
        schema::TF_TOPIC => {
            schema::decode_frame_transforms(data)?;
            Recorded::Frames
        }
        other => anyhow::bail!("unknown topic `{other}`"),
    })
}
