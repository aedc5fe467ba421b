//! The direct udpm receiver against liblcm's publishes. Each test runs in a private network
//! namespace (`unshare -n`, multicast routed over `lo`), like `udpm.rs`; needs root.

mod common;

use common::Sample;
use lcm::Lcm;
use lcm::udpm_rx::{Datagram, RxCounters, UdpmRx, UdpmUrl};
use netns_reexec::reexec;
use std::time::{Duration, Instant};

/// A non-default group/port, so even a leaked packet could not reach a real LCM network.
const URL: &str = "udpm://239.255.76.96:7696?ttl=0";

/// A generous bound on a loaded machine for any wait; every wait ends at its event.
const DEADLINE: Duration = Duration::from_secs(10);

fn open(url: &str, slots: usize) -> UdpmRx {
    UdpmRx::open(&UdpmUrl::parse(url).unwrap(), slots).unwrap()
}

/// Receives until a message on `end` arrives, collecting `(channel, payload)` of the others;
/// fails naming `end` after [`DEADLINE`].
fn collect_until(rx: &mut UdpmRx, end: &str) -> Vec<(String, Vec<u8>)> {
    let deadline = Instant::now() + DEADLINE;
    let mut got = Vec::new();
    let mut done = false;
    while !done {
        assert!(Instant::now() < deadline, "never received {end}");
        rx.wait(Duration::from_millis(50)).unwrap();
        rx.recv_all(|c, p| {
            if c == end {
                done = true;
            } else {
                got.push((c.to_owned(), p.to_vec()));
            }
        })
        .unwrap();
    }
    got
}

#[test]
fn receives_exactly_what_liblcm_publishes() {
    reexec!("receives_exactly_what_liblcm_publishes");
    // 4 slots, so 50 messages take several full batches.
    let mut rx = open(URL, 4);
    let mut lcm = Lcm::open(URL).unwrap();
    let mut sent = Vec::new();
    for i in 0..50u8 {
        let channel = format!("CH_{}", i % 3);
        let payload: Vec<u8> = (0..i).map(|k| k ^ i).collect();
        lcm.publish_raw(&channel, &payload).unwrap();
        sent.push((channel, payload));
    }
    lcm.publish_raw("END", b"").unwrap();
    assert_eq!(collect_until(&mut rx, "END"), sent);
    let c = rx.counters();
    assert_eq!((c.datagrams, c.messages), (51, 51), "{c:?}");
    assert!(c.full_batches >= 12, "{c:?}");
    let zero = RxCounters {
        datagrams: c.datagrams,
        messages: c.messages,
        full_batches: c.full_batches,
        ..Default::default()
    };
    assert_eq!(c, zero);
}

#[test]
fn seq_numbers_are_liblcms() {
    reexec!("seq_numbers_are_liblcms");
    let mut rx = open(URL, 8);
    let mut lcm = Lcm::open(URL).unwrap();
    for _ in 0..3 {
        lcm.publish_raw("S", b"x").unwrap();
    }
    let deadline = Instant::now() + DEADLINE;
    let mut seqs = Vec::new();
    while seqs.len() < 3 {
        assert!(Instant::now() < deadline, "got only {seqs:?}");
        rx.wait(Duration::from_millis(50)).unwrap();
        let batch = rx.recv().unwrap();
        for d in batch.datagrams() {
            if let Ok(Datagram::Message { seq, .. }) = d {
                seqs.push(seq);
            }
        }
    }
    // liblcm numbers its publishes from 0, one per message.
    assert_eq!(seqs, [0, 1, 2]);
}

#[test]
fn a_message_too_large_for_one_datagram_is_counted_as_fragments() {
    reexec!("a_message_too_large_for_one_datagram_is_counted_as_fragments");
    let mut rx = open(URL, 8);
    let mut lcm = Lcm::open(URL).unwrap();
    // Above liblcm's 65,499-byte short message: two LC03 fragments.
    lcm.publish_raw("BIG", &vec![7u8; 70_000]).unwrap();
    lcm.publish_raw("SMALL", b"s").unwrap();
    lcm.publish_raw("END", b"").unwrap();
    let mut fragments = Vec::new();
    let mut messages = Vec::new();
    let deadline = Instant::now() + DEADLINE;
    while !messages.contains(&"END".to_string()) {
        assert!(Instant::now() < deadline, "never received END");
        rx.wait(Duration::from_millis(50)).unwrap();
        for d in rx.recv().unwrap().datagrams() {
            match d.unwrap() {
                Datagram::Fragment {
                    msg_size,
                    fragment_no,
                    fragments_in_msg,
                    channel,
                    ..
                } => fragments.push((
                    msg_size,
                    fragment_no,
                    fragments_in_msg,
                    channel.map(str::to_owned),
                )),
                Datagram::Message { channel, .. } => messages.push(channel.to_string()),
            }
        }
    }
    assert_eq!(
        fragments,
        [(70_000, 0, 2, Some("BIG".to_owned())), (70_000, 1, 2, None)]
    );
    assert_eq!(messages, ["SMALL", "END"]);
    let c = rx.counters();
    assert_eq!((c.fragments, c.messages, c.datagrams), (2, 2, 4), "{c:?}");
}

