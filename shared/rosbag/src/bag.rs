//! Reading a ROS 2 bag in MCAP storage, message by message, in bounded memory.
//!
//! A bag is a `.mcap` file, or a directory as `ros2 bag record` writes it: `metadata.yaml` naming the
//! files (`relative_file_paths`, split files in recording order) beside them. Files are read front to
//! back with the `mcap` crate's sans-io [`LinearReader`] (chunks decompressed as they come, zstd or lz4),
//! so memory is one record and one chunk's decompression window, never the file; a record longer than
//! the configured limit is an error before it is buffered.

use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use mcap::McapError;
use mcap::records::op;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::schema::{MsgType, SchemaError};

/// Why a bag cannot be read (on): the replay stops here.
#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not MCAP, or corrupt or truncated: {source}")]
    Mcap { path: PathBuf, source: McapError },
    #[error("{path}: storage {storage:?}: only MCAP bags are read (`ros2 bag convert` makes one)")]
    Storage { path: PathBuf, storage: String },
    #[error(
        "{path}: compression mode {mode:?}: whole-file or per-message compression is not read; record with MCAP chunk compression (`--storage-preset-profile zstd_fast`) or decompress first"
    )]
    Compression { path: PathBuf, mode: String },
    #[error("{path}: metadata.yaml: {reason}")]
    Metadata { path: PathBuf, reason: String },
    #[error("{path}: no .mcap file in the bag")]
    Empty { path: PathBuf },
    #[error(
        "{path}: topic {topic}: message {index} has type {found} (schema encoding {encoding:?}), expected {expected}"
    )]
    WrongType {
        path: PathBuf,
        topic: String,
        index: u64,
        found: String,
        encoding: String,
        expected: &'static str,
    },
    #[error("{path}: topic {topic}: message {index} is encoded {found:?}, expected cdr")]
    MessageEncoding {
        path: PathBuf,
        topic: String,
        index: u64,
        found: String,
    },
    #[error("{path}: topic {topic}: message {index}: {source}")]
    Schema {
        path: PathBuf,
        topic: String,
        index: u64,
        source: SchemaError,
    },
}

/// A topic as the bag declares it (one per topic name, schema and encoding).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topic {
    pub name: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub schema: Vec<u8>,
    pub message_encoding: String,
    /// Messages read so far on this topic (the next one's index).
    pub count: u64,
    /// The type it was checked to be (once, at its first message).
    checked: Option<MsgType>,
}

impl Topic {
    /// Checks once that this topic carries `ty` in CDR; `index` and `path` name the message in the error.
    pub fn check(&mut self, ty: MsgType, path: &Path, index: u64) -> Result<(), BagError> {
        if self.checked == Some(ty) {
            return Ok(());
        }
        if !ty.is_named(&self.schema_name) {
            return Err(BagError::WrongType {
                path: path.to_path_buf(),
                topic: self.name.clone(),
                index,
                found: self.schema_name.clone(),
                encoding: self.schema_encoding.clone(),
                expected: ty.name(),
            });
        }
        if self.message_encoding != "cdr" {
            return Err(BagError::MessageEncoding {
                path: path.to_path_buf(),
                topic: self.name.clone(),
                index,
                found: self.message_encoding.clone(),
            });
        }
        crate::schema::check(ty, &self.schema_encoding, &self.schema).map_err(|source| {
            BagError::Schema {
                path: path.to_path_buf(),
                topic: self.name.clone(),
                index,
                source,
            }
        })?;
        self.checked = Some(ty);
        Ok(())
    }
}

/// Where a message came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MessageMeta {
    /// Index into [`BagReader::topic`].
    pub topic: usize,
    /// The message's index on its topic (0 first), across split files.
    pub index: u64,
    /// The recorder's receive time (ns).
    pub log_time: u64,
}

