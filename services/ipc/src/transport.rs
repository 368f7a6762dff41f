//! iceoryx2 plumbing of the robot PC's process group: nodes isolated by a service prefix,
//! the services (created once by the supervisor with explicit QoS, opened by the stages),
//! topic/inbox pairs that couple each publish–subscribe service with an event service of the
//! same name (pub/sub never wakes anyone), waiting on several listeners with a nanosecond
//! timeout, the monotonic clock and termination signals.
//!
//! Why `ppoll` and not the WaitSet's timers: on Linux the WaitSet waits with `epoll_wait`,
//! whose timeout is whole milliseconds (rounded up), too coarse to pace a 1 kHz loop; and a
//! listener's own `timed_wait` uses `SO_RCVTIMEO`, counted in jiffies. `ppoll` on the
//! listeners' file descriptors wakes on a notification or after a `timespec`, with hrtimer
//! precision.

use std::os::fd::{BorrowedFd, RawFd};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{anyhow, Context};
use iceoryx2::config::Config;
use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use nix::poll::{PollFd, PollFlags};
use rehab_common::samples::{Estimate, JointState, StageStatus, SupervisorCommand, TorqueCommand};
use rehab_common::teleop::sample::{TeleopSample, TeleopVerdict};

use crate::shm::Shm;

/// The iceoryx2 service variant every port uses (inter-process, shared memory).
pub type Svc = ipc::Service;
/// The iceoryx2 configuration of one group (its prefix).
pub type GroupConfig = Config;
/// A node of the group.
pub type GroupNode = Node<Svc>;

pub use rehab_common::samples::services::{
    ESTIMATE, JOINT_STATE, STATUS, SUPERVISOR, TELEOP, TELEOP_VERDICT, TORQUE_COMMAND,
};

/// Subscribers per data topic: the next stage, the supervisor, and two observers (tests, tools).
const MAX_SUBSCRIBERS: usize = 4;
/// The supervisor records every tick; its buffer absorbs a scheduling hiccup of this many ticks.
pub const RECORDER_BUFFER: usize = 2048;
const MAX_NODES: usize = 12;
/// The controller's teleop inbox holds a whole lockstep command log (sent before the start).
pub const TELEOP_BUFFER: usize = rehab_common::teleop::log::MAX_LOG_ENTRIES;
/// The supervisor drains the verdicts every few ms: a burst of this many waits for it.
pub const VERDICT_BUFFER: usize = 512;

/// The iceoryx2 configuration of one group: everything lives under `prefix`.
pub fn group_config(prefix: &str) -> anyhow::Result<Config> {
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix.as_bytes())
        .map_err(|e| anyhow!("invalid service prefix {prefix:?}: {e:?}"))?;
    Ok(config)
}

/// A node of the group. Signal handling is ours (see [`Termination`]), not iceoryx2's.
pub fn node(config: &Config, name: &str) -> anyhow::Result<Node<Svc>> {
    NodeBuilder::new()
        .config(config)
        .name(&NodeName::new(name).map_err(|e| anyhow!("node name {name:?}: {e:?}"))?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| anyhow!("cannot create iceoryx2 node {name:?}: {e:?}"))
}

fn service_name(name: &str) -> anyhow::Result<ServiceName> {
    ServiceName::new(name).map_err(|e| anyhow!("service name {name:?}: {e:?}"))
}

/// Removes what crashed processes of this prefix left behind; returns (dead nodes, cleaned).
pub fn clean_stale(config: &Config) -> anyhow::Result<(usize, usize)> {
    let mut dead = Vec::new();
    Node::<Svc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("cannot list iceoryx2 nodes: {e:?}"))?;
    let found = dead.len();
    let mut cleaned = 0;
    for view in dead {
        if view.try_remove_stale_resources().is_ok() {
            cleaned += 1;
        }
    }
    Ok((found, cleaned))
}

