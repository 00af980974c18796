//! `prop3d`: the supervisor of the pipeline processes, and the offline tools. See `cli.rs`.

use std::process::ExitCode;

use clap::Parser;

mod bench;
mod cli;
mod compat;
mod inprocess;
mod record;
mod replay;
mod status;
mod supervise;
mod topic;
mod trace;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    if let Some(format) = args.log_format {
        // The stages this process starts log the same way. SAFETY: no other thread exists yet.
        unsafe { std::env::set_var(prop3d_telemetry::LOG_FORMAT_ENV, format.name()) };
    }
    prop3d_telemetry::init_with("prop3d", args.log_format);
    let code = match cli::dispatch(args) {
        Ok(code) => code,
        Err(e) => {
            // The whole chain, so that a config error names file, section and key.
            let msg = prop3d_telemetry::chain_message(e.chain());
            tracing::error!("{msg}");
            eprintln!("error: {msg}");
            ExitCode::FAILURE
        }
    };
    // A stage started by `prop3d run --trace` leaves its events for the supervisor's merge.
    prop3d_telemetry::trace::finish();
    code
}

#[cfg(test)]
mod tests {

    /// As the workspace's `#[error("{path}: {source}")]` errors: the source in the message and as cause.
    #[derive(Debug)]
    struct FileError {
        path: String,
        source: std::io::Error,
    }

    impl std::fmt::Display for FileError {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "{}: {}", self.path, self.source)
        }
    }

    impl std::error::Error for FileError {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            Some(&self.source)
        }
    }

    #[test]
    fn a_cause_the_message_already_shows_is_not_repeated() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let e = anyhow::Error::new(FileError {
            path: "/x.mcap".into(),
            source: io,
        })
        .context("--replay /x.mcap: reading its camera info");
        assert_eq!(
            format!("{e:#}"),
            "--replay /x.mcap: reading its camera info: /x.mcap: no such file: no such file"
        );
        assert_eq!(
            prop3d_telemetry::chain_message(e.chain()),
            "--replay /x.mcap: reading its camera info: /x.mcap: no such file"
        );
        // A chain without repetition is printed as anyhow does.
        let plain = anyhow::anyhow!("inner").context("outer");
        assert_eq!(
            prop3d_telemetry::chain_message(plain.chain()),
            format!("{plain:#}")
        );
    }
}
