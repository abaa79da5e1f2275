//! Input mutations in the style of AFL's "havoc" stage: a few stacked random edits of one corpus
//! input — bit flips, byte and word overwrites with boundary values, copied, inserted, deleted
//! and duplicated ranges, splices with another input, dictionary tokens, and decimal numbers in
//! text rewritten to boundary values (JSON headers, config files, constructor strings).

/// xorshift64*: small, fast and seedable, so every run can be repeated from its seed.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        // splitmix64 of the seed: any seed, 0 included, gives a good start
        let mut z = seed.wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        Self((z ^ (z >> 31)) | 1)
    }

    pub fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    /// Uniform in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next() >> 11) % n.max(1) as u64) as usize
    }

    pub fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }
}

const INTERESTING_8: [u8; 9] = [0, 1, 0x7f, 0x80, 0xff, 16, 32, 64, 100];
const INTERESTING_32: [u32; 12] =
    [0, 1, 0x7fff_ffff, 0x8000_0000, 0xffff_ffff, 0xffff, 0x1_0000, 1024, 4096, 65_535 * 3, 0x4000_0000, 0x0800_0000];
const NUMBERS: [&str; 14] = [
    "0",
    "-1",
    "1",
    "2",
    "65536",
    "4294967296",
    "9223372036854775807",
    "18446744073709551616",
    "1e308",
    "-0",
    "NaN",
    "Infinity",
    "99999999999999999999999",
    "3",
];

/// A mutated copy of `input` (`other` is a second corpus input to splice from), at most
/// `max_len` bytes.
pub fn mutate(rng: &mut Rng, input: &[u8], other: &[u8], dict: &[Vec<u8>], max_len: usize) -> Vec<u8> {
    let mut out = input.to_vec();
    let edits = 1 << rng.below(4);
    for _ in 0..edits {
        edit(rng, &mut out, other, dict);
    }
    out.truncate(max_len);
    out
}

fn edit(rng: &mut Rng, b: &mut Vec<u8>, other: &[u8], dict: &[Vec<u8>]) {
    let len = b.len();
    match rng.below(14) {
        0 if len > 0 => {
            let i = rng.below(len);
            b[i] ^= 1 << rng.below(8);
        }
        1 if len > 0 => {
            let i = rng.below(len);
            b[i] = INTERESTING_8[rng.below(INTERESTING_8.len())];
        }
        2 if len > 0 => {
            let i = rng.below(len);
            b[i] = b[i].wrapping_add(rng.below(35) as u8).wrapping_sub(17);
        }
        3 if len >= 4 => {
            let i = rng.below(len - 3);
            let v = INTERESTING_32[rng.below(INTERESTING_32.len())];
            let bytes = if rng.chance(2) { v.to_le_bytes() } else { v.to_be_bytes() };
            b[i..i + 4].copy_from_slice(&bytes);
        }
        4 if len >= 8 => {
            let i = rng.below(len - 7);
            let v: u64 = [0, u64::MAX, i64::MAX as u64, 1 << 40, 1 << 62][rng.below(5)];
            b[i..i + 8].copy_from_slice(&v.to_le_bytes());
        }
        5 if len > 1 => {
            // delete a range
            let start = rng.below(len);
            let n = 1 + rng.below((len - start).min(64));
            b.drain(start..start + n);
        }
        6 if len > 1 => {
            // duplicate a range in place
            let start = rng.below(len);
            let n = 1 + rng.below((len - start).min(64));
            let chunk: Vec<u8> = b[start..start + n].to_vec();
            let at = rng.below(len + 1);
            b.splice(at..at, chunk);
        }
        7 if len > 1 => {
            // overwrite with a range from elsewhere in the input
            let (from, to) = (rng.below(len), rng.below(len));
            let n = 1 + rng.below((len - from.max(to)).min(32));
            let chunk: Vec<u8> = b[from..from + n].to_vec();
            b[to..to + n].copy_from_slice(&chunk);
        }
        8 => {
            // insert random or repeated bytes
            let n = 1 + rng.below(16);
            let at = rng.below(len + 1);
            let fill = rng.next() as u8;
            let bytes: Vec<u8> = (0..n).map(|_| if rng.chance(2) { fill } else { rng.next() as u8 }).collect();
            b.splice(at..at, bytes);
        }
        9 if !other.is_empty() => {
            // splice: our head, the other input's tail
            let cut = rng.below(len + 1);
            let from = rng.below(other.len());
            b.truncate(cut);
            b.extend_from_slice(&other[from..]);
        }
        10 if !dict.is_empty() => {
            let token = &dict[rng.below(dict.len())];
            let at = rng.below(len + 1);
            if rng.chance(2) || at + token.len() > len {
                b.splice(at..at, token.iter().copied());
            } else {
                b[at..at + token.len()].copy_from_slice(token);
            }
        }
        11 => number(rng, b),
        12 if len > 0 => {
            b.truncate(rng.below(len));
        }
        _ if len > 0 => {
            let i = rng.below(len);
            b[i] = rng.next() as u8;
        }
        _ => b.push(rng.next() as u8),
    }
}

/// Replace one run of ASCII digits (with its sign) by a boundary number.
fn number(rng: &mut Rng, b: &mut Vec<u8>) {
    let runs: Vec<usize> =
        (0..b.len()).filter(|&i| b[i].is_ascii_digit() && (i == 0 || !b[i - 1].is_ascii_digit())).collect();
    if runs.is_empty() {
        return;
    }
    let mut start = runs[rng.below(runs.len())];
    let mut end = start;
    while end < b.len() && (b[end].is_ascii_digit() || b[end] == b'.' || b[end] == b'e') {
        end += 1;
    }
    if start > 0 && b[start - 1] == b'-' {
        start -= 1;
    }
    let with = NUMBERS[rng.below(NUMBERS.len())].as_bytes();
    b.splice(start..end, with.iter().copied());
}
