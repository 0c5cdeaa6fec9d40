//! The fast path of a scan's JSON: the `layers` array (99 % of a locate
//! body's bytes, about 100 000 numbers) read in one pass by a parser made
//! for that shape, and everything else decoded by serde_json as before.
//!
//! How it stays the same contract:
//! - The parser finds the `layers` array by walking the document's object
//!   keys along a path (`scan`, `layers` for a locate request), skipping
//!   every other value by its brackets and strings.
//! - It reads the array only if it is exactly what [`LayerDto`] accepts:
//!   objects with `z_mm`, `angle_deg`, `distance_mm` and an optional
//!   `quality`, each once, numbers in JSON's grammar, `null` distances,
//!   integer qualities 0–65535, no escapes in keys. Anything else is a
//!   *bail*: `None`, and the caller decodes the whole body with serde_json,
//!   which then answers exactly as it always did (the same problem, the
//!   same pointer).
//! - The rest of the document, with the array replaced by `[]`, goes
//!   through the strict serde decode: unknown fields, duplicates, defaults,
//!   types and trailing characters are judged by the same code as before.
//!   A duplicate `layers` or `scan` key survives the splice and is refused
//!   there, which bails.
//!
//! Numbers: an integer becomes `u64`/`i64` then `f64` as serde_json does
//! (`-0` is `-0.0`). A decimal of at most 19 digits whose mantissa is at most
//! 2^53 and whose power of ten is within ±22 is one exact multiplication or
//! division (Clinger's fast path: correctly rounded, and what serde_json
//! computes too). Any other number is parsed by `f64::from_str`, which is
//! correctly rounded; serde_json's default parser is best-effort there (its
//! `float_roundtrip` feature is off), so such a number may differ from it
//! in the last bit. A number out of `f64`'s range bails (serde_json refuses
//! it).

use super::dto::LayerDto;

/// What [`find_layers`] found: the array's byte span and its layers.
pub struct Layers {
    pub span: std::ops::Range<usize>,
    pub layers: Vec<LayerDto>,
}

/// Finds and reads the `layers` array at `path` (object keys from the top),
/// or `None` (bail) when the document is not of the fast path's shape.
pub fn find_layers(bytes: &[u8], path: &[&[u8]]) -> Option<Layers> {
    let mut p = Parser { b: bytes, i: 0 };
    for key in path {
        p.find_key(key)?;
    }
    p.ws();
    let start = p.i;
    let layers = match split_point(bytes, start) {
        Some(split) => p.layers_split(split).or_else(|| {
            p.i = start;
            p.layers()
        })?,
        None => p.layers()?,
    };
    Some(Layers {
        span: start..p.i,
        layers,
    })
}

/// A `layers` array longer than this is read by two threads.
const SPLIT_BYTES: usize = 256 * 1024;

/// Where the second thread starts: the first `{` past the middle of the
/// bytes after `start` whose previous bytes (spacing aside) are `}` and `,`.
/// In an array the fast path takes, a `{` is only ever a layer's start
/// (keys are fixed names, values numbers, `null` or arrays); whether it
/// really is one is proved by the first thread ending exactly there.
fn split_point(b: &[u8], start: usize) -> Option<usize> {
    if b.len() - start < SPLIT_BYTES {
        return None;
    }
    let mid = start + (b.len() - start) / 2;
    let is_ws = |c: &u8| matches!(c, b' ' | b'\n' | b'\r' | b'\t');
    let mut i = mid;
    // a layer is a few KiB: no `{` within this many bytes, no split
    let end = b.len().min(mid + SPLIT_BYTES / 4);
    while i < end {
        if b[i] == b'{' {
            let mut before = b[start..i].iter().rev().filter(|c| !is_ws(c));
            if before.next() == Some(&b',') && before.next() == Some(&b'}') {
                return Some(i);
            }
        }
        i += 1;
    }
    None
}

