//! Makes the binary need no environment variable at run time, and embeds the scenario files.
use std::{env, fs, path::Path};

fn main() {
    // torch-sys finds libtorch at build time but its rpath does not reach our binaries;
    // DEP_TCH_LIBTORCH_LIB comes from its `links = "tch"` metadata (we depend on it directly).
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    if let Some(lib) = env::var_os("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.to_string_lossy());
        // Where src/device.rs finds libtorch_cuda.so to load when a GPU is asked for.
        println!("cargo:rustc-env=COS_GRF_LIBTORCH_LIB={}", lib.to_string_lossy());
    }
    // libpython: an rpath, and the interpreter of .venv baked in so that src/python can bind the
    // embedded interpreter to the venv whatever PATH is at run time.
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
    pyo3_build_config::add_libpython_rpath_link_args();
    let python = pyo3_build_config::get();
    let executable = python.executable().map(|p| p.to_string()).unwrap_or_default();
    println!("cargo:rustc-env=COS_GRF_BUILD_PYTHON={executable}");

    embed_scenarios();
}

/// Writes `$OUT_DIR/scenarios.rs`: every `scenarios/*.toml` as `(name, text)`.
fn embed_scenarios() {
    let dir = Path::new(&env::var("CARGO_MANIFEST_DIR").unwrap()).join("scenarios");
    println!("cargo:rerun-if-changed={}", dir.display());
    let mut files: Vec<_> = fs::read_dir(&dir)
        .expect("scenarios/ must exist")
        .map(|entry| entry.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    let mut code = String::from("pub const EMBEDDED: &[(&str, &str)] = &[\n");
    for path in files {
        println!("cargo:rerun-if-changed={}", path.display());
        let name = path.file_stem().unwrap().to_string_lossy();
        code += &format!("    ({name:?}, include_str!({:?})),\n", path.display().to_string());
    }
    code += "];\n";
    fs::write(Path::new(&env::var("OUT_DIR").unwrap()).join("scenarios.rs"), code).unwrap();
}
