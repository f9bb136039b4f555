//! Bounded `.ply` point-cloud reading: the clouds the RealSense SDK and viewer export
//! (`rs2::save_to_ply`, binary little-endian with `x y z` floats and optional
//! `red green blue`), and ASCII or big-endian files from other tools.
//!
//! The header is read first (at most [`MAX_PLY_HEADER_BYTES`]), its vertex count checked
//! against [`crate::input::MAX_CLOUD_POINTS`] and, for binary files, against the file's
//! length before anything is allocated. Elements after `vertex` (faces) are not read;
//! elements before it must have scalar properties only (their size is then known).

use crate::error::{EngineError, Result};
use crate::input::MAX_CLOUD_POINTS;
use std::io::{BufRead, BufReader, Read};
use std::path::Path;

/// Longest `.ply` header read: 64 KiB.
pub const MAX_PLY_HEADER_BYTES: usize = 64 << 10;

/// Longest line of an ASCII `.ply` body: 4 KiB.
const MAX_ASCII_LINE_BYTES: usize = 4096;

/// A point cloud: positions in the file's units (the RealSense SDK writes metres) and,
/// when the file has `red green blue`, a colour per point.
#[derive(Clone, Debug, PartialEq)]
pub struct PointCloud {
    /// `x, y, z` per point.
    pub points: Vec<[f64; 3]>,
    /// `red, green, blue` per point (0–255), if the file has them.
    pub colors: Option<Vec<[u8; 3]>>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Format {
    Ascii,
    Little,
    Big,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn decode(self, b: &[u8], big: bool) -> f64 {
        let a2 = || if big { [b[0], b[1]] } else { [b[1], b[0]] };
        let a4 = || {
            let mut a = [b[0], b[1], b[2], b[3]];
            if !big {
                a.reverse();
            }
            a
        };
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => i16::from_be_bytes(a2()) as f64,
            Scalar::U16 => u16::from_be_bytes(a2()) as f64,
            Scalar::I32 => i32::from_be_bytes(a4()) as f64,
            Scalar::U32 => u32::from_be_bytes(a4()) as f64,
            Scalar::F32 => f32::from_be_bytes(a4()) as f64,
            Scalar::F64 => {
                let mut a = [b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]];
                if !big {
                    a.reverse();
                }
                f64::from_be_bytes(a)
            }
        }
    }
}

struct Element {
    name: String,
    count: u64,
    /// Scalar properties (name, type); `None` once a list property is seen.
    props: Option<Vec<(String, Scalar)>>,
}