/// The files of a bag, in reading order.
pub fn bag_files(path: &Path) -> Result<Vec<PathBuf>, BagError> {
    let io = |source| BagError::Io {
        path: path.to_path_buf(),
        source,
    };
    if !path.is_dir() {
        // A missing path is named by the open that fails.
        return Ok(vec![path.to_path_buf()]);
    }
    let meta = path.join("metadata.yaml");
    let mut files = Vec::new();
    if meta.is_file() {
        let text = std::fs::read_to_string(&meta).map_err(|source| BagError::Io {
            path: meta.clone(),
            source,
        })?;
        let m = parse_metadata(&text).map_err(|reason| BagError::Metadata {
            path: path.to_path_buf(),
            reason,
        })?;
        if let Some(s) = m.storage.filter(|s| s != "mcap") {
            return Err(BagError::Storage {
                path: path.to_path_buf(),
                storage: s,
            });
        }
        if let Some(c) = m.compression_mode.filter(|c| !c.is_empty() && c != "none") {
            return Err(BagError::Compression {
                path: path.to_path_buf(),
                mode: c,
            });
        }
        files = m.files.iter().map(|f| path.join(f)).collect();
    }
    if files.is_empty() {
        // No metadata (or none naming files): every .mcap, by the split index rosbag2 appends (`_N`).
        for e in std::fs::read_dir(path).map_err(io)? {
            let p = e.map_err(io)?.path();
            if p.extension().is_some_and(|x| x == "mcap") {
                files.push(p);
            }
        }
        files.sort_by_key(|p| {
            let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or_default();
            let n = stem
                .rsplit('_')
                .next()
                .and_then(|n| n.parse::<u64>().ok())
                .unwrap_or(0);
            (n, p.clone())
        });
    }
    if files.is_empty() {
        return Err(BagError::Empty {
            path: path.to_path_buf(),
        });
    }
    Ok(files)
}

#[derive(Debug, Default, PartialEq)]
struct Metadata {
    storage: Option<String>,
    compression_mode: Option<String>,
    files: Vec<String>,
}

/// The three keys of rosbag2's `metadata.yaml` that matter here: `storage_identifier`,
/// `compression_mode` and the list `relative_file_paths` (block or flow style). The file is what
/// yaml-cpp emits for rosbag2: plain mappings, no anchors or multi-line scalars in these keys.
fn parse_metadata(text: &str) -> Result<Metadata, String> {
    let unquote = |s: &str| s.trim().trim_matches(|c| c == '"' || c == '\'').to_string();
    let mut m = Metadata::default();
    let mut lines = text.lines().peekable();
    while let Some(line) = lines.next() {
        let t = line.trim_start();
        let indent = line.len() - t.len();
        if let Some(v) = t.strip_prefix("storage_identifier:") {
            m.storage = Some(unquote(v));
        } else if let Some(v) = t.strip_prefix("compression_mode:") {
            m.compression_mode = Some(unquote(v));
        } else if let Some(v) = t.strip_prefix("relative_file_paths:") {
            let v = v.trim();
            if let Some(flow) = v.strip_prefix('[') {
                let inner = flow
                    .strip_suffix(']')
                    .ok_or("relative_file_paths: unterminated [ list")?;
                m.files
                    .extend(inner.split(',').map(unquote).filter(|s| !s.is_empty()));
                continue;
            }
            while let Some(next) = lines.peek() {
                let nt = next.trim_start();
                let ni = next.len() - nt.len();
                let Some(item) = nt
                    .strip_prefix("- ")
                    .or(nt.strip_prefix('-').filter(|r| r.is_empty()))
                else {
                    break;
                };
                if ni < indent {
                    break;
                }
                m.files.push(unquote(item));
                lines.next();
            }
        }
    }
    if m.files
        .iter()
        .any(|f| f.contains("..") || f.starts_with('/'))
    {
        return Err("relative_file_paths names a file outside the bag".into());
    }
    Ok(m)
}

