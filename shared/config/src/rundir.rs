//! The run directory (`<run root>/<prefix>`, [`crate::run_dir`]) and who may write in it.
//!
//! It holds what steers a running pipeline: the effective config every stage reads, `status.json`, the
//! source's position and the sink's ledger, and `control/`, where `prop3d swap` leaves its requests. So:
//! - it is created 0750 by the user that runs the pipeline (02750 with the operators' group as its
//!   group, when that group exists), and an existing one must be that user's, a
//!   real folder (not a symbolic link), and writable by neither its group nor others; anything else is
//!   refused ([`ensure`]): whoever could write in it could steer this pipeline;
//! - the run root above it must be this user's or root's, and sticky if others may write in it (the
//!   shared `/tmp/prop3d` is created 01777, like `/tmp`), so nobody can move a run directory away;
//! - files are written under a temporary name opened with `O_CREAT | O_EXCL | O_NOFOLLOW` and then
//!   renamed over the real one ([`write_file`]); state files are opened with `O_NOFOLLOW`
//!   ([`open_state`]): a symbolic link planted there is never followed;
//! - `control/` is writable by the operators' group ([`OPERATOR_GROUP_ENV`], `prop3d` by default) when
//!   that group exists, sticky; a request is accepted only from this user, root, or a member of that
//!   group, judged by the owner of the file that was read ([`requester`]).
//!
//! Depends on: libc.

use std::ffi::CString;
use std::fs::{File, Metadata, OpenOptions};
use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// The folder of control requests inside the run directory.
pub const CONTROL_DIR: &str = "control";

/// The group whose members may send control requests to a pipeline they do not run themselves.
pub const OPERATOR_GROUP: &str = "prop3d";

/// Names another operators' group than [`OPERATOR_GROUP`] (deploy/install.sh --user sets it in the units).
pub const OPERATOR_GROUP_ENV: &str = "PROP3D_GROUP";

/// Why a run directory cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    #[error("creating {path}: {source}")]
    Create {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "the run directory {path} is refused: {why}; whoever can write in it could steer this \
         pipeline (remove it, or choose another --bus-prefix or PROP3D_RUN_DIR)"
    )]
    Refused { path: PathBuf, why: String },
    #[error(
        "the run root {path} is refused: {why}; another user could move run directories in it \
         (remove it, or set PROP3D_RUN_DIR to a folder of yours)"
    )]
    Root { path: PathBuf, why: String },
}

fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() }
}

fn mode_of(meta: &Metadata) -> u32 {
    meta.mode() & 0o7777
}

