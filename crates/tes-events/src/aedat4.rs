//! AEDAT4 (iniVation DV) recordings, one file per camera. The container (magic, the IOHeader
//! flatbuffer, its XML stream description, the packets and their LZ4 / Zstd compression) is
//! decoded here with every flatbuffer verified and every declared length checked against the
//! file, because the `aedat` crate's decoder trusts its input (a corrupt header panics inside
//! it); only the crate's generated, verified event-packet accessors are used. Only the first
//! event stream (`EVTS`) of each file is read; timestamps are us.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use crate::error::{format_err, io_err, Camera, EventsError, Result};
use crate::events::SensorSize;
use crate::stream::{EventChunks, Stream, StreamPair};

const MAGIC: &[u8] = b"#!AER-DAT4.0\r\n";
/// Largest IOHeader accepted (DV writes a few KiB).
const MAX_HEADER: u32 = 16 << 20;
/// Largest packet accepted, compressed or not (DV writes well under 1 MiB).
const MAX_PACKET: u64 = 256 << 20;

/// One stream the description declares.
#[derive(Debug, Clone, PartialEq, Eq)]
struct StreamInfo {
    id: u32,
    kind: String,
    size: Option<SensorSize>,
}

/// The file's packets, read with their lengths checked.
struct Container {
    path: PathBuf,
    file: BufReader<File>,
    compression: i32,
    /// Where the packets end: the file data table's offset, or the file's end.
    end: u64,
    pos: u64,
}

fn aedat_err(path: &Path, what: impl std::fmt::Display) -> EventsError {
    format_err(path, format!("AEDAT4: {what}"))
}

impl Container {
    fn open(path: &Path) -> Result<(Container, Vec<StreamInfo>)> {
        crate::npy::check_regular(path)?;
        let f = File::open(path).map_err(io_err(path))?;
        let len = f.metadata().map_err(io_err(path))?.len();
        let mut file = BufReader::new(f);
        let mut magic = [0u8; 14];
        if file.read_exact(&mut magic).is_err() || magic != MAGIC {
            return Err(aedat_err(path, "the file does not contain AEDAT4 data (wrong magic number)"));
        }
        let mut n = [0u8; 4];
        file.read_exact(&mut n).map_err(|_| aedat_err(path, "truncated file header"))?;
        let hlen = u32::from_le_bytes(n);
        if hlen > MAX_HEADER || 18 + hlen as u64 > len {
            return Err(aedat_err(path, format!("the file header declares {hlen} bytes, the file has {len}")));
        }
        let mut buf = vec![0u8; hlen as usize];
        file.read_exact(&mut buf).map_err(|_| aedat_err(path, "truncated file header"))?;
        let header = aedat::base::ioheader_generated::root_as_ioheader(&buf)
            .map_err(|e| {
                // The verifier's message spans lines (its trace); the first names the fault.
                let e = e.to_string();
                aedat_err(path, format!("corrupt file header ({})", e.lines().next().unwrap_or("").trim()))
            })?;
        let compression = header.compression().0;
        if !(0..=4).contains(&compression) {
            return Err(aedat_err(path, format!("unknown compression {compression}")));
        }
        let data_table = header.file_data_position();
        let end = if data_table > 0 { (data_table as u64).min(len) } else { len };
        let description = header.description().ok_or_else(|| aedat_err(path, "the file header has no stream description"))?;
        let streams = parse_description(description).map_err(|e| aedat_err(path, format!("stream description: {e}")))?;
        Ok((Container { path: path.into(), file, compression, end, pos: 18 + hlen as u64 }, streams))
    }

