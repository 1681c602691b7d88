//! The simulated car's command link: the simulator takes its ego's command the way a car's
//! motor controller would, from the car command datagrams (`shm_types::car_wire`) the
//! controller sends to `[output] udp`, under the receiver rule of `docs/output.md` (the
//! newest datagram in sequence is applied while it is younger than `T` and a valid
//! command; otherwise the car stops).

use shm_types::CarCommand;
use shm_types::car_wire::{Decision, Watchdog, decode};
use std::io::ErrorKind;
use std::net::{SocketAddr, UdpSocket};

/// Counts of a [`CarLink`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LinkCounts {
    /// Datagrams the receiver rule accepted.
    pub accepted: u64,
    /// Datagrams dropped as out of sequence.
    pub reordered: u64,
    /// Datagrams that did not decode (wrong length, magic, version, a non-finite value).
    pub malformed: u64,
    /// Receive errors other than "nothing waiting".
    pub errors: u64,
}

/// A non-blocking UDP receiver of car command datagrams with the receiver rule.
pub struct CarLink {
    socket: UdpSocket,
    watchdog: Watchdog,
    malformed: u64,
    errors: u64,
    buf: [u8; 512],
}

impl CarLink {
    /// Binds `addr` (the controller's `output.udp`), non-blocking, with the default `T`.
    pub fn bind(addr: &str) -> std::io::Result<Self> {
        let socket = UdpSocket::bind(addr)?;
        socket.set_nonblocking(true)?;
        Ok(Self {
            socket,
            watchdog: Watchdog::default(),
            malformed: 0,
            errors: 0,
            buf: [0; 512],
        })
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    /// Takes every datagram waiting and returns what the car applies at `now_ns`: the
    /// accepted command (validity 1), or a stop (validity 0 and zeros) when the rule says
    /// stop. Does not allocate.
    pub fn poll(&mut self, now_ns: u64) -> CarCommand {
        loop {
            match self.socket.recv(&mut self.buf) {
                Ok(n) => match decode(self.buf.get(..n).unwrap_or(&[])) {
                    Ok(w) => {
                        self.watchdog.accept(w, now_ns);
                    }
                    Err(_) => self.malformed += 1,
                },
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(_) => {
                    self.errors += 1;
                    break;
                }
            }
        }
        match self.watchdog.command(now_ns) {
            Decision::Apply(w) => CarCommand {
                accel: w.accel,
                steer: w.steer,
                speed: w.speed,
                valid: 1,
                _pad: 0,
            },
            Decision::Stop(_) => CarCommand::default(),
        }
    }

    pub fn counts(&self) -> LinkCounts {
        let w = self.watchdog.counts();
        LinkCounts {
            accepted: w.accepted,
            reordered: w.reordered,
            malformed: self.malformed,
            errors: self.errors,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::car_wire::{DEFAULT_TIMEOUT_NS, WIRE_LEN, Wire, encode};
    use shm_types::{MODE_MINIMUM_RISK, MODE_NORMAL};

    const MS: u64 = 1_000_000;

    fn send(to: SocketAddr, w: &Wire) {
        let s = UdpSocket::bind("127.0.0.1:0").expect("sender");
        let mut b = [0u8; WIRE_LEN];
        encode(w, &mut b);
        s.send_to(&b, to).expect("send");
    }

    /// Polls until the link has accepted or rejected `n` datagrams in all (loopback UDP is
    /// not instantaneous).
    fn poll_until(link: &mut CarLink, now: u64, n: u64) -> CarCommand {
        for _ in 0..2000 {
            let c = link.poll(now);
            let k = link.counts();
            if k.accepted + k.reordered + k.malformed >= n {
                return c;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        panic!("datagrams did not arrive: {:?}", link.counts());
    }

    #[test]
    fn the_link_applies_valid_commands_in_sequence_and_stops_after_t() {
        let mut link = CarLink::bind("127.0.0.1:0").expect("bind");
        let to = link.local_addr().expect("addr");
        assert_eq!(link.poll(0).valid, 0, "nothing received: stop");
        let w = Wire {
            seq: 7,
            stamp_ns: 1,
            mode: MODE_NORMAL,
            valid: 1,
            accel: -1.5,
            steer: 0.05,
            speed: 19.0,
        };
        send(to, &w);
        let t0 = 10 * MS;
        let c = poll_until(&mut link, t0, 1);
        assert_eq!((c.valid, c.accel, c.steer, c.speed), (1, -1.5, 0.05, 19.0));
        // An older sequence is dropped; garbage is counted; the command holds.
        send(
            to,
            &Wire {
                seq: 6,
                accel: 3.0,
                ..w
            },
        );
        let s = UdpSocket::bind("127.0.0.1:0").expect("sender");
        s.send_to(b"not a command", to).expect("send");
        let c = poll_until(&mut link, t0 + MS, 3);
        assert_eq!(c.accel, -1.5);
        assert_eq!((link.counts().reordered, link.counts().malformed), (1, 1));
        // A minimum-risk command is applied too; an invalid plan stops the car at once.
        send(
            to,
            &Wire {
                seq: 8,
                mode: MODE_MINIMUM_RISK,
                accel: -3.0,
                ..w
            },
        );
        assert_eq!(poll_until(&mut link, t0 + 2 * MS, 4).accel, -3.0);
        send(
            to,
            &Wire {
                seq: 9,
                valid: 0,
                ..w
            },
        );
        assert_eq!(poll_until(&mut link, t0 + 3 * MS, 5).valid, 0);
        send(to, &Wire { seq: 10, ..w });
        let last = t0 + 4 * MS;
        assert_eq!(poll_until(&mut link, last, 6).valid, 1);
        // Silence: held just before T, stopped at T.
        assert_eq!(link.poll(last + DEFAULT_TIMEOUT_NS - 1).valid, 1);
        assert_eq!(link.poll(last + DEFAULT_TIMEOUT_NS).valid, 0);
    }
}
