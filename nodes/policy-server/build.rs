//! Makes every binary and test of this crate find libtorch with no environment variables:
//! an RUNPATH to the libtorch that torch-sys linked (PyTorch's wheel in the project's
//! cached environment), and libtorch itself linked unconditionally so that
//! `libtorch_cuda.so` is loaded and CUDA is usable where present (TOOLCHAIN.md).
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath={lib}");
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch");
    }
}
