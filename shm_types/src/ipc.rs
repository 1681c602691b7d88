//! How every corra process opens the shared-memory services: one place for the QoS (which
//! must match exactly between creator and opener) and for node creation with iceoryx2's own
//! signal handlers disabled (they would replace signal-hook's and SIGTERM would no longer
//! stop the process).

use core::fmt::Debug;
use iceoryx2::node::{NodeCreationFailure, NodeListFailure};
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::service_name::ServiceNameError;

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

pub use crate::path_limits::{
    CONNECTION_NAME_FIXED_LEN, MAX_ID_DIGITS, MAX_PATH_LEN, MAX_ROOT_AND_PREFIX_LEN, root_path_len,
};

/// An error opening shared memory: the variant names what was being opened, the source
/// is iceoryx2's own error.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("iceoryx2 prefix {prefix:?} is not a valid file name")]
    Prefix {
        prefix: String,
        #[source]
        source: SemanticStringError,
    },
    #[error("iceoryx2 root path {root_path:?} is not a valid path")]
    RootPath {
        root_path: String,
        #[source]
        source: SemanticStringError,
    },
    #[error("node name {name:?}")]
    NodeName {
        name: String,
        #[source]
        source: SemanticStringError,
    },
    #[error("creating iceoryx2 node {name:?}")]
    Node {
        name: String,
        #[source]
        source: NodeCreationFailure,
    },
    #[error("service name {service:?}")]
    ServiceName {
        service: String,
        #[source]
        source: ServiceNameError,
    },
    #[error("opening service {service:?}")]
    Service {
        service: String,
        #[source]
        source: PublishSubscribeOpenOrCreateError,
    },
    #[error("creating publisher on {service:?}")]
    Publisher {
        service: String,
        #[source]
        source: PublisherCreateError,
    },
    #[error("creating subscriber on {service:?}")]
    Subscriber {
        service: String,
        #[source]
        source: SubscriberCreateError,
    },
    #[error("listing the iceoryx2 nodes")]
    ListNodes {
        #[source]
        source: NodeListFailure,
    },
    /// The source is iceoryx2's `NamedConceptRemoveError`, boxed: iceoryx2 does not
    /// re-export the type (it lives in iceoryx2_cal, not a dependency of this crate).
    #[error("removing the iceoryx2 global management segment")]
    RemoveGlobalMgmt {
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// An iceoryx2 configuration with the given file prefix and root path (both from the
/// corra config, so parallel test runs and the vehicle's services never meet).
pub fn config(prefix: &str, root_path: &str) -> Result<Config, IpcError> {
    let mut cfg = Config::default();
    cfg.global.prefix = FileName::new(prefix.as_bytes()).map_err(|source| IpcError::Prefix {
        prefix: prefix.to_string(),
        source,
    })?;
    let root = Path::new(root_path.as_bytes()).map_err(|source| IpcError::RootPath {
        root_path: root_path.to_string(),
        source,
    })?;
    cfg.global.set_root_path(&root);
    Ok(cfg)
}

/// A node named `name`, with iceoryx2's signal handling disabled.
pub fn node(name: &str, cfg: &Config) -> Result<Node<Svc>, IpcError> {
    let node_name = NodeName::new(name).map_err(|source| IpcError::NodeName {
        name: name.to_string(),
        source,
    })?;
    NodeBuilder::new()
        .name(&node_name)
        .config(cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|source| IpcError::Node {
            name: name.to_string(),
            source,
        })
}

/// Opens (or creates) a "latest value" publish-subscribe service: history 1, subscriber
/// buffer 1, safe overflow, so a subscriber always sees only the newest sample and a
/// publisher never blocks.
pub fn latest_service<T: Debug + ZeroCopySend + 'static>(
    node: &Node<Svc>,
    service: &str,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, T, ()>, IpcError> {
    let name: ServiceName = service.try_into().map_err(|source| IpcError::ServiceName {
        service: service.to_string(),
        source,
    })?;
    node.service_builder(&name)
        .publish_subscribe::<T>()
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .enable_safe_overflow(true)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(|source| IpcError::Service {
            service: service.to_string(),
            source,
        })
}

/// A publisher on a "latest value" service.
pub fn publisher<T: Debug + ZeroCopySend + 'static>(
    node: &Node<Svc>,
    service: &str,
) -> Result<Pub<T>, IpcError> {
    latest_service::<T>(node, service)?
        .publisher_builder()
        .create()
        .map_err(|source| IpcError::Publisher {
            service: service.to_string(),
            source,
        })
}

/// A subscriber on a "latest value" service.
pub fn subscriber<T: Debug + ZeroCopySend + 'static>(
    node: &Node<Svc>,
    service: &str,
) -> Result<Sub<T>, IpcError> {
    latest_service::<T>(node, service)?
        .subscriber_builder()
        .create()
        .map_err(|source| IpcError::Subscriber {
            service: service.to_string(),
            source,
        })
}

