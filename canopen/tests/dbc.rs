//! The DBC file for the PDO layout parses and agrees bit for bit with the encoders; the sample
//! candump log next to it is what a short simulated run puts on the bus (regenerate with
//! `UPDATE_DBC_SAMPLE=1 cargo test -p canopen --test dbc`).

mod common;

use canopen::cia301::{Emcy, Heartbeat, Nmt, NmtCommand, NmtState, NodeId};
use canopen::protocol::{Rpdo1, Tpdo1};
use canopen::{Frame, Instant};
use std::collections::BTreeMap;

const DBC: &str = include_str!("../dbc/cia402_cst.dbc");
const SAMPLE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/dbc/sample.log");

#[derive(Debug)]
struct Signal {
    name: String,
    start: u32,
    len: u32,
    signed: bool,
}

#[derive(Debug)]
struct Message {
    name: String,
    dlc: usize,
    signals: Vec<Signal>,
}

/// A parser for the subset of DBC used here: `BO_ id name: dlc tx` and
/// `SG_ name : start|len@1± (1,0) [..] "unit" rx` (little-endian, unit scale).
fn parse(dbc: &str) -> Result<BTreeMap<u32, Message>, String> {
    let mut out = BTreeMap::new();
    let mut current = None;
    for (n, line) in dbc.lines().enumerate() {
        let t = line.trim();
        let err = |what: &str| format!("cia402_cst.dbc line {}: {what}: {t}", n + 1);
        if let Some(rest) = t.strip_prefix("BO_ ") {
            let mut it = rest.split_whitespace();
            let id: u32 = it
                .next()
                .and_then(|s| s.parse().ok())
                .ok_or_else(|| err("id"))?;
            let name = it
                .next()
                .ok_or_else(|| err("name"))?
                .trim_end_matches(':')
                .to_string();
            let dlc = it
                .next()
                .and_then(|s| s.parse().ok())
                .ok_or_else(|| err("dlc"))?;
            if out
                .insert(
                    id,
                    Message {
                        name,
                        dlc,
                        signals: vec![],
                    },
                )
                .is_some()
            {
                return Err(err("duplicate id"));
            }
            current = Some(id);
        } else if let Some(rest) = t.strip_prefix("SG_ ") {
            let id = current.ok_or_else(|| err("signal outside a message"))?;
            let (name, spec) = rest.split_once(" : ").ok_or_else(|| err("signal syntax"))?;
            let layout = spec
                .split_whitespace()
                .next()
                .ok_or_else(|| err("layout"))?;
            let (start, rest) = layout.split_once('|').ok_or_else(|| err("start"))?;
            let (len, order) = rest.split_once('@').ok_or_else(|| err("length"))?;
            if !order.starts_with('1') {
                return Err(err("only little-endian signals are expected"));
            }
            if !spec.contains("(1,0)") {
                return Err(err("only unit scale is expected"));
            }
            let msg = out.get_mut(&id).ok_or_else(|| err("message"))?;
            msg.signals.push(Signal {
                name: name.trim().to_string(),
                start: start.parse().map_err(|_| err("start bit"))?,
                len: len.parse().map_err(|_| err("bit length"))?,
                signed: order.ends_with('-'),
            });
        } else {
            current = None;
        }
    }
    Ok(out)
}

fn value(f: &Frame, s: &Signal) -> i64 {
    let mut raw: u64 = 0;
    for (i, b) in f.data().iter().enumerate().take(8) {
        raw |= (*b as u64) << (8 * i);
    }
    let v = (raw >> s.start) & ((1u64 << s.len) - 1);
    if s.signed && v >> (s.len - 1) == 1 {
        v as i64 - (1i64 << s.len)
    } else {
        v as i64
    }
}

fn decode(db: &BTreeMap<u32, Message>, f: &Frame) -> (String, BTreeMap<String, i64>) {
    let m = db.get(&(f.id() as u32)).expect("message in DBC");
    assert_eq!(m.dlc, f.len(), "{} length", m.name);
    let sigs = m
        .signals
        .iter()
        .map(|s| (s.name.clone(), value(f, s)))
        .collect();
    (m.name.clone(), sigs)
}

