//! Every learned file in `deploy/models/` has a card (`<stem>.md`) beside it, and the first SHA-256 the
//! card states is the file's own: a retrained file whose card was not updated fails here.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/models")
}

/// The first run of 64 hex digits in `text`.
fn first_sha256(text: &str) -> Option<&str> {
    let b = text.as_bytes();
    let mut start = 0;
    for i in 0..=b.len() {
        let hex = i < b.len() && b[i].is_ascii_hexdigit();
        if !hex {
            if i - start == 64 {
                return Some(&text[start..i]);
            }
            start = i + 1;
        }
    }
    None
}

#[test]
fn every_card_states_the_sha256_of_its_file() {
    let mut checked = Vec::new();
    for entry in std::fs::read_dir(models()).expect("deploy/models") {
        let path = entry.expect("entry").path();
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
        if !["onnx", "toml", "json"].contains(&ext) {
            continue;
        }
        let card = path.with_extension("md");
        let text = std::fs::read_to_string(&card)
            .unwrap_or_else(|e| panic!("{}: no card {}: {e}", path.display(), card.display()));
        let bytes = std::fs::read(&path).expect("model file");
        let actual = format!("{:x}", Sha256::digest(&bytes));
        let stated =
            first_sha256(&text).unwrap_or_else(|| panic!("{} states no sha256", card.display()));
        assert_eq!(
            stated.to_ascii_lowercase(),
            actual,
            "{}: the card's first sha256 is not {}'s (retrained without updating the card?)",
            card.display(),
            path.display()
        );
        checked.push(path);
    }
    // The ten shipped files: ground MLP, templates, priors, two weight sets, three networks, and the
    // RGB network's split pair (backbone and head).
    assert_eq!(checked.len(), 10, "{checked:?}");
}

#[test]
fn first_sha256_finds_a_whole_run_of_64_hex_digits() {
    let h = "ab".repeat(32);
    assert_eq!(first_sha256(&format!("sha256 `{h}` x")), Some(h.as_str()));
    // 65 digits are not a sha256, 63 neither.
    assert_eq!(first_sha256(&format!("{h}a")), None);
    assert_eq!(first_sha256(&h[1..]), None);
}
