//! # skylane-shm
//!
//! The two iceoryx2 channels between the processes on one drone, shared by the controller
//! (which owns the camera) and the inference service (which owns the model):
//!
//! ```text
//! controller ──[ frames:   publish-subscribe, [u8] + FrameHeader, zero-copy loan ]──▶ inference
//!            ◀─[ commands: publish-subscribe, CommandMsg                         ]── inference
//! ```
//!
//! Each publish-subscribe service has an iceoryx2 *event* service of the same name beside
//! it: a sender notifies after each sample, so the receiving side sleeps in the kernel
//! until data arrives ([`FrameReceiver::wait`], [`CommandReceiver::wait`]) instead of
//! spinning. The service names are [`skylane_core::keys::frames_service`] and
//! [`skylane_core::keys::commands_service`]; the payload layouts are versioned through
//! their iceoryx2 type names (`skylane.FrameHeader.v1`, `skylane.CommandMsg.v1`), so a
//! process of another layout is refused when it opens the service.
//!
//! [`open_node`] removes the shared memory of dead nodes (killed processes) before it
//! opens anything, so a restart after `kill -9` works.
//!
//! Each channel admits **one publisher** ([`MAX_PUBLISHERS`]): frames come from the
//! controller alone, commands from the inference alone. A second process that tries to
//! publish — a stale controller or inference still alive, or anything else on the drone —
//! is refused with [`ShmError::PublisherTaken`], naming the channel, instead of mixing its
//! frames or commands into the flight.

mod types;

pub use types::{
    unix_ns, CommandDecodeError, CommandMsg, FrameHeader, FRAME_FORMAT_VERSION, PIXEL_FORMAT_RGB8,
    PROBE_FRAME_SEQ, SHA256_HEX_LEN,
};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use skylane_core::keys;
use std::time::{Duration, Instant};

/// The iceoryx2 service flavour used everywhere: inter-process.
pub type Ipc = ipc::Service;
/// An iceoryx2 node of this flavour (one per process).
pub type IpcNode = Node<Ipc>;

/// A received frame: the header and the pixel bytes, still in shared memory (borrowed, not
/// copied). Dropping it returns the memory to the controller.
pub type FrameSample = Sample<Ipc, [u8], FrameHeader>;
/// A received yaw command.
pub type CommandSample = Sample<Ipc, CommandMsg, ()>;

/// Sizes of the channels. The defaults fit the paper's 512x288 RGB camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelConfig {
    /// Largest frame the frames service carries, bytes (width · height · 3 for RGB8).
    pub max_frame_bytes: usize,
    /// Frames a subscriber buffers before the oldest is overwritten.
    pub frame_buffer: usize,
    /// Commands a subscriber buffers before the oldest is overwritten.
    pub command_buffer: usize,
}

impl Default for ChannelConfig {
    fn default() -> Self {
        Self {
            max_frame_bytes: skylane_core::params::IMAGE_WIDTH as usize
                * skylane_core::params::IMAGE_HEIGHT as usize
                * 3,
            frame_buffer: DEFAULT_FRAME_BUFFER,
            command_buffer: DEFAULT_COMMAND_BUFFER,
        }
    }
}

/// Default subscriber buffer of the frames service (lock-step needs 1; 2 lets the real-time
/// clock publish the next frame while the last is still read).
pub const DEFAULT_FRAME_BUFFER: usize = 2;
/// Default subscriber buffer of the commands service.
pub const DEFAULT_COMMAND_BUFFER: usize = 8;
/// Publishers each channel admits: one (the controller publishes frames, the inference
/// publishes commands). A dead publisher's port is removed by [`open_node`]'s clean-up of
/// dead nodes, so a restarted process gets the channel back; a live second one is refused.
pub const MAX_PUBLISHERS: usize = 1;
/// Longest single kernel wait; between waits the process checks for SIGINT/SIGTERM. It is
/// not a poll period for data: data wakes the waiter at once.
pub const SIGNAL_CHECK_PERIOD: Duration = Duration::from_millis(250);

