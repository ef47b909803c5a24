//! Slot colours that stay with their object across a rollout video. A merged slot's index
//! (and so its palette colour) is whatever the merger's clustering gives in each frame, so
//! the robot's colour could jump between frames; each frame's slots are renamed to the
//! previous frame's slot they overlap most (a maximum-overlap assignment), before tinting.

use crate::seg::hungarian_max;
use asolv_encoders::PixelLabels;
use asolv_encoders::masks::overlay;
use image::RgbImage;

/// The previous frame's renamed labels, against which the next frame's slots are matched.
#[derive(Default)]
pub struct SlotColours {
    previous: Option<Vec<u8>>,
}

impl SlotColours {
    /// `frame` with its slots tinted, each slot in the colour of the previous frame's slot it
    /// overlaps most. The background (label k) stays untinted.
    pub fn overlay(&mut self, frame: &RgbImage, segments: &PixelLabels) -> RgbImage {
        let renamed = match &self.previous {
            Some(previous) if previous.len() == segments.labels.len() => rename(&segments.labels, previous, segments.k),
            _ => segments.labels.clone(),
        };
        let out = overlay(frame, &renamed, segments.k);
        self.previous = Some(renamed);
        out
    }
}

/// `labels` with slots 0..k renamed to the names in `previous` they share the most pixels with.
fn rename(labels: &[u8], previous: &[u8], k: usize) -> Vec<u8> {
    let mut overlap = vec![0.0; k * k];
    for (&now, &before) in labels.iter().zip(previous) {
        if (now as usize) < k && (before as usize) < k {
            overlap[now as usize * k + before as usize] += 1.0;
        }
    }
    let names: Vec<u8> = hungarian_max(&overlap, k, k).iter().enumerate().map(|(slot, name)| name.unwrap_or(slot) as u8).collect();
    labels.iter().map(|&l| if (l as usize) < k { names[l as usize] } else { l }).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_slot_keeps_its_colour_when_the_merger_renumbers_it() {
        // Two frames of 4 pixels, k = 3, background 3: the second frame's slots are the first's
        // with 0 and 2 swapped, and one pixel moved from slot 1 to the background.
        let frame = RgbImage::from_pixel(4, 1, image::Rgb([100, 100, 100]));
        let mut colours = SlotColours::default();
        let first = colours.overlay(&frame, &PixelLabels { labels: vec![0, 1, 2, 2], k: 3 });
        let second = colours.overlay(&frame, &PixelLabels { labels: vec![2, 3, 0, 0], k: 3 });
        assert_eq!(colours.previous.as_deref(), Some(&[0, 3, 2, 2][..]), "renamed to the first frame's slots");
        // Pixel 2 is inside its segment (no border): tinted in the first frame's colour.
        assert_eq!(first.get_pixel(2, 0), second.get_pixel(2, 0), "the slot keeps its colour");
        assert_ne!(first.get_pixel(2, 0), frame.get_pixel(2, 0));
    }

    #[test]
    fn a_slot_with_no_overlap_keeps_a_free_name() {
        assert_eq!(rename(&[1, 1, 0, 0], &[0, 0, 2, 2], 3), vec![0, 0, 2, 2]);
        // A slot over what was background (2) takes the one name left over (1).
        assert_eq!(rename(&[2, 0, 0, 1], &[3, 0, 0, 2], 3), vec![1, 0, 0, 2]);
    }
}
