//! LCM log files (lcm-logger's format) in pure Rust, for the bench runner and tests.
//!
//! A log is a sequence of events, each big-endian:
//! `u32 sync (0xEDA1DA01) | i64 event number | i64 timestamp [µs] | i32 channel length |
//! i32 data length | channel bytes | data bytes`. This is what `lcm-logger` and liblcm's
//! `file://?mode=w` provider write. No liblcm call is involved, so a log can be read anywhere.
//!
//! The reader is strict: a bad sync word, an impossible length or a truncated event is an
//! error naming the file and byte offset (liblcm instead silently scans ahead for the next
//! sync word); corrupt lengths never cause a large allocation.

use std::fs::File;
use std::io::{self, BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use lcmtypes::{DecodeError, Message};

/// Marks the start of every event.
pub const SYNC_WORD: u32 = 0xEDA1_DA01;
/// Bytes before the channel name: sync, event number, timestamp, two lengths.
pub const EVENT_HEADER_LEN: usize = 4 + 8 + 8 + 4 + 4;
/// Longest channel name the reader accepts; longer means a corrupt header.
pub const MAX_LOG_CHANNEL_LEN: usize = 1024;
/// Largest payload the reader accepts (liblcm's message size limit).
pub const MAX_LOG_DATA_LEN: usize = crate::MAX_MESSAGE_SIZE;

/// One log event.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LogEvent {
    /// Position in the log, from 0 in steps of 1 when written by lcm-logger or [`LogWriter`].
    pub event_number: i64,
    /// Receive time [µs since the Unix epoch].
    pub timestamp: i64,
    /// Channel the message was received on.
    pub channel: String,
    /// The message bytes exactly as received.
    pub data: Vec<u8>,
}

impl LogEvent {
    /// Decodes the payload as `M`.
    pub fn decode<M: Message>(&self) -> Result<M, DecodeError> {
        M::decode(&self.data)
    }
}

/// What went wrong while reading or writing a log.
#[derive(Debug, thiserror::Error)]
pub enum LogErrorKind {
    /// The file could not be opened, read or written.
    #[error("I/O error: {0}")]
    Io(#[from] io::Error),
    /// The event does not start with [`SYNC_WORD`]: not a log, or corrupt.
    #[error("bad sync word {found:#010x} (expected 0xeda1da01)")]
    BadSync { found: u32 },
    /// The stream ended inside an event (e.g. a logger killed mid-write).
    #[error("file ends inside an event ({needed} more bytes expected)")]
    Truncated { needed: usize },
    /// Channel length outside 1..=[`MAX_LOG_CHANNEL_LEN`].
    #[error("invalid channel length {0}")]
    ChannelLength(i64),
    /// Data length negative or above [`MAX_LOG_DATA_LEN`].
    #[error("invalid data length {0}")]
    DataLength(i64),
    /// The channel bytes are not UTF-8.
    #[error("channel name is not UTF-8")]
    ChannelNotUtf8,
}

/// A log error with the file (when known) and the byte offset of the event concerned.
#[derive(Debug, thiserror::Error)]
#[error("{}: event at byte {offset}: {kind}", path.as_ref().map_or("<log>".into(), |p| p.display().to_string()))]
pub struct LogError {
    /// The log file, when the reader or writer was opened from a path.
    pub path: Option<PathBuf>,
    /// Byte offset of the start of the event concerned.
    pub offset: u64,
    /// What went wrong.
    #[source]
    pub kind: LogErrorKind,
}

/// Reads events from any byte stream.
#[derive(Debug)]
pub struct LogReader<R> {
    inner: R,
    path: Option<PathBuf>,
    offset: u64,
}

impl LogReader<BufReader<File>> {
    /// Opens a log file; errors name `path`.
    pub fn open(path: &Path) -> Result<Self, LogError> {
        let file = File::open(path).map_err(|e| LogError {
            path: Some(path.to_owned()),
            offset: 0,
            kind: LogErrorKind::Io(e),
        })?;
        Ok(LogReader {
            inner: BufReader::new(file),
            path: Some(path.to_owned()),
            offset: 0,
        })
    }
}

impl<R: Read> LogReader<R> {
    /// Reads from `inner` (errors carry no file name).
    pub fn new(inner: R) -> Self {
        LogReader {
            inner,
            path: None,
            offset: 0,
        }
    }

    /// Byte offset of the next event.
    pub fn offset(&self) -> u64 {
        self.offset
    }

    /// Reads the next event; `Ok(None)` at a clean end of the stream.
    pub fn read_event(&mut self) -> Result<Option<LogEvent>, LogError> {
        let mut ev = LogEvent::default();
        Ok(self.read_event_into(&mut ev)?.then_some(ev))
    }

