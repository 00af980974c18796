//! Readiness for systemd (`Type=notify`, `NotifyAccess=main`): `READY=1` once the process's ports exist,
//! `STOPPING=1` when it begins to stop. Without `$NOTIFY_SOCKET` (not started by systemd, or started by
//! the supervisor, which does not pass it on) nothing is sent.
//!
//! The notification carries the sender's pid, and `NotifyAccess=main` accepts it only from the unit's
//! main process, so a stage spawned by a supervisor unit could not declare the unit ready anyway; the
//! supervisor removes the variable from its children's environment to say so plainly.

/// The variable systemd sets for a `Type=notify` service.
pub const NOTIFY_SOCKET_ENV: &str = "NOTIFY_SOCKET";

fn send(state: sd_notify::NotifyState<'_>, what: &str) {
    if std::env::var_os(NOTIFY_SOCKET_ENV).is_none() {
        return;
    }
    match sd_notify::notify(&[state]) {
        Ok(()) => tracing::debug!("told systemd: {what}"),
        // Readiness that does not arrive makes systemd time the unit out: say why in the journal.
        Err(e) => tracing::warn!("cannot tell systemd {what} on ${NOTIFY_SOCKET_ENV}: {e}"),
    }
}

/// `READY=1`: every port of the process exists (a stage), or every stage is ready (the supervisor).
pub fn notify_ready() {
    send(sd_notify::NotifyState::Ready, "READY=1");
}

/// `STOPPING=1`: the process has begun to stop.
pub fn notify_stopping() {
    send(sd_notify::NotifyState::Stopping, "STOPPING=1");
}

/// `STATUS=...`: one line for `systemctl status`.
pub fn notify_status(line: &str) {
    send(sd_notify::NotifyState::Status(line), "STATUS");
}
