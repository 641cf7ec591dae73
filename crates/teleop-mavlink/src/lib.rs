#![doc = include_str!("../README.md")]

mod bridge;
#[cfg(test)]
mod bridge_tests;
mod codec;
mod depth;
mod error;
pub mod frames;
pub mod link;
mod obstacle;
mod run;
mod serial;
mod settings;
#[cfg(feature = "sim")]
mod sim;
mod sticks;

pub use bridge::{Bridge, Tick, setpoint_type_mask, status_text};
pub use codec::{Counters, Frame, FrameDecoder, encode};
pub use depth::{DepthFrame, DepthSource, NoDepth};
pub use error::BridgeError;
pub use link::{Address, Link, UdpLink, open};
pub use obstacle::{ObstacleSettings, SECTOR_DEG, SECTORS, sector_distances_cm};
pub use run::{RunReport, run};
pub use serial::SerialLink;
pub use settings::{
    BridgeSettings, HOLD_ENDED_TEXT, Hold, LinkRole, ONBOARD_COMPUTER_COMPONENT_ID,
};
#[cfg(feature = "sim")]
pub use sim::{SimulatedDepth, SimulatedDepthSettings};
pub use sticks::{StickCarrot, StickSettings, Sticks};

pub use mavlink;
