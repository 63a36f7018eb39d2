fn main() -> std::process::ExitCode {
    moderate::cli::main()
}
