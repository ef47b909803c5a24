//! Training samples from trajectories: TOTO's BC windows.

use crate::PolicyError;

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

/// TOTO's BC samples: from successful trajectories only, for each observed step t with
/// `t < T - H` (Python's `range(T - H)`), input = observation t, label = `actions[t..t+H]`
/// flattened (7H values).
pub fn bc_samples(trajectories: &[Trajectory], horizon: usize) -> Result<Samples, PolicyError> {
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
        for t in (0..tr.len().saturating_sub(horizon)).step_by(tr.stride) {
            s.inputs.extend_from_slice(tr.observation(t));
            s.labels.extend(tr.actions[t..t + horizon].iter().flatten());
        }
    }
    if s.is_empty() {
        return Err(PolicyError::Invalid(format!("no successful trajectory longer than the horizon {horizon}")));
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
        // T = 5, H = 2: t in 0..3; a failed trajectory contributes nothing.
        let s = bc_samples(&[traj(5, 1, true), traj(9, 1, false)], 2).unwrap();
        assert_eq!((s.len(), s.in_dim, s.out_dim), (3, 2, 14));
        assert_eq!(s.inputs, vec![0.0, -0.0, 1.0, -1.0, 2.0, -2.0]);
        let label = |t: usize| [vec![t as f32; 7], vec![(t + 1) as f32; 7]].concat();
        assert_eq!(s.labels, [label(0), label(1), label(2)].concat());
    }

    #[test]
    fn strided_observations_give_windows_at_the_observed_steps() {
        // T = 25, stride 10, H = 10: observed steps 0, 10, 20; windows need t < 15.
        let s = bc_samples(&[traj(25, 10, true)], 10).unwrap();
        assert_eq!(s.inputs, vec![0.0, -0.0, 10.0, -10.0]);
        assert_eq!(&s.labels[70..77], &[10.0; 7]);
    }

    #[test]
    fn inconsistent_trajectories_are_errors() {
        let mut t = traj(5, 1, true);
        t.observations.pop();
        assert!(bc_samples(&[t], 2).is_err());
        let mut t = traj(5, 1, true);
        t.actions[1][3] = f32::NAN;
        assert!(bc_samples(&[t], 2).unwrap_err().to_string().contains("non-finite"));
        assert!(bc_samples(&[traj(5, 1, false)], 2).is_err(), "no successes");
        assert!(bc_samples(&[traj(2, 1, true)], 2).is_err(), "too short");
    }
}