/// Errors of the shared-memory channels.
#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    /// A service name that iceoryx2 refuses.
    #[error("invalid iceoryx2 name {name:?}: {message}")]
    Name {
        /// The name.
        name: String,
        /// iceoryx2's reason.
        message: String,
    },
    /// iceoryx2 failed (node, service, port creation, loan, send, receive, wait).
    #[error("iceoryx2 {op} failed: {message}")]
    Ipc {
        /// What was being done.
        op: &'static str,
        /// iceoryx2's error, formatted.
        message: String,
    },
    /// A frame larger than the service's maximum.
    #[error("frame of {len} bytes exceeds the frames service's maximum of {max} bytes")]
    FrameTooLarge {
        /// Bytes asked for.
        len: usize,
        /// The maximum.
        max: usize,
    },
    /// The channel already has its one publisher: another live process publishes on it.
    #[error("the iceoryx2 channel {service:?} already has its publisher ({who}); a second one is refused: stop the other process (a stale {who} still running?) and start this one again")]
    PublisherTaken {
        /// The channel's service name.
        service: String,
        /// Whose the channel is (`the controller`, `the inference`).
        who: &'static str,
    },
    /// SIGINT or SIGTERM was received while waiting.
    #[error("termination requested")]
    Terminated,
}

/// Maps a publisher creation error: the channel taken is [`ShmError::PublisherTaken`].
fn publisher_err<'a>(
    op: &'static str,
    service: &'a str,
    who: &'static str,
) -> impl FnOnce(iceoryx2::port::publisher::PublisherCreateError) -> ShmError + 'a {
    move |e| match e {
        iceoryx2::port::publisher::PublisherCreateError::ExceedsMaxSupportedPublishers => {
            ShmError::PublisherTaken {
                service: service.to_string(),
                who,
            }
        }
        e => ipc_err(op)(&e),
    }
}

fn ipc_err(op: &'static str) -> impl FnOnce(&dyn std::fmt::Debug) -> ShmError {
    move |e| ShmError::Ipc {
        op,
        message: format!("{e:?}"),
    }
}

macro_rules! ipc {
    ($op:literal, $e:expr) => {
        $e.map_err(|e| ipc_err($op)(&e))
    };
}

fn service_name(name: &str) -> Result<ServiceName, ShmError> {
    ServiceName::new(name).map_err(|e| ShmError::Name {
        name: name.to_string(),
        message: format!("{e:?}"),
    })
}

/// Creates an iceoryx2 node named `name` after removing the stale resources of dead nodes
/// (processes that were killed without cleaning up). Returns the node and how many dead
/// nodes were cleaned.
pub fn open_node(name: &str) -> Result<(Node<Ipc>, u64), ShmError> {
    let node_name = NodeName::new(name).map_err(|e| ShmError::Name {
        name: name.to_string(),
        message: format!("{e:?}"),
    })?;
    // iceoryx2 logs to stderr on its own; keep it to errors (e.g. not "no config file").
    set_log_level(LogLevel::Error);
    let node = ipc!(
        "node creation",
        NodeBuilder::new().name(&node_name).create::<Ipc>()
    )?;
    // Installs iceoryx2's SIGINT/SIGTERM handlers now (they are installed on first use), so
    // a signal from here on ends the process's loops cleanly instead of killing it.
    let _ = node.wait(Duration::ZERO);
    let cleaned = node.try_cleanup_dead_nodes();
    if cleaned.cleanups > 0 || cleaned.failed_cleanups > 0 {
        tracing::info!(
            cleaned = cleaned.cleanups,
            failed = cleaned.failed_cleanups,
            "removed shared memory of dead iceoryx2 nodes"
        );
    }
    Ok((node, cleaned.cleanups))
}

/// `Err(Terminated)` once SIGINT/SIGTERM has been received by this process (iceoryx2's
/// nodes catch them so that ports are released cleanly). iceoryx2 reports a signal once:
/// callers must stop on the first `Err`.
pub fn check_termination(node: &Node<Ipc>) -> Result<(), ShmError> {
    node.wait(Duration::ZERO).map_err(|_| ShmError::Terminated)
}

