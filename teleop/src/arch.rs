//! The architectures of spec §1.3 / §10 and what each one switches on at either site: the
//! posture estimator and the environment supervisor at the local site; the Command Filter's
//! period, the robot's execution mode and the obstacle guard at the remote site. Written once
//! here; the simulation, the services and the operator ask an [`Architecture`].
//!
//! ```
//! use teleop::Architecture;
//! use teleop::control::ExecutionMode;
//!
//! let arch: Architecture = "III".parse().unwrap();
//! assert_eq!(arch.execution_mode(), ExecutionMode::PathFollowing);
//! // III releases a backlog every T_p = 0.05 s instead of every T = 0.4 s.
//! assert_eq!(arch.filter_period_s(0.4, 0.05), Some(0.05));
//! assert_eq!(Architecture::II.filter_period_s(0.4, 0.05), Some(0.4));
//! assert_eq!(Architecture::I.filter_period_s(0.4, 0.05), None);
//! assert!(!arch.uses_guard() && Architecture::Final.uses_guard());
//! ```

use crate::control::ExecutionMode;
use crate::scenario::ScenarioFile;
use crate::supervisor::ObstacleGuardParams;
use crate::validate::{Violations, number};
use std::fmt;
use std::str::FromStr;

/// The architectures of spec §1.3 / §10, plus `direct` as the baseline without estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Architecture {
    /// No estimator: the virtual robot dead-reckons the commands; the robot applies each command
    /// on arrival and holds it.
    Direct,
    /// Posture Estimator at the local site; commands applied on arrival (§10.1).
    I,
    /// Plus the Command Filter with ta = T; each command runs for exactly T (§10.2, [R-8]).
    II,
    /// Filter with ta = T_p, Path Generator and uni-vector Path Follower (§10.3).
    III,
    /// Plus the Virtual Environment Supervisor, range feedback and the obstacle guard (§10.4).
    Final,
}

impl Architecture {
    pub const ALL: [Architecture; 5] = [
        Architecture::Direct,
        Architecture::I,
        Architecture::II,
        Architecture::III,
        Architecture::Final,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Architecture::Direct => "direct",
            Architecture::I => "I",
            Architecture::II => "II",
            Architecture::III => "III",
            Architecture::Final => "final",
        }
    }

    /// The local site places the virtual robot with the posture estimator (all but `direct`).
    pub fn uses_estimator(self) -> bool {
        self != Architecture::Direct
    }

    /// The local site runs the Virtual Environment Supervisor on the range feedback (§10.4).
    pub fn uses_supervisor(self) -> bool {
        self == Architecture::Final
    }

    /// The remote site queues commands in the Command Filter (II, III, final).
    pub fn uses_filter(self) -> bool {
        matches!(
            self,
            Architecture::II | Architecture::III | Architecture::Final
        )
    }

    /// The robot follows the generated path (III, final).
    pub fn uses_path_follower(self) -> bool {
        matches!(self, Architecture::III | Architecture::Final)
    }

    /// The robot's speed is limited near obstacles (final only, §10.4).
    pub fn uses_guard(self) -> bool {
        self == Architecture::Final
    }

    /// How the robot executes the commands it receives.
    pub fn execution_mode(self) -> ExecutionMode {
        match self {
            Architecture::Direct | Architecture::I => ExecutionMode::HoldOnArrival,
            Architecture::II => ExecutionMode::FixedWindow,
            Architecture::III | Architecture::Final => ExecutionMode::PathFollowing,
        }
    }

    /// ta(Busy) of the Command Filter's generator: T in II, T_p in III and final; `None` where
    /// commands pass through on arrival (direct, I).
    pub fn filter_period_s(self, command_period_s: f64, processing_time_s: f64) -> Option<f64> {
        match self {
            Architecture::Direct | Architecture::I => None,
            Architecture::II => Some(command_period_s),
            Architecture::III | Architecture::Final => Some(processing_time_s),
        }
    }

    /// The obstacle guard's parameters where the architecture has one.
    pub fn guard(self, params: ObstacleGuardParams) -> Option<ObstacleGuardParams> {
        self.uses_guard().then_some(params)
    }

    /// The Command Filter releases the backlog every T_p (III and final), so T_r ≤ T_p < T must
    /// hold; the other architectures never use T_p.
    pub fn uses_processing_time(self) -> bool {
        matches!(self, Architecture::III | Architecture::Final)
    }

    /// The rules `file` must satisfy for this architecture on top of
    /// [`ScenarioFile::validate`]: T_r ≤ T_p < T where T_p is used. A scenario whose T equals
    /// T_r is valid, and runs in direct, I and II only.
    pub fn violations(self, file: &ScenarioFile) -> Violations {
        let mut v = Violations::new();
        let (t, tr) = (file.local.period_s, file.remote.robot.period_s);
        let tp = file.remote.filter.processing_time_s;
        if self.uses_processing_time() && tp.is_finite() && (tp < tr - 1e-12 || tp >= t) {
            v.push(
                "remote.filter.processing-time-s",
                number(tp),
                format!(
                    "architecture {self} needs T_r <= T_p < T, i.e. at least \
                     remote.robot.period-s = {} and less than local.period-s = {}{}",
                    number(tr),
                    number(t),
                    if t <= tr {
                        ": no T_p fits when T = T_r; run direct, I or II, or make local.period-s \
                         a larger multiple of remote.robot.period-s"
                    } else {
                        ""
                    }
                ),
            );
        }
        v
    }
}