/// Reads a `.ply` point cloud (its `vertex` element's `x y z`, and `red green blue` when
/// present). Every error names the file and, for a header problem, the line.
pub fn read_ply(path: &Path) -> Result<PointCloud> {
    let f = std::fs::File::open(path).map_err(|e| EngineError::array(path, format!("cannot read: {e}")))?;
    let file_len = f
        .metadata()
        .map_err(|e| EngineError::array(path, format!("cannot read: {e}")))?
        .len();
    let mut r = BufReader::new(f);
    let (format, elements, header_len) = read_header(path, &mut r)?;
    let vi = elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| EngineError::array(path, "the header declares no `element vertex`"))?;
    let vertex = &elements[vi];
    if vertex.count > MAX_CLOUD_POINTS as u64 {
        return Err(EngineError::field(
            path,
            "element vertex",
            vertex.count,
            &format!("more than the ceiling of {MAX_CLOUD_POINTS} points"),
        ));
    }
    let props = vertex.props.as_ref().ok_or_else(|| {
        EngineError::field(
            path,
            "element vertex",
            "a list property",
            "vertices must have scalar properties",
        )
    })?;
    let find = |n: &str| props.iter().position(|(p, _)| p == n);
    let (Some(ix), Some(iy), Some(iz)) = (find("x"), find("y"), find("z")) else {
        return Err(EngineError::field(
            path,
            "element vertex",
            props.iter().map(|(p, _)| p.as_str()).collect::<Vec<_>>().join(" "),
            "needs properties x, y and z",
        ));
    };
    let rgb = match (find("red"), find("green"), find("blue")) {
        (Some(r), Some(g), Some(b)) => Some([r, g, b]),
        _ => None,
    };
    let n = vertex.count as usize;
    let mut points = Vec::new();
    let mut colors = rgb.map(|_| Vec::new());
    let mut values = vec![0.0f64; props.len()];
    let mut push = |values: &[f64], k: usize| -> Result<()> {
        let p = [values[ix], values[iy], values[iz]];
        if !p.iter().all(|v| v.is_finite()) {
            return Err(EngineError::field(
                path,
                &format!("vertex {k}"),
                format!("{p:?}"),
                "a coordinate is not finite",
            ));
        }
        points.push(p);
        if let (Some(c), Some(idx)) = (colors.as_mut(), rgb) {
            c.push(idx.map(|i| values[i].clamp(0.0, 255.0) as u8));
        }
        Ok(())
    };
    if format == Format::Ascii {
        // Elements before the vertices: one line per item.
        let mut line = String::new();
        for e in &elements[..vi] {
            for _ in 0..e.count {
                read_line(path, &mut r, &mut line)?;
            }
        }
        for k in 0..n {
            read_line(path, &mut r, &mut line)
                .map_err(|_| EngineError::array(path, format!("the file ends after {k} of {n} vertices")))?;
            let mut words = line.split_ascii_whitespace();
            for (j, v) in values.iter_mut().enumerate() {
                let w = words.next().ok_or_else(|| {
                    EngineError::array(
                        path,
                        format!("vertex {k}: {} values, the header declares {}", j, props.len()),
                    )
                })?;
                *v = w.parse::<f64>().map_err(|_| {
                    EngineError::field(path, &format!("vertex {k}, property {}", props[j].0), w, "not a number")
                })?;
            }
            push(&values, k)?;
        }
        return Ok(PointCloud { points, colors });
    }
    // Binary: the bytes before the vertices and the vertices' own are known from the header.
    let mut skip = 0u64;
    for e in &elements[..vi] {
        let Some(p) = &e.props else {
            return Err(EngineError::field(
                path,
                &format!("element {}", e.name),
                "a list property",
                "an element before `vertex` must have scalar properties only",
            ));
        };
        skip = skip.saturating_add(e.count.saturating_mul(p.iter().map(|(_, s)| s.size() as u64).sum()));
    }
    let stride: usize = props.iter().map(|(_, s)| s.size()).sum();
    let need = (header_len as u64)
        .saturating_add(skip)
        .saturating_add((n as u64).saturating_mul(stride as u64));
    if need > file_len {
        return Err(EngineError::array(
            path,
            format!("the header declares {n} vertices of {stride} bytes ({need} bytes with the header), the file has {file_len}"),
        ));
    }
    std::io::copy(&mut (&mut r).take(skip), &mut std::io::sink())
        .map_err(|e| EngineError::array(path, format!("cannot read: {e}")))?;
    let big = format == Format::Big;
    let mut buf = vec![0u8; stride];
    for k in 0..n {
        r.read_exact(&mut buf)
            .map_err(|e| EngineError::array(path, format!("vertex {k}: {e}")))?;
        let mut at = 0;
        for (v, (_, s)) in values.iter_mut().zip(props) {
            *v = s.decode(&buf[at..at + s.size()], big);
            at += s.size();
        }
        push(&values, k)?;
    }
    Ok(PointCloud { points, colors })
}

fn read_line(path: &Path, r: &mut impl BufRead, line: &mut String) -> Result<()> {
    line.clear();
    let got = r
        .take(MAX_ASCII_LINE_BYTES as u64 + 1)
        .read_line(line)
        .map_err(|e| EngineError::array(path, format!("cannot read: {e}")))?;
    if got == 0 {
        return Err(EngineError::array(path, "the file ends early"));
    }
    if got > MAX_ASCII_LINE_BYTES {
        return Err(EngineError::array(
            path,
            format!("a line longer than {MAX_ASCII_LINE_BYTES} bytes"),
        ));
    }
    Ok(())
}

