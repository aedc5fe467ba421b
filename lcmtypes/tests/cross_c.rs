//! Cross-checks against lcm-gen's C output, compiled by this test with gcc: fingerprints
//! equal `__<type>_get_hash()`, Rust-encoded bytes decode in C (and re-encode to the same
//! bytes, and print the expected fields), and C-encoded bytes decode in Rust to equal values.

mod common;

use common::tools::{self, read_records, require, run, write_records};
use lcmtypes::Message;
use std::fmt::Write as _;
use std::process::Command;

/// `(package, short name)` of every type, in `for_all_types!` order (the record index).
fn type_names() -> Vec<(&'static str, &'static str)> {
    let mut v = Vec::new();
    macro_rules! one {
        ($t:ty, $n:literal, $p:literal) => {
            v.push(($p, $n))
        };
    }
    for_all_types!(one);
    v
}

fn fingerprints() -> Vec<u64> {
    let mut v = Vec::new();
    macro_rules! one {
        ($t:ty, $n:literal, $p:literal) => {
            v.push(<$t>::FINGERPRINT)
        };
    }
    for_all_types!(one);
    v
}

/// Sampled values of every type, several seeds each, as records.
fn samples() -> Vec<(u32, Vec<u8>)> {
    let mut out = Vec::new();
    let mut idx = 0u32;
    macro_rules! one {
        ($t:ty, $n:literal, $p:literal) => {
            for seed in 0..20u64 {
                let v: $t = common::sample(seed * 7919 + 1, (seed % 6) as usize);
                out.push((idx, v.encode_to_vec().unwrap()));
            }
            idx += 1;
        };
    }
    for_all_types!(one);
    assert_eq!(idx as usize, type_names().len());
    out
}

const C_MAIN: &str = r#"
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static unsigned char *slurp(const char *path, long *len) {
    FILE *f = fopen(path, "rb");
    if (!f) { perror(path); exit(3); }
    fseek(f, 0, SEEK_END); *len = ftell(f); fseek(f, 0, SEEK_SET);
    unsigned char *b = malloc(*len + 1);
    if (fread(b, 1, *len, f) != (size_t)*len) exit(3);
    fclose(f);
    return b;
}
static uint32_t le32(const unsigned char *p) { return p[0] | p[1] << 8 | p[2] << 16 | (uint32_t)p[3] << 24; }
static void put_record(FILE *f, uint32_t t, const void *b, uint32_t n) {
    fwrite(&t, 4, 1, f); fwrite(&n, 4, 1, f); fwrite(b, 1, n, f);
}

static lcmtest_node leaf(int32_t v) { lcmtest_node n; memset(&n, 0, sizeof n); n.value = v; return n; }