/// Removes iceoryx2's global management segment of this prefix and root path when no node
/// of them is left; returns whether it was removed. Call it after a clean exit, once the
/// process's own nodes are dropped.
///
/// The segment (`/dev/shm/<prefix><hash>_node.<version>.global_mgmt`, 16 bytes) holds
/// only the counter iceoryx2 mixes into new node ids; it is persistent by design (nothing
/// owns it), so every clean exit left it behind. Removing it is safe here: a node id is
/// the counter together with the creating process's pid and the creation time in
/// nanoseconds, so a counter that starts again from 0 in a new segment cannot repeat an
/// id. A process starting at the same moment that already holds the old segment keeps its
/// mapping (POSIX unlink); the next process makes a new segment. iceoryx2 offers the
/// removal only in its (hidden) `testing` module, with the condition "no other process
/// uses the domain", which the node list checks just before.
pub fn remove_global_mgmt_if_unused(cfg: &Config) -> Result<bool, IpcError> {
    let mut nodes = 0usize;
    Node::<Svc>::list(cfg, |_| {
        nodes += 1;
        CallbackProgression::Continue
    })
    .map_err(|source| IpcError::ListNodes { source })?;
    if nodes > 0 {
        return Ok(false);
    }
    // SAFETY: no node of this domain exists (listed just above); see the doc comment for
    // a process that starts in between.
    unsafe { iceoryx2::testing::remove_global_mgmt_segment::<Svc>(cfg) }.map_err(|e| {
        IpcError::RemoveGlobalMgmt {
            source: Box::new(e),
        }
    })
}

