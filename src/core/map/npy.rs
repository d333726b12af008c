//! NumPy `.npy` occupancy grids (bool or uint8, C order, 2-D), read from bytes.

use npyz::{DType, NpyFile, Order, TypeChar};

use super::grid::{GridFrame, OccupancyGrid};
use crate::core::error::{CoreError, Result};

/// Parses a 2-D `.npy` array where a non-zero cell is blocked.
pub fn parse_npy_grid(bytes: &[u8], file: &str, frame: GridFrame) -> Result<OccupancyGrid> {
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
