//! NumPy `.npy` occupancy grids (bool or uint8, C order, 2-D), read from bytes.

use npyz::{DType, NpyFile, Order, TypeChar};

use super::grid::{GridFrame, OccupancyGrid};
use crate::core::error::{CoreError, Result};

/// Refuses a header whose declared length runs past the end of the file: the reader would allocate that
/// many bytes (up to 4 GiB from a version 2 header) before finding out.
fn check_header_length(bytes: &[u8], file: &str) -> Result<()> {
    let (start, len) = match (bytes.get(6), bytes.get(8..12)) {
        (Some(1), Some(b)) => (10, usize::from(u16::from_le_bytes([b[0], b[1]]))),
        (Some(2 | 3), Some(b)) => (12, u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize),
        // Not a header this check understands: the reader reports it.
        _ => return Ok(()),
    };
    if start + len > bytes.len() {
        return Err(CoreError::format(
            file,
            "header",
            format!("the header claims {len} bytes, past the end of the {}-byte file", bytes.len()),
        ));
    }
    Ok(())
}

/// Parses a 2-D `.npy` array where a non-zero cell is blocked.
pub fn parse_npy_grid(bytes: &[u8], file: &str, frame: GridFrame) -> Result<OccupancyGrid> {
    check_header_length(bytes, file)?;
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
            read_all::<bool>(npy, file)?
        }
        DType::Plain(ts) if ts.type_char() == TypeChar::Uint && ts.size_field() == 1 => {
            read_all::<u8>(npy, file)?.into_iter().map(|v| v != 0).collect()
        }
        other => {
            return Err(CoreError::format(
                file,
                "header.descr",
                format!("expected dtype bool or uint8, got {}", other.descr()),
            ));
        }
    };
    if blocked.len() != rows * cols {
        return Err(CoreError::format(
            file,
            "data",
            format!("shape {rows} x {cols} needs {} cells, file holds {}", rows * cols, blocked.len()),
        ));
    }
    OccupancyGrid::new(rows, cols, blocked, frame).map_err(|e| e.in_file(file, ""))
}

fn read_all<T: npyz::Deserialize>(npy: NpyFile<&[u8]>, file: &str) -> Result<Vec<T>> {
    let expected = npy.len() as usize;
    let mut out = Vec::with_capacity(expected);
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
