//! Camera frames as they travel from the archive to the encoders.

/// An 8-bit RGB image, rows top to bottom, upright, `data.len() == width * height * 3`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl RgbImage {
    /// The pixel at column `x`, row `y`.
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let offset = ((y * self.width + x) * 3) as usize;
        [
            self.data[offset],
            self.data[offset + 1],
            self.data[offset + 2],
        ]
    }

    /// The same image upside down (rows reversed).
    pub fn flipped_vertically(&self) -> RgbImage {
        let row = self.width as usize * 3;
        let data = self
            .data
            .chunks_exact(row)
            .rev()
            .flatten()
            .copied()
            .collect();
        RgbImage {
            width: self.width,
            height: self.height,
            data,
        }
    }
}
