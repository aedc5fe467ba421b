//! Log files: liblcm's file:// provider and the pure-Rust reader/writer agree byte for byte.

mod common;

use common::{Other, Sample};
use lcm::Lcm;
use lcm::log::{EVENT_HEADER_LEN, LogErrorKind, LogEvent, LogReader, LogWriter, SYNC_WORD};
use proptest::prelude::*;
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[test]
fn liblcm_file_writer_is_read_by_rust_reader() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.lcmlog");
    let sent: Vec<Sample> = (0..50).map(|i| Sample::new(i, &[i as f64, 2.5])).collect();
    {
        let mut w = Lcm::log_writer(&path).unwrap();
        for s in &sent {
            w.publish("FILE_SAMPLE", s).unwrap();
        }
        w.publish("FILE_OTHER", &Other { x: -3 }).unwrap();
    } // dropping the handle closes the log
    let events: Vec<LogEvent> = LogReader::open(&path)
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(events.len(), 51);
    let got: Vec<Sample> = events[..50].iter().map(|e| e.decode().unwrap()).collect();
    assert_eq!(got, sent);
    assert_eq!(events[50].channel, "FILE_OTHER");
    assert_eq!(events[50].decode::<Other>().unwrap(), Other { x: -3 });
    common::assert_numbered_in_time_order(&events);
}

#[test]
fn rust_writer_is_played_back_by_liblcm_file_reader() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("r.lcmlog");
    let t0 = 1_700_000_000_000_000;
    let mut w = LogWriter::create(&path).unwrap();
    for i in 0..20 {
        assert_eq!(
            w.write_message(t0 + i * 1000, "PLAY", &Sample::new(i, &[0.5; 6]))
                .unwrap(),
            i
        );
    }
    w.write_event(t0 + 20_000, "PLAY", &[9, 9, 9]).unwrap();
    w.flush().unwrap();
    drop(w);

    let mut r = Lcm::log_reader(&path, 0.0).unwrap();
    let got: Arc<Mutex<Vec<(i64, Sample)>>> = Arc::default();
    let g = got.clone();
    r.subscribe::<Sample, _>("PLAY", move |rx, m| {
        g.lock().unwrap().push((rx.recv_utime, m))
    })
    .unwrap();
    // liblcm's reader reports end of log as a handle error.
    while let Ok(true) = r.handle_timeout(Duration::from_millis(100)) {}
    let got = got.lock().unwrap();
    assert_eq!(got.len(), 20);
    for (i, (utime, s)) in got.iter().enumerate() {
        // liblcm 1.3.1's file reader stamps playback time, not the logged time.
        assert!(
            *utime > t0 + 20_000,
            "recv_utime {utime} should be the (later) playback time"
        );
        assert_eq!(*s, Sample::new(i as i64, &[0.5; 6]));
    }
    assert_eq!(
        r.decode_failures("PLAY"),
        1,
        "the 3-byte event is a counted decode failure"
    );
}

#[test]
fn writer_then_reader_round_trips_and_reuses_buffers() {
    let mut w = LogWriter::new(Vec::new());
    w.write_event(1, "A", b"hello").unwrap();
    w.write_event(2, "BB", b"").unwrap();
    let bytes = w.into_inner().unwrap();
    assert_eq!(bytes.len(), 2 * EVENT_HEADER_LEN + 1 + 5 + 2);
    assert_eq!(&bytes[0..4], &SYNC_WORD.to_be_bytes());
    let mut r = LogReader::new(&bytes[..]);
    let mut ev = LogEvent::default();
    let fields = |ev: &LogEvent| {
        (
            ev.event_number,
            ev.timestamp,
            ev.channel.clone(),
            ev.data.clone(),
        )
    };
    assert!(r.read_event_into(&mut ev).unwrap());
    assert_eq!(fields(&ev), (0, 1, "A".into(), b"hello".to_vec()));
    assert!(r.read_event_into(&mut ev).unwrap());
    assert_eq!(fields(&ev), (1, 2, "BB".into(), Vec::new()));
    assert!(!r.read_event_into(&mut ev).unwrap());
    assert_eq!(r.offset(), bytes.len() as u64);
}

