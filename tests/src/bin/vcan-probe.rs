//! Guest-side SocketCAN probe: sends and receives frames on vcan interfaces and checks them.
//!
//! Run inside a `hil_tests::vcan` machine. Sockets are non-blocking (socketcan's timed read
//! rounds to whole milliseconds and a zero timeout blocks), polled against a deadline.
//! Every subcommand prints one `key=value` summary line and exits 0 only when every check held.

use std::io::ErrorKind;
use std::os::fd::AsRawFd;
use std::path::PathBuf;
use std::process::ExitCode;
use std::thread::sleep;
use std::time::{Duration, Instant};

use clap::{Parser, Subcommand};
use socketcan::{
    CanAnyFrame, CanFdFrame, CanFdSocket, CanFrame, EmbeddedFrame, ExtendedId, Frame, Id, Socket,
    StandardId,
};

#[derive(Parser)]
#[command(about = "SocketCAN checks for the vcan harness")]
struct Args {
    #[command(subcommand)]
    cmd: Sub,
}

#[derive(Subcommand)]
enum Sub {
    /// Sends `count` frames from one socket and checks another socket on the same interface
    /// receives each one unchanged (id, length, data, BRS).
    Roundtrip {
        #[arg(long, default_value = "vcan0")]
        iface: String,
        #[arg(long, default_value_t = 200)]
        count: u32,
        /// CAN FD frames (lengths up to 64, BRS on every other frame); needs mtu 72.
        #[arg(long)]
        fd: bool,
    },
    /// Sends one frame on each interface and checks each arrives on its own interface only.
    Isolate {
        #[arg(long, value_delimiter = ',', default_value = "vcan0,vcan1")]
        ifaces: Vec<String>,
    },
    /// Sends one frame given in candump/cansend notation: `123#DEADBEEF` or `123##1DEADBEEF`.
    Send {
        #[arg(long, default_value = "vcan0")]
        iface: String,
        frame: String,
    },
    /// Prints `count` received frames in cansend notation, one a line.
    Recv {
        #[arg(long, default_value = "vcan0")]
        iface: String,
        #[arg(long, default_value_t = 1)]
        count: u32,
        #[arg(long, default_value_t = 5000)]
        timeout_ms: u64,
        /// File created once the socket is bound, so a script knows when to start sending.
        #[arg(long)]
        ready_file: Option<PathBuf>,
    },
}

type Res<T> = Result<T, String>;

fn open(iface: &str) -> Res<CanFdSocket> {
    let s = CanFdSocket::open(iface).map_err(|e| format!("opening {iface}: {e}"))?;
    s.set_nonblocking(true)
        .map_err(|e| format!("{iface}: set_nonblocking: {e}"))?;
    Ok(s)
}

/// Writes, retrying while the interface queue is full (ENOBUFS/EAGAIN).
fn send(sock: &CanFdSocket, frame: &CanAnyFrame, deadline: Instant) -> Res<()> {
    loop {
        let r = match frame {
            CanAnyFrame::Fd(f) => sock.write_frame(f),
            CanAnyFrame::Normal(f) => sock.write_frame(f),
            CanAnyFrame::Remote(f) => sock.write_frame(f),
            CanAnyFrame::Error(f) => sock.write_frame(f),
        };
        match r {
            Ok(()) => return Ok(()),
            Err(e)
                if (e.kind() == ErrorKind::WouldBlock
                    || e.raw_os_error() == Some(libc::ENOBUFS))
                    && Instant::now() < deadline =>
            {
                sleep(Duration::from_micros(100))
            }
            Err(e) => return Err(format!("write: {e}")),
        }
    }
}

/// Next frame, or `None` at the deadline. Waits in poll(2) rather than sleeping, so a frame
/// is picked up as soon as it arrives.
fn recv(sock: &CanFdSocket, deadline: Instant) -> Res<Option<CanAnyFrame>> {
    loop {
        match sock.read_frame() {
            Ok(f) => return Ok(Some(f)),
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    return Ok(None);
                }
                let mut pfd = libc::pollfd {
                    fd: sock.as_raw_fd(),
                    events: libc::POLLIN,
                    revents: 0,
                };
                let ms = left.as_millis().clamp(1, 1000) as libc::c_int;
                // SAFETY: one valid pollfd; EINTR and timeouts just loop.
                unsafe { libc::poll(&mut pfd, 1, ms) };
            }
            Err(e) => return Err(format!("read: {e}")),
        }
    }
}

