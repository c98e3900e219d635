//! Input from the browser console: the messages a tab may send ([`ClientMessage`], parsed and
//! checked here, never trusted further), what reaches the T-loop through its bounded input
//! queue ([`ConsoleInput`]), and the operator a person drives from the page
//! ([`ConsoleOperator`]).
//!
//! The page's keys are the terminal's keys: arrows step v and ω, space (and the STOP button)
//! is the terminal's space, [`Key::Space`] pressed on a [`KeyboardOperator`], so a stop from the
//! page is the same operator stop the local site sends as `Outgoing::Stop`. Held driving (WASD,
//! the on-screen joystick, a gamepad stick) sets the command while it is refreshed and falls
//! back to zero when it is released or not refreshed for [`HOLD_TIMEOUT_NS`]: a tab that dies
//! mid-drive cannot leave the robot driving. A click on the map is a goal for teleop's
//! [`WaypointOperator`], which plans around the known map and the supervisor's cells.
//!
//! Nothing here depends on the HTTP or WebSocket crates, nor reads a clock (times come in).

use crate::operator::Driver;
use crate::operator::keyboard::{Key, KeyboardOperator};
use crate::operator::snapshot::DriverKind;
use serde::Deserialize;
use teleop::operator::{
    Goal, Operator, OperatorAction, OperatorView, WaypointOperator, WaypointParams,
};
use teleop::{Pose, Twist};

/// A held command not refreshed for this long falls back to zero (ns). The page refreshes
/// it every 100 ms while a key, the joystick or a stick is held.
pub const HOLD_TIMEOUT_NS: i64 = 500_000_000;

/// What a tab may send, as JSON text: `{"t":"key","k":"up"}`, `{"t":"hold","v":0.5,"w":0}`,
/// `{"t":"stop"}`, `{"t":"goal","x":120,"y":60}`, `{"t":"take"}`, `{"t":"release"}`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(tag = "t", rename_all = "kebab-case", deny_unknown_fields)]
pub enum ClientMessage {
    /// One of the terminal's keys.
    Key { k: KeyName },
    /// Held driving: v and ω as fractions of the console's limits, each in [−1, 1].
    Hold { v: f64, w: f64 },
    /// The STOP button. (Empty braces: serde refuses unknown fields only in struct variants.)
    Stop {},
    /// A goal on the map (cm).
    Goal { x: f64, y: f64 },
    /// Take control (from another tab, if one drives).
    Take {},
    /// Give control back.
    Release {},
}

/// The keys of [`ClientMessage::Key`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KeyName {
    Up,
    Down,
    Left,
    Right,
    Space,
}

/// Why a message from a tab was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MessageError {
    /// Not UTF-8 text, not JSON, or not one of the messages.
    #[error("not a console message")]
    Malformed,
    /// A number that is not finite or outside its range.
    #[error("a value out of range")]
    OutOfRange,
}

impl ClientMessage {
    /// Parses and checks one text message; `map_cm` bounds a goal.
    pub fn parse(text: &str, map_cm: (f64, f64)) -> Result<Self, MessageError> {
        let m: ClientMessage = serde_json::from_str(text).map_err(|_| MessageError::Malformed)?;
        let ok = match m {
            ClientMessage::Hold { v, w } => {
                v.is_finite() && w.is_finite() && v.abs() <= 1.0 && w.abs() <= 1.0
            }
            ClientMessage::Goal { x, y } => {
                x.is_finite()
                    && y.is_finite()
                    && (0.0..=map_cm.0).contains(&x)
                    && (0.0..=map_cm.1).contains(&y)
            }
            _ => true,
        };
        if ok {
            Ok(m)
        } else {
            Err(MessageError::OutOfRange)
        }
    }

    /// What it asks of the loop, if anything (control changes are the server's).
    pub fn input(self) -> Option<ConsoleInput> {
        Some(match self {
            ClientMessage::Key { k } => ConsoleInput::Key(match k {
                KeyName::Up => Key::Up,
                KeyName::Down => Key::Down,
                KeyName::Left => Key::Left,
                KeyName::Right => Key::Right,
                KeyName::Space => Key::Space,
            }),
            ClientMessage::Stop {} => ConsoleInput::Key(Key::Space),
            ClientMessage::Hold { v, w } => ConsoleInput::Hold { v, w },
            ClientMessage::Goal { x, y } => ConsoleInput::Goal { x_cm: x, y_cm: y },
            ClientMessage::Take {} | ClientMessage::Release {} => return None,
        })
    }
}