/// Creates `dir` (0750) and its `control/` folder, or checks existing ones: see the module.
pub fn ensure(dir: &Path) -> Result<(), RunDirError> {
    let create = |path: &Path, source| RunDirError::Create {
        path: path.to_path_buf(),
        source,
    };
    if let Some(root) = dir.parent().filter(|r| !r.as_os_str().is_empty()) {
        if !root.exists() {
            if let Some(up) = root.parent() {
                std::fs::create_dir_all(up).map_err(|e| create(up, e))?;
            }
            // The shared root in /tmp is for every user, like /tmp itself; any other root is ours.
            let mode = if root == Path::new(crate::USER_RUN_ROOT) {
                0o1777
            } else {
                0o750
            };
            match std::fs::DirBuilder::new().mode(mode).create(root) {
                Ok(()) => {
                    std::fs::set_permissions(root, std::fs::Permissions::from_mode(mode))
                        .map_err(|e| create(root, e))?;
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => return Err(create(root, e)),
            }
        }
        let meta = std::fs::metadata(root).map_err(|e| create(root, e))?;
        let why = if meta.uid() != euid() && meta.uid() != 0 {
            Some(format!(
                "it belongs to uid {}, neither this user (uid {}) nor root",
                meta.uid(),
                euid()
            ))
        } else if mode_of(&meta) & 0o022 != 0 && mode_of(&meta) & 0o1000 == 0 {
            Some(format!(
                "others may write in it and it is not sticky (mode {:o})",
                mode_of(&meta)
            ))
        } else {
            None
        };
        if let Some(why) = why {
            return Err(RunDirError::Root {
                path: root.to_path_buf(),
                why,
            });
        }
    }
    let group = operator_gid();
    match std::fs::DirBuilder::new().mode(0o750).create(dir) {
        Ok(()) => {
            // With an operators' group, the folder is theirs to read (status.json, the answers to
            // their requests): its group, inherited by every file in it (setgid).
            let mode = match group {
                Some(gid) => {
                    chgrp(dir, gid);
                    0o2750
                }
                None => 0o750,
            };
            std::fs::set_permissions(dir, std::fs::Permissions::from_mode(mode))
                .map_err(|e| create(dir, e))?;
        }
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(create(dir, e)),
    }
    check_own_dir(dir).map_err(|why| RunDirError::Refused {
        path: dir.to_path_buf(),
        why,
    })?;
    let control = dir.join(CONTROL_DIR);
    // Sticky and group-writable only for an operators' group: its members leave requests there and
    // cannot remove each other's.
    let mode = if group.is_some() { 0o3770 } else { 0o700 };
    match std::fs::DirBuilder::new().mode(mode).create(&control) {
        Ok(()) => {
            if let Some(gid) = group {
                chgrp(&control, gid);
            }
            std::fs::set_permissions(&control, std::fs::Permissions::from_mode(mode))
                .map_err(|e| create(&control, e))?;
        }
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(create(&control, e)),
    }
    let meta = std::fs::symlink_metadata(&control).map_err(|e| create(&control, e))?;
    if !meta.is_dir() || meta.uid() != euid() || mode_of(&meta) & 0o002 != 0 {
        return Err(RunDirError::Refused {
            path: dir.to_path_buf(),
            why: format!(
                "{} is not this user's folder, or others may write in it (mode {:o}, uid {})",
                control.display(),
                mode_of(&meta),
                meta.uid()
            ),
        });
    }
    Ok(())
}

/// Why `dir` is not a folder of this user's that only this user may write, or Ok.
fn check_own_dir(dir: &Path) -> Result<(), String> {
    let meta = std::fs::symlink_metadata(dir).map_err(|e| e.to_string())?;
    if meta.file_type().is_symlink() {
        return Err("it is a symbolic link".into());
    }
    if !meta.is_dir() {
        return Err("it is not a directory".into());
    }
    if meta.uid() != euid() {
        return Err(format!(
            "it belongs to uid {}, not to this user (uid {}): another user's pipeline, or a folder \
             another user made in advance",
            meta.uid(),
            euid()
        ));
    }
    let mode = mode_of(&meta);
    if mode & 0o002 != 0 {
        return Err(format!("others may write in it (mode {mode:o})"));
    }
    if mode & 0o020 != 0 {
        return Err(format!("its group may write in it (mode {mode:o})"));
    }
    Ok(())
}

fn chgrp(path: &Path, gid: u32) {
    let Ok(c) = CString::new(path.as_os_str().as_encoded_bytes()) else {
        return;
    };
    // SAFETY: lchown only reads the NUL-terminated path; uid -1 leaves the owner. A failure (not a
    // member of the group) leaves the group as it was, which only narrows who may write.
    unsafe {
        libc::lchown(c.as_ptr(), u32::MAX, gid);
    }
}

/// The gid of the operators' group ([`OPERATOR_GROUP_ENV`], else [`OPERATOR_GROUP`]), when it exists.
pub fn operator_gid() -> Option<u32> {
    let name = std::env::var(OPERATOR_GROUP_ENV).unwrap_or_else(|_| OPERATOR_GROUP.into());
    group(&name).map(|(gid, _)| gid)
}

/// `getgrnam_r`: the gid and the member names of group `name`.
fn group(name: &str) -> Option<(u32, Vec<String>)> {
    let c = CString::new(name).ok()?;
    let mut buf = vec![0 as libc::c_char; 1 << 16];
    // SAFETY: an all-zero group is a valid out-parameter; getgrnam_r writes within `buf`'s length.
    let mut gr: libc::group = unsafe { core::mem::zeroed() };
    let mut out: *mut libc::group = core::ptr::null_mut();
    // SAFETY: every pointer is valid for the call, and the buffer's length is passed.
    let rc = unsafe { libc::getgrnam_r(c.as_ptr(), &mut gr, buf.as_mut_ptr(), buf.len(), &mut out) };
    if rc != 0 || out.is_null() {
        return None;
    }
    let mut members = Vec::new();
    let mut p = gr.gr_mem;
    // SAFETY: gr_mem is a NULL-terminated array of NUL-terminated strings inside `buf`.
    unsafe {
        while !p.is_null() && !(*p).is_null() {
            members.push(std::ffi::CStr::from_ptr(*p).to_string_lossy().into_owned());
            p = p.add(1);
        }
    }
    Some((gr.gr_gid, members))
}

/// `getpwuid_r`: the name and the primary gid of user `uid`.
fn user(uid: u32) -> Option<(String, u32)> {
    let mut buf = vec![0 as libc::c_char; 1 << 16];
    // SAFETY: as in `group`.
    let mut pw: libc::passwd = unsafe { core::mem::zeroed() };
    let mut out: *mut libc::passwd = core::ptr::null_mut();
    // SAFETY: every pointer is valid for the call, and the buffer's length is passed.
    let rc = unsafe { libc::getpwuid_r(uid, &mut pw, buf.as_mut_ptr(), buf.len(), &mut out) };
    if rc != 0 || out.is_null() {
        return None;
    }
    // SAFETY: pw_name is a NUL-terminated string inside `buf`.
    let name = unsafe { std::ffi::CStr::from_ptr(pw.pw_name) }
        .to_string_lossy()
        .into_owned();
    Some((name, pw.pw_gid))
}

/// Who wrote a control request, judged by the file that was read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Requester {
    /// This process's own user, or root: the operator who runs the pipeline.
    Operator,
    /// A member of the operators' group (its uid): may ask for a swap, but not name code to run.
    Group(u32),
}

