//! Training samples from trajectories: TOTO's BC windows.

use serde::{Deserialize, Serialize};

use crate::PolicyError;

/// Which windows of a trajectory of T steps become BC samples, H the horizon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Windows {
    /// TOTO's (`FrankaDatasetTraj.process_demos`): every start in `range(T - H + 1)`, so the
    /// last chunk ends at the last action; a trajectory no longer than H gives one window from
    /// step 0, its actions padded with the last one.
    #[default]
    Toto,
    /// asolv's before it followed TOTO: starts in `range(T - H)`, the last full chunk left
    /// out, and a trajectory no longer than H gives none.
    Interior,
}

impl std::str::FromStr for Windows {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        asolv_formats::variant::by_name(s, "windows", "toto or interior")
    }
}

/// One trajectory as policies see it. `observations` holds a row of `obs_dim` floats
/// (`[joints(7), representation(D)]`) for steps `0, stride, 2 * stride, ...` below the length;
/// `actions` and `rewards` hold every step.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub obs_dim: usize,
    pub stride: usize,
    pub observations: Vec<f32>,
    /// (T, 7)
    pub actions: Vec<[f32; 7]>,
    /// (T,)
    pub rewards: Vec<f32>,
    /// Final reward > 0.
    pub success: bool,
}

impl Trajectory {
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Observation rows held: steps 0, stride, ... below `len()`.
    pub fn observed_steps(&self) -> usize {
        self.len().div_ceil(self.stride.max(1))
    }

    pub fn observation(&self, step: usize) -> &[f32] {
        let row = step / self.stride;
        &self.observations[row * self.obs_dim..(row + 1) * self.obs_dim]
    }

    fn check(&self, i: usize) -> Result<(), PolicyError> {
        let bad = |m: String| Err(PolicyError::Invalid(format!("trajectory {i}: {m}")));
        if self.stride == 0 || self.obs_dim == 0 {
            return bad("stride and observation size must be positive".into());
        }
        if self.observations.len() != self.observed_steps() * self.obs_dim {
            return bad(format!("{} observation floats, expected {} steps x {}", self.observations.len(), self.observed_steps(), self.obs_dim));
        }
        if self.rewards.len() != self.len() {
            return bad(format!("{} rewards for {} actions", self.rewards.len(), self.len()));
        }
        let values = self.observations.iter().chain(self.actions.iter().flatten()).chain(&self.rewards);
        if values.clone().any(|x| !x.is_finite()) {
            return bad("non-finite values".into());
        }
        Ok(())
    }
}

/// Inputs and labels, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Samples {
    pub in_dim: usize,
    pub out_dim: usize,
    pub inputs: Vec<f32>,
    pub labels: Vec<f32>,
}

impl Samples {
    pub fn len(&self) -> usize {
        self.inputs.len() / self.in_dim.max(1)
    }

    pub fn is_empty(&self) -> bool {
        self.inputs.is_empty()
    }
}

