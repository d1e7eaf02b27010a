//! `.npy` arrays (format versions 1.0 to 3.0) in any legal layout: C or Fortran order, little-
//! or big-endian, bool / integer / float elements. The header is parsed here (not by a
//! dependency) and checked against the bytes that follow it before anything is allocated, so a
//! 128-byte file declaring a billion frames is an error, not an abort.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use crate::error::{format_err, io_err, Result};

/// Element kind of an array.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Bool,
    Int,
    Uint,
    Float,
}

/// What a `.npy` header declares.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    pub kind: Kind,
    /// Bytes per element (1, 2, 4 or 8).
    pub item_size: usize,
    pub big_endian: bool,
    pub fortran_order: bool,
    pub shape: Vec<usize>,
    /// Byte offset of the data from the start of the file.
    pub data_offset: u64,
}

impl Header {
    /// Number of elements (checked: a header whose product overflows is refused at parse).
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes of data the header declares.
    pub fn data_len(&self) -> u64 {
        self.len() as u64 * self.item_size as u64
    }

    /// `<f4`-style descriptor, for messages.
    pub fn descr(&self) -> String {
        let k = match self.kind {
            Kind::Bool => 'b',
            Kind::Int => 'i',
            Kind::Uint => 'u',
            Kind::Float => 'f',
        };
        format!("{}{k}{}", if self.big_endian { '>' } else { '<' }, self.item_size)
    }
}

const MAGIC: &[u8] = b"\x93NUMPY";
/// Largest header accepted (numpy writes well under 1 KiB).
const MAX_HEADER: usize = 1 << 20;

/// Parses the header from the start of `r`; on return `r` is at the first data byte.
pub fn read_header(r: &mut impl Read) -> std::result::Result<Header, String> {
    let mut pre = [0u8; 8];
    r.read_exact(&mut pre).map_err(|_| "not an .npy file (shorter than its magic)".to_string())?;
    if &pre[..6] != MAGIC {
        return Err("not an .npy file (no \\x93NUMPY magic)".into());
    }
    let (hlen, fixed) = match pre[6] {
        1 => {
            let mut b = [0u8; 2];
            r.read_exact(&mut b).map_err(|_| "truncated .npy header".to_string())?;
            (u16::from_le_bytes(b) as usize, 10u64)
        }
        2 | 3 => {
            let mut b = [0u8; 4];
            r.read_exact(&mut b).map_err(|_| "truncated .npy header".to_string())?;
            (u32::from_le_bytes(b) as usize, 12u64)
        }
        v => return Err(format!("unsupported .npy format version {v}.{}", pre[7])),
    };
    if hlen > MAX_HEADER {
        return Err(format!("the .npy header declares {hlen} bytes (limit {MAX_HEADER})"));
    }
    let mut text = vec![0u8; hlen];
    r.read_exact(&mut text).map_err(|_| "truncated .npy header".to_string())?;
    let text = std::str::from_utf8(&text).map_err(|_| "the .npy header is not text".to_string())?;
    let mut h = parse_dict(text)?;
    h.data_offset = fixed + hlen as u64;
    Ok(h)
}

/// The header's Python dict literal: `{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }`.
fn parse_dict(text: &str) -> std::result::Result<Header, String> {
    let mut p = Lexer { s: text.as_bytes(), i: 0 };
    p.expect(b'{')?;
    let (mut descr, mut fortran, mut shape) = (None, None, None);
    loop {
        p.skip_ws();
        if p.eat(b'}') {
            break;
        }
        let key = p.string()?;
        p.expect(b':')?;
        match key.as_str() {
            "descr" => {
                p.skip_ws();
                if p.peek() != Some(b'\'') && p.peek() != Some(b'"') {
                    return Err("structured dtypes are not supported (descr is not a plain type)".into());
                }
                descr = Some(p.string()?)
            }
            "fortran_order" => fortran = Some(p.boolean()?),
            "shape" => shape = Some(p.tuple()?),
            k => return Err(format!("unknown .npy header key `{k}`")),
        }
        p.skip_ws();
        if !p.eat(b',') {
            p.expect(b'}')?;
            break;
        }
    }
    let descr = descr.ok_or("the .npy header has no `descr`")?;
    let fortran_order = fortran.ok_or("the .npy header has no `fortran_order`")?;
    let shape = shape.ok_or("the .npy header has no `shape`")?;
    let (big_endian, kind, item_size) = parse_descr(&descr)?;
    let elems = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    match elems.and_then(|n| n.checked_mul(item_size)) {
        Some(b) if b as u64 <= i64::MAX as u64 => {}
        _ => return Err(format!("shape {shape:?} of {descr} overflows")),
    }
    Ok(Header { kind, item_size, big_endian, fortran_order, shape, data_offset: 0 })
}

