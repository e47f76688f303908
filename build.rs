//! Compiles the protobuf schemas in `schemas/` into Rust types (prost) and a
//! FileDescriptorSet that the binary embeds, so the `.proto` files stay the one
//! source of truth for the Rust reader and the Python recorder alike.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = [
        "schemas/pvrkit/step.proto",
        "schemas/foxglove/RawImage.proto",
    ];
    for proto in protos {
        println!("cargo:rerun-if-changed={proto}");
    }
    let descriptors = protox::compile(protos, ["schemas"])?;
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let descriptor_path = out_dir.join("pvrkit_descriptor_set.bin");
    std::fs::write(
        &descriptor_path,
        prost::Message::encode_to_vec(&descriptors),
    )?;
    prost_build::Config::new()
        .file_descriptor_set_path(&descriptor_path)
        .skip_protoc_run()
        .compile_fds(descriptors)?;
    Ok(())
}