/// `now + timeout`, saturating far in the future for huge timeouts (`Duration::MAX`).
fn deadline_after(timeout: Duration) -> Instant {
    let now = Instant::now();
    now.checked_add(timeout)
        .unwrap_or_else(|| now + Duration::from_secs(100 * 365 * 24 * 3600))
}

/// Waits on `listener` until it is notified or `timeout` passes, waking at least every
/// [`SIGNAL_CHECK_PERIOD`] to check for termination. Returns whether it was notified.
fn wait_event(
    node: &Node<Ipc>,
    listener: &Listener<Ipc>,
    timeout: Duration,
) -> Result<bool, ShmError> {
    let deadline = deadline_after(timeout);
    loop {
        check_termination(node)?;
        let now = Instant::now();
        if now >= deadline {
            return Ok(false);
        }
        let slice = (deadline - now).min(SIGNAL_CHECK_PERIOD);
        let mut woke = false;
        match listener.timed_wait(|_| woke = true, slice) {
            Ok(_) => {}
            // An interrupted wait is re-checked for termination at the top of the loop.
            Err(e) => tracing::debug!(error = ?e, "listener wait interrupted"),
        }
        if woke {
            return Ok(true);
        }
    }
}

fn event_service(
    node: &Node<Ipc>,
    name: &ServiceName,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, ShmError> {
    ipc!(
        "event service open/create",
        node.service_builder(name)
            .event()
            .max_notifiers(4)
            .max_listeners(4)
            .open_or_create()
    )
}

type FrameService =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], FrameHeader>;
type CommandService =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, CommandMsg, ()>;

fn frame_service(
    node: &Node<Ipc>,
    name: &ServiceName,
    cfg: &ChannelConfig,
) -> Result<FrameService, ShmError> {
    ipc!(
        "frames service open/create",
        node.service_builder(name)
            .publish_subscribe::<[u8]>()
            .user_header::<FrameHeader>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(cfg.frame_buffer)
            .subscriber_max_borrowed_samples(2)
            .history_size(0)
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(4)
            .open_or_create()
    )
}

fn command_service(
    node: &Node<Ipc>,
    name: &ServiceName,
    cfg: &ChannelConfig,
) -> Result<CommandService, ShmError> {
    ipc!(
        "commands service open/create",
        node.service_builder(name)
            .publish_subscribe::<CommandMsg>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(cfg.command_buffer)
            .history_size(0)
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(4)
            .open_or_create()
    )
}

/// The controller's end of the frames channel: loans frame memory, publishes, notifies.
pub struct FrameSender {
    publisher: Publisher<Ipc, [u8], FrameHeader>,
    notifier: Notifier<Ipc>,
    max_bytes: usize,
}

impl std::fmt::Debug for FrameSender {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameSender")
            .field("max_bytes", &self.max_bytes)
            .finish()
    }
}

impl FrameSender {
    /// Opens (or creates) the frames service named `service` and a publisher on it.
    pub fn open(node: &Node<Ipc>, service: &str, cfg: &ChannelConfig) -> Result<Self, ShmError> {
        let name = service_name(service)?;
        let svc = frame_service(node, &name, cfg)?;
        let publisher = svc
            .publisher_builder()
            .initial_max_slice_len(cfg.max_frame_bytes)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(2)
            .create()
            .map_err(publisher_err(
                "frames publisher creation",
                service,
                "the controller",
            ))?;
        let notifier = ipc!(
            "frames notifier creation",
            event_service(node, &name)?.notifier_builder().create()
        )?;
        Ok(Self {
            publisher,
            notifier,
            max_bytes: cfg.max_frame_bytes,
        })
    }

    /// Opens the frames service of drone `drone_id` ([`keys::frames_service`]).
    pub fn for_drone(
        node: &Node<Ipc>,
        drone_id: &str,
        cfg: &ChannelConfig,
    ) -> Result<Self, ShmError> {
        Self::open(node, &keys::frames_service(drone_id), cfg)
    }

