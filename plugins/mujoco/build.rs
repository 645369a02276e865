//! libmujoco comes from tools/setup (.deps/mujoco/lib, via MUJOCO_DYNAMIC_LINK_DIR in
//! .cargo/config.toml); an rpath lets the plugin and its tests find it at run time.
fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    match std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        Ok(dir) => println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}"),
        Err(_) => println!("cargo:warning=MUJOCO_DYNAMIC_LINK_DIR is not set: run tools/setup"),
    }
}