    /// The next packet `(stream id, decompressed bytes)`, `None` at the end of the packets.
    fn next_packet(&mut self) -> Result<Option<(u32, Vec<u8>)>> {
        if self.pos >= self.end {
            return Ok(None);
        }
        let path = self.path.clone();
        let mut head = [0u8; 8];
        let mut got = 0;
        while got < 8 {
            match self.file.read(&mut head[got..]) {
                Ok(0) => break,
                Ok(k) => got += k,
                Err(e) => return Err(io_err(&path)(e)),
            }
        }
        if got == 0 {
            return Ok(None);
        }
        if got < 8 {
            return Err(aedat_err(&path, format!("truncated packet header at byte {}", self.pos)));
        }
        let id = u32::from_le_bytes([head[0], head[1], head[2], head[3]]);
        let n = u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as u64;
        let left = self.end.saturating_sub(self.pos + 8);
        if n > left || n > MAX_PACKET {
            return Err(aedat_err(
                &path,
                format!("the packet at byte {} declares {n} bytes, {left} remain (truncated or corrupt file)", self.pos),
            ));
        }
        let mut raw = vec![0u8; n as usize];
        self.file.read_exact(&mut raw).map_err(|e| aedat_err(&path, format!("packet at byte {}: {e}", self.pos)))?;
        self.pos += 8 + n;
        let bytes = match self.compression {
            0 => raw,
            1 | 2 => {
                let d = lz4::Decoder::new(&raw[..]).map_err(|e| aedat_err(&path, format!("LZ4: {e}")))?;
                read_bounded(d, &path, "LZ4")?
            }
            _ => {
                let d = zstd::stream::Decoder::new(&raw[..]).map_err(|e| aedat_err(&path, format!("Zstd: {e}")))?;
                read_bounded(d, &path, "Zstd")?
            }
        };
        Ok(Some((id, bytes)))
    }
}

/// A decompressed packet, refused past [`MAX_PACKET`] (a small packet may inflate to anything).
fn read_bounded(r: impl Read, path: &Path, what: &str) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    r.take(MAX_PACKET + 1).read_to_end(&mut out).map_err(|e| aedat_err(path, format!("{what}: {e}")))?;
    if out.len() as u64 > MAX_PACKET {
        return Err(aedat_err(path, format!("a packet decompresses to more than {} MiB", MAX_PACKET >> 20)));
    }
    Ok(out)
}

/// An element of the description: `<name attr="v">text<child/></name>`.
#[derive(Debug, Default)]
struct Element {
    name: String,
    attrs: Vec<(String, String)>,
    text: String,
    children: Vec<Element>,
}

impl Element {
    fn attr(&self, k: &str) -> Option<&str> {
        self.attrs.iter().find(|(a, _)| a == k).map(|(_, v)| v.as_str())
    }
    fn child(&self, name: &str, attr: (&str, &str)) -> Option<&Element> {
        self.children.iter().find(|c| c.name == name && c.attr(attr.0) == Some(attr.1))
    }
}

/// The streams of DV's description:
/// `<dv><node name="outInfo"><node name="ID"><attr key="typeIdentifier">EVTS</attr>
/// <node name="info"><attr key="sizeX">W</attr><attr key="sizeY">H</attr>...`.
fn parse_description(xml: &str) -> std::result::Result<Vec<StreamInfo>, String> {
    let root = parse_xml(xml)?;
    if root.name != "dv" {
        return Err(format!("the root element is <{}>, expected <dv>", root.name));
    }
    let out = root.child("node", ("name", "outInfo")).ok_or("no outInfo node")?;
    let mut streams = Vec::new();
    for node in out.children.iter().filter(|c| c.name == "node") {
        let id_text = node.attr("name").ok_or("a stream node has no name")?;
        let id: u32 = id_text.parse().map_err(|_| format!("stream id `{id_text}` is not a number"))?;
        let kind = node.child("attr", ("key", "typeIdentifier")).map(|a| a.text.trim().to_string()).ok_or("a stream has no typeIdentifier")?;
        let size = if kind == "EVTS" || kind == "FRME" {
            let info = node.child("node", ("name", "info")).ok_or("an event stream has no info node")?;
            let dim = |k: &str| -> std::result::Result<usize, String> {
                let t = info.child("attr", ("key", k)).map(|a| a.text.trim()).ok_or(format!("no {k}"))?;
                match t.parse::<u16>() {
                    Ok(v) if v > 0 => Ok(v as usize),
                    _ => Err(format!("{k} `{t}` is not a size in 1..=65535")),
                }
            };
            Some(SensorSize { height: dim("sizeY")?, width: dim("sizeX")? })
        } else {
            None
        };
        if streams.iter().any(|s: &StreamInfo| s.id == id) {
            return Err(format!("stream id {id} declared twice"));
        }
        streams.push(StreamInfo { id, kind, size });
    }
    Ok(streams)
}

