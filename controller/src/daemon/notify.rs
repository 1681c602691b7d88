//! systemd's notify protocol, written by hand: one datagram to `$NOTIFY_SOCKET`
//! (a path, or an abstract socket when it starts with '@'). Allocates: never call it
//! from the real-time thread.

use std::os::linux::net::SocketAddrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};

/// Where notifications go, if systemd asked for them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Notifier {
    socket: Option<String>,
}

impl Notifier {
    /// From `$NOTIFY_SOCKET` (absent or empty: notifications are no-ops).
    pub fn from_env() -> Self {
        Self::new(
            std::env::var("NOTIFY_SOCKET")
                .ok()
                .filter(|s| !s.is_empty()),
        )
    }

    pub fn new(socket: Option<String>) -> Self {
        Self { socket }
    }

    pub fn enabled(&self) -> bool {
        self.socket.is_some()
    }

    /// Sends `state` (e.g. `READY=1`); Ok(false) when not under systemd.
    pub fn notify(&self, state: &str) -> std::io::Result<bool> {
        let Some(path) = &self.socket else {
            return Ok(false);
        };
        let addr = match path.strip_prefix('@') {
            Some(name) => SocketAddr::from_abstract_name(name.as_bytes())?,
            None => SocketAddr::from_pathname(path)?,
        };
        let sock = UnixDatagram::unbound()?;
        sock.send_to_addr(state.as_bytes(), &addr)?;
        Ok(true)
    }
}

/// The watchdog interval systemd expects pings within (`$WATCHDOG_USEC`, honouring
/// `$WATCHDOG_PID`), if any.
pub fn watchdog_interval() -> Option<std::time::Duration> {
    if let Ok(pid) = std::env::var("WATCHDOG_PID")
        && pid.trim().parse::<u32>().ok() != Some(std::process::id())
    {
        return None;
    }
    let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.trim().parse().ok()?;
    (usec > 0).then(|| std::time::Duration::from_micros(usec))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_and_abstract_sockets_receive_the_datagram() {
        let dir = std::env::temp_dir().join(format!("corra-notify-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("sock");
        let _ = std::fs::remove_file(&path);
        let rx = UnixDatagram::bind(&path).unwrap();
        let n = Notifier::new(Some(path.display().to_string()));
        assert!(n.notify("READY=1").unwrap());
        let mut buf = [0u8; 64];
        let k = rx.recv(&mut buf).unwrap();
        assert_eq!(&buf[..k], b"READY=1");
        std::fs::remove_dir_all(&dir).unwrap();

        let name = format!("corra-notify-test-{}", std::process::id());
        let addr = SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let rx = UnixDatagram::bind_addr(&addr).unwrap();
        let n = Notifier::new(Some(format!("@{name}")));
        assert!(n.notify("WATCHDOG=1").unwrap());
        let k = rx.recv(&mut buf).unwrap();
        assert_eq!(&buf[..k], b"WATCHDOG=1");
    }

    #[test]
    fn no_socket_is_a_no_op_and_a_missing_socket_an_error() {
        assert!(!Notifier::new(None).notify("READY=1").unwrap());
        let n = Notifier::new(Some("/nonexistent/corra/notify".into()));
        assert!(n.notify("READY=1").is_err());
    }
}