/// Names (node names) of this group's nodes whose process died.
pub fn dead_nodes(config: &Config) -> Vec<String> {
    let mut names = Vec::new();
    let _ = Node::<Svc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            names.push(
                view.details()
                    .as_ref()
                    .map(|d| d.name().to_string())
                    .unwrap_or_else(|| "?".into()),
            );
        }
        CallbackProgression::Continue
    });
    names
}

/// The services of one group, created with explicit QoS. Kept alive by the supervisor for the
/// whole session.
type PubSub<T> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, Shm<T>, ()>;

/// The seven sample services of a group, one per sample type.
type SampleServices = (
    PubSub<JointState>,
    PubSub<Estimate>,
    PubSub<TorqueCommand>,
    PubSub<SupervisorCommand>,
    PubSub<StageStatus>,
    PubSub<TeleopSample>,
    PubSub<TeleopVerdict>,
);

/// Every service of a group, created by the supervisor and kept open for the session.
pub struct GroupServices {
    _pubsub: SampleServices,
    _events: Vec<iceoryx2::service::port_factory::event::PortFactory<Svc>>,
}

fn create_topic<T: std::fmt::Debug + 'static>(
    node: &Node<Svc>,
    name: &str,
    publishers: usize,
) -> anyhow::Result<PubSub<T>>
where
    Shm<T>: ZeroCopySend,
{
    create_topic_sized(node, name, publishers, MAX_SUBSCRIBERS, RECORDER_BUFFER)
}

fn create_topic_sized<T: std::fmt::Debug + 'static>(
    node: &Node<Svc>,
    name: &str,
    publishers: usize,
    subscribers: usize,
    buffer: usize,
) -> anyhow::Result<PubSub<T>>
where
    Shm<T>: ZeroCopySend,
{
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<Shm<T>>()
        .max_publishers(publishers)
        .max_subscribers(subscribers)
        .subscriber_max_buffer_size(buffer)
        .history_size(0)
        // With overflow off, a stalled subscriber would block the publisher (LIBRARY-NOTES).
        .enable_safe_overflow(true)
        .max_nodes(MAX_NODES)
        .create()
        .map_err(|e| {
            anyhow!(
                "cannot create service {name}: {e:?} (is another group running with this prefix?)"
            )
        })
}

fn create_event(
    node: &Node<Svc>,
    name: &str,
    notifiers: usize,
) -> anyhow::Result<iceoryx2::service::port_factory::event::PortFactory<Svc>> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(notifiers)
        .max_listeners(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .create()
        .map_err(|e| anyhow!("cannot create event service {name}: {e:?}"))
}

impl GroupServices {
    /// Creates the group's publish–subscribe and event services on the supervisor's node.
    pub fn create(node: &Node<Svc>) -> anyhow::Result<GroupServices> {
        let pubsub = (
            create_topic::<JointState>(node, JOINT_STATE, 1)?,
            create_topic::<Estimate>(node, ESTIMATE, 1)?,
            create_topic::<TorqueCommand>(node, TORQUE_COMMAND, 1)?,
            create_topic::<SupervisorCommand>(node, SUPERVISOR, 1)?,
            create_topic::<StageStatus>(node, STATUS, 4)?,
            // The controller only: its buffer holds a whole lockstep log, and the segment
            // (subscribers × buffer × 128 B, 0.5 MB) stays small.
            create_topic_sized::<TeleopSample>(node, TELEOP, 1, 1, TELEOP_BUFFER)?,
            // The supervisor only.
            create_topic_sized::<TeleopVerdict>(node, TELEOP_VERDICT, 1, 1, VERDICT_BUFFER)?,
        );
        let events = vec![
            create_event(node, JOINT_STATE, 1)?,
            create_event(node, ESTIMATE, 1)?,
            create_event(node, TORQUE_COMMAND, 1)?,
            create_event(node, SUPERVISOR, 1)?,
            create_event(node, STATUS, 4)?,
            create_event(node, TELEOP, 1)?,
            create_event(node, TELEOP_VERDICT, 1)?,
        ];
        Ok(GroupServices {
            _pubsub: pubsub,
            _events: events,
        })
    }
}

