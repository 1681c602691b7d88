//! Where datagrams come from, behind one interface: the live UDP socket (also used by the
//! simulator, which sends to it over loopback) and the replay log.

use crate::replay::{ReplayError, ReplayLog};
use std::io;
use std::net::{IpAddr, SocketAddr, UdpSocket};
use std::time::Duration;

/// The outcome of one receive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Received {
    /// `len` bytes from `from` were written into the buffer; `recorded_ns` is its arrival
    /// time in the recording (ns since the first record) for a replay, None when live.
    Datagram {
        len: usize,
        from: SocketAddr,
        recorded_ns: Option<u64>,
    },
    /// Nothing within the timeout.
    Timeout,
    /// The source has nothing more (end of a replay log).
    End,
}

/// A source of Vicon datagrams.
pub trait Source {
    /// Waits at most `timeout` for one datagram, copied into `buf` (cut to its length).
    fn recv(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<Received>;
}

/// Kernel receive buffer the UDP source asks for, bytes.
pub const RECV_BUFFER_BYTES: usize = 4 << 20;

/// The live (or loopback) UDP socket, non-blocking, waited on with `poll(2)` so that the
/// per-call timeout costs no `setsockopt`.
pub struct UdpSource {
    socket: UdpSocket,
}

impl UdpSource {
    pub fn bind(addr: SocketAddr) -> io::Result<Self> {
        let socket = UdpSocket::bind(addr)?;
        socket.set_nonblocking(true)?;
        let s = Self { socket };
        s.set_recv_buffer(RECV_BUFFER_BYTES);
        Ok(s)
    }

    /// Asks for a kernel receive buffer of `bytes` (capped by `net.core.rmem_max`): a
    /// burst of junk then no longer fills the buffer and drops the genuine datagrams
    /// behind it (250-datagram bursts lost 2.4 % of genuine frames with the 212 KB
    /// default). Best effort: a refusal keeps the default.
    fn set_recv_buffer(&self, bytes: usize) {
        use std::os::fd::AsRawFd;
        let v = bytes.min(i32::MAX as usize) as libc::c_int;
        // SAFETY: a valid socket fd and a pointer to a c_int of the size passed.
        unsafe {
            libc::setsockopt(
                self.socket.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_RCVBUF,
                (&v as *const libc::c_int).cast(),
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            );
        }
    }

    /// The kernel receive buffer in bytes (as the kernel reports it: twice what was set).
    pub fn recv_buffer_bytes(&self) -> usize {
        use std::os::fd::AsRawFd;
        let mut v: libc::c_int = 0;
        let mut len = std::mem::size_of::<libc::c_int>() as libc::socklen_t;
        // SAFETY: a valid socket fd; `v` and `len` are valid for writes of their sizes.
        let r = unsafe {
            libc::getsockopt(
                self.socket.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_RCVBUF,
                (&mut v as *mut libc::c_int).cast(),
                &mut len,
            )
        };
        if r == 0 { v.max(0) as usize } else { 0 }
    }