/// Channels and message counts from a file's summary section, if it has one (a file whose recording
/// was cut short has none).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SummaryTopic {
    pub name: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    pub messages: Option<u64>,
}

/// Reads the summary section of one `.mcap` file: its channels with their schemas and counts. `None`
/// when the file has no summary.
pub fn read_summary(path: &Path) -> Result<Option<Vec<SummaryTopic>>, BagError> {
    let io = |source| BagError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mcap_err = |source| BagError::Mcap {
        path: path.to_path_buf(),
        source,
    };
    let mut f = File::open(path).map_err(io)?;
    let len = f.metadata().map_err(io)?.len();
    // Footer record (1 + 8 + 20 bytes) then the 8-byte magic.
    const TAIL: u64 = 29 + 8;
    if len < TAIL + 8 {
        return Ok(None);
    }
    let mut tail = [0u8; TAIL as usize];
    f.seek(SeekFrom::Start(len - TAIL)).map_err(io)?;
    f.read_exact(&mut tail).map_err(io)?;
    if tail[0] != op::FOOTER || &tail[29..] != mcap::MAGIC {
        return Ok(None);
    }
    let u64_at = |b: &[u8], i: usize| {
        let mut a = [0u8; 8];
        a.copy_from_slice(&b[i..i + 8]);
        u64::from_le_bytes(a)
    };
    let summary_start = u64_at(&tail, 9);
    let footer_start = len - TAIL;
    if summary_start == 0 || summary_start >= footer_start {
        return Ok(None);
    }
    let mut buf = vec![0u8; (footer_start - summary_start) as usize];
    f.seek(SeekFrom::Start(summary_start)).map_err(io)?;
    f.read_exact(&mut buf).map_err(io)?;
    let mut schemas: HashMap<u16, (String, String)> = HashMap::new();
    let mut channels = Vec::new();
    let mut counts: Option<std::collections::BTreeMap<u16, u64>> = None;
    let mut i = 0;
    while i + 9 <= buf.len() {
        let opcode = buf[i];
        let n = u64_at(&buf, i + 1) as usize;
        let Some(body) = buf.get(i + 9..i + 9 + n) else {
            return Err(mcap_err(McapError::UnexpectedEof));
        };
        i += 9 + n;
        match opcode {
            op::SCHEMA | op::CHANNEL | op::STATISTICS => {}
            _ => continue,
        }
        match mcap::parse_record(opcode, body).map_err(mcap_err)? {
            mcap::records::Record::Schema { header, .. } => {
                schemas.insert(header.id, (header.name, header.encoding));
            }
            mcap::records::Record::Channel(c) => channels.push(c),
            mcap::records::Record::Statistics(s) => counts = Some(s.channel_message_counts),
            _ => {}
        }
    }
    Ok(Some(
        channels
            .into_iter()
            .map(|c| {
                let (schema_name, schema_encoding) =
                    schemas.get(&c.schema_id).cloned().unwrap_or_default();
                SummaryTopic {
                    messages: counts.as_ref().map(|m| m.get(&c.id).copied().unwrap_or(0)),
                    name: c.topic,
                    schema_name,
                    schema_encoding,
                    message_encoding: c.message_encoding,
                }
            })
            .collect(),
    ))
}

/// The file being read.
struct Current {
    path: PathBuf,
    file: File,
    reader: LinearReader,
    /// Channel id (per file) to topic index.
    channels: HashMap<u16, usize>,
    /// Schema id (per file) to name, encoding, text.
    schemas: HashMap<u16, (String, String, Vec<u8>)>,
}

impl std::fmt::Debug for Current {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Current")
            .field("path", &self.path)
            .field("channels", &self.channels)
            .finish_non_exhaustive()
    }
}

/// Reads the messages of a bag in file order (split files one after another).
#[derive(Debug)]
pub struct BagReader {
    path: PathBuf,
    files: Vec<PathBuf>,
    next_file: usize,
    current: Option<Current>,
    topics: Vec<Topic>,
    /// Only these topic names are copied out (all when empty).
    wanted: Vec<String>,
    max_record: usize,
}