/// Publishing side of a topic: publish, then notify.
pub struct Topic<T: std::fmt::Debug + 'static>
where
    Shm<T>: ZeroCopySend,
{
    publisher: Publisher<Svc, Shm<T>, ()>,
    notifier: Notifier<Svc>,
}

impl<T: std::fmt::Debug + Copy + 'static> Topic<T>
where
    Shm<T>: ZeroCopySend,
{
    /// Opens the publisher and notifier of the service `name` (created by the supervisor).
    pub fn open(node: &Node<Svc>, name: &str) -> anyhow::Result<Topic<T>> {
        let svc = node
            .service_builder(&service_name(name)?)
            .publish_subscribe::<Shm<T>>()
            .open()
            .map_err(|e| anyhow!("cannot open service {name}: {e:?}"))?;
        let publisher = svc
            .publisher_builder()
            .create()
            .map_err(|e| anyhow!("publisher on {name}: {e:?}"))?;
        let event = node
            .service_builder(&service_name(name)?)
            .event()
            .open()
            .map_err(|e| anyhow!("cannot open event service {name}: {e:?}"))?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("notifier on {name}: {e:?}"))?;
        Ok(Topic {
            publisher,
            notifier,
        })
    }

    /// Publishes `value`, then wakes the subscribers.
    pub fn send(&self, value: T) -> anyhow::Result<()> {
        self.publisher
            .send_copy(Shm(value))
            .map_err(|e| anyhow!("send: {e:?}"))?;
        self.notifier
            .notify()
            .map_err(|e| anyhow!("notify: {e:?}"))?;
        Ok(())
    }
}

/// Receiving side of a topic: a subscriber and, when the reader must be woken, the listener
/// that wakes it. A reader that drains on its own schedule (the supervisor's recorder, orders
/// read once per tick) has no listener, so publishing costs no wake-up for it.
pub struct Inbox<T: std::fmt::Debug + 'static>
where
    Shm<T>: ZeroCopySend,
{
    subscriber: Subscriber<Svc, Shm<T>, ()>,
    listener: Option<Listener<Svc>>,
}

impl<T: std::fmt::Debug + Copy + 'static> Inbox<T>
where
    Shm<T>: ZeroCopySend,
{
    /// A reader that is woken by every publication.
    pub fn open(node: &Node<Svc>, name: &str, buffer: usize) -> anyhow::Result<Inbox<T>> {
        Inbox::open_with(node, name, buffer, true)
    }

    /// A reader that drains on its own schedule and is never woken.
    pub fn open_unwoken(node: &Node<Svc>, name: &str, buffer: usize) -> anyhow::Result<Inbox<T>> {
        Inbox::open_with(node, name, buffer, false)
    }

    fn open_with(
        node: &Node<Svc>,
        name: &str,
        buffer: usize,
        wake: bool,
    ) -> anyhow::Result<Inbox<T>> {
        let svc = node
            .service_builder(&service_name(name)?)
            .publish_subscribe::<Shm<T>>()
            .open()
            .map_err(|e| anyhow!("cannot open service {name}: {e:?}"))?;
        let subscriber = svc
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| anyhow!("subscriber on {name}: {e:?}"))?;
        let listener = if wake {
            let event = node
                .service_builder(&service_name(name)?)
                .event()
                .open()
                .map_err(|e| anyhow!("cannot open event service {name}: {e:?}"))?;
            Some(
                event
                    .listener_builder()
                    .create()
                    .map_err(|e| anyhow!("listener on {name}: {e:?}"))?,
            )
        } else {
            None
        };
        Ok(Inbox {
            subscriber,
            listener,
        })
    }

    /// The listener's descriptor to wait on; -1 (ignored by `ppoll`) for an unwoken reader.
    pub fn fd(&self) -> RawFd {
        match &self.listener {
            // SAFETY: the descriptor stays owned by the listener, which outlives every wait on it.
            Some(l) => unsafe { l.file_descriptor().native_handle() },
            None => -1,
        }
    }

    /// Consumes pending notifications (they coalesce) and hands over every queued sample.
    pub fn drain(&self, mut f: impl FnMut(T)) -> anyhow::Result<usize> {
        if let Some(l) = &self.listener {
            let _ = l.try_wait(|_| {});
        }
        let mut n = 0;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| anyhow!("receive: {e:?}"))?
        {
            f(sample.0);
            n += 1;
        }
        Ok(n)
    }
}

