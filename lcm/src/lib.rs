//! Safe binding to Debian's liblcm.
