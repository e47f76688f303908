//! Temporal feature augmentations (paper §V): the one implementation that the
//! trainer, the policy at run time and `pvrkit metrics --augment` all use.
//!
//! - TE: a 64-d sin/cos encoding of the timestep index n, scale 100,
//!   concatenated to the features. The default is the standard sinusoidal
//!   form, angle_k = n / 100^(2k/64), k = 0..32, as (sin, cos) pairs.
//!   `te-paper-eq` is the paper's printed equation taken literally,
//!   angle_k = 2^k π n / 100^k: for integer n its first pair is (0, ±1) at
//!   every step (sin πn = 0), and the frequencies (2/100)^k π vanish past
//!   k = 1, so only the k = 1 pair (period 100 steps) really varies — the
//!   encoding degenerates to about two useful dimensions.
//! - FLARE: [z_t, z_t − z_{t−1}, z_{t−1} − z_{t−2}], the history padded with
//!   the episode's first frame (so both deltas are 0 at t = 0).

/// Dimension of the timestep encoding.
pub const TE_DIM: usize = 64;
/// The TE scale parameter s.
pub const TE_SCALE: f64 = 100.0;

#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Augmentation {
    /// The PVR features alone.
    None,
    /// Timestep encoding, standard sinusoidal form.
    Te,
    /// Timestep encoding exactly as the paper's equation prints it.
    TePaperEq,
    /// FLARE: features and their two latest differences.
    Flare,
}

impl std::fmt::Display for Augmentation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Augmentation::None => "none",
            Augmentation::Te => "te",
            Augmentation::TePaperEq => "te-paper-eq",
            Augmentation::Flare => "flare",
        })
    }
}

/// The TE vector of timestep `n` (standard form).
pub fn timestep_encoding(n: u32) -> [f32; TE_DIM] {
    let mut out = [0.0; TE_DIM];
    for k in 0..TE_DIM / 2 {
        let angle = f64::from(n) / TE_SCALE.powf(2.0 * k as f64 / TE_DIM as f64);
        out[2 * k] = angle.sin() as f32;
        out[2 * k + 1] = angle.cos() as f32;
    }
    out
}

/// The TE vector of timestep `n` as the paper's equation prints it.
pub fn timestep_encoding_paper_eq(n: u32) -> [f32; TE_DIM] {
    let mut out = [0.0; TE_DIM];
    for k in 0..TE_DIM / 2 {
        let angle =
            2f64.powi(k as i32) * std::f64::consts::PI * f64::from(n) / TE_SCALE.powi(k as i32);
        out[2 * k] = angle.sin() as f32;
        out[2 * k + 1] = angle.cos() as f32;
    }
    out
}

impl Augmentation {
    /// Width of the augmentation vector for `dim`-d features.
    pub fn extra_dim(self, dim: usize) -> usize {
        match self {
            Augmentation::None => 0,
            Augmentation::Te | Augmentation::TePaperEq => TE_DIM,
            Augmentation::Flare => 2 * dim,
        }
    }

    /// TE in either form (a vector that depends only on the timestep).
    pub fn is_timestep_encoding(self) -> bool {
        matches!(self, Augmentation::Te | Augmentation::TePaperEq)
    }

    /// Width of the augmented features: `dim + extra_dim(dim)`.
    pub fn output_dim(self, dim: usize) -> usize {
        dim + self.extra_dim(dim)
    }

    /// Appends the augmentation vector of step `n` to `out`, given the
    /// features of steps n, n−1, n−2 (padded with the first frame).
    fn push_extra(
        self,
        n: u32,
        current: &[f32],
        previous: &[f32],
        before: &[f32],
        out: &mut Vec<f32>,
    ) {
        match self {
            Augmentation::None => {}
            Augmentation::Te => out.extend_from_slice(&timestep_encoding(n)),
            Augmentation::TePaperEq => out.extend_from_slice(&timestep_encoding_paper_eq(n)),
            Augmentation::Flare => {
                out.extend(current.iter().zip(previous).map(|(a, b)| a - b));
                out.extend(previous.iter().zip(before).map(|(a, b)| a - b));
            }
        }
    }

    /// Augments one whole episode: `features` is `rows × dim`, row n being
    /// step n. Returns `rows × output_dim(dim)`, or with `only_extra` the
    /// augmentation vectors alone (`rows × extra_dim(dim)`).
    pub fn apply_episode(self, features: &[f32], dim: usize, only_extra: bool) -> Vec<f32> {
        let rows = if dim == 0 { 0 } else { features.len() / dim };
        let width = if only_extra {
            self.extra_dim(dim)
        } else {
            self.output_dim(dim)
        };
        let mut out = Vec::with_capacity(rows * width);
        let row = |n: usize| &features[n * dim..(n + 1) * dim];
        for n in 0..rows {
            if !only_extra {
                out.extend_from_slice(row(n));
            }
            self.push_extra(
                n as u32,
                row(n),
                row(n.saturating_sub(1)),
                row(n.saturating_sub(2)),
                &mut out,
            );
        }
        out
    }
}

