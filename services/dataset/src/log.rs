//! [`LogWriter`]: an MCAP writer for skylane's topics (poses, images, JSON records), used
//! by datasets and by the drone's flight logs.
//!
//! Chunk size is the caller's: datasets use large chunks; flight logs use small ones so a
//! power cut loses at most the last chunk (every finished chunk is flushed to the file,
//! and the official readers recover the chunks before a truncation).

use crate::msgs;
use crate::DatasetError;
use serde::Serialize;
use skylane_core::Pose;
use std::collections::BTreeMap;
use std::io::{Seek, Write};
use std::path::{Path, PathBuf};

/// What a topic carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TopicKind {
    /// `foxglove.PoseInFrame` (protobuf).
    PoseInFrame,
    /// `foxglove.RawImage` (protobuf).
    RawImage,
    /// JSON records with this schema name (schemaless JSON in Foxglove's sense).
    Json(&'static str),
}

/// An MCAP writer with skylane's schemas.
pub struct LogWriter<W: Write + Seek> {
    inner: mcap::Writer<W>,
    path: PathBuf,
}

impl<W: Write + Seek> LogWriter<W> {
    /// Starts an MCAP file on `w` (`path` is for error messages) with chunks of about
    /// `chunk_bytes` uncompressed bytes, zstd-compressed.
    pub fn new(w: W, path: &Path, chunk_bytes: u64) -> Result<Self, DatasetError> {
        let inner = mcap::WriteOptions::new()
            .profile("")
            .library(concat!("skylane-dataset/", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(chunk_bytes))
            .create(w)
            .map_err(|e| DatasetError::mcap(path, e))?;
        Ok(Self {
            inner,
            path: path.to_path_buf(),
        })
    }

    fn err(&self, e: mcap::McapError) -> DatasetError {
        DatasetError::mcap(&self.path, e)
    }

    /// Adds a topic; returns its channel id.
    pub fn add_topic(&mut self, topic: &str, kind: TopicKind) -> Result<u16, DatasetError> {
        let (schema, encoding) = match kind {
            TopicKind::PoseInFrame => (msgs::pose_schema(), "protobuf"),
            TopicKind::RawImage => (msgs::image_schema(), "protobuf"),
            TopicKind::Json(name) => (
                (name.to_string(), "jsonschema".to_string(), b"{}".to_vec()),
                "json",
            ),
        };
        let sid = self
            .inner
            .add_schema(&schema.0, &schema.1, &schema.2)
            .map_err(|e| self.err(e))?;
        self.inner
            .add_channel(sid, topic, encoding, &BTreeMap::new())
            .map_err(|e| self.err(e))
    }

    fn write(
        &mut self,
        channel: u16,
        seq: u32,
        t_ns: u64,
        data: &[u8],
    ) -> Result<(), DatasetError> {
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: seq,
            log_time: t_ns,
            publish_time: t_ns,
        };
        self.inner
            .write_to_known_channel(&header, data)
            .map_err(|e| DatasetError::mcap(&self.path, e))
    }

    /// Writes a pose.
    pub fn write_pose(
        &mut self,
        channel: u16,
        seq: u32,
        t_ns: u64,
        pose: &Pose,
    ) -> Result<(), DatasetError> {
        let data = msgs::encode_pose(t_ns, pose);
        self.write(channel, seq, t_ns, &data)
    }

    /// Writes an RGB8 image.
    pub fn write_image(
        &mut self,
        channel: u16,
        seq: u32,
        t_ns: u64,
        img: &image::RgbImage,
    ) -> Result<(), DatasetError> {
        let data = msgs::encode_raw_image(t_ns, img);
        self.write(channel, seq, t_ns, &data)
    }

    /// Writes a JSON record.
    pub fn write_json<T: Serialize>(
        &mut self,
        channel: u16,
        seq: u32,
        t_ns: u64,
        value: &T,
    ) -> Result<(), DatasetError> {
        let data = serde_json::to_vec(value).map_err(|e| DatasetError::Format {
            path: self.path.clone(),
            reason: format!("JSON record: {e}"),
        })?;
        self.write(channel, seq, t_ns, &data)
    }

    /// Writes a metadata record.
    pub fn write_metadata(
        &mut self,
        name: &str,
        entries: BTreeMap<String, String>,
    ) -> Result<(), DatasetError> {
        self.inner
            .write_metadata(&mcap::records::Metadata {
                name: name.to_string(),
                metadata: entries,
            })
            .map_err(|e| DatasetError::mcap(&self.path, e))
    }

    /// Flushes the current chunk to the file.
    pub fn flush(&mut self) -> Result<(), DatasetError> {
        self.inner
            .flush()
            .map_err(|e| DatasetError::mcap(&self.path, e))
    }

    /// Writes the summary and the footer; returns the underlying writer.
    pub fn finish(mut self) -> Result<W, DatasetError> {
        self.inner
            .finish()
            .map_err(|e| DatasetError::mcap(&self.path, e))?;
        Ok(self.inner.into_inner())
    }
}
