//! CiA 402 drive profile: the power state machine (device side), controlword commands and
//! statusword patterns, and the object indices used in cyclic synchronous torque mode.

/// Object indices (CiA 402 names).
pub mod obj {
    pub const ERROR_CODE: u16 = 0x603F;
    pub const CONTROLWORD: u16 = 0x6040;
    pub const STATUSWORD: u16 = 0x6041;
    pub const QUICK_STOP_OPTION: u16 = 0x605A;
    pub const FAULT_REACTION_OPTION: u16 = 0x605E;
    pub const MODES_OF_OPERATION: u16 = 0x6060;
    pub const MODES_DISPLAY: u16 = 0x6061;
    pub const POSITION_ACTUAL: u16 = 0x6064;
    pub const VELOCITY_ACTUAL: u16 = 0x606C;
    pub const TARGET_TORQUE: u16 = 0x6071;
    pub const MAX_TORQUE: u16 = 0x6072;
    pub const TORQUE_DEMAND: u16 = 0x6074;
    pub const RATED_TORQUE: u16 = 0x6076;
    pub const TORQUE_ACTUAL: u16 = 0x6077;
    pub const SUPPORTED_MODES: u16 = 0x6502;
}

/// Mode of operation 10: cyclic synchronous torque (CST).
pub const MODE_CST: i8 = 10;

/// Controlword values the host sends (bits 0..3 and 7).
pub mod cw {
    pub const DISABLE_VOLTAGE: u16 = 0x0000;
    pub const QUICK_STOP: u16 = 0x0002;
    pub const SHUTDOWN: u16 = 0x0006;
    pub const SWITCH_ON: u16 = 0x0007;
    /// Same bits as [`SWITCH_ON`]: from Operation Enabled it is "disable operation".
    pub const DISABLE_OPERATION: u16 = 0x0007;
    pub const ENABLE_OPERATION: u16 = 0x000F;
    /// Bit 7; acts on its rising edge.
    pub const FAULT_RESET: u16 = 0x0080;
}

/// Statusword bits outside the state pattern.
pub mod sw {
    pub const VOLTAGE_ENABLED: u16 = 1 << 4;
    pub const WARNING: u16 = 1 << 7;
    pub const REMOTE: u16 = 1 << 9;
    pub const TARGET_REACHED: u16 = 1 << 10;
}

/// Power state machine states.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum State {
    NotReadyToSwitchOn,
    SwitchOnDisabled,
    ReadyToSwitchOn,
    SwitchedOn,
    OperationEnabled,
    QuickStopActive,
    FaultReactionActive,
    Fault,
}

impl State {
    /// The statusword state bits (0..3, 5, 6) of this state.
    pub fn statusword_bits(self) -> u16 {
        match self {
            State::NotReadyToSwitchOn => 0x0000,
            State::SwitchOnDisabled => 0x0040,
            State::ReadyToSwitchOn => 0x0021,
            State::SwitchedOn => 0x0023,
            State::OperationEnabled => 0x0027,
            State::QuickStopActive => 0x0007,
            State::FaultReactionActive => 0x000F,
            State::Fault => 0x0008,
        }
    }

    /// Decodes a statusword with the spec's masks: 0x4F for the states where bit 5 (quick stop)
    /// is "don't care", 0x6F for the others.
    pub fn from_statusword(sw: u16) -> Option<State> {
        match (sw & 0x4F, sw & 0x6F) {
            (0x00, _) => Some(State::NotReadyToSwitchOn),
            (0x40, _) => Some(State::SwitchOnDisabled),
            (0x0F, _) => Some(State::FaultReactionActive),
            (0x08, _) => Some(State::Fault),
            (_, 0x21) => Some(State::ReadyToSwitchOn),
            (_, 0x23) => Some(State::SwitchedOn),
            (_, 0x27) => Some(State::OperationEnabled),
            (_, 0x07) => Some(State::QuickStopActive),
            _ => None,
        }
    }

