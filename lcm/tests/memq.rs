//! The binding over liblcm's in-process memq provider: deterministic, no network.

mod common;

use common::{Other, Sample, record_utimes};
use lcm::{Error, Lcm, Received};
use std::sync::{Arc, Mutex};
use std::time::Duration;

type Log<T> = Arc<Mutex<Vec<T>>>;

fn drain(lcm: &mut Lcm) -> usize {
    let mut n = 0;
    while lcm.handle_timeout(Duration::ZERO).expect("handle") {
        n += 1;
    }
    n
}

#[test]
fn typed_round_trip_delivers_equal_values_and_utime() {
    let mut lcm = Lcm::memq().unwrap();
    let got: Log<(String, i64, Sample)> = Arc::default();
    let g = got.clone();
    lcm.subscribe::<Sample, _>("SAMPLE", move |r: &Received<'_>, m| {
        g.lock()
            .unwrap()
            .push((r.channel.to_owned(), r.recv_utime, m));
    })
    .unwrap();
    let sent: Vec<Sample> = (0..5)
        .map(|i| Sample::new(i, &[i as f64, -0.5, 1e300]))
        .collect();
    for s in &sent {
        lcm.publish("SAMPLE", s).unwrap();
    }
    assert_eq!(drain(&mut lcm), 5);
    let got = got.lock().unwrap();
    assert_eq!(got.iter().map(|g| g.2.clone()).collect::<Vec<_>>(), sent);
    assert!(got.iter().all(|g| g.0 == "SAMPLE"));
    // recv_utime is a plausible wall-clock time (after 2020-01-01) and non-decreasing.
    assert!(
        got.iter().all(|g| g.1 > 1_577_836_800_000_000),
        "{:?}",
        got[0].1
    );
    assert!(got.windows(2).all(|w| w[0].1 <= w[1].1));
}

#[test]
fn subscribe_into_reuses_one_value() {
    let mut lcm = Lcm::memq().unwrap();
    let got: Log<(Sample, usize)> = Arc::default();
    let g = got.clone();
    let initial = Sample {
        values: Vec::with_capacity(6),
        ..Sample::default()
    };
    lcm.subscribe_into("JS", initial, move |_, m: &Sample| {
        g.lock()
            .unwrap()
            .push((m.clone(), m.values.as_ptr() as usize));
    })
    .unwrap();
    for i in 0..3 {
        lcm.publish("JS", &Sample::new(i, &[1.0, 2.0, 3.0, 4.0, 5.0, i as f64]))
            .unwrap();
    }
    assert_eq!(drain(&mut lcm), 3);
    let got = got.lock().unwrap();
    assert_eq!(got[2].0, Sample::new(2, &[1.0, 2.0, 3.0, 4.0, 5.0, 2.0]));
    // Same array storage for every message: decode_into reused the preallocated capacity.
    assert!(got.iter().all(|g| g.1 == got[0].1));
}

#[test]
fn wrong_type_publisher_is_counted_per_channel_not_delivered() {
    let mut lcm = Lcm::memq().unwrap();
    let (id, got) = record_utimes(&mut lcm, "JOINT_.*");
    lcm.publish("JOINT_A", &Other { x: 7 }).unwrap();
    lcm.publish("JOINT_A", &Other { x: 8 }).unwrap();
    lcm.publish("JOINT_B", &Other { x: 9 }).unwrap();
    lcm.publish_raw("JOINT_B", &[1, 2, 3]).unwrap();
    lcm.publish("JOINT_A", &Sample::new(42, &[])).unwrap();
    assert_eq!(drain(&mut lcm), 5);
    assert_eq!(*got.lock().unwrap(), vec![42]);
    assert_eq!(lcm.decode_failures("JOINT_A"), 2);
    assert_eq!(lcm.decode_failures("JOINT_B"), 2);
    assert_eq!(lcm.decode_failures("JOINT_C"), 0);
    let st = lcm.stats(id).unwrap();
    assert_eq!(
        (
            st.received,
            st.handled,
            st.decode_failures,
            st.handler_panics
        ),
        (5, 1, 4, 0)
    );
    let last = st.last_decode_failure.unwrap();
    assert_eq!(last.channel, "JOINT_B");
    assert_eq!(
        last.error,
        lcmtypes::DecodeError::Truncated {
            field: "fingerprint"
        }
    );
}