/// TOTO's BC samples: from successful trajectories only, for each observed step t that starts
/// one of the `windows`, input = observation t, label = `actions[t..t+H]` flattened (7H
/// values; past the last action, the last action again).
pub fn bc_samples(trajectories: &[Trajectory], horizon: usize, windows: Windows) -> Result<Samples, PolicyError> {
    let Some(first) = trajectories.first() else { return Err(PolicyError::Invalid("no trajectories".into())) };
    if horizon == 0 {
        return Err(PolicyError::Invalid("the horizon must be at least 1".into()));
    }
    let in_dim = first.obs_dim;
    let mut s = Samples { in_dim, out_dim: 7 * horizon, inputs: vec![], labels: vec![] };
    for (i, tr) in trajectories.iter().enumerate() {
        tr.check(i)?;
        if tr.obs_dim != in_dim {
            return Err(PolicyError::Invalid(format!("trajectory {i} has {} observation values, trajectory 0 has {in_dim}", tr.obs_dim)));
        }
        if !tr.success {
            continue;
        }
        let Some(&last) = tr.actions.last() else { continue };
        let starts = match windows {
            Windows::Toto => (tr.len() + 1).saturating_sub(horizon).max(1),
            Windows::Interior => tr.len().saturating_sub(horizon),
        };
        for t in (0..starts).step_by(tr.stride) {
            s.inputs.extend_from_slice(tr.observation(t));
            s.labels.extend((t..t + horizon).flat_map(|k| tr.actions.get(k).copied().unwrap_or(last)));
        }
    }
    if s.is_empty() {
        let which = match windows {
            Windows::Toto => "no successful trajectory with an action".to_string(),
            Windows::Interior => format!("no successful trajectory longer than the horizon {horizon}"),
        };
        return Err(PolicyError::Invalid(which));
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traj(len: usize, stride: usize, success: bool) -> Trajectory {
        let observed = len.div_ceil(stride);
        Trajectory {
            obs_dim: 2,
            stride,
            observations: (0..observed).flat_map(|r| [(r * stride) as f32, -((r * stride) as f32)]).collect(),
            actions: (0..len).map(|t| [t as f32; 7]).collect(),
            rewards: vec![0.0; len],
            success,
        }
    }

    #[test]
    fn windows_match_hand_computed_ones() {
        // T = 5, H = 2: TOTO's starts are range(4), the last chunk actions 3 and 4; interior
        // ones range(3). A failed trajectory contributes nothing.
        let label = |t: usize| [vec![t as f32; 7], vec![(t + 1) as f32; 7]].concat();
        let s = bc_samples(&[traj(5, 1, true), traj(9, 1, false)], 2, Windows::Toto).unwrap();
        assert_eq!((s.len(), s.in_dim, s.out_dim), (4, 2, 14));
        assert_eq!(s.inputs, vec![0.0, -0.0, 1.0, -1.0, 2.0, -2.0, 3.0, -3.0]);
        assert_eq!(s.labels, [label(0), label(1), label(2), label(3)].concat());
        let s = bc_samples(&[traj(5, 1, true), traj(9, 1, false)], 2, Windows::Interior).unwrap();
        assert_eq!(s.inputs, vec![0.0, -0.0, 1.0, -1.0, 2.0, -2.0]);
        assert_eq!(s.labels, [label(0), label(1), label(2)].concat());
    }

    #[test]
    fn a_trajectory_no_longer_than_the_horizon_is_one_window_padded_with_its_last_action() {
        // T = 2, H = 4: one window from step 0, actions 0, 1, 1, 1 (TOTO's np.tile of the
        // last); T = H = 3: one window, actions 0, 1, 2. Interior windows: none.
        let s = bc_samples(&[traj(2, 1, true), traj(3, 1, true)], 4, Windows::Toto).unwrap();
        assert_eq!(s.inputs, vec![0.0, -0.0, 0.0, -0.0]);
        let actions = |ts: [usize; 4]| ts.iter().flat_map(|&t| [t as f32; 7]).collect::<Vec<_>>();
        assert_eq!(s.labels, [actions([0, 1, 1, 1]), actions([0, 1, 2, 2])].concat());
        assert!(bc_samples(&[traj(2, 1, true)], 4, Windows::Interior).is_err());
    }

    #[test]
    fn strided_observations_give_windows_at_the_observed_steps() {
        // T = 25, stride 10, H = 10: observed steps 0, 10, 20; TOTO's windows start at t <= 15,
        // interior ones at t < 15: both 0 and 10.
        for windows in [Windows::Toto, Windows::Interior] {
            let s = bc_samples(&[traj(25, 10, true)], 10, windows).unwrap();
            assert_eq!(s.inputs, vec![0.0, -0.0, 10.0, -10.0]);
            assert_eq!(&s.labels[70..77], &[10.0; 7]);
        }
        // T = 30: TOTO's t <= 20 takes observed step 20 (actions 20..29), interior t < 20 not.
        assert_eq!(bc_samples(&[traj(30, 10, true)], 10, Windows::Toto).unwrap().len(), 3);
        assert_eq!(bc_samples(&[traj(30, 10, true)], 10, Windows::Interior).unwrap().len(), 2);
    }

    #[test]
    fn inconsistent_trajectories_are_errors() {
        let mut t = traj(5, 1, true);
        t.observations.pop();
        assert!(bc_samples(&[t], 2, Windows::Toto).is_err());
        let mut t = traj(5, 1, true);
        t.actions[1][3] = f32::NAN;
        assert!(bc_samples(&[t], 2, Windows::Toto).unwrap_err().to_string().contains("non-finite"));
        assert!(bc_samples(&[traj(5, 1, false)], 2, Windows::Toto).is_err(), "no successes");
        assert!(bc_samples(&[traj(2, 1, true)], 2, Windows::Interior).is_err(), "too short");
        assert!(bc_samples(&[traj(0, 1, true)], 2, Windows::Toto).is_err(), "empty");
    }
}
