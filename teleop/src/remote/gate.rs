//! The remote site's epoch gate towards the operator, what the `gateway` service runs: it
//! keeps the robot's latest epoch announcement (a re-synchronising feedback) and sends it
//! again to an operator that needs it.
//!
//! An operator can miss an announcement: it was lost on the link, or the operator connected
//! later. It then keeps issuing commands in an older epoch, which the robot must refuse. Each
//! such command is the StaleEpoch notice: the gate refuses it before it reaches the Command
//! Filter and makes the announcement due again, at most once per
//! [`EpochGate::REPEAT_INTERVAL_NS`] however many stale commands arrive. The operator's reaction
//! is [`crate::local::LocalSite::on_feedback`]: it adopts the newer epoch and re-synchronises its
//! virtual robot. A new operator session gets the announcement too.

/// The gateway's epoch policy, over the announcement type `F` it sends (the gateway keeps the
/// message as published; the simulation a [`super::RemoteFeedback`]).
///
/// ```
/// use teleop::remote::EpochGate;
///
/// let mut gate = EpochGate::new();
/// assert!(gate.admit(0, 0), "no epoch announced yet");
/// gate.on_announcement(3, "epoch 3 at (10, 20)");
/// // A command of epoch 2 is refused and the announcement becomes due at once...
/// assert!(!gate.admit(2, 1_000));
/// assert_eq!(gate.take_due(1_000), Some("epoch 3 at (10, 20)"));
/// // ...and again only 250 ms later, however many stale commands come meanwhile.
/// assert!(!gate.admit(2, 2_000));
/// assert_eq!(gate.next_due_ns(), Some(250_001_000));
/// assert_eq!(gate.take_due(2_000), None);
/// assert!(gate.admit(3, 3_000));
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpochGate<F> {
    latest: Option<(u64, F)>,
    /// When the announcement is due again; `None`: not requested.
    due_ns: Option<i64>,
    last_sent_ns: Option<i64>,
    /// Commands refused because their epoch was older than the announced one.
    pub stale_refused: u64,
    /// Announcements sent again.
    pub repeats: u64,
}

impl<F: Copy> Default for EpochGate<F> {
    fn default() -> Self {
        Self::new()
    }
}

impl<F: Copy> EpochGate<F> {
    /// The shortest time between two repeats of the announcement.
    pub const REPEAT_INTERVAL_NS: i64 = 250_000_000;

    pub fn new() -> Self {
        Self {
            latest: None,
            due_ns: None,
            last_sent_ns: None,
            stale_refused: 0,
            repeats: 0,
        }
    }

    /// The epoch of the latest announcement, if any.
    pub fn epoch(&self) -> Option<u64> {
        self.latest.map(|(e, _)| e)
    }

    /// The latest announcement, if any.
    pub fn announcement(&self) -> Option<F> {
        self.latest.map(|(_, f)| f)
    }

    /// An announcement of `epoch` passed towards the operator: it replaces an older one.
    pub fn on_announcement(&mut self, epoch: u64, announcement: F) {
        if self.epoch().is_none_or(|e| epoch >= e) {
            self.latest = Some((epoch, announcement));
        }
    }

    /// A command of `epoch` arrived at `now_ns`: `false` when it is older than the announced
    /// epoch (refused; the announcement becomes due).
    pub fn admit(&mut self, epoch: u64, now_ns: i64) -> bool {
        match self.epoch() {
            Some(e) if epoch < e => {
                self.stale_refused += 1;
                self.request(now_ns);
                false
            }
            _ => true,
        }
    }

    /// An operator needs the announcement (a stale command, a new session): due now, or one
    /// repeat interval after the last one sent.
    pub fn request(&mut self, now_ns: i64) {
        if self.due_ns.is_none() {
            let earliest = self
                .last_sent_ns
                .map_or(i64::MIN, |t| t.saturating_add(Self::REPEAT_INTERVAL_NS));
            self.due_ns = Some(now_ns.max(earliest));
        }
    }

    /// A new operator run drives: the announcement before it is void (the run's own follows,
    /// at the robot's new epoch) and the next one is due at once.
    pub fn restart(&mut self, now_ns: i64) {
        self.latest = None;
        self.request(now_ns);
    }

    /// When the announcement is due (`None`: not requested, or nothing announced yet).
    pub fn next_due_ns(&self) -> Option<i64> {
        self.latest.and(self.due_ns)
    }

    /// The announcement to send again at `now_ns`, when it is due.
    pub fn take_due(&mut self, now_ns: i64) -> Option<F> {
        let (_, f) = self.latest?;
        if self.due_ns.is_none_or(|t| now_ns < t) {
            return None;
        }
        self.due_ns = None;
        self.last_sent_ns = Some(now_ns);
        self.repeats += 1;
        Some(f)
    }
}
