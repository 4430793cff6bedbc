//! calcmesh pictures, with no system dependency (no fonts, no GPU): an RGB [`Canvas`]
//! with lines and text from a built-in bitmap [`font`], PNG output; CT [`slice`] views in
//! the radiological convention with a display [`Window`], mask outlines and mesh
//! cross-sections; a z-buffered triangle [`render`]er for 3-D views of meshes; and
//! [`chart`]s (histograms, bar charts, legends) for reports.
//!
//! ```
//! use calcmesh_mesh::{Affine, Volume};
//! use calcmesh_viz::{render_slice, outline_mask, Plane, Window, colors};
//! let ct = Volume::from_fn([32, 32, 8], Affine::IDENTITY, |i, j, _| if (i as i32 - 16).pow(2) + (j as i32 - 16).pow(2) < 64 { 400.0f32 } else { -100.0 });
//! let mask = ct.map(|v| u8::from(v > 200.0));
//! let (mut pic, view) = render_slice(&ct, Plane::Axial, 4, Window::CARDIAC, 2);
//! assert!(outline_mask(&mut pic, &view, &mask, colors::RED) > 0);
//! assert!(pic.encode_png().unwrap().starts_with(&[0x89, b'P', b'N', b'G']));
//! ```

pub mod canvas;
pub mod chart;
pub mod figures;
pub mod font;
pub mod render;
pub mod slice;

pub use canvas::{colors, Canvas, Rgb};
pub use render::{render, Camera, Scene};
pub use slice::{
    direction_letters, draw_edge_letters, draw_scale_bar, draw_section, fill_mask, outline_mask, render_oblique,
    render_slice, ObliqueView, Plane, SliceView, View, Window,
};

/// Errors of picture output.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum VizError {
    /// A picture with no pixels cannot be written.
    #[error("cannot encode a {width}×{height} picture: it has no pixels")]
    Empty {
        /// Width.
        width: usize,
        /// Height.
        height: usize,
    },
    /// The PNG encoder failed.
    #[error("PNG encoding failed: {0}")]
    Png(String),
    /// Writing the file failed.
    #[error(transparent)]
    Io(#[from] calcmesh_io::IoError),
}
