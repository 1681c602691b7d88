//! How every corra process opens the shared-memory services: one place for the QoS (which
//! must match exactly between creator and opener) and for node creation with iceoryx2's own
//! signal handlers disabled (they would replace signal-hook's and SIGTERM would no longer
//! stop the process).

use core::fmt::Debug;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

/// The service type every corra process uses (inter-process, not thread-safe ports).
pub type Svc = ipc::Service;
pub type Pub<T> = Publisher<Svc, T, ()>;
pub type Sub<T> = Subscriber<Svc, T, ()>;

/// Most publishers on one service (health has one per process; restarts need headroom).
pub const MAX_PUBLISHERS: usize = 8;
/// Most subscribers on one service (controller, bridge, simulator, monitors, tests).
pub const MAX_SUBSCRIBERS: usize = 16;
/// Most nodes on one service.
pub const MAX_NODES: usize = 32;

/// An error opening shared memory, with what was being opened.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IpcError(pub String);

impl core::fmt::Display for IpcError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for IpcError {}

fn err(what: &str, e: impl Debug) -> IpcError {
    IpcError(format!("{what}: {e:?}"))
}

/// An iceoryx2 configuration with the given file prefix and root path (both from the
/// corra config, so parallel test runs and the vehicle's services never meet).
pub fn config(prefix: &str, root_path: &str) -> Result<Config, IpcError> {
    let mut cfg = Config::default();
    cfg.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| {
        err(
            &format!("iceoryx2 prefix {prefix:?} is not a valid file name"),
            e,
        )
    })?;
    let root = Path::new(root_path.as_bytes()).map_err(|e| {
        err(
            &format!("iceoryx2 root path {root_path:?} is not a valid path"),
            e,
        )
    })?;
    cfg.global.set_root_path(&root);
    Ok(cfg)
}

/// A node named `name`, with iceoryx2's signal handling disabled.
pub fn node(name: &str, cfg: &Config) -> Result<Node<Svc>, IpcError> {
    let node_name = NodeName::new(name).map_err(|e| err(&format!("node name {name:?}"), e))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| err(&format!("creating iceoryx2 node {name:?}"), e))
}

/// Opens (or creates) a "latest value" publish-subscribe service: history 1, subscriber
/// buffer 1, safe overflow, so a subscriber always sees only the newest sample and a
/// publisher never blocks.
pub fn latest_service<T: Debug + ZeroCopySend + 'static>(
    node: &Node<Svc>,
    service: &str,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, T, ()>, IpcError> {
    let name: ServiceName = service
        .try_into()
        .map_err(|e| err(&format!("service name {service:?}"), e))?;
    node.service_builder(&name)
        .publish_subscribe::<T>()
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .enable_safe_overflow(true)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(|e| err(&format!("opening service {service:?}"), e))
}

/// A publisher on a "latest value" service.
pub fn publisher<T: Debug + ZeroCopySend + 'static>(
    node: &Node<Svc>,
    service: &str,
) -> Result<Pub<T>, IpcError> {
    latest_service::<T>(node, service)?
        .publisher_builder()
        .create()
        .map_err(|e| err(&format!("creating publisher on {service:?}"), e))
}

/// A subscriber on a "latest value" service.
pub fn subscriber<T: Debug + ZeroCopySend + 'static>(
    node: &Node<Svc>,
    service: &str,
) -> Result<Sub<T>, IpcError> {
    latest_service::<T>(node, service)?
        .subscriber_builder()
        .create()
        .map_err(|e| err(&format!("creating subscriber on {service:?}"), e))
}

/// Takes the newest sample, if any, by copy. A receive error (e.g. while connecting to a
/// newly started publisher) counts as "nothing new", never as fatal.
pub fn take_latest<T: Debug + ZeroCopySend + Copy + 'static>(sub: &Sub<T>) -> Option<T> {
    let mut newest = None;
    // With buffer size 1 this loops at most once per publisher.
    while let Ok(Some(sample)) = sub.receive() {
        newest = Some(*sample.payload());
    }
    newest
}

/// CLOCK_MONOTONIC now, ns: the clock all processes on a host share.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes into the valid, exclusive timespec passed to it.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}
