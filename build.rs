//! Compiles the service's protobuf API (`proto/covplan/v1`) with a vendored protoc (none need be
//! installed), and writes the file descriptor set that server reflection serves.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        // Decode failures are the client's (INVALID_ARGUMENT), not the server's (tonic's INTERNAL).
        .codec_path("crate::service::wire::CheckedCodec")
        .file_descriptor_set_path(out.join("covplan_descriptor.bin"))
        .compile_with_config(config, &["proto/covplan/v1/planner.proto"], &["proto"])?;
    println!("cargo:rerun-if-changed=proto");
    Ok(())
}
