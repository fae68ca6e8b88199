//! The built-in simulator: Blocks and Landscape worlds, camera, flight, envelope datasets (under construction).