#[test]
fn queue_capacity_is_set_per_known_subscription() {
    // memq in liblcm 1.3.1 does not enforce capacities (udpm does: see tests/udpm.rs), so
    // here only the bookkeeping is checked: known ids accept any capacity, unknown ids fail.
    let mut lcm = Lcm::memq().unwrap();
    let id = lcm.subscribe_raw("Q", |_, _| {}).unwrap();
    lcm.set_queue_capacity(id, 1).unwrap();
    lcm.set_queue_capacity(id, 0).unwrap();
    lcm.set_queue_capacity(id, usize::MAX).unwrap();
    lcm.unsubscribe(id).unwrap();
    assert!(matches!(
        lcm.set_queue_capacity(id, 1),
        Err(Error::UnknownSubscription(_))
    ));
}

#[test]
fn unsubscribe_stops_delivery_and_forgets_the_id() {
    let mut lcm = Lcm::memq().unwrap();
    let (id, got) = record_utimes(&mut lcm, "U");
    lcm.publish("U", &Sample::new(1, &[])).unwrap();
    drain(&mut lcm);
    lcm.unsubscribe(id).unwrap();
    lcm.publish("U", &Sample::new(2, &[])).unwrap();
    drain(&mut lcm);
    assert_eq!(*got.lock().unwrap(), vec![1]);
    assert!(matches!(
        lcm.unsubscribe(id),
        Err(Error::UnknownSubscription(_))
    ));
    assert!(matches!(lcm.stats(id), Err(Error::UnknownSubscription(_))));
}

#[test]
fn self_test_channel_is_never_delivered() {
    let mut lcm = Lcm::memq().unwrap();
    let got: Log<String> = Arc::default();
    let g = got.clone();
    let id = lcm
        .subscribe_raw(".*", move |r, _| {
            g.lock().unwrap().push(r.channel.to_owned())
        })
        .unwrap();
    lcm.publish_raw(lcm::SELF_TEST_CHANNEL, b"self test")
        .unwrap();
    lcm.publish_raw("REAL", b"x").unwrap();
    drain(&mut lcm);
    assert_eq!(*got.lock().unwrap(), vec!["REAL".to_owned()]);
    assert_eq!(lcm.stats(id).unwrap().received, 1);
}

#[test]
fn handler_panic_is_caught_and_reported_and_subscription_survives() {
    let mut lcm = Lcm::memq().unwrap();
    let got: Log<i64> = Arc::default();
    let g = got.clone();
    let id = lcm
        .subscribe::<Sample, _>("P", move |_, m| {
            assert!(m.utime != 13, "unlucky utime");
            g.lock().unwrap().push(m.utime);
        })
        .unwrap();
    lcm.publish("P", &Sample::new(13, &[])).unwrap();
    lcm.publish("P", &Sample::new(14, &[])).unwrap();
    match lcm.handle_timeout(Duration::ZERO) {
        Err(Error::HandlerPanicked { channel, message }) => {
            assert_eq!(channel, "P");
            assert!(message.contains("unlucky utime"), "{message}");
        }
        other => panic!("expected HandlerPanicked, got {other:?}"),
    }
    assert!(lcm.handle_timeout(Duration::ZERO).unwrap());
    assert_eq!(*got.lock().unwrap(), vec![14]);
    let st = lcm.stats(id).unwrap();
    assert_eq!((st.received, st.handled, st.handler_panics), (2, 1, 1));
}

