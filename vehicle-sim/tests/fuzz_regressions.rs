//! Inputs the fuzz targets (fuzz/, scripts/fuzz) found to break an invariant, fed to the same
//! entry point in the normal test suite so that the bug stays fixed. Each input is the file
//! libFuzzer saved, unchanged, in tests/fuzz_regressions/.

use vehicle_sim::scenario::parse_file;

fn input(name: &str) -> String {
    let path = format!(
        "{}/tests/fuzz_regressions/{name}",
        env!("CARGO_MANIFEST_DIR")
    );
    String::from_utf8(std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"))).unwrap()
}

/// Dotted keys nested past toml's recursion limit: the refusal said only "recursion limit",
/// naming neither a line nor a key. It now names the file as a whole.
#[test]
fn a_scenario_nested_past_the_recursion_limit_is_refused_naming_the_file() {
    let e = parse_file(&input("scenario_parse_recursion_limit.toml")).unwrap_err();
    assert!(e.starts_with("the file: "), "{e}");
    assert!(e.contains("recursion limit"), "{e}");
}