/// At most this many descriptors in one wait (the plant waits on two).
const MAX_WAIT_FDS: usize = 4;

/// Waits until one of `fds` is readable or `timeout` passes (None: forever); negative
/// descriptors (unwoken inboxes) are skipped. Returns whether something is readable; an
/// interrupting signal returns `Ok(false)`. No allocation: it runs on the plant's tick path.
pub fn wait_readable(fds: &[RawFd], timeout: Option<Duration>) -> std::io::Result<bool> {
    let mut valid = [0 as RawFd; MAX_WAIT_FDS];
    let mut n = 0;
    for &fd in fds.iter().filter(|&&fd| fd >= 0).take(MAX_WAIT_FDS) {
        valid[n] = fd;
        n += 1;
    }
    // SAFETY: every descriptor is a listener's, owned by an inbox that outlives this wait.
    // Slots past `n` repeat one of them (or stdin) and are not passed to the kernel.
    let mut pfds: [PollFd; MAX_WAIT_FDS] = std::array::from_fn(|i| {
        PollFd::new(
            unsafe { BorrowedFd::borrow_raw(valid[i.min(n.saturating_sub(1))]) },
            PollFlags::POLLIN,
        )
    });
    match nix::poll::ppoll(&mut pfds[..n], timeout.map(Into::into), None) {
        Ok(ready) => Ok(ready > 0),
        Err(nix::errno::Errno::EINTR) => Ok(false),
        Err(e) => Err(e.into()),
    }
}