#[test]
fn dbc_matches_the_encoders_for_nodes_1_to_6() {
    let db = parse(DBC).unwrap();
    assert_eq!(db.len(), 2 + 6 * 6, "NMT, SYNC and 6 messages per node");
    assert_eq!(db[&0].name, "NMT");
    assert_eq!(db[&0x80].dlc, 0);
    for n in 1..=6u8 {
        let node = NodeId::new(n).unwrap();
        let t = Tpdo1 {
            statusword: 0x0237,
            torque_actual: -250,
            position: -123_456,
            velocity: None,
        };
        let (name, s) = decode(&db, &t.encode(node, None));
        assert_eq!(name, format!("TPDO1_Drive{n}"));
        assert_eq!(s["Statusword"], 0x0237);
        assert_eq!(s["TorqueActual"], -250);
        assert_eq!(s["PositionActual"], -123_456);
        let r = Rpdo1 {
            controlword: 0x000F,
            target_torque: -1500,
        };
        let (name, s) = decode(&db, &r.encode(node, None));
        assert_eq!(name, format!("RPDO1_Drive{n}"));
        assert_eq!((s["Controlword"], s["TargetTorque"]), (0x0F, -1500));
        let e = Emcy {
            node,
            error_code: 0x8700,
            error_register: 0x11,
            manufacturer: [1, 2, 3, 4, 5],
        };
        let (_, s) = decode(&db, &e.encode());
        assert_eq!((s["ErrorCode"], s["ErrorRegister"]), (0x8700, 0x11));
        assert_eq!(s["Manufacturer"], 0x05_04_03_02_01);
        let hb = Heartbeat {
            node,
            state: NmtState::Operational,
        };
        assert_eq!(decode(&db, &hb.encode()).1["NmtState"], 5);
    }
    let nmt = Nmt {
        command: NmtCommand::ResetNode,
        target: 4,
    }
    .encode();
    let (_, s) = decode(&db, &nmt);
    assert_eq!((s["Command"], s["Node"]), (0x81, 4));
}

#[test]
fn parser_reports_the_line_of_a_broken_file() {
    let e = parse("BO_ 385 TPDO1: x Drive1\n").unwrap_err();
    assert!(e.contains("line 1") && e.contains("dlc"), "{e}");
    let e = parse("BO_ 1 A: 8 X\n SG_ S : 0|8@0+ (1,0) [0|1] \"\" H\n").unwrap_err();
    assert!(e.contains("line 2"), "{e}");
}

/// candump -L style line.
fn candump(t: Instant, f: &Frame) -> String {
    format!(
        "({}.{:06}) vcan0 {:?}",
        t.as_micros() / 1_000_000,
        t.as_micros() % 1_000_000,
        f
    )
}

#[test]
fn sample_candump_log_is_current_and_decodes() {
    let mut sim = common::Sim::new(3);
    sim.boot();
    sim.run_ms(2);
    sim.master.arm().unwrap();
    sim.run_ms(4);
    sim.master.set_torque(0, 1.0).unwrap();
    sim.master.set_torque(1, -0.5).unwrap();
    sim.run_ms(3);
    let text: String = sim.log.iter().map(|(t, f)| candump(*t, f) + "\n").collect();
    if std::env::var_os("UPDATE_DBC_SAMPLE").is_some() {
        std::fs::write(SAMPLE, &text).unwrap();
    }
    let committed = std::fs::read_to_string(SAMPLE).unwrap_or_default();
    assert!(
        committed == text,
        "dbc/sample.log is stale: rerun with UPDATE_DBC_SAMPLE=1"
    );
    // Every frame of the run is described by the DBC.
    let db = parse(DBC).unwrap();
    for (_, f) in &sim.log {
        assert!(db.contains_key(&(f.id() as u32)), "{f:?} not in the DBC");
    }
}