/// CAN FD payload lengths (the DLC steps).
const FD_LENS: [usize; 16] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64];

/// Frame `i` of the round-trip sequence: standard and extended ids, all lengths.
fn test_frame(i: u32, fd: bool) -> Res<CanAnyFrame> {
    let id: Id = if i % 3 == 2 {
        ExtendedId::new(0x1234_5600 | (i & 0xff))
            .ok_or("bad extended id")?
            .into()
    } else {
        StandardId::new(0x100 + (i % 0x100) as u16)
            .ok_or("bad standard id")?
            .into()
    };
    let len = if fd {
        FD_LENS[i as usize % FD_LENS.len()]
    } else {
        i as usize % 9
    };
    let mut data = [0u8; 64];
    for (k, b) in data.iter_mut().enumerate().take(len) {
        *b = (i as u8).wrapping_mul(31).wrapping_add(k as u8);
    }
    if fd {
        let mut f = CanFdFrame::new(id, &data[..len]).ok_or("bad fd frame")?;
        f.set_brs(i % 2 == 1);
        Ok(CanAnyFrame::Fd(f))
    } else {
        let f = CanFrame::new(id, &data[..len]).ok_or("bad frame")?;
        Ok(match f {
            CanFrame::Data(d) => CanAnyFrame::Normal(d),
            CanFrame::Remote(r) => CanAnyFrame::Remote(r),
            CanFrame::Error(e) => CanAnyFrame::Error(e),
        })
    }
}

/// What a frame is, for comparison: (id word with flags, data, is FD, BRS).
fn key(f: &CanAnyFrame) -> (u32, Vec<u8>, bool, bool) {
    match f {
        CanAnyFrame::Fd(f) => (f.id_word(), f.data().to_vec(), true, f.is_brs()),
        CanAnyFrame::Normal(f) => (f.id_word(), f.data().to_vec(), false, false),
        CanAnyFrame::Remote(f) => (f.id_word(), Vec::new(), false, false),
        CanAnyFrame::Error(f) => (f.id_word(), f.data().to_vec(), false, false),
    }
}

fn roundtrip(iface: &str, count: u32, fd: bool) -> Res<()> {
    let tx = open(iface)?;
    let rx = open(iface)?;
    let (mut received, mut mismatches) = (0u32, 0u32);
    for i in 0..count {
        let f = test_frame(i, fd)?;
        let deadline = Instant::now() + Duration::from_secs(2);
        send(&tx, &f, deadline)?;
        match recv(&rx, deadline)? {
            Some(got) => {
                received += 1;
                if key(&got) != key(&f) {
                    mismatches += 1;
                    eprintln!("frame {i}: sent {:?} got {:?}", key(&f), key(&got));
                }
            }
            None => eprintln!("frame {i}: not received within 2 s"),
        }
    }
    println!(
        "vcan-probe roundtrip iface={iface} fd={} sent={count} received={received} mismatches={mismatches}",
        u8::from(fd)
    );
    if received == count && mismatches == 0 {
        Ok(())
    } else {
        Err("round trip lost or changed frames".into())
    }
}

fn isolate(ifaces: &[String]) -> Res<()> {
    let tx = ifaces.iter().map(|i| open(i)).collect::<Res<Vec<_>>>()?;
    let rx = ifaces.iter().map(|i| open(i)).collect::<Res<Vec<_>>>()?;
    let deadline = Instant::now() + Duration::from_secs(2);
    for (k, s) in tx.iter().enumerate() {
        let id = StandardId::new(0x700 + k as u16).ok_or("bad id")?;
        let f = CanFrame::new(id, &[k as u8]).ok_or("bad frame")?;
        s.write_frame(&f)
            .map_err(|e| format!("{}: write: {e}", ifaces[k]))?;
    }
    let (mut own, mut foreign) = (0u32, 0u32);
    for (k, s) in rx.iter().enumerate() {
        // Own frame first (all were sent before any read), then whatever else is queued.
        let mut grace = deadline;
        while let Some(f) = recv(s, grace)? {
            if f.raw_id() == 0x700 + k as u32 {
                own += 1;
                grace = Instant::now() + Duration::from_millis(20);
            } else {
                foreign += 1;
                eprintln!("{}: got frame {:#x} sent elsewhere", ifaces[k], f.raw_id());
            }
        }
    }
    println!(
        "vcan-probe isolate ifaces={} own={own} foreign={foreign}",
        ifaces.join(",")
    );
    if own == ifaces.len() as u32 && foreign == 0 {
        Ok(())
    } else {
        Err("interfaces are not isolated or frames were lost".into())
    }
}

