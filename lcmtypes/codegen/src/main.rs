//! `lcm-codegen [--runtime PATH] <dir-or-.lcm>...`: prints the generated Rust to stdout,
//! e.g. `cargo run -p lcm-codegen -- lcmtypes/lcm` shows what `lcmtypes` compiles.

use std::path::PathBuf;
use std::process::ExitCode;

fn main() -> ExitCode {
    let mut opts = lcm_codegen::Options::default();
    let mut inputs = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--runtime" => match args.next() {
                Some(p) => opts.runtime = p,
                None => return usage("--runtime needs a path, e.g. ::lcmtypes"),
            },
            "-h" | "--help" => return usage(""),
            _ => inputs.push(PathBuf::from(a)),
        }
    }
    if inputs.is_empty() {
        return usage("no input given");
    }
    match lcm_codegen::load(&inputs) {
        Ok(pkg) => {
            print!("{}", lcm_codegen::rust::generate(&pkg, &opts));
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn usage(msg: &str) -> ExitCode {
    if !msg.is_empty() {
        eprintln!("error: {msg}");
    }
    eprintln!("usage: lcm-codegen [--runtime PATH] <dir-or-file.lcm>...");
    if msg.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(2)
    }
}
