//! What a supervised process keeps on disk to survive a crash: append-only record logs (fusion's
//! journal, ingest's outbox, the planner's plan log, the recorder's journal) and state files
//! replaced atomically (fusion's checkpoint, the executor's flight state).
//!
//! Log file: a 16-byte header (`TIPPLOG\0`, a 4-byte kind, format version u32 LE), then records
//! of `len u32 | payload crc32 u32 | header crc32 u32 | payload` (little-endian; the header crc
//! covers the first 8 bytes). A crash can only cut the last record short: a tail shorter than its
//! header says is a torn write, dropped with a warning (it was never acknowledged, because
//! acknowledgements follow the write). A complete record whose checksums fail is corruption and
//! an error naming the file, the record and its byte offset.
//!
//! State file: `TIPPSTAT`, kind, version, payload length u64, payload crc32, payload; written to
//! a temporary file, synced, renamed over the old one, and the directory synced.
//!
//! Payloads are bincode 2 (standard config) of serde types.

use anyhow::{Context as _, bail};
use serde::Serialize;
use serde::de::DeserializeOwned;
use std::fs::{File, OpenOptions};
use std::io::{Read as _, Seek as _, SeekFrom, Write as _};
use std::path::{Path, PathBuf};
use terrain_msgs::{NOTE_BYTES, PlanHeader};

const LOG_MAGIC: &[u8; 8] = b"TIPPLOG\0";
const STATE_MAGIC: &[u8; 8] = b"TIPPSTAT";
const LOG_HEADER: usize = 16;
const RECORD_HEADER: usize = 12;
/// Format version of every durable file; a file of another version is refused.
pub const FORMAT_VERSION: u32 = 2;
/// Largest record or state payload accepted (a covariance of n = 6400 is 328 MB).
const MAX_PAYLOAD: u64 = 1 << 31;

fn bincode_config() -> bincode::config::Configuration {
    bincode::config::standard()
}

pub fn encode<T: Serialize>(value: &T) -> anyhow::Result<Vec<u8>> {
    Ok(bincode::serde::encode_to_vec(value, bincode_config())?)
}

fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, String> {
    match bincode::serde::decode_from_slice(bytes, bincode_config()) {
        Ok((v, used)) if used == bytes.len() => Ok(v),
        Ok((_, used)) => Err(format!("{} trailing bytes", bytes.len() - used)),
        Err(e) => Err(e.to_string()),
    }
}

fn kind_text(kind: &[u8]) -> String {
    String::from_utf8_lossy(kind).into_owned()
}

/// What reading a log found.
#[derive(Debug)]
pub struct LogContents<T> {
    pub records: Vec<T>,
    /// Bytes of a torn last record that were dropped (0 if none).
    pub torn_bytes: u64,
    /// Length of the valid part: appending continues here.
    valid_len: u64,
}

/// Reads a whole log. A missing file is an empty log.
pub fn read_log<T: DeserializeOwned>(
    path: &Path,
    kind: &[u8; 4],
) -> anyhow::Result<LogContents<T>> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Ok(LogContents {
                records: Vec::new(),
                torn_bytes: 0,
                valid_len: 0,
            });
        }
        Err(e) => return Err(e).with_context(|| format!("read {}", path.display())),
    };
    parse_log(&bytes, kind).with_context(|| format!("log {}", path.display()))
}

/// Parses log bytes (see the module docs); the error names the record and offset.
pub fn parse_log<T: DeserializeOwned>(
    bytes: &[u8],
    kind: &[u8; 4],
) -> anyhow::Result<LogContents<T>> {
    if bytes.len() < LOG_HEADER {
        // A crash while the header itself was written: nothing was ever recorded.
        return Ok(LogContents {
            records: Vec::new(),
            torn_bytes: bytes.len() as u64,
            valid_len: 0,
        });
    }
    check_preamble(bytes, LOG_MAGIC, "log", kind)?;
    let mut records = Vec::new();
    let mut at = LOG_HEADER;
    loop {
        let rest = &bytes[at..];
        if rest.is_empty() {
            break;
        }
        if rest.len() < RECORD_HEADER {
            return Ok(LogContents {
                records,
                torn_bytes: rest.len() as u64,
                valid_len: at as u64,
            });
        }
        let index = records.len();
        let len = u32::from_le_bytes(rest[0..4].try_into().expect("4 bytes")) as usize;
        let crc = u32::from_le_bytes(rest[4..8].try_into().expect("4 bytes"));
        let header_crc = u32::from_le_bytes(rest[8..12].try_into().expect("4 bytes"));
        if crc32fast::hash(&rest[..8]) != header_crc {
            bail!("record {index} at byte {at}: header checksum mismatch (corrupted)");
        }
        if rest.len() < RECORD_HEADER + len {
            return Ok(LogContents {
                records,
                torn_bytes: rest.len() as u64,
                valid_len: at as u64,
            });
        }
        let payload = &rest[RECORD_HEADER..RECORD_HEADER + len];
        if crc32fast::hash(payload) != crc {
            bail!("record {index} at byte {at}: payload checksum mismatch (corrupted)");
        }
        let record = decode(payload)
            .map_err(|e| anyhow::anyhow!("record {index} at byte {at}: undecodable: {e}"))?;
        records.push(record);
        at += RECORD_HEADER + len;
    }
    Ok(LogContents {
        records,
        torn_bytes: 0,
        valid_len: at as u64,
    })
}