    /// True in the states where the power stage may produce torque (or stop the motor).
    pub fn is_powered(self) -> bool {
        matches!(
            self,
            State::OperationEnabled | State::QuickStopActive | State::FaultReactionActive
        )
    }
}

/// A device control command decoded from the controlword (bit 7 edge handled separately).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Command {
    Shutdown,
    SwitchOn,
    EnableOperation,
    DisableVoltage,
    QuickStop,
}

/// Decodes bits 0..3 of the controlword (CiA 402 table "device control commands").
/// `SwitchOn` doubles as "disable operation" from Operation Enabled.
pub fn decode_command(cw: u16) -> Command {
    if cw & 0x02 == 0 {
        Command::DisableVoltage
    } else if cw & 0x04 == 0 {
        Command::QuickStop
    } else if cw & 0x01 == 0 {
        Command::Shutdown
    } else if cw & 0x08 == 0 {
        Command::SwitchOn
    } else {
        Command::EnableOperation
    }
}

/// What the quick-stop option code 0x605A asks for once the stop completes.
pub fn quick_stop_stays_active(option: i64) -> bool {
    (5..=8).contains(&option)
}

/// The device side of the power state machine.
///
/// Stopping ramps are not modelled here: the owner tells it when a stop has completed
/// ([`PowerStateMachine::stop_complete`]), so the emulator can decide by plant velocity or time.
#[derive(Clone, Copy, Debug)]
pub struct PowerStateMachine {
    state: State,
    last_bit7: bool,
}

impl Default for PowerStateMachine {
    fn default() -> Self {
        Self::new()
    }
}

impl PowerStateMachine {
    /// Starts in Not Ready To Switch On (transition 0).
    pub fn new() -> Self {
        PowerStateMachine {
            state: State::NotReadyToSwitchOn,
            last_bit7: false,
        }
    }

    pub fn state(&self) -> State {
        self.state
    }

    /// Transition 1: initialisation done.
    pub fn initialised(&mut self) -> Option<(State, State)> {
        self.go_if(State::NotReadyToSwitchOn, State::SwitchOnDisabled)
    }

    /// Applies a controlword; returns the transition taken, if any. `qs_option` is 0x605A.
    pub fn on_controlword(&mut self, cw: u16, qs_option: i64) -> Option<(State, State)> {
        let bit7 = cw & cw::FAULT_RESET != 0;
        let rising = bit7 && !self.last_bit7;
        self.last_bit7 = bit7;
        use State::*;
        if self.state == Fault {
            // Transition 15 on the rising edge only; everything else is ignored in Fault.
            return if rising {
                self.go(SwitchOnDisabled)
            } else {
                None
            };
        }
        if bit7 || matches!(self.state, NotReadyToSwitchOn | FaultReactionActive) {
            return None;
        }
        let to = match (self.state, decode_command(cw)) {
            (SwitchOnDisabled, Command::Shutdown) => ReadyToSwitchOn, // 2
            (ReadyToSwitchOn, Command::SwitchOn) => SwitchedOn,       // 3
            (ReadyToSwitchOn, Command::EnableOperation) => OperationEnabled, // 3 + 4
            (ReadyToSwitchOn, Command::DisableVoltage | Command::QuickStop) => SwitchOnDisabled, // 7
            (SwitchedOn, Command::EnableOperation) => OperationEnabled, // 4
            (SwitchedOn, Command::Shutdown) => ReadyToSwitchOn,         // 6
            (SwitchedOn, Command::DisableVoltage | Command::QuickStop) => SwitchOnDisabled, // 10
            (OperationEnabled, Command::SwitchOn) => SwitchedOn,        // 5
            (OperationEnabled, Command::Shutdown) => ReadyToSwitchOn,   // 8
            (OperationEnabled, Command::DisableVoltage) => SwitchOnDisabled, // 9
            (OperationEnabled, Command::QuickStop) => {
                // 11, or straight through 12 with option 0 (disable drive function).
                if qs_option == 0 {
                    SwitchOnDisabled
                } else {
                    QuickStopActive
                }
            }
            (QuickStopActive, Command::DisableVoltage) => SwitchOnDisabled, // 12
            (QuickStopActive, Command::EnableOperation) if quick_stop_stays_active(qs_option) => {
                OperationEnabled // 16
            }
            _ => return None,
        };
        self.go(to)
    }

