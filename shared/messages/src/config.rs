//! Configuration errors: a fleet process that cannot run as configured exits with `EX_CONFIG`, and
//! its supervisor stops instead of restarting it.

/// A fleet process's configuration (its flags, weights, confidence model, source or deployment
/// prefix) is unusable. Restarting cannot help: the process exits with [`EXIT_CONFIG`] and its
/// supervisor stops the fleet with the message instead of restarting it.
#[derive(Debug)]
pub struct ConfigError(pub String);

impl std::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "configuration: {}", self.0)
    }
}

impl std::error::Error for ConfigError {}

/// sysexits' `EX_CONFIG`: the exit status of a process stopped by a [`ConfigError`].
pub const EXIT_CONFIG: u8 = 78;

/// Marks a setup step's error as a configuration error (the whole chain, `{:#}`, in its message).
pub trait OrConfig<T> {
    fn or_config(self) -> std::result::Result<T, ConfigError>;
}

impl<T, E: std::fmt::Display> OrConfig<T> for std::result::Result<T, E> {
    fn or_config(self) -> std::result::Result<T, ConfigError> {
        self.map_err(|e| ConfigError(format!("{e:#}")))
    }
}

/// The exit status of a fleet process that stopped on `e`: [`EXIT_CONFIG`] when a
/// [`ConfigError`] is in its chain of causes, else 1.
pub fn exit_status(e: &(dyn std::error::Error + 'static)) -> u8 {
    let mut cause = Some(e);
    while let Some(c) = cause {
        if c.is::<ConfigError>() {
            return EXIT_CONFIG;
        }
        cause = c.source();
    }
    1
}
