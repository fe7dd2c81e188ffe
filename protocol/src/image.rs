//! Images as `sensor_msgs/msg/Image` lays them out, with bytes that may live
//! in shared memory.

use std::fmt;
use std::ops::Deref;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::ControlError;

/// Pixel encoding, named as in `sensor_msgs/image_encodings.hpp`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[repr(u8)]
pub enum Encoding {
    /// 3 bytes per pixel, red first.
    Rgb8 = 1,
    /// 1 byte per pixel (greyscale, or a mask: 0 outside, 255 inside).
    Mono8 = 2,
}

impl Encoding {
    /// Bytes per pixel.
    pub fn bytes_per_pixel(self) -> u32 {
        match self {
            Encoding::Rgb8 => 3,
            Encoding::Mono8 => 1,
        }
    }
    /// The ROS name of the encoding (`rgb8`, `mono8`).
    pub fn ros_name(self) -> &'static str {
        match self {
            Encoding::Rgb8 => "rgb8",
            Encoding::Mono8 => "mono8",
        }
    }
    /// Parses a wire code; `None` for anything unknown.
    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            1 => Some(Encoding::Rgb8),
            2 => Some(Encoding::Mono8),
            _ => None,
        }
    }
}

/// Width, height, encoding and row stride of an image, without its bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageLayout {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Pixel encoding.
    pub encoding: Encoding,
    /// Bytes per row (≥ width × bytes per pixel).
    pub step: u32,
}

impl ImageLayout {
    /// A tightly packed layout (step = width × bytes per pixel).
    pub fn packed(width: u32, height: u32, encoding: Encoding) -> Self {
        Self {
            width,
            height,
            encoding,
            step: width * encoding.bytes_per_pixel(),
        }
    }
    /// Total bytes: step × height.
    pub fn len(&self) -> usize {
        self.step as usize * self.height as usize
    }
    /// True for a 0×0 image.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Checks that the layout is self-consistent and that `data_len` bytes fill it.
    pub fn validate(&self, data_len: usize) -> Result<(), ControlError> {
        let min_step = self.width as u64 * self.encoding.bytes_per_pixel() as u64;
        if (self.step as u64) < min_step {
            return Err(ControlError::malformed(format!(
                "image step {} is shorter than width {} × {} bytes per pixel",
                self.step,
                self.width,
                self.encoding.bytes_per_pixel()
            )));
        }
        if data_len != self.len() {
            return Err(ControlError::malformed(format!(
                "image of {}×{} with step {} needs {} bytes, got {}",
                self.width,
                self.height,
                self.step,
                self.len(),
                data_len
            )));
        }
        Ok(())
    }
}

/// Keeps shared-memory bytes alive; implemented by the transports.
pub trait SharedBytes: Send + Sync {
    /// The bytes, valid for as long as `self` lives.
    fn bytes(&self) -> &[u8];
}

/// Image bytes: owned, or borrowed zero-copy from a transport's shared memory.
///
/// A shared buffer holds one of the transport's slots until it is dropped;
/// call [`ImageData::into_owned`] to keep an image for long (a cache, a dataset).
#[derive(Clone)]
pub struct ImageData(Inner);

#[derive(Clone)]
enum Inner {
    Owned(Arc<Vec<u8>>),
    Shared {
        holder: Arc<dyn SharedBytes>,
        start: usize,
        len: usize,
    },
}

impl ImageData {
    /// Bytes in shared memory, `start..start+len` of what `holder` keeps alive.
    pub fn shared(holder: Arc<dyn SharedBytes>, start: usize, len: usize) -> Self {
        assert!(
            start + len <= holder.bytes().len(),
            "shared range outside the buffer"
        );
        Self(Inner::Shared { holder, start, len })
    }
    /// True when the bytes are borrowed from shared memory.
    pub fn is_shared(&self) -> bool {
        matches!(self.0, Inner::Shared { .. })
    }
    /// A copy that no longer holds a shared-memory slot (no copy if already owned).
    pub fn into_owned(self) -> Self {
        match self.0 {
            Inner::Owned(_) => self,
            Inner::Shared { .. } => Self::from(self.as_ref().to_vec()),
        }
    }
}

impl From<Vec<u8>> for ImageData {
    fn from(v: Vec<u8>) -> Self {
        Self(Inner::Owned(Arc::new(v)))
    }
}

impl Deref for ImageData {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match &self.0 {
            Inner::Owned(v) => v,
            Inner::Shared { holder, start, len } => &holder.bytes()[*start..*start + *len],
        }
    }
}

impl AsRef<[u8]> for ImageData {
    fn as_ref(&self) -> &[u8] {
        self
    }
}

impl PartialEq for ImageData {
    fn eq(&self, other: &Self) -> bool {
        self.as_ref() == other.as_ref()
    }
}

impl fmt::Debug for ImageData {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "ImageData({} bytes{})",
            self.len(),
            if self.is_shared() { ", shared" } else { "" }
        )
    }
}

impl Serialize for ImageData {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(self)
    }
}

impl<'de> Deserialize<'de> for ImageData {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = ImageData;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("image bytes")
            }
            fn visit_bytes<E>(self, v: &[u8]) -> Result<ImageData, E> {
                Ok(v.to_vec().into())
            }
            fn visit_byte_buf<E>(self, v: Vec<u8>) -> Result<ImageData, E> {
                Ok(v.into())
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut a: A,
            ) -> Result<ImageData, A::Error> {
                let mut v = Vec::with_capacity(a.size_hint().unwrap_or(0));
                while let Some(b) = a.next_element()? {
                    v.push(b);
                }
                Ok(v.into())
            }
        }
        d.deserialize_byte_buf(V)
    }
}

/// An image as `sensor_msgs/msg/Image` carries it (the header lives in the capture).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Image {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Pixel encoding (`rgb8` for colour, `mono8` for masks).
    pub encoding: Encoding,
    /// Bytes per row.
    pub step: u32,
    /// `step × height` bytes, row-major, top row first.
    pub data: ImageData,
}

impl Image {
    /// Builds an image, checking that the bytes fill the layout.
    pub fn new(layout: ImageLayout, data: impl Into<ImageData>) -> Result<Self, ControlError> {
        let data = data.into();
        layout.validate(data.len())?;
        Ok(Self {
            width: layout.width,
            height: layout.height,
            encoding: layout.encoding,
            step: layout.step,
            data,
        })
    }
    /// The layout without the bytes.
    pub fn layout(&self) -> ImageLayout {
        ImageLayout {
            width: self.width,
            height: self.height,
            encoding: self.encoding,
            step: self.step,
        }
    }
    /// The same image with its bytes owned (frees a shared-memory slot).
    pub fn into_owned(self) -> Self {
        Self {
            data: self.data.into_owned(),
            ..self
        }
    }
}