    /// Loans `len` bytes of shared memory, lets `fill` write the pixels in place (the
    /// camera renders straight into the loan: zero-copy), then publishes and notifies.
    /// `fill` receives zeroed memory. Returns the number of subscribers reached.
    pub fn send_with<E>(
        &self,
        header: FrameHeader,
        len: usize,
        fill: impl FnOnce(&mut [u8]) -> Result<(), E>,
    ) -> Result<Result<usize, E>, ShmError> {
        if len > self.max_bytes {
            return Err(ShmError::FrameTooLarge {
                len,
                max: self.max_bytes,
            });
        }
        let sample = ipc!("frame loan", self.publisher.loan_slice_uninit(len))?;
        let mut sample = sample.write_from_fn(|_| 0u8);
        *sample.user_header_mut() = header;
        if let Err(e) = fill(sample.payload_mut()) {
            return Ok(Err(e));
        }
        let n = ipc!("frame send", sample.send())?;
        ipc!("frames notify", self.notifier.notify())?;
        Ok(Ok(n))
    }

    /// Publishes a frame whose pixels are already in memory (one copy into the loan).
    pub fn send_copy(&self, header: FrameHeader, pixels: &[u8]) -> Result<usize, ShmError> {
        if pixels.len() > self.max_bytes {
            return Err(ShmError::FrameTooLarge {
                len: pixels.len(),
                max: self.max_bytes,
            });
        }
        let sample = ipc!("frame loan", self.publisher.loan_slice_uninit(pixels.len()))?;
        let mut sample = sample.write_from_slice(pixels);
        *sample.user_header_mut() = header;
        let n = ipc!("frame send", sample.send())?;
        ipc!("frames notify", self.notifier.notify())?;
        Ok(n)
    }
}

/// The inference service's end of the frames channel.
pub struct FrameReceiver {
    subscriber: Subscriber<Ipc, [u8], FrameHeader>,
    listener: Listener<Ipc>,
}

impl std::fmt::Debug for FrameReceiver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameReceiver").finish_non_exhaustive()
    }
}

impl FrameReceiver {
    /// Opens (or creates) the frames service named `service` and a subscriber on it.
    pub fn open(node: &Node<Ipc>, service: &str, cfg: &ChannelConfig) -> Result<Self, ShmError> {
        let name = service_name(service)?;
        let svc = frame_service(node, &name, cfg)?;
        let subscriber = ipc!(
            "frames subscriber creation",
            svc.subscriber_builder()
                .buffer_size(cfg.frame_buffer)
                .create()
        )?;
        let listener = ipc!(
            "frames listener creation",
            event_service(node, &name)?.listener_builder().create()
        )?;
        Ok(Self {
            subscriber,
            listener,
        })
    }

    /// Opens the frames service of drone `drone_id` ([`keys::frames_service`]).
    pub fn for_drone(
        node: &Node<Ipc>,
        drone_id: &str,
        cfg: &ChannelConfig,
    ) -> Result<Self, ShmError> {
        Self::open(node, &keys::frames_service(drone_id), cfg)
    }

    /// The next frame already received, without waiting.
    pub fn try_receive(&self) -> Result<Option<FrameSample>, ShmError> {
        ipc!("frame receive", self.subscriber.receive())
    }

    /// The newest frame received (older buffered frames are dropped), without waiting.
    pub fn try_receive_latest(&self) -> Result<Option<FrameSample>, ShmError> {
        let mut last = None;
        while let Some(s) = self.try_receive()? {
            last = Some(s);
        }
        Ok(last)
    }

    /// Sleeps until a frame arrives or `timeout` passes (no spinning: the kernel wakes the
    /// process on the controller's notification). `Ok(None)` on timeout.
    pub fn wait(
        &self,
        node: &Node<Ipc>,
        timeout: Duration,
    ) -> Result<Option<FrameSample>, ShmError> {
        let deadline = deadline_after(timeout);
        loop {
            if let Some(s) = self.try_receive()? {
                // Consume pending notifications so the next wait sleeps.
                let _ = self.listener.try_wait(|_| {});
                return Ok(Some(s));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || !wait_event(node, &self.listener, left)? {
                return self.try_receive();
            }
        }
    }
}

/// The inference service's end of the commands channel.
pub struct CommandSender {
    publisher: Publisher<Ipc, CommandMsg, ()>,
    notifier: Notifier<Ipc>,
}

impl std::fmt::Debug for CommandSender {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CommandSender").finish_non_exhaustive()
    }
}

