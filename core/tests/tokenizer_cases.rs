//! Tokenization equals the reference on every case of `tokenizer/tokenization_cases.json`.

use graspmolmo_core::{MolmoTokenizer, SpecialTokens};
use graspmolmo_tests::{fixture, read_json};

#[test]
fn every_case_matches_ids_and_decodings() {
    let tok = MolmoTokenizer::from_file(fixture("tokenizer/tokenizer.json")).unwrap();
    let cases = read_json("tokenizer/tokenization_cases.json");
    let list = cases["cases"].as_array().expect("cases");
    assert!(!list.is_empty());
    for case in list {
        let text = case["text"].as_str().unwrap();
        let want: Vec<u32> = case["ids"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u32)
            .collect();
        let ids = tok.encode(text).unwrap();
        assert_eq!(ids, want, "ids of {text:?}");
        let tokens: Vec<String> = case["tokens"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().into())
            .collect();
        assert_eq!(tok.tokens(text).unwrap(), tokens, "tokens of {text:?}");
        assert_eq!(
            tok.decode(&ids, false).unwrap(),
            case["decoded"].as_str().unwrap(),
            "decode of {text:?}"
        );
        assert_eq!(
            tok.decode(&ids, true).unwrap(),
            case["decoded_skip_special"].as_str().unwrap(),
            "decode (skip special) of {text:?}"
        );
    }
}

#[test]
fn special_token_ids_match() {
    let tok = MolmoTokenizer::from_file(fixture("tokenizer/tokenizer.json")).unwrap();
    let cases = read_json("tokenizer/tokenization_cases.json");
    let s = &cases["special_tokens"];
    let sp: SpecialTokens = tok.special();
    let id = |k: &str| s[k].as_u64().unwrap() as u32;
    assert_eq!(sp.im_start, id("im_start"));
    assert_eq!(sp.im_end, id("im_end"));
    assert_eq!(sp.im_patch, id("im_patch"));
    assert_eq!(sp.im_col, id("im_col"));
    assert_eq!(sp.image, id("image_prompt"));
    assert_eq!(sp.eos, id("eos_token_id"));
    assert_eq!(sp.bos(), id("bos_used_by_processor"));
    assert_eq!(tok.len() as u64, s["len_tokenizer"].as_u64().unwrap());
}

#[test]
fn missing_tokenizer_is_an_error_naming_the_file() {
    let err = MolmoTokenizer::from_file("/nonexistent/tokenizer.json").unwrap_err();
    assert!(
        err.to_string().contains("/nonexistent/tokenizer.json"),
        "{err}"
    );
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("tokenizer.json");
    std::fs::write(&bad, "{\"not\": \"a tokenizer\"}").unwrap();
    let err = MolmoTokenizer::from_file(&bad).unwrap_err();
    assert!(err.to_string().contains("tokenizer.json"), "{err}");
}
