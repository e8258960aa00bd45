//! What an environment draw shows the models: the feature noise of the follower's and the
//! speaker's side of a back-translation rollout. The records themselves (trajectory,
//! draw, seeds) live in `records`, below the wire and without torch.

use model::batch::{EnvDropMask, FeatureNoise};
use records::{EnvDropKind, EnvironmentDraw};

/// The feature noise each side of an [`EnvironmentDraw`] is shown.
pub trait DrawNoise {
    /// What the follower is shown in a training rollout whose feature-dropout seed is
    /// `features_seed` and whose usual rate is `feature_dropout`.
    fn follower_noise(&self, features_seed: u64, feature_dropout: f64, dim: usize) -> FeatureNoise;
    /// What the speaker is shown when it writes the instructions.
    fn speaker_noise(&self, dim: usize) -> FeatureNoise;
}

impl DrawNoise for EnvironmentDraw {
    fn follower_noise(&self, features_seed: u64, feature_dropout: f64, dim: usize) -> FeatureNoise {
        match self.kind {
            EnvDropKind::Tied | EnvDropKind::Untied => {
                FeatureNoise::Mask(EnvDropMask::new(self.seed, self.p, dim))
            }
            EnvDropKind::Feat => FeatureNoise::Elementwise {
                seed: features_seed,
                p: self.p,
            },
            EnvDropKind::None => FeatureNoise::Elementwise {
                seed: features_seed,
                p: feature_dropout,
            },
        }
    }

    fn speaker_noise(&self, dim: usize) -> FeatureNoise {
        match self.kind {
            EnvDropKind::Tied => FeatureNoise::Mask(EnvDropMask::new(self.seed, self.p, dim)),
            EnvDropKind::Untied => FeatureNoise::Mask(EnvDropMask::new(self.speaker_seed(), self.p, dim)),
            EnvDropKind::Feat => FeatureNoise::Elementwise {
                seed: self.speaker_seed(),
                p: self.p,
            },
            EnvDropKind::None => FeatureNoise::Clean,
        }
    }
}
