//! The CAN bus as the master sees it: send a frame, receive one within a timeout. Two
//! implementations behind one trait:
//!
//! - [`SocketCanBus`]: a Linux SocketCAN interface (`can0`), through the `socketcan` crate —
//!   the real robot. **Untested here**: this machine's kernel has no `AF_CAN`.
//! - [`EmulatedBus`]: a client of the user-space bus ([`crate::medium`]) over UDP on loopback,
//!   one frame per datagram — the bench-top robot and the tests. The medium models the wire
//!   (bit times at the bitrate, arbitration by id) and the faults.

use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::time::Duration;

use crate::frame::CanFrame;

/// Why the bus could not carry a frame.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// The bus could not be opened.
    #[error("cannot open the CAN bus {bus}: {source}")]
    Open {
        /// The bus (the interface, or the medium's address).
        bus: String,
        /// The system's error.
        source: io::Error,
    },
    /// A frame could not be sent.
    #[error("sending {frame} failed: {source}")]
    Send {
        /// The frame.
        frame: CanFrame,
        /// The system's error.
        source: io::Error,
    },
    /// Receiving failed.
    #[error("receiving failed: {0}")]
    Receive(io::Error),
}

/// A CAN bus: the master's only I/O.
pub trait CanBus {
    /// Queues one frame for transmission.
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError>;
    /// The next frame received within `timeout` (`None`: none came). Frames that are not
    /// classic data frames (remote, error, extended) are skipped, and counted by the
    /// implementation.
    fn recv(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError>;
    /// Received datagrams or frames that were not valid data frames, since the start.
    fn malformed(&self) -> u64 {
        0
    }
}

/// Waits until `fd` is readable, at most `timeout` (ppoll: nanoseconds, not ticks — a
/// socket's receive timeout counts in the kernel's ticks, up to 4 ms: four periods).
fn wait_readable(fd: std::os::fd::RawFd, timeout: Duration) -> io::Result<()> {
    let ts = libc::timespec {
        tv_sec: timeout.as_secs() as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    let mut fd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: one valid pollfd, a valid timespec, no signal mask change.
    match unsafe { libc::ppoll(&mut fd, 1, &ts, std::ptr::null()) } {
        -1 if io::Error::last_os_error().kind() != io::ErrorKind::Interrupted => {
            Err(io::Error::last_os_error())
        }
        _ => Ok(()),
    }
}

/// A client of the emulated bus.
pub struct EmulatedBus {
    socket: UdpSocket,
    medium: SocketAddr,
    malformed: u64,
}

impl EmulatedBus {
    /// Connects to the medium at `address` (the drive simulator's bus port) and announces
    /// itself with an empty datagram, so that frames already on the bus (boot-ups) find it.
    pub fn connect(address: SocketAddr) -> Result<EmulatedBus, BusError> {
        let open = |source| BusError::Open {
            bus: format!("emulated:{address}"),
            source,
        };
        let socket = UdpSocket::bind(("127.0.0.1", 0)).map_err(open)?;
        socket.connect(address).map_err(open)?;
        socket.set_nonblocking(true).map_err(open)?;
        socket.send(&[]).map_err(open)?;
        Ok(EmulatedBus {
            socket,
            medium: address,
            malformed: 0,
        })
    }

    /// The address of the medium (the emulated bus) this station sends to.
    pub fn medium(&self) -> SocketAddr {
        self.medium
    }
}

impl CanBus for EmulatedBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        self.socket
            .send(&frame.to_datagram())
            .map(|_| ())
            .map_err(|source| BusError::Send {
                frame: *frame,
                source,
            })
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError> {
        let deadline = std::time::Instant::now() + timeout;
        let mut buf = [0u8; 64];
        loop {
            // Non-blocking reads, waits by ppoll.
            match self.socket.recv(&mut buf) {
                Ok(n) => match CanFrame::from_datagram(&buf[..n]) {
                    Ok(f) => return Ok(Some(f)),
                    Err(e) => {
                        self.malformed += 1;
                        tracing::debug!("emulated bus: datagram dropped: {e}");
                        continue;
                    }
                },
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => {}
                // The medium is gone (ICMP port unreachable on loopback): no frame yet.
                Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => {}
                Err(e) => return Err(BusError::Receive(e)),
            }
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            use std::os::fd::AsRawFd;
            wait_readable(self.socket.as_raw_fd(), left).map_err(BusError::Receive)?;
        }
    }

    fn malformed(&self) -> u64 {
        self.malformed
    }
}

/// A SocketCAN interface (the real robot's `can0`).
pub struct SocketCanBus {
    socket: socketcan::CanSocket,
    interface: String,
    malformed: u64,
}

impl SocketCanBus {
    /// Opens the SocketCAN interface (e.g. `can0`), non-blocking; the error names it.
    pub fn open(interface: &str) -> Result<SocketCanBus, BusError> {
        use socketcan::Socket;
        let open = |source| BusError::Open {
            bus: interface.to_string(),
            source,
        };
        let socket = socketcan::CanSocket::open(interface).map_err(open)?;
        socket.set_nonblocking(true).map_err(open)?;
        Ok(SocketCanBus {
            socket,
            interface: interface.to_string(),
            malformed: 0,
        })
    }

    /// The interface's name.
    pub fn interface(&self) -> &str {
        &self.interface
    }
}

impl CanBus for SocketCanBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        use socketcan::{EmbeddedFrame, Socket, StandardId};
        let fail = |source| BusError::Send {
            frame: *frame,
            source,
        };
        let id = StandardId::new(frame.id())
            .ok_or_else(|| fail(io::Error::other("identifier beyond 11 bits")))?;
        let f = socketcan::CanFrame::new(id, frame.data())
            .ok_or_else(|| fail(io::Error::other("more than 8 data bytes")))?;
        self.socket.write_frame_insist(&f).map_err(fail)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError> {
        use socketcan::{EmbeddedFrame, Id, Socket};
        use std::os::fd::AsRawFd;
        let deadline = std::time::Instant::now() + timeout;
        loop {
            // Non-blocking reads, waits by ppoll (as the emulated bus).
            match self.socket.read_frame() {
                Ok(socketcan::CanFrame::Data(f)) => match f.id() {
                    Id::Standard(id) => match CanFrame::new(id.as_raw(), f.data()) {
                        Ok(frame) => return Ok(Some(frame)),
                        Err(_) => self.malformed += 1,
                    },
                    Id::Extended(_) => self.malformed += 1,
                },
                Ok(_) => self.malformed += 1,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                    let left = deadline.saturating_duration_since(std::time::Instant::now());
                    if left.is_zero() {
                        return Ok(None);
                    }
                    wait_readable(self.socket.as_raw_fd(), left).map_err(BusError::Receive)?;
                }
                Err(e) => return Err(BusError::Receive(e)),
            }
        }
    }

    fn malformed(&self) -> u64 {
        self.malformed
    }
}

impl<B: CanBus + ?Sized> CanBus for Box<B> {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        (**self).send(frame)
    }
    fn recv(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError> {
        (**self).recv(timeout)
    }
    fn malformed(&self) -> u64 {
        (**self).malformed()
    }
}
