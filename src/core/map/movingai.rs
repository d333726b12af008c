//! MovingAI benchmark maps (`type octile`, `height`, `width`, `map`, then one text row per grid row).

use super::grid::{GridFrame, OccupancyGrid};
use crate::core::error::{CoreError, Result};

/// Parses a MovingAI `.map` file. `.`, `G` and `S` are passable; `@`, `O`, `T` and `W` are blocked.
/// The lower-left corner of the grid is at the world origin.
///
/// With `width_from_rows`, a file whose rows all share one width that differs from its `width` header is
/// accepted with the rows' width (some published copies carry such a header); otherwise it is an error.
pub fn parse_movingai(
    text: &str,
    file: &str,
    cell_size: f64,
    width_from_rows: bool,
) -> Result<OccupancyGrid> {
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim_end_matches('\r')));
    let mut height = None;
    let mut width = None;
    loop {
        let Some((line_no, line)) = lines.next() else {
            return Err(CoreError::format(file, "header", "missing `map` line before the grid rows"));
        };
        let mut words = line.split_whitespace();
        match (words.next(), words.next()) {
            (Some("type"), Some(_)) => {}
            (Some(key @ ("height" | "width")), Some(value)) => {
                let v: usize = value.parse().map_err(|_| {
                    CoreError::format(
                        file,
                        format!("line {line_no}"),
                        format!("{key} `{value}` is not a number"),
                    )
                })?;
                if v == 0 {
                    return Err(CoreError::format(
                        file,
                        format!("line {line_no}"),
                        format!("{key} must be positive"),
                    ));
                }
                if key == "height" { height = Some(v) } else { width = Some(v) }
            }
            (Some("map"), None) => break,
            _ => {
                return Err(CoreError::format(
                    file,
                    format!("line {line_no}"),
                    format!("unexpected header line `{line}` (expected type, height, width or map)"),
                ));
            }
        }
    }
    let rows = height.ok_or_else(|| CoreError::format(file, "header", "missing `height`"))?;
    let header_cols = width.ok_or_else(|| CoreError::format(file, "header", "missing `width`"))?;
    let grid_lines: Vec<(usize, &str)> = lines.by_ref().take(rows).collect();
    if grid_lines.len() < rows {
        return Err(CoreError::format(
            file,
            "grid",
            format!("header says {rows} rows, file has {}", grid_lines.len()),
        ));
    }
    let first_width = grid_lines[0].1.chars().count();
    let uniform = grid_lines.iter().all(|(_, l)| l.chars().count() == first_width);
    let cols = if width_from_rows && uniform && first_width > 0 { first_width } else { header_cols };
    // The header's width is not trusted for the allocation: every cell is a character of the text.
    let mut blocked = Vec::with_capacity(rows.saturating_mul(cols).min(text.len()));
    for (r, &(line_no, line)) in grid_lines.iter().enumerate() {
        if line.chars().count() != cols {
            let hint = if uniform && !width_from_rows {
                format!(" (every row is {first_width} wide; --width-from-rows accepts that)")
            } else {
                String::new()
            };
            return Err(CoreError::format(
                file,
                format!("line {line_no}"),
                format!("row {r} has {} cells, header says width {cols}{hint}", line.chars().count()),
            ));
        }
        for (c, ch) in line.chars().enumerate() {
            blocked.push(match ch {
                '.' | 'G' | 'S' => false,
                '@' | 'O' | 'T' | 'W' => true,
                other => {
                    return Err(CoreError::format(
                        file,
                        format!("line {line_no}, column {}", c + 1),
                        format!("unknown terrain character `{other}`"),
                    ));
                }
            });
        }
    }
    if let Some((line_no, line)) = lines.find(|(_, l)| !l.trim().is_empty()) {
        return Err(CoreError::format(
            file,
            format!("line {line_no}"),
            format!("extra content after {rows} grid rows: `{}`", line.chars().take(20).collect::<String>()),
        ));
    }
    OccupancyGrid::new(rows, cols, blocked, GridFrame::lower_left([0.0, 0.0], rows, cell_size, 0.0))
        .map_err(|e| e.in_file(file, ""))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_reports_lines() {
        let parse = |t: &str| parse_movingai(t, "m.map", 1.0, false);
        let grid = parse("type octile\r\nheight 2\r\nwidth 3\r\nmap\r\n.@.\r\nT..\r\n").unwrap();
        assert!(grid.is_blocked(0, 1) && grid.is_blocked(1, 0) && !grid.is_blocked(1, 2));
        let err = parse("type octile\nheight 2\nwidth 3\nmap\n.@.\nT.\n").unwrap_err();
        assert_eq!(err.to_string(), "m.map: line 6: row 1 has 2 cells, header says width 3");
        let err = parse("type octile\nheight x\n").unwrap_err();
        assert!(err.to_string().contains("line 2"), "{err}");
        let err = parse("type octile\nheight 1\nwidth 2\nmap\n.?\n").unwrap_err();
        assert!(err.to_string().contains("line 5, column 2"), "{err}");
        let err = parse("type octile\nheight 3\nwidth 1\nmap\n.\n").unwrap_err();
        assert!(err.to_string().contains("3 rows"), "{err}");
        let err = parse("type octile\nheight 1\nwidth 1\nmap\n.\n@@\n").unwrap_err();
        assert!(err.to_string().contains("extra content"), "{err}");
        // A header width that disagrees with uniform rows: an error with a hint, or accepted on request.
        let text = "type octile\nheight 2\nwidth 3\nmap\n.@\n..\n";
        assert!(parse(text).unwrap_err().to_string().contains("--width-from-rows"));
        assert_eq!(parse_movingai(text, "m.map", 1.0, true).unwrap().cols(), 2);
    }
}
