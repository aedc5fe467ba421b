//! udpm tests. Each runs its body in a private network namespace (`unshare -n`) with
//! multicast routed over `lo`, by re-executing this test binary; the machine's real
//! interfaces are never used. Requires root (unshare) and iproute2; lcm-logger for the last.

mod common;

use common::{Sample, joint_status, record_utimes};
use lcm::Lcm;
use lcm::log::LogReader;
use lcmtypes::channels::HIL_JOINT_STATUS;
use lcmtypes::hil::{JointCommand, JointStatus};
use netns_reexec::{reexec, require_tool};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// A non-default group/port, so even a leaked packet could not reach a real LCM network.
const URL: &str = "udpm://239.255.76.99:7699?ttl=0";

/// How long any wait may take before the test fails: a generous bound on a loaded machine,
/// not a timing assertion (every wait ends at its event, usually within milliseconds).
const DEADLINE: Duration = Duration::from_secs(10);

/// Handles messages until `done()`; fails naming `what` if it has not happened by [`DEADLINE`].
fn handle_until(lcm: &mut Lcm, what: &str, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + DEADLINE;
    while !done() {
        assert!(Instant::now() < deadline, "never handled {what}");
        lcm.handle_timeout(Duration::from_millis(50)).unwrap();
    }
}

/// UDP datagrams that readers in this network namespace have taken from their sockets:
/// `InDatagrams` of /proc/net/snmp, which the kernel counts in recvmsg, per namespace.
fn udp_datagrams_read() -> u64 {
    let snmp = std::fs::read_to_string("/proc/net/snmp").expect("read /proc/net/snmp");
    let mut udp = snmp.lines().filter(|l| l.starts_with("Udp:"));
    let (names, values) = (udp.next(), udp.next());
    let field = names
        .and_then(|n| n.split_whitespace().position(|f| f == "InDatagrams"))
        .expect("Udp: InDatagrams in /proc/net/snmp");
    values
        .and_then(|v| v.split_whitespace().nth(field))
        .and_then(|v| v.parse().ok())
        .expect("a Udp: InDatagrams value in /proc/net/snmp")
}

#[test]
fn udpm_typed_round_trip_between_two_handles() {
    reexec!("udpm_typed_round_trip_between_two_handles");
    let mut publisher = Lcm::open(URL).unwrap();
    let mut subscriber = Lcm::open(URL).unwrap();
    let got: Arc<Mutex<Vec<JointStatus>>> = Arc::default();
    let g = got.clone();
    let id = subscriber
        .subscribe_into(
            HIL_JOINT_STATUS,
            JointStatus::default(),
            move |_, m: &JointStatus| g.lock().unwrap().push(m.clone()),
        )
        .unwrap();
    let end = Arc::new(Mutex::new(false));
    let e = end.clone();
    subscriber
        .subscribe_raw("END", move |_, _| *e.lock().unwrap() = true)
        .unwrap();
    // 20 < the default queue of 30, so nothing is dropped even if the subscriber lags.
    let sent: Vec<JointStatus> = (0..20).map(joint_status).collect();
    for s in &sent {
        publisher.publish(HIL_JOINT_STATUS, s).unwrap();
    }
    // A wrong-type publisher on the same channel is counted, not delivered.
    let wrong = JointCommand {
        num_joints: 1,
        tau_motor: vec![1.0],
        ..Default::default()
    };
    publisher.publish(HIL_JOINT_STATUS, &wrong).unwrap();
    // Packets arrive in order, so once END is dispatched everything before it has been.
    publisher.publish_raw("END", b"end").unwrap();
    handle_until(&mut subscriber, "END", || *end.lock().unwrap());
    assert_eq!(*got.lock().unwrap(), sent);
    assert_eq!(subscriber.decode_failures(HIL_JOINT_STATUS), 1);
    let st = subscriber.stats(id).unwrap();
    assert_eq!((st.received, st.handled, st.decode_failures), (21, 20, 1));
    let fail = st.last_decode_failure.unwrap();
    assert!(
        matches!(fail.error, lcmtypes::DecodeError::WrongFingerprint { .. }),
        "{fail:?}"
    );
}