/// One input for the T-loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ConsoleInput {
    /// A terminal key (never `Quit`: a page cannot end the run).
    Key(Key),
    /// Held driving, fractions of the limits; (0, 0) releases.
    Hold { v: f64, w: f64 },
    /// Drive to this goal with the waypoint operator.
    Goal { x_cm: f64, y_cm: f64 },
    /// A tab took control: from now on the console decides the commands.
    Engage,
    /// The driving tab gave control back or went away: hold still, and stop if moving.
    Release,
}

/// The console's limits for held driving.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConsoleLimits {
    /// v at full deflection (cm/s).
    pub v_cm_s: f64,
    /// ω at full deflection (rad/s).
    pub omega_rad_s: f64,
}

/// The operator a person drives from the browser. Until a tab takes control (or, with
/// `keep_open`, until the base operator has finished) it leaves every decision to the base:
/// the scenario's operator or the terminal's keyboard.
#[derive(Debug)]
pub struct ConsoleOperator {
    base: Box<Driver>,
    keep_open: bool,
    engaged: bool,
    base_done: bool,
    quit: bool,
    keys: KeyboardOperator,
    limits: ConsoleLimits,
    /// When the held command was last refreshed; None when the command is stepped.
    hold_since_ns: Option<i64>,
    goal: Option<Box<WaypointOperator>>,
    waypoint: WaypointParams,
}

impl ConsoleOperator {
    /// `keep_open`: when the base operator finishes, the console holds the robot still and
    /// waits for a person instead of ending the run. `waypoint`: the parameters a clicked
    /// goal is driven with (the scenario's, or the defaults).
    pub fn new(
        base: Driver,
        keep_open: bool,
        v_max_cm_s: f64,
        omega_max_rad_s: f64,
        limits: ConsoleLimits,
        waypoint: WaypointParams,
    ) -> Self {
        Self {
            base: Box::new(base),
            keep_open,
            engaged: false,
            base_done: false,
            quit: false,
            keys: KeyboardOperator::new(v_max_cm_s, omega_max_rad_s),
            limits,
            hold_since_ns: None,
            goal: None,
            waypoint,
        }
    }

    pub fn base(&self) -> &Driver {
        &self.base
    }

    /// True once the console decides the commands.
    pub fn active(&self) -> bool {
        self.engaged || self.base_done
    }

    /// The base operator has finished (with `keep_open`).
    pub fn base_done(&self) -> bool {
        self.base_done
    }

    /// The waypoint operator of a clicked goal, while it drives.
    pub fn waypoint(&self) -> Option<&WaypointOperator> {
        self.goal.as_deref()
    }

    /// Who drives, if the console does.
    pub fn kind(&self) -> Option<DriverKind> {
        if !self.active() {
            return None;
        }
        Some(if self.goal.is_some() {
            DriverKind::ConsoleGoal
        } else if self.keys.held() != Twist::ZERO {
            DriverKind::ConsoleManual
        } else {
            DriverKind::ConsoleIdle
        })
    }

    /// The command held now (stepped or held driving).
    pub fn held(&self) -> Twist {
        self.keys.held()
    }

    /// A key typed in the terminal (`--keyboard` beside `--web`): `q` ends the run; the
    /// others go to whoever decides now.
    pub fn terminal_key(&mut self, key: Key) {
        if key == Key::Quit {
            self.quit = true;
        } else if self.active() {
            self.press(key);
        } else if let Driver::Keyboard(k) = self.base.as_mut() {
            k.press(key);
        }
    }

    fn press(&mut self, key: Key) {
        self.goal = None;
        self.hold_since_ns = None;
        self.keys.press(key);
    }

