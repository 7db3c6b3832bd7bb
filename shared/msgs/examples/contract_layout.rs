//! Prints the contract's layout as JSON (`terrain_msgs::layout::contract_json`): what a mirror in
//! another language is checked against.
fn main() {
    print!("{}", terrain_msgs::layout::contract_json());
}
