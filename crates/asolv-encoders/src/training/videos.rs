//! Training videos and SOLV's 5-frame windows: a window around frame t holds frames t-N..t+N
//! of one video; neighbours past either end are missing (padded with zeros and masked).

use std::path::{Path, PathBuf};

use image::RgbImage;
use rand::Rng;

use crate::EncoderError;
use crate::preprocess::{collect_image_paths, load_image};

/// Videos as frame sequences; frames are decoded on demand.
pub trait VideoSource: Sync {
    fn videos(&self) -> usize;
    fn frames(&self, video: usize) -> usize;
    fn frame(&self, video: usize, t: usize) -> Result<RgbImage, EncoderError>;
    /// The frame's depth map at the training size (row-major metres), where the source has
    /// one (simulator videos; recorded videos have none).
    fn depth(&self, video: usize, t: usize) -> Option<&[f32]>;
    /// The static scene behind the videos, where their camera is fixed (see [`median_frame`]).
    fn background(&self) -> Option<&RgbImage>;
    /// Identifies the data for checkpoints: a run resumes only on the data it started with.
    fn fingerprint(&self) -> String;

    fn total_frames(&self) -> usize {
        (0..self.videos()).map(|v| self.frames(v)).sum()
    }
}

/// One folder of JPEG/PNG frames per video, frames in name order: the extracted-frame layout of
/// YouTube-VIS (`JPEGImages/<video>/00000.jpg`) and Something-Something.
pub struct FrameFolders {
    root: PathBuf,
    videos: Vec<Vec<PathBuf>>,
}

