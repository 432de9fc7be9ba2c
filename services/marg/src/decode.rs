//! The parser a device's options call for, behind one interface.

use trackbus_support::lab::marg::{Format, MargOptions, Transport};

use crate::binary::{self, BinaryParser};
use crate::reading::{ParseCounters, Record};
use crate::report::ReportDecoder;
use crate::text::TextParser;

/// Text lines, binary frames or HID reports.
#[derive(Debug, Clone)]
pub enum Decoder {
    /// The text line protocol.
    Text(TextParser),
    /// The binary framed protocol.
    Binary(BinaryParser),
    /// HID reports with a configured layout.
    Report(Box<ReportDecoder>),
}

impl Decoder {
    /// The decoder for `o` (validated options).
    pub fn for_options(o: &MargOptions) -> Self {
        match (o.transport, &o.hid) {
            (Transport::Hid, Some(h)) => Self::Report(Box::new(ReportDecoder::new(h))),
            _ => match o.format {
                Format::Text => Self::Text(TextParser::new(&o.line_tag, o.require_checksum)),
                Format::Binary => Self::Binary(BinaryParser::new()),
            },
        }
    }

    /// Parses bytes (a chunk of the stream, or one HID report).
    #[inline]
    pub fn feed(&mut self, bytes: &[u8], out: &mut impl FnMut(Record)) {
        match self {
            Self::Text(p) => p.feed(bytes, out),
            Self::Binary(p) => p.feed(bytes, out),
            Self::Report(p) => p.feed(bytes, out),
        }
    }

    /// Forgets partial input (the device was reopened).
    pub fn clear(&mut self) {
        match self {
            Self::Text(p) => p.clear(),
            Self::Binary(p) => p.clear(),
            Self::Report(_) => {}
        }
    }

    /// Counters so far.
    pub fn counters(&self) -> ParseCounters {
        match self {
            Self::Text(p) => p.counters(),
            Self::Binary(p) => p.counters(),
            Self::Report(p) => p.counters(),
        }
    }

    /// Width of the device's timestamp counter, bits, when the format
    /// fixes it (binary frames, an unscaled HID time field).
    pub fn time_bits(&self) -> Option<u8> {
        match self {
            Self::Text(_) => None,
            Self::Binary(_) => Some(binary::TIME_BITS),
            Self::Report(p) => p.time_bits(),
        }
    }

    /// The format's name, for messages.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Text(_) => "text lines",
            Self::Binary(_) => "binary frames",
            Self::Report(_) => "HID reports",
        }
    }
}
