//! End-to-end: `quadd sim serve` commanded by mjbots' own moteus Python library
//! and moteus_tool through the emulated fdcanusb pty.
//!
//! Needs a Python with `moteus` installed, named by QUAD_MOTEUS_PYTHON (CI makes a
//! venv and sets it, and QUAD_REQUIRE_MOTEUS=1 so that its absence fails there).
//! Without it the test is skipped loudly (named in the test command's last lines; a failure under CI).

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

#[test]
fn mjbots_clients_command_the_simulated_robot() {
    let python = std::env::var("QUAD_MOTEUS_PYTHON").ok();
    let required = std::env::var("QUAD_REQUIRE_MOTEUS").is_ok_and(|v| v == "1");
    let Some(python) = python else {
        quad_can::test_support::skip(
            "sim_serve::mjbots_clients_command_the_simulated_robot",
            "QUAD_MOTEUS_PYTHON is not set (a python with `pip install moteus==1.1.1`; scripts/test.sh makes one)",
            required,
        );
        return;
    };
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let link = std::env::temp_dir().join(format!("quad-fdcanusb-{}", std::process::id()));
    let mut server = Command::new(env!("CARGO_BIN_EXE_quadd"))
        .current_dir(root)
        .args(["sim", "serve", "--on-stand", "--seconds", "60", "--link", link.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(server.stdout.take().unwrap()).read_line(&mut first).unwrap();
    assert!(first.trim().starts_with("/dev/pts/"), "first line is the pty: {first:?}");
    assert_eq!(std::fs::read_link(&link).unwrap().to_str().unwrap(), first.trim());
    let out = Command::new(&python).current_dir(root).args(["tests/clients/moteus_client.py", link.to_str().unwrap()]).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    // SAFETY: plain kill(2) on our child.
    unsafe { libc::kill(server.id() as i32, libc::SIGTERM) };
    let status = server.wait().unwrap();
    assert!(out.status.success(), "moteus clients failed:\n{text}");
    assert!(text.contains("moteus library: ok") && text.contains("moteus_tool: ok"), "{text}");
    assert!(status.success(), "server exit: {status:?}");
    assert!(!link.exists(), "the symlink is removed on exit");
}

#[test]
fn an_endless_line_is_bounded_and_answered_with_an_error() {
    use std::io::{Read, Write};
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let mut server = Command::new(env!("CARGO_BIN_EXE_quadd")).current_dir(root).args(["sim", "serve", "--on-stand", "--seconds", "20"]).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let mut first = String::new();
    BufReader::new(server.stdout.take().unwrap()).read_line(&mut first).unwrap();
    let mut pty = std::fs::OpenOptions::new().read(true).write(true).open(first.trim()).unwrap();
    // raw mode was set by the server on its slave end; 8 KiB without a newline
    pty.write_all(&[b'a'; 8192]).unwrap();
    let mut got = Vec::new();
    let t0 = std::time::Instant::now();
    let mut buf = [0u8; 256];
    while !String::from_utf8_lossy(&got).contains("ERR line longer") && t0.elapsed().as_secs() < 10 {
        let n = pty.read(&mut buf).unwrap();
        got.extend_from_slice(&buf[..n]);
    }
    // and it still answers a proper line
    // (a newline first: the overlong line is discarded up to its end, which must come)
    pty.write_all(b"\ncan send 8001 42\n").unwrap();
    while !String::from_utf8_lossy(&got).contains("OK") && t0.elapsed().as_secs() < 10 {
        let n = pty.read(&mut buf).unwrap();
        got.extend_from_slice(&buf[..n]);
    }
    unsafe { libc::kill(server.id() as i32, libc::SIGTERM) };
    server.wait().unwrap();
    let text = String::from_utf8_lossy(&got);
    assert!(text.contains("ERR line longer than 1024 bytes") && text.contains("OK"), "{text}");
}
