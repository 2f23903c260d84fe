//! Fails if any code in `gcs` reads a velocity field of a MAVLink message (`vx`, `vy`, `vz` of
//! LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ODOMETRY, ...), whether by field access or by
//! destructuring. docs/design.md §5: the law must never see a velocity.

use std::path::{Path, PathBuf};

const FIELDS: [&str; 3] = ["vx", "vy", "vz"];

/// Lines of `text` (1-based) that use one of the velocity field names as an identifier outside
/// comments and string literals.
fn offending_lines(text: &str) -> Vec<(usize, String)> {
    let mut hits = Vec::new();
    let mut in_block_comment = false;
    for (i, raw) in text.lines().enumerate() {
        let mut code = String::new();
        let mut chars = raw.chars().peekable();
        let mut in_str = false;
        while let Some(c) = chars.next() {
            if in_block_comment {
                if c == '*' && chars.peek() == Some(&'/') {
                    chars.next();
                    in_block_comment = false;
                }
                continue;
            }
            if in_str {
                if c == '\\' {
                    chars.next();
                } else if c == '"' {
                    in_str = false;
                }
                continue;
            }
            match c {
                '"' => in_str = true,
                '/' if chars.peek() == Some(&'/') => break,
                '/' if chars.peek() == Some(&'*') => {
                    chars.next();
                    in_block_comment = true;
                }
                _ => code.push(c),
            }
        }
        let ident_char = |c: char| c.is_ascii_alphanumeric() || c == '_';
        let mut word = String::new();
        for c in code.chars().chain(std::iter::once(' ')) {
            if ident_char(c) {
                word.push(c);
            } else {
                if FIELDS.contains(&word.as_str()) {
                    hits.push((i + 1, raw.trim().to_string()));
                }
                word.clear();
            }
        }
    }
    hits
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn the_scanner_catches_reads_and_destructuring_but_not_comments() {
    assert_eq!(offending_lines("let v = m.vx;").len(), 1);
    assert_eq!(
        offending_lines("let LOCAL_POSITION_NED_DATA { x, vy, .. } = d;").len(),
        1
    );
    assert_eq!(offending_lines("f(d.vz as f64)").len(), 1);
    assert!(offending_lines("// d.vx is never read").is_empty());
    assert!(offending_lines("/* vx */ let a = 1;").is_empty());
    assert!(offending_lines("let s = \"vx\";").is_empty());
    assert!(offending_lines("let vxx = d.x; let avx = 2;").is_empty());
}

#[test]
fn no_code_in_gcs_reads_a_velocity_field() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    assert!(
        files.len() > 10,
        "the scan must see the crate's sources, found {files:?}"
    );
    let mut hits = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        for (line, code) in offending_lines(&text) {
            hits.push(format!("{}:{line}: {code}", f.display()));
        }
    }
    assert!(
        hits.is_empty(),
        "velocity fields read in gcs:\n{}",
        hits.join("\n")
    );
}
