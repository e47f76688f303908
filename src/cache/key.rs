//! The cache key: everything that determines a feature, hashed. Two caches
//! with the same key hold interchangeable features; anything else is refused.

use sha2::{Digest, Sha256};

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

#[cfg(test)]
mod tests {
    use super::*;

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
