//! Yonder's processes and tools, as one multi-call binary (`yonder <subcommand>`): thin shells
//! that bind the pure `teleop` core to files, shared memory, serial ports and sockets.

pub mod experiment;
pub mod link;
pub mod netem;
pub mod plot;
pub mod scenario_io;
