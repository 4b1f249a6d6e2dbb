//! Pictures: PNG images, line charts of training logs ([`plot`]) and shaded previews of
//! meshes. Everything here is presentation: no model math.
pub mod font;
mod image;
pub mod mesh;
pub mod plot;

pub use image::{Image, Rect};
pub use mesh::{contact_sheet, fit_view, render_views, View};
pub use plot::{line_chart, plot_log_csv, ChartOptions, Series};
