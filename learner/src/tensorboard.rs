//! TensorBoard event files: what `tensorboard --logdir runs/<name>` reads.
//!
//! A TensorBoard log is a TFRecord file of `tensorflow.Event` protobufs. Each record is
//! `u64 length | u32 masked CRC-32C(length) | data | u32 masked CRC-32C(data)` (little-endian;
//! masked = `((crc >> 15) | (crc << 17)) + 0xa282ead8`), and the first event carries the file
//! version `brain.Event:2`. The messages are the few fields of `event.proto` and
//! `summary.proto` a scalar log needs, declared with `prost`'s derive (field numbers and types
//! as in TensorFlow's files) — no crate on crates.io writes this format and is maintained
//! (`tensorboard-rs`, the one there is, was left in 2022 on protobuf 2), so the framing is
//! here, the encoding is prost's and the checksum is the `crc` crate's CRC-32/ISCSI.
//!
//! A resumed run writes a new file whose first event after the version is a `SessionLog`
//! START at the resumed step: TensorBoard then drops the events at or after that step from
//! earlier files (updates lost with a killed process), so the step axis never goes back.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// `tensorflow.Event` (event.proto): wall time, step, and one of a few payloads (field
/// numbers checked against TensorBoard's own `event_pb2` descriptors: file_version 3,
/// summary 5, session_log 7).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Event {
    /// Seconds since the Unix epoch.
    #[prost(double, tag = "1")]
    pub wall_time: f64,
    /// The global step (our iteration).
    #[prost(int64, tag = "2")]
    pub step: i64,
    /// What the event carries.
    #[prost(oneof = "What", tags = "3, 5, 7")]
    pub what: Option<What>,
}

/// `Event.what`.
#[derive(Clone, PartialEq, prost::Oneof)]
pub enum What {
    /// `file_version`: `brain.Event:2` in the first event of a file.
    #[prost(string, tag = "3")]
    FileVersion(String),
    /// `summary`: scalars.
    #[prost(message, tag = "5")]
    Summary(Summary),
    /// `session_log`: a START tells readers to drop later-stepped events of earlier files.
    #[prost(message, tag = "7")]
    SessionLog(SessionLog),
}

/// `tensorflow.Summary` (summary.proto).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Summary {
    /// The values.
    #[prost(message, repeated, tag = "1")]
    pub value: Vec<SummaryValue>,
}

/// `tensorflow.Summary.Value` with the `simple_value` case (a scalar).
#[derive(Clone, PartialEq, prost::Message)]
pub struct SummaryValue {
    /// The chart's name, e.g. `Loss/value_function`.
    #[prost(string, tag = "1")]
    pub tag: String,
    /// `simple_value`.
    #[prost(float, optional, tag = "2")]
    pub simple_value: Option<f32>,
}

/// `tensorflow.SessionLog` (event.proto).
#[derive(Clone, PartialEq, prost::Message)]
pub struct SessionLog {
    /// `SessionStatus`: 1 = START.
    #[prost(int32, tag = "1")]
    pub status: i32,
}

const SESSION_START: i32 = 1;

/// TFRecord's masked CRC-32C.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    const CASTAGNOLI: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);
    let c = CASTAGNOLI.checksum(data);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

/// Appends TFRecord-framed events to one file.
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
    buf: Vec<u8>,
}

impl EventWriter {
    /// Creates `dir/events.out.tfevents.<unix seconds>.<host>.<nanoseconds>.<pid>` (TensorBoard
    /// reads the files of a folder in name order, which this makes the order they were
    /// written in) with its file-version event. `resumed_at` adds a session START at that
    /// step: readers drop the earlier files' events at that step and later.
    pub fn create(dir: &Path, resumed_at: Option<u64>) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let since_epoch = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
        let now = since_epoch.as_secs_f64();
        let name = format!(
            "events.out.tfevents.{:010}.{}.{:09}.{}",
            since_epoch.as_secs(),
            hostname(),
            since_epoch.subsec_nanos(),
            std::process::id()
        );
        let path = dir.join(name);
        let out = BufWriter::new(std::fs::OpenOptions::new().create_new(true).write(true).open(&path)?);
        let mut w = Self { out, path, buf: Vec::with_capacity(4096) };
        w.write(&Event { wall_time: now, step: 0, what: Some(What::FileVersion("brain.Event:2".into())) })?;
        if let Some(step) = resumed_at {
            w.write(&Event { wall_time: now, step: step as i64, what: Some(What::SessionLog(SessionLog { status: SESSION_START })) })?;
        }
        w.out.flush()?;
        Ok(w)
    }

    /// One event of scalars at `step`; non-finite values are left out (TensorBoard would draw
    /// them as gaps anyway, and a NaN loss is in `metrics.csv`). Flushed, so a reader sees it
    /// at once.
    pub fn scalars(&mut self, step: u64, values: &[(&str, f64)]) -> std::io::Result<()> {
        let value = values
            .iter()
            .filter(|(_, v)| v.is_finite())
            .map(|&(tag, v)| SummaryValue { tag: tag.to_string(), simple_value: Some(v as f32) })
            .collect();
        self.write(&Event { wall_time: now_s(), step: step as i64, what: Some(What::Summary(Summary { value })) })?;
        self.out.flush()
    }

    fn write(&mut self, e: &Event) -> std::io::Result<()> {
        self.buf.clear();
        prost::Message::encode(e, &mut self.buf).map_err(std::io::Error::other)?;
        let len = (self.buf.len() as u64).to_le_bytes();
        self.out.write_all(&len)?;
        self.out.write_all(&masked_crc32c(&len).to_le_bytes())?;
        self.out.write_all(&self.buf)?;
        self.out.write_all(&masked_crc32c(&self.buf).to_le_bytes())
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

fn now_s() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

fn hostname() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the buffer is valid for its length; gethostname NUL-terminates within it or fails.
    let ok = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) } == 0;
    let end = buf.iter().position(|&b| b == 0).unwrap_or(0);
    let name = if ok { String::from_utf8_lossy(&buf[..end]).into_owned() } else { String::new() };
    let clean: String = name.chars().filter(|c| c.is_ascii_alphanumeric() || *c == '-' || *c == '_').collect();
    if clean.is_empty() {
        "localhost".into()
    } else {
        clean
    }
}

