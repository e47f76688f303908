//! The cache key: everything that determines a feature, hashed. Two caches
//! with the same key hold interchangeable features; anything else is refused.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::archive::EpisodeMeta;

/// The parts of a cache key, as stored in `_cache.json` and in every file's
/// Parquet key-value metadata.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CacheKey {
    /// PVR registry id, e.g. `mocov2-resnet50`.
    pub pvr: String,
    /// SHA-256 of the weights file, `None` for PVRs without weights.
    pub weights_sha256: Option<String>,
    /// The encoder's preprocessing and any other setting that changes outputs.
    pub preprocessing: serde_json::Value,
    /// The camera whose frames were encoded.
    pub camera: String,
    /// Source image size (width, height) in pixels.
    pub image_size: (u32, u32),
    /// Render quality of the source archive (`default` / `fast`).
    pub render_quality: String,
}

impl CacheKey {
    /// A short stable hash of the parts (hex, 16 characters). serde_json
    /// writes struct fields in declaration order and object keys sorted
    /// (no `preserve_order` feature), so the text is canonical.
    pub fn hash(&self) -> String {
        let canonical = serde_json::to_string(self).unwrap_or_default();
        let digest = Sha256::digest(canonical.as_bytes());
        hex::encode(&digest[..8])
    }
}

/// A cache's directory in a cache store: `<root>/<pvr>-<id>`, the id 12 hex
/// digits of a hash of the key and the identity of the archive the features
/// come from. `None`: the archive has no identity yet, so nothing was encoded
/// from it (the directory does not exist).
pub fn store_dir(root: &Path, key: &CacheKey, archive_id: Option<&str>) -> PathBuf {
    let id = match archive_id {
        Some(archive) => {
            let digest = Sha256::digest(format!("{}@{archive}", key.hash()).as_bytes());
            hex::encode(&digest[..6])
        }
        None => "unrecorded".to_string(),
    };
    root.join(format!("{}-{id}", key.pvr))
}

/// The frames a cache's features were computed from: one camera, one frame size,
/// one render quality. `encode` holds every episode of a cache to it, `evaluate`
/// renders a run's rollouts with it, and `inspect` shows features only next to the
/// frames they came from; all three check an archive episode with [`Rendering::mismatch`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rendering {
    pub camera: String,
    /// (width, height) in pixels.
    pub image_size: (u32, u32),
    pub render_quality: String,
}

impl Rendering {
    /// The rendering a cache key records.
    pub fn of_key(key: &CacheKey) -> Self {
        Rendering {
            camera: key.camera.clone(),
            image_size: key.image_size,
            render_quality: key.render_quality.clone(),
        }
    }

    /// The rendering of `camera` in an episode with metadata `meta`.
    pub fn of_episode(meta: &EpisodeMeta, camera: &str) -> Self {
        Rendering {
            camera: camera.to_string(),
            image_size: (meta.image_width, meta.image_height),
            render_quality: meta.render_quality.clone(),
        }
    }

    /// How an episode's frames differ from this rendering, or `None` if the
    /// episode has this camera at this size and render quality.
    pub fn mismatch(&self, meta: &EpisodeMeta) -> Option<String> {
        if !meta.cameras.contains(&self.camera) {
            return Some(format!(
                "it has no camera '{}' (it has {})",
                self.camera,
                meta.cameras.join(", ")
            ));
        }
        let size = (meta.image_width, meta.image_height);
        (size != self.image_size || meta.render_quality != self.render_quality).then(|| {
            format!(
                "its frames are {}×{} '{}', not {}×{} '{}'",
                size.0,
                size.1,
                meta.render_quality,
                self.image_size.0,
                self.image_size.1,
                self.render_quality
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(cameras: &[&str], size: u32, render: &str) -> EpisodeMeta {
        EpisodeMeta {
            task: "drawer-open".into(),
            env_name: "drawer-open-v3".into(),
            split: "train".into(),
            seed: 0,
            cameras: cameras.iter().map(|c| c.to_string()).collect(),
            image_width: size,
            image_height: size,
            max_steps: 175,
            post_success_steps: 0,
            render_quality: render.into(),
            schema_version: 1,
            all: Default::default(),
        }
    }

    #[test]
    fn a_rendering_names_what_an_episode_lacks() {
        let rendering = Rendering::of_key(&key());
        assert_eq!(
            rendering.mismatch(&meta(&["corner2", "corner"], 64, "default")),
            None
        );
        let camera = rendering
            .mismatch(&meta(&["corner2"], 64, "default"))
            .unwrap();
        assert!(
            camera.contains("no camera 'corner'") && camera.contains("corner2"),
            "{camera}"
        );
        let size = rendering
            .mismatch(&meta(&["corner"], 128, "default"))
            .unwrap();
        assert!(
            size.contains("128×128 'default', not 64×64 'default'"),
            "{size}"
        );
        let quality = rendering.mismatch(&meta(&["corner"], 64, "fast")).unwrap();
        assert!(quality.contains("'fast', not 64×64 'default'"), "{quality}");
        assert_eq!(
            Rendering::of_episode(&meta(&["corner"], 64, "default"), "corner"),
            rendering
        );
    }

    fn key() -> CacheKey {
        CacheKey {
            pvr: "pixels".into(),
            weights_sha256: None,
            preprocessing: serde_json::json!({"size": 32, "mean": [0.5, 0.5, 0.5]}),
            camera: "corner".into(),
            image_size: (64, 64),
            render_quality: "default".into(),
        }
    }

    #[test]
    fn the_hash_changes_with_every_part() {
        let base = key().hash();
        assert_eq!(base, key().hash());
        let mut other = key();
        other.camera = "corner2".into();
        assert_ne!(other.hash(), base);
        let mut other = key();
        other.weights_sha256 = Some("ab".into());
        assert_ne!(other.hash(), base);
        let mut other = key();
        other.preprocessing = serde_json::json!({"size": 64});
        assert_ne!(other.hash(), base);
        let mut other = key();
        other.image_size = (128, 128);
        assert_ne!(other.hash(), base);
    }
}
