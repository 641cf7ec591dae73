//! The serial link: a telemetry radio or the autopilot's TELEM port, through `serialport`.

use std::io::{self, Read, Write};
use std::sync::{Mutex, MutexGuard, PoisonError};
use std::time::Duration;

use serialport::SerialPort;

use crate::BridgeError;
use crate::link::Link;

/// A serial port carrying MAVLink as a byte stream (8N1, no flow control).
pub struct SerialLink {
    /// Read and written through separate handles of the port, so that a send never waits for
    /// a read's timeout.
    reader: Mutex<Box<dyn SerialPort>>,
    writer: Mutex<Box<dyn SerialPort>>,
}

impl std::fmt::Debug for SerialLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SerialLink").finish_non_exhaustive()
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

fn serial_error(e: serialport::Error) -> BridgeError {
    BridgeError::Io(io::Error::other(e.to_string()))
}

impl SerialLink {
    /// Opens the device at `baud` bit/s, with `read_timeout` for [`Link::recv`].
    ///
    /// # Errors
    /// [`BridgeError::Io`] when the device cannot be opened.
    pub fn open(path: &str, baud: u32, read_timeout: Duration) -> Result<Self, BridgeError> {
        let port = serialport::new(path, baud)
            .timeout(read_timeout)
            .open()
            .map_err(serial_error)?;
        Self::from_port(port)
    }

    /// A link on a port opened elsewhere (its timeout is the read timeout).
    ///
    /// # Errors
    /// [`BridgeError::Io`] when the port cannot be cloned into a writing handle.
    pub fn from_port(port: Box<dyn SerialPort>) -> Result<Self, BridgeError> {
        let writer = port.try_clone().map_err(serial_error)?;
        Ok(Self {
            reader: Mutex::new(port),
            writer: Mutex::new(writer),
        })
    }
}

impl Link for SerialLink {
    fn recv(&self, buf: &mut [u8]) -> io::Result<Option<usize>> {
        match lock(&self.reader).read(buf) {
            Ok(0) => Ok(None),
            Ok(n) => Ok(Some(n)),
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut
                        | io::ErrorKind::WouldBlock
                        | io::ErrorKind::Interrupted
                ) =>
            {
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }

    fn send(&self, datagram: &[u8]) -> io::Result<bool> {
        let mut w = lock(&self.writer);
        w.write_all(datagram)?;
        Ok(true)
    }

    fn is_stream(&self) -> bool {
        true
    }
}

#[cfg(all(test, unix))]
mod tests {
    use super::*;
    use crate::{Counters, FrameDecoder, encode};
    use mavlink::MavHeader;
    use mavlink::dialects::common::{MANUAL_CONTROL_DATA, MavMessage};

    #[test]
    #[allow(clippy::unwrap_used)]
    fn frames_cut_by_the_line_decode_whole() {
        // A pseudo-terminal pair stands in for the cable.
        let (a, mut b) = serialport::TTYPort::pair().unwrap();
        let mut a: Box<dyn SerialPort> = Box::new(a);
        a.set_timeout(Duration::from_millis(50)).unwrap();
        let link = SerialLink::from_port(a).unwrap();
        let header = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        let mut bytes = Vec::new();
        for x in [100, 200, 300] {
            let m = MavMessage::MANUAL_CONTROL(MANUAL_CONTROL_DATA {
                target: 1,
                x,
                ..Default::default()
            });
            bytes.extend(encode(header, &m));
        }
        // Written in pieces that cut the frames.
        for piece in bytes.chunks(7) {
            b.write_all(piece).unwrap();
        }
        b.flush().unwrap();
        let mut decoder = FrameDecoder::new();
        let mut counters = Counters::default();
        let mut frames = Vec::new();
        let mut buf = [0u8; 256];
        for _ in 0..50 {
            if let Some(n) = link.recv(&mut buf).unwrap() {
                frames.extend(decoder.decode_stream(&buf[..n], &mut counters));
            }
            if frames.len() == 3 {
                break;
            }
        }
        assert_eq!(frames.len(), 3, "{counters:?}");
        assert_eq!(
            counters,
            Counters {
                frames: 3,
                ..Counters::default()
            }
        );
        // And back.
        assert!(link.send(b"hello").unwrap());
        let mut got = [0u8; 5];
        b.set_timeout(Duration::from_millis(500)).unwrap();
        b.read_exact(&mut got).unwrap();
        assert_eq!(&got, b"hello");
    }
}