fn parse_descr(d: &str) -> std::result::Result<(bool, Kind, usize), String> {
    let b = d.as_bytes();
    let unsupported = || format!("unsupported dtype `{d}` (bool, integers and float32/float64 are read)");
    if b.len() < 3 {
        return Err(unsupported());
    }
    let big = match b[0] {
        b'<' | b'|' => false,
        b'>' => true,
        b'=' => cfg!(target_endian = "big"),
        _ => return Err(unsupported()),
    };
    let size: usize = d[2..].parse().map_err(|_| unsupported())?;
    let kind = match (b[1], size) {
        (b'b', 1) => Kind::Bool,
        (b'i', 1 | 2 | 4 | 8) => Kind::Int,
        (b'u', 1 | 2 | 4 | 8) => Kind::Uint,
        (b'f', 4 | 8) => Kind::Float,
        _ => return Err(unsupported()),
    };
    Ok((big, kind, size))
}

struct Lexer<'a> {
    s: &'a [u8],
    i: usize,
}

impl Lexer<'_> {
    fn peek(&self) -> Option<u8> {
        self.s.get(self.i).copied()
    }
    fn skip_ws(&mut self) {
        while self.peek().is_some_and(|c| c.is_ascii_whitespace()) {
            self.i += 1;
        }
    }
    fn eat(&mut self, c: u8) -> bool {
        self.skip_ws();
        if self.peek() == Some(c) {
            self.i += 1;
            true
        } else {
            false
        }
    }
    fn expect(&mut self, c: u8) -> std::result::Result<(), String> {
        if self.eat(c) {
            Ok(())
        } else {
            Err(format!("malformed .npy header: expected `{}` at byte {}", c as char, self.i))
        }
    }
    fn string(&mut self) -> std::result::Result<String, String> {
        self.skip_ws();
        let q = match self.peek() {
            Some(q @ (b'\'' | b'"')) => q,
            _ => return Err(format!("malformed .npy header: expected a string at byte {}", self.i)),
        };
        self.i += 1;
        let start = self.i;
        while let Some(c) = self.peek() {
            if c == q {
                let v = String::from_utf8_lossy(&self.s[start..self.i]).into_owned();
                self.i += 1;
                return Ok(v);
            }
            self.i += 1;
        }
        Err("malformed .npy header: unterminated string".into())
    }
    fn word(&mut self) -> &str {
        self.skip_ws();
        let start = self.i;
        while self.peek().is_some_and(|c| c.is_ascii_alphanumeric()) {
            self.i += 1;
        }
        std::str::from_utf8(&self.s[start..self.i]).unwrap_or("")
    }
    fn boolean(&mut self) -> std::result::Result<bool, String> {
        match self.word() {
            "True" => Ok(true),
            "False" => Ok(false),
            w => Err(format!("malformed .npy header: fortran_order is `{w}`, expected True or False")),
        }
    }
    fn tuple(&mut self) -> std::result::Result<Vec<usize>, String> {
        self.expect(b'(')?;
        let mut dims = Vec::new();
        loop {
            if self.eat(b')') {
                return Ok(dims);
            }
            let w = self.word().to_string();
            let w = w.strip_suffix('L').unwrap_or(&w);
            let d: usize = w.parse().map_err(|_| format!("malformed .npy header: shape entry `{w}` is not a size"))?;
            if dims.len() >= 32 {
                return Err("malformed .npy header: more than 32 dimensions".into());
            }
            dims.push(d);
            if !self.eat(b',') {
                self.expect(b')')?;
                return Ok(dims);
            }
        }
    }
}

