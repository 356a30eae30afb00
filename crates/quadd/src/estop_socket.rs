//! The e-stop every operator can reach: a Unix datagram socket beside the
//! IPC root, group-writable by the operators' group, on which the daemon takes
//! one request only — `estop` — and answers it.
//!
//! Why a socket of its own: iceoryx2 0.10 creates its files and shared memory
//! for their owner only (0600/0700; its `dev_permissions` feature would open
//! them to every local user), so an operator logged in as themself cannot
//! reach a daemon running as `quad` over iceoryx2 — and the e-stop must not
//! depend on who is logged in. Everything else (stand, walk, …) stays on
//! iceoryx2, for the daemon's own user (`sudo -u quad quadd ctl …`, which the
//! package allows the operators' group). Nobody outside the group can write the
//! socket: nothing else can stop, let alone drive, the servos this way.
//!
//! The socket: `<parent of the IPC root>/quad-estop-<instance>.sock`
//! (`/run/quad/quad-estop-quadd.sock` on the robot), mode 0660, group
//! `quad-operators` (or `QUAD_OPERATORS_GROUP`) when that group exists, else
//! the daemon's own (a simulator run on a desktop).

use std::os::linux::net::SocketAddrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The operators' group, by default.
pub const OPERATORS_GROUP: &str = "quad-operators";
/// The one request, and its answers.
const REQUEST: &[u8] = b"estop";
const ACCEPTED: &str = "accepted: e-stop (over the operators' e-stop socket)";

/// Where the e-stop socket of `instance` is, for an IPC root (none: iceoryx2's default).
pub fn path(ipc_root: Option<&Path>, instance: &str) -> PathBuf {
    let root = ipc_root.map_or_else(|| PathBuf::from(crate::ipc::DEFAULT_IPC_ROOT), Path::to_path_buf);
    root.parent().unwrap_or(Path::new("/tmp")).join(format!("quad-estop-{instance}.sock"))
}

/// The daemon's end.
pub struct EstopSocket {
    socket: UnixDatagram,
    pub path: PathBuf,
    /// The socket file's (device, inode): removed at the end only if still this one.
    id: (u64, u64),
    /// Datagrams that were not an e-stop (refused, answered).
    pub refused: u64,
}

/// The gid of a group by name, if it exists.
fn group_id(name: &str) -> Option<libc::gid_t> {
    let c = std::ffi::CString::new(name).ok()?;
    let mut grp: libc::group = unsafe { std::mem::zeroed() };
    let mut buf = vec![0 as libc::c_char; 4096];
    let mut out: *mut libc::group = std::ptr::null_mut();
    // SAFETY: every pointer is valid for the call; `buf` outlives the use of `grp`.
    let r = unsafe { libc::getgrnam_r(c.as_ptr(), &mut grp, buf.as_mut_ptr(), buf.len(), &mut out) };
    (r == 0 && !out.is_null()).then_some(grp.gr_gid)
}

impl EstopSocket {
    /// Binds the socket (replacing a dead daemon's), group-writable for the operators.
    pub fn bind(path: PathBuf) -> Result<Self, String> {
        use std::os::unix::ffi::OsStrExt;
        use std::os::unix::fs::PermissionsExt;
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
        // a stale socket of a killed daemon is replaced; a live one (another daemon of
        // this instance answers on it) never: only a socket is ever removed
        if let Ok(md) = std::fs::symlink_metadata(&path) {
            use std::os::unix::fs::FileTypeExt;
            if !md.file_type().is_socket() {
                return Err(format!("{}: exists and is not a socket; not touching it", path.display()));
            }
            let probe = UnixDatagram::unbound().map_err(|e| e.to_string())?;
            if probe.connect(&path).is_ok() {
                return Err(format!("{}: another daemon of this instance holds it (its operators' e-stop); not replacing it", path.display()));
            }
            let _ = std::fs::remove_file(&path);
        }
        let socket = UnixDatagram::bind(&path).map_err(|e| format!("{}: cannot bind the e-stop socket: {e}", path.display()))?;
        socket.set_nonblocking(true).map_err(|e| e.to_string())?;
        let group = std::env::var("QUAD_OPERATORS_GROUP").unwrap_or_else(|_| OPERATORS_GROUP.into());
        if let Some(gid) = group_id(&group) {
            let c = std::ffi::CString::new(path.as_os_str().as_bytes()).map_err(|e| e.to_string())?;
            // SAFETY: a valid path; uid -1 leaves the owner.
            if unsafe { libc::chown(c.as_ptr(), u32::MAX, gid) } != 0 {
                eprintln!("warning: {}: cannot give it to group `{group}` ({}): only this user can e-stop through it", path.display(), std::io::Error::last_os_error());
            }
        }
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o660)).map_err(|e| format!("{}: {e}", path.display()))?;
        let id = file_id(&path).unwrap_or((0, 0));
        Ok(EstopSocket { socket, path, id, refused: 0 })
    }

    /// Every datagram waiting: true if one asked for an e-stop (each answered).
    pub fn poll(&mut self) -> bool {
        let mut buf = [0u8; 64];
        let mut estop = false;
        while let Ok((n, from)) = self.socket.recv_from(&mut buf) {
            let answer = if &buf[..n] == REQUEST {
                estop = true;
                ACCEPTED
            } else {
                self.refused += 1;
                "refused: this socket takes `estop` only (everything else: quadd ctl as the daemon's user)"
            };
            let _ = self.socket.send_to_addr(answer.as_bytes(), &from);
        }
        estop
    }
}

impl Drop for EstopSocket {
    fn drop(&mut self) {
        // (not a successor's socket at the same path)
        if file_id(&self.path) == Some(self.id) {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

fn file_id(p: &Path) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    std::fs::symlink_metadata(p).ok().map(|m| (m.dev(), m.ino()))
}

/// The client's end: sends `estop` to the socket at `path` and waits for the answer.
pub fn send_estop(path: &Path) -> Result<String, String> {
    // an abstract address of this process, for the answer
    let me = SocketAddr::from_abstract_name(format!("quad-ctl-{}-{}", std::process::id(), crate::rt::now_ns()).as_bytes()).map_err(|e| e.to_string())?;
    let s = UnixDatagram::bind_addr(&me).map_err(|e| format!("the e-stop socket: {e}"))?;
    s.send_to(REQUEST, path).map_err(|e| format!("{}: {e}", path.display()))?;
    s.set_read_timeout(Some(Duration::from_millis(200))).map_err(|e| e.to_string())?;
    let t0 = Instant::now();
    let mut buf = [0u8; 256];
    while t0.elapsed() < Duration::from_secs(2) {
        if let Ok(n) = s.recv(&mut buf) {
            return Ok(String::from_utf8_lossy(&buf[..n]).into_owned());
        }
    }
    Err(format!("{}: sent, but no answer within 2 s", path.display()))
}
