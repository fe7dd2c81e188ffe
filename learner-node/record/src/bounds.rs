//! The length fields inside MCAP records, checked before the mcap crate
//! reads them. mcap 0.26 (the newest release) reserves a string's or a
//! byte field's declared length before reading it, so a damaged file whose
//! Channel record claims a 4 GiB topic name makes `record check` (or a
//! resumed session) allocate 4 GiB; the fuzz target `record_check` found it.
//! This walks the records as the MCAP spec lays them out and finds the first
//! whose nested lengths do not fit inside it; the reader is then given only
//! the records before it.

const MAGIC_LEN: usize = 8;

/// Where the records that are safe to hand to the reader end, and why the
/// rest is not (`None`: the whole file is in bounds as far as it goes).
pub(super) fn safe_prefix(buf: &[u8]) -> (usize, Option<String>) {
    let mut at = MAGIC_LEN;
    let mut n = 0usize;
    while at < buf.len() {
        // A record: opcode u8, length u64, body. A truncated one is the
        // reader's to report (it reads no field of it).
        let Some(head) = buf.get(at..at + 9) else {
            break;
        };
        let opcode = head[0];
        let len = u64::from_le_bytes(head[1..9].try_into().unwrap());
        let start = at + 9;
        let body = usize::try_from(len)
            .ok()
            .and_then(|l| start.checked_add(l))
            .and_then(|end| buf.get(start..end));
        let Some(body) = body else {
            // The reader streams a chunk's records before the chunk is whole:
            // a chunk that runs past the end is not handed to it at all.
            if opcode == 0x06 {
                return (
                    at,
                    Some(format!(
                        "record {} (a chunk) at byte {at} claims {len} bytes, past the end of the file; the records before it are read",
                        n + 1
                    )),
                );
            }
            break;
        };
        let end = start + body.len();
        if let Err(why) = check_record(opcode, body, 0) {
            return (
                at,
                Some(format!(
                    "record {} (opcode 0x{opcode:02x}) at byte {at}: {why}; the records before it are read",
                    n + 1
                )),
            );
        }
        at = end;
        n += 1;
    }
    (buf.len(), None)
}

/// A record body, read field by field with every length checked.
struct Body<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Body<'a> {
    fn take(&mut self, n: u64, what: &str) -> Result<&'a [u8], String> {
        let left = self.b.len() - self.at;
        if n > left as u64 {
            return Err(format!(
                "its {what} claims {n} bytes, {left} are left in the record"
            ));
        }
        let s = &self.b[self.at..self.at + n as usize];
        self.at += n as usize;
        Ok(s)
    }
    fn fixed(&mut self, n: u64) -> Result<(), String> {
        self.take(n, "fixed fields").map(|_| ())
    }
    fn u32(&mut self, what: &str) -> Result<u64, String> {
        let b = self.take(4, what)?;
        Ok(u32::from_le_bytes(b.try_into().unwrap()) as u64)
    }
    fn u64(&mut self, what: &str) -> Result<u64, String> {
        let b = self.take(8, what)?;
        Ok(u64::from_le_bytes(b.try_into().unwrap()))
    }
    /// A string or byte field with a u32 length.
    fn bytes32(&mut self, what: &str) -> Result<&'a [u8], String> {
        let n = self.u32(what)?;
        self.take(n, what)
    }
    /// A map or array as mcap 0.26 reads it: a u32 byte length, then
    /// entries read while fewer than that many bytes were consumed, from the
    /// record itself. An entry may run past the declared length, and the
    /// fields after it are then read from where it ended, as mcap does.
    fn entries(
        &mut self,
        what: &str,
        mut entry: impl FnMut(&mut Self) -> Result<(), String>,
    ) -> Result<(), String> {
        let declared = self.u32(what)?;
        let start = self.at;
        while ((self.at - start) as u64) < declared {
            entry(self)?;
        }
        Ok(())
    }
    fn string_map(&mut self, what: &str) -> Result<(), String> {
        self.entries(what, |m| {
            m.bytes32(what)?;
            m.bytes32(what).map(|_| ())
        })
    }
    /// A map or array of fixed-size entries (`size` bytes each).
    fn fixed_entries(&mut self, what: &str, size: u64) -> Result<(), String> {
        self.entries(what, |m| m.take(size, what).map(|_| ()))
    }
}

