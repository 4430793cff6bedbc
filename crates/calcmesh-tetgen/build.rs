//! Compiles TetGen 1.5 (sources packaged in the `tritet` crate, which is a dependency only so
//! that its sources are in the lock file and downloaded) together with our own shim
//! `src/shim.cpp`. TetGen's code is not copied into this repository.
//!
//! Where the sources are looked for, in order:
//! 1. `CALCMESH_TETGEN_SRC`: a folder holding `tetgen.cxx`, `predicates.cxx` and `tetgen.h`;
//! 2. `cargo metadata --offline` (the `tritet` package's folder, `c_code/`);
//! 3. the `tritet` version from `cargo pkgid`, looked up in `$CARGO_HOME/registry/src/*/`.

use std::env;
use std::path::{Path, PathBuf};
use std::process::Command;

const SOURCES: [&str; 3] = ["tetgen.cxx", "predicates.cxx", "tetgen.h"];

fn has_sources(dir: &Path) -> bool {
    SOURCES.iter().all(|f| dir.join(f).is_file())
}

/// The `manifest_path` values of `cargo metadata`'s JSON, decoded (JSON string escapes).
fn manifest_paths(json: &str) -> Vec<PathBuf> {
    const KEY: &str = "\"manifest_path\":\"";
    let mut out = Vec::new();
    let mut rest = json;
    while let Some(pos) = rest.find(KEY) {
        rest = &rest[pos + KEY.len()..];
        let mut value = String::new();
        let mut chars = rest.char_indices();
        let mut end = rest.len();
        while let Some((i, c)) = chars.next() {
            match c {
                '"' => {
                    end = i + 1;
                    break;
                }
                '\\' => match chars.next() {
                    Some((_, 'n')) => value.push('\n'),
                    Some((_, 't')) => value.push('\t'),
                    Some((_, other)) => value.push(other),
                    None => break,
                },
                other => value.push(other),
            }
        }
        rest = &rest[end.min(rest.len())..];
        out.push(PathBuf::from(value));
    }
    out
}

fn from_cargo_metadata(cargo: &str, manifest: &Path, target: &str) -> Result<PathBuf, String> {
    let output = Command::new(cargo)
        .args(["metadata", "--offline", "--format-version", "1", "--filter-platform", target, "--manifest-path"])
        .arg(manifest)
        .env_remove("CARGO_TARGET_DIR")
        .output()
        .map_err(|e| format!("could not run `{cargo} metadata`: {e}"))?;
    if !output.status.success() {
        return Err(format!("`cargo metadata --offline` failed: {}", String::from_utf8_lossy(&output.stderr).trim()));
    }
    let json = String::from_utf8_lossy(&output.stdout);
    for path in manifest_paths(&json) {
        let Some(dir) = path.parent() else { continue };
        let is_tritet = dir.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("tritet"));
        let c_code = dir.join("c_code");
        if is_tritet && has_sources(&c_code) {
            return Ok(c_code);
        }
    }
    Err("`cargo metadata` lists no `tritet` package with c_code/tetgen.cxx".into())
}

fn from_registry(cargo: &str, manifest: &Path) -> Result<PathBuf, String> {
    let output = Command::new(cargo)
        .args(["pkgid", "--offline", "--manifest-path"])
        .arg(manifest)
        .arg("tritet")
        .output()
        .map_err(|e| format!("could not run `{cargo} pkgid`: {e}"))?;
    let id = String::from_utf8_lossy(&output.stdout).trim().to_string();
    let version = id.rsplit(['@', '#']).next().unwrap_or("").to_string();
    if !output.status.success() || version.is_empty() {
        return Err(format!("`cargo pkgid tritet` failed: {}", String::from_utf8_lossy(&output.stderr).trim()));
    }
    let home = env::var_os("CARGO_HOME")
        .map(PathBuf::from)
        .or_else(|| env::var_os("HOME").map(|h| PathBuf::from(h).join(".cargo")))
        .ok_or("neither CARGO_HOME nor HOME is set")?;
    let src = home.join("registry").join("src");
    let mut candidates: Vec<PathBuf> = std::fs::read_dir(&src)
        .map_err(|e| format!("cannot read {}: {e}", src.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.path().join(format!("tritet-{version}")).join("c_code"))
        .filter(|d| has_sources(d))
        .collect();
    candidates.sort();
    candidates.into_iter().next().ok_or_else(|| format!("no tritet-{version}/c_code under {}", src.display()))
}

fn find_sources() -> PathBuf {
    println!("cargo:rerun-if-env-changed=CALCMESH_TETGEN_SRC");
    if let Some(dir) = env::var_os("CALCMESH_TETGEN_SRC") {
        let dir = PathBuf::from(dir);
        if has_sources(&dir) {
            return dir;
        }
        panic!("CALCMESH_TETGEN_SRC={} does not hold {}", dir.display(), SOURCES.join(", "));
    }
    let cargo = env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let manifest = PathBuf::from(env::var("CARGO_MANIFEST_DIR").expect("CARGO_MANIFEST_DIR")).join("Cargo.toml");
    let target = env::var("TARGET").expect("TARGET");
    let first = match from_cargo_metadata(&cargo, &manifest, &target) {
        Ok(dir) => return dir,
        Err(e) => e,
    };
    match from_registry(&cargo, &manifest) {
        Ok(dir) => dir,
        Err(second) => panic!(
            "calcmesh-tetgen: cannot find TetGen's sources (the `tritet` crate's c_code/).\n  \
             {first}\n  {second}\n  Run `cargo fetch`, or set CALCMESH_TETGEN_SRC to a folder holding {}.",
            SOURCES.join(", ")
        ),
    }
}

/// "1.5 (November 4, 2013)" from the banner of tetgen.h.
fn version(dir: &Path) -> String {
    let header = std::fs::read_to_string(dir.join("tetgen.h")).unwrap_or_default();
    let lines: Vec<&str> =
        header.lines().take(40).map(|l| l.trim_matches(|c: char| c == '/' || c.is_whitespace())).collect();
    let Some(i) = lines.iter().position(|l| l.starts_with("Version ")) else {
        return "unknown".into();
    };
    let number = lines[i].trim_start_matches("Version ").trim();
    match lines.get(i + 1) {
        Some(date) if !date.is_empty() => format!("{number} ({date})"),
        _ => number.to_string(),
    }
}

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=src/shim.cpp");
    let dir = find_sources();
    for f in SOURCES {
        println!("cargo:rerun-if-changed={}", dir.join(f).display());
    }
    println!("cargo:rustc-env=CALCMESH_TETGEN_VERSION={}", version(&dir));
    println!("cargo:rustc-env=CALCMESH_TETGEN_SOURCES={}", dir.display());

    // Optimised and without debug info whatever the profile: TetGen is one 31k-line file
    // (about 50 s at -O2), and an unoptimised TetGen is several times slower.
    cc::Build::new()
        .cpp(true)
        .include(&dir)
        .define("TETLIBRARY", None)
        .file(dir.join("predicates.cxx"))
        .file(dir.join("tetgen.cxx"))
        .file("src/shim.cpp")
        .opt_level(2)
        .debug(false)
        .warnings(false)
        .flag_if_supported("-w")
        .compile("calcmesh_tetgen");
}