impl fmt::Display for Architecture {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An architecture name that is not one of `direct`, `I`, `II`, `III`, `final`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown architecture `{0}`: expected one of direct, I, II, III, final")]
pub struct UnknownArchitecture(pub String);

impl FromStr for Architecture {
    type Err = UnknownArchitecture;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "direct" | "0" => Ok(Architecture::Direct),
            "i" | "1" => Ok(Architecture::I),
            "ii" | "2" => Ok(Architecture::II),
            "iii" | "3" => Ok(Architecture::III),
            "final" | "iv" | "4" => Ok(Architecture::Final),
            _ => Err(UnknownArchitecture(s.to_string())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The mapping the services and the simulation share, architecture by architecture
    /// (spec §10): what each site switches on.
    #[test]
    fn each_architecture_switches_on_its_components() {
        let table = [
            (
                Architecture::Direct,
                false,
                false,
                None,
                ExecutionMode::HoldOnArrival,
                false,
            ),
            (
                Architecture::I,
                true,
                false,
                None,
                ExecutionMode::HoldOnArrival,
                false,
            ),
            (
                Architecture::II,
                true,
                false,
                Some(0.4),
                ExecutionMode::FixedWindow,
                false,
            ),
            (
                Architecture::III,
                true,
                false,
                Some(0.05),
                ExecutionMode::PathFollowing,
                false,
            ),
            (
                Architecture::Final,
                true,
                true,
                Some(0.05),
                ExecutionMode::PathFollowing,
                true,
            ),
        ];
        for (arch, estimator, supervisor, period, mode, guard) in table {
            assert_eq!(arch.uses_estimator(), estimator, "{arch}");
            assert_eq!(arch.uses_supervisor(), supervisor, "{arch}");
            assert_eq!(arch.filter_period_s(0.4, 0.05), period, "{arch}");
            assert_eq!(arch.uses_filter(), period.is_some(), "{arch}");
            assert_eq!(arch.execution_mode(), mode, "{arch}");
            assert_eq!(
                arch.uses_path_follower(),
                mode == ExecutionMode::PathFollowing,
                "{arch}"
            );
            let p = ObstacleGuardParams::default();
            assert_eq!(arch.guard(p), guard.then_some(p), "{arch}");
        }
    }

    #[test]
    fn names_parse_back_and_unknown_names_are_refused() {
        for arch in Architecture::ALL {
            assert_eq!(arch.name().parse::<Architecture>(), Ok(arch));
        }
        assert_eq!("iv".parse::<Architecture>(), Ok(Architecture::Final));
        let e = "V".parse::<Architecture>().unwrap_err();
        assert_eq!(
            e.to_string(),
            "unknown architecture `V`: expected one of direct, I, II, III, final"
        );
    }
}