static void encode_known(FILE *out) {
    unsigned char buf[65536];
    int n;
    /* joint_status, as common::values::joint_status() */
    {
        double q[6] = {0.1, -0.2, 0.3, -0.4, 0.5, -0.6}, qd[6] = {1, 2, 3, 4, 5, 6};
        double tm[6] = {-1.5, 0.0, 1.5, 2.5, -3.5, 1e-9}, tc[6] = {10, 20, 30, 40, 50, 60};
        int8_t ds[6] = {0, 1, 2, 3, 4, 2};
        int32_t fc[6] = {0, 0, 0, 0, 0x2310, -1};
        hil_joint_status s = {1700000000123456LL, 42, 41, -7, 6, q, qd, tm, tc, ds, fc};
        n = hil_joint_status_encode(buf, 0, sizeof buf, &s);
        put_record(out, IDX_JOINT_STATUS, buf, n);
    }
    /* bridge_status, as common::values::bridge_status() */
    {
        hil_drive_status d[2] = {
            {1, 0, HIL_DRIVE_STATUS_OPERATION_ENABLED, 0x1237, 0x000f, 0, 1500, 1, 2, 3},
            {127, 5, HIL_DRIVE_STATUS_UNKNOWN, 0xffff, 0x0080, 0x7500, INT64_MAX, 4, 5, 6},
        };
        hil_bus_status b[1] = {{"can0", HIL_BUS_STATUS_ERROR_PASSIVE, 0.375, 100, 200, 3, 0}};
        hil_bridge_status s = {5, 6, 7, 8, 2, d, 1, b, 4, 1, 127, 0x2310};
        n = hil_bridge_status_encode(buf, 0, sizeof buf, &s);
        put_record(out, IDX_BRIDGE_STATUS, buf, n);
    }
    /* all_types, as common::values::all_types() */
    {
        lcmtest_all_types m;
        memset(&m, 0, sizeof m);
        m.b = 255; m.flag = 1; m.i8 = -128; m.i16 = -32768; m.i32 = 123456789;
        m.i64 = -1234567890123LL; m.f32 = 3.25f; m.f64 = -1e300; m.name = "hello";
        m.fixed[0] = 0.1; m.fixed[1] = 0.2; m.fixed[2] = 0.3;
        m.bytes[0] = 0; m.bytes[1] = 1; m.bytes[2] = 0x7f; m.bytes[3] = 0xff;
        m.flags[0] = 1; m.flags[1] = 0;
        m.labels[0] = "a"; m.labels[1] = "bc";
        m.n = 2; m.m = 3;
        double a[2] = {1.5, -2.5}, b2[2] = {3.0, 4.0};
        int64_t c[2] = {INT64_MIN, INT64_MAX};
        char *names[2] = {"x", ""};
        double r0[3] = {1, 2, 3}, r1[3] = {4, 5, 6}; double *rows[2] = {r0, r1};
        int32_t c0[3] = {7, 8, 9}, c1[3] = {-7, -8, -9};
        float g0[3] = {0.5f, 1.5f, 2.5f}, g1[3] = {-0.5f, -1.5f, -2.5f}; float *grid[2] = {g0, g1};
        m.a = a; m.b2 = b2; m.c = c; m.names = names; m.rows = rows; m.grid = grid;
        int32_t *cols[2] = {c0, c1}; m.cols = cols;
        for (int i = 0; i < 2; i++) for (int j = 0; j < 3; j++) for (int k = 0; k < 4; k++)
            m.cube[i][j][k] = (int8_t)(i * 12 + j * 4 + k - 10);
        for (int i = 0; i < 40; i++) m.big[i] = i * 0.25;
        double v1[2] = {0.25, 0.5}, v9[1] = {9.0};
        m.one.id = 1; m.one.k = 2; m.one.v = v1;
        m.pair[0].id = 2; m.pair[0].k = 0; m.pair[0].v = NULL;
        m.pair[1].id = 3; m.pair[1].k = 1; m.pair[1].v = v9;
        lcmtest_inner many[3];
        memset(many, 0, sizeof many);
        for (int i = 0; i < 3; i++) many[i].id = 10 + i;
        m.many = many;
        lcmtest_node grandchild[1] = {leaf(4)};
        lcmtest_node kids[2] = {leaf(2), leaf(3)};
        kids[1].num_children = 1; kids[1].children = grandchild;
        m.tree.value = 1; m.tree.num_children = 2; m.tree.children = kids;
        n = lcmtest_all_types_encode(buf, 0, sizeof buf, &m);
        if (n < 0) { fprintf(stderr, "encode all_types failed\n"); exit(4); }
        put_record(out, IDX_ALL_TYPES, buf, n);
    }
}

static void print_joint_status(const unsigned char *b, int len) {
    hil_joint_status s;
    if (hil_joint_status_decode(b, 0, len, &s) != len) { fprintf(stderr, "decode failed\n"); exit(5); }
    printf("utime=%" PRId64 " seq=%" PRId64 " command_seq=%" PRId64 " session_id=%" PRId64 " num_joints=%d\n",
           s.utime, s.seq, s.command_seq, s.session_id, s.num_joints);
    for (int i = 0; i < s.num_joints; i++)
        printf("%d q=%.17g qd=%.17g tm=%.17g tc=%.17g ds=%d fc=%d\n", i, s.q_motor[i], s.qd_motor[i],
               s.tau_measured[i], s.tau_commanded[i], s.drive_state[i], s.fault_code[i]);
    hil_joint_status_decode_cleanup(&s);
}

