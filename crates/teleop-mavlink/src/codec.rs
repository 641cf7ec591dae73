//! MAVLink frames from bytes and back: a decoder that counts what it cannot use (bad CRCs,
//! unknown messages, malformed frames) instead of failing, and the encoder of our messages.

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};

/// MAVLink 2's start byte.
const STX_V2: u8 = 0xFD;
/// MAVLink 1's start byte.
const STX_V1: u8 = 0xFE;
/// Incompatibility flag of a signed MAVLink 2 frame (13 bytes of signature follow the CRC).
const IFLAG_SIGNED: u8 = 0x01;

/// What the decoder and the bridge did with the traffic they received. Every frame lands in
/// exactly one of `frames`, `bad_crc`, `unknown_message` or `malformed`; the bridge sorts the
/// decoded `frames` further.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    /// Frames with a valid CRC that decoded into a common-dialect message.
    pub frames: u64,
    /// Frames whose CRC did not match (dropped).
    pub bad_crc: u64,
    /// Frames of a message id the common dialect does not know (dropped; their CRC cannot be
    /// checked without the message's definition).
    pub unknown_message: u64,
    /// Runs of bytes that were no frame (garbage between frames, a frame cut short at the
    /// end of a datagram, a payload that did not decode).
    pub malformed: u64,
    /// Decoded messages from a system or component the bridge does not listen to (another
    /// vehicle, another ground station), or addressed to another system (dropped).
    pub other_system: u64,
    /// Decoded messages the bridge has no use for (dropped).
    pub unused: u64,
    /// Messages the bridge used (heartbeats, state, sticks, setpoints).
    pub used: u64,
}

/// One decoded frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Its header (system, component, sequence).
    pub header: MavHeader,
    /// Its message.
    pub message: MavMessage,
}

/// Decodes a byte stream (a serial line) or a sequence of datagrams (UDP) into frames.
#[derive(Debug, Default)]
pub struct FrameDecoder {
    buffer: Vec<u8>,
    /// Inside a run of garbage bytes (counted once when it begins).
    in_garbage: bool,
}

impl FrameDecoder {
    /// An empty decoder.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Decodes one UDP datagram: every whole frame in it; what is left at its end is
    /// malformed (a datagram carries whole frames).
    pub fn decode_datagram(&mut self, datagram: &[u8], counters: &mut Counters) -> Vec<Frame> {
        self.buffer.clear();
        self.in_garbage = false;
        let frames = self.decode_stream(datagram, counters);
        if !self.buffer.is_empty() {
            if !self.in_garbage {
                counters.malformed += 1;
            }
            self.buffer.clear();
        }
        self.in_garbage = false;
        frames
    }

    /// Decodes the next bytes of a stream: every frame completed by them (a frame cut at the
    /// end waits for the rest).
    pub fn decode_stream(&mut self, bytes: &[u8], counters: &mut Counters) -> Vec<Frame> {
        self.buffer.extend_from_slice(bytes);
        let mut frames = Vec::new();
        let mut start = 0;
        while start < self.buffer.len() {
            let rest = &self.buffer[start..];
            match parse_frame(rest) {
                Parsed::Incomplete => break,
                Parsed::Garbage => {
                    if !self.in_garbage {
                        counters.malformed += 1;
                        self.in_garbage = true;
                    }
                    start += 1;
                }
                Parsed::BadCrc(len) => {
                    counters.bad_crc += 1;
                    self.in_garbage = false;
                    // The frame's length is taken as read (a false start byte in garbage may
                    // hide a good frame behind it: it is lost, never misread).
                    start += len;
                }
                Parsed::Unknown(len) => {
                    counters.unknown_message += 1;
                    self.in_garbage = false;
                    start += len;
                }
                Parsed::Undecodable(len) => {
                    counters.malformed += 1;
                    self.in_garbage = false;
                    start += len;
                }
                Parsed::Frame(frame, len) => {
                    counters.frames += 1;
                    self.in_garbage = false;
                    frames.push(*frame);
                    start += len;
                }
            }
        }
        self.buffer.drain(..start);
        frames
    }
}

enum Parsed {
    /// More bytes are needed.
    Incomplete,
    /// The first byte starts no frame.
    Garbage,
    /// A frame (this many bytes) of a known message whose CRC is wrong.
    BadCrc(usize),
    /// A frame (this many bytes) of a message id the dialect does not know.
    Unknown(usize),
    /// A frame (this many bytes) with a valid CRC whose payload did not decode.
    Undecodable(usize),
    /// A frame of this many bytes.
    Frame(Box<Frame>, usize),
}