fn parse_hex(s: &str) -> Res<Vec<u8>> {
    if s.len() % 2 != 0 {
        return Err(format!("odd number of hex digits in {s:?}"));
    }
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).map_err(|e| format!("{s:?}: {e}")))
        .collect()
}

/// Parses cansend notation: `<id>#<data>` (classic) or `<id>##<flags><data>` (FD).
fn parse_frame(s: &str) -> Res<CanAnyFrame> {
    let (id_s, rest) = s
        .split_once('#')
        .ok_or(format!("{s:?}: want <id>#<data>"))?;
    if !id_s.is_ascii() || !rest.is_ascii() {
        return Err(format!("{s:?}: not ASCII"));
    }
    let raw = u32::from_str_radix(id_s, 16).map_err(|e| format!("{s:?}: id: {e}"))?;
    let id: Id = if id_s.len() > 3 {
        ExtendedId::new(raw)
            .ok_or(format!("{s:?}: id too large"))?
            .into()
    } else {
        StandardId::new(raw as u16)
            .ok_or(format!("{s:?}: standard id above 0x7FF"))?
            .into()
    };
    if let Some(fd) = rest.strip_prefix('#') {
        let flags = fd
            .get(..1)
            .ok_or(format!("{s:?}: FD flags digit missing"))?;
        let flags = u8::from_str_radix(flags, 16).map_err(|e| format!("{s:?}: flags: {e}"))?;
        let data = parse_hex(&fd[1..])?;
        let mut f = CanFdFrame::new(id, &data).ok_or(format!("{s:?}: bad FD length"))?;
        f.set_brs(flags & 1 != 0);
        Ok(CanAnyFrame::Fd(f))
    } else {
        let data = parse_hex(rest)?;
        match CanFrame::new(id, &data).ok_or(format!("{s:?}: more than 8 bytes"))? {
            CanFrame::Data(d) => Ok(CanAnyFrame::Normal(d)),
            _ => Err(format!("{s:?}: not a data frame")),
        }
    }
}

fn format_frame(f: &CanAnyFrame) -> String {
    let (word, data, fd, brs) = key(f);
    let id = if word & libc::CAN_EFF_FLAG != 0 {
        format!("{:08X}", word & libc::CAN_EFF_MASK)
    } else {
        format!("{:03X}", word & libc::CAN_SFF_MASK)
    };
    let hex: String = data.iter().map(|b| format!("{b:02X}")).collect();
    if fd {
        format!("{id}##{}{hex}", u8::from(brs))
    } else {
        format!("{id}#{hex}")
    }
}

fn run(args: Args) -> Res<()> {
    match args.cmd {
        Sub::Roundtrip { iface, count, fd } => roundtrip(&iface, count, fd),
        Sub::Isolate { ifaces } => isolate(&ifaces),
        Sub::Send { iface, frame } => {
            let f = parse_frame(&frame)?;
            let s = open(&iface)?;
            send(&s, &f, Instant::now() + Duration::from_secs(2))?;
            println!("vcan-probe send iface={iface} frame={}", format_frame(&f));
            Ok(())
        }
        Sub::Recv {
            iface,
            count,
            timeout_ms,
            ready_file,
        } => {
            let s = open(&iface)?;
            if let Some(p) = ready_file {
                std::fs::write(&p, b"").map_err(|e| format!("{}: {e}", p.display()))?;
            }
            let deadline = Instant::now() + Duration::from_millis(timeout_ms);
            for n in 0..count {
                match recv(&s, deadline)? {
                    Some(f) => println!("{iface} {}", format_frame(&f)),
                    None => {
                        return Err(format!("received {n} of {count} frames in {timeout_ms} ms"));
                    }
                }
            }
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("vcan-probe: {e}");
            ExitCode::FAILURE
        }
    }
}