/// The threads that read a long array's second half, one per core, made
/// on first use. A pool the system cannot give is `None`: the array is then
/// read by one thread (a bail of the split, not a panic).
fn tail_pool() -> Option<&'static rayon::ThreadPool> {
    static POOL: std::sync::OnceLock<Option<rayon::ThreadPool>> = std::sync::OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(std::thread::available_parallelism().map_or(2, |n| n.get()))
            .thread_name(|k| format!("portloc-json-{k}"))
            .build()
            .ok()
    })
    .as_ref()
}

/// `bytes` with `span` replaced by `[]`.
pub fn splice_empty(bytes: &[u8], span: std::ops::Range<usize>) -> Vec<u8> {
    let mut out = Vec::with_capacity(bytes.len() - span.len() + 2);
    out.extend_from_slice(&bytes[..span.start]);
    out.extend_from_slice(b"[]");
    out.extend_from_slice(&bytes[span.end..]);
    out
}

struct Parser<'a> {
    b: &'a [u8],
    i: usize,
}

/// 10^0 ..= 10^22, each exact in an `f64`.
const POW10: [f64; 23] = [
    1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15, 1e16,
    1e17, 1e18, 1e19, 1e20, 1e21, 1e22,
];

#[derive(Clone, Copy, PartialEq)]
enum Field {
    Z,
    Angle,
    Distance,
    Quality,
}

impl<'a> Parser<'a> {
    #[inline]
    fn ws(&mut self) {
        while let Some(b' ' | b'\n' | b'\r' | b'\t') = self.b.get(self.i) {
            self.i += 1;
        }
    }

    #[inline]
    fn peek(&mut self) -> Option<u8> {
        self.ws();
        self.b.get(self.i).copied()
    }

    #[inline]
    fn eat(&mut self, c: u8) -> Option<()> {
        (self.peek()? == c).then(|| self.i += 1)
    }

