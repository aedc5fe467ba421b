//! VSDC + KVS + RDC control laws.
