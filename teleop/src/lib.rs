//! Yonder's core: the thesis's internet control architecture as pure, deterministic code.
//!
//! Every component is a plain struct: `new(params)` allocates what it needs, `step(..)` is
//! deterministic, reads no clock, does no I/O and does not allocate. The same code runs inside
//! the robot PC's services and inside the deterministic simulation ([`sim`]), so what the
//! simulation shows is what the robot runs.
//!
//! This crate must never read the clock, touch a file, socket or thread, or log.
//!
//! Units: cm, s, rad; event times are `i64` nanoseconds on one clock.
//!
//! Each step checks its contract with assertions that stay on in release builds (they are a
//! few comparisons): time never goes back, inputs that only a bug can make non-finite are
//! finite, and what goes to the wheels is within v_max and ω_max. Conditions the world can
//! cause (a lost posture, a NaN from a sensor, a command from the network) are values, counted
//! where they enter.
#![forbid(unsafe_code)]

pub mod arch;
pub mod control;
pub mod delay;
pub mod devs;
pub mod env;
pub mod estimator;
pub mod filter;
pub mod kinematics;
pub mod local;
pub mod operator;
pub mod path;
pub mod planner;
pub mod remote;
pub mod robot;
pub mod scenario;
pub mod sim;
pub mod stats;
pub mod supervisor;
pub mod time;
pub mod validate;

pub use arch::Architecture;
pub use delay::{Link, LinkSpec};
pub use kinematics::{Pose, Twist, WheelSpeeds, wrap_angle};
pub use robot::{RobotLoop, RobotParams};
