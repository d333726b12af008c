//! NumPy `.npy` occupancy grids (bool or uint8, C order, 2-D), read from bytes.

use npyz::{DType, NpyFile, Order, TypeChar};

use super::grid::{GridFrame, OccupancyGrid};
use crate::core::error::{CoreError, Result};

/// The longest header read; numpy itself refuses headers over 10 000 bytes by default.
const MAX_HEADER: usize = 10_000;

/// Checks the header before the reader sees it. Its declared length must lie within the file (the reader
/// allocates that many bytes, up to 4 GiB from a version 2 header, before finding out), it must be short,
/// and its Python literal may nest no deeper than a dict holding a shape tuple: the reader's literal
/// parser backtracks exponentially in the nesting depth (found by fuzzing: 118 bytes of `[` took over
/// 10 s).
fn check_header(bytes: &[u8], file: &str) -> Result<()> {
    let (start, len) = match (bytes.get(6), bytes.get(8..12)) {
        (Some(1), Some(b)) => (10, usize::from(u16::from_le_bytes([b[0], b[1]]))),
        (Some(2 | 3), Some(b)) => (12, u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize),
        // Not a header this check understands: the reader reports it.
        _ => return Ok(()),
    };
    let bad = |why: String| Err(CoreError::format(file, "header", why));
    if start + len > bytes.len() {
        return bad(format!("the header claims {len} bytes, past the end of the {}-byte file", bytes.len()));
    }
    if len > MAX_HEADER {
        return bad(format!("{len} bytes of header, over the {MAX_HEADER} read"));
    }
    let (mut depth, mut deepest) = (0i32, 0i32);
    for &b in &bytes[start..start + len] {
        match b {
            b'[' | b'(' | b'{' => depth += 1,
            b']' | b')' | b'}' => depth -= 1,
            _ => {}
        }
        deepest = deepest.max(depth);
    }
    if deepest > 2 {
        return bad(format!("brackets nested {deepest} deep; a header is a dict holding a shape tuple"));
    }
    Ok(())
}

/// Parses a 2-D `.npy` array where a non-zero cell is blocked.
pub fn parse_npy_grid(bytes: &[u8], file: &str, frame: GridFrame) -> Result<OccupancyGrid> {
    check_header(bytes, file)?;
    let npy = NpyFile::new(bytes).map_err(|e| CoreError::format(file, "header", e.to_string()))?;
    let shape = npy.shape().to_vec();
    if shape.len() != 2 {
        return Err(CoreError::format(
            file,
            "header.shape",
            format!("expected a 2-D array, got shape {shape:?}"),
        ));
    }
    if npy.order() != Order::C {
        return Err(CoreError::format(file, "header.fortran_order", "only C order arrays are supported"));
    }
    let (rows, cols) = (shape[0] as usize, shape[1] as usize);
    let dtype = npy.dtype();
    let blocked: Vec<bool> = match &dtype {
        DType::Plain(ts) if ts.type_char() == TypeChar::Bool && ts.size_field() == 1 => {
            read_all::<bool>(npy, file, bytes.len())?
        }
        DType::Plain(ts) if ts.type_char() == TypeChar::Uint && ts.size_field() == 1 => {
            read_all::<u8>(npy, file, bytes.len())?.into_iter().map(|v| v != 0).collect()
        }
        other => {
            return Err(CoreError::format(
                file,
                "header.descr",
                format!("expected dtype bool or uint8, got {}", other.descr()),
            ));
        }
    };
    if rows.checked_mul(cols) != Some(blocked.len()) {
        return Err(CoreError::format(
            file,
            "data",
            format!("shape {rows} x {cols} does not match the {} cells the file holds", blocked.len()),
        ));
    }
    OccupancyGrid::new(rows, cols, blocked, frame).map_err(|e| e.in_file(file, ""))
}

/// Every cell of `npy`; a cell takes at least a byte of the `file_len`-byte file, so the header's count is
/// not trusted for the allocation.
fn read_all<T: npyz::Deserialize>(npy: NpyFile<&[u8]>, file: &str, file_len: usize) -> Result<Vec<T>> {
    let expected = npy.len() as usize;
    let mut out = Vec::with_capacity(expected.min(file_len));
    for (idx, item) in
        npy.data::<T>().map_err(|e| CoreError::format(file, "data", e.to_string()))?.enumerate()
    {
        let v = item.map_err(|e| {
            CoreError::format(
                file,
                "data",
                format!("truncated or unreadable at cell {idx} of {expected}: {e}"),
            )
        })?;
        out.push(v);
    }
    Ok(out)
}

/// Writes a bool grid as `.npy` bytes (used by tests and the city generator's export).
pub fn write_npy_grid(grid: &OccupancyGrid) -> Vec<u8> {
    let header =
        format!("{{'descr': '|b1', 'fortran_order': False, 'shape': ({}, {}), }}", grid.rows(), grid.cols());
    // Magic, version 1.0, a little-endian u16 header length, header padded to a multiple of 64 bytes.
    let unpadded = 10 + header.len() + 1;
    let pad = (64 - unpadded % 64) % 64;
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&((header.len() + pad + 1) as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend(std::iter::repeat_n(b' ', pad));
    out.push(b'\n');
    for r in 0..grid.rows() {
        for c in 0..grid.cols() {
            out.push(u8::from(grid.is_blocked(r, c)));
        }
    }
    out
}
