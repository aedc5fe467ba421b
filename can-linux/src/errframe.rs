//! SocketCAN error frames (`linux/can/error.h`) decoded into controller states.
//!
//! The error class sits in the `can_id` bits, details in the data bytes: data[1] carries the
//! controller problem bits (warning, passive, back to active), data[6]/data[7] the TX/RX error
//! counters when the class has `CAN_ERR_CNT`.

/// Error class: transmit timeout.
pub const CAN_ERR_TX_TIMEOUT: u32 = 0x001;
/// Error class: lost arbitration.
pub const CAN_ERR_LOSTARB: u32 = 0x002;
/// Error class: controller problem, details in data[1].
pub const CAN_ERR_CRTL: u32 = 0x004;
/// Error class: protocol violation.
pub const CAN_ERR_PROT: u32 = 0x008;
/// Error class: transceiver status.
pub const CAN_ERR_TRX: u32 = 0x010;
/// Error class: no ACK on transmission.
pub const CAN_ERR_ACK: u32 = 0x020;
/// Error class: bus-off.
pub const CAN_ERR_BUSOFF: u32 = 0x040;
/// Error class: bus error (may flood).
pub const CAN_ERR_BUSERROR: u32 = 0x080;
/// Error class: the controller restarted (after bus-off).
pub const CAN_ERR_RESTARTED: u32 = 0x100;
/// Error class: TX/RX error counters in data[6]/data[7].
pub const CAN_ERR_CNT: u32 = 0x200;

/// data[1] bits of a `CAN_ERR_CRTL` frame.
pub const CRTL_RX_WARNING: u8 = 0x04;
pub const CRTL_TX_WARNING: u8 = 0x08;
pub const CRTL_RX_PASSIVE: u8 = 0x10;
pub const CRTL_TX_PASSIVE: u8 = 0x20;
pub const CRTL_ACTIVE: u8 = 0x40;

/// The fault confinement state of the controller, as error frames last reported it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, PartialOrd, Ord)]
pub enum ControllerState {
    #[default]
    ErrorActive,
    /// An error counter passed 96.
    ErrorWarning,
    /// An error counter passed 127: the node may only send passive error flags.
    ErrorPassive,
    /// TX error counter passed 255: the node is off the bus until restarted.
    BusOff,
}

/// One decoded error frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ErrorReport {
    /// The error class bits.
    pub class: u32,
    /// The state this frame moves the controller to, if it says anything about it.
    pub state: Option<ControllerState>,
    /// TX and RX error counters, when the frame carries them.
    pub counters: Option<(u8, u8)>,
}

/// Decodes an error frame's class and data.
pub fn decode(class: u32, data: &[u8; 8]) -> ErrorReport {
    let state = if class & CAN_ERR_BUSOFF != 0 {
        Some(ControllerState::BusOff)
    } else if class & CAN_ERR_RESTARTED != 0 {
        Some(ControllerState::ErrorActive)
    } else if class & CAN_ERR_CRTL != 0 {
        let d = data[1];
        if d & (CRTL_RX_PASSIVE | CRTL_TX_PASSIVE) != 0 {
            Some(ControllerState::ErrorPassive)
        } else if d & (CRTL_RX_WARNING | CRTL_TX_WARNING) != 0 {
            Some(ControllerState::ErrorWarning)
        } else if d & CRTL_ACTIVE != 0 {
            Some(ControllerState::ErrorActive)
        } else {
            None
        }
    } else {
        None
    };
    let counters = (class & CAN_ERR_CNT != 0).then_some((data[6], data[7]));
    ErrorReport {
        class,
        state,
        counters,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_from_error_frames() {
        let z = [0u8; 8];
        assert_eq!(
            decode(CAN_ERR_BUSOFF, &z).state,
            Some(ControllerState::BusOff)
        );
        assert_eq!(
            decode(CAN_ERR_RESTARTED, &z).state,
            Some(ControllerState::ErrorActive)
        );
        let mut d = [0u8; 8];
        d[1] = CRTL_TX_PASSIVE;
        assert_eq!(
            decode(CAN_ERR_CRTL, &d).state,
            Some(ControllerState::ErrorPassive)
        );
        d[1] = CRTL_RX_WARNING;
        assert_eq!(
            decode(CAN_ERR_CRTL, &d).state,
            Some(ControllerState::ErrorWarning)
        );
        d[1] = CRTL_ACTIVE;
        assert_eq!(
            decode(CAN_ERR_CRTL, &d).state,
            Some(ControllerState::ErrorActive)
        );
        assert_eq!(decode(CAN_ERR_ACK, &z).state, None);
        d[6] = 130;
        d[7] = 5;
        let r = decode(CAN_ERR_CRTL | CAN_ERR_CNT, &d);
        assert_eq!(r.counters, Some((130, 5)));
        assert!(ControllerState::BusOff > ControllerState::ErrorPassive);
    }
}
