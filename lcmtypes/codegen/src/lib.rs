//! Generator of Rust code from LCM type definitions.
