//! One module per subcommand: its flags (`Args`) and its `run`.

pub mod bench;
pub mod demo;
pub mod info;
pub mod init;
pub mod plan;
pub mod quantize;
pub mod replay;
pub mod serve;
pub mod serve_bench;
pub mod tokenize;
