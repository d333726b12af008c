//! Compiles the service's protobuf API (`proto/covplan/v1`) with a vendored protoc (none need be
//! installed): the prost messages and tonic service, the file descriptor set that server reflection and
//! the OpenAPI document are built from, and (with pbjson) the messages' serde code in the proto3 JSON
//! mapping, which the REST bodies use; and the commit covplan is built from, which the manifests of the
//! models it trains record.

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
    build_commit();
    Ok(())
}

/// Sets `COVPLAN_BUILD_COMMIT` to the checkout's `HEAD` ("unknown" outside a git checkout, as in the
/// container build). The binary's own commit, because the directory a model is packaged from may be no
/// repository, or the user's own.
fn build_commit() {
    let git = |args: &[&str]| -> Option<String> {
        let out = std::process::Command::new("git")
            .args(args)
            .current_dir(std::env::var_os("CARGO_MANIFEST_DIR")?)
            .output()
            .ok()
            .filter(|o| o.status.success())?;
        Some(String::from_utf8_lossy(&out.stdout).trim().to_string()).filter(|s| !s.is_empty())
    };
    let commit = git(&["rev-parse", "HEAD"]);
    println!("cargo:rustc-env=COVPLAN_BUILD_COMMIT={}", commit.as_deref().unwrap_or("unknown"));
    if commit.is_none() {
        return;
    }
    // Rerun when HEAD moves: HEAD itself (a checkout), the branch it names (a commit) and HEAD's reflog,
    // which every move appends to even when the branch is only in packed-refs and a commit creates its
    // loose file (a file not yet there cannot be watched). Only files that exist, since cargo reruns a
    // build script on every build for a missing one.
    let mut watched = vec!["HEAD".to_string(), "logs/HEAD".to_string()];
    watched.extend(git(&["symbolic-ref", "-q", "HEAD"]));
    for name in watched {
        if let Some(path) = git(&["rev-parse", "--path-format=absolute", "--git-path", &name])
            && std::path::Path::new(&path).exists()
        {
            println!("cargo:rerun-if-changed={path}");
        }
    }
}
