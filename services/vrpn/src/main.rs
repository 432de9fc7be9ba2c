//! Placeholder: the vrpn driver is being written (issue 4).
fn main() -> std::process::ExitCode {
    eprintln!("trackbus-vrpn: this driver is not built yet");
    std::process::ExitCode::FAILURE
}