/// The header: format, elements, and its length in bytes.
fn read_header(path: &Path, r: &mut impl BufRead) -> Result<(Format, Vec<Element>, usize)> {
    let mut len = 0usize;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut line = Vec::new();
    for number in 1.. {
        line.clear();
        let got = r
            .take((MAX_PLY_HEADER_BYTES - len) as u64 + 1)
            .read_until(b'\n', &mut line)
            .map_err(|e| EngineError::array(path, format!("cannot read: {e}")))?;
        len += got;
        if got == 0 {
            return Err(EngineError::array(path, "the header has no `end_header`"));
        }
        if len > MAX_PLY_HEADER_BYTES {
            return Err(EngineError::array(
                path,
                format!("the header is longer than {MAX_PLY_HEADER_BYTES} bytes"),
            ));
        }
        let text = String::from_utf8_lossy(&line);
        let text = text.trim_end_matches(['\n', '\r']);
        let bad =
            |reason: &str| EngineError::field(path, &format!("header line {number}"), format!("{text:?}"), reason);
        if number == 1 {
            if text != "ply" {
                return Err(bad("a .ply file starts with the line `ply`"));
            }
            continue;
        }
        let words: Vec<&str> = text.split_ascii_whitespace().collect();
        match words.as_slice() {
            ["format", f, "1.0"] => {
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::Little,
                    "binary_big_endian" => Format::Big,
                    _ => return Err(bad("the format is ascii, binary_little_endian or binary_big_endian")),
                })
            }
            ["comment", ..] | ["obj_info", ..] | [] => {}
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count
                    .parse()
                    .map_err(|_| bad("the element count is not a whole number"))?,
                props: Some(Vec::new()),
            }),
            ["property", "list", _, _, _] => match elements.last_mut() {
                Some(e) => e.props = None,
                None => return Err(bad("a property before any element")),
            },
            ["property", ty, name] => {
                let s = Scalar::parse(ty).ok_or_else(|| bad("unknown property type"))?;
                match elements.last_mut() {
                    Some(Element { props: Some(p), .. }) => p.push((name.to_string(), s)),
                    Some(_) => {}
                    None => return Err(bad("a property before any element")),
                }
            }
            ["end_header"] => {
                let format = format.ok_or_else(|| EngineError::array(path, "the header has no `format` line"))?;
                return Ok((format, elements, len));
            }
            _ => return Err(bad("not a .ply header line")),
        }
    }
    unreachable!("the header loop returns")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(name: &str, bytes: &[u8]) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("rats-ply-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    /// A binary little-endian cloud as `rs2::save_to_ply` writes one (x y z floats,
    /// colours, then faces).
    fn realsense_like(points: &[[f32; 3]], colors: &[[u8; 3]]) -> Vec<u8> {
        let mut b = format!(
            "ply\nformat binary_little_endian 1.0\ncomment pointcloud saved from Realsense Viewer\nelement vertex {}\nproperty float32 x\nproperty float32 y\nproperty float32 z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n",
            points.len()
        )
        .into_bytes();
        for (p, c) in points.iter().zip(colors) {
            for v in p {
                b.extend_from_slice(&v.to_le_bytes());
            }
            b.extend_from_slice(c);
        }
        b.extend_from_slice(&[3, 0, 0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0]);
        b
    }

    #[test]
    fn a_realsense_binary_cloud_and_an_ascii_one_read_the_same() {
        let pts = [[0.01f32, -0.02, 0.3], [0.0, 0.0, 0.31], [-0.005, 0.004, 0.295]];
        let cols = [[200u8, 10, 10], [0, 255, 0], [1, 2, 3]];
        let bin = read_ply(&write("rs.ply", &realsense_like(&pts, &cols))).unwrap();
        let mut ascii = String::from("ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\nproperty double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n");
        for (p, c) in pts.iter().zip(&cols) {
            ascii += &format!("{} {} {} {} {} {}\n", p[0], p[1], p[2], c[0], c[1], c[2]);
        }
        let asc = read_ply(&write("a.ply", ascii.as_bytes())).unwrap();
        assert_eq!(bin.colors.as_deref(), Some(&cols[..]));
        assert_eq!(asc.colors, bin.colors);
        for (a, b) in asc.points.iter().zip(&bin.points) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-7, "{a:?} {b:?}");
            }
        }
        // Big-endian, no colours, a scalar element before the vertices.
        let mut be = b"ply\nformat binary_big_endian 1.0\nelement camera 1\nproperty float f\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
        be.extend_from_slice(&9.0f32.to_be_bytes());
        for v in [1.5f32, -2.0, 3.25] {
            be.extend_from_slice(&v.to_be_bytes());
        }
        let c = read_ply(&write("be.ply", &be)).unwrap();
        assert_eq!(c.points, vec![[1.5, -2.0, 3.25]]);
        assert_eq!(c.colors, None);
    }

    #[test]
    fn bad_clouds_are_errors_naming_the_file_and_what_is_wrong() {
        let pts = [[0.0f32, 0.0, 0.3]; 4];
        let good = realsense_like(&pts, &[[0, 0, 0]; 4]);
        let header_end = good.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (b"PLY\n".to_vec(), "starts with the line `ply`"),
            (good[..header_end + 20].to_vec(), "the file has"),
            (
                String::from_utf8_lossy(&good[..header_end])
                    .replace("element vertex 4", "element vertex 99999999999")
                    .into_bytes(),
                "ceiling",
            ),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n".to_vec(), "needs properties x, y and z"),
            (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n".to_vec(), "after 1 of 2 vertices"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 nan 3\n".to_vec(), "not finite"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 two 3\n".to_vec(), "not a number"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\n".to_vec(), "unknown property type"),
            (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n".to_vec(), "no `end_header`"),
            ([b"ply\ncomment ".to_vec(), vec![b'x'; MAX_PLY_HEADER_BYTES]].concat(), "longer than"),
        ];
        for (k, (bytes, want)) in cases.iter().enumerate() {
            let p = write(&format!("bad{k}.ply"), bytes);
            let e = read_ply(&p).unwrap_err().to_string();
            assert!(e.contains(&format!("bad{k}.ply")) && e.contains(want), "case {k}: {e}");
        }
    }
}
