//! Cross-checks against lcm-gen's Java output: the jar built by scripts/build-lcm-jar.sh
//! (the one lcm-spy loads) plus the conformance classes. Fingerprints equal
//! `LCM_FINGERPRINT`, Rust-encoded bytes decode in Java and re-encode to the same bytes, and a
//! small Java program checks decoded field values.

mod common;

use common::tools::{self, read_records, require, run, write_records};
use lcmtypes::Message;
use std::process::Command;

const CHECK_JAVA: &str = r#"
import java.io.*;
import java.nio.file.*;
import java.util.*;
import lcm.lcm.LCMEncodable;

public class Check {
    static String[] TYPES;

    static List<Object[]> readRecords(String path) throws Exception {
        byte[] all = Files.readAllBytes(Paths.get(path));
        List<Object[]> out = new ArrayList<>();
        int p = 0;
        while (p < all.length) {
            int t = (all[p] & 0xff) | (all[p + 1] & 0xff) << 8 | (all[p + 2] & 0xff) << 16 | (all[p + 3] & 0xff) << 24;
            int n = (all[p + 4] & 0xff) | (all[p + 5] & 0xff) << 8 | (all[p + 6] & 0xff) << 16 | (all[p + 7] & 0xff) << 24;
            out.add(new Object[] {t, Arrays.copyOfRange(all, p + 8, p + 8 + n)});
            p += 8 + n;
        }
        return out;
    }

    static Object decode(String type, byte[] b) throws Exception {
        return Class.forName(type).getConstructor(byte[].class).newInstance((Object) b);
    }

    static void le32(OutputStream o, int v) throws IOException {
        o.write(v); o.write(v >> 8); o.write(v >> 16); o.write(v >> 24);
    }

    static int failures = 0;
    static void expect(boolean ok, String what) {
        if (!ok) { System.err.println("MISMATCH: " + what); failures++; }
    }

    public static void main(String[] args) throws Exception {
        TYPES = args[1].split(",");
        if (args[0].equals("hash")) {
            for (String t : TYPES)
                System.out.println(String.format("%016x", Class.forName(t).getField("LCM_FINGERPRINT").getLong(null)));
        } else if (args[0].equals("roundtrip")) {
            try (OutputStream o = new BufferedOutputStream(new FileOutputStream(args[3]))) {
                for (Object[] r : readRecords(args[2])) {
                    int t = (Integer) r[0];
                    LCMEncodable m = (LCMEncodable) decode(TYPES[t], (byte[]) r[1]);
                    ByteArrayOutputStream bo = new ByteArrayOutputStream();
                    m.encode(new DataOutputStream(bo));
                    byte[] b = bo.toByteArray();
                    le32(o, t); le32(o, b.length); o.write(b);
                }
            }
        } else if (args[0].equals("check")) {
            List<Object[]> recs = readRecords(args[2]);
            hil.joint_status s = new hil.joint_status((byte[]) recs.get(0)[1]);
            expect(s.utime == 1700000000123456L && s.seq == 42 && s.command_seq == 41 && s.session_id == -7, "joint_status header");
            expect(s.num_joints == 6 && s.q_motor.length == 6, "num_joints");
            double[] q = {0.1, -0.2, 0.3, -0.4, 0.5, -0.6};
            double[] tm = {-1.5, 0.0, 1.5, 2.5, -3.5, 1e-9};
            for (int i = 0; i < 6; i++) {
                expect(s.q_motor[i] == q[i], "q_motor[" + i + "]");
                expect(s.qd_motor[i] == i + 1.0, "qd_motor[" + i + "]");
                expect(s.tau_measured[i] == tm[i], "tau_measured[" + i + "]");
                expect(s.tau_commanded[i] == 10.0 * (i + 1), "tau_commanded[" + i + "]");
            }
            expect(s.drive_state[4] == hil.joint_status.FAULT && s.drive_state[5] == hil.joint_status.ENABLED, "drive_state");
            expect(s.fault_code[4] == 0x2310 && s.fault_code[5] == -1, "fault_code");

            hil.bridge_status b = new hil.bridge_status((byte[]) recs.get(1)[1]);
            expect(b.num_drives == 2 && b.drives[1].node_id == 127 && b.drives[1].cia402_state == hil.drive_status.UNKNOWN, "drives");
            expect(b.drives[1].heartbeat_age_us == Long.MAX_VALUE && b.drives[0].statusword == 0x1237, "drive fields");
            expect(b.num_buses == 1 && b.buses[0].name.equals("can0") && b.buses[0].load == 0.375, "buses");

            lcmtest.all_types a = new lcmtest.all_types((byte[]) recs.get(2)[1]);
            expect(a.b == (byte) 0xff && a.flag && a.i8 == -128 && a.i16 == -32768 && a.i32 == 123456789, "scalars");
            expect(a.i64 == -1234567890123L && a.f32 == 3.25f && a.f64 == -1e300 && a.name.equals("hello"), "scalars 2");
            expect(a.labels[1].equals("bc") && a.names[0].equals("x") && a.names[1].equals(""), "strings");
            expect(a.c[0] == Long.MIN_VALUE && a.rows[1][2] == 6.0 && a.cols[1][2] == -9 && a.grid[1][2] == -2.5f, "arrays");
            expect(a.cube[1][2][3] == 13 && a.big[39] == 9.75 && a.many[2].id == 12 && a.pair[1].v[0] == 9.0, "nested arrays");
            expect(a.tree.children[1].children[0].value == 4, "recursive");
            if (failures > 0) System.exit(1);
            System.out.println("OK");
        }
    }
}
"#;

