//! With the `onednn` feature: compile the C++ shim over oneDNN's matmul and link libdnnl
//! (Debian: `apt-get install libdnnl-dev`).

fn main() {
    println!("cargo:rerun-if-changed=csrc/onednn_linear.cpp");
    if std::env::var_os("CARGO_FEATURE_ONEDNN").is_some() {
        cc::Build::new()
            .cpp(true)
            .std("c++17")
            .file("csrc/onednn_linear.cpp")
            .compile("graspmolmo_onednn");
        println!("cargo:rustc-link-lib=dnnl");
    }
}
