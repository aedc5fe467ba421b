//! LCM <-> SocketCAN bridge to CiA 402 drives.