/// Reads the events of a file back, checking both CRCs of every record (for tests and for
/// anyone who wants the numbers without TensorBoard).
pub fn read_events(path: &Path) -> std::io::Result<Vec<Event>> {
    let bytes = std::fs::read(path)?;
    let bad = |what: String| std::io::Error::new(std::io::ErrorKind::InvalidData, format!("{}: {what}", path.display()));
    let mut events = Vec::new();
    let mut at = 0usize;
    while at < bytes.len() {
        let head = bytes.get(at..at + 12).ok_or_else(|| bad(format!("torn record header at byte {at}")))?;
        let (len_bytes, len_crc) = head.split_at(8);
        if masked_crc32c(len_bytes) != u32::from_le_bytes(len_crc.try_into().expect("4 bytes")) {
            return Err(bad(format!("length CRC mismatch at byte {at}")));
        }
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes"));
        let len = usize::try_from(len)
            .ok()
            .filter(|&l| l <= bytes.len() - at - 12)
            .ok_or_else(|| bad(format!("record of {len} bytes at byte {at}")))?;
        let data = bytes.get(at + 12..at + 12 + len).ok_or_else(|| bad(format!("torn record at byte {at}")))?;
        let crc = bytes.get(at + 12 + len..at + 16 + len).ok_or_else(|| bad(format!("torn record CRC at byte {at}")))?;
        if masked_crc32c(data) != u32::from_le_bytes(crc.try_into().expect("4 bytes")) {
            return Err(bad(format!("data CRC mismatch at byte {at}")));
        }
        events.push(<Event as prost::Message>::decode(data).map_err(|e| bad(e.to_string()))?);
        at += 16 + len;
    }
    Ok(events)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::manual_rotate)] // TensorFlow's formula, written as TensorFlow writes it
    fn masked_crc32c_matches_tensorflow() {
        // CRC-32C("123456789") = 0xE3069283 (the check value of CRC-32/ISCSI).
        assert_eq!(crc::Crc::<u32>::new(&crc::CRC_32_ISCSI).checksum(b"123456789"), 0xE306_9283);
        // TensorFlow's masking of it: ((c >> 15) | (c << 17)) + 0xa282ead8.
        let c = 0xE306_9283u32;
        assert_eq!(masked_crc32c(b"123456789"), ((c >> 15) | (c << 17)).wrapping_add(0xa282_ead8));
        // RFC 3720's test vectors for CRC-32C: 32 zero bytes, 32 bytes of 0xff.
        let crc = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);
        assert_eq!((crc.checksum(&[0u8; 32]), crc.checksum(&[0xffu8; 32])), (0x8A91_36AA, 0x62A8_AB43));
    }

    #[test]
    fn events_read_back_and_a_flipped_byte_is_caught() {
        let dir = std::env::temp_dir().join(format!("liftrl-tb-{}", std::process::id()));
        let mut w = EventWriter::create(&dir, Some(7)).unwrap();
        w.scalars(8, &[("Loss/surrogate", -0.25), ("Metrics/success", f64::NAN), ("Perf/total_fps", 1e4)]).unwrap();
        let path = w.path().to_path_buf();
        drop(w);
        let ev = read_events(&path).unwrap();
        assert_eq!(ev.len(), 3);
        assert_eq!(ev[0].what, Some(What::FileVersion("brain.Event:2".into())));
        assert_eq!((ev[1].step, ev[1].what.clone()), (7, Some(What::SessionLog(SessionLog { status: 1 }))));
        let Some(What::Summary(s)) = &ev[2].what else { panic!("{:?}", ev[2]) };
        let got: Vec<(&str, f32)> = s.value.iter().map(|v| (v.tag.as_str(), v.simple_value.unwrap())).collect();
        assert_eq!(got, vec![("Loss/surrogate", -0.25), ("Perf/total_fps", 1e4)], "the NaN is left out");
        assert_eq!(ev[2].step, 8);
        let mut bytes = std::fs::read(&path).unwrap();
        let n = bytes.len();
        bytes[n - 6] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        assert!(read_events(&path).unwrap_err().to_string().contains("CRC"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
