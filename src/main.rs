//! The `shapepose` binary: the command line lives in the library ([`shapepose::cli`]).

fn main() -> std::process::ExitCode {
    shapepose::cli::main()
}
