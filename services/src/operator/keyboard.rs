//! Keyboard driving in the terminal: arrow keys change the commanded speed and turn rate,
//! space stops, `q` finishes. The terminal is put in raw, non-blocking mode for the session and
//! restored on drop.

use std::io::Read;
use teleop::operator::{Operator, OperatorAction, OperatorView};
use teleop::{Pose, Twist};

/// One key the driver understands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Key {
    Up,
    Down,
    Left,
    Right,
    Space,
    Quit,
}

/// Parses raw terminal bytes into keys (arrow keys arrive as `ESC [ A` … `ESC [ D`).
#[derive(Debug, Default)]
pub struct KeyParser {
    state: u8,
}

impl KeyParser {
    pub fn feed(&mut self, b: u8) -> Option<Key> {
        match (self.state, b) {
            (0, 0x1b) => {
                self.state = 1;
                None
            }
            (1, b'[') => {
                self.state = 2;
                None
            }
            (2, b'A') => self.done(Key::Up),
            (2, b'B') => self.done(Key::Down),
            (2, b'C') => self.done(Key::Right),
            (2, b'D') => self.done(Key::Left),
            (0, b' ') => Some(Key::Space),
            (0, b'q') | (0, 0x03) => Some(Key::Quit),
            _ => {
                self.state = 0;
                None
            }
        }
    }

    fn done(&mut self, k: Key) -> Option<Key> {
        self.state = 0;
        Some(k)
    }
}

/// The operator a person drives with the keyboard: each arrow press changes the held command
/// by one step; the command is sent every T like any other.
#[derive(Debug, Clone)]
pub struct KeyboardOperator {
    v_step_cm_s: f64,
    omega_step_rad_s: f64,
    v_max_cm_s: f64,
    omega_max_rad_s: f64,
    held: Twist,
    stop_pending: bool,
    quit: bool,
}

impl KeyboardOperator {
    pub fn new(v_max_cm_s: f64, omega_max_rad_s: f64) -> Self {
        Self {
            v_step_cm_s: 5.0,
            omega_step_rad_s: 0.5,
            v_max_cm_s,
            omega_max_rad_s,
            held: Twist::ZERO,
            stop_pending: false,
            quit: false,
        }
    }

    pub fn held(&self) -> Twist {
        self.held
    }

    /// Sets the held command directly (held driving in the browser console), within the
    /// limits.
    pub fn hold(&mut self, t: Twist) {
        self.held = Twist::new(
            t.v.clamp(-self.v_max_cm_s, self.v_max_cm_s),
            t.omega.clamp(-self.omega_max_rad_s, self.omega_max_rad_s),
        );
    }

    pub fn press(&mut self, k: Key) {
        let t = &mut self.held;
        match k {
            Key::Up => t.v = (t.v + self.v_step_cm_s).min(self.v_max_cm_s),
            Key::Down => t.v = (t.v - self.v_step_cm_s).max(-self.v_max_cm_s),
            Key::Left => t.omega = (t.omega + self.omega_step_rad_s).min(self.omega_max_rad_s),
            Key::Right => t.omega = (t.omega - self.omega_step_rad_s).max(-self.omega_max_rad_s),
            Key::Space => {
                *t = Twist::ZERO;
                self.stop_pending = true;
            }
            Key::Quit => self.quit = true,
        }
    }
}

impl Operator for KeyboardOperator {
    fn next_command(&mut self, _i: u32, _pe: Pose, _view: &dyn OperatorView) -> OperatorAction {
        if self.quit {
            return OperatorAction::Done;
        }
        if std::mem::take(&mut self.stop_pending) {
            return OperatorAction::Stop;
        }
        OperatorAction::Drive(self.held)
    }
}

/// The terminal in raw, non-blocking mode while this lives.
#[derive(Debug)]
pub struct RawTerminal {
    saved: libc::termios,
    flags: libc::c_int,
}

impl RawTerminal {
    /// Fails when stdin is not a terminal.
    pub fn enter() -> std::io::Result<Self> {
        // SAFETY: termios is plain data; tcgetattr fills it or fails.
        let mut saved: libc::termios = unsafe { std::mem::zeroed() };
        // SAFETY: fd 0 and a valid pointer.
        if unsafe { libc::tcgetattr(0, &mut saved) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        let mut raw = saved;
        // SAFETY: a valid termios.
        unsafe { libc::cfmakeraw(&mut raw) };
        // Keep output processing so status lines still end lines properly.
        raw.c_oflag |= libc::OPOST;
        // SAFETY: fd 0 and a valid termios.
        if unsafe { libc::tcsetattr(0, libc::TCSANOW, &raw) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        // SAFETY: fcntl on fd 0.
        let flags = unsafe { libc::fcntl(0, libc::F_GETFL) };
        // SAFETY: fcntl on fd 0.
        unsafe { libc::fcntl(0, libc::F_SETFL, flags | libc::O_NONBLOCK) };
        Ok(Self { saved, flags })
    }

    /// Keys typed since the last call.
    pub fn poll(&mut self, parser: &mut KeyParser, mut on_key: impl FnMut(Key)) {
        let mut buf = [0u8; 64];
        while let Ok(n) = std::io::stdin().read(&mut buf) {
            if n == 0 {
                break;
            }
            for &b in &buf[..n] {
                if let Some(k) = parser.feed(b) {
                    on_key(k);
                }
            }
        }
    }
}

impl Drop for RawTerminal {
    fn drop(&mut self) {
        // SAFETY: restoring what `enter` saved on fd 0.
        unsafe {
            libc::tcsetattr(0, libc::TCSANOW, &self.saved);
            libc::fcntl(0, libc::F_SETFL, self.flags);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrow_escape_sequences_and_keys_parse() {
        let mut p = KeyParser::default();
        let keys: Vec<Key> = b"\x1b[A\x1b[B\x1b[C\x1b[D q"
            .iter()
            .filter_map(|&b| p.feed(b))
            .collect();
        assert_eq!(
            keys,
            vec![
                Key::Up,
                Key::Down,
                Key::Right,
                Key::Left,
                Key::Space,
                Key::Quit
            ]
        );
        // A stray escape does not swallow the next key.
        assert_eq!(
            b"\x1bx "
                .iter()
                .filter_map(|&b| p.feed(b))
                .collect::<Vec<_>>(),
            vec![Key::Space]
        );
    }

    #[test]
    fn keys_step_the_held_command_within_limits_and_space_stops() {
        let mut k = KeyboardOperator::new(20.0, 2.0);
        for _ in 0..10 {
            k.press(Key::Up);
        }
        k.press(Key::Left);
        assert_eq!(k.held(), Twist::new(20.0, 0.5));
        k.press(Key::Space);
        assert_eq!(k.held(), Twist::ZERO);
    }
}