    /// A key without escapes; the opening quote is next.
    fn key(&mut self) -> Option<&'a [u8]> {
        self.eat(b'"')?;
        let start = self.i;
        loop {
            match *self.b.get(self.i)? {
                b'"' => break,
                b'\\' | 0..=0x1f => return None,
                _ => self.i += 1,
            }
        }
        let key = &self.b[start..self.i];
        self.i += 1;
        self.eat(b':')?;
        Some(key)
    }

    /// Enters the object that is next and walks its keys to `want`, skipping
    /// the other values; positioned at `want`'s value.
    fn find_key(&mut self, want: &[u8]) -> Option<()> {
        self.eat(b'{')?;
        loop {
            if self.key()? == want {
                return Some(());
            }
            self.skip_value()?;
            match self.peek()? {
                b',' => self.i += 1,
                _ => return None,
            }
        }
    }

    fn skip_string(&mut self) -> Option<()> {
        self.i += 1; // the opening quote
        loop {
            match *self.b.get(self.i)? {
                b'"' => {
                    self.i += 1;
                    return Some(());
                }
                b'\\' => self.i += 2,
                _ => self.i += 1,
            }
        }
    }

    /// Skips one value by its brackets and strings (serde_json judges it
    /// later, in the spliced document).
    fn skip_value(&mut self) -> Option<()> {
        match self.peek()? {
            b'"' => self.skip_string(),
            b'{' | b'[' => {
                let mut depth = 0usize;
                loop {
                    match *self.b.get(self.i)? {
                        b'"' => {
                            self.skip_string()?;
                            continue;
                        }
                        b'{' | b'[' => depth += 1,
                        b'}' | b']' => {
                            depth -= 1;
                            if depth == 0 {
                                self.i += 1;
                                return Some(());
                            }
                        }
                        _ => {}
                    }
                    self.i += 1;
                }
            }
            _ => {
                let start = self.i;
                while let Some(c) = self.b.get(self.i) {
                    if matches!(c, b',' | b'}' | b']' | b' ' | b'\n' | b'\r' | b'\t') {
                        break;
                    }
                    self.i += 1;
                }
                (self.i > start).then_some(())
            }
        }
    }

    fn layers(&mut self) -> Option<Vec<LayerDto>> {
        self.array(0, Self::layer)
    }

    /// After an item: `,` (true, another follows) or `close` (false),
    /// spacing aside.
    #[inline]
    fn more(&mut self, close: u8) -> Option<bool> {
        let c = match self.b.get(self.i) {
            Some(&c) if c == b',' || c == close => c,
            _ => self.peek()?,
        };
        self.i += 1;
        match c {
            b',' => Some(true),
            c if c == close => Some(false),
            _ => None,
        }
    }

    /// An array of what `item` reads.
    #[inline]
    fn array<T>(
        &mut self,
        cap: usize,
        mut item: impl FnMut(&mut Self) -> Option<T>,
    ) -> Option<Vec<T>> {
        self.eat(b'[')?;
        let mut out = Vec::with_capacity(cap);
        if self.peek()? == b']' {
            self.i += 1;
            return Some(out);
        }
        loop {
            out.push(item(self)?);
            if !self.more(b']')? {
                return Some(out);
            }
        }
    }

    /// [`Self::layers`] by two threads: this one from the array's start to
    /// `split`, which it must reach exactly after a layer and its comma,
    /// another from `split` to the array's end. `None` if either fails.
    fn layers_split(&mut self, split: usize) -> Option<Vec<LayerDto>> {
        let b = self.b;
        // the second half on a thread of a pool that stays: no thread is
        // made (and its stack mapped) per request
        let pool = tail_pool()?;
        let mut tail = None;
        let head = pool.in_place_scope(|sc| {
            let tail = &mut tail;
            sc.spawn(move |_| {
                let mut q = Parser { b, i: split };
                let mut out = Vec::new();
                *tail = loop {
                    let Some(layer) = q.layer() else {
                        break None;
                    };
                    out.push(layer);
                    match q.more(b']') {
                        Some(true) => {}
                        Some(false) => break Some((out, q.i)),
                        None => break None,
                    }
                };
            });
            self.eat(b'[')?;
            let mut out = Vec::new();
            loop {
                out.push(self.layer()?);
                self.eat(b',')?;
                self.ws();
                match self.i.cmp(&split) {
                    std::cmp::Ordering::Less => {}
                    std::cmp::Ordering::Equal => return Some(out),
                    std::cmp::Ordering::Greater => return None,
                }
            }
        });
        let (mut out, (rest, end)) = (head?, tail?);
        out.extend(rest);
        self.i = end;
        Some(out)
    }

    fn layer(&mut self) -> Option<LayerDto> {
        self.eat(b'{')?;
        let (mut z, mut angle, mut distance, mut quality) = (None, None, None, None);
        if self.peek()? == b'}' {
            return None; // required fields missing: serde's words
        }
        loop {
            let field = match self.key()? {
                b"z_mm" => Field::Z,
                b"angle_deg" => Field::Angle,
                b"distance_mm" => Field::Distance,
                b"quality" => Field::Quality,
                _ => return None,
            };
            let fresh = match field {
                Field::Z => {
                    self.ws();
                    z.replace(self.number()?).is_none()
                }
                Field::Angle => angle.replace(self.numbers(false)?).is_none(),
                Field::Distance => distance.replace(self.numbers(true)?).is_none(),
                Field::Quality => quality.replace(self.qualities()?).is_none(),
            };
            if !fresh {
                return None; // a duplicate field
            }
            if !self.more(b'}')? {
                break;
            }
        }
        Some(LayerDto {
            z_mm: z?,
            angle_deg: angle?,
            distance_mm: distance?,
            quality: quality.unwrap_or(None),
        })
    }

    /// An array of numbers; with `nullable`, `null` is 0 (no return).
    fn numbers(&mut self, nullable: bool) -> Option<Vec<f64>> {
        self.array(512, |p| {
            p.ws();
            if nullable && p.b.get(p.i) == Some(&b'n') {
                p.literal(b"null").map(|()| 0.0)
            } else {
                p.number()
            }
        })
    }

    /// `null` (no qualities) or an array of integers 0–65535.
    fn qualities(&mut self) -> Option<Option<Vec<u16>>> {
        if self.peek()? == b'n' {
            self.literal(b"null")?;
            return Some(None);
        }
        self.array(512, |p| {
            p.ws();
            p.quality()
        })
        .map(Some)
    }

    fn quality(&mut self) -> Option<u16> {
        let start = self.i;
        let mut v: u32 = 0;
        while let Some(c @ b'0'..=b'9') = self.b.get(self.i).copied() {
            v = v * 10 + (c - b'0') as u32;
            self.i += 1;
            if self.i - start > 5 || v > u16::MAX as u32 {
                return None;
            }
        }
        let digits = self.i - start;
        // JSON has no leading zeros; a fraction or exponent follows as a
        // byte the caller refuses
        if digits == 0 || (digits > 1 && self.b[start] == b'0') {
            return None;
        }
        Some(v as u16)
    }

    fn literal(&mut self, lit: &[u8]) -> Option<()> {
        let end = self.i + lit.len();
        (self.b.get(self.i..end)? == lit).then(|| self.i = end)
    }

    /// One number in JSON's grammar: `-?(0|[1-9][0-9]*)(.[0-9]+)?([eE][+-]?[0-9]+)?`.
    #[inline]
    fn number(&mut self) -> Option<f64> {
        if let Some(v) = self.short_decimal() {
            return Some(v);
        }
        self.any_number()
    }

    /// The sensor's usual number, `I.F` with 1–7 digits in each part, no
    /// sign and no exponent (`354.609375`, `1097.25`), from two eight-byte
    /// words and no loop; `None` (nothing read) for any other form, which
    /// [`Self::any_number`] then reads. The value is the one `any_number`
    /// gives: the same mantissa (at most 14 digits, below 2^53) and the same
    /// one division by a power of ten (at most 7).
    #[inline]
    fn short_decimal(&mut self) -> Option<f64> {
        let b = self.b;
        let i = self.i;
        let w = b.get(i..i + 16)?;
        let lo = u64::from_le_bytes(w[..8].try_into().expect("eight bytes"));
        let int_len = digit_run(lo);
        // 1-7 integer digits, no leading zero (a lone 0 is fine), then '.'
        if int_len == 0 || int_len == 8 || (int_len > 1 && w[0] == b'0') || w[int_len] != b'.' {
            return None;
        }
        let f = int_len + 1; // at most 8: the fraction's word is within the 16 bytes
        let hi = u64::from_le_bytes(w[f..f + 8].try_into().expect("eight bytes"));
        let frac_len = digit_run(hi);
        if frac_len == 0 || frac_len == 8 || matches!(w[f + frac_len], b'e' | b'E') {
            return None;
        }
        let int = eight_digits(top_digits(lo, int_len));
        let frac = eight_digits(top_digits(hi, frac_len));
        let m = int * POW10_U64[frac_len] + frac;
        self.i = i + f + frac_len;
        Some(m as f64 / POW10[frac_len])
    }

    /// [`Self::number`] of any form.
    fn any_number(&mut self) -> Option<f64> {
        let b = self.b;
        let start = self.i;
        let mut i = start;
        let neg = b.get(i) == Some(&b'-');
        i += neg as usize;
        // every digit into m (wrapping past 19 digits, when `f64::from_str`
        // takes over), counted in nd
        let mut m: u64 = 0;
        let int_start = i;
        i = digits(b, i, &mut m);
        let int_digits = i - int_start;
        if int_digits == 0 || (int_digits > 1 && b[int_start] == b'0') {
            return None; // no digit, or a leading zero
        }
        let mut nd = int_digits;
        let mut exp10: i64 = 0;
        let mut integer = true;
        if b.get(i) == Some(&b'.') {
            integer = false;
            i += 1;
            let frac = i;
            i = digits(b, i, &mut m);
            if i == frac {
                return None;
            }
            nd += i - frac;
            exp10 = -((i - frac) as i64);
        }
        if let Some(b'e' | b'E') = b.get(i) {
            integer = false;
            i += 1;
            let eneg = b.get(i) == Some(&b'-');
            if matches!(b.get(i), Some(b'-' | b'+')) {
                i += 1;
            }
            let first = i;
            let mut e: i64 = 0;
            while let Some(d) = b.get(i).map(|c| c.wrapping_sub(b'0')).filter(|d| *d < 10) {
                e = (e * 10 + d as i64).min(1_000_000);
                i += 1;
            }
            if i == first {
                return None;
            }
            exp10 += if eneg { -e } else { e };
        }
        self.i = i;
        let sign = |v: f64| if neg { -v } else { v };
        if nd <= 19 {
            if integer {
                // serde_json: u64 (or i64 when negative), then `as f64`
                return Some(sign(m as f64));
            }
            if m <= 1 << 53 && (-22..=22).contains(&exp10) {
                // exact operands, one correctly rounded operation; finite
                let v = m as f64;
                return Some(sign(if exp10 >= 0 {
                    v * POW10[exp10 as usize]
                } else {
                    v / POW10[(-exp10) as usize]
                }));
            }
        }
        let v: f64 = std::str::from_utf8(&b[start..i]).ok()?.parse().ok()?;
        v.is_finite().then_some(v)
    }
}