impl BagReader {
    /// Opens a `.mcap` file or a bag directory. `max_record` bounds every record (and so every message
    /// and decompressed chunk read at once).
    pub fn open(path: &Path, max_record: usize) -> Result<Self, BagError> {
        let files = bag_files(path)?;
        let mut r = Self {
            path: path.to_path_buf(),
            files,
            next_file: 0,
            current: None,
            topics: Vec::new(),
            wanted: Vec::new(),
            max_record,
        };
        // Open the first file now, so that a missing or non-MCAP file is an error of `open`.
        r.open_next()?;
        Ok(r)
    }

    /// The bag's path as given.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `.mcap` files, in reading order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// The file being read (for error messages).
    pub fn current_file(&self) -> &Path {
        self.current.as_ref().map_or(&self.path, |c| &c.path)
    }

    /// Copies out only messages on these topics (the others are skipped unread).
    pub fn set_wanted(&mut self, topics: &[&str]) {
        self.wanted = topics.iter().map(|t| t.to_string()).collect();
    }

    pub fn topic(&self, id: usize) -> &Topic {
        &self.topics[id]
    }

    /// Messages read so far on the topic `name` (over all its schemas).
    pub fn topic_count(&self, name: &str) -> u64 {
        self.topics
            .iter()
            .filter(|t| t.name == name)
            .map(|t| t.count)
            .sum()
    }

    pub fn topic_mut(&mut self, id: usize) -> &mut Topic {
        &mut self.topics[id]
    }

    /// [`Topic::check`] of topic `id` against `ty`, naming the current file in the error.
    pub fn check_topic(&mut self, id: usize, ty: MsgType, index: u64) -> Result<(), BagError> {
        let path = self.current.as_ref().map_or(&self.path, |c| &c.path);
        self.topics[id].check(ty, path, index)
    }

    /// Starts again at the first message of the first file.
    pub fn rewind(&mut self) -> Result<(), BagError> {
        self.next_file = 0;
        self.current = None;
        for t in &mut self.topics {
            t.count = 0;
        }
        self.open_next()
    }

    fn open_next(&mut self) -> Result<(), BagError> {
        let path = self.files[self.next_file].clone();
        let file = File::open(&path).map_err(|source| BagError::Io {
            path: path.clone(),
            source,
        })?;
        let mut magic = [0u8; 8];
        let mut head = &file;
        head.read_exact(&mut magic).map_err(|_| BagError::Mcap {
            path: path.clone(),
            source: McapError::BadMagic,
        })?;
        if magic != mcap::MAGIC {
            return Err(BagError::Mcap {
                path,
                source: McapError::BadMagic,
            });
        }
        let options = LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_validate_chunk_crcs(true)
            .with_record_length_limit(self.max_record);
        self.current = Some(Current {
            path,
            file,
            reader: LinearReader::new_with_options(options),
            channels: HashMap::new(),
            schemas: HashMap::new(),
        });
        self.next_file += 1;
        Ok(())
    }

    /// The next message on a wanted topic, its data copied into `buf` (cleared and reused); `None` at
    /// the end of the last file.
    pub fn next_into(&mut self, buf: &mut Vec<u8>) -> Result<Option<MessageMeta>, BagError> {
        loop {
            if self.current.is_none() {
                if self.next_file >= self.files.len() {
                    return Ok(None);
                }
                self.open_next()?;
            }
            let Some(cur) = self.current.as_mut() else {
                continue;
            };
            match step(cur, &mut self.topics, &self.wanted, buf)? {
                Some(m) => return Ok(Some(m)),
                None => self.current = None,
            }
        }
    }
}

