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
            op::HEADER | op::MESSAGE_INDEX | op::CHUNK_INDEX | op::ATTACHMENT_INDEX => {}
            _ => {
                let record = parse(opcode, body, record_offset)?;
                visit(Item { record })?;
            }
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

fn parse(opcode: u8, body: &[u8], offset: u64) -> Result<Record<'_>, Corruption> {
    mcap::parse_record(opcode, body).map_err(|error| Corruption {
        offset,
        reason: format!("record with opcode 0x{opcode:02x} does not parse: {error}"),
    })
}

fn decompress_chunk<'a>(
    header: &mcap::records::ChunkHeader,
    data: &'a [u8],
    offset: u64,
) -> Result<Cow<'a, [u8]>, Corruption> {
    let records: Cow<'a, [u8]> = match header.compression.as_str() {
        "" => Cow::Borrowed(data),
        "zstd" => {
            let capacity = usize::try_from(header.uncompressed_size).unwrap_or(0);
            Cow::Owned(
                zstd::bulk::decompress(data, capacity).map_err(|error| Corruption {
                    offset,
                    reason: format!("zstd chunk does not decompress: {error}"),
                })?,
            )
        }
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
        visit(Item {
            record: parse(opcode, body, chunk_offset)?,
        })?;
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

    #[test]
    fn a_file_that_is_not_mcap_is_corruption_at_zero() {
        let (end, _) = message_sequences(b"PAR1 this is not mcap at all");
        assert_eq!(end.expect_err("corruption").offset, 0);
    }
}
