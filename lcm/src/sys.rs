//! Raw bindgen output for `/usr/include/lcm/lcm.h`. Private: only `crate::handle` calls it.
#![allow(
    non_camel_case_types,
    non_upper_case_globals,
    non_snake_case,
    dead_code
)]

include!(concat!(env!("OUT_DIR"), "/lcm_sys.rs"));
