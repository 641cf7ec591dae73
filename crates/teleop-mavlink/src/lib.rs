#![doc = include_str!("../README.md")]

mod bridge;
mod codec;
mod depth;
mod error;
pub mod frames;
pub mod link;
mod obstacle;
mod run;
#[cfg(feature = "sim")]
mod sim;
mod sticks;

pub use bridge::{
    Bridge, BridgeSettings, HOLD_ENDED_TEXT, Hold, LinkRole, ONBOARD_COMPUTER_COMPONENT_ID, Tick,
    setpoint_type_mask, status_text,
};
pub use codec::{Counters, Frame, FrameDecoder, encode};
pub use depth::{DepthFrame, DepthSource, NoDepth};
pub use error::BridgeError;
pub use link::{Address, Link, UdpLink};
pub use obstacle::{ObstacleSettings, SECTOR_DEG, SECTORS, sector_distances_cm};
pub use run::{RunReport, run};
#[cfg(feature = "sim")]
pub use sim::{SimulatedDepth, SimulatedDepthSettings};
pub use sticks::{StickCarrot, StickSettings, Sticks};

pub use mavlink;