/// Decodes `count` elements of `h`'s type from `bytes` as f64.
fn decode_into<T>(h: &Header, bytes: &[u8], out: &mut Vec<T>, conv: impl Fn(f64) -> T) {
    let n = h.item_size;
    for c in bytes.chunks_exact(n) {
        let mut b = [0u8; 8];
        b[..n].copy_from_slice(c);
        if h.big_endian {
            b[..n].reverse();
        }
        let v = match (h.kind, n) {
            (Kind::Bool, _) => (b[0] != 0) as u8 as f64,
            (Kind::Float, 4) => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            (Kind::Float, _) => f64::from_le_bytes(b),
            (Kind::Int, _) => {
                // Sign-extend the little-endian `n` bytes.
                let shift = 64 - 8 * n as u32;
                ((i64::from_le_bytes(b) << shift) >> shift) as f64
            }
            (Kind::Uint, _) => u64::from_le_bytes(b) as f64,
        };
        out.push(conv(v));
    }
}

fn reserve<T>(v: &mut Vec<T>, n: usize, path: &Path) -> Result<()> {
    v.try_reserve_exact(n).map_err(|_| {
        format_err(path, format!("cannot allocate {} MiB for the array", (n * std::mem::size_of::<T>()) >> 20))
    })
}

/// Elements of `data` (the whole array, file order) in C order.
fn to_c_order<T: Copy>(h: &Header, data: Vec<T>) -> Vec<T> {
    if !h.fortran_order || h.shape.len() < 2 {
        return data;
    }
    // Fortran index of a C-order position: strides reversed.
    let shape = &h.shape;
    let mut fstride = vec![1usize; shape.len()];
    for k in 1..shape.len() {
        fstride[k] = fstride[k - 1] * shape[k - 1];
    }
    let mut out = Vec::with_capacity(data.len());
    let mut idx = vec![0usize; shape.len()];
    for _ in 0..data.len() {
        let off: usize = idx.iter().zip(&fstride).map(|(i, s)| i * s).sum();
        out.push(data[off]);
        for k in (0..shape.len()).rev() {
            idx[k] += 1;
            if idx[k] < shape[k] {
                break;
            }
            idx[k] = 0;
        }
    }
    out
}

/// A whole array from an in-memory `.npy` (an npz member): C-order f64 values.
pub fn decode(bytes: &[u8], path: &Path, name: &str) -> Result<(Header, Vec<f64>)> {
    let bad = |what: String| format_err(path, format!("{name}: {what}"));
    let mut r = bytes;
    let h = read_header(&mut r).map_err(bad)?;
    if r.len() as u64 != h.data_len() {
        return Err(bad(format!(
            "the header declares shape {:?} of {} ({} bytes of data), {} bytes follow it",
            h.shape,
            h.descr(),
            h.data_len(),
            r.len()
        )));
    }
    let mut v = Vec::new();
    reserve(&mut v, h.len(), path)?;
    decode_into(&h, r, &mut v, |x| x);
    let v = to_c_order(&h, v);
    Ok((h, v))
}

/// An `.npy` file opened with its header checked against the file's length; elements are read
/// on demand, so an array far larger than memory can be streamed slab by slab (C order).
pub struct NpyFile {
    path: PathBuf,
    file: File,
    header: Header,
}

/// Refuses what is not a regular file (a FIFO would block, a device never end).
pub fn check_regular(path: &Path) -> Result<()> {
    let m = std::fs::metadata(path).map_err(io_err(path))?;
    if !m.is_file() {
        return Err(format_err(path, "not a regular file (a folder, FIFO or device)"));
    }
    Ok(())
}

impl NpyFile {
    pub fn open(path: &Path) -> Result<Self> {
        check_regular(path)?;
        let mut file = File::open(path).map_err(io_err(path))?;
        let file_len = file.metadata().map_err(io_err(path))?.len();
        let header = read_header(&mut std::io::BufReader::new(&mut file)).map_err(|e| format_err(path, e))?;
        let after = file_len.saturating_sub(header.data_offset);
        if after != header.data_len() {
            return Err(format_err(
                path,
                format!(
                    "the header declares shape {:?} of {} ({} bytes of data), the file has {after} bytes after the header",
                    header.shape,
                    header.descr(),
                    header.data_len()
                ),
            ));
        }
        Ok(NpyFile { path: path.into(), file, header })
    }

