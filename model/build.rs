//! oneDNN's matmul (docs/models.md, "Fast bf16 on x86-64"): compile the C++ shim over it, link
//! libdnnl and set `cfg(graspmolmo_onednn)`.
//!
//! - feature `onednn`: required; a missing libdnnl-dev fails the build (as asked).
//! - otherwise, on x86-64 Linux, found at build time: where Debian's `libdnnl-dev` is installed
//!   (its header and library in the system paths, or under `DNNL_ROOT`) and the shim compiles,
//!   the build takes it; where it is not, the build falls back to candle's kernels, with a
//!   `cargo:warning` when the building CPU has AVX512-BF16 (where oneDNN would be used).
//!   `GRASPMOLMO_ONEDNN_BUILD=0` never takes it, `=1` requires it like the feature.

use std::path::{Path, PathBuf};

const SHIM: &str = "csrc/onednn_linear.cpp";

fn main() {
    println!("cargo:rerun-if-changed={SHIM}");
    println!("cargo:rerun-if-env-changed=GRASPMOLMO_ONEDNN_BUILD");
    println!("cargo:rerun-if-env-changed=DNNL_ROOT");
    println!("cargo::rustc-check-cfg=cfg(graspmolmo_onednn)");
    let choice = std::env::var("GRASPMOLMO_ONEDNN_BUILD").ok();
    let required =
        std::env::var_os("CARGO_FEATURE_ONEDNN").is_some() || choice.as_deref() == Some("1");
    if required {
        let roots = find_dnnl();
        compile(roots.as_ref()).unwrap_or_else(|e| panic!("{e}"));
        return enable(roots.as_ref());
    }
    if choice.as_deref() == Some("0") || !linux_x86_64() {
        return;
    }
    match find_dnnl() {
        Some(roots) => match compile(Some(&roots)) {
            Ok(()) => enable(Some(&roots)),
            Err(e) => fallback(&format!(
                "libdnnl-dev was found but the oneDNN shim did not compile ({e})"
            )),
        },
        None => fallback("libdnnl-dev (oneDNN) was not found"),
    }
}

/// The include and library folders holding `oneapi/dnnl/dnnl.hpp` and `libdnnl.so`.
struct Roots {
    include: PathBuf,
    lib: PathBuf,
}

fn linux_x86_64() -> bool {
    std::env::var("CARGO_CFG_TARGET_ARCH").as_deref() == Ok("x86_64")
        && std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux")
}

/// `DNNL_ROOT/{include,lib}` when set, else the system's folders (Debian's multiarch first).
fn find_dnnl() -> Option<Roots> {
    let candidates: Vec<(PathBuf, Vec<PathBuf>)> = match std::env::var_os("DNNL_ROOT") {
        Some(root) => {
            let root = PathBuf::from(root);
            vec![(
                root.join("include"),
                vec![root.join("lib"), root.join("lib64")],
            )]
        }
        None => vec![
            (
                "/usr/include".into(),
                vec![
                    "/usr/lib/x86_64-linux-gnu".into(),
                    "/usr/lib".into(),
                    "/usr/lib64".into(),
                ],
            ),
            (
                "/usr/local/include".into(),
                vec!["/usr/local/lib".into(), "/usr/local/lib64".into()],
            ),
        ],
    };
    candidates.into_iter().find_map(|(include, libs)| {
        let header = include.join("oneapi/dnnl/dnnl.hpp");
        let lib = libs.into_iter().find(|l| l.join("libdnnl.so").exists())?;
        header.exists().then_some(Roots { include, lib })
    })
}

fn compile(roots: Option<&Roots>) -> Result<(), String> {
    let mut build = cc::Build::new();
    build
        .cpp(true)
        .std("c++17")
        .file(SHIM)
        .cargo_warnings(false);
    if let Some(r) = roots {
        build.include(&r.include);
    }
    build
        .try_compile("graspmolmo_onednn")
        .map_err(|e| e.to_string())
}

fn enable(roots: Option<&Roots>) {
    if let Some(r) = roots {
        if !is_system(&r.lib) {
            println!("cargo:rustc-link-search=native={}", r.lib.display());
        }
    }
    println!("cargo:rustc-link-lib=dnnl");
    println!("cargo:rustc-cfg=graspmolmo_onednn");
}

fn is_system(lib: &Path) -> bool {
    ["/usr/lib/x86_64-linux-gnu", "/usr/lib", "/usr/lib64"]
        .iter()
        .any(|s| lib == Path::new(s))
}

/// Candle's kernels; a warning only where oneDNN would have been used (this CPU has AVX512-BF16).
fn fallback(why: &str) {
    #[cfg(target_arch = "x86_64")]
    let matters = std::arch::is_x86_feature_detected!("avx512bf16");
    #[cfg(not(target_arch = "x86_64"))]
    let matters = false;
    if matters {
        println!(
            "cargo:warning={why}: bf16 products use candle's slower kernels on this AVX512-BF16 \
             CPU; `apt-get install libdnnl-dev` (or DNNL_ROOT) and rebuild for oneDNN's, or set \
             GRASPMOLMO_ONEDNN_BUILD=0 to build without it quietly"
        );
    }
}