impl CommandSender {
    /// Opens (or creates) the commands service named `service` and a publisher on it.
    pub fn open(node: &Node<Ipc>, service: &str, cfg: &ChannelConfig) -> Result<Self, ShmError> {
        let name = service_name(service)?;
        let svc = command_service(node, &name, cfg)?;
        let publisher = svc.publisher_builder().create().map_err(publisher_err(
            "commands publisher creation",
            service,
            "the inference",
        ))?;
        let notifier = ipc!(
            "commands notifier creation",
            event_service(node, &name)?.notifier_builder().create()
        )?;
        Ok(Self {
            publisher,
            notifier,
        })
    }

    /// Opens the commands service of drone `drone_id` ([`keys::commands_service`]).
    pub fn for_drone(
        node: &Node<Ipc>,
        drone_id: &str,
        cfg: &ChannelConfig,
    ) -> Result<Self, ShmError> {
        Self::open(node, &keys::commands_service(drone_id), cfg)
    }

    /// Publishes a command and notifies the controller.
    pub fn send(&self, msg: CommandMsg) -> Result<usize, ShmError> {
        let sample = ipc!("command loan", self.publisher.loan_uninit())?;
        let n = ipc!("command send", sample.write_payload(msg).send())?;
        ipc!("commands notify", self.notifier.notify())?;
        Ok(n)
    }
}

/// The controller's end of the commands channel.
pub struct CommandReceiver {
    subscriber: Subscriber<Ipc, CommandMsg, ()>,
    listener: Listener<Ipc>,
}

impl std::fmt::Debug for CommandReceiver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CommandReceiver").finish_non_exhaustive()
    }
}

impl CommandReceiver {
    /// Opens (or creates) the commands service named `service` and a subscriber on it.
    pub fn open(node: &Node<Ipc>, service: &str, cfg: &ChannelConfig) -> Result<Self, ShmError> {
        let name = service_name(service)?;
        let svc = command_service(node, &name, cfg)?;
        let subscriber = ipc!(
            "commands subscriber creation",
            svc.subscriber_builder()
                .buffer_size(cfg.command_buffer)
                .create()
        )?;
        let listener = ipc!(
            "commands listener creation",
            event_service(node, &name)?.listener_builder().create()
        )?;
        Ok(Self {
            subscriber,
            listener,
        })
    }

    /// Opens the commands service of drone `drone_id` ([`keys::commands_service`]).
    pub fn for_drone(
        node: &Node<Ipc>,
        drone_id: &str,
        cfg: &ChannelConfig,
    ) -> Result<Self, ShmError> {
        Self::open(node, &keys::commands_service(drone_id), cfg)
    }

    /// The next command already received, without waiting.
    pub fn try_receive(&self) -> Result<Option<CommandMsg>, ShmError> {
        Ok(ipc!("command receive", self.subscriber.receive())?.map(|s| *s.payload()))
    }