fn parse_frame(bytes: &[u8]) -> Parsed {
    let Some(&stx) = bytes.first() else {
        return Parsed::Incomplete;
    };
    let (version, header_len) = match stx {
        STX_V2 => (MavlinkVersion::V2, 10),
        STX_V1 => (MavlinkVersion::V1, 6),
        _ => return Parsed::Garbage,
    };
    if bytes.len() < header_len {
        return Parsed::Incomplete;
    }
    let payload_len = usize::from(bytes[1]);
    let (sequence, system_id, component_id, message_id, signature_len) = match version {
        MavlinkVersion::V2 => {
            let signed = bytes[2] & IFLAG_SIGNED != 0;
            if bytes[2] & !IFLAG_SIGNED != 0 {
                // An incompatibility flag we do not understand: not a frame we may read.
                return Parsed::Garbage;
            }
            let id = u32::from(bytes[7]) | u32::from(bytes[8]) << 8 | u32::from(bytes[9]) << 16;
            (
                bytes[4],
                bytes[5],
                bytes[6],
                id,
                if signed { 13 } else { 0 },
            )
        }
        MavlinkVersion::V1 => (bytes[2], bytes[3], bytes[4], u32::from(bytes[5]), 0),
    };
    let crc_end = header_len + payload_len;
    let total = crc_end + 2 + signature_len;
    if bytes.len() < total {
        return Parsed::Incomplete;
    }
    let payload = &bytes[header_len..crc_end];
    let message = match MavMessage::parse(version, message_id, payload) {
        Ok(m) => m,
        Err(mavlink::error::ParserError::UnknownMessage { .. }) => return Parsed::Unknown(total),
        Err(_) => {
            // Check the CRC first: a corrupted frame is a bad CRC, not a malformed payload.
            return if crc_matches(bytes, crc_end, message_id) {
                Parsed::Undecodable(total)
            } else {
                Parsed::BadCrc(total)
            };
        }
    };
    if !crc_matches(bytes, crc_end, message_id) {
        return Parsed::BadCrc(total);
    }
    Parsed::Frame(
        Box::new(Frame {
            header: MavHeader {
                system_id: u32::from(system_id),
                component_id,
                sequence,
            },
            message,
        }),
        total,
    )
}

fn crc_matches(bytes: &[u8], crc_end: usize, message_id: u32) -> bool {
    let crc = mavlink::calculate_crc(&bytes[1..crc_end], MavMessage::extra_crc(message_id));
    crc == u16::from_le_bytes([bytes[crc_end], bytes[crc_end + 1]])
}

/// One message as an unsigned MAVLink 2 frame.
#[must_use]
pub fn encode(header: MavHeader, message: &MavMessage) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message(header, message);
    raw.raw_bytes().to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{HEARTBEAT_DATA, MANUAL_CONTROL_DATA};

    fn header(seq: u8) -> MavHeader {
        MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: seq,
        }
    }

    fn sticks(x: i16) -> MavMessage {
        MavMessage::MANUAL_CONTROL(MANUAL_CONTROL_DATA {
            target: 1,
            x,
            ..Default::default()
        })
    }

    #[test]
    fn frames_round_trip_and_several_share_a_datagram() {
        let mut bytes = encode(header(1), &sticks(300));
        bytes.extend(encode(
            header(2),
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
        ));
        let mut counters = Counters::default();
        let frames = FrameDecoder::new().decode_datagram(&bytes, &mut counters);
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[0].header, header(1));
        assert_eq!(frames[0].message, sticks(300));
        assert_eq!(
            counters,
            Counters {
                frames: 2,
                ..Counters::default()
            }
        );
    }

    #[test]
    fn corruption_garbage_and_unknown_ids_are_counted_not_decoded() {
        let good = encode(header(1), &sticks(300));
        let mut counters = Counters::default();
        let mut decoder = FrameDecoder::new();
        // A flipped payload bit: bad CRC.
        let mut corrupt = good.clone();
        corrupt[12] ^= 0x40;
        assert!(decoder.decode_datagram(&corrupt, &mut counters).is_empty());
        assert_eq!(counters.bad_crc, 1);
        // Garbage, then a good frame, then half a frame.
        let mut mixed = vec![0x00, 0x13, 0x37, 0x42];
        mixed.extend(&good);
        mixed.extend(&good[..7]);
        let frames = decoder.decode_datagram(&mixed, &mut counters);
        assert_eq!(frames.len(), 1);
        assert_eq!(counters.malformed, 2, "{counters:?}");
        // A message id outside the common dialect (a valid-looking frame of id 0xABCDE).
        let mut unknown = good.clone();
        unknown[7] = 0xDE;
        unknown[8] = 0xBC;
        unknown[9] = 0x0A;
        assert!(decoder.decode_datagram(&unknown, &mut counters).is_empty());
        assert_eq!(counters.unknown_message, 1);
        assert_eq!(counters.frames, 1);
    }

    #[test]
    fn a_stream_cut_anywhere_decodes_the_same_frames() {
        let mut bytes = Vec::new();
        for k in 0..5 {
            bytes.extend(encode(header(k), &sticks(i16::from(k) * 100)));
        }
        for cut in 1..bytes.len() {
            let mut counters = Counters::default();
            let mut decoder = FrameDecoder::new();
            let mut frames = decoder.decode_stream(&bytes[..cut], &mut counters);
            frames.extend(decoder.decode_stream(&bytes[cut..], &mut counters));
            assert_eq!(frames.len(), 5, "cut at {cut}");
            assert_eq!(
                counters,
                Counters {
                    frames: 5,
                    ..Counters::default()
                }
            );
        }
    }

    #[test]
    fn random_bytes_never_panic() {
        // A fixed xorshift stream: arbitrary bytes, start bytes among them.
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut decoder = FrameDecoder::new();
        let mut counters = Counters::default();
        for _ in 0..2000 {
            let mut datagram = Vec::new();
            for _ in 0..(state % 300) {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let b = (state >> 24) as u8;
                datagram.push(if b.is_multiple_of(17) { STX_V2 } else { b });
            }
            let _ = decoder.decode_datagram(&datagram, &mut counters);
            let _ = decoder.decode_stream(&datagram, &mut counters);
        }
        assert!(counters.malformed > 0);
    }
}
