//! Embeds the commit this `react` binary was built from (`REACT_BUILD_COMMIT`, with
//! `-dirty` when tracked files differ), so a reproduction's stamps name the code that ran,
//! not whatever is checked out when the report is composed.

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    // A commit moves HEAD or its branch's ref; an edit to code the binaries are built from
    // changes what "-dirty" should say (docs and tests do not change a binary).
    for path in [".git/HEAD", ".git/refs/heads", "Cargo.toml", "Cargo.lock", "src", "nodes", "messages"] {
        println!("cargo:rerun-if-changed={path}");
    }
    println!("cargo:rerun-if-changed=build.rs");
    let commit = git(&["rev-parse", "--short=12", "HEAD"]).unwrap_or_else(|| "unknown".into());
    let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    println!("cargo:rustc-env=REACT_BUILD_COMMIT={commit}{}", if dirty { "-dirty" } else { "" });
}
