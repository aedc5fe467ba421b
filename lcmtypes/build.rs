//! Generates the Rust types from `lcm/*.lcm` (package `hil`) and, for the conformance tests,
//! from `tests/lcm/*.lcm` (package `lcmtest`) into OUT_DIR. A `.lcm` error fails the build
//! with `file:line:col: message`.

use std::path::{Path, PathBuf};

fn main() {
    let out = PathBuf::from(std::env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    for (dir, file) in [("lcm", "hil.rs"), ("tests/lcm", "lcmtest.rs")] {
        println!("cargo:rerun-if-changed={dir}");
        let pkg = match lcm_codegen::load(&[Path::new(dir).to_path_buf()]) {
            Ok(p) => p,
            Err(e) => {
                eprintln!("error: {e}");
                std::process::exit(1);
            }
        };
        for f in &pkg.files {
            println!("cargo:rerun-if-changed={}", f.path.display());
        }
        let code = lcm_codegen::rust::generate(&pkg, &lcm_codegen::Options::default());
        std::fs::write(out.join(file), code).expect("write generated code to OUT_DIR");
    }
}