    /// Applies one input at `now_ns`; `view` is what a new goal's planner sees.
    pub fn apply(&mut self, input: ConsoleInput, now_ns: i64, view: &dyn OperatorView) {
        match input {
            ConsoleInput::Engage => {
                if !self.engaged {
                    self.engaged = true;
                    self.keys.hold(Twist::ZERO);
                }
            }
            ConsoleInput::Release => {
                let moving = self.goal.is_some() || self.keys.held() != Twist::ZERO;
                self.goal = None;
                self.hold_since_ns = None;
                if moving {
                    self.keys.press(Key::Space);
                }
            }
            ConsoleInput::Key(Key::Quit) => {}
            ConsoleInput::Key(k) => {
                self.engaged = true;
                self.press(k);
            }
            ConsoleInput::Hold { v, w } => {
                self.engaged = true;
                self.goal = None;
                let t = Twist::new(v * self.limits.v_cm_s, w * self.limits.omega_rad_s);
                self.keys.hold(t);
                self.hold_since_ns = (t != Twist::ZERO).then_some(now_ns);
            }
            ConsoleInput::Goal { x_cm, y_cm } => {
                self.engaged = true;
                self.hold_since_ns = None;
                self.keys.hold(Twist::ZERO);
                // The map and the parameters were validated with the scenario: the planner
                // can be made; if not, the console holds still rather than guess.
                self.goal =
                    WaypointOperator::try_new(&self.waypoint, &[Goal::new(x_cm, y_cm)], view)
                        .ok()
                        .map(Box::new);
            }
        }
    }

    /// Once per loop iteration: a held command not refreshed in time falls back to zero.
    pub fn tick(&mut self, now_ns: i64) {
        if let Some(t) = self.hold_since_ns
            && now_ns - t > HOLD_TIMEOUT_NS
        {
            self.hold_since_ns = None;
            self.keys.hold(Twist::ZERO);
        }
    }
}

