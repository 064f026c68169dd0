//! Generates the API's Rust types from `proto/` at build time, with pure-Rust tools (`protox`
//! compiles the `.proto` files; no system `protoc`), so the contract and the code cannot drift:
//! `prost` gives the messages and their binary encoding, `pbjson` their proto3 JSON mapping.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = ["proto/shapepose/v1/api.proto"];
    println!("cargo:rerun-if-changed=proto");
    let descriptors = protox::compile(protos, ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    let descriptor_path = out.join("shapepose_descriptor.bin");
    std::fs::write(
        &descriptor_path,
        prost::Message::encode_to_vec(&descriptors),
    )?;
    prost_build::Config::new()
        .file_descriptor_set_path(&descriptor_path)
        .skip_protoc_run()
        .compile_protos(&protos, &["proto"])?;
    pbjson_build::Builder::new()
        .register_descriptors(&std::fs::read(&descriptor_path)?)?
        // Every field in the JSON answers, defaults (0, empty) included, so that clients need
        // not know proto3's rule that defaults are left out.
        .emit_fields()
        .build(&[".shapepose.v1"])?;
    Ok(())
}
