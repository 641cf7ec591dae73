#![doc = include_str!("../README.md")]

mod closed_loop;
mod controller;
mod dynamics;
mod error;
mod identification;
mod params;
mod predictor;

pub use closed_loop::ClosedLoop;
pub use controller::{
    ControllerSetpoints, ControllerSettings, MixerSaturation, PositionController, PositionReference,
};
pub use dynamics::{DynamicsSettings, Quadrotor, QuadrotorState};
pub use error::MavModelError;
pub use identification::{
    ClosedLoopIdentifier, ClosedLoopModel, IdentifierSettings, PositionIdentifier, PositionModel,
    PositionVelocityIdentifier, PositionVelocityModel,
};
pub use params::{
    GRAVITY_M_S2, HOLYBRO_S500_BODY_BOX_M, RMF_OWL_BODY_BOX_M, VehicleParams, gravity_w,
};
pub use predictor::{
    LoopPredictor, PredictedState, PredictionEnd, PredictorSettings, PredictorStart,
};
