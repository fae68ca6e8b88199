//! Several renderers of one world rendering a known sequence of poses together.
//!
//! On a CPU driver (lavapipe) one renderer cannot keep the machine's cores busy: the
//! submitting thread bins a frame's triangles while the driver's rasterizer threads wait,
//! then waits for them in turn, because the read-back copy of a frame runs inside the
//! submission. A [`RendererPool`] holds one [`Renderer`] per worker, each with its own
//! device, on its own thread: while one worker bins its frame, another's is rasterized.
//!
//! Data flow: `poses[i]` goes to worker `i % n`, which renders its share in order with
//! [`Renderer::render_sequence`] and hands each frame to a short queue of its own; the
//! calling thread takes frame `i` from worker `i % n` and gives it to the sink, so frames
//! reach the sink in order. Every frame equals what a single [`Renderer::render`] gives for
//! its pose (a renderer's frame depends on the pose alone).

use crate::error::{Result, SimError};
use crate::render::{RenderConfig, Renderer};
use crate::world::World;
use image::RgbImage;
use skylane_core::Pose;
use std::sync::mpsc;

/// Renderers a pool uses by default. Two on the 2-core development machine: Landscape at
/// 512x288 went from 51–65 to 70–77 frames per second and Blocks from 166 to 185–188
/// (`skylane bench sim`); three were no faster than two.
pub const DEFAULT_POOL_RENDERERS: usize = 2;

/// Rendered frames a worker may hold ready for the caller (each one image in memory).
const WORKER_QUEUE_FRAMES: usize = 1;

/// Renderers of one world, each with its own device, rendering a sequence side by side.
pub struct RendererPool {
    renderers: Vec<Renderer>,
}

impl RendererPool {
    /// `renderers` renderers of `world` at `width` x `height` with the default
    /// [`RenderConfig`]. Refuses zero renderers.
    pub fn new(world: &World, width: u32, height: u32, renderers: usize) -> Result<Self> {
        Self::with_config(world, width, height, RenderConfig::default(), renderers)
    }