/// Reads records of the current file until a wanted message (copied into `buf`) or the end.
fn step(
    cur: &mut Current,
    topics: &mut Vec<Topic>,
    wanted: &[String],
    buf: &mut Vec<u8>,
) -> Result<Option<MessageMeta>, BagError> {
    let mcap_err = |path: &Path, source| BagError::Mcap {
        path: path.to_path_buf(),
        source,
    };
    loop {
        let Some(event) = cur.reader.next_event() else {
            return Ok(None);
        };
        match event.map_err(|e| mcap_err(&cur.path, e))? {
            LinearReadEvent::ReadRequest(n) => {
                let dst = cur.reader.insert(n);
                let got = cur.file.read(dst).map_err(|source| BagError::Io {
                    path: cur.path.clone(),
                    source,
                })?;
                cur.reader.notify_read(got);
            }
            LinearReadEvent::Record { opcode, data } => match opcode {
                op::SCHEMA => {
                    if let mcap::records::Record::Schema { header, data } =
                        mcap::parse_record(opcode, data).map_err(|e| mcap_err(&cur.path, e))?
                    {
                        cur.schemas
                            .insert(header.id, (header.name, header.encoding, data.into_owned()));
                    }
                }
                op::CHANNEL => {
                    if let mcap::records::Record::Channel(c) =
                        mcap::parse_record(opcode, data).map_err(|e| mcap_err(&cur.path, e))?
                    {
                        let (sname, senc, stext) =
                            cur.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                        let id = match topics.iter().position(|t| {
                            t.name == c.topic
                                && t.schema_name == sname
                                && t.schema_encoding == senc
                                && t.message_encoding == c.message_encoding
                        }) {
                            Some(id) => id,
                            None => {
                                topics.push(Topic {
                                    name: c.topic,
                                    schema_name: sname,
                                    schema_encoding: senc,
                                    schema: stext,
                                    message_encoding: c.message_encoding,
                                    count: 0,
                                    checked: None,
                                });
                                topics.len() - 1
                            }
                        };
                        cur.channels.insert(c.id, id);
                    }
                }
                op::MESSAGE => {
                    // channel id u16, sequence u32, log time u64, publish time u64, then the data.
                    if data.len() < 22 {
                        return Err(mcap_err(&cur.path, McapError::UnexpectedEoc));
                    }
                    let channel = u16::from_le_bytes([data[0], data[1]]);
                    let mut lt = [0u8; 8];
                    lt.copy_from_slice(&data[6..14]);
                    let Some(&id) = cur.channels.get(&channel) else {
                        return Err(mcap_err(&cur.path, McapError::UnknownChannel(0, channel)));
                    };
                    let t = &mut topics[id];
                    let index = t.count;
                    t.count += 1;
                    if !wanted.is_empty() && !wanted.contains(&t.name) {
                        continue;
                    }
                    buf.clear();
                    buf.extend_from_slice(&data[22..]);
                    return Ok(Some(MessageMeta {
                        topic: id,
                        index,
                        log_time: u64::from_le_bytes(lt),
                    }));
                }
                _ => {}
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rosbag2_metadata_names_split_files_in_order() {
        let text = "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n  \
            duration:\n    nanoseconds: 100\n  relative_file_paths:\n    - drive_0.mcap\n    - \"drive_1.mcap\"\n  \
            files:\n    - path: drive_0.mcap\n      message_count: 3\n  compression_format: \"\"\n  compression_mode: \"\"\n";
        let m = parse_metadata(text).expect("metadata");
        assert_eq!(m.storage.as_deref(), Some("mcap"));
        assert_eq!(m.files, vec!["drive_0.mcap", "drive_1.mcap"]);
        assert_eq!(m.compression_mode.as_deref(), Some(""));
        let flow = parse_metadata("  relative_file_paths: [a_0.mcap, 'a_1.mcap']\n").expect("flow");
        assert_eq!(flow.files, vec!["a_0.mcap", "a_1.mcap"]);
        assert!(parse_metadata("relative_file_paths:\n  - ../../etc/passwd\n").is_err());
    }
}