/// The requester of a control file (its `fstat`), or why it is refused: a file that its group or others
/// may write, or whose owner is neither this user, root, nor a member of the operators' group.
pub fn requester(meta: &Metadata) -> Result<Requester, String> {
    let mode = mode_of(meta);
    if !meta.is_file() {
        return Err("it is not a regular file".into());
    }
    if mode & 0o002 != 0 {
        return Err(format!("the file is writable by others (mode {mode:o})"));
    }
    if mode & 0o020 != 0 {
        return Err(format!("the file is writable by its group (mode {mode:o})"));
    }
    let uid = meta.uid();
    if uid == euid() || uid == 0 {
        return Ok(Requester::Operator);
    }
    let name = std::env::var(OPERATOR_GROUP_ENV).unwrap_or_else(|_| OPERATOR_GROUP.into());
    if let (Some((gid, members)), Some((user, primary))) = (group(&name), user(uid))
        && (primary == gid || members.contains(&user))
    {
        return Ok(Requester::Group(uid));
    }
    Err(format!(
        "the file is owned by uid {uid}, which is neither this supervisor's uid {} nor root nor a \
         member of the group {name}",
        euid()
    ))
}

/// Writes `dir/name` as a whole: into `.name.<pid>.tmp`, created with `O_EXCL | O_NOFOLLOW` (a file or
/// symbolic link already there is removed first, never followed), then renamed over `name` (which
/// replaces a symbolic link rather than writing through it).
pub fn write_file(dir: &Path, name: &str, bytes: &[u8], mode: u32) -> std::io::Result<()> {
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    match std::fs::remove_file(&tmp) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(e),
    }
    let mut file = OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(mode)
        .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
        .open(&tmp)?;
    let written = file.write_all(bytes);
    drop(file);
    if let Err(e) = written.and_then(|()| std::fs::rename(&tmp, dir.join(name))) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    Ok(())
}

