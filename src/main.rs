fn main() -> std::process::ExitCode {
    reflectd::cli::main()
}