/// Checks one record's nested lengths (chunks: their records too).
fn check_record(opcode: u8, body: &[u8], depth: u8) -> Result<(), String> {
    let mut r = Body { b: body, at: 0 };
    match opcode {
        // Header: profile, library.
        0x01 => {
            r.bytes32("profile")?;
            r.bytes32("library")?;
        }
        // Schema: id, name, encoding, data.
        0x03 => {
            r.fixed(2)?;
            r.bytes32("schema name")?;
            r.bytes32("schema encoding")?;
            r.bytes32("schema data")?;
        }
        // Channel: id, schema id, topic, message encoding, metadata.
        0x04 => {
            r.fixed(4)?;
            r.bytes32("topic")?;
            r.bytes32("message encoding")?;
            r.string_map("channel metadata")?;
        }
        // Message: channel, sequence, log and publish time, then data.
        0x05 => r.fixed(22)?,
        // Chunk: times, uncompressed size and crc, compression, records.
        0x06 => {
            r.fixed(16)?;
            let size = r.u64("uncompressed size")?;
            r.fixed(4)?;
            let compression = r.bytes32("compression")?;
            let n = r.u64("chunk records")?;
            let records = r.take(n, "chunk records")?;
            if !compression.is_empty() {
                return Err(format!(
                    "its chunk is compressed ({:?}); this reader reads uncompressed records only",
                    String::from_utf8_lossy(compression)
                ));
            }
            if size != n {
                return Err(format!(
                    "its uncompressed chunk claims {size} bytes and holds {n}"
                ));
            }
            if depth > 0 {
                return Err("a chunk inside a chunk".into());
            }
            let mut c = Body { b: records, at: 0 };
            while c.at < records.len() {
                let op = c.take(1, "chunked record")?[0];
                let len = c.u64("chunked record")?;
                let inner = c.take(len, "chunked record")?;
                check_record(op, inner, depth + 1)?;
            }
        }
        // Message index: channel, then (time, offset) pairs.
        0x07 => {
            r.fixed(2)?;
            r.fixed_entries("message index", 16)?;
        }
        // Chunk index: times, offsets, index offsets, compression, sizes.
        0x08 => {
            r.fixed(32)?;
            r.fixed_entries("message index offsets", 10)?;
            r.fixed(8)?;
            r.bytes32("compression")?;
            r.fixed(16)?;
        }
        // Attachment: times, name, media type, data, crc.
        0x09 => {
            r.fixed(16)?;
            r.bytes32("attachment name")?;
            r.bytes32("media type")?;
            let n = r.u64("attachment data")?;
            r.take(n, "attachment data")?;
            r.fixed(4)?;
        }
        // Attachment index: offsets, times, size, name, media type.
        0x0a => {
            r.fixed(40)?;
            r.bytes32("attachment name")?;
            r.bytes32("media type")?;
        }
        // Statistics: counts and times, then per-channel counts.
        0x0b => {
            r.fixed(42)?;
            r.fixed_entries("channel message counts", 10)?;
        }
        // Metadata: name, map.
        0x0c => {
            r.bytes32("metadata name")?;
            r.string_map("metadata")?;
        }
        // Metadata index: offset, length, name.
        0x0d => {
            r.fixed(16)?;
            r.bytes32("metadata name")?;
        }
        // Footer, summary offset, data end, and opcodes this version does not
        // know: fixed fields or skipped whole.
        _ => {}
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(opcode: u8, body: &[u8]) -> Vec<u8> {
        let mut v = vec![opcode];
        v.extend_from_slice(&(body.len() as u64).to_le_bytes());
        v.extend_from_slice(body);
        v
    }

    fn string(s: &str) -> Vec<u8> {
        let mut v = (s.len() as u32).to_le_bytes().to_vec();
        v.extend_from_slice(s.as_bytes());
        v
    }

    fn channel(topic_len: Option<u32>) -> Vec<u8> {
        let mut b = vec![1, 0, 0, 0];
        match topic_len {
            Some(n) => b.extend_from_slice(&n.to_le_bytes()),
            None => b.extend_from_slice(&string("/tf")[..4]),
        }
        b.extend_from_slice(b"/tf");
        b.extend_from_slice(&string("cdr"));
        b.extend_from_slice(&0u32.to_le_bytes());
        record(0x04, &b)
    }

    #[test]
    fn a_length_that_does_not_fit_its_record_ends_the_safe_prefix_there() {
        let mut file = b"\x89MCAP0\r\n".to_vec();
        file.extend(record(0x01, &[string("ros2"), string("prefview")].concat()));
        let good_end = file.len() + channel(None).len();
        file.extend(channel(None));
        assert_eq!(safe_prefix(&file), (file.len(), None));
        let bad_at = file.len();
        file.extend(channel(Some(u32::MAX)));
        file.extend(channel(None));
        let (end, why) = safe_prefix(&file);
        assert_eq!(end, bad_at);
        assert_eq!(end, good_end);
        let why = why.unwrap();
        assert!(
            why.contains("record 3 (opcode 0x04)") && why.contains("topic claims 4294967295 bytes"),
            "{why}"
        );
    }

    #[test]
    fn a_truncated_record_is_left_to_the_reader() {
        let mut file = b"\x89MCAP0\r\n".to_vec();
        let c = channel(None);
        file.extend_from_slice(&c[..c.len() - 2]);
        assert_eq!(safe_prefix(&file), (file.len(), None));
    }

    #[test]
    fn a_chunk_that_runs_past_the_end_is_not_read_at_all() {
        // What the fuzzer found: mcap reads a chunk's records as they stream
        // in, so a cut-off chunk's Channel claiming a huge topic was reserved.
        let mut file = b"\x89MCAP0\r\n".to_vec();
        file.extend(record(0x01, &[string("ros2"), string("prefview")].concat()));
        let at = file.len();
        file.push(0x06);
        file.extend_from_slice(&(u64::MAX / 4).to_le_bytes());
        file.extend(channel(Some(u32::MAX)));
        let (end, why) = safe_prefix(&file);
        assert_eq!(end, at);
        assert!(why.unwrap().contains("(a chunk) at byte"));
    }

    #[test]
    fn a_map_is_read_as_mcap_reads_it_past_its_declared_length() {
        // What the fuzzer found next: a chunk index whose offsets map claims
        // 1 byte; mcap reads one 10-byte entry, so the compression string
        // that follows starts 9 bytes later than the declared length says.
        let mut b = vec![0u8; 32];
        b.extend_from_slice(&1u32.to_le_bytes());
        b.extend_from_slice(&[0u8; 10]);
        b.extend_from_slice(&[0u8; 8]);
        b.extend_from_slice(&u32::MAX.to_le_bytes());
        b.extend_from_slice(&[0u8; 16]);
        let mut file = b"\x89MCAP0\r\n".to_vec();
        file.extend(record(0x08, &b));
        let (end, why) = safe_prefix(&file);
        assert_eq!(end, 8);
        assert!(why.unwrap().contains("compression claims 4294967295"));
    }

    #[test]
    fn chunked_records_are_checked_too() {
        let inner = channel(Some(1 << 30));
        let mut b = vec![0u8; 16];
        b.extend_from_slice(&(inner.len() as u64).to_le_bytes());
        b.extend_from_slice(&[0; 4]);
        b.extend_from_slice(&string(""));
        b.extend_from_slice(&(inner.len() as u64).to_le_bytes());
        b.extend_from_slice(&inner);
        let mut file = b"\x89MCAP0\r\n".to_vec();
        file.extend(record(0x06, &b));
        let (end, why) = safe_prefix(&file);
        assert_eq!(end, 8);
        assert!(why.unwrap().contains("topic claims"));
    }
}