#[test]
fn udpm_queue_capacity_drops_new_messages_while_full() {
    reexec!("udpm_queue_capacity_drops_new_messages_while_full");
    let mut lcm = Lcm::open(URL).unwrap();
    let (id, got) = record_utimes(&mut lcm, "CAP");
    lcm.set_queue_capacity(id, 2).unwrap();
    let end = Arc::new(Mutex::new(false));
    let e = end.clone();
    lcm.subscribe_raw("CAP_END", move |_, _| *e.lock().unwrap() = true)
        .unwrap();
    // liblcm's receive thread enqueues (or drops) in the background, one datagram fully before
    // it reads the next; dispatching before it has judged all five would free a slot early.
    // So wait, without dispatching, until it has read all six datagrams: it is this
    // namespace's only UDP reader, and reading CAP_END means CAP 0..4 have been judged.
    let read_before = udp_datagrams_read();
    for i in 0..5 {
        lcm.publish("CAP", &Sample::new(i, &[])).unwrap();
    }
    lcm.publish_raw("CAP_END", b"").unwrap();
    let deadline = Instant::now() + DEADLINE;
    loop {
        let read = udp_datagrams_read() - read_before;
        if read >= 6 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "liblcm's receive thread read only {read} of 6 datagrams"
        );
        // A poll period, not a settling time: the loop ends at the event.
        std::thread::sleep(Duration::from_millis(1));
    }
    // The marker bounds the handling: once it is dispatched, every kept message has been.
    handle_until(&mut lcm, "CAP_END", || *end.lock().unwrap());
    // liblcm 1.3.1 keeps a message while a subscription holds <= capacity (lcm.c,
    // lcm_try_enqueue_message), so udpm keeps capacity + 1 and drops the rest; memq keeps all.
    assert_eq!(*got.lock().unwrap(), vec![0, 1, 2]);
}

/// Kills (SIGINT) and reaps the lcm-logger child even when the test fails, so it cannot
/// outlive the test and hold the outer process's pipes open.
struct Logger(std::process::Child);

impl Logger {
    fn stop(&mut self) -> std::process::ExitStatus {
        // SAFETY: plain kill(2) on the child we spawned and have not reaped yet.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGINT) };
        self.0.wait().expect("wait for lcm-logger")
    }
}

impl Drop for Logger {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            self.stop();
        }
    }
}

/// Channels of the complete events in the log so far (a partly written tail is ignored).
fn logged_channels(path: &Path) -> Vec<String> {
    let Ok(reader) = LogReader::open(path) else {
        return Vec::new();
    };
    reader.map_while(Result::ok).map(|e| e.channel).collect()
}

/// An inotify watch on the log's directory, so a wait ends the moment lcm-logger writes.
struct DirWatch(OwnedFd);

