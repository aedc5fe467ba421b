//! Fingerprints exactly as lcm-gen computes them (`lcm_struct_hash` in lcmgen.c and the
//! generated `_hash_recursive` functions).

use crate::parse::{Dim, PRIMITIVES, Struct};
use std::collections::HashMap;

/// `hash_update` of lcmgen.c: `v = ((v << 8) ^ (v >> 55)) + c` on a signed 64-bit value
/// (arithmetic shift) with `c` a signed char.
fn update(v: i64, c: i8) -> i64 {
    ((v.wrapping_shl(8)) ^ (v >> 55)).wrapping_add(i64::from(c))
}

fn update_str(mut v: i64, s: &str) -> i64 {
    // lcm-gen passes strlen(s) as a char; names are short and ASCII.
    v = update(v, s.len() as u8 as i8);
    for b in s.bytes() {
        v = update(v, b as i8);
    }
    v
}

/// lcm-gen's base hash of one struct: member names, primitive type names and dimensions;
/// the struct's own name is deliberately left out.
pub fn base_hash(s: &Struct) -> u64 {
    let mut v: i64 = 0x1234_5678;
    for m in &s.members {
        v = update_str(v, &m.name);
        if PRIMITIVES.contains(&m.ty.as_str()) {
            v = update_str(v, &m.ty);
        }
        v = update(v, m.dims.len() as i8);
        for d in &m.dims {
            let (mode, size) = match d {
                Dim::Fixed { literal, .. } => (0, literal.as_str()),
                Dim::Var(name) => (1, name.as_str()),
            };
            v = update(v, mode);
            v = update_str(v, size);
        }
    }
    v as u64
}

/// The fingerprint written on the wire: the base hash plus the recursive hashes of every
/// non-primitive member (once per member), then rotated left by one. A type already on the
/// path contributes 0, which is how lcm-gen ends recursion.
pub fn fingerprint(name: &str, structs: &HashMap<&str, &Struct>) -> u64 {
    let mut path = Vec::new();
    recursive(name, structs, &mut path)
}

fn recursive<'a>(
    name: &'a str,
    structs: &HashMap<&str, &'a Struct>,
    path: &mut Vec<&'a str>,
) -> u64 {
    if path.contains(&name) {
        return 0;
    }
    let Some(s) = structs.get(name) else {
        return 0; // primitives
    };
    path.push(name);
    let mut h = base_hash(s);
    for m in &s.members {
        h = h.wrapping_add(recursive(&m.ty, structs, path));
    }
    path.pop();
    h.rotate_left(1)
}