int main(int argc, char **argv) {
    if (argc == 2 && !strcmp(argv[1], "hash")) {
        print_hashes();
        return 0;
    }
    if (argc == 4 && !strcmp(argv[1], "roundtrip")) {
        long len;
        unsigned char *in = slurp(argv[2], &len);
        FILE *out = fopen(argv[3], "wb");
        static unsigned char buf[1 << 20];
        for (long p = 0; p < len;) {
            uint32_t t = le32(in + p), n = le32(in + p + 4);
            int m = roundtrip(t, in + p + 8, (int)n, buf, sizeof buf);
            if (m < 0) { fprintf(stderr, "record at %ld (type %u) failed to decode in C\n", p, t); return 6; }
            put_record(out, t, buf, (uint32_t)m);
            p += 8 + n;
        }
        fclose(out);
        return 0;
    }
    if (argc == 3 && !strcmp(argv[1], "encode")) {
        FILE *out = fopen(argv[2], "wb");
        encode_known(out);
        fclose(out);
        return 0;
    }
    if (argc == 3 && !strcmp(argv[1], "print")) {
        long len;
        unsigned char *in = slurp(argv[2], &len);
        print_joint_status(in, (int)len);
        return 0;
    }
    fprintf(stderr, "usage: hash | roundtrip IN OUT | encode OUT | print IN\n");
    return 2;
}
"#;

/// The per-type part of the C program: includes, record indices, dispatch.
fn c_dispatch(names: &[(&str, &str)]) -> String {
    let mut s = String::new();
    for (p, n) in names {
        let _ = writeln!(s, "#include \"{p}_{n}.h\"");
    }
    for (i, (_, n)) in names.iter().enumerate() {
        if names.iter().filter(|(_, m)| m == n).count() == 1 {
            let _ = writeln!(s, "#define IDX_{} {i}", n.to_uppercase());
        }
    }
    s.push_str("static void print_hashes(void) {\n");
    for (p, n) in names {
        let _ = writeln!(
            s,
            "    printf(\"%016\" PRIx64 \"\\n\", (uint64_t)__{p}_{n}_get_hash());"
        );
    }
    s.push_str("}\nstatic int roundtrip(uint32_t t, const void *in, int len, void *out, int cap) {\n    int n;\n    switch (t) {\n");
    for (i, (p, n)) in names.iter().enumerate() {
        let ty = format!("{p}_{n}");
        let _ = writeln!(
            s,
            "    case {i}: {{ {ty} m; if ({ty}_decode(in, 0, len, &m) != len) return -1; \
             n = {ty}_encode(out, 0, cap, &m); {ty}_decode_cleanup(&m); return n; }}"
        );
    }
    s.push_str("    }\n    return -1;\n}\n");
    s
}

/// Generates C with lcm-gen into a temp dir and builds the test program.
fn build_c() -> (tempfile::TempDir, std::path::PathBuf) {
    for t in ["lcm-gen", "gcc", "/usr/include/lcm/lcm_coretypes.h"] {
        require(t);
    }
    let dir = tempfile::tempdir().unwrap();
    run(Command::new("lcm-gen")
        .arg("-c")
        .args(tools::lcm_files())
        .current_dir(dir.path()));
    let names = type_names();
    let src = format!("{}{}", c_dispatch(&names), C_MAIN);
    // The dispatch uses printf before <stdio.h> appears in C_MAIN; put the headers first.
    let src = format!("#include <inttypes.h>\n#include <stdio.h>\n{src}");
    std::fs::write(dir.path().join("check.c"), src).unwrap();
    let mut cmd = Command::new("gcc");
    cmd.current_dir(dir.path())
        .args(["-std=gnu11", "-O0", "-w", "-I.", "-o", "check", "check.c"]);
    for (p, n) in &names {
        cmd.arg(format!("{p}_{n}.c"));
    }
    run(cmd.arg("-llcm"));
    let exe = dir.path().join("check");
    (dir, exe)
}

