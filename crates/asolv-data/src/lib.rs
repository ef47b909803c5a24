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
//!   states.npy    (T+1, S) MuJoCo's integration state (mj_getState, mjSTATE_INTEGRATION: time,
//!                          qpos, qvel, act, qacc_warmstart, ctrl, ...) before each action and
//!                          after the last; with the container position in episode.json it puts
//!                          the simulation back exactly, to re-render or to continue
//!   frames.npy    (F, 240, 320, 3) uint8, optional: camera frames of steps 0, k, 2k, ...
//! ```

pub mod collect;
pub mod episode;
pub mod replay_input;
pub mod toto;

pub use collect::{CollectConfig, Collected, DatasetIndex, EpisodeRecord, collect};
pub use episode::Episode;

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
