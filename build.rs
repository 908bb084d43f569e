//! Links pairlab against the MuJoCo 3.17.0 that `scripts/setup.sh` unpacked into `.deps/`, with an
//! rpath so the binary runs without LD_LIBRARY_PATH, and embeds Gymnasium's model files.
use std::path::PathBuf;

fn main() {
    println!("cargo::rerun-if-env-changed=PAIRLAB_DEPS");
    // sqlx::migrate! embeds both migration folders: a new or changed file rebuilds.
    println!("cargo::rerun-if-changed=migrations");
    println!("cargo::rerun-if-changed=migrations-postgres");
    let deps = std::env::var("PAIRLAB_DEPS")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".deps"));
    let lib = deps.join("mujoco/lib");
    let assets = deps.join("gymnasium-assets");
    for needed in [
        lib.join("libmujoco.so.3.17.0"),
        assets.join("pusher_v5.xml"),
        assets.join("humanoid.xml"),
        assets.join("walker2d_v5.xml"),
    ] {
        if !needed.is_file() {
            panic!(
                "\n\npairlab: {} is missing.\nRun `make setup` (or `bash scripts/setup.sh`) once to fetch MuJoCo 3.17.0 and Gymnasium 1.4.0's models.\n\n",
                needed.display()
            );
        }
        println!("cargo::rerun-if-changed={}", needed.display());
    }
    println!("cargo::rustc-link-arg=-Wl,-rpath,{}", lib.display());
    println!("cargo::rustc-env=PAIRLAB_ASSETS={}", assets.display());
}
