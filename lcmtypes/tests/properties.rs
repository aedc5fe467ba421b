//! Property tests of the generated codecs: decoders never panic, encode -> decode is the
//! identity, and truncated, oversized or wrong-fingerprint buffers are errors.

mod common;

use lcmtypes::hil::{BridgeStatus, DriveStatus, JointCommand, JointStatus, OperatorCommand};
use lcmtypes::{DecodeError, EncodeError, Message};
use proptest::prelude::*;

/// Every decoder over `bytes`, as is and behind the right fingerprint (so that decoding gets
/// past the first check). Only the absence of a panic is asserted.
fn decode_all(bytes: &[u8]) {
    macro_rules! one {
        ($t:ty, $n:literal, $p:literal) => {{
            let _ = <$t>::decode(bytes);
            let mut v = bytes.to_vec();
            v.splice(0..v.len().min(8), <$t>::FINGERPRINT.to_be_bytes());
            let _ = <$t>::decode(&v);
            let mut reused = <$t>::default();
            let _ = reused.decode_into(&v);
        }};
    }
    for_all_types!(one);
}

fn roundtrip<T: Message + lcmtypes::rt::Sample + PartialEq + std::fmt::Debug + Default>(
    seed: u64,
    max_len: usize,
) {
    let value: T = common::sample(seed, max_len);
    let bytes = value
        .encode_to_vec()
        .expect("sampled values are well-formed");
    assert_eq!(bytes.len(), value.encoded_len());
    assert_eq!(bytes[..8], T::FINGERPRINT.to_be_bytes());
    assert_eq!(T::decode(&bytes).expect("decode own encoding"), value);
    // decode_into over a different, previously used value gives the same result.
    let mut reused: T = common::sample(seed ^ 0xdead_beef, max_len);
    reused.decode_into(&bytes).unwrap();
    assert_eq!(reused, value);
    // One byte short is truncated, one byte more is trailing, a changed fingerprint is wrong.
    if !bytes.is_empty() {
        assert!(T::decode(&bytes[..bytes.len() - 1]).is_err());
    }
    let mut longer = bytes.clone();
    longer.push(0);
    assert_eq!(
        T::decode(&longer),
        Err(DecodeError::TrailingBytes { count: 1 })
    );
    let mut wrong = bytes.clone();
    wrong[(seed % 8) as usize] ^= 0x10;
    assert!(matches!(
        T::decode(&wrong),
        Err(DecodeError::WrongFingerprint { .. })
    ));
    // A too-small buffer is an error, not a panic.
    let mut small = vec![0u8; bytes.len() - 1];
    assert!(matches!(
        value.encode(&mut small),
        Err(EncodeError::BufferTooSmall { .. })
    ));
}

fn all_prefixes_fail<T: Message + lcmtypes::rt::Sample>(seed: u64) {
    let value: T = common::sample(seed, 4);
    let bytes = value.encode_to_vec().unwrap();
    for n in 0..bytes.len() {
        assert!(
            T::decode(&bytes[..n]).is_err(),
            "prefix of {n}/{} bytes decoded as {}",
            bytes.len(),
            T::NAME
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        decode_all(&bytes);
    }

    #[test]
    fn mutated_encodings_never_panic(seed in any::<u64>(), flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6)) {
        macro_rules! one {
            ($t:ty, $n:literal, $p:literal) => {{
                let mut bytes = common::sample::<$t>(seed, 6).encode_to_vec().unwrap();
                for (at, x) in &flips {
                    let i = at % bytes.len();
                    bytes[i] ^= x;
                }
                let _ = <$t>::decode(&bytes);
                decode_all(&bytes);
            }};
        }
        for_all_types!(one);
    }

    #[test]
    fn encode_decode_roundtrips(seed in any::<u64>(), max_len in 0usize..12) {
        macro_rules! one {
            ($t:ty, $n:literal, $p:literal) => { roundtrip::<$t>(seed, max_len) };
        }
        for_all_types!(one);
    }
}

#[test]
fn every_truncation_is_an_error() {
    macro_rules! one {
        ($t:ty, $n:literal, $p:literal) => {
            for seed in 0..8 {
                all_prefixes_fail::<$t>(seed)
            }
        };
    }
    for_all_types!(one);
}

