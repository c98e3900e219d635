//! Serial devices of the robot PC: the device I/O layer that keeps a port open across
//! unplugging ([`port`]), and simulated devices on pseudo-terminals so that the real device
//! code runs in every test ([`sim_devices`]).
//!
//! The protocols they speak are the `serial` crate's: pure code, no I/O, no clock, no
//! allocation, fuzzed on its own. Its modules and line-budget constants are re-exported here,
//! beside the port parameters, so that the device code finds everything under one path.

pub mod port;
pub mod sim_devices;

pub use ::serial::{
    BITS_PER_BYTE_8N1, CONTROL_RATE_HZ, RF_LINK_BAUD, VISION_BAUD, VISION_RATE_HZ, byte_time_s,
    frame, line_load, robot_link, vision,
};
pub use rt_config::serial::{Lm629Scale, NoiseParams, PortParams};
