//! ROS map_server maps: the YAML description plus its PGM or PNG image, read from bytes.

use serde::Deserialize;

use super::grid::{GridFrame, OccupancyGrid};
use crate::core::error::{CoreError, Result};

/// The fields of a map_server YAML file that shape the grid. Other keys (map_server's own `map_type`,
/// tools' additions) are kept by name only, so that the caller can warn about them, as map_server itself
/// ignores them.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct RosMapMeta {
    /// Image path, relative to the YAML file.
    pub image: String,
    /// Metres per pixel.
    pub resolution: f64,
    /// Pose of the lower-left pixel: `[x, y, yaw]`.
    pub origin: [f64; 3],
    /// When 1, white is occupied and black is free.
    #[serde(default)]
    pub negate: u8,
    /// Occupancy probability above which a pixel is occupied.
    pub occupied_thresh: f64,
    /// Occupancy probability below which a pixel is free.
    pub free_thresh: f64,
    /// `trinary` (default), `scale` or `raw`; only the thresholds matter here.
    #[serde(default)]
    pub mode: Option<String>,
    /// Keys this reader does not use.
    #[serde(flatten)]
    other: std::collections::BTreeMap<String, serde::de::IgnoredAny>,
}

impl RosMapMeta {
    /// The keys of the file this reader does not use, sorted.
    pub fn ignored_keys(&self) -> Vec<&str> {
        self.other.keys().map(String::as_str).collect()
    }
}

/// Parses and checks the YAML half of a map_server map.
pub fn parse_ros_yaml(text: &str, file: &str) -> Result<RosMapMeta> {
    let meta: RosMapMeta = serde_norway::from_str(text).map_err(|e| {
        let location = e.location().map_or("yaml".to_string(), |l| format!("line {}", l.line()));
        CoreError::format(file, location, e.to_string())
    })?;
    if !(meta.resolution.is_finite() && meta.resolution > 0.0) {
        return Err(CoreError::format(
            file,
            "resolution",
            format!("must be positive, got {}", meta.resolution),
        ));
    }
    if meta.origin.iter().any(|v| !v.is_finite()) {
        return Err(CoreError::format(file, "origin", "must be three finite numbers [x, y, yaw]"));
    }
    if meta.negate > 1 {
        return Err(CoreError::format(file, "negate", format!("must be 0 or 1, got {}", meta.negate)));
    }
    let in_unit = |v: f64| (0.0..=1.0).contains(&v);
    if !in_unit(meta.occupied_thresh) || !in_unit(meta.free_thresh) || meta.free_thresh > meta.occupied_thresh
    {
        return Err(CoreError::format(
            file,
            "occupied_thresh",
            format!(
                "thresholds must satisfy 0 <= free_thresh ({}) <= occupied_thresh ({}) <= 1",
                meta.free_thresh, meta.occupied_thresh
            ),
        ));
    }
    if let Some(mode) = &meta.mode
        && !matches!(mode.as_str(), "trinary" | "scale" | "raw")
    {
        return Err(CoreError::format(file, "mode", format!("unknown mode `{mode}`")));
    }
    Ok(meta)
}

/// The widest and tallest map image read: 16384 pixels, at 5 cm a pixel an 800 m site.
pub const MAX_IMAGE_SIDE: u32 = 16_384;

/// The most memory decoding a map image may take.
pub const MAX_IMAGE_BYTES: u64 = 512 << 20;

/// Decodes the image of a map_server map. A pixel is free when its occupancy probability is below
/// `free_thresh`; occupied and unknown pixels are both blocked (robots plan only through known space).
pub fn ros_grid(meta: &RosMapMeta, image_bytes: &[u8], image_file: &str) -> Result<OccupancyGrid> {
    let bad = |e: image::ImageError| {
        CoreError::format(image_file, "image", format!("cannot decode as PGM or PNG: {e}"))
    };
    let mut reader = image::ImageReader::new(std::io::Cursor::new(image_bytes))
        .with_guessed_format()
        .map_err(|e| CoreError::format(image_file, "image", e.to_string()))?;
    // A few bytes of PNG can declare a picture of gigabytes: bound what decoding may allocate.
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_IMAGE_BYTES);
    reader.limits(limits);
    let img = reader.decode().map_err(bad)?.to_luma8();
    let (cols, rows) = (img.width() as usize, img.height() as usize);
    let blocked = img
        .pixels()
        .map(|p| {
            let v = f64::from(p.0[0]) / 255.0;
            let occupancy = if meta.negate == 1 { v } else { 1.0 - v };
            occupancy >= meta.free_thresh
        })
        .collect();
    let frame =
        GridFrame::lower_left([meta.origin[0], meta.origin[1]], rows, meta.resolution, meta.origin[2]);
    OccupancyGrid::new(rows, cols, blocked, frame).map_err(|e| e.in_file(image_file, ""))
}

#[cfg(test)]
mod tests {
    use super::*;

    const YAML: &str = "image: m.pgm\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n";

    #[test]
    fn yaml_and_pgm() {
        let meta = parse_ros_yaml(YAML, "m.yaml").unwrap();
        // 3 wide, 2 high: black (occupied) at top-left, mid-grey (unknown) at bottom-right.
        let pgm = b"P5\n3 2\n255\n\x00\xfe\xfe\xfe\xfe\x80".to_vec();
        let grid = ros_grid(&meta, &pgm, "m.pgm").unwrap();
        assert_eq!((grid.rows(), grid.cols()), (2, 3));
        assert!(grid.is_blocked(0, 0) && grid.is_blocked(1, 2) && !grid.is_blocked(0, 1));
        // Bottom-left pixel centre is origin + half a cell.
        assert_eq!(grid.frame().cell_centre(1, 0), [-0.75, 2.25]);
    }

    #[test]
    fn bad_yaml_names_the_field() {
        let err = parse_ros_yaml(&YAML.replace("0.5", "-2"), "m.yaml").unwrap_err();
        assert!(err.to_string().contains("resolution"), "{err}");
        let err = parse_ros_yaml("image: m.pgm\n", "m.yaml").unwrap_err();
        assert!(err.to_string().contains("missing field"), "{err}");
        let err = ros_grid(&parse_ros_yaml(YAML, "m.yaml").unwrap(), b"not an image", "m.pgm").unwrap_err();
        assert!(err.to_string().starts_with("m.pgm: image"), "{err}");
    }

    #[test]
    fn keys_map_server_ignores_are_kept_by_name_not_refused() {
        // nav2's map_circular.yaml carries `map_type`, which map_server ignores.
        let meta = parse_ros_yaml(&format!("{YAML}map_type: circular\nextra: [1, 2]\n"), "m.yaml").unwrap();
        assert_eq!(meta.ignored_keys(), ["extra", "map_type"]);
        assert_eq!(meta.resolution, 0.5);
        assert!(parse_ros_yaml(YAML, "m.yaml").unwrap().ignored_keys().is_empty());
    }
}