fn status6() -> JointStatus {
    JointStatus {
        utime: 1_000_000,
        seq: 7,
        command_seq: 6,
        session_id: 42,
        num_joints: 6,
        q_motor: vec![0.1, -0.2, 0.3, -0.4, 0.5, -0.6],
        qd_motor: vec![1.0; 6],
        tau_measured: vec![2.0; 6],
        tau_commanded: vec![2.5; 6],
        drive_state: vec![JointStatus::ENABLED; 6],
        fault_code: vec![0, 0, 0, 0, 0, 0x2310],
    }
}

#[test]
fn joint_status_layout_is_lcm_wire_format() {
    let s = status6();
    let mut buf = [0u8; 512];
    let n = s.encode(&mut buf).unwrap();
    // 8 fingerprint + 4*8 header + 4 num_joints + 6*(4*8 + 1 + 4) = 266 bytes.
    assert_eq!(n, 266);
    assert_eq!(buf[..8], 0x104a_0d20_0cfa_4e81u64.to_be_bytes());
    assert_eq!(buf[8..16], 1_000_000i64.to_be_bytes());
    assert_eq!(buf[40..44], 6i32.to_be_bytes());
    assert_eq!(buf[44..52], 0.1f64.to_be_bytes());
    assert_eq!(buf[n - 4..n], 0x2310i32.to_be_bytes());
}

#[test]
fn length_field_disagreeing_with_array_is_an_encode_error() {
    let mut s = status6();
    s.num_joints = 5;
    let mut buf = [0u8; 512];
    assert_eq!(
        s.encode(&mut buf),
        Err(EncodeError::LengthMismatch {
            field: "joint_status.q_motor",
            declared: 5,
            actual: 6
        })
    );
    let mut s = status6();
    s.fault_code.pop();
    assert_eq!(
        s.encode(&mut buf),
        Err(EncodeError::LengthMismatch {
            field: "joint_status.fault_code",
            declared: 6,
            actual: 5
        })
    );
    let mut s = status6();
    s.num_joints = -1;
    assert!(matches!(
        s.encode(&mut buf),
        Err(EncodeError::LengthMismatch { declared: -1, .. })
    ));
    // Nested arrays are checked too.
    let b = BridgeStatus {
        num_drives: 1,
        drives: vec![DriveStatus::default(), DriveStatus::default()],
        ..Default::default()
    };
    assert!(matches!(
        b.encode_to_vec(),
        Err(EncodeError::LengthMismatch {
            field: "bridge_status.drives",
            ..
        })
    ));
}

#[test]
fn malformed_fields_are_decode_errors() {
    let good = status6().encode_to_vec().unwrap();
    // Negative and impossible lengths, rejected before any allocation.
    for (len, want) in [(-1i32, -1i64), (i32::MAX, i64::from(i32::MAX)), (100, 100)] {
        let mut b = good.clone();
        b[40..44].copy_from_slice(&len.to_be_bytes());
        assert_eq!(
            JointStatus::decode(&b),
            Err(DecodeError::InvalidLength {
                field: "joint_status.q_motor",
                value: want
            }),
            "num_joints = {len}"
        );
    }
    // Booleans other than 0 and 1.
    let cam = lcmtypes::hil::CameraMeasurement {
        valid: true,
        ..Default::default()
    };
    let mut b = cam.encode_to_vec().unwrap();
    assert_eq!(b[32], 1);
    b[32] = 2;
    assert_eq!(
        lcmtypes::hil::CameraMeasurement::decode(&b),
        Err(DecodeError::InvalidBool {
            field: "camera_measurement.valid",
            value: 2
        })
    );
    // Strings: non-ASCII, missing NUL, zero length prefix.
    let op = OperatorCommand {
        source: "cli".into(),
        ..Default::default()
    };
    let b = op.encode_to_vec().unwrap();
    let at = 8 + 8 + 8 + 1; // fingerprint, utime, seq, command
    assert_eq!(b[at..at + 4], 4i32.to_be_bytes());
    for (i, v) in [(at + 4, 0xc3u8), (at + 7, b'x'), (at + 5, 0)] {
        let mut bad = b.clone();
        bad[i] = v;
        assert_eq!(
            OperatorCommand::decode(&bad),
            Err(DecodeError::InvalidString {
                field: "operator_command.source"
            })
        );
    }
    let mut bad = b.clone();
    bad[at..at + 4].copy_from_slice(&0i32.to_be_bytes());
    assert!(OperatorCommand::decode(&bad).is_err());
}

