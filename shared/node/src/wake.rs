//! The domain's wake-up event: a process that publishes calls [`wake_peers`], and every process
//! waiting in [`crate::Node::wait`] wakes at once instead of polling its services on a short
//! timer. So an idle pipeline sleeps (`pipeline.poll_ms` is only the longest nap, for a peer
//! that never wakes anyone), and a busy one hands a message on without waiting for a poll.

use crate::bus::{Bus, Svc};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use std::cell::RefCell;
use std::time::{Duration, Instant};
use terrain_msgs::Service;

/// Listeners and notifiers per domain: the pipeline, the stress tool's probes, spares.
const MAX_PORTS: usize = 32;

thread_local! {
    // Ports are not Send; every process publishes from its main thread.
    static NOTIFIER: RefCell<Option<Notifier<Svc>>> = const { RefCell::new(None) };
}

/// This process's place on the wake event: its listener, and (for as long as it lives) the
/// notifier [`wake_peers`] uses.
pub struct Wake {
    listener: Listener<Svc>,
}

impl Wake {
    /// Waits until a peer notifies or `timeout` passes.
    pub fn wait(&self, timeout: Duration) -> Result<u64, impl std::fmt::Debug + use<>> {
        self.listener.timed_wait(|_| {}, timeout)
    }
}

impl Drop for Wake {
    fn drop(&mut self) {
        // The ports go with the process's node, leaving nothing in shared memory.
        NOTIFIER.with(|n| n.borrow_mut().take());
    }
}

/// Opens the event service (retried while a peer is creating it) and installs this thread's
/// notifier; keep the returned [`Wake`] as long as the bus.
pub fn open_wake(bus: &Bus) -> anyhow::Result<Wake> {
    let name = Service::Wake.name();
    let service_name: ServiceName = name
        .as_str()
        .try_into()
        .map_err(|e| anyhow::anyhow!("service `{name}`: {e:?}"))?;
    let t0 = Instant::now();
    let service = loop {
        match bus
            .node
            .service_builder(&service_name)
            .event()
            .max_listeners(MAX_PORTS)
            .max_notifiers(MAX_PORTS)
            .max_nodes(MAX_PORTS + 8)
            .open_or_create()
        {
            Ok(s) => break s,
            Err(e) if t0.elapsed() < Duration::from_secs(10) => {
                tracing::debug!("service `{name}`: {e:?}; retrying");
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => anyhow::bail!("cannot open the event service `{name}`: {e:?}"),
        }
    };
    let listener = service
        .listener_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("service `{name}`: cannot create a listener: {e:?}"))?;
    let notifier = service
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("service `{name}`: cannot create a notifier: {e:?}"))?;
    NOTIFIER.with(|n| *n.borrow_mut() = Some(notifier));
    Ok(Wake { listener })
}

/// Wakes every waiting process of the domain; call after publishing. A failed notification
/// only costs the peers a nap of at most `pipeline.poll_ms`, so it is logged, not returned.
pub fn wake_peers() {
    NOTIFIER.with(|n| {
        if let Some(notifier) = n.borrow().as_ref()
            && let Err(e) = notifier.notify()
        {
            tracing::debug!("wake: notify failed: {e:?}");
        }
    });
}