/// CLOCK_MONOTONIC in ns: one clock for every process of the host.
/// Sleeps to the absolute monotonic time `at_ns` (the clock of [`now_ns`]): a deadline, not a
/// duration, so that late wake-ups do not accumulate.
pub fn sleep_until(at_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (at_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (at_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: ts is a valid timespec; a null remainder is allowed with TIMER_ABSTIME.
    unsafe {
        libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            std::ptr::null_mut(),
        );
    }
}

/// CPU time (user + system) of this process (`libc::RUSAGE_SELF`) or of the calling thread
/// (`libc::RUSAGE_THREAD`) so far, s.
pub fn cpu_time_s(who: libc::c_int) -> f64 {
    // SAFETY: getrusage fills the struct it is given.
    let u = unsafe {
        let mut u: libc::rusage = std::mem::zeroed();
        libc::getrusage(who, &mut u);
        u
    };
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

/// CLOCK_MONOTONIC, ns (the clock every sample's timestamp is on).
pub fn now_ns() -> u64 {
    nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC).map_or(0, |t| {
        t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64
    })
}

/// Set by SIGINT/SIGTERM/SIGHUP; loops poll it (their waits return on the signal).
#[derive(Clone)]
pub struct Termination(Arc<AtomicBool>);

impl Termination {
    /// Installs the handlers of the three signals.
    pub fn install() -> anyhow::Result<Termination> {
        let flag = Arc::new(AtomicBool::new(false));
        for sig in [
            signal_hook::consts::SIGINT,
            signal_hook::consts::SIGTERM,
            signal_hook::consts::SIGHUP,
        ] {
            signal_hook::flag::register(sig, flag.clone())
                .context("cannot install a signal handler")?;
        }
        Ok(Termination(flag))
    }
    /// Whether a signal asked the process to end.
    pub fn requested(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// Asks the kernel to send `signal` to this process when its parent dies.
pub fn die_with_parent(signal: nix::sys::signal::Signal) {
    let _ = nix::sys::prctl::set_pdeathsig(signal);
}

/// Removes the files iceoryx2 leaves under `/dev/shm` for a prefix once every node of the group
/// is gone (one `…global_mgmt` file per prefix, LIBRARY-NOTES).
pub fn remove_prefix_files(prefix: &str) {
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for entry in dir.flatten() {
            if entry.file_name().to_string_lossy().starts_with(prefix) {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::process::ExitStatusExt;

    /// Set in the child this test starts: the prefix to leave a node and services behind in.
    const CHILD_PREFIX: &str = "REHAB_IPC_TEST_ORPHAN_PREFIX";

    fn shm_files(prefix: &str) -> Vec<String> {
        std::fs::read_dir("/dev/shm")
            .map(|d| {
                d.flatten()
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.starts_with(prefix))
                    .collect()
            })
            .unwrap_or_default()
    }

    /// The child runs this same test binary again (exec'd, not forked: a forked child would
    /// carry the parent's iceoryx2 process identity, and its node would look alive to the
    /// parent), creates a node with the group's services, and dies by SIGKILL without any
    /// cleanup. The parent then finds it dead, cleans it once, and nothing of it is left.
    /// The child runs this same test binary again (exec'd, not forked: a forked child would
    /// carry the parent's iceoryx2 process identity, and its node would look alive to the
    /// parent), creates a node with the group's services, and dies by SIGKILL without any
    /// cleanup. The parent then finds it dead and cleans it once: its services' shared memory
    /// goes. What stays is the one management segment of the group (`…global_mgmt`), which
    /// iceoryx2 0.10 does not count as the dead node's: the group's next nodes reuse it, and
    /// it does not grow (it is removed here at the end, not by the product).
    #[test]
    fn a_node_whose_process_died_is_named_dead_cleaned_once_and_gone() {
        if let Ok(prefix) = std::env::var(CHILD_PREFIX) {
            let config = group_config(&prefix).expect("config");
            let node = node(&config, "orphan").expect("node");
            let _services = GroupServices::create(&node).expect("services");
            // SAFETY: signals this process; nothing after it runs.
            unsafe { libc::kill(libc::getpid(), libc::SIGKILL) };
        }
        let prefix = format!("rehab_ipc_orphan_{}_", std::process::id());
        let status = std::process::Command::new(std::env::current_exe().expect("test binary"))
            .args([
                "--exact",
                "transport::tests::a_node_whose_process_died_is_named_dead_cleaned_once_and_gone",
                "--test-threads=1",
            ])
            .env(CHILD_PREFIX, &prefix)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status()
            .expect("the child runs");
        assert_eq!(
            status.signal(),
            Some(libc::SIGKILL),
            "the child: {status:?}"
        );
        let services = |p: &str| -> Vec<String> {
            shm_files(p)
                .into_iter()
                .filter(|f| f.ends_with(".dynamic"))
                .collect()
        };
        let config = group_config(&prefix).expect("config");
        assert_eq!(dead_nodes(&config), vec!["orphan".to_string()]);
        // Six publish–subscribe services and six event services.
        assert_eq!(services(&prefix).len(), 14, "{:?}", shm_files(&prefix));
        assert_eq!(clean_stale(&config).expect("cleanup"), (1, 1));
        assert!(dead_nodes(&config).is_empty(), "{:?}", dead_nodes(&config));
        assert_eq!(services(&prefix), Vec::<String>::new());
        assert_eq!(clean_stale(&config).expect("cleanup again"), (0, 0));
        let management = shm_files(&prefix);
        assert!(
            management.len() == 1 && management[0].ends_with(".global_mgmt"),
            "{management:?}"
        );
        drop(node(&config, "next").expect("the group's next node"));
        assert_eq!(shm_files(&prefix), management, "reused, not added to");
        for f in management {
            let _ = std::fs::remove_file(std::path::Path::new("/dev/shm").join(f));
        }
    }
}
