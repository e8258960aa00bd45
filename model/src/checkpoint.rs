//! Checkpoints: a folder with `model.safetensors` (keys mirror the model's struct tree,
//! loadable from PyTorch), `optimizer.safetensors` and `manifest.json` (config,
//! vocabulary, dataset hash, step, seeds). Written to a temporary folder, then renamed.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Tensor, nn};

use crate::follower::FollowerConfig;
use crate::speaker::SpeakerConfig;
use crate::vocab::Vocab;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    pub format: u32,
    pub follower: FollowerConfig,
    pub vocab: Vocab,
    /// xxh3-64 of the training split file and the feature store's key table and header.
    pub dataset_hash: String,
    pub feature_store: String,
    pub iteration: u64,
    pub seed: u64,
    pub mode: String,
    pub lr: f64,
    /// The training settings of the run that wrote it (what `--resume` continues).
    #[serde(default)]
    pub training: serde_json::Value,
    /// The iterations of the checkpoints whose weights were averaged into this one
    /// ([`average`]); empty for a checkpoint a run wrote.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub averaged: Vec<u64>,
}

/// The manifest of a speaker checkpoint (`learner speaker`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SpeakerManifest {
    pub format: u32,
    pub speaker: SpeakerConfig,
    pub vocab: Vocab,
    pub dataset_hash: String,
    pub feature_store: String,
    pub iteration: u64,
    pub seed: u64,
    pub lr: f64,
    #[serde(default)]
    pub training: serde_json::Value,
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: bad manifest: {source}")]
    Manifest {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{path}: {source}")]
    Tensors { path: PathBuf, source: tch::TchError },
    #[error(
        "{path}: checkpoint expects {expected}-d visual features but the feature store has {actual}-d ones"
    )]
    FeatureSize {
        path: PathBuf,
        expected: i64,
        actual: i64,
    },
    #[error("{path}: {reason}")]
    Optimizer { path: PathBuf, reason: String },
    #[error("{path}: cannot be averaged with {first}: {reason}")]
    Incompatible {
        path: PathBuf,
        first: PathBuf,
        reason: String,
    },
    #[error("{path}: vocabulary has {words} words but the model's embedding has {embedding}")]
    Vocabulary {
        path: PathBuf,
        words: usize,
        embedding: i64,
    },
    #[error(
        "{path}: the speaker's vocabulary ({speaker} words) is not the follower's ({follower} words): train both on the same split with the same --min-count"
    )]
    VocabularyMismatch {
        path: PathBuf,
        speaker: usize,
        follower: usize,
    },
}

/// A save killed between its two renames leaves the previous checkpoint in `dir.old` and
/// no `dir`: put it back (best effort: a read-only folder is left as it is).
fn recover(dir: &Path) {
    let old = dir.with_extension("old");
    if !dir.join("manifest.json").exists() && old.join("manifest.json").exists() && !dir.exists() {
        if let Err(e) = std::fs::rename(&old, dir) {
            tracing::warn!(
                "{}: cannot restore the checkpoint from {}: {e}",
                dir.display(),
                old.display()
            );
        } else {
            tracing::warn!(
                "{}: restored from {} (a save was interrupted)",
                dir.display(),
                old.display()
            );
        }
    }
}