/// A small XML reader for the description: elements, attributes, text, comments, the prolog
/// and the five entities (plus numeric ones). Anything else is an error, never a panic.
fn parse_xml(s: &str) -> std::result::Result<Element, String> {
    let b = s.as_bytes();
    let mut i = 0;
    let mut stack: Vec<Element> = Vec::new();
    let mut root = None;
    while i < b.len() {
        if b[i] != b'<' {
            let end = s[i..].find('<').map_or(b.len(), |k| i + k);
            let text = unescape(&s[i..end])?;
            match stack.last_mut() {
                Some(e) => e.text.push_str(&text),
                None if text.trim().is_empty() => {}
                None => return Err("text outside the root element".into()),
            }
            i = end;
            continue;
        }
        let rest = &s[i..];
        if let Some(r) = rest.strip_prefix("<?") {
            i += 2 + r.find("?>").ok_or("unterminated <?")? + 2;
        } else if let Some(r) = rest.strip_prefix("<!--") {
            i += 4 + r.find("-->").ok_or("unterminated comment")? + 3;
        } else if let Some(r) = rest.strip_prefix("<!") {
            i += 2 + r.find('>').ok_or("unterminated <!")? + 1;
        } else if let Some(r) = rest.strip_prefix("</") {
            let close = r.find('>').ok_or("unterminated closing tag")?;
            let name = r[..close].trim();
            let e = stack.pop().ok_or_else(|| format!("</{name}> closes nothing"))?;
            if e.name != name {
                return Err(format!("<{}> closed by </{name}>", e.name));
            }
            i += 2 + close + 1;
            match stack.last_mut() {
                Some(parent) => parent.children.push(e),
                None if root.is_none() => root = Some(e),
                None => return Err("two root elements".into()),
            }
        } else {
            let close = find_tag_end(rest).ok_or("unterminated tag")?;
            let inner = &rest[1..close];
            let (inner, empty) = match inner.strip_suffix('/') {
                Some(x) => (x, true),
                None => (inner, false),
            };
            let e = parse_tag(inner)?;
            i += close + 1;
            if stack.len() >= 64 {
                return Err("elements nested deeper than 64".into());
            }
            if empty {
                match stack.last_mut() {
                    Some(parent) => parent.children.push(e),
                    None if root.is_none() => root = Some(e),
                    None => return Err("two root elements".into()),
                }
            } else {
                stack.push(e);
            }
        }
    }
    if let Some(e) = stack.last() {
        return Err(format!("<{}> is never closed", e.name));
    }
    root.ok_or_else(|| "no root element".into())
}

/// The `>` ending a tag that starts at `s[0]`, outside quoted attribute values.
fn find_tag_end(s: &str) -> Option<usize> {
    let mut quote = None;
    for (k, c) in s.char_indices().skip(1) {
        match (quote, c) {
            (None, '"' | '\'') => quote = Some(c),
            (Some(q), c) if c == q => quote = None,
            (None, '>') => return Some(k),
            _ => {}
        }
    }
    None
}

fn is_name(s: &str) -> bool {
    !s.is_empty() && s.chars().all(|c| c.is_alphanumeric() || matches!(c, '_' | '-' | '.' | ':'))
}

fn parse_tag(inner: &str) -> std::result::Result<Element, String> {
    let name_end = inner.find(|c: char| c.is_whitespace()).unwrap_or(inner.len());
    let name = &inner[..name_end];
    if !is_name(name) {
        return Err(format!("bad element name `{name}`"));
    }
    let mut e = Element { name: name.into(), ..Default::default() };
    let mut rest = inner[name_end..].trim_start();
    while !rest.is_empty() {
        let eq = rest.find('=').ok_or_else(|| format!("<{name}>: attribute without a value"))?;
        let key = rest[..eq].trim();
        if !is_name(key) {
            return Err(format!("<{name}>: bad attribute name `{key}`"));
        }
        let after = rest[eq + 1..].trim_start();
        let q = after.chars().next().filter(|c| *c == '"' || *c == '\'').ok_or_else(|| format!("<{name}>: unquoted attribute `{key}`"))?;
        let end = after[1..].find(q).ok_or_else(|| format!("<{name}>: unterminated attribute `{key}`"))?;
        e.attrs.push((key.into(), unescape(&after[1..1 + end])?));
        rest = after[1 + end + 1..].trim_start();
    }
    Ok(e)
}

