//! Cross-process integration tests and the bench runner.
