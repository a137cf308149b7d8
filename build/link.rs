//! Build script of the packages whose only build step is linking libtorch (see `libtorch.rs`).
mod libtorch;

fn main() {
    libtorch::link_libtorch();
}