#[test]
fn publisher_from_other_threads_goes_through_the_owner() {
    let mut lcm = Lcm::memq().unwrap();
    let (_, got) = record_utimes(&mut lcm, "T");
    let publisher = lcm.publisher(64);
    let threads: Vec<_> = (0..4)
        .map(|t| {
            let p = publisher.clone();
            std::thread::spawn(move || {
                for i in 0..10 {
                    p.publish("T", &Sample::new(t * 100 + i, &[])).unwrap();
                }
            })
        })
        .collect();
    threads.into_iter().for_each(|t| t.join().unwrap());
    assert_eq!(lcm.flush_outbox().unwrap(), 40);
    drain(&mut lcm);
    let mut got = got.lock().unwrap().clone();
    got.sort();
    let mut want: Vec<i64> = (0..4)
        .flat_map(|t| (0..10).map(move |i| t * 100 + i))
        .collect();
    want.sort();
    assert_eq!(got, want);
}

#[test]
fn publisher_reports_full_outbox_and_dropped_owner() {
    let mut lcm = Lcm::memq().unwrap();
    let p = lcm.publisher(2);
    p.publish_raw("X", b"1").unwrap();
    p.publish_raw("X", b"2").unwrap();
    assert!(matches!(
        p.publish_raw("X", b"3"),
        Err(Error::OutboxFull { capacity: 2 })
    ));
    // handle_timeout drains the outbox before waiting.
    lcm.handle_timeout(Duration::ZERO).unwrap();
    p.publish_raw("X", b"4").unwrap();
    drop(lcm);
    assert!(matches!(p.publish_raw("X", b"5"), Err(Error::OwnerGone)));
}

#[test]
fn bad_channels_and_urls_are_errors_naming_them() {
    let mut lcm = Lcm::memq().unwrap();
    let long = "C".repeat(64);
    let e = lcm.publish_raw(&long, b"").unwrap_err();
    assert!(
        e.to_string().contains(&long) && e.to_string().contains("63"),
        "{e}"
    );
    assert!(matches!(
        lcm.publish_raw("", b""),
        Err(Error::InvalidChannel { .. })
    ));
    assert!(matches!(
        lcm.publish_raw("A\0B", b""),
        Err(Error::InvalidChannel { .. })
    ));
    assert!(matches!(
        lcm.subscribe_raw("A\0B", |_, _| {}),
        Err(Error::InvalidChannel { .. })
    ));
    let e = Lcm::open("nosuch://x").unwrap_err();
    assert!(e.to_string().contains("nosuch://x"), "{e}");
    assert!(matches!(Lcm::open("memq://\0"), Err(Error::UrlNul { .. })));
    // A message whose length field disagrees with its array is an encode error naming the type.
    let bad = Sample {
        utime: 0,
        n: 3,
        values: vec![1.0],
    };
    let e = lcm.publish("CH", &bad).unwrap_err();
    assert!(
        e.to_string().contains("test.sample") && e.to_string().contains("CH"),
        "{e}"
    );
}

#[test]
fn fileno_becomes_readable_when_a_message_is_queued() {
    let mut lcm = Lcm::memq().unwrap();
    lcm.subscribe_raw("F", |_, _| {}).unwrap();
    let poll = |fd| {
        let mut p = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd, zero timeout.
        unsafe { libc::poll(&mut p, 1, 0) }
    };
    let fd = lcm.fileno();
    assert!(fd >= 0);
    assert_eq!(poll(fd), 0, "nothing queued yet");
    lcm.publish_raw("F", b"x").unwrap();
    assert_eq!(poll(fd), 1, "queued message makes the fd readable");
    assert!(lcm.handle_timeout(Duration::ZERO).unwrap());
    assert_eq!(poll(fd), 0);
}

#[test]
fn lcm_moves_to_another_thread() {
    let mut lcm = Lcm::memq().unwrap();
    let (_, got) = record_utimes(&mut lcm, "M");
    let handle = std::thread::spawn(move || {
        lcm.publish("M", &Sample::new(5, &[])).unwrap();
        drain(&mut lcm)
    });
    assert_eq!(handle.join().unwrap(), 1);
    assert_eq!(*got.lock().unwrap(), vec![5]);
}
