//! A record-by-record walk over one MCAP file that survives a cut-off end.
//!
//! The `mcap` crate parses the records; this walk adds what pvrkit needs on
//! top: the byte offset of every record (so damage can be reported where it
//! is), chunk CRC checks, and a clean stop at a truncated tail, yielding every
//! record of every complete chunk before it.

use std::borrow::Cow;

use mcap::records::{op, Record};

/// The eight bytes every MCAP file starts (and ends) with.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
/// Opcode (1 byte) + record length (8 bytes).
const RECORD_PREFIX: usize = 9;

/// One record of the data section (chunks opened).
pub(crate) struct Item<'a> {
    pub record: Record<'a>,
}

/// How a walk ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum End {
    /// Footer and closing magic present.
    Complete,
    /// The file stops before its footer; everything before `offset` was read.
    Truncated { offset: u64 },
}

/// Damage that makes a file unreadable from `offset` on although bytes follow.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Corruption {
    pub offset: u64,
    pub reason: String,
}

/// Walks `buf`, calling `visit` for every record in the data section (the
/// records inside chunks included, chunks themselves not). With
/// `open_chunks = false`, chunks are skipped unopened (for metadata-only reads).
pub(crate) fn walk<'a>(
    buf: &'a [u8],
    open_chunks: bool,
    visit: &mut dyn FnMut(Item<'_>) -> Result<(), Corruption>,
) -> Result<End, Corruption> {
    if buf.len() < MAGIC.len() {
        return Ok(End::Truncated { offset: 0 });
    }
    if &buf[..MAGIC.len()] != MAGIC {
        return Err(Corruption {
            offset: 0,
            reason: "does not start with the MCAP magic bytes".into(),
        });
    }
    let mut offset = MAGIC.len();
    let mut in_summary = false;
    loop {
        let Some((opcode, body)) = next_record(buf, offset) else {
            return Ok(End::Truncated {
                offset: offset as u64,
            });
        };
        let record_offset = offset as u64;
        offset += RECORD_PREFIX + body.len();
        match opcode {
            op::FOOTER => {
                return if buf.len() >= offset + MAGIC.len()
                    && &buf[offset..offset + MAGIC.len()] == MAGIC
                {
                    Ok(End::Complete)
                } else {
                    Ok(End::Truncated {
                        offset: offset as u64,
                    })
                };
            }
            // Everything after the data end record repeats what came before
            // (schemas, channels) or indexes it.
            op::DATA_END => in_summary = true,
            _ if in_summary => {}
            op::CHUNK if !open_chunks => {}
            op::CHUNK => {
                let record = parse(opcode, body, record_offset)?;
                let Record::Chunk { header, data } = record else {
                    unreachable!("parse_record returns a chunk for the chunk opcode")
                };
                let records = decompress_chunk(&header, &data, record_offset)?;
                walk_chunk(&records, record_offset, visit)?;
            }
            _ if is_read(opcode) => {
                let record = parse(opcode, body, record_offset)?;
                visit(Item { record })?;
            }
            // Headers, indexes, attachments, statistics, records of later
            // MCAP versions: nothing pvrkit reads, so not parsed.
            _ => {}
        }
    }
}

/// The opcode and body of the record at `offset`, or `None` if the file ends
/// before the record does.
fn next_record(buf: &[u8], offset: usize) -> Option<(u8, &[u8])> {
    let prefix = buf.get(offset..offset + RECORD_PREFIX)?;
    let length = u64::from_le_bytes(prefix[1..].try_into().ok()?);
    let start = offset + RECORD_PREFIX;
    let end = start.checked_add(usize::try_from(length).ok()?)?;
    Some((prefix[0], buf.get(start..end)?))
}

/// The records pvrkit reads from an episode file (chunks are opened apart).
fn is_read(opcode: u8) -> bool {
    matches!(
        opcode,
        op::SCHEMA | op::CHANNEL | op::MESSAGE | op::METADATA
    )
}

fn parse(opcode: u8, body: &[u8], offset: u64) -> Result<Record<'_>, Corruption> {
    let corruption = |reason: String| Corruption {
        offset,
        reason: format!("record with opcode 0x{opcode:02x} does not parse: {reason}"),
    };
    check_field_lengths(opcode, body).map_err(corruption)?;
    mcap::parse_record(opcode, body).map_err(|error| corruption(error.to_string()))
}

/// Checks that every length-prefixed field of a record fits in the record.
///
/// The `mcap` crate reserves as many bytes as a string's length prefix says
/// before it reads the string, so one damaged prefix would ask for up to
/// 4 GiB from a file of a few kilobytes. Layouts from the MCAP specification.
fn check_field_lengths(opcode: u8, body: &[u8]) -> Result<(), String> {
    let mut fields = Fields { body, at: 0 };
    match opcode {
        op::SCHEMA => {
            fields.skip(2, "id")?;
            fields.string("name")?;
            fields.string("encoding")?;
            fields.prefixed(4, "data")?;
        }
        op::CHANNEL => {
            fields.skip(4, "id and schema id")?;
            fields.string("topic")?;
            fields.string("message encoding")?;
            fields.string_map("metadata")?;
        }
        op::METADATA => {
            fields.string("name")?;
            fields.string_map("metadata")?;
        }
        op::CHUNK => {
            fields.skip(28, "times, size and CRC")?;
            fields.string("compression")?;
            fields.prefixed(8, "records")?;
        }
        _ => {}
    }
    Ok(())
}