fn java_types() -> Vec<String> {
    let mut v = Vec::new();
    macro_rules! one {
        ($t:ty, $n:literal, $p:literal) => {
            v.push(format!("{}.{}", $p, $n))
        };
    }
    for_all_types!(one);
    v
}

#[test]
fn java_fingerprints_decoding_and_values_agree() {
    for t in ["lcm-gen", "javac", "java", "jar", "/usr/share/java/lcm.jar"] {
        require(t);
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The jar lcm-spy uses, built by the project's script (into this temp dir).
    let script = tools::crate_dir().join("../scripts/build-lcm-jar.sh");
    let jar = String::from_utf8(run(Command::new("bash")
        .arg(&script)
        .env("LCM_JAVA_DIR", d.join("jar"))))
    .unwrap();
    let jar = jar.trim().to_string();
    assert!(
        jar.ends_with("hil_lcmtypes.jar") && std::path::Path::new(&jar).exists(),
        "script printed `{jar}`"
    );

    // The conformance classes and the check program.
    let conf: Vec<_> = tools::lcm_files()
        .into_iter()
        .filter(|p| p.to_string_lossy().contains("tests/lcm"))
        .collect();
    run(Command::new("lcm-gen")
        .arg("-j")
        .arg("--jpath")
        .arg(d.join("src"))
        .args(&conf));
    std::fs::write(d.join("src/Check.java"), CHECK_JAVA).unwrap();
    let cp = format!(
        "/usr/share/java/lcm.jar:{jar}:{}",
        d.join("classes").display()
    );
    let mut javac = Command::new("javac");
    javac
        .args(["-nowarn", "-cp", &cp, "-d"])
        .arg(d.join("classes"));
    for entry in walk(&d.join("src")) {
        javac.arg(entry);
    }
    run(&mut javac);
    let types = java_types().join(",");
    let java = |args: &[&std::ffi::OsStr]| {
        run(Command::new("java").args(["-cp", &cp, "Check"]).args(args))
    };

    // 1. Fingerprints.
    let out = String::from_utf8(java(&["hash".as_ref(), types.as_ref()])).unwrap();
    let mut rust = Vec::new();
    macro_rules! one {
        ($t:ty, $n:literal, $p:literal) => {
            rust.push(format!("{:016x}", <$t>::FINGERPRINT))
        };
    }
    for_all_types!(one);
    assert_eq!(out.lines().collect::<Vec<_>>(), rust);

    // 2. Samples of every type decode in Java and re-encode to the same bytes.
    let mut recs = Vec::new();
    let mut idx = 0u32;
    macro_rules! sample {
        ($t:ty, $n:literal, $p:literal) => {
            for seed in 0..20u64 {
                let v: $t = common::sample(seed * 104_729 + 3, (seed % 6) as usize);
                recs.push((idx, v.encode_to_vec().unwrap()));
            }
            idx += 1;
        };
    }
    for_all_types!(sample);
    assert_eq!(idx as usize, rust.len());
    std::fs::write(d.join("rust.bin"), write_records(&recs)).unwrap();
    java(&[
        "roundtrip".as_ref(),
        types.as_ref(),
        d.join("rust.bin").as_os_str(),
        d.join("java.bin").as_os_str(),
    ]);
    let back = read_records(&std::fs::read(d.join("java.bin")).unwrap());
    assert_eq!(back, recs, "Java decode + encode changed some bytes");

    // 3. Field values checked in Java.
    let known = vec![
        (0, common::values::joint_status().encode_to_vec().unwrap()),
        (0, common::values::bridge_status().encode_to_vec().unwrap()),
        (0, common::values::all_types().encode_to_vec().unwrap()),
    ];
    std::fs::write(d.join("known.bin"), write_records(&known)).unwrap();
    let ok = java(&[
        "check".as_ref(),
        types.as_ref(),
        d.join("known.bin").as_os_str(),
    ]);
    assert_eq!(String::from_utf8(ok).unwrap().trim(), "OK");
}

fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else if p.extension().is_some_and(|x| x == "java") {
            out.push(p);
        }
    }
    out
}