/// Reads the run of ASCII digits at `b[i..]` into `m` (`m * 10 + d` per
/// digit, wrapping: the caller counts the digits) and returns where it
/// ends. Eight bytes at a time where the buffer allows: which of them are
/// digits by a mask (no branch per digit, so no mispredicted loop exit),
/// their value by three multiplications. A byte after the run may carry
/// into the next one in the `+ 6`; only the run itself is read.
#[inline]
fn digits(b: &[u8], mut i: usize, m: &mut u64) -> usize {
    while let Some(w) = b.get(i..i + 8) {
        let v = u64::from_le_bytes(w.try_into().expect("eight bytes"));
        let n = digit_run(v);
        if n == 0 {
            return i;
        }
        *m = m
            .wrapping_mul(POW10_U64[n])
            .wrapping_add(eight_digits(top_digits(v, n)));
        i += n;
        if n < 8 {
            return i;
        }
    }
    while let Some(d) = b.get(i).map(|c| c.wrapping_sub(b'0')).filter(|d| *d < 10) {
        *m = m.wrapping_mul(10).wrapping_add(d as u64);
        i += 1;
    }
    i
}

/// 10^0 ..= 10^8.
const POW10_U64: [u64; 9] = [
    1,
    10,
    100,
    1_000,
    10_000,
    100_000,
    1_000_000,
    10_000_000,
    100_000_000,
];