#[test]
fn own_publishes_come_back_and_filter_by_channel() {
    reexec!("own_publishes_come_back_and_filter_by_channel");
    // This process publishes OWN and reads PEER, as the controller publishes commands and
    // reads statuses; multicast loop hands it its own datagrams as well.
    let mut rx = open(URL, 16);
    let mut own = Lcm::open(URL).unwrap();
    let mut peer = Lcm::open(URL).unwrap();
    for i in 0..5u8 {
        own.publish_raw("OWN", &[i]).unwrap();
        peer.publish_raw("PEER", &[i, i]).unwrap();
    }
    peer.publish_raw("END", b"").unwrap();
    let all = collect_until(&mut rx, "END");
    assert_eq!(all.iter().filter(|(c, _)| c == "OWN").count(), 5);
    let peer_only: Vec<_> = all.iter().filter(|(c, _)| c == "PEER").collect();
    assert_eq!(peer_only.len(), 5);
    for (i, (_, p)) in peer_only.iter().enumerate() {
        assert_eq!(p, &[i as u8, i as u8]);
    }
}

#[test]
fn coexists_with_a_liblcm_subscriber_on_the_group() {
    reexec!("coexists_with_a_liblcm_subscriber_on_the_group");
    // Both sockets bind the group's port (SO_REUSEADDR) and both get every datagram.
    let mut sub = Lcm::open(URL).unwrap();
    let (_, got) = common::record_utimes(&mut sub, "SAMPLE");
    let mut rx = open(URL, 16);
    let mut publisher = Lcm::open(URL).unwrap();
    for i in 0..10 {
        publisher
            .publish("SAMPLE", &Sample::new(i, &[1.0]))
            .unwrap();
    }
    publisher.publish_raw("END", b"").unwrap();
    let direct = collect_until(&mut rx, "END");
    let direct: Vec<i64> = direct
        .iter()
        .map(|(_, p)| {
            lcmtypes::Message::decode(p)
                .map(|s: Sample| s.utime)
                .unwrap()
        })
        .collect();
    assert_eq!(direct, (0..10).collect::<Vec<_>>());
    let deadline = Instant::now() + DEADLINE;
    while got.lock().unwrap().len() < 10 {
        assert!(Instant::now() < deadline, "liblcm got {:?}", got.lock());
        sub.handle_timeout(Duration::from_millis(50)).unwrap();
    }
    assert_eq!(*got.lock().unwrap(), (0..10).collect::<Vec<_>>());
    // liblcm's subscriber may have sent its udpm self-test: counted, never yielded.
    assert_eq!(rx.counters().messages, 11);
}

#[test]
fn kernel_drops_on_a_full_socket_are_counted_as_overflow() {
    reexec!("kernel_drops_on_a_full_socket_are_counted_as_overflow");
    // The smallest receive buffer the kernel allows (a few kB): 200 datagrams of 1 kB sent
    // without reading cannot all fit.
    let mut rx = open(&format!("{URL}&recv_buf_size=1"), 32);
    let mut lcm = Lcm::open(URL).unwrap();
    const SENT: u64 = 200;
    for _ in 0..SENT {
        lcm.publish_raw("FILL", &[0; 1000]).unwrap();
    }
    let mut kept = 0u64;
    rx.recv_all(|c, _| kept += u64::from(c == "FILL")).unwrap();
    // The kernel reports drops on the next datagram it queues: the marker.
    lcm.publish_raw("END", b"").unwrap();
    kept += collect_until(&mut rx, "END").len() as u64;
    let c = rx.counters();
    assert!(kept > 0 && c.overflow > 0, "kept {kept}, {c:?}");
    assert_eq!(kept + c.overflow, SENT, "{c:?}");
}

#[test]
fn receiving_does_not_allocate() {
    reexec!("receiving_does_not_allocate");
    let mut rx = open(URL, 4);
    let mut lcm = Lcm::open(URL).unwrap();
    let payload = [3u8; 300];
    // One cycle: six statuses published, then read until all six are in (the wait ends at
    // the datagram; DEADLINE only bounds a lost one).
    let cycle = |lcm: &mut Lcm, rx: &mut UdpmRx| {
        for _ in 0..6 {
            lcm.publish_raw("STATUS", &payload).unwrap();
        }
        let mut got = 0;
        while got < 6 {
            assert!(rx.wait(DEADLINE).unwrap(), "a status never arrived");
            let batch = rx.recv().unwrap();
            got += batch
                .messages()
                .filter(|(c, p)| *c == "STATUS" && p.len() == payload.len())
                .count();
        }
        assert_eq!(got, 6);
    };
    for _ in 0..10 {
        cycle(&mut lcm, &mut rx);
    }
    let allocs = alloc_counter::count(|| {
        for _ in 0..500 {
            cycle(&mut lcm, &mut rx);
        }
    });
    assert_eq!(allocs, 0, "allocations in 500 receive cycles");
    let c = rx.counters();
    assert_eq!((c.messages, c.datagrams), (510 * 6, 510 * 6), "{c:?}");
}
