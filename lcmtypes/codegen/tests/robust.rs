//! The generator never panics: any text, and any soup of LCM tokens, gives code or an error.

use lcm_codegen::{Options, generate_sources};
use proptest::prelude::*;

const WORDS: &[&str] = &[
    "package", "p", ";", "struct", "s", "t", "{", "}", "[", "]", ",", "=", "const", "int8_t",
    "int32_t", "int64_t", "double", "float", "string", "boolean", "byte", "n", "x", "3", "0x10",
    "-1", "1.5", "//c\n", "/* c */", "s", "enum", "\n",
];

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn arbitrary_text_never_panics(src in "\\PC{0,200}") {
        let _ = generate_sources(&[("t.lcm", &src)], &Options::default());
    }

    #[test]
    fn token_soup_never_panics(idx in proptest::collection::vec(0..WORDS.len(), 0..60)) {
        let src: Vec<&str> = idx.iter().map(|&i| WORDS[i]).collect();
        let src = src.join(" ");
        if let Err(e) = generate_sources(&[("t.lcm", &src)], &Options::default()) {
            // Errors always carry the file name.
            prop_assert!(e.to_string().starts_with("t.lcm"), "{}", e);
        }
    }
}