    /// As [`RendererPool::new`], with a render configuration.
    pub fn with_config(
        world: &World,
        width: u32,
        height: u32,
        config: RenderConfig,
        renderers: usize,
    ) -> Result<Self> {
        if renderers == 0 {
            return Err(SimError::Config(
                "a renderer pool needs at least one renderer".into(),
            ));
        }
        let renderers = (0..renderers)
            .map(|_| Renderer::with_config(world, width, height, config.clone()))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { renderers })
    }

    /// The first renderer (all are alike: same world, size, configuration and adapter), for
    /// the pool's adapter name and configuration.
    pub fn first(&self) -> &Renderer {
        &self.renderers[0]
    }

    /// Renders the frames of `poses` and hands each to `sink` with its index, in order, as
    /// [`Renderer::render_sequence`] does. On an error (a renderer's or the sink's) the
    /// workers stop and the error is returned; no frame after the failing one reaches the
    /// sink (frames just before it may not either: they are rendered ahead).
    pub fn render_sequence<F>(&mut self, poses: &[Pose], mut sink: F) -> Result<()>
    where
        F: FnMut(usize, RgbImage) -> Result<()>,
    {
        let n = self.renderers.len();
        if n == 1 || poses.len() < 2 {
            return self.renderers[0].render_sequence(poses, sink);
        }
        std::thread::scope(|scope| {
            let mut queues = Vec::with_capacity(n);
            let mut workers = Vec::with_capacity(n);
            for (k, renderer) in self.renderers.iter_mut().enumerate() {
                let (tx, rx) = mpsc::sync_channel::<Result<RgbImage>>(WORKER_QUEUE_FRAMES);
                queues.push(rx);
                let share: Vec<Pose> = poses.iter().skip(k).step_by(n).copied().collect();
                workers.push(scope.spawn(move || {
                    let r = renderer.render_sequence(&share, |_, image| {
                        // The caller stopped taking frames (an error elsewhere): stop too.
                        tx.send(Ok(image))
                            .map_err(|_| SimError::Render("the pool's caller stopped".into()))
                    });
                    if let Err(e) = r {
                        let _ = tx.send(Err(e));
                    }
                }));
            }
            let mut result = Ok(());
            for i in 0..poses.len() {
                let frame = match queues[i % n].recv() {
                    Ok(frame) => frame,
                    Err(_) => Err(SimError::Render(format!(
                        "renderer {} of the pool stopped before frame {i}",
                        i % n
                    ))),
                };
                if let Err(e) = frame.and_then(|image| sink(i, image)) {
                    result = Err(e);
                    break;
                }
            }
            // Workers blocked on a full queue see it closed and stop.
            drop(queues);
            for (k, w) in workers.into_iter().enumerate() {
                if w.join().is_err() && result.is_ok() {
                    result = Err(SimError::Render(format!(
                        "renderer {k} of the pool panicked"
                    )));
                }
            }
            result
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{envelope, FlightConfig};
    use nalgebra::Point2;
    use skylane_core::{Route, WorldKind, WorldSpec};

    fn route(kind: WorldKind) -> Route {
        Route::new(
            "pool",
            WorldSpec { kind, seed: 3 },
            vec![
                Point2::new(0.0, 0.0),
                Point2::new(0.0, 30.0),
                Point2::new(20.0, 40.0),
            ],
        )
        .expect("route")
    }

    fn poses(route: &Route, n: usize) -> Vec<Pose> {
        let path = &envelope::plan(route, 2, 7)[1];
        let frames = envelope::fly(route, path, &FlightConfig::for_route(route)).expect("fly");
        // Spread along the path so the shadow map recentres between frames.
        let step = (frames.len() / n).max(1);
        frames
            .iter()
            .step_by(step)
            .take(n)
            .map(|f| f.pose)
            .collect()
    }

    #[test]
    fn pool_frames_equal_single_renders_in_order() {
        for kind in [WorldKind::Blocks, WorldKind::Landscape] {
            let route = route(kind);
            let world = World::generate(&route).expect("world");
            let poses = poses(&route, 7);
            let mut single = Renderer::new(&world, 64, 36).expect("renderer");
            let want: Vec<RgbImage> = poses
                .iter()
                .map(|p| single.render(p).expect("render"))
                .collect();
            for n in [2, 3] {
                let mut pool = RendererPool::new(&world, 64, 36, n).expect("pool");
                let mut got = Vec::new();
                pool.render_sequence(&poses, |i, img| {
                    got.push((i, img));
                    Ok(())
                })
                .expect("sequence");
                let order: Vec<usize> = got.iter().map(|(i, _)| *i).collect();
                assert_eq!(order, (0..poses.len()).collect::<Vec<_>>(), "{kind} n={n}");
                for (i, img) in got {
                    assert!(img == want[i], "{kind} n={n}: frame {i} differs");
                }
            }
        }
    }

    #[test]
    fn errors_stop_the_pool_after_the_frames_before_them() {
        let route = route(WorldKind::Blocks);
        let world = World::generate(&route).expect("world");
        let mut poses = poses(&route, 6);
        poses[3].yaw = f64::NAN;
        let mut pool = RendererPool::new(&world, 32, 18, 2).expect("pool");
        let mut seen = Vec::new();
        let e = pool
            .render_sequence(&poses, |i, _| {
                seen.push(i);
                Ok(())
            })
            .expect_err("a non-finite pose is refused");
        assert!(matches!(e, SimError::NonFinitePose(_)), "{e}");
        // In order, and nothing from the failing frame on.
        assert!(
            seen.len() <= 3 && seen.iter().enumerate().all(|(k, &i)| k == i),
            "{seen:?}"
        );
        // The sink's own error stops it too, and the pool renders again afterwards.
        let poses = self::poses(&route, 6);
        let mut count = 0;
        let e = pool
            .render_sequence(&poses, |i, _| {
                count += 1;
                if i == 2 {
                    Err(SimError::Render("sink full".into()))
                } else {
                    Ok(())
                }
            })
            .expect_err("the sink's error");
        assert!(e.to_string().contains("sink full"), "{e}");
        assert_eq!(count, 3);
        let mut again = 0;
        pool.render_sequence(&poses, |_, _| {
            again += 1;
            Ok(())
        })
        .expect("renders after an error");
        assert_eq!(again, poses.len());
        assert!(RendererPool::new(&world, 32, 18, 0).is_err());
    }
}