fn unescape(s: &str) -> std::result::Result<String, String> {
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(k) = rest.find('&') {
        out.push_str(&rest[..k]);
        let r = &rest[k + 1..];
        let semi = r.find(';').filter(|&e| e <= 10).ok_or("unterminated entity")?;
        let ent = &r[..semi];
        let c = match ent {
            "lt" => '<',
            "gt" => '>',
            "amp" => '&',
            "quot" => '"',
            "apos" => '\'',
            _ => {
                let code = if let Some(h) = ent.strip_prefix("#x") {
                    u32::from_str_radix(h, 16).ok()
                } else if let Some(d) = ent.strip_prefix('#') {
                    d.parse().ok()
                } else {
                    None
                };
                code.and_then(char::from_u32).ok_or_else(|| format!("unknown entity &{ent};"))?
            }
        };
        out.push(c);
        rest = &r[semi + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// One AEDAT4 file's event stream, an event packet per chunk (the pairing and windowing are
/// tes-events/src/stream.rs's, shared with the Prophesee reader).
pub struct Aedat4Decoder {
    path: PathBuf,
    container: Container,
    stream_id: u32,
    /// Events decoded so far (for the messages).
    read: u64,
}

impl Aedat4Decoder {
    fn open(path: &Path) -> Result<(Self, SensorSize)> {
        let (container, streams) = Container::open(path)?;
        let (stream_id, size) = streams
            .iter()
            .filter(|s| s.kind == "EVTS")
            .min_by_key(|s| s.id)
            .and_then(|s| Some((s.id, s.size?)))
            .ok_or_else(|| EventsError::Missing { path: path.into(), what: "an event stream (EVTS)".into() })?;
        Ok((Aedat4Decoder { path: path.into(), container, stream_id, read: 0 }, size))
    }
}

impl EventChunks for Aedat4Decoder {
    /// The next packet of the event stream (packets of other streams are skipped).
    fn next_chunk(&mut self, out: &mut Vec<(i32, i32, i64, i8)>) -> Result<bool> {
        loop {
            let Some((id, bytes)) = self.container.next_packet()? else { return Ok(false) };
            if id != self.stream_id {
                continue;
            }
            // Size prefix (4), root offset (4), identifier (4).
            if bytes.get(8..12) != Some(b"EVTS".as_slice()) {
                return Err(aedat_err(
                    &self.path,
                    format!("a packet of event stream {id} is not an event packet (reading after event {})", self.read),
                ));
            }
            let ep = aedat::events_generated::size_prefixed_root_as_event_packet(&bytes).map_err(|e| {
                let e = e.to_string();
                aedat_err(&self.path, format!("event packet after event {}: {}", self.read, e.lines().next().unwrap_or("").trim()))
            })?;
            let Some(elems) = ep.elements() else { return Ok(true) };
            out.extend(elems.iter().map(|e| (i32::from(e.x()), i32::from(e.y()), e.t(), if e.on() { 1 } else { -1 })));
            self.read += elems.len() as u64;
            return Ok(true);
        }
    }
}

/// A left and a right AEDAT4 file as back-to-back windows, from the later first event until one
/// stream has no events left at a window's start.
pub type Aedat4Pair = StreamPair<Aedat4Decoder>;

impl StreamPair<Aedat4Decoder> {
    pub fn open(left: &Path, right: &Path, window_us: i64) -> Result<Self> {
        let (l, ls) = Aedat4Decoder::open(left)?;
        let (r, rs) = Aedat4Decoder::open(right)?;
        StreamPair::new(Stream::new(Camera::Left, l, ls), Stream::new(Camera::Right, r, rs), window_us)
    }
}