#[test]
fn c_fingerprints_decoding_and_encoding_agree() {
    let (dir, exe) = build_c();

    // 1. Fingerprints equal __<type>_get_hash() for every type.
    let out = String::from_utf8(run(Command::new(&exe).arg("hash"))).unwrap();
    let c: Vec<u64> = out
        .lines()
        .map(|l| u64::from_str_radix(l, 16).unwrap())
        .collect();
    let names = type_names();
    assert_eq!(c.len(), names.len());
    for ((name, c), rust) in names.iter().zip(&c).zip(fingerprints()) {
        assert_eq!(
            *c, rust,
            "fingerprint of {}.{}: C {c:#018x}, Rust {rust:#018x}",
            name.0, name.1
        );
    }

    // 2. Rust-encoded samples of every type decode in C and re-encode to the same bytes.
    let recs = samples();
    std::fs::write(dir.path().join("rust.bin"), write_records(&recs)).unwrap();
    run(Command::new(&exe)
        .arg("roundtrip")
        .arg(dir.path().join("rust.bin"))
        .arg(dir.path().join("c.bin")));
    let back = read_records(&std::fs::read(dir.path().join("c.bin")).unwrap());
    assert_eq!(back.len(), recs.len());
    for (i, (a, b)) in recs.iter().zip(&back).enumerate() {
        assert_eq!(
            a, b,
            "record {i} ({}) differs after C decode + encode",
            names[a.0 as usize].1
        );
    }

    // 3. C decodes the Rust-encoded joint status to the expected field values.
    let js = common::values::joint_status();
    std::fs::write(dir.path().join("js.bin"), js.encode_to_vec().unwrap()).unwrap();
    let printed = String::from_utf8(run(Command::new(&exe)
        .arg("print")
        .arg(dir.path().join("js.bin"))))
    .unwrap();
    let mut want = format!(
        "utime={} seq={} command_seq={} session_id={} num_joints={}\n",
        js.utime, js.seq, js.command_seq, js.session_id, js.num_joints
    );
    for i in 0..6 {
        let _ = writeln!(
            want,
            "{i} q={:?} qd={:?} tm={:?} tc={:?} ds={} fc={}",
            js.q_motor[i],
            js.qd_motor[i],
            js.tau_measured[i],
            js.tau_commanded[i],
            js.drive_state[i],
            js.fault_code[i]
        );
    }
    // %.17g and Rust's shortest repr differ in spelling; compare parsed numbers.
    let norm = |s: &str| -> Vec<String> {
        s.split_whitespace()
            .map(|tok| match tok.split_once('=') {
                Some((k, v)) => format!(
                    "{k}={}",
                    v.parse::<f64>().map_or(v.to_string(), |x| format!("{x:?}"))
                ),
                None => tok.to_string(),
            })
            .collect()
    };
    assert_eq!(norm(&printed), norm(&want));

    // 4. C-encoded known values decode in Rust to equal values.
    run(Command::new(&exe)
        .arg("encode")
        .arg(dir.path().join("known.bin")));
    let known = read_records(&std::fs::read(dir.path().join("known.bin")).unwrap());
    assert_eq!(known.len(), 3);
    use common::lcmtest::AllTypes;
    use lcmtypes::hil::{BridgeStatus, JointStatus};
    assert_eq!(
        JointStatus::decode(&known[0].1).unwrap(),
        common::values::joint_status()
    );
    assert_eq!(
        BridgeStatus::decode(&known[1].1).unwrap(),
        common::values::bridge_status()
    );
    assert_eq!(
        AllTypes::decode(&known[2].1).unwrap(),
        common::values::all_types()
    );
    // And Rust encodes them to exactly C's bytes.
    assert_eq!(
        common::values::all_types().encode_to_vec().unwrap(),
        known[2].1
    );
}
