fn main() {
    println!("cac-server");
}
