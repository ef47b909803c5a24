//! TOTO's open-loop chunk execution: every H steps the policy predicts H actions, which are then
//! played one per step; the counter restarts with each episode.

/// Per-environment chunk state.
#[derive(Debug, Clone, Default)]
pub struct ChunkPlayer {
    chunk: Vec<[f32; 7]>,
    t: usize,
}

impl ChunkPlayer {
    /// Whether the next step needs a new prediction (every H steps from the episode's start).
    pub fn needs_prediction(&self) -> bool {
        self.t % self.chunk.len().max(1) == 0 || self.chunk.is_empty()
    }

    /// Stores a predicted chunk: H x 7 floats.
    pub fn set_chunk(&mut self, flat: &[f32]) {
        self.chunk = flat.chunks_exact(7).map(|a| a.try_into().unwrap()).collect();
    }

    /// The action for this step.
    pub fn next_action(&mut self) -> [f32; 7] {
        let a = self.chunk[self.t % self.chunk.len()];
        self.t += 1;
        a
    }

    pub fn reset(&mut self) {
        *self = ChunkPlayer::default();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn predicts_every_h_steps_and_plays_the_chunk_in_order() {
        let mut p = ChunkPlayer::default();
        let mut played = vec![];
        let mut predictions = 0;
        for _ in 0..7 {
            if p.needs_prediction() {
                predictions += 1;
                let base = predictions as f32 * 10.0;
                p.set_chunk(&(0..21).map(|i| base + (i / 7) as f32).collect::<Vec<_>>());
            }
            played.push(p.next_action()[0]);
        }
        assert_eq!(predictions, 3);
        assert_eq!(played, vec![10.0, 11.0, 12.0, 20.0, 21.0, 22.0, 30.0]);
        p.reset();
        assert!(p.needs_prediction());
    }
}