/// Appends records to a log.
pub struct LogWriter {
    file: File,
    path: PathBuf,
    kind: [u8; 4],
    sync: bool,
    pub records: u64,
}

impl LogWriter {
    /// Opens (or creates) a log, reads what it holds, drops a torn tail, and positions for
    /// appending.
    pub fn open<T: DeserializeOwned>(
        path: &Path,
        kind: &[u8; 4],
        sync: bool,
    ) -> anyhow::Result<(Self, LogContents<T>)> {
        let contents: LogContents<T> = read_log(path, kind)?;
        if contents.torn_bytes > 0 {
            tracing::warn!(
                "{}: dropped a torn last record ({} bytes) left by a crash",
                path.display(),
                contents.torn_bytes
            );
        }
        let mut file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(path)
            .with_context(|| format!("open {}", path.display()))?;
        file.set_len(contents.valid_len)
            .with_context(|| format!("truncate {}", path.display()))?;
        file.seek(SeekFrom::End(0))?;
        if contents.valid_len == 0 {
            file.write_all(&preamble(LOG_MAGIC, kind))
                .with_context(|| format!("write {}", path.display()))?;
        }
        let writer = Self {
            file,
            path: path.to_path_buf(),
            kind: *kind,
            sync,
            records: contents.records.len() as u64,
        };
        Ok((writer, contents))
    }