/// A cursor over a record's body for [`check_field_lengths`].
struct Fields<'a> {
    body: &'a [u8],
    at: usize,
}

impl Fields<'_> {
    fn remaining(&self) -> usize {
        self.body.len() - self.at
    }

    fn skip(&mut self, bytes: usize, what: &str) -> Result<(), String> {
        if bytes > self.remaining() {
            return Err(format!("the record ends inside its {what}"));
        }
        self.at += bytes;
        Ok(())
    }

    /// A little-endian length of `width` bytes, then that many bytes.
    fn prefixed(&mut self, width: usize, what: &str) -> Result<(), String> {
        let prefix = self
            .body
            .get(self.at..self.at + width)
            .ok_or_else(|| format!("the record ends inside the length of its {what}"))?;
        let mut bytes = [0u8; 8];
        bytes[..width].copy_from_slice(prefix);
        let length = u64::from_le_bytes(bytes);
        self.at += width;
        if length > self.remaining() as u64 {
            return Err(format!(
                "its {what} claims {length} bytes, but only {} follow in the record",
                self.remaining()
            ));
        }
        self.at += length as usize;
        Ok(())
    }

    fn string(&mut self, what: &str) -> Result<(), String> {
        self.prefixed(4, what)
    }

    /// A map of strings: its length in bytes, then key and value strings.
    fn string_map(&mut self, what: &str) -> Result<(), String> {
        let start = self.at + 4;
        self.prefixed(4, what)?;
        let mut entries = Fields {
            body: &self.body[..self.at],
            at: start,
        };
        while entries.remaining() > 0 {
            entries.string(&format!("{what} key"))?;
            entries.string(&format!("{what} value"))?;
        }
        Ok(())
    }
}

fn decompress_chunk<'a>(
    header: &mcap::records::ChunkHeader,
    data: &'a [u8],
    offset: u64,
) -> Result<Cow<'a, [u8]>, Corruption> {
    let records: Cow<'a, [u8]> = match header.compression.as_str() {
        "" => Cow::Borrowed(data),
        "zstd" => Cow::Owned(decompress_zstd(data, header.uncompressed_size, offset)?),
        other => {
            return Err(Corruption {
                offset,
                reason: format!(
                    "chunk compression '{other}' is not supported (pvrkit writes zstd)"
                ),
            })
        }
    };
    if records.len() as u64 != header.uncompressed_size {
        return Err(Corruption {
            offset,
            reason: format!(
                "chunk decompresses to {} bytes, its header says {}",
                records.len(),
                header.uncompressed_size
            ),
        });
    }
    // A CRC of zero means the writer did not compute one.
    if header.uncompressed_crc != 0 {
        let crc = crc32fast::hash(&records);
        if crc != header.uncompressed_crc {
            return Err(Corruption {
                offset,
                reason: format!(
                    "chunk CRC mismatch: computed {crc:08x}, stored {:08x}",
                    header.uncompressed_crc
                ),
            });
        }
    }
    Ok(records)
}

/// Decompresses a zstd chunk into at most `size + 1` bytes (one more than the
/// header says tells a wrong header). The buffer grows with what the data
/// holds, not with the header, whose size field may be damaged.
fn decompress_zstd(data: &[u8], size: u64, offset: u64) -> Result<Vec<u8>, Corruption> {
    use std::io::Read;
    let failed = |error: std::io::Error| Corruption {
        offset,
        reason: format!("zstd chunk does not decompress: {error}"),
    };
    let decoder = zstd::stream::read::Decoder::with_buffer(data).map_err(failed)?;
    let mut records = Vec::new();
    decoder
        .take(size.saturating_add(1))
        .read_to_end(&mut records)
        .map_err(failed)?;
    Ok(records)
}