impl FrameFolders {
    /// Every sub-folder of `root` holding at least one frame is a video (sorted by name).
    pub fn open(root: &Path) -> Result<Self, EncoderError> {
        let err = |reason: String| EncoderError::Image { path: root.to_path_buf(), reason };
        let mut dirs: Vec<PathBuf> = std::fs::read_dir(root)
            .map_err(|e| err(e.to_string()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .collect();
        dirs.sort();
        let mut videos = Vec::new();
        for d in dirs {
            let frames = collect_image_paths(&[d])?;
            if !frames.is_empty() {
                videos.push(frames);
            }
        }
        if videos.is_empty() {
            return Err(err("no video folders (one sub-folder of JPEG/PNG frames per video) found".into()));
        }
        Ok(FrameFolders { root: root.to_path_buf(), videos })
    }
}

impl VideoSource for FrameFolders {
    fn videos(&self) -> usize {
        self.videos.len()
    }

    fn frames(&self, video: usize) -> usize {
        self.videos[video].len()
    }

    fn frame(&self, video: usize, t: usize) -> Result<RgbImage, EncoderError> {
        load_image(&self.videos[video][t])
    }

    fn depth(&self, _video: usize, _t: usize) -> Option<&[f32]> {
        None
    }

    fn background(&self) -> Option<&RgbImage> {
        None
    }

    fn fingerprint(&self) -> String {
        let counts: Vec<usize> = self.videos.iter().map(Vec::len).collect();
        format!("frames:{}:{counts:?}", self.root.display())
    }
}

/// Videos held in memory (e.g. rendered by the simulator).
pub struct InMemoryVideos {
    pub videos: Vec<Vec<RgbImage>>,
    /// Per video and frame, its depth map at the frames' size; empty when there is none.
    pub depths: Vec<Vec<Vec<f32>>>,
    /// The fixed camera's view without what moves (e.g. [`median_frame`] of the videos).
    pub background: Option<RgbImage>,
    /// What the frames are, for the fingerprint (e.g. "sim:seeds 2000000..2000024, every 10").
    pub label: String,
}

impl VideoSource for InMemoryVideos {
    fn videos(&self) -> usize {
        self.videos.len()
    }

    fn frames(&self, video: usize) -> usize {
        self.videos[video].len()
    }

    fn frame(&self, video: usize, t: usize) -> Result<RgbImage, EncoderError> {
        Ok(self.videos[video][t].clone())
    }

    fn depth(&self, video: usize, t: usize) -> Option<&[f32]> {
        self.depths.get(video).and_then(|v| v.get(t)).map(Vec::as_slice)
    }

    fn background(&self) -> Option<&RgbImage> {
        self.background.as_ref()
    }

    fn fingerprint(&self) -> String {
        let counts: Vec<usize> = self.videos.iter().map(Vec::len).collect();
        format!("memory:{}:{counts:?}", self.label)
    }
}

/// The per-pixel, per-channel median of up to `max_frames` frames spread evenly over all videos
/// (all the same size, at least one): under a fixed camera, the scene without what moves in it
/// or changes between videos, as long as each pixel shows the static scene in most frames.
pub fn median_frame(videos: &[Vec<RgbImage>], max_frames: usize) -> Option<RgbImage> {
    let all: Vec<&RgbImage> = videos.iter().flatten().collect();
    let first = all.first()?;
    let stride = all.len().div_ceil(max_frames.max(1));
    let sample: Vec<&RgbImage> = all.iter().step_by(stride).copied().collect();
    let mut out = RgbImage::new(first.width(), first.height());
    let mut values = Vec::with_capacity(sample.len());
    for (x, y, px) in out.enumerate_pixels_mut() {
        for c in 0..3 {
            values.clear();
            values.extend(sample.iter().map(|f| f.get_pixel(x, y).0[c]));
            let mid = values.len() / 2;
            px.0[c] = *values.select_nth_unstable(mid).1;
        }
    }
    Some(out)
}

/// A training window: for each of its 2N+1 slots, the (video, frame) shown, or None (padding).
pub type Window = Vec<Option<(usize, usize)>>;

/// `batch` windows centred on frames drawn uniformly from all frames of all videos (SOLV's
/// dataset items are frames), `context` neighbours on each side.
pub fn sample_windows(source: &dyn VideoSource, batch: usize, context: usize, rng: &mut impl Rng) -> Vec<Window> {
    let lengths: Vec<usize> = (0..source.videos()).map(|v| source.frames(v)).collect();
    let total: usize = lengths.iter().sum();
    (0..batch)
        .map(|_| {
            let mut k = rng.random_range(0..total);
            let mut v = 0;
            while k >= lengths[v] {
                k -= lengths[v];
                v += 1;
            }
            window_at(lengths[v], v, k, context)
        })
        .collect()
}

/// The window around frame `t` of video `v` (which has `len` frames).
pub fn window_at(len: usize, v: usize, t: usize, context: usize) -> Window {
    (0..=2 * context)
        .map(|i| (t + i).checked_sub(context).filter(|&u| u < len).map(|u| (v, u)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn windows_are_padded_past_either_end() {
        assert_eq!(window_at(10, 3, 0, 2), vec![None, None, Some((3, 0)), Some((3, 1)), Some((3, 2))]);
        assert_eq!(window_at(10, 3, 9, 2), vec![Some((3, 7)), Some((3, 8)), Some((3, 9)), None, None]);
        assert_eq!(window_at(1, 0, 0, 1), vec![None, Some((0, 0)), None]);
    }

    #[test]
    fn sampling_covers_every_video_in_proportion_to_its_length() {
        let videos = InMemoryVideos { videos: vec![vec![RgbImage::new(1, 1); 30], vec![RgbImage::new(1, 1); 10]], depths: vec![], background: None, label: "t".into() };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let w = sample_windows(&videos, 4000, 2, &mut rng);
        let first = w.iter().filter(|w| w[2].unwrap().0 == 0).count();
        assert!((2800..3200).contains(&first), "{first} of 4000 windows from the 30-frame video");
        assert!(w.iter().all(|w| w[2].is_some()), "the middle frame is always present");
    }

    #[test]
    fn the_median_frame_drops_what_moves() {
        // A bright square visits each position in at most 2 of 5 frames of a grey scene.
        let frame = |t: u32| {
            let mut img = RgbImage::from_pixel(6, 2, image::Rgb([100, 110, 120]));
            img.put_pixel(t, 0, image::Rgb([250, 0, 0]));
            img.put_pixel((t + 1) % 6, 0, image::Rgb([250, 0, 0]));
            img
        };
        let videos = vec![(0..3).map(frame).collect(), (3..5).map(frame).collect()];
        let median = median_frame(&videos, 100).unwrap();
        assert!(median.pixels().all(|p| p.0 == [100, 110, 120]), "{median:?}");
        assert!(median_frame(&[], 10).is_none());
    }
}