#[test]
fn non_ascii_strings_are_an_encode_error() {
    for s in ["café", "nul\0inside"] {
        let op = OperatorCommand {
            source: s.into(),
            ..Default::default()
        };
        assert_eq!(
            op.encode_to_vec(),
            Err(EncodeError::InvalidString {
                field: "operator_command.source"
            })
        );
    }
}

#[test]
fn decode_into_reuses_capacity() {
    let bytes = status6().encode_to_vec().unwrap();
    let mut s = JointStatus::default();
    s.decode_into(&bytes).unwrap();
    let ptrs = (s.q_motor.as_ptr(), s.fault_code.as_ptr());
    for _ in 0..3 {
        s.decode_into(&bytes).unwrap();
        assert_eq!((s.q_motor.as_ptr(), s.fault_code.as_ptr()), ptrs);
    }
    assert_eq!(s, status6());
    // Nested strings are reused too.
    let b = BridgeStatus {
        num_buses: 1,
        buses: vec![lcmtypes::hil::BusStatus {
            name: "can0".into(),
            ..Default::default()
        }],
        ..Default::default()
    };
    let bytes = b.encode_to_vec().unwrap();
    let mut d = BridgeStatus::default();
    d.decode_into(&bytes).unwrap();
    let p = d.buses[0].name.as_ptr();
    d.decode_into(&bytes).unwrap();
    assert_eq!(d.buses[0].name.as_ptr(), p);
    assert_eq!(d, b);
}

#[test]
fn command_consts_and_names() {
    assert_eq!((JointCommand::ZERO_TORQUE, JointCommand::TORQUE), (0, 1));
    assert_eq!(JointCommand::NAME, "hil.joint_command");
    assert_eq!(lcmtypes::channels::ALL.len(), 9);
}

/// A chain of `depth` nested `node`s, encoded by hand.
fn node_chain(depth: usize) -> Vec<u8> {
    let mut b = common::lcmtest::Node::FINGERPRINT.to_be_bytes().to_vec();
    for i in 0..depth {
        b.extend((i as i32).to_be_bytes());
        b.push(u8::from(i + 1 < depth));
    }
    b
}

#[test]
fn recursion_depth_is_bounded() {
    use common::lcmtest::Node;
    let ok = Node::decode(&node_chain(lcmtypes::rt::MAX_DEPTH)).unwrap();
    assert_eq!(ok.children[0].children[0].value, 2);
    // 100 000 levels would overflow the stack without the bound.
    let deep = node_chain(100_000);
    assert!(matches!(
        Node::decode(&deep),
        Err(DecodeError::InvalidLength { value: 65, .. })
    ));
}

/// The tests' type list (`for_all_types!`) names every type of both packages, so that a new
/// `.lcm` type cannot slip past the property and cross-tool tests.
#[test]
fn test_lists_cover_every_type() {
    let mut listed = Vec::new();
    macro_rules! one {
        ($t:ty, $n:literal, $p:literal) => {
            listed.push(format!("{}.{}", $p, $n))
        };
    }
    for_all_types!(one);
    let mut defined = Vec::new();
    for dir in ["lcm", "tests/lcm"] {
        let pkg = lcm_codegen::load(&[std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(dir)])
            .unwrap();
        for s in pkg.files.iter().flat_map(|f| &f.structs) {
            defined.push(format!("{}.{}", pkg.name, s.name));
        }
    }
    listed.sort();
    defined.sort();
    assert_eq!(listed, defined);
    // Every channel carries a defined type.
    for (ch, ty) in lcmtypes::channels::ALL {
        assert!(
            defined.iter().any(|d| d == ty),
            "{ch} carries unknown type {ty}"
        );
    }
}
