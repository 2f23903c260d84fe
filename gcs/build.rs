//! Embeds the dashboard: every file under `web/` becomes a `(path, bytes)` entry of
//! `ASSETS` in `$OUT_DIR/web_assets.rs`, included by `src/api/assets.rs`, so that the binary
//! serves the dashboard without the source tree or Node.

use std::path::{Path, PathBuf};

fn walk(dir: &Path, root: &Path, out: &mut Vec<(String, PathBuf)>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut entries: Vec<_> = entries.flatten().collect();
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let p = e.path();
        if p.is_dir() {
            walk(&p, root, out);
        } else if let Ok(rel) = p.strip_prefix(root) {
            let rel = rel.to_string_lossy().replace('\\', "/");
            if !rel.starts_with('.') && !rel.contains("/.") {
                out.push((rel, p.canonicalize().unwrap_or(p.clone())));
            }
        }
    }
}

fn main() {
    let web = Path::new(env!("CARGO_MANIFEST_DIR")).join("../web");
    // Relative to the package, not absolute: a target directory shared by several checkouts
    // (git worktrees) must watch this checkout's web/, not the one it was first built from.
    println!("cargo:rerun-if-changed=../web");
    let mut files = Vec::new();
    walk(&web, &web, &mut files);
    let mut src = String::from("pub static ASSETS: &[(&str, &[u8])] = &[\n");
    for (rel, path) in &files {
        src.push_str(&format!(
            "    ({rel:?}, include_bytes!({:?})),\n",
            path.display().to_string()
        ));
    }
    src.push_str("];\n");
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    std::fs::write(out.join("web_assets.rs"), src).expect("OUT_DIR is writable");
}