    /// The bound address (with the port chosen by the OS for port 0).
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    fn try_recv(&self, buf: &mut [u8]) -> io::Result<Option<Received>> {
        match self.socket.recv_from(buf) {
            Ok((len, from)) => Ok(Some(Received::Datagram {
                len: len.min(buf.len()),
                from,
                recorded_ns: None,
            })),
            Err(e)
                if e.kind() == io::ErrorKind::WouldBlock
                    || e.kind() == io::ErrorKind::Interrupted =>
            {
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }
}

impl Source for UdpSource {
    fn recv(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<Received> {
        if let Some(r) = self.try_recv(buf)? {
            return Ok(r);
        }
        use std::os::fd::AsRawFd;
        let mut pfd = libc::pollfd {
            fd: self.socket.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        // Round up to whole milliseconds (poll's unit), at least 1.
        let ms = timeout
            .as_micros()
            .div_ceil(1000)
            .clamp(1, i32::MAX as u128) as i32;
        // SAFETY: one valid pollfd for the duration of the call.
        let n = unsafe { libc::poll(&mut pfd, 1, ms) };
        if n <= 0 {
            // Timeout, or EINTR (a signal: the caller checks its stop flag).
            return Ok(Received::Timeout);
        }
        Ok(self.try_recv(buf)?.unwrap_or(Received::Timeout))
    }
}

/// A replay log played back with its recorded timing (`speed` times faster; 0 = as fast
/// as possible).
pub struct ReplaySource {
    log: ReplayLog,
    /// Byte offset of the next record.
    at: usize,
    n: usize,
    start: Option<std::time::Instant>,
    speed: f64,
}

impl ReplaySource {
    pub fn open(path: &std::path::Path, speed: f64) -> Result<Self, ReplayError> {
        let log = ReplayLog::open(path)?;
        let mut n = 0;
        let mut it = log.records();
        while let Ok(Some(_)) = it.next_record() {
            n += 1;
        }
        Ok(Self {
            log,
            at: crate::replay::HEADER_LEN,
            n,
            start: None,
            speed,
        })
    }

    /// Records in the log.
    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }
}

impl Source for ReplaySource {
    fn recv(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<Received> {
        let mut it = self.log.records_from(self.at);
        // Records are checked at open, so reading them again cannot fail.
        let Some(rec) = it.next_record().ok().flatten() else {
            return Ok(Received::End);
        };
        let next = it.offset();
        let start = *self.start.get_or_insert_with(std::time::Instant::now);
        if self.speed > 0.0 {
            let due = start + Duration::from_secs_f64(rec.t_ns as f64 * 1e-9 / self.speed);
            let now = std::time::Instant::now();
            if due > now {
                let wait = due - now;
                if wait > timeout {
                    std::thread::sleep(timeout);
                    return Ok(Received::Timeout);
                }
                std::thread::sleep(wait);
            }
        }
        let n = rec.data.len().min(buf.len());
        if let (Some(dst), Some(src)) = (buf.get_mut(..n), rec.data.get(..n)) {
            dst.copy_from_slice(src);
        }
        self.at = next;
        Ok(Received::Datagram {
            len: n,
            from: rec.sender,
            recorded_ns: Some(rec.t_ns),
        })
    }
}

/// `vicon.allowed_senders`: empty = any sender.
#[derive(Debug, Clone, Default)]
pub struct Allowlist {
    ips: Vec<IpAddr>,
}

impl Allowlist {
    /// From validated config strings (unparsable entries are skipped; the config validator
    /// refuses them first).
    pub fn new(entries: &[String]) -> Self {
        Self {
            ips: entries.iter().filter_map(|s| s.parse().ok()).collect(),
        }
    }

    pub fn allows(&self, from: &SocketAddr) -> bool {
        let ip = match from.ip() {
            IpAddr::V6(v6) => v6.to_ipv4_mapped().map_or(IpAddr::V6(v6), IpAddr::V4),
            v4 => v4,
        };
        self.ips.is_empty() || self.ips.contains(&ip)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::Recorder;
    use std::time::Instant;

    fn log_file(tag: &str, times_ms: &[u64]) -> std::path::PathBuf {
        let p = std::env::temp_dir().join(format!("vi_src_{}_{tag}.vdl", std::process::id()));
        let mut r = Recorder::create(&p).unwrap();
        for (i, t) in times_ms.iter().enumerate() {
            r.write(
                1_000 + t * 1_000_000,
                "10.0.0.9:51001".parse().unwrap(),
                &[i as u8; 7],
            )
            .unwrap();
        }
        r.flush().unwrap();
        p
    }

    fn drain(src: &mut ReplaySource) -> Vec<(u8, SocketAddr)> {
        let mut buf = [0u8; 64];
        let mut out = Vec::new();
        loop {
            match src.recv(&mut buf, Duration::from_millis(20)).unwrap() {
                Received::Datagram { len, from, .. } => {
                    assert_eq!(len, 7);
                    out.push((buf[0], from));
                }
                Received::Timeout => {}
                Received::End => return out,
            }
        }
    }

    #[test]
    fn replay_keeps_the_recorded_timing_or_runs_flat_out() {
        let p = log_file("timing", &[0, 60, 150]);
        let mut src = ReplaySource::open(&p, 1.0).unwrap();
        assert_eq!(src.len(), 3);
        let t0 = Instant::now();
        let got = drain(&mut src);
        let el = t0.elapsed();
        assert_eq!(got.iter().map(|g| g.0).collect::<Vec<_>>(), vec![0, 1, 2]);
        assert_eq!(got[0].1, "10.0.0.9:51001".parse::<SocketAddr>().unwrap());
        assert!(
            el >= Duration::from_millis(150) && el < Duration::from_secs(2),
            "{el:?}"
        );
        let mut fast = ReplaySource::open(&p, 0.0).unwrap();
        let t0 = Instant::now();
        assert_eq!(drain(&mut fast).len(), 3);
        assert!(t0.elapsed() < Duration::from_millis(100));
        let _ = std::fs::remove_file(p);
    }

    #[test]
    fn allowlist_matches_ips_including_v4_mapped() {
        let any = Allowlist::new(&[]);
        assert!(any.allows(&"1.2.3.4:1".parse().unwrap()));
        let one = Allowlist::new(&["192.168.10.1".to_string()]);
        assert!(one.allows(&"192.168.10.1:51001".parse().unwrap()));
        assert!(one.allows(&"[::ffff:192.168.10.1]:5".parse().unwrap()));
        assert!(!one.allows(&"192.168.10.2:51001".parse().unwrap()));
    }

    #[test]
    fn udp_source_receives_and_times_out() {
        let mut src = UdpSource::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let to = src.local_addr().unwrap();
        let mut buf = [0u8; 16];
        let t0 = Instant::now();
        assert_eq!(
            src.recv(&mut buf, Duration::from_millis(30)).unwrap(),
            Received::Timeout
        );
        assert!(t0.elapsed() >= Duration::from_millis(25));
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        tx.send_to(
            &[
                1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18,
            ],
            to,
        )
        .unwrap();
        match src.recv(&mut buf, Duration::from_millis(500)).unwrap() {
            Received::Datagram { len, from, .. } => {
                assert_eq!(len, 16, "cut to the buffer");
                assert_eq!(from, tx.local_addr().unwrap());
                assert_eq!(buf[15], 16);
            }
            other => panic!("{other:?}"),
        }
    }
}
