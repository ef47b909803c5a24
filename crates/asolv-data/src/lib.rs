//! Offline pouring datasets: the scripted expert's demonstrations recorded like TOTO's
//! (82 successes, 21 failures by default), stored so that every frame can be re-rendered.
//!
//! Layout of a dataset folder (arrays are `.npy`, float64, C order; T = episode length):
//! ```text
//! dataset.json             settings, MuJoCo version, the kept episodes and how far collection got
//! episode_NNNNN/
//!   episode.json           seed, noise, initial state, final reward, success, length
//!   actions.npy   (T, 7)   normalised joint targets sent
//!   joints.npy    (T+1, 7) arm joint angles before each action, and after the last
//!   rewards.npy   (T,)     reward after each action
//!   qpos.npy      (T+1, nq) full MuJoCo positions (with the container position in episode.json,
//!                          enough to re-render any frame exactly)
//! ```

pub mod collect;
pub mod toto;

pub use collect::{CollectConfig, Collected, DatasetIndex, EpisodeRecord, collect};

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error(transparent)]
    Sim(#[from] asolv_sim::SimError),
    #[error(transparent)]
    Format(#[from] asolv_formats::FormatError),
    #[error("{path}: {reason}")]
    File { path: String, reason: String },
    #[error("{0}")]
    Invalid(String),
}