    pub fn header(&self) -> &Header {
        &self.header
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Elements `[start, start + count)` in file order, as f32 (C-order files: a slab of the
    /// first axis is contiguous).
    pub fn read_f32(&self, start: usize, count: usize) -> Result<Vec<f32>> {
        let mut v = Vec::new();
        self.read_f32_into(start, count, &mut v)?;
        Ok(v)
    }

    /// [`NpyFile::read_f32`] into a reused buffer.
    pub fn read_f32_into(&self, start: usize, count: usize, out: &mut Vec<f32>) -> Result<()> {
        use std::os::unix::fs::FileExt;
        let h = &self.header;
        if start.checked_add(count).is_none_or(|e| e > h.len()) {
            return Err(format_err(&self.path, format!("elements {start}..+{count} outside the array of {}", h.len())));
        }
        let mut bytes = Vec::new();
        reserve(&mut bytes, count * h.item_size, &self.path)?;
        bytes.resize(count * h.item_size, 0);
        let off = h.data_offset + (start * h.item_size) as u64;
        self.file.read_exact_at(&mut bytes, off).map_err(io_err(&self.path))?;
        out.clear();
        reserve(out, count, &self.path)?;
        decode_into(h, &bytes, out, |x| x as f32);
        Ok(())
    }

    /// The whole array in C order as f64.
    pub fn read_all_f64(&self) -> Result<Vec<f64>> {
        use std::os::unix::fs::FileExt;
        let h = &self.header;
        let mut bytes = Vec::new();
        reserve(&mut bytes, h.data_len() as usize, &self.path)?;
        bytes.resize(h.data_len() as usize, 0);
        self.file.read_exact_at(&mut bytes, h.data_offset).map_err(io_err(&self.path))?;
        let mut v = Vec::new();
        reserve(&mut v, h.len(), &self.path)?;
        decode_into(h, &bytes, &mut v, |x| x);
        Ok(to_c_order(h, v))
    }

    /// The whole array in C order as f32.
    pub fn read_all_f32(&self) -> Result<Vec<f32>> {
        let v = self.read_f32(0, self.header.len())?;
        Ok(to_c_order(&self.header, v))
    }
}

/// One member `name` (`name.npy` inside) of an `.npz`, decoded; `None` when absent. The member is
/// read through its real (decompressed) length, never a length it declares.
pub fn npz_member(archive: &mut zip::ZipArchive<File>, path: &Path, name: &str) -> Result<Option<(Header, Vec<f64>)>> {
    let file_name = format!("{name}.npy");
    let mut entry = match archive.by_name(&file_name) {
        Ok(e) => e,
        Err(zip::result::ZipError::FileNotFound) => return Ok(None),
        Err(e) => return Err(format_err(path, format!("{name}: {e}"))),
    };
    let mut bytes = Vec::new();
    entry.read_to_end(&mut bytes).map_err(|e| format_err(path, format!("{name}: {e}")))?;
    decode(&bytes, path, name).map(Some)
}

/// Opens an `.npz` (a zip of `.npy` members).
pub fn open_npz(path: &Path) -> Result<zip::ZipArchive<File>> {
    check_regular(path)?;
    let f = File::open(path).map_err(io_err(path))?;
    zip::ZipArchive::new(f).map_err(|e| format_err(path, format!("not an .npz (zip) archive: {e}")))
}

/// The header of an `.npy` (format 1.0) as numpy writes it, `descr` such as `<f4`: padded
/// with spaces so the data starts at a multiple of 64 bytes, or at exactly `reserve` bytes (a
/// header rewritten in place once the shape is known; `None` when it does not fit).
pub fn header_bytes(descr: &str, fortran: bool, shape: &[usize], reserve: Option<usize>) -> Option<Vec<u8>> {
    let dims = match shape.len() {
        1 => format!("({},)", shape[0]),
        _ => format!("({})", shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    };
    let mut h = format!("{{'descr': '{descr}', 'fortran_order': {}, 'shape': {dims}, }}", if fortran { "True" } else { "False" });
    // Magic (6) + version (2) + header length (2) + header + newline.
    let total = 10 + h.len() + 1;
    let pad = match reserve {
        Some(r) => r.checked_sub(total)?,
        None => (64 - total % 64) % 64,
    };
    h.push_str(&" ".repeat(pad));
    h.push('\n');
    let mut b = b"\x93NUMPY\x01\x00".to_vec();
    b.extend_from_slice(&u16::try_from(h.len()).ok()?.to_le_bytes());
    b.extend_from_slice(h.as_bytes());
    Some(b)
}

/// A whole `.npy` file: the header of [`header_bytes`], then `data` (already in `descr`'s
/// encoding and the declared order).
pub fn npy_bytes(descr: &str, fortran: bool, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let mut b = header_bytes(descr, fortran, shape, None).expect("a header without a reserve always fits");
    b.extend_from_slice(data);
    b
}

/// Little-endian bytes of f32 values (`<f4` data).
pub fn f32_le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) use super::npy_bytes;

    #[test]
    fn every_layout_reads_the_same_array() {
        // a[i, j, k] = 100 i + 10 j + k, shape (2, 3, 4)
        let shape = [2usize, 3, 4];
        let c: Vec<f32> = (0..24).map(|n| (100 * (n / 12) + 10 * (n / 4 % 3) + n % 4) as f32).collect();
        let mut f = Vec::new();
        for k in 0..4 {
            for j in 0..3 {
                for i in 0..2 {
                    f.push(c[i * 12 + j * 4 + k]);
                }
            }
        }
        let p = Path::new("x.npy");
        for (descr, fortran, vals) in [("<f4", false, &c), (">f4", false, &c), ("<f4", true, &f), (">f4", true, &f)] {
            let data: Vec<u8> = vals
                .iter()
                .flat_map(|v| if descr.starts_with('>') { v.to_be_bytes() } else { v.to_le_bytes() })
                .collect();
            let (h, got) = decode(&npy_bytes(descr, fortran, &shape, &data), p, "a").unwrap();
            assert_eq!(h.shape, shape);
            let want: Vec<f64> = c.iter().map(|&v| v as f64).collect();
            assert_eq!(got, want, "{descr} fortran={fortran}");
        }
        // integers: sign extension of big-endian int16
        let data: Vec<u8> = [-2i16, 300].iter().flat_map(|v| v.to_be_bytes()).collect();
        assert_eq!(decode(&npy_bytes(">i2", false, &[2], &data), p, "a").unwrap().1, vec![-2.0, 300.0]);
    }

    #[test]
    fn declared_sizes_must_match_the_data() {
        let p = Path::new("x.npy");
        let e = decode(&npy_bytes("<f4", false, &[1_000_000_000, 0, 0], &[]), p, "a");
        assert!(e.is_ok(), "zero elements and no data is a legal empty array");
        let e = decode(&npy_bytes("<f4", false, &[1_000_000_000, 2, 2], &[0; 16]), p, "a").unwrap_err().to_string();
        assert!(e.contains("16 bytes follow"), "{e}");
        let e = decode(&npy_bytes("<f4", false, &[usize::MAX / 2, 4], &[]), p, "a").unwrap_err().to_string();
        assert!(e.contains("overflows"), "{e}");
        for (descr, what) in [("<c8", "unsupported dtype"), ("<f2", "unsupported dtype"), ("<U4", "unsupported dtype")] {
            let e = decode(&npy_bytes(descr, false, &[1], &[0; 8]), p, "a").unwrap_err().to_string();
            assert!(e.contains(what), "{e}");
        }
        let e = decode(b"\x93NUMPY\x01\x00\xff\xff{", p, "a").unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
    }

    #[test]
    fn files_are_checked_and_read_in_slabs() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("a.npy");
        let vals: Vec<f32> = (0..12).map(|v| v as f32).collect();
        let data: Vec<u8> = vals.iter().flat_map(|v| v.to_be_bytes()).collect();
        std::fs::write(&path, npy_bytes(">f4", false, &[3, 4], &data)).unwrap();
        let f = NpyFile::open(&path).unwrap();
        assert_eq!(f.read_f32(4, 4).unwrap(), vec![4.0, 5.0, 6.0, 7.0]);
        assert!(f.read_f32(10, 4).is_err());
        std::fs::write(&path, &npy_bytes(">f4", false, &[3, 4], &data)[..140]).unwrap();
        let e = NpyFile::open(&path).err().unwrap().to_string();
        assert!(e.contains("the file has"), "{e}");
        assert!(NpyFile::open(d.path()).err().unwrap().to_string().contains("not a regular file"));
    }
}