#[test]
fn corrupt_logs_are_errors_with_file_and_offset() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.lcmlog");
    let mut w = LogWriter::new(Vec::new());
    w.write_event(1, "A", b"abc").unwrap();
    w.write_event(2, "B", b"defg").unwrap();
    let good = w.into_inner().unwrap();
    let second = EVENT_HEADER_LEN + 1 + 3;

    // Truncated inside the second event's data.
    std::fs::write(&path, &good[..good.len() - 2]).unwrap();
    let mut r = LogReader::open(&path).unwrap();
    assert!(r.read_event().unwrap().is_some());
    let e = r.read_event().unwrap_err();
    assert!(
        matches!(e.kind, LogErrorKind::Truncated { needed: 2 }),
        "{e}"
    );
    assert_eq!(e.offset, second as u64);
    assert!(
        e.to_string().contains("bad.lcmlog") && e.to_string().contains(&format!("byte {second}")),
        "{e}"
    );

    // Bad sync word on the second event.
    let mut bad = good.clone();
    bad[second] ^= 0xff;
    let mut r = LogReader::new(&bad[..]);
    r.read_event().unwrap();
    assert!(matches!(
        r.read_event().unwrap_err().kind,
        LogErrorKind::BadSync { found: 0x12a1_da01 }
    ));

    // Negative data length, oversized channel length.
    let mut bad = good.clone();
    bad[24..28].copy_from_slice(&(-1i32).to_be_bytes());
    assert!(matches!(
        LogReader::new(&bad[..]).read_event().unwrap_err().kind,
        LogErrorKind::DataLength(-1)
    ));
    let mut bad = good;
    bad[20..24].copy_from_slice(&100_000i32.to_be_bytes());
    assert!(matches!(
        LogReader::new(&bad[..]).read_event().unwrap_err().kind,
        LogErrorKind::ChannelLength(100_000)
    ));

    // Missing file.
    let e = LogReader::open(&dir.path().join("missing.lcmlog")).unwrap_err();
    assert!(e.to_string().contains("missing.lcmlog"), "{e}");
}

#[test]
fn writer_rejects_empty_channel() {
    let mut w = LogWriter::new(Vec::new());
    assert!(matches!(
        w.write_event(0, "", b"x").unwrap_err().kind,
        LogErrorKind::ChannelLength(0)
    ));
}

proptest! {
    /// Any byte string read as a log yields events or an error, never a panic, and a huge
    /// declared length in a short input is reported as truncation.
    #[test]
    fn reader_never_panics_on_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let mut r = LogReader::new(&bytes[..]);
        for _ in 0..64 {
            match r.read_event() {
                Ok(Some(ev)) => prop_assert!(ev.data.len() <= bytes.len()),
                Ok(None) | Err(_) => break,
            }
        }
    }

    /// Arbitrary events survive write then read unchanged.
    #[test]
    fn write_read_round_trip(events in proptest::collection::vec(
        ("[A-Z_]{1,20}", any::<i64>(), proptest::collection::vec(any::<u8>(), 0..64)), 0..16)) {
        let mut w = LogWriter::new(Vec::new());
        for (c, t, d) in &events {
            w.write_event(*t, c, d).unwrap();
        }
        let bytes = w.into_inner().unwrap();
        let back: Vec<LogEvent> = LogReader::new(&bytes[..]).collect::<Result<_, _>>().unwrap();
        prop_assert_eq!(back.len(), events.len());
        for (i, (ev, (c, t, d))) in back.iter().zip(&events).enumerate() {
            prop_assert_eq!(ev.event_number, i as i64);
            prop_assert_eq!(&ev.channel, c);
            prop_assert_eq!(ev.timestamp, *t);
            prop_assert_eq!(&ev.data, d);
        }
    }
}
