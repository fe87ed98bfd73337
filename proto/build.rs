//! Compiles `continuum_rl/v1/learner.proto` with protox (a protobuf compiler in Rust), so the
//! build needs nothing but cargo: no `protoc` on the machine.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "continuum_rl/v1/learner.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["."])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    // The encoded descriptor set also feeds gRPC server reflection.
    std::fs::write(out.join("continuum_rl_v1_descriptor.bin"), prost::Message::encode_to_vec(&fds))?;
    tonic_prost_build::configure().compile_fds(fds)?;
    Ok(())
}