/// Writes `dir` atomically: everything goes to `dir.tmp`, which then replaces `dir`.
pub fn save(
    dir: &Path,
    vs: &nn::VarStore,
    optimizer: &[(String, Tensor)],
    manifest: &impl Serialize,
) -> Result<(), CheckpointError> {
    let io = |path: &Path| {
        let path = path.to_owned();
        move |source| CheckpointError::Io { path, source }
    };
    let tmp = dir.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let model = tmp.join("model.safetensors");
    vs.save(&model).map_err(|source| CheckpointError::Tensors {
        path: model.clone(),
        source,
    })?;
    let opt = tmp.join("optimizer.safetensors");
    let named: Vec<(&str, &Tensor)> = optimizer.iter().map(|(n, t)| (n.as_str(), t)).collect();
    Tensor::write_safetensors(&named, &opt).map_err(|source| CheckpointError::Tensors {
        path: opt.clone(),
        source,
    })?;
    let man = tmp.join("manifest.json");
    std::fs::write(
        &man,
        serde_json::to_string_pretty(manifest).expect("serialisable"),
    )
    .map_err(io(&man))?;
    let old = dir.with_extension("old");
    // A save killed after its first rename leaves `dir.old` behind: stale when `dir` is
    // there (a newer checkpoint), and no longer needed once `tmp`, complete, replaces it.
    if old.exists() && dir.exists() {
        std::fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    if dir.exists() {
        std::fs::rename(dir, &old).map_err(io(dir))?;
    }
    std::fs::rename(&tmp, dir).map_err(io(dir))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    Ok(())
}

pub fn read_manifest(dir: &Path) -> Result<Manifest, CheckpointError> {
    recover(dir);
    let path = dir.join("manifest.json");
    let text = std::fs::read_to_string(&path).map_err(|source| CheckpointError::Io {
        path: path.clone(),
        source,
    })?;
    let mut manifest: Manifest = serde_json::from_str(&text).map_err(|source| CheckpointError::Manifest {
        path: path.clone(),
        source,
    })?;
    manifest.vocab = manifest.vocab.reindex();
    if manifest.vocab.len() as i64 != manifest.follower.vocab_size {
        return Err(CheckpointError::Vocabulary {
            path,
            words: manifest.vocab.len(),
            embedding: manifest.follower.vocab_size,
        });
    }
    Ok(manifest)
}

/// Reads a speaker checkpoint's manifest; its vocabulary must fit its embedding.
pub fn read_speaker_manifest(dir: &Path) -> Result<SpeakerManifest, CheckpointError> {
    let path = dir.join("manifest.json");
    let text = std::fs::read_to_string(&path).map_err(|source| CheckpointError::Io {
        path: path.clone(),
        source,
    })?;
    let mut manifest: SpeakerManifest =
        serde_json::from_str(&text).map_err(|source| CheckpointError::Manifest {
            path: path.clone(),
            source,
        })?;
    manifest.vocab = manifest.vocab.reindex();
    if manifest.vocab.len() as i64 != manifest.speaker.vocab_size {
        return Err(CheckpointError::Vocabulary {
            path,
            words: manifest.vocab.len(),
            embedding: manifest.speaker.vocab_size,
        });
    }
    Ok(manifest)
}

/// Loads a speaker's weights; its feature size must be the store's `feature_dim` and, when
/// `vocab` is given (the follower's), its vocabulary must be that one.
pub fn load_speaker_weights(
    dir: &Path,
    vs: &mut nn::VarStore,
    manifest: &SpeakerManifest,
    feature_dim: i64,
    vocab: Option<&Vocab>,
) -> Result<(), CheckpointError> {
    if manifest.speaker.feature_dim != feature_dim {
        return Err(CheckpointError::FeatureSize {
            path: dir.join("manifest.json"),
            expected: manifest.speaker.feature_dim,
            actual: feature_dim,
        });
    }
    if let Some(v) = vocab
        && v.words() != manifest.vocab.words()
    {
        return Err(CheckpointError::VocabularyMismatch {
            path: dir.join("manifest.json"),
            speaker: manifest.vocab.len(),
            follower: v.len(),
        });
    }
    let path = dir.join("model.safetensors");
    vs.load(&path)
        .map_err(|source| CheckpointError::Tensors { path, source })
}

/// Loads weights into a var store built from the manifest's config; `feature_dim` is the
/// store's D, which must match.
pub fn load_weights(
    dir: &Path,
    vs: &mut nn::VarStore,
    manifest: &Manifest,
    feature_dim: i64,
) -> Result<(), CheckpointError> {
    if manifest.follower.feature_dim != feature_dim {
        return Err(CheckpointError::FeatureSize {
            path: dir.to_owned(),
            expected: manifest.follower.feature_dim,
            actual: feature_dim,
        });
    }
    let path = dir.join("model.safetensors");
    vs.load(&path)
        .map_err(|source| CheckpointError::Tensors { path, source })
}

/// Reads `optimizer.safetensors` of a checkpoint.
pub fn load_optimizer(dir: &Path) -> Result<Vec<(String, Tensor)>, CheckpointError> {
    let path = dir.join("optimizer.safetensors");
    Tensor::read_safetensors(&path).map_err(|source| CheckpointError::Tensors { path, source })
}

/// Averages the follower weights of `dirs` (checkpoints of one run, or of runs with the
/// same model, vocabulary and feature store) into the checkpoint `out`: each weight is the
/// mean of its values, summed in f64. The manifest and the optimizer state are those of the
/// checkpoint with the highest iteration, and the manifest lists the averaged iterations
/// (`averaged`), so `--init`, `--resume`, the evaluator and the services take it as any other.
/// A checkpoint whose sizes, vocabulary, dataset hash or feature store differ from the
/// first's is refused by name, as is a weight file that does not fit its manifest.
pub fn average(dirs: &[PathBuf], out: &Path) -> Result<Manifest, CheckpointError> {
    let (first_dir, rest) = dirs.split_first().ok_or_else(|| CheckpointError::Incompatible {
        path: out.to_owned(),
        first: out.to_owned(),
        reason: "no checkpoint to average".into(),
    })?;
    let first = read_manifest(first_dir)?;
    let mut manifests = vec![first.clone()];
    for dir in rest {
        let m = read_manifest(dir)?;
        let differs = if m.follower != first.follower {
            Some("the model's configuration (sizes, feature width, projection) differs")
        } else if m.vocab.words() != first.vocab.words() {
            Some("the vocabulary differs")
        } else if m.dataset_hash != first.dataset_hash {
            Some("the training split or feature store differs (dataset hash)")
        } else {
            None
        };
        if let Some(reason) = differs {
            return Err(CheckpointError::Incompatible {
                path: dir.clone(),
                first: first_dir.clone(),
                reason: reason.into(),
            });
        }
        manifests.push(m);
    }
    let mut vs = nn::VarStore::new(tch::Device::Cpu);
    let _follower = crate::follower::Follower::new(&vs.root(), first.follower.clone());
    let mut sums: std::collections::BTreeMap<String, Tensor> = Default::default();
    for (dir, m) in dirs.iter().zip(&manifests) {
        load_weights(dir, &mut vs, m, m.follower.feature_dim)?;
        for (name, t) in vs.variables() {
            let t = t.to_kind(tch::Kind::Double);
            match sums.get_mut(&name) {
                Some(sum) => *sum += t,
                // A copy: the next checkpoint is loaded into the same variables.
                None => {
                    sums.insert(name, t.copy());
                }
            }
        }
    }
    let n = dirs.len() as f64;
    tch::no_grad(|| {
        for (name, mut var) in vs.variables() {
            let mean = (&sums[&name] / n).to_kind(var.kind());
            var.copy_(&mean);
        }
    });
    let latest = (0..dirs.len())
        .max_by_key(|&i| manifests[i].iteration)
        .expect("at least one checkpoint");
    let optimizer = load_optimizer(&dirs[latest])?;
    let mut manifest = manifests[latest].clone();
    let mut iterations: Vec<u64> = manifests.iter().map(|m| m.iteration).collect();
    iterations.sort_unstable();
    manifest.averaged = iterations;
    save(out, &vs, &optimizer, &manifest)?;
    Ok(manifest)
}

/// A speaker loaded from its checkpoint for inference (the var store keeps its weights).
#[derive(Debug)]
pub struct LoadedSpeaker {
    pub speaker: crate::speaker::Speaker,
    pub manifest: SpeakerManifest,
    pub vs: nn::VarStore,
}

impl LoadedSpeaker {
    /// The features of `world` as this speaker reads them (its orientation size).
    pub fn featurizer(
        &self,
        store: &sim::features::FeatureStore,
        world: &sim::World,
        device: tch::Device,
    ) -> Result<crate::batch::Featurizer, sim::features::StoreError> {
        crate::batch::Featurizer::new(store, world, self.manifest.speaker.orientation as usize, device)
    }
}

/// Loads the speaker checkpoint `dir` for a store of `feature_dim`-d features; with
/// `vocab`, the speaker must share that (the follower's) vocabulary.
pub fn load_speaker(
    dir: &Path,
    feature_dim: i64,
    device: tch::Device,
    vocab: Option<&Vocab>,
) -> Result<LoadedSpeaker, CheckpointError> {
    let manifest = read_speaker_manifest(dir)?;
    let mut vs = nn::VarStore::new(device);
    let speaker = crate::speaker::Speaker::new(&vs.root(), manifest.speaker.clone());
    load_speaker_weights(dir, &mut vs, &manifest, feature_dim, vocab)?;
    Ok(LoadedSpeaker {
        speaker,
        manifest,
        vs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Writes a follower checkpoint of `config` at `iteration` with weights drawn from
    /// `seed`, and returns its var store.
    fn follower_checkpoint(
        dir: &Path,
        config: &FollowerConfig,
        vocab: &Vocab,
        iteration: u64,
        seed: i64,
    ) -> nn::VarStore {
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let _f = crate::follower::Follower::new(&vs.root(), config.clone());
        let manifest = Manifest {
            format: 1,
            follower: config.clone(),
            vocab: vocab.clone(),
            dataset_hash: "00ff".into(),
            feature_store: "f.r2rf".into(),
            iteration,
            seed: 0,
            mode: "ilrl".into(),
            lr: 1e-4,
            training: serde_json::json!({"iters": iteration}),
            averaged: Vec::new(),
        };
        let optimizer = vec![(
            format!("step{iteration}"),
            Tensor::from_slice(&[iteration as f32]),
        )];
        save(dir, &vs, &optimizer, &manifest).unwrap();
        vs
    }

    /// Each weight of the average is the mean of the checkpoints' (worked out here from
    /// the saved weights); the manifest and optimizer state are the latest's, with the
    /// averaged iterations listed; it loads as any checkpoint; a checkpoint of another
    /// model or vocabulary is refused naming it, and a missing one names its manifest.
    #[test]
    fn the_average_of_checkpoints_is_the_mean_of_each_weight_and_the_latest_manifest() {
        let d = tempfile::tempdir().unwrap();
        let words: Vec<String> = ["<pad>", "<unk>", "<bos>", "<eos>", "left", "stop"]
            .map(String::from)
            .to_vec();
        let vocab = Vocab::from_words(words.clone());
        let config = FollowerConfig::small(vocab.len() as i64, 4);
        let dirs: Vec<PathBuf> = [600, 200, 400]
            .iter()
            .map(|i| d.path().join(format!("ckpt/{i}")))
            .collect();
        let stores: Vec<nn::VarStore> = dirs
            .iter()
            .zip([600u64, 200, 400])
            .enumerate()
            .map(|(k, (dir, it))| follower_checkpoint(dir, &config, &vocab, it, 10 + k as i64))
            .collect();
        let out = d.path().join("avg");
        let manifest = average(&dirs, &out).unwrap();
        assert_eq!(manifest.iteration, 600, "the latest checkpoint's manifest");
        assert_eq!(manifest.averaged, vec![200, 400, 600]);
        assert_eq!(manifest.training, serde_json::json!({"iters": 600}));
        let read = read_manifest(&out).unwrap();
        assert_eq!(
            read, manifest,
            "the manifest on disk lists the averaged iterations"
        );
        let opt = load_optimizer(&out).unwrap();
        assert_eq!(opt.len(), 1);
        assert_eq!(opt[0].0, "step600", "the latest checkpoint's optimizer state");

        let mut vs = nn::VarStore::new(tch::Device::Cpu);
        let _f = crate::follower::Follower::new(&vs.root(), config.clone());
        load_weights(&out, &mut vs, &read, 4).unwrap();
        let averaged = vs.variables();
        let parts: Vec<_> = stores.iter().map(|s| s.variables()).collect();
        assert!(averaged.len() > 10, "every weight of the follower");
        let mut differed = 0;
        for (name, t) in &averaged {
            let values: Vec<Vec<f32>> = parts
                .iter()
                .map(|p| Vec::<f32>::try_from(p[name].flatten(0, -1)).unwrap())
                .collect();
            let got = Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
            for (j, g) in got.iter().enumerate() {
                let mean =
                    (f64::from(values[0][j]) + f64::from(values[1][j]) + f64::from(values[2][j])) / 3.0;
                assert!(
                    (f64::from(*g) - mean).abs() <= 1e-6 * mean.abs().max(1.0),
                    "{name}[{j}]: {g} against {mean}"
                );
                differed += usize::from(values[0][j] != values[1][j]);
            }
        }
        assert!(
            differed > 1000,
            "the checkpoints' weights differ, so the mean is not one of them"
        );

        // Another model's sizes, another vocabulary: refused naming the checkpoint.
        let other = d.path().join("other");
        follower_checkpoint(
            &other,
            &FollowerConfig {
                hidden: 32,
                ..config.clone()
            },
            &vocab,
            800,
            3,
        );
        let err = average(&[dirs[0].clone(), other.clone()], &d.path().join("bad"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("other") && err.contains("configuration"), "{err}");
        let mut swapped = words.clone();
        swapped.swap(4, 5);
        let renamed = d.path().join("renamed");
        follower_checkpoint(&renamed, &config, &Vocab::from_words(swapped), 800, 3);
        let err = average(&[dirs[0].clone(), renamed], &d.path().join("bad"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("renamed") && err.contains("vocabulary"), "{err}");
        let err = average(
            &[dirs[0].clone(), d.path().join("missing")],
            &d.path().join("bad"),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("missing/manifest.json"), "{err}");
        assert!(!d.path().join("bad").exists(), "nothing written when refused");
    }

    /// A save killed after its first rename leaves `dir.old`: the next save still works
    /// (the observed failure: "Directory not empty" on resume), and a save killed between
    /// the renames is undone when the checkpoint is read.
    #[test]
    fn an_interrupted_save_neither_blocks_the_next_nor_loses_the_last() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("last");
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let _ = vs.root().var("w", &[2], nn::Init::Const(1.0));
        let manifest = serde_json::json!({"step": 1});
        save(&dir, &vs, &[], &manifest).unwrap();
        let old = dir.with_extension("old");
        std::fs::create_dir_all(&old).unwrap();
        std::fs::write(old.join("manifest.json"), "{}").unwrap();
        save(&dir, &vs, &[], &manifest).expect("a stale dir.old does not block a save");
        assert!(!old.exists() && dir.join("model.safetensors").exists());
        // Killed between `dir → dir.old` and `dir.tmp → dir`.
        std::fs::rename(&dir, &old).unwrap();
        recover(&dir);
        assert!(
            dir.join("manifest.json").exists() && !old.exists(),
            "the last checkpoint is back"
        );
    }
}
