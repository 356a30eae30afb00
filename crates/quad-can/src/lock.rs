//! One program at a time on a bus: every transport claims its devices
//! exclusively when it opens them, so a second `quadd run`, `servos jog` or
//! `servos provision` cannot command the servos a running service commands.
//!
//! - an fdcanusb tty: `flock` on its own descriptor (every quadd honours it),
//!   and `TIOCEXCL` (the kernel refuses any further open of the tty by a
//!   program without CAP_SYS_ADMIN, quadd or not);
//! - a SocketCAN interface, which has no device node: a lock file per
//!   interface, `/run/lock/quad-socketcan-IFACE.lock` (the FHS's place for
//!   lock files; `/tmp` where a system has no `/run/lock`), `flock`ed;
//! - the pi3hat keeps mjbots' own convention (`/tmp/.pi3hat-lock`, pi3hat.rs),
//!   which their tools honour too.
//!
//! The kernel drops a `flock` when its holder dies (kill -9 included), so a
//! crash never leaves a bus locked.

use std::fs::File;
use std::os::fd::AsRawFd;
use std::path::PathBuf;

use crate::TransportError;

/// Takes an exclusive, non-blocking `flock` on `file`; `what` names it in the error.
pub(crate) fn flock_exclusive(file: &File, what: &str) -> Result<(), TransportError> {
    // SAFETY: flock on a descriptor open for the call's duration.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0 {
        return Ok(());
    }
    let e = std::io::Error::last_os_error();
    let context = if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
        format!("{what} is in use by another program (a running quadd, `servos jog` or `servos provision`): one program at a time commands a bus")
    } else {
        format!("{what}: cannot lock it")
    };
    Err(TransportError::Io { context, source: e })
}

/// Marks a tty exclusive (`TIOCEXCL`); not a tty (a FIFO in a test): nothing to do.
pub(crate) fn tty_exclusive(file: &File, on: bool) {
    // SAFETY: an ioctl without an argument on an open descriptor.
    unsafe { libc::ioctl(file.as_raw_fd(), if on { libc::TIOCEXCL } else { libc::TIOCNXCL }) };
}

/// The lock file of a SocketCAN interface.
pub fn interface_lock_path(interface: &str) -> PathBuf {
    let dir = if std::path::Path::new("/run/lock").is_dir() { "/run/lock" } else { "/tmp" };
    // an interface name is at most 15 bytes of anything but '/' and NUL
    let safe: String = interface.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect();
    PathBuf::from(dir).join(format!("quad-socketcan-{safe}.lock"))
}

/// An interface claimed for as long as this lives.
#[derive(Debug)]
pub struct InterfaceLock {
    _file: File,
    pub path: PathBuf,
}

/// Claims a SocketCAN interface for this process.
pub fn claim_interface(interface: &str) -> Result<InterfaceLock, TransportError> {
    use std::os::unix::fs::OpenOptionsExt;
    let path = interface_lock_path(interface);
    // read-only is enough for flock: a lock file another user (root, a `sudo quadd
    // servos jog`) created first does not lock this user out
    let file = std::fs::File::open(&path)
        .or_else(|_| std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(false).mode(0o644).open(&path))
        .map_err(|e| TransportError::Io { context: format!("CAN interface {interface}: its lock file {}", path.display()), source: e })?;
    flock_exclusive(&file, &format!("CAN interface {interface} (lock {})", path.display()))?;
    Ok(InterfaceLock { _file: file, path })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_interface_is_claimed_once_and_free_again_when_dropped() {
        let name = format!("qtest{}", std::process::id() % 100_000);
        let first = claim_interface(&name).unwrap();
        let second = claim_interface(&name).unwrap_err().to_string();
        assert!(second.contains("in use by another program") && second.contains(&name), "{second}");
        drop(first);
        let again = claim_interface(&name).unwrap();
        let _ = std::fs::remove_file(&again.path);
    }
}
