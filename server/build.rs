//! Rebuild when a migration changes: `sqlx::migrate!` embeds `../migrations` at compile time,
//! and on stable Rust cargo does not otherwise notice that the folder changed.
fn main() {
    println!("cargo:rerun-if-changed=../migrations");
}