/// How many of the eight bytes of `v` (the first in the lowest byte) are
/// ASCII digits before the first that is not, by a mask: no branch per byte.
#[inline]
fn digit_run(v: u64) -> usize {
    let hi = v & 0xF0F0_F0F0_F0F0_F0F0;
    let hi6 = (v.wrapping_add(0x0606_0606_0606_0606) & 0xF0F0_F0F0_F0F0_F0F0) >> 4;
    // a digit's byte is 0x33 here: 0x3_ and, 6 higher, still 0x3_
    ((hi | hi6) ^ 0x3333_3333_3333_3333).trailing_zeros() as usize / 8
}

/// The first `n` bytes of `v` (digits, `n` in 1..=8) moved to its top, and
/// '0's below them: eight digits of the same value for [`eight_digits`].
#[inline]
fn top_digits(v: u64, n: usize) -> u64 {
    const ZEROS: u64 = 0x3030_3030_3030_3030;
    if n == 8 {
        v
    } else {
        (v << (8 * (8 - n))) | (ZEROS >> (8 * n))
    }
}

/// The value of eight ASCII digits, the first in the lowest byte.
#[inline]
fn eight_digits(v: u64) -> u64 {
    const MASK: u64 = 0x0000_00FF_0000_00FF;
    const MUL1: u64 = 100 + (1_000_000 << 32);
    const MUL2: u64 = 1 + (10_000 << 32);
    let v = v.wrapping_sub(0x3030_3030_3030_3030);
    // pairs of digits, then fours, then all eight
    let v = v.wrapping_mul(10).wrapping_add(v >> 8);
    let v1 = (v & MASK).wrapping_mul(MUL1);
    let v2 = ((v >> 16) & MASK).wrapping_mul(MUL2);
    (v1.wrapping_add(v2) >> 32) as u32 as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn num(s: &str) -> Option<f64> {
        let mut p = Parser {
            b: s.as_bytes(),
            i: 0,
        };
        let v = p.number()?;
        (p.i == s.len()).then_some(v)
    }

    #[test]
    fn numbers_follow_json_grammar_and_round_correctly() {
        for (s, want) in [
            ("0", Some(0.0)),
            ("-0", Some(-0.0)),
            ("-0.0", Some(-0.0)),
            ("1.453125", Some(1.453125)),
            ("305", Some(305.0)),
            ("-12.25", Some(-12.25)),
            ("1e3", Some(1000.0)),
            ("1E+3", Some(1000.0)),
            ("2.5e-3", Some(0.0025)),
            ("0.1", Some(0.1)),
            ("123456789012345678901234", Some(1.2345678901234568e23)),
            ("0.30000000000000004", Some(0.30000000000000004)),
            ("1e-400", Some(0.0)),
            ("1e400", None),
            ("01", None),
            ("1.", None),
            (".5", None),
            ("+1", None),
            ("1e", None),
            ("-", None),
            ("NaN", None),
            ("inf", None),
        ] {
            let got = num(s);
            assert_eq!(
                got.map(f64::to_bits),
                want.map(f64::to_bits),
                "{s}: {got:?} against {want:?}"
            );
        }
    }

    #[test]
    fn every_number_is_correctly_rounded() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200_000 {
            let s = match rng.gen_range(0..5) {
                0 => format!("{}", rng.gen::<f64>() * 10f64.powi(rng.gen_range(-30..30))),
                1 => format!("{}", rng.gen_range(0..23040) as f64 / 64.0),
                2 => format!("{:.3}", rng.gen_range(-1e4..1e4)),
                3 => format!(
                    "{}e{}",
                    rng.gen_range(-99999..99999),
                    rng.gen_range(-30..30)
                ),
                _ => format!("{}", rng.gen_range(-1i64 << 60..1i64 << 60)),
            };
            let want: f64 = s.parse().unwrap();
            assert_eq!(num(&s).map(f64::to_bits), Some(want.to_bits()), "{s}");
        }
    }

    /// `short_decimal` takes only what `any_number` reads, to the same bits
    /// and the same end, over every length of both parts, leading zeros,
    /// an exponent or a sign after or before, and what follows.
    #[test]
    fn the_short_path_reads_what_the_long_one_does() {
        let mut taken = 0;
        for int_len in 1..=9usize {
            for frac_len in 0..=9usize {
                for lead in ["", "-", "0"] {
                    for tail in [
                        ",0000000000000000",
                        "]",
                        "e5,00000000000000",
                        "E-2]0000000000000",
                        "x",
                        "",
                        ".5,00000000000000",
                    ] {
                        let int: String = (0..int_len)
                            .map(|k| char::from(b'0' + ((k * 7 + 1) % 10) as u8))
                            .collect();
                        let frac: String = (0..frac_len)
                            .map(|k| char::from(b'0' + ((k * 3 + 9) % 10) as u8))
                            .collect();
                        let dot = if frac_len > 0 { "." } else { "" };
                        let text = format!("{lead}{int}{dot}{frac}{tail}");
                        let b = text.as_bytes();
                        let mut long = Parser { b, i: 0 };
                        let want = long.any_number();
                        let mut short = Parser { b, i: 0 };
                        match short.short_decimal() {
                            Some(v) => {
                                taken += 1;
                                assert_eq!(Some(v.to_bits()), want.map(f64::to_bits), "{text}");
                                assert_eq!(short.i, long.i, "{text}");
                            }
                            None => assert_eq!(short.i, 0, "{text}: read and refused"),
                        }
                    }
                }
            }
        }
        // taken: no sign or leading zero, 1-7 digits on each side (49), then
        // ",0…" or ".5,0…" (16 bytes to read, no exponent): 98; "]" or "x"
        // only after 7 and 7 digits (the 16 bytes reached): 2; and 1-7
        // integer digits with no fraction of their own before ".5,0…",
        // which is then the fraction: 7
        assert_eq!(taken, 107, "how many the short path took");
    }

    #[test]
    fn digit_runs_of_every_length_and_position() {
        for len in 1..=24usize {
            for tail in ["", ",", "]", "x1234567890"] {
                let run: String = (0..len)
                    .map(|k| char::from(b'0' + ((k * 7 + 3) % 10) as u8))
                    .collect();
                let text = format!("{run}{tail}");
                let mut m = 0u64;
                let end = digits(text.as_bytes(), 0, &mut m);
                assert_eq!(end, len, "{text}");
                let want = run.bytes().fold(0u64, |a, c| {
                    a.wrapping_mul(10).wrapping_add((c - b'0') as u64)
                });
                assert_eq!(m, want, "{text}");
            }
        }
        // every byte value after a digit ends the run there, or continues it
        for c in 0..=255u8 {
            let text = [
                b'4', b'2', c, b'7', b'7', b'7', b'7', b'7', b'7', b'7', b'7',
            ];
            let mut m = 0;
            let end = digits(&text, 0, &mut m);
            assert_eq!(end, if c.is_ascii_digit() { 11 } else { 2 }, "{c:#x}");
        }
    }

    #[test]
    fn layers_are_found_along_the_path() {
        let doc = br#"{"method":"fit","port":{"window_deg":[10,20]},"scan":{"sensor":{"x_mm":1,"y_mm":2,"yaw_deg":90,"note":"a \"}\" here"},"layers":[{"z_mm":10,"angle_deg":[1.5, 2],"distance_mm":[null,300.25],"quality":[0,47]}]},"tolerance_mm":2}"#;
        let f = find_layers(doc, &[b"scan", b"layers"]).unwrap();
        assert_eq!(f.layers.len(), 1);
        assert_eq!(f.layers[0].angle_deg, vec![1.5, 2.0]);
        assert_eq!(f.layers[0].distance_mm, vec![0.0, 300.25]);
        assert_eq!(f.layers[0].quality, Some(vec![0, 47]));
        let spliced = splice_empty(doc, f.span);
        assert!(std::str::from_utf8(&spliced)
            .unwrap()
            .contains(r#""layers":[]},"tolerance_mm":2}"#));
    }

    #[test]
    fn anything_else_bails() {
        for doc in [
            r#"{"scan":{"layers":[{"z_mm":1,"angle_deg":[1],"distance_mm":[1],"extra":1}]}}"#,
            r#"{"scan":{"layers":[{"z_mm":1,"z_mm":2,"angle_deg":[1],"distance_mm":[1]}]}}"#,
            r#"{"scan":{"layers":[{"z_mm":1,"angle_deg":[null],"distance_mm":[1]}]}}"#,
            r#"{"scan":{"layers":[{"z_mm":1,"angle_deg":["1"],"distance_mm":[1]}]}}"#,
            r#"{"scan":{"layers":[{"z_mm":1,"angle_deg":[1],"distance_mm":[1],"quality":[1.0]}]}}"#,
            r#"{"scan":{"layers":[{"z_mm":1,"angle_deg":[1],"distance_mm":[1],"quality":[70000]}]}}"#,
            r#"{"scan":{"layers":[{"z_mm":1,"angle_deg":[1]}]}}"#,
            r#"{"scan":{"layers":[{"z_\u006dm":1,"angle_deg":[1],"distance_mm":[1]}]}}"#,
            r#"{"scan":{"layers":[[1,2]]}}"#,
            r#"{"scan":{"layers":{}}}"#,
            r#"{"scan":null}"#,
            r#"["scan"]"#,
            r#"{"scan":{"layers":[{"z_mm":1,"angle_deg":[1 2],"distance_mm":[1]}]}}"#,
        ] {
            assert!(
                find_layers(doc.as_bytes(), &[b"scan", b"layers"]).is_none(),
                "{doc}"
            );
        }
    }
}