impl Operator for ConsoleOperator {
    fn next_command(&mut self, i: u32, pe: Pose, view: &dyn OperatorView) -> OperatorAction {
        if self.quit {
            return OperatorAction::Done;
        }
        if !self.active() {
            match self.base.next_command(i, pe, view) {
                OperatorAction::Done if self.keep_open => self.base_done = true,
                a => return a,
            }
        }
        if let Some(w) = self.goal.as_mut() {
            match w.next_command(i, pe, view) {
                OperatorAction::Done => self.goal = None,
                a => return a,
            }
        }
        // The terminal's path: a pending stop, else the held command.
        match self.keys.next_command(i, pe, view) {
            OperatorAction::Done => OperatorAction::Drive(Twist::ZERO),
            a => a,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop::sim::ScenarioOperator;

    struct Empty;
    impl OperatorView for Empty {
        fn blocked(&self, x: f64, y: f64) -> bool {
            !(0.0..=300.0).contains(&x) || !(0.0..=150.0).contains(&y)
        }
        fn for_each_reported_cell(&self, _f: &mut dyn FnMut(f64, f64)) {}
        fn reported_cells_version(&self) -> u64 {
            0
        }
        fn map_size_cm(&self) -> (f64, f64) {
            (300.0, 150.0)
        }
    }

    fn console(keep_open: bool) -> ConsoleOperator {
        let script = teleop::operator::ScriptOperator::new(vec![teleop::operator::ScriptSegment {
            v_cm_s: 10.0,
            omega_rad_s: 0.0,
            periods: 2,
        }]);
        ConsoleOperator::new(
            Driver::Scenario(ScenarioOperator::Script(script)),
            keep_open,
            30.0,
            6.0,
            ConsoleLimits {
                v_cm_s: 20.0,
                omega_rad_s: 2.0,
            },
            WaypointParams::default(),
        )
    }

    const P: Pose = Pose::new(50.0, 75.0, 0.0);

    #[test]
    fn messages_parse_and_bad_ones_are_refused() {
        let map = (300.0, 150.0);
        assert_eq!(
            ClientMessage::parse(r#"{"t":"key","k":"up"}"#, map),
            Ok(ClientMessage::Key { k: KeyName::Up })
        );
        assert_eq!(
            ClientMessage::parse(r#"{"t":"stop"}"#, map)
                .unwrap()
                .input(),
            Some(ConsoleInput::Key(Key::Space))
        );
        for bad in [
            "",
            "{",
            "null",
            r#"{"t":"quit"}"#,
            r#"{"t":"key","k":"q"}"#,
            r#"{"t":"stop","extra":1}"#,
            r#"{"t":"take","x":1}"#,
            // JSON has no infinity: too large a number does not parse.
            r#"{"t":"hold","v":1e999,"w":0}"#,
            r#"{"t":"hold","v":"x","w":0}"#,
        ] {
            assert_eq!(
                ClientMessage::parse(bad, map),
                Err(MessageError::Malformed),
                "{bad}"
            );
        }
        for bad in [
            r#"{"t":"hold","v":1.5,"w":0}"#,
            r#"{"t":"goal","x":-1,"y":10}"#,
            r#"{"t":"goal","x":10,"y":151}"#,
        ] {
            assert_eq!(
                ClientMessage::parse(bad, map),
                Err(MessageError::OutOfRange),
                "{bad}"
            );
        }
    }

    #[test]
    fn base_drives_until_engaged_then_the_console_holds_still() {
        let mut c = console(false);
        assert_eq!(
            c.next_command(0, P, &Empty),
            OperatorAction::Drive(Twist::new(10.0, 0.0))
        );
        c.apply(ConsoleInput::Engage, 0, &Empty);
        assert_eq!(
            c.next_command(1, P, &Empty),
            OperatorAction::Drive(Twist::ZERO)
        );
        assert_eq!(c.kind(), Some(DriverKind::ConsoleIdle));
    }

    #[test]
    fn without_keep_open_the_base_finishing_ends_the_run() {
        let mut c = console(false);
        for i in 0..2 {
            c.next_command(i, P, &Empty);
        }
        assert_eq!(c.next_command(2, P, &Empty), OperatorAction::Done);
        let mut c = console(true);
        for i in 0..2 {
            c.next_command(i, P, &Empty);
        }
        assert_eq!(
            c.next_command(2, P, &Empty),
            OperatorAction::Drive(Twist::ZERO)
        );
        assert!(c.base_done() && c.active());
    }

    #[test]
    fn stop_is_the_terminals_space_and_holds_until_driven_again() {
        let mut c = console(false);
        c.apply(ConsoleInput::Key(Key::Up), 0, &Empty);
        assert_eq!(
            c.next_command(0, P, &Empty),
            OperatorAction::Drive(Twist::new(5.0, 0.0))
        );
        c.apply(ClientMessage::Stop {}.input().unwrap(), 0, &Empty);
        assert_eq!(c.next_command(1, P, &Empty), OperatorAction::Stop);
        for i in 2..5 {
            assert_eq!(
                c.next_command(i, P, &Empty),
                OperatorAction::Drive(Twist::ZERO)
            );
        }
        c.apply(ConsoleInput::Key(Key::Up), 0, &Empty);
        assert_eq!(
            c.next_command(5, P, &Empty),
            OperatorAction::Drive(Twist::new(5.0, 0.0))
        );
    }

    #[test]
    fn a_hold_not_refreshed_falls_back_to_zero() {
        let mut c = console(false);
        c.apply(ConsoleInput::Hold { v: 1.0, w: -0.5 }, 1_000, &Empty);
        assert_eq!(
            c.next_command(0, P, &Empty),
            OperatorAction::Drive(Twist::new(20.0, -1.0))
        );
        c.tick(1_000 + HOLD_TIMEOUT_NS);
        assert_eq!(c.held(), Twist::new(20.0, -1.0));
        c.tick(1_001 + HOLD_TIMEOUT_NS);
        assert_eq!(
            c.next_command(1, P, &Empty),
            OperatorAction::Drive(Twist::ZERO)
        );
    }

    #[test]
    fn release_while_moving_stops_and_a_goal_drives_to_it() {
        let mut c = console(false);
        c.apply(
            ConsoleInput::Goal {
                x_cm: 150.0,
                y_cm: 75.0,
            },
            0,
            &Empty,
        );
        assert_eq!(c.kind(), Some(DriverKind::ConsoleGoal));
        match c.next_command(0, P, &Empty) {
            OperatorAction::Drive(t) => assert!(t.v > 0.0, "{t:?}"),
            a => panic!("{a:?}"),
        }
        assert_eq!(
            c.waypoint().unwrap().remaining_goals().collect::<Vec<_>>(),
            vec![(150.0, 75.0)]
        );
        c.apply(ConsoleInput::Release, 0, &Empty);
        assert!(c.waypoint().is_none());
        assert_eq!(c.next_command(1, P, &Empty), OperatorAction::Stop);
    }
}
