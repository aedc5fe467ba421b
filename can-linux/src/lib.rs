//! SocketCAN adapter for the `canopen::CanBus` trait: the only crate that opens CAN sockets.
