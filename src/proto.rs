//! Protobuf types generated at build time from `schemas/` (see build.rs).

/// pvrkit's own messages (`schemas/pvrkit/step.proto`).
pub mod pvrkit {
    include!(concat!(env!("OUT_DIR"), "/pvrkit.rs"));
}

/// Foxglove's `RawImage` (`schemas/foxglove/RawImage.proto`).
pub mod foxglove {
    include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
}

/// The FileDescriptorSet of every schema, as the Python recorder embeds it in
/// each MCAP schema record.
pub const DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/pvrkit_descriptor_set.bin"));

/// The descriptor set in a temporary file, for the Python side's
/// `--descriptor-set` (removed when dropped).
pub fn descriptor_set_file() -> crate::Result<tempfile::NamedTempFile> {
    let file = tempfile::NamedTempFile::new()
        .map_err(|source| crate::Error::io(std::env::temp_dir(), source))?;
    std::fs::write(file.path(), DESCRIPTOR_SET)
        .map_err(|source| crate::Error::io(file.path(), source))?;
    Ok(file)
}

/// Fully qualified protobuf names, as they appear in MCAP schema records.
pub const STEP_SCHEMA: &str = "pvrkit.Step";
pub const RAW_IMAGE_SCHEMA: &str = "foxglove.RawImage";
