//! Build provenance for `runs/<name>/provenance.json` and checkpoints: the git commit the
//! binary was built from, whether the tree had uncommitted changes (and the diff, embedded),
//! and the SHA-256 of Cargo.lock. Outside a git checkout the commit is "unknown".

use std::path::Path;
use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).into_owned())
}

fn main() {
    // Rebuild the facts whenever the tree or git's view of it changes.
    for p in
        [".git/HEAD", ".git/index", ".git/refs", "Cargo.lock", "Cargo.toml", "src", "shared", "actor", "learner", "simworker", "assets"]
    {
        if Path::new(p).exists() {
            println!("cargo:rerun-if-changed={p}");
        }
    }
    let commit = git(&["rev-parse", "HEAD"]).map(|s| s.trim().to_string()).unwrap_or_else(|| "unknown".into());
    let (dirty, diff) = match git(&["status", "--porcelain", "--untracked-files=no"]) {
        Some(s) if s.trim().is_empty() => ("false", String::new()),
        Some(_) => ("true", git(&["diff", "HEAD"]).unwrap_or_default()),
        None => ("unknown", String::new()),
    };
    let lock = std::fs::read("Cargo.lock").map(|b| {
        use sha2::Digest;
        sha2::Sha256::digest(&b).iter().map(|x| format!("{x:02x}")).collect::<String>()
    });
    let out = std::env::var("OUT_DIR").expect("cargo sets OUT_DIR");
    std::fs::write(Path::new(&out).join("git.diff"), diff).expect("write OUT_DIR/git.diff");
    println!("cargo:rustc-env=LIFTRL_GIT_COMMIT={commit}");
    println!("cargo:rustc-env=LIFTRL_GIT_DIRTY={dirty}");
    println!("cargo:rustc-env=LIFTRL_CARGO_LOCK_SHA256={}", lock.unwrap_or_else(|_| "unknown".into()));
}
