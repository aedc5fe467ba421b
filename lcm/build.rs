//! Generates the raw liblcm bindings with bindgen and links `-llcm` directly.
//!
//! `lcm.h` only includes `stdint.h` and `eventlog.h` (which adds `stdio.h`), so clang needs
//! no glib include paths and pkg-config's `lcm.pc` (which drags glib in) is not consulted.

use std::env;
use std::path::PathBuf;

const HEADER: &str = "/usr/include/lcm/lcm.h";

fn main() {
    println!("cargo:rerun-if-changed={HEADER}");
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rustc-link-lib=lcm");

    if !std::path::Path::new(HEADER).exists() {
        panic!("{HEADER} not found: install liblcm-dev (run scripts/setup.sh)");
    }

    let bindings = bindgen::Builder::default()
        .header(HEADER)
        .allowlist_function("lcm_(create|destroy|get_fileno|subscribe|unsubscribe|publish|handle|handle_timeout|subscription_set_queue_capacity)")
        .allowlist_type("lcm_recv_buf_t|lcm_msg_handler_t")
        .allowlist_var("LCM_MAX_MESSAGE_SIZE|LCM_MAX_CHANNEL_NAME_LENGTH")
        .opaque_type("_lcm_t|_lcm_subscription_t")
        .layout_tests(false)
        .generate_comments(false)
        .parse_callbacks(Box::new(bindgen::CargoCallbacks::new()))
        .generate()
        .unwrap_or_else(|e| panic!("bindgen failed on {HEADER}: {e} (is libclang-dev installed? run scripts/setup.sh)"));

    let out = PathBuf::from(env::var("OUT_DIR").expect("cargo sets OUT_DIR")).join("lcm_sys.rs");
    bindings
        .write_to_file(&out)
        .unwrap_or_else(|e| panic!("cannot write {}: {e}", out.display()));
}
