//! Bench runner (placeholder until the bench issue lands).
fn main() {
    println!("bench: no end-to-end scenario is available yet");
}