    /// Reads the next event into `ev`, reusing its buffers; `Ok(false)` at a clean end.
    pub fn read_event_into(&mut self, ev: &mut LogEvent) -> Result<bool, LogError> {
        let start = self.offset;
        let err = |kind| LogError {
            path: self.path.clone(),
            offset: start,
            kind,
        };
        let mut head = [0u8; EVENT_HEADER_LEN];
        match read_full(&mut self.inner, &mut head).map_err(|e| err(e.into()))? {
            0 => return Ok(false),
            n if n < EVENT_HEADER_LEN => {
                return Err(err(LogErrorKind::Truncated {
                    needed: EVENT_HEADER_LEN - n,
                }));
            }
            _ => {}
        }
        let sync = u32::from_be_bytes(head[0..4].try_into().expect("4 bytes"));
        if sync != SYNC_WORD {
            return Err(err(LogErrorKind::BadSync { found: sync }));
        }
        let event_number = i64::from_be_bytes(head[4..12].try_into().expect("8 bytes"));
        let timestamp = i64::from_be_bytes(head[12..20].try_into().expect("8 bytes"));
        let chan_len = i32::from_be_bytes(head[20..24].try_into().expect("4 bytes"));
        let data_len = i32::from_be_bytes(head[24..28].try_into().expect("4 bytes"));
        let chan_len = usize::try_from(chan_len)
            .ok()
            .filter(|&n| (1..=MAX_LOG_CHANNEL_LEN).contains(&n))
            .ok_or_else(|| err(LogErrorKind::ChannelLength(chan_len.into())))?;
        let data_len = usize::try_from(data_len)
            .ok()
            .filter(|&n| n <= MAX_LOG_DATA_LEN)
            .ok_or_else(|| err(LogErrorKind::DataLength(data_len.into())))?;

        let mut chan = std::mem::take(&mut ev.channel).into_bytes();
        read_exact_growing(&mut self.inner, &mut chan, chan_len).map_err(&err)?;
        ev.channel = String::from_utf8(chan).map_err(|_| err(LogErrorKind::ChannelNotUtf8))?;
        read_exact_growing(&mut self.inner, &mut ev.data, data_len).map_err(&err)?;
        ev.event_number = event_number;
        ev.timestamp = timestamp;
        self.offset = start + (EVENT_HEADER_LEN + chan_len + data_len) as u64;
        Ok(true)
    }
}

impl<R: Read> Iterator for LogReader<R> {
    type Item = Result<LogEvent, LogError>;

    fn next(&mut self) -> Option<Self::Item> {
        self.read_event().transpose()
    }
}

/// Reads until `buf` is full or the stream ends; returns the bytes read.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// Fills `buf` with exactly `len` bytes, growing it only as bytes arrive, so a corrupt
/// length in a short file cannot allocate hundreds of megabytes.
fn read_exact_growing(
    r: &mut impl Read,
    buf: &mut Vec<u8>,
    len: usize,
) -> Result<(), LogErrorKind> {
    buf.clear();
    let got = r.by_ref().take(len as u64).read_to_end(buf)?;
    if got < len {
        return Err(LogErrorKind::Truncated { needed: len - got });
    }
    Ok(())
}

/// Writes events in lcm-logger's format, numbering them from 0.
#[derive(Debug)]
pub struct LogWriter<W: Write> {
    inner: W,
    path: Option<PathBuf>,
    next_event: i64,
    offset: u64,
}

impl LogWriter<BufWriter<File>> {
    /// Creates (truncates) a log file; errors name `path`.
    pub fn create(path: &Path) -> Result<Self, LogError> {
        let file = File::create(path).map_err(|e| LogError {
            path: Some(path.to_owned()),
            offset: 0,
            kind: LogErrorKind::Io(e),
        })?;
        Ok(LogWriter {
            inner: BufWriter::new(file),
            path: Some(path.to_owned()),
            next_event: 0,
            offset: 0,
        })
    }
}

impl<W: Write> LogWriter<W> {
    /// Writes to `inner`.
    pub fn new(inner: W) -> Self {
        LogWriter {
            inner,
            path: None,
            next_event: 0,
            offset: 0,
        }
    }

    /// Appends one event stamped `timestamp` (µs); returns its event number.
    pub fn write_event(
        &mut self,
        timestamp: i64,
        channel: &str,
        data: &[u8],
    ) -> Result<i64, LogError> {
        let err = |kind| LogError {
            path: self.path.clone(),
            offset: self.offset,
            kind,
        };
        if channel.is_empty() || channel.len() > MAX_LOG_CHANNEL_LEN {
            return Err(err(LogErrorKind::ChannelLength(channel.len() as i64)));
        }
        if data.len() > MAX_LOG_DATA_LEN {
            return Err(err(LogErrorKind::DataLength(data.len() as i64)));
        }
        let mut head = [0u8; EVENT_HEADER_LEN];
        head[0..4].copy_from_slice(&SYNC_WORD.to_be_bytes());
        head[4..12].copy_from_slice(&self.next_event.to_be_bytes());
        head[12..20].copy_from_slice(&timestamp.to_be_bytes());
        // Both lengths were bounded above, so they fit i32.
        head[20..24].copy_from_slice(&(channel.len() as i32).to_be_bytes());
        head[24..28].copy_from_slice(&(data.len() as i32).to_be_bytes());
        let write = |w: &mut W| -> io::Result<()> {
            w.write_all(&head)?;
            w.write_all(channel.as_bytes())?;
            w.write_all(data)
        };
        write(&mut self.inner).map_err(|e| err(e.into()))?;
        self.offset += (EVENT_HEADER_LEN + channel.len() + data.len()) as u64;
        let n = self.next_event;
        self.next_event += 1;
        Ok(n)
    }

    /// Encodes `msg` and appends it.
    pub fn write_message<M: Message>(
        &mut self,
        timestamp: i64,
        channel: &str,
        msg: &M,
    ) -> Result<i64, LogError> {
        let data = msg.encode_to_vec().map_err(|e| LogError {
            path: self.path.clone(),
            offset: self.offset,
            kind: LogErrorKind::Io(io::Error::new(io::ErrorKind::InvalidInput, e.to_string())),
        })?;
        self.write_event(timestamp, channel, &data)
    }

    /// Flushes buffered events to the underlying writer.
    pub fn flush(&mut self) -> Result<(), LogError> {
        self.inner.flush().map_err(|e| LogError {
            path: self.path.clone(),
            offset: self.offset,
            kind: e.into(),
        })
    }

    /// Flushes and returns the underlying writer.
    pub fn into_inner(mut self) -> Result<W, LogError> {
        self.flush()?;
        Ok(self.inner)
    }
}
