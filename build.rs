//! Compiles the service's protobuf API (`proto/covplan/v1`) with a vendored protoc (none need be
//! installed): the prost messages and tonic service, the file descriptor set that server reflection and
//! the OpenAPI document are built from, and (with pbjson) the messages' serde code in the proto3 JSON
//! mapping, which the REST bodies use.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    let descriptor_path = out.join("covplan_descriptor.bin");
    tonic_prost_build::configure()
        // Decode failures are the client's (INVALID_ARGUMENT), not the server's (tonic's INTERNAL).
        .codec_path("crate::service::wire::CheckedCodec")
        .file_descriptor_set_path(&descriptor_path)
        .compile_with_config(config, &["proto/covplan/v1/planner.proto"], &["proto"])?;
    let descriptors = std::fs::read(&descriptor_path)?;
    pbjson_build::Builder::new()
        .register_descriptors(&descriptors)?
        // Every field in every answer, defaults too: clients need not know proto3's omission rule.
        .emit_fields()
        .build(&[".covplan.v1"])?;
    println!("cargo:rerun-if-changed=proto");
    Ok(())
}
