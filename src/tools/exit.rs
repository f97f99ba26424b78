//! The exit status of a failed command, for every binary. It knows each
//! error type that means bad input, so it sits above the modules that
//! define them ([`cli`](crate::tools::cli), the TAK bridge, the web map,
//! the recordings) and none of them imports it.

use crate::model::scenario::ScenarioError;
use crate::tools::cli::BadInput;

/// The end of every binary's `main`: on an error, print `<prefix>error:`
/// and its causes in one line ([`crate::tools::cli::error_line`]) and exit
/// with [`code`]; on success, return.
pub fn finish(prefix: &str, result: anyhow::Result<()>) {
    if let Err(e) = result {
        eprintln!("{prefix}error: {}", crate::tools::cli::error_line(&e));
        std::process::exit(code(&e));
    }
}

/// The exit status for a failed run: 2 when the input is bad (the scenario
/// or a flag that overrides it, a [`BadInput`], a file given as a recording
/// that is not MCAP, a SigMF recording, a track, a `--cot` target or a
/// `--tiles` source that cannot be used), as for `emloc`; 1 for anything
/// else (no peer, a transport or stream failure).
pub fn code(e: &anyhow::Error) -> i32 {
    use crate::service::receiver::ReceiverError;
    let bad = |c: &(dyn std::error::Error + 'static)| {
        c.is::<ScenarioError>()
            || c.is::<BadInput>()
            || tool_bad_input(c)
            || c.is::<crate::service::sigmf::SigmfError>()
            || c.is::<crate::service::track::TrackError>()
            || c.is::<crate::service::iq::IqError>()
            || c.downcast_ref::<ReceiverError>().is_some_and(|r| {
                !matches!(
                    r,
                    ReceiverError::Transport(_)
                        | ReceiverError::Stream(_)
                        | ReceiverError::NoSubscriber { .. }
                        | ReceiverError::NoRecorder { .. }
                )
            })
    };
    if e.chain().any(bad) {
        2
    } else {
        1
    }
}

/// A recording that is not MCAP, a `--cot` target or a `--tiles` source
/// that cannot be used.
#[cfg(feature = "tools")]
fn tool_bad_input(c: &(dyn std::error::Error + 'static)) -> bool {
    use crate::service::recording::RecordingError;
    matches!(c.downcast_ref(), Some(RecordingError::NotMcap { .. }))
        || c.downcast_ref::<crate::tools::tak::TakError>()
            .is_some_and(|t| t.is_bad_input())
        || c.downcast_ref::<crate::tools::web::WebError>()
            .is_some_and(|w| w.is_bad_input())
}

#[cfg(not(feature = "tools"))]
fn tool_bad_input(_: &(dyn std::error::Error + 'static)) -> bool {
    false
}
