//! Sans-IO CANopen (CiA 301) and CiA 402 protocol core.
