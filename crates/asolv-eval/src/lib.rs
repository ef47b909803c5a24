//! The paper's evaluation protocol (Section III, DESIGN §8): what a policy observes
//! ([`repr`]), representations of a dataset computed once per encoder ([`cache`]), and
//! policies rolled out in many environments in lock-step ([`rollout`]).

pub mod cache;
pub mod plot;
pub mod repr;
pub mod rollout;
pub mod seg;
pub mod slot_colours;
pub mod table;

pub use repr::Representation;
pub use rollout::{EvalConfig, RolloutResult, evaluate};

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Sim(#[from] asolv_sim::SimError),
    #[error(transparent)]
    Data(#[from] asolv_data::DataError),
    #[error(transparent)]
    Encoder(#[from] asolv_encoders::EncoderError),
    #[error(transparent)]
    Policy(#[from] asolv_policy::PolicyError),
    #[error(transparent)]
    Format(#[from] asolv_formats::FormatError),
    #[error("{0}")]
    Invalid(String),
}