impl DirWatch {
    fn new(dir: &Path) -> Self {
        let c_dir = std::ffi::CString::new(dir.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: plain inotify_init1(2); a non-negative result is a new fd we then own.
        let fd = unsafe { libc::inotify_init1(libc::IN_CLOEXEC | libc::IN_NONBLOCK) };
        assert!(
            fd >= 0,
            "inotify_init1: {}",
            std::io::Error::last_os_error()
        );
        // SAFETY: `fd` was just returned by inotify_init1 and is owned by nothing else.
        let fd = unsafe { OwnedFd::from_raw_fd(fd) };
        // SAFETY: a live inotify fd and a NUL-terminated path.
        let wd = unsafe {
            libc::inotify_add_watch(
                fd.as_raw_fd(),
                c_dir.as_ptr(),
                libc::IN_MODIFY | libc::IN_CREATE,
            )
        };
        assert!(
            wd >= 0,
            "inotify_add_watch {}: {}",
            dir.display(),
            std::io::Error::last_os_error()
        );
        DirWatch(fd)
    }

    /// Waits up to `timeout` for a write in the directory and drains the queued events.
    fn wait_write(&self, timeout: Duration) {
        let mut p = libc::pollfd {
            fd: self.0.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = libc::c_int::try_from(timeout.as_millis()).unwrap_or(libc::c_int::MAX);
        // SAFETY: one valid pollfd.
        unsafe { libc::poll(&mut p, 1, ms) };
        let mut buf = [0u8; 4096];
        // SAFETY: reads into a buffer of the given length; the fd is non-blocking.
        while unsafe { libc::read(self.0.as_raw_fd(), buf.as_mut_ptr().cast(), buf.len()) } > 0 {}
    }
}

/// Waits until `done(channels logged so far)`. lcm-logger writes its file when a message
/// arrives more than its flush interval (1 ms here) after the last flush, so each round
/// publishes a `PROBE` and waits for the write it causes; a probe that came too soon is
/// simply followed by another after 100 ms.
fn wait_logged(
    lcm: &mut Lcm,
    watch: &DirWatch,
    path: &Path,
    what: &str,
    done: impl Fn(&[String]) -> bool,
) {
    let deadline = Instant::now() + DEADLINE;
    loop {
        let chans = logged_channels(path);
        if done(&chans) {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "lcm-logger never logged {what}; logged: {chans:?}"
        );
        lcm.publish_raw("PROBE", b"probe").unwrap();
        watch.wait_write(Duration::from_millis(100));
    }
}

#[test]
fn lcm_logger_records_rust_publishes() {
    if !netns_reexec::in_netns("lcm_logger_records_rust_publishes") {
        require_tool("lcm-logger");
    }
    reexec!("lcm_logger_records_rust_publishes");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.lcmlog");
    let watch = DirWatch::new(dir.path());
    let mut logger = Logger(
        std::process::Command::new("lcm-logger")
            .arg(format!("--lcm-url={URL}"))
            .arg("--flush-interval=1")
            .arg("--quiet")
            .arg(&path)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("spawn lcm-logger (run scripts/setup.sh)"),
    );

    // The logger is ready once a probe shows up in its file.
    let mut lcm = Lcm::open(URL).unwrap();
    wait_logged(&mut lcm, &watch, &path, "a probe", |c| {
        c.iter().any(|c| c == "PROBE")
    });

    // lcm-logger keeps liblcm's default queue of 30 per subscription and drops what arrives
    // while it is full, so publish in batches of 20 and wait for each to reach the file.
    const N: i64 = 200;
    const BATCH: usize = 20;
    let sent: Vec<JointStatus> = (0..N).map(joint_status).collect();
    for (b, batch) in sent.chunks(BATCH).enumerate() {
        for s in batch {
            lcm.publish(HIL_JOINT_STATUS, s).unwrap();
        }
        let want = (b + 1) * BATCH;
        wait_logged(&mut lcm, &watch, &path, &format!("{want} messages"), |c| {
            c.iter().filter(|c| *c == HIL_JOINT_STATUS).count() >= want
        });
    }
    lcm.publish_raw("LOG_END", b"end").unwrap();
    wait_logged(&mut lcm, &watch, &path, "LOG_END", |c| {
        c.iter().any(|c| c == "LOG_END")
    });
    let status = logger.stop();
    assert!(status.success(), "lcm-logger exited with {status}");

    let events: Vec<_> = LogReader::open(&path)
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    let logged: Vec<JointStatus> = events
        .iter()
        .filter(|e| e.channel == HIL_JOINT_STATUS)
        .map(|e| e.decode::<JointStatus>().unwrap())
        .collect();
    assert_eq!(logged, sent);
    common::assert_numbered_in_time_order(&events);
    assert!(events.iter().filter(|e| e.channel == "PROBE").count() >= 1);
    assert_eq!(events.iter().filter(|e| e.channel == "LOG_END").count(), 1);
}
