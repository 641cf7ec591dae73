//! The links: MAVLink addresses as the other tools write them (`udpin:0.0.0.0:14540`,
//! `udpout:127.0.0.1:14550`), and the UDP link.

use std::io;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::str::FromStr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::BridgeError;

/// Where a link goes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Address {
    /// `udpin:HOST:PORT`: listen on this address; send to every address that sent to it in
    /// the last 10 s (PX4 SITL and ground stations send to the companion's port first).
    UdpIn(SocketAddr),
    /// `udpout:HOST:PORT`: send to this address (from an ephemeral port) and listen for its
    /// replies.
    UdpOut(SocketAddr),
    /// `serial:DEVICE:BAUD` (`serial:/dev/ttyACM0:57600`): a serial port.
    Serial {
        /// The device.
        path: String,
        /// Its baud rate, bit/s.
        baud: u32,
    },
}

impl FromStr for Address {
    type Err = BridgeError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let error = |reason| BridgeError::Address {
            address: s.to_owned(),
            reason,
        };
        let (kind, rest) = s.split_once(':').ok_or_else(|| {
            error("expected udpin:HOST:PORT, udpout:HOST:PORT or serial:DEVICE:BAUD")
        })?;
        if kind == "serial" {
            let (path, baud) = rest
                .rsplit_once(':')
                .ok_or_else(|| error("expected serial:DEVICE:BAUD"))?;
            let baud = baud
                .parse::<u32>()
                .ok()
                .filter(|b| *b > 0)
                .ok_or_else(|| error("the baud rate is not a positive whole number"))?;
            if path.is_empty() {
                return Err(error("expected serial:DEVICE:BAUD"));
            }
            return Ok(Self::Serial {
                path: path.to_owned(),
                baud,
            });
        }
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
            Self::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
        }
    }
}

/// A link that carries MAVLink: datagrams (UDP, each a whole number of frames) or a byte
/// stream (a serial line, frames cut anywhere). `recv` blocks at most a short, fixed timeout,
/// so that a reader thread can notice when to stop.
pub trait Link: Send + Sync {
    /// The next datagram (or the next bytes of a stream) into `buf`: its length, or `None`
    /// when nothing came within the link's read timeout.
    ///
    /// # Errors
    /// A socket error other than a timeout.
    fn recv(&self, buf: &mut [u8]) -> io::Result<Option<usize>>;
    /// Sends one datagram (to each peer of a `udpin` link); `Ok(false)` when there is no one
    /// to send to yet (a `udpin` link before its first datagram).
    ///
    /// # Errors
    /// A socket error.
    fn send(&self, datagram: &[u8]) -> io::Result<bool>;
    /// Whether it is a byte stream (frames may be cut between two `recv`); `false`: datagrams.
    fn is_stream(&self) -> bool {
        false
    }
}

/// Opens the link at `address`, with `read_timeout` for [`Link::recv`].
///
/// # Errors
/// As [`UdpLink::open`] and [`crate::SerialLink::open`].
pub fn open(address: &Address, read_timeout: Duration) -> Result<Box<dyn Link>, BridgeError> {
    Ok(match address {
        Address::Serial { path, baud } => {
            Box::new(crate::SerialLink::open(path, *baud, read_timeout)?)
        }
        udp => Box::new(UdpLink::open(udp, read_timeout)?),
    })
}

/// A `udpin` link sends to the addresses heard from within this long.
const PEER_TIMEOUT: Duration = Duration::from_secs(10);
/// At most this many of them (the most recent).
const MAX_PEERS: usize = 16;

/// A UDP link.
#[derive(Debug)]
pub struct UdpLink {
    socket: UdpSocket,
    /// `udpout`: its address, always. `udpin`: the addresses heard from, with when.
    peers: Mutex<Vec<(SocketAddr, Option<Instant>)>>,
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
        let (socket, peers) = match address {
            Address::Serial { .. } => {
                return Err(BridgeError::Address {
                    address: address.to_string(),
                    reason: "not a UDP address",
                });
            }
            Address::UdpIn(a) => (UdpSocket::bind(a)?, Vec::new()),
            Address::UdpOut(a) => {
                let any: SocketAddr = if a.is_ipv4() {
                    SocketAddr::from(([0, 0, 0, 0], 0))
                } else {
                    SocketAddr::from(([0u16; 8], 0))
                };
                (UdpSocket::bind(any)?, vec![(*a, None)])
            }
        };
        socket.set_read_timeout(Some(read_timeout))?;
        Ok(Self {
            socket,
            peers: Mutex::new(peers),
        })
    }

    /// The local address (for a `udpin` link bound to port 0, the port it got).
    ///
    /// # Errors
    /// The socket's error.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    fn peers(&self) -> std::sync::MutexGuard<'_, Vec<(SocketAddr, Option<Instant>)>> {
        // A poisoned list is still a list of addresses.
        self.peers
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

impl Link for UdpLink {
    fn recv(&self, buf: &mut [u8]) -> io::Result<Option<usize>> {
        match self.socket.recv_from(buf) {
            Ok((n, from)) => {
                let mut peers = self.peers();
                let now = Instant::now();
                match peers.iter_mut().find(|(a, _)| *a == from) {
                    Some((_, heard @ Some(_))) => *heard = Some(now),
                    Some((_, None)) => {}
                    None => {
                        peers.push((from, Some(now)));
                        if peers.len() > MAX_PEERS {
                            peers.sort_by_key(|(_, heard)| std::cmp::Reverse(*heard));
                            peers.truncate(MAX_PEERS);
                        }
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
        let targets: Vec<SocketAddr> = {
            let mut peers = self.peers();
            peers.retain(|(_, heard)| heard.is_none_or(|h| h.elapsed() < PEER_TIMEOUT));
            peers.iter().map(|(a, _)| *a).collect()
        };
        let mut result = Ok(!targets.is_empty());
        for peer in targets {
            if let Err(e) = self.socket.send_to(datagram, peer) {
                result = Err(e);
            }
        }
        result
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
    fn udpin_sends_to_everyone_it_heard_from() -> Result<(), BridgeError> {
        let server = UdpLink::open(&"udpin:127.0.0.1:0".parse()?, Duration::from_millis(200))?;
        let server_addr = server.local_addr()?;
        assert!(!server.send(b"nobody yet")?);
        let client = UdpLink::open(&Address::UdpOut(server_addr), Duration::from_millis(200))?;
        assert!(client.send(b"hello")?);
        let mut buf = [0u8; 64];
        assert_eq!(server.recv(&mut buf)?, Some(5));
        // A second sender (another program on the ground station's port) does not take the
        // first one's place.
        let other = UdpLink::open(&Address::UdpOut(server_addr), Duration::from_millis(200))?;
        assert!(other.send(b"me too")?);
        assert_eq!(server.recv(&mut buf)?, Some(6));
        assert!(server.send(b"back")?);
        for link in [&client, &other] {
            assert_eq!(link.recv(&mut buf)?, Some(4));
            assert_eq!(&buf[..4], b"back");
        }
        Ok(())
    }
}
