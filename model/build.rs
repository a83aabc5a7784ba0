//! Generates the ONNX protobuf types from the vendored `proto/onnx.proto`: `protox` compiles
//! the schema in Rust (no system `protoc`), `prost-build` writes the types.

fn main() {
    println!("cargo:rerun-if-changed=proto/onnx.proto");
    let files = protox::compile(["proto/onnx.proto"], ["proto"])
        .unwrap_or_else(|e| panic!("compiling model/proto/onnx.proto: {e}"));
    prost_build::Config::new()
        .compile_fds(files)
        .unwrap_or_else(|e| panic!("generating the ONNX types: {e}"));
}
