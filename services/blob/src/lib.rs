//! The IR blob camera driver (`trackbus-blob`): frames from a V4L2
//! camera, image files or a simulated camera, the image pipeline of seed
//! 001 (threshold, morphology, connected components, sub-pixel centroids,
//! blob count), LED identity kept from frame to frame, raw `Blobs` samples.
//!
//! - [`frame`]: the 8-bit grey frame;
//! - [`pipeline`]: threshold, labelling, morphology, centroids;
//! - [`identity`]: which blob is which LED, frame after frame;
//! - [`image`]: PGM and PNG files;

pub mod driver;
pub mod frame;
pub mod identity;
pub mod image;
pub mod pipeline;
pub mod sim;
pub mod source;
pub mod v4l2;
