//! Seeded mutations of real files: the damage a disk, a transfer or a buggy
//! writer does (flipped bits, cut-off tails, lost or repeated blocks), and what
//! a fuzzer knows breaks parsers (boundary integers, huge length fields,
//! splices of two files, absurd numbers in text).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Integers that sit on a boundary, written little-endian over 1, 2, 4 or 8 bytes.
const INTERESTING: &[u64] = &[
    0,
    1,
    2,
    0x7f,
    0x80,
    0xff,
    0x7fff,
    0xffff,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
    0x1_0000_0000,
    1 << 40,
    i64::MAX as u64,
    u64::MAX,
];

/// Numbers that text formats (TOML, CSV, JSON) must refuse or handle.
const INTERESTING_TEXT: &[&str] = &[
    "0",
    "-1",
    "4294967295",
    "4294967296",
    "18446744073709551615",
    "99999999999999999999999",
    "1e308",
    "-1e309",
    "nan",
    "inf",
    "",
];

pub struct Mutator {
    rng: ChaCha8Rng,
}

impl Mutator {
    pub fn new(seed: u64) -> Self {
        Mutator {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// An index into a collection of `len` (> 0) items.
    pub fn pick(&mut self, len: usize) -> usize {
        self.rng.random_range(0..len)
    }

    /// `input` with one to eight stacked mutations, mostly few; `other` is a
    /// second file of the same kind to splice from.
    pub fn mutate(&mut self, input: &[u8], other: &[u8]) -> Vec<u8> {
        let mut data = input.to_vec();
        let count = 1 << self.rng.random_range(0..4u32);
        for _ in 0..self.rng.random_range(1..=count) {
            self.mutate_once(&mut data, other);
        }
        data
    }

    fn mutate_once(&mut self, data: &mut Vec<u8>, other: &[u8]) {
        if data.is_empty() {
            data.extend(self.random_bytes(1..16));
            return;
        }
        let len = data.len();
        match self.rng.random_range(0..11) {
            0 => {
                let at = self.pick(len);
                data[at] ^= 1 << self.rng.random_range(0..8);
            }
            1 => {
                let at = self.pick(len);
                let random = self.rng.random();
                data[at] = [0x00, 0xff, 0x7f, 0x80, random][self.pick(5)];
            }
            2 => self.overwrite_integer(data),
            3 => self.overwrite_length_field(data),
            4 => {
                let delta = self.rng.random_range(-16i64..=16);
                self.add_to_integer(data, delta);
            }
            5 => data.truncate(self.pick(len)),
            6 => {
                let range = self.range(len);
                data.drain(range);
            }
            7 => {
                let range = self.range(len);
                let block = data[range].to_vec();
                let at = self.pick(len + 1);
                data.splice(at..at, block);
            }
            8 => {
                let at = self.pick(len + 1);
                let bytes = self.random_bytes(1..64);
                data.splice(at..at, bytes);
            }
            9 if !other.is_empty() => {
                // Keep a head of this file, then a tail of the other.
                let cut = self.pick(len);
                let from = self.pick(other.len());
                data.truncate(cut);
                data.extend_from_slice(&other[from..]);
            }
            _ => self.replace_number_text(data),
        }
    }

    fn random_bytes(&mut self, count: std::ops::Range<usize>) -> Vec<u8> {
        let n = self.rng.random_range(count);
        (0..n).map(|_| self.rng.random()).collect()
    }

    /// A block of at most a quarter of the data, mostly short.
    fn range(&mut self, len: usize) -> std::ops::Range<usize> {
        let most = (len / 4).max(1);
        let longest = if self.rng.random_bool(0.7) {
            most.min(16)
        } else {
            most
        };
        let size = 1 + self.pick(longest);
        let start = self.pick(len);
        start..(start + size).min(len)
    }

    fn width(&mut self) -> usize {
        [1, 2, 4, 8][self.pick(4)]
    }

    fn overwrite_integer(&mut self, data: &mut [u8]) {
        let width = self.width().min(data.len());
        let value = INTERESTING[self.pick(INTERESTING.len())];
        let at = self.pick(data.len() - width + 1);
        data[at..at + width].copy_from_slice(&value.to_le_bytes()[..width]);
    }

    /// Finds a 4- or 8-byte little-endian integer that could be a length
    /// (non-zero, at most the file size) and makes it huge or off by a little.
    fn overwrite_length_field(&mut self, data: &mut [u8]) {
        let width = [4, 8][self.pick(2)];
        if data.len() < width {
            return;
        }
        for _ in 0..64 {
            let at = self.pick(data.len() - width + 1);
            let mut bytes = [0u8; 8];
            bytes[..width].copy_from_slice(&data[at..at + width]);
            let value = u64::from_le_bytes(bytes);
            if value == 0 || value > data.len() as u64 {
                continue;
            }
            let huge = match width {
                4 => [u32::MAX as u64, 0x7fff_ffff, value + 1, value * 1000][self.pick(4)],
                _ => [u64::MAX, 1 << 40, value + 1, value << 32][self.pick(4)],
            };
            data[at..at + width].copy_from_slice(&huge.to_le_bytes()[..width]);
            return;
        }
    }

    fn add_to_integer(&mut self, data: &mut [u8], delta: i64) {
        let width = self.width().min(data.len());
        let at = self.pick(data.len() - width + 1);
        let mut bytes = [0u8; 8];
        bytes[..width].copy_from_slice(&data[at..at + width]);
        let value = u64::from_le_bytes(bytes).wrapping_add(delta as u64);
        data[at..at + width].copy_from_slice(&value.to_le_bytes()[..width]);
    }

    /// Replaces a run of ASCII digits (if the data has one near a random
    /// place) with a boundary number.
    fn replace_number_text(&mut self, data: &mut Vec<u8>) {
        let start = self.pick(data.len());
        let Some(first) = data[start..].iter().position(u8::is_ascii_digit) else {
            return;
        };
        let first = start + first;
        let end = data[first..]
            .iter()
            .position(|b| !b.is_ascii_digit())
            .map_or(data.len(), |n| first + n);
        let text = INTERESTING_TEXT[self.pick(INTERESTING_TEXT.len())];
        data.splice(first..end, text.bytes());
    }
}