    /// Appends one record with a single write; synced to disk if the log was opened so.
    pub fn append<T: Serialize>(&mut self, record: &T) -> anyhow::Result<()> {
        let buf = frame_record(&self.path, record)?;
        let before = self.file.stream_position()?;
        if let Err(e) = self.file.write_all(&buf) {
            // A full disk can take part of the record: cut it (a reader would drop it anyway).
            let _ = self.file.set_len(before);
            let _ = self.file.seek(SeekFrom::Start(before));
            return Err(e).with_context(|| format!("append to {}", self.path.display()));
        }
        if self.sync {
            self.file
                .sync_data()
                .with_context(|| format!("sync {}", self.path.display()))?;
        }
        self.records += 1;
        Ok(())
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Replaces the whole log by `records` (compaction): written to a temporary file, synced
    /// when the log is, renamed over the log, and appending continues after them. A crash
    /// leaves either the old log or the new one, never a mix.
    pub fn compact<T: Serialize>(&mut self, records: &[T]) -> anyhow::Result<()> {
        let kind: [u8; 4] = self.kind;
        let mut bytes = preamble(LOG_MAGIC, &kind).to_vec();
        for r in records {
            bytes.extend_from_slice(&frame_record(&self.path, r)?);
        }
        let tmp = self.path.with_extension("compact");
        {
            let mut f = File::create(&tmp).with_context(|| format!("create {}", tmp.display()))?;
            f.write_all(&bytes)
                .with_context(|| format!("write {}", tmp.display()))?;
            if self.sync {
                f.sync_all()
                    .with_context(|| format!("sync {}", tmp.display()))?;
            }
        }
        std::fs::rename(&tmp, &self.path)
            .with_context(|| format!("rename {} to {}", tmp.display(), self.path.display()))?;
        if self.sync
            && let Some(dir) = self.path.parent()
        {
            File::open(dir).and_then(|d| d.sync_all()).ok();
        }
        let mut file = OpenOptions::new()
            .append(true)
            .open(&self.path)
            .with_context(|| format!("open {}", self.path.display()))?;
        file.seek(SeekFrom::End(0))?;
        self.file = file;
        self.records = records.len() as u64;
        Ok(())
    }

    /// Bytes the log holds now.
    pub fn len_bytes(&self) -> u64 {
        self.file.metadata().map(|m| m.len()).unwrap_or(0)
    }
}

/// One record as it is laid out in a log: length, checksums, payload.
fn frame_record<T: Serialize>(path: &Path, record: &T) -> anyhow::Result<Vec<u8>> {
    let payload = encode(record)?;
    if payload.len() as u64 > MAX_PAYLOAD {
        bail!(
            "{}: record of {} bytes is too large",
            path.display(),
            payload.len()
        );
    }
    let mut buf = Vec::with_capacity(RECORD_HEADER + payload.len());
    buf.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    buf.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    let header_crc = crc32fast::hash(&buf[..8]);
    buf.extend_from_slice(&header_crc.to_le_bytes());
    buf.extend_from_slice(&payload);
    Ok(buf)
}

/// Replaces a state file atomically: temporary file, sync, rename, sync of the directory.
pub fn write_state<T: Serialize>(
    path: &Path,
    kind: &[u8; 4],
    value: &T,
    sync: bool,
) -> anyhow::Result<()> {
    let payload = encode(value)?;
    let mut bytes = Vec::with_capacity(28 + payload.len());
    bytes.extend_from_slice(&preamble(STATE_MAGIC, kind));
    bytes.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    bytes.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    bytes.extend_from_slice(&payload);
    let tmp = path.with_extension("tmp");
    {
        let mut f = File::create(&tmp).with_context(|| format!("create {}", tmp.display()))?;
        f.write_all(&bytes)
            .with_context(|| format!("write {}", tmp.display()))?;
        if sync {
            f.sync_all()
                .with_context(|| format!("sync {}", tmp.display()))?;
        }
    }
    std::fs::rename(&tmp, path)
        .with_context(|| format!("rename {} to {}", tmp.display(), path.display()))?;
    if sync && let Some(dir) = path.parent() {
        File::open(dir).and_then(|d| d.sync_all()).ok();
    }
    Ok(())
}

/// Reads a state file: Ok(None) if there is none; an error naming the file and the defect if
/// it is truncated, corrupted or of another version.
pub fn read_state<T: DeserializeOwned>(path: &Path, kind: &[u8; 4]) -> anyhow::Result<Option<T>> {
    let mut bytes = Vec::new();
    match File::open(path) {
        Ok(mut f) => {
            f.read_to_end(&mut bytes)
                .with_context(|| format!("read {}", path.display()))?;
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("open {}", path.display())),
    }
    parse_state(&bytes, kind)
        .map(Some)
        .with_context(|| format!("state file {}", path.display()))
}

/// The 16 bytes both formats start with: magic, kind, format version (u32 LE).
fn preamble(magic: &[u8; 8], kind: &[u8; 4]) -> [u8; 16] {
    let mut p = [0; 16];
    p[..8].copy_from_slice(magic);
    p[8..12].copy_from_slice(kind);
    p[12..].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    p
}

/// Checks [`preamble`] of a file at least 16 bytes long; `what` names the format in errors.
fn check_preamble(bytes: &[u8], magic: &[u8; 8], what: &str, kind: &[u8; 4]) -> anyhow::Result<()> {
    if &bytes[..8] != magic {
        bail!(
            "not a terrain-ipp {what} (starts with {:02x?}, expected {:02x?})",
            &bytes[..8],
            magic
        );
    }
    if &bytes[8..12] != kind {
        bail!(
            "{what} kind `{}`, expected `{}`",
            kind_text(&bytes[8..12]),
            kind_text(kind)
        );
    }
    let version = u32::from_le_bytes([bytes[12], bytes[13], bytes[14], bytes[15]]);
    if version != FORMAT_VERSION {
        bail!("format version {version}, this build reads version {FORMAT_VERSION}");
    }
    Ok(())
}

pub fn parse_state<T: DeserializeOwned>(bytes: &[u8], kind: &[u8; 4]) -> anyhow::Result<T> {
    if bytes.len() < 28 {
        bail!(
            "truncated: {} bytes, shorter than its 28-byte header",
            bytes.len()
        );
    }
    check_preamble(bytes, STATE_MAGIC, "state file", kind)?;
    let len = u64::from_le_bytes(bytes[16..24].try_into().expect("8 bytes"));
    let crc = u32::from_le_bytes(bytes[24..28].try_into().expect("4 bytes"));
    let payload = &bytes[28..];
    if len > MAX_PAYLOAD || payload.len() as u64 != len {
        bail!(
            "truncated or padded: header says {len} payload bytes, file holds {}",
            payload.len()
        );
    }
    if crc32fast::hash(payload) != crc {
        bail!("payload checksum mismatch (corrupted)");
    }
    decode(payload).map_err(|e| anyhow::anyhow!("undecodable payload: {e}"))
}

/// Length of a plan header in the durable logs ([`plan_header_to_words`]).
pub const PLAN_HEADER_WORDS: usize = 20 + NOTE_BYTES / 8;

/// A plan header as 64-bit words (f64 by their bits), as the planner's plan log and the
/// recorder's journal keep it.
pub fn plan_header_to_words(h: &PlanHeader) -> Vec<u64> {
    let mut w = vec![
        u64::from(h.contract) | (u64::from(h.last) << 32),
        h.plan,
        h.waypoints,
        h.lattice_waypoints,
        h.segments,
        h.coeffs,
        h.derivative,
        h.snapshot_version,
        h.snapshot_newest,
        h.evaluations,
        h.lattice_evaluations,
    ];
    w.extend(
        [
            h.objective,
            h.lattice_objective,
            h.gain,
            h.precompute_s,
            h.lattice_s,
            h.optimise_s,
            h.planning_s,
        ]
        .map(f64::to_bits),
    );
    w.extend([h.snapshot_capture_ns, h.published_ns]);
    w.extend(
        h.note
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes"))),
    );
    w
}

/// Inverse of [`plan_header_to_words`]; None if the word count is wrong.
pub fn plan_header_from_words(w: &[u64]) -> Option<PlanHeader> {
    if w.len() != PLAN_HEADER_WORDS {
        return None;
    }
    let f = |i: usize| f64::from_bits(w[i]);
    let mut note = [0u8; NOTE_BYTES];
    for (chunk, word) in note.chunks_exact_mut(8).zip(&w[20..]) {
        chunk.copy_from_slice(&word.to_le_bytes());
    }
    Some(PlanHeader {
        contract: w[0] as u32,
        last: (w[0] >> 32) as u32,
        plan: w[1],
        waypoints: w[2],
        lattice_waypoints: w[3],
        segments: w[4],
        coeffs: w[5],
        derivative: w[6],
        snapshot_version: w[7],
        snapshot_newest: w[8],
        evaluations: w[9],
        lattice_evaluations: w[10],
        objective: f(11),
        lattice_objective: f(12),
        gain: f(13),
        precompute_s: f(14),
        lattice_s: f(15),
        optimise_s: f(16),
        planning_s: f(17),
        snapshot_capture_ns: w[18],
        published_ns: w[19],
        note,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("tipp-durable-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn logs_round_trip_and_drop_only_a_torn_tail() {
        let d = scratch("log");
        let p = d.join("j.bin");
        {
            let (mut w, c) = LogWriter::open::<(u64, Vec<f64>)>(&p, b"TEST", false).unwrap();
            assert!(c.records.is_empty());
            for k in 0..5u64 {
                w.append(&(k, vec![k as f64; 3])).unwrap();
            }
        }
        let full = std::fs::read(&p).unwrap();
        let c: LogContents<(u64, Vec<f64>)> = read_log(&p, b"TEST").unwrap();
        assert_eq!(c.records.len(), 5);
        assert_eq!(c.records[4], (4, vec![4.0; 3]));
        // Cut anywhere inside the last record: the first four survive, the tail is dropped.
        let last_start = {
            let mut at = LOG_HEADER;
            for _ in 0..4 {
                let len = u32::from_le_bytes(full[at..at + 4].try_into().unwrap()) as usize;
                at += RECORD_HEADER + len;
            }
            at
        };
        for cut in last_start + 1..full.len() {
            let c: LogContents<(u64, Vec<f64>)> = parse_log(&full[..cut], b"TEST").unwrap();
            assert_eq!(c.records.len(), 4, "cut at {cut}");
            assert_eq!(c.torn_bytes as usize, cut - last_start);
        }
        // Reopening after a torn write truncates and appends after the good records.
        std::fs::write(&p, &full[..full.len() - 3]).unwrap();
        {
            let (mut w, c) = LogWriter::open::<(u64, Vec<f64>)>(&p, b"TEST", false).unwrap();
            assert_eq!(c.records.len(), 4);
            w.append(&(9u64, Vec::<f64>::new())).unwrap();
        }
        let c: LogContents<(u64, Vec<f64>)> = read_log(&p, b"TEST").unwrap();
        assert_eq!(c.records.len(), 5);
        assert_eq!(c.records[4], (9, vec![]));
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_compacted_log_holds_what_it_was_given_and_appends_after_it() {
        let d = scratch("compact");
        let path = d.join("log.bin");
        let (mut w, _) = LogWriter::open::<u64>(&path, b"TEST", false).unwrap();
        for v in 0..10u64 {
            w.append(&v).unwrap();
        }
        let before = w.len_bytes();
        w.compact(&[7u64, 8, 9]).unwrap();
        assert!(w.len_bytes() < before);
        assert_eq!(w.records, 3);
        w.append(&10u64).unwrap();
        drop(w);
        let (w, c) = LogWriter::open::<u64>(&path, b"TEST", false).unwrap();
        assert_eq!(c.records, vec![7, 8, 9, 10]);
        assert_eq!(c.torn_bytes, 0);
        assert_eq!(w.records, 4);
        assert!(!path.with_extension("compact").exists());
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn corrupted_or_foreign_logs_are_errors_naming_the_place() {
        let d = scratch("bad");
        let p = d.join("j.bin");
        {
            let (mut w, _) = LogWriter::open::<u64>(&p, b"TEST", false).unwrap();
            for k in 0..3u64 {
                w.append(&k).unwrap();
            }
        }
        let good = std::fs::read(&p).unwrap();
        // Flip a byte of the second record's payload.
        let second = LOG_HEADER + RECORD_HEADER + 1;
        let mut bad = good.clone();
        bad[second + RECORD_HEADER] ^= 0xff;
        let e = format!("{:#}", parse_log::<u64>(&bad, b"TEST").unwrap_err());
        assert!(e.contains(&format!("record 1 at byte {second}")), "{e}");
        let mut bad = good.clone();
        bad[second] ^= 0x01;
        let e = format!("{:#}", parse_log::<u64>(&bad, b"TEST").unwrap_err());
        assert!(e.contains("header checksum"), "{e}");
        let e = format!("{:#}", parse_log::<u64>(&good, b"OTHR").unwrap_err());
        assert!(e.contains("kind `TEST`, expected `OTHR`"), "{e}");
        let mut other = good.clone();
        other[12] = FORMAT_VERSION as u8 + 1;
        let e = format!("{:#}", parse_log::<u64>(&other, b"TEST").unwrap_err());
        assert!(
            e.contains(&format!("format version {}", FORMAT_VERSION + 1)),
            "{e}"
        );
        let e = format!(
            "{:#}",
            parse_log::<u64>(b"garbage garbage!", b"TEST").unwrap_err()
        );
        assert!(e.contains("not a terrain-ipp log"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn state_files_are_replaced_whole_and_checked() {
        let d = scratch("state");
        let p = d.join("s.bin");
        assert!(read_state::<Vec<f64>>(&p, b"STAT").unwrap().is_none());
        write_state(&p, b"STAT", &vec![1.0f64, 2.0], true).unwrap();
        write_state(&p, b"STAT", &vec![3.0f64], true).unwrap();
        assert_eq!(
            read_state::<Vec<f64>>(&p, b"STAT").unwrap(),
            Some(vec![3.0])
        );
        let good = std::fs::read(&p).unwrap();
        for cut in [0, 10, 27, good.len() - 1] {
            let e = format!(
                "{:#}",
                parse_state::<Vec<f64>>(&good[..cut], b"STAT").unwrap_err()
            );
            assert!(e.contains("truncated"), "cut {cut}: {e}");
        }
        let mut bad = good.clone();
        *bad.last_mut().unwrap() ^= 0x40;
        let e = format!("{:#}", parse_state::<Vec<f64>>(&bad, b"STAT").unwrap_err());
        assert!(e.contains("checksum"), "{e}");
        let mut v = good.clone();
        v[12] = 7;
        let e = format!("{:#}", parse_state::<Vec<f64>>(&v, b"STAT").unwrap_err());
        assert!(e.contains("format version 7"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn plan_headers_round_trip_through_words() {
        let mut h = PlanHeader {
            last: 1,
            plan: 4,
            waypoints: 2,
            lattice_waypoints: 1,
            segments: 1,
            coeffs: 4,
            derivative: 2,
            objective: -1.5,
            gain: f64::NAN,
            published_ns: 99,
            ..PlanHeader::default()
        };
        h.set_note("fallback: lattice");
        let words = plan_header_to_words(&h);
        assert_eq!(words.len(), PLAN_HEADER_WORDS);
        let back = plan_header_from_words(&words).unwrap();
        assert_eq!(plan_header_to_words(&back), words);
        assert_eq!(back.note_text().as_deref(), Some("fallback: lattice"));
        assert_eq!((back.last, back.plan, back.published_ns), (1, 4, 99));
        (h.gain, h.lattice_objective) = (0.0, 0.0);
        assert_eq!(plan_header_from_words(&plan_header_to_words(&h)), Some(h));
        assert_eq!(plan_header_from_words(&words[1..]), None);
    }
}
