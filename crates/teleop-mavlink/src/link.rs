//! The links: MAVLink addresses as the other tools write them (`udpin:0.0.0.0:14540`,
//! `udpout:127.0.0.1:14550`), and the UDP link.

use std::io;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::str::FromStr;
use std::sync::Mutex;
use std::time::Duration;

use crate::BridgeError;

/// Where a link goes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Address {
    /// `udpin:HOST:PORT`: listen on this address; reply to whoever sent last (PX4 SITL and
    /// MAVProxy send to the companion's port first).
    UdpIn(SocketAddr),
    /// `udpout:HOST:PORT`: send to this address (from an ephemeral port) and listen for its
    /// replies.
    UdpOut(SocketAddr),
}

impl FromStr for Address {
    type Err = BridgeError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let error = |reason| BridgeError::Address {
            address: s.to_owned(),
            reason,
        };
        let (kind, rest) = s
            .split_once(':')
            .ok_or_else(|| error("expected udpin:HOST:PORT or udpout:HOST:PORT"))?;
        let addr = rest
            .to_socket_addrs()
            .map_err(|_| error("HOST:PORT does not resolve"))?
            .next()
            .ok_or_else(|| error("HOST:PORT does not resolve"))?;
        match kind {
            "udpin" => Ok(Self::UdpIn(addr)),
            "udpout" | "udp" => Ok(Self::UdpOut(addr)),
            "serial" => Err(error(
                "serial links are not built yet; use a UDP bridge such as mavlink-router",
            )),
            _ => Err(error("expected udpin: or udpout:")),
        }
    }
}

impl std::fmt::Display for Address {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::UdpIn(a) => write!(f, "udpin:{a}"),
            Self::UdpOut(a) => write!(f, "udpout:{a}"),
        }
    }
}

/// A link that carries MAVLink datagrams. `recv` blocks at most a short, fixed timeout, so
/// that a reader thread can notice when to stop.
pub trait Link: Send + Sync {
    /// The next datagram into `buf`: its length, or `None` when none came within the link's
    /// read timeout.
    ///
    /// # Errors
    /// A socket error other than a timeout.
    fn recv(&self, buf: &mut [u8]) -> io::Result<Option<usize>>;
    /// Sends one datagram; `Ok(false)` when there is no one to send to yet (a `udpin` link
    /// before its first datagram).
    ///
    /// # Errors
    /// A socket error.
    fn send(&self, datagram: &[u8]) -> io::Result<bool>;
}

/// A UDP link.
#[derive(Debug)]
pub struct UdpLink {
    socket: UdpSocket,
    peer: Mutex<Option<SocketAddr>>,
    /// `udpin` replies to the last sender; `udpout` always sends to its address.
    learns_peer: bool,
}

impl UdpLink {
    /// Opens the link, with `read_timeout` for [`Link::recv`].
    ///
    /// # Errors
    /// [`BridgeError::Io`] when the socket cannot be bound; [`BridgeError::InvalidSetting`]
    /// for a zero timeout.
    pub fn open(address: &Address, read_timeout: Duration) -> Result<Self, BridgeError> {
        if read_timeout.is_zero() {
            return Err(BridgeError::InvalidSetting {
                name: "read_timeout",
                value: 0.0,
                requirement: "> 0",
            });
        }
        let (socket, peer, learns_peer) = match address {
            Address::UdpIn(a) => (UdpSocket::bind(a)?, None, true),
            Address::UdpOut(a) => {
                let any: SocketAddr = if a.is_ipv4() {
                    SocketAddr::from(([0, 0, 0, 0], 0))
                } else {
                    SocketAddr::from(([0u16; 8], 0))
                };
                (UdpSocket::bind(any)?, Some(*a), false)
            }
        };
        socket.set_read_timeout(Some(read_timeout))?;
        Ok(Self {
            socket,
            peer: Mutex::new(peer),
            learns_peer,
        })
    }

    /// The local address (for a `udpin` link bound to port 0, the port it got).
    ///
    /// # Errors
    /// The socket's error.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    fn peer(&self) -> Option<SocketAddr> {
        match self.peer.lock() {
            Ok(p) => *p,
            Err(poisoned) => *poisoned.into_inner(),
        }
    }
}

impl Link for UdpLink {
    fn recv(&self, buf: &mut [u8]) -> io::Result<Option<usize>> {
        match self.socket.recv_from(buf) {
            Ok((n, from)) => {
                if self.learns_peer {
                    match self.peer.lock() {
                        Ok(mut p) => *p = Some(from),
                        Err(poisoned) => *poisoned.into_inner() = Some(from),
                    }
                }
                Ok(Some(n))
            }
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock
                        | io::ErrorKind::TimedOut
                        | io::ErrorKind::Interrupted
                ) =>
            {
                Ok(None)
            }
            // An ICMP port unreachable from an earlier send (the peer is not up yet).
            Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => Ok(None),
            Err(e) => Err(e),
        }
    }

    fn send(&self, datagram: &[u8]) -> io::Result<bool> {
        let Some(peer) = self.peer() else {
            return Ok(false);
        };
        self.socket.send_to(datagram, peer)?;
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_parse_as_the_other_tools_write_them() {
        assert_eq!(
            "udpin:0.0.0.0:14540".parse::<Address>().ok(),
            Some(Address::UdpIn(SocketAddr::from(([0, 0, 0, 0], 14540))))
        );
        assert_eq!(
            "udpout:127.0.0.1:14550".parse::<Address>().ok(),
            Some(Address::UdpOut(SocketAddr::from(([127, 0, 0, 1], 14550))))
        );
        for bad in [
            "",
            "udpin",
            "udpin:nowhere",
            "tcp:1.2.3.4:5",
            "udpin:1.2.3.4:99999",
        ] {
            assert!(bad.parse::<Address>().is_err(), "{bad}");
        }
        let a: Address = "udpout:127.0.0.1:14550"
            .parse()
            .unwrap_or(Address::UdpIn(SocketAddr::from(([0; 4], 0))));
        assert_eq!(a.to_string(), "udpout:127.0.0.1:14550");
    }

    #[test]
    fn udpin_replies_to_the_last_sender() -> Result<(), BridgeError> {
        let server = UdpLink::open(&"udpin:127.0.0.1:0".parse()?, Duration::from_millis(200))?;
        let server_addr = server.local_addr()?;
        assert!(!server.send(b"nobody yet")?);
        let client = UdpLink::open(&Address::UdpOut(server_addr), Duration::from_millis(200))?;
        assert!(client.send(b"hello")?);
        let mut buf = [0u8; 64];
        assert_eq!(server.recv(&mut buf)?, Some(5));
        assert!(server.send(b"back")?);
        assert_eq!(client.recv(&mut buf)?, Some(4));
        assert_eq!(&buf[..4], b"back");
        Ok(())
    }
}