/// The same augmentation one step at a time, for a policy acting in a
/// rollout: keeps the two previous feature vectors FLARE needs.
#[derive(Clone, Debug)]
pub struct OnlineAugmenter {
    kind: Augmentation,
    previous: Option<Vec<f32>>,
    before: Option<Vec<f32>>,
}

impl OnlineAugmenter {
    pub fn new(kind: Augmentation) -> Self {
        OnlineAugmenter {
            kind,
            previous: None,
            before: None,
        }
    }

    /// Forgets the history: call at the start of every episode.
    pub fn reset(&mut self) {
        self.previous = None;
        self.before = None;
    }

    /// The augmented features of step `n` with features `current`.
    pub fn push(&mut self, n: u32, current: &[f32]) -> Vec<f32> {
        let previous = self.previous.clone().unwrap_or_else(|| current.to_vec());
        let before = self.before.clone().unwrap_or_else(|| previous.clone());
        let mut out = Vec::with_capacity(self.kind.output_dim(current.len()));
        out.extend_from_slice(current);
        self.kind
            .push_extra(n, current, &previous, &before, &mut out);
        self.before = Some(previous);
        self.previous = Some(current.to_vec());
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn te_pins_known_values() {
        let zero = timestep_encoding(0);
        for k in 0..TE_DIM / 2 {
            assert_eq!((zero[2 * k], zero[2 * k + 1]), (0.0, 1.0));
        }
        let ten = timestep_encoding(10);
        // k = 0: angle = 10.
        assert!((ten[0] - 10f32.sin()).abs() < 1e-6 && (ten[1] - 10f32.cos()).abs() < 1e-6);
        // k = 16: angle = 10 / 100^(1/2) = 1.
        assert!((ten[32] - 1f32.sin()).abs() < 1e-6 && (ten[33] - 1f32.cos()).abs() < 1e-6);
        // k = 31: angle = 10 / 100^(62/64).
        let angle = 10.0 / 100f64.powf(62.0 / 64.0);
        assert!((ten[62] as f64 - angle.sin()).abs() < 1e-6);
    }

    #[test]
    fn te_paper_eq_degenerates_for_integer_steps() {
        for n in [0u32, 1, 7, 50, 174] {
            let v = timestep_encoding_paper_eq(n);
            // sin(π n) = 0 and cos(π n) = ±1 at every integer step.
            assert!(v[0].abs() < 1e-4, "n = {n}: {}", v[0]);
            assert!((v[1].abs() - 1.0).abs() < 1e-6);
            // k = 1: angle = 2π n / 100.
            let angle = 2.0 * std::f64::consts::PI * f64::from(n) / 100.0;
            assert!((v[2] as f64 - angle.sin()).abs() < 1e-6);
            // k >= 5: angle = (2/100)^k π n < 1e-6: (0, 1) for any step of an episode.
            for k in 5..TE_DIM / 2 {
                assert!(v[2 * k].abs() < 1e-5 && (v[2 * k + 1] - 1.0).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn flare_pads_the_first_two_steps_with_the_first_frame() {
        let features = [1.0, 10.0, 2.0, 20.0, 4.0, 40.0, 8.0, 80.0];
        let out = Augmentation::Flare.apply_episode(&features, 2, false);
        assert_eq!(out.len(), 4 * 6);
        assert_eq!(&out[0..6], &[1.0, 10.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(&out[6..12], &[2.0, 20.0, 1.0, 10.0, 0.0, 0.0]);
        assert_eq!(&out[12..18], &[4.0, 40.0, 2.0, 20.0, 1.0, 10.0]);
        assert_eq!(&out[18..24], &[8.0, 80.0, 4.0, 40.0, 2.0, 20.0]);
        let extra = Augmentation::Flare.apply_episode(&features, 2, true);
        assert_eq!(&extra[8..12], &[2.0, 20.0, 1.0, 10.0]);
    }

    #[test]
    fn online_augmentation_equals_the_whole_episode_version() {
        let features: Vec<f32> = (0..5 * 3).map(|i| (i as f32 * 0.7).sin()).collect();
        for kind in [
            Augmentation::None,
            Augmentation::Te,
            Augmentation::TePaperEq,
            Augmentation::Flare,
        ] {
            let whole = kind.apply_episode(&features, 3, false);
            let mut online = OnlineAugmenter::new(kind);
            for round in 0..2 {
                online.reset();
                let stepped: Vec<f32> = (0..5)
                    .flat_map(|n| online.push(n as u32, &features[n * 3..n * 3 + 3]))
                    .collect();
                assert_eq!(stepped, whole, "{kind}, round {round}");
            }
        }
    }
}
