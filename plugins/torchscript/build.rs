//! libtorch comes from tools/setup's venv (LIBTORCH in .cargo/config.toml); an
//! rpath lets the plugin and its tests load it without LD_LIBRARY_PATH.
fn main() {
    match std::env::var("DEP_TCH_LIBTORCH_LIB") {
        Ok(dir) => println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}"),
        Err(_) => println!("cargo:warning=torch-sys did not say where libtorch is: run tools/setup"),
    }
}