fn walk_chunk(
    records: &[u8],
    chunk_offset: u64,
    visit: &mut dyn FnMut(Item<'_>) -> Result<(), Corruption>,
) -> Result<(), Corruption> {
    let mut offset = 0;
    while offset < records.len() {
        let Some((opcode, body)) = next_record(records, offset) else {
            return Err(Corruption {
                offset: chunk_offset,
                reason: format!("chunk content ends inside a record at chunk byte {offset}"),
            });
        };
        offset += RECORD_PREFIX + body.len();
        if is_read(opcode) {
            visit(Item {
                record: parse(opcode, body, chunk_offset)?,
            })?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    /// A small MCAP file written by the `mcap` crate's writer: 3 chunks of
    /// `per_chunk` messages each, plus one metadata record.
    fn sample_file(per_chunk: u64) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        {
            let mut writer = mcap::WriteOptions::new()
                .compression(Some(mcap::Compression::Zstd))
                .chunk_size(None)
                .create(&mut out)
                .expect("writer");
            let channel = writer
                .add_channel(0, "/t", "raw", &BTreeMap::new())
                .expect("channel");
            writer
                .write_metadata(&mcap::records::Metadata {
                    name: "m".into(),
                    metadata: BTreeMap::from([("k".into(), "v".into())]),
                })
                .expect("metadata");
            for chunk in 0..3 {
                for i in 0..per_chunk {
                    let n = chunk * per_chunk + i;
                    writer
                        .write_to_known_channel(
                            &mcap::records::MessageHeader {
                                channel_id: channel,
                                sequence: n as u32,
                                log_time: n,
                                publish_time: n,
                            },
                            &[n as u8; 100],
                        )
                        .expect("message");
                }
                writer.flush().expect("flush");
            }
            writer.finish().expect("finish");
        }
        out.into_inner()
    }

    fn message_sequences(buf: &[u8]) -> (Result<End, Corruption>, Vec<u32>) {
        let mut sequences = Vec::new();
        let end = walk(buf, true, &mut |item| {
            if let Record::Message { header, .. } = item.record {
                sequences.push(header.sequence);
            }
            Ok(())
        });
        (end, sequences)
    }

    #[test]
    fn a_complete_file_yields_every_message() {
        let (end, sequences) = message_sequences(&sample_file(4));
        assert_eq!(end, Ok(End::Complete));
        assert_eq!(sequences, (0..12).collect::<Vec<_>>());
    }

    #[test]
    fn a_file_cut_inside_the_last_chunk_yields_the_complete_chunks() {
        let file = sample_file(4);
        // Cut a few bytes into the last chunk.
        let mut chunk_offsets = Vec::new();
        let mut offset = MAGIC.len();
        while let Some((opcode, body)) = next_record(&file, offset) {
            if opcode == op::CHUNK {
                chunk_offsets.push(offset);
            }
            offset += RECORD_PREFIX + body.len();
        }
        // The writer puts the channel in a chunk of its own before the metadata.
        let last = *chunk_offsets.last().expect("chunks");
        let (end, sequences) = message_sequences(&file[..last + 20]);
        assert_eq!(
            end,
            Ok(End::Truncated {
                offset: last as u64
            })
        );
        assert_eq!(sequences, (0..8).collect::<Vec<_>>());
    }

    #[test]
    fn a_flipped_byte_inside_a_chunk_is_corruption_at_that_chunk() {
        let mut file = sample_file(4);
        let first_chunk = {
            let mut offset = MAGIC.len();
            loop {
                let (opcode, body) = next_record(&file, offset).expect("record");
                if opcode == op::CHUNK {
                    break offset;
                }
                offset += RECORD_PREFIX + body.len();
            }
        };
        // The compressed payload sits at the end of the chunk record.
        let (_, body) = next_record(&file, first_chunk).expect("chunk");
        let payload_end = first_chunk + RECORD_PREFIX + body.len();
        file[payload_end - 5] ^= 0xff;
        let (end, _) = message_sequences(&file);
        let corruption = end.expect_err("corruption");
        assert_eq!(corruption.offset, first_chunk as u64);
    }

    /// The offset of the first record with `opcode`.
    fn first_record(file: &[u8], opcode: u8) -> usize {
        let mut offset = MAGIC.len();
        loop {
            let (found, body) = next_record(file, offset).expect("record");
            if found == opcode {
                return offset;
            }
            offset += RECORD_PREFIX + body.len();
        }
    }

    #[test]
    fn a_string_length_beyond_its_record_is_corruption_at_that_record() {
        let mut file = sample_file(4);
        let metadata = first_record(&file, op::METADATA);
        // The metadata name's u32 length follows the record prefix.
        let length = metadata + RECORD_PREFIX;
        file[length..length + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        let (end, _) = message_sequences(&file);
        let corruption = end.expect_err("corruption");
        assert_eq!(corruption.offset, metadata as u64);
        assert!(
            corruption
                .reason
                .contains("its name claims 4294967295 bytes"),
            "{}",
            corruption.reason
        );
    }

    #[test]
    fn a_chunk_header_claiming_a_huge_size_is_corruption_not_an_allocation() {
        let mut file = sample_file(4);
        let chunk = first_record(&file, op::CHUNK);
        // uncompressed_size follows the two u64 message times.
        let size = chunk + RECORD_PREFIX + 16;
        file[size..size + 8].copy_from_slice(&(1u64 << 40).to_le_bytes());
        let (end, _) = message_sequences(&file);
        let corruption = end.expect_err("corruption");
        assert_eq!(corruption.offset, chunk as u64);
        assert!(
            corruption.reason.contains("its header says 1099511627776"),
            "{}",
            corruption.reason
        );
    }

    #[test]
    fn a_file_that_is_not_mcap_is_corruption_at_zero() {
        let (end, _) = message_sequences(b"PAR1 this is not mcap at all");
        assert_eq!(end.expect_err("corruption").offset, 0);
    }
}