    /// Transition 13: a fault occurred (from any state but Fault itself).
    pub fn fault(&mut self) -> Option<(State, State)> {
        if matches!(self.state, State::Fault | State::FaultReactionActive) {
            return None;
        }
        self.go(State::FaultReactionActive)
    }

    /// Ends a stopping ramp: FRA -> Fault (14), QSA -> Switch On Disabled (12) unless the
    /// quick-stop option keeps the drive in Quick Stop Active.
    pub fn stop_complete(&mut self, qs_option: i64) -> Option<(State, State)> {
        match self.state {
            State::FaultReactionActive => self.go(State::Fault),
            State::QuickStopActive if !quick_stop_stays_active(qs_option) => {
                self.go(State::SwitchOnDisabled)
            }
            _ => None,
        }
    }

    fn go_if(&mut self, from: State, to: State) -> Option<(State, State)> {
        if self.state == from {
            self.go(to)
        } else {
            None
        }
    }

    fn go(&mut self, to: State) -> Option<(State, State)> {
        let from = self.state;
        self.state = to;
        (from != to).then_some((from, to))
    }
}

/// Host side: the controlword that moves a drive in `state` one step towards Operation Enabled.
/// Fault and the transient states get "disable voltage": leaving Fault needs an explicit reset.
pub fn next_controlword_to_enable(state: State) -> u16 {
    match state {
        State::SwitchOnDisabled => cw::SHUTDOWN,
        State::ReadyToSwitchOn => cw::SWITCH_ON,
        State::SwitchedOn | State::OperationEnabled | State::QuickStopActive => {
            cw::ENABLE_OPERATION
        }
        State::NotReadyToSwitchOn | State::FaultReactionActive | State::Fault => {
            cw::DISABLE_VOLTAGE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use State::*;

    const ALL: [State; 8] = [
        NotReadyToSwitchOn,
        SwitchOnDisabled,
        ReadyToSwitchOn,
        SwitchedOn,
        OperationEnabled,
        QuickStopActive,
        FaultReactionActive,
        Fault,
    ];

    #[test]
    fn statusword_round_trip_with_extra_bits() {
        for s in ALL {
            let sw = s.statusword_bits() | sw::VOLTAGE_ENABLED | sw::REMOTE | 0xF000;
            assert_eq!(State::from_statusword(sw), Some(s), "{sw:04X}");
        }
        // Spec examples: 0x0250 is Switch On Disabled, 0x0237 Operation Enabled, 0x0218 Fault.
        assert_eq!(State::from_statusword(0x0250), Some(SwitchOnDisabled));
        assert_eq!(State::from_statusword(0x0237), Some(OperationEnabled));
        assert_eq!(State::from_statusword(0x0218), Some(Fault));
        // Bit 5 set with a Switch On Disabled pattern is still Switch On Disabled (mask 0x4F).
        assert_eq!(State::from_statusword(0x0060), Some(SwitchOnDisabled));
        assert_eq!(State::from_statusword(0x0001), None);
    }

    #[test]
    fn commands_decode() {
        assert_eq!(decode_command(0x06), Command::Shutdown);
        assert_eq!(decode_command(0x07), Command::SwitchOn);
        assert_eq!(decode_command(0x0F), Command::EnableOperation);
        assert_eq!(decode_command(0x00), Command::DisableVoltage);
        assert_eq!(decode_command(0x0D), Command::DisableVoltage);
        assert_eq!(decode_command(0x02), Command::QuickStop);
        assert_eq!(decode_command(0x0B), Command::QuickStop);
    }

    #[test]
    fn walk_enable_quick_stop_fault_reset() {
        let mut m = PowerStateMachine::new();
        assert_eq!(
            m.initialised(),
            Some((NotReadyToSwitchOn, SwitchOnDisabled))
        );
        assert_eq!(m.on_controlword(0x0F, 2), None, "no jump from SOD");
        assert_eq!(
            m.on_controlword(0x06, 2),
            Some((SwitchOnDisabled, ReadyToSwitchOn))
        );
        assert_eq!(
            m.on_controlword(0x07, 2),
            Some((ReadyToSwitchOn, SwitchedOn))
        );
        assert_eq!(
            m.on_controlword(0x0F, 2),
            Some((SwitchedOn, OperationEnabled))
        );
        assert_eq!(m.on_controlword(0x0F, 2), None);
        assert_eq!(
            m.on_controlword(0x02, 2),
            Some((OperationEnabled, QuickStopActive))
        );
        assert_eq!(
            m.on_controlword(0x0F, 2),
            None,
            "option 2 does not allow 16"
        );
        assert_eq!(
            m.stop_complete(2),
            Some((QuickStopActive, SwitchOnDisabled))
        );
        assert_eq!(m.fault(), Some((SwitchOnDisabled, FaultReactionActive)));
        assert_eq!(
            m.on_controlword(0x80, 2),
            None,
            "no reset during the fault reaction"
        );
        assert_eq!(m.stop_complete(2), Some((FaultReactionActive, Fault)));
        assert_eq!(
            m.on_controlword(0x80, 2),
            None,
            "bit 7 already high: no rising edge"
        );
        assert_eq!(m.on_controlword(0x00, 2), None);
        assert_eq!(m.on_controlword(0x80, 2), Some((Fault, SwitchOnDisabled)));
    }

    #[test]
    fn disable_paths_and_option_codes() {
        let enabled = |qs| {
            let mut m = PowerStateMachine::new();
            m.initialised();
            for c in [0x06, 0x07, 0x0F] {
                m.on_controlword(c, qs);
            }
            assert_eq!(m.state(), OperationEnabled);
            m
        };
        let mut m = enabled(2);
        assert_eq!(
            m.on_controlword(0x07, 2),
            Some((OperationEnabled, SwitchedOn))
        );
        assert_eq!(
            m.on_controlword(0x06, 2),
            Some((SwitchedOn, ReadyToSwitchOn))
        );
        assert_eq!(
            m.on_controlword(0x00, 2),
            Some((ReadyToSwitchOn, SwitchOnDisabled))
        );
        let mut m = enabled(2);
        assert_eq!(
            m.on_controlword(0x06, 2),
            Some((OperationEnabled, ReadyToSwitchOn))
        );
        let mut m = enabled(2);
        assert_eq!(
            m.on_controlword(0x00, 2),
            Some((OperationEnabled, SwitchOnDisabled))
        );
        let mut m = enabled(0);
        assert_eq!(
            m.on_controlword(0x02, 0),
            Some((OperationEnabled, SwitchOnDisabled))
        );
        let mut m = enabled(6);
        assert_eq!(
            m.on_controlword(0x02, 6),
            Some((OperationEnabled, QuickStopActive))
        );
        assert_eq!(
            m.stop_complete(6),
            None,
            "option 6 stays in quick stop active"
        );
        assert_eq!(
            m.on_controlword(0x0F, 6),
            Some((QuickStopActive, OperationEnabled))
        );
        let mut m = PowerStateMachine::new();
        m.initialised();
        m.on_controlword(0x06, 2);
        assert_eq!(
            m.on_controlword(0x0F, 2),
            Some((ReadyToSwitchOn, OperationEnabled))
        );
    }

    #[test]
    fn host_walk() {
        assert_eq!(next_controlword_to_enable(SwitchOnDisabled), 0x06);
        assert_eq!(next_controlword_to_enable(ReadyToSwitchOn), 0x07);
        assert_eq!(next_controlword_to_enable(SwitchedOn), 0x0F);
        assert_eq!(next_controlword_to_enable(Fault), 0x00);
    }
}