    /// Sleeps until a command arrives or `timeout` passes. `Ok(None)` on timeout.
    pub fn wait(
        &self,
        node: &Node<Ipc>,
        timeout: Duration,
    ) -> Result<Option<CommandMsg>, ShmError> {
        let deadline = deadline_after(timeout);
        loop {
            if let Some(c) = self.try_receive()? {
                let _ = self.listener.try_wait(|_| {});
                return Ok(Some(c));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || !wait_event(node, &self.listener, left)? {
                return self.try_receive();
            }
        }
    }

    /// Spins (no kernel wait) until a command arrives or `timeout` passes; only for the
    /// benchmark's spinning reference, never on a drone.
    pub fn spin(&self, timeout: Duration) -> Result<Option<CommandMsg>, ShmError> {
        let deadline = deadline_after(timeout);
        loop {
            if let Some(c) = self.try_receive()? {
                return Ok(Some(c));
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
            std::hint::spin_loop();
        }
    }
}

impl FrameReceiver {
    /// Spins (no kernel wait) until a frame arrives or `timeout` passes; only for the
    /// benchmark's spinning reference, never on a drone.
    pub fn spin(&self, timeout: Duration) -> Result<Option<FrameSample>, ShmError> {
        let deadline = deadline_after(timeout);
        loop {
            if let Some(s) = self.try_receive()? {
                return Ok(Some(s));
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
            std::hint::spin_loop();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unique(prefix: &str) -> String {
        format!(
            "{prefix}-{}-{}",
            std::process::id(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos())
                .unwrap_or(0)
        )
    }

    #[test]
    fn frame_and_command_round_trip() {
        let id = unique("shmtest");
        let (node, _) = open_node("shm-test").expect("node");
        let cfg = ChannelConfig {
            max_frame_bytes: 4 * 3 * 3,
            ..ChannelConfig::default()
        };
        let rx = FrameReceiver::for_drone(&node, &id, &cfg).expect("rx");
        let tx = FrameSender::for_drone(&node, &id, &cfg).expect("tx");
        let h = FrameHeader::rgb8(7, 1.5, 4, 3);
        let sent = tx
            .send_with(h, 36, |px: &mut [u8]| {
                for (i, p) in px.iter_mut().enumerate() {
                    *p = i as u8;
                }
                Ok::<(), ()>(())
            })
            .expect("send")
            .expect("fill");
        assert_eq!(sent, 1);
        let f = rx
            .wait(&node, Duration::from_secs(2))
            .expect("wait")
            .expect("frame");
        assert_eq!(f.user_header().seq, 7);
        assert_eq!(f.user_header().width, 4);
        assert_eq!(f.payload().len(), 36);
        assert_eq!(f.payload()[35], 35);
        assert!(matches!(
            tx.send_copy(h, &[0u8; 37]),
            Err(ShmError::FrameTooLarge { len: 37, .. })
        ));

        let crx = CommandReceiver::for_drone(&node, &id, &cfg).expect("crx");
        let ctx = CommandSender::for_drone(&node, &id, &cfg).expect("ctx");
        assert!(crx
            .wait(&node, Duration::from_millis(20))
            .expect("wait")
            .is_none());
        let cmd = skylane_core::wire::YawCommand {
            format_version: skylane_core::wire::YAW_COMMAND_VERSION,
            frame_seq: 7,
            yaw_rad: -0.25,
            model_sha256: "ab".repeat(32),
            compute_us: 1234,
        };
        ctx.send(CommandMsg::from_command(&cmd, None))
            .expect("send");
        let got = crx
            .wait(&node, Duration::from_secs(2))
            .expect("wait")
            .expect("cmd");
        assert_eq!(got.to_command().expect("decode"), cmd);
    }

    #[test]
    fn each_channel_admits_one_publisher_and_a_second_is_refused_clearly() {
        let id = unique("shmone");
        let cfg = ChannelConfig {
            max_frame_bytes: 12,
            ..ChannelConfig::default()
        };
        // Two nodes: what two processes of one drone would hold.
        let (controller, _) = open_node("shm-one-a").expect("node a");
        let (stale, _) = open_node("shm-one-b").expect("node b");
        let _frames = FrameSender::for_drone(&controller, &id, &cfg).expect("first frames");
        let e = FrameSender::for_drone(&stale, &id, &cfg).expect_err("second frames publisher");
        assert!(
            matches!(
                &e,
                ShmError::PublisherTaken {
                    who: "the controller",
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains(&keys::frames_service(&id)), "{e}");
        let _cmds = CommandSender::for_drone(&controller, &id, &cfg).expect("first commands");
        let e = CommandSender::for_drone(&stale, &id, &cfg).expect_err("second commands");
        assert!(
            matches!(
                &e,
                ShmError::PublisherTaken {
                    who: "the inference",
                    ..
                }
            ),
            "{e}"
        );
        // Subscribers are not limited to one.
        let _rx = FrameReceiver::for_drone(&stale, &id, &cfg).expect("subscriber");
        // Once the first publisher is gone, the channel takes a new one.
        drop(_frames);
        let _again = FrameSender::for_drone(&stale, &id, &cfg).expect("publisher again");
    }
}