/// Opens (or creates, 0640) a state file that is updated in place, refusing a symbolic link
/// (`O_NOFOLLOW`) and anything but a regular file of this user's.
pub fn open_state(path: &Path) -> std::io::Result<File> {
    let file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .mode(0o640)
        .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC | libc::O_NONBLOCK)
        .open(path)?;
    let meta = file.metadata()?;
    if !meta.is_file() || meta.uid() != euid() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::PermissionDenied,
            format!(
                "{}: not a regular file of this user's (uid {})",
                path.display(),
                meta.uid()
            ),
        ));
    }
    Ok(file)
}

/// Opens a control request for reading without following a symbolic link or blocking on a FIFO; the
/// caller judges the file it got ([`requester`] on its metadata).
pub fn open_request(path: &Path) -> std::io::Result<File> {
    OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC | libc::O_NONBLOCK)
        .open(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("prop3d-rundir-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("tmp");
        std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o700)).expect("chmod");
        d
    }

    #[test]
    fn a_symbolic_link_at_the_temporary_or_the_final_name_is_not_followed() {
        let d = tmp("link");
        let victim = d.join("victim");
        std::fs::write(&victim, "precious").expect("victim");
        let tmp_name = d.join(format!(".status.json.{}.tmp", std::process::id()));
        std::os::unix::fs::symlink(&victim, &tmp_name).expect("link");
        std::os::unix::fs::symlink(&victim, d.join("status.json")).expect("link");
        write_file(&d, "status.json", b"{}", 0o640).expect("write");
        assert_eq!(std::fs::read_to_string(&victim).expect("victim"), "precious");
        let meta = std::fs::symlink_metadata(d.join("status.json")).expect("meta");
        assert!(meta.is_file(), "the link was replaced by the file");
        assert_eq!(mode_of(&meta) & 0o777, 0o640);
        assert_eq!(
            std::fs::read_to_string(d.join("status.json")).expect("new"),
            "{}"
        );
        assert!(!tmp_name.exists(), "no temporary left");
        // A state file that is a link is refused, not opened through.
        std::os::unix::fs::symlink(&victim, d.join("ledger.state")).expect("link");
        let e = open_state(&d.join("ledger.state")).expect_err("a link");
        assert_eq!(e.raw_os_error(), Some(libc::ELOOP), "{e}");
        assert_eq!(std::fs::read_to_string(&victim).expect("victim"), "precious");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_run_directory_is_created_0750_and_one_others_may_write_is_refused() {
        let root = tmp("root");
        let dir = root.join("p");
        ensure(&dir).expect("created");
        let meta = std::fs::metadata(&dir).expect("meta");
        assert_eq!(mode_of(&meta), 0o750);
        assert!(dir.join(CONTROL_DIR).is_dir());
        ensure(&dir).expect("again: ours");
        for (mode, said) in [
            (0o777, "others may write in it (mode 777)"),
            (0o770, "its group may write in it (mode 770)"),
        ] {
            std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(mode)).expect("chmod");
            let e = ensure(&dir).expect_err("refused").to_string();
            assert!(e.contains(said) && e.contains("is refused"), "{e}");
        }
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o750)).expect("chmod");
        // A symbolic link in its place is refused.
        let link = root.join("q");
        std::os::unix::fs::symlink(&dir, &link).expect("link");
        let e = ensure(&link).expect_err("a link").to_string();
        assert!(e.contains("symbolic link"), "{e}");
        // A root others may write in, not sticky, is refused; sticky it is fine.
        std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o777)).expect("chmod");
        let e = ensure(&dir).expect_err("open root").to_string();
        assert!(e.contains("not sticky"), "{e}");
        std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o1777)).expect("chmod");
        ensure(&dir).expect("sticky root");
        let _ = std::fs::remove_dir_all(&root);
    }
}
