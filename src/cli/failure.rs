//! The error every command reports as `d2vla: <message>`.

use d2vla::engine::Mode;

/// A failure to report as `d2vla: <message>`: any error's message.
pub struct Failure(pub String);

impl<E: std::fmt::Display> From<E> for Failure {
    fn from(e: E) -> Self {
        Failure(e.to_string())
    }
}

pub type Res<T> = Result<T, Failure>;

pub fn fail<T>(msg: impl Into<String>) -> Res<T> {
    Err(Failure(msg.into()))
}

pub fn parse_mode(name: &str) -> Res<Mode> {
    Ok(Mode::from_name(name)?)
}
