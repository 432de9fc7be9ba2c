//! Placeholder: the marg driver is being written (issue 4).
fn main() -> std::process::ExitCode {
    eprintln!("trackbus-marg: this driver is not built yet");
    std::process::ExitCode::FAILURE
}