/// [`remove_global_mgmt_if_unused`] for a daemon's clean exit, from the corra config's
/// prefix and root path. Best effort: the caller logs a failure and exits cleanly.
pub fn release_on_clean_exit(prefix: &str, root_path: &str) -> Result<bool, IpcError> {
    let cfg = config(prefix, root_path)?;
    remove_global_mgmt_if_unused(&cfg)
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

#[cfg(test)]
mod limit_tests {
    use super::*;

    /// A root path of exactly `len` bytes (ending in '/') under /tmp, unique to `tag`.
    fn root_of_len(tag: &str, len: usize) -> String {
        let base = format!("/tmp/cxl{}{tag}-", std::process::id());
        assert!(
            base.len() + 1 < len,
            "root length {len} too short for {base}"
        );
        let mut r = base;
        while r.len() + 1 < len {
            r.push('r');
        }
        r.push('/');
        assert_eq!(r.len(), len);
        r
    }

    fn cleanup(root: &str, prefix: &str) {
        let _ = std::fs::remove_dir_all(root);
        if let Ok(dir) = std::fs::read_dir("/dev/shm") {
            for e in dir.flatten() {
                if e.file_name().to_string_lossy().starts_with(prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }

    /// An error and its sources, joined by ": ".
    fn chain(e: &dyn std::error::Error) -> String {
        let mut s = e.to_string();
        let mut cause = e.source();
        while let Some(c) = cause {
            s.push_str(&format!(": {c}"));
            cause = c.source();
        }
        s
    }

    /// Whether a node, a publisher and a subscriber on every corra service, and one sample
    /// through one of them, work with this prefix length and root path.
    fn works(prefix_len: usize, root: &str) -> Result<(), String> {
        let prefix: String = format!("p{}_", std::process::id())
            .chars()
            .chain(std::iter::repeat('x'))
            .take(prefix_len)
            .collect();
        // Some of iceoryx2's length checks panic instead of returning an error.
        let r = std::panic::catch_unwind(|| -> Result<(), String> {
            let cfg = config(&prefix, root).map_err(|e| chain(&e))?;
            let node = node("limit-probe", &cfg).map_err(|e| chain(&e))?;
            let mut keep = Vec::new();
            for s in [
                crate::service::TRAFFIC_FRAME,
                crate::service::LAMBDA_ADVICE,
                crate::service::CONTROL_COMMAND,
                crate::service::HEALTH,
            ] {
                let p = publisher::<u64>(&node, s).map_err(|e| chain(&e))?;
                let sub = subscriber::<u64>(&node, s).map_err(|e| chain(&e))?;
                p.send_copy(7).map_err(|e| format!("send: {e}"))?;
                if take_latest(&sub) != Some(7) {
                    return Err(format!("no sample on {s}"));
                }
                keep.push((p, sub));
            }
            drop(keep);
            drop(node);
            Ok(())
        });
        cleanup(root, &prefix);
        match r {
            Ok(r) => r,
            Err(p) => Err(format!(
                "panic: {}",
                p.downcast_ref::<String>().map_or("?", String::as_str)
            )),
        }
    }

    /// The digits of the two port ids in iceoryx2's "path ... exceed the maximum" panic
    /// for a connection file.
    fn connection_id_digits(why: &str) -> Option<(usize, usize)> {
        let at = why.find("in combination with the suffix \".connection\"")?;
        let head = why.get(..at)?.trim_end().strip_suffix('"')?;
        let path = head.get(head.rfind('"')? + 1..)?;
        let mut parts = path.rsplit('_');
        let b = parts.next()?;
        let a = parts.next()?;
        let digits = |s: &str| s.bytes().all(|c| c.is_ascii_digit()).then_some(s.len());
        Some((digits(a)?, digits(b)?))
    }

    /// The global management files of `prefix` in /dev/shm.
    fn global_mgmt_files(prefix: &str) -> Vec<String> {
        std::fs::read_dir("/dev/shm")
            .map(|d| {
                d.flatten()
                    .map(|e| e.file_name().to_string_lossy().to_string())
                    .filter(|n| n.starts_with(prefix) && n.ends_with(".global_mgmt"))
                    .collect()
            })
            .unwrap_or_default()
    }

    #[test]
    fn the_global_management_segment_goes_with_the_last_node() {
        let root = root_of_len("g", 40);
        let prefix = format!("gm{}_", std::process::id());
        let cfg = config(&prefix, &root).expect("config");
        let a = node("gm-a", &cfg).expect("node a");
        let b = node("gm-b", &cfg).expect("node b");
        assert_eq!(
            global_mgmt_files(&prefix).len(),
            1,
            "nodes make one segment"
        );
        drop(a);
        assert!(
            !remove_global_mgmt_if_unused(&cfg).expect("list"),
            "b is alive"
        );
        assert_eq!(global_mgmt_files(&prefix).len(), 1, "kept while b lives");
        drop(b);
        assert_eq!(
            global_mgmt_files(&prefix).len(),
            1,
            "iceoryx2 leaves it behind by itself"
        );
        assert!(remove_global_mgmt_if_unused(&cfg).expect("remove"));
        assert!(global_mgmt_files(&prefix).is_empty());
        // A new node after that works and gets a new segment.
        let c = node("gm-c", &cfg).expect("node c after removal");
        assert_eq!(global_mgmt_files(&prefix).len(), 1);
        drop(c);
        assert!(remove_global_mgmt_if_unused(&cfg).expect("remove again"));
        cleanup(&root, &prefix);
    }

    #[test]
    fn the_root_and_prefix_limit_is_the_one_iceoryx2_applies() {
        // Everything the config accepts works: root and prefix at the limit together.
        let root = root_of_len("a", 40);
        works(MAX_ROOT_AND_PREFIX_LEN - 40, &root).expect("at the limit");
        // The longest prefix that works with this root: iceoryx2's real limit, which
        // depends on the port ids' digits; the connection path is the one that fails,
        // exactly at PATH_LENGTH as the constants say.
        let (mut lo, mut hi) = (1usize, 215usize);
        while lo < hi {
            let mid = (lo + hi).div_ceil(2);
            if works(mid, &root).is_ok() {
                lo = mid;
            } else {
                hi = mid - 1;
            }
        }
        let why = works(lo + 1, &root).expect_err("one byte more fails");
        let (a, b) =
            connection_id_digits(&why).unwrap_or_else(|| panic!("not the connection path: {why}"));
        assert!(a <= MAX_ID_DIGITS && b <= MAX_ID_DIGITS, "{why}");
        assert_eq!(
            40 + lo,
            MAX_PATH_LEN - CONNECTION_NAME_FIXED_LEN - a - b,
            "ids of {a} and {b} digits: {why}"
        );
        assert!(40 + lo >= MAX_ROOT_AND_PREFIX_LEN);
        assert_eq!(root_path_len("/tmp/x/"), 7);
        assert_eq!(root_path_len("/tmp/x"), 7);
    }

    /// Prints the longest prefix that works for a few root lengths (how the limits were
    /// found): `cargo test -p shm_types probe_limits -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn probe_limits() {
        for root_len in [30, 60, 100, 150, 200] {
            let root = root_of_len(&format!("q{root_len}"), root_len);
            let (mut lo, mut hi) = (1usize, 300usize);
            while lo < hi {
                let mid = (lo + hi).div_ceil(2);
                if works(mid, &root).is_ok() {
                    lo = mid;
                } else {
                    hi = mid - 1;
                }
            }
            let why = works(lo + 1, &root).err().unwrap_or_default();
            println!(
                "root {root_len} bytes: longest prefix {lo} (sum {}); one more: {why}",
                root_len + lo
            );
        }
    }
}
